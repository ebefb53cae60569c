"""Closest-point, distance and inside/outside queries on triangle meshes, with warp.

One :class:`MeshQuery` wraps a ``wp.Mesh`` (a BVH over the triangles) on the CPU; it answers
batched queries for millions of points per second and is refit in place when the vertices move
(a posed body). It is the single place where the project turns a mesh into a distance field:
the SDF pre-processing, the skinning targets, and the body SDF of the losses and metrics
(L_interp, L_order, IR) all use it.

Sign convention everywhere: **negative inside**, positive outside (trimesh's ``signed_distance``
is the opposite; do not mix them).

Barycentric convention: ``bary[:, k]`` weighs ``faces[face, k]``; warp returns (u, v) with
p = u·v0 + v·v1 + (1 − u − v)·v2, which :meth:`MeshQuery.closest` turns into (u, v, 1 − u − v).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dig_models.warp_setup import quiet_warp

wp = quiet_warp()

_FAR = 1.0e6  # "no distance limit" for the BVH queries (metres or normalised units alike)


@wp.kernel
def _closest_no_sign(mesh: wp.uint64, pts: wp.array(dtype=wp.vec3), max_dist: float,
                     face: wp.array(dtype=wp.int32), u: wp.array(dtype=float), v: wp.array(dtype=float)):
    i = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, pts[i], max_dist)
    if q.result:
        face[i] = q.face
        u[i] = q.u
        v[i] = q.v
    else:
        face[i] = -1


@wp.kernel
def _closest_winding(mesh: wp.uint64, pts: wp.array(dtype=wp.vec3), max_dist: float,
                     face: wp.array(dtype=wp.int32), u: wp.array(dtype=float), v: wp.array(dtype=float),
                     sign: wp.array(dtype=float)):
    i = wp.tid()
    q = wp.mesh_query_point_sign_winding_number(mesh, pts[i], max_dist)
    if q.result:
        face[i] = q.face
        u[i] = q.u
        v[i] = q.v
        sign[i] = q.sign
    else:
        face[i] = -1


@wp.kernel
def _closest_normal(mesh: wp.uint64, pts: wp.array(dtype=wp.vec3), max_dist: float,
                    face: wp.array(dtype=wp.int32), u: wp.array(dtype=float), v: wp.array(dtype=float),
                    sign: wp.array(dtype=float)):
    i = wp.tid()
    q = wp.mesh_query_point_sign_normal(mesh, pts[i], max_dist)
    if q.result:
        face[i] = q.face
        u[i] = q.u
        v[i] = q.v
        sign[i] = q.sign
    else:
        face[i] = -1


@wp.kernel
def _ray_blocked(mesh: wp.uint64, origin: wp.vec3, pts: wp.array(dtype=wp.vec3), gap: float,
                 blocked: wp.array(dtype=wp.int32)):
    i = wp.tid()
    d = pts[i] - origin
    length = wp.length(d)
    blocked[i] = 0
    if length > gap:
        if wp.mesh_query_ray_anyhit(mesh, origin, d / length, length - gap):
            blocked[i] = 1


@dataclass(frozen=True)
class ClosestPoints:
    """Result of :meth:`MeshQuery.closest` for N query points (numpy arrays).

    Attributes:
        distance: (N,) float32 unsigned distance to the closest surface point.
        face: (N,) int64 closest face (−1 where nothing was found within ``max_dist``).
        bary: (N, 3) float32 barycentric weights of the closest point over ``faces[face]``.
        point: (N, 3) float32 the closest surface point.
        sign: (N,) float32 −1 inside / +1 outside, or None when no sign was asked for.
    """

    distance: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    point: np.ndarray
    sign: np.ndarray | None = None


def _as_points(points, name: str = "points") -> np.ndarray:
    if hasattr(points, "detach"):  # torch
        points = points.detach().cpu().numpy()
    p = np.ascontiguousarray(np.asarray(points, dtype=np.float32))
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {p.shape}")
    return p


class MeshQuery:
    """Batched queries against one triangle mesh.

    Args:
        vertices: (V, 3) float positions.
        faces: (F, 3) int triangles.
        winding_number: build the winding-number hierarchy so that ``sign='winding'`` is exact
            for watertight meshes and robust for slightly broken ones. (Default: True)

    Sign modes: ``'winding'`` (robust, slower) or ``'normal'`` (angle-weighted pseudo-normal,
    fast, needs a clean watertight mesh).
    """

    def __init__(self, vertices, faces, winding_number: bool = True):
        v = _as_points(vertices, "vertices")
        f = np.asarray(faces.detach().cpu().numpy() if hasattr(faces, "detach") else faces)
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"faces must be (F, 3) with F > 0, got {f.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"faces index vertices 0..{len(v) - 1}, got range {f.min()}..{f.max()}")
        self.faces = np.ascontiguousarray(f, dtype=np.int64)
        self.vertices = v
        self._points = wp.array(v, dtype=wp.vec3, device="cpu")
        self._indices = wp.array(self.faces.astype(np.int32).ravel(), dtype=wp.int32, device="cpu")
        self.winding_number = bool(winding_number)
        self.mesh = wp.Mesh(points=self._points, indices=self._indices, support_winding_number=self.winding_number)

    def update(self, vertices) -> None:
        """Move the vertices (same topology) and refit the BVH, e.g. for a posed body."""
        v = _as_points(vertices, "vertices")
        if v.shape != self.vertices.shape:
            raise ValueError(f"update needs {self.vertices.shape} vertices, got {v.shape}")
        self.vertices = v
        self._points.assign(v)
        self.mesh.refit()

    def closest(self, points, max_dist: float = _FAR, sign: str | None = None) -> ClosestPoints:
        """Closest surface point of each query point.

        Args:
            points: (N, 3) query points (numpy or torch).
            max_dist: ignore surface farther than this (faster near-surface queries).
            sign: None, ``'winding'`` or ``'normal'``: also classify inside/outside.
        """
        p = _as_points(points)
        n = len(p)
        pts = wp.array(p, dtype=wp.vec3, device="cpu")
        face = wp.zeros(n, dtype=wp.int32, device="cpu")
        u = wp.zeros(n, dtype=float, device="cpu")
        v = wp.zeros(n, dtype=float, device="cpu")
        s = None
        if n:
            if sign is None:
                wp.launch(_closest_no_sign, dim=n, inputs=[self.mesh.id, pts, float(max_dist)], outputs=[face, u, v], device="cpu")
            elif sign in ("winding", "normal"):
                s = wp.zeros(n, dtype=float, device="cpu")
                kernel = _closest_winding if sign == "winding" else _closest_normal
                wp.launch(kernel, dim=n, inputs=[self.mesh.id, pts, float(max_dist)], outputs=[face, u, v, s], device="cpu")
            else:
                raise ValueError(f"sign must be None, 'winding' or 'normal', got {sign!r}")
        face = face.numpy().astype(np.int64)
        uu, vv = u.numpy(), v.numpy()
        bary = np.stack([uu, vv, 1.0 - uu - vv], axis=1).astype(np.float32)
        found = face >= 0
        tri = self.vertices[self.faces[np.where(found, face, 0)]]  # (N, 3, 3)
        point = np.einsum("nk,nkd->nd", bary, tri).astype(np.float32)
        dist = np.linalg.norm(p - point, axis=1).astype(np.float32)
        dist[~found] = np.inf
        point[~found] = np.nan
        if s is not None:
            s = np.where(s.numpy() < 0, -1.0, 1.0).astype(np.float32)
        return ClosestPoints(distance=dist, face=face, bary=bary, point=point, sign=s)

    def unsigned_distance(self, points, max_dist: float = _FAR) -> np.ndarray:
        """(N,) float32 distance to the surface (``inf`` beyond ``max_dist``)."""
        return self.closest(points, max_dist).distance

    def signed_distance(self, points, sign: str = "winding") -> np.ndarray:
        """(N,) float32 signed distance, negative inside."""
        c = self.closest(points, sign=sign)
        return c.distance * c.sign

    def contains(self, points, sign: str = "winding") -> np.ndarray:
        """(N,) bool: strictly inside the (closed) mesh."""
        return self.closest(points, sign=sign).sign < 0

    def occluded(self, points, origin=(0.0, 0.0, 0.0), gap: float = 1e-4) -> np.ndarray:
        """(N,) bool: the segment from ``origin`` (a camera centre) to the point crosses the
        mesh, i.e. the mesh hides the point from there; hits within ``gap`` of the point
        do not count (a point on the surface is seen)."""
        p = _as_points(points)
        out = wp.zeros(len(p), dtype=wp.int32, device="cpu")
        if len(p):
            wp.launch(_ray_blocked, dim=len(p), inputs=[self.mesh.id, wp.vec3(*map(float, origin)),
                                                        wp.array(p, dtype=wp.vec3, device="cpu"), float(gap)],
                      outputs=[out], device="cpu")
        return out.numpy().astype(bool)

    def signed_distance_torch(self, points, sign: str = "winding"):
        """Differentiable signed distance of torch points: (N,) tensor, negative inside.

        The closest point and the sign are found without gradient; the distance is then
        ``sign·‖x − c‖``, whose gradient is the exact SDF gradient ±(x − c)/‖x − c‖ almost
        everywhere (what L_interp / L_order need).
        """
        import torch

        c = self.closest(points, sign=sign)
        closest = torch.as_tensor(c.point, dtype=points.dtype, device=points.device)
        s = torch.as_tensor(c.sign, dtype=points.dtype, device=points.device)
        return s * torch.linalg.norm(points - closest, dim=-1)


def vertex_normals(vertices, faces):
    """(V, 3) unit area-weighted vertex normals (outward for an outward-oriented mesh; 0 at
    unused vertices): float32 numpy for numpy input; for torch input a torch tensor of the
    vertices' dtype and device (differentiable)."""
    if hasattr(vertices, "detach"):  # torch
        import torch

        faces = torch.as_tensor(faces, dtype=torch.long, device=vertices.device)
        tri = vertices[faces]
        fn = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])   # length = 2·area
        vn = torch.zeros_like(vertices).index_add(0, faces.reshape(-1), fn.repeat_interleave(3, 0))
        return torch.nn.functional.normalize(vn, dim=-1)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2·area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return n.astype(np.float32)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) float64 triangle areas."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def interpenetration_ratio(vertices, faces, body, body_faces=None, sign: str = "winding") -> float:
    """IR (paper Sec. 4): area of the garment faces inside the body ÷ all garment area, in %.

    A face counts as inside when its centroid has a negative body SDF. The project's one IR
    (:mod:`dig_models.metrics` lists it with the other metrics).

    Args:
        vertices: (V, 3) garment vertices (numpy or torch), in the body's frame and units.
        faces: (F, 3) garment triangles.
        body: a :class:`MeshQuery` of the (watertight) body, or its (V_B, 3) vertices.
        body_faces: (F_B, 3) body triangles, when ``body`` is vertices.
    """
    if isinstance(body, MeshQuery) != (body_faces is None):
        raise TypeError("interpenetration_ratio: pass a MeshQuery of the body, or its vertices and body_faces")
    if body_faces is not None:
        body = MeshQuery(body, body_faces)
    v = np.asarray(vertices.detach().cpu().numpy() if hasattr(vertices, "detach") else vertices, dtype=np.float64)
    f = np.asarray(faces.detach().cpu().numpy() if hasattr(faces, "detach") else faces, dtype=np.int64)
    area = face_areas(v, f)
    total = area.sum()
    if total <= 0:
        raise ValueError("interpenetration_ratio: the garment has zero area")
    inside = body.contains(v[f].mean(axis=1), sign=sign)
    return float(100.0 * area[inside].sum() / total)
