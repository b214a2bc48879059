"""Preview rendering throughput (frames/s) and memory, for each offscreen GL back end.

Measured at 640x480 on the default character (~12k faces), a smooth synthetic motion at 30 fps:

- render-only variants, to justify the design of ``render/scene.py``:
  *stock*: pyrender as documented: its PBR shader with two directional lights, 4x MSAA, the mesh
  rebuilt every frame (new ``Mesh``), ``OffscreenRenderer.render`` (reads colour and depth);
  *stock, buffer in place*: the same, with the vertex buffer overwritten by ``glBufferSubData``;
  *ours*: per-vertex lighting in torch + pyrender's FLAT pipeline + buffer in place + colour-only
  readback, at 4x/2x/no MSAA, and 2x supersampling (render 1280x960, average 2x2 in numpy);
- end to end: ``render.video.render_video`` (skinning, lighting, rendering, caption strip, H.264 +
  AAC encoding of a speech track, muxing) with 4x MSAA, and the resident memory (RSS) after the
  first 10 % of the frames, at the end, and its peak.

Each back end runs in its own subprocess (PyOpenGL binds its platform once per process).

    python benchmarks/render.py                  # quick: 300 frames per variant, 1,500 end to end
    python benchmarks/render.py --frames 10000   # the memory claim: RSS flat over 10,000 frames
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def motion(n_frames: int, fps: float = 30.0):
    import torch

    t = torch.arange(n_frames, dtype=torch.float32)[:, None] / fps
    head = torch.cat([30 * torch.sin(2 * t), 10 * torch.sin(3 * t), 5 * torch.sin(t)], dim=1)
    rest = torch.tensor([0, 0, -70, 0, 0, -20, 0, 0, 70, 0, 0, 20], dtype=torch.float32)
    return head, rest + 25 * torch.sin(t * torch.arange(1, 13, dtype=torch.float32))


def timed(frames, n: int) -> float:
    it = iter(frames)
    next(it)  # the first frame compiles shaders and allocates buffers
    start = time.perf_counter()
    count = sum(1 for _ in zip(range(n), it))
    return count / (time.perf_counter() - start)


def stock_frames(size, n, in_place: bool):
    """pyrender's documented path (PBR lights, 4x MSAA, colour + depth readback)."""
    import numpy as np
    import pyrender
    from OpenGL import GL

    from render import compat
    from render.scene import Camera, Renderer

    compat.set_msaa_samples(4)
    ours = Renderer(size=size)  # for the skinning and the camera only
    c = ours.character
    head, hands = motion(n + 1)
    rotations = ours.pose(head, hands)
    scene = pyrender.Scene(bg_color=[0.94, 0.95, 0.97, 1.0], ambient_light=[0.35, 0.35, 0.35])
    cam = Camera()
    scene.add(pyrender.PerspectiveCamera(yfov=np.deg2rad(cam.yfov), znear=cam.znear, zfar=cam.zfar), pose=cam.pose())
    for az, el, power in ((35, 40, 2.6), (-70, 10, 1.0)):
        scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=power),
                  pose=Camera(azimuth=cam.azimuth + az, elevation=el, distance=1.0, target=(0, 0, 0)).pose())
    material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0, roughnessFactor=0.85)
    r = pyrender.OffscreenRenderer(*size)
    node, prim = None, None
    data = np.empty((c.n_vertices, 10), np.float32)
    data[:, 6:] = c.colors
    try:
        for start in range(0, n + 1, 32):
            v, nn = ours.skin(rotations[start:start + 32]).numpy(), ours.skin.normals(rotations[start:start + 32]).numpy()
            for k in range(len(v)):
                if in_place and prim is not None and prim._vaid is not None:
                    r._platform.make_current()
                    data[:, :3], data[:, 3:6] = v[k], nn[k]
                    GL.glBindBuffer(GL.GL_ARRAY_BUFFER, prim._buffers[0])
                    GL.glBufferSubData(GL.GL_ARRAY_BUFFER, 0, data.nbytes, data)
                else:
                    if node is not None:
                        scene.remove_node(node)
                    prim = pyrender.Primitive(positions=v[k], normals=nn[k], color_0=c.colors, indices=c.faces, material=material)
                    node = scene.add(pyrender.Mesh([prim]))
                color, _ = r.render(scene)
                yield color
    finally:
        r.delete()
        ours.close()


def ours_frames(size, n, antialias: int, supersample: bool = False):
    import numpy as np

    from render.scene import Renderer

    head, hands = motion(n + 1)
    w, h = size
    scale = 2 if supersample else 1
    with Renderer(size=(w * scale, h * scale), antialias=antialias) as r:
        for f in r.render_regions(head, hands):
            if supersample:
                f = f.reshape(h, 2, w, 2, 3).mean(axis=(1, 3), dtype=np.float32).astype(np.uint8)
            yield f


