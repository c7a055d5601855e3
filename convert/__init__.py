"""Checkpoint conversion: PyTorch state_dicts -> jaxsparse checkpoint folders.

Each model's conversion rules (a pattern table, see `jaxsparse.convert.rules`) are registered by
model name with `register_rules`; VGGT, π³ and MapAnything are built in."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from jaxsparse.convert import mapanything as _mapanything_rules
from jaxsparse.convert import pi3 as _pi3_rules
from jaxsparse.convert import vggt as _vggt_rules
from jaxsparse.convert.core import (
    ConversionError,
    ConversionReport,
    TensorSource,
    convert_source,
    expected_shapes,
    read_checkpoint_config,
    read_params,
    stream_checkpoint,
    write_params,
)
from jaxsparse.convert.rules import (
    CONV2D,
    CONV_TRANSPOSE,
    IDENTITY,
    LINEAR,
    Ignore,
    Map,
    Rules,
    Skip,
    Target,
    Transform,
    register_rules,
    rules_factory,
    unregister_rules,
)

from jaxsparse import models

__all__ = [
    "CONV2D",
    "CONV_TRANSPOSE",
    "IDENTITY",
    "LINEAR",
    "ConversionError",
    "ConversionReport",
    "Ignore",
    "Map",
    "Rules",
    "Skip",
    "Target",
    "TensorSource",
    "Transform",
    "convert_checkpoint",
    "convert_file",
    "load_converted",
    "register_rules",
    "rule_for",
    "unregister_rules",
    "write_params",
]


register_rules("vggt", _vggt_rules.rules, label="VGGT")
register_rules("pi3", _pi3_rules.rules, label="π³")
register_rules("mapanything", _mapanything_rules.rules, label="MapAnything")


def rule_for(model_name: str, cfg: Any) -> Rules:
    """`rule(key) -> Target | Skip | None` of `model_name(cfg)`: its registered pattern table over
    the model's parameter paths."""
    try:
        factory = rules_factory(model_name)
    except KeyError as exc:
        raise ConversionError(str(exc.args[0])) from exc
    return Rules(factory(cfg), expected_shapes(model_name, cfg))


def convert_file(model_name: str, input_path: str | os.PathLike, cfg: Any = None, progress=sys.stderr):
    """Read and map a checkpoint file into memory; returns (cfg, flat params, report). Writes nothing."""
    cfg = cfg if cfg is not None else models.spec(model_name).config_type()()
    rule = rule_for(model_name, cfg)
    with TensorSource(input_path) as source:
        arrays, report = convert_source(model_name, cfg, source, rule, progress=progress)
    return cfg, arrays, report


def convert_checkpoint(
    model_name: str,
    input_path: str | os.PathLike,
    output_dir: str | os.PathLike,
    cfg: Any = None,
    overwrite: bool = False,
    progress=sys.stderr,
) -> ConversionReport:
    """Convert a PyTorch checkpoint into `output_dir` (`params.safetensors` + `config.json`), streaming
    one tensor at a time and atomically (no partial folder on any error)."""
    output_dir = Path(output_dir)
    if output_dir.exists() and not overwrite:
        raise ConversionError(f"output: {str(output_dir)!r} already exists (pass --overwrite to replace it)")
    cfg = cfg if cfg is not None else models.spec(model_name).config_type()()
    rule = rule_for(model_name, cfg)
    with TensorSource(input_path) as source:
        return stream_checkpoint(output_dir, model_name, cfg, source, rule, overwrite=overwrite, progress=progress)


def load_converted(directory: str | os.PathLike, expect_model: str | None = None):
    """(model_name, cfg, flat params) of a converted checkpoint folder."""
    model_name, cfg_dict = read_checkpoint_config(directory)
    if expect_model is not None and model_name != expect_model:
        raise ConversionError(
            f"checkpoint: {str(directory)!r} holds a {model_name} model, but model={expect_model!r} was asked for"
        )
    cfg = models.config_from_dict(model_name, cfg_dict)
    expected = expected_shapes(model_name, cfg)
    try:
        flat = read_params(directory, expected)
    except ConversionError:
        raise
    except Exception as exc:  # orbax's own errors for the older folders
        raise ConversionError(f"checkpoint: cannot restore parameters from {str(directory)!r} ({exc})") from exc
    return model_name, cfg, flat
