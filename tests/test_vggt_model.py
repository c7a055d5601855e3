"""VGGT port against the upstream PyTorch fixtures (every set under <fixtures>/vggt/)."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jaxsparse.convert import convert_checkpoint
from jaxsparse.convert.core import convert_source
from jaxsparse.convert.vggt import make_rule

import jaxsparse
from jaxsparse import models
from jaxsparse.layers import layer_of, normalize_images, resize_pos_embed, run_blocks
from tests.configs import vggt_config
from tests.fixtures import ManifestSource, fixture_params, require, resolve_set

# Tolerance classes of the fixture README (about 10x the upstream fp32-vs-fp64 gap).
TOKENS = dict(rel_l2=5e-6, max_abs=5e-5)  # aggregator/block outputs, pose_enc, extrinsic
DENSE = dict(rel_l2=3e-5, max_rel=1e-4)  # depth, confidences, world points


def assert_close(name, actual, expected, rel_l2, max_abs=None, max_rel=None):
    actual = np.asarray(actual, np.float64)
    expected = np.asarray(expected, np.float64)
    assert actual.shape == expected.shape, f"{name}: shape {actual.shape} != {expected.shape}"
    err = np.abs(actual - expected)
    rel = np.linalg.norm(actual - expected) / np.linalg.norm(expected)
    assert rel <= rel_l2, f"{name}: relative L2 {rel:.3e} > {rel_l2:.1e}"
    if max_abs is not None:
        assert err.max() <= max_abs, f"{name}: max abs {err.max():.3e} > {max_abs:.1e}"
    if max_rel is not None:
        bound = max_rel * np.abs(expected).max()
        assert err.max() <= bound, f"{name}: max abs {err.max():.3e} > {max_rel:.0e} * max|ref|"


@pytest.fixture(scope="module", params=fixture_params("vggt"))
def vggt_set(request, tmp_path_factory):
    """(fixture dir, io arrays, loaded model, jitted outputs with all layers) — converted once."""
    path = resolve_set(request.param)
    cfg = vggt_config(path / "config.json")
    if hasattr(cfg, "track_head"):
        cfg = dataclasses.replace(cfg, track_head=None)
    out_dir = tmp_path_factory.mktemp("vggt") / "converted"
    convert_checkpoint("vggt", path / "model.safetensors", out_dir, cfg=cfg, progress=None)
    model = jaxsparse.load_model(out_dir)
    io = dict(np.load(path / "io.npz"))
    images = jnp.asarray(io["images"]).transpose(0, 2, 3, 1)[None]
    graphdef, state = nnx.split(model)
    forward = jax.jit(lambda st, x: nnx.merge(graphdef, st)(x, options=models.ForwardOptions(keep_all_layers=True)))
    outputs = jax.device_get(forward(state, images))
    return path, io, model, images, outputs


def test_vggt_outputs_match_upstream(vggt_set):
    _, io, _, _, out = vggt_set
    for name in ("aggregator_outputs", "pose_enc", "pose_enc_list", "extrinsic", "intrinsic"):
        # intrinsic is derived from pose_enc: same class
        assert_close(name, out[name], io[name], **TOKENS)
    for name in ("depth", "depth_conf", "world_points", "world_points_conf"):
        assert_close(name, out[name], io[name], **DENSE)


def test_vggt_intermediates_match_upstream(vggt_set):
    _, io, model, images, _ = vggt_set
    agg = model.aggregator
    b, s, h, w, _ = images.shape
    normalized = normalize_images(images.reshape(b * s, h, w, 3), jnp.float32)
    dino = agg.patch_embed
    tokens = jax.jit(dino.tokens_in)(normalized)
    assert_close("dino_tokens_in", tokens, io["dino_tokens_in"], **TOKENS)
    grid = (h // 14, w // 14)
    pos = resize_pos_embed(dino.pos_embed[...], grid, (h, w))
    assert_close("dino_interp_pos_embed", pos, io["dino_interp_pos_embed"], **TOKENS)
    prenorm = jax.jit(lambda x: run_blocks(dino.blocks, x))(tokens)
    assert_close("dino_x_prenorm", prenorm, io["dino_x_prenorm"], **TOKENS)
    assert_close("dino_x_norm_patchtokens", jax.jit(dino)(normalized), io["dino_x_norm_patchtokens"], **TOKENS)
    assert_close("agg_tokens_in", jax.jit(agg.tokens_in)(images), io["agg_tokens_in"], **TOKENS)

    from jaxsparse.attention import TokenLayout, frames_global_attention
    from jaxsparse.layers import Rope2D, patch_positions

    cfg = model.cfg
    rope = Rope2D.create(patch_positions(*grid, cfg.num_special), cfg.embed_dim // cfg.num_heads,
                         cfg.rope_freq, jnp.float32)
    frame0 = layer_of(agg.frame_blocks, 0)
    got, _ = jax.jit(lambda x: frame0(x, rope))(jnp.asarray(io["agg_tokens_in"]))
    assert_close("frame_block0_out", got, io["frame_block0_out"], **TOKENS)
    global0 = layer_of(agg.global_blocks, 0)
    x = jnp.asarray(io["global_block0_in"]).reshape(b * s, -1, cfg.embed_dim)
    layout = TokenLayout(frames=s, special=cfg.num_special, patch=grid[0] * grid[1])
    got, _ = jax.jit(lambda x: global0(x, rope, attend=frames_global_attention(layout)))(x)
    assert_close("global_block0_out", got.reshape(b, -1, cfg.embed_dim), io["global_block0_out"], **TOKENS)

    # DPT depth head before its final resize
    layers = [jnp.asarray(io["aggregator_outputs"][i])[:, :, cfg.num_special:].reshape(b * s, grid[0] * grid[1], -1)
              for i in cfg.depth_head.layers]
    fused = jax.jit(lambda t: model.depth_head.fuse(t, (h, w)))(layers)
    assert_close("depth_head_fused", np.asarray(fused).transpose(0, 3, 1, 2), io["depth_head_fused"], **DENSE)


def test_vggt_pos_embed_interpolation_real_grids(vggt_set):
    path, _, model, _, _ = vggt_set
    debug = np.load(path / "debug_interp.npz") if (path / "debug_interp.npz").exists() else None
    if debug is None:
        pytest.skip(f"{path.name} has no debug_interp.npz")
    lo, hi = (int(c) for c in debug["channels"]) if "channels" in debug else (0, None)
    names = [k for k in debug.files if k.startswith("pos_embed_")]
    assert names
    for name in names:
        gh, gw = (int(v) for v in name[len("pos_embed_"):].split("x"))
        got = resize_pos_embed(model.aggregator.patch_embed.pos_embed[...], (gh, gw), (gh * 14, gw * 14))
        assert_close(name, np.asarray(got)[..., lo:hi], debug[name], **TOKENS)


def test_vggt_batch_of_two_equals_single_runs(vggt_set):
    _, _, model, images, single = vggt_set
    graphdef, state = nnx.split(model)
    two = jnp.concatenate([images, images[:, ::-1]], axis=0)
    out = jax.jit(lambda st, x: nnx.merge(graphdef, st)(x))(state, two)
    flipped = jax.jit(lambda st, x: nnx.merge(graphdef, st)(x))(state, images[:, ::-1])
    for name in ("pose_enc", "extrinsic", "intrinsic", "depth", "depth_conf", "world_points", "world_points_conf"):
        np.testing.assert_allclose(out[name][0], single[name][0], rtol=1e-5, atol=1e-5, err_msg=name)
        np.testing.assert_allclose(out[name][1], flipped[name][0], rtol=1e-5, atol=1e-5, err_msg=name)




def test_vggt_1b_manifest_maps_every_key():
    manifest = json.loads(require("vggt/vggt_1b_manifest.json").read_text())
    cfg = models.spec("vggt").config_type()()
    if hasattr(cfg, "track_head"):
        cfg = dataclasses.replace(cfg, track_head=None)
    expected = set(models.flat_shapes(models.abstract_model("vggt", cfg)))
    source = ManifestSource.from_manifest(manifest)
    _, report = convert_source("vggt", cfg, source, make_rule(expected), progress=None, dry_run=True)
    track = {k for k in source.keys() if k.startswith("track_head.")}
    assert set(report.skipped) == track
    assert report.mapped == len(source.keys()) - len(track)
    assert report.mapped + len(track) == manifest.get("num_keys", len(source.keys()))
    non_track = sum(int(np.prod(e["shape"])) for e in manifest["keys"] if not e["key"].startswith("track_head."))
    assert report.parameters == non_track  # the model has exactly the mapped parameters
