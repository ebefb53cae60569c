"""Limb hypotheses from one view: lifting the limbs onto 2D keypoints, and depth flips.

Lifting (:func:`lift_bone`, :meth:`fitting.fit.Fitter.lift_limbs`): a fit without a body
initialisation starts in the rest pose, arms and legs out to the sides; gradient descent on
2D keypoints then turns each bone along whatever path the first gradients open, and a thigh
raised towards the camera could end up raised away from it. So, after the global stage has
placed the trunk, each limb bone (upper arm, forearm, thigh, shin; parents first) is turned so
that its child joint lies on the viewing ray of the child's keypoint, at the bone's length from
the joint — the nearer of the two such points, or the ray's closest point when the keypoint is
farther than the bone reaches. The flips below then weigh the other point.

Depth flips: one view cannot tell a bone pointing towards the camera
from one pointing away by the same angle (both project alike), and gradient descent cannot
cross from one to the other (half-way, the bone points straight at the camera and its 2D
keypoints are far off). So the fit tries, per limb, the mirrored alternatives and keeps what
its loss prefers (:meth:`fitting.fit.Fitter.try_limb_flips`).

A flip of bone j (joint j → its child c) moves the child to the other point of its viewing
ray at the bone's length from the joint, so the bone's image stays and the child's depth
relative to the joint changes sign (for a bone turned α out of the image plane, to about −α);
the subtree below j turns rigidly with the bone, by the smallest rotation Q taking the old
direction to the new one.
"""
from __future__ import annotations

import roma
import torch

# (bone joint, its child) per limb, the upper bone first: a candidate flips the upper bone,
# the lower bone, or both
LIMBS = (
    (("LeftUpLeg", "LeftLeg"), ("LeftLeg", "LeftFoot")),
    (("RightUpLeg", "RightLeg"), ("RightLeg", "RightFoot")),
    (("LeftArm", "LeftForeArm"), ("LeftForeArm", "LeftHand")),
    (("RightArm", "RightForeArm"), ("RightForeArm", "RightHand")),
)
MIN_OUT_OF_PLANE = 0.26  # sin 15°: a bone nearly parallel to the image plane has no distinct mirror


def minimal_rotation(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(3, 3) the smallest rotation taking direction ``a`` to direction ``b``."""
    a, b = a / a.norm(), b / b.norm()
    axis = torch.linalg.cross(a, b)
    s, c = axis.norm(), torch.dot(a, b)
    if s < 1e-9:
        return torch.eye(3, dtype=a.dtype)
    return roma.rotvec_to_rotmat(axis / s * torch.atan2(s, c))


def rotate_subtree(body, betas, pose, transl, joint: int, q: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """The pose with joint ``joint``'s subtree turned by the world rotation ``q`` about the joint.

    G_j's rotation is P R(θ_j) S with P, S fixed by the parents and the rig, so R(θ_j') =
    P⁻¹ q P R(θ_j) turns the subtree by q; P's columns are the axes of the world rotations that
    three small probes R(ε e_k) R(θ_j) cause (one batched body pass)."""
    r = roma.rotvec_to_rotmat(pose[0, joint])
    probes = pose.expand(4, -1, -1).clone()
    for k in range(3):
        e = torch.zeros(3, dtype=pose.dtype)
        e[k] = eps
        probes[k + 1, joint] = roma.rotmat_to_rotvec(roma.rotvec_to_rotmat(e) @ r)
    g = body(betas.expand(4, -1), probes, transl.expand(4, -1)).transforms[:, joint, :3, :3]
    cols = [roma.rotmat_to_rotvec(g[k + 1] @ g[0].T) / eps for k in range(3)]
    u, _, vt = torch.linalg.svd(torch.stack(cols, 1))
    p = u @ vt  # the nearest rotation
    out = pose.clone()
    out[0, joint] = roma.rotmat_to_rotvec(p.T @ q @ p @ r)
    return out


def lift_bone(joint_pos: torch.Tensor, child_pos: torch.Tensor, ray: torch.Tensor) -> torch.Tensor:
    """(3, 3) the smallest rotation about the joint that puts the child on ``ray`` (a direction
    from the camera at the origin) at its bone length from the joint, at the point nearer the
    camera; when the ray passes farther than the bone reaches, towards the ray's closest point."""
    d = child_pos - joint_pos
    u = ray / ray.norm()
    along = torch.dot(u, joint_pos)
    disc = along ** 2 - joint_pos.dot(joint_pos) + d.dot(d)
    t = along - torch.sqrt(disc) if disc > 0 else along
    return minimal_rotation(d, t * u - joint_pos)


def flip_rotation(joint_pos: torch.Tensor, child_pos: torch.Tensor) -> torch.Tensor | None:
    """(3, 3) Q that mirrors the bone joint → child in depth (camera at the origin): the child
    moves to the other point of its own viewing ray at the bone's length from the joint, so its
    image position is kept exactly. None when the bone lies within 15° of the image plane
    (seen from the child, the two points are nearly one)."""
    d = child_pos - joint_pos
    u = child_pos / child_pos.norm()
    t = child_pos.norm()
    t_other = 2 * torch.dot(u, joint_pos) - t  # the ray's second intersection with the sphere |x − joint| = |d|
    if abs(float(t - t_other)) < 2 * MIN_OUT_OF_PLANE * float(d.norm()):
        return None
    return minimal_rotation(d, t_other * u - joint_pos)
