"""Retrieval F of torchgesture's detector against two query-by-example peers (issue #3a).

Two comparisons, one threshold protocol. Every method turns a session into scored, non-overlapping
candidate spans; the threshold is fitted by the same 3-fold CV on the tune sessions
(:func:`~torchgesture.retrieval.fit_threshold`) and F is measured on the held-out search sessions
with the paper's overlap rule (:func:`~torchgesture.evaluate.precision_recall_f`).

**End to end** (the headline: each method as a user would run it):

- ``tg``: ``GestureRetriever.default()`` (LBG-VQ reduction, multi-scale segments, one-class
  prefilter, median DTAK with warp weight 0, σ = median rule, contrast: a segment closer to another
  gesture's examples is dropped, suppression); ``tg no contrast``: the same with ``contrast=False``;
  ``tg learned``: :func:`~torchgesture.models.encoder.learned_retriever` (``retrieve
  --encoder-steps``: DTAK on the raw angles, without and with consistency weights, and on the
  embeddings of frame encoders trained at ``fit`` from the examples against unlabelled windows
  of the streams); ``tg learned seed K``: the same with the encoders trained from other seeds
  (:data:`TRAINING_SEEDS`), to show how much of its margin is one draw;
- ``MASS`` (STUMPY): on the corpus-z-normalised, unreduced stream at its own frame rate, each
  example ``(m_e, D)`` at its own length; ``stumpy.mass`` gives the z-normalised Euclidean distance
  profile of each dimension, combined as ``sqrt(mean_d d_d² / m_e)`` (the all-dimensions profile,
  = ``sqrt(2 (1 − mean_d ρ_d))`` with ρ the Pearson correlation, so lengths compare); the median
  over examples at each start (profiles aligned by start; an example that does not fit before the
  end is left out); a match spans ``[start, start + median m_e)``; greedy non-maximum suppression
  with an exclusion zone of half the median example length (starts closer than that compete);
  score = −distance;
- ``sDTW`` (dtaidistance): ``subsequence.dtw.subsequence_alignment(example, stream, use_c=True)``
  (n-dim: squared Euclidean frame cost, default penalty 0.1) gives the matching function — the
  DTW distance of the best match *ending* at each frame divided by the example length
  (``sqrt(cost) / m_e``); the median over examples at each end; exclusion-zone suppression over
  the ends as for MASS; a kept end's start is the median over examples of the start of its best
  warping path (``matching_function_startpoint``); score = −distance.

**Ablation** (kernel only, "given torchgesture's segments and prefilter", against ``tg no contrast``): MASS and DTW score
torchgesture's own reduced streams, multi-scale segments and prefilter survivors
(``SessionScores.passed``), and their ``(S, L)`` matrix goes through torchgesture's suppression
(:func:`~torchgesture.retrieval.candidate_spans`); only the kernel differs:

- ``MASS-seg``: each reduced example is linearly resampled to every segment length ``l``; the
  per-dimension ``stumpy.mass`` profiles are combined as above; segment score = −median over examples;
- ``DTW-seg``: ``dtw_ndim.distance(segment, example, use_c=True)``; score = −median_e d² / (l + n_e).

    python benchmarks/retrieval_peers.py --quick     # 1 Bandai target + 1 synthetic gesture, no files written
    python benchmarks/retrieval_peers.py             # 6 Bandai targets + 5 synthetic gestures → docs/results-peers.md

Also measured: retriever variants (:data:`TG_VARIANTS`: Zhou's step weights, wider kernels, frame velocities appended)
and the peers at other exclusion zones (:func:`exclusion_sweep`); then the end-to-end methods on the
Bandai-Namco corpora of ``--bandai-seeds`` more seeds (:func:`seed_rows`), whose mean gives this benchmark's verdict
(seeds 0 and 6–9 by default; issue #3's own verdict, over every corpus but the development ones, is ``heldout_corpora.py``'s). The full run writes
``docs/results-peers.md`` and the ``peers`` section of ``docs/results.md`` and keeps its rows in
``--work``; ``--from-cache`` rewrites both from them without scoring.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import pickle
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchgesture.evaluate import PRF, precision_recall_f
from torchgesture.features import FEATURE_KINDS
from torchgesture.io._atomic import atomic_path
from torchgesture.io.annotations import read_csv
from torchgesture.io.spans import Span
from torchgesture.models.encoder import DEFAULT_STEPS, learned_retriever
from torchgesture.retrieval import (
    GestureRetriever,
    SessionScores,
    apply_threshold,
    candidate_spans,
    fit_threshold,
    greedy_nms,
)

BANDAI_TARGETS = ["wave_both", "wave_left", "wave_right", "bye", "byebye", "guide"]
SYNTH_TARGETS = [("nod", "head"), ("shake", "head"), ("so_what", "hands"), ("to_fro", "hands"), ("regress", "hands")]
#: the end-to-end methods and the kernel-only ablation (``tg`` is shared); ``tg learned`` is
#: ``retrieve --encoder-steps`` (a frame encoder trained from the examples, docs/learned-retrieval.md)
E2E = ("tg", "tg no contrast", "tg learned", "MASS", "sDTW", "MASS kinematic", "sDTW kinematic")
#: the torchgesture configurations whose margin over the best peer the verdict reports
TG_METHODS = ("tg", "tg learned")
PEERS = ("MASS", "sDTW")
#: The peers' other input: a user gives MASS and sDTW whichever input they do best on, and
#: ``tg learned`` reads the hands' kinematic features, so the peers read them too.
PEER_FEATURES = ("kinematic",)
ABLATION = ("tg no contrast", "MASS-seg", "DTW-seg")
#: the learned retriever's defaults, as the draws below and the method descriptions state them
_LEARNED = learned_retriever()
_N_ENCODERS = _LEARNED.aligner.n_encoders
#: the learned retriever again with other training seeds: how much of its margin is one draw's luck
#: (``learned_retriever(seed=k)`` trains its n encoders from the seeds k … k + n − 1 and the default
#: is 0, so the draws n and 2n share no encoder with it or with each other)
TRAINING_SEEDS = {f"tg learned seed {k * _N_ENCODERS}": {"seed": k * _N_ENCODERS} for k in (1, 2)}
#: exclusion zone of the peers' suppression, as a fraction of the median example length
EXCLUSION = 0.5
#: retriever variants tried to widen the margin (issue step 3), tg's other options at their defaults
TG_VARIANTS = {# Zhou's step weights (free warping): alone, and the defaults before warp weight 0 (no contrast)
               "w=1": {"warp_weight": 1.0}, "w=1 no contrast": {"warp_weight": 1.0, "contrast": False},
               "w=0.5": {"warp_weight": 0.5},
               "σ×2": {"sigma_factor": 2.0}, "σ×4": {"sigma_factor": 4.0}, "+velocity": {"velocity": True},
               # the kernel widths the issue names: the paper's 0.1 and Zhou's adaptive rule
               "σ=0.1": {"sigma": 0.1}, "σ=zhou": {"sigma": "zhou"},
               # cohort normalisation against 24 random windows of the streams (docs/retrieval.md)
               "cohort": {"cohort": 24}}


@contextlib.contextmanager
def _one_numba_thread():
    """stumpy's numba kernels spin threads that fight for the 2 shared cores: one call cost ~110 ms
    with the default thread pool and ~8 ms with one thread (12-D, 9000 frames)."""
    import numba

    n = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(n)


def _mass_profile(query: np.ndarray, stream: np.ndarray) -> np.ndarray:
    """``(N − m + 1,)``: ``sqrt(mean_d d_d² / m)`` of the per-dimension ``stumpy.mass`` profiles of
    ``query (m, D)`` in ``stream (N, D)``. A constant window has no z-normalised shape; stumpy
    gives it the distance ``sqrt(m)`` (or 0 against a constant query), any NaN/inf left gets the
    largest distance ``2 sqrt(m)``."""
    import stumpy

    m = len(query)
    sq = np.zeros(len(stream) - m + 1)
    for d in range(stream.shape[1]):
        p = np.nan_to_num(stumpy.mass(query[:, d], stream[:, d]), nan=2 * np.sqrt(m), posinf=2 * np.sqrt(m))
        sq += p * p
    return np.sqrt(sq / (stream.shape[1] * m))


def _spans(session: str, label: str, fps: float, lo: np.ndarray, hi: np.ndarray, dist: np.ndarray) -> list[Span]:
    return [Span(a / fps, b / fps, label, session, -float(v)) for a, b, v in zip(lo.tolist(), hi.tolist(), dist)]


def _suppress(pos: np.ndarray, dist: np.ndarray, zone: int) -> np.ndarray:
    """Exclusion-zone suppression: in ascending distance, a position is kept unless it lies within
    ``zone`` frames of one already kept (``|i − j| < zone``, via intervals ``[i, i + zone)``)."""
    ok = np.isfinite(dist)
    keep = greedy_nms(pos[ok], pos[ok] + max(1, zone), -dist[ok])
    return np.flatnonzero(ok)[keep]


def mass_candidates(session: str, label: str, stream: np.ndarray, fps: float,
                    examples: list[np.ndarray]) -> list[Span]:
    """End-to-end MASS: median over examples of the start-aligned distance profiles, suppressed."""
    n = len(stream)
    width = round(float(np.median([len(e) for e in examples])))
    if n < width:
        return []
    prof = np.full((len(examples), n - width + 1), np.nan)
    with _one_numba_thread():
        for k, ex in enumerate(examples):
            if len(ex) <= n:
                p = _mass_profile(ex, stream)
                prof[k, :min(len(p), prof.shape[1])] = p[:prof.shape[1]]
    with np.errstate(all="ignore"), _warnings_off():
        med = np.nanmedian(prof, 0)
    starts = np.arange(len(med))
    keep = _suppress(starts, med, int(EXCLUSION * width))
    return _spans(session, label, fps, starts[keep], starts[keep] + width, med[keep])


@contextlib.contextmanager
def _warnings_off():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns (no example fits)
        yield


def sdtw_candidates(session: str, label: str, stream: np.ndarray, fps: float,
                    examples: list[np.ndarray]) -> list[Span]:
    """End-to-end subsequence DTW: median over examples of the matching functions (best match
    ending at each frame / example length), suppressed over ends; start = median path start."""
    from dtaidistance.subsequence.dtw import subsequence_alignment

    stream = np.ascontiguousarray(stream, dtype=np.float64)
    aligned = [subsequence_alignment(np.ascontiguousarray(ex, dtype=np.float64), stream, use_c=True)
               for ex in examples]
    med = np.median(np.stack([a.matching_function() for a in aligned]), 0)
    width = round(float(np.median([len(e) for e in examples])))
    ends = np.arange(len(med))
    keep = _suppress(ends, med, int(EXCLUSION * width))
    lo = np.array([int(np.median([a.matching_function_startpoint(int(j)) for a in aligned])) for j in keep],
                  dtype=np.int64)
    return _spans(session, label, fps, lo, ends[keep] + 1, med[keep])


# ------------------------------------------------------------------ kernel-only ablation


def _resample(x: np.ndarray, n: int) -> np.ndarray:
    """``(m, D)`` → ``(n, D)`` by linear interpolation along time."""
    src = np.linspace(0.0, 1.0, len(x))
    dst = np.linspace(0.0, 1.0, n)
    return np.stack([np.interp(dst, src, x[:, d]) for d in range(x.shape[1])], 1)


def mass_scores(sc: SessionScores, examples: list[np.ndarray]) -> torch.Tensor:
    """``(S, L)``: −median over the resampled reduced examples of the MASS distance, passed segments."""
    stream = sc.reduction.frames.double().numpy()
    seg = sc.segmentation
    starts = seg.starts.numpy()
    out = torch.full(sc.passed.shape, torch.nan, dtype=torch.float64)
    with _one_numba_thread():
        for li, l in enumerate(seg.lengths.tolist()):
            rows = np.flatnonzero(sc.passed[:, li].numpy() & (starts + l <= len(stream)))
            if len(rows):
                dist = np.stack([_mass_profile(_resample(ex, l), stream) for ex in examples])
                out[rows, li] = torch.from_numpy(-np.median(dist[:, starts[rows]], 0))
    return out


def dtw_scores(sc: SessionScores, examples: list[np.ndarray]) -> torch.Tensor:
    """``(S, L)``: −median over reduced examples of DTW² / (l + n_e), on the passed segments only."""
    from dtaidistance import dtw_ndim

    stream = np.ascontiguousarray(sc.reduction.frames.double().numpy())
    seg = sc.segmentation
    out = torch.full(sc.passed.shape, torch.nan, dtype=torch.float64)
    si, li = sc.passed.nonzero(as_tuple=True)
    for s, l in zip(si.tolist(), li.tolist()):
        a, n = int(seg.starts[s]), int(seg.lengths[l])
        if a + n > len(stream):
            continue
        x = stream[a:a + n]
        d = [dtw_ndim.distance(x, ex, use_c=True) ** 2 / (n + len(ex)) for ex in examples]
        out[s, l] = -float(np.median(d))
    return out


# ------------------------------------------------------------------ protocol


def protocol(cands: dict[str, list[Span]], durations: dict[str, float], truth: list[Span], label: str,
             tune: list[str], search: list[str]) -> tuple[PRF, PRF, float]:
    """CV threshold on ``tune``, F on ``search``: (tune CV PRF, search PRF, threshold)."""
    target = [s for s in truth if s.label == label and s.session in set(tune)]
    fit = fit_threshold([c for n in tune for c in cands[n]], target, {n: durations[n] for n in tune})
    det = [d for n in search for d in apply_threshold(cands[n], fit.threshold)]
    return fit.test, precision_recall_f(det, truth, label, search), fit.threshold


def peer_inputs(base: GestureRetriever, names: list[str]) -> tuple[dict, dict, list[np.ndarray]]:
    """What the peers see: the corpus-z-normalised angles of a fitted retriever (its ZNorm),
    unreduced: ``({session: (stream, fps)}, {session: seconds}, [example (m_e, D) float64])``."""
    streams = {n: base._region(n) for n in names}
    durations = {n: len(x) / fps for n, (x, fps) in streams.items()}
    examples = []
    for s in base.examples_:
        x, fps = base._region(s.session)
        examples.append(x[round(s.start * fps):round(s.end * fps)].double().numpy())
    return streams, durations, examples


#: how each torchgesture method of the tables is made: (factory, options); the variants use the default
TG_FACTORIES = {"tg": (GestureRetriever.default, {"contrast": True}),
                "tg no contrast": (GestureRetriever.default, {"contrast": False}),
                "tg learned": (learned_retriever, {}),
                **{m: (learned_retriever, o) for m, o in TRAINING_SEEDS.items()},
                **{m: (GestureRetriever.default, o) for m, o in TG_VARIANTS.items()}}


def run_target(corpus: Path, label: str, region: str, tune: list[str], search: list[str],
               ablation: bool = True, tg_options: dict | None = None, variants: bool = True,
               only: tuple[str, ...] | None = None, training_seeds: bool = True,
               peer_features: tuple[str, ...] = PEER_FEATURES) -> dict:
    """Every method on one target: ``{"prf": {method: PRF}, "tune": {...}, "time": {method: s}, ...}``
    (``variants``: also the :data:`TG_VARIANTS`; ``training_seeds``: also the :data:`TRAINING_SEEDS`;
    ``only``: just these :data:`TG_FACTORIES` methods, no peers, no ablation, to refresh a saved run;
    ``peer_features``: the peers read these ``GestureRetriever`` features too, as ``"MASS <kind>"``
    and ``"sDTW <kind>"``, besides the angles, as ``"MASS"`` and ``"sDTW"``)."""
    truth = read_csv(corpus / "truth.csv")
    names = tune + search
    row = {"label": label, "prf": {}, "tune": {}, "time": {}, "n_candidates": {}}

    def record(method, cands, durations, seconds):
        row["tune"][method], row["prf"][method], _ = protocol(cands, durations, truth, label, tune, search)
        row["time"][method] = seconds
        row["n_candidates"][method] = sum(len(cands[n]) for n in names)

    def run_tg(method):
        """Fit ``make(**tg_options, **options)`` of ``TG_FACTORIES[method]``, score with its own contrast setting."""
        make, options = TG_FACTORIES[method]
        t0 = time.perf_counter()
        r = make(**{**(tg_options or {}), **options}).fit(corpus, corpus / "examples.csv", label, region)
        scores = {n: r.score_session(n) for n in names}
        cands = {n: candidate_spans(scores[n], contrast=r.contrast) for n in names}
        record(method, cands, {n: scores[n].duration for n in names}, time.perf_counter() - t0)
        return r, scores

    if only is not None:
        for method in only:
            run_tg(method)
        return row
    run_tg("tg")
    base, base_scores = run_tg("tg no contrast")
    for method in ("tg learned", *(TRAINING_SEEDS if training_seeds else ())):
        run_tg(method)

    streams, durations, examples = peer_inputs(base, names)
    for kind in dict.fromkeys(("angles", *peer_features)):  # a user gives a peer whichever input it does best on
        peer_streams, peer_examples = streams, examples
        if kind != base.features_:
            other = GestureRetriever.default(**{**(tg_options or {}), "contrast": False, "features": kind})
            peer_streams, _, peer_examples = peer_inputs(other.fit(corpus, corpus / "examples.csv", label, region),
                                                         names)
        for method, fn in (("MASS", mass_candidates), ("sDTW", sdtw_candidates)):
            t0 = time.perf_counter()
            cands = {n: fn(n, label, peer_streams[n][0].double().numpy(), peer_streams[n][1], peer_examples)
                     for n in names}
            record(method if kind == "angles" else f"{method} {kind}", cands, durations, time.perf_counter() - t0)

    for method in TG_VARIANTS if variants else ():
        run_tg(method)

    row["peer_inputs"] = (streams, durations, examples)  # for the exclusion-zone sweep (popped by main)
    if ablation:
        reduced = [base.example_frames_[i, :n].double().numpy() for i, n in enumerate(base.example_lengths_.tolist())]
        for method, fn in (("MASS-seg", mass_scores), ("DTW-seg", dtw_scores)):
            t0 = time.perf_counter()
            cands = {n: candidate_spans(base_scores[n], contrast=False, score=fn(base_scores[n], reduced))
                     for n in names}
            record(method, cands, {n: base_scores[n].duration for n in names}, time.perf_counter() - t0)
    row["n_truth"] = row["prf"]["tg"].n_truth
    row["passed"] = sum(int(base_scores[n].passed.sum()) for n in names)
    return row


def exclusion_sweep(rows: list[dict], inputs: dict, corpus: Path, tune: list[str], search: list[str],
                    zones=(0.25, 1.0)) -> dict[float, dict[str, tuple[float, float]]]:
    """Mean (tune CV F, search F) of the end-to-end peers at other exclusion zones (fractions of the
    median example length; 0.25 is stumpy's own default for its matrix profiles)."""
    global EXCLUSION
    truth = read_csv(corpus / "truth.csv")
    out, default = {}, EXCLUSION
    try:
        for zone in zones:
            EXCLUSION = zone
            res = {"MASS": [], "sDTW": []}
            for r in rows:
                streams, durations, examples = inputs[r["label"]]
                for method, fn in (("MASS", mass_candidates), ("sDTW", sdtw_candidates)):
                    cands = {n: fn(n, r["label"], x.double().numpy(), fps, examples) for n, (x, fps) in streams.items()}
                    t, f, _ = protocol(cands, durations, truth, r["label"], tune, search)
                    res[method].append((t.f, f.f))
            out[zone] = {m: tuple(np.mean(v, 0).tolist()) for m, v in res.items()}
    finally:
        EXCLUSION = default
    return out


# ------------------------------------------------------------------ tables


def _fmt(x: float, digits: int) -> str:
    return f"{x:.{digits}f}"


def _mean(rows, m):
    return float(np.mean([r["prf"][m].f for r in rows]))


def table(corpus: str, rows: list[dict], methods: tuple[str, ...], peers: tuple[str, ...]) -> str:
    """One markdown table: F per method, the first method's margin over the best peer, tune CV F, seconds."""
    head = " | ".join(f"F {m}" for m in methods)
    out = [(f"| corpus | gesture | search truth | {head} | margin {methods[0]} − best peer | tune CV F "
            f"{' / '.join(methods)} | seconds {' / '.join(methods)} |"),
           "|---|---|---|" + "---|" * len(methods) + "---|---|---|"]
    for r in rows:
        p = r["prf"]
        cells = " | ".join(f"{p[m].f:.2f} ({p[m].precision:.2f} / {p[m].recall:.2f})" for m in methods)
        margin = p[methods[0]].f - max(p[m].f for m in peers)
        out.append(f"| {corpus} | {r['label']} | {r['n_truth']} | {cells} | {margin:+.2f} "
                   f"| {' / '.join(_fmt(r['tune'][m].f, 2) for m in methods)} "
                   f"| {' / '.join(_fmt(r['time'][m], 0) for m in methods)} |")
    if rows:
        mean = {m: _mean(rows, m) for m in methods}
        margin = mean[methods[0]] - max(mean[m] for m in peers)
        tune = " / ".join(f"{np.mean([r['tune'][m].f for r in rows]):.2f}" for m in methods)
        out.append(f"| {corpus} | **mean** | {sum(r['n_truth'] for r in rows)} | "
                   + " | ".join(f"**{mean[m]:.3f}**" for m in methods)
                   + f" | **{margin:+.3f}** | {tune} | {' / '.join(_fmt(sum(r['time'][m] for r in rows), 0) for m in methods)} |")
    return "\n".join(out)


def variants_table(results: dict) -> str:
    """Search F (tune CV F) of tg and each variant, per target and mean."""
    names = ("tg",) + tuple(TG_VARIANTS)
    out = ["| corpus | gesture | " + " | ".join(f"tg {n}" if n != "tg" else "tg (default)" for n in names) + " |",
           "|---|---|" + "---|" * len(names)]
    for title, rows in results.values():
        for r in rows:
            out.append(f"| {title} | {r['label']} | "
                       + " | ".join(f"{r['prf'][n].f:.2f} ({r['tune'][n].f:.2f})" for n in names) + " |")
        if rows:
            out.append(f"| {title} | **mean** | " + " | ".join(
                f"**{_mean(rows, n):.3f}** ({np.mean([r['tune'][n].f for r in rows]):.3f})" for n in names) + " |")
    return "\n".join(out)


def peer_methods(rows: list[dict]) -> tuple[str, ...]:
    """The end-to-end peers the rows hold: :data:`PEERS`, and the same on other inputs
    (``"MASS kinematic"``, from ``run_target(peer_features=...)``)."""
    return tuple(m for m in rows[0]["prf"] if m.split(" ", 1)[0] in PEERS) if rows else PEERS


def _margin(rows: list[dict], method: str) -> float:
    """Mean search F of ``method`` minus that of the best peer on any input the rows hold."""
    return _mean(rows, method) - max(_mean(rows, m) for m in peer_methods(rows))


def verdict(bandai: list[dict], seeds: dict[int, list[dict]] | None = None) -> tuple[bool, str]:
    """Whether a torchgesture configuration beats both end-to-end peers by ≥ 0.1 mean F on the
    Bandai-Namco streams: on the mean over the corpus seeds when there are several (the steadier
    figure; one seed's bye/byebye/guide F rests on 4–5 clips each), else on the one corpus."""
    mean = {m: _mean(bandai, m) for m in E2E if m in bandai[0]["prf"]}
    kinematic = (f" on the angles and {mean['MASS kinematic']:.3f} and {mean['sDTW kinematic']:.3f} on the kinematic "
                 "features" if "MASS kinematic" in mean else "")
    one = (f"On the corpus of seed 0 ({len(bandai)} targets) the mean search F is {mean['tg']:.3f} for torchgesture's "
           f"default (warp weight 0, contrast; {mean['tg no contrast']:.3f} without contrast) and {mean['tg learned']:.3f} "
           f"with the learned frame encoder (`--encoder-steps {DEFAULT_STEPS}`), against {mean['MASS']:.3f} for STUMPY "
           f"MASS and {mean['sDTW']:.3f} for subsequence DTW (dtaidistance){kinematic}, end to end: margins of "
           f"{_margin(bandai, 'tg'):+.3f} and {_margin(bandai, 'tg learned'):+.3f} over the best peer.")
    if not seeds or len(seeds) < 2:
        margin = max(_margin(bandai, m) for m in TG_METHODS)
        met = margin >= 0.1
        return met, f"**{'Met' if met else 'Not met'}** (goal: ≥ +0.1). {one}"
    margins = {m: np.array([_margin(rows, m) for rows in seeds.values()]) for m in TG_METHODS}
    best = max(TG_METHODS, key=lambda m: margins[m].mean())
    draws = _training_seed_margins(seeds)
    # the learned retriever meets the goal only if it does so on average over its training draws too
    over_draws = best != "tg learned" or not draws or np.mean(list(draws.values())) >= 0.1
    met = bool(margins[best].mean() >= 0.1 and over_draws)
    n = len(seeds)
    parts = [f"{m} {margins[m].mean():+.3f} (≥ +0.1 on {int((margins[m] >= 0.1).sum())} of {n} seeds)"
             for m in TG_METHODS]
    return met, (f"**{'Met' if met else 'Not met'}** (goal: ≥ +0.1 over the best peer). Over {n} Bandai-Namco "
                 f"corpora (seeds {_seed_names(seeds)}: other example draws and other streams from the same clips) "
                 f"the mean margin of the mean search F over the best end-to-end peer (on either input) is " + "; ".join(parts)
                 + f" ([across corpus seeds](results-peers.md#across-corpus-seeds)).{_draws_text(draws)} {one}")


def _training_seed_methods(seeds: dict[int, list[dict]] | None) -> list[str]:
    """``tg learned`` and those of :data:`TRAINING_SEEDS` that every row of ``seeds`` holds (older
    saved runs have none)."""
    rows = [r for rs in (seeds or {}).values() for r in rs]
    present = [m for m in TRAINING_SEEDS if rows and all(m in r["prf"] for r in rows)]
    return ["tg learned", *present] if present else []


def _training_seed_margins(seeds: dict[int, list[dict]] | None) -> dict[str, float]:
    """Mean margin over the corpus seeds of the learned retriever per training seed."""
    return {m: float(np.mean([_margin(rows, m) for rows in seeds.values()])) for m in _training_seed_methods(seeds)}


def _draws_text(draws: dict[str, float]) -> str:
    if not draws:
        return ""
    others = [m for m in draws if m != "tg learned"]
    calls = " and ".join(f"`learned_retriever(seed={TRAINING_SEEDS[m]['seed']})`" for m in others)
    return (f" The learned retriever's encoders start from random weights: trained from the seeds of "
            f"{calls} instead of the default's, its mean margin is "
            + " and ".join(f"{draws[m]:+.3f}" for m in others)
            + f", so {np.mean(list(draws.values())):+.3f} over the {len(draws)} draws "
              f"([training seeds](results-peers.md#training-seeds-of-the-learned-retriever)).")


def _seed_names(seeds) -> str:
    """``[0, 6, 7, 8, 9]`` → ``"0, 6–9"``."""
    runs, out = [], sorted(seeds)
    for k in out:
        if runs and k == runs[-1][1] + 1:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    return ", ".join(f"{a}" if a == b else f"{a}–{b}" for a, b in runs)


def seeds_table(seeds: dict[int, list[dict]]) -> str:
    """Mean search F per corpus seed and method, the margins, then the mean ± sd over the seeds."""
    rows = [r for rs in seeds.values() for r in rs]
    methods = tuple(m for m in E2E if all(m in r["prf"] for r in rows))  # older saved runs lack some peers
    out = ["| corpus seed | " + " | ".join(f"F {m}" for m in methods) + " | "
           + " | ".join(f"margin {m}" for m in TG_METHODS) + " |", "|---|" + "---|" * (len(methods) + len(TG_METHODS))]
    f = {m: [] for m in methods + tuple(f"margin {t}" for t in TG_METHODS)}
    for seed, rows in sorted(seeds.items()):
        for m in methods:
            f[m].append(_mean(rows, m))
        for t in TG_METHODS:
            f[f"margin {t}"].append(_margin(rows, t))
        out.append(f"| {seed} | " + " | ".join(f"{f[m][-1]:.3f}" for m in methods) + " | "
                   + " | ".join(f"{f['margin ' + t][-1]:+.3f}" for t in TG_METHODS) + " |")
    out.append("| **mean ± sd** | " + " | ".join(f"**{np.mean(f[m]):.3f}** ± {np.std(f[m]):.3f}" for m in methods)
               + " | " + " | ".join(f"**{np.mean(f['margin ' + t]):+.3f}** ± {np.std(f['margin ' + t]):.3f}"
                                    for t in TG_METHODS) + " |")
    tune = {m: np.mean([_mean_tune(rows, m) for rows in seeds.values()]) for m in methods}
    out.append("| tune CV F, mean | " + " | ".join(f"{tune[m]:.3f}" for m in methods) + " |" + " |" * len(TG_METHODS))
    out += ["", "| target | " + " | ".join(f"F {m}" for m in methods) + " |", "|---|" + "---|" * len(methods)]
    labels = [r["label"] for r in next(iter(seeds.values()))]
    for i, label in enumerate(labels):
        out.append(f"| {label} | " + " | ".join(
            f"{np.mean([rows[i]['prf'][m].f for rows in seeds.values()]):.2f}" for m in methods) + " |")
    return "\n".join(out)


def _mean_tune(rows, m):
    return float(np.mean([r["tune"][m].f for r in rows]))


def _run_target_call(call: dict) -> dict:
    return run_target(**call)


def _one_thread_worker() -> None:
    torch.set_num_threads(1)


def run_targets(calls: list[dict], jobs: int = 1):
    """``run_target(**call)`` for every call, in order: in this process, or on ``jobs`` worker
    processes (one torch thread each; the targets are independent)."""
    if jobs <= 1:
        for call in calls:
            yield run_target(**call)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawned, not forked: this process has started numba's OpenMP threads, which a fork breaks
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_one_thread_worker) as pool:
        yield from pool.map(_run_target_call, calls)


