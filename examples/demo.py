"""The main job in one command: import Push-T keypoints, train RDP with lerobot-train, evaluate it with
lerobot-eval on gym-pusht, and print the score and the per-step latency.

    make demo                               # the shared zarr, ../shared/data/pusht/...
    PUSHT_ZARR=/path/to/pusht_cchi_v7_replay.zarr make demo
    DEMO_DATASET=lerobot/pusht_keypoints make demo   # from the Hugging Face Hub instead (needs internet)
    DEMO_STEPS=500 DEMO_EPISODES=10 make demo        # a quicker, weaker run

Everything goes under outputs/demo/. A finished import is reused; a finished training run is not
overwritten (the run gets a new folder).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
OUT = REPO / "outputs" / "demo"
CONFIG = REPO / "configs" / "pusht_keypoints.json"


def run(args: list[str]) -> None:
    print("+", " ".join(args), flush=True)
    env = dict(os.environ, WANDB_MODE="disabled")
    if "DEMO_DATASET" not in os.environ:
        env["HF_HUB_OFFLINE"] = "1"
    subprocess.run(args, check=True, env=env)


def dataset_args() -> list[str]:
    """Use the Hub dataset the user named, or import the zarr once into outputs/demo/data."""
    if hub := os.environ.get("DEMO_DATASET"):
        return [f"--dataset.repo_id={hub}", "--dataset.root=null"]
    root = OUT / "data" / "pusht_keypoints"
    if not (root / "meta" / "info.json").exists():
        zarr = os.environ.get("PUSHT_ZARR", str(REPO.parent / "shared" / "data" / "pusht" / "pusht_cchi_v7_replay.zarr"))
        run([str(BIN / "lerobot-rdp-import-pusht"), f"--zarr={zarr}", f"--root={root}", "--variant=keypoints"])
    return ["--dataset.repo_id=local/pusht_keypoints", f"--dataset.root={root}"]


def fresh_dir(base: Path) -> Path:
    """Never overwrite an earlier run: pick the first unused numbered folder."""
    i = 0
    while (base.parent / f"{base.name}_{i}").exists():
        i += 1
    return base.parent / f"{base.name}_{i}"


def latency_ms(checkpoint: Path) -> dict[str, float]:
    sys.path.insert(0, str(REPO / "benchmarks"))
    from harness import select_action_latencies_ms

    from lerobot_rdp import RollingDiffusionPolicy

    times = select_action_latencies_ms(RollingDiffusionPolicy.from_pretrained(checkpoint))
    return {"p50": float(np.median(times)), "p99": float(np.percentile(times, 99))}


def main() -> None:
    steps = os.environ.get("DEMO_STEPS", str(json.loads(CONFIG.read_text())["steps"]))
    episodes = os.environ.get("DEMO_EPISODES", "50")
    train_dir = fresh_dir(OUT / "train")
    t0 = time.time()
    run([str(BIN / "lerobot-train"), f"--config_path={CONFIG}", *dataset_args(), f"--steps={steps}",
         f"--save_freq={steps}", f"--output_dir={train_dir}"])
    train_min = (time.time() - t0) / 60
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    eval_dir = train_dir / "eval"
    run([str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=pusht",
         "--env.obs_type=environment_state_agent_pos", f"--eval.n_episodes={episodes}", "--eval.batch_size=10",
         "--eval.use_async_envs=false", "--policy.device=cpu", f"--output_dir={eval_dir}"])
    overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]
    lat = latency_ms(checkpoint)
    summary = {
        "steps": int(steps),
        "train_minutes": round(train_min, 1),
        "n_episodes": overall["n_episodes"],
        "avg_max_reward": round(overall["avg_max_reward"], 3),
        "pc_success": overall["pc_success"],
        "select_action_ms_p50": round(lat["p50"], 3),
        "select_action_ms_p99": round(lat["p99"], 3),
        "checkpoint": str(checkpoint),
    }
    (train_dir / "demo_summary.json").write_text(json.dumps(summary, indent=2))
    print("\n=== RDP on Push-T keypoints ===")
    for k, v in summary.items():
        print(f"{k:>22}: {v}")


if __name__ == "__main__":
    main()
