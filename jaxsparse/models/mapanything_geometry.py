"""MapAnything's geometry inside the forward (jnp): quaternions and poses relative to view 0, upstream's
normalisation factors of the geometric inputs, rays <-> pinhole intrinsics, normals and the edge mask
of `infer`'s output masking, and the mapping of the raw outputs to `Reconstruction` fields.

Quaternions are scalar-last `(x, y, z, w)`, Hamilton products; poses camera-to-world, OpenCV axes.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxsparse import geometry

Array = jax.Array
IDENTITY_QUAT = (0.0, 0.0, 0.0, 1.0)
GEOMETRIC_INPUTS = (
    "intrinsics", "ray_directions", "depth_along_ray", "camera_pose_quats", "camera_pose_trans", "is_metric_scale",
)  # fmt: skip
PRESENCE = {"has_intrinsics": "intrinsics", "has_ray_directions": "ray_directions", "has_depth": "depth_along_ray",
            "has_pose": "camera_pose_quats"}  # per-view masks [B, V] and the input each belongs to
OUTPUT_FLAGS = ("apply_mask", "mask_edges")  # passed through to `to_reconstruction`


def quat_multiply(a: Array, b: Array) -> Array:
    """Hamilton product of scalar-last quaternions `[..., 4]`."""
    ax, ay, az, aw = jnp.moveaxis(a, -1, 0)
    bx, by, bz, bw = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_inverse(q: Array) -> Array:
    """Conjugate over squared norm, `[..., 4]` scalar-last."""
    conj = q * jnp.asarray([-1, -1, -1, 1], q.dtype)
    return conj / jnp.sum(q * q, axis=-1, keepdims=True)


def poses_relative_to_view0(quats: Array, trans: Array, has_pose: Array | None = None) -> tuple[Array, Array]:
    """Camera-to-world poses `[B, V, 4]` (x, y, z, w), `[B, V, 3]` -> the same poses in view 0's camera
    frame: `q0^-1 * q_v`, `R(q0)^T (t_v - t0)`; view 0 is exactly the identity (no sign standardisation).

    has_pose: bool `[B, V]`, which views have a pose (None: all). Views without one, and every view of a
    sample whose view 0 has none, get the identity and t = 0, as upstream's forward."""
    identity = jnp.asarray(IDENTITY_QUAT, quats.dtype)
    if has_pose is None:
        has_pose = jnp.ones(quats.shape[:2], bool)
    used = (has_pose & has_pose[:, :1])[..., None]
    quats = jnp.where(used, quats, identity)  # no 0 / 0 in the inverse of a view without a pose
    trans = jnp.where(used, trans, 0)
    inv0 = quat_inverse(quats[:, :1])
    rot0_inv = geometry.quat_to_mat(inv0)  # [B, 1, 3, 3]
    rel_q = quat_multiply(jnp.broadcast_to(inv0, quats.shape), quats)
    rel_t = jnp.einsum("bvij,bvj->bvi", rot0_inv, trans) - jnp.einsum("bvij,bvj->bvi", rot0_inv, trans[:, :1])
    is_ref = (jnp.arange(quats.shape[1]) == 0)[None, :, None]
    keep = used & ~is_ref
    return jnp.where(keep, rel_q, identity), jnp.where(keep, rel_t, 0)


def mean_positive_norm(values: Array, axis: tuple[int, ...]) -> Array:
    """Upstream's norm factor: sum of `values` over `axis` / (count of positive entries + 1e-8), >= 1e-8."""
    total = jnp.sum(values, axis=axis)
    count = jnp.sum((values > 0).astype(values.dtype), axis=axis)
    return jnp.maximum(total / (count + 1e-8), 1e-8)


def log_norm(x: Array) -> Array:
    """`x / max(|x|, 1e-8) * log1p(|x|)` over a trailing axis of size 1 (log1p(x) for x >= 0, 0 at 0)."""
    magnitude = jnp.abs(x)
    return x / jnp.maximum(magnitude, 1e-8) * jnp.log1p(magnitude)


