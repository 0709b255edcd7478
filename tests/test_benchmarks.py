"""The latency benchmark runs as its docstring says, and counts what the README reports: one network
evaluation per action for RDP in steady state, K_init on the first call, counted by a forward hook."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO


@pytest.mark.slow
def test_latency_benchmark_counts_one_evaluation_per_action(tmp_path):
    cmd = [sys.executable, str(REPO / "benchmarks" / "latency.py"), "--settings", "keypoints",
           "--policies", "RDP", "--calls", "16", "--warmup", "2", "--threads", "1", "--out-dir",
           str(tmp_path)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO)
    assert run.returncode == 0, run.stderr[-2000:]
    report = json.loads((tmp_path / "latency_keypoints_1thr.json").read_text())
    (rdp,) = report["policies"]
    assert rdp["name"] == "RDP"
    assert rdp["steady_nfe"] == [1] * 16 and rdp["nfe"] == 1.0  # the hook saw one evaluation per call
    assert rdp["first_call_nfe"] == 16  # the init phase, K_init = 16, once after reset()
    assert len(rdp["steady_ms"]) == 16 and 0 < rdp["p50"] <= rdp["p99"] <= rdp["max"]
    assert report["machine"]["device"] == "cpu" and report["machine"]["threads"] == 1
    assert (tmp_path / "latency_keypoints_1thr.png").stat().st_size > 0
    assert "PASS: RDP steady NFE/action == 1" in run.stdout


def time_beside_the_shipped_rdp(tmp_path: Path, option: list[str], suffix: str) -> tuple[dict, dict]:
    """Run the latency benchmark with one RDP option changed; return its RDP row and the shipped one."""
    cmd = [sys.executable, str(REPO / "benchmarks" / "latency.py"), "--settings", "keypoints",
           "--policies", "RDP", "--calls", "8", "--warmup", "1", "--threads", "1", *option,
           "--out-dir", str(tmp_path)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO)
    assert run.returncode == 0, run.stderr[-2000:]
    assert not (tmp_path / "latency_keypoints_1thr.json").exists()  # the shipped config's file is kept
    report = json.loads((tmp_path / f"latency_keypoints_1thr_{suffix}.json").read_text())
    changed, shipped = report["policies"]
    assert (changed["name"], shipped["name"]) == ("RDP", "RDP-shipped")
    assert changed["nfe"] == shipped["nfe"] == 1.0
    assert (tmp_path / f"latency_keypoints_1thr_{suffix}.png").stat().st_size > 0
    return changed, shipped


@pytest.mark.slow
def test_latency_benchmark_times_another_window_beside_the_shipped_one(tmp_path):
    wide, shipped = time_beside_the_shipped_rdp(tmp_path, ["--horizon", "24"], "w24")
    assert wide["description"].startswith("W=24") and shipped["description"].startswith("W=16")
    assert wide["denoiser_params"] > shipped["denoiser_params"]  # one learned position per window slot


@pytest.mark.slow
def test_latency_benchmark_times_another_width_beside_the_shipped_one(tmp_path):
    wide, shipped = time_beside_the_shipped_rdp(tmp_path, ["--dim-model", "256"], "d256")
    assert "4x256 " in wide["description"] and "4x128 " in shipped["description"]
    assert wide["denoiser_params"] > 3 * shipped["denoiser_params"]  # width 2x, feed-forward 2x


@pytest.mark.slow
def test_latency_benchmark_times_global_cond_beside_the_shipped_rdp(tmp_path):
    changed, shipped = time_beside_the_shipped_rdp(tmp_path, ["--global-cond"], "gc")
    assert "global cond" in changed["description"] and "global cond" not in shipped["description"]
    # one projection of the two 18-feature frames onto the 128-wide tokens
    assert changed["denoiser_params"] - shipped["denoiser_params"] == 2 * 18 * 128 + 128


@pytest.mark.slow
def test_latency_benchmark_times_adaln_zero_beside_the_shipped_rdp(tmp_path):
    """The option set the other way from configs/pusht_keypoints.json, timed beside the config."""
    shipped_on = json.loads((REPO / "configs" / "pusht_keypoints.json").read_text())["policy"].get(
        "adaln_zero", False)
    flag, suffix = ("--no-adaln-zero", "noadaln") if shipped_on else ("--adaln-zero", "adaln")
    changed, shipped = time_beside_the_shipped_rdp(tmp_path, [flag], suffix)
    with_it, without = (shipped, changed) if shipped_on else (changed, shipped)
    assert "adaLN-Zero" in with_it["description"] and "adaLN-Zero" not in without["description"]
    # per layer: a 6-way modulation of the 128-wide tokens, less the two norms' affine weights;
    # and one projection of the two 18-feature frames
    per_layer = 128 * 6 * 128 + 6 * 128 - 2 * 2 * 128
    assert with_it["denoiser_params"] - without["denoiser_params"] == 4 * per_layer + 2 * 18 * 128 + 128


@pytest.mark.slow
def test_latency_benchmark_refuses_a_bad_width(tmp_path):
    def run(width: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, str(REPO / "benchmarks" / "latency.py"), "--settings", "keypoints",
               "--dim-model", width, "--out-dir", str(tmp_path)]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)

    zero, odd = run("0"), run("130")
    assert zero.returncode == 2 and "--dim-model must be >= 1" in zero.stderr
    assert odd.returncode == 2 and "multiple of the keypoints config's 4 attention heads" in odd.stderr
    assert not any(tmp_path.iterdir())  # nothing written


@pytest.mark.slow
def test_latency_benchmark_refuses_a_missing_device(tmp_path):
    cmd = [sys.executable, str(REPO / "benchmarks" / "latency.py"), "--device", "cuda:7", "--out-dir",
           str(tmp_path)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert run.returncode == 2 and "torch sees no such CUDA device" in run.stderr
    assert not any(tmp_path.iterdir())  # nothing written


@pytest.mark.slow
@pytest.mark.parametrize("window", [["50", "10"], ["0", "10"]])
def test_learning_curve_refuses_a_bad_calibration_window(tmp_path, window):
    out = tmp_path / "curve"
    cmd = [sys.executable, str(REPO / "benchmarks" / "learning_curve.py"), "--calibration-steps", *window,
           "--out-dir", str(out)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO, check=False)
    assert run.returncode == 2 and "FIRST must be positive and below LAST" in run.stderr
    assert not out.exists()  # refused before anything was trained or written


def test_learning_curve_times_again_a_calibration_of_another_window(tmp_path):
    from learning_curve import cached_seconds_per_step  # benchmarks/, on sys.path

    path = tmp_path / "rdp_calibration.json"
    assert cached_seconds_per_step(path, [100, 400]) is None  # nothing cached
    path.write_text(json.dumps({"seconds_per_step": 2.5, "measured_steps": [10, 50]}))
    assert cached_seconds_per_step(path, [10, 50]) == 2.5
    assert cached_seconds_per_step(path, [100, 400]) is None  # another window is measured again


def test_learning_curve_trains_a_constant_rate_run_on_to_a_larger_multiple_of_its_spacing(tmp_path):
    """A fixed-step run goes on to more steps only where its checkpoints and learning rate carry over."""
    from learning_curve import extended_plan  # benchmarks/, on sys.path

    plan = {"minutes": None, "seconds_per_step": None, "steps": 24921, "save_freq": 8307, "train_threads": 1}
    config = tmp_path / "train_config.json"
    with pytest.raises(SystemExit, match="no .*train_config.json"):
        extended_plan(plan, 41535, config)  # nothing trained yet
    config.write_text(json.dumps({"scheduler": {"type": "constant_with_warmup", "num_warmup_steps": 500}}))
    assert extended_plan(plan, 41535, config) == {**plan, "steps": 41535, "anneal_steps": None}
    assert extended_plan(plan, 41535, config, 8307)["anneal_steps"] == 8307  # it may end with an anneal
    for steps in (16614, 30000):  # fewer steps, or checkpoints off the run's spacing
        with pytest.raises(SystemExit, match="larger multiple of 8307"):
            extended_plan(plan, steps, config)
    config.write_text(json.dumps({"scheduler": {"type": "cosine_annealing_with_warmup"}}))
    with pytest.raises(SystemExit, match="cannot be stretched"):  # its rate already decayed to zero
        extended_plan(plan, 41535, config)


def _finished_run(out: Path, scheduler: str) -> Path:
    """A run's folder as learning_curve.py leaves it: checkpoints, their evaluations, its log and plan."""
    run = out / "rdp"
    for step in (10, 20, 30):
        model = run / "checkpoints" / f"{step:06d}" / "pretrained_model"
        model.mkdir(parents=True)
        (model / "train_config.json").write_text(json.dumps({"output_dir": str(run), "steps": 30,
                                                             "scheduler": {"type": scheduler}}))
        (out / "eval" / "rdp" / f"{step:06d}" / "seed1000_ep50").mkdir(parents=True)
    (run / "checkpoints" / "last").symlink_to("000030")
    (out / "rdp_train_part0.log").write_text("".join(
        f"INFO 2026-12-23 10:{m:02d}:00 ot_train.py:687 Checkpoint policy after step {s}\n"
        for s, m in ((0, 0), (10, 5), (20, 10), (30, 15))).replace("after step 0", "start"))
    (out / "rdp_plan.json").write_text(json.dumps({"steps": 30, "save_freq": 10, "train_threads": 1}))
    return run


