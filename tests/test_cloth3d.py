"""CLOTH3D reader: a tiny sample in CLOTH3D's layout, made here from a synthetic SMPL file,
read back into DIG's conventions (template on the mean body, frames, β, θ, transl)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from data import cloth3d
from data.cloth3d import R_ZUP, read_obj, read_pc16, read_sample, rest_pose, rot_z, write_pc16
from dig_models.files import write_mesh

SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
JOINT_POS = np.array([
    [0, 0, 0], [0.1, -0.08, 0], [-0.1, -0.08, 0], [0, 0.1, 0], [0.12, -0.35, 0], [-0.12, -0.35, 0],
    [0, 0.2, 0], [0.13, -0.5, 0], [-0.13, -0.5, 0], [0, 0.3, 0], [0.13, -0.55, 0.03], [-0.13, -0.55, 0.03],
    [0, 0.45, 0], [0.05, 0.4, 0], [-0.05, 0.4, 0], [0, 0.52, 0], [0.16, 0.38, 0], [-0.16, 0.38, 0],
    [0.2, 0.3, 0], [-0.2, 0.3, 0], [0.22, 0.2, 0], [-0.22, 0.2, 0], [0.23, 0.15, 0], [-0.23, 0.15, 0],
])


def make_smpl(path) -> None:
    """A synthetic SMPL-format model: an ellipsoid 'body' with the 24 SMPL joints."""
    import trimesh

    s = trimesh.creation.icosphere(4, radius=1.0)
    v = s.vertices * np.array([0.25, 0.6, 0.15])
    d = np.linalg.norm(v[:, None] - JOINT_POS[None], axis=2)  # (V, 24)
    near = np.argsort(d, axis=0)[:8]  # 8 closest vertices regress each joint
    jreg = np.zeros((24, len(v)))
    for j in range(24):
        jreg[j, near[:, j]] = 1.0 / 8
    w = np.exp(-d / 0.05)
    w /= w.sum(1, keepdims=True)
    shapedirs = np.zeros((len(v), 3, 10))
    shapedirs[:, :, 0] = 0.1 * v  # β0: overall size
    shapedirs[:, 1, 1] = 0.1 * v[:, 1]  # β1: height
    kt = np.stack([np.array(SMPL_PARENTS) % (2**32), np.arange(24)])
    np.savez(path, v_template=v, shapedirs=shapedirs, posedirs=np.zeros((len(v), 3, 207)), J_regressor=jreg,
             weights=w, kintree_table=kt, f=s.faces)


@pytest.fixture(scope="module")
def smpl_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("smpl") / "SMPL_SYNTH.npz"
    make_smpl(p)
    return p


@pytest.fixture(scope="module")
def smpl(smpl_path):
    from dig_models.body import load_body_model

    return load_body_model(f"smpl:{smpl_path}", dtype=torch.float64)


def _lbs(x, w, g):
    t = torch.einsum("vj,...jik->...vik", w, g)
    return torch.einsum("...vik,vk->...vi", t[..., :3, :3], x) + t[..., :3, 3]


def write_fixture(d, body, template, faces, betas, poses, transl, zrot):
    """CLOTH3D's layout from a canonical garment and DIG body parameters (the forward direction)."""
    from scipy.io import savemat
    from scipy.spatial import cKDTree

    t = len(poses)
    nb = body.num_betas
    b = torch.zeros(2, nb, dtype=torch.float64)
    b[0, : len(betas)] = torch.as_tensor(betas)
    with torch.no_grad():
        rest = body(b, torch.as_tensor(rest_pose(body)).expand(2, -1, -1))
        canon = body(b)
        posed = body(b[:1].expand(t, -1), torch.as_tensor(poses), torch.as_tensor(transl))
    t0, tb = canon.canonical_vertices[1].numpy(), canon.canonical_vertices[0].numpy()
    vb = cKDTree(t0).query(template)[1]
    w = body.skinning_weights[torch.as_tensor(vb)]
    x = torch.as_tensor(template)
    # T-pose garment on shape β
    x_rest0 = _lbs(x, w, rest.transforms[1]).numpy()
    rb, rm = rest.vertices[0].numpy(), rest.vertices[1].numpy()
    vr = cKDTree(rm).query(x_rest0)[1]
    x_rest = x_rest0 + (rb[vr] - rm[vr])
    write_mesh(d / "Tshirt.obj", (rot_z(zrot) @ R_ZUP @ x_rest.T).T, faces)
    # frames: the garment skinned with the body (shape β)
    frames = _lbs(torch.as_tensor(template + (tb[vb] - t0[vb])), w, posed.transforms).numpy()
    trans_c3d = transl @ R_ZUP.T
    write_pc16(d / "Tshirt.pc16", frames @ R_ZUP.T - trans_c3d[:, None])
    local = cloth3d._rotmat(poses) @ body.canonical_rotations.double().numpy()
    local[:, 0] = R_ZUP @ local[:, 0]
    savemat(d / "info.mat", {"info": {
        "poses": cloth3d._rotvec(local).reshape(t, 72).T, "shape": np.asarray(betas, float), "trans": trans_c3d.T,
        "gender": 1, "zrot": zrot,
        "outfit": {"Tshirt": {"fabric": "cotton", "texture": {"type": "color", "data": np.array([0.2, 0.3, 0.9])}}}}})
    return frames


