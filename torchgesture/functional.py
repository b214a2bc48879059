"""The plain functions of torchgesture, re-exported in one namespace (like ``torch.nn.functional``).

Each has a thin ``nn.Module`` twin in the module that defines it. Submodules are imported on
first use.

>>> import torch
>>> import torchgesture.functional as F
>>> x = torch.zeros(5, 3, dtype=torch.float64)
>>> float(F.dtak(x, x, sigma=1.0))
1.0
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from ._lazy import lazy_exports

_EXPORTS = {
    "resample": ".features", "kinematic_features": ".features",
    "forward_kinematics": ".io.bvh", "region_features": ".io.skeletons", "smplx_region_features": ".io.smplx",
    "lbg_vq": ".reduce", "collapse_runs": ".reduce", "temporal_reduction": ".reduce",
    "reduce_span": ".reduce", "original_span": ".reduce",
    "multiscale_segments": ".segment",
    "segment_std": ".prefilter", "prefilter_mask": ".prefilter",
    "dtak": ".dtak", "cdist_dtak": ".dtak", "multiscale_dtak": ".dtak",
    "gaussian_frame_kernel": ".dtak", "adaptive_sigma": ".dtak", "consistency_weights": ".dtak",
    "soft_dtak": ".soft_dtak", "soft_cdist_dtak": ".soft_dtak", "soft_dtak_from_kernel": ".soft_dtak",
    "prosody_features": ".speech", "prosody_from_file": ".speech",
    "forward_backward": ".dbn", "viterbi": ".dbn", "sample_paths": ".dbn", "gaussian_log_prob": ".dbn",
    "slerp_smooth": ".dbn", "expand_durations": ".dbn",
    "canonical_correlation": ".evaluate_synthesis", "velocity_statistics": ".evaluate_synthesis",
    "gesture_distribution": ".analysis", "association_test": ".analysis", "benjamini_hochberg": ".analysis",
}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports("torchgesture", _EXPORTS, globals())

if TYPE_CHECKING:
    from .analysis import association_test, benjamini_hochberg, gesture_distribution  # noqa: F401
    from .dbn import (  # noqa: F401
        expand_durations,
        forward_backward,
        gaussian_log_prob,
        sample_paths,
        slerp_smooth,
        viterbi,
    )
    from .dtak import (  # noqa: F401
        adaptive_sigma,
        cdist_dtak,
        consistency_weights,
        dtak,
        gaussian_frame_kernel,
        multiscale_dtak,
    )
    from .evaluate_synthesis import canonical_correlation, velocity_statistics  # noqa: F401
    from .features import kinematic_features, resample  # noqa: F401
    from .io.bvh import forward_kinematics  # noqa: F401
    from .io.skeletons import region_features  # noqa: F401
    from .io.smplx import smplx_region_features  # noqa: F401
    from .prefilter import prefilter_mask, segment_std  # noqa: F401
    from .reduce import (  # noqa: F401
        collapse_runs,
        lbg_vq,
        original_span,
        reduce_span,
        temporal_reduction,
    )
    from .segment import multiscale_segments  # noqa: F401
    from .soft_dtak import soft_cdist_dtak, soft_dtak, soft_dtak_from_kernel  # noqa: F401
    from .speech import prosody_features, prosody_from_file  # noqa: F401
