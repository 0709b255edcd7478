"""Hub checkpoints, offline: what a push uploads, the model card, and loading old / foreign / broken
checkpoints.

The Hub is replaced at the huggingface_hub call boundary: ``HfApi.create_repo`` and
``HfApi.upload_folder`` (the two calls LeRobot's ``PreTrainedPolicy.push_model_to_hub`` and
``HubMixin.push_to_hub`` make; both modules import the same ``huggingface_hub.HfApi`` class) are
patched so that ``upload_folder`` copies the files it would upload, filtered by its
``allow_patterns`` / ``ignore_patterns`` exactly as huggingface_hub does, into a local "repo" folder.

Run as a script (``python tests/test_hub.py CAPTURE_DIR <lerobot-train args>``) this module runs
``lerobot-train`` with that fake Hub installed, so the test sees exactly what a real
``--policy.push_to_hub=true`` run pushes (the policy commit and the two processor commits).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import sys
import types
from pathlib import Path

import huggingface_hub
import pytest
import torch

from lerobot_rdp.modeling_rolling_diffusion import TRAINING_WEIGHTS_NAME

ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
REPO_ID = "someone/rdp_hub_test"
# Distinctive S and K_init so that the card test can find them.
S, K_INIT = 2, 6


# ------------------------------------------------------------------------------------- fake Hub
def install_fake_hub(capture: Path, setattr_=setattr) -> list[dict]:
    """Patch HfApi so uploads land in ``capture/<repo_id>/``; return the (growing) commit log, which is
    also written to ``capture/commits.json``."""
    from huggingface_hub.hf_api import DEFAULT_IGNORE_PATTERNS
    from huggingface_hub.utils import filter_repo_objects

    commits: list[dict] = []
    repos: dict[str, dict] = {}

    def create_repo(self, repo_id, *, private=None, exist_ok=False, **kwargs):
        repos[repo_id] = {"private": private, "exist_ok": exist_ok}
        return huggingface_hub.RepoUrl(f"https://huggingface.co/{repo_id}")

    def upload_folder(self, *, repo_id, folder_path, commit_message=None, allow_patterns=None,
                      ignore_patterns=None, path_in_repo=None, repo_type=None, **kwargs):
        assert repo_id in repos, f"upload_folder({repo_id!r}) before create_repo"
        ignore = [ignore_patterns] if isinstance(ignore_patterns, str) else list(ignore_patterns or [])
        folder = Path(folder_path)
        rel = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
        kept = list(filter_repo_objects(rel, allow_patterns=allow_patterns,
                                        ignore_patterns=ignore + DEFAULT_IGNORE_PATTERNS))
        dest = capture / repo_id / (path_in_repo or "")
        for name in kept:
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(folder / name, dest / name)
        commits.append({"repo_id": repo_id, "repo_type": repo_type, "message": commit_message,
                        "files": kept, "private": repos[repo_id]["private"]})
        (capture / "commits.json").write_text(json.dumps(commits, indent=1))
        url = huggingface_hub.RepoUrl(f"https://huggingface.co/{repo_id}")
        return types.SimpleNamespace(repo_url=url, commit_url=f"{url}/commit/0", oid="0" * 40)

    capture.mkdir(parents=True, exist_ok=True)
    setattr_(huggingface_hub.HfApi, "create_repo", create_repo)
    setattr_(huggingface_hub.HfApi, "upload_folder", upload_folder)
    return commits


def _train_args(data: Path, out: Path) -> list[str]:
    return [
        "--policy.type=rolling_diffusion", "--dataset.repo_id=local/synthetic_pusht_kp",
        f"--dataset.root={data}", f"--output_dir={out}", "--steps=2", "--batch_size=4",
        "--save_freq=2", "--num_workers=0", "--policy.device=cpu", "--wandb.enable=false",
        "--policy.push_to_hub=true", f"--policy.repo_id={REPO_ID}",
        "--env.type=pusht", "--env.obs_type=environment_state_agent_pos", "--env_eval_freq=0",
        "--policy.dim_model=32", "--policy.n_heads=2", "--policy.n_layers=1",
        "--policy.dim_feedforward=64", "--policy.feedforward_activation=relu",
        "--policy.diffusion_step_embed_dim=32", "--policy.horizon=8", "--policy.n_action_steps=4",
        f"--policy.num_inference_steps={S}", f"--policy.num_init_steps={K_INIT}",
    ]


@pytest.fixture(scope="module")
def pushed_run(tmp_path_factory):
    """A real 2-step ``lerobot-train --policy.push_to_hub=true`` on a keypoint dataset, fake Hub."""
    from conftest import run_cli

    from lerobot_rdp.data.synthetic import make_synthetic_pusht

    base = tmp_path_factory.mktemp("hub")
    data, out, capture = base / "data", base / "run", base / "hub"
    make_synthetic_pusht(data, repo_id="local/synthetic_pusht_kp", num_episodes=2, episode_length=20,
                         image=False, keypoints=True)
    run_cli(["python", __file__, str(capture), *_train_args(data, out)], cwd=base)
    commits = json.loads((capture / "commits.json").read_text())
    return types.SimpleNamespace(data=data, out=out, repo=capture / REPO_ID, commits=commits,
                                 checkpoint=out / "checkpoints" / "last" / "pretrained_model")


# --------------------------------------------------------------------------------- what is pushed
def test_lerobot_imports_the_patched_hfapi():
    """The patch point is right: LeRobot's push code uses huggingface_hub's HfApi class itself."""
    import importlib

    # 0.6.1 pushes from policies.pretrained, main from common.train_utils; both from utils.hub
    pushers = [importlib.import_module(name) for name in
               ("lerobot.policies.pretrained", "lerobot.utils.hub", "lerobot.common.train_utils")
               if importlib.util.find_spec(name) is not None]
    using = [m for m in pushers if hasattr(m, "HfApi")]
    assert len(using) >= 2 and all(m.HfApi is huggingface_hub.HfApi for m in using)


@pytest.mark.slow
def test_lerobot_train_push_uploads(pushed_run):
    """lerobot-train pushes the policy (weights, config, train config, card) and the pre- and
    post-processor pipelines: in three commits on LeRobot 0.6.1 (``push_model_to_hub``), in four on
    LeRobot main (``publish_trained_model``: the card and train config last). The raw training weights
    kept for --resume are in no commit on either."""
    assert {c["repo_id"] for c in pushed_run.commits} == {REPO_ID}
    assert {c["repo_type"] for c in pushed_run.commits} == {"model"}
    uploaded = [name for c in pushed_run.commits for name in c["files"]]
    assert TRAINING_WEIGHTS_NAME not in uploaded and not any(n.startswith("training_state") for n in uploaded)
    assert set(uploaded) == {
        "README.md", "config.json", "model.safetensors", "train_config.json",
        "policy_preprocessor.json", "policy_preprocessor_step_3_normalizer_processor.safetensors",
        "policy_postprocessor.json", "policy_postprocessor_step_0_unnormalizer_processor.safetensors"}
    # The repo holds exactly the files of the final local checkpoint, less training_state and the raw
    # weights kept for --resume: the Hub gets the EMA weights only, the same model.safetensors.
    local = {p.name for p in pushed_run.checkpoint.iterdir()}
    assert TRAINING_WEIGHTS_NAME in local
    assert {p.name for p in pushed_run.repo.iterdir()} == (local - {TRAINING_WEIGHTS_NAME}) | {"README.md"}
    assert (pushed_run.repo / "model.safetensors").read_bytes() == \
        (pushed_run.checkpoint / "model.safetensors").read_bytes()


def test_push_to_hub_uploads_no_training_weights(tmp_path, monkeypatch):
    """``HubMixin.push_to_hub`` (what LeRobot main publishes the model with) on a policy that holds an
    EMA, which ``save_pretrained`` alone would write training weights for."""
    from conftest import small_config

    from lerobot_rdp import RollingDiffusionPolicy

    commits = install_fake_hub(tmp_path / "hub", monkeypatch.setattr)
    policy = RollingDiffusionPolicy(small_config())
    policy.update()  # an EMA exists: a training checkpoint would hold raw weights beside it
    policy.save_pretrained(tmp_path / "local")
    assert (tmp_path / "local" / TRAINING_WEIGHTS_NAME).exists()
    policy.push_to_hub("someone/direct_push")
    assert commits and all(TRAINING_WEIGHTS_NAME not in c["files"] for c in commits)
    assert "model.safetensors" in commits[0]["files"]
    assert not policy._publishing


@pytest.mark.slow
def test_pushed_repo_loads_and_acts(pushed_run):
    """The uploaded folder is a working checkpoint: policy + processors give finite actions."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_rdp import RollingDiffusionPolicy

    policy = RollingDiffusionPolicy.from_pretrained(pushed_run.repo)
    assert policy.config.repo_id == REPO_ID
    assert (policy.config.num_inference_steps, policy.config.num_init_steps) == (S, K_INIT)
    assert [layer.activation_relu_or_gelu for layer in policy.model.denoiser.encoder.layers] == [1]  # relu
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(pushed_run.repo))
    obs = {"observation.state": torch.tensor([[200.0, 300.0]]),
           "observation.environment_state": torch.full((1, 16), 256.0)}
    policy.reset()
    for _ in range(3):
        action = post(policy.select_action(pre(dict(obs))))
        assert action.shape == (1, 2) and torch.isfinite(action).all()
    # Same weights as the local checkpoint.
    local = RollingDiffusionPolicy.from_pretrained(pushed_run.checkpoint)
    for (name, a), (_, b) in zip(policy.state_dict().items(), local.state_dict().items(), strict=True):
        assert torch.equal(a, b), name


