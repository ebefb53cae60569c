"""Fitting body and garments to a segmentation (paper Eq. 15), with Mitsuba masks.

    L(β, θ, z) = Σ_c w_c L_IoU(render_c(M_G(MC(f(·, z)), β, θ), M_B(β, θ)), S_c)
               + w_sil L_IoU(person silhouette) + w_kp L_kp + w_pose E_pose(θ) + w_shape E_shape(β)

minimised with Adam over β, θ (global orientation included), the body translation t,
a focal-length factor s (only without a camera file), and one latent z per garment.

Stages (measured on the shipped example, see benchmarks/fit.py):

| stage | optimises | why |
|---|---|---|
| ``global`` | t, θ_0, s | place the person before articulating: the silhouette IoU is flat otherwise; without ``--body-init`` the keypoint term uses the trunk's keypoints only (``global_keypoints``) |
| ``body`` | + θ, β | articulate and shape the body against the person silhouette and body mask; without ``--body-init`` the limbs first jump onto their keypoints (``lift_limbs``), and at 30 % of the stage each limb's depth-mirrored alternatives are tried (``limb_flip_at``; :mod:`fitting.limbs`); with ``pose_space='best'`` the stage runs twice, on θ and on θ = decode(z) ∘ δ (each followed by the first garment iterations with ``best_probe_iters``), and the branch that fits the data better goes on |
| ``garments`` | + z | garments, with body and garments jointly (occlusions are real) |

Keypoints (OpenPose BODY_25): the 14 that have a joint of the rig (neck, shoulders, elbows,
wrists, mid-hip, hips, knees, ankles) are fitted to the joints; nose, eyes, ears, big and small
toes and heels to surface landmarks regressed from the body's vertices (Anny's own
COCO-WholeBody regressor, :meth:`dig_models.body.base.BodyModel.points`): the head's and the
feet's orientation, which joints alone leave free (the head and the feet hold half of Anny's
vertices).

Garments are re-extracted by marching cubes every ``reextract_every`` iterations of the
garment stage; between re-extractions, the vertices carry ∂x/∂z = −n ∂f/∂z
(:func:`dig_models.meshing.differentiable_surface`) and follow z to first order,
x − n (f(x, z) − f(x, z_e)) (``surface_tracking``), and the per-point skinning inputs are
cached (:class:`dig_models.skinning.DrapeInputs`), so an iteration costs one body pass,
one render and its backward, and one SDF pass over the garment vertices. Without the
tracking the mesh would stand still between re-extractions and the loss move in jumps.

Latent search (``latent_search``): the soft IoU has local minima in z (from the mean code a
pair of trousers can stop at 3/4 length: a longer leg pays off only once it reaches the
ankle), so the garment stage starts each z from the best of a few candidate codes
(:func:`candidate_latents`), one render each. Without a search, every garment starts at the
mean code, as in the paper.

Interpenetration: the learned draping alone leaves garments partly inside the body (Δx_θ is
one field per garment class), and the garment is a ~2 cm shell whose inner sheet lies inside
wherever the garment is near the skin. So the garment stage drapes and then applies the
collision step (:mod:`dig_models.collision`, ``collision_margin``): every garment vertex inside
the fitted body or within 4 mm of it is pushed out along the closest body triangle's normal,
differentiably, in every iteration; the meshes written out get the union-volume version
(``collision_union``, :meth:`BodyCollider.push_union`).

Camera: world = camera frame (OpenCV axes). The body model's y-up frame is brought into it
by the global orientation, initialised to a half turn about x (upright, facing the camera).
A focal factor s scales camera-frame x and y of every vertex, exactly equivalent to
scaling fx, fy (occlusion is unaffected: depth does not change).
"""
from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import roma
import torch

from dig_models.body import BodyModel
from dig_models.denormals import flush_denormals
from dig_models.garment_model import GarmentModel
from dig_models.garment_space import denormalize, normalize
from dig_models.meshing import MeshingConfig, differentiable_surface
from dig_models.skinning import DrapeInputs, closest_vertex_inputs, drape
from fitting.camera import Camera
from fitting.inputs import Keypoints
from fitting.labels import DIG_CLASSES
from fitting.render import MaskRenderer, MeshInput, iou_per_class, soft_iou_loss

logger = logging.getLogger(__name__)

STAGES = ("global", "body", "garments")
REUSE_DISTANCE = 0.01  # metres: skinning inputs are reused within this distance (see _skinning_inputs)
LABEL_OF = {"body": 0, "upper": 1, "lower": 2}  # render channels
# keypoints that the global stage (root orientation, translation) fits when global_keypoints='torso'
TORSO_KEYPOINTS = frozenset({"Neck1", "LeftArm", "RightArm", "Hips", "LeftUpLeg", "RightUpLeg"})


