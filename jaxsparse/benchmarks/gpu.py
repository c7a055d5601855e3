"""The GPU check: the block-sparse kernels' correctness and speed, what `auto` runs, VGGT-1B end to end.

`tools/gpu_check.sh` runs the steps in this order, each in its own process under its own time limit,
so that a run cut off early (or a kernel that crashes its process) still leaves the most important numbers:

  info         the device (kind, compute capability, memory), jax version, the kernels this jax ships
  auto         what `backend="auto"` chooses here for VGGT's attention (bf16 and f32, head_dim 64,
               128 x 64 blocks, sinks) after the kernels' probes, and cuDNN's dense probe: whether a
               fallback fired and with which error (`kernels.gpu_dispatch`)
  correctness  `--kernel mosaic_gpu | pallas` vs `masked` at 8 frames x (5 special + 1036 patch) tokens
               (8288 patch tokens: partial last query and key blocks; the 40 special keys are sinks, a
               partial tile), bf16 and f32 inputs, rho 0.5 and 0.9, f32 inputs with opt-in bf16 compute
               (Triton); max abs error per case. One JSON per kernel.
  kernel       `--kernel ...` at 100 frames x (5 + 1369) tokens (518 x 518 images), H=16, D=64, bf16:
               cuDNN dense (`jax.nn.dot_product_attention(implementation="cudnn")`) over all tokens vs the
               kernel (patch queries over their selected patch blocks plus every special key) at rho 0 /
               0.5 / 0.75 / 0.9; TFLOP/s of the computed blocks, mask prediction timed apart; the
               issue's targets at rho 0.75 (>= 3x cuDNN, >= 70% of its TFLOP/s). One JSON per kernel.
  model        VGGT-1B with random weights, bf16, 100 frames of 518 x 518, through the public API:
               `--config dense` or `sparse` (rho 0.75 and 0.9: one compiled program, rho is data) per
               process, so `peak_bytes_in_use` is that program's peak; compile seconds apart from run
               seconds; the memory estimate beside the peak; which kernels the forward ran
  sweep        launch variants at rho 0.75: the Triton kernel's (blocks per step, warps, stages) and the
               Mosaic GPU kernel's ring depth (stages)
  summary      the tables of all the JSONs above (`summary.md`; `summary.json` holds them as records),
               whatever ran; no device needed

Every step writes `<out>/<step>[-<kernel or config>].json`, rewritten atomically after each record, with
`"finished": true` once the step completed. `--tiny` runs the same code with tiny sizes (on a CPU the
kernels run in their interpreters, the Mosaic GPU one from jax 0.12 on, and XLA stands in for cuDNN):
a dry run, not a measurement.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from jaxsparse.benchmarks.gpu_common import (
    FULL,
    KERNELS,
    MODEL_CONFIGS,
    TINY,
    Sizes,
    StepRecords,
    compile_timed,
    error_text,
    memory_stat,
    over_budget,
    sparse_kernel,
)
from jaxsparse.benchmarks.gpu_kernels import step_correctness, step_kernel, step_sweep

STEPS = ("info", "auto", "correctness", "kernel", "model", "sweep", "summary")


# --- steps ----------------------------------------------------------------------------------------


def step_info(records: StepRecords, sizes: Sizes, args) -> None:
    from jaxsparse.kernels import gpu_dispatch, pallas_gpu, pallas_mosaic_gpu

    device = jax.devices()[0]
    record = {"platform": device.platform, "device_kind": device.device_kind, "jax": jax.__version__,
              "compute_capability": gpu_dispatch.compute_capability(), "device_count": jax.device_count(),
              "triton_available": pallas_gpu.TRITON_AVAILABLE,
              "mosaic_gpu_available": pallas_mosaic_gpu.MOSAIC_GPU_AVAILABLE,
              "kernels_here": {name: sparse_kernel(name)[1] or "runs" for name in KERNELS}}
    try:
        import jaxlib

        record["jaxlib"] = jaxlib.__version__
    except ImportError:  # pragma: no cover - jaxlib always comes with jax
        pass
    stats = device.memory_stats() or {}
    record["bytes_limit"] = stats.get("bytes_limit")
    records.add(record)


def step_auto(records: StepRecords, sizes: Sizes, args) -> None:
    """What `auto` runs for VGGT's global attention (sparse and dense) after the probes, and any fallback."""
    from jaxsparse.kernels import choose_dense_implementation, gpu_dispatch, resolve_backend
    from jaxsparse.kernels.mask import BLOCK_K, BLOCK_Q

    for dtype in ("bfloat16", "float32"):
        record = {"dtype": dtype, "head_dim": sizes.head_dim, "block_q": BLOCK_Q, "block_k": BLOCK_K, "sinks": True}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", gpu_dispatch.KernelFallbackWarning)
            start = time.perf_counter()
            try:
                record["sparse_backend"] = resolve_backend("auto", dtype, head_dim=sizes.head_dim)
                shape = jax.ShapeDtypeStruct((1, 2 * sizes.patch, sizes.heads, sizes.head_dim), dtype)
                record["dense_implementation"] = choose_dense_implementation(shape, shape)
            except Exception as error:
                record["error"] = error_text(error)
            record["probe_seconds"] = time.perf_counter() - start
        record["fallback_warnings"] = [str(w.message) for w in caught
                                       if issubclass(w.category, gpu_dispatch.KernelFallbackWarning)]
        record["fallback_fired"] = bool(record["fallback_warnings"])
        records.add(record)
    records.payload["decisions"] = gpu_dispatch.decisions()


