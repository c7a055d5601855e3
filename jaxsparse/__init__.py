"""jaxsparse: VGGT and pi3 in JAX with training-free block-sparse global attention.

Public API: `reconstruct`, `load_model`, `SparseConfig`, `Reconstruction` (and `track`).
"""

from jaxsparse.api import Reconstruction, load_model, reconstruct
from jaxsparse.attention import SparseConfig

__all__ = ["Reconstruction", "SparseConfig", "load_model", "reconstruct"]
__version__ = "0.1.0"
