"""Garment SDF auto-decoder: shapes, latent independence at init, a tiny overfit."""
import numpy as np
import torch
import trimesh

from dig_models.meshing import MeshingConfig, extract_mesh
from dig_models.metrics import chamfer_distance
from dig_models.sdf import GarmentSDF, GarmentSDFConfig, sdf_loss


def torus_sdf(p, r_major=0.5, r_minor=0.15):
    q = torch.stack([torch.linalg.norm(p[..., [0, 2]], dim=-1) - r_major, p[..., 1]], -1)
    return q.norm(dim=-1) - r_minor


def test_architecture():
    m = GarmentSDF(GarmentSDFConfig(width=64))
    assert len(m.layers) == 9 and m.layers[m.skip_at].in_features == 64 + 15
    x = torch.rand(10, 3) * 2 - 1
    # at initialisation every latent gives the same field, close to a sphere's SDF
    assert torch.allclose(m(x, torch.zeros(12)), m(x, torch.randn(12)))
    f, g = m.value_and_normal(x, torch.zeros(12))
    assert f.shape == (10,) and g.shape == (10, 3)


def test_tiny_sdf_overfits_a_torus():
    torch.manual_seed(0)
    model = GarmentSDF(GarmentSDFConfig(width=64))
    z = torch.zeros(1, 12, requires_grad=True)
    opt = torch.optim.Adam([*model.parameters(), z], lr=2e-3)
    gen = torch.Generator().manual_seed(0)
    for step in range(300):
        xv = torch.rand(1, 1024, 3, generator=gen) * 2 - 1
        ang = torch.rand(1, 512, 2, generator=gen) * 2 * np.pi
        c = torch.stack([torch.cos(ang[..., 0]), torch.zeros_like(ang[..., 0]), torch.sin(ang[..., 0])], -1)
        n = torch.cos(ang[..., 1:]) * c + torch.sin(ang[..., 1:]) * torch.tensor([0.0, 1.0, 0.0])
        xs = 0.5 * c + 0.15 * n
        losses = sdf_loss(model, z, xv, torus_sdf(xv), xs, n)
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
    mesh = extract_mesh(lambda p: model(p, z[0].detach()), MeshingConfig(65, 17))
    ref = trimesh.creation.torus(0.5, 0.15, major_sections=128, minor_sections=64)
    ref.vertices = ref.vertices[:, [0, 2, 1]]  # trimesh's ring lies in xy; ours in xz
    cd = chamfer_distance(mesh.vertices, mesh.faces, ref.vertices, ref.faces, count=10000)
    assert cd < 1e-3, cd  # from ~0.1 at initialisation; ≈ 2 cm RMS on a 1.3 m wide torus


def test_sdf_loss_clamp_and_plain_l1():
    """Eq. 2's L1 is plain by default; ``clamp`` limits both sides (DeepSDF) — known values."""
    torch.manual_seed(0)
    model = GarmentSDF(GarmentSDFConfig(width=16))
    z = torch.zeros(1, 12)
    xv = torch.rand(1, 64, 3) * 2 - 1
    xs = torch.rand(1, 8, 3) * 2 - 1
    ns = torch.nn.functional.normalize(torch.randn(1, 8, 3), dim=-1)
    with torch.no_grad():
        fv, fs = model(xv, z[:, None]), model(xs, z[:, None])
    target = fv + 0.5  # every volume point 0.5 off
    plain = sdf_loss(model, z, xv, target, xs, ns, lambda_grad=0.0, lambda_reg=0.0)
    assert torch.allclose(plain["sdf"], 0.5 + fs.abs().mean(), atol=1e-5)
    clamped = sdf_loss(model, z, xv, target, xs, ns, lambda_grad=0.0, lambda_reg=0.0, clamp=0.1)
    want = (fv.clamp(-0.1, 0.1) - target.clamp(-0.1, 0.1)).abs().mean() + fs.abs().mean()
    assert torch.allclose(clamped["sdf"], want, atol=1e-5) and clamped["sdf"] < plain["sdf"]
