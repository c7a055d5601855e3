"""MapAnything's heads (Flax NNX): the DPT feature head (encoder features, two normed transformer
intermediates and the final output -> one map at 8x the patch grid) and its regressor (rays, depth,
confidence, mask logit at the image size), the pose head (translation, unit quaternion per view) and the
scale head on the scale token, and their composition into upstream's outputs.

Activations are channels-last: maps `[N, h, w, C]` with N = B * V views.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxsparse import geometry
from jaxsparse.layers import linear
from jaxsparse.models.dpt import PatchUpsample, conv

if TYPE_CHECKING:
    from jaxsparse.models.mapanything import HeadConfig

Array = jax.Array


def _align_corners_matrix(size_in: int, size_out: int, dtype: Any) -> np.ndarray:
    """`[size_out, size_in]` bilinear weights of PyTorch's align_corners=True, source coordinates
    computed in `dtype` (float32 for float32, float64 for float64, as upstream)."""
    dtype = np.dtype(dtype)
    scale = dtype.type(size_in - 1) / dtype.type(size_out - 1) if size_out > 1 else dtype.type(0)
    real = (scale * np.arange(size_out, dtype=dtype)).astype(dtype)
    i0 = np.minimum(real.astype(np.int64), size_in - 1)
    lam = np.clip(real - i0.astype(dtype), 0, 1).astype(np.float64)
    i1 = np.where(i0 < size_in - 1, i0 + 1, i0)
    matrix = np.zeros((size_out, size_in))
    np.add.at(matrix, (np.arange(size_out), i0), 1 - lam)
    np.add.at(matrix, (np.arange(size_out), i1), lam)
    return matrix


def resize_align_corners(x: Array, size: tuple[int, int]) -> Array:
    """x `[N, H, W, C]` -> `[N, h, w, C]`, bilinear with align_corners=True (separable matrices)."""
    dtype = np.float64 if x.dtype == jnp.float64 else np.float32
    rows = jnp.asarray(_align_corners_matrix(x.shape[1], size[0], dtype), x.dtype)
    cols = jnp.asarray(_align_corners_matrix(x.shape[2], size[1], dtype), x.dtype)
    return jnp.einsum("yh,xw,nhwc->nyxc", rows, cols, x, precision=jax.lax.Precision.HIGHEST)


class ResidualConvUnit(nnx.Module):
    """`conv2(relu(conv1(relu(x)))) + x` (upstream's ReLU is not in-place: the skip carries x)."""

    def __init__(self, features: int, *, dtype: Any, rngs: nnx.Rngs):
        self.conv1 = conv(features, features, 3, dtype=dtype, rngs=rngs)
        self.conv2 = conv(features, features, 3, dtype=dtype, rngs=rngs)

    def __call__(self, x: Array) -> Array:
        return self.conv2(jax.nn.relu(self.conv1(jax.nn.relu(x)))) + x


class FusionBlock(nnx.Module):
    """`out_conv(up2(rcu2(x + rcu1(skip))))`, up2 = bilinear x2 with align_corners=True."""

    def __init__(self, features: int, has_skip: bool, *, dtype: Any, rngs: nnx.Rngs):
        self.rcu1 = ResidualConvUnit(features, dtype=dtype, rngs=rngs) if has_skip else None
        self.rcu2 = ResidualConvUnit(features, dtype=dtype, rngs=rngs)
        self.out_conv = conv(features, features, 1, dtype=dtype, rngs=rngs)

    def __call__(self, x: Array, skip: Array | None = None) -> Array:
        if skip is not None:
            x = x + self.rcu1(skip)
        x = self.rcu2(x)
        return self.out_conv(resize_align_corners(x, (2 * x.shape[1], 2 * x.shape[2])))


class DPTFeature(nnx.Module):
    """Four feature maps `[N, h, w, dim_i]` -> fused map `[N, 8h, 8w, feature_dim]`."""

    def __init__(self, cfg: HeadConfig, in_dims: tuple[int, ...], *, dtype: Any, rngs: nnx.Rngs):
        ld, f = cfg.layer_dims, cfg.feature_dim
        self.projects = nnx.List([conv(c, d, 1, dtype=dtype, rngs=rngs) for c, d in zip(in_dims, ld, strict=True)])
        self.upsample4 = PatchUpsample(ld[0], ld[0], 4, dtype=dtype, rngs=rngs)
        self.upsample2 = PatchUpsample(ld[1], ld[1], 2, dtype=dtype, rngs=rngs)
        self.downsample2 = conv(ld[3], ld[3], 3, stride=2, dtype=dtype, rngs=rngs)
        self.layer_rn = nnx.List([conv(d, f, 3, bias=False, dtype=dtype, rngs=rngs) for d in ld])
        self.refinenets = nnx.List([FusionBlock(f, i < 3, dtype=dtype, rngs=rngs) for i in range(4)])

    def __call__(self, maps: list[Array]) -> Array:
        resample = (self.upsample4, self.upsample2, None, self.downsample2)
        levels = []
        for project, resize, rn, x in zip(self.projects, resample, self.layer_rn, maps, strict=True):
            x = project(x)
            levels.append(rn(x if resize is None else resize(x)))
        l1, l2, l3, l4 = levels
        r1, r2, r3, r4 = self.refinenets
        out = r4(l4)[:, : l3.shape[1], : l3.shape[2]]  # cropped, not resized, for odd grids
        out = r3(out, l3)
        out = r2(out, l2)
        return r1(out, l1)


class DPTRegressor(nnx.Module):
    """conv3x3 -> bilinear (align_corners) to the image size -> conv3x3, ReLU, conv1x1 to 6 channels."""

    def __init__(self, features: int, out_dim: int, *, dtype: Any, rngs: nnx.Rngs):
        self.conv1 = conv(features, features // 2, 3, dtype=dtype, rngs=rngs)
        self.conv2a = conv(features // 2, features // 2, 3, dtype=dtype, rngs=rngs)
        self.conv2b = conv(features // 2, out_dim, 1, dtype=dtype, rngs=rngs)

    def __call__(self, x: Array, image_hw: tuple[int, int]) -> Array:
        x = resize_align_corners(self.conv1(x), image_hw)
        return self.conv2b(jax.nn.relu(self.conv2a(x)))


class ResConv1x1(nnx.Module):
    """Upstream `ResConvBlock` of 1x1 convs: `x + relu(c3(relu(c2(relu(c1(x))))))`."""

    def __init__(self, dim: int, *, dtype: Any, rngs: nnx.Rngs):
        self.res_conv1 = conv(dim, dim, 1, dtype=dtype, rngs=rngs)
        self.res_conv2 = conv(dim, dim, 1, dtype=dtype, rngs=rngs)
        self.res_conv3 = conv(dim, dim, 1, dtype=dtype, rngs=rngs)

    def __call__(self, x: Array) -> Array:
        h = jax.nn.relu(self.res_conv1(x))
        h = jax.nn.relu(self.res_conv2(h))
        return x + jax.nn.relu(self.res_conv3(h))


class PoseHead(nnx.Module):
    """Patch features `[N, h, w, D]` -> translation `[N, 3]`, unit quaternion `[N, 4]` (camera-to-world)."""

    def __init__(self, dim: int, patch_size: int, blocks: int, *, dtype: Any, rngs: nnx.Rngs):
        width = 4 * patch_size**2
        self.proj = conv(dim, width, 1, dtype=dtype, rngs=rngs)
        self.res_conv = nnx.List([ResConv1x1(width, dtype=dtype, rngs=rngs) for _ in range(blocks)])
        self.more_mlps = nnx.List([linear(width, width, dtype=dtype, rngs=rngs) for _ in range(2)])
        self.fc_t = linear(width, 3, dtype=dtype, rngs=rngs)
        self.fc_rot = linear(width, 4, dtype=dtype, rngs=rngs)

    def __call__(self, x: Array) -> tuple[Array, Array]:
        x = self.proj(x)
        for block in self.res_conv:
            x = block(x)
        feat = jnp.mean(x, axis=(1, 2))
        for layer in self.more_mlps:
            feat = jax.nn.relu(layer(feat))
        quat = self.fc_rot(feat)
        quat = quat / jnp.maximum(jnp.linalg.norm(quat, axis=-1, keepdims=True), 1e-8)
        return self.fc_t(feat), quat


class ScaleHead(nnx.Module):
    """Scale token `[B, D]` -> metric scale `[B]`: Linear, 2 x (Linear, ReLU), Linear, exp, >= 1e-8."""

    def __init__(self, dim: int, patch_size: int, *, dtype: Any, rngs: nnx.Rngs):
        width = patch_size**2
        self.proj = linear(dim, width, dtype=dtype, rngs=rngs)
        self.mlp = nnx.List([linear(width, width, dtype=dtype, rngs=rngs) for _ in range(2)])
        self.output_proj = linear(width, 1, dtype=dtype, rngs=rngs)

    def __call__(self, x: Array) -> Array:
        x = self.proj(x)
        for layer in self.mlp:
            x = jax.nn.relu(layer(x))
        return jnp.maximum(jnp.exp(self.output_proj(x)[..., 0]), 1e-8)


def compose_outputs(dense: Array, trans: Array, quat: Array, metric_scale: Array, bv: tuple[int, int]) -> dict:
    """Adaptor + composition: dense `[B*V, H, W, 6]` (rays 3, depth 1, confidence 1, mask logit 1),
    translation `[B*V, 3]`, unit quaternion `[B*V, 4]`, scale `[B]` -> the upstream outputs `[B, V, ...]`."""
    b, v = bv
    rays = dense[..., :3]
    rays = rays / jnp.maximum(jnp.linalg.norm(rays, axis=-1, keepdims=True), 1e-8)
    depth = jnp.maximum(jnp.exp(dense[..., 3:4]), 0)
    conf = 1 + jnp.exp(dense[..., 4])
    logits = dense[..., 5]
    quat = quat / jnp.maximum(jnp.linalg.norm(quat, axis=-1, keepdims=True), 1e-8)
    rotation = geometry.quat_to_mat(quat)
    local = depth * rays
    world = jnp.einsum("nij,nhwj->nhwi", rotation, local) + trans[:, None, None, :]
    s = jnp.repeat(metric_scale, v)  # [B*V]

    def views(x: Array) -> Array:
        return x.reshape((b, v) + x.shape[1:])

    return {
        "pts3d": views(world * s[:, None, None, None]),
        "pts3d_cam": views(local * s[:, None, None, None]),
        "ray_directions": views(rays),
        "depth_along_ray": views(depth * s[:, None, None, None]),
        "cam_trans": views(trans * s[:, None]),
        "cam_quats": views(quat),
        "metric_scaling_factor": views(s[:, None]),
        "conf": views(conf),
        "non_ambiguous_mask": views(jax.nn.sigmoid(logits) > 0.5),
        "non_ambiguous_mask_logits": views(logits),
    }
