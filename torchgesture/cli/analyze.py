"""Relate detected gestures to discourse functions: plots, tables, statistics and an HTML report.

CORPUS is a corpus directory (motion files plus annotations). --detections are gesture spans
(CSV session,start,end,label[,score], or any annotation file: TextGrid, ELAN, ANVIL); several files
are pooled. --tier names the discourse-function tier: a tier of the corpus's sessions (e.g.
"discourse" from NAME.eaf or discourse.csv), an annotation file, or FILE:TIER for one tier of a
multi-tier file.

Writes to --out: report.html (self-contained: inline CSS, images embedded, can be mailed),
discourse_head.png / discourse_hands.png (the paper's Figures 5 and 6), discourse_REGION.csv (the
numbers), association.csv (the permutation tests), counts.csv (detections per session and
gesture), retrieval.csv (precision/recall, with --truth) and examples/*.png (contact sheets of the
best detections, when the render extra is installed). See docs/analysis.md.

examples:
  torchgesture analyze data/synthetic --detections data/synthetic/truth.csv --tier discourse --out report/
  torchgesture analyze corpus/ --detections shake.csv nod.csv so_what.csv --tier take.eaf:functions \\
      --truth corpus/truth.csv --permutations 5000 --out report/
"""
from __future__ import annotations

from ._args import count, level, positive, positive_int

NAME = "analyze"
HELP = "relate detected gestures to discourse functions (plots, permutation tests, HTML report)"


