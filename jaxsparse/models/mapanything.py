"""MapAnything (facebookresearch/map-anything) in Flax NNX: a DINOv2 patch encoder truncated to its
first blocks, optional geometric inputs per view (ray directions, depth along the ray, camera pose,
metric flags) encoded and fused into the patch features, an alternating-attention transformer over all
views plus one global scale token, and DPT / pose / scale heads combined into metric point maps.

Input images `[B, V, H, W, 3]` in [0, 1] (H, W multiples of 14). Outputs carry upstream's names,
channels-last and batch-first `[B, V, ...]`: `pts3d`, `pts3d_cam`, `ray_directions` `[B, V, H, W, 3]`,
`depth_along_ray` `[B, V, H, W, 1]`, `cam_trans` `[B, V, 3]`, `cam_quats` `[B, V, 4]` (x, y, z, w;
camera-to-world, OpenCV), `metric_scaling_factor` `[B, V, 1]` (one value per sample, repeated per
view), `conf`, `non_ambiguous_mask`, `non_ambiguous_mask_logits` `[B, V, H, W]`.

View 0 is the reference view: it alone gets the reference-view embedding, input poses are made
relative to it, and the predicted poses are in its camera frame. Global attention has no positional
encoding, so permuting views 1..V-1 permutes the outputs (view 0 must stay first).

The transformer runs through `layers.run_alternating` (global block first in each round), so mesh,
capture, layer skips and learned projections work as for the other models. Its token layout
(attention has no positions, so any consistent order is exact): rows `[B*V, 1 + P, D]`, each view's
`[CLS | P patches]` (`TokenLayout(frames=V, special=1, patch=P, extra=1)`), and the scale token
`[B, 1, D]` apart, a global-only token (`layout.extra`) that joins every global block and skips the
frame blocks. In sparse attention the CLS and scale tokens are special: dense both ways.

Files: this one (configs, transformer, model, registration), `mapanything_encoders` (DINOv2, geometric
encoders), `mapanything_heads` (DPT, pose, scale heads), `mapanything_geometry` (poses, rays, masks,
`Reconstruction` fields), `mapanything_inputs` (host: preprocessing, per-view inputs).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxsparse import attention as attn_lib
from jaxsparse import images as images_lib
from jaxsparse.kernels.common import accumulation_dtype
from jaxsparse.layers import (
    PARAM_DTYPE,
    Block,
    BlockConfig,
    LayerNorm,
    check_images,
    chunked_map,
    compute_dtype,
    create_stack,
    frame_attend,
    linear,
    normalize_images,
    run_alternating,
)
from jaxsparse.models.base import LEGACY_FORWARD_ARGUMENTS, ForwardOptions, ModelConfig, ModelSpec, preset, register
from jaxsparse.models.mapanything_encoders import DenseEncoder, Encoder, GlobalEncoder
from jaxsparse.models.mapanything_geometry import (
    OUTPUT_FLAGS,
    fusion_inputs,
    geometric_inputs,
    standard_outputs,
)
from jaxsparse.models.mapanything_heads import DPTFeature, DPTRegressor, PoseHead, ScaleHead, compose_outputs
from jaxsparse.models.mapanything_inputs import prepare_view_inputs, read_view_inputs
from jaxsparse.models.mapanything_inputs import preprocess as preprocess_images

Array = jax.Array


# ----------------------------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """DINOv2 ViT/14 without registers, cut to its first `depth` blocks, no final norm.

    mlp: "swiglu" (ViT-g's fused SwiGLU FFN) or "gelu" (ViT-S/B/L's MLP). The position table of the
    `img_size / patch_size` square grid is resized to the image's grid by bicubic interpolation
    (A = -0.75, no antialiasing) with scale factor `(n + interpolate_offset) / grid` per axis.
    """

    embed_dim: int = 1536
    depth: int = 24
    num_heads: int = 24
    mlp_ratio: float = 4.0
    mlp: str = "swiglu"
    patch_size: int = 14
    img_size: int = 518
    init_values: float = 1.0
    norm_eps: float = 1e-6
    interpolate_offset: float = 0.1

    @property
    def grid(self) -> int:
        return self.img_size // self.patch_size

    def block(self) -> BlockConfig:
        return BlockConfig(
            dim=self.embed_dim,
            num_heads=self.num_heads,
            mlp_ratio=self.mlp_ratio,
            norm_eps=self.norm_eps,
            layer_scale=self.init_values,
            mlp=self.mlp,
        )


@dataclasses.dataclass(frozen=True)
class TransformerConfig:
    """The alternating-attention transformer: even blocks global, odd blocks per view.

    `indices`: blocks after which the (final-normed) sequence is also handed to the DPT head. With two
    indices the DPT's first level is the fused encoder features, with three it is the first index.
    """

    dim: int = 1536
    depth: int = 16
    num_heads: int = 24
    mlp_ratio: float = 4.0
    init_values: float = 1e-5
    norm_eps: float = 1e-6
    indices: tuple[int, ...] = (7, 11)

    def __post_init__(self):
        if self.depth % 2:
            raise ValueError(f"transformer.depth: expected an even number of blocks, got {self.depth}")
        if len(self.indices) not in (2, 3) or not all(0 <= i < self.depth - 1 for i in self.indices):
            raise ValueError(
                f"transformer.indices: expected 2 or 3 block indices in [0, {self.depth - 1}), got {self.indices}"
            )
        if list(self.indices) != sorted(set(self.indices)):
            raise ValueError(f"transformer.indices: expected increasing indices, got {self.indices}")

    @property
    def rounds(self) -> int:
        """(global, frame) block pairs = number of global layers."""
        return self.depth // 2

    def block(self) -> BlockConfig:
        return BlockConfig(
            dim=self.dim,
            num_heads=self.num_heads,
            mlp_ratio=self.mlp_ratio,
            norm_eps=self.norm_eps,
            layer_scale=self.init_values,
            mlp="swiglu",
        )


@dataclasses.dataclass(frozen=True)
class GeometryConfig:
    """Widths of the geometric input encoders: dense (rays, depth) conv widths and global (rotation,
    translation, the two log scales) MLP widths."""

    dense_dims: tuple[int, ...] = (588, 768, 1024)
    global_dims: tuple[int, ...] = (128, 256, 512)


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """DPT feature head (`feature_dim`, `layer_dims` per level), pose head residual blocks."""

    feature_dim: int = 256
    layer_dims: tuple[int, int, int, int] = (96, 192, 384, 768)
    pose_blocks: int = 2


@dataclasses.dataclass(frozen=True)
class MapAnythingConfig(ModelConfig):
    """MapAnything architecture; the defaults are the released model (ViT-g/14 cut to 24 blocks,
    16-block transformer of width 1536)."""

    encoder: EncoderConfig = EncoderConfig()
    transformer: TransformerConfig = TransformerConfig()
    geometry: GeometryConfig = GeometryConfig()
    head: HeadConfig = HeadConfig()
    patch_size: int = 14
    # encoder and transformer; geometric encoders, fusion and heads run in at least float32
    # (upstream disables autocast there), float64 in a float64 model
    dtype: str = "auto"
    frames_chunk_size: int = 8  # views per chunk in the heads (upstream's memory-efficient inference)

    def __post_init__(self):
        if self.encoder.patch_size != self.patch_size:
            raise ValueError(
                f"encoder.patch_size: must equal patch_size {self.patch_size}, got {self.encoder.patch_size}"
            )
        if self.frames_chunk_size < 1:
            raise ValueError(f"frames_chunk_size: expected >= 1, got {self.frames_chunk_size}")

    @classmethod
    @preset("mapanything", default=True)
    def mapanything(cls) -> MapAnythingConfig:
        """The released MapAnything (1.23 B parameters)."""
        return cls()

    @classmethod
    @preset("small")
    def small(cls) -> MapAnythingConfig:
        """A small MapAnything (16.4M parameters, head_dim 64) for demos and smoke tests on CPU."""
        return cls(
            encoder=EncoderConfig(embed_dim=256, depth=4, num_heads=4, mlp="gelu"),
            transformer=TransformerConfig(dim=256, depth=6, num_heads=4, indices=(1, 3)),
            geometry=GeometryConfig(dense_dims=(64, 128), global_dims=(64, 128)),
            head=HeadConfig(feature_dim=64, layer_dims=(32, 64, 128, 256)),
        )

    @property
    def num_special(self) -> int:
        """Special tokens per view in the transformer: the encoder's CLS (plus one scale token per sequence)."""
        return 1


