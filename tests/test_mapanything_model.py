"""MapAnything port against the upstream PyTorch fixtures (every set under <fixtures>/mapanything/),
float32: the `io.npz` cases (images only; images + intrinsics + poses), the per-view subsets of
`io_subsets.npz` through the model call and through `reconstruct`, the sparse path and view permutations."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jaxsparse.convert import convert_file

import jaxsparse
from jaxsparse import attention, geometry, models
from jaxsparse.models import mapanything as ma
from jaxsparse.models import mapanything_geometry as ma_geometry
from jaxsparse.models import mapanything_inputs as ma_inputs
from tests.configs import mapanything_config
from tests.fixtures import fixture_params, fixtures_root, require, resolve_set

# The fixture README: upstream fp32 vs fp64 is <= 1.5e-6 (io.npz) / 1.6e-6 (io_subsets.npz) rel L2.
FP32_REL_L2 = 1e-5
OUTPUTS = (
    "pts3d", "pts3d_cam", "ray_directions", "depth_along_ray", "cam_trans", "cam_quats",
    "metric_scaling_factor", "conf", "non_ambiguous_mask_logits",
)  # fmt: skip
CASES = ("images", "geometric")
# DINOv2's normalisation constants as upstream holds them (float32 buffers)
MEAN = np.float32([0.485, 0.456, 0.406]).astype(np.float64)
STD = np.float32([0.229, 0.224, 0.225]).astype(np.float64)


def rel_l2(actual, expected) -> float:
    actual, expected = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
    assert actual.shape == expected.shape, f"shape {actual.shape} != {expected.shape}"
    return float(np.linalg.norm(actual - expected) / np.linalg.norm(expected))


def load_model(path: Path, cfg: ma.MapAnythingConfig) -> ma.MapAnything:
    cfg, flat, _ = convert_file("mapanything", path / "model.safetensors", cfg, progress=None)
    return models.model_from_flat("mapanything", cfg, flat)


def fixture_images(io, case: str) -> np.ndarray:
    """`[V, H, W, 3]` float64 in [0, 1]: the case's DINOv2-normalised images undone (exact after the model's
    normalisation in float64)."""
    return io[f"{case}/in/img"].astype(np.float64).transpose(0, 2, 3, 1) * STD + MEAN


def subset_cases(io) -> list[str]:
    return sorted({key.split("/")[0] for key in io if "/in/view" in key})


def view_entries(io, case: str) -> list[dict[str, np.ndarray]]:
    """Per view, the inputs it has (`CASE/in/view<i>/<key>`), read from the keys."""
    views = io[f"{case}/in/img"].shape[0]
    return [{key.rsplit("/", 1)[1]: io[key] for key in io if key.startswith(f"{case}/in/view{i}/")}
            for i in range(views)]


def forward_inputs(entries: list[dict], image_hw: tuple[int, int], rays_for_intrinsics: bool) -> dict:
    """The model's geometric inputs for per-view `entries` (forward-level keys: what upstream's forward
    received), every key with its per-view mask, float32 (as the fixtures hold them), as `prepare_inputs`
    passes them: one program for every subset and view count. K views go in as intrinsics (the model
    derives their rays), or with `rays_for_intrinsics` also as the float32 rays upstream derived (what
    its float64 reference was given)."""
    views = len(entries)
    k = np.tile(np.eye(3), (views, 1, 1))
    rays = np.zeros((views,) + image_hw + (3,))
    depth = np.zeros((views,) + image_hw)
    quats, trans = np.tile([0.0, 0, 0, 1], (views, 1)), np.zeros((views, 3))
    has = {name: np.zeros(views, bool) for name in ("has_intrinsics", "has_ray_directions", "has_depth", "has_pose")}
    metric = np.ones(views, bool)
    for i, entry in enumerate(entries):
        if "intrinsics" in entry:
            k[i], has["has_intrinsics"][i] = entry["intrinsics"], True
        if "ray_directions_cam" in entry and ("intrinsics" not in entry or rays_for_intrinsics):
            rays[i], has["has_ray_directions"][i] = entry["ray_directions_cam"], True
        if "depth_along_ray" in entry:
            depth[i], has["has_depth"][i] = entry["depth_along_ray"][..., 0], True
        if "camera_pose_quats" in entry:
            quats[i], trans[i], has["has_pose"][i] = entry["camera_pose_quats"], entry["camera_pose_trans"], True
        metric[i] = bool(np.asarray(entry.get("is_metric_scale", True)).reshape(()))
    arrays = {"intrinsics": k, "ray_directions": rays, "depth_along_ray": depth, "camera_pose_quats": quats,
              "camera_pose_trans": trans}
    out = {key: jnp.asarray(value[None], jnp.float32) for key, value in arrays.items()}
    out.update({key: jnp.asarray(value[None]) for key, value in has.items()})
    out["is_metric_scale"] = jnp.asarray(metric[None])
    return out


def case_inputs(io, case: str, dtype, rays: bool = False) -> tuple[jax.Array, dict[str, jax.Array]]:
    """An `io.npz` case -> (images `[1, V, H, W, 3]` in [0, 1], model inputs with a batch axis)."""
    images = fixture_images(io, case)
    inputs = {}
    if case == "geometric":
        fields = ("intrinsics", "ray_directions_cam", "camera_pose_quats", "camera_pose_trans")
        entries = [{f: io[f"geometric/in/{f}"][i] for f in fields} for i in range(images.shape[0])]
        for i, entry in enumerate(entries):
            entry["is_metric_scale"] = io["geometric/in/is_metric_scale"][i]
        inputs = forward_inputs(entries, images.shape[1:3], rays)
    return jnp.asarray(images[None], dtype), inputs


def check_outputs(out: dict, io, case: str, ref: str, tolerance: float, errors: dict | None = None) -> None:
    """Every continuous output within `tolerance` rel L2 of `<case>/<ref>/`; the mask exactly, where the
    logit is not within 1e-4 of 0. `errors`: filled with the rel L2 and max |error| of each output."""
    for name in OUTPUTS:
        value = np.asarray(out[name])[0]
        expected = io[f"{case}/{ref}/{name}"]
        error = rel_l2(value, expected)
        if errors is not None:
            errors[name] = (error, float(np.abs(value.astype(np.float64) - expected).max()))
        assert error <= tolerance, f"{case} {name}: rel L2 {error:.3e} > {tolerance:.0e}"
        assert value.dtype == expected.dtype, f"{case} {name}: dtype {value.dtype}"
    logits = io[f"{case}/{ref}/non_ambiguous_mask_logits"]
    clear = np.abs(logits) > 1e-4
    assert clear.mean() > 0.9
    mask = np.asarray(out["non_ambiguous_mask"])[0]
    np.testing.assert_array_equal(mask[clear], io[f"{case}/{ref}/non_ambiguous_mask"][clear])


def jitted(model: nnx.Module):
    """The jitted model call `run(images, inputs)`; `run.traces` lists the input shapes of every trace."""
    graphdef, state = nnx.split(model)
    traces = []

    @jax.jit
    def forward(st, images, inputs):
        traces.append(images.shape)
        return nnx.merge(graphdef, st)(images, **inputs)

    def run(images, inputs):
        return jax.device_get(forward(state, images, inputs))

    run.traces = traces
    return run


def subsets_file(path: Path) -> dict:
    """The set's `io_subsets.npz` (skipped, or failed under CI=true, when the set has none)."""
    relative = path.relative_to(fixtures_root()) if path.is_relative_to(fixtures_root()) else path
    return dict(np.load(require(str(relative / "io_subsets.npz"))))


