"""``make demo``'s use of its budget: the pace measured before the run sizes it, and a run that went faster
than that goes on from its checkpoint for the minutes left, where its rate is constant. Its scores carry
the shares of near and far misses."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
from conftest import REPO, run_cli


def demo_module():
    spec = importlib.util.spec_from_file_location("demo", REPO / "examples" / "demo.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_steps_within_goes_on_at_the_pace_the_run_kept_in_hundreds_up_to_the_cap():
    steps_within = demo_module().steps_within
    # 7,800 steps in 26 minutes, 9 minutes left: 2,700 more at the same pace
    assert steps_within(7800, 26 * 60, 9 * 60, 12000) == 10500
    assert steps_within(7800, 26 * 60, 30 * 60, 12000) == 12000  # the config's steps are the most
    assert steps_within(7800, 26 * 60, 10, 12000) == 7800  # under a hundred steps left
    assert steps_within(7800, 40 * 60, -60, 12000) == 7800  # over the budget already
    assert steps_within(12000, 20 * 60, 15 * 60, 12000) == 12000  # at the cap
    with pytest.raises(ValueError, match="steps and time"):
        steps_within(7800, 0.0, 60, 12000)


def _finished_run(data: Path, tmp_path: Path, scheduler: str) -> Path:
    out = tmp_path / f"run_{scheduler}"
    run_cli(["lerobot-train", f"--config_path={REPO / 'configs' / 'pusht_keypoints.json'}",
             "--dataset.repo_id=local/synthetic_pusht_kp", f"--dataset.root={data}",
             f"--policy.scheduler_name={scheduler}", "--policy.dim_model=32", "--policy.n_layers=1",
             "--batch_size=4", "--num_workers=0", "--steps=2", "--save_freq=2", f"--output_dir={out}"],
            cwd=tmp_path)
    return out


@pytest.mark.slow
def test_a_constant_rate_demo_run_trains_on_and_a_decaying_one_does_not(keypoint_dataset, tmp_path,
                                                                         monkeypatch):
    """The demo's train-on step on real lerobot-train runs: a constant rate goes on from its checkpoint
    to the steps the minutes left allow (here the cap); a cosine schedule, set by its own 2 steps, stops."""
    monkeypatch.chdir(tmp_path)
    demo = demo_module()
    constant = _finished_run(keypoint_dataset, tmp_path, "constant")
    assert demo.train_on(constant, 2, seconds_taken=1.0, seconds_left=600.0, cap=4) == 4
    assert sorted(p.name for p in (constant / "checkpoints").iterdir()) == ["000002", "000004", "last"]
    saved = constant / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    assert json.loads(saved.read_text())["steps"] == 4

    cosine = _finished_run(keypoint_dataset, tmp_path, "cosine")
    assert demo.train_on(cosine, 2, seconds_taken=1.0, seconds_left=600.0, cap=4) == 2
    assert sorted(p.name for p in (cosine / "checkpoints").iterdir()) == ["000002", "last"]


@pytest.mark.slow
def test_the_demo_scores_a_checkpoint_with_lerobot_eval_near_and_far_misses_included(keypoint_dataset,
                                                                                     tmp_path, monkeypatch):
    """The summary's miss shares are those of lerobot-eval's own episodes, pooled over the seeds."""
    from lerobot_rdp.pusht.lerobot_runs import misses

    monkeypatch.chdir(tmp_path)
    demo = demo_module()
    run_dir = _finished_run(keypoint_dataset, tmp_path, "constant")
    checkpoint = run_dir / "checkpoints" / "last" / "pretrained_model"
    got = demo.evaluate(checkpoint, tmp_path / "eval", [1000, 2000], 2)
    infos = [json.loads((tmp_path / "eval" / f"seed{seed}" / "eval_info.json").read_text())
             for seed in (1000, 2000)]
    assert got["n_episodes"] == 4 and set(got["per_seed"]) == {1000, 2000}
    pooled = misses({"per_task": [task for info in infos for task in info["per_task"]]})
    assert got["pc_near_miss"] == pytest.approx(pooled["pc_near_miss"])
    assert got["pc_far_miss"] == pytest.approx(pooled["pc_far_miss"])
    assert got["pc_success"] + got["pc_near_miss"] + got["pc_far_miss"] <= 100.0
