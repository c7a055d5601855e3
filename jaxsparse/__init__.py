"""jaxsparse: VGGT, pi3 and MapAnything in JAX with training-free block-sparse global attention.

Public API: `reconstruct`, `load_model`, `SparseConfig`, `Reconstruction` (and `track`); learned
block-score projections: `train_projections`, `load_projections` (`jaxsparse.projections`, imported on use).
"""

from jaxsparse.api import Reconstruction, Tracks, load_model, reconstruct, track
from jaxsparse.attention import SparseConfig

__all__ = ["Reconstruction", "SparseConfig", "Tracks", "load_model", "load_projections", "reconstruct", "track",
           "train_projections"]
__version__ = "0.1.0"


def __getattr__(name: str):
    if name in ("train_projections", "load_projections"):
        from jaxsparse import projections

        return getattr(projections, name)
    raise AttributeError(f"module 'jaxsparse' has no attribute {name!r}")
