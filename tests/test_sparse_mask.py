"""Block-mask prediction against the golden masks, plus the mask value's invariants and errors."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxsparse.kernels import BlockMask, block_mask_from_selected, predict_block_mask, ratio_block_count
from jaxsparse.kernels import mask as mask_lib
from jaxsparse.kernels.mask import SelectionRule, ratio_count

from jaxsparse.attention import TokenLayout, split_tokens
from tests.sparse_cases import case_params, load_case


def _patch_qk(case):
    layout = TokenLayout(case.frames, case.special, case.patch)
    q, k, _ = case.qkv()
    return split_tokens(jnp.asarray(q), layout)[1], split_tokens(jnp.asarray(k), layout)[1]


def _assert_compact_list(mask: BlockMask) -> None:
    """indices[:count] are exactly the selected blocks of the row, ascending; the rest repeat the last."""
    selected, indices, counts = (np.asarray(x) for x in (mask.selected, mask.indices, mask.counts))
    np.testing.assert_array_equal(counts, selected.sum(-1))
    for row in np.ndindex(counts.shape):
        expected = np.flatnonzero(selected[row])
        np.testing.assert_array_equal(indices[row][: counts[row]], expected)
        pad = expected[-1] if len(expected) else 0
        assert np.all(indices[row][counts[row]:] == pad)


@functools.partial(jax.jit, static_argnames="pooling")
def _predict(q, k, rule, pooling):
    """One program per (shape, pooling) for every case's rho and tau: the rule is traced."""
    return predict_block_mask(q, k, rule=rule, block_q=128, block_k=64, pooling=pooling)


@pytest.mark.parametrize("case_param", case_params())
def test_mask_matches_fixture(case_param):
    case = load_case(case_param)
    q_patch, k_patch = _patch_qk(case)
    mask = _predict(q_patch, k_patch, SelectionRule.of(case.rho, case.tau), case.pooling)

    np.testing.assert_array_equal(np.asarray(mask.selected), case["mask_patch"])
    np.testing.assert_array_equal(np.asarray(mask.counts), case["num_selected"])
    np.testing.assert_allclose(np.asarray(mask.pooled_prob), case["pooled_prob"], rtol=0, atol=1e-6)
    assert mask.pooled_prob.dtype == jnp.float32
    # 1 - mean as one correctly rounded division: equal to the fixture's float64 value in float32.
    assert np.float32(mask.block_sparsity()) == np.float32(case["sparsity_patch"])
    assert mask.num_q_blocks == int(case["num_q_blocks"]) and mask.num_k_blocks == int(case["num_k_blocks_patch"])
    if case.rho is not None:
        assert ratio_block_count(mask.num_k_blocks, case.rho) == int(case["topk_from_ratio"])
    assert mask.cap == mask.num_k_blocks  # the counts are data: a row may hold every block
    _assert_compact_list(mask)


def test_traced_ratio_count_is_the_binary64_count():
    """`ratio_count` of a traced rule equals `int(nK * (1 - rho))` in binary64, at and beside every
    boundary `rho = 1 - n / nK` (where a float32 product would be off by one)."""
    count = jax.jit(ratio_count, static_argnums=1)
    for num_blocks in (7, 10, 20, 49, 130):
        for n in range(num_blocks + 1):
            for rho in (1 - n / num_blocks, np.nextafter(1 - n / num_blocks, 0), np.nextafter(1 - n / num_blocks, 1)):
                if 0 <= rho < 1:
                    expected = ratio_block_count(num_blocks, float(rho))
                    assert int(count(SelectionRule.of(float(rho), None), num_blocks)) == expected, (num_blocks, rho)
    assert int(count(SelectionRule.of(None, 0.5), 10)) == 0  # no ratio rule


def test_mask_ratio_count_is_binary64_truncation():
    # spec 3.4: 1 - 0.8 = 0.19999999999999996 and 1 - 0.9 = 0.09999999999999998 in binary64
    assert ratio_block_count(10, 0.8) == 1
    assert ratio_block_count(10, 0.9) == 0
    assert ratio_block_count(20, 0.8) == 3
    assert ratio_block_count(49, 0.5) == 24


def _random_qk(key, tokens=(300, 520), heads=2, dim=32, dtype=jnp.float32):
    kq, kk = jax.random.split(jax.random.key(key))
    q = jax.random.normal(kq, (2, tokens[0], heads, dim), dtype)
    k = jax.random.normal(kk, (2, tokens[1], heads, dim), dtype)
    return q, k


