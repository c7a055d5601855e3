"""π³ checkpoint conversion: the full-size manifest, the name rule and bad checkpoints."""

from __future__ import annotations

import json

import numpy as np
import pytest
from jaxsparse.convert import ConversionError, convert_file, rule_for
from jaxsparse.convert.core import Skip, Target, convert_source
from safetensors.numpy import load_file, save_file

from jaxsparse import models
from jaxsparse.models.pi3 import Pi3Config
from tests.configs import pi3_config
from tests.fixtures import ManifestSource, fixture_params, require, resolve_set


def test_pi3_manifest_maps_every_key():
    manifest = json.loads(require("pi3/pi3_manifest.json").read_text())
    shapes = {e["key"]: tuple(e["shape"]) for e in manifest["keys"]}
    buffers = set(manifest["buffers_in_state_dict"])
    assert buffers == {"image_mean", "image_std"}
    cfg = Pi3Config()
    rule = rule_for("pi3", cfg)
    _, report = convert_source("pi3", cfg, ManifestSource(shapes, "pi3_manifest.json"), rule, progress=None,
                               dry_run=True)
    assert report.mapped == len(shapes) - len(buffers) == manifest["state_dict_entries"] - 2
    assert set(report.skipped) == buffers
    assert report.parameters == manifest["total_parameters"]
    # the buffers are accepted, not required
    without = {k: v for k, v in shapes.items() if k not in buffers}
    _, report = convert_source("pi3", cfg, ManifestSource(without, "manifest without buffers"), rule,
                               progress=None, dry_run=True)
    assert report.mapped == len(without) and not report.skipped


def test_pi3_rule_maps_the_interleaved_decoder():
    expected = set(models.flat_shapes(models.abstract_model("pi3", Pi3Config())))
    rule = rule_for("pi3", Pi3Config())
    assert rule("decoder.0.attn.qkv.weight") == Target("frame_blocks.attn.qkv.kernel", 0)
    assert rule("decoder.1.attn.q_norm.weight") == Target("global_blocks.attn.q_norm.scale", 0)
    assert rule("decoder.34.ls2.gamma") == Target("frame_blocks.ls2.gamma", 17)
    assert rule("decoder.35.norm1.bias") == Target("global_blocks.norm1.bias", 17)
    assert rule("encoder.blocks.23.mlp.fc2.weight") == Target("encoder.blocks.mlp.fc2.kernel", 23)
    assert rule("camera_decoder.blocks.4.norm2.weight") == Target("camera_decoder.blocks.norm2.scale", 4)
    assert rule("camera_head.more_mlps.2.weight") == Target("camera_head.more_mlps.1.kernel")
    assert rule("camera_head.res_conv.1.res_conv3.bias") == Target("camera_head.res_conv.1.res_conv3.bias")
    assert rule("encoder.patch_embed.proj.weight") == Target("encoder.patch_embed.proj.kernel")
    assert isinstance(rule("image_mean"), Skip)
    assert rule("encoder.mask_token") is None  # pi3 deletes it; a checkpoint holding it is not pi3's
    assert rule("camera_head.more_mlps.1.weight") is None  # the ReLU slot of the upstream Sequential
    for key in ("aggregator.camera_token", "decoder.0.attn.qkv.weight.extra", "frame_blocks.norm1.weight",
                "encoder.blocks.norm1.weight", "decoder.attn.qkv.weight"):
        assert rule(key) is None, key
    assert {"frame_blocks.attn.q_norm.scale", "global_blocks.attn.k_norm.bias"} <= expected


@pytest.fixture(scope="module", params=fixture_params("pi3"))
def pi3_checkpoint(request):
    path = resolve_set(request.param)
    return path, pi3_config(path / "config.json"), load_file(str(path / "model.safetensors"))


def test_pi3_fixture_checkpoint_converts(pi3_checkpoint):
    path, cfg, tensors = pi3_checkpoint
    _, flat, report = convert_file("pi3", path / "model.safetensors", cfg, progress=None)
    assert report.mapped == len(tensors) - 2 and set(report.skipped) == {"image_mean", "image_std"}
    # decoder.{2j} / decoder.{2j+1} land in layer j of the frame / global stacks
    last = cfg.decoder_depth - 1
    np.testing.assert_array_equal(
        flat["frame_blocks.attn.qkv.kernel"][-1], tensors[f"decoder.{last - 1}.attn.qkv.weight"].T
    )
    np.testing.assert_array_equal(flat["global_blocks.ls1.gamma"][0], tensors["decoder.1.ls1.gamma"])
    np.testing.assert_array_equal(flat["encoder.patch_embed.proj.kernel"],
                                  tensors["encoder.patch_embed.proj.weight"].transpose(2, 3, 1, 0))


def test_pi3_rejects_a_vggt_checkpoint(pi3_checkpoint):
    _, cfg, _ = pi3_checkpoint
    vggt = require("vggt/tiny/model.safetensors")
    with pytest.raises(ConversionError, match=r"looks like a VGGT checkpoint: use --model vggt") as info:
        convert_file("pi3", vggt, cfg, progress=None)
    message = str(info.value)
    assert "does not match the pi3 model" in message and "unknown keys: aggregator." in message
    assert "parameters not filled" in message


def _write(tmp_path, tensors, name):
    path = tmp_path / name
    save_file(tensors, str(path))
    return path


def test_pi3_rejects_missing_keys(pi3_checkpoint, tmp_path):
    _, cfg, tensors = pi3_checkpoint
    broken = {k: v for k, v in tensors.items() if k not in ("decoder.3.attn.q_norm.weight", "register_token")}
    with pytest.raises(ConversionError, match="2 parameters not filled") as info:
        convert_file("pi3", _write(tmp_path, broken, "missing.safetensors"), cfg, progress=None)
    message = str(info.value)
    assert "global_blocks.attn.q_norm.scale" in message and "register_token" in message
    assert "unknown" not in message


def test_pi3_rejects_unknown_keys(pi3_checkpoint, tmp_path):
    _, cfg, tensors = pi3_checkpoint
    extra = dict(tensors)
    extra[f"decoder.{cfg.decoder_depth}.attn.qkv.weight"] = tensors["decoder.0.attn.qkv.weight"]
    extra["encoder.mask_token"] = np.zeros((1, cfg.embed_dim), np.float32)
    with pytest.raises(ConversionError, match="2 unknown keys") as info:
        convert_file("pi3", _write(tmp_path, extra, "unknown.safetensors"), cfg, progress=None)
    message = str(info.value)
    assert f"decoder.{cfg.decoder_depth}.attn.qkv.weight" in message and "encoder.mask_token" in message
    assert "not filled" not in message


def test_pi3_rejects_wrong_shapes(pi3_checkpoint, tmp_path):
    _, cfg, tensors = pi3_checkpoint
    wrong = dict(tensors)
    wrong["register_token"] = np.zeros((1, 2, cfg.num_register_tokens, cfg.embed_dim), np.float32)
    with pytest.raises(ConversionError, match=r"1 shape mismatches: register_token: expected"):
        convert_file("pi3", _write(tmp_path, wrong, "shapes.safetensors"), cfg, progress=None)
