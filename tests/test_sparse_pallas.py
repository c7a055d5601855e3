"""The Pallas Triton kernel: interpreter runs against the masked reference, and CUDA lowering on CPU."""

from __future__ import annotations

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxsparse.kernels import (
    block_mask_from_selected,
    masked_attention,
    pallas_attention,
    predict_block_mask,
    resolve_backend,
)
from jaxsparse.kernels.pallas_gpu import TRITON_AVAILABLE

from tests.gpu_lowering import lower_for_cuda
from tests.mosaic_interpret_cases import ROWS, selected_map  # the block rows both GPU kernels are tested on


def _aligned() -> np.ndarray:
    """A 3 x 5 block map for k_len = 320 (no partial key block) with counts 0 to 5."""
    rows = ([[], [4], [0, 1, 2], [0, 1, 2, 3, 4]], [[1, 3], [2], [0, 1, 2, 3], [3, 4]])
    return selected_map(rows, 3, 5)


def _inputs(dtype, q_len=300, k_len=330, sink_len=7, heads=2, dim=48, seed=0):
    """q `[1, q_len, H, D]`, k, v `[1, k_len, H, D]`, sink k, v `[1, sink_len, H, D]` (NumPy draws: no compiles)."""
    rng = np.random.default_rng(seed)
    lengths = (q_len, k_len, k_len, sink_len, sink_len)
    return tuple(jnp.asarray(rng.standard_normal((1, n, heads, dim), np.float32)).astype(dtype) for n in lengths)


def _assert_close(out, reference, atol):
    np.testing.assert_allclose(np.asarray(out, np.float32), np.asarray(reference, np.float32), atol=atol, rtol=0)


def test_sparse_pallas_interpret_pairs_of_blocks_match_masked():
    # Two 64-key blocks per step: odd counts leave a masked half tile, the partial key block (10 of
    # 64 keys valid) is last in its row, 150 sinks are one full 128-key tile plus a masked partial one.
    q, k, v, sink_k, sink_v = _inputs(jnp.float32, sink_len=150)
    mask = block_mask_from_selected(jnp.asarray(selected_map(ROWS, 3, 6)), q_len=300, k_len=330)
    out = jax.jit(functools.partial(pallas_attention, interpret=True, blocks_per_step=2))(q, k, v, mask, sink_k, sink_v)
    assert out.dtype == jnp.float32
    _assert_close(out, masked_attention(q, k, v, mask, sink_k, sink_v), 1e-5)


def test_sparse_pallas_interpret_bf16_single_blocks_match_masked():
    # One block per step, bf16, 7 sinks, no empty row: every row runs its last, masked step.
    q, k, v, sink_k, sink_v = _inputs(jnp.bfloat16)
    rows = tuple([row for row in head if row] for head in ROWS)
    mask = block_mask_from_selected(jnp.asarray(selected_map(rows, 3, 6)), q_len=300, k_len=330)
    out = jax.jit(functools.partial(pallas_attention, interpret=True, blocks_per_step=1))(q, k, v, mask, sink_k, sink_v)
    assert out.dtype == jnp.bfloat16
    _assert_close(out, masked_attention(q, k, v, mask, sink_k, sink_v), 2e-2)


