"""Rolling Diffusion Policy: a diffusion policy that emits one action per network evaluation.

The policy keeps a window of ``horizon`` future actions, each at its own noise level. On the first
call after ``reset()`` an init phase of ``num_init_steps`` evaluations turns pure noise into a rolling
window; after that every call runs ``num_inference_steps`` evaluations (1 by default), emits the now
clean first action, and appends fresh noise at the far end.

This module holds LeRobot's protocol (``select_action``, ``predict_action_chunk``, ``reset``, input
checks, the hold rule for non-finite observations, EMA weights in checkpoints); the math is in
``rolling_model`` and the episode state in ``rolling_state``.
"""

# No `from __future__ import annotations`: LeRobot's policy tests read the `config` annotation of
# `__init__` as the config class itself.
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Self

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from safetensors.torch import load_file, save_file
from torch import Tensor

from .checkpoint import load_checked
from .configuration_rolling_diffusion import RollingDiffusionConfig
from .ema import ParameterEMA
from .model_card import build_model_card
from .rolling_model import RollingDiffusionModel
from .rolling_state import RollingState

# Beside model.safetensors (the EMA weights) in a training checkpoint: the raw weights and the EMA's
# step, so that `lerobot-train --resume=true` carries on exactly. Not pushed to the Hub.
TRAINING_WEIGHTS_NAME = "training_weights.safetensors"
_RAW_PREFIX = "raw."
_EMA_STEP_KEY = "ema_step"


