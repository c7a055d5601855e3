"""Bad inputs of the `jaxsparse reconstruct` and `jaxsparse bench model` command lines: every numeric flag
at and beyond its bounds, missing or foreign inputs and outputs, failing writers, a full disk and an
interrupt during export. Refusals exit 2 with `error: <flag>: ...`, before the model is compiled, and
leave the file system as it was. (The converter's checkpoint cases are tested with the converter.)"""

from __future__ import annotations

import errno
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from jaxsparse import export
from jaxsparse.cli import main as cli_main
from tests import toy_model  # noqa: F401 (registers the toy model)
from tests.badinput import tree_digest

REPO = Path(__file__).resolve().parents[1]
H, W = 14, 21


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("scene")
    images = root / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        Image.fromarray(rng.integers(0, 256, (H, W, 3), dtype=np.uint8)).save(images / f"f{i}.png")
    return images


@pytest.fixture(autouse=True)
def private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("JAXSPARSE_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "xla-cache"))


def _run(args, capsys):
    code = cli_main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _toy(scene, output, *extra):
    return ["reconstruct", scene, "--model", "toy", "--random-init", "--output", output, *extra]


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--sparsity", "1"], "--sparsity / --cdf-threshold: .*the reference accepts 1"),
        (["--sparsity", "1.5"], r"sparsity must be a float in \[0, 1\), got 1.5"),
        (["--sparsity", "-0.1"], "got -0.1"),
        (["--sparsity", "nan"], "got nan"),
        (["--sparsity", "inf"], "got inf"),
        (["--sparsity", "half"], r"--sparsity: expected a number in \[0, 1\) or 'none'"),
        (["--sparsity", "none"], "neither sparsity"),
        (["--cdf-threshold", "0"], "the reference accepts 0"),
        (["--cdf-threshold", "1.01"], r"cdf_threshold must be a float in \(0, 1\]"),
        (["--cdf-threshold", "-1"], "got -1.0"),
        (["--cdf-threshold", "nan"], "got nan"),
        (["--conf-percentile", "-1"], r"--conf-percentile: expected a value in \[0, 100\], got -1.0"),
        (["--conf-percentile", "100.5"], "got 100.5"),
        (["--conf-percentile", "nan"], "got nan"),
        (["--conf-threshold", "inf"], "--conf-threshold: expected a finite number, got inf"),
        (["--conf-threshold", "nan"], "--conf-threshold: expected a finite number, got nan"),
        (["--seed", "-1"], "seed: expected a non-negative int, got -1"),
        (["--preset", "small"], "--preset: expected one of"),
        (["--backend", "masked", "--preprocess", "crop"], "the toy model takes only 'none'"),
    ],
)
def test_badinput_cli_refuses_flags(scene, tmp_path, capsys, no_compile, flags, message):
    code, out, err = _run(_toy(scene, tmp_path / "out", *flags), capsys)
    assert code == 2, err
    assert err.startswith("error: ") or "\nerror: " in err
    assert any(re.search(message, line) for line in err.splitlines()), err
    assert "Traceback" not in err and not (tmp_path / "out").exists()
    assert sorted(os.listdir(tmp_path)) == []


