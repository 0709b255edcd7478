"""LeRobot's command lines on Push-T (import, ``lerobot-train``, ``lerobot-eval``), running them and
reading their results: one copy, shared by the benchmarks and the demo.

Each run prints its command line, as LeRobot's scripts do, and writes its output to a log file when one
is given. Runs are offline (``HF_HUB_OFFLINE=1``) unless a Hub dataset is asked for.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import numpy as np

BIN = Path(sys.executable).parent  # the console scripts of this environment
OBS_TYPE = {"keypoints": "environment_state_agent_pos", "image": "pixels_agent_pos"}
# A log record: its time and text. tqdm's bar shares lines with the records, so they are found anywhere.
LOG_RECORD = re.compile(r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) (.*?)(?=INFO \d{4}-|$)")
STEP_RECORD = re.compile(r"\bstep:(\d+) ")
# An episode whose best reward reached this without success ended near the goal: Push-T's reward is the
# T's coverage divided by 0.95, clipped at 1, so 0.9 is a coverage of 0.855 or more.
NEAR_MISS_REWARD = 0.9
# An episode whose best reward stayed below this never got the T near its place: a far miss.
FAR_MISS_REWARD = 0.3
# The line every benchmark that counts misses prints under its table.
MISS_LEGEND = (f"pc_near_miss: episodes that failed with a best reward of {NEAR_MISS_REWARD} or more (the T "
               f"almost in place); pc_far_miss: a best reward below {FAR_MISS_REWARD}")


def run_env(offline: bool = True, **extra: str) -> dict[str, str]:
    env = dict(os.environ, WANDB_MODE="disabled", **extra)
    if offline:
        env["HF_HUB_OFFLINE"] = "1"
    return env


def run(args: list, log: Path | None = None, env: dict[str, str] | None = None) -> None:
    """Run a command line (to ``log`` if given, else to this terminal); raise if it fails."""
    args = [str(a) for a in args]
    print("+", " ".join(args), *([f"> {log}"] if log else []), flush=True)
    if log is None:
        subprocess.run(args, check=True, env=env or run_env())
        return
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as f:
        subprocess.run(args, check=True, env=env or run_env(), stdout=f, stderr=subprocess.STDOUT)


def import_pusht_once(zarr: str | Path, root: Path, variant: str, log: Path | None = None,
                      mirror: bool = False) -> Path:
    """The Push-T zarr imported as a LeRobot dataset at ``root`` (done once; a finished import is kept);
    ``mirror``: with each episode's reflection too (``--mirror=true``)."""
    if not (root / "meta" / "info.json").exists():
        run([BIN / "lerobot-rdp-import-pusht", f"--zarr={zarr}", f"--root={root}", f"--variant={variant}",
             *(["--mirror=true"] if mirror else [])], log)
    return root


def dataset_args(root: Path | None, variant: str = "keypoints", repo_id: str | None = None) -> list[str]:
    """``lerobot-train``'s dataset arguments: a local import, or a Hub dataset (``root=None``).

    """
    if root is None:
        return [f"--dataset.repo_id={repo_id}", "--dataset.root=null"]
    return [f"--dataset.repo_id={repo_id or f'local/pusht_{variant}'}", f"--dataset.root={root}"]


def video_decoder_note() -> str | None:
    """One line on LeRobot's torchcodec traceback, where torchcodec is installed but cannot load
    (FFmpeg's libraries missing): ``lerobot-train`` and ``lerobot-eval`` print it at start-up."""
    import importlib
    import importlib.util

    if importlib.util.find_spec("torchcodec") is None:
        return None
    try:
        importlib.import_module("torchcodec.decoders")
    except Exception:  # noqa: BLE001 - any failure to load is what LeRobot reports
        return ("Note: LeRobot prints a torchcodec traceback below because FFmpeg's libraries are not "
                "installed; Push-T keypoints hold no video, so it changes nothing and can be ignored.")
    return None


def train_command(policy_args: list[str], data_args: list[str], output_dir: Path, steps: int,
                  save_freq: int | None = None, *extra: str) -> list[str]:
    return [str(BIN / "lerobot-train"), *policy_args, *data_args, f"--steps={steps}",
            f"--save_freq={save_freq or steps}", f"--output_dir={output_dir}", *extra]


CONSTANT_SCHEDULES = ("constant_with_warmup",)  # LeRobot schedules whose rate ignores the budget


def train_config(ckpt_dir: Path) -> Path:
    """The train config a checkpoint (``<run>/checkpoints/<step>``) was saved with."""
    return ckpt_dir / "pretrained_model" / "train_config.json"


def last_train_config(run_dir: Path) -> Path:
    """The train config of a run's last checkpoint: what ``--resume=true`` goes on from."""
    return train_config(run_dir / "checkpoints" / "last")


def schedule_of(config: Path) -> str | None:
    """The LeRobot learning-rate schedule a train config names."""
    return (json.loads(config.read_text()).get("scheduler") or {}).get("type")


def resume_command(run_dir: Path, steps: int, *extra: str) -> list[str]:
    """``lerobot-train`` going on from ``run_dir``'s last checkpoint to ``steps`` in all."""
    return [str(BIN / "lerobot-train"), f"--config_path={last_train_config(run_dir)}", "--resume=true",
            f"--steps={steps}", f"--output_dir={run_dir}", *extra]


