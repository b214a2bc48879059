"""Does weighing the DTAK frame kernel's dimensions by their consistency in the examples help?

``GestureRetriever.default()`` against ``GestureRetriever.default(dim_weights="consistency")``
(:func:`~torchgesture.dtak.consistency_weights`), each with contrast on (the default) and off, on
the Bandai-Namco corpora of several seeds (real mocap, the 6 hand targets) and on synthetic
corpora of several seeds (the 5 gestures). The protocol is the peers benchmark's
(``benchmarks/retrieval_peers.py``): threshold by 3-fold CV on the tune sessions, F on the search
sessions under the paper's overlap rule; on Bandai-Namco the two end-to-end peers (STUMPY MASS,
subsequence DTW) are scored in the same run, so the margin over the better one is reported too.

    python benchmarks/dim_weights.py                      # Bandai seeds 0-15, synthetic 1-4 -> docs/retrieval.md
    python benchmarks/dim_weights.py --bandai-seeds 0 --synthetic-seeds '' --no-write   # a quick look
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import retrieval_peers as rp
from _results import ROOT, write_section

from torchgesture.io.annotations import read_csv
from torchgesture.retrieval import GestureRetriever, candidate_spans

#: The torchgesture settings measured: ``(dim_weights, contrast)`` → the name in the tables.
SETTINGS = {(None, True): "tg", ("consistency", True): "tg weighted", (None, False): "tg no contrast",
            ("consistency", False): "tg weighted, no contrast"}
TG = tuple(SETTINGS.values())
PAGE = ROOT / "docs" / "retrieval.md"


def tg_rows(corpus: Path, label: str, region: str, tune: list[str], search: list[str]) -> dict[str, list[float]]:
    """``{method: [tune CV F, search F]}`` for the four torchgesture settings, and the fitted plain retriever."""
    truth = read_csv(corpus / "truth.csv")
    names = tune + search
    fitted = {w: GestureRetriever.default(dim_weights=w).fit(corpus, corpus / "examples.csv", label, region)
              for w in (None, "consistency")}
    out = {}
    for (weights, contrast), name in SETTINGS.items():
        scores = {n: fitted[weights].score_session(n, contrast=contrast) for n in names}
        cands = {n: candidate_spans(scores[n], contrast=contrast) for n in names}
        tune_prf, search_prf, _ = rp.protocol(cands, {n: scores[n].duration for n in names}, truth, label,
                                              tune, search)
        out[name] = [tune_prf.f, search_prf.f]
    return out, fitted[None]


def peer_rows(corpus: Path, label: str, base: GestureRetriever, tune: list[str], search: list[str]) -> dict:
    """MASS and sDTW end to end, on the retriever's z-normalised streams (as ``retrieval_peers``)."""
    truth = read_csv(corpus / "truth.csv")
    names = tune + search
    streams, durations, examples = rp.peer_inputs(base, names)
    out = {}
    for method, find in (("MASS", rp.mass_candidates), ("sDTW", rp.sdtw_candidates)):
        cands = {n: find(n, label, streams[n][0].double().numpy(), streams[n][1], examples) for n in names}
        tune_prf, search_prf, _ = rp.protocol(cands, durations, truth, label, tune, search)
        out[method] = [tune_prf.f, search_prf.f]
    return out


