"""The few-example study: subsets of the examples, P/R/F per run, CSV, figure and CLI."""
from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest
import torch

from torchgesture.few_examples import (FewExampleStudy, draw_subsets, example_sizes, few_example_study,
                                       plot_few_examples)
from torchgesture.io.annotations import write_csv
from torchgesture.io.npz import write_npz


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """A 4-minute synthetic corpus (head only): one examples, one tune and one search session, 4 examples
    per gesture."""
    from torchgesture.datasets.synthetic import generate_corpus

    d = tmp_path_factory.mktemp("few")
    c = generate_corpus(4, seed=0, examples_per_gesture=4, audio=False)
    for s in c.sessions:
        write_npz(d / f"{s.name}.npz", {"head": torch.from_numpy(s.head)}, s.fps)
    split = {s.name: s.split for s in c.sessions}
    write_csv(d / "examples.csv", c.examples)
    write_csv(d / "truth.csv", c.truth)
    write_csv(d / "tune.csv", [t for t in c.truth if split[t.session] == "tune"])
    return d


@pytest.fixture(scope="module")
def study(corpus):
    return few_example_study(corpus, corpus / "examples.csv", "shake", "head", sizes=[1, 2, 4], draws=2,
                             tune=corpus / "tune.csv", progress=False)


def test_sizes_and_subsets():
    assert example_sizes(16) == [1, 2, 4, 8, 16] and example_sizes(5) == [1, 2, 4, 5]
    for bad, match in (([0], "outside 1..4"), ([5], "outside 1..4"), ([], "non-empty"), ([1.5], "integers")):
        with pytest.raises(ValueError, match=match):
            example_sizes(4, bad)
    rng = np.random.default_rng(0)
    subsets = draw_subsets(8, 3, 5, rng)
    assert len(subsets) == len(set(subsets)) == 5 and all(len(s) == 3 and list(s) == sorted(s) for s in subsets)
    assert draw_subsets(4, 3, 10, rng) == [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)]  # fewer subsets than draws
    assert draw_subsets(4, 4, 3, rng) == [(0, 1, 2, 3)]


def test_rows_one_per_size_and_draw(study):
    assert [(r.n, r.draw) for r in study.rows] == [(1, 0), (1, 1), (2, 0), (2, 1), (4, 0)]
    assert study.threshold == "cv" and study.search == ("synth_002",) and study.gestures == ["shake"]
    for r in study.rows:
        assert len(r.examples) == r.n == len(set(r.examples)) and all(0 <= i < 4 for i in r.examples)
        assert 0 <= r.precision <= 1 and 0 <= r.recall <= 1 and 0 <= r.f <= 1 and 0 <= r.tune_f <= 1
        assert math.isfinite(r.threshold) and r.truth > 0
    assert study.rows[0].examples != study.rows[1].examples
    # n = 1 works (threshold by CV) and the full set finds the shakes of the search session
    assert study.rows[-1].recall > 0.5
    sizes, mean, lo, hi = study.summary("shake", "f")
    assert sizes.tolist() == [1, 2, 4] and (lo <= mean).all() and (mean <= hi).all()


def test_csv_markdown_and_plot(study, tmp_path):
    text = study.to_csv(tmp_path / "rows.csv")
    rows = list(csv.DictReader(io.StringIO((tmp_path / "rows.csv").read_text())))
    assert text == (tmp_path / "rows.csv").read_text() and len(rows) == 5
    assert rows[-1]["n"] == "4" and rows[-1]["examples"] == "0 1 2 3" and float(rows[0]["f"]) == pytest.approx(
        study.rows[0].f, rel=1e-5)
    back = FewExampleStudy.from_csv(tmp_path / "rows.csv")
    assert [(r.n, r.draw, r.examples, r.detections) for r in back.rows] == [
        (r.n, r.draw, r.examples, r.detections) for r in study.rows]
    assert back.threshold == "cv" and back.draws == 2
    assert [round(r.f, 5) for r in back.rows] == [round(r.f, 5) for r in study.rows]
    assert study.to_markdown(wide=True).splitlines()[0] == "| gesture | truth | n = 1 | n = 2 | n = 4 |"
    assert len(study.to_markdown().splitlines()) == 2 + 3
    both = FewExampleStudy.concat([study, study])
    fig = plot_few_examples(both, tmp_path / "fig.png")
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and len(fig.axes) == 1
    with pytest.raises(ValueError, match="no rows"):
        plot_few_examples(FewExampleStudy([], 1, 0, "cv", ()))


