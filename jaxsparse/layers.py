"""Building blocks shared by VGGT, pi3 and MapAnything: norms, MLP, attention with qk-norm and 2D RoPE,
pre-norm transformer blocks, stacked (scanned) block lists, the alternating frame / global rounds and
the DINOv2 patch encoder.

Parameters are stored in float32 (`param_dtype`) and cast to the compute `dtype` where they are
used; norms and softmax statistics accumulate in at least float32 (float64 in x64 mode).
In a 16-bit model every matmul (`Linear`, `Conv`) takes 16-bit operands and accumulates in float32
(`preferred_element_type`), the elementwise work right after it (bias, GELU/SiLU, LayerScale, residual
add) stays in float32 and the result is cast back once; float32 and float64 models are unchanged.
Activations are channels-last: tokens `[..., T, C]`, images `[N, H, W, C]`.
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
from jaxsparse import parallel as parallel_lib
from jaxsparse import sharding
from jaxsparse.kernels.common import accumulation_dtype, balanced_chunks, from_bits, to_bits
from jaxsparse.precision import auto_dtype

Array = jax.Array
PARAM_DTYPE = jnp.float32


def compute_dtype(name: str) -> Any:
    """Config dtype name -> dtype; "auto" is `jaxsparse.precision.auto_dtype()`: bfloat16 on GPU/TPU and on
    CPUs where bfloat16 was measured faster (AMX-BF16 with jax 0.10.x), float32 on other CPUs."""
    if name == "auto":
        return auto_dtype()
    try:
        return jnp.dtype(name)
    except TypeError as exc:
        raise ValueError(f"dtype: expected auto, float32, bfloat16, float16 or float64, got {name!r}") from exc


def is_half(dtype: Any) -> bool:
    """bfloat16 or float16."""
    return jnp.issubdtype(dtype, jnp.floating) and jnp.dtype(dtype).itemsize == 2


def matmul_output_dtype(dtype: Any) -> Any:
    """`preferred_element_type` of a matmul computing in `dtype`: float32 for 16-bit floats, else None (the
    input dtype: float32 and float64 matmuls are left exactly as they were)."""
    return jnp.dtype(jnp.float32) if dtype is not None and is_half(dtype) else None


def gelu(x: Array) -> Array:
    return jax.nn.gelu(x, approximate=False)


def dense_init() -> Callable:
    return nnx.initializers.lecun_normal()


class LayerNorm(nnx.Module):
    """LayerNorm over the last axis, computed in `accumulation_dtype` (two-pass variance)."""

    def __init__(self, dim: int, eps: float, *, affine: bool = True, dtype: Any = jnp.float32):
        self.eps = eps
        self.dtype = dtype
        self.scale = nnx.Param(jnp.ones((dim,), PARAM_DTYPE)) if affine else None
        self.bias = nnx.Param(jnp.zeros((dim,), PARAM_DTYPE)) if affine else None

    def __call__(self, x: Array) -> Array:
        acc = accumulation_dtype(x.dtype)
        x32 = x.astype(acc)
        mean = jnp.mean(x32, axis=-1, keepdims=True)
        centred = x32 - mean
        var = jnp.mean(centred * centred, axis=-1, keepdims=True)
        y = centred * jax.lax.rsqrt(var + self.eps)
        if self.scale is not None:
            y = y * self.scale[...].astype(acc) + self.bias[...].astype(acc)
        return y.astype(self.dtype)


class Linear(nnx.Linear):
    """`nnx.Linear` (kernel `[in, out]`) whose 16-bit dots accumulate in float32, bias added to the float32
    sum. `layer(x)` returns the compute dtype (one cast); `layer(x, wide=True)` the float32 sum, for the
    elementwise work that follows (the caller casts back once). Float32/float64: plain `nnx.Linear`."""

    def __call__(self, x: Array, wide: bool = False) -> Array:
        y = super().__call__(x)
        return y if wide else y.astype(self.dtype)


class Conv(nnx.Conv):
    """`nnx.Conv` (kernel HWIO) with the dot forms of `Linear` (XLA lowers 1x1 and patch convolutions to
    dots); `wide=True` returns the float32 sum of a 16-bit layer."""

    def __call__(self, x: Array, wide: bool = False) -> Array:
        y = super().__call__(x)
        return y if wide else y.astype(self.dtype)


def linear(din: int, dout: int, *, dtype: Any, rngs: nnx.Rngs, use_bias: bool = True) -> Linear:
    return Linear(din, dout, use_bias=use_bias, dtype=dtype, param_dtype=PARAM_DTYPE, kernel_init=dense_init(),
                  preferred_element_type=matmul_output_dtype(dtype), rngs=rngs)


def conv(cin: int, cout: int, kernel: tuple[int, int], *, strides: tuple[int, int] = (1, 1), padding: Any = "VALID",
         use_bias: bool = True, dtype: Any, rngs: nnx.Rngs) -> Conv:
    return Conv(cin, cout, kernel, strides=strides, padding=padding, use_bias=use_bias, dtype=dtype,
                param_dtype=PARAM_DTYPE, preferred_element_type=matmul_output_dtype(dtype), rngs=rngs)


class Mlp(nnx.Module):
    """fc1 -> exact GELU -> fc2; in a 16-bit model the GELU runs on fc1's float32 sum, cast back once."""

    def __init__(self, dim: int, hidden: int, out: int | None = None, *, dtype: Any, rngs: nnx.Rngs):
        self.fc1 = linear(dim, hidden, dtype=dtype, rngs=rngs)
        self.fc2 = linear(hidden, out or dim, dtype=dtype, rngs=rngs)

    def __call__(self, x: Array, wide: bool = False) -> Array:
        """`wide`: return fc2's float32 sum (16-bit model), for a residual add in float32."""
        hidden = gelu(self.fc1(x, wide=True)).astype(self.fc1.dtype)
        return self.fc2(hidden, wide=wide)


