"""Find a target gesture in a corpus from a few examples (the paper's two-step detector).

Examples (and annotations) are CSV files with columns session,start,end,label in seconds;
sessions are motion files of CORPUS (NAME.bvh / NAME.npz). Only rows labelled --gesture are the
examples; rows of other gestures of the same region are the contrast set (--contrast). With
--tune, the decision threshold is cross-validated (3 folds by session, or by thirds of time when
fewer than three sessions are annotated) on the sessions that ANNOTATIONS.csv names; without it,
it comes from the examples alone. Detections are written as CSV session,start,end,label,score
(seconds of the original stream), and optionally as ELAN / ANVIL files, one per session.

With --devices N (and/or --num-nodes M) and N x M > 1, or --accelerator gpu, the sessions are
scored by N x M processes (or GPUs) with Lightning and the threshold is fitted after gathering
their candidates: the same detections as one process (docs/models.md, "Sharded retrieval").
Only rank 0 writes.

  torchgesture retrieve corpus/ --examples corpus/examples.csv --gesture nod --region head \\
      --tune corpus/truth.csv --out nod.csv
"""
from __future__ import annotations

import argparse

from ._args import count, finite, positive, positive_int, sigma, unit

NAME = "retrieve"
#: --strategy values (torchgesture.distributed_retrieval.STRATEGIES, without importing Lightning here)
STRATEGIES = ("auto", "ddp", "ddp_spawn")
#: --cohort-scope values (torchgesture.retrieval.COHORT_SCOPES, without importing torch here)
COHORT_SCOPES = ("corpus", "session")
#: --cohort's defaults (GestureRetriever's cohort and cohort_weight, and learned_retriever's), named
#: here for the help without importing torch; a test checks them against the library
COHORT_DEFAULTS = {"plain": (0, 0.5), "learned": (24, 1.0)}
HELP = "retrieve a gesture from a few examples: reduction, multi-scale windows, one-class SVM, DTAK"


def add_arguments(parser) -> None:
    parser.add_argument("corpus", help="corpus directory (NAME.bvh / NAME.npz sessions)")
    parser.add_argument("--examples", required=True, metavar="EXAMPLES.csv",
                        help="example spans: session,start,end,label (seconds)")
    parser.add_argument("--gesture", required=True, metavar="LABEL", help="the target label in EXAMPLES.csv")
    parser.add_argument("--region", required=True, choices=("head", "hands"), help="body region of the gesture")
    parser.add_argument("--tune", metavar="ANNOTATIONS.csv",
                        help="fully annotated sessions for the threshold cross-validation")
    parser.add_argument("--threshold", type=finite, help="fixed decision threshold (overrides --tune)")
    parser.add_argument("--sessions", metavar="NAME,...", help="sessions to search (default: every session)")
    parser.add_argument("--out", required=True, metavar="DETECTIONS.csv", help="output CSV")
    parser.add_argument("--elan", metavar="DIR", help="also write DIR/NAME.eaf per session")
    parser.add_argument("--anvil", metavar="DIR", help="also write DIR/NAME.anvil per session")
    parser.add_argument("--sigma", type=sigma, default=None, metavar="SIGMA|RULE",
                        help="DTAK kernel width on z-normalised angles (the paper: 0.1), or a rule computing it "
                             "from the examples: median (default), zhou, mean, nn")
    parser.add_argument("--warp-weight", type=unit, default=None, metavar="W",
                        help="DTAK weight of the warping steps in [0, 1]: 1 = Zhou's DTAK (warping is free), "
                             "default 0 (only matched frame pairs count; measured best, docs/dtak.md)")
    parser.add_argument("--encoder-steps", type=positive_int, default=None, metavar="N",
                        help="learn frame spaces first: train two frame encoders for N steps each from the "
                             "examples against unlabelled windows of the corpus, and score by the mean of DTAK on "
                             "the raw angles and on their embeddings (e.g. 60; contrast then defaults to off and "
                             "--dim-weights to consistency; docs/learned-retrieval.md)")
    parser.add_argument("--early-stopping", action="store_true",
                        help="with --encoder-steps N: each encoder trains without one of the examples, for at most "
                             "N steps (e.g. 120), and keeps the weights at which that example ranked best against "
                             "unlabelled windows, checked every 10 steps (needs 3 or more examples; "
                             "docs/learned-retrieval.md)")
    parser.add_argument("--velocity", action="store_true",
                        help="append the angles' velocities to them as features (finds velocity bursts on a "
                             "drifting posture; off by default, see docs/retrieval.md)")
    parser.add_argument("--features", choices=("angles", "kinematic"), default=None,
                        help="what is compared: angles (the region's Euler angles, the paper's) or kinematic "
                             "(hands: elbow and wrist positions and the directions the backs of the hands face, "
                             "by forward kinematics; head: its forward and up directions). Default angles, and "
                             "kinematic for the hands with --encoder-steps (it raised the search F on real arm "
                             "gestures, docs/learned-retrieval.md)")
    parser.add_argument("--dim-weights", choices=("none", "consistency"), default=None,
                        help="weigh each dimension in the DTAK frame kernel: consistency = by how much of its "
                             "variance in the examples is motion rather than posture differences between them "
                             "(raised the search F on real and synthetic corpora, docs/retrieval.md); "
                             "default none, and consistency with --encoder-steps")
    (plain_n, plain_w), (learned_n, learned_w) = COHORT_DEFAULTS["plain"], COHORT_DEFAULTS["learned"]
    parser.add_argument("--cohort", type=count, default=None, metavar="N",
                        help=f"cohort normalisation: score a segment by its median DTAK against the examples minus "
                             f"{plain_w:g} ({learned_w:g} with --encoder-steps) x its mean DTAK against N random "
                             f"windows of the corpus's streams, away from the examples (segments like any stretch of "
                             f"the streams lose score; no annotation used). Default {plain_n} (off), and "
                             f"{learned_n} with --encoder-steps (docs/retrieval.md)")
    parser.add_argument("--cohort-scope", choices=COHORT_SCOPES, default=None,
                        help="where the cohort windows come from: corpus (one set drawn from every stream) or session "
                             "(each session's own set, from its own stream: every session's scores are normalised "
                             "against its own background). Default corpus (docs/retrieval.md)")
    parser.add_argument("--detrend", type=positive, default=None, metavar="SECONDS",
                        help="subtract a moving average of this many seconds from the angles first")
    parser.add_argument("--contrast", action=argparse.BooleanOptionalAction, default=None,
                        help="reject segments closer to another gesture's examples (default: on; --no-contrast turns it off)")
    parser.add_argument("--contrast-margin", type=finite, default=None, metavar="X",
                        help="with contrast, also reject a segment whose median DTAK against the target's examples "
                             "exceeds another gesture's by less than X (default 0: the highest similarity wins)")
    parser.add_argument("--profile", default=None, help="BVH skeleton profile (default: detect from joint names)")
    parser.add_argument("--summary", metavar="JSON",
                        help="also write the run's figures as JSON: threshold and how it was chosen, sigma, "
                             "contrast, sessions, minutes searched, frames kept, detections")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    shard = parser.add_argument_group("sharded retrieval (Lightning; see docs/models.md)")
    shard.add_argument("--devices", type=positive_int, default=1, metavar="N",
                       help="processes (CPU) or GPUs per node to score the sessions on (default 1: this process)")
    shard.add_argument("--num-nodes", type=positive_int, default=1, metavar="N", help="nodes (default 1)")
    shard.add_argument("--accelerator", default="cpu", choices=("cpu", "gpu", "auto"),
                       help="where each rank scores: cpu (numba DTAK, default) or gpu (torch DTAK; with one "
                            "device too)")
    shard.add_argument("--strategy", default="auto", choices=STRATEGIES,
                       help="how the ranks start: ddp_spawn (from this process), ddp (re-runs this command per "
                            "rank; joins torchrun/SLURM ranks); auto (default): ddp under torchrun/SLURM/LSF, "
                            "else ddp_spawn")


