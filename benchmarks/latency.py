"""Per-call latency of Rolling Diffusion Policy (RDP) vs LeRobot's DiffusionPolicy (DP) on CPU.

Run (from the repository root, in the project's venv)::

    python benchmarks/latency.py [--settings image keypoints] [--calls 400] [--threads 2] \
        [--dp-ddpm-chunks 3] [--rate HZ] [--device cpu] [--out-dir benchmarks/results]
    # quick smoke test: --calls 24 --dp-ddpm-chunks 1 (--warmup N and --policies ... trim it further)

Time it on a quiet machine: with --threads equal to the free cores, any other busy process makes
OpenMP threads wait on each other and calls run tens of times slower.

Settings: "image" (Push-T image: observation.image (3, 96, 96) + observation.state (2,)) and
"keypoints" (observation.state (2,) + observation.environment_state (16,)); action (2,) in both.
Policies, all with the same observation encoder (ResNet18 from scratch, GroupNorm, 84x84 centre crop in
eval, 32 spatial-softmax keypoints) and horizon 16 / n_action_steps 8 / n_obs_steps 2:
RDP (S = 1 evaluation per action, K_init = 16, the denoiser and inference_threads of
configs/pusht_<setting>.json), DP DDIM-10 and DP DDPM-100 at Push-T size (down_dims (512, 1024,
2048)), and DP DDIM-10 with down_dims shrunk until its U-Net has about as many parameters as RDP's denoiser ("matched"). The encoder's
convolutions run channels-last in every policy (RDP does so in eval mode; the benchmark converts DP's
encoder the same way).

Measured per policy: network evaluations (NFE) per action, counted by a forward hook on the denoiser
(RDP: ``policy.model.denoiser``; DP: ``policy.diffusion.unet``); ``select_action`` latency p50 / p99 / max
over the steady-state calls; mean compute per action; the first call after ``reset()`` (RDP's one-off
init phase) separately; parameter counts; and the machine's own jitter: the p99 / p50 of a fixed
workload sized to RDP's back-to-back median, timed the same way (paced too, under ``--rate``).
Protocol: each setting in a fresh process, random weights (seeded), eval(), inference_mode, B = 1,
``--threads`` torch threads, on ``--device`` (cpu by default; on an accelerator every call is timed up
to a synchronize, so its time is the whole compute); reset + warm-up calls, then reset again and time
every call.
Normalised random observations go straight into ``select_action`` (LeRobot's processors are skipped:
they cost the same for every policy). By default the calls run back to back; ``--rate HZ`` paces them
like a control loop (sleep until the next tick, as ``lerobot-rollout`` does at ``--fps``), which lets the
CPU idle between calls and is slower on a VM. Writes OUT_DIR/latency_<setting>.json (raw per-call
latencies included) and OUT_DIR/latency.png; a paced run adds ``_<HZ>hz`` to the names, ``--threads``
other than 2 adds ``_<N>thr``, a device other than the CPU adds ``_<type>`` (``_cuda``), and a plot of
one setting is named after it.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig  # noqa: E402
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: E402
from torch import Tensor, nn  # noqa: E402
from tqdm import tqdm  # noqa: E402

from lerobot_rdp import RollingDiffusionConfig, RollingDiffusionPolicy  # noqa: E402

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
                  "diffusion_step_embed_dim", "inference_threads")
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def shipped_fields(setting: str) -> dict[str, int | str]:
    path = CONFIGS / f"pusht_{setting}.json"
    policy = json.loads(path.read_text())["policy"] if path.exists() else {}
    return {k: policy[k] for k in SHIPPED_FIELDS if k in policy}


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


def make_rdp(features: dict[str, PolicyFeature], arch: dict[str, int | str],
             device: str = "cpu") -> tuple[nn.Module, nn.Module]:
    cfg = RollingDiffusionConfig(input_features=features, output_features=OUTPUT, device=device,
                                 horizon=HORIZON, n_action_steps=N_ACTION_STEPS, n_obs_steps=N_OBS_STEPS,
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


def run_setting(setting: str, args: argparse.Namespace) -> tuple[list[Result], list[str], dict[str, float]]:
    feats = SETTINGS[setting]
    steady = math.ceil(args.calls / N_ACTION_STEPS) * N_ACTION_STEPS  # whole chunks: exact DP NFE/action
    ddpm_steady = args.dp_ddpm_chunks * N_ACTION_STEPS
    torch.manual_seed(args.seed)
    dev = args.device
    rdp, rdp_den = make_rdp(feats, shipped_fields(setting), dev)
    dims = matched_down_dims(feats, n_params(rdp_den))
    c = rdp.config
    rdp_desc = (f"S={c.num_inference_steps}, K_init={c.num_init_steps}, "
                f"{c.n_layers}x{c.dim_model} {c.feedforward_activation} transformer"
                + (f", inference_threads={c.inference_threads}" if c.inference_threads else ""))
    small_desc = f"down_dims ({','.join(map(str, dims))})"
    specs = [  # name, description, builder, warm-up calls, steady calls
        ("RDP", rdp_desc, lambda: (rdp, rdp_den), args.warmup, steady),
        ("DP-DDIM10", "down_dims (512,1024,2048)", lambda: make_dp(feats, "DDIM", 10, device=dev), args.warmup,
         steady),
        ("DP-DDPM100", "down_dims (512,1024,2048)", lambda: make_dp(feats, "DDPM", 100, device=dev),
         min(args.warmup, 1), ddpm_steady),
        ("DP-DDIM10-small", small_desc, lambda: make_dp(feats, "DDIM", 10, dims, dev), args.warmup, steady),
    ]
    results = []
    for name, desc, build, warm, n in [s for s in specs if s[0] == "RDP" or s[0] in args.policies]:
        torch.manual_seed(args.seed)
        policy, den = build()
        results.append(benchmark(name, desc, policy, den, feats, warm, n, args.period, dev))
        if name == "RDP":  # the work the machine-jitter reference is sized to: RDP's back-to-back cost
            size_ms = results[-1].stat("p50") if not args.period else float(np.median(
                benchmark(name, desc, policy, den, feats, warm, 50, device=dev).steady_ms))
        del policy, den
    names = [r.name for r in results]
    jitter = machine_jitter(size_ms, steady, args.period, dev)
    notes = [
        f"steady = {steady} calls after the first call following reset() (--calls rounded up to whole "
        f"{N_ACTION_STEPS}-action chunks), after {args.warmup} warm-up calls and a second reset().",
        "first call: RDP runs its init phase (K_init evaluations) once per episode; DP computes a chunk.",
        "random weights, B = 1, processors skipped (normalised random observations into select_action).",
        (f"paced at {args.rate:g} Hz: one call per {args.period * 1e3:.0f} ms tick, sleeping in between (slower "
         "than back to back: the CPU idles between calls)." if args.rate else
         "calls back to back (--rate HZ paces them like a control loop)."),
        "the ResNet's convolutions run channels-last in every policy (RDP's eval-mode default, applied to "
        "DP's encoder by this benchmark).",
    ]
    if c.inference_threads and c.inference_threads != args.threads:
        notes.append(f"RDP's shipped config sets inference_threads={c.inference_threads}: its calls use "
                     f"that many of the process's {args.threads} torch threads; DP's use all {args.threads}.")
    if "DP-DDIM10-small" in names:
        notes.append(f"DP-DDIM10-small: down_dims {dims} = closest U-Net size to RDP's denoiser (multiples of "
                     "n_groups = 8); the observation encoder is identical, so totals differ by the denoisers only.")
    if "DP-DDPM100" in names:
        notes.append(f"DP-DDPM100: only {ddpm_steady} steady calls ({args.dp_ddpm_chunks} chunk(s), "
                     f"~10 s each at Push-T size on 2 cores) and {min(args.warmup, 1)} warm-up call.")
    rdp_tail = results[0].stat("p99") / results[0].stat("p50")
    notes.append(f"machine jitter: the same fixed work every call ({jitter['matmuls']} 256x256 matmuls, "
                 f"sized to RDP's back-to-back p50, {size_ms:.2f} ms), timed the same way: "
                 f"p50 {jitter['p50']:.2f} ms, p99 {jitter['p99']:.2f} ms, "
                 f"p99/p50 {jitter['p99'] / jitter['p50']:.2f} (RDP: {rdp_tail:.2f}).")
    if setting == "image":
        notes.append(f"DP encodes all n_obs_steps = {N_OBS_STEPS} frames per chunk; RDP encodes only the "
                     "newest frame per call (cached features).")
    return results, notes, jitter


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


def late_fraction(r: Result, period_ms: float) -> float:
    """Share of steady calls that overrun a control tick of ``period_ms``."""
    return float(np.mean(np.asarray(r.steady_ms) > period_ms))


def format_table(results: list[Result], period_ms: float = 0.0) -> str:
    ref = results[0].stat("p99")
    header = ["policy", "config", "params", "denoiser", "NFE/act", "1st NFE", "1st ms", "p50 ms", "p99 ms",
              "max ms", "mean ms/act", "p99/RDP p99", "max/RDP p99"] + (["calls > tick"] if period_ms else [])
    rows = [header] + [
        [r.name, r.description, f"{r.params / 1e6:.2f}M", f"{r.denoiser_params / 1e6:.2f}M",
         f"{r.stat('nfe'):.3g}",
         str(r.first_call_nfe), f"{r.first_call_ms:.1f}", f"{r.stat('p50'):.2f}", f"{r.stat('p99'):.2f}",
         f"{r.stat('max'):.1f}", f"{r.stat('mean'):.2f}", f"{r.stat('p99') / ref:.1f}x",
         f"{r.stat('max') / ref:.1f}x"] + ([f"{late_fraction(r, period_ms):.1%}"] if period_ms else [])
        for r in results]
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
             for row in rows]
    return "\n".join([lines[0], "-" * len(lines[0]), *lines[1:]])


def check_targets(setting: str, results: list[Result]) -> list[tuple[str, bool]]:
    by = {r.name: r for r in results}
    rdp = by["RDP"]
    checks = [(f"RDP steady NFE/action == 1 at S=1 (got {rdp.stat('nfe'):.3g})", rdp.stat("nfe") == 1.0)]
    if setting == "keypoints":
        for key in ("p50", "p99"):
            checks.append((f"keypoints RDP {key} <= 2 ms (got {rdp.stat(key):.3f})", rdp.stat(key) <= 2.0))
    if setting == "image":
        checks.append((f"image RDP p50 <= 20 ms (got {rdp.stat('p50'):.3f})", rdp.stat("p50") <= 20.0))
        for name, factor in (("DP-DDIM10", 50), ("DP-DDPM100", 500)):
            if name not in by:
                continue
            ratio = by[name].stat("max") / rdp.stat("p99")
            checks.append((f"image {name} max / RDP p99 >= {factor}x (got {ratio:.0f}x)", ratio >= factor))
    return checks


def machine_info(threads: int, device: str = "cpu") -> dict[str, str | int | float]:
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor() or "unknown")
    accelerator = torch.cuda.get_device_name(device) if torch.device(device).type == "cuda" else "none"
    return {"date": dt.datetime.now().isoformat(timespec="seconds"), "cpu": cpu, "device": device,
            "accelerator": accelerator,
            "logical_cpus": os.cpu_count() or 0,
            "load_avg_1min": round(os.getloadavg()[0], 2), "torch": torch.__version__,
            "threads": threads, "python": platform.python_version()}


def plot(all_results: dict[str, list[Result]], path: Path, pacing: str) -> None:
    fig, axes = plt.subplots(len(all_results), 2, figsize=(13, 4.2 * len(all_results)), squeeze=False)
    for (setting, results), (ax_t, ax_c) in zip(all_results.items(), axes):
        for r in results:
            x = np.sort(r.steady_ms)
            ax_t.plot(np.arange(1, len(r.steady_ms) + 1), r.steady_ms, lw=0.9, label=r.name)
            ax_c.step(x, np.arange(1, len(x) + 1) / len(x), where="post", label=r.name)
        ax_t.set(yscale="log", xlabel="steady-state call index (after the first call)",
                 ylabel="select_action latency (ms)", title=f"{setting}: per-call latency ({pacing})")
        ax_c.set(xscale="log", xlabel="select_action latency (ms)", ylabel="fraction of calls",
                 title=f"{setting}: latency CDF")
        for ax in (ax_t, ax_c):
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS))
    p.add_argument("--calls", type=int, default=400, help="steady-state calls for RDP and DDIM policies")
    p.add_argument("--warmup", type=int, default=10, help="warm-up calls (DDPM-100: at most 1)")
    p.add_argument("--policies", nargs="+", choices=POLICIES, default=POLICIES,
                   help="policies to time; RDP (the reference of the ratios) always runs")
    p.add_argument("--dp-ddpm-chunks", type=int, default=3, help="steady chunks timed for DP-DDPM100")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rate", type=float, default=0.0,
                   help="pace the calls at this many Hz, like a control loop (default: back to back)")
    p.add_argument("--device", default="cpu",
                   help="torch device for every policy, e.g. cuda (each call is timed to a synchronize)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", type=Path, default=Path("benchmarks/results"))
    p.add_argument("--no-plot", action="store_true", help=argparse.SUPPRESS)  # set for each setting's process
    args = p.parse_args()
    if args.rate < 0:
        p.error(f"--rate must be >= 0 Hz (0: back to back), got {args.rate}")
    args.period = 1.0 / args.rate if args.rate else 0.0  # seconds per tick; 0: back to back
    try:
        device = torch.device(args.device)
    except RuntimeError as err:
        p.error(f"--device: {err}")
    if device.type == "cuda" and (not torch.cuda.is_available()
                                  or (device.index or 0) >= torch.cuda.device_count()):
        p.error(f"--device {args.device}: torch sees no such CUDA device on this machine "
                f"({torch.cuda.device_count()} found)")
    args.device_type = device.type
    return args


def child_argv(argv: list[str], setting: str) -> list[str]:
    """This run's arguments with ``--settings`` narrowed to ``setting``, for a fresh process."""
    out, skipping = [], False
    for token in argv:
        if token == "--settings" or token.startswith("--settings="):
            skipping = token == "--settings"
            continue
        if skipping and not token.startswith("--"):
            continue
        skipping = False
        out.append(token)
    return [*out, "--settings", setting, "--no-plot"]


