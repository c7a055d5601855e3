"""The Pallas TPU (Mosaic) kernel: TPU interpret mode against the masked reference, its index maps, and its
lowering for a TPU on a host without one."""

from __future__ import annotations

import functools
import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.experimental.pallas import tpu as pltpu
from jax.sharding import AbstractDevice, AbstractMesh, AxisType, use_abstract_mesh
from jaxsparse.kernels import (
    BACKENDS,
    block_mask_from_selected,
    block_sparse_attention,
    masked_attention,
    predict_block_mask,
    resolve_backend,
    tpu_pallas_attention,
)
from jaxsparse.kernels.pallas_tpu import kept_step, kv_slot

from jaxsparse.attention import SparseConfig

# TPU interpret mode: simulated HBM/VMEM with the pipeline's copies (a block is copied in only when its
# indices change), out-of-bounds block reads raise, uninitialised memory reads NaN, and the rows (the
# "parallel" grid axis) run in a random order, so every row must be self-contained.
TPU_INTERPRET = pltpu.InterpretParams(random_seed=0)

# One set of shapes for every kernel run: 300 queries (3 blocks of 128, the last with 44), 330 keys
# (6 blocks of 64, the last with 10: the partial block), 150 sinks (two sink tiles of 128 with
# max_sink_tile=128, the second with 22), 2 heads of VGGT's head_dim 64.
Q_LEN, K_LEN, SINK_LEN, HEADS, DIM = 300, 330, 150, 2, 64
SINK_TILE = 128
# Rows of the 3 x 6 block map per head: empty, one block (the partial one), an even and an odd count
# ending at the partial block, an odd count without it, every block, one block, two blocks.
ROWS = (
    [[], [5], [4, 5], [1, 3, 5]],
    [[0, 2, 4], [0, 1, 2, 3, 4, 5], [2], [0, 3]],
)
# |kernel - masked| bounds. float32: both compute in float32 (the kernel's dots at HIGHEST) and differ only in
# the order of the sums: a few ulps of outputs of magnitude <= 2.3 (ulp 2.4e-7; observed <= 4.1e-7).
# bfloat16: the reference computes in float32 from the same bf16 inputs and rounds once; the kernel also rounds
# its probabilities to bf16 for the PV dot (relative 2^-9 each) and rounds the output: one bf16 ulp of the
# output plus that, so atol 2^-8 and rtol 2^-7 (two ulps).
TOLERANCE = {"float32": {"atol": 2e-6, "rtol": 0.0}, "bfloat16": {"atol": 2.0**-8, "rtol": 2.0**-7}}


def rows_map(rows_per_head=ROWS, num_q_blocks: int = 3, num_k_blocks: int = 6) -> np.ndarray:
    selected = np.zeros((1, len(rows_per_head), num_q_blocks, num_k_blocks), bool)
    for h, rows in enumerate(rows_per_head):
        for i in range(num_q_blocks):
            selected[0, h, i, rows[i % len(rows)]] = True
    return selected


def random_map(seed: int, num_k_blocks: int = 6) -> np.ndarray:
    """Random counts 0..nK per row, random blocks (NumPy draws: no compiles)."""
    rng = np.random.default_rng(seed)
    scores = rng.random((1, HEADS, 3, num_k_blocks))
    counts = rng.integers(0, num_k_blocks + 1, (1, HEADS, 3, 1))
    return np.argsort(np.argsort(-scores, axis=-1), axis=-1) < counts


@functools.cache
def inputs(dtype: str) -> tuple[jax.Array, ...]:
    """q `[1, 300, 2, 64]`, k, v `[1, 330, 2, 64]`, sink k, v `[1, 150, 2, 64]`."""
    rng = np.random.default_rng(0)
    lengths = (Q_LEN, K_LEN, K_LEN, SINK_LEN, SINK_LEN)
    return tuple(jnp.asarray(rng.standard_normal((1, n, HEADS, DIM), np.float32)).astype(dtype) for n in lengths)


# name: (dtype, sinks, block map [1, heads, nQ, nK], block_k, kernel options). The maps are data: cases that share
# dtype, sinks, heads, block_k and options share one compiled program.
CASES = {
    "f32 rows 0/1/several, partial blocks": ("float32", False, rows_map(), 64, {}),
    "f32 rows + 150 sinks": ("float32", True, rows_map(), 64, {}),
    "f32 random counts": ("float32", False, random_map(1), 64, {}),
    "f32 random counts + sinks": ("float32", True, random_map(2), 64, {}),
    "bf16 rows 0/1/several": ("bfloat16", False, rows_map(), 64, {}),
    "bf16 rows + 150 sinks": ("bfloat16", True, rows_map(), 64, {}),
    "bf16 random counts + sinks": ("bfloat16", True, random_map(3), 64, {}),
    # block_k 128: one mask block per 128-lane step (the last of 3 blocks holds 74 keys)
    "f32 block_k 128 random + sinks": ("float32", True, random_map(4, num_k_blocks=3), 128, {}),
    # four 64-key blocks per step (tails of 1..3 slots past the count) and, with one head, the 3 rows split over
    # 2 pallas_calls of 2 rows (tables of 2 x 8 slots + 2 counts + the offset: 76 bytes), the last row padding
    "f32 4 blocks/step, 1 head, 2 calls": ("float32", True, random_map(5)[:, :1], 64,
                                           {"blocks_per_step": 4, "smem_bytes": 76}),
}


