"""The API reference's docstring rewrites (docs/hooks/doctest_fences.py)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("griffe")
_spec = importlib.util.spec_from_file_location(
    "doctest_fences", Path(__file__).resolve().parents[1] / "docs" / "hooks" / "doctest_fences.py")
hooks = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(hooks)


def test_doctest_runs_are_fenced_until_the_blank_line():
    text = "Intro.\n\n>>> x = 1\n>>> [x]\n[1]\n\nAfter.\n    >>> y\n    2"
    assert hooks.fence_doctests(text) == ("Intro.\n\n```pycon\n>>> x = 1\n>>> [x]\n[1]\n```\n\nAfter.\n"
                                          "    ```pycon\n    >>> y\n    2\n    ```")


def test_existing_fences_are_left_alone():
    text = "```python\n>>> inside\n```"
    assert hooks.fence_doctests(text) == text


def test_grouped_parameters_repeat_per_name_only_in_parameter_sections():
    text = ("Args:\n    a, b: the inputs,\n        continued.\n    c: other.\n\n"
            "Returns:\n    x, y: a pair.")
    assert hooks.split_grouped_parameters(text) == (
        "Args:\n    a: the inputs,\n        continued.\n    b: the inputs,\n        continued.\n"
        "    c: other.\n\nReturns:\n    x, y: a pair.")
