"""Precision, recall and F of detections against annotated spans, with the paper's overlap rule.

The paper (Section 4.3) counts "a true detection when there is an overlap between the selected
segment and the ground truth" and "a false negative when we fail to detect a target gesture".
Two rules make that precise (see ``docs/retrieval.md``):

``rule="overlap"`` (the paper's, the default)
    A detection is a true positive when it overlaps at least one truth span of the same label in
    the same session; a truth span is found (recalled) when at least one such detection overlaps
    it. Counting is per side: one detection overlapping two truths is one true positive and
    recalls both; two detections overlapping one truth are two true positives and recall it once.
``rule="one_to_one"``
    A maximum bipartite matching between detections and truths (edges = overlaps): each detection
    and each truth is used at most once, so the split detection and the merged detection of the
    example above each earn a single match. ``precision = matches / detections``,
    ``recall = matches / truths``.

"Overlap" means a shared interval of positive length (``[start, end)`` spans that merely touch do
not overlap); ``min_overlap`` asks instead for an intersection of at least that fraction of the
shorter span.

Empty sides follow the vacuous convention: no detections → precision 1; no truth → recall 1;
F is the harmonic mean (0 when either is 0), so "detect nothing" scores F = 0 whenever truth
exists and F = 1 when there is nothing to find.
"""
from __future__ import annotations

import csv
import dataclasses
import io as _io
import os
from collections import defaultdict
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .io.annotations import atomic_path
from .io.spans import Span

__all__ = [
    "RULES", "PRF", "Match", "overlap_matrix", "match_spans", "precision_recall_f", "f_score",
    "pr_curve", "ReportRow", "Report", "gesture_report", "write_detections",
]

RULES = ("overlap", "one_to_one")


def f_score(precision: float, recall: float) -> float:
    """Harmonic mean of precision and recall (0 when both are 0).

    >>> f_score(0.5, 1.0)
    0.666...
    """
    return 0.0 if precision + recall == 0 else 2.0 * precision * recall / (precision + recall)


@dataclasses.dataclass(frozen=True)
class PRF:
    """Counts and rates of one evaluation.

    ``tp`` counts true-positive detections and ``found`` the recalled truths; they differ under
    ``rule="overlap"`` (see the module docstring) and are equal under ``"one_to_one"``.
    """

    precision: float
    recall: float
    f: float
    n_detections: int
    n_truth: int
    tp: int
    found: int

    @property
    def fp(self) -> int:
        return self.n_detections - self.tp

    @property
    def fn(self) -> int:
        return self.n_truth - self.found

    @classmethod
    def from_counts(cls, n_detections: int, n_truth: int, tp: int, found: int) -> "PRF":
        p = tp / n_detections if n_detections else 1.0
        r = found / n_truth if n_truth else 1.0
        return cls(p, r, f_score(p, r), n_detections, n_truth, tp, found)

    @staticmethod
    def pooled(parts: Iterable["PRF"]) -> "PRF":
        """Micro-average: the rates of the summed counts (e.g. over the test folds of a CV)."""
        parts = list(parts)
        return PRF.from_counts(sum(p.n_detections for p in parts), sum(p.n_truth for p in parts),
                               sum(p.tp for p in parts), sum(p.found for p in parts))


@dataclasses.dataclass(frozen=True)
class Match:
    """Which detections and truths count, as boolean arrays in input order."""

    detection_tp: np.ndarray
    truth_found: np.ndarray

    def prf(self) -> PRF:
        return PRF.from_counts(len(self.detection_tp), len(self.truth_found),
                               int(self.detection_tp.sum()), int(self.truth_found.sum()))


