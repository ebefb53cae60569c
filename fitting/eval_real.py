"""`dig eval real DIR --out OUT`: fit every person of a set of real photos and score the fits.

DIR holds one folder per case in the `dig batch` item layout (``seg.png``; ``photo.jpg|png``,
``inst.png``, ``keypoints.json``, ``camera.json`` optional; ``item.json`` with ``labels`` and
optionally ``person``). Every person of a case is fitted (the instance map's people, or the
label map's automatic split, :mod:`fitting.people`) in four variants:

* ``fit`` / ``fit_no_keypoints``: `dig fit` with and without the case's keypoints;
* ``placed`` / ``placed_no_keypoints``: the body placed from the keypoints (or the mask's box
  alone) with no image optimisation and the garments at their mean code
  (:meth:`fitting.fit.Fitter.place`) — the baselines that show what the fit adds.

The ``*keypoints`` variants run on cases with keypoints only. Scores are computed here, at the
label map's full resolution and independently of the fit's loss: every fitted person's meshes
are rendered through the full photo's camera; pixels the models cannot represent
(:data:`fitting.labels.UNKNOWN`) and dress pixels are left out. A case with an instance map is
scored per person (the other people's pixels left out); a case without one is scored once, as
the union of all the people fitted in it against the whole label map (per-person figures
against the automatic split are a secondary column). Per unit: IoU of body, upper, lower and
the whole person, the whole person's boundary F-score (``--boundary-tolerance`` pixels),
keypoint error (pixels) and seconds per fit. Means are over the units that have a class.

Outputs: ``OUT/eval_real.md``, ``OUT/eval_real.json``, ``OUT/contact_sheet.png`` (every case's
overlay, worst first) and ``OUT/fits/<variant>/<case>/p<K>/`` (what `dig fit` writes; a rerun
skips the fits already there, so an interrupted evaluation resumes).
"""
from __future__ import annotations

import json
import logging
import math
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dig_models.files import atomic_json, atomic_write
from fitting.labels import DIG_CLASSES

logger = logging.getLogger(__name__)

VARIANTS = ("fit", "fit_no_keypoints", "placed", "placed_no_keypoints")
SCORE_CLASSES = (*DIG_CLASSES, "person")
SKIRT_DRESS_IDS = {"cihp": (6, 12), "lip": (6, 12), "atr": (5, 7), "simple": ()}


@dataclass(frozen=True)
class RealCase:
    """One case of a real set: its files by role, label convention, people to fit."""

    name: str
    files: dict
    labels: str
    people: tuple[int, ...]
    split: str                  # "instances" or "automatic"

    @property
    def has_keypoints(self) -> bool:
        return "keypoints" in self.files


def list_cases(root: str | Path) -> list[RealCase]:
    """The cases of a real set, with the people each holds; raises ValueError naming the first
    broken case (an evaluation scores every case or none)."""
    from fitting.batch import list_items
    from fitting.fit_command import split_label_map
    from fitting.inputs import load_instances, load_label_ids
    from fitting.labels import to_dig_labels

    cases = []
    for it in list_items(root):
        if it.error:
            raise ValueError(it.error)
        conv = it.options.get("labels", "cihp")
        ids, _ = load_label_ids(it.files["seg"], conv)
        lab = to_dig_labels(ids, conv, source=str(it.files["seg"]))
        if "inst" in it.files:
            inst, split = load_instances(it.files["inst"], (lab.shape[1], lab.shape[0])), "instances"
            inst = np.where(lab > 0, inst, 0)
        else:
            kp = str(it.files["keypoints"]) if "keypoints" in it.files else None
            inst, split = split_label_map(ids, lab, conv, kp), "automatic"
        people, counts = np.unique(inst[inst > 0], return_counts=True)
        people = [int(p) for p, c in zip(people, counts) if c >= 16]
        if "person" in it.options:
            people = [int(it.options["person"])]
        if not people:
            raise ValueError(f"{it.files['seg']}: no person in the label map")
        cases.append(RealCase(it.name, dict(it.files), conv, tuple(people), split))
    return cases


