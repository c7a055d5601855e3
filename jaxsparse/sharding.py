"""The frames mesh: one reconstruction split over a 1-D device mesh along the frames.

Mesh and placement helpers only (no attention here; the sequence-parallel attention is
`jaxsparse.parallel`): the mesh axis `FRAMES_AXIS`, the mesh itself, partition specs, putting arrays on it
(`place`, across processes too) and gathering outputs back, and `frame_parallel` for the frame-wise parts
that run on each device's own frames (the heads). XLA's SPMD pass partitions the rest of the frame-wise
work (patch embedding, frame blocks) without communication.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

FRAMES_AXIS = "frames"
# the global-attention variants across devices ("auto", where offered, lets the memory estimate pick one)
SEQUENCE_PARALLEL = ("allgather", "ring")


def shard_map(fn, mesh: Mesh, in_specs, out_specs):
    """`jax.shard_map` (jax >= 0.7, both supported versions) or the older `jax.experimental` spelling."""
    top_level = getattr(jax, "shard_map", None)
    if top_level is not None:
        return top_level(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)
    from jax.experimental.shard_map import shard_map as legacy

    return legacy(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


def frames_mesh(devices: int | None = None) -> Mesh:
    """A 1-D mesh with axis `FRAMES_AXIS` over the first `devices` of `jax.devices()` (None: all)."""
    available = jax.devices()
    if devices is None:
        devices = len(available)
    if not isinstance(devices, int | np.integer) or isinstance(devices, bool) or devices < 1:
        raise ValueError(f"devices: expected a positive int, got {devices!r}")
    if devices > len(available):
        hint = (f"; on CPU start the process with XLA_FLAGS=--xla_force_host_platform_device_count={devices}"
                if available[0].platform == "cpu" else "")
        raise ValueError(f"devices: {devices} requested but only {len(available)} {available[0].platform} "
                         f"device(s) are visible (jax.devices()){hint}")
    return Mesh(np.array(available[:devices]), (FRAMES_AXIS,))


def mesh_devices(mesh: Mesh) -> int:
    """Devices along the frames axis of `mesh` (validated: a 1-D `Mesh` named `FRAMES_AXIS`)."""
    if not isinstance(mesh, Mesh):
        raise TypeError(f"mesh: expected a jax.sharding.Mesh, got {type(mesh).__name__}")
    if tuple(mesh.axis_names) != (FRAMES_AXIS,):
        raise ValueError(f"mesh: expected a 1-D mesh with the axis {FRAMES_AXIS!r} (jaxsparse.sharding.frames_mesh), "
                         f"got axes {tuple(mesh.axis_names)}")
    return int(mesh.shape[FRAMES_AXIS])


def check_frames(frames: int, devices: int) -> None:
    """Refuse a frame count that does not divide over the devices (padding frames would need key masking)."""
    if devices > 1 and frames % devices:
        lower, upper = frames - frames % devices, frames + devices - frames % devices
        choices = f"{lower} or {upper}" if lower else f"{upper}"
        raise ValueError(f"frames: {frames} frames do not divide over {devices} devices; pass a multiple of {devices} "
                         f"frames (e.g. {choices}) or a device count dividing {frames} (padding frames would need "
                         "key masking no kernel has)")


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def frames_sharding(mesh: Mesh, axis: int = 1) -> NamedSharding:
    """Arrays whose `axis` is the frames axis (images `[B, S, H, W, 3]`: axis 1), split over the mesh."""
    return NamedSharding(mesh, P(*([None] * axis), FRAMES_AXIS))


def place(tree: Any, sharding: NamedSharding) -> Any:
    """Every array leaf of `tree` put with `sharding`. Across processes (`jax.distributed`) every process
    passes the same full values and contributes the shards its devices hold."""
    if sharding.is_fully_addressable:
        return jax.tree.map(lambda x: jax.device_put(x, sharding), tree)

    def one(x):
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(one, tree)


def gather(tree: Any) -> Any:
    """Outputs of a sharded program as full arrays on every process (a no-op within one process)."""
    if all(getattr(x, "is_fully_addressable", True) for x in jax.tree.leaves(tree)):
        return tree
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def frame_parallel(fn, mesh: Mesh, xs: Any) -> Any:
    """`fn` of the pytree `xs` whose rows (axis 0) are split over `mesh`: each device applies it to its
    own rows (`fn` must treat rows independently); no communication."""
    spec = P(FRAMES_AXIS)
    return shard_map(fn, mesh, in_specs=(spec,), out_specs=spec)(xs)
