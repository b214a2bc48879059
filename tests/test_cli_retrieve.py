"""``torchgesture retrieve`` end to end on a small synthetic corpus."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from torchgesture.cli.__main__ import main
from torchgesture.evaluate import precision_recall_f
from torchgesture.io.annotations import read_annotations, read_csv, write_csv

ROOT = Path(__file__).resolve().parents[1]


def retrieve(corpus, out, *extra):
    return main(["retrieve", str(corpus), "--examples", str(corpus / "examples.csv"), "--gesture", "shake",
                 "--region", "head", "--out", str(out), "--quiet", *extra])


def test_end_to_end_with_tuning_and_exports(corpus, tmp_path, capsys):
    out = tmp_path / "shake.csv"
    assert retrieve(corpus, out, "--tune", str(corpus / "truth.csv"), "--elan", str(tmp_path / "elan"),
                    "--anvil", str(tmp_path / "anvil"), "--summary", str(tmp_path / "shake.json")) == 0
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith("shake: ") and "detections in 3 sessions" in summary and "min searched" in summary
    assert "3-fold CV by sessions" in summary and "% of frames kept" in summary
    assert out.read_text().splitlines()[0] == "session,start,end,label,score"
    det = read_csv(out)
    assert det and {d.label for d in det} == {"shake"}
    truth = read_csv(corpus / "truth.csv")
    assert precision_recall_f(det, truth, "shake").f >= 0.5
    threshold = float(summary.split("threshold ")[1].split()[0])
    assert min(d.score for d in det) >= threshold * (1 - 1e-3)
    record = json.loads((tmp_path / "shake.json").read_text())
    assert record["threshold"] == pytest.approx(threshold, rel=1e-3) and record["detections"] == len(det)
    assert record["threshold_source"].startswith("3-fold CV") and record["region"] == "head"
    eafs = sorted((tmp_path / "elan").glob("*.eaf"))
    assert [p.stem for p in eafs] == sorted({d.session for d in det})
    back = [s for p in eafs for s in read_annotations(p)["shake"]]
    assert len(back) == len(det)
    assert len(list((tmp_path / "anvil").glob("*.anvil"))) == len(eafs)


def test_threshold_sessions_and_sigma(corpus, tmp_path, capsys):
    low, high = tmp_path / "low.csv", tmp_path / "high.csv"
    assert retrieve(corpus, low, "--threshold", "0.5", "--sessions", "synth_002") == 0
    assert "threshold 0.5 (given)" in capsys.readouterr().out
    assert retrieve(corpus, high, "--threshold", "0.7", "--sessions", "synth_002") == 0
    lo, hi = read_csv(low), read_csv(high)
    assert {d.session for d in lo} == {"synth_002"} and all(d.score >= 0.5 for d in lo)
    assert set(hi) <= set(lo) and len(hi) < len(lo)  # a threshold filters the same suppressed candidates
    assert retrieve(corpus, tmp_path / "paper.csv", "--sigma", "0.1", "--contrast") == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "sigma 0.1;" in line and "contrast on" in line and "examples only" in line
    assert retrieve(corpus, tmp_path / "vel.csv", "--velocity", "--warp-weight", "1", "--threshold", "0.5",
                    "--sessions", "synth_002", "--summary", str(tmp_path / "vel.json")) == 0
    record = json.loads((tmp_path / "vel.json").read_text())
    assert record["velocity"] is True and record["warp_weight"] == 1.0 and "warp weight 1;" in capsys.readouterr().out
    assert record["dim_weights"] is None
    assert retrieve(corpus, tmp_path / "w.csv", "--dim-weights", "consistency", "--threshold", "0.5",
                    "--sessions", "synth_002", "--summary", str(tmp_path / "w.json")) == 0
    record = json.loads((tmp_path / "w.json").read_text())
    assert len(record["dim_weights"]) == 3 and sum(record["dim_weights"]) == pytest.approx(3, abs=1e-3)
    assert "consistency-weighted dimensions" in capsys.readouterr().out
    assert retrieve(corpus, tmp_path / "k.csv", "--features", "kinematic", "--threshold", "0.5",
                    "--sessions", "synth_002", "--summary", str(tmp_path / "k.json")) == 0
    assert json.loads((tmp_path / "k.json").read_text())["features"] == "kinematic"
    assert "kinematic features;" in capsys.readouterr().out


def test_learned_encoder(corpus, tmp_path, capsys):
    assert retrieve(corpus, tmp_path / "enc.csv", "--encoder-steps", "3", "--threshold", "0.5", "--sessions",
                    "synth_002", "--summary", str(tmp_path / "enc.json")) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "learned encoder (3 steps)" in line and "contrast off" in line
    record = json.loads((tmp_path / "enc.json").read_text())
    assert record["encoder_steps"] == 3 and record["contrast"] is False
    assert len(record["dim_weights"]) == 3  # the learned retriever weighs the dimensions by default
    assert retrieve(corpus, tmp_path / "enc0.csv", "--encoder-steps", "3", "--dim-weights", "none", "--threshold",
                    "0.5", "--sessions", "synth_002", "--summary", str(tmp_path / "enc0.json")) == 0
    assert json.loads((tmp_path / "enc0.json").read_text())["dim_weights"] is None
    assert retrieve(corpus, tmp_path / "enc2.csv", "--encoder-steps", "2", "--sigma", "0.3", "--contrast",
                    "--threshold", "0.5", "--sessions", "synth_002") == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "sigma 0.3;" in line and "contrast on" in line  # the raw-angle part's width
    assert all(d.score >= 0.5 for d in read_csv(tmp_path / "enc.csv"))
    assert retrieve(corpus, tmp_path / "es.csv", "--encoder-steps", "10", "--early-stopping", "--threshold", "0.5",
                    "--sessions", "synth_002", "--summary", str(tmp_path / "es.json")) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "learned encoder (10 steps, stopped at 10, 10)" in line  # one check, at step 10, per encoder
    assert json.loads((tmp_path / "es.json").read_text())["early_stopping"] is True
    assert retrieve(corpus, tmp_path / "es0.csv", "--early-stopping", "--threshold", "0.5") == 2
    assert "give --encoder-steps N too" in capsys.readouterr().err and not (tmp_path / "es0.csv").exists()
    with pytest.raises(SystemExit):  # argparse refuses it before anything runs
        retrieve(corpus, tmp_path / "none.csv", "--encoder-steps", "0")
    assert "expected a positive integer" in capsys.readouterr().err and not (tmp_path / "none.csv").exists()


def test_choices_mirror_the_library():
    """The parser names the library's choices without importing it; the copies must agree."""
    import inspect

    from torchgesture import distributed_retrieval, retrieval
    from torchgesture.cli import retrieve as cli
    from torchgesture.models.encoder import learned_retriever

    assert cli.COHORT_SCOPES == retrieval.COHORT_SCOPES and cli.STRATEGIES == distributed_retrieval.STRATEGIES
    for name, function in (("plain", retrieval.GestureRetriever.__init__), ("learned", learned_retriever)):
        defaults = inspect.signature(function).parameters
        assert cli.COHORT_DEFAULTS[name] == (defaults["cohort"].default, defaults["cohort_weight"].default), name


