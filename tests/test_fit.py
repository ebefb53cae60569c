"""Image fitting end to end: a tiny fit writes every output and lowers the loss; a known
global pose is recovered from its own render; bad inputs give one line and no output."""
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import roma
import torch
from PIL import Image

from dig_models.garment_model import save_sdf, save_skinning
from dig_models.sdf import GarmentSDF, GarmentSDFConfig
from dig_models.skinning import GarmentSkinning, SkinningConfig
from fitting.camera import Camera
from fitting.fit import FitConfig, Fitter, lazy_surface
from fitting.render import MaskRenderer, MeshInput

ROOT = Path(__file__).resolve().parent.parent
CAM = Camera(160.0, 160.0, 32.0, 32.0, 64, 64)


def body_render(body, pose, transl, camera=CAM):
    with torch.no_grad():
        v = body(None, pose, transl).vertices[0]
    m = MaskRenderer(camera, 3, 4).render_target([MeshInput(v, body.faces, 0)], spp=32)
    return m


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory, anny_body):
    """Untrained but real models (the SDF starts as a sphere in the upper-garment cube)."""
    d = tmp_path_factory.mktemp("weights")
    torch.manual_seed(0)
    sdf = GarmentSDF(GarmentSDFConfig(width=32, geometric_init_radius=0.45))
    save_sdf(d / "upper_sdf.safetensors", sdf, 0.01 * torch.randn(3, 12), "upper", ["a", "b", "c"])
    sk = GarmentSkinning(SkinningConfig(anny_body.num_vertices, anny_body.num_joints - 1, weight_width=16,
                                        weight_depth=1, pose_width=16, pose_depth=1))
    save_skinning(d / "upper_skinning.safetensors", sk, "upper")
    return d


def upright(transl=(0.0, 0.1, 3.0), yaw=0.0):
    pose = torch.zeros(1, 31, 3)
    r = roma.rotvec_to_rotmat(torch.tensor([math.pi, 0, 0])) @ roma.rotvec_to_rotmat(torch.tensor([0, yaw, 0.0]))
    pose[0, 0] = roma.rotmat_to_rotvec(r)
    return pose, torch.tensor([list(transl)])


def test_lazy_surface_matches_differentiable_surface():
    """Same value (x) and the same ∂L/∂z as differentiable_surface, with f evaluated in the
    backward pass at the vertices whose gradient is non-zero only."""
    from dig_models.meshing import differentiable_surface

    torch.manual_seed(0)
    sdf = GarmentSDF(GarmentSDFConfig(width=32, geometric_init_radius=0.45)).double()
    with torch.no_grad():
        for lin in sdf.layers:  # make the latent matter
            lin.weight.add_(0.1 * torch.randn_like(lin.weight))
    x = torch.nn.functional.normalize(torch.randn(200, 3, dtype=torch.float64), dim=-1) * 0.45
    z = (0.1 * torch.randn(12, dtype=torch.float64)).requires_grad_(True)
    _, n = sdf.value_and_normal(x, z.detach())
    w = torch.randn(200, 3, dtype=torch.float64)
    w[::3] = 0.0  # vertices without gradient (as off-silhouette vertices of a render)
    timing = {}
    xs = lazy_surface(sdf, x, z, n, timing)
    assert torch.equal(xs, x)
    (g_lazy,) = torch.autograd.grad((xs * w).sum(), z)
    (g_ref,) = torch.autograd.grad((differentiable_surface(x, sdf(x, z), n) * w).sum(), z)
    assert torch.allclose(g_lazy, g_ref, rtol=1e-10, atol=1e-12) and g_ref.abs().max() > 1e-6
    assert timing["sdf_points"] == 200 - len(range(0, 200, 3))


def test_recovers_global_translation_and_rotation(anny_body):
    pose, transl = upright((0.05, 0.1, 3.0), yaw=0.0)
    target = body_render(anny_body, pose, transl)
    init_pose, init_transl = upright((0.15, 0.0, 3.3), yaw=0.25)
    cfg = FitConfig(iters=60, stage_fractions=(1.0, 0.0, 0.0), lr_transl=0.02, lr_pose=0.03, w_keypoints=0.0)
    f = Fitter(anny_body, {}, target, CAM, cfg, init={"pose": init_pose[0].numpy(), "transl": init_transl[0].numpy(),
                                                       "betas": np.zeros(6)})
    res = f.run()
    err_t = (res.body.transl - transl).norm().item()
    r_fit = roma.rotvec_to_rotmat(res.body.pose[0, 0])
    r_true = roma.rotvec_to_rotmat(pose[0, 0])
    err_r = roma.rotmat_geodesic_distance(r_fit, r_true).item()
    assert err_t < 0.6 * 0.33 and err_r < 0.6 * 0.25, (err_t, err_r)  # both errors at least 40 % smaller
    assert res.iou["body"] > 0.8


def test_the_fit_renders_the_body_proxy_and_the_full_body_when_asked(anny_body):
    """``render_body_faces`` sets the triangles of the body the fit renders; 0: the body's own."""
    target = body_render(anny_body, *upright())
    for n, expected in ((8000, 8000), (0, len(anny_body.faces))):
        f = Fitter(anny_body, {}, target, CAM, FitConfig(render_body_faces=n))
        v = anny_body(f.params.betas, f.current_pose(), f.params.transl).vertices[0]
        mesh = f.body_mesh(v)
        assert (len(mesh.faces) <= expected) if n else (len(mesh.faces) == expected)
        assert len(mesh.faces) > 0.9 * expected
    with pytest.raises(ValueError, match="render_body_faces must be >= 0"):
        FitConfig(render_body_faces=-1)


def tiny_upper_inputs(tmp_path, body):
    """A 64² label map (simple labels) of an upright body with an "upper garment" patch, and its camera."""
    from fitting.fit_command import read_inputs

    pose, transl = upright()
    target = body_render(body, pose, transl)
    lab = np.zeros((64, 64), np.uint8)
    lab[target[..., 0].numpy() > 0.5] = 1
    lab[24:40, 26:38] = 2  # an "upper garment" patch over the torso
    seg = tmp_path / "seg.png"
    Image.fromarray(lab).save(seg)
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps(CAM.to_dict()))
    return read_inputs(str(seg), "simple", camera=str(cam))


