"""Moves of whole limbs during the body stage: lifting each bone onto its keypoint ray, and
trying each limb's depth-mirrored alternatives (the geometry is in :mod:`fitting.limbs`)."""
from __future__ import annotations

import logging
import time

import torch

from fitting.limbs import HINGES, LIMBS, flip_rotation, hinge_rotation, lift_bone, rotate_subtree

logger = logging.getLogger(__name__)


class LimbMoves:
    """The :class:`fitting.fit.Fitter` methods that move limbs. They read the fitter's
    ``params``, ``body``, ``camera``, the keypoints (``_kp_names``, ``_kp_xy``, ``_kp_conf``),
    ``_latent`` and ``pose_prior``, score with ``render_all`` and ``loss``, and set ``limb_flips``."""

    @torch.no_grad()
    def lift_limbs(self) -> list[str]:
        """Turn each limb bone onto its child's keypoint ray (:func:`fitting.limbs.lift_bone`),
        parents first; bones whose two keypoints are not both confident stay. Returns the bones moved."""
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
