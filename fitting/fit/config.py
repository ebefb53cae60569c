"""The fit's settings: :class:`FitConfig`, the union of small groups of fields.

Each group is a frozen dataclass of its own (:class:`Schedule`, :class:`Render`,
:class:`Inputs`, :class:`LossWeights`, :class:`GarmentStage`, :class:`PoseSpace`,
:class:`Runtime`, :class:`Ablations`); FitConfig inherits them all, so every field is read
flat (``config.iters``) and set flat (``FitConfig(iters=60)``, ``--set iters=60``). The figures
behind the defaults are in docs/results.md ("Measurements behind FitConfig's defaults").
"""
from __future__ import annotations

import ast
import math
from dataclasses import dataclass, fields

STAGES = ("global", "body", "garments")
# the loss terms that measure the image (the rest are priors and penalties): what the pose
# branches compare, and what loss.png draws solid
DATA_TERMS = ("silhouette", "iou", "keypoints", "parts")


@dataclass(frozen=True)
class Schedule:
    """Stages, iterations and Adam step sizes.

    Args:
        iters: total Adam iterations, split over the stages by ``stage_fractions``. (Default: 150)
        stage_fractions: share of ``global``, ``body``, ``garments``. (Default: (0.2, 0.35, 0.45))
        lr_transl / lr_pose / lr_betas / lr_latent / lr_focal: step sizes of t, θ, β, z and the
            log focal factor. (Default: 0.02 / 0.03 / 0.05 / 0.01 / 0.01)
        garment_lr_final: the garment stage's step sizes follow a half cosine from their value
            to this fraction of it (:func:`fitting.fit.objective.cosine_factor`); 1: constant.
            The last iterate of constant steps sits wherever the render noise left it. (Default: 0.1)
        reextract_every: garment-stage iterations between marching-cubes re-extractions. (Default: 10)
        fine_iters: the garment stage's last iterations rendered at full resolution. (Default: 10)
    """

    iters: int = 150
    stage_fractions: tuple[float, float, float] = (0.2, 0.35, 0.45)
    lr_transl: float = 0.02
    lr_pose: float = 0.03
    lr_betas: float = 0.05
    lr_latent: float = 0.01
    lr_focal: float = 0.01
    garment_lr_final: float = 0.1
    reextract_every: int = 10
    fine_iters: int = 10


@dataclass(frozen=True)
class Render:
    """The differentiable mask renders (:class:`fitting.render.MaskRenderer`).

    Args:
        resolution: the most pixels of the rendered masks' longest side: a larger window is
            area-averaged down to it, a smaller one enlarged by the largest whole factor that
            fits (:func:`fitting.crop.resample_window`). The ``global`` and ``body`` stages render
            at half of it. (Default: 256)
        spp: samples per pixel of the primal render. (Default: 4)
        grad_spp: samples per pixel of the gradient pass (the silhouette samples), 0: as the
            primal render; the backward pass costs per silhouette sample. (Default: 1)
        garment_spp: samples per pixel in the garment stage. (Default: 2)
        garment_resolution: longest side of the garment stage's renders (its last
            ``fine_iters`` at ``resolution``). (Default: 192)
        render_body_faces: > 0: while fitting, the body is rendered as a decimated mesh riding on
            it with at most this many triangles (:mod:`dig_models.geometry.surface_proxy`), since
            the renderer rebuilds its BVH per render at a cost per triangle (8000: render time
            12–13 → 7–7.5 s per fit, docs/results.md); 0: the body's own mesh. The final masks and
            every output use the full body. (Default: 8000)
    """

    resolution: int = 256
    spp: int = 4
    grad_spp: int = 1
    garment_spp: int = 2
    garment_resolution: int = 192
    render_body_faces: int = 8000


@dataclass(frozen=True)
class Inputs:
    """How a label map becomes the fit's target.

    Args:
        crop_margin: the fit renders a window around the person widened by this share of the
            person's box on every side (:mod:`fitting.crop`), so the person gets the render's
            pixels however much of the photo they fill; < 0: the whole photo. (Default: 0.1)
        part_keypoints: without a keypoint file, place the nose, hands and feet from the
            parser's face, arm and shoe regions (:mod:`fitting.part_keypoints`). (Default: True)
    """

    crop_margin: float = 0.1
    part_keypoints: bool = True


