"""Training of the learned block-score projections (the paper's SeerAttention-style ablation).

One jitted step: the frozen model runs dense with `CaptureConfig(pooled=..., mass=True)` on every
global layer, so its own q/k (after qk-norm and RoPE) give, inside the same program, the pooled
patch blocks and the target `analysis.block_attention_mass` (query chunks, never the T x T map);
`jax.lax.stop_gradient` cuts the model off, and the KL divergence between the target's distribution
over patch-key blocks and the softmax of the projected block logits (`kernels.mask.pooled_scores`,
the scores the selector ranks) is minimised over `W_q, W_k` with `optax.adamw`.

Sampling is deterministic: step s draws its sets and frames from `numpy.random.default_rng([seed, s])`,
so a resumed run sees the batches an uninterrupted one would.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from jaxsparse import images as images_lib
from jaxsparse.analysis.capture import CaptureConfig
from jaxsparse.analysis.mass import DEFAULT_CHUNK
from jaxsparse.atomic import atomic_directory, check_replaceable
from jaxsparse.kernels.mask import BLOCK_K, BLOCK_Q, pooled_scores
from jaxsparse.models import ForwardOptions
from jaxsparse.projections.weights import (
    HISTORY,
    ProjectionError,
    ProjectionInfo,
    Projections,
    checkpoint_folders,
    flat_state,
    identity_projections,
    load_optimizer_state,
    load_projections,
    model_info,
    write_projections_folder,
)

SCHEDULES = ("constant", "cosine", "warmup_cosine")


# --------------------------------------------------------------------------------------------------
# Image sets


@dataclasses.dataclass(frozen=True)
class ImageSet:
    """One scene: its frames (paths or `[H, W, 3]` arrays), sampled `frames` at a time."""

    name: str
    items: tuple[Any, ...]

    def __len__(self) -> int:
        return len(self.items)


def _image_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.iterdir() if p.is_file() and not p.name.startswith(".")
                  and p.suffix.lower() in images_lib.IMAGE_SUFFIXES)


def image_sets_from(sources: Sequence[Any], where: str = "image_sets") -> list[ImageSet]:
    """Image sets from a sequence of: directories of images (one set each; a directory without images
    but with subdirectories of images gives one set per subdirectory), lists of image paths or arrays,
    arrays `[S, H, W, 3]`, or `ImageSet`s."""
    if isinstance(sources, str | os.PathLike | np.ndarray) or not isinstance(sources, Sequence) or not sources:
        raise ValueError(f"{where}: expected a non-empty list of image sets (directories, lists of images or "
                         f"[S, H, W, 3] arrays), got {type(sources).__name__}")
    sets: list[ImageSet] = []
    for index, source in enumerate(sources):
        if isinstance(source, ImageSet):
            sets.append(source)
        elif isinstance(source, str | os.PathLike):
            path = Path(source)
            if not path.is_dir():
                raise ValueError(f"{where}[{index}]: {str(path)!r} is not a directory of images"
                                 + ("" if path.exists() else " (it does not exist)"))
            files = _image_files(path)
            if files:
                sets.append(ImageSet(str(path), tuple(files)))
                continue
            subsets = [ImageSet(str(d), tuple(_image_files(d))) for d in sorted(path.iterdir())
                       if d.is_dir() and not d.name.startswith(".")]
            subsets = [s for s in subsets if len(s)]
            if not subsets:
                raise ValueError(f"{where}[{index}]: {str(path)!r} holds no images (looked for "
                                 f"{', '.join(images_lib.IMAGE_SUFFIXES)}) and no subdirectories of images")
            sets.extend(subsets)
        elif isinstance(source, np.ndarray) or hasattr(source, "__array__"):
            array = np.asarray(source)
            if array.ndim != 4:
                raise ValueError(f"{where}[{index}]: an array set must be [S, H, W, C], got shape {array.shape}")
            sets.append(ImageSet(f"array {index}", tuple(array)))
        elif isinstance(source, Sequence) and not isinstance(source, str) and len(source):
            sets.append(ImageSet(f"list {index}", tuple(source)))
        else:
            raise ValueError(f"{where}[{index}]: expected a directory, a non-empty list of images or an array "
                             f"[S, H, W, 3], got {type(source).__name__}")
    return sets


def prepare_frames(model: nnx.Module, image_set: ImageSet, indices: Sequence[int], preprocess: str | None,
                   ) -> np.ndarray:
    """float32 `[F, H, W, 3]`: the frames `indices` of `image_set`, preprocessed as the model expects."""
    try:
        return model.preprocess([image_set.items[i] for i in indices], preprocess).images
    except ValueError as exc:
        raise ValueError(f"image set {image_set.name!r}: {exc}") from exc


def sample_batch(model: nnx.Module, sets: Sequence[ImageSet], batch: int, frames: int, seed: int, step: int,
                 preprocess: str | None, image_hw: tuple[int, int]) -> np.ndarray:
    """float32 `[batch, frames, H, W, 3]` of training step `step`: sets and frames drawn from `(seed, step)`."""
    rng = np.random.default_rng([seed, step])
    chosen = rng.choice(len(sets), size=batch, replace=len(sets) < batch)
    out = []
    for index in chosen:
        image_set = sets[int(index)]
        picked = rng.choice(len(image_set), size=frames, replace=False)
        frames_array = prepare_frames(model, image_set, picked, preprocess)
        if frames_array.shape[1:3] != tuple(image_hw):
            raise ValueError(f"image set {image_set.name!r}: frames {sorted(int(i) for i in picked)} preprocess to "
                             f"{frames_array.shape[1]}x{frames_array.shape[2]}, the other sets to "
                             f"{image_hw[0]}x{image_hw[1]}; one training run needs one image size (resize the "
                             "images, or choose --preprocess)")
        out.append(frames_array)
    return np.stack(out)


# --------------------------------------------------------------------------------------------------
# Loss and the compiled step


def block_targets(mass: jax.Array) -> jax.Array:
    """`block_attention_mass` `[..., nKp + 1]` -> the distribution over patch-key blocks `[..., nKp]` the block
    logits predict (the special-key column dropped, rows renormalised)."""
    patch = mass[..., :-1]
    return patch / jnp.maximum(jnp.sum(patch, axis=-1, keepdims=True), jnp.finfo(patch.dtype).tiny)


def projection_loss(weights: dict[str, jax.Array], pooled_q: jax.Array, pooled_k: jax.Array, mass: jax.Array
                    ) -> tuple[jax.Array, jax.Array]:
    """(mean KL, per-layer KL `[L]`) of target block mass vs softmax of the projected block logits.

    weights `{"w_q", "w_k"}` `[L, H, D, D]`; pooled_q `[L, B, H, nQ, D]`, pooled_k `[L, B, H, nKp, D]`,
    mass `[L, B, H, nQ, nKp + 1]` (`block_attention_mass`). Each (layer, sequence, head, query block) row
    counts once.
    """
    logits = jax.vmap(pooled_scores)(pooled_q, pooled_k, weights["w_q"], weights["w_k"])
    target = block_targets(mass).astype(logits.dtype)
    log_pred = jax.nn.log_softmax(logits, axis=-1)
    kl = jnp.sum(jax.scipy.special.xlogy(target, target) - target * log_pred, axis=-1)  # [L, B, H, nQ]
    per_layer = jnp.mean(kl, axis=(1, 2, 3))
    return jnp.mean(per_layer), per_layer


@dataclasses.dataclass(frozen=True)
class StepSetup:
    """Static part of the compiled train step: what is captured and the optimizer's hyperparameters."""

    capture: CaptureConfig
    learning_rate: float
    weight_decay: float
    schedule: str
    warmup_steps: int
    decay_steps: int  # 0 for the constant schedule (then `steps` does not change the program)