def add_arguments(parser) -> None:
    parser.add_argument("corpus", help="corpus directory")
    parser.add_argument("--detections", nargs="+", required=True, metavar="DET",
                        help="detection files (CSV session,start,end,label[,score], or TextGrid/ELAN/ANVIL); pooled")
    parser.add_argument("--tier", default="discourse",
                        help="discourse-function tier: a session tier name, an annotation file, or FILE:TIER "
                             "(default: discourse)")
    parser.add_argument("--out", required=True, help="output directory (created)")
    parser.add_argument("--truth", help="ground-truth gesture spans, for Table-2-style precision and recall")
    parser.add_argument("--permutations", type=positive_int, default=1000,
                        help="permutations of the association tests (default 1000)")
    parser.add_argument("--null", choices=("shift", "labels"), default="shift",
                        help="permutation scheme: circularly shift each session's gestures (default) or shuffle "
                             "the discourse labels among each session's spans")
    parser.add_argument("--seed", type=count, default=0, help="seed of the permutations (default 0)")
    parser.add_argument("--fps", type=positive, default=100.0, help="analysis frame rate in Hz (default 100)")
    parser.add_argument("--alpha", type=level, default=0.05, help="significance level of the marked cells (default 0.05)")
    parser.add_argument("--regions", nargs="+", choices=("head", "hands"), default=["head", "hands"],
                        help="regions to analyse (default: head hands)")
    parser.add_argument("--thumbnails", type=count, default=1,
                        help="contact sheets of the N best detections per gesture (default 1; 0: none)")
    parser.add_argument("--title", default=None, help="report title (default: from the corpus name)")
    parser.add_argument("--profile", default=None, help="BVH skeleton profile (default: detect from joint names)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _read_spans(path) -> list:
    """Every span of an annotation file, all tiers pooled."""
    from ..io import read_annotations

    return [s for spans in read_annotations(path).values() for s in spans]


def _discourse(arg: str, tiers: dict[str, dict[str, list]]) -> tuple[list, str]:
    """The discourse spans named by ``--tier`` and a description of where they came from."""
    from pathlib import Path

    from ..errors import FormatError, TorchGestureError
    from ..io import read_annotations

    path, tier = Path(arg), None
    if not path.is_file() and ":" in arg and Path(arg.rsplit(":", 1)[0]).is_file():
        path, tier = Path(arg.rsplit(":", 1)[0]), arg.rsplit(":", 1)[1]
    if path.is_file():
        found = read_annotations(path)
        if tier is None:
            if len(found) != 1:
                raise FormatError(path, f"holds {len(found)} tiers ({', '.join(found) or 'none'}); "
                                  f"pick one with --tier {path}:TIER")
            tier = next(iter(found))
        if tier not in found:
            raise FormatError(path, f"no tier {tier!r} (tiers: {', '.join(found) or 'none'})")
        return found[tier], f"{path} (tier {tier!r})"
    spans = [s for session_tiers in tiers.values() for s in session_tiers.get(arg, ())]
    if not any(arg in t for t in tiers.values()):
        names = sorted({name for t in tiers.values() for name in t})
        raise TorchGestureError(f"no session has a tier {arg!r} and no such file exists; the sessions' tiers are: "
                                f"{', '.join(names) or 'none'}")
    return spans, f"session tier {arg!r}"


def _tune_sessions(root, truth) -> tuple[list[str], str]:
    """The fully annotated sessions: the ``tune`` rows of ``splits.csv`` when the corpus has one."""
    import csv

    path = root / "splits.csv"
    if path.is_file():
        with open(path, newline="", encoding="utf-8-sig") as f:
            rows = list(csv.DictReader(f))
        tune = sorted({r["session"].strip() for r in rows if (r.get("split") or "").strip() == "tune" and r.get("session")})
        if tune:
            return tune, f"the tune sessions of {path.name}"
    return sorted({t.session for t in truth}), "every session with ground truth"


def _check_sessions(spans, durations, where) -> None:
    from ..errors import FormatError

    unknown = sorted({s.session for s in spans} - set(durations))
    if unknown:
        raise FormatError(where, f"session(s) not in the corpus: {', '.join(map(repr, unknown[:5]))}"
                          f"{', ...' if len(unknown) > 5 else ''}")


def run(args) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from ..analysis import (REGION_GESTURES, association_test, plot_distribution, write_association_csv,
                            write_distribution_csv, write_table)
    from ..io import Corpus
    from ..report import contact_sheets, count_table, html_report, write_report

    corpus = Corpus(args.corpus, profile=args.profile)
    if not len(corpus):
        from ..errors import FormatError

        raise FormatError(corpus.root, "no motion files (.bvh, .npz) in the corpus directory")
    durations, tiers = {}, {}
    for name in tqdm(corpus.names, desc="sessions", unit="session", disable=args.no_progress):
        session = corpus[name]
        durations[name], tiers[name] = session.duration, session.tiers
    detections = []
    for path in args.detections:
        spans = _read_spans(path)
        _check_sessions(spans, durations, path)
        detections += spans
    discourse, source = _discourse(args.tier, tiers)
    _check_sessions(discourse, durations, args.tier)
    truth = []
    if args.truth:
        truth = _read_spans(args.truth)
        _check_sessions(truth, durations, args.truth)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    notes, associations, figures = [], [], {}
    known = {g for gs in REGION_GESTURES.values() for g in gs}
    other = sorted({d.label for d in detections} - known)
    if other:
        notes.append(f"Labels outside the paper's gestures are counted but not analysed: {', '.join(other)}.")
    for region in args.regions:
        if not any(d.label in REGION_GESTURES[region] for d in detections):
            notes.append(f"Region {region}: no detection of {', '.join(REGION_GESTURES[region])}; not analysed.")
            continue
        assoc = association_test(detections, discourse, region, durations, fps=args.fps,
                                 n_permutations=args.permutations, null=args.null, seed=args.seed,
                                 progress=not args.no_progress)
        figures[region] = out / f"discourse_{region}.png"
        plot_distribution(assoc.distribution, assoc, path=figures[region], alpha=args.alpha)
        write_distribution_csv(out / f"discourse_{region}.csv", assoc.distribution, assoc)
        associations.append(assoc)
        sig = ", ".join(f"{c.function}/{c.gesture} {c.direction} (q={c.q:.4g})" for c in assoc.significant(args.alpha)[:5])
        print(f"{region}: X2={assoc.statistic:.4g} permutation p={assoc.p_value:.3g}"
              f"{'; ' + sig if sig else '; no significant cell'}")
    if associations:
        write_association_csv(out / "association.csv", associations)
    sessions, gestures, counts = count_table(detections, corpus.names)
    write_table(out / "counts.csv", ("session", "gesture", "count"),
                [[s, g, int(counts[i, k])] for i, s in enumerate(sessions) for k, g in enumerate(gestures)])

    retrieval = None
    parameters = {"corpus": str(corpus.root), "sessions": len(corpus), "detections": ", ".join(args.detections),
                  "discourse functions": source, "analysis rate": f"{args.fps:g} Hz",
                  "permutations": f"{args.permutations} ({args.null}, seed {args.seed})", "alpha": args.alpha}
    if args.truth:
        from ..evaluate import gesture_report
        from ..retrieval import GESTURE_REGION

        tune, why = _tune_sessions(corpus.root, truth)
        retrieval = gesture_report(detections, truth, tune_sessions=tune, regions=GESTURE_REGION)
        retrieval.to_csv(out / "retrieval.csv")
        parameters["ground truth"] = f"{args.truth} (recall on {why}: {len(tune)})"

    thumbnails, note = contact_sheets(corpus, detections, out / "examples", per_gesture=args.thumbnails)
    html = html_report(detections, associations, figures=figures, retrieval=retrieval, thumbnails=thumbnails,
                       thumbnail_note=note, sessions=corpus.names, parameters=parameters, notes=notes,
                       title=args.title or f"Gestures and discourse functions: {corpus.root.name}", alpha=args.alpha)
    report = write_report(out / "report.html", html)
    if thumbnails:
        print(f"wrote {len(thumbnails)} contact sheet(s) to {out / 'examples'}")
    if note and args.thumbnails:
        print(note)
    print(f"wrote {report}")
    return 0
