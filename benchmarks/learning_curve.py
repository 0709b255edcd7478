"""Learning curves on Push-T: RDP against LeRobot's DiffusionPolicy at the same wall-clock budget.

    python benchmarks/learning_curve.py                             # keypoints, 60 min each policy
    python benchmarks/learning_curve.py --minutes 120 --policies rdp
    python benchmarks/learning_curve.py --steps 24921 --checkpoints 3 --policies rdp   # a fixed step count
    python benchmarks/learning_curve.py --variant image --minutes 60 --train-threads 2 \
        --calibration-steps 10 50
    python benchmarks/learning_curve.py --raw-weights   # also score RDP's last checkpoint without EMA
    python benchmarks/learning_curve.py --policies rdp --rdp-arg=--policy.num_noise_draws=4
    python benchmarks/learning_curve.py --policies rdp --mirror   # the demos and their mirror images
    python benchmarks/learning_curve.py --no-train --include outputs/learning_curve/other/learning_curve.json
    python benchmarks/learning_curve.py --no-train --include other.json --include-label "DP ("   # its DP only
    python benchmarks/learning_curve.py --policies rdp --steps 24921 --checkpoints 3 --anneal-steps 8307 \
        --branch-from outputs/learning_curve/other/rdp/checkpoints/016614 --out-dir outputs/learning_curve/a

Each policy is trained with `lerobot-train` on the same imported Push-T data and seed. Its number of
steps is set from the budget and its speed on this machine (measured by a short calibration run, kept
in `<policy>_calibration.json`), so the learning-rate schedule ends with the budget, or by `--steps`.
`--checkpoints` evenly spaced checkpoints are saved. Every checkpoint is evaluated with `lerobot-eval`
(`--episodes` per seed for each of `--eval-seeds`). Training minutes of a checkpoint come from the
timestamps of `lerobot-train`'s own log lines. The table also gives `pc_near_miss`, the share of
episodes that failed with the T almost in place, and `pc_far_miss`, those whose T never got near its
place, which tell a policy that gets close from one that sometimes never gets going. The JSON keeps
each far miss's episode index, and a start that is a far miss at several checkpoints of a curve is
named below the table: an eval seed fixes each episode's start, so a few starts failing again and
again are hard starts, not bad luck.

It resumes: run the same command again after a stop and a policy whose training did not finish goes on
from its last checkpoint (`--resume=true`); evaluations already made are reused. A `--steps` run at a
constant learning rate (RDP's) trains on from its last checkpoint when run again with a larger
multiple of its checkpoint spacing, such as `--steps 41535 --checkpoints 5` after 24,921 in 3.
`--anneal-steps N` ends RDP's constant rate with a linear fall to zero over the last N steps.
`--branch-from` starts a new run from a checkpoint of another constant-rate run, its minutes counted
in, so one run can be finished several ways (with an anneal, or `--rdp-arg` training settings such as
`--policy.ema_power`) without training its start again: the same seed and data give the same first
steps a fresh run with that schedule would take. Writes
`learning_curve.json` and `learning_curve.png` (avg_max_reward and pc_success against training minutes
and against steps; bars: spread over seeds, crosses: each seed) under outputs/learning_curve/<variant>/.

Run nothing else heavy beside it: on a 2-core machine two torch jobs slow each other several-fold.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from collections import Counter
from datetime import datetime
from pathlib import Path

from baselines import DP_ARGS, DP_CHI_ARGS

from lerobot_rdp.configuration_rolling_diffusion import RollingDiffusionConfig
from lerobot_rdp.lr_schedules import CONSTANT_THEN_LINEAR_DECAY
from lerobot_rdp.pusht.lerobot_runs import (
    CONSTANT_SCHEDULES,
    MISS_LEGEND,
    cached_eval,
    import_pusht_once,
    last_train_config,
    log_records,
    measure_seconds_per_step,
    over_seeds,
    resume_command,
    run,
    run_env,
    schedule_of,
    train_command,
    train_config,
)

REPO = Path(__file__).resolve().parents[1]
ENV = run_env()


def rdp_config(variant: str) -> Path:
    return REPO / "configs" / f"pusht_{variant}.json"


# name -> (lerobot-train policy arguments, label). DP is LeRobot's DiffusionPolicy with every
# low-dimensional input min-max scaled, at the CPU size the other benchmarks use (down_dims 64-128-256,
# DDIM-10) at lr 1e-4 and 1e-3, and at Chi et al.'s low-dimensional size (256-512-1024, lr 1e-4).
POLICIES = {
    "rdp": (lambda variant: [f"--config_path={rdp_config(variant)}"], "RDP"),
    "dp": (lambda variant: DP_ARGS, "DP"),
    "dp_lr1e-3": (lambda variant: [*DP_ARGS, "--policy.optimizer_lr=1e-3"], "DP"),
    "dp_chi": (lambda variant: DP_CHI_ARGS, "DP 256-512-1024"),
}
# RDP recipe fields a curve's label names when a run sets them otherwise than the shipped config.
RDP_RECIPE_FIELDS = ("loss_weighting", "min_snr_gamma", "noise_shift", "training_times", "p_init",
                     "prediction_type", "noise_schedule", "horizon", "n_obs_steps", "dropout",
                     "optimizer_name", "optimizer_weight_decay", "observation_noise_std", "ema_power",
                     "scheduler_decay_steps", "global_cond", "adaln_zero")
DEFAULT_SEED = 1000  # every curve trains on this seed unless --seed says otherwise
CHECKPOINT_LINE = re.compile(r"Checkpoint policy after step (\d+)")


def log_times(log: Path) -> tuple[datetime | None, dict[int, datetime]]:
    """The first timestamp of a lerobot-train log and the time of each checkpoint it saved."""
    records = log_records(log)
    saved = {int(m.group(1)): when for when, text in records if (m := CHECKPOINT_LINE.search(text))}
    return (records[0][0] if records else None), saved


def checkpoint_minutes(out: Path, name: str) -> dict[int, float]:
    """Training minutes at each checkpoint, over all the parts of a resumed run. A part's time counts up
    to its last checkpoint: work after it was lost and redone by the next part."""
    minutes = {int(k): v for k, v in json.loads(p.read_text()).items()} if (
        p := branch_minutes_path(out, name)).exists() else {}
    offset = max(minutes.values(), default=0.0)
    for log in sorted(out.glob(f"{name}_train_part*.log"), key=lambda p: int(p.stem.rsplit("part", 1)[1])):
        start, saved = log_times(log)
        if start is None or not saved:
            continue
        for step, when in saved.items():
            minutes[step] = offset + (when - start).total_seconds() / 60
        offset = max(minutes.values())
    return minutes


def cached_seconds_per_step(path: Path, window: list[int]) -> float | None:
    """A cached calibration, if it timed the same step window: a pace timed over another window (the
    first steps of a run are slower) would size the run differently from what was asked."""
    if not path.exists():
        return None
    cached = json.loads(path.read_text())
    if cached.get("measured_steps") != window:
        print(f"{path} timed steps {cached.get('measured_steps')}, not {window}: measuring again", flush=True)
        return None
    return cached["seconds_per_step"]


def calibrate(name: str, policy_args: list[str], data: Path, args: argparse.Namespace, out: Path,
              env: dict[str, str]) -> float:
    """Seconds per training step of this policy here, from a short run (cached)."""
    path = out / f"{name}_calibration.json"  # beside the run: a fresh run clears its own folder
    first, last = args.calibration_steps
    if (seconds := cached_seconds_per_step(path, [first, last])) is not None:
        return seconds
    seconds = measure_seconds_per_step([*policy_args, *common_train_args(args, data)],
                                       out / f"{name}_calibration",
                                       out / f"{name}_calibration.log", env, steps=last, first=first)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"seconds_per_step": seconds, "measured_steps": [first, last]}, indent=2))
    return seconds


#: The import of the demonstrations with their reflections: its directory name ends so.
MIRRORED_SUFFIX = "_mirrored"


def trained_on_mirrored(run_dir: Path) -> bool | None:
    """Whether a run's last checkpoint was trained on the mirrored import (None: no checkpoint yet)."""
    config = last_train_config(run_dir)
    if not config.exists():
        return None
    root = (json.loads(config.read_text()).get("dataset") or {}).get("root") or ""
    return str(root).endswith(MIRRORED_SUFFIX)


