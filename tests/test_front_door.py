"""One decision, one place: the model options of every subcommand come from one front door
(`jaxsparse.cli_options`), `--sparsity` has one parser, choices are the library's constants; "dense / sparse /
skipped" is `attention.layer_mode`; what a mesh cannot run is refused in one place; the older spellings warn
once; no import circles. Nothing here compiles a model."""

from __future__ import annotations

import argparse
import re
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest
from flax import nnx
from jaxsparse.kernels import BACKENDS

from jaxsparse import cli_options, deprecation, models, sharding
from jaxsparse.analysis.capture import CaptureConfig
from jaxsparse.attention import DENSE, SKIPPED, SPARSE, SparseConfig, layer_mode
from jaxsparse.cli import build_parser
from jaxsparse.models import ForwardOptions
from jaxsparse.projections.train import TrainSettings

REPO = Path(__file__).resolve().parents[1]
# every subcommand that loads a model, as argv prefixes
MODEL_COMMANDS = (("reconstruct",), ("analyze",), ("train-projections",), ("eval-projections",), ("eval",),
                  ("bench", "model"), ("bench", "projections"))
FRONT_DOOR = ("--model", "--checkpoint", "--random-init", "--preset", "--seed")


def _subparser(parser: argparse.ArgumentParser, path: tuple[str, ...]) -> argparse.ArgumentParser:
    for name in path:
        action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = action.choices[name]
    return parser


def _group(parser: argparse.ArgumentParser, title: str) -> argparse._ArgumentGroup:
    return next(g for g in parser._action_groups if g.title == title)


def _help_section(text: str, title: str) -> list[str]:
    """The lines of `title:`'s section of a --help text, with the option lines' whitespace normalised."""
    lines = text.splitlines()
    start = lines.index(f"{title}:")
    section = []
    for line in lines[start + 1:]:
        if line and not line.startswith(" "):
            break
        section.append(" ".join(line.split()))
    return section


