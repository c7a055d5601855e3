"""What every benchmark reads from XLA and the machine: a compiled program's peak bytes, the free memory."""

from __future__ import annotations

from typing import Any

import jax

from jaxsparse.memory import host_available_bytes


def peak_bytes(compiled_or_analysis: Any) -> int | None:
    """Arguments + outputs + temporaries of XLA's memory analysis, of a compiled program or of the analysis
    itself (None where the platform gives none)."""
    analysis = getattr(compiled_or_analysis, "memory_analysis", lambda: compiled_or_analysis)()
    if analysis is None:
        return None
    return int(analysis.temp_size_in_bytes + analysis.argument_size_in_bytes + analysis.output_size_in_bytes)


def available_memory_bytes() -> int | None:
    """Free memory of the default device: bytes_limit - in use on an accelerator, MemAvailable on a CPU host
    (`jaxsparse.memory.host_available_bytes`); None where unknown."""
    device = jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        if "bytes_limit" in stats:
            return stats["bytes_limit"] - stats.get("bytes_in_use", 0)
        return None
    return host_available_bytes()
