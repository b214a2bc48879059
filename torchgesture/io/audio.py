"""Speech audio: read any libsndfile format into a tensor, write WAV, and peek at the header.

Samples are floats in ``[-1, 1]`` (integer PCM is scaled by libsndfile), time first:
``(N,)`` mono or ``(N, C)`` multi-channel. Bad input raises
:class:`~torchgesture.errors.FormatError` naming the file and libsndfile's reason.

>>> import tempfile, os, torch
>>> p = os.path.join(tempfile.mkdtemp(), "tone.wav")
>>> t = torch.arange(16000) / 16000
>>> write_wav(p, 0.5 * torch.sin(2 * torch.pi * 440 * t), 16000)
>>> x, sr = read_audio(p)
>>> x.shape, x.dtype, sr, round(audio_info(p).duration, 3)
(torch.Size([16000]), torch.float32, 16000, 1.0)
"""
from __future__ import annotations

import dataclasses
import os
import re
import warnings
from pathlib import Path

import numpy as np
import torch

from ..errors import FormatError
from ._atomic import atomic_path

__all__ = ["AudioInfo", "read_audio", "write_wav", "audio_info", "WAV_SUBTYPES"]

#: WAV sample formats :func:`write_wav` accepts (libsndfile subtype names).
WAV_SUBTYPES = ("PCM_16", "PCM_24", "PCM_32", "FLOAT", "DOUBLE")
_NUMPY_DTYPES = {torch.float32: "float32", torch.float64: "float64"}


@dataclasses.dataclass(frozen=True)
class AudioInfo:
    """What an audio file's header says.

    Attributes:
        sample_rate: samples per second.
        channels: channel count.
        frames: samples per channel.
        format: container, e.g. ``"WAV"``, ``"FLAC"``.
        subtype: sample format, e.g. ``"PCM_16"``, ``"FLOAT"``.
    """

    sample_rate: int
    channels: int
    frames: int
    format: str
    subtype: str

    @property
    def duration(self) -> float:
        """Length in seconds."""
        return self.frames / self.sample_rate


def _check_file(path: Path) -> None:
    if not path.is_file():
        raise FormatError(path, "no such file")
    if path.stat().st_size == 0:
        raise FormatError(path, "empty file (0 bytes)")


def _warn_if_truncated(path: Path, log: str) -> None:
    """Warn when libsndfile's log says the data chunk is shorter than its header promises."""
    match = re.search(r"^data\s*:\s*(\d+) \(should be (\d+)\)", log, flags=re.MULTILINE)
    if match and int(match.group(1)) > int(match.group(2)):
        warnings.warn(f"{path}: truncated file: the header promises {match.group(1)} bytes of audio but "
                      f"{match.group(2)} are there; using what is there", stacklevel=3)


def _reason(error: Exception) -> str:
    """libsndfile's own words, without soundfile's "Error opening 'path':" prefix."""
    text = str(error)
    return text.split(": ", 1)[1] if text.startswith("Error opening") and ": " in text else text


def audio_info(path: str | os.PathLike) -> AudioInfo:
    """Read an audio file's header (rate, channels, length) without reading the samples.

    Warns (``UserWarning``) when the file is shorter than its header says (a truncated copy);
    ``frames`` is then what the file really holds.

    Raises:
        FormatError: a missing, empty or unreadable file.
    """
    import soundfile

    path = Path(path)
    _check_file(path)
    try:
        info = soundfile.info(str(path))
    except (soundfile.SoundFileError, RuntimeError) as e:
        raise FormatError(path, f"cannot read audio: {_reason(e)}") from None
    _warn_if_truncated(path, info.extra_info)
    return AudioInfo(int(info.samplerate), int(info.channels), int(info.frames), info.format, info.subtype)


