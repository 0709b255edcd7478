"""lerobot-rdp-export and the torch-free runtime: the same policy, without PyTorch."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ACTION_FEATURES, BIN, image_features, keypoint_features, run_cli, small_config

from lerobot_rdp import RollingDiffusionPolicy
from lerobot_rdp.export import parity_gap, random_raw


def stats_for(features) -> dict[str, dict[str, torch.Tensor]]:
    stats = {}
    for key, ft in {**features, **ACTION_FEATURES}.items():
        shape = (3, 1, 1) if len(ft.shape) == 3 else ft.shape
        stats[key] = {"min": torch.full(shape, 10.0), "max": torch.full(shape, 500.0),
                      "mean": torch.full(shape, 0.4), "std": torch.full(shape, 0.2)}
    return stats


def make_checkpoint(path: Path, features, **overrides) -> Path:
    """A tiny trained-for-3-steps checkpoint with its processors, as lerobot-train leaves one."""
    from lerobot.policies.factory import make_pre_post_processors

    torch.manual_seed(0)
    policy = RollingDiffusionPolicy(small_config(features, **overrides))
    opt = torch.optim.Adam(policy.parameters(), lr=1e-2)
    b = 4
    batch = {k: torch.rand(b, policy.config.n_obs_steps, *ft.shape) for k, ft in features.items()}
    batch["action"] = torch.rand(b, policy.config.horizon, 2) * 2 - 1
    for _ in range(3):
        policy.train()
        policy.forward(batch)[0].backward()
        opt.step()
        opt.zero_grad()
        policy.update()
    policy.save_pretrained(path)
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats_for(features))
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path


@pytest.fixture(scope="module", params=["keypoints", "image"])
def exported(request, tmp_path_factory):
    base = tmp_path_factory.mktemp(f"export_{request.param}")
    if request.param == "keypoints":
        ckpt = make_checkpoint(base / "ckpt", keypoint_features(), num_inference_steps=2,
                               global_cond=True)
    else:
        ckpt = make_checkpoint(base / "ckpt", image_features(), spatial_softmax_num_keypoints=8,
                               prediction_type="v_prediction", adaln_zero=True)
    out = base / "exported"
    run_cli(["lerobot-rdp-export", f"--policy.path={ckpt}", f"--output_dir={out}"], cwd=base)
    return ckpt, out


@pytest.mark.slow
def test_export_writes_a_self_contained_folder(exported):
    ckpt, out = exported
    assert {p.name for p in out.iterdir()} == {"encoder.onnx", "rolling_step.onnx", "steps.npz",
                                               "normalization.npz", "manifest.json"}
    m = json.loads((out / "manifest.json").read_text())
    policy = RollingDiffusionPolicy.from_pretrained(ckpt)
    assert m["horizon"] == policy.config.horizon and m["num_init_steps"] == policy.config.num_init_steps
    assert m["num_inference_steps"] == policy.config.num_inference_steps
    assert set(m["inputs"]) == set(policy.config.input_features)
    # Float32 rounding alone stays near 1e-7. An export that leaves the policy's image encoder in training
    # mode (random crops in the self-check's PyTorch path) gave 8e-6 here and 6e-3 at the shipped size.
    assert m["self_check_relative_gap"] <= 1e-6
    steps = np.load(out / "steps.npz")
    assert steps["init.time_emb"].shape[0] == policy.config.num_init_steps
    assert steps["rolling.time_emb"].shape[0] == policy.config.num_inference_steps


@pytest.mark.slow
def test_runtime_matches_pytorch_over_consecutive_calls(exported):
    """Raw observations through LeRobot's processors and the policy, and through the runtime, with the
    same noise: the actions agree within 1e-4 of their magnitude over 40 calls, batch 3."""
    from lerobot.policies.factory import make_pre_post_processors

    import lerobot_rdp_runtime

    ckpt, out = exported
    policy = RollingDiffusionPolicy.from_pretrained(ckpt)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    g = np.random.default_rng(0)
    obs = [{k: random_raw(ft.shape, g, 3) for k,
            ft in policy.config.input_features.items()} for _ in range(40)]
    gap = parity_gap(policy, pre, post, lerobot_rdp_runtime.load(out), obs, seed=3)
    assert gap <= 1e-4, gap


@pytest.mark.slow
def test_runtime_refuses_bad_input(exported):
    import lerobot_rdp_runtime

    _, out = exported
    runner = lerobot_rdp_runtime.load(out, seed=0)
    m = json.loads((out / "manifest.json").read_text())
    g = np.random.default_rng(0)
    obs = {k: random_raw(tuple(v["shape"]), g, 2) for k, v in m["inputs"].items()}
    key = next(iter(obs))
    with pytest.raises(KeyError, match="missing"):
        runner.select_action({k: v for k, v in obs.items() if k != key})
    with pytest.raises(ValueError, match="shape"):
        runner.select_action({**obs, key: obs[key][:, :1]})
    bad = {k: v.copy() for k, v in obs.items()}
    bad[key].reshape(2, -1)[1, 0] = np.nan
    with pytest.raises(ValueError, match="Non-finite"):
        runner.select_action(bad)
    with pytest.raises(ValueError, match="noise"):
        runner.select_action(obs, noise=np.zeros((2, 3, 2), np.float32))
    assert runner.select_action(obs).shape == (2, 2)
    with pytest.raises(RuntimeError, match="reset"):
        runner.select_action({k: v[:1] for k, v in obs.items()})
    with pytest.raises(FileNotFoundError, match="lerobot-rdp-export"):
        lerobot_rdp_runtime.load(out.parent)


@pytest.mark.slow
def test_runtime_runs_without_torch(exported):
    """Importing and running the runtime never imports torch (or LeRobot)."""
    _, out = exported
    script = textwrap.dedent(f"""
        import sys, json
        import numpy as np
        import lerobot_rdp_runtime
        m = json.loads(open({str(out / 'manifest.json')!r}).read())
        runner = lerobot_rdp_runtime.load({str(out)!r}, threads=1, seed=0)
        obs = {{k: np.random.rand(1, *v["shape"]).astype(np.float32) for k, v in m["inputs"].items()}}
        actions = [runner.select_action(obs) for _ in range(5)]
        assert all(a.shape == (1, m["action_dim"]) and np.isfinite(a).all() for a in actions)
        leaked = sorted(k for k in sys.modules if k.split(".")[0] in ("torch", "lerobot", "lerobot_rdp"))
        print("LEAKED", leaked)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "LEAKED []" in proc.stdout, proc.stdout


