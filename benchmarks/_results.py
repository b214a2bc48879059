"""Write one generated section of ``docs/results.md`` in place (used by every results script).

Each script that measures something for the results page owns one section, delimited by
``<!-- BEGIN name -->`` / ``<!-- END name -->`` markers, and replaces only that section, so the
page can be regenerated piece by piece (``make results`` runs them all). Figures go to
``docs/img/results/``. The page is rewritten atomically.
"""
from __future__ import annotations

import re
from pathlib import Path

from torchgesture.io._atomic import atomic_path

ROOT = Path(__file__).resolve().parents[1]
RESULTS_PAGE = ROOT / "docs" / "results.md"
FIGURES = ROOT / "docs" / "img" / "results"


def write_section(name: str, markdown: str, page: Path = RESULTS_PAGE) -> None:
    """Replace the section ``name`` of ``page`` with ``markdown`` (appended when absent)."""
    if not re.fullmatch(r"[a-z0-9_-]+", name):
        raise ValueError(f"section name {name!r}: use lowercase letters, digits, '-' and '_'")
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    block = f"{begin}\n{markdown.strip()}\n{end}"
    text = page.read_text() if page.exists() else "# Results\n"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
    with atomic_path(page) as tmp:
        tmp.write_text(text)


def figure_path(name: str) -> Path:
    """Where a results figure called ``name`` (e.g. ``"few_examples_nod.png"``) is written."""
    FIGURES.mkdir(parents=True, exist_ok=True)
    return FIGURES / name
