"""SMPL from a user's own model file, as a :class:`BodyModel` (optional backend).

SMPL is licence-gated, so no model file ships; a user who has one passes its path.
Accepted: ``.npz`` or ``.pkl`` with ``v_template`` (V, 3), ``shapedirs`` (V, 3, NB),
``posedirs`` (V, 3, 9(J−1)) or (3V, 9(J−1)), ``J_regressor`` (J, V) (dense or
scipy-sparse), ``weights`` (V, J), ``kintree_table`` (2, J) and ``f`` (F, 3).
Official ``.pkl`` files hold chumpy arrays: install ``chumpy`` to read them, or
convert once to ``.npz``.

The body is standard SMPL (shape blend shapes, pose blend shapes, LBS) in SMPL's own
frame (y up, facing +z), shifted so that the rest pelvis is at the origin.
"""
from __future__ import annotations

import math
import pickle
from pathlib import Path

import numpy as np
import torch

from dig_models.body.base import BodyModel, canonical_rotations_from_rotvecs
from dig_models.body.lbs import forward_kinematics

SMPL_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")
SMPL_JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)
_DEG = math.pi / 180.0
# SMPL's rest is a T-pose with the legs together; spread the legs as for Anny.
CANONICAL_ROTVECS = {"left_hip": (0.0, 0.0, 12.0 * _DEG), "right_hip": (0.0, 0.0, -12.0 * _DEG)}


def _dense(a) -> np.ndarray:
    if hasattr(a, "toarray"):  # scipy.sparse
        a = a.toarray()
    if hasattr(a, "r"):  # chumpy
        a = a.r
    return np.asarray(a)


def load_smpl_file(path: str | Path) -> dict[str, np.ndarray]:
    """Read an SMPL model file into plain arrays.

    Raises:
        FileNotFoundError / ValueError naming the file and what is wrong.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: SMPL model file not found")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=True) as z:
                raw = {k: z[k] for k in z.files}
        elif path.suffix == ".pkl":
            with open(path, "rb") as fh:
                raw = pickle.load(fh, encoding="latin1")
        else:
            raise ValueError(f"{path}: SMPL model must be .npz or .pkl, got {path.suffix!r}")
    except ModuleNotFoundError as e:
        raise ValueError(f"{path}: needs module {e.name!r} to unpickle (pip install chumpy, or convert to .npz)") from None
    except (OSError, pickle.UnpicklingError, EOFError, ValueError) as e:
        if isinstance(e, ValueError) and str(e).startswith(str(path)):
            raise
        raise ValueError(f"{path}: not a readable SMPL model file ({e})") from None
    missing = [k for k in SMPL_KEYS if k not in raw]
    if missing:
        raise ValueError(f"{path}: SMPL model lacks {', '.join(missing)}")
    d = {k: _dense(raw[k]) for k in SMPL_KEYS}
    nv = d["v_template"].shape[0]
    nj = d["weights"].shape[1]
    d["posedirs"] = d["posedirs"].reshape(nv, 3, -1)
    d["shapedirs"] = d["shapedirs"].reshape(nv, 3, -1)
    if d["J_regressor"].shape != (nj, nv) or d["posedirs"].shape[2] != 9 * (nj - 1):
        raise ValueError(f"{path}: inconsistent SMPL arrays (J_regressor {d['J_regressor'].shape}, "
                         f"weights {d['weights'].shape}, posedirs {d['posedirs'].shape})")
    return d


class SMPLBody(BodyModel):
    """SMPL with the DIG interface.

    Args:
        model_path: the user's SMPL ``.npz``/``.pkl``.
        num_betas: shape components used (at most those in the file). (Default: 10)
        dtype: buffer dtype. (Default: float32)
    """

    name = "smpl"

    def __init__(self, model_path: str | Path, num_betas: int = 10, dtype: torch.dtype = torch.float32):
        super().__init__()
        d = load_smpl_file(model_path)
        nj = d["weights"].shape[1]
        self.num_betas = min(int(num_betas), d["shapedirs"].shape[2])
        parents = d["kintree_table"][0].astype(np.int64).tolist()
        parents[0] = -1
        self.parents = parents
        self.joint_names = list(SMPL_JOINT_NAMES) if nj == 24 else [f"joint_{i}" for i in range(nj)]
        t = lambda a, dt=dtype: torch.as_tensor(np.ascontiguousarray(a), dtype=dt)  # noqa: E731
        self.register_buffer("v_template", t(d["v_template"]), persistent=False)
        self.register_buffer("shapedirs", t(d["shapedirs"][:, :, : self.num_betas]), persistent=False)
        self.register_buffer("posedirs", t(d["posedirs"]), persistent=False)
        self.register_buffer("J_regressor", t(d["J_regressor"]), persistent=False)
        self.register_buffer("skinning_weights", t(d["weights"]), persistent=False)
        self.register_buffer("faces", t(d["f"], torch.int64), persistent=False)
        self.register_buffer(
            "canonical_rotations",
            canonical_rotations_from_rotvecs(self.joint_names, CANONICAL_ROTVECS, dtype),
            persistent=False,
        )

    def _articulate(self, betas, local_rot):
        batch = betas.shape[0]
        # 1. shape blend shapes: v_shaped[b, v, k] = v_template[v, k] + sum_l shapedirs[v, k, l] betas[b, l]
        v_shaped = self.v_template + torch.einsum("vkl,bl->bvk", self.shapedirs, betas)
        # 2. rest joints regressed from the shaped mesh: (B, J, 3)
        joints = torch.einsum("jv,bvk->bjk", self.J_regressor, v_shaped)
        # 3. pose blend shapes from (R_j − I), j ≥ 1: (B, 9(J−1))
        eye = torch.eye(3, dtype=betas.dtype, device=betas.device)
        feat = (local_rot[:, 1:] - eye).reshape(batch, -1)
        v_posed = v_shaped + torch.einsum("vkp,bp->bvk", self.posedirs, feat)
        # 4. kinematic chain and LBS
        posed_joints, skin = forward_kinematics(local_rot, joints, self.parents)
        verts = torch.einsum("vj,bjik->bvik", self.skinning_weights, skin)
        verts = torch.einsum("bvik,bvk->bvi", verts[..., :3, :3], v_posed) + verts[..., :3, 3]
        # 5. root joint at the origin (its rest position, shape-dependent)
        root = joints[:, :1]
        skin = skin.clone()
        skin[..., :3, 3] = skin[..., :3, 3] - root[:, 0, None] + torch.einsum("bjik,bk->bji", skin[..., :3, :3], root[:, 0])
        return verts - root, posed_joints - root, skin
