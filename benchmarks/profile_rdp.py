"""Where an RDP call's time goes, and what each inference shortcut buys, on this machine.

    python benchmarks/profile_rdp.py [--calls 240] [--threads 2]

Each A/B table is measured side by side in one run, calls interleaved in rounds (the VM's speed drifts
between runs), with the same weights on both sides:

1. Image encoder, channels-last (``channels_last_inference=true``, the default) against the default
   layout: p50 / p99 ms of ``obs_encoder`` at batch 1.
2. Keypoints ``select_action`` on standard transformer layers (``adaln_zero`` off: adaLN-Zero's
   modulated layers take none of these shortcuts; table 4 times their own), with the shipped path's
   shortcuts (ReLU feed-forward layers, as configs/pusht_keypoints.json sets; each layer's fused op
   called directly, on weights stored ``(in, out)``-contiguous; scheduler scales precomputed and folded
   in ``set_timesteps``), then with those undone one at a time, each row on top of the one before: GELU
   instead of ReLU; the modules' own ``(out, in)`` weights; the scales computed from the times at each
   step; the ``nn.TransformerEncoder`` modules, which check ~20 conditions in Python before calling that
   op.
3. Keypoints ``select_action`` under the torch profiler: CPU time per call and the share spent inside
   the transformer layers, for the 4-layer denoiser of table 2 and a 2-layer one.
4. Keypoints ``select_action`` with the shipped config's adaLN-Zero layers: their inference path
   (``inference_speedups.adaln_zero_layers``) against the layers' own modules.

Random weights, normalised random observations, ``inference_mode``, the settings of latency.py; the
denoiser of the shipped config, each call on ``--threads`` threads (its ``inference_threads`` is not
applied).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np
import torch
from harness import interleaved, random_observation
from policy_builders import ENCODER, HORIZON, N_ACTION_STEPS, N_OBS_STEPS, OUTPUT, SETTINGS, shipped_fields
from torch import Tensor

from lerobot_rdp import RollingDiffusionConfig, RollingDiffusionPolicy, RollingDiffusionScheduler


def make(setting: str, **overrides) -> RollingDiffusionPolicy:
    """RDP with the denoiser of configs/pusht_<setting>.json. Its ``inference_threads`` is left out, so
    ``--threads`` sets the thread count every call runs on."""
    torch.manual_seed(0)
    arch = {k: v for k, v in shipped_fields(setting).items() if k != "inference_threads"}
    cfg = RollingDiffusionConfig(input_features=SETTINGS[setting], output_features=OUTPUT, device="cpu",
                                 horizon=HORIZON, n_action_steps=N_ACTION_STEPS, n_obs_steps=N_OBS_STEPS,
                                 **ENCODER, **{**arch, **overrides})
    return RollingDiffusionPolicy(cfg).eval()


def print_ab(title: str, times: dict[str, np.ndarray], base: str) -> None:
    ref = np.median(times[base])
    print(f"\n{title}")
    width = max(24, *(len(name) for name in times))
    print(f"{'':<{width}} {'p50 ms':>8} {'p99 ms':>8} {'p50 vs ' + base:>{9 + len(base)}}")
    for name, t in times.items():
        print(f"{name:<{width}} {np.median(t):>8.3f} {np.percentile(t, 99):>8.3f} "
              f"{np.median(t) / ref:>{8 + len(base)}.2f}x")


def cycling(fn: Callable[[dict], object], setting: str) -> Callable[[], object]:
    """``fn`` on the next of 16 fixed random observations of ``setting`` at each call."""
    obs = [random_observation(SETTINGS[setting]) for _ in range(16)]
    count = iter(range(10**9))
    return lambda: fn(obs[next(count) % len(obs)])


def encoder_ab(calls: int) -> dict[str, np.ndarray]:
    policies = {"channels-last": make("image"), "default layout": make("image",
                                                                       channels_last_inference=False)}
    policies["default layout"].load_state_dict(policies["channels-last"].state_dict())
    return interleaved({name: cycling(p.model.obs_encoder, "image") for name, p in policies.items()}, calls)


STANDARD_LAYERS = {"adaln_zero": False, "global_cond": False}  # the layers the shortcuts apply to


def layers_ab(calls: int) -> dict[str, np.ndarray]:
    """The fast path against what it replaced, one change at a time, on the same weights (``make``
    seeds them, and the activation changes no parameter): GELU in the feed-forward layers instead of
    ReLU (a trained policy would need retraining), the weights' layout, the scheduler step fed the times
    instead of precomputed scales (through the ``step_with`` seam), and the ``nn.TransformerEncoder``
    modules instead of the fused op (``inference_layers``)."""
    variants = {"all shortcuts": (), "GELU feed-forward": ("gelu",),
                "+ (out, in) weights": ("gelu", "layout"),
                "+ scales computed per step": ("gelu", "layout", "scales"),
                "+ nn.TransformerEncoder modules": ("gelu", "layout", "scales", "modules")}
    policies = {}
    for name, undo in variants.items():
        older = {"feedforward_activation": "gelu"} if "gelu" in undo else {}  # else the shipped config's
        policy = policies[name] = make("keypoints", **STANDARD_LAYERS, **older)
        den, sched = policy.model.denoiser, policy.model.scheduler
        if "layout" in undo:
            for weight in den.layer_linear_weights():
                weight.data = weight.data.contiguous()
        if "scales" in undo:
            sched.step_with = lambda out, c, x, sched=sched: RollingDiffusionScheduler.step_with(
                sched, out, sched.coefficients(c.tau_from, c.tau_to), x)
        if "modules" in undo:
            den.inference_layers = den.encoder.__call__
    return interleaved({name: cycling(p.select_action, "keypoints") for name, p in policies.items()}, calls)


def adaln_ab(calls: int) -> dict[str, np.ndarray]:
    """adaLN-Zero's inference path against its modules, on the same weights (``make`` seeds them)."""
    if not shipped_fields("keypoints").get("adaln_zero"):
        raise SystemExit("configs/pusht_keypoints.json ships no adaln_zero: table 4 has no layers to time")
    policies = {"inference path": make("keypoints"), "AdaLNZeroLayer modules": make("keypoints")}
    den = policies["AdaLNZeroLayer modules"].model.denoiser
    den.inference_layers = den.encoder.__call__
    return interleaved({name: cycling(p.select_action, "keypoints") for name, p in policies.items()}, calls)


