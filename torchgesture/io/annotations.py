"""Annotation tiers on disk: CSV, Praat TextGrid, ELAN ``.eaf`` and ANVIL ``.anvil``.

Every reader returns ``{tier name: [Span, ...]}`` (CSV: ``[Span, ...]``) with times in seconds,
each tier sorted by ``(start, end)``. Every writer writes a temporary file in the target directory
and ``os.replace``-s it. Bad input raises :class:`~torchgesture.errors.FormatError` naming the
file, and the line wherever the format allows (CSV, long-format TextGrid, ELAN and ANVIL XML).
The choices (empty labels, point tiers, scores, tolerances) are documented in
``docs/data-formats-annotations.md``.

>>> import tempfile, os
>>> d = tempfile.mkdtemp()
>>> tiers = {"nod": [Span(1.0, 1.8, "nod"), Span(4.2, 5.0, "nod", score=0.7)]}
>>> write_annotations(os.path.join(d, "take.anvil"), tiers)
>>> [(s.start, s.end, s.label, s.session, s.score) for s in read_annotations(os.path.join(d, "take.anvil"))["nod"]]
[(1.0, 1.8, 'nod', 'take', None), (4.2, 5.0, 'nod', 'take', 0.7)]
"""
from __future__ import annotations

import bisect
import csv
import glob
import io
import math
import os
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Iterable, Mapping, Sequence
from xml.parsers import expat

from ..errors import FormatError
from ._atomic import atomic_path
from .spans import Span

__all__ = [
    "CSV_COLUMNS", "SESSION_ANNOTATION_SUFFIXES", "ANNOTATION_SUFFIXES",
    "read_csv", "write_csv", "read_textgrid", "write_textgrid", "read_eaf", "write_eaf",
    "read_anvil", "write_anvil", "write_anvil_spec", "read_annotations", "write_annotations",
    "read_session_tiers", "check_spans",
]

#: Required CSV columns (``score`` is optional; other columns are ignored).
CSV_COLUMNS = ("session", "start", "end", "label")
#: Per-session annotation files looked for beside a motion file ``NAME.bvh``: ``NAME`` + suffix.
SESSION_ANNOTATION_SUFFIXES = (".eaf", ".TextGrid", ".anvil")
#: Every suffix :func:`read_annotations` understands (compared case-insensitively).
ANNOTATION_SUFFIXES = (".csv",) + SESSION_ANNOTATION_SUFFIXES

Tiers = Mapping[str, Sequence[Span]]


# ----------------------------------------------------------------------------- shared helpers

def _read_text(path: Path, data: bytes | None = None) -> str:
    """Decode a text file (UTF-8, or UTF-16 with a BOM); a bad byte is reported with its line."""
    if data is None:
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise FormatError(path, "no such file") from None
        except OSError as e:
            raise FormatError(path, f"cannot read file: {e.strerror or e}") from None
    utf16 = data.startswith((b"\xff\xfe", b"\xfe\xff"))
    try:
        return data.decode("utf-16" if utf16 else "utf-8-sig")
    except UnicodeDecodeError as e:
        line = None if utf16 else data[:e.start].count(b"\n") + 1
        raise FormatError(path, f"not valid {'UTF-16' if utf16 else 'UTF-8'} text ({e.reason})", line=line) from None


def _number(text: str, what: str, path: Path, line: int | None) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise FormatError(path, f"{what} must be a number, got {text!r}", line=line) from None
    if not math.isfinite(value):
        raise FormatError(path, f"{what} must be finite, got {text!r}", line=line)
    return value


def _sorted(spans: Iterable[Span]) -> list[Span]:
    return sorted(spans, key=lambda s: (s.session, s.start, s.end, s.label))


def _tier_items(tiers: Tiers, path: Path) -> list[tuple[str, list[Span]]]:
    """Validated ``(name, spans sorted by start)`` pairs for the writers."""
    if not isinstance(tiers, Mapping):
        raise ValueError(f"{path}: tiers must be a mapping {{tier name: [Span, ...]}}, got {type(tiers).__name__}")
    items = []
    for name, spans in tiers.items():
        if not isinstance(name, str) or not name.strip():
            raise ValueError(f"{path}: tier names must be non-empty strings, got {name!r}")
        spans = sorted(spans, key=lambda s: (s.start, s.end))
        for s in spans:
            if not (math.isfinite(s.start) and math.isfinite(s.end)) or s.start < 0 or s.end <= s.start:
                raise ValueError(f"{path}: tier {name!r}: span {s} must satisfy 0 <= start < end")
        items.append((name, spans))
    return items


def _one_session(items: list[tuple[str, list[Span]]], path: Path) -> None:
    sessions = sorted({s.session for _, spans in items for s in spans if s.session})
    if len(sessions) > 1:
        raise ValueError(f"{path}: a {path.suffix} file holds one session, but the spans come from "
                         f"{len(sessions)} ({', '.join(sessions[:5])}{', ...' if len(sessions) > 5 else ''}); "
                         "write one file per session")


def _no_overlaps(items: list[tuple[str, list[Span]]], path: Path, fmt: str) -> None:
    for name, spans in items:
        for a, b in zip(spans, spans[1:]):
            if b.start < a.end:
                raise ValueError(f"{path}: tier {name!r} has overlapping spans {a} and {b}, which {fmt} "
                                 "cannot hold in one tier; split them into one tier per label")


def _fmt_seconds(t: float) -> str:
    """Seconds as short text that reads back to the same value at microsecond precision."""
    return repr(round(float(t), 6))


