"""Gather block-sparse attention: the fast path for CPUs (and any XLA backend).

Per chunk of query blocks, the selected K/V blocks are gathered from the compact index list of the
mask and attended with an online softmax, a step of `blocks_per_step` key blocks at a time. The
number of steps of a chunk follows the largest count in that chunk (a data-dependent trip count),
so shapes stay static under jit while a selected block is never dropped, whatever the CDF rule
selects; work is proportional to the selected blocks, not to the static cap.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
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

# Keys per online-softmax step when `blocks_per_step` is not given: large enough for efficient
# matmuls, small enough that a ratio-rule mask at 100k tokens still takes few steps.
DEFAULT_KEYS_PER_STEP = 512


@functools.partial(jax.jit, static_argnames=("scale", "blocks_per_step", "chunk_bytes"))
def gather_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    mask: BlockMask,
    sink_k: jax.Array | None = None,
    sink_v: jax.Array | None = None,
    *,
    scale: float | None = None,
    blocks_per_step: int | None = None,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
) -> jax.Array:
    """Block-sparse attention of q `[B, Tq, H, D]` over k, v `[B, Tk, H, D]` -> `[B, Tq, H, D]`.

    Same semantics as `masked_attention` (selected blocks of `mask` plus all sink keys `[B, Ts, H, D]`
    in one softmax), computed only on the selected blocks.
    """
    where = "gather_attention"
    check_qkv(q, k, v, where)
    check_sinks(q, sink_k, sink_v, where)
    check_mask(mask, q, k, where)
    if blocks_per_step is not None and (not isinstance(blocks_per_step, int) or blocks_per_step <= 0):
        raise ValueError(f"{where}: blocks_per_step must be a positive int, got {blocks_per_step!r}")
    batch, q_len, heads, head_dim = q.shape
    k_len = k.shape[1]
    scale = 1 / math.sqrt(head_dim) if scale is None else scale
    acc = accumulation_dtype(q.dtype)
    precision = matmul_precision()
    block_q, block_k = mask.block_q, mask.block_k
    num_q_blocks, num_k_blocks, cap = mask.num_q_blocks, mask.num_k_blocks, mask.cap
    sink_len = 0 if sink_k is None else sink_k.shape[1]

    # Steps of equal size that tile the cap (no wasted slots for a ratio-rule mask).
    max_steps, step = balanced_chunks(cap, blocks_per_step or max(1, DEFAULT_KEYS_PER_STEP // block_k))
    # Counts are known statically for the ratio rule alone (min_count == cap): no dynamic loop then,
    # and no slot to mask when the steps tile the cap exactly.
    static_steps = max_steps if mask.min_count >= cap else None
    all_slots_valid = static_steps is not None and max_steps * step == cap
    step_keys = step * block_k
    acc_bytes, in_bytes = jnp.dtype(acc).itemsize, jnp.dtype(q.dtype).itemsize
    bytes_per_q_block = batch * heads * (
        block_q * (step_keys + sink_len) * acc_bytes * 3 + 2 * step_keys * head_dim * in_bytes
    )
    num_chunks, blocks_per_chunk = balanced_chunks(num_q_blocks, chunk_bytes // bytes_per_q_block)
    padded_q_blocks = num_chunks * blocks_per_chunk

    q_chunks = chunked_rows(q, num_chunks, blocks_per_chunk * block_q)
    q_chunks = q_chunks.reshape(num_chunks, batch, heads, blocks_per_chunk, block_q, head_dim)
    # Pad the slot axis to whole steps (repeating the last index) and the query blocks to whole chunks
    # (count 0: those rows see nothing and are cut off at the end).
    indices = jnp.pad(mask.indices, ((0, 0), (0, 0), (0, 0), (0, max_steps * step - cap)), mode="edge")
    q_block_pad = ((0, 0), (0, 0), (0, padded_q_blocks - num_q_blocks))
    indices = jnp.pad(indices, q_block_pad + ((0, 0),))
    counts = jnp.pad(mask.counts, q_block_pad)
    # Offsets into the flattened [B * H * nK] block axis, so the gather needs no batch dimensions.
    row_offset = (jnp.arange(batch * heads, dtype=jnp.int32) * num_k_blocks).reshape(batch, heads, 1, 1)
    flat_indices = (indices + row_offset).reshape(batch, heads, num_chunks, blocks_per_chunk, -1)
    flat_indices = flat_indices.transpose(2, 0, 1, 3, 4)  # [n, B, H, C, slots]
    counts = counts.reshape(batch, heads, num_chunks, blocks_per_chunk).transpose(2, 0, 1, 3)

    def key_blocks(x):
        x = heads_major(x, num_k_blocks * block_k)
        return x.reshape(batch * heads * num_k_blocks, block_k, head_dim)

    keys, values = key_blocks(k), key_blocks(v)
    if sink_len:
        sink_keys, sink_values = heads_major(sink_k, sink_len), heads_major(sink_v, sink_len)

    def chunk(args):
        q_chunk, flat_idx, chunk_counts = args
        q_chunk = q_chunk.astype(acc)  # [B, H, C, bq, D]
        rows_shape = (batch, heads, blocks_per_chunk, block_q)
        if sink_len:
            s = jnp.einsum("bhcqd,bhkd->bhcqk", q_chunk, sink_keys.astype(acc), precision=precision) * scale
            m = jnp.max(s, axis=-1)  # finite: every sink key is valid
            p = jnp.exp(s - m[..., None])
            sink_out = jnp.einsum("bhcqk,bhkd->bhcqd", p, sink_values.astype(acc), precision=precision)
            carry = (m, p.sum(-1), sink_out)
        else:
            carry = (
                jnp.full(rows_shape, -jnp.inf, acc),
                jnp.zeros(rows_shape, acc),
                jnp.zeros(rows_shape + (head_dim,), acc),
            )

        def body(t, carry):
            m, denom, out = carry
            ids = jax.lax.dynamic_slice_in_dim(flat_idx, t * step, step, axis=-1)  # [B, H, C, step]
            gathered_shape = (batch, heads, blocks_per_chunk, step_keys, head_dim)
            k_step = keys.at[ids].get(mode="promise_in_bounds").reshape(gathered_shape)
            v_step = values.at[ids].get(mode="promise_in_bounds").reshape(gathered_shape)
            s = jnp.einsum("bhcqd,bhcnd->bhcqn", q_chunk, k_step.astype(acc), precision=precision) * scale
            valid = None
            if not all_slots_valid:
                slot = t * step + jnp.arange(step, dtype=jnp.int32)
                valid = jnp.broadcast_to((slot < chunk_counts[..., None])[..., None], ids.shape + (block_k,))
            if k_len % block_k:  # the last key block is partial
                start = (ids % num_k_blocks) * block_k
                in_range = start[..., None] + jnp.arange(block_k) < k_len
                valid = in_range if valid is None else valid & in_range
            if valid is not None:
                s = jnp.where(valid.reshape(batch, heads, blocks_per_chunk, 1, step_keys), s, -jnp.inf)
            m_next = jnp.maximum(m, jnp.max(s, axis=-1))
            shift = finite(m_next)
            correction = jnp.exp(m - shift)
            p = jnp.exp(s - shift[..., None])
            out = correction[..., None] * out + jnp.einsum(
                "bhcqn,bhcnd->bhcqd", p, v_step.astype(acc), precision=precision
            )
            return m_next, correction * denom + p.sum(-1), out

        if static_steps is None:
            num_steps = (jnp.max(chunk_counts) + step - 1) // step
        else:
            num_steps = static_steps
        _, denom, out = jax.lax.fori_loop(0, num_steps, body, carry)
        out = safe_divide(out, denom).astype(q.dtype)
        return out.reshape(batch, heads, blocks_per_chunk * block_q, head_dim)

    out = jax.lax.map(chunk, (q_chunks, flat_indices, counts))
    return unchunk_rows(out, q_len)
