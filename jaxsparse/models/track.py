"""VGGT track head in Flax NNX: DPT feature maps, correlation pyramid and the iterative
EfficientUpdateFormer tracker (upstream `vggt/heads/track_head.py` and `track_modules/`).

Layouts: feature maps are channels-last `[B, S, Hf, Wf, C]` with `Hf = H / down_ratio`; points are
`(x, y)`; query points are pixels of frame 0 of the input resolution. Bilinear sampling follows
PyTorch's `grid_sample(align_corners=True)` as upstream calls it, including its float32 coordinate
round trip (pixel -> [-1, 1] -> pixel) and the corner weighting order. Coordinates are kept in at
least float32 whatever the compute dtype.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxsparse import attention as attn_lib
from jaxsparse.images import validate_query_points
from jaxsparse.kernels.common import accumulation_dtype
from jaxsparse.layers import (
    PARAM_DTYPE,
    LayerNorm,
    Mlp,
    chunked_map,
    create_stack,
    gelu,
    linear,
    matmul_output_dtype,
    scan_stack,
)
from jaxsparse.models.dpt import DPTConfig, DPTHead

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class TrackHeadConfig:
    """Track head; the defaults are VGGT-1B's `TrackHead(dim_in=2048)`.

    The feature extractor is a feature-only DPT head; its `features` is the tracker's latent width.
    """

    feature_extractor: DPTConfig = DPTConfig(features=128, feature_only=True, down_ratio=2, pos_embed=False)
    iters: int = 4
    stride: int = 2
    corr_levels: int = 7
    corr_radius: int = 4
    hidden_size: int = 384
    depth: int = 6
    num_heads: int = 8
    num_virtual_tracks: int = 64
    mlp_ratio: float = 4.0
    max_scale: float = 518.0
    predict_conf: bool = True
    space_attention: bool = True

    def __post_init__(self):
        if not self.feature_extractor.feature_only:
            raise ValueError("track_head.feature_extractor: expected a DPTConfig with feature_only=True")
        if self.hidden_size % self.num_heads:
            raise ValueError(
                f"track_head: hidden_size {self.hidden_size} is not divisible by num_heads {self.num_heads}"
            )
        if self.latent_dim % 4:
            raise ValueError(f"track_head: feature width {self.latent_dim} must be a multiple of 4")

    @property
    def latent_dim(self) -> int:
        return self.feature_extractor.features

    @property
    def transformer_dim(self) -> int:
        """Tracker input width: flow embedding (latent + 4) | correlation (latent) | track features."""
        return 3 * self.latent_dim + 4

    @property
    def corr_dim(self) -> int:
        return self.corr_levels * (2 * self.corr_radius + 1) ** 2


# ----------------------------------------------------------------------------------------------
# Bilinear sampling with PyTorch grid_sample semantics


def _grid_coordinate(coord: Array, size: int) -> Array:
    """Pixel coordinate after upstream's `bilinear_sampler` normalisation (`x * 2/(size-1) - 1`)
    and `grid_sample`'s align_corners=True unnormalisation (`(g + 1) * (size-1)/2`), in the same
    float32 steps: the round trip is not exact in floating point."""
    to_grid = np.float32(2.0 / max(size - 1, 1))
    half_span = np.float32(size - 1) / np.float32(2.0)
    grid = coord * to_grid - 1.0
    return (grid + 1.0) * half_span


Taps = list[tuple[Array, Array, Array]]  # (row, col, weight) per bilinear corner


def bilinear_corners(x: Array, y: Array, height: int, width: int, padding: str) -> Taps:
    """The four taps (row, col, weight) of `grid_sample(mode="bilinear", align_corners=True)` at
    pixel coordinates (x, y), in PyTorch's order nw, ne, sw, se. Rows/cols are clamped into the
    map; a tap outside it gets weight 0 (PyTorch reads zero there, in both padding modes)."""
    if padding not in ("zeros", "border"):
        raise ValueError(f"padding: expected 'zeros' or 'border', got {padding!r}")
    x = _grid_coordinate(x, width)
    y = _grid_coordinate(y, height)
    if padding == "border":
        x = jnp.clip(x, 0.0, width - 1.0)
        y = jnp.clip(y, 0.0, height - 1.0)
    x0, y0 = jnp.floor(x), jnp.floor(y)
    frac_x, frac_y = x - x0, y - y0
    rest_x, rest_y = 1.0 - frac_x, 1.0 - frac_y
    weights = (rest_y * rest_x, rest_y * frac_x, frac_y * rest_x, frac_y * frac_x)
    # clip before the int cast so far-away points stay outside (and never overflow)
    col0 = jnp.clip(x0, -2.0, width + 1.0).astype(jnp.int32)
    row0 = jnp.clip(y0, -2.0, height + 1.0).astype(jnp.int32)
    taps = []
    for (dr, dc), weight in zip(((0, 0), (0, 1), (1, 0), (1, 1)), weights, strict=True):
        row, col = row0 + dr, col0 + dc
        inside = (row >= 0) & (row < height) & (col >= 0) & (col < width)
        row, col = jnp.clip(row, 0, height - 1), jnp.clip(col, 0, width - 1)
        taps.append((row, col, jnp.where(inside, weight, 0.0)))
    return taps


def bilinear_combine(fetch: Callable[[Array, Array], Array], taps: Taps) -> Array:
    """`sum_k fetch(row_k, col_k) * weight_k`, summed left to right as PyTorch does; `fetch`
    returns values `[..., C]` for integer index arrays `[...]`."""
    out = None
    for row, col, weight in taps:
        value = fetch(row, col)
        term = value * weight[..., None].astype(value.dtype)
        out = term if out is None else out + term
    return out


def sample_map(fmap: Array, points: Array, padding: str = "border") -> Array:
    """fmap `[H, W, C]`, points `[..., 2]` (x, y pixels) -> `[..., C]` (upstream `sample_features4d`
    with padding "border", or its CorrBlock sampling with "zeros")."""
    height, width = fmap.shape[:2]
    taps = bilinear_corners(points[..., 0], points[..., 1], height, width, padding)
    return bilinear_combine(lambda r, c: fmap[r, c], taps)


# ----------------------------------------------------------------------------------------------
# Embeddings


def sincos_table(positions: int, dim: int) -> np.ndarray:
    """1D sin-cos table `[positions, dim]` at integer positions, `[sin | cos]`, base 10000, computed
    in float64 and rounded to float32 (upstream `get_1d_sincos_pos_embed_from_grid`)."""
    omega = np.arange(dim // 2, dtype=np.float64) / (dim / 2.0)
    omega = 1.0 / 10000.0**omega
    angles = np.arange(positions, dtype=np.float64)[:, None] * omega[None, :]
    return np.concatenate([np.sin(angles), np.cos(angles)], axis=1).astype(np.float32)


def sample_position_embedding(points: Array, grid_hw: tuple[int, int], dim: int) -> Array:
    """Upstream's `get_2d_sincos_pos_embed(dim, grid_hw)` map sampled at points `[..., 2]` (feature
    pixels, border padding) -> `[..., dim]`. The map is `[emb(x) | emb(y)]` with `dim/2` channels
    each, so it is read from two 1D tables instead of being built at full resolution."""
    height, width = grid_hw
    table_x = jnp.asarray(sincos_table(width, dim // 2))
    table_y = jnp.asarray(sincos_table(height, dim // 2))
    taps = bilinear_corners(points[..., 0], points[..., 1], height, width, "border")
    return bilinear_combine(lambda r, c: jnp.concatenate([table_x[c], table_y[r]], axis=-1), taps)


def flow_embedding(flows: Array, dim: int) -> Array:
    """flows `[..., 2]` -> `[..., 2*dim]`: per axis interleaved (sin, cos) at linear frequencies
    `j * 1000/dim`, j = 0, 2, 4, ... (upstream `get_2d_embedding(cat_coords=False)`)."""
    freqs = jnp.asarray(np.arange(0, dim, 2, dtype=np.float32) * np.float32(1000.0 / dim), flows.dtype)
    parts = []
    for axis in range(2):
        angles = flows[..., axis : axis + 1] * freqs
        interleaved = jnp.stack([jnp.sin(angles), jnp.cos(angles)], axis=-1)
        parts.append(interleaved.reshape(angles.shape[:-1] + (dim,)))
    return jnp.concatenate(parts, axis=-1)


# ----------------------------------------------------------------------------------------------
# Correlation pyramid


def avg_pool2(x: Array) -> Array:
    """2x2 average pooling, stride 2, odd edges dropped: `[..., H, W, C]` -> `[..., H//2, W//2, C]`."""
    h, w = x.shape[-3] // 2 * 2, x.shape[-2] // 2 * 2
    x = x[..., :h, :w, :]
    total = x[..., 0::2, 0::2, :] + x[..., 0::2, 1::2, :] + x[..., 1::2, 0::2, :] + x[..., 1::2, 1::2, :]
    return total / 4.0


def window_offsets(radius: int) -> np.ndarray:
    """`[(2r+1)^2, 2]` (dx, dy) offsets in upstream's window order: x-major (dx is the slow axis),
    because its `meshgrid(dy, dx, indexing="ij")` is used as (x, y)."""
    steps = np.arange(-radius, radius + 1, dtype=np.float32)
    dx, dy = np.meshgrid(steps, steps, indexing="ij")
    return np.stack([dx.reshape(-1), dy.reshape(-1)], axis=-1)


def sample_correlation(fmap: Array, targets: Array, centers: Array, radius: int) -> Array:
    """Correlation of `targets [N, C]` with one frame's map `fmap [H, W, C]` (scaled by 1/sqrt(C)),
    bilinearly sampled (zeros padding) in a `(2r+1)^2` window around `centers [N, 2]` -> `[N, K]`.

    Same as upstream's full correlation volume followed by `grid_sample`, but only the taps the
    window touches are computed: each tap's correlation is a dot product with the map pixel.
    """
    height, width, channels = fmap.shape
    points = centers[:, None, :] + jnp.asarray(window_offsets(radius), centers.dtype)
    taps = bilinear_corners(points[..., 0], points[..., 1], height, width, "zeros")
    scale = np.float32(math.sqrt(channels))

    def fetch(rows, cols):
        dots = jnp.einsum("nkc,nc->nk", fmap[rows, cols], targets,
                          preferred_element_type=matmul_output_dtype(fmap.dtype))
        return (dots / scale.astype(dots.dtype)).astype(fmap.dtype)[..., None]

    return bilinear_combine(fetch, taps)[..., 0]


# ----------------------------------------------------------------------------------------------
# EfficientUpdateFormer


class MultiheadAttention(nnx.Module):
    """`torch.nn.MultiheadAttention(batch_first=True)` at inference: packed q|k|v in-projection,
    heads contiguous along the width, softmax scale 1/sqrt(head_dim), output projection."""

    def __init__(self, dim: int, num_heads: int, *, dtype: Any, rngs: nnx.Rngs):
        self.num_heads = num_heads
        self.dtype = dtype
        self.in_proj = linear(dim, 3 * dim, dtype=dtype, rngs=rngs)
        self.out_proj = linear(dim, dim, dtype=dtype, rngs=rngs)

    def _project(self, x: Array, start: int, stop: int) -> Array:
        kernel = self.in_proj.kernel[...][:, start:stop].astype(self.dtype)
        bias = self.in_proj.bias[...][start:stop].astype(self.dtype)
        y = jnp.dot(x.astype(self.dtype), kernel, preferred_element_type=matmul_output_dtype(self.dtype))
        return (y + bias.astype(y.dtype)).astype(self.dtype)

    def __call__(self, x: Array, context: Array | None = None) -> Array:
        """x `[N, T, E]`, context `[N, T', E]` (None: self-attention) -> `[N, T, E]`."""
        n, t, e = x.shape
        heads = self.num_heads
        if context is None:
            q, k, v = jnp.split(self._project(x, 0, 3 * e), 3, axis=-1)
        else:
            q = self._project(x, 0, e)
            k, v = jnp.split(self._project(context, e, 3 * e), 2, axis=-1)
        q, k, v = (a.reshape(a.shape[:2] + (heads, e // heads)) for a in (q, k, v))
        o = attn_lib.frame_attention(q, k, v)
        return self.out_proj(o.reshape(n, t, e))


class SelfAttentionBlock(nnx.Module):
    """Upstream `AttnBlock`: `x = norm1(x); x = x + attn(x); x = x + mlp(norm2(x))` — the attention
    residual is taken from the *normalized* input."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, *, dtype: Any, rngs: nnx.Rngs):
        self.norm1 = LayerNorm(dim, 1e-5, dtype=dtype)
        self.attn = MultiheadAttention(dim, num_heads, dtype=dtype, rngs=rngs)
        self.norm2 = LayerNorm(dim, 1e-5, dtype=dtype)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dtype=dtype, rngs=rngs)

    def __call__(self, x: Array) -> Array:
        x = self.norm1(x)
        x = x + self.attn(x)
        return x + self.mlp(self.norm2(x))


