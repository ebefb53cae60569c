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
    labels_format: str = "grey ids"   # how the label map was read (fitting.inputs.load_label_ids)
    person: dict | None = None        # which person was chosen: {"id", "of", "split": "instances" | "automatic"}
    part_keypoints: object | None = None  # keypoints read off the part labels (fitting.part_keypoints)
    parts_face_away: bool = False     # the parse shows hair and no face (fitting.part_keypoints.faces_away)
    head: np.ndarray | None = None    # (H, W) bool face and hair pixels of the person (None: no head labels)
    part_regions: dict | None = None  # {region: (N, 2) pixels} of the person's part labels (fitting.part_keypoints)


def read_inputs(seg: str, labels: str = "cihp", image: str | None = None, instances: str | None = None,
                person: int | None = None, keypoints: str | None = None, camera: str | None = None,
                body_init: str | None = None, garments: str = "auto") -> FitInputs:
    """Read and validate every input of a fit; raises ValueError / FileNotFoundError."""
    from fitting.camera import load_camera
    from fitting.inputs import (Keypoints, garments_present, load_body_init, load_instances, load_keypoints,
                                load_label_ids, load_photo, select_person)
    from fitting.labels import HEAD_IDS, to_dig_labels
    from fitting.part_keypoints import faces_away, keypoints_from_parts, part_regions

    ids, fmt = load_label_ids(seg, labels)
    lab = to_dig_labels(ids, labels, source=seg)
    size = (lab.shape[1], lab.shape[0])
    inst = load_instances(instances, size) if instances else None
    split = "instances"
    if inst is None:
        inst, split = split_label_map(ids, lab, labels, keypoints), "automatic"
        if inst.max() <= 1 and person in (None, 1):
            inst = None  # one person: the label map as it is
        elif person is not None and not 1 <= person <= inst.max():
            raise ValueError(f"{seg}: --person {person}: the label map splits into {int(inst.max())} people "
                             f"(1 the largest)")
    chosen_person = None
    if inst is not None:
        present = np.unique(inst[inst > 0])
        pid = person if person is not None else (1 if split == "automatic" else None)
        lab = select_person(lab, inst, pid, seg)
        if pid is None:
            ids_, counts = np.unique(inst[inst > 0], return_counts=True)
            pid = int(ids_[np.argmax(counts)])
        chosen_person = {"id": int(pid), "of": len(present), "split": split}
    else:
        lab = select_person(lab, None, None, seg)
    parts = keypoints_from_parts(np.where(lab > 0, ids, 0), lab, labels)
    away = faces_away(np.where(lab > 0, ids, 0), lab, labels)
    if away and parts is not None and "nose" in parts.joints:  # the "face" seen from behind is an ear
        keep = [k for k, j in enumerate(parts.joints) if j != "nose"]
        parts = Keypoints(parts.xy[keep], parts.confidence[keep], tuple(parts.joints[k] for k in keep)) if keep else None
    # hair and face (HEAD_IDS[1:]; a hat's height varies)
    head = np.isin(ids, HEAD_IDS[labels][1:]) & (lab > 0) if HEAD_IDS[labels] else None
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
    regions = part_regions(np.where(lab > 0, ids, 0), lab, labels)
    if away:  # seen from behind, the "face" is an ear or the neck's edge: not where the face is
        regions.pop("head", None)
    return FitInputs(lab, photo, kp, cam, init, chosen, seg, fmt, chosen_person, parts, away, head, regions or None)


def split_label_map(ids: np.ndarray, labels: np.ndarray, convention: str, keypoints: str | None = None) -> np.ndarray:
    """(H, W) instance map of a label map without one (:func:`fitting.people.split_people`): people
    seeded by the keypoint file's people when it has several, else by their heads; 1 the largest."""
    from fitting.inputs import body25_people, read_openpose
    from fitting.people import split_people

    kp_people = body25_people(read_openpose(keypoints)) if keypoints else None
    return split_people(ids, labels, convention, kp_people if kp_people and len(kp_people) > 1 else None)