def test_learning_curve_branches_a_new_run_from_another_runs_checkpoint(tmp_path):
    """A branch starts from a copy of the checkpoint, the earlier ones, their evaluations and minutes; its
    copies save into the new run, and the run it came from is left as it was."""
    import argparse

    from learning_curve import branch, checkpoint_minutes, train_config  # benchmarks/, on sys.path

    source = _finished_run(tmp_path / "a", "constant_with_warmup")
    before = sorted(str(p.relative_to(tmp_path)) for p in (tmp_path / "a").rglob("*"))
    out = tmp_path / "b"
    args = argparse.Namespace(steps=30, checkpoints=3, anneal_steps=10, rdp_arg=["--policy.ema_power=0.7"],
                              mirror=False)
    with pytest.raises(SystemExit, match="trained without --mirror"):  # the source's data, not other
        branch("rdp", source / "checkpoints" / "000020", argparse.Namespace(**{**vars(args), "mirror": True}),
               tmp_path / "m")
    plan = branch("rdp", source / "checkpoints" / "000020", args, out)
    assert plan == {"steps": 30, "save_freq": 10, "train_threads": 1, "minutes": None, "anneal_steps": 10,
                    "branched_from": str((source / "checkpoints" / "000020").resolve()),
                    "resume_args": ["--policy.ema_power=0.7"]}  # what the branch's resumes pass on
    ckpts = out / "rdp" / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["000010", "000020", "last"]
    assert (ckpts / "last").resolve() == (ckpts / "000020").resolve()
    for step in ("000010", "000020"):
        saved = json.loads(train_config(ckpts / step).read_text())
        assert saved["output_dir"] == str(out / "rdp")
        assert (out / "eval" / "rdp" / step / "seed1000_ep50").is_dir()
    assert checkpoint_minutes(out, "rdp") == {10: 5.0, 20: 10.0}
    assert sorted(str(p.relative_to(tmp_path)) for p in (tmp_path / "a").rglob("*")) == before
    with pytest.raises(SystemExit, match="multiple of its checkpoint spacing"):
        branch("rdp", source / "checkpoints" / "000020", argparse.Namespace(
            steps=30, checkpoints=2, anneal_steps=10, rdp_arg=[], mirror=False), tmp_path / "c")
    cosine = _finished_run(tmp_path / "d", "cosine_annealing_with_warmup")
    with pytest.raises(SystemExit, match="set by its own budget"):
        branch("rdp", cosine / "checkpoints" / "000020", args, tmp_path / "e")


