"""Synthesize head or hand motion from speech with a trained generator (the DBN, or a GRU).

The prosody of AUDIO (F0, energy and their derivatives at the model's frame rate) drives the
model under one constraint for the whole recording ("none" for unconstrained motion). Frames
outside speech (voice activity, or the words of --textgrid) take the average posture; the result
is smoothed by slerp. OUT.npz holds `fps` and the region in degrees; OUT.bvh is a take on
torchgesture's default skeleton (or --reference). See docs/dbn.md and docs/models.md.

example:
  torchgesture synthesize --model head.pt --audio speech.wav --constraint nod --out nod.bvh
"""
from __future__ import annotations


from ._args import non_negative

NAME = "synthesize"
HELP = "drive head or hand motion from a speech recording with a trained DBN or generator"


def add_arguments(parser) -> None:
    parser.add_argument("--model", required=True,
                        help="model file written by `torchgesture train-dbn` or `torchgesture train-generator`")
    parser.add_argument("--audio", required=True, help="speech recording (WAV or any libsndfile format)")
    parser.add_argument("--constraint", default="none", help="target gesture label, or 'none' (default)")
    parser.add_argument("--out", required=True, help="output motion: .npz (fps + region) or .bvh")
    parser.add_argument("--region", choices=("head", "hands"), default=None,
                        help="refuse a model trained for another region")
    parser.add_argument("--textgrid", default=None, help="word alignment (TextGrid) to decide the speaking frames")
    parser.add_argument("--method", choices=("viterbi", "mmse", "sample"), default=None,
                        help="DBN only: the most likely state path (viterbi, the default), the posterior-mean "
                             "motion (mmse) or a posterior sample (sample)")
    parser.add_argument("--speech-weight", type=non_negative, default=None,
                        help="DBN only: stream weight of the speech log-densities (default 1; below 1 the "
                             "constraint steers the state path more, see docs/dbn.md)")
    parser.add_argument("--smoothing", type=non_negative, default=None,
                        help="slerp smoothing time constant in seconds, 0 = off (default: the model's, 0.03)")
    parser.add_argument("--reference", default=None, help="BVH whose skeleton a .bvh output uses")


def run(args) -> int:
    from pathlib import Path

    from ..dbn import ConstrainedDBN
    from ..errors import TorchGestureError
    from ..generators import load_generator
    from ..speech import prosody_from_file

    model = load_generator(args.model)
    options = {} if args.smoothing is None else {"smoothing": args.smoothing}
    if args.method is not None:
        if not isinstance(model, ConstrainedDBN):
            raise TorchGestureError(f"{args.model}: --method applies to DBN models only")
        options["method"] = args.method
    if args.speech_weight is not None:
        if not isinstance(model, ConstrainedDBN):
            raise TorchGestureError(f"{args.model}: --speech-weight applies to DBN models only")
        options["speech_weight"] = args.speech_weight
    if model.region not in ("head", "hands"):
        raise TorchGestureError(f"{args.model}: the model does not name its region (head or hands)")
    if args.region is not None and model.region != args.region:
        raise TorchGestureError(f"{args.model} is a {model.region} model, not a {args.region} model")
    labels = model.constraint_labels or [str(i) for i in range(model.n_constraints)]
    if args.constraint not in labels:
        raise TorchGestureError(f"unknown constraint {args.constraint!r} for this {model.region} model; "
                                f"known: {', '.join(labels)}")
    if not model.fps:
        raise TorchGestureError(f"{args.model}: the model does not store its frame rate")
    out = Path(args.out)
    suffix = out.suffix.lower()
    if suffix not in (".npz", ".bvh"):
        raise TorchGestureError(f"{out}: the output must be .npz or .bvh, got {suffix or 'no suffix'!r}")

    prosody = prosody_from_file(args.audio, model.fps, textgrid=args.textgrid)
    motion = model.synthesize(prosody.features, labels.index(args.constraint), speaking=prosody.speaking, **options)
    if suffix == ".npz":
        from ..io.npz import write_npz

        write_npz(out, {model.region: motion}, model.fps)
    else:
        from ..io.bvh import write_bvh

        write_bvh(out, {model.region: motion}, model.fps, reference=args.reference)
    print(f"{out}: {motion.shape[0]} frames ({motion.shape[0] / model.fps:.1f} s at {model.fps:g} fps) of "
          f"{model.region} motion, constraint {args.constraint!r}, {prosody.speaking.float().mean():.0%} speaking")
    return 0
