"""MapAnything's host side: upstream's image preprocessing, and the optional per-view inputs of
`reconstruct` and the CLI, validated and mapped through that preprocessing into model inputs (NumPy).

Each input is one array for all views, a per-view list (None for a view without it), or a dict keyed
by image name (file name or its stem; views not named have none). Per view, in the view's ORIGINAL
image:

  intrinsics      [3, 3] pinhole K (pixels); mapped through the preprocessing.
  ray_directions  [H, W, 3] unit ray per pixel, camera frame, OpenCV axes (x right, y down, z forward);
                  for non-pinhole cameras. Not together with intrinsics for the same view.
  depth           [H, W] z-depth, 0 = invalid; needs intrinsics or ray_directions for that view.
  poses           [4, 4] or [3, 4] rigid pose, or a (quaternion (x, y, z, w), translation) pair (used as
                  given: upstream does not standardise its sign); camera-to-world, or world-to-camera
                  with `pose_convention="world_to_camera"`; any world frame. View 0 needs one if any
                  view has one (the model makes poses relative to it).
  metric          bool, or one bool per view: the view's depth / pose translations are metric
                  (upstream's `is_metric_scale`, default True).

Dense maps (rays, depth) are resized as upstream's loader resizes depth (OpenCV nearest to the scaled
size, then the same crop). Rays of intrinsics and depth along the ray are computed in float32 with
upstream's rounding, so the model receives what upstream's `infer` hands its forward.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxsparse import geometry
from jaxsparse import images as images_lib

# upstream's "fixed_mapping" targets of the 518 resolution set: aspect ratio (W / H) -> (W, H)
RESOLUTIONS_518 = {
    1.000: (518, 518), 1.321: (518, 392), 1.542: (518, 336), 1.762: (518, 294), 2.056: (518, 252),
    3.083: (518, 168), 0.757: (392, 518), 0.649: (336, 518), 0.567: (294, 518), 0.486: (252, 518),
}  # fmt: skip
POSE_CONVENTIONS = {"camera_to_world": "c2w", "c2w": "c2w", "world_to_camera": "w2c", "w2c": "w2c"}
VIEW_INPUTS = ("intrinsics", "ray_directions", "depth", "poses", "metric")
UNIT_TOLERANCE = 1e-3  # |ray| and |quaternion| must be 1 within this
ROTATION_TOLERANCE = 1e-4  # max |R^T R - I|


def target_size(sizes_hw: list[tuple[int, int]]) -> tuple[int, int]:
    """(W, H) of upstream's fixed mapping: the entry nearest to the mean aspect ratio W / H of all images."""
    aspect = sum(w / h for h, w in sizes_hw) / len(sizes_hw)
    return RESOLUTIONS_518[min(RESOLUTIONS_518, key=lambda key: abs(key - aspect))]


def preprocess(images: Any, mode: str | None = None) -> images_lib.Preprocessed:
    """Upstream `load_images(resize_mode="fixed_mapping")`: every image is scaled by
    `max(target / size) + 1e-8` (sides floored; PIL LANCZOS when shrinking, BICUBIC when enlarging)
    so that it covers the common target size, then centre-cropped (offsets floored) to it.
    mode "none": no resizing (sides must be multiples of 14). Files are decoded by
    `jaxsparse.images.load_images` (no EXIF rotation, unlike upstream)."""
    mode = "fixed_mapping" if mode is None else mode
    if mode == "none":
        return images_lib.preprocess_none(images)
    if mode != "fixed_mapping":
        raise ValueError(f"mode: expected 'fixed_mapping' or 'none' for mapanything, got {mode!r}")
    loaded = images_lib.load_images(images)
    target_w, target_h = target_size(loaded.sizes_hw)
    arrays, transforms = [], []
    for frame, (height, width) in zip(loaded.frames, loaded.sizes_hw, strict=True):
        scale = max(target_w / width, target_h / height) + 1e-8
        new_w, new_h = int(np.floor(width * scale)), int(np.floor(height * scale))
        resample = images_lib.Image.Resampling.LANCZOS if scale < 1 else images_lib.Image.Resampling.BICUBIC
        array = images_lib.resize_to_float(frame, new_w, new_h, resample)
        left, top = (new_w - target_w) // 2, (new_h - target_h) // 2
        arrays.append(array[top : top + target_h, left : left + target_w])
        transforms.append([new_w / width, new_h / height, -float(left), -float(top)])
    return images_lib.Preprocessed(
        images=np.stack(arrays),
        original_sizes=np.asarray(loaded.sizes_hw, dtype=np.int64),
        transforms=np.asarray(transforms, dtype=np.float64),
        names=loaded.names,
        method="mapanything",
    )


