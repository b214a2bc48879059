"""Constraint fidelity and plausibility of speech-driven motion: the DBN against the GRU.

Issue #4 (measure the DBN) and issue #7 (compare it with the Lightning GRU), on one protocol:

1. **Corpus**: ``make_corpus(minutes, seed)`` (default 12 minutes, seed 0: 8 sessions, about
   10 minutes of training speech, trains in minutes on 2 cores).
2. **Retrieval** of the five gestures with ``GestureRetriever.default()`` (the head's with the
   angles' velocities appended as features, :data:`VELOCITY`) from the corpus's examples, the
   threshold cross-validated on the ``tune`` sessions (as ``torchgesture retrieve --tune`` and
   the recipes do), searched over every session.
3. **Training** on the retrieved gestures (the paper's protocol: every detection, right or wrong,
   sets the constraint of the frames it covers, the highest score where they overlap; only
   speaking frames) of every session except the held-out ones (the last ``--holdout`` ``search``
   sessions): the head and hands DBN (16 states, motion z-normalised) and GRU (defaults).
4. **Constraint fidelity**: motion synthesized from real speech (the five BEAT2 WAVs) under each
   constraint value held for the whole recording, and under "none"; the fitted retriever of each
   gesture (same examples, same threshold) runs over it. Reported: detections per minute of
   speech of the target gesture with its constraint and without, and their ratio (goal: ≥ 3× for
   nod and shake, ≥ 2× for so_what, to_fro, regress). The same on the held-out sessions' speech
   (synthetic voice) tells a speech-domain effect from a model effect.
5. **Plausibility** on the held-out sessions: their speech → motion (constraint from the
   detections there, and none) → first canonical correlation with the recorded motion and angular
   speed statistics, on the speaking frames; a chance level for the correlation (the synthesized
   motion shifted circularly by half its length). The real BEAT2 take 2_scott_0_1_1 (motion +
   speech) is a real-speech reference for the speed statistics (and, for the record, its CCA).

Generators: ``DBN (Viterbi)`` (the default synthesis) and ``DBN (MMSE)`` are one trained DBN
with the two synthesis methods; ``DBN (exclusive)`` is the DBN of :data:`FIDELITY`
(exclusive states with held means); ``GRU`` is :class:`~torchgesture.models.GRUGenerator`; all with
the default slerp smoothing (0.03 s). An ablation of the DBN (shared vs exclusive states;
Viterbi, MMSE or a posterior sample; smoothing 0.1 vs 0.03 s; speech stream weight 1 or 0.3)
runs the same fidelity test on the BEAT2 speech. A *ceiling* runs the detectors over the planted
gestures of the training sessions back to back: the detections per minute of real gestures,
and the ratio a generator of nothing but real gestures would reach. *Over corpus seeds*
(``--seeds``, default 0-7): the fidelity test of the DBN variants of :data:`VARIANTS` (shared,
exclusive states with their motion means held, deltas) on a new corpus,
retrieval and DBN per seed, and how many of the (seed, gesture) goals each meets. Seeds are
fixed (corpus, k-means, Lightning). Writes section ``synthesis`` of docs/results.md and two
figures (``synthesis_fidelity.png``, ``synthesis_trajectories.png``).

    python benchmarks/synthesis_eval.py            # the full run (about 10 min on 2 busy cores)
    python benchmarks/synthesis_eval.py --seeds 0,1,2,3 --no-write   # fewer seeds, print only
    python benchmarks/synthesis_eval.py --quick    # tiny corpus, few iterations: a smoke run
                                                   # (writes WORK/synthesis.md, not the docs)
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from torchgesture.dbn import DEFAULT_SMOOTHING
from torchgesture.io.spans import Span

#: The paper's gestures by region.
GESTURES = {"head": ("nod", "shake"), "hands": ("so_what", "to_fro", "regress")}
#: The issue's goal for the ratio of detections/min with the constraint to without.
GOALS = {"nod": 3.0, "shake": 3.0, "so_what": 2.0, "to_fro": 2.0, "regress": 2.0}
#: BEAT2 takes whose speech drives the fidelity test; the first has recorded motion too.
BEAT2_TAKES = ("2_scott_0_1_1", "2_scott_0_2_2", "2_scott_0_3_3", "2_scott_0_4_4", "2_scott_0_5_5")
#: The generator of the DBN of :data:`FIDELITY`.
FIDELITY_DBN = "DBN (exclusive)"
GENERATORS = ("DBN (Viterbi)", "DBN (MMSE)", FIDELITY_DBN, "GRU")
#: The DBN options of :data:`FIDELITY_DBN`, the variant that met the most goals over the corpus
#: seeds 0-7 (docs/dbn.md): per region 16 states, 6 (head) or 4 (hands) reserved for each gesture
#: with their motion means held at their k-means centres, 4 shared.
FIDELITY = {"exclusive": {"head": 6, "hands": 4}, "shared": 4, "mean_prior": math.inf}
#: Detector features per region: the head's gestures are velocity bursts on a drifting posture,
#: which the angles with their velocities find far more precisely (docs/dbn.md, "Cleaner head
#: labels"); the hands' detectors see the angles, as the paper's.
VELOCITY = {"head": True, "hands": False}
#: DBN variants of the ablation: (exclusive states per gesture, method, smoothing in s, speech
#: stream weight); the last two down-weight the speech (``synthesize(speech_weight=)``).
ABLATION = (tuple((e, m, tau, 1.0) for e in (0, 4) for m in ("viterbi", "mmse", "sample") for tau in (0.1, 0.03))
            + ((0, "viterbi", 0.03, 0.3), (4, "viterbi", 0.03, 0.3)))
#: DBN variants compared over corpus seeds: (name, model options, synthesize options). Model
#: options: ``exclusive`` states per gesture and ``shared`` states (an int, or ``{region: int}``;
#: without ``shared`` the model has ``Config.n_states`` states in all), the rest go to
#: :class:`~torchgesture.dbn.ConstrainedDBN`.
#: (The chains, speech weights, minimum durations and the other splits measured before deltas
#: existed are in docs/dbn.md; none came near the rows kept here.)
SPLIT = {"exclusive": {"head": 6, "hands": 4}, "shared": {"head": 4, "hands": 16}}
VARIANTS = (
    ("16 shared (default)", {"shared": 16}, {}),
    ("exclusive 6 / 4 + 4 / 16 shared, mean prior ∞", SPLIT | {"mean_prior": math.inf}, {}),
    ("exclusive 6 / 4 + 4 shared, mean prior ∞", FIDELITY, {}),
    ("exclusive 6 / 4 + 4 shared, mean prior ∞, deltas", FIDELITY | {"deltas": True}, {}),
)


@dataclasses.dataclass
class Config:
    """Sizes of one run (``--quick`` shrinks them)."""

    minutes: float = 12.0
    session_minutes: float = 1.5
    seed: int = 0
    examples_per_gesture: int = 8
    holdout: int = 2
    n_states: int = 16
    exclusive: int = 4            # states per gesture of the ablation's exclusive-state DBN
    dbn_iter: int = 100
    gru_epochs: int = 100
    seconds: float = 0.0          # crop each driving recording to this many seconds (0: whole)
    angles_head: bool = False     # head detectors on the angles alone (the comparison of docs/dbn.md)
    seeds: tuple[int, ...] = ()   # corpus seeds of the VARIANTS comparison (empty: none)
    progress: bool = True

    @classmethod
    def quick(cls, **kw) -> Config:
        return cls(**({"minutes": 4.0, "session_minutes": 0.6, "examples_per_gesture": 3, "holdout": 1, "n_states": 6, "exclusive": 1, "dbn_iter": 5,
                       "gru_epochs": 2, "seconds": 20.0} | kw))


def stage(title: str) -> float:
    print(f"\n== {title}", flush=True)
    return time.perf_counter()


def log(text: str) -> None:
    print(text, flush=True)


# ------------------------------------------------------------------------------------- data
def make(corpus: Path, cfg: Config) -> Path:
    """The synthetic corpus (reused when ``corpus`` already holds one)."""
    from torchgesture.datasets.synthetic import make_corpus

    if (corpus / "splits.csv").is_file():
        log(f"{corpus}: using the existing corpus")
        return corpus
    make_corpus(corpus, minutes=cfg.minutes, seed=cfg.seed, session_minutes=cfg.session_minutes,
                examples_per_gesture=cfg.examples_per_gesture, overwrite=True, progress=cfg.progress)
    return corpus


def splits(corpus: Path) -> tuple[dict[str, str], list[str], list[str]]:
    """``({session: split}, training sessions, held-out sessions)``: the held-out ones are the last
    ``search`` sessions (never examples nor tune sessions, so no threshold or example saw them)."""
    from torchgesture.datasets.synthetic import read_splits

    split = read_splits(corpus / "splits.csv")
    return split, sorted(split), sorted(n for n, s in split.items() if s == "search")


def retrieve_all(corpus: Path, progress: bool, angles_head: bool = False) -> dict[str, tuple[object, list[Span]]]:
    """``{gesture: (fitted GestureRetriever, detections over every session)}``, threshold by
    3-fold CV on the tune sessions; the features of :data:`VELOCITY` (``GestureRetriever(velocity=True)``
    for the head, the ``+velocity`` variant of ``benchmarks/retrieval_peers.py``). ``angles_head``:
    the head detectors see the angles alone, to measure how much the labels' quality matters."""
    from torchgesture.evaluate import precision_recall_f
    from torchgesture.io.annotations import read_csv
    from torchgesture.retrieval import GestureRetriever

    split = splits(corpus)[0]
    tune = sorted(n for n, s in split.items() if s == "tune")
    truth = read_csv(corpus / "truth.csv")
    out = {}
    for region, gestures in GESTURES.items():
        for g in gestures:
            t0 = time.perf_counter()
            r = GestureRetriever.default(velocity=VELOCITY[region] and not (angles_head and region == "head"))
            r.fit(corpus, corpus / "examples.csv", g, region)
            r.fit_threshold([s for s in truth if s.session in tune], sessions=tune)
            found = r.retrieve(progress=progress)
            p = precision_recall_f(found, truth, g, sorted(split))
            log(f"{g}: {len(found)} detections, precision {p.precision:.2f}, recall {p.recall:.2f} against the "
                f"planted truth; threshold {r.decision_threshold:.4g}; {time.perf_counter() - t0:.1f} s")
            out[g] = (r, found)
    return out


