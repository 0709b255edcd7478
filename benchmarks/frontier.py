"""The score-latency frontier on Push-T: RDP at S network evaluations per action against LeRobot's
DiffusionPolicy at K denoising steps per chunk, from two trained checkpoints (the paper's Table I,
measured here).

    python benchmarks/frontier.py --rdp-checkpoint RDP_CKPT --dp-checkpoint DP_CKPT
    python benchmarks/frontier.py ... --rdp-steps 1 2 4 --dp-steps 1 2 4 10 --ddpm   # DDPM-100 too

Each point is one inference setting of a checkpoint, set at evaluation time without retraining
(``--policy.num_inference_steps``): its score is ``lerobot-eval`` on gym-pusht (``--episodes`` per seed
for each of ``--eval-seeds``), its latency the time of every control step at batch 1, measured for all
points together after the evaluations, in interleaved rounds, so the machine's drift hits all alike.
A control step is one ``select_action`` call: DP's calls that replan a chunk are counted in the step
that makes them, as a robot feels them, so DP's p99 is its replanning time and its p50 a queue read.

Evaluations are cached under ``--out-dir`` per checkpoint and setting. Writes ``frontier.json`` and
``frontier.png`` (score against p99 latency, log x); with ``--no-latency``, the scores alone in
``frontier_scores.json``, such as the same checkpoints on more eval seeds
(``--rdp-steps 1 --dp-steps 10 --eval-seeds 3000 4000 --no-latency``). ``--rdp-init-steps`` adds RDP
at other K_init (the init phase that makes the first window after ``reset()``). Run nothing else heavy
beside the latency part.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
from datetime import datetime
from pathlib import Path

import numpy as np
import torch
from harness import interleaved, machine_info

from lerobot_rdp.pusht.lerobot_runs import MISS_LEGEND, cached_eval, over_seeds

REPO = Path(__file__).resolve().parents[1]


def points(args: argparse.Namespace) -> list[dict]:
    """Every (policy, setting) to measure, with the lerobot-eval overrides that select it."""
    inits = getattr(args, "rdp_init_steps", None) or [None]  # None: the checkpoint's own K_init
    pts = [{"policy": "RDP", "label": f"RDP S={s}" + (f" K_init={k}" if k else ""),
            "ckpt": args.rdp_checkpoint, "steps": s,
            "overrides": [f"--policy.num_inference_steps={s}",
                          *([f"--policy.num_init_steps={k}"] if k else [])]}
           for s in args.rdp_steps for k in inits]
    pts += [{"policy": "DP", "label": f"DP DDIM-{k}", "ckpt": args.dp_checkpoint, "steps": k,
             "overrides": ["--policy.noise_scheduler_type=DDIM", f"--policy.num_inference_steps={k}"]}
            for k in args.dp_steps]
    if args.ddpm:
        pts.append({"policy": "DP", "label": "DP DDPM-100", "ckpt": args.dp_checkpoint, "steps": 100,
                    "overrides": ["--policy.noise_scheduler_type=DDPM", "--policy.num_inference_steps=100"]})
    return pts


def cache_dir(out: Path, pt: dict) -> Path:
    tag = hashlib.sha1(str(Path(pt["ckpt"]).resolve()).encode()).hexdigest()[:8]
    return out / "eval" / f"{pt['label'].replace(' ', '_').replace('=', '')}_{tag}"


def score(pt: dict, args: argparse.Namespace, out: Path) -> dict:
    per_seed = [cached_eval(pt["ckpt"], "keypoints", seed, args.episodes,
                            cache_dir(out, pt) / f"seed{seed}_ep{args.episodes}", *pt["overrides"])
                for seed in args.eval_seeds]
    return over_seeds(per_seed) | {"per_seed": per_seed}


def scores_report(args: argparse.Namespace, rows: list[dict]) -> dict:
    return {"date": datetime.now().strftime("%Y-%m-%d"), "platform": platform.machine(),
            "episodes": args.episodes, "eval_seeds": args.eval_seeds,
            "rdp_checkpoint": str(args.rdp_checkpoint), "dp_checkpoint": str(args.dp_checkpoint),
            "training": {"RDP": training_of(args.rdp_checkpoint), "DP": training_of(args.dp_checkpoint)},
            "points": rows}


def print_training(report: dict) -> None:
    for policy, trained in report["training"].items():
        print(f"{policy} checkpoint: step {trained['step']} of {trained['planned_steps']}, "
              f"lr {trained['lr']}")


def label_width(rows: list[dict]) -> int:
    """The point column's width: a K_init label (``RDP S=1 K_init=32``) is longer than the rest."""
    return max(14, *(len(r["label"]) for r in rows))


