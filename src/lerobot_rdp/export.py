"""``lerobot-rdp-export``: a trained RDP checkpoint -> a self-contained ONNX folder for the torch-free
runtime (``runtime/``, ``lerobot_rdp_runtime``).

    lerobot-rdp-export --policy.path=<checkpoint dir or Hub id> --output_dir=<dir>

What it writes:

* ``encoder.onnx``: one frame's normalised observations -> its features ``(B, F)`` (the policy caches
  features per frame, so a control step encodes only the newest one);
* ``rolling_step.onnx``: one denoising step of the window, the denoiser plus the scheduler's DDIM update
  (the same ``step_with`` the policy runs), fed the step's precomputed time embedding and scales; its
  attention is ONNX Runtime's fused kernel, or standard ONNX ops with ``--attention=standard``;
* ``steps.npz``: those inputs for every step of the init phase (``K_init``) and the rolling phase (``S``);
* ``normalization.npz``: the checkpoint's pre/post-processor statistics;
* ``manifest.json``: features, shapes, W, S, K_init, normalisation modes, opset, the checkpoint it came from.

A control step is then ``1 + S`` ONNX Runtime calls. The export checks itself: ``onnx.checker``, then the
same observations and noise through PyTorch and ONNX Runtime, failing past ``--tolerance``.
"""

from __future__ import annotations

import copy
import json
import logging
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from lerobot_rdp_runtime import FORMAT, FORMAT_VERSION

from .denoiser import AdaLNZeroEncoder
from .modeling_rolling_diffusion import RollingDiffusionPolicy
from .rolling_scheduler import StepCoefficients

STEP_INPUTS = ("window", "cond", "time_emb", "x0_from_sample", "x0_from_output", "alpha_to",
               "prev_from_sample", "prev_from_output", "moving")
COEFFICIENTS = STEP_INPUTS[3:]
ATTENTION_KINDS = ("fused", "standard")


@dataclass
class ExportPolicyConfig:
    # A checkpoint folder (…/pretrained_model) or a Hub repo id.
    path: str | None = None


@dataclass
class ExportConfig:
    policy: ExportPolicyConfig = field(default_factory=ExportPolicyConfig)
    # Where the exported folder goes; it must not exist unless --overwrite=true.
    output_dir: Path | None = None
    overwrite: bool = False
    opset: int = 17
    # Largest |ONNX - PyTorch| of the self-check, relative to the actions' magnitude.
    tolerance: float = 1e-4
    # "fused": each layer's attention as ONNX Runtime's com.microsoft.Attention kernel (what the runtime
    # runs; fewer, faster nodes). "standard": plain ONNX ops only, for other ONNX engines.
    attention: str = "fused"

    def __post_init__(self) -> None:
        if self.attention not in ATTENTION_KINDS:
            raise ValueError(f"--attention must be one of {ATTENTION_KINDS}, got {self.attention!r}.")


class StaticCenterCrop(nn.Module):
    """torchvision's ``CenterCrop`` (same offsets) on a known image size, as plain slicing: the traced
    graph then holds constant offsets instead of shape arithmetic that tracing cannot follow."""

    def __init__(self, image_hw: tuple[int, int], crop_hw: tuple[int, int]) -> None:
        super().__init__()
        (h, w), (ch, cw) = image_hw, crop_hw
        self.top, self.left = int(round((h - ch) / 2.0)), int(round((w - cw) / 2.0))
        self.height, self.width = ch, cw

    def forward(self, x: Tensor) -> Tensor:
        return x[..., self.top:self.top + self.height, self.left:self.left + self.width]


class StaticResize(nn.Module):
    """torchvision's ``Resize`` (bilinear, antialiased) on a known image size, as two matrix products.
    That resize is linear and separable, ``Y = A X B^T``, so ``A`` and ``B`` are read off the transform
    itself on unit images; ONNX's own Resize has no antialiasing before opset 18."""

    def __init__(self, resize: nn.Module, image_hw: tuple[int, int]) -> None:
        super().__init__()
        h, w = image_hw
        with torch.no_grad():  # column i of A: the resize of an image whose row i is ones
            rows = resize(torch.eye(h, dtype=torch.float64)[:, :, None].expand(h, h, w).contiguous())[:, :, 0]
            cols = resize(torch.eye(w, dtype=torch.float64)[:, None, :].expand(w, h, w).contiguous())[:, 0, :]
        self.register_buffer("rows", rows.T.float().contiguous())  # (h', h)
        self.register_buffer("cols_t", cols.float().contiguous())  # (w, w')
        self.out_hw = (self.rows.shape[0], self.cols_t.shape[1])

    def forward(self, x: Tensor) -> Tensor:
        return self.rows @ x @ self.cols_t


