"""VGGT preprocessing against upstream `load_and_preprocess_images` (fixtures/vggt/preprocess)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from jaxsparse.images import load_images, preprocess_vggt
from tests.fixtures import require


def _fixture_sources() -> tuple[list, dict]:
    folder = require("vggt/preprocess")
    info = json.loads((folder / "info.json").read_text())
    return [folder / name for name in info["sources"]], np.load(folder / "expected.npz")


@pytest.mark.parametrize("mode", ["crop", "pad"])
def test_vggt_preprocess_matches_upstream_exactly(mode):
    sources, expected = _fixture_sources()
    reference_u8 = expected[f"{mode}_u8"]  # [S, 3, H, W] uint8, upstream float = u8 / 255 exactly
    result = preprocess_vggt(sources, mode=mode)
    assert result.images.dtype == np.float32
    assert result.images.shape == reference_u8.transpose(0, 2, 3, 1).shape
    reference = reference_u8.transpose(0, 2, 3, 1).astype(np.float32) / np.float32(255.0)
    np.testing.assert_array_equal(result.images, reference)
    assert result.names == tuple(p.name for p in sources)
    assert result.method == f"vggt-{mode}"


def test_vggt_preprocess_in_memory_inputs_match_files():
    """PIL images and uint8 arrays take the same path as files (bit-identical)."""
    sources, expected = _fixture_sources()
    pil_images = [Image.open(p) for p in sources]
    uint8_arrays = [np.asarray(Image.open(p)) for p in sources]  # includes the RGBA [H, W, 4] one
    reference = expected["crop_u8"].transpose(0, 2, 3, 1).astype(np.float32) / np.float32(255.0)
    np.testing.assert_array_equal(preprocess_vggt(pil_images).images, reference)
    np.testing.assert_array_equal(preprocess_vggt(uint8_arrays).images, reference)


def test_vggt_preprocess_transforms_of_fixture_images():
    """Scales and offsets follow from the documented rules for each fixture image."""
    sources, _ = _fixture_sources()
    loaded = load_images(sources)
    crop = preprocess_vggt(loaded, mode="crop")
    pad = preprocess_vggt(loaded, mode="pad")
    crop_heights = [round(h * (518 / w) / 14) * 14 for h, w in loaded.sizes_hw]
    max_height = max(min(h, 518) for h in crop_heights)
    assert crop.images.shape[1:3] == (max_height, 518)
    for index, (height, width) in enumerate(loaded.sizes_hw):
        np.testing.assert_array_equal(crop.original_sizes[index], [height, width])
        new_h = crop_heights[index]
        top = (max_height - new_h) // 2 if new_h <= 518 else -((new_h - 518) // 2)
        np.testing.assert_allclose(crop.transforms[index], [518 / width, new_h / height, 0.0, top])
        if width >= height:
            new_w, new_h = 518, round(height * (518 / width) / 14) * 14
        else:
            new_w, new_h = round(width * (518 / height) / 14) * 14, 518
        expected = [new_w / width, new_h / height, (518 - new_w) // 2, (518 - new_h) // 2]
        np.testing.assert_allclose(pad.transforms[index], expected)


def test_vggt_preprocess_content_mask_and_white_padding():
    sources, _ = _fixture_sources()
    result = preprocess_vggt(sources, mode="pad")
    mask = result.content_mask()
    assert mask.shape == result.images.shape[:3]
    # Everything outside the resized image is exactly white padding.
    assert np.all(result.images[~mask] == 1.0)
    sx, sy, _, _ = result.transforms.T
    areas = np.round(sx * result.original_sizes[:, 1]) * np.round(sy * result.original_sizes[:, 0])
    np.testing.assert_array_equal(mask.sum(axis=(1, 2)), areas)


def test_vggt_preprocess_round_half_to_even():
    """518x371: 371 * 518 / 518 / 14 = 26.5 rounds to 26 (Python rounding), so the height is 364."""
    image = np.zeros((371, 518, 3), np.uint8)
    result = preprocess_vggt([image], mode="crop")
    assert result.images.shape == (1, 364, 518, 3)
    np.testing.assert_allclose(result.transforms[0], [1.0, 364 / 371, 0.0, 0.0])


def test_vggt_preprocess_crop_mixed_shapes_are_padded_centred():
    """A tall image is cropped to 518 rows; a wide one is padded with white, top = pad // 2."""
    tall = np.full((300, 100, 3), 10, np.uint8)  # -> 518 x 1554 -> crop to 518
    wide = np.full((100, 300, 3), 200, np.uint8)  # -> 518 x 168 (172.67 / 14 = 12.33 -> 12)
    result = preprocess_vggt([tall, wide], mode="crop")
    assert result.images.shape == (2, 518, 518, 3)
    top = (518 - 168) // 2
    np.testing.assert_allclose(result.transforms[1], [518 / 300, 168 / 100, 0.0, top])
    np.testing.assert_allclose(result.transforms[0], [518 / 100, 1554 / 300, 0.0, -((1554 - 518) // 2)])
    assert np.all(result.images[1, :top] == 1.0)
    assert np.all(result.images[1, top + 168 :] == 1.0)
    np.testing.assert_allclose(result.images[1, top : top + 168], 200 / 255, atol=1e-6)


def test_vggt_intrinsics_and_points_map_back_to_original():
    """A pinhole camera of the original image maps to the preprocessed one and back."""
    original = np.zeros((120, 160, 3), np.uint8)
    result = preprocess_vggt([original], mode="pad")  # 518 x 392 (+63 rows of padding on top)
    k_orig = np.array([[[150.0, 0.0, 80.0], [0.0, 140.0, 60.0], [0.0, 0.0, 1.0]]])
    k_pre = result.to_preprocessed_intrinsics(k_orig)
    sx, sy, ox, oy = result.transforms[0]
    np.testing.assert_allclose(k_pre[0], [[150 * sx, 0, 80 * sx + ox], [0, 140 * sy, 60 * sy + oy], [0, 0, 1]])
    np.testing.assert_allclose(result.to_original_intrinsics(k_pre), k_orig, rtol=1e-12)
    # The principal point at the original centre lands at the centre of the 518 x 518 image.
    np.testing.assert_allclose(k_pre[0, :2, 2], [259.0, 259.0])
    # A 3D point projects consistently: project with K_orig, map the pixel == project with K_pre.
    point = np.array([0.3, -0.2, 2.0])
    pixel_orig = (k_orig[0] @ point)[:2] / point[2]
    pixel_pre = (k_pre[0] @ point)[:2] / point[2]
    np.testing.assert_allclose(result.to_preprocessed_points(pixel_orig, frame=0), pixel_pre)
    np.testing.assert_allclose(result.to_original_points(pixel_pre[None, None], frame=None)[0, 0], pixel_orig)
    # Integer-centre convention: the original top-left pixel index (0, 0) maps to (sx/2 - 0.5, ...).
    np.testing.assert_allclose(
        result.to_preprocessed_points(np.zeros(2), frame=0, integer_pixel_centers=True),
        [0.5 * sx - 0.5 + ox, 0.5 * sy - 0.5 + oy],
    )
