"""MapAnything's encoders (Flax NNX): DINOv2 ViT/14 as MapAnything uses it (no registers, no final
norm, its own bicubic resize of the position table), and the encoders of the optional geometric inputs:
dense (ray directions, depth: pixel-unshuffled to the patch grid, convs) and global (rotation,
translation, the two log scales: MLPs), each ending in a LayerNorm to the encoder width.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxsparse.kernels.common import accumulation_dtype
from jaxsparse.layers import (
    PARAM_DTYPE,
    AttendFn,
    Block,
    LayerNorm,
    PatchEmbed,
    create_stack,
    dense_attend,
    gelu,
    linear,
    run_blocks,
)
from jaxsparse.models.dpt import conv

if TYPE_CHECKING:
    from jaxsparse.models.mapanything import EncoderConfig

Array = jax.Array


def cubic_resize_matrix(out_size: int, in_size: int, scale_factor: float) -> np.ndarray:
    """`[out_size, in_size]` float64 matrix of PyTorch's bicubic upsampling (align_corners=False,
    A = -0.75, border clamp) with an explicit scale factor: source `(dst + 0.5) / factor - 0.5`."""
    a = -0.75
    src = (np.arange(out_size, dtype=np.float64) + 0.5) * (1.0 / scale_factor) - 0.5
    base = np.floor(src)
    t = src - base

    def near(x):  # |x| <= 1
        return ((a + 2) * x - (a + 3)) * x * x + 1

    def far(x):  # 1 < |x| < 2
        return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a

    weights = (far(t + 1), near(t), near(1 - t), far(2 - t))
    matrix = np.zeros((out_size, in_size))
    rows = np.arange(out_size)
    for k, w in enumerate(weights):
        np.add.at(matrix, (rows, np.clip(base.astype(np.int64) - 1 + k, 0, in_size - 1)), w)
    return matrix


class Encoder(nnx.Module):
    """DINOv2 ViT/14 as MapAnything uses it: `[cls | patches]`, pre-norm blocks, no final norm."""

    def __init__(self, cfg: EncoderConfig, *, dtype: Any, rngs: nnx.Rngs):
        self.cfg = cfg
        self.dtype = dtype
        c = cfg.embed_dim
        self.patch_embed = PatchEmbed(cfg.patch_size, c, dtype=dtype, rngs=rngs)
        self.cls_token = nnx.Param(jnp.zeros((1, 1, c), PARAM_DTYPE))
        self.pos_embed = nnx.Param(jax.random.normal(rngs.params(), (1, 1 + cfg.grid**2, c), PARAM_DTYPE) * 0.02)
        block = cfg.block()
        self.blocks = create_stack(lambda r: Block(block, dtype=dtype, rngs=r), cfg.depth, rngs)

    def position_table(self, grid_hw: tuple[int, int]) -> Array:
        """`[1 + h*w, C]` in at least float32: the CLS row, then the resized patch grid (row-major).
        Upstream keeps the table as is only for the native square grid."""
        acc = accumulation_dtype(self.dtype)
        table = self.pos_embed[...][0].astype(acc)
        m, (h, w) = self.cfg.grid, grid_hw
        if (h, w) == (m, m):
            return table
        offset = self.cfg.interpolate_offset
        rows = jnp.asarray(cubic_resize_matrix(h, m, (h + offset) / m), acc)
        cols = jnp.asarray(cubic_resize_matrix(w, m, (w + offset) / m), acc)
        grid = table[1:].reshape(m, m, -1)
        resized = jnp.einsum("ym,xn,mnc->yxc", rows, cols, grid, precision=jax.lax.Precision.HIGHEST)
        return jnp.concatenate([table[:1], resized.reshape(h * w, -1)], axis=0)

    def __call__(self, images: Array, attend: AttendFn = dense_attend) -> tuple[Array, Array]:
        """Normalized images `[N, H, W, 3]` -> (patch tokens `[N, h*w, C]`, CLS `[N, C]`); `attend`: the
        blocks' attention (frame-local on a mesh, `layers.frame_attend`)."""
        n, height, width, _ = images.shape
        p = self.cfg.patch_size
        x = self.patch_embed(images.astype(self.dtype))
        cls = jnp.broadcast_to(self.cls_token[...].astype(x.dtype), (n, 1, x.shape[-1]))
        x = jnp.concatenate([cls, x], axis=1)
        x = x + self.position_table((height // p, width // p)).astype(x.dtype)
        x = run_blocks(self.blocks, x, attend=attend)
        return x[:, 1:], x[:, 0]


def pixel_unshuffle(x: Array, factor: int) -> Array:
    """`[N, H, W, c]` -> `[N, H/f, W/f, c*f*f]`, channel `ch*f*f + i*f + j` = pixel (f*y + i, f*x + j)."""
    n, height, width, c = x.shape
    x = x.reshape(n, height // factor, factor, width // factor, factor, c)
    return x.transpose(0, 1, 3, 5, 2, 4).reshape(n, height // factor, width // factor, c * factor * factor)


class ResidualConvBlock(nnx.Module):
    """`gelu(conv2(gelu(conv1(x))) + shortcut(x))`, 3x3 convs, 1x1 shortcut where widths differ."""

    def __init__(self, cin: int, cout: int, *, dtype: Any, rngs: nnx.Rngs):
        self.conv1 = conv(cin, cout, 3, dtype=dtype, rngs=rngs)
        self.conv2 = conv(cout, cout, 3, dtype=dtype, rngs=rngs)
        self.shortcut = conv(cin, cout, 1, dtype=dtype, rngs=rngs) if cin != cout else None

    def __call__(self, x: Array) -> Array:
        skip = x if self.shortcut is None else self.shortcut(x)
        return gelu(self.conv2(gelu(self.conv1(x))) + skip)


class DenseEncoder(nnx.Module):
    """Per-pixel input `[N, H, W, c]` -> patch features `[N, h*w, C]`: pixel-unshuffle to the patch
    grid, 3x3 conv, residual conv blocks, 1x1 conv to C, LayerNorm."""

    def __init__(self, channels: int, dims: tuple[int, ...], out_dim: int, patch_size: int, eps: float,
                 *, dtype: Any, rngs: nnx.Rngs):  # fmt: skip
        self.patch_size = patch_size
        self.conv_in = conv(channels * patch_size**2, dims[0], 3, dtype=dtype, rngs=rngs)
        self.blocks = nnx.List(
            [ResidualConvBlock(a, b, dtype=dtype, rngs=rngs) for a, b in zip(dims[:-1], dims[1:], strict=True)]
        )
        self.out_proj = conv(dims[-1], out_dim, 1, dtype=dtype, rngs=rngs)
        self.norm = LayerNorm(out_dim, eps, dtype=dtype)

    def __call__(self, x: Array) -> Array:
        x = self.conv_in(pixel_unshuffle(x, self.patch_size))
        for block in self.blocks:
            x = block(x)
        x = self.norm(self.out_proj(x))
        return x.reshape(x.shape[0], -1, x.shape[-1])


class GlobalEncoder(nnx.Module):
    """Per-view vector `[N, c]` -> `[N, C]`: Linear layers with exact GELU between, then LayerNorm."""

    def __init__(self, channels: int, dims: tuple[int, ...], out_dim: int, eps: float, *, dtype: Any,
                 rngs: nnx.Rngs):  # fmt: skip
        widths = (channels,) + tuple(dims) + (out_dim,)
        self.layers = nnx.List(
            [linear(a, b, dtype=dtype, rngs=rngs) for a, b in zip(widths[:-1], widths[1:], strict=True)]
        )
        self.norm = LayerNorm(out_dim, eps, dtype=dtype)

    def __call__(self, x: Array) -> Array:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = gelu(x)
        return self.norm(x)