@pytest.mark.slow
def test_pushed_model_card(pushed_run):
    card = huggingface_hub.ModelCard.load(pushed_run.repo / "README.md")
    meta = card.data.to_dict()
    assert meta["library_name"] == "lerobot" and meta["pipeline_tag"] == "robotics"
    assert meta["license"] == "apache-2.0" and meta["datasets"] == "local/synthetic_pusht_kp"
    assert {"rolling_diffusion", "lerobot", "robotics"} <= set(meta["tags"])
    text = card.text
    assert "pip install lerobot_policy_rdp" in text
    assert "lerobot-train" in text and "--policy.type=rolling_diffusion" in text
    assert f"--policy.path={REPO_ID}" in text and "--env.type=pusht" in text
    assert "--eval.use_async_envs=false" in text and "--env.obs_type=environment_state_agent_pos" in text
    assert "one network evaluation per action" not in text  # S = 2 here
    assert f"S = {S} network evaluation" in text and f"K_init = {K_INIT} evaluations" in text
    assert f"(`num_inference_steps`) | {S} |" in text and f"(`num_init_steps`) | {K_INIT} |" in text
    assert "| Window / horizon W | 8 |" in text and "| Prediction type | `sample` |" in text
    assert "| Noise schedule | `cosine` |" in text
    assert "| Init-sample fraction in training `p_init` | 0.1 |" in text
    assert "| Training steps | 2 |" in text and "| Episodes:" not in text
    assert "| Denoiser | transformer, dim 32, 1 layers, 2 heads, relu |" in text
    assert ("| Weights | exponential moving average of the training weights (power 0.75, max decay 0.9999) |"
            in text)
    assert "| (time, noise) draws per window in training | 1 |" in text
    assert "not on PyPI yet" in text
    assert "lerobot-rdp-export --policy.path=" in text and "lerobot_rdp_runtime.load(" in text
    policy_params = sum(p.numel() for p in _load(pushed_run.repo).parameters())
    assert f"| Parameters | {policy_params:,} |" in text


