"""The synthetic corpus: files, determinism, ground truth, kinematics, audio and planted relations."""
from __future__ import annotations

import hashlib
import itertools
import re

import numpy as np
import pytest
import soundfile
import torch

from torchgesture.cli.__main__ import main
from torchgesture.datasets import synthetic as syn
from torchgesture.datasets.synthetic import (
    CORPUS_FILES, DISCOURSE_FUNCTIONS, GESTURE_REGION, GESTURES, PLANTED_RELATIONS, SPLITS, SyntheticConfig,
    generate_corpus, generate_session, make_corpus, planted_factor, read_splits,
)
from torchgesture.errors import FormatError
from torchgesture.io import HANDS_CHANNELS, Corpus
from torchgesture.io.annotations import read_csv
from torchgesture.rotations import euler_to_matrix

SMALL = dict(minutes=2.5, seed=11, session_minutes=0.8, examples_per_gesture=4)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A small corpus on disk and in memory."""
    out = tmp_path_factory.mktemp("synthetic")
    return out, make_corpus(out, **SMALL)


@pytest.fixture(scope="module")
def motion_corpus():
    """A larger motion-only corpus for the statistics."""
    return generate_corpus(5.0, seed=21, audio=False)


def _digest(folder) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def _frames(span, fps: float) -> slice:
    return slice(round(span.start * fps), round(span.end * fps))


def _mask(spans, n: int, fps: float) -> np.ndarray:
    m = np.zeros(n, dtype=bool)
    for s in spans:
        m[_frames(s, fps)] = True
    return m


# ----------------------------------------------------------------------------- files

def test_fixed_file_names(written):
    out, corpus = written
    names = {p.name for p in out.iterdir()}
    sessions = [s.name for s in corpus.sessions]
    assert names == set(CORPUS_FILES) | {f"{n}{ext}" for n in sessions for ext in (".bvh", ".wav", ".eaf")}
    assert len(sessions) == 3 and all(re.fullmatch(r"synth_\d{3}", n) for n in sessions)
    assert "--seed 11" in (out / "README.md").read_text()


def test_csvs_match_memory(written):
    out, corpus = written
    for name, spans in (("truth", corpus.truth), ("examples", corpus.examples), ("discourse", corpus.discourse)):
        back = read_csv(out / f"{name}.csv")
        mine = sorted(spans, key=lambda s: (s.session, s.start, s.end, s.label))
        assert [(s.session, s.label) for s in back] == [(s.session, s.label) for s in mine]
        assert np.allclose([(s.start, s.end) for s in back], [(s.start, s.end) for s in mine], atol=1e-6)
    assert {s.label for s in read_csv(out / "truth.csv")} == set(GESTURES)
    assert {s.label for s in read_csv(out / "discourse.csv")} <= set(DISCOURSE_FUNCTIONS)
    assert read_splits(out / "splits.csv") == corpus.splits


def test_deterministic(tmp_path):
    options = dict(minutes=0.5, seed=5, examples_per_gesture=1)
    make_corpus(tmp_path / "a", **options)
    first = _digest(tmp_path / "a")
    make_corpus(tmp_path / "a", overwrite=True, **options)
    assert _digest(tmp_path / "a") == first  # byte-identical, ELAN files included
    make_corpus(tmp_path / "b", **options)
    # another folder: only the absolute media URL inside the .eaf differs
    second = _digest(tmp_path / "b")
    assert {k: v for k, v in second.items() if not k.endswith(".eaf")} == {k: v for k, v in first.items() if not k.endswith(".eaf")}
    for eaf in (tmp_path / "a").glob("*.eaf"):
        a = eaf.read_text().replace(str(tmp_path / "a"), "")
        assert a == (tmp_path / "b" / eaf.name).read_text().replace(str(tmp_path / "b"), "")
    make_corpus(tmp_path / "c", **{**options, "seed": 6})
    other = _digest(tmp_path / "c")
    assert other["truth.csv"] != first["truth.csv"] and other["synth_000.bvh"] != first["synth_000.bvh"]
    assert other["synth_000.wav"] != first["synth_000.wav"]


def test_overwrite_removes_stale_sessions(tmp_path):
    make_corpus(tmp_path, minutes=1.0, seed=1, session_minutes=0.5, examples_per_gesture=1)
    assert (tmp_path / "synth_001.bvh").exists()
    with pytest.raises(FormatError, match="not empty"):
        make_corpus(tmp_path, minutes=0.5, seed=1, examples_per_gesture=1)
    (tmp_path / "notes.txt").write_text("mine")
    make_corpus(tmp_path, minutes=0.5, seed=1, session_minutes=0.5, examples_per_gesture=1, overwrite=True)
    assert not (tmp_path / "synth_001.bvh").exists() and (tmp_path / "notes.txt").exists()


def test_reads_back_with_corpus(written):
    out, corpus = written
    c = Corpus(out)
    assert c.names == [s.name for s in corpus.sessions]
    for mine in corpus.sessions:
        s = c[mine.name]
        assert s.fps == 30.0 and s.n_frames == mine.n_frames and s.audio_path == out / f"{mine.name}.wav"
        assert torch.allclose(s.regions["head"], torch.from_numpy(mine.head), atol=1e-3)
        assert torch.allclose(s.regions["hands"], torch.from_numpy(mine.hands), atol=1e-3)
        for tier in ("gesture_head", "gesture_hands", "discourse", "speech"):
            assert [x.label for x in s.tiers[tier]] == [x.label for x in mine.tiers()[tier]]
        assert len(s.tiers["truth"]) == len(mine.gestures)
        audio, sr = soundfile.read(s.audio_path)
        assert sr == 16000 and audio.shape == (round(mine.duration * sr),)


def test_to_session():
    s = generate_session(20.0, seed=4, audio=False)
    session = s.to_session()
    assert session.duration == pytest.approx(20.0) and session.regions["hands"].dtype == torch.float32
    assert [x.label for x in session.tiers["truth"]] == [x.label for x in s.gestures]


# ----------------------------------------------------------------------------- ground truth

def test_spans_inside_sessions(written, motion_corpus):
    for corpus in (written[1], motion_corpus):
        for s in corpus.sessions:
            for span in s.gestures + s.discourse + s.speech + s.distractors:
                assert 0.0 <= span.start < span.end <= s.duration + 1e-9 and span.session == s.name


def test_no_same_region_overlaps(motion_corpus):
    for s in motion_corpus.sessions:
        for region in ("head", "hands"):
            spans = sorted((g for g in s.gestures if GESTURE_REGION[g.label] == region), key=lambda g: g.start)
            gaps = [b.start - a.end for a, b in itertools.pairwise(spans)]
            assert min(gaps) >= syn._GAP_S - 1.0 / s.fps
        head = [g for g in s.gestures if GESTURE_REGION[g.label] == "head"]
        hands = [g for g in s.gestures if GESTURE_REGION[g.label] == "hands"]
        assert any(a.overlaps(b) for a in head for b in hands)  # the two regions may co-occur


def test_examples_and_splits(written):
    corpus = written[1]
    splits = corpus.splits
    counts = {g: sum(e.label == g for e in corpus.examples) for g in GESTURES}
    assert counts == {g: SMALL["examples_per_gesture"] for g in GESTURES}
    truth = {(g.session, g.start, g.label) for g in corpus.truth}
    assert all((e.session, e.start, e.label) in truth and splits[e.session] == "examples" for e in corpus.examples)
    assert "tune" in splits.values() and not {e.session for e in corpus.examples} & {n for n, sp in splits.items() if sp == "tune"}
    assert set(splits.values()) <= set(SPLITS)


def test_default_plan_has_three_tune_sessions():
    corpus = generate_corpus(10.0, seed=0, audio=False)
    splits = list(corpus.splits.values())
    assert splits.count("tune") == 3 and splits.count("search") >= 1 and splits[0] == "examples"
    assert sum(s.duration for s in corpus.sessions) == pytest.approx(600.0, abs=0.2)
    assert all(60.0 - 1 <= s.duration <= 120.0 + 1 for s in corpus.sessions)
    assert {g: sum(e.label == g for e in corpus.examples) for g in GESTURES} == {g: 8 for g in GESTURES}


def test_gestures_visible_in_their_channels(motion_corpus):
    """Per-span std of each channel inside the gestures vs. in up to 10 random same-length
    windows of speech clear of that region's gestures per span (medians)."""
    rng = np.random.default_rng(0)
    inside, outside = {g: [] for g in GESTURES}, {g: [] for g in GESTURES}
    for s in motion_corpus.sessions:
        X = np.concatenate([s.head, s.hands], axis=1)
        speech = _mask(s.speech, s.n_frames, s.fps)
        for g in GESTURES:
            busy = _mask([x for x in s.gestures if GESTURE_REGION[x.label] == GESTURE_REGION[g]], s.n_frames, s.fps)
            for span in (x for x in s.gestures if x.label == g):
                frames = _frames(span, s.fps)
                inside[g].append(X[frames].std(axis=0))
                n = frames.stop - frames.start
                starts = [w for w in rng.integers(0, s.n_frames - n, 400)
                          if speech[w:w + n].mean() > 0.5 and not busy[w:w + n].any()]
                outside[g] += [X[w:w + n].std(axis=0) for w in starts[:10]]
    ratio = {g: np.median(inside[g], axis=0) / np.median(outside[g], axis=0) for g in GESTURES}
    yaw, pitch = 0, 1
    arm = slice(3, 15)
    assert ratio["shake"][yaw] > 4 and ratio["shake"][yaw] > 3 * ratio["shake"][pitch]
    assert ratio["nod"][pitch] > 3 and ratio["nod"][pitch] > 3 * ratio["nod"][yaw]
    for g in ("so_what", "to_fro", "regress"):
        assert ratio[g][arm].max() > 5, g
    col = {name: 3 + i for i, name in enumerate(HANDS_CHANNELS)}
    assert ratio["to_fro"][col["l_upperarm_yaw"]] > 5 and ratio["to_fro"][col["r_upperarm_yaw"]] > 5
    assert ratio["so_what"][col["l_forearm_pitch"]] > 5 and ratio["so_what"][col["r_forearm_pitch"]] > 5
    assert min(ratio["regress"][col[c]] for c in ("l_forearm_yaw", "r_forearm_yaw", "l_upperarm_pitch", "r_upperarm_pitch")) > 3


