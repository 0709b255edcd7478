"""The real-robot path, offline: LeRobot's ``lerobot-record`` and ``lerobot-rollout`` CLIs driving a
simulated robot (gym-pusht behind LeRobot's ``Robot`` API, ``tests/plugins/lerobot_robot_pusht_sim``).

What a user does, step by step:

1. ``lerobot-record --robot.type=pusht_sim --teleop.type=pusht_scripted ...`` collects a dataset (in
   LeRobot 0.6.1 ``lerobot-record`` is teleoperation-only: it takes no ``--policy``).
2. A policy is built from that dataset's features and stats, exactly as ``lerobot-train`` builds it
   (``make_policy`` + ``make_pre_post_processors``), and saved untrained: these tests check the plumbing,
   not the skill.
3. ``lerobot-rollout --strategy.type=base|episodic --policy.path=<checkpoint> ...`` runs it on the robot;
   ``episodic`` also records a ``rollout_*`` dataset.

The robot plugin writes an event log (``$PUSHT_SIM_LOG``): every observation read, every action
received and applied, and, through a probe on ``RollingDiffusionPolicy``, every ``reset``,
``select_action`` and denoiser evaluation. So the tests check what happened at each control tick, not
only that the CLI exited with 0.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import BIN, small_config
from lerobot.configs.types import FeatureType, PolicyFeature

PLUGINS = Path(__file__).resolve().parent / "plugins"
FPS = 10  # gym-pusht's control rate
S, K_INIT = 2, 3  # network evaluations per action / for the first action after reset(): distinctive
TASK = "Push the T"
PUSHT_STATS = {  # a Push-T-trained checkpoint's stats (px for state and action)
    "observation.state": {"min": torch.zeros(2), "max": torch.full((2,), 512.0)},
    "action": {"min": torch.zeros(2), "max": torch.full((2,), 512.0)},
    "observation.image": {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)},
}
# Offline, headless, quiet, no Hub, no return-to-start interpolation (3 s of extra actions at teardown).
ROLLOUT = ["lerobot-rollout", "--robot.type=pusht_sim", f"--fps={FPS}", "--device=cpu", "--play_sounds=false",
           "--display_data=false", "--return_to_initial_position=false"]
DATASET = [f"--dataset.fps={FPS}", "--dataset.reset_time_s=0", "--dataset.push_to_hub=false",
           f"--dataset.single_task={TASK}", "--dataset.no_stamp=true"]


# ------------------------------------------------------------------------------------------ helpers
def run(args: list[str], tmp: Path, plugins: bool = True, timeout: int = 240) -> SimpleNamespace:
    """Run a console script of this venv offline and headless, with the sim robot's event log."""
    log = tmp / "events.jsonl"
    log.unlink(missing_ok=True)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "PYTHONPATH")}
    env.update(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled",
               HF_LEROBOT_HOME=str(tmp / "lerobot_home"), HF_LEROBOT_CALIBRATION=str(tmp / "calibration"),
               PUSHT_SIM_LOG=str(log))
    paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p and Path(p) != PLUGINS]
    env["PYTHONPATH"] = os.pathsep.join(([str(PLUGINS)] if plugins else []) + paths)
    proc = subprocess.run([str(BIN / args[0]), *args[1:]], cwd=tmp, env=env, stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=timeout)
    events = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    return SimpleNamespace(rc=proc.returncode, out=proc.stdout + proc.stderr, events=events,
                           kinds=[e["ev"] for e in events], cmd=" ".join(args))


def ok(result: SimpleNamespace) -> SimpleNamespace:
    if result.rc != 0:
        pytest.fail(f"{result.cmd} failed ({result.rc}):\n{result.out[-8000:]}")
    return result


def policy_ticks(events: list[dict]) -> list[dict]:
    """The policy-driven control ticks, checking that each one is exactly: read the robot, one
    ``select_action`` (its denoiser evaluations), send that action. ``reset`` says whether the policy
    was reset since the previous tick."""
    ticks, since_reset = [], False
    for i, e in enumerate(events):
        if e["ev"] == "policy_reset":
            since_reset = True
        if e["ev"] != "select_action":
            continue
        assert events[i - 1]["ev"] == "obs", f"select_action without a new observation: {events[i - 3:i + 1]}"
        j = i + 1
        while events[j]["ev"] == "nfe":
            j += 1
        assert events[j]["ev"] == "act", f"select_action not followed by its action: {events[i:j + 1]}"
        ticks.append({"state": events[i - 1]["state"], "nfe": j - i - 1, "received": events[j]["received"],
                      "applied": events[j]["applied"], "reset": since_reset})
        since_reset = False
    return ticks


