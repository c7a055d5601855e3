"""MapAnything in float64 (x64 mode) against upstream's float64 outputs (`out64/`, a true float64
reference: the fixture generator resized the position table in float64 too): the `io.npz` cases, and
the per-view subsets of `io_subsets.npz` with the inputs `reconstruct` prepares from what a user gives
(z-depth, intrinsics, rays, quaternion poses; bit for bit what upstream's forward received)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.configs import mapanything_config
from tests.fixtures import fixture_params, resolve_set
from tests.test_mapanything_model import (
    CASES,
    case_inputs,
    check_outputs,
    fixture_images,
    jitted,
    load_model,
    subset_cases,
    subsets_file,
    user_inputs,
    view_entries,
)

FP64_REL_L2 = 1e-10


@pytest.mark.parametrize("param", fixture_params("mapanything"))
def test_mapanything_float64_matches_upstream_float64(param):
    path = resolve_set(param)
    io = dict(np.load(path / "io.npz"))
    subsets = subsets_file(path)
    with jax.enable_x64(True):
        cfg = dataclasses.replace(mapanything_config(path / "config.json"), dtype="float64")
        model = load_model(path, cfg)
        forward = jitted(model)
        for case in CASES:
            images, inputs = case_inputs(io, case, jnp.float64, rays=True)
            out = forward(images, inputs)
            check_outputs(out, io, case, "out64", FP64_REL_L2)
        for case in subset_cases(subsets):
            images = fixture_images(subsets, case)  # float64: reconstruct's images are float32 by contract
            prepared = model.preprocess(images.astype(np.float32), "none")
            inputs = model.prepare_inputs(prepared, **user_inputs(view_entries(subsets, case)))
            out = forward(jnp.asarray(images[None]), inputs)
            check_outputs(out, subsets, case, "out64", FP64_REL_L2)