def fit_person(case: RealCase, person: int, variant: str, out_dir: Path, config, **fit_kw) -> dict:
    """Run one fit into ``out_dir`` unless its report is there; returns its report.json (or
    ``{"error": line}``)."""
    from fitting.fit_command import read_inputs, run_fit

    report = out_dir / "report.json"
    if report.is_file():
        return json.loads(report.read_text())
    f = case.files
    keypoints = str(f["keypoints"]) if "keypoints" in f and not variant.endswith("no_keypoints") else None
    try:
        inputs = read_inputs(str(f["seg"]), case.labels, str(f["photo"]) if "photo" in f else None,
                             str(f["inst"]) if "inst" in f else None, person, keypoints,
                             str(f["camera"]) if "camera" in f else None)
        run_fit(inputs, str(out_dir), config, show_progress=False, place_only=variant.startswith("placed"), **fit_kw)
    except Exception as e:  # noqa: BLE001 - a lost fit is recorded, the others still run
        logger.debug("%s", traceback.format_exc())
        return {"error": f"{type(e).__name__}: {e}".splitlines()[0]}
    return json.loads(report.read_text())


# ---------------------------------------------------------------------------------------------
# Scoring


def render_people(fit_dirs: list[Path], width: int, height: int, spp: int = 16) -> np.ndarray:
    """(H, W, 3) masks of body, upper, lower of every fitted person in ``fit_dirs`` rendered
    together (occlusion between them included) through the photo's camera. Each fit has its own
    fitted focal: its vertices are scaled so that one camera (the first fit's) shows each as its
    own camera does."""
    import torch
    import trimesh

    from fitting.camera import Camera
    from fitting.render import MaskRenderer, MeshInput

    meshes, cam0 = [], None
    for d in fit_dirs:
        cam = Camera(**json.loads((d / "params.json").read_text())["camera"])
        cam0 = cam0 or cam
        s = torch.tensor([cam.fx / cam0.fx, cam.fy / cam0.fy, 1.0])
        shift = torch.tensor([(cam.cx - cam0.cx) / cam0.fx, (cam.cy - cam0.cy) / cam0.fy])
        for label, name in enumerate(DIG_CLASSES):
            if not (d / f"{name}.obj").is_file():
                continue
            m = trimesh.load(d / f"{name}.obj", process=False, force="mesh")
            if len(m.faces) == 0:
                continue
            v = torch.as_tensor(np.asarray(m.vertices), dtype=torch.float32) * s
            v[:, :2] += shift * v[:, 2:3]  # a different principal point, as a shear in depth
            meshes.append(MeshInput(v, torch.as_tensor(np.asarray(m.faces), dtype=torch.int64), label,
                                    two_sided=name != "body"))
    if not meshes:
        return np.zeros((height, width, 3), np.float32)
    cam0 = Camera(cam0.fx, cam0.fy, cam0.cx, cam0.cy, width, height)
    return MaskRenderer(cam0, num_classes=3, spp=spp).render_target(meshes, spp=spp).cpu().numpy()


def hard_labels(masks: np.ndarray) -> np.ndarray:
    """(H, W, 3) soft masks → (H, W) DIG labels: the strongest class where any exceeds 0.5."""
    from fitting.labels import BACKGROUND

    cls = masks.argmax(-1).astype(np.uint8) + 1
    return np.where(masks.max(-1) > 0.5, cls, BACKGROUND).astype(np.uint8)


def _boundary(mask: np.ndarray) -> np.ndarray:
    import cv2

    m = mask.astype(np.uint8)
    return (m - cv2.erode(m, np.ones((3, 3), np.uint8))) > 0


