"""Sequence parallelism (`jaxsparse.sharding`): sharded == single device on 8 fake CPU devices.

The device count is fixed when jax initialises, so the 8-device checks run in one subprocess
(`tests/sharding_checks.py`, a handful of compiles) that writes its numbers as JSON; this process keeps
one device. The multi-process test starts two processes joined by `jax.distributed.initialize`.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxsparse import memory, models, sharding
from tests import fixtures

REPO = Path(__file__).resolve().parents[1]
FLOAT32_NOISE = 2e-5  # max |sharded - single| relative to max |single|: summation order only


def _run(args: list[str], env_extra: dict[str, str], timeout: float) -> subprocess.CompletedProcess:
    env = {**os.environ, **env_extra}
    env.pop("JAX_NUM_CPU_DEVICES", None)
    return subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def checks(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("shard") / "checks.json"
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()
    done = _run(["-m", "tests.sharding_checks", str(out)], {"XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}, 600)
    assert done.returncode == 0 and out.exists(), done.stderr[-4000:]
    results = json.loads(out.read_text())
    assert results["device_count"] == 8, results
    return results


def _section(checks: dict, name: str) -> dict:
    section = checks[name]
    assert "error" not in section, section.get("error")
    return section


def test_shard_mask_is_bit_identical(checks):
    for case, entry in _section(checks, "masks").items():
        assert entry["shape_equal"], case
        assert entry["mismatches"] == 0, (case, entry)
        assert 0 < entry["selected"] < entry["blocks"], (case, entry)  # a real selection, not all or nothing


def test_shard_attention_matches_single_device(checks):
    for case, entry in _section(checks, "attention").items():
        assert entry["max_abs"] <= FLOAT32_NOISE * entry["scale"], (case, entry)
        sharded, single = entry["block_sparsity"]
        assert sharded == single, (case, entry)  # integer counts over one division: exact
        sharded, single = entry["skipped_fraction"]
        assert abs(sharded - single) <= 1e-6, (case, entry)
    assert _section(checks, "attention")["rho0.9_ring"]["block_sparsity"][1] > 0.8


@pytest.mark.parametrize("run", ["vggt_ring", "pi3_allgather"])
def test_shard_model_matches_single_device(checks, run):
    """Every field within float32 noise: 1e-5 relative L2, or 10x the field's noise floor in this
    random-weight model (its change when the images move by one float32 ulp) where that is larger
    (pi3's intrinsics are a least-squares fit to random point maps: depth_points amplify noise)."""
    section = _section(checks, "models")
    model = run.split("_")[0]
    if section.get(model, "") is None:
        fixtures.require(f"{model}/tiny")  # skips (fails under CI=true) without the fixture architectures
    entry = section[run]
    for key, floor in entry["noise_floor"].items():
        diff = entry[key]
        assert diff["finite"], (run, key)
        assert diff["rel_l2"] <= max(1e-5, 10 * floor), (run, key, diff, floor)
    assert max(entry["attention_stats"].values()) <= 1e-6, (run, entry["attention_stats"])


def _mapanything(checks: dict) -> dict:
    section = checks["mapanything"]
    if section is None:
        fixtures.require("mapanything/tiny")  # skips (fails under CI=true) without the fixture architecture
    assert "error" not in section, section.get("error")
    return section


def test_shard_mapanything_matches_single_device(checks):
    """MapAnything, per-view subsets of every geometric input, a dense and a rho 0.75 global layer in one
    program (the scale token a replicated global-only token): over 4 devices == one device (that one with
    attention capture, which must not change the outputs) within float32 noise, both variants; K/V
    all-gathered or passed around the ring."""
    from tests.sharding_checks import IMAGE_HW, MAPANYTHING_SPARSE, MAPANYTHING_VIEWS

    section = _mapanything(checks)
    patches = MAPANYTHING_VIEWS * (IMAGE_HW[0] // 14) * (IMAGE_HW[1] // 14)
    blocks = -(-patches // MAPANYTHING_SPARSE.block_k)
    expected = 1 - max(1, int(blocks * (1 - MAPANYTHING_SPARSE.sparsity))) / blocks
    assert section["block_sparsity"] == pytest.approx([0.0, expected], abs=1e-7)
    for variant in sharding.SEQUENCE_PARALLEL:
        entry = section[variant]
        for key, floor in section["noise_floor"].items():
            diff = entry[key]
            assert diff["finite"], (variant, key)
            assert diff["rel_l2"] <= max(1e-5, 10 * floor), (variant, key, diff, floor)
        assert max(entry["attention_stats"].values()) <= 1e-6, (variant, entry["attention_stats"])
    ring, gather, kv = section["ring"]["collectives"], section["allgather"]["collectives"], section["kv_elements"]
    assert ring.get("collective-permute") and max(ring.get("all-gather", [0])) < kv // 4, ring
    assert max(gather.get("all-gather", [0])) >= kv, gather


def test_shard_mapanything_capture(checks):
    """MapAnything with attention capture (the one-device run the sharded ones match, without capture): the
    captured layers' regions carry every query's whole softmax mass, and the captured q/k give the forward's
    own block sparsity for its sparse layer; with a mesh, capture is refused by name."""
    section = _mapanything(checks)
    capture = section["capture"]
    assert capture["row_mass_error"] <= 1e-5, capture
    sparse_layer = capture["layers"].index(1)
    assert capture["quality_block_sparsity"][sparse_layer][0] == pytest.approx(section["block_sparsity"][1], abs=1e-7)
    assert "capture: attention capture is not supported with a mesh" in section["capture_mesh_refusal"], section


def test_shard_hlo_collectives(checks):
    """Ring: K/V move by collective-permute, no all-gather of full K/V; all-gather: K/V all-gathered;
    frame-wise parts: no communication at all."""
    section = _section(checks, "models")
    for model in ("vggt", "pi3"):
        if section.get(model, "") is None:
            fixtures.require(f"{model}/tiny")
    ring, gather = section["vggt_ring"], section["pi3_allgather"]
    assert ring["collectives"].get("collective-permute"), ring["collectives"]
    assert max(ring["collectives"].get("all-gather", [0])) < ring["kv_elements"] // 8, ring["collectives"]
    assert max(gather["collectives"].get("all-gather", [0])) >= gather["kv_elements"], gather["collectives"]
    for part, found in _section(checks, "frame_parallel").items():
        assert found == {}, (part, found)


def test_shard_frame_attention_stays_on_each_device(checks):
    """Left to XLA's partitioner, the memory-bounded kernel's loop over (frame, head) pairs all-gathers every
    frame's q/k/v; the frame-local attention the encoder and frame blocks use has no collective at all."""
    section = _section(checks, "frame_attention")
    assert "all-gather" in section["partitioned_collectives"], section
    assert section["local_collectives"] == {}, section
    assert section["local_difference"] <= 1e-6, section


def test_shard_memory_estimate_matches_xla(checks):
    section = _section(checks, "models")
    if section.get("vggt", "") is None:
        fixtures.require("vggt/tiny")
    entry = section["vggt_ring"]
    assert entry["estimate_bytes"] == pytest.approx(entry["xla_bytes"], rel=0.15), entry


def test_shard_bench_memory_table(checks):
    """Compile-only table: every (frames, devices, variant); the bfloat16 program takes its weights in
    bfloat16, as a loaded model holds them (fewer argument bytes; on this toy the peak itself is not
    lower: bf16 conversions add temporaries); the per-device peak falls when the frames split."""
    table = _section(checks, "bench")
    keys = [(r["frames"], r["devices"], r["sequence_parallel"]) for r in table["float32"]]
    assert keys == [(2, 1, None), (4, 1, None), (2, 2, "allgather"), (2, 2, "ring"), (4, 2, "allgather"),
                    (4, 2, "ring")], keys
    assert keys == [(r["frames"], r["devices"], r["sequence_parallel"]) for r in table["bfloat16"]]
    for f32, bf16 in zip(table["float32"], table["bfloat16"], strict=True):
        assert 0 < bf16["argument_bytes_per_device"] < f32["argument_bytes_per_device"], (f32, bf16)
        assert bf16["peak_bytes_per_device"] > 0
        assert 0 < bf16["estimate_bytes_per_device"] < f32["estimate_bytes_per_device"], (f32, bf16)
    by_key = {(r["frames"], r["devices"], r["sequence_parallel"]): r["peak_bytes_per_device"] for r in table["float32"]}
    assert by_key[(4, 2, "ring")] < by_key[(4, 1, None)]


def test_shard_refusals(checks):
    messages = _section(checks, "refusals")
    assert "12 frames do not divide over 8 devices; pass a multiple of 8 frames (e.g. 8 or 16)" in messages["frames"]
    assert "expected a 1-D mesh with the axis 'frames'" in messages["axis"]
    assert "sequence_parallel: expected one of ('allgather', 'ring'), got 'tree'" in messages["variant"]
    assert "selector 'random' is not supported across devices" in messages["selector"]
    assert "9 requested but only 8 cpu device(s)" in messages["devices"]
    code, *rest = messages["cli"].split(" ")
    assert code == "2" and "error: frames: 12 frames do not divide over 8 devices" in messages["cli"], messages["cli"]
    assert messages["cli"].endswith(" False")  # no output folder


def test_shard_memory_refusal_names_devices(monkeypatch):
    cfg = models.spec("vggt").preset("small")
    one = memory.estimate(cfg, 512, (126, 126))
    ring8 = memory.estimate(cfg, 512, (126, 126), devices=8, sequence_parallel="ring")
    gather8 = memory.estimate(cfg, 512, (126, 126), devices=8, sequence_parallel="allgather")
    assert ring8.total < gather8.total < one.total and ring8.parameters == one.parameters
    monkeypatch.setenv(memory.LIMIT_VARIABLE, str(int((ring8.total + gather8.total) / 2 / memory.SAFETY)))
    assert memory.check(cfg, 512, (126, 126), devices=8).sequence_parallel == "ring"  # auto: allgather does not fit
    with pytest.raises(memory.MemoryLimitError, match=r"memory: 512 frames of 126x126 need about .* per device on 8 "
                       r"devices \(allgather attention\)"):
        memory.check(cfg, 512, (126, 126), devices=8, sequence_parallel="allgather")
    with pytest.raises(memory.MemoryLimitError, match=r"what would fit: .*--devices \d+ or more"):
        memory.check(cfg, 512, (126, 126))
    with pytest.raises(ValueError, match="sequence_parallel: expected one of"):
        memory.check(cfg, 512, (126, 126), devices=8, sequence_parallel="tree")


def test_shard_options_default_unchanged():
    from jaxsparse.models import ForwardOptions

    assert ForwardOptions().parallel is None and ForwardOptions() == ForwardOptions(mesh=None)
    with pytest.raises(ValueError, match="frames: 6 frames do not divide over 4 devices"):
        sharding.check_frames(6, 4)
    sharding.check_frames(6, 1)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_shard_multiprocess_matches_single_process(tmp_path):
    """Two processes (one CPU device each) joined by `jax.distributed.initialize` run a sharded
    reconstruction; each compares it with its own single-device run."""
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, "-m", "tests.sharding_multiprocess", f"localhost:{port}", str(i),
                               str(tmp_path / f"result{i}.json")], cwd=REPO,
                              env={**os.environ, "JAX_PLATFORMS": "cpu"}, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    try:  # each process compiles two programs: ~55 s on a quiet 2-core machine, minutes under CI's load
        outputs = [p.communicate(timeout=900) for p in procs]
    finally:
        for p in procs:
            p.kill()
    for i, (p, (_, err)) in enumerate(zip(procs, outputs, strict=True)):
        assert p.returncode == 0, f"process {i}: {err[-4000:]}"
    for i in range(2):
        result = json.loads((tmp_path / f"result{i}.json").read_text())
        assert result["process_count"] == 2 and result["devices"] == 2, result
        for key, value in result["rel_l2"].items():
            assert np.isfinite(value) and value <= 1e-5, (i, key, value)
