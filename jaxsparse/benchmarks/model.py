"""`jaxsparse bench model`: end-to-end forward time, compile time and memory per sparsity.

All runs happen in one process on the same machine, so the `speedup` ratios compare like with
like. Records are JSON-ready dicts (one per sparsity value and measured part).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxsparse import cli_options, models
from jaxsparse.api import lower_forward
from jaxsparse.attention import SPARSE, layer_mode
from jaxsparse.benchmarks.common import peak_bytes
from jaxsparse.layers import compute_dtype
from jaxsparse.models import ForwardOptions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    cli_options.add_model_arguments(parser, dtype=True, head_dtype=True, seed_help="seed of --random-init and of "
                                    "the random images")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--height", type=int, default=392)
    parser.add_argument("--width", type=int, default=518)
    cli_options.add_sparsity_arguments(parser, sweep=True, default="0")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--part", default="full", choices=("full", "aggregator", "both"),
                        help="time the whole forward, the encoder+aggregator alone, or both")
    parser.add_argument("--breakdown", action="store_true",
                        help="per-component seconds and share of the whole forward (vggt, pi3): one record per "
                        "sparsity, see jaxsparse.benchmarks.breakdown")
    parser.add_argument("--devices", type=int, default=1,
                        help="N > 1: compile only, per-device peak bytes (XLA memory analysis, abstract parameters) "
                             "for 1, 2, 4, .. N devices, both sequence-parallel variants, beside the memory estimate")
    parser.add_argument("--frame-counts", default=None,
                        help="with --devices: comma list of frame counts for the table (default: --frames)")


def flop_layout(name: str, cfg: Any) -> tuple[int, int, int]:
    """(frame-wise blocks incl. encoder, global blocks, width) for the paper's FLOP model."""
    if name == "vggt":
        return cfg.dino.depth + cfg.depth, cfg.depth, cfg.embed_dim
    if name == "pi3":
        return cfg.encoder.depth + cfg.decoder_depth // 2, cfg.decoder_depth // 2, cfg.embed_dim
    if name == "mapanything":
        return cfg.encoder.depth + cfg.transformer.rounds, cfg.transformer.rounds, cfg.transformer.dim
    raise ValueError(f"model: no FLOP layout for {name!r}")


def theoretical_speedup(frames: int, tokens_per_frame: int, rho: float, layout: tuple[int, int, int]) -> float:
    """Paper appendix: matmul FLOPs of encoder + aggregator blocks, dense over sparse."""
    frame_blocks, global_blocks, d = layout

    def block(t: int, sparsity: float) -> float:
        return 8 * t * d * d + 4 * t * d * d + (1 - sparsity) * 2 * t * t * d

    def total(sparsity: float) -> float:
        return frame_blocks * frames * block(tokens_per_frame, 0.0) + global_blocks * block(
            frames * tokens_per_frame, sparsity
        )

    return total(0.0) / total(rho)


