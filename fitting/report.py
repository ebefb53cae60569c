"""Writing a fit's outputs: meshes, parameters, report and pictures, all or nothing.

Files (camera frame, metres): ``body.obj``, ``upper.obj``, ``lower.obj``,
``upper_canonical.obj``, ``lower_canonical.obj``, ``params.json``, ``report.json``,
``overlay.png``, ``masks.png`` (rows: body, upper, lower; columns: target | fit |
difference), ``loss.png`` (loss terms per iteration and IoU per stage, :mod:`fitting.plots`),
``fit.glb`` (body, garments and camera in one glTF binary) and, with a garment,
``canonical.glb`` (the ``*_canonical`` garments) (:mod:`fitting.gltf`), and ``report.html``, all of
it on one page that opens from disk (:mod:`fitting.report_html`).
They are written into a hidden temporary folder beside the output folder and moved in only
when all exist, so a failed run leaves nothing behind.
"""
from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
import torch

from dig_models.files import write_mesh
from fitting.fit import FitResult
from fitting.gltf import write_canonical_glb, write_fit_glb
from fitting.labels import DIG_CLASSES
from fitting.plots import write_loss_png
from fitting.report_html import write_report_html

CLASS_COLOURS = np.array([[230, 180, 140], [60, 120, 220], [220, 80, 60]], dtype=np.float32)  # body, upper, lower (RGB)


OBJ_HEADER = "DIG fit output: camera frame (OpenCV axes), metres"


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), cv2.cvtColor(np.clip(rgb, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write the image")


def class_colours() -> dict[str, tuple[int, int, int]]:
    """Class name -> the RGB colour (0..255) the overlay gives it."""
    return {c: tuple(int(v) for v in rgb) for c, rgb in zip(DIG_CLASSES, CLASS_COLOURS)}


def colourise(masks: np.ndarray) -> np.ndarray:
    """(H, W, 3) class masks → (H, W, 3) RGB picture, background black."""
    return np.einsum("hwc,ck->hwk", np.clip(masks, 0, 1), CLASS_COLOURS)


def overlay_image(result: FitResult, photo: np.ndarray | None, size: tuple[int, int], crop=None) -> np.ndarray:
    """The fitted classes at 60 % opacity over the photo (or the target label map); ``crop``
    (:class:`fitting.crop.Crop`) places the fit's window in the photo (None: the whole photo)."""
    from fitting.crop import Crop

    w, h = size
    crop = crop or Crop(0, 0, w, h)
    masks = result.masks.cpu().numpy()
    fit = crop.paste(colourise(masks), w, h)
    cover = crop.paste(masks.sum(-1).clip(0, 1)[..., None], w, h)
    base = photo.astype(np.float32) if photo is not None else \
        0.6 * crop.paste(colourise(result.target.cpu().numpy()), w, h, interpolation="nearest")
    return base * (1 - 0.6 * cover) + 0.6 * cover * fit


def masks_image(result: FitResult) -> np.ndarray:
    """Rows body / upper / lower; columns target | fit | difference (red: missing, blue: extra)."""
    t = result.target.cpu().numpy()
    p = result.masks.cpu().numpy().clip(0, 1)
    rows = []
    for c in range(3):
        grey = lambda m: np.repeat(255 * m[..., None], 3, -1)  # noqa: E731
        diff = np.zeros(t.shape[:2] + (3,), np.float32)
        diff[..., 0] = 255 * np.clip(t[..., c] - p[..., c], 0, 1)
        diff[..., 2] = 255 * np.clip(p[..., c] - t[..., c], 0, 1)
        sep = np.full((t.shape[0], 2, 3), 128.0)
        rows.append(np.concatenate([grey(t[..., c]), sep, grey(p[..., c]), sep, diff], axis=1))
    sep = np.full((2, rows[0].shape[1], 3), 128.0)
    return np.concatenate([rows[0], sep, rows[1], sep, rows[2]], axis=0)


def write_outputs(out_dir: str | Path, result: FitResult, body_model_name: str, body_faces: torch.Tensor,
                  extra_params: dict, extra_report: dict, photo: np.ndarray | None, image_size: tuple[int, int],
                  crop=None) -> None:
    """Write every output of a fit into ``out_dir`` (created), all or nothing."""
    out_dir = Path(out_dir)
    tmp = out_dir.parent / f".{out_dir.name}.partial-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        write_mesh(tmp / "body.obj", result.body_vertices, body_faces, OBJ_HEADER)
        garments = {}
        posed, canonical = {"body": (result.body_vertices, body_faces)}, {}
        for name, g in result.garments.items():
            if name in result.garment_vertices:
                write_mesh(tmp / f"{name}.obj", result.garment_vertices[name], g.faces, OBJ_HEADER)
                write_mesh(tmp / f"{name}_canonical.obj", g.vertices, g.faces, OBJ_HEADER)
                posed[name], canonical[name] = (result.garment_vertices[name], g.faces), (g.vertices, g.faces)
            garments[name] = {"z": g.z.detach().tolist(), "extractions": g.extractions,
                              "skinning_points_evaluated": g.evaluated_points,
                              "vertices": int(g.vertices.shape[0]) if g.vertices is not None else 0}
        b = result.body
        params = {
            "body_model": body_model_name,
            "body": {"betas": b.betas[0].tolist(), "pose": b.pose[0].tolist(), "transl": b.transl[0].tolist()},
            "garments": {k: {"z": v["z"]} for k, v in garments.items()},
            "camera": result.camera.to_dict(),
            **extra_params,
        }
        report = {
            "iou": result.iou,
            "mean_iou": float(np.mean(list(result.iou.values()))) if result.iou else None,
            "interpenetration_pct": result.interpenetration,
            "iterations": len(result.history),
            "seconds": result.seconds,
            "final_losses": {k: v for k, v in result.history[-1].items()} if result.history else {},
            "garments": garments,
            "latent_search": result.latent_search,
            "limb_flips": result.limb_flips,
            "pose_space": result.pose_space,
            "iou_per_stage": result.stage_iou,
            **extra_report,
        }
        (tmp / "params.json").write_text(json.dumps(params, indent=2))
        (tmp / "report.json").write_text(json.dumps(report, indent=2))
        _write_png(tmp / "overlay.png", overlay_image(result, photo, image_size, crop))
        _write_png(tmp / "masks.png", masks_image(result))
        write_loss_png(tmp / "loss.png", result.history, result.stage_iou, class_colours())
        write_fit_glb(tmp / "fit.glb", posed, class_colours(), result.camera)
        if canonical:
            write_canonical_glb(tmp / "canonical.glb", canonical, class_colours())
        write_report_html(tmp, class_colours(), title=f"DIG fit: {out_dir.name}")
        out_dir.mkdir(parents=True, exist_ok=True)
        # the folder's commit, not a file write (so not dig_models.files): each file is complete in tmp
        for f in sorted(tmp.iterdir()):
            os.replace(f, out_dir / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

