"""`torchgesture train-dbn` and `torchgesture synthesize` on a tiny generated corpus."""
from __future__ import annotations

import math

import numpy as np
import pytest
import soundfile
import torch

from torchgesture.cli.__main__ import main
from torchgesture.generators import frame_constraints
from torchgesture.dbn import ConstrainedDBN
from torchgesture.io import Span, read_motion
from torchgesture.io.annotations import write_csv, write_textgrid
from torchgesture.io.npz import write_npz
from torchgesture.speech import prosody_from_file

SR, FPS, SECONDS = 16000, 30.0, 6.0


def speech_like(seconds: float, seed: int) -> np.ndarray:
    """Voiced syllables with rising and falling F0, separated by short pauses."""
    rng = np.random.default_rng(seed)
    x = np.zeros(int(seconds * SR))
    t = 0.3
    while t < seconds - 0.6:
        n = int(rng.uniform(0.15, 0.4) * SR)
        f0 = rng.uniform(100, 160) * np.linspace(1, rng.uniform(0.8, 1.25), n)
        phase = 2 * np.pi * np.cumsum(f0) / SR
        a = int(t * SR)
        x[a:a + n] = 0.3 * np.sin(phase) * np.hanning(n) ** 0.3
        t += n / SR + rng.uniform(0.05, 0.5)
    return x


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("corpus")
    rng = np.random.default_rng(0)
    T = int(SECONDS * FPS)
    detections = []
    for i in range(3):
        name = f"s{i}"
        head = rng.standard_normal((T, 3)) * 0.5
        a, b = 1.0 + i * 0.5, 3.0 + i * 0.5
        frames = np.arange(int(a * FPS), int(b * FPS))
        head[frames, 1] += 10 * np.sin(2 * np.pi * 2.0 * frames / FPS)  # nodding at 2 Hz
        write_npz(root / f"{name}.npz", {"head": torch.from_numpy(head).float()}, FPS)
        soundfile.write(str(root / f"{name}.wav"), speech_like(SECONDS, i), SR)
        detections.append(Span(a, b, "nod", name, 0.9))
        detections.append(Span(4.0, 5.0, "shake", name, 0.5))
    detections.append(Span(4.5, 5.5, "nod", "s0", 0.8))  # overlaps a shake, and wins
    detections.append(Span(1.0, 2.0, "nod", "not_in_corpus", 0.7))
    write_textgrid(root / "s1.TextGrid", {"words": [Span(0.2, 2.5, "hello", "s1"), Span(3.0, 5.8, "world", "s1")]},
                   duration=SECONDS)
    write_csv(root.parent / "detections.csv", detections)
    return root, root.parent / "detections.csv"


@pytest.fixture(scope="module")
def trained(corpus):
    root, det = corpus
    out = root.parent / "head.pt"
    rc = main(["train-dbn", str(root), "--detections", str(det), "--region", "head", "--out", str(out),
               "--states", "4", "--max-iter", "8", "--quiet"])
    assert rc == 0
    return out


def test_train_dbn_writes_a_head_model(trained, capsys):
    model = ConstrainedDBN.load(trained)
    assert model.region == "head" and model.fps == FPS
    assert model.constraint_labels == ["none", "nod", "shake"]
    assert model.n_states == 4 and model.motion_mean_.shape == (4, 3) and model.speech_mean_.shape == (4, 6)
    assert model.motion_norm is not None and model.motion_norm.mean_.shape == (3,)
    assert 1 <= model.n_iter_ <= 8 and np.isfinite(model.history_).all()


def test_train_dbn_reports(corpus, tmp_path, capsys):
    root, det = corpus
    out = tmp_path / "m.pt"
    assert main(["train-dbn", str(root), "--detections", str(det), "--region", "head", "--out", str(out),
                 "--states", "3", "--max-iter", "2", "--quiet", "--no-znorm"]) == 0
    text = capsys.readouterr().out
    assert "not_in_corpus" in text and "speaking frames" in text and "nod" in text
    assert ConstrainedDBN.load(out).motion_norm is None


def test_train_dbn_exclusive_chain_and_mean_prior(corpus, tmp_path, capsys):
    root, det = corpus
    out = tmp_path / "x.pt"
    assert main(["train-dbn", str(root), "--detections", str(det), "--region", "head", "--out", str(out),
                 "--states", "6", "--exclusive", "2", "--left-to-right", "--mean-prior", "inf", "--max-iter", "3",
                 "--quiet"]) == 0
    assert "6 states (2 exclusive per gesture)" in capsys.readouterr().out
    model = ConstrainedDBN.load(out)
    assert model.exclusive_states == {"nod": 2, "shake": 2} and model.left_to_right and model.mean_prior == math.inf
    # shared states first, then nod's block, then shake's: "none" never enters a gesture's states
    assert torch.all(model.prior_[0, 2:] == 0) and torch.all(model.transition_[0][:, 2:] == 0)
    # the exclusive states' motion means stayed where they started (frozen by the infinite prior)
    assert torch.equal(model.motion_mean_[2:], model.motion_mean_prior_[2:])


def test_train_dbn_deltas_and_synthesize(corpus, tmp_path, capsys):
    root, det = corpus
    model_path, out = tmp_path / "d.pt", tmp_path / "d.npz"
    assert main(["train-dbn", str(root), "--detections", str(det), "--region", "head", "--out", str(model_path),
                 "--states", "4", "--deltas", "--max-iter", "3", "--quiet"]) == 0
    assert "4 states, with deltas" in capsys.readouterr().out
    model = ConstrainedDBN.load(model_path)
    assert model.deltas and model.motion_mean_.shape == (4, 6)  # statics and their deltas
    assert main(["synthesize", "--model", str(model_path), "--audio", str(root / "s0.wav"), "--constraint", "nod",
                 "--out", str(out), "--region", "head"]) == 0
    with np.load(out) as npz:
        assert npz["head"].shape == (180, 3) and np.isfinite(npz["head"]).all()


