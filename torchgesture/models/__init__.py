"""Learned motion generators trained with Lightning (imports ``lightning``; the core does not).

:class:`GRUGenerator` is a reference generator behind the
:class:`~torchgesture.generators.MotionGenerator` protocol, to compare with the paper's DBN.
"""
from __future__ import annotations

from .gru import GestureDataModule, GRUGenerator, GRUGestureModel, masked_losses

__all__ = ["GRUGenerator", "GRUGestureModel", "GestureDataModule", "masked_losses"]