def test_learning_curve_includes_another_run_on_this_runs_seeds_only(tmp_path):
    """A run evaluated on four seeds is plotted beside a two-seed run on those two seeds' episodes."""
    from learning_curve import included_curves  # benchmarks/, on sys.path

    scores = {1000: (0.8, 20.0), 2000: (0.6, 10.0), 3000: (0.9, 30.0), 4000: (0.9, 40.0)}
    per_seed = [{"seed": s, "avg_max_reward": r, "pc_success": c} for s, (r, c) in scores.items()]
    point = {"step": 100, "minutes": 1.0, "avg_max_reward": 0.8, "avg_max_reward_std": 0.12,
             "pc_success": 25.0, "pc_success_std": 11.2, "per_seed": per_seed}
    path = tmp_path / "learning_curve.json"
    path.write_text(json.dumps({"variant": "keypoints", "episodes": 50, "eval_seeds": list(scores),
                                "curves": {"RDP": [point]}}))
    (pt,) = included_curves(path, "keypoints", 50, [1000, 2000])["RDP"]
    assert (pt["step"], pt["minutes"]) == (100, 1.0)
    assert pt["avg_max_reward"] == pytest.approx(0.7) and pt["avg_max_reward_std"] == pytest.approx(0.1)
    assert pt["pc_success"] == pytest.approx(15.0) and [o["seed"] for o in pt["per_seed"]] == [1000, 2000]
    assert included_curves(path, "keypoints", 50, list(scores))["RDP"] == [point]  # same seeds: as saved
    for variant, episodes, seeds in [("image", 50, [1000]), ("keypoints", 20, [1000]), ("keypoints", 50,
                                                                                        [5000])]:
        with pytest.raises(SystemExit, match="not comparable"):
            included_curves(path, variant, episodes, seeds)


def test_learning_curve_counts_the_episodes_that_failed_near_and_far_from_the_goal():
    """A failed episode whose best reward reached 0.9 is a near miss; one below 0.3 a far miss."""
    from learning_curve import summarise  # benchmarks/, on sys.path

    from lerobot_rdp.pusht.lerobot_runs import misses

    metrics = {"max_rewards": [1.0, 0.99, 0.9, 0.89, 0.2], "successes": [True, False, False, False, False]}
    info = {"per_task": [{"task_group": "pusht", "task_id": 0, "metrics": metrics}]}
    assert misses(info) == {"pc_near_miss": pytest.approx(40.0), "pc_far_miss": pytest.approx(20.0)}
    with pytest.raises(ValueError, match="max_rewards"):
        misses({"per_task": [{"metrics": {"max_rewards": [0.5], "successes": []}}]})
    scored = [{"seed": 1, "avg_max_reward": 0.8, "pc_success": 20.0, "pc_near_miss": 40.0,
               "pc_far_miss": 0.0},
              {"seed": 2, "avg_max_reward": 0.6, "pc_success": 10.0, "pc_near_miss": 20.0,
               "pc_far_miss": 10.0}]
    assert summarise(scored)["pc_near_miss"] == pytest.approx(30.0)
    assert summarise(scored)["pc_far_miss"] == pytest.approx(5.0)
    older = [{k: v for k, v in o.items() if not k.endswith("_miss")} for o in scored]  # saved before
    assert "pc_near_miss" not in summarise([scored[0], older[1]])
    assert "pc_far_miss" not in summarise([scored[0], older[1]])