def test_badinput_cli_refuses_inputs_and_outputs(scene, tmp_path, capsys, no_compile):
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [
        (_toy(tmp_path / "nope", tmp_path / "o"), "images: .*nope.* does not exist"),
        (_toy(empty, tmp_path / "o"), "contains no image files"),
        (["reconstruct", scene, "--model", "toy", "--output", tmp_path / "o"], "--checkpoint: none given"),
        (["reconstruct", scene, "--model", "toy", "--checkpoint", tmp_path / "nope", "--output", tmp_path / "o"],
         "checkpoint: .*does not exist"),
        (["reconstruct", scene, "--model", "toy", "--checkpoint", empty, "--output", tmp_path / "o"],
         "is not a converted jaxsparse checkpoint"),
        (_toy(scene, tmp_path / "o", "--query-points", tmp_path / "nope.txt"), "--query-points: .* does not exist"),
    ]
    for args, message in cases:
        code, _, err = _run(args, capsys)
        assert code == 2 and re.search(message, err), (args, err)
        assert not (tmp_path / "o").exists()
    # Outputs: a file, a folder of someone else's files (with and without --overwrite): untouched.
    (tmp_path / "file").write_text("keep me")
    code, _, err = _run(_toy(scene, tmp_path / "file"), capsys)
    assert code == 2 and "exists and is not a directory" in err and (tmp_path / "file").read_text() == "keep me"
    theirs = tmp_path / "theirs"
    (theirs / "sub").mkdir(parents=True)
    (theirs / "thesis.tex").write_text("years of work")
    (theirs / "reconstruction.npz").write_bytes(b"not ours either")
    before = tree_digest(theirs)
    code, _, err = _run(_toy(scene, theirs), capsys)
    assert code == 2 and "exists and is not empty" in err
    code, _, err = _run(_toy(scene, theirs, "--overwrite"), capsys)
    assert code == 2 and "holds files jaxsparse did not write (['sub', 'thesis.tex'])" in err
    assert tree_digest(theirs) == before
    assert sorted(os.listdir(tmp_path)) == ["empty", "file", "theirs"]


def test_badinput_cli_accepts_the_bounds_and_sparsity_none(scene, tmp_path, capsys):
    out = tmp_path / "out"
    code, stdout, err = _run(_toy(scene, out, "--sparsity", "0", "--cdf-threshold", "1", "--ply",
                                  "--conf-percentile", "100"), capsys)
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["sparsity"] == 0.0 and summary["mean_block_sparsity"] == 0.0
    assert summary["outputs"] == ["points.ply", "reconstruction.npz"]
    code, stdout, err = _run(_toy(scene, out, "--sparsity", "none", "--cdf-threshold", "0.5", "--overwrite",
                                  "--conf-percentile", "0", "--ply"), capsys)
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["sparsity"] is None and summary["cdf_threshold"] == 0.5
    data = np.load(out / "reconstruction.npz")
    assert data["attention_block_sparsity"].shape == (2,) and np.all(data["attention_block_sparsity"] < 1)


def _existing_output(scene, tmp_path, capsys) -> tuple[Path, dict[str, str]]:
    out = tmp_path / "out"
    code, _, err = _run(_toy(scene, out, "--sparsity", "0", "--ply", "--colmap"), capsys)
    assert code == 0, err
    return out, tree_digest(out)


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


@pytest.mark.parametrize("failure", ["writer raises", "disk full in the PLY", "disk full in COLMAP images"])
def test_badinput_cli_failing_writer_keeps_the_previous_output(scene, tmp_path, capsys, monkeypatch, failure):
    out, before = _existing_output(scene, tmp_path, capsys)
    if failure == "writer raises":
        def broken(*args, **kwargs):
            raise RuntimeError("writer bug")

        monkeypatch.setattr(export, "write_colmap", broken)
    elif failure == "disk full in the PLY":
        from plyfile import PlyData

        def full_disk(self, stream):
            stream.write(b"ply\nformat binary_little_endian 1.0\n")  # part of the file, then the disk is full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        monkeypatch.setattr(PlyData, "write", full_disk)
    else:  # the COLMAP model copies the original image files: the disk fills up at the second one
        import shutil

        real_copy = shutil.copyfile
        calls = []

        def full_disk(source, target, *args, **kwargs):
            calls.append(target)
            if len(calls) == 2:
                Path(target).write_bytes(b"\x89PNG partial")
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return real_copy(source, target, *args, **kwargs)

        monkeypatch.setattr(shutil, "copyfile", full_disk)
    try:
        code, _, err = _run(_toy(scene, out, "--sparsity", "0", "--ply", "--colmap", "--overwrite", "--seed", "1"),
                            capsys)
    except RuntimeError as exc:  # an unexpected writer error is not hidden, and still changes nothing
        assert "writer bug" in str(exc)
    else:
        assert code == 2 and "No space left on device" in err, err
    assert tree_digest(out) == before
    assert _leftovers(tmp_path) == [] and _leftovers(out) == []


