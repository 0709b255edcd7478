"""Rolling Diffusion Policy: a diffusion policy that emits one action per network evaluation.

The policy keeps a window of ``horizon`` future actions, each at its own noise level. On the first
call after ``reset()`` an init phase of ``num_init_steps`` evaluations turns pure noise into a rolling
window; after that every call runs ``num_inference_steps`` evaluations (1 by default), emits the now
clean first action, and appends fresh noise at the far end.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor

from .checkpoint import load_checked
from .configuration_rolling_diffusion import RollingDiffusionConfig
from .denoiser import RollingTransformerDenoiser
from .model_card import build_model_card
from .observation_encoder import RollingObservationEncoder
from .rolling_scheduler import RollingDiffusionScheduler, StepCoefficients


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
        self.obs_encoder = RollingObservationEncoder(config)
        self.action_dim = config.action_feature.shape[0]
        self.denoiser = RollingTransformerDenoiser(
            action_dim=self.action_dim,
            cond_dim=self.obs_encoder.feature_dim,
            n_obs_steps=config.n_obs_steps,
            horizon=config.horizon,
            dim_model=config.dim_model,
            n_heads=config.n_heads,
            n_layers=config.n_layers,
            dim_feedforward=config.dim_feedforward,
            dropout=config.dropout,
            activation=config.feedforward_activation,
            time_embed_dim=config.diffusion_step_embed_dim,
        )
        self.scheduler = RollingDiffusionScheduler(
            window_size=config.horizon,
            noise_schedule=config.noise_schedule,
            prediction_type=config.prediction_type,
            clip_sample=config.clip_sample,
            clip_sample_range=config.clip_sample_range,
            num_inference_steps=config.num_inference_steps,
            num_init_steps=config.num_init_steps,
            num_train_timesteps=config.num_train_timesteps,
        )
        self._time_emb_cache: dict[tuple, Tensor] = {}  # survives reset(); see _time_embedding
        self._time_emb_weights: tuple = ()
        self.reset()

    def get_optim_params(self) -> dict:
        return self.parameters()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, **kwargs):
        """LeRobot's loader, with clear errors for another policy type's checkpoint, an unknown
        config field and a corrupt model.safetensors (see ``lerobot_rdp.checkpoint``)."""
        return load_checked(super().from_pretrained, pretrained_name_or_path, config=config, **kwargs)

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):  # noqa: A002
        """The Hub README.md: what RDP is, how to install the plugin, train/eval commands, S and K_init
        (see ``lerobot_rdp.model_card``; renders and checks offline)."""
        return build_model_card(self, dataset_repo_id, model_type, license, tags, cfg=cfg,
                                dataset_meta=dataset_meta)

    # ---------------------------------------------------------------------------------- inference
    def reset(self) -> None:
        """Forget the window and the observation history. Call on every ``env.reset()``."""
        self._window: Tensor | None = None  # (B, W, A), normalised actions at rolling t = 1
        self._history: Tensor | None = None  # (B, n_obs_steps, F), cached per-frame features
        self._last_action: Tensor | None = None  # (B, A), for on_nonfinite_observation="hold"
        # For inspection (plots, drift checks): the last step's clean-window estimate and the window
        # it left, just before the shift, when token w sits at tau = w / W.
        self.last_prediction: Tensor | None = None  # (B, W, A)
        self.last_window: Tensor | None = None  # (B, W, A)

    def set_inference_steps(self, num_inference_steps: int, num_init_steps: int | None = None) -> None:
        """Change ``S`` (and ``K_init``) of a trained policy without retraining; takes effect at once."""
        self.config.num_inference_steps = num_inference_steps
        if num_init_steps is not None:
            self.config.num_init_steps = num_init_steps
        self.scheduler.set_timesteps(self.config.num_inference_steps, self.config.num_init_steps)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One (normalised) action per environment, ``(B, A)``.

        First call after ``reset()``: ``num_init_steps`` network evaluations. Every later call:
        ``num_inference_steps``. ``noise`` (``(B, W, A)``) optionally fixes the initial window.
        """
        with intra_op_threads(self.config.inference_threads):
            cond, bad = self._observe(batch)
            old_window = self._window
            action = self._advance(cond, noise)
            if bad is not None:  # on_nonfinite_observation="hold": those environments keep their state
                action = torch.where(bad[:, None], self._last_action, action)
                if old_window is not None:
                    self._window = torch.where(bad[:, None, None], old_window, self._window)
        self._last_action = action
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
        self._last_action = chunk[-1]
        return torch.stack(chunk, dim=1)

    def _observe(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
        """Encode the newest frame only and push it into the cached history ``(B, n_obs, F)``."""
        self._check_inputs(batch, time_dim=False)
        batch_size = self._batch_size(batch)
        if self._history is not None and self._history.shape[0] != batch_size:
            raise RuntimeError(
                f"select_action got a batch of {batch_size} environments, but the rolling window holds "
                f"{self._history.shape[0]}. Call policy.reset() whenever the number of environments changes."
            )
        bad = self._nonfinite_rows(batch)
        if bad is not None:
            batch = {k: torch.nan_to_num(v, 0.0, 0.0, 0.0) if k in self.config.input_features else v
                     for k, v in batch.items()}
        frame = self.obs_encoder(batch)  # (B, F)
        if self._history is None:  # first call: repeat the frame, as DiffusionPolicy's queues do
            self._history = frame.unsqueeze(1).repeat(1, self.config.n_obs_steps, 1)
        else:
            new = torch.cat([self._history[:, 1:], frame.unsqueeze(1)], dim=1)
            self._history = new if bad is None else torch.where(bad[:, None, None], self._history, new)
        return self._history, bad

    def _advance(self, cond: Tensor, noise: Tensor | None = None) -> Tensor:
        """Denoise the window to rolling t = 0, emit its clean first action and shift."""
        if self.scheduler.device != cond.device:  # once per device (and after set_inference_steps)
            self.scheduler.to(cond.device)
        if self._window is None:
            window = noise if noise is not None else torch.randn(
                cond.shape[0], self.config.horizon, self.action_dim, device=cond.device, dtype=cond.dtype
            )
            window = self._sweep(window, self.scheduler.init_steps, cond)
        else:
            window = self._sweep(self._window, self.scheduler.rolling_steps, cond)
        self.last_window = window
        fresh = torch.randn(window.shape[0], self.action_dim, device=window.device, dtype=window.dtype)
        action, self._window = self.scheduler.shift(window, fresh)
        return action

    def _sweep(self, window: Tensor, steps: list[StepCoefficients], cond: Tensor) -> Tensor:
        """Run one phase: a network evaluation per step of the scheduler's ``rolling_steps`` or
        ``init_steps``."""
        for coefficients in steps:
            out = self.denoiser(window, coefficients.tau_from.expand(window.shape[0], -1), cond,
                                self._time_embedding(coefficients, window))
            step = self.scheduler.step_with(out, coefficients, window)
            window, self.last_prediction = step.prev_sample, step.pred_original_sample
        return window

    def _time_embedding(self, step: StepCoefficients, like: Tensor) -> Tensor | None:
        """The time embedding ``(1, W, D)`` of one step's row ``tau_from``, cached at inference: the same
        rows come back every call. The key holds the row's values (``step.key``, the scheduler's host-side
        copy, so an accelerator never syncs for it) and the embedding weights' storage and version
        counters, so training steps, ``load_state_dict`` or ``.to()`` invalidate it."""
        if self.training or torch.is_grad_enabled() or not hasattr(self.denoiser, "embed_time"):
            return None  # training, or a stand-in denoiser (tests) that embeds time itself
        weights = tuple((p.data_ptr(), p._version) for p in self.denoiser.time_embed.parameters())
        tau_row = step.tau_from
        key = (step.key if step.key is not None else tuple(tau_row.tolist()), like.device, like.dtype)
        if weights != self._time_emb_weights:
            self._time_emb_cache, self._time_emb_weights = {}, weights
        if key not in self._time_emb_cache:
            self._time_emb_cache[key] = self.denoiser.embed_time(tau_row[None].to(like.dtype))
        return self._time_emb_cache[key]

    # ----------------------------------------------------------------------------------- training
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Training loss of a batch of windows, each token noised at its own rolling/init time.

        ``reduction="none"`` returns one loss per sample (LeRobot's sample weighting uses it).
        """
        self._check_inputs(batch, time_dim=True)
        if ACTION not in batch:
            raise KeyError(f"The training batch has no '{ACTION}'; got keys {sorted(batch)}.")
        actions = batch[ACTION]
        if actions.shape[1] != self.config.horizon:
            raise ValueError(
                f"'{ACTION}' has {actions.shape[1]} steps but the window `horizon` is {self.config.horizon}: "
                "build the dataset with this config's `action_delta_indices`."
            )
        cond = self.obs_encoder(batch)  # (B, n_obs, F)
        tau = self.scheduler.sample_training_times(actions.shape[0], self.config.p_init, actions.device)
        noise = torch.randn_like(actions)
        pred = self.denoiser(self.scheduler.add_noise(actions, noise, tau), tau, cond)
        target = self.scheduler.get_target(actions, noise, tau)
        token_loss = F.mse_loss(pred, target, reduction="none").mean(-1)  # (B, W)

        mask = tau > 0  # a token at tau = 0 is already clean: nothing to predict
        if self.config.do_mask_loss_for_padding and "action_is_pad" in batch:
            mask = mask & ~batch["action_is_pad"]
        weight = mask.float() * self._loss_weight(tau)
        per_sample = (token_loss * weight).sum(1) / weight.sum(1).clamp_min(1e-8)
        loss = per_sample if reduction == "none" else per_sample.mean()
        return loss, {"masked_fraction": 1.0 - mask.float().mean().item()}

    def _loss_weight(self, tau: Tensor) -> Tensor:
        """Min-SNR-5 weighting (Hang et al.) expressed for the prediction target, or uniform."""
        if self.config.loss_weighting == "none":
            return torch.ones_like(tau)
        alpha, sigma = self.scheduler.alpha_sigma(tau)
        snr = alpha**2 / sigma.clamp_min(1e-4) ** 2
        # Min-SNR puts min(SNR, 5) on the clean-action MSE; each target's MSE is that times these.
        per_target = {"sample": torch.ones_like(snr), "epsilon": snr, "v_prediction": snr + 1}
        return snr.clamp(max=5.0) / per_target[self.config.prediction_type].clamp_min(1e-8)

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
        if self.config.on_nonfinite_observation == "raise" or self._last_action is None:
            raise ValueError(
                f"Non-finite values (NaN/inf) in {keys} for environment(s) {envs}. Fix the sensor stream, or "
                "set `on_nonfinite_observation='hold'` to repeat the last action for those environments"
                + (" (not possible on the first call after reset(): there is no action to hold yet)."
                   if self.config.on_nonfinite_observation == "hold" else ".")
            )
        return bad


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
