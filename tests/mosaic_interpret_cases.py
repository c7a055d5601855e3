"""The Mosaic GPU kernel's interpret-mode cases, each run in a fresh process by `tests/test_sparse_mosaic_gpu.py`:
`python -m tests.mosaic_interpret_cases CASE` prints one JSON line (max abs error against `masked`, dtypes, races).

Why a process of its own: the interpreter runs each warpgroup on a thread whose barrier waits block a thread
of XLA's CPU client pool, which has as many threads as the host has cores; with two, the other warpgroups'
callbacks starve and the run hangs. A process started with `PJRT_NPROC` (the pool's size, read when the CPU
backend starts) set to `INTERPRET_THREADS` runs them all.
Importing this module changes nothing (the test module takes its inputs helper from here).
"""

from __future__ import annotations

import functools
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jaxsparse.kernels import block_mask_from_selected, masked_attention
from jaxsparse.kernels.pallas_mosaic_gpu import INTERPRET_THREADS, interpret_params, mosaic_gpu_attention

# Rows of a 3 x 6 block map (key block 5 is the partial one when k_len = 330): empty, the partial block
# alone, even and odd counts ending at it, an odd count without it, every block.
ROWS = (
    [[], [5], [4, 5], [1, 3, 5]],
    [[0, 2, 4], [0, 1, 2, 3, 4, 5], [2], [0, 3]],
)


def selected_map(rows_per_head: tuple, num_q_blocks: int, num_k_blocks: int) -> np.ndarray:
    selected = np.zeros((1, len(rows_per_head), num_q_blocks, num_k_blocks), bool)
    for h, rows in enumerate(rows_per_head):
        for i in range(num_q_blocks):
            selected[0, h, i, rows[i % len(rows)]] = True
    return selected


def inputs(dtype, q_len, k_len, sink_len, dim, heads=2, seed=0):
    """q, k, v, sink k, sink v `[1, n, H, D]` (NumPy draws: no compiles)."""
    rng = np.random.default_rng(seed)
    lengths = (q_len, k_len, k_len, sink_len, sink_len)
    return tuple(jnp.asarray(rng.standard_normal((1, n, heads, dim), np.float32)).astype(dtype) for n in lengths)


def max_error(out, reference) -> float:
    return float(np.max(np.abs(np.asarray(out, np.float32) - np.asarray(reference, np.float32))))


def bf16_with_sinks() -> dict:
    """Two compute warpgroups (block_q 128), 64-key blocks in a 4-slot ring (a row of six blocks wraps it),
    head_dim 48 zero-padded to 64, 150 sinks (two whole sink blocks and a partial one), the partial last
    key block (10 of 64 keys) last in its rows; the race detector watches the barrier protocol."""
    from jax._src.pallas.mosaic_gpu.interpret import interpret_pallas_call

    q, k, v, sink_k, sink_v = inputs(jnp.bfloat16, 300, 330, 150, dim=48)
    mask = block_mask_from_selected(jnp.asarray(selected_map(ROWS, 3, 6)), q_len=300, k_len=330)
    kernel = functools.partial(mosaic_gpu_attention, interpret=interpret_params(detect_races=True))
    out = jax.jit(kernel)(q, k, v, mask, sink_k, sink_v)
    return {"dtype": str(out.dtype), "shape_ok": out.shape == q.shape,
            "races": bool(interpret_pallas_call.get_races().races_found),
            "max_abs_error": max_error(out, masked_attention(q, k, v, mask, sink_k, sink_v))}


def f16_one_warpgroup() -> dict:
    """block_q 64 (one compute warpgroup), 128-key blocks, aligned keys (no partial key block), a 3-slot ring,
    no sinks: the empty row outputs 0."""
    q, k, v, _, _ = inputs(jnp.float16, 200, 384, 1, dim=64, heads=1, seed=1)
    rows = ([[], [0, 2], [1], [0, 1, 2]],)
    mask = block_mask_from_selected(jnp.asarray(selected_map(rows, 4, 3)), q_len=200, k_len=384, block_q=64,
                                    block_k=128)
    out = jax.jit(functools.partial(mosaic_gpu_attention, interpret=True, stages=3))(q, k, v, mask)
    return {"dtype": str(out.dtype), "max_abs_error": max_error(out, masked_attention(q, k, v, mask)),
            "empty_row_max": float(jnp.max(jnp.abs(out[0, :64])))}


CASES = {"bf16_with_sinks": bf16_with_sinks, "f16_one_warpgroup": f16_one_warpgroup}

if __name__ == "__main__":
    os.environ.setdefault("PJRT_NPROC", str(INTERPRET_THREADS))  # before the backend starts (importing starts none)
    print(json.dumps(CASES[sys.argv[1]]()))