def test_sparse_pallas_interpret_bf16_compute_only_when_asked():
    # f32 inputs computed in bf16 on request (four blocks per step, aligned keys, an empty row, no
    # sinks): the f32 output matches the reference on bf16-rounded inputs, and differs from the f32 one.
    q, k, v, _, _ = _inputs(jnp.float32, k_len=320)
    mask = block_mask_from_selected(jnp.asarray(_aligned()), q_len=300, k_len=320)
    kernel = jax.jit(functools.partial(pallas_attention, interpret=True, blocks_per_step=4,
                                       compute_dtype=jnp.bfloat16))
    out = kernel(q, k, v, mask)
    assert out.dtype == jnp.float32
    rounded = (x.astype(jnp.bfloat16).astype(jnp.float32) for x in (q, k, v))
    _assert_close(out, masked_attention(*rounded, mask), 2e-2)
    assert float(jnp.max(jnp.abs(out - masked_attention(q, k, v, mask)))) > 1e-4  # really bf16
    assert float(jnp.max(jnp.abs(out[0, :128, 0]))) == 0.0  # the empty row (no sinks) outputs 0


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float32])
def test_sparse_pallas_lowers_to_triton_for_cuda(dtype):
    q, k, v, sink_k, sink_v = _inputs(dtype, dim=64)

    def attention(q, k, v, sink_k, sink_v):  # the mask is predicted in the same program: data-dependent counts
        return pallas_attention(q, k, v, predict_block_mask(q, k, sparsity=0.5, cdf_threshold=0.7), sink_k, sink_v)

    text = lower_for_cuda(attention, q, k, v, sink_k, sink_v)
    assert "__gpu$xla.gpu.triton" in text
    assert "mosaic_gpu" not in text
    # The launch parameters of the tuned table: head_dim 64, 128-key tiles.
    warps, stages = (4, 3) if dtype == jnp.bfloat16 else (4, 2)
    assert re.search(rf"num_stages = {stages} : i32", text) and re.search(rf"num_warps = {warps} : i32", text)


@pytest.mark.parametrize(
    ("blocks_per_step", "num_warps", "num_stages", "compute_dtype"),
    [(1, 8, 4, None), (4, 4, 1, None), (2, 8, 2, jnp.bfloat16)],
)
def test_sparse_pallas_variantslower_for_cuda(blocks_per_step, num_warps, num_stages, compute_dtype):
    # Every variant the device sweep times must lower: tile of 64/128/256 keys, given launch
    # parameters, and f32 inputs with bf16 compute (then the kernel's operands are bf16).
    q, k, v, sink_k, sink_v = _inputs(jnp.float32, dim=64, sink_len=70)

    def attention(q, k, v, sink_k, sink_v):
        return pallas_attention(q, k, v, predict_block_mask(q, k, sparsity=0.5), sink_k, sink_v,
                                blocks_per_step=blocks_per_step, num_warps=num_warps, num_stages=num_stages,
                                compute_dtype=compute_dtype)

    text = lower_for_cuda(attention, q, k, v, sink_k, sink_v)
    assert "__gpu$xla.gpu.triton" in text
    assert f"num_stages = {num_stages} : i32" in text and f"num_warps = {num_warps} : i32" in text
    if compute_dtype is not None:
        assert "tensor<1x384x2x64xbf16>" in text  # the padded q operand of the custom call


def test_sparse_pallas_rejects_bad_arguments():
    q, k, v, _, _ = _inputs(jnp.float32)
    mask = block_mask_from_selected(jnp.ones((1, 2, 4, 6), bool), q_len=300, k_len=330, block_q=96, block_k=64)
    with pytest.raises(ValueError, match="mask.block_q must be a power of two >= 16, got 96"):
        pallas_attention(q, k, v, mask, interpret=True)
    mask = block_mask_from_selected(jnp.ones((1, 2, 3, 6), bool), q_len=300, k_len=330)
    with pytest.raises(ValueError, match="blocks_per_step must be a power of two >= 1, got 3"):
        pallas_attention(q, k, v, mask, interpret=True, blocks_per_step=3)
    with pytest.raises(ValueError, match="compute_dtype must be None, bfloat16 or float16, got"):
        pallas_attention(q, k, v, mask, interpret=True, compute_dtype=jnp.int8)


def test_sparse_pallas_auto_backend():
    assert resolve_backend("auto", jnp.bfloat16, "gpu") == ("pallas" if TRITON_AVAILABLE else "gather")
    assert resolve_backend("auto", jnp.float32, "gpu") == ("pallas" if TRITON_AVAILABLE else "gather")
    assert resolve_backend("auto", jnp.float64, "gpu") == "gather"  # the kernel has no fp64 path
    assert resolve_backend("auto", jnp.bfloat16, "cpu") == "gather"
    assert resolve_backend("pallas", jnp.float32, "cpu") == "pallas"
