"""`dig data make`: the licence-free training set — procedural garments draped on moving bodies.

The run is planned up front from the config (every sequence's garment, body shape and motion
follow from the seed), so an interrupted run resumes with exactly the same plan: a sequence is
written into ``DIR/.tmp_<id>/`` and renamed to ``DIR/<id>/`` once its ``DONE`` marker is in;
completed sequences are skipped and half-written ones are redone. ``index.json`` lists the
completed sequences in plan order and is rewritten (atomically) after each one, with
``summary.json``: per family, the sequences, frames and dropped frames by reason.

Splits: ``train`` sequences use training garments on motions of the training CMU subjects;
``test_hard`` sequences use unseen garments on motions of the held-out subjects
(:func:`data.poses.is_held_out`). TEST EASY is not stored: it is the last 10 % of the frames of
each train sequence (:func:`data.formats.easy_split_frames`).

Skirts (lower class) and dresses (dress class) are opt-in groups of their own (``n_skirt``,
``n_dress``, ``n_hard_skirt``, ``n_hard_dress``, default 0): a folder made without them keeps its
plan and its ``config.json``, and can grow by them.

Each sequence's body is an adult of random shape (:func:`body_shape`); its garment is made on
that body, simulated on it, and stored as the neutral-shape template on the mean body (the
supplementary's transform, :func:`data.cloth3d.neutral_shape`), so garments fit the body they
are draped on instead of a mean-shaped child.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from data.drape import DrapeConfig, drape_sequence, procedural_motion, random_betas
from data.formats import SequenceData, easy_split_frames, save_index, save_sequence  # noqa: F401 (re-exported)
from data.cloth3d import neutral_shape
from data.garments import (DRESS_FAMILIES, LOWER_FAMILIES, SKIRT_FAMILIES, UPPER_FAMILIES, belt_vertices,
                           canonical_body, make_garment, params_to_json, sample_params, shaped_canonical_body)
from dig_models.files import atomic_json

# settings added after a folder was started that leave its complete sequences as they are
RESUME_DEFAULTS = {"drape": ("max_distance", "leg_band", "leg_sectors", "max_gap_open"), "make": ("min_frames",)}
GROWABLE = ("n_upper", "n_lower", "n_hard_upper", "n_hard_lower",  # counts a rerun may raise
            "n_skirt", "n_dress", "n_hard_skirt", "n_hard_dress")
# counts added with skirts and dresses: left out of config.json while 0, so a folder made without
# them keeps its config byte for byte (and its plan: their groups are empty)
OPT_IN = ("n_skirt", "n_dress", "n_hard_skirt", "n_hard_dress")
DEFAULT_OUT = Path(__file__).resolve().parents[1] / "datasets" / "dig_default"


@dataclass(frozen=True)
class MakeConfig:
    """What `dig data make` produces.

    Attributes:
        n_upper, n_lower: train garments per class; n_hard_upper, n_hard_lower: TEST HARD garments.
        n_skirt, n_hard_skirt: train / TEST HARD skirts (lower class, sequences of their own
            group); n_dress, n_hard_dress: train / TEST HARD dresses (dress class). Default 0: opt-in.
        frames: motion frames per sequence (recorded unless dropped).
        settle_frames: simulated, unrecorded frames from the canonical body to the first pose.
        seed: master seed.
        motion: 'cmu' (key poses of the CMU corpus, slerp-interpolated) or 'procedural'.
        keyposes: key poses per CMU motion.
        min_frames: a sequence that records fewer frames (too many dropped) is simulated again on
            another motion (derived seed), up to 3 tries; the try with the most frames is kept.
    """

    n_upper: int = 24
    n_lower: int = 24
    n_hard_upper: int = 2
    n_hard_lower: int = 2
    frames: int = 52
    settle_frames: int = 16
    seed: int = 0
    motion: str = "cmu"
    keyposes: int = 3
    min_frames: int = 40
    n_skirt: int = 0
    n_dress: int = 0
    n_hard_skirt: int = 0
    n_hard_dress: int = 0

    def __post_init__(self):
        if self.motion not in ("cmu", "procedural"):
            raise ValueError(f"motion must be 'cmu' or 'procedural', got {self.motion!r}")
        if self.frames < 1 or min(getattr(self, k) for k in GROWABLE) < 0:
            raise ValueError(f"bad dataset size in {self}")
        if self.keyposes < 2:
            raise ValueError(f"keyposes must be >= 2, got {self.keyposes}")


CONFIGS: dict[str, MakeConfig] = {
    "default": MakeConfig(),
    "tiny": MakeConfig(n_upper=1, n_lower=1, n_hard_upper=0, n_hard_lower=0, frames=5, settle_frames=5,
                       motion="procedural"),
}


def config_json(cfg: MakeConfig) -> dict:
    """``cfg`` as ``config.json``'s ``make`` part: the opt-in counts (:data:`OPT_IN`) only when > 0."""
    return {k: v for k, v in dataclasses.asdict(cfg).items() if k not in OPT_IN or v}


