"""Retrieval precision, recall and F against the number of examples (a few-example study).

For each size N of --sizes (default 1, 2, 4, ... and all the examples of the gesture), --draws
random subsets of N examples are drawn (one when N is all of them); each fits the retriever,
thresholds it by 3-fold cross-validation on the sessions --tune annotates (without --tune: the
examples-only threshold, which needs at least two examples, so N = 1 needs --tune) and scores its
detections on the search sessions against --truth with the paper's overlap rule. The search
sessions are --sessions, or every session holding neither examples nor --tune annotations.

Writes to --out: few_examples.csv (one row per gesture, N and draw), few_examples.png (P, R and F
against N, one panel per gesture) and few_examples.md (the tables). See docs/analysis.md.

  torchgesture few-examples corpus/ --examples corpus/examples.csv --gesture nod,shake --region head \\
      --tune tune_truth.csv --draws 5 --out study/
"""
from __future__ import annotations

import argparse

from ._args import count, positive_int, sigma, unit

NAME = "few-examples"
HELP = "retrieval P/R/F against the number of examples (random subsets of the examples)"


def _sizes(text: str) -> list[int]:
    """``--sizes``: comma-separated positive integers."""
    out = []
    for part in text.split(","):
        if part.strip():
            try:
                out.append(positive_int(part.strip()))
            except argparse.ArgumentTypeError as err:
                raise argparse.ArgumentTypeError(f"--sizes: {err}") from None
    if not out:
        raise argparse.ArgumentTypeError(f"expected sizes like 1,2,4,8, got {text!r}")
    return out


def add_arguments(parser) -> None:
    parser.add_argument("corpus", help="corpus directory (NAME.bvh / NAME.npz sessions)")
    parser.add_argument("--examples", required=True, metavar="EXAMPLES.csv",
                        help="example spans: session,start,end,label (seconds)")
    parser.add_argument("--gesture", required=True, metavar="LABEL[,LABEL...]",
                        help="the target label(s) in EXAMPLES.csv, of one region")
    parser.add_argument("--region", required=True, choices=("head", "hands"), help="body region of the gestures")
    parser.add_argument("--tune", metavar="ANNOTATIONS.csv",
                        help="fully annotated sessions for the threshold cross-validation (needed for N = 1)")
    parser.add_argument("--truth", metavar="TRUTH.csv", help="ground truth of the search sessions "
                        "(default: CORPUS/truth.csv)")
    parser.add_argument("--sessions", metavar="NAME,...", help="sessions to search (default: every session holding "
                        "neither examples nor --tune annotations)")
    parser.add_argument("--sizes", type=_sizes, default=None, metavar="N,N,...",
                        help="numbers of examples (default: 1,2,4,... and all of them)")
    parser.add_argument("--draws", type=positive_int, default=5, help="random subsets per size (default 5)")
    parser.add_argument("--seed", type=count, default=0, help="seed of the draws (default 0)")
    parser.add_argument("--sigma", type=sigma, default=None, metavar="SIGMA|RULE",
                        help="DTAK kernel width or rule, as for `torchgesture retrieve` (default: median)")
    parser.add_argument("--warp-weight", type=unit, default=None, metavar="W",
                        help="DTAK weight of the warping steps, as for `torchgesture retrieve` (default 0)")
    parser.add_argument("--contrast", action=argparse.BooleanOptionalAction, default=None,
                        help="reject segments closer to another gesture's examples (default: on; --no-contrast turns it off)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    parser.add_argument("--profile", default=None, help="BVH skeleton profile (default: detect from joint names)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    import functools
    from pathlib import Path

    from ..errors import FormatError, TorchGestureError
    from ..few_examples import few_example_study, plot_few_examples
    from ..io import Corpus
    from ..retrieval import GestureRetriever

    corpus = Corpus(args.corpus, profile=args.profile)
    if len(corpus) == 0:
        raise FormatError(corpus.root, "no sessions (no .bvh or .npz files)")
    labels = [g.strip() for g in args.gesture.split(",") if g.strip()]
    if not labels:
        raise FormatError("--gesture", f"expected LABEL[,LABEL...], got {args.gesture!r}")
    search = [s.strip() for s in args.sessions.split(",") if s.strip()] if args.sessions else None
    options = {} if args.contrast is None else {"contrast": args.contrast}
    if args.warp_weight is not None:
        options["warp_weight"] = args.warp_weight
    if args.sigma is not None:
        options["sigma"] = args.sigma
    factory = functools.partial(GestureRetriever.default, **options)
    try:
        study = few_example_study(corpus, args.examples, labels, args.region, sizes=args.sizes, draws=args.draws,
                                  tune=args.tune, search=search, truth=args.truth, seed=args.seed,
                                  retriever_factory=factory, progress=not args.quiet)
    except FormatError:
        raise
    except ValueError as err:  # bad --sizes for the examples available, N = 1 without --tune
        raise TorchGestureError(str(err)) from None

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    study.to_csv(out / "few_examples.csv")
    plot_few_examples(study, out / "few_examples.png")
    threshold = "3-fold CV on the --tune sessions" if study.threshold == "cv" else "examples only"
    md = [f"# Few-example study: {', '.join(labels)} ({args.region})", "",
          (f"Corpus `{corpus.root}`; search sessions {', '.join(study.search)}; threshold: {threshold}; "
           f"up to {args.draws} draws per size (seed {args.seed}); {study.seconds:.0f} s."), "",
          "F on the search sessions, mean (min–max) over the draws:", "", study.to_markdown(wide=True), "",
          "Precision, recall and F, mean (min–max); tune F = pooled out-of-fold F of the threshold CV:", "",
          study.to_markdown(), "", "![P, R, F against the number of examples](few_examples.png)", ""]
    from ..io._atomic import atomic_path

    with atomic_path(out / "few_examples.md") as tmp:
        tmp.write_text("\n".join(md), encoding="utf-8")
    print(f"{', '.join(labels)}: {len(study.rows)} runs in {study.seconds:.0f} s; "
          f"wrote {out / 'few_examples.csv'}, {out / 'few_examples.png'}, {out / 'few_examples.md'}")
    return 0
