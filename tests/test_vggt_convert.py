"""The VGGT converter is strict: bad checkpoints get a specific error and leave no output."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from jaxsparse.convert import ConversionError, convert_checkpoint
from jaxsparse.convert.cli import main as convert_main
from safetensors.numpy import load_file, save_file

from tests.configs import vggt_config
from tests.fixtures import fixture_params, require, resolve_set


@pytest.fixture(scope="module", params=fixture_params("vggt"))
def vggt_source(request):
    path = resolve_set(request.param)
    cfg = vggt_config(path / "config.json")
    if hasattr(cfg, "track_head"):
        cfg = dataclasses.replace(cfg, track_head=None)
    return path, cfg, load_file(str(path / "model.safetensors"))


def _convert_expecting(tmp_path, source_file, cfg, *fragments, model="vggt"):
    out = tmp_path / "out"
    with pytest.raises(ConversionError) as info:
        convert_checkpoint(model, source_file, out, cfg=cfg, progress=None)
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, message
    assert not out.exists()
    assert not any(p.name.startswith(".out") for p in tmp_path.iterdir()), "temporary output left behind"
    return message


def test_vggt_convert_rejects_pi3_checkpoint(tmp_path, vggt_source):
    _, cfg, _ = vggt_source
    pi3 = require("pi3/tiny/model.safetensors")
    message = _convert_expecting(tmp_path, pi3, cfg, "unknown keys", "camera_decoder.", "not filled")
    assert "pi3" in message


def test_vggt_convert_missing_key(tmp_path, vggt_source):
    _, cfg, tensors = vggt_source
    key = "aggregator.global_blocks.1.attn.qkv.weight"
    partial = {k: v for k, v in tensors.items() if k != key}
    save_file(partial, str(tmp_path / "missing.safetensors"))
    target = "aggregator.global_blocks.attn.qkv.kernel"
    _convert_expecting(tmp_path, tmp_path / "missing.safetensors", cfg, "not filled", target)


def test_vggt_convert_unknown_key(tmp_path, vggt_source):
    _, cfg, tensors = vggt_source
    extra = dict(tensors)
    extra["aggregator.extra_head.weight"] = np.zeros((3, 3), np.float32)
    save_file(extra, str(tmp_path / "extra.safetensors"))
    _convert_expecting(tmp_path, tmp_path / "extra.safetensors", cfg, "unknown keys", "aggregator.extra_head.weight")


def test_vggt_convert_wrong_shape(tmp_path, vggt_source):
    _, cfg, tensors = vggt_source
    bad = dict(tensors)
    key = "camera_head.embed_pose.weight"
    bad[key] = np.zeros((bad[key].shape[0], bad[key].shape[1] + 1), np.float32)
    save_file(bad, str(tmp_path / "shape.safetensors"))
    _convert_expecting(tmp_path, tmp_path / "shape.safetensors", cfg, "shape mismatch", key)


def test_vggt_convert_truncated_file(tmp_path, vggt_source):
    path, cfg, _ = vggt_source
    data = (path / "model.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    _convert_expecting(tmp_path, tmp_path / "cut.safetensors", cfg, "cut.safetensors")


def test_vggt_convert_nonexistent_path(tmp_path, vggt_source):
    _, cfg, _ = vggt_source
    _convert_expecting(tmp_path, tmp_path / "nope.safetensors", cfg, "does not exist")


def test_vggt_convert_cli_reports_error_without_traceback(tmp_path, capsys):
    pi3 = require("pi3/tiny/model.safetensors")
    code = convert_main(["--model", "vggt", "--input", str(pi3), "--output", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_vggt_convert_cli_with_config_file(tmp_path, vggt_source, capsys):
    path, cfg, _ = vggt_source
    import json

    import jaxsparse

    (tmp_path / "arch.json").write_text(json.dumps(cfg.to_dict()))
    out = tmp_path / "ckpt"
    code = convert_main(["--model", "vggt", "--input", str(path / "model.safetensors"), "--output", str(out),
                         "--config", str(tmp_path / "arch.json")])
    assert code == 0, capsys.readouterr().err
    assert "skipped" in capsys.readouterr().out  # track head keys, reported with their reason
    assert jaxsparse.load_model(out).cfg == cfg
    code = convert_main(["--model", "vggt", "--input", str(path / "model.safetensors"), "--output", str(out),
                         "--config", str(tmp_path / "arch.json")])
    assert code == 2 and "already exists" in capsys.readouterr().err
