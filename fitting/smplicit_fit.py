"""The SMPLicit fitting procedure (the paper's image-fitting baseline, Sec. 4.4, the equation
after Eq. 15), on our garment SDF with the body fixed.

SMPLicit does not render the garment. It samples 3D points p in canonical space around the
unposed body, poses them with the skinning weights of their closest body vertex, projects them
into the image and reads the label s_p of the pixel they land on (1: this garment), then
minimises over z

    L(z) = |C(p, z) − d_max|              for points with s_p = 0,
           min_i |C(p_i, z)|              over the points p_i of a pixel with s_p = 1,

C the distance to the garment surface (SMPLicit's unsigned distance field; here |f(p, z)| of
our SDF, clamped at d_max as SMPLicit's field is): a point that lands off the garment should
be at least d_max from the surface, and each garment pixel's ray should meet the surface
somewhere (only the point closest to the current surface estimate is pulled).

What the paper leaves open, decided here:

* points: uniform in the class's canonical cube (:mod:`dig_models.garment_space`), kept within
  ``SAMPLE_BAND`` of the canonical body (a garment lies within a few cm of the body),
  ``POOL_SIZE`` of them drawn once per fit, posed once (the body is fixed);
* visibility: a point the body hides from the camera (:meth:`dig_models.geometry.mesh_queries.MeshQuery.occluded`)
  says nothing about its pixel and is left out, as are points on another garment's pixels
  (that garment may hide them). Without this the back of a shirt, behind the torso's body
  pixels, would count as "not garment";
* per iteration ``PIXELS`` random garment pixels with all their visible points, and
  ``NEGATIVES`` random visible points off the garment; the two means are added;
* d_max = ``D_MAX`` in the SDF's normalised units (0.1 × 0.62 m ≈ 6 cm).

Used by :class:`fitting.fit.Fitter` when ``FitConfig.garment_loss = 'smplicit'`` (body
fixed, closest-vertex skinning): ``dig eval synthetic``'s ``smplicit`` variant.
"""
from __future__ import annotations

import numpy as np
import torch

from dig_models.garment_space import denormalize, normalize

POOL_SIZE = 6_000_000  # canonical points drawn in the cube, before the band (~17 % stay)
CHUNK = 500_000
SAMPLE_BAND = 0.12    # metres from the canonical body
PIXELS = 256          # garment pixels per iteration (all their points)
NEGATIVES = 6000      # points off the garment per iteration
D_MAX = 0.1           # normalised units


class SmplicitTargets:
    """The labelled point pool of one garment for one fixed body and camera.

    Args:
        body: the body model; betas: (1, B) and out: its posed output (camera frame, the fit's
            fixed body).
        garment_class: ``'upper'`` or ``'lower'``; label: the target's channel of this garment.
        target: (H, W, C) float masks (channel 0 body, then the garments).
        project: camera-frame (N, 3) → (N, 2) pixel coordinates (the fit's camera and focal).
        to_camera: posed points → camera frame (the fit's focal factor).
        seed: draws the pool and each iteration's subset.
    """

    def __init__(self, body, betas: torch.Tensor, out, garment_class: str, label: int, target: torch.Tensor, project, to_camera,
                 seed: int = 0):
        from dig_models.geometry.mesh_queries import MeshQuery
        from dig_models.skinning import closest_vertex_inputs, drape

        self.garment_class = garment_class
        gen = np.random.default_rng(seed)
        with torch.no_grad():
            rest = body.rest_vertices(torch.zeros(1, body.num_betas, dtype=body.dtype))[0]
            rest_query = MeshQuery(rest, body.faces, winding_number=False)  # distances only
            xs, cams = [], []
            for _ in range(POOL_SIZE // CHUNK):   # chunks: closest-vertex skinning weights are (N, J)
                cube = torch.from_numpy(gen.uniform(-1.0, 1.0, (CHUNK, 3)).astype(np.float32))
                x = denormalize(cube, garment_class)
                x = x[torch.from_numpy(rest_query.unsigned_distance(x, max_dist=SAMPLE_BAND) < SAMPLE_BAND)]
                posed = drape(body, closest_vertex_inputs(body, x), betas, None, out)[0]
                xs.append(x)
                cams.append(to_camera(posed))
            x, cam = torch.cat(xs), torch.cat(cams)
            uv = project(cam)
        h, w = target.shape[:2]
        col, row = torch.floor(uv[:, 0]).long(), torch.floor(uv[:, 1]).long()
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h) & (cam[:, 2] > 0)
        pix = torch.where(inside, row.clamp(0, h - 1) * w + col.clamp(0, w - 1), torch.full_like(row, -1))
        labels = target.reshape(h * w, -1).argmax(-1)
        person = target.reshape(h * w, -1).amax(-1) > 0.5
        lab = torch.where(pix >= 0, torch.where(person[pix.clamp_min(0)], labels[pix.clamp_min(0)], -1), -1)
        seen = ~torch.from_numpy(MeshQuery(out.vertices[0].detach(), body.faces, winding_number=False).occluded(cam))
        positive = seen & (lab == label)
        negative = seen & (lab != label) & ((lab <= 0) | (pix < 0))   # background, skin, or off the image
        self.points = normalize(x, garment_class)                     # SDF coordinates
        self.negatives = torch.nonzero(negative).reshape(-1)
        pos = torch.nonzero(positive).reshape(-1)
        order = torch.argsort(pix[pos], stable=True)
        pos, ppix = pos[order], pix[pos][order]
        _, counts = torch.unique_consecutive(ppix, return_counts=True)
        self.positives = pos                                           # grouped by pixel
        self.starts = torch.cumsum(counts, 0) - counts
        self.counts = counts
        self._gen = torch.Generator().manual_seed(seed)
        self.stats = {"pool": int(len(x)), "positive_points": int(len(pos)), "positive_pixels": int(len(counts)),
                      "negative_points": int(len(self.negatives)),
                      "garment_pixels": int((labels[person] == label).sum())}

    def loss(self, sdf, z: torch.Tensor) -> torch.Tensor:
        """SMPLicit's loss of ``z`` on a random subset of the pool (mean over the positive pixels
        plus mean over the negative points), divided by d_max."""
        terms = []
        if len(self.counts):
            k = torch.randperm(len(self.counts), generator=self._gen)[:PIXELS]
            starts, counts = self.starts[k], self.counts[k]
            owner = torch.repeat_interleave(torch.arange(len(k)), counts)
            offset = torch.arange(int(counts.sum())) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
            idx = self.positives[starts[owner] + offset]
            c = sdf(self.points[idx], z).reshape(-1).abs().clamp_max(D_MAX)
            best = torch.full((len(k),), D_MAX, dtype=c.dtype).scatter_reduce(0, owner, c, "amin")
            terms.append(best.mean())
        if len(self.negatives):
            j = self.negatives[torch.randint(len(self.negatives), (NEGATIVES,), generator=self._gen)]
            c = sdf(self.points[j], z).reshape(-1).abs().clamp_max(D_MAX)
            terms.append((D_MAX - c).mean())
        # in units of d_max (0 … 1 per term), the scale of a soft IoU loss, so that the latent
        # regulariser weighs on it as on the rendered fit (in normalised units it was ~10× smaller
        # and z barely moved: the loss stalled at 0.011 from 0.0147 after 5 iterations)
        return (sum(terms) / D_MAX) if terms else z.sum() * 0.0
