"""Learned block-score projections: the paper's "learning additional linear projections" ablation.

    weights   = load_projections(DIR)                       # or identity_projections(model_info(model))
    run       = train_projections(model, image_sets, TrainSettings(steps, batch=..., frames=...), output=DIR)
    report    = evaluate_recall(model, run.projections, heldout_sets)   # training-free vs learned recall
    reconstruct(images, model=model, projections=DIR)

`SparseConfig(projections=True)` makes the selector score `(pq W_q) . (pk W_k) / sqrt(D)` per global layer
and head; the weights `{"w_q", "w_k"}` `[L, H, D, D]` are a traced input of the forward (`projections=`).
"""

from jaxsparse.projections.evaluate import DEFAULT_SPARSITIES, evaluate_recall, plot_recall, recall_table
from jaxsparse.projections.train import (
    SCHEDULES,
    ImageSet,
    TrainingRun,
    TrainSettings,
    image_sets_from,
    projection_loss,
    train_projections,
)
from jaxsparse.projections.weights import (
    ProjectionError,
    ProjectionInfo,
    Projections,
    as_projections,
    identity_projections,
    load_projections,
    model_info,
    save_projections,
    supports_projections,
)

__all__ = [
    "DEFAULT_SPARSITIES",
    "SCHEDULES",
    "ImageSet",
    "ProjectionError",
    "ProjectionInfo",
    "Projections",
    "TrainSettings",
    "TrainingRun",
    "as_projections",
    "evaluate_recall",
    "identity_projections",
    "image_sets_from",
    "load_projections",
    "model_info",
    "plot_recall",
    "projection_loss",
    "recall_table",
    "save_projections",
    "supports_projections",
    "train_projections",
]