def boundary_f_score(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, tolerance: float) -> float | None:
    """F-score of the boundaries of two (H, W) bool masks: a boundary pixel is matched when the
    other's boundary lies within ``tolerance`` pixels; boundary pixels outside ``valid`` are left out."""
    from scipy import ndimage

    bp, bg = _boundary(pred) & valid, _boundary(gt) & valid
    if not bp.any() and not bg.any():
        return None
    if not bp.any() or not bg.any():
        return 0.0
    dp = ndimage.distance_transform_edt(~_boundary(pred))
    dg = ndimage.distance_transform_edt(~_boundary(gt))
    precision = float((dg[bp] <= tolerance).mean())
    recall = float((dp[bg] <= tolerance).mean())
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def score_masks(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, tolerance: float = 3.0) -> dict:
    """IoU per class and of the whole person, and the person's boundary F-score, of (H, W) DIG
    label maps ``pred`` and ``gt`` over the ``valid`` pixels; a class absent from both: None."""
    from fitting.labels import BODY, LOWER, UPPER

    out = {}
    for name, c in (("body", BODY), ("upper", UPPER), ("lower", LOWER)):
        p, g = (pred == c) & valid, (gt == c) & valid
        union = int((p | g).sum())
        out[name] = float((p & g).sum() / union) if union and g.any() else None
    p, g = (pred > 0) & valid, np.isin(gt, (BODY, UPPER, LOWER)) & valid
    union = int((p | g).sum())
    out["person"] = float((p & g).sum() / union) if union else None
    out["boundary_f"] = boundary_f_score(pred > 0, g, valid, tolerance)
    return out


def score_case(case: RealCase, fits: dict[int, Path], tolerance: float) -> dict:
    """The scores of one case's fits of one variant (:func:`score_masks`): per person with an
    instance map, of the union of the people otherwise (per person against the automatic split
    under ``per_person``)."""
    from fitting.fit_command import split_label_map
    from fitting.inputs import load_instances, load_label_ids
    from fitting.labels import DRESS_IDS, UNKNOWN, to_dig_labels

    ids, _ = load_label_ids(case.files["seg"], case.labels)
    gt = to_dig_labels(ids, case.labels, source=str(case.files["seg"]))
    h, w = gt.shape
    valid = (gt != UNKNOWN) & ~np.isin(ids, DRESS_IDS[case.labels])
    if case.split == "instances":
        inst = load_instances(case.files["inst"], (w, h))
    else:
        kp = str(case.files["keypoints"]) if "keypoints" in case.files else None
        inst = split_label_map(ids, gt, case.labels, kp) if len(case.people) > 1 else (gt > 0).astype(np.int64)
    per_person = {}
    for k, d in fits.items():
        pred = hard_labels(render_people([d], w, h))
        others = (inst > 0) & (inst != k)
        per_person[str(k)] = score_masks(pred, np.where(inst == k, gt, 0), valid & ~others, tolerance)
    if case.split == "instances":
        units = list(per_person.values())
        preds = None
    else:
        preds = hard_labels(render_people(list(fits.values()), w, h)) if fits else np.zeros((h, w), np.uint8)
        units = [score_masks(preds, gt, valid, tolerance)]
    skirt = bool(np.isin(ids[gt > 0], SKIRT_DRESS_IDS[case.labels]).any())
    return {"units": units, "per_person": per_person, "skirt_or_dress": skirt, "pred": preds}


def _mean(values) -> float | None:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def summarise(rows: list[dict]) -> dict:
    """Means over units of each score (None-free), of the keypoint error and the seconds."""
    units = [u for r in rows for u in r["units"]]
    out = {k: _mean(u.get(k) for u in units) for k in (*SCORE_CLASSES, "boundary_f")}
    out["units"] = len(units)
    out["per_person_person_iou"] = _mean(p.get("person") for r in rows for p in r["per_person"].values())
    out["keypoint_error_px"] = _mean(x for r in rows for x in r["keypoint_error_px"])
    out["seconds_per_fit"] = _mean(x for r in rows for x in r["seconds"])
    out["failed_fits"] = sum(len(r["errors"]) for r in rows)
    return out