def _load(path):
    from lerobot_rdp import RollingDiffusionPolicy

    return RollingDiffusionPolicy.from_pretrained(path)


def test_push_model_to_hub_with_train_config(keypoint_dataset, tmp_path, monkeypatch):
    """``push_model_to_hub`` with a TrainPipelineConfig built as lerobot-train builds it (draccus parse of
    its CLI, ``validate()``, ``make_policy`` from the dataset metadata), in process: no subprocess."""
    import draccus
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    commits = install_fake_hub(tmp_path / "hub", monkeypatch.setattr)
    args = [a for a in _train_args(keypoint_dataset,
                                   tmp_path / "run") if "repo_id=" not in a or "dataset" in a]
    cfg = draccus.parse(TrainPipelineConfig, args=[*args, "--policy.repo_id=someone/direct",
                                                   "--policy.private=true"])
    cfg.validate()
    meta = LeRobotDatasetMetadata("local/synthetic_pusht_kp", root=keypoint_dataset)
    policy = make_policy(cfg.policy, ds_meta=meta)
    policy.push_model_to_hub(cfg, dataset_meta=meta)

    # one commit on LeRobot 0.6.1; on main (deprecated there) the model, then the card and train config
    assert all(c["private"] is True and c["repo_id"] == "someone/direct" for c in commits)
    assert sorted(name for c in commits for name in c["files"]) == \
        ["README.md", "config.json", "model.safetensors", "train_config.json"]
    repo = tmp_path / "hub" / "someone" / "direct"
    text = (repo / "README.md").read_text()
    assert "pip install lerobot_policy_rdp" in text and "--policy.path=someone/direct" in text
    assert f"K_init = {K_INIT} evaluations" in text and "| Window / horizon W | 8 |" in text
    assert "- **Episodes:** 2" in text and "- **Frames:** 40" in text  # from dataset_meta
    saved = json.loads((repo / "train_config.json").read_text())
    assert saved["policy"]["type"] == "rolling_diffusion" and saved["dataset"]["repo_id"] == meta.repo_id
    loaded = _load(repo)
    assert loaded.config.private is True and loaded.config.num_init_steps == K_INIT
    loaded.reset()
    obs = {"observation.state": torch.zeros(1, 2), "observation.environment_state": torch.zeros(1, 16)}
    assert torch.isfinite(loaded.select_action(obs)).all()


