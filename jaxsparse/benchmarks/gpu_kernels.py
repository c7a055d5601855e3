"""The kernel steps of the GPU check (`jaxsparse.benchmarks.gpu`): correctness against `masked`, speed
against cuDNN dense, and the launch sweep, one kernel per process and JSON."""

from __future__ import annotations

import functools
import statistics
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxsparse.benchmarks.gpu_common import (
    TOLERANCE,
    Sizes,
    StepRecords,
    compile_timed,
    error_text,
    global_inputs,
    on_gpu,
    over_budget,
    ratio_rule,
    sparse_kernel,
    time_calls,
)


def _unsupported(name: str, dtype, compute: str | None, sizes: Sizes) -> str | None:
    """Why kernel `name` does not take this case (None: it does)."""
    if name != "mosaic_gpu":
        return None
    if compute is not None:
        return "compute_dtype is a Triton kernel option (the Mosaic GPU kernel takes 16-bit inputs as they are)"
    from jaxsparse.kernels.mask import BLOCK_K, BLOCK_Q
    from jaxsparse.kernels.pallas_mosaic_gpu import unsupported_reason

    reason = unsupported_reason(dtype, sizes.head_dim, BLOCK_Q, BLOCK_K)
    return None if reason is None else f"{reason} (under auto such inputs run on the Triton kernel)"


def _computed_pairs(mask, sink_len: int) -> int:
    """(query, key) token pairs the kernel computes, over batch and heads: selected blocks (at their
    valid sizes) plus every query against every sink key."""
    rows = np.minimum(mask.block_q, mask.q_len - mask.block_q * np.arange(mask.num_q_blocks))
    cols = np.minimum(mask.block_k, mask.k_len - mask.block_k * np.arange(mask.num_k_blocks))
    selected = np.asarray(mask.selected, np.float64)
    batch, heads = selected.shape[:2]
    blocks = np.einsum("bhqk,q,k->", selected, rows.astype(np.float64), cols.astype(np.float64))
    return int(blocks) + batch * heads * mask.q_len * sink_len


def step_correctness(records: StepRecords, sizes: Sizes, args) -> None:
    kernel, why_not = sparse_kernel(args.kernel)
    groups: dict[tuple[str, str | None], list[float]] = {}
    for dtype_name, rho, compute in sizes.check_cases:
        groups.setdefault((dtype_name, compute), []).append(rho)
    for (dtype_name, compute), rhos in groups.items():
        base = {"kernel": args.kernel, "dtype": dtype_name, "compute_dtype": compute,
                "frames": sizes.check_frames, "patch_tokens": sizes.check_frames * sizes.check_patch,
                "sink_tokens": sizes.check_frames * sizes.special, "heads": sizes.heads, "head_dim": sizes.head_dim}
        skip = why_not or _unsupported(args.kernel, dtype_name, compute, sizes)
        if skip is None and over_budget(records, args):
            skip = "step time budget spent"
        if skip is not None:
            for rho in rhos:
                records.add({**base, "sparsity": rho, "skipped": skip})
            continue
        try:  # one compile per (dtype, compute): rho is data
            check = _check_program(kernel, sizes, jnp.dtype(dtype_name), compute, args.seed)
        except Exception as error:
            for rho in rhos:
                records.add({**base, "sparsity": rho, "error": error_text(error)})
            continue
        for rho in rhos:
            record = {**base, "sparsity": rho}
            try:
                record.update(check(rho))
                record["ok"] = bool(record["max_abs_error"] <= record["tolerance"] and record["finite"]
                                    and record["out_dtype"] == dtype_name)
            except Exception as error:  # one failing case must not hide the others
                record["error"] = error_text(error)
            records.add(record)


def _check_program(kernel: Callable, sizes: Sizes, dtype, compute: str | None, seed: int) -> Callable:
    """rho -> the kernel vs masked on one draw, one compiled program for every rho."""
    from jaxsparse.kernels import masked_attention, predict_block_mask

    (qs, q), (ks, k), (vs, v) = global_inputs(sizes.check_frames, sizes.check_patch, sizes, dtype, seed)
    variant = {} if compute is None else {"compute_dtype": jnp.dtype(compute)}
    traced = {}

    def check(q, k, v, ks, vs, rule):
        mask = predict_block_mask(q, k, rule=rule)
        out = kernel(q, k, v, mask, ks, vs, **variant)
        traced["out_dtype"] = out.dtype
        if compute is not None:  # the reference sees the inputs the kernel computed with
            q, k, v, ks, vs = (x.astype(compute).astype(dtype) for x in (q, k, v, ks, vs))
        reference = masked_attention(q, k, v, mask, ks, vs).astype(jnp.float32)
        error = jnp.max(jnp.abs(out.astype(jnp.float32) - reference))
        return (error, jnp.max(jnp.abs(reference)), jnp.all(jnp.isfinite(out)), jnp.min(mask.counts),
                jnp.max(mask.counts))

    compiled, compile_seconds = compile_timed(check, q, k, v, ks, vs, ratio_rule(0.5))

    def run(rho: float) -> dict:
        error, scale, finite, counts_min, counts_max = jax.device_get(compiled(q, k, v, ks, vs, ratio_rule(rho)))
        return {"max_abs_error": float(error), "max_abs_reference": float(scale), "finite": bool(finite),
                "counts_min": int(counts_min), "counts_max": int(counts_max), "out_dtype": str(traced["out_dtype"]),
                "tolerance": TOLERANCE[compute or dtype.name], "compile_seconds": compile_seconds}

    return run


