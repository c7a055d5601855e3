"""What the host can give this process: its available memory, and the safety factor every refusal applies.

A leaf module (no jax, no models), so that input loading can refuse what would not fit before decoding,
and the forward's memory estimate (`jaxsparse.memory`) shares the same numbers.
"""

from __future__ import annotations

SAFETY = 0.9  # fraction of the available memory a run may use


def host_available_bytes() -> int | None:
    """MemAvailable of /proc/meminfo in bytes (what the host can still give a process), None where unknown."""
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None