def check_same_data(run_dir: Path, mirror: bool) -> None:
    """A run goes on from its checkpoint with the data it started on: refuse a ``--mirror`` that differs,
    which would otherwise be ignored without a word."""
    ran = trained_on_mirrored(run_dir)
    if ran is not None and ran != mirror:
        had = "with" if ran else "without"
        raise SystemExit(f"{run_dir} was trained {had} --mirror: pass the same, or another --out-dir")


def common_train_args(args: argparse.Namespace, data: Path) -> list[str]:
    return [f"--dataset.repo_id=local/pusht_{args.variant}", f"--dataset.root={data}", f"--seed={args.seed}",
            f"--batch_size={args.batch_size}", f"--num_workers={args.num_workers}", "--wandb.enable=false",
            "--policy.push_to_hub=false", "--env_eval_freq=0"]


def thread_split(name: str, args: argparse.Namespace) -> tuple[list[str], dict[str, str]]:
    """The same torch thread count for every policy's training process: RDP's own config field, and
    OMP_NUM_THREADS for LeRobot's DiffusionPolicy, which has none (0: torch's default for both)."""
    if name == "rdp":
        return [f"--policy.training_threads={args.train_threads or 'null'}"], ENV
    return [], dict(ENV, OMP_NUM_THREADS=str(args.train_threads)) if args.train_threads else ENV