def band(body):
    """An open band around the synthetic torso, 2 cm outside, in the canonical pose."""
    from dig_models.geometry.mesh_queries import vertex_normals

    with torch.no_grad():
        v = body().canonical_vertices[0].numpy()
    f = body.faces.numpy()
    sel = (v[:, 1] > 0.0) & (v[:, 1] < 0.3)
    keep = sel[f].all(1)
    used = np.unique(f[keep])
    remap = -np.ones(len(v), int)
    remap[used] = np.arange(len(used))
    return v[used] + 0.02 * vertex_normals(v, f)[used], remap[f[keep]]


@pytest.fixture(scope="module")
def sample(smpl, tmp_path_factory):
    d = tmp_path_factory.mktemp("cloth3d") / "01_01_s0"
    d.mkdir()
    rng = np.random.default_rng(0)
    tpl, faces = band(smpl)
    poses = rng.normal(scale=0.2, size=(4, 24, 3))
    transl = rng.normal(scale=0.3, size=(4, 3))
    betas = np.zeros(10)
    betas[:2] = [0.6, -0.5]
    frames = write_fixture(d, smpl, tpl, faces, betas, poses, transl, zrot=0.7)
    return d, tpl, faces, poses, transl, betas, frames


def test_pc16_and_obj_round_trip(tmp_path):
    frames = np.random.default_rng(1).normal(size=(3, 5, 3)).astype(np.float32)
    write_pc16(tmp_path / "g.pc16", frames)
    back = read_pc16(tmp_path / "g.pc16")
    assert back.shape == (3, 5, 3)
    np.testing.assert_allclose(back, frames, atol=2e-3)  # half floats
    assert (tmp_path / "g.pc16").stat().st_size == 32 + 3 * 5 * 3 * 2
    (tmp_path / "q.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1 4/1\n")
    v, f = read_obj(tmp_path / "q.obj")
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_bad_files_name_the_file(tmp_path):
    (tmp_path / "bad.pc16").write_bytes(b"NOTACACHE\0\0\0" + bytes(20))
    with pytest.raises(ValueError, match="bad.pc16.*signature"):
        read_pc16(tmp_path / "bad.pc16")
    write_pc16(tmp_path / "short.pc16", np.zeros((2, 4, 3)))
    (tmp_path / "short.pc16").write_bytes((tmp_path / "short.pc16").read_bytes()[:-4])
    with pytest.raises(ValueError, match="short.pc16.*2 frames"):
        read_pc16(tmp_path / "short.pc16")


