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
direction to the new one. Knees and elbows turn about their hinge axis instead
(:func:`hinge_rotation`; the axis ⟂ the bone and the body's forward direction in the rest
pose, carried by the upper bone).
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
# the hinged joints (knees, elbows): their flexion axis in the rest pose is ⟂ the lower bone and
# the body's forward direction (+z of the rest frame)
# and which way they flex about that axis (+1: towards the front, as the elbows; −1: the knees)
HINGES = {"LeftLeg": -1, "RightLeg": -1, "LeftForeArm": 1, "RightForeArm": 1}
MAX_HYPEREXTENSION = 0.17  # rad (10°): how far a hinge may bend the wrong way
MIN_OUT_OF_PLANE = 0.26  # sin 15°: a bone nearly parallel to the image plane has no distinct mirror


def minimal_rotation(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(3, 3) the smallest rotation taking direction ``a`` to direction ``b``."""
    a, b = a / a.norm(), b / b.norm()
    axis = torch.linalg.cross(a, b)
    s, c = axis.norm(), torch.dot(a, b)
    if s < 1e-9:
        return torch.eye(3, dtype=a.dtype)
    return roma.rotvec_to_rotmat(axis / s * torch.atan2(s, c))


def hinge_angle(a: torch.Tensor, b: torch.Tensor, axis: torch.Tensor) -> float:
    """The signed angle (rad) about ``axis`` from ``a``'s projection ⟂ it to ``b``'s."""
    axis = axis / axis.norm()
    ap, bp = a - torch.dot(a, axis) * axis, b - torch.dot(b, axis) * axis
    return float(torch.atan2(torch.dot(torch.linalg.cross(ap, bp), axis), torch.dot(ap, bp)))


def hinge_rotation(a: torch.Tensor, b: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """(3, 3) a rotation taking direction ``a`` to ``b`` mostly about the hinge ``axis``: the
    turn about the axis between their projections ⟂ it, then the smallest rotation for the
    rest. Why: a knee or elbow bending by ~150° is, as the smallest rotation, a turn about an
    axis nearly along the bone's twist, and the lifted shin came out twisted by ~180° (the
    foot pointing backwards) on deep squats."""
    axis = axis / axis.norm()
    ap, bp = a - torch.dot(a, axis) * axis, b - torch.dot(b, axis) * axis
    if ap.norm() < 1e-6 or bp.norm() < 1e-6:  # a bone along the axis: no hinge angle
        return minimal_rotation(a, b)
    r1 = roma.rotvec_to_rotmat(axis * hinge_angle(a, b, axis))
    return minimal_rotation(r1 @ a, b) @ r1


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


def lift_bone(joint_pos: torch.Tensor, child_pos: torch.Tensor, ray: torch.Tensor,
              hinge: torch.Tensor | None = None, bend: int = 0) -> torch.Tensor:
    """(3, 3) the smallest rotation about the joint (or, with a ``hinge`` axis, the
    :func:`hinge_rotation`) that puts the child on ``ray`` (a direction from the camera at the
    origin) at its bone length from the joint; when the ray passes farther than the bone
    reaches, towards the ray's closest point.

    Of the ray's two such points the one nearer the camera, unless ``bend`` (+1: the joint
    flexes towards +(hinge × bone), as an elbow forwards; −1: the other way, as a knee) says
    only the farther one is reached by flexing from the bone's current (straight) direction:
    a squatting person's ankles lie behind the knees, farther from the camera."""
    d = child_pos - joint_pos
    u = ray / ray.norm()
    along = torch.dot(u, joint_pos)
    disc = along ** 2 - joint_pos.dot(joint_pos) + d.dot(d)
    points = [along - torch.sqrt(disc), along + torch.sqrt(disc)] if disc > 0 else [along]
    target = points[0] * u - joint_pos
    if hinge is not None and bend and len(points) == 2:
        flex = [bend * hinge_angle(d, t * u - joint_pos, hinge) for t in points]
        if flex[0] < -MAX_HYPEREXTENSION and flex[1] >= -MAX_HYPEREXTENSION:
            target = points[1] * u - joint_pos
    return minimal_rotation(d, target) if hinge is None else hinge_rotation(d, target, hinge)


def flip_rotation(joint_pos: torch.Tensor, child_pos: torch.Tensor,
                  hinge: torch.Tensor | None = None) -> torch.Tensor | None:
    """(3, 3) Q that mirrors the bone joint → child in depth (camera at the origin): the child
    moves to the other point of its own viewing ray at the bone's length from the joint, so its
    image position is kept exactly (by the :func:`hinge_rotation` about ``hinge`` when given).
    None when the bone lies within 15° of the image plane (seen from the child, the two points
    are nearly one)."""
    d = child_pos - joint_pos
    u = child_pos / child_pos.norm()
    t = child_pos.norm()
    t_other = 2 * torch.dot(u, joint_pos) - t  # the ray's second intersection with the sphere |x − joint| = |d|
    if abs(float(t - t_other)) < 2 * MIN_OUT_OF_PLANE * float(d.norm()):
        return None
    return minimal_rotation(d, t_other * u - joint_pos) if hinge is None else hinge_rotation(d, t_other * u - joint_pos, hinge)
