"""Per-frame observation features from LeRobot's own encoders.

One frame is encoded at a time, so the rolling policy can cache features: each control step encodes
only the newest frame, while training encodes all ``n_obs_steps`` frames of a sample at once.
"""

from __future__ import annotations

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionRgbEncoder
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE
from torch import Tensor, nn

from .configuration_rolling_diffusion import RollingDiffusionConfig
from .inference_speedups import set_conv_layout


class RollingObservationEncoder(nn.Module):
    """Concatenates ``observation.state``, image features and ``observation.environment_state``."""

    def __init__(self, config: RollingDiffusionConfig) -> None:
        super().__init__()
        self.image_keys = list(config.image_features)
        self.use_state = config.robot_state_feature is not None
        self.use_env_state = config.env_state_feature is not None
        self.observation_noise_std = config.observation_noise_std
        self.feature_dim = 0
        if self.use_state:
            self.feature_dim += config.robot_state_feature.shape[0]
        if self.use_env_state:
            self.feature_dim += config.env_state_feature.shape[0]
        self.separate_encoders = config.use_separate_rgb_encoder_per_camera
        self.channels_last_inference = config.channels_last_inference
        if self.image_keys:
            n_enc = len(self.image_keys) if self.separate_encoders else 1
            self.rgb_encoder = nn.ModuleList([DiffusionRgbEncoder(config) for _ in range(n_enc)])
            self.feature_dim += self.rgb_encoder[0].feature_dim * len(self.image_keys)

    def train(self, mode: bool = True) -> RollingObservationEncoder:
        """Channels-last convolutions for inference (``eval()``), the default layout for training (see
        ``inference_speedups``)."""
        super().train(mode)
        if self.image_keys and self.channels_last_inference:
            set_conv_layout(self.rgb_encoder, inference=not mode)
        return self

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """Features of frames with any leading dims: inputs ``(*lead, D)`` / ``(*lead, C, H, W)``,
        output ``(*lead, feature_dim)``."""
        feats = []
        if self.use_state:
            feats.append(self._augment(batch[OBS_STATE]))
        if self.image_keys:
            lead = batch[self.image_keys[0]].shape[:-3]
            images = [batch[k].flatten(0, len(lead) - 1) for k in self.image_keys]
            if self.channels_last_inference and not self.training:  # the weights' layout (see train)
                images = [x.contiguous(memory_format=torch.channels_last) for x in images]
            if self.separate_encoders:
                img = [enc(x) for enc, x in zip(self.rgb_encoder, images, strict=True)]
            else:  # one shared encoder: one batched pass over all cameras
                img = self.rgb_encoder[0](torch.cat(images)).chunk(len(images))
            feats.append(torch.cat(img, dim=-1).unflatten(0, lead))
        if self.use_env_state:
            feats.append(self._augment(batch[OBS_ENV_STATE]))
        return torch.cat(feats, dim=-1)

    def _augment(self, x: Tensor) -> Tensor:
        """Training only: one offset per sample (``x``'s first dim), the same for each of its frames, so
        the state looks displaced while its motion between frames stays as recorded."""
        if not self.training or self.observation_noise_std == 0:
            return x
        shape = (x.shape[0], *([1] * (x.ndim - 2)), x.shape[-1])
        return x + self.observation_noise_std * torch.randn(shape, device=x.device, dtype=x.dtype)
