"""Gather block-sparse attention: the fast path for CPUs (and any XLA backend).

Per chunk of query blocks, the selected K/V blocks are gathered from the compact index list of the
mask and attended with an online softmax, a step of `blocks_per_step` key blocks at a time. The
number of steps of a chunk follows the largest count in that chunk (a data-dependent trip count),
so shapes stay static under jit while a selected block is never dropped, whatever the rule selects;
work is proportional to the selected blocks, not to the mask's capacity. The remainder of a count
past the whole steps is one more step, of the smallest size on a quarter-power-of-two grid that holds
it (`quarter_grid`; a switch over those sizes): with rho a traced value, a row pads fewer than a quarter
of its remainder's slots, in one step. (One step per bit of the remainder pads nothing but took 22%
longer at rho 0.9 and 8352 tokens: a step's overhead outweighs the padding.)
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jaxsparse.kernels.common import (
    accumulation_dtype,
    balanced_chunks,
    bits_map,
    check_mask,
    check_qkv,
    check_sinks,
    dot_dtype,
    heads_major,
    online_softmax_step,
    safe_divide,
    scaled_queries,
)
from jaxsparse.kernels.mask import BlockMask

# Keys per online-softmax step when `blocks_per_step` is not given, and the float32 logits one step
# holds (the query blocks of a chunk times the keys of a step). As in the dense kernel, big steps
# measured faster on the dev CPU: 2048 keys and 4 MiB ran 1.36x faster than 512 keys and 1 MiB at
# 8352 tokens x 16 heads, sparsity 0.75. 1024 keys run as fast there and hold twice the query blocks
# in a chunk, which pays where a row's count is below a whole step: at 8192 patch tokens, rho 0.9
# (12 blocks of 64), 2048 keys took 1.06x the time of the static-rho kernel, 1024 keys 0.99x. The rows
# of a chunk run as many steps as its largest count needs; a CDF-rule row with fewer blocks has its
# surplus slots masked.
DEFAULT_KEYS_PER_STEP = 1024
DEFAULT_STEP_LOGITS_BYTES = 4 << 20


def quarter_grid(step: int) -> list[int]:
    """Step sizes 1..step on a grid of a quarter of the power of two below each (1-7, 8, 10, 12, 14, 16, 20,
    ..): the smallest one holding n slots exceeds n by less than 25%."""
    return [n for n in range(1, step + 1) if n % max(1, (1 << (n.bit_length() - 1)) // 4) == 0]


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
    chunk_bytes: int = DEFAULT_STEP_LOGITS_BYTES,
) -> jax.Array:
    """Block-sparse attention of q `[B, Tq, H, D]` over k, v `[B, Tk, H, D]` -> `[B, Tq, H, D]`.

    Same semantics as `masked_attention` (selected blocks of `mask` plus all sink keys `[B, Ts, H, D]`
    in one softmax), computed only on the selected blocks. A map over (batch x head, chunk of query
    blocks) items, each an online softmax (`online_softmax_step`, shared with the dense kernel) over
    steps of `blocks_per_step` gathered key blocks; a chunk holds as many query blocks as keep a step's
    logits near `chunk_bytes`.
    """
    where = "gather_attention"
    check_qkv(q, k, v, where)
    check_sinks(q, sink_k, sink_v, where)
    check_mask(mask, q, k, where)
    if blocks_per_step is not None and (not isinstance(blocks_per_step, int) or blocks_per_step <= 0):
        raise ValueError(f"{where}: blocks_per_step must be a positive int, got {blocks_per_step!r}")
    batch, q_len, heads, head_dim = q.shape
    k_len = k.shape[1]
    pairs = batch * heads
    scale = 1 / math.sqrt(head_dim) if scale is None else scale
    operand = dot_dtype(q.dtype)
    block_q, block_k = mask.block_q, mask.block_k
    num_q_blocks, num_k_blocks, cap = mask.num_q_blocks, mask.num_k_blocks, mask.cap
    sink_len = 0 if sink_k is None else sink_k.shape[1]

    # Whole steps of `step` blocks (a power of two: the remainder's sizes are on its quarter grid).
    step = min(blocks_per_step or max(1, DEFAULT_KEYS_PER_STEP // block_k), cap)
    step = 1 << (step.bit_length() - 1)
    remainder_sizes = quarter_grid(step)
    step_keys = step * block_k
    logit_bytes = jnp.dtype(accumulation_dtype(q.dtype)).itemsize
    num_chunks, blocks_per_chunk = balanced_chunks(
        num_q_blocks, chunk_bytes // (logit_bytes * block_q * max(step_keys, sink_len))
    )
    padded_q_blocks = num_chunks * blocks_per_chunk
    items = pairs * num_chunks

    def heads_major_pairs(x, length):  # [B, T, H, D] -> [B * H, length, D] in the dot dtype
        return heads_major(x.astype(operand), length).reshape(pairs, length, head_dim)

    queries = heads_major_pairs(scaled_queries(q.astype(operand), scale), padded_q_blocks * block_q)
    queries = queries.reshape(items, blocks_per_chunk, block_q, head_dim)
    # Pad the query blocks to whole chunks (count 0: those rows see nothing and are cut off at the end).
    q_block_pad = ((0, 0), (0, 0), (0, padded_q_blocks - num_q_blocks))
    indices = jnp.pad(mask.indices, q_block_pad + ((0, 0),))
    counts = jnp.pad(mask.counts, q_block_pad).reshape(items, blocks_per_chunk)
    # Offsets into the flattened [B * H * nK] block axis, so the gather needs no batch dimensions.
    row_offset = (jnp.arange(pairs, dtype=jnp.int32) * num_k_blocks).reshape(batch, heads, 1, 1)
    flat_indices = (indices + row_offset).reshape(items, blocks_per_chunk, -1)
    keys = heads_major_pairs(k, num_k_blocks * block_k).reshape(pairs * num_k_blocks, block_k, head_dim)
    values = heads_major_pairs(v, num_k_blocks * block_k).reshape(pairs * num_k_blocks, block_k, head_dim)
    if sink_len:
        sink_keys, sink_values = heads_major_pairs(sink_k, sink_len), heads_major_pairs(sink_v, sink_len)

    def attend_step(start, size, carry, q_chunk, flat_idx, chunk_counts, masked=True):
        """Online softmax over the `size` slots from `start` of each row of the chunk; `masked=False`
        when every row of the chunk has more than `start + size` blocks (no slot to drop)."""
        ids = jax.lax.dynamic_slice_in_dim(flat_idx, start, size, axis=-1)  # [C, size]
        gathered_shape = (blocks_per_chunk, size * block_k, head_dim)
        k_step = keys.at[ids].get(mode="promise_in_bounds").reshape(gathered_shape)
        v_step = values.at[ids].get(mode="promise_in_bounds").reshape(gathered_shape)
        valid = None
        if masked:
            slot = start + jnp.arange(size, dtype=jnp.int32)
            valid = jnp.broadcast_to((slot < chunk_counts[..., None])[..., None], ids.shape + (block_k,))
        if k_len % block_k:  # the last key block is partial
            first = (ids % num_k_blocks) * block_k
            in_range = first[..., None] + jnp.arange(block_k) < k_len
            valid = in_range if valid is None else valid & in_range
        if valid is not None:
            valid = valid.reshape(blocks_per_chunk, 1, size * block_k)
        return online_softmax_step(carry, q_chunk, k_step, v_step, valid)

    def chunk(args):
        item, q_chunk, flat_idx, chunk_counts = args  # [C, bq, D], [C, cap], [C]
        acc = accumulation_dtype(q.dtype)
        carry = (
            jnp.full((blocks_per_chunk, block_q), -jnp.inf, acc),
            jnp.zeros((blocks_per_chunk, block_q), acc),
            jnp.zeros((blocks_per_chunk, block_q, head_dim), acc),
        )
        if sink_len:
            pair = item // num_chunks
            rows = q_chunk.reshape(blocks_per_chunk * block_q, head_dim)
            m, denom, out = online_softmax_step(None, rows, sink_keys[pair], sink_values[pair])
            carry = (
                m.reshape(blocks_per_chunk, block_q),
                denom.reshape(blocks_per_chunk, block_q),
                out.reshape(blocks_per_chunk, block_q, head_dim),
            )

        def whole_step(masked):
            return lambda t, c: attend_step(t * step, step, c, q_chunk, flat_idx, chunk_counts, masked)

        # Whole steps every row fills run unmasked (all of them for the ratio rule, whose counts are equal),
        # the rest of the largest count masked: whole steps, then the remainder below.
        smallest, largest = jnp.min(chunk_counts), jnp.max(chunk_counts)
        carry = jax.lax.fori_loop(0, smallest // step, whole_step(False), carry)
        carry = jax.lax.fori_loop(smallest // step, largest // step, whole_step(True), carry)
        # The remainder past the whole steps: one masked step whose size is the smallest of `remainder_sizes`
        # that holds it. The switch sits under a cond: a switch that is reached costs time even when its
        # branch does nothing (measured: 1.4x at rho 0.75, where no row has a remainder).
        start = largest // step * step
        remainder = largest - start
        branch = jnp.searchsorted(jnp.asarray(remainder_sizes, jnp.int32), remainder, side="left")
        branches = [lambda c, n=n: attend_step(start, n, c, q_chunk, flat_idx, chunk_counts) for n in remainder_sizes]
        carry = jax.lax.cond(remainder > 0, lambda c: jax.lax.switch(branch, branches, c), lambda c: c, carry)
        _, denom, out = carry
        return safe_divide(out, denom).astype(q.dtype)

    out = bits_map(chunk, (jnp.arange(items), queries, flat_indices, counts))  # [items, C, bq, D]
    out = out.reshape(batch, heads, padded_q_blocks * block_q, head_dim)[:, :, :q_len]
    return out.transpose(0, 2, 1, 3)