def test_model_card_renders_without_network(monkeypatch):
    """LeRobot's generate_model_card ends with card.validate(), a POST to huggingface.co; ours must
    not touch the network at all."""
    from conftest import small_config

    from lerobot_rdp import RollingDiffusionPolicy

    policy = RollingDiffusionPolicy(small_config())

    def no_network(*args, **kwargs):
        raise AssertionError("the model card tried to open a network connection")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(socket, "create_connection", no_network)
    card = policy.generate_model_card("lerobot/pusht", "rolling_diffusion", None, ["mytag"])
    assert {"mytag", "rolling_diffusion"} <= set(card.data.tags)
    assert "one network evaluation per action" in card.text and "K_init = 8 evaluations" in card.text
    assert "## Training run" not in card.text  # no TrainPipelineConfig given
    assert "training_threads" not in card.text  # torch's default: nothing to say
    card = RollingDiffusionPolicy(small_config(training_threads=1)).generate_model_card(
        "lerobot/pusht", "rolling_diffusion", None, None)
    assert "| Torch threads in training (`training_threads`) | 1 |" in card.text
    assert "| Learning rate (cosine after 500 warm-up steps) |" in card.text
    card = RollingDiffusionPolicy(small_config(scheduler_name="constant", scheduler_warmup_steps=20)
                                  ).generate_model_card("lerobot/pusht", "rolling_diffusion", None, None)
    assert "| Learning rate (constant after 20 warm-up steps) |" in card.text
    card = RollingDiffusionPolicy(small_config(scheduler_name="constant", scheduler_decay_steps=300)
                                  ).generate_model_card("lerobot/pusht", "rolling_diffusion", None, None)
    assert "| Learning rate (constant after 500 warm-up steps, then linear to zero over the last 300) |" \
        in card.text
    assert "global_cond" not in card.text
    card = RollingDiffusionPolicy(small_config(global_cond=True)).generate_model_card(
        "lerobot/pusht", "rolling_diffusion", None, None)
    assert "every action token also given all observation frames (`global_cond`) |" in card.text
    assert "adaln_zero" not in card.text
    card = RollingDiffusionPolicy(small_config(adaln_zero=True)).generate_model_card(
        "lerobot/pusht", "rolling_diffusion", None, None)
    assert "every layer scaled, shifted and gated by the time and all frames (`adaln_zero`) |" in card.text