def test_front_door_every_model_command_takes_its_model_options_from_one_place(capsys):
    parser = build_parser()
    helps, sections = {}, {}
    for path in MODEL_COMMANDS:
        sub = _subparser(parser, path)
        group = _group(sub, cli_options.MODEL_GROUP)
        options = {s for action in group._group_actions for s in action.option_strings}
        assert set(FRONT_DOOR) <= options, (path, options)
        for action in sub._actions:  # nothing of the front door outside its group
            if set(action.option_strings) & set(FRONT_DOOR):
                assert action in group._group_actions, (path, action.option_strings)
        helps[path] = {action.option_strings[0]: (action.help, action.choices, action.default)
                       for action in group._group_actions if action.option_strings[0] != "--seed"}
        with pytest.raises(SystemExit):
            parser.parse_args([*path, "--help"])
        sections[path] = _help_section(capsys.readouterr().out, cli_options.MODEL_GROUP)
    first = MODEL_COMMANDS[0]
    for path in MODEL_COMMANDS[1:]:
        for flag in ("--model", "--checkpoint", "--random-init", "--preset"):
            assert helps[path][flag] == helps[first][flag], (path, flag)
    # the --help text: the same lines for the same options, wherever a command has them
    shared = [line for line in sections[first] if line.startswith(("--model", "--checkpoint", "--random-init"))]
    assert len(shared) == 3 and "Hugging Face model name" in " ".join(sections[first])
    for path in MODEL_COMMANDS[1:]:
        assert [line for line in sections[path] if line in shared] == shared, path
    # --checkpoint and --random-init exclude each other everywhere
    with pytest.raises(SystemExit):
        parser.parse_args(["bench", "model", "--checkpoint", "x", "--random-init"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_front_door_choices_are_the_library_constants():
    parser = build_parser()
    found = {"--backend": 0, "--sequence-parallel": 0}
    stack = [parser]
    while stack:
        current = stack.pop()
        for action in current._actions:
            if isinstance(action, argparse._SubParsersAction):
                stack.extend(action.choices.values())
            elif "--backend" in action.option_strings and action.type is None and action.nargs is None:
                if current.prog.endswith("bench attention"):  # a comma list of kernels and dense baselines
                    continue
                assert tuple(action.choices) == BACKENDS, current.prog
                found["--backend"] += 1
            elif "--sequence-parallel" in action.option_strings:
                assert tuple(action.choices) == ("auto",) + sharding.SEQUENCE_PARALLEL, current.prog
                found["--sequence-parallel"] += 1
    assert found["--backend"] >= 4 and found["--sequence-parallel"] >= 1, found


def test_front_door_sparsity_parser():
    values = cli_options.sparsity_values
    assert values("0,0.5, none,0.9") == (0.0, 0.5, None, 0.9)
    assert values("0.75", sweep=False) == (0.75,)
    with pytest.raises(ValueError, match=r"--sparsity: expected a comma list of values"):
        values(",")
    with pytest.raises(ValueError, match=r"--sparsities: expected a number in \[0, 1\) or 'none'.*got 'x'"):
        values("0.5,x", "--sparsities")
    with pytest.raises(ValueError, match="--sparsity: 'none' .* is not offered here"):
        values("none", allow_none=False)
    dense, cdf = cli_options.sparse_configs((0.0, None), 0.7, "gather")
    assert layer_mode(dense) == DENSE and layer_mode(cdf) == SPARSE and cdf.backend == "gather"
    with pytest.raises(ValueError, match=r"--sparsity / --cdf-threshold: .*neither sparsity"):
        cli_options.sparse_configs((None,), None)


def test_layer_mode_is_the_one_answer():
    """Dense / sparse / skipped of a run and of each global layer, for every spelling of the config."""
    assert layer_mode(None) == DENSE and layer_mode(None, 3) == DENSE
    assert layer_mode(SparseConfig(sparsity=0.0, cdf_threshold=0.9)) == DENSE  # rho = 0 keeps every block
    assert layer_mode(SparseConfig(sparsity=0.0, cdf_threshold=0.9, selector="cdf")) == SPARSE  # cdf ignores rho
    assert layer_mode(SparseConfig(sparsity=None, cdf_threshold=0.9)) == SPARSE
    assert layer_mode(SparseConfig(sparsity=0.5, layers=())) == DENSE
    some = SparseConfig(sparsity=0.5, layers=(1, 3))
    assert layer_mode(some) == SPARSE
    assert [layer_mode(some, i) for i in range(4)] == [DENSE, SPARSE, DENSE, SPARSE]
    assert [layer_mode(some, i, skip=(0, 3)) for i in range(4)] == [SKIPPED, SPARSE, DENSE, SKIPPED]
    assert layer_mode(None, 2, skip=(2,)) == SKIPPED and layer_mode(some, None, skip=(1,)) == SPARSE
    # the conveniences and the forward options ask it
    assert some.layer_is_sparse(3) and not some.layer_is_sparse(2) and SparseConfig().is_dense
    assert ForwardOptions(sparse=SparseConfig(sparsity=0.5, layers=())).sparse is None
    assert ForwardOptions(sparse=some).sparse == some


def test_mesh_refusals_are_one_place():
    """What a mesh does not run is refused where the options are built, naming the option (one device is a
    mesh too)."""
    mesh = sharding.frames_mesh(1)
    cases = [
        (dict(capture=CaptureConfig(layers=(0,))), "capture: attention capture is not supported with a mesh"),
        (dict(sparse=SparseConfig(sparsity=0.5, projections=True)),
         "projections: learned block-score projections are not supported with a mesh"),
        (dict(sparse=SparseConfig(sparsity=0.5, selector="random")), "selector 'random' is not supported across"),
        (dict(sparse=SparseConfig(sparsity=0.5, specials="no_special")), "specials 'no_special' is not supported"),
        (dict(sequence_parallel="tree"), r"sequence_parallel: expected one of \('allgather', 'ring'\)"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=message):
            ForwardOptions(mesh=mesh, **kwargs)
    # dense layers never reach the sparse-only rules; without a mesh every option is accepted
    assert ForwardOptions(mesh=mesh, sparse=SparseConfig(sparsity=0.0, selector="random")).parallel is not None
    assert ForwardOptions(capture=CaptureConfig(layers=(0,)), sparse=SparseConfig(sparsity=0.5, selector="random"))


def test_old_model_spelling_warns_once_with_what_to_use():
    """`model(images, sparse=..., keep_all_layers=...)` still runs for one release: it warns once, naming
    `options=ForwardOptions(...)`, and traces the program of the options spelling (VGGT's small preset, traced
    abstractly: nothing is allocated or compiled)."""
    model = models.abstract_model("vggt", models.spec("vggt").preset("small"))
    graphdef, state = nnx.split(model)
    images = jax.ShapeDtypeStruct((1, 2, 28, 28, 3), jnp.float32)
    config = SparseConfig(sparsity=0.5)

    def shapes(**call):
        return jax.eval_shape(lambda st, x: nnx.merge(graphdef, st)(x, **call), state, images)

    deprecation.reset()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        old = shapes(sparse=config, keep_all_layers=True)
        again = shapes(sparse=config, keep_all_layers=True)
    said = [w for w in caught if issubclass(w.category, DeprecationWarning) and "older spelling" in str(w.message)]
    assert len(said) == 1, [str(w.message) for w in caught]
    assert "pass options=ForwardOptions(sparse=..., keep_all_layers=...)" in str(said[0].message)
    new = shapes(options=ForwardOptions(sparse=config, keep_all_layers=True))
    assert jax.tree.structure(old) == jax.tree.structure(new) == jax.tree.structure(again)
    assert all(a.shape == b.shape for a, b in zip(jax.tree.leaves(old), jax.tree.leaves(new), strict=True))
    with pytest.raises(TypeError, match="give options= alone"):
        ForwardOptions.of_call(ForwardOptions(), (config,), {}, "VGGT")
    with pytest.raises(TypeError, match=r"unexpected arguments \['sparsity'\]"):
        ForwardOptions.of_call(None, (), {"sparsity": 0.5}, "VGGT")


def test_train_settings_are_the_one_option_object():
    settings = TrainSettings(steps=10, batch=2, frames=4)
    assert TrainSettings.of(settings) is settings
    assert TrainSettings.of(10, batch=2, frames=4) == settings  # the keyword convenience builds the same
    with pytest.raises(ValueError, match="batch given beside a TrainSettings"):
        TrainSettings.of(settings, batch=3)
    with pytest.raises(TypeError, match=r"unknown settings \['lr'\]"):
        TrainSettings.of(10, lr=0.1)


def test_no_import_circles_and_the_forward_imports_no_driver():
    """`tools/import_graph.py` over the package source: no circle (lazy imports included) and no module of the
    forward importing a driver (api, the command lines, benchmarks, analysis reports)."""
    sys.path.insert(0, str(REPO / "tools"))
    try:
        import import_graph
    finally:
        sys.path.remove(str(REPO / "tools"))
    found = import_graph.report()
    assert found["modules"] > 50 and found["cycles"] == [] and found["floor_violations"] == [], found
    assert "jaxsparse.parallel" in import_graph.modules() and "jaxsparse.analysis.memory" not in import_graph.modules()


def test_one_block_size_constant():
    """The paper's blocks are one constant (`kernels.mask.BLOCK_Q` / `BLOCK_K`); no default in the code (a typed
    parameter or field, a command-line default) spells them as numbers."""
    from jaxsparse.kernels.mask import BLOCK_K, BLOCK_Q

    assert (SparseConfig().block_q, SparseConfig().block_k) == (BLOCK_Q, BLOCK_K) == (128, 64)
    pattern = re.compile(r"block_[qk]\s*:\s*int\s*=\s*(128|64)\b|--block-[qk].*default=(128|64)\b")
    offenders = [f"{path.relative_to(REPO)}:{n}" for folder in ("jaxsparse", "kernels")
                 for path in sorted((REPO / folder).rglob("*.py"))
                 for n, line in enumerate(path.read_text().splitlines(), 1) if pattern.search(line)]
    assert offenders == [], offenders