def ray_directions_from_intrinsics(intrinsics: Array, image_hw: tuple[int, int]) -> Array:
    """Pinhole intrinsics `[..., 3, 3]` -> unit ray directions `[..., H, W, 3]` (camera frame, OpenCV),
    as upstream: pixel (row v, col u) at the integer coordinates u = 0..W-1, v = 0..H-1,
    `((u - cx) / fx, (v - cy) / fy, 1)` normalised; skew ignored."""
    height, width = image_hw
    intrinsics = jnp.asarray(intrinsics)
    dtype = jnp.promote_types(intrinsics.dtype, jnp.float32)
    k = intrinsics.astype(dtype)[..., None, None, :, :]
    v, u = jnp.meshgrid(jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype), indexing="ij")
    x = (u - k[..., 0, 2]) / k[..., 0, 0]
    y = (v - k[..., 1, 2]) / k[..., 1, 1]
    rays = jnp.stack([x, y, jnp.ones_like(x)], axis=-1)
    return rays / jnp.linalg.norm(rays, axis=-1, keepdims=True)


def intrinsics_from_ray_directions(rays: Array) -> Array:
    """Unit rays `[..., H, W, 3]` -> pinhole intrinsics `[..., 3, 3]` (integer pixel coordinates, as
    `ray_directions_from_intrinsics`), by upstream's least squares: on every `max(1, H // 50)`-th row
    and `max(1, W // 50)`-th column, fit `u = cx + fx * dx/dz` and `v = cy + fy * dy/dz` (normal
    equations). Upstream switches to a 5-ray formula above 1 megapixel; this always fits."""
    height, width = rays.shape[-3:-1]
    dtype = jnp.promote_types(rays.dtype, jnp.float32)
    rows = np.arange(0, height, max(1, height // 50))
    cols = np.arange(0, width, max(1, width // 50))
    sampled = rays[..., rows[:, None], cols[None, :], :].astype(dtype)
    ratio_x = (sampled[..., 0] / sampled[..., 2]).reshape(sampled.shape[:-3] + (-1,))
    ratio_y = (sampled[..., 1] / sampled[..., 2]).reshape(sampled.shape[:-3] + (-1,))
    grid_u = jnp.asarray(np.broadcast_to(cols[None, :], (len(rows), len(cols))).reshape(-1), dtype)
    grid_v = jnp.asarray(np.broadcast_to(rows[:, None], (len(rows), len(cols))).reshape(-1), dtype)

    def fit(ratio: Array, target: Array) -> tuple[Array, Array]:
        """least squares of target = c + f * ratio -> (c, f)."""
        n = ratio.shape[-1]
        sum_r, sum_rr = jnp.sum(ratio, -1), jnp.sum(ratio * ratio, -1)
        sum_t, sum_rt = jnp.sum(target), jnp.sum(ratio * target, -1)
        det = n * sum_rr - sum_r * sum_r
        return (sum_rr * sum_t - sum_r * sum_rt) / det, (n * sum_rt - sum_r * sum_t) / det

    cx, fx = fit(ratio_x, grid_u)
    cy, fy = fit(ratio_y, grid_v)
    zeros, ones = jnp.zeros_like(fx), jnp.ones_like(fx)
    matrix = jnp.stack([fx, zeros, cx, zeros, fy, cy, zeros, zeros, ones], axis=-1)
    return matrix.reshape(fx.shape + (3, 3))


def geometric_inputs(images_shape: tuple[int, ...], inputs: dict[str, Any], dtype: Any) -> dict[str, Array] | None:
    """The model's geometric inputs checked (trace time: names, shapes) -> every input with its per-view
    mask `[B, V]` (absent inputs zeros / False), in `dtype`; None when none is given (images only).

    A view's camera input is its `ray_directions` where `has_ray_directions`, else the rays of its
    `intrinsics` where `has_intrinsics`."""
    b, v, h, w, _ = images_shape
    shapes = {
        "intrinsics": (b, v, 3, 3),
        "ray_directions": (b, v, h, w, 3),
        "depth_along_ray": (b, v, h, w),
        "camera_pose_quats": (b, v, 4),
        "camera_pose_trans": (b, v, 3),
        "is_metric_scale": (b, v),
        **{mask: (b, v) for mask in PRESENCE},
    }
    unknown = sorted(set(inputs) - set(shapes))
    if unknown:
        raise ValueError(f"inputs: unknown input(s) {unknown}; expected any of "
                         f"{GEOMETRIC_INPUTS + tuple(PRESENCE) + OUTPUT_FLAGS}")
    for key, value in inputs.items():
        if tuple(jnp.shape(value)) != shapes[key]:
            raise ValueError(f"{key}: expected shape {shapes[key]}, got {tuple(jnp.shape(value))}")
    for mask, key in PRESENCE.items():
        if mask in inputs and key not in inputs:
            raise ValueError(f"{mask}: says which views have {key}, but no {key} is given")
    if ("camera_pose_quats" in inputs) != ("camera_pose_trans" in inputs):
        raise ValueError("camera_pose_quats / camera_pose_trans: give both or neither")
    if {"intrinsics", "ray_directions"} <= set(inputs) and not {"has_intrinsics", "has_ray_directions"} <= set(inputs):
        raise ValueError("intrinsics / ray_directions: both given for every view; pass has_intrinsics and "
                         "has_ray_directions to say which views have which (rays win where both)")
    if not set(inputs) & (set(GEOMETRIC_INPUTS) - {"is_metric_scale"}):
        if "is_metric_scale" in inputs:
            raise ValueError("is_metric_scale: says whether depth and pose translations are metric; neither is given")
        return None

    def has(mask: str) -> Array:
        if mask in inputs:
            return jnp.asarray(inputs[mask]).astype(bool)
        return jnp.full((b, v), PRESENCE[mask] in inputs)

    def value(key: str) -> Array:
        return jnp.asarray(inputs[key]).astype(dtype) if key in inputs else jnp.zeros(shapes[key], dtype)

    has_k, has_rays = has("has_intrinsics"), has("has_ray_directions")
    rays = jnp.zeros(shapes["ray_directions"], dtype)
    if "intrinsics" in inputs:
        rays = jnp.where(has_k[..., None, None, None],
                         ray_directions_from_intrinsics(value("intrinsics"), (h, w)).astype(dtype), 0)
    rays = jnp.where(has_rays[..., None, None, None], value("ray_directions"), rays)
    metric = has("is_metric_scale") if "is_metric_scale" in inputs else jnp.ones((b, v), bool)
    return {
        "rays": rays, "has_camera": has_k | has_rays,
        "depth": value("depth_along_ray"), "has_depth": has("has_depth"),
        "quats": value("camera_pose_quats"), "trans": value("camera_pose_trans"), "has_pose": has("has_pose"),
        "metric": metric, "intrinsics": inputs.get("intrinsics"), "has_intrinsics": has_k,
    }


def fusion_inputs(geo: dict[str, Array]) -> dict[str, Array]:
    """`geometric_inputs` -> what each view's encoders read, rows `[B*V, ...]`, as upstream's forward:
    rays; depth `log1p(d / nf)` with nf its mean valid depth per view, and `log(nf)`; the pose relative to
    view 0 (identity for a view without one), the translation over its mean non-zero norm across the
    views of a sample and that norm's log; the masks (the metric flag of each view)."""
    b, v = geo["has_camera"].shape
    rel_q, rel_t = poses_relative_to_view0(geo["quats"], geo["trans"], geo["has_pose"])
    trans_norm = mean_positive_norm(jnp.linalg.norm(rel_t, axis=-1), axis=(1,))  # [B], across views
    depth_norm = mean_positive_norm(geo["depth"], axis=(2, 3))  # [B, V], per view
    per_view = {
        "rays": geo["rays"], "has_camera": geo["has_camera"],
        "depth": log_norm((geo["depth"] / depth_norm[..., None, None])[..., None]),
        "depth_scale": jnp.log(depth_norm + 1e-8)[..., None], "has_depth": geo["has_depth"],
        "rot": rel_q, "trans": rel_t / trans_norm[:, None, None],
        "trans_scale": jnp.broadcast_to(jnp.log(trans_norm + 1e-8)[:, None, None], (b, v, 1)),
        "has_pose": geo["has_pose"] & geo["has_pose"][:, :1], "metric": geo["metric"],
    }
    return {key: x.reshape((b * v,) + x.shape[2:]) for key, x in per_view.items()}


def _max_pool3(x: Array, fill: float) -> Array:
    """3x3 max filter over the last two axes, stride 1, padded with `fill`."""
    pad = [(0, 0)] * (x.ndim - 2) + [(1, 1), (1, 1)]
    return jax.lax.reduce_window(jnp.pad(x, pad, constant_values=fill), -jnp.inf, jax.lax.max,
                                 (1,) * (x.ndim - 2) + (3, 3), (1,) * x.ndim, "VALID")  # fmt: skip


def points_to_normals(points: Array, mask: Array) -> tuple[Array, Array]:
    """Point maps `[..., H, W, 3]`, valid mask `[..., H, W]` -> (unit normals, normal mask), as upstream's
    `points_to_normals`: the four cross products of the neighbour differences (zero-padded), each
    kept where both neighbours and the centre are valid, summed and normalised."""
    lead = points.ndim - 3
    pts = jnp.pad(points, [(0, 0)] * lead + [(1, 1), (1, 1), (0, 0)])
    valid_pad = jnp.pad(mask, [(0, 0)] * lead + [(1, 1), (1, 1)])
    centre = pts[..., 1:-1, 1:-1, :]
    up, left = pts[..., :-2, 1:-1, :] - centre, pts[..., 1:-1, :-2, :] - centre
    down, right = pts[..., 2:, 1:-1, :] - centre, pts[..., 1:-1, 2:, :] - centre
    normals = jnp.stack([jnp.cross(up, left), jnp.cross(left, down), jnp.cross(down, right), jnp.cross(right, up)])
    normals = normals / (jnp.linalg.norm(normals, axis=-1, keepdims=True) + 1e-12)
    m_up, m_left = valid_pad[..., :-2, 1:-1], valid_pad[..., 1:-1, :-2]
    m_down, m_right = valid_pad[..., 2:, 1:-1], valid_pad[..., 1:-1, 2:]
    valid = jnp.stack([m_up & m_left, m_left & m_down, m_down & m_right, m_right & m_up]) & mask[None]
    normal = jnp.sum(normals * valid[..., None], axis=0)
    normal = normal / (jnp.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12)
    normal_mask = jnp.any(valid, axis=0)
    return jnp.where(normal_mask[..., None], normal, 0), normal_mask


def edge_mask(points: Array, depth: Array, mask: Array, normal_tol_deg: float = 5.0, depth_rtol: float = 0.03) -> Array:
    """Upstream `infer`'s edge filter: True where a pixel is *not* both a depth edge (3x3 range of valid
    depths / depth > rtol) and a normal edge (largest angle to a valid 3x3 neighbour normal, max-filtered,
    > tol). points `[..., H, W, 3]`, depth `[..., H, W]` (z), mask `[..., H, W]` bool."""
    depth_range = _max_pool3(jnp.where(mask, depth, -jnp.inf), -jnp.inf) + _max_pool3(
        jnp.where(mask, -depth, -jnp.inf), -jnp.inf
    )
    depth_edges = depth_range / depth > depth_rtol
    normals, normal_mask = points_to_normals(points, mask)
    normals = normals / (jnp.linalg.norm(normals, axis=-1, keepdims=True) + 1e-12)
    lead = normals.ndim - 3
    padded = jnp.pad(normals, [(0, 0)] * lead + [(1, 1), (1, 1), (0, 0)], mode="edge")
    mask_padded = jnp.pad(normal_mask, [(0, 0)] * lead + [(1, 1), (1, 1)], mode="edge")
    height, width = normals.shape[-3:-1]
    angles = []
    for dy in range(3):
        for dx in range(3):
            neighbour = padded[..., dy : dy + height, dx : dx + width, :]
            # clipped: a rounded dot product of two unit normals above 1 would be NaN (upstream's
            # numpy float32 code lets such NaNs hide edges)
            angle = jnp.arccos(jnp.clip(jnp.sum(normals * neighbour, axis=-1), -1, 1))
            angles.append(jnp.where(mask_padded[..., dy : dy + height, dx : dx + width], angle, 0))
    angle = _max_pool3(jnp.max(jnp.stack(angles), axis=0), -jnp.inf)
    normal_edges = angle > np.deg2rad(normal_tol_deg)
    return ~(depth_edges & normal_edges)


def standard_outputs(outputs: dict[str, Any], image_hw: tuple[int, int]) -> dict[str, Any]:
    """MapAnything outputs -> the model-independent fields of a `Reconstruction` (`[B, S, ...]`).

    As upstream `infer`'s postprocessing: with `apply_mask` (outputs' flag, default True), the mask =
    non-ambiguous mask and, with `mask_edges` (default True), not (depth edge and normal edge)
    (`edge_mask`); it zeroes `world_points` (pts3d), the depth (z of pts3d_cam) and `extras`
    `pts3d_cam` / `depth_along_ray`. `world_points_conf` and `depth_conf` are `conf` (1 + exp, >= 1).
    `extrinsic [B, S, 3, 4]` OpenCV world-to-camera from the predicted camera-to-world (quaternion,
    translation) in view 0's frame; `intrinsic`: a view's given intrinsics (`input_intrinsics` where
    `has_input_intrinsics`), else recovered from the predicted rays (`intrinsics_from_ray_directions`);
    `depth_points` = depth unprojected with these cameras. `extras`: `metric_scaling_factor [B]`,
    `non_ambiguous_mask`, `non_ambiguous_mask_logits`, `mask` (the mask applied; all True without
    `apply_mask`), `pts3d_cam`, `depth_along_ray`, `ray_directions`, `camera_poses` (c2w, 4x4)."""
    rays = outputs["ray_directions"]
    if tuple(rays.shape[2:4]) != tuple(image_hw):
        raise ValueError(f"image_hw: expected {tuple(rays.shape[2:4])} (the ray maps), got {image_hw}")
    pts3d, pts3d_cam = outputs["pts3d"], outputs["pts3d_cam"]
    depth = pts3d_cam[..., 2]
    apply_mask = outputs.get("apply_mask", jnp.asarray(True))
    mask_edges = outputs.get("mask_edges", jnp.asarray(True))
    ambiguity = outputs["non_ambiguous_mask"]
    edges = jnp.where(mask_edges, edge_mask(pts3d, depth, ambiguity), True)
    mask = jnp.where(apply_mask, ambiguity & edges, True)
    keep = mask.astype(depth.dtype)
    camera_to_world = geometry.as_homogeneous(
        jnp.concatenate([geometry.quat_to_mat(outputs["cam_quats"]), outputs["cam_trans"][..., None]], axis=-1)
    )
    extrinsic = geometry.c2w_to_w2c(camera_to_world)
    intrinsic = intrinsics_from_ray_directions(rays)
    if "input_intrinsics" in outputs:
        given = outputs.get("has_input_intrinsics", jnp.ones(intrinsic.shape[:2], bool))
        intrinsic = jnp.where(given[..., None, None], outputs["input_intrinsics"].astype(intrinsic.dtype), intrinsic)
    conf = outputs["conf"]
    return {
        "world_points": pts3d * keep[..., None],
        "world_points_conf": conf,
        "depth": depth * keep,
        "depth_conf": conf,
        "depth_points": geometry.depth_to_world_points(depth * keep, extrinsic, intrinsic),
        "extrinsic": extrinsic,
        "intrinsic": intrinsic,
        "extras": {
            "metric_scaling_factor": outputs["metric_scaling_factor"][:, 0, 0],
            "non_ambiguous_mask": outputs["non_ambiguous_mask"],
            "non_ambiguous_mask_logits": outputs["non_ambiguous_mask_logits"],
            "mask": mask,
            "pts3d_cam": pts3d_cam * keep[..., None],
            "depth_along_ray": outputs["depth_along_ray"][..., 0] * keep,
            "ray_directions": rays,
            "camera_poses": camera_to_world,
        },
    }
