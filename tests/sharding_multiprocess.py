"""One of the two processes of `test_sharding.py::test_shard_multiprocess_matches_single_process`.

`python -m tests.sharding_multiprocess HOST:PORT PROCESS_ID OUT.json`: joins the other process through
`jax.distributed.initialize` (one CPU device each), reconstructs the same frames with a tiny VGGT on one
device and over the two-process mesh, and writes the relative L2 differences of the fields as JSON.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import numpy as np


def main(coordinator: str, process_id: int, path: str) -> None:
    try:  # CPU collectives across processes (gloo is the default where the option exists)
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except (AttributeError, ValueError):
        pass
    # a loaded CI machine can starve a process of CPU for minutes while the other compiles: generous heartbeats
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=2, process_id=process_id,
                               initialization_timeout=600, heartbeat_timeout_seconds=600)
    import jaxsparse
    from jaxsparse import models, sharding
    from jaxsparse.layers import DinoConfig
    from jaxsparse.models.dpt import DPTConfig
    from jaxsparse.models.vggt import CameraHeadConfig

    head = DPTConfig(features=16, out_channels=(8, 16, 16, 16), layers=(0, 1, 1, 1))
    cfg = dataclasses.replace(
        models.spec("vggt").preset("small"), embed_dim=64, depth=2, num_heads=2,
        dino=DinoConfig(embed_dim=64, depth=1, num_heads=2), camera=CameraHeadConfig(trunk_depth=1, num_heads=2),
        depth_head=dataclasses.replace(head, output_dim=2, activation="exp"),
        point_head=dataclasses.replace(head, output_dim=4, activation="inv_log"), track_head=None)
    model = models.init_random("vggt", cfg, 0)
    images = np.random.default_rng(0).uniform(0, 1, (4, 28, 70, 3)).astype(np.float32)
    single = jaxsparse.reconstruct(images, sparsity=0.5, model=model, preprocess="none")
    split = jaxsparse.reconstruct(images, sparsity=0.5, model=model, preprocess="none",
                                  mesh=sharding.frames_mesh(2), sequence_parallel="ring")
    rel = {}
    for key in ("world_points", "depth", "depth_conf", "extrinsic", "intrinsic"):
        a, b = np.asarray(getattr(split, key), np.float64), np.asarray(getattr(single, key), np.float64)
        rel[key] = float(np.linalg.norm(a - b) / np.linalg.norm(b))
    Path(path).write_text(json.dumps({"process_count": jax.process_count(), "devices": jax.device_count(),
                                      "rel_l2": rel}))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3])