def test_card_of_another_task_states_its_own_facts_only():
    """A checkpoint trained on something else than Push-T: its card names its own features, size and
    training run, and carries no Push-T figure, command or recipe."""
    import re

    import draccus
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_rdp import RollingDiffusionConfig, RollingDiffusionPolicy

    config = RollingDiffusionConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (6,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))},
        device="cpu", dim_model=32, n_heads=2, n_layers=1, dim_feedforward=64, diffusion_step_embed_dim=32)
    cfg = draccus.parse(TrainPipelineConfig, args=["--policy.type=rolling_diffusion",
                                                   "--dataset.repo_id=someone/so101_pick", "--steps=1234"])
    text = RollingDiffusionPolicy(config).generate_model_card("someone/so101_pick", "rolling_diffusion", None,
                                                               None, cfg=cfg).text
    assert "| Training steps | 1234 |" in text and "`observation.state` | STATE | `(6,)`" in text
    assert "--env.type=<env>" in text and "--dataset.repo_id=someone/so101_pick" in text
    for pusht in ("pusht", "Push-T", "keypoint", "avg_max_reward", "success", "environment_state"):
        assert pusht.lower() not in text.lower(), pusht
    assert not re.search(r"\d+(\.\d+)? ?%", text)  # no measured rate of any run


# ---------------------------------------------------------------------------- old checkpoints
def _artifact_module():
    sys.path.insert(0, str(ARTIFACTS))
    try:
        import make_artifacts
    finally:
        sys.path.remove(str(ARTIFACTS))
    return make_artifacts


def _expected():
    from safetensors.torch import load_file

    return load_file(str(_artifact_module().EXPECTED))


def test_v0_1_checkpoint_gives_stored_actions():
    """A checkpoint saved by lerobot_policy_rdp 0.1.0 loads and acts as it did then (atol 1e-6:
    CPU float32, same ops; a small slack for a different BLAS thread count)."""
    mk = _artifact_module()
    assert mk.CHECKPOINT.stat().st_size < 400_000
    got = mk.rollout(_load(mk.CHECKPOINT))
    for key, expected in _expected().items():
        torch.testing.assert_close(got[key], expected, atol=1e-6, rtol=1e-6, msg=key)


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("RDP_OTHER_LEROBOT_PYTHON"),
                    reason="RDP_OTHER_LEROBOT_PYTHON names no second environment "
                           "(scripts/test_against_lerobot.sh sets it)")
def test_checkpoint_acts_the_same_under_another_lerobot(tmp_path):
    """A checkpoint saved under this LeRobot gives the same actions under another (the released one, when
    this suite runs on LeRobot main), and the reverse."""
    import subprocess

    other = os.environ["RDP_OTHER_LEROBOT_PYTHON"]
    script = str(ARTIFACTS / "make_artifacts.py")
    mk = _artifact_module()
    mk.save(tmp_path / "here")
    subprocess.run([other, script, f"--check={tmp_path / 'here'}"], check=True, timeout=300)
    subprocess.run([other, script, f"--out={tmp_path / 'there'}"], check=True, timeout=300)
    mk.check(tmp_path / "there")


def _edited_copy(tmp_path: Path, edit) -> Path:
    mk = _artifact_module()
    dst = tmp_path / "ckpt"
    shutil.copytree(mk.CHECKPOINT, dst)
    cfg = json.loads((dst / "config.json").read_text())
    edit(cfg)
    (dst / "config.json").write_text(json.dumps(cfg, indent=2))
    return dst


