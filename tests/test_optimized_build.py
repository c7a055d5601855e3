"""VGGT's fixture parity and the sparse backends' agreement in the build users run.

The suite compiles with the test build's flags for speed (XLA's -O0, and on jaxlib 0.10 its elemental
emitters: `TEST_BUILD_FLAGS` in tests/conftest.py); users run XLA's defaults. This runs VGGT's parity test
against upstream's numbers (its blocks, heads and geometry are what pi3 and MapAnything are built from) and
the check of every sparse backend against the dense reference once more, in a subprocess without those
flags, so the optimized machine code is held to the same tolerances.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import TEST_BUILD_FLAGS

REPO = Path(__file__).resolve().parents[1]
PARITY = (
    "tests/test_vggt_model.py::test_vggt_outputs_match_upstream",
    "tests/test_sparse_attention.py::test_sparse_backends_agree_on_random_block_maps",
)


def test_parity_at_the_default_xla_optimization_level():
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f not in TEST_BUILD_FLAGS)
    env = {**os.environ, "XLA_FLAGS": flags, "JAXSPARSE_TEST_XLA_OPTIMIZATION": "default"}
    command = [sys.executable, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider", *PARITY]
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
    assert " passed" in done.stdout, done.stdout[-2000:]  # (without fixtures, outside CI, those tests skip)
