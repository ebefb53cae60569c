"""Body models behind one interface (:class:`BodyModel`): Anny (default) and SMPL."""
from __future__ import annotations

import torch

from dig_models.body.base import BodyModel, BodyOutput

DEFAULT_BODY = "anny"

__all__ = ["BodyModel", "BodyOutput", "load_body_model", "DEFAULT_BODY"]


def load_body_model(spec: str = DEFAULT_BODY, dtype: torch.dtype = torch.float32) -> BodyModel:
    """A body model from a spec string.

    Args:
        spec: ``'anny'`` (rig cmu_mb), ``'anny:RIG'``, or ``'smpl:PATH'`` to a user's SMPL
            ``.npz``/``.pkl``.
        dtype: float dtype. (Default: float32)
    """
    kind, _, arg = spec.partition(":")
    if kind == "anny":
        from dig_models.body.anny_body import AnnyBody

        return AnnyBody(rig=arg or "cmu_mb", dtype=dtype)
    if kind == "smpl":
        if not arg:
            raise ValueError("body model 'smpl' needs a model file: use 'smpl:/path/to/SMPL_NEUTRAL.npz'")
        from dig_models.body.smpl_body import SMPLBody

        return SMPLBody(arg, dtype=dtype)
    raise ValueError(f"Unknown body model {spec!r}. Expected 'anny', 'anny:RIG' or 'smpl:PATH'")
