"""Pure tensor functions of linear blend skinning (paper Eq. 4), one step each.

Shapes: B batch, V vertices (or points), J joints.
"""
from __future__ import annotations

import roma
import torch


def pose_to_rotmat(pose: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from a pose given as axis-angle, 6D or matrices.

    Args:
        pose: (B, J, 3) axis-angle, (B, J, 6) 6D (first two columns of the matrix,
            Zhou et al. 2019) or (B, J, 3, 3) rotation matrices.

    Returns:
        (B, J, 3, 3) rotation matrices.
    """
    if pose.ndim == 4 and pose.shape[-2:] == (3, 3):
        return pose
    if pose.ndim == 3 and pose.shape[-1] == 3:
        return roma.rotvec_to_rotmat(pose)
    if pose.ndim == 3 and pose.shape[-1] == 6:
        return roma.special_gramschmidt(pose.reshape(*pose.shape[:-1], 3, 2))
    raise ValueError(f"pose must be (B, J, 3) axis-angle, (B, J, 6) 6D or (B, J, 3, 3), got {tuple(pose.shape)}")


def rotmat_to_6d(rotmat: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) → (..., 6): the first two columns, the inverse of :func:`pose_to_rotmat`."""
    return rotmat[..., :, :2].reshape(*rotmat.shape[:-2], 6)


def homogeneous(rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations and (..., 3) translations → (..., 4, 4) rigid transforms."""
    top = torch.cat([rot, trans[..., None]], dim=-1)
    bottom = torch.zeros(*rot.shape[:-2], 1, 4, dtype=rot.dtype, device=rot.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def forward_kinematics(local_rot: torch.Tensor, rest_joints: torch.Tensor, parents: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Posed joint frames of a chain whose rest frames are axis-aligned (SMPL convention).

    Args:
        local_rot: (B, J, 3, 3) rotation of each joint relative to its parent.
        rest_joints: (B, J, 3) joint positions in the rest pose.
        parents: J parent indices, -1 for the root; parents precede children.

    Returns:
        posed_joints (B, J, 3) and skinning transforms (B, J, 4, 4) that map a rest-pose
        point rigidly attached to joint j to its posed position.
    """
    rel = rest_joints.clone()
    rel[:, 1:] = rest_joints[:, 1:] - rest_joints[:, parents[1:]]
    local = homogeneous(local_rot, rel)
    world = [local[:, 0]]
    for j in range(1, len(parents)):
        world.append(world[parents[j]] @ local[:, j])
    world = torch.stack(world, dim=1)  # (B, J, 4, 4) joint frames
    posed_joints = world[..., :3, 3]
    # skinning transform: world frame composed with the inverse rest offset
    offset = torch.einsum("bjik,bjk->bji", world[..., :3, :3], rest_joints)
    skin = world.clone()
    skin[..., :3, 3] = world[..., :3, 3] - offset
    return posed_joints, skin


def blend_transforms(weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Per-point blended transforms: (B or 1, V, J) weights, (B, J, 4, 4) → (B, V, 4, 4)."""
    return torch.einsum("bvj,bjik->bvik", weights.expand(transforms.shape[0], -1, -1), transforms)


def linear_blend_skinning(points: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Eq. 4's skinning function W: x' = sum_j w_j(x) G_j x.

    Args:
        points: (B, V, 3) points in the space the transforms start from.
        weights: (V, J) or (B, V, J) skinning weights (rows sum to 1).
        transforms: (B, J, 4, 4) per-joint rigid transforms.

    Returns:
        (B, V, 3) skinned points.
    """
    if weights.ndim == 2:
        weights = weights[None]
    t = blend_transforms(weights, transforms)  # (B, V, 4, 4)
    return torch.einsum("bvik,bvk->bvi", t[..., :3, :3], points) + t[..., :3, 3]


def transform_points(transform: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) transforms applied to (B, N, 3) points."""
    return points @ transform[:, :3, :3].transpose(1, 2) + transform[:, None, :3, 3]