def step_kernel(records: StepRecords, sizes: Sizes, args) -> None:
    from jaxsparse.kernels import predict_block_mask

    dtype = jnp.bfloat16
    tokens = sizes.frames * (sizes.special + sizes.patch)
    base = {"kernel": args.kernel, "frames": sizes.frames, "tokens": tokens, "patch_tokens": sizes.frames * sizes.patch,
            "sink_tokens": sizes.frames * sizes.special, "heads": sizes.heads, "head_dim": sizes.head_dim,
            "dtype": "bfloat16"}
    kernel, why_not = sparse_kernel(args.kernel)
    if why_not is not None:
        records.add({**base, "skipped": why_not})
        return
    (qs, q), (ks, k), (vs, v) = global_inputs(sizes.frames, sizes.patch, sizes, dtype, args.seed)
    flops_per_pair = 4 * sizes.head_dim  # QK^T and PV, a multiply-add is 2 FLOPs (pairs count heads)

    implementation = "cudnn" if on_gpu() else None  # XLA stands in on a CPU dry run
    dense_record = {**base, "kernel": "dense", "implementation": implementation or "xla"}
    dense_tflops = dense_seconds = None
    try:
        full = [jnp.concatenate(pair, axis=1) for pair in ((qs, q), (ks, k), (vs, v))]
        dense, compile_seconds = compile_timed(
            lambda q, k, v: jax.nn.dot_product_attention(q, k, v, implementation=implementation), *full)
        times = time_calls(dense, full, sizes.repeats)
        dense_seconds = statistics.median(times)
        pairs = sizes.heads * tokens**2
        dense_tflops = flops_per_pair * pairs / dense_seconds / 1e12
        dense_record.update(seconds=dense_seconds, samples=times, compile_seconds=compile_seconds,
                            computed_pairs=pairs, tflops=dense_tflops)
        del full
    except Exception as error:
        dense_record["error"] = error_text(error)
    records.add(dense_record)

    try:  # one program for the mask of every rho, one for the kernel (the mask is data)
        predict, mask_compile = compile_timed(lambda q, k, rule: predict_block_mask(q, k, rule=rule), q, k,
                                              ratio_rule(0.5))
        mask = predict(q, k, ratio_rule(0.5))
        compiled, compile_seconds = compile_timed(kernel, q, k, v, mask, ks, vs)
    except Exception as error:
        records.add({**base, "error": error_text(error)})
        return
    for rho in sizes.kernel_sparsity:
        record = {**base, "sparsity": rho, "compile_seconds": compile_seconds, "mask_compile_seconds": mask_compile}
        if over_budget(records, args):
            records.add({**record, "skipped": "step time budget spent"})
            continue
        try:
            rule = ratio_rule(rho)
            mask = predict(q, k, rule)
            mask_times = time_calls(predict, (q, k, rule), sizes.repeats)
            pairs = _computed_pairs(mask, qs.shape[1])
            times = time_calls(compiled, (q, k, v, mask, ks, vs), sizes.repeats)
            seconds = statistics.median(times)
            tflops = flops_per_pair * pairs / seconds / 1e12
            record.update(block_sparsity=float(mask.block_sparsity()), mask_seconds=statistics.median(mask_times),
                          computed_pairs=pairs, seconds=seconds, samples=times, tflops=tflops,
                          speedup_vs_dense=dense_seconds / seconds if dense_seconds else None,
                          tflops_fraction_of_dense=tflops / dense_tflops if dense_tflops else None)
        except Exception as error:
            record["error"] = error_text(error)
        records.add(record)


def step_sweep(records: StepRecords, sizes: Sizes, args) -> None:
    from jaxsparse.kernels import pallas_attention, predict_block_mask
    from jaxsparse.kernels.pallas_mosaic_gpu import mosaic_gpu_attention

    (qs, q), (ks, k), (vs, v) = global_inputs(sizes.frames, sizes.patch, sizes, jnp.bfloat16, args.seed)
    rho = sizes.sweep_sparsity
    mask = jax.jit(lambda q, k: predict_block_mask(q, k, sparsity=rho))(q, k)
    pairs = _computed_pairs(mask, qs.shape[1])
    interpret = not on_gpu()
    variants = [("pallas", dict(zip(("blocks_per_step", "num_warps", "num_stages"), v, strict=True)))
                for v in dict.fromkeys(sizes.sweep_variants)]
    variants += [("mosaic_gpu", {"stages": stages}) for stages in sizes.sweep_stages]
    for name, variant in variants:
        record = {"kernel": name, "sparsity": rho, **variant, "patch_tokens": q.shape[1], "heads": sizes.heads,
                  "head_dim": sizes.head_dim, "computed_pairs": pairs}
        why_not = sparse_kernel(name)[1] or ("step time budget spent" if over_budget(records, args) else None)
        if why_not is not None:
            records.add({**record, "skipped": why_not})
            continue
        try:
            if name == "pallas":
                kernel = functools.partial(pallas_attention, interpret=interpret, **variant)
            else:
                kernel = functools.partial(mosaic_gpu_attention, interpret=interpret, **variant)
            compiled, compile_seconds = compile_timed(kernel, q, k, v, mask, ks, vs)
            times = time_calls(compiled, (q, k, v, mask, ks, vs), max(1, sizes.repeats - 2))
            seconds = statistics.median(times)
            record.update(seconds=seconds, samples=times, compile_seconds=compile_seconds,
                          tflops=4 * sizes.head_dim * pairs / seconds / 1e12)
        except Exception as error:
            record["error"] = error_text(error)
        records.add(record)
    best = {}
    for record in records.payload["records"]:
        if record.get("seconds") and record["seconds"] < best.get(record["kernel"], {}).get("seconds", float("inf")):
            best[record["kernel"]] = record
    records.payload["best"] = best
