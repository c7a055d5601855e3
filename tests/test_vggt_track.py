"""VGGT track head against the upstream PyTorch fixtures (every set under <fixtures>/vggt/), the
converter's track-head mapping, grid_sample semantics and the query-point errors."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jaxsparse.convert import convert_file, rule_for
from jaxsparse.convert.core import TensorSource, convert_source

from jaxsparse import models
from jaxsparse.models import track as track_lib
from jaxsparse.models.dpt import DPTConfig
from jaxsparse.models.vggt import VGGTConfig
from tests.configs import vggt_config
from tests.fixtures import ManifestSource, fixture_params, require, resolve_set

# Fixture README tolerances
TRACK_PX = 5e-3  # track, track_list: max abs in pixels
SCORE = 2e-3  # vis, conf: max abs
DENSE = dict(rel_l2=3e-5, max_rel=1e-4)  # DPT outputs (track_feature_maps, depth)


def assert_dense_close(name, actual, expected, rel_l2, max_rel):
    actual, expected = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
    assert actual.shape == expected.shape, f"{name}: shape {actual.shape} != {expected.shape}"
    rel = np.linalg.norm(actual - expected) / np.linalg.norm(expected)
    err = np.abs(actual - expected).max()
    assert rel <= rel_l2, f"{name}: relative L2 {rel:.3e} > {rel_l2:.0e}"
    assert err <= max_rel * np.abs(expected).max(), f"{name}: max abs {err:.3e} > {max_rel:.0e} * max|ref|"


def assert_max_abs(name, actual, expected, bound):
    actual, expected = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
    assert actual.shape == expected.shape, f"{name}: shape {actual.shape} != {expected.shape}"
    err = np.abs(actual - expected).max()
    assert err <= bound, f"{name}: max abs {err:.3e} > {bound:.0e}"


@pytest.fixture(scope="module", params=fixture_params("vggt"))
def track_set(request):
    """(config, io arrays, model, images, query points, jitted outputs) — converted once per set."""
    path = resolve_set(request.param)
    cfg = vggt_config(path / "config.json")
    io = dict(np.load(path / "io.npz"))
    if cfg.track_head is None or "track" not in io:
        pytest.skip(f"fixture set {path.name} has no track head outputs")
    cfg, flat, report = convert_file("vggt", path / "model.safetensors", cfg, progress=None)
    assert not report.skipped
    model = models.model_from_flat("vggt", cfg, flat)
    images = jnp.asarray(io["images"]).transpose(0, 2, 3, 1)[None]
    queries = jnp.asarray(io["query_points"]).reshape(1, -1, 2)
    graphdef, state = nnx.split(model)
    forward = jax.jit(lambda st, x, q: nnx.merge(graphdef, st)(x, options=models.ForwardOptions(keep_all_layers=True),
                                                                   query_points=q))
    outputs = jax.device_get(forward(state, images, queries))
    return path, cfg, io, model, images, queries, outputs


def test_track_outputs_match_upstream(track_set):
    _, cfg, io, _, _, _, out = track_set
    # ours [B, S, H/2, W/2, C], fixture [B, S, C, H/2, W/2]
    assert_dense_close("track_feature_maps", out["track_feature_maps"].transpose(0, 1, 4, 2, 3),
                       io["track_feature_maps"], **DENSE)
    assert out["track_list"].shape[0] == cfg.track_head.iters
    for name in ("track_list", "track"):
        assert_max_abs(name, out[name], io[name], TRACK_PX)
    for name in ("vis", "conf"):
        assert_max_abs(name, out[name], io[name], SCORE)
    np.testing.assert_array_equal(out["track"], out["track_list"][-1])
    # frame 0 stays at the query point in every iteration
    first_frame = out["track_list"][:, :, 0]
    queries = np.broadcast_to(io["query_points"], first_frame.shape)
    assert_max_abs("track_list frame 0", first_frame, queries, 1e-5)


def test_track_shares_the_reconstruction_pass(track_set):
    """The call that tracks also returns the reconstruction outputs of the same aggregator pass."""
    _, _, io, _, _, _, out = track_set
    for name in ("depth", "depth_conf", "world_points", "world_points_conf"):
        assert_dense_close(name, out[name], io[name], **DENSE)


def test_track_head_batches_independently(track_set):
    """The head alone on upstream's aggregator tokens, batch of 2: element 0 is the fixture case,
    element 1 the same tokens with the query points in reverse order (tracks are per point)."""
    _, cfg, io, model, images, queries, _ = track_set
    ps = cfg.num_special
    head_layers = cfg.track_head.feature_extractor.layers
    tokens = [jnp.asarray(io["aggregator_outputs"][i])[:, :, ps:] for i in head_layers]
    tokens = [jnp.concatenate([t, t], axis=0) for t in tokens]
    both = jnp.concatenate([queries, queries[:, ::-1]], axis=0)
    graphdef, state = nnx.split(model.track_head)
    hw = images.shape[2:4]
    run = jax.jit(lambda st, t, q: nnx.merge(graphdef, st)(t, hw, q))
    out = jax.device_get(run(state, tokens, both))
    assert out["track"].shape == (2,) + io["track"].shape[1:]
    for name, bound in (("track_list", TRACK_PX), ("vis", SCORE), ("conf", SCORE)):
        # track_list [iters, B, S, N, 2]; vis, conf [B, S, N]
        per_batch = np.moveaxis(out[name], 1, 0) if name == "track_list" else out[name]
        expected = np.moveaxis(io[name], 1, 0)[0] if name == "track_list" else io[name][0]
        points_axis = 2 if name == "track_list" else 1  # within one batch element
        assert_max_abs(name, per_batch[0], expected, bound)
        assert_max_abs(f"{name} (points reversed)", np.flip(per_batch[1], points_axis), expected, bound)


# ----------------------------------------------------------------------------------------------
# Converter




def test_track_manifest_maps_every_key():
    manifest = json.loads(require("vggt/vggt_1b_manifest.json").read_text())
    cfg = VGGTConfig()
    assert cfg.track_head is not None  # VGGT-1B has a track head
    source = ManifestSource.from_manifest(manifest)
    _, report = convert_source("vggt", cfg, source, rule_for("vggt", cfg), progress=None, dry_run=True)
    assert report.skipped == {}
    assert report.mapped == len(source.keys()) == manifest["num_keys"] == 1797
    assert report.parameters == manifest["total_params"]  # and no parameter left unfilled


def test_track_head_none_loads_full_checkpoint(track_set):
    path, cfg, _, _, _, _, _ = track_set
    assert VGGTConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    without = dataclasses.replace(cfg, track_head=None)
    _, flat, report = convert_file("vggt", path / "model.safetensors", without, progress=None)
    keys = TensorSource(path / "model.safetensors").keys()
    assert set(report.skipped) == {k for k in keys if k.startswith("track_head.")}
    assert report.skipped and report.mapped == len(keys) - len(report.skipped)
    model = models.model_from_flat("vggt", without, flat)
    assert model.track_head is None


def test_track_config_round_trip():
    for cfg in (VGGTConfig(), VGGTConfig.small(), dataclasses.replace(VGGTConfig(), track_head=None)):
        data = json.loads(json.dumps(cfg.to_dict()))
        assert VGGTConfig.from_dict(data) == cfg
    legacy = VGGTConfig().to_dict()
    del legacy["track_head"]  # saved before the track head existed: no track parameters
    assert VGGTConfig.from_dict(legacy).track_head is None
    assert VGGTConfig().kept_layers() == (4, 11, 17, 23)


# ----------------------------------------------------------------------------------------------
# grid_sample semantics (PyTorch, align_corners=True) on a map whose values encode the pixel


def _ramp_map(height=4, width=5):
    """value at (row, col) = [col, row, 1]."""
    rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    return jnp.asarray(np.stack([cols, rows, np.ones_like(rows)], axis=-1), jnp.float32)


def test_track_grid_sample_semantics():
    fmap = _ramp_map()  # H=4, W=5
    sample = jax.jit(track_lib.sample_map, static_argnames="padding")
    points = jnp.asarray([[0.0, 0.0], [4.0, 3.0], [1.25, 2.5], [3.999, 0.001]])
    for padding in ("border", "zeros"):  # inside the map both modes interpolate the pixel centres
        got = np.asarray(sample(fmap, points, padding=padding))
        np.testing.assert_allclose(got[:, :2], np.asarray(points), atol=2e-6)
        np.testing.assert_allclose(got[:, 2], 1.0, atol=2e-6)
    outside = jnp.asarray([[-0.5, 1.0], [4.5, 3.0], [2.0, -3.0], [-1.0, 1.0], [9.0, 9.0]])
    border = np.asarray(sample(fmap, outside, padding="border"))
    np.testing.assert_allclose(border, [[0, 1, 1], [4, 3, 1], [2, 0, 1], [0, 1, 1], [4, 3, 1]], atol=2e-6)
    zeros = np.asarray(sample(fmap, outside, padding="zeros"))
    # half a pixel out: half the weight of the edge pixel; a pixel or more out: nothing
    expected = [[0, 0.5, 0.5], [2, 1.5, 0.5], [0, 0, 0], [0, 0, 0], [0, 0, 0]]
    np.testing.assert_allclose(zeros, expected, atol=2e-6)


def test_track_correlation_window_order():
    """Window k = i*(2r+1) + j is offset (dx, dy) = (i - r, j - r): x-major, as upstream."""
    offsets = track_lib.window_offsets(1)
    np.testing.assert_array_equal(offsets[:4], [[-1, -1], [-1, 0], [-1, 1], [0, -1]])
    fmap = _ramp_map(6, 7)
    target = jnp.asarray([[1.0, 0.0, 0.0]])  # correlation reads the x channel, / sqrt(3)
    corr = track_lib.sample_correlation(fmap, target, jnp.asarray([[3.0, 2.0]]), radius=1)
    np.testing.assert_allclose(np.asarray(corr[0]) * np.sqrt(3), np.repeat([2.0, 3.0, 4.0], 3), atol=1e-5)


def test_track_avg_pool_drops_odd_edge():
    x = jnp.arange(5 * 7, dtype=jnp.float32).reshape(1, 5, 7, 1)
    pooled = np.asarray(track_lib.avg_pool2(x))[0, :, :, 0]
    ref = np.arange(35, dtype=np.float64).reshape(5, 7)[:4, :6].reshape(2, 2, 3, 2).mean(axis=(1, 3))
    np.testing.assert_allclose(pooled, ref, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# Errors


def test_track_query_point_errors(track_set):
    _, _, io, model, images, queries, _ = track_set
    h, w = images.shape[2:4]
    cases = [
        (queries.at[0, 1, 0].set(w), "outside the"),
        (queries.at[0, 0, 1].set(-0.5), "outside the"),
        (queries.at[0, 2, 0].set(jnp.nan), "NaN"),
        (jnp.zeros((1, 0, 2)), "empty"),
        (queries[0], r"expected shape \[B, N, 2\]"),
        (jnp.zeros((1, 3, 3)), r"expected shape \[B, N, 2\]"),
        (jnp.concatenate([queries, queries]), "batch size 2"),
    ]
    for points, message in cases:
        with pytest.raises(ValueError, match=message):
            model(images, query_points=points)  # checked before any computation
    graphdef, state = nnx.split(model)
    jitted = jax.jit(lambda st, x, q: nnx.merge(graphdef, st)(x, query_points=q))
    with pytest.raises(ValueError, match="empty"):  # shape errors also at trace time under jit
        jitted(state, images, jnp.zeros((1, 0, 2)))
    with pytest.raises(ValueError, match="outside the"):  # values: check before the jitted call
        track_lib.validate_query_points(np.asarray(queries) + [w, 0], (h, w), batch=1)
    track_lib.validate_query_points(np.asarray(queries), (h, w), batch=1)


def test_track_without_track_head_rejects_query_points():
    cfg = dataclasses.replace(VGGTConfig.small(), track_head=None, depth=1, camera=None, depth_head=None,
                              point_head=None)
    model = models.abstract_model("vggt", cfg)  # the check runs before any parameter is read
    with pytest.raises(ValueError, match="no track head"):
        model(jnp.zeros((1, 2, 28, 28, 3)), query_points=jnp.zeros((1, 1, 2)))


def test_track_image_too_small_for_pyramid():
    cfg = track_lib.TrackHeadConfig(
        feature_extractor=DPTConfig(features=8, out_channels=(8, 8, 8, 8), layers=(0, 0, 0, 0),
                                              feature_only=True, down_ratio=2, pos_embed=False),
        hidden_size=16, depth=1, num_virtual_tracks=4,
    )  # 7 pyramid levels: H, W >= 128 px
    head = nnx.eval_shape(lambda: track_lib.TrackHead(cfg, 16, 14, dtype=jnp.float32, rngs=nnx.Rngs(0)))
    tokens = [jnp.zeros((1, 2, 2 * 9, 16))] * 4
    with pytest.raises(ValueError, match="correlation pyramid needs H and W of at least 128 px"):
        head(tokens, (28, 126), jnp.zeros((1, 1, 2)))
