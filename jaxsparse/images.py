"""Image loading and the upstream preprocessing of VGGT and π³.

Everything here is NumPy + PIL (no JAX). Images come in as a directory, a path, a list of paths /
PIL images / arrays, or one array `[S, H, W, C]` / `[H, W, C]` / `[H, W]` (C = 1, 3 or 4; uint8,
uint16 (rescaled by 1/65535), or float in [0, 1]). They leave as a `Preprocessed`: float32
`[S, H, W, 3]` RGB in [0, 1], channels-last, plus the per-image affine map from original to
preprocessed pixel coordinates.

Pixel coordinates (unless a function says otherwise) are *continuous*: the top-left corner of the
image is (0, 0), pixel `(row i, col j)` covers `[j, j+1) x [i, i+1)` and its centre is
`(j + 0.5, i + 0.5)`. This is the convention of VGGT's intrinsics (principal point `(W/2, H/2)`) and of
COLMAP. Pass `integer_pixel_centers=True` to the point mappers for coordinates whose pixel centres are
at integers (array indices).

Upstream behaviour reproduced:
- `preprocess_vggt`: `vggt.utils.load_fn.load_and_preprocess_images` (modes "crop" and "pad").
- `preprocess_pi3`: `pi3.utils.basic.load_images_as_tensor` (pixel budget from the first image).
Both decode files as upstream: no EXIF rotation; an image with alpha is composited onto white (as
VGGT does for RGBA; π³ upstream drops alpha instead, which only differs where alpha < 255).
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import jax
import numpy as np
from PIL import Image

from jaxsparse import resources

DEFAULT_PATCH_SIZE = 14  # VGGT and pi3 (DINOv2 /14); models pass their own patch size
VGGT_TARGET_SIZE = 518
PI3_PIXEL_LIMIT = 255_000
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
# Largest image accepted, in pixels (width x height) of one input image: checked from a file's header
# before its pixels are decoded, and from an array's shape before any copy. 2^27 = 134,217,728 pixels
# (e.g. 16384 x 8192, about 400 MB as 8-bit RGB) stays below PIL's own decompression-bomb error.
MAX_IMAGE_PIXELS = 1 << 27


class ImageInputError(ValueError):
    """An image input that cannot be used: empty, unreadable, wrong shape, dtype or value range."""


# --------------------------------------------------------------------------------------------------
# Loading


@dataclass(frozen=True)
class LoadedImages:
    """Decoded RGB frames, not yet resized.

    `frames[i]` is a PIL image of mode "RGB" (from files, PIL images and uint8 arrays: resized with
    PIL's 8-bit path exactly as upstream) or a float32 array `[H, W, 3]` in [0, 1] (from float arrays).
    `names[i]` is the file name, or `frame_0000.png`, ... for in-memory inputs.
    """

    frames: tuple[Image.Image | np.ndarray, ...]
    names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def sizes_hw(self) -> list[tuple[int, int]]:
        """(height, width) of every frame."""
        return [_frame_size_hw(frame) for frame in self.frames]


# What `load_images` accepts.
ImageLike = str | os.PathLike | Image.Image | np.ndarray
ImageSource = str | os.PathLike | np.ndarray | Sequence[ImageLike] | LoadedImages


def load_images(source: ImageSource) -> LoadedImages:
    """Decode `source` into RGB frames (alpha composited onto white, grayscale replicated to RGB).

    `source` is one of: a directory (its image files sorted by name; other files are ignored), the
    path of one image file, a sequence of paths / PIL images / arrays (`[H, W]`, `[H, W, C]`), or one
    array `[S, H, W, C]`, `[H, W, C]` or `[H, W]` with C in {1, 3, 4}, uint8, uint16 or float in [0, 1].
    Raises `ImageInputError` (a ValueError) naming the offending input, `FileNotFoundError` for a
    missing path.
    """
    if isinstance(source, LoadedImages):
        return source
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.is_dir():
            return _load_directory(path)
        return LoadedImages((_load_file(path),), (path.name,))
    if isinstance(source, Image.Image):
        return LoadedImages((_pil_to_rgb(source, "the PIL image"),), (_default_name(0),))
    if isinstance(source, np.ndarray) or hasattr(source, "__array__"):
        return _load_array_stack(np.asarray(source))
    if isinstance(source, Sequence):
        if len(source) == 0:
            raise ImageInputError("images: got an empty list; at least one image is required")
        paths = [Path(item) for item in source if isinstance(item, (str, os.PathLike))]
        check_decode_budget([_header_size(p) for p in paths if p.is_file()], "images")
        frames, names = [], []
        for index, item in enumerate(source):
            if isinstance(item, (str, os.PathLike)):
                path = Path(item)
                if path.is_dir():
                    raise ImageInputError(f"images[{index}]: {path} is a directory, expected an image file")
                frames.append(_load_file(path))
                names.append(path.name)
            elif isinstance(item, Image.Image):
                frames.append(_pil_to_rgb(item, f"images[{index}]"))
                names.append(_default_name(index))
            elif isinstance(item, np.ndarray) or hasattr(item, "__array__"):
                frames.append(_array_to_frame(np.asarray(item), f"images[{index}]"))
                names.append(_default_name(index))
            else:
                raise ImageInputError(
                    f"images[{index}]: expected a path, a PIL image or an array, got {type(item).__name__}"
                )
        return LoadedImages(tuple(frames), tuple(names))
    raise ImageInputError(
        "images: expected a directory, a path, a list of paths/PIL images/arrays, or an array "
        f"[S, H, W, 3]; got {type(source).__name__}"
    )


def _default_name(index: int) -> str:
    return f"frame_{index:04d}.png"


def _load_directory(directory: Path) -> LoadedImages:
    files = sorted(
        p for p in directory.iterdir()
        if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_SUFFIXES
    )
    if not files:
        raise ImageInputError(
            f"images: directory {directory} contains no image files (looked for {', '.join(IMAGE_SUFFIXES)})"
        )
    check_decode_budget([_header_size(p) for p in files], f"images in {directory}")
    return LoadedImages(tuple(_load_file(p) for p in files), tuple(p.name for p in files))


# Bytes per decoded pixel held while loading and preprocessing: the RGB frame (3) and its float32 copy at
# the original size during the resize (12).
DECODED_BYTES_PER_PIXEL = 15


def check_decode_budget(sizes: Sequence[tuple[int, int]], what: str) -> None:
    """Refuse, before decoding, frames whose decoded pixels (`sizes`: (width, height) from the file headers)
    would not fit the host memory this process can still get (`resources.host_available_bytes`, with the
    safety factor every refusal applies): Linux kills an over-committed process without an exception."""
    needed = DECODED_BYTES_PER_PIXEL * sum(w * h for w, h in sizes)
    available = resources.host_available_bytes()
    if available is not None and needed > resources.SAFETY * available:
        largest = max(sizes, key=lambda size: size[0] * size[1])
        raise ImageInputError(
            f"{what}: decoding {len(sizes)} frames (up to {largest[0]}x{largest[1]}) needs about "
            f"{needed / 2**30:.1f} GiB, more than {resources.SAFETY:g} x the {available / 2**30:.1f} GiB this "
            "host has available (MemAvailable); pass fewer or smaller images"
        )


def _header_size(path: Path) -> tuple[int, int]:
    """(width, height) from the image file's header (nothing decoded); unreadable files are left to `_load_file`."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as image:
                return image.width, image.height
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError):
        return 0, 0


