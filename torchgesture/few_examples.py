"""Few-example study: retrieval precision, recall and F against the number of examples.

Beyond the paper (which always uses all its examples): for each size ``n`` (1, 2, 4, 8, ... and
the full set) :func:`few_example_study` draws random subsets of ``n`` of a gesture's examples,
fits a :class:`~torchgesture.retrieval.GestureRetriever` on each, thresholds it (3-fold CV on the
tune sessions when given, else the examples-only rule) and scores its detections on the search
sessions with the paper's overlap rule (:func:`~torchgesture.evaluate.precision_recall_f`).
:class:`FewExampleStudy` holds one row per (gesture, n, draw) and writes the CSV, a markdown
table and the figure (:func:`plot_few_examples`). ``docs/analysis.md`` has the protocol and the
results; ``torchgesture few-examples`` is the command line.

What does not depend on the examples is computed once per study: the corpus-wide z-normalisation
(the first retriever of a region fits it, the others get it fitted) and each session's temporal
reduction (the reducer is wrapped in a cache keyed by the content of the stream it reduces).
"""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import itertools
import math
import os
import time
import zlib
from typing import Callable, Iterable, Sequence

import numpy as np
import torch
from torch import nn

from .io.session import Corpus
from .io.spans import Span
from .retrieval import GestureRetriever

__all__ = ["FewExampleRow", "FewExampleStudy", "example_sizes", "draw_subsets", "few_example_study",
           "plot_few_examples"]

#: Metrics of a row, in plotting order.
METRICS = ("precision", "recall", "f")
_HEADER = ("gesture", "region", "n", "draw", "precision", "recall", "f", "threshold", "detections", "truth",
           "tune_f", "examples")


def example_sizes(total: int, sizes: Iterable[int] | None = None) -> list[int]:
    """The subset sizes of the study: the powers of two below ``total``, then ``total``; or
    ``sizes`` checked (integers in ``[1, total]``), sorted, without repeats.

    >>> example_sizes(8), example_sizes(6), example_sizes(1), example_sizes(6, [4, 1, 4])
    ([1, 2, 4, 8], [1, 2, 4, 6], [1], [1, 4])
    """
    if total < 1:
        raise ValueError(f"need at least one example, got {total}")
    if sizes is None:
        return [2 ** k for k in range(int(math.log2(total)) + 1) if 2 ** k < total] + [total]
    out = sorted({int(n) for n in sizes})
    if not out or any(int(n) != n for n in sizes):
        raise ValueError(f"sizes must be a non-empty list of integers, got {list(sizes)!r}")
    bad = [n for n in out if not 1 <= n <= total]
    if bad:
        raise ValueError(f"sizes {', '.join(map(str, bad))} outside 1..{total} (the number of examples available)")
    return out


def draw_subsets(total: int, n: int, draws: int, rng: np.random.Generator) -> list[tuple[int, ...]]:
    """``min(draws, C(total, n))`` distinct random subsets of ``range(total)`` of size ``n``
    (sorted index tuples; every subset when there are no more than ``draws``, e.g. one for ``n ==
    total``).

    >>> draw_subsets(4, 4, 3, np.random.default_rng(0)), len(draw_subsets(4, 2, 3, np.random.default_rng(0)))
    ([(0, 1, 2, 3)], 3)
    """
    if not 1 <= n <= total or draws < 1:
        raise ValueError(f"need 1 <= n <= total and draws >= 1, got n={n}, total={total}, draws={draws}")
    if math.comb(total, n) <= draws:
        return list(itertools.combinations(range(total), n))
    seen: list[tuple[int, ...]] = []
    while len(seen) < draws:
        s = tuple(sorted(rng.choice(total, n, replace=False).tolist()))
        if s not in seen:
            seen.append(s)
    return seen


@dataclasses.dataclass(frozen=True)
class FewExampleRow:
    """One retrieval run: ``n`` examples of ``gesture`` (draw ``draw``), scored on the search sessions.

    ``examples`` are the indices of the examples used (into the gesture's examples in file order);
    ``tune_f`` is the pooled out-of-fold F of the threshold CV on the tune sessions (NaN without
    tune sessions); ``truth`` is the number of truth spans in the search sessions.
    """

    gesture: str
    region: str
    n: int
    draw: int
    precision: float
    recall: float
    f: float
    threshold: float
    detections: int
    truth: int
    tune_f: float
    examples: tuple[int, ...]


