"""Fitting body and garments to a segmentation (paper Eq. 15), with Mitsuba masks.

    L(β, θ, z) = Σ_c w_c L_IoU(render_c(M_G(MC(f(·, z)), β, θ), M_B(β, θ)), S_c)
               + w_sil L_IoU(person silhouette) + w_kp L_kp + w_pose E_pose(θ) + w_shape E_shape(β)

minimised with Adam over β, θ (global orientation included), the body translation t, a
focal-length factor s (only without a camera file), and one latent z per garment, in three
stages (``global``, ``body``, ``garments``; :mod:`fitting.fit.fitter`).

| module | what it owns |
|---|---|
| :mod:`~fitting.fit.config` | :class:`FitConfig` and its groups of settings, ``--set`` parsing |
| :mod:`~fitting.fit.state` | the optimised body, latent pose and garments; :class:`FitResult` |
| :mod:`~fitting.fit.placement` | the default camera and the body's start from the person's mask |
| :mod:`~fitting.fit.objective` | the loss terms as functions of tensors, and their schedules |
| :mod:`~fitting.fit.garment_surface` | marching cubes, surface tracking, the skinning cache |
| :mod:`~fitting.fit.latent_search` | the candidate codes each garment's z starts from |
| :mod:`~fitting.fit.limb_moves` | limbs lifted onto their keypoints, depth-mirrored limbs tried |
| :mod:`~fitting.fit.pose_branches` | ``pose_space='best'``: both pose spaces, the better kept |
| :mod:`~fitting.fit.fitter` | :class:`Fitter`: the stage loop, rendering, the loss, the result |

Keypoints (OpenPose BODY_25): the 14 that have a joint of the rig are fitted to the joints;
nose, eyes, ears, toes and heels to surface landmarks regressed from the body's vertices
(:meth:`dig_models.body.base.BodyModel.points`): the head's and the feet's orientation, which
joints alone leave free.

Interpenetration: the learned draping alone leaves garments partly inside the body, and the
garment is a ~2 cm shell whose inner sheet lies inside wherever the garment is near the skin,
so the garment stage drapes and then applies the collision step (:mod:`dig_models.collision`,
``collision_margin``), differentiably, in every iteration; the meshes written out get the
union-volume version (``collision_union``).

Camera: world = camera frame (OpenCV axes). The body model's y-up frame is brought into it by
the global orientation, initialised to a half turn about x (upright, facing the camera). The
focal factor s scales camera-frame x and y of every vertex, exactly as scaling fx, fy would
(depth, and so occlusion, is unchanged).
"""
from fitting.fit.config import DATA_TERMS, STAGES, FitConfig, config_overrides, render_seed
from fitting.fit.fitter import TORSO_KEYPOINTS, Fitter
from fitting.fit.garment_surface import lazy_surface
from fitting.fit.latent_search import candidate_latents, candidate_names
from fitting.fit.objective import cosine_factor, keypoint_sigma_schedule
from fitting.fit.placement import HEAD_HEIGHT, default_camera, initial_body
from fitting.fit.state import BodyParams, FitResult, GarmentState, LatentPose

__all__ = ["DATA_TERMS", "STAGES", "FitConfig", "config_overrides", "render_seed", "TORSO_KEYPOINTS", "Fitter", "lazy_surface",
           "candidate_latents", "candidate_names", "cosine_factor", "keypoint_sigma_schedule", "HEAD_HEIGHT",
           "default_camera", "initial_body", "BodyParams", "FitResult", "GarmentState", "LatentPose"]