def test_tiny_end_to_end_fit_writes_everything(tmp_path, anny_body, tiny_weights):
    from fitting.fit_command import run_fit

    inputs = tiny_upper_inputs(tmp_path, anny_body)
    assert inputs.garments == ["upper"]
    out = tmp_path / "out"
    cfg = FitConfig(iters=14, resolution=64, mc_resolution=33, reextract_every=3)
    res = run_fit(inputs, str(out), cfg, weights=str(tiny_weights), show_progress=False)
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["body.obj", "upper.obj", "upper_canonical.obj", "params.json", "report.json", "overlay.png",
                            "masks.png", "loss.png", "fit.glb", "canonical.glb", "report.html"])
    rep = json.loads((out / "report.json").read_text())
    assert rep["iterations"] == 14 and set(rep["iou"]) == {"body", "upper"}
    assert rep["pose_space"]["chosen"] in ("angles", "latent") and set(rep["pose_space"]["data_terms"]) == {
        "angles", "latent"}  # the default runs the body stage both ways
    hist = res.history
    assert hist[-1]["silhouette"] < hist[0]["silhouette"]  # the one term present in every stage
    g = [h for h in hist if h["stage"] == 2]
    assert len(g) == 14 - round(14 * 0.2) - round(14 * 0.35) and "latent_upper" in g[0]
    params = json.loads((out / "params.json").read_text())
    assert len(params["garments"]["upper"]["z"]) == 12 and len(params["body"]["pose"]) == 31
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no partial folder left
    # the optional interpenetration penalty enters the garment stage's loss
    res = run_fit(inputs, str(tmp_path / "out_ip"), replace(cfg, iters=8, w_interpenetration=0.3),
                  weights=str(tiny_weights), show_progress=False)
    ip = [h["interpenetration"] for h in res.history if h["stage"] == 2]
    assert ip and all(np.isfinite(ip)) and min(ip) >= 0.0


def test_pose_prior_from_a_file(tmp_path, anny_body, tiny_weights):
    """FitConfig.pose_prior takes a trained prior's path; a missing one fails before any output."""
    import shutil

    from dig_models.pose_prior import WEIGHTS_DIR
    from fitting.fit import config_overrides
    from fitting.fit_command import read_inputs, run_fit

    pose, transl = upright()
    lab = (body_render(anny_body, pose, transl)[..., 0].numpy() > 0.5).astype(np.uint8)
    Image.fromarray(lab).save(tmp_path / "seg.png")
    (tmp_path / "camera.json").write_text(json.dumps(CAM.to_dict()))
    inputs = read_inputs(str(tmp_path / "seg.png"), "simple", camera=str(tmp_path / "camera.json"))
    missing = tmp_path / "no_prior.safetensors"
    cfg = FitConfig(iters=3, resolution=64, mc_resolution=33, **config_overrides([f"pose_prior={missing}"]))
    with pytest.raises(FileNotFoundError, match="no_prior.safetensors: pose prior weights not found"):
        run_fit(inputs, str(tmp_path / "out"), cfg, weights=str(tiny_weights), show_progress=False)
    assert not (tmp_path / "out").exists()
    mine = tmp_path / "mine.safetensors"
    shutil.copy(WEIGHTS_DIR / "cmu_mb.safetensors", mine)
    run_fit(inputs, str(tmp_path / "out"), replace(cfg, pose_prior=str(mine)), weights=str(tiny_weights),
            show_progress=False)
    assert json.loads((tmp_path / "out" / "report.json").read_text())["config"]["pose_prior"] == str(mine)


def test_body_stages_ignore_garment_pixels(anny_body, tiny_weights):
    """Before the garments are fitted, the silhouette term does not care whether the body
    covers the target's garment pixels (body_free_under_garments), and does otherwise."""

    from dig_models.garment_model import load_garment_model

    pose, transl = upright()
    target = body_render(anny_body, pose, transl)
    target[24:40, 26:38, 1] = target[24:40, 26:38, 0]  # an upper garment over the torso
    target[24:40, 26:38, 0] = 0.0
    gm = {"upper": load_garment_model("upper", tiny_weights)}
    for free in (True, False):
        f = Fitter(anny_body, gm, target, CAM, replace(FitConfig(), body_free_under_garments=free), init={
            "pose": pose[0].numpy(), "transl": transl[0].numpy()})
        t = f.coarse_target
        over = torch.zeros_like(t)
        over[..., 0] = t.amax(-1)                       # the body fills the clothed silhouette
        under = over.clone()
        under[..., 0] *= 1.0 - t[..., 1]                # the body leaves the garment's pixels
        with torch.no_grad():
            out = f.body(f.params.betas, f.params.pose, f.params.transl)
        a = f.loss("body", out, over)[1]["silhouette"]
        b = f.loss("body", out, under)[1]["silhouette"]
        assert (a == pytest.approx(b, abs=1e-6)) == free, (free, a, b)


def dig(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "fitting.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_bad_inputs_one_line_and_no_output(tmp_path, tiny_weights):
    lab = np.zeros((32, 32), np.uint8)
    lab[8:24, 12:20] = 5
    good = tmp_path / "seg.png"
    Image.fromarray(lab).save(good)
    trunc = tmp_path / "trunc.png"
    trunc.write_bytes(good.read_bytes()[:50])
    empty = tmp_path / "empty.png"
    Image.fromarray(np.zeros((32, 32), np.uint8)).save(empty)
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"fx": 50, "fy": 50, "cx": 16, "cy": 16, "width": 64, "height": 64}))
    nan_init = tmp_path / "init.json"
    nan_init.write_text(json.dumps({"transl": [0, float("nan"), 3]}))
    cases = [
        (["--seg", str(trunc)], "unreadable or truncated"),
        (["--seg", str(empty)], "person is empty"),
        (["--seg", str(good), "--garments", "lower", "--weights", str(tiny_weights)], "lower_sdf.safetensors: garment SDF weights not found"),
        (["--seg", str(good), "--garments", "shoes"], "--garments must be"),
        (["--seg", str(good), "--labels", "nope"], "invalid choice"),
        (["--seg", str(good), "--camera", str(cam)], "camera is 64x64 but the label map is 32x32"),
        (["--seg", str(good), "--body-init", str(nan_init)], "transl contains NaN"),
        (["--seg", str(good), "--weights", str(tmp_path / "no_weights")], "weights not found"),
    ]
    for args, message in cases:
        out = tmp_path / "out"
        r = dig("fit", *args, "--out", str(out))
        assert r.returncode == 2, (args, r.returncode)
        assert message in r.stderr, (args, r.stderr)
        if "invalid choice" not in r.stderr:
            lines = [ln for ln in r.stderr.strip().splitlines() if ln.startswith("dig fit")]
            assert len(lines) == 1, r.stderr
        assert not out.exists() or not any(out.iterdir()), args