def _load_file(path: Path) -> Image.Image:
    if not path.exists():
        raise FileNotFoundError(f"image file not found: {path}")
    try:
        with warnings.catch_warnings():  # our own limit applies (below), not PIL's warning
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            image = Image.open(path)  # reads the header only
        with image:
            _check_pixel_count(image.width, image.height, f"image file {path}")
            image.load()
            return _pil_to_rgb(image, f"image file {path}")
    except ImageInputError:
        raise
    except Image.DecompressionBombError as error:  # PIL's own, larger limit, raised on the header
        raise ImageInputError(
            f"image file {path}: {error}; it exceeds the limit of {MAX_IMAGE_PIXELS:,} pixels per image "
            "(jaxsparse.images.MAX_IMAGE_PIXELS); downscale it first"
        ) from error
    except (OSError, SyntaxError, ValueError) as error:
        raise ImageInputError(f"cannot read image file {path}: {error}") from error


def _check_pixel_count(width: int, height: int, what: str) -> None:
    if width * height > MAX_IMAGE_PIXELS:
        raise ImageInputError(
            f"{what}: {width}x{height} = {width * height:,} pixels exceeds the limit of {MAX_IMAGE_PIXELS:,} "
            "pixels per image (jaxsparse.images.MAX_IMAGE_PIXELS); downscale it first"
        )


