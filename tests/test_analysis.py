"""Gestures across discourse functions: counting rule, permutation tests, plots, tables and report."""
from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from torchgesture import analysis
from torchgesture.analysis import (
    DISTRIBUTION_COLUMNS, NULLS, PAPER_FUNCTIONS, REGION_GESTURES, abbreviate, association_test,
    benjamini_hochberg, canonical_function, gesture_distribution, plot_distribution, write_association_csv,
    write_distribution_csv,
)
from torchgesture.io import Span

S = "s"


def det(start, end, label, score=1.0, session=S):
    return Span(start, end, label, session, score)


def dis(start, end, label, session=S):
    return Span(start, end, label, session)


# ---------------------------------------------------------------------------- labels


def test_paper_abbreviations_cover_the_synthetic_labels():
    from torchgesture.datasets.synthetic import DISCOURSE_FUNCTIONS

    assert [abbreviate(f) for f in DISCOURSE_FUNCTIONS] == [a for _, a, _ in PAPER_FUNCTIONS]
    assert {canonical_function(f.upper()) for f in DISCOURSE_FUNCTIONS} == set(DISCOURSE_FUNCTIONS)


@pytest.mark.parametrize("label, expected", [
    ("Negation", "Neg"), ("AFFIRMATION", "Aff"), ("Information", "Inf"), ("I-deictic", "Ixx"),
    ("you deictic", "You"), ("Other-deictic", "Other"), ("suggest", "Sug"), ("Ord", "Ord"),
    ("other", "other"), ("Small talk", "Small talk"),
])
def test_abbreviate_is_case_insensitive_and_keeps_unknown_labels(label, expected):
    assert abbreviate(label) == expected


# ---------------------------------------------------------------------------- counting rule


def test_counts_follow_the_paper_rule():
    detections = [
        det(0.0, 1.0, "nod", 0.2),
        det(0.5, 1.5, "shake", 0.9),    # overlaps the nod and wins its frames (higher score)
        det(3.0, 4.0, "so_what", 5.0),  # another region: ignored for the head
        det(6.0, 7.0, "shake", None),   # no score: loses against any scored gesture
        det(6.5, 7.5, "nod", 0.1),
    ]
    discourse = [dis(0.0, 2.0, "Question"), dis(1.0, 3.0, "question"),  # one function: merged, not double counted
                 dis(6.0, 8.0, "negation"), dis(7.0, 8.0, "affirmation"),  # overlapping functions both count
                 dis(9.0, 12.0, "negation")]  # clipped at the session end (10 s)
    d = gesture_distribution(detections, discourse, "head", {S: 10.0}, fps=10)
    assert d.functions == ("negation", "affirmation", "question")
    assert d.gestures == ("shake", "nod", "Other-head")
    counts = dict(zip(d.functions, d.counts.tolist()))
    assert counts["question"] == [10, 5, 15]
    assert counts["negation"] == [5, 10, 5 + 10]
    assert counts["affirmation"] == [0, 5, 5]
    np.testing.assert_allclose(d.fractions.sum(1), 1.0)
    assert d.overall.tolist() == [15, 15, 70]


def test_equal_scores_keep_the_detection_listed_first():
    a = gesture_distribution([det(0, 2, "nod"), det(1, 3, "shake")], [dis(0, 4, "small")], "head", fps=10)
    b = gesture_distribution([det(1, 3, "shake"), det(0, 2, "nod")], [dis(0, 4, "small")], "head", fps=10)
    assert a.counts.tolist() == [[10, 20, 10]] and b.counts.tolist() == [[20, 10, 10]]


def test_sessions_are_kept_apart_and_empty_sessions_count():
    detections = [det(0, 1, "to_fro", session="a")]
    discourse = [dis(0, 1, "inform", session="a"), dis(0, 1, "inform", session="b")]
    d = gesture_distribution(detections, discourse, "hands", {"a": 2.0, "b": 2.0, "c": 5.0}, fps=10)
    assert d.gestures[-1] == "Other-hand"
    assert d.counts.tolist() == [[0, 10, 0, 10]]
    assert d.overall.sum() == 90  # session c has no span but its frames count in the baseline


