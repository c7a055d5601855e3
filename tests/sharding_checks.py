"""The sequence-parallel checks of `tests/test_sharding.py`, run in a subprocess with 8 fake CPU devices.

`python -m tests.sharding_checks OUT.json` (with `XLA_FLAGS=--xla_force_host_platform_device_count=8` set
before start) runs every check in one process, to keep the compiles few, and writes the measured numbers
as JSON; the tests compare them with their bounds. Nothing here asserts: a failing check is a number the
test reports.
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import traceback
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxsparse import api, attention, memory, models, parallel, sharding
from jaxsparse.attention import SparseConfig, TokenLayout
from jaxsparse.models import ForwardOptions
from tests import fixtures

DEVICES = 8
FRAMES = 16
IMAGE_HW = (42, 70)  # 3 x 5 patches: 30 patches per device, a block of 64 or 128 straddles up to 5 devices
# The model checks run 8 frames per device (120 patches: blocks still straddle devices). The memory estimate
# is compared there: at 1-2 frames per device fixed temporaries it does not model are ~30% of the activations.
MODEL_FRAMES = 64
# MapAnything: 8 views over 4 devices (2 views = 30 patches per device: blocks of 16 straddle devices)
MAPANYTHING_DEVICES = 4
MAPANYTHING_VIEWS = 8
MAPANYTHING_SPARSE = SparseConfig(sparsity=0.75, block_q=16, block_k=16, layers=(1,))  # layer 0 dense, 1 sparse


def _random(shape, seed):
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape), jnp.float32)


def check_masks(mesh) -> dict:
    """Mismatching blocks between the sharded and the single-device block map, per case."""
    cases = {
        "rho0.5_patch20": (TokenLayout(FRAMES, 5, 20, 4, 5), SparseConfig(sparsity=0.5)),
        "rho0.9_patch99": (TokenLayout(FRAMES, 5, 99, 9, 11), SparseConfig(sparsity=0.9)),
        "rho0.5_cdf0.3_max_hilbert": (TokenLayout(FRAMES, 5, 99, 9, 11),
                                      SparseConfig(sparsity=0.5, cdf_threshold=0.3, pooling="max", hilbert=True)),
    }
    result = {}
    for seed, (name, (layout, config)) in enumerate(cases.items()):
        q, k = _random((1, layout.tokens, 2, 16), seed), _random((1, layout.tokens, 2, 16), 100 + seed)
        sharded = np.asarray(jax.jit(lambda q, k, layout=layout, config=config: parallel.sharded_block_mask(
            q, k, layout, config, mesh))(q, k))
        if config.hilbert:
            order = attention.hilbert_tokens(layout)
            q, k = q[:, order], k[:, order]
        single = attention.predict_mask(attention.split_tokens(q, layout)[1], attention.split_tokens(k, layout)[1],
                                        config)
        single = np.asarray(single.selected)
        result[name] = {"shape_equal": sharded.shape == single.shape,
                        "mismatches": int((sharded != single).sum()) if sharded.shape == single.shape else -1,
                        "blocks": int(single.size), "selected": int(single.sum())}
    return result


def check_attention(mesh) -> dict:
    """Sharded vs single-device global attention of one layer: max |difference| of outputs and stats."""
    layout = TokenLayout(FRAMES, 5, 99, 9, 11)
    rows = (FRAMES, layout.special + layout.patch, 2, 16)
    q, k, v = _random(rows, 1), _random(rows, 2), _random(rows, 3)
    result = {}
    for label, config in (("rho0.9", SparseConfig(sparsity=0.9)),):  # dense layers: in `check_models`
        single_out, single_stats = jax.jit(attention.frames_global_attention(layout, config))(q, k, v)
        for variant in sharding.SEQUENCE_PARALLEL:
            sequence_parallel = parallel.SequenceParallel(mesh, variant)
            out, stats = jax.jit(sequence_parallel.global_attention(layout, config))(q, k, v)
            result[f"{label}_{variant}"] = {
                "max_abs": float(jnp.max(jnp.abs(out - single_out))),
                "scale": float(jnp.max(jnp.abs(single_out))),
                "block_sparsity": [float(stats["block_sparsity"]), float(single_stats["block_sparsity"])],
                "skipped_fraction": [float(stats["skipped_fraction"]), float(single_stats["skipped_fraction"])],
            }
    return result


def _collectives(hlo: str) -> dict[str, list[int]]:
    """Element counts of the results of each collective op kind in an HLO text."""
    found: dict[str, list[int]] = {}
    for match in re.finditer(r"= \(?([a-z0-9]+)\[([0-9,]*)\][^=]*? (all-gather|all-reduce|collective-permute|"
                             r"all-to-all|reduce-scatter)(?:-start)?\(", hlo):
        dims = [int(d) for d in match.group(2).split(",") if d]
        found.setdefault(match.group(3), []).append(int(np.prod(dims)) if dims else 1)
    return found


def _model_configs() -> dict:
    """The tiny fixture architectures (random weights: only sharded == single device is checked here)."""
    from tests.configs import pi3_config, vggt_config

    configs = {}
    for name, build in (("vggt", vggt_config), ("pi3", pi3_config)):
        sets = fixtures.fixture_sets(name)
        if not sets:
            configs[name] = None
            continue
        cfg = build(sets[0] / "config.json")
        if name == "vggt":
            cfg = dataclasses.replace(cfg, track_head=None)
        configs[name] = cfg
    return configs


def _fields_difference(sharded: dict, single: dict) -> dict:
    out = {}
    for key, value in single.items():
        if key in ("attention_stats", "extras"):
            continue
        a, b = np.asarray(sharded[key], np.float64), np.asarray(value, np.float64)
        out[key] = {"rel_l2": float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30)),
                    "max_abs": float(np.abs(a - b).max()), "finite": bool(np.isfinite(a).all())}
    stats = {k: float(np.abs(np.asarray(sharded["attention_stats"][k]) - np.asarray(v)).max())
             for k, v in single["attention_stats"].items()}
    out["attention_stats"] = stats
    return out


def check_models(mesh) -> dict:
    """VGGT and pi3 (tiny fixture architectures) over 8 devices vs one, sparse and dense layers in one
    program; HLO collectives and XLA's per-device memory analysis of the sharded programs."""
    configs = _model_configs()
    result = {}
    images = jnp.asarray(np.random.default_rng(7).uniform(0, 1, (1, MODEL_FRAMES) + IMAGE_HW + (3,)), jnp.float32)
    # dense and sparse global layers in one program (one scan per run of layers of one mode)
    runs = {"vggt": (SparseConfig(sparsity=0.5, layers=(2, 3)), ("ring",)),
            "pi3": (SparseConfig(sparsity=0.9, cdf_threshold=0.5, layers=(1, 2)), ("allgather",))}
    for name, (config, variants) in runs.items():
        cfg = configs[name]
        if cfg is None:
            result[name] = None
            continue
        model = models.init_random(name, cfg, 0)
        compiled, state, _ = api.compiled_forward(model, images, ForwardOptions(sparse=config), fields=True)
        single = jax.device_get(compiled(state, images, {}))
        # the noise floor of this random-weight model: the same program on images one float32 ulp away
        nudged = jax.device_get(compiled(state, jnp.nextafter(images, 2.0), {}))
        floor = {k: v["rel_l2"] for k, v in _fields_difference(nudged, single).items() if k != "attention_stats"}
        for variant in variants:
            options = ForwardOptions(sparse=config, mesh=mesh, sequence_parallel=variant)
            compiled, state, _ = api.compiled_forward(model, images, options, fields=True)
            sharded = jax.device_get(compiled(state, images, {}))
            entry = _fields_difference(sharded, single)
            entry["noise_floor"] = floor
            executable = compiled.compiled
            entry["collectives"] = _collectives(executable.as_text())
            analysis = executable.memory_analysis()
            entry["xla_bytes"] = int(analysis.argument_size_in_bytes + analysis.output_size_in_bytes
                                     + analysis.temp_size_in_bytes)
            entry["estimate_bytes"] = memory.estimate(cfg, MODEL_FRAMES, IMAGE_HW, config, devices=DEVICES,
                                                      sequence_parallel=variant).total
            layout_tokens = model.token_count(MODEL_FRAMES, IMAGE_HW)
            heads = cfg.num_heads
            entry["kv_elements"] = layout_tokens * cfg.embed_dim  # one full K (all frames, all heads)
            entry["heads"] = heads
            result[f"{name}_{variant}"] = entry
    return result


