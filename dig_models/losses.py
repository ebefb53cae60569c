"""Losses of the skinning model (paper Eq. 8–13), pure tensor functions.

* :func:`skinning_kl` — KL(w̄ ‖ w) between sparse targets w̄(x) and the softmax field w(x) (Eq. 9).
* :func:`deform_loss` — L_deform: L1 on garment vertices + the off-surface consistency term (Eq. 12).
* :func:`interp_loss` — L_interp: hinge on the posed body's SDF with margin ε_SDF (Eq. 13).
* :func:`order_loss` — L_order: pairs sharing their closest garment vertex keep their order (Eq. 14).
* :func:`order_pairs` — the pair set O of Eq. 14 from canonical points.

Sums of the paper are means here (batch sizes then do not change the balance of the terms);
the weights λ_deform, λ_interp, λ_order (the paper's 1, 0.1, 0.01; ours 1, 10, 0.01) are applied by the trainer.
Body SDFs are negative inside (:mod:`dig_models.geometry.mesh_queries`).
"""
from __future__ import annotations

import numpy as np
import torch


def skinning_kl(logits: torch.Tensor, target_indices: torch.Tensor, target_weights: torch.Tensor) -> torch.Tensor:
    """KL(w̄ ‖ softmax(logits)) averaged over points, for top-k sparse targets.

    Args:
        logits: (P, N_B) pre-softmax outputs of w(x).
        target_indices: (P, k) int64 body-vertex indices of w̄'s non-zeros.
        target_weights: (P, k) their weights (rows sum to 1; zeros allowed).

    Returns:
        () the mean KL in nats; 0 when w = w̄ on the support and w vanishes elsewhere.
    """
    logp = torch.log_softmax(logits, dim=-1).gather(-1, target_indices)
    t = target_weights
    ent = torch.where(t > 0, t * torch.log(t.clamp_min(1e-30)), torch.zeros_like(t))
    return (ent - t * logp).sum(-1).mean()


def deform_loss(posed: torch.Tensor, target: torch.Tensor, dx_off: torch.Tensor | None = None,
                dx_closest: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """L_deform (Eq. 12).

    Args:
        posed: (B, N, 3) garment vertices draped by M_G; target: (B, N, 3) the recorded ones.
        dx_off: (B, M, 3) Δx_θ at points off the garment surface; dx_closest: (B, M, 3) Δx_θ at
            their closest garment vertices x_c (both None: no consistency term).

    Returns:
        dict with 'loss' (= 'surface' + 'consistency'), 'surface' (mean L1 distance, metres),
        'consistency' (mean |Δx_θ(x) − Δx_θ(x_c)|₁).
    """
    surf = (posed - target).abs().sum(-1).mean()
    cons = (dx_off - dx_closest).abs().sum(-1).mean() if dx_off is not None else posed.new_zeros(())
    return {"loss": surf + cons, "surface": surf, "consistency": cons}


def interp_loss(body_sdf: torch.Tensor, epsilon: float) -> torch.Tensor:
    """L_interp (Eq. 13): mean of max(0, ε_SDF − SDF_B(x̂)).

    Args:
        body_sdf: (...,) posed body SDF at draped points (metres, negative inside).
        epsilon: ε_SDF margin in metres; points farther than it outside the body cost nothing.
    """
    return torch.relu(epsilon - body_sdf).mean() if body_sdf.numel() else body_sdf.new_zeros(())


def order_loss(sdf_outer: torch.Tensor, sdf_inner: torch.Tensor) -> torch.Tensor:
    """L_order (Eq. 14): mean of max(0, SDF_B(x̂₂) − SDF_B(x̂₁)) over pairs.

    Args:
        sdf_outer: (..., P) body SDF after deformation of x₁, the point farther from the body
            in the canonical pose; sdf_inner: (..., P) that of x₂, the nearer one.

    Returns:
        () zero while every pair keeps its order, positive when an inner point ends farther out.
    """
    return torch.relu(sdf_inner - sdf_outer).mean() if sdf_outer.numel() else sdf_outer.new_zeros(())


def order_pairs(closest_vertex: np.ndarray, body_sdf: np.ndarray, max_pairs_per_vertex: int = 2,
                min_gap: float = 0.0, seed: int = 0) -> np.ndarray:
    """The pair set O of Eq. 14: points with the same closest garment vertex ψ, ordered by
    their canonical body SDF.

    Args:
        closest_vertex: (P,) int ψ(x) of each point.
        body_sdf: (P,) canonical body SDF of each point.
        max_pairs_per_vertex: pairs kept per garment vertex (random among the group's). (Default: 2)
        min_gap: keep pairs whose SDFs differ by more than this (metres). (Default: 0)
        seed: RNG seed of the choice.

    Returns:
        (Q, 2) int64 indices (outer x₁, inner x₂) with body_sdf[x₁] > body_sdf[x₂] + min_gap.
    """
    rng = np.random.default_rng(seed)
    psi = np.asarray(closest_vertex, dtype=np.int64)
    sdf = np.asarray(body_sdf, dtype=np.float64)
    order = np.argsort(psi, kind="stable")
    groups = np.split(order, np.flatnonzero(np.diff(psi[order])) + 1)
    pairs = []
    for g in groups:
        if len(g) < 2:
            continue
        i, j = np.triu_indices(len(g), 1)
        a, b = g[i], g[j]
        swap = sdf[a] < sdf[b]
        outer, inner = np.where(swap, b, a), np.where(swap, a, b)
        keep = sdf[outer] - sdf[inner] > min_gap
        outer, inner = outer[keep], inner[keep]
        if len(outer) > max_pairs_per_vertex:
            pick = rng.choice(len(outer), max_pairs_per_vertex, replace=False)
            outer, inner = outer[pick], inner[pick]
        pairs.append(np.stack([outer, inner], 1))
    return np.concatenate(pairs).astype(np.int64) if pairs else np.zeros((0, 2), np.int64)