# 16-bit (and 32-bit integer) grayscale modes: PIL's convert("RGB") clips them at 255, so they are
# rescaled here instead (full range / 65535) and become float frames.
_WIDE_GRAY_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I")


def _pil_to_rgb(image: Image.Image, what: str) -> Image.Image | np.ndarray:
    """RGB copy of a PIL image; alpha (RGBA, LA, PA, palette transparency) composited onto white.

    16-bit grayscale becomes float32 `[H, W, 3]` (value / 65535) rather than PIL's clipped 8-bit
    conversion; 32-bit float images ("F") must lie in [0, 1], like float arrays. (PIL itself decodes
    16-bit RGB / RGBA files to 8 bits per channel.)
    """
    if image.width == 0 or image.height == 0:
        raise ImageInputError(f"{what}: has zero size {image.width}x{image.height}")
    _check_pixel_count(image.width, image.height, what)
    if image.mode in _WIDE_GRAY_MODES or image.mode == "F":
        values = np.asarray(image)
        if image.mode == "F":
            _check_array(values, what)
            gray = values.astype(np.float32)
        else:
            low, high = int(values.min()), int(values.max())
            if low < 0 or high > 65535:
                raise ImageInputError(
                    f"{what}: integer image of mode {image.mode} has values in [{low}, {high}]; expected 16-bit "
                    "values in [0, 65535]"
                )
            gray = (values.astype(np.float64) / 65535.0).astype(np.float32)
        return np.repeat(gray[:, :, None], 3, axis=-1)
    has_alpha = image.mode in ("RGBA", "LA", "PA", "La", "RGBa") or (
        image.mode == "P" and "transparency" in image.info
    )
    if has_alpha:
        rgba = image if image.mode == "RGBA" else image.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return Image.alpha_composite(white, rgba).convert("RGB")
    return image.convert("RGB")


def _load_array_stack(array: np.ndarray) -> LoadedImages:
    if array.ndim == 4:
        if array.shape[0] == 0:
            raise ImageInputError("images: got an array with 0 frames; at least one image is required")
        if array.shape[-1] not in (1, 3, 4):
            raise ImageInputError(
                f"images: expected an array [S, H, W, C] with C in (1, 3, 4) channels last, got shape "
                f"{tuple(array.shape)}"
            )
        _check_array(array, "images")
        frames = tuple(_array_to_frame(array[i], f"images[{i}]", checked=True) for i in range(array.shape[0]))
        return LoadedImages(frames, tuple(_default_name(i) for i in range(len(frames))))
    if array.ndim in (2, 3):
        return LoadedImages((_array_to_frame(array, "images"),), (_default_name(0),))
    raise ImageInputError(
        f"images: expected an array [S, H, W, 3], [H, W, 3] or [H, W], got shape {tuple(array.shape)}"
    )


def _check_array(array: np.ndarray, what: str) -> None:
    """dtype, channel count and value range of an image array `[..., H, W, C]` or `[H, W]`."""
    if array.ndim >= 2:
        height, width = array.shape[:2] if array.ndim in (2, 3) else array.shape[-3:-1]
        _check_pixel_count(int(width), int(height), what)
    if array.dtype in (np.uint8, np.uint16):
        pass
    elif np.issubdtype(array.dtype, np.floating):
        finite = np.isfinite(array)
        if not finite.all():
            raise ImageInputError(
                f"{what}: contains {int(array.size - finite.sum())} NaN or infinite values"
            )
        low, high = float(array.min()), float(array.max())
        if low < 0.0 or high > 1.0:
            raise ImageInputError(
                f"{what}: float images must lie in [0, 1], got values in [{low:g}, {high:g}] "
                "(for 0..255 data pass a uint8 array)"
            )
    else:
        raise ImageInputError(
            f"{what}: expected dtype uint8, uint16 or a float dtype in [0, 1], got {array.dtype}"
            + (" (convert 0..255 integers with .astype(np.uint8))" if np.issubdtype(array.dtype, np.integer) else "")
        )


