"""Fixtures shared by the test modules."""

from __future__ import annotations

import os

import pytest

from jaxsparse import api


@pytest.fixture(scope="session", autouse=True)
def session_compilation_cache(tmp_path_factory):
    """The CLI turns on JAX's persistent compilation cache in `$JAXSPARSE_CACHE_DIR` (default: the user's
    `~/.cache/jaxsparse/xla`). Tests get a folder of their own, new each session: nothing is written to
    the user's cache, and no program compiled by an earlier run (or another jaxsparse version) answers."""
    previous = os.environ.get("JAXSPARSE_CACHE_DIR")
    os.environ["JAXSPARSE_CACHE_DIR"] = str(tmp_path_factory.mktemp("xla-cache"))
    yield
    if previous is None:
        os.environ.pop("JAXSPARSE_CACHE_DIR", None)
    else:
        os.environ["JAXSPARSE_CACHE_DIR"] = previous


@pytest.fixture
def no_compile(monkeypatch):
    """Fail the test if anything reaches the compiled forward (a refusal must come first)."""

    def refuse(*args, **kwargs):
        raise AssertionError("the model was compiled, but this input should have been refused before")

    monkeypatch.setattr(api, "compiled_forward", refuse)
