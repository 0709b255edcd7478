"""The math of RDP: the training loss and one sweep of the window, with no episode state.

``RollingDiffusionPolicy`` wraps this with LeRobot's protocol (``select_action``, ``reset``, input
checks); the window and the observation history live in ``RollingState``. This split mirrors
LeRobot's ``DiffusionPolicy`` / ``DiffusionModel``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from .configuration_rolling_diffusion import RollingDiffusionConfig
from .denoiser import RollingTransformerDenoiser
from .observation_encoder import RollingObservationEncoder
from .rolling_scheduler import RollingDiffusionScheduler, StepCoefficients
from .torch_compat import weights_version


class RollingDiffusionModel(nn.Module):
    """Observation encoder, per-token-time denoiser and rolling scheduler."""

    def __init__(self, config: RollingDiffusionConfig) -> None:
        super().__init__()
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
            global_cond=config.global_cond,
            adaln_zero=config.adaln_zero,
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
            noise_shift=config.noise_shift,
        )
        self._time_emb_cache: dict[tuple, Tensor] = {}
        self._time_emb_weights: tuple = ()

    # ----------------------------------------------------------------------------------- training
    def compute_loss(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Per-token MSE of windows noised at their own rolling/init times, ``num_noise_draws`` draws
        of (time, noise) per window: the observation is encoded once and shared by its draws."""
        actions = batch[ACTION]
        draws = self.config.num_noise_draws
        cond = self.obs_encoder(batch)  # (B, n_obs, F)
        pad = batch.get("action_is_pad") if self.config.do_mask_loss_for_padding else None
        if draws > 1:
            cond, actions = cond.repeat_interleave(draws, 0), actions.repeat_interleave(draws, 0)
            pad = None if pad is None else pad.repeat_interleave(draws, 0)
        tau = self.scheduler.sample_training_times(
            actions.shape[0], self.config.p_init, actions.device,
            at_inference_times=self.config.training_times == "inference",
        )
        noise = torch.randn_like(actions)
        pred = self.denoiser(self.scheduler.add_noise(actions, noise, tau), tau, cond)
        target = self.scheduler.get_target(actions, noise, tau)
        token_loss = F.mse_loss(pred, target, reduction="none").mean(-1)  # (B * draws, W)

        mask = tau > 0  # a token at tau = 0 is already clean: nothing to predict
        if pad is not None:
            mask = mask & ~pad
        weight = mask.float() * self._loss_weight(tau)
        per_sample = (token_loss * weight).sum(1) / weight.sum(1).clamp_min(1e-8)
        per_sample = per_sample.view(-1, draws).mean(1)
        loss = per_sample if reduction == "none" else per_sample.mean()
        return loss, {"masked_fraction": 1.0 - mask.float().mean().item()}

    def _loss_weight(self, tau: Tensor) -> Tensor:
        """Min-SNR weighting (Hang et al.), capped at ``min_snr_gamma``, expressed for the prediction
        target, or uniform."""
        if self.config.loss_weighting == "none":
            return torch.ones_like(tau)
        alpha, sigma = self.scheduler.alpha_sigma(tau)
        snr = alpha**2 / sigma.clamp_min(1e-4) ** 2
        # Min-SNR puts min(SNR, gamma) on the clean-action MSE; each target's MSE is that times these.
        per_target = {"sample": torch.ones_like(snr), "epsilon": snr, "v_prediction": snr + 1}
        capped = snr.clamp(max=self.config.min_snr_gamma)
        return capped / per_target[self.config.prediction_type].clamp_min(1e-8)

    # ---------------------------------------------------------------------------------- inference
    def sweep(self, window: Tensor, cond: Tensor, init: bool) -> tuple[Tensor, Tensor]:
        """One phase: the init phase (``K_init`` evaluations, from pure noise) or a rolling sweep (``S``),
        each ending with token ``w`` at ``tau = w / W``. Returns the window and the last clean-window
        estimate."""
        if self.scheduler.device != cond.device:  # once per device (and after set_timesteps)
            self.scheduler.to(cond.device)
        prediction = window
        for coefficients in self.scheduler.init_steps if init else self.scheduler.rolling_steps:
            out = self.denoiser(window, coefficients.tau_from.expand(window.shape[0], -1), cond,
                                self._time_embedding(coefficients, window))
            step = self.scheduler.step_with(out, coefficients, window)
            window, prediction = step.prev_sample, step.pred_original_sample
        return window, prediction

    def _time_embedding(self, step: StepCoefficients, like: Tensor) -> Tensor | None:
        """The time embedding ``(1, W, D)`` of one step's row ``tau_from``, cached at inference: the same
        rows come back every call. The key holds the row's values (``step.key``, the scheduler's host-side
        copy, so an accelerator never syncs for it) and the embedding weights' storage and version
        counters, so training steps, ``load_state_dict`` or ``.to()`` invalidate it."""
        if self.training or torch.is_grad_enabled():
            return None
        weights = weights_version(self.denoiser.time_embed.parameters())
        if weights is None:  # no version counter: the cache could not tell stale weights
            return None
        key = (step.key, like.device, like.dtype)
        if weights != self._time_emb_weights:
            self._time_emb_cache, self._time_emb_weights = {}, weights
        if key not in self._time_emb_cache:
            self._time_emb_cache[key] = self.denoiser.embed_time(step.tau_from[None].to(like.dtype))
        return self._time_emb_cache[key]
