"""One interface for speech-driven motion generators, and the training data they share.

A generator maps per-frame speech prosody ``(T, 6)`` and a per-frame constraint (the target
gesture, or "none") to head ``(T, 3)`` or hand ``(T, 12)`` angles. :class:`MotionGenerator` is the
protocol every generator satisfies — :class:`~torchgesture.dbn.ConstrainedDBN` (the paper's DBN)
and :class:`~torchgesture.models.GRUGenerator` (a learned reference) — so the CLI, the benchmarks
and the evaluation treat them alike; :func:`load_generator` opens any saved generator.

:func:`training_sequences` turns a corpus and retrieved gestures into the per-session speech,
motion, constraint and speaking-mask sequences both trainers use (``train-dbn`` and
``train-generator``). See ``docs/models.md``.
"""
from __future__ import annotations

import dataclasses
import importlib
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import torch

from .errors import FormatError, TorchGestureError
from .io.checkpoint import load_checkpoint
from .io.spans import Span

__all__ = ["GENERATOR_FORMATS", "MotionGenerator", "TrainingSequences", "frame_constraints", "load_generator",
           "speaking_runs", "training_sequences"]

#: The ``"format"`` field of a saved generator → ``"module:Class"`` whose ``load`` reads it.
GENERATOR_FORMATS = {
    "torchgesture.ConstrainedDBN": "torchgesture.dbn:ConstrainedDBN",
    "torchgesture.GRUGenerator": "torchgesture.models.gru:GRUGenerator",
}


@runtime_checkable
class MotionGenerator(Protocol):
    """What every motion generator provides (``isinstance`` checks that the members exist).

    Attributes:
        region: ``"head"`` or ``"hands"`` (``None`` when unknown); the CLI refuses a mismatch.
        constraint_labels: names of the constraint values (index 0 is ``"none"`` for CLI-trained
            models), or ``None``.
        n_constraints: the number of constraint values ``G``.
        fps: the frame rate the generator was trained at, or ``None``.

    Methods:
        fit(speech, motion, constraint): train on lists of ``(T_i, 6)`` speech, ``(T_i, D)``
            motion and ``(T_i,)`` long constraint tensors; returns self.
        synthesize(speech, constraint, speaking=None, **options): ``(T, D)`` motion for a
            ``(T, 6)`` speech tensor (a list of them for a list); ``constraint`` is a ``(T,)``
            long tensor, an int or a label per sequence; silent frames (``speaking`` False) take
            the average posture.
        save(path): write the generator atomically; ``load(path)`` (a classmethod) reads it back.

    >>> from torchgesture.dbn import ConstrainedDBN
    >>> isinstance(ConstrainedDBN(n_states=2, n_constraints=2), MotionGenerator)
    True
    """

    region: str | None
    constraint_labels: list[str] | None
    n_constraints: int
    fps: float | None

    def fit(self, speech, motion, constraint): ...

    def synthesize(self, speech, constraint, speaking=None, **options): ...

    def save(self, path: str | os.PathLike) -> None: ...

    @classmethod
    def load(cls, path: str | os.PathLike): ...


def load_generator(path: str | os.PathLike) -> MotionGenerator:
    """Open any saved generator: its ``"format"`` field names the class that reads it.

    Raises:
        FormatError: no such file, not a torch file, or an unknown format.

    >>> import tempfile
    >>> from torchgesture.dbn import ConstrainedDBN
    >>> g = torch.Generator().manual_seed(0)
    >>> speech = [torch.randn(40, 6, generator=g) for _ in range(3)]
    >>> model = ConstrainedDBN(n_states=2, n_constraints=1, max_iter=2).fit(speech, [s[:, :3] for s in speech], 0)
    >>> path = Path(tempfile.mkdtemp()) / "m.pt"; model.save(path)
    >>> type(load_generator(path)).__name__
    'ConstrainedDBN'
    """
    path = Path(path)
    kind = load_checkpoint(path).get("format")
    if kind not in GENERATOR_FORMATS:
        raise FormatError(path, f"not a saved motion generator (format {kind!r}; known: {', '.join(GENERATOR_FORMATS)})")
    module, name = GENERATOR_FORMATS[kind].split(":")
    return getattr(importlib.import_module(module), name).load(path)


def speaking_runs(mask: torch.Tensor) -> list[tuple[int, int]]:
    """``[(start, end), ...]`` (end exclusive) of the runs of True in a ``(T,)`` bool mask.

    >>> speaking_runs(torch.tensor([True, True, False, True]))
    [(0, 2), (3, 4)]
    """
    m = torch.as_tensor(mask, dtype=torch.bool)
    if m.ndim != 1:
        raise ValueError(f"a speaking mask must be (T,), got shape {tuple(m.shape)}")
    zero = torch.zeros(1, dtype=torch.int8)
    edges = torch.diff(torch.cat([zero, m.to(torch.int8), zero]))
    return list(zip(torch.nonzero(edges == 1).flatten().tolist(), torch.nonzero(edges == -1).flatten().tolist()))


def frame_constraints(spans: Iterable[Span], labels: Sequence[str], n_frames: int, fps: float) -> torch.Tensor:
    """Per-frame constraint index ``(n_frames,)`` long: 0 (``labels[0]``, "none") where no span
    covers a frame, else the index of the span's label. Spans paint their frames in increasing
    score order, so the highest-scoring gesture wins where detections overlap (spans without a
    score lose).

    >>> spans = [Span(0.0, 0.3, "nod", "s", 0.9), Span(0.2, 0.5, "shake", "s", 0.5)]
    >>> frame_constraints(spans, ["none", "nod", "shake"], 6, fps=10.0).tolist()
    [1, 1, 1, 2, 2, 0]
    """
    g = torch.zeros(n_frames, dtype=torch.long)
    for s in sorted(spans, key=lambda s: -math.inf if s.score is None else s.score):
        a = min(max(round(s.start * fps), 0), n_frames)
        b = min(max(round(s.end * fps), 0), n_frames)
        g[a:b] = labels.index(s.label)
    return g