def run_case(name: str) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(kernel output, masked reference, block map) of case `name` in TPU interpret mode."""
    dtype, with_sinks, selected, block_k, options = CASES[name]
    q, k, v, sink_k, sink_v = (x[:, :, : selected.shape[1]] for x in inputs(dtype))
    sinks = (sink_k, sink_v) if with_sinks else ()
    mask = block_mask_from_selected(jnp.asarray(selected), q_len=Q_LEN, k_len=K_LEN, block_k=block_k)
    kernel = functools.partial(tpu_pallas_attention, interpret=TPU_INTERPRET, max_sink_tile=SINK_TILE, **options)
    return kernel(q, k, v, mask, *sinks), masked_attention(q, k, v, mask, *sinks), selected


@pytest.mark.parametrize("name", list(CASES))
def test_sparse_pallas_tpu_interpret_matches_masked(name):
    out, reference, selected = run_case(name)
    dtype, with_sinks = CASES[name][:2]
    assert out.dtype == reference.dtype == jnp.dtype(dtype) and out.shape == reference.shape
    np.testing.assert_allclose(np.asarray(out, np.float32), np.asarray(reference, np.float32), **TOLERANCE[dtype])
    empty = ~selected.any(-1)[0]  # [H, nQ]
    if not with_sinks and empty.any():  # a row that sees no key outputs exactly 0
        h, i = np.argwhere(empty)[0]
        assert float(jnp.max(jnp.abs(out[0, 128 * i : 128 * (i + 1), h]))) == 0.0


def test_sparse_pallas_tpu_through_block_sparse_attention():
    # The public dispatch off a TPU runs the kernel in the Pallas interpreter (interpret=None -> True).
    q, k, v, sink_k, sink_v = inputs("float32")
    mask = block_mask_from_selected(jnp.asarray(random_map(6)), q_len=Q_LEN, k_len=K_LEN)
    out = block_sparse_attention(q, k, v, mask, sink_k=sink_k, sink_v=sink_v, backend="tpu_pallas")
    np.testing.assert_allclose(out, masked_attention(q, k, v, mask, sink_k, sink_v), **TOLERANCE["float32"])


def test_sparse_pallas_tpu_global_attention_matches_fixture():
    # The model path (special tokens as sinks, the predicted mask) on the first golden case of the upstream code,
    # at the tolerance of the other backends' fixture test (tests/test_sparse_attention.py).
    from jaxsparse.attention import TokenLayout, global_attention
    from tests.sparse_cases import case_params, load_case

    case = load_case(case_params()[0].values[0])
    layout = TokenLayout(case.frames, case.special, case.patch)
    config = SparseConfig(sparsity=case.rho, cdf_threshold=case.tau, pooling=case.pooling, backend="tpu_pallas")
    out, stats = jax.jit(lambda q, k, v: global_attention(q, k, v, layout, config))(*case.qkv())
    np.testing.assert_allclose(np.asarray(out), case["out_ideal"].transpose(0, 2, 1, 3), atol=2e-5, rtol=1e-4)
    assert np.float32(stats["block_sparsity"]) == np.float32(case["sparsity_patch"])


@pytest.mark.parametrize(("blocks_per_step", "sink_steps"), [(1, 0), (2, 2), (4, 1)])
def test_sparse_pallas_tpu_index_maps_fetch_each_kept_block_once(blocks_per_step, sink_steps):
    # The K/V index maps over one row's grid steps: kept steps read the row's slots in order, each exactly once;
    # sink steps read the first kept step's slots (prefetched during the sinks) and steps past the count repeat
    # the last kept step's (no new block, so the pipeline issues no DMA).
    cap = 7
    kept_steps = -(-cap // blocks_per_step)
    for count in range(cap + 1):
        per_step = [tuple(int(kv_slot(j, count, g, sink_steps=sink_steps, blocks_per_step=blocks_per_step))
                          for g in range(blocks_per_step)) for j in range(sink_steps + kept_steps)]
        steps = -(-count // blocks_per_step)
        kept = per_step[sink_steps : sink_steps + steps]
        assert sorted({slot for step in kept for slot in step}) == list(range(count))
        assert all(step == tuple(min(t * blocks_per_step + g, count - 1) for g in range(blocks_per_step))
                   for t, step in enumerate(kept))
        first = per_step[sink_steps]
        assert per_step[:sink_steps] == [first] * sink_steps
        last = per_step[sink_steps + max(steps, 1) - 1]
        assert per_step[sink_steps + max(steps, 1) - 1 :] == [last] * (kept_steps - max(steps, 1) + 1)
        if count == 0:
            assert set(per_step) == {(0,) * blocks_per_step}
        assert int(kept_step(sink_steps + kept_steps - 1, count, sink_steps=sink_steps,
                             blocks_per_step=blocks_per_step)) == max(steps - 1, 0)


def test_sparse_pallas_tpu_rejects_bad_arguments():
    q, k, v, _, _ = inputs("float32")
    mask = block_mask_from_selected(jnp.asarray(rows_map()), q_len=Q_LEN, k_len=K_LEN)
    with pytest.raises(ValueError, match="inputs must be bfloat16 or float32 on TPU, got float16"):
        tpu_pallas_attention(*(x.astype(jnp.float16) for x in (q, k, v)), mask, interpret=True)
    with pytest.raises(ValueError, match=r"blocks_per_step x mask.block_k must be a positive multiple of 128 keys"):
        tpu_pallas_attention(q, k, v, mask, interpret=True, blocks_per_step=1)
    with pytest.raises(ValueError, match="max_sink_tile must be a positive multiple of 128, got 100"):
        tpu_pallas_attention(q, k, v, mask, interpret=True, max_sink_tile=100)
    odd = block_mask_from_selected(jnp.ones((1, HEADS, 3, 6), bool), q_len=Q_LEN, k_len=K_LEN, block_q=100)
    with pytest.raises(ValueError, match=r"mask.block_q must be a multiple of 8 \(the TPU sublane tile of float32\)"):
        tpu_pallas_attention(q, k, v, odd, interpret=True)
    with pytest.raises(ValueError, match="smem_bytes must hold one row's table"):
        tpu_pallas_attention(q, k, v, mask, interpret=True, smem_bytes=8)


def test_sparse_pallas_tpu_backend_selection():
    assert "tpu_pallas" in BACKENDS
    assert resolve_backend("auto", jnp.bfloat16, "tpu") == "tpu_pallas"
    assert resolve_backend("auto", jnp.float32, "tpu") == "tpu_pallas"
    assert resolve_backend("auto", jnp.float16, "tpu") == "gather"  # no f16 path on TPU
    assert resolve_backend("auto", jnp.float32, "cpu") == "gather"
    assert resolve_backend("tpu_pallas", jnp.float32, "cpu") == "tpu_pallas"
    assert SparseConfig(sparsity=0.5, backend="tpu_pallas").backend == "tpu_pallas"


def test_sparse_pallas_tpu_memory_estimate_knows_the_platform():
    import jaxsparse
    from jaxsparse import memory, models

    # A sparse layer's block mask on TPU holds the kernel's scalar-prefetch copy of the indices too: 4 bytes per
    # block pair more (the mask is below the estimate's peak at sizes a test can afford, so the part itself).
    cfg = models.spec("vggt").preset("small")
    tokens, sparse = 4 * 81, jaxsparse.SparseConfig(sparsity=0.5)
    pairs = cfg.num_heads * -(-tokens // 128) * -(-tokens // 64)
    on = {platform: memory._mask_bytes(cfg, tokens, tokens, sparse, platform) for platform in ("cpu", "gpu", "tpu")}
    assert on["cpu"] == on["gpu"] and on["tpu"] - on["gpu"] == 4 * pairs
    assert memory._mask_bytes(cfg, tokens, tokens, None, "tpu") == 0  # dense


# --------------------------------------------------------------------------------------------------
# Lowering for a TPU without one: Pallas lowers the kernel to Mosaic MLIR and wraps it in a tpu_custom_call;
# Mosaic's own compilation (layouts, VMEM allocation) happens in libtpu at compile time, not here.

TARGET = AbstractDevice(device_kind="TPU v5 lite", num_cores=1, platform="tpu")


def _mosaic_kernels(lowered) -> list[str]:
    """The Mosaic MLIR modules of the tpu_custom_calls of a lowered program, as text."""
    from jax._src.interpreters import mlir
    from jax._src.lib.mlir import ir, passmanager
    from jax.experimental.mosaic.dialects import tpu

    configs = []

    def walk(operation):
        for region in operation.regions:
            for block in region.blocks:
                for op in block.operations:
                    attributes = op.operation.attributes
                    if (op.operation.name == "stablehlo.custom_call"
                            and ir.StringAttr(attributes["call_target_name"]).value == "tpu_custom_call"):
                        configs.append(json.loads(ir.StringAttr(attributes["backend_config"]).value))
                    walk(op.operation)

    walk(lowered.compiler_ir("stablehlo").operation)
    import base64

    texts = []
    context = mlir.make_ir_context()
    tpu.register_dialect(context)
    context.allow_unregistered_dialects = True  # the serialised module's version marker dialect
    with context, ir.Location.unknown():
        for config in configs:
            module = ir.Module.parse(base64.b64decode(config["custom_call_config"]["body"]))
            passmanager.PassManager.parse("builtin.module(mosaic-serde{serialize=false})").run(module.operation)
            texts.append(str(module))
    return texts


@pytest.mark.parametrize("dtype", ["bfloat16", "float32"])
def test_sparse_pallas_tpu_lowers_to_mosaic_for_tpu(dtype):
    q = jax.ShapeDtypeStruct((1, Q_LEN, HEADS, DIM), dtype)
    k = jax.ShapeDtypeStruct((1, K_LEN, HEADS, DIM), dtype)
    sinks = jax.ShapeDtypeStruct((1, 7, HEADS, DIM), dtype)

    def attention(q, k, v, sink_k, sink_v):  # the mask is predicted in the same program: data-dependent counts
        return tpu_pallas_attention(q, k, v, predict_block_mask(q, k, sparsity=0.5, cdf_threshold=0.7), sink_k, sink_v)

    mesh = AbstractMesh((1,), ("x",), axis_types=(AxisType.Explicit,), abstract_device=TARGET)
    with use_abstract_mesh(mesh):
        lowered = jax.jit(attention).trace(q, k, k, sinks, sinks).lower(lowering_platforms=("tpu",))
    assert "custom_call @tpu_custom_call" in lowered.as_text()
    (kernel,) = _mosaic_kernels(lowered)
    # grid (rows = B*H*nQ = 6, 1 sink step + 3 kept steps of two 64-key blocks), 3 scalar-prefetch tables in SMEM
    assert "iteration_bounds = array<i64: 6, 4>" in kernel and "scalar_prefetch = 3" in kernel
    assert "dimension_semantics = [#tpu.dimension_semantics<parallel>, #tpu.dimension_semantics<arbitrary>]" in kernel
    assert re.search(r"memref<36xi32, #tpu.memory_space<smem>>", kernel)  # 6 rows x 6 slots, 1-D (no SMEM padding)
    short = "bf16" if dtype == "bfloat16" else "f32"
    # two 64-key blocks joined on the sublane axis, then one [128, 128] logits tile (full lanes); both dots take
    # operands in the input dtype (the probabilities rounded to it) and accumulate in float32
    tile, rows = f"vector<64x64x{short}>", f"vector<128x64x{short}>"
    assert re.search(rf"tpu.concatenate [^\n]*: {tile}, {tile} -> {rows}", kernel)
    assert re.search(rf"tpu.matmul [^\n]*: {rows}, {rows}, vector<128x128xf32>", kernel)  # q . k
    assert re.search(rf"tpu.matmul [^\n]*: vector<128x128x{short}>, {rows}, vector<128x64xf32>", kernel)  # p . v
    # float32 dots at HIGHEST (Mosaic's fp32 contraction; printed `#tpu.contract_precision<fp32>` by jax 0.10, as a
    # `precision = fp32` property by 0.12); bf16 dots at the default (one MXU pass)
    matmuls = re.findall(r"tpu.matmul [^\n]*", kernel)
    precise = [bool(re.search(r"precision = (#tpu.contract_precision<)?fp32", line)) for line in matmuls]
    assert len(matmuls) >= 2 and all(p == (dtype == "float32") for p in precise)


def test_sparse_pallas_tpu_bench_attention_runs_interpreted(capsys):
    # `jaxsparse bench attention --backend tpu_pallas,gather` end to end off a TPU, at a tiny size: the kernel runs
    # in the Pallas interpreter, says so, and matches the masked reference on the benchmark's own mask.
    from jaxsparse.cli import main

    main(["bench", "attention", "--backend", "tpu_pallas,gather", "--tokens", "256", "--heads", "1", "--head-dim",
          "64", "--sparsity", "0.5", "--repeats", "1", "--json"])
    records = {r["backend"]: r for r in json.loads(capsys.readouterr().out)}
    kernel = records["tpu_pallas"]
    assert kernel["interpret"] is True and kernel["skipped"] is None and kernel["seconds"] > 0
    assert kernel["block_k"] == 64 and kernel["block_sparsity"] == 0.5
    assert kernel["max_abs_error_vs_masked"] < 1e-5
    assert records["gather"]["interpret"] is False and records["gather"]["seconds"] > 0