def _time(fn, args, repeats: int) -> tuple[float, Any]:
    out = None
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    cli_options.check_model_arguments(args, weights=True)
    for flag, value in (("--frames", args.frames), ("--height", args.height), ("--width", args.width),
                        ("--repeats", args.repeats)):
        if value < 1:
            raise ValueError(f"{flag}: expected a positive integer, got {value}")
    # every setting built and checked once, before the model is built
    configs = cli_options.sparse_configs(cli_options.sparsity_values(args.sparsity), args.cdf_threshold, args.backend)
    if args.devices < 1:
        raise ValueError(f"--devices: expected a positive integer, got {args.devices}")
    if args.devices > 1:
        return memory_table(args, configs)
    name = args.model
    if getattr(args, "breakdown", False):
        from jaxsparse.benchmarks import breakdown

        if name not in breakdown.MODELS:
            raise ValueError(f"--breakdown: the stages are defined for {', '.join(breakdown.MODELS)}, "
                             f"got --model {name}")
        if args.part != "full":
            raise ValueError(f"--breakdown: breaks down the whole forward; drop --part {args.part}")
    model = cli_options.load_model(args, "timing only")
    cfg = model.cfg
    patch = cfg.patch_size
    if args.height % patch or args.width % patch:
        raise ValueError(f"--height/--width: expected multiples of {patch}, got {args.height}x{args.width}")
    images = jax.random.uniform(jax.random.key(args.seed), (1, args.frames, args.height, args.width, 3), jnp.float32)
    tokens_per_frame = (args.height // patch) * (args.width // patch)
    layout = flop_layout(name, cfg) if name in ("vggt", "pi3") else None  # other models: no FLOP model
    if getattr(args, "breakdown", False):
        return _breakdown_records(args, model, images, configs)
    graphdef, state = nnx.split(model)
    parts = ("full", "aggregator") if args.part == "both" else (args.part,)
    records: list[dict[str, Any]] = []
    dense_seconds: dict[str, float] = {}
    programs: dict[tuple, Any] = {}  # one compiled program per part and options program: rho and tau are data
    for part in parts:
        for config in configs:
            options = ForwardOptions(sparse=config)  # a dense config: sparse None, the dense path
            program = options.program()

            def forward(st, x, rule, program=program, part=part):
                m = nnx.merge(graphdef, st)
                run = program.with_selection(rule)
                if part == "aggregator":  # encoder + alternating blocks, outputs the heads would read
                    return m.aggregator(x, run) if name == "vggt" else m.aggregate(x, options=run)
                return m(x, options=run)

            key = (part, program)
            start = time.perf_counter()
            fresh = key not in programs
            if fresh:
                programs[key] = jax.jit(forward).lower(state, images, options.selection()).compile()
            compiled = programs[key]
            compile_seconds = time.perf_counter() - start
            seconds, out = _time(compiled, (state, images, options.selection()), args.repeats)
            stats = jax.device_get(out["attention_stats"])
            block_sparsity = float(np.mean(stats["block_sparsity"]))
            record = {
                **_run_header(args, model, config),
                "part": part,
                "seconds": seconds,
                "compile_seconds": compile_seconds,
                "compiled": fresh,
                "peak_bytes": peak_bytes(compiled),
                "block_sparsity": block_sparsity,
                "skipped_fraction": float(np.mean(stats["skipped_fraction"])),
                "theoretical_speedup": None if layout is None else theoretical_speedup(
                    args.frames, tokens_per_frame, block_sparsity, layout
                ),
            }
            if options.sparse is None:
                dense_seconds[part] = seconds
            if part in dense_seconds:
                record["speedup"] = dense_seconds[part] / seconds
            records.append(record)
            print(
                f"[bench model] {name} {part} rho={config.sparsity} {seconds:.2f} s "
                + (f"(compile {compile_seconds:.1f} s)" if fresh else "(the same program)"),
                file=sys.stderr,
            )
    return records


def _run_header(args: argparse.Namespace, model: Any, config: Any) -> dict[str, Any]:
    """The fields every `bench model` record starts with: what ran, at which size and sparsity (`config`, the
    run's `SparseConfig`)."""
    return {
        "model": args.model,
        "preset": getattr(args, "preset", None) or ("checkpoint" if args.checkpoint else "default"),
        "dtype": str(compute_dtype(model.cfg.dtype)),
        "frames": args.frames,
        "height": args.height,
        "width": args.width,
        "tokens": model.token_count(args.frames, (args.height, args.width)),
        "sparsity": config.sparsity,
        "cdf_threshold": config.cdf_threshold,
        "backend": config.backend if layer_mode(config) == SPARSE else "dense",
    }


def _breakdown_records(args: argparse.Namespace, model: Any, images: jax.Array, configs: list
                       ) -> list[dict[str, Any]]:
    from jaxsparse.benchmarks import breakdown

    records = []
    for config in configs:
        sparse = config if layer_mode(config) == SPARSE else None
        record = breakdown.breakdown(model, images, sparse, repeats=args.repeats)
        records.append({**_run_header(args, model, config), **record})
        print(f"[bench model --breakdown] {args.model} rho={config.sparsity}\n{breakdown.table(record)}",
              file=sys.stderr)
    return records


def memory_table(args: argparse.Namespace, configs: list) -> list[dict[str, Any]]:
    """Per-device peak bytes of the sharded forward from XLA's memory analysis, compiled from abstract
    parameters (nothing allocated: eight replicas of VGGT-1B do not fit a workstation), beside
    `jaxsparse.memory.estimate` for the same run."""
    from jaxsparse import memory, sharding

    name = args.model
    preset = cli_options.random_init_preset(args) or models.spec(name).default_preset
    cfg = models.spec(name).preset(preset)
    if args.dtype is not None:
        cfg = dataclasses.replace(cfg, dtype=args.dtype)
    counts = [int(f) for f in (args.frame_counts or str(args.frames)).split(",") if f.strip()]
    if not counts or min(counts) < 1:
        raise ValueError(f"--frame-counts: expected a comma list of positive integers, got {args.frame_counts!r}")
    graphdef, state = models.abstract_loaded(name, cfg)  # bfloat16 weights as a loaded model holds them
    device_counts = [d for d in (2**i for i in range(11)) if d <= args.devices]
    records = []
    for devices in device_counts:
        mesh = sharding.frames_mesh(devices) if devices > 1 else None
        everywhere = None if mesh is None else sharding.replicated(mesh)
        placed = jax.tree.map(lambda x, on=everywhere: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=on), state)
        for frames in counts:
            if frames % devices:
                continue
            shape = (1, frames, args.height, args.width, 3)
            images = jax.ShapeDtypeStruct(shape, jnp.float32, sharding=None if mesh is None else
                                          sharding.frames_sharding(mesh, 1))
            for config in configs:
                for variant in (sharding.SEQUENCE_PARALLEL if devices > 1 else sharding.SEQUENCE_PARALLEL[:1]):
                    options = ForwardOptions(sparse=config, mesh=mesh, sequence_parallel=variant)
                    start = time.perf_counter()
                    compiled = lower_forward((graphdef, placed), images, options, fields=True).compile()
                    seconds = time.perf_counter() - start
                    analysis = compiled.memory_analysis()
                    peak = peak_bytes(analysis)
                    arguments = None if analysis is None else int(analysis.argument_size_in_bytes)
                    estimate = memory.estimate(cfg, frames, (args.height, args.width), options.sparse, args.dtype,
                                               devices=devices, sequence_parallel=variant).total
                    records.append({
                        "model": name, "preset": preset, "dtype": str(compute_dtype(cfg.dtype)), "frames": frames,
                        "height": args.height, "width": args.width, "sparsity": config.sparsity, "devices": devices,
                        "sequence_parallel": variant if devices > 1 else None, "peak_bytes_per_device": peak,
                        "argument_bytes_per_device": arguments,
                        "estimate_bytes_per_device": estimate,
                        "estimate_error": None if not peak else estimate / peak - 1, "compile_seconds": seconds,
                    })
                    print(f"[bench model] {name} {frames} frames on {devices} device(s) {variant}: "
                          f"{(peak or 0) / 2**30:.2f} GiB per device (estimate {estimate / 2**30:.2f})",
                          file=sys.stderr)
    return records

if __name__ == "__main__":
    import json

    parser = argparse.ArgumentParser(prog="python -m jaxsparse.benchmarks.model")
    add_arguments(parser)
    parser.add_argument("--json", action="store_true")
    print(json.dumps(run(parser.parse_args()), indent=2))
