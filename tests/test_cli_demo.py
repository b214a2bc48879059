"""The README's demo command, end to end on a tiny synthetic corpus (without the video)."""
from __future__ import annotations

import csv
import json

from torchgesture.cli.__main__ import main
from torchgesture.dbn import ConstrainedDBN


def test_demo_leaves_results_a_person_can_open(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--minutes", "3", "--dbn-iter", "2", "--no-render"]) == 0
    index = (out / "index.html").read_text()
    assert "report/report.html" in index
    assert (out / "report" / "report.html").stat().st_size > 10_000
    with open(out / "table2.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert {r[1] for r in rows[1:]} >= {"nod", "shake"}
    column = rows[0].index("threshold")
    assert all(float(r[column]) > 0 for r in rows[1:])  # each gesture's decision threshold is on record
    for gesture in ("shake", "nod", "so_what", "to_fro", "regress"):
        assert (out / "detections" / f"{gesture}.csv").exists()
    assert any((out / "detections" / "elan").glob("*.eaf"))
    features = {g: json.loads((out / "detections" / f"{g}.json").read_text())["velocity"] for g in ("nod", "so_what")}
    assert features == {"nod": True, "so_what": False}  # the head's detectors see the angles' velocities too
    for name in ("head_nod", "head_none", "hands_regress"):
        assert (out / "synth" / f"{name}.npz").exists()
    head, hands = (ConstrainedDBN.load(out / f"dbn_{r}.pt") for r in ("head", "hands"))
    assert not head.deltas and head.exclusive_states == {"nod": 6, "shake": 6}  # the recipes' DBN structure
    assert not hands.deltas and set(hands.exclusive_states.values()) == {4}
