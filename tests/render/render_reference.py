"""Regenerate ``data/reference_mask.png``, the silhouette ``test_scene.py`` compares against.

Run from the repository root after an intended change to the mesh, the skinning or the camera:
``PYTHONPATH=. .venv/bin/python tests/render/render_reference.py``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

REFERENCE = Path(__file__).parent / "data" / "reference_mask.png"
SIZE = (96, 72)
HEAD = torch.tensor([[25.0, -10.0, 5.0]])
HANDS = torch.tensor([[-20.0, 10.0, -50.0, -60.0, 0.0, 0.0, 10.0, 0.0, 70.0, 0.0, -30.0, 10.0]])


def silhouette(renderer) -> np.ndarray:
    """``(H, W)`` bool: the pixels that are not background."""
    frame = next(renderer.render_regions(HEAD, HANDS))
    background = frame[0, 0].astype(int)
    return np.abs(frame.astype(int) - background).max(axis=2) > 24


def main() -> None:
    from PIL import Image

    from render.scene import Renderer

    with Renderer(size=SIZE) as r:
        mask = silhouette(r)
    REFERENCE.parent.mkdir(exist_ok=True)
    Image.fromarray(mask).save(REFERENCE, optimize=True)
    print(f"wrote {REFERENCE} ({mask.mean():.1%} foreground)")


if __name__ == "__main__":
    main()
