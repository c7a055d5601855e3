"""Masked block-sparse attention: the exact reference every other backend is checked against.

Every query block scores all keys and drops those outside its selected blocks before one softmax.
The work is O(Tq x Tk) whatever the sparsity; only memory is bounded, by a `lax.map` over chunks of
query blocks (O(T x block) per step).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxsparse.kernels.common import (
    DEFAULT_CHUNK_BYTES,
    accumulation_dtype,
    balanced_chunks,
    check_mask,
    check_qkv,
    check_sinks,
    chunked_rows,
    finite,
    heads_major,
    matmul_precision,
    safe_divide,
    unchunk_rows,
)
from jaxsparse.kernels.mask import BlockMask


@functools.partial(jax.jit, static_argnames=("scale", "chunk_bytes"))
def masked_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    mask: BlockMask,
    sink_k: jax.Array | None = None,
    sink_v: jax.Array | None = None,
    *,
    scale: float | None = None,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
) -> jax.Array:
    """Block-sparse attention of q `[B, Tq, H, D]` over k, v `[B, Tk, H, D]` -> `[B, Tq, H, D]`.

    Query block i sees the keys of its selected blocks (`mask.selected[b, h, i]`) plus all sink keys
    `sink_k`/`sink_v` `[B, Ts, H, D]` (if given), in one softmax scaled by `scale` (1/sqrt(D)).
    """
    where = "masked_attention"
    check_qkv(q, k, v, where)
    check_sinks(q, sink_k, sink_v, where)
    check_mask(mask, q, k, where)
    batch, q_len, heads, head_dim = q.shape
    k_len = k.shape[1]
    scale = 1 / math.sqrt(head_dim) if scale is None else scale
    acc = accumulation_dtype(q.dtype)
    precision = matmul_precision()
    block_q, block_k = mask.block_q, mask.block_k
    num_q_blocks = mask.num_q_blocks
    sink_len = 0 if sink_k is None else sink_k.shape[1]

    bytes_per_q_block = batch * heads * block_q * (k_len + sink_len) * jnp.dtype(acc).itemsize * 3
    num_chunks, blocks_per_chunk = balanced_chunks(num_q_blocks, chunk_bytes // bytes_per_q_block)
    rows = blocks_per_chunk * block_q

    q_chunks = chunked_rows(q, num_chunks, rows)  # [n, B, H, rows, D]
    q_block_pad = num_chunks * blocks_per_chunk - num_q_blocks  # padded rows select nothing
    selected = jnp.pad(mask.selected, ((0, 0), (0, 0), (0, q_block_pad), (0, 0)))
    selected = selected.reshape(batch, heads, num_chunks, blocks_per_chunk, -1).transpose(2, 0, 1, 3, 4)
    keys, values = (heads_major(x, k_len).astype(acc) for x in (k, v))  # [B, H, Tk, D]
    key_block = jnp.asarray(np.arange(k_len) // block_k)
    if sink_len:
        sink_keys, sink_values = (heads_major(x, sink_len).astype(acc) for x in (sink_k, sink_v))

    def chunk(args):
        q_chunk, selected_chunk = args  # [B, H, rows, D], [B, H, blocks_per_chunk, nK]
        q_chunk = q_chunk.astype(acc)
        logits = jnp.einsum("bhqd,bhkd->bhqk", q_chunk, keys, precision=precision) * scale
        visible = jnp.take(selected_chunk, key_block, axis=-1)  # [B, H, blocks_per_chunk, Tk]
        logits = logits.reshape(batch, heads, blocks_per_chunk, block_q, k_len)
        logits = jnp.where(visible[:, :, :, None, :], logits, -jnp.inf).reshape(batch, heads, rows, k_len)
        m = jnp.max(logits, axis=-1)
        if sink_len:
            sink_logits = jnp.einsum("bhqd,bhkd->bhqk", q_chunk, sink_keys, precision=precision) * scale
            m = jnp.maximum(m, jnp.max(sink_logits, axis=-1))
        m = finite(m)
        p = jnp.exp(logits - m[..., None])
        denom = p.sum(-1)
        out = jnp.einsum("bhqk,bhkd->bhqd", p, values, precision=precision)
        if sink_len:
            p_sink = jnp.exp(sink_logits - m[..., None])
            denom = denom + p_sink.sum(-1)
            out = out + jnp.einsum("bhqk,bhkd->bhqd", p_sink, sink_values, precision=precision)
        return safe_divide(out, denom).astype(q.dtype)

    return unchunk_rows(jax.lax.map(chunk, (q_chunks, selected)), q_len)
