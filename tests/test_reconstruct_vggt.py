"""`jaxsparse.reconstruct` with VGGT: dense parity with upstream, sparsity stats, bad input."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from jaxsparse.convert import convert_checkpoint
from PIL import Image

import jaxsparse
from jaxsparse.cli import main as cli_main
from tests.configs import vggt_config
from tests.fixtures import fixture_params, resolve_set
from tests.test_vggt_model import DENSE, TOKENS, assert_close


@pytest.fixture(scope="module", params=fixture_params("vggt"))
def converted(request, tmp_path_factory):
    """(fixture io, converted checkpoint dir, loaded model), converted once per module."""
    path = resolve_set(request.param)
    cfg = vggt_config(path / "config.json")
    if hasattr(cfg, "track_head"):
        cfg = dataclasses.replace(cfg, track_head=None)
    out = tmp_path_factory.mktemp("ckpt") / "vggt"
    convert_checkpoint("vggt", path / "model.safetensors", out, cfg=cfg, progress=None)
    io = dict(np.load(path / "io.npz"))
    return io, out, jaxsparse.load_model(out)


def _frames(io):
    return io["images"].transpose(0, 2, 3, 1)  # [S, H, W, 3]


def test_reconstruct_dense_matches_upstream(converted):
    io, ckpt, _ = converted
    rec = jaxsparse.reconstruct(_frames(io), sparsity=0, preprocess="none", checkpoint=ckpt)
    assert rec.model == "vggt"
    np.testing.assert_array_equal(rec.images, _frames(io))
    assert_close("extrinsic", rec.extrinsic, io["extrinsic"][0], **TOKENS)
    assert_close("intrinsic", rec.intrinsic, io["intrinsic"][0], **TOKENS)
    assert_close("depth", rec.depth, io["depth"][0, ..., 0], **DENSE)
    assert_close("depth_conf", rec.depth_conf, io["depth_conf"][0], **DENSE)
    assert_close("world_points", rec.world_points, io["world_points"][0], **DENSE)
    assert_close("world_points_conf", rec.world_points_conf, io["world_points_conf"][0], **DENSE)
    assert np.all(rec.attention_stats["block_sparsity"] == 0)
    # depth_points: the depth map unprojected with the predicted cameras (pinhole model, checked here)
    k, e = rec.intrinsic[0], rec.extrinsic[0]
    v, u = 5, 7
    cam = np.array([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], 1.0]) * rec.depth[0, v, u]
    world = e[:, :3].T @ (cam - e[:, 3])
    np.testing.assert_allclose(rec.depth_points[0, v, u], world, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(rec.original_intrinsic(), rec.intrinsic)  # no resize with "none"


@pytest.mark.parametrize("rho", [0.5, 0.9])
def test_reconstruct_sparse_block_sparsity_closed_form(converted, rho):
    io, _, model = converted
    frames = _frames(io)
    rec = jaxsparse.reconstruct(frames, sparsity=rho, preprocess="none", model=model, backend="gather")
    s, h, w = frames.shape[:3]
    nkp = -(-s * (h // 14) * (w // 14) // 64)
    expected = 1 - max(1, int(nkp * (1 - rho))) / nkp
    stats = rec.attention_stats["block_sparsity"]
    assert stats.shape == (model.cfg.depth,)
    np.testing.assert_allclose(stats, expected, rtol=0, atol=1e-6)
    assert np.all(rec.attention_stats["skipped_fraction"] > 0)
    for name in ("world_points", "world_points_conf", "depth", "depth_conf", "depth_points", "extrinsic", "intrinsic"):
        assert np.all(np.isfinite(getattr(rec, name))), name


def test_reconstruct_reuses_compiled_model(converted):
    io, _, model = converted
    stages = []
    jaxsparse.reconstruct(_frames(io), sparsity=0.5, preprocess="none", model=model,
                          progress=lambda stage, s: stages.append(stage))
    stages.clear()
    jaxsparse.reconstruct(_frames(io), sparsity=0.5, preprocess="none", model=model,
                          progress=lambda stage, s: stages.append(stage))
    assert "compile (cached)" in stages and "compile" not in stages


def test_reconstruct_single_grayscale_and_rgba_images(converted, tmp_path):
    _, _, model = converted
    rng = np.random.default_rng(0)
    gray = (rng.random((70, 98)) * 255).astype(np.uint8)
    rec = jaxsparse.reconstruct(gray, sparsity=0.5, model=model, preprocess="none")  # one [H, W] image
    assert rec.world_points.shape == (1, 70, 98, 3) and np.all(np.isfinite(rec.world_points))
    rgba = (rng.random((70, 98, 4)) * 255).astype(np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    Image.fromarray(gray, "L").save(tmp_path / "b.png")
    # files read as RGB (the upstream crop to 518 px is covered by tests/test_reconstruct_track.py)
    rec = jaxsparse.reconstruct([tmp_path / "a.png", tmp_path / "b.png"], sparsity=0.5, model=model,
                                preprocess="none")
    assert rec.images.shape == (2, 70, 98, 3)
    alpha = rgba[..., 3:] / 255.0  # alpha composited onto white (PIL's integer rounding: within one level)
    np.testing.assert_allclose(rec.images[0], (rgba[..., :3] / 255.0) * alpha + (1 - alpha), atol=1.01 / 255)
    np.testing.assert_allclose(rec.images[1], np.repeat(gray[..., None] / 255.0, 3, axis=-1), atol=1e-6)
    assert np.all(np.isfinite(rec.depth))


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        (dict(sparsity=1.0), "sparsity"),
        (dict(sparsity=-0.1), "sparsity"),
        (dict(sparsity=0.5, cdf_threshold=0.0), "cdf_threshold"),
        (dict(sparsity=0.5, cdf_threshold=1.5), "cdf_threshold"),
        (dict(sparsity=0.5, backend="cuda-magic"), "backend"),
    ],
)
def test_reconstruct_rejects_bad_settings(converted, kwargs, fragment):
    io, _, model = converted
    with pytest.raises(ValueError, match=fragment):
        jaxsparse.reconstruct(_frames(io), model=model, preprocess="none", **kwargs)


def test_reconstruct_rejects_bad_images(converted, tmp_path):
    io, _, model = converted
    frames = _frames(io)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="empty"):
        jaxsparse.reconstruct(empty, model=model)
    (tmp_path / "notes.png").write_text("not an image")
    with pytest.raises(ValueError, match="notes.png"):
        jaxsparse.reconstruct([tmp_path / "notes.png"], model=model)
    bad = frames.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN|finite"):
        jaxsparse.reconstruct(bad, model=model, preprocess="none")
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        jaxsparse.reconstruct(frames * 3.0, model=model, preprocess="none")


def test_reconstruct_rejects_missing_or_wrong_checkpoint(converted, tmp_path):
    io, ckpt, _ = converted
    with pytest.raises(ValueError, match="facebook/VGGT-1B"):
        jaxsparse.reconstruct(_frames(io), preprocess="none")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        jaxsparse.reconstruct(_frames(io), preprocess="none", checkpoint=tmp_path / "nope")
    with pytest.raises(ValueError, match="holds a vggt model"):
        jaxsparse.reconstruct(_frames(io), preprocess="none", checkpoint=ckpt, model="pi3")
    with pytest.raises(ValueError, match="not a converted jaxsparse checkpoint"):
        jaxsparse.reconstruct(_frames(io), preprocess="none", checkpoint=tmp_path)


def test_reconstruct_cli_writes_outputs_and_nothing_on_error(converted, tmp_path, capsys):
    io, ckpt, _ = converted
    images = tmp_path / "images"
    images.mkdir()
    for i, frame in enumerate(_frames(io)):
        Image.fromarray((frame * 255).round().astype(np.uint8)).save(images / f"f{i}.png")
    out = tmp_path / "out"
    code = cli_main(["reconstruct", str(images), "--checkpoint", str(ckpt), "--sparsity", "0.5",
                     "--output", str(out), "--ply", "--colmap", "--conf-percentile", "20", "--preprocess", "none"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == len(_frames(io)) and 0 < summary["mean_block_sparsity"] < 1
    assert (out / "reconstruction.npz").exists() and (out / "points.ply").exists()
    assert (out / "colmap" / "sparse" / "0" / "images.txt").exists()
    data = np.load(out / "reconstruction.npz")
    assert data["world_points"].shape == _frames(io).shape
    # bad input: error message, exit code 2, no output folder
    bad_out = tmp_path / "bad"
    (tmp_path / "junk").mkdir()
    code = cli_main(["reconstruct", str(tmp_path / "junk"), "--checkpoint", str(ckpt), "--output", str(bad_out)])
    err = capsys.readouterr().err
    assert code == 2 and "error:" in err and "Traceback" not in err
    assert not bad_out.exists()
    code = cli_main(["reconstruct", str(images), "--output", str(bad_out)])
    assert code == 2 and "jaxsparse convert" in capsys.readouterr().err
    assert not bad_out.exists()
