"""Mask quality of a selector on one layer: recall of the true attention mass and output error vs dense.

Recall is the fraction of each query's full-softmax mass (over all T keys) that falls on the keys the
sparse layer computes, averaged over the queries the mask covers: the patch queries with
`dense_specials` (special keys always count as computed) and `reference_quirk` (special keys count
only where the reference's kernel mask covers them), every query with `no_special`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxsparse.analysis.mass import DEFAULT_CHUNK, patch_sequences, pooled_mass
from jaxsparse.attention import SparseConfig, TokenLayout, global_attention, hilbert_tokens, predict_mask
from jaxsparse.kernels import dense_attention
from jaxsparse.kernels.mask import append_key_blocks


def _chunk_for(config: SparseConfig, chunk: int) -> int:
    """The largest multiple of block_q not above `chunk` (at least one block)."""
    return max(chunk // config.block_q, 1) * config.block_q


def _weighted_rows(per_row: jax.Array, q_len: int, block_q: int) -> jax.Array:
    """Mean over queries of a per-query-block quantity `[B, H, nQ]` (blocks weighted by valid rows)."""
    valid = np.minimum(block_q, q_len - block_q * np.arange(per_row.shape[-1])).astype(np.float64)
    return jnp.einsum("bhq,q->bh", per_row, jnp.asarray(valid / q_len, per_row.dtype))


def mask_recall(q: jax.Array, k: jax.Array, layout: TokenLayout, config: SparseConfig, *,
                chunk: int = DEFAULT_CHUNK, mass: jax.Array | None = None, projection: dict | None = None
                ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(recall `[B, H]`, block_sparsity `[]`, the block map `[B, H, nQ, nK]`) of the mask `config`
    predicts on q/k `[B, T, H, D]` (model order; the map is over the blocked sequence).

    mass: an already computed `block_attention_mass` with this config's blocks and Hilbert setting
    (reused for `dense_specials`). projection: the layer's learned block-score projection, for a config
    with `projections=True`.
    """
    chunk = _chunk_for(config, chunk)
    blocks = {"block_q": config.block_q, "block_k": config.block_k, "chunk": chunk}
    if config.specials == "no_special":
        if config.hilbert:
            order = hilbert_tokens(layout)
            q, k = q[:, order], k[:, order]
        mask = predict_mask(q, k, config, projection)
        full = pooled_mass(q, k, **blocks)
        recall = _weighted_rows(jnp.sum(full * mask.selected, -1), q.shape[1], config.block_q)
        return recall, mask.block_sparsity(full.dtype), mask.selected
    _, q_patch, k_special, k_patch = patch_sequences(q, k, layout, config.hilbert)
    mask = predict_mask(q_patch, k_patch, config, projection)
    if config.specials == "reference_quirk" and layout.special_tokens:
        kernel = append_key_blocks(mask, k_patch.shape[1] + k_special.shape[1])
        kernel_mass = pooled_mass(q_patch, jnp.concatenate([k_patch, k_special], 1), **blocks)
        per_row = jnp.sum(kernel_mass * kernel.selected, -1)
    else:
        if mass is None:
            extra = (k_special,) if layout.special_tokens else ()
            mass = pooled_mass(q_patch, k_patch, extra, **blocks)
        special = mass[..., -1] if layout.special_tokens else 0
        per_row = jnp.sum(mass[..., : mask.num_k_blocks] * mask.selected, -1) + special
    recall = _weighted_rows(per_row, q_patch.shape[1], config.block_q)
    return recall, mask.block_sparsity(per_row.dtype), mask.selected


def output_error(q: jax.Array, k: jax.Array, v: jax.Array, layout: TokenLayout, config: SparseConfig,
                 dense: jax.Array | None = None, projection: dict | None = None) -> jax.Array:
    """Relative L2 error `[B, H]` of the sparse layer's attention output vs dense (over tokens and channels).

    dense: the dense attention output of q/k/v, if already computed.
    """
    acc = jnp.promote_types(q.dtype, jnp.float32)
    sparse, _ = global_attention(q, k, v, layout, config, projection)
    dense = dense_attention(q, k, v) if dense is None else dense
    diff = jnp.sum(jnp.square((sparse - dense).astype(acc)), axis=(1, 3))
    return jnp.sqrt(diff / jnp.maximum(jnp.sum(jnp.square(dense.astype(acc)), axis=(1, 3)), jnp.finfo(acc).tiny))


def mask_quality(q: jax.Array, k: jax.Array, v: jax.Array, layout: TokenLayout, config: SparseConfig, *,
                 chunk: int = DEFAULT_CHUNK, mass: jax.Array | None = None, dense: jax.Array | None = None,
                 projection: dict | None = None) -> dict[str, jax.Array]:
    """`recall` `[B, H]`, `output_rel_l2` `[B, H]`, `block_sparsity` `[]` and `mask` (the block map) of
    `config` on one layer (`mass` / `dense`: already computed block mass / dense output, reused;
    `projection`: the layer's learned block-score projection, for a config with `projections=True`)."""
    recall, sparsity, selected = mask_recall(q, k, layout, config, chunk=chunk, mass=mass, projection=projection)
    return {"recall": recall, "output_rel_l2": output_error(q, k, v, layout, config, dense, projection),
            "block_sparsity": sparsity, "mask": selected}
