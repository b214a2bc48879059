"""Regenerate docs/results.md: run every results script in turn, each writing its own section.

    python benchmarks/results.py                        # every section (table2, discourse, few-examples: ~11 min)
    python benchmarks/results.py --only table2,discourse
    python benchmarks/results.py --quick                # a small run of each, to check they work

Sections, in page order (each a ``<!-- BEGIN name -->`` block written by ``benchmarks/_results.py``
``write_section``; figures under ``docs/img/results/``):

- ``table2``: Table 2 on a fresh synthetic corpus, as ``make demo`` makes it (8 minutes, seed 0,
  threshold by 3-fold CV on the ``tune`` sessions, the ``tune`` and ``search`` sessions searched);
- ``discourse``: the discourse-function figures and permutation tests on a 30-minute synthetic
  corpus (seed 0, truth spans as detections), with and without the planted relation;
- ``few-examples``: the few-example study (:mod:`torchgesture.few_examples`) on the 10-minute
  seed-1 synthetic corpus and on the Bandai-Namco streams (``--data``; skipped without them);
- ``peers``: ``benchmarks/retrieval_peers.py``;
- ``heldout``: ``benchmarks/heldout_corpora.py`` (issue #3's verdict over every held-out corpus);
- ``synthesis``: ``benchmarks/synthesis_eval.py``.

The first three are in this file (``--section NAME`` runs one); every section runs in its own
subprocess, so one failing does not stop the others (the exit status says whether any failed),
and a script that is missing is skipped with a message. ``--quick`` passes ``--quick`` on: every
section then runs at a small size and says so in its text — do not commit a quick page.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

#: Section name → script (None: a section of this file), in page order.
SECTIONS = {"table2": None, "discourse": None, "few-examples": None,
            "peers": "benchmarks/retrieval_peers.py", "heldout": "benchmarks/heldout_corpora.py",
            "synthesis": "benchmarks/synthesis_eval.py"}
#: The regions of the paper's gestures, in the demo's order.
SYNTH_GESTURES = {"head": ("shake", "nod"), "hands": ("so_what", "to_fro", "regress")}
BANDAI_TARGETS = ("wave_both", "wave_left", "wave_right", "bye", "byebye", "guide")
#: Random subsets per size in the few-example study: every single example for n = 1 (~13 min for
#: both corpora on 2 shared cores).
DRAWS = 8


def _quick_note(quick: bool) -> str:
    return "\n\n**Quick run (`--quick`): small sizes, not the page's numbers.**" if quick else ""


def _splits(corpus: Path) -> dict[str, list[str]]:
    from torchgesture.datasets.synthetic import read_splits

    out: dict[str, list[str]] = {}
    for name, split in read_splits(corpus / "splits.csv").items():
        out.setdefault(split, []).append(name)
    return {k: sorted(v) for k, v in out.items()}


def _date() -> str:
    return time.strftime("%Y-%m-%d")


# --------------------------------------------------------------------------------------------
# table2


def section_table2(quick: bool, work: Path) -> str:
    from torchgesture.datasets.synthetic import make_corpus
    from torchgesture.evaluate import gesture_report
    from torchgesture.io.annotations import read_csv
    from torchgesture.retrieval import GestureRetriever

    minutes, seed = (6.0, 0) if quick else (8.0, 0)
    corpus = work / "table2"
    make_corpus(corpus, minutes=minutes, seed=seed)
    splits = _splits(corpus)
    truth = read_csv(corpus / "truth.csv")
    tune = splits.get("tune", [])
    searched = sorted(set(tune) | set(splits.get("search", [])))
    found, thresholds, regions = [], {}, {}
    for region, gestures in SYNTH_GESTURES.items():
        for g in gestures:
            # what `torchgesture retrieve --tune` does (and `make demo` runs)
            r = GestureRetriever.default().fit(corpus, corpus / "examples.csv", g, region)
            r.fit_threshold([s for s in truth if s.session in set(tune)], sessions=tune)
            found += r.retrieve(searched)
            thresholds[g], regions[g], method = r.decision_threshold, region, r.threshold_fit_.method
            print(f"table2: {g} threshold {r.decision_threshold:.4g}, {r.threshold_source}", flush=True)
    report = gesture_report(found, [s for s in truth if s.session in set(searched)], tune_sessions=tune,
                            regions=regions, thresholds=thresholds)
    tuned = [row.tune for row in report.rows if row.tune is not None]

    def span(metric: str) -> str:
        values = [100 * getattr(t, metric) for t in tuned]
        return f"{min(values):.0f}–{max(values):.0f} %"

    n_ex = len(splits.get("examples", []))
    return f"""## Retrieval, Table-2 style, on the synthetic corpus

The corpus of `make demo` ({minutes:g} minutes, seed {seed}; measured {_date()}): examples from the {n_ex}
`examples` sessions, the threshold by 3-fold cross-validation on the {len(tune)} annotated `tune`
sessions (folds: {"whole sessions" if method == "sessions" else "thirds of time of every session"}), the
{len(tune)} `tune` and {len(splits.get('search', []))} `search` sessions searched
(`GestureRetriever.default()`, as `torchgesture retrieve --tune` runs it):