def user_inputs(entries: list[dict]) -> dict:
    """The case's per-view inputs as a user gives them to `reconstruct`: intrinsics, ray directions (R views),
    z-depth and (quaternion, translation) poses as per-view lists with None, metric flags per view."""
    def each(key, convert=lambda x: x):
        return [convert(e[key]) if key in e else None for e in entries]

    poses = [(e["camera_pose_quats"], e["camera_pose_trans"]) if "camera_pose_quats" in e else None for e in entries]
    return {"intrinsics": each("intrinsics"), "ray_directions": each("ray_directions"), "depth": each("depth_z"),
            "poses": poses, "metric": [bool(np.asarray(e["is_metric_scale"]).reshape(())) for e in entries]}


@pytest.fixture(scope="module", params=fixture_params("mapanything"))
def ma_set(request):
    path = resolve_set(request.param)
    model = load_model(path, mapanything_config(path / "config.json"))
    return path, model, dict(np.load(path / "io.npz")), jitted(model)


@pytest.mark.parametrize("case", CASES)
def test_mapanything_forward_matches_upstream(ma_set, case):
    _, model, io, forward = ma_set
    images, inputs = case_inputs(io, case, jnp.float32)
    with jax.default_matmul_precision("highest"):
        out = forward(images, inputs)
    check_outputs(out, io, case, "out", FP32_REL_L2)
    rounds = model.cfg.transformer.rounds
    np.testing.assert_array_equal(out["attention_stats"]["block_sparsity"], np.zeros(rounds))
    # one metric scale per sample, shared by the views
    scale = np.asarray(out["metric_scaling_factor"])
    np.testing.assert_array_equal(scale, np.broadcast_to(scale[:, :1], scale.shape))


