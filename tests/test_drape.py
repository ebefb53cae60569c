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
    from dig_models.geometry.mesh_queries import MeshQuery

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
    # 99th percentile: ~1.35, in the last digits CPU-dependent with the same package versions
    # (1.3507 on one CPU, below 1.35 on others; warp 1.19 and 1.20 alike), hence the bar 1.37
    assert np.percentile(ratio, 99) < 1.37 and ratio.max() < cfg.max_stretch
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


def test_sleeve_stays_on_the_arm_and_garment_fits_a_shaped_body(body):
    # the garment is made on a body of shape β and carried by the arm's motion: the sleeve ends
    # where rigid skinning puts it (within a few cm), not left behind around the old arm position
    from data.cloth3d import neutral_shape
    from data.garments import canonical_body, shaped_canonical_body

    torch.set_num_threads(1)
    betas = torch.tensor([0.5, 1.1, 0.0, 0.5, 0.3, 0.0])
    shaped = shaped_canonical_body(betas, body)
    params = G.sample_params("longsleeve", 3)
    v, f = G.make_garment(params, body=shaped)
    n = 8
    poses = torch.zeros(n, body.num_joints, 3)
    poses[:, body.joint_index("LeftArm"), 2] = torch.linspace(0.15, 1.2, n)  # the left arm goes up
    cfg = dataclasses.replace(D.DrapeConfig(), settle_frames=2)
    res = D.drape_sequence(v, f, body, betas, poses, cfg, pinned=G.belt_vertices(v, f, params), start_betas=betas)
    assert len(res.frame_index) == n
    with torch.no_grad():
        out = body(betas[None], poses[-1:])
    sleeve = v[:, 0] > shaped.joints["LeftForeArm"][0]  # left forearm part of the sleeve
    hand = out.joints[0, body.joint_index("LeftHand")].numpy()
    elbow = out.joints[0, body.joint_index("LeftForeArm")].numpy()
    q = res.garment_vertices[-1][sleeve]
    # distance of the sleeve's vertices to the posed forearm segment
    d = elbow - hand
    t = np.clip(((q - hand) @ d) / (d @ d), 0, 1)
    dist = np.linalg.norm(q - (hand + t[:, None] * d), axis=1)
    assert np.median(dist) < 0.08
    # the stored template is the neutral shape: on the mean body with the gap it had on the shaped one
    from dig_models.geometry.mesh_queries import MeshQuery

    mean = canonical_body()
    vn = neutral_shape(v, f, shaped.vertices, mean.vertices)
    gap_shaped = MeshQuery(shaped.vertices, shaped.faces).unsigned_distance(v)
    gap_neutral = MeshQuery(mean.vertices, mean.faces).unsigned_distance(vn)
    assert np.median(np.abs(gap_neutral - gap_shaped)) < 0.005
    assert np.abs(vn - v).max() > 0.02  # the shapes differ: the transform did move it


