"""Memory of attention capture from XLA's compiled memory analysis (compile only, abstract parameters).

`python -m jaxsparse.benchmarks.capture_memory [--frames 32 --size 224 --preset vggt-1b]` prints JSON records:
the peak bytes of the model's forward with and without capture, and the temporary bytes of the
capture of one layer at long sequences against the `B x chunk x T` bound of its chunked passes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from jaxsparse import api, models
from jaxsparse.analysis.capture import CaptureConfig, capture_layer
from jaxsparse.attention import SparseConfig, TokenLayout
from jaxsparse.models import ForwardOptions


def _figures(compiled) -> dict[str, int]:
    stats = compiled.memory_analysis()
    names = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "alias_size_in_bytes",
             "generated_code_size_in_bytes")
    out = {name: int(getattr(stats, name, 0) or 0) for name in names}
    out["peak_bytes"] = int(getattr(stats, "peak_memory_in_bytes", 0) or 0) or (
        out["argument_size_in_bytes"] + out["output_size_in_bytes"] + out["temp_size_in_bytes"]
        - out["alias_size_in_bytes"])
    return out


def forward_memory(model_name: str, preset: str, frames: int, size: int, capture: CaptureConfig | None,
                   dtype: str | None = None) -> dict[str, Any]:
    """Compiled memory of the model's forward (raw outputs) on `frames` images of `size`^2, abstract weights."""
    cfg = models.spec(model_name).preset(preset)
    if dtype is not None:
        cfg = dataclasses.replace(cfg, dtype=dtype)
    model = models.abstract_model(model_name, cfg)
    graphdef, state = nnx.split(model)
    images = jax.ShapeDtypeStruct((1, frames, size, size, 3), jnp.float32)
    clock = time.perf_counter()
    compiled = api.lower_forward((graphdef, state), images, ForwardOptions(capture=capture)).compile()
    record = {"model": model_name, "preset": preset, "frames": frames, "image_size": size,
              "tokens": model.token_count(frames, (size, size)), "capture": None if capture is None else
              {"layers": list(capture.layers), "mass": capture.mass, "quality": len(capture.quality),
               "chunk": capture.chunk}, "compile_seconds": round(time.perf_counter() - clock, 2)}
    record.update(_figures(compiled))
    return record


def capture_memory(frames: int, special: int, grid: int, heads: int, dim: int, capture: CaptureConfig,
                   dtype=jnp.float32) -> dict[str, Any]:
    """Compiled temporary bytes of `capture_layer` on one layer's q/k/v `[1, T, H, D]` vs `chunk x T` floats."""
    layout = TokenLayout(frames, special, grid * grid, grid, grid)
    seq = jax.ShapeDtypeStruct((1, layout.tokens, heads, dim), dtype)
    compiled = jax.jit(lambda q, k, v: capture_layer(q, k, v, layout, capture)).lower(seq, seq, seq).compile()
    record = {"tokens": layout.tokens, "heads": heads, "chunk": capture.chunk, "mass": capture.mass,
              "quality": len(capture.quality), "qkv_bytes": 3 * layout.tokens * heads * dim * jnp.dtype(dtype).itemsize,
              "chunk_x_tokens_bytes": capture.chunk * layout.tokens * 4}
    record.update(_figures(compiled))
    record["temp_over_chunk_x_tokens"] = round(record["temp_size_in_bytes"] / record["chunk_x_tokens_bytes"], 3)
    return record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="vggt")
    parser.add_argument("--preset", default="vggt-1b")
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--long-frames", type=int, default=100)
    parser.add_argument("--long-size", type=int, default=518)
    parser.add_argument("--chunk", type=int, default=512)
    parser.add_argument("--skip-forward", action="store_true", help="only the long-sequence capture figures")
    args = parser.parse_args(argv)
    records = []
    quality = (SparseConfig(sparsity=0.5, cdf_threshold=0.7),)
    grid = args.long_size // 14
    for capture in (CaptureConfig(layers=(0,), chunk=args.chunk), CaptureConfig(layers=(0,), chunk=args.chunk // 2),
                    CaptureConfig(layers=(0,), mass=True, quality=quality, chunk=args.chunk)):
        records.append(capture_memory(args.long_frames, 5, grid, 16, 64, capture))
        print(json.dumps(records[-1]), file=sys.stderr, flush=True)
    if not args.skip_forward:
        base = forward_memory(args.model, args.preset, args.frames, args.size, None)
        records.append(base)
        print(json.dumps(base), file=sys.stderr, flush=True)
        record = forward_memory(args.model, args.preset, args.frames, args.size,
                                CaptureConfig(layers=(0, 11, 23), chunk=args.chunk))
        record["peak_over_forward"] = round(record["peak_bytes"] / base["peak_bytes"], 4)
        records.append(record)
    print(json.dumps(records, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
