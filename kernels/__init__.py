"""Attention kernels of jaxsparse: block-mask prediction, block-sparse and dense attention.

Arrays in, arrays out, layout `[batch, tokens, heads, head_dim]`; nothing here knows about models.
"""

from jaxsparse.kernels.api import BACKENDS, block_sparse_attention, resolve_backend
from jaxsparse.kernels.dense import choose_dense_implementation, chunked_attention, dense_attention
from jaxsparse.kernels.gather import gather_attention
from jaxsparse.kernels.mask import (
    BlockMask,
    block_mask_from_selected,
    predict_block_mask,
    ratio_block_count,
)
from jaxsparse.kernels.pallas_gpu import pallas_attention
from jaxsparse.kernels.pallas_mosaic_gpu import mosaic_gpu_attention
from jaxsparse.kernels.pallas_tpu import tpu_pallas_attention
from jaxsparse.kernels.reference import masked_attention

__all__ = [
    "BACKENDS",
    "BlockMask",
    "block_mask_from_selected",
    "block_sparse_attention",
    "choose_dense_implementation",
    "chunked_attention",
    "dense_attention",
    "gather_attention",
    "masked_attention",
    "mosaic_gpu_attention",
    "pallas_attention",
    "predict_block_mask",
    "ratio_block_count",
    "resolve_backend",
    "tpu_pallas_attention",
]
