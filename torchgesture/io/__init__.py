"""Readers and writers for motion, audio and annotations, and the Session/Corpus data model."""
from __future__ import annotations

import os
from pathlib import Path

from ..errors import FormatError
from .session import AUDIO_SUFFIXES, HANDS_CHANNELS, HEAD_CHANNELS, MOTION_SUFFIXES, REGION_DIMS, Corpus, Session
from .spans import Span

__all__ = [
    "Session", "Corpus", "Span", "REGION_DIMS", "HEAD_CHANNELS", "HANDS_CHANNELS",
    "MOTION_SUFFIXES", "AUDIO_SUFFIXES", "read_motion",
]


def read_motion(path: str | os.PathLike, profile=None) -> Session:
    """Read any motion file the toolkit knows: BVH, torchgesture NPZ arrays or SMPL-X/AMASS NPZ.

    Args:
        path: the file.
        profile: skeleton profile for BVH (ignored for NPZ).

    Raises:
        FormatError: unknown suffix, or a malformed file.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise FormatError(path, "no such file")
    if suffix == ".bvh":
        from .bvh import read_bvh

        return read_bvh(path, profile=profile)
    if suffix == ".npz":
        from .npz import read_npz

        return read_npz(path)
    raise FormatError(path, f"unknown motion format {suffix!r}; expected one of {', '.join(MOTION_SUFFIXES)}")