# ----------------------------------------------------------------------------- XML with line numbers

class _Node:
    """A parsed XML element that remembers its line (ElementTree does not)."""

    __slots__ = ("tag", "attrib", "children", "parts", "line")

    def __init__(self, tag: str, attrib: dict[str, str], line: int):
        self.tag, self.attrib, self.line = tag, attrib, line
        self.children: list[_Node] = []
        self.parts: list[str] = []

    @property
    def text(self) -> str:
        """The character data directly inside the element, stripped."""
        return "".join(self.parts).strip()

    def find(self, tag: str) -> "_Node | None":
        return next((c for c in self.children if c.tag == tag), None)

    def findall(self, tag: str) -> list["_Node"]:
        return [c for c in self.children if c.tag == tag]


def _parse_xml(path: Path) -> _Node:
    parser = expat.ParserCreate()
    parser.buffer_text = True
    stack: list[_Node] = []
    roots: list[_Node] = []

    def start(tag, attrib):
        node = _Node(tag, attrib, parser.CurrentLineNumber)
        (stack[-1].children if stack else roots).append(node)
        stack.append(node)

    def chars(data):
        if stack:
            stack[-1].parts.append(data)

    parser.StartElementHandler = start
    parser.EndElementHandler = lambda tag: stack.pop()
    parser.CharacterDataHandler = chars
    try:
        with open(path, "rb") as f:
            parser.ParseFile(f)
    except FileNotFoundError:
        raise FormatError(path, "no such file") from None
    except OSError as e:
        raise FormatError(path, f"cannot read file: {e.strerror or e}") from None
    except expat.ExpatError as e:
        message = f"malformed XML: {expat.ErrorString(e.code)} (column {e.offset + 1})"
        raise FormatError(path, message, line=e.lineno) from None
    return roots[0]


def _attr(node: _Node, name: str, path: Path) -> str:
    value = node.attrib.get(name)
    if value is None:
        raise FormatError(path, f"<{node.tag}> lacks the required attribute {name!r}", line=node.line)
    return value


def _xml_bytes(root: ET.Element) -> bytes:
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"


# ----------------------------------------------------------------------------- CSV

def read_csv(path: str | os.PathLike, session: str | None = None) -> list[Span]:
    """Read a CSV tier with header ``session,start,end,label`` (+ optional ``score``), seconds.

    Columns may come in any order; header names are matched case-insensitively and other columns
    are ignored. Cells are stripped of surrounding blanks; blank lines are skipped. An empty
    ``session`` cell takes ``session`` when it is given, else stays ``""``; an empty ``score``
    cell means no score.

    Args:
        path: the ``.csv`` file (UTF-8, an Excel BOM is fine).
        session: session name for rows whose ``session`` cell is empty.

    Returns:
        the spans sorted by ``(session, start, end)``.

    Raises:
        FormatError: (with the line) a missing column, a row with the wrong number of fields,
            a non-numeric or non-finite time or score, a negative start, or ``end <= start``.

    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "truth.csv")
    >>> _ = open(p, "w").write("session,start,end,label\\ns01,2.0,3.5,nod\\ns01,0.5,1.0,shake\\n")
    >>> [(s.start, s.label) for s in read_csv(p)]
    [(0.5, 'shake'), (2.0, 'nod')]
    """
    path = Path(path)
    reader = csv.reader(io.StringIO(_read_text(path), newline=""), strict=True)
    try:
        return _sorted(_csv_spans(path, reader, session))
    except csv.Error as e:
        raise FormatError(path, f"malformed CSV ({e})", line=reader.line_num) from None


def _csv_spans(path: Path, reader, session: str | None) -> list[Span]:
    header = next((row for row in reader if any(cell.strip() for cell in row)), None)
    if header is None:
        raise FormatError(path, f"empty file; expected a header {','.join(CSV_COLUMNS)}[,score]", line=1)
    names = [h.strip().lower() for h in header]
    header_line = reader.line_num
    duplicated = sorted({n for n in names if n and names.count(n) > 1})
    if duplicated:
        raise FormatError(path, f"duplicated column(s) {', '.join(duplicated)}", line=header_line)
    missing = [c for c in CSV_COLUMNS if c not in names]
    if missing:
        raise FormatError(path, f"missing column(s) {', '.join(missing)}; the header must name "
                          f"{','.join(CSV_COLUMNS)} (and optionally score), got {','.join(header)!r}", line=header_line)
    col = {name: names.index(name) for name in (*CSV_COLUMNS, "score") if name in names}
    spans = []
    for row in reader:
        line = reader.line_num
        if not any(cell.strip() for cell in row):
            continue
        if len(row) != len(names):
            raise FormatError(path, f"expected {len(names)} fields like the header, got {len(row)}", line=line)
        cells = {name: row[i].strip() for name, i in col.items()}
        start = _number(cells["start"], "start", path, line)
        end = _number(cells["end"], "end", path, line)
        if start < 0:
            raise FormatError(path, f"start must be >= 0, got {start}", line=line)
        if end <= start:
            raise FormatError(path, f"end ({end}) must be after start ({start})", line=line)
        score = _number(cells["score"], "score", path, line) if cells.get("score") else None
        spans.append(Span(start, end, cells["label"], cells["session"] or session or "", score))
    return spans