def plan(cfg: MakeConfig) -> list[dict]:
    """Every sequence of the dataset: id, split, class, family, garment seed, motion seed.

    Groups (split, class, families): each numbers its sequences from 0 and seeds sequence i from
    its group's index, so raising one count adds sequences without changing any other. A skirt's
    id is ``<split>_lower_<i>_skirt`` (the lower class, its own numbering), a dress's
    ``<split>_dress_<i>_dress``."""
    out = []
    groups = [("train", "upper", cfg.n_upper, UPPER_FAMILIES), ("train", "lower", cfg.n_lower, LOWER_FAMILIES),
              ("test_hard", "upper", cfg.n_hard_upper, UPPER_FAMILIES),
              ("test_hard", "lower", cfg.n_hard_lower, LOWER_FAMILIES),
              ("train", "lower", cfg.n_skirt, SKIRT_FAMILIES), ("train", "dress", cfg.n_dress, DRESS_FAMILIES),
              ("test_hard", "lower", cfg.n_hard_skirt, SKIRT_FAMILIES),
              ("test_hard", "dress", cfg.n_hard_dress, DRESS_FAMILIES)]
    rank = {}
    for gi, (split, cls, n, fams) in enumerate(groups):
        for i in range(n):
            fam = fams[i % len(fams)]
            gseed = cfg.seed * 100_000 + gi * 10_000 + i
            out.append({"id": f"{split}_{cls}_{i:03d}_{fam}", "split": split, "class": cls, "family": fam,
                        "garment_seed": gseed, "motion_seed": gseed})
            # interleave the groups (train upper 0, train lower 0, skirt 0, dress 0, upper 1, ...) so
            # that a dataset still being made, or stopped early, holds every group in equal numbers
            rank[out[-1]["id"]] = (split != "train", i, gi)
    return sorted(out, key=lambda e: rank[e["id"]])


def _cmu_corpora(body):
    from data.poses import default_poses_dir, load_bvh_corpus, split_corpus

    return split_corpus(load_bvh_corpus(default_poses_dir(), body))


def keypose_motion(keyposes: torch.Tensor, frames: int) -> torch.Tensor:
    """(frames, J, 3) motion through K key poses (K, J, 3), slerp per joint, evenly timed."""
    import roma

    K = len(keyposes)
    u = torch.linspace(0, K - 1, frames)
    seg = u.floor().long().clamp(max=K - 2)
    w = (u - seg).clamp(0, 1)
    w = w * w * (3 - 2 * w)  # ease in/out at each key pose
    out = []
    for t in range(frames):
        a, b = keyposes[seg[t]], keyposes[seg[t] + 1]
        out.append(roma.rotvec_slerp(a, b, w[t:t + 1])[0])
    return torch.stack(out).float()


