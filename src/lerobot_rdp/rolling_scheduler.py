"""Rolling diffusion scheduler: per-token noise levels over a sliding window of actions.

Standalone on purpose (imports torch only), in the spirit of diffusers' schedulers, so it can be
reused outside LeRobot. Every token ``w`` of a window of ``W`` actions carries its own diffusion time
``tau_w`` in [0, 1] (0 = clean, 1 = pure noise). Two reparametrisations of one global time ``t``:

* rolling (paper eq. 7): ``tau_w = (w + t) / W``
* init (paper eq. 8):    ``tau_w = clip(w / W + t, 0, 1)``

Both end at ``t = 0`` in ``[0, 1/W, ..., (W-1)/W]``; rolling starts at ``t = 1`` in
``[1/W, ..., 1]``, init at ``t = 1`` in pure noise. After a rolling sweep ``a_0`` is clean; dropping
it and appending fresh noise (``shift``) puts the window back at rolling ``t = 1``.

One control step, with the scales of each step computed once in ``set_timesteps``::

    for c in scheduler.rolling_steps:  # S steps (scheduler.init_steps on the first call: K_init)
        window = scheduler.step_with(model(window, c.tau_from), c, window).prev_sample
    action, window = scheduler.shift(window, torch.randn_like(window[:, 0]))
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

NOISE_SCHEDULES = ("cosine", "squaredcos_cap_v2")
PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    """One message for a setting outside its choices (the policy's config uses it too)."""
    if value not in choices:
        raise ValueError(f"`{name}` must be one of {choices}, got {value!r}.")


def check_noise_shift(noise_shift: float) -> None:
    """One message for a shift that would not give a noise schedule (the policy's config uses it too)."""
    if not (math.isfinite(noise_shift) and noise_shift > 0):
        raise ValueError(f"`noise_shift` must be a finite number > 0 (1 leaves the noise schedule as it is), "
                         f"got {noise_shift}.")


def check_schedule_and_target(noise_schedule: str, prediction_type: str) -> None:
    """Refuse the pairs that cannot give a clean estimate everywhere on [0, 1]."""
    check_choice("noise_schedule", noise_schedule, NOISE_SCHEDULES)
    check_choice("prediction_type", prediction_type, PREDICTION_TYPES)
    if noise_schedule == "cosine" and prediction_type == "epsilon":
        raise ValueError(
            "prediction_type='epsilon' cannot recover the clean action at tau = 1 under the 'cosine' "
            "noise_schedule (alpha(1) = 0). Use prediction_type='sample' or 'v_prediction', or "
            "noise_schedule='squaredcos_cap_v2'."
        )


@dataclass
class RollingStepOutput:
    """Result of one per-token DDIM step."""

    prev_sample: Tensor  # the window at ``tau_to``
    pred_original_sample: Tensor  # the (clipped) clean-window estimate


@dataclass
class StepCoefficients:
    """The per-token scales of one step between two time rows, folded so that a step is a handful of
    elementwise ops: ``x0 = x0_from_sample * sample + x0_from_output * model_output`` (just the output
    under ``prediction_type="sample"``), then ``prev = alpha_to * clip(x0) + prev_from_sample * sample +
    prev_from_output * model_output`` on the moving tokens. ``set_timesteps`` computes them once for
    every step of both phases, so a control step spends no time on the noise schedule."""

    tau_from: Tensor  # (..., W)
    tau_to: Tensor
    x0_from_sample: Tensor  # (..., W, 1), and the same for the four below
    x0_from_output: Tensor
    alpha_to: Tensor
    prev_from_sample: Tensor  # sigma_to times the noise estimate's scale on the sample
    prev_from_output: Tensor  # ... and on the model output
    moving: Tensor  # bool: tau_to < tau_from; other tokens are returned unchanged
    key: tuple[float, ...] | None = None  # tau_from's values, kept on the host (set_timesteps sets it)

    def to(self, device: torch.device | str) -> StepCoefficients:
        tensors = {f: getattr(self, f).to(device) for f in self.__dataclass_fields__ if f != "key"}
        return StepCoefficients(**tensors, key=self.key)


class RollingDiffusionScheduler:
    """Per-token noising and deterministic (DDIM, eta = 0) denoising of a rolling action window.

    Args:
        window_size: number of action tokens ``W`` in the window.
        noise_schedule: ``"cosine"`` (``alpha = cos(pi tau / 2)``, so ``alpha(1) = 0``) or
            ``"squaredcos_cap_v2"`` (Diffusion Policy's discrete DDPM schedule over
            ``num_train_timesteps`` steps, interpolated onto [0, 1]; ``alpha(1) > 0``).
        prediction_type: what the denoiser predicts: ``"epsilon"``, ``"sample"`` or ``"v_prediction"``.
        clip_sample: clip the clean-window estimate to ``[-clip_sample_range, clip_sample_range]``.
        num_inference_steps: rolling steps per emitted action (``S``, network evaluations per action).
        num_init_steps: steps of the init phase that turns pure noise into a rolling window (``K_init``).
        noise_shift: divides the signal-to-noise ratio at every time by ``noise_shift ** 2`` (the
            resolution shift of Hoogeboom et al.'s simple diffusion and of SD3). Above 1, a token keeps
            more of its noise until nearer the window's front, so an action is settled from fresher
            observations; 1 leaves the schedule as it is.
    """

    def __init__(
        self,
        window_size: int,
        noise_schedule: str = "cosine",
        prediction_type: str = "sample",
        clip_sample: bool = True,
        clip_sample_range: float = 1.0,
        num_inference_steps: int = 1,
        num_init_steps: int = 16,
        num_train_timesteps: int = 100,
        noise_shift: float = 1.0,
    ) -> None:
        if window_size < 1:
            raise ValueError(f"window_size must be >= 1, got {window_size}.")
        check_noise_shift(noise_shift)
        self.noise_shift = float(noise_shift)
        check_schedule_and_target(noise_schedule, prediction_type)
        self.window_size = window_size
        self.noise_schedule = noise_schedule
        self.prediction_type = prediction_type
        self.clip_sample = clip_sample
        self.clip_sample_range = clip_sample_range
        self.num_train_timesteps = num_train_timesteps
        self._alphas_cumprod = self._ddpm_alphas_cumprod(num_train_timesteps)
        self.set_timesteps(num_inference_steps, num_init_steps)

    # ----------------------------------------------------------------------------------------- times
    def set_timesteps(self, num_inference_steps: int, num_init_steps: int) -> None:
        """Fix the per-token time vectors of the init and rolling phases once, as diffusers does."""
        if num_inference_steps < 1:
            raise ValueError(f"num_inference_steps (S) must be >= 1, got {num_inference_steps}.")
        if num_init_steps < 1:
            raise ValueError(f"num_init_steps (K_init) must be >= 1, got {num_init_steps}.")
        self.num_inference_steps = num_inference_steps
        self.num_init_steps = num_init_steps
        # (steps + 1, W): row k is the window's times at global time t_k = 1 - k / steps.
        self.rolling_schedule = self.rolling_times(torch.linspace(1.0, 0.0, num_inference_steps + 1))
        self.init_schedule = self.init_times(torch.linspace(1.0, 0.0, num_init_steps + 1))
        # Pin the ends exactly: linspace and float division must not leave 1e-8 of noise on a_0.
        self.rolling_schedule[-1] = self.rolling_times(torch.zeros(()))
        self.init_schedule[-1] = self.rolling_schedule[-1]
        # One StepCoefficients per network evaluation of each phase, in order.
        self.rolling_steps = self._steps(self.rolling_schedule)
        self.init_steps = self._steps(self.init_schedule)

    def _steps(self, schedule: Tensor) -> list[StepCoefficients]:
        steps = [self.coefficients(a, b) for a, b in zip(schedule[:-1], schedule[1:], strict=True)]
        for c in steps:  # a host-side key, so a cache keyed on the row never reads a device tensor back
            c.key = tuple(c.tau_from.tolist())
        return steps

    @property
    def device(self) -> torch.device:
        return self.rolling_schedule.device

    def to(self, device: torch.device | str) -> RollingDiffusionScheduler:
        """Move the schedules and their step coefficients, so sampling on an accelerator copies nothing."""
        self.rolling_schedule = self.rolling_schedule.to(device)
        self.init_schedule = self.init_schedule.to(device)
        self.rolling_steps = [c.to(device) for c in self.rolling_steps]
        self.init_steps = [c.to(device) for c in self.init_steps]
        return self

    def rolling_times(self, t: Tensor) -> Tensor:
        """Paper eq. 7: ``tau_w = (w + t) / W``; ``t`` of any shape, output ``t.shape + (W,)``."""
        w = torch.arange(self.window_size, dtype=torch.float32, device=t.device)
        return (w + t.float().unsqueeze(-1)) / self.window_size

    def init_times(self, t: Tensor) -> Tensor:
        """Paper eq. 8: ``tau_w = clip(w / W + t, 0, 1)``."""
        w = torch.arange(self.window_size, dtype=torch.float32, device=t.device)
        return (w / self.window_size + t.float().unsqueeze(-1)).clamp(0.0, 1.0)

    def sample_training_times(
        self, batch_size: int, p_init: float, device: torch.device | str = "cpu", generator=None,
        at_inference_times: bool = False,
    ) -> Tensor:
        """Draw ``t ~ U(0, 1)`` and, with probability ``p_init``, use the init reparametrisation.

        ``at_inference_times``: draw ``t`` from the steps ``set_timesteps`` fixed instead (each row a
        network evaluation of either phase starts from), so that every sample is one the sampler meets.
        """
        use_init = torch.rand(batch_size, device=device, generator=generator) < p_init
        if at_inference_times:
            rolling, init = self.rolling_schedule[:-1].to(device), self.init_schedule[:-1].to(device)
            pick_rolling = torch.randint(len(rolling), (batch_size,), device=device, generator=generator)
            pick_init = torch.randint(len(init), (batch_size,), device=device, generator=generator)
            return torch.where(use_init.unsqueeze(-1), init[pick_init], rolling[pick_rolling])
        t = torch.rand(batch_size, device=device, generator=generator)
        return torch.where(use_init.unsqueeze(-1), self.init_times(t), self.rolling_times(t))

    # ------------------------------------------------------------------------------------ noise level
    @staticmethod
    def _ddpm_alphas_cumprod(num_train_timesteps: int) -> Tensor:
        """Diffusion Policy's ``squaredcos_cap_v2`` betas (as diffusers builds them), cumulated."""

        def alpha_bar(step: float) -> float:
            return math.cos((step + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = [
            min(1 - alpha_bar((i + 1) / num_train_timesteps) / alpha_bar(i / num_train_timesteps), 0.999)
            for i in range(num_train_timesteps)
        ]
        cumprod = torch.cumprod(1.0 - torch.tensor(betas, dtype=torch.float64), 0)
        return torch.cat([torch.ones(1, dtype=torch.float64), cumprod]).float()  # index 0: clean

    def alpha_sigma(self, tau: Tensor) -> tuple[Tensor, Tensor]:
        """Signal and noise scales at per-token time ``tau`` (``alpha^2 + sigma^2 = 1``)."""
        alpha, sigma = self._base_alpha_sigma(tau)
        if self.noise_shift == 1.0:
            return alpha, sigma
        # SNR / shift^2, keeping alpha^2 + sigma^2 = 1 and both ends (sigma = 0 clean, alpha = 0 noise).
        norm = torch.sqrt(alpha**2 + (self.noise_shift * sigma) ** 2)
        return alpha / norm, self.noise_shift * sigma / norm

    def _base_alpha_sigma(self, tau: Tensor) -> tuple[Tensor, Tensor]:
        if self.noise_schedule == "cosine":
            alpha, sigma = torch.cos(tau * (math.pi / 2)), torch.sin(tau * (math.pi / 2))
            # cos(pi/2) is 4e-8 in float32, not 0: pin the ends so tau = 0 and 1 are exact.
            alpha = torch.where(tau >= 1.0, torch.zeros_like(alpha), alpha)
            sigma = torch.where(tau <= 0.0, torch.zeros_like(sigma), sigma)
            return alpha, sigma
        table = self._alphas_cumprod.to(tau.device)
        pos = tau.clamp(0.0, 1.0) * self.num_train_timesteps
        lo = pos.floor().long().clamp(max=self.num_train_timesteps - 1)
        frac = pos - lo
        abar = table[lo] * (1 - frac) + table[lo + 1] * frac
        return abar.sqrt(), (1 - abar).clamp(min=0.0).sqrt()

    def add_noise(self, original_samples: Tensor, noise: Tensor, tau: Tensor) -> Tensor:
        """Noise each token of ``(B, W, A)`` samples at its own time ``tau`` of shape ``(B, W)``."""
        alpha, sigma = self.alpha_sigma(tau)
        return alpha.unsqueeze(-1) * original_samples + sigma.unsqueeze(-1) * noise

    def get_target(self, original_samples: Tensor, noise: Tensor, tau: Tensor) -> Tensor:
        """The training target for this scheduler's ``prediction_type``."""
        if self.prediction_type == "sample":
            return original_samples
        if self.prediction_type == "epsilon":
            return noise
        alpha, sigma = self.alpha_sigma(tau)
        return alpha.unsqueeze(-1) * noise - sigma.unsqueeze(-1) * original_samples

    # -------------------------------------------------------------------------------------- sampling
    def coefficients(self, tau_from: Tensor, tau_to: Tensor) -> StepCoefficients:
        """The scales of a step from ``tau_from`` to ``tau_to`` (broadcastable to each other)."""
        tau_from, tau_to = torch.broadcast_tensors(tau_from, tau_to.to(tau_from.device))
        alpha, sigma = (x.unsqueeze(-1) for x in self.alpha_sigma(tau_from))
        alpha_to, sigma_to = (x.unsqueeze(-1) for x in self.alpha_sigma(tau_to))
        moving = (tau_to < tau_from).unsqueeze(-1)
        zero, one = torch.zeros_like(alpha), torch.ones_like(alpha)
        # x0 and eps as linear maps of (sample, model_output), from sample = alpha x0 + sigma eps.
        if self.prediction_type == "epsilon":
            x0_s, x0_o = 1 / alpha, -sigma / alpha
            eps_s, eps_o = zero, one
        elif self.prediction_type == "v_prediction":
            x0_s, x0_o = alpha, -sigma
            eps_s, eps_o = sigma, alpha
        else:  # where sigma = 0 the token is clean and no step moves it, so eps is never used there
            safe = sigma.clamp(min=1e-12)
            x0_s, x0_o = zero, one
            eps_s = torch.where(sigma > 0, 1 / safe, zero)
            eps_o = torch.where(sigma > 0, -alpha / safe, zero)
        return StepCoefficients(
            tau_from=tau_from, tau_to=tau_to, x0_from_sample=x0_s, x0_from_output=x0_o,
            alpha_to=torch.where(moving, alpha_to, zero),
            prev_from_sample=torch.where(moving, sigma_to * eps_s, zero),
            prev_from_output=torch.where(moving, sigma_to * eps_o, zero), moving=moving,
        )

    def step(self, model_output: Tensor, tau_from: Tensor, tau_to: Tensor,
             sample: Tensor) -> RollingStepOutput:
        """Move every token from ``tau_from`` to ``tau_to`` (both broadcastable to ``(B, W)``).

        Tokens whose time does not change (the clean and the pure-noise parts of the factorisation)
        are returned unchanged, bit for bit.
        """
        return self.step_with(model_output, self.coefficients(tau_from.to(sample.device), tau_to), sample)

    def step_with(self, model_output: Tensor, coefficients: StepCoefficients,
                  sample: Tensor) -> RollingStepOutput:
        """The deterministic DDIM update (Song et al., "Denoising Diffusion Implicit Models", eq. 12 with
        sigma_t = 0), per token: ``x_to = alpha_to * x0_hat + sigma_to * eps_hat``, from the clean and noise
        estimates of the denoiser's output, each token from its own ``tau_from`` to ``tau_to``: the rolling
        (RDP paper, eq. 7) or init (eq. 8) reparametrisation's rows. Tokens whose time does not change are
        returned unchanged (the clean and pure-noise parts of the factorisation, eqs. 2-6).

        The scales come precomputed (``rolling_steps`` / ``init_steps``, see ``StepCoefficients``): five
        elementwise ops under ``prediction_type="sample"``, seven otherwise."""
        c = coefficients
        if self.prediction_type == "sample":
            x0 = model_output
        else:
            x0 = torch.addcmul(c.x0_from_sample * sample, c.x0_from_output, model_output)
        if self.clip_sample:
            x0 = x0.clamp(-self.clip_sample_range, self.clip_sample_range)
        # eps comes from the unclipped estimate, as in diffusers' DDIM step.
        prev = torch.addcmul(torch.addcmul(c.alpha_to * x0, c.prev_from_sample, sample),
                             c.prev_from_output, model_output)
        return RollingStepOutput(prev_sample=torch.where(c.moving, prev, sample), pred_original_sample=x0)

    def shift(self, window: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
        """Pop the clean first action and append ``noise`` (``(B, A)``) at tau = 1.

        Returns ``(action, new_window)``.
        """
        return window[:, 0], torch.cat([window[:, 1:], noise.unsqueeze(1)], dim=1)