class _SphereSDF(GarmentSDF):
    """A sphere in the garment cube whose radius is 0.35 + z₀ (normalised units)."""

    def forward(self, x, z):
        return x.norm(dim=-1) - (0.35 + z[..., 0])


def test_latent_search_starts_from_the_matching_family(anny_body):
    """The mean code lies between two families; the search starts from the family whose
    garment matches the target, and centres the latent regulariser there."""
    from dig_models.garment_model import GarmentModel
    from dig_models.meshing import MeshingConfig
    from dig_models.skinning import closest_vertex_skinning
    from fitting.fit import candidate_latents

    lat = torch.zeros(4, 12)
    lat[:, 0] = torch.tensor([-0.10, 0.12, -0.12, 0.10])
    ids = ["g0_small", "g1_big", "g2_small", "g3_big"]
    gm = GarmentModel("upper", _SphereSDF(GarmentSDFConfig(width=8)), lat, None, {"sdf": {"garment_ids": ids}})
    cands = candidate_latents(gm)
    assert [round(float(c[0]), 4) for c in cands] == [0.0, -0.11, 0.11]  # mean, then families in order
    pose, transl = upright()
    betas = torch.zeros(1, anny_body.num_betas)
    with torch.no_grad():
        out = anny_body(betas, pose, transl)
        mesh = gm.canonical_mesh(cands[2], MeshingConfig(33, 17))
        posed = closest_vertex_skinning(anny_body, mesh.vertices, betas, out)[0]
    target = MaskRenderer(CAM, 3, 4).render_target(
        [MeshInput(out.vertices[0], anny_body.faces, 0), MeshInput(posed, mesh.faces, 1)], spp=32)
    cfg = FitConfig(resolution=64, mc_resolution=33, fit_mc_resolution=33, collision_margin=0.0)
    f = Fitter(anny_body, {"upper": gm}, target, CAM, cfg,
               init={"pose": pose[0].numpy(), "transl": transl[0].numpy(), "betas": betas[0].numpy()})
    losses = f.choose_latents()["upper"]
    assert int(np.argmin(losses)) == 2 and losses[2] < 0.7 * min(losses[0], losses[1]), losses
    g = f.garments["upper"]
    assert torch.allclose(g.z.detach(), cands[2]) and torch.allclose(g.z_prior, cands[2])
    assert len(candidate_latents(GarmentModel("upper", gm.sdf, lat, None, {"sdf": {}}))) == 1  # no ids: the mean only


def test_surface_tracking_moves_vertices_with_z_between_extractions(anny_body):
    """Sphere of radius 0.35 + z₀: after an extraction, changing z moves the tracked vertices onto
    the new sphere (first order is exact for a sphere), keeps ∂x/∂z = −n ∂f/∂z, and leaves them
    in place without tracking."""
    from dig_models.garment_model import GarmentModel
    from dig_models.garment_space import normalize

    gm = GarmentModel("upper", _SphereSDF(GarmentSDFConfig(width=8)), torch.zeros(1, 12), None, {"sdf": {}})
    pose, transl = upright()
    init = {"pose": pose[0].numpy(), "transl": transl[0].numpy(), "betas": np.zeros(anny_body.num_betas)}
    target = torch.zeros(64, 64, 4)
    target[16:48, 24:40, 0] = 1.0  # a person's box (only the initial placement reads it)
    for tracking in (True, False):
        cfg = FitConfig(resolution=64, mc_resolution=33, fit_mc_resolution=33, collision_margin=0.0,
                        surface_tracking=tracking)
        f = Fitter(anny_body, {"upper": gm}, target, CAM, cfg, init=init)
        g = f.garments["upper"]
        f._extract(g)
        x0 = g.vertices.clone()
        with torch.no_grad():
            g.z[0] += 0.05
        g.z.requires_grad_(True)
        x = f._garment_points(g, with_latent_grad=True)[0]
        r = normalize(x, "upper").norm(dim=-1)
        if tracking:
            r_mc = normalize(x0, "upper").norm(dim=-1)  # marching cubes' radius, up to interpolation error
            assert torch.allclose(r - r_mc, torch.full_like(r, 0.05), atol=1e-4)
        else:
            assert torch.equal(x.detach(), x0)
        (gz,) = torch.autograd.grad(r.sum(), g.z)  # d|x|/dz₀ = 1 per vertex, in normalised units
        assert gz[0] == pytest.approx(len(r), rel=1e-3) and gz[1:].abs().max() < 1e-6


def test_cosine_factor_and_config_overrides():
    from fitting.fit import FitConfig, config_overrides, cosine_factor

    f = [cosine_factor(i, 11, 0.1) for i in range(11)]
    assert f[0] == pytest.approx(1.0) and f[-1] == pytest.approx(0.1) and f[5] == pytest.approx(0.55)
    assert all(a > b for a, b in zip(f, f[1:]))
    assert cosine_factor(3, 7, 1.0) == pytest.approx(1.0)
    kw = config_overrides(["garment_lr_final=0.2", "spp=2", "latent_prior_centre=mean"])
    assert kw == {"garment_lr_final": 0.2, "spp": 2, "latent_prior_centre": "mean"}
    assert FitConfig(**kw).garment_lr_final == 0.2
    assert config_overrides(["garment_lr_final=1"]) == {"garment_lr_final": 1.0}
    with pytest.raises(ValueError, match="no_such_field"):
        config_overrides(["no_such_field=1"])
    with pytest.raises(ValueError, match="iters takes a int"):
        config_overrides(["iters=abc"])