{report.to_markdown()}

"Searched" precision is over every searched session (the paper's "19 sessions" column); the tune
columns are over the fully annotated sessions (the paper's `Samples_Test&Dev`). Over the five
gestures the tune precision is {span("precision")}, recall {span("recall")} and F {span("f")}; the paper
reports 85–96 % precision and 42–68 % recall on its (real) data.{_quick_note(quick)}"""


# --------------------------------------------------------------------------------------------
# discourse


def section_discourse(quick: bool, work: Path) -> str:
    from _results import figure_path

    from torchgesture.analysis import association_test, plot_distribution
    from torchgesture.datasets.synthetic import generate_corpus
    from torchgesture.io import Span

    minutes, perms = (10.0, 999) if quick else (30.0, 4999)
    tests = {}
    for strength in (1.0, 0.0):
        c = generate_corpus(minutes, seed=0, audio=False, relation_strength=strength)
        durations = {s.name: s.duration for s in c.sessions}
        detections = [Span(s.start, s.end, s.label, s.session, 1.0) for s in c.truth]
        for region in ("head", "hands"):
            res = association_test(detections, c.discourse, region, durations, n_permutations=perms)
            tests[strength, region] = res
            if strength == 1.0:
                plot_distribution(res.distribution, res, path=figure_path(f"discourse_{region}.png"), dpi=80)
            print(f"discourse: strength {strength:g} {region} p={res.p_value:.3g}, "
                  f"{len(res.significant())} significant cells", flush=True)

    def cells(res) -> str:
        sig = res.significant()
        if not sig:
            return "no cell significant"
        over = [f"{c.function}/{c.gesture}" for c in sig if c.direction == "over"]
        under = [f"{c.function}/{c.gesture}" for c in sig if c.direction != "over"]
        parts = [f"over-represented: {', '.join(over)}" if over else "", f"under-represented: {', '.join(under)}"
                 if under else ""]
        return "; ".join(p for p in parts if p)

    on_h, on_a, off_h, off_a = (tests[1.0, "head"], tests[1.0, "hands"], tests[0.0, "head"], tests[0.0, "hands"])
    n_off = len(off_h.significant()) + len(off_a.significant())
    return f"""## Discourse functions

The truth spans of a {minutes:g}-minute synthetic corpus (seed 0) as detections, {perms} permutations
(`null="shift"`; details in [Discourse functions](analysis.md)); ▲/▼ mark the cells over/under-represented
with q < 0.05:

![head gestures across discourse functions](img/results/discourse_head.png)

![hand gestures across discourse functions](img/results/discourse_hands.png)

With the planted relations the global test gives permutation p = {on_h.p_value:.3g} (head) and
{on_a.p_value:.3g} (hands); head: {cells(on_h)}; hands: {cells(on_a)}. The same corpus with the relation
switched off (`--relation-strength 0`) gives p = {off_h.p_value:.2f} (head) and {off_a.p_value:.2f} (hands), with
{n_off or "no"} significant cell{'s' if n_off > 1 else ''}.{_quick_note(quick)}"""


# --------------------------------------------------------------------------------------------
# few-examples


def _study_text(name: str, study, figure: str, csv_name: str) -> str:
    import numpy as np

    common = sorted(set.intersection(*(set(study.sizes(g)) for g in study.gestures)))

    def mean(metric: str) -> str:
        """Mean over the gestures of the per-size mean of ``metric``, for the sizes all share."""
        per = {n: [study.summary(g, metric)[1][study.sizes(g).index(n)] for g in study.gestures] for n in common}
        return ", ".join(f"n = {n}: {np.mean(v):.2f}" for n, v in per.items())

    return f"""F on the search sessions ({', '.join(study.search)}), mean (min–max) over the draws; `truth` is
the number of truth spans there. Mean F over the gestures: {mean("f")}.

{study.to_markdown(wide=True)}

The pooled out-of-fold F of the threshold CV on the tune sessions (a second held-out estimate, on
more truth; the dashed line of the figure); mean over the gestures: {mean("tune_f")}.

{study.to_markdown(wide=True, metric="tune_f")}

![{name}: P, R, F against the number of examples](img/results/{figure})

Every run (gesture, n, draw, P, R, F, threshold, detections, examples used): [{csv_name}](img/results/{csv_name})."""


def section_few_examples(quick: bool, work: Path, data: Path) -> str:
    from _results import figure_path

    from torchgesture.datasets.bandai import build_bandai_corpus
    from torchgesture.datasets.synthetic import make_corpus
    from torchgesture.few_examples import FewExampleStudy, few_example_study, plot_few_examples
    from torchgesture.io.annotations import read_csv

    draws = 1 if quick else DRAWS
    parts, seconds = [], {}

    synth = work / "few_synthetic"
    make_corpus(synth, minutes=10.0, seed=1)
    splits = _splits(synth)
    tune = [s for s in read_csv(synth / "truth.csv") if s.session in set(splits["tune"])]
    studies = []
    for region, gestures in SYNTH_GESTURES.items():
        labels = [g for g in gestures if not quick or g == "nod"]
        if labels:
            studies.append(few_example_study(synth, synth / "examples.csv", labels, region, draws=draws, tune=tune,
                                             search=splits["search"], seed=0))

    def report(study, key: str, corpus: str, heading: str, title: str) -> None:
        """The study's CSV, plot and text under ``heading``."""
        seconds[corpus] = study.seconds
        study.to_csv(figure_path(f"few_examples_{key}.csv"))
        plot_few_examples(study, figure_path(f"few_examples_{key}.png"),
                          title=f"{title}: mean and range over up to {draws} draws")
        parts.append(f"### {heading}\n\n" + _study_text(corpus, study, f"few_examples_{key}.png",
                                                          f"few_examples_{key}.csv"))

    report(FewExampleStudy.concat(studies), "synthetic", "synthetic", "Synthetic corpus",
           "synthetic corpus (10 min, seed 1)")

    root = data / "bandai-namco"
    if root.is_dir():
        bandai = work / "few_bandai"
        build_bandai_corpus(bandai, root)
        search = sorted(n.stem for n in bandai.glob("bandai_search_*.npz"))
        labels = ["wave_right"] if quick else list(BANDAI_TARGETS)
        study = few_example_study(bandai, bandai / "examples.csv", labels, "hands", draws=draws,
                                  tune=bandai / "tune.csv", search=search, seed=0)
        report(study, "bandai", "Bandai-Namco", "Bandai-Namco streams", "Bandai-Namco streams")
    else:
        print(f"few-examples: no Bandai-Namco data at {root}; that part is skipped", flush=True)
        parts.append(f"### Bandai-Namco streams\n\nNot run: no Bandai-Namco data at `{root}` (`--data`).")
    took = ", ".join(f"{k} {v / 60:.1f} min" for k, v in seconds.items())
    return f"""## Few examples: retrieval against the number of examples

For each gesture and n = 1, 2, 4, … and all its examples (8 per synthetic gesture, 6 per
Bandai-Namco target), up to {draws} distinct random subsets of n examples (one for all of them; seed 0)
each fit `GestureRetriever.default()`; the threshold is the 3-fold CV on the tune sessions (one
example has no leave-one-out score, so the examples-only threshold does not exist for n = 1) and
P/R/F (the paper's overlap rule) are measured on the held-out search sessions. Measured {_date()}
({took} on 2 shared cores; `torchgesture few-examples` runs one corpus). What the figures show is
discussed in [Discourse functions → Few-example study](analysis.md#few-example-study).

{chr(10).join(p + chr(10) for p in parts)}{_quick_note(quick)}"""


# --------------------------------------------------------------------------------------------
# driver


def run_section(name: str, quick: bool, data: Path) -> None:
    from _results import write_section

    with tempfile.TemporaryDirectory(prefix=f"results-{name}-") as tmp:
        work = Path(tmp)
        if name == "table2":
            text = section_table2(quick, work)
        elif name == "discourse":
            text = section_discourse(quick, work)
        elif name == "few-examples":
            text = section_few_examples(quick, work, data)
        else:
            raise SystemExit(f"no section {name!r} in this file")
    write_section(name, text)
    print(f"wrote section {name!r} of docs/results.md", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--only", metavar="NAME[,NAME]", help=f"only these sections ({', '.join(SECTIONS)})")
    p.add_argument("--quick", action="store_true", help="a small run of every section (to check that it works)")
    data = Path(os.environ.get("TORCHGESTURE_DATA", ROOT.parent / "shared" / "data"))
    p.add_argument("--data", type=Path, default=data, help="real data (default ../shared/data, or $TORCHGESTURE_DATA)")
    p.add_argument("--section", help=argparse.SUPPRESS)  # run one section of this file (the driver's subprocess)
    args = p.parse_args(argv)
    if args.section:
        run_section(args.section, args.quick, args.data)
        return 0
    names = list(SECTIONS)
    if args.only:
        names = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = [n for n in names if n not in SECTIONS]
        if unknown:
            p.error(f"unknown section(s) {', '.join(unknown)}; sections: {', '.join(SECTIONS)}")
    failed, began = [], time.perf_counter()
    for name in names:
        script = SECTIONS[name]
        if script is None:
            cmd = [sys.executable, __file__, "--section", name, "--data", str(args.data)]
        elif (ROOT / script).is_file():
            cmd = [sys.executable, str(ROOT / script)]
        else:
            print(f"== {name}: skipped, {script} does not exist (yet)", flush=True)
            continue
        cmd += ["--quick"] if args.quick else []
        print(f"== {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call(cmd, cwd=ROOT)
        print(f"== {name}: {'done' if rc == 0 else f'FAILED (exit {rc})'} in {time.perf_counter() - t0:.0f} s",
              flush=True)
        if rc:
            failed.append(name)
    print(f"results: {len(names) - len(failed)} of {len(names)} section(s) in {time.perf_counter() - began:.0f} s"
          + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
