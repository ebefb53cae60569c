"""data/poses.py: BVH reading and FK, CMU → Anny retargeting, mirroring, AMASS npz reading."""
from __future__ import annotations

import math

import numpy as np
import pytest
import roma
import torch

from data.poses import (
    BVHClip, Retargeter, bvh_forward_kinematics, default_poses_dir, joints_from_pose, mirror_pose,
    read_amass_npz, read_bvh,
)

CORPUS = default_poses_dir()
needs_corpus = pytest.mark.skipif(not CORPUS.is_dir(), reason=f"CMU pose corpus not at {CORPUS}")
# A subset of clips of varied motion (walk, climb, cartwheel, lying, swimming, kicks)
CLIPS = ("01_02", "07_01", "49_06", "77_17", "125_06", "143_24", "90_16", "13_31")
# Bounds for the retargeting check. Over the whole corpus (benchmarks/pose_prior.py) the mean
# joint error is 67 mm, of which 60 mm is the skeletons' different proportions (the same
# error at the BVH's zero pose); the bone directions agree to < 1e-5 degrees.
MAX_MEAN_JOINT_ERROR_M = 0.080
MAX_BONE_ANGLE_DEG = 1e-3


@pytest.fixture(scope="module")
def body():
    from dig_models.body import load_body_model

    return load_body_model("anny").double()


@pytest.fixture(scope="module")
def retargeter(body):
    return Retargeter.for_body(body)


MINI_BVH = """HIERARCHY
ROOT Hips
{
	OFFSET 0 0 0
	CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
	JOINT Chest
	{
		OFFSET 0 2 0
		CHANNELS 3 Zrotation Yrotation Xrotation
		End Site
		{
			OFFSET 0 1 0
		}
	}
	JOINT Arm
	{
		OFFSET 1 0 0
		CHANNELS 3 Zrotation Yrotation Xrotation
		JOINT Hand
		{
			OFFSET 3 0 0
			CHANNELS 3 Zrotation Yrotation Xrotation
		}
	}
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 0 0 0 0 0 0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 0 0 0 0 0 0 0 0
"""


def test_read_bvh_and_fk_known_answer(tmp_path):
    path = tmp_path / "mini.bvh"
    path.write_text(MINI_BVH)
    clip = read_bvh(path)
    assert clip.names == ("Hips", "Chest", "Arm", "Hand")
    assert clip.parents == (-1, 0, 0, 2)
    assert clip.motion.shape == (2, 15)
    rot, pos = bvh_forward_kinematics(clip)
    np.testing.assert_allclose(pos[0].numpy(), [[0, 0, 0], [0, 2, 0], [1, 0, 0], [4, 0, 0]], atol=1e-12)
    # frame 1: root moved by (1, 2, 3) and turned 90° about z: x → y, y → −x
    np.testing.assert_allclose(pos[1].numpy(), [[1, 2, 3], [-1, 2, 3], [1, 3, 3], [1, 6, 3]], atol=1e-12)
    np.testing.assert_allclose(rot[1, 3].numpy(), roma.rotvec_to_rotmat(torch.tensor([0, 0, math.pi / 2],
                               dtype=torch.float64)).numpy(), atol=1e-12)


def test_read_bvh_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.bvh"
    bad.write_text(MINI_BVH.replace("Frames: 2", "Frames: 3"))
    with pytest.raises(ValueError, match="bad.bvh.*Frames: 3"):
        read_bvh(bad)
    with pytest.raises(FileNotFoundError, match="missing.bvh"):
        read_bvh(tmp_path / "missing.bvh")
    junk = tmp_path / "junk.bvh"
    junk.write_text("hello")
    with pytest.raises(ValueError, match="junk.bvh: not a BVH"):
        read_bvh(junk)


@needs_corpus
def test_fk_matches_bvhio():
    """Our BVH forward kinematics against a maintained reader (bvhio) on a real CMU file."""
    bvhio = pytest.importorskip("bvhio")
    path = CORPUS / "49_06.bvh"
    _, pos = bvh_forward_kinematics(read_bvh(path))
    h = bvhio.readAsHierarchy(str(path))
    for frame in (0, 3):
        h.loadPose(frame)
        ref = np.array([list(j.PositionWorld) for j, _, _ in h.layout()])
        np.testing.assert_allclose(pos[frame].numpy(), ref, atol=1e-3)  # bvhio computes in float32


def test_joints_from_pose_matches_body(body):
    """The mesh-free kinematics used by retargeting and training equals body(pose).joints."""
    torch.manual_seed(0)
    pose = torch.randn(3, body.num_joints, 3, dtype=torch.float64) * 0.5
    c_joints = body.canonical()[1][0]
    ours = joints_from_pose(pose, c_joints, body.canonical_rotations, body.parents)
    torch.testing.assert_close(ours, body(pose=pose).joints, atol=1e-6, rtol=0)


