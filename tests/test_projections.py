"""Learned block-score projections (issue 15): the projection path of mask prediction against the golden
masks (identity, orthogonal, scaled), training on the small random-init VGGT with the example images,
recall on held-out sets rendered with new cameras, orbax save/load, resume, and refusals."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxsparse.kernels.mask import CDF_EPS, ratio_block_count
from PIL import Image

from jaxsparse import api, models, synthetic
from jaxsparse.attention import SparseConfig, TokenLayout, predict_mask, split_tokens
from jaxsparse.cli import main as cli_main
from jaxsparse.models import ForwardOptions
from jaxsparse.models.vggt import VGGTConfig
from jaxsparse.projections import (
    ProjectionError,
    ProjectionInfo,
    Projections,
    evaluate_recall,
    identity_projections,
    load_projections,
    model_info,
    save_projections,
    train_projections,
)
from jaxsparse.projections.weights import METADATA
from tests import toy_model  # noqa: F401 (registers the toy model: a model without projections)
from tests.sparse_cases import case_params, load_case

DATA = Path(__file__).resolve().parents[1] / "jaxsparse" / "data"
FRAMES = 4
WIDTH, HEIGHT = 112, 84  # 8 x 6 patches per frame: 4 frames = 192 patch tokens = 6 x 12 blocks of 32 x 16
BLOCKS = dict(block_q=32, block_k=16)
SCALE = 1.5  # W = SCALE * I multiplies every pooled score by SCALE^2


# --------------------------------------------------------------------------------------------------
# Mask prediction through the projection path (golden masks)


_predict = jax.jit(lambda q, k, w_q, w_k, config: predict_mask(q, k, config, {"w_q": w_q, "w_k": w_k}),
                   static_argnames=("config",))


def _hand_mask(pooled_q: np.ndarray, pooled_k: np.ndarray, scale2: float, rho: float | None, tau: float | None):
    """float64 selection rule on `scale2 * pq.pk / sqrt(D)`; also the smallest |cdf - (tau + eps)| (robustness)."""
    scores = scale2 * np.einsum("bhqd,bhkd->bhqk", pooled_q, pooled_k) / math.sqrt(pooled_q.shape[-1])
    prob = np.exp(scores - scores.max(-1, keepdims=True))
    prob /= prob.sum(-1, keepdims=True)
    order = np.argsort(-prob, axis=-1, kind="stable")
    cdf = np.cumsum(np.take_along_axis(prob, order, -1), -1)
    counts = np.full(prob.shape[:3], ratio_block_count(prob.shape[-1], rho) if rho is not None else 0)
    margin = np.inf
    if tau is not None:
        counts = np.maximum(counts, np.sum(cdf <= tau + CDF_EPS, -1))
        margin = float(np.min(np.abs(cdf - (tau + CDF_EPS))))
    counts = np.maximum(counts, 1)
    selected = np.zeros(prob.shape, bool)
    np.put_along_axis(selected, order, np.arange(prob.shape[-1]) < counts[..., None], axis=-1)
    return selected, margin


def _orthogonal(heads: int, dim: int, seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(heads, dim, dim)))
    return (q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[:, None, :]).astype(np.float32)


@pytest.mark.parametrize("case_param", case_params())
def test_projection_identity_orthogonal_and_scaled_masks_on_fixture_cases(case_param):
    case = load_case(case_param)
    layout = TokenLayout(case.frames, case.special, case.patch)
    q, k, _ = (jnp.asarray(a) for a in case.qkv())
    q, k = split_tokens(q, layout)[1], split_tokens(k, layout)[1]
    heads, dim = q.shape[2], q.shape[3]
    config = SparseConfig(sparsity=case.rho, cdf_threshold=case.tau, pooling=case.pooling, projections=True)
    eye = jnp.broadcast_to(jnp.eye(dim, dtype=jnp.float32), (heads, dim, dim))

    # identity weights, traced through the projection matmuls: exactly the training-free (golden) mask
    identity = _predict(q, k, eye, eye, config)
    np.testing.assert_array_equal(np.asarray(identity.selected), case["mask_patch"])
    np.testing.assert_array_equal(np.asarray(identity.counts), case["num_selected"])
    np.testing.assert_allclose(np.asarray(identity.pooled_prob), case["pooled_prob"], rtol=0, atol=1e-6)

    # one orthogonal W for q and k: (q W)(k W)^T = q k^T, every mask unchanged
    rotation = jnp.asarray(_orthogonal(heads, dim, seed=int(case["seed"])))
    rotated = _predict(q, k, rotation, rotation, config)
    np.testing.assert_array_equal(np.asarray(rotated.selected), case["mask_patch"])
    np.testing.assert_allclose(np.asarray(rotated.pooled_prob), case["pooled_prob"], rtol=0, atol=2e-6)

    # W = c I: scores times c^2. The ratio rule ranks the same blocks; the CDF rule sees a sharper softmax.
    scaled_eye = SCALE * eye
    if case.rho is not None and int(case["num_k_blocks_patch"]) >= 32:  # one large case: a compile more
        ratio_only = dataclasses.replace(config, cdf_threshold=None)
        np.testing.assert_array_equal(np.asarray(_predict(q, k, scaled_eye, scaled_eye, ratio_only).selected),
                                      np.asarray(_predict(q, k, eye, eye, ratio_only).selected))
    if case.pooling == "avg":  # the hand computation starts from the fixture's avg-pooled blocks
        expected, margin = _hand_mask(case["pooled_q"], case["pooled_k"], SCALE**2, case.rho, case.tau)
        assert margin > 1e-6, f"the scaled case is not robust in float32 (cdf margin {margin:.2e})"
        scaled = _predict(q, k, scaled_eye, scaled_eye, config)
        np.testing.assert_array_equal(np.asarray(scaled.selected), expected)
        if case.tau is not None and case.name in ("small_sink0", "cdf_only_peaked", "vggt_like_518x392"):
            assert not np.array_equal(expected, case["mask_patch"]), "scaling should change this CDF-rule mask"


def test_projection_predict_mask_refuses_missing_or_unwanted_weights():
    q = jnp.zeros((1, 256, 2, 8))
    eye = jnp.broadcast_to(jnp.eye(8), (2, 8, 8))
    with pytest.raises(ValueError, match=r"SparseConfig\(projections=True\) needs this layer's projection"):
        predict_mask(q, q, SparseConfig(sparsity=0.5, projections=True))
    with pytest.raises(ValueError, match="projection weights were given but SparseConfig.projections is False"):
        predict_mask(q, q, SparseConfig(sparsity=0.5), {"w_q": eye, "w_k": eye})
    with pytest.raises(ValueError, match=r"w_k must be a float array of shape \[2, 8, 8\]"):
        predict_mask(q, q, SparseConfig(sparsity=0.5, projections=True), {"w_q": eye, "w_k": eye[:, :4]})


# --------------------------------------------------------------------------------------------------
# The small random-init model: training, held-out recall, checkpoints


def small_vggt():
    """The small preset without its heads (they are dead code for the projections: only global attention counts)."""
    cfg = dataclasses.replace(VGGTConfig.small(), camera=None, depth_head=None, point_head=None, track_head=None,
                              dtype="float32")
    return models.init_random("vggt", cfg, seed=0)


@pytest.fixture(scope="module")
def model():
    return small_vggt()


@pytest.fixture(scope="module")
def example_set():
    """The shipped example images (224x168) at half size, the training set."""
    return np.stack([np.asarray(Image.open(p).convert("RGB").resize((WIDTH, HEIGHT), Image.Resampling.BICUBIC))
                     for p in sorted(DATA.glob("view_*.png"))])


@pytest.fixture(scope="module")
def heldout_sets():
    """Rendered for the test by the examples' generator with new cameras (seeded arcs), never the training images."""
    return [synthetic.make_scene(frames=FRAMES, width=WIDTH, height=HEIGHT, seed=seed, supersample=2).images
            for seed in (11, 12)]