def seed_rows(args, seeds: list[int], training_seeds: bool = True,
              targets: tuple[str, ...] = tuple(BANDAI_TARGETS)) -> dict[int, list[dict]]:
    """The end-to-end methods on the Bandai-Namco corpus of every seed in ``seeds`` (built in
    ``--work`` when missing; no ablation, no variants; ``training_seeds``: also the learned
    retriever's other draws, :data:`TRAINING_SEEDS`), one row per label of ``targets``."""
    from torchgesture.datasets.bandai import build_bandai_corpus

    out = {}
    for seed in seeds:
        corpus = args.work / f"bandai-seed{seed}"
        if not (corpus / "truth.csv").exists():
            build_bandai_corpus(corpus, args.bandai_root, seed=seed)
        tune, search = _bandai_split(corpus)
        rows = []
        calls = [{"corpus": corpus, "label": label, "region": "hands", "tune": tune, "search": search,
                  "ablation": False, "variants": False, "training_seeds": training_seeds} for label in targets]
        for label, row in zip(targets, run_targets(calls, args.jobs)):
            rows.append(row)
            rows[-1].pop("peer_inputs")
            print(f"bandai seed {seed} {label}: " + ", ".join(f"{m} F {v.f:.2f}" for m, v in rows[-1]["prf"].items()),
                  file=sys.stderr, flush=True)
        out[seed] = rows
    return out


