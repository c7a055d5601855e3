"""Lowering for a CUDA GPU on a host without one (the Triton and Mosaic GPU kernels' lowering tests)."""

from __future__ import annotations

import contextlib

import jax
from jax.sharding import AbstractDevice, AbstractMesh, AxisType, use_abstract_mesh

H100 = "NVIDIA H100 80GB HBM3"


@contextlib.contextmanager
def abstract_gpu(device_kind: str = H100):
    """Lower for this GPU on a host without one: jax >= 0.11 asks for an abstract GPU device (the
    Triton lowering reads its compute capability from it); older jax lowers without one and ignores it."""
    device = AbstractDevice(device_kind=device_kind, num_cores=132, platform="gpu")
    with use_abstract_mesh(AbstractMesh((1,), ("x",), axis_types=(AxisType.Explicit,), abstract_device=device)):
        yield


def lower_for_cuda(fn, *args) -> str:
    """The StableHLO text of `fn(*args)` lowered for CUDA on an abstract H100."""
    with abstract_gpu():
        return jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",)).as_text()
