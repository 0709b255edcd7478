"""Why does a trained RDP sometimes stop beside the T and stay there?

    python benchmarks/stall_probe.py --policy-path outputs/.../pretrained_model
    python benchmarks/stall_probe.py --policy-path … --episodes 50 --seeds 1000 2000 --still-steps 10
    python benchmarks/stall_probe.py --policy-path … --arms "as trained" "re-plan every step"

A far miss in Push-T is an episode whose T never gets near its place; in some, the agent looks as if it
has stopped beside the T. Two things feed the next action: the observation history and the rolling
window, the policy's own partly denoised plan. When the agent is at rest both say "at rest". This
probe tells the two apart. It plays the same episodes (the same env seeds and noise) in two arms:

- ``as trained``: the policy unchanged;
- ``re-plan when still``: once the emitted actions have stayed within ``--still-px`` pixels for
  ``--still-steps`` control steps (before the episode ends), the window is dropped
  (``drop_queued_actions``) and the next call re-runs the init phase from fresh noise on the same
  observations.

- ``re-plan every step`` (asked for by ``--arms``, as it costs ``num_init_steps`` evaluations a step):
  the window is dropped before every call, so each action comes from a fresh init phase on the current
  observations and no plan is carried from one step to the next: a chunk-free diffusion policy with
  the same denoiser. If it scores well above ``as trained``, what the window carries costs score.

If the re-plan gets the agent going and the far misses fall, the stall lives in the window; if the
agent stops again at once, the observations themselves map to "stay". Per arm the table gives the
scores, the episodes that came to rest, the re-plans per episode and the latency per control step
(p50 and p99: a re-plan costs ``num_init_steps`` evaluations). It also gives the agent's mean speed in
far misses, near misses and successes: an agent that wanders is not one that stops.

A near miss ends with the T almost in place. At each episode's best coverage the probe records the
T's distance from its goal position (px) and angle (degrees), and two coverages of what-ifs: the T
turned to the goal angle where it stood, and the T moved to the goal position at its own angle. If
turning it alone would have succeeded, the angle is what the policy failed to finish. Writes a JSON
and a PNG of the agent's speed over the episode and of the near misses' pose errors. Run nothing
heavy beside it.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from datetime import date
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from rollout import LoadedPolicy, make_pusht_env, policy_step  # noqa: E402
from tqdm import tqdm  # noqa: E402

from lerobot_rdp.pusht.geometry import GOAL_POSE, PushTGeometry  # noqa: E402
from lerobot_rdp.pusht.lerobot_runs import MISS_LEGEND, is_far_miss, is_near_miss  # noqa: E402

ARMS = ("as trained", "re-plan when still", "re-plan every step")
AS_TRAINED, REPLAN_WHEN_STILL, REPLAN_EVERY_STEP = ARMS
LINE_STYLES = dict(zip(ARMS, ("-", "--", ":"), strict=True))  # one per arm, so no two plot alike


def is_still(actions: list[np.ndarray], still_steps: int, still_px: float) -> bool:
    """The last ``still_steps`` actions all lie within ``still_px`` of their mean (env units)."""
    if len(actions) < still_steps:
        return False
    recent = np.stack(actions[-still_steps:])
    return bool(np.linalg.norm(recent - recent.mean(0), axis=-1).max() <= still_px)


def play(loaded: LoadedPolicy, env, seed: int, arm: str, still_steps: int, still_px: float) -> dict:
    """One episode of ``arm`` (one of ``ARMS``); the env seed and torch's seed are the episode's, so
    every arm starts alike."""
    if arm not in ARMS:
        raise ValueError(f"arm must be one of {ARMS}, got {arm!r}")
    torch.manual_seed(seed)
    obs, _ = env.reset(seed=seed)
    loaded.policy.reset()
    low, high = env.action_space.low, env.action_space.high
    actions, speeds, call_ms = [], [], []
    max_reward, success, first_rest, replans, since_replan = 0.0, False, None, 0, 0
    best_coverage, best_pose = -1.0, None
    while True:
        t0 = time.perf_counter()
        if arm == REPLAN_EVERY_STEP and actions:  # a fresh init phase each call: no carried plan
            loaded.policy.drop_queued_actions()
            replans += 1
        action = policy_step(loaded, obs)
        call_ms.append(1e3 * (time.perf_counter() - t0))
        actions.append(action)
        before = np.asarray(obs["agent_pos"], dtype=float)
        obs, reward, terminated, truncated, info = env.step(np.clip(action, low, high))
        speeds.append(float(np.linalg.norm(np.asarray(obs["agent_pos"], dtype=float) - before)))
        max_reward, since_replan = max(max_reward, float(reward)), since_replan + 1
        if info["coverage"] > best_coverage:
            best_coverage, best_pose = float(info["coverage"]), np.asarray(info["block_pose"], dtype=float)
        if terminated or truncated:
            success = bool(terminated)
            break
        if since_replan >= still_steps and is_still(actions, still_steps, still_px):
            if first_rest is None:
                first_rest = len(actions) - still_steps
            if arm == REPLAN_WHEN_STILL:
                loaded.policy.drop_queued_actions()
                replans, since_replan = replans + 1, 0
    return {"seed": seed, "max_reward": max_reward, "success": success, "first_rest": first_rest,
            "replans": replans, "speeds": speeds, "call_ms": call_ms,
            "best_coverage": best_coverage, "best_block_pose": best_pose.tolist(), **pose_errors(best_pose)}


@functools.cache
def geometry() -> PushTGeometry:
    """One goal polygon for every episode."""
    return PushTGeometry()


def succeeds(coverage: float) -> bool:
    """gym-pusht's success test, for a coverage the env never reached."""
    return PushTGeometry.reward_and_success(coverage)[1]