def check_ticks(ticks: list[dict], episodes: int, low: np.ndarray, high: np.ndarray) -> None:
    """K_init evaluations on the first tick of each episode (the policy was reset), S on every other;
    actions finite, inside the checkpoint's unnormalised action range, applied unclipped."""
    assert [t["nfe"] for t in ticks] == [K_INIT if t["reset"] else S for t in ticks]
    assert sum(t["reset"] for t in ticks) == episodes and ticks[0]["reset"]
    received = np.array([t["received"] for t in ticks])
    assert np.isfinite(received).all()
    # Normalised actions live in [-1, 1]; these are in px, so the postprocessor ran.
    assert (received >= low - 1e-3).all() and (received <= high + 1e-3).all(), received
    assert 0.0 <= low.min() and high.max() <= 512.0  # inside gym-pusht's action space
    np.testing.assert_allclose(np.array([t["applied"] for t in ticks]), received, atol=1e-3)
    assert np.ptp(np.array([t["state"] for t in ticks]), axis=0).max() > 1.0, "the agent never moved"


def save_checkpoint(path: Path, policy, preprocessor, postprocessor) -> Path:
    """What lerobot-train writes as ``pretrained_model``: policy config + weights, both processors."""
    policy.save_pretrained(path)
    preprocessor.save_pretrained(path)
    postprocessor.save_pretrained(path)
    return path


# ----------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("robot_paths")


@pytest.fixture(scope="module")
def teleop_recording(work):
    """Step 1: ``lerobot-record`` with the scripted teleoperator, one 2 s episode, state only."""
    root = work / "teleop_data"
    result = ok(run(["lerobot-record", "--robot.type=pusht_sim", "--teleop.type=pusht_scripted",
                     "--dataset.repo_id=local/pusht_sim_teleop", f"--dataset.root={root}",
                     "--dataset.num_episodes=1", "--dataset.episode_time_s=2", *DATASET,
                     "--play_sounds=false", "--display_data=false"], work))
    return SimpleNamespace(root=root, repo_id="local/pusht_sim_teleop", events=result.events)


@pytest.fixture(scope="module")
def state_checkpoint(teleop_recording, work) -> Path:
    """Step 2: the policy lerobot-train would build on that dataset (its features, its stats), untrained."""
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    meta = LeRobotDatasetMetadata(teleop_recording.repo_id, root=teleop_recording.root)
    cfg = small_config(num_inference_steps=S, num_init_steps=K_INIT)
    cfg.input_features, cfg.output_features = {}, {}  # filled from the dataset, as lerobot-train does
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    assert set(policy.config.input_features) == {"observation.state"}
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    return save_checkpoint(work / "state_policy", policy, pre, post)


@pytest.fixture(scope="module")
def image_checkpoint(work) -> Path:
    """A checkpoint with lerobot/pusht's feature names (``observation.image`` + ``observation.state``),
    as if trained there: a robot camera called ``top`` needs ``--rename_map``."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_rdp import RollingDiffusionPolicy

    inputs = {"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
              "observation.state": PolicyFeature(FeatureType.STATE, (2,))}
    cfg = small_config(inputs, num_inference_steps=S, num_init_steps=K_INIT, spatial_softmax_num_keypoints=8)
    torch.manual_seed(0)
    pre, post = make_pre_post_processors(cfg, dataset_stats=PUSHT_STATS)
    return save_checkpoint(work / "image_policy", RollingDiffusionPolicy(cfg), pre, post)


# ------------------------------------------------------------------------------- the plugin itself
def test_plugin_is_discovered(monkeypatch, caplog):
    """With tests/plugins on sys.path, LeRobot's own plugin discovery finds the distribution, imports it,
    and that registers the robot and the teleoperator."""
    import importlib
    import logging

    from lerobot.robots import RobotConfig
    from lerobot.teleoperators import TeleoperatorConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    monkeypatch.syspath_prepend(str(PLUGINS))
    importlib.invalidate_caches()
    with caplog.at_level(logging.INFO):
        register_third_party_plugins()
    assert "Imported third-party plugin: lerobot_robot_pusht_sim" in caplog.text
    assert "pusht_sim" in RobotConfig.get_known_choices()
    assert "pusht_scripted" in TeleoperatorConfig.get_known_choices()


def test_sim_robot_api(monkeypatch, tmp_path):
    """The Robot contract LeRobot's CLIs rely on: features, connect, observe, act (clipped), disconnect."""
    monkeypatch.syspath_prepend(str(PLUGINS))
    monkeypatch.delenv("PUSHT_SIM_LOG", raising=False)
    from lerobot.robots import make_robot_from_config
    from lerobot.utils.errors import DeviceNotConnectedError
    from lerobot.utils.feature_utils import hw_to_dataset_features
    from lerobot_robot_pusht_sim import PushTSim, PushTSimConfig

    robot = make_robot_from_config(PushTSimConfig(camera="top", calibration_dir=tmp_path))
    assert isinstance(robot, PushTSim) and not robot.is_connected
    features = hw_to_dataset_features(robot.observation_features, "observation")
    assert features["observation.state"]["names"] == ["x.pos", "y.pos"]
    assert features["observation.images.top"]["shape"] == (96, 96, 3)
    assert hw_to_dataset_features(robot.action_features, "action")["action"]["names"] == ["x.pos", "y.pos"]
    with pytest.raises(DeviceNotConnectedError):
        robot.get_observation()

    robot.connect()
    obs = robot.get_observation()
    assert set(obs) == {"x.pos", "y.pos", "top"}
    assert obs["top"].shape == (96, 96, 3) and obs["top"].dtype == np.uint8
    assert robot.send_action({"x.pos": 600.0, "y.pos": -5.0}) == {"x.pos": 512.0, "y.pos": 0.0}
    target = np.array([300.0, 300.0])
    start = np.linalg.norm(np.array([obs["x.pos"], obs["y.pos"]]) - target)
    for _ in range(10):
        robot.send_action({"x.pos": 300.0, "y.pos": 300.0})
    obs = robot.get_observation()
    assert np.linalg.norm(np.array([obs["x.pos"], obs["y.pos"]]) - target) < start  # PD control works
    robot.disconnect()
    assert not robot.is_connected
    with pytest.raises(DeviceNotConnectedError):
        robot.send_action({"x.pos": 0.0, "y.pos": 0.0})


