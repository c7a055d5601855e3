"""VGGT (facebookresearch/vggt) in Flax NNX: DINOv2 patch encoder, alternating frame/global
aggregator, iterative camera head and DPT depth/point heads.

Input images `[B, S, H, W, 3]` in [0, 1] (H, W multiples of 14); outputs are channels-last with
the upstream names. Global attention goes through `jaxsparse.attention.global_attention`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxsparse import attention as attn_lib
from jaxsparse import geometry
from jaxsparse import images as images_lib
from jaxsparse.layers import (
    PARAM_DTYPE,
    Block,
    BlockConfig,
    DinoConfig,
    DinoEncoder,
    LayerNorm,
    Mlp,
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
    run_blocks,
)
from jaxsparse.models.base import ForwardOptions, ModelConfig, ModelSpec, preset, register
from jaxsparse.models.dpt import DPTConfig, DPTHead
from jaxsparse.models.track import TrackHead, TrackHeadConfig

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class CameraHeadConfig:
    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4.0
    init_values: float = 0.01
    iterations: int = 4


@dataclasses.dataclass(frozen=True)
class VGGTConfig(ModelConfig):
    """VGGT architecture; the defaults are VGGT-1B."""

    legacy_defaults = {"track_head": None}  # configs saved before the track head existed have no track parameters

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qk_norm: bool = True
    rope_freq: float = 100.0
    init_values: float = 0.01
    patch_size: int = 14
    dino: DinoConfig = DinoConfig()
    camera: CameraHeadConfig | None = CameraHeadConfig()
    depth_head: DPTConfig | None = DPTConfig(output_dim=2, activation="exp")
    point_head: DPTConfig | None = DPTConfig(output_dim=4, activation="inv_log")
    track_head: TrackHeadConfig | None = TrackHeadConfig()
    dtype: str = "auto"  # aggregator compute dtype (auto: `jaxsparse.precision.auto_dtype`)
    head_dtype: str = "float32"  # float32: upstream under CUDA autocast; "bfloat16": upstream under CPU autocast
    frames_chunk_size: int = 8

    @property
    def num_special(self) -> int:
        return 1 + self.num_register_tokens

    def block(self) -> BlockConfig:
        return BlockConfig(
            dim=self.embed_dim,
            num_heads=self.num_heads,
            mlp_ratio=self.mlp_ratio,
            norm_eps=1e-5,
            qk_norm=self.qk_norm,
            qk_norm_eps=1e-5,
            layer_scale=self.init_values,
        )

    def kept_layers(self) -> tuple[int, ...]:
        """Aggregator layers the heads read: the DPT layers and the last one (camera head)."""
        keep = {self.depth - 1}
        for head in (self.depth_head, self.point_head):
            if head is not None:
                keep.update(head.layers)
        if self.track_head is not None:
            keep.update(self.track_head.feature_extractor.layers)
        return tuple(sorted(keep))

    @classmethod
    @preset("vggt-1b", default=True)
    def vggt_1b(cls) -> VGGTConfig:
        """VGGT-1B as released (facebook/VGGT-1B)."""
        return cls()

    @classmethod
    @preset("small")
    def small(cls) -> VGGTConfig:
        """A small VGGT (~12M parameters) for smoke tests, demos and benchmarks on CPU."""
        return cls(
            embed_dim=256,
            depth=6,
            num_heads=4,
            dino=DinoConfig(embed_dim=256, depth=4, num_heads=4),
            camera=CameraHeadConfig(trunk_depth=2, num_heads=4, mlp_ratio=2.0),
            depth_head=DPTConfig(output_dim=2, activation="exp", features=64, out_channels=(32, 64, 128, 128),
                                 layers=(1, 3, 4, 5)),
            point_head=DPTConfig(output_dim=4, activation="inv_log", features=64, out_channels=(32, 64, 128, 128),
                                 layers=(1, 3, 4, 5)),
            track_head=TrackHeadConfig(
                feature_extractor=DPTConfig(features=32, out_channels=(32, 64, 128, 128), layers=(1, 3, 4, 5),
                                            feature_only=True, down_ratio=2, pos_embed=False),
                corr_levels=4, corr_radius=3, hidden_size=64, depth=2,
            ),
        )


class Aggregator(nnx.Module):
    """Patch encoder + `depth` rounds of (frame block, global block)."""

    def __init__(self, cfg: VGGTConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        dtype = compute_dtype(cfg.dtype)
        self.dtype = dtype
        self.patch_embed = DinoEncoder(cfg.dino, dtype=dtype, rngs=rngs)
        c = cfg.embed_dim
        # index 0 along axis 1 is used for the first frame of each sequence, index 1 for the others
        self.camera_token = nnx.Param(jax.random.normal(rngs.params(), (1, 2, 1, c)) * 1e-6)
        self.register_token = nnx.Param(jax.random.normal(rngs.params(), (1, 2, cfg.num_register_tokens, c)) * 1e-6)
        block = cfg.block()
        self.frame_blocks = create_stack(lambda r: Block(block, dtype=dtype, rngs=r), cfg.depth, rngs)
        self.global_blocks = create_stack(lambda r: Block(block, dtype=dtype, rngs=r), cfg.depth, rngs)

    def special_tokens(self, batch: int, frames: int) -> Array:
        """`[B*S, 1+R, C]`: camera then register tokens, first-frame variant for frame 0."""
        tokens = jnp.concatenate([self.camera_token[...], self.register_token[...]], axis=2)
        # a select per frame, not a concatenation along the frames: no communication when frames are sharded
        first = (jnp.arange(frames) == 0)[None, :, None, None]
        per_frame = jnp.where(first, tokens[:, :1], tokens[:, 1:])
        per_frame = jnp.broadcast_to(per_frame, (batch,) + per_frame.shape[1:])
        return per_frame.reshape((batch * frames,) + tokens.shape[2:]).astype(self.dtype)

    def tokens_in(self, images: Array, parallel: Any = None) -> Array:
        """images `[B, S, H, W, 3]` in [0, 1] -> tokens `[B*S, P, C]` entering frame block 0 (`parallel`: a
        `jaxsparse.parallel.SequenceParallel`, the encoder's attention then stays on each device's frames)."""
        b, s, h, w, _ = images.shape
        x = normalize_images(images.reshape(b * s, h, w, 3), self.dtype)
        patches = self.patch_embed(x, frame_attend(parallel, s))
        return jnp.concatenate([self.special_tokens(b, s), patches], axis=1)

    def __call__(self, images: Array, options: ForwardOptions, projections: dict[str, Array] | None = None
                 ) -> dict[str, Any]:
        """Returns `layers` (`{index: [B, S, P, 2C]}` for the kept layers, or all of them when
        `options.keep_all_layers`) and per-global-layer `attention_stats` (arrays `[depth]`).
        projections: learned block-score projections `{"w_q", "w_k"}` `[depth, H, D, D]` (`jaxsparse.projections`)."""
        cfg = self.cfg
        sparse, keep_all_layers = options.sparse, options.keep_all_layers
        b, s, h, w, _ = images.shape
        gh, gw = h // cfg.patch_size, w // cfg.patch_size
        x = self.tokens_in(images, options.parallel)
        rope = Rope2D.create(patch_positions(gh, gw, cfg.num_special), cfg.embed_dim // cfg.num_heads,
                             cfg.rope_freq, self.dtype)
        layout = attn_lib.TokenLayout(frames=s, special=cfg.num_special, patch=gh * gw, grid_h=gh, grid_w=gw)

        kept = cfg.kept_layers()
        kept_out, all_out, stats = run_alternating(
            self.frame_blocks, self.global_blocks, x, rope, layout, sparse, kept, keep_all_layers,
            skip=options.skip_layers, capture=options.capture, projections=projections,
            parallel=options.parallel,
        )
        capture = stats.pop("capture", None)

        def frames_view(t):
            return t.reshape((b, s) + t.shape[1:])

        if keep_all_layers:
            layers = {i: frames_view(all_out[i]) for i in range(cfg.depth)}
        else:
            layers = {i: frames_view(kept_out[j]) for j, i in enumerate(kept)}
        out = {"layers": layers, "attention_stats": stats}
        if capture is not None:
            out["attention_capture"] = capture
        return out


class CameraHead(nnx.Module):
    """Iterative AdaLN-modulated trunk over the camera tokens; attention runs across frames."""

    target_dim = 9

    def __init__(self, cfg: CameraHeadConfig, dim: int, *, dtype: Any, rngs: nnx.Rngs):
        self.cfg = cfg
        self.dtype = dtype
        block = BlockConfig(dim=dim, num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio, norm_eps=1e-5,
                            layer_scale=cfg.init_values)
        self.trunk = create_stack(lambda r: Block(block, dtype=dtype, rngs=r), cfg.trunk_depth, rngs)
        self.token_norm = LayerNorm(dim, 1e-5, dtype=dtype)
        self.trunk_norm = LayerNorm(dim, 1e-5, dtype=dtype)
        self.empty_pose_tokens = nnx.Param(jnp.zeros((1, 1, self.target_dim), PARAM_DTYPE))
        self.embed_pose = linear(self.target_dim, dim, dtype=dtype, rngs=rngs)
        self.pose_modulation = linear(dim, 3 * dim, dtype=dtype, rngs=rngs)
        self.adaln_norm = LayerNorm(dim, 1e-6, affine=False, dtype=dtype)
        self.pose_branch = Mlp(dim, dim // 2, self.target_dim, dtype=dtype, rngs=rngs)

    def __call__(self, camera_tokens: Array) -> Array:
        """camera_tokens `[B, S, 2C]` -> activated pose encodings of every iteration `[iters, B, S, 9]`."""
        tokens = self.token_norm(camera_tokens.astype(self.dtype))
        empty = jnp.broadcast_to(self.empty_pose_tokens[...].astype(self.dtype), tokens.shape[:2] + (9,))
        normed = self.adaln_norm(tokens)

        def iteration(pred, first):
            shift, scale, gate = jnp.split(self.pose_modulation(jax.nn.silu(
                self.embed_pose(jnp.where(first, empty, pred)))), 3, axis=-1)
            modulated = gate * (normed * (1 + scale) + shift) + tokens
            trunk_out = run_blocks(self.trunk, modulated)
            pred = pred + self.pose_branch(self.trunk_norm(trunk_out))
            return pred, activate_pose(pred)

        first = np.arange(self.cfg.iterations) == 0
        _, encodings = jax.lax.scan(iteration, jnp.zeros_like(empty), first)
        return encodings


def activate_pose(enc: Array) -> Array:
    """`absT_quaR_FoV` activations: translation and quaternion linear, FoV relu."""
    return jnp.concatenate([enc[..., :7], jax.nn.relu(enc[..., 7:])], axis=-1)


class VGGT(nnx.Module):
    """VGGT: `model(images [B, S, H, W, 3]) -> dict` of cameras, depth and point maps."""

    name = "vggt"

    def __init__(self, cfg: VGGTConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        head_dtype = compute_dtype(cfg.head_dtype)
        dim_in = 2 * cfg.embed_dim
        self.aggregator = Aggregator(cfg, rngs=rngs)
        self.camera_head = (
            CameraHead(cfg.camera, dim_in, dtype=head_dtype, rngs=rngs) if cfg.camera is not None else None
        )
        self.depth_head = (
            DPTHead(cfg.depth_head, dim_in, cfg.patch_size, dtype=head_dtype, rngs=rngs)
            if cfg.depth_head is not None
            else None
        )
        self.point_head = (
            DPTHead(cfg.point_head, dim_in, cfg.patch_size, dtype=head_dtype, rngs=rngs)
            if cfg.point_head is not None
            else None
        )
        self.track_head = (
            TrackHead(cfg.track_head, dim_in, cfg.patch_size, dtype=head_dtype, rngs=rngs)
            if cfg.track_head is not None
            else None
        )

    @property
    def patch_size(self) -> int:
        return self.cfg.patch_size

    def preprocess(self, images: Any, mode: str | None = None) -> images_lib.Preprocessed:
        """Upstream `load_and_preprocess_images`: "crop" (default), "pad", or "none"."""
        return images_lib.preprocess_vggt(images, mode="crop" if mode is None else mode, patch_size=self.patch_size)

    def prepare_inputs(self, prepared: images_lib.Preprocessed, query_points: Any = None, **unknown: Any
                       ) -> dict[str, Array]:
        """query_points `[N, 2]`: (x, y) pixels of the first original image (pixel centres at integers),
        mapped into the preprocessed frame 0 -> `{"query_points": [1, N, 2]}`."""
        given = sorted(k for k, v in unknown.items() if v is not None)
        if given:
            raise ValueError(f"{given[0]}: not an input of the vggt model (it takes query_points)")
        if query_points is None:
            return {}
        if self.track_head is None:
            raise ValueError("query_points: the vggt model has no track head; tracking needs VGGT with one")
        height, width = (int(v) for v in prepared.original_sizes[0])
        images_lib.validate_query_points(query_points, (height, width))
        if np.ndim(query_points) != 2:
            raise ValueError(f"query_points: expected shape [N, 2] (x, y pixels of the first image), got "
                             f"{np.shape(query_points)}")
        mapped = prepared.to_preprocessed_points(np.asarray(query_points, np.float64), frame=0,
                                                 integer_pixel_centers=True)
        try:
            images_lib.validate_query_points(mapped[None], prepared.image_size_hw, batch=1)
        except ValueError as exc:  # inside the original image, but cut away by the preprocessing
            raise ValueError(f"query_points: inside the first image, but outside the part {prepared.method!r} "
                             f"preprocessing keeps ({exc})") from exc
        return {"query_points": jnp.asarray(mapped[None], jnp.float32)}

    def token_count(self, frames: int, image_hw: tuple[int, int]) -> int:
        return frames * (self.cfg.num_special + (image_hw[0] // self.patch_size) * (image_hw[1] // self.patch_size))

    def __call__(
        self,
        images: Array,
        *legacy: Any,
        options: ForwardOptions | None = None,
        query_points: Array | None = None,
        projections: dict[str, Array] | None = None,
        **legacy_keywords: Any,
    ) -> dict[str, Any]:
        """images `[B, S, H, W, 3]` in [0, 1] -> upstream outputs (channels last) + `attention_stats`.

        With `query_points` `[B, N, 2]` ((x, y) pixels of frame 0) the same aggregator pass also
        feeds the track head: adds `track` `[B, S, N, 2]`, `track_list` `[iters, B, S, N, 2]`, `vis`,
        `conf` `[B, S, N]` (and `track_feature_maps` `[B, S, H/2, W/2, C]` with `keep_all_layers`).
        options: the static `ForwardOptions` (sparsity, keep_all_layers, capture, skips, mesh); the older
        `sparse` / `keep_all_layers` arguments warn once (`ForwardOptions.of_call`).
        projections: learned block-score projections of the global layers (`jaxsparse.projections`)."""
        cfg = self.cfg
        options = ForwardOptions.of_call(options, legacy, legacy_keywords, "VGGT")
        keep_all_layers = options.keep_all_layers
        check_images(images, cfg.patch_size)
        b, s, h, w, _ = images.shape
        if query_points is not None:
            if self.track_head is None:
                raise ValueError("query_points: this model has no track head (config track_head=None)")
            images_lib.validate_query_points(query_points, (h, w), batch=b)  # before the aggregator runs
        agg = self.aggregator(images, options, projections)
        layers = agg["layers"]
        out: dict[str, Any] = {"attention_stats": agg["attention_stats"]}
        if "attention_capture" in agg:
            out["attention_capture"] = agg["attention_capture"]
        if keep_all_layers:
            out["aggregator_outputs"] = jnp.stack([layers[i] for i in range(cfg.depth)])
        ps = cfg.num_special
        if self.camera_head is not None:
            encodings = self.camera_head(layers[cfg.depth - 1][:, :, 0])
            out["pose_enc_list"] = encodings
            out["pose_enc"] = encodings[-1]
            out["extrinsic"], out["intrinsic"] = geometry.pose_encoding_to_extri_intri(encodings[-1], (h, w))
        for name, head, conf_name in (
            ("depth", self.depth_head, "depth_conf"),
            ("world_points", self.point_head, "world_points_conf"),
        ):
            if head is None:
                continue
            feats = [layers[i][:, :, ps:].reshape((b * s, -1, layers[i].shape[-1])) for i in head.cfg.layers]
            run = functools.partial(head, image_hw=(h, w))
            pred, conf = chunked_map(lambda f, run=run: run(list(f)), tuple(feats), cfg.frames_chunk_size,
                                     options.mesh)
            out[name] = pred.reshape((b, s) + pred.shape[1:])
            out[conf_name] = conf.reshape((b, s) + conf.shape[1:])
        if query_points is not None:
            feats = [layers[i][:, :, ps:] for i in self.track_head.cfg.feature_extractor.layers]
            out.update(self.track_head(feats, (h, w), query_points, cfg.frames_chunk_size, keep_all_layers))
        return out

    def to_reconstruction(self, outputs: dict[str, Any], image_hw: tuple[int, int]) -> dict[str, Any]:
        """Reconstruction fields (batch-first): point-head points, depth and its unprojection with the
        predicted cameras, confidences, cameras; tracks when the forward tracked points."""
        depth = outputs["depth"][..., 0]
        fields = {
            "world_points": outputs["world_points"],
            "world_points_conf": outputs["world_points_conf"],
            "depth": depth,
            "depth_conf": outputs["depth_conf"],
            "depth_points": geometry.depth_to_world_points(depth, outputs["extrinsic"], outputs["intrinsic"]),
            "extrinsic": outputs["extrinsic"],
            "intrinsic": outputs["intrinsic"],
            "extras": {"pose_enc": outputs["pose_enc"]},
        }
        if "track" in outputs:
            fields["tracks"] = {"points": outputs["track"], "visibility": outputs["vis"], "confidence": outputs["conf"]}
        return fields




def adjust_random_init(flat: dict[str, Any]) -> dict[str, Any]:
    """Keep a randomly initialized VGGT's outputs in a usable range (smoke tests, demos): small
    final layers, and a camera bias giving a field of view of about 1 rad instead of a relu-clipped
    (infinite-focal) one."""
    for key in list(flat):
        if key.endswith(("pose_branch.fc2.kernel", "output_conv2b.kernel")):
            flat[key] = flat[key] * 0.05
    bias = "camera_head.pose_branch.fc2.bias"
    if bias in flat:
        flat[bias] = flat[bias].copy()
        flat[bias][2] = 2.0  # tz: cameras in front of the scene
        flat[bias][6] = 1.0  # qw: identity rotation
        flat[bias][7:] = 1.0  # fov_h, fov_w in radians
    return flat


register(ModelSpec(
    name="vggt",
    model_class=VGGT,
    config_class=VGGTConfig,
    checkpoint_help=(
        "download and convert the weights on first use by naming their Hugging Face repo: "
        "--checkpoint facebook/VGGT-1B (pip install 'jaxsparse[hub]'); or offline: download "
        "model.pt (or model.safetensors) of facebook/VGGT-1B, run `jaxsparse convert --model vggt "
        "--input model.pt --output checkpoints/vggt-1b` and pass --checkpoint checkpoints/vggt-1b "
        "(or use --random-init for a smoke test)"
    ),
    adjust_random_init=adjust_random_init,
    export_defaults={
        "cloud": dict(points="depth", conf_percentile=50.0, conf_threshold=None, depth_edge_rtol=None,
                      max_points=None,
                      source="VGGT demo_gradio.py: 'Depthmap and Camera Branch', conf_thres=50 (percentile)"),
        "colmap": dict(points="depth", conf_percentile=None, conf_threshold=5.0, depth_edge_rtol=None,
                       max_points=100_000,
                       source="VGGT demo_colmap.py: depth points, conf_thres_value=5, 100000 points"),
    },
))
