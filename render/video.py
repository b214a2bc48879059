"""Preview videos (H.264 MP4 with the speech muxed in) and contact sheets of motions.

Encoding uses PyAV (FFmpeg's libraries in-process): frames go to libx264 one at a time, the
speech is read in blocks with soundfile and encoded to AAC interleaved with the video, and
timestamps are set explicitly (video frame ``i`` at ``i / fps``, audio sample ``k`` at
``k / rate``, both streams starting at t = 0). imageio-ffmpeg would pipe raw frames to an
``ffmpeg`` subprocess and needs a second process (or a second pass) to add audio.

Lengths: the output lasts as long as the longest of the motions and the audio. A shorter motion
holds its last pose; video shorter than the audio repeats its last frame; audio shorter than the
video is padded with silence.
"""
from __future__ import annotations

import dataclasses
import math
import os
import queue
import threading
from fractions import Fraction
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

from torchgesture.errors import FormatError
from torchgesture.io.annotations import atomic_path, read_csv
from torchgesture.io.spans import Span

from .compat import contiguous

__all__ = [
    "frame_labels", "VideoWriter", "Caption", "draw_caption", "prepare_motions",
    "render_video", "contact_sheet",
]

#: AAC sample rates; audio at any other rate is resampled to 48 kHz.
_AAC_RATES = (96000, 88200, 64000, 48000, 44100, 32000, 24000, 22050, 16000, 12000, 11025, 8000, 7350)


# ---------------------------------------------------------------------------- detections


def frame_labels(spans: Sequence[Span], fps: float, n_frames: int) -> list[str]:
    """The caption text of every frame: the spans active at the frame's start ``t = i / fps``
    (``start <= t < end``), best score first, as ``"label 0.87"``; ``""`` where none is.

    >>> frame_labels([Span(0.1, 0.3, "nod", score=0.9)], fps=10, n_frames=4)
    ['', 'nod 0.90', 'nod 0.90', '']
    """
    out = [""] * n_frames
    active: dict[int, list[Span]] = {}
    for span in spans:
        # frames i with start <= i / fps < end; the 1e-9 guards spans that end exactly on a frame
        first = max(0, math.ceil(span.start * fps - 1e-9))
        last = min(n_frames, math.ceil(span.end * fps - 1e-9))
        for i in range(first, last):
            active.setdefault(i, []).append(span)
    for i, here in active.items():
        here.sort(key=lambda s: (s.score is None, -(s.score or 0.0)))
        out[i] = " | ".join(s.label if s.score is None else f"{s.label} {s.score:.2f}" for s in here)
    return out


def _spans_for(spans: Sequence[Span], names: Sequence[str]) -> list[list[Span]]:
    """Detections per panel: by session name; a file naming one other session goes to panel 0."""
    per = [[s for s in spans if s.session == name] for name in names]
    if not any(per) and len({s.session for s in spans}) == 1:
        per[0] = list(spans)
    return per


# ---------------------------------------------------------------------------- captions


@dataclasses.dataclass
class Caption:
    """What the strip at the bottom of a panel shows: a title, the active label(s) and the time."""

    title: str = ""
    label: str = ""
    seconds: float | None = None


@dataclasses.dataclass
class _Fonts:
    size: int

    def __post_init__(self):
        from PIL import ImageFont

        try:
            self.font = ImageFont.load_default(size=self.size)
        except TypeError:  # Pillow < 10.1 has only the fixed bitmap font
            self.font = ImageFont.load_default()


_FONTS: dict[int, _Fonts] = {}


def _strip_height(height: int) -> int:
    return max(14, int(round(height * 0.075)))


