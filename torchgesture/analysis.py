"""Gestures across discourse functions (the paper's Section 5, Figures 5 and 6), with statistics.

For one body region, every frame of every session gets at most one target gesture: the detection
covering it, and where detections of the region overlap, the one with the highest similarity
(``Span.score``); frames without one are ``Other-head`` / ``Other-hand``. For each discourse
function the gestures of the frames its spans cover are counted, and the counts are normalised by
the function's frames, so each function's bars sum to one (:func:`gesture_distribution`).

Whether a pattern is more than noise is tested by permutation (:func:`association_test`), not by
a chi-square table of frames: consecutive frames are nearly copies of each other, so a chi-square
p-value on frame counts treats one gesture as dozens of independent observations. The statistic
(Pearson's X² of the function × gesture table, and per cell the enrichment ``observed /
expected``) is recomputed on permuted data that keeps every temporal structure but the alignment
between gestures and functions:

``null="shift"``
    each session's gesture track is circularly shifted by an independent uniform offset (gesture
    durations, gaps and overlaps, and the discourse tier, are untouched);
``null="labels"``
    the discourse labels are shuffled among the spans of each session (span positions and the
    gestures stay where they are, so gestures stay in speech).

p-values are ``(1 + #{permuted ≥ observed}) / (1 + n_permutations)``; per-cell p-values are
two-sided and corrected by Benjamini-Hochberg over the function × gesture cells. The choices are
written out in ``docs/analysis.md``.

>>> det = [Span(0.0, 1.0, "shake", "s", 1.0), Span(4.0, 5.0, "nod", "s", 1.0)]
>>> dis = [Span(0.0, 2.0, "Negation", "s"), Span(3.0, 6.0, "affirmation", "s")]
>>> d = gesture_distribution(det, dis, "head", {"s": 6.0}, fps=10)
>>> d.abbreviations, d.gestures
(('Neg', 'Aff'), ('shake', 'nod', 'Other-head'))
>>> d.counts.tolist(), d.fractions.sum(1).tolist()
([[10, 0, 10], [0, 10, 20]], [1.0, 1.0])
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
from collections import defaultdict
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from .io.spans import Span
from .retrieval import GESTURE_REGION

__all__ = [
    "PAPER_FUNCTIONS", "REGION_GESTURES", "OTHER_LABEL", "NULLS", "DEFAULT_FPS",
    "canonical_function", "abbreviate", "function_name",
    "Distribution", "Cell", "Association", "gesture_distribution", "association_test", "benjamini_hochberg",
    "plot_distribution", "write_distribution_csv", "write_association_csv", "write_table", "DISTRIBUTION_COLUMNS",
]

#: The paper's discourse functions in the order of Figures 5 and 6: (canonical label, abbreviation, name).
PAPER_FUNCTIONS = (
    ("negation", "Neg", "Negation"), ("affirmation", "Aff", "Affirmation"), ("question", "Que", "Question"),
    ("suggestion", "Sug", "Suggestion"), ("statement", "Sta", "Statement"), ("inform", "Inf", "Information"),
    ("uncertainty", "Unc", "Uncertainty"), ("contrast", "Con", "Contrast"), ("warn", "War", "Warn"),
    ("order", "Ord", "Order"), ("large", "Lar", "Large"), ("small", "Sma", "Small"),
    ("i_deictic", "Ixx", "I-deictic"), ("you_deictic", "You", "You-deictic"),
    ("other_deictic", "Other", "Other-deictic"),
)
#: Target gestures of each region, in the paper's order.
REGION_GESTURES = {region: tuple(g for g, r in GESTURE_REGION.items() if r == region) for region in ("head", "hands")}
#: Label of the frames without a target gesture (the paper's "Other-head", "Other-hand").
OTHER_LABEL = {"head": "Other-head", "hands": "Other-hand"}
#: Permutation schemes of :func:`association_test`.
NULLS = ("shift", "labels")
#: Default analysis frame rate (Hz): spans in seconds are rounded to frames of this rate.
DEFAULT_FPS = 100.0

_ORDER = {c: i for i, (c, _, _) in enumerate(PAPER_FUNCTIONS)}
_ABBREV = {c: a for c, a, _ in PAPER_FUNCTIONS}
_NAME = {c: n for c, _, n in PAPER_FUNCTIONS}
# spellings that name a paper function: canonical labels, display names, abbreviations (not the
# ambiguous "Other") and a few variants, compared after lower-casing and folding blanks/dashes to "_"
_ALIASES = {**{c: c for c in _ORDER}, **{a.lower(): c for c, a, _ in PAPER_FUNCTIONS if a != "Other"},
            **{n.lower().replace("-", "_"): c for c, _, n in PAPER_FUNCTIONS},
            "informative": "inform", "suggest": "suggestion", "warning": "warn", "uncertain": "uncertainty",
            "ideictic": "i_deictic", "youdeictic": "you_deictic", "otherdeictic": "other_deictic"}


def canonical_function(label: str) -> str:
    """The canonical label of a discourse function (case-insensitive); unknown labels keep their name.

    >>> canonical_function("Negation"), canonical_function("I-deictic"), canonical_function("Inf"), canonical_function("Joke ")
    ('negation', 'i_deictic', 'inform', 'Joke')
    """
    key = re.sub(r"[\s\-]+", "_", label.strip().lower())
    return _ALIASES.get(key, _ALIASES.get(key.replace("_", ""), label.strip()))


def abbreviate(label: str) -> str:
    """The paper's abbreviation of a discourse function (Figures 5 and 6); unknown labels keep their name.

    >>> [abbreviate(x) for x in ("negation", "INFORM", "you_deictic", "other deictic", "joke")]
    ['Neg', 'Inf', 'You', 'Other', 'joke']
    """
    c = canonical_function(label)
    return _ABBREV.get(c, c)


def function_name(label: str) -> str:
    """The paper's full name of a discourse function (``"inform"`` → ``"Information"``).

    >>> function_name("i_deictic"), function_name("joke")
    ('I-deictic', 'joke')
    """
    c = canonical_function(label)
    return _NAME.get(c, c)


def _function_order(labels: Iterable[str]) -> list[str]:
    """The paper's functions first, in its order, then the others alphabetically."""
    return sorted(set(labels), key=lambda c: (_ORDER.get(c, len(_ORDER)), c))


