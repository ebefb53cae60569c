"""Pose corpora for the pose prior: CMU BVH retargeted onto Anny ``cmu_mb``, and AMASS npz.

A BVH frame gives each joint a world rotation W_j (ZYX Euler channels composed down the
hierarchy) that acts on the BVH's *zero pose*, a T-pose whose bone directions differ from
our canonical A-pose. Retargeting (:func:`retarget`) therefore adds, per bone, the rest
alignment A_j: the smallest rotation that turns our canonical bone direction into the BVH
zero-pose bone direction (a swing; the twist comes from W_j). Our world rotation for bone j
is then Q_j = W_j A_j, so our posed bone points where the BVH bone points, and the pose θ
follows from the body's convention (local_j = R(θ_j) C_j):

    R(θ_0) = Q_0,    R(θ_j) = Pc_p^T Q_p^T Q_j Pc_p    (p = parent(j), Pc = canonical world rotation)

Both skeletons are y-up, face +z and have the left side at +x, so no axis change is needed.
AMASS (:func:`read_amass_npz`) stores SMPL axis-angle relative to SMPL's T-pose in a z-up
world; it is turned into θ relative to our SMPL canonical pose in the y-up world.

Shapes: T frames, J joints (31 for ``cmu_mb``, 24 for SMPL).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import roma
import torch

# metres per CMU MotionBuilder-friendly BVH unit (the conversion's inches × 0.45 / 0.0254…)
CMU_UNIT_M = 0.056444
# our joint name → BVH joint name, where they differ
ANNY_TO_BVH = {"LeftHandFinger1": "LeftHandIndex1", "RightHandFinger1": "RightHandIndex1"}
# joint → the joint whose direction defines its bone (skipping the BVH's zero-length joints)
BONE_TARGET = {
    "LowerBack": "Spine", "Spine": "Spine1", "Spine1": "Neck1", "Neck": "Neck1", "Neck1": "Head",
    **{f"{s}{a}": f"{s}{b}" for s in ("Left", "Right") for a, b in (
        ("UpLeg", "Leg"), ("Leg", "Foot"), ("Foot", "ToeBase"), ("Shoulder", "Arm"), ("Arm", "ForeArm"),
        ("ForeArm", "Hand"), ("Hand", "HandFinger1"), ("FingerBase", "HandFinger1"))},
}
# joints with a meaningful position in both skeletons: used for the retargeting error
COMPARED_JOINTS = ("Spine", "Spine1", "Neck1", "Head") + tuple(
    f"{s}{b}" for s in ("Left", "Right")
    for b in ("UpLeg", "Leg", "Foot", "ToeBase", "Arm", "ForeArm", "Hand"))

_AXES = {"X": 0, "Y": 1, "Z": 2}


# --------------------------------------------------------------------------- BVH reading
@dataclass(frozen=True)
class BVHClip:
    """One BVH file.

    Attributes:
        path: the file.
        names: J joint names (End Sites excluded), in file order.
        parents: J parent indices (-1 for the root).
        offsets: (J, 3) float64 offsets in the parent's frame, file units.
        channels: J tuples of channel names (e.g. ``('Zrotation', 'Yrotation', 'Xrotation')``).
        motion: (T, C) float64 channel values (degrees, file units).
    """

    path: Path
    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    motion: np.ndarray

    @property
    def subject(self) -> str:
        """CMU subject id: the part of the file name before the first '_'."""
        return self.path.stem.split("_")[0]


def read_bvh(path: str | Path) -> BVHClip:
    """Parse a BVH file (HIERARCHY + MOTION).

    Raises:
        FileNotFoundError, ValueError: naming the file and what is wrong.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: BVH file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a readable BVH text file ({e})") from None
    head, sep, motion_text = text.partition("MOTION")
    if not sep or "HIERARCHY" not in head:
        raise ValueError(f"{path}: not a BVH file (needs HIERARCHY and MOTION sections)")
    names, parents, offsets, channels = [], [], [], []
    stack: list[int] = []  # open joints; -2 marks an End Site block
    pending = None
    tokens = head.split()
    i = tokens.index("HIERARCHY") + 1
    try:
        while i < len(tokens):
            t = tokens[i]
            if t in ("ROOT", "JOINT"):
                names.append(tokens[i + 1])
                parents.append(next((s for s in reversed(stack) if s >= 0), -1))
                offsets.append([0.0, 0.0, 0.0])
                channels.append(())
                pending = len(names) - 1
                i += 2
            elif t == "End":
                pending = -2
                i += 2
            elif t == "{":
                stack.append(pending)
                i += 1
            elif t == "}":
                stack.pop()
                i += 1
            elif t == "OFFSET":
                if stack[-1] >= 0:
                    offsets[stack[-1]] = [float(x) for x in tokens[i + 1:i + 4]]
                i += 4
            elif t == "CHANNELS":
                n = int(tokens[i + 1])
                channels[stack[-1]] = tuple(tokens[i + 2:i + 2 + n])
                i += 2 + n
            else:
                raise ValueError(f"unexpected token {t!r}")
    except (IndexError, ValueError) as e:
        raise ValueError(f"{path}: malformed BVH HIERARCHY ({e})") from None
    if not names or stack:
        raise ValueError(f"{path}: malformed BVH HIERARCHY (no joints or unbalanced braces)")
    m = re.search(r"Frames:\s*(\d+)\s*Frame Time:\s*\S+\s*(.*)", motion_text, re.S)
    if not m:
        raise ValueError(f"{path}: MOTION section lacks 'Frames:' / 'Frame Time:'")
    n_frames, n_ch = int(m.group(1)), sum(len(c) for c in channels)
    lines = [ln for ln in m.group(2).splitlines() if ln.strip()]
    try:
        motion = np.array([[float(x) for x in ln.split()] for ln in lines], dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"{path}: bad number in MOTION ({e})") from None
    if len(lines) != n_frames or motion.ndim != 2 or motion.shape[1] != n_ch:
        raise ValueError(f"{path}: MOTION has {len(lines)} lines of {motion.shape[-1] if lines else 0} values, "
                         f"expected Frames: {n_frames} lines of {n_ch}")
    return BVHClip(path, tuple(names), tuple(parents), np.asarray(offsets, dtype=np.float64),
                   tuple(channels), motion)