def motion_for(entry: dict, cfg: MakeConfig, body, corpora) -> tuple[torch.Tensor, dict]:
    """The motion of one planned sequence and a description of where it came from."""
    if cfg.motion == "procedural":
        return procedural_motion(cfg.frames, entry["motion_seed"], list(body.joint_names), fps=30), \
            {"source": "procedural", "seed": entry["motion_seed"]}
    corpus = corpora[0] if entry["split"] == "train" else corpora[1]
    rng = np.random.default_rng(entry["motion_seed"])
    idx = rng.choice(len(corpus.poses), size=cfg.keyposes, replace=False)
    keys = corpus.poses[idx].clone()
    keys[:, 0] = 0.0  # global orientation: keep the body upright, facing +z (the cloth lives there)
    return keypose_motion(keys, cfg.frames), {
        "source": "cmu", "keypose_files": [corpus.files[i] for i in idx],
        "keypose_subjects": [corpus.subjects[i] for i in idx], "keypose_corpus_index": [int(i) for i in idx]}


def body_shape(seed: int, body) -> torch.Tensor:
    """(B,) the body shape of a sequence: the body model's typical adult plus N(0, 0.5²) clipped to ±1
    (β = 0 of Anny is a 13-year-old: garments and fits are about adults)."""
    mean = torch.zeros(body.num_betas)
    for i, v in body.typical_phenotype_betas.items():
        mean[i] = v
    return mean + random_betas(seed, body.num_betas, std=0.5, clip=1.0)


def _make_one(entry: dict, cfg: MakeConfig, body, corpora, drape_cfg: DrapeConfig, bar=None) -> SequenceData:
    betas = body_shape(entry["garment_seed"], body)
    # the garment is made to fit this body (in the canonical pose), simulated on it, and stored as its
    # neutral-shape template on the mean body, the space the DIG models live in
    shaped = shaped_canonical_body(betas, body)
    params, err = None, None
    for attempt in range(5):  # a garment whose openings come out wrong is redrawn from a derived seed
        p = sample_params(entry["family"], entry["garment_seed"] + 1_000_000 * attempt)
        try:
            v, f = make_garment(p, body=shaped)
            params = p
            break
        except RuntimeError as e:
            err = e
    if params is None:
        raise RuntimeError(f"sequence {entry['id']}: no valid garment after 5 draws ({err})")
    res = None
    for attempt in range(3):
        e = entry if attempt == 0 else {**entry, "motion_seed": entry["motion_seed"] + 1_000_000 * attempt}
        poses_k, info_k = motion_for(e, cfg, body, corpora)
        if bar is not None:
            bar.reset(total=drape_cfg.settle_frames + len(poses_k))
        r = drape_sequence(v, f, body, betas, poses_k, drape_cfg, progress=(lambda k: bar.update(1)) if bar else None,
                           pinned=belt_vertices(v, f, params), start_betas=betas,
                           skirt=params.family in SKIRT_FAMILIES + DRESS_FAMILIES)
        if res is None or len(r.frame_index) > len(res.frame_index):
            res, poses, motion_info = r, poses_k, {**info_k, "attempt": attempt}
        if len(res.frame_index) >= min(cfg.min_frames, cfg.frames):
            break
    v = neutral_shape(v, f, shaped.vertices, canonical_body().vertices).astype(np.float32)
    frames = {"garment_vertices": res.garment_vertices, "betas": res.betas, "pose": res.pose,
              "transl": res.transl, "frame_index": res.frame_index}
    inside = res.inside_fraction
    meta = {
        "id": entry["id"], "split": entry["split"], "fps": drape_cfg.fps,
        "seconds_per_frame": res.seconds_per_frame, "requested_frames": int(len(poses)),
        "recorded_frames": int(len(res.frame_index)), "settle_frames": drape_cfg.settle_frames,
        "dropped_frames": res.dropped,
        "interpenetration": {"measure": "fraction of garment vertices inside the posed body (winding number)",
                             "mean": float(inside.mean()) if len(inside) else None,
                             "max": float(inside.max()) if len(inside) else None,
                             "last": float(inside[-1]) if len(inside) else None,
                             "deeper_than_depth_mean": float(res.deep_inside_fraction.mean()) if len(inside) else None,
                             "depth": drape_cfg.inside_depth},
        "betas": betas.tolist(), "motion": motion_info, "drape_config": dataclasses.asdict(drape_cfg),
    }
    garment = {**params_to_json(params), "num_vertices": int(len(v)), "num_faces": int(len(f))}
    return SequenceData(v, f, garment, frames, meta)


