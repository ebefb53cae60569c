"""Procedural garments: openings per family, outside the body, even triangulation, reproducible."""
import numpy as np
import pytest

from data import garments as G


@pytest.fixture(scope="module")
def body():
    return G.canonical_body()


@pytest.fixture(scope="module")
def query(body):
    from dig_models.geometry.mesh_queries import MeshQuery

    return MeshQuery(body.vertices, body.faces)


@pytest.mark.parametrize("family", G.UPPER_FAMILIES + G.LOWER_FAMILIES)  # skirts, dresses: test_skirts_dresses.py
def test_family_openings_outside_and_even(family, body, query):
    params = G.sample_params(family, 3)
    v, f = G.make_garment(params, body=body)
    # one boundary loop per opening: neck + 2 sleeves/arm holes + hem, or waist + 2 legs
    assert len(G.boundary_loops(f)) == G.EXPECTED_LOOPS[family]
    assert 3000 <= len(v) <= 10000
    # entirely outside the canonical body, at least min_gap away (a small tolerance for float32)
    c = query.closest(v, sign="winding")
    assert (c.sign > 0).all()
    assert c.distance.min() >= 0.9 * G.GeneratorConfig().min_gap
    # a sensible gap: median distance is about gap + looseness (the shell follows the body)
    assert abs(np.median(c.distance) - (params.gap + params.looseness)) < 0.015
    # evenly triangulated: edge lengths concentrated around their mean
    _, lengths = G.edge_lengths(v, f)
    assert lengths.std() / lengths.mean() < 0.25
    # outward oriented: normals point away from the closest body point for most vertices
    import trimesh

    m = trimesh.Trimesh(v, f, process=False)
    out = np.einsum("ij,ij->i", m.vertex_normals, v - c.point)
    assert (out > 0).mean() > 0.9


def test_reproducible_and_seed_dependent(body):
    a = G.make_garment(G.sample_params("shorts", 11), body=body)
    b = G.make_garment(G.sample_params("shorts", 11), body=body)
    assert np.array_equal(a[1], b[1]) and np.allclose(a[0], b[0])
    assert G.sample_params("shorts", 11) != G.sample_params("shorts", 12)


def test_boundary_loops_known_answer():
    # a unit square of two triangles has one loop of 4 vertices; a closed tetrahedron has none
    sq = np.array([[0, 1, 2], [0, 2, 3]])
    loops = G.boundary_loops(sq)
    assert len(loops) == 1 and sorted(loops[0].tolist()) == [0, 1, 2, 3]
    tet = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    assert G.boundary_loops(tet) == []


def test_cut_keeps_exact_level_set():
    # cutting a grid of the plane z=0 at x = 0.37 leaves every vertex at x <= 0.37 and a boundary at 0.37
    n = 11
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1)
    idx = np.arange(n * n).reshape(n, n)
    f = np.concatenate([np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()], 1),
                        np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)])
    cv, cf = G._cut(v, f, v[:, 0] - 0.37, snap=1e-3)
    assert cv[:, 0].max() == pytest.approx(0.37, abs=1e-9)
    area = 0.5 * np.linalg.norm(np.cross(cv[cf[:, 1]] - cv[cf[:, 0]], cv[cf[:, 2]] - cv[cf[:, 0]]), axis=1).sum()
    assert area == pytest.approx(0.37, abs=1e-9)


def test_bad_params_raise():
    with pytest.raises(ValueError, match="family"):
        G.GarmentParams(family="gown")
    with pytest.raises(ValueError, match="neckline"):
        G.GarmentParams(family="tshirt", neckline=1.5)
