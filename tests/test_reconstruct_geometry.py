"""Geometry for `reconstruct`: quaternions, pose encodings, SE(3) inverses, unprojection, focal fits."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsparse.geometry import (
    as_homogeneous,
    c2w_to_w2c,
    closed_form_inverse_se3,
    depth_to_world_points,
    extri_intri_to_pose_encoding,
    intrinsics_from_local_points,
    mat_to_quat,
    pose_encoding_to_extri_intri,
    quat_to_mat,
    w2c_to_c2w,
)


def _random_quaternions(count: int, seed: int = 0) -> np.ndarray:
    quats = np.random.default_rng(seed).normal(size=(count, 4))
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    # Hard cases: identity, 180-degree turns about each axis (w = 0), near-180, negative w.
    special = np.array(
        [[0, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0.6, 0.8, 0, 0], [0.01, 0.7, 0.714, 1e-4],
         [0.3, -0.2, 0.1, -0.927]]
    )
    special /= np.linalg.norm(special, axis=-1, keepdims=True)
    return np.concatenate([quats, special]).astype(np.float32)


def _random_extrinsics(count: int, seed: int = 1) -> np.ndarray:
    rotation = np.asarray(quat_to_mat(jnp.asarray(_random_quaternions(count, seed)[:count])))
    translation = np.random.default_rng(seed).normal(size=(count, 3, 1)).astype(np.float32)
    return np.concatenate([rotation, translation], axis=-1)


def test_reconstruct_geometry_mat_to_quat_inverts_quat_to_mat():
    quats = _random_quaternions(500)
    recovered = np.asarray(jax.jit(mat_to_quat)(quat_to_mat(jnp.asarray(quats))))
    assert np.all(recovered[:, 3] >= 0)  # standardised: w >= 0
    np.testing.assert_allclose(np.linalg.norm(recovered, axis=-1), 1.0, atol=1e-6)
    # equal up to the sign of the whole quaternion
    sign = np.where(np.sum(recovered * quats, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(recovered, sign * quats, atol=2e-6)
    # and the rotation is reproduced
    np.testing.assert_allclose(quat_to_mat(jnp.asarray(recovered)), quat_to_mat(jnp.asarray(quats)), atol=2e-6)


def test_reconstruct_geometry_mat_to_quat_known_values_and_batch_shape():
    rotation_z_90 = jnp.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(mat_to_quat(rotation_z_90), [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-7)
    np.testing.assert_allclose(mat_to_quat(jnp.eye(3)), [0, 0, 0, 1])
    assert mat_to_quat(jnp.zeros((2, 5, 3, 3)) + jnp.eye(3)).shape == (2, 5, 4)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, 3\]"):
        mat_to_quat(jnp.zeros((3, 4)))


def test_reconstruct_geometry_pose_encoding_round_trip():
    height, width = 294, 518
    extrinsics = _random_extrinsics(6).reshape(2, 3, 3, 4)
    fov = np.random.default_rng(2).uniform(0.6, 1.6, size=(2, 3, 2)).astype(np.float32)
    focal_y = (height / 2) / np.tan(fov[..., 0] / 2)
    focal_x = (width / 2) / np.tan(fov[..., 1] / 2)
    intrinsics = np.zeros((2, 3, 3, 3), np.float32)
    intrinsics[..., 0, 0], intrinsics[..., 1, 1] = focal_x, focal_y
    intrinsics[..., 0, 2], intrinsics[..., 1, 2], intrinsics[..., 2, 2] = width / 2, height / 2, 1.0
    encode = jax.jit(extri_intri_to_pose_encoding, static_argnums=2)
    encoding = encode(jnp.asarray(extrinsics), jnp.asarray(intrinsics), (height, width))
    assert encoding.shape == (2, 3, 9) and encoding.dtype == jnp.float32
    np.testing.assert_allclose(encoding[..., 7], fov[..., 0], rtol=1e-6)
    np.testing.assert_allclose(encoding[..., 8], fov[..., 1], rtol=1e-6)
    np.testing.assert_allclose(encoding[..., :3], extrinsics[..., 3], rtol=1e-6)
    extrinsic_back, intrinsic_back = pose_encoding_to_extri_intri(encoding, (height, width))
    np.testing.assert_allclose(extrinsic_back, extrinsics, atol=3e-6)
    np.testing.assert_allclose(intrinsic_back, intrinsics, rtol=2e-6)
    again = extri_intri_to_pose_encoding(extrinsic_back, intrinsic_back, (height, width))
    np.testing.assert_allclose(again, encoding, atol=3e-6)


@pytest.mark.parametrize("rows", [3, 4])
def test_reconstruct_geometry_closed_form_inverse_se3(rows):
    extrinsics = _random_extrinsics(8).reshape(2, 4, 3, 4)
    se3 = np.asarray(as_homogeneous(jnp.asarray(extrinsics)))[..., :rows, :]
    inverse = np.asarray(jax.jit(closed_form_inverse_se3)(jnp.asarray(se3)))
    assert inverse.shape == se3.shape
    product = np.asarray(as_homogeneous(jnp.asarray(inverse))) @ np.asarray(as_homogeneous(jnp.asarray(se3)))
    np.testing.assert_allclose(product, np.broadcast_to(np.eye(4), product.shape), atol=3e-6)
    np.testing.assert_allclose(closed_form_inverse_se3(jnp.asarray(inverse)), se3, atol=3e-6)
    with pytest.raises(ValueError, match="3, 4"):
        closed_form_inverse_se3(jnp.zeros((3, 3)))


def test_reconstruct_geometry_c2w_w2c_conversions():
    world_to_camera = _random_extrinsics(5)
    camera_to_world = np.asarray(w2c_to_c2w(jnp.asarray(world_to_camera)))
    assert camera_to_world.shape == (5, 4, 4)
    np.testing.assert_array_equal(camera_to_world[:, 3], np.broadcast_to([0, 0, 0, 1], (5, 4)))
    # The camera centre is where the world-to-camera map sends to the origin.
    centres = camera_to_world[:, :3, 3]
    np.testing.assert_allclose(
        np.einsum("sij,sj->si", world_to_camera[:, :, :3], centres) + world_to_camera[:, :, 3], 0.0, atol=3e-6
    )
    back = np.asarray(c2w_to_w2c(jnp.asarray(camera_to_world)))
    assert back.shape == (5, 3, 4)
    np.testing.assert_allclose(back, world_to_camera, atol=3e-6)


def _plane_scene(frames: int, height: int, width: int):
    """Cameras looking at the plane z = 0 from above; analytic depth of every integer pixel (u, v)."""
    rng = np.random.default_rng(3)
    extrinsics, intrinsics, depths = [], [], []
    for _ in range(frames):
        angle_x, angle_y = rng.uniform(-0.3, 0.3, size=2)
        tilt_x = np.array([[1, 0, 0], [0, np.cos(angle_x), -np.sin(angle_x)], [0, np.sin(angle_x), np.cos(angle_x)]])
        tilt_y = np.array([[np.cos(angle_y), 0, np.sin(angle_y)], [0, 1, 0], [-np.sin(angle_y), 0, np.cos(angle_y)]])
        look_down = np.diag([1.0, -1.0, -1.0])  # camera z axis = world -z
        camera_to_world_rotation = look_down @ tilt_x @ tilt_y
        centre = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(2, 4)])
        rotation = camera_to_world_rotation.T
        extrinsics.append(np.concatenate([rotation, (-rotation @ centre)[:, None]], axis=1))
        fx, fy = rng.uniform(40, 80, size=2)
        cx, cy = width / 2 + rng.uniform(-3, 3), height / 2 + rng.uniform(-3, 3)
        k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        intrinsics.append(k)
        u, v = np.meshgrid(np.arange(width), np.arange(height))
        rays_camera = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, dtype=float)], axis=-1)
        rays_world = rays_camera @ camera_to_world_rotation.T
        depths.append(-centre[2] / rays_world[..., 2])  # z_cam = 1 along these rays, so t is the depth
    return np.stack(extrinsics), np.stack(intrinsics), np.stack(depths)


def test_reconstruct_geometry_depth_unprojection_matches_analytic_points():
    height, width = 12, 16
    extrinsics, intrinsics, depth = _plane_scene(3, height, width)
    points = np.asarray(
        jax.jit(depth_to_world_points)(jnp.asarray(depth[..., None]), jnp.asarray(extrinsics), jnp.asarray(intrinsics))
    )
    assert points.shape == (3, height, width, 3)
    np.testing.assert_allclose(points[..., 2], 0.0, atol=2e-5)  # on the plane z = 0
    # Projecting the world points back lands on the integer pixel grid with the given depth.
    camera = np.einsum("sij,shwj->shwi", extrinsics[:, :, :3], points) + extrinsics[:, None, None, :, 3]
    np.testing.assert_allclose(camera[..., 2], depth, rtol=2e-6)
    pixels = np.einsum("sij,shwj->shwi", intrinsics, camera / camera[..., 2:])
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    np.testing.assert_allclose(pixels[..., 0], np.broadcast_to(u, pixels.shape[:3]), atol=2e-4)
    np.testing.assert_allclose(pixels[..., 1], np.broadcast_to(v, pixels.shape[:3]), atol=2e-4)
    # [S, H, W] depth and a leading batch axis give the same points.
    flat = depth_to_world_points(jnp.asarray(depth), jnp.asarray(extrinsics), jnp.asarray(intrinsics))
    np.testing.assert_allclose(flat, points, atol=1e-6)
    batched = depth_to_world_points(
        jnp.asarray(depth[None, ..., None]), jnp.asarray(extrinsics[None]), jnp.asarray(intrinsics[None])
    )
    np.testing.assert_allclose(batched[0], points, atol=1e-6)
    with pytest.raises(ValueError, match="depth"):
        depth_to_world_points(jnp.asarray(depth[:2]), jnp.asarray(extrinsics), jnp.asarray(intrinsics))


def _local_points(height: int, width: int, k: np.ndarray, seed: int) -> np.ndarray:
    """Camera-frame points of pixel centres (u + 0.5, v + 0.5) at random depths."""
    depth = np.random.default_rng(seed).uniform(0.5, 5.0, size=(height, width))
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    x = (u - k[0, 2]) / k[0, 0] * depth
    y = (v - k[1, 2]) / k[1, 1] * depth
    return np.stack([x, y, depth], axis=-1)


def test_reconstruct_geometry_intrinsics_recovered_from_local_points():
    height, width = 14, 28
    truths = [np.array([[30.0 + 10 * i, 0, width / 2], [0, 35.0 + 5 * i, height / 2], [0, 0, 1]]) for i in range(3)]
    local = np.stack([_local_points(height, width, k, seed) for seed, k in enumerate(truths)]).astype(np.float32)
    # Invalid points that must be ignored: behind the camera, at z = 0, NaN.
    corrupted = local.copy()
    corrupted[0, 0, 0] = [5.0, 5.0, -1.0]
    corrupted[1, 2, 3] = [1.0, 1.0, 0.0]
    corrupted[2, 4, 5] = [np.nan, 0.0, 1.0]
    fit = jax.jit(intrinsics_from_local_points)
    estimated = np.asarray(fit(jnp.asarray(corrupted)))
    assert estimated.shape == (3, 3, 3) and estimated.dtype == np.float32
    np.testing.assert_allclose(estimated, np.stack(truths), rtol=2e-5, atol=1e-5)
    # Zero weights remove outliers; conf with a trailing axis of 1 works.
    outliers = local.copy()
    outliers[:, :3] *= np.array([2.0, 0.5, 1.0], np.float32)
    conf = np.ones((3, height, width, 1), np.float32)
    conf[:, :3] = 0.0
    weighted = np.asarray(intrinsics_from_local_points(jnp.asarray(outliers), jnp.asarray(conf)))
    np.testing.assert_allclose(weighted, np.stack(truths), rtol=2e-5, atol=1e-5)
    unweighted = np.asarray(intrinsics_from_local_points(jnp.asarray(outliers)))
    assert np.abs(unweighted[:, 0, 0] - weighted[:, 0, 0]).max() > 0.5  # the weights mattered


def test_reconstruct_geometry_intrinsics_with_free_principal_point():
    height, width = 20, 30
    truth = np.array([[42.0, 0, 13.2], [0, 47.0, 11.7], [0, 0, 1]])
    local = _local_points(height, width, truth, seed=7)[None].astype(np.float32)
    free = np.asarray(jax.jit(intrinsics_from_local_points, static_argnames="fit_principal_point")(
        jnp.asarray(local), fit_principal_point=True
    ))
    np.testing.assert_allclose(free[0], truth, rtol=5e-5, atol=5e-4)
    centred = np.asarray(intrinsics_from_local_points(jnp.asarray(local)))
    np.testing.assert_allclose(centred[0, :2, 2], [width / 2, height / 2])
    assert not np.allclose(centred[0, 0, 0], truth[0, 0], rtol=1e-3)  # the fixed centre is wrong here


def test_reconstruct_geometry_intrinsics_without_valid_points_are_nan():
    local = np.zeros((2, 4, 4, 3), np.float32)
    local[..., 2] = -1.0  # all behind the camera
    local[1] = _local_points(4, 4, np.array([[5.0, 0, 2], [0, 5.0, 2], [0, 0, 1]]), seed=1)
    estimated = np.asarray(intrinsics_from_local_points(jnp.asarray(local)))
    assert np.isnan(estimated[0, 0, 0]) and np.isnan(estimated[0, 1, 1])
    np.testing.assert_allclose(estimated[1, 0, 0], 5.0, rtol=1e-5)