def _mapanything_case(model):
    """Images and per-view inputs of every kind for some of the views (as `reconstruct` prepares them)."""
    rng = np.random.default_rng(11)
    views, (height, width) = MAPANYTHING_VIEWS, IMAGE_HW
    images = rng.integers(0, 256, (views, height, width, 3), dtype=np.uint8)
    prepared = model.preprocess(images, "none")
    k = np.array([[60.0, 0, width / 2], [0, 60.0, height / 2], [0, 0, 1]])
    rays = rng.normal(size=(height, width, 3)) * 0.2 + [0, 0, 1]
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)

    def pose(i):
        angle = 0.2 * i
        c2w = np.eye(4)
        c2w[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
        c2w[:3, 3] = [0.3 * i, 0.1, -0.2 * i]
        return c2w

    depth = rng.uniform(1, 4, (height, width)) * (rng.random((height, width)) > 0.1)
    inputs = model.prepare_inputs(
        prepared, intrinsics=[k if i % 3 == 0 else None for i in range(views)],
        ray_directions=[rays if i % 3 == 1 else None for i in range(views)],
        depth=[depth if i % 3 != 2 and i % 2 == 0 else None for i in range(views)],
        poses=[pose(i) if i % 4 != 3 else None for i in range(views)], metric=[i % 2 == 0 for i in range(views)])
    return jnp.asarray(prepared.images[None]), inputs


def _outputs_difference(sharded: dict, single: dict) -> dict:
    out = {}
    for key, value in single.items():
        if key == "attention_stats" or np.asarray(value).dtype == bool:  # the mask: compared by its logits
            continue
        a, b = np.asarray(sharded[key], np.float64), np.asarray(value, np.float64)
        out[key] = {"rel_l2": float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30)),
                    "max_abs": float(np.abs(a - b).max()), "finite": bool(np.isfinite(a).all())}
    out["attention_stats"] = {k: float(np.abs(np.asarray(sharded["attention_stats"][k]) - np.asarray(v)).max())
                              for k, v in single["attention_stats"].items()}
    return out


