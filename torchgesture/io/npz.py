"""torchgesture's own ``.npz`` motion arrays (and dispatch to SMPL-X ``.npz``).

A torchgesture NPZ holds ``fps`` (a scalar) and ``head`` ``(T, 3)`` and/or ``hands`` ``(T, 12)``
region features in degrees (see :mod:`torchgesture.rotations` for the conventions). A file with
a ``poses`` array is an SMPL-X / AMASS take and is read by :func:`~torchgesture.io.smplx.read_smplx`.
"""
from __future__ import annotations

import math
import os

import zipfile
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from ..errors import FormatError
from ._atomic import atomic_path
from .session import REGION_DIMS, Session

__all__ = ["read_npz", "write_npz"]


def read_npz(path: str | os.PathLike) -> Session:
    """Read a torchgesture NPZ (``fps`` + ``head`` and/or ``hands``) or an SMPL-X npz (``poses``).

    Raises:
        FormatError: unreadable file, missing ``fps`` or regions, ill-shaped or non-finite arrays;
            the message names the file and the keys.

    >>> import tempfile, os
    >>> out = write_npz(os.path.join(tempfile.mkdtemp(), "take.npz"), {"head": torch.ones(4, 3)}, fps=25)
    >>> s = read_npz(out)
    >>> s.fps, s.regions["head"].shape
    (25.0, torch.Size([4, 3]))
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            keys = set(npz.files)
            if "poses" in keys:
                arrays = None
            else:
                arrays = {k: np.asarray(npz[k]) for k in ("fps", *REGION_DIMS) if k in keys}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise FormatError(path, f"cannot read the npz: {err}") from None
    if arrays is None:
        from .smplx import read_smplx

        return read_smplx(path)
    listed = ", ".join(sorted(keys)) or "none"
    if "fps" not in arrays:
        raise FormatError(path, f"missing key 'fps' (keys: {listed})")
    fps = arrays.pop("fps")
    if fps.size != 1 or not np.issubdtype(fps.dtype, np.number) or not float(fps.reshape(())) > 0:
        raise FormatError(path, f"'fps' must be a positive scalar, got {fps!r}")
    if not arrays:
        raise FormatError(path, f"no region arrays: expected 'head' (T, 3) and/or 'hands' (T, 12) (keys: {listed})")
    regions = {}
    for name, x in arrays.items():
        dim = REGION_DIMS[name]
        if x.ndim != 2 or x.shape[1] != dim or not np.issubdtype(x.dtype, np.number):
            raise FormatError(path, f"'{name}' must be a (T, {dim}) numeric array, got shape {x.shape} {x.dtype}")
        if not np.isfinite(x).all():
            raise FormatError(path, f"'{name}' has non-finite values")
        regions[name] = torch.from_numpy(x.astype(np.float32))
    if len({x.shape[0] for x in regions.values()}) > 1:
        raise FormatError(path, "regions have different frame counts: "
                          + ", ".join(f"{k} {tuple(v.shape)}" for k, v in regions.items()))
    return Session(path.stem, float(fps.reshape(())), regions, source=path)


def write_npz(path: str | os.PathLike, regions: Mapping[str, torch.Tensor], fps: float) -> Path:
    """Write region features as a torchgesture NPZ, atomically (any suffix is kept as given).

    Args:
        path: the output file.
        regions: ``{"head": (T, 3), "hands": (T, 12)}`` degrees (either may be absent).
        fps: frame rate.

    Returns:
        The path written.

    Raises:
        ValueError: an unknown region, a wrong shape, different frame counts or a bad fps.
    """
    path = Path(path)
    if not regions:
        raise ValueError("regions must hold 'head' and/or 'hands'")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    arrays = {}
    for name, x in regions.items():
        if name not in REGION_DIMS:
            raise ValueError(f"unknown region {name!r}; expected {sorted(REGION_DIMS)}")
        x = torch.as_tensor(x).detach().cpu().float().numpy()
        if x.ndim != 2 or x.shape[1] != REGION_DIMS[name]:
            raise ValueError(f"region {name!r} must be (T, {REGION_DIMS[name]}), got {x.shape}")
        arrays[name] = x
    if len({x.shape[0] for x in arrays.values()}) > 1:
        raise ValueError(f"regions have different frame counts: {[x.shape for x in arrays.values()]}")
    # a file object, not a name: numpy would append ".npz" to a temporary name
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, fps=np.float64(fps), **arrays)
    return path
