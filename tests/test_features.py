"""ZNorm: fitting over a corpus, and the one way its statistics round-trip through a checkpoint."""
from __future__ import annotations

import pytest
import torch

from torchgesture.features import ZNorm
from torchgesture.io.checkpoint import load_checkpoint, save_checkpoint


def test_znorm_round_trips_through_a_checkpoint(tmp_path):
    g = torch.Generator().manual_seed(0)
    seqs = [torch.randn(50, 3, generator=g) * torch.tensor([1.0, 5.0, 0.0]) + 7 for _ in range(3)]
    norm = ZNorm().fit(seqs)
    assert norm.std_[2] == 1.0  # a constant channel passes through
    state = norm.to_dict()
    assert set(state) == {"mean", "std"}
    state["mean"] += 1  # a copy: the fitted norm is not changed through it
    assert not torch.equal(state["mean"], norm.mean_)
    path = save_checkpoint(tmp_path / "n.pt", {"norm": norm.to_dict()})
    back = ZNorm.from_dict(load_checkpoint(path)["norm"])  # weights-only load
    x = torch.randn(10, 3, generator=g)
    assert torch.equal(back.transform(x), norm.transform(x))
    assert torch.equal(back.inverse_transform(x), norm.inverse_transform(x))


def test_znorm_state_errors():
    with pytest.raises(RuntimeError, match="not fitted"):
        ZNorm().to_dict()
    with pytest.raises(ValueError, match="keys"):
        ZNorm.from_dict({"mean": torch.zeros(3)})
    with pytest.raises(ValueError, match="shape"):
        ZNorm.from_dict({"mean": torch.zeros(3), "std": torch.ones(2)})
    with pytest.raises(ValueError, match="positive"):
        ZNorm.from_dict({"mean": torch.zeros(2), "std": torch.tensor([1.0, 0.0])})
