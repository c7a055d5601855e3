"""`jaxsparse bench model --breakdown`: where the time of one forward goes, per component.

Method (per-stage jitted timings): the forward is cut at module boundaries into stages, each compiled
alone with the shapes, dtypes and weights it has inside the forward:

- encoder: `patch_embed` (ImageNet normalisation, conv, cls + pos-embed + registers), the DINO blocks,
  the final norm;
- frame / global blocks, per block: `norm1`, `qkv` (the fused projection), `qk_rope` (head split,
  qk-norm, 2D RoPE), `attention` (the kernel), `proj`, `residual1` (LayerScale + add), `norm2`, `mlp`,
  `residual2`; sparse global blocks add `mask` (block-mask prediction and its stats), `split` and
  `merge` (the special/patch layout copies), and `attention` is then the block-sparse kernel of the
  patch queries plus the dense rows of the special queries;
- `layout`: the token concatenations between stages (special tokens in front of the patches, the
  concat(frame, global) of each round that the heads read, the patch slices the DPT heads read);
- heads: VGGT's camera head (with the pose-encoding -> camera conversion) and each DPT head; π³'s three
  head decoders and its output heads (pixel shuffle, camera head, points).

A stage that runs once per block takes the stacked weights and a traced layer index (a dynamic slice,
as inside the model's `lax.scan`); it is timed at layer 0 and counted once per layer. The stages and
the whole compiled forward are timed round-robin in one process (`repeats` rounds, medians), so load
from other processes hits them alike. The check: `sum_ratio` = (sum of stage seconds x count) /
(whole forward seconds), and `sum_check` passes when it is within 10% of 1. Parts not timed: the
in-place write of a kept round into the buffer the heads read, and the RoPE tables (constants).

`compose` runs every layer through the same stages and returns the model's outputs: a test checks
that the stages are the forward, cut in pieces.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxsparse import attention as attn_lib
from jaxsparse import geometry
from jaxsparse.kernels import block_sparse_attention, dense_attention
from jaxsparse.kernels.common import accumulation_dtype
from jaxsparse.layers import Rope2D, chunked_map, normalize_images, patch_positions
from jaxsparse.models import ForwardOptions

Array = jax.Array
SUM_TOLERANCE = 0.10
MODELS = ("vggt", "pi3")

# stage name (last dotted part) -> the part it is reported under
PART_OF_STAGE = {
    "norm1": "norms_rope", "qk_rope": "norms_rope", "norm2": "norms_rope",
    "qkv": "attention_proj", "proj": "attention_proj",
    "attention": "attention", "mask": "mask",
    "split": "layout", "merge": "layout",
    "mlp": "mlp",
    "residual1": "residual", "residual2": "residual",
}


@dataclasses.dataclass
class Stage:
    """One compiled piece of the forward, its first call's arguments and its timings."""

    name: str
    component: str
    part: str
    count: int
    compiled: Callable
    args: tuple
    compile_seconds: float
    samples: list[float] = dataclasses.field(default_factory=list)

    def call(self) -> Any:
        return jax.block_until_ready(self.compiled(*self.args))


def _signature(args: tuple) -> tuple:
    leaves, treedef = jax.tree.flatten(args)
    return treedef, tuple((tuple(np.shape(a)), str(jnp.result_type(a))) for a in leaves)


class Recorder:
    """Compiles each stage once (keyed by name), calls it, and keeps the first call's arguments for
    timing. `all_layers`: per-block stages run for every layer (composition) instead of layer 0.
    `share`: a hashable that, with the argument shapes, identifies the computation, so that stages of
    the same computation (the frame and global blocks' norms, projections and MLPs) share one compile."""

    def __init__(self, all_layers: bool = False):
        self.all_layers = all_layers
        self.stages: dict[str, Stage] = {}
        self.shared: dict[tuple, Callable] = {}

    def layers(self, count: int) -> range:
        return range(count if self.all_layers else 1)

    def __call__(self, name: str, component: str, part: str, count: int, fn: Callable, *args: Any,
                 share: Any = None) -> Any:
        stage = self.stages.get(name)
        if stage is None:
            start = time.perf_counter()
            key = None if share is None else (share, _signature(args))
            compiled = self.shared.get(key) if key is not None else None
            if compiled is None:
                compiled = jax.jit(fn).lower(*args).compile()
                if key is not None:
                    self.shared[key] = compiled
            stage = Stage(name, component, part, count, compiled, args, time.perf_counter() - start)
            self.stages[name] = stage
            return stage.call()
        return jax.block_until_ready(stage.compiled(*args))


