"""Bad and unusual inputs of `jaxsparse.reconstruct`: what upstream accepts is accepted (result asserted),
what is refused gets a specific error before any model is compiled, and the caller's arrays are not altered.

The toy model (tests/toy_model.py, patch 7, preprocess "none") keeps the accepted runs to one cheap
compile per shape; VGGT's and π³'s resizing rules are asserted on their preprocessing functions, which is
what `reconstruct` calls for those models."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

import jaxsparse
from jaxsparse import images as images_lib
from jaxsparse import models, resources
from jaxsparse.images import ImageInputError, pi3_target_size, preprocess_pi3, preprocess_vggt
from tests import toy_model
from tests.badinput import png_bytes, write_png16

H, W = 14, 21


@pytest.fixture(scope="module")
def toy():
    return models.init_random("toy", toy_model.ToyConfig(), 0)


def _rgb(seed: int = 0, frames: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (frames, H, W, 3), dtype=np.uint8)


# --- accepted ------------------------------------------------------------------------------------


def test_badinput_reconstruct_one_frame_in_every_form(toy, tmp_path):
    frame = _rgb()[0]
    Image.fromarray(frame).save(tmp_path / "one.png")
    expected = frame.astype(np.float32) / 255
    for source in (frame, frame[None], [frame], tmp_path / "one.png", str(tmp_path), Image.fromarray(frame)):
        rec = jaxsparse.reconstruct(source, sparsity=0, model=toy)
        assert rec.num_frames == 1 and rec.depth.shape == (1, H, W)
        np.testing.assert_array_equal(rec.images[0], expected)
        assert np.all(np.isfinite(rec.world_points))


def test_badinput_reconstruct_grayscale_rgba_palette_and_16_bit(toy, tmp_path):
    rng = np.random.default_rng(1)
    gray = rng.integers(0, 256, (H, W), dtype=np.uint8)
    rgba = rng.integers(0, 256, (H, W, 4), dtype=np.uint8)
    palette = Image.new("P", (W, H))
    palette.putdata(rng.integers(0, 4, H * W).tolist())
    palette.putpalette([255, 0, 0, 0, 255, 0, 0, 0, 255, 10, 20, 30] + [0] * (256 * 3 - 12))
    palette.save(tmp_path / "palette.png", transparency=2)
    gray16 = rng.integers(0, 65536, (H, W, 1), dtype=np.uint16)
    write_png16(tmp_path / "gray16.png", gray16)
    rgb16 = rng.integers(0, 65536, (H, W, 3), dtype=np.uint16)
    write_png16(tmp_path / "rgb16.png", rgb16)

    rec = jaxsparse.reconstruct([gray, rgba, tmp_path / "palette.png", tmp_path / "gray16.png",
                                 tmp_path / "rgb16.png", rgb16], sparsity=0, model=toy)
    assert rec.num_frames == 6 and rec.depth.shape == (6, H, W)
    images = rec.images
    np.testing.assert_array_equal(images[0], np.repeat(gray[:, :, None], 3, -1) / np.float32(255))
    alpha = rgba[..., 3:] / 255.0  # composited onto white (8-bit rounding of PIL's alpha_composite)
    np.testing.assert_allclose(images[1], rgba[..., :3] / 255.0 * alpha + (1 - alpha), atol=1.01 / 255)
    index = np.asarray(palette)
    colors = np.array([[255, 0, 0], [0, 255, 0], [255, 255, 255], [10, 20, 30]]) / 255.0  # index 2 -> white
    np.testing.assert_allclose(images[2], colors[index], atol=1e-7)
    # 16-bit gray: the full range rescaled (upstream's PIL convert("RGB") would clip everything above 255 to white)
    np.testing.assert_allclose(images[3], np.repeat(gray16 / 65535.0, 3, -1), rtol=0, atol=1e-7)
    # 16-bit RGB files: PIL decodes them to 8 bits per channel (the high byte)
    np.testing.assert_array_equal(images[4], (rgb16 >> 8).astype(np.float32) / np.float32(255))
    # uint16 arrays: / 65535
    np.testing.assert_allclose(images[5], rgb16 / 65535.0, rtol=0, atol=1e-7)


def test_badinput_reconstruct_mixed_sizes_as_upstream():
    """Mixed sizes are accepted by VGGT (each resized, then padded white to the largest) and by π³
    (all resized to the first image's size); `reconstruct` calls exactly these for those models."""
    tall, wide = np.zeros((300, 100, 3), np.uint8), np.full((100, 300, 3), 255, np.uint8)
    crop = preprocess_vggt([wide, tall])  # wide -> 518 x 168, tall -> 518 x 1554 cropped to 518
    assert crop.images.shape == (2, 518, 518, 3)
    top = (518 - 168) // 2
    assert np.all(crop.images[0, :top] == 1.0) and np.all(crop.images[0, top + 168:] == 1.0)
    np.testing.assert_allclose(crop.transforms[1], [518 / 100, 1554 / 300, 0, -((1554 - 518) // 2)])
    pi3 = preprocess_pi3([wide, tall])
    width, height = pi3_target_size(300, 100)  # from the first image, applied to all
    assert pi3.images.shape == (2, height, width, 3)
    np.testing.assert_allclose(pi3.transforms[1, :2], [width / 100, height / 300])


def test_badinput_reconstruct_does_not_alter_the_callers_array(toy):
    frames = np.random.default_rng(2).uniform(0, 1, (1, H, W, 4)).astype(np.float64)
    copy = frames.copy()
    jaxsparse.reconstruct(frames, sparsity=0, model=toy)
    np.testing.assert_array_equal(frames, copy)
    bad = copy.copy()
    bad[0, 0, 0, 0] = np.nan
    before = bad.copy()
    with pytest.raises(ImageInputError):
        jaxsparse.reconstruct(bad, model=toy)
    np.testing.assert_array_equal(bad, before)


# --- refused before anything compiles --------------------------------------------------------------


def _array_cases():
    rgb = _rgb(frames=2).astype(np.float32) / 255
    nan, inf = rgb.copy(), rgb.copy()
    nan[1, 3, 4, 0] = np.nan
    inf[0, 0, 0, 2] = -np.inf
    return [
        ("no frames", np.zeros((0, H, W, 3), np.uint8), "0 frames"),
        ("empty list", [], "empty list"),
        ("NaN", nan, "1 NaN or infinite"),
        ("inf", inf, "1 NaN or infinite"),
        ("float 0..255", rgb * 255, r"float images must lie in \[0, 1\], got values in \[.*, 25\d"),
        ("negative", rgb - 0.75, r"must lie in \[0, 1\], got values in \[-0\.7"),
        ("int64 0..255", (rgb * 255).astype(np.int64), r"got int64 \(convert 0..255 integers with .astype"),
        ("int8", np.zeros((H, W, 3), np.int8), "got int8"),
        ("bool", np.ones((H, W, 3), bool), "got bool"),
        ("complex", np.ones((H, W, 3), np.complex64), "got complex64"),
        ("rank 5", np.zeros((1, 2, H, W, 3), np.uint8), r"got shape \(1, 2, 14, 21, 3\)"),
        ("rank 1", np.zeros((W,), np.uint8), r"got shape \(21,\)"),
        ("2 channels", np.zeros((2, H, W, 2), np.uint8), r"C in \(1, 3, 4\).*got shape \(2, 14, 21, 2\)"),
        ("5 channels", np.zeros((H, W, 5), np.uint8), r"got shape \(14, 21, 5\)"),
        ("channels first", np.zeros((2, 3, H, W), np.uint8), r"channels last, got shape \(2, 3, 14, 21\)"),
        ("zero width", np.zeros((H, 0, 3), np.uint8), "zero size 0x14"),
        ("zero height in a list", [np.zeros((0, W, 3), np.uint8)], r"images\[0\]: has zero size 21x0"),
        ("not an image", [np.zeros((H, W, 3), np.uint8), {"x": 1}], r"images\[1\]: expected a path, a PIL image"),
        ("a number", 42, "expected a directory, a path"),
        ("wrong size for 'none'", np.zeros((H + 1, W, 3), np.uint8), "multiples of 7, got 21x15"),
        ("two sizes for 'none'", [np.zeros((H, W, 3), np.uint8), np.zeros((W, H, 3), np.uint8)], "one size"),
    ]


@pytest.mark.parametrize(("source", "message"), [c[1:] for c in _array_cases()], ids=[c[0] for c in _array_cases()])
def test_badinput_reconstruct_refuses_arrays(toy, no_compile, source, message):
    with pytest.raises(ImageInputError, match=message):
        jaxsparse.reconstruct(source, model=toy)


def test_badinput_reconstruct_refuses_files_and_folders(toy, no_compile, tmp_path, monkeypatch):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ImageInputError, match="contains no image files"):
        jaxsparse.reconstruct(empty, model=toy)
    others = tmp_path / "others"
    others.mkdir()
    (others / "notes.txt").write_text("text")
    (others / "model.safetensors").write_bytes(b"\0" * 16)
    (others / ".hidden.png").write_bytes(b"")
    with pytest.raises(ImageInputError, match="contains no image files"):
        jaxsparse.reconstruct(others, model=toy)
    (tmp_path / "text.png").write_text("not an image at all")
    (tmp_path / "zero.png").write_bytes(b"")
    good = tmp_path / "good.png"
    Image.fromarray(_rgb()[0]).save(good)
    (tmp_path / "truncated.png").write_bytes(good.read_bytes()[:60])
    for name in ("text.png", "zero.png", "truncated.png"):
        with pytest.raises(ImageInputError, match=f"cannot read image file .*{name}"):
            jaxsparse.reconstruct([good, tmp_path / name], model=toy)
    with pytest.raises(FileNotFoundError, match="missing.png"):
        jaxsparse.reconstruct([good, tmp_path / "missing.png"], model=toy)
    with pytest.raises(ImageInputError, match="is a directory"):
        jaxsparse.reconstruct([good, empty], model=toy)

    real_open = Image.open

    def unreadable(path, *args, **kwargs):  # CI runs as root: permission bits prove nothing, so simulate
        if str(path).endswith("locked.png"):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *args, **kwargs)

    (tmp_path / "locked.png").write_bytes(good.read_bytes())
    monkeypatch.setattr(images_lib.Image, "open", unreadable)
    with pytest.raises(ImageInputError, match="cannot read image file .*locked.png.*Permission denied"):
        jaxsparse.reconstruct([good, tmp_path / "locked.png"], model=toy)


def test_badinput_reconstruct_refuses_huge_images_before_decoding(toy, no_compile, tmp_path, monkeypatch):
    # A PNG whose header claims 20000 x 10000 pixels and that holds no pixel data: the limit is checked on
    # the header, so the error is the limit, not a decoding failure (nothing was decoded or allocated).
    (tmp_path / "huge.png").write_bytes(png_bytes(12000, 12000, 8, 2, rows=None))
    with pytest.raises(ImageInputError, match=r"12000x12000 = 144,000,000 pixels exceeds the limit of 134,217,728"):
        jaxsparse.reconstruct(tmp_path / "huge.png", model=toy)
    # Beyond PIL's own decompression-bomb limit, PIL refuses while reading the header: the same error.
    (tmp_path / "bomb.png").write_bytes(png_bytes(20000, 10000, 8, 2, rows=None))
    with pytest.raises(ImageInputError, match=r"bomb.png: .*200000000 pixels.* exceeds the limit of 134,217,728"):
        jaxsparse.reconstruct(tmp_path / "bomb.png", model=toy)
    monkeypatch.setattr(images_lib, "MAX_IMAGE_PIXELS", H * W - 1)
    with pytest.raises(ImageInputError, match="294 pixels exceeds the limit of 293"):
        jaxsparse.reconstruct(_rgb(), model=toy)
    with pytest.raises(ImageInputError, match="exceeds the limit"):
        jaxsparse.reconstruct(Image.fromarray(_rgb()[0]), model=toy)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"sparsity": 1.0}, ValueError, "the reference accepts 1"),
        ({"sparsity": 1.5}, ValueError, r"sparsity must be a float in \[0, 1\), got 1.5"),
        ({"sparsity": -0.01}, ValueError, r"got -0.01"),
        ({"sparsity": float("nan")}, ValueError, "got nan"),
        ({"sparsity": float("inf")}, ValueError, "got inf"),
        ({"sparsity": "0.5"}, ValueError, "got '0.5'"),
        ({"sparsity": None}, ValueError, "neither sparsity"),
        ({"sparsity": 0.5, "cdf_threshold": 0.0}, ValueError, "the reference accepts 0"),
        ({"sparsity": 0.5, "cdf_threshold": 1.0001}, ValueError, r"cdf_threshold must be a float in \(0, 1\]"),
        ({"sparsity": None, "cdf_threshold": -1.0}, ValueError, "got -1.0"),
        ({"backend": "flash"}, ValueError, "backend must be one of"),
        ({"sparse_layers": (-1,)}, ValueError, "layers must be None or a tuple of non-negative ints"),
        ({"sparse_layers": (0.5,)}, ValueError, "layers must be None or a tuple of non-negative ints"),
        ({"preprocess": "crop"}, ValueError, "the toy model takes only 'none'"),
        ({"model": "nope"}, ValueError, "model: expected one of"),
        ({"model": "vggt"}, ValueError, "checkpoint: none given for vggt"),
        ({"model": "vggt", "checkpoint": "/nonexistent/ckpt"}, FileNotFoundError, "does not exist"),
        ({"query_points": np.zeros((1, 2))}, ValueError, "query_points: not an input of the toy model"),
        ({"intrinsics": np.eye(3)}, ValueError, "intrinsics: not an input of the toy model"),
    ],
)
def test_badinput_reconstruct_refuses_settings(toy, no_compile, kwargs, error, message):
    kwargs = dict(kwargs)
    model = kwargs.pop("model", toy)
    with pytest.raises(error, match=message):
        jaxsparse.reconstruct(_rgb(), model=model, **kwargs)


