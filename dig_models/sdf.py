"""Garment SDF auto-decoder f_Θ(x, z) (paper Eq. 1–3, Section 3.4).

A 9-layer MLP with Softplus activations and a skip connection from the input to the
middle layer; x ∈ [-1, 1]³ (normalised garment space), z ∈ R¹² one latent code per
training garment (auto-decoding, DeepSDF). Negative inside the inflated garment shell.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class GarmentSDFConfig:
    """Args:
        latent_dim: size of z. (Default: 12, the paper's)
        width: hidden width. (Default: 256; the paper's is 512)
        num_layers: linear layers in all, output included. (Default: 9)
        softplus_beta: sharpness of Softplus; large β ≈ ReLU with smooth gradients. (Default: 100)
        geometric_init_radius: the network starts as the SDF of a sphere of this radius
            (SAL geometric initialisation), which speeds up training. (Default: 0.5)
    """

    latent_dim: int = 12
    width: int = 256
    num_layers: int = 9
    softplus_beta: float = 100.0
    geometric_init_radius: float = 0.5


class GarmentSDF(nn.Module):
    """f_Θ(x, z) → signed distance (negative inside).

    Args:
        config: :class:`GarmentSDFConfig`.
    """

    def __init__(self, config: GarmentSDFConfig = GarmentSDFConfig()):
        super().__init__()
        self.config = config
        c = config
        d_in = 3 + c.latent_dim
        self.skip_at = c.num_layers // 2  # input re-enters here
        layers = []
        for i in range(c.num_layers):
            fan_in = d_in if i == 0 else c.width
            if i == self.skip_at:
                fan_in = c.width + d_in
            fan_out = 1 if i == c.num_layers - 1 else c.width
            layers.append(nn.Linear(fan_in, fan_out))
        self.layers = nn.ModuleList(layers)
        self.act = nn.Softplus(beta=c.softplus_beta)
        self._geometric_init()

    def _geometric_init(self) -> None:
        """SAL-style init (Atzmon & Lipman 2020): f(x) ≈ |x| − r at the start."""
        r = self.config.geometric_init_radius
        n = len(self.layers)
        for i, lin in enumerate(self.layers):
            out_dim, in_dim = lin.weight.shape
            if i == n - 1:
                nn.init.normal_(lin.weight, mean=(torch.pi / in_dim) ** 0.5, std=1e-4)
                nn.init.constant_(lin.bias, -r)
            else:
                nn.init.normal_(lin.weight, 0.0, (2.0 / out_dim) ** 0.5)
                nn.init.zeros_(lin.bias)
                if i == 0 or i == self.skip_at:
                    # the latent part of the input starts silent so all codes start as the sphere
                    lat = slice(3, 3 + self.config.latent_dim) if i == 0 else slice(in_dim - self.config.latent_dim, in_dim)
                    with torch.no_grad():
                        lin.weight[:, lat] = 0.0

    def forward(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Args:
            x: (..., 3) points in [-1, 1]³.
            z: (..., latent_dim) latent codes, broadcastable against x's leading dims.

        Returns:
            (...,) signed distances.
        """
        z = z.expand(*x.shape[:-1], z.shape[-1])
        inp = torch.cat([x, z], dim=-1)
        h = inp
        for i, lin in enumerate(self.layers):
            if i == self.skip_at:
                h = torch.cat([h, inp], dim=-1) / 2 ** 0.5
            h = lin(h)
            if i < len(self.layers) - 1:
                h = self.act(h)
        return h[..., 0]

    def value_and_normal(self, x: torch.Tensor, z: torch.Tensor, create_graph: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """f(x, z) and ∇_x f(x, z) (not normalised) at (N, 3) points."""
        with torch.enable_grad():
            x = x.detach().requires_grad_(True) if not x.requires_grad else x
            f = self(x, z)
            (g,) = torch.autograd.grad(f.sum(), x, create_graph=create_graph)
        return f, g


def sdf_loss(model: GarmentSDF, z: torch.Tensor, x_vol: torch.Tensor, s_vol: torch.Tensor,
             x_surf: torch.Tensor, n_surf: torch.Tensor, lambda_grad: float = 0.1, lambda_reg: float = 1e-3,
             clamp: float | None = None) -> dict[str, torch.Tensor]:
    """Eq. 2–3 for one batch of garments.

    Args:
        z: (G, latent) codes of the garments in the batch.
        x_vol, s_vol: (G, Nv, 3) volume points and (G, Nv) their signed distances.
        x_surf, n_surf: (G, Ns, 3) surface points of M_clean and their unit normals.
        lambda_grad: weight of L_grad (normals on X_s, eikonal on X_v). (Default: 0.1)
        lambda_reg: weight of ‖z‖². (Default: 1e-3)
        clamp: L1 of Eq. 2 on distances clamped to ±clamp (DeepSDF); None: the plain L1
            (the paper's). Do not combine a clamp with the eikonal term: the clamped target
            asks only "≥ clamp" far from the garment while the eikonal term asks for unit
            slope, and the network meets both with thin ghost shells of other garments
            (measured: shorts decoded with trouser legs, recon CD up to 503 ×10⁻⁴ on shorts and 95
            on tanks with the clamp, ≤ 1.41 unclamped; per garment in ``dig eval models --tables
            recon``'s JSON; docs/results.md). (Default: None)

    Returns:
        dict with 'loss' and its terms 'sdf', 'normal', 'eikonal', 'reg'.
    """
    g = z.shape[0]
    zs = z[:, None, :]
    xv = x_vol.detach().requires_grad_(True)
    xs = x_surf.detach().requires_grad_(True)
    fv = model(xv, zs)
    fs = model(xs, zs)
    (gv,) = torch.autograd.grad(fv.sum(), xv, create_graph=True)
    (gs,) = torch.autograd.grad(fs.sum(), xs, create_graph=True)
    if clamp:
        l_sdf = (fv.clamp(-clamp, clamp) - s_vol.clamp(-clamp, clamp)).abs().mean() + fs.abs().mean()
    else:
        l_sdf = (fv - s_vol).abs().mean() + fs.abs().mean()
    l_normal = ((gs - n_surf) ** 2).sum(-1).mean()
    l_eik = ((gv.norm(dim=-1) - 1.0) ** 2).mean()
    l_reg = (z ** 2).sum(-1).mean() if g else z.new_zeros(())
    loss = l_sdf + lambda_grad * (l_normal + l_eik) + lambda_reg * l_reg
    return {"loss": loss, "sdf": l_sdf.detach(), "normal": l_normal.detach(), "eikonal": l_eik.detach(), "reg": l_reg.detach()}
