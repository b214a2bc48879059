"""Retrieval streams with known gesture spans, joined from Bandai-Namco Research Motion clips.

The Bandai-Namco dataset (real optical mocap, 30 fps, CC BY-NC 4.0; never copied into this
repository) labels whole clips, not spans inside them. Joining clips makes long streams whose
ground truth is exactly where each target clip lies. :func:`build_bandai_corpus` writes such a
corpus directory:

- ``bandai_examples.npz``: the example clips of every target, joined (``examples.csv`` points at
  them), disjoint from the streams;
- ``bandai_tune_K.npz`` / ``bandai_search_K.npz``: the remaining target clips and every distractor
  clip (walks, runs, dashes, bows, punches, ...), shuffled and dealt over the streams;
- ``truth.csv`` (every target clip of every session), ``tune.csv`` (the truth of the tune
  streams, for ``torchgesture retrieve --tune``), ``examples.csv``, ``distractors.csv`` (the
  distractor clips, labelled by content) and ``README.md``.

Consecutive clips are joined by ``blend_s`` seconds of interpolation from the last pose of one
to the first pose of the next (angles interpolated along the shorter arc), so a joint never
jumps. Target labels (:data:`TARGETS`): the one-hand ``bye`` (right hand), the two-hand
``byebye``, ``guide``, and the dataset-2 waves, split by hand into ``wave_both``, ``wave_left``
and ``wave_right`` (in the 12-D arm features a left-hand and a right-hand wave move different
joints, so they are different gestures).
"""
from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch

from ..errors import FormatError
from ..io.spans import Span

__all__ = ["TARGETS", "Clip", "bandai_clips", "join_clips", "build_bandai_corpus"]

#: Clip content (file name) → target label; every other content is a distractor.
TARGETS = {"bye": "bye", "byebye": "byebye", "guide": "guide", "wave-both-hands": "wave_both",
           "wave-left-hand": "wave_left", "wave-right-hand": "wave_right"}

_NAME = re.compile(r"dataset-(\d)_(?P<content>[a-z-]+)_(?P<style>[a-z-]+)_(?P<take>\d+)\.bvh$")


@dataclasses.dataclass(frozen=True)
class Clip:
    """One Bandai-Namco take: its file, content (``bye``, ``walk``, ...) and style."""

    path: Path
    content: str
    style: str

    @property
    def name(self) -> str:
        return self.path.stem


def bandai_clips(root: str | os.PathLike) -> list[Clip]:
    """Every ``dataset-*/data/*.bvh`` clip under the Bandai-Namco ``root``, sorted by file name.

    Raises:
        FormatError: ``root`` holds no clip.
    """
    root = Path(root)
    clips = []
    for path in sorted(root.glob("dataset-*/data/*.bvh")):
        m = _NAME.match(path.name)
        if m:
            clips.append(Clip(path, m["content"], m["style"]))
    if not clips:
        raise FormatError(root, "no Bandai-Namco clips (expected dataset-*/data/dataset-N_CONTENT_STYLE_ID.bvh)")
    return clips


def _blend(a: torch.Tensor, b: torch.Tensor, n: int) -> torch.Tensor:
    """``n`` frames going from pose ``a`` (D,) to pose ``b`` (D,), degrees, along the shorter arc."""
    d = torch.remainder(b - a + 180.0, 360.0) - 180.0
    w = (torch.arange(1, n + 1, dtype=a.dtype) / (n + 1)).unsqueeze(1)
    return torch.remainder(a + w * d + 180.0, 360.0) - 180.0


def join_clips(parts: Sequence[Mapping[str, torch.Tensor]], fps: float, blend_s: float = 0.5
               ) -> tuple[dict[str, torch.Tensor], list[tuple[float, float]]]:
    """Concatenate region dicts with ``blend_s`` seconds of interpolation between them.

    Returns the joined regions and each part's ``(start, end)`` in seconds.

    >>> a = {"head": torch.zeros(30, 3)}; b = {"head": torch.full((60, 3), 10.0)}
    >>> joined, spans = join_clips([a, b], fps=30.0, blend_s=0.5)
    >>> joined["head"].shape, spans
    (torch.Size([105, 3]), [(0.0, 1.0), (1.5, 3.5)])
    """
    n = int(round(blend_s * fps))
    keys = sorted(parts[0])
    out = {k: [] for k in keys}
    spans, t = [], 0
    for i, p in enumerate(parts):
        if sorted(p) != keys:
            raise ValueError(f"part {i} has regions {sorted(p)}, expected {keys}")
        if i and n:
            for k in keys:
                out[k].append(_blend(out[k][-1][-1], p[k][0], n))
            t += n
        for k in keys:
            out[k].append(p[k])
        length = next(iter(p.values())).shape[0]
        spans.append((t / fps, (t + length) / fps))
        t += length
    return {k: torch.cat(v) for k, v in out.items()}, spans


