"""Render motion files as a preview: an H.264 MP4 (with speech and captions) or a PNG contact sheet.

MOTION is any file torchgesture reads (BVH, torchgesture NPZ arrays, SMPL-X npz). A second
MOTION is rendered side by side (e.g. recorded vs synthesized). The output type follows --out:
.mp4 for a video, .png for a contact sheet of evenly spaced frames.

examples:
  torchgesture render take.bvh --audio take.wav --out take.mp4
  torchgesture render recorded.npz synthesized.npz --audio speech.wav --labels detections.csv --out cmp.mp4
  torchgesture render take.bvh --grid 4x3 --out take.png

Needs the render extra (pip install -e '.[render]') and an offscreen GL library (EGL, or OSMesa):
apt-get install libegl1 libgl1 libgles2 libxrender1 libosmesa6. PYOPENGL_PLATFORM=egl|osmesa forces
a back end.
"""
from __future__ import annotations

import argparse

from ._args import positive

NAME = "render"
HELP = "render motion files to a preview MP4 (with speech and captions) or a PNG contact sheet"

_INSTALL = ("the render extra is not installed (missing Python package {name!r}); install it with "
            "`pip install -e '.[render]'` and the GL libraries with "
            "`apt-get install libegl1 libgl1 libgles2 libxrender1 libosmesa6`")


def _pair(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 640x480, got {text!r}") from None
    if a < 1 or b < 1:
        raise argparse.ArgumentTypeError(f"both numbers must be positive, got {text!r}")
    return a, b


def add_arguments(parser) -> None:
    parser.add_argument("motion", help="motion file (.bvh, .npz)")
    parser.add_argument("motion2", nargs="?", help="a second motion, rendered side by side")
    parser.add_argument("--out", required=True, help="output: OUT.mp4 (video) or OUT.png (contact sheet)")
    parser.add_argument("--audio", help="speech to mux into the video (aligned at t = 0)")
    parser.add_argument("--labels", help="detections CSV (session,start,end,label[,score], seconds) shown as captions")
    parser.add_argument("--size", type=_pair, default=None,
                        help="size of each rendering, WIDTHxHEIGHT (default 640x480 for video, 320x240 for a sheet)")
    parser.add_argument("--fps", type=positive, default=None, help="output frame rate (motions are resampled; default: the motion's)")
    parser.add_argument("--grid", type=_pair, default=(4, 3), help="contact sheet COLUMNSxROWS (default 4x3)")
    parser.add_argument("--titles", help="comma-separated panel titles (default: the file names)")
    parser.add_argument("--no-caption", action="store_true", help="no caption strip in the video")
    parser.add_argument("--antialias", type=int, choices=(0, 2, 4), default=4, help="MSAA samples (default 4)")
    parser.add_argument("--profile", default=None, help="BVH skeleton profile (default: detect from joint names)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    import importlib.util
    from pathlib import Path

    from ..errors import TorchGestureError

    for name in ("av", "trimesh", "pyrender", "OpenGL", "render"):
        if importlib.util.find_spec(name) is None:
            raise TorchGestureError(_INSTALL.format(name=name))
    out = Path(args.out)
    kind = out.suffix.lower()
    if kind not in (".mp4", ".png"):
        raise TorchGestureError(f"--out must end in .mp4 (video) or .png (contact sheet), got {out.name!r}")

    from render.video import contact_sheet, render_video

    from ..io import read_motion

    paths = [Path(p) for p in (args.motion, args.motion2) if p]
    motions = [read_motion(p, profile=args.profile) for p in paths]
    for motion, path in zip(motions, paths):
        motion.name = path.stem
    titles = [t.strip() for t in args.titles.split(",")] if args.titles else None
    if titles is not None and len(titles) != len(motions):
        raise TorchGestureError(f"--titles names {len(titles)} panels for {len(motions)} motions")
    options = {"antialias": args.antialias}
    if kind == ".mp4":
        size = args.size or (640, 480)
        if (size[0] * len(motions)) % 2 or size[1] % 2:
            raise TorchGestureError(f"H.264 needs an even frame width and height; --size {size[0]}x{size[1]} gives "
                                    f"{size[0] * len(motions)}x{size[1]}")
        written = render_video(out, motions, audio=args.audio, labels=args.labels, size=size, fps=args.fps,
                               titles=titles, caption=not args.no_caption, renderer_options=options,
                               progress=not args.no_progress)
    else:
        if args.audio:
            print("note: --audio is ignored for a contact sheet")
        written = contact_sheet(out, motions, grid=args.grid, size=args.size or (320, 240), labels=args.labels,
                                fps=args.fps, titles=titles, renderer_options=options)
    print(f"wrote {written}")
    return 0
