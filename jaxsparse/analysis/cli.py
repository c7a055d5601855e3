"""`jaxsparse analyze IMAGES... --checkpoint DIR | --random-init --output DIR`: the paper's analysis of
global attention on a set of images, as stats.json, CSV tables and PNG figures."""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from jaxsparse import cli_options
from jaxsparse.analysis.report import (
    DEFAULT_SPARSITIES,
    analyze,
    global_depth,
    quality_rows,
    region_rows,
    sweep_configs,
    sweep_table,
)
from jaxsparse.analysis.skips import SKIP_PATTERNS, parse_layers
from jaxsparse.atomic import atomic_directory, check_replaceable
from jaxsparse.attention import SPECIALS
from jaxsparse.kernels.mask import SELECTORS

OUTPUT_ENTRIES = {"stats.json", "regions.csv", "quality.csv", "sweep.csv", "correspondences.csv", "regions.png",
                  "attention_map.png", "block_mask.png", "sweep.png", "correspondences.png"}


def _stage(name: str, seconds: float) -> None:
    print(f"  {name:<20s} {seconds:7.2f} s", file=sys.stderr, flush=True)


def _points(text: str | None, frames: int, grid: tuple[int, int]) -> tuple[tuple[int, int, int], ...]:
    """`"f,y,x;f,y,x"` -> query patches; default: the centre patch of frame 0."""
    if text is None:
        return ((0, grid[0] // 2, grid[1] // 2),)
    points = []
    for item in text.split(";"):
        try:
            f, y, x = (int(v) for v in item.split(","))
        except ValueError as exc:
            raise ValueError(f"--points: expected 'frame,y,x' triples separated by ';', got {item!r}") from exc
        if not (0 <= f < frames and 0 <= y < grid[0] and 0 <= x < grid[1]):
            raise ValueError(f"--points: {item!r} is outside {frames} frames of {grid[0]}x{grid[1]} patches")
        points.append((f, y, x))
    return tuple(points)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", nargs="+", help="image files, or one directory of images")
    p.add_argument("--output", required=True, help="output folder (stats.json, CSV tables, PNG figures)")
    cli_options.add_model_arguments(p, config=True)
    p.add_argument("--preprocess", default=None, help="vggt: crop | pad | none; pi3: resize | none")
    p.add_argument("--layers", default="all",
                   help="global layers to analyse: all | 0,5,11 | front:N | back:N | front_back:N | middle:N")
    cli_options.add_sparsity_arguments(p, sweep=False, default="0.5", what="rho of the selectors whose mask quality "
                                       "is measured", backend=False)
    p.add_argument("--selectors", default="topk_cdf", help=f"comma-separated, from {', '.join(SELECTORS)}")
    p.add_argument("--specials", default="dense_specials", choices=SPECIALS)
    p.add_argument("--hilbert", action="store_true", help="Hilbert order of each frame's patches before blocking")
    p.add_argument("--backend", default="auto", choices=cli_options.BACKENDS, help="sparse attention kernel")
    p.add_argument("--sweep", action="store_true", help="recall and output error vs sparsity for each selector")
    p.add_argument("--sparsities", default=",".join(str(s) for s in DEFAULT_SPARSITIES),
                   help="comma list of the rho values of --sweep")
    p.add_argument("--skips", default=None,
                   help=f"layer-skip sets compared with the full model, e.g. 'front:2;middle:4;3,7' "
                        f"(patterns {', '.join(SKIP_PATTERNS)})")
    p.add_argument("--points", default=None, help="query patches 'frame,y,x;...' for correspondences")
    p.add_argument("--top-k", type=int, default=8, help="correspondences per query patch and frame")
    p.add_argument("--map-size", type=int, default=96, help="side of the downsampled attention map (0 = none)")
    p.add_argument("--map-layer", type=int, default=None, help="layer of the attention-map / block-mask figures")
    p.add_argument("--chunk", type=int, default=512, help="queries per chunk of the exact passes")
    p.add_argument("--no-plots", action="store_true", help="write no PNG figures")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")


def _csv(rows: list[dict[str, Any]]) -> bytes:
    buffer = io.StringIO()
    if rows:
        writer = csv.DictWriter(buffer, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return buffer.getvalue().encode()


def run(args: argparse.Namespace) -> int:
    output = Path(args.output)
    check_replaceable(output, args.overwrite, OUTPUT_ENTRIES, what="--output")
    spec = cli_options.check_model_arguments(args)
    for item in args.images:
        if not Path(item).exists():
            raise ValueError(f"images: {item!r} does not exist")
    selectors = tuple(s.strip() for s in args.selectors.split(",") if s.strip())
    sparsities = (cli_options.sparsity_values(args.sparsities, "--sparsities", allow_none=False) if args.sweep else
                  cli_options.sparsity_values(args.sparsity, sweep=False, allow_none=False))
    if args.chunk <= 0 or args.top_k <= 0 or args.map_size < 0:
        raise ValueError("--chunk and --top-k must be positive and --map-size non-negative")
    if not args.no_plots:
        from jaxsparse.analysis.plots import pyplot

        pyplot()  # a missing matplotlib fails before any work
    try:
        configs = sweep_configs(selectors, sparsities, args.cdf_threshold, args.backend, args.specials, args.hilbert)
    except ValueError as exc:
        raise ValueError(f"--selectors / --sparsity / --cdf-threshold: {exc}") from exc

    print(f"jaxsparse analyze: {args.model}, selectors {', '.join(selectors)}", file=sys.stderr)
    clock = time.perf_counter()
    model = cli_options.load_model(args, "statistics show the machinery, not the model's learned attention")
    _stage("load", time.perf_counter() - clock)
    depth = global_depth(model)
    layers = parse_layers(args.layers, depth, "--layers")
    skips = {}
    if args.skips:
        for item in args.skips.split(";"):
            skips[item.strip()] = parse_layers(item, depth, "--skips")
    clock = time.perf_counter()
    source = args.images[0] if len(args.images) == 1 and Path(args.images[0]).is_dir() else args.images
    prepared = model.preprocess(source, args.preprocess)
    batch = np.asarray(prepared.images[None])
    patch = model.patch_size
    grid = (batch.shape[2] // patch, batch.shape[3] // patch)
    points = _points(args.points, batch.shape[1], grid)
    _stage("preprocess", time.perf_counter() - clock)
    map_layer = layers[len(layers) // 2] if args.map_layer is None else args.map_layer
    if map_layer not in layers:
        raise ValueError(f"--map-layer: {map_layer} is not one of the analysed --layers {list(layers)}")
    result = analyze(model, batch, layers=layers, quality=tuple(configs), points=points, top_k=args.top_k,
                     map_size=args.map_size, masks=not args.no_plots, chunk=args.chunk, skips=skips,
                     progress=_stage)

    clock = time.perf_counter()
    regions = region_rows(result)
    quality = quality_rows(result, tuple(configs))
    table = sweep_table(quality)
    capture = result["capture"]
    corr = capture["correspondences"]
    corr_rows = []
    for slot, layer in enumerate(layers):
        for p, query in enumerate(points):
            for frame in range(batch.shape[1]):
                for rank in range(corr["weight"].shape[-1]):
                    corr_rows.append({"layer": layer, "query_frame": query[0], "query_y": query[1],
                                      "query_x": query[2], "frame": frame, "rank": rank,
                                      "y": int(corr["y"][slot, 0, p, frame, rank]),
                                      "x": int(corr["x"][slot, 0, p, frame, rank]),
                                      "weight": float(corr["weight"][slot, 0, p, frame, rank])})
    stats = {
        "model": spec.name,
        "random_init": bool(args.random_init),
        "frames": int(batch.shape[1]),
        "image_size": [int(batch.shape[2]), int(batch.shape[3])],
        "tokens": int(model.token_count(batch.shape[1], tuple(batch.shape[2:4]))),
        "layers": list(layers),
        "seconds": {k: round(v, 4) for k, v in result["seconds"].items()},
        "regions": regions,
        "quality": quality,
        "sweep": table,
        "skips": result["skips"],
    }
    with atomic_directory(output, args.overwrite, OUTPUT_ENTRIES, what="--output") as tmp:
        (tmp / "stats.json").write_text(json.dumps(stats, indent=1))
        (tmp / "regions.csv").write_bytes(_csv(regions))
        (tmp / "quality.csv").write_bytes(_csv(quality))
        (tmp / "sweep.csv").write_bytes(_csv(table))
        (tmp / "correspondences.csv").write_bytes(_csv(corr_rows))
        if not args.no_plots:
            from jaxsparse.analysis import plots

            slot = layers.index(map_layer)
            plots.plot_regions(regions, tmp / "regions.png")
            if args.map_size:
                plots.plot_matrix(capture["attention_map"][slot, 0], f"attention map, layer {map_layer} "
                                  "(mean entry, heads averaged)", tmp / "attention_map.png")
            plots.plot_matrix(capture["masks"][0][slot, 0, 0], f"block mask, layer {map_layer}, head 0, "
                              f"{configs[0].selector}", tmp / "block_mask.png", log=False)
            plots.plot_sweep(table, tmp / "sweep.png")
            if batch.shape[1] > 1:
                one = {k: v[slot] for k, v in corr.items()}
                plots.plot_correspondences(batch[0], one, patch, 0, (points[0][0], (points[0][0] + 1) %
                                           batch.shape[1]), points[0], tmp / "correspondences.png")
    _stage("write", time.perf_counter() - clock)
    summary = {"output": str(output), "layers": list(layers), "seconds": stats["seconds"],
               "sweep": [{k: r[k] for k in ("selector", "sparsity", "block_sparsity", "recall", "output_rel_l2")}
                         for r in table]}
    print(json.dumps(summary, indent=1))
    return 0