def test_frame_rate_only_changes_the_resolution():
    rng = np.random.default_rng(3)
    starts = np.sort(rng.uniform(0, 100, 30))
    detections = [det(s, s + rng.uniform(0.3, 1.5), rng.choice(["shake", "nod"]), rng.random()) for s in starts]
    edges = np.cumsum(rng.uniform(1, 5, 40))
    discourse = [dis(a, b, rng.choice(["negation", "question"])) for a, b in zip(edges, edges[1:]) if b < 100]
    coarse = gesture_distribution(detections, discourse, "head", {S: 100.0}, fps=30)
    fine = gesture_distribution(detections, discourse, "head", {S: 100.0}, fps=1000)
    assert coarse.functions == fine.functions
    np.testing.assert_allclose(coarse.fractions, fine.fractions, atol=0.02)


def test_durations_default_to_the_last_span():
    d = gesture_distribution([det(0, 1, "nod")], [dis(2, 4, "order")], "head", fps=10)
    assert d.overall.sum() == 40


@pytest.mark.parametrize("kwargs, match", [
    ({"region": "legs"}, "unknown region"),
    ({"fps": 0}, "fps"),
    ({"durations": {"other": 5.0}}, "without a duration"),
    ({"discourse": [dis(20, 30, "order")], "durations": {S: 10.0}}, "no discourse-function span"),
    ({"detections": [det(2, 1, "nod")]}, "start < end"),
    ({"gestures": ["nod", "nod"]}, "distinct"),
])
def test_bad_input_raises(kwargs, match):
    args = {"detections": [det(0, 1, "nod")], "discourse": [dis(0, 2, "order")], "region": "head",
            "durations": {S: 5.0}, **kwargs}
    with pytest.raises(ValueError, match=match):
        gesture_distribution(**args)


@pytest.mark.parametrize("kwargs, match", [({"null": "bootstrap"}, "unknown null"), ({"n_permutations": 0}, "positive")])
def test_bad_test_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        association_test([det(0, 1, "nod")], [dis(0, 2, "order")], "head", **kwargs)


def test_custom_gestures_and_region():
    d = gesture_distribution([det(0, 1, "tilt"), det(2, 3, "nod")], [dis(0, 4, "joke")], "torso", gestures=["tilt"], fps=10)
    assert d.gestures == ("tilt", "Other-torso") and d.counts.tolist() == [[10, 30]]


# ---------------------------------------------------------------------------- permutations


def _random_session(rng, name, duration=120.0, labels=("negation", "affirmation", "question", "statement")):
    edges = np.cumsum(rng.uniform(2, 8, 60))
    edges = edges[edges < duration]
    discourse = [dis(a, b, rng.choice(labels), name) for a, b in zip(edges, edges[1:])]
    detections, t = [], rng.uniform(0, 5)
    while t < duration - 3:
        length = rng.uniform(0.5, 2.0)
        detections.append(det(t, t + length, rng.choice(["shake", "nod"]), rng.random(), name))
        t += length + rng.exponential(6)
    return detections, discourse


def _random_corpus(seed, n_sessions=3):
    rng = np.random.default_rng(seed)
    detections, discourse = [], []
    for j in range(n_sessions):
        a, b = _random_session(rng, f"s{j}")
        detections += a
        discourse += b
    return detections, discourse, {f"s{j}": 120.0 for j in range(n_sessions)}


def test_shift_tables_match_explicit_rolls():
    detections, discourse, durations = _random_corpus(0)
    t = analysis._tracks(detections, discourse, "head", durations, 10.0, None)
    tables = analysis._shift_tables(t, np.random.default_rng(5), 7)
    shifts = np.random.default_rng(5).integers(0, [len(tr) for tr in t.track], size=(7, len(t.track)))
    for p in range(7):
        rolled = [np.roll(tr, s) for tr, s in zip(t.track, shifts[p])]
        expected = np.zeros_like(tables[p])
        for j, f, a, b in zip(t.span_session, t.span_function, t.span_start, t.span_end):
            expected[f] += np.bincount(rolled[j][a:b], minlength=expected.shape[1])
        np.testing.assert_array_equal(tables[p], expected)


def test_label_tables_permute_within_sessions():
    detections, discourse, durations = _random_corpus(1)
    t = analysis._tracks(detections, discourse, "head", durations, 10.0, None)
    tables = analysis._label_tables(t, np.random.default_rng(0), 20)
    # the gesture frames inside discourse spans are unchanged, only their functions move
    np.testing.assert_array_equal(tables.sum(1), np.broadcast_to(t.table().sum(0), tables.sum(1).shape))
    assert len({tuple(x.ravel()) for x in tables}) > 1
    # one function per session: shuffling within sessions changes nothing
    for j in np.unique(t.span_session):
        t.span_function[t.span_session == j] = j % len(t.functions)
    same = analysis._label_tables(t, np.random.default_rng(0), 5)
    assert (same == t.table()).all()