def _array_to_frame(array: np.ndarray, what: str, checked: bool = False) -> Image.Image | np.ndarray:
    """One image array `[H, W]` / `[H, W, C]` -> RGB PIL image (uint8) or float32 `[H, W, 3]`."""
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3 or array.shape[-1] not in (1, 3, 4):
        raise ImageInputError(
            f"{what}: expected an image [H, W], [H, W, 1], [H, W, 3] or [H, W, 4] (channels last), "
            f"got shape {tuple(array.shape)}"
        )
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise ImageInputError(f"{what}: has zero size {array.shape[1]}x{array.shape[0]}")
    if not checked:
        _check_array(array, what)
    channels = array.shape[-1]
    if array.dtype == np.uint16:  # 16-bit data: the full range rescaled to [0, 1]
        array = (array.astype(np.float64) / 65535.0).astype(np.float32)
    if array.dtype == np.uint8:
        array = np.ascontiguousarray(array)
        image = Image.fromarray(np.ascontiguousarray(array[:, :, 0]) if channels == 1 else array)
        return _pil_to_rgb(image, what)
    array = array.astype(np.float32)
    if channels == 1:
        return np.repeat(array, 3, axis=-1)
    if channels == 4:
        alpha = array[:, :, 3:]
        return (array[:, :, :3] * alpha + (1.0 - alpha)).astype(np.float32)
    return np.ascontiguousarray(array)


def _frame_size_hw(frame: Image.Image | np.ndarray) -> tuple[int, int]:
    if isinstance(frame, Image.Image):
        return frame.height, frame.width
    return int(frame.shape[0]), int(frame.shape[1])


def resize_to_float(
    frame: Image.Image | np.ndarray, width: int, height: int, resample: Image.Resampling
) -> np.ndarray:
    """Resize with PIL and convert like torchvision's ToTensor: float32 `[height, width, 3]` in [0, 1].

    uint8 frames use PIL's 8-bit path (bit-identical to upstream); float frames are resized per
    channel in PIL mode "F" and clipped to [0, 1], as the 8-bit path clips.
    """
    if isinstance(frame, Image.Image):
        resized = np.asarray(frame.resize((width, height), resample))
        return resized.astype(np.float32) / np.float32(255.0)
    channels = [
        np.asarray(Image.fromarray(np.ascontiguousarray(frame[:, :, c])).resize((width, height), resample))
        for c in range(3)
    ]
    return np.clip(np.stack(channels, axis=-1), 0.0, 1.0).astype(np.float32)


def _frame_to_float(frame: Image.Image | np.ndarray) -> np.ndarray:
    if isinstance(frame, Image.Image):
        return np.asarray(frame).astype(np.float32) / np.float32(255.0)
    return frame.astype(np.float32)


# --------------------------------------------------------------------------------------------------
# Preprocessed images and their coordinate maps


