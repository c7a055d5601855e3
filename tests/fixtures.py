"""Locating the golden fixtures in `../shared/fixtures` (or `$JAXSPARSE_FIXTURES`).

Tests read fixtures by their layout; a missing fixture skips the test with a reason, except under
`CI=true`, where it fails.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from jaxsparse.convert.core import TensorSource

REPO_ROOT = Path(__file__).resolve().parents[1]


def fixtures_root() -> Path:
    env = os.environ.get("JAXSPARSE_FIXTURES")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "fixtures"


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() == "true"


def require(relpath: str) -> Path:
    """Path of a fixture file or folder; skip (fail under CI=true) when it is absent."""
    path = fixtures_root() / relpath
    if not path.exists():
        message = f"fixture {relpath!r} not found under {fixtures_root()} (set JAXSPARSE_FIXTURES)"
        if in_ci():
            pytest.fail(message)
        pytest.skip(message)
    return path


def fixture_sets(model: str) -> list[Path]:
    """Every fixture set of a model: subfolders of `<root>/<model>` holding model.safetensors + io.npz."""
    base = fixtures_root() / model
    return sorted(p for p in base.glob("*") if (p / "model.safetensors").exists() and (p / "io.npz").exists())


MISSING = "missing"


def fixture_params(model: str) -> list:
    """pytest params, one per fixture set of `model` (id = set name); with none present, one
    `MISSING` param that `resolve_set` turns into a skip (a failure under CI=true)."""
    sets = fixture_sets(model)
    if not sets:
        return [pytest.param(f"{model}/{MISSING}", id=MISSING)]
    return [pytest.param(p, id=p.name) for p in sets]


def resolve_set(param) -> Path:
    if isinstance(param, str):
        require(param)  # skips or fails
    return Path(param)


class ManifestSource(TensorSource):
    """A checkpoint made of a manifest's key names and shapes (zero-stride arrays: no memory), for
    name/shape checks of a full-size model through the converter (`convert_source(dry_run=True)`)."""

    def __init__(self, shapes: dict[str, tuple[int, ...]], name: str = "manifest"):
        self.path = Path(name)
        self._shapes = dict(shapes)

    @classmethod
    def from_manifest(cls, manifest: dict, name: str = "manifest") -> ManifestSource:
        """From a fixture manifest (`{"keys": [{"key", "shape", ...}, ...]}`)."""
        return cls({e["key"]: tuple(e["shape"]) for e in manifest["keys"]}, name)

    def keys(self) -> list[str]:
        return list(self._shapes)

    def get(self, key: str) -> np.ndarray:
        return np.broadcast_to(np.zeros((), np.float32), self._shapes[key])
