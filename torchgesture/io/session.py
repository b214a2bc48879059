"""The data model: a :class:`Session` (one take) and a :class:`Corpus` (a directory of takes)."""
from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path
from typing import Iterator

import torch

from ..errors import FormatError
from .spans import Span

__all__ = ["REGION_DIMS", "HEAD_CHANNELS", "HANDS_CHANNELS", "Session", "Corpus", "MOTION_SUFFIXES", "AUDIO_SUFFIXES"]

#: Feature dimension of each body region.
REGION_DIMS = {"head": 3, "hands": 12}
#: Column names of the head features (degrees, canonical frame, see :mod:`torchgesture.rotations`).
HEAD_CHANNELS = ("yaw", "pitch", "roll")
#: Column names of the hands features: left upper arm, left forearm, right upper arm, right forearm.
HANDS_CHANNELS = tuple(
    f"{joint}_{angle}"
    for joint in ("l_upperarm", "l_forearm", "r_upperarm", "r_forearm")
    for angle in HEAD_CHANNELS
)
MOTION_SUFFIXES = (".bvh", ".npz")
AUDIO_SUFFIXES = (".wav", ".flac", ".ogg", ".aiff", ".aif")


@dataclasses.dataclass
class Session:
    """One recorded (or synthesized) take.

    Attributes:
        name: the session name (file stem).
        fps: motion frame rate.
        regions: ``{"head": (T, 3), "hands": (T, 12)}`` float32 tensors of Euler angles in
            degrees (see :mod:`torchgesture.rotations` for the conventions); either may be absent.
        audio_path: the speech recording beside the motion file, if any.
        tiers: annotation tiers, ``{tier name: [Span, ...]}``, times in seconds.
        source: the motion file this session was read from.

    >>> s = Session("demo", 30.0, {"head": torch.zeros(90, 3)})
    >>> s.n_frames, s.duration, s.region("head").shape
    (90, 3.0, torch.Size([90, 3]))
    """

    name: str
    fps: float
    regions: dict[str, torch.Tensor]
    audio_path: Path | None = None
    tiers: dict[str, list[Span]] = dataclasses.field(default_factory=dict)
    source: Path | None = None

    def __post_init__(self) -> None:
        where = self.source or self.name
        if not self.fps > 0:
            raise FormatError(where, f"frame rate must be positive, got {self.fps}")
        lengths = set()
        for region, x in self.regions.items():
            if region not in REGION_DIMS:
                raise FormatError(where, f"unknown region {region!r}; expected one of {sorted(REGION_DIMS)}")
            if x.ndim != 2 or x.shape[1] != REGION_DIMS[region]:
                raise FormatError(where, f"region {region!r} must be (T, {REGION_DIMS[region]}), got {tuple(x.shape)}")
            lengths.add(x.shape[0])
        if len(lengths) > 1:
            raise FormatError(where, f"regions have different frame counts: {sorted(lengths)}")

    @property
    def n_frames(self) -> int:
        return next(iter(self.regions.values())).shape[0] if self.regions else 0

    @property
    def duration(self) -> float:
        """Length of the motion in seconds."""
        return self.n_frames / self.fps

    def region(self, name: str) -> torch.Tensor:
        """The ``(T, D)`` angles of one region; a clear error when the session lacks it."""
        if name not in self.regions:
            raise FormatError(self.source or self.name, f"session {self.name!r} has no {name!r} region "
                              f"(it has: {', '.join(sorted(self.regions)) or 'none'})")
        return self.regions[name]

    def frame(self, seconds: float) -> int:
        """The frame index at a time in seconds (rounded, clipped to the session)."""
        return int(min(max(round(seconds * self.fps), 0), self.n_frames))


class Corpus:
    """A directory of sessions, loaded lazily.

    A session is a motion file ``NAME.bvh`` or ``NAME.npz`` (torchgesture arrays or SMPL-X);
    beside it may lie ``NAME.wav`` (or another libsndfile format) and per-session annotation files
    ``NAME.eaf`` / ``NAME.TextGrid`` / ``NAME.anvil``. Every ``*.csv`` in the directory with columns
    ``session,start,end,label`` is a corpus-wide tier named after the file (``truth.csv`` → tier
    ``truth``).

    Args:
        root: the corpus directory.
        profile: skeleton profile for BVH files (name of a preset or a
            :class:`~torchgesture.io.bvh.SkeletonProfile`); ``None`` detects it from joint names.
        cache_size: how many loaded sessions to keep in memory.
    """

    def __init__(self, root: str | os.PathLike, profile=None, cache_size: int = 8):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FormatError(self.root, "corpus directory does not exist")
        self.profile = profile
        files: dict[str, Path] = {}
        for path in sorted(self.root.iterdir()):
            if path.suffix.lower() in MOTION_SUFFIXES and path.is_file():
                if path.stem in files:
                    raise FormatError(path, f"two motion files for session {path.stem!r}: {files[path.stem].name} and {path.name}")
                files[path.stem] = path
        self._files = files
        self._load = functools.lru_cache(maxsize=cache_size)(self._read)

    @property
    def names(self) -> list[str]:
        """Session names, sorted."""
        return list(self._files)

    def __len__(self) -> int:
        return len(self._files)

    def __contains__(self, name: object) -> bool:
        return name in self._files

    def __iter__(self) -> Iterator[Session]:
        return (self[name] for name in self._files)

    def __getitem__(self, name: str) -> Session:
        if name not in self._files:
            raise KeyError(f"no session {name!r} in corpus {self.root} (sessions: {', '.join(self.names[:10])}"
                           f"{', ...' if len(self) > 10 else ''})")
        return self._load(name)

    def path(self, name: str) -> Path:
        """The motion file of a session."""
        return self._files[name]

    def audio_path(self, name: str) -> Path | None:
        for suffix in AUDIO_SUFFIXES:
            candidate = self.root / f"{name}{suffix}"
            if candidate.is_file():
                return candidate
        return None

    @functools.cached_property
    def corpus_tiers(self) -> dict[str, list[Span]]:
        """Corpus-wide tiers from the ``*.csv`` files with annotation columns, keyed by file stem.

        CSV files with other columns (e.g. a ``splits.csv`` of ``session,split``) are not tiers
        and are left alone.
        """
        from .annotations import CSV_COLUMNS, read_csv

        tiers = {}
        for path in sorted(self.root.glob("*.csv")):
            with open(path, encoding="utf-8", errors="replace") as f:
                header = {c.strip() for c in f.readline().split(",")}
            if set(CSV_COLUMNS) <= header:
                tiers[path.stem] = read_csv(path)
        return tiers

    def _read(self, name: str) -> Session:
        from . import read_motion
        from .annotations import check_spans, read_session_tiers

        session = read_motion(self._files[name], profile=self.profile)
        session.name = name
        session.audio_path = self.audio_path(name)
        tiers = read_session_tiers(self.root, name)
        for tier, spans in self.corpus_tiers.items():
            tiers.setdefault(tier, [s for s in spans if s.session == name])
        for tier, spans in tiers.items():
            check_spans(spans, session.duration, f"{self.root / name} (tier {tier!r})", tolerance=0.5 / session.fps)
        session.tiers = tiers
        return session
