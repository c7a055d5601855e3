"""`jaxsparse bench projections`: time per train step of the learned block-score projections, and the
FLOP-based estimate of the paper's recipe (3k steps, batch 16, 8 frames at 518x518 and 518x378) here
and on one H100.

A train step is a dense forward of the frozen model up to its last global layer (the heads are dead code
in the step and XLA removes them), the exact block mass of every global layer (one more `q k^T` pass over
all keys, in query chunks) and an AdamW update of the tiny projections. Its matmul FLOPs per sequence:
`sum over blocks of 24 t d^2 + 4 t^2 d` (qkv, out projection, 4x MLP, `q k^T` and `p v`) plus
`2 T_patch T d` per global layer for the target. The recipe estimate divides the recipe's FLOPs by the
FLOP rate measured here, and by `--h100-tflops x --utilization` for the H100.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from typing import Any

import jax
import numpy as np
from flax import nnx

from jaxsparse import cli_options
from jaxsparse.benchmarks.model import flop_layout
from jaxsparse.kernels.mask import BLOCK_K, BLOCK_Q
from jaxsparse.layers import compute_dtype

H100_BF16_DENSE_TFLOPS = 989.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    cli_options.add_model_arguments(parser, dtype=True, seed_help="seed of --random-init and of the random images")
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--width", type=int, default=224)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--block-q", type=int, default=BLOCK_Q)
    parser.add_argument("--block-k", type=int, default=BLOCK_K)
    parser.add_argument("--recipe-steps", type=int, default=3000)
    parser.add_argument("--recipe-batch", type=int, default=16)
    parser.add_argument("--recipe-frames", type=int, default=8)
    parser.add_argument("--recipe-sizes", default="518x518,518x378",
                        help="HxW sizes of the recipe, used in equal shares (the paper: 518x518 and 518x378)")
    parser.add_argument("--h100-tflops", type=float, default=H100_BF16_DENSE_TFLOPS,
                        help="H100 peak (bf16 dense, TFLOP/s) of the estimate")
    parser.add_argument("--utilization", type=float, default=0.4,
                        help="fraction of the H100 peak the estimate assumes the step reaches")


def train_step_flops(name: str, cfg: Any, frames: int, image_hw: tuple[int, int]) -> float:
    """Matmul FLOPs of one training sequence (module docstring)."""
    frame_blocks, global_blocks, d = flop_layout(name, cfg)
    patch = cfg.patch_size
    patches = (image_hw[0] // patch) * (image_hw[1] // patch)
    special = getattr(cfg, "num_special", None) or getattr(cfg, "num_register_tokens", 0)
    t = patches + special
    seq = frames * t

    def block(tokens: int) -> float:
        return 24.0 * tokens * d * d + 4.0 * tokens * tokens * d

    target = 2.0 * (frames * patches) * seq * d
    return frames * frame_blocks * block(t) + global_blocks * (block(seq) + target)


def _sizes(text: str) -> list[tuple[int, int]]:
    try:
        sizes = [tuple(int(v) for v in item.lower().split("x")) for item in text.split(",") if item.strip()]
    except ValueError as exc:
        raise ValueError(f"--recipe-sizes: expected HxW items separated by commas, got {text!r}") from exc
    if not sizes or any(len(s) != 2 or min(s) < 1 for s in sizes):
        raise ValueError(f"--recipe-sizes: expected HxW items separated by commas, got {text!r}")
    return sizes


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    from jaxsparse.projections.train import TrainSettings, compiled_step, make_optimizer
    from jaxsparse.projections.weights import identity_projections, model_info

    cli_options.check_model_arguments(args, weights=True)
    for flag, value in (("--frames", args.frames), ("--height", args.height), ("--width", args.width),
                        ("--batch", args.batch), ("--repeats", args.repeats)):
        if value < 1:
            raise ValueError(f"{flag}: expected a positive integer, got {value}")
    if not 0 < args.utilization <= 1:
        raise ValueError(f"--utilization: expected a fraction in (0, 1], got {args.utilization}")
    sizes = _sizes(args.recipe_sizes)
    name = args.model
    model = cli_options.load_model(args, "timing only")
    cfg = model.cfg
    if args.height % cfg.patch_size or args.width % cfg.patch_size:
        raise ValueError(f"--height/--width: expected multiples of {cfg.patch_size}, got {args.height}x{args.width}")
    info = model_info(model, block_q=args.block_q, block_k=args.block_k)
    settings = TrainSettings(steps=args.recipe_steps, batch=args.batch, frames=args.frames, block_q=args.block_q,
                             block_k=args.block_k)
    setup = settings.setup(info.global_layers, info)
    weights = identity_projections(info).weights()
    opt_state = make_optimizer(setup).init(weights)
    images = jax.random.uniform(jax.random.key(args.seed), (args.batch, args.frames, args.height, args.width, 3))
    graphdef, state = nnx.split(model)
    compiled, compile_seconds = compiled_step(graphdef, state, weights, opt_state, images, setup)
    times, losses = [], []
    for _ in range(args.repeats + 1):  # the first run warms up
        clock = time.perf_counter()
        weights, opt_state, loss, _ = jax.block_until_ready(compiled(state, weights, opt_state, images))
        times.append(time.perf_counter() - clock)
        losses.append(float(loss))
    seconds = statistics.median(times[1:])
    step_flops = args.batch * train_step_flops(name, cfg, args.frames, (args.height, args.width))
    rate = step_flops / seconds
    recipe_flops = args.recipe_steps * args.recipe_batch * float(np.mean(
        [train_step_flops(name, cfg, args.recipe_frames, size) for size in sizes]))
    h100_rate = args.h100_tflops * 1e12 * args.utilization
    record = {
        "model": name,
        "preset": cli_options.random_init_preset(args) or "checkpoint",
        "dtype": str(compute_dtype(cfg.dtype)),
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "batch": args.batch,
        "frames": args.frames,
        "height": args.height,
        "width": args.width,
        "tokens": model.token_count(args.frames, (args.height, args.width)),
        "global_layers": info.global_layers,
        "block_q": info.block_q,
        "block_k": info.block_k,
        "compile_seconds": compile_seconds,
        "step_seconds": seconds,
        "step_seconds_all": times[1:],
        "losses": losses,
        "step_flops": step_flops,
        "achieved_tflops": rate / 1e12,
        "recipe": {"steps": args.recipe_steps, "batch": args.recipe_batch, "frames": args.recipe_frames,
                   "sizes": [list(s) for s in sizes], "flops": recipe_flops},
        "recipe_hours_here": recipe_flops / rate / 3600,
        "h100": {"peak_tflops": args.h100_tflops, "utilization": args.utilization},
        "recipe_hours_h100": recipe_flops / h100_rate / 3600,
    }
    print(f"[bench projections] {name} {args.batch}x{args.frames}x{args.height}x{args.width}: {seconds:.2f} s/step "
          f"(compile {compile_seconds:.1f} s), recipe ~{record['recipe_hours_here']:.0f} h here, "
          f"~{record['recipe_hours_h100']:.1f} h on one H100 at {args.utilization:.0%}", file=sys.stderr)
    return [record]


if __name__ == "__main__":
    import json

    parser = argparse.ArgumentParser(prog="python -m jaxsparse.benchmarks.projections")
    add_arguments(parser)
    parser.add_argument("--json", action="store_true")
    print(json.dumps(run(parser.parse_args()), indent=2))