def test_async_inference_does_not_list_rdp():
    """LeRobot 0.6.1's async inference (policy_server.py) refuses any policy type outside a hard-coded
    list, so RDP cannot be served there. Read from source: the package needs grpcio to import. If this
    fails, LeRobot added support: update the README."""
    import lerobot

    src = Path(lerobot.__file__).parent / "async_inference"
    tree = ast.parse((src / "constants.py").read_text())
    supported = next(ast.literal_eval(node.value) for node in ast.walk(tree) if isinstance(node, ast.Assign)
                     and any(getattr(t, "id", None) == "SUPPORTED_POLICIES" for t in node.targets))
    assert "diffusion" in supported and "rolling_diffusion" not in supported
    assert "not in SUPPORTED_POLICIES" in (src / "policy_server.py").read_text()


# ------------------------------------------------------------------------------------ the real CLIs
@pytest.mark.slow
def test_lerobot_record_with_teleop(teleop_recording):
    """Step 1 works: lerobot-record reads the robot, asks the teleop, sends, and records each tick."""
    from lerobot.datasets import LeRobotDataset

    events = teleop_recording.events
    kinds = [e["ev"] for e in events]
    assert kinds[0] == "connect" and kinds[-1] == "disconnect"
    ticks = [(events[i - 1], e, events[i + 1]) for i, e in enumerate(events) if e["ev"] == "teleop"]
    assert all(o["ev"] == "obs" and a["ev"] == "act" for o, _, a in ticks)
    assert 5 <= len(ticks) <= 2 * FPS + 1 and kinds.count("act") == len(ticks)

    ds = LeRobotDataset(teleop_recording.repo_id, root=teleop_recording.root)
    assert (ds.num_episodes, ds.num_frames, ds.fps) == (1, len(ticks), FPS)
    assert ds.meta.robot_type == "pusht_sim"
    assert ds.features["observation.state"]["names"] == ["x.pos", "y.pos"]
    assert ds.features["action"]["names"] == ["x.pos", "y.pos"]
    # The dataset's action is the teleop's, its state what the robot reported just before.
    np.testing.assert_allclose(np.stack(ds.hf_dataset["action"]), [t["action"] for _, t, _ in ticks],
                               atol=1e-3)
    np.testing.assert_allclose(np.stack(ds.hf_dataset["observation.state"]),
                               [o["state"] for o, _, _ in ticks], atol=1e-3)


@pytest.mark.slow
def test_lerobot_rollout_base(state_checkpoint, work):
    """Step 3: ``--strategy.type=base`` for 2 s: one ``select_action`` (S network evaluations, K_init on
    the first) per control tick, its action sent to the robot; ``predict_action_chunk`` is never used."""
    from lerobot.datasets import LeRobotDatasetMetadata

    result = ok(run([*ROLLOUT, "--strategy.type=base", f"--policy.path={state_checkpoint}", "--duration=2"],
                    work))
    kinds = result.kinds
    assert kinds.index("connect") < kinds.index("obs") and kinds[-1] == "disconnect"
    ticks = policy_ticks(result.events)
    # Every action the robot got came from select_action; one extra read: the start pose, at connect.
    assert len(ticks) == kinds.count("act") == kinds.count("select_action")
    assert kinds.count("obs") == len(ticks) + 1 and "predict_action_chunk" not in kinds
    assert 5 <= len(ticks) <= 2 * FPS + 1
    stats = LeRobotDatasetMetadata("local/pusht_sim_teleop", root=work / "teleop_data").stats["action"]
    check_ticks(ticks, episodes=1, low=np.asarray(stats["min"]), high=np.asarray(stats["max"]))