def test_fit_config_pose_space_flag():
    from fitting.fit_command import fit_config

    assert fit_config().pose_space == "best"
    assert fit_config(pose_space="angles").pose_space == "angles"
    with pytest.raises(ValueError, match="pose_space"):
        fit_config(pose_space="euler")
    for bad in ("garments:-1", "garments", "middle"):
        with pytest.raises(ValueError, match="pose_choice must be 'body', 'end' or 'garments:N'"):
            FitConfig(pose_choice=bad)
    # pose_choice: how many garment iterations each branch of 'best' runs before the choice
    from fitting.fit.config import choice_iterations

    assert fit_config().pose_choice == "body" and choice_iterations("body", 68) == 0
    assert fit_config(pose_choice="end").pose_choice == "end" and choice_iterations("end", 68) == 68
    assert choice_iterations("garments:20", 68) == 20 and choice_iterations("garments:90", 68) == 68
    with pytest.raises(ValueError, match="--pose-choice must be body or end"):
        fit_config(pose_choice="garments")
    with pytest.raises(ValueError, match="iters must be >= 1"):
        FitConfig(iters=0)


def testkeypoint_sigma_schedule():
    from fitting.fit import FitConfig, keypoint_sigma_schedule

    off = FitConfig(keypoint_sigma=0.03, keypoint_sigma_start=0.0)
    assert keypoint_sigma_schedule(off, "global", 0, 30, 52) == 0.03
    c = FitConfig(keypoint_sigma=0.02, keypoint_sigma_start=0.2)
    s = [keypoint_sigma_schedule(c, "global", i, 30, 52) for i in range(30)]
    s += [keypoint_sigma_schedule(c, "body", i, 30, 52) for i in range(52)]
    assert s[0] == pytest.approx(0.2) and s[-1] == pytest.approx(0.02)
    assert all(a > b for a, b in zip(s, s[1:]))
    assert s[40] == pytest.approx(0.2 * 0.1 ** (40 / 81))      # geometric over both stages
    assert keypoint_sigma_schedule(c, "garments", 0, 30, 52) == 0.02


def test_smplicit_procedure_recovers_a_sphere_garment(anny_body, monkeypatch):
    """The SMPLicit fitting baseline (fitting/smplicit_fit.py) on a sphere garment of radius
    0.35 + z₀ (z₀ = −0.05: 19 cm around the chest, inside the sampled band): its point loss is
    lowest at the rendered z₀, and a body-fixed fit with ``garment_loss='smplicit'`` moves z₀
    from 0.03 most of the way there, without rendering."""
    from dig_models.garment_model import GarmentModel
    from dig_models.meshing import MeshingConfig
    from dig_models.skinning import closest_vertex_skinning
    from fitting import smplicit_fit
    from fitting.smplicit_fit import SmplicitTargets

    monkeypatch.setattr(smplicit_fit, "POOL_SIZE", 1_000_000)
    gm = GarmentModel("upper", _SphereSDF(GarmentSDFConfig(width=8)), torch.zeros(1, 12), None, {"sdf": {}})
    pose, transl = upright()
    betas = torch.zeros(1, anny_body.num_betas)
    z_true = torch.zeros(12)
    z_true[0] = -0.05
    with torch.no_grad():
        out = anny_body(betas, pose, transl)
        mesh = gm.canonical_mesh(z_true, MeshingConfig(33, 17))
        posed = closest_vertex_skinning(anny_body, mesh.vertices, betas, out)[0]
    target = MaskRenderer(CAM, 3, 4).render_target(
        [MeshInput(out.vertices[0], anny_body.faces, 0), MeshInput(posed, mesh.faces, 1)], spp=32)
    t = SmplicitTargets(anny_body, betas, out, "upper", 1, target, CAM.project, lambda v: v, seed=0)
    assert t.stats["positive_pixels"] > 0.9 * t.stats["garment_pixels"] > 100 and t.stats["negative_points"] > 1000

    def mean_loss(z0):
        z = torch.zeros(12)
        z[0] = z0
        with torch.no_grad():
            return float(np.mean([float(t.loss(gm.sdf, z)) for _ in range(4)]))

    losses = {z0: mean_loss(z0) for z0 in (-0.1, -0.05, 0.0, 0.05)}
    assert min(losses, key=losses.get) == -0.05, losses
    with pytest.raises(ValueError, match="optimise_body=False"):
        FitConfig(garment_loss="smplicit")
    cfg = FitConfig(iters=40, resolution=64, mc_resolution=33, fit_mc_resolution=33, collision_margin=0.0,
                    optimise_body=False, garment_loss="smplicit", latent_search=False, lr_latent=0.01,
                    garment_lr_final=1.0, w_latent=0.0)
    f = Fitter(anny_body, {"upper": gm}, target, CAM, cfg,
               init={"pose": pose[0].numpy(), "transl": transl[0].numpy(), "betas": betas[0].numpy()})
    with torch.no_grad():
        f.garments["upper"].z[0] = 0.03
    res = f.run()
    z0 = float(res.garments["upper"].z[0])
    assert -0.065 < z0 < -0.03, z0
    assert f.timing["render"] < 1.0 and "smplicit_upper" in f.history[-1]   # only the final render


