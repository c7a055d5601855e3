"""Exact attention quantities computed in query chunks: never the full `T x T` map.

Every function here takes the model's own q/k `[B, T, H, D]` (after qk-norm and RoPE, model token
order, `jaxsparse.attention.TokenLayout`) and computes the post-softmax attention `softmax(q k^T /
sqrt(D))` over ALL keys of the sequence, one head and one chunk of queries at a time (`lax.map`),
so the working set is `B x chunk x T` floats, whatever the sequence length. Statistics accumulate
in at least float32 (float64 inputs stay float64).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxsparse.attention import TokenLayout, hilbert_order, split_tokens
from jaxsparse.kernels.common import matmul_precision
from jaxsparse.kernels.mask import BLOCK_K, BLOCK_Q

DEFAULT_CHUNK = 512
REGIONS = ("S2S", "S2P", "P2S", "P2P")


def check_chunk(chunk: int, block_q: int, where: str) -> None:
    if not isinstance(chunk, int | np.integer) or isinstance(chunk, bool) or chunk <= 0 or chunk % block_q:
        raise ValueError(f"{where}: chunk must be a positive multiple of block_q={block_q}, got {chunk!r}")


def map_query_chunks(q: jax.Array, k: jax.Array, chunk: int, per_chunk: Callable[..., Any], accumulate: bool = False):
    """`per_chunk(probs, valid, rows)` for every head and chunk of `chunk` queries -> `[H, nC, ...]` outputs.

    q `[B, Tq, H, D]`, k `[B, Tk, H, D]`; `probs` `[B, chunk, Tk]` is the softmax over all Tk keys of one
    head (>= float32), `valid` bool `[chunk]` marks the real (not padded) query rows of the chunk and
    `rows` int32 `[chunk]` their query indices. With `accumulate` the outputs are summed over the chunks
    (a scan carry) -> `[H, ...]`.
    """
    batch, tq, heads, dim = q.shape
    acc = jnp.promote_types(q.dtype, jnp.float32)
    num_chunks = -(-tq // chunk)
    pad = num_chunks * chunk - tq
    qh = jnp.pad(q.astype(acc), ((0, 0), (0, pad), (0, 0), (0, 0)))
    qh = qh.reshape(batch, num_chunks, chunk, heads, dim).transpose(3, 1, 0, 2, 4)  # [H, nC, B, c, D]
    kh = k.astype(acc).transpose(2, 0, 1, 3)  # [H, B, Tk, D]
    scale = 1.0 / math.sqrt(dim)
    rows = np.arange(num_chunks * chunk, dtype=np.int32).reshape(num_chunks, chunk)

    def per_head(args):
        q_head, k_head = args

        def one_chunk(chunk_args):
            q_chunk, row = chunk_args
            logits = jnp.einsum("bcd,bkd->bck", q_chunk, k_head, precision=matmul_precision()) * scale
            return per_chunk(jax.nn.softmax(logits, axis=-1), row < tq, row)

        if not accumulate:
            return jax.lax.map(one_chunk, (q_head, jnp.asarray(rows)))
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype),
                             jax.eval_shape(one_chunk, (q_head[0], jnp.asarray(rows[0]))))

        def body(total, chunk_args):
            return jax.tree.map(jnp.add, total, one_chunk(chunk_args)), None

        return jax.lax.scan(body, zeros, (q_head, jnp.asarray(rows)))[0]

    return jax.lax.map(per_head, (qh, kh))


def _block_sums(probs: jax.Array, length: int, block: int) -> jax.Array:
    """`[B, c, >= length]` -> sums over consecutive key blocks of the first `length` keys, `[B, c, nBlocks]`."""
    blocks = -(-length // block)
    part = jnp.pad(probs[..., :length], ((0, 0), (0, 0), (0, blocks * block - length)))
    return part.reshape(probs.shape[:2] + (blocks, block)).sum(-1)


def pooled_mass(
    q: jax.Array,
    k: jax.Array,
    extra_k: tuple[jax.Array, ...] = (),
    *,
    block_q: int = BLOCK_Q,
    block_k: int = BLOCK_K,
    chunk: int = DEFAULT_CHUNK,
) -> jax.Array:
    """Block-pooled attention mass of the query sequence q `[B, Tq, H, D]` over keys `[k; extra_k...]`.

    Softmax over all keys; keys of `k` are grouped in blocks of `block_k` (nK blocks, partial last
    block), each array of `extra_k` `[B, Te, H, D]` is one more column. Returns `[B, H, nQ, nK + len(extra_k)]`:
    entry (i, j) = mean over the valid queries of query block i (`block_q` consecutive queries) of the
    probability in key group j; every row sums to 1.
    """
    check_chunk(chunk, block_q, "pooled_mass")
    keys = jnp.concatenate((k,) + tuple(extra_k), axis=1)
    lengths = [e.shape[1] for e in extra_k]
    tk = k.shape[1]

    def per_chunk(probs, valid, _):
        cols = [_block_sums(probs, tk, block_k)]
        start = tk
        for length in lengths:
            cols.append(probs[..., start : start + length].sum(-1, keepdims=True))
            start += length
        mass = jnp.concatenate(cols, axis=-1) * valid[None, :, None]
        return mass.reshape(mass.shape[0], chunk // block_q, block_q, mass.shape[-1]).sum(2)

    out = map_query_chunks(q, keys, chunk, per_chunk)  # [H, nC, B, c/bq, nK+e]
    heads, num_chunks, batch = out.shape[:3]
    out = out.transpose(2, 0, 1, 3, 4).reshape(batch, heads, num_chunks * (chunk // block_q), out.shape[-1])
    tq = q.shape[1]
    num_q = -(-tq // block_q)
    valid = np.minimum(block_q, tq - block_q * np.arange(num_q)).astype(np.float64)
    return out[:, :, :num_q] / jnp.asarray(valid, out.dtype)[:, None]


def patch_sequences(q: jax.Array, k: jax.Array, layout: TokenLayout, hilbert: bool = False):
    """(q_special, q_patch, k_special, k_patch): the frame-major split of `jaxsparse.attention`, the
    patch sequence in the order it is blocked (each frame's patches on the Hilbert curve with `hilbert`)."""
    q_special, q_patch = split_tokens(q, layout)
    k_special, k_patch = split_tokens(k, layout)
    if hilbert:
        order = hilbert_order(layout)
        q_patch, k_patch = q_patch[:, order], k_patch[:, order]
    return q_special, q_patch, k_special, k_patch


def block_attention_mass(
    q: jax.Array,
    k: jax.Array,
    layout: TokenLayout,
    *,
    block_q: int = BLOCK_Q,
    block_k: int = BLOCK_K,
    chunk: int = DEFAULT_CHUNK,
    hilbert: bool = False,
) -> jax.Array:
    """The block-pooled attention mass, the quantity the block selector approximates.

    q, k: `[B, T, H, D]`, the model's own queries/keys of one global layer in model token order
    (frames x [special | patch], `layout`). Softmax of each patch query over ALL T keys (special keys
    included), scale 1/sqrt(D). Returns `[B, H, nQ, nKp + 1]`: `mass[b, h, i, j]` (j < nKp) is the mean
    over the valid patch queries of query block i of the probability falling in patch-key block j,
    column nKp the probability on all special keys together; every row sums to 1. Blocks are those of
    `predict_block_mask`: `block_q` / `block_k` consecutive tokens of the frame-major patch sequence
    (Hilbert-ordered within each frame with `hilbert`; needs the layout's grid). Computed in chunks of
    `chunk` queries (a multiple of block_q): memory O(B x chunk x T), never the T x T map.
    """
    if q.ndim != 4 or q.shape != k.shape or q.shape[1] != layout.tokens:
        raise ValueError(f"block_attention_mass: q and k must be [B, {layout.tokens}, H, D] for {layout}; "
                         f"got q {q.shape}, k {k.shape}")
    if layout.patch == 0:
        raise ValueError(f"block_attention_mass: the layout has no patch tokens ({layout})")
    _, q_patch, k_special, k_patch = patch_sequences(q, k, layout, hilbert)
    extra = (k_special,) if layout.special_tokens else ()
    mass = pooled_mass(q_patch, k_patch, extra, block_q=block_q, block_k=block_k, chunk=chunk)
    if not layout.special_tokens:
        mass = jnp.concatenate([mass, jnp.zeros(mass.shape[:-1] + (1,), mass.dtype)], axis=-1)
    return mass
