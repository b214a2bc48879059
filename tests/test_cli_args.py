"""The subcommands' numeric option types (torchgesture/cli/_args.py) and where they apply."""
from __future__ import annotations

import argparse
import re

import pytest

from torchgesture.cli import _args
from torchgesture.cli.__main__ import main


@pytest.mark.parametrize("kind, text, value", [
    ("finite", "-0.5", -0.5), ("finite", "1e3", 1000.0), ("positive", "0.1", 0.1), ("non_negative", "0", 0.0),
    ("positive_int", "3", 3), ("count", "0", 0), ("level", "0.05", 0.05), ("share", "1", 1.0), ("unit", "1", 1.0), ("fraction", "0", 0.0),
    ("sigma", "0.1", 0.1), ("sigma", "zhou", "zhou"),
])
def test_accepted(kind, text, value):
    assert getattr(_args, kind)(text) == value


@pytest.mark.parametrize("kind, text, message", [
    ("finite", "nan", "expected a finite number, got 'nan'"),
    ("finite", "-inf", "expected a finite number, got '-inf'"),
    ("finite", "two", "expected a number, got 'two'"),
    ("positive", "0", "expected a positive number, got '0'"),
    ("positive", "inf", "expected a finite number, got 'inf'"),
    ("non_negative", "-1e-9", "expected a non-negative number, got '-1e-9'"),
    ("positive_int", "0", "expected a positive integer, got '0'"),
    ("positive_int", "1.5", "expected an integer, got '1.5'"),
    ("count", "-1", "expected a non-negative integer, got '-1'"),
    ("level", "1", "expected a level in (0, 1), got '1'"),
    ("share", "0", "expected a positive number, got '0'"),
    ("share", "1.5", "expected a number in (0, 1], got '1.5'"),
    ("unit", "1.01", "expected a number in [0, 1], got '1.01'"),
    ("fraction", "1", "expected a number in [0, 1), got '1'"),
    ("sigma", "wide", "expected a positive number or one of median, zhou, mean, nn, got 'wide'"),
    ("sigma", "nan", "expected a positive number or one of median"),
])
def test_rejected(kind, text, message):
    with pytest.raises(argparse.ArgumentTypeError, match=re.escape(message)):
        getattr(_args, kind)(text)


@pytest.mark.parametrize("argv, message", [
    (["demo", "--minutes", "0"], "argument --minutes: expected a positive number, got '0'"),
    (["demo", "--dbn-iter", "0"], "argument --dbn-iter: expected a positive integer, got '0'"),
    (["train-dbn", "c", "--detections", "d.csv", "--region", "head", "--out", "m.pt", "--tol", "-1"],
     "argument --tol: expected a non-negative number, got '-1'"),
    (["train-dbn", "c", "--detections", "d.csv", "--region", "head", "--out", "m.pt", "--fps", "0"],
     "argument --fps: expected a positive number, got '0'"),
    (["render", "m.npz", "--out", "o.mp4", "--fps", "nan"], "argument --fps: expected a finite number, got 'nan'"),
    (["few-examples", "c", "--examples", "e.csv", "--gesture", "nod", "--region", "head", "--out", "o", "--sigma",
      "0"], "argument --sigma: expected a positive number or one of median, zhou, mean, nn, got '0'"),
])
def test_subcommands_check_numbers_as_they_parse(tmp_path, monkeypatch, capsys, argv, message):
    """A bad number stops the command with status 2 before it reads or writes anything."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