def test_mapanything_subsets_match_upstream(ma_set):
    """Per-view subsets of intrinsics / rays / depth / poses / metric flags (`io_subsets.npz`, every case
    read from the keys): the model call with what upstream's forward received, float32 within 1e-5 rel L2.
    The cases of one view count share one compiled program (the presence of an input is data)."""
    path, _, _, forward = ma_set
    io = subsets_file(path)
    assert subset_cases(io), "io_subsets.npz holds no case"
    traced = len(forward.traces)
    shapes = set()
    for case in subset_cases(io):
        images = fixture_images(io, case)
        shapes.add(images.shape)
        inputs = forward_inputs(view_entries(io, case), images.shape[1:3], rays_for_intrinsics=False)
        with jax.default_matmul_precision("highest"):
            out = forward(jnp.asarray(images[None], jnp.float32), inputs)
        check_outputs(out, io, case, "out", FP32_REL_L2)
    # which views have which input is data: at most one trace per image shape, whatever the subsets
    assert len(forward.traces) - traced <= len(shapes), forward.traces


def test_mapanything_subsets_through_reconstruct(ma_set):
    """`reconstruct` with the per-view inputs as a user gives them (intrinsics, rays of the non-pinhole view,
    z-depth, quaternion poses, per-view metric flags; None for a view without one): its host conversions
    hand the forward exactly what upstream's `infer` handed it (bit for bit), and the reconstruction
    carries upstream's outputs within 1e-5 rel L2 (output masking off, so points are the raw pts3d)."""
    path, model, _, _ = ma_set
    io = subsets_file(path)
    stages, shapes = [], set()
    for case in subset_cases(io):
        entries = view_entries(io, case)
        images = fixture_images(io, case).astype(np.float32)
        given = user_inputs(entries)
        prepared = model.preprocess(images, "none")
        device = {k: np.asarray(v)[0] for k, v in model.prepare_inputs(prepared, **given).items()}
        for i, entry in enumerate(entries):
            if "ray_directions_cam" in entry:
                np.testing.assert_array_equal(device["ray_directions"][i], entry["ray_directions_cam"], err_msg=case)
            if "depth_along_ray" in entry:
                np.testing.assert_array_equal(device["depth_along_ray"][i], entry["depth_along_ray"][..., 0],
                                              err_msg=case)
            assert device["has_pose"][i] == ("camera_pose_quats" in entry)
        with jax.default_matmul_precision("highest"):
            rec = jaxsparse.reconstruct(images, sparsity=0, model=model, preprocess="none", apply_mask=False,
                                        progress=lambda stage, seconds: stages.append(stage), **given)
        shapes.add(images.shape)
        ref = {name: io[f"{case}/out/{name}"] for name in OUTPUTS}
        poses = rec.extras["camera_poses"]
        pairs = {
            "pts3d": (rec.world_points, ref["pts3d"]), "conf": (rec.world_points_conf, ref["conf"]),
            "pts3d_cam": (rec.extras["pts3d_cam"], ref["pts3d_cam"]),
            "depth": (rec.depth, ref["pts3d_cam"][..., 2]),
            "depth_along_ray": (rec.extras["depth_along_ray"], ref["depth_along_ray"][..., 0]),
            "ray_directions": (rec.extras["ray_directions"], ref["ray_directions"]),
            "cam_trans": (poses[:, :3, 3], ref["cam_trans"]),
            "rotation": (poses[:, :3, :3], np.asarray(geometry.quat_to_mat(ref["cam_quats"]))),
            "metric_scaling_factor": (rec.extras["metric_scaling_factor"], ref["metric_scaling_factor"][0, 0]),
            "non_ambiguous_mask_logits": (rec.extras["non_ambiguous_mask_logits"], ref["non_ambiguous_mask_logits"]),
        }
        for name, (actual, expected) in pairs.items():
            error = rel_l2(actual, expected)
            assert error <= FP32_REL_L2, f"{case} {name}: rel L2 {error:.3e}"
        for i, k in enumerate(given["intrinsics"]):
            if k is not None:  # a view's given intrinsics are its output intrinsics
                np.testing.assert_allclose(rec.intrinsic[i], k, rtol=1e-6)
        assert rec.extras["mask"].all()  # apply_mask=False
    # every subset of inputs of one image shape runs the same compiled program
    assert stages.count("compile") <= len(shapes), (stages, shapes)