@dataclass(frozen=True)
class Preprocessed:
    """Model-ready images and how they relate to the originals.

    images:         float32 `[S, H, W, 3]`, RGB in [0, 1], channels-last; H, W multiples of the model's patch size.
    original_sizes: int64 `[S, 2]`, (height, width) of each original image.
    transforms:     float64 `[S, 4]`, (scale_x, scale_y, offset_x, offset_y) with
                    `x_pre = scale_x * x_orig + offset_x`, `y_pre = scale_y * y_orig + offset_y` in
                    continuous pixel coordinates (see the module docstring).
    names:          one name per image (file names, or `frame_0000.png`, ...).
    method:         "vggt-crop", "vggt-pad", "pi3" or "none".
    """

    images: np.ndarray
    original_sizes: np.ndarray
    transforms: np.ndarray
    names: tuple[str, ...]
    method: str

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def image_size_hw(self) -> tuple[int, int]:
        """(H, W) of the preprocessed images."""
        return int(self.images.shape[1]), int(self.images.shape[2])

    def affine_matrices(self) -> np.ndarray:
        """float64 `[S, 3, 3]`: homogeneous original -> preprocessed pixel maps."""
        sx, sy, ox, oy = self.transforms.T
        matrices = np.zeros((len(self), 3, 3))
        matrices[:, 0, 0], matrices[:, 0, 2] = sx, ox
        matrices[:, 1, 1], matrices[:, 1, 2] = sy, oy
        matrices[:, 2, 2] = 1.0
        return matrices

    def to_original_intrinsics(self, intrinsics: np.ndarray) -> np.ndarray:
        """Intrinsics `[S, 3, 3]` of the preprocessed images -> intrinsics of the original images.

        `K_orig = A^-1 K` with A the original -> preprocessed pixel map. Float64 math; the result has
        the input's float dtype.
        """
        return self._apply_to_intrinsics(intrinsics, np.linalg.inv(self.affine_matrices()), "intrinsics")

    def to_preprocessed_intrinsics(self, intrinsics: np.ndarray) -> np.ndarray:
        """Intrinsics `[S, 3, 3]` of the original images -> intrinsics of the preprocessed images."""
        return self._apply_to_intrinsics(intrinsics, self.affine_matrices(), "intrinsics")

    def _apply_to_intrinsics(self, intrinsics: np.ndarray, maps: np.ndarray, what: str) -> np.ndarray:
        intrinsics = np.asarray(intrinsics)
        if intrinsics.shape != (len(self), 3, 3):
            raise ValueError(f"{what}: expected shape ({len(self)}, 3, 3), got {tuple(intrinsics.shape)}")
        dtype = intrinsics.dtype if np.issubdtype(intrinsics.dtype, np.floating) else np.float64
        return (maps @ intrinsics.astype(np.float64)).astype(dtype)

    def to_preprocessed_points(
        self, points: np.ndarray, frame: int | None = None, integer_pixel_centers: bool = False
    ) -> np.ndarray:
        """Pixel points (x, y) in original images -> the same points in the preprocessed images.

        points: `[S, ..., 2]` (one set per frame) when `frame` is None, else `[..., 2]` of that frame.
        integer_pixel_centers: the points use pixel centres at integers (array indices) instead of the
        continuous convention; the output then uses the same convention.
        """
        return self._map_points(points, frame, integer_pixel_centers, inverse=False)

    def to_original_points(
        self, points: np.ndarray, frame: int | None = None, integer_pixel_centers: bool = False
    ) -> np.ndarray:
        """Pixel points (x, y) in preprocessed images -> original images (inverse of the above)."""
        return self._map_points(points, frame, integer_pixel_centers, inverse=True)

    def _map_points(
        self, points: np.ndarray, frame: int | None, integer_pixel_centers: bool, inverse: bool
    ) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64)
        if points.ndim == 0 or points.shape[-1] != 2:
            raise ValueError(f"points: expected a last axis of 2 (x, y), got shape {tuple(points.shape)}")
        if frame is None:
            if points.ndim < 2 or points.shape[0] != len(self):
                raise ValueError(
                    f"points: with frame=None expected shape ({len(self)}, ..., 2), got {tuple(points.shape)}"
                )
            params = self.transforms.reshape((len(self),) + (1,) * (points.ndim - 2) + (4,))
        else:
            if not -len(self) <= frame < len(self):
                raise ValueError(f"frame: expected an index in [0, {len(self)}), got {frame}")
            params = self.transforms[frame]
        scale, offset = params[..., 0:2], params[..., 2:4]
        shift = 0.5 if integer_pixel_centers else 0.0
        points = points + shift
        mapped = (points - offset) / scale if inverse else points * scale + offset
        return mapped - shift

    def content_mask(self) -> np.ndarray:
        """bool `[S, H, W]`: pixels whose centre lies inside the original image (False on padding)."""
        height, width = self.image_size_hw
        xs = np.arange(width) + 0.5
        ys = np.arange(height) + 0.5
        sx, sy, ox, oy = (self.transforms[:, i] for i in range(4))
        orig_h, orig_w = self.original_sizes[:, 0], self.original_sizes[:, 1]
        inside_x = (xs[None] >= ox[:, None]) & (xs[None] <= ox[:, None] + sx[:, None] * orig_w[:, None])
        inside_y = (ys[None] >= oy[:, None]) & (ys[None] <= oy[:, None] + sy[:, None] * orig_h[:, None])
        return inside_y[:, :, None] & inside_x[:, None, :]


# --------------------------------------------------------------------------------------------------
# Preprocessing


