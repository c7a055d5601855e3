"""Model registry (see `jaxsparse.models.base`) and parameter-tree helpers by model name.

Built-in models register themselves when this package is imported (bottom of this file).
"""

from __future__ import annotations

import functools
import re
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxsparse.models.base import _REGISTRY as MODELS  # name -> ModelSpec (the live registry)
from jaxsparse.models.base import (
    ForwardOptions,
    ModelConfig,
    ModelSpec,
    ReconstructionModel,
    names,
    preset,
    register,
    spec,
    spec_of,
    unregister,
)

__all__ = [
    "MODELS",
    "ForwardOptions",
    "ModelConfig",
    "ModelSpec",
    "ReconstructionModel",
    "abstract_loaded",
    "abstract_model",
    "config_from_dict",
    "flat_shapes",
    "init_random",
    "model_from_flat",
    "names",
    "preset",
    "register",
    "spec",
    "spec_of",
    "stacked_prefixes",
    "unregister",
]


def config_from_dict(name: str, data: dict[str, Any]) -> Any:
    return spec(name).config_class.from_dict(data)


def _abstract(model_type: type, cfg: Any) -> nnx.Module:
    return nnx.eval_shape(lambda: model_type(cfg, rngs=nnx.Rngs(0)))


@functools.lru_cache(maxsize=8)
def _abstract_split(model_type: type, cfg: Any) -> tuple[Any, nnx.State]:
    # Cached: tracing a constructor costs seconds (each RNG draw under the trace builds an error
    # message that walks the whole trace, quadratic in the number of layers), and one `reconstruct`
    # needs the abstract model three times (memory check, loading, the parameter layout).
    return nnx.split(_abstract(model_type, cfg))


def abstract_model(name: str, cfg: Any) -> nnx.Module:
    """The model with `jax.ShapeDtypeStruct` leaves: no parameter memory is allocated.

    A new module each call (callers may fill it); the traced construction is cached per (model
    class, config) when the config is hashable, as the frozen config dataclasses are."""
    model_type = spec(name).model_class
    try:
        hash(cfg)
    except TypeError:
        return _abstract(model_type, cfg)
    graphdef, state = _abstract_split(model_type, cfg)
    # The state's leaves are Variables: copy them, or the modules handed out would share parameters.
    return nnx.merge(graphdef, jax.tree.map(lambda leaf: leaf, state))


def init_random(name: str, cfg: Any, seed: int = 0) -> nnx.Module:
    """Randomly initialized model for benchmarks and smoke tests (not the training init).

    Parameters are drawn on the host per leaf, by role: kernels N(0, 1/fan_in), biases 0, norm
    scales 1, LayerScale gammas and special tokens at their usual small values. This avoids tracing
    and compiling the constructor, which takes minutes for the 1B models.
    """
    rng = np.random.default_rng(seed)
    abstract = abstract_model(name, cfg)
    stacked = stacked_prefixes(abstract)
    flat = {}
    for key, shape in flat_shapes(abstract).items():
        flat[key] = _random_leaf(key, tuple(shape.shape), key.startswith(stacked), rng)
    adjust = spec(name).adjust_random_init
    if adjust is not None:
        flat = adjust(flat)
    return model_from_flat(name, cfg, flat)


def stacked_prefixes(model: nnx.Module) -> tuple[str, ...]:
    """Dotted path prefixes (with a trailing dot) of the stacked modules made by `layers.create_stack`:
    their parameters carry a leading layer axis."""
    prefixes = []
    for path, node in nnx.iter_graph(model):
        if isinstance(node, nnx.Module) and getattr(node, "stacked_layers", None) is not None and path:
            prefixes.append(_key(path) + ".")
    return tuple(prefixes)


def _random_leaf(key: str, shape: tuple[int, ...], stacked: bool, rng: np.random.Generator) -> np.ndarray:
    leaf = key.rsplit(".", 1)[-1]
    if leaf == "scale":
        return np.ones(shape, np.float32)
    if leaf == "bias":
        return np.zeros(shape, np.float32)
    if leaf == "gamma":
        return np.full(shape, 0.1, np.float32)
    if leaf == "kernel":
        per_layer = shape[1:] if stacked else shape  # Linear [in, out] / Conv HWIO: fan-in = all but the last
        fan_in = int(np.prod(per_layer[:-1]))
        return (rng.standard_normal(shape, np.float32) / np.sqrt(fan_in)).astype(np.float32)
    return (rng.standard_normal(shape, np.float32) * 0.02).astype(np.float32)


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


def low_precision_weights(model: nnx.Module) -> dict[str, Any]:
    """Dotted path -> dtype of the weights (Linear / Conv kernels and biases) of layers that compute in
    bfloat16 or float16: they are kept in that dtype once, at load, instead of being cast on every call
    (what the compute would do anyway). Norms, tokens and float32 heads keep their float32 values."""
    low = {jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16)}
    out = {}
    for path, node in nnx.iter_graph(model):
        if isinstance(node, nnx.Linear | nnx.Conv | nnx.ConvTranspose) and node.dtype is not None:
            if jnp.dtype(node.dtype) in low:
                for leaf in ("kernel", "bias"):
                    if getattr(node, leaf, None) is not None:
                        out[_key(tuple(path) + (leaf,))] = jnp.dtype(node.dtype)
    return out


def abstract_loaded(name: str, cfg: Any) -> tuple[Any, nnx.State]:
    """(graph definition, abstract state) of the model as `model_from_flat` holds it: the weights of
    bfloat16 / float16 layers in that dtype, everything else float32. Nothing is allocated."""
    model = abstract_model(name, cfg)
    compute = low_precision_weights(model)
    graphdef, state = nnx.split(model)
    leaves = {k: jax.ShapeDtypeStruct(s.shape, compute.get(k, s.dtype)) for k, s in flat_shapes(model).items()}
    nnx.replace_by_pure_dict(state, _unflatten(leaves))
    return graphdef, state


def model_from_flat(name: str, cfg: Any, flat: dict[str, Any]) -> nnx.Module:
    """Model whose parameters are the arrays of `flat` (dotted path -> float32 array), shapes checked;
    weights of bfloat16 / float16 layers are stored in that dtype (`low_precision_weights`)."""
    model = abstract_model(name, cfg)
    expected = flat_shapes(model)
    missing = sorted(set(expected) - set(flat))
    unknown = sorted(set(flat) - set(expected))
    if missing or unknown:
        raise ValueError(f"parameters do not match the {name} model: missing {missing[:8]}, unknown {unknown[:8]}")
    for key, shape in expected.items():
        if tuple(flat[key].shape) != tuple(shape.shape):
            raise ValueError(f"parameter {key}: expected shape {tuple(shape.shape)}, got {tuple(flat[key].shape)}")
    compute = low_precision_weights(model)
    graphdef, state = nnx.split(model)
    arrays = {k: jnp.asarray(np.asarray(v), compute.get(k, jnp.float32)) for k, v in flat.items()}
    nnx.replace_by_pure_dict(state, _unflatten(arrays))
    return nnx.merge(graphdef, state)


# built-in models: importing them registers them
from jaxsparse.models import mapanything, pi3, vggt  # noqa: E402, F401
