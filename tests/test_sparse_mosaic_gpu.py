"""The Pallas Mosaic GPU kernel: interpret-mode runs against the masked reference (jax >= 0.12, with its
race detector), CUDA lowering for an abstract H100 on CPU (every supported jax), argument checks and
where `auto` picks it."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest
from jaxsparse.kernels import block_mask_from_selected, predict_block_mask, resolve_backend
from jaxsparse.kernels.pallas_gpu import TRITON_AVAILABLE
from jaxsparse.kernels.pallas_mosaic_gpu import mosaic_gpu_attention

from tests.gpu_lowering import lower_for_cuda
from tests.mosaic_interpret_cases import inputs

JAX_VERSION = tuple(int(part) for part in jax.__version__.split(".")[:2])
# jax 0.10's Mosaic GPU interpreter has no rule for run_state (the wgmma accumulator carried in registers);
# jax 0.11's lowers each warpgroup's program without handling the wgmma pipeline effect ("Cannot lower jaxpr
# with effects: _WGMMAPipelineEffect"). The kernel lowers on both (the lowering tests below).
INTERPRET_SKIP = pytest.mark.skipif(
    JAX_VERSION < (0, 12), reason=f"jax {jax.__version__}: its Mosaic GPU interpret mode cannot run wgmma kernels "
    "(0.10: no run_state rule; 0.11: the wgmma pipeline effect does not lower); runs with jax >= 0.12")
TRITON = "pallas" if TRITON_AVAILABLE else "gather"

def _interpret_case(name: str) -> dict:
    """A case of `tests/mosaic_interpret_cases.py`, in a fresh process (why: that module's docstring)."""
    root = Path(__file__).parents[1]
    done = subprocess.run([sys.executable, "-m", "tests.mosaic_interpret_cases", name], cwd=root, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@INTERPRET_SKIP
def test_mosaic_gpu_interpret_bf16_with_sinks_matches_masked():
    # two warpgroups, a wrapping 4-slot ring, padded head_dim, partial sink and key blocks, race detector on
    result = _interpret_case("bf16_with_sinks")
    assert result["dtype"] == "bfloat16" and result["shape_ok"] and not result["races"]
    assert result["max_abs_error"] <= 2e-2


@INTERPRET_SKIP
def test_mosaic_gpu_interpret_f16_one_warpgroup_no_sinks_matches_masked():
    # one warpgroup, 128-key blocks, aligned keys, no sinks: the empty row outputs 0
    result = _interpret_case("f16_one_warpgroup")
    assert result["dtype"] == "float16" and result["max_abs_error"] <= 2e-2
    assert result["empty_row_max"] == 0.0


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float16])
def test_mosaic_gpu_lowers_for_cuda(dtype):
    # The mask is predicted in the same program: the counts (trip counts) and indices are data.
    q, k, v, sink_k, sink_v = inputs(dtype, 300, 330, 40, dim=64)

    def attention(q, k, v, sink_k, sink_v):
        return mosaic_gpu_attention(q, k, v, predict_block_mask(q, k, sparsity=0.5, cdf_threshold=0.7), sink_k, sink_v)

    text = lower_for_cuda(attention, q, k, v, sink_k, sink_v)
    assert "custom_call @mosaic_gpu" in text
    assert "triton" not in text


def test_mosaic_gpu_variants_lower_for_cuda():
    # One compute warpgroup (block_q 64), 128-key blocks, 3 ring slots, head_dim 128, no sinks.
    q, k, v, _, _ = inputs(jnp.bfloat16, 300, 330, 1, dim=128)

    def attention(q, k, v):
        mask = predict_block_mask(q, k, sparsity=0.5, block_q=64, block_k=128)
        return mosaic_gpu_attention(q, k, v, mask, stages=3)

    assert "custom_call @mosaic_gpu" in lower_for_cuda(attention, q, k, v)


def test_mosaic_gpu_rejects_bad_arguments():
    q, k, v, _, _ = inputs(jnp.bfloat16, 300, 330, 1, dim=64)
    mask = block_mask_from_selected(jnp.ones((1, 2, 3, 6), bool), q_len=300, k_len=330)
    with pytest.raises(ValueError, match="inputs must be bfloat16 or float16 .*got float32"):
        mosaic_gpu_attention(q.astype(jnp.float32), k.astype(jnp.float32), v.astype(jnp.float32), mask)
    odd = block_mask_from_selected(jnp.ones((1, 2, 4, 6), bool), q_len=300, k_len=330, block_q=96)
    with pytest.raises(ValueError, match=r"mask.block_q must be one of \(64, 128, 256\), got 96"):
        mosaic_gpu_attention(q, k, v, odd)
    fine = block_mask_from_selected(jnp.ones((1, 2, 3, 11), bool), q_len=300, k_len=330, block_k=32)
    with pytest.raises(ValueError, match="mask.block_k must be a positive multiple of 64, got 32"):
        mosaic_gpu_attention(q, k, v, fine)
    with pytest.raises(ValueError, match="stages must be an int >= 2, got 1"):
        mosaic_gpu_attention(q, k, v, mask, stages=1)


def test_mosaic_gpu_auto_backend_on_hopper_only():
    hopper = functools.partial(resolve_backend, "auto", platform="gpu", compute_capability="9.0")
    assert hopper(jnp.bfloat16) == "mosaic_gpu" and hopper(jnp.float16) == "mosaic_gpu"
    assert hopper(jnp.float32) == TRITON  # wgmma takes 16-bit operands: fp32 stays on the Triton kernel
    assert hopper(jnp.bfloat16, block_k=32) == TRITON  # blocks the kernel does not take
    assert hopper(jnp.bfloat16, head_dim=256, block_k=512) == TRITON  # its ring would not fit shared memory
    for other in ("8.0", "8.9", "10.0", "12.0"):  # no wgmma before Hopper; Blackwell has tcgen05 instead
        assert resolve_backend("auto", jnp.bfloat16, "gpu", compute_capability=other) == TRITON
    assert resolve_backend("mosaic_gpu", jnp.float32, "cpu") == "mosaic_gpu"  # explicit: as given
