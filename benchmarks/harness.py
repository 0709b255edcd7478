"""Timing harness shared by the benchmarks and the demo: timed ``select_action`` calls, network
evaluations counted by a forward hook, pacing like a control loop, the machine's own jitter.

On an accelerator every call is timed to a synchronize, so its time is the whole compute.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from torch import Tensor, nn
from tqdm import tqdm


@dataclass
class Result:
    name: str
    description: str
    params: int
    denoiser_params: int
    first_call_ms: float
    first_call_nfe: int
    steady_ms: list[float]  # one entry per steady-state select_action call
    steady_nfe: list[int]
    warmup_ms: list[float] = field(default_factory=list)
    load_avg_1min: float = 0.0  # after the run: a busy machine inflates the tails

    def stat(self, key: str) -> float:
        x = np.asarray(self.steady_ms)
        return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)), "max": float(x.max()),
                "mean": float(x.mean()), "nfe": sum(self.steady_nfe) / len(self.steady_nfe)}[key]


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def random_observation(features: dict[str, PolicyFeature], device: str = "cpu") -> dict[str, Tensor]:
    """Normalised observations: images ~ N(0, 1) (MEAN_STD), states ~ U(-1, 1) (MIN_MAX)."""
    return {k: torch.randn(1, *ft.shape, device=device) if ft.type is FeatureType.VISUAL
            else torch.rand(1, *ft.shape, device=device) * 2 - 1
            for k, ft in features.items()}


def synchronizer(device: str) -> Callable[[], None]:
    """What waits for the device's queued work, so a call's time is its whole compute; resolved once, out
    of the timed window (nothing to wait for on the CPU)."""
    if torch.device(device).type == "cuda":
        return lambda: torch.cuda.synchronize(device)
    return lambda: None


def sleep_out_tick(elapsed: float, period: float) -> None:
    """Sleep for the rest of a control tick of ``period`` s (none when back to back, or on an overrun)."""
    if period > 0 and elapsed < period:
        time.sleep(period - elapsed)


def timed_calls(policy: nn.Module, counter: list[int], features: dict[str, PolicyFeature], n: int,
                bar: tqdm, period: float = 0.0, device: str = "cpu") -> tuple[list[float], list[int]]:
    """``n`` select_action calls; per-call wall time (ms) and network evaluations. ``period`` > 0: one
    call per tick, sleeping out the rest of it (an overrun starts the next tick at once)."""
    times, nfes = [], []
    synchronize = synchronizer(device)
    for _ in range(n):
        tick = time.perf_counter()  # the tick holds the observation's making too, as a robot's would
        obs = random_observation(features, device)
        synchronize()
        before = counter[0]
        start = time.perf_counter()
        policy.select_action(obs)
        synchronize()  # an accelerator's action is ready only now
        end = time.perf_counter()
        times.append((end - start) * 1e3)
        nfes.append(counter[0] - before)
        bar.update(1)
        sleep_out_tick(end - tick, period)
    return times, nfes


def benchmark(name: str, description: str, policy: nn.Module, denoiser: nn.Module,
              features: dict[str, PolicyFeature], warmup: int, steady: int, period: float = 0.0,
              device: str = "cpu") -> Result:
    policy.eval()
    counter = [0]
    hook = denoiser.register_forward_hook(lambda *_: counter.__setitem__(0, counter[0] + 1))
    with torch.inference_mode(), tqdm(total=warmup + 1 + steady, desc=f"{name:>14}", leave=False) as bar:
        policy.reset()
        warm_ms, _ = timed_calls(policy, counter, features, warmup, bar, period, device)
        policy.reset()
        first_ms, first_nfe = timed_calls(policy, counter, features, 1, bar, period, device)
        steady_ms, steady_nfe = timed_calls(policy, counter, features, steady, bar, period, device)
    hook.remove()
    return Result(name, description, n_params(policy), n_params(denoiser), first_ms[0], first_nfe[0],
                  steady_ms, steady_nfe, warm_ms, round(os.getloadavg()[0], 2))


def machine_jitter(median_ms: float, n: int, period: float = 0.0, device: str = "cpu") -> dict[str, float]:
    """p50 / p99 of a fixed workload (a loop of 256x256 matmuls) sized to ``median_ms``, timed like the
    policies (``n`` calls, same pacing). The same work every call: its tail is the machine's, not a
    policy's, and says how far below a p99 target a policy's median has to sit on this machine."""
    a = torch.randn(256, 256, device=device)
    synchronize = synchronizer(device)

    def work(k: int) -> float:
        synchronize()
        start = time.perf_counter()
        for _ in range(k):
            torch.mm(a, a)
        synchronize()
        return (time.perf_counter() - start) * 1e3

    per_matmul = float(np.median([work(20) for _ in range(15)])) / 20
    k = max(1, round(median_ms / per_matmul))
    for _ in range(3):  # refine on the median of whole calls, as they will be timed
        k = max(1, round(k * median_ms / float(np.median([work(k) for _ in range(25)]))))
    times = []
    for _ in range(n):
        times.append(work(k))
        sleep_out_tick(times[-1] / 1e3, period)
    x = np.asarray(times)
    return {"matmuls": k, "p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max())}


def machine_info(threads: int, device: str = "cpu") -> dict[str, str | int | float]:
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor() or "unknown")
    accelerator = torch.cuda.get_device_name(device) if torch.device(device).type == "cuda" else "none"
    return {"date": dt.date.today().isoformat(), "cpu": cpu, "device": device,
            "accelerator": accelerator,
            "logical_cpus": os.cpu_count() or 0,
            "load_avg_1min": round(os.getloadavg()[0], 2), "torch": torch.__version__,
            "threads": threads, "python": platform.python_version()}


def interleaved(fns: dict[str, Callable[[], object]], calls: int, rounds: int = 6,
                grad: bool = False) -> dict[str, np.ndarray]:
    """Per-call ms of each function, ``calls`` each, alternating in ``rounds`` blocks after a warm-up.
    Each round starts with the next function, so none always runs first (that one runs measurably slower
    on this VM). Under ``inference_mode`` unless ``grad`` (training updates)."""
    times = {name: [] for name in fns}
    names = list(fns)
    with contextlib.nullcontext() if grad else torch.inference_mode():
        for fn in fns.values():
            for _ in range(5):
                fn()
        for r in range(rounds):
            for name in names[r % len(names):] + names[:r % len(names)]:
                fn = fns[name]
                for _ in range(calls // rounds):
                    t0 = time.perf_counter()
                    fn()
                    times[name].append((time.perf_counter() - t0) * 1e3)
    return {k: np.asarray(v) for k, v in times.items()}