def _to_frame(t: np.ndarray | float, fps: float) -> np.ndarray:
    """Frame index of a time: frame ``i`` covers ``[i/fps, (i+1)/fps)``, times round to the nearest boundary."""
    return np.floor(np.asarray(t, dtype=np.float64) * fps + 0.5).astype(np.int64)


# --------------------------------------------------------------------------------------------
# frame tracks


@dataclasses.dataclass
class _Tracks:
    """Per-frame data of one region, shared by the distribution and the permutations.

    ``track[j]`` is session ``j``'s ``(T_j,)`` gesture index (``G`` = none); the discourse spans,
    merged per function within a session, are the arrays ``span_session``, ``span_function``,
    ``span_start`` and ``span_end`` (frames), and ``span_counts`` ``(n_spans, G+1)`` counts each
    span's frames per gesture.
    """

    sessions: list[str]
    functions: list[str]
    gestures: tuple[str, ...]
    fps: float
    track: list[np.ndarray]
    span_session: np.ndarray
    span_function: np.ndarray
    span_start: np.ndarray
    span_end: np.ndarray
    span_counts: np.ndarray

    def table(self) -> np.ndarray:
        """The ``(F, G+1)`` frame counts."""
        out = np.zeros((len(self.functions), len(self.gestures) + 1), dtype=np.int64)
        np.add.at(out, self.span_function, self.span_counts)
        return out