def write_csv(path: str | os.PathLike, spans: Iterable[Span]) -> None:
    """Write spans as CSV ``session,start,end,label`` (+ ``score`` when any span has one).

    Times are written with ``repr`` precision (rounded to the microsecond), so
    :func:`read_csv` gives back the same spans.

    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "detections.csv")
    >>> write_csv(p, [Span(1.0, 2.0, "nod", "s01", 0.93)])
    >>> print(open(p).read().strip())
    session,start,end,label,score
    s01,1.0,2.0,nod,0.93
    """
    path = Path(path)
    spans = list(spans)
    with_score = any(s.score is not None for s in spans)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS + (("score",) if with_score else ()))
    for s in spans:
        row = [s.session, _fmt_seconds(s.start), _fmt_seconds(s.end), s.label]
        if with_score:
            row.append("" if s.score is None else repr(float(s.score)))
        writer.writerow(row)
    with atomic_path(path) as tmp:
        tmp.write_text(buffer.getvalue(), encoding="utf-8")


# ----------------------------------------------------------------------------- Praat TextGrid

def _textgrid_entry_lines(text: str) -> dict[tuple[int, int], int]:
    """``{(tier index, entry index): line}`` of ``intervals [k]:`` headers in a long TextGrid."""
    lines: dict[tuple[int, int], int] = {}
    tier = -1
    for number, raw in enumerate(text.splitlines(), 1):
        stripped = raw.strip()
        if stripped.startswith("item [") and not stripped.startswith("item []"):
            tier += 1
        elif stripped.startswith(("intervals [", "points [")):
            index = stripped[stripped.index("[") + 1:stripped.index("]")]
            if index.isdigit():
                lines[(tier, int(index) - 1)] = number
    return lines


def read_textgrid(path: str | os.PathLike, session: str | None = None) -> dict[str, list[Span]]:
    """Read the interval tiers of a Praat TextGrid (long or short text format) with praatio.

    Intervals with an empty (blank) label are gaps in Praat and are skipped. Point tiers
    (``TextTier``) have no duration and are skipped with a warning.

    Args:
        path: the ``.TextGrid`` file (UTF-8, or UTF-16 with a BOM as Praat writes it).
        session: the spans' session name; default the file stem.

    Returns:
        ``{tier name: spans sorted by start}``, tiers in file order (a tier whose intervals are
        all empty maps to ``[]``).

    Raises:
        FormatError: unparseable file, duplicate tier names, or an interval that is inverted,
            empty, outside its tier or overlapping the previous one (with the line of
            ``intervals [k]:`` in long-format files).

    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "s01.TextGrid")
    >>> write_textgrid(p, {"words": [Span(0.5, 0.9, "hello"), Span(1.0, 1.4, "world")]})
    >>> [(s.start, s.end, s.label, s.session) for s in read_textgrid(p)["words"]]
    [(0.5, 0.9, 'hello', 's01'), (1.0, 1.4, 'world', 's01')]
    """
    from praatio.utilities import errors as praatio_errors
    from praatio.utilities import textgrid_io

    path = Path(path)
    session = path.stem if session is None else session
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FormatError(path, "no such file") from None
    if data.lstrip().startswith(b"ooBinaryFile"):
        raise FormatError(path, "binary TextGrids are not supported; save it from Praat as a text file")
    text = _read_text(path, data)
    if "TextGrid" not in text[:200]:
        raise FormatError(path, 'not a Praat TextGrid (no Object class = "TextGrid" header)', line=1)
    try:
        parsed = textgrid_io.parseTextgridStr(text, includeEmptyIntervals=True)
    except (praatio_errors.PraatioException, ValueError, IndexError, KeyError) as e:
        raise FormatError(path, f"cannot parse the TextGrid ({type(e).__name__}: {e})") from None
    entry_lines = _textgrid_entry_lines(text) if "item [" in text else {}

    tiers: dict[str, list[Span]] = {}
    for t, tier in enumerate(parsed["tiers"]):
        name = tier["name"]
        if name in tiers:
            raise FormatError(path, f"two tiers are named {name!r}")
        if tier["class"] != "IntervalTier":
            warnings.warn(f"{path}: point tier {name!r} skipped (points have no duration)", stacklevel=2)
            continue
        tier_min, tier_max = float(tier["xmin"]), float(tier["xmax"])
        spans, previous_end = [], -math.inf
        for k, (start, end, label) in enumerate(tier["entries"]):
            line = entry_lines.get((t, k))
            where = f"tier {name!r} interval {k + 1}"
            start = _number(start, f"{where} xmin", path, line)
            end = _number(end, f"{where} xmax", path, line)
            if end <= start:
                raise FormatError(path, f"{where} ends ({end}) before it starts ({start})", line=line)
            if start < tier_min - 1e-9 or end > tier_max + 1e-9:
                raise FormatError(path, f"{where} ({start}-{end}) lies outside its tier ({tier_min}-{tier_max})",
                                  line=line)
            if start < previous_end - 1e-9:
                raise FormatError(path, f"{where} starts ({start}) before the previous interval ends "
                                  f"({previous_end})", line=line)
            previous_end = end
            if label.strip():
                spans.append(Span(start, end, label.strip(), session))
        tiers[name] = spans
    return tiers


