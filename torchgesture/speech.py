"""Prosody features for speech-driven animation: F0, energy, their derivatives, and voice activity.

The paper (Section 6) drives the DBN with the fundamental frequency and the energy of speech and
their first and second derivatives, computed in 16.67 ms windows, with F0 interpolated across
unvoiced frames, and resampled to the motion frame rate. This module computes exactly that:

1. **F0** by WORLD's DIO + StoneMask (``pyworld``) with a frame period of 1000/60 ms; **energy**
   as the log mean square (dB) of a 16.67 ms window centred on each F0 frame.
2. **Voice activity** (``speaking``): frames that are voiced *and* louder than a threshold placed
   35 % of the way from the session's noise floor (10th percentile of energy) to its speech level
   (90th percentile); gaps shorter than ``hangover`` are bridged, runs shorter than
   ``min_speech`` dropped, and the runs padded by ``pad`` on both sides (unvoiced onsets and
   codas). When word alignments are given, ``speaking`` is instead "inside a non-empty word".
3. **Normalisation per session** (per call): F0 in semitones relative to the session's median
   voiced F0, then z-scored over the voiced frames; log energy z-scored over the voiced frames.
   Voiced frames are the population both are measured on, so a long silence does not shift them.
4. F0 is **interpolated** (linearly in semitones) across unvoiced frames and held flat before the
   first and after the last voiced frame, so the contour has no discontinuities.
5. Both contours are **resampled** to the motion frame rate (linear interpolation at ``t = i/fps``,
   held flat past the end of the audio), then the **derivatives** are taken there by central
   differences (:func:`torch.gradient`), in units per second.

The 6 feature columns are :data:`PROSODY_CHANNELS`.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .errors import FormatError
from .io.spans import Span

__all__ = ["PROSODY_CHANNELS", "Prosody", "ProsodyFeatures", "prosody_features", "prosody_from_file"]

#: Columns of :attr:`Prosody.features`.
PROSODY_CHANNELS = ("f0", "energy", "d_f0", "d_energy", "dd_f0", "dd_energy")
#: Analysis frame period (ms) and window length: 16.67 ms, as in the paper.
FRAME_PERIOD_MS = 1000.0 / 60.0
#: Word labels that mean "no speech" in forced alignments (compared lower-cased, stripped).
SILENCE_LABELS = frozenset({"", "sil", "sp", "<sil>", "<eps>", "#", "silence", "pau"})


@dataclasses.dataclass
class Prosody:
    """Prosody of one recording at the motion frame rate.

    Attributes:
        features: ``(T, 6)`` float32 ``[f0, energy, Δf0, Δenergy, ΔΔf0, ΔΔenergy]`` (z-scores, and
            z-scores per second for the derivatives).
        speaking: ``(T,)`` bool voice activity (or word alignment) per frame.
        f0_hz: ``(T,)`` float32 raw F0 of the nearest analysis frame, 0 where unvoiced.
        voiced: ``(T,)`` bool voicing of the nearest analysis frame.
        fps: the frame rate.
    """

    features: torch.Tensor
    speaking: torch.Tensor
    f0_hz: torch.Tensor
    voiced: torch.Tensor
    fps: float

    @property
    def n_frames(self) -> int:
        return self.features.shape[0]


def _pyworld():
    """Import pyworld; its ``__init__`` needs ``pkg_resources``, gone from recent setuptools, so
    fall back to loading the compiled extension directly (it has the same functions)."""
    try:
        import pyworld

        return pyworld
    except ModuleNotFoundError as err:
        if err.name != "pkg_resources":
            raise
    spec = importlib.util.find_spec("pyworld")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("pyworld is not installed (pip install pyworld)")
    for path in Path(next(iter(spec.submodule_search_locations))).glob("pyworld*.so"):
        ext = importlib.util.spec_from_file_location("pyworld.pyworld", path)
        module = importlib.util.module_from_spec(ext)
        ext.loader.exec_module(module)
        return module
    raise ModuleNotFoundError("pyworld's compiled extension was not found")


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the runs of True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def _drop_short_runs(mask: np.ndarray, min_len: int) -> np.ndarray:
    out = mask.copy()
    for s, e in zip(*_runs(mask)):
        if e - s < min_len:
            out[s:e] = False
    return out


def _bridge_gaps(mask: np.ndarray, max_gap: int) -> np.ndarray:
    """Fill interior runs of False shorter than ``max_gap``."""
    out = mask.copy()
    for s, e in zip(*_runs(~mask)):
        if s > 0 and e < len(mask) and e - s < max_gap:
            out[s:e] = True
    return out


def _dilate(mask: np.ndarray, k: int) -> np.ndarray:
    if k <= 0 or not mask.any():
        return mask
    cs = np.concatenate([[0], np.cumsum(mask)])
    idx = np.arange(len(mask))
    lo, hi = np.clip(idx - k, 0, len(mask)), np.clip(idx + k + 1, 0, len(mask))
    return (cs[hi] - cs[lo]) > 0


def _zscore(x: np.ndarray, where: np.ndarray) -> np.ndarray:
    ref = x[where] if where.sum() >= 2 else x
    std = ref.std()
    return (x - ref.mean()) / (std if std > 1e-8 else 1.0)


def _words_to_spans(words) -> list:
    """Accept ``[Span]``, ``[(start, end, label)]`` or ``{tier: [...]}`` (the ``words`` tier)."""
    if isinstance(words, Mapping):
        for name in ("words", "word", "Words", "Word"):
            if name in words:
                return list(words[name])
        tiers = [k for k in words if "word" in str(k).lower()]
        if not tiers:
            raise ValueError(f"no word tier (tiers: {', '.join(map(str, words)) or 'none'})")
        return list(words[tiers[0]])
    return list(words)


def _speaking_from_words(words, times: np.ndarray) -> np.ndarray:
    speaking = np.zeros(len(times), dtype=bool)
    for w in _words_to_spans(words):
        start, end, label = (w.start, w.end, w.label) if isinstance(w, Span) else (w[0], w[1], w[2])
        if str(label).strip().lower() not in SILENCE_LABELS:
            speaking |= (times >= start) & (times < end)
    return speaking


def prosody_features(
    samples,
    sample_rate: int,
    fps: float,
    n_frames: int | None = None,
    words: Iterable | Mapping | None = None,
    *,
    f0_floor: float = 60.0,
    f0_ceil: float = 500.0,
    hangover: float = 0.3,
    min_speech: float = 0.1,
    pad: float = 0.1,
    min_voiced: float = 0.05,
) -> Prosody:
    """F0/energy prosody features with derivatives and voice activity at the motion frame rate.

    Args:
        samples: ``(N,)`` or ``(N, C)`` audio (numpy or torch; channels are averaged).
        sample_rate: audio sample rate in Hz.
        fps: motion frame rate of the output.
        n_frames: number of output frames (to align with a motion stream); default
            ``round(duration * fps)``. Frames past the end of the audio hold the last value.
        words: word alignments (``[Span]``, ``[(start, end, label)]`` or ``{tier: [Span]}``); when
            given, ``speaking`` = inside a non-empty word interval.
        f0_floor, f0_ceil: F0 search range of DIO (Hz).
        hangover: pauses shorter than this (s) stay "speaking".
        min_speech: speech runs shorter than this (s) are dropped.
        pad: speech runs are extended by this (s) on both sides.
        min_voiced: voiced runs shorter than this (s) are treated as unvoiced (spurious F0).

    Returns:
        a :class:`Prosody`.

    Raises:
        ValueError: audio shorter than one 16.67 ms window, non-finite samples, bad rates.

    >>> sr = 16000; t = np.arange(sr) / sr
    >>> p = prosody_features(0.3 * np.sin(2 * np.pi * 140 * t), sr, fps=30)
    >>> p.features.shape, p.speaking.shape, round(float(p.f0_hz[p.voiced].median()))
    (torch.Size([30, 6]), torch.Size([30]), 140)
    """
    if not sample_rate > 0 or not fps > 0:
        raise ValueError(f"sample_rate and fps must be positive, got {sample_rate} and {fps}")
    x = samples.detach().cpu().numpy() if isinstance(samples, torch.Tensor) else np.asarray(samples)
    if x.ndim == 2:
        x = x.mean(axis=1)
    if x.ndim != 1:
        raise ValueError(f"audio must be (N,) or (N, channels), got shape {x.shape}")
    x = np.ascontiguousarray(x, dtype=np.float64)
    window = round(sample_rate * FRAME_PERIOD_MS / 1000.0)
    if len(x) < window:
        raise ValueError(f"audio is {len(x)} samples ({len(x) / sample_rate * 1000:.1f} ms) long, shorter than "
                         f"one {FRAME_PERIOD_MS:.2f} ms analysis window ({window} samples)")
    if not np.isfinite(x).all():
        raise ValueError("audio contains NaN or infinite samples")
    if n_frames is not None and n_frames < 1:
        raise ValueError(f"n_frames must be positive, got {n_frames}")

    pw = _pyworld()
    f0, times = pw.dio(x, sample_rate, f0_floor=f0_floor, f0_ceil=f0_ceil, frame_period=FRAME_PERIOD_MS)
    f0 = pw.stonemask(x, f0, times, sample_rate)
    rate = 1000.0 / FRAME_PERIOD_MS
    voiced = _drop_short_runs(f0 > 0, max(1, round(min_voiced * rate)))
    f0 = np.where(voiced, f0, 0.0)

    # energy: mean square over the window centred on each analysis frame, via a cumulative sum
    cs = np.concatenate([[0.0], np.cumsum(x * x)])
    centre = np.round(times * sample_rate).astype(np.int64)
    lo = np.clip(centre - window // 2, 0, len(x))
    hi = np.clip(centre - window // 2 + window, 0, len(x))
    energy_db = 10.0 * np.log10(np.maximum(cs[hi] - cs[lo], 0.0) / np.maximum(hi - lo, 1) + 1e-10)

    # semitones re the median voiced F0, interpolated across unvoiced frames (flat at the ends)
    if voiced.any():
        st = 12.0 * np.log2(np.where(voiced, f0, 1.0) / np.median(f0[voiced]))
        idx = np.flatnonzero(voiced)
        st = np.interp(np.arange(len(f0)), idx, st[idx])
    else:
        st = np.zeros(len(f0))
    f0_z = _zscore(st, voiced)
    energy_z = _zscore(energy_db, voiced)

    if n_frames is None:
        n_frames = max(1, round(len(x) / sample_rate * fps))
    t_out = np.arange(n_frames) / fps
    contours = np.stack([np.interp(t_out, times, f0_z), np.interp(t_out, times, energy_z)], axis=1)
    nearest = np.clip(np.round(t_out * rate).astype(np.int64), 0, len(times) - 1)

    if words is not None:
        speaking = _speaking_from_words(words, t_out)
    else:
        floor, level = np.percentile(energy_db, [10, 90])
        active = voiced & (energy_db > floor + 0.35 * (level - floor))
        active = _bridge_gaps(active, round(hangover * rate))
        active = _drop_short_runs(active, max(1, round(min_speech * rate)))
        active = _dilate(active, round(pad * rate))
        speaking = active[nearest]

    c = torch.from_numpy(contours)
    if n_frames >= 2:
        d = torch.gradient(c, spacing=1.0 / fps, dim=0)[0]
        dd = torch.gradient(d, spacing=1.0 / fps, dim=0)[0]
    else:
        d = dd = torch.zeros_like(c)
    features = torch.cat([c, d, dd], dim=1).float()
    return Prosody(
        features=features,
        speaking=torch.from_numpy(np.ascontiguousarray(speaking)),
        f0_hz=torch.from_numpy(f0[nearest]).float(),
        voiced=torch.from_numpy(voiced[nearest]),
        fps=float(fps),
    )


def prosody_from_file(wav_path: str | os.PathLike, fps: float, n_frames: int | None = None,
                      textgrid: str | os.PathLike | None = None, words=None, **kwargs) -> Prosody:
    """:func:`prosody_features` of an audio file, with the ``words`` tier of a TextGrid if given.

    Args:
        wav_path: any file libsndfile reads (channels are averaged).
        fps, n_frames: as :func:`prosody_features`.
        textgrid: a Praat TextGrid with a tier ``words`` (or the first tier named ``*word*``).
        words: word spans already read (instead of ``textgrid``), as :func:`prosody_features`.
        **kwargs: the voice-activity and F0 options of :func:`prosody_features`.

    Raises:
        FormatError: unreadable audio, audio shorter than one analysis window, bad TextGrid.
    """
    from .io.annotations import read_textgrid
    from .io.audio import read_audio

    wav_path = Path(wav_path)
    samples, sample_rate = read_audio(wav_path, mono=True, dtype=torch.float64)
    if textgrid is not None:
        try:
            words = _words_to_spans(read_textgrid(textgrid))
        except ValueError as err:
            raise FormatError(textgrid, str(err)) from err
    try:
        return prosody_features(samples, sample_rate, fps, n_frames=n_frames, words=words, **kwargs)
    except ValueError as err:
        raise FormatError(wav_path, str(err)) from err


class ProsodyFeatures(nn.Module):
    """Module form of :func:`prosody_features`; ``forward(samples)`` returns a :class:`Prosody`.

    >>> m = ProsodyFeatures(sample_rate=16000, fps=30)
    >>> m(0.1 * torch.randn(8000)).features.shape
    torch.Size([15, 6])
    """

    def __init__(self, sample_rate: int, fps: float, **kwargs):
        super().__init__()
        self.sample_rate, self.fps, self.kwargs = sample_rate, fps, kwargs

    def forward(self, samples, n_frames: int | None = None, words=None) -> Prosody:
        return prosody_features(samples, self.sample_rate, self.fps, n_frames=n_frames, words=words, **self.kwargs)
