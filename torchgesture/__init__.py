"""torchgesture: find prototypical gestures in motion capture from a few examples, relate them to
discourse functions, and synthesize them from speech with a gesture-constrained DBN.

The plain functions live in :mod:`torchgesture.functional`; the modules and estimators are
exported here.
"""
from __future__ import annotations

__version__ = "0.1.0"

from .dbn import ConstrainedDBN, SlerpSmooth
from .dtak import DTAK, MultiScaleDTAK
from .errors import FormatError, TorchGestureError
from .features import ZNorm, resample
from .generators import MotionGenerator, load_generator
from .io import Corpus, Session, Span, read_motion
from .io.bvh import ForwardKinematics
from .prefilter import OneClassPrefilter, Prefilter
from .reduce import Reduction, TemporalReducer
from .retrieval import GestureRetriever
from .segment import MultiScaleSegmenter, Segmentation
from .soft_dtak import SoftDTAK
from .speech import Prosody, ProsodyFeatures

__all__ = [
    "__version__",
    "FormatError", "TorchGestureError",
    "ZNorm", "resample",
    "Corpus", "Session", "Span", "read_motion", "ForwardKinematics",
    "TemporalReducer", "Reduction", "MultiScaleSegmenter", "Segmentation", "OneClassPrefilter", "Prefilter", "GestureRetriever",
    "DTAK", "MultiScaleDTAK", "SoftDTAK",
    "ConstrainedDBN", "SlerpSmooth", "MotionGenerator", "load_generator", "Prosody", "ProsodyFeatures",
]