TRAIN = dict(batch=1, frames=FRAMES, preprocess="none", seed=0, **BLOCKS)


@pytest.fixture(scope="module")
def trained(model, example_set, tmp_path_factory):
    output = tmp_path_factory.mktemp("train") / "run"
    run = train_projections(model, [example_set], 50, output=output, checkpoint_every=25, keep_checkpoints=None,
                            **TRAIN)
    return run, output


def test_projection_training_loss_decreases_over_50_steps(trained):
    run, output = trained
    assert run.losses.shape == (50,) and np.all(np.isfinite(run.losses))
    first, last = run.losses[:5].mean(), run.losses[-5:].mean()
    assert last < 0.8 * first, f"loss {first:.5f} -> {last:.5f}"
    assert sorted(p.name for p in output.iterdir()) == ["step_00000025", "step_00000050"]
    history = json.loads((output / "step_00000050" / "history.json").read_text())
    np.testing.assert_array_equal(history["loss"], run.losses)


def test_projection_trained_raise_recall_on_heldout_sets(model, trained, heldout_sets):
    run, _ = trained
    identity = identity_projections(run.projections.info)
    report = evaluate_recall(model, run.projections, heldout_sets, preprocess="none")
    baseline = evaluate_recall(model, identity, heldout_sets, preprocess="none")  # same program (traced weights)
    for row, base in zip(report["results"], baseline["results"], strict=True):
        # identity projections through the learned path give exactly the training-free recall
        assert base["learned"]["recall"] == base["training_free"]["recall"]
        assert row["training_free"] == base["training_free"]
    at = {row["sparsity"]: row for row in report["results"]}
    assert set(at) == {0.5, 0.75, 0.9}
    row = at[0.75]
    # measured: 0.3681 -> 0.3734 (+0.0053) after 50 steps; the bound is half of it
    assert row["learned"]["recall"] > row["training_free"]["recall"] + 0.0025, row
    for free, learned in zip(row["training_free"]["recall_per_set"], row["learned"]["recall_per_set"], strict=True):
        assert learned > free  # on every held-out set, not only on average


