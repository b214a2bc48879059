"""Train a learned motion generator (speech + target gesture -> head or hands) with Lightning.

The training data are those of `train-dbn`: every session of CORPUS with the region and a speech
recording (NAME.wav) contributes its speaking runs; the constraint of a frame is the retrieved
gesture covering it, or "none". `--model gru` is a causal GRU on the prosody and a constraint
embedding, trained on chunks with early stopping on a held-out share of the runs; it stores its
normalisations, so `torchgesture synthesize --model OUT` writes degrees. See docs/models.md.

example:
  torchgesture train-generator data/corpus --detections nod.csv shake.csv --region head --model gru --out gru.pt
"""
from __future__ import annotations

from ._args import fraction, non_negative, positive, positive_int


NAME = "train-generator"
HELP = "train a learned motion generator (a GRU) on retrieved gestures, with Lightning"


def add_arguments(parser) -> None:
    parser.add_argument("corpus", help="corpus directory (motion + NAME.wav speech, optional NAME.TextGrid words)")
    parser.add_argument("--detections", nargs="+", required=True, metavar="CSV",
                        help="retrieved gestures, CSV session,start,end,label[,score] in seconds")
    parser.add_argument("--region", choices=("head", "hands"), required=True, help="body region to drive")
    parser.add_argument("--model", choices=("gru",), default="gru", help="generator type (default gru; "
                        "the paper's DBN is trained by `torchgesture train-dbn`)")
    parser.add_argument("--out", required=True, help="model file to write (.pt)")
    parser.add_argument("--labels", nargs="+", default=None, metavar="LABEL",
                        help="only these detection labels become constraint values (default: all)")
    parser.add_argument("--hidden", type=positive_int, default=64, help="GRU hidden size (default 64)")
    parser.add_argument("--layers", type=positive_int, default=1, help="GRU layers (default 1)")
    parser.add_argument("--epochs", type=positive_int, default=100, help="epochs at most (default 100)")
    parser.add_argument("--patience", type=positive_int, default=10,
                        help="stop after this many epochs without a better validation loss (default 10)")
    parser.add_argument("--chunk-seconds", type=positive, default=4.0, help="training chunk length (default 4 s)")
    parser.add_argument("--batch-size", type=positive_int, default=16, help="chunks per batch (default 16)")
    parser.add_argument("--lr", type=positive, default=3e-3, help="AdamW learning rate (default 3e-3)")
    parser.add_argument("--velocity-weight", type=non_negative, default=1.0,
                        help="weight of the velocity term of the loss (default 1)")
    parser.add_argument("--val-fraction", type=fraction, default=0.2,
                        help="share of the speaking runs held out for early stopping (default 0.2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of everything (default 0)")
    parser.add_argument("--checkpoint-dir", default=None, help="keep Lightning checkpoints and a CSV log here")
    parser.add_argument("--accelerator", default="cpu", help="lightning accelerator (default cpu; e.g. gpu, auto)")
    parser.add_argument("--fps", type=positive, default=None,
                        help="frame rate of the model (default: the first session's; others are resampled)")
    parser.add_argument("--profile", default=None, help="BVH skeleton profile (default: detect from joint names)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args) -> int:
    from ..errors import TorchGestureError
    from ..models import GRUGenerator
    from .train_dbn import training_data

    data = training_data(args)
    speech, motion, constraint = data.runs()
    model = GRUGenerator(n_constraints=len(data.labels), hidden_size=args.hidden, num_layers=args.layers,
                         chunk_frames=max(2, round(args.chunk_seconds * data.fps)), batch_size=args.batch_size,
                         max_epochs=args.epochs, patience=args.patience, lr=args.lr,
                         velocity_weight=args.velocity_weight, val_fraction=args.val_fraction, seed=args.seed,
                         checkpoint_dir=args.checkpoint_dir, accelerator=args.accelerator, verbose=not args.quiet,
                         region=args.region, constraint_labels=data.labels, fps=data.fps)
    try:
        model.fit(speech, motion, constraint)
    except ValueError as err:
        raise TorchGestureError(f"training failed: {err}") from err
    model.save(args.out)
    frames = sum(s.shape[0] for s in speech)
    best = f"best validation loss {min(model.history_):.3f}" if model.history_ else "no validation split"
    print(f"{args.out}: {args.region} GRU generator, constraints {data.labels}; {frames} speaking frames "
          f"({frames / data.fps / 60:.1f} min at {data.fps:g} fps) in {len(speech)} runs; "
          f"{model.n_epochs_} epochs, {best}")
    return 0