# --------------------------------------------------------------------------------- training
def train(corpus: Path, detections: dict, train_sessions: list[str], cfg: Config) -> dict:
    """``{region: {"data": TrainingSequences, "DBN": ConstrainedDBN, "DBN (exclusive)":
    ConstrainedDBN (:data:`FIDELITY`), "GRU": GRUGenerator}}``."""
    from torchgesture.features import ZNorm
    from torchgesture.generators import training_sequences
    from torchgesture.models import GRUGenerator

    spans = [s for _, found in detections.values() for s in found]
    out = {}
    for region, gestures in GESTURES.items():
        data = training_sequences(corpus, spans, region, labels=gestures, progress=cfg.progress)
        speech, motion, constraint = data.runs(train_sessions)
        frames = sum(s.shape[0] for s in speech)
        counts = torch.bincount(torch.cat(constraint), minlength=len(data.labels)).tolist()
        log(f"{region}: {frames} speaking frames ({frames / data.fps / 60:.1f} min) in {len(speech)} runs of "
            f"{len(train_sessions)} sessions; constraint frames " + ", ".join(f"{l} {n}" for l, n in zip(data.labels, counts)))
        t0 = time.perf_counter()
        norm = ZNorm().fit(motion)
        dbn = fit_dbn(data, train_sessions, cfg, norm=norm, verbose=cfg.progress)
        t_dbn = time.perf_counter() - t0
        fidelity_dbn = fit_dbn(data, train_sessions, cfg, norm=norm, **region_options(FIDELITY, region))
        t0 = time.perf_counter()
        gru = GRUGenerator(n_constraints=len(data.labels), max_epochs=cfg.gru_epochs, seed=cfg.seed, region=region,
                           constraint_labels=data.labels, fps=data.fps, chunk_frames=round(4 * data.fps))
        gru.fit(speech, motion, constraint)
        t_gru = time.perf_counter() - t0
        log(f"{region}: DBN {dbn.n_iter_} EM iterations in {t_dbn:.0f} s; GRU {gru.n_epochs_} epochs in {t_gru:.0f} s")
        out[region] = {"data": data, "DBN": dbn, FIDELITY_DBN: fidelity_dbn, "GRU": gru, "frames": frames, "constraint_frames": counts,
                       "seconds": {"DBN": t_dbn, "GRU": t_gru}, "dbn_iter": dbn.n_iter_, "gru_epochs": gru.n_epochs_}
    return out