def test_mapanything_ray_directions_from_intrinsics(ma_set):
    """`intrinsics` -> unit rays as upstream's get_rays_in_camera_frame, to float32 rounding (within
    2^-23 = one ulp of 1: XLA and torch round the division and the norm differently; the host's
    `rays_of_intrinsics` rounds as torch does, bit for bit), and back to the intrinsics by upstream's
    least squares."""
    _, _, io, _ = ma_set
    rays_ref = io["geometric/in/ray_directions_cam"]
    intrinsics = io["geometric/in/intrinsics"]
    rays = np.asarray(ma_geometry.ray_directions_from_intrinsics(jnp.asarray(intrinsics), rays_ref.shape[1:3]))
    assert rays.dtype == np.float32 and rays.shape == rays_ref.shape
    assert np.abs(rays - rays_ref).max() <= 2.0**-23
    for k, ref in zip(intrinsics, rays_ref, strict=True):
        np.testing.assert_array_equal(ma_inputs.rays_of_intrinsics(k, ref.shape[:2]), ref)
    recovered = np.asarray(ma_geometry.intrinsics_from_ray_directions(jnp.asarray(rays_ref)))
    np.testing.assert_allclose(recovered, intrinsics, rtol=1e-5, atol=1e-4)


def test_mapanything_sparse_attention_and_view_permutation(ma_set):
    """Sparsity 0 is the dense model; 0.5 / 0.9 (and 0.5 scored by identity learned projections) give finite
    transformer outputs (all the heads read)
    with the closed-form block sparsity `1 - max(1, int(nKp (1 - rho))) / nKp` per global layer over the
    patch tokens of all views (each view's CLS and the scale token are special tokens: dense).
    Permuting views 1..V-1 permutes every output; moving view 0 (the reference view: its embedding,
    the output frame) changes them."""
    _, model, io, forward = ma_set
    images, _ = case_inputs(io, "images", jnp.float32)
    rounds = model.cfg.transformer.rounds
    views, height, width = images.shape[1:4]
    p = model.patch_size
    patch_tokens = views * (height // p) * (width // p)
    assert model.token_count(views, (height, width)) == patch_tokens + views + 1  # + the CLS and scale tokens
    block_k = 16  # several key blocks even on the tiny fixture
    configs = {rho: attention.SparseConfig(sparsity=rho, block_q=16, block_k=block_k) for rho in (0.0, 0.5, 0.9)}
    graphdef, state = nnx.split(model)

    def program(config):
        return str(jax.make_jaxpr(lambda st, x: nnx.merge(graphdef, st).aggregate(
            x, options=models.ForwardOptions(sparse=config)))(state, images))

    # sparsity 0 traces to exactly the dense program (so its outputs are the dense outputs)
    assert program(configs[0.0]) == program(None)

    learned = dataclasses.replace(configs[0.5], projections=True)
    heads, dim = model.cfg.transformer.num_heads, model.cfg.transformer.dim // model.cfg.transformer.num_heads
    identity = jnp.broadcast_to(jnp.eye(dim), (rounds, heads, dim, dim))

    @jax.jit
    def run(st, x):  # the encoder and transformer only: the heads are the same functions of their outputs
        m = nnx.merge(graphdef, st)
        out = {f"rho{rho}": m.aggregate(x, options=models.ForwardOptions(sparse=configs[rho])) for rho in (0.5, 0.9)}
        out["learned"] = m.aggregate(x, options=models.ForwardOptions(sparse=learned),
                                     projections={"w_q": identity, "w_k": identity})
        out["flipped"] = m.aggregate(x, options=models.ForwardOptions(sparse=learned),
                                      projections={"w_q": identity, "w_k": -identity})
        return out

    with jax.default_matmul_precision("highest"):
        results = jax.device_get(run(state, images))
        dense = forward(images, {})
    # learned block-score projections reach the global layers: identity weights select the training-free
    # blocks, negated key weights others
    np.testing.assert_array_equal(results["learned"]["attention_stats"]["block_sparsity"],
                                  results["rho0.5"]["attention_stats"]["block_sparsity"])
    np.testing.assert_allclose(np.stack(results["learned"]["levels"]), np.stack(results["rho0.5"]["levels"]), atol=1e-5)
    assert rel_l2(np.stack(results["flipped"]["levels"]), np.stack(results["rho0.5"]["levels"])) > 1e-3  # other blocks
    n_kp = -(-patch_tokens // block_k)
    for rho in (0.5, 0.9):
        outputs = np.stack(results[f"rho{rho}"]["levels"])
        assert np.isfinite(outputs).all(), f"sparsity {rho}: transformer outputs not finite"
        expected = 1 - max(1, int(n_kp * (1 - rho))) / n_kp
        np.testing.assert_allclose(results[f"rho{rho}"]["attention_stats"]["block_sparsity"], np.full(rounds, expected),
                                   rtol=1e-6, err_msg=f"sparsity {rho}")  # fmt: skip
        skipped = np.asarray(results[f"rho{rho}"]["attention_stats"]["skipped_fraction"])
        assert ((skipped > 0) & (skipped < 1)).all(), skipped
    assert views >= 3, "the permutation check needs two non-reference views"
    perm = np.concatenate([[0], np.arange(1, views)[::-1]])
    with jax.default_matmul_precision("highest"):
        permuted = forward(images[:, perm], {})
        swapped = forward(images[:, np.r_[1, 0, 2:views]], {})
    for name in OUTPUTS:
        error = rel_l2(permuted[name], np.asarray(dense[name])[:, perm])
        assert error <= FP32_REL_L2, f"views 1..V-1 permuted: {name} rel L2 {error:.2e}"
    assert rel_l2(swapped["pts3d"], np.asarray(dense["pts3d"])[:, np.r_[1, 0, 2:views]]) > 1e-2


def test_mapanything_reconstruction_fields(ma_set):
    """`to_reconstruction` in jit: OpenCV w2c extrinsics inverting the predicted c2w poses, the given
    intrinsics passed through, masks applied to points and depth, metric scale in extras."""
    _, model, io, _ = ma_set
    images, inputs = case_inputs(io, "geometric", jnp.float32)
    views = images.shape[1]
    out = {k: jnp.asarray(io[f"geometric/out/{k}"])[None] for k in OUTPUTS}
    out["non_ambiguous_mask"] = jnp.asarray(io["geometric/out/non_ambiguous_mask"] > 0)[None]
    out["input_intrinsics"] = inputs["intrinsics"]
    hw = images.shape[2:4]
    fields = jax.device_get(jax.jit(model.to_reconstruction, static_argnums=1)(out, hw))
    extrinsic = np.asarray(fields["extrinsic"][0], np.float64)
    c2w = np.asarray(fields["extras"]["camera_poses"][0], np.float64)
    identity = np.broadcast_to(np.eye(3), (views, 3, 3))
    np.testing.assert_allclose(extrinsic[:, :, :3] @ c2w[:, :3, :3], identity, atol=1e-5)
    np.testing.assert_allclose(c2w[:, :3, 3], io["geometric/out/cam_trans"], atol=1e-6)
    np.testing.assert_array_equal(fields["intrinsic"][0], io["geometric/in/intrinsics"])
    mask = np.asarray(fields["extras"]["mask"][0])
    assert mask.dtype == bool and (mask <= (io["geometric/out/non_ambiguous_mask"] > 0)).all()
    assert mask.any() and not mask.all()
    points = np.asarray(fields["world_points"][0])
    np.testing.assert_array_equal(points[~mask], 0)
    np.testing.assert_array_equal(points[mask], io["geometric/out/pts3d"][mask])
    np.testing.assert_array_equal(fields["depth"][0][mask], io["geometric/out/pts3d_cam"][..., 2][mask])
    scale = io["geometric/out/metric_scaling_factor"][:1, 0]
    np.testing.assert_array_equal(fields["extras"]["metric_scaling_factor"], scale)
    assert np.isfinite(fields["depth_points"]).all()
    # a view without given intrinsics gets the ones recovered from its predicted rays
    out["has_input_intrinsics"] = jnp.asarray(np.arange(views) != 0)[None]
    mixed = jax.device_get(jax.jit(model.to_reconstruction, static_argnums=1)(out, hw))["intrinsic"][0]
    recovered = np.asarray(ma_geometry.intrinsics_from_ray_directions(out["ray_directions"]))[0]
    np.testing.assert_allclose(mixed[0], recovered[0], rtol=1e-5, atol=1e-6)  # jit vs eager rounding
    assert np.abs(recovered[0] - io["geometric/in/intrinsics"][0]).max() > 1e-3  # (so the check can fail)
    np.testing.assert_array_equal(mixed[1:], io["geometric/in/intrinsics"][1:])