def write_textgrid(path: str | os.PathLike, tiers: Tiers, duration: float | None = None) -> None:
    """Write tiers as a long-format Praat TextGrid (one IntervalTier per tier) with praatio.

    Gaps between spans become empty intervals, as Praat expects. Scores are not kept.

    Args:
        path: the ``.TextGrid`` file.
        tiers: ``{tier name: spans}`` of one session; spans in a tier must not overlap and must
            have non-empty labels (an empty label means "no annotation" in a TextGrid).
        duration: the TextGrid's end time; default the latest span end.

    Raises:
        ValueError: overlapping spans, empty labels, spans of several sessions, or a duration
            shorter than the spans.
    """
    from praatio import textgrid

    path = Path(path)
    items = _tier_items(tiers, path)
    _one_session(items, path)
    _no_overlaps(items, path, "a TextGrid")
    for name, spans in items:
        if any(not s.label.strip() for s in spans):
            raise ValueError(f"{path}: tier {name!r} has spans with empty labels, which a TextGrid "
                             "reads as gaps; give them a label")
    latest = max((s.end for _, spans in items for s in spans), default=0.0)
    xmax = latest if duration is None else float(duration)
    if xmax < latest:
        raise ValueError(f"{path}: duration {xmax} is shorter than the last span end {latest}")
    if xmax <= 0:
        raise ValueError(f"{path}: nothing to write: no spans and no positive duration")
    tg = textgrid.Textgrid(0.0, xmax)
    for name, spans in items:
        tg.addTier(textgrid.IntervalTier(name, [(s.start, s.end, s.label.strip()) for s in spans], 0.0, xmax))
    with atomic_path(path) as tmp:
        tg.save(str(tmp), format="long_textgrid", includeBlankSpaces=True, minTimestamp=0.0, maxTimestamp=xmax,
                reportingMode="error")


# ----------------------------------------------------------------------------- ELAN .eaf

_MEDIA_MIME = {
    ".wav": "audio/x-wav", ".mp3": "audio/mpeg", ".mp4": "video/mp4", ".m4v": "video/mp4",
    ".mov": "video/quicktime", ".mpg": "video/mpeg", ".mpeg": "video/mpeg", ".avi": "video/x-msvideo",
    ".ogg": "audio/ogg", ".flac": "audio/flac",
}


def _interpolate_slots(slots: list[tuple[str, float | None]]) -> dict[str, float]:
    """Fill unaligned ELAN time slots (document order = time order) linearly between aligned ones.

    >>> _interpolate_slots([("a", 0.0), ("b", None), ("c", None), ("d", 300.0), ("e", None)])
    {'a': 0.0, 'b': 100.0, 'c': 200.0, 'd': 300.0, 'e': 300.0}
    """
    aligned = [i for i, (_, t) in enumerate(slots) if t is not None]
    if not aligned:
        return {}
    times: dict[str, float] = {}
    for i, (slot, t) in enumerate(slots):
        if t is None:
            k = bisect.bisect(aligned, i)  # aligned[k - 1] < i < aligned[k]
            if k == 0 or k == len(aligned):  # before the first / after the last aligned slot
                t = slots[aligned[min(k, len(aligned) - 1)]][1]
            else:
                (i0, t0), (i1, t1) = ((j, slots[j][1]) for j in aligned[k - 1:k + 1])
                t = t0 + (t1 - t0) * (i - i0) / (i1 - i0)
        times[slot] = t
    return times


