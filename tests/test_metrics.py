"""Metrics on shapes with known answers."""
import numpy as np
import pytest
import trimesh

from dig_models.metrics import (chamfer_distance, euclidean_distance, interpenetration_ratio, mean_vertex_error,
                                normal_consistency)


def sphere(r, sub=4):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    return m.vertices, m.faces


def test_concentric_spheres():
    a, b = sphere(0.5, 5), sphere(0.6, 5)
    # every sample of one is (almost exactly) 0.1 from the other
    assert chamfer_distance(*a, *b, count=20000) == pytest.approx(2 * 0.1 ** 2, rel=0.03)
    assert normal_consistency(*a, *b, count=20000) > 99.5
    assert chamfer_distance(*a, *a, count=20000) < 2e-4  # sampling noise only: (0.5 × 1.2 cm spacing)² × 2


def test_offset_planes_and_crossed_planes():
    plane = trimesh.creation.box(extents=(1.0, 1.0, 1e-4))
    top = trimesh.creation.box(extents=(1.0, 1.0, 1e-4))
    top.apply_translation((0, 0, 0.02))
    assert chamfer_distance(plane.vertices, plane.faces, top.vertices, top.faces) == pytest.approx(2 * 0.02 ** 2, rel=0.1)
    # a plane against one rotated by 90°: normals perpendicular where the sheets meet far from each other
    side = trimesh.creation.box(extents=(1.0, 1e-4, 1.0))
    assert normal_consistency(plane.vertices, plane.faces, side.vertices, side.faces) < 40.0


def test_euclidean_and_mve():
    v = np.zeros((10, 3))
    assert euclidean_distance(v + [0.003, 0.004, 0.0], v) == pytest.approx(5.0)
    assert mean_vertex_error(v, v) == 0.0
    w = np.random.default_rng(0).normal(size=(10, 3))
    assert mean_vertex_error(w + [0.1, 0.0, 0.0], w) == pytest.approx(100.0)
    assert mean_vertex_error(w + [0.1, 0.0, 0.0], w, centred=True) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="topology"):
        euclidean_distance(v[:5], v)


def test_interpenetration_ratio_known_area():
    body = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    # a sheet at z = 0 spanning x ∈ [0, 2]: half of it inside the unit box centred at 0 … x ∈ [0, 0.5]
    sheet = trimesh.creation.box(extents=(2.0, 0.5, 1e-4))
    sheet.apply_translation((1.0, 0.0, 0.0))
    sheet = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(sheet.vertices, sheet.faces, 0.02))
    ir = interpenetration_ratio(sheet.vertices, sheet.faces, body.vertices, body.faces)
    assert ir == pytest.approx(25.0, abs=1.5)
    far = sheet.copy()
    far.apply_translation((3.0, 0, 0))
    assert interpenetration_ratio(far.vertices, far.faces, body.vertices, body.faces) == 0.0


def test_interpenetration_ratio_is_one_function_of_a_body_query_or_body_mesh():
    import torch

    from dig_models import metrics
    from dig_models.geometry import mesh_queries
    from dig_models.geometry.mesh_queries import MeshQuery

    assert metrics.interpenetration_ratio is mesh_queries.interpenetration_ratio
    bv, bf = sphere(0.5, 3)
    gv, gf = sphere(0.52, 2)
    gv = gv * [1.0, 0.8, 1.2]  # partly inside
    ir = interpenetration_ratio(gv, gf, bv, bf)
    assert 0 < ir < 100
    assert interpenetration_ratio(gv, gf, MeshQuery(bv, bf)) == ir
    assert interpenetration_ratio(torch.tensor(gv, requires_grad=True), torch.tensor(gf), torch.tensor(bv),
                                  torch.tensor(bf)) == ir
    with pytest.raises(TypeError):
        interpenetration_ratio(gv, gf, bv)
