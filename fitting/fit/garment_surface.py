"""Garment surfaces while fitting: marching cubes of f(·, z), the vertices' dependence on z
between re-extractions, and the cached skinning inputs of the learned draping.

Garments are re-extracted every ``reextract_every`` iterations of the garment stage; between
re-extractions the vertices carry ∂x/∂z = −n ∂f/∂z (:func:`dig_models.meshing.differentiable_surface`)
and follow z to first order, x − n (f(x, z) − f(x, z_e)) (``surface_tracking``), and the
skinning inputs of each point are cached (:class:`dig_models.skinning.DrapeInputs`), so an
iteration costs one body pass, one render and its backward, and one SDF pass over the garment
vertices.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from dig_models.garment_space import denormalize, normalize
from dig_models.meshing import MeshingConfig, differentiable_surface
from dig_models.skinning import DrapeInputs, closest_vertex_inputs
from fitting.fit.state import GarmentState

REUSE_DISTANCE = 0.01  # metres: skinning inputs are reused within this distance (GarmentSurfaces._skinning_inputs)


class _LazySurface(torch.autograd.Function):
    """x̃ = x − n (f(x, z) − stopgrad f(x, z)) with f evaluated in the backward pass only,
    and only at the vertices whose incoming gradient is non-zero.

    The value of x̃ is x, so the forward pass needs no SDF evaluation. The mask loss's
    gradient reaches only the vertices of sampled silhouette edges (projective sampling),
    a small fraction of a garment's vertices, so the backward pass evaluates f and ∂f/∂z
    there only; the result is the gradient of :func:`dig_models.meshing.differentiable_surface`.
    """

    @staticmethod
    def forward(ctx, z, x, n, sdf, timing):
        ctx.sdf, ctx.timing = sdf, timing
        ctx.save_for_backward(z, x, n)
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        t = time.perf_counter()
        z, x, n = ctx.saved_tensors
        df = -(grad * n).sum(-1)  # ∂L/∂f at each vertex
        keep = df != 0
        gz = torch.zeros_like(z)
        if bool(keep.any()):
            with torch.enable_grad():
                zz = z.detach().requires_grad_(True)
                f = ctx.sdf(x[keep], zz)
                (gz,) = torch.autograd.grad(f, zz, grad_outputs=df[keep])
        if ctx.timing is not None:
            ctx.timing["sdf"] = ctx.timing.get("sdf", 0.0) + time.perf_counter() - t
            ctx.timing["sdf_points"] = ctx.timing.get("sdf_points", 0) + int(keep.sum())
        ctx.sdf = ctx.timing = None
        return gz, None, None, None, None


def lazy_surface(sdf, x: torch.Tensor, z: torch.Tensor, normals: torch.Tensor,
                 timing: dict | None = None) -> torch.Tensor:
    """(V, 3) vertices equal to ``x`` carrying ∂x/∂z = −n ∂f/∂z, f evaluated lazily (see :class:`_LazySurface`).

    Args:
        sdf: f(x, z); x: (V, 3) surface points (normalised space); z: (D,) latent;
        normals: (V, 3) ∇f at x (normalised here).
        timing: optional dict; the backward pass adds its seconds to ``timing['sdf']`` and
            the number of points it evaluated to ``timing['sdf_points']``.
    """
    return _LazySurface.apply(z, x.detach(), torch.nn.functional.normalize(normals.detach(), dim=-1), sdf, timing)




class GarmentSurfaces:
    """The :class:`fitting.fit.Fitter` methods that extract and track garment surfaces. They read
    the fitter's ``config``, ``body``, ``meshing`` (final), ``fit_meshing`` (re-extractions),
    ``_extraction_threads`` and ``timing``."""

    def _extract(self, g: GarmentState, decimate: bool = True) -> None:
        """Marching cubes of f(·, z) (decimated unless ``decimate`` is False) and the per-vertex caches,
        on ``extraction_threads`` torch threads (large batched MLP evaluations, unlike the loop's)."""
        threads = torch.get_num_threads()
        torch.set_num_threads(self._extraction_threads)
        try:
            self._extract_now(g, decimate)
        finally:
            torch.set_num_threads(threads)

    def _extract_now(self, g: GarmentState, decimate: bool) -> None:
        t = time.perf_counter()
        mesh = g.model.canonical_mesh(g.z, self.fit_meshing if decimate else self.meshing)
        if decimate and mesh.faces.shape[0] > self.config.max_garment_faces:
            v, f = decimate_mesh(mesh.vertices, mesh.faces, self.config.max_garment_faces)
            mesh = type(mesh)(v, f, mesh.evaluated)
        self.timing["marching_cubes"] += time.perf_counter() - t
        if mesh.vertices.shape[0] == 0:
            g.vertices, g.faces, g.inputs = None, None, None
            return
        t = time.perf_counter()
        xn = normalize(mesh.vertices, g.model.garment_class)
        f0, grad = g.model.sdf.value_and_normal(xn, g.z.detach())
        with torch.no_grad():
            g.inputs = self._skinning_inputs(g, mesh.vertices)
        self.timing["skinning_mlps"] += time.perf_counter() - t
        g.vertices, g.faces, g.normals_n = mesh.vertices, mesh.faces, grad.detach()
        g.f_extracted = f0.detach().reshape(-1)
        g.extractions += 1

    def _skinning_inputs(self, g: GarmentState, points: torch.Tensor) -> DrapeInputs:
        """Skinning inputs at new marching-cubes vertices, reusing earlier evaluations.

        w(x) and M(x) are smooth and the surface moves little between re-extractions, so a
        vertex within ``REUSE_DISTANCE`` of a point already evaluated takes that point's
        values; only the others go through the MLPs (the 13,718-way softmax is the costliest
        step of an extraction).
        """
        from scipy.spatial import cKDTree

        if g.model.skinning is None:
            return closest_vertex_inputs(self.body, points)
        sk = g.model.skinning
        if g.cache is None:
            g.cache = sk.prepare(self.body, points, top_k=self.config.top_k)
            g.evaluated_points += points.shape[0]
            return g.cache
        dist, idx = cKDTree(g.cache.points[0].numpy()).query(points.numpy())
        new = torch.from_numpy(dist > REUSE_DISTANCE)
        if new.any():
            fresh = sk.prepare(self.body, points[new], top_k=self.config.top_k)
            g.evaluated_points += int(new.sum())
            base = g.cache.points.shape[1]
            c = g.cache
            g.cache = DrapeInputs(
                torch.cat([c.points, fresh.points], 1), torch.cat([c.skin_weights, fresh.skin_weights]),
                torch.cat([c.top_index, fresh.top_index]), torch.cat([c.top_weight, fresh.top_weight]),
                None if c.pose_matrices is None else torch.cat([c.pose_matrices, fresh.pose_matrices], 1))
            idx = torch.from_numpy(idx)
            idx[new] = base + torch.arange(int(new.sum()))
        else:
            idx = torch.from_numpy(idx)
        c = g.cache
        return DrapeInputs(points[None], c.skin_weights[idx], c.top_index[idx], c.top_weight[idx],
                           None if c.pose_matrices is None else c.pose_matrices[:, idx])

    def _garment_points(self, g: GarmentState, with_latent_grad: bool) -> torch.Tensor:
        """(1, V, 3) canonical vertices; with ∂x/∂z when the latent is optimised."""
        if not with_latent_grad:
            return g.vertices[None]
        t = time.perf_counter()
        xn = normalize(g.vertices, g.model.garment_class)
        if self.config.surface_tracking:
            n = torch.nn.functional.normalize(g.normals_n, dim=-1)
            xs = xn - n * (g.model.sdf(xn, g.z).reshape(-1) - g.f_extracted)[:, None]
        elif self.config.lazy_sdf:
            xs = lazy_surface(g.model.sdf, xn, g.z, g.normals_n, self.timing)
        else:
            xs = differentiable_surface(xn, g.model.sdf(xn, g.z), g.normals_n)
        self.timing["sdf"] += time.perf_counter() - t
        return denormalize(xs, g.model.garment_class)[None]


def decimate_mesh(vertices: torch.Tensor, faces: torch.Tensor, max_faces: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Quadric decimation (fast-simplification) to at most ``max_faces`` faces."""
    nf = faces.shape[0]
    if nf <= max_faces:
        return vertices, faces
    import fast_simplification

    v, f = fast_simplification.simplify(vertices.numpy(), faces.numpy().astype(np.int32),
                                        target_reduction=1.0 - max_faces / nf)
    return torch.from_numpy(v.astype(np.float32)), torch.from_numpy(f.astype(np.int64))


def meshing_config(resolution: int) -> MeshingConfig:
    """Marching cubes on a grid of ``resolution`` points per side, coarse to fine from 13."""
    return MeshingConfig(resolution, min(13, resolution))  # 97: levels 13, 25, 49, 97
