"""Tests of the Push-T importer (``lerobot-rdp-import-pusht``) against the shared reference data.

The slow parts import only a few episodes; the whole file runs in well under a minute.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from lerobot_rdp.pusht import import_pusht as imp
from lerobot_rdp.pusht.geometry import GOAL_POSE, PushTGeometry, mirror_state, mirror_xy

N_EPISODES = 3  # enough to cross episode boundaries, small enough to stay fast

# Rewards agree exactly (0.0 difference on all 25,650 frames with shapely 2.x / pymunk 6.x): the
# importer builds the T with the same gym-pusht add_tee call and shapely intersection as LeRobot's
# old converter did. 1e-6 leaves room only for last-bit differences of another GEOS build.
REWARD_ATOL = 1e-6
# gym-pusht's environment_state is float64; the dataset stores float32 (values up to ~600 px,
# float32 spacing ~6e-5 there), so 1e-4 is the resolution that storage allows.
KEYPOINT_ATOL = 1e-4


def _shared_data() -> Path:
    env = os.environ.get("RDP_SHARED_DATA")
    path = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"
    if not (path / "pusht" / "pusht_cchi_v7_replay.zarr").exists():
        msg = f"shared Push-T data not found at {path} (set RDP_SHARED_DATA)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="module")
def data_dir() -> Path:
    return _shared_data()


@pytest.fixture(scope="module")
def zarr_path(data_dir: Path) -> Path:
    return data_dir / "pusht" / "pusht_cchi_v7_replay.zarr"


@pytest.fixture(scope="module")
def hub_info(data_dir: Path) -> dict:
    return json.loads((data_dir / "lerobot_pusht_meta" / "info.json").read_text())


@pytest.fixture(scope="module")
def hub_frames(data_dir: Path):
    import pandas as pd

    df = pd.read_parquet(data_dir / "lerobot_pusht_meta" / "data" / "file-000.parquet")
    return df[df["episode_index"] < N_EPISODES].reset_index(drop=True)


@pytest.fixture(scope="module")
def zarr_state(zarr_path: Path) -> np.ndarray:
    import zarr

    return zarr.open(str(zarr_path), mode="r")["data/state"][:]


def _import(zarr_path: Path, root: Path, variant: str, episodes: str, *extra: str) -> int:
    args = [f"--zarr={zarr_path}", f"--root={root}", f"--variant={variant}", f"--episodes={episodes}"]
    return imp.main([*args, *extra])


def _import_and_load(zarr_path: Path, tmp_path_factory, variant: str):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp(f"pusht_{variant}") / "ds"
    assert _import(zarr_path, root, variant, str(N_EPISODES)) == 0
    return LeRobotDataset(f"local/pusht_{variant}", root=root)


@pytest.fixture(scope="module")
def keypoints_ds(zarr_path: Path, tmp_path_factory):
    """The first N_EPISODES episodes, keypoints variant, loaded back from disk."""
    return _import_and_load(zarr_path, tmp_path_factory, "keypoints")


@pytest.fixture(scope="module")
def image_ds(zarr_path: Path, tmp_path_factory):
    """The first N_EPISODES episodes, image variant, loaded back from disk."""
    return _import_and_load(zarr_path, tmp_path_factory, "image")


@pytest.fixture(params=["keypoints", "image"])
def imported(request):
    """(variant, dataset) for the tests that apply to both variants."""
    return request.param, request.getfixturevalue(f"{request.param}_ds")


def _column(ds, key: str) -> np.ndarray:
    return np.stack([np.asarray(v) for v in ds.hf_dataset[key]]).reshape(len(ds.hf_dataset), -1)


def test_features_match_hub_info(imported, hub_info):
    variant, ds = imported
    assert ds.fps == hub_info["fps"] == 10
    ours = ds.meta.features
    shared = ["observation.state", "action", "next.reward", "next.done", "next.success"]
    shared += ["observation.image"] if variant == "image" else []
    for key in shared + ["episode_index", "frame_index", "timestamp", "index", "task_index"]:
        hub = hub_info["features"][key]
        assert list(ours[key]["shape"]) == hub["shape"], key
        assert ours[key]["names"] == hub["names"], key
        # The Hub stores images as AV1 video; the importer writes lossless image frames by default.
        expected = "image" if hub["dtype"] == "video" else hub["dtype"]
        assert ours[key]["dtype"] == expected, key
    if variant == "keypoints":
        env_state = ours["observation.environment_state"]
        assert (env_state["dtype"], list(env_state["shape"])) == ("float32", [16])
        assert "observation.image" not in ours
    assert ds.meta.tasks.index.tolist() == [imp.TASK]
    assert ds.num_episodes == N_EPISODES


def test_tabular_matches_hub(imported, hub_frames):
    _, ds = imported
    assert len(ds) == len(hub_frames)
    np.testing.assert_array_equal(_column(ds, "action"), np.stack(hub_frames["action"]))
    np.testing.assert_array_equal(_column(ds, "observation.state"), np.stack(hub_frames["observation.state"]))
    np.testing.assert_array_equal(_column(ds, "episode_index")[:, 0], hub_frames["episode_index"])
    np.testing.assert_array_equal(_column(ds, "frame_index")[:, 0], hub_frames["frame_index"])
    reward = _column(ds, "next.reward")[:, 0]
    assert np.abs(reward - hub_frames["next.reward"].to_numpy()).max() <= REWARD_ATOL
    assert reward.max() > 0.5  # the comparison is not vacuous: the block gets near the goal
    np.testing.assert_array_equal(_column(ds, "next.success")[:, 0], hub_frames["next.success"])

    done = _column(ds, "next.done")[:, 0]
    ep = hub_frames["episode_index"].to_numpy()
    last = np.r_[ep[1:] != ep[:-1], True]
    np.testing.assert_array_equal(done, last)
    # The Hub's converter shifted done[-1] by one step, so it also marks the second-to-last frame.
    assert hub_frames["next.done"].to_numpy()[last].all()


def _env_with_block(block_pose: np.ndarray, agent_pos: np.ndarray):
    """gym-pusht env whose block is built at block_pose by its own add_tee: angle, then position."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*pkg_resources.*")
        from gym_pusht.envs.pusht import PushTEnv

    env = PushTEnv(obs_type="environment_state_agent_pos")
    env.reset(seed=0)
    env.space.remove(env.block, *env._block_shapes)
    body, shapes = env.add_tee(env.space, (256, 300), 0)
    body.angle = float(block_pose[2])
    body.position = np.asarray(block_pose[:2], dtype=np.float64).tolist()
    env.block, env._block_shapes = body, shapes
    env.agent.position = np.asarray(agent_pos, dtype=np.float64).tolist()
    return env