def preprocess_vggt(
    images: ImageSource,
    mode: Literal["crop", "pad", "none"] = "crop",
    target_size: int = VGGT_TARGET_SIZE,
    patch_size: int = DEFAULT_PATCH_SIZE,
) -> Preprocessed:
    """VGGT's `load_and_preprocess_images(paths, mode)`, bit-exact for 8-bit inputs.

    crop: width -> target_size, height -> `round(h * target_size / w / p) * p`, p = patch_size (Python rounding,
          half to even), PIL BICUBIC; rows centre-cropped to target_size when taller (start
          `(new_h - target_size) // 2`).
    pad:  the longer side -> target_size, the other rounded to a multiple of p as above; then padded
          with white (1.0) to target_size x target_size, top/left getting `pad // 2`.
    none: no resizing (see `preprocess_none`).
    Images that end up with different shapes are padded with white to the largest H and W, centred
    the same way. Returns a `Preprocessed` `[S, H, W, 3]`.
    """
    if mode == "none":
        return preprocess_none(images, patch_size)
    if mode not in ("crop", "pad"):
        raise ValueError(f"mode: expected 'crop', 'pad' or 'none', got {mode!r}")
    if target_size <= 0 or target_size % patch_size:
        raise ValueError(f"target_size: expected a positive multiple of {patch_size}, got {target_size}")
    loaded = load_images(images)
    arrays, transforms = [], []
    for frame, name in zip(loaded.frames, loaded.names, strict=True):
        height, width = _frame_size_hw(frame)
        if mode == "pad" and width < height:
            new_height = target_size
            new_width = round(width * (new_height / height) / patch_size) * patch_size
        else:
            new_width = target_size
            new_height = round(height * (new_width / width) / patch_size) * patch_size
        if new_width == 0 or new_height == 0:
            raise ImageInputError(
                f"image {name}: size {width}x{height} is too elongated for mode {mode!r} "
                f"(a side would shrink to 0 pixels)"
            )
        array = resize_to_float(frame, new_width, new_height, Image.Resampling.BICUBIC)
        transform = [new_width / width, new_height / height, 0.0, 0.0]
        if mode == "crop" and new_height > target_size:
            start = (new_height - target_size) // 2
            array = array[start : start + target_size]
            transform[3] -= start
        if mode == "pad":
            array, (top, left) = _pad_white(array, target_size, target_size)
            transform[2] += left
            transform[3] += top
        arrays.append(array)
        transforms.append(transform)
    max_height = max(a.shape[0] for a in arrays)
    max_width = max(a.shape[1] for a in arrays)
    for index, array in enumerate(arrays):
        arrays[index], (top, left) = _pad_white(array, max_height, max_width)
        transforms[index][2] += left
        transforms[index][3] += top
    return Preprocessed(
        images=np.stack(arrays),
        original_sizes=np.asarray(loaded.sizes_hw, dtype=np.int64),
        transforms=np.asarray(transforms, dtype=np.float64),
        names=loaded.names,
        method=f"vggt-{mode}",
    )


def _pad_white(array: np.ndarray, height: int, width: int) -> tuple[np.ndarray, tuple[int, int]]:
    """Pad `[h, w, 3]` with 1.0 to `[height, width, 3]`; top/left get half (rounded down)."""
    pad_h, pad_w = height - array.shape[0], width - array.shape[1]
    if pad_h <= 0 and pad_w <= 0:
        return array, (0, 0)
    top, left = pad_h // 2, pad_w // 2
    padded = np.pad(array, ((top, pad_h - top), (left, pad_w - left), (0, 0)), constant_values=1.0)
    return padded, (top, left)


def pi3_target_size(
    width: int, height: int, pixel_limit: int = PI3_PIXEL_LIMIT, patch_size: int = DEFAULT_PATCH_SIZE
) -> tuple[int, int]:
    """π³'s uniform (width, height) for a first image of `width x height`.

    Scale to about `pixel_limit` pixels keeping the aspect ratio, round both sides to multiples of `patch_size`
    (Python rounding), then shrink the side that is too long relative to the aspect ratio until
    the product is at most `pixel_limit`.
    """
    scale = math.sqrt(pixel_limit / (width * height))
    target_w, target_h = width * scale, height * scale
    k, m = round(target_w / patch_size), round(target_h / patch_size)
    while (k * patch_size) * (m * patch_size) > pixel_limit:
        if m == 0 or (k > 0 and k / m > target_w / target_h):
            k -= 1
        else:
            m -= 1
    return max(1, k) * patch_size, max(1, m) * patch_size


