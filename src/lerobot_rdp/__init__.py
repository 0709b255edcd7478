"""Rolling Diffusion Policy for LeRobot.

Importing this package registers the ``rolling_diffusion`` policy type with LeRobot.
"""

from .configuration_rolling_diffusion import RollingDiffusionConfig
from .modeling_rolling_diffusion import RollingDiffusionPolicy
from .processor_rolling_diffusion import make_rolling_diffusion_pre_post_processors
from .rolling_scheduler import RollingDiffusionScheduler

__all__ = [
    "RollingDiffusionConfig",
    "RollingDiffusionPolicy",
    "RollingDiffusionScheduler",
    "make_rolling_diffusion_pre_post_processors",
]
