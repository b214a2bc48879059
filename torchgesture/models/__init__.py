"""Learned models trained with Lightning: motion generators and the retrieval frame encoder (imports ``lightning``; the core does not).

:class:`GRUGenerator` is a reference generator behind the
:class:`~torchgesture.generators.MotionGenerator` protocol, to compare with the paper's DBN.
"""
from __future__ import annotations

from .encoder import EncodedAligner, EncoderTraining, FrameEncoder, attach_encoder, train_encoder
from .gru import GestureDataModule, GRUGenerator, GRUGestureModel, masked_losses

__all__ = [
    "GRUGenerator", "GRUGestureModel", "GestureDataModule", "masked_losses",
    "FrameEncoder", "EncoderTraining", "EncodedAligner", "attach_encoder", "train_encoder",
]