_WORKER: dict = {}


def _worker_make(job) -> tuple[str, dict]:
    """Pool worker: simulate one planned sequence and write it to its temporary folder."""
    entry, cfg, drape_cfg, out = job
    if not _WORKER:
        from dig_models.body import load_body_model

        torch.set_num_threads(1)
        body = load_body_model("anny")
        _WORKER.update(body=body, corpora=_cmu_corpora(body) if cfg.motion == "cmu" else None)
    seq = _make_one(entry, cfg, _WORKER["body"], _WORKER["corpora"], drape_cfg)
    tmp = Path(out) / f".tmp_{entry['id']}"
    if tmp.exists():
        shutil.rmtree(tmp)
    save_sequence(tmp, seq)
    return entry["id"], seq.meta


def dataset_summary(out: Path, entries: list[dict]) -> dict:
    """Per-family totals over the completed sequences among ``entries`` (plan order), from their
    ``meta.json``: what ``summary.json`` holds and `dig data make` prints at the end.

    Returns:
        ``{"families": {family: {"class", "sequences", "requested_frames", "recorded_frames",
        "dropped_frames": {reason: count}, "retried_sequences"}}}``; the reasons are the drape's
        (:class:`data.drape.DrapeResult`), each family listing those its sequences record;
        ``retried_sequences`` counts those kept from a later motion (too few frames on the first).
    """
    fams: dict[str, dict] = {}
    for e in entries:
        d = out / e["id"]
        if not (d / "DONE").is_file():
            continue
        m = json.loads((d / "meta.json").read_text())
        t = fams.setdefault(e["family"], {"class": e["class"], "sequences": 0, "requested_frames": 0,
                                          "recorded_frames": 0, "dropped_frames": {}, "retried_sequences": 0})
        t["sequences"] += 1
        t["requested_frames"] += int(m["requested_frames"])
        t["recorded_frames"] += int(m["recorded_frames"])
        for reason, n in m["dropped_frames"].items():
            t["dropped_frames"][reason] = t["dropped_frames"].get(reason, 0) + int(n)
        t["retried_sequences"] += int(m.get("motion", {}).get("attempt", 0) > 0)
    return {"families": fams}


def summary_lines(summary: dict) -> list[str]:
    """One line per family of :func:`dataset_summary`, e.g. ``skirt (lower): 3 sequences, 150/156
    frames, dropped inside 4, far 2``."""
    out = []
    for fam, t in summary["families"].items():
        drops = ", ".join(f"{r} {n}" for r, n in t["dropped_frames"].items() if n) or "none"
        out.append(f"  {fam} ({t['class']}): {t['sequences']} sequences, {t['recorded_frames']}/"
                   f"{t['requested_frames']} frames, dropped {drops}, {t['retried_sequences']} on a later motion")
    return out


def check_resumable(cfg_path: Path, config: dict) -> None:
    """Raise ValueError unless a folder whose ``config.json`` is ``cfg_path`` (if any) can go on with
    ``config`` (``{"make": config_json(cfg), "drape": ...}``): the same settings, counts raised or equal."""
    if not cfg_path.is_file():
        return
    old = json.loads(cfg_path.read_text())
    # checks added after a folder was started (they change no recorded frame) are read at
    # their defaults, so the folder can resume
    for part, keys in RESUME_DEFAULTS.items():
        for k in keys:
            old.setdefault(part, {}).setdefault(k, config[part][k])
    # the plan gives sequence i the same seeds whatever the counts, so a folder can grow: more
    # garments per group is the same dataset extended; fewer would orphan finished sequences
    new = json.loads(json.dumps(config))
    for k in GROWABLE:
        if new["make"].get(k, 0) < old["make"].get(k, 0):
            raise ValueError(f"{cfg_path}: the folder holds {old['make'][k]} for {k}, more than the "
                             f"{new['make'].get(k, 0)} asked for; a dataset can grow, not shrink")
        if k in new["make"]:
            old["make"][k] = new["make"][k]
    if old != new:
        raise ValueError(f"{cfg_path}: the folder holds a dataset made with another config; "
                         f"use another --out or delete the folder")