def step_model(records: StepRecords, sizes: Sizes, args) -> None:
    """One program of VGGT end to end (dense, or sparse at each rho of the config), through the public API:
    `load_model` and `model(images, options=ForwardOptions(...))`."""
    from flax import nnx

    import jaxsparse
    from jaxsparse import memory, models
    from jaxsparse.kernels import gpu_dispatch

    rhos = MODEL_CONFIGS[args.config]
    start = time.perf_counter()
    model = jaxsparse.load_model(None, model="vggt", preset=sizes.model_preset, dtype="bfloat16")
    cfg = models.spec("vggt").preset(sizes.model_preset)
    graphdef, state = nnx.split(model)
    del model
    state = jax.device_put(state)
    images = jax.random.uniform(jax.random.key(args.seed),
                                (1, sizes.model_frames, sizes.image_size, sizes.image_size, 3), jnp.float32)
    jax.block_until_ready((state, images))
    common: dict[str, Any] = {"model": "vggt", "preset": sizes.model_preset, "config": args.config,
                              "frames": sizes.model_frames, "image_size": sizes.image_size, "dtype": "bfloat16",
                              "load_seconds": time.perf_counter() - start,
                              "bytes_after_load": memory_stat("bytes_in_use")}
    configs = [jaxsparse.SparseConfig(sparsity=rho) for rho in rhos]
    options = models.ForwardOptions(sparse=configs[0])  # dense: sparse None; else rho is the program's data
    program = options.program()  # one compiled program serves every rho of the config

    def forward(state, images, rule):
        return nnx.merge(graphdef, state)(images, options=program.with_selection(rule))

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", gpu_dispatch.KernelFallbackWarning)
        compiled, common["compile_seconds"] = compile_timed(forward, state, images, options.selection())
    common["fallback_warnings"] = [str(w.message) for w in caught
                                   if issubclass(w.category, gpu_dispatch.KernelFallbackWarning)]
    common["kernel_decisions"] = gpu_dispatch.decisions()  # what this forward ran (after the probes)
    estimate = memory.estimate(cfg, sizes.model_frames, (sizes.image_size,) * 2, options.sparse, "bfloat16")
    common["estimate_bytes"] = estimate.total
    for rho, config in zip(rhos, configs, strict=True):
        record = {**common, "sparsity": rho}
        rule = models.ForwardOptions(sparse=config).selection()
        times = []
        records.payload["partial"] = record  # visible if the runs are cut off
        for _ in range(1 + sizes.model_repeats):
            if times and over_budget(records, args):
                break
            begin = time.perf_counter()
            jax.block_until_ready(compiled(state, images, rule))
            times.append(time.perf_counter() - begin)
            record["samples"] = times
            records.write()
        record.update(first_run_seconds=times[0], seconds=min(times[1:]) if len(times) > 1 else None,
                      peak_bytes=memory_stat("peak_bytes_in_use"), bytes_limit=memory_stat("bytes_limit"))
        records.payload.pop("partial")
        records.add(record)


def step_summary(records: StepRecords, sizes: Sizes, args) -> None:
    from jaxsparse.benchmarks.gpu_summary import write_summary

    records.payload["summary"] = write_summary(Path(args.out))


STEP_FUNCTIONS = {"info": step_info, "auto": step_auto, "correctness": step_correctness, "kernel": step_kernel,
                  "model": step_model, "sweep": step_sweep, "summary": step_summary}


def step_name(step: str, kernel: str = "pallas", config: str = "dense") -> str:
    """The JSON's stem: one file per kernel (correctness, kernel) and per model config."""
    if step in ("correctness", "kernel"):
        return f"{step}-{kernel}"
    return f"model-{config}" if step == "model" else step


def run_step(step: str, out: str | Path, *, tiny: bool = False, kernel: str = "pallas", config: str = "dense",
             budget: float | None = None, seed: int = 0) -> Path:
    """Run one step, writing `<out>/<step_name>.json` as it goes; returns that path."""
    if step not in STEP_FUNCTIONS:
        raise ValueError(f"gpu check: step must be one of {STEPS}, got {step!r}")
    if kernel not in KERNELS:
        raise ValueError(f"gpu check: --kernel must be one of {KERNELS}, got {kernel!r}")
    if config not in MODEL_CONFIGS:
        raise ValueError(f"gpu check: --config must be one of {tuple(MODEL_CONFIGS)}, got {config!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sizes = TINY if tiny else FULL
    records = StepRecords(out, step_name(step, kernel, config), sizes, tiny)
    args = argparse.Namespace(tiny=tiny, kernel=kernel, config=config, budget=budget, seed=seed, out=out)
    try:
        STEP_FUNCTIONS[step](records, sizes, args)
    except Exception as error:  # recorded, then raised: the shell script logs it and goes on
        records.payload["error"] = error_text(error)
        records.write()
        raise
    records.finish()
    return records.path


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m jaxsparse.benchmarks.gpu", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("step", choices=STEPS)
    parser.add_argument("--out", required=True, help="folder of the JSON results")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes: a dry run (CPU: the kernels' interpreters)")
    parser.add_argument("--kernel", default="pallas", choices=KERNELS, help="correctness, kernel: which kernel")
    parser.add_argument("--config", default="dense", choices=tuple(MODEL_CONFIGS), help="model step: which program")
    parser.add_argument("--budget", type=float, default=None,
                        help="seconds after which the step starts no new case (its hard limit is the caller's)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.tiny:  # before the backend starts: see `pallas_mosaic_gpu.INTERPRET_THREADS`
        from jaxsparse.kernels.pallas_mosaic_gpu import INTERPRET_THREADS

        os.environ.setdefault("PJRT_NPROC", str(max(INTERPRET_THREADS, os.cpu_count() or 1)))
    path = run_step(args.step, args.out, tiny=args.tiny, kernel=args.kernel, config=args.config, budget=args.budget,
                    seed=args.seed)
    print(path)


if __name__ == "__main__":
    main()
