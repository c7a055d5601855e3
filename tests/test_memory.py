"""`jaxsparse.memory`: the estimate against XLA's compiled memory analysis on a config it was not tuned
on (compile only, abstract parameters), and the refusal of runs that would not fit, before compiling."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import jaxsparse
from jaxsparse import api, deprecation, memory, models
from jaxsparse.cli import main as cli_main
from jaxsparse.layers import DinoConfig
from jaxsparse.models import ForwardOptions
from jaxsparse.models.dpt import DPTConfig
from jaxsparse.models.vggt import CameraHeadConfig
from tests import toy_model


def _untuned_vggt():
    """A VGGT unlike the `small` preset the estimate was calibrated on: other widths, depth, heads."""
    head = DPTConfig(features=32, out_channels=(16, 32, 48, 48), layers=(0, 1, 2, 3))
    return dataclasses.replace(
        models.spec("vggt").preset("small"), embed_dim=128, depth=4, num_heads=2,
        dino=DinoConfig(embed_dim=128, depth=2, num_heads=2), camera=CameraHeadConfig(trunk_depth=1, num_heads=2),
        depth_head=dataclasses.replace(head, output_dim=2, activation="exp"),
        point_head=dataclasses.replace(head, output_dim=4, activation="inv_log"), track_head=None,
    )


def test_memory_estimate_matches_xla_on_an_untuned_config():
    cfg = _untuned_vggt()
    frames, image_hw = 5, (98, 140)
    graphdef, state = nnx.split(models.abstract_model("vggt", cfg))
    images = jax.ShapeDtypeStruct((1, frames) + image_hw + (3,), jnp.float32)
    options = ForwardOptions(sparse=api.sparse_config(0.5))
    compiled = api.lower_forward((graphdef, state), images, options, fields=True).compile()
    analysis = compiled.memory_analysis()
    xla = analysis.argument_size_in_bytes + analysis.output_size_in_bytes + analysis.temp_size_in_bytes
    estimate = memory.estimate(cfg, frames, image_hw, options.sparse)
    # exact but for parameters jit prunes as unused (VGGT's mask token); jax >= 0.11 also passes constants
    # hoisted out of the program (position tables) as arguments, which the estimate does not count
    pruned = estimate.parameters + estimate.inputs
    arguments = analysis.argument_size_in_bytes
    if jax.__version_info__ < (0, 11):
        assert arguments == pytest.approx(pruned, rel=1e-4)
    else:
        assert arguments >= pruned * (1 - 1e-4)
    assert estimate.outputs == pytest.approx(analysis.output_size_in_bytes, rel=0.01)
    assert estimate.total == pytest.approx(xla, rel=0.15), (estimate, analysis)


def test_memory_estimate_parts_and_arguments():
    cfg = models.spec("vggt").preset("small")
    one, four = memory.estimate(cfg, 1, (126, 126)), memory.estimate(cfg, 4, (126, 126))
    assert one.parameters == four.parameters and four.activations > one.activations and four.inputs == 4 * one.inputs
    assert memory.estimate(cfg, 4, (126, 126), tracking=True).parameters > four.parameters  # the track head
    # bfloat16 halves the working set on an accelerator; XLA CPU computes it in float32 and holds the bits of
    # each bfloat16 layer stack once more while its loop runs
    gpu = {"platform": "gpu"}
    assert (memory.estimate(cfg, 4, (126, 126), dtype="bfloat16", **gpu).activations
            < memory.estimate(cfg, 4, (126, 126), **gpu).activations)
    cpu_half = memory.estimate(cfg, 4, (126, 126), dtype="bfloat16", platform="cpu").activations
    stacks = memory._stacked_half_bytes("vggt", dataclasses.replace(cfg, dtype="bfloat16"))
    assert stacks > 0 and cpu_half >= memory.estimate(cfg, 4, (126, 126), dtype="bfloat16", **gpu).activations + stacks
    # a bfloat16 run holds the weights of its bfloat16 layers in bfloat16: exactly the bytes of the loaded model
    loaded = jaxsparse.load_model(None, model="vggt", preset="small", dtype="bfloat16")
    held = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(nnx.state(loaded)))
    assert memory.estimate(cfg, 4, (126, 126), dtype="bfloat16", tracking=True).parameters == held
    assert held < memory.estimate(cfg, 4, (126, 126), tracking=True).parameters  # float32 weights
    # the abstract state the compile-only benchmarks lower with holds the same dtypes
    _, abstract = models.abstract_loaded("vggt", dataclasses.replace(cfg, dtype="bfloat16"))
    assert [x.dtype for x in jax.tree.leaves(abstract)] == [x.dtype for x in jax.tree.leaves(nnx.state(loaded))]
    split = memory.estimate(cfg, 4, (126, 126), devices=2)
    assert split.parameters == four.parameters and split.inputs == four.inputs // 2
    with pytest.raises(ValueError, match="frames: expected a positive int, got 0"):
        memory.estimate(cfg, 0, (126, 126))
    with pytest.raises(ValueError, match="devices: expected a positive int"):
        memory.estimate(cfg, 1, (126, 126), devices=0)
    with pytest.raises(ValueError, match="not the config of a registered model"):
        memory.estimate(object(), 1, (126, 126))


def test_memory_estimate_follows_the_sparse_config():
    """One decision of "dense": rho 0 with a CDF threshold and `layers=()` are dense in the estimate as in
    the forward (`SparseConfig.is_dense`); the mask is sized by the config's blocks (learned projections'
    block sizes included); a rho number is the older spelling. VGGT-1B at 4096 frames over 8 devices (ring):
    where a sparse layer's block mask is the peak."""
    cfg = models.spec("vggt").preset("vggt-1b")

    def total(sparse=None, **kwargs):
        return memory.estimate(cfg, 4096, (126, 126), sparse, devices=8, sequence_parallel="ring", platform="gpu",
                               **kwargs).total

    dense, sparse = total(), total(jaxsparse.SparseConfig(sparsity=0.5))
    assert sparse > dense
    for config in (jaxsparse.SparseConfig(sparsity=0.0, cdf_threshold=0.7),
                   jaxsparse.SparseConfig(sparsity=0.5, layers=())):
        assert config.is_dense and total(config) == dense
    finer = jaxsparse.SparseConfig(sparsity=0.5, block_q=64, block_k=32, projections=True)
    assert total(finer) > sparse
    # per block pair and head: the bool map, an int32 index and the float32 working set (scores, probs, sort,
    # counts); the small preset has 4 heads, 8 x 256 patch tokens make 16 x 32 default blocks, 32 x 64 finer ones
    small = models.spec("vggt").preset("small")
    pair_bytes = 1 + 4 + 4 * 4
    assert (memory._mask_bytes(small, 8 * 256, 8 * 256, finer) - memory._mask_bytes(
        small, 8 * 256, 8 * 256, jaxsparse.SparseConfig(sparsity=0.5))) == pair_bytes * 4 * (32 * 64 - 16 * 32)
    assert memory._mask_bytes(small, 8 * 256, 8 * 256, jaxsparse.SparseConfig(sparsity=0.0)) == 0
    deprecation.reset()  # the older spelling warns once per process
    with pytest.warns(DeprecationWarning, match="pass the run's SparseConfig"):
        assert total(0.5) == sparse
    assert total(0.0, cdf_threshold=0.7) == dense