def synthesizer(models: dict, name: str):
    """``f(speech, constraint, speaking) -> motion`` of one generator of a region."""
    if name in ("GRU", FIDELITY_DBN):
        return lambda s, c, sp: models[name].synthesize(s, c, speaking=sp)
    method = "viterbi" if "Viterbi" in name else "mmse"
    return lambda s, c, sp: models["DBN"].synthesize(s, c, speaking=sp, method=method)


# ------------------------------------------------------------------------------- detection
def detect(retriever, motions: dict[str, torch.Tensor], region: str, fps: float, folder: Path,
           threshold: float | None = None) -> dict[str, list[Span]]:
    """Run a fitted retriever (its examples, normalisation and threshold) over synthesized clips:
    ``{clip name: detections}``. The clips are written as NPZ sessions of a corpus of their own,
    which the retriever searches (:meth:`GestureRetriever.search`). ``threshold=-inf`` returns
    every scored candidate (to apply several thresholds)."""
    from torchgesture.io.npz import write_npz

    folder.mkdir(parents=True, exist_ok=True)
    for name, m in motions.items():
        write_npz(folder / f"{name}.npz", {region: m}, fps)
    found = retriever.search(folder, list(motions), threshold=threshold)
    return {name: [d for d in found if d.session == name] for name in motions}


@dataclasses.dataclass
class Speech:
    """One driving recording: ``(T, 6)`` prosody and the ``(T,)`` speaking mask."""

    name: str
    features: torch.Tensor
    speaking: torch.Tensor

    def minutes(self, fps: float) -> float:
        return float(self.speaking.sum()) / fps / 60


def beat2_speech(wavs: list[Path], fps: float, seconds: float) -> list[Speech]:
    """Prosody of each WAV (the words of ``NAME.TextGrid`` decide the speaking frames when it
    exists), cropped to ``seconds`` (0: whole)."""
    from torchgesture.speech import prosody_from_file

    out = []
    for wav in wavs:
        tg = wav.with_suffix(".TextGrid")
        p = prosody_from_file(wav, fps, textgrid=tg if tg.is_file() else None)
        n = p.n_frames if seconds <= 0 else min(p.n_frames, round(seconds * fps))
        out.append(Speech(wav.stem, p.features[:n], p.speaking[:n]))
    return out


def fidelity(models: dict, detections: dict, speech: list[Speech], work: Path, tag: str, progress: bool,
             generators: dict | None = None) -> list[dict]:
    """Detections of every gesture of a region in motion synthesized under every constraint value.

    ``generators``: ``{name: {region: f(speech, constraint, speaking)}}`` (default: :data:`GENERATORS`).
    Returns rows ``{generator, region, constraint, target, count, count_strict, minutes}``:
    detections at the retriever's threshold (cross-validated) and at its examples-only threshold,
    minutes of speech."""
    from tqdm.auto import tqdm

    from torchgesture.retrieval import apply_threshold

    if generators is None:
        generators = {gen: {region: synthesizer(models[region], gen) for region in GESTURES} for gen in GENERATORS}
    rows = []
    jobs = [(region, gen) for region in GESTURES for gen in generators]
    for region, gen in tqdm(jobs, desc=f"fidelity ({tag})", disable=not progress):
        m = models[region]
        fps, labels = m["data"].fps, m["data"].labels
        synth = generators[gen][region]
        clips, minutes = {}, {}
        for c in labels:
            out = synth([s.features for s in speech], c, [s.speaking for s in speech])
            for s, motion in zip(speech, out):
                clips[f"{c}__{s.name}"] = motion
            minutes[c] = sum(s.minutes(fps) for s in speech)
        folder = work / "synth" / tag / f"{region}_{''.join(ch if ch.isalnum() else '_' for ch in gen)}"
        for target in GESTURES[region]:
            r = detections[target][0]
            found = detect(r, clips, region, fps, folder, threshold=-math.inf)
            for c in labels:
                cands = [d for k, v in found.items() if k.split("__")[0] == c for d in v]
                rows.append({"generator": gen, "region": region, "constraint": c, "target": target,
                             "count": len(apply_threshold(cands, r.decision_threshold)),
                             "count_strict": len(apply_threshold(cands, max(r.decision_threshold, r.default_threshold_))),
                             "minutes": minutes[c]})
        if tag == "beat2" and gen in ("DBN (Viterbi)", FIDELITY_DBN, "GRU"):
            m.setdefault("clips", {})[gen] = {k: v for k, v in clips.items() if k.endswith(speech[0].name)}
    return rows


def ablation(models: dict, detections: dict, speech: list[Speech], train_sessions: list[str], cfg: Config,
             work: Path) -> list[dict]:
    """:func:`fidelity` of the DBN variants of :data:`ABLATION` (a DBN with ``cfg.exclusive``
    exclusive states per gesture is trained for the exclusive ones)."""
    exclusive = {region: fit_dbn(models[region]["data"], train_sessions, cfg, norm=models[region]["DBN"].motion_norm,
                                 exclusive=cfg.exclusive) for region in GESTURES}
    generators = {}
    for e, method, tau, w in ABLATION:
        name = f"{'exclusive' if e else 'shared'} states, {method}, τ = {tau:g} s" + (f", speech weight {w:g}" if w != 1 else "")
        generators[name] = {
            region: (lambda s, c, sp, d=(exclusive[region] if e else models[region]["DBN"]), mth=method, t=tau, w=w:
                     d.synthesize(s, c, speaking=sp, method=mth, smoothing=t, speech_weight=w))
            for region in GESTURES}
    return fidelity(models, detections, speech, work, "ablation", cfg.progress, generators)


