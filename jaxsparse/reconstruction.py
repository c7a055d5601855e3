"""`Reconstruction` and `Tracks`: the results of `jaxsparse.reconstruct` / `jaxsparse.track` as host arrays."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np

from jaxsparse import images as images_lib
from jaxsparse.atomic import save_npz

# Version of the `.npz` layout written by `Reconstruction.save`. 1: `arrays()` as written before
# (float32 images, derived arrays, bare extras; no model name); 2: uint8 images, `extra_` / `meta_`
# prefixes, derived arrays optional, model / preprocessing / sparsity recorded.
FORMAT_VERSION = 2
_CORE = ("world_points", "world_points_conf", "depth", "depth_conf", "extrinsic", "intrinsic")
_DERIVED = ("depth_points", "original_intrinsic")
_RECORD = ("format_version", "model", "preprocess_method", "image_names", "original_sizes",
           "preprocess_transforms", "images", "sparsity", "cdf_threshold", "seconds", "random_init")


@dataclasses.dataclass
class Reconstruction:
    """One reconstructed scene (host NumPy arrays; S frames of the preprocessed H x W images).

    world_points, world_points_conf: `[S, H, W, 3]`, `[S, H, W]` from the point head (VGGT) or the
        global point map (pi3; confidence = sigmoid of its logits, raw logits in `extras`).
    depth, depth_conf: `[S, H, W]`; depth_points: `[S, H, W, 3]` = depth unprojected with the
        predicted cameras.
    extrinsic: `[S, 3, 4]` OpenCV world-to-camera; intrinsic: `[S, 3, 3]` for the preprocessed images
        (`original_intrinsic()` maps them to the original image resolutions).
    images: the preprocessed images `[S, H, W, 3]` in [0, 1]; preprocessing: how they were made.
    attention_stats: per global layer, `block_sparsity` and `skipped_fraction` arrays `[L]`.
    """

    model: str
    world_points: np.ndarray
    world_points_conf: np.ndarray
    depth: np.ndarray
    depth_conf: np.ndarray
    depth_points: np.ndarray
    extrinsic: np.ndarray
    intrinsic: np.ndarray
    images: np.ndarray
    preprocessing: images_lib.Preprocessed
    attention_stats: dict[str, np.ndarray]
    sparsity: float | None
    cdf_threshold: float | None
    extras: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    seconds: float | None = None
    tracks: Tracks | None = None
    tokens: int | None = None  # tokens of the global-attention sequence

    @property
    def num_frames(self) -> int:
        return int(self.images.shape[0])

    @property
    def mean_block_sparsity(self) -> float:
        return float(np.mean(self.attention_stats["block_sparsity"]))

    @property
    def mean_skipped_fraction(self) -> float:
        return float(np.mean(self.attention_stats["skipped_fraction"]))

    def original_intrinsic(self) -> np.ndarray:
        """Intrinsics `[S, 3, 3]` in pixels of each original (un-preprocessed) image."""
        return self.preprocessing.to_original_intrinsics(self.intrinsic)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array of the reconstruction by name (what `save_npz` writes)."""
        out = {
            name: getattr(self, name)
            for name in ("world_points", "world_points_conf", "depth", "depth_conf", "depth_points",
                         "extrinsic", "intrinsic", "images")
        }
        out["original_intrinsic"] = self.original_intrinsic()
        out["original_sizes"] = self.preprocessing.original_sizes
        out["preprocess_transforms"] = self.preprocessing.transforms
        out["image_names"] = np.asarray(self.preprocessing.names)
        for key, value in self.attention_stats.items():
            out[f"attention_{key}"] = value
        for key, value in self.extras.items():
            out[key] = value
        if self.tracks is not None:
            out.update({f"track_{k}": v for k, v in self.tracks.arrays().items()})
        return out

    def save(self, path: str | os.PathLike, *, compressed: bool = False, include_derived: bool = False,
             metadata: dict[str, Any] | None = None) -> Path:
        """Write the reconstruction to a `.npz` (format `FORMAT_VERSION`, atomic, umask permissions).

        Images are stored as uint8 (`round(255 x)`; exact for images decoded from 8-bit files) and
        come back as float32 `u8 / 255`. include_derived: also store `depth_points` and
        `original_intrinsic` (recomputed by `load` when absent). compressed: zip-deflate (smaller,
        slower). metadata: extra scalars or strings, stored as `meta_<key>` (`load_metadata`).
        """
        out: dict[str, Any] = {name: getattr(self, name) for name in _CORE}
        out.update(
            format_version=np.asarray(FORMAT_VERSION),
            model=np.asarray(self.model),
            preprocess_method=np.asarray(self.preprocessing.method),
            image_names=np.asarray(self.preprocessing.names),
            original_sizes=self.preprocessing.original_sizes,
            preprocess_transforms=self.preprocessing.transforms,
            images=np.round(np.clip(self.images, 0.0, 1.0) * 255.0).astype(np.uint8),
            sparsity=np.asarray(self.sparsity, np.float64),
            cdf_threshold=np.asarray(np.nan if self.cdf_threshold is None else self.cdf_threshold, np.float64),
            seconds=np.asarray(np.nan if self.seconds is None else self.seconds, np.float64),
        )
        if include_derived:
            out["depth_points"] = self.depth_points
            out["original_intrinsic"] = self.original_intrinsic()
        out.update({f"attention_{k}": v for k, v in self.attention_stats.items()})
        out.update({f"extra_{k}": v for k, v in self.extras.items()})
        if self.tracks is not None:
            out.update({f"track_{k}": v for k, v in self.tracks.arrays().items()})
        for key, value in (metadata or {}).items():
            out[f"meta_{key}"] = np.asarray(value)
        return save_npz(path, compressed=compressed, **out)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Reconstruction:
        """Read a `.npz` written by `save` (any format version up to `FORMAT_VERSION`, including the
        unversioned files of `arrays()`: float32 images, no model name: pi3 when `conf_logits` is
        there, else vggt)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"reconstruction: {str(path)!r} does not exist (expected a .npz)")
        try:
            with np.load(path, allow_pickle=False) as archive:
                data = {key: archive[key] for key in archive.files}
        except (OSError, ValueError) as error:
            raise ValueError(f"reconstruction: cannot read {str(path)!r} as a .npz ({error})") from error
        version = int(data["format_version"]) if "format_version" in data else 1
        if version > FORMAT_VERSION:
            raise ValueError(f"reconstruction: {str(path)!r} has format version {version}; this jaxsparse reads "
                             f"up to {FORMAT_VERSION} (upgrade jaxsparse)")
        missing = [k for k in (*_CORE, "images", "original_sizes", "preprocess_transforms", "image_names")
                   if k not in data]
        if missing:
            raise ValueError(f"reconstruction: {str(path)!r} is not a jaxsparse reconstruction (missing {missing})")
        images = data["images"]
        images = images.astype(np.float32) / np.float32(255.0) if images.dtype == np.uint8 else images
        preprocessing = images_lib.Preprocessed(
            images=images.astype(np.float32),
            original_sizes=data["original_sizes"].astype(np.int64),
            transforms=data["preprocess_transforms"].astype(np.float64),
            names=tuple(str(n) for n in data["image_names"]),
            method=str(data.get("preprocess_method", "unknown")),
        )
        if version >= 2:
            extras = {k[len("extra_"):]: v for k, v in data.items() if k.startswith("extra_")}
            model = str(data["model"])
        else:
            known = set(_CORE) | set(_DERIVED) | set(_RECORD)
            extras = {k: v for k, v in data.items() if k not in known and not k.startswith(("attention_", "track_"))}
            model = "pi3" if "conf_logits" in extras else "vggt"
        depth_points = data.get("depth_points")
        if depth_points is None:
            depth_points = _unproject_depth(data["depth"], data["extrinsic"], data["intrinsic"])
        track_fields = {k[len("track_"):]: v for k, v in data.items() if k.startswith("track_")}

        def optional(key: str) -> float | None:
            value = float(data[key]) if key in data else float("nan")
            return None if np.isnan(value) else value

        return cls(
            model=model,
            images=preprocessing.images,
            preprocessing=preprocessing,
            depth_points=depth_points,
            attention_stats={k[len("attention_"):]: v for k, v in data.items() if k.startswith("attention_")},
            sparsity=optional("sparsity") if optional("sparsity") is not None else float("nan"),
            cdf_threshold=optional("cdf_threshold"),
            extras=extras,
            seconds=optional("seconds"),
            tracks=Tracks(**track_fields) if track_fields else None,
            **{k: data[k] for k in _CORE},
        )

    @staticmethod
    def load_metadata(path: str | os.PathLike) -> dict[str, Any]:
        """The `metadata` given to `save` (and `random_init` of unversioned CLI outputs)."""
        with np.load(Path(path), allow_pickle=False) as archive:
            out = {k[len("meta_"):]: archive[k].item() for k in archive.files if k.startswith("meta_")}
            if "random_init" in archive.files:
                out.setdefault("random_init", archive["random_init"].item())
        return out


def _unproject_depth(depth: np.ndarray, extrinsic: np.ndarray, intrinsic: np.ndarray) -> np.ndarray:
    """NumPy twin of `geometry.depth_to_world_points` (no JAX start-up when loading a file):
    `[S, H, W]` depth -> `[S, H, W, 3]` world points, pixel centres at integers as upstream VGGT."""
    depth = depth[..., 0] if depth.ndim == 4 else depth
    dtype = np.promote_types(np.result_type(depth, intrinsic), np.float32)
    height, width = depth.shape[-2:]
    u = np.arange(width, dtype=dtype)[None, None, :]
    v = np.arange(height, dtype=dtype)[None, :, None]
    fx, fy = intrinsic[:, 0, 0, None, None], intrinsic[:, 1, 1, None, None]
    cx, cy = intrinsic[:, 0, 2, None, None], intrinsic[:, 1, 2, None, None]
    z = depth.astype(dtype)
    camera = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1)
    rotation, translation = extrinsic[:, :3, :3].astype(dtype), extrinsic[:, :3, 3].astype(dtype)
    world = np.einsum("sji,shwj->shwi", rotation, camera - translation[:, None, None, :])
    return world.astype(dtype)


@dataclasses.dataclass
class Tracks:
    """Query points tracked through all frames (VGGT track head).

    query_points: `[N, 2]` (x, y) pixels of the first original image, as given.
    tracks: `[S, N, 2]` (x, y) in pixels of each frame's original image; visibility, confidence:
    `[S, N]` in [0, 1]. `tracks_preprocessed` are the same points in the preprocessed images.
    Pixel coordinates put pixel centres at integers, as upstream VGGT.
    """

    query_points: np.ndarray
    tracks: np.ndarray
    visibility: np.ndarray
    confidence: np.ndarray
    tracks_preprocessed: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        return dataclasses.asdict(self)
