"""Public entry points: `block_sparse_attention` (backend dispatch) and `dense_attention`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxsparse.kernels import gpu_dispatch
from jaxsparse.kernels.dense import dense_attention
from jaxsparse.kernels.gather import gather_attention
from jaxsparse.kernels.mask import BLOCK_K, BLOCK_Q, BlockMask
from jaxsparse.kernels.pallas_gpu import pallas_attention
from jaxsparse.kernels.pallas_mosaic_gpu import mosaic_gpu_attention
from jaxsparse.kernels.pallas_tpu import SUPPORTED_DTYPES as TPU_PALLAS_DTYPES
from jaxsparse.kernels.pallas_tpu import tpu_pallas_attention
from jaxsparse.kernels.reference import masked_attention

BACKENDS = ("auto", "masked", "gather", "pallas", "mosaic_gpu", "tpu_pallas")

__all__ = ["BACKENDS", "block_sparse_attention", "dense_attention", "resolve_backend"]


def check_backend(backend: str, where: str) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"{where}: backend must be one of {BACKENDS}, got {backend!r}")


def resolve_backend(backend: str, dtype, platform: str | None = None, *, head_dim: int = 64, block_q: int = BLOCK_Q,
                    block_k: int = BLOCK_K, sinks: bool = True, compute_capability: str | None = None) -> str:
    """The concrete backend of `backend` for inputs of `dtype` on `platform` (default: this process's).

    `auto` is `tpu_pallas` (the Mosaic TPU kernel) on TPU for bf16/fp32 inputs; on GPU the first of
    `mosaic_gpu` (Mosaic GPU kernel: Hopper, bf16/fp16), `pallas` (Triton kernel, while jax ships Pallas'
    Triton backend) and `gather` that takes inputs of this dtype, `head_dim` and mask blocks; `gather`
    elsewhere. On this process's GPU a kernel is used only once its probe passed (`kernels.gpu_dispatch`:
    a failing kernel falls back, with one warning); for another platform, or a GPU given by
    `compute_capability` (None: not a Hopper), it is the choice such a machine would make if every kernel worked.
    """
    check_backend(backend, "resolve_backend")
    if backend != "auto":
        return backend
    here = gpu_dispatch.current_platform()
    platform = here if platform is None else platform
    if platform == "tpu" and jnp.dtype(dtype) in TPU_PALLAS_DTYPES:
        return "tpu_pallas"
    if platform != "gpu":
        return "gather"
    probe = platform == here and compute_capability is None
    capability = gpu_dispatch.compute_capability() if probe else compute_capability
    config = gpu_dispatch.KernelConfig(platform, capability, jnp.dtype(dtype).name, int(head_dim), int(block_q),
                                       int(block_k), bool(sinks))
    return gpu_dispatch.choose_sparse_backend(config, probe=probe)


def block_sparse_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    mask: BlockMask,
    *,
    sink_k: jax.Array | None = None,
    sink_v: jax.Array | None = None,
    backend: str = "auto",
    scale: float | None = None,
    interpret: bool | None = None,
) -> jax.Array:
    """Block-sparse attention of q `[B, Tq, H, D]` over k, v `[B, Tk, H, D]` -> `[B, Tq, H, D]`.

    Query block i attends, in one softmax scaled by `scale` (default 1/sqrt(D)), to the keys of the
    key blocks selected by `mask` (a `BlockMask` for these lengths) plus every sink key
    `sink_k`/`sink_v` `[B, Ts, H, D]`, if given. backend: "masked" (exact O(T^2) reference),
    "gather" (CPU fast path), "pallas" (Triton GPU kernel), "mosaic_gpu" (Mosaic GPU kernel, Hopper),
    "tpu_pallas" (Mosaic TPU kernel) or "auto" (`resolve_backend`: on a GPU the first kernel that passed
    its probe, else "gather"). interpret: for the Pallas backends only; None runs the Pallas
    interpreter when the platform is not the kernel's (a GPU for "pallas" and "mosaic_gpu", a TPU for
    "tpu_pallas").
    """
    check_backend(backend, "block_sparse_attention")
    if not isinstance(mask, BlockMask):
        raise TypeError(f"block_sparse_attention: mask must be a BlockMask, got {type(mask).__name__}")
    backend = resolve_backend(backend, q.dtype, head_dim=q.shape[3], block_q=mask.block_q, block_k=mask.block_k,
                              sinks=sink_k is not None)
    if backend == "masked":
        return masked_attention(q, k, v, mask, sink_k, sink_v, scale=scale)
    if backend == "gather":
        return gather_attention(q, k, v, mask, sink_k, sink_v, scale=scale)
    if backend == "tpu_pallas":
        interpret = jax.default_backend() != "tpu" if interpret is None else interpret
        return tpu_pallas_attention(q, k, v, mask, sink_k, sink_v, scale=scale, interpret=interpret)
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    if backend == "mosaic_gpu":
        return mosaic_gpu_attention(q, k, v, mask, sink_k, sink_v, scale=scale, interpret=interpret)
    return pallas_attention(q, k, v, mask, sink_k, sink_v, scale=scale, interpret=interpret)
