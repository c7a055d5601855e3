"""`jaxsparse.track` / `reconstruct(query_points=...)`: tracking through the public API and CLI."""

from __future__ import annotations

import numpy as np
import pytest
from jaxsparse.convert import convert_checkpoint
from PIL import Image

import jaxsparse
from jaxsparse.cli import main as cli_main
from tests.configs import vggt_config
from tests.fixtures import fixture_params, resolve_set
from tests.test_vggt_model import DENSE, assert_close


@pytest.fixture(scope="module", params=fixture_params("vggt"))
def tracked(request, tmp_path_factory):
    path = resolve_set(request.param)
    cfg = vggt_config(path / "config.json")
    out = tmp_path_factory.mktemp("ckpt") / "vggt-track"
    convert_checkpoint("vggt", path / "model.safetensors", out, cfg=cfg, progress=None)
    io = dict(np.load(path / "io.npz"))
    return io, out, jaxsparse.load_model(out)


def test_track_api_matches_upstream_and_shares_the_forward(tracked):
    io, _, model = tracked
    frames = io["images"].transpose(0, 2, 3, 1)
    tracks = jaxsparse.track(frames, io["query_points"], sparsity=0, model=model, preprocess="none")
    np.testing.assert_allclose(tracks.tracks, io["track"][0], atol=5e-3, rtol=0)
    np.testing.assert_allclose(tracks.visibility, io["vis"][0], atol=2e-3, rtol=0)
    np.testing.assert_allclose(tracks.confidence, io["conf"][0], atol=2e-3, rtol=0)
    rec = jaxsparse.reconstruct(frames, sparsity=0, model=model, preprocess="none", query_points=io["query_points"])
    np.testing.assert_allclose(rec.tracks.tracks, tracks.tracks, atol=1e-5)
    assert_close("depth", rec.depth, io["depth"][0, ..., 0], **DENSE)


@pytest.mark.parametrize("orientation", ("landscape", "portrait"))
def test_track_maps_queries_through_preprocessing(tracked, orientation):
    io, _, model = tracked
    frames = (io["images"][:2].transpose(0, 2, 3, 1) * 255).round().astype(np.uint8)  # 2 frames at 518 px
    if (orientation == "portrait") == (frames.shape[1] < frames.shape[2]):
        frames = frames.transpose(0, 2, 1, 3)  # the other orientation of the same frames
    height, width = frames.shape[1:3]
    # Queries inside the part of the image the crop keeps (a tall image loses rows at the top and bottom).
    queries = np.array([[0.1 * width, 0.45 * height], [0.6 * width, 0.55 * height]]).round()
    tracks = jaxsparse.track(frames, queries, sparsity=0.5, model=model)  # upstream crop to width 518
    assert tracks.tracks.shape == (len(frames), 2, 2)
    # frame 0 of the track is the query itself, mapped to 518 px wide and back to original pixels
    np.testing.assert_allclose(tracks.tracks[0], queries, atol=1e-3)
    new_height = round(height * 518 / width / 14) * 14  # upstream crop: width 518, height to a multiple of 14
    top = (new_height - 518) // 2 if new_height > 518 else 0  # then rows centre-cropped to 518
    scale = np.array([518 / width, new_height / height])
    expected = queries * scale + (scale - 1) / 2 - np.array([0.0, top])
    np.testing.assert_allclose(tracks.tracks_preprocessed[0], expected, atol=1e-3)
    assert np.all(np.isfinite(tracks.tracks)) and np.all((tracks.visibility >= 0) & (tracks.visibility <= 1))


@pytest.mark.parametrize(
    ("queries", "fragment"),
    [
        (np.array([[500.0, 10.0]]), "outside"),
        (np.array([[-1.0, 10.0]]), "outside"),
        (np.zeros((0, 2)), "empty"),
        (np.zeros((3, 3)), r"\[N, 2\]"),
        (np.array([[np.nan, 1.0]]), "NaN"),
    ],
)
def test_track_rejects_bad_queries(tracked, queries, fragment):
    io, _, model = tracked
    with pytest.raises(ValueError, match=fragment):
        jaxsparse.track(io["images"].transpose(0, 2, 3, 1), queries, model=model, preprocess="none")


def test_track_cli_writes_tracks(tracked, tmp_path, capsys):
    io, ckpt, _ = tracked
    images = tmp_path / "images"
    images.mkdir()
    for i, frame in enumerate(io["images"].transpose(0, 2, 3, 1)):
        Image.fromarray((frame * 255).round().astype(np.uint8)).save(images / f"f{i}.png")
    np.savetxt(tmp_path / "q.txt", io["query_points"])
    out = tmp_path / "out"
    code = cli_main(["reconstruct", str(images), "--checkpoint", str(ckpt), "--output", str(out),
                     "--preprocess", "none", "--query-points", str(tmp_path / "q.txt")])
    assert code == 0, capsys.readouterr().err
    data = np.load(out / "tracks.npz")
    assert data["tracks"].shape == io["track"][0].shape
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    code = cli_main(["reconstruct", str(images), "--checkpoint", str(ckpt), "--output", str(tmp_path / "o2"),
                     "--query-points", str(tmp_path / "bad.txt")])
    assert code == 2 and "--query-points" in capsys.readouterr().err and not (tmp_path / "o2").exists()