def overlap_matrix(detections: Sequence[Span], truth: Sequence[Span], min_overlap: float = 0.0,
                   match_labels: bool = True) -> np.ndarray:
    """``(n_det, n_truth)`` bool: detection ``i`` overlaps truth ``j`` (same session, same label).

    Sessions compare as in :meth:`Span.overlaps` (an empty session name matches any session).

    >>> overlap_matrix([Span(0, 2, "nod", "a")], [Span(1, 3, "nod", "a"), Span(2, 3, "nod", "a"),
    ...                                           Span(1, 3, "nod", "b"), Span(1, 3, "shake", "a")])
    array([[ True, False, False, False]])
    """
    if not 0.0 <= min_overlap <= 1.0:
        raise ValueError(f"min_overlap must be in [0, 1], got {min_overlap}")
    if not detections or not truth:
        return np.zeros((len(detections), len(truth)), dtype=bool)
    ds = np.array([d.start for d in detections], dtype=np.float64)[:, None]
    de = np.array([d.end for d in detections], dtype=np.float64)[:, None]
    ts = np.array([t.start for t in truth], dtype=np.float64)[None, :]
    te = np.array([t.end for t in truth], dtype=np.float64)[None, :]
    inter = np.minimum(de, te) - np.maximum(ds, ts)
    shorter = np.minimum(de - ds, te - ts)
    ok = inter > 0 if min_overlap == 0 else (inter > 0) & (inter >= min_overlap * shorter)
    dsess = np.array([d.session for d in detections], dtype=object)[:, None]
    tsess = np.array([t.session for t in truth], dtype=object)[None, :]
    ok &= (dsess == tsess) | (dsess == "") | (tsess == "")
    if match_labels:
        ok &= np.array([d.label for d in detections], dtype=object)[:, None] == \
            np.array([t.label for t in truth], dtype=object)[None, :]
    return ok