def test_learning_curve_names_the_starts_that_are_far_misses_again_and_again(tmp_path, capsys):
    """A far miss is kept by episode index from lerobot-eval's own file, and a start failing at several
    checkpoints is named; one failing once is not, nor a checkpoint evaluated before indices were kept."""
    from learning_curve import print_recurring_far_misses, recurring_far_misses

    from lerobot_rdp.pusht.lerobot_runs import cached_eval, far_miss_episodes

    info = {"per_task": [{"metrics": {"max_rewards": [0.0, 0.95, 0.29, 0.3], "successes": [False] * 4}}],
            "overall": {"avg_max_reward": 0.385, "pc_success": 0.0, "n_episodes": 4}}
    assert far_miss_episodes(info) == [0, 2]
    done = tmp_path / "seed1000_ep4"
    done.mkdir()
    (done / "eval_info.json").write_text(json.dumps(info))
    scored = cached_eval(tmp_path / "missing", "keypoints", 1000, 4, done)  # read, not run again
    assert scored["far_miss_episodes"] == [0, 2]

    def point(step, seed1000, seed2000):
        return {"step": step, "per_seed": [{"seed": 1000, "far_miss_episodes": seed1000},
                                           {"seed": 2000, "far_miss_episodes": seed2000}]}
    points = [point(1, [4, 19], [42]), point(2, [4], [3, 42]), point(3, [4, 36], [])]
    assert recurring_far_misses(points) == [(1000, 4, 3), (2000, 42, 2)]
    older = {"step": 4, "per_seed": [{"seed": 1000}, {"seed": 2000}]}
    print_recurring_far_misses({"RDP": [*points, older], "DP": [point(1, [4], [])]})
    out = capsys.readouterr().out
    assert "RDP: far misses on the same start at several of its 3 checkpoints: seed 1000 episode 4 (3x), " \
           "seed 2000 episode 42 (2x)" in out
    assert not [line for line in out.splitlines() if line.startswith("DP")]
    print_recurring_far_misses({"RDP": points}, most=1)
    assert capsys.readouterr().out.rstrip().endswith("seed 1000 episode 4 (3x) and 1 more")


def test_frontier_scores_a_point_from_its_cached_evaluations_with_near_misses(tmp_path):
    """A finished evaluation is read, not run again (the checkpoint here does not exist, so running
    lerobot-eval would fail); the point's scores are the means over seeds, near misses included."""
    import argparse

    from frontier import cache_dir, score  # benchmarks/, on sys.path

    pt = {"policy": "DP", "label": "DP DDIM-10", "ckpt": tmp_path / "missing", "steps": 10, "overrides": []}
    args = argparse.Namespace(eval_seeds=[1000, 2000], episodes=4)
    for seed, rewards, successes in ((1000, [1.0, 0.95, 0.5, 0.2], [True, False, False, False]),
                                     (2000, [1.0, 1.0, 0.92, 0.3], [True, True, False, False])):
        done = cache_dir(tmp_path, pt) / f"seed{seed}_ep4"
        done.mkdir(parents=True)
        metrics = {"max_rewards": rewards, "successes": successes}
        (done / "eval_info.json").write_text(json.dumps({
            "per_task": [{"task_group": "pusht", "task_id": 0, "metrics": metrics}],
            "overall": {"avg_max_reward": sum(rewards) / 4, "pc_success": 25.0 * sum(successes),
                        "n_episodes": 4}}))
    got = score(pt, args, tmp_path)
    assert got["pc_success"] == pytest.approx(37.5) and got["pc_near_miss"] == pytest.approx(25.0)
    assert got["pc_far_miss"] == pytest.approx(12.5)
    assert got["avg_max_reward"] == pytest.approx((2.65 + 3.22) / 8)
    assert [o["seed"] for o in got["per_seed"]] == [1000, 2000]