def test_mask_rules_and_floor_of_one_block():
    q, k = _random_qk(0)  # nQ = 3, nK = 9 (last key block has 8 tokens)
    ratio = predict_block_mask(q, k, sparsity=0.95)  # int(9 * 0.05) = 0 -> forced to 1
    assert ratio.cap == 9
    np.testing.assert_array_equal(np.asarray(ratio.counts), 1)
    top = np.argmax(np.asarray(ratio.pooled_prob), axis=-1)
    np.testing.assert_array_equal(np.asarray(ratio.indices)[..., 0], top)

    cdf = predict_block_mask(q, k, cdf_threshold=0.6)
    prob = np.asarray(cdf.pooled_prob, np.float64)
    for row in np.ndindex(prob.shape[:3]):
        order = np.argsort(-prob[row], kind="stable")
        count = max(int(np.sum(np.cumsum(prob[row][order]) <= 0.6 + 1e-5)), 1)
        assert int(cdf.counts[row]) == count
        assert set(np.flatnonzero(np.asarray(cdf.selected[row]))) == set(order[:count])

    both = predict_block_mask(q, k, sparsity=0.5, cdf_threshold=0.6)
    np.testing.assert_array_equal(np.asarray(both.counts), np.maximum(np.asarray(cdf.counts), 4))
    assert both.cap == 9
    _assert_compact_list(both)


def test_mask_max_pooling_and_partial_blocks():
    q, k = _random_qk(1)
    mask = predict_block_mask(q, k, sparsity=0.5, pooling="max")
    q64, k64 = np.asarray(q, np.float64), np.asarray(k, np.float64)
    pooled_q = np.stack([q64[:, i : i + 128].max(1) for i in range(0, 300, 128)], 2)  # [B, H, nQ, D]
    pooled_k = np.stack([k64[:, j : j + 64].max(1) for j in range(0, 520, 64)], 2)
    scores = np.einsum("bhqd,bhkd->bhqk", pooled_q, pooled_k) / np.sqrt(32)
    prob = np.exp(scores - scores.max(-1, keepdims=True))
    np.testing.assert_allclose(np.asarray(mask.pooled_prob), prob / prob.sum(-1, keepdims=True), atol=1e-6)


def test_mask_dtypes_bf16_and_x64():
    q, k = _random_qk(2, dtype=jnp.bfloat16)
    mask = predict_block_mask(q, k, sparsity=0.5)
    assert mask.pooled_prob.dtype == jnp.float32 and mask.indices.dtype == jnp.int32
    with jax.enable_x64(True):
        q, k = _random_qk(2, dtype=jnp.float64)
        mask = predict_block_mask(q, k, sparsity=0.5, cdf_threshold=0.9)
        assert mask.pooled_prob.dtype == jnp.float64
        assert mask.indices.dtype == jnp.int32 and mask.counts.dtype == jnp.int32


def test_mask_from_selected_handles_empty_and_full_rows():
    rng = np.random.default_rng(0)
    selected = rng.random((1, 2, 4, 7)) < 0.4
    selected[0, 0, 0] = False
    selected[0, 1, 3] = True
    mask = block_mask_from_selected(jnp.asarray(selected), q_len=500, k_len=420, block_q=128, block_k=64)
    assert mask.cap == 7 and int(mask.counts.min()) == 0 and mask.pooled_prob is None
    _assert_compact_list(mask)
    with pytest.raises(ValueError, match=r"selected must be \[B, H, 4, 8\] .*got \(1, 2, 4, 7\)"):
        block_mask_from_selected(jnp.asarray(selected), q_len=500, k_len=500)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({}, "neither sparsity .* nor cdf_threshold"),
        ({"sparsity": 1.0}, r"sparsity must be a float in \[0, 1\), got 1.0"),
        ({"sparsity": -0.1}, r"sparsity must be a float in \[0, 1\), got -0.1"),
        ({"sparsity": True}, r"sparsity must be a float in \[0, 1\), got True"),
        ({"cdf_threshold": 0.0}, r"cdf_threshold must be a float in \(0, 1\] or None, got 0.0"),
        ({"cdf_threshold": 1.5}, r"cdf_threshold must be a float in \(0, 1\] or None, got 1.5"),
        ({"sparsity": 0.5, "block_q": 0}, "block_q must be a positive int, got 0"),
        ({"sparsity": 0.5, "block_k": -64}, "block_k must be a positive int, got -64"),
        ({"sparsity": 0.5, "block_k": 64.0}, "block_k must be a positive int, got 64.0"),
        ({"sparsity": 0.5, "pooling": "median"}, "pooling must be one of"),
    ],
)
def test_mask_rejects_bad_arguments(kwargs, message):
    q, k = _random_qk(3)
    with pytest.raises(ValueError, match=f"predict_block_mask: {message}"):
        predict_block_mask(q, k, **kwargs)


