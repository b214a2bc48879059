"""The end-to-end methods of ``retrieval_peers.py`` on more Bandai-Namco corpora (issue #3a).

The peers benchmark decides its verdict on five corpora (seeds 0 and 6–9). One corpus's bye,
byebye and guide F rest on 4–5 search clips each, so a mean over five corpora moves by several
hundredths with the draw of the corpora. This script runs the same methods under the same protocol
(``retrieval_peers.run_target`` without the variants, the ablation and the other training draws:
``tg``, ``tg no contrast``, ``tg learned`` and MASS and sDTW on the angles and on the kinematic
features) on the corpora of other seeds, ``build_bandai_corpus(seed=k)``, none of which served to
choose a setting, and writes ``docs/results-heldout.md``.

    python benchmarks/heldout_corpora.py --seeds 26-35 --jobs 2   # ~30 min on 2 cores
    python benchmarks/heldout_corpora.py --draws --jobs 2         # + the learned retriever's other draws, ~45 min
    python benchmarks/heldout_corpora.py --from-cache             # rewrite the page from the saved rows

Rows are saved per corpus in ``--work/heldout_rows.pkl``: a later run with other seeds adds to
them, and an interrupted run keeps the corpora it finished. The page shows the saved rows only, so
on a machine without them (``--work`` is under /tmp) rerun the seeds it shows along with new ones.
"""
from __future__ import annotations

import argparse
import datetime
import os
import pickle
import platform
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

from retrieval_peers import (  # noqa: E402
    BANDAI_TARGETS,
    TG_METHODS,
    TRAINING_SEEDS,
    _bandai_split,
    _margin,
    _save,
    _seed_list,
    _seed_names,
    _training_seed_margins,
    run_targets,
    seeds_table,
)

from torchgesture.io._atomic import atomic_path  # noqa: E402

PAGE = ROOT.parent / "docs" / "results-heldout.md"


def corpus_rows(work: Path, root: str, seed: int, jobs: int) -> list[dict]:
    """Every end-to-end method on the six targets of the corpus of ``seed`` (built in ``work`` when missing)."""
    from torchgesture.datasets.bandai import build_bandai_corpus

    corpus = work / f"bandai-seed{seed}"
    if not (corpus / "truth.csv").exists():
        build_bandai_corpus(corpus, root, seed=seed)
    tune, search = _bandai_split(corpus)
    calls = [{"corpus": corpus, "label": label, "region": "hands", "tune": tune, "search": search,
              "ablation": False, "variants": False, "training_seeds": False} for label in BANDAI_TARGETS]
    rows = []
    for label, row in zip(BANDAI_TARGETS, run_targets(calls, jobs)):
        row.pop("peer_inputs")
        rows.append(row)
        print(f"bandai seed {seed} {label}: " + ", ".join(f"{m} F {v.f:.2f}" for m, v in row["prf"].items()),
              file=sys.stderr, flush=True)
    return rows


def add_draws(work: Path, seeds: dict[int, list[dict]], jobs: int, save=lambda: None) -> list[int]:
    """Score the learned retriever's other training draws (:data:`TRAINING_SEEDS`) on every saved
    corpus whose rows lack them, in place, calling ``save()`` after each corpus; returns those
    corpora's seeds."""
    added = []
    for seed, rows in seeds.items():
        if all(m in r["prf"] for r in rows for m in TRAINING_SEEDS):
            continue
        corpus = work / f"bandai-seed{seed}"
        tune, search = _bandai_split(corpus)
        calls = [{"corpus": corpus, "label": r["label"], "region": "hands", "tune": tune, "search": search,
                  "only": tuple(TRAINING_SEEDS)} for r in rows]
        for row, new in zip(rows, run_targets(calls, jobs)):
            for key in ("prf", "tune", "time", "n_candidates"):
                row[key].update(new[key])
            print(f"bandai seed {seed} {row['label']}: " + ", ".join(f"{m} F {new['prf'][m].f:.2f}" for m in TRAINING_SEEDS),
                  file=sys.stderr, flush=True)
        added.append(seed)
        save()
    return added


