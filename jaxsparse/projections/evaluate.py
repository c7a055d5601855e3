"""Mask recall of learned vs training-free block scores on held-out image sets (JSON table + plot).

Recall is `analysis.mask_recall`: the fraction of each patch query's true softmax mass (over all keys)
that falls on the keys the sparse layer computes. Both selectors run in one dense forward of the
model with `CaptureConfig(quality=...)`: for every sparsity, the training-free `SparseConfig` and the
same config with `projections=True` (the layer's slice of the learned weights), on every global layer.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxsparse.analysis.capture import CaptureConfig
from jaxsparse.analysis.mass import DEFAULT_CHUNK
from jaxsparse.attention import DENSE, SparseConfig, layer_mode
from jaxsparse.models import ForwardOptions
from jaxsparse.projections.train import image_sets_from, prepare_frames
from jaxsparse.projections.weights import Projections, check_for_model

DEFAULT_SPARSITIES = (0.5, 0.75, 0.9)
SELECTORS = ("training_free", "learned")


def quality_configs(projections: Projections, sparsities: Sequence[float], cdf_threshold: float | None
                    ) -> tuple[SparseConfig, ...]:
    """Per sparsity: (training-free, learned) configs on the projections' blocks."""
    info = projections.info
    configs = []
    for rho in sparsities:
        base = SparseConfig(sparsity=rho, cdf_threshold=cdf_threshold, block_q=info.block_q, block_k=info.block_k,
                            pooling=info.pooling, hilbert=info.hilbert)
        if layer_mode(base) == DENSE:
            raise ValueError(f"evaluate: sparsity {rho} is dense; recall is 1 for both selectors")
        configs += [base, dataclasses.replace(base, projections=True)]
    return tuple(configs)


@functools.partial(jax.jit, static_argnames=("graphdef", "capture"))
def _capture(graphdef: nnx.GraphDef, state: nnx.State, images: jax.Array, weights: dict[str, jax.Array], *,
             capture: CaptureConfig) -> dict[str, Any]:
    model = nnx.merge(graphdef, state)
    quality = model(images, options=ForwardOptions(capture=capture), projections=weights)["attention_capture"]
    return quality["quality"]


def evaluate_recall(
    model: nnx.Module,
    projections: Projections,
    image_sets: Sequence[Any],
    *,
    sparsities: Sequence[float] = DEFAULT_SPARSITIES,
    cdf_threshold: float | None = None,
    frames: int | None = None,
    preprocess: str | None = None,
    chunk: int = DEFAULT_CHUNK,
) -> dict[str, Any]:
    """Recall of the training-free and the learned selector on every held-out set (every global layer).

    frames: the first `frames` images of each set (None = all of them). Returns a JSON-ready dict:
    `results` per sparsity with, per selector, `recall` (mean over sets, layers, heads), `recall_per_layer`,
    `recall_per_set` and `block_sparsity`, plus `recall_gain` (learned - training-free).
    """
    check_for_model(projections, model, "evaluate")
    sets = image_sets_from(image_sets, "held-out sets")
    configs = quality_configs(projections, tuple(float(s) for s in sparsities), cdf_threshold)
    info = projections.info
    capture = CaptureConfig(layers=tuple(range(info.global_layers)), regions=False, quality=configs, output_error=False,
                            chunk=max(chunk // info.block_q, 1) * info.block_q, block_q=info.block_q,
                            block_k=info.block_k, hilbert=info.hilbert)
    graphdef, state = nnx.split(model)
    weights = projections.weights()
    per_set = []
    sizes = []
    for image_set in sets:
        count = len(image_set) if frames is None else frames
        if count > len(image_set):
            raise ValueError(f"evaluate: frames={count}, but the set {image_set.name!r} has {len(image_set)} images")
        images = prepare_frames(model, image_set, range(count), preprocess)
        sizes.append(list(images.shape[1:3]))
        quality = jax.device_get(_capture(graphdef, state, jnp.asarray(images[None]), weights, capture=capture))
        per_set.append({k: np.asarray(v, np.float64) for k, v in quality.items()})  # [L, n_configs, (B, H)]
    results = []
    for index, rho in enumerate(sparsities):
        row: dict[str, Any] = {"sparsity": float(rho), "cdf_threshold": cdf_threshold}
        for offset, selector in enumerate(SELECTORS):
            c = 2 * index + offset
            recall = np.stack([q["recall"][:, c] for q in per_set])  # [sets, L, B, H]
            row[selector] = {
                "recall": float(recall.mean()),
                "recall_per_layer": recall.mean(axis=(0, 2, 3)).tolist(),
                "recall_per_set": recall.mean(axis=(1, 2, 3)).tolist(),
                "block_sparsity": float(np.mean([q["block_sparsity"][:, c].mean() for q in per_set])),
            }
        row["recall_gain"] = row["learned"]["recall"] - row["training_free"]["recall"]
        results.append(row)
    return {
        "model": info.model,
        "projections": {**info.to_dict(), "step": projections.step},
        "sets": [s.name for s in sets],
        "frames": [len(s) if frames is None else frames for s in sets],
        "image_sizes": sizes,
        "results": results,
    }


def recall_table(report: dict[str, Any]) -> str:
    """The report as a Markdown table (sparsity, recall of both selectors, gain, block sparsity)."""
    lines = ["| sparsity | recall training-free | recall learned | gain | block sparsity |",
             "| --- | --- | --- | --- | --- |"]
    for row in report["results"]:
        free, learned = row["training_free"], row["learned"]
        lines.append(f"| {row['sparsity']:.2f} | {free['recall']:.4f} | {learned['recall']:.4f} | "
                     f"{row['recall_gain']:+.4f} | {learned['block_sparsity']:.3f} |")
    return "\n".join(lines)


def plot_recall(report: dict[str, Any], path: str | Path | None = None):
    """Recall vs sparsity (left) and per global layer at each sparsity (right), both selectors."""
    from jaxsparse.analysis.plots import pyplot

    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    rows = report["results"]
    rhos = [r["sparsity"] for r in rows]
    for selector, style in zip(SELECTORS, ("o--", "s-"), strict=True):
        left.plot(rhos, [r[selector]["recall"] for r in rows], style, label=selector.replace("_", "-"))
    left.set_xlabel("sparsity (rho)")
    left.set_ylabel("mask recall of attention mass")
    left.legend(fontsize=8)
    for row in rows:
        layers = np.arange(len(row["learned"]["recall_per_layer"]))
        line = right.plot(layers, row["learned"]["recall_per_layer"], "-", label=f"learned, rho {row['sparsity']}")
        right.plot(layers, row["training_free"]["recall_per_layer"], "--", color=line[0].get_color())
    right.set_xlabel("global layer (dashed: training-free)")
    right.set_ylabel("recall")
    right.legend(fontsize=7)
    fig.suptitle(f"{report['model']}: learned vs training-free block scores on {len(report['sets'])} held-out sets",
                 fontsize=9)
    if path is not None:
        with open(path, "wb") as handle:  # callers write inside an atomic folder
            fig.savefig(handle, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
    return fig
