"""Model registry: config classes, constructors and parameter-tree helpers by model name."""

from __future__ import annotations

import dataclasses
import importlib
import re
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    name: str
    module: str
    model_class: str
    config_class: str
    presets: dict[str, str]  # preset name -> factory function in the module ("" = default config)

    def load(self) -> Any:
        return importlib.import_module(self.module)

    def config_type(self) -> type:
        return getattr(self.load(), self.config_class)

    def model_type(self) -> type:
        return getattr(self.load(), self.model_class)

    def preset(self, name: str) -> Any:
        if name not in self.presets:
            raise ValueError(f"preset: expected one of {sorted(self.presets)} for {self.name}, got {name!r}")
        factory = self.presets[name]
        return getattr(self.load(), factory)() if factory else self.config_type()()


MODELS: dict[str, ModelSpec] = {
    "vggt": ModelSpec("vggt", "jaxsparse.models.vggt", "VGGT", "VGGTConfig", {"vggt-1b": "", "small": "small_config"}),
    "pi3": ModelSpec("pi3", "jaxsparse.models.pi3", "Pi3", "Pi3Config", {"pi3": "", "small": "small_config"}),
}


def spec(name: str) -> ModelSpec:
    if name not in MODELS:
        raise ValueError(f"model: expected one of {sorted(MODELS)}, got {name!r}")
    return MODELS[name]


def config_from_dict(name: str, data: dict[str, Any]) -> Any:
    return spec(name).config_type().from_dict(data)


def abstract_model(name: str, cfg: Any) -> nnx.Module:
    """The model with `jax.ShapeDtypeStruct` leaves: no parameter memory is allocated."""
    model_type = spec(name).model_type()
    return nnx.eval_shape(lambda: model_type(cfg, rngs=nnx.Rngs(0)))


def init_random(name: str, cfg: Any, seed: int = 0) -> nnx.Module:
    """Randomly initialized model; the initializer is jit-compiled (fast even for 1B params)."""
    model_type = spec(name).model_type()
    graphdef, _ = nnx.split(abstract_model(name, cfg))

    @jax.jit
    def init():
        return nnx.split(model_type(cfg, rngs=nnx.Rngs(seed)))[1]

    return nnx.merge(graphdef, init())


def _key(path: tuple) -> str:
    return ".".join(str(p) for p in path)


def flat_shapes(model: nnx.Module) -> dict[str, jax.ShapeDtypeStruct]:
    """Dotted parameter path -> shape/dtype of every parameter of a (possibly abstract) model."""
    _, state = nnx.split(model)
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(nnx.to_pure_dict(state))[0]:
        key = _key(tuple(getattr(p, "key", getattr(p, "idx", p)) for p in path))
        out[key] = jax.ShapeDtypeStruct(leaf.shape, leaf.dtype)
    return out


def _unflatten(flat: dict[str, Any]) -> dict:
    tree: dict = {}
    for key, value in flat.items():
        node = tree
        parts = [int(p) if re.fullmatch(r"\d+", p) else p for p in key.split(".")]
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return tree


def model_from_flat(name: str, cfg: Any, flat: dict[str, Any], dtype_cast: Callable | None = None) -> nnx.Module:
    """Model whose parameters are the arrays of `flat` (dotted path -> array), shapes checked."""
    model = abstract_model(name, cfg)
    expected = flat_shapes(model)
    missing = sorted(set(expected) - set(flat))
    unknown = sorted(set(flat) - set(expected))
    if missing or unknown:
        raise ValueError(f"parameters do not match the {name} model: missing {missing[:8]}, unknown {unknown[:8]}")
    for key, shape in expected.items():
        if tuple(flat[key].shape) != tuple(shape.shape):
            raise ValueError(f"parameter {key}: expected shape {tuple(shape.shape)}, got {tuple(flat[key].shape)}")
    graphdef, state = nnx.split(model)
    arrays = {k: jnp.asarray(np.asarray(v), jnp.float32) for k, v in flat.items()}
    nnx.replace_by_pure_dict(state, _unflatten(arrays))
    return nnx.merge(graphdef, state)