def branch_minutes_path(out: Path, name: str) -> Path:
    """The training minutes of a branched run's checkpoints from before its branch point."""
    return out / f"{name}_branch_minutes.json"


def anneal_args(plan: dict) -> list[str]:
    """The lerobot-train arguments that end a constant rate with the plan's linear anneal, if any: on a
    resume LeRobot takes the schedule from the saved train config, not the policy's preset."""
    if not (decay := plan.get("anneal_steps")):
        return []
    return [f"--scheduler.type={CONSTANT_THEN_LINEAR_DECAY}", f"--scheduler.num_decay_steps={decay}",
            f"--policy.scheduler_decay_steps={decay}"]


def branch(name: str, ckpt: Path, args: argparse.Namespace, out: Path) -> dict:
    """Start ``out``'s run from another run's checkpoint: copy it and that run's earlier checkpoints,
    their evaluations and minutes, and plan the rest. Only a constant rate can be branched: a decaying
    one is set by the other run's budget."""
    ckpt = ckpt.resolve()
    src_run, step = ckpt.parent.parent, int(ckpt.name) if ckpt.name.isdigit() else -1
    src_out, save_freq = src_run.parent, args.steps // args.checkpoints
    config = train_config(ckpt)
    if not config.exists():
        raise SystemExit(f"--branch-from {ckpt}: no checkpoint there (a run's checkpoints/<step> folder)")
    if not 0 < step < args.steps or step % save_freq:
        raise SystemExit(f"--branch-from step {step} must be below --steps {args.steps} and a multiple of "
                         f"its checkpoint spacing {save_freq}")
    if (scheduler := schedule_of(config)) not in CONSTANT_SCHEDULES:
        raise SystemExit(f"--branch-from {ckpt}: its schedule {scheduler!r} was set by its own budget")
    check_same_data(src_run, args.mirror)
    src_plan = read_plan(src_out, src_run.name)
    minutes = {k: v for k, v in checkpoint_minutes(src_out, src_run.name).items() if k <= step}
    if step not in minutes:
        raise SystemExit(f"--branch-from {ckpt}: no training log in {src_out} times it")
    checkpoints = out / name / "checkpoints"
    for done in sorted(src_run.glob("checkpoints/[0-9]*")):
        if int(done.name) <= step:
            shutil.copytree(done, checkpoints / done.name)
            copied = train_config(checkpoints / done.name)
            # the copy's run is this one: resumed with the other run's output_dir, LeRobot would save there
            copied.write_text(json.dumps({**json.loads(copied.read_text()), "output_dir": str(out / name)},
                                         indent=4))
            if (evals := src_out / "eval" / src_run.name / done.name).exists():
                shutil.copytree(evals, out / "eval" / name / done.name, dirs_exist_ok=True)
    (checkpoints / "last").symlink_to(ckpt.name)
    branch_minutes_path(out, name).write_text(json.dumps(minutes, indent=2))
    return {**src_plan, "minutes": None, "steps": args.steps, "save_freq": save_freq,
            "branched_from": str(ckpt.relative_to(REPO) if ckpt.is_relative_to(REPO) else ckpt),
            "anneal_steps": args.anneal_steps, "resume_args": args.rdp_arg}


