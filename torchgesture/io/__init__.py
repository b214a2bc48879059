"""Readers and writers for motion, audio and annotations, and the Session/Corpus data model."""
from __future__ import annotations

import os
from pathlib import Path

from ..errors import FormatError
from .session import AUDIO_SUFFIXES, HANDS_CHANNELS, HEAD_CHANNELS, MOTION_SUFFIXES, REGION_DIMS, Corpus, Session
from .annotations import (
    check_spans, read_annotations, read_anvil, read_csv, read_eaf, read_session_tiers, read_textgrid,
    write_annotations, write_anvil, write_anvil_spec, write_csv, write_eaf, write_textgrid,
)
from .audio import AudioInfo, audio_info, read_audio, write_wav
from .bvh import BVHData, default_skeleton, load_bvh, read_bvh, save_bvh, write_bvh
from .npz import read_npz, write_npz
from .skeletons import PROFILES, SkeletonProfile, detect_profile, resolve_profile
from .smplx import read_smplx
from .spans import Span

__all__ = [
    "Session", "Corpus", "Span", "REGION_DIMS", "HEAD_CHANNELS", "HANDS_CHANNELS",
    "MOTION_SUFFIXES", "AUDIO_SUFFIXES", "read_motion",
    "read_bvh", "write_bvh", "load_bvh", "save_bvh", "BVHData", "default_skeleton",
    "SkeletonProfile", "PROFILES", "detect_profile", "resolve_profile",
    "read_smplx", "read_npz", "write_npz",
    "read_audio", "write_wav", "audio_info", "AudioInfo",
    "read_annotations", "write_annotations", "read_csv", "write_csv", "read_textgrid", "write_textgrid",
    "read_eaf", "write_eaf", "read_anvil", "write_anvil", "write_anvil_spec", "read_session_tiers", "check_spans",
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
        return read_bvh(path, profile=profile)
    if suffix == ".npz":
        return read_npz(path)
    raise FormatError(path, f"unknown motion format {suffix!r}; expected one of {', '.join(MOTION_SUFFIXES)}")
