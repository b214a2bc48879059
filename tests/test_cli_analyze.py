"""``torchgesture analyze`` on a small synthetic corpus written to disk."""
from __future__ import annotations

import ast
import csv
import sys
from pathlib import Path

import pytest

from torchgesture.cli.__main__ import main
from torchgesture.io import read_csv, write_textgrid


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    from torchgesture.datasets.synthetic import make_corpus

    root = tmp_path_factory.mktemp("corpus")
    make_corpus(root, minutes=1.5, seed=0, examples_per_gesture=1, sample_rate=8000)
    return root


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_analyze_writes_the_report(corpus, tmp_path, capsys):
    out = tmp_path / "report"
    rc = main(["analyze", str(corpus), "--detections", str(corpus / "truth.csv"), "--truth", str(corpus / "truth.csv"),
               "--out", str(out), "--permutations", "49", "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "head: X2=" in printed and "hands: X2=" in printed
    for name in ("report.html", "discourse_head.png", "discourse_hands.png", "discourse_head.csv",
                 "discourse_hands.csv", "association.csv", "counts.csv", "retrieval.csv"):
        assert (out / name).is_file(), name
    truth = read_csv(corpus / "truth.csv")
    counts = _rows(out / "counts.csv")
    assert sum(int(r["count"]) for r in counts) == len(truth)
    # the truth scored against itself is perfect
    assert all(r["precision (tune) [%]"] == "100.00" and r["recall (tune) [%]"] == "100.00"
               for r in _rows(out / "retrieval.csv"))
    assert {r["region"] for r in _rows(out / "association.csv")} == {"head", "hands"}
    html = (out / "report.html").read_text(encoding="utf-8")
    thumbs = sorted((out / "examples").glob("*.png")) if (out / "examples").is_dir() else []
    if thumbs:
        assert {p.stem.rsplit("_", 1)[0] for p in thumbs} == {s.label for s in truth}
    else:
        assert "thumbnails skipped" in html
    assert html.count("data:image/png;base64,") == 2 + len(thumbs)
    assert "Retrieval accuracy" in html and "Neg (Negation)" in html


def _head_table(out: Path) -> dict[tuple, int]:
    return {(r["function"], r["gesture"]): int(r["frames"]) for r in _rows(out / "discourse_head.csv")}


def test_every_tier_source_gives_the_same_distribution(corpus, tmp_path):
    discourse = read_csv(corpus / "discourse.csv")
    session = discourse[0].session
    write_textgrid(tmp_path / f"{session}.TextGrid", {"functions": discourse})
    tables = []
    for tier in ("discourse", str(corpus / "discourse.csv"), f"{corpus / session}.eaf:discourse",
                 str(tmp_path / f"{session}.TextGrid")):
        out = tmp_path / f"out{len(tables)}"
        rc = main(["analyze", str(corpus), "--detections", str(corpus / "truth.csv"), "--tier", tier, "--out", str(out),
                   "--permutations", "9", "--regions", "head", "--thumbnails", "0", "--no-progress"])
        assert rc == 0, tier
        assert not (out / "discourse_hands.png").exists()
        tables.append(_head_table(out))
    # ELAN stores milliseconds, CSV and TextGrid more digits: a span edge may move by one 100 Hz frame
    for t in tables[1:]:
        assert t.keys() == tables[0].keys()
        assert all(abs(t[k] - tables[0][k]) <= 2 for k in t)
    assert {f for f, _ in tables[0]} == {s.label for s in discourse}


@pytest.mark.parametrize("make_args, message", [
    (lambda c, t: ["--tier", "nope"], "no session has a tier 'nope'"),
    (lambda c, t: ["--tier", str(c / "synth_000.eaf")], "pick one with --tier"),
    (lambda c, t: ["--tier", f"{c / 'synth_000.eaf'}:nope"], "no tier 'nope'"),
    (lambda c, t: ["--detections", str(t)], "not in the corpus"),
])
def test_bad_input_is_reported(corpus, tmp_path, capsys, make_args, message):
    stray = tmp_path / "stray.csv"
    stray.write_text("session,start,end,label\nelsewhere,0,1,nod\n")
    args = ["analyze", str(corpus), "--detections", str(corpus / "truth.csv"), "--out", str(tmp_path / "o"),
            "--permutations", "9", "--thumbnails", "0", "--no-progress", *make_args(corpus, stray)]
    assert main(args) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("option", [["--alpha", "1.5"], ["--permutations", "0"], ["--fps", "-1"]])
def test_bad_options_are_rejected(corpus, tmp_path, option):
    with pytest.raises(SystemExit):
        main(["analyze", str(corpus), "--detections", str(corpus / "truth.csv"), "--out", str(tmp_path), *option])


def test_thumbnails_say_why_they_are_skipped(corpus, tmp_path, monkeypatch):
    from torchgesture.io import Corpus
    from torchgesture.report import contact_sheets

    monkeypatch.setitem(sys.modules, "render.video", None)  # as if the render extra were not installed
    thumbs, note = contact_sheets(Corpus(corpus), read_csv(corpus / "truth.csv"), tmp_path)
    assert thumbs == [] and "render extra is not installed" in note
    assert contact_sheets(Corpus(corpus), [], tmp_path) == ([], "no detections to show")


def test_the_core_never_imports_render_at_module_level():
    root = Path(__file__).resolve().parents[1] / "torchgesture"
    for rel in ("analysis.py", "report.py", "cli/analyze.py"):
        tree = ast.parse((root / rel).read_text())
        for node in tree.body:
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            assert not any(n == "render" or n.startswith("render.") for n in names), (rel, names)
