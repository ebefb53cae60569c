"""`dig data preprocess DATA_DIR`: SDF samples and skinning targets for every finished sequence.

For each ``DATA_DIR/<seq>/`` holding ``DONE``, ``template.obj`` and ``garment.json`` (with
``class``: ``upper`` | ``lower`` | ``dress``, each in its box of :mod:`dig_models.garment_space`),
it writes, each file atomically (temp name, then rename):

* ``sdf_samples.npz`` — X_s / X_v from M_clean (interpenetration-aware, :mod:`data.sdf_samples`);
* ``sdf_samples_noproc.npz`` — the same from M_initial (the "w/o proc" ablation);
* ``skin_targets.npz`` — w̄(x) for points near the garment (:mod:`data.skin_targets`);
* ``mesh_initial.ply`` / ``mesh_clean.ply`` — the shells, normalised coordinates, to look at;
* ``preprocess.json`` — last, so its presence marks the folder done: IR of M_initial and M_clean
  (%), counts, settings, seconds.

Folders already done are skipped, so an interrupted run resumes where it stopped. Sequences that
share a template (same file content) are computed once and copied.

`dig data import-cloth3d SAMPLE... --smpl PATH --out DIR` converts CLOTH3D samples (:mod:`data.cloth3d`)
into the same dataset layout, ready for ``dig data preprocess DIR --body smpl:PATH``.
"""
from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

from dig_models.files import atomic_copy, atomic_json, atomic_npz, atomic_write

OUTPUTS = ("sdf_samples.npz", "sdf_samples_noproc.npz", "skin_targets.npz", "mesh_initial.ply", "mesh_clean.ply")
MARKER = "preprocess.json"


def register_data(dsub) -> None:
    """Add ``dig data preprocess`` and ``dig data import-cloth3d`` to the ``dig data`` group."""
    p = dsub.add_parser("preprocess", help="SDF samples (interpenetration-aware) and skinning targets of a dataset")
    p.add_argument("data_dir", help="dataset folder (one sub-folder per sequence, made by `dig data make`)")
    p.add_argument("--resolution", type=int, default=256, help="SDF grid nodes per axis (default 256)")
    p.add_argument("--epsilon", type=float, default=0.010, help="shell half-thickness ε in metres (default 0.010)")
    p.add_argument("--mu", type=float, default=0.002, help="push-out offset μ in metres (default 0.002)")
    p.add_argument("--skin-samples", type=int, default=1000, help="Gaussian samples N per skinning point (default 1000)")
    p.add_argument("--body", default="anny", help="body model spec of the dataset (default anny)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (default 1; the CPU is shared)")
    p.add_argument("--limit", type=int, default=0, help="process at most this many sequences (0 = all)")
    p.add_argument("--force", action="store_true", help="redo sequences already preprocessed")
    p.set_defaults(func=run_preprocess)
    c = dsub.add_parser("import-cloth3d", help="convert CLOTH3D samples (needs SMPL files) into a DIG dataset folder")
    c.add_argument("samples", nargs="+", help="CLOTH3D sample folders (each holds info.mat, <Garment>.obj/.pc16)")
    c.add_argument("--out", required=True, help="dataset folder to write (one sub-folder per sample and garment)")
    c.add_argument("--smpl", default=None, help="SMPL model file used for both genders")
    c.add_argument("--smpl-female", default=None, help="SMPL female model file (gender 0)")
    c.add_argument("--smpl-male", default=None, help="SMPL male model file (gender 1)")
    c.add_argument("--garments", default="Tshirt,Top,Trousers,Skirt", help="garment names to import (comma-separated)")
    c.set_defaults(func=run_cloth3d_import)


def find_sequences(data_dir: Path) -> list[Path]:
    """Finished sequence folders (``DONE`` present), sorted by name."""
    if not data_dir.is_dir():
        raise FileNotFoundError(f"{data_dir}: dataset folder not found")
    seqs = sorted(p for p in data_dir.iterdir() if p.is_dir() and (p / "DONE").is_file())
    if not seqs:
        raise FileNotFoundError(f"{data_dir}: no finished sequences (sub-folders with DONE)")
    return seqs


def _read_class(seq: Path) -> str:
    path = seq / "garment.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found")
    try:
        cls = json.loads(path.read_text()).get("class")
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    from dig_models.garment_space import GARMENT_SPACES

    if cls not in GARMENT_SPACES:
        raise ValueError(f"{path}: 'class' must be one of {', '.join(GARMENT_SPACES)}, got {cls!r}")
    return cls