def _fmt(v) -> str:
    if isinstance(v, tuple):
        return " ".join(map(str, v))
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return str(v)


@dataclasses.dataclass
class FewExampleStudy:
    """The rows of a few-example study and how it was run.

    Attributes:
        rows: one :class:`FewExampleRow` per (gesture, n, draw).
        draws: the draws asked for per size (fewer where there are fewer distinct subsets).
        seed: the seed of the draws.
        threshold: ``"cv"`` (3-fold CV on the tune sessions) or ``"examples"`` (examples only).
        search: the sessions scored.
        seconds: wall time of the study.
    """

    rows: list[FewExampleRow]
    draws: int
    seed: int
    threshold: str
    search: tuple[str, ...]
    seconds: float = 0.0

    @property
    def gestures(self) -> list[str]:
        """The gestures, in the order they were studied."""
        return list(dict.fromkeys(r.gesture for r in self.rows))

    def sizes(self, gesture: str) -> list[int]:
        return sorted({r.n for r in self.rows if r.gesture == gesture})

    def summary(self, gesture: str, metric: str = "f") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(sizes, mean, min, max)`` of ``metric`` (``precision``, ``recall``, ``f`` or ``tune_f``)
        over the draws of each size, ``(K,)`` each."""
        if metric not in METRICS + ("tune_f",):
            raise ValueError(f"metric must be one of {', '.join(METRICS)}, tune_f; got {metric!r}")
        ns = self.sizes(gesture)
        vals = [np.array([getattr(r, metric) for r in self.rows if r.gesture == gesture and r.n == n]) for n in ns]
        return (np.array(ns), np.array([v.mean() for v in vals]), np.array([v.min() for v in vals]),
                np.array([v.max() for v in vals]))

    @classmethod
    def concat(cls, studies: Sequence["FewExampleStudy"]) -> "FewExampleStudy":
        """One study of the rows of several (e.g. the head and the hand gestures of a corpus)."""
        if not studies:
            raise ValueError("nothing to concatenate")
        first = studies[0]
        return cls([r for s in studies for r in s.rows], first.draws, first.seed, first.threshold,
                   tuple(dict.fromkeys(n for s in studies for n in s.search)), sum(s.seconds for s in studies))

    def to_csv(self, path: str | os.PathLike | None = None) -> str:
        """The rows as CSV (``examples`` space-separated, NaN empty); written atomically to ``path``."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(_HEADER)
        w.writerows([_fmt(getattr(r, k)) for k in _HEADER] for r in self.rows)
        text = buf.getvalue()
        if path is not None:
            from .io._atomic import atomic_path

            with atomic_path(path) as tmp:
                tmp.write_text(text, encoding="utf-8")
        return text

    @classmethod
    def from_csv(cls, path: str | os.PathLike, draws: int | None = None, seed: int = 0) -> "FewExampleStudy":
        """The rows a :meth:`to_csv` wrote, e.g. to plot them again (``draws`` default: the most
        draws of any size; ``search`` is not stored and comes back empty)."""
        from .errors import FormatError

        with open(path, newline="", encoding="utf-8") as f:
            table = list(csv.DictReader(f))
        if not table or set(_HEADER) - set(table[0]):
            raise FormatError(path, f"expected a few-example study CSV with columns {', '.join(_HEADER)}")
        rows = []
        for line, t in enumerate(table, start=2):
            try:
                rows.append(FewExampleRow(
                    t["gesture"], t["region"], int(t["n"]), int(t["draw"]),
                    *(float(t[k]) for k in ("precision", "recall", "f", "threshold")), int(t["detections"]),
                    int(t["truth"]), float(t["tune_f"] or "nan"), tuple(int(i) for i in t["examples"].split())))
            except ValueError as err:
                raise FormatError(path, f"bad value: {err}", line=line) from None
        threshold = "examples" if all(math.isnan(r.tune_f) for r in rows) else "cv"
        most = max(r.draw for r in rows) + 1
        return cls(rows, draws or most, seed, threshold, ())

    def to_markdown(self, wide: bool = False, metric: str = "f") -> str:
        """Mean (min–max) over the draws: one row per (gesture, n) with P, R, F and the tune F, or
        with ``wide`` one row per gesture and one column of ``metric`` per size."""
        def cell(mean, lo, hi) -> str:
            return f"{mean:.2f}" if lo == hi else f"{mean:.2f} ({lo:.2f}–{hi:.2f})"

        if wide:
            ns = sorted({r.n for r in self.rows})
            search = metric != "tune_f"   # the truth column counts the search sessions' spans
            lines = ["| gesture | " + ("truth | " if search else "") + " | ".join(f"n = {n}" for n in ns) + " |",
                     "|---|" + ("---:|" if search else "") + "---:|" * len(ns)]
            for g in self.gestures:
                sizes, mean, lo, hi = self.summary(g, metric)
                by = {int(n): cell(m, a, b) for n, m, a, b in zip(sizes, mean, lo, hi)}
                truth = f"{next(r.truth for r in self.rows if r.gesture == g)} | " if search else ""
                lines.append(f"| {g} | {truth}" + " | ".join(by.get(n, "") for n in ns) + " |")
            return "\n".join(lines)
        lines = ["| gesture | n | draws | precision | recall | F | tune F |", "|---|---:|---:|---:|---:|---:|---:|"]
        for g in self.gestures:
            stats = {m: self.summary(g, m) for m in METRICS}
            for k, n in enumerate(stats["f"][0]):
                rows = [r for r in self.rows if r.gesture == g and r.n == n]
                tune = np.array([r.tune_f for r in rows])
                tune_cell = "" if np.isnan(tune).all() else f"{np.nanmean(tune):.2f}"
                cells = [cell(stats[m][1][k], stats[m][2][k], stats[m][3][k]) for m in METRICS]
                lines.append(f"| {g} | {n} | {len(rows)} | " + " | ".join(cells) + f" | {tune_cell} |")
        return "\n".join(lines)


