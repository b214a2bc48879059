"""Precision / recall / F with the overlap rule, the Table-2 report and the detection writers."""
from __future__ import annotations

import csv

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from torchgesture.evaluate import (
    PRF, Report, ReportRow, f_score, gesture_report, match_spans, overlap_matrix, pr_curve, precision_recall_f,
    write_detections,
)
from torchgesture.io import Span
from torchgesture.io.annotations import read_annotations, read_csv


def nod(a, b, session="s", score=None, label="nod"):
    return Span(a, b, label, session, score)


def test_f_score_and_empty_conventions():
    assert f_score(0.0, 0.0) == 0.0 and f_score(1.0, 1.0) == 1.0
    assert f_score(0.5, 1.0) == pytest.approx(2 / 3)
    nothing = precision_recall_f([], [])
    assert (nothing.precision, nothing.recall, nothing.f) == (1.0, 1.0, 1.0)
    missed = precision_recall_f([], [nod(0, 1)])
    assert (missed.precision, missed.recall, missed.f, missed.fn) == (1.0, 0.0, 0.0, 1)
    spurious = precision_recall_f([nod(0, 1)], [])
    assert (spurious.precision, spurious.recall, spurious.f, spurious.fp) == (0.0, 1.0, 0.0, 1)


def test_overlap_rule_counts_each_side():
    # one detection over two truths: one TP, both truths found
    one_two = precision_recall_f([nod(0, 10)], [nod(1, 2), nod(5, 6)])
    assert (one_two.tp, one_two.found, one_two.precision, one_two.recall) == (1, 2, 1.0, 1.0)
    # two detections over one truth: two TPs, one truth found
    two_one = precision_recall_f([nod(0, 2), nod(3, 5)], [nod(1, 4)])
    assert (two_one.tp, two_one.found, two_one.precision, two_one.recall) == (2, 1, 1.0, 1.0)
    # the strict rule gives each a single match
    assert precision_recall_f([nod(0, 10)], [nod(1, 2), nod(5, 6)], rule="one_to_one").recall == 0.5
    assert precision_recall_f([nod(0, 2), nod(3, 5)], [nod(1, 4)], rule="one_to_one").precision == 0.5


def test_overlap_needs_shared_time_session_and_label():
    adj = overlap_matrix([nod(0, 1)], [nod(1, 2), nod(0.5, 2, "other"), nod(0, 1, label="shake"), nod(0.99, 2)])
    assert adj.tolist() == [[False, False, False, True]]  # touching is not overlapping
    assert overlap_matrix([nod(0, 1, session="")], [nod(0, 1, "x")]).all()  # no session name: any session
    assert overlap_matrix([nod(0, 1)], [nod(0, 1, label="shake")], match_labels=False).all()
    # min_overlap: a fraction of the shorter span
    assert overlap_matrix([nod(0, 10)], [nod(9, 12)], min_overlap=0.3).tolist() == [[True]]
    assert overlap_matrix([nod(0, 10)], [nod(9.5, 12)], min_overlap=0.3).tolist() == [[False]]
    with pytest.raises(ValueError, match="min_overlap"):
        overlap_matrix([nod(0, 1)], [nod(0, 1)], min_overlap=1.5)
    with pytest.raises(ValueError, match="unknown rule"):
        match_spans([], [], rule="iou")


def test_one_to_one_is_a_maximum_matching():
    # greedy in order would give d0-t0 and leave t1 unmatched; the maximum matching is d0-t1, d1-t0
    det = [nod(0, 5), nod(0, 1.5)]
    tru = [nod(1, 2), nod(4, 6)]
    m = match_spans(det, tru, rule="one_to_one")
    assert m.detection_tp.tolist() == [True, True] and m.truth_found.tolist() == [True, True]


def test_label_and_session_filters():
    det = [nod(0, 1, "a"), nod(0, 1, "b"), nod(0, 1, "a", label="shake")]
    tru = [nod(0, 1, "a"), nod(5, 6, "b")]
    assert precision_recall_f(det, tru, label="nod", sessions=["a"]).f == 1.0
    p = precision_recall_f(det, tru, label="nod")
    assert (p.n_detections, p.n_truth, p.tp, p.found) == (2, 2, 1, 1)
    assert precision_recall_f(det, tru).n_detections == 3  # the shake finds no shake truth
    assert PRF.pooled([p, p]).precision == p.precision and PRF.pooled([p, p]).n_truth == 4


