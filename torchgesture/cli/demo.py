"""Run the whole pipeline on the built-in synthetic corpus and leave results a person can open.

Steps: make a corpus with planted gestures → retrieve each of the five gestures (threshold
cross-validated on the annotated ``tune`` sessions) → evaluate against the ground truth → train
the head and hands DBNs on the retrieved gestures → synthesize motion from a held-out session's
speech with and without a constraint → render a side-by-side preview video → the discourse
report. ``OUT/index.html`` links everything.
"""
from __future__ import annotations

import csv
import html
import json
import time
from pathlib import Path

from ._args import positive, positive_int

NAME = "demo"
HELP = "run the end-to-end job on the synthetic corpus (make-corpus → retrieve → DBN → render → report)"

#: The paper's gestures by region, in the order the demo retrieves them.
GESTURES = {"head": ("shake", "nod"), "hands": ("so_what", "to_fro", "regress")}
#: ``retrieve`` features per region, as the recipes' ``retrieval_velocity``: the nods and shakes are
#: velocity bursts, found far more precisely with the angles' velocities appended (docs/dbn.md).
RETRIEVAL_FEATURES = {"head": ("--velocity",), "hands": ()}
#: ``train-dbn`` structure per region: the DBN that met the most constraint-fidelity goals, as the
#: recipes use it (docs/dbn.md): 16 states, some reserved per gesture with held means. A test
#: (tests/test_recipes.py) keeps both tables equal to the recipes' default configs.
DBN_STRUCTURE = {"head": ("--exclusive", 6, "--mean-prior", "inf"),
                 "hands": ("--exclusive", 4, "--mean-prior", "inf")}


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="results/demo", help="output directory (default results/demo)")
    parser.add_argument("--minutes", type=positive, default=8.0, help="length of the synthetic corpus (default 8)")
    parser.add_argument("--seed", type=int, default=0, help="corpus seed (default 0)")
    parser.add_argument("--dbn-iter", type=positive_int, default=30, help="EM iterations of each DBN (default 30)")
    parser.add_argument("--no-render", action="store_true", help="skip the preview video (no GL needed)")


def _step(title: str) -> None:
    print(f"\n== {title}", flush=True)


def _sessions_by_split(corpus_dir: Path) -> dict[str, list[str]]:
    splits: dict[str, list[str]] = {}
    with open(corpus_dir / "splits.csv", newline="") as f:
        for row in csv.DictReader(f):
            splits.setdefault(row["split"], []).append(row["session"])
    return splits