def test_keypoints_match_gym_pusht(keypoints_ds, zarr_state):
    ds = keypoints_ds
    env_state = _column(ds, "observation.environment_state")
    state = _column(ds, "observation.state")
    reward = _column(ds, "next.reward")[:, 0]
    ends = np.flatnonzero(_column(ds, "next.done")[:, 0])
    for i in list(range(0, len(ds), 37)) + list(ends):
        env = _env_with_block(zarr_state[i, 2:5], zarr_state[i, :2])
        obs = env.get_obs()
        np.testing.assert_allclose(env_state[i], obs["environment_state"], atol=KEYPOINT_ATOL, rtol=0)
        np.testing.assert_allclose(state[i], obs["agent_pos"], atol=KEYPOINT_ATOL, rtol=0)
        # gym-pusht's own reward for the state after action i (the last frame repeats its own).
        j = i if i in ends else i + 1
        env_next = _env_with_block(zarr_state[j, 2:5], zarr_state[j, :2])
        env_reward = np.clip(env_next._get_coverage() / env_next.success_threshold, 0, 1)
        assert abs(reward[i] - env_reward) <= REWARD_ATOL


def test_images_match_zarr(image_ds, zarr_path):
    import zarr

    ds = image_ds

    img = zarr.open(str(zarr_path), mode="r")["data/img"]
    for i in (0, 100, len(ds) - 1):
        ours = ds[i]["observation.image"].numpy()  # (3, 96, 96) float32 in [0, 1]
        expected = np.transpose(img[i], (2, 0, 1)).astype(np.uint8) / np.float32(255)
        np.testing.assert_array_equal(ours, expected)