@dataclass(frozen=True)
class FitConfig:
    """Args:
        iters: total Adam iterations, split over the stages by ``stage_fractions``. (Default: 150)
        stage_fractions: share of ``global``, ``body``, ``garments``. (Default: (0.2, 0.35, 0.45))
        resolution: the most pixels of the rendered masks' longest side: a larger window is
            area-averaged down to it, a smaller one enlarged by the largest whole factor that
            fits (:func:`fitting.crop.resample_window`). (Default: 256)
        spp: samples per pixel of the differentiable render. (Default: 4)
        grad_spp: samples per pixel of its gradient pass (the silhouette samples; see
            :class:`fitting.render.MaskRenderer`), 0: as the primal render (``spp``, ``garment_spp``).
            The backward pass costs per silhouette sample; 1 instead of 4 (global, body) and 2
            (garments): ``benchmarks/fit.py --repeats 1 --skinning learned`` three times,
            interleaved with session 11's code, 52.6 against 56.2 s median (backward 20.6 → 14.0 s;
            session 12, see the module doc's speed table), and on ``dig eval-synthetic --n 20`` (``--set grad_spp=1`` beside
            session 11's run, its one-sided targets) the mean IoU of ``ours`` went 0.906 → 0.908 (better
            on 15 of 20 items), centred body MVE 52.3 → 50.4 mm, and ``ours_gt_body`` stayed
            (0.913 / CD 4.71 → 0.913 / 4.73 ×1e-4 on the 15 items run). (Default: 1)
        lr_transl / lr_pose / lr_betas / lr_latent / lr_focal: Adam step sizes.
        w_silhouette: weight of the whole-person IoU. (Default: 1.0)
        w_keypoints: weight of the 2D keypoint term (pixels² / image diagonal², robust). (Default: 1.0)
        keypoint_sigma: scale of the keypoint term's Geman-McClure robustifier, as a fraction of the
            image diagonal: a keypoint much farther than this from its joint pulls on it little
            (robust to wrong detections, but also to a limb the fit has put on the wrong side).
            On the first 10 items of ``dig eval-synthetic --variants ours`` (session 10) 0.05, or a
            scale shrinking from 0.2 to 0.02 over the global and body stages, gave mean IoU
            0.892 against 0.894, and neither freed the leg that item 008 crosses over the other
            (knee / ankle 44 / 56 px off either way). (Default: 0.02)
        keypoint_sigma_start: > 0: the robustifier's scale starts at this fraction of the
            diagonal and shrinks geometrically to ``keypoint_sigma`` over the ``global`` and
            ``body`` stages. The term is ρ_σ(d) / keypoint_sigma² with ρ_σ(d) = σ²d² / (d² + σ²),
            so with a wide σ a far keypoint pulls like a quadratic of the final weight instead of
            saturating (session 10 tried a schedule that divided by the current σ², which made
            the term weaker at the start, and measured no gain). On ``dig eval-synthetic --n 20
            --variants ours`` (session 11, beside a run with 0 in the same session) 0.1 frees the
            leg of item 008 (body IoU 0.657 → 0.943); see fitting/eval_synthetic.py for the
            table. 0: off. (Default: 0.1)
        garment_lr_final: the step sizes of the garment stage follow a half cosine from their
            value to this fraction of it at the stage's last iteration; 1: constant. The last
            iterate of constant steps sits wherever the render noise and the coarse-to-fine switch
            left it; on the first 10 items of ``dig eval-synthetic --variants ours`` (session 10)
            0.1 raised the mean body IoU from 0.864 to 0.901 (better on 9 of 10 items) and the
            garment IoU from 0.884 to 0.888; 0.03, 0.1 with lr_latent 0.02 or with w_latent 0.01
            gave 0.891–0.896 mean IoU against 0.894. (Default: 0.1)
        body_lr_final: the same for the ``body`` stage. On the same 10 items 0.1 gave a mean IoU of
            0.895 against 0.894 (and 180 iterations 0.895), so it is off. (Default: 1.0)
        w_interpenetration: weight of the garment–body interpenetration penalty
            (:meth:`Fitter.interpenetration`), 0: off. Measured on the shipped example it
            trades IoU for IR (see the module doc), so it is off by default. (Default: 0.0)
        interpenetration_margin: clearance (m) the shell's outer sheet should keep from the
            body; the shell is ~2 cm thick (2ε), so the inner sheet is outside the body only
            when this exceeds ~0.02. (Default: 0.005)
        interpenetration_body_grad: the penalty also moves the body (it shrinks under its
            clothes), not only the garments. (Default: True)
        body_free_under_garments: in the ``global`` and ``body`` stages, before any garment is
            fitted, the person-silhouette term ignores the pixels the target labels as garment:
            the body matches the visible skin and stays inside the person, and is neither pulled
            to fill loose clothes nor to shrink under them. False: the body alone fills the
            whole clothed silhouette. (Default: True)
        collision_margin: after draping, garment points inside the fitted body or nearer to it
            than this (m) are pushed out to it (:mod:`dig_models.collision`), in every
            iteration of the garment stage and in the meshes written out; 0: off (M_G alone, as
            in the paper). (Default: 0.004)
        collision_union: the meshes written out get the union-volume push instead
            (:meth:`BodyCollider.push_union`: the inside test is the body's winding number, as
            in the IR metric, and points leave through faces not buried in another body part);
            once per fit, as it costs ~0.35 s per garment (``benchmarks/fit.py``: collision
            1.0 → 1.7 s). (Default: True)
        two_sided_garments: the optimisation renders garments two-sided too
            (:class:`fitting.render.MeshInput`: where a draped shell folds, the back of a garment
            shows as the garment instead of a black hole; 0.5–5.4 % of a fitted garment's pixels
            on eval-synthetic items, session 12). The final render (report IoU, masks.png) is
            always two-sided. Off: the back copies cost ~75 ms per render and backward (with them,
            ``benchmarks/fit.py`` interleaved with session 11's code took 64.7 s against its 64.2 s;
            without, 52.6 s against 56.2 s in a later window), and on the 5 eval-synthetic items with the most back faces
            (``--items 1,8,14,17,19 --variants ours_gt_body``) two-sided fits gave the same mean
            IoU (0.870) and CD 7.82 against 7.88 ×1e-4. (Default: False)
        lazy_sdf: evaluate the garment SDF only in the backward pass and only at vertices whose
            gradient is non-zero (:func:`lazy_surface`); False: at every vertex in the forward
            pass (:func:`dig_models.meshing.differentiable_surface`). (Default: True)
        surface_tracking: between re-extractions the vertices follow z to first order,
            x − n (f(x, z) − f(x, z_e)) with z_e the code at the last extraction (one SDF pass over
            the vertices per iteration); False: they stay where marching cubes put them and only
            carry the gradient, so ``reextract_every`` Adam steps are taken on one frozen mesh and
            the loss only changes at re-extractions. (Default: True)
        torch_threads: torch threads while fitting, 0: unchanged. The loop's tensors are small;
            two OpenMP threads beside drjit's pool (and other jobs) on 2 cores made a garment
            iteration 2.8 s instead of 0.7 s. (Default: 1)
        latent_search: before the garment stage, each garment's z starts from the best of the
            mean code and each garment family's mean code (families read from the training
            garments' ids), scored by the soft IoU of one render per candidate with the
            closest-vertex skinning (no MLPs; the shape of the candidate decides, e.g. trouser
            versus shorts length, not the draping details); the garments are chosen one after
            the other, the others at their current code. False: the mean code (the paper).
            (Default: True)
        latent_prior_centre: ``start``: the ‖z − z̄‖² regulariser is centred on the code the
            search chose; ``mean``: on the mean code. (Default: start)
        latent_search_skinning: draping of the search's candidates: ``closest`` (closest body
            vertex, no MLPs) or ``learned`` (w(x) and Δx_θ; on the one item compared, a long
            sleeve, it ranked the candidates the same, for ~1 s more per candidate). (Default: closest)
        extraction_threads: torch threads for re-extractions, 0: the process's thread count.
            Alone, the skinning field's 13,718-way softmax runs 1.3–1.7 s per 10k points on 2
            threads and 2.4 s on 1, but inside a fit (drjit's pool beside it, a loaded machine)
            2 threads made marching cubes + skinning 45 s instead of 20 s. (Default: 1)
        garment_loss: what the garment stage minimises over z: ``iou``, the rendered soft IoU
            (the paper's method); ``smplicit``, the SMPLicit fitting procedure
            (:mod:`fitting.smplicit_fit`: canonical points posed by closest-vertex skinning and
            labelled by the pixel they land on; no rendering), the paper's image-fitting
            baseline. ``smplicit`` needs the body fixed (``optimise_body`` False), as SMPLicit
            fits the garment only. (Default: iou)
        flush_denormals: torch flushes denormal floats (|x| < 1.2e-38) to zero while fitting
            (``torch.set_flush_denormal``, the calling thread, which runs the loop's torch ops on
            ``torch_threads`` = 1; :mod:`dig_models.denormals`). w(x) of 6,000 points took 2.2 s,
            flushed 0.94 s; a whole fit 73.0 → 58.9 s on a loaded machine, 56.6 → 51.2 s on an idle
            one (``benchmarks/fit.py``). (Default: True)
        global_keypoints: the keypoints the ``global`` stage fits: ``torso`` (neck, shoulders,
            hips: the root is placed by the trunk, as in SMPLify's first stage), ``all``: every
            keypoint, so limbs still in the rest pose pull the root (see the module doc);
            ``auto``: ``torso`` without an initial pose (``--body-init``), ``all`` with one, whose
            limbs agree with their keypoints. (Default: auto)
        lift_limbs: with keypoints and no initial pose (``--body-init``), the ``body`` stage starts
            with each limb bone turned onto its child's keypoint ray (:mod:`fitting.limbs`)
            instead of the rest pose's. (Default: True)
        limb_flip_at: at this fraction of the ``body`` stage, each limb's depth-mirrored
            alternatives (upper bone, lower bone, both; :mod:`fitting.limbs`) are scored by
            the stage's loss, one coarse render each (~1 s per fit), and the best is kept; 0: off.
            The silhouette and the keypoints barely tell mirrored limbs apart, so the pose prior
            mostly decides. Session 14, ``dig eval-synthetic --n 20``: with the perturbed
            initialisation no flip was kept (10 fits); without an initial pose, 3 of 20 fits kept
            one, and refitted with flips off those 3 had a centred body MVE of 313 / 155 / 283 mm
            against 285 / 106 / 130 mm with them (IoU 0.820 / 0.888 / 0.892 against 0.808 / 0.886
            / 0.925). (Default: 0.3)
        w_facing: without an initial pose, the ``global`` stage's weight of sin²(yaw) of the
            pelvis, its turn about the camera's vertical away from facing the camera. Why: the
            trunk's six keypoints hardly fix the yaw (a 30° turn shortens the shoulders and
            hips by 13 %, as a smaller β does): without it the fitted pelvis of people facing the
            camera was turned by up to 28° either way (``benchmarks/body_error.py
            out/eval_s15_hinge --variant ours_no_init``), a turn the global stage made (a
            one-off trace of items 004, 007, 009 logged 27–34° after it) and the body stage kept; the
            body stage (silhouette, all keypoints) is free to turn the body. Session 15,
            ``dig eval-synthetic --n 20 --variants ours_no_init``, 0 against 3: people facing
            the camera (as the draped data are), pelvis yaw error 17.3° → 1.7°, centred MVE
            98.2 → 90.1 mm (13 of 20 items better), mean IoU 0.898 → 0.900; people turned by up
            to ±36° (``--max-yaw 45``), yaw error 24.1° → 15.7°, centred MVE 110.2 → 93.2 mm
            (12 of 20 better), mean IoU 0.877 → 0.887. 0: off. (Default: 3)
        pose_prior: the pose prior of the Anny body: a shipped name
            (``dig_models/weights/pose_prior/<name>.safetensors``) or the path of a
            ``.safetensors`` from ``dig train pose-prior --out``. (Default: ``'cmu_mb'``)
        pose_space: how the ``body`` and ``garments`` stages parametrise the body joints
            (the root is always its own axis-angle). ``angles``: θ itself, with
            ``w_pose_prior`` · the prior's energy E(θ). ``latent``: θ = decode(z) ∘ δ
            (:meth:`PosePrior.compose`): z starts at μ_enc(θ) of the pose the body stage starts
            from (lifted limbs or ``--body-init``) and δ at 0, so the pose first jumps onto the
            prior's manifold; for the first ``latent_pose_fraction`` of the ``body`` stage only
            z moves (the pose stays a decoded one), then δ is freed; the prior term is
            ``w_pose_latent`` ‖z‖² + ``w_pose_residual`` Σ‖R(δ_j) − I‖². Limb flips re-split the
            flipped pose into (z, δ) exactly. ``best``: the ``body`` stage runs in both from the
            same start, each followed, with ``best_probe_iters`` > 0, by its latent search and
            that many iterations of the ``garments`` stage; the branch with the lower data terms
            then (silhouette + keypoints, and the per-class soft IoU after a probe; one render,
            :meth:`Fitter.data_score`) goes on, after a probe resuming where it stopped with its
            own Adam moments, skinning cache and collider, so the fit is that space's fit alone
            (bit for bit on one drjit thread; tests: either winner). Cost: one more body stage
            (and ``best_probe_iters`` garment iterations). With an initial pose
            (``--body-init``) ``best`` is ``angles``; without a pose prior, ``angles``. Why: on
            ``dig eval-synthetic --n 20 --variants ours_no_init`` (session 17) each space alone
            gave a centred body MVE of 86.8 (angles) and 88.9 mm (latent), but they fail on
            different items (latent: 152 → 25 mm on one, 39 → 125 on another); keeping per item
            the fit with the lower final loss gave 72.0 mm (``benchmarks/compare_eval.py
            out/eval_s17_angles out/eval_s17_latent``, its last line). ``best`` gave 78.7 and
            81.6 mm in two runs (sessions 17, 18), angles alone 86.8 and 86.3. From the
            perturbed starts (``--variants ours``) the angles branch won on 19 of 20 items
            (session 17), so an initial pose keeps to angles. (Default: best)
        latent_pose_fraction: share of the ``body`` stage in which δ stays 0. (Default: 0.5)
        w_pose_latent / w_pose_residual: weights of ‖z‖² and of the residual's cost.
            (Default: 0.006 / 0.02)
        lr_pose_latent: Adam step size of z. (Default: 0.05)
        best_probe_iters: garment-stage iterations each branch of ``pose_space='best'`` runs
            before the choice; 0: choose on the body stage (the body's silhouette and
            keypoints). Without garments (or with ``garment_loss='smplicit'``) the choice is
            made on the body stage. Session 18, ``dig eval-synthetic --n 20 --variants
            ours_no_init`` (``out/eval_s18_*``): choosing after 10 / 20 / all 68 garment
            iterations gave a centred body MVE of 83.2 / 72.0 / 71.4 mm, but two more runs with
            20 gave 77.5 and 82.4 (mean of three 77.3 mm against 80.2 for two runs with 0; per
            item, 20 better on 11 of 20, a paired difference of −2.9 ± 4.4 mm: within the noise,
            as two runs of one fit differ by 10 mm per item on average). People turned by up to
            ±36° (``--max-yaw 45``), one run each: 75.4 mm with 20, 78.4 with 0. 20 costs 20 %
            (``benchmarks/fit.py``, interleaved: 58.8 s against 48.9 s). The whole garment stage
            (68, ``--choose-after end`` in ``dig fit`` / ``dig batch``: two complete fits, the one
            with the lower data terms kept) gave 71.4 and 71.0 mm in two runs (sessions 18, 19),
            against 78.7, 81.6 and 77.5 with 0: per item averaged over each choice's runs, a
            paired −8.1 ± 6.5 mm (one standard error), better on 10 of 20 items (large gains on
            a few: 146 → 32 mm on one), mean IoU 0.901 → 0.909 (better on 15 of 20); on turned
            people (``--max-yaw 45``, one run) 76.3 against 78.4 mm; for 1.65× the
            time (``benchmarks/fit.py``, session 19, interleaved medians: 63.6 s against 38.5 s;
            over the 60 s target, so not the default). (Default: 0)
        deterministic: run Dr.Jit's CPU pool on one thread while fitting, so that the same
            inputs and seed give the same fit bit for bit on a machine. With several threads
            the render's gradients are summed by atomic scatter-adds in whatever order the
            threads reach them; the optimisation amplifies those last-bit differences to ~10 mm
            of body MVE per item between two runs (session 18). Cost: +15 %
            (``benchmarks/fit.py --skinning learned``, session 19, interleaved: 48.5 s against
            42.3 s; the renders 13.8 against 8.2 s). No effect on CUDA, whose atomics keep their
            order free. ``dig batch`` workers on one core each are deterministic anyway.
            (Default: False)
        crop_margin: the fit renders a window around the person widened by this share of the
            person's box on every side (:mod:`fitting.crop`), so the person gets the render's
            pixels however much of the photo they fill; < 0: the whole photo. (Default: 0.1)
        part_keypoints: without a keypoint file, place the nose, hands and ankles from the
            parser's face, arm and shoe regions (:mod:`fitting.part_keypoints`). (Default: True)
        latent_candidates_per_family: the latent search also tries this many k-means centres of
            each garment family's training codes (:func:`candidate_latents`); 1: the family
            means only. (Default: 3)
        latent_search_mc_resolution: marching-cubes grid of the latent search's candidate
            meshes (they are only ranked; the fit re-extracts the chosen code at
            ``fit_mc_resolution``); 0: the fit's grid. (Default: 65)
    """

    iters: int = 150
    stage_fractions: tuple[float, float, float] = (0.2, 0.35, 0.45)
    resolution: int = 256
    spp: int = 4
    grad_spp: int = 1
    lr_transl: float = 0.02
    lr_pose: float = 0.03
    lr_betas: float = 0.05
    lr_latent: float = 0.01
    lr_focal: float = 0.01
    w_silhouette: float = 1.0
    w_keypoints: float = 1.0
    keypoint_sigma: float = 0.02
    keypoint_sigma_start: float = 0.1
    w_pose_prior: float = 0.02
    w_shape_prior: float = 0.01
    w_latent: float = 0.05
    mc_resolution: int = 129
    reextract_every: int = 10
    top_k: int = 32
    max_garment_faces: int = 6000
    optimise_body: bool = True
    seed: int = 0
    garment_spp: int = 2
    garment_resolution: int = 192
    fine_iters: int = 10
    garment_lr_final: float = 0.1
    body_lr_final: float = 1.0
    fit_mc_resolution: int = 97
    w_interpenetration: float = 0.0
    interpenetration_margin: float = 0.005
    interpenetration_body_grad: bool = True
    collision_union: bool = True
    two_sided_garments: bool = False
    body_free_under_garments: bool = True
    collision_margin: float = 0.004
    lazy_sdf: bool = True
    surface_tracking: bool = True
    torch_threads: int = 1
    extraction_threads: int = 1
    latent_search: bool = True
    latent_prior_centre: str = "start"
    latent_search_skinning: str = "closest"
    flush_denormals: bool = True
    garment_loss: str = "iou"
    global_keypoints: str = "auto"
    limb_flip_at: float = 0.3
    lift_limbs: bool = True
    w_facing: float = 3.0
    pose_prior: str = "cmu_mb"
    pose_space: str = "best"
    latent_pose_fraction: float = 0.5
    w_pose_latent: float = 0.006
    w_pose_residual: float = 0.02
    lr_pose_latent: float = 0.05
    best_probe_iters: int = 0
    deterministic: bool = False
    crop_margin: float = 0.1
    part_keypoints: bool = True
    latent_candidates_per_family: int = 3
    latent_search_mc_resolution: int = 65

    def __post_init__(self):
        if self.global_keypoints not in ("auto", "torso", "all"):
            raise ValueError(f"global_keypoints must be 'auto', 'torso' or 'all', got {self.global_keypoints!r}")
        if self.garment_loss not in ("iou", "smplicit"):
            raise ValueError(f"garment_loss must be 'iou' or 'smplicit', got {self.garment_loss!r}")
        if self.garment_loss == "smplicit" and self.optimise_body:
            raise ValueError("garment_loss='smplicit' fits the garments on a fixed body: set optimise_body=False")
        if self.latent_prior_centre not in ("start", "mean"):
            raise ValueError(f"latent_prior_centre must be 'start' or 'mean', got {self.latent_prior_centre!r}")
        if self.pose_space not in ("angles", "latent", "best"):
            raise ValueError(f"pose_space must be 'angles', 'latent' or 'best', got {self.pose_space!r}")
        if self.best_probe_iters < 0:
            raise ValueError(f"best_probe_iters must be >= 0, got {self.best_probe_iters}")
        if not 0.0 <= self.latent_pose_fraction <= 1.0:
            raise ValueError(f"latent_pose_fraction must lie in [0, 1], got {self.latent_pose_fraction}")
        if self.latent_search_skinning not in ("closest", "learned"):
            raise ValueError(f"latent_search_skinning must be 'closest' or 'learned', got {self.latent_search_skinning!r}")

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


