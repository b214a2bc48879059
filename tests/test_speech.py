"""Prosody features: real BEAT2 speech (synchronised with 1906 frames of 30 fps motion) and synthetic tones."""
from __future__ import annotations

import numpy as np
import pytest
import soundfile
import torch

from torchgesture.errors import FormatError
from torchgesture.io import Span
from torchgesture.speech import (
    PROSODY_CHANNELS,
    Prosody,
    ProsodyFeatures,
    prosody_features,
    prosody_from_file,
)

SR = 16000
FPS = 30.0
N_MOTION = 1906  # frames of 2_scott_0_1_1.npz


@pytest.fixture(scope="module")
def beat2_prosody(beat2):
    wav, tg = beat2 / "2_scott_0_1_1.wav", beat2 / "2_scott_0_1_1.TextGrid"
    return prosody_from_file(wav, FPS, n_frames=N_MOTION), prosody_from_file(wav, FPS, n_frames=N_MOTION, textgrid=tg)


def tone(f0: float, seconds: float, sr: int = SR, amp: float = 0.3) -> np.ndarray:
    t = np.arange(int(seconds * sr)) / sr
    return amp * np.sin(2 * np.pi * f0 * t)


@pytest.fixture(scope="module")
def tone_gap():
    """150 Hz for 1 s, 0.6 s of silence, 200 Hz for 1 s."""
    x = np.concatenate([tone(150, 1.0), np.zeros(int(0.6 * SR)), tone(200, 1.0)])
    return x, prosody_features(x, SR, fps=60)


# ----------------------------------------------------------------------------- real speech
def test_beat2_shapes_align_with_motion(beat2_prosody):
    p, _ = beat2_prosody
    assert isinstance(p, Prosody) and p.fps == FPS
    assert p.features.shape == (N_MOTION, len(PROSODY_CHANNELS)) and p.features.dtype == torch.float32
    assert p.speaking.shape == p.voiced.shape == p.f0_hz.shape == (N_MOTION,)
    assert p.speaking.dtype == p.voiced.dtype == torch.bool
    assert torch.isfinite(p.features).all()


def test_beat2_default_frame_count_covers_the_audio(beat2):
    info = soundfile.info(str(beat2 / "2_scott_0_1_1.wav"))
    p = prosody_from_file(beat2 / "2_scott_0_1_1.wav", 10.0)
    assert p.n_frames == round(info.duration * 10)


def test_beat2_voicing_and_pitch_are_plausible(beat2_prosody):
    p, _ = beat2_prosody
    voiced = p.voiced.float().mean()
    assert 0.4 < voiced < 0.9
    assert (p.f0_hz[~p.voiced] == 0).all() and (p.f0_hz[p.voiced] > 0).all()
    median = float(p.f0_hz[p.voiced].median())
    assert 80 < median < 190, median  # an adult male voice (this speaker: ~175 Hz, harvest agrees)


def test_beat2_speaking_agrees_with_the_words(beat2_prosody):
    vad, words = beat2_prosody
    assert 0.6 < vad.speaking.float().mean() < 0.97
    assert 0.6 < words.speaking.float().mean() < 0.97
    assert (vad.speaking == words.speaking).float().mean() > 0.9
    # voicing happens while speaking
    assert (words.speaking[vad.voiced]).float().mean() > 0.9
    # the features do not depend on where the speaking flag came from
    torch.testing.assert_close(vad.features, words.features)


def test_beat2_normalisation(beat2_prosody):
    p, _ = beat2_prosody
    f0, energy = p.features[p.voiced, 0], p.features[p.voiced, 1]
    assert abs(float(f0.mean())) < 0.2 and 0.8 < float(f0.std()) < 1.2
    assert abs(float(energy.mean())) < 0.2 and 0.8 < float(energy.std()) < 1.2
    # silence is quieter than speech
    assert p.features[~p.speaking, 1].mean() < p.features[p.speaking, 1].mean() - 1