def read_eaf(path: str | os.PathLike, session: str | None = None) -> dict[str, list[Span]]:
    """Read every tier of an ELAN ``.eaf`` file (times in the file: integer milliseconds).

    Time-aligned tiers give their annotations' slot times; unaligned time slots (time
    subdivision) are interpolated between their aligned neighbours as ELAN displays them.
    Reference tiers (symbolic association / subdivision) take their parent annotation's
    interval, divided equally among the children of one parent in their
    ``PREVIOUS_ANNOTATION`` order. Empty annotation values are kept (label ``""``);
    zero-length annotations are skipped.

    The file is parsed directly (with line numbers for errors); it is the format that
    :func:`write_eaf` (pympi-ling) writes and ELAN reads.

    Args:
        path: the ``.eaf`` file.
        session: the spans' session name; default the file stem.

    Returns:
        ``{tier id: spans sorted by start}``, tiers in file order.

    Raises:
        FormatError: malformed XML, not an ELAN document, a missing attribute, a dangling time
            slot or annotation reference, a non-numeric time, or an annotation that ends before
            it starts (with the line).

    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "s01.eaf")
    >>> write_eaf(p, {"head": [Span(1.25, 2.5, "nod")]})
    >>> read_eaf(p)["head"]
    [Span(start=1.25, end=2.5, label='nod', session='s01', score=None)]
    """
    path = Path(path)
    session = path.stem if session is None else session
    root = _parse_xml(path)
    if root.tag != "ANNOTATION_DOCUMENT":
        raise FormatError(path, f"not an ELAN file: the root element is <{root.tag}>, not <ANNOTATION_DOCUMENT>",
                          line=root.line)
    header = root.find("HEADER")
    units = header.attrib.get("TIME_UNITS", "milliseconds") if header is not None else "milliseconds"
    if units != "milliseconds":
        raise FormatError(path, f"TIME_UNITS {units!r} is not supported (only milliseconds)", line=header.line)

    slots: list[tuple[str, float | None]] = []
    order = root.find("TIME_ORDER")
    for node in order.findall("TIME_SLOT") if order is not None else []:
        value = node.attrib.get("TIME_VALUE")
        ms = None if value is None else _number(value, "TIME_VALUE", path, node.line)
        slots.append((_attr(node, "TIME_SLOT_ID", path), ms))
    slot_times = _interpolate_slots(slots)

    # annotation id -> (tier, node, kind, payload); kind "align": (slot1, slot2), "ref": parent id
    annotations: dict[str, tuple[str, _Node, str, object]] = {}
    tier_names: list[str] = []
    children: dict[tuple[str, str], list[str]] = {}  # (tier, parent id) -> child ids in file order
    for tier_node in root.findall("TIER"):
        tier = _attr(tier_node, "TIER_ID", path)
        if tier in tier_names:
            raise FormatError(path, f"two tiers have TIER_ID {tier!r}", line=tier_node.line)
        tier_names.append(tier)
        for wrapper in tier_node.findall("ANNOTATION"):
            for node in wrapper.children:
                aid = _attr(node, "ANNOTATION_ID", path)
                if aid in annotations:
                    raise FormatError(path, f"annotation id {aid!r} is used twice", line=node.line)
                if node.tag == "ALIGNABLE_ANNOTATION":
                    refs = tuple(_attr(node, key, path) for key in ("TIME_SLOT_REF1", "TIME_SLOT_REF2"))
                    for ref in refs:
                        if ref not in slot_times:
                            raise FormatError(path, f"annotation {aid!r} refers to the unknown or unaligned "
                                              f"time slot {ref!r}", line=node.line)
                    annotations[aid] = (tier, node, "align", refs)
                elif node.tag == "REF_ANNOTATION":
                    parent = _attr(node, "ANNOTATION_REF", path)
                    annotations[aid] = (tier, node, "ref", parent)
                    children.setdefault((tier, parent), []).append(aid)

    # Order siblings by their PREVIOUS_ANNOTATION chain (file order when the chain is absent).
    position: dict[str, tuple[int, int]] = {}
    for ids in children.values():
        previous = {aid: annotations[aid][1].attrib.get("PREVIOUS_ANNOTATION") for aid in ids}
        following = {p: aid for aid, p in previous.items() if p in previous}
        chain = [aid for aid in ids if previous[aid] not in previous]
        while chain and chain[-1] in following and len(chain) < len(ids):
            chain.append(following[chain[-1]])
        if sorted(chain) != sorted(ids):
            chain = ids
        for k, aid in enumerate(chain):
            position[aid] = (k, len(chain))

    times: dict[str, tuple[float, float]] = {}

    def resolve(aid: str, seen: frozenset = frozenset()) -> tuple[float, float]:
        if aid in times:
            return times[aid]
        tier, node, kind, payload = annotations[aid]
        if kind == "align":
            result = (slot_times[payload[0]], slot_times[payload[1]])
        else:
            if payload not in annotations:
                raise FormatError(path, f"annotation {aid!r} refers to the unknown annotation {payload!r}",
                                  line=node.line)
            if aid in seen:
                raise FormatError(path, f"annotation {aid!r} is part of a reference cycle", line=node.line)
            p0, p1 = resolve(payload, seen | {aid})
            k, n = position[aid]
            result = (p0 + (p1 - p0) * k / n, p0 + (p1 - p0) * (k + 1) / n)
        times[aid] = result
        return result

    tiers: dict[str, list[Span]] = {name: [] for name in tier_names}
    for aid, (tier, node, _, _) in annotations.items():
        start_ms, end_ms = resolve(aid)
        if end_ms < start_ms:
            raise FormatError(path, f"annotation {aid!r} in tier {tier!r} ends ({end_ms} ms) before it starts "
                              f"({start_ms} ms)", line=node.line)
        if end_ms == start_ms:
            continue
        value = node.find("ANNOTATION_VALUE")
        tiers[tier].append(Span(start_ms / 1000.0, end_ms / 1000.0, value.text if value is not None else "", session))
    return {name: _sorted(spans) for name, spans in tiers.items()}


def _media_list(media) -> list[Path]:
    if media is None:
        return []
    if isinstance(media, (str, os.PathLike)):
        return [Path(media)]
    return [Path(m) for m in media]


def write_eaf(path: str | os.PathLike, tiers: Tiers, media=None, date: str | None = None) -> None:
    """Write tiers as an ELAN ``.eaf`` file with pympi-ling (one time-aligned tier per tier).

    Times are rounded to whole milliseconds (ELAN's unit). Scores are not kept. Each media file
    is linked by absolute ``file://`` URL and by a path relative to the ``.eaf``, so ELAN finds
    it even after the folder is moved.

    Args:
        path: the ``.eaf`` file.
        tiers: ``{tier name: spans}`` of one session; spans in a tier must not overlap.
        media: a video/audio file (or a list of them) to link, e.g. the session's ``.mp4`` and
            ``.wav``; the first one is ELAN's master media.
        date: the document's ISO 8601 ``DATE`` (default: now); fix it for reproducible files.

    Raises:
        ValueError: overlapping spans, spans of several sessions, or a span shorter than 1 ms.
    """
    import pympi.Elan

    path = Path(path)
    items = _tier_items(tiers, path)
    _one_session(items, path)
    _no_overlaps(items, path, "an ELAN tier")
    eaf = pympi.Elan.Eaf(author="torchgesture")
    if date is not None:
        eaf.adocument["DATE"] = date
    eaf.remove_tier("default")
    eaf.header = {"MEDIA_FILE": "", "TIME_UNITS": "milliseconds"}
    for medium in _media_list(media):
        absolute = medium.resolve()
        try:
            relative = Path(os.path.relpath(absolute, path.parent.resolve())).as_posix()
            relative = relative if relative.startswith("../") else "./" + relative
        except ValueError:  # another drive on Windows
            relative = None
        eaf.add_linked_file(absolute.as_uri(), relpath=relative,
                            mimetype=_MEDIA_MIME.get(medium.suffix.lower(), "unknown"))
    for name, spans in items:
        eaf.add_tier(name)
        for s in spans:
            start, end = round(s.start * 1000), round(s.end * 1000)
            if end <= start:
                raise ValueError(f"{path}: tier {name!r}: span {s} is shorter than ELAN's 1 ms resolution")
            eaf.add_annotation(name, start, end, s.label)
    # ELAN expects TIME_ORDER in time order (pympi numbers slots in insertion order).
    old_ids = sorted(eaf.timeslots, key=lambda ts: (eaf.timeslots[ts], int(ts[2:])))
    renamed = {old: f"ts{i}" for i, old in enumerate(old_ids, 1)}
    eaf.timeslots = {renamed[old]: eaf.timeslots[old] for old in old_ids}
    for aligned, *_ in eaf.tiers.values():
        for aid, (ts1, ts2, value, svg) in aligned.items():
            aligned[aid] = (renamed[ts1], renamed[ts2], value, svg)
    # ELAN numbers new annotations after this property; pympi leaves it at 0.
    eaf.properties = [("lastUsedAnnotation", eaf.maxaid)]
    text = pympi.Elan.to_string(eaf)
    with atomic_path(path) as tmp:
        tmp.write_text('<?xml version="1.0" encoding="UTF-8"?>\n' + text + "\n", encoding="utf-8")