def test_permutation_test_is_seeded():
    detections, discourse, durations = _random_corpus(2)
    a = association_test(detections, discourse, "head", durations, fps=20, n_permutations=99, seed=4)
    b = association_test(detections, discourse, "head", durations, fps=20, n_permutations=99, seed=4, chunk=7)
    assert a.p_value == b.p_value and np.array_equal(a.p_cells, b.p_cells, equal_nan=True)
    assert 1 / 100 <= a.p_value <= 1
    assert a.enrichment.shape == a.z.shape == a.q_cells.shape == (len(a.distribution.functions), 2)
    assert (np.nan_to_num(a.q_cells) >= np.nan_to_num(a.p_cells)).all()


@pytest.mark.parametrize("null", NULLS)
def test_permutation_p_values_are_calibrated_where_frame_chi_square_is_not(null):
    """Under independence, the permutation p-value is about uniform; the frame-level chi-square is not."""
    from scipy.stats import chi2_contingency

    p_perm, p_naive = [], []
    for seed in range(30):
        detections, discourse, durations = _random_corpus(seed)
        res = association_test(detections, discourse, "head", durations, fps=10, n_permutations=99, null=null, seed=seed)
        p_perm.append(res.p_value)
        p_naive.append(chi2_contingency(res.distribution.counts)[1])
    assert np.mean(np.array(p_perm) < 0.1) <= 0.25
    assert np.mean(np.array(p_perm) > 0.5) >= 0.3
    assert np.mean(np.array(p_naive) < 0.05) >= 0.8  # frames are autocorrelated: anti-conservative


def test_benjamini_hochberg_matches_scipy():
    from scipy.stats import false_discovery_control

    p = np.random.default_rng(0).uniform(0, 0.2, (4, 5)) ** 2
    np.testing.assert_allclose(benjamini_hochberg(p), false_discovery_control(p.ravel()).reshape(4, 5))
    with_nan = p.copy()
    with_nan[0, 0] = np.nan
    q = benjamini_hochberg(with_nan)
    assert math.isnan(q[0, 0])
    np.testing.assert_allclose(q.ravel()[1:], false_discovery_control(p.ravel()[1:]))


# ---------------------------------------------------------------------------- the synthetic corpus


def _truth_as_detections(corpus):
    return [Span(s.start, s.end, s.label, s.session, 1.0) for s in corpus.truth]


@pytest.fixture(scope="module")
def synthetic():
    """30 minutes with the planted relation and the same corpus without it (same speech and labels)."""
    from torchgesture.datasets.synthetic import generate_corpus

    out = {}
    for strength in (1.0, 0.0):
        c = generate_corpus(30, seed=0, audio=False, relation_strength=strength, examples_per_gesture=2)
        out[strength] = (_truth_as_detections(c), c.discourse, {s.name: s.duration for s in c.sessions})
    return out


@pytest.mark.parametrize("region", ["head", "hands"])
def test_planted_relations_are_recovered(synthetic, region):
    from torchgesture.datasets.synthetic import PLANTED_RELATIONS

    res = association_test(*synthetic[1.0][:2], region, synthetic[1.0][2], n_permutations=999)
    assert res.p_value <= 0.01
    over = [c for c in res.significant() if c.direction == "over"]
    assert over, "no over-represented cell"
    # every over-represented cell found is a planted one
    assert all(PLANTED_RELATIONS[c.gesture].get(c.function, 1.0) > 1 for c in over), over
    if region == "head":
        for function, gesture in (("negation", "shake"), ("affirmation", "nod")):
            cell = res.cell(function, gesture)
            assert cell.enrichment > 1.5 and cell.q < 0.05 and cell.z > 2
        assert res.cell("affirmation", "shake").enrichment < 0.5  # planted 0.25
        fractions = dict(zip(res.distribution.functions, res.distribution.fractions[:, 0]))
        assert fractions["negation"] > 2 * fractions["affirmation"]  # the paper's shake contrast