def summary(seeds: dict[int, list[dict]]) -> str:
    """One line per torchgesture method: its mean margin over the best peer and on how many corpora
    it reaches +0.1; then the learned retriever's margin per training draw when every corpus has them."""
    out = []
    for m in TG_METHODS:
        margins = np.array([_margin(rows, m) for rows in seeds.values()])
        out.append(f"- **{m}**: mean margin **{margins.mean():+.3f}** ± {margins.std():.3f} (sd over the corpora; "
                   f"standard error {margins.std(ddof=1) / np.sqrt(len(margins)) if len(margins) > 1 else np.nan:.3f}),"
                   f" ≥ +0.1 on {int((margins >= 0.1).sum())} of {len(margins)} corpora.")
    draws = _training_seed_margins(seeds)
    if draws:
        calls = ", ".join(f"`learned_retriever(seed={TRAINING_SEEDS[m]['seed']})` {v:+.3f}" for m, v in draws.items()
                          if m in TRAINING_SEEDS)
        out.append(f"- **tg learned over its {len(draws)} training draws** (the default {draws['tg learned']:+.3f}, "
                   f"{calls}): mean margin **{np.mean(list(draws.values())):+.3f}**.")
    return "\n".join(out)


def write_page(seeds: dict[int, list[dict]], machine: str, date: str) -> None:
    page = f"""# Retrieval vs peers on more corpora

Generated by `python benchmarks/heldout_corpora.py` on {date} ({machine}). Do not edit by hand:
rerun the script (`--from-cache` rewrites this page from the saved rows).

The methods and the protocol of [Retrieval vs peers](results-peers.md#protocol), end to end, on
{len(seeds)} more Bandai-Namco corpora: seeds {_seed_names(seeds)} of
`build_bandai_corpus(seed=k)` (another draw of the 6 example clips per target, the other clips
shuffled over other tune and search streams). `tg learned` is the learned retriever's default
draw (`learned_retriever()`); after a run with `--draws`, the list below ends with its margin over
its three training draws. Margin = the mean search F over the six targets minus that of the best of
MASS and sDTW on the angles or the kinematic features, on that corpus.

{summary(seeds)}

{seeds_table(seeds)}
"""
    with atomic_path(PAGE) as tmp:
        Path(tmp).write_text(page)
    print(f"wrote {PAGE}", file=sys.stderr)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=_seed_list, default="26-35", metavar="A-B|A,B,...",
                   help="the corpus seeds to run (added to the saved rows; default 26-35)")
    p.add_argument("--work", type=Path, default=Path("/tmp/torchgesture-peers"),
                   help="where the corpora are built and the rows saved (kept between runs)")
    p.add_argument("--bandai-root", default=os.environ.get("TORCHGESTURE_DATA", str(ROOT.parent.parent / "shared" / "data"))
                   + "/bandai-namco")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="score the targets of a corpus on N worker processes")
    p.add_argument("--draws", action="store_true",
                   help="also score the learned retriever's other training draws on every saved corpus that lacks them")
    p.add_argument("--from-cache", action="store_true", help="rewrite the page from the saved rows, no scoring")
    args = p.parse_args(argv)
    cache = args.work / "heldout_rows.pkl"
    saved = {"seeds": {}, "machine": None, "date": None}
    if cache.exists():
        with open(cache, "rb") as f:
            saved = pickle.load(f)
    if not args.from_cache:
        if not Path(args.bandai_root).is_dir():
            p.error(f"{args.bandai_root}: no Bandai-Namco directory (set --bandai-root or TORCHGESTURE_DATA)")
        args.work.mkdir(parents=True, exist_ok=True)
        load = " ".join(f"{v:.2f}" for v in os.getloadavg())
        saved["machine"] = f"{platform.processor() or platform.machine()}, {os.cpu_count()} logical cores, load average {load} at the start"
        saved["date"] = datetime.date.today().isoformat()
        for seed in args.seeds:
            if seed in saved["seeds"]:
                continue
            saved["seeds"][seed] = corpus_rows(args.work, args.bandai_root, seed, args.jobs)
            _save(cache, saved)
        if args.draws:
            add_draws(args.work, saved["seeds"], args.jobs, save=lambda: _save(cache, saved))
    if not saved["seeds"]:
        p.error(f"{cache}: no saved rows; run without --from-cache first")
    seeds = dict(sorted(saved["seeds"].items()))
    print(summary(seeds) + "\n\n" + seeds_table(seeds), flush=True)
    write_page(seeds, saved["machine"], saved["date"])


if __name__ == "__main__":
    main()
