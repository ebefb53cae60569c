"""benchmarks/cd_floor.py's pieces: the differentiable Chamfer and the surface samples."""
import importlib.util
from pathlib import Path

import torch

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "cd_floor.py"
spec = importlib.util.spec_from_file_location("cd_floor", SCRIPT)
cd_floor = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cd_floor)


def test_chamfer_is_the_metric_and_its_gradient_is_right():
    g = torch.Generator().manual_seed(1)
    a = torch.rand(300, 3, generator=g, dtype=torch.float64).requires_grad_(True)
    b = torch.rand(200, 3, generator=g, dtype=torch.float64)
    d = torch.cdist(a, b) ** 2
    brute = d.min(1).values.mean() + d.min(0).values.mean()
    c = cd_floor.chamfer(a, b)
    assert torch.allclose(c, brute, rtol=1e-12)
    (grad,) = torch.autograd.grad(c, a)
    eps = 1e-6  # small enough that no nearest neighbour changes
    for k in (0, 17, 123):
        e = torch.zeros_like(a)
        e[k, 1] = eps
        fd = (cd_floor.chamfer(a + e, b) - cd_floor.chamfer(a - e, b)) / (2 * eps)
        assert torch.allclose(grad[k, 1], fd, rtol=1e-5, atol=1e-10)


def test_surface_samples_lie_on_the_mesh_by_area():
    # two triangles in z = 0, areas 1 and 6
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [3, 0, 0], [0, 6, 0]], requires_grad=True)
    f = torch.tensor([[0, 1, 2], [1, 3, 4]])
    area = lambda t: 0.5 * torch.linalg.cross(v[t[1]] - v[t[0]], v[t[2]] - v[t[0]]).norm()  # noqa: E731
    s = cd_floor.surface_samples(v, f, 20000, torch.Generator().manual_seed(0))
    share = (s[0] == 1).double().mean()
    ratio = float(area(f[1]) / (area(f[0]) + area(f[1])))
    assert abs(float(share) - ratio) < 0.01
    bary = s[1]
    assert torch.all(bary >= 0) and torch.allclose(bary.sum(-1), torch.ones(20000))
    p = cd_floor.points_at(v, f, s)
    assert torch.all(p[:, 2] == 0)
    p.sum().backward()  # differentiable w.r.t. the vertices: each sample's weights reach its face's vertices
    assert torch.allclose(v.grad[:, 0], v.grad[:, 1]) and abs(float(v.grad[:, 0].sum()) - 20000.0) < 0.1
