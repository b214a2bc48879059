"""Audio I/O: read_audio, write_wav, audio_info on the real BEAT2 WAVs and synthetic files."""
from __future__ import annotations

import os

import numpy as np
import pytest
import soundfile
import torch

from torchgesture.errors import FormatError
from torchgesture.io.audio import audio_info, read_audio, write_wav

BEAT2_WAVS = {  # take: (subtype, approximate seconds)
    "2_scott_0_1_1": ("FLOAT", 64.1),
    "2_scott_0_2_2": ("PCM_16", 62.0),
    "2_scott_0_3_3": ("PCM_16", 68.0),
    "2_scott_0_4_4": ("PCM_16", 67.0),
    "2_scott_0_5_5": ("PCM_16", 77.0),
}


@pytest.mark.parametrize("take", sorted(BEAT2_WAVS))
def test_real_beat2_wavs(beat2, take):
    path = beat2 / f"{take}.wav"
    subtype, seconds = BEAT2_WAVS[take]
    info = audio_info(path)
    assert (info.sample_rate, info.channels, info.format, info.subtype) == (16000, 1, "WAV", subtype)
    assert info.duration == pytest.approx(seconds, abs=0.05)
    x, rate = read_audio(path)
    assert rate == 16000 and x.dtype == torch.float32 and x.shape == (info.frames,)
    assert float(x.abs().max()) <= 1.0 and float(x.std()) > 1e-3, "speech, not silence"
    if subtype == "PCM_16":  # integer PCM scaled by 1/32768
        k = x[:20000].double() * 32768
        assert torch.equal(k, k.round())


def test_real_segment_matches_full_read(beat2):
    path = beat2 / "2_scott_0_2_2.wav"
    full, rate = read_audio(path, dtype=torch.float64)
    part, _ = read_audio(path, dtype=torch.float64, offset=10.0, duration=2.5)
    assert full.dtype == part.dtype == torch.float64
    assert torch.equal(part, full[160000:200000])
    tail, _ = read_audio(path, offset=61.0)
    assert tail.shape == (full.shape[0] - 61 * rate,)


def test_pcm16_round_trip_within_one_step(tmp_path):
    t = torch.arange(8000, dtype=torch.float64) / 8000
    x = (0.8 * torch.sin(2 * torch.pi * 220 * t)).float()
    write_wav(tmp_path / "a.wav", x, 8000)
    y, rate = read_audio(tmp_path / "a.wav")
    info = audio_info(tmp_path / "a.wav")
    assert rate == 8000 and info.subtype == "PCM_16" and info.frames == 8000
    assert float((y - x).abs().max()) <= 1 / 32768


@pytest.mark.parametrize("subtype, dtype", [("FLOAT", torch.float32), ("DOUBLE", torch.float64)])
def test_float_round_trips_are_exact(tmp_path, subtype, dtype):
    x = torch.rand(1000, dtype=dtype) * 2 - 1
    write_wav(tmp_path / "f.wav", x, 22050, subtype=subtype)
    y, _ = read_audio(tmp_path / "f.wav", dtype=dtype)
    assert audio_info(tmp_path / "f.wav").subtype == subtype
    assert torch.equal(x, y)


def test_stereo_mono_mix_and_channels(tmp_path):
    left = torch.linspace(-0.5, 0.5, 400)
    stereo = torch.stack([left, -0.25 * torch.ones(400)], dim=1)
    write_wav(tmp_path / "s.wav", stereo.numpy(), 16000, subtype="FLOAT")
    both, _ = read_audio(tmp_path / "s.wav", mono=False)
    mono, _ = read_audio(tmp_path / "s.wav")
    assert audio_info(tmp_path / "s.wav").channels == 2
    assert both.shape == (400, 2) and torch.equal(both, stereo)
    assert mono.shape == (400,) and torch.allclose(mono, stereo.mean(dim=1))


def test_pcm_clips_instead_of_wrapping(tmp_path):
    write_wav(tmp_path / "c.wav", np.array([1.5, -2.0, 0.5]), 8000)
    y, _ = read_audio(tmp_path / "c.wav")
    assert y.tolist() == pytest.approx([32767 / 32768, -1.0, 0.5])