def test_mask_rejects_mismatched_shapes():
    q, k = _random_qk(4)
    with pytest.raises(ValueError, match="q and k must be .* equal B, H, D"):
        predict_block_mask(q, k[..., :16], sparsity=0.5)
    with pytest.raises(ValueError, match="q and k must be .* equal B, H, D"):
        predict_block_mask(q[0], k[0], sparsity=0.5)


def test_mask_hand_built_ratio_zero_and_cdf_only():
    """One query token against four one-token key blocks whose softmax is known: p = (0.05, 0.5, 0.3, 0.15).

    Sorted: blocks 1, 2, 3, 0 with CDF 0.5, 0.8, 0.95, 1.0. With D = 1 and q = 1, score_j = log p_j.
    """
    from jaxsparse import api
    from jaxsparse.attention import SparseConfig

    prob = np.array([0.05, 0.5, 0.3, 0.15])
    q = jnp.ones((1, 1, 1, 1), jnp.float32)
    k = jnp.asarray(np.log(prob).reshape(1, 4, 1, 1), jnp.float32)

    def kept(sparsity, tau):
        mask = predict_block_mask(q, k, sparsity=sparsity, cdf_threshold=tau, block_q=1, block_k=1)
        np.testing.assert_allclose(np.asarray(mask.pooled_prob)[0, 0, 0], prob, rtol=1e-6)
        return set(np.flatnonzero(np.asarray(mask.selected)[0, 0, 0]).tolist())

    # rho = 0 keeps every block whatever tau is (the ratio count int(4 * 1) = 4 is a lower bound).
    for tau in (0.4, 0.85, 1.0):
        assert kept(0.0, tau) == {0, 1, 2, 3}
        assert SparseConfig(sparsity=0.0, cdf_threshold=tau).is_dense
        assert api.sparse_config(0.0, tau) is None
    # rho = None: the CDF prefix alone (mass <= tau + 1e-5), at least one block.
    assert kept(None, 0.4) == {1}  # empty prefix -> the one-block floor: the top block
    assert kept(None, 0.85) == {1, 2}
    assert kept(None, 0.96) == {1, 2, 3}
    assert kept(None, 1.0) == {0, 1, 2, 3}
    config = api.sparse_config(None, 0.85)
    assert config is not None and config.sparsity is None and config.cdf_threshold == 0.85
    # Both rules: the larger count wins (int(4 * 0.5) = 2 beats the CDF's 0 at tau = 0.4).
    assert kept(0.5, 0.4) == {1, 2}
    assert kept(0.75, 0.96) == {1, 2, 3}


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"sparsity": 1.0}, "the reference accepts 1, but its ratio rule then keeps int"),
        ({"sparsity": 0.5, "cdf_threshold": 0.0}, "the reference accepts 0, but a prefix of mass <= 0"),
    ],
)
def test_mask_values_the_reference_accepts_are_refused_with_the_reason(kwargs, reason):
    from jaxsparse.attention import SparseConfig

    q, k = _random_qk(5)
    with pytest.raises(ValueError, match=reason):
        predict_block_mask(q, k, **kwargs)
    with pytest.raises(ValueError, match=reason):
        SparseConfig(**kwargs)


@pytest.mark.parametrize("selector", ["topk_cdf", "topk", "cdf"])
def test_mask_row_chunks_equal_the_whole_map(monkeypatch, selector):
    """Long sequences predict the mask over chunks of query-block rows: the same selection as one pass."""
    q = jax.random.normal(jax.random.key(1), (2, 700, 3, 16), jnp.float32)
    k = jax.random.normal(jax.random.key(2), (2, 650, 3, 16), jnp.float32)
    rule = {"topk_cdf": dict(sparsity=0.6, cdf_threshold=0.5), "topk": dict(sparsity=0.6),
            "cdf": dict(cdf_threshold=0.4)}[selector]
    # untraced: the chunk size is read at trace time
    monkeypatch.setattr(mask_lib, "_predict_block_mask", mask_lib._predict_block_mask.__wrapped__)
    predict = mask_lib.predict_block_mask
    whole = predict(q, k, block_q=32, block_k=16, selector=selector, **rule)
    row_bytes = 2 * 3 * whole.num_k_blocks * 4
    monkeypatch.setattr(mask_lib, "MASK_CHUNK_BYTES", 3 * row_bytes)  # 22 rows: 8 chunks of 3, the last padded
    chunked = predict(q, k, block_q=32, block_k=16, selector=selector, **rule)
    for field in ("selected", "indices", "counts"):
        np.testing.assert_array_equal(np.asarray(getattr(chunked, field)), np.asarray(getattr(whole, field)),
                                      err_msg=field)
    # the softmax is fused differently per chunk shape: float32 rounding, measured <= 2.6e-7 relative
    np.testing.assert_allclose(np.asarray(chunked.pooled_prob), np.asarray(whole.pooled_prob), rtol=1e-6, atol=0)
