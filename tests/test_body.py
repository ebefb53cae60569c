"""Anny body backend: shapes, canonical pose, consistency of transforms, gradients vs FD."""
import pytest
import torch

from dig_models.body import load_body_model
from dig_models.body.anny_body import betas_to_phenotypes, phenotypes_to_betas


@pytest.fixture(scope="module")
def body64():
    return load_body_model("anny", dtype=torch.float64)


def test_shapes_and_canonical_pose(anny_body):
    b = anny_body
    assert b.num_vertices == 13718 and b.faces.shape == (27420, 3) and b.num_joints == 31
    assert b.joint_names[0] == "Hips" and b.parents[0] == -1
    assert torch.allclose(b.skinning_weights.sum(1), torch.ones(b.num_vertices), atol=1e-5)
    out = b(pose=torch.zeros(2, 31, 3))
    assert out.vertices.shape == (2, 13718, 3) and out.transforms.shape == (2, 31, 4, 4)
    # θ = 0 is the canonical pose: transforms are the identity
    assert torch.allclose(out.vertices, out.canonical_vertices, atol=1e-6)
    assert torch.allclose(out.transforms, torch.eye(4).expand(2, 31, 4, 4), atol=1e-5)
    # frame: pelvis at the origin, y up, facing +z, left foot at +x, legs apart
    v = out.canonical_vertices[0]
    assert out.canonical_joints[0, 0].abs().max() < 1e-6
    assert v[:, 1].max() > 0.6 and v[:, 1].min() < -0.75
    head = v[v[:, 1] > 0.55]
    assert head[:, 2].max() > 0.1 > -head[:, 2].min()  # nose forward
    feet = out.canonical_joints[0, [b.joint_index("LeftFoot"), b.joint_index("RightFoot")]]
    assert feet[0, 0] > 0.25 and feet[1, 0] < -0.25


def test_surface_landmarks(anny_body):
    """Face and foot landmarks (Anny's COCO-WholeBody regressor) sit where OpenPose puts them,
    follow the pose, and points() returns joints and landmarks in the asked order."""
    b = anny_body
    assert b.landmark_weights.shape == (11, b.num_vertices)
    assert torch.allclose(b.landmark_weights.sum(1), torch.ones(11), atol=1e-3)
    out = b(pose=torch.zeros(1, 31, 3))
    p = dict(zip(b.landmark_names, b.points(out, b.landmark_names)[0]))
    head = out.joints[0, b.joint_index("Head")]
    assert p["nose"][2] > head[2] + 0.05 and abs(float(p["nose"][0])) < 1e-3  # in front, on the midline
    assert p["left_eye"][0] > 0.01 > -0.01 > p["right_eye"][0] and p["left_ear"][0] > p["left_eye"][0]
    foot = out.joints[0, b.joint_index("LeftFoot")]
    assert p["left_big_toe"][2] > foot[2] + 0.1 > p["left_heel"][2] + 0.1  # toes forward, heel behind
    mixed = b.points(out, ["Hips", "nose", "LeftFoot"])[0]
    assert torch.equal(mixed[0], out.joints[0, 0]) and torch.equal(mixed[1], p["nose"]) and torch.equal(mixed[2], foot)
    pose = torch.zeros(1, 31, 3)
    pose[0, 0] = torch.tensor([0.0, torch.pi, 0.0])  # turned around: the nose goes behind the head
    turned = b(pose=pose)
    assert b.points(turned, ["nose"])[0, 0, 2] < turned.joints[0, b.joint_index("Head"), 2] - 0.05


def test_transforms_skin_canonical_onto_posed(anny_body):
    b = anny_body
    g = torch.Generator().manual_seed(0)
    pose = 0.3 * torch.randn(2, 31, 3, generator=g)
    betas = torch.randn(2, 6, generator=g)
    transl = torch.tensor([[0.1, 0.2, 2.0], [-0.3, 0.0, 1.0]])
    out = b(betas, pose, transl)
    skinned = b.skin(out.canonical_vertices, out.transforms)
    err = (skinned - out.vertices).norm(dim=-1)
    # LBS from the canonical pose re-blends Anny's own LBS: exact where one bone
    # dominates, a few mm off at blended joints for random poses
    assert err.max() < 1e-2 and err.mean() < 1e-4
    # joints ride on their own transform
    assert torch.allclose(out.transforms[..., :3, :3] @ out.canonical_joints[..., None] + out.transforms[..., :3, 3:],
                          out.joints[..., None], atol=1e-4)


def test_global_rotation_and_translation(anny_body):
    b = anny_body
    pose = torch.zeros(1, 31, 3)
    pose[0, 0] = torch.tensor([0.0, torch.pi / 2, 0.0])  # turn left by 90° about y
    out = b(pose=pose, transl=torch.tensor([[1.0, 2.0, 3.0]]))
    c = out.canonical_vertices[0]
    expect = torch.stack([c[:, 2], c[:, 1], -c[:, 0]], 1) + torch.tensor([1.0, 2.0, 3.0])
    assert torch.allclose(out.vertices[0], expect, atol=1e-5)


def test_shape_displacement_and_phenotypes(anny_body):
    betas = torch.tensor([[0.0, 0.0, 0.0, 2.0, 1.5, 0.0]])
    bs = anny_body.shape_displacement(betas)
    assert bs.shape == (1, 13718, 3) and bs.abs().max() > 0.01
    assert anny_body.shape_displacement(torch.zeros(1, 6)).abs().max() == 0
    p = torch.tensor([[0.1, 0.5, 0.9, 0.3, 0.7, 0.5]])
    assert torch.allclose(betas_to_phenotypes(phenotypes_to_betas(p)), p, atol=1e-6)


def test_gradients_match_finite_differences(body64):
    b = body64
    g = torch.Generator().manual_seed(1)
    betas = 0.5 * torch.randn(1, 6, generator=g, dtype=torch.float64)
    pose = 0.2 * torch.randn(1, 31, 3, generator=g, dtype=torch.float64)
    w = torch.randn(1, b.num_vertices, 3, generator=g, dtype=torch.float64)

    def f(bt, ps):
        return (b(bt, ps).vertices * w).sum()

    bt, ps = betas.clone().requires_grad_(), pose.clone().requires_grad_()
    f(bt, ps).backward()
    h = 1e-5
    for k in (0, 3, 4):
        e = torch.zeros_like(betas)
        e[0, k] = h
        fd = (f(betas + e, pose) - f(betas - e, pose)) / (2 * h)
        assert abs(bt.grad[0, k] - fd) / max(abs(fd), 1e-2) < 1e-4, (k, bt.grad[0, k], fd)
    for j, k in ((0, 1), (2, 0), (10, 2), (27, 1)):
        e = torch.zeros_like(pose)
        e[0, j, k] = h
        fd = (f(betas, pose + e) - f(betas, pose - e)) / (2 * h)
        assert abs(ps.grad[0, j, k] - fd) / max(abs(fd), 1e-2) < 1e-4, (j, k, ps.grad[0, j, k], fd)


def test_bad_inputs(anny_body):
    with pytest.raises(ValueError, match="betas"):
        anny_body(betas=torch.zeros(1, 5))
    with pytest.raises(ValueError, match="pose"):
        anny_body(pose=torch.zeros(1, 30, 3))
    with pytest.raises(ValueError, match="Unknown body model"):
        load_body_model("mano")
    with pytest.raises(ValueError, match="Unknown Anny rig"):
        load_body_model("anny:nope")
    with pytest.raises(KeyError, match="no joint"):
        anny_body.joint_index("Tail")