def read_audio(path: str | os.PathLike, mono: bool = True, dtype: torch.dtype = torch.float32,
               offset: float = 0.0, duration: float | None = None) -> tuple[torch.Tensor, int]:
    """Read an audio file (WAV, FLAC, OGG, AIFF, ... anything libsndfile reads).

    Args:
        path: the file.
        mono: average the channels into one (``(N,)``); otherwise return ``(N, C)``.
        dtype: ``torch.float32`` or ``torch.float64``.
        offset: where to start, in seconds.
        duration: how many seconds to read (default: to the end).

    Returns:
        ``(samples, sample_rate)``: samples ``(N,)`` (mono) or ``(N, C)``, in ``[-1, 1]``.

    Warns (``UserWarning``) when the file is shorter than its header says, and reads what is there.

    Raises:
        FormatError: a missing, empty, corrupt or sample-less file (libsndfile's reason is
            quoted), or an ``offset`` past the end.
        ValueError: an unsupported ``dtype`` or a negative ``offset``/``duration``.
    """
    import soundfile

    if dtype not in _NUMPY_DTYPES:
        raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    if offset < 0 or (duration is not None and duration < 0):
        raise ValueError(f"offset and duration must be >= 0, got {offset}, {duration}")
    path = Path(path)
    _check_file(path)
    try:
        with soundfile.SoundFile(str(path)) as f:
            rate, frames = f.samplerate, f.frames
            _warn_if_truncated(path, f.extra_info)
            start = int(round(offset * rate))
            if frames and start >= frames:
                raise FormatError(path, f"offset {offset} s is past the end ({frames / rate:.3f} s)")
            count = -1 if duration is None else int(round(duration * rate))
            f.seek(start)
            data = f.read(frames=count, dtype=_NUMPY_DTYPES[dtype], always_2d=True)
    except (soundfile.SoundFileError, RuntimeError) as e:
        raise FormatError(path, f"cannot read audio: {_reason(e)}") from None
    if frames == 0:
        raise FormatError(path, "the file holds no audio samples")
    samples = torch.from_numpy(np.ascontiguousarray(data))
    if mono:
        samples = samples.mean(dim=1) if samples.shape[1] > 1 else samples[:, 0].contiguous()
    return samples, int(rate)


def write_wav(path: str | os.PathLike, samples, sample_rate: int, subtype: str = "PCM_16") -> None:
    """Write samples as a WAV file, atomically.

    Args:
        path: the ``.wav`` file.
        samples: ``(N,)`` or ``(N, C)`` floats in ``[-1, 1]`` (tensor or array). Integer PCM
            subtypes clip values outside that range (libsndfile would wrap them around).
        sample_rate: samples per second.
        subtype: one of :data:`WAV_SUBTYPES`; ``"PCM_16"`` (the default) is what most tools
            expect, ``"FLOAT"`` keeps float32 samples exactly.

    Raises:
        ValueError: a bad shape, non-finite samples, a non-positive rate, an unknown subtype or
            a suffix other than ``.wav``.
    """
    import soundfile

    path = Path(path)
    if path.suffix.lower() != ".wav":
        raise ValueError(f"{path}: write_wav writes WAV files; use a .wav suffix")
    if subtype not in WAV_SUBTYPES:
        raise ValueError(f"subtype must be one of {', '.join(WAV_SUBTYPES)}, got {subtype!r}")
    if int(sample_rate) != sample_rate or sample_rate <= 0:
        raise ValueError(f"sample_rate must be a positive integer, got {sample_rate}")
    if isinstance(samples, torch.Tensor):
        samples = samples.detach().cpu().numpy()
    data = np.asarray(samples, dtype=np.float64 if subtype == "DOUBLE" else np.float32)
    if data.ndim not in (1, 2) or data.shape[0] == 0 or (data.ndim == 2 and data.shape[1] == 0):
        raise ValueError(f"samples must be (N,) or (N, C) with N, C > 0, got shape {data.shape}")
    if not np.isfinite(data).all():
        raise ValueError("samples must be finite (found NaN or inf)")
    if subtype.startswith("PCM"):
        data = np.clip(data, -1.0, 1.0)
    with atomic_path(path) as tmp:
        soundfile.write(str(tmp), data, int(sample_rate), subtype=subtype, format="WAV")
