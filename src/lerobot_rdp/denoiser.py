"""Transformer denoiser that takes one diffusion time per action token.

LeRobot's `DiffusionConditionalUnet1d` conditions on one scalar timestep per sample through global
FiLM, so it cannot express a window whose tokens sit at different noise levels. Here each action token
gets its own time embedding, and the observation frames enter as prefix tokens of the same sequence
(with ``global_cond``, also added, projected, to every action token's input).
"""

from __future__ import annotations

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionSinusoidalPosEmb
from torch import Tensor, nn

from .inference_speedups import encoder_layers, set_linear_layout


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
        global_cond: bool = False,
    ) -> None:
        super().__init__()
        self.time_scale = time_scale
        self.action_in = nn.Linear(action_dim, dim_model)
        self.cond_in = nn.Linear(cond_dim, dim_model)
        # Every action token also gets all frames at once: Diffusion Policy's global conditioning
        # vector, as a shift of the token's input (its FiLM also scales).
        self.global_cond_in = nn.Linear(n_obs_steps * cond_dim, dim_model) if global_cond else None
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
        if self.global_cond_in is not None:
            tokens = tokens + self.global_cond_in(cond.flatten(1)).unsqueeze(1)
        x = torch.cat([self.cond_in(cond), tokens], dim=1) + self.pos_embed
        x = self.encoder(x) if self.training or torch.is_grad_enabled() else self.inference_layers(x)
        return self.head(self.norm_out(x[:, self.n_obs_steps :]))

    def train(self, mode: bool = True) -> RollingTransformerDenoiser:
        """Inference (``eval()``) stores the layers' linear weights in the layout their GEMMs run fastest
        on; training restores the default (see ``inference_speedups``)."""
        super().train(mode)
        set_linear_layout(self.layer_linear_weights(), inference=not mode)
        return self

    def inference_layers(self, x: Tensor) -> Tensor:
        """``self.encoder(x)`` at inference, fused where it can be (``inference_speedups.encoder_layers``)."""
        return encoder_layers(self.encoder, x)

    def layer_linear_weights(self) -> list[nn.Parameter]:
        """The ``(out, in)`` weights of the transformer layers' projections (QKV, out, feed-forward)."""
        return [w for layer in self.encoder.layers
                for w in (layer.self_attn.in_proj_weight, layer.self_attn.out_proj.weight,
                          layer.linear1.weight, layer.linear2.weight)]