def build_fitter(inputs: FitInputs, config=None, body_spec: str = "anny", device: str = "auto",
                 weights: str | None = None, skinning: str = "learned", progress=None):
    """The :class:`fitting.fit.Fitter` of one input, not run yet: models loaded (a missing
    weight file fails here), the window around the person (:func:`fitting.crop.person_crop`)
    resampled to ``config.resolution``. Returns ``(fitter, render camera, input camera, crop)``."""
    import torch

    from dig_models.body import load_body_model
    from dig_models.garment_model import load_garment_model
    from fitting.crop import person_crop, resample_window
    from fitting.fit import FitConfig, Fitter, default_camera
    from fitting.inputs import Keypoints
    from fitting.part_keypoints import keypoints_facing_away

    config = config or FitConfig()
    if inputs.keypoints is None and not config.limb_flips_from_parts:
        config = replace(config, limb_flip_at=0.0)  # no keypoint file: the flips are noise (FitConfig)
    h, w = inputs.labels.shape
    garment_models = {g: load_garment_model(g, weights, skinning=(skinning == "learned")) for g in inputs.garments}
    body = load_body_model(body_spec)
    pose_prior = shape_prior = None
    if body.name == "anny":
        from dig_models.pose_prior import load_pose_prior, prior_file
        from dig_models.shape_prior import ShapePrior

        pose_prior, shape_prior = load_pose_prior(path=prior_file(config.pose_prior)), ShapePrior()
    full_cam = inputs.camera or default_camera(w, h)
    crop = person_crop(inputs.labels, config.crop_margin)
    masks, known = resample_window(crop.labels(inputs.labels), config.resolution)
    sh, sw = known.shape
    cam = crop.camera(full_cam).resized(sw, sh)
    target = torch.from_numpy(masks)
    kp = None
    k = inputs.keypoints if inputs.keypoints is not None else (inputs.part_keypoints if config.part_keypoints else None)
    if k is not None:
        kp = Keypoints(crop.to_crop_pixels(k.xy, sw, sh), k.confidence, k.joints)
    if inputs.keypoints is not None:
        away = keypoints_facing_away(inputs.keypoints)
    else:
        away = config.part_keypoints and inputs.parts_face_away
    head = None
    if inputs.head is not None and inputs.head.any():
        head = torch.from_numpy(resample_window(crop.labels(inputs.head.astype(np.uint8)), config.resolution)[0][..., 0]
                                > 0.5)  # label 1 is channel 0 of the masks
    regions = None
    if inputs.part_regions:
        regions = {k: crop.to_crop_pixels(xy, sw, sh) for k, xy in inputs.part_regions.items()}
    fitter = Fitter(body, garment_models, target, cam, config, pose_prior, shape_prior, kp, inputs.body_init,
                    optimise_focal=inputs.camera is None, device=device, progress=progress,
                    known=torch.from_numpy(known), facing_away=away, head=head, part_regions=regions,
                    beyond_known=config.crop_margin >= 0 and config.outside_past_crop)
    return fitter, cam, full_cam, crop


class FitProgress:
    """The fit's progress callback (``Fitter(progress=...)``): on a terminal a tqdm bar; on
    anything else (a file, a pipe, a batch log) one line per stage as it ends, e.g.
    ``fit: global 30 iterations, loss 0.998, 4.3 s`` (iterations, the last total loss, seconds
    since the previous line). A stage's run ends at its last iteration, or when another stage
    (or the same stage from its start: ``pose_space='best'``'s second branch) begins."""

    def __init__(self, total: int, enabled: bool = True, stream=None, desc: str = "fit"):
        import sys

        from tqdm import tqdm

        self.stream = sys.stderr if stream is None else stream
        self.desc = desc
        tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.bar = tqdm(total=total, desc=desc, unit="it", leave=False, file=self.stream) if enabled and tty else None
        self.lines = enabled and not tty
        self._run = None  # [stage, iterations, last i, last total loss]
        self._since = time.perf_counter()

    def __call__(self, stage: str, i: int, n: int, terms: dict) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(f"{stage} loss {terms['total']:.3f}")
            self.bar.update(1)
        if not self.lines:
            return
        if self._run is not None and (self._run[0] != stage or i != self._run[2] + 1):
            self._line()
        if self._run is None:
            self._run = [stage, 0, i, 0.0]
        self._run[1:] = [self._run[1] + 1, i, float(terms["total"])]
        if i == n - 1:
            self._line()

    def _line(self) -> None:
        stage, iters, _, loss = self._run
        now = time.perf_counter()
        print(f"{self.desc}: {stage} {iters} iteration{'s' if iters != 1 else ''}, loss {loss:.3f}, "
              f"{now - self._since:.1f} s", file=self.stream, flush=True)
        self._run, self._since = None, now

    def close(self) -> None:
        """The bar closed, or the line of a stage cut short written."""
        if self.bar is not None:
            self.bar.close()
        if self._run is not None:
            self._line()


