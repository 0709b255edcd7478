"""Push-T score at equal training budget: RDP against LeRobot's DiffusionPolicy (DDIM-10).

    python benchmarks/pusht_quality.py                      # keypoints, 5,000 steps each (CPU: ~70 min)
    python benchmarks/pusht_quality.py --variant image --steps 400 --batch-size 32 --no-sweep  # ~45 min
    python benchmarks/pusht_quality.py --rdp-checkpoint PATH  # reuse an RDP run of the same budget

Both policies are trained with `lerobot-train` on the same imported Push-T data with the same steps,
batch size, seed and observation encoder, then evaluated with `lerobot-eval` on gym-pusht: the same
`--episodes` per evaluation seed, for each of `--eval-seeds`. It prints avg_max_reward and pc_success
(mean and spread over seeds), then sweeps RDP's inference knobs without retraining (S in {1, 2, 4},
two K_init, on the first evaluation seed) against their per-call latency, measured together at the
end. Runs go under outputs/quality/; a finished training run there is reused, never overwritten, and
so is an evaluation made by the same checkpoint and the same plugin code (RDP's are keyed on a hash of
the plugin's source).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np
from baselines import DP_ARGS

from lerobot_rdp.pusht.lerobot_runs import cached_eval, import_pusht_once, over_seeds, run, train_command

REPO = Path(__file__).resolve().parents[1]


def ensure_data(variant: str, zarr: str) -> Path:
    root = REPO / "outputs" / "data" / f"pusht_{variant}"
    return import_pusht_once(zarr, root, variant, root.parent / f"import_{variant}.log")


def train(name: str, policy_args: list[str], data: Path, args: argparse.Namespace, out: Path) -> Path:
    ckpt = out / name / "checkpoints" / "last" / "pretrained_model"
    if ckpt.exists():
        print(f"reusing {ckpt}")
        return ckpt
    t0 = time.time()
    run(train_command(policy_args, [f"--dataset.repo_id=local/pusht_{args.variant}",
                                    f"--dataset.root={data}"],
                      out / name, args.steps, None, f"--batch_size={args.batch_size}", f"--seed={args.seed}",
                      "--num_workers=1", "--wandb.enable=false"), out / f"{name}_train.log")
    (out / f"{name}_train_minutes.txt").write_text(f"{(time.time() - t0) / 60:.1f}\n")
    return ckpt


def evaluate(ckpt: Path, tag: str, args: argparse.Namespace, out: Path, overrides: list[str] = (),
             seeds: list[int] | None = None) -> dict:
    per_seed = [cached_eval(ckpt, args.variant, seed, args.episodes, out / "eval" / f"{tag}_seed{seed}",
                            *overrides) for seed in seeds or args.eval_seeds]
    return {**over_seeds(per_seed), "episodes": sum(o["n_episodes"] for o in per_seed)}


def plugin_code_hash() -> str:
    """A short hash of the installed plugin's source: an RDP evaluation is reused only by the code that
    made it, so an upgrade (or an edit) re-evaluates instead of reporting the old code's score."""
    import lerobot_rdp

    root = Path(lerobot_rdp.__file__).parent
    digest = hashlib.sha1()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:8]


