"""The fit's state: the optimised body, the latent pose, each garment's caches, the result."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from dig_models.garment_model import GarmentModel
from dig_models.skinning import DrapeInputs
from fitting.camera import Camera
from fitting.labels import DIG_CLASSES

LABEL_OF = {name: i for i, name in enumerate(DIG_CLASSES)}  # class name -> render channel


@dataclass
class BodyParams:
    """Optimised body parameters (batch 1) and the focal factor."""

    betas: torch.Tensor        # (1, nb)
    pose: torch.Tensor         # (1, J, 3) axis-angle, relative to the canonical pose
    transl: torch.Tensor       # (1, 3) camera frame
    log_focal: torch.Tensor    # () log of the focal factor s

    def tensors(self) -> dict[str, torch.Tensor]:
        return {"betas": self.betas, "pose": self.pose, "transl": self.transl, "log_focal": self.log_focal}


@dataclass
class LatentPose:
    """The body joints as θ = decode(z) ∘ δ (``FitConfig.pose_space='latent'``), batch 1."""

    z: torch.Tensor         # (1, latent_dim)
    residual: torch.Tensor  # (1, J-1, 3) axis-angle δ

    def tensors(self) -> list[torch.Tensor]:
        return [self.z, self.residual]


@dataclass
class GarmentState:
    """One garment being fitted: its model, latent, and the current extraction's caches."""

    model: GarmentModel
    z: torch.Tensor                      # (D,) latent, optimised
    z_prior: torch.Tensor | None = None  # (D,) centre of the latent regulariser (default: the mean code)
    vertices: torch.Tensor | None = None  # (V, 3) canonical metres of the last extraction
    faces: torch.Tensor | None = None
    normals_n: torch.Tensor | None = None  # (V, 3) ∇f in normalised space
    f_extracted: torch.Tensor | None = None  # (V,) f(x, z_e) at the extraction (≈ 0: on the surface)
    inputs: DrapeInputs | None = None
    extractions: int = 0
    cache: DrapeInputs | None = None      # skinning inputs of every point evaluated so far
    evaluated_points: int = 0             # points the skinning MLPs ran on


@dataclass
class FitResult:
    """What :meth:`Fitter.run` returns; tensors detached, camera frame."""

    body: BodyParams
    garments: dict[str, GarmentState]
    body_vertices: torch.Tensor
    garment_vertices: dict[str, torch.Tensor]
    camera: Camera
    masks: torch.Tensor                    # (H, W, 3) final render
    target: torch.Tensor                   # (H, W, 3)
    iou: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    interpenetration: dict[str, float] = field(default_factory=dict)  # IR (%) per garment vs the fitted body
    latent_search: dict[str, dict] = field(default_factory=dict)  # per garment: candidates' losses, the one chosen
    limb_flips: list[str] = field(default_factory=list)  # depth flips kept, "joint:upper|lower|both"
    pose_space: dict = field(default_factory=dict)  # the body stage's parametrisation; 'best': both branches' scores
    stage_iou: dict = field(default_factory=dict)  # per stage: IoU per class (and person) of its last render