class CrossAttentionBlock(nnx.Module):
    """Upstream `CrossAttnBlock`: like `SelfAttentionBlock`, queries from x, keys/values from the
    normalized context."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, *, dtype: Any, rngs: nnx.Rngs):
        self.norm1 = LayerNorm(dim, 1e-5, dtype=dtype)
        self.norm_context = LayerNorm(dim, 1e-5, dtype=dtype)
        self.cross_attn = MultiheadAttention(dim, num_heads, dtype=dtype, rngs=rngs)
        self.norm2 = LayerNorm(dim, 1e-5, dtype=dtype)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dtype=dtype, rngs=rngs)

    def __call__(self, x: Array, context: Array) -> Array:
        x = self.norm1(x)
        x = x + self.cross_attn(x, self.norm_context(context))
        return x + self.mlp(self.norm2(x))


class EfficientUpdateFormer(nnx.Module):
    """Per layer: attention over time for every track (virtual tracks included), then per frame
    virtual <- point cross-attention, virtual self-attention and point <- virtual cross-attention.
    The layers are stacked and run with one lax.scan."""

    def __init__(self, cfg: TrackHeadConfig, *, dtype: Any, rngs: nnx.Rngs):
        self.cfg = cfg
        self.dtype = dtype
        e, d = cfg.hidden_size, cfg.depth

        def block(kind):
            return lambda r: kind(e, cfg.num_heads, cfg.mlp_ratio, dtype=dtype, rngs=r)

        self.input_norm = LayerNorm(cfg.transformer_dim, 1e-5, dtype=dtype)
        self.input_transform = linear(cfg.transformer_dim, e, dtype=dtype, rngs=rngs)
        self.output_norm = LayerNorm(e, 1e-5, dtype=dtype)
        self.flow_head = linear(e, cfg.latent_dim + 2, dtype=dtype, rngs=rngs)
        self.time_blocks = create_stack(block(SelfAttentionBlock), d, rngs)
        if cfg.space_attention:
            shape = (1, cfg.num_virtual_tracks, 1, e)
            self.virtual_tracks = nnx.Param(jax.random.normal(rngs.params(), shape, PARAM_DTYPE))
            self.space_virtual2point_blocks = create_stack(block(CrossAttentionBlock), d, rngs)
            self.space_virtual_blocks = create_stack(block(SelfAttentionBlock), d, rngs)
            self.space_point2virtual_blocks = create_stack(block(CrossAttentionBlock), d, rngs)
        else:
            self.virtual_tracks = None

    def __call__(self, x: Array) -> Array:
        """x `[B, N, S, transformer_dim]` -> update `[B, N, S, latent+2]` (dx, dy, dfeatures)."""
        tokens = self.input_transform(self.input_norm(x))
        init_tokens = tokens
        b, n, s, e = tokens.shape

        def time_step(block, t):
            m = t.shape[1]
            return block(t.reshape(b * m, s, e)).reshape(b, m, s, e)

        if self.virtual_tracks is None:
            tokens, _ = scan_stack(self.time_blocks, tokens, lambda blk, t, _: (time_step(blk, t), None))
        else:
            virtual = self.virtual_tracks[...].astype(tokens.dtype)
            virtual = jnp.broadcast_to(virtual, (b, virtual.shape[1], s, e))
            tokens = jnp.concatenate([tokens, virtual], axis=1)

            def step(blocks, t, _):
                time_block, virtual2point, virtual_block, point2virtual = blocks
                t = time_step(time_block, t)
                m = t.shape[1]
                space = t.transpose(0, 2, 1, 3).reshape(b * s, m, e)
                points, virt = space[:, :n], space[:, n:]
                virt = virtual2point(virt, points)
                virt = virtual_block(virt)
                points = point2virtual(points, virt)
                space = jnp.concatenate([points, virt], axis=1)
                return space.reshape(b, s, m, e).transpose(0, 2, 1, 3), None

            stacks = (self.time_blocks, self.space_virtual2point_blocks, self.space_virtual_blocks,
                      self.space_point2virtual_blocks)
            tokens, _ = scan_stack(stacks, tokens, step)
            tokens = tokens[:, :n]
        return self.flow_head(self.output_norm(tokens + init_tokens))


# ----------------------------------------------------------------------------------------------
# Tracker and head


class TrackPredictor(nnx.Module):
    """Upstream `BaseTrackerPredictor`: iterative refinement of point tracks on feature maps."""

    def __init__(self, cfg: TrackHeadConfig, *, dtype: Any, rngs: nnx.Rngs):
        self.cfg = cfg
        self.dtype = dtype
        c = cfg.latent_dim
        self.corr_mlp = Mlp(cfg.corr_dim, cfg.hidden_size, c, dtype=dtype, rngs=rngs)
        # index 0 is added on the first frame, index 1 on the others
        ref_shape = (1, 2, cfg.transformer_dim)
        self.query_ref_token = nnx.Param(jax.random.normal(rngs.params(), ref_shape, PARAM_DTYPE))
        self.updateformer = EfficientUpdateFormer(cfg, dtype=dtype, rngs=rngs)
        self.fmap_norm = LayerNorm(c, 1e-5, dtype=dtype)
        self.ffeat_norm = LayerNorm(c, 1e-5, dtype=dtype)  # upstream GroupNorm(1, C) on [tokens, C] rows
        self.ffeat_updater = linear(c, c, dtype=dtype, rngs=rngs)
        self.vis_predictor = linear(c, 1, dtype=dtype, rngs=rngs)
        self.conf_predictor = linear(c, 1, dtype=dtype, rngs=rngs) if cfg.predict_conf else None

    def correlations(self, pyramid: list[Array], track_feats: Array, coords: Array, chunk: int) -> Array:
        """Window correlations of every level, concatenated -> `[B, S, N, corr_dim]`.

        pyramid: levels `[B*S, H_l, W_l, C]`; track_feats `[B, S, N, C]`; coords `[B, S, N, 2]`
        (level-0 pixels). Frames run in chunks of `chunk` (vmapped within a chunk)."""
        b, s, n, c = track_feats.shape
        radius = self.cfg.corr_radius

        def frames(xs):
            maps, feats, pts = xs
            per_level = []
            for level, fmap in enumerate(maps):
                def one_frame(f, t, p, level=level):
                    return sample_correlation(f, t, p / float(2**level), radius)

                per_level.append(jax.vmap(one_frame)(fmap, feats, pts))
            return jnp.concatenate(per_level, axis=-1)

        xs = (tuple(pyramid), track_feats.reshape(b * s, n, c), coords.reshape(b * s, n, 2))
        return chunked_map(frames, xs, chunk).reshape(b, s, n, -1)

    def __call__(self, fmaps: Array, query_points: Array, chunk: int = 8) -> dict[str, Array]:
        """fmaps `[B, S, Hf, Wf, C]`, query_points `[B, N, 2]` (input pixels, frame 0) ->
        `track_list [iters, B, S, N, 2]` (pixels), `vis [B, S, N]` and `conf [B, S, N]`."""
        cfg = self.cfg
        b, s, hf, wf, c = fmaps.shape
        n = query_points.shape[1]
        coord_dtype = accumulation_dtype(self.dtype)
        fmaps = self.fmap_norm(fmaps.astype(self.dtype))
        queries = query_points.astype(coord_dtype) / float(cfg.stride)
        coords = jnp.broadcast_to(queries[:, None], (b, s, n, 2))
        query_feats = jax.vmap(sample_map)(fmaps[:, 0], queries)  # [B, N, C]
        track_feats = jnp.broadcast_to(query_feats[:, None], (b, s, n, c))

        pyramid = [fmaps.reshape(b * s, hf, wf, c)]
        for _ in range(cfg.corr_levels - 1):
            pyramid.append(avg_pool2(pyramid[-1]))

        # fixed over the iterations: position embedding at the query, first-frame / other-frame token
        pos = sample_position_embedding(queries, (hf, wf), cfg.transformer_dim).astype(self.dtype)
        ref = self.query_ref_token[...].astype(self.dtype)
        ref = jnp.concatenate([ref[:, :1], jnp.broadcast_to(ref[:, 1:], (1, s - 1, ref.shape[-1]))], axis=1)

        def iteration(carry, _):
            coords, track_feats = carry
            corr = self.corr_mlp(self.correlations(pyramid, track_feats, coords, chunk))
            flows = coords - coords[:, :1]
            scaled = (flows / cfg.max_scale).astype(self.dtype)
            flow_emb = jnp.concatenate(
                [flow_embedding(flows, c // 2).astype(self.dtype), scaled, scaled], axis=-1
            )
            x = jnp.concatenate([flow_emb, corr, track_feats], axis=-1)  # [B, S, N, D]
            x = (x + pos[:, None]) + ref[:, :, None]
            delta = self.updateformer(x.transpose(0, 2, 1, 3)).transpose(0, 2, 1, 3)  # [B, S, N, C+2]
            track_feats = gelu(self.ffeat_updater(self.ffeat_norm(delta[..., 2:]))) + track_feats
            coords = coords + delta[..., :2].astype(coord_dtype)
            coords = coords.at[:, 0].set(queries)  # frame 0 stays at the query
            return (coords, track_feats), coords * float(cfg.stride)

        (_, track_feats), track_list = jax.lax.scan(iteration, (coords, track_feats), None, length=cfg.iters)
        out = {"track_list": track_list, "vis": jax.nn.sigmoid(self.vis_predictor(track_feats)[..., 0])}
        if self.conf_predictor is not None:
            out["conf"] = jax.nn.sigmoid(self.conf_predictor(track_feats)[..., 0])
        return out


class TrackHead(nnx.Module):
    """Feature-only DPT head (`feature_extractor`) + `tracker`."""

    def __init__(self, cfg: TrackHeadConfig, dim_in: int, patch_size: int, *, dtype: Any, rngs: nnx.Rngs):
        self.cfg = cfg
        self.patch_size = patch_size
        self.feature_extractor = DPTHead(cfg.feature_extractor, dim_in, patch_size, dtype=dtype, rngs=rngs)
        self.tracker = TrackPredictor(cfg, dtype=dtype, rngs=rngs)

    def feature_map_size(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        down = self.cfg.feature_extractor.down_ratio
        return tuple(int(side // self.patch_size * self.patch_size / down) for side in image_hw)

    def __call__(
        self,
        tokens: list[Array],
        image_hw: tuple[int, int],
        query_points: Array,
        frames_chunk_size: int = 8,
        return_feature_maps: bool = False,
    ) -> dict[str, Array]:
        """tokens: one `[B, S, h*w, 2C]` patch-token array per feature-extractor layer; query_points
        `[B, N, 2]` (x, y pixels of frame 0). Returns `track` `[B, S, N, 2]`, `track_list`
        `[iters, B, S, N, 2]`, `vis` and `conf` `[B, S, N]`, and with `return_feature_maps` the
        `track_feature_maps` `[B, S, H/2, W/2, C]`."""
        validate_query_points(query_points, image_hw, batch=tokens[0].shape[0])
        hf, wf = self.feature_map_size(image_hw)
        coarsest = 2 ** (self.cfg.corr_levels - 1)
        if hf // coarsest < 1 or wf // coarsest < 1:
            factor = coarsest * self.cfg.feature_extractor.down_ratio
            raise ValueError(
                f"images: the track head's {self.cfg.corr_levels}-level correlation pyramid needs H and W of "
                f"at least {factor} px, got {image_hw[0]}x{image_hw[1]}"
            )
        b, s = tokens[0].shape[:2]
        flat = tuple(t.reshape((b * s,) + t.shape[2:]) for t in tokens)
        fmaps = chunked_map(lambda f: self.feature_extractor(list(f), image_hw), flat, frames_chunk_size)
        fmaps = fmaps.reshape((b, s) + fmaps.shape[1:])
        out = self.tracker(fmaps, query_points, frames_chunk_size)
        out["track"] = out["track_list"][-1]
        if return_feature_maps:
            out["track_feature_maps"] = fmaps
        return out