def test_cohort(corpus, tmp_path, capsys):
    assert retrieve(corpus, tmp_path / "c.csv", "--cohort", "8", "--threshold", "0.2", "--sessions", "synth_002",
                    "--summary", str(tmp_path / "c.json")) == 0
    assert "cohort of 8 windows;" in capsys.readouterr().out
    assert json.loads((tmp_path / "c.json").read_text())["cohort"] == 8
    assert retrieve(corpus, tmp_path / "p.csv", "--threshold", "0.2", "--sessions", "synth_002") == 0
    assert "cohort of" not in capsys.readouterr().out
    cohort, plain = read_csv(tmp_path / "c.csv"), read_csv(tmp_path / "p.csv")
    assert cohort and plain and cohort != plain  # the cohort term lowers every score
    with pytest.raises(SystemExit):
        retrieve(corpus, tmp_path / "none.csv", "--cohort", "-2")
    assert "expected a non-negative integer" in capsys.readouterr().err
    assert retrieve(corpus, tmp_path / "s.csv", "--cohort", "8", "--cohort-scope", "session", "--threshold", "0.2",
                    "--sessions", "synth_002", "--summary", str(tmp_path / "s.json")) == 0
    assert "cohort of 8 windows per session;" in capsys.readouterr().out
    assert json.loads((tmp_path / "s.json").read_text())["cohort_scope"] == "session"
    assert read_csv(tmp_path / "s.csv") != cohort  # the session's own windows, not the corpus-wide ones