def _axis_rotation(axis: int, angle: torch.Tensor) -> torch.Tensor:
    """(...,) radians → (..., 3, 3) rotation about a coordinate axis."""
    rv = torch.zeros(*angle.shape, 3, dtype=angle.dtype)
    rv[..., axis] = angle
    return roma.rotvec_to_rotmat(rv)


def bvh_forward_kinematics(clip: BVHClip) -> tuple[torch.Tensor, torch.Tensor]:
    """World rotations and positions of every joint in every frame.

    Rotation channels compose in the order they are listed (``Zrotation Yrotation
    Xrotation`` → Rz Ry Rx), as BVH prescribes.

    Returns:
        world_rot (T, J, 3, 3) and positions (T, J, 3), float64, file units.
    """
    motion = torch.as_tensor(clip.motion)
    frames = motion.shape[0]
    rots, pos = [], []
    col = 0
    for j, ch in enumerate(clip.channels):
        local = torch.eye(3, dtype=torch.float64).expand(frames, 3, 3)
        trans = torch.as_tensor(clip.offsets[j]).expand(frames, 3)
        for c in ch:
            v = motion[:, col]
            col += 1
            if c.endswith("rotation"):
                local = local @ _axis_rotation(_AXES[c[0]], torch.deg2rad(v))
            elif c.endswith("position"):
                trans = trans.clone()
                trans[:, _AXES[c[0]]] = v + clip.offsets[j][_AXES[c[0]]]
        p = clip.parents[j]
        if p < 0:
            rots.append(local)
            pos.append(trans)
        else:
            rots.append(rots[p] @ local)
            pos.append(pos[p] + (rots[p] @ trans[..., None])[..., 0])
    return torch.stack(rots, 1), torch.stack(pos, 1)