def test_projection_save_load_round_trip_is_bit_exact(model, trained, tmp_path):
    run, output = trained
    path = save_projections(tmp_path / "proj", run.projections)
    loaded = load_projections(path, model)
    assert loaded.info == run.projections.info and loaded.step == 50
    for name in ("w_q", "w_k"):
        got, want = getattr(loaded, name), getattr(run.projections, name)
        assert got.dtype == np.float32 and got.tobytes() == want.tobytes()
    latest = load_projections(output, model)  # a training folder: its latest checkpoint
    assert latest.step == 50 and latest.w_q.tobytes() == run.projections.w_q.tobytes()
    with pytest.raises(FileExistsError, match="exists and is not empty"):
        save_projections(path, run.projections)


def test_projection_resume_continues_step_count_and_optimizer_state(model, example_set, tmp_path):
    straight = train_projections(model, [example_set], 4, output=tmp_path / "a", checkpoint_every=2, **TRAIN)
    train_projections(model, [example_set], 2, output=tmp_path / "b", checkpoint_every=2, **TRAIN)
    resumed = train_projections(model, [example_set], 4, output=tmp_path / "b", checkpoint_every=2, resume=True,
                                **TRAIN)
    assert resumed.resumed_from == 2 and resumed.projections.step == 4
    np.testing.assert_array_equal(resumed.losses, straight.losses)  # history continued, same batches
    assert resumed.projections.w_q.tobytes() == straight.projections.w_q.tobytes()  # needs the Adam moments
    assert resumed.projections.w_k.tobytes() == straight.projections.w_k.tobytes()
    with pytest.raises(ValueError, match=r"other settings: learning_rate 0.001 \(now 0.01\)"):
        train_projections(model, [example_set], 6, output=tmp_path / "b", resume=True, learning_rate=1e-2, **TRAIN)
    with pytest.raises(FileExistsError, match="exists and is not empty"):
        train_projections(model, [example_set], 2, output=tmp_path / "b", **TRAIN)