def pose_errors(pose: np.ndarray) -> dict[str, float]:
    """How far the T at ``pose`` (x, y, angle) is from its goal, and what fixing one part would cover."""
    turn = (pose[2] - GOAL_POSE[2] + np.pi) % (2 * np.pi) - np.pi
    return {"position_error_px": float(np.linalg.norm(pose[:2] - GOAL_POSE[:2])),
            "angle_error_deg": float(np.degrees(abs(turn))),
            "coverage_at_goal_angle": geometry().coverage(np.array([pose[0], pose[1], GOAL_POSE[2]])),
            "coverage_at_goal_position": geometry().coverage(np.array([*GOAL_POSE[:2], pose[2]]))}


def pose_summary(episodes: list[dict]) -> dict[str, float]:
    """Median pose errors at the best coverage of ``episodes``, and the shares that one fix would finish."""
    if not episodes:
        return {k: float("nan") for k in ("position_error_px", "angle_error_deg", "pc_done_by_angle",
                                           "pc_done_by_position")}
    return {"position_error_px": float(np.median([e["position_error_px"] for e in episodes])),
            "angle_error_deg": float(np.median([e["angle_error_deg"] for e in episodes])),
            "pc_done_by_angle": 100.0 * float(np.mean([succeeds(e["coverage_at_goal_angle"])
                                                       for e in episodes])),
            "pc_done_by_position": 100.0 * float(np.mean([succeeds(e["coverage_at_goal_position"])
                                                          for e in episodes]))}


def mean_speed(episodes: list[dict]) -> float:
    """Mean agent speed (px per control step) over every step of ``episodes``; NaN for none."""
    steps = [s for e in episodes for s in e["speeds"]]
    return float(np.mean(steps)) if steps else float("nan")


def summarise(episodes: list[dict]) -> dict:
    rewards = np.array([e["max_reward"] for e in episodes])
    rested = [e for e in episodes if e["first_rest"] is not None]
    calls = np.concatenate([e["call_ms"][1:] for e in episodes])  # the first call is the init phase
    far = [e for e in episodes if is_far_miss(e["max_reward"])]
    near = [e for e in episodes if is_near_miss(e["max_reward"], e["success"])]
    succeeded = [e for e in episodes if e["success"]]
    return {
        "avg_max_reward": float(rewards.mean()),
        "pc_success": 100.0 * float(np.mean([e["success"] for e in episodes])),
        "pc_near_miss": 100.0 * len(near) / len(episodes),
        "pc_far_miss": 100.0 * len(far) / len(episodes),
        "pc_came_to_rest": 100.0 * len(rested) / len(episodes),
        "pc_rested_and_far_miss": 100.0 * sum(e["first_rest"] is not None for e in far) / len(episodes),
        "replans_per_episode": float(np.mean([e["replans"] for e in episodes])),
        "far_miss_speed_px": mean_speed(far),
        "near_miss_speed_px": mean_speed(near),
        "success_speed_px": mean_speed(succeeded),
        **{f"near_miss_{k}": v for k, v in pose_summary(near).items()},
        **{f"success_{k}": v for k, v in pose_summary(succeeded).items() if k.endswith(("px", "deg"))},
        "p50_ms": float(np.percentile(calls, 50)),
        "p99_ms": float(np.percentile(calls, 99)),
    }


def median_speed(episodes: list[dict]) -> np.ndarray:
    """Median agent speed at each control step over ``episodes`` (NaN where none is still running)."""
    speeds = np.full((max(len(episodes), 1), max((len(e["speeds"]) for e in episodes), default=1)), np.nan)
    for i, e in enumerate(episodes):
        speeds[i, :len(e["speeds"])] = e["speeds"]
    with np.errstate(all="ignore"):
        return np.nanmedian(speeds, axis=0) if episodes else speeds[0]