def plan_path(out: Path, name: str) -> Path:
    return out / f"{name}_plan.json"


def read_plan(out: Path, name: str) -> dict:
    """The steps, checkpoints and threads a policy's run was planned with ({} if none was)."""
    path = plan_path(out, name)
    return json.loads(path.read_text()) if path.exists() else {}


def extended_plan(plan: dict, steps: int, config: Path, anneal_steps: int = 0) -> dict:
    """The plan of a fixed-step run trained on to ``steps``. Only a constant learning rate carries over:
    a schedule that decays over the old budget would jump when stretched to the new one."""
    if steps < plan["steps"] or steps % plan["save_freq"]:
        raise SystemExit(f"a run planned for {plan['steps']} steps, a checkpoint every {plan['save_freq']}, "
                         f"can only go on to a larger multiple of {plan['save_freq']}, not {steps}")
    if not config.exists():
        raise SystemExit(f"no {config} to go on from: train the run to its {plan['steps']} steps first")
    if (scheduler := schedule_of(config)) not in CONSTANT_SCHEDULES:
        raise SystemExit(f"the run's learning-rate schedule {scheduler!r} is set by its {plan['steps']}-step "
                         "budget and cannot be stretched: train a new run with another --out-dir")
    return {**plan, "steps": steps, "anneal_steps": anneal_steps or None}


