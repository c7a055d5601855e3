"""Writers for reconstructions: PLY point clouds, COLMAP models (binary and text), GLB scenes (and `.npz`,
`save_npz`, from `jaxsparse.atomic`).

Every writer is atomic (`jaxsparse.atomic`): a failure never leaves a half-written output behind, and
outputs get the permissions of the user's umask.

Conventions: extrinsics are OpenCV world-to-camera `[S, 3, 4]`, intrinsics `[S, 3, 3]` in pixels of
the images the cameras refer to (principal point in continuous pixel coordinates, as COLMAP: the
centre of the top-left pixel is (0.5, 0.5)).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import numpy as np
from PIL import Image
from plyfile import PlyData, PlyElement

from jaxsparse import geometry
from jaxsparse import images as images_lib
from jaxsparse.atomic import atomic_directory, atomic_file, save_npz  # noqa: F401 -- save_npz: also exported here

if TYPE_CHECKING:
    from jaxsparse.reconstruction import Reconstruction

COLMAP_ENTRIES = {"sparse", "images"}
COLMAP_FORMATS = ("bin", "txt")
COLMAP_SIZES = ("original", "preprocessed")
DEFAULT_MAX_POINTS = 100_000
_mat_to_quat = jax.jit(geometry.mat_to_quat)


# --------------------------------------------------------------------------------------------------
# PLY (`.npz`: `save_npz`, with the atomic writers in `jaxsparse.atomic`)


def _as_uint8_colors(colors: np.ndarray, what: str) -> np.ndarray:
    colors = np.asarray(colors)
    if colors.dtype == np.uint8:
        return colors
    if np.issubdtype(colors.dtype, np.floating):
        if not np.all(np.isfinite(colors)) or colors.min(initial=0.0) < 0 or colors.max(initial=0.0) > 1:
            raise ValueError(f"{what}: float colors must be finite and in [0, 1]")
        return np.round(colors * 255.0).astype(np.uint8)
    raise ValueError(f"{what}: expected uint8 or float in [0, 1], got dtype {colors.dtype}")


def write_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Binary little-endian PLY: vertex x, y, z float32 (+ red, green, blue uchar when colors given).

    points: `[N, 3]` finite; colors: `[N, 3]` uint8 (or float in [0, 1], rounded to uint8).
    Returns the path.
    """
    points = _check_cloud(points)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        colors = _check_colors(colors, points)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(points.shape[0], dtype=fields)
    for axis, name in enumerate("xyz"):
        vertices[name] = points[:, axis]
    if colors is not None:
        for axis, name in enumerate(("red", "green", "blue")):
            vertices[name] = colors[:, axis]
    ply = PlyData([PlyElement.describe(vertices, "vertex")], text=False, byte_order="<")
    path = Path(path)
    with atomic_file(path) as stream:
        ply.write(stream)
    return path


