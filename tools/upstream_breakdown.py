"""Per-component breakdown of the upstream PyTorch VGGT forward on CPU, as JSON: the counterpart of
`jaxsparse bench model --breakdown` (same component and part names).

    python tools/upstream_breakdown.py --upstream PATH --frames 4 --height 224 --width 224 \\
        --dtype float32,bfloat16 --repeats 3 --json

PATH is a checkout of facebookresearch/vggt (the folder holding `vggt/models/vggt.py`); its code is imported
from there, never copied, and is no dependency of jaxsparse (nor is torch: install both yourself to run this).
The model is `VGGT(enable_track=False)` with upstream's random init (`--seed`), in eval mode under
`torch.inference_mode()`; bfloat16 is `torch.autocast("cpu", dtype=torch.bfloat16)` around the forward,
which also covers the heads (their `torch.cuda.amp.autocast(enabled=False)` does not touch CPU autocast).
Inputs: uniform random images `[1, S, 3, H, W]` in [0, 1].

Method: forward pre/post hooks on every module record wall time (CPU ops run synchronously); each call's
exclusive time (its own minus its children's) goes to a (component, part) chosen by the call stack:
`encoder` (patch_embed = conv + token preparation with the pos-embed interpolation, DINO blocks, final
norm), `frame_blocks` / `global_blocks` (norms_rope = norm1, norm2, q/k norms and the RoPE module;
attention_proj = qkv and proj; attention = the rest of the attention module: head split, permutes and
`scaled_dot_product_attention`; mlp; residual = LayerScale and the block's own adds), `layout` (the
aggregator's and the model's own code: normalisation, token concatenation, positions, views and the
concat of every round's frame and global outputs), `camera_head`, `depth_head`, `point_head`. The parts
add up to the hooked forward by construction; `hook_overhead` compares it with unhooked forwards timed in
the same rounds (interleaved, medians).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

DTYPES = ("float32", "bfloat16")
BLOCK = re.compile(r"^(aggregator\.(?:patch_embed\.blocks|frame_blocks|global_blocks)\.\d+)")
COMPONENT_OF_STACK = {"aggregator.patch_embed.blocks": "encoder", "aggregator.frame_blocks": "frame_blocks",
                      "aggregator.global_blocks": "global_blocks"}
HEADS = ("camera_head", "depth_head", "point_head", "track_head")


def import_torch():
    try:
        import torch
    except ImportError as error:
        raise SystemExit("this tool needs PyTorch (pip install torch); it is not a dependency of jaxsparse") from error
    return torch


def import_upstream(path: str | os.PathLike):
    """The upstream `VGGT` class from the checkout at `path` (added to sys.path)."""
    root = Path(path).expanduser().resolve()
    if not (root / "vggt" / "models" / "vggt.py").is_file():
        raise SystemExit(f"--upstream: expected a checkout of facebookresearch/vggt (a folder holding "
                         f"vggt/models/vggt.py), got {str(root)!r}")
    import_torch()
    sys.path.insert(0, str(root))
    try:
        from vggt.models.vggt import VGGT
    except ImportError as error:
        raise SystemExit(f"--upstream: importing vggt from {str(root)!r} failed ({error}); upstream also needs "
                         f"huggingface_hub and einops (pip install huggingface_hub einops)") from error
    return VGGT


def upstream_commit(path: str | os.PathLike) -> str | None:
    try:
        return subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip() or None
    except (OSError, subprocess.CalledProcessError):
        return None


def build_model(vggt_class, seed: int):
    torch = import_torch()
    torch.manual_seed(seed)
    return vggt_class(enable_track=False).eval()


def autocast(dtype: str):
    """The autocast context of a dtype name: bfloat16 = CPU autocast, float32 = none."""
    torch = import_torch()
    if dtype == "bfloat16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    if dtype == "float32":
        return torch.autocast("cpu", enabled=False)
    raise ValueError(f"--dtype: expected one of {DTYPES}, got {dtype!r}")


def classify(stack: list[str]) -> tuple[str, str]:
    """(component, part) of the exclusive time of the innermost module call of `stack` (module names,
    root first; a shared module such as the RoPE one carries its first registered name)."""
    leaf = stack[-1]
    block = next((m.group(1) for name in stack if (m := BLOCK.match(name))), None)
    if block is not None:
        component = COMPONENT_OF_STACK[block.rsplit(".", 1)[0]]
        inner = leaf[len(block) + 1:] if leaf.startswith(block + ".") else ("" if leaf == block else leaf)
        if inner in ("", "ls1", "ls2") or inner.startswith(("ls1.", "ls2.", "drop_path")):
            return component, "residual"
        if inner in ("norm1", "norm2", "attn.q_norm", "attn.k_norm") or leaf.endswith("rope"):
            return component, "norms_rope"
        if inner in ("attn.qkv", "attn.proj"):
            return component, "attention_proj"
        if inner.startswith("mlp"):
            return component, "mlp"
        if inner.startswith("attn"):
            return component, "attention"
        return component, inner
    if leaf.startswith("aggregator.patch_embed"):
        return "encoder", "norms_rope" if leaf == "aggregator.patch_embed.norm" else "patch_embed"
    for head in HEADS:
        if leaf == head or leaf.startswith(head + "."):
            return head, head
    if leaf.startswith("aggregator"):
        return "layout", "aggregator"
    return "layout", "model"


class ModuleTimer:
    """Forward hooks on every module of `model`: exclusive seconds per (component, part) of each forward."""

    def __init__(self, model):
        self.model = model
        self.names = {id(m): name for name, m in model.named_modules()}
        self.stack: list[list] = []
        self.totals: collections.Counter = collections.Counter()
        self.handles: list = []

    def _pre(self, module, args):
        self.stack.append([self.names[id(module)], time.perf_counter(), 0.0])

    def _post(self, module, args, output):
        name, start, children = self.stack.pop()
        elapsed = time.perf_counter() - start
        if self.stack:
            self.stack[-1][2] += elapsed
        self.totals[classify([entry[0] for entry in self.stack] + [name])] += elapsed - children

    def __enter__(self):
        self.totals = collections.Counter()
        for module in self.model.modules():
            self.handles.append(module.register_forward_pre_hook(self._pre))
            self.handles.append(module.register_forward_hook(self._post))
        return self

    def __exit__(self, *exc):
        for handle in self.handles:
            handle.remove()
        self.handles = []
        self.stack = []


def random_images(frames: int, height: int, width: int, seed: int):
    """Uniform random images `[1, S, H, W, 3]` float32 (numpy, channels last, as jaxsparse takes them)."""
    import numpy as np

    return np.random.default_rng(seed).random((1, frames, height, width, 3), dtype=np.float32)


def to_torch_images(images):
    torch = import_torch()
    return torch.from_numpy(images).permute(0, 1, 4, 2, 3).contiguous()


def forward(model, images, dtype: str):
    torch = import_torch()
    with torch.inference_mode(), autocast(dtype):
        return model(images)


def component_summary(parts: dict[tuple[str, str], float]) -> dict[str, Any]:
    total = sum(parts.values())
    out: dict[str, Any] = {}
    for (component, part), seconds in sorted(parts.items()):
        entry = out.setdefault(component, {"seconds": 0.0, "share": 0.0, "parts": {}})
        entry["seconds"] += seconds
        entry["share"] += seconds / total
        entry["parts"][part] = {"seconds": seconds, "share": seconds / total}
    return out


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    torch = import_torch()
    if args.threads:
        torch.set_num_threads(args.threads)
    bad = [d for d in args.dtype if d not in DTYPES]
    if bad:
        raise SystemExit(f"--dtype: expected a comma list from {DTYPES}, got {','.join(args.dtype)}")
    for flag, value in (("--frames", args.frames), ("--height", args.height), ("--width", args.width),
                        ("--repeats", args.repeats)):
        if value < 1:
            raise SystemExit(f"{flag}: expected a positive integer, got {value}")
    if args.height % 14 or args.width % 14:
        raise SystemExit(f"--height/--width: expected multiples of 14, got {args.height}x{args.width}")
    model = build_model(import_upstream(args.upstream), args.seed)
    images = to_torch_images(random_images(args.frames, args.height, args.width, args.seed))
    timer = ModuleTimer(model)
    records = []
    for dtype in args.dtype:
        load_before = os.getloadavg()
        forward(model, images, dtype)  # warm-up (oneDNN primitive caches, allocator)
        plain, hooked, per_part = [], [], collections.defaultdict(list)
        for _ in range(args.repeats):
            start = time.perf_counter()
            forward(model, images, dtype)
            plain.append(time.perf_counter() - start)
            with timer:
                start = time.perf_counter()
                forward(model, images, dtype)
                hooked.append(time.perf_counter() - start)
                totals = dict(timer.totals)
            for key in set(per_part) | set(totals):
                per_part[key].append(totals.get(key, 0.0))
        parts = {key: statistics.median(values) for key, values in per_part.items()}
        forward_seconds = statistics.median(plain)
        hooked_seconds = statistics.median(hooked)
        patch = (args.height // 14) * (args.width // 14)
        record = {
            "implementation": "upstream_pytorch",
            "method": "forward hooks, exclusive module time (tools/upstream_breakdown.py)",
            "upstream": str(Path(args.upstream).resolve()),
            "upstream_commit": upstream_commit(args.upstream),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "dtype": dtype,
            "autocast": dtype == "bfloat16",
            "frames": args.frames,
            "height": args.height,
            "width": args.width,
            "tokens": args.frames * (5 + patch),
            "forward_seconds": forward_seconds,
            "forward_samples": plain,
            "hooked_seconds": hooked_seconds,
            "hooked_samples": hooked,
            "hook_overhead": hooked_seconds / forward_seconds - 1,
            "parts_sum_seconds": sum(parts.values()),
            "components": component_summary(parts),
            "repeats": args.repeats,
            "load_average": {"before": load_before, "after": os.getloadavg()},
        }
        records.append(record)
        print(table(record), file=sys.stderr, flush=True)
    return records


def table(record: dict[str, Any]) -> str:
    lines = [f"upstream {record['dtype']} S={record['frames']} {record['height']}x{record['width']}: forward "
             f"{record['forward_seconds']:.3f} s, hooked {record['hooked_seconds']:.3f} s",
             f"{'component':<16} {'part':<16} {'seconds':>9} {'share':>7}"]
    for component, entry in record["components"].items():
        for part, values in entry["parts"].items():
            lines.append(f"{component:<16} {part:<16} {values['seconds']:>9.4f} {values['share']:>7.1%}")
    return "\n".join(lines)


def comma_list(text: str) -> tuple[str, ...]:
    return tuple(item.strip() for item in text.split(",") if item.strip())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--upstream", required=True, help="checkout of facebookresearch/vggt")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--width", type=int, default=224)
    parser.add_argument("--dtype", type=comma_list, default=DTYPES, help=f"comma list from {DTYPES}")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the records as a JSON array")
    args = parser.parse_args(argv)
    records = run(args)
    if args.json:
        print(json.dumps(records, indent=2))


if __name__ == "__main__":
    main()
