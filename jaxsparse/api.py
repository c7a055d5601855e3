"""Public API: `load_model`, `reconstruct` (images -> cameras, depth and points) and `track`.

Talks to models only through the registry and the model contract (`jaxsparse.models.base`): the
model preprocesses its images, validates its extra inputs, runs its forward and maps its raw outputs
to `Reconstruction` fields, all geometry inside the one compiled program. Mapping back to the
original images' pixels happens here, in NumPy.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxsparse import hub, memory, models, sharding
from jaxsparse.attention import SPARSE, SparseConfig, layer_mode, parse_sparsity
from jaxsparse.models import ForwardOptions
from jaxsparse.reconstruction import Reconstruction, Tracks

__all__ = ["ForwardProgram", "compiled_forward", "load_model", "lower_forward", "parse_sparsity", "reconstruct",
           "run_model", "selection_config", "sparse_config", "track"]


COMPUTE_DTYPES = ("auto", "float32", "bfloat16", "float16", "float64")


def load_model(
    checkpoint: str | os.PathLike | None = None,
    *,
    model: str | None = None,
    preset: str | None = None,
    seed: int = 0,
    dtype: str | None = None,
    config: Any = None,
    head_dtype: str | None = None,
) -> nnx.Module:
    """The ready Flax NNX model.

    checkpoint: a folder written by `jaxsparse convert`; a Hugging Face model name ("facebook/VGGT-1B",
    "yyfz233/Pi3", "facebook/map-anything", "org/name@revision", "hf://org/name/file"), downloaded and
    converted on first use into jaxsparse's cache (`jaxsparse.hub`); or None with `preset` (e.g. "small",
    "vggt-1b", "pi3") or `config` for randomly initialized weights (benchmarks and smoke tests only).
    model: the expected architecture (a registered name, `jaxsparse.models.names()`); a checkpoint of
        another model is an error. Required for a hub repo jaxsparse does not know.
    config: a model config object: the architecture of random weights, or the one a hub checkpoint
        is converted to (default: the released model's); a converted folder carries its own.
    dtype: compute dtype override ("float32", "bfloat16", "float64"); layers computing in bfloat16 keep their
        weights in bfloat16 (norms, tokens and float32 heads stay float32). "auto" is
        `jaxsparse.precision.auto_dtype` (bfloat16 on GPU/TPU and on AMX-BF16 CPUs under jax 0.10.x).
    head_dtype: override of the heads' dtype for models that have one (VGGT, pi3): "float32" (upstream under
        CUDA autocast, the default) or "bfloat16" (upstream under CPU autocast).
    """
    from jaxsparse.convert import ConversionError, load_converted

    if dtype is not None and dtype not in COMPUTE_DTYPES:
        raise ValueError(f"dtype: expected one of {COMPUTE_DTYPES} (or None for the config's), got {dtype!r}")
    if head_dtype is not None and head_dtype not in COMPUTE_DTYPES:
        raise ValueError(f"head_dtype: expected one of {COMPUTE_DTYPES} (or None for the config's), got {head_dtype!r}")

    def with_dtypes(cfg: Any, name: str) -> Any:
        if dtype is not None:
            cfg = dataclasses.replace(cfg, dtype=dtype)
        if head_dtype is not None:
            if not any(f.name == "head_dtype" for f in dataclasses.fields(cfg)):
                raise ValueError(f"head_dtype: the {name} model has no separate head dtype")
            cfg = dataclasses.replace(cfg, head_dtype=head_dtype)
        return cfg
    if not isinstance(seed, int | np.integer) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
    if checkpoint is None:
        spec = models.spec(model or "vggt")
        if preset is None and config is None:
            raise ValueError(f"checkpoint: none given for {spec.name}; {spec.checkpoint_help}")
        if preset is not None and config is not None:
            raise ValueError("preset / config: give at most one")
        cfg = spec.preset(preset) if config is None else config
        if not isinstance(cfg, spec.config_type()):
            raise ValueError(f"config: expected a {spec.config_type().__name__} for {spec.name}, got {cfg!r}")
        cfg = with_dtypes(cfg, spec.name)
        return models.init_random(spec.name, cfg, seed)
    if model is not None:
        models.spec(model)  # a clear error for an unknown name
    if hub.is_hub_name(checkpoint):
        resolved = hub.resolve(checkpoint, model=model, cfg=config)
        checkpoint, model = resolved.path, resolved.model
    elif config is not None:
        raise ValueError(f"config: only for random weights or a Hugging Face checkpoint; {str(checkpoint)!r} "
                         "carries its own config.json")
    path = Path(checkpoint)
    if not path.exists():
        help_text = models.spec(model).checkpoint_help if model is not None else ""
        raise FileNotFoundError(f"checkpoint: {str(path)!r} does not exist" + (f"; {help_text}" if help_text else ""))
    try:
        name, cfg, flat = load_converted(path, expect_model=model)
    except ConversionError as exc:
        raise ValueError(str(exc)) from exc
    return models.model_from_flat(name, with_dtypes(cfg, name), flat)


# --------------------------------------------------------------------------------------------------
# The compiled forward: one jitted function for every model, one compile cache


@functools.partial(jax.jit, static_argnames=("graphdef", "options", "fields"))
def _forward(graphdef: nnx.GraphDef, state: nnx.State, images: jax.Array, inputs: dict[str, jax.Array],
             selection: Any, *, options: ForwardOptions, fields: bool) -> dict[str, Any]:
    model = nnx.merge(graphdef, state)
    outputs = model(images, options=options.with_selection(selection), **inputs)
    if not fields:
        return outputs
    result = model.to_reconstruction(outputs, tuple(images.shape[2:4]))
    result["attention_stats"] = outputs["attention_stats"]
    return result


def _options(options: ForwardOptions | SparseConfig | None) -> ForwardOptions:
    return options if isinstance(options, ForwardOptions) else ForwardOptions(sparse=options)


def lower_forward(model: nnx.Module | tuple[nnx.GraphDef, nnx.State], images: jax.Array | jax.ShapeDtypeStruct,
                  options: ForwardOptions | SparseConfig | None = None, inputs: dict[str, jax.Array] | None = None,
                  *, fields: bool = False) -> jax.stages.Lowered:
    """The forward of `model` (or its `nnx.split` pair, abstract states included) on `images` `[B, S, H, W, 3]`
    lowered for XLA (`.compile()`, `.as_text()`), as `compiled_forward` compiles it: one program for every rho
    and tau of `options`; the program's arguments are `(state, images, inputs, options.selection())`. With
    `options.mesh`, give `images` and the state already placed (or as ShapeDtypeStructs with shardings)."""
    options = _options(options)
    graphdef, state = model if isinstance(model, tuple) else nnx.split(model)
    return _forward.lower(graphdef, state, images, {} if inputs is None else dict(inputs), options.selection(),
                          options=options.program(), fields=fields)


class ForwardProgram:
    """A compiled forward bound to one sparsity rule: `program(state, images, inputs)` -> outputs.

    `compiled` is the XLA executable (memory analysis, HLO), shared by every rule of the program;
    `selection` the bound `SelectionRule` (None when dense).
    """

    def __init__(self, compiled: Callable, selection: Any, place: Callable | None = None):
        self.compiled, self.selection, self._place = compiled, selection, place

    def __getattr__(self, name: str) -> Any:  # the executable's own (as_text, memory_analysis, cost_analysis)
        return getattr(self.__dict__["compiled"], name)

    def __call__(self, state: nnx.State, images: jax.Array, inputs: dict[str, jax.Array] | None = None) -> Any:
        inputs = {} if inputs is None else inputs
        if self._place is None:
            return self.compiled(state, images, inputs, self.selection)
        return sharding.gather(self.compiled(state, *self._place(images, inputs, self.selection)))


_COMPILED: collections.OrderedDict[tuple, Any] = collections.OrderedDict()
_CACHE_SIZE = 16


def _signature(tree: Any) -> tuple:
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((tuple(np.shape(x)), str(getattr(x, "dtype", type(x)))) for x in leaves)


def compiled_forward(
    model: nnx.Module,
    images: jax.Array,
    options: ForwardOptions | SparseConfig | None = None,
    inputs: dict[str, jax.Array] | None = None,
    *,
    fields: bool = False,
    before_compile: Callable[[], None] | None = None,
) -> tuple[ForwardProgram, nnx.State, bool]:
    """(compiled forward, the model's state, whether it was compiled now).

    The compiled function takes `(state, images, inputs)` and returns the model's raw outputs, or with
    `fields` its `to_reconstruction` fields plus `attention_stats`. One process-wide cache, keyed by
    (graph definition, the options' program, shapes and dtypes of parameters and inputs): rho and tau
    are data, so a sparsity sweep compiles once (dense, rho = 0, is its own program). `options` may be a
    `SparseConfig` for the common case. `before_compile` is called just before a compile (not for a
    cached program). With `options.mesh` the returned state is replicated over the mesh and the
    function places images (frames split) and inputs itself.
    """
    options = _options(options)
    inputs = {} if inputs is None else dict(inputs)
    graphdef, state = nnx.split(model)
    program, selection = options.program(), options.selection()
    key = (graphdef, program, fields, _signature(state), _signature((images, inputs, selection)))
    if options.mesh is not None:
        state = sharding.place(state, sharding.replicated(options.mesh))
    place = None if options.mesh is None else _placement(options.mesh)
    with _COMPILED_LOCK:
        compiled = _COMPILED.get(key)
        if compiled is not None:
            _COMPILED.move_to_end(key)
            return ForwardProgram(compiled, selection, place), state, False
    if before_compile is not None:
        before_compile()
    arguments = (images, inputs, selection) if place is None else place(images, inputs, selection)
    compiled = _forward.lower(graphdef, state, *arguments, options=program, fields=fields).compile()
    with _COMPILED_LOCK:
        _COMPILED[key] = compiled
        while len(_COMPILED) > _CACHE_SIZE:
            _COMPILED.popitem(last=False)
    return ForwardProgram(compiled, selection, place), state, True


_COMPILED_LOCK = threading.Lock()


def _placement(mesh: Any) -> Callable:
    """Places images (frames split over `mesh`), inputs and the selection rule (replicated); a no-op when
    they already are."""
    frames, everywhere = sharding.frames_sharding(mesh, 1), sharding.replicated(mesh)

    def place(images, inputs, selection):
        return jax.device_put(images, frames), *sharding.place((inputs, selection), everywhere)

    return place


def run_model(model: nnx.Module, images: Any, sparse: SparseConfig | ForwardOptions | None = None,
              **inputs: Any) -> dict[str, Any]:
    """Raw outputs of the compiled forward on `images [B, S, H, W, 3]` in [0, 1] (cached compilation)."""
    images = jnp.asarray(images)
    compiled, state, _ = compiled_forward(model, images, sparse, inputs)
    return compiled(state, images, inputs)


def selection_config(sparsity: float | SparseConfig | None, cdf_threshold: float | None = None,
                     backend: str = "auto", layers: tuple[int, ...] | None = None) -> SparseConfig:
    """The one `SparseConfig` of a run, built (and validated) once from the user-facing knobs: `sparsity` a
    rho (None: the CDF rule alone) with the other knobs, or a whole `SparseConfig` given as `sparsity`
    (then the other knobs must stay at their defaults). May be dense (`is_dense`)."""
    if isinstance(sparsity, SparseConfig):
        given = {name: value for name, value, default in (("cdf_threshold", cdf_threshold, None),
                                                          ("backend", backend, "auto"), ("sparse_layers", layers, None))
                 if value != default}
        if given:
            raise ValueError(f"{', '.join(given)}: given beside a SparseConfig as sparsity; set them in the config")
        return sparsity
    return SparseConfig(sparsity=sparsity, cdf_threshold=cdf_threshold, backend=backend, layers=layers)


def sparse_config(sparsity: float | SparseConfig | None, cdf_threshold: float | None = None, backend: str = "auto",
                  layers: tuple[int, ...] | None = None) -> SparseConfig | None:
    """The `SparseConfig` of the user-facing knobs (`selection_config`), or None for the dense model."""
    config = selection_config(sparsity, cdf_threshold, backend, layers)
    return config if layer_mode(config) == SPARSE else None


# --------------------------------------------------------------------------------------------------
# reconstruct / track


def _with_projections(sparse: SparseConfig | None, projections: Any, module: nnx.Module
                      ) -> tuple[SparseConfig, dict[str, jax.Array]]:
    """The sparsity config scoring with learned projections (their blocks), and their weights pytree."""
    from jaxsparse.projections import as_projections

    if sparse is None:
        raise ValueError("projections: given, but the run is dense (sparsity 0 selects every block); pass a "
                         "sparsity > 0 to use learned block scores")
    loaded = as_projections(projections, module)
    info = loaded.info
    sparse = dataclasses.replace(sparse, projections=True, block_q=info.block_q, block_k=info.block_k,
                                 pooling=info.pooling, hilbert=info.hilbert)
    return sparse, loaded.weights()


def _resolve_model(model: str | nnx.Module, checkpoint: str | os.PathLike | nnx.Module | None) -> nnx.Module:
    if isinstance(checkpoint, nnx.Module):
        return checkpoint
    if isinstance(model, nnx.Module):
        return model
    if not isinstance(model, str) or model not in models.names():
        raise ValueError(
            f"model: expected one of {sorted(models.names())} or a model from load_model, got {model!r}"
        )
    if checkpoint is None:
        raise ValueError(f"checkpoint: none given for {model}; {models.spec(model).checkpoint_help}")
    return load_model(checkpoint, model=model)


def reconstruct(
    images: Any,
    sparsity: float | SparseConfig | None = 0.5,
    cdf_threshold: float | None = None,
    model: str | nnx.Module = "vggt",
    checkpoint: str | os.PathLike | nnx.Module | None = None,
    backend: str = "auto",
    preprocess: str | None = None,
    sparse_layers: tuple[int, ...] | None = None,
    query_points: Any = None,
    progress: Callable[[str, float], None] | None = None,
    notice: Callable[[str], None] | None = None,
    projections: Any = None,
    mesh: Any = None,
    sequence_parallel: str = "auto",
    **inputs: Any,
) -> Reconstruction:
    """Reconstruct cameras, depth and points of one scene with block-sparse global attention.

    images: a directory, a list of image paths, or an array `[S, H, W, 3]` (uint8, or float in
        [0, 1]); grayscale and RGBA are converted to RGB (alpha composited onto white).
    sparsity: rho, the fraction of patch key blocks each query block skips. The default 0.5 lies in
        the paper's near-lossless range (about 50% sparsity matched dense accuracy on its
        benchmarks); 0 runs the dense model. Or a whole `jaxsparse.SparseConfig` (selector, blocks,
        backend, layers, ...), which the next knobs then must not repeat. Every rho and tau of a config
        family shares one compiled program: a sweep compiles once (and once more for dense).
    cdf_threshold: tau; keep also the largest prefix of score-sorted blocks with mass <= tau.
    model: a registered model name ("vggt", "pi3", ...) or a model object from `load_model` (then no
        reload, no recompile).
    checkpoint: a folder from `jaxsparse convert` (or a model object).
    backend: sparse kernel, "auto" (on GPU mosaic_gpu on Hopper, else pallas, each only once its probe passed,
        else gather; tpu_pallas on TPU; gather on CPU) | "gather" | "masked" | "pallas" | "mosaic_gpu" |
        "tpu_pallas".
    preprocess: None = the model's upstream default ("crop" for VGGT, π³'s "resize"); VGGT also
        "pad"; "none" for arrays already at multiples of the patch size.
    sparse_layers: indices of the global layers made sparse (None = all, as the paper).
    query_points: optional `[N, 2]` (x, y) pixels of the first input image (pixel centres at
        integers) to track through all frames in the same forward pass (VGGT); see `track`.
    progress: called as `progress(stage, seconds)` after "preprocess", "compile" and "run".
    notice: called with a one-line message before a step that may take long (a compile).
    projections: learned block-score projections (a folder from `jaxsparse train-projections` /
        `save_projections`, or `jaxsparse.projections.Projections`) scoring the blocks instead of the
        training-free rule; their blocks (block_q, block_k, pooling) are used. Projections trained for
        another model, layer or head count are refused.
    mesh: a 1-D `jax.sharding.Mesh` with the axis "frames" (`jaxsparse.sharding.frames_mesh(N)`): frames
        split over its devices (the frame count must divide by them); None = one device.
    sequence_parallel: with a mesh, the global-attention variant: "allgather" (K/V all-gathered), "ring"
        (K/V passed around the devices, per-device memory falling with the device count) or "auto" (the
        memory estimate picks "allgather" when it fits, else "ring").
    inputs: further model inputs (see the model's `prepare_inputs`).
    """
    report = progress or (lambda stage, seconds: None)
    clock = time.perf_counter()
    selection = selection_config(sparsity, cdf_threshold, backend, sparse_layers)  # the run's one config
    module = _resolve_model(model, checkpoint)
    name = models.spec_of(module).name
    sparse = selection if layer_mode(selection) == SPARSE else None
    if projections is not None:
        sparse, learned = _with_projections(sparse, projections, module)
    # built (and checked) before any work: what a mesh cannot run is refused here; "auto" picks its variant below
    options = ForwardOptions(sparse=sparse, mesh=mesh)
    prepared = module.preprocess(images, preprocess)
    if query_points is not None:
        inputs["query_points"] = query_points
    device_inputs = module.prepare_inputs(prepared, **inputs)
    if projections is not None:
        device_inputs["projections"] = learned
    # Before compiling: Linux kills an over-committed process without an exception.
    devices = 1
    if mesh is not None:
        devices = sharding.mesh_devices(mesh)
        sharding.check_frames(len(prepared), devices)
    needed = memory.check(module.cfg, len(prepared), prepared.image_size_hw, options.sparse,
                          tracking="query_points" in device_inputs, devices=devices,
                          sequence_parallel=sequence_parallel)
    report("preprocess", time.perf_counter() - clock)
    batch = jnp.asarray(prepared.images[None])
    if needed.sequence_parallel is not None:
        options = dataclasses.replace(options, sequence_parallel=needed.sequence_parallel)

    def announce() -> None:
        if notice is not None:
            mode = "dense" if sparse is None else f"sparsity {sparse.sparsity}" + (
                f", cdf threshold {sparse.cdf_threshold}" if sparse.cdf_threshold is not None else "")
            height, width = prepared.image_size_hw
            notice(f"compiling {name} for {len(prepared)} frames of {height}x{width} "
                   f"({module.token_count(len(prepared), (height, width))} tokens, {mode}); no compiled program "
                   "in memory (JAX's persistent cache may still answer)")

    clock = time.perf_counter()
    compiled, state, fresh = compiled_forward(module, batch, options, device_inputs, fields=True,
                                              before_compile=announce)
    report("compile" if fresh else "compile (cached)", time.perf_counter() - clock)
    clock = time.perf_counter()
    fields = jax.device_get(compiled(state, batch, device_inputs))
    seconds = time.perf_counter() - clock
    report("run", seconds)
    stats = {k: np.asarray(v) for k, v in fields.pop("attention_stats").items()}
    extras = {k: np.asarray(v)[0] for k, v in fields.pop("extras", {}).items()}
    tracked = fields.pop("tracks", None)
    tracks = None
    if tracked is not None:
        pre = np.asarray(tracked["points"][0], np.float64)
        tracks = Tracks(
            query_points=np.asarray(query_points, np.float64),
            tracks=prepared.to_original_points(pre, integer_pixel_centers=True),
            visibility=np.asarray(tracked["visibility"][0]),
            confidence=np.asarray(tracked["confidence"][0]),
            tracks_preprocessed=pre,
        )
    return Reconstruction(
        model=name,
        tracks=tracks,
        images=prepared.images,
        preprocessing=prepared,
        attention_stats=stats,
        sparsity=selection.sparsity,
        cdf_threshold=selection.cdf_threshold,
        extras=extras,
        seconds=seconds,
        tokens=module.token_count(len(prepared), prepared.image_size_hw),
        **{k: np.asarray(v)[0] for k, v in fields.items()},
    )


def track(images: Any, query_points: Any, **settings: Any) -> Tracks:
    """Track `query_points` `[N, 2]` ((x, y) pixels of the first input image) through all frames.

    `settings` are `reconstruct`'s (sparsity, model, checkpoint, preprocess, ...), with the same defaults;
    to get the reconstruction too from one forward pass, call `reconstruct(..., query_points=...)` and
    read its `tracks`.
    """
    if "query_points" in settings:
        raise TypeError("track: query_points is given twice")
    return reconstruct(images, query_points=query_points, **settings).tracks