def check_mapanything(mesh) -> dict | None:
    """MapAnything (the tiny fixture architecture, random weights) with per-view subsets of every input, a
    dense and a rho 0.75 global layer in one program: on one device with attention capture (checked
    against the forward's own statistics), and over 4 of the devices without (both variants) vs that one
    device; capture with a mesh is refused by name."""
    from jaxsparse.analysis.capture import CaptureConfig
    from tests.configs import mapanything_config

    sets = fixtures.fixture_sets("mapanything")
    if not sets:
        return None
    model = models.init_random("mapanything", mapanything_config(sets[0] / "config.json"), 0)
    mesh4 = sharding.frames_mesh(MAPANYTHING_DEVICES)
    images, inputs = _mapanything_case(model)
    every_layer = dataclasses.replace(MAPANYTHING_SPARSE, layers=None)
    capture = CaptureConfig(layers=(1, 0), regions=True, quality=(every_layer,), output_error=False)
    options = ForwardOptions(sparse=MAPANYTHING_SPARSE, capture=capture)
    compiled, state, _ = api.compiled_forward(model, images, options, inputs)
    single = jax.device_get(compiled(state, images, inputs))
    captured = single.pop("attention_capture")
    nudged = jax.device_get(compiled(state, jnp.nextafter(images, 2.0), inputs))
    nudged.pop("attention_capture")
    regions = captured["regions"]["row_mass_mean"]  # [L, B, H, 4] (S2S, S2P, P2S, P2P)
    result = {"noise_floor": {k: v["rel_l2"] for k, v in _outputs_difference(nudged, single).items()
                              if k != "attention_stats"},
              "block_sparsity": np.asarray(single["attention_stats"]["block_sparsity"]).tolist(),
              # one full K of the views' rows (CLS and patches, all heads)
              "kv_elements": MAPANYTHING_VIEWS * (model.token_count(1, IMAGE_HW) - 1) * model.cfg.transformer.dim,
              "capture": {"layers": list(capture.layers),
                          "row_mass_error": float(max(np.abs(regions[..., 0] + regions[..., 1] - 1).max(),
                                                      np.abs(regions[..., 2] + regions[..., 3] - 1).max())),
                          "quality_block_sparsity": np.asarray(captured["quality"]["block_sparsity"]).tolist()}}
    for variant in sharding.SEQUENCE_PARALLEL:
        options = ForwardOptions(sparse=MAPANYTHING_SPARSE, mesh=mesh4, sequence_parallel=variant)
        compiled, state, _ = api.compiled_forward(model, images, options, inputs)
        entry = _outputs_difference(jax.device_get(compiled(state, images, inputs)), single)
        entry["collectives"] = _collectives(compiled.compiled.as_text())
        result[variant] = entry
    try:
        api.compiled_forward(model, images, ForwardOptions(capture=capture, mesh=mesh4), inputs)
        result["capture_mesh_refusal"] = ""
    except ValueError as exc:
        result["capture_mesh_refusal"] = str(exc)
    return result