@dataclass(frozen=True)
class LossWeights:
    """The weights of the loss terms (:mod:`fitting.fit.objective`).

    Args:
        w_silhouette: the whole-person soft IoU. (Default: 1.0)
        w_keypoints: the 2D keypoint term (pixels² / image diagonal², robust). (Default: 1.0)
        keypoint_sigma: scale of the keypoint term's Geman-McClure robustifier, as a fraction
            of the image diagonal: a keypoint much farther than this from its joint pulls on it
            little (wrong detections). (Default: 0.02)
        keypoint_sigma_start: > 0: the robustifier's scale starts at this fraction and shrinks
            geometrically to ``keypoint_sigma`` over the ``global`` and ``body`` stages, so a
            far keypoint first pulls like a quadratic (a limb on the wrong side is freed);
            0: off. (Default: 0.1)
        w_parts: in the ``body`` stage, the part term: each pixel of the parser's face,
            arm, leg and shoe regions near the image of that body part
            (:func:`fitting.fit.objective.part_term`, robust at ``part_sigma``); 0: off.
            (Default: 1.0)
        part_sigma: > 0: the part term's robust scale (fraction of the image diagonal), fixed;
            0: the keypoint term's, which starts wide (``keypoint_sigma_start``). Fixed at the
            keypoint term's final scale, a region pulls only the part that is already near it:
            a neighbour's arm given to the wrong person by the split, or a face seen from the
            side, does not drag a limb across the body. (Default: 0.02)
        parts_in_garments: the part term in the ``garments`` stage too; there the per-class
            IoU places the body against the garments' edges as well. (Default: False)
        w_outside: the mean distance (fraction of the diagonal) of the body's projected
            vertices to the target person's pixels (:func:`fitting.fit.objective.outside_term`),
            in the ``global`` and ``body`` stages:
            the soft IoU does not say which way a limb lying off the silhouette should move
            (an arm held out over the background or over a neighbour); 0: off. On
            ``../shared/real_dev`` it raised the body IoU per person by 0.048 ± 0.025
            (docs/results.md). (Default: 5.0)
        outside_in_garments: the outside term in the ``garments`` stage too. (Default: False)
        outside_past_crop: a body point projecting past the crop's top, left or right border
            onto the photo's background costs its distance back to the border too
            (``Fitter(beyond_known=True)``): the window shows only the person's surroundings,
            and an arm reaching out of it would be scored over the background. Not past the
            bottom, where legs may be hidden by a table or the row in front. Off by default: on
            real_dev it moved the person IoU by +0.009 ± 0.011 and eval-synthetic's NC by
            −0.99 ± 0.63 points (docs/results.md). (Default: False)
        w_pose_prior: the pose prior's energy E(θ) (``pose_space='angles'``). (Default: 0.02)
        w_shape_prior: the shape prior's energy E(β). (Default: 0.01)
        w_latent: ‖z − z̄‖² of each garment code, z̄ the code the latent search chose. (Default: 0.05)
        w_facing: without an initial pose, the ``global`` stage's weight of sin²(yaw) of the
            pelvis: the trunk's keypoints hardly fix the turn about the vertical (a turn
            shortens the shoulders as a smaller β does); 0: off. (Default: 3.0)
        body_free_under_garments: before the garments are fitted, the person-silhouette term
            ignores the pixels the target labels as garment: the body matches the visible skin
            and is neither pulled to fill loose clothes nor to shrink under them. (Default: True)
    """

    w_silhouette: float = 1.0
    w_keypoints: float = 1.0
    keypoint_sigma: float = 0.02
    keypoint_sigma_start: float = 0.1
    w_parts: float = 1.0
    part_sigma: float = 0.02
    parts_in_garments: bool = False
    w_outside: float = 5.0
    outside_in_garments: bool = False
    outside_past_crop: bool = False
    w_pose_prior: float = 0.02
    w_shape_prior: float = 0.01
    w_latent: float = 0.05
    w_facing: float = 3.0
    body_free_under_garments: bool = True


