"""VPoser-style pose prior: a VAE over the body's joint rotations (paper Eq. 15, L_prior).

The prior models the *body* pose, joints 1..J-1 of θ (the root orientation θ_0 is left to
the fit, as in VPoser). Input: each joint's rotation as 6D (the first two matrix columns),
standardised with the training set's mean and spread; encoder MLP → N(μ, σ²) in R^32;
decoder MLP → 6D per joint → Gram–Schmidt → rotation matrices. For fitting it offers

* an energy ``energy(pose) = ‖μ_enc(θ)‖² + w‖R(θ) − R(decode(μ_enc(θ)))‖²`` (B,) (VPoser's
  ‖μ‖² plus a reconstruction term, see :meth:`PosePrior.energy`), differentiable w.r.t. the pose, and
* a latent parametrisation ``pose = decode(z)`` (root zero), so an optimiser may work in z, and
  its extension θ = decode(z) ∘ δ with a per-joint residual δ (:meth:`PosePrior.compose`,
  :meth:`PosePrior.split`, :meth:`PosePrior.residual_energy`): the image fit's
  ``FitConfig.pose_space='latent'``.

Trained by :mod:`dig_models.pose_prior_train` (``dig train pose-prior``); shipped weights
live in ``dig_models/weights/pose_prior/<name>.safetensors`` with their config in the
file's metadata, loaded with :func:`load_pose_prior`.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import roma
import torch
from torch import nn

from dig_models.body.lbs import pose_to_rotmat, rotmat_to_6d

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights" / "pose_prior"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class PosePriorConfig:
    """Architecture of the prior.

    Attributes:
        joint_names: the rig's J joint names, root first (the prior covers joints 1..J-1).
        latent_dim: size of z. (Default: 32, as VPoser)
        hidden: width of the encoder and decoder MLPs. (Default: 256)
        dropout: dropout between hidden layers while training. (Default: 0.1)
        body: the body spec the poses belong to (e.g. ``'anny'``, ``'smpl:PATH'``).
        energy_recon_weight: weight of the reconstruction term in :meth:`PosePrior.energy`.
            (Default: 1.0)
    """

    joint_names: tuple[str, ...]
    latent_dim: int = 32
    hidden: int = 256
    dropout: float = 0.1
    body: str = "anny"
    energy_recon_weight: float = 1.0

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_body_joints(self) -> int:
        return len(self.joint_names) - 1


def _mlp(sizes: list[int], dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers += [nn.LeakyReLU(0.2), nn.Dropout(dropout)]
    return nn.Sequential(*layers)


class PosePrior(nn.Module):
    """The VAE. See the module docstring.

    Args:
        config: :class:`PosePriorConfig`.
    """

    def __init__(self, config: PosePriorConfig):
        super().__init__()
        self.config = config
        d_in = 6 * config.num_body_joints
        h = config.hidden
        self.encoder = _mlp([d_in, h, h], config.dropout)
        self.encoder_head = nn.Linear(h, 2 * config.latent_dim)  # μ and pre-softplus σ
        self.decoder = _mlp([config.latent_dim, h, h, d_in], config.dropout)
        # input standardisation, set from the training data (:meth:`set_input_statistics`)
        self.register_buffer("input_mean", torch.zeros(d_in))
        self.register_buffer("input_std", torch.ones(d_in))

    # ------------------------------------------------------------------ helpers
    def _body_rotmats(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, J, 3|6) or (B, J, 3, 3) pose → (B, J-1, 3, 3) body-joint rotations."""
        rot = pose_to_rotmat(pose)
        if rot.shape[1] != self.config.num_joints:
            raise ValueError(f"pose has {rot.shape[1]} joints, the prior was trained on "
                             f"{self.config.num_joints} ({self.config.body})")
        return rot[:, 1:]

    def features(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, J, ...) pose → (B, 6(J-1)) standardised 6D features."""
        x = rotmat_to_6d(self._body_rotmats(pose)).flatten(1)
        return (x - self.input_mean) / self.input_std

    @torch.no_grad()
    def set_input_statistics(self, poses: torch.Tensor) -> None:
        """Standardise inputs with the mean and spread of (N, J, 3) training poses."""
        x = rotmat_to_6d(self._body_rotmats(poses.to(self.input_mean.dtype))).flatten(1)
        self.input_mean.copy_(x.mean(0))
        self.input_std.copy_(x.std(0).clamp_min(1e-2))  # near-constant channels (fingers) stay finite

    # ------------------------------------------------------------------ API
    def encode(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q(z | θ): mean and standard deviation, each (B, latent_dim)."""
        h = self.encoder_head(self.encoder(self.features(pose)))
        mu, s = h.chunk(2, dim=-1)
        return mu, nn.functional.softplus(s) + 1e-6

    def decode_rotmat(self, z: torch.Tensor) -> torch.Tensor:
        """(B, latent_dim) → (B, J, 3, 3) rotations, identity at the root."""
        six = self.decoder(z).reshape(z.shape[0], self.config.num_body_joints, 3, 2)
        body = roma.special_gramschmidt(six)
        root = torch.eye(3, dtype=body.dtype, device=body.device).expand(z.shape[0], 1, 3, 3)
        return torch.cat([root, body], dim=1)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(B, latent_dim) → (B, J, 3) axis-angle pose θ with θ_0 = 0."""
        return roma.rotmat_to_rotvec(self.decode_rotmat(z))

    def latent_energy(self, pose: torch.Tensor) -> torch.Tensor:
        """‖μ_enc(θ)‖², (B,): VPoser's energy. The root is ignored."""
        mu, _ = self.encode(pose)
        return (mu * mu).sum(-1)

    def energy(self, pose: torch.Tensor) -> torch.Tensor:
        """Prior energy, (B,); low for plausible body poses. The root is ignored.

        E(θ) = ‖μ‖² + w Σ_j ‖R_j(θ) − R_j(decode(μ))‖²_F with μ = μ_enc(θ), w =
        ``config.energy_recon_weight``: a negative-ELBO-like score. ‖μ‖² alone is blind
        to poses the encoder was never shown (random poses with joint angles up to 45°
        get a *lower* ‖μ‖² than held-out mocap in 62 % of pairs with the shipped CMU prior,
        88 % with the one trained without limb mixing); the decoder only produces plausible
        poses, so a pose it cannot reproduce costs more.
        """
        mu, _ = self.encode(pose)
        rot = self._body_rotmats(pose)
        rec = ((self.decode_rotmat(mu)[:, 1:] - rot) ** 2).sum((-1, -2, -3))
        return (mu * mu).sum(-1) + self.config.energy_recon_weight * rec

    # ------------------------------------------------ latent + residual parametrisation
    def compose(self, z: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        """θ = decode(z) ∘ δ: (B, latent_dim) and (B, J-1, 3) axis-angle residuals (each body
        joint's rotation after the decoded one, in the joint's frame) → (B, J, 3, 3), root
        identity."""
        dec = self.decode_rotmat(z)
        body = dec[:, 1:] @ roma.rotvec_to_rotmat(residual)
        return torch.cat([dec[:, :1], body], dim=1)

    def split(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The (z, δ) that :meth:`compose` turns back into ``pose``'s body joints: z = μ_enc(θ)
        and δ = decode(z)⁻¹ θ per joint (the part of θ the decoder does not reproduce)."""
        z, _ = self.encode(pose)
        rot = self._body_rotmats(pose)
        delta = roma.rotmat_to_rotvec(self.decode_rotmat(z)[:, 1:].transpose(-1, -2) @ rot)
        return z, delta

    def residual_cost(self, residual: torch.Tensor) -> torch.Tensor:
        """w Σ_j ‖R(δ_j) − I‖²_F, (B,), w = ``config.energy_recon_weight``: the reconstruction
        term of :meth:`energy` for a pose decode(z) ∘ δ (‖D R(δ) − D‖_F = ‖R(δ) − I‖_F)."""
        eye = torch.eye(3, dtype=residual.dtype, device=residual.device)
        return self.config.energy_recon_weight * ((roma.rotvec_to_rotmat(residual) - eye) ** 2).sum((-1, -2, -3))

    def residual_energy(self, z: torch.Tensor, residual: torch.Tensor, residual_weight: float = 1.0) -> torch.Tensor:
        """‖z‖² + ``residual_weight`` · :meth:`residual_cost`(δ), (B,): :meth:`energy` with z free
        instead of μ_enc(θ); at (z, δ) = :meth:`split`(θ) and weight 1 it equals ``energy(θ)``."""
        return (z * z).sum(-1) + residual_weight * self.residual_cost(residual)

    def reconstruct(self, pose: torch.Tensor) -> torch.Tensor:
        """decode(μ_enc(θ)) as (B, J, 3) axis-angle with θ's own root kept."""
        mu, _ = self.encode(pose)
        root = roma.rotmat_to_rotvec(pose_to_rotmat(pose)[:, :1])
        return torch.cat([root.to(mu.dtype), self.decode(mu)[:, 1:]], dim=1)

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """(n, J, 3) poses decoded from z ~ N(0, I)."""
        p = next(self.parameters())
        z = torch.randn(n, self.config.latent_dim, generator=generator, dtype=p.dtype).to(p.device)
        return self.decode(z)


def geodesic_degrees(pose_a: torch.Tensor, pose_b: torch.Tensor) -> torch.Tensor:
    """(B, J) angle in degrees between two poses' joint rotations."""
    return torch.rad2deg(roma.rotmat_geodesic_distance(pose_to_rotmat(pose_a), pose_to_rotmat(pose_b)))


def random_joint_angle_poses(n: int, num_joints: int, max_angle: float = math.pi / 2,
                             generator: torch.Generator | None = None) -> torch.Tensor:
    """(n, J, 3) poses whose body joints each turn about a uniform random axis by an angle
    uniform in [0, max_angle] (radians); root zero. The "random joint-angle poses" the prior
    must score worse than real ones."""
    axis = torch.randn(n, num_joints, 3, generator=generator)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(n, num_joints, 1, generator=generator) * max_angle
    pose = axis * angle
    pose[:, 0] = 0.0
    return pose


# ---------------------------------------------------------------------- I/O
def save_pose_prior(prior: PosePrior, path: str | Path, extra: dict | None = None,
                    dtype: torch.dtype = torch.float32) -> None:
    """Write weights + config (in the safetensors metadata) atomically."""
    from safetensors.torch import save_file

    from dig_models.files import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to(dtype).contiguous() for k, v in prior.state_dict().items()}
    meta = {"format_version": str(FORMAT_VERSION), "config": json.dumps(asdict(prior.config)),
            "info": json.dumps(extra or {})}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def prior_file(spec: str) -> Path:
    """The weights file ``spec`` names: a ``.safetensors`` path as is, else a shipped name
    (``FitConfig.pose_prior``)."""
    return Path(spec) if spec.endswith(".safetensors") else WEIGHTS_DIR / f"{spec}.safetensors"


def load_pose_prior(name: str = "cmu_mb", path: str | Path | None = None,
                    dtype: torch.dtype = torch.float32) -> PosePrior:
    """A trained prior, in eval mode with frozen parameters.

    Args:
        name: shipped weights ``dig_models/weights/pose_prior/<name>.safetensors``.
            (Default: ``'cmu_mb'``, Anny's cmu_mb rig trained on the CMU sample)
        path: a ``.safetensors`` file written by ``dig train pose-prior`` (overrides ``name``).
        dtype: parameter dtype. (Default: float32)

    Raises:
        FileNotFoundError / ValueError naming the file.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file, safe_open

    path = Path(path) if path is not None else WEIGHTS_DIR / f"{name}.safetensors"
    if not path.is_file():
        shipped = sorted(p.stem for p in WEIGHTS_DIR.glob("*.safetensors"))
        raise FileNotFoundError(f"{path}: pose prior weights not found (shipped: {', '.join(shipped) or 'none'})")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        state = load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise ValueError(f"{path}: not a readable safetensors file ({e})") from None
    if meta.get("format_version") != str(FORMAT_VERSION) or "config" not in meta:
        raise ValueError(f"{path}: not a pose prior of format {FORMAT_VERSION} (metadata {sorted(meta)})")
    cfg = json.loads(meta["config"])
    cfg["joint_names"] = tuple(cfg["joint_names"])
    prior = PosePrior(PosePriorConfig(**cfg))
    try:
        prior.load_state_dict({k: v.to(torch.float32) for k, v in state.items()})
    except RuntimeError as e:
        raise ValueError(f"{path}: weights do not match their config ({str(e).splitlines()[0]})") from None
    prior = prior.to(dtype).eval()
    for p in prior.parameters():
        p.requires_grad_(False)
    return prior


def pose_prior_info(name: str = "cmu_mb", path: str | Path | None = None) -> dict:
    """The training record stored with the weights (command, data, figures)."""
    from safetensors.torch import safe_open

    path = Path(path) if path is not None else WEIGHTS_DIR / f"{name}.safetensors"
    with safe_open(str(path), framework="pt") as f:
        return json.loads((f.metadata() or {}).get("info", "{}"))
