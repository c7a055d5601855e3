"""jaxsparse: VGGT and pi3 in JAX with training-free block-sparse global attention.

Public API: `reconstruct`, `load_model`, `SparseConfig`, `Reconstruction` (and `track`).
"""

from jaxsparse.api import Reconstruction, Tracks, load_model, reconstruct, track
from jaxsparse.attention import SparseConfig

__all__ = ["Reconstruction", "SparseConfig", "Tracks", "load_model", "reconstruct", "track"]
__version__ = "0.1.0"
