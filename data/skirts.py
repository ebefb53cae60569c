"""Procedural skirts and dresses: the lofted surfaces that :func:`data.garments.make_garment` builds
for the ``skirt`` and ``dress`` families.

Skirts are no offset shell of the legs (that would be a pair of trousers): a skirt is a lofted tube
of its own from the waist down (:func:`skirt_profile`). Its cross-section at each height is the
convex hull of the body's torso-and-legs slab there, which bridges the legs as cloth does, held
at its widest going down (cloth falls from the hips), eased and flared with the distance below
the hip. A dress is the bodice of an upper garment (its shell and cut, made by data.garments, the
hem at the waist seam) with such a skirt lofted from its hem loop (:func:`dress_skirt`).

``params``, ``body`` and ``cfg`` are data.garments' ``GarmentParams``, ``CanonicalBody`` and
``GeneratorConfig``; this module does not import data.garments, which imports it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# the families made here; data.garments.FAMILIES puts skirts in the lower class, dresses in their own
SKIRT_FAMILIES = ("skirt",)
DRESS_FAMILIES = ("dress",)


def _mean_y(body: "CanonicalBody", *names: str) -> float:
    return float(np.mean([body.joints[n][1] for n in names]))


def waist_y(params: "GarmentParams", body: "CanonicalBody") -> float:
    """Height of a skirt's waist: between the pelvis and the spine joint, low rise (0) to high (1).

    On the mean body y ∈ [0.03, 0.16] m, the trousers' range; relative to the joints so that it
    follows a shaped body."""
    hips, spine = _mean_y(body, "Hips"), _mean_y(body, "Spine")
    return hips + (spine - hips) * (0.15 + 0.6 * params.waist_height)


def waist_seam_y(params: "GarmentParams", body: "CanonicalBody") -> float:
    """Height of a dress's waist seam, where the bodice's hem meets the skirt (mean body
    y ∈ [0.05, 0.12] m): below the wrists, so the bodice's hem cut crosses the torso alone."""
    hips, spine = _mean_y(body, "Hips"), _mean_y(body, "Spine")
    return hips + (spine - hips) * (0.25 + 0.3 * params.waist_height)


def hem_y(params: "GarmentParams", body: "CanonicalBody") -> float:
    """Height of a skirt's or dress's hem: ``skirt_length`` from mini (a skirt; 45 % of the way
    from hip to knee) or the knee (a dress) down to 8 cm above the ankle joint."""
    hip = _mean_y(body, "LeftUpLeg", "RightUpLeg")
    knee = _mean_y(body, "LeftLeg", "RightLeg")
    ankle = _mean_y(body, "LeftFoot", "RightFoot") + 0.08
    top = hip + 0.45 * (knee - hip) if params.family in SKIRT_FAMILIES else knee
    return top + (ankle - top) * params.skirt_length


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _hull_radius(points: np.ndarray, thetas: np.ndarray) -> np.ndarray:
    """(T,) distance from the origin to the boundary of the 2D convex hull of ``points`` (P, 2)
    along each direction (cos θ, sin θ); the origin must lie inside the hull."""
    from scipy.spatial import ConvexHull

    eq = ConvexHull(points).equations  # n·p + c ≤ 0 inside
    if (eq[:, 2] >= 0).any():
        raise RuntimeError("the skirt's axis lies outside the body's cross-section")
    u = np.stack([np.cos(thetas), np.sin(thetas)], 1)
    nu = u @ eq[:, :2].T  # (T, E)
    with np.errstate(divide="ignore"):
        t = np.where(nu > 1e-12, -eq[None, :, 2] / nu, np.inf)
    return t.min(1)


def _circular_filter(a: np.ndarray, half: int, op) -> np.ndarray:
    """``op`` (np.max or np.mean) over a window of 2·half + 1 bins along the last (periodic) axis."""
    return op(np.stack([np.roll(a, k, axis=-1) for k in range(-half, half + 1)]), axis=0)


def _row_filter(a: np.ndarray, half: int, op) -> np.ndarray:
    """``op`` over a window of 2·half + 1 rows along the first axis, clamped at the ends."""
    n = len(a)
    idx = np.clip(np.arange(n)[:, None] + np.arange(-half, half + 1)[None], 0, n - 1)
    return op(a[idx], axis=1)