# ------------------------------------------------------------------ main


def _bandai_split(corpus: Path) -> tuple[list[str], list[str]]:
    """The tune and search sessions of a corpus built by ``build_bandai_corpus``."""
    stems = sorted(q.stem for q in corpus.glob("bandai_*.npz"))
    return [n for n in stems if n.startswith("bandai_tune")], [n for n in stems if n.startswith("bandai_search")]


def merge_rows(row: dict, new: dict) -> None:
    """Put the methods of ``new`` (a :func:`run_target` row with ``only``) into the saved ``row``."""
    for key in ("prf", "tune", "time", "n_candidates"):
        row[key].update(new[key])


def machine_description() -> str:
    """The processor, the core count and the load average now, for a page's "measured on" line."""
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} logical cores, load average {load}"


def refresh(args, saved: dict, methods: tuple[str, ...]) -> None:
    """Rerun ``methods`` on every corpus of a saved full run and put their rows in place (the peers,
    the ablation and the other methods keep their saved rows: they do not depend on ``methods``)."""
    corpora = {name: (corpus, tune, search, dict(targets)) for name, _, corpus, tune, search, targets in _corpora(args)}
    jobs = [(name, rows, *corpora[name]) for name, (_, rows) in saved["results"].items()]
    for seed, rows in (saved.get("seeds") or {}).items():
        if seed != 0:  # seed 0 is the "bandai" corpus, the same rows
            corpus = args.work / f"bandai-seed{seed}"
            jobs.append((f"bandai seed {seed}", rows, corpus, *_bandai_split(corpus), dict.fromkeys(BANDAI_TARGETS, "hands")))
    for name, rows, corpus, tune, search, regions in jobs:
        for row in rows:
            new = run_target(corpus, row["label"], regions[row["label"]], tune, search, only=methods)
            merge_rows(row, new)
            print(f"{name} {row['label']}: " + ", ".join(f"{m} F {new['prf'][m].f:.2f} ({new['time'][m]:.0f} s)"
                                                       for m in methods), file=sys.stderr, flush=True)
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    stamp = f"{datetime.date.today().isoformat()} (load average {load} at the end)"
    saved["refreshed"] = {**saved.get("refreshed", {}), **dict.fromkeys(methods, stamp)}