def _check_cloud(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape [N, 3], got {tuple(points.shape)}")
    if not np.issubdtype(points.dtype, np.number):
        raise ValueError(f"points: expected a numeric dtype, got {points.dtype}")
    if not np.all(np.isfinite(points)):
        bad = int(np.sum(~np.all(np.isfinite(points), axis=1)))
        raise ValueError(f"points: {bad} points are not finite (NaN or infinite); filter them first "
                         "(select_points does)")
    return points


def _check_colors(colors: np.ndarray, points: np.ndarray) -> np.ndarray:
    colors = _as_uint8_colors(colors, "colors")
    if colors.shape != points.shape:
        raise ValueError(f"colors: expected shape {points.shape} like points, got {colors.shape}")
    return colors


# --------------------------------------------------------------------------------------------------
# Point selection


@dataclasses.dataclass(frozen=True)
class PointFilter:
    """How a model's per-pixel points become an exported cloud (upstream's choice, cited in `source`).

    points: "world" (point head / global point map) or "depth" (depth unprojected with the cameras);
    conf_percentile / conf_threshold: at most one (see `select_pixels`); depth_edge_rtol: drop pixels
    whose 3x3 depth range exceeds this fraction of their depth; max_points: random cap (None: all).
    """

    points: str
    conf_percentile: float | None
    conf_threshold: float | None
    depth_edge_rtol: float | None
    max_points: int | None
    source: str


GENERIC_EXPORT = PointFilter("world", None, None, None, None, "no upstream export filter: every finite point")


def export_defaults(model: str, target: str = "cloud") -> PointFilter:
    """The upstream point filter of `model` for `target` ("cloud": PLY / GLB / viewer; "colmap"), from
    the model's registration (`ModelSpec.export_defaults`); models without one export every finite point
    (COLMAP capped at `DEFAULT_MAX_POINTS`)."""
    from jaxsparse import models

    if target not in ("cloud", "colmap"):
        raise ValueError(f"target: expected 'cloud' or 'colmap', got {target!r}")
    entry = models.spec(model).export_defaults.get(target)
    if entry is None:
        cap = DEFAULT_MAX_POINTS if target == "colmap" else None
        return dataclasses.replace(GENERIC_EXPORT, max_points=cap)
    return PointFilter(**entry)


def depth_edges(depth: np.ndarray, rtol: float, kernel_size: int = 3) -> np.ndarray:
    """bool `[S, H, W]`: pixels whose `kernel_size` neighbourhood spans more than `rtol * depth`.

    As π³'s `depth_edge(depth, rtol)`: (max - min) over the window (clipped at the image border)
    divided by the pixel's depth; non-finite ratios count as no edge.
    """
    depth = np.asarray(depth, np.float64)
    if depth.ndim != 3:
        raise ValueError(f"depth: expected shape [S, H, W], got {tuple(depth.shape)}")
    pad = kernel_size // 2
    padded_max = np.pad(depth, ((0, 0), (pad, pad), (pad, pad)), constant_values=-np.inf)
    padded_min = np.pad(depth, ((0, 0), (pad, pad), (pad, pad)), constant_values=np.inf)
    windows = (kernel_size, kernel_size)
    high = np.lib.stride_tricks.sliding_window_view(padded_max, windows, axis=(1, 2)).max(axis=(-2, -1))
    low = np.lib.stride_tricks.sliding_window_view(padded_min, windows, axis=(1, 2)).min(axis=(-2, -1))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = (high - low) / depth
    return np.nan_to_num(ratio, nan=0.0, posinf=np.inf, neginf=-np.inf) > rtol


def background_mask(images: np.ndarray, black: bool = False, white: bool = False) -> np.ndarray:
    """bool `[S, H, W]` of pixels to keep: without near-black (`R + G + B < 16` of 765, as VGGT's
    demo) and/or near-white (`R, G, B > 240` each) pixels. images: uint8 or float in [0, 1]."""
    pixels = _as_uint8_colors(images, "images").astype(np.int32)
    keep = np.ones(pixels.shape[:-1], bool)
    if black:
        keep &= pixels.sum(axis=-1) >= 16
    if white:
        keep &= ~np.all(pixels > 240, axis=-1)
    return keep


def limit_pixels(keep: np.ndarray, max_points: int | None, seed: int = 0) -> np.ndarray:
    """`keep` with at most `max_points` True entries, chosen uniformly at random (fixed seed)."""
    if max_points is None:
        return keep
    if int(max_points) < 1:
        raise ValueError(f"max_points: expected a positive number of points, got {max_points}")
    chosen = np.flatnonzero(keep)
    if chosen.size <= max_points:
        return keep
    picked = np.random.default_rng(seed).choice(chosen, size=int(max_points), replace=False)
    limited = np.zeros(keep.size, bool)
    limited[picked] = True
    return limited.reshape(keep.shape)


def select_pixels(
    points: np.ndarray,
    conf: np.ndarray,
    conf_percentile: float | None = None,
    conf_threshold: float | None = None,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """bool `[S, H, W]` of the pixels whose points are kept (see `select_points`)."""
    points = np.asarray(points)
    conf = np.asarray(conf)
    if points.ndim != 4 or points.shape[-1] != 3:
        raise ValueError(f"points: expected shape [S, H, W, 3], got {tuple(points.shape)}")
    grid = points.shape[:3]
    if conf.shape == grid + (1,):
        conf = conf[..., 0]
    if conf.shape != grid:
        raise ValueError(f"conf: expected shape {grid} to match points, got {tuple(conf.shape)}")
    if conf_percentile is not None and conf_threshold is not None:
        raise ValueError("select_points: pass conf_percentile or conf_threshold, not both")
    keep = np.all(np.isfinite(points), axis=-1) & np.isfinite(conf)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != grid or mask.dtype != bool:
            raise ValueError(f"mask: expected a bool array of shape {grid}, got {mask.dtype} {mask.shape}")
        keep &= mask
    if conf_percentile is not None:
        if not 0.0 <= float(conf_percentile) <= 100.0:
            raise ValueError(f"conf_percentile: expected a value in [0, 100], got {conf_percentile}")
        if keep.any():
            keep &= conf >= np.percentile(conf[keep], float(conf_percentile))
    elif conf_threshold is not None:
        if not np.isfinite(conf_threshold):
            raise ValueError(f"conf_threshold: expected a finite number, got {conf_threshold}")
        keep &= conf >= conf_threshold
    return keep


def select_points(
    points: np.ndarray,
    conf: np.ndarray,
    images: np.ndarray,
    conf_percentile: float | None = None,
    conf_threshold: float | None = None,
    mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Flatten per-pixel points to a filtered cloud: (points `[N, 3]` float32, colors `[N, 3]` uint8).

    points: `[S, H, W, 3]`; conf: `[S, H, W]` (or `[S, H, W, 1]`); images: `[S, H, W, 3]` uint8 or
    float in [0, 1] (the colours); mask: optional bool `[S, H, W]` of pixels to consider (e.g.
    `Preprocessed.content_mask()` to drop padding). Non-finite points and confidences are always
    dropped. At most one of:
    - conf_percentile p in [0, 100]: drop the lowest p percent of the remaining confidences (keep
      `conf >= percentile(conf, p)`, as the VGGT demo);
    - conf_threshold t: keep `conf >= t`.
    """
    images = np.asarray(images)
    grid = np.asarray(points).shape[:3]
    if images.shape != grid + (3,):
        raise ValueError(f"images: expected shape {grid + (3,)} (channels last), got {tuple(images.shape)}")
    keep = select_pixels(points, conf, conf_percentile, conf_threshold, mask)
    colors = _as_uint8_colors(images[keep], "images")
    return np.asarray(points)[keep].astype(np.float32), colors


@dataclasses.dataclass(frozen=True)
class PointSelection:
    """Points kept from a reconstruction, with the pixel each came from.

    points `[N, 3]` float32 (world frame); colors `[N, 3]` uint8; frames `[N]` int (image index);
    pixels `[N, 2]` float64 (x, y) = (column, row) of the source pixel in the preprocessed image, the
    point where depth unprojection (`geometry.depth_to_camera_points`, as upstream VGGT: pixel
    centres at integers) puts the pixel, so a depth point reprojects exactly onto it with `intrinsic`.
    """

    points: np.ndarray
    colors: np.ndarray
    frames: np.ndarray
    pixels: np.ndarray
    filter: PointFilter


def reconstruction_points(
    rec: Reconstruction,
    target: str = "cloud",
    points: str | None = None,
    conf_percentile: float | None = None,
    conf_threshold: float | None = None,
    max_points: int | None | str = "default",
    mask_black: bool = False,
    mask_white: bool = False,
    seed: int = 0,
) -> PointSelection:
    """The exported cloud of `rec` with the upstream defaults of its model for `target` ("cloud" or
    "colmap", see `export_defaults`); arguments given override them (`conf_percentile=0` keeps every
    confidence). Padding is always dropped (`Preprocessed.content_mask`); `mask_black` / `mask_white`
    drop near-black / near-white background pixels. max_points: "default" = the model's default, None
    = no cap.
    """
    default = export_defaults(rec.model, target)
    if conf_percentile is not None and conf_threshold is not None:
        raise ValueError("conf_percentile / conf_threshold: pass one of them, not both")
    if conf_percentile is None and conf_threshold is None:
        conf_percentile, conf_threshold = default.conf_percentile, default.conf_threshold
    points = default.points if points is None else points
    if points not in ("world", "depth"):
        raise ValueError(f"points: expected 'world' or 'depth', got {points!r}")
    cap = default.max_points if isinstance(max_points, str) and max_points == "default" else max_points
    chosen = dataclasses.replace(default, points=points, conf_percentile=conf_percentile,
                                 conf_threshold=conf_threshold, max_points=cap)
    cloud = rec.world_points if points == "world" else rec.depth_points
    conf = rec.world_points_conf if points == "world" else rec.depth_conf
    mask = rec.preprocessing.content_mask()
    if mask_black or mask_white:
        mask &= background_mask(rec.images, black=mask_black, white=mask_white)
    if default.depth_edge_rtol is not None:
        mask &= ~depth_edges(rec.depth, default.depth_edge_rtol)
    keep = select_pixels(cloud, conf, conf_percentile, conf_threshold, mask)
    keep = limit_pixels(keep, cap, seed)
    frames, rows, cols = np.nonzero(keep)
    return PointSelection(
        points=np.asarray(cloud)[keep].astype(np.float32),
        colors=_as_uint8_colors(rec.images[keep], "images"),
        frames=frames,
        pixels=np.stack([cols, rows], axis=-1).astype(np.float64),
        filter=chosen,
    )


# --------------------------------------------------------------------------------------------------
# COLMAP


def colmap_image_names(image_names: Sequence[str] | None, count: int, suffix: str | None = ".png") -> list[str]:
    """The image file names of a COLMAP model for `image_names`, checked: plain file names without
    whitespace (COLMAP's text format and its readers split on spaces), none hidden, no duplicates.

    suffix: the names' suffix is replaced by it (".png" for re-encoded images); None keeps the names
    as given (copies of the original files). None names give `frame_0000.png`, ...
    """
    if image_names is None:
        return [f"frame_{i:04d}.png" for i in range(count)]
    names = list(image_names)
    if len(names) != count:
        raise ValueError(f"image_names: expected {count} names (one per image), got {len(names)}")
    result = []
    for name in map(str, names):
        stem = Path(name).stem
        if not stem or name != Path(name).name or any(c.isspace() for c in name) or stem.startswith("."):
            raise ValueError(
                f"image_names: {name!r} is not a plain file name without whitespace (COLMAP splits on "
                "spaces); rename the file"
            )
        result.append(name if suffix is None else f"{stem}{suffix}")
    duplicates = sorted({n for n in result if result.count(n) > 1})
    if duplicates:
        raise ValueError(f"image_names: the names map to duplicate image files {duplicates}")
    return result


def _format_number(dtype: np.dtype) -> str:
    """printf format that round-trips values of `dtype`."""
    return "%.17g" if np.dtype(dtype).itemsize > 4 else "%.9g"


@dataclasses.dataclass(frozen=True)
class _Model:
    """A COLMAP model ready to serialize (one PINHOLE camera per image, ids from 1)."""

    sizes_hw: np.ndarray  # [S, 2]
    params: np.ndarray  # [S, 4] fx fy cx cy
    quat_wxyz: np.ndarray  # [S, 4]
    translation: np.ndarray  # [S, 3]
    names: list[str]
    points: np.ndarray  # [N, 3]
    colors: np.ndarray  # [N, 3] uint8
    point_image: np.ndarray  # [N] image index of each point's one observation
    point_index2d: np.ndarray  # [N] its index in that image's POINTS2D list
    image_points: list[tuple[np.ndarray, np.ndarray]]  # per image: xy [M, 2], point3D ids [M] (-1: none)


def _build_model(sizes_hw, intrinsics, extrinsics, names, points, colors, observations) -> _Model:
    count = len(names)
    rotation = extrinsics[:, :3, :3]
    with jax.enable_x64(True):  # float64 quaternions for float64 extrinsics
        quat_xyzw = np.asarray(_mat_to_quat(rotation.astype(np.float64)))
    quat_wxyz = np.concatenate([quat_xyzw[:, 3:], quat_xyzw[:, :3]], axis=1)
    params = np.stack([intrinsics[:, 0, 0], intrinsics[:, 1, 1], intrinsics[:, 0, 2], intrinsics[:, 1, 2]], 1)
    n = points.shape[0]
    if observations is None:
        frames, xy = np.zeros(0, np.int64), np.zeros((0, 2))
        point_image = np.full(n, -1, np.int64)  # points without tracks
    else:
        frames, xy = observations
        frames = np.asarray(frames).astype(np.int64)
        xy = np.asarray(xy, np.float64)
        if frames.shape != (n,) or xy.shape != (n, 2):
            raise ValueError(f"observations: expected (frames [{n}], xy [{n}, 2]) for {n} points, got "
                             f"{frames.shape} and {xy.shape}")
        if n and (frames.min() < 0 or frames.max() >= count):
            raise ValueError(f"observations: image indices must lie in [0, {count}), got [{frames.min()}, "
                             f"{frames.max()}]")
        point_image = frames
    order = np.argsort(frames, kind="stable")
    starts = np.searchsorted(frames[order], np.arange(count + 1))
    index2d = np.full(n, -1, np.int64)
    image_points = []
    for image in range(count):
        members = order[starts[image]:starts[image + 1]]
        index2d[members] = np.arange(members.size)
        if members.size:
            image_points.append((xy[members], members.astype(np.int64) + 1))
        else:  # one unmatched observation, so that no POINTS2D line is empty
            height, width = sizes_hw[image]
            image_points.append((np.array([[width / 2.0, height / 2.0]]), np.array([-1], np.int64)))
    return _Model(sizes_hw, params, quat_wxyz, extrinsics[:, :3, 3], names, points, colors, point_image,
                  index2d, image_points)


def _write_text(model: _Model, sparse_dir: Path, camera_fmt: str, pose_fmt: str, point_fmt: str) -> None:
    count = len(model.names)
    cameras = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
               f"# Number of cameras: {count}"]
    for index in range(count):
        height, width = (int(v) for v in model.sizes_hw[index])
        params = " ".join(camera_fmt % v for v in model.params[index])
        cameras.append(f"{index + 1} PINHOLE {width} {height} {params}")
    total = sum(len(ids) for _, ids in model.image_points)
    images = ["# Image list with two lines of data per image:",
              "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
              "#   POINTS2D[] as (X, Y, POINT3D_ID)",
              f"# Number of images: {count}, mean observations per image: {total / max(count, 1):g}"]
    for index in range(count):
        pose = " ".join(pose_fmt % v for v in (*model.quat_wxyz[index], *model.translation[index]))
        images.append(f"{index + 1} {pose} {index + 1} {model.names[index]}")
        xy, ids = model.image_points[index]
        images.append(" ".join(f"{x:.6f} {y:.6f} {i}" for (x, y), i in zip(xy.tolist(), ids.tolist(), strict=True)))
    n = model.points.shape[0]
    points = ["# 3D point list with one line of data per point:",
              "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
              f"# Number of points: {n}, mean track length: {1 if n and model.point_image.min() >= 0 else 0}"]
    line = f"%d {point_fmt} {point_fmt} {point_fmt} %d %d %d 0"
    points.extend(
        line % (i + 1, x, y, z, r, g, b) + (f" {image + 1} {idx}" if image >= 0 else "")
        for i, ((x, y, z), (r, g, b), image, idx) in enumerate(
            zip(model.points.tolist(), model.colors.tolist(), model.point_image.tolist(),
                model.point_index2d.tolist(), strict=True))
    )
    for name, lines in (("cameras.txt", cameras), ("images.txt", images), ("points3D.txt", points)):
        (sparse_dir / name).write_text("\n".join(lines) + "\n")


_PINHOLE_MODEL_ID = 1


def _write_binary(model: _Model, sparse_dir: Path) -> None:
    """COLMAP's binary model format (little endian): cameras.bin, images.bin, points3D.bin."""
    count = len(model.names)
    camera_type = np.dtype([("id", "<u4"), ("model", "<i4"), ("width", "<u8"), ("height", "<u8"),
                            ("params", "<f8", (4,))])
    cameras = np.zeros(count, camera_type)
    cameras["id"] = np.arange(1, count + 1)
    cameras["model"] = _PINHOLE_MODEL_ID
    cameras["width"], cameras["height"] = model.sizes_hw[:, 1], model.sizes_hw[:, 0]
    cameras["params"] = model.params
    (sparse_dir / "cameras.bin").write_bytes(np.uint64(count).tobytes() + cameras.tobytes())

    pose_type = np.dtype([("id", "<u4"), ("q", "<f8", (4,)), ("t", "<f8", (3,)), ("camera", "<u4")])
    observation_type = np.dtype([("xy", "<f8", (2,)), ("point", "<i8")])
    chunks = [np.uint64(count).tobytes()]
    for index in range(count):
        pose = np.zeros(1, pose_type)
        pose["id"], pose["camera"] = index + 1, index + 1
        pose["q"], pose["t"] = model.quat_wxyz[index], model.translation[index]
        xy, ids = model.image_points[index]
        observations = np.zeros(len(ids), observation_type)
        observations["xy"], observations["point"] = xy, ids
        chunks += [pose.tobytes(), model.names[index].encode() + b"\0", np.uint64(len(ids)).tobytes(),
                   observations.tobytes()]
    (sparse_dir / "images.bin").write_bytes(b"".join(chunks))

    fields = [("id", "<u8"), ("xyz", "<f8", (3,)), ("rgb", "u1", (3,)), ("error", "<f8"), ("track_length", "<u8")]
    tracked = bool(np.all(model.point_image >= 0))  # all points have one observation, or none has
    if tracked:
        fields += [("image", "<u4"), ("index2d", "<u4")]
    n = model.points.shape[0]
    records = np.zeros(n, np.dtype(fields))
    records["id"] = np.arange(1, n + 1)
    records["xyz"], records["rgb"] = model.points, model.colors
    if tracked:
        records["track_length"] = 1
        records["image"], records["index2d"] = model.point_image + 1, model.point_index2d
    (sparse_dir / "points3D.bin").write_bytes(np.uint64(n).tobytes() + records.tobytes())


def write_colmap(
    directory: str | os.PathLike,
    images: np.ndarray | None,
    extrinsics: np.ndarray,
    intrinsics: np.ndarray,
    points: np.ndarray,
    colors: np.ndarray,
    image_names: Sequence[str] | None = None,
    overwrite: bool = False,
    *,
    observations: tuple[np.ndarray, np.ndarray] | None = None,
    image_sizes: np.ndarray | None = None,
    image_files: Sequence[str | os.PathLike] | None = None,
    formats: Sequence[str] = COLMAP_FORMATS,
) -> Path:
    """Write a COLMAP model and its images; returns `directory`.

    Layout: `directory/sparse/0/{cameras,images,points3D}.{bin,txt}` (`formats`: "bin", COLMAP's
    binary format, which COLMAP, gsplat and nerfstudio read first; "txt") and `directory/images/`.
    images: `[S, H, W, 3]` float in [0, 1] or uint8, written as PNGs named `image_names` with the
        suffix `.png`; or None with `image_files`: the files are copied under their own names.
    image_sizes: `[S, 2]` (height, width) the cameras refer to (default: the images' size); given
        image files must have that size.
    extrinsics: `[S, 3, 4]` (or 4x4) OpenCV world-to-camera; intrinsics: `[S, 3, 3]`, zero skew.
    points: `[N, 3]` finite; colors: `[N, 3]` uint8 (or float in [0, 1]).
    observations: (image index `[N]`, pixel (x, y) `[N, 2]` in the camera's image, continuous
        coordinates): each point's one 2D observation and track element. Every image gets a
        non-empty POINTS2D list: one without points gets one observation with POINT3D_ID -1.
    One PINHOLE camera per image (`fx fy cx cy`); poses as COLMAP's w-first quaternion of the
    world-to-camera rotation and its translation; point errors 0. An existing `directory` is only
    replaced with `overwrite=True` and when it holds nothing but `sparse/` and `images/`.
    """
    extrinsics = np.asarray(extrinsics)
    intrinsics = np.asarray(intrinsics)
    formats = tuple(formats)
    if not formats or any(f not in COLMAP_FORMATS for f in formats):
        raise ValueError(f"formats: expected a non-empty subset of {COLMAP_FORMATS}, got {formats}")
    if images is None and image_files is None:
        raise ValueError("images: pass the images (array) or image_files (files to copy)")
    if images is not None:
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images: expected shape [S, H, W, 3] (channels last), got {tuple(images.shape)}")
        count = images.shape[0]
    else:
        count = len(image_files)
    if extrinsics.shape not in ((count, 3, 4), (count, 4, 4)):
        raise ValueError(f"extrinsics: expected shape ({count}, 3, 4), got {tuple(extrinsics.shape)}")
    if intrinsics.shape != (count, 3, 3):
        raise ValueError(f"intrinsics: expected shape ({count}, 3, 3), got {tuple(intrinsics.shape)}")
    for what, array in (("extrinsics", extrinsics), ("intrinsics", intrinsics)):
        if not np.all(np.isfinite(array)):
            raise ValueError(f"{what}: contains NaN or infinite values")
    if np.any(np.abs(intrinsics[:, 0, 1]) > 1e-6 * np.abs(intrinsics[:, 0, 0])):
        raise ValueError("intrinsics: PINHOLE cameras have zero skew, but K[:, 0, 1] is not 0")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape [N, 3], got {tuple(points.shape)}")
    if not np.all(np.isfinite(points)):
        raise ValueError("points: contains NaN or infinite values; filter them first (select_points does)")
    colors = _check_colors(colors, points)
    if image_files is not None:
        files = [Path(f) for f in image_files]
        if len(files) != count:
            raise ValueError(f"image_files: expected {count} files (one per camera), got {len(files)}")
        names = colmap_image_names([f.name for f in files] if image_names is None else image_names, count,
                                   suffix=None)
        file_sizes = np.asarray([_file_size_hw(f) for f in files], np.int64)
        sizes = file_sizes if image_sizes is None else np.asarray(image_sizes, np.int64)
        if sizes.shape != (count, 2):
            raise ValueError(f"image_sizes: expected shape ({count}, 2) of (height, width), got {sizes.shape}")
        mismatch = np.flatnonzero(np.any(file_sizes != sizes, axis=1))
        if mismatch.size:
            i = int(mismatch[0])
            raise ValueError(f"image_files: {str(files[i])!r} is {file_sizes[i, 1]}x{file_sizes[i, 0]} (W x H) "
                             f"but its camera is {sizes[i, 1]}x{sizes[i, 0]}")
    else:
        names = colmap_image_names(image_names, count)
        pixels = _as_uint8_colors(images, "images")
        sizes = np.tile(np.asarray(images.shape[1:3], np.int64), (count, 1))
        if image_sizes is not None and not np.array_equal(np.asarray(image_sizes), sizes):
            raise ValueError(f"image_sizes: the images are {images.shape[2]}x{images.shape[1]} (W x H); pass "
                             "image_sizes only with image_files, or images of the cameras' size")
    model = _build_model(sizes, intrinsics, extrinsics, names, points, colors, observations)
    if observations is not None:
        xy = np.asarray(observations[1])
        limit = sizes[model.point_image][:, ::-1]
        outside = np.any((xy < 0) | (xy > limit), axis=1)
        if outside.any():
            i = int(np.argmax(outside))
            raise ValueError(f"observations: {int(outside.sum())} pixel(s) outside their image, e.g. point {i} "
                             f"at {tuple(xy[i])} in image {model.point_image[i]} of {limit[i][0]}x{limit[i][1]}")

    with atomic_directory(directory, overwrite, COLMAP_ENTRIES) as temp_dir:
        sparse_dir = temp_dir / "sparse" / "0"
        sparse_dir.mkdir(parents=True)
        if "bin" in formats:
            _write_binary(model, sparse_dir)
        if "txt" in formats:
            _write_text(model, sparse_dir, _format_number(intrinsics.dtype), _format_number(extrinsics.dtype),
                        _format_number(points.dtype))
        image_dir = temp_dir / "images"
        image_dir.mkdir()
        if image_files is not None:
            for name, source in zip(names, files, strict=True):
                shutil.copyfile(source, image_dir / name)
        else:
            for name, image in zip(names, pixels, strict=True):
                Image.fromarray(np.ascontiguousarray(image)).save(image_dir / name, format="PNG")
    return Path(directory)


def _file_size_hw(path: Path) -> tuple[int, int]:
    try:
        with Image.open(path) as image:
            return image.height, image.width
    except (OSError, SyntaxError, ValueError) as error:
        raise ValueError(f"image_files: cannot read {str(path)!r} as an image ({error})") from error


def source_files(source: Any) -> list[Path] | None:
    """The image files of a `reconstruct` input (a folder, one file, a list of paths), in the order
    `jaxsparse.images.load_images` reads them; None for in-memory inputs (arrays, PIL images)."""
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.is_dir():
            return sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith(".")
                          and p.suffix.lower() in images_lib.IMAGE_SUFFIXES)
        return [path]
    if isinstance(source, (list, tuple)) and source and all(isinstance(s, (str, os.PathLike)) for s in source):
        return [Path(s) for s in source]
    return None


def check_colmap_names(source: Any, size: str = "original", names: Sequence[str] | None = None) -> None:
    """Raise ValueError now (before any model runs) if `source`'s images cannot be named in a COLMAP
    model: names with whitespace, hidden, or duplicated. `names` overrides (e.g. video frames)."""
    if size not in COLMAP_SIZES:
        raise ValueError(f"size: expected one of {COLMAP_SIZES}, got {size!r}")
    files = source_files(source)
    if names is None:
        if files is None:
            return
        names = [f.name for f in files]
    copies = size == "original" and files is not None
    colmap_image_names(names, len(names), suffix=None if copies else ".png")


def write_colmap_reconstruction(
    rec: Reconstruction,
    directory: str | os.PathLike,
    source: Any = None,
    size: str = "original",
    names: Sequence[str] | None = None,
    selection: PointSelection | None = None,
    overwrite: bool = False,
    formats: Sequence[str] = COLMAP_FORMATS,
) -> Path:
    """COLMAP model of a reconstruction (binary and text), as upstream's `demo_colmap.py` without BA.

    size "original": cameras from `rec.original_intrinsic()` at the original image sizes, 2D
        observations mapped back with `Preprocessed.to_original_points`; `source` is the input given
        to `reconstruct`: its files are copied under their own names, or (arrays) written as PNGs
        of the given images. "preprocessed": cameras of the model's input size and PNGs of the
        preprocessed images (`source` unused).
    names: image names (default the preprocessing's; e.g. the video frame names).
    selection: the points (default `reconstruction_points(rec, "colmap")`: the model's upstream
        filter and a 100k-point cap).
    """
    if size not in COLMAP_SIZES:
        raise ValueError(f"size: expected one of {COLMAP_SIZES}, got {size!r}")
    selection = reconstruction_points(rec, "colmap") if selection is None else selection
    given_names = None if names is None else list(names)
    names = list(rec.preprocessing.names) if names is None else list(names)
    count = rec.num_frames
    if size == "preprocessed":
        return write_colmap(directory, rec.images, rec.extrinsic, rec.intrinsic, selection.points,
                            selection.colors, names, overwrite,
                            observations=(selection.frames, selection.pixels), formats=formats)
    xy = np.empty_like(selection.pixels)
    for frame in range(count):
        members = selection.frames == frame
        xy[members] = rec.preprocessing.to_original_points(selection.pixels[members], frame=frame)
    sizes = np.asarray(rec.preprocessing.original_sizes, np.int64)
    intrinsics = rec.original_intrinsic()
    files = source_files(source)
    common = dict(observations=(selection.frames, xy), image_sizes=sizes, formats=formats)
    if files is not None:
        if len(files) != count:
            raise ValueError(f"source: {len(files)} image files, but the reconstruction has {count} frames")
        return write_colmap(directory, None, rec.extrinsic, intrinsics, selection.points, selection.colors,
                            given_names, overwrite,
                            image_files=files, **common)
    if source is None:
        raise ValueError("source: pass the images given to reconstruct (a folder, files or the array) to write "
                         "original-size images, or size='preprocessed'")
    originals = images_lib.load_images(source)
    if len(originals) != count or [tuple(s) for s in originals.sizes_hw] != [tuple(s) for s in sizes.tolist()]:
        raise ValueError(f"source: its images ({len(originals)}, sizes {originals.sizes_hw[:3]}...) do not match "
                         f"the reconstruction ({count}, sizes {sizes.tolist()[:3]}...)")
    pixels = np.stack([_frame_uint8(frame) for frame in originals.frames]) if len(set(originals.sizes_hw)) == 1 \
        else None
    if pixels is None:
        raise ValueError("source: in-memory images of different sizes; write them as files and pass the paths")
    return write_colmap(directory, pixels, rec.extrinsic, intrinsics, selection.points, selection.colors, names,
                        overwrite, **common)


def _frame_uint8(frame: Image.Image | np.ndarray) -> np.ndarray:
    if isinstance(frame, Image.Image):
        return np.asarray(frame.convert("RGB"))
    return _as_uint8_colors(frame, "images")


# --------------------------------------------------------------------------------------------------
# GLB (points + camera frustums)

# OpenCV camera axes (x right, y down, z forward) -> glTF's (y up, camera looking down -z).
OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0])


def frustum_corners(extrinsics: np.ndarray, intrinsics: np.ndarray, sizes_hw: np.ndarray,
                    depth: float) -> np.ndarray:
    """`[S, 5, 3]` world points of each camera's frustum: centre, then the image corners (top-left,
    top-right, bottom-right, bottom-left) at `depth` along the optical axis."""
    extrinsics = np.asarray(extrinsics, np.float64)[:, :3, :4]
    intrinsics = np.asarray(intrinsics, np.float64)
    sizes_hw = np.asarray(sizes_hw, np.float64)
    h, w = sizes_hw[:, 0], sizes_hw[:, 1]
    zeros = np.zeros_like(w)
    pixels = np.stack([np.stack([zeros, w, w, zeros], -1), np.stack([zeros, zeros, h, h], -1),
                       np.ones((len(w), 4))], -1)  # [S, 4, 3]
    rays = np.einsum("sij,skj->ski", np.linalg.inv(intrinsics), pixels)
    camera = np.concatenate([np.zeros((len(w), 1, 3)), rays * depth], axis=1)  # [S, 5, 3]
    rotation, translation = extrinsics[:, :, :3], extrinsics[:, :, 3]
    return np.einsum("sji,skj->ski", rotation, camera - translation[:, None, :])


def camera_colors(count: int) -> np.ndarray:
    """`[count, 3]` uint8 distinct hues, one per camera (and frame)."""
    hue = np.arange(count) / max(count, 1)
    channels = np.clip(np.abs((hue[:, None] * 6.0 + np.array([0.0, 4.0, 2.0])) % 6.0 - 3.0) - 1.0, 0.0, 1.0)
    return np.round(channels * 255).astype(np.uint8)


def frustum_scale(points: np.ndarray, extrinsics: np.ndarray) -> float:
    """A frustum depth that is visible but small: 5% of the scene's extent (points and cameras)."""
    centres = -np.einsum("sji,sj->si", np.asarray(extrinsics)[:, :3, :3], np.asarray(extrinsics)[:, :3, 3])
    everything = np.concatenate([np.asarray(points, np.float64).reshape(-1, 3), centres])
    extent = float(np.linalg.norm(np.percentile(everything, 95, axis=0) - np.percentile(everything, 5, axis=0)))
    return 0.05 * extent if extent > 0 else 0.1


def require_trimesh(what: str) -> Any:
    """The `trimesh` module, or a ValueError naming `what` and the extra that installs it."""
    try:
        import trimesh
    except ImportError as error:
        raise ValueError(f"{what}: GLB export needs trimesh: pip install 'jaxsparse[viewer]'") from error
    return trimesh


def write_glb(
    path: str | os.PathLike,
    points: np.ndarray,
    colors: np.ndarray,
    extrinsics: np.ndarray,
    intrinsics: np.ndarray,
    image_sizes: np.ndarray,
    scale: float | None = None,
) -> Path:
    """GLB scene (needs `trimesh`, extra `[viewer]`): the coloured point cloud ("points") and one
    pyramid mesh per camera ("camera_0000", ...: centre + image corners at depth `scale`, default
    `frustum_scale`). Coordinates are the world frame with OpenCV axes turned to glTF's
    (`OPENCV_TO_GLTF`: y and z negated), so the first camera looks down -z with y up.
    image_sizes: `[S, 2]` (height, width) the intrinsics refer to.
    """
    trimesh = require_trimesh("write_glb")
    points = _check_cloud(points)
    colors = _check_colors(colors, points)
    extrinsics = np.asarray(extrinsics)
    count = extrinsics.shape[0]
    if np.asarray(intrinsics).shape != (count, 3, 3) or np.asarray(image_sizes).shape != (count, 2):
        raise ValueError(f"intrinsics / image_sizes: expected ({count}, 3, 3) and ({count}, 2), got "
                         f"{np.asarray(intrinsics).shape} and {np.asarray(image_sizes).shape}")
    depth = frustum_scale(points, extrinsics) if scale is None else float(scale)
    scene = trimesh.Scene()
    rgba = np.concatenate([colors, np.full((len(colors), 1), 255, np.uint8)], axis=1)
    scene.add_geometry(trimesh.PointCloud(points.astype(np.float64) @ OPENCV_TO_GLTF, colors=rgba),
                       geom_name="points", node_name="points")
    corners = frustum_corners(extrinsics, intrinsics, image_sizes, depth) @ OPENCV_TO_GLTF
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1], [1, 3, 2], [1, 4, 3]])
    for index, (vertices, color) in enumerate(zip(corners, camera_colors(count), strict=True)):
        mesh = trimesh.Trimesh(vertices, faces, process=False,
                               face_colors=np.tile(np.append(color, 255), (len(faces), 1)))
        scene.add_geometry(mesh, geom_name=f"camera_{index:04d}", node_name=f"camera_{index:04d}")
    data = scene.export(file_type="glb")
    path = Path(path)
    with atomic_file(path) as stream:
        stream.write(data)
    return path


def write_glb_reconstruction(rec: Reconstruction, path: str | os.PathLike,
                             selection: PointSelection | None = None) -> Path:
    """GLB of a reconstruction: the cloud (default `reconstruction_points(rec, "cloud")`) and the
    cameras at the preprocessed image size."""
    selection = reconstruction_points(rec, "cloud") if selection is None else selection
    sizes = np.tile(np.asarray(rec.images.shape[1:3]), (rec.num_frames, 1))
    return write_glb(path, selection.points, selection.colors, rec.extrinsic, rec.intrinsic, sizes)

