"""argparse value types shared by the subcommands: a bad value names what was expected.

Every numeric option of the subcommands takes one of these types, so a bad value stops the
command while its arguments are parsed (exit status 2, argparse's ``argument --flag: ...``),
before any file is read.

>>> positive("2.5"), count("0"), positive_int("3"), non_negative("0"), finite("-0.5")
(2.5, 0, 3, 0.0, -0.5)
"""
from __future__ import annotations

import argparse
import math

__all__ = ["sigma", "finite", "positive", "non_negative", "positive_int", "count", "level", "share", "fraction", "unit"]


def finite(text: str) -> float:
    """A finite number (no nan or inf)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def positive(text: str) -> float:
    """A finite number > 0."""
    value = finite(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    value = finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative number, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1."""
    value = _integer(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def count(text: str) -> int:
    """An integer >= 0."""
    value = _integer(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


def _at_most_one(value: float, text: str, closed: bool, expected: str) -> float:
    """``value`` if it is below 1 (or equal, when ``closed``), else the error naming ``expected``."""
    if value > 1 or (value == 1 and not closed):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return value


def level(text: str) -> float:
    """A number in (0, 1), e.g. a significance level.

    >>> level("0.05")
    0.05
    """
    return _at_most_one(positive(text), text, closed=False, expected="a level in (0, 1)")


def share(text: str) -> float:
    """A number in (0, 1], e.g. the one-class SVM's nu.

    >>> share("1")
    1.0
    """
    return _at_most_one(positive(text), text, closed=True, expected="a number in (0, 1]")


def unit(text: str) -> float:
    """A number in [0, 1], e.g. a weight.

    >>> unit("1")
    1.0
    """
    return _at_most_one(non_negative(text), text, closed=True, expected="a number in [0, 1]")


def fraction(text: str) -> float:
    """A number in [0, 1), e.g. a share held out.

    >>> fraction("0")
    0.0
    """
    return _at_most_one(non_negative(text), text, closed=False, expected="a number in [0, 1)")


def sigma(text: str) -> float | str:
    """A DTAK kernel width: a finite number > 0, or the name of a rule that derives it from the examples.

    >>> sigma("0.1"), sigma("median")
    (0.1, 'median')
    """
    from ..retrieval import SIGMA_RULES

    if text in SIGMA_RULES:
        return text
    try:
        return positive(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"expected a positive number or one of {', '.join(SIGMA_RULES)}, got {text!r}") from None
