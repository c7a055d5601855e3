"""Bad per-view inputs of MapAnything (`reconstruct(..., intrinsics=, ray_directions=, depth=, poses=,
metric=)` and `jaxsparse reconstruct --inputs`): each refused with an error naming the key and the view,
before the model is compiled, and with nothing written. What is accepted reaches the forward as the masks
of exactly the views that have an input."""

from __future__ import annotations

import os
import re

import numpy as np
import pytest
from PIL import Image

import jaxsparse
from jaxsparse import api, models
from jaxsparse.cli import main as cli_main
from jaxsparse.models.mapanything import MapAnythingConfig

H, W = 28, 42
K = np.array([[40.0, 0, 21], [0, 40.0, 14], [0, 0, 1]])


@pytest.fixture(scope="module")
def model():
    return models.abstract_model("mapanything", MapAnythingConfig.small())  # never compiled here


def _images(views: int = 3) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (views, H, W, 3), dtype=np.uint8)


def _rays() -> np.ndarray:
    rays = np.zeros((H, W, 3))
    rays[..., 2] = 1.0
    return rays


def _pose(angle: float = 0.3) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    pose[:3, 3] = [0.1, 0.2, 0.3]
    return pose


def _with(value, view: int, entry, views: int = 3) -> list:
    """A per-view list with `entry` at `view`, `value` elsewhere."""
    return [entry if i == view else value for i in range(views)]


NAN_K = K.copy()
NAN_K[0, 2] = np.nan
INF_DEPTH = np.ones((H, W))
INF_DEPTH[3, 4] = np.inf
SCALED = _pose()
SCALED[:3, :3] *= 1.5
MIRRORED = _pose()
MIRRORED[:3, 0] *= -1
BOTTOM = _pose()
BOTTOM[3] = [0, 0, 1, 1]
NEGATIVE = np.ones((H, W))
NEGATIVE[5, 5] = -0.5
LONG_RAYS = _rays() * 2

