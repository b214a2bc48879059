"""Retrieval F of torchgesture's detector against two query-by-example peers, under one protocol.

Every method scores the *same* candidate segments: the retriever's own reduced, z-normalised
streams (``Reduction.frames``), its multi-scale segments and the segments its one-class prefilter
passes (``SessionScores.passed``); only the ``(S, L)`` score matrix differs (higher = more similar,
NaN = not a candidate). The matrix then goes through the same suppression
(:func:`~torchgesture.retrieval.candidate_spans`, per window then over the union, contrast off),
the same 3-fold threshold CV on the tune sessions (:func:`~torchgesture.retrieval.fit_threshold`)
and the same F (paper's overlap rule) on the held-out search sessions.

Methods:

- ``tg``: ``GestureRetriever.default()`` — median DTAK, σ = the median rule (the default);
- ``tg σ=0.1``: ``GestureRetriever.default(sigma=0.1)`` — the paper's kernel width;
- ``MASS`` (STUMPY): each reduced example ``(n_e, D)`` is linearly resampled to every segment
  length ``l``; ``stumpy.mass`` gives its z-normalised Euclidean distance profile per dimension,
  the profiles are summed over dimensions and divided by ``sqrt(l)`` (the distance of a length-l
  window grows as ``sqrt(l)``); segment ``(s, l)`` scores ``-median_e profile_e,l[starts[s]]``.
  Resampling makes the distance exact for every (start, length), so no neighbourhood search is
  needed;
- ``DTW`` (dtaidistance, C): ``d = dtw_ndim.distance(stream[s:s+l], example_e, use_c=True)``
  (Euclidean frame cost, sqrt of the summed squared costs along the path) for every passed
  segment; segment score ``-median_e d² / (l + n_e)`` (the squared cost per step of the longest
  possible path, so lengths compare).

    python benchmarks/retrieval_peers.py --quick     # 1 Bandai target + 1 synthetic gesture
    python benchmarks/retrieval_peers.py             # 6 Bandai targets + 5 synthetic gestures
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchgesture.evaluate import PRF, precision_recall_f  # noqa: E402
from torchgesture.io.annotations import read_csv  # noqa: E402
from torchgesture.retrieval import (GestureRetriever, SessionScores, apply_threshold,  # noqa: E402
                                    candidate_spans, fit_threshold)

BANDAI_TARGETS = ["wave_both", "wave_left", "wave_right", "bye", "byebye", "guide"]
SYNTH_TARGETS = [("nod", "head"), ("shake", "head"), ("so_what", "hands"), ("to_fro", "hands"), ("regress", "hands")]
METHODS = ("tg", "tg σ=0.1", "MASS", "DTW")


def _examples(r: GestureRetriever) -> list[np.ndarray]:
    return [r.example_frames_[i, :n].double().numpy() for i, n in enumerate(r.example_lengths_.tolist())]


def _resample(x: np.ndarray, n: int) -> np.ndarray:
    """``(m, D)`` → ``(n, D)`` by linear interpolation along time."""
    src = np.linspace(0.0, 1.0, len(x))
    dst = np.linspace(0.0, 1.0, n)
    return np.stack([np.interp(dst, src, x[:, d]) for d in range(x.shape[1])], 1)


def mass_scores(sc: SessionScores, examples: list[np.ndarray]) -> torch.Tensor:
    """``(S, L)``: −median over examples of the per-dimension-summed MASS distance / sqrt(l)."""
    import stumpy

    stream = sc.reduction.frames.double().numpy()
    seg = sc.segmentation
    starts = seg.starts.numpy()
    out = torch.full(sc.passed.shape, torch.nan, dtype=torch.float64)
    for li, l in enumerate(seg.lengths.tolist()):
        rows = np.flatnonzero(sc.passed[:, li].numpy() & (starts + l <= len(stream)))
        if not len(rows):
            continue
        dist = np.zeros((len(examples), len(stream) - l + 1))
        for e, ex in enumerate(examples):
            q = _resample(ex, l)
            for d in range(stream.shape[1]):
                # a constant window or query has no z-normalised shape: the largest distance
                dist[e] += np.nan_to_num(stumpy.mass(q[:, d], stream[:, d]), nan=2 * np.sqrt(l), posinf=2 * np.sqrt(l))
        out[rows, li] = torch.from_numpy(-np.median(dist[:, starts[rows]], 0) / np.sqrt(l))
    return out


def dtw_scores(sc: SessionScores, examples: list[np.ndarray]) -> torch.Tensor:
    """``(S, L)``: −median over examples of DTW² / (l + n_e), on the passed segments only."""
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


def protocol(scores: dict[str, SessionScores], matrices: dict[str, torch.Tensor] | None, truth, label: str,
             tune: list[str], search: list[str]) -> tuple[PRF, PRF, float]:
    """CV threshold on ``tune``, F on ``search``: (tune CV PRF, search PRF, threshold)."""
    def cands(name):
        return candidate_spans(scores[name], contrast=False, score=None if matrices is None else matrices[name])

    tune_c = [c for n in tune for c in cands(n)]
    target = [s for s in truth if s.label == label and s.session in set(tune)]
    fit = fit_threshold(tune_c, target, {n: scores[n].duration for n in tune})
    det = [d for n in search for d in apply_threshold(cands(n), fit.threshold)]
    return fit.test, precision_recall_f(det, truth, label, search), fit.threshold


def run_target(corpus: Path, label: str, region: str, tune: list[str], search: list[str]) -> dict:
    truth = read_csv(corpus / "truth.csv")
    names = tune + search
    row = {"label": label, "prf": {}, "tune": {}, "time": {}}
    base = None
    for method, sigma in (("tg", "median"), ("tg σ=0.1", 0.1)):
        t0 = time.perf_counter()
        r = GestureRetriever.default(sigma=sigma).fit(corpus, corpus / "examples.csv", label, region)
        scores = {n: r.score_session(n, contrast=False) for n in names}
        row["time"][method] = time.perf_counter() - t0
        row["tune"][method], row["prf"][method], _ = protocol(scores, None, truth, label, tune, search)
        base = base or (r, scores)
    r, scores = base
    examples = _examples(r)
    for method, fn in (("MASS", mass_scores), ("DTW", dtw_scores)):
        t0 = time.perf_counter()
        mats = {n: fn(scores[n], examples) for n in names}
        row["time"][method] = time.perf_counter() - t0
        row["tune"][method], row["prf"][method], _ = protocol(scores, mats, truth, label, tune, search)
    row["n_truth"] = row["prf"]["tg"].n_truth
    row["candidates"] = sum(int(scores[n].passed.sum()) for n in names)
    return row


def table(corpus: str, rows: list[dict]) -> str:
    out = ["| corpus | gesture | search truth | F tg (P / R) | F tg σ=0.1 | F MASS | F DTW | margin tg − best peer "
           "| tune CV F tg / MASS / DTW | seconds tg / σ=0.1 / MASS / DTW |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p, f = r["prf"], {m: r["prf"][m].f for m in METHODS}
        margin = f["tg"] - max(f["MASS"], f["DTW"])
        t = r["time"]
        out.append(f"| {corpus} | {r['label']} | {r['n_truth']} | {f['tg']:.2f} ({p['tg'].precision:.2f} / "
                   f"{p['tg'].recall:.2f}) | {f['tg σ=0.1']:.2f} | {f['MASS']:.2f} | {f['DTW']:.2f} | {margin:+.2f} "
                   f"| {r['tune']['tg'].f:.2f} / {r['tune']['MASS'].f:.2f} / {r['tune']['DTW'].f:.2f} "
                   f"| {t['tg']:.0f} / {t['tg σ=0.1']:.0f} / {t['MASS']:.0f} / {t['DTW']:.0f} |")
    if rows:
        mean = {m: float(np.mean([r["prf"][m].f for r in rows])) for m in METHODS}
        margin = mean["tg"] - max(mean["MASS"], mean["DTW"])
        tt = {m: sum(r["time"][m] for r in rows) for m in METHODS}
        out.append(f"| {corpus} | **mean** | | **{mean['tg']:.3f}** | {mean['tg σ=0.1']:.3f} | {mean['MASS']:.3f} "
                   f"| {mean['DTW']:.3f} | {margin:+.3f} | | {tt['tg']:.0f} / {tt['tg σ=0.1']:.0f} / {tt['MASS']:.0f} "
                   f"/ {tt['DTW']:.0f} |")
    return "\n".join(out)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="one Bandai target (wave_right) and one synthetic gesture (nod)")
    p.add_argument("--work", type=Path, default=Path("/tmp/torchgesture-peers"),
                   help="where the corpora are built (kept between runs)")
    p.add_argument("--bandai-root", default=os.environ.get("TORCHGESTURE_DATA", str(ROOT.parent / "shared" / "data"))
                   + "/bandai-namco")
    p.add_argument("--minutes", type=float, default=10.0, help="synthetic corpus length")
    p.add_argument("--seed", type=int, default=1, help="synthetic corpus seed")
    p.add_argument("--corpora", nargs="+", default=["bandai", "synthetic"], choices=["bandai", "synthetic"])
    p.add_argument("--targets", nargs="+", default=None, help="only these target labels")
    args = p.parse_args(argv)
    from torchgesture.datasets.bandai import build_bandai_corpus
    from torchgesture.datasets.synthetic import make_corpus, read_splits

    args.work.mkdir(parents=True, exist_ok=True)
    import stumpy

    stumpy.mass(np.arange(4.0), np.sin(np.arange(64.0)))  # compile numba now, not inside the first timing
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} logical cores, load average "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}; torch {torch.__version__}\n")
    for name in args.corpora:
        if name == "bandai":
            corpus = args.work / "bandai"
            if not Path(args.bandai_root).is_dir():
                print(f"skipping Bandai-Namco: {args.bandai_root} not found", file=sys.stderr)
                continue
            if not (corpus / "truth.csv").exists():
                build_bandai_corpus(corpus, args.bandai_root, seed=0)
            stems = sorted(q.stem for q in corpus.glob("bandai_*.npz"))
            tune = [n for n in stems if n.startswith("bandai_tune")]
            search = [n for n in stems if n.startswith("bandai_search")]
            targets = [(t, "hands") for t in (["wave_right"] if args.quick else BANDAI_TARGETS)]
        else:
            corpus = args.work / f"synthetic-{args.minutes:g}min-seed{args.seed}"
            if not (corpus / "truth.csv").exists():
                make_corpus(corpus, minutes=args.minutes, seed=args.seed, overwrite=True)
            splits = read_splits(corpus / "splits.csv")
            tune = sorted(n for n, s in splits.items() if s == "tune")
            search = sorted(n for n, s in splits.items() if s == "search")
            targets = SYNTH_TARGETS[:1] if args.quick else SYNTH_TARGETS
        targets = [t for t in targets if args.targets is None or t[0] in args.targets]
        rows = []
        for label, region in targets:
            rows.append(run_target(corpus, label, region, tune, search))
            f = {m: rows[-1]["prf"][m].f for m in METHODS}
            print(f"{name} {label}: " + ", ".join(f"{m} F {v:.2f}" for m, v in f.items())
                  + f" ({rows[-1]['candidates']} passed segments)", file=sys.stderr, flush=True)
        print(table("Bandai-Namco" if name == "bandai" else f"synthetic {args.minutes:g} min seed {args.seed}", rows)
              + "\n", flush=True)


if __name__ == "__main__":
    main()
