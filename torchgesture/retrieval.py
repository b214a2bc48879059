"""The paper's two-step gesture detector (Sections 4 and 5), composed from its parts.

:class:`GestureRetriever` holds the four stages as objects passed in, not hidden — a
:class:`~torchgesture.reduce.TemporalReducer`, a :class:`~torchgesture.segment.MultiScaleSegmenter`,
a :class:`~torchgesture.prefilter.OneClassPrefilter` and a
:class:`~torchgesture.dtak.MultiScaleDTAK` aligner — plus the corpus-wide
:class:`~torchgesture.features.ZNorm`. For one target gesture it

1. z-normalises the region's angles over every session of the corpus;
2. reduces each session's stream (LBG-VQ + run collapse); an example is the run of its session's
   reduced frames inside the example span, so examples and streams share one reduction;
3. builds the multi-scale segments from the reduced example lengths;
4. discards the segments the one-class SVMs (fitted on the examples' per-dimension stds) reject;
5. scores the survivors with the median DTAK similarity over the examples (one
   :func:`~torchgesture.dtak.multiscale_dtak` call per session over the starts with a survivor);
6. keeps, inside each window, the best-scoring of every set of overlapping segments (greedy
   non-maximum suppression), and merges the windows by the same suppression over the union;
7. keeps the segments scoring at least the threshold (fitted by 3-fold cross-validation on
   annotated sessions, :func:`fit_threshold`, or derived from the examples alone).

With ``contrast=True`` a segment more similar (median DTAK) to the examples of another gesture of
the same region than to the target's is not a detection. Detections are
:class:`~torchgesture.io.Span` s in seconds of the original stream, with the median score.

The per-session scores are a plain :class:`SessionScores` (the ``(S, L)`` median-score matrix, the
prefilter mask and the index map), and :func:`candidate_spans` turns any such matrix into spans with
the same suppression, so another scorer can plug in its own scores under the same protocol.
The choices are written out in ``docs/retrieval.md``.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import os
from typing import Iterable, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from ._runtime import torch_threads
from .errors import FormatError
from .evaluate import PRF, pr_curve, precision_recall_f
from .features import FEATURE_KINDS, KINEMATIC_CHANNELS, ZNorm, _unwrap_degrees, kinematic_features
from .io.session import HANDS_CHANNELS, HEAD_CHANNELS, REGION_DIMS, Corpus, Session
from .io.spans import Span
from .reduce import Reduction, TemporalReducer, original_span, reduce_span
from .segment import MultiScaleSegmenter, Segmentation

__all__ = [
    "GESTURE_REGION", "PAPER_SIGMA", "DEFAULT_SIGMA_RULE", "SIGMA_RULES", "DIM_WEIGHT_RULES", "COHORT_SCOPES",
    "SessionScores", "FoldResult", "ThresholdFit",
    "greedy_nms", "candidate_spans", "apply_threshold", "best_threshold", "fit_threshold",
    "loo_scores", "pairwise_dtak", "examples_threshold", "cohort_windows", "GestureRetriever",
]

#: Region of each of the paper's gestures (other labels: any region, see ``contrast_labels``).
GESTURE_REGION = {"shake": "head", "nod": "head", "so_what": "hands", "to_fro": "hands", "regress": "hands"}
#: The paper's kernel width on z-normalised angles (Section 4.3).
PAPER_SIGMA = 0.1
#: The default kernel-width rule: the median distance between the target's example frames
#: (:func:`~torchgesture.dtak.adaptive_sigma`); it beat the paper's 0.1 on synthetic and real data.
DEFAULT_SIGMA_RULE = "median"
#: The DTAK weight of the warping (vertical, horizontal) steps: 0, only matched frame pairs earn
#: similarity; 1 is Zhou's DTAK, where warping is free (:mod:`torchgesture.dtak`). 0 measured
#: best on the real (Bandai-Namco) and synthetic corpora, see ``docs/dtak.md``.
DEFAULT_WARP_WEIGHT = 0.0
#: The rules :func:`~torchgesture.dtak.adaptive_sigma` knows.
SIGMA_RULES = ("median", "zhou", "mean", "nn")
#: The ``dim_weights`` choices of :class:`GestureRetriever` (``None``: unweighted kernel).
DIM_WEIGHT_RULES = (None, "consistency")
#: Where :class:`GestureRetriever`'s cohort windows come from (its ``cohort_scope``).
COHORT_SCOPES = ("corpus", "session")


def _median(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """The median (mean of the two middle values for an even count), NaN-free inputs."""
    n = x.shape[dim]
    s = x.sort(dim).values
    lo = s.narrow(dim, (n - 1) // 2, 1)
    hi = s.narrow(dim, n // 2, 1)
    return ((lo + hi) / 2).squeeze(dim)


# --------------------------------------------------------------------------------------------
# scores of one session and the decision


@dataclasses.dataclass
class SessionScores:
    """Everything the decision needs about one session, in reduced frames.

    Attributes:
        session: the session name.
        label: the target gesture.
        fps: frame rate of the original stream.
        reduction: the session's :class:`~torchgesture.reduce.Reduction` (index map to original
            frames, kept fraction).
        segmentation: the candidate segments (``starts (S,)``, ``lengths (L,)``, windows).
        passed: ``(S, L)`` bool, candidate segments the prefilter accepts.
        score: ``(S, L)`` float64 median DTAK against the target's examples, minus ``cohort_offset``
            when there is one; NaN where not passed.
        contrast: ``{gesture: (S, L) float64}`` median DTAK against each other gesture's examples
            (NaN where not passed), minus the same ``cohort_offset``; empty without contrast examples.
        cohort_offset: ``(S, L)`` float64 ``cohort_weight`` × the mean DTAK against the retriever's
            cohort windows (NaN where not passed), or ``None`` without a cohort. It is subtracted
            from ``score`` and from every contrast score alike, so the contrast rule compares the
            median DTAK as without it.
        contrast_margin: by how much the target's score must exceed every other gesture's for the
            segment to stay a candidate under contrast (the retriever's ``contrast_margin``).
    """

    session: str
    label: str
    fps: float
    reduction: Reduction
    segmentation: Segmentation
    passed: torch.Tensor
    score: torch.Tensor
    contrast: dict[str, torch.Tensor] = dataclasses.field(default_factory=dict)
    cohort_offset: torch.Tensor | None = None
    contrast_margin: float = 0.0

    @property
    def n_frames(self) -> int:
        return self.reduction.n_frames

    @property
    def duration(self) -> float:
        return self.n_frames / self.fps

    @property
    def kept_fraction(self) -> float:
        return self.reduction.kept_fraction

    def eligible(self, contrast: bool = True) -> torch.Tensor:
        """``(S, L)`` bool: passed, scored, and (with ``contrast``) not closer to another gesture,
        i.e. no other gesture's median DTAK plus ``contrast_margin`` exceeds the target's."""
        ok = self.passed & torch.isfinite(self.score)
        if contrast:
            for other in self.contrast.values():
                ok &= ~(other + self.contrast_margin > self.score)
        return ok

    def seconds(self, start_index: torch.Tensor, length_index: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Original-stream seconds ``[start, end)`` of segments given by (start, length) indices."""
        lo = self.segmentation.starts[start_index]
        hi = lo + self.segmentation.lengths[length_index]
        a, b = original_span(self.reduction, lo, hi)
        return a.double().numpy() / self.fps, b.double().numpy() / self.fps


def greedy_nms(starts: np.ndarray, ends: np.ndarray, scores: np.ndarray,
               groups: np.ndarray | None = None) -> np.ndarray:
    """Greedy non-maximum suppression of integer intervals ``[start, end)``.

    In descending score order (ties: earlier start, then shorter), an interval is kept unless it
    overlaps (shares a frame with) one already kept *in its group*. Returns the kept indices,
    sorted. Thresholding commutes with it: the intervals kept among those scoring ``>= t`` are the
    kept intervals scoring ``>= t``.

    >>> greedy_nms(np.array([0, 3, 5, 9]), np.array([3, 8, 9, 12]), np.array([0.5, 0.9, 0.7, 0.1])).tolist()
    [0, 1, 3]
    >>> greedy_nms(np.array([0, 3]), np.array([4, 8]), np.array([0.5, 0.9]), groups=np.array([0, 1])).tolist()
    [0, 1]
    """
    starts, ends = np.asarray(starts, dtype=np.int64), np.asarray(ends, dtype=np.int64)
    scores = np.asarray(scores, dtype=np.float64)
    if not starts.shape == ends.shape == scores.shape or starts.ndim != 1:
        raise ValueError(f"starts, ends and scores must be (N,), got {starts.shape}, {ends.shape}, {scores.shape}")
    if len(starts) == 0:
        return np.zeros(0, dtype=np.int64)
    if (ends <= starts).any() or starts.min() < 0:
        raise ValueError("intervals must satisfy 0 <= start < end")
    groups = np.zeros(len(starts), dtype=np.int64) if groups is None else np.asarray(groups, dtype=np.int64)
    order = np.lexsort((ends, starts, -scores, groups))
    keep = np.zeros(len(starts), dtype=bool)
    # plain Python ints and a bytearray: its find() tests a range in C, without the per-call
    # overhead of a numpy slice (this loop runs once per segment and window)
    occupied = bytearray(int(ends.max()))
    current = None
    touched: list[tuple[int, int]] = []
    for i, a, b, g in zip(order.tolist(), starts[order].tolist(), ends[order].tolist(), groups[order].tolist()):
        if g != current:  # a new group: free the frames the previous one occupied
            for lo, hi in touched:
                occupied[lo:hi] = bytes(hi - lo)
            touched, current = [], g
        if occupied.find(1, a, b) < 0:
            keep[i] = True
            occupied[a:b] = b"\x01" * (b - a)
            touched.append((a, b))
    return np.flatnonzero(keep)


def candidate_spans(scores: SessionScores, contrast: bool = True, score: torch.Tensor | None = None,
                    per_window: bool = True) -> list[Span]:
    """The non-overlapping candidate detections of one session, before the threshold.

    Inside each window the overlapping eligible segments compete (greedy suppression by score,
    :func:`greedy_nms`); the survivors of all windows then compete again over their union, so the
    result never overlaps. Both steps commute with the threshold, so :func:`apply_threshold` on
    the result equals suppressing only the segments above the threshold, and a threshold sweep
    (cross-validation) needs the suppression once.

    Args:
        scores: the session's :class:`SessionScores`.
        contrast: drop segments closer to another gesture's examples (when there are any).
        score: an ``(S, L)`` score matrix to use instead of ``scores.score`` (higher = more
            similar; NaN = not a candidate), for another scorer under the same protocol.
        per_window: ``False`` skips the per-window step (one suppression over all segments).

    Returns:
        spans in seconds of the original stream, sorted by start, ``score`` = the segment score.
    """
    if score is not None:
        if score.shape != scores.score.shape:
            raise ValueError(f"score must be {tuple(scores.score.shape)}, got {tuple(score.shape)}")
        scores = dataclasses.replace(scores, score=score.to(torch.float64))
    with torch_threads(1):  # small tensor ops and a Python loop: one thread is faster
        ok = scores.eligible(contrast)
        seg = scores.segmentation
        value = scores.score
        lengths = seg.lengths
        if per_window:
            member_ok = seg.window_mask() & ok[seg.members[:, 0]]
            m, li = member_ok.nonzero(as_tuple=True)
            si = seg.members[m, 0]
            lo = seg.starts[si]
            kept = greedy_nms(lo.numpy(), (lo + lengths[li]).numpy(), value[si, li].numpy(), seg.members[m, 1].numpy())
            # a segment kept in several windows enters the union once
            pairs = torch.unique(torch.stack([si[kept], li[kept]], 1), dim=0).reshape(-1, 2)
            si, li = pairs[:, 0], pairs[:, 1]
        else:
            si, li = ok.nonzero(as_tuple=True)
        lo = seg.starts[si]
        kept = greedy_nms(lo.numpy(), (lo + lengths[li]).numpy(), value[si, li].numpy())
        si, li = si[kept], li[kept]
        t0, t1 = scores.seconds(si, li)
        vals = value[si, li].tolist()
        spans = [Span(float(a), float(b), scores.label, scores.session, float(v)) for a, b, v in zip(t0, t1, vals)]
        return sorted(spans, key=lambda x: (x.start, x.end))


def apply_threshold(candidates: Iterable[Span], threshold: float) -> list[Span]:
    """The candidates scoring at least ``threshold``.

    >>> apply_threshold([Span(0, 1, "nod", "a", 0.4), Span(2, 3, "nod", "a", 0.6)], 0.5)
    [Span(start=2, end=3, label='nod', session='a', score=0.6)]
    """
    return [c for c in candidates if c.score is not None and c.score >= threshold]


# --------------------------------------------------------------------------------------------
# threshold


def best_threshold(candidates: Sequence[Span], truth: Sequence[Span], rule: str = "overlap") -> tuple[float, PRF]:
    """The threshold maximising F of ``candidates`` (scored spans) against ``truth``.

    The F-maximising cut-off keeps the top-``k`` candidates; the threshold is placed halfway
    between the ``k``-th score and the next lower one (at the ``k``-th score when it is the
    lowest), so it generalises to unseen scores in between. Ties in F go to the highest
    threshold (the fewest detections). With no candidate the threshold is ``+inf``; when keeping
    nothing is best (no truth), it is just above the top score.

    >>> c = [Span(0, 1, "nod", "a", 0.9), Span(2, 3, "nod", "a", 0.5), Span(4, 5, "nod", "a", 0.7)]
    >>> t, prf = best_threshold(c, [Span(0, 1, "nod", "a"), Span(2, 3, "nod", "a")])
    >>> t, round(prf.f, 2)
    (0.5, 0.8)
    """
    thresholds, prfs = pr_curve(candidates, truth, rule)
    f = np.array([p.f for p in prfs])
    k = int(np.argmax(f))
    if len(thresholds) == 1:
        return math.inf, prfs[0]
    if k == 0:
        return float(np.nextafter(thresholds[1], np.inf)), prfs[0]
    t = thresholds[k] if k + 1 == len(thresholds) else (thresholds[k] + thresholds[k + 1]) / 2
    return float(t), prfs[k]


@dataclasses.dataclass(frozen=True)
class FoldResult:
    """One cross-validation fold: the threshold fitted on the dev folds, evaluated on the test fold."""

    fold: int
    test: str
    threshold: float
    dev: PRF
    test_prf: PRF


@dataclasses.dataclass(frozen=True)
class ThresholdFit:
    """The cross-validated threshold: the mean of the fold thresholds (the paper).

    ``method`` is ``"sessions"`` (folds of whole sessions) or ``"thirds"`` (contiguous thirds of
    time of every session); ``test`` pools the counts of the test folds.
    """

    threshold: float
    method: str
    folds: tuple[FoldResult, ...]
    test: PRF

    def describe(self) -> str:
        per = ", ".join(f"{f.test_prf.f:.2f}" for f in self.folds)
        return f"{len(self.folds)}-fold CV by {self.method} (test F per fold {per}; pooled {self.test.f:.2f})"


def _fold_of(span: Span, durations: Mapping[str, float], session_fold: Mapping[str, int] | None, n_folds: int) -> int:
    if session_fold is not None:
        return session_fold[span.session]
    mid = (span.start + span.end) / 2
    return min(int(n_folds * mid / durations[span.session]), n_folds - 1)


def fit_threshold(candidates: Sequence[Span], truth: Sequence[Span], durations: Mapping[str, float],
                  n_folds: int = 3, rule: str = "overlap") -> ThresholdFit:
    """Cross-validate the decision threshold on fully annotated sessions (Section 4.3).

    The annotated sessions (``durations``) form ``n_folds`` folds: whole sessions, dealt in name
    order (session ``i`` → fold ``i mod n_folds``) when there are at least ``n_folds`` of them,
    otherwise contiguous ``1/n_folds``-ths of time of every session (a span belongs to the part
    holding its midpoint). For each fold the threshold maximising F on the other folds
    (:func:`best_threshold`) is applied to it; the final threshold is the mean of the fold
    thresholds.

    Args:
        candidates: the scored, suppressed candidates of the annotated sessions
            (:func:`candidate_spans`); spans of other sessions are ignored.
        truth: the annotated spans of the target gesture in those sessions.
        durations: ``{session: seconds}`` of the annotated sessions.
        n_folds: number of folds (3 in the paper).
        rule: the matching rule of :func:`~torchgesture.evaluate.precision_recall_f`.

    >>> cands = [Span(t, t + 1, "nod", "a", 0.9 if t % 4 == 0 else 0.3) for t in range(0, 60, 2)]
    >>> truth = [Span(t, t + 1, "nod", "a") for t in range(0, 60, 4)]
    >>> fit = fit_threshold(cands, truth, {"a": 60.0})
    >>> fit.method, round(fit.threshold, 2), fit.test.f
    ('thirds', 0.6, 1.0)
    """
    if n_folds < 2:
        raise ValueError(f"n_folds must be at least 2, got {n_folds}")
    if not durations:
        raise ValueError("fit_threshold needs at least one annotated session")
    names = sorted(durations)
    session_fold = {name: i % n_folds for i, name in enumerate(names)} if len(names) >= n_folds else None
    keep = set(names)
    cand = [c for c in candidates if c.session in keep]
    tru = [t for t in truth if t.session in keep]
    cand_fold = np.array([_fold_of(c, durations, session_fold, n_folds) for c in cand], dtype=np.int64)
    tru_fold = np.array([_fold_of(t, durations, session_fold, n_folds) for t in tru], dtype=np.int64)
    folds = []
    for k in range(n_folds):
        dev_c = [c for c, f in zip(cand, cand_fold) if f != k]
        dev_t = [t for t, f in zip(tru, tru_fold) if f != k]
        test_c = [c for c, f in zip(cand, cand_fold) if f == k]
        test_t = [t for t, f in zip(tru, tru_fold) if f == k]
        t, dev = best_threshold(dev_c, dev_t, rule)
        test = precision_recall_f(apply_threshold(test_c, t), test_t, rule=rule)
        where = (", ".join(n for n in names if session_fold[n] == k) if session_fold is not None
                 else f"third {k + 1} of {len(names)} session(s)" if n_folds == 3 else f"part {k + 1}/{n_folds}")
        folds.append(FoldResult(k, where, t, dev, test))
    finite = [f.threshold for f in folds if math.isfinite(f.threshold)]
    threshold = float(np.mean(finite)) if finite else math.inf
    return ThresholdFit(threshold, "sessions" if session_fold is not None else "thirds", tuple(folds),
                        PRF.pooled(f.test_prf for f in folds))


def loo_scores(examples: torch.Tensor, example_lengths: torch.Tensor, aligner: nn.Module) -> torch.Tensor:
    """``(E,)`` leave-one-out score of each example: its median DTAK against the other examples.

    This is the score a perfectly segmented instance of the gesture would get, so a low quantile
    of it gives a threshold from the examples alone (:attr:`GestureRetriever.default_threshold_`).
    """
    E = examples.shape[0]
    if E < 2:
        raise ValueError("leave-one-out scores need at least two examples")
    sim = pairwise_dtak(aligner, examples, examples, example_lengths, example_lengths).double()
    off = sim[~torch.eye(E, dtype=torch.bool)].reshape(E, E - 1)
    return _median(off, -1)


def pairwise_dtak(aligner: nn.Module, x: torch.Tensor, y: torch.Tensor, x_lengths: torch.Tensor | None = None,
                  y_lengths: torch.Tensor | None = None) -> torch.Tensor:
    """``(N, M)`` DTAK between padded sequences as ``aligner`` scores them: its own ``pairwise``
    when it has one (an aligner with its own frame space, e.g.
    :class:`~torchgesture.models.encoder.EncodedAligner`), else :func:`~torchgesture.dtak.cdist_dtak`
    with its ``sigma``, ``backend``, ``warp_weight`` and ``weights`` (the kernel of a
    :class:`~torchgesture.dtak.MultiScaleDTAK`)."""
    if hasattr(aligner, "pairwise"):
        return aligner.pairwise(x, y, x_lengths, y_lengths)
    from .dtak import cdist_dtak

    return cdist_dtak(x, y, aligner.sigma, x_lengths, y_lengths, backend=getattr(aligner, "backend", "auto"),
                      warp_weight=getattr(aligner, "warp_weight", 1.0), weights=getattr(aligner, "weights", None))


def examples_threshold(loo: torch.Tensor, quantile: float = 0.1, factor: float = 0.9) -> float:
    """A threshold from the examples alone: ``factor`` × the ``quantile`` quantile of their
    leave-one-out scores (:func:`loo_scores`).

    A found instance scores a little below the examples among themselves (its segment is cut on
    the start/length grid, and with the default warp weight 0 every frame it misses costs), hence
    the factor; 0.1 and 0.9 measured best of the rules tried on the synthetic and the Bandai-Namco
    corpora (``docs/retrieval.md``).

    >>> examples_threshold(torch.tensor([0.5, 0.6, 0.7, 0.8]), quantile=0.0, factor=1.0)
    0.5
    """
    return float(torch.quantile(loo.double(), quantile)) * factor


def cohort_windows(stream_lengths: Sequence[int], lengths: Sequence[int], n: int, seed: int = 0,
                   exclude: Sequence[Sequence[tuple[int, int]]] | None = None) -> list[tuple[int, int, int]]:
    """``n`` random windows of the streams for cohort normalisation (:class:`GestureRetriever`'s ``cohort``).

    Window ``k`` has length ``lengths[k % len(lengths)]``; its start is drawn uniformly from every
    start where a window of that length fits in a stream, pooled over the streams, and avoids the
    ``exclude`` ranges (e.g. the examples). Seeded: the same arguments give the same windows.

    Args:
        stream_lengths: the number of frames of each stream.
        lengths: the window lengths to cycle through (e.g. the examples' reduced lengths).
        n: how many windows.
        seed: the draw's seed.
        exclude: per stream, ``[lo, hi)`` frame ranges a window must not overlap.

    Returns:
        ``[(stream, start, length)] * n``.

    Raises:
        ValueError: ``n`` or a length below 1, ``exclude`` not one list per stream, or no stream
            with room for a window of one of the lengths.

    >>> cohort_windows([100, 50], [20, 30], 3, exclude=[[(0, 90)], []])
    [(1, 26, 20), (1, 13, 30), (1, 15, 20)]
    """
    lengths = [int(v) for v in lengths]
    if n < 1 or not lengths or min(lengths) < 1:
        raise ValueError(f"need n >= 1 windows of positive lengths, got n={n}, lengths={lengths}")
    exclude = [[] for _ in stream_lengths] if exclude is None else exclude
    if len(exclude) != len(stream_lengths):
        raise ValueError(f"exclude must list the ranges of each of the {len(stream_lengths)} streams, "
                         f"got {len(exclude)}")
    starts = {}  # length -> (stream, start) of every allowed window
    for length in set(lengths):
        found = []
        for k, (total, ranges) in enumerate(zip(stream_lengths, exclude)):
            ok = np.ones(max(0, int(total) - length + 1), dtype=bool)
            for lo, hi in ranges:  # a window [s, s + length) overlaps [lo, hi) iff lo - length < s < hi
                ok[max(0, lo - length + 1):max(0, hi)] = False
            found.append(np.stack([np.full(int(ok.sum()), k), np.flatnonzero(ok)], 1))
        starts[length] = np.concatenate(found)
        if not len(starts[length]):
            raise ValueError(f"no stream has room for a window of {length} frames away from the excluded ranges")
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        length = lengths[i % len(lengths)]
        stream, start = starts[length][rng.integers(len(starts[length]))]
        out.append((int(stream), int(start), length))
    return out


# --------------------------------------------------------------------------------------------
# the retriever


def _velocity(x: torch.Tensor, fps: float) -> torch.Tensor:
    """``x (T, D)`` degrees → ``(T, D)`` degrees/s: central differences of the unwrapped angles
    (one-sided at the ends), so a ±180° crossing is a small step, not a jump.

    >>> _velocity(torch.tensor([[170.0], [-170.0], [-150.0]]), fps=10.0).squeeze(1)
    tensor([200., 200., 200.])
    """
    if len(x) < 2:
        return torch.zeros_like(x)
    return (torch.gradient(_unwrap_degrees(x.double()), dim=0)[0] * fps).to(x.dtype)


def _detrend(x: torch.Tensor, window: int) -> torch.Tensor:
    """``x (T, D)`` degrees minus its centred moving average over ``window`` frames (shrinking at
    the ends), computed on the unwrapped angles so a ±180° crossing is not averaged through 0.

    >>> _detrend(torch.tensor([[0.0], [1.0], [2.0], [3.0], [10.0]]), 3).squeeze(1)
    tensor([-0.5000,  0.0000,  0.0000, -2.0000,  3.5000])
    """
    u = _unwrap_degrees(x.double())
    c = torch.cat([u.new_zeros(1, u.shape[1]), torch.cumsum(u, 0)])
    t = torch.arange(len(u))
    lo, hi = (t - window // 2).clamp(min=0), (t + (window - 1) // 2 + 1).clamp(max=len(u))
    mean = (c[hi] - c[lo]) / (hi - lo).unsqueeze(1)
    return (u - mean).to(x.dtype)


def _read_spans(spans, what: str) -> tuple[list[Span], str]:
    """Spans given in memory or as a CSV file, and the name to use in error messages."""
    from .io.annotations import read_csv

    if isinstance(spans, (str, os.PathLike)):
        return read_csv(spans), os.fspath(spans)
    return list(spans), what


def _pad(seqs: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Examples as ``(E, Lmax, D)`` float64 (DTAK scores at the paper's σ underflow float32) + lengths."""
    lengths = torch.tensor([len(s) for s in seqs], dtype=torch.long)
    out = torch.zeros(len(seqs), int(lengths.max()), seqs[0].shape[1], dtype=torch.float64)
    for i, s in enumerate(seqs):
        out[i, : len(s)] = s
    return out, lengths


class GestureRetriever(nn.Module):
    """Find one target gesture in a corpus from a few examples (paper Sections 4–5).

    Args:
        reducer: the temporal reduction (:class:`~torchgesture.reduce.TemporalReducer`).
        segmenter: the multi-scale windows (:class:`~torchgesture.segment.MultiScaleSegmenter`).
        prefilter: an unfitted :class:`~torchgesture.prefilter.OneClassPrefilter` (cloned and
            fitted on the examples' per-dimension stds by :meth:`fit`).
        aligner: the DTAK scorer (:class:`~torchgesture.dtak.MultiScaleDTAK`, its ``sigma`` is
            the kernel width on z-normalised angles).
        normalizer: a :class:`~torchgesture.features.ZNorm`; one given fitted is used as is,
            otherwise :meth:`fit` fits it on every session of the corpus that has the region.
        threshold: a fixed decision threshold (overrides the fitted ones).
        contrast: reject segments closer to another gesture of the region (when the examples hold
            any).
        contrast_margin: with ``contrast``, also reject a segment whose median DTAK against the
            target's examples exceeds another gesture's by less than this (``0``: the paper's
            rule, the highest similarity wins; ``docs/retrieval.md``).
        contrast_labels: the other gestures to contrast with; ``None``: every other label of the
            examples except those :data:`GESTURE_REGION` puts in another region.
        default_quantile, default_factor: when neither ``threshold`` nor :meth:`fit_threshold`
            set one, the threshold is ``default_factor`` × the ``default_quantile`` quantile of the
            examples' leave-one-out scores (:func:`examples_threshold`).
        sigma_rule: ``None`` keeps the aligner's ``sigma``; ``"zhou"``, ``"median"``, ``"mean"``
            or ``"nn"`` derive it from the target's reduced example frames at :meth:`fit`
            (:func:`~torchgesture.dtak.adaptive_sigma`, times ``sigma_factor``) for a copy of the
            aligner, ``aligner_``.
        detrend_s: subtract a centred moving average of this many seconds from the angles before
            everything else (``None``: the paper's absolute angles; see ``docs/retrieval.md``).
        velocity: append each angle's velocity (degrees/s, central differences of the unwrapped
            angles) to the angles, ``(T, 2D)`` features z-normalised together: finds gestures
            that are velocity bursts on a drifting posture (the synthetic nods and shakes), not
            a default (it loses real arm gestures; ``docs/retrieval.md``).
        features: what the retriever reads of the region: ``"angles"`` (the paper's Euler angles,
            the default) or ``"kinematic"`` (:func:`~torchgesture.features.kinematic_features`:
            the hands as elbow and wrist positions and the directions the backs of the hands face,
            18 dimensions; the head as its forward and up directions, 6), computed before
            ``detrend_s`` and ``velocity``; or one of them per region, ``{"hands": "kinematic"}``
            (a region not named reads its angles). With the learned retriever the kinematic hands
            raised the search F on real arm gestures (``docs/learned-retrieval.md``).
        dim_weights: ``None`` (every dimension weighs 1 in the DTAK frame kernel) or
            ``"consistency"``: at :meth:`fit`, weigh each dimension by how much of its variance
            in the target's examples is motion rather than posture differences between them
            (:func:`~torchgesture.dtak.consistency_weights`); ``sigma_rule`` then measures the
            weighted frames. It raised the search F on real and synthetic corpora
            (``docs/retrieval.md``); the aligner must have ``weights``.
        cohort: cohort normalisation (speaker verification's T-norm, its mean shift): at
            :meth:`fit`, draw this many random windows of the corpus's reduced streams, away from
            every example (:func:`cohort_windows`, lengths cycling through the examples'), and
            score a segment by its median DTAK against the examples minus ``cohort_weight`` × its
            mean DTAK against these windows. A segment that resembles any stretch of the streams
            (walking, standing) loses score; one that resembles only the examples keeps it. No
            annotation is used. ``0`` (the default, the paper's score): off.
        cohort_weight: the weight of the cohort term (``≥ 0``).
        cohort_seed: the seed of the cohort windows' draw.
        cohort_scope: where the cohort windows come from: ``"corpus"`` (the default: one set
            for every session, drawn from all the streams) or ``"session"`` (a set per session,
            drawn from that session's own stream, so each session's scores are normalised
            against its own background; a session with no room for a window away from the
            examples, e.g. one holding only the examples, takes the corpus-wide set). On the
            learned retriever it lost on held-out real corpora (``docs/learned-retrieval.md``).

    Attributes (after :meth:`fit`):
        label_, region_: the target gesture and its region.
        features_: what is read of the region, ``"angles"`` or ``"kinematic"``.
        examples_: the target's example spans; ``example_lengths_`` their reduced lengths.
        contrast_labels_: the contrast gestures in use.
        prefilter_: the fitted :class:`~torchgesture.prefilter.OneClassPrefilter`.
        loo_scores_: ``(E,)`` leave-one-out scores of the examples (:func:`loo_scores`).
        default_threshold_: the examples-only threshold.
        aligner_, sigma_: the aligner in use and its kernel width.
        dim_weights_: ``(D,)`` the kernel's dimension weights, or ``None``.
        cohort_windows_: ``[(session, start, length)]`` the corpus-wide cohort windows in reduced
            frames (empty without ``cohort``); ``cohort_frames_``, ``cohort_lengths_`` their padded
            frames. :meth:`cohort_of` gives the windows that normalise a session (with
            ``cohort_scope="session"``, its own).
        threshold_fit_: the :class:`ThresholdFit` of :meth:`fit_threshold` (or ``None``).

    Example (one session with a nod every 10 s; two of them are the examples)::

        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchgesture.io.bvh import write_bvh
        >>> d = Path(tempfile.mkdtemp()); g = torch.Generator().manual_seed(0)
        >>> t = torch.arange(900) / 30.0
        >>> nod = ((t % 10 > 2) & (t % 10 < 3)).float() * (2 * math.pi * (t % 10 - 2)).sin().abs() * 15
        >>> head = torch.stack([torch.zeros(900), nod + 0.2 * torch.randn(900, generator=g), torch.zeros(900)], 1)
        >>> _ = write_bvh(d / "s1.bvh", {"head": head}, 30.0)
        >>> r = GestureRetriever.default().fit(d, [Span(2, 3, "nod", "s1"), Span(12, 13, "nod", "s1")], "nod", "head")
        >>> [(round(s.start, 1), round(s.end, 1)) for s in r.retrieve()]
        [(2.0, 3.0), (12.0, 13.0), (21.9, 23.0)]
    """

    def __init__(self, reducer: TemporalReducer, segmenter: MultiScaleSegmenter, prefilter, aligner: nn.Module,
                 normalizer: ZNorm | None = None, threshold: float | None = None, contrast: bool = True,
                 contrast_labels: Sequence[str] | None = None, default_quantile: float = 0.1,
                 default_factor: float = 0.9, sigma_rule: str | None = None, sigma_factor: float = 1.0,
                 detrend_s: float | None = None, velocity: bool = False, features: str | Mapping[str, str] = "angles",
                 dim_weights: str | None = None, cohort: int = 0, cohort_weight: float = 0.5, cohort_seed: int = 0,
                 cohort_scope: str = "corpus", contrast_margin: float = 0.0):
        super().__init__()
        self.reducer = reducer
        self.segmenter = segmenter
        self.prefilter = prefilter
        self.aligner = aligner
        self.normalizer = normalizer if normalizer is not None else ZNorm()
        # a normaliser given already fitted is kept; otherwise every fit() refits it on its corpus
        self._fit_normalizer = self.normalizer.mean_.numel() == 0
        self.threshold = threshold
        self.contrast = contrast
        self.contrast_labels = None if contrast_labels is None else tuple(contrast_labels)
        if not (isinstance(contrast_margin, (int, float)) and math.isfinite(contrast_margin)):
            raise ValueError(f"contrast_margin must be a finite number, got {contrast_margin!r}")
        self.contrast_margin = float(contrast_margin)
        if not 0.0 <= default_quantile <= 1.0:
            raise ValueError(f"default_quantile must be in [0, 1], got {default_quantile}")
        if not default_factor > 0:
            raise ValueError(f"default_factor must be positive, got {default_factor}")
        self.default_quantile, self.default_factor = default_quantile, default_factor
        if sigma_rule is not None and sigma_rule not in SIGMA_RULES:
            raise ValueError(f"sigma_rule must be None or one of {', '.join(SIGMA_RULES)}, got {sigma_rule!r}")
        self.sigma_rule, self.sigma_factor = sigma_rule, sigma_factor
        if detrend_s is not None and not detrend_s > 0:
            raise ValueError(f"detrend_s must be a positive number of seconds or None, got {detrend_s}")
        self.detrend_s = detrend_s
        if not isinstance(velocity, bool):
            raise ValueError(f"velocity must be True or False, got {velocity!r}")
        self.velocity = velocity
        kinds = features.values() if isinstance(features, Mapping) else [features]
        if (any(k not in FEATURE_KINDS for k in kinds)
                or isinstance(features, Mapping) and not set(features) <= set(REGION_DIMS)):
            raise ValueError(f"features must be one of {', '.join(map(repr, FEATURE_KINDS))} or a mapping of "
                             f"regions ({', '.join(REGION_DIMS)}) to them, got {features!r}")
        self.features = dict(features) if isinstance(features, Mapping) else features
        if dim_weights not in DIM_WEIGHT_RULES:
            raise ValueError(f"dim_weights must be one of {', '.join(map(repr, DIM_WEIGHT_RULES))}, "
                             f"got {dim_weights!r}")
        self.dim_weights = dim_weights
        if isinstance(cohort, bool) or not isinstance(cohort, int) or cohort < 0:
            raise ValueError(f"cohort must be a number of windows >= 0, got {cohort!r}")
        if not (math.isfinite(cohort_weight) and cohort_weight >= 0):
            raise ValueError(f"cohort_weight must be a finite number >= 0, got {cohort_weight!r}")
        if cohort_scope not in COHORT_SCOPES:
            raise ValueError(f"cohort_scope must be one of {', '.join(map(repr, COHORT_SCOPES))}, got {cohort_scope!r}")
        self.cohort, self.cohort_weight, self.cohort_seed = cohort, float(cohort_weight), int(cohort_seed)
        self.cohort_scope = cohort_scope
        self.threshold_fit_: ThresholdFit | None = None
        self._streams: dict[str, tuple[torch.Tensor, float]] = {}
        self._reductions: dict[str, Reduction] = {}
        self._scores: dict[str, SessionScores] = {}
        self._session_cohorts: dict[str, tuple[list[tuple[str, int, int]], torch.Tensor, torch.Tensor]] = {}

    @classmethod
    def default(cls, sigma: float | str = DEFAULT_SIGMA_RULE, n_codes: int = 32, max_gap: int = 5, start_step: int = 5,
                n_scales: int = 30, nu: float = 0.05, target_accuracy: float = 0.85,
                warp_weight: float = DEFAULT_WARP_WEIGHT, **options) -> "GestureRetriever":
        """The paper's settings: 32 codewords, gaps of 5, starts every 5 frames, 31 lengths,
        85 % prefilter accuracy. ``sigma`` is a fixed kernel width on z-normalised angles (the
        paper's 0.1) or the name of an :func:`~torchgesture.dtak.adaptive_sigma` rule (default
        ``"median"``, which measured best, see ``docs/retrieval.md``). ``warp_weight`` weighs
        DTAK's warping steps (:data:`DEFAULT_WARP_WEIGHT` = 0: only matched frame pairs count;
        1: Zhou's DTAK, where warping is free). ``options`` go to the constructor.

        >>> GestureRetriever.default(sigma=0.1).aligner.sigma, GestureRetriever.default().sigma_rule
        (0.1, 'median')
        """
        from .dtak import MultiScaleDTAK
        from .prefilter import OneClassPrefilter

        if isinstance(sigma, str):
            # the aligner's width is a placeholder, replaced at fit() by the rule's value
            options.setdefault("sigma_rule", sigma)
            sigma = 1.0
        return cls(TemporalReducer(n_codes=n_codes, max_gap=max_gap),
                   MultiScaleSegmenter(start_step=start_step, n_scales=n_scales),
                   OneClassPrefilter(nu=nu, target_accuracy=target_accuracy),
                   MultiScaleDTAK(sigma=sigma, warp_weight=warp_weight), **options)

    @classmethod
    def paper(cls, **options) -> "GestureRetriever":
        """The paper taken literally: :meth:`default` with σ = 0.1 on z-normalised angles, Zhou's
        step weights (``warp_weight=1``, free warping) and no contrast. The defaults differ where
        a measurement on real and synthetic data said so (``docs/retrieval.md``); ``options``
        override either.

        >>> r = GestureRetriever.paper()
        >>> r.aligner.sigma, r.aligner.warp_weight, r.contrast
        (0.1, 1.0, False)
        """
        options = {"sigma": 0.1, "warp_weight": 1.0, "contrast": False, **options}
        return cls.default(**options)

    # ------------------------------------------------------------------ data

    def feature_names(self) -> list[str]:
        """Names of the frame dimensions the fitted retriever compares (the prefilter's and the
        dimension weights' order): the region's channels (:data:`~torchgesture.features.KINEMATIC_CHANNELS`
        with ``features="kinematic"``), then ``d_<channel>`` for their velocities when ``velocity`` is set.

        >>> from torchgesture.datasets.synthetic import make_corpus
        >>> corpus = getfixture("tmp_path") / "c"
        >>> _ = make_corpus(corpus, minutes=2, seed=0)
        >>> r = GestureRetriever.default(velocity=True).fit(corpus, corpus / "examples.csv", "shake", "head")
        >>> r.feature_names()
        ['yaw', 'pitch', 'roll', 'd_yaw', 'd_pitch', 'd_roll']
        """
        self._check_fitted()
        if self.features_ == "kinematic":
            names = list(KINEMATIC_CHANNELS[self.region_])
        else:
            names = list(HEAD_CHANNELS if self.region_ == "head" else HANDS_CHANNELS)
        return names + [f"d_{n}" for n in names] if self.velocity else names

    def _features(self, session: Session) -> torch.Tensor:
        """The region's ``(T, D)`` angles (or their kinematic features), minus their moving average
        when ``detrend_s`` is set, with their velocities appended (``(T, 2D)``) when ``velocity`` is."""
        x = session.region(self.region_)
        if self.features_ == "kinematic":
            x = kinematic_features(x.to(torch.float64), self.region_)
        x = x.to(torch.float32)
        if self.detrend_s is not None:
            x = _detrend(x, max(1, round(self.detrend_s * session.fps)))
        return torch.cat([x, _velocity(x, session.fps)], 1) if self.velocity else x

    def _n_features(self, region: str) -> int:
        """How many dimensions :meth:`_features` gives for ``region``."""
        n = len(KINEMATIC_CHANNELS[region]) if self.features_ == "kinematic" else REGION_DIMS[region]
        return 2 * n if self.velocity else n

    def _region(self, name: str) -> tuple[torch.Tensor, float]:
        """The session's z-normalised region ``(T, D)`` and fps (cached)."""
        if name not in self._streams:
            self._cache_region(name, self._read(name))
        return self._streams[name]

    def _cache_region(self, name: str, session: Session) -> None:
        self._streams[name] = (self.normalizer.transform(self._features(session)), session.fps)

    def has_region(self, name: str) -> bool:
        """Whether session ``name`` has the fitted region; a session that has it is read once
        here and its stream cached for the scoring."""
        self._check_fitted()
        if name in self._streams:
            return True
        session = self._read(name)
        if self.region_ not in session.regions:
            return False
        self._cache_region(name, session)
        return True

    def _read(self, name: str) -> Session:
        from .io import read_motion

        if name not in self.corpus_:
            raise KeyError(f"no session {name!r} in corpus {self.corpus_.root} (sessions: "
                           f"{', '.join(self.corpus_.names[:10])}{', ...' if len(self.corpus_) > 10 else ''})")
        # read the motion only: the corpus's annotation tiers are not needed here
        session = read_motion(self.corpus_.path(name), profile=self.corpus_.profile)
        session.name = name
        return session

    def reduction(self, name: str) -> Reduction:
        """The session's temporal reduction (cached)."""
        if name not in self._reductions:
            self._reductions[name] = self.reducer(self._region(name)[0])
        return self._reductions[name]

    # ------------------------------------------------------------------ fit

    def fit(self, corpus: Corpus | str | os.PathLike, examples: Sequence[Span] | str | os.PathLike, label: str,
            region: str, progress: bool = False) -> "GestureRetriever":
        """Prepare the search for ``label``: normaliser, reductions of the example sessions,
        example sequences, prefilter, contrast sets and the examples-only threshold. An aligner
        that learns (one with ``fit_retriever``, e.g. :class:`~torchgesture.models.encoder.LearnedAligner`)
        is trained last, on the parts fitted so far, and replaced by what it returns.

        Args:
            corpus: the corpus (or its directory).
            examples: example spans (or a CSV ``session,start,end,label``, seconds), of the target
                and possibly of other gestures (the contrast set).
            label: the target gesture.
            region: ``"head"`` or ``"hands"``.
            progress: show a progress bar while normalising.

        Raises:
            ValueError / FormatError: an unknown region, no example of the label, an example session missing from the corpus or lacking the region, an
                example outside its session or too short to keep a reduced frame.
        """
        from tqdm import tqdm

        from .io.annotations import check_spans

        if region not in REGION_DIMS:
            raise ValueError(f"unknown region {region!r}; expected one of {', '.join(sorted(REGION_DIMS))}")
        self.corpus_ = corpus if isinstance(corpus, Corpus) else Corpus(corpus)
        spans, where = _read_spans(examples, "examples")
        self.label_, self.region_ = label, region
        self.features_ = self.features.get(region, "angles") if isinstance(self.features, dict) else self.features
        self._streams.clear(), self._reductions.clear(), self._scores.clear()
        self.threshold_fit_ = None
        target = [s for s in spans if s.label == label]
        if not target:
            present = sorted({s.label for s in spans})
            raise FormatError(where, f"no examples labelled {label!r} (labels present: {', '.join(present) or 'none'})")
        if self.contrast_labels is None:
            others = sorted({s.label for s in spans} - {label})
            self.contrast_labels_ = tuple(o for o in others if GESTURE_REGION.get(o, region) == region)
        else:
            self.contrast_labels_ = tuple(c for c in self.contrast_labels if c != label)
        used = [s for s in spans if s.label == label or s.label in self.contrast_labels_]
        missing = sorted({s.session for s in used} - set(self.corpus_.names))
        if missing:
            listed = ", ".join(self.corpus_.names[:10]) + (", ..." if len(self.corpus_) > 10 else "")
            raise FormatError(where, f"example session(s) {', '.join(missing)} not in corpus {self.corpus_.root} "
                              f"(sessions: {listed})")

        if self._fit_normalizer:
            data = []
            for name in tqdm(self.corpus_.names, desc="normalising", unit="session", disable=not progress):
                session = self._read(name)
                if region in session.regions:
                    data.append(self._features(session))
            if not data:
                raise FormatError(self.corpus_.root, f"no session has a {region!r} region")
            self.normalizer.fit(data)
        elif self.normalizer.mean_.numel() != self._n_features(region):
            raise ValueError(f"the given normalizer has {self.normalizer.mean_.numel()} dimensions; the {region!r} "
                             f"region's features have {self._n_features(region)}")

        def extract(group: list[Span]) -> list[torch.Tensor]:
            out = []
            for s in group:
                x, fps = self._region(s.session)
                check_spans([s], x.shape[0] / fps, f"{where} (session {s.session})", tolerance=0.5 / fps)
                red = self.reduction(s.session)
                a = min(max(round(s.start * fps), 0), x.shape[0])
                b = min(max(round(s.end * fps), 0), x.shape[0])
                lo, hi = reduce_span(red, a, b)
                if hi - lo < 1:
                    raise FormatError(where, f"example {s.label!r} {s.start:.3f}-{s.end:.3f} s of {s.session} keeps no "
                                      "frame after the temporal reduction (too short)")
                out.append(red.frames[lo:hi])
            return out

        self.examples_ = target
        ex = extract(target)
        self.example_frames_, self.example_lengths_ = _pad(ex)
        self.contrast_frames_ = {}
        for c in self.contrast_labels_:
            group = [s for s in spans if s.label == c]
            if group:
                self.contrast_frames_[c] = _pad(extract(group))
        self.contrast_labels_ = tuple(self.contrast_frames_)

        from sklearn.base import clone

        from .prefilter import Prefilter, segment_std

        stds = torch.stack([segment_std(e, torch.tensor([0]), torch.tensor([len(e)]))[0, 0] for e in ex])
        self.prefilter_ = clone(self.prefilter).fit(stds.double().numpy())
        self._prefilter_module = (Prefilter.from_estimator(self.prefilter_)
                                  if getattr(self.prefilter_, "kernel", "linear") == "linear" else None)
        fitted_here = self.sigma_rule is not None or self.dim_weights is not None  # the part given stays untouched
        self.aligner_ = copy.deepcopy(self.aligner) if fitted_here else self.aligner
        self.dim_weights_ = None
        kernel_frames = self.example_frames_
        if self.dim_weights is not None:
            from .dtak import consistency_weights

            if not hasattr(self.aligner_, "weights"):
                raise ValueError(f"dim_weights={self.dim_weights!r} needs an aligner with per-dimension kernel weights "
                                 f"(MultiScaleDTAK, LearnedAligner), got {type(self.aligner_).__name__}")
            try:
                self.dim_weights_ = consistency_weights(self.example_frames_, self.example_lengths_)
            except ValueError as err:
                raise FormatError(where, f"cannot derive dimension weights from the {label!r} examples ({region}): "
                                  f"{err}") from None
            self.aligner_.weights = self.dim_weights_
            kernel_frames = self.example_frames_.double() * self.dim_weights_.sqrt()  # the frames the kernel sees
        if self.sigma_rule is not None:
            try:
                self.aligner_.sigma = self._rule_sigma(kernel_frames)
            except ValueError as err:
                raise FormatError(where, f"cannot derive sigma from the {label!r} examples ({region}): {err}") from None
        learn = getattr(self.aligner_, "fit_retriever", None)
        if learn is not None:  # a learned aligner (models.encoder.LearnedAligner) trains on the parts fitted so far
            self.aligner_ = learn(self, progress=progress)
        self.sigma_ = float(self.aligner_.sigma)
        self._draw_cohort(used)
        if len(ex) > 1:
            self.loo_scores_ = loo_scores(self.example_frames_, self.example_lengths_, self.aligner_).double()
            if self.cohort:  # an example's score as a found segment's: minus its session's cohort term
                sessions = [s.session for s in target]
                for name in dict.fromkeys(sessions):
                    rows = torch.tensor([i for i, n in enumerate(sessions) if n == name])
                    _, frames, lengths = self._cohort(name)
                    to_cohort = pairwise_dtak(self.aligner_, self.example_frames_[rows], frames,
                                              self.example_lengths_[rows], lengths).double()
                    self.loo_scores_[rows] -= self.cohort_weight * to_cohort.mean(1)
            self.default_threshold_ = examples_threshold(self.loo_scores_, self.default_quantile, self.default_factor)
        else:  # one example has no leave-one-out score, so no examples-only threshold: tune or give one
            self.loo_scores_ = torch.zeros(0, dtype=torch.float64)
            self.default_threshold_ = math.nan
        return self

    def _draw_cohort(self, examples: Sequence[Span]) -> None:
        """Set ``cohort_windows_``, ``cohort_frames_`` and ``cohort_lengths_``: ``cohort`` random
        windows of the reduced streams of every session with the region, away from ``examples``
        (kept for the per-session draws of ``cohort_scope="session"``, :meth:`cohort_of`)."""
        self.cohort_windows_ = []
        self.cohort_frames_ = self.cohort_lengths_ = None
        self._cohort_examples = list(examples)
        self._session_cohorts.clear()
        if not self.cohort:
            return
        names = [n for n in self.corpus_.names if self.has_region(n)]
        try:
            self.cohort_windows_, self.cohort_frames_, self.cohort_lengths_ = self._draw_windows(names)
        except ValueError as err:
            raise FormatError(self.corpus_.root, f"cannot draw {self.cohort} cohort windows: {err}") from None

    def _draw_windows(self, names: list[str]) -> tuple[list[tuple[str, int, int]], torch.Tensor, torch.Tensor]:
        """``cohort`` seeded windows of the reduced streams of ``names`` away from the examples
        (:func:`cohort_windows`, which raises ``ValueError`` without room), and their padded frames."""
        drawn = cohort_windows([len(self.reduction(n)) for n in names], self.example_lengths_.tolist(),
                               self.cohort, self.cohort_seed, [self._example_ranges(n) for n in names])
        windows = [(names[k], start, length) for k, start, length in drawn]
        return (windows, *_pad([self.reduction(n).frames[start:start + length] for n, start, length in windows]))

    def _example_ranges(self, name: str) -> list[tuple[int, int]]:
        """The ``[lo, hi)`` reduced-frame ranges of session ``name`` that cohort windows avoid."""
        red, fps = self.reduction(name), self._region(name)[1]
        return [reduce_span(red, round(s.start * fps), round(s.end * fps))
                for s in self._cohort_examples if s.session == name]

    def cohort_of(self, name: str) -> list[tuple[str, int, int]]:
        """The cohort windows ``[(session, start, length)]`` (reduced frames) that normalise
        session ``name``'s scores (empty without ``cohort``): ``cohort_windows_``, or with
        ``cohort_scope="session"`` ``cohort`` windows of the session's own stream away from the
        examples in it (seeded by ``cohort_seed``, drawn when first asked for), and
        ``cohort_windows_`` where the stream has no room for them."""
        self._check_fitted()
        if not self.cohort:
            return []
        return self._cohort(name)[0]

    def _cohort(self, name: str) -> tuple[list[tuple[str, int, int]], torch.Tensor, torch.Tensor]:
        """:meth:`cohort_of` ``(name)`` with its padded frames and lengths."""
        if self.cohort_scope == "corpus":
            return self.cohort_windows_, self.cohort_frames_, self.cohort_lengths_
        cached = self._session_cohorts.get(name)
        if cached is None:
            try:
                cached = self._draw_windows([name])
            except ValueError:  # no room away from the examples (a session of nothing else): the corpus-wide set
                cached = self.cohort_windows_, self.cohort_frames_, self.cohort_lengths_
            self._session_cohorts[name] = cached
        return cached

    def _rule_sigma(self, frames: torch.Tensor) -> float:
        """``sigma_rule``'s kernel width (times ``sigma_factor``) on padded example ``frames``
        ``(E, L, D)`` of the fitted examples' lengths."""
        from .dtak import adaptive_sigma

        return adaptive_sigma(frames, self.example_lengths_, rule=self.sigma_rule, factor=self.sigma_factor)

    def _check_fitted(self) -> None:
        if not hasattr(self, "label_"):
            raise RuntimeError("GestureRetriever is not fitted; call fit(corpus, examples, label, region) first")

    # ------------------------------------------------------------------ scoring

    def _passed(self, stream: torch.Tensor, seg: Segmentation) -> torch.Tensor:
        from .prefilter import segment_std

        with torch_threads(1):  # (S, L)-sized ops: one thread is faster
            if self._prefilter_module is not None:
                ok = self._prefilter_module(stream, seg.starts, seg.lengths)
            else:
                stds = segment_std(stream, seg.starts, seg.lengths)
                flat = stds.reshape(-1, stds.shape[-1])
                finite = torch.isfinite(flat).all(1)
                ok = torch.zeros(flat.shape[0], dtype=torch.bool)
                if finite.any():
                    ok[finite] = torch.from_numpy(self.prefilter_.predict(flat[finite].double().numpy()) == 1)
                ok = ok.reshape(stds.shape[:2])
            return ok & seg.mask

    def _aggregate_dtak(self, stream: torch.Tensor, starts: torch.Tensor, lengths: torch.Tensor,
                        sets: Sequence[tuple[torch.Tensor, torch.Tensor, bool]]) -> list[torch.Tensor]:
        """One DTAK call against the frames of every reference set ``(frames (E, Ly, D), lengths
        (E,), mean)``, then each set's ``(S, L)`` median (or ``mean``) over its own columns."""
        frames, frame_lengths = _pad([f[:n] for padded, ns, _ in sets for f, n in zip(padded, ns.tolist())])
        tau = self.aligner_(stream, starts, lengths, frames, frame_lengths)  # on the user's threads
        with torch_threads(1):
            parts = tau.double().split([len(n) for _, n, _ in sets], -1)
            return [part.mean(-1) if mean else _median(part, -1) for part, (_, _, mean) in zip(parts, sets)]

    def prefiltered(self, name: str) -> tuple[Reduction, Segmentation, torch.Tensor]:
        """The session's reduction, its candidate segments and the ``(S, L)`` bool mask of those the
        prefilter passes: the first steps of :meth:`score_session`, without DTAK."""
        self._check_fitted()
        red = self.reduction(name)
        with torch_threads(1):
            seg = self.segmenter(len(red), self.example_lengths_)
        return red, seg, self._passed(red.frames.double(), seg)

    def score_session(self, name: str, contrast: bool | None = None) -> SessionScores:
        """Reduce, segment, prefilter and score one session (cached per session).

        DTAK runs once over every start point with at least one segment the prefilter passes
        (all lengths at once, :func:`~torchgesture.dtak.multiscale_dtak`), against the examples,
        the cohort windows and the contrast gestures' examples in one call; the rest is masked.
        The contrast gestures are scored too when ``contrast`` (default: the ``contrast``
        setting) is on, and added to the cached scores when a later call asks for them. With a
        ``cohort``, ``cohort_weight`` × the mean DTAK against the cohort windows is subtracted from
        every score (:class:`SessionScores`' ``cohort_offset``).
        """
        self._check_fitted()
        contrast = self.contrast if contrast is None else contrast
        result = self._scores.get(name)
        wanted = [c for c in self.contrast_frames_ if contrast and (result is None or c not in result.contrast)]
        sets = [(*self.contrast_frames_[c], False) for c in wanted]
        scores = []
        if result is None:
            red, seg, passed = self.prefiltered(name)
            cohort = [(*self._cohort(name)[1:], True)] if self.cohort else []
            score, *scores = self._score_rows(red, seg, passed, [(self.example_frames_, self.example_lengths_, False),
                                                                 *cohort, *sets])
            offset = self.cohort_weight * scores.pop(0) if self.cohort else None
            result = SessionScores(name, self.label_, self._region(name)[1], red, seg, passed,
                                   score if offset is None else score - offset, cohort_offset=offset)
            self._scores[name] = result
        elif sets:
            scores = self._score_rows(result.reduction, result.segmentation, result.passed, sets)
        for c, other in zip(wanted, scores):
            result.contrast[c] = other if result.cohort_offset is None else other - result.cohort_offset
        result.contrast_margin = self.contrast_margin  # a setting, not a score: follows the retriever
        return result

    def _score_rows(self, red: Reduction, seg: Segmentation, passed: torch.Tensor,
                    sets: Sequence[tuple[torch.Tensor, torch.Tensor, bool]]) -> list[torch.Tensor]:
        """For each reference set ``(frames (E, Ly, D), lengths (E,), mean)``, the ``(S, L)`` median
        (or ``mean``) DTAK against its frames where ``passed``, NaN elsewhere.

        The sets share one DTAK call, so the stream is read once (and encoded once by a learned
        aligner); its ``(S, L, ΣE)`` output holds every set's columns at once.
        """
        with torch_threads(1):  # small ops here; the DTAK kernels in _aggregate_dtak use the user's threads
            scores = [torch.full(passed.shape, torch.nan, dtype=torch.float64) for _ in sets]
            rows = passed.any(1).nonzero().flatten()
            if not len(rows):
                return scores
            stream = red.frames.double()
            # every start is scored for every length; a DTAK row depends only on the rows before
            # it, so padding the end changes nothing for the segments that fit (the rest is masked)
            stream = torch.cat([stream, stream[-1:].expand(int(seg.lengths[-1]), -1)])
        aggregated = self._aggregate_dtak(stream, seg.starts[rows], seg.lengths, sets)
        with torch_threads(1):
            for score, agg in zip(scores, aggregated):
                score[rows] = torch.where(passed[rows], agg, torch.nan)
        return scores

    def candidates(self, name: str, contrast: bool | None = None) -> list[Span]:
        """The suppressed, scored candidates of one session before the threshold."""
        contrast = self.contrast if contrast is None else contrast
        return candidate_spans(self.score_session(name, contrast), contrast)

    # ------------------------------------------------------------------ decision

    @property
    def decision_threshold(self) -> float:
        """The threshold in use: ``threshold`` if given, else the cross-validated one, else the
        examples-only default."""
        self._check_fitted()
        if self.threshold is not None:
            return float(self.threshold)
        if self.threshold_fit_ is not None:
            return self.threshold_fit_.threshold
        if math.isnan(self.default_threshold_):
            raise FormatError("examples", f"one example of {self.label_!r} has no leave-one-out score, so no "
                              "examples-only threshold; call fit_threshold (--tune) or pass threshold=")
        return self.default_threshold_

    @property
    def threshold_source(self) -> str:
        """How :attr:`decision_threshold` was chosen, in words."""
        if self.threshold is not None:
            return "given"
        if self.threshold_fit_ is not None:
            return self.threshold_fit_.describe()
        return (f"examples only: {self.default_factor:g} x the {self.default_quantile:g} quantile of "
                f"{len(self.examples_)} leave-one-out scores")

    def fit_threshold(self, truth: Sequence[Span] | str | os.PathLike, sessions: Iterable[str] | None = None,
                      n_folds: int = 3, rule: str = "overlap", contrast: bool | None = None) -> ThresholdFit:
        """Cross-validate the threshold on annotated sessions (:func:`fit_threshold`); sets
        ``threshold_fit_``.

        Args:
            truth: the annotations (spans or a CSV); only the target label counts.
            sessions: the fully annotated sessions; default: the sessions named in ``truth``.
            n_folds, rule: see :func:`fit_threshold`.
            contrast: override the retriever's ``contrast`` setting.
        """
        self._check_fitted()
        spans, names = self._tune_spans(truth, sessions)
        return self._fit_threshold_on(spans, {n: self.candidates(n, contrast) for n in names},
                                      {n: self.score_session(n).duration for n in names}, n_folds, rule)

    def _tune_spans(self, truth, sessions: Iterable[str] | None) -> tuple[list[Span], list[str]]:
        """The annotations (spans or a CSV) and the sorted annotated sessions, checked against the corpus."""
        spans, where = _read_spans(truth, "annotations")
        names = sorted({s.session for s in spans} if sessions is None else set(sessions))
        missing = [n for n in names if n not in self.corpus_]
        if missing:
            raise FormatError(where, f"annotated session(s) {', '.join(missing)} not in corpus {self.corpus_.root}")
        if not names:
            raise FormatError(where, "no annotated sessions")
        return spans, names

    def _fit_threshold_on(self, spans: Sequence[Span], candidates: Mapping[str, Sequence[Span]],
                          durations: Mapping[str, float], n_folds: int, rule: str) -> ThresholdFit:
        """Set ``threshold_fit_`` from each annotated session's candidates and duration (in session order)."""
        cands = [c for n in durations for c in candidates[n]]
        target = [s for s in spans if s.label == self.label_ and s.session in durations]
        self.threshold_fit_ = fit_threshold(cands, target, durations, n_folds, rule)
        return self.threshold_fit_

    def retrieve(self, sessions: Iterable[str] | None = None, threshold: float | None = None,
                 contrast: bool | None = None, progress: bool = False) -> list[Span]:
        """Detections of the target gesture in ``sessions`` (default: every session).

        Args:
            sessions: session names to search.
            threshold: override :attr:`decision_threshold`.
            contrast: override the ``contrast`` setting.
            progress: a progress bar over sessions.

        Returns:
            spans (seconds, original stream) sorted by session and start, ``score`` = median DTAK.
        """
        from tqdm import tqdm

        self._check_fitted()
        names = self.corpus_.names if sessions is None else list(sessions)
        t = self.decision_threshold if threshold is None else threshold
        out = []
        for name in tqdm(names, desc=f"retrieving {self.label_}", unit="session", disable=not progress):
            out += apply_threshold(self.candidates(name, contrast), t)
        return out

    def search(self, corpus: Corpus | str | os.PathLike, sessions: Iterable[str] | None = None,
               threshold: float | None = None, contrast: bool | None = None, progress: bool = False) -> list[Span]:
        """Run this fitted detector over the sessions of another corpus, e.g. synthesized motion.

        The same examples, normalisation, prefilter, σ, cohort and :attr:`decision_threshold` as
        :meth:`retrieve` (with ``cohort_scope="session"``, each session's cohort is drawn from its
        own stream); the fitted corpus and its caches are left as they are.

        Args:
            corpus: a :class:`~torchgesture.io.Corpus` or its directory.
            sessions, threshold, contrast, progress: as :meth:`retrieve`.

        Returns:
            spans (seconds, original stream) sorted by session and start, ``score`` = median DTAK.
        """
        self._check_fitted()
        other = self.without_caches()
        other.corpus_ = corpus if isinstance(corpus, Corpus) else Corpus(corpus)
        other._cohort_examples = []  # the examples are the fitted corpus's, not in this one
        return other.retrieve(sessions, threshold, contrast, progress)

    def without_caches(self) -> "GestureRetriever":
        """A shallow copy sharing the fitted state but not the per-session caches (streams,
        reductions, scores), e.g. to search another corpus or to ship the retriever to other
        processes; every session it scores is recomputed (the reduction has no randomness)."""
        other = copy.copy(self)
        other._streams, other._reductions, other._scores, other._session_cohorts = {}, {}, {}, {}
        return other

    def forget(self, name: str) -> None:
        """Drop one session's cached stream, reduction and scores (a later call recomputes them),
        e.g. to keep memory at one session's worth while scoring a long list."""
        for cache in (self._streams, self._reductions, self._scores, self._session_cohorts):
            cache.pop(name, None)

    def forward(self, name: str) -> list[Span]:
        """Detections in one session at :attr:`decision_threshold`."""
        return self.retrieve([name])

    def kept_fraction(self, sessions: Iterable[str] | None = None) -> float:
        """Fraction of frames the temporal reduction kept, over ``sessions`` (default: those scored)."""
        names = list(self._scores) if sessions is None else list(sessions)
        red = [self.reduction(n) for n in names]
        return sum(len(r) for r in red) / max(1, sum(r.n_frames for r in red))