def test_contrast_margin(corpus, tmp_path, capsys):
    assert retrieve(corpus, tmp_path / "m.csv", "--contrast-margin", "0.05", "--threshold", "0.2", "--sessions",
                    "synth_002", "--summary", str(tmp_path / "m.json")) == 0
    assert "contrast on (margin 0.05);" in capsys.readouterr().out
    assert json.loads((tmp_path / "m.json").read_text())["contrast_margin"] == 0.05
    assert retrieve(corpus, tmp_path / "p.csv", "--threshold", "0.2", "--sessions", "synth_002") == 0
    assert "contrast on;" in capsys.readouterr().out
    strict, plain = read_csv(tmp_path / "m.csv"), read_csv(tmp_path / "p.csv")
    assert strict and len(strict) < len(plain)  # the shakes that only just beat the nods are dropped


@pytest.mark.parametrize("extra, message", [
    (["--gesture", "wave"], "no examples labelled 'wave' (labels present: nod, regress, shake, so_what, to_fro)"),
    (["--sessions", "synth_009"], "--sessions names unknown session(s) synth_009"),
])
def test_bad_input_exits_2(corpus, tmp_path, capsys, extra, message):
    args = ["retrieve", str(corpus), "--examples", str(corpus / "examples.csv"), "--gesture", "shake",
            "--region", "head", "--out", str(tmp_path / "x.csv"), "--quiet", *extra]
    assert main(args) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--sigma", "wide"], "argument --sigma: expected a positive number or one of median, zhou, mean, nn, got 'wide'"),
    (["--sigma", "-0.1"], "argument --sigma: expected a positive number or one of median"),
    (["--threshold", "nan"], "argument --threshold: expected a finite number, got 'nan'"),
    (["--detrend", "-1"], "argument --detrend: expected a positive number, got '-1'"),
    (["--contrast-margin", "inf"], "argument --contrast-margin: expected a finite number, got 'inf'"),
    (["--contrast-margin", "x"], "argument --contrast-margin: expected a number, got 'x'"),
    (["--devices", "0"], "argument --devices: expected a positive integer, got '0'"),
    (["--num-nodes", "-2"], "argument --num-nodes: expected a positive integer, got '-2'"),
])
def test_bad_numbers_stop_the_parse(tmp_path, capsys, extra, message):
    """Numeric options are checked as the arguments are parsed (status 2), before any file is read:
    the corpus and the examples named here do not exist."""
    args = ["retrieve", str(tmp_path / "nowhere"), "--examples", str(tmp_path / "none.csv"), "--gesture", "shake",
            "--region", "head", "--out", str(tmp_path / "x.csv"), "--quiet", *extra]
    with pytest.raises(SystemExit) as stop:
        main(args)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def test_example_outside_the_corpus(corpus, tmp_path, capsys):
    from torchgesture.io import Span

    write_csv(tmp_path / "ex.csv", [Span(0, 1, "nod", "elsewhere"), Span(1, 2, "nod", "synth_000")])
    assert main(["retrieve", str(corpus), "--examples", str(tmp_path / "ex.csv"), "--gesture", "nod", "--region",
                 "head", "--out", str(tmp_path / "x.csv"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "ex.csv: example session(s) elsewhere not in corpus" in err and not (tmp_path / "x.csv").exists()


def test_console_command(corpus, tmp_path):
    """The installed form: ``python -m torchgesture.cli`` with the arguments external checks use."""
    out = tmp_path / "nod.csv"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-m", "torchgesture.cli", "retrieve", str(corpus), "--examples",
                           str(corpus / "examples.csv"), "--gesture", "nod", "--region", "head", "--tune",
                           str(corpus / "truth.csv"), "--out", str(out)], capture_output=True, text=True, env=env,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "nod: " in proc.stdout and read_csv(out)
    assert "scoring nod" in proc.stderr  # the progress bar
