"""`dig fit`: reconstruct body and garments from one segmented photo.

Every input is read and checked before anything is fitted or written; outputs appear in
DIR only when the whole fit succeeded (:func:`fitting.report.write_outputs`).
"""
from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)


@dataclass
class FitInputs:
    """Everything `dig fit` read and checked, at the label map's full resolution."""

    labels: np.ndarray            # (H, W) DIG labels
    photo: np.ndarray | None      # (H, W, 3) RGB
    keypoints: object | None      # fitting.inputs.Keypoints
    camera: object | None         # fitting.camera.Camera, or None for the default
    body_init: dict | None
    garments: list[str]
    source: str


def read_inputs(seg: str, labels: str = "cihp", image: str | None = None, instances: str | None = None,
                person: int | None = None, keypoints: str | None = None, camera: str | None = None,
                body_init: str | None = None, garments: str = "auto") -> FitInputs:
    """Read and validate every input of a fit; raises ValueError / FileNotFoundError."""
    from fitting.camera import load_camera
    from fitting.inputs import (garments_present, load_body_init, load_instances, load_keypoints, load_label_map,
                                load_photo, select_person)

    lab = load_label_map(seg, labels)
    size = (lab.shape[1], lab.shape[0])
    inst = load_instances(instances, size) if instances else None
    if person is not None and inst is None:
        raise ValueError("--person needs --instances")
    lab = select_person(lab, inst, person, seg)
    photo = load_photo(image, size) if image else None
    kp = load_keypoints(keypoints, person_mask=lab > 0) if keypoints else None
    cam = None
    if camera:
        cam = load_camera(camera)
        if (cam.width, cam.height) != size:
            raise ValueError(f"{camera}: camera is {cam.width}x{cam.height} but the label map is {size[0]}x{size[1]}")
    init = load_body_init(body_init) if body_init else None
    if garments == "auto":
        chosen = garments_present(lab)
    else:
        chosen = [g.strip() for g in garments.split(",") if g.strip()]
        bad = [g for g in chosen if g not in ("upper", "lower")]
        if bad or not chosen:
            raise ValueError(f"--garments must be auto, upper, lower or upper,lower; got {garments!r}")
    return FitInputs(lab, photo, kp, cam, init, chosen, seg)


def build_fitter(inputs: FitInputs, config=None, body_spec: str = "anny", device: str = "auto",
                 weights: str | None = None, skinning: str = "learned", progress=None):
    """The :class:`fitting.fit.Fitter` of one input, not run yet: models loaded (a missing
    weight file fails here), the label map resized to ``config.resolution``. Returns
    ``(fitter, render camera, input camera)``."""
    import torch

    from dig_models.body import load_body_model
    from dig_models.garment_model import load_garment_model
    from fitting.fit import FitConfig, Fitter, default_camera, resize_labels
    from fitting.inputs import Keypoints
    from fitting.labels import one_hot

    config = config or FitConfig()
    h, w = inputs.labels.shape
    garment_models = {g: load_garment_model(g, weights, skinning=(skinning == "learned")) for g in inputs.garments}
    body = load_body_model(body_spec)
    pose_prior = shape_prior = None
    if body.name == "anny":
        from dig_models.pose_prior import load_pose_prior, prior_file
        from dig_models.shape_prior import ShapePrior

        pose_prior, shape_prior = load_pose_prior(path=prior_file(config.pose_prior)), ShapePrior()
    full_cam = inputs.camera or default_camera(w, h)
    small = resize_labels(inputs.labels, config.resolution)
    sh, sw = small.shape
    cam = full_cam.resized(sw, sh)
    target = torch.from_numpy(one_hot(small))
    kp = None
    if inputs.keypoints is not None:
        k = inputs.keypoints
        kp = Keypoints(k.xy * np.array([sw / w, sh / h]), k.confidence, k.joints)
    fitter = Fitter(body, garment_models, target, cam, config, pose_prior, shape_prior, kp, inputs.body_init,
                    optimise_focal=inputs.camera is None, device=device, progress=progress)
    return fitter, cam, full_cam


def run_fit(inputs: FitInputs, out: str, config=None, body_spec: str = "anny", device: str = "auto",
            weights: str | None = None, skinning: str = "learned", show_progress: bool = True):
    """Fit and write the outputs; returns the :class:`fitting.fit.FitResult`."""
    from tqdm import tqdm

    from fitting.camera import Camera
    from fitting.fit import FitConfig
    from fitting.report import write_outputs

    config = config or FitConfig()
    t0 = time.perf_counter()
    h, w = inputs.labels.shape
    bar = None  # made once the models loaded: a missing weight file's error stays one line

    def progress(stage, i, n, terms):
        bar.set_postfix_str(f"{stage} loss {terms['total']:.3f}")
        bar.update(1)

    fitter, cam, full_cam = build_fitter(inputs, config, body_spec, device, weights, skinning, progress)
    # pose_space='best' runs the body stage twice
    bar = tqdm(total=fitter.total_iterations(), desc="fit", unit="it", disable=not show_progress, leave=False)
    result = fitter.run()
    bar.close()
    # report the camera at the input's resolution
    s = result.camera.fx / cam.fx
    result.camera = Camera(full_cam.fx * s, full_cam.fy * s, full_cam.cx, full_cam.cy, w, h)
    result.seconds["total_s"] = time.perf_counter() - t0
    write_outputs(out, result, body_spec, fitter.body.faces, extra_params={"labels_input": inputs.source},
                  extra_report={"render_resolution": [cam.width, cam.height], "garments_fitted": inputs.garments,
                                "skinning": skinning, "config": {k: v for k, v in vars(config).items()}},
                  photo=inputs.photo, image_size=(w, h))
    return result


