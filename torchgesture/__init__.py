"""torchgesture: find prototypical gestures in motion capture from a few examples, relate them to
discourse functions, and synthesize them from speech with a gesture-constrained DBN.

The plain functions live in :mod:`torchgesture.functional`; the modules and estimators are
exported here. Both namespaces import their submodules on first use, so ``import torchgesture``
costs nothing until a name is used.

>>> import torchgesture
>>> torchgesture.GestureRetriever.__module__
'torchgesture.retrieval'
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from ._lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    "ConstrainedDBN": ".dbn", "SlerpSmooth": ".dbn",
    "DTAK": ".dtak", "MultiScaleDTAK": ".dtak",
    "FormatError": ".errors", "TorchGestureError": ".errors",
    "ZNorm": ".features", "resample": ".features",
    "MotionGenerator": ".generators", "load_generator": ".generators",
    "Corpus": ".io", "Session": ".io", "Span": ".io", "read_motion": ".io",
    "ForwardKinematics": ".io.bvh",
    "OneClassPrefilter": ".prefilter", "Prefilter": ".prefilter",
    "Reduction": ".reduce", "TemporalReducer": ".reduce",
    "GestureRetriever": ".retrieval",
    "MultiScaleSegmenter": ".segment", "Segmentation": ".segment",
    "SoftDTAK": ".soft_dtak",
    "Prosody": ".speech", "ProsodyFeatures": ".speech",
}
__all__ = ["__version__", *_EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())

if TYPE_CHECKING:  # static tools (type checkers, IDEs) see the real imports
    from .dbn import ConstrainedDBN, SlerpSmooth  # noqa: F401
    from .dtak import DTAK, MultiScaleDTAK  # noqa: F401
    from .errors import FormatError, TorchGestureError  # noqa: F401
    from .features import ZNorm, resample  # noqa: F401
    from .generators import MotionGenerator, load_generator  # noqa: F401
    from .io import Corpus, Session, Span, read_motion  # noqa: F401
    from .io.bvh import ForwardKinematics  # noqa: F401
    from .prefilter import OneClassPrefilter, Prefilter  # noqa: F401
    from .reduce import Reduction, TemporalReducer  # noqa: F401
    from .retrieval import GestureRetriever  # noqa: F401
    from .segment import MultiScaleSegmenter, Segmentation  # noqa: F401
    from .soft_dtak import SoftDTAK  # noqa: F401
    from .speech import Prosody, ProsodyFeatures  # noqa: F401
