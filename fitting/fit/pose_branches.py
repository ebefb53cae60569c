"""``pose_space='best'``: the body stage in both pose spaces from the same start, and the
branch whose data terms are lower goes on.

The two spaces (joint angles, and the pose prior's latent space plus a residual) fail on
different images, so each runs the body stage (and, with ``pose_choice``, some or all of the
garment stage) and the fit keeps the one that explains the image better. The chosen branch
resumes with its own Adam moments, skinning cache and collider, so the fit equals that space's
fit run alone, bit for bit on one Dr.Jit thread.
"""
from __future__ import annotations

import copy
import logging
import time

import torch

from fitting.fit.config import DATA_TERMS, choice_iterations
from fitting.fit.state import LatentPose

logger = logging.getLogger(__name__)


class PoseBranches:
    """The :class:`fitting.fit.Fitter` methods of the two-branch choice. They snapshot and
    restore the fitter's ``params``, ``_latent``, ``limb_flips``, garment codes and caches,
    latent-search results and ``_collider``, run ``_run_stage`` and set ``pose_space_scores``,
    ``pose_space_chosen`` and ``pose_space_probe``."""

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
        """Garment iterations each branch of ``pose_space='best'`` runs before the choice
        (``pose_choice``); 0 without garments or with ``garment_loss='smplicit'``."""
        c = self.config
        if not self.garments or c.garment_loss != "iou":
            return 0
        return choice_iterations(c.pose_choice, iters[2])

    @torch.no_grad()
    def data_score(self, stage: str, it: int) -> float:
        """The data terms (silhouette, keypoints, parts, and in the ``garments`` stage the per-class
        soft IoU) of ``stage``'s loss for the current body and garments, one render with seed
        ``it`` (the garment stage's resolution): what :meth:`_both_branches` compares (each
        branch has its own prior)."""
        if stage == "garments":
            self._level_now = self.garment_level
        out, posed, masks = self.render_all(stage, it)
        _, terms = self.loss(stage, out, masks, posed)
        return sum(v for k, v in terms.items() if k in DATA_TERMS)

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
        space, each followed by the garment iterations ``pose_choice`` asks for (its latent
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
