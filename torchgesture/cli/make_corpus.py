"""Write a synthetic corpus with ground truth: motion (BVH), speech (WAV), ELAN tiers and CSVs.

Sessions of about --session-minutes share --minutes; the same --seed gives the same files, byte
for byte. Files: NAME.bvh, NAME.wav, NAME.eaf per session, and examples.csv, truth.csv,
discourse.csv, splits.csv and README.md. See docs/synthetic-corpus.md.

example:
  torchgesture make-corpus data/synthetic --minutes 10 --seed 0
"""
from __future__ import annotations

import sys

from ._args import count, positive

NAME = "make-corpus"
HELP = "write a synthetic corpus (motion, speech, gesture and discourse ground truth)"


def add_arguments(parser) -> None:
    parser.add_argument("out_dir", help="output directory (created; must be empty unless --overwrite)")
    parser.add_argument("--minutes", type=positive, default=10.0, help="total length in minutes (default 10)")
    parser.add_argument("--seed", type=count, default=0, help="random seed (default 0)")
    parser.add_argument("--fps", type=positive, default=30.0, help="motion frame rate (default 30; the paper's is 120)")
    parser.add_argument("--session-minutes", type=positive, default=1.5,
                        help="mean session length in minutes; each is drawn within ±33%% (default 1.5)")
    parser.add_argument("--relation-strength", type=float, default=1.0,
                        help="exponent of the planted gesture/discourse relation; 0 = none (default 1)")
    parser.add_argument("--sample-rate", type=count, default=16000, help="audio sample rate in Hz (default 16000)")
    parser.add_argument("--f0-range", type=positive, nargs=2, default=(90.0, 160.0), metavar=("LOW", "HIGH"),
                        help="F0 range of the voice in Hz (default 90 160)")
    parser.add_argument("--examples-per-gesture", type=count, default=8,
                        help="example clips per gesture in examples.csv (default 8)")
    parser.add_argument("--overwrite", action="store_true", help="replace a corpus already in OUT_DIR")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args) -> int:
    from ..datasets.synthetic import GESTURES, make_corpus

    try:
        corpus = make_corpus(args.out_dir, minutes=args.minutes, seed=args.seed, overwrite=args.overwrite,
                             progress=not args.quiet, fps=args.fps, session_minutes=args.session_minutes,
                             relation_strength=args.relation_strength, sample_rate=args.sample_rate,
                             f0_range=tuple(args.f0_range), examples_per_gesture=args.examples_per_gesture)
    except ValueError as err:
        print(f"torchgesture {NAME}: error: {err}", file=sys.stderr)
        return 2
    counts = ", ".join(f"{g} {sum(s.label == g for s in corpus.truth)}" for g in GESTURES)
    splits = ", ".join(f"{sp} {list(corpus.splits.values()).count(sp)}" for sp in ("examples", "tune", "search"))
    print(f"{args.out_dir}: {len(corpus.sessions)} sessions ({splits}), "
          f"{sum(s.duration for s in corpus.sessions) / 60:.1f} minutes; gestures: {counts}")
    return 0