def test_lift_limbs_puts_joints_on_their_keypoints(anny_body):
    """Without an initial pose, the body stage starts with each limb bone turned onto its child's
    keypoint ray: the rest pose's arms and legs jump to where the keypoints are."""
    from fitting.inputs import Keypoints
    from fitting.synthetic import openpose_json

    cam = Camera(300.0, 300.0, 64.0, 64.0, 128, 128)
    pose, transl = upright((0.0, 0.1, 4.0))
    for j, rv in (("LeftUpLeg", (-0.9, 0.0, 0.0)), ("RightLeg", (0.8, 0.0, 0.0)), ("LeftArm", (0.0, 0.0, -0.8)),
                  ("RightForeArm", (0.0, -1.0, 0.0))):
        pose[0, anny_body.joint_index(j)] = torch.tensor(rv)
    with torch.no_grad():
        out = anny_body(None, pose, transl)
    target = MaskRenderer(cam, 3, 4).render_target([MeshInput(out.vertices[0], anny_body.faces, 0)], spp=8)
    kp = np.asarray(openpose_json(out, anny_body, cam)["people"][0]["pose_keypoints_2d"]).reshape(25, 3)
    from fitting.inputs import BODY25_POINTS

    idx = sorted(BODY25_POINTS)
    keypoints = Keypoints(kp[idx, :2], kp[idx, 2], tuple(BODY25_POINTS[i] for i in idx))
    f = Fitter(anny_body, {}, target, cam, FitConfig(), keypoints=keypoints,
               init={"transl": transl[0].numpy()})
    f.params.pose.data[0, 0] = pose[0, 0]  # the trunk placed, as after the global stage

    def pixel_error(names):
        with torch.no_grad():
            uv = cam.project(anny_body.points(anny_body(f.params.betas, f.params.pose, f.params.transl), names)[0])
        want = torch.as_tensor(np.stack([keypoints.xy[keypoints.joints.index(n)] for n in names]), dtype=torch.float32)
        return (uv - want).norm(dim=-1)

    ends = ["LeftLeg", "LeftFoot", "RightLeg", "RightFoot", "LeftForeArm", "LeftHand", "RightForeArm", "RightHand"]
    before = pixel_error(ends)
    moved = f.lift_limbs()
    assert set(moved) == {"LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg", "LeftArm", "LeftForeArm", "RightArm",
                          "RightForeArm"}
    after = pixel_error(ends)
    # on their rays, but for a bone of the fit's adult β that cannot reach its keypoint (then pointed at it)
    assert before.max() > 20.0 and (after < 0.01).sum() >= 7 and after.max() < 2.5, (before, after)


def test_global_stage_keypoints_follow_the_initial_pose(anny_body):
    """Without an initial pose the global stage fits the trunk's keypoints only (the limbs are
    still in the rest pose); with one, every keypoint; the later stages always use all."""
    from fitting.fit import TORSO_KEYPOINTS
    from fitting.inputs import Keypoints

    names = ("Neck1", "RightArm", "RightHand", "Hips", "LeftFoot", "nose")
    kp = Keypoints(np.full((6, 2), 30.0), np.full(6, 0.9), names)
    target = torch.zeros(64, 64, 3)
    target[20:50, 25:40, 0] = 1.0
    trunk = torch.tensor([n in TORSO_KEYPOINTS for n in names])
    pose, transl = upright()
    for init, cfg, trunk_only in ((None, FitConfig(), True), ({"pose": pose[0].numpy()}, FitConfig(), False),
                                  ({"pose": pose[0].numpy()}, FitConfig(global_keypoints="torso"), True),
                                  (None, FitConfig(global_keypoints="all"), False)):
        f = Fitter(anny_body, {}, target, CAM, cfg, keypoints=kp, init=init)
        assert torch.equal(f._kp_conf, torch.full((6,), 0.9))
        want = torch.where(trunk, 0.9, 0.0) if trunk_only else torch.full((6,), 0.9)
        assert torch.allclose(f._kp_conf_global, want)
    with pytest.raises(ValueError, match="global_keypoints"):
        FitConfig(global_keypoints="limbs")


def test_facing_term_is_the_pelvis_yaw(anny_body):
    """w_facing · sin²(yaw) in the global stage, without an initial pose only; pitch is free."""
    target = torch.zeros(64, 64, 3)
    target[20:50, 25:40, 0] = 1.0
    for yaw, pitch in ((0.5, 0.0), (0.5, 0.4), (0.0, 0.4)):
        pose, transl = upright()  # leaning by `pitch`, then turned by `yaw` about the camera's vertical
        turn = roma.rotvec_to_rotmat(torch.tensor([0.0, yaw, 0.0])) @ roma.rotvec_to_rotmat(torch.tensor([pitch, 0.0, 0.0]))
        pose[0, 0] = roma.rotmat_to_rotvec(turn @ roma.rotvec_to_rotmat(pose[0, 0]))
        for init, weight in ((None, 2.0), ({"pose": pose[0].numpy()}, 0.0)):
            f = Fitter(anny_body, {}, target, CAM, FitConfig(w_facing=2.0), init=init)
            f.params.pose.data.copy_(pose)
            out = anny_body(f.params.betas, f.params.pose, f.params.transl)
            _, terms = f.loss("global", out, f.coarse_target)
            assert terms.get("facing", 0.0) == pytest.approx(weight * math.sin(yaw) ** 2, abs=1e-5)
            _, terms = f.loss("body", out, f.coarse_target)
            assert "facing" not in terms


def test_limb_flip_kept_when_the_loss_prefers_it(anny_body):
    """A thigh raised away from the camera and the same thigh raised towards it look alike; with
    a pose energy that prefers knees in front of the hips, try_limb_flips takes the mirrored
    branch and keeps the knee's image position."""
    from fitting.inputs import Keypoints

    b = anny_body
    hip, knee = b.joint_index("LeftUpLeg"), b.joint_index("LeftLeg")

    class KneesForward:  # a pose energy: the knee's depth behind the hip, in the camera frame
        def energy(self, pose):
            with torch.no_grad():
                j = b(None, pose, None).joints[0]
            return 100.0 * torch.relu(j[knee, 2] - j[hip, 2])[None]

    cam = Camera(300.0, 300.0, 64.0, 64.0, 128, 128)
    pose, transl = upright((0.0, 0.1, 4.0))
    pose[0, hip] = torch.tensor([0.9, 0.0, 0.0])  # raised backwards: the knee behind the hip
    with torch.no_grad():
        out = b(None, pose, transl)
    target = MaskRenderer(cam, 3, 4).render_target([MeshInput(out.vertices[0], b.faces, 0)], spp=8)
    kp = Keypoints(np.zeros((1, 2)), np.zeros(1), ("Hips",))
    f = Fitter(b, {}, target, cam, FitConfig(), pose_prior=KneesForward(), keypoints=kp,
               init={"pose": pose[0].numpy(), "transl": transl[0].numpy(), "betas": np.zeros(6)})
    made = f.try_limb_flips(0)
    assert any(m.startswith("LeftUpLeg:") for m in made), made
    with torch.no_grad():
        new = b(f.params.betas, f.params.pose, f.params.transl).joints[0]
    assert new[knee, 2] < new[hip, 2] < out.joints[0, knee, 2]  # the knee came in front of the hip
    assert (cam.project(new[knee][None]) - cam.project(out.joints[0, knee][None])).norm() < 1.0
    assert f.limb_flips == made and f.timing["limb_flips"] > 0


