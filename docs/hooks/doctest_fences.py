"""Griffe extension for the API reference: how the docstrings' conventions are rendered.

- **Doctests as code.** The docstrings put their runnable ``>>>`` examples in the running text
  (pytest runs them with ``--doctest-modules``); Markdown would read ``>>>`` as nested block quotes
  and the examples' output (``[(0.5, 'nod')]``) as reference links. Each doctest run (from a
  ``>>>`` line to the next blank line, as doctest reads it) is wrapped in a ``pycon`` fence.
- **Grouped parameters.** ``a, b: meaning`` documents several parameters at once in an
  ``Args:``/``Attributes:`` section (concise in the source); Google-style parsers take one name per
  item, so the item is repeated for each name.
"""
from __future__ import annotations

import re

import griffe

_SECTION = re.compile(r"^(\s*)(Args|Arguments|Parameters|Attributes|Other Parameters):\s*$")
_GROUPED = re.compile(r"^(\s+)(\*{0,2}\w+(?:, \*{0,2}\w+)+): (.*)$")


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


def split_grouped_parameters(text: str) -> str:
    """Repeat each ``a, b: meaning`` item of a parameter section once per name."""
    lines = text.splitlines()
    out: list[str] = []
    section_indent = None
    i = 0
    while i < len(lines):
        line = lines[i]
        header = _SECTION.match(line)
        if header:
            section_indent = len(header.group(1))
        elif line.strip() and section_indent is not None and len(line) - len(line.lstrip()) <= section_indent:
            section_indent = None  # dedent: the section ended
        grouped = _GROUPED.match(line) if section_indent is not None else None
        if grouped:
            indent, names, meaning = grouped.groups()
            body = []
            while i + 1 < len(lines) and (not lines[i + 1].strip() or
                                          len(lines[i + 1]) - len(lines[i + 1].lstrip()) > len(indent)):
                if not lines[i + 1].strip() and (i + 2 >= len(lines) or
                                                 len(lines[i + 2]) - len(lines[i + 2].lstrip()) <= len(indent)):
                    break
                i += 1
                body.append(lines[i])
            for name in names.split(", "):
                out.append(f"{indent}{name}: {meaning}")
                out.extend(body)
        else:
            out.append(line)
        i += 1
    return "\n".join(out)


class DoctestFences(griffe.Extension):
    """Apply both rewrites to every object's docstring."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = fence_doctests(split_grouped_parameters(obj.docstring.value))
