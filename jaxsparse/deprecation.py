"""Deprecation warnings of the older spellings kept for one release: each said once per process."""

from __future__ import annotations

import warnings

_SAID: set[str] = set()


def warn_once(message: str, stacklevel: int = 3) -> None:
    """A `DeprecationWarning` with `message`, the first time only (`stacklevel` as `warnings.warn`'s, counted
    from the caller of `warn_once`)."""
    if message not in _SAID:
        _SAID.add(message)
        warnings.warn(message, DeprecationWarning, stacklevel=stacklevel + 1)


def reset() -> None:
    """Forget what was said (tests)."""
    _SAID.clear()