def _stopped(retriever) -> str:
    """``", stopped at 40, 70"``: the steps early stopping kept, one per encoder ("" without it)."""
    steps = [p.best_step for p in getattr(retriever.aligner_, "parts", [retriever.aligner_]) if hasattr(p, "best_step")]
    return f", stopped at {', '.join(map(str, steps))}" if steps else ""


def run(args) -> int:
    import json
    import time

    from tqdm import tqdm

    from ..errors import FormatError
    from ..evaluate import write_detections
    from ..io import Corpus
    from ..io._atomic import atomic_path
    from ..io.annotations import read_csv
    from ..retrieval import GestureRetriever, apply_threshold

    t0 = time.perf_counter()
    world = args.devices * args.num_nodes
    corpus = Corpus(args.corpus, profile=args.profile)
    if len(corpus) == 0:
        raise FormatError(corpus.root, "no sessions (no .bvh or .npz files)")
    sessions = corpus.names
    if args.sessions:
        sessions = [s.strip() for s in args.sessions.split(",") if s.strip()]
        missing = [s for s in sessions if s not in corpus]
        if missing:
            raise FormatError(corpus.root, f"--sessions names unknown session(s) {', '.join(missing)} "
                              f"(sessions: {', '.join(corpus.names[:10])}{', ...' if len(corpus) > 10 else ''})")
    options = {"threshold": args.threshold, "detrend_s": args.detrend, "velocity": args.velocity}
    if args.sigma is not None:  # else the retrievers' rule
        options["sigma"] = args.sigma
    if args.features is not None:  # else each retriever's default
        options["features"] = args.features
    if args.dim_weights is not None:  # else each retriever's default
        options["dim_weights"] = None if args.dim_weights == "none" else args.dim_weights
    if args.warp_weight is not None:
        options["warp_weight"] = args.warp_weight
    if args.contrast is not None:
        options["contrast"] = args.contrast
    if args.contrast_margin is not None:
        options["contrast_margin"] = args.contrast_margin
    if args.cohort is not None:  # else each retriever's default
        options["cohort"] = args.cohort
    if args.cohort_scope is not None:
        options["cohort_scope"] = args.cohort_scope
    if args.early_stopping and args.encoder_steps is None:
        raise FormatError("--early-stopping", "it stops the encoders' training: give --encoder-steps N too")
    if args.encoder_steps is None:
        retriever = GestureRetriever.default(**options)
    else:
        from ..models.encoder import learned_retriever

        retriever = learned_retriever(args.encoder_steps,
                                      encoder_options={"early_stopping": True} if args.early_stopping else None,
                                      **options)
    retriever.fit(corpus, args.examples, args.gesture, args.region, progress=not args.quiet)
    tune = None
    if args.tune and args.threshold is None:
        tune = read_csv(args.tune)
    # score every session once (the searched and the annotated ones), under one progress bar
    todo = sessions + sorted({s.session for s in tune or ()} - set(sessions))
    if world > 1 or args.accelerator == "gpu":  # one GPU too goes through Lightning
        from ..distributed_retrieval import fit_threshold_gathered, gather_candidates, global_rank

        if tune is not None:  # before the launch, the check fit_threshold makes
            retriever._tune_spans(args.tune, None)
        if len(set(todo)) < world:
            raise FormatError("--devices", f"{len(set(todo))} session(s) to score cannot be shared by {world} ranks "
                              f"({args.devices} device(s) x {args.num_nodes} node(s)); use fewer")
        gathered = gather_candidates(retriever, todo, accelerator=args.accelerator, devices=args.devices,
                                     num_nodes=args.num_nodes, strategy=args.strategy, progress=not args.quiet)
        if tune is not None:
            fit_threshold_gathered(retriever, args.tune, gathered)
        threshold = retriever.decision_threshold
        detections = [d for name in sessions for d in apply_threshold(gathered[name].candidates, threshold)]
        if global_rank() != 0:  # every rank holds the same detections; rank 0 writes them
            return 0
        minutes = sum(gathered[n].duration for n in sessions) / 60
        kept = sum(gathered[n].kept_frames for n in sessions) / max(1, sum(gathered[n].n_frames for n in sessions))
        ranks = f" on {world} ranks"
    else:
        for name in tqdm(todo, desc=f"scoring {args.gesture}", unit="session", disable=args.quiet):
            if name in corpus:  # an unknown annotated session is reported by fit_threshold
                retriever.score_session(name)
        if tune is not None:
            retriever.fit_threshold(args.tune)  # the path, so errors name the file
        threshold = retriever.decision_threshold
        detections = [d for name in sessions for d in apply_threshold(retriever.candidates(name), threshold)]
        minutes = sum(retriever.score_session(n).duration for n in sessions) / 60
        kept = retriever.kept_fraction(sessions)
        ranks = ""
    write_detections(args.out, detections, format="csv")
    for directory, fmt in ((args.elan, "eaf"), (args.anvil, "anvil")):
        if directory:
            write_detections(directory, detections, format=fmt)
    contrast = bool(retriever.contrast and retriever.contrast_labels_)
    warp = float(retriever.aligner_.warp_weight)
    if args.summary:
        summary = {"gesture": args.gesture, "region": args.region, "threshold": threshold,
                   "threshold_source": retriever.threshold_source, "sigma": float(retriever.sigma_),
                   "warp_weight": warp, "encoder_steps": args.encoder_steps, "early_stopping": args.early_stopping,
                   "velocity": retriever.velocity, "features": retriever.features_, "dim_weights": None if retriever.dim_weights_ is None
                   else [round(w, 4) for w in retriever.dim_weights_.tolist()],
                   "contrast": contrast, "contrast_margin": retriever.contrast_margin, "cohort": retriever.cohort,
                   "cohort_scope": retriever.cohort_scope, "sessions": list(sessions), "minutes_searched": minutes,
                   "kept_fraction": kept, "detections": len(detections), "out": str(args.out)}
        with atomic_path(args.summary) as tmp:
            tmp.write_text(json.dumps(summary, indent=1) + "\n")
    per_session = " per session" if retriever.cohort_scope == "session" else ""
    margin = f" (margin {retriever.contrast_margin:g})" if contrast and retriever.contrast_margin else ""
    print(f"{args.gesture}: {len(detections)} detections in {len(sessions)} sessions ({minutes:.1f} min searched); "
          f"threshold {threshold:.4g} ({retriever.threshold_source}); sigma {retriever.sigma_:.3g}; "
          f"warp weight {warp:g}; {'kinematic features; ' if retriever.features_ == 'kinematic' else ''}"
          f"{'consistency-weighted dimensions; ' if retriever.dim_weights_ is not None else ''}"
          f"contrast {'on' if contrast else 'off'}{margin}; "
          f"{f'cohort of {retriever.cohort} windows{per_session}; ' if retriever.cohort else ''}"
          f"{f'learned encoder ({args.encoder_steps} steps{_stopped(retriever)}); ' if args.encoder_steps else ''}"
          f"{100 * kept:.1f}% of frames kept; {time.perf_counter() - t0:.1f} s{ranks}; wrote {args.out}")
    return 0