def test_frontier_without_latency_prints_and_keeps_the_scores_beside_a_full_frontier(tmp_path, capsys,
                                                                                    monkeypatch):
    """``--no-latency`` (the same checkpoints on more eval seeds) reports its scores in their own file:
    a full frontier's ``frontier.json`` in the same folder is left as it was."""
    import sys

    import frontier  # benchmarks/, on sys.path

    ckpts = {name: tmp_path / name / "pretrained_model" for name in ("rdp", "dp")}
    for ckpt in ckpts.values():
        ckpt.mkdir(parents=True)
        (ckpt / "config.json").write_text("{}")
    out = tmp_path / "frontier"
    for policy, label, rewards in (("RDP", "RDP S=1", [1.0, 0.1]), ("DP", "DP DDIM-10", [1.0, 0.95])):
        pt = {"label": label, "ckpt": ckpts[policy.lower()]}
        for seed in (3000, 4000):
            done = frontier.cache_dir(out, pt) / f"seed{seed}_ep2"
            done.mkdir(parents=True)
            (done / "eval_info.json").write_text(json.dumps({
                "per_task": [{"metrics": {"max_rewards": rewards, "successes": [True, False]}}],
                "overall": {"avg_max_reward": sum(rewards) / 2, "pc_success": 50.0, "n_episodes": 2}}))
    (out / "frontier.json").write_text('{"kept": true}')
    monkeypatch.setattr(sys, "argv", [
        "frontier.py", f"--rdp-checkpoint={ckpts['rdp']}", f"--dp-checkpoint={ckpts['dp']}", "--rdp-steps",
        "1", "--dp-steps", "10", "--eval-seeds", "3000", "4000", "--episodes", "2", "--no-latency",
        f"--out-dir={out}"])
    frontier.main()
    assert json.loads((out / "frontier.json").read_text()) == {"kept": True}
    report = json.loads((out / "frontier_scores.json").read_text())
    assert report["eval_seeds"] == [3000, 4000]
    by_label = {r["label"]: r for r in report["points"]}
    assert by_label["RDP S=1"]["pc_far_miss"] == pytest.approx(50.0)
    assert by_label["DP DDIM-10"]["avg_max_reward"] == pytest.approx(0.975)
    printed = capsys.readouterr().out
    assert "RDP S=1" in printed and "DP DDIM-10" in printed and "frontier_scores.json" in printed


def test_learning_curve_plots_only_the_included_curves_it_is_asked_for():
    """``--include-label``: another run's file can carry curves of several runs; only those asked for are
    plotted, and a text that names none is refused rather than dropping the baseline silently."""
    from learning_curve import chosen_curves  # benchmarks/, on sys.path

    included = {"DP (lr 0.001, 44000 steps)": [{"step": 1}], "DP (lr 0.001, 4821 steps)": [{"step": 2}],
                "RDP (lr 0.001, 6504 steps)": [{"step": 3}]}
    source = Path("results/other.json")
    assert chosen_curves(included, [], source) == included
    assert list(chosen_curves(included, ["DP ("], source)) == ["DP (lr 0.001, 44000 steps)",
                                                              "DP (lr 0.001, 4821 steps)"]
    assert list(chosen_curves(included, ["DP (lr 0.001, 44000", "RDP"], source)) == [
        "DP (lr 0.001, 44000 steps)", "RDP (lr 0.001, 6504 steps)"]
    with pytest.raises(SystemExit, match=r"--include-label \['DDPM'\]: no curve of results/other.json"):
        chosen_curves(included, ["DP (", "DDPM"], source)


def test_learning_curve_keeps_an_included_curve_whose_label_this_run_uses():
    """Two runs one label describes (e.g. differing in a flag the label leaves out) are both kept."""
    from learning_curve import add_included  # benchmarks/, on sys.path

    ours, theirs = [{"step": 1, "avg_max_reward": 0.8}], [{"step": 1, "avg_max_reward": 0.5}]
    curves = {"RDP": ours}
    add_included(curves, {"RDP": theirs, "DP": theirs}, Path("results/other.json"))
    assert curves == {"RDP": ours, "RDP, other.json": theirs, "DP": theirs}
    add_included(curves, {"RDP": ours}, Path("results/same.json"))  # the same run again: not doubled
    assert list(curves) == ["RDP", "RDP, other.json", "DP"]


def test_learning_curve_label_names_what_a_run_changed_in_the_recipe(tmp_path):
    """A run trained with an ``--rdp-arg`` that changes the shipped recipe is told apart by its label."""
    from learning_curve import last_train_config, rdp_config, run_settings  # benchmarks/, on sys.path

    shipped = json.loads(rdp_config("keypoints").read_text())
    other = "none" if shipped["policy"].get("loss_weighting") == "min_snr" else "min_snr"
    cfg = {**shipped, "policy": {**shipped["policy"], "loss_weighting": other, "noise_shift": 1.0,
                                 "dropout": 0.3}}
    saved = last_train_config(tmp_path)
    saved.parent.mkdir(parents=True)
    saved.write_text(json.dumps(cfg))
    label = run_settings(tmp_path, {"train_threads": 1}, "keypoints")
    assert f"loss_weighting {other}" in label and "noise_shift" not in label  # 1.0 is the default
    assert "dropout 0.3" in label
    saved.write_text(json.dumps(shipped))
    assert "loss_weighting" not in run_settings(tmp_path, {"train_threads": 1}, "keypoints")
    assert "seed" not in run_settings(tmp_path, {"train_threads": 1}, "keypoints")  # the default seed
    saved.write_text(json.dumps({**shipped, "seed": 2000}))
    assert "training seed 2000" in run_settings(tmp_path, {"train_threads": 1}, "keypoints")
    assert "mirrored" not in run_settings(tmp_path, {"train_threads": 1}, "keypoints")
    saved.write_text(json.dumps({**shipped, "dataset": {"root": "outputs/data/pusht_keypoints_mirrored"}}))
    assert "mirrored demos" in run_settings(tmp_path, {"train_threads": 1}, "keypoints")


