"""Reader of CLOTH3D sequences (Bertiche et al. 2020) for users who have the data and an SMPL file.

A CLOTH3D sample folder (e.g. ``01_01_s0/``) holds

* ``info.mat`` — MATLAB struct ``info``: ``poses`` (72, T) SMPL axis-angle, ``shape`` (10,) β,
  ``trans`` (3, T), ``gender`` (0 female, 1 male), ``zrot`` (rotation about the up axis applied
  to the whole sample), ``outfit`` (per garment: ``texture``, ``fabric``, …);
* ``<Garment>.obj`` — the garment's template in CLOTH3D's T-pose: the SMPL body of shape β with
  the root rotated by π/2 about x (SMPL's y-up to CLOTH3D's z-up), both hips opened by ±0.15 rad
  about z, root joint at the origin, then rotated by ``zrot`` about z;
* ``<Garment>.pc16`` — the simulated vertices per frame, relative to ``trans``, in the z-up frame
  before ``zrot``: a PC2 point cache with half floats (header ``POINTCACHE2\\0``, int32 version,
  int32 points, float32 start, float32 rate, int32 samples; then samples × points × 3 float16).

:func:`read_sample` turns one garment of a sample into DIG's conventions (y up, facing +z, metres,
root at the origin when ``transl = 0``; pose relative to the body model's canonical pose):

1. OBJ → undo ``zrot`` and the z-up rotation → the garment on the T-posed body of shape β;
2. **neutral shape** (paper, supplementary): each vertex v_g minus the shape displacement
   B_s(v_b, β) of its closest body vertex v_b, then Laplacian smoothing with λ = 0.2;
3. re-posed from CLOTH3D's T-pose to the canonical pose by LBS with the closest body vertex's
   skinning weights → the canonical template;
4. frames → y up, + ``trans``; poses → relative to the canonical pose, the z-up rotation taken
   out of the root; ``transl`` = ``trans`` in y-up (SMPL rotates about the root joint, so the
   root lands on ``trans``, as in DIG's body interface).
``zrot`` is a rotation of the whole sample (body and garment alike), so frames and body
parameters are returned without it.

:func:`to_sequence` turns the result into DIG's dataset layout (:mod:`data.formats`);
``dig data import-cloth3d`` does that for many samples.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

PC2_SIGN = b"POINTCACHE2\0"
_PC2_HEADER = struct.Struct("<12siiffi")  # sign, version, points, start frame, sample rate, samples
CLOTH3D_CLASSES = {"Tshirt": "upper", "Top": "upper", "Trousers": "lower", "Skirt": "lower"}
REST_HIP_ANGLE = 0.15  # rad about z, CLOTH3D's T-pose (left hip +, right hip −)
# SMPL's frame (y up) → CLOTH3D's (z up): the root rotation by π/2 about x in CLOTH3D's T-pose
R_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def rot_z(angle: float) -> np.ndarray:
    """(3, 3) rotation about z (CLOTH3D's ``zRotMatrix``)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --- files ------------------------------------------------------------------
def read_pc16(path: str | Path) -> np.ndarray:
    """A ``.pc16`` (or ``.pc2``) point cache → (T, N, 3) float32."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: point cache not found")
    raw = path.read_bytes()
    if len(raw) < _PC2_HEADER.size:
        raise ValueError(f"{path}: too short for a PC2 header ({len(raw)} bytes)")
    sign, _version, n_points, _start, _rate, n_samples = _PC2_HEADER.unpack_from(raw)
    if sign != PC2_SIGN:
        raise ValueError(f"{path}: not a PC2/PC16 point cache (signature {sign!r})")
    dtype = np.float16 if path.suffix == ".pc16" else np.float32
    need = n_points * n_samples * 3 * np.dtype(dtype).itemsize
    if n_points <= 0 or n_samples < 0 or len(raw) - _PC2_HEADER.size < need:
        raise ValueError(f"{path}: header says {n_samples} frames × {n_points} points, "
                         f"but the file holds {len(raw) - _PC2_HEADER.size} data bytes (needs {need})")
    data = np.frombuffer(raw, dtype=dtype, count=n_points * n_samples * 3, offset=_PC2_HEADER.size)
    return data.astype(np.float32).reshape(n_samples, n_points, 3)


def write_pc16(path: str | Path, frames: np.ndarray, sample_rate: float = 1.0) -> None:
    """(T, N, 3) frames → ``.pc16`` (half floats) or ``.pc2`` (float32), by the suffix."""
    path = Path(path)
    f = np.asarray(frames, dtype=np.float32)
    dtype = np.float16 if path.suffix == ".pc16" else np.float32
    header = _PC2_HEADER.pack(PC2_SIGN, 1, f.shape[1], 0.0, float(sample_rate), f.shape[0])
    path.write_bytes(header + f.astype(dtype).tobytes())


def read_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and triangles (F, 3) int64 of an OBJ, keeping the vertex order
    (point caches index it); polygons are fan-triangulated, ``v/vt/vn`` indices accepted."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: OBJ not found")
    verts, faces = [], []
    for ln, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        try:
            if tok[0] == "v":
                verts.append([float(t) for t in tok[1:4]])
            elif tok[0] == "f":
                idx = [int(t.split("/")[0]) for t in tok[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
        except ValueError:
            raise ValueError(f"{path}:{ln}: cannot parse {line.strip()!r}") from None
    v, f = np.asarray(verts, np.float64).reshape(-1, 3), np.asarray(faces, np.int64).reshape(-1, 3)
    if len(v) == 0 or len(f) == 0:
        raise ValueError(f"{path}: no vertices or no faces")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"{path}: face indices outside 1..{len(v)}")
    return v, f


def _to_plain(obj):
    """scipy ``mat_struct`` trees → dicts."""
    from scipy.io.matlab import mat_struct

    if isinstance(obj, mat_struct):
        return {k: _to_plain(getattr(obj, k)) for k in obj._fieldnames}
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items() if not k.startswith("__")}
    return obj


def load_info(path: str | Path) -> dict:
    """``info.mat`` → dict with ``poses`` (72, T), ``shape`` (10,), ``trans`` (3, T), ``gender``
    (int), ``zrot`` (float, 0 when absent), ``outfit`` (dict per garment)."""
    from scipy.io import loadmat

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: CLOTH3D info.mat not found")
    try:
        raw = loadmat(path, struct_as_record=False, squeeze_me=True)
    except Exception as e:  # scipy raises several types for broken files
        raise ValueError(f"{path}: not a readable MATLAB file ({e})") from None
    info = _to_plain(raw.get("info", raw))
    missing = [k for k in ("poses", "shape", "trans", "gender", "outfit") if k not in info]
    if missing:
        raise ValueError(f"{path}: info lacks {', '.join(missing)}")
    poses = np.asarray(info["poses"], np.float64).reshape(72, -1)
    trans = np.asarray(info["trans"], np.float64).reshape(3, -1)
    if trans.shape[1] != poses.shape[1]:
        raise ValueError(f"{path}: poses has {poses.shape[1]} frames but trans has {trans.shape[1]}")
    outfit = info["outfit"] if isinstance(info["outfit"], dict) else {}
    return {**info, "poses": poses, "trans": trans, "shape": np.asarray(info["shape"], np.float64).ravel(),
            "gender": int(np.asarray(info["gender"]).ravel()[0]), "zrot": float(np.asarray(info.get("zrot", 0.0)).ravel()[0]),
            "outfit": outfit}


# --- geometry ---------------------------------------------------------------
def laplacian_smooth(vertices: np.ndarray, faces: np.ndarray, lam: float = 0.2, iterations: int = 1) -> np.ndarray:
    """Uniform Laplacian smoothing v ← v + λ (mean of the neighbours − v), ``iterations`` times."""
    import scipy.sparse as sp

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    adj = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(len(v), len(v))).tocsr()
    adj.data[:] = 1.0  # duplicate edges count once
    deg = np.asarray(adj.sum(axis=1)).ravel()
    for _ in range(iterations):
        mean = (adj @ v) / np.maximum(deg, 1)[:, None]
        v = v + lam * np.where(deg[:, None] > 0, mean - v, 0.0)
    return v


def _rotvec(rot: np.ndarray) -> np.ndarray:
    import roma

    return roma.rotmat_to_rotvec(torch.as_tensor(rot, dtype=torch.float64)).numpy()


def _rotmat(rotvec: np.ndarray) -> np.ndarray:
    import roma

    return roma.rotvec_to_rotmat(torch.as_tensor(rotvec, dtype=torch.float64)).numpy()


def rest_pose(body) -> np.ndarray:
    """(J, 3) CLOTH3D's T-pose (hips ±0.15 rad about z) as a DIG pose of an SMPL ``body``."""
    local = np.tile(np.eye(3), (body.num_joints, 1, 1))
    local[body.joint_index("left_hip")] = rot_z(REST_HIP_ANGLE)
    local[body.joint_index("right_hip")] = rot_z(-REST_HIP_ANGLE)
    return smpl_to_dig_pose(local, body)


def smpl_to_dig_pose(local_rot: np.ndarray, body) -> np.ndarray:
    """SMPL local rotations (..., J, 3, 3) → DIG pose (..., J, 3): R(θ_j) = R_j C_jᵀ."""
    c = body.canonical_rotations.detach().double().numpy()
    return _rotvec(local_rot @ np.swapaxes(c, -1, -2))


def _closest_vertex(points: np.ndarray, verts: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    return cKDTree(verts).query(points)[1]


@dataclass
class Cloth3DGarment:
    """One garment of a CLOTH3D sample in DIG's conventions (float32 numpy, metres).

    Attributes:
        name: garment name ('Tshirt', 'Trousers', …); garment_class: 'upper', 'lower' or None.
        fabric: CLOTH3D fabric ('cotton', …) or ''.
        template: (V, 3) canonical garment (mean shape β = 0, canonical pose).
        faces: (F, 3) int64.
        frames: (T, V, 3) simulated vertices, y up.
        betas: (B,) body shape; poses: (T, J, 3) relative to the canonical pose; transl: (T, 3).
        gender: 0 female, 1 male.
    """

    name: str
    garment_class: str | None
    fabric: str
    template: np.ndarray
    faces: np.ndarray
    frames: np.ndarray
    betas: np.ndarray
    poses: np.ndarray
    transl: np.ndarray
    gender: int


def neutral_shape(vertices: np.ndarray, faces: np.ndarray, body_shaped: np.ndarray, body_mean: np.ndarray,
                  smoothing: float = 0.2, iterations: int = 1) -> np.ndarray:
    """A garment made on a body of shape β → the same garment on the mean body (the supplementary's
    neutral-shape transform): minus the closest body vertex's shape displacement, then Laplacian
    smoothing (λ = ``smoothing``, ``iterations`` passes; 0 disables).

    Args:
        vertices: (V, 3) garment on ``body_shaped``; faces (F, 3).
        body_shaped, body_mean: (N, 3) the body's vertices with shape β and with the mean shape,
            same pose.
    """
    v = np.asarray(vertices, np.float64)
    vb = _closest_vertex(v, body_shaped)
    v = v - (np.asarray(body_shaped, np.float64)[vb] - np.asarray(body_mean, np.float64)[vb])
    if iterations > 0 and smoothing > 0:
        v = laplacian_smooth(v, faces, smoothing, iterations)
    return v


def neutral_template(obj_vertices: np.ndarray, faces: np.ndarray, betas: np.ndarray, zrot: float, body,
                     smoothing: float = 0.2, iterations: int = 1) -> np.ndarray:
    """CLOTH3D's T-pose garment (OBJ coordinates) → the canonical template on the mean body.

    Args:
        obj_vertices: (V, 3) OBJ vertices; faces (F, 3).
        betas: (10,) the sample's β; zrot: its ``zrot``.
        body: an SMPL :class:`~dig_models.body.base.BodyModel`.
        smoothing: λ of the Laplacian smoothing after the neutral-shape transform. (Default: 0.2)
        iterations: smoothing passes (0 disables). (Default: 1)
    Returns:
        (V, 3) float64 canonical vertices.
    """
    # 1. into SMPL's y-up frame, root at the origin, T-pose of shape β
    v = (R_ZUP.T @ rot_z(zrot).T @ np.asarray(obj_vertices, np.float64).T).T
    nb = body.num_betas
    b = torch.zeros(2, nb, dtype=body.dtype)
    b[0] = torch.as_tensor(np.asarray(betas, np.float64)[:nb], dtype=body.dtype)
    rest = torch.as_tensor(rest_pose(body), dtype=body.dtype).expand(2, -1, -1)
    with torch.no_grad():
        out = body(b, rest)
    rest_beta, rest_mean = out.vertices[0].double().numpy(), out.vertices[1].double().numpy()
    # 2. neutral shape: minus the closest body vertex's shape displacement, then smoothing
    v = neutral_shape(v, faces, rest_beta, rest_mean, smoothing, iterations)
    # 3. T-pose → canonical pose on the mean body: inverse LBS with the closest vertex's weights
    vb = _closest_vertex(v, rest_mean)
    g_inv = torch.linalg.inv(out.transforms[1].double())  # (J, 4, 4) rest → canonical
    w = body.skinning_weights.double()[torch.as_tensor(vb)]
    t = torch.einsum("vj,jik->vik", w, g_inv)
    x = torch.as_tensor(v)
    return (torch.einsum("vik,vk->vi", t[:, :3, :3], x) + t[:, :3, 3]).numpy()


def read_sample(sample_dir: str | Path, garment: str, body, smoothing: float = 0.2,
                iterations: int = 1) -> Cloth3DGarment:
    """Read one garment of a CLOTH3D sample (see the module docstring for the conventions).

    Args:
        sample_dir: the sample folder (holds ``info.mat``, ``<garment>.obj``, ``<garment>.pc16``).
        garment: garment name, a key of ``info['outfit']`` (e.g. 'Tshirt').
        body: the SMPL body model of the sample's gender (``load_body_model('smpl:PATH')``).
        smoothing, iterations: Laplacian smoothing of the neutral-shape transform.
    """
    d = Path(sample_dir)
    if getattr(body, "name", "") != "smpl":
        raise ValueError(f"{d}: CLOTH3D needs an SMPL body model ('smpl:PATH'), got {getattr(body, 'name', body)!r}")
    info = load_info(d / "info.mat")
    if info["outfit"] and garment not in info["outfit"]:
        raise ValueError(f"{d / 'info.mat'}: no garment {garment!r} in the outfit ({', '.join(info['outfit'])})")
    verts, faces = read_obj(d / f"{garment}.obj")
    pc = read_pc16(d / f"{garment}.pc16")
    n_frames = info["poses"].shape[1]
    if pc.shape[1] != len(verts):
        raise ValueError(f"{d / (garment + '.pc16')}: {pc.shape[1]} points but {garment}.obj has {len(verts)} vertices")
    if pc.shape[0] != n_frames:
        raise ValueError(f"{d / (garment + '.pc16')}: {pc.shape[0]} frames but info.mat has {n_frames}")
    template = neutral_template(verts, faces, info["shape"], info["zrot"], body, smoothing, iterations)
    trans = info["trans"].T  # (T, 3) z-up
    frames = np.einsum("ij,tvj->tvi", R_ZUP.T, pc + trans[:, None])
    local = _rotmat(info["poses"].T.reshape(n_frames, -1, 3))  # (T, 24, 3, 3)
    if local.shape[1] != body.num_joints:
        raise ValueError(f"{d / 'info.mat'}: poses hold {local.shape[1]} joints, the SMPL model {body.num_joints}")
    local[:, 0] = R_ZUP.T @ local[:, 0]
    outfit = info["outfit"].get(garment, {}) if isinstance(info["outfit"], dict) else {}
    fabric = outfit.get("fabric", "") if isinstance(outfit, dict) else ""
    return Cloth3DGarment(
        name=garment, garment_class=CLOTH3D_CLASSES.get(garment), fabric=str(fabric),
        template=template.astype(np.float32), faces=faces,
        frames=frames.astype(np.float32), betas=info["shape"][: body.num_betas].astype(np.float32),
        poses=smpl_to_dig_pose(local, body).astype(np.float32),
        transl=(trans @ R_ZUP).astype(np.float32), gender=info["gender"],
    )


def to_sequence(g: Cloth3DGarment, sample: str, body_spec: str):
    """A :class:`data.formats.SequenceData` (DIG's dataset layout) of one read garment."""
    from data.formats import SequenceData

    t = len(g.frames)
    return SequenceData(
        template_vertices=g.template, template_faces=g.faces,
        garment={"class": g.garment_class, "family": g.name.lower(), "source": "cloth3d", "sample": sample,
                 "garment": g.name, "fabric": g.fabric},
        frames={"garment_vertices": g.frames, "betas": np.tile(g.betas, (t, 1)), "pose": g.poses,
                "transl": g.transl, "frame_index": np.arange(t)},
        meta={"source": "cloth3d", "body": body_spec, "gender": g.gender, "num_frames": t},
    )
