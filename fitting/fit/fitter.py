"""The staged fit of one image: :class:`Fitter`.

Stages:

| stage | optimises | why |
|---|---|---|
| ``global`` | t, θ_0, s | place the person before articulating: the silhouette IoU is flat otherwise; without ``--body-init`` the keypoint term uses the trunk's keypoints only (``global_keypoints``) |
| ``body`` | + θ, β | articulate and shape the body against the person silhouette and body mask; the limbs first jump onto their keypoints and later try their depth-mirrored alternatives (:mod:`fitting.fit.limb_moves`); with ``pose_space='best'`` the stage runs in two pose spaces and the better branch goes on (:mod:`fitting.fit.pose_branches`) |
| ``garments`` | + z | garments, with body and garments jointly (occlusions are real); each z starts from the latent search's choice (:mod:`fitting.fit.latent_search`) |

The ``global`` and ``body`` stages render at half resolution (the silhouette gradients there
place limbs, not details); the garment stage at ``garment_resolution``, its last
``fine_iters`` at full resolution.
"""
from __future__ import annotations

import logging
import math
import time

import numpy as np
import roma
import torch

from dig_models.body import BodyModel
from dig_models.denormals import flush_denormals
from dig_models.garment_model import GarmentModel
from dig_models.skinning import drape
from fitting.camera import Camera
from fitting.fit.config import STAGES, FitConfig, render_seed
from fitting.fit.garment_surface import GarmentSurfaces, meshing_config
from fitting.fit.latent_search import LatentSearch
from fitting.fit.limb_moves import LimbMoves
from fitting.fit.objective import (cosine_factor, facing_term, interpenetration, keypoint_sigma_schedule,
                                   keypoint_term, latent_pose_prior_term, latent_term, outside_distance, outside_term,
                                   part_term, silhouette_term)
from fitting.fit.placement import initial_body
from fitting.fit.pose_branches import PoseBranches
from fitting.fit.state import LABEL_OF, BodyParams, FitResult, GarmentState, LatentPose
from fitting.inputs import Keypoints
from fitting.labels import DIG_CLASSES
from fitting.render import MaskRenderer, MeshInput, iou_per_class, soft_iou_loss

logger = logging.getLogger(__name__)

# keypoints that the global stage (root orientation, translation) fits when global_keypoints='torso'
TORSO_KEYPOINTS = frozenset({"Neck1", "LeftArm", "RightArm", "Hips", "LeftUpLeg", "RightUpLeg"})


