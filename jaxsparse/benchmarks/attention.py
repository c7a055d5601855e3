"""`jaxsparse bench attention`: dense vs block-sparse attention kernels, as JSON records.

The sweep: q = k = v random `[1, T, H, D]`, masks from `predict_block_mask` with
the ratio rule only (`--cdf-threshold` adds the CDF rule), one record per (backend, tokens,
sparsity). Backends: `dense` (`jax.nn.dot_product_attention`, XLA), `chunked` (this package's
memory-bounded dense kernel, the dense path `global_attention` takes on CPU), `masked`, `gather`,
`pallas` on GPU and `tpu_pallas` (the Mosaic TPU kernel; off a TPU it runs in the Pallas interpreter,
its records say `interpret: true` and its seconds are the interpreter's, not a kernel's). The Pallas
kernels' records carry `max_abs_error_vs_masked`, their output against the masked reference on the same
mask (up to `--reference-max-tokens`). `--block-k` sets the masks' key-block size (64, the paper's, by
default; 128 is one lane tile on TPU). `seconds` is the attention call given the mask (median over
`--repeats` runs of the AOT-compiled function, runs of one token count interleaved round-robin so that
load from other processes hits every backend alike); `mask_seconds` is the mask prediction alone.
`gflops` counts a multiply-add as 2 FLOPs: 4 T^2 D H per batch for dense backends, 4 D per computed
query-key pair (the selected blocks) for sparse ones; `total_seconds` and `speedup_with_mask` add
the mask prediction. In the same round robin, `ceiling` records measure what bounds the kernels on
this machine: XLA's dot at the attention's own shapes (`qk_full` [T,D]x[D,T] and `pv_full`
[T,T]x[T,D] for one head, `tile_dots` both dots over the dense kernel's tiles in its loop), and
`tile_softmax`, the max/exp/sum of the online softmax over those tiles alone (its `gflops` is the
attention FLOP rate if the dots were free). `--dtype` sets the input dtype (`dot_dtype` the dots').

The GPU measurements (pallas vs cuDNN, correctness, launch sweep, VGGT-1B end to end) are
`jaxsparse.benchmarks.gpu` / `tools/gpu_check.sh`.

A run whose compiled memory analysis (temp + argument + output) exceeds the free memory is skipped
with that reason, and so is one whose time, extrapolated as T^2 from the same backend at a smaller
T, exceeds `--max-seconds` per call. The masked reference, O(T^2) work at every sparsity, runs up to
`--reference-max-tokens` (16384), which keeps the default CPU sweep near 20 minutes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxsparse.benchmarks.common import available_memory_bytes, peak_bytes
from jaxsparse.cli_options import sparsity_values
from jaxsparse.kernels import block_sparse_attention, chunked_attention, masked_attention, predict_block_mask
from jaxsparse.kernels.common import accumulation_dtype, dot_dtype
from jaxsparse.kernels.dense import chunked_tiles
from jaxsparse.kernels.mask import BLOCK_K, BLOCK_Q

SWEEP_TOKENS = (4096, 8192, 16384, 32768)
SWEEP_SPARSITY = (0.5, 0.75, 0.9)
SWEEP_BACKENDS_CPU = ("dense", "chunked", "masked", "gather")
SWEEP_BACKENDS_GPU = ("dense", "chunked", "masked", "gather", "pallas")
SWEEP_BACKENDS_TPU = ("dense", "chunked", "masked", "gather", "tpu_pallas")
BENCH_BACKENDS = ("dense", "chunked", "masked", "gather", "pallas", "tpu_pallas")
DENSE_BACKENDS = ("dense", "chunked")
SPARSITY_FREE_COST = ("dense", "chunked", "masked")  # work does not shrink with sparsity
SWEEP_REPEATS = 3


def _comma_list(kind: Callable[[str], Any]) -> Callable[[str], tuple]:
    def parse(text: str) -> tuple:
        try:
            return tuple(kind(item) for item in text.split(",") if item.strip())
        except ValueError as error:
            raise argparse.ArgumentTypeError(f"not a comma list of {kind.__name__}: {text!r}") from error

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of `jaxsparse bench attention`."""
    parser.add_argument("--tokens", type=_comma_list(int), default=SWEEP_TOKENS, help="comma list")
    parser.add_argument("--heads", type=_comma_list(int), default=(16,), help="comma list")
    parser.add_argument("--head-dim", type=_comma_list(int), default=(64,), help="comma list")
    parser.add_argument("--sparsity", default=",".join(str(s) for s in SWEEP_SPARSITY),
                        help="comma list of rho values in [0, 1) (ratio rule)")
    parser.add_argument("--cdf-threshold", type=float, default=None, help="tau; default: ratio rule only")
    parser.add_argument("--block-k", type=int, default=BLOCK_K,
                        help=f"key-block size of the masks (default {BLOCK_K}; query blocks: {BLOCK_Q})")
    parser.add_argument("--backend", type=_comma_list(str), default=None,
                        help=f"comma list from {BENCH_BACKENDS}; default: the platform's (no Pallas kernel on CPU)")
    parser.add_argument("--dtype", choices=("float32", "bfloat16", "float16"), default=None,
                        help="input dtype (default float32)")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=None,
                        help=f"timed runs per record, median reported (default {SWEEP_REPEATS})")
    parser.add_argument("--max-seconds", type=float, default=120.0,
                        help="skip a run whose time per call, extrapolated from a smaller T, exceeds this")
    parser.add_argument("--reference-max-tokens", type=int, default=16384,
                        help="largest T at which the masked reference runs (O(T^2) work at every sparsity); "
                        "0 = no limit")
    parser.add_argument("--seed", type=int, default=0)


