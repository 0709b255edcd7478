"""Per-call latency of Rolling Diffusion Policy (RDP) vs LeRobot's DiffusionPolicy (DP) on CPU.

Run (from the repository root, in the project's venv)::

    python benchmarks/latency.py [--settings image keypoints] [--calls 400] [--threads 2] \
        [--dp-ddpm-chunks 3] [--rate HZ] [--device cpu] [--horizon 16] [--dim-model D] \
        [--[no-]global-cond] [--[no-]adaln-zero] [--out-dir benchmarks/results]
    # quick smoke test: --calls 24 --dp-ddpm-chunks 1 (--warmup N and --policies ... trim it further)

Time it on a quiet machine: with --threads equal to the free cores, any other busy process makes
OpenMP threads wait on each other and calls run tens of times slower.

Settings: "image" (Push-T image: observation.image (3, 96, 96) + observation.state (2,)) and
"keypoints" (observation.state (2,) + observation.environment_state (16,)); action (2,) in both.
Policies, all with the same observation encoder (ResNet18 from scratch, GroupNorm, 84x84 centre crop in
eval, 32 spatial-softmax keypoints) and horizon 16 / n_action_steps 8 / n_obs_steps 2:
RDP (S = 1 evaluation per action, K_init = 16, the denoiser and inference_threads of
configs/pusht_<setting>.json; ``--horizon W`` gives it a window of W actions, ``--dim-model D`` a
denoiser of width D with a feed-forward of 4D, ``--global-cond`` the observation frames added to every
action token (``global_cond``) and ``--adaln-zero`` every layer modulated by the time and the frames
(``adaln_zero``), ``--no-...`` the option off; where that differs from the config, RDP-shipped, the config
as shipped, is timed beside it as a reference), DP DDIM-10 and DP DDPM-100 at Push-T size
(down_dims (512, 1024, 2048)), and DP DDIM-10 with down_dims shrunk until its U-Net has about as many
parameters as RDP's denoiser ("matched"). The encoder's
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
other than 2 adds ``_<N>thr``, a window other than 16 adds ``_w<W>``, ``--dim-model`` adds ``_d<D>``,
``--global-cond`` adds ``_gc``, ``--adaln-zero`` adds ``_adaln`` (``--no-...``: ``_nogc``, ``_noadaln``),
a device other than the CPU adds ``_<type>`` (``_cuda``), and a plot of one setting is named after it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from harness import Result, benchmark, machine_info, machine_jitter, n_params
from latency_report import check_targets, format_table, late_fraction, load_results, plot
from policy_builders import (
    HORIZON,
    N_ACTION_STEPS,
    N_OBS_STEPS,
    POLICIES,
    SETTINGS,
    make_dp,
    make_rdp,
    matched_down_dims,
    shipped_fields,
)

from lerobot_rdp import RollingDiffusionConfig


class Switch(NamedTuple):
    """One of RDP's on/off architecture options, as this benchmark exposes it."""

    flag: str
    suffix: str  # added to the result files' names
    words: str  # added to RDP's description
    does: str  # for --help

    def flag_for(self, on: bool) -> str:
        return self.flag if on else "--no-" + self.flag[2:]  # argparse.BooleanOptionalAction's pair

    def suffix_for(self, on: bool) -> str:
        return self.suffix if on else "_no" + self.suffix[1:]


SWITCHES = {  # keyed by config field
    "global_cond": Switch("--global-cond", "_gc", "global cond",
                          "every action token given all observation frames"),
    "adaln_zero": Switch("--adaln-zero", "_adaln", "adaLN-Zero",
                         "every layer modulated by the time and all observation frames"),
}


def describe_rdp(c: RollingDiffusionConfig) -> str:
    return (f"W={c.horizon}, S={c.num_inference_steps}, K_init={c.num_init_steps}, "
            f"{c.n_layers}x{c.dim_model} {c.feedforward_activation} transformer"
            + "".join(f", {s.words}" for field, s in SWITCHES.items() if getattr(c, field))
            + (f", inference_threads={c.inference_threads}" if c.inference_threads else ""))


def switched(args: argparse.Namespace) -> dict[str, bool]:
    """The ``SWITCHES`` this run sets, on or off; the others keep the config's value."""
    return {field: getattr(args, field) for field in SWITCHES if getattr(args, field) is not None}


