"""Analysis: region statistics, recall, the ablation selectors and special-token treatments, Hilbert order,
each against a float64 brute force (full T x T softmax) or the golden fixtures."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxsparse.kernels import predict_block_mask
from jaxsparse.kernels.mask import SELECTORS, block_self_similarity

from jaxsparse.analysis import mask_recall, region_statistics
from jaxsparse.attention import SparseConfig, TokenLayout, global_attention, hilbert_tokens, split_tokens
from tests import analysis_reference as ref
from tests.sparse_cases import case_params, load_case

# 3 frames x (2 special + 5x6 patches): Tp = 90, blocks 32 / 16 -> nQ = 3, nKp = 6 (partial last blocks);
# the Pallas kernel needs power-of-two blocks >= 16
FRAMES, SPECIAL, GH, GW = 3, 2, 5, 6
LAYOUT = TokenLayout(FRAMES, SPECIAL, GH * GW, GH, GW)
BQ, BK = 32, 16
BLOCKS = {"block_q": BQ, "block_k": BK}


def _qkv(seed=0, dtype=np.float64, heads=2, dim=8):
    rng = np.random.default_rng(seed)
    # a shared direction per frame makes the pooled scores structured (not all blocks alike)
    base = rng.normal(size=(1, FRAMES, 1, heads, dim))
    shape = (1, FRAMES, SPECIAL + GH * GW, heads, dim)
    q, k, v = (rng.normal(size=shape) + 2 * base for _ in range(3))
    return tuple(a.reshape(1, LAYOUT.tokens, heads, dim).astype(dtype) for a in (q, k, v))


def test_analysis_region_statistics_equal_float64_brute_force():
    q, k, _ = _qkv()
    expected = ref.region_stats(q, k, FRAMES, SPECIAL, GH * GW)
    with jax.enable_x64(True):
        stats = jax.jit(lambda a, b: region_statistics(a, b, LAYOUT, chunk=7))(q, k)
        stats = {name: np.asarray(value) for name, value in stats.items()}
    for name, value in expected.items():
        assert stats[name].shape == (1, 2, 4) and stats[name].dtype == np.float64
        np.testing.assert_allclose(stats[name], value, atol=1e-6, rtol=0, err_msg=name)
    # P2S + P2P mass of every patch query is 1
    np.testing.assert_allclose(stats["row_mass_mean"][..., 2] + stats["row_mass_mean"][..., 3], 1, atol=1e-12)


def test_analysis_recall_is_one_at_sparsity_zero_and_matches_brute_force():
    q, k, _ = _qkv(1)
    with jax.enable_x64(True):
        full, _, _ = mask_recall(q, k, LAYOUT, SparseConfig(sparsity=0.0, cdf_threshold=0.3, **BLOCKS), chunk=16)
        np.testing.assert_allclose(np.asarray(full), 1.0, atol=1e-12)
        config = SparseConfig(sparsity=0.6, cdf_threshold=0.3, **BLOCKS)
        recall, sparsity, _ = mask_recall(q, k, LAYOUT, config, chunk=32)
        recall = np.asarray(recall)
    _, patch_idx = ref.token_kinds(FRAMES, SPECIAL, GH * GW)
    special_idx, _ = ref.token_kinds(FRAMES, SPECIAL, GH * GW)
    selected = ref.select_blocks(q[:, patch_idx], k[:, patch_idx], BQ, BK, 0.6, 0.3)
    allowed = ref.token_mask(selected, len(patch_idx), len(patch_idx), BQ, BK)
    probs = ref.full_softmax(q, k)[:, :, patch_idx]
    kept = (probs[..., patch_idx] * allowed).sum(-1) + probs[..., special_idx].sum(-1)
    np.testing.assert_allclose(recall, kept.mean(-1), atol=1e-10)
    assert 0.2 < float(sparsity) and np.all(recall < 1)


def _mask(q, k, **kwargs):
    return predict_block_mask(jnp.asarray(q), jnp.asarray(k), **BLOCKS, **kwargs)


def test_analysis_random_selector_keeps_the_paper_count_and_depends_on_the_seed():
    q, k, _ = (a.astype(np.float32) for a in _qkv(2))
    rule = {"sparsity": 0.5, "cdf_threshold": 0.6}
    paper = _mask(q, k, **rule)
    masks = [_mask(q, k, selector="random", seed=seed, **rule) for seed in (0, 1)]
    for mask in masks:
        np.testing.assert_array_equal(mask.counts, paper.counts)
        np.testing.assert_array_equal(mask.selected.sum(-1), paper.counts)
    assert not np.array_equal(masks[0].selected, masks[1].selected)
    assert not np.array_equal(masks[0].selected, paper.selected)
    again = _mask(q, k, selector="random", seed=0, **rule)
    np.testing.assert_array_equal(again.selected, masks[0].selected)


def test_analysis_topk_cdf_and_sparge_rules():
    q, k, _ = (a.astype(np.float32) for a in _qkv(3))
    rule = {"sparsity": 0.5, "cdf_threshold": 0.6}
    ratio = _mask(q, k, selector="topk", **rule)
    assert np.all(np.asarray(ratio.counts) == int(6 * 0.5))  # T = 96 tokens: 6 key blocks
    cdf = _mask(q, k, selector="cdf", **rule)
    expected_cdf = ref.select_blocks(q, k, BQ, BK, None, 0.6)
    np.testing.assert_array_equal(cdf.selected, expected_cdf)
    paper = _mask(q, k, **rule)
    # every block self-similar: sparge is the paper's rule; none: every block is kept
    np.testing.assert_array_equal(_mask(q, k, selector="sparge", similarity_threshold=-2.0, **rule).selected,
                                  paper.selected)
    assert np.all(_mask(q, k, selector="sparge", similarity_threshold=2.0, **rule).selected)
    # the self-similarity is the mean cosine similarity over the pairs of a block's tokens
    partial = np.asarray(block_self_similarity(jnp.asarray(k[:, :90]), BK))
    unit = k / np.linalg.norm(k, axis=-1, keepdims=True)
    last = unit[:, 80:90]  # the partial last block (10 tokens)
    np.testing.assert_allclose(partial[..., -1], np.einsum("bthd,bshd->bh", last, last) / 100, rtol=1e-5)
    sim = np.asarray(block_self_similarity(jnp.asarray(k), BK))
    threshold = float(np.median(sim))
    mixed = _mask(q, k, selector="sparge", similarity_threshold=threshold, **rule)
    forced = (sim <= threshold)[:, :, None, :] | (np.asarray(block_self_similarity(jnp.asarray(q), BQ))
                                                  <= threshold)[..., None]
    assert np.all(np.asarray(mixed.selected)[forced]) and not np.all(mixed.selected)


@functools.partial(jax.jit, static_argnames="program")
def _attend(q, k, v, rule, program):
    """One program per selector family and backend (`SparseConfig.program`), the rule traced: "topk_cdf",
    "topk" and "cdf" share one."""
    return global_attention(q, k, v, LAYOUT, program.with_rule(rule))


@pytest.mark.parametrize("selector", SELECTORS)
def test_analysis_every_selector_runs_on_every_backend(selector):
    q, k, v = (jnp.asarray(a, jnp.float32) for a in _qkv(4))
    base = SparseConfig(sparsity=0.5, cdf_threshold=0.6, selector=selector, similarity_threshold=0.3,
                        backend="masked", **BLOCKS)
    expected, stats = _attend(q, k, v, base.selection(), base.program())
    assert 0 < float(stats["block_sparsity"]) < 1
    for backend in ("gather", "pallas"):
        config = dataclasses.replace(base, backend=backend)
        out, other = _attend(q, k, v, config.selection(), config.program())
        np.testing.assert_allclose(out, expected, atol=2e-5, rtol=1e-4, err_msg=backend)
        np.testing.assert_allclose(other["block_sparsity"], stats["block_sparsity"])


def test_analysis_no_special_equals_float64_brute_force_with_specials():
    q, k, v = _qkv(5)
    config = SparseConfig(sparsity=0.5, cdf_threshold=0.5, specials="no_special", backend="masked", **BLOCKS)
    with jax.enable_x64(True):
        out, stats = global_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), LAYOUT, config)
        out = np.asarray(out)
        recall, _, _ = mask_recall(q, k, LAYOUT, config, chunk=16)
    # every token (specials too) pooled in model order, selected and masked like a patch
    selected = ref.select_blocks(q, k, BQ, BK, 0.5, 0.5)
    allowed = ref.token_mask(selected, LAYOUT.tokens, LAYOUT.tokens, BQ, BK)
    np.testing.assert_allclose(out, ref.masked_output(q, k, v, allowed), atol=1e-10)
    np.testing.assert_allclose(float(stats["block_sparsity"]), 1 - selected.mean(), atol=1e-12)
    np.testing.assert_allclose(recall, (ref.full_softmax(q, k) * allowed).sum(-1).mean(-1), atol=1e-10)
    # and it is not the paper's treatment on a case with special tokens
    paper, _ = global_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), LAYOUT,
                                dataclasses.replace(config, specials="dense_specials"))
    assert not np.allclose(out, paper, atol=1e-3)


@pytest.mark.parametrize("param", case_params())
def test_analysis_reference_quirk_reproduces_fixture_out_ref(param):
    case = load_case(param)
    q, k, v = case.qkv()
    layout = TokenLayout(case.frames, case.special, case.patch)
    config = SparseConfig(sparsity=case.rho, cdf_threshold=case.tau, pooling=case.pooling,
                          specials="reference_quirk", backend="gather")
    out, stats = jax.jit(lambda a, b, c: global_attention(a, b, c, layout, config))(q, k, v)
    out_ref = case["out_ref"].transpose(0, 2, 1, 3)
    np.testing.assert_allclose(out, out_ref, atol=2e-5, rtol=1e-4)
    np.testing.assert_allclose(float(stats["block_sparsity"]), float(case["sparsity_patch"]), atol=1e-6)
    if not np.allclose(case["out_ref"], case["out_ideal"], atol=1e-3):  # the quirk matters in this case
        assert not np.allclose(out, case["out_ideal"].transpose(0, 2, 1, 3), atol=1e-3)


def test_analysis_hilbert_blocks_each_frames_patches_along_the_curve():
    q, k, v = _qkv(6)
    config = SparseConfig(sparsity=0.5, cdf_threshold=0.5, backend="masked", hilbert=True, **BLOCKS)
    order = hilbert_tokens(LAYOUT)
    with jax.enable_x64(True):
        out, _ = global_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), LAYOUT, config)
        out = np.asarray(out)
    special_idx, patch_idx = ref.token_kinds(FRAMES, SPECIAL, GH * GW)
    permuted_patch = order[patch_idx]  # model-order token of each position of the blocked patch sequence
    selected = ref.select_blocks(q[:, permuted_patch], k[:, permuted_patch], BQ, BK, 0.5, 0.5)
    allowed_patch = ref.token_mask(selected, len(patch_idx), len(patch_idx), BQ, BK)
    allowed = np.zeros((1, 2, LAYOUT.tokens, LAYOUT.tokens), bool)
    allowed[:, :, special_idx] = True
    allowed[:, :, :, special_idx] = True
    allowed[:, :, permuted_patch[:, None], permuted_patch[None, :]] = allowed_patch
    np.testing.assert_allclose(out, ref.masked_output(q, k, v, allowed), atol=1e-10)
    with pytest.raises(ValueError, match="no patch grid"):
        global_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), TokenLayout(FRAMES, SPECIAL, GH * GW),
                         config)


def test_analysis_config_errors_name_the_argument():
    with pytest.raises(ValueError, match="selector must be one of"):
        SparseConfig(sparsity=0.5, selector="best")
    with pytest.raises(ValueError, match="selector 'cdf' needs a cdf_threshold"):
        SparseConfig(sparsity=0.5, selector="cdf")
    with pytest.raises(ValueError, match="specials must be one of"):
        SparseConfig(sparsity=0.5, specials="none")
    assert not SparseConfig(sparsity=0.0, cdf_threshold=0.5, selector="cdf").is_dense
    with pytest.raises(ValueError, match="grid_h x grid_w"):
        TokenLayout(1, 0, 10, 3, 3)
    assert split_tokens(jnp.zeros((1, LAYOUT.tokens, 1, 1)), LAYOUT)[1].shape[1] == FRAMES * GH * GW
