"""Skinning field and M_G (Eq. 6–7)."""
import torch

from dig_models.body.lbs import linear_blend_skinning
from dig_models.skinning import (DrapeInputs, GarmentSkinning, SkinningConfig, closest_vertex_skinning,
                                 positional_encoding)


def make(anny_body, **kw):
    torch.manual_seed(0)
    cfg = SkinningConfig(num_body_vertices=anny_body.num_vertices, num_pose_joints=anny_body.num_joints - 1,
                         weight_width=32, weight_depth=2, pose_width=32, pose_depth=2, **kw)
    return GarmentSkinning(cfg)


def test_weights_are_a_distribution(anny_body):
    sk = make(anny_body)
    x = torch.rand(50, 3) - 0.5
    w = sk.weight_field(x)
    assert w.shape == (50, anny_body.num_vertices) and (w >= 0).all()
    assert torch.allclose(w.sum(-1), torch.ones(50), atol=1e-5)
    inp = sk.prepare(anny_body, x, top_k=8)
    assert torch.allclose(inp.skin_weights, w @ anny_body.skinning_weights, atol=1e-6)
    assert torch.allclose(inp.skin_weights.sum(-1), torch.ones(50), atol=1e-5)
    assert inp.top_index.shape == (50, 8) and torch.allclose(inp.top_weight.sum(-1), torch.ones(50), atol=1e-5)
    assert positional_encoding(torch.zeros(4, 3), 3).shape == (4, 21)


def test_drape_with_body_weights_equals_body_lbs(anny_body):
    """w(x) = one-hot at body vertex i, Δx_θ = 0: M_G of the mean-body vertex is the body's LBS."""
    body = anny_body
    sk = make(body)  # Δx_θ starts at zero
    idx = torch.tensor([0, 500, 4000, 9000, 13000])
    mean = body(torch.zeros(1, 6)).canonical_vertices[0, idx]
    inputs = DrapeInputs(points=mean[None], skin_weights=body.skinning_weights[idx], top_index=idx[:, None],
                         top_weight=torch.ones(len(idx), 1), pose_matrices=sk.pose_displacement.pose_matrices(mean[None]))
    g = torch.Generator().manual_seed(3)
    betas, pose = torch.randn(2, 6, generator=g), 0.3 * torch.randn(2, 31, 3, generator=g)
    out = body(betas, pose, torch.tensor([[0.0, 0.1, 2.0], [0.3, 0.0, 1.5]]))
    draped = sk(body, inputs, betas, pose, body_out=out)
    expect = linear_blend_skinning(out.canonical_vertices[:, idx], body.skinning_weights[idx], out.transforms)
    assert torch.allclose(draped, expect, atol=1e-5)
    assert (draped - out.vertices[:, idx]).norm(dim=-1).max() < 1e-2  # ≈ the native body (LBS re-blend)
    # the closest-vertex baseline does the same for points on the body
    base = closest_vertex_skinning(body, mean, betas, out)
    assert torch.allclose(base, expect, atol=1e-5)


def test_pose_displacement_gradients_reach_both_mlps(anny_body):
    sk = make(anny_body)
    torch.nn.init.normal_(sk.pose_displacement.blend[-1].weight, std=0.01)
    x = torch.rand(1, 20, 3) - 0.5
    d = sk.pose_displacement(x, 0.2 * torch.randn(3, 31, 3))
    assert d.shape == (3, 20, 3)
    d.square().sum().backward()
    assert sk.pose_displacement.encoder[0].weight.grad.abs().sum() > 0
    assert sk.pose_displacement.blend[0].weight.grad.abs().sum() > 0
    # the root (global orientation) does not enter Δx_θ
    p = 0.2 * torch.randn(1, 31, 3)
    q = p.clone()
    q[0, 0] += 1.0
    assert torch.allclose(sk.pose_displacement(x, p), sk.pose_displacement(x, q))


def test_linear_pose_encoder_makes_the_embedding_affine_in_the_rotation_features(anny_body):
    """encoder_depth 0: e(θ) = A·feat(θ) + b, so the embedding of the summed features of two
    poses is e(a) + e(b) − e(0); the default (−1) keeps pose_depth hidden layers."""
    sk = make(anny_body, encoder_depth=0)
    enc = sk.pose_displacement.encoder
    assert len(enc) == 1 and isinstance(enc[0], torch.nn.Linear)
    assert sum(isinstance(m, torch.nn.Linear) for m in make(anny_body).pose_displacement.encoder) == 3
    fa, fb = torch.randn(1, 30 * 6), torch.randn(1, 30 * 6)
    zero = torch.zeros(1, 30 * 6)
    assert torch.allclose(enc(fa + fb), enc(fa) + enc(fb) - enc(zero), atol=1e-5)


