"""Drift of bfloat16 compute against float32 on a VGGT fixture set (prints JSON).

    python tools/bf16_drift.py [FIXTURE_SET_DIR]   (default ../shared/fixtures/vggt/tiny)
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxsparse.convert import convert_file

from jaxsparse import api, models

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.configs import vggt_config  # noqa: E402


def main() -> None:
    root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[2] / "shared/fixtures/vggt/tiny"
    cfg = vggt_config(root / "config.json")
    if hasattr(cfg, "track_head"):
        cfg = dataclasses.replace(cfg, track_head=None)
    _, flat, _ = convert_file("vggt", root / "model.safetensors", cfg, progress=None)
    io = np.load(root / "io.npz")
    images = jnp.asarray(io["images"]).transpose(0, 2, 3, 1)[None]
    results = {}
    outs = {}
    for dtype in ("float32", "bfloat16"):
        model = models.model_from_flat("vggt", dataclasses.replace(cfg, dtype=dtype), flat)
        outs[dtype] = jax.device_get(api.run_model(model, images))
    for name in ("pose_enc", "extrinsic", "depth", "depth_conf", "world_points", "world_points_conf"):
        a = np.asarray(outs["bfloat16"][name], np.float64)
        b = np.asarray(outs["float32"][name], np.float64)
        ref = np.asarray(io[name], np.float64)
        results[name] = {
            "bf16_vs_fp32_rel_l2": float(np.linalg.norm(a - b) / np.linalg.norm(b)),
            "bf16_vs_upstream_rel_l2": float(np.linalg.norm(a - ref) / np.linalg.norm(ref)),
            "fp32_vs_upstream_rel_l2": float(np.linalg.norm(b - ref) / np.linalg.norm(ref)),
        }
    print(json.dumps({"fixture": root.name, "aggregator_dtype": "bfloat16", "heads": "float32", **results}, indent=2))


if __name__ == "__main__":
    main()
