"""torchgesture NPZ reader and writer (torchgesture.io.npz)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchgesture.errors import FormatError
from torchgesture.io import read_motion
from torchgesture.io.npz import read_npz, write_npz


def _regions(T: int = 12, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"head": torch.randn(T, 3, generator=g) * 20, "hands": torch.randn(T, 12, generator=g) * 40}


def test_round_trip(tmp_path):
    regions = _regions()
    out = write_npz(tmp_path / "take.npz", regions, fps=29.97)
    assert out == tmp_path / "take.npz" and sorted(p.name for p in tmp_path.iterdir()) == ["take.npz"]
    s = read_npz(out)
    assert s.name == "take" and s.fps == pytest.approx(29.97) and s.source == out
    for k, v in regions.items():
        assert s.regions[k].dtype == torch.float32
        torch.testing.assert_close(s.regions[k], v)
    via_dispatch = read_motion(out)
    torch.testing.assert_close(via_dispatch.regions["hands"], regions["hands"])


def test_one_region_and_keys_on_disk(tmp_path):
    out = write_npz(tmp_path / "head.npz", {"head": torch.zeros(5, 3, dtype=torch.float64)}, fps=30)
    with np.load(out) as npz:
        assert sorted(npz.files) == ["fps", "head"] and npz["head"].dtype == np.float32 and float(npz["fps"]) == 30.0
    assert set(read_npz(out).regions) == {"head"}


def test_write_is_atomic_and_keeps_the_suffix(tmp_path):
    target = tmp_path / "take.npz"
    write_npz(target, _regions(seed=1), fps=30)
    before = target.read_bytes()
    with pytest.raises(ValueError, match=r"\(T, 12\)"):
        write_npz(target, {"hands": torch.zeros(4, 11)}, fps=30)
    with pytest.raises(ValueError, match="different frame counts"):
        write_npz(target, {"head": torch.zeros(4, 3), "hands": torch.zeros(5, 12)}, fps=30)
    with pytest.raises(ValueError, match="fps"):
        write_npz(target, {"head": torch.zeros(4, 3)}, fps=-1)
    with pytest.raises(ValueError, match="unknown region"):
        write_npz(target, {"feet": torch.zeros(4, 3)}, fps=30)
    assert target.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["take.npz"]
    odd = write_npz(tmp_path / "take.motion", {"head": torch.zeros(2, 3)}, fps=30)
    assert odd.name == "take.motion" and odd.is_file()


def test_poses_delegate_to_smplx(tmp_path):
    path = tmp_path / "smplx.npz"
    np.savez(path, poses=np.zeros((3, 165), np.float32), mocap_frame_rate=np.array(30))
    s = read_npz(path)
    assert s.fps == 30.0 and s.regions["hands"].shape == (3, 12) and s.regions["head"].abs().max() == 0


def _write(tmp_path, **arrays):
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    return path


def test_bad_files_name_the_keys(tmp_path):
    with pytest.raises(FormatError, match="missing key 'fps'.*keys: head") as info:
        read_npz(_write(tmp_path, head=np.zeros((3, 3))))
    assert info.value.path == str(tmp_path / "bad.npz")
    with pytest.raises(FormatError, match="no region arrays.*keys: fps, legs"):
        read_npz(_write(tmp_path, fps=30, legs=np.zeros((3, 3))))
    with pytest.raises(FormatError, match=r"'hands' must be a \(T, 12\).*\(3, 4\)"):
        read_npz(_write(tmp_path, fps=30, hands=np.zeros((3, 4))))
    with pytest.raises(FormatError, match="'fps' must be a positive scalar"):
        read_npz(_write(tmp_path, fps=np.array([30, 30]), head=np.zeros((3, 3))))
    with pytest.raises(FormatError, match="different frame counts"):
        read_npz(_write(tmp_path, fps=30, head=np.zeros((3, 3)), hands=np.zeros((4, 12))))
    with pytest.raises(FormatError, match="non-finite"):
        read_npz(_write(tmp_path, fps=30, head=np.full((3, 3), np.inf)))
    junk = tmp_path / "junk.npz"
    junk.write_text("hello")
    with pytest.raises(FormatError, match="cannot read"):
        read_npz(junk)
    with pytest.raises(FormatError, match="cannot read"):
        read_npz(tmp_path / "absent.npz")