def test_other_libsndfile_formats(tmp_path):
    x = (np.arange(3000) % 100 / 100 - 0.5).astype(np.float32)
    soundfile.write(tmp_path / "x.flac", x, 16000, subtype="PCM_24")
    y, rate = read_audio(tmp_path / "x.flac")
    assert rate == 16000 and audio_info(tmp_path / "x.flac").format == "FLAC"
    assert float((y - torch.from_numpy(x)).abs().max()) < 1e-6


@pytest.mark.parametrize("content, words", [
    (b"", "empty file"),
    (b"definitely not audio, just text", "cannot read audio"),
    (b"RIFF\x24\x00\x00\x00WAVEfmt \x10\x00\x00\x00\x01\x00\x01\x00\x80\x3e\x00\x00\x00\x7d\x00\x00"
     b"\x02\x00\x10\x00data\x00\x00\x00\x00", "no audio samples"),
])
def test_unreadable_files_name_the_file_and_reason(tmp_path, content, words):
    p = tmp_path / "bad.wav"
    p.write_bytes(content)
    with pytest.raises(FormatError, match=words) as info:
        read_audio(p)
    assert info.value.path == str(p)
    if words != "no audio samples":
        with pytest.raises(FormatError, match=words):
            audio_info(p)


def test_garbage_error_quotes_libsndfile(tmp_path):
    p = tmp_path / "bad.wav"
    p.write_bytes(b"definitely not audio, just text")
    with pytest.raises(FormatError) as info:
        read_audio(p)
    assert "Format not recognised" in info.value.message and "Error opening" not in info.value.message


def test_missing_file_and_offset_past_end(tmp_path):
    with pytest.raises(FormatError, match="no such file"):
        read_audio(tmp_path / "missing.wav")
    write_wav(tmp_path / "a.wav", torch.zeros(800), 8000)
    with pytest.raises(FormatError, match="past the end"):
        read_audio(tmp_path / "a.wav", offset=0.2)


def test_truncated_file_warns_and_reads_what_is_there(tmp_path):
    write_wav(tmp_path / "full.wav", torch.full((1000,), 0.25), 8000)
    data = (tmp_path / "full.wav").read_bytes()
    (tmp_path / "cut.wav").write_bytes(data[:44 + 2 * 300])
    with pytest.warns(UserWarning, match="truncated"):
        y, _ = read_audio(tmp_path / "cut.wav")
    assert y.shape == (300,) and torch.allclose(y, torch.tensor(0.25))


@pytest.mark.parametrize("kwargs, words", [
    (dict(samples=np.zeros((0,))), "shape"),
    (dict(samples=np.zeros((4, 2, 2))), "shape"),
    (dict(samples=np.array([0.0, np.nan])), "finite"),
    (dict(sample_rate=0), "positive integer"),
    (dict(sample_rate=44100.5), "positive integer"),
    (dict(subtype="ULAW"), "subtype"),
    (dict(name="out.flac"), ".wav suffix"),
])
def test_write_wav_rejects_bad_input_and_keeps_old_file(tmp_path, kwargs, words):
    target = tmp_path / "out.wav"
    write_wav(target, torch.zeros(10), 8000)
    before = target.read_bytes()
    args = {"name": "out.wav", "samples": np.zeros(5), "sample_rate": 8000, **kwargs}
    with pytest.raises(ValueError, match=words):
        write_wav(tmp_path / args.pop("name"), **args)
    assert target.read_bytes() == before and os.listdir(tmp_path) == ["out.wav"]


def test_read_audio_argument_checks(tmp_path):
    write_wav(tmp_path / "a.wav", torch.zeros(10), 8000)
    with pytest.raises(ValueError, match="dtype"):
        read_audio(tmp_path / "a.wav", dtype=torch.int16)
    with pytest.raises(ValueError, match=">= 0"):
        read_audio(tmp_path / "a.wav", offset=-1.0)