def test_goal_pose_is_full_coverage():
    geom = PushTGeometry()
    cov = geom.coverage(GOAL_POSE)
    assert cov == pytest.approx(1.0)
    assert geom.reward_and_success(cov) == (1.0, True)
    assert geom.reward_and_success(0.5) == (pytest.approx(0.5 / 0.95), False)


def test_mirror_keeps_the_goal_and_every_reward(zarr_state):
    """The reflection across x + y = 512 maps the goal T onto itself, so a reflected pose covers the
    goal exactly as much as the pose it came from; reflecting twice gives the pose back."""
    np.testing.assert_allclose(mirror_state(np.r_[0.0, 0.0, GOAL_POSE])[2:], GOAL_POSE, atol=1e-12)
    geom = PushTGeometry()
    for s in zarr_state[::997]:
        s = s.astype(np.float64)
        assert geom.coverage(mirror_state(s)[2:]) == pytest.approx(geom.coverage(s[2:]), abs=1e-9)
        np.testing.assert_allclose(mirror_state(mirror_state(s)), s, atol=1e-9)
    assert mirror_xy(np.zeros((3, 2), np.float32)).dtype == np.float32  # the dataset's dtype is kept


def test_mirrored_episodes_are_what_gym_pusht_does_with_mirrored_actions(zarr_path, zarr_state, tmp_path):
    """``--mirror=true`` appends each episode reflected. Replayed in gym-pusht from its reflected start
    with its reflected actions, the env's own observations are the dataset's: the reflection is a
    symmetry of the task's physics, not just of its numbers."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "mirrored"
    assert _import(zarr_path, root, "keypoints", "2", "--mirror=true") == 0
    ds = LeRobotDataset("local/pusht_keypoints", root=root)
    assert ds.num_episodes == 4
    episode = _column(ds, "episode_index")[:, 0]
    env_state = _column(ds, "observation.environment_state")
    agent = _column(ds, "observation.state")
    action = _column(ds, "action")
    reward = _column(ds, "next.reward")[:, 0]
    for ep in (0, 1):
        orig, refl = np.flatnonzero(episode == ep), np.flatnonzero(episode == ep + 2)
        assert len(orig) == len(refl)
        np.testing.assert_allclose(reward[refl], reward[orig], atol=REWARD_ATOL, rtol=0)
        np.testing.assert_allclose(action[refl], mirror_xy(action[orig]), atol=KEYPOINT_ATOL, rtol=0)
        start = mirror_state(zarr_state[orig[0]].astype(np.float64))
        env = _env_with_block(start[2:], start[:2])
        env.space.step(env.dt)  # as PushTEnv._set_state does: contacts settle before the first step
        for k, i in enumerate(refl[:-1]):
            obs = env.get_obs()
            np.testing.assert_allclose(obs["environment_state"], env_state[i], atol=1e-2, rtol=0,
                                       err_msg=f"episode {ep + 2}, frame {k}")
            np.testing.assert_allclose(obs["agent_pos"], agent[i], atol=1e-2, rtol=0)
            env.step(action[i].astype(np.float64))


def test_mirror_needs_keypoints(tmp_path, zarr_path):
    with pytest.raises(ValueError, match="--mirror=true only applies to --variant=keypoints"):
        imp.import_pusht(_cfg(zarr_path, tmp_path / "out", variant="image", mirror=True))
    assert not (tmp_path / "out").exists()


def test_parse_episodes():
    assert imp.parse_episodes(None, 5) == [0, 1, 2, 3, 4]
    assert imp.parse_episodes("2", 5) == [0, 1]
    assert imp.parse_episodes("[4,1]", 5) == [4, 1]
    assert imp.parse_episodes("3,0", 5) == [3, 0]
    for bad in ("0", "6", "[5]", "x", "[1,1]"):
        with pytest.raises(ValueError):
            imp.parse_episodes(bad, 5)


# --- errors ---


def _cfg(zarr_path, root, **kw) -> imp.ImportPushTConfig:
    return imp.ImportPushTConfig(zarr=Path(zarr_path), root=Path(root), **{"episodes": "1", **kw})


def _no_staging_left(parent: Path) -> bool:
    return not [p for p in parent.iterdir() if ".importing-" in p.name]


def test_missing_zarr(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        imp.import_pusht(_cfg(tmp_path / "nope.zarr", tmp_path / "out"))
    assert _import(tmp_path / "nope.zarr", tmp_path / "out", "keypoints", "1") != 0
    assert not (tmp_path / "out").exists()


def _bad_zarr(path: Path, n: int = 10, state_dim: int = 5, with_action: bool = True) -> Path:
    import zarr

    root = zarr.open(str(path), mode="w")
    root.create_dataset("meta/episode_ends", data=np.array([n], dtype=np.int64))
    root.create_dataset("data/state", data=np.zeros((n, state_dim), np.float32))
    root.create_dataset("data/img", data=np.zeros((n, 96, 96, 3), np.float32))
    if with_action:
        root.create_dataset("data/action", data=np.zeros((n, 2), np.float32))
    return path


@pytest.mark.parametrize(
    "kwargs, match",
    [({"with_action": False}, "data/action' is missing"), ({"state_dim": 4}, r"data/state has shape")],
)
def test_malformed_zarr(tmp_path, kwargs, match):
    bad = _bad_zarr(tmp_path / "bad.zarr", **kwargs)
    with pytest.raises(ValueError, match=match):
        imp.import_pusht(_cfg(bad, tmp_path / "out"))
    assert _import(bad, tmp_path / "out", "keypoints", "1") != 0
    assert not (tmp_path / "out").exists() and _no_staging_left(tmp_path)


def test_not_a_zarr(tmp_path):
    (tmp_path / "empty.zarr").mkdir()
    with pytest.raises(ValueError, match="Malformed"):
        imp.import_pusht(_cfg(tmp_path / "empty.zarr", tmp_path / "out"))


def test_unknown_variant(tmp_path, zarr_path):
    with pytest.raises(ValueError, match="Unknown variant"):
        imp.import_pusht(_cfg(zarr_path, tmp_path / "out", variant="pixels"))
    assert _import(zarr_path, tmp_path / "out", "pixels", "1") != 0
    assert not (tmp_path / "out").exists()


def test_existing_root_needs_overwrite(tmp_path, zarr_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("user data")
    with pytest.raises(FileExistsError, match="--overwrite"):
        imp.import_pusht(_cfg(zarr_path, out))
    assert _import(zarr_path, out, "keypoints", "1") != 0
    assert (out / "precious.txt").read_text() == "user data"
    assert _no_staging_left(tmp_path)

    # With --overwrite the old content is replaced only by a complete dataset.
    assert _import(zarr_path, out, "keypoints", "1", "--overwrite=true") == 0
    assert not (out / "precious.txt").exists()
    assert (out / "meta" / "info.json").exists() and _no_staging_left(tmp_path)


def test_interrupted_import_leaves_nothing(tmp_path, zarr_path, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("old dataset")

    def boom(self, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(LeRobotDataset, "finalize", boom)
    with pytest.raises(KeyboardInterrupt):
        imp.import_pusht(_cfg(zarr_path, out, overwrite=True))
    assert (out / "precious.txt").read_text() == "old dataset"
    assert sorted(p.name for p in out.iterdir()) == ["precious.txt"]
    assert _no_staging_left(tmp_path)


@pytest.mark.slow
def test_first_run_prints_no_traceback(zarr_path, tmp_path):
    """The importer, as the demo runs it: no torchcodec traceback where FFmpeg's libraries are missing
    (as on this machine), and no other. LeRobot's own CLIs print one there; the demo says in one line
    why it can be ignored."""
    import subprocess

    from conftest import BIN

    from lerobot_rdp.pusht.lerobot_runs import run_env, video_decoder_note

    proc = subprocess.run([str(BIN / "lerobot-rdp-import-pusht"), f"--zarr={zarr_path}",
                           f"--root={tmp_path / 'kp'}",
                           "--variant=keypoints", "--episodes=2"], capture_output=True, text=True,
                          env=run_env(),
                          timeout=300)
    assert proc.returncode == 0 and "Traceback" not in proc.stdout + proc.stderr, proc.stderr[-3000:]
    try:
        import torchcodec.decoders  # noqa: F401
    except Exception:  # noqa: BLE001
        assert "can be ignored" in video_decoder_note()
    else:
        assert video_decoder_note() is None