def load_results(path: Path) -> tuple[list[Result], bool]:
    payload = json.loads(path.read_text())
    fields = Result.__dataclass_fields__
    results = [Result(**{k: v for k, v in p.items() if k in fields}) for p in payload["policies"]]
    return results, all(c["pass"] for c in payload["checks"])


def main() -> None:
    args = parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    # Paced or other-thread-count runs never overwrite the default (back to back, 2 threads) results.
    suffix = ((f"_{args.rate:g}hz" if args.rate else "") + (f"_{args.threads}thr" if args.threads != 2 else "")
              + (f"_{args.device_type}" if args.device_type != "cpu" else ""))
    all_results, all_ok = {}, True
    if len(args.settings) > 1:
        # Each setting in a fresh process, as a deployed policy runs: after the image setting's
        # 250M-parameter DPs, the keypoints RDP calls ran 1.4x slower in the same process (p50 1.65-1.80
        # against 1.21 ms alone, 2026-12-13).
        for setting in args.settings:
            subprocess.run([sys.executable, __file__, *child_argv(sys.argv[1:], setting)], check=True)
            all_results[setting], ok = load_results(args.out_dir / f"latency_{setting}{suffix}.json")
            all_ok &= ok
    else:
        all_results, all_ok = run_settings(args, suffix)
        if args.no_plot:
            return
    # The plot covers this run's settings: a run of fewer settings names them, so it never replaces
    # the plot of a full run.
    tag = "" if set(args.settings) == set(SETTINGS) else "_" + "_".join(sorted(set(args.settings)))
    png = args.out_dir / f"latency{tag}{suffix}.png"
    plot(all_results, png, f"paced at {args.rate:g} Hz" if args.rate else "back to back")
    print(f"\nwrote {args.out_dir}/latency_<setting>{suffix}.json and {png}; "
          f"{'all targets PASS' if all_ok else 'some targets FAIL'}")


