"""Skinning-weight targets w̄(x) for points near a garment (paper Sec. 3.2, Eq. 8).

For a canonical point x at distance d(x) from the canonical body,

    w̄(x) = 1/N Σ_n b(c(p_n)),    p_n ~ N(x, d(x)² I),  N = 1000,

where c(p) is the closest body surface point to p and b(·) ∈ R^{N_B} its barycentric weights
over the body *vertices* (three non-zeros). Rows sum to 1; for a point on the body (d = 0) it is
that point's barycentric weights. The skinning MLP w(x) is trained with a KL loss to w̄(x), and
𝒲(x) = w(x)·𝒲 gives joint weights from the body's per-vertex skinning weights 𝒲 (V, J).

Storage is sparse: the ``top_k`` largest entries of each row, renormalised to sum to 1. The
exact joint weights w̄(x)·𝒲 (from the dense row, before truncation) are stored too.

All queries are batched: ``chunk`` points × N samples go to warp in one launch, and the rows are
accumulated with one ``bincount`` over (point, body vertex) keys.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from dig_models.geometry.mesh_queries import MeshQuery


@dataclass(frozen=True)
class SkinTargetConfig:
    """Settings of the skinning targets; lengths in metres.

    Attributes:
        n_samples: N, Gaussian samples per point. (Default: 1000, the paper's)
        top_k: stored body vertices per point. (Default: 24)
        n_template: garment template vertices used as points (a random subset when the
            template has more). (Default: 5000)
        n_surface: points on the pre-processed shell M_clean. (Default: 3000)
        n_near: points near M_clean, Gaussian σ = ``near_sigma``. (Default: 3000; with the
            template's ~4k vertices a garment gets ~10k points, whose N = 1000 closest-point
            queries each are most of `dig data preprocess`'s time)
        near_sigma: (Default: 0.02)
        chunk: points per batched query. (Default: 256)
        seed: (Default: 0)
    """

    n_samples: int = 1000
    top_k: int = 24
    n_template: int = 5000
    n_surface: int = 3000
    n_near: int = 3000
    near_sigma: float = 0.02
    chunk: int = 256
    seed: int = 0


def skinning_targets(points, body: MeshQuery, n_samples: int = 1000, top_k: int = 24, chunk: int = 256,
                     seed: int = 0, body_skinning_weights: np.ndarray | None = None,
                     progress: bool = False) -> dict:
    """w̄(x) of each point, stored as its top-k body vertices.

    Args:
        points: (P, 3) canonical points, same frame and units as ``body``.
        body: query structure of the canonical body (its vertices index w̄'s columns).
        n_samples: N Gaussian samples per point.
        top_k: entries kept per row.
        chunk: points per batched query (memory ~ chunk·V floats).
        seed: RNG seed.
        body_skinning_weights: optional (V, J) 𝒲; adds ``joint_weights`` (P, J) = w̄·𝒲.
        progress: show a tqdm bar.
    Returns:
        dict with ``indices`` (P, k) int32, ``weights`` (P, k) float32 (rows sum to 1, sorted
        descending), ``distance`` (P,) float32 d(x, body), and optionally ``joint_weights``.
    """
    x = np.asarray(points, dtype=np.float32)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"points must be (P, 3), got {x.shape}")
    nv = len(body.vertices)
    k = min(int(top_k), nv)
    rng = np.random.default_rng(seed)
    dist = body.unsigned_distance(x)
    idx_out = np.zeros((len(x), k), np.int32)
    w_out = np.zeros((len(x), k), np.float32)
    jw = None if body_skinning_weights is None else np.zeros((len(x), body_skinning_weights.shape[1]), np.float32)
    for s in tqdm(range(0, len(x), chunk), desc="skinning targets", unit="chunk", disable=not progress, leave=False):
        xc, dc = x[s:s + chunk], dist[s:s + chunk]
        c = len(xc)
        p = xc[:, None, :] + dc[:, None, None] * rng.standard_normal((c, n_samples, 3), dtype=np.float32)
        q = body.closest(p.reshape(-1, 3))
        if (q.face < 0).any():
            raise RuntimeError("skinning_targets: a body closest-point query found no face")
        vid = body.faces[q.face]  # (c·N, 3)
        rows = np.repeat(np.arange(c), n_samples * 3)
        dense = np.bincount(rows * nv + vid.ravel(), weights=q.bary.ravel().astype(np.float64), minlength=c * nv)
        dense = dense.reshape(c, nv) / n_samples
        top = np.argpartition(-dense, k - 1, axis=1)[:, :k]
        tw = np.take_along_axis(dense, top, axis=1)
        order = np.argsort(-tw, axis=1)
        top, tw = np.take_along_axis(top, order, axis=1), np.take_along_axis(tw, order, axis=1)
        idx_out[s:s + c] = top
        w_out[s:s + c] = tw / tw.sum(axis=1, keepdims=True)
        if jw is not None:
            jw[s:s + c] = dense @ body_skinning_weights
    out = {"indices": idx_out, "weights": w_out, "distance": dist.astype(np.float32)}
    if jw is not None:
        out["joint_weights"] = jw
    return out


def garment_skin_points(template_vertices: np.ndarray, shell_vertices: np.ndarray, shell_faces: np.ndarray,
                        cfg: SkinTargetConfig = SkinTargetConfig()) -> tuple[np.ndarray, dict]:
    """The points near a garment that get targets: template vertices, points on M_clean and
    points around it (all canonical metres).

    Returns:
        (P, 3) float32 points and a dict of the counts ``n_template``, ``n_surface``, ``n_near``
        (the points come in that order).
    """
    import trimesh

    rng = np.random.default_rng(cfg.seed)
    tv = np.asarray(template_vertices, dtype=np.float32)
    if len(tv) > cfg.n_template:
        tv = tv[np.sort(rng.choice(len(tv), cfg.n_template, replace=False))]
    shell = trimesh.Trimesh(shell_vertices, shell_faces, process=False)
    on, _ = trimesh.sample.sample_surface(shell, cfg.n_surface + cfg.n_near, seed=cfg.seed)
    surf = on[: cfg.n_surface]
    near = on[cfg.n_surface:] + rng.normal(scale=cfg.near_sigma, size=(cfg.n_near, 3))
    pts = np.concatenate([tv, surf, near]).astype(np.float32)
    return pts, {"n_template": len(tv), "n_surface": cfg.n_surface, "n_near": cfg.n_near}
