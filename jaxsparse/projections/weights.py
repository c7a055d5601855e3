"""Learned block-score projections: the weights, their metadata, and their folders on disk.

Per global layer and head, `W_q, W_k` `[D, D]` multiply the pooled queries and keys before the block
scores (`jaxsparse.kernels.mask.pooled_scores`). The forward takes them as one traced pytree
`{"w_q": [L, H, D, D], "w_k": [L, H, D, D]}` (L = global layers; `layers.run_alternating` hands layer
i its slice inside the scan); the identity reproduces the training-free mask exactly.

A projections folder (written atomically, `jaxsparse.atomic.atomic_directory`):

    projections.json   format, version, `ProjectionInfo` (model, global layers, heads, head dim, blocks), step
    weights/           orbax checkpoint of {"w_q", "w_k"} (float32)
    optimizer/         training checkpoints only: orbax checkpoint of the optax state
    history.json       training checkpoints only: the loss of every step so far and the training settings

A training run's output folder holds one such folder per checkpoint (`step_00000050/`, ...);
`load_projections` of that folder loads its latest checkpoint.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import re
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxsparse import models
from jaxsparse.atomic import atomic_directory
from jaxsparse.kernels.mask import BLOCK_K, BLOCK_Q, POOLINGS, check_block_sizes

FORMAT = "jaxsparse-projections"
FORMAT_VERSION = 1
METADATA = "projections.json"
WEIGHTS = "weights"
OPTIMIZER = "optimizer"
HISTORY = "history.json"
ENTRIES = {METADATA, WEIGHTS, OPTIMIZER, HISTORY}
STEP_PATTERN = re.compile(r"^step_(\d{8})$")


class ProjectionError(ValueError):
    """A projections folder or pytree that does not fit (other model, layer count, heads, blocks, bad files)."""


@dataclasses.dataclass(frozen=True)
class ProjectionInfo:
    """What a set of projections was trained for; checked against the model and the sparsity config on use."""

    model: str
    global_layers: int
    heads: int
    head_dim: int
    block_q: int = BLOCK_Q
    block_k: int = BLOCK_K
    pooling: str = "avg"
    hilbert: bool = False

    def __post_init__(self):
        for name in ("global_layers", "heads", "head_dim"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or isinstance(value, bool) or value <= 0:
                raise ProjectionError(f"ProjectionInfo: {name} must be a positive int, got {value!r}")
        check_block_sizes(self.block_q, self.block_k, "ProjectionInfo")
        if self.pooling not in POOLINGS:
            raise ProjectionError(f"ProjectionInfo: pooling must be one of {POOLINGS}, got {self.pooling!r}")

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """Shape of `w_q` and `w_k`: (global layers, heads, head_dim, head_dim)."""
        return (self.global_layers, self.heads, self.head_dim, self.head_dim)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Any, where: str) -> ProjectionInfo:
        names = {f.name for f in dataclasses.fields(cls)}
        required = {"model", "global_layers", "heads", "head_dim"}
        if not isinstance(data, dict) or set(data) - names or required - set(data):
            raise ProjectionError(f"{where}: 'info' must be a mapping with the keys {sorted(names)}, got {data!r}")
        return cls(**data)

    def mismatch(self, other: ProjectionInfo) -> list[str]:
        """Human-readable differences `name: self vs other`."""
        return [f"{f.name} {getattr(self, f.name)!r} vs {getattr(other, f.name)!r}"
                for f in dataclasses.fields(self) if getattr(self, f.name) != getattr(other, f.name)]


@dataclasses.dataclass(frozen=True)
class Projections:
    """Learned block-score projections: `w_q`, `w_k` float32 `[L, H, D, D]` and what they were trained for.

    `weights()` is the pytree the forward takes (`model(..., projections=weights)`); `step` the training
    step they come from (0 = untrained).
    """

    w_q: Any
    w_k: Any
    info: ProjectionInfo
    step: int = 0

    def __post_init__(self):
        for name in ("w_q", "w_k"):
            value = getattr(self, name)
            if tuple(np.shape(value)) != self.info.shape or np.dtype(value.dtype) != np.float32:
                raise ProjectionError(f"projections: {name} must be float32 {list(self.info.shape)} for {self.info}, "
                                      f"got {getattr(value, 'dtype', type(value).__name__)} {list(np.shape(value))}")

    def weights(self) -> dict[str, jax.Array]:
        return {"w_q": jnp.asarray(self.w_q), "w_k": jnp.asarray(self.w_k)}


def global_attention_shape(model: nnx.Module) -> tuple[int, int, int]:
    """(global layers, heads, head_dim) of a model's stacked global blocks."""
    for path, module in nnx.iter_modules(model):
        if path and path[-1] == "global_blocks" and getattr(module, "stacked_layers", None):
            heads = module.attn.num_heads
            width = module.attn.qkv.kernel.shape[-2]
            return int(module.stacked_layers), int(heads), int(width // heads)
    raise ProjectionError(f"projections: {type(model).__name__} has no stacked global blocks")


def supports_projections(model: nnx.Module) -> bool:
    """Whether the model's forward takes learned projections and captures attention (`projections=`, `capture`)."""
    return "projections" in inspect.signature(type(model).__call__).parameters


def check_supported(model: nnx.Module, where: str) -> str:
    """The registered name of `model`; ProjectionError when it does not take learned projections."""
    name = models.spec_of(model).name
    if not supports_projections(model):
        supported = sorted(n for n in models.names() if supports_projections_class(models.spec(n).model_class))
        raise ProjectionError(f"{where}: the {name} model does not take learned block-score projections "
                              f"(supported: {', '.join(supported)})")
    return name


def supports_projections_class(cls: type) -> bool:
    return "projections" in inspect.signature(cls.__call__).parameters


def model_info(model: nnx.Module, *, block_q: int = BLOCK_Q, block_k: int = BLOCK_K, pooling: str = "avg",
               hilbert: bool = False) -> ProjectionInfo:
    """The `ProjectionInfo` of projections for `model` with these selector blocks."""
    name = check_supported(model, "projections")
    layers, heads, head_dim = global_attention_shape(model)
    return ProjectionInfo(model=name, global_layers=layers, heads=heads, head_dim=head_dim, block_q=block_q,
                          block_k=block_k, pooling=pooling, hilbert=hilbert)


def identity_projections(info: ProjectionInfo) -> Projections:
    """Identity `W_q = W_k = I` for every layer and head: the training-free scores, through the projection path."""
    eye = np.broadcast_to(np.eye(info.head_dim, dtype=np.float32), info.shape).copy()
    return Projections(w_q=eye, w_k=eye.copy(), info=info)


def check_for_model(projections: Projections, model: nnx.Module, where: str = "projections") -> None:
    """ProjectionError naming the differences when `projections` were trained for another model/shape."""
    name = check_supported(model, where)
    layers, heads, head_dim = global_attention_shape(model)
    info = projections.info
    found = {"model": name, "global_layers": layers, "heads": heads, "head_dim": head_dim}
    wrong = [f"{key} {getattr(info, key)!r} (this model: {value!r})" for key, value in found.items()
             if getattr(info, key) != value]
    if wrong:
        raise ProjectionError(f"{where}: these projections were trained for another model: " + ", ".join(wrong))


# --------------------------------------------------------------------------------------------------
# Folders


def _orbax():
    import orbax.checkpoint as ocp

    return ocp


def _save_tree(path: Path, tree: Any) -> None:
    ocp = _orbax()
    with ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(path.absolute(), jax.tree.map(np.asarray, tree))
        checkpointer.wait_until_finished()


def _restore_tree(path: Path, target: Any) -> Any:
    ocp = _orbax()
    with ocp.StandardCheckpointer() as checkpointer:
        return checkpointer.restore(path.absolute(), target)


def write_projections_folder(folder: Path, projections: Projections, optimizer_state: Any = None,
                             history: dict[str, Any] | None = None) -> None:
    """Write the entries of a projections folder into the existing (temporary) `folder`."""
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "info": projections.info.to_dict(), "step": projections.step}
    (folder / METADATA).write_text(json.dumps(meta, indent=2))
    _save_tree(folder / WEIGHTS, {"w_q": projections.w_q, "w_k": projections.w_k})
    if optimizer_state is not None:
        _save_tree(folder / OPTIMIZER, optimizer_state)
    if history is not None:
        (folder / HISTORY).write_text(json.dumps(history, indent=1))