def region_options(options: dict, region: str) -> dict:
    """Model options with ``{region: value}`` entries resolved for ``region``."""
    return {k: v[region] if isinstance(v, dict) else v for k, v in options.items()}


def fit_dbn(data, train_sessions: list[str], cfg: Config, norm=None, exclusive: int = 0, shared: int | None = None,
            **options):
    """The DBN of one region on the speaking runs of ``train_sessions`` (motion z-normalised by
    ``norm``, fitted here when ``None``): ``exclusive`` states for each gesture and ``shared``
    states (``None``: ``cfg.n_states`` in all); other options go to
    :class:`~torchgesture.dbn.ConstrainedDBN`."""
    from torchgesture.dbn import ConstrainedDBN
    from torchgesture.features import ZNorm

    speech, motion, constraint = data.runs(train_sessions)
    norm = norm or ZNorm().fit(motion)
    gestures = [g for g in data.labels if g != "none"]
    n_states = cfg.n_states if shared is None else shared + exclusive * len(gestures)
    return ConstrainedDBN(n_states=n_states, n_constraints=len(data.labels), seed=cfg.seed, max_iter=cfg.dbn_iter,
                          region=data.region, constraint_labels=data.labels, fps=data.fps, motion_norm=norm,
                          exclusive_states={g: exclusive for g in gestures} if exclusive else None,
                          **options).fit(speech, [norm.transform(m) for m in motion], constraint)


def variant_rows(corpus: Path, detections: dict, train_sessions: list[str], speech: list[Speech], cfg: Config,
                 work: Path, variants=VARIANTS) -> list[dict]:
    """:func:`fidelity` of every DBN variant on one corpus (its retrieved gestures) and the driving
    ``speech``: one DBN per region and distinct model options, each synthesized with its options."""
    from torchgesture.generators import training_sequences

    spans = [s for _, found in detections.values() for s in found]
    data = {region: training_sequences(corpus, spans, region, labels=gestures, progress=False)
            for region, gestures in GESTURES.items()}
    fitted, generators = {}, {}
    for name, model_options, synth_options in variants:
        key = repr(sorted(model_options.items()))
        if key not in fitted:
            fitted[key] = {region: fit_dbn(data[region], train_sessions, cfg,
                                           **region_options(model_options, region))
                           for region in GESTURES}
        generators[name] = {region: (lambda s, c, sp, d=fitted[key][region], o=synth_options:
                                     d.synthesize(s, c, speaking=sp, **o)) for region in GESTURES}
    return fidelity({region: {"data": data[region]} for region in GESTURES}, detections, speech, work,
                    f"variants_{cfg.seed}", cfg.progress, generators)


def seed_comparison(res: dict, cfg: Config, work: Path, variants=VARIANTS) -> dict[int, list[dict]]:
    """``{seed: variant rows}`` over ``cfg.seeds``: the run's own corpus and detections for its
    seed; for every other seed a new corpus (same sizes), retrieval and DBNs, as stages 1-3."""
    out = {}
    for seed in cfg.seeds:
        t0 = time.perf_counter()
        if seed == cfg.seed:
            corpus, detections, train_sessions = res["corpus"], res["detections_found"], res["train"]
        else:
            scfg = dataclasses.replace(cfg, seed=seed)
            corpus = make(work / f"corpus_seed{seed}", scfg)
            _, sessions, search = splits(corpus)
            heldout = search[-cfg.holdout:] if cfg.holdout else []
            train_sessions = [n for n in sessions if n not in heldout]
            detections = retrieve_all(corpus, cfg.progress, cfg.angles_head)
        out[seed] = variant_rows(corpus, detections, train_sessions, res["speech"], dataclasses.replace(cfg, seed=seed),
                                 work, variants)
        log(f"seed {seed}: {len(variants)} variants ({time.perf_counter() - t0:.0f} s)")
    return out


def goals_met(rows: list[dict], gen: str) -> dict[str, bool]:
    """Per gesture: does ``gen`` reach the issue's ratio (``∞``, detections only with the constraint, counts)?"""
    return {g: ratio(rows, gen, g) >= GOALS[g] for g in GOALS}


def seed_table(by_seed: dict[int, list[dict]]) -> str:
    """Ratios per seed of every variant, the seeds that meet each goal, and the goals met in all."""
    seeds = sorted(by_seed)
    gens = list(dict.fromkeys(r["generator"] for rows in by_seed.values() for r in rows))
    lines = ["| variant | " + " | ".join(f"{g} (≥ {GOALS[g]:g})" for g in GOALS) + f" | goals met (of {len(seeds) * len(GOALS)}) |",
             "|---|" + "---:|" * (len(GOALS) + 1)]
    for gen in gens:
        cells, total = [], 0
        for g in GOALS:
            met = sum(goals_met(by_seed[s], gen)[g] for s in seeds)
            total += met
            cells.append(" / ".join(_fmt_ratio(ratio(by_seed[s], gen, g)) for s in seeds) + f" ({met}/{len(seeds)})")
        lines.append(f"| {gen} | " + " | ".join(cells) + f" | {total} |")
    return "\n".join(lines)


def ceiling(corpus: Path, detections: dict, models: dict, sessions: list[str], work: Path) -> dict[str, tuple[int, int, float]]:
    """How often each detector fires on *real* gestures back to back: the planted gestures of
    ``sessions`` (``truth.csv``) concatenated into one clip, searched like the synthesized clips.
    ``{gesture: (planted gestures, detections, minutes)}``. ``ceiling / unconstrained rate`` is the
    fidelity ratio that a generator producing nothing but real gestures under the constraint would
    reach against a given unconstrained motion."""
    from torchgesture.io.annotations import read_csv

    truth = read_csv(corpus / "truth.csv")
    out = {}
    for region, gestures in GESTURES.items():
        data = models[region]["data"]
        for g in gestures:
            parts = []
            for span in truth:
                if span.label == g and span.session in sessions:
                    x = data.motion[data.sessions.index(span.session)]
                    parts.append(x[round(span.start * data.fps):round(span.end * data.fps)])
            if not parts:
                out[g] = (0, 0, 0.0)
                continue
            clip = torch.cat(parts).float()
            found = detect(detections[g][0], {"clip": clip}, region, data.fps, work / "ceiling" / g)["clip"]
            out[g] = (len(parts), len(found), clip.shape[0] / data.fps / 60)
    return out


