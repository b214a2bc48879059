"""Stage 0 of the Bandai-Namco recipe: retrieval streams joined from clips, plus ``splits.csv``.

    python recipes/bandai/local/prepare.py OUT_DIR --config exp/config.yaml [--data-root DIR]

The streams are built by :func:`torchgesture.datasets.bandai.build_bandai_corpus` (example clips
of every target joined into ``bandai_examples``, disjoint from the tune and search streams, which
hold the other target clips and the distractor clips; ``truth.csv``, ``examples.csv``, ...). This
script adds what the recipe needs on top, from the ``corpus_*`` keys of the resolved
configuration:

* the clips to use: the targets ``corpus_targets`` (clip contents: ``wave-both-hands``, ``bye``,
  ...; their labels are :data:`~torchgesture.datasets.bandai.TARGETS`), at most
  ``corpus_max_takes_per_target`` clips of each besides the examples, and the distractor
  contents ``corpus_distractors`` (``all``: every other content), at most
  ``corpus_max_distractor_takes`` clips in all (0 = no limit; the clips are drawn with
  ``corpus_seed``). When that is not every clip, the builder reads a directory of links to the
  chosen clips, ``OUT_DIR/clips/`` (links, not copies: the data stays in ``../shared/data``);
* ``splits.csv``: ``bandai_examples`` → examples, ``bandai_tune_K`` → tune, ``bandai_search_K`` → search.

The data is read from ``$TORCHGESTURE_DATA/bandai-namco`` (default ``../shared/data`` beside
the repository).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[3]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

KEYS = ("corpus_seed", "corpus_targets", "corpus_distractors", "corpus_examples_per_target",
        "corpus_max_takes_per_target", "corpus_max_distractor_takes", "corpus_tune_streams",
        "corpus_search_streams", "corpus_blend_s")


def data_root() -> Path:
    """``$TORCHGESTURE_DATA`` or ``../shared/data`` beside the repository."""
    return Path(os.environ.get("TORCHGESTURE_DATA", ROOT.parent / "shared" / "data"))


def choose_clips(clips: list, targets: list[str], distractors, n_examples: int, max_per_target: int,
                 max_distractors: int, seed: int) -> list:
    """The clips to build from: per target content ``n_examples + max_per_target`` clips (all
    when ``max_per_target`` is 0), and up to ``max_distractors`` (0: all) clips of the
    ``distractors`` contents (``"all"``: every non-target content); drawn with ``seed``, returned
    in the input order."""
    rng = np.random.default_rng(seed)
    contents = sorted({c.content for c in clips})
    unknown = [t for t in targets if t not in contents]
    if distractors != "all":
        unknown += [d for d in distractors if d not in contents]
    if unknown:
        raise SystemExit(f"prepare.py: no clips of {', '.join(unknown)} (contents: {', '.join(contents)})")
    chosen = set()
    for t in targets:
        group = [i for i, c in enumerate(clips) if c.content == t]
        keep = len(group) if max_per_target <= 0 else min(len(group), n_examples + max_per_target)
        chosen.update(rng.choice(group, keep, replace=False).tolist())
    pool = [i for i, c in enumerate(clips) if c.content not in targets and (distractors == "all" or c.content in distractors)]
    keep = len(pool) if max_distractors <= 0 else min(len(pool), max_distractors)
    if pool:
        chosen.update(rng.choice(pool, keep, replace=False).tolist())
    return [c for i, c in enumerate(clips) if i in chosen]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--config", type=Path, required=True, help="the recipe's resolved configuration (YAML)")
    parser.add_argument("--data-root", type=Path, default=None, help="default: $TORCHGESTURE_DATA or ../shared/data")
    args = parser.parse_args(argv)
    cfg = yaml.safe_load(args.config.read_text(encoding="utf-8"))
    absent = [k for k in KEYS if k not in cfg]
    if absent:
        raise SystemExit(f"prepare.py: {args.config} lacks {', '.join(absent)}")
    bandai = (args.data_root or data_root()) / "bandai-namco"
    if not bandai.is_dir():
        raise SystemExit(f"prepare.py: the Bandai-Namco data is not at {bandai} (set TORCHGESTURE_DATA to the "
                         "directory holding bandai-namco/)")

    from torchgesture.datasets.bandai import TARGETS, bandai_clips, build_bandai_corpus

    targets = list(cfg["corpus_targets"])
    unknown = [t for t in targets if t not in TARGETS]
    if unknown:
        raise SystemExit(f"prepare.py: corpus_targets {', '.join(unknown)} are not targets of the builder "
                         f"({', '.join(TARGETS)})")
    n_examples = int(cfg["corpus_examples_per_target"])
    clips = bandai_clips(bandai)
    chosen = choose_clips(clips, targets, cfg["corpus_distractors"], n_examples,
                          int(cfg["corpus_max_takes_per_target"]), int(cfg["corpus_max_distractor_takes"]),
                          int(cfg["corpus_seed"]))
    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    root = bandai
    if len(chosen) < len(clips):  # the builder reads a directory: give it links to the chosen clips
        root = out / "clips"
        for c in chosen:
            link = root / c.path.relative_to(bandai)
            link.parent.mkdir(parents=True, exist_ok=True)
            os.symlink(c.path.resolve(), link)
    corpus = out / "corpus"
    tables = build_bandai_corpus(corpus, root, n_examples=n_examples, n_tune=int(cfg["corpus_tune_streams"]),
                                 n_search=int(cfg["corpus_search_streams"]), blend_s=float(cfg["corpus_blend_s"]),
                                 seed=int(cfg["corpus_seed"]), targets={t: TARGETS[t] for t in targets},
                                 progress=sys.stderr.isatty())
    # the recipe's corpus is OUT_DIR itself: move the builder's files up beside clips/
    for path in sorted(corpus.iterdir()):
        os.replace(path, out / path.name)
    corpus.rmdir()
    names = sorted(p.stem for p in out.glob("*.npz"))
    split = {n: "examples" if n == "bandai_examples" else "tune" if n.startswith("bandai_tune") else "search"
             for n in names}
    tmp = out / ".splits.csv.tmp"
    tmp.write_text("session,split\n" + "".join(f"{n},{s}\n" for n, s in split.items()), encoding="utf-8")
    os.replace(tmp, out / "splits.csv")
    counts = ", ".join(f"{TARGETS[t]} {sum(s.label == TARGETS[t] for s in tables['truth'])}" for t in targets)
    print(f"{out}: {len(names)} sessions ({list(split.values()).count('tune')} tune, "
          f"{list(split.values()).count('search')} search) from {len(chosen)} of {len(clips)} clips; "
          f"{len(tables['examples'])} examples, {len(tables['distractors'])} distractor clips; targets: {counts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
