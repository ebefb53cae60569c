"""warp mesh queries: distances, signs, closest points, refit, IR against known answers."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from dig_models.geometry.mesh_queries import MeshQuery, face_areas, interpenetration_ratio, vertex_normals


@pytest.fixture(scope="module")
def sphere():
    s = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    return MeshQuery(s.vertices, s.faces), s


def test_sphere_signed_distance(sphere):
    q, _ = sphere
    p = np.random.default_rng(0).uniform(-1, 1, (5000, 3)).astype(np.float32)
    exact = np.linalg.norm(p, axis=1) - 0.5
    for mode in ("winding", "normal"):
        d = q.signed_distance(p, sign=mode)
        # the icosphere's chords sit ≤ 0.5·(1 − cos(edge/2)) ≈ 0.15 mm inside the sphere
        np.testing.assert_allclose(d, exact, atol=5e-4)
        assert ((d < 0) == (exact < 0))[np.abs(exact) > 1e-3].all()
    np.testing.assert_allclose(q.unsigned_distance(p), np.abs(exact), atol=5e-4)
    assert (q.contains(p) == (exact < 0))[np.abs(exact) > 1e-3].all()


def test_closest_point_barycentrics(sphere):
    q, s = sphere
    p = np.random.default_rng(1).normal(size=(2000, 3)).astype(np.float32)
    c = q.closest(p)
    assert (c.face >= 0).all()
    np.testing.assert_allclose(c.bary.sum(1), 1.0, atol=1e-5)
    assert (c.bary > -1e-5).all()
    tri = s.vertices[s.faces[c.face]]
    np.testing.assert_allclose(np.einsum("nk,nkd->nd", c.bary, tri), c.point, atol=1e-5)
    np.testing.assert_allclose(c.distance, np.linalg.norm(p - c.point, axis=1), atol=1e-6)
    # beyond max_dist nothing is found
    far = q.closest(np.array([[3.0, 0, 0]]), max_dist=1.0)
    assert far.face[0] == -1 and np.isinf(far.distance[0])


def test_refit_after_moving(sphere):
    _, s = sphere
    q = MeshQuery(s.vertices, s.faces)
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], np.float32)
    q.update(s.vertices + np.array([0.7, 0.0, 0.0]))
    np.testing.assert_allclose(q.signed_distance(p), [0.2, -0.2], atol=1e-3)
    with pytest.raises(ValueError, match="update needs"):
        q.update(s.vertices[:10])


def test_torch_signed_distance_gradient(sphere):
    q, _ = sphere
    x = torch.tensor([[0.3, 0.4, 0.0], [0.0, 0.0, 0.9]], dtype=torch.float64, requires_grad=True)
    d = q.signed_distance_torch(x)
    d.sum().backward()
    np.testing.assert_allclose(d.detach().numpy(), [0.0, 0.4], atol=1e-3)  # first on the surface
    np.testing.assert_allclose(x.grad[1].numpy(), [0, 0, 1], atol=1e-3)


def test_interpenetration_ratio_known_half():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))  # |x|, |y|, |z| ≤ 0.5
    body = MeshQuery(box.vertices, box.faces)
    # a flat strip over x ∈ [−1, 1] at y = 0: the half with |x| < 0.5 is inside
    xs, zs = np.linspace(-1, 1, 41), np.linspace(-0.2, 0.2, 5)
    g = np.stack(np.meshgrid(xs, zs, indexing="ij"), -1).reshape(-1, 2)
    v = np.stack([g[:, 0], np.zeros(len(g)), g[:, 1]], 1)
    idx = np.arange(len(v)).reshape(41, 5)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    assert interpenetration_ratio(v, f, body) == pytest.approx(50.0, abs=1e-6)
    assert interpenetration_ratio(v + [0, 0.6, 0], f, body) == 0.0
    assert face_areas(v, f).sum() == pytest.approx(2.0 * 0.4)


def test_vertex_normals_point_outward(sphere):
    _, s = sphere
    n = vertex_normals(s.vertices, s.faces)
    cos = np.einsum("ij,ij->i", n, s.vertices / np.linalg.norm(s.vertices, axis=1, keepdims=True))
    assert cos.min() > 0.999


def test_occluded_by_a_sphere(sphere):
    """From a camera at the origin, a sphere of radius 0.5 centred 3 m away along z hides what
    is inside or behind it; points in front of it, beside it, or on its near surface are seen."""
    s = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    q = MeshQuery(s.vertices + np.array([0.0, 0.0, 3.0]), s.faces)
    pts = np.array([[0, 0, 2.4], [0, 0, 2.5], [0, 0, 2.6], [0, 0, 3.0], [0, 0, 3.6], [0.7, 0, 3.6], [0, 0.2, 4.0]])
    assert q.occluded(pts).tolist() == [False, False, True, True, True, False, True]
    assert q.occluded(np.zeros((0, 3))).shape == (0,)