def test_learning_curve_refuses_to_go_on_with_other_data(tmp_path):
    """``--mirror`` on a run started without it (or the reverse) stops with a reason: a resumed run
    reads its data from its checkpoint, so the flag would otherwise be ignored without a word."""
    from learning_curve import check_same_data, last_train_config

    check_same_data(tmp_path / "rdp", mirror=True)  # nothing trained yet: either is fine
    saved = last_train_config(tmp_path / "rdp")
    saved.parent.mkdir(parents=True)
    saved.write_text(json.dumps({"dataset": {"root": "/x/outputs/data/pusht_keypoints"}}))
    check_same_data(tmp_path / "rdp", mirror=False)
    with pytest.raises(SystemExit, match="trained without --mirror"):
        check_same_data(tmp_path / "rdp", mirror=True)
    saved.write_text(json.dumps({"dataset": {"root": "/x/outputs/data/pusht_keypoints_mirrored"}}))
    with pytest.raises(SystemExit, match="trained with --mirror"):
        check_same_data(tmp_path / "rdp", mirror=False)


def test_learning_curve_label_names_a_setting_a_branch_changed(tmp_path):
    """A branch that sets a recipe field back to the shipped value is still told apart from the
    shipped run: its label names the source's value, the new one and the step of the switch."""
    from learning_curve import rdp_config, run_settings, train_config  # benchmarks/, on sys.path

    from lerobot_rdp import RollingDiffusionConfig

    shipped = json.loads(rdp_config("keypoints").read_text())
    gamma = shipped["policy"].get("min_snr_gamma", RollingDiffusionConfig().min_snr_gamma)
    source = tmp_path / "source" / "checkpoints" / "000040"
    ended = {**shipped, "policy": {**shipped["policy"], "min_snr_gamma": gamma}}  # as a run saves it
    saved = {source: {**shipped, "policy": {**shipped["policy"], "min_snr_gamma": gamma * 4}},
             tmp_path / "run" / "checkpoints" / "last": ended}
    for ckpt, cfg in saved.items():
        train_config(ckpt).parent.mkdir(parents=True)
        train_config(ckpt).write_text(json.dumps(cfg))
    plan = {"train_threads": 1, "branched_from": str(source)}
    label = run_settings(tmp_path / "run", plan, "keypoints")
    assert f"min_snr_gamma {gamma * 4} to {gamma} from step 40" in label
    assert "ema_power" not in label  # unchanged by the branch, and the shipped value
    gone = {**plan, "branched_from": str(tmp_path / "missing" / "checkpoints" / "000040")}
    assert "min_snr_gamma" not in run_settings(tmp_path / "run", gone, "keypoints")


@pytest.mark.slow
def test_training_pace_is_read_from_lerobot_train_log(tmp_path):
    """The pace that sizes the demo's and the learning curve's runs comes from a real lerobot-train log."""
    from lerobot_rdp.data.synthetic import make_synthetic_pusht
    from lerobot_rdp.pusht.lerobot_runs import STEP_RECORD, log_records, measure_seconds_per_step

    root = tmp_path / "data"
    make_synthetic_pusht(root, num_episodes=2, episode_length=20, image=False, keypoints=True)
    log = tmp_path / "pace.log"
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled")
    seconds = measure_seconds_per_step(
        [f"--config_path={REPO / 'configs' / 'pusht_keypoints.json'}", f"--dataset.root={root}",
         "--num_workers=0",
         "--batch_size=4", "--policy.dim_model=32", "--policy.n_layers=1"],
        tmp_path / "run", log, env, steps=8, first=4)
    assert 0 < seconds <= 60
    assert not (tmp_path / "run").exists()  # the measuring run is not kept
    logged = [int(m.group(1)) for _, text in log_records(log) if (m := STEP_RECORD.search(text))]
    assert logged == [4, 8]