# ----------------------------------------------------------------------------- ANVIL .anvil

def _anvil_track_times(path: Path, tracks: dict[str, _Node]) -> dict[str, list[tuple[_Node, float, float]]]:
    """``{track: [(el node, start, end), ...]}`` for every interval track, resolving references."""
    done: dict[str, list[tuple[_Node, float, float]]] = {}
    by_index: dict[str, dict[str, tuple[_Node, float, float]]] = {}

    def referenced(track: _Node, seen: frozenset) -> dict[str, tuple[_Node, float, float]]:
        ref = _attr(track, "ref", path)
        if ref not in tracks:
            raise FormatError(path, f"track {track.attrib['name']!r} refers to the unknown track {ref!r}",
                              line=track.line)
        if ref in seen:
            raise FormatError(path, f"track {ref!r} is part of a reference cycle", line=track.line)
        if "point" in tracks[ref].attrib.get("type", ""):
            raise FormatError(path, f"track {track.attrib['name']!r} refers to the point track {ref!r}, "
                              "which has no intervals", line=track.line)
        resolve(ref, seen)
        return by_index[ref]

    def lookup(table, index: str, node: _Node, what: str):
        if index not in table:
            raise FormatError(path, f"{what} refers to the unknown element index {index!r}", line=node.line)
        return table[index]

    def resolve(name: str, seen: frozenset = frozenset()) -> None:
        if name in done:
            return
        track = tracks[name]
        kind = _attr(track, "type", path)
        seen = seen | {name}
        result: list[tuple[_Node, float, float]] = []
        if kind == "primary":
            for el in track.findall("el"):
                result.append((el, _number(_attr(el, "start", path), "start", path, el.line),
                               _number(_attr(el, "end", path), "end", path, el.line)))
        elif kind == "singleton":
            table = referenced(track, seen)
            for el in track.findall("el"):
                _, start, end = lookup(table, _attr(el, "ref", path), el, "<el ref>")
                result.append((el, start, end))
        elif kind == "span":
            table = referenced(track, seen)
            for el in track.findall("el"):
                first = lookup(table, _attr(el, "start", path), el, "<el start>")
                last = lookup(table, _attr(el, "end", path), el, "<el end>")
                result.append((el, first[1], last[2]))
        elif kind == "subdivision":
            table = referenced(track, seen)
            for group in track.findall("el-group"):
                _, start, end = lookup(table, _attr(group, "ref", path), group, "<el-group ref>")
                els = group.findall("el")
                cuts = [_number(el.attrib["start"], "start", path, el.line) for el in els[1:] if "start" in el.attrib]
                if len(cuts) != len(els) - 1:
                    raise FormatError(path, "every <el> of a subdivision but the first needs a start", line=group.line)
                bounds = [start, *cuts, end]
                result.extend((el, bounds[i], bounds[i + 1]) for i, el in enumerate(els))
        else:
            raise FormatError(path, f"track {name!r} has the unknown type {kind!r}", line=track.line)
        done[name] = result
        # Elements are referred to by their index attribute (position when it is absent).
        by_index[name] = {el.attrib.get("index", str(i)): (el, s, e) for i, (el, s, e) in enumerate(result)}

    for name, track in tracks.items():
        if "point" not in track.attrib.get("type", ""):
            resolve(name)
    return done


