"""Where an RDP call's time goes, and what the channels-last encoder buys, on this machine.

    python benchmarks/profile_rdp.py [--calls 240] [--threads 2]

Two tables, each measured side by side in one run (the VM's speed drifts between runs):

1. Image encoder, channels-last (``channels_last_inference=true``, the default) against the default
   layout: the same weights, calls interleaved in rounds, p50 / p99 ms of ``obs_encoder`` at batch 1.
2. Keypoints ``select_action`` under the torch profiler: total CPU time per call and the share spent
   inside the transformer layers (``aten::_transformer_encoder_layer_fwd``), for the shipped 4-layer
   denoiser and a 2-layer one.

Random weights, normalised random observations, ``inference_mode``, the settings of latency.py.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from latency import ENCODER, HORIZON, N_ACTION_STEPS, N_OBS_STEPS, OUTPUT, SETTINGS, random_observation

from lerobot_rdp import RollingDiffusionConfig, RollingDiffusionPolicy


def make(setting: str, **overrides) -> RollingDiffusionPolicy:
    torch.manual_seed(0)
    cfg = RollingDiffusionConfig(input_features=SETTINGS[setting], output_features=OUTPUT, device="cpu",
                                 horizon=HORIZON, n_action_steps=N_ACTION_STEPS, n_obs_steps=N_OBS_STEPS,
                                 **ENCODER, **overrides)
    return RollingDiffusionPolicy(cfg).eval()


def encoder_ab(calls: int, rounds: int = 6) -> dict[str, np.ndarray]:
    policies = {"channels-last": make("image"), "default layout": make("image", channels_last_inference=False)}
    policies["default layout"].load_state_dict(policies["channels-last"].state_dict())
    times = {name: [] for name in policies}
    with torch.inference_mode():
        for p in policies.values():  # warm-up
            for _ in range(5):
                p.obs_encoder(random_observation(SETTINGS["image"]))
        for _ in range(rounds):
            for name, p in policies.items():
                for _ in range(calls // rounds):
                    obs = random_observation(SETTINGS["image"])
                    t0 = time.perf_counter()
                    p.obs_encoder(obs)
                    times[name].append((time.perf_counter() - t0) * 1e3)
    return {k: np.asarray(v) for k, v in times.items()}


def layer_share(n_layers: int, calls: int) -> tuple[float, float]:
    """(CPU ms per select_action call, fraction inside the transformer layers), under the profiler."""
    policy = make("keypoints", n_layers=n_layers)
    obs = random_observation(SETTINGS["keypoints"])
    with torch.inference_mode():
        for _ in range(20):
            policy.select_action(obs)
        with torch.profiler.profile() as prof:
            for _ in range(calls):
                policy.select_action(obs)
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    layers = sum(e.cpu_time_total for e in events if e.key == "aten::_transformer_encoder_layer_fwd")
    return total / calls / 1e3, layers / total


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--calls", type=int, default=240)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    times = encoder_ab(args.calls)
    base = np.median(times["default layout"])
    print(f"image obs_encoder, batch 1, {args.threads} threads, interleaved")
    print(f"{'layout':<16} {'p50 ms':>8} {'p99 ms':>8} {'p50 vs default':>15}")
    for name, t in times.items():
        print(f"{name:<16} {np.median(t):>8.2f} {np.percentile(t, 99):>8.2f} {np.median(t) / base:>14.2f}x")

    print(f"\nkeypoints select_action under the torch profiler, {args.calls // 2} calls")
    print(f"{'denoiser':<12} {'CPU ms/call':>12} {'in layers':>10} {'ms/layer':>9} {'rest ms':>8}")
    for n_layers in (4, 2):
        ms, share = layer_share(n_layers, args.calls // 2)
        print(f"{n_layers}x128{'':<7} {ms:>12.2f} {share:>9.0%} {ms * share / n_layers:>9.2f} "
              f"{ms * (1 - share):>8.2f}")


if __name__ == "__main__":
    main()