def run_fit(inputs: FitInputs, out: str, config=None, body_spec: str = "anny", device: str = "auto",
            weights: str | None = None, skinning: str = "learned", show_progress: bool = True,
            place_only: bool = False):
    """Fit and write the outputs; returns the :class:`fitting.fit.FitResult`. ``place_only``: the
    body placed with no image optimisation (:meth:`fitting.fit.Fitter.place`), the baseline."""
    from fitting.camera import Camera
    from fitting.fit import FitConfig
    from fitting.report import write_outputs

    config = config or FitConfig()
    t0 = time.perf_counter()
    h, w = inputs.labels.shape
    reporter = None  # made once the models loaded: a missing weight file's error stays one line

    def progress(stage, i, n, terms):
        reporter(stage, i, n, terms)

    fitter, cam, full_cam, crop = build_fitter(inputs, config, body_spec, device, weights, skinning, progress)
    # pose_space='best' runs the body stage twice
    reporter = FitProgress(fitter.total_iterations(), enabled=show_progress)
    try:
        result = fitter.place() if place_only else fitter.run()
    finally:
        reporter.close()
    # report the camera of the full photo (the focal factor fitted, the principal point of the input)
    s = result.camera.fx / cam.fx
    result.camera = Camera(full_cam.fx * s, full_cam.fy * s, full_cam.cx, full_cam.cy, w, h)
    result.seconds["total_s"] = time.perf_counter() - t0
    kp_error = keypoint_error(fitter, result, inputs.keypoints) if inputs.keypoints is not None else None
    write_outputs(out, result, body_spec, fitter.body.faces, extra_params={"labels_input": inputs.source,
                                                                     "joint_names": list(fitter.body.joint_names)},
                  extra_report={"render_resolution": [cam.width, cam.height], "crop": crop.to_dict(),
                                "garments_fitted": inputs.garments, "labels_format": inputs.labels_format,
                                "person": inputs.person, "keypoint_error_px": kp_error,
                                "keypoints_from": "file" if inputs.keypoints is not None else
                                ("part labels" if config.part_keypoints and inputs.part_keypoints is not None else None),
                                "facing_away": bool(fitter.facing_away),
                                "part_regions": {k: int(len(xy)) for k, xy in (inputs.part_regions or {}).items()}
                                if config.w_parts > 0 else {},
                                "fit": "placed" if place_only else "fitted", "skinning": skinning,
                                "config": {k: v for k, v in vars(fitter.config).items()}},
                  photo=inputs.photo, image_size=(w, h), crop=crop)
    return result


def keypoint_error(fitter, result, keypoints) -> float | None:
    """Mean distance in photo pixels between the confident (> 0.1) keypoints and the fitted body's
    points they detect, projected through the fitted full-photo camera; None without any."""
    import torch

    names = [j for j in keypoints.joints if fitter.body.has_point(j)]
    keep = [k for k, j in enumerate(keypoints.joints) if fitter.body.has_point(j) and keypoints.confidence[k] > 0.1]
    if not keep:
        return None
    b = result.body
    with torch.no_grad():
        out = fitter.body(b.betas, b.pose, b.transl)
        uv = result.camera.project(fitter.body.points(out, names)[0]).numpy()
    idx = [names.index(keypoints.joints[k]) for k in keep]
    return float(np.linalg.norm(uv[idx] - keypoints.xy[keep], axis=-1).mean())


@dataclass(frozen=True)
class FitFlags:
    """The fit flags of `dig fit`, `dig batch` and `dig eval real` (:func:`add_fit_config_flags`)
    as values; None: FitConfig's default. ``overrides``: the ``--set FIELD=VALUE`` strings, last."""

    iters: int | None = None
    resolution: int = 256
    seed: int = 0
    collision_margin: float | None = None
    latent_search: bool = True
    pose_space: str | None = None
    pose_choice: str | None = None
    deterministic: bool = False
    overrides: tuple[str, ...] = ()

    @classmethod
    def from_args(cls, args) -> "FitFlags":
        """The flags :func:`add_fit_config_flags` declared, from parsed arguments."""
        return cls(args.iters, args.resolution, args.seed, args.collision_margin, not args.no_latent_search,
                   args.pose_space, args.pose_choice, args.deterministic, tuple(args.set))

    def config(self):
        """The validated FitConfig (raises ValueError naming the flag)."""
        return fit_config(self.iters, self.resolution, self.seed, self.collision_margin, self.latent_search,
                          self.pose_space, self.deterministic, self.pose_choice, self.overrides)


