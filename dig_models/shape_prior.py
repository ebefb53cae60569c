"""Shape prior for Anny's β (six phenotypes = sigmoid(β)): keeps a fitted body plausible.

Anny ships shape statistics (``anny/data/shape_calibration/{boys,girls}.pth``, calibrated on
WHO height-for-age data): per sex, Beta distributions of height, weight, muscle and
proportions conditioned on the age phenotype. Only the height ones are peaked (α, β ≈ 14–66);
the weight and muscle ones have α or β below 1 (U-shaped, their log-density is lowest at
mid-range and tends to −∞ at 0 and 1), so as energies they would push a fit to the extremes;
proportions are uniform. The energy therefore combines

* ``height``: −log Beta(height; α(age, sex), β(age, sex)) from Anny's calibration, with the
  boys' and girls' densities mixed by the gender phenotype (0 = male, 1 = female, as in Anny);
* ``box``: a quadratic penalty on β beyond logit(0.05) and logit(0.95), so no phenotype
  leaves [0.05, 0.95], where Anny's blend shapes extrapolate;
* ``gauss``: ‖β − β̄‖² / (2 σ²), a pull to the typical adult β̄ (age phenotype 0.75,
  the fit's initial body and the centre of the training bodies). Centred at β = 0 (age phenotype 0.5, a 13-year-old) it pulled fitted
  adults younger, i.e. smaller and, to keep their silhouette, nearer the camera: 0.2–0.33 m
  too near on 4 ``dig eval synthetic`` items.

Energy per body, (B,); differentiable in β.

Defaults (what ``dig fit`` uses): the Gaussian with σ = 0.5 centred at the typical adult — the
distribution of the bodies the garment models were trained on (``data.make.body_shape``) —
and the box; the height term is off (``w_height`` 0). From one image, body size and camera
distance trade off, so the prior decides the size: Anny's WHO calibration puts an adult's
height phenotype near 0.4 with a spread of ~0.05, and pulled fitted bodies shorter and, to keep
their silhouette, nearer the camera. On 4 ``dig eval synthetic`` items (body fitted from a
perturbed start) turning it off and σ 1.5 → 0.5 gave body MVE 170 / 81 / 214 / 120 mm instead of
299 / 149 / 349 / 117, and garment CD 274 / 66 / 373 / 375 instead of 1056 / 163 / 1340 / 75
(×10⁻⁴ m²). Set ``w_height`` 1 for photos of people whose heights follow that calibration.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")


@dataclass(frozen=True)
class ShapePriorConfig:
    """Weights and limits of the energy terms (see the module docstring).

    Attributes:
        low, high: phenotype box. (Default: 0.05, 0.95)
        sigma: std of the Gaussian on β. (Default: 0.5, the training bodies' spread)
        centre: its mean β̄, one logit per phenotype. (Default: the typical adult, age logit(0.75))
        w_box, w_height, w_gauss: term weights. (Default: 10, 0, 1; see the module docstring)
    """

    low: float = 0.05
    high: float = 0.95
    sigma: float = 0.5
    centre: tuple[float, ...] = (0.0, math.log(3.0), 0.0, 0.0, 0.0, 0.0)
    w_box: float = 10.0
    w_height: float = 0.0
    w_gauss: float = 1.0


def _interp(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
    """Piecewise-linear interpolation like ``numpy.interp`` (clamped at the ends), differentiable in x."""
    x = x.clamp(float(xp[0]), float(xp[-1]))
    i = torch.searchsorted(xp, x.detach().contiguous(), right=True).clamp(1, len(xp) - 1)
    x0, x1, f0, f1 = xp[i - 1], xp[i], fp[i - 1], fp[i]
    return f0 + (f1 - f0) * (x - x0) / (x1 - x0)


def _load_height_calibration() -> dict[str, torch.Tensor]:
    from dig_models.warp_setup import quiet_warp

    quiet_warp()  # importing anny initialises warp
    import anny.paths

    root = Path(anny.paths.get_anny_root_dir()) / "data" / "shape_calibration"
    out = {}
    for sex in ("boys", "girls"):
        path = root / f"{sex}.pth"
        try:
            d = torch.load(path, weights_only=True, map_location="cpu")["conditional_height_distribution"]
        except (OSError, KeyError, RuntimeError) as e:
            raise RuntimeError(f"{path}: cannot read Anny's height calibration ({e}); reinstall anny") from None
        for k in ("age_anchors", "alpha_anchors", "beta_anchors"):
            out[f"{sex}_{k}"] = d[k].double()
    return out


class ShapePrior(nn.Module):
    """Plausibility energy of Anny shapes β. See the module docstring.

    Args:
        config: :class:`ShapePriorConfig`. (Default: its defaults)
    """

    def __init__(self, config: ShapePriorConfig = ShapePriorConfig()):
        super().__init__()
        if not 0.0 < config.low < config.high < 1.0:
            raise ValueError(f"shape prior box must satisfy 0 < low < high < 1, got {config.low}, {config.high}")
        self.config = config
        for k, v in _load_height_calibration().items():
            self.register_buffer(k, v, persistent=False)

    def height_log_prob(self, phenotypes: torch.Tensor) -> torch.Tensor:
        """(B, 6) phenotypes → (B,) log-density of the height given age and gender."""
        g, age, h = phenotypes[:, 0], phenotypes[:, 1], phenotypes[:, 4]
        dt = phenotypes.dtype
        logp = []
        for sex in ("boys", "girls"):
            xp = getattr(self, f"{sex}_age_anchors").to(dt)
            a = _interp(age, xp, getattr(self, f"{sex}_alpha_anchors").to(dt))
            b = _interp(age, xp, getattr(self, f"{sex}_beta_anchors").to(dt))
            logp.append(torch.distributions.Beta(a, b).log_prob(h.clamp(1e-6, 1 - 1e-6)))
        # mix the two densities by the gender phenotype (a log of a convex combination)
        w = torch.stack([1.0 - g, g], dim=-1).clamp(1e-6, 1.0)
        return torch.logsumexp(torch.stack(logp, -1) + torch.log(w), dim=-1)

    def terms(self, betas: torch.Tensor) -> dict[str, torch.Tensor]:
        """The energy's terms, each (B,), unweighted."""
        if betas.ndim != 2 or betas.shape[1] != len(PHENOTYPES):
            raise ValueError(f"betas must be (B, {len(PHENOTYPES)}) Anny phenotype logits, got {tuple(betas.shape)}")
        c = self.config
        lo, hi = math.log(c.low / (1 - c.low)), math.log(c.high / (1 - c.high))
        box = (torch.relu(lo - betas) ** 2 + torch.relu(betas - hi) ** 2).sum(-1)
        height = -self.height_log_prob(torch.sigmoid(betas))
        gauss = ((betas - betas.new_tensor(c.centre)) ** 2).sum(-1) / (2 * c.sigma**2)
        return {"box": box, "height": height, "gauss": gauss}

    def energy(self, betas: torch.Tensor) -> torch.Tensor:
        """(B, 6) β → (B,) weighted energy; lower is more plausible."""
        t = self.terms(betas)
        c = self.config
        return c.w_box * t["box"] + c.w_height * t["height"] + c.w_gauss * t["gauss"]

    def forward(self, betas: torch.Tensor) -> torch.Tensor:
        return self.energy(betas)