def run_setting(setting: str, args: argparse.Namespace) -> tuple[list[Result], list[str], dict[str, float]]:
    feats = SETTINGS[setting]
    steady = math.ceil(args.calls / N_ACTION_STEPS) * N_ACTION_STEPS  # whole chunks: exact DP NFE/action
    ddpm_steady = args.dp_ddpm_chunks * N_ACTION_STEPS
    torch.manual_seed(args.seed)
    dev = args.device
    shipped = {field: getattr(RollingDiffusionConfig, field) for field in SWITCHES} | shipped_fields(setting)
    fields = shipped | ({"dim_model": args.dim_model, "dim_feedforward": 4 * args.dim_model}
                        if args.dim_model else {}) | switched(args)
    rdp, rdp_den = make_rdp(feats, fields, dev, args.horizon)
    dims = matched_down_dims(feats, n_params(rdp_den))
    c = rdp.config
    small_desc = f"down_dims ({','.join(map(str, dims))})"
    specs = [  # name, description (None: RDP's, from its config), builder, warm-up calls, steady calls
        ("RDP", None, lambda: (rdp, rdp_den), args.warmup, steady),
        ("RDP-shipped", None, lambda: make_rdp(feats, shipped, dev), args.warmup, steady),
        ("DP-DDIM10", "down_dims (512,1024,2048)", lambda: make_dp(feats, "DDIM", 10, device=dev),
         args.warmup,
         steady),
        ("DP-DDPM100", "down_dims (512,1024,2048)", lambda: make_dp(feats, "DDPM", 100, device=dev),
         min(args.warmup, 1), ddpm_steady),
        ("DP-DDIM10-small", small_desc, lambda: make_dp(feats, "DDIM", 10, dims, dev), args.warmup, steady),
    ]
    results = []
    timed = {"RDP", *args.policies} | ({"RDP-shipped"} if fields != shipped or args.horizon != HORIZON
                                       else set())
    for name, desc, build, warm, n in [s for s in specs if s[0] in timed]:
        torch.manual_seed(args.seed)
        policy, den = build()
        desc = desc or describe_rdp(policy.config)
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
        (f"paced at {args.rate:g} Hz: one call per {args.period * 1e3:.0f} ms tick, sleeping in between "
         f"(slower "
         "than back to back: the CPU idles between calls)." if args.rate else
         "calls back to back (--rate HZ paces them like a control loop)."),
        "the ResNet's convolutions run channels-last in every policy (RDP's eval-mode default, applied to "
        "DP's encoder by this benchmark).",
    ]
    if c.inference_threads and c.inference_threads != args.threads:
        notes.append(f"RDP's shipped config sets inference_threads={c.inference_threads}: its calls use "
                     f"that many of the process's {args.threads} torch threads; DP's use all {args.threads}.")
    if "DP-DDIM10-small" in names:
        notes.append(f"DP-DDIM10-small: down_dims {dims} = closest U-Net size to RDP's denoiser (multiples "
                     f"of "
                     "n_groups = 8); the observation encoder is identical, so totals differ by the denoisers "
                     "only.")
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
    p.add_argument("--horizon", type=int, default=HORIZON,
                   help="RDP's window W (DP keeps its 16-action chunk); RDP-shipped is then timed beside it")
    p.add_argument("--dim-model", type=int, default=None, metavar="D",
                   help="RDP's denoiser width (feed-forward 4D); RDP-shipped is then timed beside it")
    for field, s in SWITCHES.items():
        p.add_argument(s.flag, dest=field, action=argparse.BooleanOptionalAction, default=None,
                       help=f"RDP with {field} on or off ({s.does}); where that differs from the "
                            "config, RDP-shipped is timed beside it")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", type=Path, default=Path("benchmarks/results"))
    p.add_argument("--no-plot", action="store_true", help=argparse.SUPPRESS)  # set for each setting's process
    args = p.parse_args()
    if args.rate < 0:
        p.error(f"--rate must be >= 0 Hz (0: back to back), got {args.rate}")
    if args.horizon < N_ACTION_STEPS:
        p.error(f"--horizon must be >= n_action_steps ({N_ACTION_STEPS}), got {args.horizon}")
    if args.dim_model is not None and args.dim_model < 1:
        p.error(f"--dim-model must be >= 1, got {args.dim_model}")
    for setting in args.settings if args.dim_model else []:
        heads = shipped_fields(setting).get("n_heads", RollingDiffusionConfig.n_heads)
        if args.dim_model % heads:
            p.error(f"--dim-model must be a multiple of the {setting} config's {heads} attention heads, "
                    f"got {args.dim_model}")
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


def setting_command(args: argparse.Namespace, setting: str) -> list[str]:
    """The command that times one setting in a fresh process, with this run's other options."""
    return [sys.executable, __file__, "--settings", setting, "--calls", str(args.calls),
            "--warmup", str(args.warmup), "--policies", *args.policies,
            "--dp-ddpm-chunks", str(args.dp_ddpm_chunks), "--threads", str(args.threads),
            "--rate", str(args.rate), "--device", args.device, "--horizon", str(args.horizon),
            *(["--dim-model", str(args.dim_model)] if args.dim_model else []),
            *(SWITCHES[field].flag_for(on) for field, on in switched(args).items()),
            "--seed", str(args.seed),
            "--out-dir", str(args.out_dir), "--no-plot"]


def main() -> None:
    args = parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    # Paced, other-thread-count, other-window or other-width runs never overwrite the default (back to
    # back, 2 threads, the shipped denoiser) results.
    suffix = ((f"_{args.rate:g}hz" if args.rate else "")
              + (f"_{args.threads}thr" if args.threads != 2 else "")
              + (f"_w{args.horizon}" if args.horizon != HORIZON else "")
              + (f"_d{args.dim_model}" if args.dim_model else "")
              + "".join(SWITCHES[field].suffix_for(on) for field, on in switched(args).items())
              + (f"_{args.device_type}" if args.device_type != "cpu" else ""))
    all_results, all_ok = {}, True
    if len(args.settings) > 1:
        # Each setting in a fresh process, as a deployed policy runs: after the image setting's
        # 250M-parameter DPs, keypoints RDP calls run slower in the same process (docs/benchmarks.md).
        for setting in args.settings:
            subprocess.run(setting_command(args, setting), check=True)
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
