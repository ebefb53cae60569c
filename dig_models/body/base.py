"""The body-model interface every downstream stage uses (paper Eq. 3–4).

Conventions, the same for every backend:

* world frame: y up, the body faces +z, its left hand is at +x; metres;
* with ``transl = 0`` the root joint (pelvis) sits at the origin;
* ``betas`` (B, num_betas) are unconstrained reals; ``betas = 0`` is the mean body β̄;
* ``pose`` θ (B, J, 3) axis-angle (or (B, J, 6) 6D, or (B, J, 3, 3)) holds each joint's
  rotation *relative to the canonical pose*, applied on the parent side:
  local_j = R(θ_j) · C_j, with C_j the canonical local rotation. θ = 0 is the canonical
  pose (a star/A-pose with the legs apart), in which garments live; θ_0 is the global
  orientation about the pelvis;
* ``transforms`` G_j(β, θ) (B, J, 4, 4) map the canonical body of shape β onto the posed
  one: for a point x rigidly attached to joint j in the canonical pose, G_j x is its
  posed position. Garment skinning (Eq. 6) applies them to canonical-space points.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dig_models.body.lbs import linear_blend_skinning, pose_to_rotmat


@dataclass
class BodyOutput:
    """What :meth:`BodyModel.forward` returns; all tensors are batched.

    Attributes:
        vertices: (B, V, 3) posed vertices M_B(β, θ) + transl.
        joints: (B, J, 3) posed joint positions + transl.
        transforms: (B, J, 4, 4) canonical → posed rigid transforms G_j (transl included).
        canonical_vertices: (B, V, 3) T(β): the body of shape β in the canonical pose.
        canonical_joints: (B, J, 3) J(β) in the canonical pose.
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    transforms: torch.Tensor
    canonical_vertices: torch.Tensor
    canonical_joints: torch.Tensor


