"""The GPU path degrades instead of failing (`kernels.gpu_dispatch`), checked on CPU by playing a GPU: the
platform reads "gpu", so `auto` probes the Pallas kernels and cuDNN, whose lowering fails here as it would on
a GPU where they do not work; the run completes on the fallbacks with one warning each, with the outputs of
the fallbacks themselves; explicit backends still raise; the memory estimate follows the chosen paths."""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxsparse.kernels import block_mask_from_selected, block_sparse_attention, dense, gpu_dispatch, resolve_backend
from jaxsparse.kernels.dense import dense_attention, dense_working_bytes
from jaxsparse.kernels.gpu_dispatch import KernelFallbackWarning

import jaxsparse
from jaxsparse import api, memory, models
from tests import toy_model  # noqa: F401  (importing registers the toy model)


@pytest.fixture
def fresh_dispatch():
    """No probe or choice of an earlier test, before and after."""
    gpu_dispatch.reset()
    dense._warn_once.cache_clear()
    yield
    gpu_dispatch.reset()
    dense._warn_once.cache_clear()


@pytest.fixture
def on_gpu(monkeypatch, fresh_dispatch):
    """The kernels see a Hopper GPU (compute capability 9.0); everything still runs on the CPU."""
    monkeypatch.setattr(gpu_dispatch, "current_platform", lambda: "gpu")
    monkeypatch.setattr(gpu_dispatch, "compute_capability", lambda: "9.0")


def _fallback_warnings(caught) -> list[str]:
    return [str(w.message) for w in caught if issubclass(w.category, KernelFallbackWarning)]


def test_gpu_fallback_reconstruct_completes_on_gather_and_xla(on_gpu):
    api._COMPILED.clear()  # the forward must be traced here (the choice happens while tracing)
    model = models.init_random("toy", toy_model.ToyConfig(dtype="bfloat16"), 0)
    images = np.random.default_rng(0).uniform(size=(4, 56, 56, 3)).astype(np.float32)  # 4 x 64 patch tokens
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rec = jaxsparse.reconstruct(images, model=model, sparsity=0.5, preprocess="none")
    messages = _fallback_warnings(caught)
    sparse = [m for m in messages if "block-sparse attention" in m]
    dense_messages = [m for m in messages if "dense attention" in m]
    assert len(sparse) == 1 and len(dense_messages) == 1, messages
    assert "the Mosaic GPU kernel ('mosaic_gpu') failed" in sparse[0]
    assert "the Triton kernel ('pallas') failed" in sparse[0]
    assert "falling back to 'gather'" in sparse[0] and "bfloat16, head_dim 8, blocks 128x64" in sparse[0]
    assert "cuDNN's flash attention ('cudnn') failed" in dense_messages[0]
    assert "falling back to 'xla'" in dense_messages[0]
    assert float(rec.attention_stats["block_sparsity"].max()) > 0  # really sparse

    # the same program with the fallbacks named explicitly gives the same numbers, and nothing warns again
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        explicit = jaxsparse.reconstruct(images, model=model, sparsity=0.5, preprocess="none", backend="gather")
        assert resolve_backend("auto", jnp.bfloat16, head_dim=8) == "gather"  # decided once per process
    assert _fallback_warnings(caught) == []
    np.testing.assert_array_equal(rec.extras["token_norm"], explicit.extras["token_norm"])
    np.testing.assert_array_equal(rec.depth, explicit.depth)
    chosen = {record["what"]: record for record in gpu_dispatch.decisions()}
    assert chosen["block-sparse attention"]["chosen"] == "gather"
    assert sorted(chosen["block-sparse attention"]["failures"]) == ["mosaic_gpu", "pallas"]
    assert chosen["dense attention"]["chosen"] == "xla"


def test_gpu_fallback_dense_attention_equals_xla(on_gpu):
    rng = np.random.default_rng(1)
    q, k, v = (jnp.asarray(rng.standard_normal((2, 40, 2, 64)), jnp.bfloat16) for _ in range(3))
    with pytest.warns(KernelFallbackWarning, match=r"dense attention for bfloat16, head_dim 64, on compute capability "
                      r"9\.0, jax .*: cuDNN's flash attention \('cudnn'\) failed: .*falling back to 'xla'"):
        out = jax.jit(dense_attention)(q, k, v)
    np.testing.assert_array_equal(np.asarray(out, np.float32),
                                  np.asarray(jax.jit(functools.partial(dense_attention, implementation="xla"))(q, k, v),
                                             np.float32))
    assert dense.choose_dense_implementation(q, k) == "xla"


