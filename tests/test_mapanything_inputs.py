"""MapAnything's host side: preprocessing (upstream's fixed 518 mapping), the optional per-view inputs
(intrinsics, rays, depth, poses, metric flags: one array, per-view lists with None, or dicts by image
name) mapped into model inputs, the `--inputs` files, the in-forward input checks, and the output masking
helpers. No compilation. Refusals of bad inputs: tests/test_badinput_mapanything.py."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsparse import geometry
from jaxsparse.models import mapanything as ma
from jaxsparse.models import mapanything_geometry as ma_geometry
from jaxsparse.models import mapanything_inputs as ma_inputs


def random_images(count: int, height: int, width: int) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (count, height, width, 3), dtype=np.uint8)


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def poses_c2w(count: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (count, 1, 1))
    for i in range(count):
        poses[i, :3, :3] = rotation(np.array([0.3, 1.0, 0.2 * i]), 0.4 * i + 0.1)
        poses[i, :3, 3] = [0.5 * i, -0.2, 1.0 + 0.1 * i]
    return poses


K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])


def test_mapanything_preprocess_fixed_mapping():
    """640x480 -> upstream's 518x392 (4:3): scale 518/640 (floored sides 518 x 388 would not cover 392,
    so the larger factor 392/480 wins), centre crop; the affine map sends original pixels to ours."""
    prepared = ma_inputs.preprocess(random_images(2, 480, 640))
    assert prepared.images.shape == (2, 392, 518, 3) and prepared.images.dtype == np.float32
    assert prepared.method == "mapanything"
    scale = 392 / 480 + 1e-8
    new_w = int(np.floor(640 * scale))
    sx, sy, ox, oy = prepared.transforms[0]
    assert (sx, sy) == (new_w / 640, 392 / 480)
    assert (ox, oy) == (-((new_w - 518) // 2), 0)
    assert ma_inputs.target_size([(480, 640), (480, 640)]) == (518, 392)
    assert ma_inputs.target_size([(640, 480)]) == (392, 518)  # portrait
    assert ma_inputs.target_size([(300, 1000)]) == (518, 168)
    with pytest.raises(ValueError, match="mode: expected 'fixed_mapping' or 'none'"):
        ma_inputs.preprocess(random_images(1, 28, 28), mode="crop")


def test_mapanything_prepare_inputs_maps_intrinsics_and_poses():
    prepared = ma_inputs.preprocess(random_images(3, 480, 640))
    out = ma_inputs.prepare_view_inputs(prepared, intrinsics=np.stack([K] * 3), poses=poses_c2w(3))
    assert set(out) == {"intrinsics", "ray_directions", "depth_along_ray", "camera_pose_quats", "camera_pose_trans",
                        "is_metric_scale", "has_intrinsics", "has_ray_directions", "has_depth", "has_pose"}
    k_pre = prepared.to_preprocessed_intrinsics(np.stack([K] * 3))
    np.testing.assert_allclose(out["intrinsics"][0], k_pre, rtol=1e-6)
    np.testing.assert_array_equal(out["ray_directions"][0, 1], ma_inputs.rays_of_intrinsics(k_pre[1], (392, 518)))
    quats = np.asarray(out["camera_pose_quats"][0], np.float64)
    np.testing.assert_allclose(np.asarray(geometry.quat_to_mat(quats)), poses_c2w(3)[:, :3, :3], atol=1e-6)
    assert (quats[:, 3] >= 0).all()  # a rotation matrix gives the w >= 0 quaternion, as upstream's infer
    np.testing.assert_allclose(out["camera_pose_trans"][0], poses_c2w(3)[:, :3, 3], rtol=1e-6)
    np.testing.assert_array_equal(out["is_metric_scale"], np.ones((1, 3), bool))  # upstream infer's default
    for mask in ("has_intrinsics", "has_ray_directions", "has_pose"):
        np.testing.assert_array_equal(out[mask], np.ones((1, 3), bool))
    np.testing.assert_array_equal(out["has_depth"], np.zeros((1, 3), bool))
    # world-to-camera extrinsics give the same camera-to-world poses; a (quaternion, translation) pair too
    w2c = np.linalg.inv(poses_c2w(3))[:, :3, :]
    same = ma_inputs.prepare_view_inputs(prepared, poses=w2c, pose_convention="world_to_camera",
                                         metric=[True, False, True])  # fmt: skip
    np.testing.assert_allclose(same["camera_pose_trans"], out["camera_pose_trans"], atol=1e-6)
    np.testing.assert_allclose(same["camera_pose_quats"], out["camera_pose_quats"], atol=1e-6)
    np.testing.assert_array_equal(same["is_metric_scale"][0], [True, False, True])
    pairs = [(-quats[i], poses_c2w(3)[i, :3, 3]) for i in range(3)]  # used as given: no sign standardisation
    np.testing.assert_allclose(ma_inputs.prepare_view_inputs(prepared, poses=pairs)["camera_pose_quats"][0], -quats,
                               rtol=1e-6)
    w2c_pairs = [(quats[i] * [-1, -1, -1, 1], w2c[i, :, 3]) for i in range(3)]
    np.testing.assert_allclose(ma_inputs.prepare_view_inputs(prepared, poses=w2c_pairs, pose_convention="w2c")[
        "camera_pose_trans"], out["camera_pose_trans"], atol=1e-5)
    assert ma_inputs.prepare_view_inputs(prepared) == {}


def test_mapanything_prepare_inputs_per_view_subsets():
    """Per-view lists with None and dicts keyed by image name (or stem) set exactly the masks of the views
    that have an input; the other views get zeros / the identity pose."""
    prepared = ma_inputs.preprocess(random_images(3, 480, 640))
    assert prepared.names == ("frame_0000.png", "frame_0001.png", "frame_0002.png")
    rays = np.zeros((480, 640, 3))
    rays[..., 2] = 1.0
    depth = np.full((480, 640), 2.0)
    out = ma_inputs.prepare_view_inputs(
        prepared, intrinsics=[K, None, None], ray_directions={"frame_0002": rays},
        depth={"frame_0000.png": depth, "frame_0002": depth}, poses=[poses_c2w(3)[0], None, poses_c2w(3)[2]],
        metric=[False, True, False])
    np.testing.assert_array_equal(out["has_intrinsics"][0], [True, False, False])
    np.testing.assert_array_equal(out["has_ray_directions"][0], [True, False, True])  # the rays of K, and given
    np.testing.assert_array_equal(out["has_depth"][0], [True, False, True])
    np.testing.assert_array_equal(out["has_pose"][0], [True, False, True])
    np.testing.assert_array_equal(out["is_metric_scale"][0], [False, True, False])
    np.testing.assert_array_equal(out["ray_directions"][0, 1], 0)
    np.testing.assert_array_equal(out["ray_directions"][0, 2], np.broadcast_to([0, 0, 1], (392, 518, 3)))
    np.testing.assert_array_equal(out["intrinsics"][0, 1], np.eye(3))
    np.testing.assert_array_equal(out["camera_pose_quats"][0, 1], [0, 0, 0, 1])
    # depth along the rays: z for the forward-looking rays, z / r_z for the pinhole ones
    np.testing.assert_array_equal(out["depth_along_ray"][0, 2], 2.0)
    view0 = out["ray_directions"][0, 0]
    np.testing.assert_allclose(out["depth_along_ray"][0, 0], 2.0 / view0[..., 2], rtol=1e-6)
    np.testing.assert_array_equal(out["depth_along_ray"][0, 1], 0)


def test_mapanything_dense_inputs_resized_as_upstream():
    """Depth and rays of the original image reach the preprocessed grid by upstream's depth rule: OpenCV
    nearest (source index floor(dst * original / scaled)) to the scaled size, then the image's crop; the
    identity under preprocess "none"; invalid depth (0) stays 0 along the ray."""
    prepared = ma_inputs.preprocess(random_images(1, 480, 640))
    rows, cols = np.meshgrid(np.arange(480), np.arange(640), indexing="ij")
    coded = (1000.0 * rows + cols)  # every pixel's value names it
    resized = ma_inputs.resample_nearest(coded, prepared, 0)
    assert resized.shape == (392, 518)
    sx, sy, ox, oy = prepared.transforms[0]
    new_w, new_h = round(sx * 640), round(sy * 480)
    expect_cols = np.floor((np.arange(518) - ox) * (1 / (new_w / 640))).astype(int)
    expect_rows = np.floor((np.arange(392) - oy) * (1 / (new_h / 480))).astype(int)
    np.testing.assert_array_equal(resized, 1000.0 * expect_rows[:, None] + expect_cols[None, :])
    assert expect_cols.max() < 640 and expect_rows.max() < 480
    none = ma_inputs.preprocess(random_images(2, 28, 42), "none")
    small = np.arange(28 * 42, dtype=np.float64).reshape(28, 42)
    np.testing.assert_array_equal(ma_inputs.resample_nearest(small, none, 1), small)
    depth = np.where(rows % 7 == 0, 0.0, 3.0)
    out = ma_inputs.prepare_view_inputs(prepared, intrinsics=[K], depth=[depth])
    valid = ma_inputs.resample_nearest(depth, prepared, 0) > 0
    assert not valid.all() and valid.any()
    np.testing.assert_array_equal(out["depth_along_ray"][0, 0][~valid], 0)
    assert (out["depth_along_ray"][0, 0][valid] >= 3.0).all()


def test_mapanything_read_view_inputs(tmp_path):
    """`--inputs`: a folder of NAME.KEY.npy / .txt files and an .npz of NAME/KEY arrays read to the same
    name-keyed dicts; a 7-vector pose is (quaternion, translation); every key optional per view."""
    folder = tmp_path / "inputs"
    folder.mkdir()
    np.savetxt(folder / "a.intrinsics.txt", K)
    np.save(folder / "b.depth.npy", np.ones((4, 6)))
    np.savetxt(folder / "b.pose.txt", [0, 0, 0, 1, 1, 2, 3])
    np.savetxt(folder / "a.pose.txt", np.eye(4)[:3])
    np.savetxt(folder / "b.metric.txt", [0])
    (folder / "notes.md").write_text("ignored")
    read = ma_inputs.read_view_inputs(folder)
    assert sorted(read) == ["depth", "intrinsics", "metric", "poses"]
    np.testing.assert_array_equal(read["intrinsics"]["a"], K)
    quat, trans = read["poses"]["b"]
    np.testing.assert_array_equal(quat, [0, 0, 0, 1])
    np.testing.assert_array_equal(trans, [1, 2, 3])
    assert read["poses"]["a"].shape == (3, 4) and read["metric"] == {"b": False}
    np.savez(tmp_path / "inputs.npz", **{"a.png/intrinsics": K, "b.png/depth": np.ones((4, 6)),
                                         "b.png/rays": np.zeros((4, 6, 3)), "a.png/metric": np.bool_(True)})
    read = ma_inputs.read_view_inputs(tmp_path / "inputs.npz")
    assert read["metric"] == {"a.png": True} and sorted(read["ray_directions"]) == ["b.png"]
    with pytest.raises(ValueError, match=r"--inputs: a\.focal: unknown key 'focal'"):
        np.savetxt(folder / "a.focal.txt", [1.0])
        ma_inputs.read_view_inputs(folder)
    with pytest.raises(ValueError, match="is neither a folder nor an .npz file"):
        ma_inputs.read_view_inputs(tmp_path / "inputs.json")
    np.savez(tmp_path / "flat.npz", intrinsics=K)
    with pytest.raises(ValueError, match="key 'intrinsics' is not NAME/KEY"):
        ma_inputs.read_view_inputs(tmp_path / "flat.npz")


def test_mapanything_edge_mask():
    """A plane has no edges; a depth step is an edge where the normals turn too, as upstream's filter."""
    height, width = 12, 16
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    depth = np.full((height, width), 2.0)
    depth[:, width // 2 :] = 3.0
    points = np.stack([(u - 8) * depth / 10, (v - 6) * depth / 10, depth], axis=-1)
    valid = np.ones((height, width), bool)
    plane = np.stack([(u - 8) / 5, (v - 6) / 5, np.full_like(depth, 2.0)], -1)
    flat = np.asarray(ma_geometry.edge_mask(jnp.asarray(plane), jnp.full((height, width), 2.0), jnp.asarray(valid)))
    assert flat.all()
    step = np.asarray(ma_geometry.edge_mask(jnp.asarray(points), jnp.asarray(depth), jnp.asarray(valid)))
    assert not step[:, width // 2 - 1 : width // 2 + 1].any()  # both sides of the step
    assert step[:, : width // 2 - 3].all() and step[:, width // 2 + 3 :].all()


def test_mapanything_config_round_trip_and_presets():
    for name, factory in ma.MapAnythingConfig.presets().items():
        cfg = factory()
        assert ma.MapAnythingConfig.from_dict(cfg.to_dict()) == cfg, name
    full = ma.MapAnythingConfig.mapanything()
    assert (full.encoder.embed_dim, full.encoder.depth, full.encoder.mlp) == (1536, 24, "swiglu")
    assert (full.transformer.dim, full.transformer.depth, full.transformer.indices) == (1536, 16, (7, 11))
    with pytest.raises(ValueError, match="transformer.depth: expected an even number"):
        ma.TransformerConfig(depth=5, indices=(1, 2))
    with pytest.raises(ValueError, match="transformer.indices"):
        ma.TransformerConfig(depth=4, indices=(1, 5))


def test_mapanything_forward_rejects_bad_inputs():
    """Checked while tracing, before anything heavy: errors name the input and the expected shape."""
    from jaxsparse import models

    model = models.abstract_model("mapanything", ma.MapAnythingConfig.small())
    shape = (1, 2, 28, 42, 3)

    def check(inputs):
        return ma_geometry.geometric_inputs(shape, inputs, jnp.float32)

    with pytest.raises(ValueError, match=r"images: expected \[B, V, H, W, 3\]"):
        model.aggregate(jnp.zeros((2, 28, 42, 3)))
    with pytest.raises(ValueError, match="images: H and W must be multiples of 14 .*, got 28x40"):
        model.aggregate(jnp.zeros((1, 2, 28, 40, 3)))
    with pytest.raises(ValueError, match=r"ray_directions: expected shape \(1, 2, 28, 42, 3\), got \(1, 3,"):
        check({"ray_directions": jnp.zeros((1, 3, 28, 42, 3))})
    with pytest.raises(ValueError, match=r"intrinsics: expected shape \(1, 2, 3, 3\)"):
        check({"intrinsics": jnp.zeros((1, 3, 3))})
    with pytest.raises(ValueError, match="camera_pose_quats / camera_pose_trans: give both or neither"):
        check({"camera_pose_quats": jnp.zeros((1, 2, 4))})
    with pytest.raises(ValueError, match="intrinsics / ray_directions: both given for every view"):
        check({"intrinsics": jnp.zeros((1, 2, 3, 3)), "ray_directions": jnp.zeros((1, 2, 28, 42, 3))})
    with pytest.raises(ValueError, match="has_depth: says which views have depth_along_ray, but no depth_along_ray"):
        check({"has_depth": jnp.ones((1, 2), bool)})
    with pytest.raises(ValueError, match="is_metric_scale: says whether depth and pose translations are metric"):
        check({"is_metric_scale": jnp.ones((1, 2), bool)})
    with pytest.raises(ValueError, match=r"inputs: unknown input\(s\) \['depth'\]"):
        check({"depth": jnp.zeros((1, 2, 28, 42))})
    assert check({}) is None  # images only: the geometric encoders are skipped
    # a view's rays where given, else the rays of its intrinsics; masks default to every view of an input
    k = jnp.asarray(np.tile(K, (1, 2, 1, 1)))
    rays = jnp.zeros(shape[:-1] + (3,)).at[..., 2].set(1.0)
    geo = check({"intrinsics": k, "ray_directions": rays, "has_intrinsics": jnp.asarray([[True, True]]),
                 "has_ray_directions": jnp.asarray([[False, True]])})
    np.testing.assert_array_equal(geo["rays"][0, 1], rays[0, 1])
    np.testing.assert_allclose(geo["rays"][0, 0], ma_geometry.ray_directions_from_intrinsics(K, (28, 42)), rtol=1e-6)
    np.testing.assert_array_equal(geo["has_camera"], [[True, True]])
    np.testing.assert_array_equal(check({"depth_along_ray": jnp.ones(shape[:-1])})["has_depth"], [[True, True]])


def test_mapanything_geometric_normalisations():
    """Upstream's per-view depth and across-view translation factors, and poses relative to view 0
    (independent of the world frame; view 0 exactly the identity; views without a pose the identity)."""
    depth = jnp.asarray([[[[0.0, 2.0], [4.0, 0.0]]]])  # [B, V, H, W]: two valid pixels
    norm = ma_geometry.mean_positive_norm(depth, axis=(2, 3))
    np.testing.assert_allclose(norm, [[6.0 / (2 + 1e-8)]])
    np.testing.assert_allclose(ma_geometry.log_norm(depth / norm[..., None, None]), np.log1p(np.asarray(depth) / 3.0),
                               rtol=1e-6)
    assert ma_geometry.mean_positive_norm(jnp.zeros((1, 3)), axis=(1,))[0] == np.float32(1e-8)  # clipped
    poses = poses_c2w(3)
    world = np.eye(4)
    world[:3, :3] = rotation(np.array([1.0, -0.5, 0.3]), 1.1)
    world[:3, 3] = [3.0, -1.0, 2.0]
    moved = world @ poses

    def relative(c2w, has=None):
        quats = geometry.mat_to_quat(jnp.asarray(c2w[None, :, :3, :3]))
        return ma_geometry.poses_relative_to_view0(quats, jnp.asarray(c2w[None, :, :3, 3]), has)

    (q, t), (q_moved, t_moved) = relative(poses), relative(moved)
    np.testing.assert_array_equal(q[0, 0], [0, 0, 0, 1])
    np.testing.assert_array_equal(t[0, 0], [0, 0, 0])
    rot, rot_moved = geometry.quat_to_mat(q), geometry.quat_to_mat(q_moved)
    np.testing.assert_allclose(rot_moved, rot, atol=1e-5)
    np.testing.assert_allclose(t_moved, t, atol=1e-5)
    # the relative pose of view v is inv(P0) @ P_v
    expected = np.linalg.inv(poses[0]) @ poses
    np.testing.assert_allclose(rot[0], expected[:, :3, :3], atol=1e-5)
    np.testing.assert_allclose(t[0], expected[:, :3, 3], atol=1e-5)
    q_some, t_some = relative(poses, jnp.asarray([[True, False, True]]))
    np.testing.assert_array_equal(q_some[0, 1], [0, 0, 0, 1])
    np.testing.assert_array_equal(t_some[0, 1], 0)
    np.testing.assert_array_equal(q_some[0, 2], q[0, 2])
    q_none, _ = relative(poses, jnp.asarray([[False, True, True]]))  # view 0 has none: nothing is relative
    np.testing.assert_array_equal(q_none[0], np.tile([0, 0, 0, 1], (3, 1)))
