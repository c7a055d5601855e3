"""The model contract: config base class with presets, forward options, and the model registry.

Every model file (`jaxsparse/models/<name>.py`) defines a config (a frozen dataclass deriving from
`ModelConfig`, presets as classmethods marked with `@preset`), an `nnx.Module` implementing the
`ReconstructionModel` protocol, and registers a `ModelSpec` at import. `jaxsparse.api` and the CLI
talk only to this protocol and to the registry; a new model is one new file plus its conversion rules.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable
from typing import Any, ClassVar, Protocol, runtime_checkable

import jax
import numpy as np

from jaxsparse import parallel
from jaxsparse.analysis.capture import CaptureConfig
from jaxsparse.attention import DENSE, SparseConfig, layer_mode
from jaxsparse.deprecation import warn_once
from jaxsparse.sharding import SEQUENCE_PARALLEL

# --------------------------------------------------------------------------------------------------
# Configs


def preset(name: str, *, default: bool = False) -> Callable:
    """Mark a config classmethod as the preset `name` (`default=True`: the preset used when none is named).

    Use under `@classmethod`: `@classmethod` / `@preset("small")` / `def small(cls): ...`.
    """

    def mark(fn: Callable) -> Callable:
        fn.preset_name = name
        fn.preset_default = default
        return fn

    return mark


def _build(tp: Any, value: Any, where: str) -> Any:
    """`value` (from JSON) as an instance of the annotated type `tp`: nested dataclasses, tuples, optionals."""
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(tp) if a is not type(None)]
        return _build(options[0], value, where) if len(options) == 1 else value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ValueError(f"config {where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return config_from_dict(tp, value, where)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_build(args[0], v, where) for v in value)
        return tuple(_build(a, v, where) for a, v in zip(args, value, strict=True))
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def config_from_dict(cls: type, data: dict[str, Any], where: str = "") -> Any:
    """Instance of the dataclass `cls` from a (JSON) mapping; unknown keys are an error naming them,
    missing keys take the field defaults."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"config {where or cls.__name__}: unknown entries {unknown} for {cls.__name__}")
    kwargs = {k: _build(hints[k], v, f"{where}.{k}" if where else k) for k, v in data.items()}
    return cls(**kwargs)


class ModelConfig:
    """Mixin for model configs (frozen dataclasses): generic `from_dict` / `to_dict` and presets."""

    # entries absent from configs saved by older versions, with the value they meant
    legacy_defaults: ClassVar[dict[str, Any]] = {}

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Any:
        data = {**cls.legacy_defaults, **data}
        return config_from_dict(cls, data)

    @classmethod
    def presets(cls) -> dict[str, Callable[[], Any]]:
        """Preset name -> factory, the default preset first."""
        found = []
        for klass in reversed(cls.__mro__):
            for attr in vars(klass).values():
                fn = getattr(attr, "__func__", None)
                if fn is not None and hasattr(fn, "preset_name"):
                    found.append((not fn.preset_default, fn.preset_name, getattr(cls, fn.__name__)))
        found.sort(key=lambda item: item[0])
        return {name: factory for _, name, factory in found}


# --------------------------------------------------------------------------------------------------
# Forward options


