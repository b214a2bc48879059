"""Issue #3's verdict: the end-to-end methods of ``retrieval_peers.py`` on every Bandai-Namco
corpus but the development ones.

The peers benchmark measures everything (variants, ablation, exclusion zones) on the corpus of
seed 0 and the end-to-end methods on four more (seeds 6–9). One corpus's bye, byebye and guide F
rest on 4–5 search clips each, so a mean over five corpora moves by several hundredths with the
draw of the corpora (its standard error is about 0.06). This script runs the same methods under the
same protocol (``retrieval_peers.run_target`` without the variants, the ablation and the other
training draws: ``tg``, ``tg no contrast``, ``tg learned`` and MASS and sDTW on the angles and on
the kinematic features) on the corpora ``build_bandai_corpus(seed=k)`` of every seed but the
development seeds 1–5 (on which the learned retriever's settings were chosen), decides the verdict
over them (:func:`verdict`) and writes ``docs/results-heldout.md`` and the ``heldout`` section of
``docs/results.md``.

    python benchmarks/heldout_corpora.py --jobs 2                    # seeds 0, 6–35: ~2.5 h on 2 cores
    python benchmarks/heldout_corpora.py --seeds 0,6-9 --draws --jobs 2  # + the other training draws there, ~5 min a corpus
    python benchmarks/heldout_corpora.py --from-cache                # rewrite the pages from the saved rows
    python benchmarks/heldout_corpora.py --quick                     # one corpus, one target: writes nothing

Rows are saved per corpus in ``--work/heldout_rows.pkl``: a later run with other seeds adds to
them, and an interrupted run keeps the corpora it finished. The pages show the saved rows only, so
on a machine without them (``--work`` is under /tmp) rerun every seed they show.
"""
from __future__ import annotations

import argparse
import datetime
import os
import pickle
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

from retrieval_peers import (  # noqa: E402
    TG_METHODS,
    TRAINING_SEEDS,
    _bandai_split,
    _margin,
    _save,
    _seed_list,
    _seed_names,
    _training_seed_margins,
    _training_seeds_text,
    machine_description,
    merge_rows,
    run_targets,
    seed_rows,
    seeds_table,
)

from _results import write_section  # noqa: E402

from torchgesture.io._atomic import atomic_path  # noqa: E402

PAGE = ROOT.parent / "docs" / "results-heldout.md"
RESULTS = ROOT.parent / "docs" / "results.md"
#: the corpora on which the learned retriever's settings were chosen: never in the verdict
DEVELOPMENT_SEEDS = range(1, 6)
#: the corpora of the peers benchmark's own across-seeds table (retrieval_peers.py)
BENCHMARK_SEEDS = (0, 6, 7, 8, 9)
#: the corpora of session 26's confirmatory test, written before they were built (docs/learned-retrieval.md)
CONFIRMATORY_SEEDS = tuple(range(26, 36))


def _has_draws(rows: list[dict]) -> bool:
    return all(m in r["prf"] for r in rows for m in TRAINING_SEEDS)


def _draw_margins(seeds: dict[int, list[dict]]) -> tuple[dict[int, list[dict]], dict[str, float]]:
    """The corpora whose rows hold the learned retriever's other training draws, and its mean
    margin per draw over them ({} when none do)."""
    with_draws = {k: rows for k, rows in seeds.items() if _has_draws(rows)}
    return with_draws, _training_seed_margins(with_draws)


def add_draws(work: Path, seeds: dict[int, list[dict]], jobs: int, save=lambda: None, only=None) -> list[int]:
    """Score the learned retriever's other training draws (:data:`TRAINING_SEEDS`) on every saved
    corpus (of the seeds ``only``, when given) whose rows lack them, in place, calling ``save()``
    after each corpus; returns those corpora's seeds."""
    added = []
    for seed, rows in seeds.items():
        if _has_draws(rows) or (only is not None and seed not in only):
            continue
        corpus = work / f"bandai-seed{seed}"
        tune, search = _bandai_split(corpus)
        calls = [{"corpus": corpus, "label": r["label"], "region": "hands", "tune": tune, "search": search,
                  "only": tuple(TRAINING_SEEDS)} for r in rows]
        for row, new in zip(rows, run_targets(calls, jobs)):
            merge_rows(row, new)
            print(f"bandai seed {seed} {row['label']}: " + ", ".join(f"{m} F {new['prf'][m].f:.2f}" for m in TRAINING_SEEDS),
                  file=sys.stderr, flush=True)
        added.append(seed)
        save()
    return added


def _margins(seeds: dict[int, list[dict]], method: str) -> np.ndarray:
    return np.array([_margin(rows, method) for rows in seeds.values()])