def train(name: str, data: Path, args: argparse.Namespace, out: Path) -> None:
    """Train ``name`` to its step budget, resuming from its last checkpoint if a run was stopped."""
    split_args, env = thread_split(name, args)
    policy_args = POLICIES[name][0](args.variant) + split_args + (args.rdp_arg if name == "rdp" else [])
    run_dir = out / name
    check_same_data(run_dir, args.mirror)
    if plan := read_plan(out, name):
        asked = {"steps": args.steps} if args.steps else {"minutes": args.minutes}
        if args.steps and plan.get("steps") != args.steps and not plan.get("minutes"):
            plan = extended_plan(plan, args.steps, last_train_config(run_dir), args.anneal_steps)
            plan_path(out, name).write_text(json.dumps(plan, indent=2))
        elif (plan.get("anneal_steps") or 0) != args.anneal_steps:
            raise SystemExit(f"{out} holds a {name} run planned with --anneal-steps "
                             f"{plan.get('anneal_steps') or 0}, not {args.anneal_steps}: pass the same, or "
                             "another --out-dir")
        elif any(plan.get(k) != v for k, v in asked.items()):
            planned = f"{plan['steps']} steps" + (f" ({plan['minutes']:g} "
                                                  f"minutes)" if plan.get("minutes") else "")
            raise SystemExit(f"{out} holds a {name} run planned for {planned}, not {asked}: pass another "
                             "--out-dir, or the same budget to resume it")
    elif args.branch_from:
        if (out / name).exists():
            raise SystemExit(f"{out / name} holds an unplanned run: move it away or pass another --out-dir")
        plan = branch(name, args.branch_from, args, out)
        plan_path(out, name).write_text(json.dumps(plan, indent=2))
    else:
        if args.steps:  # a fixed step count: no calibration, the minutes are what the run takes
            seconds, steps = None, args.steps
        else:
            seconds = calibrate(name, policy_args, data, args, out, env)
            steps = max(args.checkpoints,
                        int(args.minutes * 60 / seconds) // args.checkpoints * args.checkpoints)
        plan = {"minutes": None if args.steps else args.minutes, "seconds_per_step": seconds, "steps": steps,
                "save_freq": steps // args.checkpoints,
                "train_threads": args.train_threads or None,  # DP's OMP_NUM_THREADS is in no train config
                "anneal_steps": args.anneal_steps or None}
        plan_path(out, name).write_text(json.dumps(plan, indent=2))
    done = sorted(int(p.name) for p in (run_dir / "checkpoints").glob("[0-9]*")) if run_dir.exists() else []
    if done and done[-1] >= plan["steps"]:
        return
    part = len(list(out.glob(f"{name}_train_part*.log")))
    log = out / f"{name}_train_part{part}.log"
    if done:
        run(resume_command(run_dir, plan["steps"], *anneal_args(plan), *plan.get("resume_args", [])), log,
            env)
    else:
        shutil.rmtree(run_dir, ignore_errors=True)  # a run stopped before its first checkpoint
        if plan.get("anneal_steps"):
            policy_args = [*policy_args, f"--policy.scheduler_decay_steps={plan['anneal_steps']}"]
        run(train_command([*policy_args, *common_train_args(args, data)], [], run_dir, plan["steps"],
                          plan["save_freq"], "--log_freq=100"), log, env)


def raw_weights_checkpoint(ckpt: Path, dest: Path) -> Path:
    """A copy of an RDP checkpoint with its raw (non-EMA) weights in model.safetensors."""
    from safetensors.torch import load_file, save_file

    from lerobot_rdp.modeling_rolling_diffusion import TRAINING_WEIGHTS_NAME

    if not (dest / "model.safetensors").exists():
        shutil.copytree(ckpt, dest, dirs_exist_ok=True)
        saved = load_file(str(ckpt / TRAINING_WEIGHTS_NAME))
        raw = {k.removeprefix("raw."): v for k, v in saved.items() if k.startswith("raw.")}
        save_file(raw, str(dest / "model.safetensors"), metadata={"format": "pt"})
        (dest / TRAINING_WEIGHTS_NAME).unlink()
    return dest


def evaluate(ckpt: Path, eval_root: Path, args: argparse.Namespace,
             eval_overrides: tuple[str, ...] = ()) -> dict:
    return summarise([cached_eval(ckpt, args.variant, seed, args.episodes,
                                  eval_root / f"seed{seed}_ep{args.episodes}", *eval_overrides)
                      for seed in args.eval_seeds])


def summarise(per_seed: list[dict]) -> dict:
    """One checkpoint's score: the mean over eval seeds, their spread for the plot's bars, each seed's."""
    return {**over_seeds(per_seed), "per_seed": per_seed}


def recurring_far_misses(points: list[dict]) -> list[tuple[int, int, int]]:
    """``(eval seed, episode, checkpoints)`` of each start that was a far miss at two or more of a
    curve's checkpoints, the most frequent first: a few hard starts failing again and again, rather than
    misses spread at random, point at what the policy cannot do from there."""
    counts = Counter((o["seed"], episode) for pt in points for o in pt.get("per_seed", [])
                     for episode in o.get("far_miss_episodes", []))
    return sorted(((seed, episode, n) for (seed, episode), n in counts.items() if n > 1),
                  key=lambda t: (-t[2], t[0], t[1]))


def print_recurring_far_misses(curves: dict[str, list[dict]], most: int = 8) -> None:
    for label, points in curves.items():
        recorded = [pt for pt in points
                    if pt.get("per_seed") and all("far_miss_episodes" in o for o in pt["per_seed"])]
        if recurring := recurring_far_misses(recorded):
            starts = ", ".join(f"seed {seed} episode {episode} ({n}x)"
                               for seed, episode, n in recurring[:most])
            more = f" and {len(recurring) - most} more" if len(recurring) > most else ""
            print(f"{label}: far misses on the same start at several of its {len(recorded)} checkpoints: "
                  f"{starts}{more}")


def included_curves(path: Path, variant: str, episodes: int, seeds: list[int]) -> dict[str, list[dict]]:
    """Another run's curves, scored on this run's eval seeds only, so both are averaged over the same
    episodes: a run evaluated on more seeds is cut down to these from its per-seed scores."""
    other = json.loads(path.read_text())
    if (other["variant"], other["episodes"]) != (variant,
                                                 episodes) or not set(seeds) <= set(other["eval_seeds"]):
        raise SystemExit(f"{path} is for {other['variant']} with {other['episodes']} episodes x seeds "
                         f"{other['eval_seeds']}: not comparable with this run's {variant}, {episodes} "
                         f"episodes x seeds {seeds}")
    if other["eval_seeds"] == seeds:
        return other["curves"]
    curves = {}
    for label, points in other["curves"].items():
        curves[label] = []
        for pt in points:
            by_seed = {o["seed"]: o for o in pt.get("per_seed", [])}
            if not set(seeds) <= set(by_seed):
                raise SystemExit(f"{path}: {label} at step {pt['step']} has no per-seed scores for seeds "
                                 f"{seeds}")
            curves[label].append({**pt, **summarise([by_seed[s] for s in seeds])})
    return curves


def chosen_curves(included: dict[str, list[dict]], texts: list[str], source: Path) -> dict[str, list[dict]]:
    """The included curves whose label starts with one of ``texts`` (all of them when none is given); a
    text that picks none is refused, so a misspelt one cannot drop a baseline from the plot unnoticed."""
    if not texts:
        return included
    if missed := [t for t in texts if not any(label.startswith(t) for label in included)]:
        raise SystemExit(f"--include-label {missed}: no curve of {source} has a label that starts so; its "
                         f"labels: {list(included)}")
    return {label: points for label, points in included.items() if label.startswith(tuple(texts))}


def add_included(curves: dict[str, list[dict]], included: dict[str, list[dict]], source: Path) -> None:
    """Add another run's curves; one whose label this run already uses is named after its file, so
    neither curve replaces the other (two runs of one label differ in what the label leaves out)."""
    for label, points in included.items():
        if label in curves and curves[label] != points:
            label = f"{label}, {source.name}"
        curves.setdefault(label, points)


def curve(name: str, args: argparse.Namespace, out: Path, raw: bool = False) -> list[dict]:
    run_dir = out / name
    minutes = checkpoint_minutes(out, name)
    points = []
    ckpt_dirs = sorted((run_dir / "checkpoints").glob("[0-9]*"), key=lambda p: int(p.name))
    for ckpt_dir in ckpt_dirs[-1:] if raw else ckpt_dirs:  # the raw weights: the last checkpoint only
        step = int(ckpt_dir.name)
        ckpt = ckpt_dir / "pretrained_model"
        if raw:
            ckpt = raw_weights_checkpoint(ckpt, out / f"{name}_raw" / ckpt_dir.name)
        res = evaluate(ckpt, out / "eval" / (f"{name}_raw" if raw else name) / ckpt_dir.name, args)
        points.append({"step": step, "minutes": round(minutes.get(step, float("nan")), 2), **res})
    return points


def branch_source(plan: dict) -> tuple[dict, int | None]:
    """The policy config a branched run started from, and its step; empty where the run is not a
    branch or its source is gone (a label then names only what the run ended with)."""
    if not plan.get("branched_from"):
        return {}, None
    ckpt = REPO / plan["branched_from"]  # an absolute path stays itself
    config = train_config(ckpt)
    return json.loads(config.read_text())["policy"] if config.exists() else {}, int(ckpt.name)


def run_settings(run_dir: Path, plan: dict, variant: str) -> str:
    """What the run's training config sets that a reader of the curve needs: lr, draws, EMA, threads."""
    cfg = json.loads(last_train_config(run_dir).read_text())
    pol = cfg["policy"]
    threads = plan.get("train_threads")  # runs planned before the split was recorded: torch's default
    parts = [f"lr {pol.get('optimizer_lr', '?'):g}",
             f"{cfg['num_workers']} worker{'s' * (cfg['num_workers'] != 1)}, "
             f"{threads or 'default'} thread{'s' * (threads != 1)}"]
    if cfg.get("seed", DEFAULT_SEED) != DEFAULT_SEED:  # two runs that differ only in seed stay two curves
        parts.append(f"training seed {cfg['seed']}")
    if trained_on_mirrored(run_dir):
        parts.append("mirrored demos")
    sched = cfg.get("scheduler") or {}
    kind = sched.get("type", "cosine_annealing_with_warmup")
    # The cosine with warm-up (RDP's default, and DP's diffusers preset) goes unnamed; any other is named.
    if kind != "cosine_annealing_with_warmup" and (kind, sched.get("name")) != ("diffuser", "cosine"):
        parts.append(f"lr schedule {kind}")
    if pol.get("type") == "rolling_diffusion":  # what differs from the shipped config is named
        shipped = json.loads(rdp_config(variant).read_text())["policy"]
        ran = (pol.get("n_layers"), pol.get("dim_model"))
        if ran != (shipped.get("n_layers"), shipped.get("dim_model")):
            parts.append(f"denoiser {ran[0]} x {ran[1]}")
        defaults = RollingDiffusionConfig.__dataclass_fields__
        source, branch_step = branch_source(plan)
        for key in (k for k in RDP_RECIPE_FIELDS if k in pol):
            before = source.get(key, pol[key])
            if before != pol[key]:  # a branch that changed the setting: both values, and from when
                parts.append(f"{key} {before} to {pol[key]} from step {branch_step}")
            elif pol[key] != shipped.get(key, defaults[key].default):
                parts.append(f"{key} {pol[key]}")
    if pol.get("num_noise_draws", 1) != 1:
        parts.append(f"{pol['num_noise_draws']} noise draws")
    if "use_ema" in pol:
        parts.append("EMA" if pol["use_ema"] else "no EMA")
    if pol.get("type") == "diffusion":  # LeRobot 0.6.1's DiffusionPolicy keeps no EMA of its weights
        parts.append("no EMA")
        if "ENV" not in pol.get("normalization_mapping", {}):
            parts.append("environment state unscaled")
    return f" ({', '.join(parts)}, {cfg['steps']} steps)"


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharey="row")
    for label, points in report["curves"].items():
        if not points:
            continue
        for col, xkey in enumerate(("minutes", "step")):
            x = [p[xkey] for p in points]
            for row, (key, name) in enumerate((("avg_max_reward", "avg_max_reward"), ("pc_success",
                                                                                      "pc_success (%)"))):
                ax = axes[row, col]
                bars = ax.errorbar(x, [p[key] for p in points], yerr=[p[f"{key}_std"] for p in points],
                                   marker="o", capsize=3, label=label)
                seeds = [(p[xkey], s[key]) for p in points for s in p.get("per_seed", [])]
                if seeds:  # each eval seed's own score, so a mean of two is never read as one
                    ax.scatter([sx for sx, _ in seeds], [sy for _, sy in seeds], s=14, marker="x",
                               color=bars[0].get_color(), alpha=0.7)
                ax.set_ylabel(name)
                ax.set_xlabel("training minutes" if xkey == "minutes" else "training steps")
                ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()  # below the plots, where it hides no point
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=8)
    fig.suptitle(f"Push-T {report['variant']}: lerobot-train + lerobot-eval, {report['episodes']} episodes x "
                 f"seeds {report['eval_seeds']} ({report['machine']}); dots: the mean, bars: the spread, "
                 f"x: each seed", fontsize=10)
    fig.tight_layout(rect=(0, 0.03 * (1 + (len(labels) + 1) // 2), 1, 1))
    fig.savefig(path, dpi=110, bbox_inches="tight")  # a long label stays inside the picture


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variant", choices=["keypoints", "image"], default="keypoints")
    p.add_argument("--minutes", type=float, default=60.0, help="training budget of each policy")
    p.add_argument("--policies", nargs="+", choices=list(POLICIES), default=list(POLICIES))
    p.add_argument("--steps", type=int, default=None,
                   help="train this many steps instead of sizing the run to --minutes (a multiple of "
                        "--checkpoints)")
    p.add_argument("--checkpoints", type=int, default=5, help="evenly spaced checkpoints per run")
    p.add_argument("--calibration-steps", type=int, nargs=2, default=[100, 400], metavar=("FIRST", "LAST"),
                   help="the calibration run times its steps FIRST to LAST (fewer where a step takes "
                        "seconds)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--num-workers", type=int, default=2,
                   help="lerobot-train's data loader workers, every policy")
    p.add_argument("--train-threads", type=int, default=1,
                   help="torch threads of every policy's training process (0: torch's default)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[1000, 2000])
    p.add_argument("--rdp-arg", action="append", default=[], metavar="ARG",
                   help="an extra lerobot-train argument for RDP, e.g. --rdp-arg=--policy.num_noise_draws=4")
    p.add_argument("--anneal-steps", type=int, default=0, metavar="N",
                   help="end RDP's constant learning rate with a linear fall to zero over the last N steps")
    p.add_argument("--branch-from", type=Path, default=None, metavar="CHECKPOINT",
                   help="start a new --steps run (in a new --out-dir) from this checkpoint of another "
                        "constant-rate run, e.g. .../rdp/checkpoints/016614, to finish it another way")
    p.add_argument("--raw-weights", action="store_true",
                   help="also evaluate the raw (non-EMA) weights of RDP's last checkpoint")
    p.add_argument("--no-train", action="store_true", help="only evaluate and plot what is there")
    p.add_argument("--include", type=Path, action="append", default=[], metavar="JSON",
                   help="also plot the curves of another run's learning_curve.json (same variant and "
                        "episodes, "
                        "evaluated on at least this run's seeds: it is scored on these only)")
    p.add_argument("--include-label", action="append", default=[], metavar="TEXT",
                   help="of the --include files, plot only the curves whose label starts with TEXT "
                        "(repeatable), e.g. --include-label 'DP ('")
    p.add_argument("--mirror", action="store_true",
                   help="train on the demonstrations and their reflections across the goal T's axis "
                        "(keypoints; the import's --mirror=true)")
    p.add_argument("--out-dir", type=Path, default=None)
    p.add_argument("--zarr",
                   default=str(REPO.parent / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr"))
    args = p.parse_args()
    if args.steps is not None and (args.steps < args.checkpoints or args.steps % args.checkpoints):
        p.error(f"--steps {args.steps} must be a positive multiple of --checkpoints {args.checkpoints}")
    if (args.branch_from or args.anneal_steps) and (not args.steps or args.policies != ["rdp"]):
        p.error("--branch-from and --anneal-steps need --steps and --policies rdp: they change RDP's "
                "constant rate")
    if not 0 <= args.anneal_steps < (args.steps or 1):
        p.error(f"--anneal-steps {args.anneal_steps} must be >= 0 and below --steps")
    if args.mirror and args.variant != "keypoints":
        p.error("--mirror reflects keypoints only")
    if not 0 < args.calibration_steps[0] < args.calibration_steps[1]:
        p.error(f"--calibration-steps {args.calibration_steps}: FIRST must be positive and below LAST")

    out = args.out_dir or REPO / "outputs" / "learning_curve" / args.variant
    out.mkdir(parents=True, exist_ok=True)
    if not args.no_train:
        data_name = f"pusht_{args.variant}{MIRRORED_SUFFIX * args.mirror}"
        data = import_pusht_once(args.zarr, REPO / "outputs" / "data" / data_name, args.variant,
                                 REPO / "outputs" / "data" / f"import_{data_name}.log", mirror=args.mirror)
        for name in args.policies:
            train(name, data, args, out)
    # each policy's own plan: a run resumed or planned by --steps may differ from this command's budget
    plans = {name: plan for name in args.policies if (plan := read_plan(out, name))}
    curves = {}
    for name in args.policies:
        if (out / name / "checkpoints").exists():
            label = POLICIES[name][1] + run_settings(out / name, plans.get(name, {}), args.variant)
            curves[label] = curve(name, args, out)
            if args.raw_weights and name == "rdp":
                curves[label + ", raw weights (no EMA)"] = curve(name, args, out, raw=True)
    for path in args.include:
        included = included_curves(path, args.variant, args.episodes, args.eval_seeds)
        add_included(curves, chosen_curves(included, args.include_label, path), path)
    import platform

    report = {"variant": args.variant, "minutes_budget": None if args.steps else args.minutes,
              "steps": args.steps,
              "plans": plans,
              "batch_size": args.batch_size,
              "seed": args.seed, "episodes": args.episodes, "eval_seeds": args.eval_seeds,
              "date": datetime.now().strftime("%Y-%m-%d"),
              "machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores", "curves": curves}
    (out / "learning_curve.json").write_text(json.dumps(report, indent=2))
    plot(report, out / "learning_curve.png")

    print(f"\nPush-T {args.variant}: {args.episodes} episodes x eval seeds {args.eval_seeds}")
    print(f"{'policy':<62} {'step':>6} {'min':>6} {'avg_max_reward':>16} {'pc_success':>12} "
          f"{'pc_near_miss':>12} {'pc_far_miss':>11}")
    for label, points in curves.items():
        for pt in points:
            misses = " ".join(f"{pt[key]:>{width}.1f}" if key in pt else f"{'-':>{width}}"
                              for key, width in (("pc_near_miss", 12), ("pc_far_miss", 11)))
            print(f"{label:<62} {pt['step']:>6} {pt['minutes']:>6.1f} {pt['avg_max_reward']:>9.3f} ± "
                  f"{pt['avg_max_reward_std']:.3f} {pt['pc_success']:>6.1f} ± {pt['pc_success_std']:.1f} "
                  f"{misses}")
    print(MISS_LEGEND)
    print_recurring_far_misses(curves)
    print(f"\nwrote {out / 'learning_curve.json'} and {out / 'learning_curve.png'}")


if __name__ == "__main__":
    sys.exit(main())
