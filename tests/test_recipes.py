"""The recipes (recipes/*/run.sh): their shared helpers, and every recipe end to end on conf/tiny.yaml.

The end-to-end tests run the real scripts in subprocesses, with the experiment directories under
``tmp_path`` (``--exp``) and the corpora in one directory shared by the synthetic recipes
(``--data``; under pytest-xdist, shared by the workers). Per region, the recipes run stages 0-5
first and then 6-11, so the later ones find their siblings' detections, DBN and GRU. See docs/recipes.md.
"""
from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
SYNTHETIC = {"head": ["shake", "nod"], "hands": ["so_what", "to_fro", "regress"]}
SHARED_DATA = Path(os.environ.get("TORCHGESTURE_DATA", ROOT.parent / "shared" / "data"))


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


config = _load(RECIPES / "common" / "config.py", "recipe_config")




def _gl_works() -> bool:
    """Whether the render stage can run here (an offscreen GL back end)."""
    for name in ("pyrender", "OpenGL", "av"):
        if importlib.util.find_spec(name) is None:
            return False
    from render import compat

    try:
        compat.select_backend()
    except compat.GLUnavailableError:
        return False
    return True


def _env() -> dict[str, str]:
    # one thread per process: the recipes run beside the other test workers on 2 cores
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", NUMBA_NUM_THREADS="1", PYTHON=sys.executable)
    env.pop("PYTHONPATH", None)
    return env


