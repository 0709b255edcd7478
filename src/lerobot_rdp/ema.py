"""Exponential moving average of a module's parameters, as Diffusion Policy evaluates it.

LeRobot's training loop keeps no EMA; it calls ``policy.update()`` after every optimizer step, which
is where ``ParameterEMA.update`` runs. The decay warms up as in diffusers' ``EMAModel`` (the one
Diffusion Policy uses, with ``use_ema_warmup``): at the ``n``-th update, ``1 - n ** -power`` clipped to
``[min_decay, max_decay]``, and 0 at the first (the average starts at the weights), so early averages
forget the random initialisation quickly.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class ParameterEMA:
    """A shadow copy of ``module``'s parameters, averaged after each optimizer step.

    Holds plain tensors outside the module, so the module's ``state_dict`` (and so a checkpoint's
    ``model.safetensors``) keeps its keys; the policy decides which copy it writes there.
    """

    def __init__(self, module: nn.Module, power: float = 0.75, min_decay: float = 0.0,
                 max_decay: float = 0.9999) -> None:
        self.module = module
        self.power = power
        self.min_decay = min_decay
        self.max_decay = max_decay
        self.step = 0
        self.shadow: dict[str, Tensor] | None = None  # made on the first update (or loaded)

    def decay(self, update: int) -> float:
        """The decay of the ``update``-th update (1-based)."""
        if update <= 1:
            return 0.0
        return float(min(max(1.0 - update ** -self.power, self.min_decay), self.max_decay))

    @torch.no_grad()
    def update(self) -> None:
        params = dict(self.module.named_parameters())
        if self.shadow is None:
            self.shadow = {k: p.detach().clone(memory_format=torch.contiguous_format) for k, p in params.items()}
        self.step += 1
        weight = 1.0 - self.decay(self.step)
        names = list(self.shadow)
        torch._foreach_lerp_([self.shadow[k] for k in names], [params[k].detach() for k in names], weight)

    def load(self, shadow: dict[str, Tensor], step: int) -> None:
        expected = {k for k, _ in self.module.named_parameters()}
        if set(shadow) != expected:
            missing, extra = sorted(expected - set(shadow)), sorted(set(shadow) - expected)
            raise ValueError(f"EMA weights do not match the model: missing {missing[:5]}, unexpected {extra[:5]}.")
        self.shadow = {k: v.detach().clone() for k, v in shadow.items()}
        self.step = step