@dataclass
class SkirtProfile:
    """A skirt's surface of revolution-like shape: radius around a vertical axis per height and angle.

    Attributes:
        ys: (K,) heights from the top (waist or waist seam) down to the hem, metres.
        thetas: (T,) angles in [0, 2π); a point at angle θ lies at axis + r·(cos θ, sin θ) in (x, z).
        radius: (K, T) the cloth's distance from the axis.
        axis: (2,) the vertical axis' (x, z).
        body_radius: (K, T) radius of the body's cross-section there (the dilated hull of torso and
            legs) that the cloth encloses.
    """

    ys: np.ndarray
    thetas: np.ndarray
    radius: np.ndarray
    axis: np.ndarray
    body_radius: np.ndarray

    def radius_at(self, k: int, theta: np.ndarray) -> np.ndarray:
        """(M,) radius of row ``k`` at angles ``theta`` (M,), periodic linear interpolation."""
        t = np.concatenate([self.thetas, [self.thetas[0] + 2 * np.pi]])
        r = np.concatenate([self.radius[k], self.radius[k, :1]])
        return np.interp(np.mod(theta, 2 * np.pi), t, r)

    def points(self, k: int, theta: np.ndarray) -> np.ndarray:
        """(M, 3) the cloth's points of row ``k`` at angles ``theta``."""
        r = self.radius_at(k, theta)
        return np.stack([self.axis[0] + r * np.cos(theta), np.full_like(r, self.ys[k]),
                         self.axis[1] + r * np.sin(theta)], 1)


def skirt_profile(params: "GarmentParams", body: "CanonicalBody", y_top: float, y_hem: float,
                  cfg: "GeneratorConfig") -> SkirtProfile:
    """The cross-sections of a skirt (or a dress's skirt) from ``y_top`` down to ``y_hem``.

    At each height the body's torso-and-legs slab (arms, hands, head and feet left out) gives a
    convex hull, dilated by ±1.5 cm in height so the cloth clears the slopes above and below. The
    pencil profile (``flare`` 0) follows that hull; from ``flare`` 0.15 on the hull is held at its
    widest going down, as cloth falls from the hips. Then ``gap`` plus the ease (``looseness``;
    none in a skirt's waist band, blended in over 3 cm below it) and the flare, extra radius
    (0.35·d + 0.35·d²)·(flare − 0.15)/0.85 at d metres below the hip, softly capped so the cloth
    stays within ``cfg.skirt_max_radius`` of the axis (the lower class's canonical cube).
    """
    J = body.joints
    pts = body.torso_and_legs()
    dy = cfg.edge_length
    ys = np.linspace(y_top, y_hem, max(int(np.ceil((y_top - y_hem) / dy)) + 1, 3))
    hip = _mean_y(body, "LeftUpLeg", "RightUpLeg")
    knee = _mean_y(body, "LeftLeg", "RightLeg")
    y_flare = hip - 0.15 * (hip - knee)  # the widest of the hips, where a skirt starts to flare
    slab = pts[np.abs(pts[:, 1] - hip) < 0.02]
    # the axis: between the hip joints, halfway between the front and the back of the hips
    axis = np.array([0.5 * (J["LeftUpLeg"][0] + J["RightUpLeg"][0]), slab[:, 2].min() + 0.5 * np.ptp(slab[:, 2])])
    thetas = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    half_slab = 0.5 * abs(ys[1] - ys[0]) + 0.01
    H = np.zeros((len(ys), len(thetas)))
    for k, y in enumerate(ys):
        sel = pts[np.abs(pts[:, 1] - y) < half_slab][:, [0, 2]] - axis
        if len(sel) < 8:
            raise RuntimeError(f"no body cross-section at y = {y:.3f} m for the skirt")
        H[k] = _hull_radius(sel, thetas)
    rows = int(np.ceil(0.015 / abs(ys[1] - ys[0])))
    H = _row_filter(_circular_filter(_row_filter(H, rows, np.max), 2, np.max), 1, np.mean)
    H = _circular_filter(H, 2, np.mean)
    hanging = np.maximum.accumulate(H, axis=0)
    base = H + min(params.flare / 0.15, 1.0) * (hanging - H)
    if params.family in SKIRT_FAMILIES:
        band = 0.02 + 0.04 * params.waist_band
        ease = params.looseness * _smoothstep((y_top - band - ys) / 0.03)
    else:
        ease = np.full_like(ys, params.looseness)
    r0 = base + params.gap + ease[:, None]
    d = np.maximum(y_flare - ys, 0.0)[:, None]
    extra = max(params.flare - 0.15, 0.0) / 0.85 * (0.35 * d + 0.35 * d * d) * np.ones_like(r0)
    room = np.maximum(cfg.skirt_max_radius - r0, 0.0)
    k = 0.02  # soft minimum: the hem's width levels off instead of kinking at the cap
    soft = -k * np.logaddexp(-extra / k, -room / k)
    return SkirtProfile(ys=ys, thetas=thetas, radius=r0 + np.maximum(soft, 0.0), axis=axis, body_radius=H)