class _LazySurface(torch.autograd.Function):
    """x̃ = x − n (f(x, z) − stopgrad f(x, z)) with f evaluated in the backward pass only,
    and only at the vertices whose incoming gradient is non-zero.

    The value of x̃ is x, so the forward pass needs no SDF evaluation. The mask loss's
    gradient reaches only the vertices of sampled silhouette edges (projective sampling),
    a small fraction of a garment's vertices, so the backward pass evaluates f and ∂f/∂z
    there only; the result is the gradient of :func:`dig_models.meshing.differentiable_surface`.
    """

    @staticmethod
    def forward(ctx, z, x, n, sdf, timing):
        ctx.sdf, ctx.timing = sdf, timing
        ctx.save_for_backward(z, x, n)
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        t = time.perf_counter()
        z, x, n = ctx.saved_tensors
        df = -(grad * n).sum(-1)  # ∂L/∂f at each vertex
        keep = df != 0
        gz = torch.zeros_like(z)
        if bool(keep.any()):
            with torch.enable_grad():
                zz = z.detach().requires_grad_(True)
                f = ctx.sdf(x[keep], zz)
                (gz,) = torch.autograd.grad(f, zz, grad_outputs=df[keep])
        if ctx.timing is not None:
            ctx.timing["sdf"] = ctx.timing.get("sdf", 0.0) + time.perf_counter() - t
            ctx.timing["sdf_points"] = ctx.timing.get("sdf_points", 0) + int(keep.sum())
        ctx.sdf = ctx.timing = None
        return gz, None, None, None, None


def lazy_surface(sdf, x: torch.Tensor, z: torch.Tensor, normals: torch.Tensor,
                 timing: dict | None = None) -> torch.Tensor:
    """(V, 3) vertices equal to ``x`` carrying ∂x/∂z = −n ∂f/∂z, f evaluated lazily (see :class:`_LazySurface`).

    Args:
        sdf: f(x, z); x: (V, 3) surface points (normalised space); z: (D,) latent;
        normals: (V, 3) ∇f at x (normalised here).
        timing: optional dict; the backward pass adds its seconds to ``timing['sdf']`` and
            the number of points it evaluated to ``timing['sdf_points']``.
    """
    return _LazySurface.apply(z, x.detach(), torch.nn.functional.normalize(normals.detach(), dim=-1), sdf, timing)


@dataclass
class BodyParams:
    """Optimised body parameters (batch 1) and the focal factor."""

    betas: torch.Tensor        # (1, nb)
    pose: torch.Tensor         # (1, J, 3) axis-angle, relative to the canonical pose
    transl: torch.Tensor       # (1, 3) camera frame
    log_focal: torch.Tensor    # () log of the focal factor s

    def tensors(self) -> dict[str, torch.Tensor]:
        return {"betas": self.betas, "pose": self.pose, "transl": self.transl, "log_focal": self.log_focal}


@dataclass
class LatentPose:
    """The body joints as θ = decode(z) ∘ δ (``FitConfig.pose_space='latent'``), batch 1."""

    z: torch.Tensor         # (1, latent_dim)
    residual: torch.Tensor  # (1, J-1, 3) axis-angle δ

    def tensors(self) -> list[torch.Tensor]:
        return [self.z, self.residual]


@dataclass
class GarmentState:
    """One garment being fitted: its model, latent, and the current extraction's caches."""

    model: GarmentModel
    z: torch.Tensor                      # (D,) latent, optimised
    z_prior: torch.Tensor | None = None  # (D,) centre of the latent regulariser (default: the mean code)
    vertices: torch.Tensor | None = None  # (V, 3) canonical metres of the last extraction
    faces: torch.Tensor | None = None
    normals_n: torch.Tensor | None = None  # (V, 3) ∇f in normalised space
    f_extracted: torch.Tensor | None = None  # (V,) f(x, z_e) at the extraction (≈ 0: on the surface)
    inputs: DrapeInputs | None = None
    extractions: int = 0
    cache: DrapeInputs | None = None      # skinning inputs of every point evaluated so far
    evaluated_points: int = 0             # points the skinning MLPs ran on


@dataclass
class FitResult:
    """What :func:`fit` returns; tensors detached, camera frame."""

    body: BodyParams
    garments: dict[str, GarmentState]
    body_vertices: torch.Tensor
    garment_vertices: dict[str, torch.Tensor]
    camera: Camera
    masks: torch.Tensor                    # (H, W, 3) final render
    target: torch.Tensor                   # (H, W, 3)
    iou: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    interpenetration: dict[str, float] = field(default_factory=dict)  # IR (%) per garment vs the fitted body
    latent_search: dict[str, dict] = field(default_factory=dict)  # per garment: candidates' losses, the one chosen
    limb_flips: list[str] = field(default_factory=list)  # depth flips kept, "joint:upper|lower|both"
    pose_space: dict = field(default_factory=dict)  # the body stage's parametrisation; 'best': both branches' scores
    stage_iou: dict = field(default_factory=dict)  # per stage: IoU per class (and person) of its last render


def default_camera(width: int, height: int) -> Camera:
    """Without CAMERA.json: square pixels, f = 1.2 × the longer side (≈ 45° across it), centred."""
    f = 1.2 * max(width, height)
    return Camera(f, f, width / 2, height / 2, width, height)


HEAD_HEIGHT = 0.23  # metres, chin to crown with hair: sizes a person whose body the photo cuts or hides


