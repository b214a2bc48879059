"""A self-contained HTML report of an analysis: one file, inline CSS, images embedded as base64.

What ``torchgesture analyze`` writes as ``report.html``: the detections counted per session and
gesture, the Table-2-style precision/recall when ground truth is given
(:func:`torchgesture.evaluate.gesture_report`), per region the distribution of the gestures across
discourse functions with its permutation test (:mod:`torchgesture.analysis`), and contact-sheet
thumbnails of the best-scoring detections when the render extra works (``render/`` is imported
lazily here; when it is missing or has no GL back end the report says so and why).

>>> from torchgesture.io import Span
>>> det = [Span(0, 1, "nod", "a", 0.5), Span(2, 3, "nod", "b", 0.9), Span(4, 5, "shake", "a", 0.7)]
>>> sessions, gestures, counts = count_table(det)
>>> sessions, gestures, counts.tolist()
(['a', 'b'], ['shake', 'nod'], [[1, 1], [0, 1]])
>>> html = html_report(det, title="demo")
>>> html.startswith("<!DOCTYPE html>") and "<style>" in html and "demo" in html
True
"""
from __future__ import annotations

import base64
import dataclasses
import html as _html
import math
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .analysis import Association, abbreviate, function_name
from .io.spans import Span
from .retrieval import GESTURE_REGION