@pytest.mark.slow
def test_export_refuses_an_existing_folder(exported, tmp_path):
    ckpt, _ = exported
    (tmp_path / "taken").mkdir()
    proc = subprocess.run([str(BIN / "lerobot-rdp-export"), f"--policy.path={ckpt}",
                           f"--output_dir={tmp_path / 'taken'}"], capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "overwrite" in proc.stderr


@pytest.mark.parametrize("fused", [False, True])
def test_static_shape_encoder_matches_adaln_zero_layers(fused):
    """The same for ``adaln_zero``'s layers, their modulation moved off its zero start."""
    from lerobot_rdp.denoiser import AdaLNZeroEncoder
    from lerobot_rdp.export import StaticShapeEncoder

    torch.manual_seed(0)
    encoder = AdaLNZeroEncoder(32, 4, 64, 0.0, "gelu", 3).eval()
    for layer in encoder.layers:
        torch.nn.init.normal_(layer.modulation[1].weight, std=0.1)
    x, c = torch.randn(5, 7, 32), torch.randn(5, 7, 32)
    with torch.no_grad():
        assert not torch.allclose(encoder(x, c), x, atol=1e-2)
        assert torch.allclose(StaticShapeEncoder(encoder, 7, fused=fused)(x, c), encoder(x, c), atol=1e-5)


@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("activation", ["relu", "gelu"])
def test_static_shape_encoder_matches_the_transformer_encoder(activation, fused):
    """The exported encoder is the denoiser's own, written with constant reshapes (and, fused, with the
    attention as one op): same outputs, any batch."""
    from lerobot_rdp.export import StaticShapeEncoder

    torch.manual_seed(0)
    layer = torch.nn.TransformerEncoderLayer(32, 4, 64, 0.0, activation=activation, batch_first=True,
                                             norm_first=True)
    encoder = torch.nn.TransformerEncoder(layer, 3, enable_nested_tensor=False).eval()
    x = torch.randn(5, 7, 32)
    with torch.no_grad():
        assert torch.allclose(StaticShapeEncoder(encoder, 7, fused=fused)(x), encoder(x), atol=1e-5)


def step_graph_ops(folder: Path) -> list[tuple[str, str]]:
    import onnx

    return [(n.domain or "ai.onnx",
             n.op_type) for n in onnx.load(str(folder / "rolling_step.onnx")).graph.node]


@pytest.mark.slow
def test_step_graph_computes_no_shapes(exported):
    """Only the batch is dynamic, and it flows through constant-shape reshapes: a Shape node would mean
    the attention was traced through nn.MultiheadAttention again (most of the graph, and of its time).
    By default each layer's attention is one ONNX Runtime Attention kernel."""
    ckpt, out = exported
    ops = step_graph_ops(out)
    assert not any(op == "Shape" for _, op in ops)
    n_layers = RollingDiffusionPolicy.from_pretrained(ckpt).config.n_layers
    assert ops.count(("com.microsoft", "Attention")) == n_layers
    assert json.loads((out / "manifest.json").read_text())["attention"] == "fused"


@pytest.mark.slow
def test_standard_attention_export_is_plain_onnx(exported, tmp_path):
    """``--attention=standard``: only standard ONNX operators, for engines other than ONNX Runtime, and
    the same actions."""
    ckpt, _ = exported
    out = tmp_path / "standard"
    run_cli(["lerobot-rdp-export", f"--policy.path={ckpt}", f"--output_dir={out}", "--attention=standard"],
            cwd=tmp_path)
    ops = step_graph_ops(out)
    assert {domain for domain, _ in ops} == {"ai.onnx"} and ("ai.onnx", "MatMul") in ops
    assert not any(op == "Shape" for _, op in ops)
    assert json.loads((out / "manifest.json").read_text())["self_check_relative_gap"] <= 1e-6


@pytest.mark.slow
def test_export_refuses_an_unknown_attention(tmp_path):
    """Refused while the arguments are parsed, before any checkpoint is read."""
    proc = subprocess.run([str(BIN / "lerobot-rdp-export"), f"--policy.path={tmp_path / 'ckpt'}",
                           f"--output_dir={tmp_path / 'x'}",
                           "--attention=flash"], capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "--attention must be one of" in proc.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_export_of_a_resizing_image_policy(tmp_path):
    """``resize_shape`` (torchvision's antialiased resize) exports as two constant matrix products; the
    self-check holds it to the same tolerance."""
    ckpt = make_checkpoint(tmp_path / "ckpt", image_features(), spatial_softmax_num_keypoints=8,
                           resize_shape=(80, 72), crop_shape=(72, 64))
    run_cli(["lerobot-rdp-export", f"--policy.path={ckpt}", f"--output_dir={tmp_path / 'out'}"], cwd=tmp_path)
    m = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert m["self_check_relative_gap"] <= 1e-5, m["self_check_relative_gap"]