def ceiling_table(res: dict) -> str:
    lines = ["| gesture | planted gestures (min) | detections (per min) | DBN (Viterbi) without constraint, per min "
             "| ratio of real gestures | goal |", "|---|---:|---:|---:|---:|---:|"]
    for g, (n, found, mins) in res["ceiling"].items():
        c0, m0 = rate(res["beat2"], "DBN (Viterbi)", g, "none")
        top = found / mins if mins else math.nan
        bound = (top / (c0 / m0)) if c0 else math.inf
        lines.append(f"| {g} | {n} ({mins:.1f}) | {found} ({top:.1f}) | {c0 / m0:.1f} | {_fmt_ratio(bound)} | ≥ {GOALS[g]:g}× |")
    return "\n".join(lines)


def ablation_table(rows: list[dict]) -> str:
    gens = list(dict.fromkeys(r["generator"] for r in rows))
    targets = [g for gs in GESTURES.values() for g in gs]
    lines = ["| DBN variant | " + " | ".join(targets) + " |", "|---|" + "---:|" * len(targets)]
    for gen in gens:
        cells = []
        for g in targets:
            c1, c0 = rate(rows, gen, g, g)[0], rate(rows, gen, g, "none")[0]
            cells.append(f"{_fmt_ratio(ratio(rows, gen, g))} ({c1}/{c0})")
        lines.append(f"| {gen} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def rate(rows: list[dict], gen: str, target: str, constraint: str, key: str = "count") -> tuple[int, float]:
    (row,) = [r for r in rows if r["generator"] == gen and r["target"] == target and r["constraint"] == constraint]
    return row[key], row["minutes"]


def ratio(rows, gen, target, key: str = "count") -> float:
    c1, m1 = rate(rows, gen, target, target, key)
    c0, m0 = rate(rows, gen, target, "none", key)
    if c0 == 0:
        return math.inf if c1 else math.nan
    return (c1 / m1) / (c0 / m0)


# ----------------------------------------------------------------------------- plausibility
def plausibility(models: dict, heldout: list[str], reference) -> list[dict]:
    """CCA and angular speed of synthesized against recorded motion on the speaking frames of the
    held-out sessions (and of the BEAT2 take, when given)."""
    from torchgesture.evaluate_synthesis import (
        canonical_correlation,
        velocity_statistics,
    )
    from torchgesture.generators import speaking_runs

    def runs(x, mask):
        return [x[a:b] for a, b in speaking_runs(mask)]

    def speed(seqs, fps):
        v = velocity_statistics(seqs, fps)
        return float(v.mean.mean()), float(v.std.mean())

    rows = []
    for region in GESTURES:
        m = models[region]
        data, fps = m["data"], m["data"].fps
        idx = [data.sessions.index(n) for n in heldout]
        recorded = [r for i in idx for r in runs(data.motion[i], data.speaking[i])]
        sources = [("held-out synthetic", [data.speech[i] for i in idx], [data.speaking[i] for i in idx], recorded,
                    {"retrieved": [data.constraint[i] for i in idx], "none": "none"})]
        if reference is not None:
            ref_speech, ref_speaking, ref_motion = reference[0], reference[1], reference[2][region]
            sources.append(("BEAT2 2_scott_0_1_1", [ref_speech], [ref_speaking], runs(ref_motion, ref_speaking),
                            {"none": "none"}))
        for source, speech, speaking, rec, constraints in sources:
            vm, vs = speed(rec, fps)
            rows.append({"region": region, "source": source, "generator": "recorded", "constraint": "-",
                         "cca": math.nan, "chance": math.nan, "speed": vm, "speed_std": vs,
                         "frames": sum(r.shape[0] for r in rec)})
            for gen in GENERATORS:
                synth = synthesizer(m, gen)
                for cname, cons in constraints.items():
                    out = synth(speech, cons, speaking)
                    syn = [r for o, sp in zip(out, speaking) for r in runs(o, sp)]
                    a, b = torch.cat(syn), torch.cat(rec)
                    sm, ss = speed(syn, fps)
                    rows.append({"region": region, "source": source, "generator": gen, "constraint": cname,
                                 "cca": canonical_correlation(a, b),
                                 "chance": canonical_correlation(torch.roll(a, a.shape[0] // 2, 0), b),
                                 "speed": sm, "speed_std": ss, "frames": a.shape[0]})
    return rows


def beat2_reference(data_dir: Path, fps: float):
    """``(speech (T, 6), speaking (T,), {region: recorded motion})`` of 2_scott_0_1_1, or None."""
    from torchgesture.features import resample
    from torchgesture.io import read_motion
    from torchgesture.speech import prosody_from_file

    npz, wav = data_dir / "2_scott_0_1_1.npz", data_dir / "2_scott_0_1_1.wav"
    if not (npz.is_file() and wav.is_file()):
        return None
    session = read_motion(npz)
    motion = {r: (resample(session.region(r), session.fps, fps) if session.fps != fps else session.region(r)).float()
              for r in GESTURES}
    T = next(iter(motion.values())).shape[0]
    tg = wav.with_suffix(".TextGrid")
    p = prosody_from_file(wav, fps, n_frames=T, textgrid=tg if tg.is_file() else None)
    return p.features, p.speaking, motion


# ---------------------------------------------------------------------------------- report
def _fmt_ratio(x: float) -> str:
    return "∞" if math.isinf(x) else ("-" if math.isnan(x) else f"{x:.2f}")


def fidelity_table(rows: list[dict], note: str) -> str:
    lines = [note, "", "| gesture | goal | generator | with constraint: detections (per min) | without: detections "
             "(per min) | ratio | goal met | strict threshold: with / without (ratio) |", "|---|---:|---|---:|---:|---:|---|---:|"]
    for gestures in GESTURES.values():
        for g in gestures:
            for gen in GENERATORS:
                c1, m1 = rate(rows, gen, g, g)
                c0, m0 = rate(rows, gen, g, "none")
                x = ratio(rows, gen, g)
                met = "yes" if x >= GOALS[g] else "**no**"
                s1, s0 = rate(rows, gen, g, g, "count_strict")[0], rate(rows, gen, g, "none", "count_strict")[0]
                lines.append(f"| {g} | ≥ {GOALS[g]:g}× | {gen} | {c1} ({c1 / m1:.2f}) | {c0} ({c0 / m0:.2f}) | "
                             f"{_fmt_ratio(x)} | {met} | {s1} / {s0} ({_fmt_ratio(ratio(rows, gen, g, 'count_strict'))}) |")
    return "\n".join(lines)


def specificity_table(rows: list[dict], gen: str) -> str:
    """Detections/min of every target under every constraint (one generator)."""
    lines = []
    for region, gestures in GESTURES.items():
        labels = ["none", *gestures]
        lines += [f"*{region}, {gen}* — detections per minute of speech (rows: constraint; columns: detected gesture)", "",
                  "| constraint | " + " | ".join(gestures) + " |", "|---|" + "---:|" * len(gestures)]
        for c in labels:
            cells = []
            for g in gestures:
                n, mins = rate(rows, gen, g, c)
                cells.append(f"{n / mins:.2f}")
            lines.append(f"| {c} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def plausibility_table(rows: list[dict]) -> str:
    lines = ["| region | speech | generator | constraint | CCA | CCA chance | mean speed [°/s] | speed std [°/s] | frames |",
             "|---|---|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        cca = "-" if math.isnan(r["cca"]) else f"{r['cca']:.3f}"
        chance = "-" if math.isnan(r["chance"]) else f"{r['chance']:.3f}"
        lines.append(f"| {r['region']} | {r['source']} | {r['generator']} | {r['constraint']} | {cca} | {chance} | "
                     f"{r['speed']:.1f} | {r['speed_std']:.1f} | {r['frames']} |")
    return "\n".join(lines)


def figures(rows: list[dict], models: dict, speech: Speech, fidelity_png: Path, trajectories_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    targets = [g for gs in GESTURES.values() for g in gs]
    fig, axes = plt.subplots(1, len(GENERATORS), figsize=(4.2 * len(GENERATORS), 3.4), sharey=True)
    for ax, gen in zip(axes, GENERATORS):
        x = torch.arange(len(targets)).float()
        with_c = [rate(rows, gen, g, g)[0] / rate(rows, gen, g, g)[1] for g in targets]
        without = [rate(rows, gen, g, "none")[0] / rate(rows, gen, g, "none")[1] for g in targets]
        ax.bar(x - 0.2, with_c, 0.4, label="with its constraint")
        ax.bar(x + 0.2, without, 0.4, label="constraint none")
        ax.set_xticks(x.tolist(), targets, rotation=30)
        ax.set_title(gen)
    axes[0].set_ylabel("detections / min of speech")
    axes[0].legend(fontsize=8)
    fig.suptitle("Retrieved gestures in motion synthesized from BEAT2 speech")
    fig.tight_layout()
    fig.savefig(fidelity_png, dpi=110)
    plt.close(fig)

    fps = models["head"]["data"].fps
    n = min(speech.features.shape[0], round(20 * fps))
    t = torch.arange(n) / fps
    gens = ["DBN (Viterbi)", FIDELITY_DBN, "GRU"]
    fig, axes = plt.subplots(len(gens), 2, figsize=(11, 2.6 * len(gens)), sharex=True)
    for row, gen in zip(axes, gens):
        clips = models["head"]["clips"][gen]
        for c in models["head"]["data"].labels:
            m = clips[f"{c}__{speech.name}"]
            row[0].plot(t, m[:n, 1], label=c, lw=1)
            row[1].plot(t, m[:n, 0], label=c, lw=1)
        row[0].set_ylabel(f"{gen}\nhead pitch [°]")
        row[1].set_ylabel("head yaw [°]")
        for ax in row:
            ax.fill_between(t, *ax.get_ylim(), where=~speech.speaking[:n], color="0.9", step="mid")
    axes[0][0].legend(fontsize=8, ncol=3)
    for ax in axes[-1]:
        ax.set_xlabel(f"seconds of {speech.name} (grey: not speaking)")
    fig.tight_layout()
    fig.savefig(trajectories_png, dpi=110)
    plt.close(fig)


# -------------------------------------------------------------------------------------- run
def run(cfg: Config, work: Path, data_dir: Path, wavs: list[Path] | None = None, corpus: Path | None = None) -> dict:
    """Every stage; returns the measured figures (see :func:`markdown`)."""
    began = time.perf_counter()
    t0 = stage(f"1/6 synthetic corpus ({cfg.minutes:g} min, seed {cfg.seed})")
    corpus = make(corpus or work / "corpus", cfg)
    split, sessions, search = splits(corpus)
    heldout = search[-cfg.holdout:] if cfg.holdout else []
    train_sessions = [n for n in sessions if n not in heldout]
    log(f"{len(sessions)} sessions; training on {', '.join(train_sessions)}; held out {', '.join(heldout)} "
        f"({time.perf_counter() - t0:.0f} s)")

    t0 = stage("2/6 retrieval of the five gestures (threshold by 3-fold CV on the tune sessions)")
    detections = retrieve_all(corpus, cfg.progress, cfg.angles_head)
    log(f"({time.perf_counter() - t0:.0f} s)")

    t0 = stage("3/6 training the DBN and the GRU (head, hands) on the retrieved gestures")
    models = train(corpus, detections, train_sessions, cfg)
    fps = models["head"]["data"].fps
    log(f"({time.perf_counter() - t0:.0f} s)")

    t0 = stage("4/6 constraint fidelity: synthesize under every constraint, run the detectors")
    wavs = [data_dir / f"{t}.wav" for t in BEAT2_TAKES] if wavs is None else list(wavs)
    speech = beat2_speech(wavs, fps, cfg.seconds)
    beat2_rows = fidelity(models, detections, speech, work, "beat2", cfg.progress)
    held = []
    for n in heldout:
        d = models["head"]["data"]
        i = d.sessions.index(n)
        n_frames = d.speech[i].shape[0] if cfg.seconds <= 0 else min(d.speech[i].shape[0], round(cfg.seconds * fps))
        held.append(Speech(n, d.speech[i][:n_frames], d.speaking[i][:n_frames]))
    synth_rows = fidelity(models, detections, held, work, "heldout", cfg.progress) if held else []
    log("ablation of the DBN (shared/exclusive states, Viterbi/MMSE/sample, smoothing 0.1/0.03 s, speech weight)")
    ablation_rows = ablation(models, detections, speech, train_sessions, cfg, work)
    top = ceiling(corpus, detections, models, train_sessions, work)
    log("planted gestures back to back (detections/min): "
        + ", ".join(f"{g} {f / m:.1f}" if m else f"{g} -" for g, (_, f, m) in top.items()))
    log(f"({time.perf_counter() - t0:.0f} s)")

    t0 = stage("5/6 plausibility: CCA and angular speed against recorded motion")
    reference = beat2_reference(data_dir, fps)
    plaus = plausibility(models, heldout, reference) if heldout else []
    log(f"({time.perf_counter() - t0:.0f} s)")

    recorded_rate = {}
    for g, (_, found) in detections.items():
        minutes = sum(float(models[r]["data"].speaking[i].sum()) for r in GESTURES if g in GESTURES[r]
                      for i in range(len(models[r]["data"].sessions))) / fps / 60
        in_speech = 0
        for d in found:
            region = "head" if g in GESTURES["head"] else "hands"
            data = models[region]["data"]
            sp = data.speaking[data.sessions.index(d.session)]
            in_speech += bool(sp[min(round(0.5 * (d.start + d.end) * fps), sp.shape[0] - 1)])
        recorded_rate[g] = (in_speech, minutes)
    res = {"config": cfg, "corpus": corpus, "sessions": sessions, "train": train_sessions, "heldout": heldout,
            "split": split, "detections": {g: len(f) for g, (_, f) in detections.items()}, "detections_found": detections,
            "thresholds": {g: (r.decision_threshold, r.default_threshold_) for g, (r, _) in detections.items()},
            "recorded_rate": recorded_rate, "models": models, "speech": speech, "beat2": beat2_rows,
            "heldout_fidelity": synth_rows, "ablation": ablation_rows, "ceiling": top, "plausibility": plaus}
    if cfg.seeds:
        t0 = stage(f"DBN variants over corpus seeds {', '.join(map(str, cfg.seeds))}")
        res["seed_rows"] = seed_comparison(res, cfg, work)
        log(f"({time.perf_counter() - t0:.0f} s)")
    res["seconds"] = time.perf_counter() - began
    return res


def markdown(res: dict, figs: tuple[str, str] | None) -> str:
    cfg, models = res["config"], res["models"]
    fps = models["head"]["data"].fps
    speech_min = sum(s.minutes(fps) for s in res["speech"])
    head, hands = models["head"], models["hands"]
    features = "on the angles" if cfg.angles_head else "the head's with the angles' velocities appended"
    out = [
        "## Speech-driven synthesis: constraint fidelity and plausibility (DBN vs GRU)", "",
        f"`python benchmarks/synthesis_eval.py` ({datetime.date.today().isoformat()}, {platform.machine()}, "
        f"{os.cpu_count()} cores shared with other jobs: timings are inflated; total {res['seconds'] / 60:.1f} min). "
        f"Synthetic corpus {cfg.minutes:g} min, seed {cfg.seed} ({len(res['sessions'])} sessions); the five gestures "
        f"retrieved with `GestureRetriever.default()` ({features}; "
        f"threshold by 3-fold CV on the tune sessions) over every "
        f"session: " + ", ".join(f"{g} {n}" for g, n in res["detections"].items()) + " detections. "
        f"Generators trained on the retrieved gestures (right or wrong) of {len(res['train'])} sessions "
        f"(speaking frames: head {head['frames']}, hands {hands['frames']} at {fps:g} fps); held out "
        f"{', '.join(res['heldout'])}. DBN: {cfg.n_states} states, full covariance, z-normalised motion, "
        f"EM {head['dbn_iter']}/{hands['dbn_iter']} iterations (head/hands, {head['seconds']['DBN']:.0f}/"
        f"{hands['seconds']['DBN']:.0f} s); GRU: defaults, {head['gru_epochs']}/{hands['gru_epochs']} epochs "
        f"({head['seconds']['GRU']:.0f}/{hands['seconds']['GRU']:.0f} s). Synthesis: slerp smoothing "
        f"{DEFAULT_SMOOTHING:g} s (the default).", "",
        "### Constraint fidelity (issue #4 goal: ≥ 3× nod/shake, ≥ 2× hand gestures)", "",
        fidelity_table(res["beat2"], f"Motion synthesized from the {len(res['speech'])} BEAT2 recordings "
                       f"({', '.join(s.name for s in res['speech'])}; {speech_min:.1f} min of speech) with the "
                       "constraint held over each whole recording, and with none; detections by the fitted "
                       "retriever of the gesture (same examples, same threshold), per minute of speech."),
        "",
    ]
    if res["heldout_fidelity"]:
        minutes = sum(r["minutes"] for r in res["heldout_fidelity"] if r["generator"] == GENERATORS[0]
                      and r["target"] == "nod" and r["constraint"] == "none")
        out += [fidelity_table(res["heldout_fidelity"], f"The same from the held-out sessions' synthetic voice "
                               f"({minutes:.1f} min of speech): separates the speech domain from the model."), ""]
    rec = ", ".join(f"{g} {n / m:.2f}" for g, (n, m) in res["recorded_rate"].items())
    out += ["*Strict threshold*: the higher of the cross-validated and the examples-only threshold of the "
            "retriever (" + ", ".join(f"{g} {a:.3g} / {b:.3g}" for g, (a, b) in res["thresholds"].items()) +
            ", cross-validated / examples-only), a check that the ratios do not hinge on the detector's false "
            "positives.", ""]
    out += [f"For scale, the same detectors on the recorded corpus find (per minute of speech, detections centred in "
            f"speech): {rec}.", "", "Every target under every constraint (BEAT2 speech):", ""]
    for gen in GENERATORS:
        out.append(specificity_table(res["beat2"], gen))
    out += ["*Ceiling*: the planted gestures of the training sessions (`truth.csv`) back to back in one clip, "
            "searched like the synthesized clips: real gestures, one after another, give this many detections "
            "per minute. A generator that produced nothing but real gestures under the constraint would reach "
            "the ratio in the fifth column against the unconstrained DBN motion.", "", ceiling_table(res), ""]
    out += ["### DBN ablation: states, synthesis method, smoothing, speech weight", "",
            "`viterbi`: the most likely state path (the default); `mmse`: the posterior-mean motion; `sample`: "
            "a state path drawn from the posterior (seed 0); *speech weight*: the speech log-densities scaled by it "
            "before decoding (`synthesize(speech_weight=)`).", "",
            "Ratio of detections/min with the constraint to without (counts with/without), BEAT2 speech, "
            f"cross-validated threshold; exclusive: {cfg.exclusive} states reserved for each gesture "
            "(Sadoughi & Busso 2019), the rest shared.", "", ablation_table(res["ablation"]), ""]
    if res.get("seed_rows"):
        seeds = sorted(res["seed_rows"])
        out += ["### DBN variants over corpus seeds", "",
                f"Each variant is trained on the retrieved gestures of corpus seeds {', '.join(map(str, seeds))} (a new "
                "corpus, retrieval and DBN per seed, the sizes above) and drives the same BEAT2 speech. Each cell: the "
                f"ratio for seed {' / '.join(map(str, seeds))}, then how many seeds meet the goal; ∞: the unconstrained "
                "motion had no detection, -: no detection either way. *exclusive a / b + c / d shared*: a states "
                "reserved for each head gesture and b for each hand gesture, c head and d hand states shared (one number: "
                "both regions); *mean prior ∞*: the exclusive states' motion means held at their k-means centres while EM "
                "updates the rest (`ConstrainedDBN(mean_prior=math.inf)`); *deltas*: the motion modelled with its "
                "velocities and synthesized by MLPG (`ConstrainedDBN(deltas=True)`). Chains, minimum durations and "
                "speech weights, measured before deltas existed, are in docs/dbn.md.", "",
                seed_table(res["seed_rows"]), ""]
    if figs:
        out += [f"![detections per minute]({figs[0]})", "", f"![trajectories]({figs[1]})", ""]
    if res["plausibility"]:
        out += ["### Plausibility: canonical correlation and angular speed", "",
                "Speaking frames only. *CCA*: first canonical correlation between the synthesized and the recorded "
                "angles; *chance*: the same with the synthesized motion shifted circularly by half its length. "
                "*Speed*: mean over channels of the mean (and the standard deviation) of the angular speed "
                "`|Δθ|·fps`. `retrieved`: the constraint from the detections in the held-out sessions.", "",
                plausibility_table(res["plausibility"]), ""]
    for name, gen in (("the DBN (default synthesis: Viterbi, 0.03 s smoothing)", "DBN (Viterbi)"),
                      (FIDELITY_DBN, FIDELITY_DBN)):
        goals = goals_met(res["beat2"], gen)
        out.append(f"Goals met by {name}: {', '.join(g for g, ok in goals.items() if ok) or 'none'}; not met: "
                   f"{', '.join(g for g, ok in goals.items() if not ok) or 'none'}.")
    return "\n".join(out)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="4-minute corpus, few iterations, 20 s of speech per recording")
    p.add_argument("--minutes", type=float, default=None, help="synthetic corpus length (default 12, quick 4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", default=None,
                   help="comma-separated corpus seeds of the DBN variants comparison (default 0-7; quick: none; "
                        "'' for none)")
    p.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one)")
    p.add_argument("--corpus", type=Path, default=None, help="use this synthetic corpus instead of making one")
    p.add_argument("--data", type=Path, default=Path(os.environ.get("TORCHGESTURE_DATA", ROOT.parent / "shared" / "data")),
                   help="the shared real data (default ../shared/data)")
    p.add_argument("--wavs", type=Path, nargs="+", default=None, help="driving speech (default: the five BEAT2 WAVs)")
    p.add_argument("--no-write", action="store_true", help="do not write docs/results.md and its figures")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--angles-head", action="store_true",
                   help="head detectors on the angles alone (the paper's features): the label-quality check of "
                        "docs/dbn.md (prints only, writes no docs)")
    args = p.parse_args(argv)
    seeds = ("" if args.quick else "0,1,2,3,4,5,6,7") if args.seeds is None else args.seeds
    cfg = (Config.quick if args.quick else Config)(seed=args.seed, progress=not args.quiet,
                                                    angles_head=args.angles_head,
                                                    seeds=tuple(int(x) for x in seeds.split(",") if x.strip()),
                                                    **({"minutes": args.minutes} if args.minutes else {}))
    torch.manual_seed(args.seed)
    data_dir = args.data / "beat2-sample"
    with tempfile.TemporaryDirectory(prefix="synthesis-eval-") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        log(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average "
            f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}; torch {torch.__version__}; work {work}")
        res = run(cfg, work, data_dir, args.wavs, args.corpus)
        t0 = stage("6/6 report")
        to_docs = not (args.quick or args.no_write or args.angles_head)
        if to_docs:
            sys.path.insert(0, str(ROOT / "benchmarks"))
            from _results import figure_path, write_section

            pngs = (figure_path("synthesis_fidelity.png"), figure_path("synthesis_trajectories.png"))
            links = tuple(f"img/results/{p.name}" for p in pngs)
        else:
            pngs = (work / "synthesis_fidelity.png", work / "synthesis_trajectories.png")
            links = tuple(p.name for p in pngs)
        figures(res["beat2"], res["models"], res["speech"][0], *pngs)
        text = markdown(res, links)
        (work / "synthesis.md").write_text(text + "\n")
        if to_docs:
            write_section("synthesis", text)
            log("wrote section 'synthesis' of docs/results.md and " + ", ".join(str(p) for p in pngs))
        print("\n" + text)
        log(f"({time.perf_counter() - t0:.0f} s)")
        res["markdown"] = text
    return res


if __name__ == "__main__":
    main()