def make_dataset(out: str | Path = DEFAULT_OUT, cfg: MakeConfig = CONFIGS["default"],
                 drape_cfg: DrapeConfig | None = None, log=print, workers: int = 1) -> list[dict]:
    """Generate (or finish) the dataset in ``out``; returns the index entries.

    ``workers`` > 1 simulates that many sequences at once in spawned processes; the parent alone
    renames finished sequences into place and rewrites the index."""
    from tqdm import tqdm

    from dig_models.body import load_body_model

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    drape_cfg = drape_cfg or dataclasses.replace(DrapeConfig(), settle_frames=cfg.settle_frames)
    config = {"make": config_json(cfg), "drape": dataclasses.asdict(drape_cfg)}
    cfg_path = out / "config.json"
    check_resumable(cfg_path, config)
    atomic_json(cfg_path, config, indent=1)
    entries = plan(cfg)
    for stale in out.glob(".tmp_*"):  # half-written sequences of an interrupted run
        shutil.rmtree(stale)

    def index_entries() -> list[dict]:
        done = []
        for e in entries:
            d = out / e["id"]
            if (d / "DONE").is_file():
                n = json.loads((d / "meta.json").read_text())["recorded_frames"]
                done.append({"id": e["id"], "class": e["class"], "family": e["family"], "split": e["split"],
                             "num_frames": n})
        return done

    todo = [e for e in entries if not (out / e["id"] / "DONE").is_file()]
    log(f"dig data make: {len(entries)} sequences planned, {len(entries) - len(todo)} already done, "
        f"writing to {out}")
    t_start = time.perf_counter()

    def commit(seq_id: str, m: dict) -> None:
        tmp, final = out / f".tmp_{seq_id}", out / seq_id
        if final.exists():  # a folder without DONE (cannot normally happen: the rename is atomic)
            shutil.rmtree(final)
        tmp.rename(final)
        save_index(out / "index.json", index_entries(), config)
        atomic_json(out / "summary.json", dataset_summary(out, entries), indent=1)
        tqdm.write(f"{seq_id}: {m['recorded_frames']}/{m['requested_frames']} frames, "
                   f"{m['seconds_per_frame']:.2f} s/frame, dropped {m['dropped_frames']}, "
                   f"inside mean {100 * (m['interpenetration']['mean'] or 0):.2f} %")

    if workers > 1 and len(todo) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(workers, len(todo))) as pool:
            jobs = [(e, cfg, drape_cfg, str(out)) for e in todo]
            for seq_id, m in tqdm(pool.imap_unordered(_worker_make, jobs), total=len(todo), desc="sequences", unit="seq"):
                commit(seq_id, m)
    else:
        body = load_body_model("anny")  # the workers load their own
        corpora = _cmu_corpora(body) if cfg.motion == "cmu" else None
        frames_bar = tqdm(total=1, desc="frames", unit="frame", position=1, leave=False)
        for e in tqdm(todo, desc="sequences", unit="seq", position=0):
            seq = _make_one(e, cfg, body, corpora, drape_cfg, bar=frames_bar)
            tmp = out / f".tmp_{e['id']}"
            if tmp.exists():
                shutil.rmtree(tmp)
            save_sequence(tmp, seq)
            commit(e["id"], seq.meta)
        frames_bar.close()
    done = index_entries()
    save_index(out / "index.json", done, config)
    summary = dataset_summary(out, entries)
    atomic_json(out / "summary.json", summary, indent=1)
    log(f"dig data make: {len(done)} sequences, {sum(d['num_frames'] for d in done)} frames in {out} "
        f"({time.perf_counter() - t_start:.0f} s this run); per family (summary.json):")
    for line in summary_lines(summary):
        log(line)
    return done
