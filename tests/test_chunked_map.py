"""`layers.chunked_map`: the frame chunking of the heads compiles its function once for any row count."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsparse.layers import chunk_rows, chunked_map


def _rows(pair):
    a, b = pair
    return {"mixed": jnp.sin(a) + b[:, :1], "reduced": jnp.cos(b).sum(axis=1)}


@pytest.mark.parametrize("rows", [8, 9, 13])
def test_chunked_map_has_one_copy_of_fn_and_matches_one_call(rows):
    xs = (np.arange(rows * 3, dtype=np.float32).reshape(rows, 3) / 7,
          -np.arange(rows * 2, dtype=np.float32).reshape(rows, 2) / 5)
    program = jax.jit(lambda pair: chunked_map(_rows, pair, 4))
    # one `sin` in the whole program (the printed jaxpr holds its nested loop bodies): 9 and 13 rows have
    # no second copy of `_rows` for a remainder chunk
    assert str(jax.make_jaxpr(program)(xs)).count("= sin ") == 1
    out = program(xs)
    expected = {"mixed": np.sin(xs[0]) + xs[1][:, :1], "reduced": np.cos(xs[1]).sum(axis=1)}
    for name, value in expected.items():
        assert out[name].shape == value.shape
        np.testing.assert_allclose(out[name], value, rtol=1e-6, atol=1e-6, err_msg=name)


def test_chunk_rows_equal_divisors_else_balanced_with_overlap():
    assert [chunk_rows(n, 8) for n in (4, 8, 12, 13, 16, 20, 23, 512)] == [4, 8, 6, 7, 8, 5, 8, 8]
