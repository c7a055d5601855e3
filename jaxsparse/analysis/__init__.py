"""The paper's analysis of global attention and its ablations.

Two floors. What the compiled forward imports, functions of arrays only: `capture` (analyses computed
inside the forward, `ForwardOptions(capture=CaptureConfig(...))`), `mass`, `recall`, `statistics`, `skips`
(re-exported here). The drivers, which import `jaxsparse.api` and are imported by nothing of the forward:
`report` (one analysis run on a loaded model), `cli` (`jaxsparse analyze`), `plots` (matplotlib).
`tools/import_graph.py` checks the floors.

The block attention mass, defined once here:

    block_attention_mass(q, k, layout, *, block_q=128, block_k=64, chunk=512, hilbert=False)
        -> mass [B, H, nQ, nKp + 1]

q, k `[B, T, H, D]`: the model's own queries/keys of one global layer (after qk-norm and RoPE) in
model token order (frames x [special | patch], `jaxsparse.attention.TokenLayout` `layout`). Each patch
query's softmax runs over ALL T keys, special keys included (scale 1/sqrt(D)). `mass[b, h, i, j]` for
j < nKp is the mean over the valid patch queries of query block i of the probability that falls in
patch-key block j; column nKp holds the probability on all special keys together, so each row sums
to 1. Blocks are those of the block selector: `block_q` / `block_k` consecutive tokens of the
frame-major patch sequence (a partial last block averages its valid queries), Hilbert-ordered per
frame with `hilbert=True`. Computed in chunks of `chunk` patch queries (a multiple of block_q), so
memory is O(B x chunk x T), never the T x T map; jit-compatible, float64 inputs stay float64.
"""

from jaxsparse.analysis.capture import CaptureConfig, capture_layer
from jaxsparse.analysis.mass import REGIONS, block_attention_mass, pooled_mass
from jaxsparse.analysis.recall import mask_quality, mask_recall, output_error
from jaxsparse.analysis.skips import SKIP_PATTERNS, layer_skips, parse_layers
from jaxsparse.analysis.statistics import attention_map, query_correspondences, region_statistics

__all__ = [
    "REGIONS",
    "SKIP_PATTERNS",
    "CaptureConfig",
    "attention_map",
    "block_attention_mass",
    "capture_layer",
    "layer_skips",
    "mask_quality",
    "mask_recall",
    "output_error",
    "parse_layers",
    "pooled_mass",
    "query_correspondences",
    "region_statistics",
]
