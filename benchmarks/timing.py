"""Steady-state ``select_action`` latency of a policy, shared by the demo and the quality benchmark."""

from __future__ import annotations

import time

import numpy as np
import torch

from lerobot_rdp import RollingDiffusionPolicy


def select_action_latencies_ms(policy: RollingDiffusionPolicy, calls: int = 300, threads: int = 2) -> np.ndarray:
    """Per-call latency (ms) at batch 1 on normalised random inputs, the one-off init call excluded."""
    torch.set_num_threads(threads)
    policy.eval().reset()
    obs = {k: torch.rand(1, *ft.shape) * 2 - 1 for k, ft in policy.config.input_features.items()}
    times = []
    with torch.inference_mode():
        policy.select_action(obs)  # the init phase (K_init evaluations), once per episode
        for _ in range(calls):
            t0 = time.perf_counter()
            policy.select_action(obs)
            times.append((time.perf_counter() - t0) * 1e3)
    return np.asarray(times)