class FrameEncoder(nn.Module):
    """The policy's observation encoder over one frame, inputs in the manifest's order. A copy: swapping in
    the static crop, and ``torch.onnx.export`` restoring the wrapper's training mode after tracing, then
    leave the policy that the self-check runs untouched (in eval mode, cropping at the centre)."""

    def __init__(self, policy: RollingDiffusionPolicy, keys: list[str]) -> None:
        super().__init__()
        self.encoder, self.keys = copy.deepcopy(policy.model.obs_encoder), keys
        c = policy.config
        if not c.image_features:
            return
        image_hw = tuple(next(iter(c.image_features.values())).shape[1:])
        for rgb in self.encoder.rgb_encoder:
            hw = image_hw
            if rgb.resize is not None:
                rgb.resize = StaticResize(rgb.resize, image_hw)
                hw = rgb.resize.out_hw
            if rgb.do_crop:  # eval mode crops at the centre
                rgb.center_crop = StaticCenterCrop(hw, tuple(c.crop_shape))

    def forward(self, *inputs: Tensor) -> Tensor:
        return self.encoder(dict(zip(self.keys, inputs, strict=True)))


def self_attention(rows: Tensor, weight: Tensor, bias: Tensor, seq_len: int, heads: int, dim: int) -> Tensor:
    """``nn.MultiheadAttention``'s self-attention before its output projection, on tokens as rows
    ``(B * T, D)`` (``weight``: its ``in_proj_weight``), with constant sizes only."""
    qkv = nn.functional.linear(rows, weight, bias)
    q, k, v = qkv.reshape(-1, seq_len, 3, heads, dim // heads).permute(2, 0, 3, 1, 4).unbind(0)
    weights = torch.softmax(q @ k.transpose(-1, -2) * (dim // heads) ** -0.5, dim=-1)
    return (weights @ v).transpose(1, 2).reshape(-1, dim)


class FusedSelfAttention(torch.autograd.Function):
    """Multi-head self-attention, QKV projection included, that exports as ONNX Runtime's
    ``com.microsoft.Attention``: one kernel instead of a dozen layout nodes per layer (Split, Squeeze,
    Transpose, Reshape), measured against them by ``benchmarks/runtime_latency.py``. PyTorch
    runs ``self_attention``."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor, heads: int) -> Tensor:  # weight: (D, 3D)
        b, t, dim = x.shape
        return self_attention(x.reshape(-1, dim), weight.t(), bias, t, heads, dim).reshape(b, t, dim)

    @staticmethod
    def symbolic(g, x, weight, bias, heads: int):
        return g.op("com.microsoft::Attention", x, weight, bias, num_heads_i=heads)


class StaticShapeEncoder(nn.Module):
    """``nn.TransformerEncoder`` (pre-norm layers) or ``AdaLNZeroEncoder`` for a known sequence length,
    its reshapes written with constant sizes. ``nn.MultiheadAttention`` traces each reshape through
    Shape/Gather/Concat nodes, which made up most of the step graph and, at one call per action, much of
    its time; here the batch is the only free size (-1), so it stays dynamic with a constant-shape
    Reshape per head split. ``fused``: the attention as ``FusedSelfAttention``."""

    def __init__(self, encoder: nn.TransformerEncoder | AdaLNZeroEncoder, seq_len: int,
                 fused: bool = False) -> None:
        super().__init__()
        self.adaln = isinstance(encoder, AdaLNZeroEncoder)
        if not self.adaln and (encoder.norm is not None
                               or not all(layer.norm_first for layer in encoder.layers)):
            raise NotImplementedError("the exporter supports the denoiser's pre-norm encoder without a final "
                                      "norm")
        self.layers, self.seq_len, self.fused = encoder.layers, seq_len, fused

    def attention(self, layer: nn.TransformerEncoderLayer, h: Tensor) -> Tensor:
        attn, t = layer.self_attn, self.seq_len
        heads, dim = attn.num_heads, attn.embed_dim
        if self.fused:
            out = FusedSelfAttention.apply(h.reshape(-1, t, dim), attn.in_proj_weight.t(), attn.in_proj_bias,
                                           heads)
            return attn.out_proj(out.reshape(-1, dim))
        return attn.out_proj(self_attention(h, attn.in_proj_weight, attn.in_proj_bias, t, heads, dim))

    def forward(self, x: Tensor, c: Tensor | None = None) -> Tensor:
        dim = self.layers[0].self_attn.embed_dim
        x = x.reshape(-1, dim)  # tokens as rows: the projections become single GEMMs
        if self.adaln:
            c = c.reshape(-1, dim)
        for layer in self.layers:
            if self.adaln:
                x = layer(x, c, attend=lambda h, layer=layer: self.attention(layer, h))
            else:
                x = x + self.attention(layer, layer.norm1(x))
                x = x + layer.linear2(layer.activation(layer.linear1(layer.norm2(x))))
        return x.reshape(-1, self.seq_len, dim)


class RollingStep(nn.Module):
    """One network evaluation and the scheduler's update on the window: what ``RollingDiffusionModel.sweep``
    does per step, with the step's time embedding and scales as inputs. It runs a copy of the denoiser
    whose encoder is a ``StaticShapeEncoder``: the same weights, fewer graph nodes."""

    def __init__(self, policy: RollingDiffusionPolicy, fused_attention: bool = False) -> None:
        super().__init__()
        self.denoiser, self.scheduler = copy.deepcopy(policy.model.denoiser), policy.model.scheduler
        c = policy.config
        self.denoiser.encoder = StaticShapeEncoder(self.denoiser.encoder, c.n_obs_steps + c.horizon,
                                                   fused=fused_attention)

    def forward(self, window: Tensor, cond: Tensor, time_emb: Tensor, x0_from_sample: Tensor,
                x0_from_output: Tensor, alpha_to: Tensor, prev_from_sample: Tensor, prev_from_output: Tensor,
                moving: Tensor) -> Tensor:
        out = self.denoiser(window, None, cond, time_emb)
        c = StepCoefficients(tau_from=time_emb, tau_to=time_emb, x0_from_sample=x0_from_sample,
                             x0_from_output=x0_from_output, alpha_to=alpha_to,
                             prev_from_sample=prev_from_sample,
                             prev_from_output=prev_from_output, moving=moving)
        return self.scheduler.step_with(out, c, window).prev_sample


def step_arrays(policy: RollingDiffusionPolicy, steps: list[StepCoefficients]) -> dict[str, np.ndarray]:
    """Per-step inputs of ``rolling_step.onnx``, stacked over the steps of one phase."""
    den = policy.model.denoiser
    with torch.no_grad():
        arrays = {"time_emb": np.stack([den.embed_time(c.tau_from[None].float()).numpy() for c in steps])}
    for name in COEFFICIENTS:
        arrays[name] = np.stack([getattr(c, name).cpu().numpy() for c in steps])
    arrays["tau_from"] = np.stack([c.tau_from.cpu().numpy() for c in steps])
    return arrays


def normalization_stats(pre, post, keys: list[str]) -> tuple[dict[str, np.ndarray], dict[str, str], float]:
    """The normaliser's statistics for ``keys`` and the action, their modes and its epsilon."""
    from lerobot.processor.normalize_processor import NormalizerProcessorStep, UnnormalizerProcessorStep

    norm = next(s for s in pre.steps if isinstance(s, NormalizerProcessorStep))
    unnorm = next(s for s in post.steps if isinstance(s, UnnormalizerProcessorStep))
    stats, modes = {}, {}
    for step, names in ((norm, keys), (unnorm, ["action"])):
        saved = step.state_dict()  # flat: "<feature>.<stat>" -> tensor
        for key in names:
            ft = step.features[key]
            mode = step.norm_map.get(ft.type, None)
            modes[key] = getattr(mode, "value", str(mode)) if mode is not None else "IDENTITY"
            for name, value in saved.items():
                if name.rpartition(".")[0] == key:
                    stats[name] = value.detach().cpu().numpy().astype(np.float32)
    return stats, modes, float(norm.eps)


def export(cfg: ExportConfig) -> Path:
    import onnx
    from lerobot.policies.factory import make_pre_post_processors

    if cfg.policy.path is None or cfg.output_dir is None:
        raise ValueError("Give the checkpoint and the destination: --policy.path=<dir or Hub id> "
                         "--output_dir=<dir>.")
    out = Path(cfg.output_dir)
    if out.exists() and not cfg.overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite=true to replace it.")
    policy = RollingDiffusionPolicy.from_pretrained(cfg.policy.path).to("cpu").eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(cfg.policy.path))
    c = policy.config
    keys = list(c.input_features)
    stats, modes, eps = normalization_stats(pre, post, keys)
    rename = next((dict(getattr(s, "rename_map", {})) for s in pre.steps if hasattr(s, "rename_map")), {})

    tmp = Path(tempfile.mkdtemp(prefix=".export_", dir=out.parent if out.parent.exists() else None))
    try:
        feature_dim = policy.model.obs_encoder.feature_dim
        example = {k: torch.zeros(1, *c.input_features[k].shape) for k in keys}
        with torch.enable_grad():  # the modules' plain ops (the fused inference op does not export)
            torch.onnx.export(FrameEncoder(policy, keys), tuple(example[k] for k in keys),
                              str(tmp / "encoder.onnx"),
                              input_names=keys, output_names=["features"], opset_version=cfg.opset,
                              dynamic_axes={**{k: {0: "batch"} for k in keys}, "features": {0: "batch"}},
                              dynamo=False)
            rolling = step_arrays(policy, policy.model.scheduler.rolling_steps)
            step0 = {k: torch.from_numpy(v[0]) for k, v in rolling.items() if k in STEP_INPUTS}
            window = torch.zeros(1, c.horizon, policy.action_dim)
            cond = torch.zeros(1, c.n_obs_steps, feature_dim)
            step_args = (window, cond, *(step0[k] for k in STEP_INPUTS[2:]))
            torch.onnx.export(RollingStep(policy, fused_attention=cfg.attention == "fused"), step_args,
                              str(tmp / "rolling_step.onnx"), input_names=list(STEP_INPUTS),
                              output_names=["window_out"],
                              opset_version=cfg.opset, dynamo=False,
                              dynamic_axes={"window": {0: "batch"}, "cond": {0: "batch"},
                                            "window_out": {0: "batch"}})
        for name in ("encoder.onnx", "rolling_step.onnx"):
            onnx.checker.check_model(onnx.load(str(tmp / name)), full_check=True)
        init = step_arrays(policy, policy.model.scheduler.init_steps)
        np.savez(tmp / "steps.npz", **{f"rolling.{k}": v for k, v in rolling.items()},
                 **{f"init.{k}": v for k, v in init.items()})
        np.savez(tmp / "normalization.npz", **stats)
        manifest = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "source": str(cfg.policy.path),
            "opset": cfg.opset, "horizon": c.horizon, "action_dim": policy.action_dim,
            "n_obs_steps": c.n_obs_steps, "num_inference_steps": c.num_inference_steps,
            "num_init_steps": c.num_init_steps, "feature_dim": feature_dim,
            "inputs": {k: {"type": c.input_features[k].type.value, "shape": list(c.input_features[k].shape)}
                       for k in keys},
            "normalization": {"modes": modes, "eps": eps}, "rename_map": rename,
            "on_nonfinite_observation": c.on_nonfinite_observation,
            "step_inputs": list(STEP_INPUTS), "attention": cfg.attention,
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2))
        gap = self_check(policy, pre, post, tmp)
        if not gap <= cfg.tolerance:
            raise RuntimeError(f"ONNX Runtime and PyTorch disagree by {gap:.2e} (relative) > "
                               f"{cfg.tolerance:g}: "
                               f"the export is not kept.")
        manifest["self_check_relative_gap"] = gap
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2))
        tmp.chmod(0o755)
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    logging.info(f"exported {cfg.policy.path} to {out} (self-check gap {gap:.1e})")
    return out


