"""Capture of attention analyses inside the model's own jitted forward (no host round trip per layer).

`CaptureConfig` is a static, hashable field of `ForwardOptions` (`capture=`). For each chosen global
layer, the model's q/k/v (after qk-norm and RoPE) are analysed where the layer runs, inside its
`lax.scan` (`layers.run_alternating`); the results are stacked over the captured layers, in the order
of `CaptureConfig.layers`, and returned as the model output `attention_capture`:

    regions          {mean, max, row_mass_mean, row_mass_std}: [L, B, H, 4] (REGIONS order)
    mass             [L, B, H, nQ, nKp + 1]   (with mass=True; `block_attention_mass`)
    pooled_q, pooled_k  [L, B, H, nQ, D], [L, B, H, nKp, D]  (with pooled="avg"|"max": the selector's pooled
                     patch blocks, `kernels.mask.pool_blocks`; the inputs of learned projections)
    quality          {recall, output_rel_l2 (unless output_error=False)}: [L, n_configs, B, H], block_sparsity
                     [L, n_configs]
    masks            tuple, per quality config, of its block map [L, B, H, nQ, nK] (with masks=True)
    correspondences  {frame, y, x, weight}: [L, B, n_points, F, top_k]
    attention_map    [L, B, map_size, map_size]
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxsparse.analysis.mass import DEFAULT_CHUNK, block_attention_mass, patch_sequences
from jaxsparse.analysis.recall import mask_quality, mask_recall
from jaxsparse.analysis.statistics import attention_map, query_correspondences, region_statistics
from jaxsparse.attention import SparseConfig, TokenLayout
from jaxsparse.kernels import dense_attention
from jaxsparse.kernels.mask import BLOCK_K, BLOCK_Q, POOLINGS, pool_blocks


def _is_index(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and value >= 0


@dataclasses.dataclass(frozen=True)
class CaptureConfig:
    """What to capture, and where (static: part of the compiled program's key).

    layers: global layer indices to analyse (e.g. `(0, 11, 23)`).
    regions: region statistics (S2S/S2P/P2S/P2P). mass: the block-pooled mass (`block_q`/`block_k`
    blocks, Hilbert order with `hilbert`). quality: `SparseConfig`s whose mask recall and output error
    are measured on the captured layers (masks: also keep their block maps). points: query patches
    `(frame, y, x)` for correspondences
    (top `top_k` keys per frame). map_size: side of the downsampled attention map (0 = none).
    chunk: queries per chunk of the exact softmax passes (memory O(B x chunk x T)).
    pooled: None, or the pooling ("avg" | "max") of the patch blocks to return (`block_q`/`block_k`, Hilbert
    order with `hilbert`). Quality configs with `projections=True` use the layer's projection weights
    (`capture_layer(..., projection=)`).
    output_error: also the quality configs' output error vs dense (False: recall and block sparsity only,
    no dense or sparse attention output is computed).
    """

    layers: tuple[int, ...]
    regions: bool = True
    mass: bool = False
    quality: tuple[SparseConfig, ...] = ()
    masks: bool = False
    points: tuple[tuple[int, int, int], ...] = ()
    top_k: int = 8
    map_size: int = 0
    chunk: int = DEFAULT_CHUNK
    block_q: int = BLOCK_Q
    block_k: int = BLOCK_K
    hilbert: bool = False
    pooled: str | None = None
    output_error: bool = True

    def __post_init__(self):
        layers = tuple(self.layers) if isinstance(self.layers, list | tuple) else None
        if not layers or not all(_is_index(i) for i in layers) or len(set(layers)) != len(layers):
            raise ValueError(f"CaptureConfig: layers must be a non-empty tuple of distinct non-negative ints, "
                             f"got {self.layers!r}")
        object.__setattr__(self, "layers", tuple(int(i) for i in layers))
        quality = tuple(self.quality)
        if not all(isinstance(c, SparseConfig) for c in quality):
            raise TypeError(f"CaptureConfig: quality must be a tuple of SparseConfig, got {self.quality!r}")
        object.__setattr__(self, "quality", quality)
        points = tuple(tuple(p) for p in self.points)
        if not all(len(p) == 3 and all(_is_index(v) for v in p) for p in points):
            raise ValueError(f"CaptureConfig: points must be (frame, y, x) triples of non-negative ints, "
                             f"got {self.points!r}")
        object.__setattr__(self, "points", tuple(tuple(int(v) for v in p) for p in points))
        for name in ("top_k", "chunk", "block_q", "block_k"):
            value = getattr(self, name)
            if not _is_index(value) or value == 0:
                raise ValueError(f"CaptureConfig: {name} must be a positive int, got {value!r}")
        if not _is_index(self.map_size):
            raise ValueError(f"CaptureConfig: map_size must be a non-negative int, got {self.map_size!r}")
        if not isinstance(self.output_error, bool):
            raise ValueError(f"CaptureConfig: output_error must be a bool, got {self.output_error!r}")
        if self.pooled is not None and self.pooled not in POOLINGS:
            raise ValueError(f"CaptureConfig: pooled must be None or one of {POOLINGS}, got {self.pooled!r}")
        if self.chunk % self.block_q:
            raise ValueError(f"CaptureConfig: chunk must be a multiple of block_q={self.block_q}, got {self.chunk}")

    def slot(self, layer: int) -> int | None:
        return self.layers.index(layer) if layer in self.layers else None


def capture_layer(q: jax.Array, k: jax.Array, v: jax.Array, layout: TokenLayout, config: CaptureConfig,
                  projection: dict | None = None) -> dict[str, Any]:
    """Every analysis `config` asks for on one layer's q/k/v `[B, T, H, D]` (model order); `projection`:
    the layer's learned block-score projection (used by the quality configs with `projections=True`)."""
    out: dict[str, Any] = {}
    if config.pooled is not None:
        _, q_patch, _, k_patch = patch_sequences(q, k, layout, config.hilbert)
        out["pooled_q"] = pool_blocks(q_patch, config.block_q, config.pooled)
        out["pooled_k"] = pool_blocks(k_patch, config.block_k, config.pooled)
    if config.regions:
        out["regions"] = region_statistics(q, k, layout, chunk=config.chunk)
    mass = None
    if config.mass:
        mass = block_attention_mass(q, k, layout, block_q=config.block_q, block_k=config.block_k,
                                    chunk=config.chunk, hilbert=config.hilbert)
        out["mass"] = mass
    if config.quality:
        # one dense output and one block mass per block grid, shared by every config that needs it
        dense = dense_attention(q, k, v) if config.output_error else None
        masses = {} if mass is None else {(config.block_q, config.block_k, config.hilbert): mass}
        for sparse in config.quality:
            grid = (sparse.block_q, sparse.block_k, sparse.hilbert)
            if sparse.specials == "dense_specials" and grid not in masses:
                masses[grid] = block_attention_mass(q, k, layout, block_q=grid[0], block_k=grid[1],
                                                    chunk=max(config.chunk // grid[0], 1) * grid[0], hilbert=grid[2])

        def quality_of(sparse: SparseConfig) -> dict[str, jax.Array]:
            grid = (sparse.block_q, sparse.block_k, sparse.hilbert)
            weights = projection if sparse.projections else None
            if config.output_error:
                return mask_quality(q, k, v, layout, sparse, chunk=config.chunk, mass=masses.get(grid), dense=dense,
                                    projection=weights)
            recall, sparsity, selected = mask_recall(q, k, layout, sparse, chunk=config.chunk, mass=masses.get(grid),
                                                     projection=weights)
            return {"recall": recall, "block_sparsity": sparsity, "mask": selected}

        # configs that differ only in rho and tau are one program over their rules (`SparseConfig.program`):
        # one copy of the selection and the quality code per family, mapped over the family's rules
        families: dict[SparseConfig, list[int]] = {}
        for index, sparse in enumerate(config.quality):
            families.setdefault(sparse.program(), []).append(index)
        results: list[Any] = [None] * len(config.quality)
        for program, members in families.items():
            if len(members) == 1:
                results[members[0]] = quality_of(config.quality[members[0]])
                continue
            rules = jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]),
                                 *[config.quality[i].selection() for i in members])
            mapped = jax.lax.map(lambda rule, program=program: quality_of(program.with_rule(rule)), rules)
            for slot, index in enumerate(members):
                results[index] = jax.tree.map(lambda a, slot=slot: a[slot], mapped)
        maps = tuple(r.pop("mask") for r in results)
        out["quality"] = jax.tree.map(lambda *a: jnp.stack(a), *results)
        if config.masks:
            out["masks"] = maps
    if config.points:
        out["correspondences"] = query_correspondences(q, k, layout, config.points, config.top_k)
    if config.map_size:
        out["attention_map"] = attention_map(q, k, config.map_size, chunk=config.chunk)
    return out


def check_capture_layers(config: CaptureConfig, rounds: int) -> None:
    bad = [i for i in config.layers if i >= rounds]
    if bad:
        raise ValueError(f"capture: layers {bad} do not exist; the model has {rounds} global layers")
