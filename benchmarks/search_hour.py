"""End-to-end search time: one gesture in one hour of 120 fps head motion (the issue's ≤ 30 s goal).

Builds a 60-minute synthetic head-only corpus at 120 fps (NPZ sessions, no audio) in a temporary
directory, then times ``GestureRetriever.default().fit(...)`` + ``.retrieve()`` for one gesture —
z-normalisation, LBG-VQ reduction of every session, segmentation, prefilter, batched DTAK, NMS and
the examples-only threshold: everything a user waits for.

    python benchmarks/search_hour.py [--minutes 60] [--fps 120] [--gesture nod]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch

from torchgesture.datasets.synthetic import generate_corpus
from torchgesture.io.npz import write_npz
from torchgesture.retrieval import GestureRetriever


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--fps", type=float, default=120.0)
    parser.add_argument("--gesture", default="nod", choices=("nod", "shake"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores")
    began = time.perf_counter()
    corpus = generate_corpus(args.minutes, args.seed, fps=args.fps, audio=False, session_minutes=5.0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for s in corpus.sessions:
            write_npz(root / f"{s.name}.npz", {"head": torch.from_numpy(s.head)}, args.fps)
        frames = sum(s.head.shape[0] for s in corpus.sessions)
        print(f"corpus: {len(corpus.sessions)} sessions, {frames} frames ({frames / args.fps / 60:.1f} min at "
              f"{args.fps:g} fps), built in {time.perf_counter() - began:.1f} s")
        examples = [e for e in corpus.examples if e.label == args.gesture]
        start = time.perf_counter()
        retriever = GestureRetriever.default().fit(root, examples, args.gesture, "head")
        fitted = time.perf_counter()
        detections = retriever.retrieve()
        done = time.perf_counter()
    print(f"fit {fitted - start:.1f} s + retrieve {done - fitted:.1f} s = {done - start:.1f} s end to end "
          f"for {len(examples)} examples, {len(detections)} detections "
          f"({retriever.kept_fraction():.1%} of frames kept); goal <= 30 s")


if __name__ == "__main__":
    main()
