"""Ray patch features and the ray-conditioned class token (RayViT, Sec. "Gated Cross-attention Module").

A learnable query token cross-attends to the patch-aligned ray features through two gated
cross-attention blocks. The gate is Qwen's gated attention at position G1 (Qiu et al. 2025): an
elementwise sigmoid of a linear map of the normed query stream, multiplied into the attention output
before the output projection, so ``gate -> 0`` switches the ray conditioning off.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class RayPatchMLP(nn.Module):
    """Patch-pooled Plücker rays ``(..., 6)`` -> ray features ``(..., dim)``: Linear, GELU, Linear.

    6 -> 384 -> 384 is 150,528 parameters (the paper's 0.15M).
    """

    def __init__(self, dim: int, in_dim: int = 6) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(dim, dim)

    def forward(self, rays: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(rays)))


class GatedCrossAttention(nn.Module):
    """Multi-head cross-attention from queries to keys/values with an elementwise sigmoid output gate."""

    def __init__(self, dim: int, num_heads: int, bias: bool = True) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.q = nn.Linear(dim, dim, bias=bias)
        self.k = nn.Linear(dim, dim, bias=bias)
        self.v = nn.Linear(dim, dim, bias=bias)
        self.gate = nn.Linear(dim, dim, bias=bias)
        self.proj = nn.Linear(dim, dim, bias=bias)

    def forward(self, query: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``query`` (B, Q, D) normed query stream, ``context`` (B, N, D) normed ray features."""
        B, Q, D = query.shape
        h = self.num_heads

        def heads(x: torch.Tensor) -> torch.Tensor:
            return x.view(B, -1, h, D // h).transpose(1, 2)

        out = F.scaled_dot_product_attention(heads(self.q(query)), heads(self.k(context)), heads(self.v(context)))
        out = out.transpose(1, 2).reshape(B, Q, D)
        # G1: Y' = Y * sigmoid(X W_theta), X the (normed) query-side hidden state, before W_o.
        out = out * torch.sigmoid(self.gate(query))
        return self.proj(out)


class GatedCrossAttentionBlock(nn.Module):
    """Pre-norm block: ``x += gated_xattn(norm(x), norm(ctx)); x += mlp(norm(x))``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, bias: bool = True) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_ctx = nn.LayerNorm(dim)
        self.attn = GatedCrossAttention(dim, num_heads, bias)
        self.norm_mlp = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden, bias=bias), nn.GELU(), nn.Linear(hidden, dim, bias=bias))

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm_q(x), self.norm_ctx(context))
        return x + self.mlp(self.norm_mlp(x))


class RayClassToken(nn.Module):
    """Learnable query token -> ray-conditioned class token ``(B, D)`` from ray features ``(B, N, D)``.

    Two blocks at dim 384, 4 heads, MLP ratio 4 plus the query are 3,846,528 parameters (the paper's 3.85M).
    """

    def __init__(self, dim: int, num_heads: int = 4, num_blocks: int = 2, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.query = nn.Parameter(torch.zeros(1, 1, dim))
        nn.init.trunc_normal_(self.query, std=0.02)
        self.blocks = nn.ModuleList(GatedCrossAttentionBlock(dim, num_heads, mlp_ratio) for _ in range(num_blocks))

    def forward(self, ray_features: torch.Tensor) -> torch.Tensor:
        x = self.query.expand(ray_features.shape[0], -1, -1)
        for block in self.blocks:
            x = block(x, ray_features)
        return x[:, 0]
