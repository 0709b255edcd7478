"""The main job in one command: import Push-T keypoints, train RDP with lerobot-train, evaluate it with
lerobot-eval on gym-pusht, and print the score and the per-step latency.

    make demo                               # Push-T's zarr unzipped in the clone (pusht/...)
    PUSHT_ZARR=/path/to/pusht_cchi_v7_replay.zarr make demo
    DEMO_DATASET=lerobot/pusht_keypoints make demo   # from the Hugging Face Hub instead (needs internet)
    DEMO_MINUTES=10 make demo                       # a shorter training budget (default 35 minutes)
    DEMO_STEPS=500 DEMO_EPISODES=10 make demo        # a fixed number of steps, no pace measurement

The training budget is wall-clock: a short run measures this machine's seconds per step first, and the
demo trains as many steps as fit in DEMO_MINUTES, up to the config's `steps`, so that the learning-rate
schedule ends with the budget on a slow machine as on a fast one. Where the run was faster than that
measurement (a machine whose first steps are its slowest) and the rate is constant, it goes on from its
checkpoint for the minutes left. It then evaluates the checkpoint on DEMO_SEEDS (default 1000 2000) x
DEMO_EPISODES (default 50) gym-pusht episodes.

Everything goes under outputs/demo/. A finished import is reused; a finished training run is not
overwritten (the run gets a new folder).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from lerobot_rdp.pusht.lerobot_runs import (
    CONSTANT_SCHEDULES,
    eval_command,
    import_pusht_once,
    last_train_config,
    measure_seconds_per_step,
    misses,
    over_seeds,
    resume_command,
    run,
    run_env,
    schedule_of,
    train_command,
    video_decoder_note,
)
from lerobot_rdp.pusht.lerobot_runs import dataset_args as lerobot_dataset_args

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "outputs" / "demo"
CONFIG = REPO / "configs" / "pusht_keypoints.json"
# Where the demo looks for Diffusion Policy's Push-T zarr when PUSHT_ZARR is not set: unzipped in the
# clone, or in a data folder beside it.
ZARR_PLACES = [REPO / "pusht" / "pusht_cchi_v7_replay.zarr",
               REPO.parent / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr"]
ZARR_SOURCE = "https://diffusion-policy.cs.columbia.edu/data/training/pusht.zip"


def pusht_zarr() -> Path:
    if zarr := os.environ.get("PUSHT_ZARR"):
        return Path(zarr)
    found = next((place for place in ZARR_PLACES if place.is_dir()), None)
    if found is None:
        raise SystemExit(f"Push-T's zarr is not in {[str(p) for p in ZARR_PLACES]}: download {ZARR_SOURCE}, "
                         "unzip it in the clone, or point PUSHT_ZARR at pusht_cchi_v7_replay.zarr")
    return found


def demo_env() -> dict[str, str]:
    return run_env(offline="DEMO_DATASET" not in os.environ)


def dataset_args() -> list[str]:
    """Use the Hub dataset the user named, or import the zarr once into outputs/demo/data."""
    if hub := os.environ.get("DEMO_DATASET"):
        return lerobot_dataset_args(None, repo_id=hub)
    root = import_pusht_once(pusht_zarr(), OUT / "data" / "pusht_keypoints", "keypoints")
    return lerobot_dataset_args(root)


def fresh_dir(base: Path) -> Path:
    """Never overwrite an earlier run: pick the first unused numbered folder."""
    i = 0
    while (base.parent / f"{base.name}_{i}").exists():
        i += 1
    return base.parent / f"{base.name}_{i}"


def latency_ms(checkpoint: Path) -> dict[str, float]:
    from lerobot_rdp import RollingDiffusionPolicy
    from lerobot_rdp.latency import select_action_latencies_ms

    times = select_action_latencies_ms(RollingDiffusionPolicy.from_pretrained(checkpoint))
    return {"p50": float(np.median(times)), "p99": float(np.percentile(times, 99))}


def budget_minutes() -> float:
    minutes = float(os.environ.get("DEMO_MINUTES", "35"))
    if not minutes > 0:
        raise SystemExit(f"DEMO_MINUTES must be a positive number of minutes, not {minutes}")
    return minutes


def config_steps() -> int:
    return int(json.loads(CONFIG.read_text())["steps"])


def planned_steps(train_dir: Path) -> tuple[int, float | None]:
    """DEMO_STEPS if set; otherwise as many steps as fit in DEMO_MINUTES here, up to the config's."""
    if steps := os.environ.get("DEMO_STEPS"):
        return int(steps), None
    minutes = budget_minutes()
    seconds = measure_seconds_per_step([f"--config_path={CONFIG}", *dataset_args()],
                                       train_dir.with_name(train_dir.name + "_pace"),
                                       train_dir.with_name(train_dir.name + "_pace.log"), demo_env())
    cap = config_steps()
    steps = min(cap, max(100, int(minutes * 60 / seconds) // 100 * 100))
    print(f"{seconds:.3f} s per step here: {steps} steps fit in {minutes:g} minutes (config: {cap})",
          flush=True)
    return steps, seconds


def steps_within(steps: int, seconds_taken: float, seconds_left: float, cap: int) -> int:
    """How far a run of ``steps`` that took ``seconds_taken`` can go on in ``seconds_left``, in hundreds of
    steps, up to ``cap``: at the pace it just kept, its start-up counted in, which a resume pays again."""
    if not (steps > 0 and seconds_taken > 0):
        raise ValueError(f"a finished run has steps and time: {steps} steps in {seconds_taken} s")
    more = int(max(0.0, seconds_left) * steps / seconds_taken) // 100 * 100
    return max(steps, min(cap, steps + more))


def train_on(train_dir: Path, steps: int, seconds_taken: float, seconds_left: float, cap: int) -> int:
    """Go on from the run's last checkpoint while the budget lasts; the steps it ends at. Only a constant
    rate goes on unchanged: a decaying one is set by the run's own step count, so such a run stops."""
    target = steps_within(steps, seconds_taken, seconds_left, cap)
    if target == steps:
        return steps
    if (schedule := schedule_of(last_train_config(train_dir))) not in CONSTANT_SCHEDULES:
        print(f"{seconds_left / 60:.1f} minutes left, but the {schedule!r} schedule ends with its {steps} "
              "steps: not trained on", flush=True)
        return steps
    print(f"{seconds_left / 60:.1f} minutes left: training on to {target} steps", flush=True)
    run(resume_command(train_dir, target), env=demo_env())
    return target


def evaluate(checkpoint: Path, eval_root: Path, seeds: list[int], episodes: int) -> dict:
    """lerobot-eval on each seed; the scores' mean and the per-seed ones, and the shares of near and far
    misses, which say whether the failures came close (see ``lerobot_runs.misses``)."""
    per_seed = []
    for seed in seeds:
        out = eval_root / f"seed{seed}"
        run(eval_command(checkpoint, "keypoints", seed, episodes, out), env=demo_env())
        saved = json.loads((out / "eval_info.json").read_text())
        per_seed.append(saved["overall"] | misses(saved))
    mean = over_seeds(per_seed)
    return {"n_episodes": sum(o["n_episodes"] for o in per_seed),
            "avg_max_reward": round(mean["avg_max_reward"], 3), "pc_success": round(mean["pc_success"], 1),
            "pc_near_miss": round(mean["pc_near_miss"], 1), "pc_far_miss": round(mean["pc_far_miss"], 1),
            "per_seed": {s: (round(o["avg_max_reward"], 3), round(o["pc_success"], 1)) for s,
                         o in zip(seeds, per_seed, strict=True)}}


def main() -> None:
    episodes = int(os.environ.get("DEMO_EPISODES", "50"))
    seeds = [int(s) for s in os.environ.get("DEMO_SEEDS", "1000 2000").split()]
    if episodes < 1 or not seeds:
        raise SystemExit("DEMO_EPISODES must be at least 1 and DEMO_SEEDS must name at least one seed")
    train_dir = fresh_dir(OUT / "train")
    t_start = time.time()
    if note := video_decoder_note():
        print(note, flush=True)
    steps, seconds_per_step = planned_steps(train_dir)
    t0 = time.time()
    run(train_command([f"--config_path={CONFIG}"], dataset_args(), train_dir, steps), env=demo_env())
    if seconds_per_step is not None:  # a budget of minutes, not DEMO_STEPS
        taken = time.time() - t0
        steps = train_on(train_dir, steps, taken, budget_minutes() * 60 - taken, config_steps())
    train_min = (time.time() - t0) / 60
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    scores = evaluate(checkpoint, train_dir / "eval", seeds, episodes)
    lat = latency_ms(checkpoint)
    summary = {
        "steps": steps,
        "seconds_per_step_measured": None if seconds_per_step is None else round(seconds_per_step, 3),
        "train_minutes": round(train_min, 1),
        **scores,
        "select_action_ms_p50": round(lat["p50"], 3),
        "select_action_ms_p99": round(lat["p99"], 3),
        "checkpoint": str(checkpoint),
        "total_minutes": round((time.time() - t_start) / 60, 1),
    }
    (train_dir / "demo_summary.json").write_text(json.dumps(summary, indent=2))
    print("\n=== RDP on Push-T keypoints ===")
    for k, v in summary.items():
        print(f"{k:>22}: {v}")


if __name__ == "__main__":
    main()
