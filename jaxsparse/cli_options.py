"""The command-line options every `jaxsparse` subcommand shares, written once.

- The model front door: `--model / --checkpoint / --random-init / --preset` (+ `--config`, `--dtype`,
  `--head-dtype` where a command offers them, and `--seed`), in one argument group "model"
  (`add_model_arguments`), and `load_model(args, ...)`, which checks them, prints the RANDOM WEIGHTS notice
  and loads the model (a converted folder or a Hugging Face name, `jaxsparse.hub`).
- The sparsity flags: `--sparsity` (one rho, or a comma list where a command sweeps; `none` = the CDF rule
  alone), `--cdf-threshold` and `--backend` (`add_sparsity_arguments`), read by `sparsity_values` and built
  into the run's `SparseConfig`s, validated there once (`sparse_configs`).
- The choices of `--sequence-parallel` (`SEQUENCE_PARALLEL_CHOICES`).

Values are checked when the command runs (a `ValueError` naming the flag, printed as `error: ...` with exit
code 2), before any model is built.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from flax import nnx

from jaxsparse import hub, models
from jaxsparse.api import COMPUTE_DTYPES
from jaxsparse.api import load_model as load_model_api
from jaxsparse.attention import SparseConfig, parse_sparsity
from jaxsparse.kernels import BACKENDS
from jaxsparse.sharding import SEQUENCE_PARALLEL

MODEL_GROUP = "model"  # the argument group of the model front door (its title in --help)
SEQUENCE_PARALLEL_CHOICES = ("auto",) + SEQUENCE_PARALLEL
HEAD_DTYPES = ("float32", "bfloat16")
CHECKPOINT_HELP = ("folder written by `jaxsparse convert`, or a Hugging Face model name (facebook/VGGT-1B, "
                   "yyfz233/Pi3, facebook/map-anything, org/name@revision): downloaded and converted on first use "
                   "(extra [hub])")


def add_model_arguments(parser: argparse.ArgumentParser, *, dtype: bool = False, head_dtype: bool = False,
                        config: bool = False, seed_help: str = "seed of --random-init") -> None:
    """The model options of a subcommand, in the argument group `MODEL_GROUP`: `--model`, `--checkpoint` |
    `--random-init`, `--preset`, with `config` `--config` (a JSON model config for --random-init), with
    `dtype` / `head_dtype` the compute / heads dtype, and `--seed` (`seed_help`: what else it seeds)."""
    group = parser.add_argument_group(MODEL_GROUP, "the model and its weights")
    group.add_argument("--model", default=None, choices=models.names(),
                       help="architecture (default: the Hugging Face repo's, else vggt)")
    source = group.add_mutually_exclusive_group()
    source.add_argument("--checkpoint", help=CHECKPOINT_HELP)
    source.add_argument("--random-init", action="store_true",
                        help="random weights: the outputs are meaningless (smoke tests, timing)")
    presets = sorted({name for model in models.names() for name in models.spec(model).presets})
    group.add_argument("--preset", default=None, choices=presets,
                       help="architecture with --random-init (default: the model's released size)")
    if config:
        group.add_argument("--config", default=None, metavar="JSON",
                           help="a model config (JSON) for --random-init, instead of a preset")
    if dtype:
        group.add_argument("--dtype", default=None, choices=COMPUTE_DTYPES,
                           help="compute dtype of the model (default: its config's; auto = bfloat16 on GPU, and on "
                                "CPUs with AMX-BF16 under jax 0.10.x, else float32; see `jaxsparse bench matmul`)")
    if head_dtype:
        group.add_argument("--head-dtype", default=None, choices=HEAD_DTYPES,
                           help="dtype of the heads (VGGT, pi3; default: float32, as upstream under CUDA autocast; "
                                "bfloat16 = upstream under CPU autocast)")
    group.add_argument("--seed", type=int, default=0, help=seed_help)


def model_name(args: argparse.Namespace) -> str:
    """The architecture of the run: `--model`, else the Hugging Face repo's (`--checkpoint org/name`), else
    vggt; stored back into `args.model`."""
    if args.model is None:
        args.model = hub.model_of(args.checkpoint) if hub.is_hub_name(args.checkpoint) else "vggt"
    return args.model


def check_model_arguments(args: argparse.Namespace, weights: bool = False) -> models.ModelSpec:
    """The spec of the run's model, after the checks of the model options that need no file (with `weights`,
    also that --checkpoint or --random-init names the weights; `load_model` checks that anyway)."""
    spec = models.spec(model_name(args))
    if weights and not args.random_init and args.checkpoint is None:
        raise ValueError(f"--checkpoint: none given; {spec.checkpoint_help}")
    if args.preset is not None:
        if not args.random_init:
            raise ValueError("--preset: only with --random-init (a checkpoint carries its architecture)")
        if args.preset not in spec.presets:
            raise ValueError(f"--preset: expected one of {list(spec.presets)} for --model {spec.name}, got "
                             f"{args.preset!r}")
    if getattr(args, "config", None) is not None and not args.random_init:
        raise ValueError("--config: only with --random-init (a checkpoint carries its own config)")
    if getattr(args, "config", None) is not None and args.preset is not None:
        raise ValueError("--config / --preset: give at most one")
    return spec


def random_init_preset(args: argparse.Namespace) -> str | None:
    """The preset of a --random-init run (the model's default when none is named); None with a checkpoint or
    a --config."""
    if not args.random_init or getattr(args, "config", None) is not None:
        return None
    return args.preset or models.spec(model_name(args)).default_preset


def load_model(args: argparse.Namespace, consequence: str) -> nnx.Module:
    """The model of the model options: random weights (printing `RANDOM WEIGHTS (...): {consequence}` on
    stderr) or the checkpoint's, with the dtypes the command offers."""
    spec = check_model_arguments(args)
    dtypes = {"dtype": getattr(args, "dtype", None), "head_dtype": getattr(args, "head_dtype", None)}
    if args.random_init:
        config_file = getattr(args, "config", None)
        cfg = None if config_file is None else _read_config(spec, config_file)
        what = f"config {config_file}" if config_file is not None else f"preset {random_init_preset(args)}"
        print(f"  RANDOM WEIGHTS (--random-init, {what}): {consequence}", file=sys.stderr, flush=True)
        return load_model_api(None, model=spec.name, preset=random_init_preset(args), config=cfg, seed=args.seed,
                              **dtypes)
    if args.checkpoint is None:
        raise ValueError(f"--checkpoint: none given; {spec.checkpoint_help}")
    return load_model_api(args.checkpoint, model=spec.name, **dtypes)


def _read_config(spec: models.ModelSpec, path: str) -> Any:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"--config: cannot read {path!r} as JSON ({exc})") from exc
    try:
        return spec.config_class.from_dict(data)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--config: {path!r} is not a {spec.name} config ({exc})") from exc


