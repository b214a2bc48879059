"""The examples in render/'s docstrings (setup.cfg's doctest run covers torchgesture/ only)."""
from __future__ import annotations

import doctest
import importlib

import pytest


@pytest.mark.parametrize("name", ["render.compat", "render.mesh", "render.skinning", "render.scene", "render.video"])
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