def end_to_end(size, n, tmp: Path) -> dict:
    import numpy as np
    import soundfile

    from render.video import render_video
    from torchgesture.io import Session, Span

    head, hands = motion(n)
    wav = tmp / "speech.wav"
    seconds = n / 30.0
    t = np.arange(int(seconds * 16000)) / 16000
    soundfile.write(wav, (0.2 * np.sin(2 * np.pi * 220 * t)).astype(np.float32), 16000)
    samples: list[tuple[float, float]] = []
    done = threading.Event()

    def sample():
        while not done.is_set():
            samples.append((time.perf_counter(), rss_mb()))
            done.wait(0.25)

    sampler = threading.Thread(target=sample, daemon=True)
    start = time.perf_counter()
    sampler.start()
    render_video(tmp / "bench.mp4", [Session("take", 30.0, {"head": head, "hands": hands})], audio=wav,
                 labels=[Span(1.0, 2.0, "nod", "take", 0.9)], size=size, progress=False)
    elapsed = time.perf_counter() - start
    done.set()
    sampler.join()
    early = [m for t, m in samples if t - start >= 0.1 * elapsed] or [samples[-1][1]]
    return {"fps": n / elapsed, "frames": n, "rss_at_10pct_mb": early[0], "rss_end_mb": samples[-1][1],
            "rss_peak_mb": max(m for _, m in samples), "mp4_mb": (tmp / "bench.mp4").stat().st_size / 2 ** 20}


def worker(args) -> None:
    import torch

    from render import compat

    torch.set_num_threads(2)
    backend = compat.install()
    size = (args.width, args.height)
    n, n_stock = args.variant_frames, max(30, args.variant_frames // 3)
    from render.scene import Renderer

    with Renderer(size=(8, 8)) as r:
        out = {"backend": backend, "renderer": r.gl_renderer}

    variants = {
        "stock (PBR, mesh rebuilt, colour+depth)": lambda: timed(stock_frames(size, n_stock, in_place=False), n_stock),
        "stock, buffer in place": lambda: timed(stock_frames(size, n_stock, in_place=True), n_stock),
        "ours, 4x MSAA": lambda: timed(ours_frames(size, n, 4), n),
        "ours, 2x MSAA": lambda: timed(ours_frames(size, n, 2), n),
        "ours, no AA": lambda: timed(ours_frames(size, n, 0), n),
        "ours, 2x2 supersampling": lambda: timed(ours_frames(size, n // 2, 0, supersample=True), n // 2),
    }
    out["render_fps"] = {name: round(run(), 1) for name, run in variants.items()}
    with tempfile.TemporaryDirectory() as tmp:
        out["end_to_end"] = end_to_end(size, args.frames, Path(tmp))
    print(json.dumps(out))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=1500, help="frames of the end-to-end run (memory: 10000)")
    parser.add_argument("--variant-frames", type=int, default=300, help="frames per render-only variant")
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--backend", choices=("egl", "osmesa", "both"), default="both")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--worker", choices=("egl", "osmesa"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.width, args.height = (int(v) for v in args.size.lower().split("x"))
    if args.worker:
        return worker(args)

    print(f"# render benchmark {datetime.date.today()} | {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores | {args.width}x{args.height} | end to end {args.frames} frames")
    results = []
    for backend in (("egl", "osmesa") if args.backend == "both" else (args.backend,)):
        env = dict(os.environ, PYOPENGL_PLATFORM=backend)
        cmd = [sys.executable, __file__, "--worker", backend, "--frames", str(args.frames),
               "--variant-frames", str(args.variant_frames), "--size", args.size]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"{backend}: failed\n{proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else proc.returncode}")
            continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        results.append(r)
        print(f"\n## {backend} ({r['renderer']})")
        print(f"{'render only':<42} {'frames/s':>9}")
        for name, fps in r["render_fps"].items():
            print(f"{name:<42} {fps:>9.1f}")
        e = r["end_to_end"]
        print(f"{'end to end (render + caption + H.264/AAC)':<42} {e['fps']:>9.1f}")
        print(f"RSS over {e['frames']} frames: {e['rss_at_10pct_mb']:.0f} MB at 10 % -> {e['rss_end_mb']:.0f} MB "
              f"at the end (peak {e['rss_peak_mb']:.0f} MB); MP4 {e['mp4_mb']:.1f} MB")
    if args.json:
        args.json.write_text(json.dumps({"date": str(datetime.date.today()), "results": results}, indent=2))


if __name__ == "__main__":
    main()
