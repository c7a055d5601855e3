"""Dense attention: the best kernel of the platform, memory-bounded where XLA's would not fit.

`dense_attention` picks, at trace time:
- GPU, bf16/fp16: cuDNN flash attention (`jax.nn.dot_product_attention(implementation="cudnn")`);
- otherwise XLA's `jax.nn.dot_product_attention` when its `[B, H, Tq, Tk]` logits fit the
  platform's budget in `XLA_LOGITS_BUDGET_BYTES`;
- else `chunked_attention`, a flash-style jnp kernel (online softmax over key chunks inside a
  `lax.map` over batch/query chunks) whose memory is O(T x chunk).

The CPU budget is small on purpose: on the 2-core dev CPU (fp32, H=16, D=64) the chunked kernel
matched XLA at 4 MiB of logits and was 1.0-6x faster above (XLA writes and re-reads the whole
logits tensor: 8 GiB at 8192 tokens).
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
    check_qkv,
    chunked_rows,
    finite,
    heads_major,
    matmul_precision,
    safe_divide,
    unchunk_rows,
)

XLA_LOGITS_BUDGET_BYTES = {"cpu": 4 << 20, "gpu": 1 << 30, "tpu": 1 << 30}
IMPLEMENTATIONS = ("xla", "cudnn", "chunked")


MIN_CHUNK = 128  # smallest query/key chunk worth a matmul step


@functools.partial(jax.jit, static_argnames=("scale", "q_chunk", "chunk_bytes"))
def chunked_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    *,
    scale: float | None = None,
    q_chunk: int = 1024,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
) -> jax.Array:
    """Dense attention q `[B, Tq, H, D]` over k, v `[B, Tk, H, D]` with O(T x chunk) memory.

    Steps over (batch chunk, query chunk) with an online softmax over key chunks; each step holds
    at most about `chunk_bytes` of logits.
    """
    check_qkv(q, k, v, "chunked_attention")
    batch, q_len, heads, head_dim = q.shape
    k_len = k.shape[1]
    scale = 1 / math.sqrt(head_dim) if scale is None else scale
    acc = accumulation_dtype(q.dtype)
    precision = matmul_precision()
    bytes_per_pair = heads * jnp.dtype(acc).itemsize * 3  # logits, probabilities, temporaries
    rows = min(q_len, q_chunk)
    k_chunk = min(k_len, max(MIN_CHUNK, chunk_bytes // (batch * bytes_per_pair * rows)))
    rows = min(rows, max(MIN_CHUNK, chunk_bytes // (batch * bytes_per_pair * k_chunk)))
    # Many short sequences (e.g. frame attention): bound the step by splitting the batch instead.
    num_b_chunks, batch_chunk = balanced_chunks(batch, chunk_bytes // (bytes_per_pair * rows * k_chunk))
    num_q_chunks, rows = balanced_chunks(q_len, rows)
    num_k_chunks, k_chunk = balanced_chunks(k_len, k_chunk)

    def attend(q, k, v):  # one batch chunk: [Bc, Tq, H, D], [Bc, Tk, H, D]
        q_chunks = chunked_rows(q, num_q_chunks, rows)  # [nq, Bc, H, rows, D]
        keys = heads_major(k, num_k_chunks * k_chunk)
        values = heads_major(v, num_k_chunks * k_chunk)

        def chunk(q_rows):
            q_rows = q_rows.astype(acc)

            def body(j, carry):
                m, denom, out = carry
                k_part = jax.lax.dynamic_slice_in_dim(keys, j * k_chunk, k_chunk, axis=2).astype(acc)
                v_part = jax.lax.dynamic_slice_in_dim(values, j * k_chunk, k_chunk, axis=2).astype(acc)
                s = jnp.einsum("bhqd,bhkd->bhqk", q_rows, k_part, precision=precision) * scale
                if num_k_chunks * k_chunk != k_len:
                    s = jnp.where(j * k_chunk + jnp.arange(k_chunk) < k_len, s, -jnp.inf)
                m_next = jnp.maximum(m, jnp.max(s, axis=-1))
                shift = finite(m_next)
                correction = jnp.exp(m - shift)
                p = jnp.exp(s - shift[..., None])
                out = correction[..., None] * out + jnp.einsum(
                    "bhqk,bhkd->bhqd", p, v_part, precision=precision
                )
                return m_next, correction * denom + p.sum(-1), out

            rows_shape = q_rows.shape[:3]
            carry = (
                jnp.full(rows_shape, -jnp.inf, acc),
                jnp.zeros(rows_shape, acc),
                jnp.zeros(rows_shape + (head_dim,), acc),
            )
            _, denom, out = jax.lax.fori_loop(0, num_k_chunks, body, carry)
            return safe_divide(out, denom).astype(q.dtype)

        return unchunk_rows(jax.lax.map(chunk, q_chunks), q_len)

    if num_b_chunks == 1:
        return attend(q, k, v)

    def batch_chunks(x):
        x = jnp.pad(x, ((0, num_b_chunks * batch_chunk - batch),) + ((0, 0),) * 3)
        return x.reshape((num_b_chunks, batch_chunk) + x.shape[1:])

    out = jax.lax.map(lambda args: attend(*args), (batch_chunks(q), batch_chunks(k), batch_chunks(v)))
    return out.reshape((num_b_chunks * batch_chunk,) + out.shape[2:])[:batch]


def _cudnn_supports(q: jax.Array) -> bool:
    head_dim = q.shape[-1]
    return q.dtype in (jnp.bfloat16, jnp.float16) and head_dim % 8 == 0 and head_dim <= 256


def _xla_or_chunked(q: jax.Array, k: jax.Array, platform: str) -> str:
    batch, q_len, heads, _ = q.shape
    logits_bytes = batch * heads * q_len * k.shape[1] * jnp.dtype(accumulation_dtype(q.dtype)).itemsize
    return "xla" if logits_bytes <= XLA_LOGITS_BUDGET_BYTES.get(platform, 1 << 30) else "chunked"


def choose_dense_implementation(q: jax.Array, k: jax.Array, platform: str | None = None) -> str:
    """The implementation `dense_attention` picks for these shapes on `platform` (default backend)."""
    platform = jax.default_backend() if platform is None else platform
    if platform == "gpu" and _cudnn_supports(q):
        return "cudnn"
    if q.dtype == jnp.float64:  # jax.nn.dot_product_attention keeps its softmax in float32
        return "chunked"
    return _xla_or_chunked(q, k, platform)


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
    "xla", "cudnn", "chunked".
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
        except (ValueError, NotImplementedError, RuntimeError):
            # cuDNN rejects some shapes/versions at trace time; fall back to the non-cuDNN choice.
            chosen = _xla_or_chunked(q, k, jax.default_backend())
    if chosen == "chunked":
        return chunked_attention(q, k, v, scale=scale)
    return jax.nn.dot_product_attention(q, k, v, scale=scale, implementation=chosen)
