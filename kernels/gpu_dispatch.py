"""The GPU kernels `auto` runs, and the fallback when one of them does not work on this jax and GPU.

Block-sparse attention on a GPU tries, in order: the Mosaic GPU kernel (`mosaic_gpu`, on Hopper,
sm_90, for bfloat16/float16 and the block sizes it takes), the Triton kernel (`pallas`, while jax
ships Pallas' Triton backend), and finally `gather`, the XLA block-sparse path that XLA compiles
for any GPU. Dense attention tries cuDNN's flash attention (`jax.nn.dot_product_attention(
implementation="cudnn")`) before XLA (`kernels.dense`).

A Pallas kernel, or cuDNN, may fail to lower or compile for a jax / driver / GPU combination that
was never tried. Inside a large jitted forward such a failure surfaces at the forward's compile,
where no kernel can be swapped any more, and a user's run fails. So the choice is made where it can
be caught: the first time `auto` resolves to a kernel for a configuration (platform, compute
capability, dtype, head_dim, block sizes, sinks), a probe lowers, compiles and runs that kernel on
tiny inputs of the same configuration (a few blocks with a partial query and key block, empty and
full rows, sinks with a partial tile) and checks its output against a float64 NumPy reference. A
kernel whose probe raises or disagrees is skipped for the rest of the process, with one
`KernelFallbackWarning` per configuration naming each error and what runs instead. Explicit
backends (`backend="pallas"`, `"mosaic_gpu"`) never probe and never fall back: their errors surface.

Why a probe rather than catching the failed compile of the whole forward and compiling it again:
the probe blames only the kernel (a forward's compile can also fail from memory or an unrelated
op, which a retry would misattribute), it serves every caller (`reconstruct`, `run_model`, the
benchmarks, a user's own `jax.jit` of a model) and the memory estimate, which is computed before
the forward compiles, and it costs one tiny compile per configuration and process instead of a
second compile of the whole model (minutes for VGGT-1B). What it cannot see: a failure that only
large shapes trigger (e.g. a launch-grid limit); that still fails at the forward's compile.
"""

from __future__ import annotations

import dataclasses
import threading
import warnings
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxsparse.kernels import pallas_gpu, pallas_mosaic_gpu
from jaxsparse.kernels.mask import BlockMask

SPARSE_KERNELS = {"mosaic_gpu": "the Mosaic GPU kernel", "pallas": "the Triton kernel"}
KERNEL_NAMES = {**SPARSE_KERNELS, "cudnn": "cuDNN's flash attention"}
PALLAS_DTYPES = (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16), jnp.dtype(jnp.float32))
MIN_TRITON_BLOCK = 16
# max abs error a probe tolerates against the float64 reference, on unit-scale inputs
PROBE_TOLERANCE = {2: 6e-2, 4: 1e-3}


class KernelFallbackWarning(RuntimeWarning):
    """A GPU kernel failed its probe on this jax and GPU; another path runs instead (once per configuration)."""


@dataclasses.dataclass(frozen=True)
class KernelConfig:
    """What a probe stands for: the static configuration of a kernel (its shapes otherwise); block sizes 0 and
    no sinks for dense attention."""

    platform: str
    compute_capability: str | None
    dtype: str
    head_dim: int
    block_q: int = 0
    block_k: int = 0
    sinks: bool = False

    def describe(self) -> str:
        blocks = (f", blocks {self.block_q}x{self.block_k}, {'with' if self.sinks else 'without'} sinks"
                  if self.block_q else "")
        device = f"compute capability {self.compute_capability}" if self.compute_capability else self.platform
        return f"{self.dtype}, head_dim {self.head_dim}{blocks}, on {device}, jax {jax.__version__}"


_LOCK = threading.RLock()
_PROBES: dict[tuple[str, KernelConfig], str | None] = {}  # (kernel, config) -> error text, None: it works
_CHOICES: dict[tuple[str, KernelConfig], dict] = {}  # (what, config) -> the decision record


def current_platform() -> str:
    """The platform the kernels run on (`jax.default_backend()`; tests patch it to play a GPU)."""
    return jax.default_backend()


def compute_capability() -> str | None:
    """The compute capability of the first device ("9.0" on an H100), None off a CUDA GPU."""
    device = jax.devices()[0]
    return getattr(device, "compute_capability", None) if device.platform == "gpu" else None


