"""The ``torchgesture render`` subcommand."""
from __future__ import annotations

import numpy as np
import pytest

from torchgesture.cli.__main__ import main


def test_renders_an_mp4_with_audio_and_labels(gl, make_npz, make_wav, tmp_path, capsys):
    import av

    motion = make_npz("take", n_frames=24)
    labels = tmp_path / "det.csv"
    labels.write_text("session,start,end,label,score\ntake,0.1,0.4,nod,0.8\n")
    out = tmp_path / "take.mp4"
    rc = main(["render", str(motion), "--audio", str(make_wav(1.0)), "--labels", str(labels), "--size", "96x72",
               "--no-progress", "--out", str(out)])
    assert rc == 0 and f"wrote {out}" in capsys.readouterr().out
    with av.open(str(out)) as c:
        assert c.streams.video[0].width == 96 and len(c.streams.audio) == 1
        assert abs(sum(1 for _ in c.decode(video=0)) - 30) <= 1


def test_side_by_side_with_resampling(gl, make_npz, tmp_path):
    import av

    a, b = make_npz("rec", n_frames=30), make_npz("syn", n_frames=30, regions=("head",))
    out = tmp_path / "cmp.mp4"
    assert main(["render", str(a), str(b), "--fps", "10", "--size", "64x48", "--titles", "recorded,synthesized",
                 "--no-progress", "--out", str(out)]) == 0
    with av.open(str(out)) as c:
        v = c.streams.video[0]
        assert (v.width, v.height, float(v.average_rate)) == (128, 48, 10.0)
        assert sum(1 for _ in c.decode(video=0)) == 10


def test_contact_sheet(gl, make_npz, tmp_path):
    from PIL import Image

    out = tmp_path / "sheet.png"
    assert main(["render", str(make_npz(n_frames=20)), "--grid", "2x2", "--size", "64x48", "--out", str(out)]) == 0
    assert Image.open(out).size == (128, 96)


@pytest.mark.parametrize("argv, message", [
    (["--out", "x.gif"], "must end in .mp4"),
    (["--out", "x.mp4", "--size", "63x48"], "even frame width"),
    (["--out", "x.mp4", "--titles", "a,b"], "--titles names 2 panels"),
])
def test_usage_errors(make_npz, tmp_path, capsys, argv, message):
    argv = [a if not a.startswith("x.") else str(tmp_path / a) for a in argv]
    assert main(["render", str(make_npz())] + argv) == 2
    assert message in capsys.readouterr().err


def test_bad_motion_file(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, head=np.zeros((3, 3)))
    assert main(["render", str(bad), "--out", str(tmp_path / "o.mp4")]) == 2
    assert "fps" in capsys.readouterr().err


def test_no_gl_back_end_is_explained(make_npz, tmp_path, capsys, monkeypatch):
    from render import compat

    def unavailable():
        raise compat.GLUnavailableError(compat._missing_message({"egl": "no display", "osmesa": "no library"}))

    monkeypatch.setattr(compat, "install", unavailable)
    assert main(["render", str(make_npz()), "--out", str(tmp_path / "o.mp4")]) == 2
    err = capsys.readouterr().err
    assert "no offscreen OpenGL back end" in err and "apt-get install" in err
    assert not list(tmp_path.glob("*.mp4"))


def test_missing_extra_is_explained(make_npz, tmp_path, capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "pyrender" else real(name, *a))
    assert main(["render", str(make_npz()), "--out", str(tmp_path / "o.mp4")]) == 2
    assert "pip install -e '.[render]'" in capsys.readouterr().err
