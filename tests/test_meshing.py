"""Marching cubes coarse-to-fine, and the differentiable surface vs finite differences."""
import numpy as np
import pytest
import torch
import trimesh

from dig_models.geometry.mesh_queries import MeshQuery
from dig_models.meshing import MeshingConfig, differentiable_surface, extract_mesh


def sphere_field(p):
    return p.norm(dim=-1) - 0.5


def test_sphere_volume_orientation_and_narrow_band():
    dense = extract_mesh(sphere_field, MeshingConfig(65, 65))
    band = extract_mesh(sphere_field, MeshingConfig(65, 9))
    assert torch.equal(dense.faces, band.faces) and torch.allclose(dense.vertices, band.vertices)
    assert band.evaluated < 0.25 * dense.evaluated
    m = trimesh.Trimesh(band.vertices.numpy(), band.faces.numpy(), process=False)
    assert m.is_watertight
    assert m.volume == pytest.approx(4 / 3 * np.pi * 0.5 ** 3, rel=0.01)  # positive: faces point outwards
    assert np.abs(np.linalg.norm(m.vertices, axis=1) - 0.5).max() < 2e-3


def test_thin_shell_is_found_by_the_coarse_level():
    shell = lambda p: torch.maximum(p[:, 1].abs() - 0.02, p[:, [0, 2]].abs().max(-1).values - 0.5)  # noqa: E731
    m = extract_mesh(shell, MeshingConfig(129, 17))
    assert m.vertices.shape[0] > 1000
    faces = m.vertices[(m.vertices[:, [0, 2]].abs().max(-1).values < 0.45)]  # away from the rim
    assert (faces[:, 1].abs() - 0.02).abs().max() < 0.005


def test_levels_halve_the_spacing_at_the_fine_end():
    assert MeshingConfig(97, 13).levels() == [13, 25, 49, 97]
    assert MeshingConfig(97, 17).levels() == [17, 25, 49, 97]
    assert MeshingConfig(129, 17).levels() == [17, 33, 65, 129]
    assert MeshingConfig(65, 65).levels() == [65]
    assert MeshingConfig(100, 17).levels() == [17, 100]


@pytest.mark.parametrize("garment_class", ["upper", "lower"])
def test_narrow_band_keeps_every_sign_of_the_shipped_sdfs(garment_class):
    """The band only skips nodes whose sign the upsampled coarser level already has right."""
    from dig_models.garment_model import load_garment_model
    from dig_models.meshing import sample_grid

    gm = load_garment_model(garment_class, skinning=False)
    for z in (gm.mean_latent, gm.latents[5]):
        field = lambda p: gm.sdf(p, z)  # noqa: E731
        dense, n_dense = sample_grid(field, MeshingConfig(65, 65))
        band, n_band = sample_grid(field, MeshingConfig(65, 9))
        assert torch.equal(dense > 0, band > 0)
        assert n_band < 0.3 * n_dense


def test_empty_level_set():
    m = extract_mesh(lambda p: p.norm(dim=-1) + 1.0, MeshingConfig(17, 17))
    assert m.vertices.shape == (0, 3) and m.faces.shape == (0, 3)


def test_surface_gradient_matches_finite_differences_of_marching_cubes():
    """∂x/∂z = −n ∂f/∂z against how far the re-extracted surface actually moves."""
    def field(p, z):
        centre = torch.stack([0.1 * z[0], 0.05 * z[1], torch.zeros_like(z[0])])
        radius = 0.45 + 0.08 * z[1] - 0.05 * z[0] * p[..., 1]  # z changes shape, not just size
        return (p - centre).norm(dim=-1) - radius

    cfg = MeshingConfig(129, 17)
    z0 = torch.tensor([0.3, -0.2], dtype=torch.float64)
    base = extract_mesh(lambda p: field(p.double(), z0).float(), cfg)
    x = base.vertices.double()
    xr = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(field(xr, z0).sum(), xr)
    n = torch.nn.functional.normalize(g, dim=-1)

    def normal_motion(z):  # n · x̃(z): its Jacobian is the surface velocity along n
        xs = differentiable_surface(x, field(x, z), g)
        return (xs * n).sum(-1)

    assert torch.equal(differentiable_surface(x, field(x, z0), g), x)
    jac = torch.autograd.functional.jacobian(normal_motion, z0, vectorize=True, strategy="forward-mode")  # (V, 2)

    h = 0.05
    fd = torch.zeros_like(jac)
    for k in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[k] = h
        sd = []
        for s in (1, -1):
            m = extract_mesh(lambda p: field(p.double(), z0 + s * e).float(), cfg)
            sd.append(torch.from_numpy(MeshQuery(m.vertices.numpy(), m.faces.numpy()).signed_distance(x.float().numpy())).double())
        # the surface moved by δ along n: the old vertex is now at signed distance −δ
        fd[:, k] = -(sd[0] - sd[1]) / (2 * h)
    err = (jac - fd).abs().mean(0) / fd.abs().mean(0)
    assert err.max() < 0.05, (err, jac.abs().mean(0), fd.abs().mean(0))

