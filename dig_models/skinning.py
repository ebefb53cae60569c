"""The learned garment skinning field and the draping function M_G (paper Eq. 6–7).

    M_G(x, β, θ) = W(x + Δx_β(x) + Δx_θ(x), J(β), θ, 𝒲(x))
    𝒲(x) = w(x) 𝒲,   Δx_β(x) = w(x) B_s(β)                         (Eq. 7)

x is a point of the canonical space (mean body, canonical pose; body world frame,
metres). w(x) ∈ R^{N_B} is a softmax MLP over the body's vertices (:class:`SkinningWeightField`),
trained with KL to w̄(x) (Eq. 8–9); Δx_θ is the pose displacement of Bertiche et al.
(:class:`PoseDisplacement`): a pose encoder gives an embedding e(θ), a point MLP gives
pose matrices M(x), and Δx_θ(x) = M(x) e(θ).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dig_models.body.base import BodyModel, BodyOutput
from dig_models.body.lbs import linear_blend_skinning, pose_to_rotmat, rotmat_to_6d
from dig_models.denormals import flush_denormals


def positional_encoding(x: torch.Tensor, num_freqs: int) -> torch.Tensor:
    """(..., 3) → (..., 3 + 6 num_freqs): x, sin(2^k π x), cos(2^k π x)."""
    if num_freqs == 0:
        return x
    freqs = (2.0 ** torch.arange(num_freqs, dtype=x.dtype, device=x.device)) * torch.pi
    xf = x[..., None, :] * freqs[:, None]  # (..., K, 3)
    return torch.cat([x, torch.sin(xf).flatten(-2), torch.cos(xf).flatten(-2)], dim=-1)


def mlp(d_in: int, width: int, depth: int, d_out: int, act=nn.ReLU) -> nn.Sequential:
    """``depth`` hidden layers of ``width`` with ``act``, then a linear output layer."""
    layers, d = [], d_in
    for _ in range(depth):
        layers += [nn.Linear(d, width), act()]
        d = width
    layers.append(nn.Linear(d, d_out))
    return nn.Sequential(*layers)


@dataclass(frozen=True)
class SkinningConfig:
    """Args:
        num_body_vertices: N_B (13,718 for Anny).
        num_pose_joints: joints fed to the pose encoder (all but the root).
        weight_width / weight_depth: the w(x) MLP. (Default: 256 / 4)
        weight_freqs: positional-encoding frequencies of w(x)'s input. (Default: 4)
        pose_embedding: size of e(θ). (Default: 32)
        pose_width / pose_depth: both Δx_θ MLPs. (Default: 256 / 3)
        pose_freqs: positional-encoding frequencies of the pose-matrix MLP. (Default: 6)
        encoder_depth: hidden layers of the pose encoder, −1: ``pose_depth``; 0 makes e(θ)
            linear in the joints' 6D rotations, so Δx_θ is bilinear in M(x) and the rotations,
            like SMPL's pose-corrective blend shapes. (Default: −1)
        encoder_joints: indices (into the body's joints, root = 0 excluded) of the joints whose
            rotations the pose encoder sees; empty: all but the root. (Default: ())
        pose_members: Δx_θ networks averaged (:class:`PoseDisplacementEnsemble`); 1: the
            paper's single network. (Default: 1)
    """

    num_body_vertices: int
    num_pose_joints: int
    weight_width: int = 256
    weight_depth: int = 4
    weight_freqs: int = 4
    pose_embedding: int = 32
    pose_width: int = 256
    pose_depth: int = 3
    pose_freqs: int = 6
    encoder_depth: int = -1
    encoder_joints: tuple[int, ...] = ()
    pose_members: int = 1

    def __post_init__(self):
        object.__setattr__(self, "encoder_joints", tuple(int(j) for j in self.encoder_joints))  # JSON gives a list
        if self.pose_members < 1:
            raise ValueError(f"pose_members must be ≥ 1, got {self.pose_members}")


class SkinningWeightField(nn.Module):
    """w(x): canonical points (..., 3) → (..., N_B) weights over body vertices (rows sum to 1)."""

    def __init__(self, config: SkinningConfig):
        super().__init__()
        self.config = config
        self.net = mlp(3 + 6 * config.weight_freqs, config.weight_width, config.weight_depth, config.num_body_vertices)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(positional_encoding(x, self.config.weight_freqs))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.logits(x), dim=-1)


class PoseDisplacement(nn.Module):
    """Δx_θ(x) = M(x) e(θ) in the canonical space.

    ``pose`` is (B, J, 3|6) or (B, J, 3, 3) relative to the canonical pose; the root
    (global orientation) is dropped, so Δx_θ depends on the articulation only, and with
    ``encoder_joints`` only on the joints listed (those that move the garment class: the train
    set's sequences each follow one path through 3 key poses, and an encoder that sees every
    joint can tell them apart by, say, the legs under a t-shirt, and learn each sequence's cloth
    dynamics instead of the pose's).
    """

    def __init__(self, config: SkinningConfig):
        super().__init__()
        self.config = config
        e = config.pose_embedding
        depth = config.pose_depth if config.encoder_depth < 0 else config.encoder_depth
        joints = list(config.encoder_joints)
        if any(not 1 <= j <= config.num_pose_joints for j in joints):
            raise ValueError(f"encoder_joints {joints}: indices must lie in 1..{config.num_pose_joints}")
        self.register_buffer("joint_index", torch.tensor(joints or range(1, config.num_pose_joints + 1),
                                                         dtype=torch.long), persistent=False)
        self.encoder = mlp(6 * len(self.joint_index), config.pose_width, depth, e)
        # the point MLP of M(x); the name ``blend`` is in the state-dict keys of the saved files
        self.blend = mlp(3 + 6 * config.pose_freqs, config.pose_width, config.pose_depth, 3 * e)
        # start from zero displacement: the draping then equals skinning alone
        nn.init.zeros_(self.blend[-1].weight)
        nn.init.zeros_(self.blend[-1].bias)

    def embed(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, J, ·) pose → (B, E) embedding e(θ)."""
        rot = pose_to_rotmat(pose)[:, self.joint_index]
        feat = rotmat_to_6d(rot) - rotmat_to_6d(torch.eye(3, dtype=rot.dtype, device=rot.device))
        return self.encoder(feat.flatten(1))

    def pose_matrices(self, x: torch.Tensor) -> torch.Tensor:
        """(..., 3) canonical points → (..., 3, E) pose matrices M(x)."""
        m = self.blend(positional_encoding(x, self.config.pose_freqs))
        return m.reshape(*x.shape[:-1], 3, self.config.pose_embedding)

    def forward(self, x: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """x (B or 1, N, 3), pose (B, J, ·) → (B, N, 3)."""
        return torch.einsum("bnke,be->bnk", self.pose_matrices(x).expand(pose.shape[0], -1, -1, -1), self.embed(pose))


class PoseDisplacementEnsemble(nn.Module):
    """Δx_θ(x) = (1/K) Σ_k M_k(x) e_k(θ): the mean of K :class:`PoseDisplacement` networks
    trained alike (on different data or seeds).

    It exposes the single network's interface: ``pose_matrices`` concatenates the members'
    M_k(x) along the embedding axis and ``embed`` their e_k(θ)/K, so M(x) e(θ) is the mean,
    and draping, caching and fitting use it unchanged. Why: on unseen garments and motions (TEST
    HARD) the shipped pair's mean draped with ED 38.8 / 26.3 mm (upper / lower) where each alone
    gave 40.0 and 40.2 / 27.0 and 27.9 mm: their errors are partly independent (``dig eval models
    --weights DIR --tables deform_hard --max-frames 4``, DIR holding the ensemble or one member;
    the garment model card, docs/results.md). It costs K times the Δx_θ MLP passes.
    """

    def __init__(self, config: SkinningConfig):
        super().__init__()
        self.config = config
        self.members = nn.ModuleList(PoseDisplacement(config) for _ in range(config.pose_members))

    def embed(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, J, ·) pose → (B, K·E): the members' embeddings, each divided by K."""
        return torch.cat([m.embed(pose) for m in self.members], dim=-1) / len(self.members)

    def pose_matrices(self, x: torch.Tensor) -> torch.Tensor:
        """(..., 3) canonical points → (..., 3, K·E)."""
        return torch.cat([m.pose_matrices(x) for m in self.members], dim=-1)

    forward = PoseDisplacement.forward


def pose_displacement_module(config: SkinningConfig) -> nn.Module:
    """Δx_θ for ``config``: one network, or the mean of ``pose_members`` of them."""
    return PoseDisplacement(config) if config.pose_members == 1 else PoseDisplacementEnsemble(config)


@dataclass
class DrapeInputs:
    """Per-point quantities that depend on canonical points only: cache them between
    re-extractions of a garment (each costs an MLP pass).

    w(x) is kept sparse — its ``top_k`` largest entries, renormalised — because a dense
    (N, N_B) matrix is ~0.8 GB for 15k points; 𝒲(x) = w(x)𝒲 is computed from the dense row.

    Attributes:
        points: (1, N, 3) canonical points x.
        skin_weights: (N, J) 𝒲(x).
        top_index: (N, k) body vertices of the largest w(x) entries; top_weight: (N, k).
        pose_matrices: (1, N, 3, E) M(x) of the pose displacement Δx_θ(x) = M(x) e(θ), or None
            without Δx_θ.
    """

    points: torch.Tensor
    skin_weights: torch.Tensor
    top_index: torch.Tensor
    top_weight: torch.Tensor
    pose_matrices: torch.Tensor | None = None


# points per chunk of the weight field: bounds the (chunk, N_B) softmax in memory
WEIGHT_CHUNK = 4096


class GarmentSkinning(nn.Module):
    """M_G for one garment class: a weight field, optionally a pose displacement.

    Args:
        config: :class:`SkinningConfig`.
        with_pose_displacement: build Δx_θ. (Default: True)
    """

    def __init__(self, config: SkinningConfig, with_pose_displacement: bool = True):
        super().__init__()
        self.config = config
        self.weight_field = SkinningWeightField(config)
        self.pose_displacement = pose_displacement_module(config) if with_pose_displacement else None

    def prepare(self, body: BodyModel, points: torch.Tensor, top_k: int = 32) -> DrapeInputs:
        """Evaluate the point MLPs at (N, 3) canonical points (no gradient w.r.t. them)."""
        x = points.detach().reshape(-1, 3)
        sw, ti, tw = [], [], []
        with flush_denormals():  # a sixth of the softmax's outputs are denormal: 5× faster flushed
            for i in range(0, x.shape[0], WEIGHT_CHUNK):
                w = self.weight_field(x[i : i + WEIGHT_CHUNK])
                sw.append(w @ body.skinning_weights)
                v, idx = w.topk(min(top_k, w.shape[-1]), dim=-1)
                ti.append(idx)
                tw.append(v / v.sum(-1, keepdim=True))
            pm = self.pose_displacement.pose_matrices(x[None]) if self.pose_displacement is not None else None
        return DrapeInputs(x[None], torch.cat(sw), torch.cat(ti), torch.cat(tw), pm)

    def forward(self, body: BodyModel, inputs: DrapeInputs, betas: torch.Tensor, pose: torch.Tensor,
                body_out: BodyOutput | None = None, points: torch.Tensor | None = None) -> torch.Tensor:
        """Drape canonical points (Eq. 6); see :func:`drape`."""
        return drape(body, inputs, betas, pose, body_out, points, self.pose_displacement)


def drape(body: BodyModel, inputs: DrapeInputs, betas: torch.Tensor, pose: torch.Tensor,
          body_out: BodyOutput | None = None, points: torch.Tensor | None = None,
          pose_displacement: PoseDisplacement | None = None) -> torch.Tensor:
    """M_G(x, β, θ) = W(x + Δx_β(x) + Δx_θ(x), J(β), θ, 𝒲(x)).

    Args:
        body: the body model (its B_s and transforms).
        inputs: cached per-point quantities (:meth:`GarmentSkinning.prepare` or
            :func:`closest_vertex_inputs`).
        betas, pose: (B, ·) body parameters (pose relative to the canonical pose).
        body_out: ``body(betas, pose, transl)`` when already computed (its transforms,
            translation included, are used).
        points: (1 or B, N, 3) points to use instead of ``inputs.points`` — e.g. the
            differentiable-surface vertices, equal in value, carrying ∂x/∂z.
        pose_displacement: Δx_θ's module when ``inputs.pose_matrices`` is set.

    Returns:
        (B, N, 3) posed points.
    """
    if body_out is None:
        body_out = body(betas, pose)
    x = inputs.points if points is None else points
    bs = body.shape_displacement(betas)                                  # (B, N_B, 3)
    x = x + (bs[:, inputs.top_index] * inputs.top_weight[None, ..., None]).sum(2)  # + Δx_β = w(x) B_s(β)
    if inputs.pose_matrices is not None and pose_displacement is not None:
        e = pose_displacement.embed(pose)
        x = x + torch.einsum("bnke,be->bnk", inputs.pose_matrices.expand(e.shape[0], -1, -1, -1), e)  # + Δx_θ
    return linear_blend_skinning(x, inputs.skin_weights, body_out.transforms)


def closest_vertex_inputs(body: BodyModel, points: torch.Tensor) -> DrapeInputs:
    """The SMPLicit-style baseline as :class:`DrapeInputs`: each point takes the skinning
    weights and shape displacement of its closest canonical body vertex (mean body), no Δx_θ."""
    from scipy.spatial import cKDTree

    with torch.no_grad():
        rest = body.rest_vertices(torch.zeros(1, body.num_betas, dtype=body.dtype, device=body.device))[0]
        _, idx = cKDTree(rest.cpu().numpy()).query(points.detach().reshape(-1, 3).cpu().numpy())
    nearest = torch.as_tensor(idx, dtype=torch.long, device=body.device)
    x = points.detach().reshape(1, -1, 3)
    return DrapeInputs(x, body.skinning_weights[nearest], nearest[:, None], torch.ones(len(nearest), 1, dtype=x.dtype))


def closest_vertex_skinning(body: BodyModel, points: torch.Tensor, betas: torch.Tensor,
                            body_out: BodyOutput) -> torch.Tensor:
    """The baseline draping of (N, 3) canonical points: (B, N, 3) posed points."""
    return drape(body, closest_vertex_inputs(body, points), betas, None, body_out)