def _sliced(graphdef: nnx.GraphDef, state: nnx.State, index: Array) -> nnx.Module:
    """Layer `index` of a stacked module, sliced inside the compiled stage as the model's scan does."""
    return nnx.merge(graphdef, jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, index, keepdims=False), state))


def _split(module: nnx.Module | None) -> tuple[Any, Any]:
    return (None, None) if module is None else nnx.split(module)


def run_block(rec: Recorder, component: str, stack: nnx.Module, x: Array, index: int, count: int,
              rope: Rope2D | None, attend: Callable) -> Array:
    """Layer `index` of a stack of `layers.Block`s on x `[N, T, C]` through its stages (module docstring).
    attend(rec, q, k, v) -> o runs the attention stages."""
    i = jnp.asarray(index, jnp.int32)
    norm1, qkv, proj = _split(stack.norm1), _split(stack.attn.qkv), _split(stack.attn.proj)
    q_norm, k_norm = _split(stack.attn.q_norm), _split(stack.attn.k_norm)
    norm2, mlp = _split(stack.norm2), _split(stack.mlp)
    ls1, ls2 = _split(stack.ls1), _split(stack.ls2)
    heads = stack.attn.num_heads

    def apply(split):
        graphdef = split[0]

        def fn(state, i, x):
            return _sliced(graphdef, state, i)(x)

        return fn

    def qk_rope(qn_state, kn_state, i, qkv_out, rope):
        n, t, c3 = qkv_out.shape
        parts = qkv_out.reshape(n, t, 3, heads, c3 // (3 * heads))
        q, k, v = parts[:, :, 0], parts[:, :, 1], parts[:, :, 2]
        if q_norm[0] is not None:
            q, k = _sliced(q_norm[0], qn_state, i)(q), _sliced(k_norm[0], kn_state, i)(k)
        if rope is not None:
            q, k = rope.apply(q), rope.apply(k)
        return q, k, v

    def output(state, i, o):
        n, t, h, d = o.shape
        return _sliced(proj[0], state, i)(o.reshape(n, t, h * d))

    def residual(split):
        def fn(state, i, x, branch):
            return x + (branch if split[0] is None else _sliced(split[0], state, i)(branch))

        return fn

    def stage(name, fn, *args, graphdefs=()):
        share = (name, heads, *graphdefs)  # the same computation in another stack of the same structure
        return rec(f"{component}.{name}", component, PART_OF_STAGE[name], count, fn, *args, share=share)

    h = stage("norm1", apply(norm1), norm1[1], i, x, graphdefs=(norm1[0],))
    qkv_out = stage("qkv", apply(qkv), qkv[1], i, h, graphdefs=(qkv[0],))
    q, k, v = stage("qk_rope", qk_rope, q_norm[1], k_norm[1], i, qkv_out, rope, graphdefs=(q_norm[0], k_norm[0]))
    o = attend(rec, q, k, v)
    branch = stage("proj", output, proj[1], i, o, graphdefs=(proj[0],))
    x = stage("residual1", residual(ls1), ls1[1], i, x, branch, graphdefs=(ls1[0],))
    h = stage("norm2", apply(norm2), norm2[1], i, x, graphdefs=(norm2[0],))
    branch = stage("mlp", apply(mlp), mlp[1], i, h, graphdefs=(mlp[0],))
    return stage("residual2", residual(ls2), ls2[1], i, x, branch, graphdefs=(ls2[0],))


def frame_attend(component: str, count: int) -> Callable:
    def attend(rec, q, k, v):
        return rec(f"{component}.attention", component, "attention", count, attn_lib.frame_attention, q, k, v)

    return attend


def global_attend(component: str, count: int, layout: attn_lib.TokenLayout,
                  sparse: attn_lib.SparseConfig | None) -> Callable:
    """The stages of `attention.frames_global_attention` (dense, or the paper's sparse path)."""
    if sparse is not None and (sparse.specials != "dense_specials" or sparse.hilbert):
        raise ValueError(f"breakdown: only the default sparse path (specials='dense_specials', no hilbert) "
                         f"is broken down, got specials={sparse.specials!r}, hilbert={sparse.hilbert}")
    rows_per_seq = layout.frames

    def joined(a):
        return a.reshape(a.shape[0] // rows_per_seq, layout.tokens, *a.shape[2:])

    def dense(q, k, v):
        return attn_lib.frames_global_attention(layout, None)(q, k, v)[0]

    def split(q, k, v):
        return tuple(attn_lib.split_tokens(joined(a), layout) for a in (q, k, v))

    def mask(q_patch, k_patch):
        block_mask = attn_lib.predict_mask(q_patch, k_patch, sparse)
        stats = {"block_sparsity": block_mask.block_sparsity(), "skipped_fraction":
                 attn_lib.skipped_fraction(block_mask, layout)}
        return block_mask, stats

    def attention(q_special, q_patch, k_patch, v_patch, k_special, v_special, k, v, block_mask):
        sinks = {"sink_k": k_special, "sink_v": v_special} if layout.special else {}
        out_patch = block_sparse_attention(q_patch, k_patch, v_patch, block_mask, backend=sparse.backend, **sinks)
        out_special = dense_attention(q_special, joined(k), joined(v)) if layout.special else q_special
        return out_special, out_patch

    def merge(out_special, out_patch):
        out = attn_lib.merge_tokens(out_special, out_patch, layout)
        return out.reshape(out.shape[0] * rows_per_seq, -1, *out.shape[2:])

    def attend(rec, q, k, v):
        def stage(name, fn, *args):
            return rec(f"{component}.{name}", component, PART_OF_STAGE[name], count, fn, *args)

        if sparse is None:
            return stage("attention", dense, q, k, v)
        (q_special, q_patch), (k_special, k_patch), (v_special, v_patch) = stage("split", split, q, k, v)
        block_mask, _ = stage("mask", mask, q_patch, k_patch)
        outs = stage("attention", attention, q_special, q_patch, k_patch, v_patch, k_special, v_special, k, v,
                     block_mask)
        return stage("merge", merge, *outs)

    return attend


def _glue(frame_out: Array, global_out: Array, current: Array, keep: Array) -> Array:
    """concat(frame, global) of a round, selected into its slot of the kept buffer the heads read
    (`run_alternating` does this in every round; the in-place write itself is not timed)."""
    return jnp.where(keep, jnp.concatenate([frame_out, global_out], axis=-1), current)


def run_encoder(rec: Recorder, encoder: nnx.Module, images: Array, dtype: Any) -> Array:
    """`DinoEncoder` on images `[B, S, H, W, 3]` in [0, 1] -> patch tokens `[B*S, h*w, C]`."""
    b, s, h, w, _ = images.shape
    graphdef, state = nnx.split(encoder)
    depth = encoder.cfg.depth

    def patch_embed(state, images):
        return nnx.merge(graphdef, state).tokens_in(normalize_images(images.reshape(b * s, h, w, 3), dtype))

    x = rec("encoder.patch_embed", "encoder", "patch_embed", 1, patch_embed, state, images)
    attend = frame_attend("encoder", depth)
    for i in rec.layers(depth):
        x = run_block(rec, "encoder", encoder.blocks, x, i, depth, None, attend)
    norm_graphdef, norm_state = nnx.split(encoder.norm)
    skip = 1 + encoder.cfg.num_register_tokens

    def final_norm(state, x):
        return nnx.merge(norm_graphdef, state)(x)[:, skip:]

    return rec("encoder.norm", "encoder", "norms_rope", 1, final_norm, norm_state, x)


def run_rounds(rec: Recorder, frame_blocks: nnx.Module, global_blocks: nnx.Module, tokens: Array, rope: Rope2D,
               layout: attn_lib.TokenLayout, sparse: attn_lib.SparseConfig | None, rounds: int,
               kept: tuple[int, ...]) -> dict[int, Array]:
    """The alternating rounds -> {kept round: concat(frame, global) `[B*S, P, 2C]`}. With layer 0 only,
    its output stands for every kept round (same shapes)."""
    frame = frame_attend("frame_blocks", rounds)
    outs = {}
    if sparse is not None and sparse.layers is not None:
        raise ValueError("breakdown: a sparse config with chosen layers is not broken down (all global layers "
                         f"sparse or none), got layers={sparse.layers}")
    glob = global_attend("global_blocks", rounds, layout, sparse)
    for i in rec.layers(rounds):
        frame_out = run_block(rec, "frame_blocks", frame_blocks, tokens, i, rounds, rope, frame)
        tokens = run_block(rec, "global_blocks", global_blocks, frame_out, i, rounds, rope, glob)
        slot = jnp.zeros(frame_out.shape[:-1] + (2 * frame_out.shape[-1],), frame_out.dtype)
        out = rec("layout.round_concat", "layout", "round_concat", rounds, _glue, frame_out, tokens, slot,
                  jnp.asarray(i in kept))
        if i in kept or not rec.all_layers:
            outs[i] = out
    if not rec.all_layers:
        outs = {i: outs[0] for i in kept}
    return outs


def vggt_stages(rec: Recorder, model: nnx.Module, images: Array, sparse: attn_lib.SparseConfig | None
                ) -> dict[str, Array]:
    """VGGT's forward (no track head) through the stages -> its outputs."""
    cfg, agg = model.cfg, model.aggregator
    b, s, h, w, _ = images.shape
    gh, gw = h // cfg.patch_size, w // cfg.patch_size
    patches = run_encoder(rec, agg.patch_embed, images, agg.dtype)
    agg_graphdef, agg_state = nnx.split(agg)

    def tokens_in(state, patches):
        return jnp.concatenate([nnx.merge(agg_graphdef, state).special_tokens(b, s), patches], axis=1)

    tokens = rec("layout.tokens_in", "layout", "tokens_in", 1, tokens_in, agg_state, patches)
    rope = Rope2D.create(patch_positions(gh, gw, cfg.num_special), cfg.embed_dim // cfg.num_heads, cfg.rope_freq,
                         agg.dtype)
    layout = attn_lib.TokenLayout(frames=s, special=cfg.num_special, patch=gh * gw, grid_h=gh, grid_w=gw)
    kept = run_rounds(rec, agg.frame_blocks, agg.global_blocks, tokens, rope, layout, sparse, cfg.depth,
                      cfg.kept_layers())
    layers = {i: t.reshape((b, s) + t.shape[1:]) for i, t in kept.items()}
    out: dict[str, Array] = {}
    if model.camera_head is not None:
        cam_graphdef, cam_state = nnx.split(model.camera_head)

        def camera(state, last):
            encodings = nnx.merge(cam_graphdef, state)(last[:, :, 0])
            extrinsic, intrinsic = geometry.pose_encoding_to_extri_intri(encodings[-1], (h, w))
            return encodings[-1], extrinsic, intrinsic

        out["pose_enc"], out["extrinsic"], out["intrinsic"] = rec(
            "camera_head", "camera_head", "camera_head", 1, camera, cam_state, layers[cfg.depth - 1])
    ps = cfg.num_special
    for name, head, conf_name in (("depth", model.depth_head, "depth_conf"),
                                  ("world_points", model.point_head, "world_points_conf")):
        if head is None:
            continue
        head_name = "depth_head" if name == "depth" else "point_head"

        def inputs(*feats):
            return [f[:, :, ps:].reshape((b * s, -1, f.shape[-1])) for f in feats]

        feats = rec(f"layout.{head_name}_inputs", "layout", f"{head_name}_inputs", 1, inputs,
                    *[layers[i] for i in head.cfg.layers])
        head_graphdef, head_state = nnx.split(head)

        def run_head(state, feats, head_graphdef=head_graphdef):
            dpt = nnx.merge(head_graphdef, state)
            pred, conf = chunked_map(lambda f: dpt(list(f), image_hw=(h, w)), tuple(feats), cfg.frames_chunk_size)
            return pred.reshape((b, s) + pred.shape[1:]), conf.reshape((b, s) + conf.shape[1:])

        out[name], out[conf_name] = rec(head_name, head_name, head_name, 1, run_head, head_state, feats)
    return out


def pi3_stages(rec: Recorder, model: nnx.Module, images: Array, sparse: attn_lib.SparseConfig | None
               ) -> dict[str, Array]:
    """π³'s forward through the stages -> its outputs."""
    cfg = model.cfg
    b, n, h, w, _ = images.shape
    grid_hw = (h // cfg.patch_size, w // cfg.patch_size)
    r = cfg.num_register_tokens
    patches = run_encoder(rec, model.encoder, images, model.dtype)
    model_graphdef, model_state = nnx.split(model)

    def tokens_in(state, patches):
        regs = nnx.merge(model_graphdef, state).register_token[...][0].astype(model.dtype)
        return jnp.concatenate([jnp.broadcast_to(regs, (b * n, r, cfg.embed_dim)), patches], axis=1)

    tokens = rec("layout.tokens_in", "layout", "tokens_in", 1, tokens_in, model_state, patches)
    rope = Rope2D.create(patch_positions(*grid_hw, r), cfg.embed_dim // cfg.num_heads, cfg.rope_freq, model.dtype)
    layout = attn_lib.TokenLayout(frames=n, special=r, patch=grid_hw[0] * grid_hw[1], grid_h=grid_hw[0],
                                  grid_w=grid_hw[1])
    dec_out = run_rounds(rec, model.frame_blocks, model.global_blocks, tokens, rope, layout, sparse, cfg.rounds,
                         (cfg.rounds - 1,))[cfg.rounds - 1]
    head_rope = Rope2D.create(patch_positions(*grid_hw, r), cfg.head.dim // cfg.head.num_heads, cfg.rope_freq,
                              model.dtype)
    hidden = {}
    for name in ("point", "conf", "camera"):
        graphdef, state = nnx.split(getattr(model, f"{name}_decoder"))

        def decoder(state, dec_out, rope, graphdef=graphdef):
            module = nnx.merge(graphdef, state)
            return chunked_map(lambda t: module(t, rope)[0], dec_out, cfg.frames_chunk_size)

        hidden[name] = rec(f"{name}_decoder", "head_decoders", f"{name}_decoder", 1, decoder, state, dec_out,
                           head_rope, share=("head_decoder", graphdef))
    def output_heads(state, point, conf, camera):
        pi3 = nnx.merge(model_graphdef, state)
        point_head, conf_head, camera_head = pi3.point_head, pi3.conf_head, pi3.camera_head

        def per_chunk(t):
            point, conf, camera = (a[:, r:].astype(model.head_dtype) for a in t)
            point_raw = point_head(point, grid_hw).astype(accumulation_dtype(model.head_dtype))  # as `Pi3.heads`
            depth = jnp.exp(point_raw[..., 2:])
            local_points = jnp.concatenate([point_raw[..., :2] * depth, depth], axis=-1)
            pose = camera_head(camera)["camera_poses"]
            points = jnp.einsum("mij,mhwj->mhwi", pose[:, :3, :3], local_points) + pose[:, None, None, :3, 3]
            return points, local_points, conf_head(conf, grid_hw), pose

        outs = chunked_map(per_chunk, (point, conf, camera), cfg.frames_chunk_size)
        return tuple(a.reshape((b, n) + a.shape[1:]) for a in outs)

    keys = ("points", "local_points", "conf", "camera_poses")
    values = rec("output_heads", "output_heads", "output_heads", 1, output_heads, model_state, hidden["point"],
                 hidden["conf"], hidden["camera"])
    return dict(zip(keys, values, strict=True))


def _plan(name: str) -> Callable:
    if name == "vggt":
        return vggt_stages
    if name == "pi3":
        return pi3_stages
    raise ValueError(f"--breakdown: the stages are defined for {MODELS}, got model {name!r}")


def compose(model: nnx.Module, images: Array, sparse: attn_lib.SparseConfig | None = None) -> dict[str, Array]:
    """Every layer of the forward through the breakdown's stages -> the model's outputs (for tests)."""
    return _plan(model.name)(Recorder(all_layers=True), model, images, sparse)


def breakdown(model: nnx.Module, images: Array, sparse: attn_lib.SparseConfig | None = None, repeats: int = 1,
              verify: bool = False, progress=sys.stderr) -> dict[str, Any]:
    """Per-stage timings of `model` on images `[B, S, H, W, 3]` (module docstring) -> one JSON-ready record.

    verify: afterwards run every layer through the (already compiled) stages and record, per output, the
    rel L2 of the composed result against the whole forward (`composition_rel_l2`; costs one more forward)."""
    plan = _plan(model.name)
    if repeats < 1:
        raise ValueError(f"--repeats: expected a positive integer, got {repeats}")
    load_before = os.getloadavg()
    graphdef, state = nnx.split(model)

    def forward(state, images):
        return nnx.merge(graphdef, state)(images, options=ForwardOptions(sparse=sparse))

    start = time.perf_counter()
    whole = jax.jit(forward).lower(state, images).compile()
    forward_compile = time.perf_counter() - start
    rec = Recorder()
    plan(rec, model, images, sparse)
    stages = list(rec.stages.values())
    if progress is not None:
        print(f"[breakdown] {len(stages)} stages compiled in {sum(s.compile_seconds for s in stages):.1f} s, "
              f"forward in {forward_compile:.1f} s", file=progress, flush=True)
    forward_samples = []
    for _ in range(repeats):
        begin = time.perf_counter()
        jax.block_until_ready(whole(state, images))
        forward_samples.append(time.perf_counter() - begin)
        for stage in stages:
            begin = time.perf_counter()
            stage.call()
            stage.samples.append(time.perf_counter() - begin)
    forward_seconds = statistics.median(forward_samples)
    rows = []
    for stage in stages:
        each = statistics.median(stage.samples)
        rows.append({"stage": stage.name, "component": stage.component, "part": stage.part, "count": stage.count,
                     "seconds_each": each, "seconds": each * stage.count, "compile_seconds": stage.compile_seconds,
                     "samples": stage.samples})
    total = sum(row["seconds"] for row in rows)
    for row in rows:
        row["share"] = row["seconds"] / total
        row["of_forward"] = row["seconds"] / forward_seconds
    summary: dict[str, dict[str, float]] = {}
    for row in rows:
        component = summary.setdefault(row["component"], {})
        component[row["part"]] = component.get(row["part"], 0.0) + row["seconds"]
    ratio = total / forward_seconds
    composition = None
    if verify:
        rec.all_layers = True
        composed = jax.device_get(plan(rec, model, images, sparse))
        reference = jax.device_get(whole(state, images))
        composition = {key: _rel_l2(value, reference[key]) for key, value in composed.items()}
    return {
        "method": "per-stage jitted timings (jaxsparse.benchmarks.breakdown)",
        "forward_seconds": forward_seconds,
        "forward_samples": forward_samples,
        "forward_compile_seconds": forward_compile,
        "stages_compile_seconds": sum(s.compile_seconds for s in stages),
        "stages_sum_seconds": total,
        "sum_ratio": ratio,
        "sum_check": "pass" if abs(ratio - 1) <= SUM_TOLERANCE else "fail",
        "sum_tolerance": SUM_TOLERANCE,
        "components": {name: {"seconds": sum(parts.values()), "share": sum(parts.values()) / total, "parts": {
            part: {"seconds": sec, "share": sec / total} for part, sec in parts.items()}}
            for name, parts in summary.items()},
        "stages": rows,
        "composition_rel_l2": composition,
        "repeats": repeats,
        "load_average": {"before": load_before, "after": os.getloadavg()},
        "cpu_count": os.cpu_count(),
        "device": jax.devices()[0].device_kind,
    }


def _rel_l2(a: Any, b: Any) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(float(np.linalg.norm(b)), 1e-300))


def table(record: dict[str, Any]) -> str:
    """Human-readable summary of a breakdown record: component, part, seconds, share."""
    lines = [f"{'component':<22} {'part':<22} {'seconds':>9} {'share':>7}"]
    for component, entry in record["components"].items():
        for part, values in entry["parts"].items():
            lines.append(f"{component:<22} {part:<22} {values['seconds']:>9.4f} {values['share']:>7.1%}")
        lines.append(f"{component:<22} {'(total)':<22} {entry['seconds']:>9.4f} {entry['share']:>7.1%}")
    lines.append(f"sum of stages {record['stages_sum_seconds']:.3f} s, whole forward "
                 f"{record['forward_seconds']:.3f} s, "
                 f"ratio {record['sum_ratio']:.3f} ({record['sum_check']}, tolerance {SUM_TOLERANCE:.0%})")
    return "\n".join(lines)


def sample_images(frames: int, height: int, width: int, seed: int = 0) -> Array:
    """The benchmark input: uniform random images `[1, frames, height, width, 3]` in [0, 1]."""
    return jax.random.uniform(jax.random.key(seed), (1, frames, height, width, 3), jnp.float32)


__all__ = ["SUM_TOLERANCE", "breakdown", "compose", "sample_images", "table"]