CASES = {
    "intrinsics_and_rays": (dict(intrinsics=[K, K, None], ray_directions=[None, _rays(), None]),
                            r"intrinsics\[1\] / ray_directions\[1\] \(view 1, frame_0001\.png\): give one of them"),
    "depth_without_camera": (dict(intrinsics=[K, None, None], depth=[None, None, np.ones((H, W))]),
                             r"depth\[2\] \(view 2, frame_0002\.png\): depth needs the view's camera; give "
                             r"intrinsics\[2\] or ray_directions\[2\]"),
    "list_too_short": (dict(poses=[_pose(), _pose()]),
                       r"poses: expected one entry per view \(3 views; None for a view without one\), got a list of 2"),
    "array_too_long": (dict(intrinsics=np.stack([K] * 4)),
                       r"intrinsics: expected one entry per view along the first axis \(3 views\), got shape "
                       r"\(4, 3, 3\)"),
    "metric_list_length": (dict(poses=[_pose()] * 3, metric=[True, False]),
                           r"metric: expected one entry per view \(3 views"),
    "nan_intrinsics": (dict(intrinsics=_with(K, 1, NAN_K)),
                       r"intrinsics\[1\] \(view 1, frame_0001\.png\): 1 non-finite values \(NaN or inf\)"),
    "inf_depth": (dict(intrinsics=[K] * 3, depth=_with(None, 0, INF_DEPTH)),
                  r"depth\[0\] \(view 0, frame_0000\.png\): 1 non-finite values"),
    "nan_rays": (dict(ray_directions=_with(None, 2, np.full((H, W, 3), np.nan))),
                 r"ray_directions\[2\] \(view 2, frame_0002\.png\): \d+ non-finite values"),
    "nan_pose": (dict(poses=_with(_pose(), 1, np.full((4, 4), np.nan))),
                 r"poses\[1\] \(view 1, frame_0001\.png\): 16 non-finite values"),
    "scaled_rotation": (dict(poses=_with(_pose(), 2, SCALED)),
                        r"poses\[2\] \(view 2, frame_0002\.png\): expected a rigid transform \(a rotation"),
    "mirrored_rotation": (dict(poses=_with(_pose(), 1, MIRRORED)),
                          r"poses\[1\] \(view 1, frame_0001\.png\): expected a rigid transform .* det -1"),
    "bad_last_row": (dict(poses=_with(_pose(), 1, BOTTOM)),
                     r"poses\[1\] .*: the last row of a 4x4 pose must be \[0, 0, 0, 1\]"),
    "quaternion_not_unit": (dict(poses=_with(_pose(), 1, (np.array([0, 0, 0.5, 0.5]), np.zeros(3)))),
                            r"poses\[1\] .*: the quaternion \(x, y, z, w\) of a rotation has norm 1"),
    "negative_depth": (dict(intrinsics=[K] * 3, depth=_with(None, 1, NEGATIVE)),
                       r"depth\[1\] \(view 1, frame_0001\.png\): z-depth must be >= 0 \(0 = invalid\), got 1 "
                       r"negative values \(min -0\.5\)"),
    "depth_wrong_size": (dict(intrinsics=[K] * 3, depth=_with(None, 2, np.ones((H // 2, W // 2)))),
                         r"depth\[2\] \(view 2, frame_0002\.png\): expected shape \(28, 42\), got \(14, 21\)"),
    "rays_wrong_size": (dict(ray_directions=_with(None, 0, np.ones((H, W + 1, 3)))),
                        r"ray_directions\[0\] .*: expected shape \(28, 42, 3\), got \(28, 43, 3\)"),
    "rays_not_unit": (dict(ray_directions=_with(None, 0, LONG_RAYS)),
                      r"ray_directions\[0\] .*: expected unit vectors \(\|r\| = 1 within 0\.001\), got \|r\| in "
                      r"\[2, 2\]"),
    "pose_without_view0": (dict(poses=[None, _pose(), _pose()]),
                           r"poses\[0\] \(view 0, frame_0000\.png\): views \[1, 2\] have poses but view 0, the "
                           r"reference view"),
    "unknown_name": (dict(intrinsics={"frame_0001": K, "holiday.jpg": K}),
                     r"intrinsics: no image is named \['holiday\.jpg'\]"),
    "metric_not_bool": (dict(poses=[_pose()] * 3, metric=[True, "yes", False]),
                        r"metric\[1\] \(view 1, frame_0001\.png\): expected True or False, got 'yes'"),
    "metric_alone": (dict(metric=False), "metric: says whether the views' depth and pose translations are metric"),
    "bad_focal": (dict(intrinsics=_with(K, 0, np.diag([-1.0, 40.0, 1.0]))),
                  r"intrinsics\[0\] .*: focal lengths fx = K\[0, 0\] and fy = K\[1, 1\] must be > 0"),
    "pose_convention": (dict(poses=[_pose()] * 3, pose_convention="opengl"), "pose_convention: expected one of"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_badinput_mapanything_refused_before_the_model(model, no_compile, case):
    inputs, message = CASES[case]
    with pytest.raises(ValueError, match=message):
        jaxsparse.reconstruct(_images(), model=model, preprocess="none", **inputs)


def test_badinput_mapanything_inputs_not_altered(model, no_compile):
    """The caller's arrays are read, never written (resampling and conversions work on copies)."""
    depth = np.ones((H, W))
    k = K.copy()
    pose = _pose()
    before = [a.copy() for a in (depth, k, pose)]
    with pytest.raises(AssertionError, match="compiled"):  # accepted: stops only at the (refused) compile
        jaxsparse.reconstruct(_images(), model=model, preprocess="none", intrinsics=[k, None, k],
                              depth=[depth, None, None], poses=[pose, None, pose], pose_convention="world_to_camera")
    for a, b in zip((depth, k, pose), before, strict=True):
        np.testing.assert_array_equal(a, b)


# --- the command line -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mapanything") / "images"
    folder.mkdir()
    for i, image in enumerate(_images()):
        Image.fromarray(image).save(folder / f"view{i}.png")
    return folder


def _cli(scene, output, inputs, capsys, *extra):
    code = cli_main(["reconstruct", str(scene), "--model", "mapanything", "--random-init", "--preset", "small",
                     "--preprocess", "none", "--sparsity", "0", "--output", str(output), "--inputs", str(inputs),
                     *extra])
    return code, capsys.readouterr().err


CLI_CASES = {
    "negative_depth": ({"view0.intrinsics.txt": K, "view1.intrinsics.txt": K, "view1.depth.npy": NEGATIVE},
                       r"error: depth\[1\] \(view 1, view1\.png\): z-depth must be >= 0"),
    "depth_without_camera": ({"view2.depth.npy": np.ones((H, W))},
                             r"error: depth\[2\] \(view 2, view2\.png\): depth needs the view's camera"),
    "scaled_rotation": ({"view0.pose.txt": _pose(), "view1.pose.txt": SCALED},
                        r"error: poses\[1\] \(view 1, view1\.png\): expected a rigid transform"),
    "unknown_image": ({"view7.intrinsics.txt": K}, r"error: intrinsics: no image is named \['view7'\]"),
    "unknown_key": ({"view0.focal.txt": np.ones(1)}, r"error: --inputs: view0\.focal: unknown key 'focal'"),
    "intrinsics_twice": ({"view0.intrinsics.txt": K}, r"error: --inputs: intrinsics is given both in .* and by "
                                                       r"--intrinsics"),
}


@pytest.mark.parametrize("case", sorted(CLI_CASES))
def test_badinput_mapanything_cli_inputs_refused_nothing_written(scene, tmp_path, capsys, no_compile, case):
    files, message = CLI_CASES[case]
    folder = tmp_path / "inputs"
    folder.mkdir()
    for name, array in files.items():
        (np.save if name.endswith(".npy") else np.savetxt)(folder / name, array)
    extra = []
    if case == "intrinsics_twice":
        np.save(tmp_path / "k.npy", np.stack([K] * 3))
        extra = ["--intrinsics", str(tmp_path / "k.npy")]
    code, err = _cli(scene, tmp_path / "out", folder, capsys, *extra)
    assert code == 2, err
    assert re.search(message, err), err
    assert "Traceback" not in err and not (tmp_path / "out").exists()
    assert sorted(os.listdir(tmp_path)) == ["inputs"] + (["k.npy"] if extra else [])


def test_mapanything_cli_inputs_reach_the_forward(scene, tmp_path, capsys, monkeypatch):
    """An `.npz` keyed by image name (some keys for some views) arrives as the model inputs of exactly those
    views (the compile is intercepted: what matters here is what it would be given)."""
    seen = {}

    class Intercepted(Exception):
        pass

    def capture(module, batch, options, inputs, **kwargs):
        seen.update(inputs)
        raise Intercepted

    monkeypatch.setattr(api, "compiled_forward", capture)
    quat_pose = np.array([0, 0, np.sin(0.1), np.cos(0.1), 1, 2, 3])
    np.savez(tmp_path / "inputs.npz", **{"view0.png/intrinsics": K, "view0.png/pose": _pose(), "view0/metric": False,
                                         "view2/rays": _rays(), "view2/depth": np.full((H, W), 2.0),
                                         "view1.png/pose": quat_pose})
    with pytest.raises(Intercepted):
        _cli(scene, tmp_path / "out", tmp_path / "inputs.npz", capsys)
    masks = {key: np.asarray(seen[key])[0].tolist() for key in ("has_intrinsics", "has_ray_directions", "has_depth",
                                                                 "has_pose", "is_metric_scale")}
    assert masks == {"has_intrinsics": [True, False, False], "has_ray_directions": [True, False, True],
                     "has_depth": [False, False, True], "has_pose": [True, True, False],
                     "is_metric_scale": [False, True, True]}
    np.testing.assert_allclose(np.asarray(seen["camera_pose_quats"])[0, 1], quat_pose[:4], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(seen["depth_along_ray"])[0, 2], 2.0)
    assert not (tmp_path / "out").exists()


def test_mapanything_cli_inputs_name_video_frames(tmp_path, capsys, monkeypatch):
    """With a video, `--inputs` names the decoded frames as the video's frame names do (`<stem>_<index>`)."""
    from tests.test_cli_outputs import _write_video

    seen = {}

    class Intercepted(Exception):
        pass

    def capture(module, batch, options, inputs, **kwargs):
        seen.update(inputs)
        raise Intercepted

    monkeypatch.setattr(api, "compiled_forward", capture)
    clip = tmp_path / "orbit.mp4"
    _write_video(clip)
    np.savez(tmp_path / "inputs.npz", **{"orbit_000002/intrinsics": K})
    with pytest.raises(Intercepted):
        cli_main(["reconstruct", str(clip), "--stride", "2", "--max-frames", "2", "--model", "mapanything",
                  "--random-init", "--preset", "small", "--preprocess", "none", "--output", str(tmp_path / "out"),
                  "--inputs", str(tmp_path / "inputs.npz")])
    assert np.asarray(seen["has_intrinsics"])[0].tolist() == [False, True]  # frames 0 and 2 of the clip
    np.savez(tmp_path / "wrong.npz", **{"frame_0001/intrinsics": K})
    code = cli_main(["reconstruct", str(clip), "--stride", "2", "--max-frames", "2", "--model", "mapanything",
                     "--random-init", "--preset", "small", "--preprocess", "none", "--output", str(tmp_path / "out"),
                     "--inputs", str(tmp_path / "wrong.npz")])
    err = capsys.readouterr().err
    assert code == 2 and "intrinsics: no image is named ['frame_0001'] (the images: ['orbit_000000.png'" in err, err
    assert not (tmp_path / "out").exists()
