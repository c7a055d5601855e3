"""`jaxsparse eval`: the paper's benchmarks as a sparsity sweep (results.json, results.csv, plots).

    jaxsparse eval SCENES... (--checkpoint DIR | --random-init [--preset small]) --model vggt|pi3
        --sparsity 0,0.5,0.75,0.9 [--cdf-threshold T] [--frames N[,N...]] [--protocol pi3|vggt] --output DIR
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from jaxsparse import cli_options
from jaxsparse.eval import metrics
from jaxsparse.eval.scenes import SPEC_HELP


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 2:
        raise argparse.ArgumentTypeError(f"expected frame counts >= 2, got {text!r}")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenes", nargs="+", metavar="SCENES", help=f"one or more of: {SPEC_HELP}")
    parser.add_argument("--output", required=True, help="folder for results.json, results.csv, plot.png "
                        "(an existing results.json is resumed)")
    cli_options.add_model_arguments(parser)
    cli_options.add_sparsity_arguments(parser, sweep=True, default="0,0.5,0.75,0.9", backend=False)
    parser.add_argument("--frames", type=_int_list, default=None,
                        help="subsample each scene evenly to N frames; several (100,200,500,1000) = the "
                             "long-sequence mode (ATE, time, peak memory per length)")
    parser.add_argument("--protocol", default="pi3", choices=metrics.PROTOCOLS,
                        help="relative-pose protocol: pi3 (pairs pooled per dataset) or vggt (mean over categories)")
    parser.add_argument("--points", default="world", choices=("world", "depth"),
                        help="predicted point map: point head (world) or unprojected depth (depth)")
    parser.add_argument("--icp", action="store_true", help="refine the point-map alignment with open3d ICP "
                        "(as pi3's evaluation; needs open3d)")
    parser.add_argument("--icp-distance", type=float, default=0.1,
                        help="ICP max correspondence distance in GT units (pi3: 0.1 m; 100 for DTU's mm)")
    parser.add_argument("--preprocess", default=None, help="vggt: crop | pad | none; pi3: resize | none")
    parser.add_argument("--backend", default="auto", choices=cli_options.BACKENDS, help="sparse attention kernel")
    parser.add_argument("--overwrite", action="store_true", help="discard the results already in --output")


def run(args: argparse.Namespace) -> int:
    from jaxsparse.eval import harness
    from jaxsparse.eval.scenes import load_scenes

    spec = cli_options.check_model_arguments(args, weights=True)  # before the output folder is touched
    name = spec.name
    # every setting checked before the model is built; the harness runs one sparsity at a time
    sparsities = cli_options.sparsity_values(args.sparsity, allow_none=False)
    cli_options.sparse_configs(sparsities, args.cdf_threshold, args.backend)
    if args.icp and not metrics.icp_available():
        raise ValueError("--icp: open3d is not installed (pip install open3d)")
    preset = cli_options.random_init_preset(args)
    config = harness.EvalConfig(model=name, checkpoint=None if args.random_init else str(args.checkpoint),
                                preset=preset, seed=args.seed if args.random_init else 0, protocol=args.protocol,
                                cdf_threshold=args.cdf_threshold, points=args.points, icp=args.icp,
                                icp_max_distance=args.icp_distance,
                                preprocess=args.preprocess, backend=args.backend)
    sweep = harness.Sweep(args.output, config, overwrite=args.overwrite)
    scenes = [scene for item in args.scenes for scene in load_scenes(item)]
    print(f"jaxsparse eval: {len(scenes)} scene(s) x {len(sparsities)} sparsities"
          + (f" x frames {args.frames}" if args.frames else "") + f", {name}, {args.protocol} protocol",
          file=sys.stderr)
    clock = time.perf_counter()
    model = cli_options.load_model(args, "the scores are meaningless")
    print(f"  load {time.perf_counter() - clock:.1f} s", file=sys.stderr)
    sweep.run(model, scenes, sparsities, args.frames or (None,))
    print(json.dumps({"output": str(args.output), "computed": sweep.computed, "records": len(sweep.records),
                      "summary": sweep.summary()}, indent=1, default=str))
    return 0
