"""Fixtures shared by the test modules, and the XLA optimization level of the test run."""

from __future__ import annotations

import os
import shutil
import tempfile


# XLA compiles every test program (2,000 and more per run); most of that time is LLVM optimizing the generated
# CPU code. The tests run it at -O0 (XLA's HLO passes, fusion and buffer assignment are unchanged; only the
# machine code is less optimized), which cuts the suite's time about 3x; tests/test_optimized_build.py runs
# the fixture parity of the models in a subprocess without these flags, the build users run.
# JAXSPARSE_TEST_XLA_OPTIMIZATION=default runs the whole suite at the default level. Set before jax starts
# its CPU client (subprocesses the tests start inherit it).
def _test_build_flags() -> tuple[str, ...]:
    """The XLA flags of the test build. On jaxlib 0.10 also XLA CPU's elemental emitters in place of its
    fusion emitters (MLIR): half the backend compile time of a model forward, within the same numbers
    (the fixture tolerances hold). jaxlib 0.12 has only the fusion emitters and aborts on the flag; 0.11 was
    not tried, so the flag is set for 0.10.x alone."""
    from importlib.metadata import version

    flags = ("--xla_backend_optimization_level=0",)
    if version("jaxlib").startswith("0.10."):
        flags += ("--xla_cpu_use_fusion_emitters=false",)
    return flags


TEST_BUILD_FLAGS = _test_build_flags()
if os.environ.get("JAXSPARSE_TEST_XLA_OPTIMIZATION", "0") != "default":
    os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *TEST_BUILD_FLAGS]).strip()

# One persistent compilation cache for the whole run, shared by the xdist workers and every subprocess the
# tests start (JAX reads these variables at start-up): tests that build the same program in another file,
# worker or process (the same model and shapes under a fresh `jax.jit`) load it instead of compiling it again.
# The controller makes a new folder per run, so no program of an earlier run answers (set
# JAX_COMPILATION_CACHE_DIR yourself to keep one between runs).
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxsparse-tests-xla-")
    _OWN_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"]
else:
    _OWN_CACHE = None
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import pytest  # noqa: E402

from jaxsparse import api  # noqa: E402


def pytest_unconfigure(config) -> None:
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the controller (or a run without workers)
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


# The files that take longest (about 40-100 s each on 2 cores), first: `--dist loadfile` hands out files in
# collection order, and a worker that draws a long one last runs it alone while the other waits.
LONGEST_FIRST = (
    "test_sharding.py",
    "test_sparse_attention.py",
    "test_traced_sparsity.py",
    "test_analysis_notebook.py",
    "test_reconstruct_track.py",
    "test_analysis_selectors.py",
    "test_mapanything_model.py",
    "test_projections.py",
    "test_reconstruct_notebook.py",
)


def pytest_collection_modifyitems(config, items) -> None:
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its order


def pytest_xdist_auto_num_workers(config) -> int:
    """`-n auto` (pyproject's addopts): one worker per core, at most 4 (each holds its compiled programs)."""
    return max(1, min(os.cpu_count() or 1, 4))


@pytest.fixture(scope="session", autouse=True)
def session_compilation_cache(tmp_path_factory):
    """The CLI turns on JAX's persistent compilation cache in `$JAXSPARSE_CACHE_DIR/xla` (default: the user's
    `~/.cache/jaxsparse/xla`; hub conversions go to `checkpoints/` beside it). Tests get a folder of their own,
    new each session, so nothing is written to the user's cache and no program of an earlier run answers;
    `$JAXSPARSE_TEST_CACHE_DIR` names a folder kept between runs instead (opt-in, e.g. for a developer
    rerunning the suite)."""
    previous = os.environ.get("JAXSPARSE_CACHE_DIR")
    kept = os.environ.get("JAXSPARSE_TEST_CACHE_DIR")
    os.environ["JAXSPARSE_CACHE_DIR"] = kept or str(tmp_path_factory.mktemp("xla-cache"))
    yield
    if previous is None:
        os.environ.pop("JAXSPARSE_CACHE_DIR", None)
    else:
        os.environ["JAXSPARSE_CACHE_DIR"] = previous


@pytest.fixture
def no_compile(monkeypatch):
    """Fail the test if anything reaches the compiled forward (a refusal must come first)."""

    def refuse(*args, **kwargs):
        raise AssertionError("the model was compiled, but this input should have been refused before")

    monkeypatch.setattr(api, "compiled_forward", refuse)
