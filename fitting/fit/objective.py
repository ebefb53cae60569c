"""The loss terms of the fit (paper Eq. 15), as functions of tensors, and their schedules.

    L = Σ_c L_IoU(render_c, S_c) + w_sil L_IoU(person) + w_kp L_kp + w_pose E_pose(θ)
        + w_shape E_shape(β) + w_z ‖z − z̄‖² (+ w_facing sin²(yaw) in the ``global`` stage)
        (+ w_parts L_parts, the parser's part regions, in the ``body`` stage)
        (+ w_outside L_out, the body's vertices' distance to the person's pixels)

:meth:`fitting.fit.Fitter.loss` assembles them per stage.
"""
from __future__ import annotations

import math

import roma
import torch

from fitting.render import soft_iou_loss


def silhouette_term(masks: torch.Tensor, target: torch.Tensor, weight: float,
                    ignore_garments: bool = False) -> torch.Tensor:
    """``weight`` · soft IoU of the whole person: the union of the (H, W, C) rendered masks
    against the union of the target's classes. ``ignore_garments``: pixels the target labels
    as a garment (channels 1:) count in neither (the body alone, before garments are fitted)."""
    person_pred = 1.0 - torch.prod(1.0 - masks, dim=-1, keepdim=True)
    person_tgt = target.amax(-1, keepdim=True)
    if ignore_garments:
        keep = 1.0 - target[..., 1:].amax(-1, keepdim=True)
        person_pred, person_tgt = person_pred * keep, person_tgt * keep
    return weight * soft_iou_loss(person_pred, person_tgt)


def outside_distance(target: torch.Tensor, known: torch.Tensor | None = None) -> torch.Tensor:
    """(H, W) distance of each pixel to the nearest pixel of the person (any class of the
    (H, W, C) ``target`` above 0.5) or of an unknown pixel (``known`` < 0.5), as a fraction of
    the image diagonal: 0 on the person and where the target says nothing."""
    from scipy import ndimage

    h, w = target.shape[:2]
    free = target.amax(-1) > 0.5
    if known is not None:
        free |= known.reshape(h, w) < 0.5
    if not bool(free.any()):
        return target.new_zeros(h, w)
    d = ndimage.distance_transform_edt(~free.cpu().numpy())
    return torch.as_tensor(d / math.hypot(w, h), dtype=target.dtype)


def outside_term(uv: torch.Tensor, distance: torch.Tensor, weight: float,
                 beyond: torch.Tensor | None = None) -> torch.Tensor:
    """``weight`` · mean over the body's vertices of D(π(v)), D the distance field of
    :func:`outside_distance` sampled bilinearly at each projected vertex (beyond the image: the
    border's value). Every vertex of a body lies inside the body's own silhouette, so each should
    project onto the person or an unknown pixel. The soft IoU is flat in where a limb lies once
    it is wholly off the silhouette (an arm held out over the background costs the same at any
    angle), and its render gradient is sampled; this term slopes towards the person and is exact.

    ``beyond``: (H, W), 1 at the border pixels past which the photo's background lies (the
    image is a crop of it): a vertex past such a pixel also costs its distance to the border
    (over the diagonal), so an arm reaching out of the crop is pulled back; past a 0 (the
    photo's own edge), or with ``beyond`` None, nothing more. uv: (V, 2) pixels; distance: (H, W)."""
    h, w = distance.shape
    grid = torch.stack([uv[:, 0] / w * 2.0 - 1.0, uv[:, 1] / h * 2.0 - 1.0], -1)[None, None]
    d = torch.nn.functional.grid_sample(distance[None, None], grid.to(distance.dtype), mode="bilinear",
                                        padding_mode="border", align_corners=False)[0, 0, 0]
    if beyond is not None:
        inside = torch.stack([uv[:, 0].clamp(0.0, float(w)), uv[:, 1].clamp(0.0, float(h))], -1)
        col = inside[:, 0].detach().long().clamp(0, w - 1)
        row = inside[:, 1].detach().long().clamp(0, h - 1)
        past = (uv - inside).norm(dim=-1) / math.hypot(w, h) * (beyond[row, col] >= 0.5).to(uv.dtype)
        d = d + past.to(d.dtype)
    return weight * d.mean()


def keypoint_term(uv: torch.Tensor, xy: torch.Tensor, conf: torch.Tensor, image_size: tuple[int, int],
                  sigma: float, sigma_final: float, weight: float) -> torch.Tensor:
    """w Σ conf · ρ_σ(d²) / σ_final² / K, d² = ‖uv − xy‖² / diagonal², ρ_σ(d²) = σ² d² / (d² + σ²)
    (Geman-McClure: a keypoint far beyond σ pulls little); dividing by the final σ² keeps the
    term's weight fixed while σ shrinks. uv, xy: (K, 2) pixels; conf: (K,); image_size: (w, h)."""
    w, h = image_size
    d2 = ((uv - xy) ** 2).sum(-1) / (w ** 2 + h ** 2)
    sigma2 = sigma ** 2
    return weight * (conf * d2 * sigma2 / (d2 + sigma2)).sum() / sigma_final ** 2 / len(d2)