def test_frontier_loads_each_point_with_its_inference_setting(tmp_path):
    """A frontier point is the checkpoint with only its inference setting changed: DP's scheduler and
    step count, RDP's S, from the same overrides that lerobot-eval gets."""
    import argparse

    from conftest import small_config
    from frontier import load_with, points  # benchmarks/, on sys.path
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    from lerobot_rdp import RollingDiffusionPolicy

    RollingDiffusionPolicy(small_config()).save_pretrained(tmp_path / "rdp")
    feats = small_config()
    DiffusionPolicy(DiffusionConfig(input_features=feats.input_features,
                                    output_features=feats.output_features,
                                    down_dims=(16, 32), noise_scheduler_type="DDPM", num_inference_steps=None)
                    ).save_pretrained(tmp_path / "dp")
    args = argparse.Namespace(rdp_checkpoint=tmp_path / "rdp", dp_checkpoint=tmp_path / "dp",
                              rdp_steps=[1, 4],
                              dp_steps=[2, 10], ddpm=True)
    pts = points(args)
    assert [pt["label"] for pt in pts] == ["RDP S=1", "RDP S=4", "DP DDIM-2", "DP DDIM-10", "DP DDPM-100"]
    for pt in pts:
        policy = load_with(pt)
        assert policy.config.num_inference_steps == pt["steps"] and not policy.training
        if pt["policy"] == "DP":
            kind = "DDPM" if "DDPM" in pt["label"] else "DDIM"
            assert policy.config.noise_scheduler_type == kind
            assert type(policy.diffusion.noise_scheduler).__name__ == f"{kind}Scheduler"
            assert policy.diffusion.num_inference_steps == pt["steps"]
        else:
            assert len(policy.model.scheduler.rolling_steps) == pt["steps"]
    args.rdp_init_steps = [4, 32]
    rdp = [pt for pt in points(args) if pt["policy"] == "RDP"]
    assert [pt["label"] for pt in rdp] == ["RDP S=1 K_init=4", "RDP S=1 K_init=32", "RDP S=4 K_init=4",
                                           "RDP S=4 K_init=32"]
    policy = load_with(rdp[1])
    assert (policy.config.num_inference_steps, policy.config.num_init_steps) == (1, 32)
    assert policy.model.scheduler.num_init_steps == 32


def test_frontier_records_how_long_each_checkpoint_trained(tmp_path):
    """The frontier's two checkpoints may differ in training; the report says by how much."""
    from frontier import training_of  # benchmarks/, on sys.path

    ckpt = tmp_path / "run" / "checkpoints" / "006504" / "pretrained_model"
    ckpt.mkdir(parents=True)
    (ckpt / "train_config.json").write_text(json.dumps({"steps": 13008, "policy": {"optimizer_lr": 1e-3}}))
    assert training_of(ckpt) == {"step": 6504, "planned_steps": 13008, "lr": 1e-3}
    assert training_of(tmp_path) == {"step": None, "planned_steps": None, "lr": None}  # not a run's folder


def test_stall_probe_replans_a_policy_at_rest_and_counts_its_cost(tmp_path):
    """A policy whose weights are all zero emits one action forever: the probe sees it at rest after
    ``still_steps`` steps, and its re-plan arm drops the window every ``still_steps`` steps after that,
    each re-plan costing an init phase; the unchanged arm never re-plans, and the every-step arm runs an
    init phase at every call."""
    import numpy as np
    from conftest import keypoint_features, small_config
    from lerobot.policies.factory import make_pre_post_processors
    from rollout import LoadedPolicy, make_pusht_env
    from stall_probe import is_still, play, plot, summarise  # benchmarks/, on sys.path
    from test_export import stats_for
    from test_policy import count_evals

    from lerobot_rdp import RollingDiffusionPolicy
    from lerobot_rdp.pusht.geometry import PushTGeometry
    from lerobot_rdp.pusht.lerobot_runs import FAR_MISS_REWARD

    assert not is_still([np.zeros(2)] * 4, still_steps=5, still_px=1.0)  # too few actions yet
    assert is_still([np.zeros(2)] * 4 + [np.full(2, 0.5)], still_steps=5, still_px=1.0)
    assert not is_still([np.zeros(2)] * 4 + [np.full(2, 2.0)], still_steps=5, still_px=1.0)

    policy = RollingDiffusionPolicy(small_config())
    for p in policy.parameters():
        p.data.zero_()
    policy.save_pretrained(tmp_path)
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats_for(keypoint_features()))
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded = LoadedPolicy.from_checkpoint(tmp_path)
    env = make_pusht_env(loaded.policy)
    kept = play(loaded, env, seed=0, arm="as trained", still_steps=10, still_px=1.0)
    replanned = play(loaded, env, seed=0, arm="re-plan when still", still_steps=10, still_px=1.0)
    calls = count_evals(loaded.policy)
    fresh = play(loaded, env, seed=0, arm="re-plan every step", still_steps=10, still_px=1.0)
    with pytest.raises(ValueError, match="arm must be one of"):
        play(loaded, env, seed=0, arm="re-plan sometimes", still_steps=10, still_px=1.0)
    env.close()
    # every call after the first drops the window, so every call runs the init phase
    assert fresh["replans"] == len(fresh["call_ms"]) - 1 == 299
    assert calls[0] == 300 * loaded.policy.config.num_init_steps
    assert kept["first_rest"] == replanned["first_rest"] == 0 and kept["replans"] == 0
    assert len(replanned["call_ms"]) == 300 and replanned["replans"] == 29  # at steps 10, 20, ..., 290
    row = summarise([replanned])
    assert row["pc_came_to_rest"] == 100.0 and row["replans_per_episode"] == 29
    far = replanned["max_reward"] < FAR_MISS_REWARD
    assert row["pc_far_miss"] == (100.0 if far else 0.0) and not replanned["success"]
    assert row["far_miss_speed_px"] == pytest.approx(np.mean(replanned["speeds"])) if far \
        else np.isnan(row["far_miss_speed_px"])
    assert np.isnan(row["success_speed_px"])
    # The pose kept at the best coverage is the env's own: gym-pusht's coverage of it is the best one.
    assert PushTGeometry().coverage(np.array(kept["best_block_pose"])) == pytest.approx(kept["best_coverage"])
    assert kept["max_reward"] == pytest.approx(PushTGeometry.reward_and_success(kept["best_coverage"])[0])
    arms = {"as trained": [kept], "re-plan when still": [replanned], "re-plan every step": [fresh]}
    plot(arms, {arm: summarise(eps) for arm, eps in arms.items()}, tmp_path / "probe.png")
    assert (tmp_path / "probe.png").stat().st_size > 0


