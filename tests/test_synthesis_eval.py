"""The pieces of benchmarks/synthesis_eval.py on a tiny corpus: structure and sanity, not the goals."""
from __future__ import annotations

import dataclasses
import importlib.util
import math
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def se():
    spec = importlib.util.spec_from_file_location("synthesis_eval", ROOT / "benchmarks" / "synthesis_eval.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def result(se, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("synthesis_eval")
    cfg = se.Config.quick(minutes=2.5, session_minutes=0.5, examples_per_gesture=2, seconds=8.0, progress=False)
    corpus = se.make(tmp / "corpus", cfg)
    _, _, search = se.splits(corpus)
    # any speech drives the fidelity test; no BEAT2 take in the data folder: no real reference
    return se.run(cfg, tmp / "work", tmp / "no-data", wavs=[corpus / f"{search[0]}.wav"], corpus=corpus), tmp


def test_fidelity_rows_are_complete_and_consistent(se, result):
    res, _ = result
    rows = res["beat2"]
    for region, gestures in se.GESTURES.items():
        labels = res["models"][region]["data"].labels
        assert labels == ["none", *sorted(gestures)]
        for gen in se.GENERATORS:
            minutes = {se.rate(rows, gen, g, c)[1] for g in gestures for c in labels}
            assert len(minutes) == 1 and 0 < minutes.pop() <= 8 / 60  # every clip: the same speech
            for g in gestures:
                for c in labels:
                    assert se.rate(rows, gen, g, c)[0] >= 0
                x = se.ratio(rows, gen, g)
                assert math.isnan(x) or x >= 0
    assert len(rows) == sum(len(gs) * (len(gs) + 1) for gs in se.GESTURES.values()) * len(se.GENERATORS)


def test_ceiling_counts_the_planted_gestures(se, result):
    res, _ = result
    from torchgesture.io.annotations import read_csv

    truth = read_csv(res["corpus"] / "truth.csv")
    assert set(res["ceiling"]) == set(se.GOALS)
    fps = res["models"]["head"]["data"].fps
    for g, (n, found, minutes) in res["ceiling"].items():
        planted = [s for s in truth if s.label == g and s.session in res["train"]]
        assert n == len(planted) and found >= 0
        assert minutes == pytest.approx(sum(s.end - s.start for s in planted) / 60, abs=n / fps / 60 + 1e-9)  # rounding: at most a frame each
    # real nods back to back: the nod detector finds some
    assert res["ceiling"]["nod"][1] > 0


def test_detect_on_recorded_motion_matches_the_retriever(se, result):
    """The clip detector is the fitted retriever: on a recorded session it finds what retrieve() finds."""
    res, tmp = result
    from torchgesture.io import Corpus
    from torchgesture.retrieval import GestureRetriever

    corpus = Corpus(res["corpus"])
    name = res["heldout"][0]
    r = GestureRetriever.default(threshold=0.3).fit(corpus, res["corpus"] / "examples.csv", "nod", "head")
    want = [(round(d.start, 3), round(d.end, 3)) for d in r.retrieve([name])]
    got = se.detect(r, {"clip": corpus[name].region("head")}, "head", corpus[name].fps, tmp / "clips")["clip"]
    assert [(round(d.start, 3), round(d.end, 3)) for d in got] == want and want


def test_plausibility_and_report(se, result):
    res, tmp = result
    rows = res["plausibility"]
    assert {r["region"] for r in rows} == set(se.GESTURES)
    for r in rows:
        assert r["frames"] > 0 and r["speed"] >= 0 and r["speed_std"] >= 0
        if r["generator"] == "recorded":
            assert math.isnan(r["cca"]) and r["speed"] > 0
        else:
            assert 0 <= r["cca"] <= 1 and 0 <= r["chance"] <= 1
    # synthesized and recorded rows cover the same speaking frames
    for region in se.GESTURES:
        assert len({r["frames"] for r in rows if r["region"] == region}) == 1
    text = se.markdown(res, ("a.png", "b.png"))
    assert "### Constraint fidelity" in text and "### Plausibility" in text and "| nod | ≥ 3×" in text
    assert "*Ceiling*" in text and "speech weight 0.3" in text
    pngs = (tmp / "fidelity.png", tmp / "trajectories.png")
    se.figures(res["beat2"], res["models"], res["speech"][0], *pngs)
    assert all(p.stat().st_size > 1000 for p in pngs)
    # the generators behind the rows differ: the constraint changes the synthesized motion
    clips = res["models"]["head"]["clips"]["GRU"]
    speech = res["speech"][0].name
    assert not torch.equal(clips[f"none__{speech}"], clips[f"nod__{speech}"])


def test_seed_comparison_counts_the_goals_met(se, result):
    res, tmp = result
    cfg = dataclasses.replace(res["config"], seeds=(res["config"].seed,))
    variants = (("3 shared", {"shared": 3}, {}), ("chain", {"exclusive": 1, "shared": 2, "left_to_right": True, "mean_prior": 100.0}, {"min_duration": 0.5}))
    by_seed = se.seed_comparison(res, cfg, tmp / "seeds", variants)
    rows = by_seed[cfg.seed]
    assert len(rows) == sum(len(gs) * (len(gs) + 1) for gs in se.GESTURES.values()) * len(variants)
    table = se.seed_table(by_seed).splitlines()
    assert len(table) == 2 + len(variants)
    for line, (name, _, _) in zip(table[2:], variants):
        cells = [c.strip() for c in line.strip("|").split("|")]
        met = [se.ratio(rows, name, g) >= se.GOALS[g] for g in se.GOALS]
        assert cells[0] == name and int(cells[-1]) == sum(met)
        assert [c.endswith(f"({int(m)}/1)") for c, m in zip(cells[1:-1], met)] == [True] * len(se.GOALS)
    text = se.markdown(dict(res, seed_rows=by_seed), None)
    assert "### DBN variants over corpus seeds" in text and "| chain |" in text
