"""Transformer denoiser that takes one diffusion time per action token.

LeRobot's `DiffusionConditionalUnet1d` conditions on one scalar timestep per sample through global
FiLM, so it cannot express a window whose tokens sit at different noise levels. Here each action token
gets its own time embedding, and the observation frames enter as prefix tokens of the same sequence.
"""

from __future__ import annotations

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionSinusoidalPosEmb
from torch import Tensor, nn


class RollingTransformerDenoiser(nn.Module):
    """Maps a noisy window ``(B, W, A)``, its times ``(B, W)`` and observation features
    ``(B, n_obs, F)`` to the prediction target ``(B, W, A)``."""

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        n_obs_steps: int,
        horizon: int,
        dim_model: int = 128,
        n_heads: int = 4,
        n_layers: int = 4,
        dim_feedforward: int = 512,
        dropout: float = 0.0,
        activation: str = "gelu",
        time_embed_dim: int = 128,
        time_scale: float = 1000.0,
    ) -> None:
        super().__init__()
        self.time_scale = time_scale
        self.action_in = nn.Linear(action_dim, dim_model)
        self.cond_in = nn.Linear(cond_dim, dim_model)
        self.time_embed = nn.Sequential(
            DiffusionSinusoidalPosEmb(time_embed_dim),
            nn.Linear(time_embed_dim, dim_model * 2),
            nn.Mish(),
            nn.Linear(dim_model * 2, dim_model),
        )
        self.pos_embed = nn.Parameter(torch.randn(1, n_obs_steps + horizon, dim_model) * 0.02)
        layer = nn.TransformerEncoderLayer(
            dim_model, n_heads, dim_feedforward, dropout, activation=activation, batch_first=True,
            norm_first=True,
        )
        self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        self.norm_out = nn.LayerNorm(dim_model)
        self.head = nn.Linear(dim_model, action_dim)
        self.n_obs_steps = n_obs_steps

    def embed_time(self, tau: Tensor) -> Tensor:
        """Per-token time embedding ``(B, W, dim_model)``; fixed for a fixed schedule row, so the policy
        can cache it between calls."""
        return self.time_embed(tau * self.time_scale)

    def forward(self, sample: Tensor, tau: Tensor, cond: Tensor, time_emb: Tensor | None = None) -> Tensor:
        if time_emb is None:
            time_emb = self.embed_time(tau)
        tokens = self.action_in(sample) + time_emb
        x = torch.cat([self.cond_in(cond), tokens], dim=1) + self.pos_embed
        x = self.encoder(x) if self.training or torch.is_grad_enabled() else self.inference_layers(x)
        return self.head(self.norm_out(x[:, self.n_obs_steps :]))

    def train(self, mode: bool = True) -> RollingTransformerDenoiser:
        """For inference (``eval()``) the layers' linear weights are stored ``(in, out)``-contiguous, as
        transposed views: the same values, but at ~18 tokens MKL's GEMM runs up to twice as fast on that
        layout (benchmarks/profile_rdp.py). Training restores the default layout; saved weights are
        ordinary tensors either way (safetensors writes them contiguous)."""
        super().train(mode)
        with torch.inference_mode(False), torch.no_grad():  # real parameters, even under inference_mode
            for weight in self.layer_linear_weights():
                weight.data = weight.data.contiguous() if mode else weight.data.t().contiguous().t()
        return self

    def layer_linear_weights(self) -> list[nn.Parameter]:
        """The ``(out, in)`` weights of the transformer layers' projections (QKV, out, feed-forward)."""
        return [w for layer in self.encoder.layers
                for w in (layer.self_attn.in_proj_weight, layer.self_attn.out_proj.weight,
                          layer.linear1.weight, layer.linear2.weight)]

    def inference_layers(self, x: Tensor) -> Tensor:
        """``self.encoder(x)`` at inference, through each layer's fused op (see ``_fused_layer``)."""
        for layer in self.encoder.layers:
            x = _fused_layer(layer, x)
        return x


def _fused_layer(layer: nn.TransformerEncoderLayer, x: Tensor) -> Tensor:
    """The op ``nn.TransformerEncoderLayer`` itself dispatches to at inference (its "fast path"),
    called without the ~20 Python checks in front of it: skipping them takes 15-22% off a keypoints
    ``select_action`` on the 2-core VM (benchmarks/profile_rdp.py). The checks hold by construction
    here: eval mode, no grad, no mask, batch-first, one packed QKV projection; the activation and the
    norm placement are read from the layer, as its own fast path does."""
    attn = layer.self_attn
    return torch._transformer_encoder_layer_fwd(
        x, attn.embed_dim, attn.num_heads, attn.in_proj_weight, attn.in_proj_bias,
        attn.out_proj.weight, attn.out_proj.bias, layer.activation_relu_or_gelu == 2, layer.norm_first,
        layer.norm1.eps,
        layer.norm1.weight, layer.norm1.bias, layer.norm2.weight, layer.norm2.bias,
        layer.linear1.weight, layer.linear1.bias, layer.linear2.weight, layer.linear2.bias, None, None,
    )