@needs_corpus
def test_retargeting_error_bound(retargeter):
    errs, angles = [], []
    for name in CLIPS:
        clip = read_bvh(CORPUS / f"{name}.bvh")
        pose, transl = retargeter(clip)
        assert pose.shape == (len(clip.motion), 31, 3) and torch.isfinite(pose).all()
        assert transl.shape == (len(clip.motion), 3)
        e, a = retargeter.joint_error(clip, pose)
        errs.append(e)
        angles.append(a)
        # without retargeting (root orientation only) the error is several times larger
        root_only = torch.cat([pose[:, :1], torch.zeros_like(pose[:, 1:])], 1)
        assert retargeter.joint_error(clip, root_only)[0].mean() > 1.5 * e.mean()
    err, ang = torch.cat(errs), torch.cat(angles)
    print(f"retargeting: mean joint error {1000 * err.mean():.1f} mm, max bone angle {ang.max():.2e} deg")
    assert err.mean() < MAX_MEAN_JOINT_ERROR_M
    assert ang.max() < MAX_BONE_ANGLE_DEG


@needs_corpus
def test_retargeting_keeps_root_orientation(retargeter):
    """θ_0 is the BVH root rotation (both skeletons face +z with the left side at +x)."""
    clip = read_bvh(CORPUS / "07_01.bvh")
    pose, _ = retargeter(clip)
    rot, _ = bvh_forward_kinematics(clip)
    torch.testing.assert_close(roma.rotvec_to_rotmat(pose[:, 0]), rot[:, 0], atol=1e-9, rtol=0)


def test_retarget_rejects_foreign_skeleton(retargeter, tmp_path):
    path = tmp_path / "mini.bvh"
    path.write_text(MINI_BVH)
    with pytest.raises(ValueError, match="mini.bvh: BVH lacks joints"):
        retargeter(read_bvh(path))


def test_mirror_pose(body):
    """Mirroring a pose mirrors its joints (x → −x, left ↔ right) and is an involution."""
    torch.manual_seed(1)
    pose = torch.randn(4, body.num_joints, 3, dtype=torch.float64) * 0.4
    m = mirror_pose(pose, body.joint_names)
    torch.testing.assert_close(mirror_pose(m, body.joint_names), pose)
    c_joints = body.canonical()[1][0]
    j = joints_from_pose(pose, c_joints, body.canonical_rotations, body.parents)
    jm = joints_from_pose(m, c_joints, body.canonical_rotations, body.parents)
    perm = [body.joint_names.index(n.replace("Left", "#").replace("Right", "Left").replace("#", "Right")
                                   .replace("LHip", "#").replace("RHip", "LHip").replace("#", "RHip")
                                   .replace("LThumb", "#").replace("RThumb", "LThumb").replace("#", "RThumb"))
            for n in body.joint_names]
    expected = j[:, perm] * torch.tensor([-1.0, 1.0, 1.0], dtype=j.dtype)
    # Anny's mesh is symmetric to ~1 mm; its joints follow
    assert (jm - expected).norm(dim=-1).max() < 5e-3


def test_amass_reader_round_trip(tmp_path):
    """A synthetic file in AMASS's layout: θ recomposes to SMPL's local rotations, root in y-up."""
    from dig_models.body.base import canonical_rotations_from_rotvecs
    from dig_models.body.smpl_body import CANONICAL_ROTVECS, SMPL_JOINT_NAMES

    rng = np.random.default_rng(0)
    t = 7
    poses = rng.normal(scale=0.4, size=(t, 156))
    trans = rng.normal(size=(t, 3))
    path = tmp_path / "subject01" / "seq_poses.npz"
    path.parent.mkdir()
    np.savez(path, poses=poses, trans=trans, betas=rng.normal(size=16), mocap_framerate=120.0,
             gender=np.array("neutral"))
    seq = read_amass_npz(path)
    assert seq.pose.shape == (t, 24, 3) and seq.fps == 120.0 and seq.betas.shape == (16,)
    c = canonical_rotations_from_rotvecs(list(SMPL_JOINT_NAMES), CANONICAL_ROTVECS, torch.float64)
    local = roma.rotvec_to_rotmat(torch.as_tensor(poses[:, :72]).reshape(t, 24, 3))
    recomposed = roma.rotvec_to_rotmat(seq.pose) @ c
    torch.testing.assert_close(recomposed[:, 1:], local[:, 1:], atol=1e-9, rtol=0)
    # root: a z-up rotation seen in the y-up world; a z-up "up" vector maps to +y
    up = torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=torch.float64)
    torch.testing.assert_close(recomposed[:, 0], up @ local[:, 0], atol=1e-9, rtol=0)
    np.testing.assert_allclose(seq.trans.numpy(), trans[:, [0, 2, 1]] * [1, 1, -1], atol=1e-12)
    # the directory loader finds it and names the subject after its folder
    from data.poses import load_amass_corpus

    corpus = load_amass_corpus(tmp_path, SMPL_JOINT_NAMES)
    assert corpus.poses.shape == (t, 24, 3) and set(corpus.subjects) == {"subject01"}


def test_amass_reader_errors(tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, poses=np.zeros((3, 10)), trans=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="bad.npz: expected poses"):
        read_amass_npz(path)
    np.savez(path, trans=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="bad.npz: AMASS npz lacks 'poses'"):
        read_amass_npz(path)