@pytest.mark.slow
def test_lerobot_rollout_episodic_records(image_checkpoint, work):
    """``--strategy.type=episodic`` (the policy-driven ``lerobot-record``) with a camera and a rename map:
    two 1.5 s episodes recorded as a LeRobotDataset holding exactly the ticks the robot saw."""
    from lerobot.datasets import LeRobotDataset

    root = work / "rollout_data"
    result = ok(run([*ROLLOUT, "--strategy.type=episodic", "--robot.camera=top",
                     f"--policy.path={image_checkpoint}",
                     '--rename_map={"observation.images.top": "observation.image"}',
                     "--dataset.repo_id=local/rollout_pusht_sim", f"--dataset.root={root}",
                     "--dataset.num_episodes=2", "--dataset.episode_time_s=1.5", *DATASET,
                     "--strategy.reset_to_initial_position=false"], work))
    ticks = policy_ticks(result.events)
    assert len(ticks) == result.kinds.count("act") and "predict_action_chunk" not in result.kinds
    check_ticks(ticks, episodes=2, low=np.zeros(2), high=np.full(2, 512.0))

    ds = LeRobotDataset("local/rollout_pusht_sim", root=root)
    starts = [i for i, t in enumerate(ticks) if t["reset"]] + [len(ticks)]
    assert (ds.num_episodes, ds.num_frames, ds.fps) == (2, len(ticks), FPS)
    assert list(ds.meta.episodes["length"]) == np.diff(starts).tolist()
    # Each episode holds at least its reset tick, and some tick after a reset ran S evaluations; the
    # tick count itself depends on the machine's load (a busy machine can leave an episode one tick).
    assert all(n >= 1 for n in np.diff(starts)) and len(ticks) > ds.num_episodes
    assert ds.features["observation.images.top"]["dtype"] == "video"
    assert ds.features["action"]["names"] == ["x.pos", "y.pos"]
    # The dataset holds the actions the robot received and the states it reported, tick by tick.
    np.testing.assert_allclose(np.stack(ds.hf_dataset["action"]), [t["received"] for t in ticks], atol=1e-3)
    np.testing.assert_allclose(np.stack(ds.hf_dataset["observation.state"]), [t["state"] for t in ticks],
                               atol=1e-3)
    frame = ds[len(ds) - 1]
    assert frame["observation.images.top"].shape == (3, 96, 96) and frame["task"] == TASK
    assert 0.0 <= frame["observation.images.top"].min() and frame["observation.images.top"].max() <= 1.0


@pytest.mark.slow
@pytest.mark.parametrize("case", ["no_plugin", "bad_policy_path", "camera_name_mismatch", "rtc",
                                  "record_takes_no_policy"])
def test_clis_refuse(case, state_checkpoint, image_checkpoint, work):
    """The CLIs fail, and say why, when the robot plugin is missing, the checkpoint path is wrong, the
    policy's camera name doesn't match the robot's, RTC inference is asked for (RDP does not implement
    it), or lerobot-record is given a policy. A bad checkpoint fails before the robot is connected."""
    base = [*ROLLOUT, "--strategy.type=base", "--duration=1"]
    args, plugins, message, connects = {
        "no_plugin": ([*base, f"--policy.path={state_checkpoint}"], False,
                      "invalid choice: 'pusht_sim'", False),
        # A path that isn't a local folder is taken for a Hub repo id (and refused as one).
        "bad_policy_path": ([*base, f"--policy.path={work / 'no_such_checkpoint'}"], True,
                            "Repo id must be in the form", False),
        "camera_name_mismatch": ([*base, "--robot.camera=top", f"--policy.path={image_checkpoint}"], True,
                                 "Visual feature mismatch", True),
        "rtc": ([*base, f"--policy.path={state_checkpoint}", "--inference.type=rtc"], True,
                "RTC inference is not supported by policy type 'rolling_diffusion'", False),
        "record_takes_no_policy": (["lerobot-record", "--robot.type=pusht_sim",
                                    "--teleop.type=pusht_scripted", f"--policy.path={state_checkpoint}",
                                    "--dataset.repo_id=local/x"], True,
                                   "unrecognized arguments: --policy.path", False),
    }[case]
    result = run(args, work, plugins=plugins)
    assert result.rc != 0, result.out[-4000:]
    assert message in result.out, result.out[-4000:]
    assert ("connect" in result.kinds) == connects
    assert "select_action" not in result.kinds and "act" not in result.kinds