def run_settings(args: argparse.Namespace, suffix: str) -> tuple[dict[str, list[Result]], bool]:
    """Time every setting of ``args`` in this process; print each table and write its JSON."""
    torch.set_num_threads(args.threads)
    info = machine_info(args.threads, args.device)
    print(" | ".join(f"{k}: {v}" for k, v in info.items()))
    if os.getloadavg()[0] > 0.5:
        print("WARNING: the machine is busy (1-min load average > 0.5). Latencies will be inflated; with "
              "--threads equal to the free cores, OpenMP threads wait on each other and calls can run ~50x "
              "slower. Time on a quiet machine.")
    all_results, all_ok = {}, True
    period_ms = args.period * 1e3
    for setting in args.settings:
        results, notes, jitter = run_setting(setting, args)
        all_results[setting] = results
        checks = check_targets(setting, results)
        all_ok &= all(ok for _, ok in checks)
        print(f"\n== {setting} ==\n{format_table(results, period_ms)}")
        print("\n".join(f"  note: {n}" for n in notes))
        print("\n".join(f"  {'PASS' if ok else 'FAIL'}: {msg}" for msg, ok in checks))
        payload = {"setting": setting, "machine": info, "args": {k: str(v) for k, v in vars(args).items()},
                   "notes": notes, "machine_jitter": jitter,
                   "checks": [{"check": m, "pass": ok} for m, ok in checks],
                   "policies": [asdict(r) | {k: r.stat(k) for k in ("p50", "p99", "max", "mean", "nfe")}
                                | ({"late_fraction": late_fraction(r, period_ms)} if period_ms else {})
                                for r in results]}
        (args.out_dir / f"latency_{setting}{suffix}.json").write_text(json.dumps(payload, indent=1))
    return all_results, all_ok


if __name__ == "__main__":
    main()