# ----------------------------------------------------------------------------------------------
# Multi-view transformer


def reference_view_embedding(dim: int) -> np.ndarray:
    """Sinusoid table at position 0: sin(0) = 0 at even channels, cos(0) = 1 at odd ones."""
    table = np.zeros((dim,), np.float64)
    table[1::2] = 1.0
    return table


class Transformer(nnx.Module):
    """The alternating-attention transformer: `global_blocks[r]` (upstream block 2r, over all views and
    the scale token) and `frame_blocks[r]` (block 2r + 1, within each view), run by
    `layers.run_alternating` global block first, and the final norm shared by the intermediates."""

    def __init__(self, cfg: TransformerConfig, *, dtype: Any, rngs: nnx.Rngs):
        self.cfg = cfg
        block = cfg.block()
        self.global_blocks = create_stack(lambda r: Block(block, dtype=dtype, rngs=r), cfg.rounds, rngs)
        self.frame_blocks = create_stack(lambda r: Block(block, dtype=dtype, rngs=r), cfg.rounds, rngs)
        self.norm = LayerNorm(cfg.dim, cfg.norm_eps, dtype=dtype)

    def __call__(self, rows: Array, scale: Array, layout: attn_lib.TokenLayout, options: ForwardOptions,
                 projections: dict[str, Array] | None = None) -> dict[str, Any]:
        """rows `[B*V, 1 + P, D]` (each view's CLS and patches), scale `[B, 1, D]` -> `levels` (normed
        rows after each of `indices` and after the last block), `scale` (the normed scale token after the
        last block `[B, D]`), `attention_stats` (`[rounds]`), with `options.capture` `attention_capture`,
        with `options.keep_all_layers` `blocks` (every block's rows, not normed, `[depth, B*V, 1 + P, D]`)."""
        cfg = self.cfg
        dim = rows.shape[-1]
        wanted = tuple(cfg.indices) + (cfg.depth - 1,)
        kept_rounds = tuple(sorted({i // 2 for i in wanted}))
        (kept, scale_out), every_round, stats = run_alternating(
            self.frame_blocks, self.global_blocks, rows, None, layout, options.sparse, kept_rounds,
            options.keep_all_layers, skip=options.skip_layers, capture=options.capture, projections=projections,
            parallel=options.parallel, global_first=True, extras=scale,
        )

        def block_output(i: int) -> Array:  # a round keeps concat(global out, frame out)
            pair = kept[kept_rounds.index(i // 2)]
            return pair[..., (i % 2) * dim : (i % 2 + 1) * dim]

        out = {"levels": [self.norm(block_output(i)) for i in wanted], "scale": self.norm(scale_out)[:, 0]}
        capture = stats.pop("capture", None)
        out["attention_stats"] = stats
        if capture is not None:
            out["attention_capture"] = capture
        if options.keep_all_layers:
            r, n, t, _ = every_round.shape
            out["blocks"] = jnp.moveaxis(every_round.reshape(r, n, t, 2, dim), 3, 1).reshape(2 * r, n, t, dim)
        return out


# ----------------------------------------------------------------------------------------------
# The model


class MapAnything(nnx.Module):
    """MapAnything: `model(images [B, V, H, W, 3], **geometric inputs) -> dict` (module docstring)."""

    name = "mapanything"

    def __init__(self, cfg: MapAnythingConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        dtype = compute_dtype(cfg.dtype)
        head_dtype = accumulation_dtype(dtype)
        self.dtype, self.head_dtype = dtype, head_dtype
        c, d, p = cfg.encoder.embed_dim, cfg.transformer.dim, cfg.patch_size
        eps = cfg.encoder.norm_eps
        geo = cfg.geometry
        self.encoder = Encoder(cfg.encoder, dtype=dtype, rngs=rngs)
        self.ray_encoder = DenseEncoder(3, geo.dense_dims, c, p, eps, dtype=head_dtype, rngs=rngs)
        self.depth_encoder = DenseEncoder(1, geo.dense_dims, c, p, eps, dtype=head_dtype, rngs=rngs)
        self.rot_encoder = GlobalEncoder(4, geo.global_dims, c, eps, dtype=head_dtype, rngs=rngs)
        self.trans_encoder = GlobalEncoder(3, geo.global_dims, c, eps, dtype=head_dtype, rngs=rngs)
        self.trans_scale_encoder = GlobalEncoder(1, geo.global_dims, c, eps, dtype=head_dtype, rngs=rngs)
        self.depth_scale_encoder = GlobalEncoder(1, geo.global_dims, c, eps, dtype=head_dtype, rngs=rngs)
        self.fusion_norm = LayerNorm(c, eps, dtype=head_dtype)
        self.scale_token = nnx.Param(jax.random.normal(rngs.params(), (c,), PARAM_DTYPE) * 0.02)
        self.proj_embed = linear(c, d, dtype=dtype, rngs=rngs) if c != d else None
        self.transformer = Transformer(cfg.transformer, dtype=dtype, rngs=rngs)
        first = c if len(cfg.transformer.indices) == 2 else d
        self.dpt = DPTFeature(cfg.head, (first, d, d, d), dtype=head_dtype, rngs=rngs)
        self.regressor = DPTRegressor(cfg.head.feature_dim, 6, dtype=head_dtype, rngs=rngs)
        self.pose_head = PoseHead(d, p, cfg.head.pose_blocks, dtype=head_dtype, rngs=rngs)
        self.scale_head = ScaleHead(d, p, dtype=head_dtype, rngs=rngs)

    @property
    def patch_size(self) -> int:
        return self.cfg.patch_size

    def token_count(self, frames: int, image_hw: tuple[int, int]) -> int:
        """Tokens of one global-attention sequence: the scale token and, per view, patches and CLS."""
        p = self.patch_size
        return 1 + frames * ((image_hw[0] // p) * (image_hw[1] // p) + 1)

    # ------------------------------------------------------------------ model contract (host side)

    def preprocess(self, images: Any, mode: str | None = None) -> images_lib.Preprocessed:
        """Paths / arrays -> `Preprocessed` as upstream's `load_images` (mode None = "fixed_mapping",
        the 518 resolution set; "none" keeps images whose sides are multiples of 14)."""
        return preprocess_images(images, mode)

    def prepare_inputs(
        self,
        prepared: images_lib.Preprocessed,
        intrinsics: Any = None,
        ray_directions: Any = None,
        depth: Any = None,
        poses: Any = None,
        metric: Any = None,
        pose_convention: str = "camera_to_world",
        apply_mask: bool = True,
        mask_edges: bool = True,
        **unknown: Any,
    ) -> dict[str, Array]:
        """Validate the optional per-view inputs of `reconstruct(..., intrinsics=, ray_directions=, depth=,
        poses=, metric=)` and map them to model inputs with a batch axis (`mapanything_inputs`:
        `prepare_view_inputs`). `apply_mask` / `mask_edges` (upstream `infer`'s output masking, default
        on) travel to `to_reconstruction` as traced flags, so they need no recompilation."""
        if unknown:
            raise ValueError(
                f"inputs: unknown input(s) {sorted(unknown)} for mapanything; expected intrinsics, ray_directions, "
                "depth, poses, metric, pose_convention, apply_mask, mask_edges"
            )
        for name, flag in (("apply_mask", apply_mask), ("mask_edges", mask_edges)):
            if not isinstance(flag, bool | np.bool_):
                raise ValueError(f"{name}: expected True or False, got {flag!r}")
        out = {key: jnp.asarray(value) for key, value in prepare_view_inputs(
            prepared, intrinsics, ray_directions, depth, poses, metric, pose_convention).items()}
        if not (apply_mask and mask_edges):  # the defaults need no inputs
            out["apply_mask"] = jnp.asarray(bool(apply_mask))
            out["mask_edges"] = jnp.asarray(bool(mask_edges))
        return out

    def to_reconstruction(self, outputs: dict, image_hw: tuple[int, int]) -> dict:
        """Raw outputs -> `Reconstruction` fields (see `standard_outputs`); the masking flags given to
        `prepare_inputs` come with the outputs."""
        return standard_outputs(outputs, image_hw)

    # ------------------------------------------------------------------ geometric inputs

    def fuse(self, patches: Array, geo: dict[str, Array] | None, mesh: Any = None) -> Array:
        """Encoder patch features `[B*V, P, C]` + each view's encoded geometric inputs where it has them
        (`fusion_inputs` of `geometric_inputs`) -> fusion LayerNorm, in the head dtype; per view, in chunks
        of `frames_chunk_size` (on a mesh each device fuses its own views)."""
        if geo is None:  # upstream runs every encoder on zeros and multiplies by 0: the same, exactly
            return self.fusion_norm(patches.astype(self.head_dtype))
        return chunked_map(self._fuse_views, {**fusion_inputs(geo), "patches": patches}, self.cfg.frames_chunk_size,
                           mesh)

    def _fuse_views(self, x: dict[str, Array]) -> Array:
        """One chunk of views `[N, ...]`: features + rays + depth (+ its scale where metric) + rotation +
        translation (+ its scale where metric), each where the view has it, then the fusion norm."""

        def where(flag: Array, features: Array) -> Array:
            return jnp.where(flag[:, None, None], features, 0)

        fused = x["patches"].astype(self.head_dtype)
        fused = fused + where(x["has_camera"], self.ray_encoder(x["rays"]))
        fused = fused + where(x["has_depth"], self.depth_encoder(x["depth"]))
        fused = fused + where(x["has_depth"] & x["metric"], self.depth_scale_encoder(x["depth_scale"])[:, None])
        fused = fused + where(x["has_pose"], self.rot_encoder(x["rot"])[:, None])
        fused = fused + where(x["has_pose"], self.trans_encoder(x["trans"])[:, None])
        fused = fused + where(x["has_pose"] & x["metric"], self.trans_scale_encoder(x["trans_scale"])[:, None])
        return self.fusion_norm(fused)

    # ------------------------------------------------------------------ forward

    def heads(self, maps: list[Array], grid_hw: tuple[int, int], image_hw: tuple[int, int]) -> dict[str, Array]:
        """Per-view heads on the DPT levels `[M, h*w, ch]` (the last one is the final transformer
        output) -> dense prediction `[M, H, W, 6]` and pose `(t [M, 3], q [M, 4])`."""
        acc = self.head_dtype
        grids = [x.astype(acc).reshape((x.shape[0],) + grid_hw + (x.shape[-1],)) for x in maps]
        dense = self.regressor(self.dpt(grids), image_hw)
        trans, quat = self.pose_head(grids[-1])
        return {"dense": dense, "trans": trans, "quat": quat}

    def aggregate(self, images: Array, *legacy: Any, options: ForwardOptions | None = None,
                  projections: dict[str, Array] | None = None, **inputs: Any) -> dict[str, Any]:
        """Encoder, geometric fusion and transformer: images `[B, V, H, W, 3]` (+ the geometric inputs of
        `__call__`) -> `patches [B*V, P, C]`, `cls [B*V, C]`, `fused [B*V, P, C]` (head dtype),
        `geometric` (`mapanything_geometry.geometric_inputs`), and the transformer's outputs
        (`Transformer.__call__`). options as `__call__`'s."""
        options = ForwardOptions.of_call(options, legacy, _legacy_keywords(inputs), "MapAnything.aggregate")
        check_images(images, self.patch_size, layout="[B, V, H, W, 3]")
        geo = geometric_inputs(images.shape, inputs, self.head_dtype)
        b, v, h, w, _ = images.shape
        p = self.patch_size
        grid = (h // p, w // p)
        x = normalize_images(images.reshape(b * v, h, w, 3), self.dtype)
        patches, cls = self.encoder(x, frame_attend(options.parallel, v))
        fused = self.fuse(patches, geo, options.mesh)
        rows = jnp.concatenate([cls[:, None].astype(self.dtype), fused.astype(self.dtype)], axis=1)
        scale = jnp.broadcast_to(self.scale_token[...].astype(self.dtype), (b, 1, rows.shape[-1]))
        if self.proj_embed is not None:
            rows, scale = self.proj_embed(rows), self.proj_embed(scale)
        is_ref = (jnp.arange(b * v) % v == 0)[:, None, None]  # view 0's patches and CLS
        ref = jnp.asarray(reference_view_embedding(rows.shape[-1]), self.dtype)
        rows = rows + jnp.where(is_ref, ref, 0).astype(rows.dtype)
        layout = attn_lib.TokenLayout(frames=v, special=1, patch=grid[0] * grid[1], grid_h=grid[0], grid_w=grid[1],
                                      extra=1)
        out = self.transformer(rows, scale, layout, options, projections)
        return {"patches": patches, "cls": cls, "fused": fused, "geometric": geo, **out}

    def __call__(
        self,
        images: Array,
        *legacy: Any,
        options: ForwardOptions | None = None,
        projections: dict[str, Array] | None = None,
        **inputs: Any,
    ) -> dict[str, Any]:
        """images `[B, V, H, W, 3]` in [0, 1] and optional geometric inputs (batch-first, views 0..V-1),
        each for every view or, with its mask, for some: `intrinsics [B, V, 3, 3]` (pixels of these images;
        rays of upstream's formula, `ray_directions_from_intrinsics`) and/or `ray_directions
        [B, V, H, W, 3]` (unit, camera frame, OpenCV; used where given), `depth_along_ray [B, V, H, W]`
        (0 = unknown), `camera_pose_quats [B, V, 4]` + `camera_pose_trans [B, V, 3]` (camera-to-world,
        (x, y, z, w); view 0 needs one for the others' to count), `is_metric_scale [B, V]` (default: all
        metric, as upstream's `infer`); masks `has_intrinsics`, `has_ray_directions`, `has_depth`,
        `has_pose` bool `[B, V]` (default: every view of a given input). The presence of a view's input is
        data: one compiled program serves every subset of views for a given set of input keys (the
        host's `prepare_inputs` always passes all of them, so one program per image size and view count,
        besides the images-only one, which skips the geometric encoders).

        Returns the outputs of the module docstring plus `attention_stats` (`block_sparsity`,
        `skipped_fraction`: `[depth // 2]`, one per global layer), `attention_capture` with
        `options.capture`; `keep_all_layers` adds `encoder_patch_tokens [B, V, P, C]`, `encoder_cls
        [B, V, C]`, `fused_features [B, V, P, C]` and `transformer_outputs [depth, B, V, 1 + P, D]`
        (every block's output, not normed; each view's CLS first). Given intrinsics are passed on as
        `input_intrinsics` / `has_input_intrinsics` (for `to_reconstruction`). `options` (`ForwardOptions`):
        sparsity, keep_all_layers, capture, skip_layers, mesh + sequence_parallel; `projections`: learned
        block-score projections of the global layers. The older `sparse` / `keep_all_layers` arguments warn
        once (`ForwardOptions.of_call`)."""
        options = ForwardOptions.of_call(options, legacy, _legacy_keywords(inputs), "MapAnything")
        flags = {key: inputs.pop(key) for key in OUTPUT_FLAGS if key in inputs}
        for key, flag in flags.items():
            if jnp.shape(flag) != ():
                raise ValueError(f"{key}: expected a scalar bool, got shape {jnp.shape(flag)}")
        agg = self.aggregate(images, options=options, projections=projections, **inputs)
        cfg = self.cfg
        b, v, h, w, _ = images.shape
        p = cfg.patch_size
        grid_hw = (h // p, w // p)
        maps = [level[:, 1:] for level in agg["levels"]]  # patches: each view's CLS comes first
        if len(cfg.transformer.indices) == 2:
            maps = [agg["fused"]] + maps
        heads = chunked_map(lambda m: self.heads(m, grid_hw, (h, w)), maps, cfg.frames_chunk_size, options.mesh)
        metric_scale = self.scale_head(agg["scale"].astype(self.head_dtype))  # [B]
        out = compose_outputs(heads["dense"], heads["trans"], heads["quat"], metric_scale, (b, v))
        out["attention_stats"] = agg["attention_stats"]
        if "attention_capture" in agg:
            out["attention_capture"] = agg["attention_capture"]
        geo = agg["geometric"]
        if geo is not None and geo["intrinsics"] is not None:
            out["input_intrinsics"] = jnp.asarray(geo["intrinsics"]).astype(self.head_dtype)
            out["has_input_intrinsics"] = geo["has_intrinsics"]
        out.update({key: jnp.asarray(flag, bool) for key, flag in flags.items()})
        if options.keep_all_layers:
            patches, fused, blocks = agg["patches"], agg["fused"], agg["blocks"]
            out["encoder_patch_tokens"] = patches.reshape((b, v) + patches.shape[1:])
            out["encoder_cls"] = agg["cls"].reshape(b, v, -1)
            out["fused_features"] = fused.reshape((b, v) + fused.shape[1:])
            out["transformer_outputs"] = blocks.reshape((blocks.shape[0], b, v) + blocks.shape[2:])
        return out


def _legacy_keywords(inputs: dict[str, Any]) -> dict[str, Any]:
    """The older option arguments (`sparse=`, `keep_all_layers=`) taken out of a call's keyword inputs."""
    return {key: inputs.pop(key) for key in LEGACY_FORWARD_ARGUMENTS if key in inputs}


register(ModelSpec(
    name="mapanything",
    model_class=MapAnything,
    config_class=MapAnythingConfig,
    checkpoint_help=(
        "download and convert the weights on first use by naming their Hugging Face repo: "
        "--checkpoint facebook/map-anything (pip install 'jaxsparse[hub]'); or offline: download "
        "model.safetensors of facebook/map-anything, run `jaxsparse convert --model mapanything "
        "--input model.safetensors --output checkpoints/mapanything` and pass --checkpoint checkpoints/mapanything "
        "(or use --random-init for a smoke test)"
    ),
    read_inputs=read_view_inputs,
))
