"""Describe a corpus: its sessions, durations, frame rates, regions and annotation tiers."""
from __future__ import annotations

NAME = "info"
HELP = "list the sessions of a corpus with durations, fps, regions and annotation tiers"


def add_arguments(parser) -> None:
    parser.add_argument("corpus", help="corpus directory (BVH/NPZ motion, WAV audio, annotations)")
    parser.add_argument("--profile", default=None, help="BVH skeleton profile (default: detect from joint names)")


def run(args) -> int:
    from ..io import Corpus

    corpus = Corpus(args.corpus, profile=args.profile)
    if len(corpus) == 0:
        print(f"{corpus.root}: no sessions (no .bvh or .npz files)")
        return 1
    print(f"{'session':<40} {'frames':>7} {'fps':>6} {'seconds':>8}  regions      audio  tiers")
    total = 0.0
    for session in corpus:
        tiers = ", ".join(f"{k}({len(v)})" for k, v in session.tiers.items() if v) or "-"
        audio = "yes" if session.audio_path else "no"
        print(f"{session.name:<40} {session.n_frames:>7} {session.fps:>6g} {session.duration:>8.1f}  "
              f"{'+'.join(sorted(session.regions)):<12} {audio:<6} {tiers}")
        total += session.duration
    print(f"{len(corpus)} sessions, {total / 60:.1f} minutes")
    return 0
