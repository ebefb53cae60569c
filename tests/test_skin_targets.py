"""Skinning targets w̄(x): rows sum to 1, on the body they are the barycentric weights, and
their expected closest point matches a known answer on a plane."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from dig_models.geometry.mesh_queries import MeshQuery, vertex_normals
from data.skin_targets import SkinTargetConfig, garment_skin_points, skinning_targets


@pytest.fixture(scope="module")
def anny():
    from dig_models.body import load_body_model

    body = load_body_model("anny")
    with torch.no_grad():
        v = body().canonical_vertices[0].double().numpy()
    return MeshQuery(v, body.faces.numpy()), body.skinning_weights.double().numpy()


def test_rows_sum_to_one_and_joint_weights(anny):
    q, w = anny
    rng = np.random.default_rng(0)
    v = q.vertices
    n = vertex_normals(v, q.faces)
    i = rng.choice(len(v), 300)
    x = v[i] + n[i] * rng.uniform(0.0, 0.06, (300, 1))
    t = skinning_targets(x, q, n_samples=200, top_k=16, body_skinning_weights=w, seed=1)
    assert t["indices"].shape == (300, 16) and t["weights"].dtype == np.float32
    np.testing.assert_allclose(t["weights"].sum(1), 1.0, atol=1e-5)
    assert (t["weights"] >= 0).all() and (np.diff(t["weights"], axis=1) <= 1e-7).all()  # sorted
    assert t["indices"].min() >= 0 and t["indices"].max() < len(v)
    np.testing.assert_allclose(t["joint_weights"].sum(1), 1.0, atol=1e-5)
    np.testing.assert_allclose(t["distance"], q.unsigned_distance(x), atol=1e-6)
    # farther points spread their weight over more body vertices
    spread = (t["weights"] > 0.01).sum(1)
    d = t["distance"]
    assert spread[d > 0.04].mean() > spread[d < 0.01].mean()
    # deterministic for a seed
    t2 = skinning_targets(x, q, n_samples=200, top_k=16, seed=1)
    np.testing.assert_array_equal(t["indices"], t2["indices"])


def test_point_on_body_gets_its_barycentric_weights(anny):
    q, _ = anny
    rng = np.random.default_rng(2)
    faces = rng.choice(len(q.faces), 50)
    bary = rng.dirichlet([2.0, 2.0, 2.0], 50)
    x = np.einsum("nk,nkd->nd", bary, q.vertices[q.faces[faces]])
    t = skinning_targets(x, q, n_samples=50, top_k=8)
    assert t["distance"].max() < 1e-5
    for i in range(50):
        got = dict(zip(t["indices"][i].tolist(), t["weights"][i].tolist()))
        for vid, b in zip(q.faces[faces[i]], bary[i]):
            assert got.get(int(vid), 0.0) == pytest.approx(b, abs=2e-3)


def test_mean_closest_point_on_a_plane():
    """Above a large flat face, E[closest point of p ~ N(x, d²)] is x's projection, and
    Σ_v w̄_v V_v is exactly that expectation (barycentrics interpolate linearly)."""
    box = trimesh.creation.box(extents=(20.0, 2.0, 20.0))  # top face y = 1
    q = MeshQuery(box.vertices, box.faces)
    x = np.array([[0.3, 1.2, -0.4], [1.0, 1.05, 2.0]])
    n = 4000
    t = skinning_targets(x, q, n_samples=n, top_k=8, body_skinning_weights=q.vertices.astype(np.float64), seed=3)
    np.testing.assert_allclose(t["distance"], [0.2, 0.05], atol=1e-5)
    mean_point = t["joint_weights"]  # w̄·V: positions in place of joint weights
    proj = x * [1, 0, 1] + [0, 1, 0]
    tol = 4 * t["distance"][:, None] / np.sqrt(n)  # 4 standard errors
    assert (np.abs(mean_point - proj) < tol + 1e-6).all(), (mean_point, proj)


def test_garment_skin_points_counts():
    s = trimesh.creation.icosphere(3, radius=0.3)
    cfg = SkinTargetConfig(n_template=100, n_surface=50, n_near=70)
    pts, counts = garment_skin_points(s.vertices, s.vertices * 1.05, s.faces, cfg)
    assert counts == {"n_template": 100, "n_surface": 50, "n_near": 70} and pts.shape == (220, 3)
    r = np.linalg.norm(pts[100:150], axis=1)
    assert np.abs(r - 0.315).max() < 0.002  # on the shell