def initial_body(body: BodyModel, target: torch.Tensor, camera: Camera, init: dict | None = None,
                 cut_below: bool = False, facing_away: bool = False, head: torch.Tensor | None = None) -> BodyParams:
    """Upright and facing the camera, placed and sized from the person's bounding box
    (or ``init`` values where given): depth = f · 1.65 m / box height.

    When the person leaves the frame at the bottom (``cut_below``; not at the top), the box
    holds only the top of the body and would put it far too far away, so: with ``head``
    ((H, W) bool, the face and hair), when f · 0.23 m / head height is nearer than 1/1.5 of the
    box's depth, that is the depth; else when f · 0.5 m / box width (a trunk's width with the
    arms down) is that much nearer, that. Either way the head's top goes to the box's top. A
    body hidden inside the photo (behind a table) keeps the box's depth: there the silhouette
    says background below it.
    ``facing_away``: the body starts with its back to the camera."""
    person = target.sum(-1) > 0.5
    ys, xs = torch.nonzero(person, as_tuple=True)
    h_px = float(ys.max() - ys.min() + 1)
    cy_px, cx_px = float(ys.float().mean()), float(xs.float().mean())
    depth = camera.fy * 1.65 / max(h_px, 1.0)
    truncated = None
    if cut_below and head is not None and int(head.sum()) >= 16:
        hy = torch.nonzero(head.any(1)).flatten()
        head_depth = camera.fy * HEAD_HEIGHT / float(hy[-1] - hy[0] + 1)
        if head_depth < depth / 1.5:
            truncated = head_depth
    if truncated is None and cut_below:
        w_px = float(xs.max() - xs.min() + 1)
        if camera.fx * 0.5 / max(w_px, 1.0) < depth / 1.5:
            truncated = camera.fx * 0.5 / max(w_px, 1.0)
    if truncated is not None:
        depth = truncated
        cy_px = float(ys.min()) + 0.5 * camera.fy * 1.65 / depth
    transl = torch.tensor([[(cx_px - camera.cx) * depth / camera.fx, (cy_px - camera.cy) * depth / camera.fy, depth]])
    pose = torch.zeros(1, body.num_joints, 3)
    pose[0, 0] = torch.tensor([math.pi, 0.0, 0.0])  # y-up body frame → y-down camera, facing −z
    if facing_away:
        pose[0, 0] = torch.tensor([0.0, 0.0, math.pi])  # the same, turned half a turn about the vertical
    betas = torch.zeros(1, body.num_betas)
    for i, v in body.typical_phenotype_betas.items():
        betas[0, i] = v
    if init:
        if "betas" in init:
            betas = torch.as_tensor(init["betas"], dtype=torch.float32).reshape(1, -1)
        if "pose" in init:
            pose = torch.as_tensor(init["pose"], dtype=torch.float32).reshape(1, body.num_joints, 3)
        if "transl" in init:
            transl = torch.as_tensor(init["transl"], dtype=torch.float32).reshape(1, 3)
    return BodyParams(betas.clone(), pose.clone(), transl.clone(), torch.zeros(()))


