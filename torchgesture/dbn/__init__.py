"""The gesture-constrained DBN (Section 6 of the paper): model, EM training and synthesis."""
from __future__ import annotations

from .inference import (
           DEFAULT_SMOOTHING,
           ForwardBackward,
           SlerpSmooth,
           deltas,
           expand_durations,
           forward_backward,
           gaussian_log_prob,
           mlpg,
           sample_paths,
           slerp_smooth,
           viterbi,
)
from .model import ConstrainedDBN

__all__ = ["DEFAULT_SMOOTHING", "ConstrainedDBN", "ForwardBackward", "SlerpSmooth", "deltas", "expand_durations", "forward_backward",
           "gaussian_log_prob", "mlpg", "sample_paths", "slerp_smooth", "viterbi"]
