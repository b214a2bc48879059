"""Shared fixtures: the real data beside the checkout, and small synthetic inputs."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
#: Real recorded data (never copied into the repo): ../shared/data beside the checkout, or $TORCHGESTURE_DATA.
SHARED_DATA = Path(os.environ.get("TORCHGESTURE_DATA", ROOT.parent / "shared" / "data"))

# one intra-op thread per pytest-xdist worker: small ops are far slower when threads oversubscribe 2 cores
torch.set_num_threads(1)


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not found at {path} (set TORCHGESTURE_DATA or place ../shared/data beside the checkout)")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return _require(SHARED_DATA)


@pytest.fixture(scope="session")
def bandai1(shared_data) -> Path:
    """Bandai-Namco dataset-1 BVH directory."""
    return _require(shared_data / "bandai-namco" / "dataset-1" / "data")


@pytest.fixture(scope="session")
def bandai2(shared_data) -> Path:
    """Bandai-Namco dataset-2 (waves) BVH directory."""
    return _require(shared_data / "bandai-namco" / "dataset-2" / "data")


@pytest.fixture(scope="session")
def beat2(shared_data) -> Path:
    """The BEAT2 sample directory (SMPL-X npz, WAV, TextGrid)."""
    return _require(shared_data / "beat2-sample")


@pytest.fixture(scope="session")
def corpus(tmp_path_factory) -> Path:
    """A 4-minute synthetic corpus (seed 0), read only: sessions synth_000/001 hold the examples,
    synth_002 is tune (the retrieval tests; modules that need another corpus define their own)."""
    from torchgesture.datasets.synthetic import make_corpus

    out = tmp_path_factory.mktemp("synthetic") / "corpus"
    make_corpus(out, minutes=4, seed=0)
    return out