def layer_share(n_layers: int, calls: int) -> tuple[float, float]:
    """(CPU ms per select_action call, fraction inside the transformer layers), under the profiler."""
    policy = make("keypoints", **STANDARD_LAYERS, n_layers=n_layers)
    layers = policy.model.denoiser.inference_layers

    def recorded(x: Tensor, c: Tensor | None = None) -> Tensor:
        with torch.profiler.record_function("rdp.layers"):
            return layers(x, c)

    policy.model.denoiser.inference_layers = recorded
    obs = random_observation(SETTINGS["keypoints"])
    with torch.inference_mode():
        for _ in range(20):
            policy.select_action(obs)
        with torch.profiler.profile() as prof:
            for _ in range(calls):
                policy.select_action(obs)
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    in_layers = sum(e.cpu_time_total for e in events if e.key == "rdp.layers")
    return total / calls / 1e3, in_layers / total


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--calls", type=int, default=240)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    if args.calls < 12:  # interleaved() splits each row's calls into 6 rounds
        p.error(f"--calls must be >= 12 (two per round of 6), got {args.calls}")
    if args.threads < 1:
        p.error(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    print(f"batch 1, {args.threads} threads, {args.calls} calls per row, interleaved")

    print_ab("1. image obs_encoder: convolution layout", encoder_ab(args.calls), "default layout")
    print_ab("2. keypoints select_action: transformer layers and scheduler step", layers_ab(args.calls),
             "+ nn.TransformerEncoder modules")
    print(f"\n3. keypoints select_action under the torch profiler, {args.calls // 2} calls")
    print(f"{'denoiser':<12} {'CPU ms/call':>12} {'in layers':>10} {'ms/layer':>9} {'rest ms':>8}")
    for n_layers in (4, 2):
        ms, share = layer_share(n_layers, args.calls // 2)
        print(f"{n_layers}x128{'':<7} {ms:>12.2f} {share:>9.0%} {ms * share / n_layers:>9.2f} "
              f"{ms * (1 - share):>8.2f}")
    print_ab("4. keypoints select_action: adaLN-Zero layers (the shipped config)", adaln_ab(args.calls),
             "AdaLNZeroLayer modules")


if __name__ == "__main__":
    main()
