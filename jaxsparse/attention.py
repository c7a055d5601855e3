"""Global and frame attention as the models call it.

This is the only module that knows the token layout of a global-attention call
(frames x [special tokens, patch tokens]) and the sparsity policy (`SparseConfig`).
Models call `global_attention` / `frame_attention`; they never call kernels directly.

Layouts: q, k, v are `[batch, tokens, heads, head_dim]` (the `jax.nn.dot_product_attention`
layout); tokens of a global call are in model order, frame-major, each frame being
`[special tokens | patch tokens]`.

Sparse global attention (paper semantics, the fixtures' `out_ideal`): special queries attend densely
to all tokens; patch queries attend, in one softmax, to the patch-key blocks selected by
`predict_block_mask` (blocks of the frame-major patch sequence) plus every special key.

`layer_mode(config, layer, skip)` is the one answer to "is this run / global layer dense, sparse or
skipped": every caller (the forward options, the alternating layers, the kernels' choice here, the
sequence-parallel attention, the memory estimate) asks it. This module knows nothing about meshes: the
sequence-parallel attention is `jaxsparse.parallel`, chosen by `layers.run_alternating`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxsparse.kernels import BACKENDS, block_sparse_attention, dense_attention, predict_block_mask
from jaxsparse.kernels.mask import (
    BLOCK_K,
    BLOCK_Q,
    POOLINGS,
    SPARGE_SIMILARITY,
    BlockMask,
    SelectionRule,
    append_key_blocks,
    check_block_sizes,
    hilbert_gather,
    selector_rule,
)

# dense_specials: the paper (specials dense both ways); no_special: specials pooled and masked like patch
# tokens (one block-sparse attention over the whole sequence); reference_quirk: the reference code's
# kernel key sequence [patch; special], special keys inside the last patch block follow its selection
SPECIALS = ("dense_specials", "no_special", "reference_quirk")
# one global layer's learned block-score projections: {"w_q": [H, D, D], "w_k": [H, D, D]} (jaxsparse.projections)
Projection = dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class TokenLayout:
    """Token layout of one global-attention sequence: `frames x (special + patch)` tokens, then `extra`.

    grid_h, grid_w: the patch grid of a frame (row-major patches), when known; needed by the Hilbert
    reordering and by analyses that name patches by (frame, y, x).
    extra: global-only special tokens after the frames, belonging to no frame (MapAnything's scale token):
    dense both ways like the frames' special tokens; frame attention never sees them.
    """

    frames: int
    special: int
    patch: int
    grid_h: int | None = None
    grid_w: int | None = None
    extra: int = 0

    def __post_init__(self):
        for name in ("frames", "special", "patch", "extra"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 0:
                raise ValueError(f"TokenLayout: {name} must be a non-negative int, got {value!r}")
        if (self.grid_h is None) != (self.grid_w is None):
            raise ValueError(f"TokenLayout: give both grid_h and grid_w or neither, got {self.grid_h}, {self.grid_w}")
        if self.grid_h is not None and (
            not all(isinstance(v, int | np.integer) and not isinstance(v, bool) and v > 0
                    for v in (self.grid_h, self.grid_w))
            or self.grid_h * self.grid_w != self.patch
        ):
            raise ValueError(
                f"TokenLayout: grid_h x grid_w must be positive ints multiplying to patch={self.patch}, "
                f"got {self.grid_h} x {self.grid_w}"
            )

    @property
    def tokens(self) -> int:
        return self.frame_tokens + self.extra

    @property
    def frame_tokens(self) -> int:
        """Tokens of the frames (the sequence without the `extra` tokens)."""
        return self.frames * (self.special + self.patch)

    @property
    def special_tokens(self) -> int:
        """Special tokens of the sequence: every frame's and the `extra` ones."""
        return self.frames * self.special + self.extra

    def patch_token(self, frame: int, y: int, x: int) -> int:
        """Model-order index of the patch token at (y, x) of `frame` (needs the grid)."""
        if self.grid_h is None:
            raise ValueError(f"TokenLayout: {self} has no patch grid (grid_h, grid_w)")
        if not (0 <= frame < self.frames and 0 <= y < self.grid_h and 0 <= x < self.grid_w):
            raise ValueError(f"patch (frame {frame}, y {y}, x {x}) is outside {self.frames} frames of "
                             f"{self.grid_h}x{self.grid_w} patches")
        return frame * (self.special + self.patch) + self.special + y * self.grid_w + x


def hilbert_order(layout: TokenLayout) -> np.ndarray:
    """Gather indices `[F*P]` of the frame-major patch sequence: each frame's patches on the Hilbert curve."""
    if layout.grid_h is None:
        raise ValueError(f"hilbert: the token layout {layout} has no patch grid (grid_h, grid_w)")
    gather = hilbert_gather(layout.grid_h, layout.grid_w)
    return (np.arange(layout.frames)[:, None] * layout.patch + gather[None]).reshape(-1)


def hilbert_tokens(layout: TokenLayout) -> np.ndarray:
    """Gather indices `[T]` of the model-order sequence: patches of each frame on the Hilbert curve,
    special (and extra) tokens in place (`permuted = x[:, order]`; inverse `np.argsort(order)`)."""
    if layout.grid_h is None:
        raise ValueError(f"hilbert: the token layout {layout} has no patch grid (grid_h, grid_w)")
    per_frame = np.concatenate([np.arange(layout.special), layout.special + hilbert_gather(layout.grid_h,
                                                                                            layout.grid_w)])
    frames = (np.arange(layout.frames)[:, None] * (layout.special + layout.patch) + per_frame[None]).reshape(-1)
    return np.concatenate([frames, layout.frame_tokens + np.arange(layout.extra)])


@dataclasses.dataclass(frozen=True)
class SparseConfig:
    """Sparsity policy of the global attention layers.

    sparsity: rho, fraction of patch key blocks dropped per query block (keep `int(nK * (1 - rho))`).
        0 keeps every block, also when a cdf_threshold is given (as the reference: the ratio rule's
        count is a lower bound), so a config with rho = 0 is dense. None means "no ratio rule": then
        cdf_threshold is required and selects alone.
    cdf_threshold: tau, keep the largest prefix of score-sorted blocks whose mass is <= tau + 1e-5.
        With both rules the larger count wins; every row keeps at least one block.
    block_q, block_k: query / key block sizes of the mask (patch tokens).
    pooling: "avg" or "max" pooling of the blocks for scoring.
    backend: kernel of the patch queries, one of `jaxsparse.kernels.BACKENDS`.
    layers: indices of the global layers that are sparse; None means all of them.
    selector: block selection rule, one of `jaxsparse.kernels.mask.SELECTORS` (ablations; default the
        paper's "topk_cdf"; "topk" needs sparsity, "cdf" a cdf_threshold); seed: of "random";
        similarity_threshold: of "sparge" (SpargeAttn's simthreshd1).
    specials: treatment of the special tokens, one of `SPECIALS` (default the paper's "dense_specials").
    hilbert: order each frame's patch tokens along a Hilbert curve before blocking (the reference's
        optional `use_hilbert`; needs the layout's patch grid). The output is in model order.
    projections: score the pooled blocks with learned per-head projections (`jaxsparse.projections`);
        the weights are a traced argument of the forward (`global_attention(..., projection=)`), never
        stored here.

    A dense config (`layer_mode(config) == DENSE`: rho = 0, or every layer excluded) runs the platform's
    best dense kernel, not the sparse machinery at 100%. "Neither rule given" (`sparsity=None` and no
    cdf_threshold) is an error.

    rho and tau are data of the compiled program, not its structure: `program()` is the config a
    compiled forward is keyed and traced with (rho and tau replaced by stand-ins, the three
    "topk_cdf" / "topk" / "cdf" selectors one family), and `selection()` the `SelectionRule` of this
    config's values that the program takes as an argument (`with_rule` puts the traced rule back
    into the program's config inside the trace).
    """

    sparsity: float | None = 0.0
    cdf_threshold: float | None = None
    block_q: int = BLOCK_Q
    block_k: int = BLOCK_K
    pooling: str = "avg"
    backend: str = "auto"
    layers: tuple[int, ...] | None = None
    selector: str = "topk_cdf"
    specials: str = "dense_specials"
    hilbert: bool = False
    seed: int = 0
    similarity_threshold: float = SPARGE_SIMILARITY
    projections: bool = False
    # set by `program()`: sparsity / cdf_threshold are stand-ins, the values arrive as `rule`
    is_program: bool = False
    rule: SelectionRule | None = dataclasses.field(default=None, compare=False, repr=False)

    def __post_init__(self):
        shares = selector_rule(self.selector, self.sparsity, self.cdf_threshold, "SparseConfig")
        for name in ("sparsity", "cdf_threshold"):  # NumPy scalars -> Python floats (binary64, hashable keys)
            if getattr(self, name) is not None:
                object.__setattr__(self, name, float(getattr(self, name)))
        # the host rule of these values, built (and checked) once here; `selection()` hands it out
        object.__setattr__(self, "_selection", None if self.is_program else SelectionRule.of(*shares))
        check_block_sizes(self.block_q, self.block_k, "SparseConfig")
        if self.specials not in SPECIALS:
            raise ValueError(f"SparseConfig: specials must be one of {SPECIALS}, got {self.specials!r}")
        if not isinstance(self.hilbert, bool):
            raise ValueError(f"SparseConfig: hilbert must be a bool, got {self.hilbert!r}")
        if not isinstance(self.projections, bool):
            raise ValueError(f"SparseConfig: projections must be a bool, got {self.projections!r}")
        if not isinstance(self.seed, int | np.integer) or isinstance(self.seed, bool):
            raise ValueError(f"SparseConfig: seed must be an int, got {self.seed!r}")
        if not isinstance(self.similarity_threshold, int | float) or isinstance(self.similarity_threshold, bool):
            raise ValueError(f"SparseConfig: similarity_threshold must be a float, got {self.similarity_threshold!r}")
        if self.pooling not in POOLINGS:
            raise ValueError(f"SparseConfig: pooling must be one of {POOLINGS}, got {self.pooling!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"SparseConfig: backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.layers is not None:
            layers = tuple(self.layers) if isinstance(self.layers, list | tuple) else None
            if layers is None or not all(
                isinstance(i, int | np.integer) and not isinstance(i, bool) and i >= 0 for i in layers
            ):
                raise ValueError(
                    f"SparseConfig: layers must be None or a tuple of non-negative ints, got {self.layers!r}"
                )
            object.__setattr__(self, "layers", tuple(int(i) for i in layers))

    @property
    def is_dense(self) -> bool:
        """`layer_mode(self) == DENSE` (no global layer is sparse)."""
        return layer_mode(self) == DENSE

    def selection(self) -> SelectionRule:
        """The `SelectionRule` of this config's rule (the selector's share of rho and tau): the traced
        `rule` inside a compiled program, else the values' host arrays."""
        if self.rule is not None:
            return self.rule
        if self.is_program:
            raise ValueError("SparseConfig: this is a compiled program's config (program()); its rho and tau "
                             "are traced values: pass them with with_rule(config.selection())")
        return self._selection

    def program(self) -> SparseConfig:
        """The config one compiled program serves for every rho and tau (they become its `rule` argument)."""
        if self.is_program:
            return dataclasses.replace(self, rule=None)
        family = "topk_cdf" if self.selector in ("topk_cdf", "topk", "cdf") else self.selector
        return dataclasses.replace(self, sparsity=PROGRAM_SPARSITY, cdf_threshold=None, selector=family,
                                   is_program=True, rule=None)

    def with_rule(self, rule: SelectionRule) -> SparseConfig:
        """This config selecting with `rule` (a traced `SelectionRule`)."""
        return dataclasses.replace(self, rule=rule)

    def layer_is_sparse(self, index: int) -> bool:
        """`layer_mode(self, index) == SPARSE`."""
        return layer_mode(self, index) == SPARSE


# the rho a program's config holds in place of the traced value (any non-zero rho: the program is sparse)
PROGRAM_SPARSITY = 0.5

DENSE, SPARSE, SKIPPED = "dense", "sparse", "skipped"  # the modes of `layer_mode`


def layer_mode(config: SparseConfig | None, layer: int | None = None, skip: tuple[int, ...] | None = None) -> str:
    """The one answer to "is this run (`layer` None) / global layer `layer` dense, sparse or skipped".

    SKIPPED: `layer` is in `skip` (`ForwardOptions.skip_layers`: the whole global block is the identity).
    DENSE: no config; rho = 0, which keeps every block whatever tau is (as the reference: the ratio count is
    a lower bound), except for the "cdf" selector, which ignores rho; `layers=()`; or `layer` not in
    `config.layers`. SPARSE otherwise (for a run: some layer is sparse).
    """
    if skip is not None and layer is not None and layer in skip:
        return SKIPPED
    if config is None or (config.sparsity == 0 and config.selector != "cdf") or config.layers == ():
        return DENSE
    if layer is not None and config.layers is not None and layer not in config.layers:
        return DENSE
    return SPARSE


def parse_sparsity(text: str, what: str = "--sparsity") -> float | None:
    """A rho as written on a command line: a number, or "none" for no ratio rule (the CDF rule alone, which
    needs a cdf threshold). The value is checked where the `SparseConfig` is built."""
    if text.strip().lower() == "none":
        return None
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{what}: expected a number in [0, 1) or 'none' (CDF rule only), got {text!r}") from None


def empty_stats(dtype=jnp.float32) -> dict[str, jax.Array]:
    """Stats of a dense attention call: nothing skipped."""
    return {"block_sparsity": jnp.zeros((), dtype), "skipped_fraction": jnp.zeros((), dtype)}


def frame_attention(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    """Dense attention within each sequence of the batch, `[B, T, H, D]` -> `[B, T, H, D]`.

    Uses the platform's best dense kernel, memory-bounded when `B * H * T^2` logits would not fit.
    """
    return dense_attention(q, k, v)


def frames_global_attention(layout: TokenLayout, config: SparseConfig | None = None, observe=None,
                            projection: Projection | None = None):
    """The attention function of a global block whose rows are frames.

    Returns `attend(q, k, v)` for q, k, v `[B*S, P, H, D]` (row = one frame of `layout`, P = special +
    patch tokens): the S frames of each sequence are joined frame-major into one `[B, S*P, H, D]`
    sequence for `global_attention`, and the output is split back into frame rows. With `layout.extra`
    (global-only tokens) each of q, k, v is a pair (frame rows, extra `[B, E, H, D]`), appended after the
    frames, and the output is the pair of their outputs.
    observe: optional capture hook `observe(q, k, v, out) -> dict of arrays` on the joined `[B, T, H, D]`
    arrays (the model's own q/k after qk-norm and RoPE); its result is returned as `stats["capture"]`.
    projection: this layer's learned block-score projection (see `global_attention`).
    (Frames split over a mesh: `jaxsparse.parallel.SequenceParallel.global_attention`, the same attention.)
    """

    def attend(q, k, v):
        q, k, v, extra = frame_rows(layout, q, k, v)
        rows, tokens, heads, dim = q.shape

        def joined(a, tail):
            seq = a.reshape(rows // layout.frames, layout.frame_tokens, heads, dim)
            return seq if tail is None else jnp.concatenate([seq, tail], axis=1)

        q_seq, k_seq, v_seq = (joined(a, None if extra is None else extra[i]) for i, a in enumerate((q, k, v)))
        out, stats = global_attention(q_seq, k_seq, v_seq, layout, config, projection)
        if observe is not None:
            stats = {**stats, "capture": observe(q_seq, k_seq, v_seq, out)}
        framed = out[:, : layout.frame_tokens].reshape(rows, tokens, heads, dim)
        return (framed if extra is None else (framed, out[:, layout.frame_tokens :])), stats

    return attend


def frame_rows(layout: TokenLayout, q, k, v) -> tuple[jax.Array, jax.Array, jax.Array, tuple | None]:
    """`frames_global_attention`'s inputs checked: (q, k, v `[B*F, S+P, H, D]`, extra), extra the
    global-only tokens' (q, k, v) `[B, E, H, D]` when `layout.extra` (q, k, v then arrive as pairs), else None."""
    extra = None
    if layout.extra:
        (q, q_extra), (k, k_extra), (v, v_extra) = q, k, v
        extra = (q_extra, k_extra, v_extra)
    rows, tokens = q.shape[:2]
    per_frame = layout.special + layout.patch
    if tokens != per_frame or rows % layout.frames:
        raise ValueError(f"frames_global_attention: q of shape {q.shape} does not hold rows of {layout.frames} "
                         f"frames x {per_frame} tokens ({layout})")
    return q, k, v, extra


def split_tokens(x: jax.Array, layout: TokenLayout) -> tuple[jax.Array, jax.Array]:
    """`[B, T, H, D]` in model order -> (special `[B, F*S + E, H, D]`, patch `[B, F*P, H, D]`), frame-major;
    the layout's `extra` tokens (E) follow the frames' special tokens."""
    batch, _, heads, dim = x.shape
    frames = x[:, : layout.frame_tokens].reshape(batch, layout.frames, layout.special + layout.patch, heads, dim)
    special = frames[:, :, : layout.special].reshape(batch, layout.frames * layout.special, heads, dim)
    patch = frames[:, :, layout.special :].reshape(batch, layout.frames * layout.patch, heads, dim)
    if layout.extra:
        special = jnp.concatenate([special, x[:, layout.frame_tokens :]], axis=1)
    return special, patch


def merge_tokens(special: jax.Array, patch: jax.Array, layout: TokenLayout) -> jax.Array:
    """Inverse of `split_tokens`."""
    batch, _, heads, dim = patch.shape
    own = layout.frames * layout.special
    frames = jnp.concatenate(
        [
            special[:, :own].reshape(batch, layout.frames, layout.special, heads, dim),
            patch.reshape(batch, layout.frames, layout.patch, heads, dim),
        ],
        axis=2,
    ).reshape(batch, layout.frame_tokens, heads, dim)
    return jnp.concatenate([frames, special[:, own:]], axis=1) if layout.extra else frames


def skipped_fraction(mask: BlockMask, layout: TokenLayout, dtype=jnp.float32) -> jax.Array:
    """Fraction of the `T x T` query-key token pairs not computed, averaged over batch and heads.

    Computed: every special row (all T keys) and, per patch query, every special key plus the valid
    tokens of its selected patch-key blocks (a partial last block counts its tokens, not `block_k`).
    """
    tokens, special = layout.tokens, layout.special_tokens
    rows = np.minimum(mask.block_q, mask.q_len - mask.block_q * np.arange(mask.num_q_blocks))
    keys = np.minimum(mask.block_k, mask.k_len - mask.block_k * np.arange(mask.num_k_blocks))
    patch_pairs = jnp.einsum(
        "bhqk,q,k->bh", mask.selected.astype(dtype), jnp.asarray(rows, dtype), jnp.asarray(keys, dtype)
    )
    # Python floats: token-pair counts pass 2^31 at ~46k tokens
    computed = float(special * tokens + mask.q_len * special) + patch_pairs
    return 1 - jnp.mean(computed) / float(tokens * tokens)


def global_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    layout: TokenLayout,
    config: SparseConfig | None = None,
    projection: Projection | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Attention over all frames of a sequence: q, k, v `[B, T, H, D]` -> (out `[B, T, H, D]`, stats).

    config None or dense: the best dense kernel, zero stats. Otherwise sparse (module docstring), with
    stats `block_sparsity` (1 - mean of the patch-block mask) and `skipped_fraction` (fraction of all
    T x T query-key pairs not computed; special rows and columns count as computed). Static shapes:
    works under jit and inside `lax.scan`. Stats are float32 (float64 for float64 inputs).
    projection: `{"w_q", "w_k"}` `[H, D, D]`, the layer's learned block-score projections; required by
    (and only used with) a sparse `SparseConfig(projections=True)`.
    """
    if q.ndim != 4 or q.shape != k.shape or q.shape != v.shape:
        raise ValueError(
            f"global_attention: q, k, v must all be [B, T, H, D] of one shape; got q {q.shape}, "
            f"k {k.shape}, v {v.shape}"
        )
    if q.shape[1] != layout.tokens:
        raise ValueError(
            f"global_attention: q has {q.shape[1]} tokens but the layout {layout} has {layout.tokens}"
        )
    if config is not None and not isinstance(config, SparseConfig):
        raise TypeError(
            f"global_attention: config must be a SparseConfig or None, got {type(config).__name__}"
        )
    stats_dtype = jnp.promote_types(q.dtype, jnp.float32)
    if layer_mode(config) != SPARSE or layout.patch == 0:
        return dense_attention(q, k, v), empty_stats(stats_dtype)
    check_layer_projection(config, projection, "global_attention")
    if config.hilbert:
        order = hilbert_tokens(layout)
        out, stats = _sparse_attention(q[:, order], k[:, order], v[:, order], layout, config, stats_dtype,
                                       projection)
        return out[:, np.argsort(order)], stats
    return _sparse_attention(q, k, v, layout, config, stats_dtype, projection)


def check_layer_projection(config: SparseConfig, projection: Projection | None, where: str) -> None:
    """ValueError unless a projection is given exactly when `config.projections` asks for one."""
    if config.projections and projection is None:
        raise ValueError(f"{where}: SparseConfig(projections=True) needs this layer's projection weights "
                         "(jaxsparse.load_projections / reconstruct(..., projections=DIR)); none were given")
    if not config.projections and projection is not None:
        raise ValueError(f"{where}: projection weights were given but SparseConfig.projections is False "
                         "(set projections=True to score blocks with them)")
    if projection is not None and (not isinstance(projection, dict) or set(projection) != {"w_q", "w_k"}):
        raise ValueError(f"{where}: a layer's projection must be a dict with keys w_q and w_k, got "
                         f"{sorted(projection) if isinstance(projection, dict) else type(projection).__name__}")


def predict_mask(q: jax.Array, k: jax.Array, config: SparseConfig, projection: Projection | None = None
                 ) -> BlockMask:
    """`predict_block_mask` of q `[B, Tq, H, D]` against k `[B, Tk, H, D]` with the rule of `config`
    (and, with `config.projections`, the layer's learned `projection` `{"w_q", "w_k"}` `[H, D, D]`)."""
    check_layer_projection(config, projection, "predict_mask")
    weights = {} if projection is None else {"w_q": projection["w_q"], "w_k": projection["w_k"]}
    return predict_block_mask(
        q,
        k,
        **weights,
        rule=config.selection(),
        block_q=config.block_q,
        block_k=config.block_k,
        pooling=config.pooling,
        selector=config.selector,
        seed=config.seed,
        similarity_threshold=float(config.similarity_threshold),
    )


def computed_fraction(mask: BlockMask, dtype=jnp.float32) -> jax.Array:
    """`[B, H]` count of the (query, key) token pairs inside the selected blocks of `mask`."""
    rows = np.minimum(mask.block_q, mask.q_len - mask.block_q * np.arange(mask.num_q_blocks))
    keys = np.minimum(mask.block_k, mask.k_len - mask.block_k * np.arange(mask.num_k_blocks))
    return jnp.einsum("bhqk,q,k->bh", mask.selected.astype(dtype), jnp.asarray(rows, dtype), jnp.asarray(keys, dtype))


def _sparse_attention(q, k, v, layout: TokenLayout, config: SparseConfig, stats_dtype, projection=None):
    """The sparse paths of `global_attention` (tokens already in blocking order)."""
    tokens = layout.tokens
    if config.specials == "no_special":  # every token pooled, selected and masked like a patch
        mask = predict_mask(q, k, config, projection)
        out = block_sparse_attention(q, k, v, mask, backend=config.backend)
        stats = {
            "block_sparsity": mask.block_sparsity(stats_dtype),
            "skipped_fraction": 1 - jnp.mean(computed_fraction(mask, stats_dtype)) / float(tokens * tokens),
        }
        return out, stats
    q_special, q_patch = split_tokens(q, layout)
    k_special, k_patch = split_tokens(k, layout)
    v_special, v_patch = split_tokens(v, layout)
    mask = predict_mask(q_patch, k_patch, config, projection)
    if config.specials == "reference_quirk" and layout.special_tokens:
        kernel_mask = append_key_blocks(mask, k_patch.shape[1] + k_special.shape[1])
        k_cat = jnp.concatenate([k_patch, k_special], axis=1)
        v_cat = jnp.concatenate([v_patch, v_special], axis=1)
        out_patch = block_sparse_attention(q_patch, k_cat, v_cat, kernel_mask, backend=config.backend)
        special_pairs = float(layout.special_tokens * tokens)
        skipped = 1 - (special_pairs + jnp.mean(computed_fraction(kernel_mask, stats_dtype))) / float(tokens * tokens)
    else:
        sinks = {"sink_k": k_special, "sink_v": v_special} if layout.special_tokens else {}
        out_patch = block_sparse_attention(q_patch, k_patch, v_patch, mask, backend=config.backend, **sinks)
        skipped = skipped_fraction(mask, layout, stats_dtype)
    out_special = dense_attention(q_special, k, v) if layout.special_tokens else q_special
    stats = {"block_sparsity": mask.block_sparsity(stats_dtype), "skipped_fraction": skipped}
    return merge_tokens(out_special, out_patch, layout), stats