def save_projections(path: str | Path, projections: Projections, *, overwrite: bool = False) -> Path:
    """Write `projections` as a projections folder at `path` (atomic: the folder appears whole or not at all)."""
    if not isinstance(projections, Projections):
        raise TypeError(f"save_projections: expected Projections, got {type(projections).__name__}")
    path = Path(path)
    with atomic_directory(path, overwrite, ENTRIES, what="projections") as tmp:
        write_projections_folder(tmp, projections)
    return path


def checkpoint_folders(path: Path) -> list[tuple[int, Path]]:
    """Complete checkpoints `(step, folder)` of a training output folder, by step (temporaries are hidden)."""
    if not path.is_dir():
        return []
    found = []
    for entry in path.iterdir():
        match = STEP_PATTERN.match(entry.name)
        if match and entry.is_dir() and (entry / METADATA).exists():
            found.append((int(match.group(1)), entry))
    return sorted(found)


def resolve_folder(path: str | Path) -> Path:
    """The projections folder of `path`: itself, or the latest checkpoint of a training output folder."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"projections: {str(path)!r} does not exist")
    if (path / METADATA).exists():
        return path
    found = checkpoint_folders(path)
    if not found:
        raise ProjectionError(f"projections: {str(path)!r} is neither a projections folder ({METADATA} + {WEIGHTS}/) "
                              "nor a training output folder with step_*/ checkpoints")
    return found[-1][1]


def read_metadata(folder: Path) -> tuple[ProjectionInfo, int]:
    where = f"projections: {str(folder / METADATA)!r}"
    try:
        meta = json.loads((folder / METADATA).read_text())
    except (OSError, ValueError) as exc:
        raise ProjectionError(f"{where}: cannot read it ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ProjectionError(f"{where}: not a jaxsparse projections file (format {FORMAT!r} expected)")
    if meta.get("version") != FORMAT_VERSION:
        raise ProjectionError(f"{where}: format version {meta.get('version')!r}, this jaxsparse reads {FORMAT_VERSION}")
    step = meta.get("step", 0)
    if not isinstance(step, int) or step < 0:
        raise ProjectionError(f"{where}: step must be a non-negative int, got {step!r}")
    return ProjectionInfo.from_dict(meta.get("info"), where), step


def load_projections(path: str | Path, model: nnx.Module | None = None) -> Projections:
    """Projections from a folder of `save_projections` or a training output folder (its latest checkpoint).

    With `model`, projections trained for another model, global layer count, head count or head dim are
    refused (ProjectionError naming the differences).
    """
    folder = resolve_folder(path)
    info, step = read_metadata(folder)
    target = {name: jax.ShapeDtypeStruct(info.shape, np.float32) for name in ("w_q", "w_k")}
    try:
        tree = _restore_tree(folder / WEIGHTS, target)
    except Exception as exc:  # orbax's own errors (missing files, shapes that disagree with the metadata)
        raise ProjectionError(f"projections: cannot restore {str(folder / WEIGHTS)!r}: {exc}") from exc
    projections = Projections(w_q=np.asarray(tree["w_q"]), w_k=np.asarray(tree["w_k"]), info=info, step=step)
    if model is not None:
        check_for_model(projections, model)
    return projections


def flat_state(state: Any) -> dict[str, np.ndarray]:
    """An optax state as `{"00000": leaf, ...}` (orbax stores plain dicts; the structure comes from `init`)."""
    return {f"{i:05d}": np.asarray(leaf) for i, leaf in enumerate(jax.tree.leaves(jax.device_get(state)))}


def load_optimizer_state(folder: Path, like: Any) -> Any:
    """The optax state of a training checkpoint, in the structure (and shapes) of the fresh state `like`."""
    leaves, treedef = jax.tree.flatten(like)
    target = {f"{i:05d}": jax.ShapeDtypeStruct(np.shape(leaf), leaf.dtype) for i, leaf in enumerate(leaves)}
    try:
        flat = _restore_tree(folder / OPTIMIZER, target)
    except Exception as exc:  # orbax's own errors (missing files, other shapes)
        raise ProjectionError(f"projections: cannot restore the optimizer state of {str(folder)!r}: {exc}") from exc
    return jax.tree.unflatten(treedef, [jnp.asarray(flat[key]) for key in sorted(flat)])


def as_projections(value: Any, model: nnx.Module) -> Projections:
    """`Projections` from a folder path, a `Projections`, or a `{"w_q", "w_k"}` pytree, checked against `model`."""
    if isinstance(value, str | Path):
        return load_projections(value, model)
    if isinstance(value, Projections):
        check_for_model(value, model)
        return value
    if isinstance(value, dict) and set(value) == {"w_q", "w_k"}:
        info = model_info(model)
        projections = Projections(w_q=np.asarray(value["w_q"]), w_k=np.asarray(value["w_k"]), info=info)
        return projections
    raise TypeError(f"projections: expected a folder path, Projections or a dict with w_q and w_k, got "
                    f"{type(value).__name__}")