def test_walking_leaves_an_aline_skirt_around_both_legs(body):
    # eight consecutive frames (30 fps) of the shipped CMU walk 07_01, upright at the origin as
    # `dig data make` poses the body: a skirt hung from the waist band must stay around both legs
    from pathlib import Path

    from data.poses import Retargeter, read_bvh
    from dig_models.geometry.mesh_queries import MeshQuery

    path = Path(D.__file__).parent / "poses" / "cmu" / "07_01.bvh"
    if not path.is_file():
        pytest.skip(f"CMU walk not at {path}")
    torch.set_num_threads(1)
    poses, _ = Retargeter.for_body(body)(read_bvh(path))
    poses = poses.float()
    poses[:, 0] = 0.0
    params = G.GarmentParams(family="skirt", flare=0.5, skirt_length=0.8, looseness=0.015, waist_band=0.5)
    v, f = G.make_garment(params)
    cfg = dataclasses.replace(D.DrapeConfig(), settle_frames=12)
    res = D.drape_sequence(v, f, body, torch.zeros(6), poses, cfg, pinned=G.belt_vertices(v, f, params), skirt=True)
    assert len(res.frame_index) == len(poses)
    assert res.dropped == {"blowup": 0, "inside": 0, "far": 0, "leg_outside": 0, "between_legs": 0}
    assert res.inside_fraction.max() < 0.01
    with torch.no_grad():
        out = body(None, poses[-1:])
    J, posed = out.joints[0].numpy(), out.vertices[0].numpy()
    knees = {s: J[body.joint_index(f"{s}Leg")] for s in ("Left", "Right")}
    assert abs(knees["Left"][2] - knees["Right"][2]) > 0.1  # mid-stride: one knee well ahead
    q = res.garment_vertices[-1]
    # the hem hangs on both sides of the mid-sagittal plane (x = 0: the root is not turned)
    hem = min(G.boundary_loops(f), key=lambda lp: v[lp, 1].mean())
    left, right = int((q[hem, 0] > 0).sum()), int((q[hem, 0] < 0).sum())
    assert min(left, right) > 0.5 * max(left, right)
    # the cloth goes round each knee: seen from the knee, cloth at its height in every 45° sector
    # (a skirt wrapped onto one leg leaves the other knee's inner side bare)
    for side, k in knees.items():
        ring = q[np.abs(q[:, 1] - k[1]) < 0.03]
        sector = np.floor((np.arctan2(ring[:, 2] - k[2], ring[:, 0] - k[0]) + np.pi) / (np.pi / 4)).astype(int)
        assert len(np.unique(sector % 8)) == 8, side
    # no cloth caught inside the thighs, between the crotch and the knees
    hip_y = 0.5 * (J[body.joint_index("LeftUpLeg"), 1] + J[body.joint_index("RightUpLeg"), 1])
    thighs = (q[:, 1] < hip_y - 0.05) & (q[:, 1] > max(k[1] for k in knees.values()))
    inside = MeshQuery(posed, body.faces.numpy()).contains(q)
    assert thighs.sum() > 100 and not (inside & thighs).any()
    # the same frame with the cloth below the crotch wrapped onto the left thigh (a 9 cm tube round
    # its bone, each vertex at its height and its angle round the hips' midpoint) is dropped
    joints = {n: J[body.joint_index(n)] for n in D.THIGH_JOINTS}
    assert D.skirt_drop_reason(q, hem, joints, cfg) is None
    a, b = joints["LeftUpLeg"], joints["LeftLeg"]
    low = q[:, 1] < a[1] + 0.25 * (b[1] - a[1])
    t = (q[low, 1] - a[1]) / (b[1] - a[1])
    mid = 0.5 * (joints["LeftUpLeg"] + joints["RightUpLeg"])
    angle = np.arctan2(q[low, 2] - mid[2], q[low, 0] - mid[0])
    wrapped = q.astype(np.float64).copy()
    wrapped[low, 0] = a[0] + t * (b[0] - a[0]) + 0.09 * np.cos(angle)
    wrapped[low, 2] = a[2] + t * (b[2] - a[2]) + 0.09 * np.sin(angle)
    assert D.skirt_drop_reason(wrapped, hem, joints, cfg) == "leg_outside"
    bones, across = D.leg_levels(wrapped, hem, joints, cfg.leg_band)
    assert len(bones) == 3  # levels 0.3, 0.5 and 0.7 of the thigh lie above the hem
    assert D.enclosed(wrapped, bones[:, 0]).all() and not D.enclosed(wrapped, bones[1:, 1]).any()


def test_skirt_checks_pass_skirts_and_catch_trousers_and_a_bare_leg(body):
    # on the canonical body: skirts' and a dress's templates pass a skirt's checks; a pair of
    # trousers, each leg in its own tube below the crotch, leaves the gap between the thighs
    # outside the cloth ('between_legs'); trousers with the right leg cut off below the crotch,
    # draped under a skirt's checks, leave that thigh outside the cloth in every frame
    torch.set_num_threads(1)
    cb = G.canonical_body()
    joints = {n: cb.joints[n] for n in D.THIGH_JOINTS}
    cfg = D.DrapeConfig()

    def hem(v, f):
        return min(G.boundary_loops(f), key=lambda lp: v[lp, 1].mean())

    for p in (G.GarmentParams(family="skirt", flare=0.0, skirt_length=1.0, looseness=0.0),  # pencil, ankle
              G.GarmentParams(family="skirt", flare=1.0, skirt_length=0.0, looseness=0.03),  # flared mini
              G.sample_params("dress", 7)):
        v, f = G.make_garment(p)
        assert len(D.leg_levels(v, hem(v, f), joints)[0]) >= 1, p
        assert D.skirt_drop_reason(v, hem(v, f), joints, cfg) is None, p
    v, f = G.make_garment(G.sample_params("trousers", 0))
    assert D.skirt_drop_reason(v, hem(v, f), joints, cfg) == "between_legs"
    bones, across = D.leg_levels(v, hem(v, f), joints)
    assert D.enclosed(v, bones.reshape(-1, 3)).all()  # each leg is in its own tube
    # the shell bridges the thighs just below the crotch; at 0.7 of the thigh each leg has its own
    # tube and the middle of the gap between them (0.4 to 0.6 of the way across) lies outside the cloth
    assert not D.enclosed(v, across[-1, 1:-1]).any()
    a, b = joints["RightUpLeg"], joints["RightLeg"]
    c = v[f].mean(1)
    keep = ~((c[:, 0] < 0) & (c[:, 1] < a[1] + 0.25 * (b[1] - a[1])))
    used = np.unique(f[keep])
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    v1, f1 = v[used], remap[f[keep]]
    assert D.skirt_drop_reason(v1, hem(v1, f1), joints, cfg) == "leg_outside"
    poses = D.procedural_motion(2, 1, list(body.joint_names), amplitude=0.2)
    res = D.drape_sequence(v1, f1, body, torch.zeros(6), poses, dataclasses.replace(cfg, settle_frames=1), skirt=True)
    assert res.dropped == {"blowup": 0, "inside": 0, "far": 0, "leg_outside": 2, "between_legs": 0}
