"""A synthetic corpus with ground truth, in the on-disk formats of real data (``make-corpus``).

Each session is a talking upper body: idle motion (breathing, tremor, slow posture drift, arms
hanging with the elbows a little bent), distractors that a plain motion-energy detector would
take for gestures (beat strokes, single head turns and tilts, arm reaches), and the paper's five
target gestures — ``shake`` and ``nod`` (head), ``so_what``, ``to_fro`` and ``regress`` (both
hands) — blended in with varied amplitude, speed, repetitions and duration. A speech-like voice
(glottal pulses through formant filters, F0 declination and accents, syllable-rate energy,
pauses) is synthesised alongside, and a discourse-function tier labels its phrases. Gestures
fall mostly in speech, nod strokes coincide with pitch accents, beats with accents, the head
pitch follows the smoothed F0, and the discourse labels make some gestures more likely
(:data:`PLANTED_RELATIONS`, scaled by ``relation_strength``; 0 removes the relation).

Everything is drawn from ``numpy.random.SeedSequence([seed, session index])``, so the same seed
gives the same corpus (and the same files, byte for byte). The speech timeline and the discourse
labels are drawn from their own stream: corpora that differ only in ``relation_strength`` share
them, which makes paired comparisons exact. The parameter ranges and the planted table are
documented in ``docs/synthetic-corpus.md``.

>>> s = generate_session(20.0, seed=1)
>>> s.head.shape, s.hands.shape, s.audio.shape, s.fps, s.sample_rate
((600, 3), (600, 12), (320000,), 30.0, 16000)
>>> sorted({g.label for g in s.gestures}) <= sorted(GESTURES)
True
"""
from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from scipy import signal

from ..io.spans import Span

__all__ = [
    "GESTURES", "GESTURE_REGION", "GESTURE_RATES", "GESTURE_PARAMETERS", "DISTRACTOR_PARAMETERS",
    "DISCOURSE_FUNCTIONS", "DISCOURSE_PRIOR", "PLANTED_RELATIONS", "PAUSE_WEIGHT", "SPLITS", "planted_factor",
    "SyntheticConfig", "SyntheticSession", "SyntheticCorpus", "generate_session", "generate_corpus", "make_corpus",
    "read_splits", "CORPUS_FILES",
]

#: The target gestures, as labelled in ``truth.csv`` and ``examples.csv``.
GESTURES = ("shake", "nod", "so_what", "to_fro", "regress")
#: Body region of each gesture.
GESTURE_REGION = {"shake": "head", "nod": "head", "so_what": "hands", "to_fro": "hands", "regress": "hands"}
#: Mean number of instances per minute of session (Poisson); about 70 % fall in speech.
GESTURE_RATES = {"shake": 6.0, "nod": 8.0, "so_what": 2.5, "to_fro": 2.5, "regress": 3.0}
#: Placement weight of a pause relative to speech (gestures and distractors happen mostly while speaking).
PAUSE_WEIGHT = 0.15

#: Parameter ranges of the target gestures (uniform draws; ``cycles`` of shake/nod are integers).
#: Angles in degrees, frequencies in Hz, durations in seconds; the arm offsets are given for the
#: left arm and mirrored on the right (yaw and roll change sign), except where noted.
GESTURE_PARAMETERS = {
    # yaw = A·env·sin(2πft), first direction random, roll = 0.2·yaw; env: raised-cosine ramps of
    # a quarter period; amplitude decays by 20 % over the gesture.
    "shake": {"cycles": (1, 4), "frequency_hz": (1.5, 3.0), "amplitude_deg": (6.0, 18.0), "min_duration_s": 0.5},
    # pitch = A·(1 − cos 2πft)/2 (chin down, back up, repeated), amplitude decays by 25 %.
    "nod": {"cycles": (1, 4), "frequency_hz": (1.5, 3.5), "amplitude_deg": (5.0, 14.0), "min_duration_s": 0.4},
    # outward arc to open palms: rise (30-40 %), hold (15-30 %), return; at scale s the upper arm
    # rotates out (yaw +30·s), flexes forward (pitch −15·s) and abducts (roll +25·s), the forearm
    # flexes (yaw −10·s) and supinates (twist about the bone, i.e. forearm pitch, −supination,
    # ±5 % per arm) so the palms turn up and forward; each arm's arc has its own asymmetry factor.
    "so_what": {"duration_s": (0.9, 1.8), "scale": (0.7, 1.2), "supination_deg": (55.0, 75.0),
                "arm_asymmetry": (0.85, 1.15)},
    # both hands raised in front (upper-arm pitch −20·s, forearm yaw −20·s), then side to side
    # together: both upper arms yaw A·sin(2πft) in the same world direction (not mirrored).
    "to_fro": {"cycles": (1.0, 3.0), "frequency_hz": (0.8, 1.6), "amplitude_deg": (15.0, 30.0),
               "prep_s": (0.25, 0.35), "scale": (0.8, 1.2)},
    # both hands raised in front (upper-arm pitch −20·s, forearm yaw −25·s), then circles rolling
    # toward the body (the hand moves back at the top): upper-arm pitch A·cos φ, forearm yaw
    # A_e·sin φ, the right arm lagging by up to ±0.3 rad.
    "regress": {"cycles": (1.5, 4.0), "frequency_hz": (0.9, 1.8), "amplitude_deg": (8.0, 15.0),
                "elbow_amplitude_deg": (12.0, 22.0), "prep_s": (0.25, 0.35), "scale": (0.8, 1.2)},
}
#: Parameter ranges of the distractors (not in the ground truth; ``SyntheticSession.distractors``).
DISTRACTOR_PARAMETERS = {
    # a hand beat at a pitch accent (probability per accent): one arm, or both, dips and returns
    "beat": {"per_accent": 0.35, "duration_s": (0.25, 0.5), "upperarm_pitch_deg": (3.0, 8.0), "forearm_yaw_deg": (5.0, 12.0)},
    # a small downward head stroke at a pitch accent
    "head_beat": {"per_accent": 0.5, "duration_s": (0.25, 0.4), "pitch_deg": (1.0, 3.0)},
    # one turn (yaw 50 %, roll 25 %, pitch 25 %) held and returned, never oscillating
    "head_turn": {"per_minute": 3.0, "yaw_deg": (8.0, 25.0), "tilt_deg": (4.0, 10.0),
                  "move_s": (0.25, 0.6), "hold_s": (0.3, 2.5)},
    # one arm (70 %) or both move to a new pose, hold, and come back
    "reach": {"per_minute": 2.0, "upperarm_pitch_deg": (20.0, 50.0), "upperarm_roll_deg": (5.0, 25.0),
              "forearm_yaw_deg": (10.0, 40.0), "move_s": (0.35, 0.7), "hold_s": (0.3, 1.5)},
}