def _merge(intervals: list[tuple[int, int]]) -> list[tuple[int, int]]:
    out: list[list[int]] = []
    for a, b in sorted(intervals):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def _check_inputs(region: str, gestures: Sequence[str] | None, fps: float) -> tuple[str, ...]:
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    if gestures is None:
        if region not in REGION_GESTURES:
            raise ValueError(f"unknown region {region!r}; expected one of {', '.join(REGION_GESTURES)} "
                             "(or pass the region's gestures)")
        return REGION_GESTURES[region]
    gestures = tuple(gestures)
    if not gestures or len(set(gestures)) != len(gestures):
        raise ValueError(f"gestures must be distinct labels, at least one, got {gestures!r}")
    return gestures


def _durations(spans: Iterable[Span], durations: Mapping[str, float] | None) -> dict[str, float]:
    spans = list(spans)
    if durations is None:
        out: dict[str, float] = defaultdict(float)
        for s in spans:
            out[s.session] = max(out[s.session], s.end)
        return dict(out)
    missing = sorted({s.session for s in spans} - set(durations))
    if missing:
        raise ValueError(f"spans name session(s) without a duration: {', '.join(map(repr, missing[:5]))}"
                         f"{', ...' if len(missing) > 5 else ''}")
    for name, d in durations.items():
        if not (math.isfinite(d) and d >= 0):
            raise ValueError(f"duration of session {name!r} must be a non-negative number, got {d!r}")
    return dict(durations)


def _tracks(detections: Sequence[Span], discourse: Sequence[Span], region: str,
            durations: Mapping[str, float] | None, fps: float, gestures: Sequence[str] | None) -> _Tracks:
    gestures = _check_inputs(region, gestures, fps)
    index = {g: i for i, g in enumerate(gestures)}
    G = len(gestures)
    detections = [d for d in detections if d.label in index]
    discourse = list(discourse)
    for s in (*detections, *discourse):
        if not (math.isfinite(s.start) and math.isfinite(s.end)) or s.end <= s.start:
            raise ValueError(f"span {s} must satisfy start < end (finite, seconds)")
    durations = _durations([*detections, *discourse], durations)
    sessions = sorted(durations)
    n_frames = {name: int(_to_frame(durations[name], fps)) for name in sessions}

    # highest score first (no score counts as the lowest); ties keep the order given
    ranked = sorted(detections, key=lambda d: -math.inf if d.score is None else d.score, reverse=True)
    by_session: dict[str, list[Span]] = defaultdict(list)
    for d in ranked:
        by_session[d.session].append(d)
    track = []
    for name in sessions:
        T = n_frames[name]
        tr = np.full(T, G, dtype=np.int8 if G < 127 else np.int32)
        for d in by_session.get(name, ()):
            a, b = np.clip(_to_frame([d.start, d.end], fps), 0, T)
            free = tr[a:b] == G  # painting highest first: a frame keeps the best gesture covering it
            tr[a:b][free] = index[d.label]
        track.append(tr)

    spans: dict[tuple[int, str], list[tuple[int, int]]] = defaultdict(list)
    pos = {name: j for j, name in enumerate(sessions)}
    for s in discourse:
        T = n_frames[s.session]
        a, b = (int(x) for x in np.clip(_to_frame([s.start, s.end], fps), 0, T))
        if b > a:
            spans[(pos[s.session], canonical_function(s.label))].append((a, b))
    if not spans:
        raise ValueError("no discourse-function span covers a frame of the sessions")
    functions = _function_order(f for _, f in spans)
    fpos = {f: i for i, f in enumerate(functions)}
    rows = sorted((j, fpos[f], a, b) for (j, f), iv in spans.items() for a, b in _merge(iv))
    sess, func, start, end = (np.array(c, dtype=np.int64) for c in zip(*rows))
    counts = np.zeros((len(rows), G + 1), dtype=np.int64)
    for i, (j, _, a, b) in enumerate(rows):
        counts[i] = np.bincount(track[j][a:b], minlength=G + 1)
    return _Tracks(sessions, functions, gestures, float(fps), track, sess, func, start, end, counts)