class Fitter(GarmentSurfaces, LatentSearch, LimbMoves, PoseBranches):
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
        part_regions: {region: (N, 2) pixels at the render resolution} of the parser's part
            labels (:func:`fitting.part_keypoints.part_regions`), for the part term; None: none.
        known: (H, W) float, 1 where the target says something, 0 on unknown pixels (labels no
            model represents, pixels outside the photo): those pixels count in no loss term.
            None: every pixel is known.
        beyond_known: the target is a window of a larger labelled photo (a crop), so what lies
            past its known top, left and right border is the photo's background: the outside
            term pulls a body point projecting there back (:func:`fitting.fit.objective.outside_term`).
            False: the target is the whole photo, and past its border nothing is known.
    """

    def __init__(self, body: BodyModel, garments: dict[str, GarmentModel], target: torch.Tensor, camera: Camera,
                 config: FitConfig = FitConfig(), pose_prior=None, shape_prior=None, keypoints: Keypoints | None = None,
                 init: dict | None = None, optimise_focal: bool = False, device: str = "auto", progress=None,
                 known: torch.Tensor | None = None, facing_away: bool = False, head: torch.Tensor | None = None,
                 part_regions: dict[str, np.ndarray] | None = None, beyond_known: bool = False):
        self.body, self.config, self.camera = body, config, camera
        self.target = target
        self.known = None if known is None or bool((known >= 1).all()) else known.to(target.dtype)
        self._known_levels: dict[tuple[int, int], torch.Tensor] = {}
        self._outside = None  # the full-resolution target's distance field (outside_term), built on first use
        # the border pixels with the photo's background past them (outside_term), None: none. Not
        # the bottom: a body's lower part past it is what a table or the row in front hides,
        # which a label map cannot tell from background
        self._beyond = None
        if beyond_known:
            self._beyond = (self.known if self.known is not None else torch.ones(target.shape[:2], dtype=target.dtype)).clone()
            self._beyond[-1] = 0.0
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
        self.meshing = meshing_config(config.mc_resolution)  # the final extraction
        # re-extractions while fitting: never finer than the final one
        self.fit_meshing = meshing_config(min(config.fit_mc_resolution or config.mc_resolution, config.mc_resolution))
        # the latent search only ranks candidates: a coarser grid, never finer than the fit's
        self.search_meshing = meshing_config(min(config.latent_search_mc_resolution or 10 ** 6,
                                           self.fit_meshing.resolution))
        self._body_proxy = None  # the body's render mesh (Render.render_body_faces), built on first render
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
        self._extraction_threads = config.extraction_threads or torch.get_num_threads()  # run() sets it again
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
        self._parts = None  # region -> (vertex indices, (N, 2) pixels)
        if part_regions:
            from fitting.part_keypoints import part_vertices

            groups = part_vertices(body.skinning_weights.cpu().numpy(), body.joint_names)
            self._parts = {k: (torch.as_tensor(groups[k]), torch.as_tensor(xy, dtype=torch.float32))
                           for k, xy in part_regions.items() if k in groups and len(xy)} or None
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

    def outside_distance(self) -> torch.Tensor:
        """(H, W) :func:`fitting.fit.objective.outside_distance` of the full-resolution target
        and its unknown pixels (built once: every stage projects onto the full camera)."""
        if self._outside is None:
            self._outside = outside_distance(self.target, self.known)
        return self._outside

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

    def _to_camera(self, v: torch.Tensor) -> torch.Tensor:
        s = torch.exp(self.params.log_focal)
        return torch.cat([v[..., :2] * s, v[..., 2:]], dim=-1)

    def body_mesh(self, vertices: torch.Tensor) -> MeshInput:
        """The posed body (V, 3) as the mesh the fit renders: with ``render_body_faces`` > 0 its
        :class:`dig_models.geometry.surface_proxy.SurfaceProxy` (the BVH rebuilt per render costs
        per triangle), else the body's own mesh."""
        n = self.config.render_body_faces
        if n > 0 and self._body_proxy is None:
            from dig_models.geometry.surface_proxy import surface_proxy

            with torch.no_grad():
                rest = self.body.rest_vertices(torch.zeros_like(self.params.betas))[0]
            self._body_proxy = surface_proxy(rest, self.body.faces, n) or False
        if self._body_proxy:
            return MeshInput(self._to_camera(self._body_proxy.vertices(vertices)), self._body_proxy.faces,
                             LABEL_OF["body"])
        return MeshInput(self._to_camera(vertices), self.body.faces, LABEL_OF["body"])

    def render_all(self, stage: str, it: int, render: bool = True):
        """Pose body and garments; render their differentiable masks unless ``render`` is False."""
        p = self.params
        t = time.perf_counter()
        pose = self.current_pose()
        out = self.body(p.betas, pose, p.transl)
        self.timing["body"] += time.perf_counter() - t
        meshes = [self.body_mesh(out.vertices[0])]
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
        masks = renderer.render(meshes, seed=render_seed(self.config.seed, it))
        self.timing["render"] += time.perf_counter() - t
        return out, posed, masks


    def interpenetration(self, body_vertices: torch.Tensor, posed: dict[str, torch.Tensor]) -> torch.Tensor:
        """:func:`fitting.fit.objective.interpenetration` of the posed garments against the body
        (``w_interpenetration``); with ``interpenetration_body_grad`` the body moves too."""
        from dig_models.geometry.mesh_queries import MeshQuery

        t = time.perf_counter()
        c = self.config
        bv = body_vertices if c.interpenetration_body_grad else body_vertices.detach()
        if self._body_query is None:
            self._body_query = MeshQuery(bv.detach(), self.body.faces)
        else:
            self._body_query.update(bv.detach())
        total = interpenetration(self._body_query, bv, self.body.faces, posed,
                                 {name: self.garments[name].faces for name in posed}, c.interpenetration_margin)
        self.timing["interp"] += time.perf_counter() - t
        return total

    def loss(self, stage: str, out, masks, posed: dict | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        c, p = self.config, self.params
        terms = {}
        target = self._level_now[1] if stage == "garments" else self.coarse_target
        masks = self.known_masks(masks)
        if stage == "garments" or not self.garments:
            terms["iou"] = soft_iou_loss(masks, target)  # classes absent from both are ignored
        # the person silhouette; before the garments are fitted their pixels say nothing about
        # where the body's surface is
        terms["silhouette"] = silhouette_term(masks, target, c.w_silhouette, ignore_garments=(
            stage != "garments" and bool(self.garments) and c.body_free_under_garments))
        if c.w_outside > 0 and (stage != "garments" or c.outside_in_garments):
            uv = self.camera.project(self._to_camera(out.vertices[0]))
            terms["outside"] = outside_term(uv, self.outside_distance(), c.w_outside, self._beyond)
        if self._kp_names is not None and c.w_keypoints > 0:
            terms["keypoints"] = self.keypoint_term(out, stage)
        if self._parts is not None and c.w_parts > 0 and (stage == "body" or (stage == "garments"
                                                                          and c.parts_in_garments)):
            terms["parts"] = self.part_term(out)
        if stage == "global" and self._facing > 0:
            terms["facing"] = self.facing_term()
        if self._latent is not None:
            terms["pose_prior"] = latent_pose_prior_term(self.pose_prior, self._latent.z, self._latent.residual,
                                                         c.w_pose_latent, c.w_pose_residual)
        elif self.pose_prior is not None and stage != "global":
            terms["pose_prior"] = c.w_pose_prior * self.pose_prior.energy(p.pose).mean()
        if self.shape_prior is not None and stage != "global":
            terms["shape_prior"] = c.w_shape_prior * self.shape_prior.energy(p.betas).mean()
        if stage == "garments":
            for g in self.garments.values():
                centre = g.model.mean_latent if g.z_prior is None else g.z_prior
                terms[f"latent_{g.model.garment_class}"] = latent_term(g.z, centre, c.w_latent)
            if c.w_interpenetration > 0 and posed:
                terms["interpenetration"] = c.w_interpenetration * self.interpenetration(out.vertices[0], posed)
        total = sum(terms.values())
        return total, {k: float(v.detach()) for k, v in terms.items()}

    def keypoint_term(self, out, stage: str) -> torch.Tensor:
        """w_k Σ conf · ρ(‖π(J) − k‖² / diag²) / σ² / K with ρ Geman-McClure at scale σ (robust to
        wrong detections); in the global stage the trunk's keypoints only (``global_keypoints``)."""
        c = self.config
        uv = self.camera.project(self._to_camera(self.body.points(out, self._kp_names)[0]))
        conf = self._kp_conf_global if stage == "global" else self._kp_conf
        return keypoint_term(uv, self._kp_xy, conf, (self.camera.width, self.camera.height), self._kp_sigma,
                             c.keypoint_sigma, c.w_keypoints)

    def part_term(self, out) -> torch.Tensor:
        """:func:`fitting.fit.objective.part_term` of the posed body's part vertices."""
        c = self.config
        v = self._to_camera(out.vertices[0])
        uv = {k: self.camera.project(v[idx]) for k, (idx, _) in self._parts.items()}
        return part_term(uv, {k: xy for k, (_, xy) in self._parts.items()}, (self.camera.width, self.camera.height),
                         c.part_sigma or self._kp_sigma, c.part_sigma or c.keypoint_sigma, c.w_parts)

    def facing_term(self) -> torch.Tensor:
        """w_facing sin² of the body's turn about the vertical (its forward axis in the camera frame)."""
        return facing_term(self.params.pose[0, 0], self._facing)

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
                self._kp_sigma = keypoint_sigma_schedule(self.config, "global", i, n, 1)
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
            terms[f"latent_{name}"] = latent_term(g.z, centre, self.config.w_latent)
        total = sum(terms.values())
        self.timing["sdf"] += time.perf_counter() - t
        return total, {k: float(v.detach()) for k, v in terms.items()}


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
            self._kp_sigma = keypoint_sigma_schedule(c, stage, i, *iters[:2])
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
                          **({"data_terms": self.pose_space_scores, "choice_garment_iterations": self.pose_space_probe}
                             if self.pose_space_scores else {})},
                         {k: dict(v) for k, v in self.stage_iou.items()})