def _max_matching(adj: np.ndarray) -> np.ndarray:
    """Maximum bipartite matching (Hopcroft–Karp via scipy); returns (n_det,) matched truth or -1."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import maximum_bipartite_matching

    if adj.size == 0:
        return np.full(adj.shape[0], -1)
    return maximum_bipartite_matching(csr_matrix(adj.astype(np.int8)), perm_type="column")


def match_spans(detections: Sequence[Span], truth: Sequence[Span], rule: str = "overlap",
                min_overlap: float = 0.0) -> Match:
    """Decide which detections are true positives and which truths are found.

    >>> d = [Span(0, 4, "nod", "a"), Span(5, 6, "nod", "a"), Span(5.1, 7, "nod", "a")]
    >>> t = [Span(1, 2, "nod", "a"), Span(3, 5.2, "nod", "a"), Span(9, 10, "nod", "a")]
    >>> match_spans(d, t).prf()
    PRF(precision=1.0, recall=0.666..., f=0.8, n_detections=3, n_truth=3, tp=3, found=2)
    >>> match_spans(d, t, rule="one_to_one").prf().tp
    2
    """
    if rule not in RULES:
        raise ValueError(f"unknown rule {rule!r}; expected one of {RULES}")
    adj = overlap_matrix(detections, truth, min_overlap)
    if rule == "overlap":
        return Match(adj.any(1), adj.any(0))
    col = _max_matching(adj)
    tp = col >= 0
    found = np.zeros(len(truth), dtype=bool)
    found[col[tp]] = True
    return Match(tp, found)


def precision_recall_f(detections: Sequence[Span], truth: Sequence[Span], label: str | None = None,
                       sessions: Iterable[str] | None = None, rule: str = "overlap",
                       min_overlap: float = 0.0) -> PRF:
    """Precision, recall and F of ``detections`` against ``truth``.

    Args:
        detections: detected spans (seconds, with ``session`` and ``label``).
        truth: annotated spans.
        label: evaluate only this label (both sides); ``None`` keeps all, matching by label.
        sessions: evaluate only these sessions (both sides); ``None`` keeps all.
        rule: ``"overlap"`` (the paper's) or ``"one_to_one"``, see the module docstring.
        min_overlap: minimum intersection as a fraction of the shorter span (0 = any overlap).

    >>> precision_recall_f([Span(0, 1, "nod", "a"), Span(4, 5, "nod", "a")], [Span(0.5, 2, "nod", "a")])
    PRF(precision=0.5, recall=1.0, f=0.666..., n_detections=2, n_truth=1, tp=1, found=1)
    """
    detections, truth = _select(detections, label, sessions), _select(truth, label, sessions)
    return match_spans(detections, truth, rule, min_overlap).prf()


def _select(spans: Iterable[Span], label: str | None, sessions: Iterable[str] | None) -> list[Span]:
    keep = None if sessions is None else set(sessions)
    return [s for s in spans if (label is None or s.label == label) and (keep is None or s.session in keep)]


def pr_curve(detections: Sequence[Span], truth: Sequence[Span], rule: str = "overlap",
             min_overlap: float = 0.0) -> tuple[np.ndarray, list[PRF]]:
    """Precision/recall at every score cut-off: keep the detections with ``score >= threshold``.

    Returns ``(thresholds, prfs)``: the distinct detection scores in descending order, each with
    the :class:`PRF` of the detections scoring at least that much, preceded by ``+inf`` (nothing
    detected). Labels and sessions must already be selected. Under ``rule="overlap"`` the whole
    curve costs one overlap matrix (cumulative sums); ``"one_to_one"`` re-matches per cut-off.

    >>> d = [Span(0, 1, "nod", "a", 0.9), Span(2, 3, "nod", "a", 0.5), Span(4, 5, "nod", "a", 0.7)]
    >>> th, prfs = pr_curve(d, [Span(0, 1, "nod", "a"), Span(2, 3, "nod", "a")])
    >>> th.tolist(), [round(p.f, 3) for p in prfs]
    ([inf, 0.9, 0.7, 0.5], [0.0, 0.667, 0.5, 0.8])
    """
    if any(d.score is None for d in detections):
        raise ValueError("pr_curve needs a score on every detection")
    scores = np.array([d.score for d in detections], dtype=np.float64)
    order = np.argsort(-scores, kind="stable")
    sorted_scores = scores[order]
    thresholds, ends = [np.inf], [0]
    if len(order):
        # the last index of each run of equal scores: ties enter together
        last = np.flatnonzero(np.r_[sorted_scores[1:] != sorted_scores[:-1], True])
        thresholds += sorted_scores[last].tolist()
        ends += (last + 1).tolist()
    n_truth = len(truth)
    if rule == "overlap":
        adj = overlap_matrix([detections[i] for i in order], truth, min_overlap)
        tp_cum = np.r_[0, np.cumsum(adj.any(1))]
        # the rank of the first detection finding each truth (len(order): none does)
        first = np.where(adj.any(0), adj.argmax(0) if len(order) else 0, len(order))
        found_cum = np.r_[0, np.cumsum(np.bincount(first, minlength=len(order) + 1))[:-1]]
        prfs = [PRF.from_counts(k, n_truth, int(tp_cum[k]), int(found_cum[k])) for k in ends]
    elif rule == "one_to_one":
        ranked = [detections[i] for i in order]
        prfs = [match_spans(ranked[:k], truth, rule, min_overlap).prf() for k in ends]
    else:
        raise ValueError(f"unknown rule {rule!r}; expected one of {RULES}")
    return np.array(thresholds), prfs


# --------------------------------------------------------------------------------------------
# Table-2-style report


@dataclasses.dataclass(frozen=True)
class ReportRow:
    """One gesture's line of the report.

    ``searched`` is evaluated on every searched session that has truth (the paper's "19
    sessions" precision, which its authors judged by reviewing the detections); ``tune`` on the
    fully annotated tune sessions (the paper's ``Samples_Test&Dev`` precision and recall). Either is
    ``None`` when there is nothing to evaluate.
    """

    region: str
    gesture: str
    threshold: float | None
    n_detections: int
    searched: PRF | None
    tune: PRF | None


class Report:
    """A plain table (no pandas): one :class:`ReportRow` per gesture, as markdown or CSV.

    >>> r = Report([ReportRow("head", "nod", 0.5, 3, PRF.from_counts(3, 2, 2, 2), None)])
    >>> md = r.to_markdown().splitlines()
    >>> md[0].split(" | ")[:4], md[2]
    (['| region', 'gesture', 'threshold', 'detections'], '| head | nod | 0.5 | 3 | 66.67 | - | - | - |')
    """

    COLUMNS = ("region", "gesture", "threshold", "detections", "precision (searched) [%]",
               "precision (tune) [%]", "recall (tune) [%]", "F (tune) [%]")

    def __init__(self, rows: Iterable[ReportRow]):
        self.rows = list(rows)

    def table(self) -> list[list[str]]:
        """The cells as strings, header first."""
        def pct(x: float | None) -> str:
            return "-" if x is None else f"{100 * x:.2f}"

        out = [list(self.COLUMNS)]
        for r in self.rows:
            out.append([r.region, r.gesture, "-" if r.threshold is None else f"{r.threshold:.4g}",
                        str(r.n_detections), pct(r.searched and r.searched.precision),
                        pct(r.tune and r.tune.precision), pct(r.tune and r.tune.recall),
                        pct(r.tune and r.tune.f)])
        return out

    def to_markdown(self) -> str:
        rows = self.table()
        lines = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
        lines += ["| " + " | ".join(r) + " |" for r in rows[1:]]
        return "\n".join(lines)

    def to_csv(self, path: str | os.PathLike | None = None) -> str:
        """The CSV text; also written (atomically) to ``path`` when given."""
        buf = _io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(self.table())
        text = buf.getvalue()
        if path is not None:
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path) as tmp:
                tmp.write_text(text, encoding="utf-8", newline="")
        return text

    def __str__(self) -> str:
        return self.to_markdown()


def gesture_report(detections: Sequence[Span], truth: Sequence[Span], tune_sessions: Iterable[str] = (),
                   regions: dict[str, str] | None = None, thresholds: dict[str, float] | None = None,
                   rule: str = "overlap") -> Report:
    """Build the Table-2-style report, one row per detected or annotated gesture label.

    Args:
        detections: every detection (all gestures, all searched sessions).
        truth: every annotated span available.
        tune_sessions: the fully annotated sessions (precision and recall there).
        regions: label → region for the first column (unknown labels get ``"-"``).
        thresholds: label → decision threshold, for the record.
        rule: the matching rule.

    >>> det = [Span(0, 1, "nod", "a", 1.0), Span(5, 6, "nod", "b", 1.0)]
    >>> rep = gesture_report(det, [Span(0, 1, "nod", "a")], tune_sessions=["a"])
    >>> rep.rows[0].searched.precision, rep.rows[0].tune.recall
    (1.0, 1.0)
    """
    tune = set(tune_sessions)
    regions, thresholds = regions or {}, thresholds or {}
    truth_sessions = defaultdict(set)
    for t in truth:
        truth_sessions[t.label].add(t.session)
    labels = sorted({d.label for d in detections} | {t.label for t in truth})
    rows = []
    for label in labels:
        det = [d for d in detections if d.label == label]
        # precision over searched sessions is meaningful only where that gesture was annotated
        annotated = truth_sessions[label] | (tune & {d.session for d in det})
        searched = precision_recall_f(det, truth, label, annotated, rule) if annotated else None
        tuned = precision_recall_f(det, truth, label, tune, rule) if tune else None
        rows.append(ReportRow(regions.get(label, "-"), label, thresholds.get(label), len(det), searched, tuned))
    return Report(rows)


# --------------------------------------------------------------------------------------------
# exporting detections


def write_detections(path: str | os.PathLike, detections: Sequence[Span], format: str | None = None,
                     media: dict[str, str] | None = None) -> list[Path]:
    """Write detections as CSV (one file) or ELAN / ANVIL (one file per session, a tier per label).

    Args:
        path: the CSV file, or for ``"eaf"``/``"anvil"`` a directory receiving ``NAME.eaf`` /
            ``NAME.anvil`` per session (the names :class:`~torchgesture.io.Corpus` reads back).
        detections: the spans (seconds).
        format: ``"csv"``, ``"eaf"`` or ``"anvil"``; ``None`` picks CSV for a ``.csv`` path, else
            fails.
        media: session → media file name, recorded in the ELAN/ANVIL header.

    Returns:
        The files written.
    """
    from .io import annotations

    path = Path(path)
    if format is None:
        if path.suffix.lower() != ".csv":
            raise ValueError(f"cannot tell the format of {path}; pass format='csv', 'eaf' or 'anvil'")
        format = "csv"
    if format == "csv":
        path.parent.mkdir(parents=True, exist_ok=True)
        annotations.write_csv(path, list(detections))
        return [path]
    if format not in ("eaf", "anvil"):
        raise ValueError(f"unknown detection format {format!r}; expected csv, eaf or anvil")
    path.mkdir(parents=True, exist_ok=True)
    by_session: dict[str, dict[str, list[Span]]] = defaultdict(lambda: defaultdict(list))
    for d in detections:
        by_session[d.session][d.label].append(d)
    written = []
    for session, tiers in sorted(by_session.items()):
        out = path / f"{session or 'detections'}.{format}"
        m = (media or {}).get(session)
        if format == "eaf":
            annotations.write_eaf(out, dict(tiers), media=m)
        else:
            annotations.write_anvil(out, dict(tiers), video=m)
        written.append(out)
    return written

