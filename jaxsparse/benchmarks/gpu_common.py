"""What the steps of the GPU check (`jaxsparse.benchmarks.gpu`) share: sizes, the JSON records, timing, inputs
and the kernels as the check runs them (compiled on a GPU, in their interpreters elsewhere)."""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

KERNELS = ("mosaic_gpu", "pallas")
MODEL_CONFIGS = {"dense": (0.0,), "sparse": (0.75, 0.9)}
TOLERANCE = {"float32": 2e-5, "bfloat16": 2e-2}  # max abs error vs masked (bf16: the output's rounding)


@dataclasses.dataclass(frozen=True)
class Sizes:
    check_frames: int  # correctness: frames x (special + check_patch) tokens
    check_patch: int
    frames: int  # kernel and sweep: frames x (special + patch) tokens
    patch: int
    special: int
    heads: int
    head_dim: int
    kernel_sparsity: tuple[float, ...]
    sweep_sparsity: float
    repeats: int
    model_preset: str
    model_frames: int
    image_size: int
    model_repeats: int
    check_cases: tuple[tuple[str, float, str | None], ...]  # (input dtype, rho, compute dtype)
    sweep_variants: tuple[tuple[int, int | None, int | None], ...]  # Triton: (blocks_per_step, warps, stages)
    sweep_stages: tuple[int, ...]  # Mosaic GPU: K/V ring slots


CHECK_CASES = tuple((dtype, rho, None) for dtype in ("bfloat16", "float32") for rho in (0.5, 0.9)) + (
    ("float32", 0.9, "bfloat16"),  # f32 inputs, bf16 compute on request (Triton)
)
# None = the kernel's launch table. The table's choice at each tile size first, then launch
# neighbours of the default tile (two blocks per step), then those of the other tiles.
SWEEP_VARIANTS = ((2, None, None), (1, None, None), (4, None, None)) + tuple(
    (blocks, warps, stages) for blocks in (2, 1, 4) for warps in (4, 8) for stages in (2, 3, 4)
)
FULL = Sizes(check_frames=8, check_patch=1036, frames=100, patch=37 * 37, special=5, heads=16, head_dim=64,
             kernel_sparsity=(0.0, 0.5, 0.75, 0.9), sweep_sparsity=0.75, repeats=5, model_preset="vggt-1b",
             model_frames=100, image_size=518, model_repeats=1, check_cases=CHECK_CASES,
             sweep_variants=SWEEP_VARIANTS, sweep_stages=(4, 2, 3, 6))
# A dry run: every code path once, few compiles (each interpreter compile costs seconds).
TINY = Sizes(check_frames=2, check_patch=100, frames=2, patch=100, special=5, heads=2, head_dim=64,
             kernel_sparsity=(0.5,), sweep_sparsity=0.5, repeats=1, model_preset="small",
             model_frames=2, image_size=28, model_repeats=1,
             check_cases=(("bfloat16", 0.5, None), ("float32", 0.9, "bfloat16")), sweep_variants=((1, 4, 2),),
             sweep_stages=(2,))


class StepRecords:
    """The JSON file of one step, rewritten atomically after every record."""

    def __init__(self, out: Path, name: str, sizes: Sizes, tiny: bool):
        self.path = out / f"{name}.json"
        self.start = time.perf_counter()
        self.payload: dict[str, Any] = {"step": name, "tiny": tiny, "finished": False, "seconds": 0.0,
                                        "device": device_kind(), "jax": jax.__version__,
                                        "sizes": dataclasses.asdict(sizes), "records": []}
        self.write()

    def add(self, record: dict[str, Any]) -> None:
        self.payload["records"].append(record)
        print(json.dumps(record, default=str), file=sys.stderr, flush=True)
        self.write()

    def finish(self, **fields: Any) -> None:
        self.payload.update(fields, finished=True)
        self.write()

    def write(self) -> None:
        from jaxsparse.atomic import atomic_file

        self.payload["seconds"] = time.perf_counter() - self.start
        with atomic_file(self.path) as handle:
            handle.write(json.dumps(self.payload, indent=1, default=str).encode())


def device_kind() -> str:
    return jax.devices()[0].device_kind


def on_gpu() -> bool:
    return jax.default_backend() == "gpu"


def time_calls(fn: Callable, args: Sequence, repeats: int, warmup: int = 1) -> list[float]:
    """Wall seconds of `repeats` calls `fn(*args)` (each waited for), after `warmup` untimed ones."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return times


def compile_timed(fn: Callable, *args) -> tuple[Any, float]:
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - start


def error_text(error: BaseException) -> str:
    from jaxsparse.kernels.gpu_dispatch import error_summary

    return error_summary(error, limit=800)


def sparse_kernel(name: str) -> tuple[Callable | None, str | None]:
    """(kernel(q, k, v, mask, sink_k, sink_v, **variant), None), or (None, why it cannot run here). Off a GPU
    the kernels run in their interpreters."""
    from jaxsparse.kernels import gpu_dispatch, pallas_attention, pallas_gpu
    from jaxsparse.kernels.pallas_mosaic_gpu import MOSAIC_GPU_AVAILABLE, mosaic_gpu_attention

    if name == "pallas":
        if not pallas_gpu.TRITON_AVAILABLE:
            return None, f"jax {jax.__version__} ships no Pallas Triton backend"
        return functools.partial(pallas_attention, interpret=not on_gpu()), None
    if name != "mosaic_gpu":
        raise ValueError(f"gpu check: --kernel must be one of {KERNELS}, got {name!r}")
    if not MOSAIC_GPU_AVAILABLE:
        return None, f"jax {jax.__version__} ships no Pallas Mosaic GPU backend"
    if on_gpu():
        capability = gpu_dispatch.compute_capability()
        if not gpu_dispatch.is_hopper(capability):
            return None, f"the Mosaic GPU kernel needs sm_90 (wgmma); this GPU is compute capability {capability}"
        return mosaic_gpu_attention, None
    if tuple(int(p) for p in jax.__version__.split(".")[:2]) < (0, 12):
        return None, f"off a GPU the Mosaic GPU kernel runs in the interpreter of jax >= 0.12, not {jax.__version__}"
    return functools.partial(mosaic_gpu_attention, interpret=True), None


def global_inputs(frames: int, patch: int, sizes: Sizes, dtype, seed: int):
    """q, k, v as (special `[1, F*S, H, D]`, patch `[1, F*P, H, D]`) pairs, drawn in one compiled call."""
    tail = (sizes.heads, sizes.head_dim)
    sizes_per_part = (frames * sizes.special, frames * patch)

    @jax.jit
    def draw(key):  # one normal draw, cut into the six arrays (one RNG op compiles fast)
        flat = jax.random.normal(key, (3 * sum(sizes_per_part),) + tail, jnp.float32).astype(dtype)
        parts, start = [], 0
        for _ in range(3):
            pair = []
            for n in sizes_per_part:
                pair.append(flat[start:start + n][None])
                start += n
            parts.append(tuple(pair))
        return tuple(parts)

    return draw(jax.random.key(seed, impl="rbg"))  # rbg: XLA RngBitGenerator, compiles fast


def ratio_rule(rho: float):
    from jaxsparse.kernels.mask import SelectionRule

    return SelectionRule.of(rho, None)


def memory_stat(name: str) -> int | None:
    return (jax.devices()[0].memory_stats() or {}).get(name)


def over_budget(records: StepRecords, args) -> bool:
    return args.budget is not None and time.perf_counter() - records.start > args.budget