@dataclasses.dataclass
class TrainingSequences:
    """Speech, motion and constraints of every usable session of a corpus, at one frame rate.

    Attributes:
        sessions: session names.
        speech: per session ``(T_i, 6)`` float32 prosody (:data:`~torchgesture.speech.PROSODY_CHANNELS`).
        motion: per session ``(T_i, D)`` float32 region angles in degrees.
        constraint: per session ``(T_i,)`` long constraint index into ``labels``.
        speaking: per session ``(T_i,)`` bool: inside a word (when the session has a word tier),
            else voice activity.
        labels: the constraint values, ``"none"`` first.
        region: the body region.
        fps: the common frame rate.
        skipped: sessions without the region or a speech recording.
        unknown: sessions the detections name that are not in the corpus (ignored).
    """

    sessions: list[str]
    speech: list[torch.Tensor]
    motion: list[torch.Tensor]
    constraint: list[torch.Tensor]
    speaking: list[torch.Tensor]
    labels: list[str]
    region: str
    fps: float
    skipped: list[str]
    unknown: list[str]

    def runs(self, sessions: Iterable[str] | None = None) -> tuple[list, list, list]:
        """``(speech, motion, constraint)`` lists of the speaking runs (each run one sequence),
        of all sessions or of the named ones: what the generators train on."""
        keep = None if sessions is None else set(sessions)
        speech, motion, constraint = [], [], []
        for name, s, m, c, sp in zip(self.sessions, self.speech, self.motion, self.constraint, self.speaking):
            if keep is not None and name not in keep:
                continue
            for a, b in speaking_runs(sp):
                speech.append(s[a:b])
                motion.append(m[a:b])
                constraint.append(c[a:b])
        return speech, motion, constraint


def training_sequences(corpus, detections: Iterable[Span | str | os.PathLike], region: str, *,
                       fps: float | None = None, labels: Iterable[str] | None = None, profile=None,
                       progress: bool = False) -> TrainingSequences:
    """Per-session training data for a generator from a corpus and retrieved gestures.

    Every session with the region and a speech recording (``NAME.wav`` beside the motion)
    contributes: its prosody at the motion frame rate (the words of its word tier decide
    ``speaking`` when there is one, else voice activity), its region angles (resampled to ``fps``
    when its rate differs), and the constraint of each frame from :func:`frame_constraints`.

    Args:
        corpus: a :class:`~torchgesture.io.Corpus` or its directory.
        detections: :class:`~torchgesture.io.Span` objects, or CSV files of them
            (``session,start,end,label[,score]``, seconds).
        region: ``"head"`` or ``"hands"``.
        fps: the common frame rate (default: the first usable session's).
        labels: detection labels that become constraint values (others are ignored); default
            every label in ``detections``. The values are ``"none"`` plus these, sorted.
        profile: BVH skeleton profile when ``corpus`` is a directory.
        progress: show a tqdm bar over sessions.

    Raises:
        TorchGestureError: no session has both the region and a speech recording, or no frame
            is speaking.

    >>> import tempfile
    >>> from torchgesture.datasets.synthetic import make_corpus
    >>> out = tempfile.mkdtemp()
    >>> _ = make_corpus(out, minutes=0.5, seed=0, examples_per_gesture=1)
    >>> data = training_sequences(out, [f"{out}/truth.csv"], "head", labels=["nod", "shake"])
    >>> data.labels, data.speech[0].shape[1], data.motion[0].shape[1]
    (['none', 'nod', 'shake'], 6, 3)
    """
    from tqdm.auto import tqdm

    from .features import resample
    from .io import Corpus
    from .io.annotations import read_csv
    from .speech import prosody_from_file

    if not isinstance(corpus, Corpus):
        corpus = Corpus(corpus, profile=profile)
    spans = []
    for d in detections:
        spans.extend([d] if isinstance(d, Span) else read_csv(d))
    wanted = None if labels is None else set(labels) - {"none"}
    spans = [s for s in spans if wanted is None or s.label in wanted or s.label == "none"]
    constraint_labels = ["none"] + sorted((wanted if wanted is not None else {s.label for s in spans}) - {"none"})
    by_session: dict[str, list[Span]] = {}
    for s in spans:
        by_session.setdefault(s.session, []).append(s)

    out = TrainingSequences([], [], [], [], [], constraint_labels, region, fps or 0.0, [],
                            sorted(set(by_session) - set(corpus.names)))
    for name in tqdm(corpus.names, desc="features", unit="session", disable=not progress):
        session = corpus[name]
        if region not in session.regions or session.audio_path is None:
            out.skipped.append(name)
            continue
        x = session.region(region)
        out.fps = out.fps or session.fps
        if session.fps != out.fps:
            x = resample(x, session.fps, out.fps, angles=True)
        word_tiers = [k for k in session.tiers if "word" in k.lower()]
        words = session.tiers[word_tiers[0]] if word_tiers else None
        prosody = prosody_from_file(session.audio_path, out.fps, n_frames=x.shape[0], words=words)
        out.sessions.append(name)
        out.speech.append(prosody.features)
        out.motion.append(x.float())
        out.constraint.append(frame_constraints(by_session.get(name, []), constraint_labels, x.shape[0], out.fps))
        out.speaking.append(prosody.speaking)
    if not any(bool(sp.any()) for sp in out.speaking):
        raise TorchGestureError(f"{corpus.root}: no speaking frames to train on: no session has both the "
                                f"{region!r} region and a speech recording (NAME.wav) with speech")
    return out