# --------------------------------------------------------------------------------------------------
# Sparsity


def add_sparsity_arguments(parser: argparse.ArgumentParser, *, sweep: bool, default: str,
                           flag: str = "--sparsity", what: str = "rho", backend: bool = True) -> None:
    """`flag` (one rho, or with `sweep` a comma list; `none` = the CDF rule alone), `--cdf-threshold` and, with
    `backend`, `--backend` (the sparse kernel, `jaxsparse.kernels.BACKENDS`)."""
    many = f"comma list of {what} values" if sweep else what
    parser.add_argument(flag, default=default,
                        help=f"{many} in [0, 1) (0 = dense, also with a threshold), or 'none' for the CDF rule alone "
                             f"(default {default})")
    parser.add_argument("--cdf-threshold", type=float, default=None,
                        help="tau in (0, 1]: also keep the blocks of the largest score prefix with mass <= tau "
                             "(required with 'none')")
    if backend:
        parser.add_argument("--backend", default="auto", choices=BACKENDS, help="sparse attention kernel")


def sparsity_values(text: str, flag: str = "--sparsity", *, sweep: bool = True, allow_none: bool = True
                    ) -> tuple[float | None, ...]:
    """The rho values of `flag`: one number (or with `sweep` a comma list of them); `none` = no ratio rule
    (the CDF rule alone), unless `allow_none` is False. Their range is checked by `sparse_configs`."""
    items = [item for item in text.split(",") if item.strip()] if sweep else [text]
    if not items:
        raise ValueError(f"{flag}: expected a comma list of values, got {text!r}")
    values = tuple(parse_sparsity(item, flag) for item in items)
    if not allow_none and None in values:
        raise ValueError(f"{flag}: 'none' (the CDF rule alone) is not offered here; give numbers in [0, 1)")
    return values


def sparse_configs(values: tuple[float | None, ...], cdf_threshold: float | None, backend: str = "auto",
                   flag: str = "--sparsity") -> list[SparseConfig]:
    """One `SparseConfig` per rho of `values` (dense ones included: `attention.layer_mode` tells), built and
    validated here, once; an invalid setting is a ValueError naming the flags."""
    try:
        return [SparseConfig(sparsity=rho, cdf_threshold=cdf_threshold, backend=backend) for rho in values]
    except ValueError as exc:
        raise ValueError(f"{flag} / --cdf-threshold: {exc}") from exc


__all__ = ["CHECKPOINT_HELP", "MODEL_GROUP", "SEQUENCE_PARALLEL_CHOICES", "add_model_arguments",
           "add_sparsity_arguments", "check_model_arguments", "load_model", "model_name", "random_init_preset",
           "sparse_configs", "sparsity_values"]