@dataclass(frozen=True)
class GarmentStage:
    """Garment surfaces: extraction, draping, collision and the latent search.

    Args:
        mc_resolution: marching-cubes grid of the meshes written out. (Default: 129)
        fit_mc_resolution: grid of the re-extractions while fitting (never finer than
            ``mc_resolution``); 0: ``mc_resolution``. (Default: 97)
        max_garment_faces: re-extracted meshes are decimated to this many faces. (Default: 6000)
        top_k: body vertices each garment point's skinning keeps (:mod:`dig_models.skinning`). (Default: 32)
        surface_tracking: between re-extractions the vertices follow z to first order,
            x − n (f(x, z) − f(x, z_e)) (one SDF pass per iteration); False: they stay where
            marching cubes put them and the loss moves only at re-extractions. (Default: True)
        collision_margin: garment points inside the fitted body or nearer than this (m) are
            pushed out (:mod:`dig_models.collision`), in every garment iteration and in the
            meshes written out; 0: off (M_G alone, as in the paper). (Default: 0.004)
        collision_union: the meshes written out get the union-volume push
            (:meth:`BodyCollider.push_union`, the IR metric's inside test). (Default: True)
        latent_search: before the garment stage each z starts from the best of a few candidate
            codes (:mod:`fitting.fit.latent_search`), one render each: the soft IoU has local
            minima in z (trousers stopping at 3/4 length); False: the mean code (the paper).
            (Default: True)
        latent_candidates_per_family: the search also tries this many k-means centres of each
            garment family's training codes; 1: the family means only. (Default: 3)
        latent_search_mc_resolution: marching-cubes grid of the candidates (they are only
            ranked); 0: the fit's grid. (Default: 65)
    """

    mc_resolution: int = 129
    fit_mc_resolution: int = 97
    max_garment_faces: int = 6000
    top_k: int = 32
    surface_tracking: bool = True
    collision_margin: float = 0.004
    collision_union: bool = True
    latent_search: bool = True
    latent_candidates_per_family: int = 3
    latent_search_mc_resolution: int = 65


@dataclass(frozen=True)
class PoseSpace:
    """The body's pose: prior, parametrisation, and the moves of the limbs.

    Args:
        pose_prior: the Anny body's pose prior: a shipped name
            (``dig_models/weights/pose_prior/<name>.safetensors``) or a ``.safetensors`` path from
            ``dig train pose-prior --out``. (Default: ``'cmu_mb'``)
        pose_space: how the ``body`` and ``garments`` stages parametrise the joints (the root is
            always its own axis-angle). ``angles``: θ with ``w_pose_prior`` · E(θ). ``latent``:
            θ = decode(z) ∘ δ (:meth:`PosePrior.compose`), z from μ_enc of the starting pose,
            δ = 0 for the first ``latent_pose_fraction`` of the ``body`` stage; prior
            ``w_pose_latent`` ‖z‖² + ``w_pose_residual`` Σ‖R(δ_j) − I‖². ``best``: the ``body``
            stage runs in both from the same start and the branch with the lower data terms
            goes on (:mod:`fitting.fit.pose_branches`; see ``pose_choice``): the two spaces fail on
            different images. With ``--body-init`` ``best`` is ``angles``; without a prior,
            ``angles``. (Default: best)
        pose_choice: when ``best`` chooses: ``body`` (after the body stage, on the silhouette
            and keypoints), ``end`` (each branch runs the whole garment stage: two complete fits,
            ~1.7× the time), or ``garments:N`` (after N garment iterations of each branch). (Default: body)
        latent_pose_fraction: share of the ``body`` stage in which δ stays 0. (Default: 0.5)
        w_pose_latent / w_pose_residual: weights of ‖z‖² and of the residual's cost. (Default: 0.006 / 0.02)
        lr_pose_latent: Adam step size of z. (Default: 0.05)
        global_keypoints: what the ``global`` stage fits: ``torso`` (neck, shoulders, hips, as
            SMPLify's first stage), ``all``, or ``auto``: ``torso`` without an initial pose,
            ``all`` with one. (Default: auto)
        lift_limbs: with keypoints and no initial pose, the ``body`` stage starts with each limb
            bone turned onto its child's keypoint ray (:mod:`fitting.limbs`). (Default: True)
        limb_flip_at: at this fraction of the ``body`` stage each limb's depth-mirrored
            alternatives are scored by the stage's loss and the best kept (the silhouette and
            keypoints barely tell mirrored limbs apart); 0: off. (Default: 0.3)
        limb_flips_from_parts: the flips also without a keypoint file, when the only keypoints
            are those placed from the parser's part labels. Off: from a label map alone the
            loss cannot tell the alternatives apart either, and the flips it picked cost
            real_dev 0.007 ± 0.002 of person IoU and 0.029 ± 0.012 of body IoU
            (docs/results.md). (Default: False)
    """

    pose_prior: str = "cmu_mb"
    pose_space: str = "best"
    pose_choice: str = "body"
    latent_pose_fraction: float = 0.5
    w_pose_latent: float = 0.006
    w_pose_residual: float = 0.02
    lr_pose_latent: float = 0.05
    global_keypoints: str = "auto"
    lift_limbs: bool = True
    limb_flip_at: float = 0.3
    limb_flips_from_parts: bool = False