class Fitter:
    """Runs the staged optimisation for one image.

    Args:
        body: body model; garments: {class: GarmentModel} to fit (may be empty).
        target: (H, W, 3) float masks of body, upper, lower at the render resolution.
        camera: at the render resolution; optimise_focal: fit the focal factor.
        config: :class:`FitConfig`; pose_prior / shape_prior: energies (modules) or None.
        keypoints: 2D keypoints at the render resolution, or None.
        init: ``--body-init`` values.
        facing_away: the person shows their back to the camera (no face in the parse, or the
            left shoulder's keypoint left of the right one): the body starts turned so.
        head: (H, W) bool face and hair pixels at the render resolution, or None: sizes a body
            whose lower part the photo cuts or hides (:func:`initial_body`).
        known: (H, W) float, 1 where the target says something, 0 on unknown pixels (labels no
            model represents, pixels outside the photo): those pixels count in no loss term.
            None: every pixel is known.
    """

    def __init__(self, body: BodyModel, garments: dict[str, GarmentModel], target: torch.Tensor, camera: Camera,
                 config: FitConfig = FitConfig(), pose_prior=None, shape_prior=None, keypoints: Keypoints | None = None,
                 init: dict | None = None, optimise_focal: bool = False, device: str = "auto", progress=None,
                 known: torch.Tensor | None = None, facing_away: bool = False, head: torch.Tensor | None = None):
        self.body, self.config, self.camera = body, config, camera
        self.target = target
        self.known = None if known is None or bool((known >= 1).all()) else known.to(target.dtype)
        self._known_levels: dict[tuple[int, int], torch.Tensor] = {}
        self.pose_prior, self.shape_prior = pose_prior, shape_prior
        self.keypoints = keypoints
        self.optimise_focal = optimise_focal
        self.renderer = MaskRenderer(camera, num_classes=3, spp=config.spp, device=device, grad_spp=config.grad_spp)
        # coarse-to-fine: the global and body stages render at half resolution (4× fewer
        # pixels; the silhouette gradients there are about placing limbs, not details)
        h, w = target.shape[:2]
        self.coarse_camera, self.coarse_renderer, self.coarse_target = self._level(max(16, w // 2), max(16, h // 2),
                                                                                   config.spp, device)
        # the garment stage: garment_resolution (longest side) and garment_spp, and the
        # last fine_iters iterations at full resolution
        gr = min(config.garment_resolution or max(h, w), max(h, w))
        gw, gh = max(16, round(w * gr / max(h, w))), max(16, round(h * gr / max(h, w)))
        self.garment_level = self._level(gw, gh, config.garment_spp, device)[1:]
        self.fine_level = self._level(w, h, config.garment_spp, device)[1:] if config.fine_iters > 0 else self.garment_level
        self._level_now = (self.renderer, self.target)
        # the person's extent: hair counts (it is unknown to the loss), the photo's outside does not
        extent = target if head is None else torch.cat([target, head.to(target.dtype)[..., None]], -1)
        self.facing_away = facing_away
        self.params = initial_body(body, extent, camera, init, cut_below=self._cut_below(), facing_away=facing_away,
                                   head=head)
        self._init = init
        self.garments = {g: GarmentState(m, m.mean_latent.clone()) for g, m in garments.items()}
        self.meshing = _meshing(config.mc_resolution)  # the final extraction
        # re-extractions while fitting: never finer than the final one
        self.fit_meshing = _meshing(min(config.fit_mc_resolution or config.mc_resolution, config.mc_resolution))
        # the latent search only ranks candidates: a coarser grid, never finer than the fit's
        self.search_meshing = _meshing(min(config.latent_search_mc_resolution or 10 ** 6,
                                           self.fit_meshing.resolution))
        self._body_query = None
        self._smplicit = None  # garment_loss='smplicit': {garment: SmplicitTargets}, built on first use
        self._collider = self._make_collider()
        self.history: list[dict[str, float]] = []
        self.seconds: dict[str, float] = {}
        self.latent_scores: dict[str, list[float]] = {}
        self.latent_candidate_names: dict[str, list[str]] = {}
        self.limb_flips: list[str] = []
        self.stage_iou: dict[str, dict[str, float]] = {}  # per stage: IoU per class of its last render
        self._last_render = None
        self.timing = {"marching_cubes": 0.0, "skinning_mlps": 0.0, "sdf": 0.0, "body": 0.0, "render": 0.0,
                       "backward": 0.0, "interp": 0.0, "collision": 0.0, "latent_search": 0.0, "limb_flips": 0.0}
        self.progress = progress
        self._kp_names = None
        if keypoints is not None:
            known = [k for k, j in enumerate(keypoints.joints) if body.has_point(j)]
            if len(known) < len(keypoints.joints):  # e.g. face and feet keypoints on a body without landmarks
                logger.info("keypoints the %s body has no point for, ignored: %s", body.name,
                            ", ".join(j for j in keypoints.joints if not body.has_point(j)))
            self._kp_names = [keypoints.joints[k] for k in known]
            self._kp_xy = torch.as_tensor(keypoints.xy[known], dtype=torch.float32)
            self._kp_conf = torch.as_tensor(keypoints.confidence[known], dtype=torch.float32)
            torso = torch.tensor([j in TORSO_KEYPOINTS for j in self._kp_names], dtype=torch.float32)
            trunk_only = config.global_keypoints == "torso" or (config.global_keypoints == "auto"
                                                                 and (init or {}).get("pose") is None)
            self._kp_conf_global = self._kp_conf * torso if trunk_only else self._kp_conf
        self._facing = config.w_facing if (init or {}).get("pose") is None else 0.0
        self._kp_sigma = config.keypoint_sigma
        self._latent: LatentPose | None = None  # pose_space='latent', from the body stage on
        self.pose_space_scores: dict[str, float] = {}  # pose_space='best': each branch's data terms
        self.pose_space_chosen = ""
        self.pose_space_probe = 0  # pose_space='best': garment iterations each branch ran before the choice
        self._probe_seconds = 0.0  # ... and their seconds, both branches

    def _make_collider(self):
        if self.config.collision_margin <= 0:
            return None
        from dig_models.collision import BodyCollider

        return BodyCollider(self.body.faces, self.config.collision_margin)

    def _level(self, w: int, h: int, spp: int, device: str):
        """(camera, renderer, target) at w × h pixels; the full-resolution target is area-averaged."""
        h0, w0 = self.target.shape[:2]
        if (w, h) == (w0, h0):
            cam, target = self.camera, self.target
        else:
            cam = self.camera.resized(w, h)
            target = torch.nn.functional.interpolate(self.target.permute(2, 0, 1)[None], size=(h, w),
                                                     mode="area")[0].permute(1, 2, 0).contiguous()
        if (w, h) == (w0, h0) and spp == self.config.spp:
            return cam, self.renderer, target
        return cam, MaskRenderer(cam, num_classes=3, spp=spp, device=device, grad_spp=self.config.grad_spp), target

    def _cut_below(self) -> bool:
        """Whether the person leaves the frame at the bottom and not at the top: their lowest
        pixels touch unknown ones below (the photo's border), their highest ones do not."""
        return self._cut(-1) and not self._cut(0)

    def _cut(self, end: int) -> bool:
        """Whether the person's lowest (``end`` = -1) or highest (0) row of pixels touches the
        render's edge or unknown pixels beyond it."""
        person = self.target.sum(-1) > 0.5
        rows = torch.nonzero(person.any(1)).flatten()
        if len(rows) == 0:
            return False
        y = int(rows[end])
        beyond = y + 1 if end == -1 else y - 1
        if not 0 <= beyond < person.shape[0]:
            return True
        if self.known is None:
            return False
        return bool((person[y] & (self.known[beyond] < 0.5)).sum() > 0.5 * person[y].sum())

    def known_masks(self, masks: torch.Tensor) -> torch.Tensor:
        """(h, w, C) rendered masks with the unknown pixels zeroed (the target is zero there too),
        so they add to no intersection or union; the known mask is area-averaged to (h, w)."""
        if self.known is None:
            return masks
        h, w = masks.shape[:2]
        k = self._known_levels.get((h, w))
        if k is None:
            k = self.known if self.known.shape == (h, w) else torch.nn.functional.interpolate(
                self.known[None, None], size=(h, w), mode="area")[0, 0]
            self._known_levels[(h, w)] = k = k[..., None].contiguous()
        return masks * k

    # ---------------------------------------------------------------- garments
    def _extract(self, g: GarmentState, decimate: bool = True) -> None:
        """Marching cubes of f(·, z) (decimated unless ``decimate`` is False) and the per-vertex caches,
        on ``extraction_threads`` torch threads (large batched MLP evaluations, unlike the loop's)."""
        threads = torch.get_num_threads()
        torch.set_num_threads(getattr(self, "_extraction_threads", threads))
        try:
            self._extract_now(g, decimate)
        finally:
            torch.set_num_threads(threads)

    def _extract_now(self, g: GarmentState, decimate: bool) -> None:
        t = time.perf_counter()
        mesh = g.model.canonical_mesh(g.z, self.fit_meshing if decimate else self.meshing)
        if decimate and mesh.faces.shape[0] > self.config.max_garment_faces:
            v, f = _decimate(mesh.vertices, mesh.faces, self.config.max_garment_faces)
            mesh = type(mesh)(v, f, mesh.evaluated)
        self.timing["marching_cubes"] += time.perf_counter() - t
        if mesh.vertices.shape[0] == 0:
            g.vertices, g.faces, g.inputs = None, None, None
            return
        t = time.perf_counter()
        xn = normalize(mesh.vertices, g.model.garment_class)
        f0, grad = g.model.sdf.value_and_normal(xn, g.z.detach())
        with torch.no_grad():
            g.inputs = self._skinning_inputs(g, mesh.vertices)
        self.timing["skinning_mlps"] += time.perf_counter() - t
        g.vertices, g.faces, g.normals_n = mesh.vertices, mesh.faces, grad.detach()
        g.f_extracted = f0.detach().reshape(-1)
        g.extractions += 1

    def _skinning_inputs(self, g: GarmentState, points: torch.Tensor) -> DrapeInputs:
        """Skinning inputs at new marching-cubes vertices, reusing earlier evaluations.

        w(x) and M(x) are smooth and the surface moves little between re-extractions, so a
        vertex within ``REUSE_DISTANCE`` of a point already evaluated takes that point's
        values; only the others go through the MLPs (the 13,718-way softmax is the costliest
        step of an extraction).
        """
        from scipy.spatial import cKDTree

        if g.model.skinning is None:
            return closest_vertex_inputs(self.body, points)
        sk = g.model.skinning
        if g.cache is None:
            g.cache = sk.prepare(self.body, points, top_k=self.config.top_k)
            g.evaluated_points += points.shape[0]
            return g.cache
        dist, idx = cKDTree(g.cache.points[0].numpy()).query(points.numpy())
        new = torch.from_numpy(dist > REUSE_DISTANCE)
        if new.any():
            fresh = sk.prepare(self.body, points[new], top_k=self.config.top_k)
            g.evaluated_points += int(new.sum())
            base = g.cache.points.shape[1]
            c = g.cache
            g.cache = DrapeInputs(
                torch.cat([c.points, fresh.points], 1), torch.cat([c.skin_weights, fresh.skin_weights]),
                torch.cat([c.top_index, fresh.top_index]), torch.cat([c.top_weight, fresh.top_weight]),
                None if c.blend is None else torch.cat([c.blend, fresh.blend], 1))
            idx = torch.from_numpy(idx)
            idx[new] = base + torch.arange(int(new.sum()))
        else:
            idx = torch.from_numpy(idx)
        c = g.cache
        return DrapeInputs(points[None], c.skin_weights[idx], c.top_index[idx], c.top_weight[idx],
                           None if c.blend is None else c.blend[:, idx])

    def _garment_points(self, g: GarmentState, with_latent_grad: bool) -> torch.Tensor:
        """(1, V, 3) canonical vertices; with ∂x/∂z when the latent is optimised."""
        if not with_latent_grad:
            return g.vertices[None]
        t = time.perf_counter()
        xn = normalize(g.vertices, g.model.garment_class)
        if self.config.surface_tracking:
            n = torch.nn.functional.normalize(g.normals_n, dim=-1)
            xs = xn - n * (g.model.sdf(xn, g.z).reshape(-1) - g.f_extracted)[:, None]
        elif self.config.lazy_sdf:
            xs = lazy_surface(g.model.sdf, xn, g.z, g.normals_n, self.timing)
        else:
            xs = differentiable_surface(xn, g.model.sdf(xn, g.z), g.normals_n)
        self.timing["sdf"] += time.perf_counter() - t
        return denormalize(xs, g.model.garment_class)[None]

    @torch.no_grad()
    def choose_latents(self) -> dict[str, list[float]]:
        """Start each garment's z at the best of its candidate codes (:func:`candidate_latents`),
        scored by the soft IoU loss of one render at the garment stage's resolution, with the
        closest-vertex skinning and the body as fitted so far; returns the scores per garment.

        Why: the soft IoU has local minima in z. From the mean code a pair of trousers can
        stop at 3/4 length (a longer leg only pays off once it reaches the ankle), and the
        mean of shorts and trousers lies between them."""
        t0 = time.perf_counter()
        p = self.params
        pose = self.current_pose()
        out = self.body(p.betas, pose, p.transl)
        renderer, target = self.garment_level
        current = {}  # name -> (faces, posed vertices) of the codes chosen so far
        scores = {}

        def candidate_mesh(g: GarmentState, z: torch.Tensor):
            t = time.perf_counter()
            mesh = g.model.canonical_mesh(z, self.search_meshing)
            self.timing["marching_cubes"] += time.perf_counter() - t
            if mesh.vertices.shape[0] == 0:
                return None
            v, f = _decimate(mesh.vertices, mesh.faces, self.config.max_garment_faces)
            if self.config.latent_search_skinning == "learned" and g.model.skinning is not None:
                t = time.perf_counter()
                inputs = self._skinning_inputs(g, v)
                self.timing["skinning_mlps"] += time.perf_counter() - t
                posed = drape(self.body, inputs, p.betas, pose, out, v[None], g.model.skinning.pose_displacement)[0]
            else:
                posed = drape(self.body, closest_vertex_inputs(self.body, v), p.betas, pose, out, v[None])[0]
            return f, posed if self._collider is None else self._collider.push(posed)

        if self._collider is not None:
            self._collider.update(out.vertices[0])
        for name, g in self.garments.items():
            current[name] = candidate_mesh(g, g.z.detach())
        for name, g in self.garments.items():
            cands = candidate_latents(g.model, self.config.latent_candidates_per_family)
            self.latent_candidate_names[name] = candidate_names(g.model, self.config.latent_candidates_per_family)
            losses, best_mesh = [], current[name]
            for k, z in enumerate(cands):
                m = current[name] if k == 0 else candidate_mesh(g, z)  # k = 0 is the mean code
                if m is None:
                    losses.append(math.inf)
                    continue
                meshes = [MeshInput(self._to_camera(out.vertices[0]), self.body.faces, LABEL_OF["body"])]
                for other, om in current.items():
                    fm = m if other == name else om
                    if fm is not None:
                        meshes.append(MeshInput(self._to_camera(fm[1]), fm[0], LABEL_OF[other], self.config.two_sided_garments))
                t = time.perf_counter()
                masks = renderer.render(meshes, seed=self.config.seed * 100003 + 7919 + k)
                self.timing["render"] += time.perf_counter() - t
                losses.append(float(soft_iou_loss(self.known_masks(masks), target)))
                if losses[-1] < min(losses[:-1], default=math.inf):
                    best_mesh = m
            best = int(np.argmin(losses))
            current[name] = best_mesh
            g.z.data.copy_(cands[best])
            if self.config.latent_prior_centre == "start":
                g.z_prior = cands[best].clone()
            scores[name] = losses
            logger.info("latent search %s: soft IoU losses %s, chose candidate %d", name,
                        ", ".join(f"{x:.4f}" for x in losses), best)
        self.timing["latent_search"] = self.timing.get("latent_search", 0.0) + time.perf_counter() - t0
        self.latent_scores = scores
        return scores

    # ------------------------------------------------------------------- pose
    def current_pose(self) -> torch.Tensor:
        """The pose the body is posed with: ``params.pose`` (axis-angle), or with
        ``pose_space='latent'`` the root of ``params.pose`` and decode(z) ∘ δ as (1, J, 3, 3)."""
        if self._latent is None:
            return self.params.pose
        body = self.pose_prior.compose(self._latent.z, self._latent.residual)[:, 1:]
        return torch.cat([roma.rotvec_to_rotmat(self.params.pose[:, :1]), body], dim=1)

    @torch.no_grad()
    def start_latent_pose(self) -> None:
        """Switch to θ = decode(z) ∘ δ with z = μ_enc(θ) of the current pose and δ = 0."""
        z, _ = self.pose_prior.encode(self.params.pose.detach())
        delta = torch.zeros(1, self.body.num_joints - 1, 3, dtype=z.dtype)
        self._latent = LatentPose(z.clone().requires_grad_(True), delta.requires_grad_(True))

    @torch.no_grad()
    def sync_pose(self) -> None:
        """Write the latent pose back into ``params.pose`` (axis-angle)."""
        if self._latent is not None:
            self.params.pose[:, 1:] = roma.rotmat_to_rotvec(self.current_pose()[:, 1:])

    # ------------------------------------------------------------------- step
    def _to_camera(self, v: torch.Tensor) -> torch.Tensor:
        s = torch.exp(self.params.log_focal)
        return torch.cat([v[..., :2] * s, v[..., 2:]], dim=-1)

    def render_all(self, stage: str, it: int, render: bool = True):
        """Pose body and garments; render their differentiable masks unless ``render`` is False."""
        p = self.params
        t = time.perf_counter()
        pose = self.current_pose()
        out = self.body(p.betas, pose, p.transl)
        self.timing["body"] += time.perf_counter() - t
        meshes = [MeshInput(self._to_camera(out.vertices[0]), self.body.faces, LABEL_OF["body"])]
        posed = {}
        if stage in ("garments", "final"):
            if self._collider is not None:
                self._collider.update(out.vertices[0])
            for name, g in self.garments.items():
                if g.vertices is None:
                    continue
                x = self._garment_points(g, with_latent_grad=True)
                v = drape(self.body, g.inputs, p.betas, pose, out, x,
                          g.model.skinning.pose_displacement if g.model.skinning is not None else None)[0]
                if self._collider is not None:
                    t = time.perf_counter()
                    v = (self._collider.push_union(v, faces=g.faces) if stage == "final" and self.config.collision_union
                         else self._collider.push(v))
                    self.timing["collision"] += time.perf_counter() - t
                posed[name] = v
                meshes.append(MeshInput(self._to_camera(v), g.faces, LABEL_OF[name], self.config.two_sided_garments))
        if not render:
            return out, posed, None
        t = time.perf_counter()
        renderer = self._level_now[0] if stage in ("garments", "final") else self.coarse_renderer
        masks = renderer.render(meshes, seed=self.config.seed * 100003 + it)
        self.timing["render"] += time.perf_counter() - t
        return out, posed, masks

    def interpenetration(self, body_vertices: torch.Tensor, posed: dict[str, torch.Tensor]) -> torch.Tensor:
        """Σ over garments of the mean over their vertices of (100·relu(margin − d))² (cm²), d the
        signed distance to the posed body (negative inside).

        The closest body point p and the inside/outside sign (winding number,
        :class:`data.mesh_queries.MeshQuery`) are found without gradient; d = sign·‖x − p‖ is
        then differentiable w.r.t. the body vertices spanning p (``interpenetration_body_grad``:
        the body shrinks under its clothes) and the garment vertex x. Only vertices of the
        shell's outer sheet (posed normal along the body's outward normal) count: an
        inner-sheet vertex pushed out of the body moves the surface into the shell, i.e. thins
        it through z until the garment vanishes (measured: all garment IoUs 0 at w = 1), and
        detaching its x instead lets the body escape rigidly from the garment (body IoU 0)."""
        from data.mesh_queries import MeshQuery, vertex_normals

        t = time.perf_counter()
        c = self.config
        bv = body_vertices if c.interpenetration_body_grad else body_vertices.detach()
        if self._body_query is None:
            self._body_query = MeshQuery(bv.detach(), self.body.faces)
        else:
            self._body_query.update(bv.detach())
        bf = self.body.faces
        total = bv.new_zeros(())
        for name, v in posed.items():
            q = self._body_query.closest(v.detach(), max_dist=0.3, sign="winding")
            found = torch.from_numpy(q.face >= 0)
            face = torch.from_numpy(q.face).clamp_min(0)
            with torch.no_grad():
                bd = bv.detach()
                n_body = torch.linalg.cross(bd[bf[face, 1]] - bd[bf[face, 0]], bd[bf[face, 2]] - bd[bf[face, 0]])
                n_garment = vertex_normals(v.detach(), self.garments[name].faces)
                outer = (n_garment * n_body).sum(-1) > 0
            p = (torch.from_numpy(q.bary)[..., None] * bv[bf[face]]).sum(1)
            d = torch.from_numpy(q.sign) * ((v - p) ** 2).sum(-1).add(1e-12).sqrt()
            pen = torch.relu(c.interpenetration_margin - d) * (found & outer)
            total = total + (100.0 * pen).pow(2).mean()
        self.timing["interp"] += time.perf_counter() - t
        return total

    def loss(self, stage: str, out, masks, posed: dict | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        c, p = self.config, self.params
        terms = {}
        target = self._level_now[1] if stage == "garments" else self.coarse_target
        masks = self.known_masks(masks)
        if stage == "garments" or not self.garments:
            terms["iou"] = soft_iou_loss(masks, target)  # classes absent from both are ignored
        # the person silhouette; before the garments are fitted, the body alone is rendered
        person_pred = 1.0 - torch.prod(1.0 - masks, dim=-1, keepdim=True)
        person_tgt = target.amax(-1, keepdim=True)
        if stage != "garments" and self.garments and c.body_free_under_garments:
            # garments not fitted yet: their pixels say nothing about where the body's surface is
            keep = 1.0 - target[..., 1:].amax(-1, keepdim=True)
            person_pred, person_tgt = person_pred * keep, person_tgt * keep
        terms["silhouette"] = c.w_silhouette * soft_iou_loss(person_pred, person_tgt)
        if self._kp_names is not None and c.w_keypoints > 0:
            terms["keypoints"] = self.keypoint_term(out, stage)
        if stage == "global" and self._facing > 0:
            terms["facing"] = self.facing_term()
        if self._latent is not None:
            lat = self._latent
            terms["pose_prior"] = (c.w_pose_latent * (lat.z ** 2).sum()
                                   + c.w_pose_residual * self.pose_prior.residual_cost(lat.residual).sum())
        elif self.pose_prior is not None and stage != "global":
            terms["pose_prior"] = c.w_pose_prior * self.pose_prior.energy(p.pose).mean()
        if self.shape_prior is not None and stage != "global":
            terms["shape_prior"] = c.w_shape_prior * self.shape_prior.energy(p.betas).mean()
        if stage == "garments":
            for g in self.garments.values():
                centre = g.model.mean_latent if g.z_prior is None else g.z_prior
                terms[f"latent_{g.model.garment_class}"] = c.w_latent * ((g.z - centre) ** 2).sum()
            if c.w_interpenetration > 0 and posed:
                terms["interpenetration"] = c.w_interpenetration * self.interpenetration(out.vertices[0], posed)
        total = sum(terms.values())
        return total, {k: float(v.detach()) for k, v in terms.items()}

    def keypoint_term(self, out, stage: str) -> torch.Tensor:
        """w_k Σ conf · ρ(‖π(J) − k‖² / diag²) / σ² / K with ρ Geman-McClure at scale σ (robust to
        wrong detections); in the global stage the trunk's keypoints only (``global_keypoints``)."""
        c = self.config
        j = self._to_camera(self.body.points(out, self._kp_names)[0])
        uv = self.camera.project(j)
        d2 = ((uv - self._kp_xy) ** 2).sum(-1) / (self.camera.width ** 2 + self.camera.height ** 2)
        sigma2 = self._kp_sigma ** 2
        conf = self._kp_conf_global if stage == "global" else self._kp_conf
        return c.w_keypoints * (conf * d2 * sigma2 / (d2 + sigma2)).sum() / c.keypoint_sigma ** 2 / len(d2)

    def facing_term(self) -> torch.Tensor:
        """w_facing sin² of the body's turn about the vertical (its forward axis in the camera frame)."""
        f = roma.rotvec_to_rotmat(self.params.pose[0, 0])[:, 2]
        return self._facing * f[0] ** 2 / (f[0] ** 2 + f[2] ** 2 + 1e-12)

    def place(self) -> FitResult:
        """The body placed with no image optimisation, garments at their starting code: from the
        mask's box (:func:`initial_body`), and with keypoints the global stage's keypoint and
        facing terms alone (no render) followed by the limbs turned onto their keypoints. The
        baseline that shows what the silhouette fit adds (`dig eval real`)."""
        if self._kp_names:
            n = self.config.stage_iters(bool(self.garments))[0]
            p = self.params
            opt = torch.optim.Adam([{"params": [p.transl], "lr": self.config.lr_transl},
                                    {"params": [p.pose], "lr": self.config.lr_pose},
                                    {"params": [p.log_focal], "lr": self.config.lr_focal if self.optimise_focal else 0.0}])
            for t in (p.transl, p.pose, p.log_focal):
                t.requires_grad_(True)
            for i in range(n):
                self._kp_sigma = _keypoint_sigma_schedule(self.config, "global", i, n, 1)
                opt.zero_grad()
                out = self.body(p.betas, p.pose, p.transl)
                loss = self.keypoint_term(out, "global") + (self.facing_term() if self._facing > 0 else 0.0)
                loss.backward()
                p.pose.grad[0, 1:] = 0.0  # the global stage turns the root only
                opt.step()
            self.lift_limbs()
        return self._result()

    def smplicit_loss(self) -> tuple[torch.Tensor, dict[str, float]]:
        """The garment stage's loss with ``garment_loss='smplicit'`` (:mod:`fitting.smplicit_fit`):
        SMPLicit's point loss per garment plus the latent regulariser; no rendering."""
        from fitting.smplicit_fit import SmplicitTargets

        t = time.perf_counter()
        if self._smplicit is None:  # the point pool, once: the body is fixed
            p = self.params
            with torch.no_grad():
                out = self.body(p.betas, self.current_pose(), p.transl)
            self._smplicit = {name: SmplicitTargets(self.body, p.betas.detach(), out, name, LABEL_OF[name], self.target,
                                                    self.camera.project, self._to_camera, seed=self.config.seed)
                              for name in self.garments}
            logger.info("smplicit points: %s", {k: v.stats for k, v in self._smplicit.items()})
        terms = {}
        for name, g in self.garments.items():
            terms[f"smplicit_{name}"] = self._smplicit[name].loss(g.model.sdf, g.z)
            centre = g.model.mean_latent if g.z_prior is None else g.z_prior
            terms[f"latent_{name}"] = self.config.w_latent * ((g.z - centre) ** 2).sum()
        total = sum(terms.values())
        self.timing["sdf"] += time.perf_counter() - t
        return total, {k: float(v.detach()) for k, v in terms.items()}

    @torch.no_grad()
    def lift_limbs(self) -> list[str]:
        """Turn each limb bone onto its child's keypoint ray (:func:`fitting.limbs.lift_bone`),
        parents first; bones whose two keypoints are not both confident stay. Returns the bones moved."""
        from fitting.limbs import HINGES, LIMBS, lift_bone, rotate_subtree

        p, b, moved = self.params, self.body, []
        names = self._kp_names or []
        s = float(torch.exp(p.log_focal))
        for limb in LIMBS:
            for joint, child in limb:
                if joint not in names or child not in names:
                    continue
                k_j, k_c = names.index(joint), names.index(child)
                if min(float(self._kp_conf[k_j]), float(self._kp_conf[k_c])) < 0.1:
                    continue
                u, v = self._kp_xy[k_c]
                cam = self.camera
                ray = torch.tensor([(float(u) - cam.cx) / (cam.fx * s), (float(v) - cam.cy) / (cam.fy * s), 1.0])
                out = b(p.betas, p.pose, p.transl)
                joints = out.joints[0]
                ji, ci = b.joint_index(joint), b.joint_index(child)
                hinge = self.hinge_axis(out, joint, child) if joint in HINGES else None
                q = lift_bone(joints[ji], joints[ci], ray, hinge, HINGES.get(joint, 0))
                p.pose.copy_(rotate_subtree(b, p.betas, p.pose.detach(), p.transl, ji, q))
                moved.append(joint)
        logger.info("limbs lifted onto the keypoints: %s", ", ".join(moved) or "none")
        return moved

    def hinge_axis(self, out, joint: str, child: str) -> torch.Tensor:
        """(3,) the flexion axis of hinge ``joint`` (knee, elbow) in the camera frame: ⟂ the
        bone joint → child and the body's forward direction in the rest pose, turned by the
        parent bone's rotation G (:data:`fitting.limbs.HINGES`)."""
        b = self.body
        rj = b(self.params.betas.detach(), torch.zeros(1, b.num_joints, 3), torch.zeros(1, 3)).joints[0]
        ji, ci = b.joint_index(joint), b.joint_index(child)
        axis = torch.linalg.cross(rj[ci] - rj[ji], torch.tensor([0.0, 0.0, 1.0]))
        return out.transforms[0, b.parents[ji], :3, :3] @ (axis / axis.norm())

    @torch.no_grad()
    def _limb_flips(self, it: int) -> list[str]:
        """:meth:`try_limb_flips` on the axis-angle pose; with a latent pose, a flipped pose is
        then split into (z, δ) exactly (:meth:`PosePrior.split`)."""
        lat = self._latent
        if lat is None:
            return self.try_limb_flips(it)
        self.sync_pose()
        self._latent = None  # the candidates are posed (and their prior scored) as angles
        try:
            made = self.try_limb_flips(it)
        finally:
            self._latent = lat
        if made:
            z, delta = self.pose_prior.split(self.params.pose)
            lat.z.copy_(z)
            lat.residual.copy_(delta)
        return made

    @torch.no_grad()
    def try_limb_flips(self, it: int) -> list[str]:
        """Score each limb's depth-mirrored alternatives (:mod:`fitting.limbs`) by the
        ``body`` stage's loss and keep the best, limb after limb; returns the flips made."""
        from fitting.limbs import LIMBS, flip_rotation, hinge_rotation, rotate_subtree

        t0 = time.perf_counter()
        p, b = self.params, self.body

        def score() -> float:
            out, posed, masks = self.render_all("body", it)  # one seed: the candidates see the same noise
            total, terms = self.loss("body", out, masks, posed)
            logger.debug("  terms %s", {k: round(v, 4) for k, v in terms.items()})
            return float(total)

        best, made = score(), []
        for (upper, child), (_, end) in LIMBS:
            ju, jc, je = (b.joint_index(n) for n in (upper, child, end))
            base = p.pose.detach().clone()
            out0 = b(p.betas, base, p.transl)
            joints = out0.joints[0]
            d_l = joints[je] - joints[jc]
            q_u, q_l = flip_rotation(joints[ju], joints[jc]), flip_rotation(joints[jc], joints[je], self.hinge_axis(out0, child, end))
            targets = {"upper": (q_u, None), "lower": (None, q_l), "both": (q_u, q_l)}
            pick = None
            for what, (qu, ql) in targets.items():
                if (what != "lower" and qu is None) or (what != "upper" and ql is None):
                    continue
                pose = base
                if qu is not None:  # the upper bone mirrored, the lower keeps its own direction
                    pose = rotate_subtree(b, p.betas, pose, p.transl, ju, qu)
                out2 = b(p.betas, pose, p.transl)
                j2 = out2.joints[0]
                want = d_l if ql is None else ql @ d_l
                pose = rotate_subtree(b, p.betas, pose, p.transl, jc,
                                      hinge_rotation(j2[je] - j2[jc], want, self.hinge_axis(out2, child, end)))
                p.pose.copy_(pose)
                s = score()
                logger.debug("limb flip %s %s: loss %.4f (best so far %.4f)", upper, what, s, best)
                if s < best:
                    best, pick = s, (what, pose.clone())
                p.pose.copy_(base)
            if pick is not None:
                p.pose.copy_(pick[1])
                made.append(f"{upper}:{pick[0]}")
        self.timing["limb_flips"] = self.timing.get("limb_flips", 0.0) + time.perf_counter() - t0
        self.limb_flips = made
        logger.info("limb flips: %s", ", ".join(made) or "none")
        return made

    def _optimizer(self, stage: str) -> torch.optim.Optimizer:
        c, p = self.config, self.params
        if not c.optimise_body:
            return torch.optim.Adam([{"params": [g.z for g in self.garments.values()], "lr": c.lr_latent}])
        groups = [{"params": [p.transl], "lr": c.lr_transl}]
        # the whole pose; in the `global` stage run() zeroes the gradient of all joints but the root
        groups.append({"params": [p.pose], "lr": c.lr_pose})
        if self._latent is not None:  # p.pose then only carries the root
            groups += [{"params": [self._latent.z], "lr": c.lr_pose_latent},
                       {"params": [self._latent.residual], "lr": c.lr_pose}]
        if self.optimise_focal:
            groups.append({"params": [p.log_focal], "lr": c.lr_focal})
        if stage in ("body", "garments"):
            groups.append({"params": [p.betas], "lr": c.lr_betas})
        if stage == "garments":
            groups.append({"params": [g.z for g in self.garments.values()], "lr": c.lr_latent})
        return torch.optim.Adam(groups)

    def run(self) -> FitResult:
        """The staged optimisation; torch runs on ``config.torch_threads`` threads meanwhile and
        the models' weights are frozen (only β, θ, t, s and z receive gradients)."""
        threads = torch.get_num_threads()
        self._extraction_threads = self.config.extraction_threads or threads
        modules = [self.body, *(m for m in (self.pose_prior, self.shape_prior) if isinstance(m, torch.nn.Module))]
        for g in self.garments.values():
            modules += [g.model.sdf] + ([g.model.skinning] if g.model.skinning is not None else [])
        frozen = [(q, q.requires_grad) for m in modules for q in m.parameters()]
        drjit_threads = None
        try:
            if self.config.torch_threads > 0:
                torch.set_num_threads(self.config.torch_threads)
            if self.config.deterministic and self.renderer.info.device == "cpu":
                import drjit as dr

                drjit_threads = dr.thread_count()
                dr.set_thread_count(1)  # scatter-adds in one order: see FitConfig.deterministic
            for q, _ in frozen:
                q.requires_grad_(False)
            with flush_denormals(self.config.flush_denormals):
                return self._run()
        finally:
            torch.set_num_threads(threads)
            if drjit_threads is not None:
                import drjit as dr

                dr.set_thread_count(drjit_threads)
            for q, r in frozen:
                q.requires_grad_(r)

    def _run(self) -> FitResult:
        c = self.config
        for t in self.params.tensors().values():
            t.requires_grad_(True)
        for g in self.garments.values():
            g.z.requires_grad_(True)
        it_global = 0
        iters = c.stage_iters(bool(self.garments))
        probe = None  # pose_space='best' with a probe: (the chosen branch's optimizer, its garment iterations)
        for stage, n in zip(STAGES, iters):
            if stage == "garments" and not self.garments:
                continue
            t_stage = time.perf_counter()
            if stage == "body" and c.lift_limbs and self._kp_names and (self._init or {}).get("pose") is None:
                self.lift_limbs()
            if stage == "garments" and c.latent_search and probe is None:
                self.choose_latents()
            if stage == "body" and n > 0 and self._pose_space() != "angles":
                if self._pose_space() == "best":
                    probe = self._both_branches(iters, it_global)
                else:
                    self.start_latent_pose()
                    self._run_stage(stage, n, it_global, iters)
            elif stage == "garments" and probe is not None:
                self._run_stage(stage, n, it_global, iters, start=probe[1], opt=probe[0])
            else:
                self._run_stage(stage, n, it_global, iters)
            it_global += n
            self._record_stage_iou()
            # the probes' garment iterations (run inside the body stage) count as garment time
            moved = {"body": -self._probe_seconds, "garments": self._probe_seconds}.get(stage, 0.0)
            self.seconds[stage] = time.perf_counter() - t_stage + moved
        self._level_now = (self.renderer, self.target)
        self.sync_pose()
        self._latent = None
        return self._result()

    def _run_stage(self, stage: str, n: int, it_global: int, iters: list[int], start: int = 0,
                   stop: int | None = None, opt: torch.optim.Optimizer | None = None) -> torch.optim.Optimizer:
        """Iterations ``start`` .. ``stop`` (default ``n``) of the ``n`` Adam iterations of ``stage``;
        ``it_global``: iteration 0's number (render seeds); ``opt``: the optimizer that ran the
        iterations before ``start`` (``pose_space='best'``'s probe). Returns the optimizer."""
        c = self.config
        if opt is None:
            opt = self._optimizer(stage)
            for grp in opt.param_groups:
                grp["base_lr"] = grp["lr"]  # the step-size decay's reference
        for i in range(start, n if stop is None else stop):
            it = it_global + i
            self._kp_sigma = _keypoint_sigma_schedule(c, stage, i, *iters[:2])
            if stage == "body" and c.limb_flip_at > 0 and i == int(c.limb_flip_at * n) and self._limb_flips(it):
                for t in [self.params.pose] + (self._latent.tensors() if self._latent else []):
                    opt.state.pop(t, None)  # Adam's moments belong to the other branch
            final = {"garments": c.garment_lr_final, "body": c.body_lr_final}.get(stage, 1.0)
            if final != 1.0:
                for grp in opt.param_groups:
                    grp["lr"] = grp["base_lr"] * cosine_factor(i, n, final)
            if stage == "garments" and c.garment_loss == "smplicit":
                total, terms = self.smplicit_loss()
            else:
                if stage == "garments":
                    self._level_now = self.fine_level if i >= n - c.fine_iters else self.garment_level
                    # on resuming, the meshes are the other branch's
                    if i % c.reextract_every == 0 or (i == start > 0):
                        for g in self.garments.values():
                            self._extract(g)
                out, posed, masks = self.render_all(stage, it)
                total, terms = self.loss(stage, out, masks, posed)
                self._last_render = (stage, masks.detach())
            opt.zero_grad()
            t = time.perf_counter()
            total.backward()
            self.timing["backward"] += time.perf_counter() - t
            if stage == "global" and self.params.pose.grad is not None:
                self.params.pose.grad[:, 1:] = 0.0  # only the global orientation moves
            if self._latent is not None and stage == "body" and i < c.latent_pose_fraction * n:
                self._latent.residual.grad = None  # δ stays 0: Adam skips it
            for prm in [self.params.pose, self.params.betas, self.params.transl,
                        *(self._latent.tensors() if self._latent else [])]:
                if prm.grad is not None:
                    torch.nan_to_num_(prm.grad, nan=0.0, posinf=0.0, neginf=0.0)
            opt.step()
            terms.update(stage=STAGES.index(stage), iteration=it, total=float(total.detach()))
            self.history.append(terms)
            if self.progress is not None:
                self.progress(stage, i, n, terms)
        return opt

    def _record_stage_iou(self) -> None:
        """Hard IoU per class of the stage's last render (before its last step) against the target
        at that render's resolution: where a fit lost, per stage, in report.json."""
        last = self._last_render
        if last is None:
            return
        stage, masks = last
        target = self._level_now[1] if stage == "garments" else self.coarse_target
        if target.shape[:2] != masks.shape[:2]:
            return
        iou = iou_per_class(self.known_masks(masks), target)
        person = iou_per_class(self.known_masks(masks).amax(-1, keepdim=True), target.amax(-1, keepdim=True))[0]
        vals = {name: float(iou[i]) for i, name in enumerate(DIG_CLASSES) if not math.isnan(float(iou[i]))}
        if not math.isnan(float(person)):
            vals["person"] = float(person)
        self.stage_iou[stage] = vals
        self._last_render = None

    def total_iterations(self) -> int:
        """Adam iterations :meth:`run` takes (``pose_space='best'`` runs the body stage, and the
        probe's garment iterations, twice)."""
        iters = self.config.stage_iters(bool(self.garments))
        both = self._pose_space() == "best" and iters[1] > 0
        return sum(iters) + (iters[1] + self._probe_iters(iters) if both else 0)

    def _pose_space(self) -> str:
        """``config.pose_space``, but ``angles`` without a pose prior, and ``best`` with an
        initial pose (``--body-init``) is ``angles``."""
        c = self.config
        if self.pose_prior is None or (c.pose_space == "best" and (self._init or {}).get("pose") is not None):
            return "angles"
        return c.pose_space

    def _probe_iters(self, iters: list[int]) -> int:
        """Garment iterations each branch of ``pose_space='best'`` runs before the choice."""
        c = self.config
        if not self.garments or c.garment_loss != "iou":
            return 0
        return min(c.best_probe_iters, iters[2])

    @torch.no_grad()
    def data_score(self, stage: str, it: int) -> float:
        """The data terms (silhouette, keypoints, and in the ``garments`` stage the per-class
        soft IoU) of ``stage``'s loss for the current body and garments, one render with seed
        ``it`` (the garment stage's resolution): what :meth:`_both_branches` compares (each
        branch has its own prior)."""
        if stage == "garments":
            self._level_now = self.garment_level
        out, posed, masks = self.render_all(stage, it)
        _, terms = self.loss(stage, out, masks, posed)
        return sum(v for k, v in terms.items() if k in ("silhouette", "keypoints", "iou"))

    def _snapshot(self, opt: torch.optim.Optimizer | None = None) -> dict:
        p = self.params
        lat = self._latent
        return {"params": [t.detach().clone() for t in (p.betas, p.pose, p.transl, p.log_focal)],
                "latent": None if lat is None else [t.detach().clone() for t in lat.tensors()],
                "limb_flips": list(self.limb_flips),
                # the skinning cache too: reusing the other branch's evaluations would make a
                # branch differ from its space run alone (the cache is replaced, never mutated)
                "garments": {k: (g.z.detach().clone(), None if g.z_prior is None else g.z_prior.clone(),
                                 g.cache, g.evaluated_points) for k, g in self.garments.items()},
                "latent_search": (dict(self.latent_scores), dict(self.latent_candidate_names)),
                "optimizer": None if opt is None else copy.deepcopy(opt.state_dict()),
                # the collider's BVH is refitted in place pose after pose, and a refitted one
                # pushes slightly differently from a fresh one: each branch keeps its own
                "collider": self._collider}

    @torch.no_grad()
    def _restore(self, snap: dict) -> torch.optim.Optimizer | None:
        """Set the fit's state to ``snap``; returns the snapshot's garment-stage optimizer, if any."""
        p = self.params
        for t, v in zip((p.betas, p.pose, p.transl, p.log_focal), snap["params"]):
            t.copy_(v)
        self._latent = None if snap["latent"] is None else LatentPose(
            *(v.clone().requires_grad_(True) for v in snap["latent"]))
        self.limb_flips = list(snap["limb_flips"])
        for k, (z, z_prior, cache, evaluated) in snap["garments"].items():
            g = self.garments[k]
            g.z.copy_(z)
            g.z_prior = None if z_prior is None else z_prior.clone()
            g.cache, g.evaluated_points = cache, evaluated
        self.latent_scores, self.latent_candidate_names = (dict(d) for d in snap["latent_search"])
        self._collider = snap["collider"]
        if snap["optimizer"] is None:
            return None
        opt = self._optimizer("garments")
        opt.load_state_dict(snap["optimizer"])
        return opt

    def _both_branches(self, iters: list[int], it_global: int) -> tuple[torch.optim.Optimizer, int] | None:
        """``pose_space='best'``: the body stage from the same start in angles and in the latent
        space, each followed by ``best_probe_iters`` iterations of the garment stage (its latent
        search first); the branch with the lower :meth:`data_score` at that point goes on.
        Returns (its garment-stage optimizer, the garment iterations it has run), or None
        without a probe (the choice is made on the body alone)."""
        c = self.config
        n_body, n_garments = iters[1], iters[2]
        probe = self._probe_iters(iters)
        start = self._snapshot()
        branches = {}
        for space in ("angles", "latent"):
            self._restore(start)
            self._collider = self._make_collider()
            if space == "latent":
                self.start_latent_pose()
            h0 = len(self.history)
            self._run_stage("body", n_body, it_global, iters)
            opt = None
            if probe:
                t = time.perf_counter()
                if c.latent_search:
                    self.choose_latents()
                opt = self._run_stage("garments", n_garments, it_global + n_body, iters, stop=probe)
                score = self.data_score("garments", it_global + n_body + probe)
                self._probe_seconds += time.perf_counter() - t
            else:
                score = self.data_score("body", it_global + n_body)
            branches[space] = (score, self._snapshot(opt), self.history[h0:], self._last_render)
            del self.history[h0:]
            logger.info("%s in %s: data terms %.4f", "body stage" + (f" + {probe} garment iterations" if probe else ""),
                        space, score)
        best = min(branches, key=lambda k: branches[k][0])
        opt = self._restore(branches[best][1])
        self.history.extend(branches[best][2])
        self._last_render = branches[best][3]
        self.pose_space_scores = {k: v[0] for k, v in branches.items()}
        self.pose_space_chosen = best
        self.pose_space_probe = probe
        return (opt, probe) if probe else None

    @torch.no_grad()
    def _result(self) -> FitResult:
        p = self.params
        if self.garments:
            for g in self.garments.values():
                self._extract(g, decimate=False)
        out, posed, _ = self.render_all("final", 10 ** 6, render=False)
        masks = self.renderer.render_target(
            [MeshInput(self._to_camera(out.vertices[0]), self.body.faces, 0)]
            + [MeshInput(self._to_camera(v), self.garments[k].faces, LABEL_OF[k], two_sided=True)
               for k, v in posed.items()], spp=32)
        iou = iou_per_class(self.known_masks(masks), self.target)
        ious = {name: float(iou[i]) for i, name in enumerate(DIG_CLASSES) if not math.isnan(float(iou[i]))}
        cam = self.camera
        s = float(torch.exp(p.log_focal))
        fitted_camera = Camera(cam.fx * s, cam.fy * s, cam.cx, cam.cy, cam.width, cam.height)
        detached = BodyParams(*(t.detach().clone() for t in (p.betas, p.pose, p.transl, p.log_focal)))
        ir = {}
        if posed:
            from dig_models.metrics import interpenetration_ratio

            ir = {k: interpenetration_ratio(v, self.garments[k].faces, out.vertices[0], self.body.faces)
                  for k, v in posed.items()}
        sdf_points = self.timing.pop("sdf_points", 0)
        logger.info("lazy SDF backward: %d garment vertex evaluations in all", sdf_points)
        self.seconds.update({f"{k}_s": v for k, v in self.timing.items()})
        return FitResult(detached, self.garments, out.vertices[0].detach(), {k: v.detach() for k, v in posed.items()},
                         fitted_camera, masks, self.target, ious, self.history, dict(self.seconds), ir,
                         {k: {"losses": [x if math.isfinite(x) else None for x in v], "chosen": int(np.argmin(v)),
                              "candidates": self.latent_candidate_names[k]} for k, v in self.latent_scores.items()},
                         list(self.limb_flips),
                         {"chosen": self.pose_space_chosen or self._pose_space(),
                          **({"data_terms": self.pose_space_scores, "probe_garment_iterations": self.pose_space_probe}
                             if self.pose_space_scores else {})},
                         {k: dict(v) for k, v in self.stage_iou.items()})


def _keypoint_sigma_schedule(c: "FitConfig", stage: str, i: int, n_global: int, n_body: int) -> float:
    """The keypoint robustifier's scale at iteration ``i`` of ``stage`` (see ``keypoint_sigma_start``)."""
    if c.keypoint_sigma_start <= 0 or stage not in ("global", "body"):
        return c.keypoint_sigma
    t = (i if stage == "global" else n_global + i) / max(1, n_global + n_body - 1)
    return c.keypoint_sigma_start * (c.keypoint_sigma / c.keypoint_sigma_start) ** t


def cosine_factor(i: int, n: int, final: float) -> float:
    """Step-size factor of iteration ``i`` of ``n``: a half cosine from 1 (first) to ``final`` (last)."""
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * i / max(1, n - 1)))