def test_garment_joints_encoder_sees_only_its_joints_and_round_trips(anny_body, tmp_path):
    """An upper-garment Δx_θ with ``encoder_joints`` 'garment' ignores a knee and responds to an
    elbow; the joint list survives save and load."""
    from dig_models.garment_model import load_skinning, save_skinning
    from dig_models.train_skinning import encoder_joint_indices

    names = anny_body.joint_names
    joints = encoder_joint_indices(anny_body, "upper", "garment")
    assert {names[j] for j in joints} >= {"LeftArm", "RightForeArm", "Spine"} and names.index("LeftLeg") not in joints
    assert encoder_joint_indices(anny_body, "upper", "all") == ()
    sk = make(anny_body, encoder_joints=joints)
    torch.nn.init.normal_(sk.pose_displacement.blend[-1].weight, std=0.01)
    x = torch.rand(1, 20, 3) - 0.5
    p = 0.2 * torch.randn(1, 31, 3)
    knee, elbow = p.clone(), p.clone()
    knee[0, names.index("LeftLeg")] += 0.5
    elbow[0, names.index("LeftForeArm")] += 0.5
    d = sk.pose_displacement(x, p)
    assert torch.allclose(d, sk.pose_displacement(x, knee))
    assert not torch.allclose(d, sk.pose_displacement(x, elbow))
    save_skinning(tmp_path / "s.safetensors", sk, "upper", half=False)
    back, meta = load_skinning(tmp_path / "s.safetensors")
    assert back.config.encoder_joints == joints
    assert torch.allclose(back.pose_displacement(x, elbow), sk.pose_displacement(x, elbow))


def test_garment_joints_of_an_unknown_skeleton_is_an_error():
    from types import SimpleNamespace

    import pytest

    from dig_models.train_skinning import encoder_joint_indices

    with pytest.raises(ValueError, match="--encoder-joints all"):
        encoder_joint_indices(SimpleNamespace(name="x", joint_names=["root", "a", "b"]), "lower", "garment")


def test_ensemble_drapes_with_the_mean_displacement_and_round_trips(anny_body, tmp_path):
    """`dig train ensemble` of two Δx_θ files: M_G of the result is the mean of the members'
    drapes (they share w(x)), it survives save and load, and members with another w(x) are refused."""
    import pytest

    from dig_models.garment_model import load_skinning, save_skinning
    from dig_models.train_skinning import build_ensemble

    a, b = make(anny_body), make(anny_body)
    torch.manual_seed(1)
    for m in (a, b):
        torch.nn.init.normal_(m.pose_displacement.blend[-1].weight, std=0.01)
    for p in b.pose_displacement.encoder.parameters():  # a different second network
        torch.nn.init.normal_(p, std=0.3)
    w_rec, a_rec, b_rec = {"steps": 3}, {"steps": 4, "garments": 2}, {"steps": 5, "garments": 3}
    records = {"a": {"blend": w_rec, "deform": a_rec}, "b": {"weights": w_rec, "displacement": b_rec}}  # either key
    for name, m in (("a", a), ("b", b)):  # fp16, as `dig train displacement` writes
        save_skinning(tmp_path / f"{name}.safetensors", m, "upper", extra={"training": records[name]})
    s = build_ensemble("upper", [tmp_path / "a.safetensors", tmp_path / "b.safetensors"], tmp_path / "e.safetensors")
    a, b = (load_skinning(tmp_path / f"{name}.safetensors")[0] for name in "ab")
    ens, meta = load_skinning(tmp_path / "e.safetensors")
    assert ens.config.pose_members == 2 and len(ens.pose_displacement.members) == 2
    assert meta["training"] == {"weights": w_rec, "ensemble": [a_rec, b_rec]} and s["garments"] == [2, 3]

    x = torch.rand(50, 3) * 0.4 - 0.2
    betas = 0.5 * torch.randn(2, anny_body.num_betas)
    pose = 0.3 * torch.randn(2, anny_body.num_joints, 3)
    with torch.no_grad():
        out = anny_body(betas, pose)
        drapes = [m(anny_body, m.prepare(anny_body, x), betas, pose, body_out=out) for m in (a, b, ens)]
    assert not torch.allclose(drapes[0], drapes[1], atol=1e-4)
    assert torch.allclose(drapes[2], 0.5 * (drapes[0] + drapes[1]), atol=1e-5)

    c = make(anny_body)
    torch.nn.init.normal_(c.weight_field.net[-1].weight, std=0.1)
    save_skinning(tmp_path / "c.safetensors", c, "upper")
    with pytest.raises(ValueError, match="w\\(x\\) differs"):
        build_ensemble("upper", [tmp_path / "a.safetensors", tmp_path / "c.safetensors"], tmp_path / "f.safetensors")
    with pytest.raises(ValueError, match="at least 2"):
        build_ensemble("upper", [tmp_path / "a.safetensors"], tmp_path / "f.safetensors")
    assert not (tmp_path / "f.safetensors").exists()