# --------------------------------------------------------------------------------------------
# the distribution


@dataclasses.dataclass(frozen=True)
class Distribution:
    """Frames of each gesture within each discourse function, for one region.

    Attributes:
        region: ``"head"``, ``"hands"`` (or the name given with custom gestures).
        functions: ``(F,)`` canonical discourse-function labels (:func:`canonical_function`), the
            paper's first in its order, then the others alphabetically; only functions covering
            at least one frame.
        gestures: ``(G+1,)`` the target gestures, then the no-gesture label (``Other-head``).
        counts: ``(F, G+1)`` int64 frame counts; a frame inside spans of two functions counts
            for both.
        overall: ``(G+1,)`` int64 frames of each gesture over every frame of the sessions (the
            baseline, whatever the discourse function).
        fps: the analysis frame rate.
    """

    region: str
    functions: tuple[str, ...]
    gestures: tuple[str, ...]
    counts: np.ndarray
    overall: np.ndarray
    fps: float

    @property
    def frames(self) -> np.ndarray:
        """``(F,)`` frames of each discourse function."""
        return self.counts.sum(1)

    @property
    def fractions(self) -> np.ndarray:
        """``(F, G+1)`` counts normalised by each function's frames: each row sums to one."""
        return self.counts / self.frames[:, None]

    @property
    def abbreviations(self) -> tuple[str, ...]:
        return tuple(abbreviate(f) for f in self.functions)

    @property
    def target_gestures(self) -> tuple[str, ...]:
        """The gestures without the no-gesture label."""
        return self.gestures[:-1]


def _distribution(t: _Tracks, region: str) -> Distribution:
    G = len(t.gestures)
    overall = sum((np.bincount(tr, minlength=G + 1) for tr in t.track), np.zeros(G + 1, dtype=np.int64))
    return Distribution(region, tuple(t.functions), (*t.gestures, OTHER_LABEL.get(region, f"Other-{region}")),
                        t.table(), overall.astype(np.int64), t.fps)


def gesture_distribution(detections: Sequence[Span], discourse: Sequence[Span], region: str,
                         durations: Mapping[str, float] | None = None, fps: float = DEFAULT_FPS,
                         gestures: Sequence[str] | None = None) -> Distribution:
    """The distribution of a region's gestures across discourse functions (Figures 5 and 6).

    Args:
        detections: gesture spans (seconds, ``session``, ``label``, ``score``); labels that are not
            gestures of ``region`` are ignored, so all regions' detections may be passed together.
            Where two overlap, a frame takes the one with the highest ``score`` (no score = lowest;
            equal scores: the one listed first).
        discourse: discourse-function spans; labels are folded with :func:`canonical_function`,
            so ``"Negation"`` and ``"negation"`` are one function.
        region: ``"head"`` or ``"hands"``.
        durations: ``{session: seconds}``; every session analysed, including those without any
            detection. ``None``: the sessions named by the spans, each ending at its last span.
        fps: analysis frame rate (Hz); spans are rounded to frames of ``1/fps`` seconds.
        gestures: the region's target gestures (default :data:`REGION_GESTURES`).

    Raises:
        ValueError: an unknown region, a bad span or frame rate, a span in a session missing
            from ``durations``, or no discourse span inside the sessions.

    >>> d = gesture_distribution([Span(0, 1, "nod", "a", 0.2), Span(0.5, 1.5, "shake", "a", 0.9)],
    ...                          [Span(0, 2, "question", "a")], "head", fps=10)
    >>> dict(zip(d.gestures, d.counts[0].tolist()))
    {'shake': 10, 'nod': 5, 'Other-head': 5}
    """
    return _distribution(_tracks(detections, discourse, region, durations, fps, gestures), region)