# --------------------------------------------------------------------------------------------------
# Upstream's float32 arithmetic (matches the fixtures bit for bit)


def _norm_fma(x: np.ndarray) -> np.ndarray:
    """float32 |x| over the last axis accumulated as fused multiply-adds (torch's CPU norm of the ray
    grid): `s = fma(x_i, x_i, s)`, emulated in float64 with one rounding to float32 per step."""
    total = np.zeros(x.shape[:-1], np.float32)
    for i in range(x.shape[-1]):
        c = x[..., i].astype(np.float64)
        total = (c * c + total.astype(np.float64)).astype(np.float32)
    return np.sqrt(total)[..., None]


def rays_of_intrinsics(intrinsics: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """float32 unit rays `[H, W, 3]` of a pinhole K at integer pixel coordinates, upstream's
    `get_rays_in_camera_frame`: `((u - cx) / fx, (v - cy) / fy, 1)` normalised, in float32."""
    k = np.asarray(intrinsics, np.float32)
    height, width = image_hw
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], axis=-1)
    return rays / _norm_fma(rays)


def depth_along_rays(depth_z: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """float32 depth along unit rays `[H, W]` from z-depth: `z * |r / r_z|`, rounded as the fixtures'
    upstream conversion (`infer`: the norm of z times the ray on the unit plane)."""
    plane = rays.astype(np.float32) / rays[..., 2:3].astype(np.float32)
    x, y, z = plane[..., 0], plane[..., 1], plane[..., 2]
    return depth_z.astype(np.float32) * np.sqrt((x * x + y * y) + z * z)


def resample_nearest(values: np.ndarray, prepared: images_lib.Preprocessed, view: int) -> np.ndarray:
    """A per-pixel map `[H0, W0, ...]` of a view's original image -> the preprocessed grid `[H, W, ...]`,
    as upstream's loader resizes depth: OpenCV INTER_NEAREST to the scaled size (source index
    `floor(dst / (scaled / original))`), then the same crop as the image."""
    height0, width0 = (int(s) for s in prepared.original_sizes[view])
    sx, sy, ox, oy = prepared.transforms[view]
    height, width = prepared.image_size_hw

    def index(size: int, original: int, scale: float, offset: float) -> np.ndarray:
        scaled = int(round(scale * original))
        step = 1.0 / (scaled / original)
        return np.minimum(np.floor((np.arange(size) - offset) * step).astype(np.int64), original - 1)

    rows, cols = index(height, height0, sy, oy), index(width, width0, sx, ox)
    return values[rows[:, None], cols[None, :]]


# --------------------------------------------------------------------------------------------------
# Per-view inputs


def _name_index(names: Sequence[str]) -> dict[str, int]:
    index: dict[str, int] = {}
    for i, name in enumerate(names):
        for key in {name, Path(name).stem}:
            index.setdefault(key, i)
    return index


def per_view(value: Any, key: str, names: Sequence[str]) -> list[Any]:
    """`value` as one entry per view: None, an array with a leading axis of one per view, a list/tuple
    of per-view entries (None for a view without it), or a dict keyed by image name or stem."""
    views = len(names)
    if value is None:
        return [None] * views
    if isinstance(value, Mapping):
        index, entries = _name_index(names), [None] * views
        unknown = sorted(str(k) for k in value if k not in index)
        if unknown:
            raise ValueError(f"{key}: no image is named {unknown} (the images: {list(names)})")
        for name, entry in value.items():
            if entries[index[name]] is not None:
                raise ValueError(f"{key}: view {index[name]} ({names[index[name]]}) is given twice, by name and stem")
            entries[index[name]] = entry
        return entries
    if isinstance(value, list | tuple):
        if len(value) != views:
            raise ValueError(f"{key}: expected one entry per view ({views} views; None for a view without "
                             f"one), got a list of {len(value)}")
        return list(value)
    array = np.asarray(value)
    if key == "metric" and array.ndim == 0:
        return [value] * views
    if array.ndim == 0 or array.shape[0] != views:
        raise ValueError(f"{key}: expected one entry per view along the first axis ({views} views), got shape "
                         f"{tuple(array.shape)}")
    return list(array)


def _finite(value: Any, where: str, shapes: tuple[tuple[int, ...], ...]) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: expected a float array of shape {' or '.join(map(str, shapes))}, got "
                         f"{type(value).__name__}") from exc
    if array.shape not in shapes:
        raise ValueError(f"{where}: expected shape {' or '.join(map(str, shapes))}, got {tuple(array.shape)}")
    if not np.isfinite(array).all():
        raise ValueError(f"{where}: {int((~np.isfinite(array)).sum())} non-finite values (NaN or inf)")
    return array


