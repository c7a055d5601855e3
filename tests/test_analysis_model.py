"""Analysis inside the model: layer skips (empty list through the skip path, one skipped layer vs a
hand-built model) and capture of the model's own q/k inside the jitted forward."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxsparse import api, layers, models
from jaxsparse.analysis import CaptureConfig, block_attention_mass, mask_quality, region_statistics
from jaxsparse.attention import SparseConfig, TokenLayout
from jaxsparse.models import ForwardOptions
from jaxsparse.models.vggt import CameraHeadConfig, VGGTConfig

FRAMES, SIZE = 3, 56  # 4 x 4 patches + 5 special tokens per frame


def tiny_vggt() -> models.ReconstructionModel:
    small = VGGTConfig.small()
    cfg = dataclasses.replace(
        small, depth=3, dino=dataclasses.replace(small.dino, depth=1), depth_head=None, point_head=None,
        track_head=None, camera=CameraHeadConfig(trunk_depth=1, num_heads=4, mlp_ratio=2.0, iterations=2),
        dtype="float32",
    )
    return models.init_random("vggt", cfg, seed=0)


@pytest.fixture(scope="module")
def model():
    return tiny_vggt()


@pytest.fixture(scope="module")
def images():
    return jnp.asarray(np.random.default_rng(0).uniform(0, 1, (1, FRAMES, SIZE, SIZE, 3)), jnp.float32)


def test_analysis_layer_skips_empty_list_and_one_skipped_layer(model, images):
    full = api.run_model(model, images)["pose_enc"]
    empty = api.run_model(model, images, ForwardOptions(skip_layers=()))["pose_enc"]
    np.testing.assert_allclose(empty, full, atol=1e-6, rtol=1e-6)

    sparse = SparseConfig(sparsity=0.5, block_q=16, block_k=8)
    skipped = api.run_model(model, images, ForwardOptions(sparse=sparse, skip_layers=(1,)))
    # hand-built: global block 1 with zero LayerScales is the identity (x + 0 * attn + 0 * mlp)
    graphdef, state = nnx.split(model)
    hand = nnx.merge(graphdef, jax.tree.map(jnp.copy, state))
    blocks = hand.aggregator.global_blocks
    for scale in (blocks.ls1.gamma, blocks.ls2.gamma):
        scale[...] = scale[...].at[1].set(0.0)
    expected = api.run_model(hand, images, ForwardOptions(sparse=sparse))
    np.testing.assert_allclose(skipped["pose_enc"], expected["pose_enc"], atol=1e-6, rtol=1e-6)
    assert not np.allclose(skipped["pose_enc"], full, atol=1e-4)
    sparsity = np.asarray(skipped["attention_stats"]["block_sparsity"])
    assert sparsity[1] == 0 and np.all(sparsity[[0, 2]] > 0)  # the skipped layer did no attention
    with pytest.raises(ValueError, match=r"skip_layers: \[3\] do not exist; the model has 3 global layers"):
        api.run_model(model, images, ForwardOptions(skip_layers=(3,)))


def test_analysis_capture_inside_the_jitted_forward(model, images):
    quality = SparseConfig(sparsity=0.5, cdf_threshold=0.5, block_q=16, block_k=8, backend="masked")
    capture = CaptureConfig(layers=(2, 0), mass=True, quality=(quality,), points=((0, 1, 2), (2, 3, 3)), top_k=3,
                            map_size=9, chunk=16, block_q=16, block_k=8)
    options = ForwardOptions(capture=capture, keep_all_layers=True)
    compiled, state, _ = api.compiled_forward(model, images, options)
    hlo = compiled.as_text().lower()
    for marker in ("callback", "outfeed", "infeed", " send(", " recv("):
        assert marker not in hlo, marker  # one program, nothing comes back to the host per layer
    out = compiled(state, images, {})
    got = out["attention_capture"]
    assert got["regions"]["mean"].shape == (2, 1, 4, 4)
    assert got["mass"].shape == (2, 1, 4, 3, 6 + 1)
    assert got["quality"]["recall"].shape == (2, 1, 1, 4)
    assert got["correspondences"]["weight"].shape == (2, 1, 2, FRAMES, 3)
    assert got["attention_map"].shape == (2, 1, 9, 9)

    # recompute layer 2 (slot 0) and layer 0 (slot 1) by hand from the model's own blocks, in one jitted
    # program (op by op it compiled some 200 small programs)
    cfg = model.cfg
    layout = TokenLayout(FRAMES, cfg.num_special, 16, 4, 4)
    c = cfg.embed_dim
    graphdef, state = nnx.split(model)

    @jax.jit
    def by_hand(state, images, second_round):
        agg = nnx.merge(graphdef, state).aggregator
        rope = layers.Rope2D.create(layers.patch_positions(4, 4, cfg.num_special), cfg.embed_dim // cfg.num_heads,
                                    cfg.rope_freq, jnp.float32)
        entering = {0: agg.tokens_in(images), 2: second_round}
        results = []
        for index in (2, 0):
            frame_out, _ = layers.layer_of(agg.frame_blocks, index)(entering[index], rope)
            block = layers.layer_of(agg.global_blocks, index)
            q, k, v = block.attn.project_qkv(block.norm1(frame_out), rope)
            q, k, v = (a.reshape(1, layout.tokens, *a.shape[2:]) for a in (q, k, v))
            results.append({"regions": region_statistics(q, k, layout),
                            "mass": block_attention_mass(q, k, layout, block_q=16, block_k=8, chunk=16),
                            "quality": mask_quality(q, k, v, layout, quality, chunk=16)})
        return results

    hand = jax.device_get(by_hand(state, images, out["aggregator_outputs"][1][0, ..., c:]))
    for slot, reference in enumerate(hand):
        for name, value in reference["regions"].items():
            np.testing.assert_allclose(got["regions"][name][slot], value, atol=2e-6, err_msg=name)
        np.testing.assert_allclose(got["mass"][slot], reference["mass"], atol=2e-6)
        quality_here = reference["quality"]
        np.testing.assert_allclose(got["quality"]["recall"][slot, 0], quality_here["recall"], atol=2e-6)
        np.testing.assert_allclose(got["quality"]["output_rel_l2"][slot, 0], quality_here["output_rel_l2"],
                                   atol=2e-5)
    np.testing.assert_allclose(got["mass"].sum(-1), 1, atol=1e-5)
    # cells are means of entries: weighted by the cell sizes they add up to T (every row sums to 1)
    sizes = np.bincount(np.arange(layout.tokens) * 9 // layout.tokens, minlength=9)
    np.testing.assert_allclose(np.einsum("lbij,i,j->lb", got["attention_map"], sizes, sizes), layout.tokens,
                               rtol=1e-5)
    corr = got["correspondences"]
    assert np.all((corr["y"] >= 0) & (corr["y"] < 4) & (corr["x"] >= 0) & (corr["x"] < 4))
    assert np.all(np.diff(np.asarray(corr["weight"]), axis=-1) <= 0)
    with pytest.raises(ValueError, match=r"capture: layers \[5\] do not exist"):
        api.run_model(model, images, ForwardOptions(capture=CaptureConfig(layers=(5,))))
