"""Dense attention: the best kernel of the platform, memory-bounded where XLA's would not fit.

`dense_attention` picks, at trace time:
- GPU, bf16/fp16: cuDNN flash attention (`jax.nn.dot_product_attention(implementation="cudnn")`) once its probe
  passed on this GPU (`kernels.gpu_dispatch`: if cuDNN fails to compile here, one warning, then XLA);
- otherwise the whole `[B, H, Tq, Tk]` logits in one step ("xla") when they fit the platform's budget in
  `XLA_LOGITS_BUDGET_BYTES`: `jax.nn.dot_product_attention` for float32, for 16-bit inputs the same
  computation with both dots accumulating in float32 (`full_attention`; jax's keeps softmax x V in 16 bits);
- else `chunked_attention`, a flash-style jnp kernel (a two-level online softmax over query and key
  tiles, `common.online_softmax_step`) whose memory is O(T x tile).

On CPU the budget is small on purpose: XLA writes and re-reads the whole `[B, H, Tq, Tk]` logits
tensor (8 GiB at 8192 tokens), while the tiled kernel holds a step's logits (about 4 MiB) near the
caches. Frame attention (many sequences of 261-1374 tokens) takes the tiled kernel with several
(frame, head) pairs per step; on the 2-core dev CPU it used half the CPU time of XLA's at 32 x 261
tokens (float32), and 0.55-0.75x of it at 8 x 257 (jax 0.10.2 and 0.12.1, shuffled rounds under load);
fewer pairs per step (1-8 instead of 15) measured 0-19% faster, inconsistently between runs.
"""

from __future__ import annotations

import functools
import math
import warnings

import jax
import jax.numpy as jnp
from jaxsparse.kernels import gpu_dispatch
from jaxsparse.kernels.common import (
    accumulation_dtype,
    balanced_chunks,
    bits_map,
    check_qkv,
    dot_dtype,
    online_softmax_step,
    scaled_queries,
)

XLA_LOGITS_BUDGET_BYTES = {"cpu": 4 << 20, "gpu": 1 << 30, "tpu": 1 << 30}
IMPLEMENTATIONS = ("xla", "cudnn", "chunked")
MIN_K_TILE = 128  # smallest key tile worth a dot


# Float32 logits one step of `chunked_attention` holds, and the query rows of a tile. Measured on the
# 2-core dev CPU at 8352 tokens x 16 heads (round robin, 3 rounds): 1024 x 1024 tiles (4 MiB) ran
# 1.40x faster than 512 x 512 (1 MiB, sized for the per-core L2). XLA CPU's dots with a contraction of
# 64 run faster on the longer tiles, and the softmax's row reductions are compute-bound (the same cost
# per element from 128 x 128 to 512 x 2048 tiles), so fitting the L2 buys nothing.
TILE_LOGITS_BYTES = 4 << 20
MAX_Q_TILE = 1024
TILE_ALIGN = 16  # tile lengths are multiples of this (one AVX-512 float32 vector) unless one tile covers all