__all__ = ["Thumbnail", "count_table", "contact_sheets", "html_report", "write_report"]

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;max-width:1000px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em}h2{font-size:1.25em;border-bottom:1px solid #ddd;padding-bottom:.2em;
margin-top:1.8em}h3{font-size:1.05em}
table{border-collapse:collapse;margin:.6em 0;font-size:.88em}
th,td{border:1px solid #ddd;padding:.25em .55em;text-align:right}th{background:#f4f4f4}
td.l,th.l{text-align:left}tr.total td{font-weight:600;background:#fafafa}
td.over{background:#e3f1e3}td.under{background:#f8e5e5}
img{max-width:100%;height:auto}.note{color:#555;font-size:.92em}.muted{color:#888}
figure{margin:.8em 0}figcaption{font-size:.85em;color:#555}
details summary{cursor:pointer;color:#0366d6}code{background:#f4f4f4;padding:0 .2em}
"""


def _esc(x) -> str:
    return _html.escape(str(x), quote=True)


def _img(png: bytes | str | os.PathLike, alt: str) -> str:
    data = png if isinstance(png, bytes) else Path(png).read_bytes()
    return f'<img alt="{_esc(alt)}" src="data:image/png;base64,{base64.b64encode(data).decode("ascii")}">'


def _table(header: Sequence[str], rows: Sequence[Sequence], left: int = 1, classes: Sequence[Sequence[str]] | None = None,
           total_last: bool = False) -> str:
    """An HTML table; the first ``left`` columns are left-aligned labels."""
    def attr(c: list[str]) -> str:
        return f' class="{" ".join(c)}"' if c else ""

    out = ["<table><thead><tr>"]
    out += [f"<th{attr(['l'] if i < left else [])}>{_esc(h)}</th>" for i, h in enumerate(header)]
    out.append("</tr></thead><tbody>")
    for r, row in enumerate(rows):
        out.append(f"<tr{attr(['total'] if total_last and r == len(rows) - 1 else [])}>")
        for i, cell in enumerate(row):
            c = ["l"] if i < left else []
            if classes is not None and classes[r][i]:
                c.append(classes[r][i])
            out.append(f"<td{attr(c)}>{_esc(cell)}</td>")
        out.append("</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _fmt(x: float, digits: int = 3) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}g}"


def _gesture_order(labels) -> list[str]:
    known = list(GESTURE_REGION)
    return sorted(set(labels), key=lambda g: (known.index(g) if g in known else len(known), g))


def count_table(detections: Sequence[Span], sessions: Sequence[str] | None = None) -> tuple[list[str], list[str], np.ndarray]:
    """Detections per session and gesture.

    Args:
        detections: the spans.
        sessions: the rows (default: the sessions named by the detections, sorted); sessions
            without detections get a row of zeros.

    Returns:
        ``(sessions, gestures, counts)``: the ``(S, G)`` int64 counts, gestures in the paper's
        order, then the other labels alphabetically.
    """
    sessions = sorted({d.session for d in detections}) if sessions is None else list(sessions)
    gestures = _gesture_order(d.label for d in detections)
    row, col = {s: i for i, s in enumerate(sessions)}, {g: k for k, g in enumerate(gestures)}
    counts = np.zeros((len(sessions), len(gestures)), dtype=np.int64)
    for d in detections:
        if d.session in row:
            counts[row[d.session], col[d.label]] += 1
    return sessions, gestures, counts


@dataclasses.dataclass(frozen=True)
class Thumbnail:
    """A rendered contact sheet of one detection."""

    span: Span
    path: Path


def contact_sheets(corpus, detections: Sequence[Span], out_dir: str | os.PathLike, per_gesture: int = 1,
                   frames: int = 4, size: tuple[int, int] = (160, 120)) -> tuple[list[Thumbnail], str | None]:
    """Render the best-scoring detections of each gesture as small PNG contact sheets.

    Needs the render extra; it is imported here, lazily, so the core package works without it.

    Args:
        corpus: the :class:`~torchgesture.io.Corpus` holding the detections' sessions.
        detections: the spans; per label the ``per_gesture`` highest scores (no score = lowest).
        out_dir: where ``GESTURE_RANK.png`` files go (created).
        frames: frames per sheet (one row).
        size: ``(width, height)`` of one frame.

    Returns:
        ``(thumbnails, note)``: ``note`` says why thumbnails were skipped (``None`` when all
        rendered).
    """
    if per_gesture < 1 or not detections:
        return [], "no thumbnails requested" if per_gesture < 1 else "no detections to show"
    try:
        from render.compat import GLUnavailableError
        from render.video import contact_sheet
    except ImportError as err:
        return [], (f"thumbnails skipped: the render extra is not installed ({err.name or err} is missing); "
                    "install it with pip install -e '.[render]'")
    from .io.session import Session

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    thumbs: list[Thumbnail] = []
    for gesture in _gesture_order(d.label for d in detections):
        best = sorted((d for d in detections if d.label == gesture),
                      key=lambda d: -math.inf if d.score is None else d.score, reverse=True)[:per_gesture]
        for rank, d in enumerate(best, 1):
            session = corpus[d.session]
            a, b = session.frame(d.start), session.frame(d.end)
            if b <= a:
                continue
            clip = Session(d.session, session.fps, {k: v[a:b] for k, v in session.regions.items()})
            path = out_dir / f"{gesture}_{rank}.png"
            try:
                contact_sheet(path, [clip], grid=(frames, 1), size=size, titles=[gesture])
            except GLUnavailableError as err:
                return thumbs, f"thumbnails skipped: no offscreen OpenGL back end ({err})"
            thumbs.append(Thumbnail(d, path))
    return thumbs, None


def _counts_section(detections: Sequence[Span], sessions: Sequence[str] | None) -> str:
    sessions, gestures, counts = count_table(detections, sessions)
    if not gestures:
        return "<p>No detections.</p>"
    rows = [[s, *counts[i].tolist(), int(counts[i].sum())] for i, s in enumerate(sessions)]
    rows.append(["total", *counts.sum(0).tolist(), int(counts.sum())])
    return _table(["session", *gestures, "all"], rows, total_last=True)


def _retrieval_section(retrieval) -> str:
    if retrieval is None:
        return '<p class="note">No ground truth given (<code>--truth</code>): precision and recall are not computed.</p>'
    table = retrieval.table()
    return (_table(table[0], table[1:], left=2) +
            '<p class="note">A detection is a true positive when it overlaps a ground-truth span of the same '
            "gesture in the same session, and a ground-truth span is recalled when a detection overlaps it "
            "(the paper's rule, <code>torchgesture.evaluate</code>). <i>searched</i>: every session with ground "
            "truth for that gesture; <i>tune</i>: the fully annotated sessions.</p>")


def _region_section(assoc: Association, figure: bytes | str | os.PathLike | None, alpha: float) -> str:
    from .analysis import plot_distribution

    d = assoc.distribution
    if figure is None:
        import io

        buf = io.BytesIO()
        plot_distribution(d, assoc, alpha=alpha).savefig(buf, format="png")
        figure = buf.getvalue()
    null = {"shift": "each session's gesture track circularly shifted by a random offset",
            "labels": "the discourse labels shuffled among each session's spans"}[assoc.null]
    floor = 1 / (assoc.n_permutations + 1)
    p = f"p ≤ {floor:.2g}" if assoc.p_value <= floor else f"p = {assoc.p_value:.3g}"
    verdict = ("the gestures are distributed differently across the discourse functions"
               if assoc.p_value < alpha else "no evidence that the distribution depends on the discourse function")
    parts = [(f'<figure>{_img(figure, f"{d.region} gestures across discourse functions")}<figcaption>Fraction of '
              f"each discourse function's frames ({d.fps:g} Hz) with each gesture; each function's bars sum to one. "
              f"▲/▼: cell over/under-represented with q &lt; {alpha:g}.</figcaption></figure>"),
             (f"<p><b>Association:</b> Pearson X² = {assoc.statistic:.4g} on the function × gesture frame counts, "
              f"permutation {p} ({assoc.n_permutations} permutations, {null}, seed {assoc.seed}): {verdict}.</p>")]
    sig = assoc.significant(alpha)
    if sig:
        rows = [[function_name(c.function), c.gesture, c.direction, _fmt(c.enrichment), _fmt(c.z), _fmt(c.p, 4),
                 _fmt(c.q, 4)] for c in sig]
        parts.append(f"<h3>Cells with q &lt; {alpha:g} (Benjamini-Hochberg over {assoc.enrichment.size} cells)</h3>")
        parts.append(_table(["function", "gesture", "direction", "enrichment", "z", "p", "q"], rows, left=3))
    else:
        parts.append(f'<p class="note">No function × gesture cell is significant at q &lt; {alpha:g}.</p>')
    G = len(d.target_gestures)
    rows, classes = [], []
    for i, f in enumerate(d.functions):
        cells, cls = [f"{abbreviate(f)} ({function_name(f)})", int(d.frames[i])], ["", ""]
        for k in range(len(d.gestures)):
            cells.append(f"{d.fractions[i, k]:.3f}")
            marked = k < G and assoc.q_cells[i, k] < alpha
            cls.append(("over" if assoc.enrichment[i, k] > 1 else "under") if marked else "")
        for k in range(G):
            cells.append(f"{_fmt(assoc.enrichment[i, k])} / {_fmt(assoc.q_cells[i, k], 4)}")
            cls.append("")
        rows.append(cells)
        classes.append(cls)
    overall = d.overall / max(int(d.overall.sum()), 1)
    rows.append(["all frames", int(d.overall.sum()), *(f"{x:.3f}" for x in overall), *([""] * G)])
    classes.append([""] * len(rows[-1]))
    header = ["function", "frames", *d.gestures, *(f"{g}: enrichment / q" for g in d.target_gestures)]
    parts.append("<details><summary>All numbers</summary>" + _table(header, rows, classes=classes, total_last=True) +
                 '<p class="note">enrichment = observed frames / expected frames, expected = function frames × '
                 "gesture frames / all frames of the table; z = (enrichment − permutation mean) / permutation "
                 "std.</p></details>")
    return "".join(parts)


def html_report(detections: Sequence[Span], associations: Sequence[Association] = (), *,
                figures: Mapping[str, bytes | str | os.PathLike] | None = None, retrieval=None,
                thumbnails: Sequence[Thumbnail] = (), thumbnail_note: str | None = None,
                sessions: Sequence[str] | None = None, parameters: Mapping[str, object] | None = None,
                notes: Sequence[str] = (), title: str = "torchgesture analysis", alpha: float = 0.05) -> str:
    """The report as one HTML string (inline CSS, base64 images; nothing to fetch).

    Args:
        detections: every detection analysed.
        associations: one :class:`~torchgesture.analysis.Association` per region.
        figures: ``{region: PNG bytes or path}``; a missing region's figure is plotted here.
        retrieval: a :class:`torchgesture.evaluate.Report` (Table 2), or ``None`` without truth.
        thumbnails, thumbnail_note: from :func:`contact_sheets`.
        sessions: the rows of the count table (default: the detections' sessions).
        parameters: ``{name: value}`` listed at the top (corpus, files, options).
        notes: extra remarks (e.g. a region skipped), listed under the parameters.
        alpha: significance level for the marked cells.
    """
    from . import __version__

    figures = figures or {}
    body = [f"<h1>{_esc(title)}</h1>", f'<p class="muted">torchgesture {_esc(__version__)}</p>']
    if parameters:
        body.append(_table(["parameter", "value"], [[k, v] for k, v in parameters.items()], left=2))
    body += [f'<p class="note">{_esc(n)}</p>' for n in notes]
    body += ["<h2>Detections</h2>", _counts_section(detections, sessions)]
    body += ["<h2>Retrieval accuracy</h2>", _retrieval_section(retrieval)]
    for assoc in associations:
        region = assoc.distribution.region
        body += [f"<h2>Discourse functions: {_esc(region)}</h2>", _region_section(assoc, figures.get(region), alpha)]
    body.append("<h2>Examples</h2>")
    if thumbnails:
        for t in thumbnails:
            s = t.span
            score = "" if s.score is None else f", score {s.score:.3g}"
            body.append(f"<figure>{_img(t.path, s.label)}<figcaption>{_esc(s.label)}: {_esc(s.session)} "
                        f"{s.start:.2f}–{s.end:.2f} s{_esc(score)}</figcaption></figure>")
    if thumbnail_note:
        body.append(f'<p class="note">{_esc(thumbnail_note)}</p>')
    body.append("<h2>Method</h2><p class=\"note\">Frames are counted as in the paper (Section 5): the frames "
                "where a discourse-function span overlaps a gesture; where gestures of one region overlap, the "
                "one with the highest similarity; frames without a target gesture form <i>Other</i>; each "
                "function's counts are normalised by its frames. Frames are autocorrelated, so a chi-square "
                "p-value on frame counts would be far too small: the association is tested by permutations that "
                "keep the temporal structure (see <code>docs/analysis.md</code>).</p>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{_esc(title)}</title>"
            f"<style>{_CSS}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")


def write_report(path: str | os.PathLike, html: str) -> Path:
    """Write the report atomically; returns the path."""
    from .io._atomic import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text(html, encoding="utf-8")
    return path
