"""Compute dtypes: the CPU's bfloat16 units and the rule behind `dtype="auto"`.

`auto` is bfloat16 on GPU and TPU. On a CPU it is bfloat16 only where bfloat16 was measured faster than
float32, end to end, with this project's HLO: a CPU with AMX-BF16 running jax 0.10.x. Everywhere else it is
float32. The measurement (a 2-core Sapphire Rapids cloud CPU with AMX-BF16 and AVX512-BF16,
2 threads; jit'd `x @ w`, 2088 x 1024 x 4096):

| dot form                                  | jax 0.10.2 | jax 0.12.1 |
|-------------------------------------------|-----------:|-----------:|
| float32 x float32                         |        227 |        229 |
| bf16 x bf16 -> bf16                       |        214 |        214 |
| bf16 x bf16 -> float32 (what we emit)     |        762 |        222 |

and VGGT-1B at 8 x 224^2 in bfloat16 with float32-accumulating linears took 16.2 s against 26.1 s for the
bf16 -> bf16 form (float32: 28.5 s). In jax 0.12.1 no dot form reached the AMX units, so bfloat16 there runs
at float32 speed with bfloat16 rounding: float32 is the better default. CPUs with AVX512-BF16 but no AMX, and
Arm CPUs with BF16, were not measured: float32 until they are (`jaxsparse bench matmul` shows whether a
machine's bf16 dots are fast; `tools/bf16_matmul_repro.py` tries XLA flag sets).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from jaxsparse.kernels.common import cpu_bf16_features

ACCELERATED_PLATFORMS = ("gpu", "cuda", "rocm", "tpu")
FAST_CPU_BF16_UNIT = "amx_bf16"  # the unit the fast path was measured with
FAST_CPU_BF16_JAX = ((0, 10),)  # (major, minor) of the jax releases where bf16 x bf16 -> f32 dots ran on it


@functools.cache
def cpu_model_name() -> str:
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def jax_release(version: str | None = None) -> tuple[int, int]:
    """(major, minor) of a jax version string (default: the installed jax)."""
    parts = (version or jax.__version__).split(".")
    return int(parts[0]), int(parts[1])


def auto_dtype(platform: str | None = None, cpu_features: frozenset[str] | None = None,
               jax_version: str | None = None) -> Any:
    """The dtype `dtype="auto"` means (module docstring): bfloat16 on GPU/TPU; on CPU bfloat16 only with
    AMX-BF16 under jax 0.10.x, else float32. Arguments default to this machine (backend, /proc/cpuinfo, jax)."""
    platform = jax.default_backend() if platform is None else platform
    if platform in ACCELERATED_PLATFORMS:
        return jnp.dtype(jnp.bfloat16)
    features = cpu_bf16_features() if cpu_features is None else cpu_features
    if FAST_CPU_BF16_UNIT in features and jax_release(jax_version) in FAST_CPU_BF16_JAX:
        return jnp.dtype(jnp.bfloat16)
    return jnp.dtype(jnp.float32)


def auto_dtype_reason(platform: str | None = None, cpu_features: frozenset[str] | None = None,
                      jax_version: str | None = None) -> str:
    """One line saying why `auto_dtype` chose what it chose (for benchmarks and logs)."""
    platform = jax.default_backend() if platform is None else platform
    if platform in ACCELERATED_PLATFORMS:
        return f"{platform}: bfloat16"
    features = cpu_bf16_features() if cpu_features is None else cpu_features
    release = jax_release(jax_version)
    if FAST_CPU_BF16_UNIT not in features:
        return f"cpu without AMX-BF16 (bf16 units: {sorted(features) or 'none'}): float32"
    if release not in FAST_CPU_BF16_JAX:
        return (f"cpu with AMX-BF16 but jax {release[0]}.{release[1]} (fast bf16 dots measured only with 0.10.x): "
                "float32")
    return f"cpu with AMX-BF16 and jax {release[0]}.{release[1]}: bfloat16"
