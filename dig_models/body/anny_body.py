"""Anny (Apache-2.0, MakeHuman CC0 assets) as a :class:`BodyModel` — the default body.

β are Anny's six phenotypes (gender, age, muscle, weight, height, proportions) through
an unconstrained reparametrisation: phenotype = sigmoid(β), so β = 0 is the mid-range
body (all phenotypes 0.5) and an optimiser may move β freely.

Anny is z-up and faces −y; this wrapper turns it into the y-up, +z-facing frame of
:mod:`dig_models.body.base` with the fixed rotation ``ANNY_TO_WORLD``. Anny's own
``local-ref`` pose deltas (rotations about each bone head, in world-aligned axes) are
what the pose θ composes with. The first construction of a rig takes about a minute
(Anny builds a cache under ``$ANNY_CACHE_DIR``, default ``~/.cache/anny``); later ones
take about a second.
"""
from __future__ import annotations

import logging
import math

import torch

from dig_models.body.base import BodyModel, canonical_rotations_from_rotvecs
from dig_models.body.lbs import homogeneous

logger = logging.getLogger(__name__)

ANNY_RIGS = ("cmu_mb", "anny", "game_engine", "mixamo")
PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")
# surface landmarks (Anny's COCO-WholeBody regressor) that OpenPose BODY_25 detects and no joint stands for
LANDMARKS = ("nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_big_toe", "right_big_toe",
             "left_small_toe", "right_small_toe", "left_heel", "right_heel")
# p_world = ANNY_TO_WORLD @ p_anny: (x, y, z) → (x, z, −y)
ANNY_TO_WORLD = ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0))

_DEG = math.pi / 180.0
# The canonical pose in the world frame: Anny's rest is an A-pose with arms ~48° below
# horizontal and feet ~11 cm apart; legs are spread further and arms raised so the
# inflated garment SDF does not weld thighs together or sleeves to the torso.
CANONICAL_ROTVECS = {
    "cmu_mb": {
        "LeftUpLeg": (0.0, 0.0, 12.0 * _DEG),
        "RightUpLeg": (0.0, 0.0, -12.0 * _DEG),
        "LeftArm": (0.0, 0.0, 15.0 * _DEG),
        "RightArm": (0.0, 0.0, -15.0 * _DEG),
    },
}


def phenotypes_to_betas(phenotypes: torch.Tensor) -> torch.Tensor:
    """(B, 6) phenotypes in (0, 1) → unconstrained β (the logit)."""
    p = phenotypes.clamp(1e-4, 1 - 1e-4)
    return torch.log(p) - torch.log1p(-p)


def betas_to_phenotypes(betas: torch.Tensor) -> torch.Tensor:
    """Unconstrained (B, 6) β → phenotypes in (0, 1)."""
    return torch.sigmoid(betas)


class AnnyBody(BodyModel):
    """Anny body with the DIG interface.

    Args:
        rig: one of ``ANNY_RIGS``; ``'cmu_mb'`` (31 bones with CMU-BVH names) is the one
            the pose prior and the motion corpus use. (Default: ``'cmu_mb'``)
        dtype: float dtype of the buffers and outputs. (Default: float32)
    """

    name = "anny"
    # β = 0 sets every phenotype to 0.5, which is age ≈ 13 on Anny's scale; fits start
    # from an adult (age phenotype 0.75 ≈ 25 years): β_age = logit(0.75)
    typical_phenotype_betas = {PHENOTYPES.index("age"): math.log(3.0)}

    def __init__(self, rig: str = "cmu_mb", dtype: torch.dtype = torch.float32):
        super().__init__()
        if rig not in ANNY_RIGS:
            raise ValueError(f"Unknown Anny rig {rig!r}. Expected one of {', '.join(ANNY_RIGS)}")
        from dig_models.warp_setup import quiet_warp

        quiet_warp()  # Anny initialises warp, which prints a banner otherwise
        import anny  # lazy: pulls in warp and builds its cache on first use

        self.rig = rig
        model = anny.Anny(rig=rig, phenotypes="default").to(dtype)
        if list(model.phenotype_labels) != list(PHENOTYPES):
            raise RuntimeError(f"Anny exposes phenotypes {model.phenotype_labels}, expected {PHENOTYPES}")
        self.anny = model
        self.joint_names = list(model.bone_labels)
        self.parents = [int(p) for p in model.bone_parents]
        self.num_betas = len(PHENOTYPES)
        self.register_buffer("faces", model.get_triangular_faces().to(torch.int64), persistent=False)
        weights = torch.zeros(model.template_vertices.shape[0], len(self.joint_names), dtype=dtype)
        weights.scatter_add_(1, model.vertex_bone_indices.long(), model.vertex_bone_weights.to(dtype))
        self.register_buffer("skinning_weights", weights / weights.sum(1, keepdim=True), persistent=False)
        self.register_buffer("to_world", torch.tensor(ANNY_TO_WORLD, dtype=dtype), persistent=False)
        # face and foot landmarks from Anny's own COCO-WholeBody keypoint regressor (the body's
        # joints stand for shoulders, elbows, wrists, hips, knees and ankles)
        from anny.keypoints import KeypointsRegressor

        reg = KeypointsRegressor.coco(model, labels=list(LANDMARKS))
        self.landmark_names = tuple(reg.labels)
        self.register_buffer("landmark_weights", reg.regression_weights.to(dtype), persistent=False)
        self.register_buffer(
            "canonical_rotations",
            canonical_rotations_from_rotvecs(self.joint_names, CANONICAL_ROTVECS.get(rig, {}), dtype),
            persistent=False,
        )

    def _articulate(self, betas, local_rot):
        model = self.anny
        batch = betas.shape[0]
        phen = betas_to_phenotypes(betas)
        empty = phen.new_zeros(batch, 0)
        coeffs = model._get_phenotype_blendshape_coefficients(phen, empty, empty)
        rest = model.get_rest_model(coeffs)
        r = self.to_world
        rot_anny = r.T @ local_rot @ r  # world-frame rotations expressed in Anny's axes
        deltas = homogeneous(rot_anny, rot_anny.new_zeros(*rot_anny.shape[:-2], 3))
        skin, bone_poses = model.get_bone_transforms(deltas, rest["rest_bone_poses"])
        verts = model.get_skinned_vertices(rest["rest_vertices"].expand(batch, -1, -1), skin)
        r4 = homogeneous(r, r.new_zeros(3))
        return verts @ r.T, bone_poses[..., :3, 3] @ r.T, r4 @ skin @ r4.T