def _time_once(call: Callable[[], Any]) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    jax.block_until_ready(call())
    return time.perf_counter() - wall, time.process_time() - cpu


@dataclasses.dataclass
class _Run:
    """One record being measured: its fields and, unless skipped, the compiled call."""

    record: dict[str, Any]
    call: Callable[[], Any] | None = None
    wall: list[float] = dataclasses.field(default_factory=list)
    cpu: list[float] = dataclasses.field(default_factory=list)


def _compile_run(record: dict[str, Any], fn: Callable, args: Sequence, free_bytes: int | None) -> _Run:
    """AOT-compile `fn(*args)`; skip (with the reason in the record) when it would not fit in memory."""
    try:
        compiled = jax.jit(fn).lower(*args).compile()
    except Exception as error:  # a compile failure is reported per record, not fatal to the sweep
        return _Run({**record, "skipped": f"compile failed: {type(error).__name__}: {error}"[:500]})
    record["peak_bytes"] = peak_bytes(compiled)
    if free_bytes is not None and record["peak_bytes"] > free_bytes:
        reason = (f"memory analysis needs {record['peak_bytes'] / 2**30:.1f} GiB "
                  f"(temp + arguments + output) but only {free_bytes / 2**30:.1f} GiB is free")
        return _Run({**record, "skipped": reason})
    return _Run(record, lambda: compiled(*args))


def _round_robin(runs: list[_Run], repeats: int, warmup: int = 0) -> None:
    """Time every runnable run `repeats` times, interleaved, after `warmup` untimed rounds."""
    for round_index in range(warmup + repeats):
        for run in runs:
            if run.call is not None:
                wall, cpu = _time_once(run.call)
                if round_index >= warmup:
                    run.wall.append(wall)
                    run.cpu.append(cpu)


def _median_seconds(call: Callable[[], Any], repeats: int, warmup: int = 0) -> float:
    for _ in range(warmup):
        _time_once(call)
    return statistics.median(_time_once(call)[0] for _ in range(repeats))


def _interpreted(backend: str) -> bool:
    """Whether `backend` runs in the Pallas interpreter here (only the TPU kernel does, off a TPU)."""
    return backend == "tpu_pallas" and jax.default_backend() != "tpu"


def _attention_fn(backend: str) -> Callable:
    if backend == "dense":
        return lambda q, k, v, mask: jax.nn.dot_product_attention(q, k, v)
    if backend == "chunked":
        return lambda q, k, v, mask: chunked_attention(q, k, v)
    interpret = _interpreted(backend)
    return lambda q, k, v, mask: block_sparse_attention(q, k, v, mask, backend=backend, interpret=interpret)


def _history_key(backend: str, rho: float, heads: int, head_dim: int, dtype) -> tuple:
    """Runs whose times predict each other: a backend whose work ignores sparsity keeps its slowest."""
    return backend, None if backend in SPARSITY_FREE_COST else rho, heads, head_dim, jnp.dtype(dtype).name


def _extrapolated_seconds(history: dict, key: tuple, tokens: int) -> tuple[float, int] | None:
    """Seconds at `tokens` extrapolated as T^2 from the largest smaller T measured for `key`."""
    smaller = [(t, s) for (k, t), s in history.items() if k == key and t < tokens]
    if not smaller:
        return None
    t0, s0 = max(smaller)
    return s0 * (tokens / t0) ** 2, t0


