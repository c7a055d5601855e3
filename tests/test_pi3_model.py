"""π³ port against the upstream PyTorch fixtures (every set under <fixtures>/pi3/), read by layout."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jaxsparse.convert import convert_file

from jaxsparse import attention, geometry, models
from jaxsparse.layers import (
    Rope2D,
    chunked_map,
    layer_of,
    normalize_images,
    patch_positions,
    resize_pos_embed,
    scan_stack,
)
from jaxsparse.models import pi3
from tests.configs import pi3_config
from tests.fixtures import fixture_params, resolve_set

# The fixture README's tolerances (upstream fp32 vs fp64 is <= 8e-7 rel L2, 1.6e-6 rel max).
FP32 = dict(rel_l2=1e-5, max_rel=1e-5)
FP64 = dict(rel_l2=1e-10)

# Arrays of io.npz that the model's forward produces (with keep_all_layers), by the fixture's names.
FORWARD_ARRAYS = (
    "points", "local_points", "conf", "camera_poses",
    "enc_patch_tokens", "dec_tokens_in", "dec_hidden", "dec_out",
    "point_hidden", "conf_hidden", "camera_hidden",
    "point_decoder_block_out", "conf_decoder_block_out", "camera_decoder_block_out",
    "point_raw", "cam_feat", "cam_t_raw", "cam_rot9_raw",
)  # fmt: skip
OUTPUTS = ("points", "local_points", "conf", "camera_poses")


def assert_close(name, actual, expected, rel_l2, max_rel=None):
    actual = np.asarray(actual, np.float64)
    expected = np.asarray(expected, np.float64)
    assert actual.shape == expected.shape, f"{name}: shape {actual.shape} != {expected.shape}"
    rel = np.linalg.norm(actual - expected) / np.linalg.norm(expected)
    assert rel <= rel_l2, f"{name}: relative L2 {rel:.3e} > {rel_l2:.1e}"
    if max_rel is not None:
        err = np.abs(actual - expected).max()
        bound = max_rel * np.abs(expected).max()
        assert err <= bound, f"{name}: max abs {err:.3e} > {max_rel:.0e} * max|ref| = {bound:.3e}"


def fixture_layout(name: str, value: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Our batch-major `[.., B, N, ..]` array in the fixture's layout: token arrays (and the camera
    raw features) merge B and N into B*N (after the layer axis of the per-block stacks)."""
    value = np.asarray(value)
    if value.shape == ref.shape:
        return value
    axis = 1 if name == "dec_hidden" or name.endswith("_block_out") else 0
    merged = value.reshape(value.shape[:axis] + (-1,) + value.shape[axis + 2 :])
    assert merged.shape == ref.shape, f"{name}: shape {value.shape} does not map to the fixture's {ref.shape}"
    return merged


def load(path, cfg):
    cfg, flat, _ = convert_file("pi3", path / "model.safetensors", cfg, progress=None)
    return models.model_from_flat("pi3", cfg, flat)


def jitted(model, **kwargs):
    graphdef, state = nnx.split(model)
    forward = jax.jit(lambda st, x: nnx.merge(graphdef, st)(x, **kwargs))
    return lambda x: forward(state, x)


def channels_last(images: np.ndarray) -> jnp.ndarray:
    """Fixture images `[B, N, 3, H, W]` -> `[B, N, H, W, 3]`."""
    return jnp.asarray(images).transpose(0, 1, 3, 4, 2)


@pytest.fixture(scope="module", params=fixture_params("pi3"))
def pi3_set(request):
    """(fixture dir, io arrays, model, images, outputs with all layers, the jitted forward): converted,
    compiled and run once."""
    path = resolve_set(request.param)
    model = load(path, pi3_config(path / "config.json"))
    io = dict(np.load(path / "io.npz"))
    images = channels_last(io["images"])
    forward = jitted(model, options=models.ForwardOptions(keep_all_layers=True))
    return path, io, model, images, jax.device_get(forward(images)), forward


def test_pi3_forward_matches_upstream(pi3_set):
    _, io, _, _, out, _ = pi3_set
    for name in FORWARD_ARRAYS:
        assert name in io, f"fixture has no {name!r}"
        assert_close(name, fixture_layout(name, out[name], io[name]), io[name], **FP32)