def test_projection_learned_scores_inside_the_model_forward(model, trained, example_set):
    run, _ = trained
    images = jnp.asarray(example_set[None] / np.float32(255))
    # (identity == training-free inside the model: the recall test; here the sparse attention itself)
    options = ForwardOptions(sparse=SparseConfig(sparsity=0.75, projections=True, **BLOCKS), keep_all_layers=True)
    identity = api.run_model(model, images, options, projections=identity_projections(run.projections.info).weights())
    learned = api.run_model(model, images, options, projections=run.projections.weights())  # same program
    assert not np.allclose(learned["aggregator_outputs"], identity["aggregator_outputs"], atol=1e-4)
    np.testing.assert_array_equal(learned["attention_stats"]["block_sparsity"],
                                  identity["attention_stats"]["block_sparsity"])  # the ratio rule's fixed count
    with pytest.raises(ValueError, match=r"projections: SparseConfig\(projections=True\) needs the learned"):
        api.run_model(model, images, options)


# --------------------------------------------------------------------------------------------------
# Refusals


def test_projection_mismatched_checkpoints_are_refused(model, tmp_path, no_compile, capsys):
    example_set = sorted(DATA.glob("view_*.png"))
    info = model_info(model)
    for change, message in ((dict(global_layers=info.global_layers + 1), r"global_layers 7 \(this model: 6\)"),
                            (dict(heads=2, head_dim=128), r"heads 2 \(this model: 4\), head_dim 128"),
                            (dict(model="pi3"), r"model 'pi3' \(this model: 'vggt'\)")):
        other = identity_projections(dataclasses.replace(info, **change))
        path = save_projections(tmp_path / next(iter(change)), other)
        with pytest.raises(ProjectionError, match="trained for another model: " + message):
            load_projections(path, model)
        with pytest.raises(ProjectionError, match=message):
            api.reconstruct(example_set, sparsity=0.5, model=model, preprocess="none", projections=path)
    with pytest.raises(ValueError, match="projections: given, but the run is dense"):
        api.reconstruct(example_set, sparsity=0.0, model=model, projections=identity_projections(info))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / METADATA).write_text(json.dumps({"format": "other"}))
    with pytest.raises(ProjectionError, match="not a jaxsparse projections file"):
        load_projections(broken)
    with pytest.raises(ProjectionError, match="neither a projections folder"):
        load_projections(tmp_path / "heads" / "weights")  # the orbax subfolder of a projections folder
    with pytest.raises(ProjectionError, match=r"w_q must be float32 \[6, 4, 64, 64\]"):
        Projections(w_q=np.zeros((6, 4, 64, 32), np.float32), w_k=np.zeros((6, 4, 64, 64), np.float32), info=info)
    code = cli_main(["reconstruct", str(DATA), "--model", "toy", "--random-init", "--output", str(tmp_path / "out"),
                     "--projections", str(tmp_path / "global_layers")])
    assert code == 2
    err = capsys.readouterr().err
    assert "the toy model does not take learned block-score projections (supported: mapanything, pi3, vggt)" in err
    assert not (tmp_path / "out").exists()


def test_projection_info_and_training_arguments_are_checked(model, example_set):
    with pytest.raises(ProjectionError, match="pooling must be one of"):
        ProjectionInfo(model="vggt", global_layers=1, heads=1, head_dim=8, pooling="mean")
    with pytest.raises(ValueError, match="frames=5 per sample, but these sets have fewer images"):
        train_projections(model, [example_set], 1, frames=5)
    with pytest.raises(ValueError, match="warmup_cosine needs 0 < warmup_steps < steps"):
        train_projections(model, [example_set], 3, schedule="warmup_cosine", frames=FRAMES)
    with pytest.raises(ValueError, match="resume needs the output folder"):
        train_projections(model, [example_set], 3, resume=True, frames=FRAMES)
    with pytest.raises(ValueError, match=r"image_sets\[0\]: '/nonexistent' is not a directory of images"):
        train_projections(model, ["/nonexistent"], 3)
