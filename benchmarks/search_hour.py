"""End-to-end search time: one gesture in one hour of 120 fps head motion (the issue's ≤ 30 s goal).

Builds a 60-minute synthetic head-only corpus at 120 fps (NPZ sessions, no audio) in a temporary
directory, then times ``GestureRetriever.default().fit(...)`` + ``.retrieve()`` for one gesture —
z-normalisation, LBG-VQ reduction of every session, segmentation, prefilter, batched DTAK, NMS and
the examples-only threshold: everything a user waits for, the first calls' imports and the loading
of the compiled kernels included. It prints the wall time, the process CPU time (user + sys) and a
per-stage breakdown (wall time inside each stage's function; "other" is the rest: imports, kernel
loading, Python glue), and the load average before and after.

    python benchmarks/search_hour.py [--minutes 60] [--fps 120] [--gesture nod]
"""
from __future__ import annotations

import argparse
import functools
import os
import tempfile
import time
from pathlib import Path

import torch

from torchgesture import retrieval
from torchgesture.datasets.synthetic import generate_corpus
from torchgesture.io.npz import write_npz
from torchgesture.retrieval import GestureRetriever


def _timed(totals: dict[str, list[float]], stage: str, fn):
    """``fn`` wrapped to add its wall and process CPU time to ``totals[stage]``."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t, c = time.perf_counter(), time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            acc = totals.setdefault(stage, [0.0, 0.0])
            acc[0] += time.perf_counter() - t
            acc[1] += time.process_time() - c
    return wrapper


def instrument(retriever: GestureRetriever, totals: dict[str, list[float]]) -> None:
    """Time the stages of ``retriever`` (its instance methods and modules) into ``totals``. The
    stages do not nest: reading is ``_read``, reduction the reducer's ``forward`` only, and so on."""
    retriever._read = _timed(totals, "read NPZ", retriever._read)
    retriever.normalizer.fit = _timed(totals, "z-norm fit", retriever.normalizer.fit)
    retriever.reducer.forward = _timed(totals, "LBG-VQ reduction", retriever.reducer.forward)
    retriever.segmenter.forward = _timed(totals, "segmentation", retriever.segmenter.forward)
    retriever._passed = _timed(totals, "prefilter", retriever._passed)
    retriever._aggregate_dtak = _timed(totals, "multi-scale DTAK + median", retriever._aggregate_dtak)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--fps", type=float, default=120.0)
    parser.add_argument("--gesture", default="nod", choices=("nod", "shake"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores; "
          f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    began = time.perf_counter()
    corpus = generate_corpus(args.minutes, args.seed, fps=args.fps, audio=False, session_minutes=5.0)
    totals: dict[str, list[float]] = {}
    # module-level functions the retriever calls: NMS (candidate_spans) and the examples' scores
    for name, stage in (("candidate_spans", "NMS (candidate_spans)"), ("loo_scores", "leave-one-out scores")):
        setattr(retrieval, name, _timed(totals, stage, getattr(retrieval, name)))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for s in corpus.sessions:
            write_npz(root / f"{s.name}.npz", {"head": torch.from_numpy(s.head)}, args.fps)
        frames = sum(s.head.shape[0] for s in corpus.sessions)
        print(f"corpus: {len(corpus.sessions)} sessions, {frames} frames ({frames / args.fps / 60:.1f} min at "
              f"{args.fps:g} fps), built in {time.perf_counter() - began:.1f} s")
        examples = [e for e in corpus.examples if e.label == args.gesture]
        retriever = GestureRetriever.default()
        instrument(retriever, totals)
        cpu0, start = time.process_time(), time.perf_counter()
        retriever.fit(root, examples, args.gesture, "head")
        fitted = time.perf_counter()
        detections = retriever.retrieve()
        done, cpu = time.perf_counter(), time.process_time() - cpu0
    wall = done - start
    print(f"fit {fitted - start:.1f} s + retrieve {done - fitted:.1f} s = {wall:.1f} s end to end "
          f"for {len(examples)} examples, {len(detections)} detections "
          f"({retriever.kept_fraction():.1%} of frames kept); goal <= 30 s")
    print(f"process CPU time (user + sys) {cpu:.1f} s = {cpu / wall:.2f} x wall")
    totals["other"] = [wall - sum(t for t, _ in totals.values()), cpu - sum(c for _, c in totals.values())]
    print(f"  {'stage':28s} {'wall':>8s} {'share':>6s} {'CPU':>8s}")
    for stage, (t, c) in sorted(totals.items(), key=lambda kv: -kv[1][0]):
        print(f"  {stage:28s} {t:6.2f} s {t / wall:6.1%} {c:6.2f} s")
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