def print_scores(report: dict, path: Path) -> None:
    """``--no-latency``: the points' scores alone, in their own file, so a full frontier's is kept."""
    path.write_text(json.dumps(report, indent=2))
    print(f"\nPush-T keypoints, {report['episodes']} episodes x seeds {report['eval_seeds']}; no latency")
    print_training(report)
    width = label_width(report["points"])
    print(f"{'point':<{width}} {'avg_max_reward':>15} {'pc_success':>11} {'pc_near_miss':>13} "
          f"{'pc_far_miss':>12} {'reward / success per seed':>30}")
    for r in report["points"]:
        per_seed = ", ".join(f"{o['avg_max_reward']:.3f} / {o['pc_success']:.0f} %" for o in r["per_seed"])
        print(f"{r['label']:<{width}} {r['avg_max_reward']:>15.3f} {r['pc_success']:>10.1f}% "
              f"{r['pc_near_miss']:>12.1f}% {r['pc_far_miss']:>11.1f}% {per_seed:>30}")
    print(MISS_LEGEND)
    print(f"wrote {path}")


def training_of(ckpt: Path) -> dict:
    """How long the checkpoint trained: its step (from ``checkpoints/<step>/pretrained_model``) and the
    run's planned steps and lr (``train_config.json``), so a frontier says how its two policies compare
    in training, not only in inference."""
    step = int(ckpt.parent.name) if ckpt.parent.name.isdigit() else None
    saved = ckpt / "train_config.json"
    cfg = json.loads(saved.read_text()) if saved.is_file() else {}
    return {"step": step, "planned_steps": cfg.get("steps"), "lr": cfg.get("policy", {}).get("optimizer_lr")}


