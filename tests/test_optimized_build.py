"""VGGT's fixture parity and the sparse backends' agreement at XLA's default optimization level.

The suite compiles at XLA's -O0 for speed (tests/conftest.py); users run the default level. This runs
VGGT's parity test against upstream's numbers (its blocks, heads and geometry are what pi3 and MapAnything
are built from) and the check of every sparse backend against the dense reference once more, in a
subprocess at the default level, so the optimized machine code is held to the same tolerances.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PARITY = (
    "tests/test_vggt_model.py::test_vggt_outputs_match_upstream",
    "tests/test_sparse_attention.py::test_sparse_backends_agree_on_random_block_maps",
)


def test_parity_at_the_default_xla_optimization_level():
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(
        "--xla_backend_optimization_level"))
    env = {**os.environ, "XLA_FLAGS": flags, "JAXSPARSE_TEST_XLA_OPTIMIZATION": "default"}
    command = [sys.executable, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider", *PARITY]
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
    assert " passed" in done.stdout, done.stdout[-2000:]  # (without fixtures, outside CI, those tests skip)