def test_gestures_leave_the_other_region_alone(motion_corpus):
    """Mean angular speed of the other region during a gesture (outside the other region's own
    gestures) vs. during speech free of gestures: the head does not take part in hand gestures,
    nor the arms in head gestures."""
    speed = {g: [] for g in GESTURES}
    base = []
    for s in motion_corpus.sessions:
        X = np.concatenate([s.head, s.hands], axis=1)
        v = np.abs(np.diff(X, axis=0, prepend=X[:1])) * s.fps
        speech = _mask(s.speech, s.n_frames, s.fps)
        busy = {r: _mask([x for x in s.gestures if GESTURE_REGION[x.label] == r], s.n_frames, s.fps)
                for r in ("head", "hands")}
        base.append(v[speech & ~busy["head"] & ~busy["hands"]])
        for g in GESTURES:
            other = "hands" if GESTURE_REGION[g] == "head" else "head"
            frames = _mask([x for x in s.gestures if x.label == g], s.n_frames, s.fps) & ~busy[other] & speech
            speed[g].append(v[frames])
    base = np.concatenate(base).mean(axis=0)
    for g in GESTURES:
        ratio = np.concatenate(speed[g]).mean(axis=0) / base
        mine, other = (slice(0, 3), slice(3, 15)) if GESTURE_REGION[g] == "head" else (slice(3, 15), slice(0, 3))
        assert ratio[mine].max() > 3 and ratio[other].max() < 2, (g, ratio.round(2))