def test_latent_pose_space(anny_body):
    """pose_space='latent': the body stage starts at decode(μ_enc(θ)) with δ = 0, δ stays 0 for
    the first latent_pose_fraction of it and then moves, the prior term is w_z‖z‖² + w_δ cost(δ),
    the result's axis-angle pose is the composed one, and a limb flip is re-split exactly."""
    from dig_models.body.lbs import pose_to_rotmat
    from dig_models.pose_prior import load_pose_prior

    prior = load_pose_prior("cmu_mb")
    pose, transl = upright((0.0, 0.1, 3.0))
    for j, rv in (("LeftForeArm", (0.0, 0.0, 0.9)), ("RightLeg", (0.7, 0.0, 0.0))):
        pose[0, anny_body.joint_index(j)] = torch.tensor(rv)
    target = body_render(anny_body, pose, transl)
    start, _ = upright((0.0, 0.1, 3.0))
    init = {"pose": start[0].numpy(), "transl": transl[0].numpy(), "betas": np.zeros(anny_body.num_betas)}
    cfg = FitConfig(iters=16, stage_fractions=(0.25, 0.75, 0.0), latent_pose_fraction=0.5, w_pose_residual=0.01,
                    pose_space="latent")
    seen = []

    def progress(stage, i, n, terms):
        lat = f._latent
        seen.append((stage, i, n, None if lat is None else float(lat.residual.detach().abs().max()), terms.get("pose_prior"),
                     f.current_pose().detach().clone()))

    f = Fitter(anny_body, {}, target, CAM, cfg, pose_prior=prior, init=init, progress=progress)
    res = f.run()
    body_iters = [s for s in seen if s[0] == "body"]
    assert [s[3] for s in seen if s[0] == "global"] == [None, None, None, None]  # angles in the global stage
    assert len(body_iters) == 12
    assert all(s[3] == 0.0 for s in body_iters[:6]) and body_iters[-1][3] > 0.0
    assert all(s[4] is not None for s in body_iters)
    assert f._latent is None  # back to angles for the result
    assert torch.allclose(pose_to_rotmat(res.body.pose), pose_to_rotmat(seen[-1][5]), atol=1e-5)
    # the first body iterate was posed with decode(μ_enc(θ)) (one Adam step of z away)
    with torch.no_grad():
        z0, _ = prior.encode(start)
        first = prior.decode_rotmat(z0)[:, 1:]
    assert (body_iters[0][5][:, 1:] - first).abs().max() < 0.2
    assert res.iou["body"] > 0.6

    # angles: no latent pose, the energy on θ
    g = Fitter(anny_body, {}, target, CAM, replace(cfg, pose_space="angles", iters=6), pose_prior=prior, init=init)
    g.run()
    assert g._latent is None and g.history[-1]["pose_prior"] > 0

    # a limb flip (here: any change try_limb_flips makes to params.pose) is split exactly into (z, δ)
    h = Fitter(anny_body, {}, target, CAM, cfg, pose_prior=prior, init=init)
    h.start_latent_pose()
    flipped = pose.clone()

    def fake_flips(it):
        h.params.pose.data.copy_(flipped)
        return ["LeftForeArm:both"]

    h.try_limb_flips = fake_flips
    assert h._limb_flips(0) == ["LeftForeArm:both"]
    assert h._latent is not None
    assert torch.allclose(h.current_pose().detach(), pose_to_rotmat(flipped), atol=1e-5)
    with pytest.raises(ValueError, match="pose_space"):
        FitConfig(pose_space="quaternions")


@pytest.fixture
def one_drjit_thread():
    """drjit's scatter-adds on one thread: the same fit twice gives the same numbers (with the
    default pool, the order of the renders' float additions varies)."""
    import drjit as dr

    n = dr.thread_count()
    dr.set_thread_count(1)
    yield
    dr.set_thread_count(n)


def test_best_pose_space_keeps_the_better_branch(anny_body, one_drjit_thread):
    """pose_space='best' runs the body stage in angles and in the latent space from the same
    start and goes on with the branch of lower data terms; the history holds that branch only.
    With an initial pose it is angles alone."""
    from dig_models.pose_prior import load_pose_prior

    prior = load_pose_prior("cmu_mb")
    pose, transl = upright((0.0, 0.1, 3.0))
    pose[0, anny_body.joint_index("LeftForeArm")] = torch.tensor([0.0, 0.0, 0.9])
    target = body_render(anny_body, pose, transl)
    start, _ = upright((0.0, 0.1, 3.0))
    init = {"transl": transl[0].numpy(), "betas": np.zeros(anny_body.num_betas)}
    cfg = FitConfig(iters=12, stage_fractions=(0.25, 0.75, 0.0), pose_space="best")
    with_pose = Fitter(anny_body, {}, target, CAM, cfg, pose_prior=prior, init={**init, "pose": start[0].numpy()})
    assert with_pose.total_iterations() == 12 and with_pose._pose_space() == "angles"
    calls = []
    f = Fitter(anny_body, {}, target, CAM, cfg, pose_prior=prior, init=init,
               progress=lambda stage, i, n, terms: calls.append(stage))
    assert f.total_iterations() == 12 + 9
    res = f.run()
    assert len(calls) == 21 and len(f.history) == 12
    assert set(res.pose_space["data_terms"]) == {"angles", "latent"}
    chosen = res.pose_space["chosen"]
    assert res.pose_space["data_terms"][chosen] == min(res.pose_space["data_terms"].values())
    # the chosen branch's last iterate is the result: its history's last prior term is its own kind
    last = f.history[-1]
    assert last["stage"] == 1 and last["iteration"] == 11
    # rerun the chosen space alone: the same start and seeds give the same final body
    g = Fitter(anny_body, {}, target, CAM, replace(cfg, pose_space=chosen), pose_prior=prior, init=init)
    alone = g.run()
    assert torch.equal(alone.body.pose, res.body.pose)
    assert alone.pose_space == {"chosen": chosen}


