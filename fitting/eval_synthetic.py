"""`dig eval synthetic`: fit rendered held-out garments and compare with the ground truth.

Held-out (TEST HARD) draped frames are rendered to CIHP label maps + cameras + keypoints
(:mod:`fitting.synthetic`) and fitted three ways — the analogue of the paper's synthetic table:

* ``ours``: body and garment jointly, from a perturbed body initialisation;
* ``ours_no_init`` (on request): the same without any body initialisation — what ``dig fit``
  does with a label map, keypoints and a camera only (the body starts from
  :func:`fitting.fit.initial_body`);
* ``ours_gt_body``: garment only, the ground-truth body fixed;
* ``baseline``: garment only on the ground-truth body with closest-body-vertex skinning
  (SMPLicit's draping: no learned skinning, no Δx_θ, no collision step), fitted by our
  rendered soft IoU — the draping ablation;
* ``smplicit``: the same draping fitted by SMPLicit's own procedure
  (:mod:`fitting.smplicit_fit`: canonical points posed by closest-vertex skinning, labelled by
  the pixel they land on, no rendering) — the paper's image-fitting baseline, Table synthetic.

All of them start each garment's z with the fit's latent search (the best of the mean code and
the family mean codes, :meth:`fitting.fit.Fitter.choose_latents`), so the comparison is
between the draping models and the losses, not between starting points.

Per fit: CD (×10⁻⁴ m²) and NC (%) of the posed garment against the simulated one, IR (%) of
the garment inside the fitted body, body MVE (mm) and the per-class IoU. The ``truth`` row is
the IR of the simulated garment on its own body: where the body overlaps itself (thighs pressed
together) the simulated cloth is inside the other part too, and a fit's IR is read against it.

The measured tables are in ``docs/results.md``.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from dig_models.files import atomic_json

VARIANTS = ("ours", "ours_gt_body", "baseline", "smplicit", "ours_no_init")
DEFAULT_VARIANTS = VARIANTS[:4]  # ours_no_init on request (``--variants``): the table has four


def pick_frames(data_dir: Path, n: int, seed: int) -> list[tuple[str, int]]:
    """``n`` (sequence id, frame) pairs from the test_hard split, spread over sequences and frames."""
    from data.formats.index import load_index

    seqs = [s for s in load_index(data_dir / "index.json") if s.get("split") == "test_hard"
            and (data_dir / s["id"] / "DONE").exists()]
    if not seqs:
        raise ValueError(f"{data_dir}: no finished test_hard sequences (run `dig data make` first)")
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        s = seqs[i % len(seqs)]
        out.append((s["id"], int(rng.integers(0, max(1, s["num_frames"])))))
    return out


def perturbed_init(truth: dict, seed: int) -> dict:
    """The ground-truth body with noise: pose 0.15 rad per body joint, β ±0.5, t (5, 5, 15) cm."""
    rng = np.random.default_rng(seed)
    pose = truth["pose"][0].copy()
    pose[1:] += rng.normal(scale=0.15, size=pose[1:].shape)
    pose[0] += rng.normal(scale=0.1, size=3)
    betas = truth["betas"][0] + rng.normal(scale=0.5, size=truth["betas"][0].shape)
    transl = truth["transl"][0] + rng.normal(size=3) * np.array([0.05, 0.05, 0.15])
    return {"betas": betas.tolist(), "pose": pose.tolist(), "transl": transl.tolist()}


def evaluate_fit(out_dir: Path, truth: dict, garment: str, body) -> dict:
    """Metrics of one fit folder against the truth."""
    from data.formats.mesh import load_obj
    from dig_models.metrics import chamfer_distance, interpenetration_ratio, mean_vertex_error, normal_consistency

    report = json.loads((out_dir / "report.json").read_text())
    bv, _ = load_obj(out_dir / "body.obj")
    res = {"iou": report["iou"], "seconds": report["seconds"].get("total_s"),
           "mve_mm": mean_vertex_error(bv, truth["body_vertices"]),
           "mve_centred_mm": mean_vertex_error(bv, truth["body_vertices"], centred=True)}
    gt_v, gt_f = truth[f"{garment}_vertices"], truth[f"{garment}_faces"]
    if (out_dir / f"{garment}.obj").exists():
        gv, gf = load_obj(out_dir / f"{garment}.obj")
        res["cd_1e4"] = 1e4 * chamfer_distance(gv, gf, gt_v, gt_f, count=20000)
        res["cd_centred_1e4"] = centred_cd(gv, gf, bv, truth, garment)
        res["nc"] = normal_consistency(gv, gf, gt_v, gt_f, count=20000)
        res["ir"] = interpenetration_ratio(gv, gf, bv, body.faces.numpy())
    return res


def centred_cd(gv, gf, bv, truth: dict, garment: str) -> float:
    """CD (×1e-4) of a fitted garment moved by the offset between the ground-truth and the fitted
    body's vertex centroids: the garment's error apart from where the body stands (one view
    leaves the depth loose: ``ours``' uncentred body MVE is ~150 mm, centred ~50)."""
    from dig_models.metrics import chamfer_distance

    shift = np.asarray(truth["body_vertices"], np.float64).mean(0) - np.asarray(bv, np.float64).mean(0)
    return 1e4 * chamfer_distance(np.asarray(gv, np.float64) + shift, gf, truth[f"{garment}_vertices"],
                                  truth[f"{garment}_faces"], count=20000)


def _backfill_centred_cd(item: Path, rec: dict) -> bool:
    """Add ``cd_centred_1e4`` to the variants of an item fitted before it existed; True if any."""
    from data.formats.mesh import load_obj

    g, changed = rec["garment"], False
    truth = None
    for v in VARIANTS:
        r = rec.get(v)
        if not r or "cd_1e4" not in r or "cd_centred_1e4" in r or not (item / f"fit_{v}" / f"{g}.obj").is_file():
            continue
        truth = truth if truth is not None else dict(np.load(item / "truth.npz"))
        gv, gf = load_obj(item / f"fit_{v}" / f"{g}.obj")
        bv, _ = load_obj(item / f"fit_{v}" / "body.obj")
        r["cd_centred_1e4"] = centred_cd(gv, gf, bv, truth, g)
        changed = True
    return changed


def truth_metrics(truth: dict, garment: str, body) -> dict:
    """IR (%) of the simulated garment inside its own (ground-truth) body."""
    from dig_models.metrics import interpenetration_ratio

    return {"ir": interpenetration_ratio(truth[f"{garment}_vertices"], truth[f"{garment}_faces"],
                                         truth["body_vertices"], body.faces.numpy())}


def run_eval(n: int, out: str, data: str, iters: int | None, seed: int, resolution: int,
             variants: tuple[str, ...] = DEFAULT_VARIANTS, latent_search: bool = True,
             surface_tracking: bool = True, overrides: dict | None = None,
             only: tuple[int, ...] | None = None, max_yaw: float = 0.0) -> dict:
    """Fit and score the first ``n`` picked frames (``only``: just these item numbers of them,
    numbered as in a full run, so their folders and seeds are the same); writes ``results.json``
    and ``table.md`` over the items fitted in this call. ``max_yaw`` (degrees): each item's
    person is turned about the vertical by a seeded uniform angle in ±max_yaw (0: facing the
    camera, as the draped data are)."""
    check_iters(iters, overrides)
    import torch
    from tqdm import tqdm

    from data.formats.sequence import load_sequence
    from dig_models.body import load_body_model
    from fitting.camera import Camera
    from fitting.fit import FitConfig
    from fitting.fit_command import read_inputs, run_fit
    from fitting.synthetic import render_frame, save_frame

    data_dir, out_dir = Path(data), Path(out)
    if not (data_dir / "index.json").is_file():
        raise FileNotFoundError(f"{data_dir}: no dataset here (index.json missing); run `dig data make`")
    bad = [k for k in (only or ()) if not 0 <= k < n]
    if bad:  # before the folder is made: a bad --items leaves nothing behind
        raise ValueError(f"--items {bad[0]}: outside the {n} items of --n {n} (0 to {n - 1})")
    if not 0.0 <= max_yaw <= 180.0:  # NaN fails too
        raise ValueError(f"--max-yaw {max_yaw}: expected degrees from 0 to 180")
    body = load_body_model("anny")
    overrides = dict(overrides or {})
    cfg = replace(FitConfig(seed=seed, resolution=resolution, latent_search=latent_search,
                            surface_tracking=surface_tracking), **overrides)
    settings = out_dir / "settings.json"
    from dig_models.garment_model import weights_fingerprint

    from dig_models.pose_prior import prior_file

    prior = prior_file(cfg.pose_prior)
    if not prior.is_file():  # before the folder is made
        raise FileNotFoundError(f"{prior}: pose prior weights not found")
    # the weights too: resuming a folder after the shipped weights changed would mix two models
    wanted = {"latent_search": latent_search, "surface_tracking": surface_tracking, "weights": weights_fingerprint(),
              "pose_prior": hashlib.sha256(prior.read_bytes()).hexdigest()[:12],
              "overrides": json.loads(json.dumps(overrides)),  # as settings.json reads back (tuples → lists)
              "max_yaw": float(max_yaw)}
    if settings.is_file():  # resumed: the items already fitted must have been fitted the same way
        before = json.loads(settings.read_text())
        before.setdefault("max_yaw", 0.0)  # folders from before the option: every person faced the camera
        for key, value in wanted.items():  # a key the folder does not record predates it: not checked
            if key in before and before[key] != value:
                raise ValueError(f"{settings}: this folder was fitted with {key}={before[key]}, this run has "
                                 f"{value}; use another --out")
    else:
        out_dir.mkdir(parents=True, exist_ok=True)
        atomic_json(settings, wanted, indent=2)
    if iters is not None:
        cfg = replace(cfg, iters=iters)
    camera = Camera(2.0 * resolution, 2.0 * resolution, resolution / 2, resolution / 2, resolution, resolution)
    items = list(enumerate(pick_frames(data_dir, n, seed)))
    if only is not None:
        items = [items[k] for k in sorted(set(only))]
    results = []
    for k, (seq_id, frame) in tqdm(items, desc="eval synthetic", unit="item"):
        item = out_dir / "items" / f"{k:03d}_{seq_id}_f{frame:03d}"
        done = item / "results.json"
        rec = json.loads(done.read_text()) if done.exists() else None
        todo = [v for v in variants if rec is None or v not in rec]
        if not todo:  # resumed: nothing left to fit here
            if "truth" not in rec:  # folders written before the truth row
                rec["truth"] = truth_metrics(dict(np.load(item / "truth.npz")), rec["garment"], body)
                atomic_json(done, rec, indent=2)
            if _backfill_centred_cd(item, rec):  # ... or before the centred CD
                atomic_json(done, rec, indent=2)
            results.append(rec)
            continue
        seq = load_sequence(data_dir / seq_id)
        garment = seq.garment["class"]
        f = seq.frames
        sl = slice(frame, frame + 1)
        yaw = float(np.random.default_rng([seed, k, 7]).uniform(-max_yaw, max_yaw)) if max_yaw else 0.0
        fr = render_frame(body, torch.as_tensor(f["betas"][sl]), torch.as_tensor(f["pose"][sl]),
                          torch.as_tensor(f["transl"][sl]), {garment: (f["garment_vertices"][frame], seq.template_faces)},
                          camera, yaw=math.radians(yaw))
        save_frame(fr, item)
        truth = dict(np.load(item / "truth.npz"))
        atomic_json(item / "init_perturbed.json", perturbed_init(truth, seed + k), indent=2)
        atomic_json(item / "init_truth.json", {"betas": truth["betas"][0].tolist(), "pose": truth["pose"][0].tolist(),
                                               "transl": truth["transl"][0].tolist()}, indent=2)
        rec = rec or {"item": item.name, "sequence": seq_id, "frame": frame, "garment": garment}
        rec["yaw_deg"] = yaw
        rec["truth"] = truth_metrics(truth, garment, body)
        for variant in todo:
            joint = variant in ("ours", "ours_no_init")  # body fitted too, from the keypoints and masks
            init = {"ours": "init_perturbed.json", "ours_no_init": None}.get(variant, "init_truth.json")
            inputs = read_inputs(str(item / "seg.png"), "cihp", camera=str(item / "camera.json"),
                                 keypoints=str(item / "keypoints.json") if joint else None,
                                 body_init=str(item / init) if init else None, garments=garment)
            vcfg = cfg if joint else replace(cfg, optimise_body=False)
            if variant in ("baseline", "smplicit"):  # SMPLicit has no collision step
                vcfg = replace(vcfg, collision_margin=0.0)
            if variant == "smplicit":
                vcfg = replace(vcfg, garment_loss="smplicit")
            fit_dir = item / f"fit_{variant}"
            run_fit(inputs, str(fit_dir), vcfg, skinning="learned" if variant.startswith("ours") else "closest",
                    show_progress=False)
            rec[variant] = evaluate_fit(fit_dir, truth, garment, body)
        _backfill_centred_cd(item, rec)  # the variants fitted before the centred CD existed
        from dig_models.metrics import mean_vertex_error

        init = json.loads((item / "init_perturbed.json").read_text())
        with torch.no_grad():
            v0 = body(torch.tensor([init["betas"]]), torch.tensor([init["pose"]]), torch.tensor([init["transl"]])).vertices[0]
        rec["init_mve_mm"] = mean_vertex_error(v0, truth["body_vertices"])
        rec["init_mve_centred_mm"] = mean_vertex_error(v0, truth["body_vertices"], centred=True)
        atomic_json(done, rec, indent=2)
        results.append(rec)
    summary = summarise(results)
    atomic_json(out_dir / "results.json", {"items": results, "summary": summary}, indent=2)
    (out_dir / "table.md").write_text(table_markdown(summary, len(results)))
    return summary


def summarise(results: list[dict]) -> dict:
    """Mean of each metric per variant and garment class."""
    from dig_models.garment_space import GARMENT_CLASSES

    out: dict = {}
    for variant in VARIANTS + ("truth",):
        for garment in GARMENT_CLASSES:
            rows = [r[variant] for r in results if r["garment"] == garment and variant in r]
            if not rows:
                continue
            d = {}
            for key in ("cd_1e4", "cd_centred_1e4", "nc", "ir", "mve_mm", "mve_centred_mm", "seconds"):
                vals = [r[key] for r in rows if r.get(key) is not None]
                if vals:
                    d[key] = float(np.mean(vals))
            ious = [np.mean(list(r["iou"].values())) for r in rows if r.get("iou")]
            d["mean_iou"] = float(np.mean(ious)) if ious else None
            d["n"] = len(rows)
            out[f"{variant}/{garment}"] = d
    for key in ("init_mve_mm", "init_mve_centred_mm"):
        inits = [r[key] for r in results if key in r]
        out[key] = float(np.mean(inits)) if inits else None
    out["n_items"] = len(results)
    return out


def table_markdown(summary: dict, n: int) -> str:
    lines = [f"# dig eval synthetic ({n} items)", "",
             "| method / garment | CD (×10⁻⁴) | centred CD (×10⁻⁴) | NC (%) | IR (%) | body MVE (mm) | centred MVE (mm) "
             "| mean IoU | s / fit | n |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    fmt = lambda v, p=2: "–" if v is None else f"{v:.{p}f}"  # noqa: E731
    for key, d in summary.items():
        if not isinstance(d, dict):
            continue
        lines.append(f"| {key} | {fmt(d.get('cd_1e4'))} | {fmt(d.get('cd_centred_1e4'))} | {fmt(d.get('nc'), 1)} | {fmt(d.get('ir'))} | "
                     f"{fmt(d.get('mve_mm'), 1)} | {fmt(d.get('mve_centred_mm'), 1)} | {fmt(d.get('mean_iou'), 3)} | {fmt(d.get('seconds'), 1)} | {d['n']} |")
    lines += ["", "truth: the simulated garment on its own body (only its IR applies). Centred CD: the garment "
              "moved by the offset between the true and the fitted body's vertex centroids (= CD when the body is "
              "the true one).", "",
              f"Initial (perturbed) body MVE: {fmt(summary.get('init_mve_mm'), 1)} mm, centred "
              f"{fmt(summary.get('init_mve_centred_mm'), 1)} mm (both bodies moved to their vertex centroid).", ""]
    return "\n".join(lines)


def check_iters(iters: int | None, overrides: dict | None = None) -> None:
    """Refuse a non-positive ``--iters`` or ``--set iters=N``, as `dig fit` does."""
    if iters is not None and iters < 1:
        raise ValueError(f"--iters must be >= 1, got {iters}")
    if overrides and "iters" in overrides and overrides["iters"] < 1:
        raise ValueError(f"--set iters must be >= 1, got {overrides['iters']}")


def _cmd(args) -> int:
    variants = tuple(v for v in args.variants.split(",") if v)
    for v in variants:
        if v not in VARIANTS:
            raise ValueError(f"--variants: unknown fit {v!r}; expected some of {', '.join(VARIANTS)}")
    check_iters(args.iters)  # before torch is imported
    from fitting.fit import config_overrides
    from fitting.fit_command import FitFlags

    flags = FitFlags.from_args(args)
    check_iters(args.iters, config_overrides(list(flags.overrides)))
    flags.config()  # every flag validated before the folder is made
    # the fit flags as FitConfig fields, --set last (as in `dig fit`)
    named = {k: getattr(flags, k) for k in ("collision_margin", "pose_space", "pose_choice")
             if getattr(flags, k) is not None}
    overrides = {**named, **({"deterministic": True} if flags.deterministic else {}),
                 **config_overrides(list(flags.overrides))}
    summary = run_eval(args.n, args.out, args.data, args.iters, args.seed, args.resolution, variants,
                       latent_search=not args.no_latent_search, surface_tracking=not args.no_surface_tracking,
                       overrides=overrides, only=_item_numbers(args.items), max_yaw=args.max_yaw)
    print(table_markdown(summary, summary["n_items"]))
    return 0


def _item_numbers(text: str | None) -> tuple[int, ...] | None:
    """``--items 3,8`` → (3, 8); None when not given."""
    if not text:
        return None
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"--items {text!r}: expected comma-separated item numbers, e.g. 3,8") from None


def register_eval(esub) -> None:
    """Add ``dig eval synthetic`` to the ``dig eval`` group (:mod:`fitting.eval_commands`)."""
    from fitting.fit_command import add_fit_config_flags

    p = esub.add_parser("synthetic", help="fit rendered held-out garments; CD/NC/IR/MVE vs a baseline")
    p.add_argument("--n", type=int, default=20, help="number of rendered frames")
    p.add_argument("--out", required=True, help="output folder (resumable)")
    p.add_argument("--data", default="datasets/dig_default", help="dataset made by `dig data make`")
    p.add_argument("--items", metavar="K,K,...",
                   help="fit only these item numbers of the --n picked (e.g. 8 or 3,8), numbered and seeded as "
                        "in the full run: a cheap check of one item")
    p.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                   help="fits per item, comma-separated (default: ours, ours_gt_body, baseline, smplicit; also "
                        "ours_no_init: body and garments from the keypoints and masks alone, no body initialisation, "
                        "as `dig fit` without --body-init); a rerun fits only the variants an item's results.json lacks")
    p.add_argument("--no-surface-tracking", action="store_true",
                   help="garment vertices stay put between re-extractions (FitConfig.surface_tracking=False), "
                        "for the A/B")
    add_fit_config_flags(p)  # the fit flags of `dig fit`; --resolution is also the rendered label map's size
    p.add_argument("--max-yaw", type=float, default=0.0, metavar="DEG",
                   help="turn each item's person about the vertical by a seeded random angle within ±DEG degrees "
                        "(default 0: facing the camera, as the draped data are)")
    p.set_defaults(func=_cmd)
