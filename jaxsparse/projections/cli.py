"""`jaxsparse train-projections` and `jaxsparse eval-projections`.

    jaxsparse train-projections IMAGES_OR_DIRS... --checkpoint DIR|--random-init --steps N --batch B
        --frames F --output DIR [--resume] [--heldout DIR ...]
    jaxsparse eval-projections IMAGES_OR_DIRS... --projections DIR --checkpoint DIR|--random-init --output DIR

IMAGES_OR_DIRS: image files (together one set), directories of images (one set each), or directories of
such directories (one set per subdirectory). `--heldout` evaluates the trained projections at the end
(recall.json + recall.png in the output folder), the one-command comparison with the training-free rule.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from jaxsparse import cli_options
from jaxsparse.atomic import atomic_directory, check_replaceable
from jaxsparse.kernels.mask import BLOCK_K, BLOCK_Q

EVAL_ENTRIES = {"recall.json", "recall.png", "recall.md"}


def _model_arguments(p: argparse.ArgumentParser) -> None:
    cli_options.add_model_arguments(p, dtype=True, seed_help="seed of --random-init and of the frame sampling")
    p.add_argument("--preprocess", default=None, choices=("crop", "pad", "resize", "none"),
                   help="the model's preprocessing (default: its upstream one; none: images at multiples of 14)")


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", nargs="+", metavar="IMAGES_OR_DIRS",
                   help="image files (one set), directories of images (a set each) or of set directories")
    p.add_argument("--output", required=True, help="folder of the checkpoints (step_XXXXXXXX/)")
    _model_arguments(p)
    p.add_argument("--steps", type=int, required=True, help="total optimizer steps (the paper: 3000)")
    p.add_argument("--batch", type=int, default=1, help="image sets per step (the paper: 16)")
    p.add_argument("--frames", type=int, default=8, help="frames per set (the paper: 8)")
    p.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate (the paper: 1e-3)")
    p.add_argument("--weight-decay", type=float, default=0.01, help="AdamW weight decay (the paper: 0.01)")
    p.add_argument("--schedule", default="constant", choices=("constant", "cosine", "warmup_cosine"))
    p.add_argument("--warmup-steps", type=int, default=0)
    p.add_argument("--block-q", type=int, default=BLOCK_Q, help=f"query block of the selector (default {BLOCK_Q})")
    p.add_argument("--block-k", type=int, default=BLOCK_K, help=f"key block of the selector (default {BLOCK_K})")
    p.add_argument("--checkpoint-every", type=int, default=500, help="steps between checkpoints (and one at the end)")
    p.add_argument("--keep", type=int, default=2, help="checkpoints kept (older ones are removed)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --output")
    p.add_argument("--heldout", action="append", default=None, metavar="DIR",
                   help="held-out image set(s) to evaluate recall on after training (repeatable)")
    p.add_argument("--sparsities", default="0.5,0.75,0.9", help="comma list of the rho values of the --heldout "
                   "evaluation, in (0, 1)")


def add_eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", nargs="+", metavar="IMAGES_OR_DIRS", help="held-out image sets")
    p.add_argument("--projections", required=True, help="projections folder (or a training output folder)")
    p.add_argument("--output", required=True, help="output folder (recall.json, recall.md, recall.png)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    _model_arguments(p)
    p.add_argument("--frames", type=int, default=None, help="first F images of each set (default: all)")
    p.add_argument("--sparsities", default="0.5,0.75,0.9", help="comma list of rho values in (0, 1)")
    p.add_argument("--cdf-threshold", type=float, default=None, help="tau of both selectors (default: ratio rule only)")


def _sets(items: list[str]) -> list[Any]:
    """Positional IMAGES_OR_DIRS -> image sets: files together one set, each directory one (or its subdirs)."""
    files, sets = [], []
    for item in items:
        path = Path(item)
        if not path.exists():
            raise ValueError(f"images: {item!r} does not exist")
        (sets if path.is_dir() else files).append(path)
    return ([files] if files else []) + sets


def _load_model(args: argparse.Namespace):
    return cli_options.load_model(args, "the projections learn the random model's attention")


def _sparsities(text: str) -> tuple[float, ...]:
    values = cli_options.sparsity_values(text, "--sparsities", allow_none=False)
    if not all(0 < v < 1 for v in values):
        raise ValueError(f"--sparsities: expected numbers in (0, 1) (learned scores select among blocks), got {text!r}")
    return values


class _ProgressBar:
    """`step 12/50 [#####-----] loss 0.1234  0.31 s/step` on stderr (redrawn in place on a terminal)."""

    def __init__(self, width: int = 24):
        self.width = width
        self.tty = sys.stderr.isatty()

    def __call__(self, step: int, steps: int, loss: float, seconds: float) -> None:
        done = int(self.width * step / steps)
        line = f"  step {step}/{steps} [{'#' * done}{'-' * (self.width - done)}] loss {loss:.5f}  {seconds:.2f} s/step"
        if self.tty:
            print("\r" + line, end="\n" if step == steps else "", file=sys.stderr, flush=True)
        elif step == steps or step == 1 or step % max(steps // 20, 1) == 0:
            print(line, file=sys.stderr, flush=True)


def _write_report(folder: Path, report: dict[str, Any]) -> None:
    from jaxsparse.projections.evaluate import plot_recall, recall_table

    (folder / "recall.json").write_text(json.dumps(report, indent=2))
    (folder / "recall.md").write_text(recall_table(report) + "\n")
    try:
        plot_recall(report, folder / "recall.png")
    except ImportError as exc:
        print(f"  no recall.png: {exc}", file=sys.stderr)


def run_train(args: argparse.Namespace) -> int:
    from jaxsparse.projections import evaluate_recall, train_projections
    from jaxsparse.projections.train import TrainSettings

    sets = _sets(args.images)
    heldout = _sets(args.heldout) if args.heldout else None
    sparsities = _sparsities(args.sparsities)
    settings = TrainSettings(steps=args.steps, batch=args.batch, frames=args.frames, learning_rate=args.lr,
                             weight_decay=args.weight_decay, schedule=args.schedule, warmup_steps=args.warmup_steps,
                             seed=args.seed, block_q=args.block_q, block_k=args.block_k, preprocess=args.preprocess)
    clock = time.perf_counter()
    model = _load_model(args)
    print(f"jaxsparse train-projections: {args.model}, {args.steps} steps of {args.batch} x {args.frames} frames",
          file=sys.stderr)
    run = train_projections(model, sets, settings, output=args.output, resume=args.resume,
                            checkpoint_every=args.checkpoint_every, keep_checkpoints=args.keep,
                            progress=_ProgressBar())
    summary: dict[str, Any] = {
        "model": args.model,
        "output": args.output,
        "steps": int(run.projections.step),
        "resumed_from": run.resumed_from,
        "first_loss": float(run.losses[0]) if len(run.losses) else None,
        "final_loss": float(run.losses[-1]) if len(run.losses) else None,
        "compile_seconds": round(run.compile_seconds, 2),
        "step_seconds": round(run.step_seconds, 4),
    }
    if heldout is not None:
        report = evaluate_recall(model, run.projections, heldout, sparsities=sparsities, frames=None,
                                 preprocess=args.preprocess)
        with atomic_directory(Path(args.output) / "heldout", overwrite=True, allowed_entries=EVAL_ENTRIES,
                              what="--output heldout") as tmp:
            _write_report(tmp, report)
        summary["heldout"] = {str(r["sparsity"]): {"training_free": round(r["training_free"]["recall"], 5),
                                                   "learned": round(r["learned"]["recall"], 5)}
                              for r in report["results"]}
    summary["seconds"] = round(time.perf_counter() - clock, 2)
    print(json.dumps(summary, indent=2), flush=True)
    return 0


def run_eval(args: argparse.Namespace) -> int:
    from jaxsparse.projections import evaluate_recall, load_projections
    from jaxsparse.projections.evaluate import recall_table

    check_replaceable(args.output, args.overwrite, EVAL_ENTRIES, what="--output")
    sets = _sets(args.images)
    sparsities = _sparsities(args.sparsities)
    model = _load_model(args)
    projections = load_projections(args.projections, model)
    report = evaluate_recall(model, projections, sets, sparsities=sparsities, cdf_threshold=args.cdf_threshold,
                             frames=args.frames, preprocess=args.preprocess)
    with atomic_directory(args.output, args.overwrite, EVAL_ENTRIES, what="--output") as tmp:
        _write_report(tmp, report)
    print(recall_table(report), flush=True)
    return 0


__all__ = ["add_eval_arguments", "add_train_arguments", "run_eval", "run_train"]