def test_memory_available_bytes(monkeypatch):
    monkeypatch.delenv(memory.LIMIT_VARIABLE, raising=False)
    available, source = memory.available_bytes()
    assert available > 0 and source == "MemAvailable"
    monkeypatch.setenv(memory.LIMIT_VARIABLE, "12345")
    assert memory.available_bytes() == (12345, memory.LIMIT_VARIABLE)
    monkeypatch.setenv(memory.LIMIT_VARIABLE, "lots")
    with pytest.raises(ValueError, match="JAXSPARSE_MEMORY_LIMIT: expected a number of bytes, got 'lots'"):
        memory.available_bytes()


def test_memory_refuses_before_compiling(monkeypatch, no_compile, tmp_path, capsys):
    model = models.init_random("toy", toy_model.ToyConfig(), 0)
    frames = np.random.default_rng(0).uniform(0, 1, (4, 14, 21, 3)).astype(np.float32)
    sparse = jaxsparse.SparseConfig(sparsity=0.5)  # reconstruct's default
    two = memory.estimate(model.cfg, 2, (14, 21), sparse).total
    three = memory.estimate(model.cfg, 3, (14, 21), sparse).total
    monkeypatch.setenv(memory.LIMIT_VARIABLE, str(int((two + three) / 2 / memory.SAFETY)))
    with pytest.raises(memory.MemoryLimitError, match=r"memory: 4 frames of 21x14 need about .* available "
                       r"\(JAXSPARSE_MEMORY_LIMIT\); what would fit: at most 2 frames of 21x14"):
        jaxsparse.reconstruct(frames, model=model)
    monkeypatch.setenv(memory.LIMIT_VARIABLE, "1000")
    with pytest.raises(memory.MemoryLimitError, match="not even 1 frame of this size"):
        jaxsparse.reconstruct(frames, model=model)
    folder = tmp_path / "images"
    folder.mkdir()
    from PIL import Image

    for i, frame in enumerate(frames):
        Image.fromarray((frame * 255).astype(np.uint8)).save(folder / f"{i}.png")
    code = cli_main(["reconstruct", str(folder), "--model", "toy", "--random-init", "--output", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "error: memory: 4 frames" in err and not (tmp_path / "o").exists()
