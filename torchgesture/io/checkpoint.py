"""Saved models: one atomic writer and one checked reader for every ``.pt`` file torchgesture writes."""
from __future__ import annotations

import os
from pathlib import Path

import torch

from ..errors import FormatError
from ._atomic import atomic_path

__all__ = ["save_checkpoint", "load_checkpoint"]


def save_checkpoint(path: str | os.PathLike, payload: dict) -> Path:
    """``torch.save`` a dict of tensors and plain values atomically (temp file + ``os.replace``).

    >>> import tempfile
    >>> p = save_checkpoint(Path(tempfile.mkdtemp()) / "m.pt", {"format": "demo", "version": 1, "w": torch.ones(2)})
    >>> load_checkpoint(p, "demo", 1)["w"]
    tensor([1., 1.])
    """
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save(payload, f)
    return path


def load_checkpoint(path: str | os.PathLike, format: str | None = None, version: int | None = None) -> dict:
    """Read a :func:`save_checkpoint` file (``weights_only``: no code is unpickled).

    Args:
        path: the file.
        format: the expected ``payload["format"]`` (``None``: any).
        version: the expected ``payload["version"]`` (``None``: any).

    Raises:
        FormatError: no such file, not a torch file, or another format or version.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "no such file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle/zip errors of every kind
        raise FormatError(path, f"not a torch file: {err}") from err
    if not isinstance(payload, dict):
        raise FormatError(path, "not a torchgesture model file")
    if format is not None and payload.get("format") != format:
        raise FormatError(path, f"not a {format} model")
    if version is not None and payload.get("version") != version:
        raise FormatError(path, f"model version {payload.get('version')} is not supported (expected {version})")
    return payload
