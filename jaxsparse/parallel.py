"""Sequence-parallel attention: the attention of a forward whose frames are split over a 1-D mesh.

`SequenceParallel(mesh, variant)` (`ForwardOptions.parallel`) is what `layers.run_alternating` and the
encoders take in place of one device's attention, the way they take frame attention:

- `frame_attention(frames)`: each device attends within its own frames (encoder and frame blocks);
- `global_attention(layout, config)`: the global blocks, under `shard_map`: each device holds the tokens
  of `frames / devices` consecutive frames. Blocks follow the global patch sequence exactly as on one
  device. A device pools every block that starts on it (fetching the tokens of a block that straddles its
  end from the following devices with `ppermute`), the pooled Q/K rows of all blocks are all-gathered
  (tiny: `nQ x D` and `nK x D` per head) and each device predicts the mask rows of the query blocks that
  cover its tokens with `predict_block_mask` itself, so the mask is the single-device mask. Then:
  - "allgather": K/V (patch and special tokens) all-gathered, the configured kernel backend runs on
    the local query blocks (O(T) memory per device);
  - "ring": K/V shards passed around with `ppermute` over `devices` steps, an online softmax across
    steps (`kernels.common.online_softmax_step`); a key tile none of a query chunk's rows selected is
    skipped (`lax.cond`); special tokens dense both ways (O(T / devices) memory per device).

`check_supported` is the one place that says what a mesh cannot run (capture, learned projections, the
selectors and specials whose rows are not computed exactly across devices).

Layouts: the attention functions get q, k, v `[B*S, P, H, D]` (rows = frames, as on one device).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from jaxsparse import attention as attn_lib
from jaxsparse.kernels import block_sparse_attention, dense_attention
from jaxsparse.kernels.common import (
    accumulation_dtype,
    dot_dtype,
    online_softmax_step,
    safe_divide,
    scaled_queries,
)
from jaxsparse.kernels.mask import BLOCK_K, BLOCK_Q, BlockMask
from jaxsparse.sharding import FRAMES_AXIS, SEQUENCE_PARALLEL, check_frames, mesh_devices, shard_map

# selectors whose rows depend only on (pooled q row, all pooled keys): exact under sharding
SHARDABLE_SELECTORS = ("topk_cdf", "topk", "cdf")
RING_KEY_TILE = 256  # patch keys per online-softmax step of the ring variant
RING_STEP_LOGITS_BYTES = 1 << 22  # float32 logits one ring step holds (query chunk x key tile x B x H)


def check_supported(sparse: attn_lib.SparseConfig | None, *, capture: Any = None, projections: bool = False) -> None:
    """The one refusal of what a mesh does not run: attention `capture` (a `CaptureConfig`), learned block-score
    `projections` (given, or asked for by `sparse.projections`), and sparse layers whose selector or specials
    are not computed exactly across devices. ValueError naming the option; None when supported."""
    if capture is not None:
        raise ValueError("capture: attention capture is not supported with a mesh; run the analysis on one device")
    if projections or (sparse is not None and sparse.projections):
        raise ValueError("projections: learned block-score projections are not supported with a mesh; "
                         "run them on one device (mesh=None)")
    if attn_lib.layer_mode(sparse) != attn_lib.SPARSE:
        return
    if sparse.selector not in SHARDABLE_SELECTORS:
        raise ValueError(f"mesh: selector {sparse.selector!r} is not supported across devices; use one of "
                         f"{SHARDABLE_SELECTORS} (or no mesh)")
    if sparse.specials != "dense_specials":
        raise ValueError(f"mesh: specials {sparse.specials!r} is not supported across devices; use 'dense_specials' "
                         "(or no mesh)")


@dataclasses.dataclass(frozen=True)
class SequenceParallel:
    """The static sequence-parallel setting of a forward: the mesh and the global-attention variant
    (one of `jaxsparse.sharding.SEQUENCE_PARALLEL`)."""

    mesh: Mesh
    variant: str = "allgather"

    def __post_init__(self):
        mesh_devices(self.mesh)
        if self.variant not in SEQUENCE_PARALLEL:
            raise ValueError(f"sequence_parallel: expected one of {SEQUENCE_PARALLEL}, got {self.variant!r}")

    @property
    def devices(self) -> int:
        return mesh_devices(self.mesh)

    def frame_attention(self, frames: int):
        """`attend(q, k, v)` for rows `[B*S, T, H, D]` that are frames (S = `frames`, split over the mesh):
        each device attends within its own frames. Under XLA's partitioner alone the dense kernel's loop
        over (frame, head) pairs would all-gather every frame's q/k/v first (3 x T x C per layer)."""
        spec = P(None, FRAMES_AXIS)

        def attend(q: jax.Array, k: jax.Array, v: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
            rows = q.shape[0]
            shape = (rows // frames, frames) + q.shape[1:]

            def local(q, k, v):
                flat = (-1,) + q.shape[2:]
                return attn_lib.frame_attention(q.reshape(flat), k.reshape(flat), v.reshape(flat)).reshape(q.shape)

            out = shard_map(local, self.mesh, in_specs=(spec, spec, spec), out_specs=spec)(
                q.reshape(shape), k.reshape(shape), v.reshape(shape))
            return out.reshape(q.shape), attn_lib.empty_stats()

        return attend

    def global_attention(self, layout: attn_lib.TokenLayout, config: attn_lib.SparseConfig | None):
        """The sequence-parallel counterpart of `attention.frames_global_attention(layout, config)`: same
        outputs and stats, frames split over the mesh (`frames_global_attention`)."""
        return frames_global_attention(layout, config, self)



# --------------------------------------------------------------------------------------------------
# Static geometry of the blocks over the devices


@dataclasses.dataclass(frozen=True)
class _Blocks:
    """Blocks of `block` tokens over a sequence of `total` tokens split in `devices` shards of `local`.

    Per device d (tokens [d*local, (d+1)*local)): `cover_first[d]` is the first block overlapping its
    tokens and `cover` the (padded) number of overlapping blocks; `own_first[d]`/`own_count[d]` the
    blocks that start on it (every block is owned by exactly one device), `own` the padded count.
    """

    total: int
    local: int
    devices: int
    block: int

    @functools.cached_property
    def tables(self) -> dict[str, np.ndarray]:
        starts = np.arange(self.devices) * self.local
        ends = starts + self.local
        cover_first = starts // self.block
        cover_last = (ends - 1) // self.block
        own_first = -(-starts // self.block)
        own_count = -(-ends // self.block) - own_first
        return {"cover_first": cover_first, "cover_count": cover_last - cover_first + 1,
                "own_first": own_first, "own_count": own_count}

    @property
    def num_blocks(self) -> int:
        return -(-self.total // self.block)

    @property
    def cover(self) -> int:
        return int(self.tables["cover_count"].max())

    @property
    def own(self) -> int:
        return max(1, int(self.tables["own_count"].max()))

    @property
    def halo(self) -> int:
        """Tokens after a device's end that the pooling of its owned blocks reads."""
        own_offset = self.tables["own_first"] * self.block - np.arange(self.devices) * self.local
        return max(0, int((own_offset + self.own * self.block).max()) - self.local)

    def valid_counts(self) -> np.ndarray:
        """Valid tokens of every global block, padded with 1 for the slots past the last block."""
        counts = np.minimum(self.block, self.total - self.block * np.arange(self.num_blocks + self.own + self.cover))
        return np.maximum(counts, 1)

    def gather_owned(self) -> np.ndarray:
        """Index of each global block in the concatenation of the devices' padded owned slots."""
        first, count = self.tables["own_first"], self.tables["own_count"]
        index = [d * self.own + j for d in range(self.devices) for j in range(int(count[d]))]
        assert len(index) == self.num_blocks and all(first + count <= self.num_blocks)
        return np.asarray(index, np.int32)


def _device_value(table: np.ndarray) -> jax.Array:
    """This device's entry of a per-device table (inside `shard_map`)."""
    return jnp.asarray(table, jnp.int32)[jax.lax.axis_index(FRAMES_AXIS)]


def _extend(x: jax.Array, blocks: _Blocks) -> jax.Array:
    """Local tokens `[B, L, H, D]` followed by the first `blocks.halo` tokens of the next devices
    (zeros past the last device), fetched with one `ppermute` per device they come from."""
    parts, need, hop = [x], blocks.halo, 1
    while need > 0:
        if hop >= blocks.devices:  # past the sequence end: never valid
            parts.append(jnp.zeros((x.shape[0], need) + x.shape[2:], x.dtype))
            break
        take = min(blocks.local, need)
        pairs = [(src, src - hop) for src in range(hop, blocks.devices)]
        parts.append(jax.lax.ppermute(x[:, :take], FRAMES_AXIS, pairs))
        need, hop = need - take, hop + 1
    return jnp.concatenate(parts, axis=1) if len(parts) > 1 else x


def _pool_owned(x: jax.Array, blocks: _Blocks, pooling: str) -> jax.Array:
    """Pool the blocks that start on this device exactly as `kernels.mask.pool_blocks` pools them on
    one device: `[B, L, H, D]` -> `[B, H, blocks.own, D]` in >= float32 (padded slots are garbage)."""
    batch, _, heads, dim = x.shape
    x = _extend(x.astype(jnp.promote_types(x.dtype, jnp.float32)), blocks)
    own_first = _device_value(blocks.tables["own_first"])
    offset = own_first * blocks.block - jax.lax.axis_index(FRAMES_AXIS) * blocks.local
    window = jax.lax.dynamic_slice_in_dim(x, offset, blocks.own * blocks.block, axis=1)
    position = own_first * blocks.block + jnp.arange(blocks.own * blocks.block)
    inside = (position < blocks.total)[None, :, None, None]
    window = window.reshape(batch, blocks.own, blocks.block, heads, dim)
    inside = inside.reshape(1, blocks.own, blocks.block, 1, 1)
    if pooling == "avg":
        counts = jax.lax.dynamic_slice_in_dim(jnp.asarray(blocks.valid_counts(), x.dtype), own_first, blocks.own)
        pooled = jnp.where(inside, window, 0).sum(axis=2) / counts[None, :, None, None]
    else:
        pooled = jnp.where(inside, window, -jnp.inf).max(axis=2)
    return pooled.transpose(0, 2, 1, 3)


def _all_pooled(pooled_owned: jax.Array, blocks: _Blocks) -> jax.Array:
    """The pooled rows of every global block `[B, H, nBlocks, D]` from each device's owned rows."""
    gathered = jax.lax.all_gather(pooled_owned, FRAMES_AXIS, axis=2, tiled=True)  # [B, H, devices*own, D]
    return gathered[:, :, blocks.gather_owned()]


def _local_mask(q_patch: jax.Array, k_patch: jax.Array, config: attn_lib.SparseConfig, q_blocks: _Blocks,
                k_blocks: _Blocks) -> tuple[BlockMask, jax.Array]:
    """Mask rows of the query blocks covering this device's patch queries, against all key blocks.

    Returns the mask (`q_len = cover * block_q`: the covering blocks laid out from the first one) and a
    bool `[cover]` marking the rows this device owns (for statistics that count every row once).
    """
    pooled_q = _all_pooled(_pool_owned(q_patch, q_blocks, config.pooling), q_blocks)
    pooled_k = _all_pooled(_pool_owned(k_patch, k_blocks, config.pooling), k_blocks)
    first = _device_value(q_blocks.tables["cover_first"])
    pad = ((0, 0), (0, 0), (0, q_blocks.cover), (0, 0))
    rows = jax.lax.dynamic_slice_in_dim(jnp.pad(pooled_q, pad), first, q_blocks.cover, axis=2)
    # The pooled rows as tokens of blocks of one: `predict_block_mask` pools them unchanged and applies
    # the very rule (same scores, softmax, ranking and counts) of the single-device call.
    unit = attn_lib.predict_mask(rows.transpose(0, 2, 1, 3), pooled_k.transpose(0, 2, 1, 3),
                                 dataclasses.replace(config, block_q=1, block_k=1))
    mask = BlockMask(selected=unit.selected, indices=unit.indices, counts=unit.counts, pooled_prob=unit.pooled_prob,
                     block_q=config.block_q, block_k=config.block_k, q_len=q_blocks.cover * config.block_q,
                     k_len=k_blocks.total)
    block_id = first + jnp.arange(q_blocks.cover)
    own_first = _device_value(q_blocks.tables["own_first"])
    owned = (block_id >= own_first) & (block_id < own_first + _device_value(q_blocks.tables["own_count"]))
    return mask, owned


def _mask_stats(mask: BlockMask, owned: jax.Array, layout: attn_lib.TokenLayout, q_blocks: _Blocks,
                dtype) -> dict[str, jax.Array]:
    """`block_sparsity` and `skipped_fraction` of the whole mask (as `attention.global_attention`), from
    the owned rows of every device (`psum`)."""
    owned_rows = owned[None, None, :, None]
    unselected = jax.lax.psum(jnp.sum(~mask.selected & owned_rows, dtype=jnp.int32), FRAMES_AXIS)
    size = mask.selected.shape[0] * mask.selected.shape[1] * q_blocks.num_blocks * mask.num_k_blocks
    block_sparsity = unselected.astype(dtype) / jax.lax.optimization_barrier(jnp.asarray(size, dtype))
    first = _device_value(q_blocks.tables["cover_first"])
    block_id = first + jnp.arange(q_blocks.cover)
    rows = jnp.clip(q_blocks.total - q_blocks.block * block_id, 0, q_blocks.block).astype(dtype)
    keys = np.minimum(mask.block_k, mask.k_len - mask.block_k * np.arange(mask.num_k_blocks))
    pairs = jnp.einsum("bhqk,q,k->bh", (mask.selected & owned_rows).astype(dtype), rows, jnp.asarray(keys, dtype))
    pairs = jax.lax.psum(pairs, FRAMES_AXIS)
    tokens, special = layout.tokens, layout.special_tokens
    computed = float(special * tokens + q_blocks.total * special) + pairs
    return {"block_sparsity": block_sparsity, "skipped_fraction": 1 - jnp.mean(computed) / float(tokens * tokens)}


def _to_blocks(q_patch: jax.Array, q_blocks: _Blocks) -> tuple[jax.Array, jax.Array]:
    """Local patch queries `[B, L, H, D]` placed in their covering blocks `[B, cover*block_q, H, D]`
    (zeros around), and their offset there."""
    offset = jax.lax.axis_index(FRAMES_AXIS) * q_blocks.local - _device_value(q_blocks.tables["cover_first"]) * \
        q_blocks.block
    shape = (q_patch.shape[0], q_blocks.cover * q_blocks.block) + q_patch.shape[2:]
    return jax.lax.dynamic_update_slice_in_dim(jnp.zeros(shape, q_patch.dtype), q_patch, offset, axis=1), offset


# --------------------------------------------------------------------------------------------------
# The ring variant: K/V shards around the devices, online softmax across steps


def _heads_major(x: jax.Array, dtype) -> jax.Array:
    return x.astype(dtype).transpose(0, 2, 1, 3)  # [B, T, H, D] -> [B, H, T, D]


def _empty_carry(q: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    acc = accumulation_dtype(q.dtype)
    return (jnp.full(q.shape[:-1], -jnp.inf, acc), jnp.zeros(q.shape[:-1], acc), jnp.zeros(q.shape, acc))


def _ring_patch_step(carry, queries, selected, k_special, v_special, k_patch, v_patch, shard_start: jax.Array,
                     k_len: int, block_k: int, block_q: int):
    """One ring step of the patch queries: the shard's special keys (dense) and its patch keys (the
    blocks each query block selected), key tile by key tile, a tile no row of a chunk selected skipped.

    queries `[B, H, n, C, block_q, D]` (n chunks of C query blocks), selected `[B, H, n, C, nK]` (None:
    dense), k/v `[B, H, T, D]`; carry: (m, l, o) of the queries' shape without / with D.
    """
    local = k_patch.shape[2]
    num_tiles = -(-local // RING_KEY_TILE)
    pad = ((0, 0), (0, 0), (0, num_tiles * RING_KEY_TILE - local), (0, 0))
    k_tiles, v_tiles = jnp.pad(k_patch, pad), jnp.pad(v_patch, pad)
    batch, heads, chunks, per_chunk, _, dim = queries.shape

    def chunk(args):
        (m, l, o), q_chunk, sel = args  # [B, H, C, bq], ..., [B, H, C, bq, D]; [B, H, C, nK]
        rows = q_chunk.reshape(batch, heads, per_chunk * block_q, dim)
        state = (m.reshape(rows.shape[:-1]), l.reshape(rows.shape[:-1]), o.reshape(rows.shape))
        if k_special.shape[2]:
            state = online_softmax_step(state, rows, k_special, v_special)

        def tile(t, state):
            start = t * RING_KEY_TILE
            position = shard_start + start + jnp.arange(RING_KEY_TILE)
            valid = (start + jnp.arange(RING_KEY_TILE) < local) & (position < k_len)  # [tile]
            if sel is not None:
                block = jnp.minimum(position // block_k, sel.shape[-1] - 1)
                visible = jnp.take(sel, block, axis=-1) & valid  # [B, H, C, tile]
            else:
                visible = jnp.broadcast_to(valid, (batch, heads, per_chunk, RING_KEY_TILE))
            keys = jax.lax.dynamic_slice_in_dim(k_tiles, start, RING_KEY_TILE, axis=2)
            values = jax.lax.dynamic_slice_in_dim(v_tiles, start, RING_KEY_TILE, axis=2)
            mask = jnp.broadcast_to(visible[:, :, :, None, :], (batch, heads, per_chunk, block_q, RING_KEY_TILE))
            mask = mask.reshape(batch, heads, per_chunk * block_q, RING_KEY_TILE)
            return jax.lax.cond(jnp.any(visible), lambda s: online_softmax_step(s, rows, keys, values, mask),
                                lambda s: s, state)

        m, l, o = jax.lax.fori_loop(0, num_tiles, tile, state)
        shape = (batch, heads, per_chunk, block_q)
        return m.reshape(shape), l.reshape(shape), o.reshape(shape + (dim,))

    moved = tuple(jnp.moveaxis(c, 2, 0) for c in carry)
    sel = None if selected is None else jnp.moveaxis(selected, 2, 0)
    out = jax.lax.map(chunk, (moved, jnp.moveaxis(queries, 2, 0), sel))
    return tuple(jnp.moveaxis(c, 0, 2) for c in out)


def _ring_special_step(carry, queries, k_shard, v_shard):
    """Special queries `[B, H, Ts, D]` against a whole shard (special and patch keys), dense, tile by tile."""
    local = k_shard.shape[2]
    num_tiles = -(-local // RING_KEY_TILE)
    pad = ((0, 0), (0, 0), (0, num_tiles * RING_KEY_TILE - local), (0, 0))
    k_tiles, v_tiles = jnp.pad(k_shard, pad), jnp.pad(v_shard, pad)

    def tile(t, state):
        start = t * RING_KEY_TILE
        keys = jax.lax.dynamic_slice_in_dim(k_tiles, start, RING_KEY_TILE, axis=2)
        values = jax.lax.dynamic_slice_in_dim(v_tiles, start, RING_KEY_TILE, axis=2)
        valid = (start + jnp.arange(RING_KEY_TILE) < local)[None, None, None, :]
        return online_softmax_step(state, queries, keys, values, valid)

    return jax.lax.fori_loop(0, num_tiles, tile, carry)


def _replicated_keys_step(carry, queries, k_extra, v_extra):
    """The global-only keys `[B, H, E, D]` (the same on every device) once, dense, for queries `[B, H, ..., D]`
    of any chunking (carry: the queries' shape without / with D)."""
    batch, heads = queries.shape[:2]
    rows = queries.reshape(batch, heads, -1, queries.shape[-1])
    m, l, o = (c.reshape(rows.shape[:3] + c.shape[len(queries.shape) - 1:]) for c in carry)
    m, l, o = online_softmax_step((m, l, o), rows, k_extra, v_extra)
    return m.reshape(carry[0].shape), l.reshape(carry[1].shape), o.reshape(carry[2].shape)


def _extra_queries_attention(q_extra: jax.Array, k: jax.Array, v: jax.Array, k_extra: jax.Array, v_extra: jax.Array
                             ) -> jax.Array:
    """Ring variant: the global-only queries `[B, E, H, D]` (replicated) over every device's K/V shard (model
    order) and the global-only keys. Each device attends to its own shard; the online-softmax states are
    combined over the devices (`pmax` / `psum`), so every device holds the same result without K/V moving."""
    operand = dot_dtype(q_extra.dtype)
    queries = _heads_major(scaled_queries(q_extra.astype(operand), 1 / math.sqrt(q_extra.shape[-1])), operand)
    m, l, o = _ring_special_step(_empty_carry(queries), queries, _heads_major(k, operand), _heads_major(v, operand))
    top = jax.lax.pmax(m, FRAMES_AXIS)
    weight = jnp.exp(m - top)
    state = (top, jax.lax.psum(l * weight, FRAMES_AXIS), jax.lax.psum(o * weight[..., None], FRAMES_AXIS))
    _, denom, acc = online_softmax_step(state, queries, _heads_major(k_extra, operand), _heads_major(v_extra, operand))
    return safe_divide(acc, denom).transpose(0, 2, 1, 3).astype(q_extra.dtype)


def _ring_attention(q_blocks: jax.Array, selected: jax.Array | None, q_special: jax.Array, k: jax.Array,
                    v: jax.Array, layout_local: attn_lib.TokenLayout, k_len: int, block_k: int, block_q: int,
                    devices: int, extra_kv: tuple[jax.Array, jax.Array] | None = None) -> tuple[jax.Array, jax.Array]:
    """Ring attention of the local queries (patch queries in covering blocks `[B, cover*bq, H, D]` with
    mask rows `selected` `[B, H, cover, nK]`; special queries `[B, Ts, H, D]`) over every device's
    K/V shard (model order `[B, F*(special+patch), H, D]`) and the global-only keys `extra_kv`
    (`[B, E, H, D]`, replicated; attended once, before the ring). Returns (patch out, special out)."""
    batch, q_rows, heads, dim = q_blocks.shape
    operand = dot_dtype(q_blocks.dtype)
    scale = 1 / math.sqrt(dim)
    cover = q_rows // block_q
    logit_bytes = jnp.dtype(accumulation_dtype(q_blocks.dtype)).itemsize
    per_chunk = max(1, min(cover, RING_STEP_LOGITS_BYTES // (logit_bytes * batch * heads * block_q * RING_KEY_TILE)))
    chunks = -(-cover // per_chunk)
    queries = _heads_major(scaled_queries(q_blocks.astype(operand), scale), operand)
    queries = jnp.pad(queries, ((0, 0), (0, 0), (0, (chunks * per_chunk - cover) * block_q), (0, 0)))
    queries = queries.reshape(batch, heads, chunks, per_chunk, block_q, dim)
    if selected is not None:
        selected = jnp.pad(selected, ((0, 0), (0, 0), (0, chunks * per_chunk - cover), (0, 0)))
        selected = selected.reshape(batch, heads, chunks, per_chunk, -1)
    special_q = _heads_major(scaled_queries(q_special.astype(operand), scale), operand)
    patch_carry = _empty_carry(queries)
    special_carry = _empty_carry(special_q)
    if extra_kv is not None:
        k_extra, v_extra = (_heads_major(x, operand) for x in extra_kv)
        patch_carry = _replicated_keys_step(patch_carry, queries, k_extra, v_extra)
        if special_q.shape[2]:
            special_carry = _replicated_keys_step(special_carry, special_q, k_extra, v_extra)
    index = jax.lax.axis_index(FRAMES_AXIS)
    shift = [(i, (i - 1) % devices) for i in range(devices)]  # device i hands its shard to i-1

    def attend(s, k_shard, v_shard, patch_carry, special_carry):
        source = (index + s) % devices
        k_sp, k_pa = attn_lib.split_tokens(k_shard, layout_local)
        v_sp, v_pa = attn_lib.split_tokens(v_shard, layout_local)
        k_sp, k_pa, v_sp, v_pa = (_heads_major(x, operand) for x in (k_sp, k_pa, v_sp, v_pa))
        patch_carry = _ring_patch_step(patch_carry, queries, selected, k_sp, v_sp, k_pa, v_pa,
                                       source * layout_local.frames * layout_local.patch, k_len, block_k, block_q)
        if special_q.shape[2]:
            full_k = _heads_major(k_shard, operand)
            full_v = _heads_major(v_shard, operand)
            special_carry = _ring_special_step(special_carry, special_q, full_k, full_v)
        return patch_carry, special_carry

    def step(s, state):  # attend to the shard at hand, then hand it on: devices - 1 transfers in all
        (k_shard, v_shard), patch_carry, special_carry = state
        patch_carry, special_carry = attend(s, k_shard, v_shard, patch_carry, special_carry)
        return jax.lax.ppermute((k_shard, v_shard), FRAMES_AXIS, shift), patch_carry, special_carry

    (k, v), patch_carry, special_carry = jax.lax.fori_loop(0, devices - 1, step, ((k, v), patch_carry, special_carry))
    patch_carry, special_carry = attend(devices - 1, k, v, patch_carry, special_carry)
    _, denom, acc = patch_carry
    out = safe_divide(acc, denom).reshape(batch, heads, chunks * per_chunk * block_q, dim)[:, :, :q_rows]
    _, s_denom, s_acc = special_carry
    return (out.transpose(0, 2, 1, 3).astype(q_blocks.dtype),
            safe_divide(s_acc, s_denom).transpose(0, 2, 1, 3).astype(q_blocks.dtype))


# --------------------------------------------------------------------------------------------------
# The sharded global attention


def _local_global_attention(q, k, v, extra, layout: attn_lib.TokenLayout, config: attn_lib.SparseConfig | None,
                            variant: str, devices: int, stats_dtype):
    """Inside `shard_map`: q, k, v `[B, F, P, H, D]` (this device's F frames) and `extra` (None, or q, k, v
    `[B, E, H, D]` of the layout's global-only tokens, on every device) -> (out, extra out, global stats)."""
    batch, frames, per_frame, heads, dim = q.shape
    framed = dataclasses.replace(layout, extra=0)  # the frames' tokens; the extra ones travel apart
    local_layout = dataclasses.replace(framed, frames=frames)
    extra_kv = None if extra is None else extra[1:]

    def joined(x):
        return x.reshape(batch, frames * per_frame, heads, dim)

    q, k, v = joined(q), joined(k), joined(v)
    dense = attn_lib.layer_mode(config) != attn_lib.SPARSE or layout.patch == 0
    order = None
    if not dense and config.hilbert:  # the Hilbert order is per frame: local
        order = attn_lib.hilbert_tokens(local_layout)
        q, k, v = q[:, order], k[:, order], v[:, order]
    q_special, q_patch = attn_lib.split_tokens(q, local_layout)
    patch_total = layout.frames * layout.patch
    q_blocks_geometry = _Blocks(patch_total, frames * layout.patch, devices, config.block_q if not dense else BLOCK_Q)
    if dense:
        stats = attn_lib.empty_stats(stats_dtype)
        mask = selected = None
        q_blocks, offset = _to_blocks(q_patch, q_blocks_geometry)
    else:
        _, k_patch = attn_lib.split_tokens(k, local_layout)
        k_blocks_geometry = _Blocks(patch_total, frames * layout.patch, devices, config.block_k)
        mask, owned = _local_mask(q_patch, k_patch, config, q_blocks_geometry, k_blocks_geometry)
        selected = mask.selected
        stats = _mask_stats(mask, owned, layout, q_blocks_geometry, stats_dtype)
        q_blocks, offset = _to_blocks(q_patch, q_blocks_geometry)
    out_extra = None
    if variant == "allgather":
        k_all = jax.lax.all_gather(k, FRAMES_AXIS, axis=1, tiled=True)
        v_all = jax.lax.all_gather(v, FRAMES_AXIS, axis=1, tiled=True)
        k_special, k_patch_all = attn_lib.split_tokens(k_all, framed)
        v_special, v_patch_all = attn_lib.split_tokens(v_all, framed)
        if extra is not None:  # the global-only tokens are keys of every query and attend to every key
            k_all, v_all = (jnp.concatenate([a, e], axis=1) for a, e in ((k_all, extra[1]), (v_all, extra[2])))
            k_special, v_special = (jnp.concatenate([a, e], axis=1) for a, e in ((k_special, extra[1]),
                                                                                 (v_special, extra[2])))
            out_extra = dense_attention(extra[0], k_all, v_all)
        if dense:
            out = dense_attention(q, k_all, v_all)
            return out.reshape(batch, frames, per_frame, heads, dim), out_extra, stats
        sinks = {"sink_k": k_special, "sink_v": v_special} if k_special.shape[1] else {}
        out_blocks = block_sparse_attention(q_blocks, k_patch_all, v_patch_all, mask, backend=config.backend, **sinks)
        out_special = dense_attention(q_special, k_all, v_all) if layout.special else q_special
    else:
        block_k = BLOCK_K if dense else config.block_k
        out_blocks, out_special = _ring_attention(q_blocks, selected, q_special, k, v, local_layout, patch_total,
                                                  block_k, q_blocks_geometry.block, devices, extra_kv)
        if not layout.special:
            out_special = q_special
        if extra is not None:
            out_extra = _extra_queries_attention(extra[0], k, v, extra[1], extra[2])
    out_patch = jax.lax.dynamic_slice_in_dim(out_blocks, offset, q_patch.shape[1], axis=1)
    out = attn_lib.merge_tokens(out_special, out_patch, local_layout)
    if order is not None:
        out = out[:, np.argsort(order)]
    return out.reshape(batch, frames, per_frame, heads, dim), out_extra, stats


def frames_global_attention(layout: attn_lib.TokenLayout, config: attn_lib.SparseConfig | None,
                            parallel: SequenceParallel):
    """The sharded counterpart of `attention.frames_global_attention`: `attend(q, k, v)` for q, k, v
    `[B*S, P, H, D]` (rows = frames), frames split over `parallel.mesh`, same outputs and stats. With
    `layout.extra`, q, k, v are pairs (frame rows, global-only tokens `[B, E, H, D]`, replicated), as there."""
    check_supported(config)
    devices = parallel.devices
    check_frames(layout.frames, devices)
    per_frame = layout.special + layout.patch

    def attend(q, k, v):
        q, k, v, extra = attn_lib.frame_rows(layout, q, k, v)
        rows, tokens, heads, dim = q.shape
        shape = (rows // layout.frames, layout.frames, per_frame, heads, dim)
        stats_dtype = jnp.promote_types(q.dtype, jnp.float32)
        local = functools.partial(_local_global_attention, layout=layout, config=config, variant=parallel.variant,
                                  devices=devices, stats_dtype=stats_dtype)
        spec = P(None, FRAMES_AXIS)
        framed = (q.reshape(shape), k.reshape(shape), v.reshape(shape))
        if extra is None:
            sharded = shard_map(lambda q, k, v: local(q, k, v, None)[::2], parallel.mesh, in_specs=(spec,) * 3,
                                out_specs=(spec, P()))
            out, stats = sharded(*framed)
            return out.reshape(rows, tokens, heads, dim), stats
        sharded = shard_map(local, parallel.mesh, in_specs=((spec,) * 3) + ((P(), P(), P()),),
                            out_specs=(spec, P(), P()))
        out, out_extra, stats = sharded(*framed, extra)
        return (out.reshape(rows, tokens, heads, dim), out_extra), stats

    return attend


def sharded_block_mask(q: jax.Array, k: jax.Array, layout: attn_lib.TokenLayout, config: attn_lib.SparseConfig,
                       mesh: Mesh) -> jax.Array:
    """The bool block map `[B, H, nQ, nK]` the sharded attention uses, assembled from every device's owned
    rows (for checking it against `attention.predict_mask` on one device). q, k `[B, T, H, D]` model order."""
    check_supported(config)
    devices = mesh_devices(mesh)
    check_frames(layout.frames, devices)
    batch, _, heads, dim = q.shape
    frames = layout.frames // devices
    local_layout = dataclasses.replace(layout, frames=frames)
    patch_total = layout.frames * layout.patch
    q_geometry = _Blocks(patch_total, frames * layout.patch, devices, config.block_q)
    k_geometry = _Blocks(patch_total, frames * layout.patch, devices, config.block_k)

    def local(q, k):
        q, k = (x.reshape(batch, frames * (layout.special + layout.patch), heads, dim) for x in (q, k))
        if config.hilbert:
            order = attn_lib.hilbert_tokens(local_layout)
            q, k = q[:, order], k[:, order]
        mask, owned = _local_mask(attn_lib.split_tokens(q, local_layout)[1], attn_lib.split_tokens(k, local_layout)[1],
                                  config, q_geometry, k_geometry)
        # owned rows in this device's padded owned slots, then all devices' slots in block order
        own_first = _device_value(q_geometry.tables["own_first"])
        start = own_first - _device_value(q_geometry.tables["cover_first"])
        pad = ((0, 0), (0, 0), (0, q_geometry.own), (0, 0))
        rows = jax.lax.dynamic_slice_in_dim(jnp.pad(mask.selected, pad), start, q_geometry.own, axis=2)
        return _all_pooled(rows, q_geometry)

    shape = (batch, layout.frames, layout.special + layout.patch, heads, dim)
    spec = P(None, FRAMES_AXIS)
    return shard_map(local, mesh, in_specs=(spec, spec), out_specs=P())(q.reshape(shape), k.reshape(shape))