class BodyModel(nn.Module):
    """Base class: subclasses provide ``_articulate`` and the buffers below.

    Buffers (``persistent=False``, assets are never saved in checkpoints):
        faces: (F, 3) int64 triangles.
        skinning_weights: (V, J) 𝒲, rows sum to 1.
        canonical_rotations: (J, 3, 3) C_j.
        landmark_weights: (K, V) optional: row k regresses surface landmark k (nose, ear,
            heel, ...) as a convex combination of vertices; absent for a backend without them.
    Attributes:
        name: backend name ('anny', 'smpl').
        joint_names: J names; parents: J parent indices (-1 for the root).
        landmark_names: K names of the rows of ``landmark_weights`` (empty without them).
        num_betas: length of β.
    """

    name: str = "body"
    # where a fit starts its shape: the mean body unless a backend knows better
    typical_phenotype_betas: dict[int, float] = {}
    joint_names: list[str]
    parents: list[int]
    num_betas: int
    landmark_names: tuple[str, ...] = ()

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_vertices(self) -> int:
        return int(self.skinning_weights.shape[0])

    @property
    def dtype(self) -> torch.dtype:
        return self.skinning_weights.dtype

    @property
    def device(self) -> torch.device:
        return self.skinning_weights.device

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"{self.name} has no joint {name!r}; joints: {', '.join(self.joint_names)}") from None

    def has_point(self, name: str) -> bool:
        """Whether ``name`` is a joint or a surface landmark of this model."""
        return name in self.joint_names or name in self.landmark_names

    def points(self, out: "BodyOutput", names) -> torch.Tensor:
        """(B, K, 3) posed positions of named joints and surface landmarks, in ``names``' order."""
        cols = []
        for n in names:
            if n in self.landmark_names:
                w = self.landmark_weights[self.landmark_names.index(n)]
                cols.append(torch.einsum("v,bvk->bk", w, out.vertices))
            else:
                cols.append(out.joints[:, self.joint_index(n)])
        return torch.stack(cols, 1)

    # --- to implement ---------------------------------------------------
    def _articulate(self, betas: torch.Tensor, local_rot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Native model: (B, nb) betas, (B, J, 3, 3) local rotations →
        vertices (B, V, 3), joints (B, J, 3), rest→posed skinning transforms (B, J, 4, 4),
        in the world frame above with the root joint at the origin."""
        raise NotImplementedError

    # --- shared ---------------------------------------------------------
    def _inputs(self, betas, pose, transl):
        tensors = [t for t in (betas, pose, transl) if t is not None]
        batch = tensors[0].shape[0] if tensors else 1
        kw = dict(dtype=self.dtype, device=self.device)
        betas = torch.zeros(batch, self.num_betas, **kw) if betas is None else betas.to(**kw)
        transl = torch.zeros(batch, 3, **kw) if transl is None else transl.to(**kw)
        if pose is None:
            rot = torch.eye(3, **kw).expand(batch, self.num_joints, 3, 3)
        else:
            rot = pose_to_rotmat(pose.to(**kw))
        if betas.shape != (batch, self.num_betas):
            raise ValueError(f"betas must be ({batch}, {self.num_betas}), got {tuple(betas.shape)}")
        if rot.shape != (batch, self.num_joints, 3, 3):
            raise ValueError(f"pose must have batch {batch} and {self.num_joints} joints, got {tuple(pose.shape)}")
        if transl.shape != (batch, 3):
            raise ValueError(f"transl must be ({batch}, 3), got {tuple(transl.shape)}")
        return betas, rot, transl

    def canonical(self, betas: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """T(β), J(β) and the rest→canonical skinning transforms, each batched."""
        betas, _, _ = self._inputs(betas, None, None)
        c = self.canonical_rotations.expand(betas.shape[0], -1, -1, -1)
        return self._articulate(betas, c)

    def rest_vertices(self, betas: torch.Tensor | None = None) -> torch.Tensor:
        """T(β): (B, V, 3) vertices in the canonical pose."""
        return self.canonical(betas)[0]

    def shape_displacement(self, betas: torch.Tensor) -> torch.Tensor:
        """B_s(β) = T(β) − T(β̄): (B, V, 3), in the canonical pose."""
        v = self.rest_vertices(betas)
        return v - self.rest_vertices(torch.zeros_like(betas))

    def forward(self, betas: torch.Tensor | None = None, pose: torch.Tensor | None = None,
                transl: torch.Tensor | None = None) -> BodyOutput:
        """Pose the body.

        Args:
            betas: (B, num_betas) shape; default 0 (the mean body).
            pose: (B, J, 3|6) or (B, J, 3, 3) rotations relative to the canonical pose;
                default 0 (the canonical pose).
            transl: (B, 3) translation of the root joint; default 0.

        Returns:
            :class:`BodyOutput`.
        """
        betas, rot, transl = self._inputs(betas, pose, transl)
        batch = betas.shape[0]
        c = self.canonical_rotations.expand(batch, -1, -1, -1)
        # both articulations in one batched call: canonical (θ = 0) and posed
        v, j, s = self._articulate(torch.cat([betas, betas]), torch.cat([c, rot @ c]))
        v_c, v_p = v[:batch], v[batch:]
        j_c, j_p = j[:batch], j[batch:]
        transforms = s[batch:] @ torch.linalg.inv(s[:batch])
        transforms = transforms.clone()
        transforms[..., :3, 3] = transforms[..., :3, 3] + transl[:, None]
        return BodyOutput(
            vertices=v_p + transl[:, None],
            joints=j_p + transl[:, None],
            transforms=transforms,
            canonical_vertices=v_c,
            canonical_joints=j_c,
        )

    def skin(self, points: torch.Tensor, transforms: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        """LBS of canonical-space points with this body's weights (or given ones)."""
        return linear_blend_skinning(points, self.skinning_weights if weights is None else weights, transforms)


def canonical_rotations_from_rotvecs(joint_names: list[str], rotvecs: dict[str, tuple[float, float, float]],
                                     dtype=torch.float32) -> torch.Tensor:
    """(J, 3, 3) canonical local rotations; joints not named in ``rotvecs`` get the identity."""
    import roma

    rv = torch.zeros(len(joint_names), 3, dtype=torch.float64)
    for name, r in rotvecs.items():
        if name in joint_names:
            rv[joint_names.index(name)] = torch.tensor(r, dtype=torch.float64)
    return roma.rotvec_to_rotmat(rv).to(dtype)
