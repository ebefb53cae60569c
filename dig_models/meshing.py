"""Meshing of an SDF's zero level set, and the differentiable surface operator.

* :func:`extract_mesh` — marching cubes (scikit-image) of a field evaluated
  coarse-to-fine: a coarse grid everywhere, the fine grid only in a narrow band near
  the surface (elsewhere the trilinear upsampling of the coarse grid stands in; its sign
  is right, which is all marching cubes needs there).
* :func:`differentiable_surface` — vertices that carry the gradient of Guillard et al.
  (MeshSDF): ∂x/∂z = −n ∂f/∂z with n = ∇f / |∇f|, written as
  x̃ = x − n (f(x, z) − stopgrad f(x, z)), so autograd does the rest (paper Section 4.4).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

# Points evaluated per network call: bounds peak memory of the MLP activations, and keeps
# each layer's activations (4096 × 128 floats) in cache: 65,536 took 1.2–1.3× as long on 1 thread.
EVAL_CHUNK = 4096


@dataclass(frozen=True)
class MeshingConfig:
    """Args:
        resolution: fine grid nodes per axis over ``bounds``. (Default: 129)
        coarse: nodes per axis of the first, dense level (:meth:`levels` lists them all).
            (Default: 33)
        band: at each finer level, nodes are evaluated where the upsampled |f| is below
            band × the previous level's spacing. (Default: 1.25)
        bounds: the cube [lo, hi]³ meshed. (Default: (-1, 1))
    """

    resolution: int = 129
    coarse: int = 33
    band: float = 1.25
    bounds: tuple[float, float] = (-1.0, 1.0)

    def __post_init__(self):
        if self.coarse < 2 or self.resolution < self.coarse:
            raise ValueError(f"need 2 ≤ coarse ({self.coarse}) ≤ resolution ({self.resolution})")

    def levels(self) -> list[int]:
        """Nodes per axis of each level, coarse to fine: the fine grid's spacing doubled while
        the level keeps at least ``coarse`` nodes, then ``coarse`` itself when not reached.

        Why steps of 2 at the fine end: a level's band is set by the previous level's spacing,
        so one step of 3 (33 → 97) evaluated 1.7× the nodes of 49 → 97 at the finest level.
        """
        out = [self.resolution]
        while (out[-1] - 1) % 2 == 0 and (out[-1] - 1) // 2 + 1 >= self.coarse:
            out.append((out[-1] - 1) // 2 + 1)
        if out[-1] != self.coarse:
            out.append(self.coarse)
        return out[::-1]


@dataclass
class ExtractedMesh:
    """vertices (V, 3) float32 and faces (F, 3) int64 (torch, CPU); ``evaluated`` counts field evaluations."""

    vertices: torch.Tensor
    faces: torch.Tensor
    evaluated: int


def _grid(n: int, lo: float, hi: float) -> torch.Tensor:
    return torch.linspace(lo, hi, n)


@torch.no_grad()
def _evaluate(field: Callable[[torch.Tensor], torch.Tensor], pts: torch.Tensor, device) -> torch.Tensor:
    out = torch.empty(pts.shape[0])
    for i in range(0, pts.shape[0], EVAL_CHUNK):
        out[i : i + EVAL_CHUNK] = field(pts[i : i + EVAL_CHUNK].to(device)).float().cpu()
    return out


def sample_grid(field: Callable[[torch.Tensor], torch.Tensor], config: MeshingConfig = MeshingConfig(),
                device: torch.device | str = "cpu") -> tuple[torch.Tensor, int]:
    """The field on the fine grid, evaluated coarse-to-fine.

    The resolution grows level by level (:meth:`MeshingConfig.levels`) from ``coarse`` to
    ``resolution``; at each level only the nodes whose upsampled value lies within ``band``
    spacings of the previous level from zero are evaluated, so the cost grows with the
    surface area, not the volume. Band 1.25 gave marching-cubes meshes identical to the
    dense grid's for every code tried of the shipped SDFs: at 97³ the mean and 16 training codes
    per class and 24 noisy blends of them, at 129³ 8 of the blends; 0.75 lost pieces of some.

    Args:
        field: maps (N, 3) points to (N,) values (negative inside).
        config: :class:`MeshingConfig`.
        device: where ``field`` runs.

    Returns:
        (R, R, R) float32 grid indexed [i, j, k] ↔ (x_i, y_j, z_k), and the number of
        field evaluations made.
    """
    lo, hi = config.bounds
    levels = config.levels()
    n = levels[0]
    axis = _grid(n, lo, hi)
    pts = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    grid = _evaluate(field, pts, device).reshape(n, n, n)
    evaluated = pts.shape[0]
    for n_next in levels[1:]:
        spacing = (hi - lo) / (n - 1)
        n = n_next
        grid = F.interpolate(grid[None, None], size=(n, n, n), mode="trilinear", align_corners=True)[0, 0]
        near = grid.abs() < config.band * spacing
        idx = near.nonzero()
        if idx.shape[0]:
            grid[near] = _evaluate(field, _grid(n, lo, hi)[idx], device)
            evaluated += int(idx.shape[0])
    return grid, evaluated


def extract_mesh(field: Callable[[torch.Tensor], torch.Tensor], config: MeshingConfig = MeshingConfig(),
                 device: torch.device | str = "cpu") -> ExtractedMesh:
    """Marching cubes of the zero level set, faces oriented outwards (towards f > 0).

    Returns an empty mesh (0 vertices) when the level set does not cross the grid.
    """
    from skimage.measure import marching_cubes

    grid, n_eval = sample_grid(field, config, device)
    g = grid.numpy()
    if not (g.min() < 0.0 < g.max()):
        return ExtractedMesh(torch.zeros(0, 3), torch.zeros(0, 3, dtype=torch.int64), n_eval)
    lo, hi = config.bounds
    step = (hi - lo) / (config.resolution - 1)
    verts, faces, _, _ = marching_cubes(g, level=0.0, spacing=(step, step, step))
    verts = verts + lo  # skimage's faces already point towards increasing f (outside)
    return ExtractedMesh(torch.from_numpy(verts.astype(np.float32)), torch.from_numpy(faces.astype(np.int64)), n_eval)


def differentiable_surface(x: torch.Tensor, f: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """Surface vertices carrying ∂x/∂z = −n ∂f/∂z (Guillard et al. 2022).

    Args:
        x: (V, 3) marching-cubes vertices (treated as constants).
        f: (V,) f(x, z), differentiable w.r.t. z (and anything else upstream).
        grad: (V, 3) ∇_x f at x (detached or not; used as the normal direction only).

    Returns:
        (V, 3) vertices equal to x in value, with the gradient above.
    """
    n = F.normalize(grad.detach(), dim=-1)
    return x.detach() - n * (f - f.detach())[:, None]