def _corpora(args) -> list[tuple[str, str, Path, list[str], list[str], list[tuple[str, str]]]]:
    from torchgesture.datasets.bandai import build_bandai_corpus
    from torchgesture.datasets.synthetic import make_corpus, read_splits

    out = []
    for name in args.corpora:
        if name == "bandai":
            corpus = args.work / "bandai"
            if not Path(args.bandai_root).is_dir():
                print(f"skipping Bandai-Namco: {args.bandai_root} not found", file=sys.stderr)
                continue
            if not (corpus / "truth.csv").exists():
                build_bandai_corpus(corpus, args.bandai_root, seed=0)
            tune, search = _bandai_split(corpus)
            targets = [(t, "hands") for t in (["wave_right"] if args.quick else BANDAI_TARGETS)]
            title = "Bandai-Namco"
        else:
            corpus = args.work / f"synthetic-{args.minutes:g}min-seed{args.seed}"
            if not (corpus / "truth.csv").exists():
                make_corpus(corpus, minutes=args.minutes, seed=args.seed, overwrite=True)
            splits = read_splits(corpus / "splits.csv")
            tune = sorted(n for n, s in splits.items() if s == "tune")
            search = sorted(n for n, s in splits.items() if s == "search")
            targets = SYNTH_TARGETS[:1] if args.quick else SYNTH_TARGETS
            title = f"synthetic {args.minutes:g} min seed {args.seed}"
        targets = [t for t in targets if args.targets is None or t[0] in args.targets]
        out.append((name, title, corpus, tune, search, targets))
    return out


