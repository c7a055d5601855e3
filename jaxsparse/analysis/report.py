"""One analysis run on a loaded model: capture, sweep and layer skips -> host-side tables (NumPy / JSON).

Usable on any registered model built on `layers.run_alternating` (VGGT, pi3, MapAnything): the model's own
compiled forward (`api.compiled_forward`) runs with `ForwardOptions(capture=...)`; everything of a run lives
in one program per configuration.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from flax import nnx

from jaxsparse import api
from jaxsparse.analysis.capture import CaptureConfig
from jaxsparse.analysis.mass import DEFAULT_CHUNK, REGIONS
from jaxsparse.analysis.statistics import STAT_NAMES
from jaxsparse.attention import SparseConfig
from jaxsparse.kernels.mask import SELECTORS
from jaxsparse.models import ForwardOptions

DEFAULT_SPARSITIES = (0.25, 0.5, 0.75, 0.9)
# raw outputs compared between a layer-skipped and the full model (those a model has): cameras, points, depth
CHANGED_OUTPUTS = ("extrinsic", "camera_poses", "world_points", "points", "depth")


def global_depth(model: nnx.Module) -> int:
    """Number of global layers of a model built on `layers.run_alternating` (its `global_blocks` stack)."""
    for path, node in nnx.iter_graph(model):
        if path and path[-1] == "global_blocks" and getattr(node, "stacked_layers", None) is not None:
            return int(node.stacked_layers)
    raise ValueError(f"analysis: {type(model).__name__} has no stacked global_blocks (not an alternating model)")


def sweep_configs(selectors: tuple[str, ...], sparsities: tuple[float, ...], cdf_threshold: float | None,
                  backend: str = "auto", specials: str = "dense_specials", hilbert: bool = False
                  ) -> list[SparseConfig]:
    """One `SparseConfig` per (selector, sparsity). The "cdf" selector has no ratio: its threshold is
    `1 - sparsity` (the mass kept), so every selector gets one point per requested sparsity."""
    configs = []
    for selector in selectors:
        if selector not in SELECTORS:
            raise ValueError(f"--selectors: expected names from {SELECTORS}, got {selector!r}")
        for rho in sparsities:
            if selector == "cdf":
                config = SparseConfig(sparsity=None, cdf_threshold=round(1 - rho, 6), selector="cdf")
            else:
                config = SparseConfig(sparsity=rho, cdf_threshold=None if selector == "topk" else cdf_threshold,
                                      selector=selector)
            configs.append(dataclasses.replace(config, backend=backend, specials=specials, hilbert=hilbert))
    return configs


def _timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - start


def analyze(
    model: nnx.Module,
    images: Any,
    *,
    layers: tuple[int, ...],
    sparse: SparseConfig | None = None,
    quality: tuple[SparseConfig, ...] = (),
    points: tuple[tuple[int, int, int], ...] = (),
    top_k: int = 8,
    map_size: int = 0,
    masks: bool = False,
    chunk: int = DEFAULT_CHUNK,
    skips: dict[str, tuple[int, ...]] | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> dict[str, Any]:
    """Analyse the global attention of `model` on `images` `[B, S, H, W, 3]` (preprocessed, in [0, 1]).

    layers: global layers captured; sparse: the model's own sparsity while it runs (None = dense);
    quality: configs whose recall / output error are measured on the captured layers; skips: name ->
    skipped layers, each compared with the full model on the cameras and points. Returns host arrays:
    `capture` (see `jaxsparse.analysis.capture`), `seconds` (compile/run with and without capture) and
    `skips` (relative L2 change of the model's raw camera / point / depth outputs, `CHANGED_OUTPUTS`, per
    skip set).
    """
    report = progress or (lambda stage, seconds: None)
    images = jax.numpy.asarray(images)
    capture = CaptureConfig(layers=tuple(layers), quality=tuple(quality), points=tuple(points), top_k=top_k,
                            map_size=map_size, chunk=chunk, masks=masks)
    plain_options = ForwardOptions(sparse=sparse)
    options = ForwardOptions(sparse=sparse, capture=capture)
    seconds: dict[str, float] = {}
    (plain, state, _), seconds["compile"] = _timed(lambda: api.compiled_forward(model, images, plain_options))
    report("compile", seconds["compile"])
    (captured, _, _), seconds["compile_capture"] = _timed(lambda: api.compiled_forward(model, images, options))
    report("compile (capture)", seconds["compile_capture"])
    reference, _ = _timed(lambda: plain(state, images, {}))  # warm-up
    _, seconds["forward"] = _timed(lambda: plain(state, images, {}))
    report("forward", seconds["forward"])
    outputs, _ = _timed(lambda: captured(state, images, {}))
    _, seconds["forward_capture"] = _timed(lambda: captured(state, images, {}))
    report("forward + capture", seconds["forward_capture"])
    result: dict[str, Any] = {
        "capture": jax.device_get(outputs["attention_capture"]),
        "attention_stats": jax.device_get(outputs["attention_stats"]),
        "seconds": seconds,
        "layers": tuple(layers),
    }
    skips = skips or {}
    changes = {}
    reference = jax.device_get(reference)
    for name, skipped in skips.items():
        clock = time.perf_counter()
        compiled, _, _ = api.compiled_forward(model, images, ForwardOptions(sparse=sparse, skip_layers=skipped))
        fields = jax.device_get(compiled(state, images, {}))
        changes[name] = {"layers": list(skipped)}
        for key in CHANGED_OUTPUTS:
            if key in fields and key in reference:
                diff = np.linalg.norm(fields[key] - reference[key]) / max(np.linalg.norm(reference[key]), 1e-30)
                changes[name][f"{key}_rel_l2"] = float(diff)
        report(f"skip {name}", time.perf_counter() - clock)
    result["skips"] = changes
    return result


def region_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per (layer, head, region): the region statistics, averaged over the batch."""
    regions = result["capture"]["regions"]
    rows = []
    for slot, layer in enumerate(result["layers"]):
        heads = regions["mean"].shape[2]
        for head in range(heads):
            for r, region in enumerate(REGIONS):
                row = {"layer": layer, "head": head, "region": region}
                for name in STAT_NAMES:
                    value = regions[name][slot, :, head, r]
                    row[name] = float(value.max() if name == "max" else value.mean())
                rows.append(row)
    return rows


