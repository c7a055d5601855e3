"""`jaxsparse bench model --breakdown`: the stages are the forward cut in pieces (run through every layer
they give the model's outputs), and the record's seconds, shares and sum check add up."""

from __future__ import annotations

import json

import pytest

from jaxsparse import models
from jaxsparse.attention import SparseConfig
from jaxsparse.benchmarks import breakdown
from jaxsparse.cli import main as cli_main
from jaxsparse.layers import DinoConfig
from jaxsparse.models.dpt import DPTConfig
from jaxsparse.models.pi3 import HeadDecoderConfig, Pi3Config
from jaxsparse.models.vggt import CameraHeadConfig, VGGTConfig

# head_dim 64; 2 frames of 6x7 patches = 84 patch tokens: two key blocks of the mask, so rho 0.5 drops one
FRAMES, HEIGHT, WIDTH = 2, 84, 98
TINY_DPT = dict(features=16, out_channels=(8, 16, 16, 16), layers=(0, 1, 1, 1))
TINY_VGGT = VGGTConfig(
    embed_dim=64, depth=2, num_heads=1, dino=DinoConfig(embed_dim=64, depth=1, num_heads=1),
    camera=CameraHeadConfig(trunk_depth=1, num_heads=1, mlp_ratio=1.0, iterations=2),
    depth_head=DPTConfig(output_dim=2, activation="exp", **TINY_DPT),
    point_head=None,  # the same stages as the depth head's
    track_head=None, dtype="float32",
)
TINY_PI3 = Pi3Config(
    embed_dim=64, decoder_depth=2, num_heads=1,
    encoder=DinoConfig(embed_dim=64, depth=1, num_heads=1, mask_token=False),
    head=HeadDecoderConfig(dim=64, depth=1, num_heads=1), point_dim=32, camera_dim=32, dtype="float32",
)
COMPOSITION_RTOL = 1e-5  # float32, same ops; only XLA's fusion and summation order differ


@pytest.fixture(scope="module")
def vggt_sparse_record():
    model = models.init_random("vggt", TINY_VGGT, seed=0)
    images = breakdown.sample_images(FRAMES, HEIGHT, WIDTH)
    return breakdown.breakdown(model, images, SparseConfig(sparsity=0.5), repeats=2, verify=True, progress=None)


def test_breakdown_vggt_sparse_stages_compose_to_the_forward(vggt_sparse_record):
    composition = vggt_sparse_record["composition_rel_l2"]
    assert set(composition) == {"pose_enc", "extrinsic", "intrinsic", "depth", "depth_conf"}
    for name, rel in composition.items():
        assert rel <= COMPOSITION_RTOL, f"{name}: the stages give rel L2 {rel:.2e} against the forward"


def test_breakdown_vggt_record_adds_up(vggt_sparse_record):
    record = vggt_sparse_record
    json.dumps(record)
    assert set(record["components"]) == {"encoder", "layout", "frame_blocks", "global_blocks", "camera_head",
                                         "depth_head"}
    assert set(record["components"]["global_blocks"]["parts"]) == {
        "norms_rope", "attention_proj", "layout", "mask", "attention", "mlp", "residual"}
    assert set(record["components"]["frame_blocks"]["parts"]) == {
        "norms_rope", "attention_proj", "attention", "mlp", "residual"}
    stages = {row["stage"]: row for row in record["stages"]}
    assert stages["global_blocks.mask"]["count"] == TINY_VGGT.depth
    assert stages["encoder.mlp"]["count"] == TINY_VGGT.dino.depth
    assert stages["camera_head"]["count"] == 1
    for row in record["stages"]:
        assert len(row["samples"]) == 2 and row["seconds"] == pytest.approx(row["seconds_each"] * row["count"])
    total = sum(row["seconds"] for row in record["stages"])
    assert record["stages_sum_seconds"] == pytest.approx(total)
    assert sum(entry["share"] for entry in record["components"].values()) == pytest.approx(1.0)
    assert record["sum_ratio"] == pytest.approx(total / record["forward_seconds"])
    assert record["sum_check"] == ("pass" if abs(record["sum_ratio"] - 1) <= breakdown.SUM_TOLERANCE else "fail")


def test_breakdown_pi3_stages_compose_to_the_forward():
    model = models.init_random("pi3", TINY_PI3, seed=0)
    images = breakdown.sample_images(FRAMES, HEIGHT, WIDTH)
    record = breakdown.breakdown(model, images, None, repeats=1, verify=True, progress=None)
    assert set(record["components"]) == {"encoder", "layout", "frame_blocks", "global_blocks", "head_decoders",
                                         "output_heads"}
    assert "mask" not in record["components"]["global_blocks"]["parts"]
    assert set(record["composition_rel_l2"]) == {"points", "local_points", "conf", "camera_poses"}
    for name, rel in record["composition_rel_l2"].items():
        assert rel <= COMPOSITION_RTOL, f"{name}: the stages give rel L2 {rel:.2e} against the forward"


@pytest.mark.parametrize(("flags", "message"), [
    (["--model", "mapanything"], "--breakdown: the stages are defined for vggt, pi3, got --model mapanything"),
    (["--part", "aggregator"], "--breakdown: breaks down the whole forward; drop --part aggregator"),
])
def test_breakdown_cli_refuses(capsys, flags, message):
    code = cli_main(["bench", "model", "--random-init", "--preset", "small", "--breakdown", "--frames", "1",
                     "--height", "14", "--width", "14", *flags])
    assert code == 2
    assert message in capsys.readouterr().err
