"""The plain functions of torchgesture, re-exported in one namespace (like ``torch.nn.functional``).

Each has a thin ``nn.Module`` twin in the module that defines it.
"""
from __future__ import annotations

from .dbn import forward_backward, gaussian_log_prob, slerp_smooth, viterbi
from .dtak import adaptive_sigma, cdist_dtak, dtak, gaussian_frame_kernel, multiscale_dtak
from .analysis import association_test, benjamini_hochberg, gesture_distribution
from .evaluate_synthesis import canonical_correlation, velocity_statistics
from .features import resample
from .io.bvh import forward_kinematics
from .io.skeletons import region_features
from .io.smplx import smplx_region_features
from .prefilter import prefilter_mask, segment_std
from .reduce import collapse_runs, lbg_vq, original_span, reduce_span, temporal_reduction
from .segment import multiscale_segments
from .soft_dtak import soft_cdist_dtak, soft_dtak, soft_dtak_from_kernel
from .speech import prosody_features, prosody_from_file

__all__ = [
    "resample",
    "forward_kinematics", "region_features", "smplx_region_features",
    "lbg_vq", "collapse_runs", "temporal_reduction", "reduce_span", "original_span",
    "multiscale_segments",
    "segment_std", "prefilter_mask",
    "dtak", "cdist_dtak", "multiscale_dtak", "gaussian_frame_kernel", "adaptive_sigma",
    "soft_dtak", "soft_cdist_dtak", "soft_dtak_from_kernel",
    "prosody_features", "prosody_from_file",
    "forward_backward", "viterbi", "gaussian_log_prob", "slerp_smooth",
    "canonical_correlation", "velocity_statistics",
    "gesture_distribution", "association_test", "benjamini_hochberg",
]