@dataclasses.dataclass(frozen=True)
class ForwardOptions:
    """Static (hashable) options of one compiled forward pass.

    Traced arrays enter only as the sparsity config's selection rule, inside the compiled forward
    (`with_selection`); it takes no part in equality or hashing, and `program()` drops rho and tau
    from the key, so one program serves every sparsity ratio and CDF threshold.

    sparse: the sparsity policy of the global layers (None, or a dense config, = dense attention; a dense
        config is stored as None, so every spelling of "dense" shares one program).
    keep_all_layers: also return every intermediate the parity tests compare (upstream names).
    capture: attention analyses of chosen global layers computed inside the forward (output
        `attention_capture`, see `jaxsparse.analysis.capture`); None = none.
    skip_layers: global layers to skip (the whole global block is the identity; frame blocks run;
        a head reading a skipped layer gets its input). None = no skip code path; `()` runs the skip
        path with nothing skipped. `jaxsparse.analysis.layer_skips` builds the paper's patterns.
    mesh: a 1-D `jax.sharding.Mesh` with the axis "frames" (`jaxsparse.sharding.frames_mesh`): frames split
        over its devices, global attention sequence-parallel (`jaxsparse.parallel`); None = one device, the
        unsharded program. What a mesh does not run (capture, learned projections, some ablations) is refused
        here, by `parallel.check_supported`.
    sequence_parallel: the global-attention variant with a mesh, "allgather" (K/V all-gathered, O(T)
        memory per device) or "ring" (K/V shards passed around, O(T / devices)); `reconstruct` resolves
        "auto" by the memory estimate before it gets here.

    Validated here, once; a model call takes them as `model(images, options=...)`.
    """

    sparse: SparseConfig | None = None
    keep_all_layers: bool = False
    capture: CaptureConfig | None = None
    skip_layers: tuple[int, ...] | None = None
    mesh: Any = None
    sequence_parallel: str = "allgather"

    def __post_init__(self):
        if self.sparse is not None and not isinstance(self.sparse, SparseConfig):
            raise TypeError(f"ForwardOptions: sparse must be a SparseConfig or None, got {type(self.sparse).__name__}")
        if layer_mode(self.sparse) == DENSE:
            object.__setattr__(self, "sparse", None)  # one compiled program for every dense spelling
        object.__setattr__(self, "keep_all_layers", bool(self.keep_all_layers))
        if self.capture is not None and not isinstance(self.capture, CaptureConfig):
            raise TypeError(
                f"ForwardOptions: capture must be a CaptureConfig or None, got {type(self.capture).__name__}"
            )
        if self.skip_layers is not None:
            skips = tuple(self.skip_layers) if isinstance(self.skip_layers, list | tuple) else None
            if skips is None or not all(isinstance(i, int | np.integer) and not isinstance(i, bool) and i >= 0
                                        for i in skips):
                raise ValueError(f"ForwardOptions: skip_layers must be None or a tuple of non-negative ints, "
                                 f"got {self.skip_layers!r}")
            object.__setattr__(self, "skip_layers", tuple(sorted({int(i) for i in skips})))
        if self.sequence_parallel not in SEQUENCE_PARALLEL:
            raise ValueError(f"sequence_parallel: expected one of {SEQUENCE_PARALLEL}, got {self.sequence_parallel!r}")
        if self.mesh is not None:
            self.parallel  # noqa: B018 -- validates the mesh
            parallel.check_supported(self.sparse, capture=self.capture)

    def program(self) -> ForwardOptions:
        """The options one compiled program serves: the sparsity config's `program()` (rho and tau traced)."""
        return self if self.sparse is None else dataclasses.replace(self, sparse=self.sparse.program())

    def selection(self) -> Any:
        """The `SelectionRule` (rho, tau) the program of these options takes as data, or None when dense."""
        return None if self.sparse is None else self.sparse.selection()

    def with_selection(self, rule: Any) -> ForwardOptions:
        """These options selecting with `rule` (traced inside the compiled forward); None: unchanged."""
        if rule is None or self.sparse is None:
            return self
        return dataclasses.replace(self, sparse=self.sparse.with_rule(rule))

    @property
    def parallel(self) -> parallel.SequenceParallel | None:
        """The `jaxsparse.parallel.SequenceParallel` of `mesh` and `sequence_parallel` (None without a mesh)."""
        if self.mesh is None:
            return None
        return parallel.SequenceParallel(self.mesh, self.sequence_parallel)

    @classmethod
    def resolve(cls, options: ForwardOptions | None, sparse: SparseConfig | None = None,
                keep_all_layers: bool = False, *, where: str = "model") -> ForwardOptions:
        """`options` if given (the contract's spelling), else the options of the older `sparse` /
        `keep_all_layers` arguments, which warn once (for one release) with what to write instead."""
        return cls.of_call(options, (), {"sparse": sparse, "keep_all_layers": keep_all_layers}
                           if sparse is not None or keep_all_layers else {}, where)

    @classmethod
    def of_call(cls, options: ForwardOptions | None, legacy: tuple = (), legacy_keywords: dict[str, Any] | None = None,
                where: str = "model") -> ForwardOptions:
        """The options of a model call `model(images, options=...)`. The older spelling, `sparse` and
        `keep_all_layers` as positional (`legacy`) or keyword (`legacy_keywords`) arguments, still works for one
        release and warns once, naming the options to pass instead; beside `options` it is an error."""
        keywords = dict(legacy_keywords or {})
        unknown = sorted(set(keywords) - set(LEGACY_FORWARD_ARGUMENTS))
        if unknown or len(legacy) > len(LEGACY_FORWARD_ARGUMENTS):
            raise TypeError(f"{where}: unexpected arguments {unknown or list(legacy)}; pass "
                            "options=ForwardOptions(...)")
        for name, value in zip(LEGACY_FORWARD_ARGUMENTS, legacy, strict=False):
            if name in keywords:
                raise TypeError(f"{where}: {name} given twice")
            keywords[name] = value
        if options is not None and not isinstance(options, ForwardOptions):
            raise TypeError(f"options: expected a ForwardOptions, got {type(options).__name__}")
        if keywords:
            if options is not None:
                raise TypeError(f"{where}: give options= alone ({', '.join(sorted(keywords))} are fields of its "
                                "ForwardOptions)")
            spelled = ", ".join(f"{name}=..." for name in LEGACY_FORWARD_ARGUMENTS if name in keywords)
            warn_once(f"{where}: {spelled} is the older spelling of a model call; pass options=ForwardOptions("
                      f"{spelled}) (jaxsparse.models.ForwardOptions); the older one is accepted for one release",
                      stacklevel=3)
            return cls(**keywords)
        return cls() if options is None else options