def learning_rate_schedule(setup: StepSetup) -> float | optax.Schedule:
    if setup.schedule == "constant":
        return setup.learning_rate
    if setup.schedule == "cosine":
        return optax.cosine_decay_schedule(setup.learning_rate, decay_steps=setup.decay_steps)
    return optax.warmup_cosine_decay_schedule(0.0, setup.learning_rate, setup.warmup_steps, setup.decay_steps)


def make_optimizer(setup: StepSetup) -> optax.GradientTransformation:
    return optax.adamw(learning_rate_schedule(setup), weight_decay=setup.weight_decay)


def captured_targets(model: nnx.Module, images: jax.Array, capture: CaptureConfig) -> dict[str, jax.Array]:
    """The frozen model's pooled blocks and block mass of every global layer (gradient-free)."""
    outputs = model(images, options=ForwardOptions(capture=capture))
    if "attention_capture" not in outputs:
        raise ProjectionError(f"train_projections: the {type(model).__name__} model does not capture attention")
    captured = outputs["attention_capture"]
    return jax.lax.stop_gradient({k: captured[k] for k in ("pooled_q", "pooled_k", "mass")})


@functools.partial(jax.jit, static_argnames=("graphdef", "setup"))
def _train_step(graphdef: nnx.GraphDef, state: nnx.State, weights: dict[str, jax.Array], opt_state: Any,
                images: jax.Array, *, setup: StepSetup):
    model = nnx.merge(graphdef, state)
    targets = captured_targets(model, images, setup.capture)
    grad_fn = jax.value_and_grad(projection_loss, has_aux=True)
    (loss, per_layer), grads = grad_fn(weights, targets["pooled_q"], targets["pooled_k"], targets["mass"])
    updates, opt_state = make_optimizer(setup).update(grads, opt_state, weights)
    return optax.apply_updates(weights, updates), opt_state, loss, per_layer


