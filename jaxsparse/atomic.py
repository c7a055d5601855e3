"""Atomic outputs: a file or folder appears complete at its final path, or not at all.

The one implementation used by the exports, the converter and the CLI, and the generic writer built on
it that they share (`save_npz`). Content is written into a
temporary sibling (same file system) and moved into place with `os.replace`; an error or an
interrupt (KeyboardInterrupt included) removes the temporary and leaves any previous output as it
was. Final files and folders get the permissions of the user's umask (as `open` / `mkdir` would
give), not the private modes of `tempfile`.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _apply_umask(path: Path, directory: bool) -> None:
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


class OutputExistsError(FileExistsError):
    """The output path exists and may not be replaced."""


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[IO[bytes]]:
    """Binary file object whose content replaces `path` only if the block finishes without error."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as stream:
            yield stream
            stream.flush()
            os.fsync(stream.fileno())
        _apply_umask(Path(temp_name), directory=False)
        os.replace(temp_name, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temp_name)
        raise


def check_replaceable(path: str | os.PathLike, overwrite: bool, allowed_entries: Iterable[str] | None,
                      what: str = "output") -> None:
    """Raise `OutputExistsError` unless `path` is absent, an empty folder, or (with `overwrite`) a
    folder holding only `allowed_entries` (None: any entries). Call it before expensive work so a
    run that cannot write its output fails first."""
    path = Path(path)
    if not path.exists():
        return
    if not path.is_dir():
        raise OutputExistsError(f"{what}: {str(path)!r} exists and is not a directory")
    entries = {entry.name for entry in path.iterdir()}
    if not entries:
        return
    if not overwrite:
        raise OutputExistsError(
            f"{what}: {str(path)!r} exists and is not empty (pass overwrite=True, or --overwrite on the command "
            "line, to replace it)"
        )
    if allowed_entries is not None:
        foreign = sorted(entries - set(allowed_entries))
        if foreign:
            raise OutputExistsError(
                f"{what}: {str(path)!r} holds files jaxsparse did not write ({foreign[:5]}); refusing to replace it"
            )


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, overwrite: bool = False,
                     allowed_entries: Iterable[str] | None = None, what: str = "output") -> Iterator[Path]:
    """Temporary folder that becomes `path` if the block finishes without error.

    An existing `path` is replaced only when `overwrite` is set and it holds nothing but
    `allowed_entries` (so a wrong argument cannot delete an unrelated folder); the old folder is
    kept until the new one is in place.
    """
    path = Path(path).absolute()
    check_replaceable(path, overwrite, allowed_entries, what)
    path.parent.mkdir(parents=True, exist_ok=True)
    temp_dir = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
    try:
        yield temp_dir
        _apply_umask(temp_dir, directory=True)
        if path.exists():
            backup = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".old"))
            os.replace(path, backup)
            try:
                os.replace(temp_dir, path)
            except BaseException:
                os.replace(backup, path)
                raise
            shutil.rmtree(backup, ignore_errors=True)
        else:
            os.replace(temp_dir, path)
    except BaseException:
        shutil.rmtree(temp_dir, ignore_errors=True)
        raise


def save_npz(path: str | os.PathLike, compressed: bool = False, **arrays: object) -> Path:
    """Write `arrays` (array-likes, e.g. NumPy or JAX) to a `.npz` at exactly `path`.

    None values are skipped; object arrays (which would need pickle to load) are refused.
    compressed: zip-deflate the arrays (`np.savez_compressed`: smaller, slower to write and read).
    Returns the path.
    """
    converted = {}
    for name, value in arrays.items():
        if value is None:
            continue
        array = np.asarray(value)
        if array.dtype == object:
            raise TypeError(f"save_npz: array {name!r} has dtype object; pass numeric or string arrays")
        converted[name] = array
    path = Path(path)
    with atomic_file(path) as stream:
        (np.savez_compressed if compressed else np.savez)(stream, **converted)
    return path