def _sweep(args: argparse.Namespace) -> list[dict[str, Any]]:
    platform = jax.default_backend()
    backends = args.backend or {"gpu": SWEEP_BACKENDS_GPU, "tpu": SWEEP_BACKENDS_TPU}.get(platform, SWEEP_BACKENDS_CPU)
    dtype = jnp.dtype(args.dtype or "float32")
    records: list[dict[str, Any]] = []
    history: dict[tuple, float] = {}
    for heads in args.heads:
        for head_dim in args.head_dim:
            for tokens in sorted(args.tokens):
                point = _sweep_point(args, backends, dtype, tokens, heads, head_dim, history)
                print(_table(point), file=sys.stderr, flush=True)  # progress; the records go to stdout
                records += point
    return records


def _sweep_point(args, backends, dtype, tokens, heads, head_dim, history) -> list[dict[str, Any]]:
    keys = jax.random.split(jax.random.key(args.seed), 3)
    shape = (args.batch, tokens, heads, head_dim)
    q, k, v = (jax.random.normal(key, shape, dtype) for key in keys)
    base = {"tokens": tokens, "heads": heads, "head_dim": head_dim, "batch": args.batch,
            "dtype": dtype.name, "device": jax.devices()[0].device_kind, "load_average": os.getloadavg()}
    sparse_backends = [b for b in backends if b not in DENSE_BACKENDS]
    masks, mask_seconds, block_sparsity, pairs = {}, {}, {}, {}
    for rho in args.sparsity if sparse_backends else ():
        predict = jax.jit(lambda q, k, rho=rho: predict_block_mask(
            q, k, sparsity=rho, cdf_threshold=args.cdf_threshold, block_k=args.block_k)).lower(q, k).compile()
        masks[rho] = predict(q, k)
        mask_seconds[rho] = _median_seconds(lambda p=predict: p(q, k), args.repeats or SWEEP_REPEATS)
        block_sparsity[rho] = float(masks[rho].block_sparsity())
        pairs[rho] = _selected_pairs(masks[rho])

    runs = []
    points = [(b, 0.0) for b in backends if b in DENSE_BACKENDS]
    points += [(b, rho) for b in sparse_backends for rho in args.sparsity]
    for backend, rho in points:
        record = {"backend": backend, **base, "sparsity": rho, "cdf_threshold": None, "seconds": None,
                  "mask_seconds": None, "peak_bytes": None, "speedup": None, "skipped": None}
        record["flops"] = 4 * head_dim * (args.batch * heads * tokens * tokens if rho == 0.0 or backend in
                                          SPARSITY_FREE_COST else pairs[rho])
        if backend not in DENSE_BACKENDS:
            record.update(cdf_threshold=args.cdf_threshold, mask_seconds=mask_seconds[rho],
                          block_sparsity=block_sparsity[rho], block_k=args.block_k, interpret=_interpreted(backend))
        if backend == "pallas" and jax.default_backend() != "gpu":
            runs.append(_Run({**record, "skipped": "pallas needs a GPU (the interpreter is not benchmarked)"}))
            continue
        if backend == "masked" and 0 < args.reference_max_tokens < tokens:
            reason = (f"masked is the O(T^2) reference at every sparsity; it runs up to "
                      f"--reference-max-tokens={args.reference_max_tokens}")
            runs.append(_Run({**record, "skipped": reason}))
            continue
        run = _compile_run(record, _attention_fn(backend), (q, k, v, masks.get(rho)), available_memory_bytes())
        estimate = _extrapolated_seconds(history, _history_key(backend, rho, heads, head_dim, dtype), tokens)
        if run.call is not None and estimate is not None and estimate[0] > args.max_seconds:
            reason = (f"extrapolated {estimate[0]:.3g} s per call (T^2 from T={estimate[1]}) exceeds "
                      f"--max-seconds={args.max_seconds:g}")
            run = _Run({**run.record, "skipped": reason})
        runs.append(run)

    runs += _ceiling_runs(base, q, k, v, available_memory_bytes())
    _round_robin(runs, args.repeats or SWEEP_REPEATS)
    _check_kernels(runs, q, k, v, masks, args.reference_max_tokens)
    dense_seconds = chunked_seconds = None
    for run in runs:
        if run.wall:
            seconds = statistics.median(run.wall)
            run.record.update(seconds=seconds, cpu_seconds=statistics.median(run.cpu), samples=run.wall,
                              cpu_samples=run.cpu, gflops=run.record["flops"] / seconds / 1e9)
            if run.record.get("ceiling"):
                continue
            r = run.record
            key = (_history_key(r["backend"], r["sparsity"], heads, head_dim, dtype), tokens)
            history[key] = max(history.get(key, 0.0), r["seconds"])
            if r["backend"] == "dense":
                dense_seconds = r["seconds"]
            if r["backend"] == "chunked":
                chunked_seconds = r["seconds"]
    for run in runs:
        seconds = run.record["seconds"]
        if seconds and not run.record.get("ceiling"):
            run.record["speedup"] = dense_seconds / seconds if dense_seconds else None
            run.record["speedup_vs_chunked"] = chunked_seconds / seconds if chunked_seconds else None
            if run.record["mask_seconds"] is not None:
                total = seconds + run.record["mask_seconds"]
                run.record["total_seconds"] = total
                run.record["speedup_with_mask"] = dense_seconds / total if dense_seconds else None
                run.record["speedup_vs_chunked_with_mask"] = chunked_seconds / total if chunked_seconds else None
    return [run.record for run in runs]


