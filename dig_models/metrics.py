"""Evaluation metrics of the paper (Section 4), each defined once: here, IR with the mesh queries
(:func:`dig_models.geometry.mesh_queries.interpenetration_ratio`, imported here).

| metric | function | unit |
|---|---|---|
| Chamfer distance, CD | :func:`chamfer_distance` | m² (tables print ×10⁻⁴) |
| Euclidean distance, ED | :func:`euclidean_distance` | mm |
| normal consistency, NC | :func:`normal_consistency` | % |
| interpenetration ratio, IR | :func:`interpenetration_ratio` | % of garment area inside the body |
| body mean vertex error, MVE | :func:`mean_vertex_error` | mm |

CD and NC compare two surfaces through points sampled uniformly on each (seeded);
ED and MVE compare meshes of the same topology vertex by vertex.
"""
from __future__ import annotations

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from dig_models.geometry.mesh_queries import interpenetration_ratio  # noqa: F401 (IR: defined with its body queries)

DEFAULT_SAMPLES = 30_000


def _np(a) -> np.ndarray:
    return a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)


def sample_surface(vertices, faces, count: int = DEFAULT_SAMPLES, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``count`` area-uniform points on a mesh and their face normals: (count, 3) each."""
    mesh = trimesh.Trimesh(_np(vertices), _np(faces), process=False)
    if mesh.area <= 0:
        raise ValueError("cannot sample a mesh of zero area")
    pts, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(pts), np.asarray(mesh.face_normals[face])


def chamfer_distance(a_vertices, a_faces, b_vertices, b_faces, count: int = DEFAULT_SAMPLES, seed: int = 0) -> float:
    """Symmetric Chamfer distance (m²): mean squared nearest-neighbour distance of
    ``count`` samples of each surface to the other's samples, the two directions summed."""
    pa, _ = sample_surface(a_vertices, a_faces, count, seed)
    pb, _ = sample_surface(b_vertices, b_faces, count, seed + 1)
    da, _ = cKDTree(pb).query(pa)
    db, _ = cKDTree(pa).query(pb)
    return float((da ** 2).mean() + (db ** 2).mean())


def normal_consistency(a_vertices, a_faces, b_vertices, b_faces, count: int = DEFAULT_SAMPLES, seed: int = 0) -> float:
    """Normal consistency (%): mean |n_a · n_b| between each sample and its nearest
    neighbour on the other surface, averaged over both directions (as in MeshUDF,
    Guillard et al. 2022; unsigned, so inflated shells and open surfaces compare)."""
    pa, na = sample_surface(a_vertices, a_faces, count, seed)
    pb, nb = sample_surface(b_vertices, b_faces, count, seed + 1)
    _, ia = cKDTree(pb).query(pa)
    _, ib = cKDTree(pa).query(pb)
    ca = np.abs((na * nb[ia]).sum(1)).mean()
    cb = np.abs((nb * na[ib]).sum(1)).mean()
    return float(50.0 * (ca + cb))


def euclidean_distance(pred_vertices, gt_vertices) -> float:
    """ED (mm): mean per-vertex distance between two (V, 3) arrays in metres, same topology."""
    p, g = _np(pred_vertices), _np(gt_vertices)
    if p.shape != g.shape:
        raise ValueError(f"ED needs meshes of one topology: {p.shape} vs {g.shape}")
    return float(1000.0 * np.linalg.norm(p - g, axis=-1).mean())


def mean_vertex_error(pred_body_vertices, gt_body_vertices, centred: bool = False) -> float:
    """Body MVE (mm): the same measure as ED, on body vertices.

    ``centred``: both bodies translated to their vertex centroid first — the error of shape and
    pose alone, without the placement (from one image, depth and size trade off)."""
    if centred:
        a, b = _np(pred_body_vertices).astype(np.float64), _np(gt_body_vertices).astype(np.float64)
        return euclidean_distance(a - a.mean(0), b - b.mean(0))
    return euclidean_distance(pred_body_vertices, gt_body_vertices)