def part_term(uv: dict[str, torch.Tensor], regions: dict[str, torch.Tensor], image_size: tuple[int, int],
              sigma: float, sigma_final: float, weight: float) -> torch.Tensor:
    """w · mean over regions of mean over a region's pixels p of ρ_σ(min_v ‖p − uv_v‖² / diagonal²)
    / σ_final²: every pixel of a parser's part region (a hand, the face) near the image of that
    body part. One-sided on purpose: a part hidden behind the trunk or under a sleeve has no
    pixels, and costs nothing. ρ_σ as in :func:`keypoint_term`. uv: {region: (V, 2) projected
    vertices of the part}; regions: {region: (N, 2) pixels}; image_size: (w, h)."""
    w, h = image_size
    terms = []
    for name, xy in regions.items():
        d2 = torch.cdist(xy, uv[name]).amin(1) ** 2 / (w ** 2 + h ** 2)
        terms.append((d2 * sigma ** 2 / (d2 + sigma ** 2)).mean())
    return weight * torch.stack(terms).mean() / sigma_final ** 2


def facing_term(root_rotvec: torch.Tensor, weight: float) -> torch.Tensor:
    """``weight`` · sin² of the body's turn about the camera's vertical: (3,) root axis-angle,
    the body's forward axis its rotation's third column."""
    f = roma.rotvec_to_rotmat(root_rotvec)[:, 2]
    return weight * f[0] ** 2 / (f[0] ** 2 + f[2] ** 2 + 1e-12)


def latent_term(z: torch.Tensor, centre: torch.Tensor, weight: float) -> torch.Tensor:
    """``weight`` · ‖z − centre‖² of one garment code."""
    return weight * ((z - centre) ** 2).sum()


def latent_pose_prior_term(prior, z: torch.Tensor, residual: torch.Tensor, w_latent: float,
                           w_residual: float) -> torch.Tensor:
    """The prior of θ = decode(z) ∘ δ: ``w_latent`` ‖z‖² + ``w_residual`` · the residual's cost."""
    return w_latent * (z ** 2).sum() + w_residual * prior.residual_cost(residual).sum()


def interpenetration(query, body_vertices: torch.Tensor, body_faces: torch.Tensor,
                     posed: dict[str, torch.Tensor], garment_faces: dict[str, torch.Tensor],
                     margin: float) -> torch.Tensor:
    """Σ over garments of the mean over their vertices of (100·relu(margin − d))² (cm²), d the
    signed distance to the posed body (negative inside).

    ``query``: a :class:`dig_models.geometry.mesh_queries.MeshQuery` of the body, updated to
    ``body_vertices``. The closest body point p and the inside/outside sign (winding number)
    are found without gradient; d = sign·‖x − p‖ is then differentiable w.r.t. the body
    vertices spanning p and the garment vertex x. Only vertices of the shell's outer sheet
    (posed normal along the body's outward normal) count: an inner-sheet vertex pushed out of
    the body moves the surface into the shell, thinning it through z until the garment vanishes."""
    from dig_models.geometry.mesh_queries import vertex_normals

    bv, bf = body_vertices, body_faces
    total = bv.new_zeros(())
    for name, v in posed.items():
        q = query.closest(v.detach(), max_dist=0.3, sign="winding")
        found = torch.from_numpy(q.face >= 0)
        face = torch.from_numpy(q.face).clamp_min(0)
        with torch.no_grad():
            bd = bv.detach()
            n_body = torch.linalg.cross(bd[bf[face, 1]] - bd[bf[face, 0]], bd[bf[face, 2]] - bd[bf[face, 0]])
            n_garment = vertex_normals(v.detach(), garment_faces[name])
            outer = (n_garment * n_body).sum(-1) > 0
        p = (torch.from_numpy(q.bary)[..., None] * bv[bf[face]]).sum(1)
        d = torch.from_numpy(q.sign) * ((v - p) ** 2).sum(-1).add(1e-12).sqrt()
        pen = torch.relu(margin - d) * (found & outer)
        total = total + (100.0 * pen).pow(2).mean()
    return total


def keypoint_sigma_schedule(c, stage: str, i: int, n_global: int, n_body: int) -> float:
    """The keypoint robustifier's scale at iteration ``i`` of ``stage`` for FitConfig ``c``:
    from ``keypoint_sigma_start`` geometrically down to ``keypoint_sigma`` over the ``global``
    and ``body`` stages (``n_global``, ``n_body`` iterations), constant after."""
    if c.keypoint_sigma_start <= 0 or stage not in ("global", "body"):
        return c.keypoint_sigma
    t = (i if stage == "global" else n_global + i) / max(1, n_global + n_body - 1)
    return c.keypoint_sigma_start * (c.keypoint_sigma / c.keypoint_sigma_start) ** t


def cosine_factor(i: int, n: int, final: float) -> float:
    """Step-size factor of iteration ``i`` of ``n``: a half cosine from 1 (first) to ``final`` (last)."""
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * i / max(1, n - 1)))