def quality_rows(result: dict[str, Any], configs: tuple[SparseConfig, ...]) -> list[dict[str, Any]]:
    """One row per (layer, config): recall and output error averaged over batch and heads."""
    quality = result["capture"]["quality"]
    rows = []
    for slot, layer in enumerate(result["layers"]):
        for c, config in enumerate(configs):
            rows.append({
                "layer": layer,
                "selector": config.selector,
                "specials": config.specials,
                "hilbert": config.hilbert,
                "sparsity": config.sparsity,
                "cdf_threshold": config.cdf_threshold,
                "block_sparsity": float(quality["block_sparsity"][slot, c]),
                "recall": float(quality["recall"][slot, c].mean()),
                "recall_min_head": float(quality["recall"][slot, c].mean(0).min()),
                "output_rel_l2": float(quality["output_rel_l2"][slot, c].mean()),
            })
    return rows


def sweep_table(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Quality rows averaged over layers: one row per config (selector, sparsity, threshold)."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        key = (row["selector"], row["specials"], row["hilbert"], row["sparsity"], row["cdf_threshold"])
        groups.setdefault(key, []).append(row)
    table = []
    for (selector, specials, hilbert, sparsity, tau), group in groups.items():
        table.append({
            "selector": selector, "specials": specials, "hilbert": hilbert, "sparsity": sparsity,
            "cdf_threshold": tau, "layers": len(group),
            **{name: float(np.mean([g[name] for g in group]))
               for name in ("block_sparsity", "recall", "output_rel_l2")},
        })
    return table
