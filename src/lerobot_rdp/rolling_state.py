"""The episode state of a rolling policy: the noisy window and the cached observation features.

Kept apart from the network so that the model stays stateless (training and inference share it) and
``reset()`` is one assignment.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class RollingState:
    """What one batch of environments carries from one control step to the next."""

    window: Tensor | None = None  # (B, W, A) normalised actions at rolling t = 1; None before the init phase
    history: Tensor | None = None  # (B, n_obs_steps, F) per-frame features, oldest first
    last_action: Tensor | None = None  # (B, A), held for on_nonfinite_observation="hold"
    # For inspection (plots, drift checks): the last step's clean-window estimate and the window it
    # left just before the shift, when token w sits at tau = w / W.
    last_prediction: Tensor | None = None
    last_window: Tensor | None = None

    @property
    def batch_size(self) -> int | None:
        return None if self.history is None else self.history.shape[0]

    def push_frame(self, frame: Tensor, n_obs_steps: int, keep: Tensor | None = None) -> Tensor:
        """Append the newest frame's features ``(B, F)`` and return the history ``(B, n_obs, F)``.

        The first frame of an episode fills the whole history, as DiffusionPolicy's queues do. Rows
        where ``keep`` is true keep their old history (a held, non-finite observation).
        """
        if self.history is None:
            self.history = frame.unsqueeze(1).repeat(1, n_obs_steps, 1)
        else:
            new = torch.cat([self.history[:, 1:], frame.unsqueeze(1)], dim=1)
            self.history = new if keep is None else torch.where(keep[:, None, None], self.history, new)
        return self.history
