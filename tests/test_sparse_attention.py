"""Sparse global attention and the block-sparse backends against the golden outputs and each other."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxsparse.kernels import (
    block_mask_from_selected,
    block_sparse_attention,
    chunked_attention,
    dense_attention,
    gather_attention,
    masked_attention,
    predict_block_mask,
)

from jaxsparse.attention import (
    SparseConfig,
    TokenLayout,
    empty_stats,
    frame_attention,
    global_attention,
    hilbert_tokens,
    merge_tokens,
    predict_mask,
    split_tokens,
)
from tests.sparse_cases import case_params, load_case

SPARSE_BACKENDS = ("masked", "gather", "pallas")


def closed_form_skipped_fraction(mask_patch: np.ndarray, frames: int, special: int, patch: int) -> float:
    """1 - computed / T^2 from the block mask expanded to tokens (block_q 128, block_k 64)."""
    tokens, special_tokens, patch_tokens = frames * (special + patch), frames * special, frames * patch
    token_mask = np.repeat(np.repeat(mask_patch, 128, axis=2), 64, axis=3)[:, :, :patch_tokens, :patch_tokens]
    computed = (
        special_tokens * tokens  # special query rows: every key
        + patch_tokens * special_tokens  # patch queries x special keys
        + token_mask.sum(axis=(2, 3))  # patch queries x selected patch keys, [B, H]
    )
    return float(np.mean(1 - computed / tokens**2))


@pytest.mark.parametrize("backend", SPARSE_BACKENDS)
@pytest.mark.parametrize("case_param", case_params())
def test_sparse_global_attention_matches_fixture(case_param, backend):
    case = load_case(case_param)
    layout = TokenLayout(case.frames, case.special, case.patch)
    config = SparseConfig(sparsity=case.rho, cdf_threshold=case.tau, pooling=case.pooling, backend=backend)
    q, k, v = case.qkv()
    out, stats = jax.jit(lambda q, k, v: global_attention(q, k, v, layout, config))(q, k, v)

    expected = case["out_ideal"].transpose(0, 2, 1, 3)
    np.testing.assert_allclose(np.asarray(out), expected, atol=2e-5, rtol=1e-4)
    assert out.dtype == jnp.float32
    assert np.float32(stats["block_sparsity"]) == np.float32(case["sparsity_patch"])
    skipped = closed_form_skipped_fraction(case["mask_patch"], case.frames, case.special, case.patch)
    np.testing.assert_allclose(float(stats["skipped_fraction"]), skipped, rtol=1e-6, atol=1e-7)


def test_sparse_global_attention_x64_is_float64_throughout():
    case = load_case(case_params()[0].values[0])
    layout = TokenLayout(case.frames, case.special, case.patch)
    config = SparseConfig(sparsity=case.rho, cdf_threshold=case.tau, pooling=case.pooling, backend="gather")
    with jax.enable_x64(True):
        q, k, v = (jnp.asarray(x, jnp.float64) for x in case.qkv())
        out, stats = jax.jit(lambda q, k, v: global_attention(q, k, v, layout, config))(q, k, v)
        assert out.dtype == jnp.float64
        assert all(value.dtype == jnp.float64 for value in stats.values())
        # out_ideal is the float64 result rounded to float32
        np.testing.assert_allclose(np.asarray(out), case["out_ideal"].transpose(0, 2, 1, 3), atol=1e-6, rtol=1e-6)


def _qkv(key, batch=2, tokens=300, heads=2, dim=64, dtype=jnp.float32):
    keys = jax.random.split(jax.random.key(key), 3)
    return tuple(jax.random.normal(k, (batch, tokens, heads, dim), dtype) for k in keys)


@pytest.mark.parametrize("backend", ("auto",) + SPARSE_BACKENDS)
def test_sparse_zero_is_dense_for_every_backend(backend, monkeypatch):
    layout = TokenLayout(frames=3, special=5, patch=95)
    q, k, v = _qkv(0, tokens=layout.tokens)
    reference = jax.nn.dot_product_attention(q, k, v)
    # rho = 0 is dense whatever tau is: it never reaches a backend.
    for tau in (None, 0.5):
        assert SparseConfig(sparsity=0.0, cdf_threshold=tau, backend=backend).is_dense

    # Every block kept through the sparse path: tau = 1 with no ratio rule selects all blocks, so global
    # attention goes through mask prediction and the backend, and must equal dense attention exactly.
    import jaxsparse.attention as attention_module

    reached = []

    def spy(*args, backend, **kwargs):
        reached.append(backend)
        return block_sparse_attention(*args, backend=backend, **kwargs)

    monkeypatch.setattr(attention_module, "block_sparse_attention", spy)
    config = SparseConfig(sparsity=None, cdf_threshold=1.0, backend=backend)
    assert not config.is_dense
    out, stats = jax.jit(lambda q, k, v: global_attention(q, k, v, layout, config))(q, k, v)
    assert reached == [backend]
    np.testing.assert_allclose(np.asarray(out), np.asarray(reference), atol=1e-5, rtol=0)
    assert float(stats["block_sparsity"]) == 0.0
    assert abs(float(stats["skipped_fraction"])) < 1e-7  # float32 token-pair sums: a few ulp from 0

    # The backend itself on a rho = 0 mask (every block) is exact too.
    mask = predict_block_mask(q, k, sparsity=0.0)
    assert bool(jnp.all(mask.selected))
    full = jax.jit(lambda q, k, v, m: block_sparse_attention(q, k, v, m, backend=backend))(q, k, v, mask)
    np.testing.assert_allclose(np.asarray(full), np.asarray(reference), atol=1e-5, rtol=0)


@pytest.mark.parametrize("implementation", (None, "xla", "chunked"))
def test_sparse_dense_kernels_equal_dot_product_attention(implementation):
    q, k, v = _qkv(1, batch=3, tokens=333, dim=48)
    reference = jax.nn.dot_product_attention(q, k, v)
    out = jax.jit(lambda q, k, v: dense_attention(q, k, v, implementation=implementation))(q, k, v)
    np.testing.assert_allclose(np.asarray(out), np.asarray(reference), atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(frame_attention(q, k, v)), np.asarray(reference), atol=1e-5, rtol=0)


def test_sparse_chunked_dense_splits_batch_queries_and_keys():
    q, k, v = _qkv(2, batch=5, tokens=700, heads=3, dim=16)
    reference = jax.nn.dot_product_attention(q, k[:, :650], v[:, :650])
    # A tiny budget forces several batch chunks, query chunks and (ragged) key chunks.
    out = chunked_attention(q, k[:, :650], v[:, :650], q_chunk=128, chunk_bytes=1 << 18)
    np.testing.assert_allclose(np.asarray(out), np.asarray(reference), atol=1e-5, rtol=0)


def _masked_dense_reference(q, k, v, selected, block_q, block_k, sink_k=None, sink_v=None):
    """Token-level mask from a block map + sinks, through jax.nn.dot_product_attention."""
    q_len, k_len = q.shape[1], k.shape[1]
    token_mask = jnp.repeat(jnp.repeat(selected, block_q, axis=2), block_k, axis=3)[:, :, :q_len, :k_len]
    if sink_k is not None:
        k, v = jnp.concatenate([k, sink_k], 1), jnp.concatenate([v, sink_v], 1)
        sink_mask = jnp.ones(token_mask.shape[:3] + (sink_k.shape[1],), bool)
        token_mask = jnp.concatenate([token_mask, sink_mask], -1)
    return jax.nn.dot_product_attention(q, k, v, mask=token_mask)


@pytest.mark.parametrize("with_sinks", (False, True))
def test_sparse_backends_agree_on_random_block_maps(with_sinks):
    keys = jax.random.split(jax.random.key(4), 5)
    q = jax.random.normal(keys[0], (2, 300, 2, 32))
    k, v = (jax.random.normal(key, (2, 450, 2, 32)) for key in keys[1:3])
    sink_k, sink_v = (jax.random.normal(key, (2, 13, 2, 32)) for key in keys[3:]) if with_sinks else (None, None)
    selected = np.random.default_rng(9).random((2, 2, 3, 8)) < 0.4
    selected[..., 0] |= ~selected.any(-1)  # every row sees some block,
    selected[0, 0, 1] = True  # one row sees all of them,
    selected[1, 1, 2] = False  # and one row none (only the sinks, if any)
    mask = block_mask_from_selected(jnp.asarray(selected), q_len=300, k_len=450, block_q=128, block_k=64)
    reference = np.array(_masked_dense_reference(q, k, v, jnp.asarray(selected), 128, 64, sink_k, sink_v))
    if not with_sinks:  # a row that sees no key outputs 0 (the dense reference has no such notion)
        reference[1, 256:, 1] = 0
    for backend in SPARSE_BACKENDS:
        out = jax.jit(
            lambda q, k, v, m, sk, sv, b=backend: block_sparse_attention(q, k, v, m, sink_k=sk, sink_v=sv, backend=b)
        )(q, k, v, mask, sink_k, sink_v)
        np.testing.assert_allclose(np.asarray(out), reference, atol=1e-5, rtol=0, err_msg=backend)


def _blocky_qkv(key, tokens, heads=2, dim=32, strength=1.5):
    """Random q/k/v whose 128-/64-token blocks share a mean, so pooled scores are far from uniform."""
    keys = jax.random.split(jax.random.key(key), 5)
    q, k, v = (jax.random.normal(kk, (1, tokens, heads, dim)) for kk in keys[:3])
    q_means = jnp.repeat(jax.random.normal(keys[3], (1, -(-tokens // 128), heads, dim)), 128, axis=1)
    k_means = jnp.repeat(jax.random.normal(keys[4], (1, -(-tokens // 64), heads, dim)), 64, axis=1)
    return q + strength * q_means[:, :tokens], k + strength * k_means[:, :tokens], v


def test_sparse_gather_never_drops_blocks_beyond_its_step():
    q, k, v = _blocky_qkv(10, tokens=1100)
    # The CDF rule gives counts that vary per row, many far above one step of the gather loop.
    mask = predict_block_mask(q, k, sparsity=0.9, cdf_threshold=0.95)
    counts = np.asarray(mask.counts)
    assert counts.min() >= 1 and counts.max() > 4 and len(np.unique(counts)) > 2
    reference = masked_attention(q, k, v, mask)
    for blocks_per_step in (1, 3):
        out = gather_attention(q, k, v, mask, blocks_per_step=blocks_per_step, chunk_bytes=1 << 16)
        np.testing.assert_allclose(np.asarray(out), np.asarray(reference), atol=1e-5, rtol=0)
    # Dropping the blocks past the first step would change the output: the check can fail.
    truncated = dataclasses.replace(mask, counts=jnp.minimum(mask.counts, 3))
    dropped = gather_attention(q, k, v, truncated, blocks_per_step=3)
    assert float(jnp.max(jnp.abs(dropped - reference))) > 1e-3


def test_sparse_global_attention_in_scan_and_bf16():
    layout = TokenLayout(frames=2, special=3, patch=150)
    config = SparseConfig(sparsity=0.5, cdf_threshold=0.8, backend="gather")
    layers = jnp.stack(_qkv(11, batch=1, tokens=layout.tokens, dim=32))  # [3, B, T, H, D]
    xs = jnp.stack([layers, layers * 0.5])  # two "layers"

    def step(carry, qkv):
        out, stats = global_attention(qkv[0] + carry, qkv[1], qkv[2], layout, config)
        return carry + 0.1 * out, stats

    carry, stats = jax.jit(lambda xs: jax.lax.scan(step, jnp.zeros_like(layers[0]), xs))(xs)
    expected_carry = jnp.zeros_like(layers[0])
    for i in range(2):
        out, layer_stats = global_attention(xs[i, 0] + expected_carry, xs[i, 1], xs[i, 2], layout, config)
        expected_carry = expected_carry + 0.1 * out
        assert float(stats["skipped_fraction"][i]) == pytest.approx(float(layer_stats["skipped_fraction"]))
    np.testing.assert_allclose(np.asarray(carry), np.asarray(expected_carry), atol=1e-6)
    assert stats["block_sparsity"].shape == (2,)

    q, k, v = (x.astype(jnp.bfloat16) for x in layers)
    out16, _ = jax.jit(lambda q, k, v: global_attention(q, k, v, layout, config))(q, k, v)
    out32, _ = global_attention(*(x.astype(jnp.float32) for x in (q, k, v)), layout, config)
    assert out16.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(out16, np.float32), np.asarray(out32), atol=1e-2, rtol=1e-2)


def test_sparse_stats_of_dense_calls():
    layout = TokenLayout(frames=2, special=1, patch=20)
    q, k, v = _qkv(12, batch=1, tokens=layout.tokens, dim=16)
    _, stats = global_attention(q, k, v, layout, None)
    assert stats.keys() == empty_stats().keys()
    assert all(float(value) == 0.0 for value in stats.values())


def test_sparse_no_special_tokens_and_split_merge_roundtrip():
    layout = TokenLayout(frames=3, special=2, patch=7)
    x = jnp.arange(layout.tokens, dtype=jnp.float32).reshape(1, -1, 1, 1)
    special, patch = split_tokens(x, layout)
    assert special[0, :, 0, 0].tolist() == [0, 1, 9, 10, 18, 19]
    assert patch[0, :7, 0, 0].tolist() == list(range(2, 9))


def test_sparse_extra_tokens_are_dense_specials():
    """A layout's `extra` tokens (global-only, after the frames: MapAnything's scale token) are special:
    they see every key and every query sees them; a patch query sees its selected patch blocks, every
    frame's special keys and the extra keys (checked against the softmax of the allowed keys, in NumPy)."""
    layout = TokenLayout(frames=3, special=1, patch=20, extra=2)
    assert (layout.tokens, layout.frame_tokens, layout.special_tokens) == (65, 63, 5)
    x = jnp.arange(layout.tokens, dtype=jnp.float32).reshape(1, -1, 1, 1)
    special, patch = split_tokens(x, layout)
    assert special[0, :, 0, 0].tolist() == [0, 21, 42, 63, 64]
    np.testing.assert_array_equal(merge_tokens(special, patch, layout), x)
    assert hilbert_tokens(dataclasses.replace(layout, grid_h=4, grid_w=5))[-2:].tolist() == [63, 64]
    q, k, v = _qkv(21, batch=1, tokens=layout.tokens, dim=8, heads=2)
    config = SparseConfig(sparsity=0.5, block_q=16, block_k=16, backend="gather")
    out, _ = global_attention(q, k, v, layout, config)
    q_patch, k_patch = split_tokens(q, layout)[1], split_tokens(k, layout)[1]
    selected = np.asarray(predict_mask(q_patch, k_patch, config).selected)[0]  # [H, nQ, nK]
    assert not selected.all()
    patch_at = np.concatenate([f * 21 + 1 + np.arange(20) for f in range(3)])  # model order of each patch token
    allowed = np.ones((2, layout.tokens, layout.tokens), bool)  # [H, query, key]
    for i, row in enumerate(patch_at):
        allowed[:, row, patch_at] = np.repeat(selected[:, i // 16], 16, axis=-1)[:, : len(patch_at)]
    qn, kn, vn = (np.asarray(a[0], np.float64).transpose(1, 0, 2) for a in (q, k, v))  # [H, T, D]
    logits = np.where(allowed, qn @ kn.transpose(0, 2, 1) / np.sqrt(8), -np.inf)
    probs = np.exp(logits - logits.max(-1, keepdims=True))
    expected = (probs / probs.sum(-1, keepdims=True)) @ vn
    np.testing.assert_allclose(np.asarray(out[0]).transpose(1, 0, 2), expected, atol=2e-5)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"sparsity": 1.0}, r"SparseConfig: sparsity must be a float in \[0, 1\), got 1.0"),
        ({"sparsity": -0.5}, r"SparseConfig: sparsity must be a float in \[0, 1\), got -0.5"),
        ({"cdf_threshold": 0.0}, r"SparseConfig: cdf_threshold must be a float in \(0, 1\] or None, got 0.0"),
        ({"cdf_threshold": 1.01}, r"SparseConfig: cdf_threshold must be a float in \(0, 1\] or None, got 1.01"),
        ({"sparsity": None}, "SparseConfig: neither sparsity .* nor cdf_threshold"),
        ({"block_q": 0}, "SparseConfig: block_q must be a positive int, got 0"),
        ({"block_k": -1}, "SparseConfig: block_k must be a positive int, got -1"),
        ({"pooling": "mean"}, "SparseConfig: pooling must be one of"),
        ({"backend": "cuda"}, "SparseConfig: backend must be one of .*got 'cuda'"),
        ({"layers": (1, -2)}, "SparseConfig: layers must be None or a tuple of non-negative ints"),
    ],
)
def test_sparse_config_rejects_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SparseConfig(**kwargs)


