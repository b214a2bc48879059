"""Does a frame encoder trained through soft DTAK raise retrieval F over raw angles?

For every target gesture of two corpora — real Bandai-Namco streams (joined clips,
:func:`torchgesture.datasets.bandai.build_bandai_corpus`: waves, bye, byebye, guide against walks,
bows, ...) and the synthetic corpus (``make-corpus``) — two retrievers run the same protocol:

- *plain*: ``GestureRetriever.default(contrast=...)`` (σ = the median rule on the examples);
- *encoded*: the same retriever, fitted the same way, whose aligner is replaced by an
  :class:`~torchgesture.models.encoder.EncodedAligner` (``attach_encoder``) with a
  :class:`~torchgesture.models.encoder.FrameEncoder` trained (``train_encoder``) from the
  target's examples against random prefilter-passing candidate windows of every session (the
  windows overlapping the target's own examples left out: no other label is used) and, with
  contrast on, the contrasted gestures' examples as hard negatives.

Both fit the threshold by 3-fold cross-validation on the tune sessions and are scored (P/R/F,
the paper's overlap rule) on the search sessions, which are held out from the examples and the
threshold. Prints a markdown table per corpus and the mean F.

    python benchmarks/learned_retrieval.py --quick      # 2 + 2 targets, 150 steps
    python benchmarks/learned_retrieval.py              # every target, 300 steps
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchgesture.evaluate import precision_recall_f
from torchgesture.io.annotations import read_csv
from torchgesture.models.encoder import DEFAULT_SIGMA, attach_encoder, negative_windows, train_encoder
from torchgesture.retrieval import GestureRetriever

BANDAI_TARGETS = ["wave_both", "wave_left", "wave_right", "bye", "byebye", "guide"]
SYNTH_TARGETS = [("shake", "head"), ("nod", "head"), ("so_what", "hands"), ("to_fro", "hands"), ("regress", "hands")]


def evaluate(r: GestureRetriever, truth_csv: Path, truth, label: str, tune: list[str], search: list[str]):
    fit = r.fit_threshold(truth_csv, sessions=tune)
    det = r.retrieve(search)
    return fit.test, precision_recall_f(det, truth, label, search)


def run_target(corpus: Path, examples_csv: Path, truth_csv: Path, label: str, region: str, tune: list[str],
               search: list[str], contrast: bool, args) -> dict:
    truth = read_csv(truth_csv)
    t0 = time.perf_counter()
    plain = GestureRetriever.default(contrast=contrast).fit(corpus, examples_csv, label, region)
    tune_plain, search_plain = evaluate(plain, truth_csv, truth, label, tune, search)
    t_plain = time.perf_counter() - t0

    t0 = time.perf_counter()
    enc_r = GestureRetriever.default(contrast=contrast).fit(corpus, examples_csv, label, region)
    streams, windows = negative_windows(enc_r)
    hard = [f[i, :n] for f, lens in enc_r.contrast_frames_.values() for i, n in enumerate(lens.tolist())]
    t1 = time.perf_counter()
    encoder, module = train_encoder(enc_r.example_frames_, enc_r.example_lengths_, streams, windows=windows,
                                    hard_negatives=hard, steps=args.steps, dim=args.dim, sigma=args.sigma,
                                    gamma=args.gamma, scale=args.scale, noise=args.noise,
                                    temperature=args.temperature, seed=args.seed, progress=args.progress, return_module=True)
    t_train = time.perf_counter() - t1
    attach_encoder(enc_r, encoder, sigma=args.sigma)
    tune_enc, search_enc = evaluate(enc_r, truth_csv, truth, label, tune, search)
    first, last = module.history[0], module.history[-1]
    return {"label": label, "region": region, "n_examples": len(plain.examples_),
            "n_truth": search_plain.n_truth, "plain": search_plain, "encoded": search_enc,
            "tune_plain": tune_plain.f, "tune_encoded": tune_enc.f, "loss": (first[0], last[0]),
            "t_plain": t_plain, "t_encoded": time.perf_counter() - t0, "t_train": t_train}


def table(rows: list[dict], title: str) -> str:
    out = [f"### {title}", "",
           ("| target | region | search truth | plain P / R / F | encoded P / R / F | ΔF | tune CV F plain → encoded "
            "| loss first → last | train s | plain s | encoded s |"),
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p, e = r["plain"], r["encoded"]
        out.append(f"| {r['label']} | {r['region']} | {r['n_truth']} | {p.precision:.2f} / {p.recall:.2f} / {p.f:.2f} "
                   f"| {e.precision:.2f} / {e.recall:.2f} / {e.f:.2f} | {e.f - p.f:+.2f} "
                   f"| {r['tune_plain']:.2f} → {r['tune_encoded']:.2f} | {r['loss'][0]:.3f} → {r['loss'][1]:.3f} "
                   f"| {r['t_train']:.0f} | {r['t_plain']:.0f} | {r['t_encoded']:.0f} |")
    if rows:
        mp = sum(r["plain"].f for r in rows) / len(rows)
        me = sum(r["encoded"].f for r in rows) / len(rows)
        wins = sum(r["encoded"].f > r["plain"].f for r in rows)
        losses = sum(r["encoded"].f < r["plain"].f for r in rows)
        out += ["", (f"Mean search F: plain {mp:.3f}, encoded {me:.3f} (Δ {me - mp:+.3f}; encoded better on {wins}, "
                     f"worse on {losses} of {len(rows)} targets).")]
    return "\n".join(out)


def bandai(work: Path, args) -> list[dict]:
    from torchgesture.datasets.bandai import build_bandai_corpus

    root = Path(args.bandai_root)
    if not root.is_dir():
        print(f"skipping Bandai-Namco: {root} not found", file=sys.stderr)
        return []
    corpus = work / "bandai"
    if not (corpus / "truth.csv").exists():
        build_bandai_corpus(corpus, root, n_examples=5, seed=0, progress=args.progress)
    names = sorted(p.stem for p in corpus.glob("bandai_*.npz"))
    tune = [n for n in names if n.startswith("bandai_tune")]
    search = [n for n in names if n.startswith("bandai_search")]
    targets = BANDAI_TARGETS[:: 3] if args.quick else BANDAI_TARGETS
    targets = [t for t in targets if args.targets is None or t in args.targets]
    rows = []
    for label in targets:
        rows.append(run_target(corpus, corpus / "examples.csv", corpus / "truth.csv", label, "hands", tune, search,
                               contrast=True, args=args))
        print(f"bandai {label}: plain F {rows[-1]['plain'].f:.2f}, encoded F {rows[-1]['encoded'].f:.2f}", file=sys.stderr)
    return rows


def synthetic(work: Path, args) -> list[dict]:
    from torchgesture.datasets.synthetic import make_corpus, read_splits

    corpus = work / f"synthetic-{args.minutes:g}min-seed{args.seed}"
    if not (corpus / "truth.csv").exists():
        make_corpus(corpus, minutes=args.minutes, seed=args.seed, overwrite=True, progress=args.progress)
    splits = read_splits(corpus / "splits.csv")
    tune = sorted(n for n, s in splits.items() if s == "tune")
    search = sorted(n for n, s in splits.items() if s == "search")
    targets = SYNTH_TARGETS[1:4:2] if args.quick else SYNTH_TARGETS
    targets = [t for t in targets if args.targets is None or t[0] in args.targets]
    rows = []
    for label, region in targets:
        rows.append(run_target(corpus, corpus / "examples.csv", corpus / "truth.csv", label, region, tune, search,
                               contrast=True, args=args))
        print(f"synthetic {label}: plain F {rows[-1]['plain'].f:.2f}, encoded F {rows[-1]['encoded'].f:.2f}",
              file=sys.stderr)
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="two targets per corpus, 150 training steps, 6-minute synthetic corpus")
    p.add_argument("--work", type=Path, default=None, help="where the corpora are built (default: a temporary folder)")
    p.add_argument("--bandai-root", default=os.environ.get("TORCHGESTURE_DATA", str(ROOT.parent / "shared" / "data"))
                   + "/bandai-namco")
    p.add_argument("--minutes", type=float, default=None, help="synthetic corpus length (default 10, quick 6)")
    p.add_argument("--steps", type=int, default=None, help="training steps (default 300, quick 150)")
    p.add_argument("--dim", type=int, default=12)
    p.add_argument("--sigma", type=float, default=DEFAULT_SIGMA)
    p.add_argument("--gamma", type=float, default=0.05)
    p.add_argument("--scale", type=float, default=0.0)
    p.add_argument("--noise", type=float, default=0.0)
    p.add_argument("--temperature", type=float, default=0.05)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--corpora", nargs="+", default=["bandai", "synthetic"], choices=["bandai", "synthetic"])
    p.add_argument("--targets", nargs="+", default=None, help="only these target labels")
    p.add_argument("--progress", action="store_true", help="progress bars (training, corpus building)")
    args = p.parse_args(argv)
    args.minutes = args.minutes if args.minutes is not None else (6.0 if args.quick else 10.0)
    args.steps = args.steps if args.steps is not None else (150 if args.quick else 300)
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} logical cores, load average "
              f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}; torch {torch.__version__}; "
              f"steps {args.steps}, dim {args.dim}, sigma {args.sigma:g}, gamma {args.gamma:g}, seed {args.seed}\n")
        for name in args.corpora:
            rows = bandai(work, args) if name == "bandai" else synthetic(work, args)
            title = ("Bandai-Namco (real mocap, hands, contrast on)" if name == "bandai"
                     else f"Synthetic ({args.minutes:g} min, seed {args.seed}, contrast on)")
            if rows:
                print(table(rows, title) + "\n")


if __name__ == "__main__":
    main()