def _write_ply(path: Path, vertices, faces) -> None:
    import trimesh

    atomic_write(path, trimesh.Trimesh(vertices, faces, process=False).export(file_type="ply"))


_BODY_CACHE: dict = {}


def _body(spec: str):
    """(canonical vertices (V, 3), faces, skinning weights (V, J)) of the mean body, cached."""
    if spec not in _BODY_CACHE:
        import torch

        from dig_models.body import load_body_model

        body = load_body_model(spec)
        with torch.no_grad():
            v = body().canonical_vertices[0].double().numpy()
        _BODY_CACHE[spec] = (v, body.faces.numpy(), body.skinning_weights.double().numpy())
    return _BODY_CACHE[spec]


def preprocess_sequence(seq: Path, opts: dict) -> dict:
    """All outputs of one sequence folder; returns the ``preprocess.json`` record."""
    import numpy as np

    from data.cloth3d import read_obj
    from dig_models.geometry.mesh_queries import MeshQuery
    from data.sdf_samples import SdfSampleConfig, preprocess_garment, save_samples
    from data.skin_targets import SkinTargetConfig, garment_skin_points, skinning_targets
    from dig_models.garment_space import denormalize

    t0 = time.time()
    cls = _read_class(seq)
    verts, faces = read_obj(seq / "template.obj")
    bv, bf, bw = _body(opts["body"])
    cfg = SdfSampleConfig(resolution=opts["resolution"], epsilon=opts["epsilon"], mu=opts["mu"])
    res = preprocess_garment(verts, faces, cls, bv, bf, cfg, name=str(seq / "template.obj"))
    t_sdf = time.time() - t0
    save_samples(seq / "sdf_samples.npz", res.samples, cls, cfg)
    save_samples(seq / "sdf_samples_noproc.npz", res.samples_noproc, cls, cfg)
    _write_ply(seq / "mesh_initial.ply", res.initial_vertices, res.initial_faces)
    _write_ply(seq / "mesh_clean.ply", res.clean_vertices, res.initial_faces)
    scfg = SkinTargetConfig(n_samples=opts["skin_samples"])
    pts, counts = garment_skin_points(verts, denormalize(res.clean_vertices.astype(np.float64), cls), res.initial_faces, scfg)
    st = skinning_targets(pts, MeshQuery(bv, bf), scfg.n_samples, scfg.top_k, scfg.chunk, scfg.seed, body_skinning_weights=bw)
    atomic_npz(seq / "skin_targets.npz", points=pts, **st, body_skinning_weights=bw.astype(np.float32),
               **{k: np.int64(v) for k, v in counts.items()}, n_samples=np.int64(scfg.n_samples))
    return {
        "class": cls, "ir_initial_percent": res.ir_initial, "ir_clean_percent": res.ir_clean,
        "ir_push_only_percent": res.ir_push_only,
        "initial_vertices": int(len(res.initial_vertices)), "initial_faces": int(len(res.initial_faces)),
        "moved_vertices": int(res.moved.sum()), "grid_points_evaluated": int(res.grid_points_evaluated),
        "skin_points": int(len(pts)), "resolution": cfg.resolution, "epsilon_m": cfg.epsilon, "mu_m": cfg.mu,
        "push_to": cfg.push_to, "skin_samples": scfg.n_samples, "skin_top_k": scfg.top_k, "body": opts["body"],
        "seconds_sdf": round(t_sdf, 2), "seconds": round(time.time() - t0, 2),
    }


def _finish(seq: Path, record: dict) -> None:
    atomic_json(seq / MARKER, record, indent=1)


def _worker(args):
    seq, opts = args
    import torch

    torch.set_num_threads(1)
    rec = preprocess_sequence(Path(seq), opts)
    _finish(Path(seq), rec)
    return seq, rec