# the older spelling of a model call's options: `model(images, sparse, keep_all_layers)` (see `of_call`)
LEGACY_FORWARD_ARGUMENTS = ("sparse", "keep_all_layers")


# --------------------------------------------------------------------------------------------------
# The protocol and the registry


@runtime_checkable
class ReconstructionModel(Protocol):
    """What every registered model implements (see docs/architecture.md)."""

    name: ClassVar[str]
    cfg: Any

    @property
    def patch_size(self) -> int: ...

    def preprocess(self, images: Any, mode: str | None = None) -> Any:
        """Host: paths / arrays -> `jaxsparse.images.Preprocessed` (mode None = upstream default)."""

    def prepare_inputs(self, prepared: Any, **inputs: Any) -> dict[str, jax.Array]:
        """Host: validate optional per-call inputs and map them through the preprocessing (batch axis added)."""

    def token_count(self, frames: int, image_hw: tuple[int, int]) -> int:
        """Tokens of one global-attention sequence for `frames` images of `image_hw`."""

    def __call__(self, images: jax.Array, *, options: ForwardOptions | None = None, **inputs: Any) -> dict[str, Any]:
        """images `[B, S, H, W, 3]` in [0, 1] -> raw upstream outputs + `attention_stats`; `options` carries
        everything static of the forward (sparsity, capture, skips, mesh), `ForwardOptions.of_call` reads it."""

    def to_reconstruction(self, outputs: dict[str, Any], image_hw: tuple[int, int]) -> dict[str, Any]:
        """Inside the forward's jit: raw outputs -> batch-first `Reconstruction` fields."""


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """A registered model: its class, config class, and what a user needs to get weights."""

    name: str
    model_class: type
    config_class: type
    checkpoint_help: str
    # flat {dotted path: array} -> flat: keeps a randomly initialised model's outputs usable (demos)
    adjust_random_init: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None
    # upstream's export filters by target ("cloud", "colmap"): the fields of `jaxsparse.export.PointFilter`
    export_defaults: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    # `jaxsparse reconstruct --inputs PATH`: a file or folder of per-view inputs -> `prepare_inputs` keyword
    # arguments (None: the model takes none)
    read_inputs: Callable[[str], dict[str, Any]] | None = None

    def __post_init__(self):
        if getattr(self.model_class, "name", None) != self.name:
            raise ValueError(f"ModelSpec {self.name!r}: {self.model_class.__name__}.name must be {self.name!r}")
        if not issubclass(self.config_class, ModelConfig):
            raise TypeError(f"ModelSpec {self.name!r}: the config class must derive from ModelConfig")
        if not self.config_class.presets():
            raise ValueError(f"ModelSpec {self.name!r}: {self.config_class.__name__} defines no @preset")

    @property
    def presets(self) -> tuple[str, ...]:
        return tuple(self.config_class.presets())

    @property
    def default_preset(self) -> str:
        return self.presets[0]

    def preset(self, name: str | None = None) -> Any:
        """The config of preset `name` (None: the default preset)."""
        factories = self.config_class.presets()
        name = self.default_preset if name is None else name
        if name not in factories:
            raise ValueError(f"preset: expected one of {sorted(factories)} for {self.name}, got {name!r}")
        return factories[name]()

    def config_type(self) -> type:
        return self.config_class


_REGISTRY: dict[str, ModelSpec] = {}


def register(spec: ModelSpec) -> ModelSpec:
    """Add a model to the registry (a model file calls this at import); re-registering a name replaces it."""
    if not isinstance(spec, ModelSpec):
        raise TypeError(f"register: expected a ModelSpec, got {type(spec).__name__}")
    _REGISTRY[spec.name] = spec
    return spec


def unregister(name: str) -> None:
    _REGISTRY.pop(name, None)


def names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def spec(name: str) -> ModelSpec:
    if name not in _REGISTRY:
        raise ValueError(f"model: expected one of {sorted(_REGISTRY)}, got {name!r}")
    return _REGISTRY[name]


def spec_of(module: Any) -> ModelSpec:
    """The spec of a model object (an instance of a registered model class)."""
    for entry in _REGISTRY.values():
        if type(module) is entry.model_class:
            return entry
    raise TypeError(f"model: expected a jaxsparse model from load_model, got {type(module).__name__}")