def test_gpu_fallback_explicit_backends_raise(on_gpu):
    rng = np.random.default_rng(2)
    q, k, v = (jnp.asarray(rng.standard_normal((1, 200, 2, 64)), jnp.bfloat16) for _ in range(3))
    mask = block_mask_from_selected(jnp.ones((1, 2, 2, 4), bool), q_len=200, k_len=200)
    for backend in ("pallas", "mosaic_gpu"):
        with warnings.catch_warnings():
            warnings.simplefilter("error", KernelFallbackWarning)
            with pytest.raises(Exception, match="interpret"):  # this CPU cannot compile them: the error surfaces
                jax.jit(functools.partial(block_sparse_attention, backend=backend, interpret=False))(q, k, v, mask)
    assert gpu_dispatch.decisions() == []  # nothing was probed


def test_gpu_fallback_probe_passes_and_checks_numbers(on_gpu, monkeypatch):
    """A kernel that compiles and agrees with the reference is chosen (the Triton kernel in its interpreter
    plays a working one); one that compiles but computes wrong numbers falls back like one that fails."""
    monkeypatch.setattr(gpu_dispatch, "compute_capability", lambda: "8.0")  # not a Hopper: Triton first
    from jaxsparse.kernels import pallas_attention

    monkeypatch.setattr(gpu_dispatch, "sparse_kernel", lambda name: functools.partial(pallas_attention, interpret=True))
    with warnings.catch_warnings():
        warnings.simplefilter("error", KernelFallbackWarning)
        assert resolve_backend("auto", jnp.float32, head_dim=64) == "pallas"

    def wrong(q, k, v, mask, sink_k=None, sink_v=None):
        return jnp.zeros_like(q)

    monkeypatch.setattr(gpu_dispatch, "sparse_kernel", lambda name: wrong)
    with pytest.warns(KernelFallbackWarning, match="wrong results: max abs error"):
        assert resolve_backend("auto", jnp.float32, head_dim=64, sinks=False) == "gather"


def test_gpu_fallback_memory_estimate_follows_the_chosen_paths(on_gpu, monkeypatch):
    monkeypatch.setattr(gpu_dispatch, "compute_capability", lambda: "8.0")  # the Triton kernel's index copy
    cfg = models.spec("vggt").preset("small")
    sparse = jaxsparse.SparseConfig(sparsity=0.5)
    tokens = 5 * 81  # 5 frames of 126 x 126 (9 x 9 patches): 4 x 7 blocks, an odd row the Triton kernel pads
    with pytest.warns(KernelFallbackWarning):
        fell_back = (memory._mask_bytes(cfg, tokens, tokens, sparse, "gpu", 2),
                     memory._dense_attention_bytes(cfg, 4, 81, 5, 2, "gpu", sparse))
        estimate_fell_back = memory.estimate(cfg, 4, (126, 126), sparse, "bfloat16", platform="gpu")
    gpu_dispatch.reset()
    monkeypatch.setattr(gpu_dispatch, "_probe_sparse", lambda name, config: None)  # every kernel works
    monkeypatch.setattr(gpu_dispatch, "_probe_cudnn", lambda name, config: None)
    works = (memory._mask_bytes(cfg, tokens, tokens, sparse, "gpu", 2),
             memory._dense_attention_bytes(cfg, 4, 81, 5, 2, "gpu", sparse))
    estimate_works = memory.estimate(cfg, 4, (126, 126), sparse, "bfloat16", platform="gpu")
    pairs = cfg.num_heads * 4 * 7  # per head
    assert works[0] - fell_back[0] == 4 * pairs  # the Triton kernel pads a copy of the indices; gather reads them
    assert works[1] == 0  # cuDNN's flash attention holds no logits
    # XLA's fallback holds the largest call's float32 logits and their exponentials: the frame attention
    # (4 frames x 86 tokens) or the special queries' global attention (20 x 344 tokens)
    assert fell_back[1] == dense_working_bytes(4, cfg.num_heads, 86, 86, "xla") == 2 * 4 * 4 * 86 * 86 * 4
    # in the whole estimate (the mask is inside the largest working set, here one block's, so only the logits show)
    assert estimate_fell_back.activations - estimate_works.activations == fell_back[1]