def read_anvil(path: str | os.PathLike, session: str | None = None, attribute: str = "label") -> dict[str, list[Span]]:
    """Read the tracks of an ANVIL annotation file (``.anvil`` XML, times in seconds).

    Every interval track becomes a tier named like the track (ANVIL's ``group.track`` names are
    kept). ``primary`` tracks give their elements' ``start``/``end``; ``singleton``, ``span`` and
    ``subdivision`` tracks take their times from the track they refer to. Point tracks are skipped
    with a warning. An element's label is the text of its ``<attribute name=ATTRIBUTE>`` (else of
    its first attribute, else ``""``); an attribute named ``score`` gives the span's score.
    Zero-length elements are skipped. The specification file is not needed to read the data.

    Args:
        path: the ``.anvil`` file.
        session: the spans' session name; default the file stem.
        attribute: which ANVIL attribute holds the label.

    Returns:
        ``{track name: spans sorted by start}``, tracks in file order.

    Raises:
        FormatError: malformed XML, not an ANVIL annotation, a missing attribute, a dangling
            reference, a non-numeric time or score, or an element ending before it starts
            (with the line).
    """
    path = Path(path)
    session = path.stem if session is None else session
    root = _parse_xml(path)
    if root.tag != "annotation":
        raise FormatError(path, f"not an ANVIL annotation: the root element is <{root.tag}>, not <annotation>",
                          line=root.line)
    body = root.find("body")
    if body is None:
        raise FormatError(path, "an ANVIL annotation needs a <body> with the tracks", line=root.line)
    tracks: dict[str, _Node] = {}
    for track in body.findall("track"):
        name = _attr(track, "name", path)
        if name in tracks:
            raise FormatError(path, f"two tracks are named {name!r}", line=track.line)
        tracks[name] = track
        if "point" in _attr(track, "type", path):
            warnings.warn(f"{path}: point track {name!r} skipped (points have no duration)", stacklevel=2)
    tiers: dict[str, list[Span]] = {}
    for name, elements in _anvil_track_times(path, tracks).items():
        spans = []
        for el, start, end in elements:
            if end < start:
                raise FormatError(path, f"track {name!r}: element ends ({end}) before it starts ({start})",
                                  line=el.line)
            if end == start:
                continue
            values = {a.attrib.get("name", ""): a for a in el.findall("attribute")}
            label_node = values.get(attribute) or next((a for n, a in values.items() if n != "score"), None)
            score_node = values.get("score")
            score = None if score_node is None else _number(score_node.text, "score", path, score_node.line)
            spans.append(Span(start, end, label_node.text if label_node is not None else "", session, score))
        tiers[name] = _sorted(spans)
    return tiers


def _anvil_spec_tracks(spec: Path) -> set[str]:
    """Full (``group.track``) names of the track-specs an ANVIL specification declares."""
    root = _parse_xml(spec)
    if root.tag != "annotation-spec":
        raise FormatError(spec, f"not an ANVIL specification: the root element is <{root.tag}>", line=root.line)
    names: set[str] = set()

    def walk(node: _Node, prefix: str) -> None:
        for child in node.children:
            if child.tag == "group":
                walk(child, prefix + _attr(child, "name", spec) + ".")
            elif child.tag == "track-spec":
                names.add(prefix + _attr(child, "name", spec))

    body = root.find("body")
    if body is not None:
        walk(body, "")
    return names


def write_anvil_spec(path: str | os.PathLike, tier_names: Iterable[str], score: bool = False) -> None:
    """Write a minimal ANVIL specification (coding scheme) declaring one track per tier.

    Each tier becomes a ``primary`` track-spec with a free-text ``label`` attribute (and a
    ``score`` attribute when ``score``); dots in a tier name become ANVIL groups
    (``head.nod`` → group ``head``, track ``nod``), as ANVIL names tracks ``group.track``.

    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "spec.xml")
    >>> write_anvil_spec(p, ["nod", "hands.so-what"])
    >>> sorted(_anvil_spec_tracks(Path(p)))
    ['hands.so-what', 'nod']
    """
    root = ET.Element("annotation-spec")
    body = ET.SubElement(root, "body")
    groups: dict[tuple[str, ...], ET.Element] = {(): body}
    for name in tier_names:
        *group_path, track = name.split(".")
        parent = body
        for depth in range(1, len(group_path) + 1):
            key = tuple(group_path[:depth])
            if key not in groups:
                groups[key] = ET.SubElement(parent, "group", name=key[-1])
            parent = groups[key]
        spec = ET.SubElement(parent, "track-spec", name=track, type="primary")
        ET.SubElement(spec, "attribute", name="label", valuetype="String")
        if score:
            ET.SubElement(spec, "attribute", name="score", valuetype="String")
    data = _xml_bytes(root)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_anvil(path: str | os.PathLike, tiers: Tiers, video: str | os.PathLike | None = None,
                spec: str | os.PathLike | None = None) -> None:
    """Write tiers as an ANVIL annotation file, plus its specification when needed.

    ANVIL opens an annotation only together with the specification (coding scheme) that declares
    its tracks. With ``spec=None`` a matching one is written beside the file as
    ``NAME.anvil-spec.xml``; a given ``spec`` that exists must declare every tier (it is checked,
    not changed); one that does not exist is written there (useful to share one spec across
    sessions: write it once with :func:`write_anvil_spec` and all tier names). Each span becomes an
    ``<el>`` of a ``primary`` track with a ``label`` attribute (and ``score`` when it has one).
    The specification and video are referenced by absolute path (see the data-formats page for
    moving files).

    Args:
        path: the ``.anvil`` file.
        tiers: ``{tier name: spans}`` of one session; spans in a track must not overlap.
        video: the session's video, opened by ANVIL with the annotation.
        spec: where the specification is (or is to be written).

    Raises:
        ValueError: overlapping spans, spans of several sessions, or a given specification that
            lacks some of the tiers.
    """
    path = Path(path)
    items = _tier_items(tiers, path)
    _one_session(items, path)
    _no_overlaps(items, path, "an ANVIL track")
    spec_path = path.with_name(path.stem + ".anvil-spec.xml") if spec is None else Path(spec)
    if spec is not None and spec_path.is_file():
        missing = sorted({name for name, _ in items} - _anvil_spec_tracks(spec_path))
        if missing:
            raise ValueError(f"{path}: specification {spec_path} declares no track for tier(s) "
                             f"{', '.join(map(repr, missing))}; add them or let write_anvil write its own")
    else:
        write_anvil_spec(spec_path, [name for name, _ in items],
                         score=any(s.score is not None for _, spans in items for s in spans))

    root = ET.Element("annotation")
    head = ET.SubElement(root, "head")
    ET.SubElement(head, "specification", src=str(spec_path.resolve()))
    if video is not None:
        ET.SubElement(head, "video", src=str(Path(video).resolve()), master="true")
    body = ET.SubElement(root, "body")
    for name, spans in items:
        track = ET.SubElement(body, "track", name=name, type="primary")
        for index, s in enumerate(spans):
            el = ET.SubElement(track, "el", index=str(index), start=_fmt_seconds(s.start), end=_fmt_seconds(s.end))
            ET.SubElement(el, "attribute", name="label").text = s.label
            if s.score is not None:
                ET.SubElement(el, "attribute", name="score").text = repr(float(s.score))
    data = _xml_bytes(root)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