def _hands_fk(hands: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Wrist positions (unit bones, shoulder at the origin) and palm normals per side."""
    E = euler_to_matrix(torch.from_numpy(hands.astype(np.float64)).reshape(-1, 4, 3), "YXZ")
    out = {}
    for side, (upper, fore, sign) in {"l": (0, 1, 1.0), "r": (2, 3, -1.0)}.items():
        bone = torch.tensor([sign, 0.0, 0.0], dtype=torch.float64)
        Q_fore = E[:, upper] @ E[:, fore]
        wrist = E[:, upper] @ bone + Q_fore @ bone
        palm = Q_fore @ torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)
        out[side] = (wrist.numpy(), palm.numpy())
    return out


def test_hand_gesture_kinematics(motion_corpus):
    """Forward kinematics in the canonical frame (+X left, +Y up, +Z forward)."""
    checked = {g: 0 for g in ("so_what", "to_fro", "regress")}
    for s in motion_corpus.sessions:
        rest = _hands_fk(s.hands)
        for span in s.gestures:
            if span.label not in checked:
                continue
            checked[span.label] += 1
            frames = _frames(span, s.fps)
            fk = _hands_fk(s.hands[frames])
            if span.label == "so_what":  # hands arc outward and the palms turn up
                before = frames.start
                for side in "lr":
                    assert np.abs(fk[side][0][:, 0]).max() > abs(rest[side][0][before, 0]) + 0.5
                    palm_up = fk[side][1][:, 1].max()
                    assert palm_up > 0.1 and palm_up > rest[side][1][before, 1] + 0.25
            elif span.label == "to_fro":  # both hands move side to side together
                assert np.corrcoef(fk["l"][0][:, 0], fk["r"][0][:, 0])[0, 1] > 0.8
            else:  # circles in the sagittal plane, going back toward the body at the top
                for side in "lr":
                    y, z = (fk[side][0][:, i] - fk[side][0][:, i].mean() for i in (1, 2))
                    assert 0.5 * np.sum(z[:-1] * y[1:] - z[1:] * y[:-1]) > 0.05
    assert min(checked.values()) >= 5


def test_quotas_and_distractors():
    s = generate_session(60.0, seed=8, quotas={"so_what": 6}, audio=False)
    assert sum(g.label == "so_what" for g in s.gestures) >= 6
    kinds = {d.label for d in s.distractors}
    assert kinds == {"beat", "head_beat", "head_turn", "reach"}
    # distractors keep clear of the gestures of their region
    for d in s.distractors:
        region = "head" if d.label.startswith("head") else "hands"
        assert not any(d.overlaps(g) for g in s.gestures if GESTURE_REGION[g.label] == region)


# ----------------------------------------------------------------------------- speech

def _pyworld():
    from torchgesture.speech import _pyworld as load

    return load()


def test_audio_voiced_in_range_and_silent_in_pauses(written):
    pw = _pyworld()
    s = written[1].sessions[0]
    x = s.audio.astype(np.float64)
    f0, t = pw.dio(x, s.sample_rate, f0_floor=60.0, f0_ceil=500.0, frame_period=5.0)
    f0 = pw.stonemask(x, f0, t, s.sample_rate)
    speech = np.zeros(t.size, dtype=bool)
    for p in s.speech:
        speech |= (t >= p.start) & (t < p.end)
    pause = np.ones(t.size, dtype=bool)
    for p in s.speech:
        pause &= ~((t >= p.start - 0.05) & (t < p.end + 0.05))
    voiced = f0 > 0
    assert voiced[speech].mean() > 0.7
    lo, hi = np.percentile(f0[voiced & speech], [2, 98])
    assert 90.0 * 0.95 < lo and hi < 160.0 * 1.05
    # the analysed F0 follows the synthesised contour
    truth = np.interp(t, np.arange(s.n_frames) / s.fps, s.f0)
    both = voiced & speech & (truth > 0)
    assert np.median(np.abs(f0[both] - truth[both])) < 3.0
    ts = np.arange(x.size) / s.sample_rate
    quiet = np.interp(ts, t, pause.astype(float)) > 0.5
    loud = np.interp(ts, t, speech.astype(float)) > 0.5
    assert np.sqrt(np.mean(x[quiet] ** 2)) < 0.01 * np.sqrt(np.mean(x[loud] ** 2))
    # DIO finds spurious low F0 in the room noise of the pauses, like in recordings; the toolkit's
    # voice activity (voiced and loud) finds the phrases
    from torchgesture.speech import prosody_features

    vad = prosody_features(s.audio, s.sample_rate, s.fps, s.n_frames).speaking.numpy()
    assert (vad == _mask(s.speech, s.n_frames, s.fps)).mean() > 0.9


def test_f0_range_is_configurable():
    pw = _pyworld()
    s = generate_session(15.0, seed=3, config=SyntheticConfig(f0_range=(180.0, 260.0)))
    x = s.audio.astype(np.float64)
    f0, t = pw.dio(x, s.sample_rate, f0_floor=60.0, f0_ceil=500.0, frame_period=5.0)
    f0 = pw.stonemask(x, f0, t, s.sample_rate)
    lo, med, hi = np.percentile(f0[f0 > 0], [5, 50, 95])
    assert 171.0 < lo and 180.0 < med < 260.0 and hi < 273.0


def test_motion_follows_speech(motion_corpus):
    in_speech = total = strokes = accented = 0
    for s in motion_corpus.sessions:
        speech = _mask(s.speech, s.n_frames, s.fps)
        gest = _mask(s.gestures, s.n_frames, s.fps)
        in_speech += (gest & speech).sum()
        total += gest.sum()
        for g in s.gestures:
            if g.label != "nod":
                continue
            # the first downstroke of a nod in speech carries a pitch accent: F0 there is above
            # the median of the surrounding second of speech
            f = _frames(g, s.fps)
            pitch = s.head[f, 1] - s.head[f.start, 1]
            down = np.flatnonzero((pitch[1:-1] >= 0.5 * pitch.max()) & (pitch[1:-1] >= pitch[2:]))
            peak = f.start + 1 + int(down[0])
            if not speech[peak]:
                continue
            around = s.f0[max(0, peak - int(s.fps)):peak + int(s.fps)]
            strokes += 1
            accented += s.f0[peak] > np.median(around[around > 0])
    assert in_speech / total > 0.6
    assert strokes >= 20 and accented / strokes > 0.7, (strokes, accented)


# ----------------------------------------------------------------------------- planted relation

def _enrichment(corpus, gesture: str) -> float:
    """Share of the gesture's frames in its favoured discourse functions over their share of
    all discourse frames (1 = no relation)."""
    favoured = {label for label, f in PLANTED_RELATIONS[gesture].items() if f > 1}
    hit = tot = fav = every = 0
    for s in corpus.sessions:
        g = _mask([x for x in s.gestures if x.label == gesture], s.n_frames, s.fps)
        d = _mask(s.discourse, s.n_frames, s.fps)
        f = _mask([x for x in s.discourse if x.label in favoured], s.n_frames, s.fps)
        hit, tot, fav, every = hit + (g & f).sum(), tot + (g & d).sum(), fav + f.sum(), every + d.sum()
    return (hit / tot) / (fav / every)


def test_planted_table_is_consistent():
    assert set(PLANTED_RELATIONS) == set(GESTURES)
    assert all(set(t) <= set(DISCOURSE_FUNCTIONS) for t in PLANTED_RELATIONS.values())
    assert planted_factor("shake", "negation") == 4.0 and planted_factor("shake", "negation", 0.0) == 1.0
    assert planted_factor("to_fro", "warn", 3.0) == 1.0
    with pytest.raises(ValueError, match="unknown gesture"):
        planted_factor("wave", "negation")
    with pytest.raises(ValueError, match="unknown discourse"):
        planted_factor("nod", "greeting")


def test_relation_strength(motion_corpus):
    off = generate_corpus(5.0, seed=21, audio=False, relation_strength=0.0)
    # the speech timeline and the labels are shared; only the gesture placement changes
    assert off.discourse == motion_corpus.discourse
    assert [len(a.gestures) for a in off.sessions] == [len(b.gestures) for b in motion_corpus.sessions]
    on_e = np.array([_enrichment(motion_corpus, g) for g in GESTURES])
    off_e = np.array([_enrichment(off, g) for g in GESTURES])
    assert on_e.mean() > off_e.mean() + 0.4 and (on_e > off_e).sum() >= 4, (on_e, off_e)


# ----------------------------------------------------------------------------- errors and CLI

@pytest.mark.parametrize("options, match", [
    (dict(minutes=0), "minutes"), (dict(fps=-1), "fps"), (dict(relation_strength=-1), "relation_strength"),
    (dict(f0_range=(200, 100)), "f0_range"), (dict(sample_rate=4000), "sample_rate"),
    (dict(examples_per_gesture=0), "examples_per_gesture"), (dict(minutes=0.1), "shorter than 15 s"),
    (dict(seed=-3), "seed"),
])
def test_bad_options(options, match):
    with pytest.raises(ValueError, match=match):
        SyntheticConfig(**options)


def test_too_small_for_examples_and_bad_session_args():
    with pytest.raises(ValueError, match="examples_per_gesture"):
        generate_corpus(0.5, seed=0, examples_per_gesture=30, audio=False)
    with pytest.raises(ValueError, match="split"):
        generate_session(10.0, split="train")
    with pytest.raises(ValueError, match="unknown gesture"):
        generate_session(10.0, quotas={"wave": 1})
    with pytest.raises(ValueError, match="audio=False"):
        generate_corpus(0.5, seed=0, examples_per_gesture=1, audio=False).write("unused")


def test_read_splits_errors(tmp_path):
    p = tmp_path / "splits.csv"
    p.write_text("session,split\nsynth_000,train\n")
    with pytest.raises(FormatError, match=r"splits.csv:2: unknown split"):
        read_splits(p)
    p.write_text("session,split\na,tune\na,search\n")
    with pytest.raises(FormatError, match="twice"):
        read_splits(p)
    p.write_text("name,split\n")
    with pytest.raises(FormatError, match="session,split"):
        read_splits(p)


def test_cli(tmp_path, capsys):
    out = tmp_path / "corpus"
    args = ["make-corpus", str(out), "--minutes", "0.5", "--seed", "2", "--examples-per-gesture", "1", "--quiet",
            "--fps", "60", "--relation-strength", "0"]
    assert main(args) == 0
    assert "1 sessions" in capsys.readouterr().out
    assert {p.name for p in out.iterdir()} >= set(CORPUS_FILES) | {"synth_000.bvh", "synth_000.wav", "synth_000.eaf"}
    assert Corpus(out)["synth_000"].fps == 60.0
    assert main(args) == 2 and "not empty" in capsys.readouterr().err
    assert main(args + ["--overwrite"]) == 0
    assert main(["make-corpus", str(tmp_path / "x"), "--minutes", "0.5", "--examples-per-gesture", "40", "--quiet"]) == 2
    assert "examples_per_gesture" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["make-corpus", str(tmp_path / "y"), "--minutes", "-1"])
