"""`jaxsparse.reconstruct(model="pi3")` and the CLI with π³ checkpoints."""

from __future__ import annotations

import json

import numpy as np
import pytest
from jaxsparse.convert import convert_checkpoint
from PIL import Image

import jaxsparse
from jaxsparse.cli import main as cli_main
from tests.configs import pi3_config
from tests.fixtures import fixture_params, resolve_set


@pytest.fixture(scope="module", params=fixture_params("pi3"))
def pi3_ckpt(request, tmp_path_factory):
    path = resolve_set(request.param)
    out = tmp_path_factory.mktemp("ckpt") / "pi3"
    convert_checkpoint("pi3", path / "model.safetensors", out, cfg=pi3_config(path / "config.json"), progress=None)
    return dict(np.load(path / "io.npz")), out


def test_pi3_reconstruct_dense_matches_upstream(pi3_ckpt):
    io, ckpt = pi3_ckpt
    frames = io["images"][0].transpose(0, 2, 3, 1)
    rec = jaxsparse.reconstruct(frames, sparsity=0, preprocess="none", checkpoint=ckpt, model="pi3")
    logits = io["conf"][0, ..., 0]
    for name, got, ref in (("world_points", rec.world_points, io["points"][0]),
                           ("conf_logits", rec.extras["conf_logits"], logits),
                           ("depth", rec.depth, io["local_points"][0, ..., 2])):
        # fixture README tolerances: rel L2 <= 1e-5 and max abs <= 1e-5 * max|ref|
        assert np.linalg.norm(got - ref) / np.linalg.norm(ref) <= 1e-5, name
        assert np.abs(got - ref).max() <= 1e-5 * np.abs(ref).max(), name
    own_logits = rec.extras["conf_logits"].astype(np.float64)
    np.testing.assert_allclose(rec.world_points_conf, 1 / (1 + np.exp(-own_logits)), atol=1e-6)
    c2w = io["camera_poses"][0]
    w2c = np.linalg.inv(c2w)[:, :3]
    np.testing.assert_allclose(rec.extrinsic, w2c, atol=1e-4 * max(1.0, np.abs(w2c).max()))
    assert rec.intrinsic.shape == (len(frames), 3, 3) and np.all(np.isfinite(rec.intrinsic))
    assert rec.attention_stats["block_sparsity"].shape == (rec.attention_stats["block_sparsity"].size,)


def test_pi3_reconstruct_sparse_and_cli(pi3_ckpt, tmp_path, capsys):
    io, ckpt = pi3_ckpt
    frames = io["images"][0].transpose(0, 2, 3, 1)
    model = jaxsparse.load_model(ckpt, model="pi3")
    rec = jaxsparse.reconstruct(frames, sparsity=0.9, preprocess="none", model=model)
    assert np.all(rec.attention_stats["block_sparsity"] > 0)
    assert np.all(np.isfinite(rec.world_points)) and np.all(np.isfinite(rec.extrinsic))
    images = tmp_path / "images"
    images.mkdir()
    for i, frame in enumerate(frames):
        Image.fromarray((frame * 255).round().astype(np.uint8)).save(images / f"v{i}.png")
    out = tmp_path / "out"
    code = cli_main(["reconstruct", str(images), "--model", "pi3", "--checkpoint", str(ckpt), "--output", str(out),
                     "--sparsity", "0.5", "--ply", "--colmap"])  # pi3's own resize preprocessing
    assert code == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    assert summary["model"] == "pi3" and summary["frames"] == len(frames)
    assert (out / "points.ply").exists() and (out / "colmap" / "sparse" / "0" / "cameras.txt").exists()
    with pytest.raises(ValueError, match="no track head"):
        jaxsparse.track(frames, np.array([[1.0, 1.0]]), model=model, preprocess="none")