def plot_few_examples(study: FewExampleStudy, path: str | os.PathLike | None = None,
                      metrics: Sequence[str] | None = None, columns: int = 3, dpi: int = 80, title: str | None = None):
    """Precision, recall and F against the number of examples, one panel per gesture.

    Lines are the means over the draws, bands their min–max range; the x axis is log2 with a
    tick at every size. Uses the Agg canvas directly (no pyplot state, no display needed).

    Args:
        study: the :class:`FewExampleStudy`.
        path: write the figure as PNG there (atomically).
        metrics: which of ``precision``, ``recall``, ``f`` (search sessions) and ``tune_f``
            (out-of-fold F of the threshold CV, dashed, no band) to draw; default all four, without
            ``tune_f`` when the study had no tune sessions.
        columns: panels per row.

    Returns:
        The :class:`matplotlib.figure.Figure`.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    gestures = study.gestures
    if not gestures:
        raise ValueError("the study has no rows to plot")
    if metrics is None:
        metrics = METRICS + (("tune_f",) if study.threshold == "cv" else ())
    cols = min(columns, len(gestures))
    rows = math.ceil(len(gestures) / cols)
    fig = Figure(figsize=(3.4 * cols, 2.6 * rows + 0.4), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False, sharey=True)
    colours = {"precision": "tab:blue", "recall": "tab:orange", "f": "tab:green", "tune_f": "0.35"}
    names = {"precision": "precision", "recall": "recall", "f": "F", "tune_f": "F, tune CV"}
    for ax, g in zip(axes.flat, gestures):
        for m in metrics:
            ns, mean, lo, hi = study.summary(g, m)
            if m == "tune_f":
                ax.plot(ns, mean, "s--", color=colours[m], label=names[m], markersize=3, linewidth=1.2)
                continue
            ax.fill_between(ns, lo, hi, color=colours[m], alpha=0.18, linewidth=0)
            ax.plot(ns, mean, "o-", color=colours[m], label=names[m], markersize=3.5, linewidth=1.5)
        ns = study.sizes(g)
        ax.set_xscale("log", base=2)
        ax.set_xticks(ns, [str(n) for n in ns])
        ax.minorticks_off()
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
        truth = next(r.truth for r in study.rows if r.gesture == g)
        ax.set_title(f"{g} ({truth} truth span{'s' if truth != 1 else ''} searched)", fontsize=10)
        ax.set_xlabel("examples")
    for ax in axes.flat[len(gestures):]:
        ax.set_visible(False)
    axes[0, 0].legend(fontsize=8, loc="lower right")
    import textwrap

    title = title or (f"retrieval vs number of examples ({study.threshold} threshold; mean and range over up to "
                      f"{study.draws} draws)")
    fig.suptitle(textwrap.fill(title, 48 * cols), fontsize=10)
    if path is not None:
        from .io._atomic import atomic_path

        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png")
    return fig


class _CachedReducer(nn.Module):
    """A reducer that remembers its result per input stream (content hash), shared by retrievers."""

    def __init__(self, reducer: nn.Module, cache: dict):
        super().__init__()
        self.inner, self._cache = reducer, cache

    def forward(self, x: torch.Tensor):
        key = (repr(self.inner), tuple(x.shape), str(x.dtype),
               hashlib.sha1(x.detach().contiguous().cpu().numpy().tobytes()).hexdigest())
        if key not in self._cache:
            self._cache[key] = self.inner(x)
        return self._cache[key]


def _spans(spans, what: str) -> tuple[list[Span], str]:
    from .io.annotations import read_csv

    if isinstance(spans, (str, os.PathLike)):
        return read_csv(spans), os.fspath(spans)
    return list(spans), what


def few_example_study(corpus: Corpus | str | os.PathLike, examples: Sequence[Span] | str | os.PathLike,
                      label: str | Sequence[str], region: str, sizes: Iterable[int] | None = None, draws: int = 5,
                      tune: Sequence[Span] | str | os.PathLike | None = None, search: Iterable[str] | None = None,
                      truth: Sequence[Span] | str | os.PathLike | None = None, seed: int = 0,
                      retriever_factory: Callable[..., GestureRetriever] = GestureRetriever.default,
                      progress: bool = True) -> FewExampleStudy:
    """Repeat retrieval with subsets of the examples and score each run on the search sessions.

    For every gesture and size ``n`` (:func:`example_sizes`), :func:`draw_subsets` picks up to
    ``draws`` distinct random subsets of ``n`` of the gesture's examples (one when ``n`` is the
    total); a retriever is fitted on each (the other labels' examples stay whole, as the contrast
    set), its threshold cross-validated on the ``tune`` sessions (3 folds,
    :meth:`~torchgesture.retrieval.GestureRetriever.fit_threshold`) when given, else the
    examples-only rule; its detections on ``search`` are scored against ``truth``
    (overlap rule). One example has no leave-one-out score, so ``n = 1`` needs ``tune``.

    Args:
        corpus: the corpus (or its directory).
        examples: example spans or a CSV ``session,start,end,label``.
        label: the target gesture, or several of one region.
        region: ``"head"`` or ``"hands"``.
        sizes: the subset sizes (default: 1, 2, 4, ... and the number of examples).
        draws: random subsets per size.
        tune: annotations of the fully annotated tune sessions (spans or CSV; the sessions they name).
        search: the sessions to score (default: every session holding neither examples nor tune
            annotations).
        truth: the ground truth of the search sessions (default: ``CORPUS/truth.csv``).
        seed: seed of the draws (each gesture and size draws from its own stream, so adding a
            gesture or a size leaves the other draws unchanged).
        retriever_factory: builds each retriever; called as ``factory()`` for a region's first fit
            and ``factory(normalizer=fitted)`` afterwards, so the z-normalisation is fitted once.
        progress: a progress bar over the runs.

    Returns:
        the :class:`FewExampleStudy`.

    Raises:
        ValueError / FormatError: no example of a label, a size outside ``1..examples``, ``n = 1``
            without ``tune``, an unknown or empty set of search sessions, missing truth.

    Example (two sessions with a nod every 5 s; three nods of the first are the examples)::

        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchgesture.io.bvh import write_bvh
        >>> d = Path(tempfile.mkdtemp()); g = torch.Generator().manual_seed(0); t = torch.arange(600) / 30.0
        >>> nod = ((t % 5 > 2) & (t % 5 < 3)).float() * (2 * math.pi * (t % 5 - 2)).sin().abs() * 15
        >>> for name in ("s1", "s2"):
        ...     head = torch.stack([torch.zeros(600), nod + 0.2 * torch.randn(600, generator=g), torch.zeros(600)], 1)
        ...     _ = write_bvh(d / f"{name}.bvh", {"head": head}, 30.0)
        >>> examples = [Span(a, a + 1, "nod", "s1") for a in (2, 7, 12)]
        >>> truth = [Span(a, a + 1, "nod", "s2") for a in (2, 7, 12, 17)]
        >>> study = few_example_study(d, examples, "nod", "head", sizes=[2, 3], draws=2, truth=truth, progress=False)
        >>> [(r.n, r.draw, r.examples, r.detections, r.recall) for r in study.rows]
        [(2, 0, (1, 2), 4, 1.0), (2, 1, (0, 1), 4, 1.0), (3, 0, (0, 1, 2), 4, 1.0)]
    """
    from tqdm import tqdm

    from .errors import FormatError
    from .evaluate import precision_recall_f

    t0 = time.perf_counter()
    corpus = corpus if isinstance(corpus, Corpus) else Corpus(corpus)
    labels = [label] if isinstance(label, str) else list(label)
    if not labels:
        raise ValueError("no gesture to study")
    if int(draws) != draws or draws < 1:
        raise ValueError(f"draws must be a positive integer, got {draws!r}")
    spans, where = _spans(examples, "examples")
    tune_spans, tune_where = _spans(tune, "tune") if tune is not None else ([], None)
    tune_sessions = sorted({s.session for s in tune_spans})
    if tune is not None and not tune_sessions:
        raise FormatError(tune_where, "no annotated sessions")
    if search is None:
        held = {s.session for s in spans} | set(tune_sessions)
        search = [n for n in corpus.names if n not in held]
    search = list(search)
    unknown = [n for n in search if n not in corpus]
    if unknown:
        raise FormatError(corpus.root, f"search session(s) {', '.join(unknown)} not in the corpus "
                          f"(sessions: {', '.join(corpus.names[:10])}{', ...' if len(corpus) > 10 else ''})")
    if not search:
        raise FormatError(corpus.root, "no session to search (every session holds examples or tune annotations)")
    both = sorted(set(search) & set(tune_sessions))
    if both:  # their truth chose the threshold: scoring them would not be held out
        raise ValueError(f"search session(s) {', '.join(both)} are also tune sessions")
    if truth is None:
        truth = corpus.root / "truth.csv"
        if not truth.is_file():
            raise FormatError(truth, "no ground truth for the search sessions (pass truth=...)")
    truth_spans, _ = _spans(truth, "truth")

    plan = []
    for g in labels:
        target = [s for s in spans if s.label == g]
        if not target:
            present = sorted({s.label for s in spans})
            raise FormatError(where, f"no examples labelled {g!r} (labels present: {', '.join(present) or 'none'})")
        ns = example_sizes(len(target), sizes)
        if ns[0] == 1 and tune is None:
            raise ValueError(f"n = 1 needs tune sessions ({g!r}): one example has no leave-one-out score, so the "
                             "examples-only threshold is undefined; pass tune= (--tune) or leave 1 out of sizes")
        for n in ns:  # one random stream per (gesture, size): the draws do not depend on the other sizes
            rng = np.random.default_rng([int(seed), zlib.crc32(g.encode()), n])
            plan += [(g, target, n, k, subset) for k, subset in enumerate(draw_subsets(len(target), n, draws, rng))]

    searched = set(search)
    reductions: dict = {}
    normalizer = None
    rows = []
    for g, target, n, k, subset in tqdm(plan, desc=f"few-example study ({region})", unit="fit", disable=not progress):
        r = retriever_factory() if normalizer is None else retriever_factory(normalizer=normalizer)
        r.reducer = _CachedReducer(r.reducer, reductions)
        chosen = [target[i] for i in subset]
        r.fit(corpus, chosen + [s for s in spans if s.label != g], g, region)
        normalizer = r.normalizer
        tune_f = math.nan
        if tune is not None:
            tune_f = r.fit_threshold(tune_spans, sessions=tune_sessions).test.f
        found = r.retrieve(search)
        gt = [s for s in truth_spans if s.label == g and s.session in searched]
        prf = precision_recall_f(found, gt)
        rows.append(FewExampleRow(g, region, n, k, prf.precision, prf.recall, prf.f, r.decision_threshold,
                                  len(found), len(gt), tune_f, tuple(subset)))
    return FewExampleStudy(rows, int(draws), int(seed), "cv" if tune is not None else "examples", tuple(search),
                           time.perf_counter() - t0)
