"""Peak memory of one forward, estimated from the config before anything is compiled.

`estimate(model_config, frames, image_hw, sparse, dtype)` adds up what XLA's compiled memory analysis
reports for the compiled forward of `jaxsparse.api` (arguments + outputs + temporaries):

- parameters: exact, from the abstract model (no memory allocated); parameters the run does not read
  (VGGT's track head without query points) are pruned by jit and not counted;
- inputs and outputs: exact sizes of the images and the `Reconstruction` fields;
- activations: the live set at the peak, per model from its shapes: the aggregator layers the heads
  read (kept in the compute dtype) plus the largest of one block's working set, a global attention's
  (with the block mask of a sparse layer, O(blocks^2) but 5 bytes a block pair) and the DPT heads' (one
  chunk of frames at full resolution). Attention logits are bounded in every backend (dense kernels
  chunk them; the sparse backends hold one query block's keys at a time). The attention terms follow the
  path the kernels take on the platform (`kernels.resolve_backend`, `kernels.choose_dense_implementation`;
  on this process's GPU after their probes, so a kernel that fell back is sized as its fallback): the
  Triton and TPU kernels' index copies, and on an accelerator the logits XLA holds whole when cuDNN does
  not apply or failed (cuDNN's flash attention holds none).

`devices` gives the per-device peak of a run over a mesh (`jaxsparse.sharding`): parameters are
replicated, the frame-wise parts split over the devices, and the sequence-parallel global attention adds
the all-gathered K/V ("allgather", O(T)) or the K/V shards in flight ("ring", O(T / devices)).

`check(...)` refuses a run whose estimate exceeds 0.9x the available memory (CPU: MemAvailable of
/proc/meminfo; GPU, TPU: the device's `bytes_limit`; `JAXSPARSE_MEMORY_LIMIT` in bytes overrides), naming
what would fit: Linux kills an over-committed process without an exception, so this comes first.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from typing import Any

import jax
import numpy as np
from flax import nnx

from jaxsparse import models
from jaxsparse.attention import SPARSE, layer_mode
from jaxsparse.deprecation import warn_once
from jaxsparse.layers import chunk_rows
from jaxsparse.resources import SAFETY, host_available_bytes
from jaxsparse.sharding import SEQUENCE_PARALLEL

LIMIT_VARIABLE = "JAXSPARSE_MEMORY_LIMIT"
_FIELD_CHANNELS = 3 + 1 + 1 + 1 + 3  # world_points, world_points_conf, depth, depth_conf, depth_points
CPU_ATTENTION_BUDGET = 4 << 20  # logits of one dense-attention step (kernels.dense XLA_LOGITS_BUDGET_BYTES)


class MemoryLimitError(ValueError):
    """The estimated peak memory of a run exceeds what is available."""


@dataclasses.dataclass(frozen=True)
class MemoryEstimate:
    """Peak bytes of one forward on one device, by part."""

    parameters: int
    inputs: int
    outputs: int
    activations: int
    devices: int = 1
    sequence_parallel: str | None = None  # the global-attention variant across devices (None: one device)

    @property
    def total(self) -> int:
        return self.parameters + self.inputs + self.outputs + self.activations


def _model_name(cfg: Any) -> str:
    for name in models.names():
        if isinstance(cfg, models.spec(name).config_class):
            return name
    raise ValueError(f"model_config: {type(cfg).__name__} is not the config of a registered model")


@functools.lru_cache(maxsize=16)
def _parameter_sizes(name: str, cfg: Any) -> tuple[tuple[str, int], ...]:
    graphdef, state = models.abstract_loaded(name, cfg)  # bfloat16 layers keep bfloat16 weights once loaded
    shapes = models.flat_shapes(nnx.merge(graphdef, state))
    return tuple((key, int(np.prod(s.shape)) * np.dtype(s.dtype).itemsize) for key, s in shapes.items())


def _parameter_bytes(name: str, cfg: Any, tracking: bool) -> int:
    return sum(size for key, size in _parameter_sizes(name, cfg) if tracking or not key.startswith("track_head."))


def _with_dtype(cfg: Any, dtype: str | None) -> Any:
    """The config a model loaded with `dtype` has (`load_model(..., dtype=)` replaces the config's)."""
    if dtype is None or not dataclasses.is_dataclass(cfg) or not hasattr(cfg, "dtype"):
        return cfg
    return dataclasses.replace(cfg, dtype=dtype)


def _itemsize(dtype: str | None, cfg: Any) -> int:
    from jaxsparse.layers import compute_dtype

    return np.dtype(compute_dtype(dtype or getattr(cfg, "dtype", "float32"))).itemsize


def _work_itemsize(itemsize: int, platform: str) -> int:
    """Bytes per element of the working set: XLA CPU computes 16-bit floats in float32 (only what is held
    across layers, the kept layers and the residual stream between blocks, stays 16-bit)."""
    return 4 if platform == "cpu" and itemsize == 2 else itemsize


def _index_copies(backend: str, key_blocks: int, block_k: int) -> int:
    """Copies of the mask's int32 indices the sparse `backend` makes: the TPU kernel flattens them into its
    scalar-prefetch table; the Triton kernel pads each row to whole steps of `128 // block_k` blocks, a copy when
    the row does not fill them; gather and the Mosaic GPU kernel read them as they are."""
    if backend == "tpu_pallas":
        return 1
    if backend == "pallas":
        from jaxsparse.kernels.pallas_gpu import KEYS_PER_STEP

        return int(key_blocks % max(1, KEYS_PER_STEP // block_k) != 0)
    return 0


def _half_or_full(itemsize: int) -> str:
    return {2: "bfloat16", 4: "float32"}.get(itemsize, "float64")


def _head_dim(cfg: Any) -> int:
    return _width(cfg) // getattr(cfg, "num_heads", 16)


def _sparse_backend(cfg: Any, sparse: Any, itemsize: int, platform: str) -> str:
    """The backend a sparse layer of `sparse` runs on `platform` (on this process's GPU: after the kernels' probes)."""
    from jaxsparse.kernels import resolve_backend

    return resolve_backend(sparse.backend, _half_or_full(itemsize), platform, head_dim=_head_dim(cfg),
                           block_q=sparse.block_q, block_k=sparse.block_k)


def _mask_bytes(cfg: Any, tokens: int, query_tokens: int, sparse: Any, platform: str = "cpu", itemsize: int = 4) -> int:
    """The block mask of one sparse global layer of `sparse` (a `SparseConfig`; None or dense: nothing): the
    bool map and the int32 indices of every key block per row (the counts are data) for the local query
    blocks against all key blocks, in the config's block sizes, plus the float32 working set of one row
    chunk; plus the index copy of the backend that runs (`_index_copies`: the TPU kernel's table, the Triton
    kernel's padded rows), as `kernels.resolve_backend` chooses it for inputs of `itemsize` bytes on `platform`."""
    if layer_mode(sparse) != SPARSE:
        return 0
    from jaxsparse.kernels.mask import MASK_CHUNK_BYTES

    heads = getattr(cfg, "num_heads", 16)
    rows, key_blocks = -(-query_tokens // sparse.block_q), -(-tokens // sparse.block_k)
    pairs = heads * rows * key_blocks
    copies = _index_copies(_sparse_backend(cfg, sparse, itemsize, platform), key_blocks, sparse.block_k)
    index_bytes = 4 * (1 + copies)
    return int(pairs * (1 + index_bytes)) + 4 * min(MASK_CHUNK_BYTES, 4 * pairs)  # scores, probs, sort, counts


def _dense_attention_bytes(cfg: Any, frames: int, grid: int, special: int, itemsize: int, platform: str,
                           sparse: Any) -> int:
    """What the dense attention calls of one block hold beyond their operands, on an accelerator, for the
    implementation `kernels.choose_dense_implementation` picks there (on this process's GPU: after cuDNN's
    probe): nothing with cuDNN's flash attention, the logits where XLA takes them whole (the fallback when
    cuDNN does not apply or failed). On CPU 0: the calibrated `CPU_ATTENTION_BUDGET` covers it."""
    if platform == "cpu":
        return 0
    from jaxsparse.kernels.dense import choose_dense_implementation, dense_working_bytes

    heads, dim, per_frame = getattr(cfg, "num_heads", 16), _head_dim(cfg), special + grid
    tokens = frames * per_frame
    dtype = _half_or_full(itemsize)
    calls = [(frames, per_frame, per_frame)]  # frame attention: every frame's tokens
    calls.append((1, frames * special, tokens) if layer_mode(sparse) == SPARSE else (1, tokens, tokens))
    worst = 0
    for batch, q_len, k_len in calls:
        q = jax.ShapeDtypeStruct((batch, q_len, heads, dim), dtype)
        k = jax.ShapeDtypeStruct((batch, k_len, heads, dim), dtype)
        implementation = choose_dense_implementation(q, k, platform)
        worst = max(worst, dense_working_bytes(batch, heads, q_len, k_len, implementation))
    return worst


def sparse_of(sparse: Any, cdf_threshold: float | None, where: str) -> Any:
    """The `SparseConfig` (or None: dense) of `sparse`; the older spelling, a rho float (or None with a
    `cdf_threshold`), builds one and warns once."""
    from jaxsparse.attention import SparseConfig

    if isinstance(sparse, SparseConfig):
        if cdf_threshold is not None:
            raise ValueError(f"{where}: cdf_threshold is part of the SparseConfig; do not pass it beside one")
        return sparse
    if sparse is None and cdf_threshold is None:
        return None
    warn_once(f"{where}: pass the run's SparseConfig (or None for dense) instead of sparsity / cdf_threshold "
              "numbers; the numbers are accepted for one release", stacklevel=3)
    return SparseConfig(sparsity=sparse, cdf_threshold=cdf_threshold)


def _vggt_activations(cfg: Any, frames: int, height: int, width: int, itemsize: int, attention: int = 0, *,
                      platform: str = "cpu", sparse: Any = None, sequence_frames: int | None = None) -> int:
    """Live bytes at the peak of VGGT's forward on one device holding `frames` frames (calibrated on XLA CPU,
    see tests/test_memory.py); `attention`: what a sequence-parallel global attention adds to a block's
    working set; `sequence_frames`: frames of the whole sequence (the mask's key blocks span them)."""
    p = cfg.patch_size
    grid = (height // p) * (width // p)
    tokens = frames * (cfg.num_special + grid)
    work = _work_itemsize(itemsize, platform)
    kept = len(cfg.kept_layers()) * tokens * 2 * cfg.embed_dim * itemsize  # what the heads read
    block = 12 * tokens * cfg.embed_dim * work  # one block's working set (qkv, MLP hidden, residual)
    # a global attention: the local q/k/v, what the sequence-parallel variant holds of the others' K/V
    # (`attention`) and a sparse layer's block mask
    mask = _mask_bytes(cfg, (sequence_frames or frames) * grid, frames * grid, sparse, platform, itemsize)
    global_attention = 3 * tokens * cfg.embed_dim * work + attention + mask
    chunk = chunk_rows(frames, cfg.frames_chunk_size)  # the heads' frames per chunk
    heads = 0
    for head in (cfg.depth_head, cfg.point_head):
        if head is None:
            continue
        head_bytes = 4  # the heads run in float32 (head_dtype)
        full = chunk * height * width * (head.features // 2 + 32 + head.output_dim) * head_bytes
        fused = chunk * (8 * height // p) * (8 * width // p) * head.features * head_bytes  # at 8x the patch grid
        heads = max(heads, full + fused)  # the heads run one after the other
    # (the geometry of the fields runs after the heads' buffers are freed; the fields are the outputs)
    dense = _dense_attention_bytes(cfg, frames, grid, cfg.num_special, itemsize, platform, sparse)
    return kept + max(block, global_attention, heads) + CPU_ATTENTION_BUDGET + dense


def _generic_activations(cfg: Any, frames: int, height: int, width: int, itemsize: int, attention: int = 0, *,
                         platform: str = "cpu", sparse: Any = None, sequence_frames: int | None = None) -> int:
    """Transformer over all tokens: a block's working set plus full-resolution fields."""
    p = cfg.patch_size
    tokens = frames * (1 + (height // p) * (width // p))
    work = _work_itemsize(itemsize, platform)
    grid = (height // p) * (width // p)
    mask = _mask_bytes(cfg, (sequence_frames or frames) * grid, frames * grid, sparse, platform, itemsize)
    dense = _dense_attention_bytes(cfg, frames, grid, 1, itemsize, platform, sparse)
    return 12 * tokens * _width(cfg) * work + attention + mask + dense + frames * height * width * _FIELD_CHANNELS * 4


@functools.lru_cache(maxsize=16)
def _stacked_half_bytes(name: str, cfg: Any) -> int:
    """Bytes of the 16-bit weights of stacked layers (`layers.create_stack`): XLA CPU holds a copy of each
    stack while its loop runs (the bits the loop slices, `kernels.common.to_bits`)."""
    graphdef, state = models.abstract_loaded(name, cfg)
    total = 0
    for _, node in nnx.iter_graph(nnx.merge(graphdef, state)):
        if isinstance(node, nnx.Module) and getattr(node, "stacked_layers", None):
            for leaf in jax.tree.leaves(nnx.state(node)):
                if np.dtype(leaf.dtype).itemsize == 2 and jax.numpy.issubdtype(leaf.dtype, jax.numpy.floating):
                    total += int(np.prod(leaf.shape)) * 2
    return total


def _width(cfg: Any) -> int:
    return getattr(cfg, "embed_dim", getattr(cfg, "dim", 1024))


ACTIVATIONS = {"vggt": _vggt_activations}  # model name -> activation bytes; others use the generic rule


def sequence_parallel_bytes(model_config: Any, frames: int, image_hw: tuple[int, int], itemsize: int, devices: int,
                            variant: str) -> int:
    """Bytes a sequence-parallel global attention adds per device to one block's working set.

    allgather: the all-gathered K and V of every frame, heads-major for the patch and the special
    queries' kernels (4 x T x C);
    ring: the K/V shard being used, the one arriving, their heads-major copies and the float32
    accumulator of the local queries (about 7 x T/devices x C). In the dot dtype (`itemsize`).
    """
    p = model_config.patch_size
    tokens = frames * (getattr(model_config, "num_special", 1) + (image_hw[0] // p) * (image_hw[1] // p))
    width = _width(model_config)
    if devices == 1:
        return 0
    if variant == "allgather":
        return 4 * tokens * width * itemsize
    if variant == "ring":
        local = -(-tokens // devices)
        return 6 * local * width * itemsize + local * width * 4
    raise ValueError(f"sequence_parallel: expected one of {SEQUENCE_PARALLEL}, got {variant!r}")


def estimate(model_config: Any, frames: int, image_hw: tuple[int, int], sparse: Any = None,
             dtype: str | None = None, *, devices: int = 1, tracking: bool = False,
             sequence_parallel: str = "allgather", platform: str | None = None,
             cdf_threshold: float | None = None) -> MemoryEstimate:
    """Estimated peak bytes per device of one forward of `frames` images of `image_hw` (preprocessed size).

    sparse: the run's `SparseConfig` (None: dense); a sparse run (`attention.layer_mode` decides) adds the
    block mask of a sparse layer (its bool map and the indices of every key block per row, in the config's
    block sizes: the counts are data), not attention logits (every backend bounds those, module docstring).
    A rho number (and `cdf_threshold`) in its place is the older spelling (warns once).
    dtype: compute dtype (None: the config's). devices: frames split over that many devices
    (parameters replicated), global attention by `sequence_parallel` ("allgather" | "ring").
    platform: "cpu" or an accelerator ("gpu", "tpu"); None: `jax.default_backend()`. On CPU, XLA
    computes 16-bit floats in float32 and holds the bits of each 16-bit layer stack once more; the
    accelerator figures are the same model without those (not measured on one yet).
    """
    platform = jax.default_backend() if platform is None else str(platform)
    sparse = sparse_of(sparse, cdf_threshold, "memory.estimate")
    if not isinstance(frames, int | np.integer) or frames < 1:
        raise ValueError(f"frames: expected a positive int, got {frames!r}")
    if not isinstance(devices, int | np.integer) or devices < 1:
        raise ValueError(f"devices: expected a positive int, got {devices!r}")
    height, width = (int(v) for v in image_hw)
    name = _model_name(model_config)
    itemsize = _itemsize(dtype, model_config)
    per_device = math.ceil(frames / devices)
    # the kernels' heads-major K/V copies are in the dot dtype: float32 for 16-bit inputs on XLA CPU
    attention = sequence_parallel_bytes(model_config, frames, (height, width), _work_itemsize(itemsize, platform),
                                        int(devices), sequence_parallel)
    activations = ACTIVATIONS.get(name, _generic_activations)(
        model_config, per_device, height, width, itemsize, attention, platform=platform, sparse=sparse,
        sequence_frames=int(frames))
    if platform == "cpu":
        activations += _stacked_half_bytes(name, _with_dtype(model_config, dtype))
    cameras = per_device * (12 + 9) * 4
    return MemoryEstimate(
        parameters=_parameter_bytes(name, _with_dtype(model_config, dtype), tracking),
        inputs=per_device * height * width * 3 * 4,
        outputs=per_device * height * width * _FIELD_CHANNELS * 4 + cameras,
        activations=int(activations),
        devices=int(devices),
        sequence_parallel=sequence_parallel if devices > 1 else None,
    )


def available_bytes() -> tuple[int, str]:
    """(bytes available to one run, where the number comes from)."""
    override = os.environ.get(LIMIT_VARIABLE)
    if override:
        try:
            return int(float(override)), LIMIT_VARIABLE
        except ValueError:
            raise ValueError(f"{LIMIT_VARIABLE}: expected a number of bytes, got {override!r}") from None
    import jax

    device = jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)), f"{device.platform} bytes_limit"
    host = host_available_bytes()
    return (1 << 62, "unknown (no /proc/meminfo)") if host is None else (host, "MemAvailable")


def _gib(value: int) -> str:
    return f"{value / 2**30:.2f} GiB"


def check(model_config: Any, frames: int, image_hw: tuple[int, int], sparse: Any = None,
          dtype: str | None = None, *, tracking: bool = False, devices: int = 1,
          sequence_parallel: str = "auto", cdf_threshold: float | None = None) -> MemoryEstimate:
    """The estimate, or `MemoryLimitError` when it exceeds SAFETY x the available memory, naming what fits.
    `sparse` as in `estimate` (the run's `SparseConfig`, None for dense).

    With `devices` > 1 the estimate is per device; `sequence_parallel` "auto" takes "allgather" when it
    fits, else "ring" (the returned estimate's `sequence_parallel` says which).
    """
    if sequence_parallel not in SEQUENCE_PARALLEL + ("auto",):
        raise ValueError(f"sequence_parallel: expected one of {SEQUENCE_PARALLEL + ('auto',)}, got "
                         f"{sequence_parallel!r}")
    variants = SEQUENCE_PARALLEL if sequence_parallel == "auto" else (sequence_parallel,)
    sparse = sparse_of(sparse, cdf_threshold, "memory.check")

    def needs(count: int = frames, variant: str = variants[-1], on: int = devices, compute: str | None = dtype):
        return estimate(model_config, count, image_hw, sparse, compute, devices=on, tracking=tracking,
                        sequence_parallel=variant)

    available, source = available_bytes()
    budget = int(SAFETY * available)
    for variant in variants if devices > 1 else variants[:1]:
        needed = needs(variant=variant)
        if needed.total <= budget:
            return needed
    fits = [f for f in range(devices, frames, devices) if needs(f).total <= budget] if frames <= 4096 else []
    size = f"{image_hw[1]}x{image_hw[0]}"
    advice = [f"at most {max(fits)} frames of {size}" + (f" on {devices} devices" if devices > 1 else "") if fits
              else "not even 1 frame of this size" if devices == 1 else f"not even {devices} frames of this size"]
    more = next((m for m in (2**i for i in range(1, 11))
                 if m > devices and needs(variant="ring", on=m).total <= budget), None)
    if more is not None:
        advice.append(f"--devices {more} or more (frames split over {more} devices, ring attention)")
    from jaxsparse.layers import compute_dtype

    current = np.dtype(compute_dtype(dtype or getattr(model_config, "dtype", "float32"))).name
    if current != "bfloat16":
        half = needs(compute="bfloat16").total
        advice.append(f"dtype bfloat16 needs {_gib(half)}" + (" and fits" if half <= budget else ", still too much"))
    where = f" per device on {devices} devices ({needed.sequence_parallel} attention)" if devices > 1 else ""
    raise MemoryLimitError(
        f"memory: {frames} frames of {size} need about {_gib(needed.total)}{where} (parameters "
        f"{_gib(needed.parameters)}, activations {_gib(needed.activations)}, inputs and outputs "
        f"{_gib(needed.inputs + needed.outputs)}), more than {SAFETY:g} x the {_gib(available)} available "
        f"({source}); what would fit: {'; '.join(advice)}; sparsity does not lower the peak (attention memory "
        f"is bounded in every backend; a sparse layer adds its block mask). Set {LIMIT_VARIABLE} (bytes) to override "
        "the limit."
    )
