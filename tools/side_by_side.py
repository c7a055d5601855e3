"""Upstream PyTorch VGGT vs jaxsparse's, side by side in one process on this CPU, as JSON.

    python tools/side_by_side.py --upstream PATH --frames 32 --height 224 --width 224 \\
        --dtype float32,bfloat16 --sparsity 0,0.75 --repeats 1 --json

PATH is a checkout of facebookresearch/vggt (see tools/upstream_breakdown.py; torch and upstream are no
dependency of jaxsparse). Both models compute the same function: upstream's `VGGT(enable_track=False)`
with its random init (`--seed`), and ours built from that model's `state_dict` through our converter
(`jaxsparse.convert.convert_source`). Same inputs (uniform random images), full forward without the track
head. Before timing, the float32 outputs are compared (`agreement`: rel L2 and max abs difference per
output); in bfloat16 the same numbers say how far the two bf16 paths drift apart.

Timing: per dtype, the runs (upstream; ours at each sparsity, 0 = the dense path) are interleaved
round-robin over `--repeats` rounds after one untimed warm-up round (`--warmup`), medians reported.
bfloat16 is `torch.autocast("cpu", dtype=torch.bfloat16)` for upstream (heads included: their CUDA-only
autocast switch leaves CPU autocast on) and `dtype=bfloat16` for ours, whose heads run in float32 unless
`--head-dtype bfloat16`. One dtype at a time holds two copies of the weights (~10 GB for VGGT-1B in
float32): the free memory is checked first. `speed_vs_upstream` = upstream seconds / ours (same dtype).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import upstream_breakdown as upstream  # noqa: E402

OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
PARAMS_NO_TRACK = 1_190_596_120  # VGGT-1B state_dict without the track head (vggt_1b_manifest.json)


class StateDictSource:
    """A `TensorSource` over an in-memory torch state_dict (what `convert_source` reads)."""

    def __init__(self, state_dict: dict[str, Any], label: str):
        self.state_dict = state_dict
        self.path = Path(label)

    def keys(self) -> list[str]:
        return list(self.state_dict)

    def get(self, key: str) -> np.ndarray:
        return self.state_dict[key].detach().float().numpy()


def ours_from_upstream(torch_model, dtype: str, head_dtype: str):
    """Our VGGT-1B (no track head) with the upstream model's weights, converted by our converter."""
    import jax.numpy as jnp
    from flax import nnx
    from jaxsparse.convert import convert_source, rule_for

    from jaxsparse import models
    from jaxsparse.models.vggt import VGGTConfig

    cfg = VGGTConfig(track_head=None, dtype=dtype, head_dtype=head_dtype)
    source = StateDictSource(torch_model.state_dict(), "<upstream state_dict>")
    flat, _ = convert_source("vggt", cfg, source, rule_for("vggt", cfg), progress=None)
    model = models.abstract_model("vggt", cfg)
    low = models.low_precision_weights(model)
    graphdef, state = nnx.split(model)
    arrays = {}
    for key in list(flat):  # one leaf at a time: never two copies of the weights
        arrays[key] = jnp.asarray(flat.pop(key), low.get(key, jnp.float32))
    tree: dict = {}
    for key, value in arrays.items():
        node = tree
        parts = [int(p) if p.isdigit() else p for p in key.split(".")]
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    nnx.replace_by_pure_dict(state, tree)
    return nnx.merge(graphdef, state)


def cpu_flags() -> dict[str, bool]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    flags = set(next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), []))
    return {flag: flag in flags for flag in ("avx512f", "avx512_bf16", "amx_bf16", "amx_tile")}