def load_with(pt: dict):
    """The checkpoint's policy with the point's inference setting, in eval mode."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    cfg = PreTrainedConfig.from_pretrained(pt["ckpt"])
    for override in pt["overrides"]:
        key, value = override.removeprefix("--policy.").split("=")
        setattr(cfg, key, int(value) if value.isdigit() else value)
    cfg.device = "cpu"
    return get_policy_class(cfg.type).from_pretrained(pt["ckpt"], config=cfg).eval()


def latencies(pts: list[dict], calls: int, threads: int) -> dict[str, np.ndarray]:
    torch.set_num_threads(threads)
    fns = {}
    for pt in pts:
        policy = load_with(pt)
        policy.reset()
        obs = {k: torch.rand(1, *ft.shape) * 2 - 1 for k, ft in policy.config.input_features.items()}
        fns[pt["label"]] = (lambda p=policy, o=obs: p.select_action(dict(o)))
    return interleaved(fns, calls)


def plot(report: dict, path: Path) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for policy, marker in (("RDP", "o"), ("DP", "s")):
        rows = [r for r in report["points"] if r["policy"] == policy]
        step = report.get("training", {}).get(policy, {}).get("step")
        label = f"{policy} ({step:,} training steps)" if step else policy
        for ax, key, name in ((axes[0], "avg_max_reward", "avg_max_reward"), (axes[1], "pc_success",
                                                                              "pc_success (%)")):
            ax.plot([r["p99_ms"] for r in rows], [r[key] for r in rows], marker=marker, label=label)
            for r in rows:
                ax.annotate(r["label"].split()[-1], (r["p99_ms"], r[key]), textcoords="offset points",
                            xytext=(4, 4), fontsize=8)
            ax.set_xscale("log")
            ax.xaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1, 2, 5)))  # 1, 2, 5, 10, ...
            ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # 2 to 9 x 10^k overlap
            ax.set_xlabel("p99 latency per control step (ms, batch 1, log scale)")
            ax.set_ylabel(name)
            ax.grid(alpha=0.3, which="both")
    axes[0].legend()
    fig.suptitle(f"Push-T keypoints: score against latency, {report['episodes']} episodes x seeds "
                 f"{report['eval_seeds']} ({report['machine']['cpu']}, {report['date']})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rdp-checkpoint", type=Path, required=True)
    p.add_argument("--dp-checkpoint", type=Path, required=True)
    p.add_argument("--rdp-steps", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--rdp-init-steps", type=int, nargs="+", metavar="K",
                   help="RDP at each of these K_init too (the init phase after reset(), which sets the "
                        "first window); left out, the checkpoint's own")
    p.add_argument("--dp-steps", type=int, nargs="+", default=[1, 2, 4, 10])
    p.add_argument("--ddpm", action="store_true", help="also DP with DDPM-100, as Chi et al. trained it")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[1000, 2000])
    p.add_argument("--calls", type=int, default=480, help="timed control steps per point")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-latency", action="store_true",
                   help="only evaluate (the scores do not depend on load): a table and frontier_scores.json")
    p.add_argument("--out-dir", type=Path, default=REPO / "outputs" / "frontier")
    args = p.parse_args()
    for name in ("rdp_checkpoint", "dp_checkpoint"):
        if not (getattr(args, name) / "config.json").is_file():
            p.error(f"--{name.replace('_', '-')} {getattr(args, name)}: no config.json there")
    args.out_dir.mkdir(parents=True, exist_ok=True)

    pts = points(args)
    rows = [{k: v for k, v in pt.items() if k != "ckpt"} | score(pt, args, args.out_dir) for pt in pts]
    if args.no_latency:
        print_scores(scores_report(args, rows), args.out_dir / "frontier_scores.json")
        return
    times = latencies(pts, args.calls, args.threads)
    for row in rows:
        t = times[row["label"]]
        row.update(p50_ms=float(np.median(t)), p99_ms=float(np.percentile(t, 99)), max_ms=float(t.max()))
    rdp1 = next((r for r in rows if r["policy"] == "RDP" and r["steps"] == 1), None)  # its first K_init
    dominating = [r["label"] for r in rows if rdp1 and r["policy"] == "DP" and r["p99_ms"] < rdp1["p99_ms"]
                  and r["avg_max_reward"] > rdp1["avg_max_reward"] and r["pc_success"] > rdp1["pc_success"]]
    report = scores_report(args, rows) | {"machine": machine_info(args.threads), "calls": args.calls,
                                          "dp_points_better_and_faster_than_rdp_s1": dominating}
    (args.out_dir / "frontier.json").write_text(json.dumps(report, indent=2))
    plot(report, args.out_dir / "frontier.png")

    print(f"\nPush-T keypoints, {args.episodes} episodes x seeds {args.eval_seeds}; latency per control "
          f"step, "
          f"batch 1, {args.threads} threads, {args.calls} calls each")
    print_training(report)
    width = label_width(rows)
    print(f"{'point':<{width}} {'avg_max_reward':>15} {'pc_success':>11} {'pc_near_miss':>13} "
          f"{'pc_far_miss':>12} {'p50 ms':>9} {'p99 ms':>9} {'p99 / RDP S=1':>14}")
    for r in rows:
        ratio = r["p99_ms"] / rdp1["p99_ms"] if rdp1 else float("nan")
        print(f"{r['label']:<{width}} {r['avg_max_reward']:>15.3f} {r['pc_success']:>10.1f}% "
              f"{r['pc_near_miss']:>12.1f}% {r['pc_far_miss']:>11.1f}% {r['p50_ms']:>9.2f} "
              f"{r['p99_ms']:>9.2f} {ratio:>13.1f}x")
    print(MISS_LEGEND)
    print(f"DP points both better and faster than RDP S=1: {dominating or 'none'}")
    print(f"wrote {args.out_dir / 'frontier.json'} and {args.out_dir / 'frontier.png'}")


if __name__ == "__main__":
    main()
