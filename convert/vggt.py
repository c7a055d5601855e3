"""PyTorch state_dict names of VGGT -> jaxsparse parameter paths."""

from __future__ import annotations

import re

from jaxsparse.convert.core import Skip, Target

_STACKS = re.compile(
    r"^(aggregator\.(?:frame_blocks|global_blocks|patch_embed\.blocks)|camera_head\.trunk"
    r"|track_head\.tracker\.updateformer\.(?:time_blocks|space_virtual_blocks|space_point2virtual_blocks"
    r"|space_virtual2point_blocks))\.(\d+)\.(.+)$"
)
_DPT = r"(depth_head|point_head|track_head\.feature_extractor)"
_RENAMES = [
    (re.compile(r"^camera_head\.poseLN_modulation\.1\."), "camera_head.pose_modulation."),
    (re.compile(rf"^{_DPT}\.resize_layers\.0\."), r"\1.upsample4."),
    (re.compile(rf"^{_DPT}\.resize_layers\.1\."), r"\1.upsample2."),
    (re.compile(rf"^{_DPT}\.resize_layers\.3\."), r"\1.downsample2."),
    (re.compile(rf"^{_DPT}\.scratch\.layer(\d)_rn\."), lambda m: f"{m[1]}.layer_rn.{int(m[2]) - 1}."),
    (
        re.compile(rf"^{_DPT}\.scratch\.refinenet(\d)\.resConfUnit(\d)\."),
        lambda m: f"{m[1]}.refinenets.{int(m[2]) - 1}.res_unit{m[3]}.",
    ),
    (re.compile(rf"^{_DPT}\.scratch\.refinenet(\d)\."), lambda m: f"{m[1]}.refinenets.{int(m[2]) - 1}."),
    (re.compile(rf"^{_DPT}\.scratch\.output_conv1\."), r"\1.output_conv1."),
    (re.compile(rf"^{_DPT}\.scratch\.output_conv2\.0\."), r"\1.output_conv2a."),
    (re.compile(rf"^{_DPT}\.scratch\.output_conv2\.2\."), r"\1.output_conv2b."),
    # upstream spells it "virual_tracks"
    (re.compile(r"^(track_head\.tracker\.updateformer)\.virual_tracks$"), r"\1.virtual_tracks"),
    (re.compile(r"\.(attn|cross_attn)\.in_proj_weight$"), r".\1.in_proj.kernel"),
    (re.compile(r"\.(attn|cross_attn)\.in_proj_bias$"), r".\1.in_proj.bias"),
    (re.compile(r"^(track_head\.tracker\.(?:ffeat_updater|vis_predictor|conf_predictor))\.0\."), r"\1."),
]
_BUFFERS = {"aggregator._resnet_mean", "aggregator._resnet_std"}


def leaf_name(path: str, expected: set[str]) -> str:
    """`.weight` -> `.kernel` (Linear/Conv) or `.scale` (LayerNorm), whichever the model has."""
    if path.endswith(".weight"):
        base = path[: -len(".weight")]
        for leaf in ("kernel", "scale"):
            if f"{base}.{leaf}" in expected:
                return f"{base}.{leaf}"
    return path


def make_rule(expected: set[str], has_track_head: bool = False):
    """Rule for `convert_source`: upstream key -> Target / Skip / None (unknown)."""

    def rule(key: str):
        if key in _BUFFERS:
            return Skip("normalization buffer; the constants are built into the model")
        if key.startswith("track_head.") and not has_track_head:
            return Skip("track head not built in this model")
        for heads in ("camera_head.", "depth_head.", "point_head."):
            if key.startswith(heads) and not any(p.startswith(heads) for p in expected):
                return Skip(f"{heads[:-1]} disabled in this model's config")
        layer = None
        path = key
        match = _STACKS.match(key)
        if match:
            path, layer = f"{match[1]}.{match[3]}", int(match[2])
        for pattern, replacement in _RENAMES:
            path = pattern.sub(replacement, path)
        path = leaf_name(path, expected)
        if path not in expected:
            return None
        return Target(path, layer)

    return rule