def attention_branch(block, x, rope, group=1):
    """ls1 * attn(norm1(x)) of a decoder block, dense (the fixture's `blk_*_attn_branch`)."""
    q, k, v = block.attn.project_qkv(block.norm1(x), rope)
    n, t, h, d = q.shape
    o = attention.frame_attention(*(a.reshape(n // group, group * t, h, d) for a in (q, k, v)))
    return block.ls1(block.attn.output(o.reshape(n, t, h, d)))


def unit_arrays(model, io, dtype) -> dict[str, jax.Array]:
    """The fixture's isolated-block and RoPE arrays, recomputed from its inputs."""
    cfg = model.cfg
    frames = io["images"].shape[1]
    per_frame = io["dec_pos"][0]
    rope = Rope2D.create(per_frame, cfg.embed_dim // cfg.num_heads, cfg.rope_freq, dtype)
    frame0, global0 = layer_of(model.frame_blocks, 0), layer_of(model.global_blocks, 0)
    frame_in = jnp.asarray(io["blk_frame_in"], dtype)
    global_in = jnp.asarray(io["blk_global_in"], dtype)
    per_frame_global = global_in.reshape((-1, per_frame.shape[0], cfg.embed_dim))
    batch = global_in.shape[0]

    @jax.jit
    def run(frame_in, per_frame_global, rope_in):
        layout = attention.TokenLayout(frames=frames, special=cfg.num_special,
                                       patch=per_frame.shape[0] - cfg.num_special)
        global_out, _ = global0(per_frame_global, rope, attention.frames_global_attention(layout))
        return {
            "blk_frame_attn_branch": attention_branch(frame0, frame_in, rope),
            "blk_frame_out": frame0(frame_in, rope)[0],
            "blk_global_attn_branch": attention_branch(global0, per_frame_global, rope, frames).reshape(
                global_in.shape
            ),
            "blk_global_out": global_out.reshape(global_in.shape),
            # fixture layout [B*N, heads, P, D]; ours [.., P, heads, D]
            "rope_out": jnp.swapaxes(rope.apply(jnp.swapaxes(rope_in, 1, 2)), 1, 2),
        }

    assert per_frame_global.shape[0] == batch * frames
    return run(frame_in, per_frame_global, jnp.asarray(io["rope_in"], dtype))


def test_pi3_intermediates_match_upstream(pi3_set):
    _, io, model, images, _, _ = pi3_set
    cfg = model.cfg
    b, n, h, w, _ = images.shape
    grid = (h // cfg.patch_size, w // cfg.patch_size)
    positions = patch_positions(*grid, cfg.num_register_tokens)
    for name in ("dec_pos", "head_pos"):
        np.testing.assert_array_equal(io[name], np.broadcast_to(positions, io[name].shape), err_msg=name)

    encoder = model.encoder
    pos = resize_pos_embed(encoder.pos_embed[...], grid, (h, w))
    assert_close("enc_pos_embed", pos, io["enc_pos_embed"], **FP32)
    tokens = jax.jit(encoder.tokens_in)(normalize_images(images.reshape(b * n, h, w, 3), jnp.float32))
    assert_close("enc_tokens_in", tokens, io["enc_tokens_in"], **FP32)

    def step(block, x, _):
        x, _ = block(x)
        return x, x

    block_outs = jax.jit(lambda x: scan_stack(encoder.blocks, x, step)[1])(tokens)
    assert_close("enc_block_out", block_outs, io["enc_block_out"], **FP32)
    for name, value in unit_arrays(model, io, jnp.float32).items():
        assert_close(name, value, io[name], **FP32)


def test_pi3_float64_matches_upstream_float64(pi3_set):
    path, io, _, _, _, _ = pi3_set
    io64 = np.load(path / "io_fp64.npz")
    with jax.enable_x64(True):
        cfg = dataclasses.replace(pi3_config(path / "config.json"), dtype="float64")
        model = load(path, cfg)
        images = channels_last(io["images"]).astype(jnp.float64)
        computed = dict(jax.device_get(jitted(model, options=models.ForwardOptions(keep_all_layers=True))(images)))
        computed.update(jax.device_get(unit_arrays(model, io, jnp.float64)))
        grid = (images.shape[2] // cfg.patch_size, images.shape[3] // cfg.patch_size)
        table = model.encoder.pos_embed[...].astype(jnp.float64)
        computed["enc_pos_embed"] = jax.device_get(resize_pos_embed(table, grid, images.shape[2:4]))
    for name in io64.files:
        assert name in computed, f"io_fp64.npz has {name!r}, which this test does not compute"
        value = np.asarray(computed[name])
        assert value.dtype == np.float64, f"{name}: computed in {value.dtype}"
        assert_close(name, fixture_layout(name, value, io64[name]), io64[name], **FP64)


def test_pi3_frame_permutation_permutes_outputs(pi3_set):
    _, _, _, images, out, forward = pi3_set
    frames = images.shape[1]
    perm = np.roll(np.arange(frames), 1)[::-1]
    assert frames > 1 and not np.array_equal(perm, np.arange(frames))
    permuted = jax.device_get(forward(images[:, perm]))
    for name in OUTPUTS + ("dec_out",):
        expected = np.asarray(out[name])[:, perm]
        err = np.abs(np.asarray(permuted[name]) - expected).max()
        assert err <= 1e-5 * np.abs(expected).max(), f"{name}: max abs {err:.3e} after permuting frames"


def test_pi3_head_chunking_is_exact(pi3_set):
    """`frames_chunk_size` smaller than the frame count (a full chunk and a remainder) changes nothing."""
    _, _, model, images, out, _ = pi3_set
    b, n, h, w, _ = images.shape
    chunk = max(1, b * n - 1)
    cfg = dataclasses.replace(model.cfg, frames_chunk_size=chunk)
    graphdef, state = nnx.split(model)
    chunked_graphdef, _ = nnx.split(models.abstract_model("pi3", cfg))
    dec_out = jnp.asarray(out["dec_out"]).reshape((b * n,) + out["dec_out"].shape[2:])

    @jax.jit
    def heads(st, dec_out):
        m = nnx.merge(chunked_graphdef, st)
        return {k: v for k, v in chunked_map(lambda t: m.heads(t, (h, w)), dec_out, chunk).items()
                if k in OUTPUTS}

    chunked = jax.device_get(heads(state, dec_out))
    for name in OUTPUTS:
        ours = np.asarray(chunked[name]).reshape(out[name].shape)
        assert_close(name, ours, out[name], rel_l2=1e-6, max_rel=1e-6)


def test_pi3_sparse_attention(pi3_set):
    _, io, model, images, _, _ = pi3_set
    rounds = model.cfg.rounds
    graphdef, state = nnx.split(model)

    @jax.jit
    def run(st, x):
        m = nnx.merge(graphdef, st)
        return {rho: m(x, options=models.ForwardOptions(sparse=attention.SparseConfig(sparsity=rho)))
                for rho in (0.0, 0.5, 0.9)}

    results = jax.device_get(run(state, images))
    for name in OUTPUTS:
        # sparsity 0 is the upstream model: its parity, in a program that also runs sparse forwards
        assert_close(f"sparsity 0 {name}", fixture_layout(name, results[0.0][name], io[name]), io[name], **FP32)
    np.testing.assert_array_equal(results[0.0]["attention_stats"]["block_sparsity"], np.zeros(rounds))
    for rho in (0.5, 0.9):
        for name in OUTPUTS:
            assert np.isfinite(results[rho][name]).all(), f"sparsity {rho}: {name} not finite"
        stats = results[rho]["attention_stats"]
        for key in ("block_sparsity", "skipped_fraction"):
            value = np.asarray(stats[key])
            assert value.shape == (rounds,), f"sparsity {rho}: {key} shape {value.shape}"
            assert ((value > 0) & (value < 1)).all(), f"sparsity {rho}: {key} = {value}"
    sparsity = {rho: np.asarray(results[rho]["attention_stats"]["block_sparsity"]) for rho in (0.5, 0.9)}
    assert (sparsity[0.9] >= sparsity[0.5]).all(), sparsity


def test_pi3_standard_outputs(pi3_set):
    _, _, model, images, out, _ = pi3_set
    fields = jax.device_get(jax.jit(model.to_reconstruction, static_argnums=1)(out, images.shape[2:4]))
    b, s, h, w, _ = images.shape
    np.testing.assert_array_equal(fields["world_points"], out["points"])
    np.testing.assert_array_equal(fields["depth"], out["local_points"][..., 2])
    np.testing.assert_array_equal(fields["extras"]["conf_logits"], out["conf"][..., 0])
    np.testing.assert_allclose(fields["world_points_conf"], 1 / (1 + np.exp(-out["conf"][..., 0])), rtol=1e-6)
    assert fields["extrinsic"].shape == (b, s, 3, 4) and fields["intrinsic"].shape == (b, s, 3, 3)
    assert fields["depth_points"].shape == (b, s, h, w, 3) and np.isfinite(fields["depth_points"]).all()
    # world-to-camera maps the global points back onto the local ones
    ext = fields["extrinsic"]
    back = np.einsum("bsij,bshwj->bshwi", ext[..., :3], out["points"]) + ext[:, :, None, None, :, 3]
    assert_close("extrinsic(points)", back, out["local_points"], rel_l2=1e-5, max_rel=1e-5)
    with pytest.raises(ValueError, match="image_hw"):
        model.to_reconstruction(out, (h + 14, w))


def test_pi3_standard_outputs_recover_a_pinhole_camera():
    h, w, fx, fy = 28, 42, 50.0, 40.0
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 3.0, (1, 1, h, w))
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    local = np.stack([(u - w / 2) / fx * depth, (v - h / 2) / fy * depth, depth], axis=-1)
    rotation = geometry.quat_to_mat(jnp.asarray([0.1, -0.2, 0.3, 0.9]))
    pose = np.eye(4)[None, None].copy()
    pose[0, 0, :3, :3], pose[0, 0, :3, 3] = np.asarray(rotation), (0.5, -1.0, 2.0)
    points = np.einsum("ij,bshwj->bshwi", pose[0, 0, :3, :3], local) + pose[0, 0, :3, 3]
    out = {"points": points, "local_points": local, "conf": np.zeros((1, 1, h, w, 1)), "camera_poses": pose}
    model = models.abstract_model("pi3", pi3.Pi3Config.small())  # the mapping reads no parameters
    fields = jax.jit(model.to_reconstruction, static_argnums=1)(out, (h, w))
    np.testing.assert_allclose(fields["intrinsic"][0, 0], [[fx, 0, w / 2], [0, fy, h / 2], [0, 0, 1]], rtol=1e-5)
    np.testing.assert_allclose(fields["extrinsic"][0, 0] @ pose[0, 0], np.eye(4)[:3], atol=1e-6)


def test_pi3_config_round_trip_and_small_preset():
    for cfg in (pi3.Pi3Config(), pi3.Pi3Config.small()):
        assert pi3.Pi3Config.from_dict(cfg.to_dict()) == cfg
    small = pi3.Pi3Config.small()
    assert small.embed_dim // small.num_heads == 64 and small.head.dim // small.head.num_heads == 64
    params = sum(int(np.prod(s.shape)) for s in models.flat_shapes(models.abstract_model("pi3", small)).values())
    assert 8e6 < params < 12e6, params
    with pytest.raises(ValueError, match="encoder width"):
        pi3.Pi3Config(embed_dim=512)
    with pytest.raises(ValueError, match="even"):
        pi3.Pi3Config(decoder_depth=35)


def test_pi3_rejects_bad_images(pi3_set):
    _, _, model, images, _, _ = pi3_set
    with pytest.raises(ValueError, match="multiples of 14"):
        model(images[:, :, :-1])
    with pytest.raises(ValueError, match=r"\[B, N, H, W, 3\]"):
        model(images[0])


def test_pi3_bfloat16_compute(pi3_set):
    """bf16 encoder/decoder/head decoders, float32 heads: close to upstream fp32 at bf16 precision
    (measured rel L2 <= 1.6e-2 on the tiny set, bf16 epsilon 7.8e-3)."""
    path, io, model, images, _, _ = pi3_set
    cfg = dataclasses.replace(model.cfg, dtype="bfloat16")
    out = jax.device_get(jitted(load(path, cfg), options=models.ForwardOptions(keep_all_layers=True))(images))
    assert out["dec_out"].dtype == jnp.bfloat16
    for name in OUTPUTS:
        assert out[name].dtype == np.float32, f"{name}: {out[name].dtype}"
        assert_close(name, out[name], io[name], rel_l2=5e-2)