# --------------------------------------------------------------------------------------------
# permutation test


def benjamini_hochberg(p: np.ndarray) -> np.ndarray:
    """Benjamini-Hochberg adjusted p-values (q-values) of any shape; NaNs stay NaN and do not count.

    >>> benjamini_hochberg(np.array([0.01, 0.04, 0.03, np.nan])).round(3).tolist()
    [0.03, 0.04, 0.04, nan]
    """
    p = np.asarray(p, dtype=np.float64)
    flat = p.ravel()
    ok = np.flatnonzero(~np.isnan(flat))
    q = np.full(flat.shape, np.nan)
    if ok.size:
        order = ok[np.argsort(flat[ok], kind="stable")]
        ranked = flat[order] * ok.size / np.arange(1, ok.size + 1)
        q[order] = np.minimum(1.0, np.minimum.accumulate(ranked[::-1])[::-1])
    return q.reshape(p.shape)


@dataclasses.dataclass(frozen=True)
class Cell:
    """One function × gesture cell of an :class:`Association`."""

    function: str
    gesture: str
    enrichment: float
    z: float
    p: float
    q: float

    @property
    def direction(self) -> str:
        return "over" if self.enrichment > 1 else "under"


@dataclasses.dataclass(frozen=True)
class Association:
    """The permutation test of one region's function × gesture table.

    Attributes:
        distribution: the observed :class:`Distribution`.
        null: the permutation scheme (:data:`NULLS`).
        n_permutations, seed: the permutations drawn.
        statistic: Pearson's X² of ``distribution.counts`` (all ``G+1`` columns).
        p_value: permutation p-value of ``statistic``.
        enrichment: ``(F, G)`` observed / expected frames, expected = function frames × gesture
            frames / all frames of the table (1 = as often as in the discourse overall).
        z: ``(F, G)`` ``(enrichment − permutation mean) / permutation std``: a standardized
            residual that accounts for the autocorrelation of frames.
        p_cells: ``(F, G)`` two-sided permutation p-values of the enrichments.
        q_cells: ``(F, G)`` Benjamini-Hochberg adjusted ``p_cells``.
    """

    distribution: Distribution
    null: str
    n_permutations: int
    seed: int
    statistic: float
    p_value: float
    enrichment: np.ndarray
    z: np.ndarray
    p_cells: np.ndarray
    q_cells: np.ndarray

    def cells(self) -> list[Cell]:
        """Every function × gesture cell, row by row."""
        d = self.distribution
        return [Cell(f, g, float(self.enrichment[i, k]), float(self.z[i, k]), float(self.p_cells[i, k]),
                     float(self.q_cells[i, k]))
                for i, f in enumerate(d.functions) for k, g in enumerate(d.target_gestures)]

    def significant(self, alpha: float = 0.05) -> list[Cell]:
        """The cells with ``q < alpha``, most significant first."""
        return sorted((c for c in self.cells() if c.q < alpha), key=lambda c: (c.q, -abs(c.z)))

    def cell(self, function: str, gesture: str) -> Cell:
        """The cell of a function (any spelling :func:`canonical_function` folds) and a gesture."""
        d = self.distribution
        i, k = d.functions.index(canonical_function(function)), d.target_gestures.index(gesture)
        return self.cells()[i * len(d.target_gestures) + k]