# --------------------------------------------------------------------------- retargeting
def _swing(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(3,) unit vectors → (3, 3) the smallest rotation taking a onto b."""
    axis = torch.linalg.cross(a, b)
    s, c = axis.norm(), torch.dot(a, b)
    if s < 1e-9:
        return torch.eye(3, dtype=a.dtype)  # parallel (anti-parallel does not occur here)
    return roma.rotvec_to_rotmat(axis / s * torch.atan2(s, c))


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def canonical_frames(body) -> tuple[torch.Tensor, torch.Tensor]:
    """Pc (J, 3, 3): world rotation of each joint in the canonical pose (product of C_j down
    the chain), and the canonical joints (J, 3) of the mean body, both float64."""
    c = body.canonical_rotations.detach().double()
    pc = []
    for j, p in enumerate(body.parents):
        pc.append(c[j] if p < 0 else pc[p] @ c[j])
    with torch.no_grad():
        joints = body.canonical()[1][0].double()
    return torch.stack(pc), joints


def joints_from_pose(pose: torch.Tensor, canonical_joints: torch.Tensor, canonical_rot: torch.Tensor,
                     parents: list[int]) -> torch.Tensor:
    """Posed joints of the body without evaluating the mesh (equal to ``body(pose=θ).joints``).

    Args:
        pose: (B, J, 3) axis-angle θ (or (B, J, 3, 3)).
        canonical_joints: (J, 3) or (B, J, 3) joints in the canonical pose.
        canonical_rot: (J, 3, 3) canonical local rotations C_j.
        parents: J parent indices.

    Returns:
        (B, J, 3) joints with the root at the origin.
    """
    r = pose if pose.ndim == 4 else roma.rotvec_to_rotmat(pose)
    cj = canonical_joints.to(r.dtype).expand(r.shape[0], -1, -1)
    c = canonical_rot.to(r.dtype)
    p_world, p_canon, q, x = [], [], [], []
    for j, p in enumerate(parents):
        if p < 0:
            p_world.append(r[:, j] @ c[j])
            p_canon.append(c[j])
            x.append(torch.zeros_like(cj[:, j]))
        else:
            p_world.append(p_world[p] @ r[:, j] @ c[j])
            p_canon.append(p_canon[p] @ c[j])
            x.append(x[p] + (q[p] @ (cj[:, j] - cj[:, p])[..., None])[..., 0])
        q.append(p_world[j] @ p_canon[j].transpose(-1, -2))  # G_j's rotation
    return torch.stack(x, 1)


@dataclass(frozen=True)
class Retargeter:
    """BVH (CMU MotionBuilder-friendly) → θ of a body with the same joint names.

    Build with :meth:`for_body`. Attributes are float64 tensors over our J joints.
    """

    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    canonical_world: torch.Tensor  # (J, 3, 3) Pc
    canonical_joints: torch.Tensor  # (J, 3)
    canonical_rot: torch.Tensor  # (J, 3, 3) C

    @staticmethod
    def for_body(body) -> "Retargeter":
        pc, cj = canonical_frames(body)
        return Retargeter(tuple(body.joint_names), tuple(body.parents), pc, cj,
                          body.canonical_rotations.detach().double())

    def bvh_index(self, clip: BVHClip) -> list[int]:
        """For each of our joints, the index of the BVH joint of the same (mapped) name."""
        missing = [n for n in self.joint_names if ANNY_TO_BVH.get(n, n) not in clip.names]
        if missing:
            raise ValueError(f"{clip.path}: BVH lacks joints {', '.join(missing)} of the body rig "
                             "(expected the CMU MotionBuilder-friendly skeleton)")
        return [clip.names.index(ANNY_TO_BVH.get(n, n)) for n in self.joint_names]

    def rest_alignment(self, clip: BVHClip) -> torch.Tensor:
        """A (J, 3, 3): per bone, the swing from our canonical bone direction to the BVH
        zero-pose bone direction; identity for the root and hip joints, the parent's for leaves."""
        idx = self.bvh_index(clip)
        zero = BVHClip(clip.path, clip.names, clip.parents, clip.offsets, clip.channels,
                       np.zeros((1, clip.motion.shape[1])))
        _, rest_pos = bvh_forward_kinematics(zero)
        rest_pos = rest_pos[0]
        names = self.joint_names
        a = []
        for j, n in enumerate(names):
            t = BONE_TARGET.get(n)
            if t is None:
                p = self.parents[j]
                is_leaf = j not in self.parents
                a.append(a[p] if (is_leaf and p >= 0) else torch.eye(3, dtype=torch.float64))
                continue
            k = names.index(t)
            ours = _unit(self.canonical_joints[k] - self.canonical_joints[j])
            theirs = _unit(rest_pos[idx[k]] - rest_pos[idx[j]])
            a.append(_swing(ours, theirs))
        return torch.stack(a)

    def __call__(self, clip: BVHClip) -> tuple[torch.Tensor, torch.Tensor]:
        """Retarget every frame.

        Returns:
            pose (T, J, 3) axis-angle θ (float64, root orientation in θ_0) and the root
            translation (T, 3) in metres (CMU units × ``CMU_UNIT_M``).
        """
        idx = self.bvh_index(clip)
        w, pos = bvh_forward_kinematics(clip)
        q = w[:, idx] @ self.rest_alignment(clip)  # (T, J, 3, 3) our canonical→posed rotations
        r = torch.empty_like(q)
        for j, p in enumerate(self.parents):
            if p < 0:
                r[:, j] = q[:, j]
            else:
                pc = self.canonical_world[p]
                r[:, j] = pc.T @ q[:, p].transpose(-1, -2) @ q[:, j] @ pc
        root = clip.names.index(ANNY_TO_BVH.get(self.joint_names[0], self.joint_names[0]))
        return roma.rotmat_to_rotvec(r), pos[:, root] * CMU_UNIT_M

    def joint_error(self, clip: BVHClip, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Joint error of a retargeted clip against the BVH's own forward kinematics.

        Each frame's joints are centred on their mean (translation alignment) and one
        least-squares scale per clip maps BVH units onto our metres. The skeletons'
        proportions differ (the BVH's Hips sit ~9 cm higher above the hip joints, its
        torso is shorter), and that difference stays in the error; the bone *directions*
        are what retargeting makes equal.

        Returns:
            per-joint errors (T, K) in metres over ``COMPARED_JOINTS`` and the bone-direction
            angle errors (T, M) in degrees over the bones of ``BONE_TARGET`` that are a
            single bone in our rig.
        """
        idx = self.bvh_index(clip)
        _, pos = bvh_forward_kinematics(clip)
        theirs = pos[:, idx]
        ours = joints_from_pose(pose, self.canonical_joints, self.canonical_rot, list(self.parents))
        k = [self.joint_names.index(n) for n in COMPARED_JOINTS]
        a, b = theirs[:, k], ours[:, k]
        a = a - a.mean(1, keepdim=True)
        b = b - b.mean(1, keepdim=True)
        scale = (a * b).sum() / (a * a).sum()
        err = (scale * a - b).norm(dim=-1)
        names = self.joint_names
        bones = [(names.index(n), names.index(t)) for n, t in BONE_TARGET.items()
                 if self.parents[names.index(t)] == names.index(n)]
        dir_t = _unit(torch.stack([theirs[:, t] - theirs[:, s] for s, t in bones], 1))
        dir_o = _unit(torch.stack([ours[:, t] - ours[:, s] for s, t in bones], 1))
        ang = torch.rad2deg(torch.acos((dir_t * dir_o).sum(-1).clamp(-1, 1)))
        return err, ang


# --------------------------------------------------------------------------- corpora
def default_poses_dir() -> Path:
    """``$DIG_POSES_DIR``, else the CMU sample shipped in the repository (``data/poses/cmu``)."""
    env = os.environ.get("DIG_POSES_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent / "poses" / "cmu"


@dataclass(frozen=True)
class PoseCorpus:
    """Poses of one body rig with where they came from.

    Attributes:
        poses: (N, J, 3) float32 axis-angle θ, root orientation in θ_0.
        subjects: N subject ids (strings); files: N source file names.
        joint_names: the rig's J joint names.
    """

    poses: torch.Tensor
    subjects: tuple[str, ...]
    files: tuple[str, ...]
    joint_names: tuple[str, ...]

    def select(self, mask: torch.Tensor) -> "PoseCorpus":
        keep = mask.nonzero()[:, 0].tolist()
        return PoseCorpus(self.poses[keep], tuple(self.subjects[i] for i in keep),
                          tuple(self.files[i] for i in keep), self.joint_names)


def is_held_out(subject: str) -> bool:
    """The deterministic evaluation split: CMU subjects whose number is a multiple of 7."""
    digits = re.sub(r"\D", "", subject)
    return bool(digits) and int(digits) % 7 == 0


def split_corpus(corpus: PoseCorpus) -> tuple[PoseCorpus, PoseCorpus]:
    """(train, held-out), split by subject with :func:`is_held_out`."""
    held = torch.tensor([is_held_out(s) for s in corpus.subjects])
    return corpus.select(~held), corpus.select(held)


def load_bvh_corpus(directory: str | Path, body) -> PoseCorpus:
    """Every ``*.bvh`` in a directory, retargeted onto ``body`` (sorted by file name)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: pose directory not found (set --poses or DIG_POSES_DIR)")
    files = sorted(directory.glob("*.bvh"))
    if not files:
        raise FileNotFoundError(f"{directory}: no .bvh files")
    rt = Retargeter.for_body(body)
    poses, subjects, names = [], [], []
    for f in files:
        clip = read_bvh(f)
        pose, _ = rt(clip)
        poses.append(pose.float())
        subjects += [clip.subject] * len(pose)
        names += [f.name] * len(pose)
    return PoseCorpus(torch.cat(poses), tuple(subjects), tuple(names), tuple(body.joint_names))


# --------------------------------------------------------------------------- AMASS
# AMASS worlds are z-up; ours is y-up: p_ours = Z_UP_TO_Y_UP p_amass, i.e. (x, y, z) → (x, z, −y)
Z_UP_TO_Y_UP = ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0))


