"""Griffe extension for the API reference: render the docstrings' doctest examples as code.

The docstrings put their runnable ``>>>`` examples in the running text (pytest runs them with
``--doctest-modules``); Markdown would read ``>>>`` as nested block quotes and the examples'
output (``[(0.5, 'nod')]``) as reference links. Each doctest run (from a ``>>>`` line to the next
blank line, as doctest reads it) is wrapped in a ``pycon`` fence before the docstring is parsed.
"""
from __future__ import annotations

import griffe


def fence_doctests(text: str) -> str:
    """Wrap every doctest run of ``text`` outside an existing fence in a ``pycon`` fence."""
    out: list[str] = []
    in_fence = in_run = False
    indent = ""
    for line in text.splitlines():
        stripped = line.lstrip()
        if in_run and not stripped:
            out.append(f"{indent}```")
            in_run = False
        elif not in_run and stripped.startswith("```"):
            in_fence = not in_fence
        elif not in_run and not in_fence and stripped.startswith(">>>"):
            indent = line[: len(line) - len(stripped)]
            out.append(f"{indent}```pycon")
            in_run = True
        out.append(line)
    if in_run:
        out.append(f"{indent}```")
    return "\n".join(out)


class DoctestFences(griffe.Extension):
    """Fence the doctest examples of every object's docstring."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = fence_doctests(obj.docstring.value)