def aligned_tiles(total: int, max_tile: int, align: int = TILE_ALIGN) -> tuple[int, int]:
    """(number of tiles, tile length) covering `total` with tiles <= about `max_tile`, little padding."""
    max_tile = max(1, min(total, max_tile))
    num_tiles = -(-total // max_tile)
    if num_tiles == 1:
        return 1, total
    tile = -(-total // num_tiles)
    tile = -(-tile // align) * align
    return -(-total // tile), tile


def chunked_tiles(
    q_len: int, k_len: int, pairs: int, dtype, q_chunk: int = MAX_Q_TILE, chunk_bytes: int = TILE_LOGITS_BYTES
) -> tuple[int, int, int, int, int]:
    """Tiling of `chunked_attention`: (query tiles, query tile rows, key tile, pair groups, pairs per group).

    `pairs` is batch x heads; a step attends `pairs per group` sequences, a query tile of each, to one
    key tile, holding about `chunk_bytes` of logits.
    """
    logit_bytes = jnp.dtype(accumulation_dtype(dtype)).itemsize
    num_q_tiles, q_tile = aligned_tiles(q_len, q_chunk)
    _, k_tile = aligned_tiles(k_len, max(MIN_K_TILE, chunk_bytes // (logit_bytes * q_tile)))
    num_groups, group = balanced_chunks(pairs, chunk_bytes // (logit_bytes * q_tile * k_tile))
    return num_q_tiles, q_tile, k_tile, num_groups, group


@functools.partial(jax.jit, static_argnames=("scale", "q_chunk", "chunk_bytes"))
def chunked_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    *,
    scale: float | None = None,
    q_chunk: int = MAX_Q_TILE,
    chunk_bytes: int = TILE_LOGITS_BYTES,
) -> jax.Array:
    """Dense attention q `[B, Tq, H, D]` over k, v `[B, Tk, H, D]` with O(T x tile) memory.

    A two-level online softmax: a map over tiles of at most `q_chunk` query rows, and in each an
    online softmax over key tiles sized so that one step holds about `chunk_bytes` of logits. Short
    sequences (e.g. frame attention) take several (batch, head) pairs per step instead. The scale is
    folded into q, the dots run in the input dtype with float32 (float64) accumulation, K/V are
    transposed to heads-major once per call, and the last, partial key tile is its own step (no
    padding, no masking).
    """
    check_qkv(q, k, v, "chunked_attention")
    batch, q_len, heads, head_dim = q.shape
    k_len = k.shape[1]
    scale = 1 / math.sqrt(head_dim) if scale is None else scale
    pairs = batch * heads
    num_q_tiles, q_tile, k_tile, num_groups, group = chunked_tiles(q_len, k_len, pairs, q.dtype, q_chunk, chunk_bytes)
    full_k_tiles, k_rest = divmod(k_len, k_tile)
    operand = dot_dtype(q.dtype)

    def grouped(x, length):  # [B, T, H, D] -> [groups, group, length, D] in the dot dtype, zero-padded
        x = x.astype(operand).transpose(0, 2, 1, 3).reshape(pairs, x.shape[1], head_dim)
        x = jnp.pad(x, ((0, num_groups * group - pairs), (0, length - x.shape[1]), (0, 0)))
        return x.reshape(num_groups, group, length, head_dim)

    queries = grouped(scaled_queries(q.astype(operand), scale), num_q_tiles * q_tile)
    queries = queries.reshape(num_groups, group, num_q_tiles, q_tile, head_dim).transpose(0, 2, 1, 3, 4)
    keys, values = grouped(k, k_len), grouped(v, k_len)

    def attend_group(args):  # [nq, G, q_tile, D], [G, Tk, D], [G, Tk, D]
        q_group, k_group, v_group = args

        def attend_tile(q_rows):  # [G, q_tile, D]
            def step(j, carry):
                k_part = jax.lax.dynamic_slice_in_dim(k_group, j * k_tile, k_tile, axis=1)
                v_part = jax.lax.dynamic_slice_in_dim(v_group, j * k_tile, k_tile, axis=1)
                return online_softmax_step(carry, q_rows, k_part, v_part)

            carry = online_softmax_step(None, q_rows, k_group[:, :k_tile], v_group[:, :k_tile])
            carry = jax.lax.fori_loop(1, full_k_tiles, step, carry)
            if k_rest:
                tail = slice(full_k_tiles * k_tile, k_len)
                carry = online_softmax_step(carry, q_rows, k_group[:, tail], v_group[:, tail])
            _, denom, out = carry
            return (out / denom[..., None]).astype(q.dtype)

        return bits_map(attend_tile, q_group)

    out = bits_map(attend_group, (queries, keys, values))  # [groups, nq, G, q_tile, D]
    out = out.transpose(0, 2, 1, 3, 4).reshape(num_groups * group, num_q_tiles * q_tile, head_dim)
    return out[:pairs, :q_len].reshape(batch, heads, q_len, head_dim).transpose(0, 2, 1, 3)


def full_attention(q: jax.Array, k: jax.Array, v: jax.Array, *, scale: float | None = None) -> jax.Array:
    """Dense attention q `[B, Tq, H, D]` over k, v `[B, Tk, H, D]` with the whole logits in one step, in the
    dot forms of `online_softmax_step` (operands in `dot_dtype`, float32 accumulation): the "xla" form of a
    16-bit input."""
    check_qkv(q, k, v, "full_attention")
    scale = 1 / math.sqrt(q.shape[-1]) if scale is None else scale
    operand = dot_dtype(q.dtype)
    q_heads = scaled_queries(q.astype(operand), scale).transpose(0, 2, 1, 3)
    k_heads, v_heads = (x.astype(operand).transpose(0, 2, 1, 3) for x in (k, v))
    _, denom, out = online_softmax_step(None, q_heads, k_heads, v_heads)
    return (out / denom[..., None]).astype(q.dtype).transpose(0, 2, 1, 3)


def _cudnn_supports(q: jax.Array) -> bool:
    head_dim = q.shape[-1]
    return q.dtype in (jnp.bfloat16, jnp.float16) and head_dim % 8 == 0 and head_dim <= 256


def _xla_or_chunked(q: jax.Array, k: jax.Array, platform: str) -> str:
    batch, q_len, heads, _ = q.shape
    logits_bytes = batch * heads * q_len * k.shape[1] * jnp.dtype(accumulation_dtype(q.dtype)).itemsize
    return "xla" if logits_bytes <= XLA_LOGITS_BUDGET_BYTES.get(platform, 1 << 30) else "chunked"


def choose_dense_implementation(q: jax.Array, k: jax.Array, platform: str | None = None) -> str:
    """The implementation `dense_attention` picks for these shapes on `platform` (default: this process's).

    On this process's GPU cuDNN is picked once it passed its probe (`gpu_dispatch.cudnn_works`); for a GPU
    named by `platform` from elsewhere, as if it did."""
    here = gpu_dispatch.current_platform()
    platform = here if platform is None else platform
    if platform == "gpu" and _cudnn_supports(q) and (platform != here or gpu_dispatch.cudnn_works(
            gpu_dispatch.KernelConfig("gpu", gpu_dispatch.compute_capability(), jnp.dtype(q.dtype).name, q.shape[-1]))):
        return "cudnn"
    if q.dtype == jnp.float64:  # jax.nn.dot_product_attention keeps its softmax in float32
        return "chunked"
    return _xla_or_chunked(q, k, platform)


def dense_working_bytes(batch: int, heads: int, q_len: int, k_len: int, implementation: str) -> int:
    """Bytes `implementation` holds beyond q, k, v and the output for one call (float32 logits): none for
    cuDNN's flash attention, the logits and their exponentials for "xla", three tiles' worth for "chunked"."""
    if implementation == "cudnn":
        return 0
    if implementation == "xla":
        return 2 * batch * heads * q_len * k_len * 4
    return 3 * TILE_LOGITS_BYTES


@functools.cache
def _warn_once(message: str) -> None:
    warnings.warn(message, gpu_dispatch.KernelFallbackWarning, stacklevel=4)


def dense_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    *,
    scale: float | None = None,
    implementation: str | None = None,
) -> jax.Array:
    """Dense softmax attention q `[B, Tq, H, D]` over k, v `[B, Tk, H, D]` -> `[B, Tq, H, D]`.

    implementation: None picks the best for the platform (module docstring); or one of
    "xla", "cudnn", "chunked" (an explicit "cudnn" raises where cuDNN does not take the call).
    """
    check_qkv(q, k, v, "dense_attention")
    if implementation is not None and implementation not in IMPLEMENTATIONS:
        raise ValueError(
            f"dense_attention: implementation must be None or one of {IMPLEMENTATIONS}, "
            f"got {implementation!r}"
        )
    scale = 1 / math.sqrt(q.shape[-1]) if scale is None else scale
    chosen = choose_dense_implementation(q, k) if implementation is None else implementation
    if chosen == "cudnn" and implementation is None:
        try:
            return jax.nn.dot_product_attention(q, k, v, scale=scale, implementation="cudnn")
        except (ValueError, NotImplementedError, RuntimeError) as error:
            # cuDNN rejects some shapes/versions at trace time (the probe's shapes passed); XLA takes this call.
            chosen = _xla_or_chunked(q, k, gpu_dispatch.current_platform())
            reason = f"{type(error).__name__}: {str(error).splitlines()[0][:300]}"
            _warn_once(f"jaxsparse: cuDNN attention rejected q {q.shape} k {k.shape} {q.dtype} ({reason}); using "
                       f"{chosen!r} for these shapes")
    if chosen == "chunked":
        return chunked_attention(q, k, v, scale=scale)
    if chosen == "xla" and jnp.dtype(q.dtype).itemsize == 2:
        return full_attention(q, k, v, scale=scale)
    return jax.nn.dot_product_attention(q, k, v, scale=scale, implementation=chosen)