@dataclass(frozen=True)
class AmassSequence:
    """One AMASS npz, converted to our conventions.

    Attributes:
        pose: (T, 24, 3) float64 θ relative to our SMPL canonical pose, root in the y-up world.
        trans: (T, 3) root translation, y-up, metres.
        betas: (B,) SMPL shape coefficients as stored; fps: ``mocap_framerate``.
    """

    pose: torch.Tensor
    trans: torch.Tensor
    betas: np.ndarray
    fps: float


def read_amass_npz(path: str | Path, canonical_rot: torch.Tensor | None = None) -> AmassSequence:
    """Read an AMASS npz (``poses`` (T, 156|72|…), ``trans`` (T, 3), ``betas``, ``mocap_framerate``).

    The first 72 numbers of ``poses`` are SMPL's 24 joint rotations (axis-angle, relative
    to SMPL's T-pose); hand joints beyond them are dropped. θ_j = aa_j C_j^T so that
    R(θ_j) C_j reproduces SMPL's local rotation; the root is rotated into the y-up world.

    Args:
        canonical_rot: (24, 3, 3) C_j of our SMPL body; default: that of
            :mod:`dig_models.body.smpl_body` (legs spread by ±12°).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: AMASS file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable npz ({e})") from None
    for key in ("poses", "trans"):
        if key not in raw:
            raise ValueError(f"{path}: AMASS npz lacks {key!r} (has {', '.join(raw) or 'nothing'})")
    poses, trans = np.asarray(raw["poses"], np.float64), np.asarray(raw["trans"], np.float64)
    if poses.ndim != 2 or poses.shape[1] < 72 or poses.shape[1] % 3 or trans.shape != (len(poses), 3):
        raise ValueError(f"{path}: expected poses (T, 72+) and trans (T, 3), got {poses.shape} and {trans.shape}")
    if canonical_rot is None:
        from dig_models.body.smpl_body import CANONICAL_ROTVECS, SMPL_JOINT_NAMES
        from dig_models.body.base import canonical_rotations_from_rotvecs

        canonical_rot = canonical_rotations_from_rotvecs(list(SMPL_JOINT_NAMES), CANONICAL_ROTVECS, torch.float64)
    local = roma.rotvec_to_rotmat(torch.as_tensor(poses[:, :72]).reshape(-1, 24, 3))
    rel = local @ canonical_rot.double().transpose(-1, -2)
    up = torch.tensor(Z_UP_TO_Y_UP, dtype=torch.float64)
    rel[:, 0] = up @ rel[:, 0]
    fps = float(raw["mocap_framerate"]) if "mocap_framerate" in raw else float("nan")
    return AmassSequence(roma.rotmat_to_rotvec(rel), torch.as_tensor(trans) @ up.T,
                         np.asarray(raw.get("betas", np.zeros(0))), fps)


def load_amass_corpus(directory: str | Path, joint_names: tuple[str, ...]) -> PoseCorpus:
    """Every ``*.npz`` under a directory (recursively); the subject is the parent folder name."""
    directory = Path(directory)
    files = sorted(directory.rglob("*.npz")) if directory.is_dir() else []
    poses, subjects, names = [], [], []
    for f in files:
        if f.name in ("shape.npz",):  # AMASS keeps per-subject shapes beside the sequences
            continue
        seq = read_amass_npz(f)
        poses.append(seq.pose.float())
        subjects += [f.parent.name] * len(seq.pose)
        names += [f.name] * len(seq.pose)
    if not poses:
        raise FileNotFoundError(f"{directory}: no AMASS .npz sequences found")
    return PoseCorpus(torch.cat(poses), tuple(subjects), tuple(names), tuple(joint_names))


# --------------------------------------------------------------------------- augmentation
def mirror_pose(pose: torch.Tensor, joint_names: tuple[str, ...] | list[str]) -> torch.Tensor:
    """Left/right mirror image of (B, J, 3) axis-angle poses (reflection x → −x).

    A rotation R becomes M R M (M = diag(−1, 1, 1)), i.e. its rotation vector (a, b, c)
    becomes (a, −b, −c), and left and right joints swap. Valid because the canonical pose
    is left/right symmetric.
    """
    names = list(joint_names)

    def partner(n: str) -> str:
        for a, b in (("Left", "Right"), ("Right", "Left"), ("LHip", "RHip"), ("RHip", "LHip"),
                     ("LThumb", "RThumb"), ("RThumb", "LThumb"), ("left_", "right_"), ("right_", "left_")):
            if n.startswith(a):
                return b + n[len(a):]
        return n

    perm = [names.index(partner(n)) for n in names]
    return pose[:, perm] * pose.new_tensor([1.0, -1.0, -1.0])
