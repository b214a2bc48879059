"""Train the gesture-constrained DBN of one region on a corpus and the gestures retrieved in it.

Every session of CORPUS with the region and a speech recording (NAME.wav beside the motion)
contributes its speaking frames (the words of NAME.TextGrid when the corpus has them, else voice
activity). The constraint of each frame is the label of the retrieved gesture covering it (the
highest-scoring one where detections overlap) or "none". Motion is z-normalised over the corpus
and the normalisation is stored in the model, so `torchgesture synthesize` writes degrees.
See docs/dbn.md.

example:
  torchgesture train-dbn data/corpus --detections nod.csv shake.csv --region head --out head.pt
"""
from __future__ import annotations


from ._args import non_negative, positive, positive_int


NAME = "train-dbn"
HELP = "train the gesture-constrained DBN (speech -> head or hands) on retrieved gestures"


def add_arguments(parser) -> None:
    parser.add_argument("corpus", help="corpus directory (motion + NAME.wav speech, optional NAME.TextGrid words)")
    parser.add_argument("--detections", nargs="+", required=True, metavar="CSV",
                        help="retrieved gestures, CSV session,start,end,label[,score] in seconds; labels become "
                             "the constraint values (plus 'none')")
    parser.add_argument("--region", choices=("head", "hands"), required=True, help="body region to drive")
    parser.add_argument("--labels", nargs="+", default=None, metavar="LABEL",
                        help="only these detection labels become constraint values (default: all)")
    parser.add_argument("--out", required=True, help="model file to write (.pt)")
    parser.add_argument("--states", type=positive_int, default=16, help="hidden states in all, shared and exclusive (default 16, as the paper)")
    parser.add_argument("--covariance", choices=("full", "diag"), default="full", help="emission covariances (default full)")
    parser.add_argument("--max-iter", type=positive_int, default=100, help="EM iterations at most (default 100)")
    parser.add_argument("--tol", type=non_negative, default=1e-4,
                        help="stop when the log-likelihood per frame improves by less (default 1e-4)")
    parser.add_argument("--reg-covar", type=non_negative, default=1e-6, help="covariance ridge (default 1e-6)")
    parser.add_argument("--seed", type=int, default=0, help="k-means initialisation seed (default 0)")
    parser.add_argument("--exclusive", type=positive_int, default=None, metavar="N",
                        help="reserve N of the --states states for each gesture (structural zeros: no other "
                             "constraint visits them; the rest are shared; docs/dbn.md measures e.g. --states 16 "
                             "--exclusive 6 for the head, --states 28 --exclusive 4 for the hands)")
    parser.add_argument("--left-to-right", action="store_true",
                        help="with --exclusive: each gesture's states form a left-to-right chain of its phases")
    parser.add_argument("--mean-prior", type=_kappa, default=0.0, metavar="KAPPA",
                        help="with --exclusive: a MAP prior of KAPPA pseudo-frames holding the exclusive states' "
                             "motion means at their initial values ('inf' freezes them; default 0: plain EM)")
    parser.add_argument("--deltas", action="store_true",
                        help="model the motion with its velocities and synthesize smooth trajectories from them "
                             "(MLPG) instead of holding each state's mean (docs/dbn.md)")
    parser.add_argument("--fps", type=positive, default=None,
                        help="frame rate of the model (default: the first session's; others are resampled)")
    parser.add_argument("--no-znorm", action="store_true", help="train on raw degrees instead of z-scores")
    parser.add_argument("--profile", default=None, help="BVH skeleton profile (default: detect from joint names)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")



def _kappa(text: str) -> float:
    import argparse
    import math

    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0 or 'inf', got {text!r}")
    return value


def run(args) -> int:
    from collections import Counter

    import torch

    from ..dbn import ConstrainedDBN
    from ..errors import FormatError, TorchGestureError
    from ..features import ZNorm

    data = training_data(args)
    labels, fps = data.labels, data.fps
    speech, motion, constraint = data.runs()

    norm = None
    if not args.no_znorm:
        norm = ZNorm().fit(motion)
        motion = [norm.transform(m) for m in motion]
    structure = {}
    if args.exclusive is not None:
        structure = {"exclusive_states": {label: args.exclusive for label in labels[1:]},
                     "left_to_right": args.left_to_right, "mean_prior": args.mean_prior}
    elif args.left_to_right or args.mean_prior:
        raise FormatError("--exclusive", "--left-to-right and --mean-prior act on exclusive states: give --exclusive N")
    try:
        model = ConstrainedDBN(n_states=args.states, n_constraints=len(labels), covariance=args.covariance,
                               seed=args.seed, max_iter=args.max_iter, tol=args.tol, reg_covar=args.reg_covar,
                               verbose=not args.quiet, region=args.region, constraint_labels=labels, fps=fps,
                               motion_norm=norm, deltas=args.deltas, **structure)
    except ValueError as err:
        raise FormatError("--exclusive", str(err)) from None
    try:
        model.fit(speech, motion, constraint)
    except ValueError as err:
        raise TorchGestureError(f"training failed: {err}") from err
    model.save(args.out)
    counts = Counter(torch.cat(constraint).tolist())
    frames = sum(counts.values())
    used = ", ".join(f"{label} {counts.get(i, 0)}" for i, label in enumerate(labels))
    kept = (f" ({args.exclusive} exclusive per gesture)" if args.exclusive else "") + (", with deltas" if args.deltas else "")
    print(f"{args.out}: {args.region} DBN, {args.states} states{kept}, constraints {labels}; {frames} speaking frames "
          f"({frames / fps / 60:.1f} min at {fps:g} fps; {used}) in {len(speech)} runs; {model.n_iter_} EM iterations, "
          f"log-likelihood per frame {model.history_[-1] / frames:.3f}{'' if model.converged_ else ' (not converged)'}")
    return 0


def training_data(args):
    """The :class:`~torchgesture.generators.TrainingSequences` every trainer reads from its
    corpus/detections/region/fps/labels/profile arguments, with the warnings it prints about them."""
    from ..generators import training_sequences

    data = training_sequences(args.corpus, args.detections, args.region, fps=args.fps, labels=args.labels,
                              profile=args.profile, progress=not args.quiet)
    if data.unknown:
        print(f"warning: detections name sessions not in the corpus (ignored): {', '.join(data.unknown[:5])}"
              f"{', ...' if len(data.unknown) > 5 else ''}")
    if data.skipped and not args.quiet:
        print(f"skipped {len(data.skipped)} session(s) without the {data.region} region or audio")
    return data