def swiglu_hidden(dim: int, mlp_ratio: float) -> int:
    """Hidden width of DINOv2's SwiGLU FFN: 2/3 of `dim * mlp_ratio`, rounded up to a multiple of 8."""
    return (int(int(dim * mlp_ratio) * 2 / 3) + 7) // 8 * 8


class SwiGLU(nnx.Module):
    """Fused SwiGLU FFN: `w12` (dim -> 2*hidden) split in halves (a | b), `w3(silu(a) * b)`."""

    def __init__(self, dim: int, hidden: int, *, dtype: Any, rngs: nnx.Rngs):
        self.hidden = hidden
        self.w12 = linear(dim, 2 * hidden, dtype=dtype, rngs=rngs)
        self.w3 = linear(hidden, dim, dtype=dtype, rngs=rngs)

    def __call__(self, x: Array, wide: bool = False) -> Array:
        h = self.w12(x, wide=True)
        gated = (jax.nn.silu(h[..., : self.hidden]) * h[..., self.hidden :]).astype(self.w12.dtype)
        return self.w3(gated, wide=wide)


class LayerScale(nnx.Module):
    def __init__(self, dim: int, init_value: float):
        self.gamma = nnx.Param(jnp.full((dim,), init_value, PARAM_DTYPE))

    def __call__(self, x: Array) -> Array:
        return x * self.gamma[...].astype(x.dtype)


# ----------------------------------------------------------------------------------------------
# 2D rotary position embedding


def patch_positions(grid_h: int, grid_w: int, num_special: int) -> np.ndarray:
    """Per-frame RoPE positions `[num_special + h*w, 2]` as (y, x): specials at 0, patches from 1."""
    ys, xs = np.meshgrid(np.arange(grid_h), np.arange(grid_w), indexing="ij")
    patches = np.stack([ys.reshape(-1), xs.reshape(-1)], axis=-1) + 1
    return np.concatenate([np.zeros((num_special, 2), np.int64), patches], axis=0)


@dataclasses.dataclass(frozen=True)
class Rope2D:
    """cos/sin tables `[T, head_dim]` for one frame's tokens (first half rotated by y, second by x)."""

    cos: Array
    sin: Array

    @classmethod
    def create(cls, positions: np.ndarray, head_dim: int, base: float, dtype: Any) -> Rope2D:
        half = head_dim // 2
        acc = accumulation_dtype(dtype)
        inv_freq = 1.0 / (base ** (jnp.arange(0, half, 2, dtype=acc) / half))
        cos_parts, sin_parts = [], []
        for axis in range(2):
            angles = jnp.asarray(positions[:, axis], acc)[:, None] * inv_freq[None, :]
            angles = jnp.concatenate([angles, angles], axis=-1).astype(dtype)
            cos_parts.append(jnp.cos(angles))
            sin_parts.append(jnp.sin(angles))
        return cls(jnp.concatenate(cos_parts, -1), jnp.concatenate(sin_parts, -1))

    def apply(self, x: Array) -> Array:
        """x `[..., T, H, D]` with the table's T -> rotated x (half-split pairing per axis)."""
        half = x.shape[-1] // 2
        quarter = half // 2

        def rotate(t):  # per axis half: cat(-t[q:], t[:q])
            return jnp.concatenate([-t[..., quarter:], t[..., :quarter]], axis=-1)

        rotated = jnp.concatenate([rotate(x[..., :half]), rotate(x[..., half:])], axis=-1)
        cos = self.cos[:, None, :].astype(x.dtype)
        sin = self.sin[:, None, :].astype(x.dtype)
        return x * cos + rotated * sin


