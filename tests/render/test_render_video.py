"""MP4 encoding with speech, padding, side-by-side, captions, contact sheets and the CLI."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import wave

from torchgesture.errors import FormatError
from torchgesture.io import Session, Span


def decode(path):
    """``(frames, video stream info, audio seconds or None)`` of an MP4."""
    import av

    with av.open(str(path)) as c:
        v = c.streams.video[0]
        info = {"fps": float(v.average_rate), "width": v.width, "height": v.height,
                "start": float(v.start_time * v.time_base)}
        audio = None
        if c.streams.audio:
            a = c.streams.audio[0]
            audio = (float(a.start_time * a.time_base), float(a.duration * a.time_base))
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    return frames, info, audio


def session(name: str, n_frames: int, fps: float = 30.0, regions=("head", "hands")) -> Session:
    motion = wave(n_frames, fps)
    return Session(name, fps, {k: motion[k] for k in regions})


SMALL = (96, 72)


def test_video_with_longer_audio_holds_the_last_frame(gl, make_wav, tmp_path):
    from render.video import render_video

    out = render_video(tmp_path / "a.mp4", [session("take", 30)], audio=make_wav(1.5), size=SMALL, progress=False)
    frames, info, audio = decode(out)
    assert info["fps"] == 30 and (info["width"], info["height"]) == SMALL and info["start"] == 0
    assert abs(len(frames) - 45) <= 1  # fps × duration of the audio
    assert audio[0] == 0 and abs(audio[1] - 1.5) < 0.05
    assert np.abs(frames[-1].astype(int) - frames[31].astype(int)).max() < 12  # the held last pose
    assert not list(tmp_path.glob(".*tmp"))


def test_video_with_shorter_audio_is_padded_with_silence(gl, make_wav, tmp_path):
    from render.video import render_video

    out = render_video(tmp_path / "b.mp4", [session("take", 30, fps=25)], audio=make_wav(0.4, rate=22050),
                       size=SMALL, caption=False, progress=False)
    frames, info, audio = decode(out)
    assert info["fps"] == 25 and abs(len(frames) - 30) <= 1
    assert abs(audio[1] - 1.2) < 0.05


def test_audio_at_an_unusual_rate_is_resampled(gl, make_wav, tmp_path):
    from render.video import render_video

    out = render_video(tmp_path / "c.mp4", [session("take", 15)], audio=make_wav(0.5, rate=20000),
                       size=SMALL, progress=False)
    _, _, audio = decode(out)
    assert abs(audio[1] - 0.5) < 0.05


def test_side_by_side_and_fps_resampling(gl, tmp_path):
    from render.video import render_video

    a, b = session("rec", 30), session("syn", 20, regions=("head",))
    b.regions["head"] = -b.regions["head"]
    out = render_video(tmp_path / "s.mp4", [a, b], size=SMALL, fps=15, caption=False, progress=False)
    frames, info, _ = decode(out)
    assert (info["width"], info["height"]) == (2 * SMALL[0], SMALL[1]) and info["fps"] == 15
    assert len(frames) == 15  # 1 s of the longer motion at 15 fps

    def panel_difference(f):  # mean absolute difference of the two panels (H.264 blurs single pixels)
        return np.abs(f[:, :SMALL[0]].astype(int) - f[:, SMALL[0]:].astype(int)).mean()

    assert panel_difference(frames[5]) > 3
    same = render_video(tmp_path / "t.mp4", [a, a], size=SMALL, caption=False, progress=False)
    assert panel_difference(decode(same)[0][10]) < 1


def test_caption_shows_the_label_active_at_each_frame(gl, tmp_path):
    from render.video import render_video

    labels = tmp_path / "det.csv"
    labels.write_text("session,start,end,label,score\ntake,0.2,0.5,nod,0.91\nother,0.0,1.0,shake,0.5\n")
    out = render_video(tmp_path / "l.mp4", [session("take", 30)], labels=labels, size=(160, 120), progress=False)
    frames, _, _ = decode(out)

    def red_band(f):  # the label band: saturated red in the caption strip
        strip = f[-9:].astype(int)
        return ((strip[..., 0] > 130) & (strip[..., 1] < 80) & (strip[..., 2] < 90)).sum()

    shown = [red_band(f) > 20 for f in frames]
    assert shown == [6 <= i < 15 for i in range(30)]


def test_frame_labels():
    from render.video import frame_labels

    spans = [Span(0.0, 0.2, "a", score=0.5), Span(0.1, 0.3, "b", score=0.9), Span(0.25, 0.4, "c")]
    assert frame_labels(spans, fps=10, n_frames=5) == ["a 0.50", "b 0.90 | a 0.50", "b 0.90", "c", ""]
    assert frame_labels([Span(5.0, 6.0, "late")], fps=10, n_frames=3) == ["", "", ""]


def test_contact_sheet(gl, tmp_path):
    from PIL import Image

    from render.video import contact_sheet

    out = contact_sheet(tmp_path / "sheet.png", [session("take", 40)], grid=(3, 2), size=(80, 60))
    image = Image.open(out)
    assert image.size == (240, 120)
    cells = np.asarray(image.convert("RGB")).reshape(2, 60, 3, 80, 3).transpose(0, 2, 1, 3, 4).reshape(6, 60, 80, 3)
    assert all(np.abs(cells[0].astype(int) - c.astype(int)).max() > 40 for c in cells[1:])  # different poses
    pair = contact_sheet(tmp_path / "pair.png", [session("a", 40), session("b", 40)], grid=(2, 1), size=(80, 60), colors=None)
    assert Image.open(pair).size == (320, 60)


def test_writer_is_atomic_and_validates(gl, tmp_path):
    from render.video import VideoWriter

    with pytest.raises(ValueError, match="even"):
        VideoWriter(tmp_path / "odd.mp4", 30, (95, 72))
    with pytest.raises(FormatError, match="no such audio"):
        VideoWriter(tmp_path / "x.mp4", 30, SMALL, audio=tmp_path / "missing.wav")
    with pytest.raises(ValueError, match="frames must be"):
        with VideoWriter(tmp_path / "bad.mp4", 30, SMALL) as w:
            w.write(np.zeros((10, 10, 3), np.uint8))
    target = tmp_path / "keep.mp4"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="stop"):
        with VideoWriter(target, 30, SMALL) as w:
            w.write(np.zeros((SMALL[1], SMALL[0], 3), np.uint8))
            raise RuntimeError("stop")
    assert target.read_bytes() == b"old"  # untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.mp4"]  # no temporary files left


@pytest.mark.parametrize("threaded", [True, False])
def test_writer_streams_frames(gl, tmp_path, threaded):
    from render.video import VideoWriter

    with VideoWriter(tmp_path / "w.mp4", 29.97, SMALL, threaded=threaded) as w:
        for i in range(12):
            w.write(np.full((SMALL[1], SMALL[0], 3), i * 20, np.uint8))
    frames, info, audio = decode(tmp_path / "w.mp4")
    assert len(frames) == 12 and audio is None and abs(info["fps"] - 29.97) < 1e-3
    assert abs(int(frames[6].mean()) - 120) <= 3


def test_a_motion_without_regions_is_refused(gl, tmp_path):
    from render.video import render_video

    with pytest.raises(ValueError, match="one motion or two"):
        render_video(tmp_path / "x.mp4", [], size=SMALL)
    with pytest.raises(ValueError, match="no frames"):
        render_video(tmp_path / "x.mp4", [Session("empty", 30.0, {"head": torch.zeros(0, 3)})], size=SMALL)


def test_encoder_thread_errors_reach_the_caller(gl, tmp_path):
    from render.video import VideoWriter

    w = VideoWriter(tmp_path / "e.mp4", 30, SMALL)
    encode, calls = w._encode, []

    def failing(frame):
        calls.append(1)
        if len(calls) == 3:
            raise OSError("disk full")
        encode(frame)

    w._encode = failing
    with pytest.raises(OSError, match="disk full"):
        with w:
            for _ in range(40):
                w.write(np.zeros((SMALL[1], SMALL[0], 3), np.uint8))
    assert list(tmp_path.iterdir()) == []
