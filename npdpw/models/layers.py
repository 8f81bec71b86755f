"""The networks' building blocks, shared by the PNP, the supervised model and the shape encoder."""

from __future__ import annotations

import jax
from flax import nnx


class MLP(nnx.Module):
    """Linear layers with GELU between them (none after the last): [..., sizes[0]] -> [..., sizes[-1]]."""

    def __init__(self, sizes: list[int], *, rngs: nnx.Rngs):
        self.layers = nnx.List([nnx.Linear(i, o, rngs=rngs) for i, o in zip(sizes[:-1], sizes[1:])])

    def __call__(self, x: jax.Array) -> jax.Array:
        for i, layer in enumerate(self.layers):
            x = layer(jax.nn.gelu(x) if i else x)
        return x


class AttentionBlock(nnx.Module):
    """Pre-norm transformer block with masked multi-head self-attention: [B, T, H] -> [B, T, H]."""

    def __init__(self, width: int, heads: int, *, rngs: nnx.Rngs):
        self.norm_attention = nnx.LayerNorm(width, rngs=rngs)
        self.attention = nnx.MultiHeadAttention(heads, width, decode=False, keep_rngs=False, rngs=rngs)
        self.norm_mlp = nnx.LayerNorm(width, rngs=rngs)
        self.mlp = MLP([width, 2 * width, width], rngs=rngs)

    def __call__(self, h: jax.Array, mask: jax.Array) -> jax.Array:
        """h [B, T, H], mask [B, T] bool: padded keys get exactly zero attention weight."""
        h = h + self.attention(self.norm_attention(h), mask=mask[..., None, None, :])
        return h + self.mlp(self.norm_mlp(h))
