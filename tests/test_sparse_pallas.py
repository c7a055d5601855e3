"""The Pallas Triton kernel: interpreter runs against the masked reference, and CUDA lowering on CPU."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxsparse.kernels import (
    block_mask_from_selected,
    masked_attention,
    pallas_attention,
    predict_block_mask,
)


def _inputs(dtype, q_len=300, k_len=330, sink_len=7, heads=2, dim=48, seed=0):
    keys = jax.random.split(jax.random.key(seed), 5)
    q = jax.random.normal(keys[0], (1, q_len, heads, dim), dtype)
    k, v = (jax.random.normal(key, (1, k_len, heads, dim), dtype) for key in keys[1:3])
    sink_k, sink_v = (jax.random.normal(key, (1, sink_len, heads, dim), dtype) for key in keys[3:])
    return q, k, v, sink_k, sink_v


@pytest.mark.parametrize(("dtype", "atol"), [(jnp.float32, 1e-5), (jnp.bfloat16, 2e-2)])
def test_sparse_pallas_interpret_matches_masked(dtype, atol):
    # head_dim 48 (padded to 64 in the kernel), partial last query/key blocks, variable counts with an
    # empty row, and sink keys joined into the same softmax.
    q, k, v, sink_k, sink_v = _inputs(dtype)
    selected = np.random.default_rng(1).random((1, 2, 3, 6)) < 0.5
    selected[0, 0, 0] = False
    selected[0, 1, 2] = True
    mask = block_mask_from_selected(jnp.asarray(selected), q_len=300, k_len=330, block_q=128, block_k=64)
    for sinks in ((sink_k, sink_v), (None, None)):
        out = jax.jit(functools.partial(pallas_attention, interpret=True))(q, k, v, mask, *sinks)
        reference = masked_attention(q, k, v, mask, *sinks)
        assert out.dtype == dtype
        np.testing.assert_allclose(
            np.asarray(out, np.float32), np.asarray(reference, np.float32), atol=atol, rtol=0
        )
    assert float(jnp.max(jnp.abs(out[0, :128, 0]))) == 0.0  # the empty row without sinks


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float32])
def test_sparse_pallas_lowers_to_triton_for_cuda(dtype):
    q, k, v, sink_k, sink_v = _inputs(dtype, dim=64)
    mask = predict_block_mask(q, k, sparsity=0.5, cdf_threshold=0.7)  # data-dependent counts
    kernel = functools.partial(pallas_attention, interpret=False)
    lowered = jax.jit(kernel).trace(q, k, v, mask, sink_k, sink_v).lower(lowering_platforms=("cuda",))
    text = lowered.as_text()
    assert "__gpu$xla.gpu.triton" in text
    assert "mosaic_gpu" not in text


def test_sparse_pallas_rejects_block_sizes_triton_cannot_tile():
    q, k, v, _, _ = _inputs(jnp.float32)
    mask = predict_block_mask(q, k, sparsity=0.5, block_q=96, block_k=64)
    with pytest.raises(ValueError, match="mask.block_q must be a power of two >= 16, got 96"):
        pallas_attention(q, k, v, mask, interpret=True)