spans = st.lists(st.tuples(st.integers(0, 40), st.integers(1, 6), st.sampled_from(["a", "b"]),
                           st.integers(0, 5)), max_size=12)


@settings(max_examples=40, deadline=None)
@given(spans, spans, st.sampled_from(["overlap", "one_to_one"]))
def test_pr_curve_matches_brute_force(dets, truths, rule):
    det = [nod(a, a + l, s, score=float(sc)) for a, l, s, sc in dets]
    tru = [nod(a, a + l, s) for a, l, s, _ in truths]
    thresholds, prfs = pr_curve(det, tru, rule)
    assert thresholds[0] == np.inf and np.all(np.diff(thresholds) < 0)
    for t, p in zip(thresholds, prfs):
        assert p == precision_recall_f([d for d in det if d.score >= t], tru, rule=rule)


def test_pr_curve_errors_and_empty():
    with pytest.raises(ValueError, match="score"):
        pr_curve([nod(0, 1)], [])
    thresholds, prfs = pr_curve([], [nod(0, 1)])
    assert thresholds.tolist() == [np.inf] and prfs[0].recall == 0.0


def test_report_table_markdown_and_csv(tmp_path):
    det = [nod(0, 1, "t1", 0.9), nod(3, 4, "t1", 0.8), nod(0, 1, "s1", 0.7), nod(9, 10, "x", 0.9)]
    tru = [nod(0, 1, "t1"), nod(6, 7, "t1"), nod(0.5, 2, "s1")]
    rep = gesture_report(det, tru, tune_sessions=["t1"], regions={"nod": "head"}, thresholds={"nod": 0.75})
    (row,) = rep.rows
    assert (row.region, row.gesture, row.threshold, row.n_detections) == ("head", "nod", 0.75, 4)
    # searched: the sessions annotated with nods (t1, s1), not x
    assert (row.searched.n_detections, row.searched.tp) == (3, 2)
    assert (row.tune.precision, row.tune.recall) == (0.5, 0.5)
    md = rep.to_markdown().splitlines()
    assert md[0].startswith("| region | gesture |")
    assert md[2] == "| head | nod | 0.75 | 4 | 66.67 | 50.00 | 50.00 | 50.00 |"
    text = rep.to_csv(tmp_path / "r" / "table.csv")
    assert (tmp_path / "r" / "table.csv").read_text() == text
    assert list(csv.reader(text.splitlines())) == rep.table()
    # a label with neither truth nor tune sessions gets dashes
    empty = Report([ReportRow("-", "wave", None, 2, None, None)]).table()[1]
    assert empty == ["-", "wave", "-", "2", "-", "-", "-", "-"]


def test_write_detections_csv_eaf_anvil(tmp_path):
    det = [nod(0.5, 1.25, "s1", 0.9), nod(2.0, 3.0, "s1", 0.4), nod(1.0, 2.0, "s2", 0.7, label="shake")]
    (path,) = write_detections(tmp_path / "det.csv", det)
    assert read_csv(path) == sorted(det, key=lambda s: (s.session, s.start))
    eafs = write_detections(tmp_path / "elan", det, format="eaf")
    assert [p.name for p in eafs] == ["s1.eaf", "s2.eaf"]
    tiers = read_annotations(eafs[0])
    assert [(s.start, s.end) for s in tiers["nod"]] == [(0.5, 1.25), (2.0, 3.0)]
    anvils = write_detections(tmp_path / "anvil", det, format="anvil")
    back = read_annotations(anvils[1])["shake"]
    assert [(s.start, s.end, s.score) for s in back] == [(1.0, 2.0, 0.7)]
    with pytest.raises(ValueError, match="cannot tell the format"):
        write_detections(tmp_path / "det.txt", det)
    with pytest.raises(ValueError, match="unknown detection format"):
        write_detections(tmp_path / "x", det, format="textgrid")
    with pytest.raises(ValueError, match="overlapping"):
        write_detections(tmp_path / "bad", [nod(0, 2, "s1"), nod(1, 3, "s1")], format="eaf")