def run_recipe(name: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(RECIPES / name / "run.sh"), *args], cwd=RECIPES / name, env=_env(),
                          capture_output=True, text=True, timeout=900)
    if check and proc.returncode != 0:
        raise AssertionError(f"recipes/{name}/run.sh {' '.join(args)} failed ({proc.returncode}):\n"
                             f"{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc


@pytest.fixture(scope="session")
def shared_root(tmp_path_factory) -> Path:
    """A directory every xdist worker of this run shares (the corpus is built once)."""
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "recipe-data"
    root.mkdir(exist_ok=True)
    return root


# --------------------------------------------------------------------------------------------
# the configuration helper and the option parser


def test_config_doctests():
    import doctest

    assert doctest.testmod(config).failed == 0


def test_config_layers_overrides_and_stage_hashes(tmp_path):
    defaults = tmp_path / "default.yaml"
    defaults.write_text("corpus_minutes: 10\nretrieval_sigma: 0.1\ndbn: {states: 16}\nrender_size: 640x480\n"
                        "dbn_gestures: [shake, nod]\nretrieval_contrast: true\ngru_epochs: 30\nencoder_steps: 60\n")
    tiny = tmp_path / "tiny.yaml"
    tiny.write_text("corpus_minutes: 3\n")
    cfg = config.resolve(defaults, tiny, ["dbn-states=4", "retrieval_contrast=false"], ["gesture=shake"])
    assert cfg == {"gesture": "shake", "corpus_minutes": 3, "retrieval_sigma": 0.1, "dbn_states": 4,
                   "render_size": "640x480", "dbn_gestures": ["shake", "nod"], "retrieval_contrast": False,
                   "gru_epochs": 30, "encoder_steps": 60}
    assert config.shell_value(cfg["dbn_gestures"]) == "'shake nod'"
    assert config.shell_value(cfg["retrieval_contrast"]) == "false"
    # a key changes the digests of its stage and the later ones only
    base = config.stage_hashes(cfg)
    for key, value, stage in (("render_size", "96x72", 8), ("dbn_states", 8, 6), ("corpus_minutes", 5, 0),
                              ("retrieval_sigma", 0.2, 3), ("gru_epochs", 2, 10), ("encoder_steps", 5, 11),
                              # what the retriever reads changes the reduction and the prefilter too
                              ("retrieval_features", "kinematic", 1), ("retrieval_velocity", True, 1)):
        changed = config.stage_hashes({**cfg, key: value})
        assert changed[:stage] == base[:stage] and all(a != b for a, b in zip(changed[stage:], base[stage:])), key
    with pytest.raises(SystemExit, match="unknown option --dbn-stats"):
        config.resolve(defaults, None, ["dbn-stats=4"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("retrieval_sigmaa: 1\n")
    with pytest.raises(SystemExit, match="unknown key 'retrieval_sigmaa'"):
        config.resolve(defaults, bad, [])
    bad.write_text("sigma: 1\n")
    with pytest.raises(SystemExit, match="no known prefix"):
        config.resolve(bad, None, [])


def test_every_recipe_config_resolves():
    for conf in sorted(RECIPES.glob("*/conf/*.yaml")):
        cfg = config.resolve(conf.parent / "default.yaml", conf, [], ["gesture=x", "region=head"])
        assert len(config.stage_hashes(cfg)) == config.N_STAGES, conf
    assert sorted(p.parent.name for p in RECIPES.glob("*/run.sh")) == ["bandai", "nod", "regress", "shake",
                                                                        "so_what", "to_fro"]


def test_demo_uses_the_synthetic_recipes_settings():
    """`torchgesture demo` spells each region's retrieval features and DBN structure once more
    (it runs no recipe); they must stay those of the recipes' default configs."""
    import argparse

    from torchgesture.cli import demo, train_dbn

    parser = argparse.ArgumentParser()
    train_dbn.add_arguments(parser)
    assert {region: list(gs) for region, gs in demo.GESTURES.items()} == SYNTHETIC
    for region, gestures in SYNTHETIC.items():
        for gesture in gestures:
            defaults = RECIPES / gesture / "conf" / "default.yaml"
            cfg = config.resolve(defaults, None, [], [f"gesture={gesture}", f"region={region}"])
            assert ("--velocity" in demo.RETRIEVAL_FEATURES[region]) == cfg["retrieval_velocity"], gesture
            structure = dict(zip(demo.DBN_STRUCTURE[region][::2], demo.DBN_STRUCTURE[region][1::2]))
            assert structure == {"--exclusive": cfg["dbn_exclusive"], "--mean-prior": str(cfg["dbn_mean_prior"])}, gesture
            assert cfg["dbn_states"] == parser.get_default("states"), gesture  # demo leaves --states at its default


def test_run_sh_options(tmp_path):
    out = run_recipe("shake", "--help").stdout
    assert "--stop-stage" in out and "6 train_dbn" in out and "11 learned_retrieval" in out
    bad = run_recipe("shake", "--stage", "x", check=False)
    assert bad.returncode != 0 and "expects a stage number" in bad.stderr
    bad = run_recipe("shake", "--exp", str(tmp_path / "e"), "--no-such-key", "1", check=False)
    assert bad.returncode != 0 and "unknown option --no-such-key" in bad.stderr
    # a stage whose inputs are not done refuses to run
    bad = run_recipe("shake", "--exp", str(tmp_path / "e"), "--data", str(tmp_path / "d"), "--stage", "5",
                     "--stop-stage", "5", check=False)
    assert bad.returncode != 0 and "needs stage 4" in bad.stderr


_RETRIEVAL = ["corpus", "--region", "head", "--examples", "e.csv", "--gesture", "nod"]


@pytest.mark.parametrize("argv, message", [
    (["reduce", *_RETRIEVAL, "--out", "o", "--sigma", "wide"],
     "argument --sigma: expected a positive number or one of median"),
    (["reduce", *_RETRIEVAL, "--out", "o", "--detrend", "-1"], "argument --detrend: expected a positive number, got '-1'"),
    (["prefilter", *_RETRIEVAL, "--out", "o", "--nu", "0"], "argument --nu: expected a positive number, got '0'"),
    (["prefilter", *_RETRIEVAL, "--out", "o", "--target-accuracy", "1.2"],
     "argument --target-accuracy: expected a number in [0, 1], got '1.2'"),
    (["reduce", *_RETRIEVAL, "--out", "o", "--codes", "0"], "argument --codes: expected a positive integer, got '0'"),
    (["reduce", *_RETRIEVAL, "--out", "o", "--max-gap", "-1"],
     "argument --max-gap: expected a non-negative integer, got '-1'"),
    (["tune", *_RETRIEVAL, "--out", "o", "--truth", "t.csv", "--folds", "1"],
     "argument --folds: expected at least 2 folds, got '1'"),
    (["tune", *_RETRIEVAL, "--out", "o", "--truth", "t.csv", "--policy", "best"],
     "argument --policy: expected cv, examples or a finite number, got 'best'"),
    (["learned-retrieval", *_RETRIEVAL, "--truth", "t.csv", "--out", "o", "--encoders", "0"],
     "argument --encoders: expected a positive integer, got '0'"),
    (["learned-retrieval", *_RETRIEVAL, "--truth", "t.csv", "--out", "o", "--raw-weight", "1"],
     "argument --raw-weight: expected a number in [0, 1), got '1'"),
    (["learned-retrieval", *_RETRIEVAL, "--truth", "t.csv", "--out", "o", "--gamma", "nan"],
     "argument --gamma: expected a finite number, got 'nan'"),
    (["clips", "corpus", "--detections", "d.csv", "--out", "o", "--pad", "-0.5"],
     "argument --pad: expected a non-negative number, got '-0.5'"),
    (["synth-inputs", "corpus", "--session", "s", "--out", "o", "--seconds", "-1"],
     "argument --seconds: expected a non-negative number, got '-1'"),
])
def test_stage_code_checks_numbers_as_it_parses(capsys, argv, message):
    """A bad value in a recipe's configuration stops the step while it parses, as retrieve does."""
    steps = _load(RECIPES / "common" / "steps.py", "recipe_steps")
    with pytest.raises(SystemExit) as stop:
        steps.main(argv)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


def test_stage_code_parses_good_values():
    steps = _load(RECIPES / "common" / "steps.py", "recipe_steps")
    parser = steps.build_parser()
    args = parser.parse_args(["reduce", *_RETRIEVAL, "--out", "o", "--sigma", "0.2", "--detrend", "none", "--nu", "1",
                              "--max-gap", "0"])
    assert (args.sigma, args.detrend, args.nu, args.max_gap) == (0.2, None, 1.0, 0)
    assert [parser.parse_args(["tune", *_RETRIEVAL, "--out", "o", "--truth", "t.csv", "--policy", p]).policy
            for p in ("cv", "examples", "0.25")] == ["cv", "examples", 0.25]
    args = parser.parse_args(["learned-retrieval", *_RETRIEVAL, "--truth", "t.csv", "--out", "o", "--raw-weight", "0"])
    assert (args.encoders, args.raw_weight, args.steps) == (2, 0.0, 60)


def test_bandai_clip_choice():
    from torchgesture.datasets.bandai import Clip

    prepare = _load(RECIPES / "bandai" / "local" / "prepare.py", "bandai_prepare")
    clips = [Clip(Path(f"dataset-1_{c}_normal_{i:03d}.bvh"), c, "normal")
             for c, n in (("bye", 10), ("guide", 8), ("walk", 7), ("bow", 5), ("run", 4)) for i in range(n)]
    chosen = prepare.choose_clips(clips, ["bye", "guide"], ["walk", "bow"], 3, 2, 6, seed=0)
    count = {c: sum(x.content == c for x in chosen) for c in ("bye", "guide", "walk", "bow", "run")}
    assert count["bye"] == count["guide"] == 5 and count["walk"] + count["bow"] == 6 and count["run"] == 0
    assert chosen == [c for c in clips if c in chosen]  # input order kept
    assert prepare.choose_clips(clips, ["bye", "guide"], "all", 3, 0, 0, seed=0) == clips
    assert prepare.choose_clips(clips, ["bye"], ["walk"], 3, 2, 6, seed=1) != prepare.choose_clips(
        clips, ["bye"], ["walk"], 3, 2, 6, seed=2)
    with pytest.raises(SystemExit, match="no clips of wave"):
        prepare.choose_clips(clips, ["wave"], "all", 3, 0, 0, seed=0)


# --------------------------------------------------------------------------------------------
# end to end


def _check_retrieval(exp: Path, gestures: list[str], region: str) -> None:
    from torchgesture.io.annotations import read_csv

    kept = float(re.search(r"^kept_fraction (\S+)$", (exp / "kept_fraction.txt").read_text(), re.M).group(1))
    assert 0.0 < kept < 1.0
    for g in gestures:
        pf = json.loads((exp / f"prefilter_{g}.json").read_text())
        assert pf["gesture"] == g and pf["selected"] and 0.0 <= pf["fused_loo_accuracy"] <= 1.0
        th = json.loads((exp / f"threshold_{g}.json").read_text())
        # one prefilter classifier per feature dimension, the velocities' too
        if region == "head" and th["velocity"]:
            assert pf["dims"] == ["yaw", "pitch", "roll", "d_yaw", "d_pitch", "d_roll"]
            assert set(pf["loo_accuracy"]) == set(pf["dims"])
        assert th["policy"] == "cv" and len(th["folds"]) == 3 and not math.isnan(th["threshold"])
        assert th["velocity"] == (region == "head")  # retrieval_velocity: the head recipes' detectors see velocities
        assert th["dim_weights"] is None  # retrieval_dim_weights: none
        det = read_csv(exp / f"detections_{g}.csv")
        assert {d.label for d in det} <= {g}
        assert all(d.score is not None and d.score >= th["threshold"] for d in det)
    report = (exp / "report.md").read_text()
    for g in gestures:
        assert f"| {region} | {g} |" in report and "| search | " in report


def _check_synthesis(exp: Path, gesture: str, region: str, render: bool) -> None:
    from torchgesture.io import read_npz

    assert (exp / "dbn" / "model.pt").stat().st_size > 0
    held = (exp / "dbn" / "holdout.txt").read_text().strip()
    assert not (exp / "dbn" / "train_corpus" / f"{held}.wav").exists()
    assert held not in {line.split(",")[0] for line in (exp / "dbn" / "detections.csv").read_text().splitlines()}
    motion = read_npz(exp / "synth" / f"{gesture}.npz")
    assert motion.regions[region].shape == (90, 3 if region == "head" else 12)  # synth_seconds 3 at 30 fps
    if render:
        assert (exp / "render" / "detection_01.mp4").stat().st_size > 0
        assert (exp / "render" / f"synthesized_{gesture}.mp4").stat().st_size > 0
    assert (exp / "analysis" / "report.html").stat().st_size > 0


def _check_learned_retrieval(exp: Path, gestures: list[str], region: str) -> None:
    from torchgesture.models.encoder import FrameEncoder

    report = (exp / "report.md").read_text()
    for g in gestures:
        result = json.loads((exp / "learned_retrieval" / f"{g}.json").read_text())
        assert result["gesture"] == g and result["region"] == region
        for kind in ("plain", "encoded"):
            assert all(0.0 <= result[kind][m] <= 1.0 for m in ("precision", "recall", "f")), result[kind]
            assert not math.isnan(result[kind]["threshold"])
        # the plain retriever is stages 3-4's: the same search-split detections as stage 5 reports
        row = re.search(rf"^\| search \| \d+ \| {g} \| (\d+) \| (\d+) \|", report, re.M)
        plain = result["plain"]
        assert (plain["n_detections"], plain["n_truth"]) == (int(row.group(1)), int(row.group(2))), (plain, row)
        assert result["encoded"]["n_truth"] == plain["n_truth"]
        assert result["encoders"] == 2 and len(result["loss_last"]) == 2
        assert all(math.isfinite(x) for x in result["loss_first"] + result["loss_last"])
        for k in range(2):
            encoder = FrameEncoder.load(exp / "learned_retrieval" / f"{g}_encoder_{k}.pt")
            # the retriever's features: the head's 3 angles with their velocities, the hands' 12 angles
            assert encoder.in_dim == (6 if region == "head" else 12) and encoder.dim == 4  # tiny: encoder_dim 4


def _check_generator(exp: Path, gesture: str, region: str) -> None:
    import numpy as np

    from torchgesture import load_generator
    from torchgesture.io import read_npz
    from torchgesture.models import GRUGenerator

    model = load_generator(exp / "gru" / "model.pt")
    assert isinstance(model, GRUGenerator) and model.region == region and gesture in model.constraint_labels
    motion = read_npz(exp / "gru_synth" / f"{gesture}.npz")
    assert motion.regions[region].shape == (90, 3 if region == "head" else 12)
    assert np.isfinite(np.asarray(motion.regions[region])).all()
    motions = json.loads((exp / "gru_synth" / "compare.json").read_text())["motions"]
    assert set(motions) == {"recorded", f"dbn:{gesture}", f"gru:{gesture}"}  # tiny: synth_baseline false
    for row in motions.values():
        assert row["seconds"] == pytest.approx(3.0) and row["detections"][gesture] >= 0
        assert row["per_minute"][gesture] == pytest.approx(20 * row["detections"][gesture])


@pytest.mark.parametrize("region", ["head", "hands"])
def test_synthetic_recipes_end_to_end(region, tmp_path, shared_root):
    render = _gl_works()
    names = SYNTHETIC[region]
    common = ["--conf", "conf/tiny.yaml", "--data", str(shared_root)]
    exp = {n: tmp_path / "exp" / n for n in names}
    for n in names:
        run_recipe(n, *common, "--exp", str(exp[n]), "--stop-stage", "5")
        _check_retrieval(exp[n], [n], region)
    for i, n in enumerate(names):
        if render:
            out = run_recipe(n, *common, "--exp", str(exp[n])).stdout
        else:  # no GL back end: everything but the render stage
            out = run_recipe(n, *common, "--exp", str(exp[n]), "--stop-stage", "7").stdout
            out += run_recipe(n, *common, "--exp", str(exp[n]), "--stage", "9").stdout
        assert "retrieving" not in out, f"{n} retrieved a sibling's gesture itself:\n{out}"
        if i > 0:  # the siblings' inputs are the same: the DBN and the GRU are trained once per region
            assert out.count("trained on the same inputs; copied it") == 2, out
        sources = dict(line.split(" ", 1) for line in (exp[n] / "dbn" / "sources.txt").read_text().splitlines())
        assert sources == {g: str(exp[g] / f"detections_{g}.csv") for g in names}
        _check_synthesis(exp[n], n, region, render)
        _check_generator(exp[n], n, region)
        _check_learned_retrieval(exp[n], [n], region)
    # a second run finds every stage done; a changed key reruns its stage only
    out = run_recipe(names[0], *common, "--exp", str(exp[names[0]]), "--stop-stage", "5").stdout
    assert out.count("done already") == 6, out
    if render:
        out = run_recipe(names[0], *common, "--exp", str(exp[names[0]]), "--analyze-permutations", "20",
                         "--stop-stage", "9").stdout
        assert out.count("done already") == 9 and "stage 9 analyze\n" in out, out
    if region == "head":  # the RESULTS.md writer
        results = tmp_path / "RESULTS.md"
        subprocess.run([sys.executable, str(RECIPES / "common" / "steps.py"), "results", str(exp["nod"]), "--out",
                        str(results)], check=True, env=_env(), capture_output=True)
        text = results.read_text()
        assert "| nod | " in text and "(copied) " in text and "## Time per stage" in text, text
        assert "## GRU generator (stage 10)" in text and "| gru:nod | " in text, text
        assert "## Learned retrieval (stage 11)" in text and "10: " in text and "11: " in text, text


def test_bandai_recipe(tmp_path):
    if not (SHARED_DATA / "bandai-namco").is_dir():
        pytest.skip(f"the Bandai-Namco data is not at {SHARED_DATA / 'bandai-namco'} (set TORCHGESTURE_DATA)")
    from torchgesture.io.annotations import read_csv

    exp = tmp_path / "exp" / "bandai"
    render = _gl_works()
    common = ["--conf", "conf/tiny.yaml", "--exp", str(exp), "--data", str(tmp_path / "data")]
    if render:
        out = run_recipe("bandai", *common).stdout
    else:  # no GL back end: everything but the render stage
        out = run_recipe("bandai", *common, "--stop-stage", "7").stdout
        out += run_recipe("bandai", *common, "--stage", "9").stdout
    assert out.count("corpus has no speech") == 4  # stages 6, 7, 9 and 10
    _check_retrieval(exp, ["wave_both", "guide"], "hands")
    _check_learned_retrieval(exp, ["wave_both", "guide"], "hands")
    corpus = Path((exp / "corpus.path").read_text().strip())
    splits = dict(line.split(",") for line in (corpus / "splits.csv").read_text().split()[1:])
    assert splits == {"bandai_examples": "examples", "bandai_tune_1": "tune", "bandai_search_1": "search"}
    assert {s.session for s in read_csv(corpus / "examples.csv")} == {"bandai_examples"}
    truth = read_csv(corpus / "truth.csv")
    for g in ("wave_both", "guide"):
        assert {s.session for s in truth if s.label == g} - {"bandai_examples"}, f"no {g} clip in the streams"
    # the clips are links into the shared data, not copies
    assert all(p.is_symlink() for p in (corpus / "clips").rglob("*.bvh"))
    if render:
        assert (exp / "render" / "detection_01.mp4").stat().st_size > 0