def bandai(seeds: list[int], work: Path, root: str, peers: bool) -> dict[int, list[dict]]:
    from torchgesture.datasets.bandai import build_bandai_corpus

    out = {}
    for seed in seeds:
        corpus = work / f"bandai-seed{seed}"
        if not (corpus / "truth.csv").exists():
            build_bandai_corpus(corpus, root, seed=seed)
        tune, search = rp._bandai_split(corpus)
        rows = []
        for label in rp.BANDAI_TARGETS:
            t0 = time.perf_counter()
            row, plain = tg_rows(corpus, label, "hands", tune, search)
            if peers:
                with rp._one_numba_thread():
                    row.update(peer_rows(corpus, label, plain, tune, search))
            rows.append({"label": label, **row})
            print(f"bandai seed {seed} {label}: " + ", ".join(f"{m} {v[1]:.2f}" for m, v in row.items())
                  + f" ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
        out[seed] = rows
    return out


def synthetic(seeds: list[int], work: Path, minutes: float) -> dict[int, list[dict]]:
    from torchgesture.datasets.synthetic import make_corpus, read_splits

    out = {}
    for seed in seeds:
        corpus = work / f"synthetic-{minutes:g}min-seed{seed}"
        if not (corpus / "truth.csv").exists():
            make_corpus(corpus, minutes=minutes, seed=seed, overwrite=True)
        splits = read_splits(corpus / "splits.csv")
        tune = sorted(n for n, s in splits.items() if s == "tune")
        search = sorted(n for n, s in splits.items() if s == "search")
        rows = []
        for label, region in rp.SYNTH_TARGETS:
            row, _ = tg_rows(corpus, label, region, tune, search)
            rows.append({"label": label, **row})
            print(f"synthetic seed {seed} {label}: " + ", ".join(f"{m} {v[1]:.2f}" for m, v in row.items()),
                  file=sys.stderr, flush=True)
        out[seed] = rows
    return out


def _mean(rows: list[dict], method: str, i: int = 1) -> float:
    return float(np.mean([r[method][i] for r in rows]))


def seeds_table(seeds: dict[int, list[dict]], peers: bool) -> str:
    methods = TG + (rp.PEERS if peers else ())
    head = "| corpus seed | " + " | ".join(f"F {m}" for m in methods)
    head += " | margin tg / tg weighted |" if peers else " |"
    lines = [head, "|---|" + "---|" * (len(methods) + peers)]
    cols = {m: [] for m in methods}
    margins = {"tg": [], "tg weighted": []}
    for seed, rows in sorted(seeds.items()):
        for m in methods:
            cols[m].append(_mean(rows, m))
        line = f"| {seed} | " + " | ".join(f"{cols[m][-1]:.3f}" for m in methods)
        if peers:
            best = max(cols[p][-1] for p in rp.PEERS)
            for m, values in margins.items():
                values.append(cols[m][-1] - best)
            line += f" | {margins['tg'][-1]:+.3f} / {margins['tg weighted'][-1]:+.3f}"
        lines.append(line + " |")
    line = "| **mean ± sd** | " + " | ".join(f"**{np.mean(cols[m]):.3f}** ± {np.std(cols[m]):.3f}" for m in methods)
    if peers:
        line += f" | {np.mean(margins['tg']):+.3f} / **{np.mean(margins['tg weighted']):+.3f}**"
    lines.append(line + " |")
    tune = " | ".join(f"{np.mean([_mean(rows, m, 0) for rows in seeds.values()]):.3f}" for m in methods)
    lines.append(f"| tune CV F, mean | {tune} |" + (" |" if peers else ""))
    better = sum(a > b + 1e-12 for a, b in zip(cols["tg weighted"], cols["tg"]))
    worse = sum(a < b - 1e-12 for a, b in zip(cols["tg weighted"], cols["tg"]))
    labels = [r["label"] for r in next(iter(seeds.values()))]
    verdict = f"Weighted better than unweighted (contrast on) on {better} of {len(seeds)} corpora, worse on {worse}."
    lines += ["", verdict, "", "| target | " + " | ".join(f"F {m}" for m in methods) + " |",
              "|---|" + "---|" * len(methods)]
    for i, label in enumerate(labels):
        lines.append(f"| {label} | " + " | ".join(
            f"{np.mean([rows[i][m][1] for rows in seeds.values()]):.2f}" for m in methods) + " |")
    return "\n".join(lines)


def _seeds(text: str) -> list[int]:
    return rp._seed_list(text) if text else []


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bandai-seeds", type=_seeds, default="0-15", metavar="A-B|A,B,...")
    p.add_argument("--synthetic-seeds", type=_seeds, default="1-4", metavar="A-B|A,B,...")
    p.add_argument("--minutes", type=float, default=10.0, help="synthetic corpus length")
    p.add_argument("--work", type=Path, default=Path("/tmp/torchgesture-peers"),
                   help="where the corpora are built (kept between runs; shared with retrieval_peers.py)")
    p.add_argument("--bandai-root", default=os.environ.get("TORCHGESTURE_DATA", str(ROOT.parent / "shared" / "data"))
                   + "/bandai-namco")
    p.add_argument("--no-peers", action="store_true", help="skip MASS and sDTW on the Bandai-Namco corpora")
    p.add_argument("--no-write", action="store_true", help="print only; do not rewrite docs/retrieval.md")
    args = p.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)  # small per-session ops; the peers pin numba to one thread as well
    machine = rp.machine_description()
    t0 = time.perf_counter()
    parts = []
    if args.bandai_seeds:
        rows = bandai(args.bandai_seeds, args.work, args.bandai_root, not args.no_peers)
        parts.append(f"**Bandai-Namco** (6 hand targets; seeds {rp._seed_names(rows)}; "
                     f"mean search F per corpus):\n\n{seeds_table(rows, not args.no_peers)}")
    if args.synthetic_seeds:
        rows = synthetic(args.synthetic_seeds, args.work, args.minutes)
        parts.append(f"**Synthetic** ({args.minutes:g} min, the 5 gestures; seeds {rp._seed_names(rows)}):\n\n"
                     f"{seeds_table(rows, False)}")
    text = "\n\n".join(parts) + (f"\n\n*Generated by `python benchmarks/dim_weights.py` on {machine}, "
                                 f"{time.strftime('%Y-%m-%d')}, {time.perf_counter() - t0:.0f} s.*")
    print(text)
    if not args.no_write and args.bandai_seeds and args.synthetic_seeds:
        write_section("dim-weights", text, PAGE)


if __name__ == "__main__":
    main()
