"""The sparse-attention golden cases: every case of every mask fixture file under `<fixtures>/sparse`.

A mask fixture file is an `.npz` with `case_names` and per-case keys `case/<name>/...` (layout in
`shared/fixtures/sparse/README.md`). Everything is read from the arrays: q/k/v are `[B, H, T, D]`
there and are handed to jaxsparse as `[B, T, H, D]`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import numpy as np
import pytest

from tests.fixtures import fixtures_root, require

MISSING = "sparse/masks.npz"  # what a skip (a failure under CI=true) names when no file is present


def mask_fixture_files() -> list[Path]:
    files = []
    for path in sorted((fixtures_root() / "sparse").glob("*.npz")):
        with np.load(path) as archive:
            if "case_names" in archive.files:
                files.append(path)
    return files


def case_params() -> list:
    """pytest params `(file, case name)`, one per case; a single MISSING param when there is none."""
    params = []
    for path in mask_fixture_files():
        with np.load(path) as archive:
            names = [str(name) for name in archive["case_names"]]
        params += [pytest.param((str(path), name), id=f"{path.stem}-{name}") for name in names]
    return params or [pytest.param(None, id="missing")]


def _optional(value: np.ndarray) -> float | None:
    value = float(value)
    return None if math.isnan(value) else value


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    arrays: dict[str, np.ndarray]  # every `case/<name>/<key>` array, by key

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    def qkv(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q, k, v as `[B, T, H, D]`."""
        return tuple(np.ascontiguousarray(self[key].transpose(0, 2, 1, 3)) for key in ("q", "k", "v"))

    @property
    def frames(self) -> int:
        return int(self["frames"])

    @property
    def special(self) -> int:
        return int(self["special_per_frame"])

    @property
    def patch(self) -> int:
        return int(self["patch_per_frame"])

    @property
    def rho(self) -> float | None:
        return _optional(self["rho"])

    @property
    def tau(self) -> float | None:
        return _optional(self["tau"])

    @property
    def pooling(self) -> str:
        return str(self["pool_mode"])


@functools.cache
def _load(path: str, name: str) -> Case:
    prefix = f"case/{name}/"
    with np.load(path) as archive:
        arrays = {key[len(prefix):]: archive[key] for key in archive.files if key.startswith(prefix)}
    return Case(name, arrays)


def load_case(param) -> Case:
    """The case of a `case_params()` param; skips (fails under CI=true) when fixtures are absent."""
    if param is None:
        require(MISSING)
        pytest.fail(f"{MISSING} exists but holds no mask fixture cases")  # require found the file
    return _load(*param)