def draw_caption(frame: np.ndarray, caption: Caption) -> np.ndarray:
    """Overlay a caption strip on the bottom of ``(H, W, 3)`` uint8 ``frame`` (in place; returned).

    The active label is drawn in white on a dark red band; title and time in dark grey on a
    translucent white band.
    """
    from PIL import Image, ImageDraw

    height, width = frame.shape[:2]
    strip = _strip_height(height)
    size = max(8, int(strip * 0.6))
    fonts = _FONTS.setdefault(size, _Fonts(size))
    region = frame[height - strip:]
    region[:] = (region.astype(np.uint16) * 2 + 255 * 3) // 5  # 60% white veil
    image = Image.fromarray(region)
    draw = ImageDraw.Draw(image)
    pad = max(2, strip // 5)
    y = (strip - size) // 2 - 1
    if caption.title:
        draw.text((pad, y), caption.title, fill=(40, 40, 48), font=fonts.font)
    if caption.seconds is not None:
        text = f"{caption.seconds:6.2f} s"
        draw.text((width - pad - draw.textlength(text, font=fonts.font), y), text, fill=(40, 40, 48), font=fonts.font)
    if caption.label:
        w = draw.textlength(caption.label, font=fonts.font)
        x0 = (width - w) / 2
        draw.rectangle([x0 - pad, 1, x0 + w + pad, strip - 2], fill=(170, 30, 40))
        draw.text((x0, y), caption.label, fill=(255, 255, 255), font=fonts.font)
    region[:] = np.asarray(image)
    return frame


# ---------------------------------------------------------------------------- encoding


class VideoWriter:
    """Stream frames into an H.264 MP4, optionally with speech muxed in (a context manager).

    Args:
        path: the output ``.mp4``; written to a temporary file beside it, moved in place on
            :meth:`close`, removed if the ``with`` block raises.
        fps: video frame rate (fractional rates such as 29.97 are kept exact to 1/1001).
        size: ``(width, height)``, both even (H.264 4:2:0).
        audio: a speech file soundfile reads (WAV/FLAC/OGG...), or None.
        crf, preset: libx264 quality (lower = better) and speed.
        threaded: encode in a background thread (a queue of 4 frames), overlapping encoding
            with the rendering of the next frames (measured 15-45 % more frames/s on 2 cores).
            A written array must then not be modified afterwards.

    Frames are padded at close so that the video covers the audio (the last frame is held),
    and the audio is padded with silence to cover the video.
    """

    def __init__(self, path: str | os.PathLike, fps: float, size: tuple[int, int], audio: str | os.PathLike | None = None,
                 crf: int = 20, preset: str = "veryfast", threaded: bool = True):
        import av

        self.path = Path(path)
        width, height = (int(s) for s in size)
        if width % 2 or height % 2 or width < 2 or height < 2:
            raise ValueError(f"H.264 (4:2:0) needs an even width and height, got {width}x{height}")
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.fps = float(fps)
        self.size = (width, height)
        self.n_frames = 0
        self._last: np.ndarray | None = None
        self._audio = None
        if audio is not None:
            import soundfile

            audio = Path(audio)
            if not audio.is_file():
                raise FormatError(audio, "no such audio file")
            try:
                self._audio = soundfile.SoundFile(audio)
            except Exception as err:  # soundfile raises its own LibsndfileError/RuntimeError
                raise FormatError(audio, f"cannot read audio: {err}") from err
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._atomic = atomic_path(self.path)  # entered here, exited once by close() or _cleanup()
        self._tmp = self._atomic.__enter__()
        self._container = None
        self._queue: queue.Queue | None = None
        self._worker: threading.Thread | None = None
        self._error: BaseException | None = None
        try:
            self._container = av.open(self._tmp, "w", format="mp4", options={"movflags": "+faststart"})
            rate = Fraction(self.fps).limit_denominator(1001)
            self._video = self._container.add_stream("libx264", rate=rate)
            self._video.width, self._video.height, self._video.pix_fmt = width, height, "yuv420p"
            self._video.options = {"crf": str(crf), "preset": preset}
            if self._audio is not None:
                self._open_audio()
        except BaseException as err:
            self._cleanup(err)
            raise
        if threaded:
            self._queue = queue.Queue(maxsize=4)
            self._worker = threading.Thread(target=self._work, name="VideoWriter", daemon=True)
            self._worker.start()

    def _work(self) -> None:
        while (frame := self._queue.get()) is not None:
            if self._error is None:  # after a failure, keep draining so that write() never blocks
                try:
                    self._encode(frame)
                except BaseException as err:  # re-raised in the caller's thread
                    self._error = err

    def _stop_worker(self) -> None:
        if self._worker is not None:
            self._queue.put(None)
            self._worker.join()
            self._worker = None

    def _open_audio(self) -> None:
        import av

        sf = self._audio
        self._in_rate = sf.samplerate
        self._out_rate = sf.samplerate if sf.samplerate in _AAC_RATES else 48000
        self._channels = 1 if sf.channels == 1 else 2  # more than two channels are mixed down to stereo
        layout = "mono" if self._channels == 1 else "stereo"
        self._astream = self._container.add_stream("aac", rate=self._out_rate)
        self._astream.layout = layout
        self._resampler = (None if self._out_rate == self._in_rate
                           else av.AudioResampler(format="fltp", layout=layout, rate=self._out_rate))
        self.audio_frames = sf.frames  # at the input rate
        self._audio_read = 0  # input samples consumed (including silence written past the end)

    @property
    def audio_duration(self) -> float:
        return self.audio_frames / self._in_rate if self._audio is not None else 0.0

    def _write_audio_until(self, seconds: float) -> None:
        import av

        target = int(round(seconds * self._in_rate))
        while self._audio_read < target:
            n = min(target - self._audio_read, 8192)
            block = self._audio.read(n, dtype="float32", always_2d=True) if self._audio_read < self.audio_frames else None
            if block is None or len(block) == 0:
                block = np.zeros((n, self._audio.channels), np.float32)  # silence past the end of the speech
            if block.shape[1] > 2:
                block = np.repeat(block.mean(axis=1, keepdims=True), 2, axis=1)
            block = block[:, : self._channels]
            frame = av.AudioFrame.from_ndarray(np.ascontiguousarray(block.T), format="fltp",
                                               layout="mono" if self._channels == 1 else "stereo")
            frame.sample_rate = self._in_rate
            frame.pts = self._audio_read
            frame.time_base = Fraction(1, self._in_rate)
            self._audio_read += len(block)
            frames = self._resampler.resample(frame) if self._resampler is not None else [frame]
            for f in frames:
                for packet in self._astream.encode(f):
                    self._container.mux(packet)

    def write(self, frame: np.ndarray) -> None:
        """Encode one ``(H, W, 3)`` uint8 RGB frame (queued when ``threaded``)."""
        if self._error is not None:
            raise self._error
        frame = contiguous(frame)
        if frame.shape != (self.size[1], self.size[0], 3):
            raise ValueError(f"frames must be ({self.size[1]}, {self.size[0]}, 3) uint8, got {frame.shape}")
        if self._worker is not None:
            self._queue.put(frame)
        else:
            self._encode(frame)

    def _encode(self, frame: np.ndarray) -> None:
        import av

        vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
        vf.pts = self.n_frames
        for packet in self._video.encode(vf):
            self._container.mux(packet)
        self.n_frames += 1
        self._last = frame
        if self._audio is not None:
            self._write_audio_until(self.n_frames / self.fps)

    def close(self) -> Path:
        """Pad, flush and move the file into place; returns the path."""
        if self._atomic is None:  # already closed (or abandoned)
            return self.path
        try:
            self._stop_worker()
            if self._error is not None:
                raise self._error
            if self._audio is not None and self._last is not None:
                while self.n_frames / self.fps < self.audio_duration - 1e-9:
                    self._encode(self._last)
                self._write_audio_until(self.n_frames / self.fps)
            for packet in self._video.encode():
                self._container.mux(packet)
            if self._audio is not None:
                if self._resampler is not None:
                    for f in self._resampler.resample(None):
                        for packet in self._astream.encode(f):
                            self._container.mux(packet)
                for packet in self._astream.encode():
                    self._container.mux(packet)
            self._container.close()
            self._container = None
        except BaseException as err:
            self._cleanup(err)
            raise
        if self._audio is not None:
            self._audio.close()
        atomic, self._atomic = self._atomic, None
        atomic.__exit__(None, None, None)  # moves the file into place
        return self.path

    def _cleanup(self, err: BaseException | None = None) -> None:
        """Abandon the output: close what is open and delete the temporary file."""
        if self._atomic is None:
            return
        self._error = self._error or err  # the worker stops encoding and drains
        self._stop_worker()
        if self._container is not None:
            try:
                self._container.close()
            except Exception:  # a half-written container may fail to finalise; it is deleted anyway
                pass
            self._container = None
        if self._audio is not None:
            self._audio.close()
        err = err or RuntimeError("video writing abandoned")
        atomic, self._atomic = self._atomic, None
        atomic.__exit__(type(err), err, err.__traceback__)  # removes the temporary file

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._cleanup(exc)


# ---------------------------------------------------------------------------- motions → frames


def prepare_motions(motions: Sequence, fps: float | None = None) -> tuple[float, int, list[dict]]:
    """Resample sessions to one frame rate and pad them to one length (holding the last pose).

    Args:
        motions: :class:`~torchgesture.io.Session` objects (anything with ``fps`` and ``regions``).
        fps: the output rate; default the first motion's.

    Returns:
        ``(fps, n_frames, [{"head": (T, 3) | None, "hands": (T, 12) | None}, ...])``.
    """
    from torchgesture.features import resample

    if not motions:
        raise ValueError("no motion to render")
    fps = float(fps or motions[0].fps)
    regions = []
    for m in motions:
        r = {}
        for name in ("head", "hands"):
            x = m.regions.get(name)
            r[name] = None if x is None else resample(torch.as_tensor(x, dtype=torch.float32), m.fps, fps)
        if r["head"] is None and r["hands"] is None:
            raise FormatError(getattr(m, "source", None) or m.name, "the motion has neither a head nor a hands region")
        regions.append(r)
    n_frames = max(next(x for x in r.values() if x is not None).shape[0] for r in regions)
    for r in regions:
        for name, x in r.items():
            if x is not None and x.shape[0] < n_frames:
                r[name] = torch.cat([x, x[-1:].expand(n_frames - x.shape[0], -1)])
    return fps, n_frames, regions


def _panel_frames(renderer, regions: dict, n_frames: int) -> Iterable[np.ndarray]:
    return renderer.render_regions(regions["head"], regions["hands"], n_frames=n_frames)


def render_video(out: str | os.PathLike, motions: Sequence, audio: str | os.PathLike | None = None,
                 labels: Sequence[Span] | str | os.PathLike | None = None, size: tuple[int, int] = (640, 480),
                 fps: float | None = None, titles: Sequence[str] | None = None, caption: bool = True,
                 renderer_options: dict | None = None, crf: int = 20, preset: str = "veryfast",
                 progress: bool = True) -> Path:
    """Render one motion, or two side by side, to an MP4 with optional speech and captions.

    Args:
        out: the ``.mp4`` to write (atomically).
        motions: one or two sessions (e.g. recorded and synthesized); two are rendered side by
            side, each panel ``size`` large.
        audio: speech to mux in (aligned at t = 0).
        labels: detections (or constraint spans) as :class:`~torchgesture.io.Span` or a CSV
            path (:func:`read_detections`); each panel shows the spans of its session's name (a
            file naming a single other session is shown on the first panel).
        size: ``(width, height)`` of each panel.
        fps: output frame rate; motions are resampled to it (default: the first motion's).
        titles: panel titles (default: the session names).
        caption: draw the caption strip (title, active label and score, time).
        renderer_options: extra :class:`~render.scene.Renderer` arguments (camera, character, antialias...).
        progress: show a tqdm progress bar.

    Returns:
        The path written.
    """
    from tqdm.auto import tqdm

    from .scene import Renderer

    if not 1 <= len(motions) <= 2:
        raise ValueError(f"render one motion or two side by side, got {len(motions)}")
    fps, n_frames, regions = prepare_motions(motions, fps)
    if n_frames == 0:
        raise ValueError("the motion has no frames")
    per_panel, titles = _panel_labels(motions, labels, titles, fps, n_frames)
    width, height = (int(s) for s in size)
    with Renderer(size=(width, height), **(renderer_options or {})) as renderer, \
            VideoWriter(out, fps, (width * len(motions), height), audio=audio, crf=crf, preset=preset) as writer, \
            tqdm(total=n_frames, unit="frame", desc=Path(out).name, disable=not progress) as bar:
        streams = [iter(_panel_frames(renderer, r, n_frames)) for r in regions]
        for i in range(n_frames):
            panels = [next(s) for s in streams]
            if caption:
                for k, panel in enumerate(panels):
                    draw_caption(panel, Caption(titles[k], per_panel[k][i], i / fps))
            writer.write(panels[0] if len(panels) == 1 else np.concatenate(panels, axis=1))
            bar.update(1)
    return Path(out)


def _panel_labels(motions: Sequence, labels, titles, fps: float, n_frames: int) -> tuple[list, list[str]]:
    """Per panel: the label active at each frame (from a detections CSV or spans) and its title."""
    spans = read_csv(labels) if isinstance(labels, (str, os.PathLike)) else list(labels or [])
    names = [m.name for m in motions]
    per_panel = [frame_labels(s, fps, n_frames) for s in _spans_for(spans, names)]
    return per_panel, list(titles) if titles is not None else names


def contact_sheet(out: str | os.PathLike, motions: Sequence, grid: tuple[int, int] = (4, 3),
                  size: tuple[int, int] = (320, 240), labels: Sequence[Span] | str | os.PathLike | None = None,
                  fps: float | None = None, titles: Sequence[str] | None = None,
                  renderer_options: dict | None = None, colors: int | None = 256) -> Path:
    """A PNG grid of ``cols × rows`` evenly spaced frames, each captioned with its time (and label).

    Args:
        out: the ``.png`` to write (atomically).
        motions: one session, or two (each cell then shows both side by side).
        grid: ``(columns, rows)``.
        size: ``(width, height)`` of one rendering.
        colors: quantise to this many colours to keep the PNG small (None: full RGB).

    Returns:
        The path written.
    """
    from PIL import Image

    from .scene import Renderer

    cols, rows = grid
    if cols < 1 or rows < 1:
        raise ValueError(f"grid must be at least 1x1, got {cols}x{rows}")
    fps, n_frames, regions = prepare_motions(motions, fps)
    if n_frames == 0:
        raise ValueError("the motion has no frames")
    per_panel, titles = _panel_labels(motions, labels, titles, fps, n_frames)
    count = cols * rows
    picks = np.unique(np.round(np.linspace(0, n_frames - 1, count)).astype(int)) if n_frames > 1 else np.zeros(1, int)
    width, height = (int(s) for s in size)
    cell_w = width * len(motions)
    sheet = np.full((rows * height, cols * cell_w, 3), 255, np.uint8)
    with Renderer(size=(width, height), **(renderer_options or {})) as renderer:
        for k, r in enumerate(regions):
            rot = renderer.pose(r["head"], r["hands"], n_frames=n_frames)[torch.as_tensor(picks)]
            for cell, (i, frame) in enumerate(zip(picks, renderer.render_rotations(rot))):
                draw_caption(frame, Caption(titles[k] if cell == 0 else "", per_panel[k][i], i / fps))
                y, x = divmod(cell, cols)
                sheet[y * height:(y + 1) * height, x * cell_w + k * width:x * cell_w + (k + 1) * width] = frame
    image = Image.fromarray(sheet)
    if colors:
        image = image.quantize(colors=colors, method=Image.Quantize.FASTOCTREE)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        image.save(tmp, format="PNG", optimize=True)
    return out