def _strip_faces(idx: np.ndarray) -> np.ndarray:
    """Triangles joining consecutive rows of an index grid (K, M), each row a closed ring."""
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = np.roll(idx[1:], -1, axis=1), idx[1:]
    return np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])


def _orient_outward(v: np.ndarray, f: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """``f`` (a lofted tube around the vertical axis at (x, z) = ``axis``), flipped if it faces the axis."""
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    radial = tri.mean(1) - np.array([axis[0], 0.0, axis[1]])
    radial[:, 1] = 0.0
    return f if np.einsum("ij,ij->i", n, radial).mean() > 0 else f[:, ::-1].copy()


def skirt_mesh(params: "GarmentParams", body: "CanonicalBody", cfg: "GeneratorConfig") -> tuple[np.ndarray, np.ndarray]:
    """A skirt lofted from the waist to the hem: rows of the profile at even angles, open at both ends."""
    prof = skirt_profile(params, body, waist_y(params, body), hem_y(params, body), cfg)
    m = int(np.ceil(2 * np.pi * prof.radius.mean() / cfg.edge_length))
    theta = np.linspace(0, 2 * np.pi, m, endpoint=False)
    v = np.concatenate([prof.points(k, theta) for k in range(len(prof.ys))])
    f = _strip_faces(np.arange(len(v)).reshape(len(prof.ys), m))
    return v, _orient_outward(v, f, prof.axis)


def dress_skirt(v: np.ndarray, loops: list[np.ndarray], params: "GarmentParams", body: "CanonicalBody",
                cfg: "GeneratorConfig") -> tuple[np.ndarray, np.ndarray]:
    """A dress's skirt lofted from its bodice's hem loop, sharing the seam's vertices.

    Args:
        v: (N, 3) the bodice's vertices (cut at the waist seam, :func:`waist_seam_y`).
        loops: the bodice's boundary loops (data.garments.boundary_loops); the one nearest the
            waist seam's height is the seam.
    Returns:
        (N + M, 3) the bodice's vertices then the skirt's rows, and the skirt's faces (S, 3),
        oriented outward, to be appended to the bodice's.
    """
    seam_y = waist_seam_y(params, body)
    seam = min(loops, key=lambda lp: abs(v[lp, 1].mean() - seam_y))
    if np.abs(v[seam, 1] - seam_y).max() > 0.5 * cfg.edge_length:  # _cut's snapping moves it by mm
        raise RuntimeError(f"dress {params}: the bodice's hem is not the waist seam at y = {seam_y:.3f}")
    prof = skirt_profile(params, body, seam_y, hem_y(params, body), cfg)
    rel = v[seam][:, [0, 2]] - prof.axis
    theta = np.arctan2(rel[:, 1], rel[:, 0])
    order = np.argsort(theta)
    # the seam must go once around the axis: its loop order is its angular order (either way round)
    steps = np.diff(np.concatenate([order, order[:1]])) % len(seam)
    if not ((steps == 1).all() or (steps == len(seam) - 1).all()):
        raise RuntimeError(f"dress {params}: the waist seam is not star-shaped around the skirt's axis")
    theta, r_seam = theta[order], np.linalg.norm(rel[order], axis=1)
    rows, idx = [], [seam[order]]
    for k in range(1, len(prof.ys)):
        # from the seam's own radius to the skirt's profile over the first 4 cm
        w = _smoothstep((seam_y - prof.ys[k]) / 0.04)
        r = r_seam + w * (prof.radius_at(k, theta) - r_seam)
        rows.append(np.stack([prof.axis[0] + r * np.cos(theta), np.full_like(r, prof.ys[k]),
                              prof.axis[1] + r * np.sin(theta)], 1))
        idx.append(len(v) + (k - 1) * len(theta) + np.arange(len(theta)))
    skirt_f = _strip_faces(np.stack(idx))
    v = np.concatenate([v] + rows)
    return v, _orient_outward(v, skirt_f, prof.axis)