def is_hopper(capability: str | None) -> bool:
    """sm_90: where wgmma exists (Blackwell's tensor cores take tcgen05 instead, which this kernel does not use)."""
    return capability is not None and capability.split(".")[0] == "9"


def sparse_candidates(config: KernelConfig) -> list[str]:
    """The GPU kernels that take this configuration, in the order `auto` tries them."""
    names = []
    if is_hopper(config.compute_capability) and pallas_mosaic_gpu.unsupported_reason(
            config.dtype, config.head_dim, config.block_q, config.block_k) is None:
        names.append("mosaic_gpu")
    if pallas_gpu.TRITON_AVAILABLE and jnp.dtype(config.dtype) in PALLAS_DTYPES and all(
            size >= MIN_TRITON_BLOCK and not size & (size - 1) for size in (config.block_q, config.block_k)):
        names.append("pallas")
    return names


def choose_sparse_backend(config: KernelConfig, probe: bool) -> str:
    """The first candidate whose probe passes (with `probe`; else the first candidate), or "gather"."""
    candidates = sparse_candidates(config)
    if not probe:
        return candidates[0] if candidates else "gather"
    return _choose("block-sparse attention", config, candidates + ["gather"], _probe_sparse)


def cudnn_works(config: KernelConfig) -> bool:
    """Whether cuDNN's flash attention passed its probe for this configuration (probed once per process)."""
    return _choose("dense attention", config, ["cudnn", "xla"], _probe_cudnn) == "cudnn"


def decisions() -> list[dict]:
    """Every choice made in this process: what, configuration, candidates' errors, the path chosen."""
    with _LOCK:
        return [dict(record) for record in _CHOICES.values()]


def reset() -> None:
    """Forget every probe and choice (tests)."""
    with _LOCK:
        _PROBES.clear()
        _CHOICES.clear()


def _choose(what: str, config: KernelConfig, chain: list[str], probe: Callable[[str, KernelConfig], None]) -> str:
    with _LOCK:
        record = _CHOICES.get((what, config))
        if record is not None:
            return record["chosen"]
        failures = {}
        for name in chain[:-1]:
            if (name, config) not in _PROBES:
                _PROBES[(name, config)] = _run_probe(probe, name, config)
            if _PROBES[(name, config)] is None:
                chosen = name
                break
            failures[name] = _PROBES[(name, config)]
        else:
            chosen = chain[-1]
        record = {"what": what, **dataclasses.asdict(config), "chosen": chosen, "failures": failures}
        _CHOICES[(what, config)] = record
    if failures:
        errors = "; ".join(f"{KERNEL_NAMES[name]} ({name!r}) failed: {error}" for name, error in failures.items())
        warnings.warn(f"jaxsparse: {what} for {config.describe()}: {errors}; falling back to {chosen!r} for this "
                      f"configuration for the rest of the process (an explicit backend raises instead)",
                      KernelFallbackWarning, stacklevel=4)
    return chosen


def _run_probe(probe: Callable[[str, KernelConfig], None], name: str, config: KernelConfig) -> str | None:
    try:
        probe(name, config)  # NumPy inputs, its own lowering: it runs as well while a forward is being traced
    except Exception as error:  # any failure to lower, compile or run means: not this kernel here
        return error_summary(error)
    return None


