"""The plain functions of torchgesture, re-exported in one namespace (like ``torch.nn.functional``).

Each has a thin ``nn.Module`` twin in the module that defines it.
"""
from __future__ import annotations

from .features import resample

__all__ = ["resample"]
