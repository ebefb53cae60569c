"""A tiny Newton drape: stretch within limits, ends outside the body, belt follows the body."""
import dataclasses

import numpy as np
import pytest
import torch

from data import drape as D
from data import garments as G


@pytest.fixture(scope="module")
def body():
    from dig_models.body import load_body_model

    return load_body_model("anny")


def test_procedural_motion_starts_at_rest_and_is_bounded(body):
    m = D.procedural_motion(40, 0, list(body.joint_names), amplitude=0.5)
    assert m.shape == (40, body.num_joints, 3)
    assert m[0].abs().max() < 0.2  # one frame (1/30 s) from the canonical pose
    assert m.abs().max() <= 1.0 + 1e-6  # a(sin − sin φ) with a ≤ 0.5
    assert torch.equal(m, D.procedural_motion(40, 0, list(body.joint_names)))


def test_random_betas_clipped_and_seeded():
    b = D.random_betas(3)
    assert b.shape == (6,) and b.abs().max() <= 1.5
    assert torch.equal(b, D.random_betas(3)) and not torch.equal(b, D.random_betas(4))


def test_tiny_drape_keeps_stretch_and_ends_outside(body):
    from data.mesh_queries import MeshQuery

    torch.set_num_threads(1)
    params = G.sample_params("tank", 1)
    v, f = G.make_garment(params)
    poses = D.procedural_motion(3, 1, list(body.joint_names), amplitude=0.3)
    betas = D.random_betas(1) * 0.5
    cfg = dataclasses.replace(D.DrapeConfig(), settle_frames=8)
    res = D.drape_sequence(v, f, body, betas, poses, cfg)
    # every requested frame is either recorded or counted as dropped
    assert len(res.frame_index) + sum(res.dropped.values()) == 3
    assert len(res.frame_index) >= 2 and res.dropped["blowup"] == 0
    assert res.garment_vertices.shape == (len(res.frame_index), len(v), 3)
    assert np.isfinite(res.garment_vertices).all()
    assert np.allclose(res.pose, poses.numpy()[res.frame_index]) and np.allclose(res.betas, betas.numpy())
    e, rest = G.edge_lengths(v, f)
    q = res.garment_vertices[-1]
    ratio = np.linalg.norm(q[e[:, 0]] - q[e[:, 1]], axis=1) / rest
    assert np.percentile(ratio, 99) < 1.35 and ratio.max() < cfg.max_stretch
    assert np.percentile(ratio, 1) > 0.7
    # the garment moved (gravity, body) but stayed on the body, outside it
    assert np.linalg.norm(q - v, axis=1).mean() > 1e-3
    with torch.no_grad():
        posed = body(betas[None], poses[-1:].float()).vertices[0].numpy()
    inside = MeshQuery(posed, body.faces.numpy()).contains(q).mean()
    assert inside <= cfg.max_inside and res.inside_fraction[-1] == pytest.approx(inside, abs=1e-6)
    # it still hangs from the shoulders: its top has not slid more than a few cm
    assert q[:, 1].max() > v[:, 1].max() - 0.05


def test_cloth_far_from_the_body_is_dropped(body):
    # a tank top hangs centimetres off the body: with a 1 mm limit every frame counts as 'far'
    torch.set_num_threads(1)
    v, f = G.make_garment(G.sample_params("tank", 1))
    poses = D.procedural_motion(2, 1, list(body.joint_names), amplitude=0.3)
    cfg = dataclasses.replace(D.DrapeConfig(), settle_frames=2, max_distance=0.001)
    res = D.drape_sequence(v, f, body, torch.zeros(6), poses, cfg)
    assert res.dropped == {"blowup": 0, "inside": 0, "far": 2} and len(res.frame_index) == 0
    assert res.garment_vertices.shape == (0, len(v), 3)


def test_belt_vertices_follow_the_body(body):
    params = G.sample_params("shorts", 2)
    v, f = G.make_garment(params)
    pin = G.belt_vertices(v, f, params)
    assert 20 < pin.sum() < 0.2 * len(v)
    assert v[pin, 1].min() > v[:, 1].max() - 0.021  # the waist band
    tv, tf = G.make_garment(G.sample_params("tshirt", 2))
    collar = G.belt_vertices(tv, tf, G.sample_params("tshirt", 2))
    assert 20 < collar.sum() < 0.2 * len(tv) and tv[collar, 1].mean() > G.canonical_body().joints["Spine1"][1]
    poses = torch.zeros(2, body.num_joints, 3)
    poses[:, 0, 1] = torch.tensor([0.2, 0.4])  # turn the whole body about y: the belt turns with it
    cfg = dataclasses.replace(D.DrapeConfig(), settle_frames=2)
    res = D.drape_sequence(v, f, body, torch.zeros(6), poses, cfg, pinned=pin)
    assert res.dropped["blowup"] == 0
    c, s = np.cos(0.4), np.sin(0.4)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    expect = v[pin] @ rot.T
    got = res.garment_vertices[-1][pin]
    assert np.abs(got - expect).max() < 5e-3