def _spread(margins: np.ndarray) -> str:
    """``standard error 0.017; ≥ +0.1 on 7 of 10 corpora``."""
    se = f"standard error {margins.std(ddof=1) / np.sqrt(len(margins)):.3f}; " if len(margins) > 1 else ""
    return f"{se}≥ +0.1 on {int((margins >= 0.1).sum())} of {len(margins)} corpora"


def _stated(margins: np.ndarray) -> str:
    """``+0.132 (standard error 0.017; ≥ +0.1 on 7 of 10 corpora)``."""
    return f"{margins.mean():+.3f} ({_spread(margins)})"


def _draws_list(draws: dict[str, float]) -> str:
    """``the default +0.132, `learned_retriever(seed=2)` +0.128, …: mean **+0.141**``."""
    names = {m: "the default" if m == "tg learned" else f"`learned_retriever(seed={TRAINING_SEEDS[m]['seed']})`"
             for m in draws}
    return (", ".join(f"{names[m]} {v:+.3f}" for m, v in draws.items())
            + f": mean margin **{np.mean(list(draws.values())):+.3f}**")


def verdict(seeds: dict[int, list[dict]]) -> tuple[bool, str]:
    """Whether a torchgesture configuration beats both end-to-end peers by ≥ 0.1 mean F over the
    corpora of ``seeds``: its mean margin over the best peer must reach +0.1 and, for the learned
    retriever, so must its mean over the three training draws on the corpora whose rows hold them
    (none: not met, the draws are unmeasured). Also states the margins on the peers benchmark's
    five corpora and on the confirmatory ones when every one of them is in ``seeds``."""
    margins = {m: _margins(seeds, m) for m in TG_METHODS}
    best = max(TG_METHODS, key=lambda m: margins[m].mean())
    with_draws, draws = _draw_margins(seeds)
    over_draws = best != "tg learned" or bool(draws and np.mean(list(draws.values())) >= 0.1)
    met = bool(margins[best].mean() >= 0.1 and over_draws)
    words = [f"**{'Met' if met else 'Not met'}** (goal: ≥ +0.1 over the best peer). Over the {len(seeds)} "
             f"Bandai-Namco corpora of seeds {_seed_names(seeds)} (never the development seeds "
             f"{_seed_names(DEVELOPMENT_SEEDS)}, on which the learned retriever's settings were chosen) the mean "
             "margin of the mean search F over the best end-to-end peer (on either input) is "
             + "; ".join(f"{m} {_stated(margins[m])}" for m in TG_METHODS) + "."]
    if best == "tg learned" and not draws:
        words.append("The learned retriever's other training draws are not measured on any of them "
                     "(`--draws`), so the goal is not met yet.")
    elif draws:
        words.append(f"It must reach +0.1 over its {len(draws)} training draws too: on the {len(with_draws)} corpora "
                     f"whose rows hold them (seeds {_seed_names(with_draws)}), " + _draws_list(draws)
                     + " ([training seeds](results-heldout.md#training-seeds-of-the-learned-retriever)).")
    for name, subset in (("the five corpora of [Retrieval vs peers](results-peers.md#across-corpus-seeds)", BENCHMARK_SEEDS),
                         ("the ten corpora of session 26's confirmatory test, written before they were built",
                          CONFIRMATORY_SEEDS)):
        if all(k in seeds for k in subset):
            part = _margins({k: seeds[k] for k in subset}, "tg learned")
            words.append(f"On {name} (seeds {_seed_names(subset)}), tg learned's margin is {_stated(part)}.")
    return met, " ".join(words)


def write_pages(seeds: dict[int, list[dict]], machine: str, date: str) -> bool:
    """``docs/results-heldout.md`` and the ``heldout`` section of ``docs/results.md``; returns
    whether the goal is met."""
    met, words = verdict(seeds)
    page = f"""# Retrieval vs peers on every held-out corpus (issue #3's verdict)

Generated by `python benchmarks/heldout_corpora.py` on {date} ({machine}). Do not edit by hand:
rerun the script (`--from-cache` rewrites this page from the saved rows).

The methods and the protocol of [Retrieval vs peers](results-peers.md#protocol), end to end, on
{len(seeds)} Bandai-Namco corpora: seeds {_seed_names(seeds)} of `build_bandai_corpus(seed=k)`
(each another draw of the 6 example clips per target, the other clips shuffled over other tune and
search streams). `tg learned` is the learned retriever's default draw (`learned_retriever()`).
Margin = the mean search F over the six targets minus that of the best of MASS and sDTW on the
angles or the kinematic features, on that corpus.

## Verdict

{words}

Why over these corpora: over the peers benchmark's five corpora the margin has a standard error of
about 0.06, and those five fell at the low end of the 25 corpora measured in session 26
([learned retrieval, session 26](learned-retrieval.md#contrast-chosen-from-the-examples-the-examples-own-level-and-the-margin-on-more-corpora-session-26)).
Session 27 took the verdict over every corpus but the development ones, a change made after
seeing the five corpora's result and written down before the rows of seeds 10–15 existed
([session 27](learned-retrieval.md#the-verdict-over-every-held-out-corpus-session-27)); so the five
corpora's figure and that of the confirmatory test (written before its corpora were built) are
stated beside it.

## Every corpus

{summary(seeds)}

{seeds_table(seeds)}

{_training_seeds_text({}, _draw_margins(seeds)[0])}
"""
    with atomic_path(PAGE) as tmp:
        Path(tmp).write_text(page)
    write_section("heldout", f"""## Issue #3's verdict over every held-out corpus

`python benchmarks/heldout_corpora.py` — per-corpus and per-target tables in
[Retrieval vs peers on every held-out corpus](results-heldout.md).

{words}""", page=RESULTS)
    print(f"wrote {PAGE} and the 'heldout' section of {RESULTS} (goal {'met' if met else 'not met'})", file=sys.stderr)
    return met


