"""SMPL backend on a synthetic model file in SMPL's layout (no real SMPL file enters the repo)."""
import math
import pickle

import numpy as np
import pytest
import torch

from dig_models.body import load_body_model


def write_tiny_smpl(path, fmt="npz"):
    """3-joint chain root → j1 → j2; each vertex bound to one joint; J regressed from vertices 0..2."""
    rng = np.random.default_rng(0)
    v_template = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 2.0, 0.0], [1.0, 1.0, 0.0], [1.0, 2.0, 0.5]])
    weights = np.zeros((5, 3))
    weights[[0, 1, 2, 3, 4], [0, 1, 2, 1, 2]] = 1.0
    d = dict(
        v_template=v_template,
        shapedirs=rng.normal(size=(5, 3, 4)) * 0.01,
        posedirs=rng.normal(size=(5 * 3, 18)) * 0.01,   # (3V, 9(J−1)), the pkl layout
        J_regressor=np.eye(3, 5),
        weights=weights,
        kintree_table=np.array([[4294967295, 0, 1], [0, 1, 2]]),
        f=np.array([[0, 1, 3], [1, 2, 4]]),
    )
    if fmt == "npz":
        np.savez(path, **d)
    else:
        with open(path, "wb") as fh:
            pickle.dump(d, fh)
    return d


@pytest.mark.parametrize("fmt", ["npz", "pkl"])
def test_lbs_of_known_pose_equals_hand_computation(tmp_path, fmt):
    path = tmp_path / f"tiny.{fmt}"
    d = write_tiny_smpl(path, fmt)
    body = load_body_model(f"smpl:{path}", dtype=torch.float64)
    assert body.num_joints == 3 and body.parents == [-1, 0, 1] and body.num_betas == 4
    betas = torch.tensor([[0.5, -1.0, 0.2, 0.0]], dtype=torch.float64)
    pose = torch.zeros(1, 3, 3, dtype=torch.float64)
    pose[0, 1] = torch.tensor([0.0, 0.0, math.pi / 2])  # joint 1: +90° about z
    out = body(betas, pose)

    # by hand
    v_shaped = d["v_template"] + np.einsum("vkl,l->vk", d["shapedirs"], betas[0].numpy())
    joints = v_shaped[:3]
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    feat = np.concatenate([(rz - np.eye(3)).ravel(), np.zeros(9)])
    v_posed = v_shaped + (d["posedirs"] @ feat).reshape(5, 3)
    expect = np.empty((5, 3))
    expect[0] = v_posed[0]                                     # root, unrotated
    for i in (1, 3):                                           # bound to joint 1
        expect[i] = joints[1] + rz @ (v_posed[i] - joints[1])
    j2 = joints[1] + rz @ (joints[2] - joints[1])
    for i in (2, 4):                                           # bound to joint 2 (no own rotation)
        expect[i] = j2 + rz @ (v_posed[i] - joints[2])
    expect -= joints[0]                                        # root joint at the origin
    assert np.allclose(out.vertices[0].numpy(), expect, atol=1e-10)
    assert np.allclose(out.joints[0, 2].numpy(), j2 - joints[0], atol=1e-10)
    # canonical → posed transforms reproduce the joint-2 vertex (rigid, no pose correctives there)
    g = out.transforms[0, 1].numpy()
    c = out.canonical_vertices[0, 3].numpy()
    moved = g[:3, :3] @ c + g[:3, 3]
    corr = (d["posedirs"] @ feat).reshape(5, 3)[3]
    assert np.allclose(moved + rz @ corr, out.vertices[0, 3].numpy(), atol=1e-10)


def test_bad_smpl_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_body_model(f"smpl:{tmp_path / 'none.npz'}")
    bad = tmp_path / "bad.npz"
    np.savez(bad, v_template=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="lacks shapedirs"):
        load_body_model(f"smpl:{bad}")
    junk = tmp_path / "junk.pkl"
    junk.write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="not a readable SMPL"):
        load_body_model(f"smpl:{junk}")
    with pytest.raises(ValueError, match="needs a model file"):
        load_body_model("smpl")
