"""PyTorch state_dict names of π³ -> jaxsparse parameter paths.

Upstream keeps the 36 decoder blocks in one list, `decoder.{i}`; we store them as two stacks scanned
in lockstep: `decoder.{2j}` (frame-wise) -> `frame_blocks[j]`, `decoder.{2j+1}` (global) ->
`global_blocks[j]`.
"""

from __future__ import annotations

import re

from jaxsparse.convert.core import Skip, Target
from jaxsparse.convert.vggt import leaf_name

_DECODER = re.compile(r"^decoder\.(\d+)\.(.+)$")
_STACKS = re.compile(r"^(encoder\.blocks|(?:point|conf|camera)_decoder\.blocks)\.(\d+)\.(.+)$")
# nn.Sequential(Linear, ReLU, Linear, ReLU): its Linear layers 0 and 2 are our more_mlps 0 and 1
_MORE_MLPS = re.compile(r"^camera_head\.more_mlps\.(\d+)\.")
_MORE_MLPS_INDEX = {"0": "0", "2": "1"}
_BUFFERS = {"image_mean", "image_std"}
# our stacked parameters: reachable only through a layer index
_STACKED = ("frame_blocks.", "global_blocks.", "encoder.blocks.", "point_decoder.blocks.", "conf_decoder.blocks.",
            "camera_decoder.blocks.")


def make_rule(expected: set[str]):
    """Rule for `convert_source`: upstream key -> Target / Skip / None (unknown)."""

    def rule(key: str):
        if key in _BUFFERS:
            return Skip("ImageNet normalization buffer; the constants are built into the model")
        layer = None
        path = key
        if match := _DECODER.match(key):
            index = int(match[1])
            path, layer = f"{'global' if index % 2 else 'frame'}_blocks.{match[2]}", index // 2
        elif match := _STACKS.match(key):
            path, layer = f"{match[1]}.{match[3]}", int(match[2])
        elif match := _MORE_MLPS.match(key):
            if match[1] not in _MORE_MLPS_INDEX:
                return None
            path = f"camera_head.more_mlps.{_MORE_MLPS_INDEX[match[1]]}.{key[match.end():]}"
        path = leaf_name(path, expected)
        if path not in expected or (layer is None and path.startswith(_STACKED)):
            return None
        return Target(path, layer)

    return rule
