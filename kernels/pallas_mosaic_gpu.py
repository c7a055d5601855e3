"""Block-sparse flash attention as a Pallas Mosaic GPU kernel (Hopper: TMA, wgmma, warp specialisation).

One CTA per (query block, head, batch) of the mask, three warpgroups, laid out as jax's Hopper flash
attention (`jax.experimental.pallas.ops.gpu.attention_mgpu`) lays out dense attention:

- a memory warpgroup walks the row's key blocks, first the sink (special-token) blocks, then the row's
  selected key blocks, reading each selected block's index from the mask (a scalar load from global
  memory) and TMA-copying that block of K and of V into a ring of `stages` shared-memory slots. The
  row's count is the trip count of its loop (runtime data); a slot is refilled once both compute
  warpgroups released it (one "free" barrier per slot and operand);
- two compute warpgroups each hold 64 of the query block's rows (a 128-row mask block is split in
  two; both halves attend to the same selected blocks, so they consume the same ring) and run the
  online softmax in registers: S = Q K^T and O += P V as wgmma with float32 accumulators, softmax
  statistics in float32, base-2 exponentials with the scale folded in. A "turn" barrier staggers
  the two warpgroups so that one's softmax overlaps the other's matrix multiplications.

Masking is static where it can be: the sink steps are unmasked but for a partial last sink block,
and as a row's indices ascend only its last kept block can be the sequence's partial last key block,
so every kept step but the last runs unmasked and the last one (a `lax.cond`: rows may be empty)
masks the keys past `k_len`. A row with no key (count 0, no sinks) outputs 0.
`masked_attention` in `jaxsparse.kernels.reference` is the reference it is tested against.

Inputs are bfloat16 or float16 (wgmma operands); head_dim is zero-padded to a multiple of 64 (the
128-byte swizzle of a 2-byte row); the mask's blocks must be multiples of 64 rows (block_q 64, 128 or
256: one or two compute warpgroups of 64 or 128 rows). Needs an sm_90 GPU (wgmma exists on Hopper
only); off a GPU it runs in Pallas' Mosaic GPU interpret mode (`interpret=True`). That interpreter runs each
warpgroup on a thread whose barrier waits block a thread of XLA's CPU client pool, which has as many threads as
the host has cores: on a host with fewer than `INTERPRET_THREADS` cores, start the process with
`PJRT_NPROC=8` (read when the CPU backend starts), or a run can hang.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jaxsparse.kernels.common import check_mask, check_qkv, check_sinks
from jaxsparse.kernels.mask import BlockMask

try:
    from jax.experimental.pallas import mosaic_gpu as plgpu
except ImportError:  # pragma: no cover - depends on the installed jax
    plgpu = None
MOSAIC_GPU_AVAILABLE = plgpu is not None

SUPPORTED_DTYPES = (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
HEAD_DIM_ALIGN = 64  # 64 two-byte values fill one 128-byte swizzled row
SWIZZLE_BYTES = 128
BLOCK_Q_SIZES = (64, 128, 256)
BLOCK_K_ALIGN = 64
SMEM_BYTES = 227 << 10  # shared memory one CTA may use on an H100
COMPUTE_REGISTERS, MEMORY_REGISTERS = 232, 40  # per thread, as jax's Hopper attention splits them
INTERPRET_THREADS = 8  # XLA CPU pool threads the interpreter needs (module docstring): 3 warpgroups + callbacks


@dataclasses.dataclass(frozen=True)
class _Plan:
    """Static shape of one kernel launch."""

    rows: int  # query rows of a compute warpgroup
    compute_wgs: int
    block_k: int
    head_dim: int  # padded
    dtype: jnp.dtype
    qk_scale: float  # softmax scale times log2(e)
    k_len: int
    sink_steps: int
    sink_rest: int  # valid keys of the last sink block (block_k when it is full)
    stages: int


def unsupported_reason(dtype, head_dim: int, block_q: int, block_k: int, stages: int = 0) -> str | None:
    """Why this kernel cannot run inputs of `dtype` with `head_dim` on a mask of these blocks (None: it can)."""
    if not MOSAIC_GPU_AVAILABLE:
        return f"this jax ({jax.__version__}) has no Pallas Mosaic GPU backend"
    if jnp.dtype(dtype) not in SUPPORTED_DTYPES:
        return f"inputs must be bfloat16 or float16 (wgmma operands), got {jnp.dtype(dtype)}"
    if block_q not in BLOCK_Q_SIZES:
        return f"mask.block_q must be one of {BLOCK_Q_SIZES}, got {block_q}"
    if block_k % BLOCK_K_ALIGN or block_k <= 0:
        return f"mask.block_k must be a positive multiple of {BLOCK_K_ALIGN}, got {block_k}"
    stages = stages or default_stages(block_k)
    dim = -(-head_dim // HEAD_DIM_ALIGN) * HEAD_DIM_ALIGN
    smem = 2 * (block_q * dim + 2 * stages * block_k * dim)
    if smem > SMEM_BYTES:
        return f"{stages} stages of {block_k}-key blocks with head_dim {head_dim} need {smem} bytes of shared memory"
    return None


def default_stages(block_k: int) -> int:
    """K/V ring slots: 4 for 64-key blocks (more blocks in flight hide the latency of scattered reads), else 2."""
    return 4 if block_k <= 64 else 2


def _smem_transforms():
    tile = SWIZZLE_BYTES // 2  # elements of a 2-byte dtype in one swizzled row
    return plgpu.TilingTransform((8, tile)), plgpu.SwizzleTransform(SWIZZLE_BYTES)


def _kernel(counts_ref, indices_ref, q_ref, k_ref, v_ref, *refs, plan: _Plan):
    if plan.sink_steps:
        sink_k_ref, sink_v_ref, out_ref, *scratch = refs
    else:
        out_ref, *scratch = refs
    (qo_smem, k_smem, v_smem), (q_ready, k_ready, v_ready), (k_free, v_free), turn = scratch
    q_block, head, batch = lax.axis_index("q"), lax.axis_index("heads"), lax.axis_index("batch")
    wg = lax.axis_index("wg")
    count = counts_ref[batch, head, q_block]
    steps = plan.sink_steps + count  # K/V blocks of this row: sinks first, then its selected blocks
    block_k, stages = plan.block_k, plan.stages

    def slot_of(step):  # a Python int for the static steps (literals inside a cond do not lower)
        return step % stages if isinstance(step, int) else lax.rem(step, jnp.asarray(stages, step.dtype))

    def kept_block(t):
        return indices_ref[batch, head, q_block, t]

    @pl.when(wg == plan.compute_wgs)
    def _memory():
        plgpu.set_max_registers(MEMORY_REGISTERS, action="decrease")

        def fetch(step, slot, kept_ref, sink_ref, smem, ready):
            """TMA of the K or V block of `step` (a Python int for the ring's first fill) into `slot`."""
            def copy(ref, start):
                plgpu.copy_gmem_to_smem(ref.at[batch, pl.ds(start, block_k), head], smem.at[slot], ready.at[slot])

            if isinstance(step, int):
                if step < plan.sink_steps:
                    copy(sink_ref, step * block_k)
                else:
                    copy(kept_ref, kept_block(step - plan.sink_steps) * block_k)
            elif not plan.sink_steps:
                copy(kept_ref, kept_block(step) * block_k)
            else:
                pl.when(step < plan.sink_steps)(lambda: copy(sink_ref, step * block_k))
                pl.when(step >= plan.sink_steps)(
                    lambda: copy(kept_ref, kept_block(jnp.maximum(step - plan.sink_steps, 0)) * block_k))

        sinks = (sink_k_ref, sink_v_ref) if plan.sink_steps else (None, None)
        for step in range(stages):  # fill the ring
            def fill(step=step):
                fetch(step, step, k_ref, sinks[0], k_smem, k_ready)
                fetch(step, step, v_ref, sinks[1], v_smem, v_ready)

            if step < plan.sink_steps:  # a sink step exists whatever the count
                fill()
            else:
                pl.when(step < steps)(fill)

        @pl.loop(0, jnp.maximum(steps - stages, 0))
        def _refill(done):  # step `done` was consumed: its slot takes step done + stages
            slot, step = slot_of(done), done + stages
            plgpu.barrier_wait(k_free.at[slot])
            fetch(step, slot, k_ref, sinks[0], k_smem, k_ready)
            plgpu.barrier_wait(v_free.at[slot])
            fetch(step, slot, v_ref, sinks[1], v_smem, v_ready)

    @pl.when(wg < plan.compute_wgs)
    def _compute():
        plgpu.set_max_registers(COMPUTE_REGISTERS, action="increase")
        rows, dim = plan.rows, plan.head_dim
        first_row = q_block * (plan.compute_wgs * rows) + wg * rows
        qo = qo_smem.at[wg]
        plgpu.copy_gmem_to_smem(q_ref.at[batch, pl.ds(first_row, rows), head], qo, q_ready.at[wg])
        plgpu.barrier_wait(q_ready.at[wg])

        def hand_over():  # both compute warpgroups arrive once per phase: their phases interleave
            if plan.compute_wgs > 1:
                plgpu.barrier_arrive(turn)
                plgpu.barrier_wait(turn)

        def step_fn(step, carry, valid=None):
            """One K/V block of the online softmax; `valid`: keys of the block that count (None: all)."""
            acc, m, denom = carry
            slot = slot_of(step)

            def scores(acc_ref):
                plgpu.wgmma(acc_ref, qo, k_smem.at[slot].transpose((1, 0)))
                hand_over()
                return acc_ref[...]

            s = pl.run_scoped(scores, plgpu.ACC((rows, block_k), jnp.float32))
            plgpu.barrier_arrive(k_free.at[slot])
            s = s * plan.qk_scale
            if valid is not None:
                key = plgpu.broadcasted_iota(jnp.int32, (rows, block_k), 1, layout=plgpu.Layout.WGMMA)
                s = jnp.where(key < valid, s, -jnp.inf)
            m_next = jnp.maximum(m, s.max(axis=1))
            alpha = jnp.exp2(m - m_next)
            p = jnp.exp2(s - lax.broadcast_in_dim(m_next, s.shape, [0]))
            acc = acc * lax.broadcast_in_dim(alpha, acc.shape, [0])
            denom = denom * alpha + p.sum(axis=1)
            p = p.astype(plan.dtype)
            if plan.compute_wgs > 1:
                plgpu.barrier_arrive(turn)  # softmax done
            plgpu.barrier_wait(v_ready.at[slot])
            if plan.compute_wgs > 1:
                plgpu.barrier_wait(turn)  # the tensor cores are ours

            def values(acc_ref):
                plgpu.wgmma(acc_ref, p, v_smem.at[slot])

                @pl.when(step + 1 < steps)
                def _next_keys():
                    plgpu.barrier_wait(k_ready.at[slot_of(step + 1)])

            acc = pl.run_state(values)(plgpu.ACC.init(acc))
            plgpu.barrier_arrive(v_free.at[slot])
            return acc, m_next, denom

        carry = (
            plgpu.layout_cast(jnp.full((rows, dim), 0, jnp.float32), plgpu.Layout.WGMMA),
            plgpu.layout_cast(jnp.full((rows,), -jnp.inf, jnp.float32), plgpu.Layout.WGMMA.reduce(1)),
            plgpu.layout_cast(jnp.full((rows,), 0, jnp.float32), plgpu.Layout.WGMMA.reduce(1)),
        )
        pl.when(steps > 0)(lambda: plgpu.barrier_wait(k_ready.at[0]))
        pl.when(wg == 1)(hand_over)  # the second warpgroup starts one phase behind

        full_sinks = plan.sink_steps - (plan.sink_rest < block_k)
        if full_sinks:
            carry = lax.fori_loop(0, full_sinks, step_fn, carry)
        if plan.sink_rest < block_k:
            carry = step_fn(plan.sink_steps - 1, carry, plan.sink_rest)
        if plan.k_len % block_k == 0:
            carry = lax.fori_loop(plan.sink_steps, steps, step_fn, carry)
        else:  # only the last kept block can be the partial one
            carry = lax.fori_loop(plan.sink_steps, steps - 1, step_fn, carry)
            last = kept_block(jnp.maximum(count - 1, 0))
            last_valid = jnp.clip(plan.k_len - last * block_k, 0, block_k)
            carry = lax.cond(count > 0, lambda c: step_fn(steps - 1, c, last_valid), lambda c: c, carry)
        pl.when(wg == 0)(hand_over)

        acc, _, denom = carry
        denom = jnp.where(denom == 0, 1.0, denom)  # a row without any key outputs 0
        qo[...] = (acc / lax.broadcast_in_dim(denom, acc.shape, [0])).astype(plan.dtype)
        plgpu.commit_smem()
        plgpu.copy_smem_to_gmem(qo, out_ref.at[batch, pl.ds(first_row, rows), head])
        plgpu.wait_smem_to_gmem(0)


def interpret_params(**settings):
    """Mosaic GPU's interpret mode, `InterpretGPUParams(**settings)` (public from jax 0.12, internal before;
    e.g. `detect_races=True`)."""
    params = getattr(plgpu, "InterpretGPUParams", None)
    if params is None:
        from jax._src.pallas.mosaic_gpu.interpret.params import InterpretGPUParams as params
    return params(**settings)


def _pad(x: jax.Array, tokens: int, dim: int) -> jax.Array:
    return jnp.pad(x, ((0, 0), (0, tokens - x.shape[1]), (0, 0), (0, dim - x.shape[3])))


@functools.partial(jax.jit, static_argnames=("scale", "interpret", "stages"))
def mosaic_gpu_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    mask: BlockMask,
    sink_k: jax.Array | None = None,
    sink_v: jax.Array | None = None,
    *,
    scale: float | None = None,
    interpret: bool | object = False,
    stages: int | None = None,
) -> jax.Array:
    """Block-sparse attention of q `[B, Tq, H, D]` over k, v `[B, Tk, H, D]` -> `[B, Tq, H, D]`.

    Same semantics as `masked_attention` (the selected blocks of `mask` plus every sink key
    `sink_k`/`sink_v` `[B, Ts, H, D]` in one softmax scaled by `scale`, default 1/sqrt(D)); inputs
    bfloat16 or float16, output in q's dtype. `mask.counts` are runtime data (each row's trip count);
    `mask.indices` must ascend within a row's count. stages: K/V ring slots (default `default_stages`).
    interpret: True (or `interpret_params(...)`) runs in Mosaic GPU's interpret mode (on any platform; it runs
    with jax 0.12, not with 0.10 / 0.11, whose interpreters lack this kernel's wgmma accumulator forms);
    False compiles for an sm_90 GPU.
    """
    where = "mosaic_gpu_attention"
    check_qkv(q, k, v, where)
    check_sinks(q, sink_k, sink_v, where)
    check_mask(mask, q, k, where)
    if stages is not None and (not isinstance(stages, int) or isinstance(stages, bool) or stages < 2):
        raise ValueError(f"{where}: stages must be an int >= 2, got {stages!r}")
    reason = unsupported_reason(q.dtype, q.shape[3], mask.block_q, mask.block_k, stages or 0)
    if reason is not None:
        raise ValueError(f"{where}: {reason}")
    batch, q_len, heads, head_dim = q.shape
    block_q, block_k = mask.block_q, mask.block_k
    dim = -(-head_dim // HEAD_DIM_ALIGN) * HEAD_DIM_ALIGN  # zero padding changes no dot product
    sink_len = 0 if sink_k is None else sink_k.shape[1]
    sink_steps = -(-sink_len // block_k)
    compute_wgs = 2 if block_q >= 128 else 1
    plan = _Plan(
        rows=block_q // compute_wgs, compute_wgs=compute_wgs, block_k=block_k, head_dim=dim, dtype=jnp.dtype(q.dtype),
        qk_scale=(1 / math.sqrt(head_dim) if scale is None else float(scale)) * math.log2(math.e),
        k_len=k.shape[1], sink_steps=sink_steps,
        sink_rest=sink_len - (sink_steps - 1) * block_k if sink_len else block_k,
        stages=stages or default_stages(block_k),
    )
    operands = [mask.counts, mask.indices, _pad(q, mask.num_q_blocks * block_q, dim)]
    operands += [_pad(x, mask.num_k_blocks * block_k, dim) for x in (k, v)]
    if sink_steps:
        operands += [_pad(x, sink_steps * block_k, dim) for x in (sink_k, sink_v)]
    transforms = _smem_transforms()
    scratch = (
        (
            plgpu.SMEM((compute_wgs, plan.rows, dim), q.dtype, transforms=transforms),  # q, then the output
            plgpu.SMEM((plan.stages, block_k, dim), q.dtype, transforms=transforms),
            plgpu.SMEM((plan.stages, block_k, dim), q.dtype, transforms=transforms),
        ),
        (
            plgpu.Barrier(num_barriers=compute_wgs),
            plgpu.Barrier(num_barriers=plan.stages),
            plgpu.Barrier(num_barriers=plan.stages),
        ),
        (plgpu.Barrier(num_arrivals=compute_wgs, num_barriers=plan.stages),) * 2,
        plgpu.Barrier(num_arrivals=compute_wgs),
    )
    padded_q = operands[2]
    out = plgpu.kernel(
        functools.partial(_kernel, plan=plan),
        out_type=jax.ShapeDtypeStruct(padded_q.shape, q.dtype),
        scratch_types=scratch,
        grid=(mask.num_q_blocks, heads, batch),  # query blocks fastest: running CTAs share one head's K/V in L2
        grid_names=("q", "heads", "batch"),
        num_threads=compute_wgs + 1,
        thread_name="wg",
        compiler_params=plgpu.CompilerParams(approx_math=True),
        interpret=(interpret_params() if interpret is True else interpret) or None,
    )(*operands)
    return out[:, :q_len, :, :head_dim]