def test_badinput_reconstruct_refuses_sparse_layers_the_model_lacks(toy):
    with pytest.raises(ValueError, match=r"sparse_layers: \[5\] do not exist; the model has 2 global layers "
                       r"\(indices 0 to 1\)"):
        jaxsparse.reconstruct(_rgb(), model=toy, sparse_layers=(0, 5))


def test_badinput_reconstruct_refuses_what_would_not_decode_in_memory(toy, no_compile, tmp_path, monkeypatch):
    """The decoded size comes from the file headers, before any frame is decoded."""
    for index in range(3):
        Image.fromarray(_rgb(index)[0]).resize((70, 56)).save(tmp_path / f"f{index}.png")
    monkeypatch.setattr(resources, "host_available_bytes", lambda: 3 * 70 * 56 * images_lib.DECODED_BYTES_PER_PIXEL)

    def decoded(*args):
        raise AssertionError("a frame was decoded before the budget was checked")

    monkeypatch.setattr(images_lib, "_load_file", decoded)
    message = r"decoding 3 frames \(up to 70x56\) needs about .* GiB, more than 0.9 x the .* this host has available"
    with pytest.raises(ImageInputError, match="images in .*: " + message):
        jaxsparse.reconstruct(tmp_path, model=toy)
    with pytest.raises(ImageInputError, match="images: " + message):
        jaxsparse.reconstruct(sorted(tmp_path.iterdir()), model=toy)


def test_badinput_reconstruct_accepts_the_bounds(toy):
    """The closed ends of the ranges run: rho = 0 (dense, also with tau) and tau = 1 with no ratio rule,
    which keeps every block through the sparse path. (Every bound is checked on `SparseConfig` in
    test_badinput_sparse_config.py; these are the runs.)"""
    frames = _rgb()
    dense = jaxsparse.reconstruct(frames, sparsity=0, cdf_threshold=1.0, model=toy)
    assert dense.mean_block_sparsity == 0.0 and dense.sparsity == 0.0
    full = jaxsparse.reconstruct(frames, sparsity=None, cdf_threshold=1.0, model=toy)
    assert full.sparsity is None and full.cdf_threshold == 1.0
    np.testing.assert_array_equal(full.attention_stats["block_sparsity"], np.zeros(2))
    np.testing.assert_allclose(full.extras["token_norm"], dense.extras["token_norm"], rtol=1e-5)