def plot(results: dict[str, list[dict]], summary: dict[str, dict], path: Path) -> None:
    """Left: how fast the agent moves in far misses and in the other episodes. Middle: the scores.
    Right: where the first arm's near misses and successes left the T, against its goal pose."""
    fig, (ax, bx, cx) = plt.subplots(1, 3, figsize=(15, 4), gridspec_kw={"width_ratios": [2, 1, 1.3]})
    for arm, episodes in results.items():
        far = [e for e in episodes if is_far_miss(e["max_reward"])]
        other = [e for e in episodes if not is_far_miss(e["max_reward"])]
        style = LINE_STYLES[arm]
        ax.plot(median_speed(far), style, color="C3", label=f"{arm}: far misses ({len(far)})")
        ax.plot(median_speed(other), style, color="C0", label=f"{arm}: the others ({len(other)})")
    ax.set(xlabel="control step", ylabel="median agent speed (px per step)",
           title="Push-T: does the agent stop in a far miss?")
    ax.legend(fontsize=8)
    names = list(summary)
    x = np.arange(len(names))
    for k, (key, label) in enumerate((("pc_success", "success"), ("pc_far_miss", "far misses"),
                                      ("pc_came_to_rest", "came to rest"))):
        bx.bar(x + (k - 1) * 0.25, [summary[arm][key] for arm in names], 0.25, label=label)
    bx.set(xticks=x, xticklabels=names, ylabel="% of episodes")
    bx.legend(fontsize=8)
    arm, episodes = next(iter(results.items()))
    near = [e for e in episodes if is_near_miss(e["max_reward"], e["success"])]
    groups = (("successes", [e for e in episodes if e["success"]], "0.6"),
              ("near misses that the goal angle would finish",
               [e for e in near if succeeds(e["coverage_at_goal_angle"])], "C1"),
              ("the other near misses", [e for e in near if not succeeds(e["coverage_at_goal_angle"])], "C3"))
    for label, group, color in groups:
        cx.scatter([e["position_error_px"] for e in group], [e["angle_error_deg"] for e in group], s=14,
                   color=color, label=f"{label} ({len(group)})")
    cx.set(xlabel="T position error at best coverage (px)", ylabel="T angle error (degrees)",
           title=f"{arm}: how far from its goal pose")
    cx.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--episodes", type=int, default=50, help="per seed")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1000, 2000],
                        help="episode i of seed s plays env seed s + i")
    parser.add_argument("--still-steps", type=int, default=10)
    parser.add_argument("--still-px", type=float, default=1.0)
    parser.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS[:2]),
                        help="'as trained' alone halves the time when only the misses are wanted; "
                             "'re-plan every step' runs only when named")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/stall_probe"),
                        help="writes <out>.json and <out>.png")
    args = parser.parse_args()
    if args.still_steps < 2 or args.still_px <= 0:
        parser.error("--still-steps must be >= 2 and --still-px > 0")
    if not (Path(args.policy_path) / "model.safetensors").is_file():
        parser.error(f"{args.policy_path} holds no model.safetensors: pass a pretrained_model folder")

    loaded = LoadedPolicy.from_checkpoint(args.policy_path)
    torch.set_num_threads(loaded.policy.config.inference_threads or 1)
    env = make_pusht_env(loaded.policy)
    seeds = [s + i for s in args.seeds for i in range(args.episodes)]
    results = {}
    for arm in args.arms:
        results[arm] = [play(loaded, env, seed, arm, args.still_steps, args.still_px)
                        for seed in tqdm(seeds, desc=arm)]
    env.close()

    summary = {arm: summarise(episodes) for arm, episodes in results.items()}
    pose_cols = [c for c in next(iter(summary.values())) if c.startswith(("near_miss_", "success_"))
                 and not c.endswith("speed_px")]
    for cols in ([c for c in next(iter(summary.values())) if c not in pose_cols], pose_cols):
        print(f"{'arm':<20}" + "".join(f"{c:>{len(c) + 2}}" for c in cols))
        for arm, row in summary.items():
            print(f"{arm:<20}" + "".join(f"{row[c]:>{len(c) + 2}.3f}" for c in cols))
    base = summary.get(AS_TRAINED)
    for arm, replan in summary.items():
        if base is None or arm == AS_TRAINED:  # each re-plan arm against the policy as trained
            continue
        print(f"{arm} / as trained: success {replan['pc_success']:.1f} / {base['pc_success']:.1f} %, far "
              f"misses {replan['pc_far_miss']:.1f} / {base['pc_far_miss']:.1f} %, "
              f"p99 {replan['p99_ms'] / base['p99_ms']:.2f}x")
    print(f"at rest: the last {args.still_steps} actions within {args.still_px} px; speeds: the agent's "
          f"mean px per control step in those episodes; {MISS_LEGEND}; pose errors: medians at each "
          f"episode's best coverage; pc_done_by_angle / _position: the near misses that the T turned to "
          f"the goal angle where it stood / moved to the goal position at its own angle would finish")

    args.out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"policy_path": str(args.policy_path), "date": date.today().isoformat(),
               "seeds": args.seeds, "episodes_per_seed": args.episodes, "still_steps": args.still_steps,
               "still_px": args.still_px, "summary": summary,
               "episodes": {arm: [{k: v for k, v in e.items() if k not in ("speeds", "call_ms")}
                                  for e in eps] for arm, eps in results.items()}}
    args.out.with_suffix(".json").write_text(json.dumps(payload, indent=1))
    plot(results, summary, args.out.with_suffix(".png"))
    print(f"wrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
