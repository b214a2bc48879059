"""Datasets: the synthetic corpus with ground truth (``torchgesture make-corpus``)."""
from __future__ import annotations

from .synthetic import (
    CORPUS_FILES, DISCOURSE_FUNCTIONS, DISCOURSE_PRIOR, DISTRACTOR_PARAMETERS, GESTURE_PARAMETERS, GESTURE_RATES,
    GESTURE_REGION, GESTURES, PAUSE_WEIGHT, PLANTED_RELATIONS, SPLITS, SyntheticConfig, SyntheticCorpus,
    SyntheticSession, generate_corpus, generate_session, make_corpus, planted_factor, read_splits,
)

__all__ = [
    "GESTURES", "GESTURE_REGION", "GESTURE_RATES", "GESTURE_PARAMETERS", "DISTRACTOR_PARAMETERS",
    "DISCOURSE_FUNCTIONS", "DISCOURSE_PRIOR", "PLANTED_RELATIONS", "PAUSE_WEIGHT", "SPLITS", "CORPUS_FILES",
    "planted_factor", "SyntheticConfig", "SyntheticSession", "SyntheticCorpus",
    "generate_session", "generate_corpus", "make_corpus", "read_splits",
]
