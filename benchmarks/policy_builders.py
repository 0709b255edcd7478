"""The policies the latency benchmarks compare, built the same way for every setting: RDP with the
shipped config's denoiser, and LeRobot's DiffusionPolicy at Push-T size and at RDP's denoiser size."""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch
from harness import n_params
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from torch import nn

from lerobot_rdp import RollingDiffusionConfig, RollingDiffusionPolicy

HORIZON, N_ACTION_STEPS, N_OBS_STEPS = 16, 8, 2
ENCODER = dict(crop_shape=(84, 84), use_group_norm=True, pretrained_backbone_weights=None,
               spatial_softmax_num_keypoints=32, use_separate_rgb_encoder_per_camera=False)
SETTINGS: dict[str, dict[str, PolicyFeature]] = {
    "image": {"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
              "observation.state": PolicyFeature(FeatureType.STATE, (2,))},
    "keypoints": {"observation.state": PolicyFeature(FeatureType.STATE, (2,)),
                  "observation.environment_state": PolicyFeature(FeatureType.ENV, (16,))},
}
POLICIES = ["RDP", "DP-DDIM10", "DP-DDPM100", "DP-DDIM10-small"]
OUTPUT = {"action": PolicyFeature(FeatureType.ACTION, (2,))}
# RDP's denoiser and inference threads as shipped for each setting (configs/pusht_<setting>.json); the
# rest is the default.
SHIPPED_FIELDS = ("dim_model", "n_heads", "n_layers", "dim_feedforward", "feedforward_activation",
                  "diffusion_step_embed_dim", "inference_threads", "global_cond", "adaln_zero")
CONFIGS = Path(__file__).resolve().parents[1] / "configs"



def shipped_fields(setting: str) -> dict[str, int | str]:
    path = CONFIGS / f"pusht_{setting}.json"
    policy = json.loads(path.read_text())["policy"] if path.exists() else {}
    return {k: policy[k] for k in SHIPPED_FIELDS if k in policy}


def make_rdp(features: dict[str, PolicyFeature], arch: dict[str, int | str],
             device: str = "cpu", horizon: int = HORIZON) -> tuple[nn.Module, nn.Module]:
    cfg = RollingDiffusionConfig(input_features=features, output_features=OUTPUT, device=device,
                                 horizon=horizon, n_action_steps=N_ACTION_STEPS, n_obs_steps=N_OBS_STEPS,
                                 **ENCODER, **arch)
    policy = RollingDiffusionPolicy(cfg).to(device)
    policy.set_inference_steps(1)  # S = 1 (already the default); K_init stays at the config's 16
    return policy, policy.model.denoiser


def make_dp(features: dict[str, PolicyFeature], scheduler: str, steps: int,
            down_dims: tuple[int, ...] = (512, 1024, 2048),
            device: str = "cpu") -> tuple[nn.Module, nn.Module]:
    cfg = DiffusionConfig(input_features=features, output_features=OUTPUT, device=device,
                          horizon=HORIZON, n_action_steps=N_ACTION_STEPS, n_obs_steps=N_OBS_STEPS,
                          drop_n_last_frames=HORIZON - N_ACTION_STEPS - N_OBS_STEPS + 1,
                          down_dims=down_dims, noise_scheduler_type=scheduler, num_train_timesteps=100,
                          num_inference_steps=steps, **ENCODER)
    policy = DiffusionPolicy(cfg).to(device)
    if hasattr(policy.diffusion, "rgb_encoder"):  # the same conv layout as RDP's eval mode
        policy.diffusion.rgb_encoder.to(memory_format=torch.channels_last)
        policy.diffusion.rgb_encoder.register_forward_pre_hook(
            lambda _, args: (args[0].contiguous(memory_format=torch.channels_last), *args[1:]))
    return policy, policy.diffusion.unet


def matched_down_dims(features: dict[str, PolicyFeature], target: int) -> tuple[int, int, int]:
    """(b, 2b, 4b), b a multiple of n_groups = 8, whose U-Net size is closest to ``target``."""
    best, best_gap = (8, 16, 32), math.inf
    for base in range(8, 257, 8):
        dims = (base, 2 * base, 4 * base)
        size = n_params(make_dp(features, "DDIM", 10, dims)[1])
        if abs(size - target) < best_gap:
            best, best_gap = dims, abs(size - target)
        if size > target:
            break
    return best
