"""The end-to-end peers of benchmarks/retrieval_peers.py (STUMPY MASS, dtaidistance subsequence DTW)
find a planted pattern, and their suppression keeps matches an exclusion zone apart."""
from __future__ import annotations

import importlib.util
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PLANTED = (100, 310, 520)
LENGTH = 40

pytest.importorskip("stumpy")
pytest.importorskip("dtaidistance")


@pytest.fixture(scope="module")
def rp():
    spec = importlib.util.spec_from_file_location("retrieval_peers", ROOT / "benchmarks" / "retrieval_peers.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


def _pattern(n: int) -> np.ndarray:
    t = np.linspace(0, 1, n)[:, None]
    return np.concatenate([np.sin(2 * np.pi * 2 * t), np.cos(2 * np.pi * 3 * t), 4 * t * (1 - t)], 1) * 3


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    stream = 0.3 * rng.standard_normal((640, 3))
    for a in PLANTED:
        stream[a:a + LENGTH] += _pattern(LENGTH)
    examples = [_pattern(n) + 0.1 * rng.standard_normal((n, 3)) for n in (36, 40, 44)]
    return stream, examples


def _top(spans, k):
    return sorted(spans, key=lambda s: -s.score)[:k]


def test_suppress_keeps_the_best_outside_each_exclusion_zone(rp):
    pos = np.arange(10)
    dist = np.array([5.0, 1.0, 4.0, 3.0, 0.5, 2.0, np.nan, 9.0, 0.2, 6.0])
    keep = rp._suppress(pos, dist, 3)
    assert keep.tolist() == [1, 4, 8]  # 8 first, then 4 (|4−8| ≥ 3), then 1; NaN never kept
    assert np.all(np.diff(keep) >= 3)


def test_mass_finds_the_planted_pattern(rp, data):
    stream, examples = data
    spans = rp.mass_candidates("s", "g", stream, 10.0, examples)
    top = _top(spans, 3)
    assert sorted(round(s.start * 10) for s in top) == pytest.approx(PLANTED, abs=3)
    assert all(s.end - s.start == pytest.approx(LENGTH / 10) for s in spans)  # median example length
    starts = np.sort([round(s.start * 10) for s in spans])
    assert np.all(np.diff(starts) >= int(rp.EXCLUSION * LENGTH))
    assert top[-1].score > max(s.score for s in spans if s not in top) + 0.1


def test_sdtw_finds_the_planted_pattern_with_its_span(rp, data):
    stream, examples = data
    spans = rp.sdtw_candidates("s", "g", stream, 10.0, examples)
    top = sorted(_top(spans, 3), key=lambda s: s.start)
    for s, a in zip(top, PLANTED):
        assert s.start * 10 == pytest.approx(a, abs=4)
        assert s.end * 10 == pytest.approx(a + LENGTH, abs=4)
    assert top[-1].score > max(s.score for s in spans if s not in top)


def _load_benchmark(name: str):
    """``benchmarks/<name>.py`` as a module. The scripts put benchmarks/ on ``sys.path`` (some of
    them twice), so the whole path is restored afterwards: else benchmarks/render.py shadows the
    render package for the tests after this one."""
    saved_path = sys.path[:]
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path[:] = saved_path
    return module


def _rows(f: dict[str, float], labels=("a", "b")):
    from torchgesture.evaluate import PRF

    def prf(x):
        return PRF(x, x, x, 1, 1, 1, 1)
    return [{"label": lab, "prf": {m: prf(v) for m, v in f.items()}, "tune": {m: prf(v) for m, v in f.items()}}
            for lab in labels]


def test_verdict_over_seeds_uses_the_mean_margin(rp):
    base = {"tg": 0.6, "tg no contrast": 0.6, "MASS": 0.5, "sDTW": 0.55}
    seeds = {0: _rows({**base, "tg learned": 0.70}), 1: _rows({**base, "tg learned": 0.64}),
             2: _rows({**base, "tg learned": 0.60})}
    met, words = rp.verdict(seeds[0], seeds)
    # tg learned: margins +0.15, +0.09, +0.05 → mean +0.097 < 0.1; tg +0.05 each
    assert not met and "Not met" in words and "tg learned +0.097 (≥ +0.1 on 1 of 3 seeds)" in words
    seeds[2] = _rows({**base, "tg learned": 0.72})
    met, words = rp.verdict(seeds[0], seeds)
    assert met and "tg learned +0.137 (≥ +0.1 on 2 of 3 seeds)" in words and "tg +0.050 (≥ +0.1 on 0 of 3" in words
    # a single corpus decides on its own margins
    assert rp.verdict(seeds[1])[0] is False and rp.verdict(seeds[0])[0] is True
    assert "seeds 0–2:" in words and rp._seed_names([0, 6, 7, 8, 9, 11]) == "0, 6–9, 11"
    table = rp.seeds_table(seeds)
    assert "| **mean ± sd** |" in table and "| a |" in table and "| 2 | 0.600 |" in table


def test_verdict_needs_the_learned_margin_over_its_training_seeds_too(rp):
    """With rows of other training seeds, tg learned meets the goal only if the mean over the draws
    does; the page's training-seed section gives the per-draw margins."""
    base = {"tg": 0.6, "tg no contrast": 0.6, "MASS": 0.5, "sDTW": 0.55}
    assert rp._N_ENCODERS == rp.learned_retriever().aligner.n_encoders
    first, second = rp.TRAINING_SEEDS  # the draws that share no encoder with the default's
    draws = {"tg learned": 0.70, first: 0.58, second: 0.66}  # +0.15, +0.03, +0.11
    seeds = {0: _rows({**base, **draws}), 1: _rows({**base, **draws})}
    met, words = rp.verdict(seeds[0], seeds)
    assert not met and "tg learned +0.150 (≥ +0.1 on 2 of 2 seeds)" in words
    assert "+0.030 and +0.110, so +0.097 over the 3 draws" in words
    n = rp._N_ENCODERS
    assert f"`learned_retriever(seed={n})` and `learned_retriever(seed={2 * n})`" in words
    text = rp._training_seeds_text({}, seeds)
    assert "| 1 | +0.150 | +0.030 | +0.110 | +0.097 |" in text and "| **mean** | **+0.150** |" in text
    assert "| a | 0.70 | 0.58 | 0.66 | 0.55 |" in text
    seeds = {k: _rows({**base, **draws, first: 0.70}) for k in (0, 1)}
    assert rp.verdict(seeds[0], seeds)[0]  # +0.15, +0.15, +0.11
    # older saved runs without those rows: the verdict as before, no section
    seeds = {k: _rows({**base, "tg learned": 0.70}) for k in (0, 1)}
    assert rp.verdict(seeds[0], seeds)[0] and rp._training_seeds_text({}, seeds) == ""


def test_dim_weights_benchmark_table_and_a_real_run(tmp_path):
    """benchmarks/dim_weights.py: its table's means, margins and counts, then one real target
    end to end on a tiny synthetic corpus (the four torchgesture settings through the protocol;
    the corpus is too small for held-out search sessions, so this only checks that it runs)."""
    dw = _load_benchmark("dim_weights")

    def row(label, plain, weighted, mass, sdtw):
        return {"label": label, "tg": [0.5, plain], "tg weighted": [0.6, weighted], "tg no contrast": [0.5, plain],
                "tg weighted, no contrast": [0.6, weighted], "MASS": [0.4, mass], "sDTW": [0.4, sdtw]}

    seeds = {0: [row("a", 0.6, 0.8, 0.5, 0.7), row("b", 0.4, 0.4, 0.5, 0.3)],   # means .5/.6, peers .5/.5
             3: [row("a", 0.9, 0.7, 0.2, 0.6), row("b", 0.7, 0.7, 0.2, 0.6)]}   # means .8/.7, peers .2/.6
    text = dw.seeds_table(seeds, peers=True)
    assert "| 0 | 0.500 | 0.600 |" in text and "+0.000 / +0.100" in text and "+0.200 / +0.100" in text
    assert "+0.100 / **+0.100**" in text and "on 1 of 2 corpora, worse on 1" in text
    assert "| a | 0.75 | 0.75 |" in text

    from torchgesture.datasets.synthetic import make_corpus

    corpus = tmp_path / "synthetic"
    make_corpus(corpus, minutes=4, seed=0)  # sessions 000 and 001 hold the examples, 002 is tune
    out, plain = dw.tg_rows(corpus, "shake", "head", ["synth_002"], ["synth_001"])
    assert set(out) == set(dw.TG) and plain.dim_weights_ is None
    assert all(0.0 <= f <= 1.0 for pair in out.values() for f in pair)


def test_refresh_reruns_only_the_named_method(rp, tmp_path):
    """--refresh: the named method's rows are recomputed (equal to a direct run), the others kept."""
    import argparse

    from torchgesture.datasets.synthetic import make_corpus

    args = argparse.Namespace(work=tmp_path, corpora=["synthetic"], minutes=6.0, seed=0, quick=False, targets=["shake"],
                              bandai_root=str(tmp_path / "absent"))
    corpus = tmp_path / "synthetic-6min-seed0"
    make_corpus(corpus, minutes=6, seed=0)  # 002 tune, 003 search
    saved = {"results": {"synthetic": ("synthetic", _rows({"tg": 0.1, "MASS": 0.2}, labels=("shake",)))}}
    for row in saved["results"]["synthetic"][1]:
        row.update(time={"tg": 9.0, "MASS": 1.0}, n_candidates={"tg": 1, "MASS": 1})
    rp.refresh(args, saved, ("tg",))
    row = saved["results"]["synthetic"][1][0]
    _, _, _, tune, search, targets = rp._corpora(args)[0]
    assert targets == [("shake", "head")] and tune and search
    direct = rp.run_target(corpus, "shake", "head", tune, search, only=("tg",))
    assert row["prf"]["tg"] == direct["prf"]["tg"] and row["prf"]["tg"].f != 0.1
    assert row["prf"]["MASS"].f == 0.2 and row["time"]["MASS"] == 1.0 and "tg no contrast" not in row["prf"]
    assert list(saved["refreshed"]) == ["tg"]
    assert "rows of `tg` were rerun alone" in rp._refreshed_text(saved["refreshed"])


def test_peers_on_another_input_and_the_margin_over_the_best_of_them(rp, tmp_path, monkeypatch):
    """peer_features: the peers also read the kinematic features (the input a retriever with
    features="kinematic" reads) and the margin is over the best peer on any input."""
    from torchgesture.datasets.synthetic import make_corpus
    from torchgesture.retrieval import GestureRetriever

    rows = _rows({"tg": 0.7, "MASS": 0.5, "sDTW": 0.55, "MASS kinematic": 0.65, "MASS-seg": 0.9})
    assert rp.peer_methods(rows) == ("MASS", "sDTW", "MASS kinematic")  # the kernel-only ablation is no peer
    assert rp._margin(rows, "tg") == pytest.approx(0.05)

    corpus = tmp_path / "c"
    make_corpus(corpus, minutes=6, seed=0)
    monkeypatch.setitem(rp.TG_FACTORIES, "tg learned", (GestureRetriever.default, {"contrast": False}))  # no training
    tune, search = ["synth_002"], ["synth_003"]
    row = rp.run_target(corpus, "so_what", "hands", tune, search, ablation=False, variants=False,
                        training_seeds=False, peer_features=("angles", "kinematic"))
    assert {"MASS", "sDTW", "MASS kinematic", "sDTW kinematic"} <= set(row["prf"]) and "MASS angles" not in row["prf"]
    # the kinematic peers saw the z-normalised kinematic features, as a direct run does
    kinematic = GestureRetriever.default(contrast=False, features="kinematic").fit(corpus, corpus / "examples.csv",
                                                                                   "so_what", "hands")
    streams, durations, examples = rp.peer_inputs(kinematic, tune + search)
    assert examples[0].shape[1] == 18
    cands = {n: rp.mass_candidates(n, "so_what", streams[n][0].double().numpy(), streams[n][1], examples)
             for n in tune + search}
    truth = rp.read_csv(corpus / "truth.csv")
    _, direct, _ = rp.protocol(cands, durations, truth, "so_what", tune, search)
    assert row["prf"]["MASS kinematic"] == direct


def test_heldout_corpora_adds_corpora_to_its_saved_rows_and_reports_the_margins(tmp_path, monkeypatch, capsys):
    """benchmarks/heldout_corpora.py: each run adds the corpora it has not scored to the saved rows
    (a corpus already saved is not rescored), the pages give every corpus's margin over the best
    peer on either input, their mean and how many reach +0.1, and ``--draws`` adds the learned
    retriever's other draws on the corpora of ``--seeds`` only."""
    ho = _load_benchmark("heldout_corpora")
    peers = {"MASS": 0.5, "sDTW": 0.55, "MASS kinematic": 0.4, "sDTW kinematic": 0.6}
    learned = {6: 0.75, 7: 0.65, 8: 0.85}  # margins over the best peer (0.6): +0.15, +0.05, +0.25
    scored = []

    def fake_rows(args, seeds, training_seeds=True, targets=None):
        assert not training_seeds and len(seeds) == 1 and targets is None
        scored.append(seeds[0])
        return {seeds[0]: [r | {"time": {}, "n_candidates": {}}
                           for r in _rows({"tg": 0.6, "tg no contrast": 0.6, "tg learned": learned[seeds[0]], **peers})]}

    monkeypatch.setattr(ho, "seed_rows", fake_rows)
    monkeypatch.setattr(ho, "PAGE", tmp_path / "page.md")
    monkeypatch.setattr(ho, "RESULTS", tmp_path / "results.md")
    args = ["--work", str(tmp_path), "--bandai-root", str(tmp_path)]
    ho.main(["--seeds", "6,7", *args])
    ho.main(["--seeds", "7-8", *args])
    assert scored == [6, 7, 8]
    page = (tmp_path / "page.md").read_text()
    assert "**tg learned**: mean margin **+0.150**" in page and "≥ +0.1 on 2 of 3 corpora" in page
    assert "**tg**: mean margin **+0.000**" in page and "seeds 6–8 of" in page
    assert "| 7 | 0.600 | 0.600 | 0.650 | 0.500 | 0.550 | 0.400 | 0.600 | +0.000 | +0.050 |" in page
    # +0.150 clears the goal, but the learned retriever's other draws are unmeasured
    assert "**tg learned over its" not in page and "**Not met**" in page and "not measured" in page
    results = (tmp_path / "results.md").read_text()
    assert "<!-- BEGIN heldout -->" in results and "**Not met**" in results

    # --draws adds the other training draws of the learned retriever to the corpora of --seeds
    draws = dict(zip(ho.TRAINING_SEEDS, (0.70, 0.80)))  # margins +0.10 and +0.20 on every corpus

    def fake_targets(calls, jobs):
        assert all(c["only"] == tuple(ho.TRAINING_SEEDS) for c in calls)
        return [_rows(draws, labels=(c["label"],))[0] | {"time": {}, "n_candidates": {}} for c in calls]

    monkeypatch.setattr(ho, "run_targets", fake_targets)
    for rows in pickle.loads((tmp_path / "heldout_rows.pkl").read_bytes())["seeds"].values():
        assert all(set(r["prf"]).isdisjoint(ho.TRAINING_SEEDS) for r in rows)
    (tmp_path / "page.md").unlink()
    ho.main(["--draws", "--seeds", "6,8", *args])
    page = (tmp_path / "page.md").read_text()
    saved = pickle.loads((tmp_path / "heldout_rows.pkl").read_bytes())["seeds"]
    assert [k for k, rows in saved.items() if ho._has_draws(rows)] == [6, 8] and scored == [6, 7, 8]
    first, second = ho.TRAINING_SEEDS
    # on seeds 6 and 8 the default's margin is +0.200; the draws +0.100 and +0.200
    assert ("on the 2 corpora whose rows hold them (seeds 6, 8): the default +0.200, "
            f"`learned_retriever(seed={ho.TRAINING_SEEDS[first]['seed']})` +0.100, "
            f"`learned_retriever(seed={ho.TRAINING_SEEDS[second]['seed']})` +0.200: mean margin **+0.167**") in page
    assert "**Met**" in page and "mean margin **+0.150**" in page
    ho.main(["--from-cache", *args])
    assert "**tg learned over its 3 training draws**" in (tmp_path / "page.md").read_text()
    assert "**Met**" in (tmp_path / "results.md").read_text()
    with pytest.raises(SystemExit):
        ho.main(["--from-cache", "--work", str(tmp_path / "empty")])
    with pytest.raises(SystemExit):  # development corpora never enter the verdict
        ho.main(["--seeds", "4-7", *args])
    assert scored == [6, 7, 8]

    # --quick: one target of the first corpus, printed; nothing saved or written
    quick = []
    monkeypatch.setattr(ho, "seed_rows", lambda args, seeds, training_seeds=True, targets=None: quick.append(
        (seeds, training_seeds, targets)) or {seeds[0]: _rows({"tg": 0.6, "tg no contrast": 0.6, "tg learned": 0.7,
                                                              **peers}, labels=targets)})
    before = {q.name: q.read_bytes() for q in tmp_path.iterdir() if q.is_file()}
    ho.main(["--quick", "--seeds", "9-10", *args])
    assert quick == [([9], False, ("wave_right",))]
    assert before == {q.name: q.read_bytes() for q in tmp_path.iterdir() if q.is_file()}
    assert "| wave_right |" in capsys.readouterr().out


def test_heldout_verdict_rules(tmp_path):
    """heldout_corpora.verdict: the best torchgesture method's mean margin must reach +0.1 and, for
    the learned retriever, so must its mean over the training draws where they are measured; the
    peers benchmark's five corpora and the confirmatory ten are stated when all are present."""
    ho = _load_benchmark("heldout_corpora")
    first, second = ho.TRAINING_SEEDS
    base = {"tg": 0.6, "tg no contrast": 0.6, "MASS": 0.5, "sDTW": 0.55}

    def corpus(learned, *others):
        return _rows({**base, "tg learned": learned, **dict(zip((first, second), others))})

    seeds = {k: corpus(0.70, 0.60, 0.62) for k in ho.BENCHMARK_SEEDS}  # +0.15; draws +0.05, +0.07
    met, words = ho.verdict(seeds)
    assert not met and "mean margin **+0.090**" in words  # (0.15 + 0.05 + 0.07) / 3
    assert "On the five corpora of [Retrieval vs peers]" in words and "confirmatory" not in words
    seeds = {k: corpus(0.70, 0.66, 0.68) for k in ho.BENCHMARK_SEEDS}  # draws +0.11, +0.13
    met, words = ho.verdict(seeds)
    assert met and "tg learned +0.150 (standard error 0.000; ≥ +0.1 on 5 of 5 corpora)" in words
    seeds |= {k: _rows({**base, "tg learned": 0.60}) for k in ho.CONFIRMATORY_SEEDS}  # +0.05, no draws
    met, words = ho.verdict(seeds)
    assert not met and "tg learned +0.083 (" in words and "≥ +0.1 on 5 of 15 corpora" in words
    assert "seeds 26–35), tg learned's margin is +0.050" in words
    assert "on the 5 corpora whose rows hold them (seeds 0, 6–9)" in words
    # the plain retriever can meet it alone, with no draws to measure
    met, words = ho.verdict({6: _rows({**base, "tg": 0.70, "tg learned": 0.6})})
    assert met and "not measured" not in words