#: The discourse functions of the paper (MSP-AVATAR), as labelled in ``discourse.csv``.
DISCOURSE_FUNCTIONS = (
    "negation", "affirmation", "question", "suggestion", "statement", "inform", "uncertainty", "contrast",
    "warn", "order", "large", "small", "i_deictic", "you_deictic", "other_deictic",
)
#: Probability of each discourse function for a phrase (a phrase repeats the previous label with
#: probability 0.3; consecutive phrases with one label form one discourse span).
DISCOURSE_PRIOR = {
    "statement": 0.16, "inform": 0.12, "question": 0.10, "negation": 0.07, "affirmation": 0.07,
    "suggestion": 0.05, "uncertainty": 0.05, "contrast": 0.05, "warn": 0.04, "order": 0.04,
    "large": 0.05, "small": 0.05, "i_deictic": 0.05, "you_deictic": 0.05, "other_deictic": 0.05,
}
#: The planted gesture/discourse relation: ``{gesture: {discourse function: factor}}`` (1 where
#: absent). A gesture's placement weight inside a discourse span is multiplied by
#: ``factor ** relation_strength``; the number of gestures does not depend on it. Modelled on the
#: paper's Figures 5 and 6.
PLANTED_RELATIONS = {
    "shake": {"negation": 4.0, "warn": 2.0, "contrast": 2.0, "large": 2.0, "affirmation": 0.25},
    "nod": {"affirmation": 4.0, "statement": 2.0, "you_deictic": 2.0, "contrast": 1.5, "negation": 0.25},
    "so_what": {"question": 4.0, "uncertainty": 4.0, "large": 2.0},
    "to_fro": {"inform": 4.0, "other_deictic": 4.0},
    "regress": {"small": 4.0, "suggestion": 4.0, "contrast": 2.0, "you_deictic": 2.0},
}
#: Session splits (``splits.csv``): example clips are cut from ``examples`` sessions; ``tune``
#: sessions are the fully annotated ones for threshold cross-validation; ``search`` is the rest.
SPLITS = ("examples", "tune", "search")

_HEAD_GESTURES = tuple(g for g in GESTURES if GESTURE_REGION[g] == "head")
_HAND_GESTURES = tuple(g for g in GESTURES if GESTURE_REGION[g] == "hands")
#: Per-arm sign flips that mirror left-arm (yaw, pitch, roll) × (upper arm, forearm) onto the right.
_MIRROR = np.array([-1.0, 1.0, -1.0, -1.0, 1.0, -1.0])
#: Minimum gap between two gestures of one region (s).
_GAP_S = 0.25
#: Control rate of the prosody contours (Hz).
_CONTROL_RATE = 200.0
#: Head pitch (degrees) per Hz of smoothed F0 above the session's mean; negative: higher F0, chin up.
_F0_TO_PITCH = -0.06
#: Formants (Hz) and bandwidths of five vowels of a male voice.
_VOWELS = (
    ((730, 90), (1090, 110), (2440, 160)),  # a
    ((530, 70), (1840, 100), (2480, 160)),  # e
    ((270, 60), (2290, 100), (3010, 200)),  # i
    ((570, 70), (840, 90), (2410, 160)),    # o
    ((300, 60), (870, 90), (2240, 160)),    # u
)
_SESSION_NAME = "synth_{:03d}"
_SESSION_FILE = re.compile(r"synth_\d{3}\.(bvh|wav|eaf)")
#: Files written at the corpus root (besides the per-session NAME.bvh / .wav / .eaf).
CORPUS_FILES = ("examples.csv", "truth.csv", "discourse.csv", "splits.csv", "README.md")


def planted_factor(gesture: str, label: str | None, strength: float = 1.0) -> float:
    """The placement-weight factor of ``gesture`` inside a discourse span labelled ``label``.

    >>> planted_factor("shake", "negation"), planted_factor("shake", "negation", 0.5), planted_factor("nod", None)
    (4.0, 2.0, 1.0)
    """
    if gesture not in GESTURE_REGION:
        raise ValueError(f"unknown gesture {gesture!r}; expected one of {', '.join(GESTURES)}")
    if label is not None and label not in DISCOURSE_PRIOR:
        raise ValueError(f"unknown discourse function {label!r}; expected one of {', '.join(DISCOURSE_FUNCTIONS)}")
    return float(PLANTED_RELATIONS[gesture].get(label, 1.0) ** strength) if label else 1.0


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Options of the synthetic corpus (see :func:`generate_corpus`).

    Raises:
        ValueError: a non-positive length or rate, a bad F0 range, a negative relation strength.

    >>> SyntheticConfig(minutes=3, seed=7).n_sessions
    2
    """

    minutes: float = 10.0
    seed: int = 0
    fps: float = 30.0
    session_minutes: float = 1.5
    relation_strength: float = 1.0
    sample_rate: int = 16000
    f0_range: tuple[float, float] = (90.0, 160.0)
    examples_per_gesture: int = 8

    def __post_init__(self) -> None:
        for name in ("minutes", "fps", "session_minutes"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not (math.isfinite(self.relation_strength) and self.relation_strength >= 0):
            raise ValueError(f"relation_strength must be >= 0, got {self.relation_strength!r}")
        if not isinstance(self.sample_rate, (int, np.integer)) or self.sample_rate < 8000:
            raise ValueError(f"sample_rate must be an integer >= 8000 Hz, got {self.sample_rate!r}")
        lo, hi = (float(f) for f in self.f0_range)
        if not 50.0 <= lo < hi <= 500.0:
            raise ValueError(f"f0_range must satisfy 50 <= low < high <= 500 Hz, got {self.f0_range!r}")
        object.__setattr__(self, "f0_range", (lo, hi))
        if not isinstance(self.examples_per_gesture, (int, np.integer)) or self.examples_per_gesture < 1:
            raise ValueError(f"examples_per_gesture must be a positive integer, got {self.examples_per_gesture!r}")
        if self.minutes * 60.0 / self.n_sessions < 15.0:
            raise ValueError(f"sessions would be shorter than 15 s ({self.minutes} minutes in {self.n_sessions} "
                             "session(s)); use more --minutes")

    @property
    def n_sessions(self) -> int:
        return max(1, round(self.minutes / self.session_minutes))


@dataclasses.dataclass
class SyntheticSession:
    """One synthesised session: motion, audio and every ground-truth tier.

    Attributes:
        name, split: the session name and its split (one of :data:`SPLITS`).
        fps, sample_rate: motion frame rate and audio sample rate.
        head: ``(T, 3)`` float32 head angles (yaw, pitch, roll), degrees.
        hands: ``(T, 12)`` float32 arm angles (see :data:`torchgesture.io.HANDS_CHANNELS`).
        audio: ``(round(T / fps * sample_rate),)`` float32 samples in ``[-1, 1]``.
        f0: ``(T,)`` float32 F0 (Hz) of the voice at each motion frame, 0 outside phrases.
        gestures: the target-gesture spans (``truth``), sorted by start.
        discourse: the discourse-function spans.
        speech: the phrases (label ``speech``); everything else is pause.
        distractors: beats, head beats, head turns and reaches (labels as in
            :data:`DISTRACTOR_PARAMETERS`), not part of the ground truth.
    """

    name: str
    split: str
    fps: float
    sample_rate: int
    head: np.ndarray
    hands: np.ndarray
    audio: np.ndarray
    f0: np.ndarray
    gestures: list[Span]
    discourse: list[Span]
    speech: list[Span]
    distractors: list[Span]

    @property
    def n_frames(self) -> int:
        return self.head.shape[0]

    @property
    def duration(self) -> float:
        return self.n_frames / self.fps

    def tiers(self) -> dict[str, list[Span]]:
        """The per-session tiers as written to ``NAME.eaf`` (head and hand gestures may overlap,
        which one ELAN tier cannot hold, so each region has its tier)."""
        return {
            "gesture_head": [g for g in self.gestures if GESTURE_REGION[g.label] == "head"],
            "gesture_hands": [g for g in self.gestures if GESTURE_REGION[g.label] == "hands"],
            "discourse": list(self.discourse),
            "speech": list(self.speech),
        }

    def to_session(self):
        """The session as a :class:`torchgesture.io.Session` (tiers of :meth:`tiers` plus ``truth``).

        >>> generate_session(15.0, seed=2).to_session().regions["hands"].shape
        torch.Size([450, 12])
        """
        import torch

        from ..io.session import Session

        tiers = self.tiers()
        tiers["truth"] = list(self.gestures)
        return Session(self.name, self.fps, {"head": torch.from_numpy(self.head.copy()),
                                             "hands": torch.from_numpy(self.hands.copy())}, tiers=tiers)


@dataclasses.dataclass
class SyntheticCorpus:
    """A generated corpus in memory; :meth:`write` puts it on disk.

    Attributes:
        config: the options it was generated with.
        sessions: the sessions, in name order.
        examples: the example clips (spans of ``truth`` from ``examples`` sessions).
    """

    config: SyntheticConfig
    sessions: list[SyntheticSession]
    examples: list[Span]

    @property
    def truth(self) -> list[Span]:
        """Every gesture span of every session."""
        return [g for s in self.sessions for g in s.gestures]

    @property
    def discourse(self) -> list[Span]:
        return [d for s in self.sessions for d in s.discourse]

    @property
    def splits(self) -> dict[str, str]:
        """``{session: split}``."""
        return {s.name: s.split for s in self.sessions}

    def write(self, out_dir: str | os.PathLike, overwrite: bool = False, progress: bool = False) -> Path:
        """Write the corpus files into ``out_dir`` (created if needed); see :func:`make_corpus`."""
        return _write_corpus(self, Path(out_dir), overwrite, progress)


# ----------------------------------------------------------------------------- small signal helpers

def _smoothstep(x: np.ndarray) -> np.ndarray:
    """Raised cosine from 0 (x <= 0) to 1 (x >= 1)."""
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, 1.0))


def _minjerk(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x ** 3 * (10.0 - 15.0 * x + 6.0 * x * x)


def _ramps(t: np.ndarray, duration: float, ramp: float) -> np.ndarray:
    """1 inside ``[ramp, duration − ramp]``, raised-cosine ramps down to 0 at both ends."""
    return _smoothstep(np.minimum(t, duration - t) / max(ramp, 1e-6))


def _rise_hold_fall(t: np.ndarray, rise: float, hold: float, fall: float) -> np.ndarray:
    """Minimum-jerk move to 1, hold, minimum-jerk move back to 0."""
    return _minjerk(t / rise) * (1.0 - _minjerk((t - rise - hold) / fall))


def _lowpass_noise(rng: np.random.Generator, n: int, rate: float, cutoff: float, channels: int = 1) -> np.ndarray:
    """``(n, channels)`` Gaussian noise low-passed at ``cutoff`` Hz, each channel of unit std."""
    cutoff = min(cutoff, 0.45 * rate)
    burn = math.ceil(2.0 * rate / cutoff)
    sos = signal.butter(2, cutoff, fs=rate, output="sos")
    x = signal.sosfilt(sos, rng.standard_normal((n + burn, channels)), axis=0)[burn:]
    return x / np.maximum(x.std(axis=0), 1e-12)


def _arms(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """``(L, 12)`` hands offsets from ``(L, 6)`` left-arm and ``(L, 6)`` right-arm offsets, both
    in the left arm's convention (the right is mirrored)."""
    return np.concatenate([left, right * _MIRROR], axis=1)