KERNEL_BACKENDS = ("pallas", "tpu_pallas")  # checked against the masked reference in the sweep


def _check_kernels(runs: list[_Run], q, k, v, masks: dict, reference_max_tokens: int) -> None:
    """`max_abs_error_vs_masked` of every timed Pallas-kernel record: its output against the masked reference on
    the same mask, so a sweep on the device also says whether the kernel computes the right thing there."""
    tokens = q.shape[1]
    references = {}
    for run in runs:
        record = run.record
        if run.call is None or record.get("backend") not in KERNEL_BACKENDS:
            continue
        if 0 < reference_max_tokens < tokens:
            record["max_abs_error_vs_masked"] = None
            continue
        rho = record["sparsity"]
        if rho not in references:
            references[rho] = jax.jit(masked_attention)(q, k, v, masks[rho])
        error = jnp.max(jnp.abs(run.call().astype(jnp.float32) - references[rho].astype(jnp.float32)))
        record["max_abs_error_vs_masked"] = float(error)


def _selected_pairs(mask) -> int:
    """Query-key token pairs in the selected blocks of `mask` (valid tokens of partial blocks only)."""
    rows = np.minimum(mask.block_q, mask.q_len - mask.block_q * np.arange(mask.num_q_blocks))
    cols = np.minimum(mask.block_k, mask.k_len - mask.block_k * np.arange(mask.num_k_blocks))
    selected = np.asarray(mask.selected, np.float64)
    return int(np.einsum("bhqk,q,k->", selected, rows.astype(np.float64), cols.astype(np.float64)))


# Steps of the dense kernel's loop that the tile ceilings run (a fraction of the attention's), and the
# largest T whose full one-head [T, T] dots are measured (their logits take T^2 x 4 bytes).
CEILING_TILE_STEPS = 64
FULL_DOT_MAX_TOKENS = 16384