def test_missing_newer_fields_take_defaults(tmp_path):
    """An older config.json without fields added later loads with their defaults."""
    from lerobot_rdp import RollingDiffusionConfig

    newer = ("loss_weighting", "on_nonfinite_observation", "drop_n_last_frames")
    path = _edited_copy(tmp_path, lambda c: [c.pop(k) for k in newer])
    policy = _load(path)
    for key in newer:
        assert getattr(policy.config, key) == RollingDiffusionConfig.__dataclass_fields__[key].default
    got = _artifact_module().rollout(policy)
    torch.testing.assert_close(got["chunk"], _expected()["chunk"], atol=1e-6, rtol=1e-6)


def test_unknown_field_is_a_clear_error(tmp_path):
    """draccus refuses fields the config class lacks (no silent drop: a newer field may change the
    network); the error names the field and the file and says what to do."""
    path = _edited_copy(tmp_path, lambda c: c.update(some_future_field=3))
    with pytest.raises(ValueError, match=r"some_future_field.*newer version") as info:
        _load(path)
    assert str(path / "config.json") in str(info.value)


def test_other_policy_type_is_a_clear_error(tmp_path):
    """A real LeRobot DiffusionPolicy checkpoint (LeRobot alone fails with AttributeError: 'DiffusionConfig'
    object has no attribute 'dim_model')."""
    from conftest import ACTION_FEATURES, keypoint_features
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    cfg = DiffusionConfig(input_features=keypoint_features(), output_features=dict(ACTION_FEATURES),
                          device="cpu", down_dims=(8, 16), horizon=8, n_action_steps=4, push_to_hub=False)
    DiffusionPolicy(cfg).save_pretrained(tmp_path / "diffusion")
    with pytest.raises(ValueError, match=r"is a 'diffusion' checkpoint, not a 'rolling_diffusion' one"):
        _load(tmp_path / "diffusion")
    with pytest.raises(ValueError, match=r"'diffusion' checkpoint"):
        from lerobot_rdp import RollingDiffusionPolicy

        RollingDiffusionPolicy.from_pretrained(_artifact_module().CHECKPOINT, config=cfg)


@pytest.mark.parametrize("damage", ["half", "last_bytes", "garbage"])
def test_corrupt_weights_name_the_file(tmp_path, damage):
    path = _edited_copy(tmp_path, lambda c: None)
    weights = path / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes({"half": data[: len(data) // 2], "last_bytes": data[:-16],
                         "garbage": b"\0" * 64}[damage])
    with pytest.raises(ValueError, match=r"truncated or corrupt") as info:
        _load(path)
    assert str(weights) in str(info.value)


def test_missing_weights_name_the_file(tmp_path):
    path = _edited_copy(tmp_path, lambda c: None)
    (path / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        _load(path)


if __name__ == "__main__":  # lerobot-train with the fake Hub: python tests/test_hub.py CAPTURE ARGS...
    capture_dir = Path(sys.argv[1])
    sys.argv = ["lerobot-train", *sys.argv[2:]]
    install_fake_hub(capture_dir)
    from lerobot.scripts.lerobot_train import main

    main()


def test_card_states_an_evaluation_saved_beside_the_checkpoint(tmp_path):
    """``lerobot-eval --output_dir=<checkpoint>`` leaves eval_info.json there: the card of that checkpoint
    states its score; a checkpoint without one states none."""
    from conftest import small_config

    from lerobot_rdp import RollingDiffusionPolicy

    RollingDiffusionPolicy(small_config()).save_pretrained(tmp_path)
    card = RollingDiffusionPolicy.from_pretrained(tmp_path).generate_model_card(None, "rolling_diffusion",
                                                                                None, None)
    assert "## Evaluation" not in card.text
    (tmp_path / "eval_info.json").write_text(json.dumps(
        {"overall": {"avg_max_reward": 0.8123, "pc_success": 36.0, "n_episodes": 100}}))
    card = RollingDiffusionPolicy.from_pretrained(tmp_path).generate_model_card(None, "rolling_diffusion",
                                                                                None, None)
    assert "**0.812**" in card.text and "**36.0 %** success over 100 episodes" in card.text