def run(args) -> int:
    from ..evaluate import gesture_report
    from ..io._atomic import atomic_path
    from ..io.annotations import read_csv, write_csv
    from .__main__ import main as cli

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    corpus = out / "corpus"
    began = time.perf_counter()

    def call(*argv: str) -> None:
        if cli([str(a) for a in argv]) != 0:
            raise SystemExit(f"demo: `torchgesture {' '.join(map(str, argv))}` failed")

    _step(f"1/6 synthetic corpus: {args.minutes:g} minutes, seed {args.seed}")
    call("make-corpus", corpus, "--minutes", args.minutes, "--seed", args.seed, "--overwrite", "--quiet")
    splits = _sessions_by_split(corpus)
    truth = read_csv(corpus / "truth.csv")
    tune_csv = out / "tune_truth.csv"
    write_csv(tune_csv, [s for s in truth if s.session in set(splits.get("tune", []))])

    _step("2/6 retrieval of the five gestures")
    # the example sessions are not searched: finding the examples themselves proves nothing
    searched = sorted(set(splits.get("tune", [])) | set(splits.get("search", [])))
    detections: dict[str, Path] = {}
    for region, gestures in GESTURES.items():
        for gesture in gestures:
            det = out / "detections" / f"{gesture}.csv"
            det.parent.mkdir(exist_ok=True)
            call("retrieve", corpus, "--examples", corpus / "examples.csv", "--gesture", gesture,
                 "--region", region, "--tune", tune_csv, "--sessions", ",".join(searched), "--out", det,
                 "--elan", det.parent / "elan", "--anvil", det.parent / "anvil",
                 "--summary", det.with_suffix(".json"), *RETRIEVAL_FEATURES[region], "--quiet")
            detections[gesture] = det

    _step("3/6 evaluation against the planted ground truth")
    found = [s for det in detections.values() for s in read_csv(det)]
    regions = {g: region for region, gestures in GESTURES.items() for g in gestures}
    thresholds = {g: json.loads(det.with_suffix(".json").read_text())["threshold"] for g, det in detections.items()}
    report = gesture_report(found, [s for s in truth if s.session in set(searched)],
                            tune_sessions=splits.get("tune", []), regions=regions, thresholds=thresholds)
    report.to_csv(out / "table2.csv")
    table = report.to_markdown()
    with atomic_path(out / "table2.md") as tmp:
        tmp.write_text(table + "\n")
    print(table)

    _step("4/6 gesture-constrained DBNs trained on the retrieved gestures")
    models = {}
    for region, gestures in GESTURES.items():
        models[region] = out / f"dbn_{region}.pt"
        call("train-dbn", corpus, "--detections", *[detections[g] for g in gestures], "--region", region,
             *DBN_STRUCTURE[region], "--out", models[region], "--max-iter", args.dbn_iter, "--quiet")

    _step("5/6 synthesis from held-out speech")
    held_out = sorted(splits.get("search", []) or splits.get("tune", []))[0]
    audio = corpus / f"{held_out}.wav"
    synth = out / "synth"
    synth.mkdir(exist_ok=True)
    for constraint in ("nod", "shake", "none"):
        call("synthesize", "--model", models["head"], "--audio", audio, "--constraint", constraint,
             "--out", synth / f"head_{constraint}.npz")
    for constraint in ("regress", "none"):
        call("synthesize", "--model", models["hands"], "--audio", audio, "--constraint", constraint,
             "--out", synth / f"hands_{constraint}.npz")

    video = out / "preview_nod_vs_none.mp4"
    sheet = out / "contact_sheet.png"
    if args.no_render:
        print("preview skipped (--no-render)")
    else:
        call("render", synth / "head_nod.npz", synth / "head_none.npz", "--audio", audio,
             "--titles", "constrained: nod,unconstrained", "--out", video)
        call("render", corpus / f"{held_out}.bvh", "--out", sheet)

    _step("6/6 discourse-function report")
    report_dir = out / "report"
    call("analyze", corpus, "--detections", *detections.values(), "--tier", "discourse",
         "--truth", corpus / "truth.csv", "--out", report_dir, "--no-progress")

    index = out / "index.html"
    _write_index(index, out, table, video if video.exists() else None, sheet if sheet.exists() else None,
                 report_dir / "report.html", detections)
    print(f"\ndone in {time.perf_counter() - began:.0f} s. Open {index.resolve()}")
    print(f"  retrieval table : {(out / 'table2.md').resolve()}")
    print(f"  detections      : {(out / 'detections').resolve()}/*.csv, elan/*.eaf, anvil/*.anvil")
    if video.exists():
        print(f"  preview video   : {video.resolve()}")
    print(f"  report          : {(report_dir / 'report.html').resolve()}")
    return 0


def _write_index(path: Path, out: Path, table: str, video, sheet, report: Path, detections) -> None:
    from ..io._atomic import atomic_path

    def rel(p: Path) -> str:
        return html.escape(str(Path(p).resolve().relative_to(out.resolve())))

    parts = ["<!doctype html><meta charset='utf-8'><title>torchgesture demo</title>",
             "<style>body{font-family:sans-serif;max-width:60em;margin:2em auto}pre{background:#f4f4f4;padding:1em}</style>",
             "<h1>torchgesture demo on the synthetic corpus</h1>",
             f"<p><a href='{rel(report)}'>Discourse-function report</a></p>",
             "<h2>Retrieval (Table 2 style)</h2>", f"<pre>{html.escape(table)}</pre>",
             "<h2>Detections</h2><ul>",
             *[f"<li><a href='{rel(p)}'>{html.escape(g)}</a></li>" for g, p in detections.items()], "</ul>"]
    if video is not None:
        parts += ["<h2>Synthesized head motion: constrained on nod vs unconstrained</h2>",
                  f"<video controls width='100%' src='{rel(video)}'></video>"]
    if sheet is not None:
        parts += ["<h2>A recorded session</h2>", f"<img width='100%' src='{rel(sheet)}'>"]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(parts) + "\n")