@pytest.mark.parametrize("winner,probe", [("angles", 3), ("latent", 3), ("latent", 6)],
                         ids=["angles", "latent", "latent-at-the-end"])
def test_pose_choice_after_garment_iterations_resumes_the_chosen_branch(
        tmp_path, anny_body, tiny_weights, one_drjit_thread, monkeypatch, winner, probe):
    """pose_space='best' with a garment: each branch runs its latent search and
    the garment iterations ``pose_choice`` names before the choice, and the chosen one resumes
    with its own Adam moments, step-size schedule, skinning cache and collider: the fit
    equals that space run alone, whichever branch wins; with the whole garment stage as the
    probe (``pose_choice='end'``) the winner has nothing left to run."""
    from fitting.fit_command import run_fit

    score = Fitter.data_score
    loser = "latent" if winner == "angles" else "angles"
    monkeypatch.setattr(Fitter, "data_score", lambda self, stage, it: score(self, stage, it) + (
        10.0 if (self._latent is not None) == (loser == "latent") else 0.0))
    inputs = tiny_upper_inputs(tmp_path, anny_body)
    cfg = FitConfig(iters=14, resolution=64, mc_resolution=33, reextract_every=3,
                    pose_choice=f"garments:{probe}")
    res = run_fit(inputs, str(tmp_path / "best"), cfg, weights=str(tiny_weights), show_progress=False)
    ps = res.pose_space
    assert ps["chosen"] == winner and ps["choice_garment_iterations"] == probe and ps["data_terms"][loser] > 10.0
    assert [h["iteration"] for h in res.history] == list(range(14))  # the chosen branch's iterations only
    assert len([h for h in res.history if h["stage"] == 2]) == 6
    alone = run_fit(inputs, str(tmp_path / "alone"), replace(cfg, pose_space=winner),
                    weights=str(tiny_weights), show_progress=False)
    assert alone.pose_space == {"chosen": winner}
    assert [h["total"] for h in res.history] == [h["total"] for h in alone.history]
    assert torch.equal(res.garments["upper"].z, alone.garments["upper"].z)
    assert torch.equal(res.body.pose, alone.body.pose) and torch.equal(res.body.betas, alone.body.betas)


def test_deterministic_fit_repeats_bit_for_bit(tmp_path, anny_body, tiny_weights):
    """FitConfig.deterministic: drjit's pool runs on one thread during the fit (and gets its
    thread count back after), so the same inputs and seed give the same numbers, even with a
    multi-threaded pool around the fit."""
    import drjit as dr

    from fitting.fit_command import fit_config, run_fit

    assert fit_config(deterministic=True).deterministic and not fit_config().deterministic
    inputs = tiny_upper_inputs(tmp_path, anny_body)
    cfg = FitConfig(iters=12, resolution=64, mc_resolution=33, reextract_every=3, deterministic=True)
    before = dr.thread_count()
    dr.set_thread_count(max(2, before))
    try:
        runs = []
        for k in range(2):
            res = run_fit(inputs, str(tmp_path / f"run{k}"), cfg, weights=str(tiny_weights), show_progress=False)
            assert dr.thread_count() == max(2, before)  # given back
            runs.append(res)
    finally:
        dr.set_thread_count(before)
    a, b = runs
    assert [h["total"] for h in a.history] == [h["total"] for h in b.history]
    assert torch.equal(a.garments["upper"].z, b.garments["upper"].z)
    assert torch.equal(a.body.pose, b.body.pose) and torch.equal(a.body.transl, b.body.transl)
    assert json.loads((tmp_path / "run0" / "report.json").read_text())["config"]["deterministic"] is True


def test_deterministic_fit_runs_on_one_drjit_thread(anny_body):
    """While a deterministic fit runs, drjit has one thread (a fit without the flag keeps the pool's)."""
    import drjit as dr

    seen = []
    pose, transl = upright()
    target = body_render(anny_body, pose, transl)
    before = dr.thread_count()
    dr.set_thread_count(max(2, before))
    try:
        for det in (True, False):
            cfg = FitConfig(iters=2, stage_fractions=(1.0, 0.0, 0.0), deterministic=det)
            Fitter(anny_body, {}, target, CAM, cfg, init={"transl": transl[0].numpy()},
                   progress=lambda *a: seen.append((det, dr.thread_count()))).run()
    finally:
        dr.set_thread_count(before)
    assert {n for d, n in seen if d} == {1}
    assert {n for d, n in seen if not d} == {max(2, before)}


def test_latent_candidates_per_family_are_the_family_clusters():
    """With per_family k, each family of at least 2k garments adds its k-means centres after the
    family means; the names follow the codes."""
    from dig_models.garment_model import GarmentModel
    from fitting.fit import candidate_latents, candidate_names

    lat = torch.zeros(8, 3)
    lat[:6, 0] = torch.tensor([1.0, 1.1, 0.9, -1.0, -1.1, -0.9])  # family "a": two clusters
    lat[6:, 1] = torch.tensor([0.5, 0.7])                        # family "b": too few for k = 2
    ids = [f"g{i}_a" for i in range(6)] + ["g6_b", "g7_b"]
    gm = GarmentModel("upper", _SphereSDF(GarmentSDFConfig(width=8)), lat, None, {"sdf": {"garment_ids": ids}})
    assert len(candidate_latents(gm)) == 3
    cands = candidate_latents(gm, per_family=2)
    assert candidate_names(gm, per_family=2) == ["mean", "a", "b", "a.0", "a.1"]
    assert sorted(round(float(c[0]), 4) for c in cands[3:]) == [-1.0, 1.0]


