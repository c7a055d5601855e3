"""Block-sparse flash attention as a Pallas kernel on the Triton GPU backend.

One program per (query block, batch, head), as in `jax.experimental.pallas.ops.gpu.attention`: it
keeps its `[block_q, D]` query tile on chip and runs an online softmax (base 2, fp32 statistics)
over the sink keys and then over its own list of selected key blocks, read from the mask's compact
indices with a data-dependent trip count (the row's count). `masked_attention` in
`jaxsparse.kernels.reference` is the reference it is tested against.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu
from jaxsparse.kernels.common import accumulation_dtype, check_mask, check_qkv, check_sinks
from jaxsparse.kernels.mask import BlockMask

# Finite stand-in for -inf on masked logits, so exp2(masked - running max) is 0, never NaN.
MASK_VALUE = -0.7 * float(jnp.finfo(jnp.float32).max)
MIN_DOT_DIM = 16  # Triton's smallest dot operand dimension


def _block_sparse_kernel(
    indices_ref,  # [cap] int32: selected key blocks of this row, ascending
    count_ref,  # [] int32: how many of them are valid
    q_ref,  # [block_q, D]
    k_ref,  # [nK * block_k, D]
    v_ref,
    *refs,  # (sink_k [Ts_pad, D], sink_v [Ts_pad, D],)? then out [block_q, D]
    scale: float,
    block_k: int,
    k_len: int,
    sink_len: int,
    sink_block: int,
    precision,
):
    o_ref = refs[-1]
    q = q_ref[...]
    acc_dtype = accumulation_dtype(q.dtype)
    qk_scale = scale * math.log2(math.e)  # exp(x) = exp2(x * log2(e))

    def attend(carry, keys, values, valid):
        out, m, denom = carry
        s = plgpu.dot(q, keys, trans_b=True, precision=precision).astype(acc_dtype) * qk_scale
        if valid is not None:
            s = jnp.where(valid[None, :], s, MASK_VALUE)
        m_next = jnp.maximum(m, s.max(axis=-1))
        correction = jnp.exp2(m - m_next)
        p = jnp.exp2(s - m_next[:, None])
        out = correction[:, None] * out + plgpu.dot(p.astype(values.dtype), values, precision=precision)
        return out, m_next, correction * denom + p.sum(axis=-1)

    block_q, head_dim = q.shape
    carry = (
        jnp.zeros((block_q, head_dim), acc_dtype),
        jnp.full((block_q,), -jnp.inf, acc_dtype),
        jnp.zeros((block_q,), acc_dtype),
    )

    if sink_len:
        sink_k_ref, sink_v_ref = refs[0], refs[1]

        def sink_body(t, carry):
            rows = pl.ds(pl.multiple_of(t * sink_block, sink_block), sink_block)
            valid = None if sink_len % sink_block == 0 else (t * sink_block + jnp.arange(sink_block) < sink_len)
            return attend(carry, sink_k_ref[rows, :], sink_v_ref[rows, :], valid)

        carry = jax.lax.fori_loop(0, -(-sink_len // sink_block), sink_body, carry)

    def block_body(t, carry):
        start = pl.multiple_of(indices_ref[t] * block_k, block_k)
        rows = pl.ds(start, block_k)
        valid = None if k_len % block_k == 0 else (start + jnp.arange(block_k) < k_len)
        return attend(carry, k_ref[rows, :], v_ref[rows, :], valid)

    out, _, denom = jax.lax.fori_loop(0, count_ref[()], block_body, carry)  # data-dependent trip count
    denom = jnp.where(denom == 0, 1, denom)  # a row without any key outputs 0
    o_ref[...] = (out / denom[:, None]).astype(o_ref.dtype)


def _pad_tokens_and_dim(x: jax.Array, tokens: int, dim: int) -> jax.Array:
    return jnp.pad(x, ((0, 0), (0, tokens - x.shape[1]), (0, 0), (0, dim - x.shape[3])))


@functools.partial(jax.jit, static_argnames=("scale", "interpret", "num_warps", "num_stages"))
def pallas_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    mask: BlockMask,
    sink_k: jax.Array | None = None,
    sink_v: jax.Array | None = None,
    *,
    scale: float | None = None,
    interpret: bool = False,
    num_warps: int | None = None,
    num_stages: int = 2,
) -> jax.Array:
    """Block-sparse attention of q `[B, Tq, H, D]` over k, v `[B, Tk, H, D]` -> `[B, Tq, H, D]`.

    Same semantics as `masked_attention`. Inputs bf16, fp16 or fp32 (fp32 matmuls run in IEEE fp32,
    not TF32); softmax statistics and accumulation in fp32. `mask.block_q` and `mask.block_k` must be
    powers of two >= 16. `interpret=True` runs the kernel in the Pallas interpreter (any platform).
    """
    where = "pallas_attention"
    check_qkv(q, k, v, where)
    check_sinks(q, sink_k, sink_v, where)
    check_mask(mask, q, k, where)
    for name, size in (("block_q", mask.block_q), ("block_k", mask.block_k)):
        if size < MIN_DOT_DIM or size & (size - 1):
            raise ValueError(f"{where}: mask.{name} must be a power of two >= {MIN_DOT_DIM}, got {size}")
    batch, q_len, heads, head_dim = q.shape
    k_len = k.shape[1]
    scale = 1 / math.sqrt(head_dim) if scale is None else scale
    block_q, block_k = mask.block_q, mask.block_k
    num_q_blocks, num_k_blocks, cap = mask.num_q_blocks, mask.num_k_blocks, mask.cap
    dim = max(MIN_DOT_DIM, pl.next_power_of_2(head_dim))  # zero padding changes no dot product
    sink_len = 0 if sink_k is None else sink_k.shape[1]
    sink_block = min(block_k, max(MIN_DOT_DIM, pl.next_power_of_2(sink_len)))
    precision = jax.lax.Precision.HIGHEST if q.dtype == jnp.float32 else None

    q_padded = _pad_tokens_and_dim(q, num_q_blocks * block_q, dim)
    k_padded = _pad_tokens_and_dim(k, num_k_blocks * block_k, dim)
    v_padded = _pad_tokens_and_dim(v, num_k_blocks * block_k, dim)
    row_spec = pl.BlockSpec((None, block_q, None, dim), lambda i, b, h: (b, i, h, 0))
    in_specs = [
        pl.BlockSpec((None, None, None, cap), lambda i, b, h: (b, h, i, 0)),
        pl.BlockSpec((None, None, None), lambda i, b, h: (b, h, i)),
        row_spec,
        pl.BlockSpec((None, k_padded.shape[1], None, dim), lambda i, b, h: (b, 0, h, 0)),
        pl.BlockSpec((None, k_padded.shape[1], None, dim), lambda i, b, h: (b, 0, h, 0)),
    ]
    operands = [mask.indices, mask.counts, q_padded, k_padded, v_padded]
    if sink_len:
        sink_tokens = -(-sink_len // sink_block) * sink_block
        sink_spec = pl.BlockSpec((None, sink_tokens, None, dim), lambda i, b, h: (b, 0, h, 0))
        in_specs += [sink_spec, sink_spec]
        operands += [_pad_tokens_and_dim(x, sink_tokens, dim) for x in (sink_k, sink_v)]

    kernel = functools.partial(
        _block_sparse_kernel,
        scale=scale,
        block_k=block_k,
        k_len=k_len,
        sink_len=sink_len,
        sink_block=sink_block,
        precision=precision,
    )
    out = pl.pallas_call(
        kernel,
        grid=(num_q_blocks, batch, heads),
        in_specs=in_specs,
        out_specs=row_spec,
        out_shape=jax.ShapeDtypeStruct(q_padded.shape, q.dtype),
        compiler_params=plgpu.CompilerParams(
            num_warps=num_warps or (4 if dim <= 64 else 8), num_stages=num_stages
        ),
        interpret=interpret,
        name="block_sparse_attention",
    )(*operands)
    return out[:, :q_len, :, :head_dim]
