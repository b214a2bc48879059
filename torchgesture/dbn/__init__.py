"""The gesture-constrained DBN (Section 6 of the paper): model, EM training and synthesis."""
from __future__ import annotations

from .inference import (
           ForwardBackward,
           SlerpSmooth,
           forward_backward,
           gaussian_log_prob,
           slerp_smooth,
           viterbi,
)
from .model import ConstrainedDBN

__all__ = ["ConstrainedDBN", "ForwardBackward", "SlerpSmooth", "forward_backward", "gaussian_log_prob",
           "slerp_smooth", "viterbi"]