def parity_gap(policy: RollingDiffusionPolicy, pre, post, runner, observations: list[dict[str, np.ndarray]],
               seed: int = 0) -> float:
    """Largest |runtime - PyTorch| over consecutive calls fed the same raw observations and noise,
    relative to the actions' largest magnitude."""
    c = policy.config
    batch = next(iter(observations[0].values())).shape[0]
    rng = np.random.default_rng(seed)
    policy.reset()
    runner.reset()
    gaps, scale = [], 1e-8
    with torch.inference_mode():
        for i, obs in enumerate(observations):
            shape = (batch, c.horizon, policy.action_dim)
            noise = rng.standard_normal(shape).astype(np.float32) if i == 0 else None
            fresh = rng.standard_normal((batch, policy.action_dim)).astype(np.float32)
            normalised = pre({k: torch.from_numpy(v) for k, v in obs.items()})
            action = policy.select_action(normalised,
                                          noise=None if noise is None else torch.from_numpy(noise),
                                          fresh_noise=torch.from_numpy(fresh))
            want = post(action).numpy()
            got = runner.select_action(obs, noise=noise, fresh_noise=fresh)
            gaps.append(float(np.abs(got - want).max()))
            scale = max(scale, float(np.abs(want).max()))
    return max(gaps) / scale


def self_check(policy: RollingDiffusionPolicy, pre, post, folder: Path, calls: int = 12) -> float:
    from lerobot_rdp_runtime import load  # a dependency of this package

    runner = load(folder)
    g = np.random.default_rng(1)
    obs = [{k: random_raw(ft.shape, g, 2) for k,
            ft in policy.config.input_features.items()} for _ in range(calls)]
    return parity_gap(policy, pre, post, runner, obs)


def random_raw(shape, g: np.random.Generator, batch: int) -> np.ndarray:
    """A raw observation in a plausible range: images in [0, 1], states around the data's scale."""
    if len(shape) == 3:
        return g.random((batch, *shape), dtype=np.float32)
    return (g.random((batch, *shape), dtype=np.float32) * 500).astype(np.float32)


def main() -> None:
    import draccus

    logging.basicConfig(level=logging.INFO)
    out = export(draccus.parse(config_class=ExportConfig))
    print(f"Wrote {out}. Run it without PyTorch: pip install ./runtime, then "
          f"lerobot_rdp_runtime.load('{out}').")


if __name__ == "__main__":
    main()
