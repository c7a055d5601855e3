"""The GPU check (`jaxsparse.benchmarks.gpu`, `tools/gpu_check.sh`) as a dry run on CPU: every step with tiny
sizes, the kernels in their interpreters, one JSON per kernel and step, and the summary's tables."""

from __future__ import annotations

import inspect
import json
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
from flax import nnx

JAX_VERSION = tuple(int(part) for part in jax.__version__.split(".")[:2])


class _StandInModel(nnx.Module):
    """Replaces VGGT in the dry run of the model step (the real small VGGT costs ~30 s to build and compile)."""

    def __init__(self):
        self.weight = nnx.Param(jnp.ones((3,)))

    def __call__(self, images, options=None):
        return {"depth": images @ self.weight[...]}


def test_gpu_check_dry_run(tmp_path, monkeypatch):
    import jaxsparse
    from jaxsparse.benchmarks import gpu

    # The model step uses only the public API: load_model(None, model=, preset=, dtype=) and
    # model(images, options=ForwardOptions); check those signatures, then run the step on a stand-in.
    from jaxsparse.models import ForwardOptions
    from jaxsparse.models.vggt import VGGT

    inspect.signature(jaxsparse.load_model).bind(None, model="vggt", preset="vggt-1b", dtype="bfloat16")
    options = ForwardOptions(sparse=jaxsparse.SparseConfig(0.75))
    inspect.signature(VGGT.__call__).bind(None, jnp.zeros((1, 2, 28, 28, 3)), options=options)
    calls = []
    monkeypatch.setattr(jaxsparse, "load_model", lambda checkpoint, **kw: calls.append(kw) or _StandInModel())

    for step, options in [("info", {}), ("auto", {}), ("correctness", {"kernel": "pallas"}),
                          ("kernel", {"kernel": "pallas"}), ("model", {"config": "sparse"})]:
        gpu.run_step(step, tmp_path, tiny=True, **options)
    assert calls == [{"model": "vggt", "preset": "small", "dtype": "bfloat16"}]
    # The steps that run the Mosaic GPU kernel's interpreter, as the script runs them: each in its own process,
    # whose XLA CPU pool `gpu.main` sizes for the interpreter (`pallas_mosaic_gpu.INTERPRET_THREADS`).
    for step in (["correctness", "--kernel", "mosaic_gpu"], ["kernel", "--kernel", "mosaic_gpu"], ["sweep"]):
        command = [sys.executable, "-m", "jaxsparse.benchmarks.gpu", *step, "--tiny", "--out", str(tmp_path)]
        done = subprocess.run(command, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-4000:]
    gpu.run_step("summary", tmp_path, tiny=True)

    results = {path.stem: json.loads(path.read_text()) for path in tmp_path.glob("*.json")}
    assert sorted(results) == ["auto", "correctness-mosaic_gpu", "correctness-pallas", "info", "kernel-mosaic_gpu",
                               "kernel-pallas", "model-sparse", "summary", "sweep"]
    # The Mosaic GPU kernel runs in its interpreter from jax 0.12 on; before, its records say why not.
    mosaic_skip = "interpreter of jax >= 0.12" if JAX_VERSION < (0, 12) else None
    for name, result in results.items():
        assert result["finished"], name
        if name == "summary":
            continue
        assert result["records"], name
        assert not [r for r in result["records"] if "error" in r], name
        for record in result["records"]:
            if "skipped" in record:  # allowed: what the Mosaic GPU kernel does not take, or cannot run here
                assert record["kernel"] == "mosaic_gpu", record
                assert (mosaic_skip and mosaic_skip in record["skipped"]) or "Triton" in record["skipped"], record
    correctness = results["correctness-pallas"]["records"] + results["correctness-mosaic_gpu"]["records"]
    checked = [r for r in correctness if "skipped" not in r]
    assert checked and all(r["ok"] for r in checked)
    assert {r["kernel"] for r in checked} == ({"pallas"} if mosaic_skip else {"pallas", "mosaic_gpu"})
    for name in ("kernel-pallas",) + (() if mosaic_skip else ("kernel-mosaic_gpu",)):
        kernel = {r["kernel"]: r for r in results[name]["records"]}
        sparse = kernel[name.split("-")[1]]
        assert sparse["tflops"] > 0 and sparse["mask_seconds"] > 0 and kernel["dense"]["seconds"] > 0, name
        assert sparse["speedup_vs_dense"] > 0
    assert results["sweep"]["best"]["pallas"]["seconds"] > 0
    auto = {r["dtype"]: r for r in results["auto"]["records"]}
    assert auto["bfloat16"]["sparse_backend"] == "gather" and not auto["bfloat16"]["fallback_fired"]  # a CPU
    model = results["model-sparse"]["records"]
    assert [r["sparsity"] for r in model] == [0.75, 0.9] and model[0]["compile_seconds"] > 0
    assert model[0]["estimate_bytes"] > 0
    summary = results["summary"]["summary"]
    assert summary["status"]["kernel-pallas"] == "finished" and summary["correctness"] and summary["kernel"]
    tables = (tmp_path / "summary.md").read_text()
    assert "Dry run (`--tiny`)" in tables
    for title in ("Correctness vs masked", "Kernel time vs cuDNN dense (2 frames x 105 tokens", "VGGT small, 2 frames",
                  "What `auto` runs", "Targets at rho 0.75"):
        assert title in tables

    # tools/gpu_check.sh runs every step, both kernels in their own processes, and every model program.
    script = (Path(__file__).parents[1] / "tools" / "gpu_check.sh").read_text()
    for step in gpu.STEPS:
        assert re.search(rf"^gpu {step} \d+", script, re.MULTILINE), step
    for step in ("correctness", "kernel"):
        for kernel in gpu.KERNELS:
            assert re.search(rf"^gpu {step} \d+ --kernel {kernel}$", script, re.MULTILINE), (step, kernel)
    for config in gpu.MODEL_CONFIGS:
        assert re.search(rf"^gpu model \d+ --config {re.escape(config)}$", script, re.MULTILINE), config