def _statistics(tables: np.ndarray, G: int) -> tuple[np.ndarray, np.ndarray]:
    """X² ``(P,)`` and enrichment ``(P, F, G)`` of ``(P, F, G+1)`` count tables."""
    tables = tables.astype(np.float64)
    rows = tables.sum(2, keepdims=True)
    cols = tables.sum(1, keepdims=True)
    total = rows.sum(1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        expected = rows * cols / total
        x2 = np.where(expected > 0, (tables - expected) ** 2 / expected, 0.0).sum((1, 2))
        enrichment = tables[..., :G] / expected[..., :G]
    return x2, enrichment


def _shift_tables(t: _Tracks, rng: np.random.Generator, n: int) -> np.ndarray:
    """``(n, F, G+1)`` tables with each session's gesture track circularly shifted at random."""
    K = len(t.gestures) + 1
    lengths = np.array([len(tr) for tr in t.track], dtype=np.int64)
    # cumulative one-hot counts of all sessions end to end, each preceded by a zero row
    base = np.r_[0, np.cumsum(lengths + 1)[:-1]]
    cum = np.concatenate([np.vstack([np.zeros((1, K), np.int64), np.cumsum(np.eye(K, dtype=np.int64)[tr], 0)])
                          for tr in t.track])
    T = lengths[t.span_session]
    b0 = base[t.span_session]
    L = t.span_end - t.span_start
    onehot = np.eye(len(t.functions))[t.span_function]
    shifts = rng.integers(0, np.maximum(lengths, 1), size=(n, len(lengths)))
    # rolled track frame i is original frame (i - s) mod T: a span [a, b) reads [a - s, a - s + L) with wrap-around
    a = (t.span_start[None, :] - shifts[:, t.span_session]) % T
    end = a + L
    counts = cum[b0 + np.minimum(end, T)] - cum[b0 + a] + cum[b0 + np.maximum(end - T, 0)]
    return np.einsum("pnk,nf->pfk", counts, onehot)


def _label_tables(t: _Tracks, rng: np.random.Generator, n: int) -> np.ndarray:
    """``(n, F, G+1)`` tables with the discourse labels shuffled among each session's spans."""
    func = np.broadcast_to(t.span_function, (n, len(t.span_function))).copy()
    for j in np.unique(t.span_session):
        idx = np.flatnonzero(t.span_session == j)
        func[:, idx] = func[:, idx][np.arange(n)[:, None], np.argsort(rng.random((n, idx.size)), axis=1)]
    onehot = np.eye(len(t.functions))[func]
    return np.einsum("pnf,nk->pfk", onehot, t.span_counts)


def association_test(detections: Sequence[Span], discourse: Sequence[Span], region: str,
                     durations: Mapping[str, float] | None = None, fps: float = DEFAULT_FPS,
                     gestures: Sequence[str] | None = None, n_permutations: int = 1000,
                     null: str = "shift", seed: int = 0, chunk: int = 100,
                     progress: bool = False) -> Association:
    """Test the association between a region's gestures and the discourse functions by permutation.

    Args:
        detections, discourse, region, durations, fps, gestures: as in :func:`gesture_distribution`.
        n_permutations: permutations drawn (the smallest p-value is ``1 / (1 + n_permutations)``).
        null: ``"shift"`` (circularly shift each session's gesture track) or ``"labels"``
            (shuffle the discourse labels among each session's spans), see the module docstring.
        seed: seed of the permutations.
        chunk: permutations computed at once (memory ``chunk × spans × (G+1)``).
        progress: show a tqdm progress bar.

    Raises:
        ValueError: as :func:`gesture_distribution`; an unknown ``null``; ``n_permutations < 1``.

    >>> edges = np.cumsum(np.random.default_rng(0).uniform(1, 4, 80))  # alternating phrases
    >>> dis = [Span(a, b, ("negation", "affirmation")[i % 2], "a") for i, (a, b) in enumerate(zip(edges, edges[1:]))]
    >>> det = [Span(s.start, s.start + 1, "shake", "a", 1.0) for s in dis if s.label == "negation"]
    >>> res = association_test(det, dis, "head", n_permutations=199, fps=10)
    >>> res.p_value, round(res.cell("Negation", "shake").enrichment, 2)
    (0.005, 1.99)
    """
    from tqdm import tqdm

    if null not in NULLS:
        raise ValueError(f"unknown null {null!r}; expected one of {', '.join(NULLS)}")
    if not (isinstance(n_permutations, (int, np.integer)) and n_permutations >= 1):
        raise ValueError(f"n_permutations must be a positive integer, got {n_permutations!r}")
    t = _tracks(detections, discourse, region, durations, fps, gestures)
    dist = _distribution(t, region)
    G = len(t.gestures)
    x2, enrichment = _statistics(dist.counts[None], G)
    x2, enrichment = float(x2[0]), enrichment[0]
    rng = np.random.default_rng(seed)
    draw = _shift_tables if null == "shift" else _label_tables
    # relative tolerance: a permutation reproducing the observed table must count as "as extreme"
    tol = 1e-9
    ge_x2 = 0
    ge = np.zeros_like(enrichment)
    le = np.zeros_like(enrichment)
    s1 = np.zeros_like(enrichment)
    s2 = np.zeros_like(enrichment)
    m = np.zeros_like(enrichment)
    with tqdm(total=n_permutations, desc=f"permutations ({region})", unit="perm", disable=not progress) as bar:
        done = 0
        while done < n_permutations:
            n = min(chunk, n_permutations - done)
            px2, pe = _statistics(draw(t, rng, n), G)
            ge_x2 += int((px2 >= x2 - tol * abs(x2)).sum())
            undefined = np.isnan(pe)
            # an undefined permuted enrichment (no gesture frame in the table) counts as extreme both ways
            ge += ((pe >= enrichment - tol * np.abs(enrichment)) | undefined).sum(0)
            le += ((pe <= enrichment + tol * np.abs(enrichment)) | undefined).sum(0)
            ok = np.where(undefined, 0.0, pe)
            s1 += ok.sum(0)
            s2 += (ok ** 2).sum(0)
            m += (~undefined).sum(0)
            done += n
            bar.update(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        p_cells = np.minimum(1.0, 2.0 * np.minimum(ge + 1, le + 1) / (n_permutations + 1))
        p_cells[np.isnan(enrichment)] = np.nan
        mean = s1 / m
        std = np.sqrt(np.maximum(s2 / m - mean ** 2, 0.0))
        z = np.where(std > 0, (enrichment - mean) / std, np.nan)
    return Association(dist, null, int(n_permutations), int(seed), x2, (ge_x2 + 1) / (n_permutations + 1),
                       enrichment, z, p_cells, benjamini_hochberg(p_cells))


# --------------------------------------------------------------------------------------------
# plots and tables


def plot_distribution(dist: Distribution, association: Association | None = None,
                      path: str | os.PathLike | None = None, alpha: float = 0.05, show_other: bool = True,
                      title: str | None = None, size: tuple[float, float] = (9.0, 3.2), dpi: int = 100):
    """Grouped bars per discourse function, one bar per gesture (the paper's Figures 5 and 6).

    With ``association``, cells with ``q < alpha`` are marked above their bar: ▲ over-represented,
    ▼ under-represented. Uses the Agg canvas directly (no pyplot state, no display needed).

    Args:
        dist: the distribution.
        association: its permutation test (optional).
        path: write the figure as PNG there (atomically).
        show_other: draw the no-gesture bars too (as the paper does).
        title: the figure title (default: the region).

    Returns:
        The :class:`matplotlib.figure.Figure`.

    >>> d = gesture_distribution([Span(0, 1, "nod", "a")], [Span(0, 2, "question", "a")], "head", fps=10)
    >>> fig = plot_distribution(d)
    >>> [t.get_text() for t in fig.axes[0].get_xticklabels()]
    ['Que']
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    frac = dist.fractions
    cols = list(range(len(dist.gestures) if show_other else len(dist.target_gestures)))
    F = len(dist.functions)
    width = 0.8 / len(cols)
    x = np.arange(F)
    colors = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"]
    top = float(np.nanmax(frac[:, cols])) if F else 1.0
    for n, k in enumerate(cols):
        is_other = k == len(dist.gestures) - 1
        color = "#bbbbbb" if is_other else colors[k % len(colors)]
        xs = x - 0.4 + width * (n + 0.5)
        ax.bar(xs, frac[:, k], width, label=dist.gestures[k], color=color, edgecolor="white", linewidth=0.3)
        if association is not None and not is_other:
            q, e = association.q_cells[:, k], association.enrichment[:, k]
            for up, marker in ((True, "^"), (False, "v")):
                hit = (q < alpha) & ((e > 1) if up else (e < 1))
                ax.plot(xs[hit], frac[hit, k] + 0.02 * top, marker, color=color, markersize=4, linestyle="none")
    ax.set_xticks(x, dist.abbreviations)
    ax.set_xlim(-0.6, F - 0.4)
    ax.set_ylabel("fraction of frames")
    ax.set_ylim(0, top * 1.08 if top > 0 else 1)
    ax.grid(axis="y", linewidth=0.3)
    ax.set_axisbelow(True)
    ax.spines[["top", "right"]].set_visible(False)
    if title is None:
        title = f"{dist.region}: gestures across discourse functions"
        if association is not None:
            title += f" (X² = {association.statistic:.4g}, permutation p = {association.p_value:.3g}; ▲▼ q < {alpha:g})"
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, ncols=len(cols), loc="upper center", bbox_to_anchor=(0.5, -0.12), frameon=False)
    if path is not None:
        from .io._atomic import atomic_path

        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png")
    return fig


def write_table(path: str | os.PathLike, header: Sequence[str], rows: Iterable[Sequence]) -> None:
    """Write rows as CSV atomically; floats with 6 significant digits, NaN as an empty cell."""
    import csv
    import io

    from .io._atomic import atomic_path

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(["" if isinstance(v, float) and math.isnan(v) else (f"{v:.6g}" if isinstance(v, float) else v)
                 for v in row] for row in rows)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue(), encoding="utf-8")


#: Columns of :func:`write_distribution_csv`.
DISTRIBUTION_COLUMNS = ("region", "function", "abbreviation", "function_frames", "gesture", "frames", "fraction",
                        "enrichment", "z", "p", "q")


def write_distribution_csv(path: str | os.PathLike, dist: Distribution, association: Association | None = None) -> None:
    """Write the distribution in long format, one row per function × gesture (no-gesture label included).

    Columns :data:`DISTRIBUTION_COLUMNS`; ``enrichment, z, p, q`` are empty without an
    association and for the no-gesture label.

    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "head.csv")
    >>> d = gesture_distribution([Span(0, 1, "nod", "a")], [Span(0, 2, "question", "a")], "head", fps=10)
    >>> write_distribution_csv(p, d)
    >>> print(open(p).read().splitlines()[2])
    head,question,Que,20,nod,10,0.5,,,,
    """
    G = len(dist.target_gestures)
    rows = []
    for i, f in enumerate(dist.functions):
        for k, g in enumerate(dist.gestures):
            stats = [math.nan] * 4
            if association is not None and k < G:
                stats = [float(association.enrichment[i, k]), float(association.z[i, k]),
                         float(association.p_cells[i, k]), float(association.q_cells[i, k])]
            rows.append([dist.region, f, abbreviate(f), int(dist.frames[i]), g, int(dist.counts[i, k]),
                         float(dist.fractions[i, k]), *stats])
    write_table(path, DISTRIBUTION_COLUMNS, rows)


def write_association_csv(path: str | os.PathLike, associations: Sequence[Association]) -> None:
    """Write the global tests, one row per region: ``region,statistic,p_value,null,n_permutations,seed,fps``."""
    write_table(path, ("region", "statistic", "p_value", "null", "n_permutations", "seed", "fps"),
                [[a.distribution.region, a.statistic, a.p_value, a.null, a.n_permutations, a.seed, a.distribution.fps]
                 for a in associations])
