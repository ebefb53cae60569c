"""Small analytic meshes for tests (camera-facing orientation: normals towards −z)."""
import math

import torch


def square(x0, x1, y0, y1, z):
    """Axis-aligned square at depth z, facing the camera at the origin."""
    v = torch.tensor([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=torch.float32)
    f = torch.tensor([[0, 2, 1], [0, 3, 2]])
    return v, f


def disc(cx, cy, r, z, n=256):
    """Polygonal disc (n segments) at depth z, facing the camera."""
    ang = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n)
    rim = torch.stack([cx + r * torch.cos(ang), cy + r * torch.sin(ang), torch.full_like(ang, z)], 1)
    v = torch.cat([torch.tensor([[cx, cy, z]], dtype=torch.float64), rim]).float()
    i = torch.arange(n)
    f = torch.stack([torch.zeros(n, dtype=torch.long), (i + 1) % n + 1, i + 1], 1)
    return v, f