def run_preprocess(args) -> int:
    from tqdm import tqdm

    data_dir = Path(args.data_dir)
    if args.resolution < 16:
        raise ValueError(f"--resolution must be ≥ 16, got {args.resolution}")
    if args.workers < 1:
        raise ValueError(f"--workers must be ≥ 1, got {args.workers}")
    seqs = find_sequences(data_dir)
    todo = [s for s in seqs if args.force or not (s / MARKER).is_file()]
    if args.limit:
        todo = todo[: args.limit]
    n_done = sum(1 for s in seqs if (s / MARKER).is_file())
    print(f"{data_dir}: {len(seqs)} sequences, {n_done} already preprocessed, {len(todo)} to do", file=sys.stderr)
    opts = {"resolution": args.resolution, "epsilon": args.epsilon, "mu": args.mu,
            "skin_samples": args.skin_samples, "body": args.body}
    # one computation per distinct template: the others copy its outputs
    groups: dict[str, list[Path]] = {}
    for s in todo:
        groups.setdefault(hashlib.sha1((s / "template.obj").read_bytes()).hexdigest(), []).append(s)
    t0 = time.time()
    bar = tqdm(total=len(todo), desc="preprocess", unit="seq")
    records = {}

    def done(seq: Path, rec: dict) -> None:
        for other in groups[key_of[seq]][1:]:
            for name in OUTPUTS:
                atomic_copy(seq / name, other / name)
            _finish(other, {**rec, "copied_from": seq.name})
            records[other] = rec
            bar.update(1)
        records[seq] = rec
        bar.set_postfix(ir=f"{rec['ir_initial_percent']:.1f}%→{rec['ir_clean_percent']:.2f}%", s=rec["seconds"])
        bar.update(1)

    key_of = {g[0]: k for k, g in groups.items()}
    heads = [g[0] for g in groups.values()]
    if args.workers == 1:
        import torch

        torch.set_num_threads(1)
        for seq in heads:
            rec = preprocess_sequence(seq, opts)
            _finish(seq, rec)
            done(seq, rec)
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.workers) as pool:
            for seq, rec in pool.imap_unordered(_worker, [(str(s), opts) for s in heads]):
                done(Path(seq), rec)
    bar.close()
    if records:
        import numpy as np

        ir0 = np.array([r["ir_initial_percent"] for r in records.values()])
        ir1 = np.array([r["ir_clean_percent"] for r in records.values()])
        print(f"preprocessed {len(records)} sequences ({len(heads)} distinct templates) in {time.time() - t0:.0f} s; "
              f"IR M_initial mean {ir0.mean():.2f}% (max {ir0.max():.2f}%), M_clean mean {ir1.mean():.3f}% "
              f"(max {ir1.max():.3f}%)")
    return 0


def run_cloth3d_import(args) -> int:
    """Read each sample's garments (:mod:`data.cloth3d`) and save them as DIG sequences;
    folders already complete (``DONE``) are skipped, so a rerun resumes."""
    import torch
    from tqdm import tqdm

    from data.cloth3d import CLOTH3D_CLASSES, load_info, read_sample, to_sequence
    from data.formats import save_index, save_sequence
    from dig_models.body import load_body_model

    files = {0: args.smpl_female or args.smpl, 1: args.smpl_male or args.smpl}
    if not any(files.values()):
        raise ValueError("import-cloth3d needs --smpl, or --smpl-female and --smpl-male")
    wanted = [g for g in args.garments.split(",") if g]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bodies: dict = {}
    entries, skipped = [], 0
    for sample in tqdm([Path(s) for s in args.samples], desc="cloth3d", unit="sample"):
        info = load_info(sample / "info.mat")
        spec = files[info["gender"]]
        if not spec:
            raise ValueError(f"{sample / 'info.mat'}: gender {info['gender']} needs "
                             f"--smpl-{'male' if info['gender'] else 'female'} (or --smpl)")
        if spec not in bodies:
            bodies[spec] = load_body_model(f"smpl:{spec}", dtype=torch.float64)
        for garment in [g for g in info["outfit"] if g in wanted]:
            if CLOTH3D_CLASSES.get(garment) is None:
                skipped += 1
                continue
            seq_id = f"{sample.name}_{garment}"
            if not (out / seq_id / "DONE").is_file():
                save_sequence(out / seq_id, to_sequence(read_sample(sample, garment, bodies[spec]), sample.name,
                                                        f"smpl:{spec}"))
            entries.append({"id": seq_id, "class": CLOTH3D_CLASSES[garment], "family": garment.lower(),
                            "split": "train", "num_frames": int(info["poses"].shape[1])})
    save_index(out / "index.json", entries, {"source": "cloth3d"})
    print(f"{out}: {len(entries)} CLOTH3D sequences ({skipped} garments of other classes skipped); "
          f"next: dig data preprocess {out} --body smpl:PATH")
    return 0
