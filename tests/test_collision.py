"""The collision step: points inside a closed body end at the margin outside it; others stay."""
import numpy as np
import pytest
import torch
import trimesh

from dig_models.collision import BodyCollider, push_out


def _sphere(r=0.3):
    m = trimesh.creation.icosphere(subdivisions=5, radius=r)
    return torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces, dtype=torch.long)


def _directions(n, seed=0):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return torch.tensor(d / np.linalg.norm(d, axis=1, keepdims=True), dtype=torch.float32)


def test_inside_points_end_at_the_margin_outside_points_stay():
    v, f = _sphere(0.3)
    d = _directions(200)
    inside, near, far = 0.2 * d, 0.302 * d, 0.4 * d
    out = push_out(torch.cat([inside, near, far]), v, f, margin=0.004)
    r = out.norm(dim=-1)
    # the faceted sphere's faces are up to ~0.2 mm inside the 0.3 m circumsphere
    assert r[:400].numpy() == pytest.approx(0.304, abs=4e-4)
    assert torch.equal(out[400:], far)


def test_push_is_differentiable_in_points_and_body():
    v, f = _sphere(0.3)
    v = v.clone().requires_grad_(True)
    x = (0.25 * _directions(5, 1)).requires_grad_(True)
    out = BodyCollider(f, 0.004).update(v).push(x)
    # a pushed point lies on the offset surface: its radial coordinate no longer follows x,
    # and it follows the body outwards when the body grows
    (out.norm(dim=-1).sum()).backward()
    radial = (x.grad * x.detach() / x.detach().norm(dim=-1, keepdim=True)).sum(-1)
    assert radial.abs().max() < 1e-3
    grow = (v.grad * v.detach() / v.detach().norm(dim=-1, keepdim=True)).sum()
    assert grow == pytest.approx(5.0, rel=0.02)   # each of the 5 points moves 1:1 with the surface


def test_push_before_update_is_an_error():
    _, f = _sphere()
    with pytest.raises(RuntimeError, match="update"):
        BodyCollider(f).push(torch.zeros(3, 3))


def _two_spheres(r=0.3, c=0.15):
    """Two overlapping spheres in one mesh: the faces of each inside the other are buried."""
    m = trimesh.creation.icosphere(subdivisions=5, radius=r)
    v = np.concatenate([m.vertices - [c, 0, 0], m.vertices + [c, 0, 0]])
    f = np.concatenate([m.faces, m.faces + len(m.vertices)])
    return torch.tensor(v, dtype=torch.float32), torch.tensor(f, dtype=torch.long)


def _union_radius(x, r_c=0.15):
    """Distance of each point to the nearer sphere centre."""
    a = (x - torch.tensor([-r_c, 0, 0])).norm(dim=-1)
    b = (x - torch.tensor([r_c, 0, 0])).norm(dim=-1)
    return torch.minimum(a, b)


def test_buried_faces_are_the_ones_inside_the_other_sphere():
    v, f = _two_spheres()
    buried = BodyCollider(f).update(v).buried_faces()
    other = torch.where(torch.arange(len(f)) < len(f) // 2, 1.0, -1.0) * 0.15   # the other sphere's centre x
    centre = torch.stack([other, 0 * other, 0 * other], -1)
    # a face is buried when one of its corners (1 mm out) is inside the other sphere
    truth = ((v[f] * (1 + 0.001 / 0.3) - centre[:, None]).norm(dim=-1) < 0.3).any(1)
    assert (buried == truth).float().mean() > 0.995
    assert 0.1 < buried.float().mean() < 0.4


def test_union_push_gets_points_out_of_overlapping_parts():
    v, f = _two_spheres()
    # points inside the union, many in the lens where the spheres overlap
    x = torch.cat([0.25 * _directions(300, 2), 0.1 * _directions(100, 3) + torch.tensor([0.2, 0, 0])])
    assert (_union_radius(x) < 0.3).all()
    col = BodyCollider(f, 0.004).update(v)
    # the one-part push leaves points of the lens inside the other sphere
    assert (_union_radius(col.push(x)) < 0.299).float().mean() > 0.2
    r = _union_radius(col.push_union(x))
    assert r.min() > 0.3 and r.max() < 0.305
    # the metric agrees: no pushed point is inside the body
    from dig_models.geometry.mesh_queries import MeshQuery
    assert not MeshQuery(v, f).contains(col.push_union(x).numpy()).any()


def test_union_push_with_faces_lifts_a_long_face_dipping_into_the_body():
    v, f = _sphere(0.3)
    # an equilateral triangle whose corners are 5 mm outside; its centroid is 1.7 mm inside
    a = np.deg2rad(12.0)
    corners = [[np.sin(a) * np.cos(t), np.sin(a) * np.sin(t), np.cos(a)] for t in (0, 2 * np.pi / 3, 4 * np.pi / 3)]
    x = 0.305 * torch.tensor(corners, dtype=torch.float32)
    tri = torch.tensor([[0, 1, 2]])
    assert x.mean(0).norm() < 0.299
    col = BodyCollider(f, 0.004).update(v)
    assert torch.equal(col.push_union(x), x)            # no vertex is inside or within the margin
    y = col.push_union(x, faces=tri)
    assert y.mean(0).norm() > 0.3 and (y - x).norm(dim=-1).max() < 0.01