def error_summary(error: BaseException, limit: int = 400) -> str:
    """`Type: first line`, and the last line where a long message (a traceback inside it) ends elsewhere."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()] or [""]
    text = f"{type(error).__name__}: {lines[0]}" + (f" ... {lines[-1]}" if len(lines) > 1 else "")
    return text[:limit]


# --- the probes ------------------------------------------------------------------------------------


def _probe_rows(block_q: int, block_k: int) -> tuple[int, int, np.ndarray]:
    """q_len, k_len (each ending in a partial block) and a [1, 2, 2, 3] block map: empty, one, the partial
    block alone, and every block (the last one partial)."""
    selected = np.zeros((1, 2, 2, 3), bool)
    selected[0, 0, 1, 2] = True
    selected[0, 1, 0, [0, 2]] = True
    selected[0, 1, 1, :] = True
    return 2 * block_q - 7, 3 * block_k - 5, selected


def _reference(q, k, v, selected, block_q, block_k, sink_k, sink_v) -> np.ndarray:
    """float64 masked attention of the probe (a row seeing no key outputs 0)."""
    q, k, v = (np.asarray(x, np.float64) for x in (q, k, v))
    scale = 1 / np.sqrt(q.shape[-1])
    logits = np.einsum("bqhd,bkhd->bhqk", q, k) * scale
    rows, cols = np.arange(q.shape[1]) // block_q, np.arange(k.shape[1]) // block_k
    visible = selected[:, :, rows][:, :, :, cols]
    logits = np.where(visible, logits, -np.inf)
    values = v
    if sink_k is not None:
        sink_k, sink_v = np.asarray(sink_k, np.float64), np.asarray(sink_v, np.float64)
        logits = np.concatenate([np.einsum("bqhd,bkhd->bhqk", q, sink_k) * scale, logits], axis=-1)
        values = np.concatenate([sink_v, v], axis=1)
    top = np.max(logits, axis=-1, keepdims=True)
    weights = np.exp(logits - np.where(np.isfinite(top), top, 0))
    denom = weights.sum(-1, keepdims=True)
    out = np.einsum("bhqk,bkhd->bqhd", weights / np.where(denom == 0, 1, denom), values)
    return out


def _inputs(config: KernelConfig, *lengths: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    dtype = jnp.dtype(config.dtype)
    return [rng.standard_normal((1, n, 2, config.head_dim)).astype(np.float32).astype(dtype) for n in lengths]


def _check(out, reference, config: KernelConfig) -> None:
    error = float(np.max(np.abs(np.asarray(out, np.float64) - reference)))
    tolerance = PROBE_TOLERANCE[jnp.dtype(config.dtype).itemsize]
    if not error <= tolerance:
        raise RuntimeError(f"wrong results: max abs error {error:.3g} against the reference (tolerance {tolerance:g})")


def _run(compiled, *args) -> np.ndarray:
    """Run a compiled probe; eagerly also inside a trace (an interpreter's callbacks run jax ops of their own)."""
    with jax.ensure_compile_time_eval():
        return np.asarray(compiled(*args))


def sparse_kernel(name: str) -> Callable:
    """kernel(q, k, v, mask, sink_k, sink_v) compiled for the device, of a GPU backend name."""
    if name == "mosaic_gpu":
        return pallas_mosaic_gpu.mosaic_gpu_attention
    if name == "pallas":
        return pallas_gpu.pallas_attention
    raise ValueError(f"sparse_kernel: expected one of {tuple(SPARSE_KERNELS)}, got {name!r}")


def _probe_sparse(name: str, config: KernelConfig) -> None:
    q_len, k_len, selected = _probe_rows(config.block_q, config.block_k)
    sink_len = 2 * max(config.block_k, 128) + 3  # whole sink tiles and a partial one in either kernel
    q, k, v, sink_k, sink_v = _inputs(config, q_len, k_len, k_len, sink_len, sink_len)
    if not config.sinks:
        sink_k = sink_v = None
    counts = selected.sum(-1).astype(np.int32)
    order = np.argsort(~selected, axis=-1, kind="stable").astype(np.int32)  # selected blocks first, ascending
    last = np.take_along_axis(order, np.maximum(counts - 1, 0)[..., None], axis=-1)
    indices = np.where(np.arange(selected.shape[-1]) < counts[..., None], order, last).astype(np.int32)
    mask = BlockMask(selected=selected, indices=indices, counts=counts, pooled_prob=None, block_q=config.block_q,
                     block_k=config.block_k, q_len=q_len, k_len=k_len)
    kernel = sparse_kernel(name)
    compiled = jax.jit(kernel).lower(q, k, v, mask, sink_k, sink_v).compile()
    out = _run(compiled, q, k, v, mask, sink_k, sink_v)
    _check(out, _reference(q, k, v, selected, config.block_q, config.block_k, sink_k, sink_v), config)


def _probe_cudnn(name: str, config: KernelConfig) -> None:
    del name
    q, k, v = _inputs(config, 40, 100, 100)  # lengths that are not multiples of 64, q shorter than k

    def attend(q, k, v):
        return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")

    out = _run(jax.jit(attend).lower(q, k, v).compile(), q, k, v)
    _check(out, _reference(q, k, v, np.ones((1, 2, 1, 1), bool), 40, 100, None, None), config)