jax.tree_util.register_dataclass(Rope2D, data_fields=["cos", "sin"], meta_fields=[])


# ----------------------------------------------------------------------------------------------
# Attention and blocks


@dataclasses.dataclass(frozen=True)
class BlockConfig:
    """One pre-norm transformer block: `x += ls1*attn(norm1(x)); x += ls2*mlp(norm2(x))`."""

    dim: int
    num_heads: int
    mlp_ratio: float = 4.0
    norm_eps: float = 1e-5
    qk_norm: bool = False
    qk_norm_eps: float = 1e-5
    layer_scale: float | None = None  # None: no LayerScale parameters
    mlp: str = "gelu"  # "gelu": fc1 -> GELU -> fc2 (`Mlp`); "swiglu": DINOv2's fused SwiGLU (`SwiGLU`)

    @property
    def head_dim(self) -> int:
        return self.dim // self.num_heads


class Attention(nnx.Module):
    """Fused-qkv multi-head attention with optional per-head qk LayerNorm and 2D RoPE."""

    def __init__(self, cfg: BlockConfig, *, dtype: Any, rngs: nnx.Rngs):
        self.num_heads = cfg.num_heads
        self.qkv = linear(cfg.dim, 3 * cfg.dim, dtype=dtype, rngs=rngs)
        self.proj = linear(cfg.dim, cfg.dim, dtype=dtype, rngs=rngs)
        if cfg.qk_norm:
            self.q_norm = LayerNorm(cfg.head_dim, cfg.qk_norm_eps, dtype=dtype)
            self.k_norm = LayerNorm(cfg.head_dim, cfg.qk_norm_eps, dtype=dtype)
        else:
            self.q_norm = self.k_norm = None

    def project_qkv(self, x: Array, rope: Rope2D | None) -> tuple[Array, Array, Array]:
        """x `[N, T, C]` -> q, k, v `[N, T, H, D]` (compute dtype) after qk-norm and RoPE; the qk-norms read
        the float32 sum of a 16-bit qkv projection directly."""
        n, t, c = x.shape
        dtype = self.qkv.dtype
        qkv = self.qkv(x, wide=True).reshape(n, t, 3, self.num_heads, c // self.num_heads)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2].astype(dtype)
        if self.q_norm is not None:
            q, k = self.q_norm(q), self.k_norm(k)
        else:
            q, k = q.astype(dtype), k.astype(dtype)
        if rope is not None:
            q, k = rope.apply(q), rope.apply(k)
        return q, k, v

    def output(self, o: Array, wide: bool = False) -> Array:
        """o `[N, T, H, D]` -> `[N, T, C]`; `wide`: the float32 sum of a 16-bit projection."""
        n, t, h, d = o.shape
        return self.proj(o.reshape(n, t, h * d), wide=wide)


Stats = dict[str, Array]
# attend(q, k, v) with q/k/v `[N, T, H, D]` -> (out `[N, T, H, D]`, stats)
AttendFn = Callable[[Array, Array, Array], tuple[Array, Stats]]


def dense_attend(q: Array, k: Array, v: Array) -> tuple[Array, Stats]:
    return attn_lib.frame_attention(q, k, v), attn_lib.empty_stats()


def frame_attend(parallel: Any, frames: int) -> AttendFn:
    """The attention of blocks whose rows are the `frames` frames: `dense_attend`, or with `parallel` (a
    `jaxsparse.parallel.SequenceParallel`) the same within each device's own frames."""
    return dense_attend if parallel is None else parallel.frame_attention(frames)


def global_attend(layout: attn_lib.TokenLayout, sparse: attn_lib.SparseConfig | None, parallel: Any = None,
                  observe: Callable | None = None, projection: dict[str, Array] | None = None) -> AttendFn:
    """The attention of a global block whose rows are the frames of `layout`:
    `attention.frames_global_attention` (with the capture hook `observe` and the layer's learned
    `projection`), or with `parallel` (a `jaxsparse.parallel.SequenceParallel`) the same over the devices'
    frames (which runs neither: `parallel.check_supported` refuses them when the options are built)."""
    if parallel is None:
        return attn_lib.frames_global_attention(layout, sparse, observe, projection)
    return parallel.global_attention(layout, sparse)


class Block(nnx.Module):
    """Pre-norm ViT block; the attention call is injected so one block type serves frame,
    global (dense or sparse) and plain attention."""

    def __init__(self, cfg: BlockConfig, *, dtype: Any, rngs: nnx.Rngs):
        self.norm1 = LayerNorm(cfg.dim, cfg.norm_eps, dtype=dtype)
        self.attn = Attention(cfg, dtype=dtype, rngs=rngs)
        self.norm2 = LayerNorm(cfg.dim, cfg.norm_eps, dtype=dtype)
        if cfg.mlp == "swiglu":
            self.mlp = SwiGLU(cfg.dim, swiglu_hidden(cfg.dim, cfg.mlp_ratio), dtype=dtype, rngs=rngs)
        elif cfg.mlp == "gelu":
            self.mlp = Mlp(cfg.dim, int(cfg.dim * cfg.mlp_ratio), dtype=dtype, rngs=rngs)
        else:
            raise ValueError(f"BlockConfig.mlp: expected 'gelu' or 'swiglu', got {cfg.mlp!r}")
        if cfg.layer_scale is not None:
            self.ls1 = LayerScale(cfg.dim, cfg.layer_scale)
            self.ls2 = LayerScale(cfg.dim, cfg.layer_scale)
        else:
            self.ls1 = self.ls2 = None

    def __call__(self, x: Array, rope: Rope2D | None = None, attend: AttendFn = dense_attend) -> tuple[Array, Stats]:
        """x `[N, T, C]` -> (x `[N, T, C]`, stats of `attend`). `attend` gets q, k, v `[N, T, H, D]`
        after qk-norm and RoPE (applied per row, so positions repeat across the frames of a global call)."""
        q, k, v = self.attn.project_qkv(self.norm1(x), rope)
        o, stats = attend(q, k, v)
        return self.residuals(x, o), stats

    def residuals(self, x: Array, o: Array) -> Array:
        """The block after its attention: x `[N, T, C]` + the attention output o `[N, T, H, D]`, then the MLP.
        16-bit model: LayerScale and the residual add run on the float32 sums, one cast back per branch."""
        branch = self.attn.output(o, wide=True)
        x = (x + (self.ls1(branch) if self.ls1 is not None else branch)).astype(x.dtype)
        branch = self.mlp(self.norm2(x), wide=True)
        return (x + (self.ls2(branch) if self.ls2 is not None else branch)).astype(x.dtype)

    def with_extras(self, x: Array, extras: Array, rope: Rope2D | None, attend: AttendFn
                    ) -> tuple[tuple[Array, Array], Stats]:
        """The block over frame rows x `[N, T, C]` and global-only tokens extras `[B, E, C]` (no RoPE) in one
        attention: `attend((q, q_extra), (k, k_extra), (v, v_extra)) -> ((o, o_extra), stats)`
        (`attention.frames_global_attention` of a layout with `extra`). Returns ((x, extras), stats)."""
        qkv = self.attn.project_qkv(self.norm1(x), rope)
        extra_qkv = self.attn.project_qkv(self.norm1(extras), None)
        (o, o_extra), stats = attend(*zip(qkv, extra_qkv, strict=True))
        return (self.residuals(x, o), self.residuals(extras, o_extra)), stats


# ----------------------------------------------------------------------------------------------
# Stacked blocks: parameters with a leading layer axis, run with lax.scan (compiled once)


def create_stack(make: Callable[[nnx.Rngs], nnx.Module], count: int, rngs: nnx.Rngs) -> nnx.Module:
    """`count` modules built by `make`, stored as one module whose params have a leading layer axis."""

    @nnx.split_rngs(splits=count)
    @nnx.vmap(in_axes=(0,), out_axes=0)
    def build(r: nnx.Rngs):
        return make(r)

    stack = build(rngs)
    stack.stacked_layers = count  # marks the leading layer axis of its parameters (random init, sharding)
    return stack


def slice_layers(state: nnx.State, start: int, stop: int) -> nnx.State:
    return jax.tree.map(lambda a: a[start:stop], state)


def layer_of(stack: nnx.Module, index: int) -> nnx.Module:
    """Layer `index` of a stacked module, as a standalone module (for debugging and tests)."""
    graphdef, state = nnx.split(stack)
    return nnx.merge(graphdef, jax.tree.map(lambda a: a[index], state))


def update_slot(buffer: Array, value: Array, slot: Array, write: Array | bool = True) -> Array:
    """`buffer[slot] = value` where `write` (else unchanged), in place also for 16-bit floats (see `to_bits`)."""
    bits, new = to_bits(buffer), to_bits(value.astype(buffer.dtype))
    current = jax.lax.dynamic_index_in_dim(bits, slot, keepdims=False)
    bits = jax.lax.dynamic_update_index_in_dim(bits, jnp.where(write, new, current), slot, 0)
    return from_bits(bits, buffer)


def scan_stack(
    stacks: nnx.Module | tuple[nnx.Module, ...],
    carry: Any,
    step: Callable[[Any, Any, Any], tuple[Any, Any]],
    xs: Any = None,
    start: int = 0,
    stop: int | None = None,
) -> tuple[Any, Any]:
    """Run `step(layer, carry, x) -> (carry, y)` over layers `[start, stop)` with one lax.scan.

    `stacks` is a stacked module (from `create_stack`) or a tuple of them scanned in lockstep;
    `step` then gets one layer, or the tuple of the layers with the same index.
    """
    single = not isinstance(stacks, tuple)
    stacks = (stacks,) if single else stacks
    splits = [nnx.split(s) for s in stacks]
    count = jax.tree.leaves(splits[0][1])[0].shape[0]
    stop = count if stop is None else stop
    states = tuple(slice_layers(state, start, stop) for _, state in splits)

    def body(c, inputs):
        layer_states, x = from_bits(inputs, (states, xs))
        layers = tuple(nnx.merge(g, st) for (g, _), st in zip(splits, layer_states, strict=True))
        return step(layers[0] if single else layers, c, x)

    return jax.lax.scan(body, carry, to_bits((states, xs)))


def run_blocks(stack: nnx.Module, x: Array, rope: Rope2D | None = None, attend: AttendFn = dense_attend) -> Array:
    """Plain dense stack of `Block`s over x `[N, T, C]` (`attend`: the attention, e.g. frame-local on a mesh)."""

    def step(block, h, _):
        h, _ = block(h, rope, attend)
        return h, None

    x, _ = scan_stack(stack, x, step)
    return x


def sparse_segments(rounds: int, sparse: attn_lib.SparseConfig | None) -> list[tuple[int, int, bool]]:
    """Maximal runs `(start, stop, is_sparse)` of consecutive global layers with the same mode (a skipped
    layer keeps its sparsity mode here: the skip is a `lax.cond` inside its run)."""
    flags = [attn_lib.layer_mode(sparse, i) == attn_lib.SPARSE for i in range(rounds)]
    runs, start = [], 0
    for i in range(1, rounds + 1):
        if i == rounds or flags[i] != flags[start]:
            runs.append((start, i, flags[start]))
            start = i
    return runs


def run_alternating(
    frame_blocks: nnx.Module,
    global_blocks: nnx.Module,
    x: Array,
    rope: Rope2D,
    layout: attn_lib.TokenLayout,
    sparse: attn_lib.SparseConfig | None = None,
    kept: tuple[int, ...] = (),
    keep_all: bool = False,
    *,
    skip: tuple[int, ...] | None = None,
    capture: Any = None,
    projections: dict[str, Array] | None = None,
    parallel: Any = None,
    global_first: bool = False,
    extras: Array | None = None,
) -> tuple[Array | tuple[Array, Array], Array | None, Stats]:
    """Rounds of (frame block, global block) over tokens x `[B*S, P, C]`, S = `layout.frames`.

    Round i runs `frame_blocks[i]` on every frame, then `global_blocks[i]` on the S frames of each
    sequence jointly through `attention.global_attention` (sparse where `sparse` selects global
    layer i). One lax.scan per run of rounds of the same mode, so a dense model compiles one round.
    Returns `kept_out [len(kept), B*S, P, 2C]` (concat(frame_out, global_out) of the `kept` rounds),
    `all_out [rounds, B*S, P, 2C]` (None unless `keep_all`) and the per-global-layer stats `[rounds]`.

    skip: global layers whose whole block is the identity (`lax.cond` inside the scan: skipped work
    is not done; None = no skip path). capture: a `jaxsparse.analysis.CaptureConfig`; its analyses of
    the chosen layers' q/k/v are computed inside the scan and returned as `stats["capture"]`
    (leading axis = the captured layers, in the config's order). projections: learned block-score
    projections `{"w_q", "w_k"}` `[rounds, H, D, D]` (a traced input; layer i's slice goes to global
    layer i inside the scan), used by a `SparseConfig(projections=True)` and by capture quality configs. parallel: a
    `jaxsparse.parallel.SequenceParallel` (frames split over a mesh) for the frame and global attention, as
    `frame_attend` / `global_attend` choose them (it refuses capture and projections: `check_supported`).
    global_first: round i runs `global_blocks[i]` first, then `frame_blocks[i]` (MapAnything); the kept
    and `all_out` layers are then concat(global_out, frame_out), the blocks' outputs in their order.
    extras: global-only tokens `[B, E, C]` (`layout.extra` = E; MapAnything's scale token): they take part
    in every global block (`Block.with_extras`), skip the frame blocks, and the first result becomes the
    pair (kept_out, extras after the last round).
    """
    rounds = jax.tree.leaves(nnx.state(frame_blocks))[0].shape[0]
    heads = global_blocks.attn.num_heads
    if (0 if extras is None else extras.shape[1]) != layout.extra:
        raise ValueError(f"extras: the layout {layout} has {layout.extra} global-only tokens, got "
                         f"{None if extras is None else tuple(extras.shape)}")
    if parallel is not None:
        parallel_lib.check_supported(sparse, capture=capture, projections=projections is not None)
    attend_within_frames = frame_attend(parallel, layout.frames)
    check_layer_projections(projections, rounds, heads, x.shape[-1] // heads, sparse)
    slot = np.array([kept.index(i) if i in kept else 0 for i in range(rounds)], np.int32)
    is_kept = np.array([i in kept for i in range(rounds)])
    buffer = jnp.zeros((len(kept),) + x.shape[:2] + (2 * x.shape[-1],), x.dtype)
    if skip is not None and any(i >= rounds for i in skip):
        raise ValueError(f"skip_layers: {[i for i in skip if i >= rounds]} do not exist; the model has "
                         f"{rounds} global layers (indices 0 to {rounds - 1})")
    if sparse is not None and sparse.layers is not None and any(i >= rounds for i in sparse.layers):
        raise ValueError(f"sparse_layers: {[i for i in sparse.layers if i >= rounds]} do not exist; the model has "
                         f"{rounds} global layers (indices 0 to {rounds - 1})")
    is_skipped = np.array([attn_lib.layer_mode(sparse, i, skip) == attn_lib.SKIPPED for i in range(rounds)])
    observe_layer = None
    captured = np.zeros(rounds, bool)
    capture_slot = np.zeros(rounds, np.int32)
    capture_buf = None
    if capture is not None:
        from jaxsparse.analysis.capture import capture_layer, check_capture_layers

        check_capture_layers(capture, rounds)
        captured = np.array([i in capture.layers for i in range(rounds)])
        capture_slot = np.array([capture.slot(i) or 0 for i in range(rounds)], np.int32)
        dim = x.shape[-1] // heads
        seq = jax.ShapeDtypeStruct((x.shape[0] // layout.frames, layout.tokens, heads, dim), x.dtype)
        one_projection = None if projections is None else jax.tree.map(
            lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype), projections)
        shapes = jax.eval_shape(lambda q, k, v, w: capture_layer(q, k, v, layout, capture, w), seq, seq, seq,
                                one_projection)
        capture_buf = jax.tree.map(lambda s: jnp.zeros((len(capture.layers),) + s.shape, s.dtype), shapes)

        def observe_layer(flag, projection):
            def observe(q, k, v, out):
                return jax.lax.cond(flag, lambda: capture_layer(q, k, v, layout, capture, projection),
                                    lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes))

            return observe

    def make_step(sparse_layer: bool):
        layer_sparse = sparse if sparse_layer else None

        def step(blocks, carry, xs):
            frame_block, global_block = blocks
            tokens, kept_buf, cap_buf = carry
            layer_slot, keep, skipped, is_captured, cap_slot, projection = xs
            observe = observe_layer(is_captured, projection) if observe_layer is not None else None
            uses_projection = layer_sparse is not None and layer_sparse.projections
            attend_globally = global_attend(layout, layer_sparse, parallel, observe,
                                            projection if uses_projection else None)

            def run_frame(h):  # extras skip the frame blocks
                if extras is None:
                    return frame_block(h, rope, attend_within_frames)[0]
                return frame_block(h[0], rope, attend_within_frames)[0], h[1]

            def run_global(h):
                if extras is None:
                    return global_block(h, rope, attend_globally)
                return global_block.with_extras(*h, rope, attend_globally)

            def global_layer(h):
                if skip is None:
                    return run_global(h)
                shapes = jax.eval_shape(run_global, h)
                return jax.lax.cond(
                    skipped,
                    lambda h: (h, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes[1])),
                    run_global,
                    h,
                )

            if global_first:
                first, stats = global_layer(tokens)
                tokens = run_frame(first)
            else:
                first = run_frame(tokens)
                tokens, stats = global_layer(first)
            if cap_buf is not None:
                layer_capture = stats.pop("capture")

                def write(buf, value):
                    current = jax.lax.dynamic_index_in_dim(buf, cap_slot, keepdims=False)
                    return jax.lax.dynamic_update_index_in_dim(buf, jnp.where(is_captured, value, current),
                                                               cap_slot, 0)

                cap_buf = jax.tree.map(write, cap_buf, layer_capture)
            rows_of = (lambda t: t) if extras is None else (lambda t: t[0])
            out = jnp.concatenate([rows_of(first), rows_of(tokens)], axis=-1)
            kept_buf = update_slot(kept_buf, out, layer_slot, keep)
            return (tokens, kept_buf, cap_buf), (stats, out if keep_all else None)

        return step

    carry = (x if extras is None else (x, extras), buffer, capture_buf)
    stats_parts, all_parts = [], []
    for start, stop, sparse_layer in sparse_segments(rounds, sparse):
        carry, (stats, outs) = scan_stack(
            (frame_blocks, global_blocks),
            carry,
            make_step(sparse_layer),
            xs=(slot[start:stop], is_kept[start:stop], is_skipped[start:stop], captured[start:stop],
                capture_slot[start:stop], None if projections is None else slice_layers(projections, start, stop)),
            start=start,
            stop=stop,
        )
        stats_parts.append(stats)
        all_parts.append(outs)
    stats = jax.tree.map(lambda *a: jnp.concatenate(a), *stats_parts)
    if capture_buf is not None:
        stats["capture"] = carry[2]
    all_out = jnp.concatenate(all_parts, axis=0) if keep_all else None
    kept_out = carry[1] if extras is None else (carry[1], carry[0][1])
    return kept_out, all_out, stats


def check_layer_projections(projections: dict[str, Array] | None, rounds: int, heads: int, head_dim: int,
                            sparse: attn_lib.SparseConfig | None) -> None:
    """ValueError unless `projections` is None or `{"w_q", "w_k"}` float `[rounds, heads, head_dim, head_dim]`,
    and present when `sparse` asks for learned projections."""
    if projections is None:
        if attn_lib.layer_mode(sparse) == attn_lib.SPARSE and sparse.projections:
            raise ValueError("projections: SparseConfig(projections=True) needs the learned projection weights "
                             "(jaxsparse.load_projections); none were given")
        return
    if not isinstance(projections, dict) or set(projections) != {"w_q", "w_k"}:
        keys = sorted(projections) if isinstance(projections, dict) else type(projections).__name__
        raise ValueError(f"projections: expected a dict with keys w_q and w_k, got {keys}")
    expected = (rounds, heads, head_dim, head_dim)
    for name, w in projections.items():
        if tuple(np.shape(w)) != expected or not jnp.issubdtype(w.dtype, jnp.floating):
            raise ValueError(f"projections: {name} must be a float array of shape {list(expected)} (global layers, "
                             f"heads, head_dim, head_dim) for this model, got {getattr(w, 'dtype', '?')} "
                             f"{list(np.shape(w))}")


# ----------------------------------------------------------------------------------------------
# DINOv2 ViT/14 patch encoder with registers


@dataclasses.dataclass(frozen=True)
class DinoConfig:
    """DINOv2 ViT with registers as VGGT and pi3 build it (antialiased bicubic pos-embed resize)."""

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    patch_size: int = 14
    img_size: int = 518
    init_values: float = 1.0
    norm_eps: float = 1e-6
    mask_token: bool = True  # VGGT keeps the (unused) mask token, pi3 deletes it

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
        )