def test_stall_probe_splits_a_near_miss_into_position_and_angle():
    """A T at its goal position but turned 10 degrees is finished by the goal angle alone, not by the goal
    position; one moved 20 px at the goal angle is the other way round."""
    import numpy as np
    from stall_probe import pose_errors, pose_summary  # benchmarks/, on sys.path

    from lerobot_rdp.pusht.geometry import GOAL_POSE

    at_goal = pose_errors(GOAL_POSE.copy())
    assert at_goal["position_error_px"] == 0 and at_goal["angle_error_deg"] == pytest.approx(0, abs=1e-9)
    assert at_goal["coverage_at_goal_angle"] == pytest.approx(1.0)
    turned = pose_errors(GOAL_POSE + np.array([0.0, 0.0, np.radians(-10.0) + 2 * np.pi]))  # wraps
    assert turned["angle_error_deg"] == pytest.approx(10.0) and turned["position_error_px"] == 0
    assert turned["coverage_at_goal_angle"] == pytest.approx(1.0)
    assert turned["coverage_at_goal_position"] < 0.95
    moved = pose_errors(GOAL_POSE + np.array([12.0, 16.0, 0.0]))
    assert moved["position_error_px"] == pytest.approx(20.0)
    assert moved["coverage_at_goal_position"] == pytest.approx(1.0)
    assert moved["coverage_at_goal_angle"] < 0.95
    row = pose_summary([turned, moved, turned])
    assert row["pc_done_by_angle"] == pytest.approx(200 / 3)
    assert row["pc_done_by_position"] == pytest.approx(100 / 3)
    assert row["angle_error_deg"] == pytest.approx(10.0) and row["position_error_px"] == 0
    assert np.isnan(pose_summary([])["angle_error_deg"])


@pytest.mark.slow
def test_profile_benchmark_prints_its_four_tables():
    def profile(calls: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, str(REPO / "benchmarks" / "profile_rdp.py"), "--calls", calls,
               "--threads", "1"]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO)

    run = profile("12")
    assert run.returncode == 0, run.stderr[-2000:]
    for table in ("1. image obs_encoder", "2. keypoints select_action", "3. keypoints select_action",
                  "4. keypoints select_action: adaLN-Zero"):
        assert table in run.stdout
    assert "all shortcuts" in run.stdout and "4x128" in run.stdout and "2x128" in run.stdout
    assert "inference path" in run.stdout and "AdaLNZeroLayer modules" in run.stdout
    too_few = profile("4")
    assert too_few.returncode == 2 and "--calls must be >= 12" in too_few.stderr


@pytest.mark.slow
def test_train_step_benchmark_times_rdp_beside_both_dp_sizes(tmp_path):
    def train_step(*extra: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, str(REPO / "benchmarks" / "train_step.py"), "--rounds", "2", "--steps", "1",
               "--batch-size", "8", "--out", str(tmp_path / "step.json"), *extra]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO)

    run = train_step()
    assert run.returncode == 0, run.stderr[-2000:]
    rows = {row["policy"]: row for row in json.loads((tmp_path / "step.json").read_text())["rows"]}
    assert set(rows) == {"RDP (shipped)", "RDP, adaln_zero off", "DP (64, 128, 256)", "DP (256, 512, 1024)"}
    assert rows["DP (64, 128, 256)"]["vs_dp"] == 1.0 and all(row["p50_ms"] > 0 for row in rows.values())
    assert rows["RDP (shipped)"]["params"] > rows["RDP, adaln_zero off"]["params"]
    assert "RDP (shipped)" in run.stdout
    refused = train_step("--rounds", "0")
    assert refused.returncode == 2 and "--rounds must be >= 1" in refused.stderr