def contact_sheet(tiles: list[tuple[str, float | None, np.ndarray]], height: int = 240, columns: int = 4) -> np.ndarray:
    """(name, person IoU, RGB overlay) tiles, worst first, on a grid with a caption each."""
    import cv2

    tiles = sorted(tiles, key=lambda t: -1.0 if t[1] is None else t[1])
    cells = []
    for name, iou, img in tiles:
        w = max(1, round(img.shape[1] * height / img.shape[0]))
        c = cv2.resize(img.astype(np.uint8), (w, height), interpolation=cv2.INTER_AREA)
        c = np.concatenate([np.full((22, w, 3), 255, np.uint8), c], axis=0)
        label = f"{name}  IoU {iou:.3f}" if iou is not None else f"{name}  (no score)"
        cv2.putText(c, label, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cells.append(c)
    width = max(c.shape[1] for c in cells)
    cells = [np.pad(c, ((0, 0), (0, width - c.shape[1]), (0, 0)), constant_values=255) for c in cells]
    while len(cells) % columns:
        cells.append(np.full_like(cells[0], 255))
    rows = [np.concatenate(cells[i:i + columns], axis=1) for i in range(0, len(cells), columns)]
    return np.concatenate(rows, axis=0)


def _overlay(case: RealCase, pred: np.ndarray) -> np.ndarray:
    from fitting.inputs import _read_image
    from fitting.report import CLASS_COLOURS

    h, w = pred.shape
    if "photo" in case.files:
        base = np.asarray(_read_image(Path(case.files["photo"]), "photo").convert("RGB").resize((w, h)), np.float32)
    else:
        base = np.zeros((h, w, 3), np.float32)
    colours = np.concatenate([np.zeros((1, 3)), np.asarray(CLASS_COLOURS, np.float32)], 0)
    cover = (pred > 0)[..., None] * 0.6
    return base * (1 - cover) + cover * colours[pred]


def markdown(summary: dict, cases: list[dict], root: str) -> str:
    def f(x, d=3):
        return "–" if x is None else f"{x:.{d}f}"

    lines = [f"# dig eval real {root}", "",
             "Means over units (a person of an instance map, else a case's people together); hair, hat, "
             "gloves, sunglasses, scarf, belt, bag and dress pixels left out.", "",
             "| variant | subset | units | body | upper | lower | person | boundary F | person, per person "
             "(automatic split) | keypoint error (px) | s / fit | failed |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, s in summary.items():
        variant, subset = key.split("|")
        lines.append(f"| {variant} | {subset} | {s['units']} | {f(s['body'])} | {f(s['upper'])} | {f(s['lower'])} | "
                     f"{f(s['person'])} | {f(s['boundary_f'])} | {f(s['per_person_person_iou'])} | "
                     f"{f(s['keypoint_error_px'], 1)} | {f(s['seconds_per_fit'], 1)} | {s['failed_fits']} |")
    lines += ["", "## Per case", "", "| case | variant | people | body | upper | lower | person | boundary F |",
              "|---|---|---|---|---|---|---|---|"]
    for c in cases:
        u = {k: _mean(x.get(k) for x in c["units"]) for k in (*SCORE_CLASSES, "boundary_f")}
        lines.append(f"| {c['case']} | {c['variant']} | {c['people']} | {f(u['body'])} | {f(u['upper'])} | "
                     f"{f(u['lower'])} | {f(u['person'])} | {f(u['boundary_f'])} |")
    return "\n".join(lines) + "\n"


def run_eval_real(root: str, out: str, config, variants=VARIANTS, tolerance: float = 3.0, progress: bool = True,
                  **fit_kw) -> dict:
    """Fit and score every case of ``root`` into ``out`` (resumable); returns the summary."""
    from PIL import Image
    from tqdm import tqdm

    cases = list_cases(root)
    out = Path(out)
    (out / "fits").mkdir(parents=True, exist_ok=True)
    jobs = [(c, v, k) for v in variants for c in cases if c.has_keypoints or "keypoints" not in v for k in c.people]
    bar = tqdm(total=len(jobs), desc="eval real", unit="fit", disable=not progress)
    reports = {}
    for c, v, k in jobs:
        bar.set_postfix_str(f"{v} {c.name} p{k}")
        reports[(c.name, v, k)] = fit_person(c, k, v, out / "fits" / v / c.name / f"p{k}", config, **fit_kw)
        bar.update(1)
    bar.close()
    case_rows, tiles = [], []
    for v in variants:
        for c in cases:
            if "keypoints" in v and not c.has_keypoints:
                continue
            reps = {k: reports[(c.name, v, k)] for k in c.people}
            fits = {k: out / "fits" / v / c.name / f"p{k}" for k, r in reps.items() if "error" not in r}
            s = score_case(c, fits, tolerance)
            pred = s.pop("pred")
            row = {"case": c.name, "variant": v, "people": len(c.people), "split": c.split,
                   "keypoints": c.has_keypoints, **s,
                   "keypoint_error_px": [r.get("keypoint_error_px") for r in reps.values() if "error" not in r],
                   "seconds": [r["seconds"]["total_s"] for r in reps.values() if "error" not in r],
                   "errors": {str(k): r["error"] for k, r in reps.items() if "error" in r}}
            case_rows.append(row)
            if v == "fit":
                if pred is None:
                    h, w = Image.open(c.files["seg"]).size[::-1]
                    pred = hard_labels(render_people(list(fits.values()), w, h)) if fits else np.zeros((h, w), np.uint8)
                tiles.append((f"{c.name} ({v})", _mean(u.get("person") for u in row["units"]), _overlay(c, pred)))
    summary = {}
    for mode in ("fit", "placed"):
        # with keypoints: the cases that have them; the label map alone: the others' own fit too
        with_kp = [r for r in case_rows if r["variant"] == mode and r["keypoints"]]
        alone = [r for r in case_rows if r["variant"] == f"{mode}_no_keypoints"
                 or (r["variant"] == mode and not r["keypoints"])]
        for name, rs in ((f"{mode}, with keypoints", with_kp), (f"{mode}, label map alone", alone)):
            for subset, sel in (("all", rs), ("no skirt or dress", [r for r in rs if not r["skirt_or_dress"]])):
                if sel:
                    summary[f"{name}|{subset}"] = summarise(sel)
    doc = {"root": str(root), "config": {k: v for k, v in vars(config).items()}, "summary": summary,
           "cases": case_rows}
    atomic_json(out / "eval_real.json", doc, indent=2)
    atomic_write(out / "eval_real.md", markdown(summary, case_rows, str(root)))
    if tiles:
        import io

        buf = io.BytesIO()
        Image.fromarray(np.clip(contact_sheet(tiles), 0, 255).astype(np.uint8)).save(buf, format="PNG")
        atomic_write(out / "contact_sheet.png", buf.getvalue())
    return doc


def _cmd_eval_real(args) -> int:
    from fitting.fit_command import FitFlags

    variants = tuple(v.strip() for v in args.variants.split(",") if v.strip())
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise ValueError(f"--variants: {', '.join(bad) or 'none'}: expected a comma-separated subset of "
                         f"{', '.join(VARIANTS)}")
    if not args.boundary_tolerance > 0:
        raise ValueError(f"--boundary-tolerance must be > 0 pixels, got {args.boundary_tolerance}")
    cfg = FitFlags.from_args(args).config()
    t0 = time.perf_counter()
    doc = run_eval_real(args.dir, args.out, cfg, variants, args.boundary_tolerance)
    print((Path(args.out) / "eval_real.md").read_text(), end="")
    failed = sum(len(r["errors"]) for r in doc["cases"])
    print(f"dig eval real: {args.out}: {len(doc['cases'])} case rows, {failed} failed fits, "
          f"{time.perf_counter() - t0:.0f} s")
    return 1 if failed else 0


def register_eval(esub) -> None:
    """Add ``dig eval real`` to the ``dig eval`` group (:mod:`fitting.eval_commands`)."""
    from fitting.fit_command import add_fit_config_flags

    p = esub.add_parser("real", help="fit every person of a set of real photos; per-class IoU at full resolution, "
                                     "with no-optimisation baselines")
    p.add_argument("dir", help="folder of cases in the `dig batch` item layout")
    p.add_argument("--out", required=True, help="output folder (resumable)")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated subset of {', '.join(VARIANTS)}")
    p.add_argument("--boundary-tolerance", type=float, default=3.0, help="pixels")
    add_fit_config_flags(p)
    p.set_defaults(func=_cmd_eval_real)