def _intrinsics(value: Any, where: str) -> np.ndarray:
    k = _finite(value, where, ((3, 3),))
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise ValueError(f"{where}: focal lengths fx = K[0, 0] and fy = K[1, 1] must be > 0, got "
                         f"{k[0, 0]:g}, {k[1, 1]:g}")
    if not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
        raise ValueError(f"{where}: expected a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {k.tolist()}")
    return k


def _rays(value: Any, where: str, size_hw: tuple[int, int]) -> np.ndarray:
    rays = _finite(value, where, (tuple(size_hw) + (3,),))
    norm = np.linalg.norm(rays, axis=-1)
    worst = float(np.abs(norm - 1).max())
    if worst > UNIT_TOLERANCE:
        raise ValueError(f"{where}: expected unit vectors (|r| = 1 within {UNIT_TOLERANCE:g}), got |r| in "
                         f"[{norm.min():.4g}, {norm.max():.4g}]")
    return rays


def _depth(value: Any, where: str, size_hw: tuple[int, int]) -> np.ndarray:
    depth = _finite(value, where, (tuple(size_hw),))
    if (depth < 0).any():
        raise ValueError(f"{where}: z-depth must be >= 0 (0 = invalid), got {int((depth < 0).sum())} negative "
                         f"values (min {depth.min():g})")
    return depth