def eval_command(checkpoint: Path, variant: str, seed: int, episodes: int, output_dir: Path,
                 *overrides: str) -> list[str]:
    """``lerobot-eval`` on gym-pusht, on the CPU, with the env observation that matches ``variant``.

    ``--eval.use_async_envs=false``: LeRobot 0.6.1's async gym-pusht envs fail (``NamespaceNotFound``).
    """
    return [str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", *overrides, "--env.type=pusht",
            f"--env.obs_type={OBS_TYPE[variant]}", f"--eval.n_episodes={episodes}", "--eval.batch_size=10",
            "--eval.use_async_envs=false", "--policy.device=cpu", f"--seed={seed}",
            f"--output_dir={output_dir}"]


def cached_eval(checkpoint: Path, variant: str, seed: int, episodes: int, eval_dir: Path,
                *overrides: str) -> dict:
    """One seed's scores, from ``eval_dir/eval_info.json``, running ``lerobot-eval`` there first if it
    has none. The run writes beside it and is moved in only when it finished, so an interrupted one is
    redone rather than read; its log is ``eval_dir`` + ``.log``."""
    info = eval_dir / "eval_info.json"
    if not info.exists():
        tmp = eval_dir.with_name(eval_dir.name + "_partial")
        shutil.rmtree(tmp, ignore_errors=True)
        run(eval_command(checkpoint, variant, seed, episodes, tmp, *overrides),
            eval_dir.with_name(eval_dir.name + ".log"))
        shutil.rmtree(eval_dir, ignore_errors=True)
        tmp.rename(eval_dir)
    saved = json.loads(info.read_text())
    overall = saved["overall"]
    return {"seed": seed, "avg_max_reward": overall["avg_max_reward"], "pc_success": overall["pc_success"],
            **misses(saved), "far_miss_episodes": far_miss_episodes(saved),
            "n_episodes": overall["n_episodes"]}


def over_seeds(per_seed: list[dict]) -> dict[str, float]:
    """One checkpoint's scores over its eval seeds: the mean, and the spread of reward and success that
    a plot's bars show. A miss share is given only where every seed recorded it (evaluations saved
    before it was recorded have none), so a mean is never taken over some of the seeds."""
    summary = {}
    for key in ("avg_max_reward", "pc_success"):
        values = [o[key] for o in per_seed]
        summary |= {key: float(np.mean(values)), f"{key}_std": float(np.std(values))}
    for key in ("pc_near_miss", "pc_far_miss"):
        if all(key in o for o in per_seed):
            summary[key] = float(np.mean([o[key] for o in per_seed]))
    return summary


def is_near_miss(max_reward: float, success: bool) -> bool:
    """A failed episode whose T got almost in place."""
    return max_reward >= NEAR_MISS_REWARD and not success


def is_far_miss(max_reward: float) -> bool:
    """An episode whose T never got near its place."""
    return max_reward < FAR_MISS_REWARD


def episode_scores(eval_info: dict) -> tuple[list[float], list[bool]]:
    """Each episode's best reward and success, in lerobot-eval's episode order."""
    rewards, successes = [], []
    for task in eval_info["per_task"]:
        rewards += task["metrics"]["max_rewards"]
        successes += task["metrics"]["successes"]
    if not rewards or len(rewards) != len(successes):
        raise ValueError(f"eval_info.json has {len(rewards)} max_rewards and {len(successes)} successes: "
                         f"not a finished lerobot-eval of Push-T")
    return rewards, successes


def misses(eval_info: dict) -> dict[str, float]:
    """The shares of episodes that failed near the goal and far from it: they tell a policy that gets
    close but does not finish (success is the bottleneck) from one that sometimes never gets going (the
    mean reward hides which)."""
    rewards, successes = episode_scores(eval_info)
    near = sum(is_near_miss(r, ok) for r, ok in zip(rewards, successes, strict=True))
    far = sum(is_far_miss(r) for r in rewards)
    return {"pc_near_miss": 100.0 * near / len(rewards), "pc_far_miss": 100.0 * far / len(rewards)}


def far_miss_episodes(eval_info: dict) -> list[int]:
    """The far misses' episode indices. An eval seed fixes each episode's starting state, so an index
    that recurs from one checkpoint to the next is a start the policy keeps failing, not bad luck."""
    return [i for i, r in enumerate(episode_scores(eval_info)[0]) if is_far_miss(r)]


def log_records(log: Path) -> list[tuple[datetime, str]]:
    """Every (time, text) record of a lerobot-train log, in order."""
    return [(datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S"), m.group(2))
            for line in log.read_text(errors="replace").replace("\r", "\n").splitlines()
            for m in LOG_RECORD.finditer(line)]


def measure_seconds_per_step(train_args: list[str], work_dir: Path, log: Path, env: dict[str, str],
                             steps: int = 400, first: int = 100) -> float:
    """Seconds per step of ``lerobot-train <train_args>`` here, timed from step ``first`` to ``steps``.

    Used to size a run's steps to a wall-clock budget, so that its learning-rate schedule ends with the
    budget. Past ``first`` the loader's start-up is over; 300 timed steps rather than 100 keep one slow
    stretch of a shared machine from moving the plan of a long run much. ``work_dir`` is removed
    afterwards.
    """
    shutil.rmtree(work_dir, ignore_errors=True)
    run(train_command(train_args, [], work_dir, steps, steps, f"--log_freq={math.gcd(first, steps)}"), log,
        env)
    stamps = {int(m.group(1)): when for when, text in log_records(log) if (m := STEP_RECORD.search(text))}
    if first not in stamps or steps not in stamps:
        raise RuntimeError(f"{log} has no log record of step {first} or {steps}: did the calibration run "
                           f"fail?")
    shutil.rmtree(work_dir, ignore_errors=True)
    # The log's clock has whole seconds: a run shorter than one counts as one.
    return max(1.0, (stamps[steps] - stamps[first]).total_seconds()) / (steps - first)