def summary(seeds: dict[int, list[dict]]) -> str:
    """One line per torchgesture method: its mean margin over the best peer and on how many corpora
    it reaches +0.1; then the learned retriever's margin per training draw on the corpora that have them."""
    out = []
    for m in TG_METHODS:
        margins = _margins(seeds, m)
        out.append(f"- **{m}**: mean margin **{margins.mean():+.3f}** ± {margins.std():.3f} (sd over the corpora; "
                   f"{_spread(margins)}).")
    with_draws, draws = _draw_margins(seeds)
    if draws:
        out.append(f"- **tg learned over its {len(draws)} training draws** on the {len(with_draws)} corpora whose rows "
                   f"hold them (seeds {_seed_names(with_draws)}): {_draws_list(draws)}.")
    return "\n".join(out)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=_seed_list, default="0,6-35", metavar="A-B|A,B,...",
                   help="the corpus seeds to run (added to the saved rows; default 0,6-35: all but the development "
                        "seeds 1-5)")
    p.add_argument("--work", type=Path, default=Path("/tmp/torchgesture-peers"),
                   help="where the corpora are built and the rows saved (kept between runs)")
    p.add_argument("--bandai-root", default=os.environ.get("TORCHGESTURE_DATA", str(ROOT.parent.parent / "shared" / "data"))
                   + "/bandai-namco")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="score the targets of a corpus on N worker processes")
    p.add_argument("--draws", action="store_true",
                   help="also score the learned retriever's other training draws on the corpora of --seeds that lack them")
    p.add_argument("--from-cache", action="store_true", help="rewrite the pages from the saved rows, no scoring")
    p.add_argument("--quick", action="store_true",
                   help="the first corpus of --seeds, one target (wave_right), no other draws: prints, saves and writes nothing")
    args = p.parse_args(argv)
    development = sorted(set(args.seeds) & set(DEVELOPMENT_SEEDS))
    if development:
        p.error(f"--seeds {_seed_names(development)}: development corpora (the learned retriever's settings were "
                f"chosen on seeds {_seed_names(DEVELOPMENT_SEEDS)}), never part of the verdict")
    if not args.from_cache:
        if not Path(args.bandai_root).is_dir():
            p.error(f"{args.bandai_root}: no Bandai-Namco directory (set --bandai-root or TORCHGESTURE_DATA)")
        args.work.mkdir(parents=True, exist_ok=True)
    if args.quick:
        quick = seed_rows(args, args.seeds[:1], training_seeds=False, targets=("wave_right",))
        print(seeds_table(quick), flush=True)
        return
    cache = args.work / "heldout_rows.pkl"
    saved = {"seeds": {}, "machine": None, "date": None}
    if cache.exists():
        with open(cache, "rb") as f:
            saved = pickle.load(f)
    if not args.from_cache:
        saved["machine"] = machine_description() + " at the start"
        saved["date"] = datetime.date.today().isoformat()
        for seed in args.seeds:
            if seed in saved["seeds"]:
                continue
            saved["seeds"].update(seed_rows(args, [seed], training_seeds=False))
            _save(cache, saved)
        if args.draws:
            add_draws(args.work, saved["seeds"], args.jobs, save=lambda: _save(cache, saved), only=set(args.seeds))
    if not saved["seeds"]:
        p.error(f"{cache}: no saved rows; run without --from-cache first")
    seeds = dict(sorted(saved["seeds"].items()))
    print(summary(seeds) + "\n\n" + seeds_table(seeds), flush=True)
    write_pages(seeds, saved["machine"], saved["date"])


if __name__ == "__main__":
    main()