def config_overrides(items: list[str]) -> dict:
    """``FIELD=VALUE`` strings (``--set`` of ``dig eval-synthetic`` and ``benchmarks/fit.py``) as
    :class:`FitConfig` keyword arguments; values are Python literals, else strings."""
    import ast
    from dataclasses import fields

    defaults = {f.name: f.default for f in fields(FitConfig)}
    names = set(defaults)
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in names:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(names))}")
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


def candidate_latents(model: GarmentModel, per_family: int = 1) -> list[torch.Tensor]:
    """Starting codes for :meth:`Fitter.choose_latents`: the mean code first, then the mean code
    of each garment family among the training garments (the family is the last ``_`` field of
    a garment id, e.g. ``train_lower_003_shorts``), in the order the families first appear;
    with ``per_family`` k > 1, then the k-means centres of each family with at least 2k
    garments (loose and tight, long and short within a family)."""
    families = _families(model)
    cands = [model.mean_latent.clone()] + [model.latents[idx].mean(0) for idx in families.values()]
    return cands + [c for idx in families.values() for c in _kmeans(model.latents[idx], per_family)]


def candidate_names(model: GarmentModel, per_family: int = 1) -> list[str]:
    """Names of :func:`candidate_latents`' codes: ``mean``, the families, then ``family.k``."""
    families = _families(model)
    return ["mean"] + list(families) + [f"{name}.{k}" for name, idx in families.items()
                                        for k in range(len(_kmeans(model.latents[idx], per_family)))]