# ----------------------------------------------------------------------------- dispatch

def read_annotations(path: str | os.PathLike, session: str | None = None) -> dict[str, list[Span]]:
    """Read any annotation file by its suffix (``.csv``, ``.TextGrid``, ``.eaf``, ``.anvil``).

    A CSV is one tier named after the file stem (``truth.csv`` → ``{"truth": [...]}``) whose
    sessions come from its ``session`` column; the other formats hold one session's tiers, and
    their spans get ``session`` (default: the file stem).

    Raises:
        FormatError: a missing file, an unknown suffix, or a malformed file.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise FormatError(path, "no such file")
    if suffix == ".csv":
        return {path.stem: read_csv(path, session=session)}
    if suffix == ".textgrid":
        return read_textgrid(path, session=session)
    if suffix == ".eaf":
        return read_eaf(path, session=session)
    if suffix == ".anvil":
        return read_anvil(path, session=session)
    raise FormatError(path, f"unknown annotation format {path.suffix!r}; "
                      f"expected one of {', '.join(ANNOTATION_SUFFIXES)}")


def write_annotations(path: str | os.PathLike, tiers: Tiers | Sequence[Span], **options) -> None:
    """Write tiers in the format named by the suffix (``.csv``, ``.TextGrid``, ``.eaf``, ``.anvil``).

    A CSV holds one tier: pass a list of spans or a one-tier mapping. ``options`` go to the
    format's writer (``duration`` for TextGrid, ``media`` for ELAN, ``video``/``spec`` for ANVIL).

    Raises:
        ValueError: an unknown suffix, several tiers for a CSV, or what the writer rejects.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        if isinstance(tiers, Mapping):
            if len(tiers) != 1:
                raise ValueError(f"{path}: a CSV holds one tier (named by the file), got {len(tiers)}: "
                                 f"{', '.join(map(repr, tiers))}; write one file per tier")
            tiers = next(iter(tiers.values()))
        return write_csv(path, tiers, **options)
    if not isinstance(tiers, Mapping):
        tiers = {path.stem: list(tiers)}
    writers = {".textgrid": write_textgrid, ".eaf": write_eaf, ".anvil": write_anvil}
    if suffix not in writers:
        raise ValueError(f"{path}: unknown annotation format {path.suffix!r}; "
                         f"expected one of {', '.join(ANNOTATION_SUFFIXES)}")
    writers[suffix](path, tiers, **options)


def read_session_tiers(root: str | os.PathLike, name: str) -> dict[str, list[Span]]:
    """Tiers of session ``name`` from ``root/NAME.eaf``, ``root/NAME.TextGrid`` and ``root/NAME.anvil``.

    Suffixes match case-insensitively; absent files are fine (``{}`` when there is none). The
    spans' session is ``name``.

    Raises:
        FormatError: a malformed file, or one tier name in two files (naming both).
    """
    root = Path(root)
    wanted = {suffix.lower() for suffix in SESSION_ANNOTATION_SUFFIXES}
    found = sorted(p for p in root.glob(glob.escape(name) + ".*")
                   if p.stem == name and p.suffix.lower() in wanted and p.is_file())
    tiers: dict[str, list[Span]] = {}
    origin: dict[str, Path] = {}
    for path in found:
        for tier, spans in read_annotations(path, session=name).items():
            if tier in tiers:
                raise FormatError(path, f"tier {tier!r} is also in {origin[tier].name}; rename one of them")
            tiers[tier], origin[tier] = spans, path
    return tiers


def check_spans(spans: Iterable[Span], duration: float, where: str | os.PathLike, tolerance: float = 1e-3) -> None:
    """Check that spans fit a session of ``duration`` seconds.

    Args:
        spans: the spans to check.
        duration: the session's length in seconds.
        where: what to name in the error (the annotation file or the session).
        tolerance: how far (seconds) a span may end after ``duration``; annotation tools round
            times, so allow about half a frame (``0.5 / fps``) when checking against motion.

    Raises:
        FormatError: a span with a negative start, ``end <= start``, or ending after
            ``duration + tolerance``.

    >>> check_spans([Span(0.0, 2.0, "nod")], duration=2.0005, where="s01")
    >>> check_spans([Span(1.0, 3.0, "nod")], duration=2.0, where="s01")
    Traceback (most recent call last):
    ...
    torchgesture.errors.FormatError: s01: span 'nod' 1.000-3.000 s ends after the session (2.000 s)
    """
    for s in spans:
        if s.start < 0 or s.end <= s.start:
            raise FormatError(where, f"span {s.label!r} {s.start:.3f}-{s.end:.3f} s must satisfy 0 <= start < end")
        if s.end > duration + tolerance:
            raise FormatError(where, f"span {s.label!r} {s.start:.3f}-{s.end:.3f} s ends after the session "
                              f"({duration:.3f} s)")