def check_frame_parallel(mesh) -> dict:
    """Collectives in the frame-wise parts alone (VGGT's patch encoder and a DPT head) on sharded frames."""
    cfg = _model_configs()["vggt"]
    if cfg is None:
        return {}
    model = models.init_random("vggt", cfg, 0)
    graphdef, state = nnx.split(model)
    frames = sharding.frames_sharding(mesh, 1)
    images = jax.ShapeDtypeStruct((1, FRAMES) + IMAGE_HW + (3,), jnp.float32, sharding=frames)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding.replicated(mesh)),
                            state)

    def encoder(st, x):
        return nnx.merge(graphdef, st).aggregator.tokens_in(x)

    def depth_head(st, features):
        m = nnx.merge(graphdef, st)
        return m.depth_head([features] * len(m.depth_head.cfg.layers), image_hw=IMAGE_HW)

    patches = (IMAGE_HW[0] // cfg.patch_size) * (IMAGE_HW[1] // cfg.patch_size)
    features = jax.ShapeDtypeStruct((FRAMES, patches, 2 * cfg.embed_dim), jnp.float32,
                                    sharding=sharding.frames_sharding(mesh, 0))
    return {name: _collectives(jax.jit(fn).lower(abstract, x).compile().as_text())
            for name, fn, x in (("encoder", encoder, images), ("depth_head", depth_head, features))}


def check_frame_attention(mesh) -> dict:
    """Frame attention on sharded frames, sized so that the memory-bounded kernel (a loop over
    (frame, head) pairs) runs: collectives and difference to one device, for the frame-local version
    (`SequenceParallel.frame_attention`) and for the same kernel left to XLA's partitioner."""
    shape = (FRAMES, 320, 2, 16)  # 13 MB of logits: over the CPU budget of the one-shot XLA attention
    q, k, v = (jax.device_put(_random(shape, seed), sharding.frames_sharding(mesh, 0)) for seed in (1, 2, 3))
    single = attention.frame_attention(q, k, v)
    local = jax.jit(parallel.SequenceParallel(mesh).frame_attention(FRAMES))
    partitioned = jax.jit(attention.frame_attention)
    return {
        "local_collectives": _collectives(local.lower(q, k, v).compile().as_text()),
        "local_difference": float(jnp.max(jnp.abs(local(q, k, v)[0] - single))),
        "partitioned_collectives": _collectives(partitioned.lower(q, k, v).compile().as_text()),
    }


def check_refusals(mesh) -> dict:
    """Messages of the inputs a sharded run refuses (empty string: not refused)."""
    cfg = _model_configs()["vggt"] or models.spec("vggt").preset("small")
    model = models.init_random("vggt", cfg, 0)
    messages = {}
    images = np.random.default_rng(0).uniform(0, 1, (12,) + IMAGE_HW + (3,)).astype(np.float32)

    def refused(fn):
        try:
            fn()
        except (ValueError, TypeError) as exc:
            return str(exc)
        return ""

    original = api.compiled_forward
    api.compiled_forward = lambda *a, **k: (_ for _ in ()).throw(AssertionError("compiled"))
    try:
        messages["frames"] = refused(lambda: api.reconstruct(images, model=model, preprocess="none", mesh=mesh))
    finally:
        api.compiled_forward = original
    messages["cli"] = _cli_refusal()
    other = jax.sharding.Mesh(np.array(jax.devices()), ("data",))
    messages["axis"] = refused(lambda: ForwardOptions(mesh=other))
    messages["variant"] = refused(lambda: ForwardOptions(mesh=mesh, sequence_parallel="tree"))
    messages["selector"] = refused(lambda: parallel.SequenceParallel(mesh).global_attention(
        TokenLayout(FRAMES, 1, 4), SparseConfig(sparsity=0.5, selector="random")))
    messages["devices"] = refused(lambda: sharding.frames_mesh(DEVICES + 1))
    return messages


def check_bench(mesh) -> dict:
    """`bench model --devices 2` (compile-only per-device table) on the toy model, float32 and bfloat16."""
    import argparse

    from jaxsparse.benchmarks import model as bench
    from tests import toy_model  # noqa: F401 -- registers "toy"

    table = {}
    for dtype in ("float32", "bfloat16"):
        parser = argparse.ArgumentParser()
        bench.add_arguments(parser)
        args = parser.parse_args(["--model", "toy", "--random-init", "--devices", "2", "--frame-counts", "2,4",
                                  "--height", "28", "--width", "42", "--sparsity", "0.5", "--dtype", dtype])
        keys = ("frames", "devices", "sequence_parallel", "peak_bytes_per_device", "argument_bytes_per_device",
                "estimate_bytes_per_device")
        table[dtype] = [{k: r[k] for k in keys} for r in bench.run(args)]
    return table


def _cli_refusal() -> str:
    """What `jaxsparse reconstruct --devices 8` prints for 12 frames (exit code and stderr)."""
    import contextlib
    import io
    import tempfile

    from PIL import Image

    from jaxsparse.cli import main as cli_main
    from tests import toy_model  # noqa: F401 -- registers "toy"

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "images"
        folder.mkdir()
        for i in range(12):
            Image.fromarray(np.full((14, 21, 3), 20 * i, np.uint8)).save(folder / f"{i:02d}.png")
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            code = cli_main(["reconstruct", str(folder), "--model", "toy", "--random-init", "--devices", "8",
                             "--output", str(Path(tmp) / "out")])
        return f"{code} {err.getvalue()} {(Path(tmp) / 'out').exists()}"


def main(path: str) -> None:
    results = {"device_count": jax.device_count(), "jax": jax.__version__}
    mesh = sharding.frames_mesh(DEVICES) if jax.device_count() >= DEVICES else None
    for name, check in (("masks", check_masks), ("attention", check_attention), ("refusals", check_refusals),
                        ("frame_parallel", check_frame_parallel), ("frame_attention", check_frame_attention),
                        ("models", check_models), ("bench", check_bench), ("mapanything", check_mapanything)):
        try:
            results[name] = check(mesh)
        except Exception:  # reported by the test that reads this check
            results[name] = {"error": traceback.format_exc()}
    Path(path).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main(sys.argv[1])
