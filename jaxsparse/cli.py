"""The `jaxsparse` command line: reconstruct, view, convert, eval, analyze, train-projections, eval-projections,
bench. The options the subcommands share (the model front door, the sparsity flags) are `jaxsparse.cli_options`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

from jaxsparse import cli_options, hub, viewer
from jaxsparse.analysis import cli as analysis_cli
from jaxsparse.atomic import atomic_directory, atomic_file, check_replaceable, save_npz
from jaxsparse.benchmarks import attention as bench_attention
from jaxsparse.benchmarks import matmul as bench_matmul
from jaxsparse.benchmarks import model as bench_model
from jaxsparse.benchmarks import projections as bench_projections
from jaxsparse.convert import cli as convert_cli
from jaxsparse.eval import cli as eval_cli
from jaxsparse.projections import cli as projections_cli

OUTPUT_ENTRIES = {"reconstruction.npz", "points.ply", "colmap", "tracks.npz", "scene.glb"}
EXAMPLE_IMAGES = "jaxsparse/data"  # the example images shipped in the package


def _cache_dir() -> Path:
    return hub.cache_root() / "xla"


def _enable_compilation_cache() -> None:
    import jax

    jax.config.update("jax_compilation_cache_dir", str(_cache_dir()))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


class _CompileTimes:
    """The last measured compile time per model name, kept beside the compilation cache."""

    def __init__(self, model: str):
        self.model = model
        self.path = _cache_dir() / "jaxsparse_compile_times.json"

    def last(self) -> float | None:
        try:
            return float(json.loads(self.path.read_text())[self.model])
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def record(self, seconds: float) -> None:
        try:
            times = json.loads(self.path.read_text()) if self.path.exists() else {}
        except (OSError, ValueError):
            times = {}
        times[self.model] = round(seconds, 2)
        try:
            with atomic_file(self.path) as stream:
                stream.write(json.dumps(times, indent=2).encode())
        except OSError:
            pass  # a read-only cache folder only loses the hint


def _notice_with(times: _CompileTimes):
    def notice(message: str) -> None:
        last = times.last()
        hint = f"; the last compile of {times.model} took {last:.1f} s" if last is not None else ""
        print(f"  {message}{hint}", file=sys.stderr, flush=True)

    return notice


def _stage_with(times: _CompileTimes):
    def stage(name: str, seconds: float) -> None:
        if name == "compile":
            times.record(seconds)
        _stage(name, seconds)

    return stage


def _stage(name: str, seconds: float) -> None:
    print(f"  {name:<18s} {seconds:7.2f} s", file=sys.stderr, flush=True)


def _add_reconstruct(sub) -> None:
    from jaxsparse.export import COLMAP_SIZES, DEFAULT_MAX_POINTS

    p = sub.add_parser("reconstruct", help="images or a video -> cameras, depth, points (+ PLY / COLMAP / GLB)")
    p.add_argument("images", nargs="+", help="image files, one directory of images, or one video file")
    p.add_argument("--output", required=True, help="output folder (reconstruction.npz, points.ply, colmap/, ...)")
    cli_options.add_model_arguments(p, dtype=True, head_dtype=True)
    cli_options.add_sparsity_arguments(p, sweep=False, default="0.5")
    p.add_argument("--projections", default=None, metavar="DIR",
                   help="learned block-score projections (from `jaxsparse train-projections`) instead of the "
                        "training-free scores")
    p.add_argument("--preprocess", default=None, choices=("crop", "pad", "resize", "none"),
                   help="vggt: crop (default) | pad | none; pi3: resize (default) | none")
    p.add_argument("--stride", type=int, default=None, help="video input: keep every N-th frame (default 1)")
    p.add_argument("--max-frames", type=int, default=None, help="video input: keep at most N frames")
    p.add_argument("--ply", action="store_true", help="write OUTDIR/points.ply")
    p.add_argument("--glb", action="store_true", help="write OUTDIR/scene.glb (points + cameras; needs trimesh)")
    p.add_argument("--colmap", action="store_true", help="write a COLMAP model (binary + text) to OUTDIR/colmap")
    p.add_argument("--colmap-size", default="original", choices=COLMAP_SIZES,
                   help="COLMAP cameras and images at the original size (copies of the files) or the model's")
    p.add_argument("--max-points", type=int, default=None,
                   help=f"cap on exported points (default {DEFAULT_MAX_POINTS} for --colmap as upstream, all for "
                        "--ply / --glb)")
    p.add_argument("--points", default=None, choices=("world", "depth"),
                   help="exported points: point head (world) or unprojected depth (depth); default: the model's "
                        "upstream choice (vggt depth, pi3 world)")
    conf = p.add_mutually_exclusive_group()
    conf.add_argument("--conf-percentile", type=float, default=None,
                      help="drop the lowest P%% confidences (default: the model's upstream filter, see README)")
    conf.add_argument("--conf-threshold", type=float, default=None, help="keep confidence >= T")
    p.add_argument("--mask-black", action="store_true", help="drop near-black background pixels from exports")
    p.add_argument("--mask-white", action="store_true", help="drop near-white background pixels from exports")
    p.add_argument("--compress", action="store_true", help="compressed reconstruction.npz (smaller, slower)")
    p.add_argument("--query-points", help="text or .npy file of (x, y) rows in pixels of the first image: "
                   "track them (VGGT) into OUTDIR/tracks.npz")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--intrinsics", help="mapanything: .npy or text file of S 3x3 intrinsics of the original images")
    p.add_argument("--poses", help="mapanything: .npy or text file of S 4x4 (or 3x4) camera poses")
    p.add_argument("--pose-convention", default="camera_to_world", choices=("camera_to_world", "world_to_camera"),
                   help="what --poses (and the poses of --inputs) hold (OpenCV axes)")
    p.add_argument("--inputs", metavar="PATH",
                   help="mapanything: per-view inputs, each optional per view: a folder of NAME.KEY.npy / "
                        "NAME.KEY.txt files or an .npz of NAME/KEY arrays (NAME: an image's file name or stem; "
                        "KEY: intrinsics, rays, depth, pose, metric; see the README)")
    p.add_argument("--devices", type=int, default=1,
                   help="split the frames over the first N devices (sequence-parallel global attention); the frame "
                        "count must divide by N")
    p.add_argument("--sequence-parallel", default="auto", choices=cli_options.SEQUENCE_PARALLEL_CHOICES,
                   help="with --devices N > 1: all-gathered K/V, K/V passed around a ring (less memory per device), "
                        "or auto (the memory estimate decides)")


def run_reconstruct(args: argparse.Namespace) -> int:
    from jaxsparse import api, export

    output = Path(args.output)
    check_replaceable(output, args.overwrite, OUTPUT_ENTRIES, what="--output")
    spec = cli_options.check_model_arguments(args)
    args.images = [_example_images(item) for item in args.images]
    # the run's one SparseConfig, built and validated here; it travels to reconstruct, the record and the summary
    sparse, = cli_options.sparse_configs(cli_options.sparsity_values(args.sparsity, sweep=False), args.cdf_threshold,
                                         args.backend)
    if args.conf_percentile is not None and not 0 <= args.conf_percentile <= 100:
        raise ValueError(f"--conf-percentile: expected a value in [0, 100], got {args.conf_percentile}")
    if args.conf_threshold is not None and not math.isfinite(args.conf_threshold):
        raise ValueError(f"--conf-threshold: expected a finite number, got {args.conf_threshold}")
    source = args.images[0] if len(args.images) == 1 and Path(args.images[0]).is_dir() else args.images
    for item in args.images:
        if not Path(item).exists():
            raise ValueError(f"images: {item!r} does not exist")
    video, video_names = _video_source(args), None
    if video is not None:
        source, video_names = video
    if args.max_points is not None and args.max_points < 1:
        raise ValueError(f"--max-points: expected a positive number of points, got {args.max_points}")
    if args.glb:
        export.require_trimesh("--glb")
    if args.colmap:
        export.check_colmap_names(source, args.colmap_size, names=video_names)
    queries = _read_query_points(args.query_points) if args.query_points else None
    inputs = {}
    if args.intrinsics:
        inputs["intrinsics"] = _read_matrices(args.intrinsics, "--intrinsics", (3, 3))
    if args.poses:
        inputs["poses"] = _read_matrices(args.poses, "--poses", (4, 4), (3, 4))
    if args.inputs:
        if spec.read_inputs is None:
            raise ValueError(f"--inputs: the {spec.name} model takes no per-view inputs")
        if not Path(args.inputs).exists():
            raise ValueError(f"--inputs: {args.inputs!r} does not exist")
        for key, value in spec.read_inputs(args.inputs).items():
            if key in inputs:
                raise ValueError(f"--inputs: {key} is given both in {args.inputs!r} and by --{key}")
            inputs[key] = value
    if "poses" in inputs:
        inputs["pose_convention"] = args.pose_convention
    if args.devices < 1:
        raise ValueError(f"--devices: expected a positive number of devices, got {args.devices}")
    mesh = None
    if args.devices > 1:
        from jaxsparse import sharding

        mesh = sharding.frames_mesh(args.devices)
    _enable_compilation_cache()
    compile_times = _CompileTimes(args.model)
    print(f"jaxsparse reconstruct: {args.model}, sparsity {sparse.sparsity}"
          + (f", cdf threshold {sparse.cdf_threshold}" if sparse.cdf_threshold is not None else ""), file=sys.stderr)
    clock = time.perf_counter()
    model = cli_options.load_model(args, "the geometry below is meaningless")
    projections = None
    if args.projections is not None:
        from jaxsparse.projections import load_projections

        projections = load_projections(args.projections, model)
    _stage("load", time.perf_counter() - clock)
    total = time.perf_counter()
    images = source
    if video_names is not None and args.inputs:  # per-view inputs are keyed by the frames' names
        from jaxsparse.images import load_images

        images = dataclasses.replace(load_images(source), names=tuple(video_names))
    rec = api.reconstruct(images, sparsity=sparse, model=model, preprocess=args.preprocess, query_points=queries,
                          progress=_stage_with(compile_times), notice=_notice_with(compile_times),
                          projections=projections, mesh=mesh, sequence_parallel=args.sequence_parallel,
                          **inputs)
    clock = time.perf_counter()
    if video_names is not None:
        rec.preprocessing = dataclasses.replace(rec.preprocessing, names=tuple(video_names))
    filters = dict(points=args.points, conf_percentile=args.conf_percentile, conf_threshold=args.conf_threshold,
                   mask_black=args.mask_black, mask_white=args.mask_white)
    cap = "default" if args.max_points is None else args.max_points
    with atomic_directory(output, args.overwrite, OUTPUT_ENTRIES, what="--output") as tmp:
        rec.save(tmp / "reconstruction.npz", compressed=args.compress, metadata={"random_init": args.random_init})
        if rec.tracks is not None:
            save_npz(tmp / "tracks.npz", **rec.tracks.arrays())
        counts = {}
        if args.ply or args.glb:
            cloud = export.reconstruction_points(rec, "cloud", max_points=cap, **filters)
            counts["cloud"] = len(cloud.points)
        if args.ply:
            export.write_ply(tmp / "points.ply", cloud.points, cloud.colors)
        if args.glb:
            export.write_glb_reconstruction(rec, tmp / "scene.glb", cloud)
        if args.colmap:
            selection = export.reconstruction_points(rec, "colmap", max_points=cap, **filters)
            counts["colmap"] = len(selection.points)
            export.write_colmap_reconstruction(rec, tmp / "colmap", source=source, size=args.colmap_size,
                                               selection=selection)
    _stage("export", time.perf_counter() - clock)
    h, w = rec.images.shape[1:3]
    summary = {
        "model": rec.model,
        "random_init": bool(args.random_init),
        "frames": rec.num_frames,
        "image_size": [int(h), int(w)],
        "tokens": int(rec.tokens),
        "seconds": round(time.perf_counter() - total, 3),
        "run_seconds": round(rec.seconds or 0.0, 3),
        "sparsity": rec.sparsity,  # the run's SparseConfig, as the record holds it
        "cdf_threshold": rec.cdf_threshold,
        "mean_block_sparsity": round(rec.mean_block_sparsity, 4),
        "mean_skipped_fraction": round(rec.mean_skipped_fraction, 4),
        "exported_points": counts,
        "outputs": sorted(str(p.relative_to(output)) for p in output.rglob("*") if p.is_file()
                          and p.parent in (output, output / "colmap" / "sparse" / "0")),
    }
    print(json.dumps(summary, indent=2), flush=True)
    print(f"outputs in {output}/; view them with: jaxsparse view {output}", file=sys.stderr, flush=True)
    return 0


def _example_images(item: str) -> str:
    """The README demo's `jaxsparse/data`: the example folder of the checkout, or outside it the copy
    installed with the package."""
    if Path(item).exists() or Path(item).as_posix().rstrip("/") != EXAMPLE_IMAGES:
        return item
    from importlib.resources import files

    return str(files("jaxsparse") / "data")


def _video_source(args: argparse.Namespace):
    """(frames, names) when IMAGES is one video file, else None; --stride / --max-frames need one."""
    from jaxsparse import video

    if len(args.images) == 1 and video.is_video(args.images[0]):
        try:
            frames, names = video.load_video(args.images[0], stride=args.stride or 1, max_frames=args.max_frames)
        except ImportError as error:
            raise ValueError(f"images: {args.images[0]!r} is a video; {error}") from error
        print(f"  video {args.images[0]}: {len(names)} frames of {frames.shape[2]}x{frames.shape[1]} (stride "
              f"{args.stride or 1}" + (f", at most {args.max_frames}" if args.max_frames else "") + ")",
              file=sys.stderr)
        return frames, names
    for flag, value in (("--stride", args.stride), ("--max-frames", args.max_frames)):
        if value is not None:
            raise ValueError(f"{flag}: only for a video input (one file ending in one of {video.VIDEO_SUFFIXES}), "
                             f"got {len(args.images)} image input(s)")
    return None


def _read_matrices(path: str, flag: str, *shapes: tuple[int, int]):
    """`[S, *shape]` matrices from a .npy file or a text file of their rows (one matrix after another)."""
    import numpy as np

    file = Path(path)
    if not file.exists():
        raise ValueError(f"{flag}: {path!r} does not exist")
    try:
        array = np.load(file) if file.suffix == ".npy" else np.loadtxt(file, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{flag}: cannot read {path!r} as numbers ({exc})") from exc
    array = np.asarray(array, np.float64)
    for shape in shapes:
        if array.ndim == 3 and array.shape[1:] == shape:
            return array
        if array.ndim == 2 and array.shape[1] == shape[1] and array.shape[0] % shape[0] == 0:
            return array.reshape(-1, *shape)
    raise ValueError(f"{flag}: expected matrices of shape {' or '.join(str(s) for s in shapes)}, got an array of "
                     f"shape {array.shape} in {path!r}")


def _read_query_points(path: str):
    import numpy as np

    file = Path(path)
    if not file.exists():
        raise ValueError(f"--query-points: {path!r} does not exist")
    try:
        points = np.load(file) if file.suffix == ".npy" else np.loadtxt(file, ndmin=2, delimiter=None)
    except ValueError as exc:
        raise ValueError(f"--query-points: cannot read {path!r} as x y rows ({exc})") from exc
    from jaxsparse.images import validate_query_points

    try:
        validate_query_points(points, image_hw=None)  # shape and values; the image bounds come later
    except ValueError as exc:
        raise ValueError(f"--query-points: {path!r}: {exc}") from exc
    return np.asarray(points, np.float64)


def build_parser() -> argparse.ArgumentParser:
    """The `jaxsparse` parser with every subcommand (`jaxsparse.cli_options` holds the options they share)."""
    parser = argparse.ArgumentParser(prog="jaxsparse", description="VGGT, pi3 and MapAnything with training-free "
                                     "block-sparse global attention")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_reconstruct(sub)
    viewer.add_arguments(sub.add_parser("view", help="show OUTDIR of `jaxsparse reconstruct` in the browser (viser)"))
    convert_cli.add_arguments(sub.add_parser("convert", help="PyTorch checkpoint -> jaxsparse checkpoint"))
    eval_cli.add_arguments(sub.add_parser("eval", help="benchmarks: pose AUC, ATE, point maps, depth vs sparsity"))
    analysis_cli.add_arguments(sub.add_parser("analyze", help="attention statistics, mask quality, layer skips"))
    projections_cli.add_train_arguments(sub.add_parser(
        "train-projections", help="learn block-score projections (optax, orbax checkpoints)",
        description=projections_cli.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter))
    projections_cli.add_eval_arguments(sub.add_parser(
        "eval-projections", help="mask recall of learned vs training-free block scores on held-out sets"))
    bench = sub.add_parser("bench", help="benchmarks with JSON output").add_subparsers(dest="bench", required=True)
    for name, module, text in (
        ("model", bench_model, "end-to-end forward per sparsity"),
        ("projections", bench_projections, "time per train step of learned projections + recipe estimate"),
        ("matmul", bench_matmul, "bf16 units of this CPU and GFLOP/s of each dot form (a few seconds)"),
        ("attention", bench_attention, "attention kernels per tokens and sparsity"),
    ):
        p = bench.add_parser(name, help=text)
        module.add_arguments(p)
        p.add_argument("--json", action="store_true", help="print the records as a JSON array")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "reconstruct":
            return run_reconstruct(args)
        if args.command == "convert":
            return convert_cli.run(args)
        if args.command == "view":
            return viewer.run(args)
        if args.command == "eval":
            return eval_cli.run(args)
        if args.command == "analyze":
            _enable_compilation_cache()
            return analysis_cli.run(args)
        if args.command in ("train-projections", "eval-projections"):
            _enable_compilation_cache()
            run = projections_cli.run_train if args.command == "train-projections" else projections_cli.run_eval
            return run(args)
        module = {"model": bench_model, "projections": bench_projections, "matmul": bench_matmul}.get(
            args.bench, bench_attention)
        records = module.run(args)
        if args.json:
            print(json.dumps(records, indent=2))
        else:
            for record in records:
                print(record)
        return 0
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