@dataclass(frozen=True)
class Runtime:
    """Seeds and threads: how the fit runs on the machine, not what it computes.

    Args:
        seed: the render noise's seed. (Default: 0)
        torch_threads: torch threads while fitting, 0: unchanged; the loop's tensors are small
            and OpenMP threads beside Dr.Jit's pool slow it down. (Default: 1)
        extraction_threads: torch threads for re-extractions (large batched MLP passes), 0: the
            process's thread count. (Default: 1)
        flush_denormals: torch flushes denormal floats to zero while fitting
            (:mod:`dig_models.denormals`): the skinning softmax is full of them. (Default: True)
        deterministic: Dr.Jit's CPU pool runs on one thread while fitting, so the same inputs and
            seed give the same fit bit for bit (its scatter-adds otherwise sum in any order);
            ~15 % slower; no effect on CUDA. (Default: False)
    """

    seed: int = 0
    torch_threads: int = 1
    extraction_threads: int = 1
    flush_denormals: bool = True
    deterministic: bool = False


@dataclass(frozen=True)
class Ablations:
    """Switches the evaluation commands use to compare variants of the method; the defaults are the method.

    Args:
        optimise_body: False: the body stays at its start and only the garments are fitted
            (``dig eval synthetic``'s ground-truth-body variant). (Default: True)
        garment_loss: ``iou``, the rendered soft IoU (the paper's method), or ``smplicit``, the
            SMPLicit fitting procedure (:mod:`fitting.smplicit_fit`, no rendering; needs
            ``optimise_body`` False), the paper's image-fitting baseline. (Default: iou)
        body_lr_final: the ``body`` stage's step-size decay (as ``garment_lr_final``); 1: constant. (Default: 1.0)
        two_sided_garments: the optimisation renders garments two-sided too (the final render
            always does). (Default: False)
        lazy_sdf: without ``surface_tracking``, evaluate the SDF only in the backward pass, at
            vertices with a gradient (:func:`fitting.fit.garment_surface.lazy_surface`). (Default: True)
        w_interpenetration: weight of a garment–body interpenetration penalty
            (:func:`fitting.fit.objective.interpenetration`); 0: off, the collision step does
            this job. (Default: 0.0)
        interpenetration_margin: the penalty's clearance (m). (Default: 0.005)
        interpenetration_body_grad: the penalty also moves the body. (Default: True)
        latent_search_skinning: draping of the search's candidates, ``closest`` body vertex or
            ``learned``. (Default: closest)
        latent_prior_centre: centre of ‖z − z̄‖²: ``start`` (the searched code) or ``mean``. (Default: start)
    """

    optimise_body: bool = True
    garment_loss: str = "iou"
    body_lr_final: float = 1.0
    two_sided_garments: bool = False
    lazy_sdf: bool = True
    w_interpenetration: float = 0.0
    interpenetration_margin: float = 0.005
    interpenetration_body_grad: bool = True
    latent_search_skinning: str = "closest"
    latent_prior_centre: str = "start"