class RollingDiffusionPolicy(PreTrainedPolicy):
    """Rolling Diffusion Policy (Jung et al.) as a LeRobot policy."""

    config_class = RollingDiffusionConfig
    name = "rolling_diffusion"

    def __init__(self, config: RollingDiffusionConfig, **kwargs) -> None:
        """``make_policy`` also passes ``dataset_stats`` / ``dataset_meta``; normalisation lives in the
        processors, so they are accepted and ignored."""
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = RollingDiffusionModel(config)
        self.action_dim = self.model.action_dim
        self._register_load_state_dict_pre_hook(_nest_flat_keys)
        self.ema = ParameterEMA(self, config.ema_power, config.ema_min_decay, config.ema_max_decay) \
            if config.use_ema else None
        self._raw_weights: dict[str, Tensor] | None = None  # set while eval() holds the EMA weights
        self._pending_training_weights: Path | None = None  # from a checkpoint, applied on train()
        self._hub_save = False
        self.state = RollingState()

    def get_optim_params(self) -> dict:
        return self.parameters()

    # ------------------------------------------------------------------------------ EMA weights
    def update(self) -> None:
        """Called by ``lerobot-train`` after every optimizer step: fold the new weights into the EMA."""
        if self._raw_weights is not None:
            raise RuntimeError("policy.update() folds training weights into the EMA: call policy.train() first.")
        if self.ema is not None:
            self.ema.update()

    def train(self, mode: bool = True) -> Self:
        """``eval()`` puts the EMA weights in the network, ``train()`` the raw ones back."""
        if mode and self._raw_weights is not None:
            self._copy_into_parameters(self._raw_weights)
            self._raw_weights = None
        if mode and self._pending_training_weights is not None:
            self._resume_training_weights(self._pending_training_weights)
        super().train(mode)
        if not mode and self.ema is not None and self.ema.shadow is not None and self._raw_weights is None:
            self._raw_weights = {k: p.detach().clone() for k, p in self.named_parameters()}
            self._copy_into_parameters(self.ema.shadow)
        return self

    @torch.no_grad()
    def _copy_into_parameters(self, values: dict[str, Tensor]) -> None:
        for name, p in self.named_parameters():
            p.copy_(values[name])

    def _resume_training_weights(self, path: Path) -> None:
        """The checkpoint's model.safetensors held the EMA; put its raw weights back and resume the EMA."""
        self._pending_training_weights = None
        saved = load_file(str(path), device=str(next(self.parameters()).device))
        raw = {k[len(_RAW_PREFIX):]: v for k, v in saved.items() if k.startswith(_RAW_PREFIX)}
        if set(raw) != {k for k, _ in self.named_parameters()}:
            raise ValueError(f"'{path}' does not hold this policy's raw weights: it cannot resume from it.")
        ema_weights = {k: p.detach().clone() for k, p in self.named_parameters()}
        self._copy_into_parameters(raw)
        self.ema.load(ema_weights, int(saved[_EMA_STEP_KEY].item()))

    def _weights_to_save(self) -> tuple[dict[str, Tensor] | None, dict[str, Tensor] | None]:
        """``(ema, raw)`` parameter values, or ``(None, None)`` when no EMA has been kept."""
        if self.ema is None or self.ema.shadow is None:
            return None, None
        params = {k: p.detach() for k, p in self.named_parameters()}
        if self._raw_weights is not None:  # eval mode: the network holds the EMA
            return params, self._raw_weights
        return self.ema.shadow, params

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """model.safetensors gets the EMA weights (what inference, ``lerobot-eval`` and the Hub use); a
        training checkpoint also gets the raw weights for ``--resume``."""
        ema, raw = self._weights_to_save()
        if ema is None or state_dict is not None:
            super()._save_pretrained(save_directory, state_dict=state_dict)
            return
        with self._holding(ema):
            super()._save_pretrained(save_directory)
        if not self._hub_save:
            tensors = {_RAW_PREFIX + k: v.contiguous() for k, v in raw.items()}
            tensors[_EMA_STEP_KEY] = torch.tensor([self.ema.step], dtype=torch.int64)
            save_file(tensors, str(Path(save_directory) / TRAINING_WEIGHTS_NAME))

    @contextmanager
    def _holding(self, values: dict[str, Tensor]) -> Iterator[None]:
        current = {k: p.detach().clone() for k, p in self.named_parameters()}
        self._copy_into_parameters(values)
        try:
            yield
        finally:
            self._copy_into_parameters(current)

    def push_model_to_hub(self, *args, **kwargs):
        """LeRobot's push, with the EMA weights only (no raw training weights)."""
        self._hub_save = True
        try:
            return super().push_model_to_hub(*args, **kwargs)
        finally:
            self._hub_save = False

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, **kwargs):
        """LeRobot's loader, with clear errors for another policy type's checkpoint, an unknown
        config field and a corrupt model.safetensors (see ``lerobot_rdp.checkpoint``). A training
        checkpoint's raw weights are kept aside for ``train()`` (``--resume``)."""
        policy = load_checked(super().from_pretrained, pretrained_name_or_path, config=config, **kwargs)
        training = Path(pretrained_name_or_path) / TRAINING_WEIGHTS_NAME
        if policy.ema is not None and os.path.isdir(pretrained_name_or_path) and training.is_file():
            policy._pending_training_weights = training
        return policy

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):  # noqa: A002
        """The Hub README.md: what RDP is, how to install the plugin, train/eval commands, S and K_init
        (see ``lerobot_rdp.model_card``; renders and checks offline)."""
        return build_model_card(self, dataset_repo_id, model_type, license, tags, cfg=cfg,
                                dataset_meta=dataset_meta)

    # ---------------------------------------------------------------------------------- inference
    def reset(self) -> None:
        """Forget the window and the observation history. Call on every ``env.reset()``."""
        self.state = RollingState()

    @property
    def last_prediction(self) -> Tensor | None:
        """The last step's clean-window estimate ``(B, W, A)`` (for plots and drift checks)."""
        return self.state.last_prediction

    @property
    def last_window(self) -> Tensor | None:
        """The window ``(B, W, A)`` just before the last shift, token ``w`` at ``tau = w / W``."""
        return self.state.last_window

    def set_inference_steps(self, num_inference_steps: int, num_init_steps: int | None = None) -> None:
        """Change ``S`` (and ``K_init``) of a trained policy without retraining; takes effect at once."""
        self.config.num_inference_steps = num_inference_steps
        if num_init_steps is not None:
            self.config.num_init_steps = num_init_steps
        self.model.scheduler.set_timesteps(self.config.num_inference_steps, self.config.num_init_steps)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None,
                      fresh_noise: Tensor | None = None) -> Tensor:
        """One (normalised) action per environment, ``(B, A)``.

        First call after ``reset()``: ``num_init_steps`` network evaluations. Every later call:
        ``num_inference_steps``. ``noise`` ``(B, W, A)`` fixes the initial window (first call after
        ``reset()`` only); ``fresh_noise`` ``(B, A)`` is the token appended after this call's shift. Both
        default to draws from torch's generator; passing them lets another runtime reproduce the call.
        """
        with intra_op_threads(self.config.inference_threads):
            cond, bad = self._observe(batch)
            old_window = self.state.window
            action = self._advance(cond, noise, fresh_noise)
            if bad is not None:  # on_nonfinite_observation="hold": those environments keep their state
                action = torch.where(bad[:, None], self.state.last_action, action)
                if old_window is not None:
                    self.state.window = torch.where(bad[:, None, None], old_window, self.state.window)
        self.state.last_action = action
        return action

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """``n_action_steps`` clean actions ``(B, n_action_steps, A)`` for one observation.

        This rolls the window ``n_action_steps`` times (``S`` evaluations each, plus the init phase if
        the window is empty), so it advances the policy's state: the chunk holds the actions that
        ``select_action`` would return over the next ``n_action_steps`` calls if the observation did not
        change. A remote client (LeRobot's async inference) executes them in order, then sends the next
        observation.
        """
        with intra_op_threads(self.config.inference_threads):
            cond, bad = self._observe(batch)
            if bad is not None:
                raise ValueError("predict_action_chunk cannot hold actions for non-finite observations.")
            chunk = [self._advance(cond, noise if i == 0 else None)
                     for i in range(self.config.n_action_steps)]
        self.state.last_action = chunk[-1]
        return torch.stack(chunk, dim=1)

    def _observe(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
        """Encode the newest frame only and push it into the cached history ``(B, n_obs, F)``."""
        self._check_inputs(batch, time_dim=False)
        batch_size = self._batch_size(batch)
        if self.state.batch_size is not None and self.state.batch_size != batch_size:
            raise RuntimeError(
                f"select_action got a batch of {batch_size} environments, but the rolling window holds "
                f"{self.state.batch_size}. Call policy.reset() whenever the number of environments changes."
            )
        bad = self._nonfinite_rows(batch)
        if bad is not None:
            batch = {k: torch.nan_to_num(v, 0.0, 0.0, 0.0) if k in self.config.input_features else v
                     for k, v in batch.items()}
        frame = self.model.obs_encoder(batch)  # (B, F)
        return self.state.push_frame(frame, self.config.n_obs_steps, keep=bad), bad

    def _advance(self, cond: Tensor, noise: Tensor | None = None, fresh_noise: Tensor | None = None) -> Tensor:
        """Denoise the window to rolling t = 0, emit its clean first action and shift."""
        shape = (cond.shape[0], self.config.horizon, self.action_dim)
        if self.state.window is None:
            if noise is None:
                noise = torch.randn(shape, device=cond.device, dtype=cond.dtype)
            elif tuple(noise.shape) != shape:
                raise ValueError(f"`noise` must have shape (B, W, A) = {shape}, got {tuple(noise.shape)}.")
            window, prediction = self.model.sweep(noise.to(cond), cond, init=True)
        else:
            window, prediction = self.model.sweep(self.state.window, cond, init=False)
        self.state.last_window, self.state.last_prediction = window, prediction
        if fresh_noise is None:
            fresh_noise = torch.randn(shape[0], shape[2], device=window.device, dtype=window.dtype)
        elif tuple(fresh_noise.shape) != (shape[0], shape[2]):
            raise ValueError(f"`fresh_noise` must have shape (B, A) = {(shape[0], shape[2])}, "
                             f"got {tuple(fresh_noise.shape)}.")
        action, self.state.window = self.model.scheduler.shift(window, fresh_noise.to(window))
        return action

    # ----------------------------------------------------------------------------------- training
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Training loss of a batch of windows, each token noised at its own rolling/init time.

        ``reduction="none"`` returns one loss per sample (LeRobot's sample weighting uses it).
        """
        self._check_inputs(batch, time_dim=True)
        if ACTION not in batch:
            raise KeyError(f"The training batch has no '{ACTION}'; got keys {sorted(batch)}.")
        if batch[ACTION].shape[1] != self.config.horizon:
            raise ValueError(
                f"'{ACTION}' has {batch[ACTION].shape[1]} steps but the window `horizon` is "
                f"{self.config.horizon}: build the dataset with this config's `action_delta_indices`."
            )
        if self.training:
            self._configure_training_process()
        return self.model.compute_loss(batch, reduction)

    def _configure_training_process(self) -> None:
        """Process-wide settings for training; kept after ``forward``, since backward and the optimizer
        step run after it returns."""
        if self.config.flush_denormal:  # first: pool threads started by a new thread count inherit it
            torch.set_flush_denormal(True)  # this thread and those it starts later; a no-op off x86
        threads = self.config.training_threads
        if threads is not None and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)

    # ----------------------------------------------------------------------------------- checking
    def _batch_size(self, batch: dict[str, Tensor]) -> int:
        return batch[next(iter(self.config.input_features))].shape[0]

    def _check_inputs(self, batch: dict[str, Tensor], time_dim: bool) -> None:
        """Every configured observation is present, with the configured shape."""
        lead = "(B, n_obs_steps, ...)" if time_dim else "(B, ...)"
        for key, ft in self.config.input_features.items():
            if key not in batch:
                raise KeyError(
                    f"Observation '{key}' is missing; this policy was trained on inputs "
                    f"{list(self.config.input_features)} and got {sorted(batch)}."
                )
            x, expected = batch[key], tuple(ft.shape)
            n_lead = 2 if time_dim else 1
            if x.ndim != len(expected) + n_lead or tuple(x.shape[n_lead:]) != expected:
                hint = ""
                if len(expected) == 3 and tuple(x.shape[-3:]) == (expected[1], expected[2], expected[0]):
                    hint = " It looks channel-last (H, W, C): LeRobot's processors expect (C, H, W)."
                raise ValueError(
                    f"'{key}' has shape {tuple(x.shape)}, expected {lead} with ... = {expected}.{hint}"
                )
            if time_dim and x.shape[1] != self.config.n_obs_steps:
                raise ValueError(f"'{key}' has {x.shape[1]} frames, expected n_obs_steps={self.config.n_obs_steps}.")

    def _nonfinite_rows(self, batch: dict[str, Tensor]) -> Tensor | None:
        """Rows (environments) with NaN/inf in any observation; raise unless configured to hold."""
        if all(bool(torch.isfinite(batch[key]).all()) for key in self.config.input_features):
            return None  # the usual case, in one reduction per input
        bad = None
        for key in self.config.input_features:
            rows = ~torch.isfinite(batch[key]).flatten(1).all(1)
            bad = rows if bad is None else bad | rows
        envs = bad.nonzero().flatten().tolist()
        keys = [k for k in self.config.input_features if not torch.isfinite(batch[k]).all()]
        if self.config.on_nonfinite_observation == "raise" or self.state.last_action is None:
            raise ValueError(
                f"Non-finite values (NaN/inf) in {keys} for environment(s) {envs}. Fix the sensor stream, or "
                "set `on_nonfinite_observation='hold'` to repeat the last action for those environments"
                + (" (not possible on the first call after reset(): there is no action to hold yet)."
                   if self.config.on_nonfinite_observation == "hold" else ".")
            )
        return bad


def _nest_flat_keys(state_dict, prefix, *_args) -> None:
    """Checkpoints written before the model/policy split keep ``obs_encoder.*`` / ``denoiser.*`` at the
    top level; they now live under ``model.``."""
    for key in list(state_dict):
        rest = key[len(prefix):]
        if key.startswith(prefix) and rest.split(".", 1)[0] in ("obs_encoder", "denoiser"):
            state_dict[f"{prefix}model.{rest}"] = state_dict.pop(key)


@contextmanager
def intra_op_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``threads`` torch intra-op threads and restore the previous count after it;
    ``None`` (or the current count) changes nothing."""
    previous = torch.get_num_threads()
    if threads is None or threads == previous:
        yield
        return
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