def test_sparse_config_modes():
    assert SparseConfig().is_dense and not SparseConfig().layer_is_sparse(0)
    # rho = 0 keeps every block also with a CDF threshold (as predict_block_mask and the reference)
    assert SparseConfig(sparsity=0.0, cdf_threshold=0.9).is_dense
    cdf_only = SparseConfig(sparsity=None, cdf_threshold=0.9)
    assert not cdf_only.is_dense and cdf_only.sparsity is None and cdf_only.layer_is_sparse(0)
    assert SparseConfig(sparsity=0.5, layers=()).is_dense
    layered = SparseConfig(sparsity=0.5, layers=[3, 5])
    assert layered.layers == (3, 5) and layered.layer_is_sparse(5) and not layered.layer_is_sparse(4)
    assert hash(layered) == hash(SparseConfig(sparsity=0.5, layers=(3, 5)))


def test_sparse_attention_rejects_mismatched_inputs():
    layout = TokenLayout(frames=2, special=1, patch=40)
    q, k, v = _qkv(13, batch=1, tokens=layout.tokens, dim=16)
    config = SparseConfig(sparsity=0.5)
    with pytest.raises(ValueError, match="global_attention: q, k, v must all be"):
        global_attention(q, k[:, :-1], v, layout, config)
    with pytest.raises(ValueError, match="global_attention: q has 82 tokens but the layout"):
        global_attention(q, k, v, TokenLayout(frames=2, special=1, patch=41), config)
    mask = predict_block_mask(q, k, sparsity=0.5)
    with pytest.raises(ValueError, match="block_sparse_attention: backend must be one of"):
        block_sparse_attention(q, k, v, mask, backend="flash")
    with pytest.raises(ValueError, match="mismatched shapes"):
        block_sparse_attention(q, k, v[..., :8], mask, backend="gather")
    with pytest.raises(ValueError, match="does not match"):
        block_sparse_attention(q[:, :40], k, v, mask, backend="masked")
    with pytest.raises(ValueError, match="give sink_k and sink_v together"):
        block_sparse_attention(q, k, v, mask, sink_k=k, backend="masked")
    with pytest.raises(ValueError, match="dense_attention: mismatched shapes"):
        dense_attention(q, k[..., :8], v)
