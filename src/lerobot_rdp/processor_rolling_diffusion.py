"""Pre/post-processors: LeRobot's standard pipeline (rename, batch, device, normalise / unnormalise).

Kept as its own module because LeRobot's factory looks for
``make_rolling_diffusion_pre_post_processors`` in the sibling ``processor_*`` module.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_rolling_diffusion import RollingDiffusionConfig


def make_rolling_diffusion_pre_post_processors(
    config: RollingDiffusionConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The same pipelines as DiffusionPolicy's: the policy itself sees normalised tensors only."""
    return make_default_pre_post_processors(config, dataset_stats)