def sweep_latencies_ms(ckpt: Path, configs: list[tuple[int, int]], calls: int = 300,
                       rounds: int = 6) -> list[float]:
    """Median ``select_action`` ms of each (S, K_init), measured together after the evaluations: calls in
    rounds, each round starting with the next configuration, so the VM's drift hits all of them alike."""
    from lerobot_rdp import RollingDiffusionPolicy
    from lerobot_rdp.latency import select_action_latencies_ms

    policies = []
    for steps, k_init in configs:
        policies.append(RollingDiffusionPolicy.from_pretrained(ckpt))
        policies[-1].set_inference_steps(steps, k_init)
    times: list[list[float]] = [[] for _ in configs]
    for r in range(rounds):
        for i in [(r + j) % len(configs) for j in range(len(configs))]:
            times[i].extend(select_action_latencies_ms(policies[i], calls // rounds))
    return [float(np.median(t)) for t in times]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variant", choices=["keypoints", "image"], default="keypoints")
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[1000, 2000])
    p.add_argument("--k-init", type=int, nargs=2, default=[16, 4])
    p.add_argument("--rdp-checkpoint", type=Path, default=None)
    p.add_argument("--no-sweep", action="store_true")
    p.add_argument("--zarr", default=os.environ.get(
        "PUSHT_ZARR", str(REPO.parent / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr")))
    args = p.parse_args()

    out = REPO / "outputs" / "quality" / f"{args.variant}_s{args.steps}_b{args.batch_size}_seed{args.seed}"
    out.mkdir(parents=True, exist_ok=True)
    data = ensure_data(args.variant, args.zarr)
    rdp_cfg = REPO / "configs" / f"pusht_{args.variant}.json"
    rdp = args.rdp_checkpoint or train("rdp", [f"--config_path={rdp_cfg}"], data, args, out)
    dp = train("dp_ddim10", DP_ARGS, data, args, out)

    # A checkpoint from elsewhere gets its own evaluation folders: a cached result is never another
    # checkpoint's.
    tag = "rdp" if args.rdp_checkpoint is None else \
        "rdp_" + hashlib.sha1(str(args.rdp_checkpoint.resolve()).encode()).hexdigest()[:8]
    code = plugin_code_hash()  # RDP's evaluations are cached per plugin version; DP's are LeRobot's
    rows = {"RDP (S=1)": evaluate(rdp, f"{tag}_code{code}", args, out),
            "DP DDIM-10": evaluate(dp, "dp", args, out)}
    sweep = []
    if not args.no_sweep:
        configs = [(s, k_init) for k_init in args.k_init for s in (1, 2, 4)]
        for s, k_init in configs:
            over = [f"--policy.num_inference_steps={s}", f"--policy.num_init_steps={k_init}"]
            # One evaluation seed per sweep point keeps the sweep within the CPU budget.
            res = evaluate(rdp, f"{tag}_code{code}_S{s}_K{k_init}", args, out, over,
                           seeds=args.eval_seeds[:1])
            sweep.append({"S": s, "K_init": k_init, **res})
        for row, ms in zip(sweep, sweep_latencies_ms(rdp, configs), strict=True):
            row["latency_ms_p50"] = ms

    report = {"variant": args.variant, "steps": args.steps, "batch_size": args.batch_size, "seed": args.seed,
              "eval_seeds": args.eval_seeds, "episodes_per_seed": args.episodes, "policies": rows,
              "sweep": sweep,
              "date": time.strftime("%Y-%m-%d"), "rdp_checkpoint": str(rdp), "dp_checkpoint": str(dp),
              "plugin_code": code}
    # Named by the RDP tag too, so scoring another checkpoint never replaces the shipped config's report.
    report_path = out / ("quality.json" if tag == "rdp" else f"quality_{tag}.json")
    report_path.write_text(json.dumps(report, indent=2))

    print(f"\nPush-T {args.variant}, {args.steps} steps x batch {args.batch_size}, seed {args.seed}; "
          f"{args.episodes} episodes x eval seeds {args.eval_seeds}")
    print(f"{'policy':<12} {'avg_max_reward':>16} {'pc_success':>14}")
    for name, r in rows.items():
        print(f"{name:<12} {r['avg_max_reward']:>9.3f} ± {r['avg_max_reward_std']:.3f} "
              f"{r['pc_success']:>7.1f} ± {r['pc_success_std']:.1f}")
    ratio = rows["RDP (S=1)"]["avg_max_reward"] / max(rows["DP DDIM-10"]["avg_max_reward"], 1e-9)
    print(f"RDP / DP avg_max_reward: {ratio:.2f}x (target >= 2x)")
    if sweep:
        print(f"\n{'S':>3} {'K_init':>7} {'p50 ms':>8} {'avg_max_reward':>15} {'pc_success':>11}")
        for r in sweep:
            print(f"{r['S']:>3} {r['K_init']:>7} {r['latency_ms_p50']:>8.2f} {r['avg_max_reward']:>15.3f} "
                  f"{r['pc_success']:>11.1f}")
    print(f"\nwrote {report_path}")


if __name__ == "__main__":
    main()