class PatchEmbed(nnx.Module):
    def __init__(self, patch: int, dim: int, *, dtype: Any, rngs: nnx.Rngs):
        self.proj = conv(3, dim, (patch, patch), strides=(patch, patch), padding="VALID", dtype=dtype, rngs=rngs)

    def __call__(self, images: Array) -> Array:
        """images `[N, H, W, 3]` -> patch tokens `[N, h*w, C]` in row-major order."""
        x = self.proj(images)
        return x.reshape(x.shape[0], -1, x.shape[-1])


def resize_pos_embed(pos_embed: Array, grid_hw: tuple[int, int], image_hw: tuple[int, int]) -> Array:
    """pos_embed `[1, 1+M*M, C]` -> `[1, 1+h*w, C]`: antialiased bicubic (a=-0.5) of the patch
    grid, computed in at least float32; identity for the native square grid."""
    n = pos_embed.shape[1] - 1
    h, w = grid_hw
    if h * w == n and image_hw[0] == image_hw[1]:
        return pos_embed
    m = int(math.isqrt(n))
    acc = accumulation_dtype(pos_embed.dtype)
    grid = pos_embed[0, 1:].astype(acc).reshape(m, m, -1)
    resized = jax.image.resize(grid, (h, w, grid.shape[-1]), method="bicubic", antialias=True)
    return jnp.concatenate([pos_embed[:, :1].astype(acc), resized.reshape(1, h * w, -1)], axis=1)


