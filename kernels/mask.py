"""Block-mask prediction for block-sparse attention (sparse-VGGT selection rule).

Layout: q is `[B, Tq, H, D]`, k is `[B, Tk, H, D]` (the `jax.nn.dot_product_attention` layout).
Queries are grouped into `nQ = ceil(Tq / block_q)` blocks and keys into `nK = ceil(Tk / block_k)`
blocks; a partial last block is pooled over its valid tokens only.

Selection per (batch, head, query block) row, following the reference implementation:
`A = softmax_j(pool(q)_i . pool(k)_j / sqrt(D))`, blocks sorted by `A` descending, and the first
`n = max(#{m : cdf_m <= tau + 1e-5}, int(nK * (1 - rho)))` of them kept, at least one.

rho and tau are data (`SelectionRule`), so one compiled program serves every value; the ratio count
is still exactly the reference's binary64 `int(nK * (1 - rho))` (`ratio_count`), and the per-row
counts are runtime data of the mask, bounded only by its capacity nK.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxsparse.kernels.common import balanced_chunks, matmul_precision

CDF_EPS = 1e-5
# the paper's (and the reference's) blocks of the patch sequence: 128 queries, 64 keys; the defaults everywhere
BLOCK_Q = 128
BLOCK_K = 64
POOLINGS = ("avg", "max")
# topk_cdf: the paper's rule; topk / cdf: one of its two counts alone; random: the paper's count per row,
# blocks drawn uniformly (seeded); sparge: SpargeAttention's self-similarity rule on top of the paper's count
SELECTORS = ("topk_cdf", "topk", "cdf", "random", "sparge")
SPARGE_SIMILARITY = 0.6  # SpargeAttn's simthreshd1 default of spas_sage2_attn_meansim_cuda


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["selected", "indices", "counts", "pooled_prob"],
    meta_fields=["block_q", "block_k", "q_len", "k_len"],
)
@dataclasses.dataclass(frozen=True)
class BlockMask:
    """Which key blocks each query block attends to, in two equivalent forms.

    selected: bool `[B, H, nQ, nK]`, the dense block map.
    indices: int32 `[B, H, nQ, cap]`, per row the selected key-block indices in ascending order;
        slots at and after `counts` repeat the row's last selected index (never read as data).
    counts: int32 `[B, H, nQ]`, number of selected blocks per row (`<= cap`), runtime data.
    pooled_prob: `[B, H, nQ, nK]` softmax of pooled scores (None for masks built from a map).
    Static: block sizes and the unblocked lengths `q_len`/`k_len`; `cap`, the capacity of a row.
    """

    selected: jax.Array
    indices: jax.Array
    counts: jax.Array
    pooled_prob: jax.Array | None
    block_q: int
    block_k: int
    q_len: int
    k_len: int

    @property
    def num_q_blocks(self) -> int:
        return self.selected.shape[2]

    @property
    def num_k_blocks(self) -> int:
        return self.selected.shape[3]

    @property
    def cap(self) -> int:
        """Static capacity of a row (length of the `indices` rows), an upper bound of every count."""
        return self.indices.shape[3]

    def block_sparsity(self, dtype=jnp.float32) -> jax.Array:
        """1 - mean of the block map (blocks, not tokens), as (#unselected / #blocks): one rounding."""
        unselected = jnp.sum(jnp.logical_not(self.selected), dtype=jnp.int32)
        # The barrier stops XLA from turning the division into a multiplication by 1/size (1 ulp off).
        return unselected.astype(dtype) / jax.lax.optimization_barrier(jnp.asarray(self.selected.size, dtype))


def ratio_block_count(num_blocks: int, sparsity: float) -> int:
    """`int(nK * (1 - rho))` in binary64, as the reference computes it (e.g. 10 blocks, 0.9 -> 0)."""
    return int(num_blocks * (1 - float(sparsity)))


@functools.partial(jax.tree_util.register_dataclass, data_fields=["keep_bits", "cdf_limit"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class SelectionRule:
    """rho and tau of the selection rule as data: traced under jit, one program serves every value.

    keep_bits: uint32 `[2]`, the (high, low) words of the binary64 `1 - rho` (zeros: no ratio rule),
        so that `ratio_count` is the reference's binary64 `int(nK * (1 - rho))` exactly.
    cdf_limit: `tau + 1e-5` (binary64; -inf: no CDF rule). A row keeps the blocks whose running mass
        is `<= cdf_limit` rounded to the scores' dtype, as the reference's float32 tensor compares with a
        Python float.
    Build it with `SelectionRule.of(rho, tau)`.
    """

    keep_bits: jax.Array
    cdf_limit: jax.Array

    @classmethod
    def of(cls, sparsity: float | None, cdf_threshold: float | None) -> SelectionRule:
        """The rule of rho `sparsity` (None: no ratio rule) and tau `cdf_threshold` (None: no CDF rule)."""
        check_selection_rule(sparsity, cdf_threshold, "SelectionRule")
        keep = 0.0 if sparsity is None else 1 - float(sparsity)
        bits = int(np.asarray(keep, np.float64).view(np.uint64))
        limit = -np.inf if cdf_threshold is None else float(cdf_threshold) + CDF_EPS
        return cls(keep_bits=np.array([bits >> 32, bits & 0xFFFFFFFF], np.uint32),
                   cdf_limit=np.asarray(limit, np.float64))


@functools.cache
def _ratio_thresholds(num_blocks: int) -> np.ndarray:
    """uint32 `[num_blocks, 2]`: row n-1 holds the (high, low) words of the smallest binary64 x with
    `num_blocks * x >= n` in binary64, so `int(num_blocks * keep) >= n` exactly when `keep >= x`."""
    wanted = np.arange(1, num_blocks + 1, dtype=np.float64)
    x = wanted / num_blocks
    while True:  # binary64 products are monotone in x: walk down while the predecessor still reaches n
        lower = np.nextafter(x, 0.0)
        step_down = num_blocks * lower >= wanted
        if not step_down.any():
            break
        x = np.where(step_down, lower, x)
    while True:  # and up while x does not reach n
        short = num_blocks * x < wanted
        if not short.any():
            break
        x = np.where(short, np.nextafter(x, 2.0), x)
    bits = x.view(np.uint64)
    table = np.stack([bits >> np.uint64(32), bits & np.uint64(0xFFFFFFFF)], axis=-1).astype(np.uint32)
    table.setflags(write=False)
    return table


def ratio_count(rule: SelectionRule, num_blocks: int) -> jax.Array:
    """int32 `[]`: `int(num_blocks * (1 - rho))` in binary64 (`ratio_block_count`) of a traced `rule`,
    by comparing the bits of `1 - rho` with the static thresholds of every count (no float64 needed)."""
    table = _ratio_thresholds(num_blocks)
    keep = jnp.asarray(rule.keep_bits, jnp.uint32)
    high, low = jnp.asarray(table[:, 0]), jnp.asarray(table[:, 1])
    reached = (keep[0] > high) | ((keep[0] == high) & (keep[1] >= low))
    return jnp.sum(reached, dtype=jnp.int32)


def _is_real(value) -> bool:
    """A finite Python or NumPy real scalar (not a bool)."""
    return (isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool | np.bool_)
            and math.isfinite(value))


def check_selection_rule(sparsity: float | None, cdf_threshold: float | None, where: str) -> None:
    """Raise ValueError naming the argument when (rho, tau) is not a valid selection rule."""
    if sparsity is None and cdf_threshold is None:
        raise ValueError(
            f"{where}: neither sparsity (rho) nor cdf_threshold (tau) was given; at least one of them "
            "must select the blocks"
        )
    if sparsity is not None and not (_is_real(sparsity) and 0 <= sparsity < 1):
        reason = ""
        if _is_real(sparsity) and sparsity == 1:  # accepted by the reference, degenerate
            reason = (" (the reference accepts 1, but its ratio rule then keeps int(nK * 0) = 0 blocks and only the "
                      "one-block floor remains, the single top block per row for any nK; pass a value below 1)")
        raise ValueError(f"{where}: sparsity must be a float in [0, 1), got {sparsity!r}{reason}")
    if cdf_threshold is not None and not (_is_real(cdf_threshold) and 0 < cdf_threshold <= 1):
        reason = ""
        if _is_real(cdf_threshold) and cdf_threshold == 0:  # accepted by the reference, selects nothing
            reason = (" (the reference accepts 0, but a prefix of mass <= 0 + 1e-5 is empty for any real attention "
                      "map, so the rule selects nothing; pass None to turn the CDF rule off)")
        raise ValueError(f"{where}: cdf_threshold must be a float in (0, 1] or None, got {cdf_threshold!r}{reason}")


def selector_rule(selector: str, sparsity: float | None, cdf_threshold: float | None, where: str
                  ) -> tuple[float | None, float | None]:
    """(rho, tau) that `selector` uses of the given ones; ValueError naming what is missing or unknown."""
    if selector not in SELECTORS:
        raise ValueError(f"{where}: selector must be one of {SELECTORS}, got {selector!r}")
    check_selection_rule(sparsity, cdf_threshold, where)
    if selector == "topk":
        if sparsity is None:
            raise ValueError(f"{where}: selector 'topk' needs a sparsity (rho), got None")
        return sparsity, None
    if selector == "cdf":
        if cdf_threshold is None:
            raise ValueError(f"{where}: selector 'cdf' needs a cdf_threshold (tau), got None")
        return None, cdf_threshold
    return sparsity, cdf_threshold


def check_block_sizes(block_q: int, block_k: int, where: str) -> None:
    """Raise ValueError unless both block sizes are positive ints."""
    for name, value in (("block_q", block_q), ("block_k", block_k)):
        if not isinstance(value, int | np.integer) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"{where}: {name} must be a positive int, got {value!r}")


def pool_blocks(x: jax.Array, block: int, pooling: str = "avg") -> jax.Array:
    """Pool `[B, T, H, D]` over token blocks -> `[B, H, ceil(T / block), D]` in >= float32.

    `avg` divides by the number of valid tokens of each block (a partial last block is not diluted by
    padding); `max` takes the per-channel maximum over the valid tokens.
    """
    batch, tokens, heads, dim = x.shape
    num_blocks = -(-tokens // block)
    pad = num_blocks * block - tokens
    x = x.astype(jnp.promote_types(x.dtype, jnp.float32))
    if pooling == "avg":
        x = jnp.pad(x, ((0, 0), (0, pad), (0, 0), (0, 0)))
        valid = np.minimum(block, tokens - block * np.arange(num_blocks)).astype(np.float64)
        pooled = x.reshape(batch, num_blocks, block, heads, dim).sum(axis=2)
        pooled = pooled / jnp.asarray(valid, x.dtype)[None, :, None, None]
    elif pooling == "max":
        x = jnp.pad(x, ((0, 0), (0, pad), (0, 0), (0, 0)), constant_values=-jnp.inf)
        pooled = x.reshape(batch, num_blocks, block, heads, dim).max(axis=2)
    else:
        raise ValueError(f"pool_blocks: pooling must be one of {POOLINGS}, got {pooling!r}")
    return pooled.transpose(0, 2, 1, 3)


def compact_indices(selected: jax.Array, counts: jax.Array, cap: int) -> jax.Array:
    """Ascending indices of the True entries of each row of `selected` `[..., nK]` -> `[..., cap]` int32.

    Slots at and after the row's count repeat its last selected index (0 for an empty row).
    `counts` must be the number of True entries per row, at most `cap`.
    """
    num_k = selected.shape[-1]
    running = jnp.cumsum(selected, axis=-1, dtype=jnp.int32).reshape(-1, num_k)
    # Slot c holds the first block whose running count reaches c + 1: a binary search per row, O(cap log nK)
    # work and no index arrays (a scatter materialises 4 int32 indices per entry: 8 GiB at 512 frames).
    wanted = jnp.arange(1, cap + 1, dtype=jnp.int32)
    found = jax.vmap(lambda row: jnp.searchsorted(row, wanted, side="left"))(running)
    indices = found.astype(jnp.int32).reshape(selected.shape[:-1] + (cap,))
    last = jnp.take_along_axis(indices, jnp.maximum(counts - 1, 0)[..., None], axis=-1)
    last = jnp.where(counts[..., None] > 0, last, 0)
    return jnp.where(jnp.arange(cap, dtype=jnp.int32) < counts[..., None], indices, last)


def first_in_rank_order(values: jax.Array, top_values: jax.Array, counts: jax.Array) -> jax.Array:
    """Mask `[..., n]` of the first `counts` (>= 1) entries of `values` in `lax.top_k` order (descending, ties by
    lower index first), given `top_values` `[..., cap]` = `lax.top_k(values, cap)[0]`, cap >= counts.

    The entries above the counts-th value, then the lowest-index ties of it: the same set as scattering
    `top_k`'s first `counts` indices, with elementwise work only.
    """
    threshold = jnp.take_along_axis(top_values, jnp.maximum(counts - 1, 0)[..., None], axis=-1)
    above = values > threshold
    tie = values == threshold
    room = counts[..., None] - jnp.sum(above, axis=-1, keepdims=True, dtype=jnp.int32)
    return above | (tie & (jnp.cumsum(tie, axis=-1, dtype=jnp.int32) <= room))


def block_self_similarity(x: jax.Array, block: int) -> jax.Array:
    """Mean pairwise cosine similarity of the valid tokens of each block, `[B, T, H, D]` -> `[B, H, nBlocks]`.

    SpargeAttention's block self-similarity (mean of the block's Gram matrix of L2-normalised tokens),
    computed as `|sum of unit vectors|^2 / n^2`.
    """
    acc = jnp.promote_types(x.dtype, jnp.float32)
    x = x.astype(acc)
    unit = x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), jnp.finfo(acc).tiny)
    tokens = x.shape[1]
    valid = np.minimum(block, tokens - block * np.arange(-(-tokens // block))).astype(np.float64)
    summed = pool_blocks(unit, block, "avg") * jnp.asarray(valid, acc)[:, None]  # [B, H, nB, D] sums
    return jnp.sum(summed * summed, axis=-1) / jnp.asarray(valid * valid, acc)


def check_projection(w_q: jax.Array | None, w_k: jax.Array | None, heads: int, head_dim: int, where: str) -> None:
    """Raise ValueError unless w_q and w_k are both None or both `[heads, head_dim, head_dim]` float arrays."""
    if (w_q is None) != (w_k is None):
        raise ValueError(f"{where}: give both w_q and w_k (learned block-score projections) or neither")
    if w_q is None:
        return
    expected = (heads, head_dim, head_dim)
    for name, w in (("w_q", w_q), ("w_k", w_k)):
        if tuple(w.shape) != expected or not jnp.issubdtype(w.dtype, jnp.floating):
            raise ValueError(f"{where}: {name} must be a float array of shape {list(expected)} (heads, head_dim, "
                             f"head_dim), got {getattr(w, 'dtype', type(w).__name__)} {list(w.shape)}")


def project_pooled(pooled: jax.Array, w: jax.Array) -> jax.Array:
    """Pooled blocks `[B, H, n, D]` times the per-head projection `w` `[H, D, D]` (`x @ w[h]`), in HIGHEST precision
    (an identity `w` returns `pooled` exactly, on accelerators too)."""
    return jnp.einsum("bhnd,hde->bhne", pooled, w.astype(pooled.dtype), precision=jax.lax.Precision.HIGHEST)


def pooled_scores(pooled_q: jax.Array, pooled_k: jax.Array, w_q: jax.Array | None = None,
                  w_k: jax.Array | None = None) -> jax.Array:
    """Block logits `[B, H, nQ, nK]` = `(pq w_q) . (pk w_k) / sqrt(D)` of pooled q `[B, H, nQ, D]` and k
    `[B, H, nK, D]`, up to a constant per row; without projections the training-free `pq . pk / sqrt(D)`.
    The scores the selector ranks and the learned projections are trained on (`jaxsparse.projections`).

    The keys are centred on their mean over the blocks first: that shifts each row by one constant (the
    softmax and the ranking ignore it) and keeps the float32 rounding at the scale of the differences
    between a row's scores rather than of the scores themselves (max-pooled blocks score in the tens).
    """
    if w_q is not None:
        pooled_q, pooled_k = project_pooled(pooled_q, w_q), project_pooled(pooled_k, w_k)
    pooled_k = pooled_k - jnp.mean(pooled_k, axis=2, keepdims=True)
    scores = jnp.einsum("bhqd,bhkd->bhqk", pooled_q, pooled_k, precision=matmul_precision())
    return scores / math.sqrt(pooled_q.shape[-1])


def predict_block_mask(
    q: jax.Array,
    k: jax.Array,
    *,
    rule: SelectionRule | None = None,
    w_q: jax.Array | None = None,
    w_k: jax.Array | None = None,
    sparsity: float | None = None,
    cdf_threshold: float | None = None,
    block_q: int = BLOCK_Q,
    block_k: int = BLOCK_K,
    pooling: str = "avg",
    selector: str = "topk_cdf",
    seed: int = 0,
    similarity_threshold: float = SPARGE_SIMILARITY,
) -> BlockMask:
    """Predict the block mask of `q` `[B, Tq, H, D]` against `k` `[B, Tk, H, D]`.

    sparsity: rho, the ratio rule keeps `int(nK * (1 - rho))` blocks per row; None = not used.
    cdf_threshold: tau, the CDF rule keeps the largest prefix of score-sorted blocks whose cumulative
        probability is <= tau + 1e-5; None = not used. With both, the larger count wins; with neither,
        ValueError. Every row keeps at least one block.
    rule: the same two values as a `SelectionRule` (traced under jit: one program for every rho and
        tau); give either `rule` or `sparsity`/`cdf_threshold`. A `rule` is used as it is, so the
        selector's own rule ("topk": rho only, "cdf": tau only) must already be applied to it.
    Runs under jit with static shapes; the counts are data, the mask's capacity is nK.

    selector (ablations, `SELECTORS`): "topk_cdf" (the rule above), "topk" (ratio count only), "cdf"
    (CDF count only), "random" (the rule's count per row, blocks drawn uniformly with the static
    `seed`), "sparge" (SpargeAttention's rule, thu-ml/SpargeAttn `get_block_map_meansim`: key blocks
    whose self-similarity is <= `similarity_threshold` (its `simthreshd1`) are excluded from the
    softmax and always kept, rows of such query blocks keep everything, the other blocks by the
    paper's count on the renormalised scores).

    w_q, w_k: optional learned per-head projections `[H, D, D]` applied to the pooled q and k before
    scoring (`pooled_scores`); identity matrices give the training-free mask exactly.
    """
    where = "predict_block_mask"
    if rule is None:
        rule = SelectionRule.of(*selector_rule(selector, sparsity, cdf_threshold, where))
    elif sparsity is not None or cdf_threshold is not None:
        raise ValueError(f"{where}: give either rule or sparsity/cdf_threshold, not both")
    elif selector not in SELECTORS:
        raise ValueError(f"{where}: selector must be one of {SELECTORS}, got {selector!r}")
    check_block_sizes(block_q, block_k, where)
    if pooling not in POOLINGS:
        raise ValueError(f"{where}: pooling must be one of {POOLINGS}, got {pooling!r}")
    if q.ndim != 4 or k.ndim != 4 or q.shape[0] != k.shape[0] or q.shape[2:] != k.shape[2:]:
        raise ValueError(
            f"{where}: q and k must be [B, T, H, D] with equal B, H, D; got q {q.shape} and k {k.shape}"
        )
    if q.shape[1] == 0 or k.shape[1] == 0:
        raise ValueError(f"{where}: q and k need at least one token; got q {q.shape} and k {k.shape}")
    check_projection(w_q, w_k, q.shape[2], q.shape[3], where)
    return _predict_block_mask(q, k, rule, w_q, w_k, block_q=block_q, block_k=block_k, pooling=pooling,
                               selector=selector, seed=seed, similarity_threshold=float(similarity_threshold))


@functools.partial(jax.jit, static_argnames=("block_q", "block_k", "pooling", "selector", "seed",
                                             "similarity_threshold"))
def _predict_block_mask(q, k, rule, w_q, w_k, *, block_q, block_k, pooling, selector, seed, similarity_threshold):
    """`predict_block_mask` after its checks; `rule` is a traced argument."""
    pooled_q = pool_blocks(q, block_q, pooling)  # [B, H, nQ, D]
    pooled_k = pool_blocks(k, block_k, pooling)  # [B, H, nK, D]
    num_k_blocks = pooled_k.shape[2]
    least = jnp.maximum(ratio_count(rule, num_k_blocks), 1)  # every row keeps at least this many
    # top_k orders ties by lower index first; the counts are data, so a row may keep all nK blocks.
    cap = num_k_blocks

    def select(pq: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """Rows of query blocks `[B, H, n, D]` -> their selected, indices, counts and pooled_prob."""
        scores = pooled_scores(pq, pooled_k, w_q, w_k)
        prob = jax.nn.softmax(scores, axis=-1)
        sorted_prob, _ = jax.lax.top_k(prob, cap)
        counts = _rule_counts(sorted_prob, least, rule)
        selected = first_in_rank_order(prob, sorted_prob, counts)
        return selected, compact_indices(selected, counts, cap), counts, prob

    if selector in ("random", "sparge"):  # ablations: the whole map at once (their noise and masks span rows)
        selected, indices, counts, prob = _select_ablation(q, k, pooled_q, pooled_k, w_q, w_k, selector, seed,
                                                           similarity_threshold, block_q, block_k, cap,
                                                           least, rule)
    else:
        selected, indices, counts, prob = _by_row_chunks(select, pooled_q, num_k_blocks)
    return BlockMask(
        selected=selected,
        indices=indices,
        counts=counts,
        pooled_prob=prob,
        block_q=block_q,
        block_k=block_k,
        q_len=q.shape[1],
        k_len=k.shape[1],
    )


# float32 pooled scores of one chunk of query-block rows: the mask's working set is this, not O(nQ x nK)
# per quantity (scores, probabilities, their sort, the running counts); rows are independent.
MASK_CHUNK_BYTES = 64 << 20


def _by_row_chunks(select, pooled_q: jax.Array, num_k_blocks: int):
    """`select` over chunks of the query-block rows of `pooled_q` `[B, H, nQ, D]`, outputs joined along nQ."""
    batch, heads, num_q_blocks, dim = pooled_q.shape
    row_bytes = batch * heads * num_k_blocks * 4
    num_chunks, rows = balanced_chunks(num_q_blocks, MASK_CHUNK_BYTES // row_bytes)
    if num_chunks == 1:
        return select(pooled_q)
    padded = jnp.pad(pooled_q, ((0, 0), (0, 0), (0, num_chunks * rows - num_q_blocks), (0, 0)))
    chunks = jnp.moveaxis(padded.reshape(batch, heads, num_chunks, rows, dim), 2, 0)
    outputs = jax.lax.map(select, chunks)  # each [chunks, B, H, rows, ...]

    def join(x):
        x = jnp.moveaxis(x, 0, 2)
        return x.reshape((batch, heads, num_chunks * rows) + x.shape[4:])[:, :, :num_q_blocks]

    return tuple(join(x) for x in outputs)


def _rule_counts(sorted_prob: jax.Array, least: jax.Array, rule: SelectionRule) -> jax.Array:
    """Blocks each row keeps: `least` (the ratio count, at least one), or more where the CDF rule keeps more."""
    cdf = jnp.cumsum(sorted_prob, axis=-1)
    limit = jnp.asarray(rule.cdf_limit).astype(cdf.dtype)
    cdf_counts = jnp.sum(cdf <= limit, axis=-1, dtype=jnp.int32)
    return jnp.maximum(cdf_counts, least)


def _select_ablation(q, k, pooled_q, pooled_k, w_q, w_k, selector, seed, similarity_threshold, block_q, block_k,
                     cap, least, rule):
    """The random and sparge selectors over the whole map (`predict_block_mask`)."""
    scores = pooled_scores(pooled_q, pooled_k, w_q, w_k)
    prob = jax.nn.softmax(scores, axis=-1)
    ranked = prob
    if selector == "sparge":
        similar_q = block_self_similarity(q, block_q) > similarity_threshold  # [B, H, nQ]
        similar_k = block_self_similarity(k, block_k) > similarity_threshold  # [B, H, nK]
        masked = jnp.where(similar_k[:, :, None, :], scores, -jnp.inf)
        ranked = jnp.where(jnp.any(similar_k, -1)[..., None, None], jax.nn.softmax(masked, axis=-1), 0)
    sorted_prob, _ = jax.lax.top_k(ranked, cap)
    counts = _rule_counts(sorted_prob, least, rule)
    if selector == "random":
        noise = jax.random.uniform(jax.random.key(seed), prob.shape, prob.dtype)
        selected = first_in_rank_order(noise, jax.lax.top_k(noise, cap)[0], counts)
    else:
        selected = first_in_rank_order(ranked, sorted_prob, counts)
        selected = selected | ~similar_k[:, :, None, :] | ~similar_q[:, :, :, None]
        counts = jnp.sum(selected, axis=-1, dtype=jnp.int32)
    return selected, compact_indices(selected, counts, cap), counts, prob


def append_key_blocks(mask: BlockMask, k_len: int) -> BlockMask:
    """`mask` over a key sequence extended to `k_len` keys: the new key blocks are selected in every row.

    The reference's kernel mask: patch keys then special keys in one sequence, the blocks after the
    last patch block always on ("sink blocks"); keys appended inside the last patch block follow that
    block's selection.
    """
    total = -(-k_len // mask.block_k)
    extra = total - mask.num_k_blocks
    if k_len < mask.k_len or extra < 0:
        raise ValueError(f"append_key_blocks: k_len must be >= {mask.k_len}, got {k_len}")
    selected = jnp.concatenate([mask.selected, jnp.ones(mask.selected.shape[:3] + (extra,), bool)], axis=-1)
    counts = mask.counts + extra
    return BlockMask(
        selected=selected,
        indices=compact_indices(selected, counts, mask.cap + extra),
        counts=counts,
        pooled_prob=None,
        block_q=mask.block_q,
        block_k=mask.block_k,
        q_len=mask.q_len,
        k_len=k_len,
    )


def block_mask_from_selected(
    selected: jax.Array, *, q_len: int, k_len: int, block_q: int = BLOCK_Q, block_k: int = BLOCK_K
) -> BlockMask:
    """A `BlockMask` from any bool block map `[B, H, nQ, nK]` (rows may be empty: they output 0)."""
    where = "block_mask_from_selected"
    check_block_sizes(block_q, block_k, where)
    expected = (-(-q_len // block_q), -(-k_len // block_k))
    if selected.ndim != 4 or selected.shape[2:] != expected:
        raise ValueError(
            f"{where}: selected must be [B, H, {expected[0]}, {expected[1]}] for q_len={q_len}, "
            f"k_len={k_len}, blocks {block_q}x{block_k}; got {selected.shape}"
        )
    selected = selected.astype(bool)
    counts = jnp.sum(selected, axis=-1, dtype=jnp.int32)
    return BlockMask(
        selected=selected,
        indices=compact_indices(selected, counts, expected[1]),
        counts=counts,
        pooled_prob=None,
        block_q=block_q,
        block_k=block_k,
        q_len=q_len,
        k_len=k_len,
    )


# --------------------------------------------------------------------------------------------------
# Hilbert-curve ordering of a 2-D grid (the reference's optional reordering before blocking)


def _sign(value: int) -> int:
    return (value > 0) - (value < 0)


def _gilbert(x: int, y: int, ax: int, ay: int, bx: int, by: int, out: list[tuple[int, int]]) -> None:
    """Append the points of the generalized Hilbert curve filling the rectangle spanned by the major
    axis (ax, ay) and the minor axis (bx, by) from (x, y); works for any side lengths."""
    width, height = abs(ax + ay), abs(bx + by)
    dax, day, dbx, dby = _sign(ax), _sign(ay), _sign(bx), _sign(by)
    if height == 1:
        out.extend((x + i * dax, y + i * day) for i in range(width))
        return
    if width == 1:
        out.extend((x + i * dbx, y + i * dby) for i in range(height))
        return
    ax2, ay2, bx2, by2 = ax // 2, ay // 2, bx // 2, by // 2
    width2, height2 = abs(ax2 + ay2), abs(bx2 + by2)
    if 2 * width > 3 * height:
        if width2 % 2 and width > 2:  # an odd half would break the curve's continuity: grow it by one
            ax2, ay2 = ax2 + dax, ay2 + day
        _gilbert(x, y, ax2, ay2, bx, by, out)
        _gilbert(x + ax2, y + ay2, ax - ax2, ay - ay2, bx, by, out)
        return
    if height2 % 2 and height > 2:
        bx2, by2 = bx2 + dbx, by2 + dby
    _gilbert(x, y, bx2, by2, ax2, ay2, out)
    _gilbert(x + bx2, y + by2, ax, ay, bx - bx2, by - by2, out)
    _gilbert(x + (ax - dax) + (bx2 - dbx), y + (ay - day) + (by2 - dby), -bx2, -by2, -(ax - ax2), -(ay - ay2), out)


@functools.cache
def _hilbert_gather_cached(height: int, width: int) -> np.ndarray:
    points: list[tuple[int, int]] = []
    if width >= height:
        _gilbert(0, 0, width, 0, 0, height, points)
    else:
        _gilbert(0, 0, 0, height, width, 0, points)
    gather = np.array([y * width + x for x, y in points], np.int64)
    gather.setflags(write=False)
    return gather


def hilbert_gather(height: int, width: int) -> np.ndarray:
    """Raster indices `[height * width]` of a row-major grid in generalized-Hilbert-curve order:
    `permuted[i] = original[gather[i]]` (the inverse is `np.argsort(gather)`)."""
    for name, value in (("height", height), ("width", width)):
        if not isinstance(value, int | np.integer) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"hilbert_gather: {name} must be a positive int, got {value!r}")
    return _hilbert_gather_cached(int(height), int(width))
