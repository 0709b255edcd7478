"""Transformer denoiser that takes one diffusion time per action token.

LeRobot's `DiffusionConditionalUnet1d` conditions on one scalar timestep per sample through global
FiLM, so it cannot express a window whose tokens sit at different noise levels. Here each action token
gets its own time embedding, and the observation frames enter as prefix tokens of the same sequence
(with ``global_cond``, also added, projected, to every action token's input). With
``adaln_zero``, the time and the observation also scale and shift every layer's norms and gate its
residual branches (DiT's adaLN-Zero, the transformer form of Diffusion Policy's FiLM).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.diffusion.modeling_diffusion import DiffusionSinusoidalPosEmb
from torch import Tensor, nn

from .inference_speedups import adaln_zero_layers, encoder_layers, set_linear_layout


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
        adaln_zero: bool = False,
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
        # adaLN-Zero's conditioning: all frames, projected, for every token, plus an action token's time.
        self.adaln_cond_in = nn.Linear(n_obs_steps * cond_dim, dim_model) if adaln_zero else None
        if adaln_zero:
            self.encoder = AdaLNZeroEncoder(dim_model, n_heads, dim_feedforward, dropout, activation,
                                            n_layers)
        else:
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
        c = None
        if self.adaln_cond_in is not None:
            frames = self.adaln_cond_in(cond.flatten(1)).unsqueeze(1)  # (B, 1, D)
            # repeat, not expand: a constant Tile in the exported graph, where expand traces its shape
            c = torch.cat([frames.repeat(1, self.n_obs_steps, 1), frames + time_emb], dim=1)
        if self.training or torch.is_grad_enabled():
            x = self.encoder(x) if c is None else self.encoder(x, c)
        else:
            x = self.inference_layers(x, c)
        return self.head(self.norm_out(x[:, self.n_obs_steps :]))

    def train(self, mode: bool = True) -> RollingTransformerDenoiser:
        """Inference (``eval()``) stores the layers' linear weights in the layout their GEMMs run fastest
        on; training restores the default (see ``inference_speedups``)."""
        super().train(mode)
        set_linear_layout(self.layer_linear_weights(), inference=not mode)
        return self

    def inference_layers(self, x: Tensor, c: Tensor | None = None) -> Tensor:
        """``self.encoder(x)`` (adaLN-Zero's: ``self.encoder(x, c)``) at inference, with fewer ops
        (``inference_speedups.encoder_layers``, ``adaln_zero_layers``)."""
        return encoder_layers(self.encoder, x) if c is None else adaln_zero_layers(self.encoder, x, c)

    def layer_linear_weights(self) -> list[nn.Parameter]:
        """The ``(out, in)`` weights of the transformer layers' projections (QKV, out, feed-forward)."""
        return [w for layer in self.encoder.layers
                for w in (layer.self_attn.in_proj_weight, layer.self_attn.out_proj.weight,
                          layer.linear1.weight, layer.linear2.weight)]


class AdaLNZeroLayer(nn.Module):
    """A pre-norm transformer layer whose norms each token's conditioning vector scales and shifts, and
    whose residual branches it gates. The modulation starts at zero, so the layer starts as the identity
    (Peebles and Xie's adaLN-Zero). Its attention and feed-forward modules are named as in
    ``nn.TransformerEncoderLayer``, so ``layer_linear_weights`` finds them."""

    def __init__(self, dim: int, heads: int, dim_feedforward: int, dropout: float, activation: str) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.linear1, self.linear2 = nn.Linear(dim, dim_feedforward), nn.Linear(dim_feedforward, dim)
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.dropout = nn.Dropout(dropout)
        self.activation = {"gelu": F.gelu, "relu": F.relu}[activation]
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x: Tensor, c: Tensor, attend: Callable[[Tensor], Tensor] | None = None) -> Tensor:
        """``attend``: the self-attention of the normed tokens, ``self_attn`` by default; the exporter
        passes its constant-shape one and runs the layer on tokens as rows."""
        m, dim = self.modulation(c), self.linear1.in_features  # a constant, not a traced size
        if torch.jit.is_tracing():  # sliced at constants: chunk traces its sizes through Shape nodes
            shift1, scale1, gate1, shift2, scale2, gate2 = (m[..., i * dim:(i + 1) * dim] for i in range(6))
        else:  # chunk's backward writes one gradient; six slices' would each zero-fill all of m's
            shift1, scale1, gate1, shift2, scale2, gate2 = m.chunk(6, dim=-1)
        h = self.norm1(x) * (1 + scale1) + shift1
        x = x + gate1 * self.dropout(attend(h) if attend else self.self_attn(h, h, h, need_weights=False)[0])
        h = self.norm2(x) * (1 + scale2) + shift2
        return x + gate2 * self.dropout(self.linear2(self.dropout(self.activation(self.linear1(h)))))


class AdaLNZeroEncoder(nn.Module):
    """``n_layers`` ``AdaLNZeroLayer``s sharing one conditioning ``(B, T, D)``."""

    def __init__(self, dim: int, heads: int, dim_feedforward: int, dropout: float, activation: str,
                 n_layers: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(AdaLNZeroLayer(dim, heads, dim_feedforward, dropout, activation)
                                    for _ in range(n_layers))

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        for layer in self.layers:
            x = layer(x, c)
        return x