def preprocess_pi3(
    images: ImageSource,
    mode: Literal["resize", "none"] = "resize",
    pixel_limit: int = PI3_PIXEL_LIMIT,
    patch_size: int = DEFAULT_PATCH_SIZE,
) -> Preprocessed:
    """π³'s `load_images_as_tensor`: every image resized (PIL LANCZOS) to one size from the first.

    The size comes from `pi3_target_size(first image, pixel_limit)`; other images are resized to it
    regardless of their own aspect ratio, as upstream does. `mode="none"` passes images through
    (`preprocess_none`). Returns a `Preprocessed` `[S, H, W, 3]`.
    """
    if mode == "none":
        return preprocess_none(images, patch_size)
    if mode != "resize":
        raise ValueError(f"mode: expected 'resize' or 'none' for pi3, got {mode!r}")
    if pixel_limit < patch_size * patch_size:
        raise ValueError(f"pixel_limit: expected at least {patch_size * patch_size}, got {pixel_limit}")
    loaded = load_images(images)
    first_h, first_w = _frame_size_hw(loaded.frames[0])
    target_w, target_h = pi3_target_size(first_w, first_h, pixel_limit, patch_size)
    arrays, transforms = [], []
    for frame in loaded.frames:
        height, width = _frame_size_hw(frame)
        arrays.append(resize_to_float(frame, target_w, target_h, Image.Resampling.LANCZOS))
        transforms.append([target_w / width, target_h / height, 0.0, 0.0])
    return Preprocessed(
        images=np.stack(arrays),
        original_sizes=np.asarray(loaded.sizes_hw, dtype=np.int64),
        transforms=np.asarray(transforms, dtype=np.float64),
        names=loaded.names,
        method="pi3",
    )


def preprocess_none(images: ImageSource, patch_size: int = DEFAULT_PATCH_SIZE) -> Preprocessed:
    """No resizing: images must all have one size whose sides are multiples of `patch_size`.

    uint8 becomes `u8 / 255` in float32, float is kept (as float32); alpha is composited onto white.
    """
    loaded = load_images(images)
    sizes = loaded.sizes_hw
    for (height, width), name in zip(sizes, loaded.names, strict=True):
        if height % patch_size or width % patch_size:
            raise ImageInputError(
                f"image {name}: preprocess 'none' needs sides that are multiples of {patch_size}, got "
                f"{width}x{height} (W x H); use 'crop' or 'pad' to resize"
            )
    if len(set(sizes)) > 1:
        listed = ", ".join(f"{n}: {w}x{h}" for (h, w), n in zip(sizes, loaded.names, strict=True))
        raise ImageInputError(f"images: preprocess 'none' needs one size for all images, got {listed}")
    count = len(loaded)
    return Preprocessed(
        images=np.stack([_frame_to_float(frame) for frame in loaded.frames]),
        original_sizes=np.asarray(sizes, dtype=np.int64),
        transforms=np.tile(np.array([1.0, 1.0, 0.0, 0.0]), (count, 1)),
        names=loaded.names,
        method="none",
    )


# --------------------------------------------------------------------------------------------------
# Query points


def validate_query_points(query_points: object, image_hw: tuple[int, int] | None, batch: int | None = None) -> None:
    """The one check of query points: `[B, N, 2]` (or `[N, 2]` when `batch` is None) (x, y) pixels,
    pixel centres at integers, inside an image of size `image_hw` (x in [0, W), y in [0, H)); with
    `image_hw=None` only shape and finiteness.

    Shapes are checked always (also on tracers); the values only when they are concrete, so call
    this (or the model eagerly) before a jitted call to get the out-of-image error.
    """
    shape = tuple(np.shape(query_points))
    if shape[-1:] != (2,) or len(shape) not in ((2, 3) if batch is None else (3,)):
        raise ValueError(
            f"query_points: expected shape [B, N, 2] (or [N, 2] for one sequence) of (x, y) pixel coordinates, "
            f"got {shape}"
        )
    if batch is not None and shape[0] != batch:
        raise ValueError(f"query_points: batch size {shape[0]} does not match the images' batch size {batch}")
    if shape[-2] == 0:
        raise ValueError("query_points: the query array is empty (N = 0); pass at least one (x, y) point")
    if isinstance(query_points, jax.core.Tracer):
        return
    points = np.asarray(query_points, np.float64).reshape((-1,) + shape[-2:])
    if not np.isfinite(points).all():
        raise ValueError("query_points: contains NaN or infinite coordinates")
    if image_hw is None:
        return
    height, width = image_hw
    x, y = points[..., 0], points[..., 1]
    outside = (x < 0) | (x >= width) | (y < 0) | (y >= height)
    if outside.any():
        b, n = np.argwhere(outside)[0]
        raise ValueError(
            f"query_points: {int(outside.sum())} point(s) outside the {width}x{height} image "
            f"(x must be in [0, {width}), y in [0, {height})), e.g. point {n} of batch {b}: "
            f"({x[b, n]:g}, {y[b, n]:g})"
        )
