"""Statistics of one global layer's post-softmax attention, in query chunks (never the T x T map).

Regions (`REGIONS`): S2S, S2P, P2S, P2P = (special | patch queries) x (special | patch keys). All
functions take the model's q/k `[B, T, H, D]` in model token order and a `TokenLayout`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxsparse.analysis.mass import DEFAULT_CHUNK, map_query_chunks
from jaxsparse.attention import TokenLayout, split_tokens

STAT_NAMES = ("mean", "max", "row_mass_mean", "row_mass_std")


def _region_sums(q_rows: jax.Array, keys: jax.Array, split: int, chunk: int):
    """Per head, over the valid query rows, for the keys before / after `split`: sum of entries, max
    entry, mean and sum of squared deviations of the per-row mass -> four arrays `[H, B, 2]`.

    The per-row mass statistics are combined over chunks with Chan's parallel formula (chunk means and
    centred sums of squares), so the std does not suffer the cancellation of E[m^2] - E[m]^2.
    """

    def per_chunk(probs, valid, _):
        w = valid[None, :].astype(probs.dtype)
        count = jnp.maximum(jnp.sum(w), 1)
        sums, maxes, means, squares = [], [], [], []
        for part in (probs[..., :split], probs[..., split:]):
            empty = part.shape[-1] == 0
            mass = jnp.zeros(part.shape[:2], probs.dtype) if empty else part.sum(-1)
            top = jnp.zeros(part.shape[:2], probs.dtype) if empty else part.max(-1)
            sums.append(jnp.sum(mass * w, -1))
            maxes.append(jnp.max(jnp.where(valid[None, :], top, 0), -1))
            mean = jnp.sum(mass * w, -1) / count
            means.append(mean)
            squares.append(jnp.sum(jnp.square(mass - mean[:, None]) * w, -1))
        return tuple(jnp.stack(a, -1) for a in (sums, maxes, means, squares)) + (jnp.sum(w),)

    sums, maxes, means, squares, counts = map_query_chunks(q_rows, keys, chunk, per_chunk)  # [H, nC, B, 2]
    counts = counts[:, :, None, None]
    total = jnp.sum(counts, 1)
    mean = jnp.sum(means * counts, 1) / total
    m2 = jnp.sum(squares, 1) + jnp.sum(counts * jnp.square(means - mean[:, None]), 1)
    return sums.sum(1), maxes.max(1), mean, m2


def region_statistics(q: jax.Array, k: jax.Array, layout: TokenLayout, *, chunk: int = DEFAULT_CHUNK
                      ) -> dict[str, jax.Array]:
    """Statistics of `softmax(q k^T / sqrt(D))` over the four regions, each `[B, H, 4]` (REGIONS order).

    mean: mean entry of the region; max: its largest entry; row_mass_mean / row_mass_std: mean and
    (population) std over the region's query tokens of the probability mass each query puts on the
    region's keys. A region without tokens reports 0.
    """
    q_special, q_patch = split_tokens(q, layout)
    k_special, k_patch = split_tokens(k, layout)
    keys = jnp.concatenate([k_special, k_patch], axis=1)
    ts, tp = q_special.shape[1], q_patch.shape[1]
    results = []
    for rows, count in ((q_special, ts), (q_patch, tp)):
        if count == 0:
            zeros = jnp.zeros((q.shape[2], q.shape[0], 2), jnp.promote_types(q.dtype, jnp.float32))
            results.append((zeros, zeros, zeros, zeros))
            continue
        results.append(_region_sums(rows, keys, ts, chunk))
    stats = {}
    counts_q = np.array([ts, ts, tp, tp], np.float64)
    counts_k = np.array([ts, tp, ts, tp], np.float64)
    sums, maxes, mean_mass, m2 = (jnp.concatenate([results[0][i], results[1][i]], -1) for i in range(4))  # [H, B, 4]
    dtype = sums.dtype
    rows = jnp.asarray(np.maximum(counts_q, 1), dtype)
    entries = jnp.asarray(np.maximum(counts_q * counts_k, 1), dtype)
    stats["mean"] = sums / entries
    stats["max"] = maxes
    stats["row_mass_mean"] = mean_mass
    stats["row_mass_std"] = jnp.sqrt(jnp.maximum(m2 / rows, 0))
    return {name: value.transpose(1, 0, 2) for name, value in stats.items()}


def query_correspondences(q: jax.Array, k: jax.Array, layout: TokenLayout, points: tuple[tuple[int, int, int], ...],
                          top_k: int = 8) -> dict[str, jax.Array]:
    """For query patches `points` ((frame, y, x) each), their top-k patch keys in every frame.

    Probabilities are the full softmax over all T keys, averaged over heads. Returns `frame`, `y`, `x`
    (int32) and `weight` `[B, len(points), F, top_k]`: in frame f, the k patches with the largest
    attention from the query (the query's own frame included), largest first.
    """
    if layout.grid_h is None:
        raise ValueError(f"correspondences: the token layout {layout} has no patch grid (grid_h, grid_w)")
    top_k = min(top_k, layout.patch)
    rows = np.array([layout.patch_token(*p) for p in points], np.int64)
    acc = jnp.promote_types(q.dtype, jnp.float32)
    logits = jnp.einsum("bqhd,bkhd->bhqk", q[:, rows].astype(acc), k.astype(acc)) / np.sqrt(q.shape[-1])
    probs = jax.nn.softmax(logits, axis=-1).mean(1)  # [B, nP, T]
    framed = probs[..., : layout.frame_tokens]  # the layout's extra tokens belong to no frame
    per_frame = framed.reshape(probs.shape[:2] + (layout.frames, layout.special + layout.patch))[..., layout.special:]
    weight, index = jax.lax.top_k(per_frame, top_k)  # [B, nP, F, k]
    frame = jnp.broadcast_to(jnp.arange(layout.frames, dtype=jnp.int32)[:, None], index.shape)
    return {"frame": frame, "y": (index // layout.grid_w).astype(jnp.int32),
            "x": (index % layout.grid_w).astype(jnp.int32), "weight": weight}


def attention_map(q: jax.Array, k: jax.Array, size: int, *, chunk: int = DEFAULT_CHUNK) -> jax.Array:
    """The `T x T` attention map (model token order, mean over heads) averaged down to `[B, size, size]`.

    Cell (a, b) is the mean entry over the query tokens `t * size // T == a` and keys likewise.
    """
    tokens = q.shape[1]
    size = min(size, tokens)
    key_bins = np.arange(tokens) * size // tokens
    counts = np.bincount(key_bins, minlength=size).astype(np.float64)

    def per_chunk(probs, valid, rows):
        # keys [B, c, T] -> [B, c, size], then rows -> [B, size, size]
        pooled = jax.ops.segment_sum(jnp.moveaxis(probs, -1, 0), jnp.asarray(key_bins), num_segments=size)
        row_bins = jax.nn.one_hot(rows * size // tokens, size, dtype=probs.dtype) * valid[:, None]
        return jnp.einsum("sbc,cr->brs", pooled, row_bins)  # pooled: [size, B, c]

    grid = map_query_chunks(q, k, chunk, per_chunk, accumulate=True).mean(0)  # [B, size, size]
    return grid / jnp.asarray(counts[:, None] * counts[None, :], grid.dtype)