def build_bandai_corpus(out_dir: str | os.PathLike, root: str | os.PathLike, n_examples: int = 6, n_tune: int = 3,
                        n_search: int = 3, blend_s: float = 0.5, seed: int = 0,
                        targets: Mapping[str, str] = TARGETS, progress: bool = False) -> dict[str, list[Span]]:
    """Write a retrieval corpus of joined Bandai-Namco clips into ``out_dir`` (see the module docstring).

    For every target label, ``n_examples`` clips (drawn with ``seed``) go to the examples session;
    the other target clips and all distractor clips are shuffled and dealt round-robin over
    ``n_tune`` tune and ``n_search`` search streams.

    Args:
        out_dir: the corpus directory (created; must not hold a corpus already).
        root: the Bandai-Namco directory (with ``dataset-1/`` and ``dataset-2/``).
        n_examples: example clips per target label.
        n_tune, n_search: number of tune and search streams.
        blend_s: seconds of interpolation between consecutive clips.
        seed: the shuffling seed.
        targets: clip content → target label.
        progress: show a progress bar while reading clips.

    Returns:
        ``{"examples": [...], "truth": [...], "tune": [...], "distractors": [...]}`` as written.

    Raises:
        FormatError: ``out_dir`` is a non-empty directory, or ``root`` has no clips.
        ValueError: a target label with fewer than ``n_examples + 1`` clips.
    """
    from tqdm import tqdm

    from ..io.annotations import atomic_path, write_csv
    from ..io.bvh import read_bvh
    from ..io.npz import write_npz

    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FormatError(out, "must be a new or empty directory")
    clips = bandai_clips(root)
    rng = np.random.default_rng(seed)
    by_label: dict[str, list[Clip]] = {}
    distractors = []
    for c in clips:
        (by_label.setdefault(targets[c.content], []) if c.content in targets else distractors).append(c)
    example_clips, stream_clips = [], list(distractors)
    for label, group in sorted(by_label.items()):
        if len(group) <= n_examples:
            raise ValueError(f"target {label!r} has {len(group)} clips; need more than n_examples={n_examples}")
        chosen = set(rng.choice(len(group), n_examples, replace=False).tolist())
        example_clips += [g for i, g in enumerate(group) if i in chosen]
        stream_clips += [g for i, g in enumerate(group) if i not in chosen]
    rng.shuffle(example_clips)
    rng.shuffle(stream_clips)
    names = [f"bandai_tune_{k + 1}" for k in range(n_tune)] + [f"bandai_search_{k + 1}" for k in range(n_search)]
    plan = {"bandai_examples": example_clips}
    plan.update({name: stream_clips[k::len(names)] for k, name in enumerate(names)})

    out.mkdir(parents=True, exist_ok=True)
    tables: dict[str, list[Span]] = {"examples": [], "truth": [], "tune": [], "distractors": []}
    lines = []
    bar = tqdm(total=len(clips), desc="joining clips", unit="clip", disable=not progress)
    for session, group in plan.items():
        parts, fps = [], None
        for c in group:
            s = read_bvh(c.path)
            if fps is not None and s.fps != fps:
                raise FormatError(c.path, f"frame rate {s.fps} differs from the other clips' {fps}")
            fps = s.fps
            parts.append({k: s.region(k) for k in ("head", "hands")})
            bar.update()
        regions, spans = join_clips(parts, fps, blend_s)
        write_npz(out / f"{session}.npz", regions, fps)
        for c, (a, b) in zip(group, spans):
            label = targets.get(c.content)
            span = Span(round(a, 6), round(b, 6), label or c.content, session)
            if label is None:
                tables["distractors"].append(span)
                continue
            tables["truth"].append(span)
            if session == "bandai_examples":
                tables["examples"].append(span)
            elif session.startswith("bandai_tune"):
                tables["tune"].append(span)
        lines.append(f"- `{session}`: {len(group)} clips, {regions['hands'].shape[0] / fps / 60:.1f} min")
    bar.close()
    for name, spans in tables.items():
        write_csv(out / f"{name}.csv", sorted(spans, key=lambda s: (s.session, s.start)))
    counts = {lab: sum(s.label == lab for s in tables["truth"]) for lab in sorted(by_label)}
    readme = ["# Bandai-Namco retrieval corpus", "",
              f"Joined by `torchgesture.datasets.bandai.build_bandai_corpus` (seed {seed}, {n_examples} examples per "
              f"target, blends of {blend_s:g} s) from {Path(root).resolve()}.",
              "Bandai Namco Research Motion Dataset, CC BY-NC 4.0: do not redistribute.", "",
              "Target clips (all sessions): " + ", ".join(f"{k} {v}" for k, v in counts.items()), "", *lines, ""]
    with atomic_path(out / "README.md") as tmp:
        tmp.write_text("\n".join(readme), encoding="utf-8")
    return tables
