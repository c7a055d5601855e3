"""Peak memory of one forward, estimated from the config before anything is compiled.

`estimate(model_config, frames, image_hw, sparsity, dtype)` adds up what XLA's compiled memory analysis
reports for the compiled forward of `jaxsparse.api` (arguments + outputs + temporaries):

- parameters: exact, from the abstract model (no memory allocated); parameters the run does not read
  (VGGT's track head without query points) are pruned by jit and not counted;
- inputs and outputs: exact sizes of the images and the `Reconstruction` fields;
- activations: the live set at the peak, per model from its shapes. For VGGT on CPU the peak lies
  in the DPT heads, at full resolution for one chunk of frames, while the aggregator layers the heads
  read are kept; global attention is memory-bounded in every backend (dense kernels chunk their
  logits; the sparse backends hold one query block's keys at a time), so sparsity changes little.

`devices` gives the per-device peak of a run over a mesh (`jaxsparse.sharding`): parameters are
replicated, the frame-wise parts split over the devices, and the sequence-parallel global attention adds
the all-gathered K/V ("allgather", O(T)) or the K/V shards in flight ("ring", O(T / devices)).

`check(...)` refuses a run whose estimate exceeds 0.9x the available memory (CPU: MemAvailable of
/proc/meminfo; GPU: the device's `bytes_limit`; `JAXSPARSE_MEMORY_LIMIT` in bytes overrides), naming
what would fit: Linux kills an over-committed process without an exception, so this comes first.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from typing import Any

import numpy as np
from flax import nnx

from jaxsparse import models

SAFETY = 0.9  # fraction of the available memory a run may use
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


def _vggt_activations(cfg: Any, frames: int, height: int, width: int, itemsize: int, attention: int = 0) -> int:
    """Live bytes at the peak of VGGT's forward (calibrated on XLA CPU, see tests/test_memory.py);
    `attention`: what a sequence-parallel global attention adds to a block's working set."""
    p = cfg.patch_size
    grid = (height // p) * (width // p)
    tokens = frames * (cfg.num_special + grid)
    kept = len(cfg.kept_layers()) * tokens * 2 * cfg.embed_dim * itemsize  # what the heads read
    block = 12 * tokens * cfg.embed_dim * itemsize  # one block's working set (qkv, MLP hidden, residual)
    chunk = min(frames, cfg.frames_chunk_size)
    heads = 0
    for head in (cfg.depth_head, cfg.point_head):
        if head is None:
            continue
        head_bytes = 4  # the heads run in float32 (head_dtype)
        full = chunk * height * width * (head.features // 2 + 32 + head.output_dim) * head_bytes
        fused = chunk * (8 * height // p) * (8 * width // p) * head.features * head_bytes  # at 8x the patch grid
        heads = max(heads, full + fused)  # the heads run one after the other
    # (the geometry of the fields runs after the heads' buffers are freed; the fields are the outputs)
    return kept + max(block + attention, heads) + CPU_ATTENTION_BUDGET


def _generic_activations(cfg: Any, frames: int, height: int, width: int, itemsize: int, attention: int = 0) -> int:
    """Transformer over all tokens: a block's working set plus full-resolution fields."""
    p = cfg.patch_size
    tokens = frames * (1 + (height // p) * (width // p))
    return 12 * tokens * _width(cfg) * itemsize + attention + frames * height * width * _FIELD_CHANNELS * 4


def _width(cfg: Any) -> int:
    return getattr(cfg, "embed_dim", getattr(cfg, "dim", 1024))


ACTIVATIONS = {"vggt": _vggt_activations}  # model name -> activation bytes; others use the generic rule
SEQUENCE_PARALLEL = ("allgather", "ring")


def sequence_parallel_bytes(model_config: Any, frames: int, image_hw: tuple[int, int], itemsize: int, devices: int,
                            variant: str) -> int:
    """Bytes a sequence-parallel global attention adds per device to one block's working set.

    allgather: the all-gathered K and V of every frame and their special/patch split (4 x T x C);
    ring: the K/V shard being used, the one arriving, their heads-major copies and the float32
    accumulator of the local queries (about 7 x T/devices x C). Mask prediction adds O(blocks x C).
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


def estimate(model_config: Any, frames: int, image_hw: tuple[int, int], sparsity: float | None = None,
             dtype: str | None = None, *, devices: int = 1, tracking: bool = False,
             sequence_parallel: str = "allgather") -> MemoryEstimate:
    """Estimated peak bytes per device of one forward of `frames` images of `image_hw` (preprocessed size).

    sparsity: rho of the run (None: CDF rule or dense); it does not change the CPU peak of the
    backends today, and is part of the signature for backends whose peak depends on it.
    dtype: compute dtype (None: the config's). devices: frames split over that many devices
    (parameters replicated), global attention by `sequence_parallel` ("allgather" | "ring").
    """
    del sparsity  # every backend bounds its attention memory (module docstring)
    if not isinstance(frames, int | np.integer) or frames < 1:
        raise ValueError(f"frames: expected a positive int, got {frames!r}")
    if not isinstance(devices, int | np.integer) or devices < 1:
        raise ValueError(f"devices: expected a positive int, got {devices!r}")
    height, width = (int(v) for v in image_hw)
    name = _model_name(model_config)
    itemsize = _itemsize(dtype, model_config)
    per_device = math.ceil(frames / devices)
    attention = sequence_parallel_bytes(model_config, frames, (height, width), itemsize, int(devices),
                                        sequence_parallel)
    activations = ACTIVATIONS.get(name, _generic_activations)(model_config, per_device, height, width, itemsize,
                                                              attention)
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
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "MemAvailable"
    except OSError:
        pass
    return 1 << 62, "unknown (no /proc/meminfo)"


def _gib(value: int) -> str:
    return f"{value / 2**30:.2f} GiB"


def check(model_config: Any, frames: int, image_hw: tuple[int, int], sparsity: float | None = None,
          dtype: str | None = None, *, tracking: bool = False, devices: int = 1,
          sequence_parallel: str = "auto") -> MemoryEstimate:
    """The estimate, or `MemoryLimitError` when it exceeds SAFETY x the available memory, naming what fits.

    With `devices` > 1 the estimate is per device; `sequence_parallel` "auto" takes "allgather" when it
    fits, else "ring" (the returned estimate's `sequence_parallel` says which).
    """
    if sequence_parallel not in SEQUENCE_PARALLEL + ("auto",):
        raise ValueError(f"sequence_parallel: expected one of {SEQUENCE_PARALLEL + ('auto',)}, got "
                         f"{sequence_parallel!r}")
    variants = SEQUENCE_PARALLEL if sequence_parallel == "auto" else (sequence_parallel,)

    def needs(count: int = frames, variant: str = variants[-1], on: int = devices, compute: str | None = dtype):
        return estimate(model_config, count, image_hw, sparsity, compute, devices=on, tracking=tracking,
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
        f"is bounded in every backend). Set {LIMIT_VARIABLE} (bytes) to override the limit."
    )