def _arm(t: np.ndarray, upper=(0.0, 0.0, 0.0), fore=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``(L, 6)`` arm offsets from per-angle arrays (or scalars) broadcast over ``t``."""
    return np.stack([np.broadcast_to(np.asarray(v, dtype=np.float64), t.shape) for v in (*upper, *fore)], axis=1)


def _frames(duration: float, fps: float) -> np.ndarray:
    """Frame times of an event, first and last frame exactly at 0 and ``duration`` (where the
    offsets vanish, so the event blends in without a step)."""
    return np.linspace(0.0, duration, max(3, round(duration * fps) + 1))


# ----------------------------------------------------------------------------- events

@dataclasses.dataclass
class _Event:
    """A motion event: offsets added onto one region from frame ``start``."""

    label: str
    region: str
    offsets: np.ndarray  # (L, 3) or (L, 12)
    strokes: tuple[float, ...] = ()  # seconds from the event start where a stroke peaks
    start: int = 0

    @property
    def length(self) -> int:
        return self.offsets.shape[0]


def _u(rng: np.random.Generator, bounds) -> float:
    return float(rng.uniform(*bounds))


def _shake(rng: np.random.Generator, fps: float) -> _Event:
    p = GESTURE_PARAMETERS["shake"]
    cycles = int(rng.integers(p["cycles"][0], p["cycles"][1] + 1))
    f = min(_u(rng, p["frequency_hz"]), cycles / p["min_duration_s"])
    duration = cycles / f
    t = _frames(duration, fps)
    amp = _u(rng, p["amplitude_deg"]) * rng.choice([-1.0, 1.0]) * (1.0 - 0.2 * t / duration)
    yaw = amp * _ramps(t, duration, 0.25 / f) * np.sin(2 * np.pi * f * t)
    head = np.stack([yaw, 0.1 * np.abs(yaw), 0.2 * yaw], axis=1)
    return _Event("shake", "head", head)


def _nod(rng: np.random.Generator, fps: float) -> _Event:
    p = GESTURE_PARAMETERS["nod"]
    cycles = int(rng.integers(p["cycles"][0], p["cycles"][1] + 1))
    f = min(_u(rng, p["frequency_hz"]), cycles / p["min_duration_s"])
    duration = cycles / f
    t = _frames(duration, fps)
    pitch = _u(rng, p["amplitude_deg"]) * (1.0 - 0.25 * t / duration) * 0.5 * (1.0 - np.cos(2 * np.pi * f * t))
    head = np.stack([np.zeros_like(t), pitch, np.zeros_like(t)], axis=1)
    return _Event("nod", "head", head, tuple((k + 0.5) / f for k in range(cycles)))


def _so_what(rng: np.random.Generator, fps: float) -> _Event:
    p = GESTURE_PARAMETERS["so_what"]
    duration = _u(rng, p["duration_s"])
    rise, hold = duration * rng.uniform(0.3, 0.4), duration * rng.uniform(0.15, 0.3)
    t = _frames(duration, fps)
    shape = _rise_hold_fall(t, rise, hold, duration - rise - hold)
    scale, twist = _u(rng, p["scale"]), _u(rng, p["supination_deg"])
    arms = []
    for _ in range(2):
        a = scale * _u(rng, p["arm_asymmetry"]) * shape
        supination = twist * rng.uniform(0.95, 1.05) * shape
        arms.append(_arm(t, (30 * a, -15 * a, 25 * a), (-10 * a, -supination, 0.0)))
    return _Event("so_what", "hands", _arms(*arms))


def _to_fro(rng: np.random.Generator, fps: float) -> _Event:
    p = GESTURE_PARAMETERS["to_fro"]
    f, cycles, prep = _u(rng, p["frequency_hz"]), _u(rng, p["cycles"]), _u(rng, p["prep_s"])
    duration = cycles / f + 2 * prep
    t = _frames(duration, fps)
    lift = _u(rng, p["scale"]) * _rise_hold_fall(t, prep, cycles / f, prep)
    sway = _u(rng, p["amplitude_deg"]) * rng.choice([-1.0, 1.0]) * _ramps(t, duration, prep + 0.25 / f) \
        * np.sin(2 * np.pi * f * (t - prep))
    # the same world direction for both hands: the mirror flips the right yaw, so pre-flip it
    left = _arm(t, (sway, -20 * lift, 0.0), (-20 * lift, 0.0, 0.0))
    right = _arm(t, (-sway, -20 * lift, 0.0), (-20 * lift, 0.0, 0.0))
    return _Event("to_fro", "hands", _arms(left, right))


def _regress(rng: np.random.Generator, fps: float) -> _Event:
    p = GESTURE_PARAMETERS["regress"]
    f, cycles, prep = _u(rng, p["frequency_hz"]), _u(rng, p["cycles"]), _u(rng, p["prep_s"])
    duration = cycles / f + 2 * prep
    t = _frames(duration, fps)
    lift = _u(rng, p["scale"]) * _rise_hold_fall(t, prep, cycles / f, prep)
    circle = _ramps(t, duration, prep + 0.25 / f)
    a_p, a_e = _u(rng, p["amplitude_deg"]), _u(rng, p["elbow_amplitude_deg"])
    phase = 2 * np.pi * f * (t - prep) + rng.uniform(0, 2 * np.pi)
    # pitch ∝ cos φ with forearm yaw ∝ sin φ: the hand goes back at the top of the circle (toward the body)
    arms = [_arm(t, (0.0, -20 * lift + a_p * circle * np.cos(phase + lag), 0.0),
                 (-25 * lift + a_e * circle * np.sin(phase + lag), 0.0, 0.0))
            for lag in (0.0, rng.uniform(-0.3, 0.3))]
    return _Event("regress", "hands", _arms(*arms))


_GESTURE_MAKERS = {"shake": _shake, "nod": _nod, "so_what": _so_what, "to_fro": _to_fro, "regress": _regress}


def _beat(rng: np.random.Generator, fps: float) -> _Event:
    p = DISTRACTOR_PARAMETERS["beat"]
    duration = _u(rng, p["duration_s"])
    t = _frames(duration, fps)
    bump = np.sin(np.pi * t / duration) ** 2
    which = rng.choice(3, p=[0.4, 0.4, 0.2])  # left, right, both
    arms = [_arm(t, (0.0, -_u(rng, p["upperarm_pitch_deg"]) * bump, 0.0), (-_u(rng, p["forearm_yaw_deg"]) * bump, 0.0, 0.0))
            if which in (side, 2) else np.zeros((t.size, 6)) for side in (0, 1)]
    return _Event("beat", "hands", _arms(*arms), (duration / 2,))


def _head_beat(rng: np.random.Generator, fps: float) -> _Event:
    p = DISTRACTOR_PARAMETERS["head_beat"]
    duration = _u(rng, p["duration_s"])
    t = _frames(duration, fps)
    pitch = _u(rng, p["pitch_deg"]) * np.sin(np.pi * t / duration) ** 2
    return _Event("head_beat", "head", np.stack([np.zeros_like(t), pitch, np.zeros_like(t)], axis=1), (duration / 2,))


def _head_turn(rng: np.random.Generator, fps: float) -> _Event:
    p = DISTRACTOR_PARAMETERS["head_turn"]
    rise, hold, fall = _u(rng, p["move_s"]), _u(rng, p["hold_s"]), _u(rng, p["move_s"])
    t = _frames(rise + hold + fall, fps)
    target = rng.uniform(-3.0, 3.0, 3)
    axis = rng.choice(3, p=[0.5, 0.25, 0.25])
    target[axis] = rng.choice([-1.0, 1.0]) * _u(rng, p["yaw_deg"] if axis == 0 else p["tilt_deg"])
    return _Event("head_turn", "head", _rise_hold_fall(t, rise, hold, fall)[:, None] * target)


def _reach(rng: np.random.Generator, fps: float) -> _Event:
    p = DISTRACTOR_PARAMETERS["reach"]
    rise, hold, fall = _u(rng, p["move_s"]), _u(rng, p["hold_s"]), _u(rng, p["move_s"])
    t = _frames(rise + hold + fall, fps)
    shape = _rise_hold_fall(t, rise, hold, fall)[:, None]
    which = rng.choice(3, p=[0.35, 0.35, 0.3])
    arms = []
    for side in (0, 1):
        target = np.array([rng.uniform(-20, 20), -_u(rng, p["upperarm_pitch_deg"]), _u(rng, p["upperarm_roll_deg"]),
                           -_u(rng, p["forearm_yaw_deg"]), rng.uniform(-30, 30), rng.uniform(-5, 5)])
        arms.append(shape * target if which in (side, 2) else np.zeros((t.size, 6)))
    return _Event("reach", "hands", _arms(*arms))


def _place(occupied: np.ndarray, weight: np.ndarray, length: int, margin: int, rng: np.random.Generator) -> int | None:
    """A start frame where ``[start − margin, start + length + margin)`` is free, drawn with
    probability ∝ the mean of ``weight`` over the event; ``None`` when nothing fits."""
    T = occupied.size
    if length > T:
        return None
    busy = np.concatenate([[0], np.cumsum(occupied)])
    starts = np.arange(T - length + 1)
    lo, hi = np.maximum(starts - margin, 0), np.minimum(starts + length + margin, T)
    free = busy[hi] - busy[lo] == 0
    cw = np.concatenate([[0.0], np.cumsum(weight)])
    p = np.where(free, (cw[starts + length] - cw[starts]) / length, 0.0)
    total = p.sum()
    if total <= 0:
        return None
    return int(rng.choice(starts.size, p=p / total))


def _fits(occupied: np.ndarray, start: int, length: int, margin: int) -> bool:
    return start >= 0 and start + length <= occupied.size and not occupied[max(start - margin, 0):start + length + margin].any()


# ----------------------------------------------------------------------------- speech timeline

@dataclasses.dataclass
class _Timeline:
    phrases: np.ndarray           # (P, 2) start, end seconds
    labels: list[str]             # (P,) discourse function of each phrase
    discourse: list[tuple[float, float, str]]
    syllables: np.ndarray         # (S, 2)
    syllable_vowel: np.ndarray    # (S,)
    syllable_amp: np.ndarray      # (S,)
    syllable_fricative: np.ndarray  # (S,) onset noise duration, 0 = none
    accents: list[tuple[float, float]]  # (time, strength): the phrase accents


def _timeline(duration: float, rng: np.random.Generator) -> _Timeline:
    names = list(DISCOURSE_PRIOR)
    prior = np.array([DISCOURSE_PRIOR[n] for n in names])
    phrases, labels = [], []
    t = rng.uniform(0.3, 1.0)
    while True:
        d = rng.uniform(1.2, 4.5)
        if t + d > duration - 0.3:
            d = duration - 0.3 - t
            if d < 0.8:
                break
        phrases.append((t, t + d))
        labels.append(labels[-1] if labels and rng.random() < 0.3 else names[rng.choice(len(names), p=prior)])
        t += d + (rng.uniform(1.5, 4.0) if rng.random() < 0.15 else rng.uniform(0.25, 1.0))
    discourse: list[tuple[float, float, str]] = []
    for (s, e), label in zip(phrases, labels):
        if discourse and discourse[-1][2] == label:
            discourse[-1] = (discourse[-1][0], e, label)
        else:
            discourse.append((s, e, label))
    syllables, owner = [], []
    for i, (s, e) in enumerate(phrases):
        bounds = s + np.concatenate([[0.0], np.cumsum(rng.uniform(0.16, 0.30, int((e - s) / 0.16) + 2))])
        bounds = bounds[bounds < e - 0.1]
        bounds = np.append(bounds, e)  # the last syllable is lengthened to the phrase end
        syllables.extend(itertools.pairwise(bounds))
        owner.extend([i] * (bounds.size - 1))
    syllables = np.array(syllables).reshape(-1, 2)
    owner = np.array(owner, dtype=np.int64)
    accents = []
    for i, (s, e) in enumerate(phrases):
        mine = np.flatnonzero(owner == i)
        k = int(np.clip(rng.poisson(0.45 * (e - s)), 1, mine.size))
        for j in np.sort(rng.choice(mine, k, replace=False)):
            accents.append((float(syllables[j].mean()), float(rng.uniform(0.2, 0.4))))
    S = len(syllables)
    fricative = np.where(rng.random(S) < 0.45, rng.uniform(0.04, 0.09, S), 0.0)
    fricative = np.minimum(fricative, 0.4 * (syllables[:, 1] - syllables[:, 0]))
    return _Timeline(np.array(phrases).reshape(-1, 2), labels, discourse, syllables,
                     rng.integers(0, len(_VOWELS), S), rng.uniform(0.55, 0.9, S), fricative, accents)


# ----------------------------------------------------------------------------- prosody and audio

@dataclasses.dataclass
class _Prosody:
    f0: np.ndarray       # (Nc,) Hz at the control rate (the phrase contour; mean-filled outside)
    voiced: np.ndarray   # (Nc,) voiced amplitude envelope
    noise: np.ndarray    # (Nc,) fricative noise envelope
    vowels: np.ndarray   # (Nc, V) vowel mixing weights
    in_phrase: np.ndarray  # (Nc,) bool


def _prosody(tl: _Timeline, accents: list[tuple[float, float]], duration: float, f0_range: tuple[float, float],
             rng: np.random.Generator) -> _Prosody:
    n = math.ceil(duration * _CONTROL_RATE) + 2
    tc = np.arange(n) / _CONTROL_RATE
    x = np.zeros(n)
    voiced, noise = np.zeros(n), np.zeros(n)
    vowels = np.zeros((n, len(_VOWELS)))
    in_phrase = np.zeros(n, dtype=bool)
    amp = tl.syllable_amp.copy()
    for ta, strength in accents:  # the accented syllable is louder
        hit = np.flatnonzero((tl.syllables[:, 0] <= ta) & (ta < tl.syllables[:, 1]))
        amp[hit] *= 1.0 + 1.5 * strength
    for (s, e), label in zip(tl.phrases, tl.labels):
        i0, i1 = np.searchsorted(tc, [s, e])
        tau, d = tc[i0:i1] - s, e - s
        s0, s1 = rng.uniform(0.35, 0.55), rng.uniform(0.08, 0.22)
        xp = s0 + (s1 - s0) * tau / d  # declination
        if label == "question" or (label == "uncertainty" and rng.random() < 0.5):
            r = rng.uniform(0.35, 0.5)
            xp = xp + rng.uniform(0.4, 0.6) * _smoothstep((tau - (d - r)) / r)
        x[i0:i1] = xp
        in_phrase[i0:i1] = True
        edge = np.clip(np.minimum(tau, d - tau) / 0.02, 0.0, 1.0)
        voiced[i0:i1] = edge * (1.0 - 0.25 * tau / d)
    for ta, strength in accents:
        sigma = rng.uniform(0.08, 0.12)
        i0, i1 = np.searchsorted(tc, [ta - 4 * sigma, ta + 4 * sigma])
        x[i0:i1] += strength * np.exp(-0.5 * ((tc[i0:i1] - ta) / sigma) ** 2)
    x += 0.02 * _lowpass_noise(rng, n, _CONTROL_RATE, 3.0)[:, 0]
    f0 = f0_range[0] + (f0_range[1] - f0_range[0]) * (0.04 + 0.92 * np.clip(x, 0.0, 1.0))
    shape = np.zeros(n)
    for j, (s, e) in enumerate(tl.syllables):
        i0, i1 = np.searchsorted(tc, [s, e])
        u = (tc[i0:i1] - s) / (e - s)
        shape[i0:i1] = amp[j] * (0.12 + 0.88 * np.sin(np.pi * u) ** 0.7)
        vowels[i0:i1, tl.syllable_vowel[j]] = 1.0
        if tl.syllable_fricative[j] > 0:
            k = np.searchsorted(tc, s + tl.syllable_fricative[j])
            noise[i0:k] = 0.25 * amp[j]
            shape[i0:k] = 0.0  # devoiced: the voice stops under the fricative
    voiced *= shape
    noise *= in_phrase
    vowels = signal.lfilter(np.ones(6) / 6, [1.0], vowels, axis=0)  # 30 ms cross-fades
    vowels /= np.maximum(vowels.sum(axis=1, keepdims=True), 1e-9)
    f0 = np.where(in_phrase, f0, f0[in_phrase].mean() if in_phrase.any() else f0_range[0])
    return _Prosody(f0, voiced, noise, vowels, in_phrase)


@functools.lru_cache(maxsize=8)
def _formant_filters(sample_rate: int) -> tuple[np.ndarray, ...]:
    """One cascade of unit-DC-gain resonators per vowel (formants above Nyquist are left out)."""
    out = []
    for formants in _VOWELS:
        sections = []
        for freq, bw in formants:
            if freq >= 0.45 * sample_rate:
                continue
            r, theta = math.exp(-math.pi * bw / sample_rate), 2 * math.pi * freq / sample_rate
            a = [1.0, -2 * r * math.cos(theta), r * r]
            sections.append([sum(a), 0.0, 0.0, *a])
        out.append(np.array(sections))
    return tuple(out)


def _rosenberg(u: np.ndarray, open_phase: float = 0.4, closing: float = 0.16) -> np.ndarray:
    """Rosenberg glottal flow over one period (``u`` = phase in [0, 1))."""
    rising = 0.5 * (1.0 - np.cos(np.pi * u / open_phase))
    falling = np.cos(np.pi * (u - open_phase) / (2 * closing))
    return np.where(u < open_phase, rising, np.where(u < open_phase + closing, falling, 0.0))


def _audio(pr: _Prosody, n_samples: int, sample_rate: int, rng: np.random.Generator) -> np.ndarray:
    """``(n_samples,)`` float32 voice: glottal pulses at the F0 contour through the vowels' formant
    filters, shaped by the syllable envelope, plus fricative hiss, breath and room noise."""
    # linear interpolation from the uniform control grid, the indices computed once for every contour
    pos = np.arange(n_samples) * (_CONTROL_RATE / sample_rate)
    i = np.minimum(pos.astype(np.int64), pr.f0.size - 2)
    frac = pos - i
    frac32 = frac.astype(np.float32)

    def up(y: np.ndarray) -> np.ndarray:
        y = y.astype(np.float32)
        return y[i] + (y[i + 1] - y[i]) * frac32

    f0 = pr.f0[i] + (pr.f0[i + 1] - pr.f0[i]) * frac  # float64: the phase is accumulated over minutes
    u = np.mod(np.cumsum(f0) / sample_rate, 1.0).astype(np.float32)
    source = np.diff(_rosenberg(u), prepend=np.float32(0.0))  # glottal flow derivative (lip radiation)
    voiced = np.zeros(n_samples, dtype=np.float32)
    for v, sos in enumerate(_formant_filters(sample_rate)):
        voiced += up(pr.vowels[:, v]) * signal.sosfilt(sos.astype(np.float32), source)
    envelope = up(pr.voiced)
    voiced *= envelope
    peak = np.abs(voiced).max()
    if peak > 0:
        voiced /= peak
    hiss = signal.sosfilt(signal.butter(4, min(2500.0, 0.4 * sample_rate), "highpass", fs=sample_rate, output="sos"),
                          rng.standard_normal(n_samples, dtype=np.float32))
    out = voiced + 0.3 * up(pr.noise) * hiss + 0.02 * envelope * rng.standard_normal(n_samples, dtype=np.float32)
    peak = np.abs(out).max()
    out *= 0.5 / peak if peak > 0 else 1.0
    out += 3e-5 * rng.standard_normal(n_samples, dtype=np.float32)  # the room: very low noise in the pauses
    return out.astype(np.float32)


# ----------------------------------------------------------------------------- motion

def _idle(T: int, fps: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Rest posture + slow drift + breathing + tremor: ``(T, 3)`` head and ``(T, 12)`` hands."""
    t = np.arange(T) / fps
    head = np.array([rng.uniform(-3, 3), rng.uniform(-2, 4), rng.uniform(-2, 2)]) \
        + np.array([3.0, 2.5, 1.5]) * _lowpass_noise(rng, T, fps, rng.uniform(0.08, 0.15), 3)
    arm_rest = [np.array([rng.uniform(-5, 8), rng.uniform(-12, -4), rng.uniform(-84, -76),
                          rng.uniform(-45, -28), rng.uniform(-5, 5), rng.uniform(-4, 4)]) for _ in range(2)]
    arm_drift = np.array([3.0, 2.5, 2.0, 3.0, 3.0, 1.0])
    arms = [rest + arm_drift * _lowpass_noise(rng, T, fps, rng.uniform(0.05, 0.12), 6) for rest in arm_rest]
    # breathing: the chin and the shoulders rise a little with each breath
    f_breath = rng.uniform(0.2, 0.3)
    breath = np.sin(2 * np.pi * f_breath * t + 0.5 * _lowpass_noise(rng, T, fps, 0.05)[:, 0])
    head[:, 1] += 0.4 * breath
    for a in arms:
        a[:, 2] += 0.6 * breath
        a[:, 1] -= 0.3 * breath
    hands = _arms(*arms)
    tremor_cut = min(8.0, 0.45 * fps)
    head += 0.08 * _lowpass_noise(rng, T, fps, tremor_cut, 3)
    hands += np.tile([0.15, 0.15, 0.15, 0.2, 0.2, 0.2], 2) * _lowpass_noise(rng, T, fps, tremor_cut, 12)
    return head, hands


def _soft_limit(x: np.ndarray, knee: float = 80.0, limit: float = 88.0) -> np.ndarray:
    """Compress ``|x| > knee`` smoothly below ``limit``: pitch is the middle Euler angle, which
    cannot leave ±90° (beyond it the same rotation reads back as other angles)."""
    over = np.abs(x) - knee
    squashed = np.sign(x) * (knee + (limit - knee) * np.tanh(np.maximum(over, 0.0) / (limit - knee)))
    return np.where(over > 0, squashed, x)


def _frame_labels(tl: _Timeline, T: int, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: speaking (bool) and the index of its discourse function (−1 = none)."""
    t = (np.arange(T) + 0.5) / fps
    speech = np.zeros(T, dtype=bool)
    for s, e in tl.phrases:
        speech |= (t >= s) & (t < e)
    label = np.full(T, -1)
    for s, e, name in tl.discourse:
        label[(t >= s) & (t < e)] = DISCOURSE_FUNCTIONS.index(name)
    return speech, label


def _place_gestures(region: str, T: int, fps: float, weight_speech: np.ndarray, label: np.ndarray,
                    strength: float, quotas: Mapping[str, int], rng: np.random.Generator) -> list[_Event]:
    """Target gestures of one region, non-overlapping (gap >= 0.25 s); quota instances first."""
    minutes = T / fps / 60.0
    first, rest = [], []
    for g in (_HEAD_GESTURES if region == "head" else _HAND_GESTURES):
        n = rng.poisson(GESTURE_RATES[g] * minutes)
        q = int(quotas.get(g, 0))
        first += [g] * q
        rest += [g] * max(0, n - q)
    order = list(rng.permutation(first)) + list(rng.permutation(rest))
    occupied = np.zeros(T, dtype=bool)
    margin = round(_GAP_S * fps)
    events = []
    for g in order:
        factors = np.array([planted_factor(g, name, strength) for name in DISCOURSE_FUNCTIONS] + [1.0])
        event = _GESTURE_MAKERS[g](rng, fps)
        start = _place(occupied, weight_speech * factors[label], event.length, margin, rng)
        if start is None:
            continue
        event.start = start
        occupied[start:start + event.length] = True
        events.append(event)
    return events


def _place_distractors(T: int, fps: float, weight: np.ndarray, gestures: list[_Event],
                       accents: list[tuple[float, float]], rng: np.random.Generator) -> list[_Event]:
    """Beats and head beats on accents, head turns and reaches at random, clear of the gestures."""
    busy = {r: np.zeros(T, dtype=bool) for r in ("head", "hands")}
    for e in gestures:
        busy[e.region][e.start:e.start + e.length] = True
    events = []
    near = round(0.1 * fps)
    for ta, _ in accents:
        for kind, maker, region in (("head_beat", _head_beat, "head"), ("beat", _beat, "hands")):
            if rng.random() < DISTRACTOR_PARAMETERS[kind]["per_accent"]:
                e = maker(rng, fps)
                e.start = round((ta - e.strokes[0]) * fps)
                if _fits(busy[region], e.start, e.length, near):
                    events.append(e)
    minutes = T / fps / 60.0
    for kind, maker, region, gap in (("head_turn", _head_turn, "head", 0.15), ("reach", _reach, "hands", 0.2)):
        occupied = busy[region].copy()
        # turns and reaches are placed in speech and pauses alike (weight 1 and 0.5)
        w = 0.5 + 0.5 * (weight > PAUSE_WEIGHT)
        for _ in range(rng.poisson(DISTRACTOR_PARAMETERS[kind]["per_minute"] * minutes)):
            e = maker(rng, fps)
            start = _place(occupied, w, e.length, round(gap * fps), rng)
            if start is not None:
                e.start = start
                occupied[start:start + e.length] = True
                events.append(e)
    return events


def _add(region: np.ndarray, e: _Event) -> None:
    end = min(e.start + e.length, region.shape[0])
    region[e.start:end] += e.offsets[:end - e.start]


def _span(e: _Event, fps: float, session: str) -> Span:
    return Span(e.start / fps, (e.start + e.length) / fps, e.label, session=session)


def generate_session(duration: float = 60.0, seed: int = 0, *, name: str | None = None, index: int = 0,
                     split: str = "search", quotas: Mapping[str, int] | None = None,
                     config: SyntheticConfig | None = None, audio: bool = True) -> SyntheticSession:
    """Synthesise one session.

    Args:
        duration: length in seconds (rounded to whole frames).
        seed, index: the session's random stream is ``SeedSequence([seed, index])``.
        name: session name (default ``synth_{index:03d}``).
        split: its split (one of :data:`SPLITS`).
        quotas: ``{gesture: minimum count}`` on top of the Poisson draw (``examples`` sessions).
        config: frame rate, sample rate, F0 range and relation strength (default
            :class:`SyntheticConfig()`; its ``minutes`` and ``seed`` are not used here).
        audio: synthesise the audio (``False`` leaves ``audio`` empty, for motion-only tests).

    Returns:
        a :class:`SyntheticSession`.

    >>> s = generate_session(30.0, seed=3, audio=False)
    >>> s.n_frames, s.audio.size, all(0 <= g.start < g.end <= s.duration for g in s.gestures)
    (900, 0, True)
    """
    config = config or SyntheticConfig()
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    if not (math.isfinite(duration) and duration >= 5.0):
        raise ValueError(f"duration must be at least 5 seconds, got {duration!r}")
    quotas = dict(quotas or {})
    unknown = sorted(set(quotas) - set(GESTURES))
    if unknown:
        raise ValueError(f"quotas name unknown gesture(s) {', '.join(unknown)}; expected {', '.join(GESTURES)}")
    name = name or _SESSION_NAME.format(index)
    fps = float(config.fps)
    T = round(float(duration) * fps)
    duration = T / fps
    streams = np.random.SeedSequence([int(seed), int(index)]).spawn(5)
    rng_speech, rng_gesture, rng_distractor, rng_idle, rng_audio = (np.random.default_rng(s) for s in streams)

    tl = _timeline(duration, rng_speech)
    speaking, label = _frame_labels(tl, T, fps)
    weight = np.where(speaking, 1.0, PAUSE_WEIGHT)
    gestures = []
    for region in ("head", "hands"):
        gestures += _place_gestures(region, T, fps, weight, label, config.relation_strength, quotas, rng_gesture)
    gestures.sort(key=lambda e: (e.start, e.label))
    # nod strokes carry a pitch accent when they fall in speech
    accents = list(tl.accents)
    for e in gestures:
        if e.label == "nod":
            t_stroke = e.start / fps + e.strokes[0]
            if speaking[min(int(t_stroke * fps), T - 1)]:
                accents.append((t_stroke, float(rng_gesture.uniform(0.2, 0.4))))
    distractors = _place_distractors(T, fps, weight, gestures, tl.accents, rng_distractor)

    pr = _prosody(tl, accents, duration, config.f0_range, rng_audio)
    t_frames = np.arange(T) / fps
    t_ctrl = np.arange(pr.f0.size) / _CONTROL_RATE
    f0_frames = np.interp(t_frames, t_ctrl, pr.f0)
    head, hands = _idle(T, fps, rng_idle)
    # the head follows the smoothed F0 (declination, question rises), not single accents
    window = max(1, round(0.5 * fps))
    smooth = np.convolve(f0_frames - pr.f0[pr.in_phrase].mean(), np.ones(window) / window, mode="same") \
        if pr.in_phrase.any() else np.zeros(T)
    head[:, 1] += _F0_TO_PITCH * smooth
    for e in gestures + distractors:
        _add(head if e.region == "head" else hands, e)
    head[:, 1] = _soft_limit(head[:, 1])
    hands[:, 1::3] = _soft_limit(hands[:, 1::3])
    samples = _audio(pr, round(duration * config.sample_rate), config.sample_rate, rng_audio) if audio \
        else np.zeros(0, dtype=np.float32)
    in_phrase_frames = np.interp(t_frames, t_ctrl, pr.in_phrase.astype(float)) > 0.5
    return SyntheticSession(
        name=name, split=split, fps=fps, sample_rate=int(config.sample_rate),
        head=head.astype(np.float32), hands=hands.astype(np.float32), audio=samples,
        f0=np.where(in_phrase_frames, f0_frames, 0.0).astype(np.float32),
        gestures=[_span(e, fps, name) for e in gestures],
        discourse=[Span(s, e, lab, session=name) for s, e, lab in tl.discourse],
        speech=[Span(float(s), float(e), "speech", session=name) for s, e in tl.phrases],
        distractors=sorted((_span(e, fps, name) for e in distractors), key=lambda s: (s.start, s.label)),
    )


# ----------------------------------------------------------------------------- corpus

def _plan(config: SyntheticConfig) -> tuple[list[float], list[str]]:
    """Session durations (s) and splits: the fewest ``examples`` sessions that hold the example
    quotas at no more than 1.25 times the natural gesture rate, then up to 3 ``tune`` sessions
    (leaving at least one ``search`` session when there are 5 or more), then ``search``."""
    n = config.n_sessions
    rng = np.random.default_rng(np.random.SeedSequence([int(config.seed), 2 ** 31]))
    w = rng.uniform(2 / 3, 4 / 3, n)
    durations = [float(d) for d in config.minutes * 60.0 * w / w.sum()]
    need = max(config.examples_per_gesture / (1.25 * GESTURE_RATES[g]) for g in GESTURES) * 60.0
    n_examples = int(np.searchsorted(np.cumsum(durations), need) + 1)
    n_examples = max(1, min(n_examples, n - 1 if n >= 2 else 1))
    n_tune = int(np.clip(n - n_examples - 1, 1, 3)) if n >= 2 else 0
    splits = ["examples"] * n_examples + ["tune"] * n_tune + ["search"] * (n - n_examples - n_tune)
    return durations, splits


def generate_corpus(minutes: float = 10.0, seed: int = 0, *, audio: bool = True, progress: bool = False,
                    **options) -> SyntheticCorpus:
    """Synthesise a corpus in memory (:func:`make_corpus` also writes it).

    Args:
        minutes: total length; sessions of about ``session_minutes`` (±33 %) share it.
        seed: the random seed.
        audio: synthesise the audio (``False``: motion and tiers only, several times faster; such
            a corpus cannot be written).
        progress: show a progress bar.
        **options: the other fields of :class:`SyntheticConfig` (``fps``, ``session_minutes``,
            ``relation_strength``, ``sample_rate``, ``f0_range``, ``examples_per_gesture``).

    Raises:
        ValueError: bad options, or a corpus too small to hold ``examples_per_gesture`` examples
            of every gesture.

    >>> c = generate_corpus(1.0, seed=0, examples_per_gesture=2)
    >>> [s.split for s in c.sessions], sorted({e.label for e in c.examples}) == sorted(GESTURES)
    (['examples'], True)
    """
    from tqdm import tqdm

    config = SyntheticConfig(minutes=minutes, seed=seed, **options)
    durations, splits = _plan(config)
    ex_seconds = sum(d for d, s in zip(durations, splits) if s == "examples")
    sessions = []
    for i, (duration, split) in enumerate(tqdm(list(zip(durations, splits)), desc="sessions", unit="session",
                                               disable=not progress)):
        quotas = {g: math.ceil(config.examples_per_gesture * duration / ex_seconds) for g in GESTURES} \
            if split == "examples" else None
        sessions.append(generate_session(duration, config.seed, index=i, split=split, quotas=quotas, config=config,
                                         audio=audio))
    rng = np.random.default_rng(np.random.SeedSequence([int(config.seed), 2 ** 31 + 1]))
    examples = []
    for g in GESTURES:
        pool = [s for sess in sessions if sess.split == "examples" for s in sess.gestures if s.label == g]
        if len(pool) < config.examples_per_gesture:
            raise ValueError(f"only {len(pool)} {g!r} gestures fit in the examples sessions, fewer than "
                             f"examples_per_gesture={config.examples_per_gesture}; use more minutes or fewer examples")
        examples += [pool[i] for i in np.sort(rng.choice(len(pool), config.examples_per_gesture, replace=False))]
    examples.sort(key=lambda s: (s.session, s.start, s.label))
    return SyntheticCorpus(config, sessions, examples)


def make_corpus(out_dir: str | os.PathLike, minutes: float = 10.0, seed: int = 0, *, overwrite: bool = False,
                progress: bool = False, **options) -> SyntheticCorpus:
    """Synthesise a corpus and write it to ``out_dir`` (what ``torchgesture make-corpus`` runs).

    Writes ``NAME.bvh`` (head and hands on the default skeleton), ``NAME.wav`` and ``NAME.eaf``
    (tiers ``gesture_head``, ``gesture_hands``, ``discourse``, ``speech``; linking the WAV) per
    session, and ``examples.csv``, ``truth.csv``, ``discourse.csv`` (``session,start,end,label``,
    seconds), ``splits.csv`` (``session,split``) and ``README.md``. The same arguments give
    byte-identical files.

    Args:
        out_dir: the corpus directory (created when missing).
        minutes, seed, progress, **options: as in :func:`generate_corpus`.
        overwrite: allow a non-empty ``out_dir``; the corpus files are replaced and stale
            ``synth_NNN.*`` session files of an earlier corpus removed.

    Raises:
        FormatError: ``out_dir`` is not empty and ``overwrite`` is false.
        ValueError: as :func:`generate_corpus`.

    >>> import tempfile, os
    >>> out = tempfile.mkdtemp()
    >>> c = make_corpus(out, minutes=0.5, seed=0, examples_per_gesture=1)
    >>> sorted(os.listdir(out))[:4]
    ['README.md', 'discourse.csv', 'examples.csv', 'splits.csv']
    """
    out = Path(out_dir)
    _check_out_dir(out, overwrite)
    corpus = generate_corpus(minutes, seed, progress=progress, **options)
    corpus.write(out, overwrite=True, progress=progress)
    return corpus


def _check_out_dir(out: Path, overwrite: bool) -> None:
    from ..errors import FormatError

    if out.exists() and not out.is_dir():
        raise FormatError(out, "exists and is not a directory")
    if not overwrite and out.is_dir() and any(out.iterdir()):
        raise FormatError(out, "directory is not empty; pass overwrite=True (--overwrite) to replace a corpus there")


def _write_text(path: Path, text: str) -> None:
    from ..io._atomic import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8", newline="\n")


def _write_corpus(corpus: SyntheticCorpus, out: Path, overwrite: bool, progress: bool) -> Path:
    import torch
    from tqdm import tqdm

    from ..io.annotations import write_csv, write_eaf
    from ..io.audio import write_wav
    from ..io.bvh import write_bvh

    if any(s.audio.size == 0 for s in corpus.sessions):
        raise ValueError("this corpus was generated with audio=False; generate it with audio to write it")
    _check_out_dir(out, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    keep = {f"{s.name}{ext}" for s in corpus.sessions for ext in (".bvh", ".wav", ".eaf")}
    for stale in out.iterdir():
        if _SESSION_FILE.fullmatch(stale.name) and stale.name not in keep:
            stale.unlink()
    for s in tqdm(corpus.sessions, desc="writing", unit="session", disable=not progress):
        write_bvh(out / f"{s.name}.bvh", {"head": torch.from_numpy(s.head), "hands": torch.from_numpy(s.hands)}, s.fps)
        write_wav(out / f"{s.name}.wav", s.audio, s.sample_rate)
        # a fixed date keeps the corpus byte-reproducible
        write_eaf(out / f"{s.name}.eaf", s.tiers(), media=out / f"{s.name}.wav", date="1970-01-01T00:00:00+00:00")
    write_csv(out / "examples.csv", corpus.examples)
    write_csv(out / "truth.csv", corpus.truth)
    write_csv(out / "discourse.csv", corpus.discourse)
    _write_text(out / "splits.csv", "session,split\n" + "".join(f"{s.name},{s.split}\n" for s in corpus.sessions))
    _write_text(out / "README.md", _readme(corpus))
    return out


def read_splits(path: str | os.PathLike) -> dict[str, str]:
    """Read ``splits.csv`` (``session,split``; splits among :data:`SPLITS`) as ``{session: split}``.

    Raises:
        FormatError: (with the line) a missing column, an unknown split, a repeated session.

    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "splits.csv")
    >>> _ = open(p, "w").write("session,split\\nsynth_000,examples\\nsynth_001,tune\\n")
    >>> read_splits(p)
    {'synth_000': 'examples', 'synth_001': 'tune'}
    """
    import csv

    from ..errors import FormatError

    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except OSError as err:
        raise FormatError(path, f"cannot read splits: {err.strerror or err}") from None
    rows = list(csv.reader(lines))
    header = [h.strip().lower() for h in rows[0]] if rows else []
    if "session" not in header or "split" not in header:
        raise FormatError(path, f"the header must name session,split, got {','.join(rows[0]) if rows else 'nothing'!r}", line=1)
    i_session, i_split = header.index("session"), header.index("split")
    out: dict[str, str] = {}
    for line, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise FormatError(path, f"expected {len(header)} fields like the header, got {len(row)}", line=line)
        session, split = row[i_session].strip(), row[i_split].strip()
        if split not in SPLITS:
            raise FormatError(path, f"unknown split {split!r}; expected one of {', '.join(SPLITS)}", line=line)
        if session in out:
            raise FormatError(path, f"session {session!r} is listed twice", line=line)
        out[session] = split
    return out


def _readme(corpus: SyntheticCorpus) -> str:
    c = corpus.config
    counts = {g: sum(s.label == g for s in corpus.truth) for g in GESTURES}
    by_split = {sp: [s.name for s in corpus.sessions if s.split == sp] for sp in SPLITS}
    options = (f"--minutes {c.minutes:g} --seed {c.seed} --fps {c.fps:g} --session-minutes {c.session_minutes:g} "
               f"--relation-strength {c.relation_strength:g} --sample-rate {c.sample_rate} "
               f"--f0-range {c.f0_range[0]:g} {c.f0_range[1]:g} --examples-per-gesture {c.examples_per_gesture}")
    lines = [
        "# Synthetic gesture corpus",
        "",
        "Generated by torchgesture (`torchgesture.datasets.synthetic`); regenerate with",
        "",
        f"    torchgesture make-corpus OUT_DIR {options}",
        "",
        (f"Seed {c.seed}: {len(corpus.sessions)} sessions, {sum(s.duration for s in corpus.sessions) / 60:.2f} minutes, "
         f"motion at {c.fps:g} fps, audio at {c.sample_rate} Hz, F0 {c.f0_range[0]:g}-{c.f0_range[1]:g} Hz, "
         f"relation strength {c.relation_strength:g}."),
        "",
        "## Files",
        "",
        "- `NAME.bvh`: head and arm rotations on torchgesture's default upper-body skeleton.",
        "- `NAME.wav`: the synthetic voice (mono), as long as the motion.",
        "- `NAME.eaf`: ELAN tiers `gesture_head`, `gesture_hands`, `discourse`, `speech`, linking `NAME.wav`.",
        "- `truth.csv`: every target-gesture span of every session (`session,start,end,label`, seconds).",
        f"- `examples.csv`: {c.examples_per_gesture} example clips per gesture, from the `examples` sessions.",
        "- `discourse.csv`: the discourse-function spans.",
        "- `splits.csv`: `session,split` — `examples` (example clips), `tune` (threshold cross-validation), `search`.",
        "",
        "## Contents",
        "",
        "| gesture | region | instances |",
        "|---|---|---|",
        *(f"| {g} | {GESTURE_REGION[g]} | {counts[g]} |" for g in GESTURES),
        "",
        *(f"- {sp}: {', '.join(names) if names else '(none)'}" for sp, names in by_split.items()),
        "",
        "Distractors (beats, head beats, head turns, arm reaches) are in the motion but not in the truth.",
        "Gesture kinematics, the prosody model and the planted gesture/discourse relation are described",
        "in torchgesture's `docs/synthetic-corpus.md`.",
        "",
    ]
    return "\n".join(lines)