def _pose(value: Any, where: str, convention: str) -> tuple[np.ndarray, np.ndarray]:
    """A pose -> camera-to-world (quaternion (x, y, z, w) float32 [4], translation float32 [3])."""
    if isinstance(value, tuple | list) and len(value) == 2:
        quat = _finite(value[0], f"{where} quaternion", ((4,),))
        trans = _finite(value[1], f"{where} translation", ((3,),))
        norm = float(np.linalg.norm(quat))
        if abs(norm - 1) > UNIT_TOLERANCE:
            raise ValueError(f"{where}: the quaternion (x, y, z, w) of a rotation has norm 1 (within "
                             f"{UNIT_TOLERANCE:g}), got {norm:.6g}")
        if convention == "w2c":  # inverse rotation: the conjugate; camera centre -R^T t
            rotation = np.asarray(geometry.quat_to_mat(quat), np.float64)
            quat, trans = quat * np.array([-1, -1, -1, 1]), -rotation.T @ trans
        return quat.astype(np.float32), trans.astype(np.float32)
    matrix = _finite(value, where, ((4, 4), (3, 4)))
    if matrix.shape == (4, 4) and not np.allclose(matrix[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"{where}: the last row of a 4x4 pose must be [0, 0, 0, 1], got {matrix[3].tolist()}")
    rotation = matrix[:3, :3]
    error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    det = float(np.linalg.det(rotation))
    if error > ROTATION_TOLERANCE or det <= 0:
        raise ValueError(f"{where}: expected a rigid transform (a rotation: R^T R = I within {ROTATION_TOLERANCE:g} "
                         f"and det +1), got max |R^T R - I| = {error:.2e}, det {det:.4g}")
    c2w = matrix[:3] if convention == "c2w" else np.concatenate([rotation.T, -rotation.T @ matrix[:3, 3:]], axis=1)
    quat = np.asarray(geometry.mat_to_quat(c2w[:, :3].astype(np.float32)))
    return quat.astype(np.float32), c2w[:, 3].astype(np.float32)


def _flag(value: Any, where: str) -> bool:
    if not isinstance(value, bool | np.bool_) and not (isinstance(value, np.ndarray) and value.shape == ()
                                                       and value.dtype == bool):
        raise ValueError(f"{where}: expected True or False, got {value!r}")
    return bool(value)


def prepare_view_inputs(
    prepared: images_lib.Preprocessed,
    intrinsics: Any = None,
    ray_directions: Any = None,
    depth: Any = None,
    poses: Any = None,
    metric: Any = None,
    pose_convention: str = "camera_to_world",
) -> dict[str, np.ndarray]:
    """Validate the per-view inputs (module docstring) of the S preprocessed views and map them into model
    inputs with a batch axis of 1, or `{}` when none is given (the images-only program).

    Returns every geometric input of `MapAnything.__call__` at once, float32, zeros where a view has none:
    `intrinsics [1, S, 3, 3]` (mapped, `Preprocessed.to_preprocessed_intrinsics`), `ray_directions
    [1, S, H, W, 3]` (of the intrinsics, or the given rays resized), `depth_along_ray [1, S, H, W]`,
    `camera_pose_quats [1, S, 4]` / `camera_pose_trans [1, S, 3]` (camera-to-world), `is_metric_scale`,
    and the bool masks `has_intrinsics`, `has_ray_directions`, `has_depth`, `has_pose` `[1, S]`: one
    compiled forward serves every combination and subset. Errors name the key and the view."""
    if pose_convention not in POSE_CONVENTIONS:
        raise ValueError(f"pose_convention: expected one of {sorted(POSE_CONVENTIONS)}, got {pose_convention!r}")
    convention = POSE_CONVENTIONS[pose_convention]
    names = list(prepared.names)
    views, (height, width) = len(names), prepared.image_size_hw
    given = {key: per_view(value, key, names) for key, value in (
        ("intrinsics", intrinsics), ("ray_directions", ray_directions), ("depth", depth), ("poses", poses),
        ("metric", metric))}
    if all(entry is None for key in ("intrinsics", "ray_directions", "depth", "poses") for entry in given[key]):
        if metric is not None:
            raise ValueError("metric: says whether the views' depth and pose translations are metric; no view "
                             "has depth or a pose")
        return {}
    out = {
        "intrinsics": np.tile(np.eye(3, dtype=np.float32), (views, 1, 1)),
        "ray_directions": np.zeros((views, height, width, 3), np.float32),
        "depth_along_ray": np.zeros((views, height, width), np.float32),
        "camera_pose_quats": np.tile(np.float32([0, 0, 0, 1]), (views, 1)),
        "camera_pose_trans": np.zeros((views, 3), np.float32),
        "is_metric_scale": np.ones(views, bool),
        **{f"has_{key}": np.zeros(views, bool) for key in ("intrinsics", "ray_directions", "depth", "pose")},
    }
    for i, name in enumerate(names):
        size_hw = tuple(int(s) for s in prepared.original_sizes[i])
        where = {key: f"{key}[{i}] (view {i}, {name})" for key in VIEW_INPUTS}
        k, rays, z, pose, flag = (given[key][i] for key in VIEW_INPUTS)
        if k is not None and rays is not None:
            raise ValueError(f"intrinsics[{i}] / ray_directions[{i}] (view {i}, {name}): give one of them, not "
                             "both (both describe the view's camera)")
        if k is not None:
            k_pre = prepared.affine_matrices()[i] @ _intrinsics(k, where["intrinsics"])  # as to_preprocessed_intrinsics
            out["intrinsics"][i] = k_pre
            out["ray_directions"][i] = rays_of_intrinsics(k_pre, (height, width))
            out["has_intrinsics"][i] = out["has_ray_directions"][i] = True
        elif rays is not None:
            out["ray_directions"][i] = resample_nearest(_rays(rays, where["ray_directions"], size_hw), prepared, i)
            out["has_ray_directions"][i] = True
        if z is not None:
            if k is None and rays is None:
                raise ValueError(f"{where['depth']}: depth needs the view's camera; give intrinsics[{i}] or "
                                 f"ray_directions[{i}] too (z-depth means nothing without it)")
            z_pre = resample_nearest(_depth(z, where["depth"], size_hw), prepared, i)
            view_rays = out["ray_directions"][i]
            behind = (z_pre > 0) & (view_rays[..., 2] <= 0)
            if behind.any():
                raise ValueError(f"{where['depth']}: {int(behind.sum())} pixels have depth but a ray with z <= 0 "
                                 "(z-depth needs rays in front of the camera)")
            with np.errstate(divide="ignore", invalid="ignore"):  # rays with z <= 0 where there is no depth
                out["depth_along_ray"][i] = np.where(z_pre > 0, depth_along_rays(z_pre, view_rays), 0)
            out["has_depth"][i] = True
        if pose is not None:
            out["camera_pose_quats"][i], out["camera_pose_trans"][i] = _pose(pose, where["poses"], convention)
            out["has_pose"][i] = True
        if flag is not None:
            out["is_metric_scale"][i] = _flag(flag, where["metric"])
    posed = [i for i in range(views) if out["has_pose"][i]]
    if posed and not out["has_pose"][0]:
        raise ValueError(f"poses[0] (view 0, {names[0]}): views {posed} have poses but view 0, the reference view "
                         "the model makes them relative to, has none; give view 0 a pose or reorder the images")
    return {key: value[None] for key, value in out.items()}


# --------------------------------------------------------------------------------------------------
# Files (`jaxsparse reconstruct --inputs`)

FILE_KEYS = {"intrinsics": "intrinsics", "rays": "ray_directions", "depth": "depth", "pose": "poses",
             "metric": "metric"}


def _file_value(key: str, array: np.ndarray, where: str) -> Any:
    if key == "pose" and array.shape == (7,):  # quaternion x y z w, then translation
        return array[:4], array[4:]
    if key == "metric":
        if array.shape not in ((), (1,)):
            raise ValueError(f"{where}: expected one bool (or 0 / 1), got shape {array.shape}")
        value = array.reshape(())
        if value.dtype != bool and value not in (0, 1):
            raise ValueError(f"{where}: expected a bool (or 0 / 1), got {value}")
        return bool(value)
    return array


def read_view_inputs(path: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """Per-view inputs from a file or folder -> `reconstruct` keyword arguments keyed by image name.

    An `.npz` with keys `NAME/KEY`, or a folder of files `NAME.KEY.npy` (`NAME.KEY.txt`: numbers, for
    the small ones); NAME is an image's file name or stem, KEY one of `intrinsics` [3, 3], `rays`
    [H, W, 3], `depth` [H, W] (z-depth, 0 = invalid), `pose` [4, 4] / [3, 4] or [7] (quaternion x y z w,
    then translation), `metric` (0 / 1). Every key is optional per view."""
    source = Path(path)
    entries: list[tuple[str, str, Any]] = []
    if source.is_dir():
        for file in sorted(source.iterdir()):
            parts = file.name.rsplit(".", 2)
            if file.name.startswith(".") or len(parts) != 3 or parts[2] not in ("npy", "txt"):
                continue
            name, key, suffix = parts
            try:
                array = np.load(file) if suffix == "npy" else np.loadtxt(file, ndmin=1)
            except ValueError as exc:
                raise ValueError(f"--inputs: cannot read {str(file)!r} ({exc})") from exc
            entries.append((name, key, array))
        if not entries:
            raise ValueError(f"--inputs: {str(source)!r} holds no NAME.KEY.npy / NAME.KEY.txt files "
                             f"(KEY one of {sorted(FILE_KEYS)})")
    elif source.is_file() and source.suffix == ".npz":
        with np.load(source) as archive:
            for item in archive.files:
                name, _, key = item.rpartition("/")
                if not name:
                    raise ValueError(f"--inputs: {str(source)!r}: key {item!r} is not NAME/KEY "
                                     f"(KEY one of {sorted(FILE_KEYS)})")
                entries.append((name, key, archive[item]))
    else:
        raise ValueError(f"--inputs: {str(source)!r} is neither a folder nor an .npz file")
    out: dict[str, dict[str, Any]] = {}
    for name, key, array in entries:
        if key not in FILE_KEYS:
            raise ValueError(f"--inputs: {name}.{key}: unknown key {key!r}; expected one of {sorted(FILE_KEYS)}")
        if (key, array.shape) in (("intrinsics", (9,)), ("pose", (12,)), ("pose", (16,))):  # one line of text
            array = array.reshape(3, 3) if key == "intrinsics" else array.reshape(-1, 4)
        value = _file_value(key, np.asarray(array), f"--inputs: {name}.{key}")
        out.setdefault(FILE_KEYS[key], {})[name] = value
    return out
