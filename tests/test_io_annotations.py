"""Annotation readers and writers: CSV, Praat TextGrid, ELAN .eaf, ANVIL .anvil."""
from __future__ import annotations

import os
import stat
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from torchgesture.errors import FormatError
from torchgesture.io.annotations import (
    atomic_path, check_spans, read_annotations, read_anvil, read_csv, read_eaf, read_session_tiers,
    read_textgrid, write_annotations, write_anvil, write_anvil_spec, write_csv, write_eaf, write_textgrid,
)
from torchgesture.io.audio import audio_info
from torchgesture.io.spans import Span


def key(spans, ms=True):
    """Comparable (start, end, label) triples, times to the millisecond."""
    return [(round(s.start, 3), round(s.end, 3), s.label) for s in spans] if ms else [(s.start, s.end, s.label) for s in spans]


TIERS = {
    "head": [Span(0.5, 1.25, "nod"), Span(2.0, 3.4567, "shake"), Span(7.001, 8.5, "nod, twice \"big\"")],
    "hands.so-what": [Span(1.1, 2.9, "so-what"), Span(4.0, 4.5, "ünïcode ✓")],
}


def write_text(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


# ----------------------------------------------------------------------------- CSV

def test_csv_round_trip_keeps_sessions_labels_and_scores(tmp_path):
    spans = [Span(0.1, 0.2, "a,b \"q\"", "s2", 0.25), Span(1.0, 2.0, "nod", "s1", None),
             Span(0.3, 0.4, "ü", "s1", -1.5)]
    write_csv(tmp_path / "det.csv", spans)
    back = read_csv(tmp_path / "det.csv")
    assert back == sorted(spans, key=lambda s: (s.session, s.start))
    assert (tmp_path / "det.csv").read_text().splitlines()[0] == "session,start,end,label,score"


def test_csv_without_scores_has_no_score_column(tmp_path):
    write_csv(tmp_path / "t.csv", [Span(1.0, 2.0, "nod", "s1")])
    assert (tmp_path / "t.csv").read_text().splitlines() == ["session,start,end,label", "s1,1.0,2.0,nod"]


def test_csv_header_any_order_case_and_extra_columns(tmp_path):
    p = write_text(tmp_path / "t.csv", "\ufeffLabel, End ,notes,Start,SESSION\nnod,2.5,x,1.5,s01\n\n shake ,4,,3,s02\n")
    assert read_csv(p) == [Span(1.5, 2.5, "nod", "s01"), Span(3.0, 4.0, "shake", "s02")]


def test_csv_empty_session_cell_takes_the_argument(tmp_path):
    p = write_text(tmp_path / "t.csv", "session,start,end,label\n,1,2,nod\ns9,3,4,nod\n")
    assert [s.session for s in read_csv(p, session="s01")] == ["s01", "s9"]
    assert [s.session for s in read_csv(p)] == ["", "s9"]


@pytest.mark.parametrize("text, line, words", [
    ("", 1, "empty file"),
    ("session,start,label\ns1,1,nod\n", 1, "missing column(s) end"),
    ("session,start,end,label,start\n", 1, "duplicated"),
    ("session,start,end,label\ns1,1,2,nod\ns1,abc,3,nod\n", 3, "start must be a number"),
    ("session,start,end,label\ns1,1,nan,nod\n", 2, "finite"),
    ("session,start,end,label\ns1,2,2,nod\n", 2, "must be after start"),
    ("session,start,end,label\ns1,3,2,nod\n", 2, "must be after start"),
    ("session,start,end,label\ns1,-1,2,nod\n", 2, ">= 0"),
    ("session,start,end,label\ns1,1,2\n", 2, "expected 4 fields"),
    ("session,start,end,label,score\ns1,1,2,nod,high\n", 2, "score must be a number"),
    ("session,start,end,label\ns1,1,2,\"nod\n", 2, "malformed CSV"),
])
def test_csv_bad_input_names_file_and_line(tmp_path, text, line, words):
    p = write_text(tmp_path / "bad.csv", text)
    with pytest.raises(FormatError) as info:
        read_csv(p)
    assert info.value.path == str(p) and info.value.line == line
    assert words in info.value.message


def test_csv_invalid_utf8_reports_line(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_bytes(b"session,start,end,label\ns1,1,2,nod\ns1,3,4,\xff\n")
    with pytest.raises(FormatError, match="UTF-8") as info:
        read_csv(p)
    assert info.value.line == 3


def test_csv_missing_file(tmp_path):
    with pytest.raises(FormatError, match="no such file"):
        read_csv(tmp_path / "nope.csv")


# ----------------------------------------------------------------------------- TextGrid

@pytest.mark.parametrize("take", ["2_scott_0_1_1", "2_scott_0_2_2", "2_scott_0_3_3", "2_scott_0_4_4"])
def test_textgrid_real_beat2(beat2, take):
    tiers = read_textgrid(beat2 / f"{take}.TextGrid")
    assert list(tiers) == ["words", "phones"]
    words, phones = tiers["words"], tiers["phones"]
    duration = audio_info(beat2 / f"{take}.wav").duration
    # ~3 words per second of monologue; phones outnumber words.
    assert 2 * duration < len(words) < 5 * duration
    assert len(phones) > 2 * len(words)
    for spans in (words, phones):
        assert all(s.session == take and s.label and s.label == s.label.strip() for s in spans)
        assert all(0 <= s.start < s.end <= duration + 1e-3 for s in spans)
        assert all(a.end <= b.start + 1e-9 for a, b in zip(spans, spans[1:])), "sorted and non-overlapping"
    assert all(w.label.isascii() for w in words) and any(w.label == "the" for w in words)


def test_textgrid_round_trip(tmp_path):
    p = tmp_path / "s01.TextGrid"
    write_textgrid(p, TIERS, duration=10.0)
    back = read_textgrid(p)
    assert list(back) == list(TIERS)
    for name in TIERS:
        assert key(back[name]) == key(sorted(TIERS[name], key=lambda s: s.start))
        assert all(s.session == "s01" for s in back[name])
    assert "xmax = 10" in p.read_text()


def test_textgrid_short_format_and_point_tier(tmp_path):
    from praatio import textgrid

    tg = textgrid.Textgrid(0, 5)
    tg.addTier(textgrid.IntervalTier("gesture", [(1.0, 2.0, "nod"), (3.0, 4.5, "shake")], 0, 5))
    tg.addTier(textgrid.PointTier("beats", [(1.5, "b")], 0, 5))
    tg.save(str(tmp_path / "short.TextGrid"), format="short_textgrid", includeBlankSpaces=True)
    with pytest.warns(UserWarning, match="point tier 'beats' skipped"):
        tiers = read_textgrid(tmp_path / "short.TextGrid", session="x")
    assert list(tiers) == ["gesture"]
    assert tiers["gesture"] == [Span(1.0, 2.0, "nod", "x"), Span(3.0, 4.5, "shake", "x")]


LONG_TG = """File type = "ooTextFile"
Object class = "TextGrid"

xmin = 0
xmax = 3
tiers? <exists>
size = 1
item []:
    item [1]:
        class = "IntervalTier"
        name = "words"
        xmin = 0
        xmax = 3
        intervals: size = 3
        intervals [1]:
            xmin = 0
            xmax = 1
            text = "a"
        intervals [2]:
            xmin = {start}
            xmax = {end}
            text = "b"
        intervals [3]:
            xmin = 2
            xmax = 3
            text = ""
"""


@pytest.mark.parametrize("start, end, words", [
    ("1.5", "1.2", "ends (1.2) before it starts (1.5)"),
    ("0.5", "2", "before the previous interval ends"),
    ("1", "3.5", "outside its tier"),
])
def test_textgrid_bad_intervals_report_their_line(tmp_path, start, end, words):
    p = write_text(tmp_path / "bad.TextGrid", LONG_TG.format(start=start, end=end))
    with pytest.raises(FormatError) as info:
        read_textgrid(p)
    assert words in info.value.message and info.value.path == str(p)
    assert info.value.line == 19  # "intervals [2]:"


@pytest.mark.parametrize("content", [
    b"this is not a textgrid\n",
    LONG_TG.format(start="1", end="abc").encode(),
    b'File type = "ooTextFile"\nObject class = "TextGrid"\n\nxmin = 0\n',
    b"ooBinaryFile\x08TextGrid\x00\x00",
])
def test_textgrid_unreadable_files(tmp_path, content):
    p = tmp_path / "bad.TextGrid"
    p.write_bytes(content)
    with pytest.raises(FormatError) as info:
        read_textgrid(p)
    assert info.value.path == str(p)


def test_textgrid_utf16_as_praat_writes_it(tmp_path):
    p = tmp_path / "u.TextGrid"
    p.write_text(LONG_TG.format(start="1", end="2").replace('"b"', '"héllo"'), encoding="utf-16")
    assert key(read_textgrid(p)["words"]) == [(0.0, 1.0, "a"), (1.0, 2.0, "héllo")]


def test_textgrid_writer_rejects_what_it_cannot_hold(tmp_path):
    p = tmp_path / "x.TextGrid"
    with pytest.raises(ValueError, match="overlapping"):
        write_textgrid(p, {"t": [Span(0, 2, "a"), Span(1, 3, "b")]})
    with pytest.raises(ValueError, match="empty labels"):
        write_textgrid(p, {"t": [Span(0, 2, " ")]})
    with pytest.raises(ValueError, match="one session"):
        write_textgrid(p, {"t": [Span(0, 1, "a", "s1"), Span(2, 3, "a", "s2")]})
    with pytest.raises(ValueError, match="shorter than the last span"):
        write_textgrid(p, {"t": [Span(0, 2, "a")]}, duration=1.0)
    assert not p.exists()


# ----------------------------------------------------------------------------- ELAN

def test_eaf_round_trip_and_media_link(tmp_path):
    (tmp_path / "media").mkdir()
    (tmp_path / "out").mkdir()
    video, wav = tmp_path / "media" / "take.mp4", tmp_path / "out" / "take.wav"
    tiers = dict(TIERS, empty=[], blank=[Span(0.25, 0.75, "")])
    p = tmp_path / "out" / "take.eaf"
    write_eaf(p, tiers, media=[video, wav])
    back = read_eaf(p)
    assert list(back) == list(tiers)
    for name in tiers:
        assert key(back[name]) == key(sorted(tiers[name], key=lambda s: s.start))
        assert all(s.session == "take" for s in back[name])
    root = ET.parse(p).getroot()
    media = [m.attrib for m in root.iter("MEDIA_DESCRIPTOR")]
    assert media[0] == {"MEDIA_URL": video.resolve().as_uri(), "RELATIVE_MEDIA_URL": "../media/take.mp4", "MIME_TYPE": "video/mp4"}
    assert media[1]["MIME_TYPE"] == "audio/x-wav" and media[1]["RELATIVE_MEDIA_URL"] == "./take.wav"
    assert root.find("HEADER").attrib["TIME_UNITS"] == "milliseconds"
    values = [int(ts.attrib["TIME_VALUE"]) for ts in root.iter("TIME_SLOT")]
    assert values == sorted(values), "TIME_ORDER in time order"
    ids = [a.attrib["ANNOTATION_ID"] for a in root.iter("ALIGNABLE_ANNOTATION")]
    last = next(p.text for p in root.iter("PROPERTY") if p.attrib["NAME"] == "lastUsedAnnotation")
    assert max(int(i[1:]) for i in ids) == int(last)


def test_eaf_written_file_reads_in_pympi(tmp_path):
    import pympi.Elan

    write_eaf(tmp_path / "s.eaf", TIERS)
    eaf = pympi.Elan.Eaf(str(tmp_path / "s.eaf"))
    assert set(eaf.get_tier_names()) == set(TIERS)
    got = sorted(eaf.get_annotation_data_for_tier("head"))
    assert got == [(500, 1250, "nod"), (2000, 3457, "shake"), (7001, 8500, 'nod, twice "big"')]


def test_eaf_reference_tiers_take_parent_times(tmp_path):
    import pympi.Elan

    eaf = pympi.Elan.Eaf()
    eaf.add_linguistic_type("assoc", constraints="Symbolic_Association", timealignable=False)
    eaf.add_linguistic_type("subdiv", constraints="Symbolic_Subdivision", timealignable=False)
    eaf.add_tier("gesture")
    eaf.add_tier("function", ling="assoc", parent="gesture")
    eaf.add_tier("phase", ling="subdiv", parent="gesture")
    eaf.add_annotation("gesture", 1000, 2000, "nod")
    eaf.add_annotation("gesture", 3000, 3600, "shake")
    eaf.add_ref_annotation("function", "gesture", 1500, "affirm")
    eaf.add_ref_annotation("phase", "gesture", 3300, "stroke")
    # A second child of the same parent, after the first: the parent is divided in two.
    eaf.add_ref_annotation("phase", "gesture", 3300, "hold", prev=next(iter(eaf.tiers["phase"][1])))
    pympi.Elan.to_eaf(str(tmp_path / "ref.eaf"), eaf)
    tiers = read_eaf(tmp_path / "ref.eaf")
    assert key(tiers["function"]) == [(1.0, 2.0, "affirm")]
    assert key(tiers["phase"]) == [(3.0, 3.3, "stroke"), (3.3, 3.6, "hold")]
    assert key(tiers["default"]) == []


EAF = """<?xml version="1.0" encoding="UTF-8"?>
<ANNOTATION_DOCUMENT AUTHOR="" DATE="2015-01-01T00:00:00+00:00" FORMAT="3.0" VERSION="3.0">
    <HEADER MEDIA_FILE="" TIME_UNITS="milliseconds"/>
    <TIME_ORDER>
        <TIME_SLOT TIME_SLOT_ID="ts1" TIME_VALUE="1000"/>
        <TIME_SLOT TIME_SLOT_ID="ts2"/>
        <TIME_SLOT TIME_SLOT_ID="ts3"/>
        <TIME_SLOT TIME_SLOT_ID="ts4" TIME_VALUE="{t4}"/>
    </TIME_ORDER>
    <TIER LINGUISTIC_TYPE_REF="default" TIER_ID="words">
        <ANNOTATION>
            <ALIGNABLE_ANNOTATION ANNOTATION_ID="a1" TIME_SLOT_REF1="ts1" TIME_SLOT_REF2="ts2">
                <ANNOTATION_VALUE>one</ANNOTATION_VALUE>
            </ALIGNABLE_ANNOTATION>
        </ANNOTATION>
        <ANNOTATION>
            <ALIGNABLE_ANNOTATION ANNOTATION_ID="a2" TIME_SLOT_REF1="ts2" TIME_SLOT_REF2="ts3">
                <ANNOTATION_VALUE>two</ANNOTATION_VALUE>
            </ALIGNABLE_ANNOTATION>
        </ANNOTATION>
        <ANNOTATION>
            <ALIGNABLE_ANNOTATION ANNOTATION_ID="a3" TIME_SLOT_REF1="ts3" {ref2}>
                <ANNOTATION_VALUE>three</ANNOTATION_VALUE>
            </ALIGNABLE_ANNOTATION>
        </ANNOTATION>
    </TIER>
</ANNOTATION_DOCUMENT>
"""


def test_eaf_unaligned_slots_are_interpolated(tmp_path):
    p = write_text(tmp_path / "sub.eaf", EAF.format(t4="2500", ref2='TIME_SLOT_REF2="ts4"'))
    assert key(read_eaf(p)["words"]) == [(1.0, 1.5, "one"), (1.5, 2.0, "two"), (2.0, 2.5, "three")]


@pytest.mark.parametrize("text, line, words", [
    (EAF.format(t4="2500", ref2=""), 22, "lacks the required attribute 'TIME_SLOT_REF2'"),
    (EAF.format(t4="2500", ref2='TIME_SLOT_REF2="ts9"'), 22, "unknown or unaligned time slot 'ts9'"),
    (EAF.format(t4="late", ref2='TIME_SLOT_REF2="ts4"'), 8, "TIME_VALUE must be a number"),
    (EAF.format(t4="500", ref2='TIME_SLOT_REF2="ts4"'), None, "ends"),
    (EAF.format(t4="2500", ref2='TIME_SLOT_REF2="ts4"').replace("</TIER>", ""), 27, "malformed XML"),
    ("<annotation><body/></annotation>", 1, "not an ELAN file"),
    ("", 1, "malformed XML"),
])
def test_eaf_bad_input_names_file_and_line(tmp_path, text, line, words):
    p = write_text(tmp_path / "bad.eaf", text)
    with pytest.raises(FormatError) as info:
        read_eaf(p)
    assert info.value.path == str(p) and words in info.value.message
    if line is not None:
        assert info.value.line == line


def test_eaf_writer_rejects_overlaps_and_sub_millisecond_spans(tmp_path):
    with pytest.raises(ValueError, match="overlapping"):
        write_eaf(tmp_path / "x.eaf", {"t": [Span(0, 2, "a"), Span(1, 3, "b")]})
    with pytest.raises(ValueError, match="1 ms"):
        write_eaf(tmp_path / "x.eaf", {"t": [Span(1.0, 1.0004, "a")]})
    with pytest.raises(ValueError, match="0 <= start < end"):
        write_eaf(tmp_path / "x.eaf", {"t": [Span(-1.0, 1.0, "a")]})
    assert not (tmp_path / "x.eaf").exists()


# ----------------------------------------------------------------------------- ANVIL

def test_anvil_round_trip_with_spec_video_and_scores(tmp_path):
    video = tmp_path / "take.mp4"
    tiers = {"head": [Span(0.5, 1.25, "nod", score=0.875), Span(2.0, 3.4567, "shake")],
             "hands.so-what": TIERS["hands.so-what"]}
    p = tmp_path / "take.anvil"
    write_anvil(p, tiers, video=video)
    back = read_anvil(p)
    assert list(back) == list(tiers)
    for name in tiers:
        assert back[name] == [Span(s.start, s.end, s.label, "take", s.score) for s in tiers[name]]
    head = ET.parse(p).getroot().find("head")
    spec = Path(head.find("specification").attrib["src"])
    assert spec == (tmp_path / "take.anvil-spec.xml").resolve() and spec.is_file()
    assert head.find("video").attrib == {"src": str(video.resolve()), "master": "true"}
    spec_root = ET.parse(spec).getroot()
    assert spec_root.tag == "annotation-spec"
    group = spec_root.find("body/group")
    assert group.attrib["name"] == "hands" and group.find("track-spec").attrib == {"name": "so-what", "type": "primary"}
    assert [a.attrib["name"] for a in spec_root.find("body/track-spec").iter("attribute")] == ["label", "score"]


def test_anvil_shared_spec_is_checked_not_rewritten(tmp_path):
    spec = tmp_path / "coding.xml"
    write_anvil_spec(spec, ["head", "hands.so-what"])
    before = spec.read_bytes()
    write_anvil(tmp_path / "a.anvil", {"head": [Span(1, 2, "nod")]}, spec=spec)
    assert spec.read_bytes() == before
    assert not (tmp_path / "a.anvil-spec.xml").exists()
    with pytest.raises(ValueError, match="declares no track for tier\\(s\\) 'gaze'"):
        write_anvil(tmp_path / "b.anvil", {"gaze": [Span(1, 2, "up")]}, spec=spec)
    assert not (tmp_path / "b.anvil").exists()
    write_anvil(tmp_path / "c.anvil", {"gaze": [Span(1, 2, "up")]}, spec=tmp_path / "new-spec.xml")
    assert (tmp_path / "new-spec.xml").is_file()


ANVIL = """<?xml version="1.0" encoding="ISO-8859-1"?>
<annotation>
  <head>
    <specification src="spec/gesture.xml" />
    <video src="take.avi" master="true" />
  </head>
  <body>
    <track name="gesture.phase" type="primary">
      <el index="0" start="1.0" end="2.0">
        <attribute name="type">
          stroke
        </attribute>
      </el>
      <el index="1" start="2.0" end="3.5">
        <attribute name="type">hold</attribute>
        <comment>long hold</comment>
      </el>
      <el index="2" start="4.0" end="4.0"><attribute name="type">blip</attribute></el>
    </track>
    <track name="gesture.phrase" type="span" ref="gesture.phase">
      <el index="0" start="0" end="1"><attribute name="label">so-what</attribute><attribute name="score">0.5</attribute></el>
    </track>
    <track name="gesture.function" type="singleton" ref="gesture.phase">
      <el index="0" ref="1"><attribute name="fn">emphasis</attribute></el>
    </track>
    <track name="gesture.sub" type="subdivision" ref="gesture.phase">
      <el-group ref="1"><el index="0"><attribute name="x">a</attribute></el><el index="1" start="3.0"/></el-group>
    </track>
    <track name="beats" type="primarypoint">
      <el index="0" time="1.5"><attribute name="b">x</attribute></el>
    </track>
    <track name="caf\xe9" type="primary"/>
  </body>
</annotation>
"""


def test_anvil_reads_all_track_kinds(tmp_path):
    p = tmp_path / "s7.anvil"
    p.write_bytes(ANVIL.encode("latin-1"))
    with pytest.warns(UserWarning, match="point track 'beats' skipped"):
        tiers = read_anvil(p)
    assert list(tiers) == ["gesture.phase", "gesture.phrase", "gesture.function", "gesture.sub", "café"]
    assert key(tiers["gesture.phase"]) == [(1.0, 2.0, "stroke"), (2.0, 3.5, "hold")]
    assert tiers["gesture.phrase"] == [Span(1.0, 3.5, "so-what", "s7", 0.5)]
    assert key(tiers["gesture.function"]) == [(2.0, 3.5, "emphasis")]
    assert key(tiers["gesture.sub"]) == [(2.0, 3.0, "a"), (3.0, 3.5, "")]
    assert tiers["café"] == []


@pytest.mark.parametrize("old, new, line, words", [
    ('end="2.0">', '>', 9, "lacks the required attribute 'end'"),
    ('start="1.0"', 'start="one"', 9, "start must be a number"),
    ('start="1.0" end="2.0"', 'start="2.0" end="1.0"', 9, "ends (1.0) before it starts (2.0)"),
    ('type="span"', 'type="weird"', 20, "unknown type 'weird'"),
    ('ref="gesture.phase">\n      <el index="0" start', 'ref="nope">\n      <el index="0" start', 20, "unknown track 'nope'"),
    ('ref="1"', 'ref="7"', 24, "unknown element index '7'"),
    ('<attribute name="score">0.5', '<attribute name="score">high', 21, "score must be a number"),
    ("</track>\n    <track name=\"gesture.phrase\"", "<track name=\"gesture.phrase\"", 32, "malformed XML"),
    ("<body>", "<bodyx>", 33, "malformed XML"),
])
@pytest.mark.filterwarnings("ignore:.*point track")
def test_anvil_bad_input_names_file_and_line(tmp_path, old, new, line, words):
    assert old in ANVIL
    p = tmp_path / "bad.anvil"
    p.write_bytes(ANVIL.replace(old, new, 1).encode("latin-1"))
    with pytest.raises(FormatError) as info:
        read_anvil(p)
    assert info.value.path == str(p) and words in info.value.message
    assert info.value.line == line


@pytest.mark.parametrize("text, words", [
    ("<annotation-spec/>", "not an ANVIL annotation"),
    ("<annotation><head/></annotation>", "needs a <body>"),
])
def test_anvil_not_an_annotation(tmp_path, text, words):
    p = write_text(tmp_path / "x.anvil", text)
    with pytest.raises(FormatError, match=words):
        read_anvil(p)


# ----------------------------------------------------------------------------- dispatch, sessions, checks

def test_read_and_write_annotations_dispatch_on_suffix(tmp_path):
    one = {"gesture": [Span(1.0, 2.0, "nod"), Span(3.0, 4.0, "shake")]}
    for suffix in (".TextGrid", ".eaf", ".anvil"):
        p = tmp_path / f"s01{suffix}"
        write_annotations(p, one)
        assert read_annotations(p) == {"gesture": [Span(1.0, 2.0, "nod", "s01"), Span(3.0, 4.0, "shake", "s01")]}
        assert read_annotations(p, session="other")["gesture"][0].session == "other"
    write_annotations(tmp_path / "truth.csv", [Span(1.0, 2.0, "nod", "s01")])
    assert read_annotations(tmp_path / "truth.csv") == {"truth": [Span(1.0, 2.0, "nod", "s01")]}
    write_annotations(tmp_path / "solo.csv", {"whatever": [Span(1.0, 2.0, "nod", "s01")]})
    assert list(read_annotations(tmp_path / "solo.csv")) == ["solo"]
    write_annotations(tmp_path / "listed.eaf", [Span(1.0, 2.0, "nod")])
    assert list(read_annotations(tmp_path / "listed.eaf")) == ["listed"]


def test_dispatch_errors(tmp_path):
    with pytest.raises(ValueError, match="one tier"):
        write_annotations(tmp_path / "t.csv", {"a": [], "b": []})
    with pytest.raises(ValueError, match="unknown annotation format"):
        write_annotations(tmp_path / "t.json", {"a": []})
    with pytest.raises(FormatError, match="no such file"):
        read_annotations(tmp_path / "missing.eaf")
    write_text(tmp_path / "t.json", "{}")
    with pytest.raises(FormatError, match="unknown annotation format '.json'"):
        read_annotations(tmp_path / "t.json")


def test_read_session_tiers_merges_files_beside_a_session(tmp_path):
    name = "take[1]"  # glob metacharacters must not matter
    write_eaf(tmp_path / f"{name}.eaf", {"head": [Span(1, 2, "nod")]})
    write_textgrid(tmp_path / f"{name}.textgrid", {"words": [Span(0.5, 1.5, "hello")]})
    write_anvil(tmp_path / f"{name}.anvil", {"hands": [Span(2, 3, "so-what")]})
    write_eaf(tmp_path / f"{name}.extra.eaf", {"other": [Span(1, 2, "x")]})
    write_eaf(tmp_path / "take[1]b.eaf", {"other": [Span(1, 2, "x")]})
    tiers = read_session_tiers(tmp_path, name)
    assert sorted(tiers) == ["hands", "head", "words"]
    assert all(s.session == name for spans in tiers.values() for s in spans)
    assert read_session_tiers(tmp_path, "absent") == {}


def test_read_session_tiers_same_tier_in_two_files(tmp_path):
    write_eaf(tmp_path / "s.eaf", {"head": [Span(1, 2, "nod")]})
    write_anvil(tmp_path / "s.anvil", {"head": [Span(1, 2, "nod")]})
    with pytest.raises(FormatError, match="tier 'head' is also in s.anvil") as info:
        read_session_tiers(tmp_path, "s")
    assert info.value.path.endswith("s.eaf")


def test_check_spans():
    check_spans([Span(0.0, 10.0005, "nod")], duration=10.0, where="s1")
    check_spans([Span(0.0, 10.01, "nod")], duration=10.0, where="s1", tolerance=0.5 / 30)
    with pytest.raises(FormatError, match="ends after the session") as info:
        check_spans([Span(1.0, 2.0, "a"), Span(9.0, 10.01, "nod")], duration=10.0, where="take.eaf")
    assert info.value.path == "take.eaf"
    with pytest.raises(FormatError, match="0 <= start < end"):
        check_spans([Span(2.0, 2.0, "a")], duration=10.0, where="s1")
    with pytest.raises(FormatError, match="0 <= start < end"):
        check_spans([Span(-0.5, 2.0, "a")], duration=10.0, where="s1")


# ----------------------------------------------------------------------------- atomic writes

def test_atomic_path_keeps_the_old_file_on_error_and_leaves_nothing(tmp_path):
    target = write_text(tmp_path / "keep.TextGrid", "old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash")
    assert target.read_text() == "old" and os.listdir(tmp_path) == ["keep.TextGrid"]


def test_writers_leave_old_file_on_bad_input_and_use_umask_permissions(tmp_path):
    target = tmp_path / "s.eaf"
    write_eaf(target, {"head": [Span(1, 2, "nod")]})
    before = target.read_bytes()
    with pytest.raises(ValueError):
        write_eaf(target, {"head": [Span(1, 3, "nod"), Span(2, 4, "nod")]})
    assert target.read_bytes() == before and os.listdir(tmp_path) == ["s.eaf"]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask
