"""π³ (yyfz/Pi3) in Flax NNX: DINOv2 patch encoder, alternating frame/global decoder with 5 register
tokens, three transformer head decoders, pixel-shuffle point/confidence heads and an SVD camera head.

Input images `[B, N, H, W, 3]` in [0, 1] (H, W multiples of 14). Outputs are channels-last with the
upstream names: `points`, `local_points` `[B, N, H, W, 3]`, `conf` (raw logits) `[B, N, H, W, 1]`,
`camera_poses` `[B, N, 4, 4]` (camera-to-world, OpenCV). No frame is special: permuting the input
frames permutes every output. Global attention goes through `jaxsparse.attention.global_attention`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from jaxsparse import attention as attn_lib
from jaxsparse import geometry
from jaxsparse import images as images_lib
from jaxsparse.kernels.common import accumulation_dtype
from jaxsparse.layers import (
    PARAM_DTYPE,
    Block,
    BlockConfig,
    DinoConfig,
    DinoEncoder,
    Rope2D,
    check_images,
    chunked_map,
    compute_dtype,
    create_stack,
    frame_attend,
    linear,
    normalize_images,
    patch_positions,
    run_alternating,
    scan_stack,
)
from jaxsparse.models.base import ForwardOptions, ModelConfig, ModelSpec, preset, register

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class HeadDecoderConfig:
    """A `TransformerDecoder`: Linear(2C -> dim), `depth` frame-wise RoPE blocks (LayerNorm eps 1e-6,
    no LayerScale, no qk-norm), Linear(dim -> out)."""

    dim: int = 1024
    depth: int = 5
    num_heads: int = 16
    mlp_ratio: float = 4.0

    def block(self) -> BlockConfig:
        return BlockConfig(dim=self.dim, num_heads=self.num_heads, mlp_ratio=self.mlp_ratio, norm_eps=1e-6)


@dataclasses.dataclass(frozen=True)
class Pi3Config(ModelConfig):
    """π³ architecture; the defaults are the released model (ViT-L encoder, 'large' decoder)."""

    embed_dim: int = 1024  # decoder width; must equal the encoder width (upstream has no projection)
    decoder_depth: int = 36  # decoder blocks: even ones frame-wise, odd ones global
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 5
    init_values: float = 0.01
    norm_eps: float = 1e-6  # decoder block norms
    qk_norm_eps: float = 1e-5  # torch's default: the block does not pass its eps to the qk-norms
    rope_freq: float = 100.0
    patch_size: int = 14
    encoder: DinoConfig = DinoConfig(mask_token=False)
    head: HeadDecoderConfig = HeadDecoderConfig()
    point_dim: int = 1024  # output width of the point and conf decoders
    camera_dim: int = 512  # output width of the camera decoder = camera head width
    # encoder, decoder and head decoders (auto: `jaxsparse.precision.auto_dtype`)
    dtype: str = "auto"
    # pixel-shuffle and camera heads: None = at least float32, float64 in a float64 model (upstream under CUDA
    # autocast); "bfloat16" = upstream under CPU autocast (its fp32 regions are CUDA-only); the exp of the
    # depth, the points, the SVD and the pose always run in at least float32
    head_dtype: str | None = None
    frames_chunk_size: int = 8  # frames per chunk in the frame-wise head decoders and heads

    def __post_init__(self):
        if self.encoder.embed_dim != self.embed_dim:
            raise ValueError(
                f"embed_dim: the decoder width must equal the encoder width {self.encoder.embed_dim}, "
                f"got {self.embed_dim}"
            )
        if self.decoder_depth % 2:
            raise ValueError(f"decoder_depth: expected an even number of blocks, got {self.decoder_depth}")

    @property
    def rounds(self) -> int:
        """(frame, global) block pairs = number of global layers."""
        return self.decoder_depth // 2

    @property
    def num_special(self) -> int:
        """Special tokens per frame in the decoder: the registers (there is no camera token)."""
        return self.num_register_tokens

    def block(self) -> BlockConfig:
        return BlockConfig(
            dim=self.embed_dim,
            num_heads=self.num_heads,
            mlp_ratio=self.mlp_ratio,
            norm_eps=self.norm_eps,
            qk_norm=True,
            qk_norm_eps=self.qk_norm_eps,
            layer_scale=self.init_values,
        )

    @classmethod
    @preset("pi3", default=True)
    def pi3(cls) -> Pi3Config:
        """π³ as released (yyfz233/Pi3)."""
        return cls()

    @classmethod
    @preset("small")
    def small(cls) -> Pi3Config:
        """A small π³ (~10M parameters, head_dim 64) for smoke tests, demos and benchmarks on CPU."""
        return cls(
            embed_dim=256,
            decoder_depth=6,
            num_heads=4,
            encoder=DinoConfig(embed_dim=256, depth=4, num_heads=4, mask_token=False),
            head=HeadDecoderConfig(dim=128, depth=2, num_heads=2),
            point_dim=128,
            camera_dim=128,
        )


class HeadDecoder(nnx.Module):
    """Upstream `TransformerDecoder`: projects -> frame-wise RoPE blocks -> linear_out."""

    def __init__(self, cfg: HeadDecoderConfig, in_dim: int, out_dim: int, *, dtype: Any, rngs: nnx.Rngs):
        self.projects = linear(in_dim, cfg.dim, dtype=dtype, rngs=rngs)
        block = cfg.block()
        self.blocks = create_stack(lambda r: Block(block, dtype=dtype, rngs=r), cfg.depth, rngs)
        self.linear_out = linear(cfg.dim, out_dim, dtype=dtype, rngs=rngs)

    def __call__(self, x: Array, rope: Rope2D) -> tuple[Array, Array]:
        """x `[M, P, 2C]` (register tokens included) -> (out `[M, P, out]`, block outputs `[M, depth, P, dim]`)."""

        def step(block, h, _):
            h, _ = block(h, rope)
            return h, h

        h, block_outs = scan_stack(self.blocks, self.projects(x), step)
        return self.linear_out(h), jnp.moveaxis(block_outs, 0, 1)


class PixelShuffleHead(nnx.Module):
    """Upstream `LinearPts3d`: per-patch Linear(dim -> c*p*p), then pixel shuffle to `[M, H, W, c]`."""

    def __init__(self, dim: int, channels: int, patch_size: int, *, dtype: Any, rngs: nnx.Rngs):
        self.channels = channels
        self.patch_size = patch_size
        self.proj = linear(dim, channels * patch_size**2, dtype=dtype, rngs=rngs)

    def __call__(self, tokens: Array, grid_hw: tuple[int, int]) -> Array:
        """tokens `[M, h*w, dim]` (patches only) -> `[M, h*p, w*p, c]`."""
        m = tokens.shape[0]
        (gh, gw), p, c = grid_hw, self.patch_size, self.channels
        # channel k = ch*p*p + i*p + j of patch (y, x) is pixel (p*y + i, p*x + j) of channel ch
        x = self.proj(tokens).reshape(m, gh, gw, c, p, p).transpose(0, 1, 4, 2, 5, 3)
        return x.reshape(m, gh * p, gw * p, c)


class ResidualMlp(nnx.Module):
    """Upstream `ResConvBlock` (per-token Linear layers despite the name): x + relu(L3 relu(L2 relu(L1 x)))."""

    def __init__(self, dim: int, *, dtype: Any, rngs: nnx.Rngs):
        self.res_conv1 = linear(dim, dim, dtype=dtype, rngs=rngs)
        self.res_conv2 = linear(dim, dim, dtype=dtype, rngs=rngs)
        self.res_conv3 = linear(dim, dim, dtype=dtype, rngs=rngs)

    def __call__(self, x: Array) -> Array:
        h = jax.nn.relu(self.res_conv1(x))
        h = jax.nn.relu(self.res_conv2(h))
        return x + jax.nn.relu(self.res_conv3(h))


def svd_rotation(rot9: Array) -> Array:
    """`[..., 9]` -> nearest proper rotation `[..., 3, 3]` of the row-normalised row-major 3x3 M:
    with M^T = U S V^T, R = V diag(1, 1, det(V U^T)) U^T (independent of the SVD's sign choices)."""
    m = rot9.reshape(rot9.shape[:-1] + (3, 3))
    m = m / jnp.maximum(jnp.linalg.norm(m, axis=-1, keepdims=True), 1e-12)
    u, _, vh = jnp.linalg.svd(jnp.swapaxes(m, -1, -2))
    v, u_t = jnp.swapaxes(vh, -1, -2), jnp.swapaxes(u, -1, -2)
    det = jnp.linalg.det(v @ u_t)
    flip = jnp.stack([jnp.ones_like(det), jnp.ones_like(det), det], axis=-1)
    return v @ (flip[..., :, None] * u_t)


class CameraHead(nnx.Module):
    """Two residual MLPs per token, mean over patches, MLP, then translation and SVD rotation."""

    def __init__(self, dim: int, *, dtype: Any, rngs: nnx.Rngs):
        self.res_conv = nnx.List([ResidualMlp(dim, dtype=dtype, rngs=rngs) for _ in range(2)])
        self.more_mlps = nnx.List([linear(dim, dim, dtype=dtype, rngs=rngs) for _ in range(2)])
        self.fc_t = linear(dim, 3, dtype=dtype, rngs=rngs)
        self.fc_rot = linear(dim, 9, dtype=dtype, rngs=rngs)

    def __call__(self, tokens: Array) -> dict[str, Array]:
        """tokens `[M, h*w, dim]` (patches only) -> `camera_poses [M, 4, 4]` and the raw features."""
        for block in self.res_conv:
            tokens = block(tokens)
        feat = jnp.mean(tokens, axis=1)
        for layer in self.more_mlps:
            feat = jax.nn.relu(layer(feat))
        translation, rot9 = self.fc_t(feat), self.fc_rot(feat)
        acc = accumulation_dtype(rot9.dtype)
        translation, rot9 = translation.astype(acc), rot9.astype(acc)  # SVD and pose in at least float32
        rotation = svd_rotation(rot9)
        pose = geometry.as_homogeneous(jnp.concatenate([rotation, translation[..., None]], axis=-1))
        return {"cam_feat": feat, "cam_t_raw": translation, "cam_rot9_raw": rot9, "camera_poses": pose}


class Pi3(nnx.Module):
    """π³: `model(images [B, N, H, W, 3]) -> dict` of point maps, confidence logits and camera poses."""

    name = "pi3"

    def __init__(self, cfg: Pi3Config, *, rngs: nnx.Rngs):
        self.cfg = cfg
        dtype = compute_dtype(cfg.dtype)
        head_dtype = accumulation_dtype(dtype) if cfg.head_dtype is None else compute_dtype(cfg.head_dtype)
        self.dtype, self.head_dtype = dtype, head_dtype
        c = cfg.embed_dim
        self.encoder = DinoEncoder(cfg.encoder, dtype=dtype, rngs=rngs)
        # the same register tokens for every frame: no reference frame (permutation equivariance)
        self.register_token = nnx.Param(
            jax.random.normal(rngs.params(), (1, 1, cfg.num_register_tokens, c), PARAM_DTYPE) * 1e-6
        )
        block = cfg.block()
        # upstream decoder.{2j} and decoder.{2j+1}
        self.frame_blocks = create_stack(lambda r: Block(block, dtype=dtype, rngs=r), cfg.rounds, rngs)
        self.global_blocks = create_stack(lambda r: Block(block, dtype=dtype, rngs=r), cfg.rounds, rngs)
        self.point_decoder = HeadDecoder(cfg.head, 2 * c, cfg.point_dim, dtype=dtype, rngs=rngs)
        self.conf_decoder = HeadDecoder(cfg.head, 2 * c, cfg.point_dim, dtype=dtype, rngs=rngs)
        self.camera_decoder = HeadDecoder(cfg.head, 2 * c, cfg.camera_dim, dtype=dtype, rngs=rngs)
        self.point_head = PixelShuffleHead(cfg.point_dim, 3, cfg.patch_size, dtype=head_dtype, rngs=rngs)
        self.conf_head = PixelShuffleHead(cfg.point_dim, 1, cfg.patch_size, dtype=head_dtype, rngs=rngs)
        self.camera_head = CameraHead(cfg.camera_dim, dtype=head_dtype, rngs=rngs)

    @property
    def patch_size(self) -> int:
        return self.cfg.patch_size

    def preprocess(self, images: Any, mode: str | None = None) -> images_lib.Preprocessed:
        """π³'s `load_images_as_tensor`: "resize" (default) or "none"."""
        return images_lib.preprocess_pi3(images, mode="resize" if mode is None else mode, patch_size=self.patch_size)

    def prepare_inputs(self, prepared: images_lib.Preprocessed, **inputs: Any) -> dict[str, Array]:
        """π³ takes no inputs besides the images."""
        given = sorted(k for k, v in inputs.items() if v is not None)
        if "query_points" in given:
            raise ValueError("query_points: the pi3 model has no track head; tracking needs VGGT")
        if given:
            raise ValueError(f"{given[0]}: not an input of the pi3 model (it takes images only)")
        return {}

    def token_count(self, frames: int, image_hw: tuple[int, int]) -> int:
        return frames * (self.cfg.num_special + (image_hw[0] // self.patch_size) * (image_hw[1] // self.patch_size))

    def aggregate(self, images: Array, *legacy: Any, options: ForwardOptions | None = None,
                  projections: dict[str, Array] | None = None, **legacy_keywords: Any) -> dict[str, Array]:
        """Encoder + decoder. images `[B, N, H, W, 3]` in [0, 1] -> `dec_out [B*N, P, 2C]` =
        concat(last frame block, last global block) and `attention_stats` (arrays `[decoder_depth // 2]`);
        with `keep_all_layers` also `enc_patch_tokens [B*N, hw, C]`, `dec_tokens_in [B*N, P, C]` and
        `dec_hidden [decoder_depth, B*N, P, C]`. P = registers + h*w tokens per frame. options as `__call__`'s."""
        options = ForwardOptions.of_call(options, legacy, legacy_keywords, "Pi3.aggregate")
        keep_all_layers = options.keep_all_layers
        check_images(images, self.cfg.patch_size, layout="[B, N, H, W, 3]")
        cfg = self.cfg
        b, n, h, w, _ = images.shape
        grid_hw = (h // cfg.patch_size, w // cfg.patch_size)
        attend = frame_attend(options.parallel, n)
        patches = self.encoder(normalize_images(images.reshape(b * n, h, w, 3), self.dtype), attend)
        r = cfg.num_register_tokens
        regs = jnp.broadcast_to(self.register_token[...][0].astype(self.dtype), (b * n, r, cfg.embed_dim))
        tokens = jnp.concatenate([regs, patches], axis=1)
        rope = Rope2D.create(patch_positions(*grid_hw, r), cfg.embed_dim // cfg.num_heads, cfg.rope_freq, self.dtype)
        layout = attn_lib.TokenLayout(frames=n, special=r, patch=grid_hw[0] * grid_hw[1], grid_h=grid_hw[0],
                                      grid_w=grid_hw[1])
        kept, rounds_out, stats = run_alternating(
            self.frame_blocks, self.global_blocks, tokens, rope, layout, options.sparse,
            kept=(cfg.rounds - 1,), keep_all=keep_all_layers, skip=options.skip_layers, capture=options.capture,
            projections=projections, parallel=options.parallel,
        )
        capture = stats.pop("capture", None)
        out = {"dec_out": kept[0], "attention_stats": stats}
        if capture is not None:
            out["attention_capture"] = capture
        if keep_all_layers:
            # [rounds, BN, P, 2C] -> [depth, BN, P, C]: block 2j is the frame half of round j
            c = cfg.embed_dim
            hidden = jnp.stack([rounds_out[..., :c], rounds_out[..., c:]], axis=1)
            out["dec_hidden"] = hidden.reshape((cfg.decoder_depth,) + rounds_out.shape[1:-1] + (c,))
            out["enc_patch_tokens"] = patches
            out["dec_tokens_in"] = tokens
        return out

    def heads(self, dec_out: Array, image_hw: tuple[int, int]) -> dict[str, Array]:
        """Frame-wise heads: dec_out `[M, P, 2C]` -> per-frame outputs, leading axis M (rows independent)."""
        cfg = self.cfg
        r = cfg.num_register_tokens
        grid_hw = (image_hw[0] // cfg.patch_size, image_hw[1] // cfg.patch_size)
        rope = Rope2D.create(
            patch_positions(*grid_hw, r), cfg.head.dim // cfg.head.num_heads, cfg.rope_freq, self.dtype
        )
        out: dict[str, Array] = {}
        hidden = {}
        for name in ("point", "conf", "camera"):
            hidden[name], out[f"{name}_decoder_block_out"] = getattr(self, f"{name}_decoder")(dec_out, rope)
            out[f"{name}_hidden"] = hidden[name]
        # the decoders attend over the register tokens too; only now are they dropped
        geometry_dtype = accumulation_dtype(self.head_dtype)  # exp, points and poses in at least float32
        point_raw = self.point_head(hidden["point"][:, r:].astype(self.head_dtype), grid_hw).astype(geometry_dtype)
        depth = jnp.exp(point_raw[..., 2:])
        local_points = jnp.concatenate([point_raw[..., :2] * depth, depth], axis=-1)
        out["point_raw"] = point_raw
        out["local_points"] = local_points
        out["conf"] = self.conf_head(hidden["conf"][:, r:].astype(self.head_dtype), grid_hw)
        out.update(self.camera_head(hidden["camera"][:, r:].astype(self.head_dtype)))
        pose = out["camera_poses"]
        out["points"] = jnp.einsum("mij,mhwj->mhwi", pose[:, :3, :3], local_points) + pose[:, None, None, :3, 3]
        return out

    def __call__(
        self,
        images: Array,
        *legacy: Any,
        options: ForwardOptions | None = None,
        projections: dict[str, Array] | None = None,
        **legacy_keywords: Any,
    ) -> dict[str, Any]:
        """images `[B, N, H, W, 3]` in [0, 1] -> `points`, `local_points`, `conf`, `camera_poses` and
        `attention_stats` (`block_sparsity`, `skipped_fraction`: arrays `[decoder_depth // 2]`, one per
        global layer). `keep_all_layers` adds the intermediates, batch-major: `enc_patch_tokens
        [B, N, hw, C]`, `dec_tokens_in [B, N, P, C]`, `dec_hidden [decoder_depth, B, N, P, C]`, `dec_out
        [B, N, P, 2C]`, `{point,conf,camera}_hidden [B, N, P, out]`, `{..}_decoder_block_out [head depth,
        B, N, P, dim]`, `point_raw [B, N, H, W, 3]` (channel 2 = log depth), `cam_feat`, `cam_t_raw`,
        `cam_rot9_raw`. options: the static `ForwardOptions`; the older `sparse` / `keep_all_layers` arguments
        warn once (`ForwardOptions.of_call`)."""
        cfg = self.cfg
        options = ForwardOptions.of_call(options, legacy, legacy_keywords, "Pi3")
        keep_all_layers = options.keep_all_layers
        dec = self.aggregate(images, options=options, projections=projections)
        b, n, h, w, _ = images.shape
        heads = chunked_map(lambda t: self.heads(t, (h, w)), dec["dec_out"], cfg.frames_chunk_size, options.mesh)

        def frames_view(t: Array, axis: int = 0) -> Array:
            return t.reshape(t.shape[:axis] + (b, n) + t.shape[axis + 1 :])

        out: dict[str, Any] = {k: frames_view(heads[k]) for k in ("points", "local_points", "conf", "camera_poses")}
        out["attention_stats"] = dec["attention_stats"]
        if "attention_capture" in dec:
            out["attention_capture"] = dec["attention_capture"]
        if keep_all_layers:
            for key in ("enc_patch_tokens", "dec_tokens_in", "dec_out"):
                out[key] = frames_view(dec[key])
            out["dec_hidden"] = frames_view(dec["dec_hidden"], axis=1)
            for name in ("point", "conf", "camera"):
                out[f"{name}_hidden"] = frames_view(heads[f"{name}_hidden"])
                blocks = jnp.moveaxis(heads[f"{name}_decoder_block_out"], 1, 0)
                out[f"{name}_decoder_block_out"] = frames_view(blocks, axis=1)
            for key in ("point_raw", "cam_feat", "cam_t_raw", "cam_rot9_raw"):
                out[key] = frames_view(heads[key])
        return out

    def to_reconstruction(self, outputs: dict[str, Any], image_hw: tuple[int, int]) -> dict[str, Any]:
        """π³ outputs -> the model-independent fields of a `Reconstruction` (batch-first, `[B, S, ...]`).

        `world_points [B, S, H, W, 3]` = points; `world_points_conf`, `depth_conf` `[B, S, H, W]` = sigmoid
        of the logits; `depth [B, S, H, W]` = z of the local points; `extrinsic [B, S, 3, 4]` OpenCV
        world-to-camera, the inverse of π³'s camera-to-world poses; `intrinsic [B, S, 3, 3]` fitted to the
        local points by `geometry.intrinsics_from_local_points`: per frame, confidence-weighted (sigmoid)
        linear least squares of the pixel centres `u + 0.5`, `v + 0.5` against `x/z`, `y/z`, principal
        point fixed at the image centre; `depth_points` = depth unprojected with these cameras.
        `extras`: `conf_logits [B, S, H, W]` (raw), `local_points`, `camera_poses` (camera-to-world).
        """
        local_points = outputs["local_points"]
        if tuple(local_points.shape[2:4]) != tuple(image_hw):
            raise ValueError(f"image_hw: expected {tuple(local_points.shape[2:4])} (the point maps), got {image_hw}")
        logits = outputs["conf"][..., 0]
        probability = jax.nn.sigmoid(logits)
        depth = local_points[..., 2]
        extrinsic = geometry.c2w_to_w2c(outputs["camera_poses"])
        intrinsic = geometry.intrinsics_from_local_points(local_points, conf=probability)
        return {
            "world_points": outputs["points"],
            "world_points_conf": probability,
            "depth": depth,
            "depth_conf": probability,
            "depth_points": geometry.depth_to_world_points(depth, extrinsic, intrinsic),
            "extrinsic": extrinsic,
            "intrinsic": intrinsic,
            "extras": {"conf_logits": logits, "local_points": local_points, "camera_poses": outputs["camera_poses"]},
        }


register(ModelSpec(
    name="pi3",
    model_class=Pi3,
    config_class=Pi3Config,
    checkpoint_help=(
        "download and convert the weights on first use by naming their Hugging Face repo: "
        "--checkpoint yyfz233/Pi3 (pip install 'jaxsparse[hub]'); or offline: download "
        "model.safetensors of yyfz233/Pi3, run `jaxsparse convert --model pi3 "
        "--input model.safetensors --output checkpoints/pi3` and pass --checkpoint checkpoints/pi3 "
        "(or use --random-init for a smoke test)"
    ),
    export_defaults={
        "cloud": dict(points="world", conf_percentile=None, conf_threshold=0.1, depth_edge_rtol=0.03, max_points=None,
                      source="Pi3 example.py: sigmoid(conf) > 0.1 and not depth_edge(depth, rtol=0.03)"),
        "colmap": dict(points="world", conf_percentile=None, conf_threshold=0.1, depth_edge_rtol=0.03,
                       max_points=100_000,
                       source="Pi3 example.py filter, capped at 100000 points as VGGT demo_colmap.py"),
    },
))