def rel_l2(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def agreement(ours: dict[str, Any], theirs: dict[str, Any]) -> dict[str, dict[str, float]]:
    out = {}
    for name in OUTPUTS:
        a = np.asarray(ours[name], np.float64)
        b = theirs[name].detach().float().numpy().astype(np.float64)
        if name == "depth" and b.shape != a.shape:
            b = b.reshape(a.shape)
        out[name] = {"rel_l2": rel_l2(a, b), "max_abs": float(np.max(np.abs(a - b)))}
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    import jax

    from jaxsparse.api import sparse_config
    from jaxsparse.memory import host_available_bytes
    from jaxsparse.models import ForwardOptions

    torch = upstream.import_torch()
    if args.threads:
        torch.set_num_threads(args.threads)
    for flag, value in (("--frames", args.frames), ("--height", args.height), ("--width", args.width),
                        ("--repeats", args.repeats)):
        if value < 1:
            raise SystemExit(f"{flag}: expected a positive integer, got {value}")
    if args.height % 14 or args.width % 14:
        raise SystemExit(f"--height/--width: expected multiples of 14, got {args.height}x{args.width}")
    bad = [d for d in args.dtype if d not in upstream.DTYPES]
    if bad:
        raise SystemExit(f"--dtype: expected a comma list from {upstream.DTYPES}, got {','.join(args.dtype)}")
    try:
        rhos = [float(r) for r in args.sparsity]
        configs = {rho: sparse_config(rho, None, args.backend) for rho in rhos}
    except ValueError as error:
        raise SystemExit(f"--sparsity: {error}") from error
    need = PARAMS_NO_TRACK * 4 * 2 + (2 << 30)
    free = host_available_bytes()
    if free is not None and free < need and not args.force:
        raise SystemExit(f"memory: two float32 copies of VGGT-1B and activations need ~{need / 2**30:.1f} GiB, only "
                         f"{free / 2**30:.1f} GiB is available (--force runs anyway)")
    vggt_class = upstream.import_upstream(args.upstream)
    images = upstream.random_images(args.frames, args.height, args.width, args.seed)
    images_torch = upstream.to_torch_images(images)
    images_jax = jax.numpy.asarray(images)
    torch_model = upstream.build_model(vggt_class, args.seed)
    result: dict[str, Any] = {
        "frames": args.frames, "height": args.height, "width": args.width,
        "tokens": args.frames * (5 + (args.height // 14) * (args.width // 14)),
        "upstream": str(Path(args.upstream).resolve()), "upstream_commit": upstream.upstream_commit(args.upstream),
        "torch": torch.__version__, "torch_threads": torch.get_num_threads(), "jax": jax.__version__,
        "cpu_count": os.cpu_count(), "cpu_flags": cpu_flags(), "memory_available_gib": (free or 0) / 2**30,
        "head_dtype": args.head_dtype, "repeats": args.repeats, "warmup": args.warmup, "runs": [], "agreement": {},
    }
    for dtype in args.dtype:
        load_before = os.getloadavg()
        print(f"[side_by_side] {dtype}: converting the upstream weights", file=sys.stderr, flush=True)
        ours = ours_from_upstream(torch_model, dtype, args.head_dtype if dtype != "float32" else "float32")
        from flax import nnx

        graphdef, state = nnx.split(ours)
        runs = [{"implementation": "upstream_pytorch", "dtype": dtype, "sparsity": 0.0,
                 "call": lambda dtype=dtype: upstream.forward(torch_model, images_torch, dtype)}]
        for rho, sparse in configs.items():
            def forward(st, x, sparse=sparse, graphdef=graphdef):
                return nnx.merge(graphdef, st)(x, options=ForwardOptions(sparse=sparse))

            start = time.perf_counter()
            compiled = jax.jit(forward).lower(state, images_jax).compile()
            compile_seconds = time.perf_counter() - start
            print(f"[side_by_side] ours {dtype} rho={rho}: compiled in {compile_seconds:.1f} s", file=sys.stderr,
                  flush=True)
            runs.append({"implementation": "jaxsparse", "dtype": dtype, "sparsity": rho,
                         "backend": "dense" if sparse is None else args.backend, "compile_seconds": compile_seconds,
                         "call": lambda c=compiled, st=state: jax.block_until_ready(c(st, images_jax))})
        outputs = {}  # the first dense outputs of each implementation, for the agreement check
        for round_index in range(args.warmup + args.repeats):
            for entry in runs:
                start = time.perf_counter()
                out = entry["call"]()
                seconds = time.perf_counter() - start
                if entry["sparsity"] == 0.0 and entry["implementation"] not in outputs:
                    outputs[entry["implementation"]] = out
                del out
                if round_index < args.warmup:
                    entry["warmup_seconds"] = seconds
                    continue
                entry.setdefault("samples", []).append(seconds)
                print(f"[side_by_side] {entry['implementation']} {dtype} rho={entry['sparsity']}: {seconds:.2f} s",
                      file=sys.stderr, flush=True)
        if "jaxsparse" in outputs:
            result["agreement"][dtype] = agreement(jax.device_get(outputs["jaxsparse"]), outputs["upstream_pytorch"])
        else:  # the check compares dense with dense
            result["agreement"][dtype] = {"skipped": "no dense run of ours (--sparsity without 0)"}
        upstream_seconds = statistics.median(runs[0]["samples"])
        for entry in runs:
            entry.pop("call")
            entry["seconds"] = statistics.median(entry["samples"])
            entry["speed_vs_upstream"] = upstream_seconds / entry["seconds"]
            entry["head_dtype"] = (("bfloat16" if dtype == "bfloat16" else "float32")
                                   if entry["implementation"] == "upstream_pytorch"
                                   else (args.head_dtype if dtype != "float32" else "float32"))
            entry["load_average"] = {"before": load_before, "after": os.getloadavg()}
            result["runs"].append(entry)
        del outputs, runs, ours, graphdef, state
        gc.collect()
    ours_dense = {r["dtype"]: r["seconds"] for r in result["runs"]
                  if r["implementation"] == "jaxsparse" and r["sparsity"] == 0.0}
    if "float32" in ours_dense and "bfloat16" in ours_dense:
        result["ours_bf16_dense_speedup_over_f32_dense"] = ours_dense["float32"] / ours_dense["bfloat16"]
    result["load_average_end"] = os.getloadavg()
    return result


def table(result: dict[str, Any]) -> str:
    lines = [f"{'implementation':<18} {'dtype':<9} {'rho':>5} {'seconds':>9} {'vs upstream':>11}"]
    for r in result["runs"]:
        lines.append(f"{r['implementation']:<18} {r['dtype']:<9} {r['sparsity']:>5.2f} {r['seconds']:>9.2f} "
                     f"{r['speed_vs_upstream']:>10.2f}x")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--upstream", required=True, help="checkout of facebookresearch/vggt")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--height", type=int, default=392)
    parser.add_argument("--width", type=int, default=518)
    parser.add_argument("--dtype", type=upstream.comma_list, default=upstream.DTYPES,
                        help=f"comma list from {upstream.DTYPES}")
    parser.add_argument("--sparsity", type=upstream.comma_list, default=("0", "0.75"),
                        help="comma list of our rho values (0 = our dense path)")
    parser.add_argument("--backend", default="auto", help="our sparse backend")
    parser.add_argument("--head-dtype", default="float32", choices=("float32", "bfloat16"),
                        help="our heads' dtype in the bfloat16 runs (upstream's CPU autocast runs them in bf16)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1, help="untimed rounds first (0: none)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--force", action="store_true", help="run even if the free memory looks too small")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args(argv)
    result = run(args)
    print(table(result), file=sys.stderr)
    if args.json:
        print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