def _save(cache: Path, saved: dict) -> None:
    """Pickle the rows to ``cache`` through a temporary file: an interrupted run keeps the last
    complete cache."""
    with atomic_path(cache) as tmp, open(tmp, "wb") as f:
        pickle.dump(saved, f)


def _seed_list(text: str) -> list[int]:
    """``"6-9"`` → [6, 7, 8, 9]; ``"1,3"`` → [1, 3]; ``""`` → []."""
    out = []
    try:
        for part in filter(None, (p.strip() for p in text.split(","))):
            a, _, b = part.partition("-")
            out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seeds as A-B or A,B,..., got {text!r}") from None
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="one Bandai target (wave_right) and one synthetic gesture (nod); writes no docs")
    p.add_argument("--work", type=Path, default=Path("/tmp/torchgesture-peers"),
                   help="where the corpora are built (kept between runs)")
    p.add_argument("--bandai-root", default=os.environ.get("TORCHGESTURE_DATA", str(ROOT.parent / "shared" / "data"))
                   + "/bandai-namco")
    p.add_argument("--minutes", type=float, default=10.0, help="synthetic corpus length")
    p.add_argument("--seed", type=int, default=1, help="synthetic corpus seed")
    p.add_argument("--corpora", nargs="+", default=["bandai", "synthetic"], choices=["bandai", "synthetic"])
    p.add_argument("--targets", nargs="+", default=None, help="only these target labels (writes no docs)")
    p.add_argument("--no-ablation", action="store_true", help="skip the kernel-only ablation")
    p.add_argument("--tg-options", type=json.loads, default=None,
                   help='JSON options for GestureRetriever.default(), e.g. \'{"sigma_factor": 2.0}\' (writes no docs)')
    p.add_argument("--peer-features", nargs="*", default=list(PEER_FEATURES), choices=FEATURE_KINDS, metavar="KIND",
                   help="the peers' inputs besides the angles (default: kinematic; margins are over the best peer "
                        "on any input; another value writes no docs)")
    p.add_argument("--bandai-seeds", type=_seed_list, default="6-9", metavar="A-B|A,B,...",
                   help="also run the end-to-end methods on the Bandai-Namco corpora of these seeds ('' for none; "
                        "default 6-9: seeds 1-5 served to choose the learned retriever's settings)")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="score the targets of a corpus on N worker processes (default 1: this process); the "
                        "timings then overlap")
    p.add_argument("--no-write", action="store_true", help="print the tables only")
    p.add_argument("--from-cache", action="store_true",
                   help="rewrite the docs from the rows the last full (or --quick) run saved in --work, no scoring")
    p.add_argument("--refresh", nargs="+", choices=list(TG_FACTORIES), metavar="METHOD",
                   help="rerun only these torchgesture methods (e.g. 'tg learned' after changing it) on every corpus "
                        "of the saved full run, keep the other rows, save, rewrite the docs")
    args = p.parse_args(argv)
    other_peers = tuple(args.peer_features) != PEER_FEATURES
    cache = args.work / ("peers_rows_quick.pkl" if args.quick else "peers_rows.pkl")
    if args.from_cache or args.refresh:
        with open(cache, "rb") as f:
            saved = pickle.load(f)
        if args.refresh:
            refresh(args, saved, tuple(args.refresh))
            _save(cache, saved)
        write_docs(saved["results"], saved["machine"], saved.get("sweep"), saved.get("seeds"), saved.get("refreshed"),
                   saved.get("date"))
        return
    args.work.mkdir(parents=True, exist_ok=True)
    import stumpy

    with _one_numba_thread():
        stumpy.mass(np.arange(4.0), np.sin(np.arange(64.0)))  # compile numba now, not inside the first timing
    machine = machine_description()
    started = datetime.date.today().isoformat()
    print(f"{machine}; torch {torch.__version__}, stumpy {stumpy.__version__}\n", flush=True)
    results, sweep = {}, None

    def checkpoint(**more):  # keep the rows so far: --from-cache rewrites the docs
        _save(cache, {"results": results, "machine": machine, "date": started, "sweep": sweep, **more})

    for name, title, corpus, tune, search, targets in _corpora(args):
        rows, inputs = [], {}
        calls = [{"corpus": corpus, "label": label, "region": region, "tune": tune, "search": search,
                  "ablation": not args.no_ablation, "tg_options": args.tg_options, "training_seeds": not args.quick,
                  "peer_features": tuple(args.peer_features)} for label, region in targets]
        for (label, _), r in zip(targets, run_targets(calls, args.jobs)):
            rows.append(r)
            inputs[label] = r.pop("peer_inputs")
            print(f"{name} {label}: " + ", ".join(f"{m} F {v.f:.2f} ({r['time'][m]:.0f} s)"
                                                  for m, v in r["prf"].items()), file=sys.stderr, flush=True)
            results[name] = (title, rows)
            if not (args.targets or args.tg_options or other_peers):
                checkpoint()
        if name == "bandai" and not args.quick:
            t0 = time.perf_counter()
            sweep = exclusion_sweep(rows, inputs, corpus, tune, search)
            print(f"exclusion sweep {sweep} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
            checkpoint()
        peers = peer_methods(rows)
        print(table(title, rows, E2E + tuple(m for m in peers if m not in E2E), peers) + "\n", flush=True)
        if not args.no_ablation:
            print(table(title, rows, ABLATION, ("MASS-seg", "DTW-seg")) + "\n", flush=True)
    seeds = None
    if "bandai" in results and args.bandai_seeds and not (args.quick or args.targets or args.tg_options
                                                          or other_peers):
        seeds = {0: results["bandai"][1], **seed_rows(args, [k for k in args.bandai_seeds if k != 0])}
        checkpoint(seeds=seeds)
        print(seeds_table(seeds) + "\n", flush=True)
    if (args.quick or args.targets or args.no_ablation or args.no_write or args.tg_options or other_peers
            or len(results) < 2):
        return
    write_docs(results, machine, sweep, seeds, date=started)


_LEARNED_CONTRAST = ("without contrast" if not _LEARNED.contrast else "with contrast" if not _LEARNED.contrast_margin
                     else f"with contrast (margin {_LEARNED.contrast_margin:g})")
_LEARNED_COHORT = "" if _LEARNED.cohort_weight == 1 else f"{_LEARNED.cohort_weight:g} × "
_LEARNED_COHORT_FROM = "of the segment's own session" if _LEARNED.cohort_scope == "session" else "of the streams"
_LEARNED_ENCODERS = {1: "one", 2: "two", 3: "three", 4: "four"}.get(_N_ENCODERS, str(_N_ENCODERS))
_ENCODER_SEEDS = {1: "k", 2: "k and k + 1"}.get(_N_ENCODERS, f"k … k + {_N_ENCODERS - 1}")
_RAW_WEIGHT = _LEARNED.aligner.raw_weight
_LEARNED_RAW_SHARE = f"{_RAW_WEIGHT / 2:g} each"
_LEARNED_ENCODER_SHARE = f"{(1 - _RAW_WEIGHT) / _N_ENCODERS:g} each"
_OTHER_DRAWS = (", ".join(f"**{m.removeprefix('tg learned ') if i else m}**" for i, m in enumerate(TRAINING_SEEDS))
                + ": the same with "
                + " and ".join(f"`learned_retriever(seed={o['seed']})`" for o in TRAINING_SEEDS.values()))
PROTOCOL = f"""\
Every method turns each session into scored candidate spans (seconds of the original stream;
torchgesture's never overlap, the peers' starts/ends are at least the exclusion zone apart). The decision threshold is fitted by the same 3-fold cross-validation on the
3 tune sessions (`torchgesture.retrieval.fit_threshold`, folds = sessions, threshold = mean of the
fold thresholds) and F is measured on the held-out search sessions with the paper's overlap rule
(`torchgesture.evaluate.precision_recall_f`). "tune CV F" is the pooled F of the CV test folds.

**End to end** — each method as a user would run it:

- **tg**: `GestureRetriever.default()` (LBG-VQ reduction, multi-scale segments, one-class
  prefilter, median DTAK with warp weight 0 and σ = median rule, contrast — a segment closer, by
  median DTAK, to another gesture's examples is dropped —, suppression).
  **tg no contrast**: the same with `contrast=False`.
- **tg learned**: `torchgesture.models.encoder.learned_retriever()` (`retrieve --encoder-steps
  60`): the same pipeline {_LEARNED_CONTRAST}, on the hands' [kinematic
  features](data-formats-motion.md#kinematic-features) (elbow and wrist positions and hand backs,
  18-D; the head's angles), scoring a segment by a weighted mean of DTAK (warp
  weight 0): {_LEARNED_RAW_SHARE} on the raw features, without and with the examples' consistency weights per
  dimension (each σ by the median rule on its frames), and {_LEARNED_ENCODER_SHARE} on the embeddings (σ = 0.5) of
  {_LEARNED_ENCODERS} small temporal convolutions trained at `fit` for 60 steps (InfoNCE through soft DTAK) on the
  weighted frames of the target's examples against prefilter-passing windows of the unlabelled
  tune and search streams away from the examples, with the other gestures' examples as hard
  negatives; minus {_LEARNED_COHORT}the same mean against {_LEARNED.cohort} random windows {_LEARNED_COHORT_FROM}
  away from the examples ([cohort normalisation](retrieval.md#cohort-normalisation)); no
  annotation of the streams is used ([learned retrieval](learned-retrieval.md)).
  {_OTHER_DRAWS} (its
  encoders trained from other random initial weights; [training
  seeds](#training-seeds-of-the-learned-retriever)).
- **MASS** (STUMPY `stumpy.mass`): the corpus-z-normalised, *unreduced* stream at its own frame
  rate; each example at its own length `m_e`. The per-dimension z-normalised distance profiles are
  combined as `sqrt(mean_d d_d² / m_e)` (= `sqrt(2 (1 − mean_d ρ_d))`, ρ the Pearson correlation
  of the window with the example, so example lengths compare); median over the examples at each
  start (profiles aligned by start; an example that no longer fits before the end is left out);
  a match spans `[start, start + median m_e)`; greedy suppression with an exclusion zone of half
  the median example length (starts closer than that compete, the nearest match wins, the usual
  matrix-profile rule); score = −distance. Constant windows get stumpy's distance (`sqrt(m)`).
- **sDTW** (dtaidistance `subsequence.dtw.subsequence_alignment(example, stream, use_c=True)`,
  n-dimensional, squared-Euclidean frame cost, default penalty 0.1): its matching function is the
  DTW distance of the best match *ending* at each frame divided by the example length
  (`sqrt(cost) / m_e`); median over examples at each end; the same exclusion-zone suppression over
  the ends; a kept end's start is the median over the examples of the start of their best warping
  path ending there (`matching_function_startpoint`); score = −distance.
- **MASS kinematic**, **sDTW kinematic**: the same two peers on the z-normalised [kinematic
  features](data-formats-motion.md#kinematic-features) of the region instead of its angles (the
  input `tg learned` reads for the hands). A user would give a peer whichever input it does best
  on, so every margin is over the best of the four peers.

**Ablation** — kernel only, *given torchgesture's segments and prefilter* (against tg no contrast): MASS and DTW score
torchgesture's own reduced streams, multi-scale segments and prefilter survivors
(`SessionScores.passed`), and their `(S, L)` matrix goes through torchgesture's suppression
(`candidate_spans(..., contrast=False, score=M)`), so only the segment score differs.
**MASS-seg**: each reduced example is linearly resampled to every segment length and scored with
the same combined MASS distance (−median over examples). **DTW-seg**:
`dtw_ndim.distance(segment, example, use_c=True)`, score −median_e d² / (l + n_e).

Corpora: the Bandai-Namco streams of `build_bandai_corpus(out, root, seed=0)` (real optical mocap,
30 fps; 6 example clips per target, 3 tune + 3 search streams of 4–5.5 min with 129 distractor
clips; hands region, 12-D; truth = the whole target clip) and the synthetic corpus
`make_corpus(minutes=10, seed=1)` (tune/search from `splits.csv`). All methods use the same
example spans (`examples.csv`, the target's label only; contrast also uses the other labels)."""


def _summary(results: dict) -> str:
    out = [("| corpus | targets | F tg | F tg no contrast | F tg learned | F MASS / sDTW, angles | F MASS / sDTW, "
            "kinematic | margin tg / tg learned − best peer | ablation: F MASS-seg / DTW-seg |"),
           "|---|---|---|---|---|---|---|---|---|"]
    for title, rows in results.values():
        m = {k: _mean(rows, k) for k in E2E + ABLATION}
        out.append(f"| {title} | {len(rows)} | {m['tg']:.3f} | {m['tg no contrast']:.3f} | {m['tg learned']:.3f} "
                   f"| {m['MASS']:.3f} / {m['sDTW']:.3f} | {m['MASS kinematic']:.3f} / {m['sDTW kinematic']:.3f} "
                   f"| {_margin(rows, 'tg'):+.3f} / {_margin(rows, 'tg learned'):+.3f} "
                   f"| {m['MASS-seg']:.3f} / {m['DTW-seg']:.3f} |")
    return "\n".join(out)


def _losses(rows: list[dict]) -> str:
    """Per target, which end-to-end peer beats tg and by how much."""
    parts = []
    for r in rows:
        f = {m: r["prf"][m].f for m in E2E}
        best = max(peer_methods([r]), key=lambda m: f[m])
        parts.append(f"{r['label']} {f['tg']:.2f} / {f['tg learned']:.2f} vs {best} {f[best]:.2f}")
    return "; ".join(parts)


def _reading(results: dict) -> str:
    """What the tables say, with their numbers."""
    b = {r["label"]: r for r in results["bandai"][1]} if "bandai" in results else {}
    sy = results["synthetic"][1] if "synthetic" in results else []
    if not b or not sy:
        return ""

    def f(label, m):
        return f"{b[label]['prf'][m].f:.2f}"

    mean = {m: _mean(results["bandai"][1], m) for m in E2E + ABLATION + tuple(TG_VARIANTS)}
    tune = {m: float(np.mean([r["tune"][m].f for r in results["bandai"][1]])) for m in mean}
    smean = {m: _mean(sy, m) for m in mean}
    stune = {m: float(np.mean([r["tune"][m].f for r in sy])) for m in mean}
    def both(m):
        return f"{tune[m]:.3f} / {stune[m]:.3f}"

    old = "w=1 no contrast"
    return f"""\
- **Warp weight 0 is what closed most of the gap.** The defaults before it (Zhou's step weights,
  no contrast) score {mean[old]:.3f} on Bandai-Namco; Zhou's weights with contrast {mean['w=1']:.3f}, weight 0.5
  {mean['w=0.5']:.3f}, weight 0 (tg) {mean['tg']:.3f}, sDTW {mean['sDTW']:.3f}. Tune CV F (Bandai-Namco /
  synthetic): {both(old)} → {both('tg')}. With Zhou's weights every monotone path has the same total
  weight, so a segment can match by stretching a few well-matching frames; DTW's squared cost per
  step penalises that, and so does a warp weight below 1 (docs/dtak.md). Given torchgesture's own
  segments and prefilter, DTW scores {mean['DTW-seg']:.3f} (tg no contrast {mean['tg no contrast']:.3f}).
- **Learned frame spaces** (`tg learned`, `retrieve --encoder-steps 60`: the mean of DTAK on the raw
  kinematic features, unweighted and weighted, and on the embeddings of {_LEARNED_ENCODERS} frame encoders trained from the
  examples, minus {_LEARNED_COHORT}the same mean against {_LEARNED.cohort} random windows {_LEARNED_COHORT_FROM}, contrast {'on' if _LEARNED.contrast else 'off'}) score
  {mean['tg learned']:.3f} on Bandai-Namco (tune CV F {tune['tg learned']:.3f}) and {smean['tg learned']:.3f} on the synthetic corpus
  (tune CV F {stune['tg learned']:.3f}); bye / byebye / guide {f('bye', 'tg learned')} / {f('byebye', 'tg learned')} / {f('guide', 'tg learned')}.
  Its settings were chosen on the Bandai-Namco corpora of seeds 1–5; seed 0 and the seeds of
  [across corpus seeds](#across-corpus-seeds) are held out from that choice.
- **Waves** are found by tg and sDTW (wave_both {f('wave_both', 'tg')} / {f('wave_both', 'sDTW')}, wave_left
  {f('wave_left', 'tg')} / {f('wave_left', 'sDTW')}, wave_right {f('wave_right', 'tg')} / {f('wave_right', 'sDTW')}); MASS
  ({f('wave_both', 'MASS')} / {f('wave_left', 'MASS')} / {f('wave_right', 'MASS')}) z-normalises every dimension of every window, so the
  angles of the arm that does not move weigh as much as the waving arm's.
- **bye, byebye, guide** limit everyone (tg {f('bye', 'tg')} / {f('byebye', 'tg')} / {f('guide', 'tg')}, sDTW
  {f('bye', 'sDTW')} / {f('byebye', 'sDTW')} / {f('guide', 'sDTW')}, MASS {f('bye', 'MASS')} / {f('byebye', 'MASS')} / {f('guide', 'MASS')}): a `bye` clip is a
  right-hand wave and a `byebye` a two-hand wave, so detections land on `wave_right` / `wave_both`
  clips, which count as false; and each of these three comes in 15 acting styles, of which the 6
  examples cover 6: the held-out styles (childish, giant, tired, ...) rank below walking and bowing.
- **Contrast** (on by default) raises the tune CV F on both corpora ({both('tg no contrast')} without,
  {both('tg')} with) and the synthetic search F ({smean['tg no contrast']:.3f} → {smean['tg']:.3f}), but lowers the
  Bandai-Namco search F ({mean['tg no contrast']:.3f} → {mean['tg']:.3f}).
- **σ rules the issue names** (mean search F, Bandai-Namco / synthetic; tune CV F in the table): the
  default median rule {mean['tg']:.3f} / {smean['tg']:.3f}, the paper's σ = 0.1 {mean['σ=0.1']:.3f} / {smean['σ=0.1']:.3f},
  Zhou's rule {mean['σ=zhou']:.3f} / {smean['σ=zhou']:.3f}; wider kernels (σ×2, σ×4: {mean['σ×2']:.3f} / {smean['σ×2']:.3f},
  {mean['σ×4']:.3f} / {smean['σ×4']:.3f}) do not help with warp weight 0. Appending frame velocities
  ({mean['+velocity']:.3f} / {smean['+velocity']:.3f}) finds the synthetic head gestures (velocity bursts on a drifting
  posture: tune CV F {stune['tg']:.3f} → {stune['+velocity']:.3f}) but not the real ones (Bandai-Namco tune CV F
  {tune['tg']:.3f} → {tune['+velocity']:.3f}), so it is not a default: a default must raise the tune CV F of both corpora,
  as warp weight 0 and contrast did.
- **Noise**: the synthetic search split is one session with {sum(r['n_truth'] for r in sy)} target gestures in all (1–5 per
  gesture), so one detection moves a synthetic F by up to 0.3–0.5; the Bandai-Namco search streams hold
  {sum(r['n_truth'] for r in results['bandai'][1])}. The tune CV F (3 sessions per corpus) is the steadier number."""


def _sweep_text(results: dict, sweep: dict | None) -> str:
    if not sweep or "bandai" not in results:
        return ""
    rows = results["bandai"][1]
    zones = {EXCLUSION: {m: (float(np.mean([r["tune"][m].f for r in rows])), _mean(rows, m)) for m in ("MASS", "sDTW")},
             **sweep}
    best = [max(v["MASS"][1], v["sDTW"][1]) for v in zones.values()]
    lo, hi = min(best), max(best)
    out = ["## Peers' exclusion zone", "",
           ("Mean F on Bandai-Namco of the end-to-end peers on the angles with other exclusion zones (fraction of the median "
            "example length; 0.25 is stumpy's default for its matrix profiles), search F with the tune CV F in "
            f"brackets; tg: {_mean(rows, 'tg'):.3f}. A zone shorter than the matches lets two matches overlap one "
            "truth span, which the overlap rule counts as two true positives (tg's detections never overlap); "
            f"the better peer's search F ranges over {lo:.3f}–{hi:.3f} across the zones."), "",
           "| exclusion zone | MASS | sDTW |", "|---|---|---|"]
    for z in sorted(zones):
        v = zones[z]
        out.append(f"| {z:g}{' (used above)' if z == EXCLUSION else ''} | {v['MASS'][1]:.3f} ({v['MASS'][0]:.3f}) "
                   f"| {v['sDTW'][1]:.3f} ({v['sDTW'][0]:.3f}) |")
    return "\n".join(out)


def _seeds_text(seeds: dict[int, list[dict]] | None) -> str:
    if not seeds or len(seeds) < 2:
        return ""
    return f"""## Across corpus seeds

The same end-to-end protocol on {len(seeds)} Bandai-Namco corpora built with seeds {_seed_names(seeds)}
(`build_bandai_corpus(seed=...)`: another draw of the 6 example clips per target, the other clips
shuffled over other tune and search streams; seed 0 is the corpus of the tables above). One
corpus's bye, byebye and guide F rest on 4–5 search clips each, so a single seed moves a mean F by
several hundredths; the mean over the seeds is what the verdict uses. Mean search F over the 6
targets per seed; margin = F − the best of MASS and sDTW, on the angles or the kinematic features, on
that seed; then the per-target mean
over the seeds.

{seeds_table(seeds)}"""


def _training_seeds_text(results: dict, seeds: dict[int, list[dict]] | None) -> str:
    """The page's section on the learned retriever's training seeds ("" without their rows)."""
    methods = _training_seed_methods(seeds)
    if not methods or len(seeds) < 2:
        return ""
    name = {m: "0 (default)" if m == "tg learned" else str(TRAINING_SEEDS[m]["seed"]) for m in methods}
    out = ["| corpus seed | " + " | ".join(f"margin, training seed {name[m]}" for m in methods) + " | mean |",
           "|---|" + "---:|" * (len(methods) + 1)]
    for seed, rows in sorted(seeds.items()):
        margins = [_margin(rows, t) for t in methods]
        out.append(f"| {seed} | " + " | ".join(f"{x:+.3f}" for x in margins) + f" | {np.mean(margins):+.3f} |")
    means = list(_training_seed_margins(seeds).values())
    out.append("| **mean** | " + " | ".join(f"**{x:+.3f}**" for x in means) + f" | **{np.mean(means):+.3f}** |")
    out += ["", "| target | " + " | ".join(f"F, training seed {name[m]}" for m in methods) + " | F sDTW |",
            "|---|" + "---:|" * (len(methods) + 1)]
    labels = [r["label"] for r in next(iter(seeds.values()))]
    for i, label in enumerate(labels):
        out.append(f"| {label} | " + " | ".join(
            f"{np.mean([rows[i]['prf'][m].f for rows in seeds.values()]):.2f}" for m in methods + ["sDTW"]) + " |")
    other_corpora = "".join(
        f"\n\nOn the {title} corpus the mean search F is " + ", ".join(f"{_mean(rows, m):.3f}" for m in methods)
        + f" for the training seeds {', '.join(name[m] for m in methods)}."
        for key, (title, rows) in results.items()
        if key != "bandai" and all(m in r["prf"] for r in rows for m in methods))
    return f"""## Training seeds of the learned retriever

`tg learned` trains {_LEARNED_ENCODERS} frame encoders from random initial weights (`learned_retriever(seed=k)`
uses the seeds {_ENCODER_SEEDS}; the default is 0, and the other draws share no encoder with it). The same protocol with the encoders of other
training seeds shows how much of its margin over the best peer is the luck of one draw; the
retriever's settings were chosen on the corpora of seeds 1–5 with the default draw, and no seed
is chosen from this table.

{chr(10).join(out)}{other_corpora}"""


def _refreshed_text(refreshed: dict[str, str] | None) -> str:
    if not refreshed:
        return ""
    return "\n" + "\n".join(f"The rows of `{m}` were rerun alone (`--refresh`) on {when}, so its timings are not "
                             f"comparable with the other methods'; every other row is from the full run."
                             for m, when in refreshed.items())


#: where the issue's verdict is decided (benchmarks/heldout_corpora.py), said under this benchmark's five-corpus figure
HELDOUT_POINTER = ("Issue #3's verdict is taken over every Bandai-Namco corpus but the development ones (seeds 0 "
                   "and 6–35, these five among them): [Retrieval vs peers on every held-out "
                   "corpus](results-heldout.md#verdict).")


def write_docs(results: dict, machine: str, sweep: dict | None = None, seeds: dict | None = None,
               refreshed: dict[str, str] | None = None, date: str | None = None) -> None:
    """``docs/results-peers.md`` (everything) and the ``peers`` section of ``docs/results.md``
    (``refreshed``: {method: when its rows were rerun by ``--refresh``}; ``date``: of the full run,
    default today)."""
    from benchmarks._results import write_section

    bandai = results.get("bandai", ("", []))[1]
    met, words = verdict(bandai, seeds)
    today = date or datetime.date.today().isoformat()
    cohort = GestureRetriever.default(**TG_VARIANTS["cohort"])  # the variant, as the table's words state it
    e2e = "\n\n".join(table(title, rows, E2E, peer_methods(rows)) for title, rows in results.values())
    abl = "\n\n".join(table(title, rows, ABLATION, ("MASS-seg", "DTW-seg")) for title, rows in results.values())
    totals = "\n".join(f"- {title}: " + ", ".join(f"{m} {sum(r['time'][m] for r in rows):.0f} s"
                                                   for m in E2E + ABLATION[1:] + tuple(TG_VARIANTS))
                       for title, rows in results.values())
    page = f"""# Retrieval vs query-by-example peers (STUMPY MASS, dtaidistance subsequence DTW)

Generated by `python benchmarks/retrieval_peers.py` on {today} ({machine} at the start: a shared
machine, the other engineers' jobs ran alongside, so wall times are inflated and noisy). Do not edit
by hand: rerun the script (`--quick` for one target per corpus, no files written).{_refreshed_text(refreshed)}

## Verdict on five corpora

{words}

{HELDOUT_POINTER}

Per Bandai-Namco target of seed 0 (tg / tg learned vs the best end-to-end peer): {_losses(bandai)}.

{_summary(results)}

{_reading(results)}

## Protocol

{PROTOCOL}

## End to end

Search-session F (precision / recall) at the CV threshold; margin = F tg − the best of MASS and
sDTW on either input; seconds = wall time per method for the whole target (fit + score + suppress all 6 sessions;
for tg including the DTAK against every other gesture's examples).

{e2e}

## Ablation: kernel only, given torchgesture's segments and prefilter

Same segments, prefilter survivors and suppression for all three; only the score of a segment
differs (tg is the same run as above).

{abl}

## Retriever variants tried (can a principled change widen the margin?)

Search F at the CV threshold, tune CV F in brackets (a variant becomes a default only if it raises
the tune CV F of both corpora; search F confirms): `w=1` = Zhou's step weights (`warp_weight=1.0`),
`w=1 no contrast` = the defaults before warp weight 0, `w=0.5` = half-weight warping steps;
`σ×2`, `σ×4` = the median-rule kernel width times 2 / 4 (`GestureRetriever.default(sigma_factor=...)`);
`σ=0.1` = the paper's width on z-normalised angles, `σ=zhou` = Zhou's adaptive rule (`sigma=0.1` /
`sigma="zhou"`); `+velocity` = the frame velocities (central differences of the unwrapped angles)
appended to the angles as features, z-normalised with them (`velocity=True`); `cohort` = a segment's
median DTAK minus {cohort.cohort_weight:g} × its mean DTAK against {cohort.cohort} random windows of the streams away from the examples
(`cohort={cohort.cohort}`, [cohort normalisation](retrieval.md#cohort-normalisation)). Every variant keeps the other defaults (warp weight 0, contrast on).

{variants_table(results)}

{_sweep_text(results, sweep)}

{_seeds_text(seeds)}

{_training_seeds_text(results, seeds)}

## Timings (wall seconds, summed over the targets)

{totals}
"""
    with atomic_path(ROOT / "docs" / "results-peers.md") as tmp:
        tmp.write_text(page)
    write_section("peers", f"""## Against query-by-example peers (issue #3a)

`python benchmarks/retrieval_peers.py` — details, protocol and per-target tables in
[Retrieval vs peers](results-peers.md). Mean search F at the CV threshold; the peers run end to end
(STUMPY MASS and dtaidistance subsequence DTW on the unreduced z-normalised streams, median over the
examples, exclusion-zone suppression, same threshold CV and F); the ablation gives them
torchgesture's segments and prefilter.

{_summary(results)}

{words}

{HELDOUT_POINTER}""")
    print(f"wrote docs/results-peers.md and the 'peers' section of docs/results.md (goal {'met' if met else 'not met'})")


if __name__ == "__main__":
    main()