def fit_config(iters: int | None = None, resolution: int = 256, seed: int = 0,
               collision_margin: float | None = None, latent_search: bool = True, pose_space: str | None = None,
               deterministic: bool = False, pose_choice: str | None = None, overrides: list[str] | tuple = ()):
    """The FitConfig of the `dig fit` / `dig batch` / `dig eval real` flags (None: FitConfig's
    default), ``overrides`` the ``--set FIELD=VALUE`` strings last; validated."""
    from fitting.fit import FitConfig, config_overrides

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
    if pose_choice is not None:
        if pose_choice not in ("body", "end"):
            raise ValueError(f"--pose-choice must be body or end, got {pose_choice!r}")
        cfg = replace(cfg, pose_choice=pose_choice)
    over = config_overrides(list(overrides))
    if over.get("iters", 1) < 1:
        raise ValueError(f"--set iters must be >= 1, got {over['iters']}")
    return replace(cfg, **over)


def add_fit_config_flags(p) -> None:
    """The fit flags (:class:`FitFlags`), declared once for `dig fit`, `dig batch` and `dig eval real`."""
    from dig_models.lazy import RenamedFlag

    p.add_argument("--iters", type=int, help="total iterations per fit (default: FitConfig.iters)")
    p.add_argument("--resolution", type=int, default=256, help="longest side of the rendered masks")
    p.add_argument("--seed", type=int, default=0, help="the render noise's seed")
    p.add_argument("--collision-margin", type=float, default=None,
                   help="push draped garment points out of the body to this clearance, metres; 0: off "
                        "(default: FitConfig.collision_margin, 4 mm)")
    p.add_argument("--no-latent-search", action="store_true",
                   help="start every garment's z at the mean code (the paper) instead of the best of the mean "
                        "code and each garment family's mean code")
    p.add_argument("--pose-space", choices=("best", "angles", "latent"), default=None,
                   help="body joints fitted as angles, in the pose prior's latent space (plus a residual), or "
                        "the body stage both ways keeping the better fit (default: FitConfig.pose_space, best)")
    p.add_argument("--pose-choice", choices=("body", "end"), default=None,
                   help="with --pose-space best: keep the better branch after the body stage, or run both "
                        "branches to the end of the fit (garments included) and keep the better one, ~1.7x the "
                        "time (FitConfig.pose_choice; default: body)")
    p.add_argument("--choose-after", dest="pose_choice", choices=("body", "end"), action=RenamedFlag,
                   default=None)  # the old spelling of --pose-choice
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="any FitConfig field (fitting/fit/config.py), e.g. --set part_keypoints=False; applied last")
    p.add_argument("--deterministic", action="store_true",
                   help="the same inputs and seed give the same fit, bit for bit (CPU: Dr.Jit on one thread, "
                        "~15%% slower); without it two runs differ by drjit's summation order")


def _cmd_fit(args) -> int:
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise ValueError(f"{out}: output folder is not empty (use --overwrite to replace its files)")
    inputs = read_inputs(args.seg, args.labels, args.image, args.instances, args.person, args.keypoints, args.camera,
                         args.body_init, args.garments)
    cfg = FitFlags.from_args(args).config()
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
    p.add_argument("--person", type=int,
                   help="person id in the instance map; without --instances, the K-th largest person of the "
                        "label map's automatic split (fitting/people.py) (default: the largest)")
    p.add_argument("--keypoints", help="OpenPose JSON (BODY_25, or COCO 18)")
    p.add_argument("--camera", help='CAMERA.json {"fx","fy","cx","cy","width","height"}; default: f = 1.2 × longer side, focal fitted')
    p.add_argument("--body-init", help="JSON with betas / pose / transl to start from")
    p.add_argument("--garments", default="auto", help="auto, upper, lower or upper,lower")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="Mitsuba device")
    p.add_argument("--body", default="anny", help="body model: anny or smpl:PATH")
    p.add_argument("--weights", help="folder with {class}_sdf/_skinning.safetensors (default: shipped)")
    p.add_argument("--skinning", default="learned", choices=("learned", "closest"),
                   help="learned skinning field, or the closest-body-vertex baseline")
    add_fit_config_flags(p)
    p.add_argument("--overwrite", action="store_true", help="allow a non-empty output folder")
    p.set_defaults(func=_cmd_fit)