def test_derivatives_are_central_differences_per_second(beat2_prosody):
    p, _ = beat2_prosody
    c = p.features[:, :2].double()
    d = torch.gradient(c, spacing=1 / FPS, dim=0)[0]
    dd = torch.gradient(d, spacing=1 / FPS, dim=0)[0]
    torch.testing.assert_close(p.features[:, 2:4].double(), d, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(p.features[:, 4:6].double(), dd, rtol=1e-5, atol=1e-2)


# --------------------------------------------------------------------------------- synthetic
def test_tone_pitch_and_gap(tone_gap):
    _, p = tone_gap
    t = torch.arange(p.n_frames) / p.fps
    first, gap, last = (t > 0.2) & (t < 0.8), (t > 1.15) & (t < 1.45), (t > 1.8) & (t < 2.4)
    assert abs(float(p.f0_hz[first].median()) - 150) < 3
    assert abs(float(p.f0_hz[last].median()) - 200) < 4
    assert not p.voiced[gap].any() and p.voiced[first].all() and p.voiced[last].all()
    assert not p.speaking[gap].any() and p.speaking[first].all() and p.speaking[last].all()
    # F0 (z) in the gap is interpolated between the two tones: finite and inside their range
    f0 = p.features[:, 0]
    lo, hi = float(f0[first].mean()), float(f0[last].mean())
    assert lo < hi
    assert (f0[gap] > lo - 1e-3).all() and (f0[gap] < hi + 1e-3).all()
    assert (torch.diff(f0[gap]) >= -1e-4).all()
    assert p.features[gap, 1].max() < p.features[first, 1].min()


def test_f0_is_continuous_and_flat_at_the_ends():
    x = np.concatenate([np.zeros(SR // 2), tone(120, 1.0), tone(180, 1.0), np.zeros(SR // 2)])
    p = prosody_features(x, SR, fps=60)
    f0 = p.features[:, 0]
    assert not p.voiced[:20].any()
    assert torch.allclose(f0[:20], f0[0].expand(20))  # held flat before the first voiced frame
    assert torch.allclose(f0[-20:], f0[-1].expand(20))
    assert torch.diff(f0).abs().max() < 1.5  # one octave jump spread over the analysis window only


def test_frame_rate_conversion_is_consistent(tone_gap):
    x, p60 = tone_gap
    p30 = prosody_features(x, SR, fps=30)
    # both sample the same 60 Hz contours at t = i / fps
    torch.testing.assert_close(p30.features[:, :2], p60.features[: 2 * p30.n_frames : 2, :2])


def test_n_frames_pads_past_the_audio(tone_gap):
    x, _ = tone_gap
    p = prosody_features(x, SR, fps=30, n_frames=200)
    assert p.n_frames == 200
    assert torch.allclose(p.features[-30:, :2], p.features[-1, :2].expand(30, 2))


def test_words_set_speaking():
    x = tone(150, 2.0)
    spans = [Span(0.5, 1.0, "hello"), Span(1.0, 1.2, ""), Span(1.2, 1.5, "sil")]
    p = prosody_features(x, SR, fps=10, words=spans)
    assert p.speaking.tolist() == [False] * 5 + [True] * 5 + [False] * 10
    as_tuples = prosody_features(x, SR, fps=10, words=[(0.5, 1.0, "hello")])
    as_tiers = prosody_features(x, SR, fps=10, words={"phones": [], "words": spans})
    assert torch.equal(as_tuples.speaking, p.speaking) and torch.equal(as_tiers.speaking, p.speaking)
    with pytest.raises(ValueError, match="word tier"):
        prosody_features(x, SR, fps=10, words={"phones": spans})


def test_stereo_and_tensor_input_match_mono():
    x = tone(130, 1.0)
    mono = prosody_features(x, SR, fps=30)
    stereo = prosody_features(np.stack([x, x], 1), SR, fps=30)
    tensor = prosody_features(torch.from_numpy(x).float(), SR, fps=30)
    torch.testing.assert_close(mono.features, stereo.features)
    torch.testing.assert_close(mono.features, tensor.features, rtol=1e-3, atol=1e-3)


def test_silence_only_is_finite_and_not_speaking():
    p = prosody_features(np.zeros(SR), SR, fps=30)
    assert torch.isfinite(p.features).all() and not p.speaking.any() and not p.voiced.any()


def test_module():
    m = ProsodyFeatures(sample_rate=SR, fps=30)
    out = m(torch.from_numpy(tone(140, 0.5)))
    assert out.features.shape == (15, 6)


# ------------------------------------------------------------------------------------ errors
def test_too_short_audio():
    with pytest.raises(ValueError, match="shorter than one"):
        prosody_features(np.zeros(100), SR, fps=30)


def test_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        prosody_features(np.full(SR, np.nan), SR, fps=30)
    with pytest.raises(ValueError, match="positive"):
        prosody_features(np.zeros(SR), 0, fps=30)
    with pytest.raises(ValueError, match="shape"):
        prosody_features(np.zeros((2, 2, SR)), SR, fps=30)


def test_file_errors(tmp_path):
    short = tmp_path / "short.wav"
    soundfile.write(str(short), np.zeros(50), SR)
    with pytest.raises(FormatError, match="short.wav.*shorter than one"):
        prosody_from_file(short, 30)
    junk = tmp_path / "junk.wav"
    junk.write_bytes(b"not audio")
    with pytest.raises(FormatError, match="junk.wav"):
        prosody_from_file(junk, 30)
    ok = tmp_path / "ok.wav"
    soundfile.write(str(ok), tone(150, 0.5), SR)
    bad_tg = tmp_path / "bad.TextGrid"
    bad_tg.write_text("garbage")
    with pytest.raises(FormatError, match="bad.TextGrid"):
        prosody_from_file(ok, 30, textgrid=bad_tg)
