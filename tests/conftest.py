"""Shared fixtures: small real LeRobotDatasets and configs, and a runner for LeRobot's CLIs."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_rdp import RollingDiffusionConfig
from lerobot_rdp.data.synthetic import make_synthetic_pusht

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))  # the benchmarks' helpers (rollout, harness) are tested too
BIN = Path(sys.executable).parent


def keypoint_features() -> dict[str, PolicyFeature]:
    return {
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (16,)),
    }


def image_features() -> dict[str, PolicyFeature]:
    return {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
    }


ACTION_FEATURES = {"action": PolicyFeature(FeatureType.ACTION, (2,))}


def small_config(inputs: dict | None = None, **overrides) -> RollingDiffusionConfig:
    """A fast policy: keypoint inputs, a 2-layer 64-wide denoiser, window 8."""
    kwargs = dict(
        input_features=inputs or keypoint_features(),
        output_features=dict(ACTION_FEATURES),
        device="cpu",
        horizon=8,
        n_action_steps=4,
        num_init_steps=8,
        dim_model=64,
        n_heads=4,
        n_layers=2,
        dim_feedforward=128,
        diffusion_step_embed_dim=32,
    )
    kwargs.update(overrides)
    return RollingDiffusionConfig(**kwargs)


def keypoint_obs(batch_size: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.rand(batch_size, 2, generator=g) * 2 - 1,
        "observation.environment_state": torch.rand(batch_size, 16, generator=g) * 2 - 1,
    }


@pytest.fixture(autouse=True)
def _denormals_as_torch_starts():
    """A training forward turns on flushing subnormals for the process; each test starts without it."""
    yield
    torch.set_flush_denormal(False)


def training_batch(batch_size: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    """A keypoints training batch for ``small_config``: 2 observation frames, a window of 8 actions."""
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.rand(batch_size, 2, 2, generator=g),
        "observation.environment_state": torch.rand(batch_size, 2, 16, generator=g),
        "action": torch.rand(batch_size, 8, 2, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(batch_size, 8, dtype=torch.bool),
    }


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory) -> Path:
    """A 4-episode Push-T-shaped image + state dataset, written with LeRobotDataset.create."""
    root = tmp_path_factory.mktemp("data") / "synthetic_pusht"
    make_synthetic_pusht(root, num_episodes=4, episode_length=30)
    return root


@pytest.fixture(scope="module")
def keypoint_dataset(tmp_path_factory) -> Path:
    """A 2-episode Push-T-shaped keypoints dataset (state + environment state), no images."""
    root = tmp_path_factory.mktemp("kp") / "data"
    make_synthetic_pusht(root, repo_id="local/synthetic_pusht_kp", num_episodes=2, episode_length=20,
                         image=False, keypoints=True)
    return root


def run_cli(args: list[str], cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    """Run a console script of this environment offline; fail with its output on error.

    It runs in its own process group, killed whole if the call times out or is interrupted, so no child
    it started (a DDP rank, a loader worker) outlives the test. A timeout raises ``TimeoutExpired`` with
    the output so far."""
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled")
    cmd = [str(BIN / args[0]), *args[1:]]
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except BaseException as err:
        with contextlib.suppress(ProcessLookupError):  # the whole group may have exited already
            os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        if isinstance(err, subprocess.TimeoutExpired):
            raise subprocess.TimeoutExpired(cmd, timeout, output=stdout, stderr=stderr) from None
        raise
    done = subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)
    if done.returncode != 0:
        pytest.fail(f"{' '.join(args)} failed "
                    f"({done.returncode}):\n{done.stdout[-4000:]}\n{done.stderr[-6000:]}")
    return done