def fit_config(iters: int | None = None, resolution: int = 256, seed: int = 0,
               collision_margin: float | None = None, latent_search: bool = True, pose_space: str | None = None,
               deterministic: bool = False, choose_after: str = "body"):
    """The FitConfig of the `dig fit` / `dig batch` flags (None: FitConfig's default), validated."""
    from fitting.fit import FitConfig

    cfg = FitConfig()
    if iters is not None:
        if iters < 1:
            raise ValueError(f"--iters must be >= 1, got {iters}")
        cfg = replace(cfg, iters=iters)
    if resolution < 16:
        raise ValueError(f"--resolution must be >= 16 pixels, got {resolution}")
    cfg = replace(cfg, seed=seed, resolution=resolution, latent_search=bool(latent_search),
                  deterministic=bool(deterministic))
    if collision_margin is not None:
        if not collision_margin >= 0:
            raise ValueError(f"--collision-margin must be >= 0 metres, got {collision_margin}")
        cfg = replace(cfg, collision_margin=collision_margin)
    if pose_space is not None:
        cfg = replace(cfg, pose_space=pose_space)  # FitConfig refuses an unknown one
    if choose_after not in ("body", "end"):
        raise ValueError(f"--choose-after must be body or end, got {choose_after!r}")
    if choose_after == "end":  # each branch runs the whole garment stage (FitConfig.best_probe_iters)
        cfg = replace(cfg, best_probe_iters=cfg.stage_iters()[2])
    return cfg


def add_fit_config_flags(p) -> None:
    """The flags :func:`fit_config` reads, shared by `dig fit` and `dig batch`."""
    p.add_argument("--collision-margin", type=float, default=None,
                   help="push draped garment points out of the body to this clearance, metres; 0: off "
                        "(default: FitConfig.collision_margin, 4 mm)")
    p.add_argument("--no-latent-search", action="store_true",
                   help="start every garment's z at the mean code (the paper) instead of the best of the mean "
                        "code and each garment family's mean code")
    p.add_argument("--pose-space", choices=("best", "angles", "latent"), default=None,
                   help="body joints fitted as angles, in the pose prior's latent space (plus a residual), or "
                        "the body stage both ways keeping the better fit (default: FitConfig.pose_space, best)")
    p.add_argument("--choose-after", choices=("body", "end"), default="body",
                   help="with --pose-space best: keep the better branch after the body stage, or run both "
                        "branches to the end of the fit (garments included) and keep the better one: ~1.7x "
                        "the time (mean body error 79 -> 71 mm on dig eval-synthetic --variants ours_no_init)")
    p.add_argument("--deterministic", action="store_true",
                   help="the same inputs and seed give the same fit, bit for bit (CPU: Dr.Jit on one thread, "
                        "~15%% slower); without it two runs differ by drjit's summation order")


def _cmd_fit(args) -> int:
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise ValueError(f"{out}: output folder is not empty (use --overwrite to replace its files)")
    inputs = read_inputs(args.seg, args.labels, args.image, args.instances, args.person, args.keypoints, args.camera,
                         args.body_init, args.garments)
    cfg = fit_config(args.iters, args.resolution, args.seed, args.collision_margin, not args.no_latent_search,
                     args.pose_space, args.deterministic, args.choose_after)
    result = run_fit(inputs, args.out, cfg, args.body, args.device, args.weights, args.skinning)
    ious = ", ".join(f"{k} {v:.3f}" for k, v in result.iou.items())
    print(f"dig fit: {args.out}: IoU {ious}; {result.seconds['total_s']:.1f} s "
          f"(garments: {', '.join(inputs.garments) or 'none'})")
    return 0


def register(sub) -> None:
    """Add ``dig fit`` to the CLI."""
    p = sub.add_parser("fit", help="fit body and garments to a segmented photo",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--seg", required=True, help="label map PNG (palette or grey label ids)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--image", help="the photo (for overlay.png)")
    p.add_argument("--labels", default="cihp", choices=("cihp", "lip", "atr", "simple"), help="label convention")
    p.add_argument("--instances", help="instance map PNG (0 background, k person k)")
    p.add_argument("--person", type=int, help="person id in the instance map (default: the largest)")
    p.add_argument("--keypoints", help="OpenPose JSON (BODY_25, or COCO 18)")
    p.add_argument("--camera", help='CAMERA.json {"fx","fy","cx","cy","width","height"}; default: f = 1.2 × longer side, focal fitted')
    p.add_argument("--body-init", help="JSON with betas / pose / transl to start from")
    p.add_argument("--garments", default="auto", help="auto, upper, lower or upper,lower")
    p.add_argument("--iters", type=int, help="total iterations (default: FitConfig.iters)")
    p.add_argument("--resolution", type=int, default=256, help="longest side of the rendered masks")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="Mitsuba device")
    p.add_argument("--body", default="anny", help="body model: anny or smpl:PATH")
    p.add_argument("--weights", help="folder with {class}_sdf/_skinning.safetensors (default: shipped)")
    p.add_argument("--skinning", default="learned", choices=("learned", "closest"),
                   help="learned skinning field, or the closest-body-vertex baseline")
    add_fit_config_flags(p)
    p.add_argument("--overwrite", action="store_true", help="allow a non-empty output folder")
    p.set_defaults(func=_cmd_fit)
