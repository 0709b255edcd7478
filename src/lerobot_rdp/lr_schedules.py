"""A learning-rate schedule LeRobot lacks: constant after the warm-up, then a linear anneal to zero over
the last steps of training.

A constant rate leaves a run's end open, so it can train on past its first budget; a cosine cannot.
Diffusion Policy's cosine still gains most late, as its rate falls to zero. This schedule gets that
final anneal without fixing the rest of the run to one budget: resume a constant-rate run with it and
`--steps` set to the new end. Registered with LeRobot's scheduler choices, so `lerobot-train` takes
`--scheduler.type=constant_then_linear_decay` as it takes its own.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.optim.schedulers import LRSchedulerConfig
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR

CONSTANT_THEN_LINEAR_DECAY = "constant_then_linear_decay"


def constant_then_linear_decay(step: int, num_training_steps: int, num_warmup_steps: int,
                               num_decay_steps: int) -> float:
    """The rate's factor at ``step``: 0 to 1 over the warm-up, 1, then 1 to 0 over the last decay steps."""
    if step < num_warmup_steps:
        return step / max(1, num_warmup_steps)
    decay_start = num_training_steps - num_decay_steps
    if step < decay_start:
        return 1.0
    return max(0.0, (num_training_steps - step) / max(1, num_decay_steps))


@LRSchedulerConfig.register_subclass(CONSTANT_THEN_LINEAR_DECAY)
@dataclass
class ConstantThenLinearDecaySchedulerConfig(LRSchedulerConfig):
    """Linear warm-up, a constant rate, and a linear anneal to zero over the last ``num_decay_steps``."""

    num_warmup_steps: int = 500
    num_decay_steps: int = 0

    def __post_init__(self) -> None:
        for name in ("num_warmup_steps", "num_decay_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"`{name}` must be >= 0, got {getattr(self, name)}.")

    def build(self, optimizer: Optimizer, num_training_steps: int) -> LambdaLR:
        if self.num_warmup_steps + self.num_decay_steps > num_training_steps:
            raise ValueError(
                f"a {self.num_warmup_steps}-step warm-up and a {self.num_decay_steps}-step anneal do not fit "
                f"in {num_training_steps} training steps: lower `num_decay_steps` or raise `--steps`."
            )
        warmup, decay = self.num_warmup_steps, self.num_decay_steps
        return LambdaLR(optimizer, lambda step: constant_then_linear_decay(step, num_training_steps,
                                                                           warmup, decay))