INTERRUPT = textwrap.dedent("""
    import signal, sys, time
    sys.path.insert(0, {repo!r})
    from plyfile import PlyData
    from tests import toy_model  # registers the toy model
    from jaxsparse.cli import main

    def interrupted(self, stream):  # a real SIGINT in the middle of writing points.ply
        stream.write(b"ply\\nformat binary_little_endian 1.0\\n")
        stream.flush()
        # to this thread: a process-wide kill may be taken by one of XLA's threads, after which a pause()
        # here would wait forever (seen under heavy load); the sleep loop lets Python run the handler
        signal.raise_signal(signal.SIGINT)
        for _ in range(1200):
            time.sleep(0.05)
        raise RuntimeError("SIGINT was not delivered within 60 s")

    # a shell's background job (`pytest &`) inherits SIGINT ignored; Python's own handler, as a terminal has it
    signal.signal(signal.SIGINT, signal.default_int_handler)
    PlyData.write = interrupted
    sys.exit(main(sys.argv[1:]))
""")


def test_badinput_cli_sigint_during_export_leaves_the_previous_output(scene, tmp_path, capsys):
    out, before = _existing_output(scene, tmp_path, capsys)
    script = tmp_path / "interrupt.py"
    script.write_text(INTERRUPT.format(repo=str(REPO)))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    args = [str(a) for a in _toy(scene, out, "--sparsity", "0", "--ply", "--colmap", "--overwrite", "--seed", "1")]
    result = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, env=env,
                            timeout=600)
    assert result.returncode != 0 and "KeyboardInterrupt" in result.stderr, result.stderr[-2000:]
    assert tree_digest(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["interrupt.py", "out"]  # no temporary folder left
    assert _leftovers(out) == []


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--frames", "0"], "--frames: expected a positive integer, got 0"),
        (["--height", "-14"], "--height: expected a positive integer, got -14"),
        (["--repeats", "0"], "--repeats: expected a positive integer, got 0"),
        (["--sparsity", "none"], "neither sparsity"),
        (["--sparsity", "0.5,1"], "the reference accepts 1"),
        (["--sparsity", ","], "--sparsity: expected a comma list of values"),
        (["--sparsity", "0,x"], r"--sparsity: expected a number in \[0, 1\) or 'none'.*got 'x'"),
        (["--height", "15"], "--height/--width: expected multiples of 7, got 15x21"),
    ],
)
def test_badinput_cli_bench_refuses_flags(capsys, flags, message):
    code, _, err = _run(["bench", "model", "--model", "toy", "--random-init", "--frames", "1", "--height", str(H),
                         "--width", str(W), *flags], capsys)
    assert code == 2 and re.search(message, err), err


def test_badinput_cli_bench_backend_is_a_choice(capsys):
    """`bench model --backend` takes the kernels' names only (argparse choices, as every --backend)."""
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["bench", "model", "--model", "toy", "--random-init", "--backend", "flash"])
    assert exit_info.value.code == 2
    assert "argument --backend: invalid choice: 'flash'" in capsys.readouterr().err


def test_badinput_cli_bench_runs_sparsity_none(capsys):
    code, stdout, err = _run(["bench", "model", "--model", "toy", "--random-init", "--frames", "2", "--height",
                              str(H), "--width", str(W), "--sparsity", "0,none", "--cdf-threshold", "1", "--json"],
                             capsys)
    assert code == 0, err
    dense, cdf = json.loads(stdout)
    assert dense["sparsity"] == 0.0 and dense["backend"] == "dense"
    assert cdf["sparsity"] is None and cdf["cdf_threshold"] == 1.0 and cdf["block_sparsity"] == 0.0
    assert cdf["theoretical_speedup"] is None  # no FLOP model for the toy model