@pytest.mark.parametrize("region, null", [("head", "shift"), ("hands", "shift"), ("head", "labels")])
def test_no_planted_relation_shows_none(synthetic, region, null):
    res = association_test(*synthetic[0.0][:2], region, synthetic[0.0][2], n_permutations=499, null=null)
    assert res.p_value > 0.05
    assert res.significant() == []


def test_label_shuffle_null_recovers_the_relation_too(synthetic):
    res = association_test(*synthetic[1.0][:2], "head", synthetic[1.0][2], n_permutations=499, null="labels")
    assert res.p_value <= 0.01 and res.cell("negation", "shake").q < 0.05


# ---------------------------------------------------------------------------- plots and tables


@pytest.fixture(scope="module")
def small_test():
    detections, discourse, durations = _random_corpus(7, n_sessions=5)
    detections += [det(s.start, s.end, "shake", 2.0, s.session) for s in discourse if s.label == "negation"]
    return association_test(detections, discourse, "head", durations, fps=10, n_permutations=199)


def test_plot_has_one_bar_per_cell_and_marks_significant_cells(small_test, tmp_path):
    d = small_test.distribution
    path = tmp_path / "head.png"
    fig = plot_distribution(d, small_test, path=path)
    ax = fig.axes[0]
    assert len(ax.patches) == len(d.functions) * len(d.gestures)
    assert [t.get_text() for t in ax.get_xticklabels()] == list(d.abbreviations)
    n_marked = sum(len(line.get_xdata()) for line in ax.lines)
    assert n_marked == int((small_test.q_cells < 0.05).sum()) >= 1
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size < 100_000
    assert len(plot_distribution(d, show_other=False).axes[0].patches) == len(d.functions) * 2


def test_distribution_csv_round_trips(small_test, tmp_path):
    d = small_test.distribution
    write_distribution_csv(tmp_path / "head.csv", d, small_test)
    with open(tmp_path / "head.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == DISTRIBUTION_COLUMNS
    assert len(rows) == len(d.functions) * len(d.gestures)
    for i, f in enumerate(d.functions):
        mine = [r for r in rows if r["function"] == f]
        assert sum(float(r["fraction"]) for r in mine) == pytest.approx(1.0, abs=1e-5)
        assert [int(r["frames"]) for r in mine] == d.counts[i].tolist()
    assert all(r["q"] == "" for r in rows if r["gesture"] == "Other-head")
    write_association_csv(tmp_path / "assoc.csv", [small_test])
    with open(tmp_path / "assoc.csv", newline="") as f:
        (row,) = csv.DictReader(f)
    assert float(row["p_value"]) == pytest.approx(small_test.p_value, rel=1e-5) and row["null"] == "shift"


def test_html_report_is_self_contained(small_test, tmp_path):
    from torchgesture.report import Thumbnail, html_report, write_report

    png = tmp_path / "thumb.png"
    plot_distribution(small_test.distribution, path=png, size=(2, 1))
    detections = [det(0, 1, "shake", 0.5, "s0"), det(2, 3, "nod", 0.7, "s1")]
    html = html_report(detections, [small_test], thumbnails=[Thumbnail(detections[0], png)],
                       thumbnail_note="one skipped", parameters={"corpus": "<demo>"}, title="T & T")
    assert "T &amp; T" in html and "&lt;demo&gt;" in html and "one skipped" in html
    assert html.count("data:image/png;base64,") == 2  # the plotted figure and the thumbnail
    assert "http" not in html.replace('charset="utf-8"', "") and "<link" not in html and "<script" not in html
    sig = small_test.significant()
    assert sig and f"{sig[0].q:.4g}" in html
    path = write_report(tmp_path / "out" / "report.html", html)
    assert path.read_text(encoding="utf-8") == html


def test_count_table_orders_the_paper_gestures_first():
    from torchgesture.report import count_table

    sessions, gestures, counts = count_table([det(0, 1, "wave", session="b"), det(0, 1, "regress", session="a"),
                                              det(1, 2, "shake", session="a")], sessions=["a", "b", "c"])
    assert sessions == ["a", "b", "c"] and gestures == ["shake", "regress", "wave"]
    assert counts.tolist() == [[1, 1, 0], [0, 0, 1], [0, 0, 0]]


def test_region_gestures_cover_the_paper():
    assert REGION_GESTURES == {"head": ("shake", "nod"), "hands": ("so_what", "to_fro", "regress")}