def test_cloth3d_fixture_round_trip(smpl, sample):
    d, tpl, faces, poses, transl, betas, frames = sample
    g = read_sample(d, "Tshirt", smpl, iterations=0)
    assert g.garment_class == "upper" and g.fabric == "cotton" and g.gender == 1
    assert g.faces.shape == faces.shape and g.frames.shape == frames.shape
    np.testing.assert_allclose(g.betas, betas, atol=1e-6)
    np.testing.assert_allclose(g.transl, transl, atol=1e-5)
    # same rotations (axis-angle may differ by 2π only for |θ| ≈ π, not here)
    np.testing.assert_allclose(g.poses, poses, atol=1e-5)
    np.testing.assert_allclose(g.frames, frames, atol=2e-3)  # float16 cache
    # template back on the mean body in the canonical pose (β shifts it by ~1.5 cm; closest-vertex
    # displacements are piecewise constant, so a fraction of a mm of error remains)
    err = np.linalg.norm(g.template - tpl, axis=1)
    assert np.median(err) < 2e-4 and err.max() < 1e-3, (np.median(err), err.max())


def test_neutral_shape_smoothing(smpl, sample):
    d, tpl, *_ = sample
    raw = read_sample(d, "Tshirt", smpl, iterations=0)
    smooth = read_sample(d, "Tshirt", smpl, smoothing=0.2, iterations=1)
    moved = np.linalg.norm(smooth.template - raw.template, axis=1)
    assert 0 < moved.max() < 0.02  # λ = 0.2 moves vertices, by less than an edge
    err = np.linalg.norm(smooth.template - tpl, axis=1)
    assert np.median(err) < 4e-3


def test_garment_skinned_with_read_parameters_matches_frames(smpl, sample):
    """The read template, skinned by the body at the read β, θ, transl, lands on the read frames."""
    from scipy.spatial import cKDTree

    d, *_ = sample
    g = read_sample(d, "Tshirt", smpl, iterations=0)
    t = len(g.poses)
    b = torch.as_tensor(g.betas, dtype=torch.float64)[None].expand(t, -1)
    with torch.no_grad():
        out = smpl(b, torch.as_tensor(g.poses, dtype=torch.float64), torch.as_tensor(g.transl, dtype=torch.float64))
        t0 = smpl().canonical_vertices[0].numpy()
    vb = cKDTree(t0).query(g.template)[1]
    x = torch.as_tensor(g.template + (out.canonical_vertices[0].numpy()[vb] - t0[vb]))
    posed = _lbs(x, smpl.skinning_weights[torch.as_tensor(vb)], out.transforms).numpy()
    err = np.linalg.norm(posed - g.frames, axis=2)
    assert np.median(err) < 5e-3 and err.max() < 0.02, (np.median(err), err.max())


def test_wrong_point_count_is_reported(smpl, sample, tmp_path):
    import shutil

    d, *_ = sample
    bad = tmp_path / "bad_sample"
    shutil.copytree(d, bad)
    write_pc16(bad / "Tshirt.pc16", np.zeros((4, 7, 3)))
    with pytest.raises(ValueError, match="Tshirt.pc16: 7 points"):
        read_sample(bad, "Tshirt", smpl)
    with pytest.raises(ValueError, match="no garment 'Dress'"):
        read_sample(d, "Dress", smpl)


def test_cloth3d_import_command(sample, smpl_path, tmp_path, capsys):
    """`dig data import-cloth3d` writes a DIG sequence folder that the dataset reader loads back."""
    from data.formats import load_index, load_sequence
    from fitting.cli import main

    d, tpl, faces, poses, transl, betas, frames = sample
    out = tmp_path / "ds"
    argv = ["data", "import-cloth3d", str(d), "--smpl", str(smpl_path), "--out", str(out)]
    assert main(argv) == 0
    seq = load_sequence(out / "01_01_s0_Tshirt")
    assert seq.garment["class"] == "upper" and seq.num_frames == 4
    np.testing.assert_allclose(seq.frames["garment_vertices"], frames, atol=2e-3)
    np.testing.assert_allclose(seq.frames["pose"], poses, atol=1e-5)
    assert np.linalg.norm(seq.template_vertices - tpl, axis=1).max() < 0.01
    assert [e["id"] for e in load_index(out)] == ["01_01_s0_Tshirt"]
    assert main(["data", "import-cloth3d", str(d), "--out", str(out)]) == 2
    assert "needs --smpl" in capsys.readouterr().err