_COMPILED: dict[tuple, Any] = {}
_CACHE_SIZE = 4


def _signature(tree: Any) -> tuple:
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((tuple(np.shape(x)), str(x.dtype)) for x in leaves)


def compiled_step(graphdef: nnx.GraphDef, state: nnx.State, weights: dict[str, jax.Array], opt_state: Any,
                  images: jax.Array, setup: StepSetup) -> tuple[Callable, float]:
    """(the compiled train step `(state, weights, opt_state, images) -> (weights, opt_state, loss, per-layer
    loss)`, seconds spent compiling it now: 0 when cached). One small process-wide cache."""
    key = (graphdef, setup, _signature((state, weights, opt_state, images)))
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    clock = time.perf_counter()
    compiled = _train_step.lower(graphdef, state, weights, opt_state, images, setup=setup).compile()
    while len(_COMPILED) >= _CACHE_SIZE:
        _COMPILED.pop(next(iter(_COMPILED)))
    _COMPILED[key] = compiled
    return compiled, time.perf_counter() - clock


# --------------------------------------------------------------------------------------------------
# Training


@dataclasses.dataclass(frozen=True)
class TrainSettings:
    """Everything that defines a training run (checked on `resume`; `steps` may grow with the constant schedule)."""

    steps: int
    batch: int = 1
    frames: int = 8
    learning_rate: float = 1e-3
    weight_decay: float = 0.01
    schedule: str = "constant"
    warmup_steps: int = 0
    seed: int = 0
    block_q: int = BLOCK_Q
    block_k: int = BLOCK_K
    chunk: int = DEFAULT_CHUNK
    preprocess: str | None = None

    @classmethod
    def of(cls, settings: TrainSettings | int, **keywords: Any) -> TrainSettings:
        """`settings` itself, or the keyword spelling: `of(steps, batch=..., frames=..., ...)` builds them (the
        one place the fields are copied)."""
        if isinstance(settings, TrainSettings):
            if keywords:
                raise ValueError(f"train_projections: {', '.join(sorted(keywords))} given beside a TrainSettings; "
                                 "set them in the settings (dataclasses.replace)")
            return settings
        fields = {f.name for f in dataclasses.fields(cls)} - {"steps"}
        unknown = sorted(set(keywords) - fields)
        if unknown:
            raise TypeError(f"train_projections: unknown settings {unknown}; TrainSettings has {sorted(fields)}")
        return cls(steps=settings, **keywords)

    def __post_init__(self):
        for name in ("steps", "batch", "frames", "block_q", "block_k", "chunk"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
                raise ValueError(f"train_projections: {name} must be a positive int, got {value!r}")
        for name in ("warmup_steps", "seed"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 0:
                raise ValueError(f"train_projections: {name} must be a non-negative int, got {value!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"train_projections: schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.schedule == "warmup_cosine" and not 0 < self.warmup_steps < self.steps:
            raise ValueError(f"train_projections: warmup_cosine needs 0 < warmup_steps < steps, got "
                             f"{self.warmup_steps} and {self.steps}")
        for name in ("learning_rate", "weight_decay"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or isinstance(value, bool) or not value >= 0:
                raise ValueError(f"train_projections: {name} must be a non-negative number, got {value!r}")
        if self.chunk % self.block_q:
            raise ValueError(f"train_projections: chunk must be a multiple of block_q={self.block_q}, got {self.chunk}")

    def resumable_from(self, saved: dict[str, Any]) -> list[str]:
        """Settings that differ from a checkpoint's (`steps` only matters for the decaying schedules)."""
        mine = dataclasses.asdict(self)
        ignore = {"steps"} if self.schedule == "constant" else set()
        return [f"{k} {saved.get(k)!r} (now {v!r})" for k, v in mine.items() if k not in ignore and saved.get(k) != v]

    def setup(self, layers: int, info: ProjectionInfo) -> StepSetup:
        capture = CaptureConfig(layers=tuple(range(layers)), regions=False, mass=True, pooled=info.pooling,
                                chunk=self.chunk, block_q=info.block_q, block_k=info.block_k, hilbert=info.hilbert)
        return StepSetup(capture=capture, learning_rate=float(self.learning_rate),
                         weight_decay=float(self.weight_decay), schedule=self.schedule,
                         warmup_steps=self.warmup_steps, decay_steps=0 if self.schedule == "constant" else self.steps)


@dataclasses.dataclass(frozen=True)
class TrainingRun:
    """Result of `train_projections`: the projections, the loss of every step (`[steps]`, at the weights
    the step started from), the per-layer loss of the last step, and timings."""

    projections: Projections
    losses: np.ndarray
    layer_losses: np.ndarray
    compile_seconds: float
    step_seconds: float
    resumed_from: int


def _write_checkpoint(output: Path, projections: Projections, opt_state: Any, settings: TrainSettings,
                      losses: list[float], layer_losses: list[float], keep: int | None) -> None:
    history = {"settings": dataclasses.asdict(settings), "loss": losses, "layer_loss": layer_losses}
    folder = output / f"step_{projections.step:08d}"
    with atomic_directory(folder, overwrite=True, allowed_entries=None, what="checkpoint") as tmp:
        write_projections_folder(tmp, projections, flat_state(opt_state), history)
    if keep is not None:
        for _, old in checkpoint_folders(output)[:-keep]:
            shutil.rmtree(old, ignore_errors=True)


def _remove_stale_temporaries(output: Path) -> None:
    """Hidden temporaries of checkpoints a killed process never finished (`jaxsparse.atomic` names)."""
    for entry in output.iterdir():
        if entry.name.startswith(".step_") and entry.name.endswith((".tmp", ".old")) and entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)


def train_projections(
    model: nnx.Module,
    image_sets: Sequence[Any],
    settings: TrainSettings | int,
    *,
    output: str | os.PathLike | None = None,
    resume: bool = False,
    checkpoint_every: int = 500,
    keep_checkpoints: int | None = 2,
    progress: Callable[[int, int, float, float], None] | None = None,
    **setting_keywords: Any,
) -> TrainingRun:
    """Train per-layer, per-head `W_q, W_k` (identity init) so the pooled block scores of `model` predict
    its true block attention mass; the model is frozen.

    image_sets: scenes (directories, lists of images or `[S, H, W, 3]` arrays, see `image_sets_from`);
        each step draws `settings.batch` sets and `settings.frames` distinct frames of each, preprocessed as
        the model expects (`settings.preprocess`: the model's mode, None = its default; every set must give
        one image size).
    settings: the `TrainSettings` of the run (steps: total optimizer steps, with `resume` counted from the
        start of the run; learning_rate, weight_decay of `optax.adamw`, the paper's 1e-3, 0.01; schedule
        "constant", "cosine" (to 0 at `steps`) or "warmup_cosine" (`warmup_steps` linear warm-up); block_q,
        block_k: the selector blocks the projections are trained for; chunk: queries per chunk of the exact
        target, memory O(batch x chunk x tokens)). Or, as a keyword convenience, the number of steps with
        the other fields as keywords (`train_projections(model, sets, 3000, batch=16)`, `TrainSettings.of`).
    output: folder of the checkpoints (`step_XXXXXXXX/`, every `checkpoint_every` steps and at the end, the
        last `keep_checkpoints` kept; None = keep everything); None writes nothing. `resume` continues
        from its latest checkpoint: step count, weights, optimizer state and loss history.
    progress: called after every step as `progress(step, steps, loss, seconds_per_step)`.
    """
    settings = TrainSettings.of(settings, **setting_keywords)
    steps, batch, frames = settings.steps, settings.batch, settings.frames
    seed, preprocess = settings.seed, settings.preprocess
    if not isinstance(checkpoint_every, int) or isinstance(checkpoint_every, bool) or checkpoint_every < 1:
        raise ValueError(f"train_projections: checkpoint_every must be a positive int, got {checkpoint_every!r}")
    if keep_checkpoints is not None and (not isinstance(keep_checkpoints, int) or keep_checkpoints < 1):
        raise ValueError(f"train_projections: keep_checkpoints must be None or a positive int, got "
                         f"{keep_checkpoints!r}")
    info = model_info(model, block_q=settings.block_q, block_k=settings.block_k)
    sets = image_sets_from(image_sets)
    short = [f"{s.name!r} ({len(s)})" for s in sets if len(s) < frames]
    if short:
        raise ValueError(f"train_projections: frames={frames} per sample, but these sets have fewer images: "
                         + ", ".join(short[:5]))
    output = None if output is None else Path(output)
    if resume and output is None:
        raise ValueError("train_projections: resume needs the output folder of the run to continue")

    projections = identity_projections(info)
    setup = settings.setup(info.global_layers, info)
    optimizer = make_optimizer(setup)
    weights = projections.weights()
    opt_state = optimizer.init(weights)
    losses: list[float] = []
    layer_losses: list[float] = []
    start = 0
    if output is not None:
        if resume:
            found = checkpoint_folders(output)
            if not found:
                raise ValueError(f"train_projections: resume: {str(output)!r} holds no checkpoint (step_*/) to "
                                 "continue from")
            _remove_stale_temporaries(output)
            start, folder = found[-1]
            saved = load_projections(folder, model)
            if saved.info != info:
                raise ProjectionError(f"train_projections: resume: {str(folder)!r} was trained with other blocks: "
                                      + ", ".join(saved.info.mismatch(info)))
            history = json.loads((folder / HISTORY).read_text())
            different = settings.resumable_from(history["settings"])
            if different:
                raise ValueError(f"train_projections: resume: {str(folder)!r} was trained with other settings: "
                                 + ", ".join(different))
            weights = saved.weights()
            opt_state = load_optimizer_state(folder, opt_state)
            losses, layer_losses = list(history["loss"]), list(history["layer_loss"])
            if len(losses) != start:
                raise ProjectionError(f"train_projections: resume: {str(folder)!r} holds {len(losses)} losses for "
                                      f"step {start}")
        else:
            check_replaceable(output, False, None, what="output")
            output.mkdir(parents=True, exist_ok=True)

    first = sets[0]
    image_hw = prepare_frames(model, first, range(frames), preprocess).shape[1:3]
    graphdef, state = nnx.split(model)
    compile_seconds, step_times = 0.0, []
    compiled = None
    for step in range(start, steps):
        images = jnp.asarray(sample_batch(model, sets, batch, frames, seed, step, preprocess, image_hw))
        if compiled is None:
            compiled, compile_seconds = compiled_step(graphdef, state, weights, opt_state, images, setup)
        clock = time.perf_counter()
        weights, opt_state, loss, per_layer = compiled(state, weights, opt_state, images)
        loss = float(loss)
        step_times.append(time.perf_counter() - clock)
        losses.append(loss)
        layer_losses = [float(v) for v in np.asarray(per_layer)]
        if progress is not None:
            progress(step + 1, steps, loss, step_times[-1])
        if output is not None and ((step + 1) % checkpoint_every == 0 or step + 1 == steps):
            current = _host_projections(weights, info, step + 1)
            _write_checkpoint(output, current, opt_state, settings, losses, layer_losses, keep_checkpoints)
    final = _host_projections(weights, info, max(steps, start))
    return TrainingRun(projections=final, losses=np.asarray(losses, np.float64),
                       layer_losses=np.asarray(layer_losses, np.float64), compile_seconds=compile_seconds,
                       step_seconds=float(np.median(step_times)) if step_times else 0.0, resumed_from=start)


def _host_projections(weights: dict[str, jax.Array], info: ProjectionInfo, step: int) -> Projections:
    host = jax.device_get(weights)
    return Projections(w_q=np.asarray(host["w_q"]), w_k=np.asarray(host["w_k"]), info=info, step=step)
