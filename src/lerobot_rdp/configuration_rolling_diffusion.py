"""Configuration of the Rolling Diffusion Policy.

Fields that mean what a `DiffusionConfig` field means carry its name (`n_obs_steps`, `horizon`,
`vision_backbone`, `crop_shape`, `prediction_type`, `clip_sample`, `optimizer_lr`, ...), so a LeRobot
user's habits carry over. The RDP-specific knobs are `num_inference_steps` (S, network evaluations per
action), `num_init_steps` (K_init), `p_init`, `noise_schedule` and `noise_shift`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig, AdamWConfig
from lerobot.optim.schedulers import (
    ConstantWithWarmupSchedulerConfig,
    CosineAnnealingWithWarmupSchedulerConfig,
)
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from .lr_schedules import ConstantThenLinearDecaySchedulerConfig
from .rolling_scheduler import check_choice, check_noise_shift, check_schedule_and_target

LOSS_WEIGHTINGS = ("none", "min_snr")
TRAINING_TIMES = ("uniform", "inference")
NONFINITE_POLICIES = ("raise", "hold")
SCHEDULERS = ("cosine", "constant")  # after the linear warm-up
OPTIMIZERS = ("adam", "adamw")
FEEDFORWARD_ACTIVATIONS = ("gelu", "relu")  # the two nn.TransformerEncoderLayer runs through its fused op


@PreTrainedConfig.register_subclass("rolling_diffusion")
@dataclass
class RollingDiffusionConfig(PreTrainedConfig):
    """Rolling Diffusion Policy (RDP) configuration.

    Defaults follow Diffusion Policy's Push-T recipe (horizon 16, 2 observation steps, 84x84 crop,
    ResNet18 from scratch with GroupNorm, lr 1e-4) with a small transformer denoiser.

    Args:
        n_obs_steps: observation frames the denoiser is conditioned on (the newest and the ones before).
        horizon: the window size ``W``: how many future actions are kept, each at its own noise level.
        n_action_steps: actions returned by one ``predict_action_chunk`` call (it rolls the window that
            many times). ``select_action`` always returns exactly one action per call.
        normalization_mapping: normalisation mode per feature type, applied by the processors. ``ENV``
            (e.g. Push-T's keypoints) is min-max scaled like the state and the actions.
        drop_n_last_frames: frames at each episode's end not used as a window's start. 0: the window
            is padded past the end and the loss masks the padding.
        vision_backbone, resize_shape, crop_ratio, crop_shape, crop_is_random,
            pretrained_backbone_weights, use_group_norm, spatial_softmax_num_keypoints,
            use_separate_rgb_encoder_per_camera: the image encoder, LeRobot's ``DiffusionRgbEncoder``,
            with ``DiffusionConfig``'s meaning of each field.
        channels_last_inference: in eval mode, run the encoder's convolutions in channels-last memory
            format, which oneDNN runs faster on a CPU. Training always runs in the default layout and
            saved weights are contiguous.
        dim_model, n_heads, n_layers, dim_feedforward, dropout: the pre-norm transformer denoiser over
            the ``W`` action tokens, with the observation frames as prefix tokens.
        feedforward_activation: ``"gelu"`` or ``"relu"``. ReLU makes a call cheaper on a CPU (GELU's
            erf is the dearest elementwise op of a layer); a change of architecture, so it needs
            retraining. The default stays ``"gelu"``, so checkpoints saved before the field load as
            they were trained.
        diffusion_step_embed_dim: width of each token's diffusion-time embedding.
        global_cond: also add a projection of all ``n_obs_steps`` observation frames, concatenated
            (Diffusion Policy's global conditioning vector), to every action token's input, so each
            token sees the observation directly and not only through attention to the prefix tokens.
            A change of architecture: off by default, so older checkpoints load as they were trained.
        adaln_zero: condition every layer, not only the input: each token's time embedding plus a
            projection of all observation frames scales and shifts the layer's norms and gates its
            residual branches, from zero at initialisation (DiT's adaLN-Zero, the transformer form of
            Diffusion Policy's FiLM). A change of architecture: off by default, so older checkpoints
            load as they were trained; configs/pusht_keypoints.json turns it on.
        noise_schedule: ``"cosine"`` or ``"squaredcos_cap_v2"`` (Diffusion Policy's DDPM schedule over
            ``num_train_timesteps`` steps, mapped onto [0, 1]).
        num_train_timesteps: the discretisation of ``"squaredcos_cap_v2"``.
        noise_shift: divides the schedule's signal-to-noise ratio by ``noise_shift ** 2`` at every time.
            Above 1, each action keeps more noise until nearer the window's front, so it is settled from
            fresher observations. 1 (the default, and what checkpoints saved before the field used)
            leaves the schedule as it is.
        prediction_type: what the denoiser predicts: ``"sample"`` (the clean window), ``"epsilon"`` or
            ``"v_prediction"``.
        clip_sample, clip_sample_range: clip the clean-window estimate to ``[-range, range]`` at each
            step, as diffusers' schedulers do.
        num_inference_steps: ``S``, rolling steps (network evaluations) per emitted action.
        num_init_steps: ``K_init``, network evaluations that turn pure noise into a rolling window on the
            first call after ``reset()``.
        p_init: fraction of training samples drawn from the init reparametrisation (paper eq. 8) instead
            of the rolling one (eq. 7).
        training_times: ``"uniform"`` draws each sample's global time ``t ~ U(0, 1)`` (the paper);
            ``"inference"`` draws it from the rows the sampler visits at this config's
            ``num_inference_steps`` and ``num_init_steps``, so the network learns only noise patterns
            it meets at inference. Another ``S`` or ``K_init`` at inference is then outside what it
            was trained on.
        loss_weighting: ``"none"`` (plain per-token MSE) or ``"min_snr"`` (weight
            ``min(SNR, min_snr_gamma)`` on the clean-action error, expressed for the chosen prediction
            target).
        min_snr_gamma: the cap of ``"min_snr"`` (Hang et al.'s gamma). A larger cap weights the window's
            nearly clean front tokens, from which actions are emitted, more against its middle.
        do_mask_loss_for_padding: leave the padded actions past an episode's end out of the loss.
        observation_noise_std: in training, Gaussian noise of this standard deviation is added to the
            normalised ``observation.state`` and ``observation.environment_state`` (images are left
            as they are), one draw per sample shared by its ``n_obs_steps`` frames, so the motion
            between frames is kept. The policy then also learns the demonstrations' actions from
            states near theirs, which it meets when its own rollout drifts off them. 0 (the default)
            trains on the observations as they are; inference never adds noise.
        num_noise_draws: independent (time, noise) draws per loaded window in one training step. On a
            CPU loading a sample costs more than the denoiser's pass on it, so extra draws add learning
            at little cost per step.
        use_ema: keep an exponential moving average of the weights (Diffusion Policy's ``EMAModel``),
            updated by ``policy.update()`` after every optimizer step; evaluation and checkpoints'
            ``model.safetensors`` use the average. Off beside LeRobot's own ``--ema.enable=true``.
        ema_power, ema_min_decay, ema_max_decay: the average's decay ``1 - n ** -ema_power`` at the
            ``n``-th update, clipped to ``[ema_min_decay, ema_max_decay]``.
        on_nonfinite_observation: ``"raise"`` refuses NaN/inf observations; ``"hold"`` repeats the last
            action it returned for the affected environments and leaves the window untouched.
        inference_threads: torch intra-op threads for ``select_action`` / ``predict_action_chunk`` on the
            CPU (the previous count is restored after each call); ``None`` keeps torch's setting. A
            keypoints-sized policy's ops are too small to split, and at 1 thread its calls skip the
            OpenMP hand-offs that make the tail of a multi-threaded process (benchmarks/latency.py).
            torch's count is process-wide, so torch work in other Python threads sees it during a call.
        training_threads: torch intra-op threads of the training process, set at the first ``forward`` in
            training mode and kept (backward and the optimizer step run after ``forward`` returns, so it
            cannot be scoped to the call); ``None`` keeps torch's setting. On a small CPU, LeRobot's data
            loader workers need the cores more than a keypoints-sized model step does (docs/usage.md).
        flush_denormal: flush subnormal floats (below 1.2e-38) to zero in the training process, set at
            the first ``forward`` in training mode and kept, as ``training_threads`` is. Weights and
            Adam moments of units that stop learning decay into the subnormal range, where x86 runs each
            floating-point operation on them through a slow microcode path, so steps slow down as
            training goes on (benchmarks/subnormal_step.py). The CPU flag is per thread: it covers the
            calling thread and the threads started after it. Inference is left as it is.
        optimizer_name: ``"adam"``, LeRobot's ``AdamConfig`` as its DiffusionPolicy uses, where
            ``optimizer_weight_decay`` is an L2 term in the gradient, or ``"adamw"``, its ``AdamWConfig``
            (the paper's optimizer), where the decay shrinks the weights by ``lr * weight_decay`` a step,
            apart from Adam's per-weight scaling.
        optimizer_lr, optimizer_betas, optimizer_eps, optimizer_weight_decay: the optimizer preset's
            settings.
        scheduler_name: the learning rate after the linear warm-up of ``scheduler_warmup_steps``:
            ``"cosine"`` down to zero at the last step, or ``"constant"`` at ``optimizer_lr``.
        scheduler_warmup_steps: steps of the linear warm-up from zero to ``optimizer_lr``.
        scheduler_decay_steps: with ``"constant"``, the last steps of training over which the rate falls
            linearly to zero, the end a cosine gets without its fixed budget (0: none).
    """

    # Inputs / output structure.
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    # The window is padded (and the loss masked) past an episode's end, so no frame needs dropping.
    drop_n_last_frames: int = 0

    # Vision backbone (the same fields as DiffusionConfig; LeRobot's DiffusionRgbEncoder reads them).
    vision_backbone: str = "resnet18"
    resize_shape: tuple[int, int] | None = None
    crop_ratio: float = 1.0
    crop_shape: tuple[int, int] | None = (84, 84)
    crop_is_random: bool = True
    pretrained_backbone_weights: str | None = None
    use_group_norm: bool = True
    spatial_softmax_num_keypoints: int = 32
    use_separate_rgb_encoder_per_camera: bool = False
    channels_last_inference: bool = True

    # Transformer denoiser over the W action tokens, the observation frames as prefix tokens.
    dim_model: int = 128
    n_heads: int = 4
    n_layers: int = 4
    dim_feedforward: int = 512
    feedforward_activation: str = "gelu"
    dropout: float = 0.0
    diffusion_step_embed_dim: int = 128
    global_cond: bool = False
    adaln_zero: bool = False

    # Rolling diffusion.
    noise_schedule: str = "cosine"
    num_train_timesteps: int = 100
    noise_shift: float = 1.0
    prediction_type: str = "sample"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    num_inference_steps: int = 1
    num_init_steps: int = 16
    p_init: float = 0.1
    training_times: str = "uniform"
    loss_weighting: str = "none"
    min_snr_gamma: float = 5.0
    do_mask_loss_for_padding: bool = True
    num_noise_draws: int = 1
    observation_noise_std: float = 0.0

    # Exponential moving average of the weights (see Args).
    use_ema: bool = True
    ema_power: float = 0.75
    ema_min_decay: float = 0.0
    ema_max_decay: float = 0.9999

    # Inference safety and speed.
    on_nonfinite_observation: str = "raise"
    inference_threads: int | None = None
    training_threads: int | None = None
    flush_denormal: bool = True

    # Training presets.
    optimizer_name: str = "adam"
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    scheduler_name: str = "cosine"
    scheduler_warmup_steps: int = 500
    scheduler_decay_steps: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive(
            "n_obs_steps", "horizon", "n_action_steps", "dim_model", "n_heads", "n_layers",
            "dim_feedforward", "diffusion_step_embed_dim", "num_train_timesteps", "num_noise_draws",
        )
        if not 0.0 <= self.ema_min_decay <= self.ema_max_decay < 1.0:
            raise ValueError(
                f"EMA decays must satisfy 0 <= ema_min_decay <= ema_max_decay < 1, got "
                f"{self.ema_min_decay} and {self.ema_max_decay}."
            )
        if self.ema_power <= 0:
            raise ValueError(f"`ema_power` must be > 0, got {self.ema_power}.")
        for name in ("inference_threads", "training_threads"):
            threads = getattr(self, name)
            if threads is not None and threads < 1:
                raise ValueError(f"`{name}` must be >= 1 (or null to keep torch's thread count), got "
                                 f"{threads}.")
        if self.num_inference_steps < 1:
            raise ValueError(
                f"`num_inference_steps` (S, network evaluations per action) must be >= 1, got "
                f"{self.num_inference_steps}. Use 1 for the paper's one-evaluation-per-action setting."
            )
        if self.num_init_steps < 1:
            raise ValueError(
                f"`num_init_steps` (K_init) must be >= 1, got {self.num_init_steps}. "
                f"A value near `horizon` ({self.horizon}) is a good start."
            )
        if self.n_action_steps > self.horizon:
            raise ValueError(
                f"`n_action_steps` ({self.n_action_steps}) cannot exceed the window `horizon` "
                f"({self.horizon}): raise `horizon` or lower `n_action_steps`."
            )
        check_noise_shift(self.noise_shift)
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"`dropout` is the denoiser's dropout probability and must lie in [0, 1), got "
                             f"{self.dropout}.")
        self._check_finite_nonnegative("observation_noise_std",
                                       "is a standard deviation in normalised units and ")
        if not 0.0 <= self.p_init <= 1.0:
            raise ValueError(f"`p_init` is a probability and must lie in [0, 1], got {self.p_init}.")
        if self.dim_model % self.n_heads != 0:
            raise ValueError(
                f"`dim_model` ({self.dim_model}) must be divisible by `n_heads` ({self.n_heads})."
            )
        check_schedule_and_target(self.noise_schedule, self.prediction_type)
        self._check_choice("loss_weighting", LOSS_WEIGHTINGS)
        if not (math.isfinite(self.min_snr_gamma) and self.min_snr_gamma > 0):
            raise ValueError(f"`min_snr_gamma` caps the SNR weight and must be finite and positive, got "
                             f"{self.min_snr_gamma}.")
        self._check_choice("training_times", TRAINING_TIMES)
        self._check_choice("on_nonfinite_observation", NONFINITE_POLICIES)
        self._check_choice("feedforward_activation", FEEDFORWARD_ACTIVATIONS)
        self._check_choice("scheduler_name", SCHEDULERS)
        if self.scheduler_decay_steps < 0:
            raise ValueError(f"`scheduler_decay_steps` must be >= 0, got {self.scheduler_decay_steps}.")
        if self.scheduler_decay_steps and self.scheduler_name != "constant":
            raise ValueError(f"`scheduler_decay_steps` anneals a constant rate; the {self.scheduler_name!r} "
                             "schedule already decays. Set `scheduler_name=constant` or drop it.")
        self._check_choice("optimizer_name", OPTIMIZERS)
        self._check_finite_nonnegative("optimizer_weight_decay")
        if not self.vision_backbone.startswith("resnet"):
            raise ValueError(f"`vision_backbone` must be a torchvision ResNet, got {self.vision_backbone!r}.")
        if self.use_group_norm and self.pretrained_backbone_weights:
            raise ValueError(
                "`use_group_norm=true` would replace the BatchNorm layers of the pretrained "
                f"{self.pretrained_backbone_weights!r} weights. Set `use_group_norm=false` with pretrained "
                "weights, or `pretrained_backbone_weights=null` to train from scratch."
            )
        if not 0 < self.crop_ratio <= 1.0:
            raise ValueError(f"`crop_ratio` must be in (0, 1], got {self.crop_ratio}.")
        if self.resize_shape is not None:
            self.crop_shape = (
                (int(self.resize_shape[0] * self.crop_ratio), int(self.resize_shape[1] * self.crop_ratio))
                if self.crop_ratio < 1.0
                else None
            )
        if self.crop_shape is not None and min(self.crop_shape) <= 0:
            raise ValueError(f"`crop_shape` must have positive dimensions, got {self.crop_shape}.")

    def _check_positive(self, *names: str) -> None:
        for name in names:
            if getattr(self, name) < 1:
                raise ValueError(f"`{name}` must be >= 1, got {getattr(self, name)}.")

    def _check_finite_nonnegative(self, name: str, meaning: str = "") -> None:
        value = getattr(self, name)
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"`{name}` {meaning}must be finite and >= 0, got {value}.")

    def _check_choice(self, name: str, choices: tuple[str, ...]) -> None:
        check_choice(name, getattr(self, name), choices)

    # --------------------------------------------------------------------------------- LeRobot API
    def get_optimizer_preset(self) -> AdamConfig | AdamWConfig:
        optimizer = AdamWConfig if self.optimizer_name == "adamw" else AdamConfig
        return optimizer(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
        )

    def get_scheduler_preset(
        self,
    ) -> (CosineAnnealingWithWarmupSchedulerConfig | ConstantWithWarmupSchedulerConfig
          | ConstantThenLinearDecaySchedulerConfig):
        """Linear warm-up, then ``"cosine"`` to zero over the rest of training (the curve of diffusers'
        ``cosine`` schedule, which Diffusion Policy uses, built by LeRobot without diffusers) or
        ``"constant"``, leaving the averaging to the EMA, with an optional linear anneal at the end."""
        if self.scheduler_name == "constant" and self.scheduler_decay_steps:
            return ConstantThenLinearDecaySchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps,
                                                          num_decay_steps=self.scheduler_decay_steps)
        if self.scheduler_name == "constant":
            return ConstantWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)
        return CosineAnnealingWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        """Refuse feature sets the policy can't use, saying what to change."""
        action = self.action_feature
        if action is None:
            raise ValueError(
                f"RDP needs an '{ACTION}' output feature; got output features "
                f"{list(self.output_features or {})}. Train on a dataset with an '{ACTION}' column."
            )
        if len(action.shape) != 1:
            raise ValueError(f"'{ACTION}' must be a flat vector, got shape {tuple(action.shape)}.")
        for key, ft in (self.input_features or {}).items():
            if ft.type is FeatureType.STATE and key != OBS_STATE:
                raise ValueError(
                    f"Unsupported state feature '{key}': RDP reads the robot state from '{OBS_STATE}' only. "
                    f"Rename it with `--rename_map` or drop it from the input features."
                )
            if ft.type not in (FeatureType.STATE, FeatureType.ENV, FeatureType.VISUAL):
                raise ValueError(f"Unsupported input feature '{key}' of type {ft.type}.")
        if self.robot_state_feature is None and self.env_state_feature is None and not self.image_features:
            raise ValueError(
                f"RDP needs at least one observation: '{OBS_STATE}', '{OBS_ENV_STATE}' or an image "
                f"('observation.image*'). Got input features {list(self.input_features or {})}."
            )
        for key, ft in self.image_features.items():
            if len(ft.shape) != 3 or ft.shape[0] != 3:
                raise ValueError(
                    f"Image feature '{key}' must be channel-first RGB (3, H, W), got shape {tuple(ft.shape)}."
                )
            if self.resize_shape is None and self.crop_shape is not None and (
                self.crop_shape[0] > ft.shape[1] or self.crop_shape[1] > ft.shape[2]
            ):
                raise ValueError(
                    f"`crop_shape` {tuple(self.crop_shape)} does not fit inside '{key}' of shape "
                    f"{tuple(ft.shape)}: lower `crop_shape` or set `resize_shape`."
                )
        shapes = {tuple(ft.shape) for ft in self.image_features.values()}
        if len(shapes) > 1:
            raise ValueError(f"All images must share one shape, got {sorted(shapes)}.")

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        """The window starts at the current step: ``a_t ... a_{t+W-1}``."""
        return list(range(self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None
