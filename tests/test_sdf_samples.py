"""Interpenetration-aware SDF samples: values and signs on a sphere, IR 0 % after push-out where the
inflated shell cuts the body, the fixed normalisation, and the atomic writer."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from dig_models.geometry.mesh_queries import MeshQuery, interpenetration_ratio, vertex_normals
from data.sdf_samples import SdfSampleConfig, preprocess_garment, save_samples, shell_distance_grid
from dig_models.garment_space import GARMENT_SPACES, check_fits, denormalize, normalize

SMALL = dict(n_surface=4000, n_uniform=3000, n_near=4000)


@pytest.fixture(scope="module")
def anny():
    from dig_models.body import load_body_model

    body = load_body_model("anny")
    with torch.no_grad():
        v = body().canonical_vertices[0].double().numpy()
    return v, body.faces.numpy()


def test_normalisation_round_trip_and_fit(anny):
    v, _ = anny
    p = np.random.default_rng(0).normal(size=(100, 3))
    for cls in GARMENT_SPACES:
        np.testing.assert_allclose(denormalize(normalize(p, cls), cls), p, atol=1e-12)
        t = torch.as_tensor(p)
        torch.testing.assert_close(denormalize(normalize(t, cls), cls), t)
    # the body parts each class covers fit with room to spare
    wrists = np.abs(v[:, 0]) < 0.53  # sleeves end at the wrists (x = ±0.52 m); hands are bare
    check_fits(v[(v[:, 1] > -0.35) & (v[:, 1] < 0.6) & wrists], "upper", margin=0.05)
    check_fits(v[(v[:, 1] < 0.25) & (np.abs(v[:, 0]) < 0.45)], "lower", margin=0.05)
    with pytest.raises(ValueError, match="does not fit"):
        check_fits(v, "upper")  # the legs do not


def test_sphere_samples_values_and_signs():
    """A closed sphere of radius r as the 'garment': f = |‖x − c‖ − r| − ε exactly."""
    gs = GARMENT_SPACES["upper"]
    c, r, eps = np.array(gs.center), 0.2, 0.03
    s = trimesh.creation.icosphere(subdivisions=4, radius=r)
    body = trimesh.creation.icosphere(subdivisions=2, radius=0.05)  # far inside, never touched
    cfg = SdfSampleConfig(resolution=64, epsilon=eps, **SMALL)
    res = preprocess_garment(s.vertices + c, s.faces, "upper", body.vertices + c, body.faces, cfg)
    assert res.ir_initial == 0.0 and res.ir_clean == 0.0 and not res.moved.any()
    # only a band of the 64³ grid was evaluated node by node
    assert 0 < res.grid_points_evaluated < 0.5 * 64**3
    smp = res.samples
    scale = gs.scale
    # X_s lie on the shell, ‖x − c‖ = r ± ε, with normals pointing away from the sphere surface
    rad = np.linalg.norm(smp["surface_points"] * scale, axis=1)
    np.testing.assert_allclose(np.abs(rad - r), eps, atol=0.004)
    radial = smp["surface_points"] / np.linalg.norm(smp["surface_points"], axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", smp["surface_normals"], radial) * np.sign(rad - r)
    assert np.median(cos) > 0.99
    # X_v: signed distance to the shell, negative inside, in normalised units
    x = smp["volume_points"] * scale
    exact = (np.abs(np.linalg.norm(x, axis=1) - r) - eps) / scale
    np.testing.assert_allclose(smp["volume_sdf"], exact, atol=0.004 / scale)
    assert (np.sign(smp["volume_sdf"]) == np.sign(exact))[np.abs(exact) > 0.004 / scale].all()
    u = smp["volume_points"][: int(smp["n_uniform"])]
    assert u.min() >= -1 and u.max() <= 1 and abs(u.mean()) < 0.05  # uniform over the cube
    assert (smp["volume_sdf"] < 0).mean() > 0.05  # near-surface samples land inside the shell too


def test_coarse_to_fine_grid_matches_full_grid():
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    q = MeshQuery(s.vertices, s.faces, winding_number=False)
    r, eps = 40, 0.08
    vol, n = shell_distance_grid(q, r, eps, block=8)
    g = -1 + np.stack(np.meshgrid(*[np.arange(r)] * 3, indexing="ij"), -1).reshape(-1, 3) * (2 / (r - 1))
    full = (q.unsigned_distance(g) - eps).reshape(r, r, r)
    band = full < 2 * (2 / (r - 1))
    np.testing.assert_allclose(vol[band], full[band], atol=1e-6)
    assert (vol[~band] > 0).all() and n < r**3


def _torso_band(anny, offset):
    v, f = anny
    n = vertex_normals(v, f)
    sel = (v[:, 1] > 0.0) & (v[:, 1] < 0.3) & (np.abs(v[:, 0]) < 0.2)
    keep = sel[f].all(1)
    used = np.unique(f[keep])
    remap = -np.ones(len(v), int)
    remap[used] = np.arange(len(used))
    return v[used] + offset * n[used], remap[f[keep]]


def test_push_out_removes_interpenetration(anny):
    """A band 3 mm outside the torso: its inflated shell (ε = 2 cm) cuts the body; M_clean does not."""
    bv, bf = anny
    gv, gf = _torso_band(anny, 0.003)
    body = MeshQuery(bv, bf)
    assert interpenetration_ratio(gv, gf, body) == 0.0  # the garment itself is outside
    cfg = SdfSampleConfig(resolution=96, epsilon=0.02, **SMALL)
    res = preprocess_garment(gv, gf, "upper", bv, bf, cfg)
    assert res.ir_initial > 20.0, res.ir_initial
    assert res.ir_clean == 0.0
    assert res.moved.sum() > 0.2 * len(res.moved)
    # pushed vertices sit about μ outside the body (v_c + μ·n_vc can graze a crease: allow a few)
    clean_m = denormalize(res.clean_vertices.astype(np.float64), "upper")
    d = body.signed_distance(clean_m[res.moved])
    assert (d > 0).mean() > 0.99 and d.min() > -cfg.mu and np.median(d) == pytest.approx(cfg.mu, abs=1e-3)
    # "w/o proc" surface samples go inside the body, the processed ones do not
    inside = lambda pts: body.contains(denormalize(pts.astype(np.float64), "upper")).mean()  # noqa: E731
    assert inside(res.samples_noproc["surface_points"]) > 0.1
    assert inside(res.samples["surface_points"]) < 0.002


def test_epsilon_must_exceed_grid_step(anny):
    gv, gf = _torso_band(anny, 0.01)
    with pytest.raises(ValueError, match="must exceed the grid step"):
        preprocess_garment(gv, gf, "upper", *anny, SdfSampleConfig(resolution=64, epsilon=0.01))


def test_save_samples_atomic(tmp_path):
    smp = {"surface_points": np.zeros((3, 3), np.float32), "volume_sdf": np.ones(2, np.float32)}
    save_samples(tmp_path / "s.npz", smp, "lower", SdfSampleConfig())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.npz"]
    z = np.load(tmp_path / "s.npz")
    assert str(z["garment_class"]) == "lower" and z["scale"] == pytest.approx(0.62)
    assert z["epsilon"] == pytest.approx(0.01 / 0.62)


def _dataset(root, anny, classes=("upper", "upper")):
    from dig_models.files import write_mesh

    gv, gf = _torso_band(anny, 0.003)
    for i, cls in enumerate(classes):
        d = root / f"seq_{i:02d}"
        d.mkdir(parents=True)
        write_mesh(d / "template.obj", gv, gf)
        (d / "garment.json").write_text(f'{{"class": "{cls}"}}')
        (d / "DONE").write_text("")
    (root / "seq_99_unfinished").mkdir()  # no DONE: left alone
    return root


def test_preprocess_command_writes_and_resumes(anny, tmp_path, capsys):
    from fitting.cli import main

    root = _dataset(tmp_path / "ds", anny)
    argv = ["data", "preprocess", str(root), "--resolution", "48", "--epsilon", "0.035", "--skin-samples", "8"]
    assert main(argv) == 0
    import json

    for s in ("seq_00", "seq_01"):
        names = sorted(p.name for p in (root / s).iterdir())
        assert names == sorted(["DONE", "garment.json", "template.obj", "preprocess.json", "sdf_samples.npz",
                                "sdf_samples_noproc.npz", "skin_targets.npz", "mesh_initial.ply", "mesh_clean.ply"])
        rec = json.loads((root / s / "preprocess.json").read_text())
        assert rec["ir_initial_percent"] > 10 and rec["ir_clean_percent"] == 0.0
    assert json.loads((root / "seq_01" / "preprocess.json").read_text())["copied_from"] == "seq_00"
    assert list((root / "seq_99_unfinished").iterdir()) == []
    z = np.load(root / "seq_00" / "skin_targets.npz")
    np.testing.assert_allclose(z["weights"].sum(1), 1.0, atol=1e-5)
    assert z["points"].shape[0] == int(z["n_template"] + z["n_surface"] + z["n_near"])
    assert "M_clean mean 0.000%" in capsys.readouterr().out
    # a second run finds everything done and rewrites nothing
    mtime = (root / "seq_00" / "sdf_samples.npz").stat().st_mtime_ns
    assert main(argv) == 0
    assert "0 to do" in capsys.readouterr().err
    assert (root / "seq_00" / "sdf_samples.npz").stat().st_mtime_ns == mtime


def test_preprocess_command_bad_class(anny, tmp_path, capsys):
    from fitting.cli import main

    root = _dataset(tmp_path / "ds", anny, classes=("gown",))
    assert main(["data", "preprocess", str(root), "--resolution", "48", "--epsilon", "0.035"]) == 2
    err = capsys.readouterr().err
    assert "seq_00/garment.json" in err and "'gown'" in err
    assert not (root / "seq_00" / "preprocess.json").exists() and not (root / "seq_00" / "sdf_samples.npz").exists()
