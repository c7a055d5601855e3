"""Camera geometry: pose encodings, extrinsics/intrinsics, rigid inverses, depth unprojection, focal fits.

Conventions: extrinsics are OpenCV camera-from-world `[..., 3, 4]` (x right, y down, z forward);
intrinsics `[..., 3, 3]` in pixels of the image the model saw; quaternions are scalar-last
`(x, y, z, w)` unless a function says otherwise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def quat_to_mat(quat: jax.Array) -> jax.Array:
    """Scalar-last quaternion `[..., 4]` -> rotation `[..., 3, 3]` (implicitly normalized)."""
    i, j, k, r = jnp.moveaxis(quat, -1, 0)
    two_s = 2.0 / jnp.sum(quat * quat, axis=-1)
    rows = (
        1 - two_s * (j * j + k * k),
        two_s * (i * j - k * r),
        two_s * (i * k + j * r),
        two_s * (i * j + k * r),
        1 - two_s * (i * i + k * k),
        two_s * (j * k - i * r),
        two_s * (i * k - j * r),
        two_s * (j * k + i * r),
        1 - two_s * (i * i + j * j),
    )
    return jnp.stack(rows, axis=-1).reshape(quat.shape[:-1] + (3, 3))


def pose_encoding_to_extri_intri(
    pose_encoding: jax.Array, image_size_hw: tuple[int, int]
) -> tuple[jax.Array, jax.Array]:
    """VGGT `absT_quaR_FoV` encoding `[..., 9]` -> (extrinsic `[..., 3, 4]`, intrinsic `[..., 3, 3]`).

    The encoding is `[tx, ty, tz, qx, qy, qz, qw, fov_h, fov_w]`; intrinsics put the principal
    point at the image centre and are float32 (or float64 when the encoding is float64).
    """
    height, width = image_size_hw
    translation = pose_encoding[..., :3]
    rotation = quat_to_mat(pose_encoding[..., 3:7])
    extrinsic = jnp.concatenate([rotation, translation[..., None]], axis=-1)
    dtype = jnp.promote_types(pose_encoding.dtype, jnp.float32)
    fov_h = pose_encoding[..., 7].astype(dtype)
    fov_w = pose_encoding[..., 8].astype(dtype)
    fy = (height / 2.0) / jnp.tan(fov_h / 2.0)
    fx = (width / 2.0) / jnp.tan(fov_w / 2.0)
    zeros = jnp.zeros_like(fx)
    ones = jnp.ones_like(fx)
    cx = jnp.full_like(fx, width / 2.0)
    cy = jnp.full_like(fx, height / 2.0)
    intrinsic = jnp.stack([fx, zeros, cx, zeros, fy, cy, zeros, zeros, ones], axis=-1)
    return extrinsic, intrinsic.reshape(fx.shape + (3, 3))


def mat_to_quat(matrix: jax.Array) -> jax.Array:
    """Rotation `[..., 3, 3]` -> scalar-last unit quaternion `[..., 4]` `(x, y, z, w)` with w >= 0.

    PyTorch3D's method, as upstream VGGT: the four candidates from the diagonal, the one with the
    largest denominator (best conditioned) is taken, then the sign is flipped where w < 0.
    """
    matrix = jnp.asarray(matrix)
    if matrix.shape[-2:] != (3, 3):
        raise ValueError(f"matrix: expected shape [..., 3, 3], got {matrix.shape}")
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = jnp.moveaxis(
        matrix.reshape(matrix.shape[:-2] + (9,)), -1, 0
    )
    squared = jnp.stack(
        [1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22], axis=-1
    )
    positive = squared > 0
    q_abs = jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)
    # Row r is the quaternion (r, i, j, k) times 4 * its r-th component; q_abs[r] = 2 |that component|.
    by_rijk = jnp.stack(
        [
            jnp.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], axis=-1),
            jnp.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], axis=-1),
            jnp.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], axis=-1),
            jnp.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], axis=-1),
        ],
        axis=-2,
    )
    candidates = by_rijk / (2.0 * jnp.maximum(q_abs[..., None], 0.1))
    best = jnp.argmax(q_abs, axis=-1)
    rijk = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    quat = jnp.concatenate([rijk[..., 1:], rijk[..., :1]], axis=-1)
    return jnp.where(quat[..., 3:4] < 0, -quat, quat)


def extri_intri_to_pose_encoding(
    extrinsic: jax.Array, intrinsic: jax.Array, image_size_hw: tuple[int, int]
) -> jax.Array:
    """(extrinsic `[..., 3, 4]`, intrinsic `[..., 3, 3]`) -> VGGT `absT_quaR_FoV` encoding `[..., 9]`.

    `[tx, ty, tz, qx, qy, qz, qw, fov_h, fov_w]` with `fov_h = 2 atan(H / 2 / fy)`,
    `fov_w = 2 atan(W / 2 / fx)`; the inverse of `pose_encoding_to_extri_intri` (principal point not
    encoded). float32, or float64 for float64 inputs.
    """
    height, width = image_size_hw
    dtype = jnp.promote_types(jnp.result_type(extrinsic, intrinsic), jnp.float32)
    extrinsic = jnp.asarray(extrinsic, dtype)
    intrinsic = jnp.asarray(intrinsic, dtype)
    quat = mat_to_quat(extrinsic[..., :3, :3])
    fov_h = 2.0 * jnp.arctan((height / 2.0) / intrinsic[..., 1, 1])
    fov_w = 2.0 * jnp.arctan((width / 2.0) / intrinsic[..., 0, 0])
    return jnp.concatenate([extrinsic[..., :3, 3], quat, fov_h[..., None], fov_w[..., None]], axis=-1)


def closed_form_inverse_se3(se3: jax.Array) -> jax.Array:
    """Inverse of rigid transforms `[..., 3, 4]` or `[..., 4, 4]` ([R | t] -> [R^T | -R^T t]).

    Turns camera-from-world into world-from-camera and back. The output has the input's trailing
    shape (upstream VGGT always returns 4x4; use `as_homogeneous` for that).
    """
    se3 = jnp.asarray(se3)
    if se3.shape[-2:] not in ((3, 4), (4, 4)):
        raise ValueError(f"se3: expected shape [..., 3, 4] or [..., 4, 4], got {se3.shape}")
    rotation_t = jnp.swapaxes(se3[..., :3, :3], -1, -2)
    translation = -jnp.einsum("...ij,...j->...i", rotation_t, se3[..., :3, 3])
    inverse = jnp.concatenate([rotation_t, translation[..., None]], axis=-1)
    return as_homogeneous(inverse) if se3.shape[-2] == 4 else inverse


def as_homogeneous(se3: jax.Array) -> jax.Array:
    """`[..., 3, 4]` -> `[..., 4, 4]` with bottom row (0, 0, 0, 1); `[..., 4, 4]` is returned as is."""
    se3 = jnp.asarray(se3)
    if se3.shape[-2:] == (4, 4):
        return se3
    if se3.shape[-2:] != (3, 4):
        raise ValueError(f"se3: expected shape [..., 3, 4] or [..., 4, 4], got {se3.shape}")
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], se3.dtype), se3.shape[:-2] + (1, 4))
    return jnp.concatenate([se3, bottom], axis=-2)


def c2w_to_w2c(camera_to_world: jax.Array) -> jax.Array:
    """Camera-to-world poses `[..., 4, 4]` or `[..., 3, 4]` -> OpenCV extrinsics (w2c) `[..., 3, 4]`."""
    return closed_form_inverse_se3(camera_to_world)[..., :3, :]


def w2c_to_c2w(world_to_camera: jax.Array) -> jax.Array:
    """Extrinsics (world-to-camera) `[..., 3, 4]` or `[..., 4, 4]` -> camera-to-world poses `[..., 4, 4]`."""
    return as_homogeneous(closed_form_inverse_se3(world_to_camera))


def depth_to_camera_points(depth: jax.Array, intrinsic: jax.Array) -> jax.Array:
    """Depth `[..., H, W]` + intrinsic `[..., 3, 3]` -> camera-frame points `[..., H, W, 3]`.

    As upstream VGGT: pixel (row v, col u) uses the integer coordinates u = 0..W-1, v = 0..H-1,
    `x = (u - cx) * d / fx`, `y = (v - cy) * d / fy`, `z = d`; skew is ignored (upstream asserts it
    is zero).
    """
    depth = jnp.asarray(depth)
    intrinsic = jnp.asarray(intrinsic)
    height, width = depth.shape[-2:]
    dtype = jnp.promote_types(jnp.result_type(depth, intrinsic), jnp.float32)
    fx = intrinsic[..., 0, 0, None, None].astype(dtype)
    fy = intrinsic[..., 1, 1, None, None].astype(dtype)
    cx = intrinsic[..., 0, 2, None, None].astype(dtype)
    cy = intrinsic[..., 1, 2, None, None].astype(dtype)
    u = jnp.arange(width, dtype=dtype)[None, :]
    v = jnp.arange(height, dtype=dtype)[:, None]
    depth = depth.astype(dtype)
    x = (u - cx) * depth / fx
    y = (v - cy) * depth / fy
    return jnp.stack([x, y, depth], axis=-1)


def depth_to_world_points(depth: jax.Array, extrinsic: jax.Array, intrinsic: jax.Array) -> jax.Array:
    """Unproject depth maps to world points, as upstream `unproject_depth_map_to_point_map`.

    depth: `[..., S, H, W]` or `[..., S, H, W, 1]`; extrinsic: `[..., S, 3, 4]` (or 4x4) OpenCV
    camera-from-world; intrinsic: `[..., S, 3, 3]`. Returns `[..., S, H, W, 3]`: camera points (see
    `depth_to_camera_points`) mapped by the inverse extrinsic. The leading axes of depth must be
    those of the extrinsic.
    """
    depth = jnp.asarray(depth)
    extrinsic = jnp.asarray(extrinsic)
    batch = extrinsic.shape[:-2]
    if depth.ndim == len(batch) + 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != len(batch) + 2 or depth.shape[: len(batch)] != batch:
        raise ValueError(
            f"depth: expected shape {batch} + (H, W) or {batch} + (H, W, 1) to match extrinsic "
            f"{extrinsic.shape}, got {depth.shape}"
        )
    if jnp.shape(intrinsic) != batch + (3, 3):
        raise ValueError(f"intrinsic: expected shape {batch + (3, 3)}, got {jnp.shape(intrinsic)}")
    camera_points = depth_to_camera_points(depth, intrinsic)
    camera_to_world = closed_form_inverse_se3(extrinsic[..., :3, :]).astype(camera_points.dtype)
    rotation = camera_to_world[..., None, None, :3, :3]
    translation = camera_to_world[..., None, None, :3, 3]
    return jnp.einsum("...ij,...j->...i", rotation, camera_points) + translation


def intrinsics_from_local_points(
    local_points: jax.Array,
    conf: jax.Array | None = None,
    fit_principal_point: bool = False,
) -> jax.Array:
    """Pinhole intrinsics `[..., 3, 3]` fitted to camera-frame point maps `[..., H, W, 3]` (π³).

    Method: weighted linear least squares per frame and axis on the pixel centres
    `px = u + 0.5`, `py = v + 0.5` (continuous convention, as VGGT's intrinsics and COLMAP) against
    `x/z`, `y/z`:
    - default: principal point fixed at the image centre `(W/2, H/2)`, then
      `fx = sum(w a (px - W/2)) / sum(w a^2)` with `a = x/z` (same for fy);
    - `fit_principal_point=True`: `px = fx a + cx` with both unknowns (ordinary line fit).
    Points with z <= 0 or non-finite coordinates are masked out. conf: optional non-negative weights
    `[..., H, W]` or `[..., H, W, 1]` (e.g. the sigmoid of π³'s logits; negatives count as 0). A frame
    with no usable point gets NaN focal lengths. Zero skew; float32 (float64 for float64 input).
    """
    local_points = jnp.asarray(local_points)
    if local_points.ndim < 3 or local_points.shape[-1] != 3:
        raise ValueError(f"local_points: expected shape [..., H, W, 3], got {local_points.shape}")
    height, width = local_points.shape[-3:-1]
    dtype = jnp.promote_types(local_points.dtype, jnp.float32)
    points = local_points.astype(dtype)
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    valid = (z > 0) & jnp.all(jnp.isfinite(points), axis=-1)
    weight = valid.astype(dtype)
    if conf is not None:
        conf = jnp.asarray(conf)
        if conf.shape == local_points.shape[:-1] + (1,):
            conf = conf[..., 0]
        if conf.shape != local_points.shape[:-1]:
            raise ValueError(
                f"conf: expected shape {local_points.shape[:-1]} (or with a trailing 1), got {conf.shape}"
            )
        conf = conf.astype(dtype)
        weight = weight * jnp.where(jnp.isfinite(conf), jnp.maximum(conf, 0.0), 0.0)
    safe_z = jnp.where(valid, z, 1.0)
    a_x = jnp.where(valid, x / safe_z, 0.0)
    a_y = jnp.where(valid, y / safe_z, 0.0)
    px = jnp.broadcast_to(jnp.arange(width, dtype=dtype) + 0.5, a_x.shape)
    py = jnp.broadcast_to((jnp.arange(height, dtype=dtype) + 0.5)[:, None], a_y.shape)

    def total(values: jax.Array) -> jax.Array:
        return jnp.sum(values, axis=(-2, -1))

    def safe_divide(numerator: jax.Array, denominator: jax.Array) -> jax.Array:
        ok = denominator > 0
        return jnp.where(ok, numerator / jnp.where(ok, denominator, 1.0), jnp.nan)

    if fit_principal_point:

        def line_fit(a: jax.Array, p: jax.Array) -> tuple[jax.Array, jax.Array]:
            w_sum = total(weight)
            mean_a = safe_divide(total(weight * a), w_sum)
            mean_p = safe_divide(total(weight * p), w_sum)
            da = a - mean_a[..., None, None]
            dp = p - mean_p[..., None, None]
            slope = safe_divide(total(weight * da * dp), total(weight * da * da))
            return slope, mean_p - slope * mean_a

        fx, cx = line_fit(a_x, px)
        fy, cy = line_fit(a_y, py)
    else:
        cx = jnp.full(weight.shape[:-2], width / 2.0, dtype)
        cy = jnp.full(weight.shape[:-2], height / 2.0, dtype)
        fx = safe_divide(total(weight * a_x * (px - width / 2.0)), total(weight * a_x * a_x))
        fy = safe_divide(total(weight * a_y * (py - height / 2.0)), total(weight * a_y * a_y))
    zeros = jnp.zeros_like(fx)
    ones = jnp.ones_like(fx)
    intrinsic = jnp.stack([fx, zeros, cx, zeros, fy, cy, zeros, zeros, ones], axis=-1)
    return intrinsic.reshape(fx.shape + (3, 3))
