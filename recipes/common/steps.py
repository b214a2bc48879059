"""Recipe stage code that is not a ``torchgesture`` CLI call (called by ``stages.sh``).

    python recipes/common/steps.py STEP [options]

Steps (each writes its output atomically and prints one line saying what it wrote):

``reduce``       stage 1: z-normalise and temporally reduce every session → kept-frame fraction.
``prefilter``    stage 2: fit the retriever on the examples → prefilter selection, LOO accuracy,
                 candidate segments passed.
``tune``         stage 3: the decision threshold (3-fold CV on the tune sessions, the examples-only
                 default, or a fixed number) → threshold.json.
``evaluate``     stage 5: Table-2-style report of detections against truth, per split.
``synth-inputs`` stage 7: the first seconds of the held-out session's speech and recorded motion.
``clips``        stage 8: cut the best detections (motion, speech, labels) into short clips.
``compare-synth`` stage 10: detections per minute of the gestures in synthesized (and recorded)
                 motion, by the retriever fitted on the corpus → compare.json.
``learned-retrieval`` stage 11: search with the plain and the learned retriever (frame encoders
                 trained from the examples at fit; CV threshold on the tune sessions, P/R/F on
                 the search sessions) → GESTURE.json, GESTURE_encoder_K.pt.
``corpus-id``    a fingerprint of a corpus (its CSVs and motion files), to tell whether another
                 recipe's detections were made on the same corpus.
``results``      RESULTS.md of a finished exp dir: what every stage reported, and its time.
``batch``        ``batch ITEM --- ITEM ...``: several steps and ``torchgesture ...`` commands in one
                 Python process, each echoed before it runs (importing torchgesture costs seconds;
                 a stage that makes several calls pays it once).

The retrieval steps build the same :class:`~torchgesture.retrieval.GestureRetriever` the
``retrieve`` CLI builds (:func:`retriever`), so stages 1–3, 4, 10 and 11 agree.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

# after the path above; argparse only, light
from torchgesture.cli._args import (count, finite, fraction, non_negative, positive, positive_int, share,  # noqa: E402
                                    sigma, unit)


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return path


def write_json(path: Path, obj) -> Path:
    return write_text(path, json.dumps(obj, indent=2, default=float) + "\n")


def splits_of(corpus: Path) -> dict[str, str]:
    from torchgesture.datasets.synthetic import read_splits

    return read_splits(corpus / "splits.csv")


def sessions_in(corpus: Path, split: str) -> list[str]:
    return sorted(name for name, sp in splits_of(corpus).items() if sp == split)


# --------------------------------------------------------------------------------------------
# retrieval (stages 1-3)


def _detrend(text: str):
    return None if text in ("", "none", "null") else positive(text)


def _folds(text: str) -> int:
    value = positive_int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"expected at least 2 folds, got {text!r}")
    return value


def _policy(text: str) -> str | float:
    if text in ("cv", "examples"):
        return text
    try:
        return finite(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected cv, examples or a finite number, got {text!r}") from None


def add_retrieval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("corpus", type=Path)
    p.add_argument("--region", required=True, choices=("head", "hands"))
    p.add_argument("--examples", type=Path, required=True)
    p.add_argument("--gesture", required=True, nargs="+")
    p.add_argument("--codes", type=positive_int, default=32, help="LBG-VQ codewords")
    p.add_argument("--max-gap", type=count, default=5, help="longest run of one codeword kept as one frame")
    p.add_argument("--start-step", type=positive_int, default=5)
    p.add_argument("--scales", type=positive_int, default=30)
    p.add_argument("--nu", type=share, default=0.05)
    p.add_argument("--target-accuracy", type=unit, default=0.85)
    p.add_argument("--sigma", type=sigma, default="median", help="a width, or a rule: median, zhou, mean, nn")
    p.add_argument("--contrast", choices=("true", "false"), default="false")
    p.add_argument("--warp-weight", type=unit, default=0.0, help="DTAK weight of the warping steps, 0..1")
    p.add_argument("--detrend", type=_detrend, default=None, help="seconds of moving average removed first")
    p.add_argument("--velocity", choices=("true", "false"), default="false",
                   help="append the angles' velocities to them as features")
    p.add_argument("--features", choices=("angles", "kinematic"), default="angles",
                   help="what the retriever compares: the region's Euler angles or their kinematic features")
    p.add_argument("--dim-weights", choices=("none", "consistency"), default="none",
                   help="weigh the DTAK kernel's dimensions by their consistency in the examples")
    p.add_argument("--cohort", type=count, default=0,
                   help="random windows of the streams for cohort normalisation (0: off)")


def retriever_options(args) -> dict:
    """The ``GestureRetriever.default`` options of the retrieval arguments."""
    return {"sigma": args.sigma, "n_codes": args.codes, "max_gap": args.max_gap, "start_step": args.start_step,
            "n_scales": args.scales, "nu": args.nu, "target_accuracy": args.target_accuracy,
            "contrast": args.contrast == "true", "warp_weight": args.warp_weight, "detrend_s": args.detrend,
            "velocity": args.velocity == "true", "features": args.features,
            "dim_weights": None if args.dim_weights == "none" else args.dim_weights, "cohort": args.cohort}


def retriever(args):
    """The :class:`~torchgesture.retrieval.GestureRetriever` ``torchgesture retrieve`` builds from
    the same settings."""
    from torchgesture.retrieval import GestureRetriever

    return GestureRetriever.default(**retriever_options(args))


def fitted(args, gesture: str):
    return retriever(args).fit(args.corpus, args.examples, gesture, args.region)


def out_path(args, gesture: str) -> Path:
    """``--out`` with ``{gesture}`` filled in."""
    return Path(str(args.out).replace("{gesture}", gesture))


def step_reduce(args) -> None:
    """Kept fraction of the temporal reduction of every session: the retriever's own reduction
    (normalisation, detrending and LBG-VQ do not depend on the gesture; the first one fits it)."""
    r = fitted(args, args.gesture[0])
    names = r.corpus_.names
    lines, kept, total = [], 0, 0
    for name in names:
        red = r.reduction(name)
        kept, total = kept + len(red), total + red.n_frames
        lines.append(f"{name} {len(red)} {red.n_frames} {red.kept_fraction:.4f}")
    fraction = kept / total
    text = (f"# region {args.region}, {args.codes} codewords, max gap {args.max_gap}\n"
            f"kept_fraction {fraction:.4f}\nkept_frames {kept}\nframes {total}\n"
            "# session kept frames fraction\n" + "\n".join(lines) + "\n")
    write_text(args.out, text)
    print(f"{args.out}: kept {kept} of {total} frames ({100 * fraction:.1f} %) over {len(names)} sessions")


def step_prefilter(args) -> None:
    for gesture in args.gesture:
        prefilter_one(args, gesture, out_path(args, gesture))


def prefilter_one(args, gesture: str, out: Path) -> None:
    import torch

    from torchgesture.prefilter import Prefilter

    r = fitted(args, gesture)
    pf = r.prefilter_
    names = r.feature_names()  # with velocities appended, the prefilter has a classifier per velocity too
    module = Prefilter.from_estimator(pf) if hasattr(pf, "weights_") else None
    passed = candidates = 0
    if module is not None:  # pass rate over the corpus: the prefilter mask needs no DTAK
        for name in r.corpus_.names:
            red = r.reduction(name)
            seg = r.segmenter(len(red), r.example_lengths_)
            ok = module(red.frames.double(), seg.starts, seg.lengths) & seg.mask
            passed, candidates = passed + int(ok.sum()), candidates + int(seg.mask.sum())
    selected = [n for n, s in zip(names, pf.selected_.tolist()) if s]
    result = {
        "gesture": gesture, "region": args.region, "n_examples": len(r.examples_),
        "example_reduced_lengths": r.example_lengths_.tolist(),
        "nu": pf.nu, "target_accuracy": pf.target_accuracy,
        "dims": names, "selected": selected,
        "loo_accuracy": dict(zip(names, pf.loo_accuracy_.round(4).tolist())),
        "fused_loo_accuracy": round(pf.fused_accuracy_, 4), "target_met": bool(pf.target_met_),
        # a linear 1-D one-class SVM accepts std >= -b/w
        "min_std": (dict(zip(names, (-torch.as_tensor(pf.offsets_) / torch.as_tensor(pf.weights_)).tolist()))
                    if module is not None else None),
        "candidates": candidates, "passed": passed,
        "passed_fraction": passed / candidates if candidates else None,
    }
    write_json(out, result)
    rate = f", passes {100 * result['passed_fraction']:.1f} % of {candidates} candidate segments" if candidates else ""
    print(f"{out}: {gesture} prefilter keeps {len(selected)}/{len(names)} dims ({', '.join(selected)}), "
          f"LOO accuracy {100 * pf.fused_accuracy_:.1f} %{rate}")


def step_tune(args) -> None:
    for gesture in args.gesture:
        tune_one(args, gesture, out_path(args, gesture))


def tune_one(args, gesture: str, path: Path) -> None:
    r = fitted(args, gesture)
    policy = args.policy
    out = {"gesture": gesture, "policy": str(policy), "sigma": r.sigma_, "velocity": r.velocity, "features": r.features_,
           "dim_weights": None if r.dim_weights_ is None else r.dim_weights_.tolist(),
           "examples_threshold": r.default_threshold_, "loo_scores": r.loo_scores_.tolist()}
    if policy == "cv":
        tune = sessions_in(args.corpus, "tune")
        if not tune:
            raise SystemExit(f"{args.corpus}/splits.csv: no tune session to cross-validate the threshold on "
                             "(use --threshold examples or a number)")
        fit = r.fit_threshold(args.truth, sessions=tune, n_folds=args.folds)
        out.update(threshold=fit.threshold, source=fit.describe(), method=fit.method, tune_sessions=tune,
                   folds=[{"fold": f.fold, "test": f.test, "threshold": f.threshold,
                           "dev": _prf(f.dev), "test_prf": _prf(f.test_prf)} for f in fit.folds],
                   tune_test=_prf(fit.test))
    elif policy == "examples":
        out.update(threshold=r.default_threshold_, source=r.threshold_source)
    else:
        out.update(threshold=policy, source="given", policy="fixed")
    if not math.isfinite(out["threshold"]):
        print(f"warning: the tuned threshold of {gesture} is {out['threshold']} (no candidate in the tune "
              "sessions); every detection will be rejected", file=sys.stderr)
    write_json(path, out)
    print(f"{path}: {gesture} threshold {out['threshold']:.6g} ({out['source']})")


def _prf(p) -> dict:
    return {"precision": p.precision, "recall": p.recall, "f": p.f, "tp": p.tp,
            "n_detections": p.n_detections, "n_truth": p.n_truth}


# --------------------------------------------------------------------------------------------
# evaluation (stage 5)


def step_evaluate(args) -> None:
    from torchgesture.evaluate import gesture_report, precision_recall_f
    from torchgesture.io.annotations import read_csv

    detections = [d for path in args.detections for d in read_csv(path)]
    truth = read_csv(args.corpus / "truth.csv")
    splits = splits_of(args.corpus)
    thresholds = {}
    for path in args.thresholds:
        t = json.loads(Path(path).read_text())
        thresholds[t["gesture"]] = t["threshold"]
    gestures = list(thresholds) or sorted({d.label for d in detections})
    regions = {g: args.region for g in gestures}
    tune = sorted(n for n, s in splits.items() if s == "tune")
    # the paper's table: precision over the searched sessions, precision/recall on the tune sessions
    table = gesture_report([d for d in detections if d.label in gestures],
                           [t for t in truth if t.label in gestures], tune, regions, thresholds)
    # and, since the corpus is fully annotated, numbers per split (search: held out from both the
    # examples and the threshold)
    per_split = ["| split | sessions | gesture | detections | truth | precision [%] | recall [%] | F [%] |",
                 "|---|---|---|---|---|---|---|---|"]
    search = []
    for split in ("examples", "tune", "search"):
        names = sorted(n for n, s in splits.items() if s == split)
        if not names:
            continue
        for g in gestures:
            p = precision_recall_f(detections, truth, g, names)
            per_split.append(f"| {split} | {len(names)} | {g} | {p.n_detections} | {p.n_truth} | {100 * p.precision:.2f} "
                             f"| {100 * p.recall:.2f} | {100 * p.f:.2f} |")
            if split == "search":
                search.append((g, p))
    per_split = "\n".join(per_split)
    lines = [f"# Retrieval of {', '.join(gestures)} ({args.region}) on {args.corpus.name}", "",
             "## Table 2 (the paper's protocol)", "",
             "precision (searched): every session annotated with the gesture; precision/recall/F (tune): the "
             "tune sessions the threshold was cross-validated on.", "", table.to_markdown(), "",
             "## Per split (search = held out from examples and threshold)", "", per_split, ""]
    write_text(args.out, "\n".join(lines))
    table.to_csv(args.out.with_suffix(".csv"))
    summary = ", ".join(f"{g} P {100 * p.precision:.1f} R {100 * p.recall:.1f} F {100 * p.f:.1f}"
                        for g, p in search) or "no search split"
    print(f"{args.out}: {len(detections)} detections; search split: {summary}")


# --------------------------------------------------------------------------------------------
# DBN helpers (stages 6-7)


def step_synth_inputs(args) -> None:
    """The synthesis inputs: the first ``--seconds`` of the session's speech (``speech.wav``) and
    of its recorded region features (``recorded.npz``, the reference the synthesized motion is
    shown beside), and ``session.txt``."""
    from torchgesture.io import Corpus, read_audio, write_npz, write_wav

    name = args.session
    session = Corpus(args.corpus)[name]
    if session.audio_path is None:
        raise SystemExit(f"{args.corpus}: session {name} has no speech (NAME.wav)")
    seconds = session.duration if args.seconds <= 0 else min(args.seconds, session.duration)
    samples, rate = read_audio(session.audio_path, duration=seconds)
    args.out.mkdir(parents=True, exist_ok=True)
    write_wav(args.out / "speech.wav", samples, rate)
    n = min(session.n_frames, round(seconds * session.fps))
    write_npz(args.out / "recorded.npz", {k: v[:n] for k, v in session.regions.items()}, session.fps)
    write_text(args.out / "session.txt", name + "\n")
    print(f"{args.out}: speech.wav and recorded.npz, the first {seconds:.1f} s of {name}")


# --------------------------------------------------------------------------------------------
# learned models (stages 10-11)


def step_compare_synth(args) -> None:
    """Detections per minute of each gesture in each ``--motion LABEL=NPZ`` clip (the DBN's and
    the GRU's synthesized motion, the recorded motion), at the gesture's stage-3 threshold."""
    from torchgesture.io import Corpus, read_npz

    thresholds = {}
    for path in args.thresholds:
        t = json.loads(Path(path).read_text())
        thresholds[t["gesture"]] = t["threshold"]
    motions = {}
    for item in args.motion:
        label, sep, path = item.partition("=")
        if not sep:
            raise SystemExit(f"--motion expects LABEL=NPZ, got {item!r}")
        motions[label] = Path(path)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        # the clips as the sessions of a corpus of their own (names without the labels' ':')
        names = {}
        for i, (label, path) in enumerate(motions.items()):
            names[label] = f"clip{i:02d}"
            os.symlink(path.resolve(), Path(tmp) / f"clip{i:02d}.npz")
            clip = read_npz(path)
            rows[label] = {"path": str(path), "seconds": clip.regions[args.region].shape[0] / clip.fps,
                           "detections": {}, "per_minute": {}}
        clips = Corpus(tmp)
        for gesture in args.gesture:
            if gesture not in thresholds:
                raise SystemExit(f"no --thresholds file for {gesture}")
            # fitted on the corpus (normaliser, examples, prefilter, sigma); then search the clips
            r = fitted(args, gesture)
            for label, row in rows.items():
                n = len(r.search(clips, [names[label]], threshold=thresholds[gesture]))
                row["detections"][gesture] = n
                row["per_minute"][gesture] = 60 * n / row["seconds"]
    write_json(args.out, {"region": args.region, "thresholds": thresholds, "motions": rows})
    for gesture in args.gesture:
        print(f"{args.out}: {gesture} detections/min in " +
              ", ".join(f"{label} {row['per_minute'][gesture]:.1f}" for label, row in rows.items()) +
              f" ({next(iter(rows.values()))['seconds']:.0f} s clips)")


def step_learned_retrieval(args) -> None:
    for gesture in args.gesture:
        learned_one(args, gesture, out_path(args, gesture))


def learned_one(args, gesture: str, stem: Path) -> None:
    import time

    from torchgesture.evaluate import precision_recall_f
    from torchgesture.io.annotations import read_csv
    from torchgesture.models.encoder import learned_retriever

    tune, search = sessions_in(args.corpus, "tune"), sessions_in(args.corpus, "search")
    if not tune or not search:
        raise SystemExit(f"{args.corpus}/splits.csv: learned retrieval needs tune and search sessions")
    truth = read_csv(args.truth)

    def evaluate(r) -> dict:
        fit = r.fit_threshold(truth, sessions=tune, n_folds=args.folds)
        out = _prf(precision_recall_f(r.retrieve(search), truth, gesture, search))
        return {**out, "threshold": fit.threshold, "tune_f": fit.test.f, "sigma": r.sigma_}

    t0 = time.perf_counter()
    plain = fitted(args, gesture)
    result_plain = evaluate(plain)
    t1 = time.perf_counter()
    # the same settings, with a LearnedAligner: it trains the encoders at fit (the other gestures'
    # examples as hard negatives) and scores by raw + encoded DTAK
    options = retriever_options(args)
    options.pop("contrast")
    learned = learned_retriever(args.steps, seed=args.seed, n_encoders=args.encoders, raw_weight=args.raw_weight,
                                contrast=args.encoder_contrast == "true",
                                encoder_options={"encoder_sigma": args.encoder_sigma, "dim": args.dim,
                                                 "gamma": args.gamma, "temperature": args.temperature}, **options)
    learned.fit(args.corpus, args.examples, gesture, args.region)
    t2 = time.perf_counter()
    result_enc = evaluate(learned)
    t3 = time.perf_counter()
    encoded = [a for a in getattr(learned.aligner_, "parts", [learned.aligner_]) if hasattr(a, "encoder")]
    stem.parent.mkdir(parents=True, exist_ok=True)
    checkpoints = [str(a.encoder.save(stem.with_name(f"{stem.name}_encoder_{k}.pt"))) for k, a in enumerate(encoded)]
    losses = [a.history[-1][0] for a in encoded]
    result = {"gesture": gesture, "region": args.region, "n_examples": len(learned.examples_), "tune_sessions": tune,
              "search_sessions": search, "steps": args.steps, "encoders": len(encoded), "raw_weight": args.raw_weight,
              "dim": args.dim, "seed": args.seed, "loss_first": [a.history[0][0] for a in encoded],
              "loss_last": losses, "plain": result_plain, "encoded": result_enc, "encoder_files": checkpoints,
              "seconds": {"plain": t1 - t0, "fit_and_train": t2 - t1, "encoded": t3 - t1}}
    path = write_json(stem.with_name(f"{stem.name}.json"), result)
    p, e = result_plain, result_enc
    print(f"{path}: {gesture} search P/R/F plain {p['precision']:.2f}/{p['recall']:.2f}/{p['f']:.2f}, "
          f"learned {e['precision']:.2f}/{e['recall']:.2f}/{e['f']:.2f} (F {e['f'] - p['f']:+.2f}); "
          f"{len(encoded)} encoder(s) x {args.steps} steps, fit in {t2 - t1:.0f} s, last loss "
          + ", ".join(f"{x:.3f}" for x in losses))


# --------------------------------------------------------------------------------------------
# render helpers (stage 8)


def step_clips(args) -> None:
    """Cut the ``--count`` best-scoring detections (± ``--pad`` s; search sessions first, then tune,
    then examples) into motion + speech + labels, listed in ``clips.tsv``."""
    from torchgesture.io import Corpus, Span, load_bvh, read_audio, save_bvh, write_csv, write_npz, write_wav
    from torchgesture.io.annotations import read_csv

    corpus = Corpus(args.corpus)
    detections = [d for path in args.detections for d in read_csv(path) if d.session in corpus]
    # held-out sessions first: a detection in the examples session is mostly an example itself
    rank = {"search": 0, "tune": 1, "examples": 2}
    split = splits_of(args.corpus) if (args.corpus / "splits.csv").is_file() else {}
    best = sorted(detections, key=lambda d: (rank.get(split.get(d.session), 0),
                                             -(d.score if d.score is not None else -math.inf)))[: args.count]
    args.out.mkdir(parents=True, exist_ok=True)
    listing = []
    for i, d in enumerate(best, start=1):
        source = corpus.path(d.session)
        session = corpus[d.session]
        a = max(0.0, d.start - args.pad)
        b = min(session.duration, d.end + args.pad)
        fa, fb = round(a * session.fps), max(round(b * session.fps), round(a * session.fps) + 1)
        stem = args.out / f"{i:02d}_{d.label}_{d.session}_at{d.start:.0f}s"  # no dot: suffixes follow
        if source.suffix.lower() == ".bvh":  # keep the skeleton
            data = load_bvh(source)
            data.motion = data.motion[fa:fb].copy()
            motion = save_bvh(stem.with_suffix(".bvh"), data)
        else:
            motion = write_npz(stem.with_suffix(".npz"),
                               {k: v[fa:fb] for k, v in session.regions.items()}, session.fps)
        audio = "-"  # a placeholder: the shell's read collapses empty tab-separated fields
        if session.audio_path is not None:
            samples, rate = read_audio(session.audio_path, offset=a, duration=b - a)
            write_wav(stem.with_suffix(".wav"), samples, rate)
            audio = str(stem.with_suffix(".wav"))
        labels = [Span(max(0.0, s.start - a), min(b, s.end) - a, s.label, stem.name, s.score)
                  for s in detections if s.session == d.session and s.end > a and s.start < b]
        write_csv(stem.with_suffix(".csv"), labels)
        title = f"{d.session} {d.start:.1f}-{d.end:.1f} s"  # no comma: render splits titles on commas
        listing.append(f"{motion}\t{audio}\t{stem.with_suffix('.csv')}\t{title}")
    write_text(args.out / "clips.tsv", "".join(line + "\n" for line in listing))
    print(f"{args.out}/clips.tsv: {len(best)} clip(s) of the best of {len(detections)} detections")


# --------------------------------------------------------------------------------------------


def step_corpus_id(args) -> None:
    h = hashlib.sha1()
    for path in sorted(args.corpus.iterdir()):
        if path.is_file() and not path.name.startswith("."):
            h.update(path.name.encode())
            if path.suffix.lower() == ".csv":
                h.update(path.read_bytes())
            else:
                h.update(str(path.stat().st_size).encode())
    print(h.hexdigest()[:16])


def _log_lines(exp: Path, k: int, pattern: str) -> list[str]:
    import re

    path = exp / "log" / f"stage_{k}.log"
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines() if path.is_file() else []
    return [line.strip() for line in lines if re.search(pattern, line)]


def step_results(args) -> None:
    """RESULTS.md of a finished exp dir (paths shown relative to the recipe directory)."""
    import platform

    import yaml

    exp = args.exp.resolve()
    cfg = yaml.safe_load((exp / "config.yaml").read_text())
    corpus = Path((exp / "corpus.path").read_text().strip())
    gestures = str(cfg["gesture"]).split() if not isinstance(cfg["gesture"], list) else cfg["gesture"]
    rel = (lambda p: os.path.relpath(p, args.recipe_dir)) if args.recipe_dir else str

    def tidy(line: str) -> str:
        """A log line with the recipe directory's absolute paths made relative."""
        if args.recipe_dir:
            here = args.recipe_dir.resolve()
            line = line.replace(f"{here}/", "").replace(f"{here.parent}/", "../")
        return line

    from torchgesture.io import Corpus

    c = Corpus(corpus)
    splits = splits_of(corpus)
    minutes = {sp: 0.0 for sp in ("examples", "tune", "search")}
    count = {sp: 0 for sp in minutes}
    for name in c.names:
        sp = splits.get(name, "search")
        minutes[sp] += c[name].duration / 60
        count[sp] += 1
    out = [f"# Results: {args.title}", "",
           f"One run of `{args.command}` ({platform.machine()}, {os.cpu_count()} CPUs shared with other jobs; "
           f"timings are indicative). Outputs: `{rel(exp)}/`; the resolved configuration is "
           f"`{rel(exp / 'config.yaml')}`.", "",
           "## Corpus (stage 0)", "", f"`{rel(corpus)}`: " + ", ".join(
               f"{count[sp]} {sp} session(s) ({minutes[sp]:.1f} min)" for sp in minutes if count[sp]) + ".", ""]
    kept = dict(line.split(" ", 1) for line in (exp / "kept_fraction.txt").read_text().splitlines()
                if line and not line.startswith("#") and line.split(" ", 1)[0] in ("kept_fraction", "frames"))
    out += ["## Retrieval (stages 1-4)", "",
            f"Temporal reduction: {100 * float(kept['kept_fraction']):.1f} % of {kept['frames']} frames kept.", "",
            "| gesture | prefilter dims | prefilter LOO acc. [%] | candidates passed [%] | sigma | threshold | "
            "CV (test F per fold; pooled) | detections |", "|---|---|---|---|---|---|---|---|"]
    from torchgesture.io.annotations import read_csv

    for g in gestures:
        pf = json.loads((exp / f"prefilter_{g}.json").read_text())
        th = json.loads((exp / f"threshold_{g}.json").read_text())
        folds = th.get("folds")
        cv = (", ".join(f"{f['test_prf']['f']:.2f}" for f in folds) + f"; {th['tune_test']['f']:.2f}") if folds else "-"
        passed = "-" if pf["passed_fraction"] is None else f"{100 * pf['passed_fraction']:.1f}"
        out.append(f"| {g} | {', '.join(pf['selected'])} | {100 * pf['fused_loo_accuracy']:.1f} | {passed} | "
                   f"{th['sigma']:.3g} | {th['threshold']:.4g} | {cv} | {len(read_csv(exp / f'detections_{g}.csv'))} |")
    report = (exp / "report.md").read_text().split("\n", 1)[1].replace("## ", "### ")
    out += ["", "## Evaluation (stage 5)", "", report.strip(), ""]
    if (exp / "dbn" / "model.pt").is_file():
        sources = (exp / "dbn" / "sources.txt").read_text().split()
        out += ["## DBN and synthesis (stages 6-7)", "",
                "Trained on " + ", ".join(f"{g} (`{rel(f)}`)" for g, f in zip(sources[::2], sources[1::2])) +
                f"; held out `{(exp / 'dbn' / 'holdout.txt').read_text().strip()}`.", ""]
        trained = _log_lines(exp, 6, r"DBN, .* states")
        for line in _log_lines(exp, 6, r"copied it"):  # the sibling's training summary
            trained += [f"(copied) {t}" for t in _log_lines(Path(line.split()[0]).parents[1], 6, r"DBN, .* states")]
        out += [f"- {tidy(line)}" for line in trained + _log_lines(exp, 7, r"frames .* of .* motion, constraint")]
        out.append("")
    videos = sorted((exp / "render").glob("*.mp4")) if (exp / "render").is_dir() else []
    if videos:
        out += ["## Previews (stage 8)", ""] + [f"- `{rel(v)}`" for v in videos] + [""]
    if (exp / "analysis" / "report.html").is_file():
        out += ["## Discourse functions (stage 9)", "", f"`{rel(exp / 'analysis' / 'report.html')}`:", ""]
        out += [f"- {tidy(line)}" for line in _log_lines(exp, 9, r"X2=|permutation|significant")] + [""]
    if (exp / "gru" / "model.pt").is_file():
        out += ["## GRU generator (stage 10)", ""]
        trained = _log_lines(exp, 10, r"GRU generator, constraints")
        for line in _log_lines(exp, 10, r"copied it"):  # the sibling's training summary
            trained += [f"(copied) {t}" for t in _log_lines(Path(line.split()[0]).parents[1], 10,
                                                            r"GRU generator, constraints")]
        out += [f"- {tidy(line)}" for line in trained] + [""]
        compare = exp / "gru_synth" / "compare.json"
        if compare.is_file():
            motions = json.loads(compare.read_text())["motions"]
            first = next(iter(motions.values()))
            out += [f"Detections per minute of the retrieved gestures (stage-3 thresholds) in the first "
                    f"{first['seconds']:.0f} s of the held-out session: its recorded motion, and the motion the "
                    "DBN (stage 7) and the GRU synthesize from its speech under each constraint.", "",
                    "| motion | " + " | ".join(gestures) + " |", "|---|" + "---|" * len(gestures)]
            out += [f"| {label} | " + " | ".join(f"{row['per_minute'][g]:.1f}" for g in gestures) + " |"
                    for label, row in motions.items()] + [""]
    learned = [exp / "learned_retrieval" / f"{g}.json" for g in gestures]
    if all(p.is_file() for p in learned):
        out += ["## Learned retrieval (stage 11)", "",
                "The learned retriever (`learned_retriever`, docs/learned-retrieval.md): frame encoders trained "
                "from the examples at fit, the score the mean of raw and encoded DTAK; both thresholds by CV on the "
                "tune sessions, P/R/F on the search sessions.", "",
                "| gesture | plain P / R / F | learned P / R / F | ΔF | tune CV F plain → learned | encoders × steps "
                "| last loss | fit s |", "|---|---|---|---|---|---|---|---|"]
        for path in learned:
            r = json.loads(path.read_text())
            p, e = r["plain"], r["encoded"]
            out.append(f"| {r['gesture']} | {p['precision']:.2f} / {p['recall']:.2f} / {p['f']:.2f} "
                       f"| {e['precision']:.2f} / {e['recall']:.2f} / {e['f']:.2f} | {e['f'] - p['f']:+.2f} "
                       f"| {p['tune_f']:.2f} → {e['tune_f']:.2f} | {r['encoders']} × {r['steps']} "
                       f"| {' / '.join(f'{x:.3f}' for x in r['loss_last'])} | {r['seconds']['fit_and_train']:.0f} |")
        out.append("")
    times = []
    for k in range(12):
        marker = exp / ".done" / str(k)
        if marker.is_file():
            sec = [line.split()[1] for line in marker.read_text().splitlines() if line.startswith("seconds ")]
            times.append(f"{k}: {sec[0] if sec else '?'} s")
    out += ["## Time per stage", "", ", ".join(times) + ".", ""]
    write_text(args.out, "\n".join(out))
    print(f"{args.out}: results of {exp}")


def build_parser() -> argparse.ArgumentParser:
    """The steps' parser: every numeric option takes a type of ``torchgesture.cli._args``, so a bad
    value in a recipe's configuration stops the step while it parses, before it reads anything."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="step", required=True)

    for name, run in (("reduce", step_reduce), ("prefilter", step_prefilter), ("tune", step_tune)):
        p = sub.add_parser(name)
        add_retrieval_arguments(p)
        p.add_argument("--out", type=Path, required=True, help="output file; {gesture} is replaced by the gesture")
        if name == "tune":
            p.add_argument("--truth", type=Path, required=True)
            p.add_argument("--policy", type=_policy, default="cv", help="cv | examples | a number")
            p.add_argument("--folds", type=_folds, default=3)
        p.set_defaults(run=run)

    p = sub.add_parser("evaluate")
    p.add_argument("corpus", type=Path)
    p.add_argument("--detections", type=Path, nargs="+", required=True)
    p.add_argument("--thresholds", type=Path, nargs="*", default=[])
    p.add_argument("--region", required=True)
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(run=step_evaluate)

    p = sub.add_parser("synth-inputs")
    p.add_argument("corpus", type=Path)
    p.add_argument("--session", required=True)
    p.add_argument("--seconds", type=non_negative, default=0.0, help="0 = the whole session")
    p.add_argument("--out", type=Path, required=True, help="directory")
    p.set_defaults(run=step_synth_inputs)

    p = sub.add_parser("compare-synth")
    add_retrieval_arguments(p)
    p.add_argument("--thresholds", type=Path, nargs="+", required=True, help="threshold JSONs of stage 3")
    p.add_argument("--motion", nargs="+", required=True, metavar="LABEL=NPZ", help="the clips to search")
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(run=step_compare_synth)

    p = sub.add_parser("learned-retrieval")
    add_retrieval_arguments(p)
    p.add_argument("--truth", type=Path, required=True)
    p.add_argument("--folds", type=_folds, default=3)
    p.add_argument("--steps", type=positive_int, default=60, help="encoder training steps")
    p.add_argument("--dim", type=positive_int, default=12, help="embedding dimension")
    p.add_argument("--encoder-sigma", type=positive, default=0.5, help="kernel width on the embeddings")
    p.add_argument("--gamma", type=positive, default=0.05, help="soft-DTAK smoothing")
    p.add_argument("--temperature", type=positive, default=0.05, help="InfoNCE temperature")
    p.add_argument("--seed", type=int, default=0, help="the first encoder's training seed (then +1, ...)")
    p.add_argument("--encoders", type=positive_int, default=2, help="encoders trained and averaged")
    p.add_argument("--raw-weight", type=fraction, default=0.5, help="the raw-angle DTAK's share of the score")
    p.add_argument("--encoder-contrast", choices=("true", "false"), default="false",
                   help="contrast in the learned retriever's decision")
    p.add_argument("--out", type=Path, required=True,
                   help="output stem ({gesture} is replaced): STEM.json and STEM_encoder_K.pt")
    p.set_defaults(run=step_learned_retrieval)

    p = sub.add_parser("clips")
    p.add_argument("corpus", type=Path)
    p.add_argument("--detections", type=Path, nargs="+", required=True)
    p.add_argument("--count", type=positive_int, default=3)
    p.add_argument("--pad", type=non_negative, default=0.5)
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(run=step_clips)

    p = sub.add_parser("results")
    p.add_argument("exp", type=Path)
    p.add_argument("--title", default="the default configuration")
    p.add_argument("--command", default="./run.sh", help="the command that made the exp dir, for the record")
    p.add_argument("--recipe-dir", type=Path, default=None, help="paths are shown relative to it")
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(run=step_results)

    p = sub.add_parser("corpus-id")
    p.add_argument("corpus", type=Path)
    p.set_defaults(run=step_corpus_id)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.run(args)
    except Exception as err:
        errors = sys.modules.get("torchgesture.errors")  # not imported by the light steps
        if errors is None or not isinstance(err, errors.TorchGestureError):
            raise
        print(f"steps.py {args.step}: error: {err}", file=sys.stderr)
        return 2
    return 0


def batch(argv: list[str]) -> int:
    """Run ``ITEM --- ITEM ...`` in order, stopping at the first failure; an item is a step
    (``clips ...``) or a CLI call (``torchgesture render ...``)."""
    import shlex

    items, item = [], []
    for a in argv:
        if a == "---":
            items.append(item)
            item = []
        else:
            item.append(a)
    items.append(item)
    for item in filter(None, items):
        if item[0] == "torchgesture":
            from torchgesture.cli.__main__ import main as cli

            print(f"+ {shlex.join(item)}", flush=True)
            code = cli(item[1:])
        else:
            code = main(item)
        sys.stdout.flush()
        if code:
            return code
    return 0


if __name__ == "__main__":
    sys.exit(batch(sys.argv[2:]) if sys.argv[1:2] == ["batch"] else main())
