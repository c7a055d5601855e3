"""The tables of a GPU check (`jaxsparse.benchmarks.gpu`): read every step's JSON in the output folder and
write `summary.md` (the issue's tables: correctness per kernel, kernel time against cuDNN, VGGT-1B end to
end, what `auto` ran); the summary step keeps the same numbers in `summary.json` under "summary". A missing
or unfinished step shows as such, never as a number."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from jaxsparse.atomic import atomic_file

PAPER_DENSE_SECONDS = 7.63  # the paper's VGGT-1B, 100 frames of 518^2, PyTorch + FlashAttention-2 on an H100
TARGET_SPARSITY = 0.75
TARGET_SPEEDUP, TARGET_TFLOPS_FRACTION, TARGET_MODEL_SPEEDUP = 3.0, 0.7, 2.0


def _load(out: Path, stem: str) -> dict | None:
    path = out / f"{stem}.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _status(payload: dict | None) -> str:
    if payload is None:
        return "missing"
    if payload.get("error"):
        return f"failed: {payload['error']}"
    return "finished" if payload.get("finished") else "cut off"


def _number(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def _row(record: dict, keys: tuple[str, ...]) -> list[str]:
    if "error" in record:
        return [_number(record.get(key)) for key in keys[:-1]] + [f"error: {record['error'][:120]}"]
    if "skipped" in record:
        return [_number(record.get(key)) for key in keys[:-1]] + [f"skipped: {record['skipped'][:120]}"]
    return [_number(record.get(key)) for key in keys]


def _table(title: str, keys: tuple[str, ...], records: list[dict]) -> list[str]:
    lines = [f"### {title}", "", "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(_row(record, keys)) + " |" for record in records] or ["| (none) |"]
    return lines + [""]


def write_summary(out: Path) -> dict[str, Any]:
    """Summarise the step JSONs in `out` into `summary.md`; returns the summary (tables as records)."""
    steps = {path.stem: _load(out, path.stem) for path in sorted(out.glob("*.json")) if path.stem != "summary"}
    info = (steps.get("info") or {}).get("records", [{}])
    summary: dict[str, Any] = {"status": {stem: _status(payload) for stem, payload in steps.items()},
                               "device": info[0] if info else {}}
    auto = steps.get("auto") or {}
    summary["auto"] = auto.get("records", [])
    summary["tiny"] = any(payload.get("tiny") for payload in steps.values() if payload)
    summary["sizes"] = next((payload["sizes"] for payload in steps.values() if payload and "sizes" in payload), {})
    def records_of(prefix: str) -> list[dict]:
        return [{"step": stem, **r} for stem, p in steps.items() if stem.startswith(prefix) and p for r in p["records"]]

    correctness, kernel = records_of("correctness-"), records_of("kernel-")
    summary["correctness"], summary["kernel"] = correctness, kernel
    targets = []
    for record in kernel:
        if record.get("sparsity") == TARGET_SPARSITY and record.get("seconds"):
            targets.append({"kernel": record["kernel"], "speedup_vs_dense": record.get("speedup_vs_dense"),
                            "speedup_target": TARGET_SPEEDUP,
                            "speedup_met": (record.get("speedup_vs_dense") or 0) >= TARGET_SPEEDUP,
                            "tflops_fraction_of_dense": record.get("tflops_fraction_of_dense"),
                            "tflops_fraction_target": TARGET_TFLOPS_FRACTION,
                            "tflops_met": (record.get("tflops_fraction_of_dense") or 0) >= TARGET_TFLOPS_FRACTION})
    summary["kernel_targets"] = targets
    summary["sweep_best"] = (steps.get("sweep") or {}).get("best", {})
    model = records_of("model-")
    summary["model"] = model
    if summary["tiny"]:  # a dry run measures nothing: no verdicts
        for target in targets:
            target["speedup_met"] = target["tflops_met"] = None
    dense = next((r["seconds"] for r in model if r.get("sparsity") == 0.0 and r.get("seconds")), None)
    sparse = next((r["seconds"] for r in model if r.get("sparsity") == TARGET_SPARSITY and r.get("seconds")), None)
    summary["model_targets"] = {
        "dense_seconds": dense, "paper_pytorch_fa2_h100_seconds": PAPER_DENSE_SECONDS,
        "dense_faster_than_paper": None if dense is None or summary["tiny"] else dense < PAPER_DENSE_SECONDS,
        "speedup_at_0.75": None if dense is None or sparse is None else dense / sparse,
        "speedup_target": TARGET_MODEL_SPEEDUP,
    }
    with atomic_file(out / "summary.md") as handle:
        handle.write("\n".join(_markdown(summary)).encode())
    return summary


def _markdown(summary: dict) -> list[str]:
    device, sizes = summary["device"], summary["sizes"]
    lines = ["## GPU check", ""]
    if summary["tiny"]:
        lines += ["**Dry run (`--tiny`): tiny sizes, off a GPU the kernels' interpreters; no number here is a "
                  "measurement.**", ""]
    lines += [f"Device: {device.get('device_kind', '?')} (compute capability {device.get('compute_capability')}), "
              f"jax {device.get('jax')}, jaxlib {device.get('jaxlib')}", ""]
    lines += ["Steps: " + ", ".join(f"{stem} {status}" for stem, status in summary["status"].items()), ""]
    lines += _table("What `auto` runs (after the probes)", ("dtype", "sparse_backend", "dense_implementation",
                                                             "fallback_fired", "probe_seconds"), summary["auto"])
    for record in summary["auto"]:
        lines += [f"- {record.get('dtype')}: {message}" for message in record.get("fallback_warnings", [])]
    lines += _table("Correctness vs masked (max abs error)", ("kernel", "dtype", "compute_dtype", "sparsity",
                                                               "max_abs_error", "tolerance", "ok"),
                    summary["correctness"])
    shape = (f"{sizes.get('frames')} frames x {sizes.get('special', 0) + sizes.get('patch', 0)} tokens, "
             f"H={sizes.get('heads')}, D={sizes.get('head_dim')}, bf16")
    lines += _table(f"Kernel time vs cuDNN dense ({shape}; `dense` rows: the baseline of their step)",
                    ("step", "kernel", "sparsity", "block_sparsity", "seconds", "mask_seconds", "tflops",
                     "speedup_vs_dense", "tflops_fraction_of_dense"), summary["kernel"])
    lines += _table(f"Targets at rho {TARGET_SPARSITY} (>= {TARGET_SPEEDUP}x cuDNN, >= {TARGET_TFLOPS_FRACTION:.0%} "
                    "of its TFLOP/s)", ("kernel", "speedup_vs_dense", "speedup_met", "tflops_fraction_of_dense",
                                        "tflops_met"), summary["kernel_targets"])
    model_shape = (f"VGGT {sizes.get('model_preset')}, {sizes.get('model_frames')} frames of "
                   f"{sizes.get('image_size')}^2, bf16")
    lines += _table(model_shape, ("config", "sparsity", "seconds", "first_run_seconds", "compile_seconds",
                                  "peak_bytes", "estimate_bytes"), summary["model"])
    lines += _table("Best launch variant per kernel (sweep)", ("kernel", "blocks_per_step", "num_warps", "num_stages",
                                                               "stages", "seconds", "tflops"),
                    list(summary["sweep_best"].values()))
    model = summary["model_targets"]
    lines += [f"Dense {_number(model['dense_seconds'])} s vs the paper's PyTorch + FlashAttention-2 "
              f"{PAPER_DENSE_SECONDS} s on an H100 (faster: {model['dense_faster_than_paper']}); rho 0.75 speed-up "
              f"over our dense {_number(model['speedup_at_0.75'])} (target >= {TARGET_MODEL_SPEEDUP})", ""]
    return lines