@dataclass(frozen=True)
class FitConfig(Ablations, Runtime, PoseSpace, GarmentStage, LossWeights, Inputs, Render, Schedule):
    """Every setting of :class:`fitting.fit.Fitter`: the fields of :class:`Schedule`,
    :class:`Render`, :class:`Inputs`, :class:`LossWeights`, :class:`GarmentStage`,
    :class:`PoseSpace`, :class:`Runtime` and :class:`Ablations`, validated on construction."""

    def __post_init__(self):
        choices = {"global_keypoints": ("auto", "torso", "all"), "garment_loss": ("iou", "smplicit"),
                   "latent_prior_centre": ("start", "mean"), "pose_space": ("angles", "latent", "best"),
                   "latent_search_skinning": ("closest", "learned")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be {' or '.join(repr(a) for a in allowed)}, got {getattr(self, name)!r}")
        if self.garment_loss == "smplicit" and self.optimise_body:
            raise ValueError("garment_loss='smplicit' fits the garments on a fixed body: set optimise_body=False")
        choice_iterations(self.pose_choice, 0)  # refuses a bad spelling
        if not 0.0 <= self.latent_pose_fraction <= 1.0:
            raise ValueError(f"latent_pose_fraction must lie in [0, 1], got {self.latent_pose_fraction}")
        if self.iters < 1:
            raise ValueError(f"iters must be >= 1, got {self.iters}")
        if not (math.isfinite(self.w_outside) and self.w_outside >= 0):
            raise ValueError(f"w_outside must be a finite number >= 0 (0: off), got {self.w_outside}")
        if self.render_body_faces < 0:
            raise ValueError(f"render_body_faces must be >= 0 (0: the body's own mesh), got {self.render_body_faces}")

    def stage_iters(self, with_garments: bool = True) -> list[int]:
        """Iterations of each stage; without garments the last stage's share goes to ``body``."""
        fr = list(self.stage_fractions)
        if not self.optimise_body:
            fr = [0.0, 0.0, 1.0]
        elif not with_garments:
            fr = [fr[0], fr[1] + fr[2], 0.0]
        n = [int(round(self.iters * f)) for f in fr]
        last = 2 if with_garments else 1
        n[last] = max(0, self.iters - sum(n[:last]))
        return n


SEED_STRIDE = 100003  # a prime above any iteration count: the fit seeds' render seeds never meet
SEARCH_ITERATION = 7919  # the latent search renders as iterations 7919 + k, clear of the loop's


def render_seed(seed: int, iteration: int) -> int:
    """The render noise's seed of ``iteration`` of the fit seeded ``seed``."""
    return seed * SEED_STRIDE + iteration


def choice_iterations(pose_choice: str, garment_iters: int) -> int:
    """Garment iterations each branch of ``pose_space='best'`` runs before the choice, for
    ``pose_choice`` ``body`` (0), ``end`` (all ``garment_iters``) or ``garments:N`` (N, at most all)."""
    if pose_choice == "body":
        return 0
    if pose_choice == "end":
        return garment_iters
    kind, _, n = str(pose_choice).partition(":")
    if kind != "garments" or not n.isdigit():
        raise ValueError(f"pose_choice must be 'body', 'end' or 'garments:N', got {pose_choice!r}")
    return min(int(n), garment_iters)


def config_overrides(items: list[str]) -> dict:
    """``FIELD=VALUE`` strings (``--set``) as :class:`FitConfig` keyword arguments; values are
    Python literals, else strings, and must have the field's type."""
    defaults = {f.name: f.default for f in fields(FitConfig)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in defaults:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(defaults))}")
        try:
            v = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            v = value
        default = defaults[key]
        if isinstance(default, float) and type(v) is int:
            v = float(v)
        if type(v) is not type(default):  # caught here, not deep inside the first fit
            raise ValueError(f"--set {item!r}: {key} takes a {type(default).__name__} (default {default!r})")
        out[key] = v
    return out