def _ceiling_runs(base: dict[str, Any], q, k, v, free_bytes: int | None) -> list[_Run]:
    """What bounds the attention kernels at this shape (module docstring): XLA dots and the softmax part."""
    batch, tokens, heads, head_dim = q.shape
    operand, acc = dot_dtype(q.dtype), accumulation_dtype(q.dtype)
    _, q_tile, k_tile, _, group = chunked_tiles(tokens, tokens, batch * heads, q.dtype)
    record = {**base, "sparsity": 0.0, "cdf_threshold": None, "seconds": None, "mask_seconds": None,
              "peak_bytes": None, "speedup": None, "skipped": None, "ceiling": True,
              "dot_dtype": jnp.dtype(operand).name, "q_tile": q_tile, "k_tile": k_tile, "group": group}
    one_head = q[:1, :, 0].astype(operand), k[:1, :, 0].astype(operand), v[:1, :, 0].astype(operand)

    def qk_full(q, k):
        return jnp.einsum("bqd,bkd->bqk", q, k, preferred_element_type=acc)

    def pv_full(p, v):
        return jnp.einsum("bqk,bkd->bqd", p, v, preferred_element_type=acc)

    steps = CEILING_TILE_STEPS
    key = jax.random.split(jax.random.key(2), 4)
    q_tiles = jax.random.normal(key[0], (2, group, q_tile, head_dim), operand)
    k_tiles = jax.random.normal(key[1], (2, group, k_tile, head_dim), operand)
    v_tiles = jax.random.normal(key[2], (2, group, k_tile, head_dim), operand)
    s_tiles = jax.random.normal(key[3], (2, group, q_tile, k_tile), acc)

    def tile_dots(q_tiles, k_tiles, v_tiles):
        def step(i, out):
            s = jnp.einsum("gqd,gkd->gqk", q_tiles[i % 2], k_tiles[i % 2], preferred_element_type=acc)
            return out + jnp.einsum("gqk,gkd->gqd", s.astype(operand), v_tiles[i % 2], preferred_element_type=acc)

        return jax.lax.fori_loop(0, steps, step, jnp.zeros((group, q_tile, head_dim), acc))

    def tile_softmax(s_tiles):  # the online-softmax statistics of `online_softmax_step`, without the dots
        def step(i, carry):
            m, denom, total = carry
            s = s_tiles[i % 2]
            m_next = jnp.maximum(m, jnp.max(s, axis=-1))
            p = jnp.exp(s - m_next[..., None]).astype(operand)
            denom = jnp.exp(m - m_next) * denom + jnp.sum(p, axis=-1, dtype=acc)
            return m_next, denom, total + p[..., :1].astype(acc)

        rows = (group, q_tile)
        init = (jnp.full(rows, -jnp.inf, acc), jnp.zeros(rows, acc), jnp.zeros(rows + (1,), acc))
        return jax.lax.fori_loop(0, steps, step, init)

    tile_flops = 4 * group * q_tile * k_tile * head_dim * steps
    runs = []
    if tokens <= FULL_DOT_MAX_TOKENS:
        logits = jax.random.normal(jax.random.key(1), (1, tokens, tokens), operand)
        runs += [_compile_run({**record, "backend": "dot_qk_full", "flops": 2 * tokens**2 * head_dim}, qk_full,
                              one_head[:2], free_bytes),
                 _compile_run({**record, "backend": "dot_pv_full", "flops": 2 * tokens**2 * head_dim}, pv_full,
                              (logits, one_head[2]), free_bytes)]
    else:
        reason = f"one head's [T, T] logits are measured up to FULL_DOT_MAX_TOKENS={FULL_DOT_MAX_TOKENS} tokens"
        runs += [_Run({**record, "backend": name, "flops": 2 * tokens**2 * head_dim, "skipped": reason})
                 for name in ("dot_qk_full", "dot_pv_full")]
    runs += [_compile_run({**record, "backend": "tile_dots", "flops": tile_flops}, tile_dots,
                          (q_tiles, k_tiles, v_tiles), free_bytes),
             _compile_run({**record, "backend": "tile_softmax", "flops": tile_flops}, tile_softmax,
                          (s_tiles,), free_bytes)]
    return runs


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Run the sweep; returns one JSON-serialisable record per (backend, tokens, sparsity); raises
    ValueError for bad arguments."""
    if isinstance(args.sparsity, str):
        args.sparsity = sparsity_values(args.sparsity, allow_none=False)
    unknown = [b for b in (args.backend or ()) if b not in BENCH_BACKENDS]
    if unknown:
        raise ValueError(f"bench attention: unknown backend(s) {unknown}; choose from {BENCH_BACKENDS}")
    bad = [s for s in args.sparsity if not 0 <= s < 1]
    if bad or (args.repeats is not None and args.repeats < 1) or args.batch < 1 or args.block_k < 1:
        raise ValueError(f"bench attention: need sparsity in [0, 1), --repeats >= 1, --batch >= 1, --block-k >= 1 "
                         f"(got sparsity {args.sparsity}, repeats {args.repeats}, batch {args.batch}, "
                         f"block-k {args.block_k})")
    return _sweep(args)


TABLE_COLUMNS = (  # (title, record key, width, number format)
    ("backend", "backend", 12, ""),
    ("tokens", "tokens", 6, "d"),
    ("rho", "sparsity", 5, ".2f"),
    ("seconds", "seconds", 8, ".3f"),
    ("GFLOP/s", "gflops", 7, ".1f"),
    ("mask_s", "mask_seconds", 7, ".4f"),
    ("peak_GiB", "peak_gib", 8, ".3f"),
    ("speedup", "speedup", 8, ".2f"),
    ("vs_chunk", "speedup_vs_chunked", 8, ".2f"),
)


def _table(records: list[dict[str, Any]]) -> str:
    """Human-readable summary (the output without --json)."""
    lines = [" ".join(f"{title:>{width}}" for title, _, width, _ in TABLE_COLUMNS) + "  skipped"]
    for record in records:
        row = {**record, "peak_gib": record["peak_bytes"] / 2**30 if record.get("peak_bytes") else None}
        cells = [
            f"{'-' if row.get(key) is None else format(row[key], number):>{width}}"
            for _, key, width, number in TABLE_COLUMNS
        ]
        lines.append(" ".join(cells) + "  " + (record.get("skipped") or ""))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m jaxsparse.benchmarks.attention", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print the records as a JSON array")
    args = parser.parse_args(argv)
    try:
        records = run(args)
    except ValueError as error:
        parser.error(str(error))
    print(json.dumps(records, indent=2) if args.json else _table(records))


if __name__ == "__main__":
    main()
