"""Inference-only speed-ups, each with the plain PyTorch path as its fallback.

None changes a value the network computes (tests check each against the plain path); what each buys on
the 2-core CPU is measured by ``benchmarks/profile_rdp.py`` and listed in ``docs/design_notes.md``.

* ``encoder_layers``: each transformer layer through the op ``nn.TransformerEncoderLayer`` itself
  dispatches to at inference (its "fast path"), without the Python checks in front of it. Where that
  private op is missing or cannot run (a torch without it, another device, autocast), the public
  ``nn.TransformerEncoder`` runs instead.
* ``adaln_zero_layers``: ``AdaLNZeroEncoder``'s layers with every layer's modulation from one GEMM (its
  scales' ``1 +`` folded into a cached bias), the modulated norms and gated residuals as fused
  multiply-adds, and the attention as ``scaled_dot_product_attention`` on the packed QKV projection,
  without ``nn.MultiheadAttention``'s checks. Public ops only, so it needs no fallback.
* ``set_linear_layout``: the layers' linear weights stored ``(in, out)``-contiguous for inference, as
  transposed views of the same values (MKL's GEMM is faster on that layout at ~18 tokens).
* ``set_conv_layout``: the ResNet's convolutions in channels-last memory format for inference (oneDNN).

Training always runs the plain modules in the default layouts, so saved weights are ordinary tensors.
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from .torch_compat import weights_version

FUSED_DEVICES = ("cpu", "cuda")
_fused_failed = False  # set once the op raised: later calls go the public way without retrying


def fused_layers_usable(x: Tensor) -> bool:
    """Whether the fused op can run on ``x`` here (it exists, on this device, outside autocast)."""
    return (not _fused_failed and hasattr(torch, "_transformer_encoder_layer_fwd")
            and x.device.type in FUSED_DEVICES and not torch.is_autocast_enabled(x.device.type))


def encoder_layers(encoder: nn.TransformerEncoder, x: Tensor) -> Tensor:
    """``encoder(x)`` for inference (eval mode, no grad, no mask, batch first), fused where it can be."""
    global _fused_failed
    if not fused_layers_usable(x):
        return encoder(x)
    out = x
    try:
        for layer in encoder.layers:
            out = _fused_layer(layer, out)
        return out
    except (RuntimeError, NotImplementedError) as e:  # an op this torch build cannot run here
        _fused_failed = True
        warnings.warn(f"fused transformer op unavailable ({e}); using nn.TransformerEncoder", stacklevel=2)
        return encoder(x)


def _fused_layer(layer: nn.TransformerEncoderLayer, x: Tensor) -> Tensor:
    """What ``nn.TransformerEncoderLayer``'s fast path calls. Its checks hold by construction here: eval
    mode, no grad, no mask, batch-first, one packed QKV projection; the activation and the norm placement
    are read from the layer, as its own fast path does."""
    attn = layer.self_attn
    return torch._transformer_encoder_layer_fwd(
        x, attn.embed_dim, attn.num_heads, attn.in_proj_weight, attn.in_proj_bias,
        attn.out_proj.weight, attn.out_proj.bias, layer.activation_relu_or_gelu == 2, layer.norm_first,
        layer.norm1.eps,
        layer.norm1.weight, layer.norm1.bias, layer.norm2.weight, layer.norm2.bias,
        layer.linear1.weight, layer.linear1.bias, layer.linear2.weight, layer.linear2.bias, None, None,
    )


def adaln_zero_layers(encoder: nn.Module, x: Tensor, c: Tensor) -> Tensor:
    """``AdaLNZeroEncoder(x, c)`` for inference (eval mode, no grad): the same values, fewer ops."""
    weight, bias = _stacked_modulation(encoder)
    dim = x.shape[-1]
    m = F.linear(F.silu(c), weight, bias).chunk(6 * len(encoder.layers), dim=-1)
    for i, layer in enumerate(encoder.layers):
        shift1, scale1, gate1, shift2, scale2, gate2 = m[6 * i:6 * i + 6]
        h = torch.addcmul(shift1, F.layer_norm(x, (dim,), eps=layer.norm1.eps), scale1)
        x = torch.addcmul(x, gate1, _self_attention(layer.self_attn, h))
        h = torch.addcmul(shift2, F.layer_norm(x, (dim,), eps=layer.norm2.eps), scale2)
        x = torch.addcmul(x, gate2, layer.linear2(layer.activation(layer.linear1(h))))
    return x


def _self_attention(attn: nn.MultiheadAttention, h: Tensor) -> Tensor:
    """``attn(h, h, h)[0]`` for a batch-first, unmasked self-attention in eval mode."""
    b, t, dim = h.shape
    heads = attn.num_heads
    qkv = F.linear(h, attn.in_proj_weight, attn.in_proj_bias).view(b, t, 3, heads, dim // heads)
    q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, heads, T, head_dim)
    out = F.scaled_dot_product_attention(q, k, v)
    return attn.out_proj(out.transpose(1, 2).reshape(b, t, dim))


def _stacked_modulation(encoder: nn.Module) -> tuple[Tensor, Tensor]:
    """All layers' modulation projections as one ``(in, out)``-contiguous weight and one bias whose
    scale entries carry the ``1 +``; cached until any of those weights changes."""
    linears = [layer.modulation[1] for layer in encoder.layers]
    key = weights_version(p for linear in linears for p in (linear.weight, linear.bias))
    cached = getattr(encoder, "_stacked_modulation", None)
    if key is not None and cached is not None and cached[0] == key:
        return cached[1], cached[2]
    dim = linears[0].in_features
    one = torch.zeros(6, dim, dtype=linears[0].bias.dtype, device=linears[0].bias.device)
    one[[1, 4]] = 1.0  # scale1, scale2 in each layer's (shift1, scale1, gate1, shift2, scale2, gate2)
    weight = torch.cat([linear.weight for linear in linears]).t().contiguous().t()
    bias = torch.cat([linear.bias + one.flatten() for linear in linears])
    if key is not None:
        encoder._stacked_modulation = (key, weight, bias)
    return weight, bias


def set_linear_layout(weights: list[nn.Parameter], inference: bool) -> None:
    """``(in, out)``-contiguous storage for inference, the default ``(out, in)`` for training."""
    with torch.inference_mode(False), torch.no_grad():  # real parameters, even under inference_mode
        for weight in weights:
            weight.data = weight.data.t().contiguous().t() if inference else weight.data.contiguous()


def set_conv_layout(module: nn.Module, inference: bool) -> None:
    """Channels-last convolutions for inference, the default layout for training."""
    with torch.inference_mode(False):  # real parameters, even if eval() is called under inference_mode
        module.to(memory_format=torch.channels_last if inference else torch.contiguous_format)