@pytest.mark.parametrize("extra, message", [
    (["--left-to-right"], "--exclusive: --left-to-right and --mean-prior act on exclusive states"),
    (["--exclusive", "3"], "--exclusive: exclusive_states"),
])
def test_train_dbn_structure_errors(corpus, tmp_path, capsys, extra, message):
    root, det = corpus
    assert main(["train-dbn", str(root), "--detections", str(det), "--region", "head", "--out",
                 str(tmp_path / "x.pt"), "--states", "5", "--max-iter", "1", "--quiet", *extra]) == 2
    assert message in capsys.readouterr().err and not (tmp_path / "x.pt").exists()


def test_constraints_paint_highest_score_last():
    spans = [Span(0.0, 1.0, "shake", "s", 0.5), Span(0.5, 1.5, "nod", "s", 0.9), Span(1.2, 2.0, "shake", "s", None)]
    g = frame_constraints(spans, ["none", "nod", "shake"], n_frames=25, fps=10.0)
    assert g.tolist() == [2] * 5 + [1] * 10 + [2] * 5 + [0] * 5


@pytest.mark.parametrize("suffix", [".npz", ".bvh"])
def test_synthesize_writes_motion(corpus, trained, tmp_path, suffix, capsys):
    root, _ = corpus
    out = tmp_path / f"nod{suffix}"
    assert main(["synthesize", "--model", str(trained), "--audio", str(root / "s0.wav"), "--constraint", "nod",
                 "--out", str(out), "--region", "head"]) == 0
    assert "180 frames" in capsys.readouterr().out
    if suffix == ".npz":
        with np.load(out) as npz:
            assert sorted(npz.files) == ["fps", "head"]
            assert float(npz["fps"]) == FPS and npz["head"].shape == (180, 3)
            assert np.isfinite(npz["head"]).all()
    session = read_motion(out)
    assert session.fps == pytest.approx(FPS) and session.region("head").shape == (180, 3)


def test_synthesize_with_textgrid_and_viterbi(corpus, trained, tmp_path):
    root, _ = corpus
    out = tmp_path / "none.npz"
    assert main(["synthesize", "--model", str(trained), "--audio", str(root / "s1.wav"), "--textgrid",
                 str(root / "s1.TextGrid"), "--method", "viterbi", "--smoothing", "0", "--out", str(out)]) == 0
    head = read_motion(out).region("head")
    model = ConstrainedDBN.load(trained)
    posture = model.motion_norm.inverse_transform(model.mean_posture_.float())
    silent = torch.arange(180) / FPS < 0.2  # before the first word
    torch.testing.assert_close(head[silent], posture.expand(int(silent.sum()), 3), atol=1e-3, rtol=0)
    # --speech-weight reaches the model: the same as the API call with that weight
    weighted = tmp_path / "weighted.npz"
    assert main(["synthesize", "--model", str(trained), "--audio", str(root / "s1.wav"), "--textgrid",
                 str(root / "s1.TextGrid"), "--constraint", "nod", "--speech-weight", "0.2", "--smoothing", "0",
                 "--out", str(weighted)]) == 0
    prosody = prosody_from_file(root / "s1.wav", model.fps, textgrid=root / "s1.TextGrid")
    expected = model.synthesize(prosody.features, "nod", speaking=prosody.speaking, smoothing=0, speech_weight=0.2)
    torch.testing.assert_close(read_motion(weighted).region("head"), expected, atol=1e-4, rtol=0)


def test_synthesize_errors(corpus, trained, tmp_path, capsys):
    root, _ = corpus
    base = ["synthesize", "--model", str(trained), "--audio", str(root / "s0.wav"), "--out", str(tmp_path / "x.npz")]
    assert main(base + ["--constraint", "so_what"]) == 2
    err = capsys.readouterr().err
    assert "unknown constraint 'so_what'" in err and "known: none, nod, shake" in err
    assert main(base + ["--region", "hands"]) == 2
    assert "is a head model, not a hands model" in capsys.readouterr().err
    short = tmp_path / "short.wav"
    soundfile.write(str(short), np.zeros(100), SR)
    assert main(["synthesize", "--model", str(trained), "--audio", str(short), "--out", str(tmp_path / "y.npz")]) == 2
    assert "shorter than one" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse refuses a negative stream weight
        main(base + ["--speech-weight", "-1"])
    assert "non-negative" in capsys.readouterr().err
    assert main(base[:-1] + [str(tmp_path / "x.csv")]) == 2
    assert "must be .npz or .bvh" in capsys.readouterr().err
    assert main(["synthesize", "--model", str(tmp_path / "missing.pt"), "--audio", str(short), "--out", "z.npz"]) == 2
    assert "no such file" in capsys.readouterr().err


def test_train_dbn_without_audio_fails(tmp_path, capsys):
    write_npz(tmp_path / "a.npz", {"head": torch.zeros(30, 3)}, FPS)
    det = tmp_path / "det.csv"
    write_csv(det, [Span(0.0, 0.5, "nod", "a", 1.0)])
    assert main(["train-dbn", str(tmp_path), "--detections", str(det), "--region", "head",
                 "--out", str(tmp_path / "m.pt"), "--quiet"]) == 2
    assert "no speaking frames" in capsys.readouterr().err