class DinoEncoder(nnx.Module):
    """DINOv2 encoder: returns the final-norm patch tokens `[N, h*w, C]` (`x_norm_patchtokens`)."""

    def __init__(self, cfg: DinoConfig, *, dtype: Any, rngs: nnx.Rngs):
        self.cfg = cfg
        self.dtype = dtype
        c = cfg.embed_dim
        self.patch_embed = PatchEmbed(cfg.patch_size, c, dtype=dtype, rngs=rngs)
        self.cls_token = nnx.Param(jnp.zeros((1, 1, c), PARAM_DTYPE))
        self.pos_embed = nnx.Param(jax.random.normal(rngs.params(), (1, 1 + cfg.grid**2, c)) * 0.02)
        self.register_tokens = nnx.Param(jnp.zeros((1, cfg.num_register_tokens, c), PARAM_DTYPE))
        self.mask_token = nnx.Param(jnp.zeros((1, c), PARAM_DTYPE)) if cfg.mask_token else None
        block_cfg = cfg.block()
        self.blocks = create_stack(lambda r: Block(block_cfg, dtype=dtype, rngs=r), cfg.depth, rngs)
        self.norm = LayerNorm(c, cfg.norm_eps, dtype=dtype)

    def tokens_in(self, images: Array) -> Array:
        """images `[N, H, W, 3]` (normalized) -> `[N, 1+R+h*w, C]` = [cls | registers | patches]."""
        n, height, width, _ = images.shape
        grid = (height // self.cfg.patch_size, width // self.cfg.patch_size)
        x = self.patch_embed(images.astype(self.dtype))
        cls = jnp.broadcast_to(self.cls_token[...].astype(x.dtype), (n, 1, x.shape[-1]))
        x = jnp.concatenate([cls, x], axis=1)
        # resized in at least float32, float64 in a float64 model (the table is stored in float32)
        table = self.pos_embed[...].astype(accumulation_dtype(self.dtype))
        x = x + resize_pos_embed(table, grid, (height, width)).astype(x.dtype)
        regs = jnp.broadcast_to(self.register_tokens[...].astype(x.dtype), (n,) + self.register_tokens.shape[1:])
        return jnp.concatenate([x[:, :1], regs, x[:, 1:]], axis=1)

    def __call__(self, images: Array, attend: AttendFn = dense_attend) -> Array:
        x = run_blocks(self.blocks, self.tokens_in(images), attend=attend)
        return self.norm(x)[:, 1 + self.cfg.num_register_tokens :]


def check_images(images: Any, patch_size: int, layout: str = "[B, S, H, W, 3]") -> None:
    """The one check of a model's input: `layout` (batch, frames, H, W, RGB) with H and W multiples of
    `patch_size`."""
    shape = tuple(images.shape)
    if len(shape) != 5 or shape[-1] != 3:
        raise ValueError(f"images: expected {layout} (channels last), got shape {shape}")
    if shape[2] % patch_size or shape[3] % patch_size:
        raise ValueError(
            f"images: H and W must be multiples of {patch_size} (the patch size), got {shape[2]}x{shape[3]}"
        )


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalize_images(images: Array, dtype: Any) -> Array:
    """images in [0, 1], channels last -> ImageNet-normalized, in `dtype` (at least float32 math)."""
    acc = accumulation_dtype(dtype)
    # the constants as upstream holds them: float32 buffers (matters only in a float64 run)
    mean = jnp.asarray(np.float32(IMAGENET_MEAN), acc)
    std = jnp.asarray(np.float32(IMAGENET_STD), acc)
    return ((images.astype(acc) - mean) / std).astype(dtype)


def chunk_rows(rows: int, chunk: int) -> int:
    """Rows per chunk of `chunked_map` over `rows` rows, at most `chunk`: the largest divisor of `rows` up
    to `chunk` if it is over half of it (equal chunks), else the `balanced_chunks` size (the last chunk
    then overlaps the one before)."""
    if rows <= chunk:
        return rows
    divisor = max(d for d in range(1, chunk + 1) if rows % d == 0)
    return divisor if 2 * divisor > chunk else balanced_chunks(rows, chunk)[1]


def chunked_map(fn: Callable[[Any], Any], xs: Any, chunk: int, mesh: Any = None) -> Any:
    """Apply the batched `fn` to the pytree `xs` in chunks of at most `chunk` rows along axis 0 (bounds
    the working set, like upstream's frame chunking); exact because `fn` treats rows independently.
    `fn` is traced and compiled once whatever the row count (a remainder chunk would be a second copy of
    it): chunks of `chunk_rows` rows, where they do not divide the count the last one starting early,
    overlapping the one before (those few rows are computed twice, with the same values).
    mesh: rows split over a `jaxsparse.sharding` mesh: each device maps its own rows (no communication)."""
    if mesh is not None:
        return sharding.frame_parallel(lambda local: chunked_map(fn, local, chunk), mesh, xs)
    n = jax.tree.leaves(xs)[0].shape[0]
    size = chunk_rows(n, chunk)
    if size == n:
        return fn(xs)
    if n % size == 0:
        body = jax.tree.map(lambda a: a.reshape((n // size, size) + a.shape[1:]), xs)
        return jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), jax.lax.map(fn, body))

    def rows(start):
        return jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, size), xs)

    def step(i, out):
        start = jnp.minimum(i * size, n - size)
        return jax.tree.map(lambda o, r: jax.lax.dynamic_update_slice_in_dim(o, r, start, 0), out, fn(rows(start)))

    shapes = jax.eval_shape(fn, rows(0))
    out = jax.tree.map(lambda s: jnp.zeros((n,) + s.shape[1:], s.dtype), shapes)
    return jax.lax.fori_loop(0, -(-n // size), step, out)
