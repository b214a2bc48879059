"""Back-end selection and the pyrender/numpy workarounds."""
from __future__ import annotations

import numpy as np
import pytest

from render import compat


def test_float_colours():
    assert compat.as_float_color(np.array([255, 0, 51], np.uint8)).tolist() == pytest.approx([1.0, 0.0, 0.2])
    c = compat.as_float_color(np.full((4, 3), 0.25), alpha=True)
    assert c.shape == (4, 4) and c.dtype == np.float32 and np.all(c[:, 3] == 1)
    with pytest.raises(ValueError, match="3 or 4 channels"):
        compat.as_float_color([0.1, 0.2])


def test_contiguous():
    flipped = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)[::-1]
    out = compat.contiguous(flipped)
    assert out.flags.c_contiguous and np.array_equal(out, flipped)
    same = np.zeros((2, 2, 3), np.uint8)
    assert compat.contiguous(same) is same


def test_the_users_platform_is_respected(monkeypatch):
    monkeypatch.setenv(compat.ENV_VAR, "osmesa")
    assert compat.select_backend() == "osmesa"
    monkeypatch.setenv(compat.ENV_VAR, "glx")
    with pytest.raises(ValueError, match="not an offscreen back end"):
        compat.select_backend()


def test_missing_libraries_are_named(monkeypatch):
    monkeypatch.setattr(compat.ctypes.util, "find_library", lambda name: None)
    message = compat._missing_message({"egl": "EGL_NOT_INITIALIZED", "osmesa": "cannot load libOSMesa"})
    assert "libEGL (apt package libegl1)" in message and "libOSMesa (apt package libosmesa6)" in message
    assert "apt-get install libegl1 libgl1 libgles2 libxrender1 libosmesa6" in message
    assert "egl: EGL_NOT_INITIALIZED" in message


def test_probe_reports_a_failing_back_end():
    ok, detail = compat._probe("no-such-platform", timeout=60)
    assert not ok and detail


def test_msaa_samples_are_validated():
    with pytest.raises(ValueError, match="0, 2 or 4"):
        compat.set_msaa_samples(8)


def test_numpy_infty_shim(gl):
    import pyrender

    assert np.infty == np.inf
    assert np.all(np.isfinite(pyrender.Mesh.from_points(np.zeros((2, 3))).bounds))