def test_seeded_draws_are_reproducible(corpus, study):
    again = few_example_study(corpus, corpus / "examples.csv", "shake", "head", sizes=[2], draws=2,
                              tune=corpus / "tune.csv", progress=False)
    # the draws of a size do not depend on the other sizes asked for, and the runs are deterministic
    assert again.rows == [r for r in study.rows if r.n == 2]
    other = [draw_subsets(4, 2, 2, np.random.default_rng([s, 1, 2])) for s in (0, 1, 2)]
    assert len({tuple(o) for o in other}) > 1


def test_bad_input(corpus):
    kw = dict(corpus=corpus, examples=corpus / "examples.csv", region="head", progress=False)
    with pytest.raises(ValueError, match="n = 1 needs tune"):
        few_example_study(label="shake", sizes=[1, 2], **kw)
    with pytest.raises(ValueError, match=r"sizes 8 outside 1\.\.4"):
        few_example_study(label="shake", sizes=[2, 8], tune=corpus / "tune.csv", **kw)
    with pytest.raises(ValueError, match="no examples labelled 'wave'"):
        few_example_study(label="wave", **kw)
    with pytest.raises(ValueError, match="search session"):
        few_example_study(label="shake", sizes=[2], search=["nope"], **kw)
    with pytest.raises(ValueError, match="synth_001 are also tune sessions"):
        few_example_study(label="shake", sizes=[2], search=["synth_001"], tune=corpus / "tune.csv", **kw)
    with pytest.raises(ValueError, match="draws"):
        few_example_study(label="shake", draws=0, **kw)


def _main(monkeypatch, argv):
    from torchgesture.cli import __main__ as cli

    if "few_examples" not in cli.SUBCOMMANDS:
        monkeypatch.setattr(cli, "SUBCOMMANDS", [*cli.SUBCOMMANDS, "few_examples"])
    return cli.main(argv)


def test_cli_end_to_end(corpus, tmp_path, monkeypatch, capsys):
    out = tmp_path / "study"
    argv = ["few-examples", str(corpus), "--examples", str(corpus / "examples.csv"), "--gesture", "shake",
            "--region", "head", "--draws", "1", "--quiet", "--out", str(out)]
    assert _main(monkeypatch, argv + ["--sizes", "2,4"]) == 0
    rows = list(csv.DictReader(io.StringIO((out / "few_examples.csv").read_text())))
    assert [(r["gesture"], r["n"], r["tune_f"]) for r in rows] == [("shake", "2", ""), ("shake", "4", "")]
    assert (out / "few_examples.png").stat().st_size > 0 and "n = 4" in (out / "few_examples.md").read_text()
    assert "2 runs" in capsys.readouterr().out
    assert _main(monkeypatch, argv + ["--sizes", "1"]) == 2
    assert "n = 1 needs tune" in capsys.readouterr().err


def test_prefilter_with_one_example_keeps_every_dimension():
    from torchgesture.prefilter import OneClassPrefilter, Prefilter

    x = np.array([[1.0, 2.0, 0.5]])
    pf = OneClassPrefilter().fit(x)
    assert pf.selected_.all() and np.isnan(pf.loo_accuracy_).all() and not pf.target_met_
    # each classifier accepts a std at least the example's (up to LIBSVM's tolerance)
    assert pf.predict(np.array([[2.0, 4.0, 1.0], [0.5, 4.0, 1.0], [2.0, 4.0, 0.2]])).tolist() == [1, -1, -1]
    stream = torch.randn(50, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    starts, lengths = torch.arange(0, 40, 5), torch.tensor([5, 10])
    from torchgesture.prefilter import segment_std

    expect = pf.predict(segment_std(stream, starts, lengths).reshape(-1, 3).numpy()) == 1
    assert Prefilter.from_estimator(pf)(stream, starts, lengths).flatten().tolist() == expect.tolist()