def test_part_term_raises_an_arm_the_silhouette_alone_leaves_down(anny_body):
    """A raised left arm, the trunk placed and the arm starting in the rest pose: its hand's
    part region pulls the hand up to it in the body stage; with w_parts 0 the same iterations
    leave it more than twice as far (the silhouette's gradient reaches the arm only along its edges). The
    part term enters in the body stage only (by default)."""
    from fitting.labels import to_dig_labels
    from fitting.part_keypoints import part_regions
    from fitting.synthetic import render_label_map

    cam = Camera(300.0, 300.0, 64.0, 64.0, 128, 128)
    pose, transl = upright((0.0, 0.1, 4.0))
    arm, hand = anny_body.joint_index("LeftArm"), anny_body.joint_index("LeftHand")
    raised = pose.clone()
    raised[0, arm] = torch.tensor([0.0, 0.0, 1.2])  # up and out to the side, in the image plane
    with torch.no_grad():
        out = anny_body(None, raised, transl)
    ids = render_label_map(MaskRenderer(cam, 20, 4), anny_body, out.vertices[0], {}, spp=8)
    dig = to_dig_labels(ids, "cihp")
    regions = part_regions(ids, dig, "cihp")
    assert "left_arm" in regions
    target = torch.from_numpy(np.stack([(dig == c).astype(np.float32) for c in (1, 2, 3)], -1))
    want = cam.project(out.joints[0, hand][None])[0]

    def hand_error(w_parts):
        f = Fitter(anny_body, {}, target, cam, FitConfig(w_parts=w_parts, spp=2, limb_flip_at=0.0),
                   init={"transl": transl[0].numpy()}, part_regions=regions)
        f.params.pose.data[0, 0] = pose[0, 0]
        for t in f.params.tensors().values():
            t.requires_grad_(True)
        if w_parts > 0:
            o = anny_body(f.params.betas, f.params.pose, f.params.transl)
            assert "parts" in f.loss("body", o, f.coarse_target)[1]
            assert "parts" not in f.loss("global", o, f.coarse_target)[1]
            assert "parts" not in f.loss("garments", o, f.target)[1]
        f._run_stage("body", 20, 0, [0, 20, 0])
        with torch.no_grad():
            j = anny_body(f.params.betas, f.params.pose, f.params.transl).joints[0, hand]
        return float((cam.project(j[None])[0] - want).norm())

    with_parts, without = hand_error(1.0), hand_error(0.0)
    assert with_parts < 6.0 and without > 2 * with_parts, (with_parts, without)


def test_outside_term_brings_the_body_onto_the_person(anny_body):
    """The person with the left arm down, the fit starting with it held out to the side: 20 body
    iterations with the outside term leave under 5 % of the body's vertices projecting more
    than 2 px off the person, under half the share without it (the soft IoU is flat where a
    limb lies wholly off the silhouette). The term acts in the global and body stages only
    (by default)."""
    from fitting.labels import to_dig_labels
    from fitting.synthetic import render_label_map

    cam = Camera(300.0, 300.0, 64.0, 64.0, 128, 128)
    pose, transl = upright((0.0, 0.1, 4.0))
    arm = anny_body.joint_index("LeftArm")
    down = pose.clone()
    down[0, arm] = torch.tensor([0.0, 0.0, -0.9])
    with torch.no_grad():
        out = anny_body(None, down, transl)
    ids = render_label_map(MaskRenderer(cam, 20, 4), anny_body, out.vertices[0], {}, spp=8)
    dig = to_dig_labels(ids, "cihp")
    target = torch.from_numpy(np.stack([(dig == c).astype(np.float32) for c in (1, 2, 3)], -1))

    def off_share(w_outside):
        f = Fitter(anny_body, {}, target, cam, FitConfig(w_outside=w_outside, spp=2, limb_flip_at=0.0, w_parts=0.0),
                   init={"transl": transl[0].numpy()})
        f.params.pose.data[0, 0] = pose[0, 0]
        f.params.pose.data[0, arm] = torch.tensor([0.0, 0.0, 1.0])  # held out, above the horizontal
        for t in f.params.tensors().values():
            t.requires_grad_(True)
        if w_outside > 0:
            o = anny_body(f.params.betas, f.params.pose, f.params.transl)
            assert "outside" in f.loss("body", o, f.coarse_target)[1]
            assert "outside" in f.loss("global", o, f.coarse_target)[1]
            assert "outside" not in f.loss("garments", o, f.target)[1]
        f._run_stage("body", 20, 0, [0, 20, 0])
        with torch.no_grad():
            v = anny_body(f.params.betas, f.params.pose, f.params.transl).vertices[0]
            uv = cam.project(f._to_camera(v))
            d = torch.nn.functional.grid_sample(f.outside_distance()[None, None],
                                                (uv / 128.0 * 2.0 - 1.0)[None, None], align_corners=False,
                                                padding_mode="border").flatten()
        return float((d > 2.0 / math.hypot(128, 128)).float().mean())

    # a crop (beyond_known): the body moved sideways out of the window costs more the farther
    # it goes; the whole photo: past its border nothing is known, so no more than at it; and
    # past the crop's bottom (legs behind a table) nothing either
    def outside_at(dx, dy, beyond_known):
        f = Fitter(anny_body, {}, target, cam, FitConfig(), init={"transl": transl[0].numpy()},
                   beyond_known=beyond_known)
        f.params.pose.data[0, 0] = pose[0, 0]
        f.params.transl.data[0, 0] += dx
        f.params.transl.data[0, 1] += dy
        o = anny_body(f.params.betas, f.params.pose, f.params.transl)
        return f.loss("body", o, f.coarse_target)[1]["outside"]

    crop = [outside_at(s, 0.0, True) for s in (1.0, 2.0)]
    photo = [outside_at(s, 0.0, False) for s in (1.0, 2.0)]
    assert crop[1] > crop[0] > photo[0] and crop[1] - crop[0] > 2.0 * abs(photo[1] - photo[0])
    down = [outside_at(0.0, s, True) for s in (0.6, 1.2)]
    assert down == pytest.approx([outside_at(0.0, s, False) for s in (0.6, 1.2)], rel=1e-4)

    with_term, without = off_share(5.0), off_share(0.0)
    assert with_term < 0.05 and with_term < 0.5 * without, (with_term, without)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="w_outside must be a finite number >= 0"):
            FitConfig(w_outside=bad)
