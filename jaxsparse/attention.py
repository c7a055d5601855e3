"""Global and frame attention as the models call it.

This is the only module that knows the token layout of a global-attention call
(frames x [special tokens, patch tokens]) and the sparsity policy (`SparseConfig`).
Models call `global_attention` / `frame_attention`; they never call kernels directly.

Layouts: q, k, v are `[batch, tokens, heads, head_dim]` (the `jax.nn.dot_product_attention`
layout); tokens of a global call are in model order, frame-major, each frame being
`[special tokens | patch tokens]`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class TokenLayout:
    """Token layout of one global-attention sequence: `frames x (special + patch)` tokens."""

    frames: int
    special: int
    patch: int

    @property
    def tokens(self) -> int:
        return self.frames * (self.special + self.patch)


@dataclasses.dataclass(frozen=True)
class SparseConfig:
    """Sparsity policy of the global attention layers.

    sparsity: rho, fraction of patch key blocks dropped per query block (0 = none).
    cdf_threshold: tau, keep the largest prefix of score-sorted blocks whose mass is <= tau.
    layers: indices of the global layers that are sparse; None means all of them.
    """

    sparsity: float = 0.0
    cdf_threshold: float | None = None
    block_q: int = 128
    block_k: int = 64
    pooling: str = "avg"
    backend: str = "auto"
    layers: tuple[int, ...] | None = None

    @property
    def is_dense(self) -> bool:
        return self.sparsity == 0.0 and self.cdf_threshold is None

    def layer_is_sparse(self, index: int) -> bool:
        if self.is_dense:
            return False
        return self.layers is None or index in self.layers


def empty_stats(dtype=jnp.float32) -> dict[str, jax.Array]:
    return {"block_sparsity": jnp.zeros((), dtype), "skipped_fraction": jnp.zeros((), dtype)}


def frame_attention(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    """Dense attention within each sequence of the batch, `[B, T, H, D]` -> `[B, T, H, D]`."""
    return jax.nn.dot_product_attention(q, k, v)


def global_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    layout: TokenLayout,
    config: SparseConfig | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Attention over all frames of a sequence. Returns the output and per-call stats."""
    out = jax.nn.dot_product_attention(q, k, v)
    return out, empty_stats()