def _kmeans(codes: torch.Tensor, k: int, steps: int = 20) -> list[torch.Tensor]:
    """k centres of (N, D) codes by Lloyd's iterations from farthest-point seeds (deterministic);
    none when k < 2 or N < 2k."""
    if k < 2 or codes.shape[0] < 2 * k:
        return []
    centres = [codes[0]]
    for _ in range(1, k):
        d = torch.cdist(codes, torch.stack(centres)).min(1).values
        centres.append(codes[int(d.argmax())])
    c = torch.stack(centres).clone()
    for _ in range(steps):
        assign = torch.cdist(codes, c).argmin(1)
        c = torch.stack([codes[assign == j].mean(0) if (assign == j).any() else c[j] for j in range(k)])
    return list(c)


def _families(model: GarmentModel) -> dict[str, list[int]]:
    ids = model.meta.get("sdf", {}).get("garment_ids") or []
    families: dict[str, list[int]] = {}
    if len(ids) == model.latents.shape[0]:
        for i, gid in enumerate(ids):
            families.setdefault(str(gid).rsplit("_", 1)[-1], []).append(i)
    return families if len(families) > 1 else {}


def _decimate(vertices: torch.Tensor, faces: torch.Tensor, max_faces: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Quadric decimation (fast-simplification) to at most ``max_faces`` faces."""
    nf = faces.shape[0]
    if nf <= max_faces:
        return vertices, faces
    import fast_simplification

    v, f = fast_simplification.simplify(vertices.numpy(), faces.numpy().astype(np.int32),
                                        target_reduction=1.0 - max_faces / nf)
    return torch.from_numpy(v.astype(np.float32)), torch.from_numpy(f.astype(np.int64))


def _meshing(resolution: int) -> MeshingConfig:
    return MeshingConfig(resolution, min(13, resolution))  # 97: levels 13, 25, 49, 97


def resize_labels(labels: np.ndarray, max_side: int) -> np.ndarray:
    """Nearest-neighbour resampling of an (H, W) label map so its longer side is ``max_side``."""
    import cv2

    h, w = labels.shape
    s = max_side / max(h, w)
    if abs(s - 1.0) < 1e-9:
        return labels
    return cv2.resize(labels, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_NEAREST)
