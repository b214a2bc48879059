"""Fixtures for the render tests: the GL back end (skip with the reason when none works), small
renderers, and synthetic motions written as torchgesture NPZ files."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="session")
def gl():
    """The GL back end in use (``"egl"``/``"osmesa"``); skips when there is none."""
    import importlib.util

    for name in ("pyrender", "OpenGL", "av"):  # find, not import: OpenGL must load after the back end is chosen
        if importlib.util.find_spec(name) is None:
            pytest.skip(f"the render extra is not installed ({name} is missing): pip install -e '.[render]'")
    from render import compat

    try:
        return compat.install()
    except compat.GLUnavailableError as err:
        pytest.skip(f"no offscreen OpenGL back end: {err}")


@pytest.fixture(scope="module")
def renderer(gl):
    """A 160x120 renderer shared by the tests of one module."""
    from render.scene import Renderer

    with Renderer(size=(160, 120)) as r:
        yield r


def wave(n_frames: int, fps: float = 30.0) -> dict[str, torch.Tensor]:
    """Smooth head and hands motion: sines of different rates around the arms-down pose."""
    t = torch.arange(n_frames, dtype=torch.float32)[:, None] / fps
    head = torch.cat([30 * torch.sin(2 * t), 10 * torch.sin(3 * t), 5 * torch.sin(t)], dim=1)
    rest = torch.tensor([0, 0, -70, 0, 0, -20, 0, 0, 70, 0, 0, 20], dtype=torch.float32)
    hands = rest + 25 * torch.sin(t * torch.arange(1, 13, dtype=torch.float32))
    return {"head": head, "hands": hands}


@pytest.fixture
def make_npz(tmp_path):
    """Write a torchgesture NPZ (keys fps, head, hands) and return its path."""

    def make(name: str = "take", n_frames: int = 30, fps: float = 30.0, regions=("head", "hands")) -> Path:
        motion = wave(n_frames, fps)
        path = tmp_path / f"{name}.npz"
        np.savez(path, fps=np.float64(fps), **{k: motion[k].numpy() for k in regions})
        return path

    return make


@pytest.fixture
def make_wav(tmp_path):
    """Write a mono 16 kHz WAV of the given duration and return its path."""
    import soundfile

    def make(seconds: float, rate: int = 16000, name: str = "speech.wav") -> Path:
        path = tmp_path / name
        t = np.arange(int(round(seconds * rate))) / rate
        soundfile.write(path, (0.2 * np.sin(2 * np.pi * 220 * t)).astype(np.float32), rate)
        return path

    return make
