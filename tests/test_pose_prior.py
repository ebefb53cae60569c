"""dig_models/pose_prior.py (+ its trainer) and dig_models/shape_prior.py.

The held-out figures use the shipped weights and CMU subjects the prior never saw
(subject number a multiple of 7, :func:`data.poses.is_held_out`).
"""
from __future__ import annotations

import math

import pytest
import torch

from data.poses import COMPARED_JOINTS, default_poses_dir, joints_from_pose

CORPUS = default_poses_dir()
needs_corpus = pytest.mark.skipif(not CORPUS.is_dir(), reason=f"CMU pose corpus not at {CORPUS}")
# Stated bounds (measured values for the shipped weights are in their MODEL_CARD.md)
MAX_HELDOUT_RECON_DEG = 15.0  # mean geodesic error of decode(encode(θ)) over held-out body joints
MIN_FRACTION_LOWER = 0.95  # held-out vs random joint-angle poses (angles up to 90°)


@pytest.fixture(scope="module")
def body():
    from dig_models.body import load_body_model

    return load_body_model("anny")


@pytest.fixture(scope="module")
def prior():
    from dig_models.pose_prior import load_pose_prior

    return load_pose_prior("cmu_mb")


@pytest.fixture(scope="module")
def heldout(body):
    from data.poses import load_bvh_corpus, split_corpus

    _, held = split_corpus(load_bvh_corpus(CORPUS, body))
    x = held.poses.clone()
    x[:, 0] = 0.0
    return x


def test_shipped_prior_loads_by_name(prior, body):
    assert tuple(prior.config.joint_names) == tuple(body.joint_names)
    assert prior.config.latent_dim == 32
    assert not prior.training and not any(p.requires_grad for p in prior.parameters())
    z = torch.zeros(2, 32)
    pose = prior.decode(z)
    assert pose.shape == (2, 31, 3) and torch.all(pose[:, 0] == 0)
    mu, std = prior.encode(pose)
    assert mu.shape == (2, 32) and torch.all(std > 0)


def test_load_errors(tmp_path):
    from dig_models.pose_prior import load_pose_prior

    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        load_pose_prior("nope")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="bad.safetensors"):
        load_pose_prior(path=bad)


def test_energy_is_differentiable(prior):
    """Autograd of the energy w.r.t. the pose against central finite differences (float64)."""
    p64 = prior.double()
    try:
        torch.manual_seed(0)
        pose = (torch.randn(2, 31, 3, dtype=torch.float64) * 0.3).requires_grad_()
        assert torch.autograd.gradcheck(lambda x: p64.energy(x), (pose,), eps=1e-6, atol=1e-4, rtol=1e-3,
                                        fast_mode=True)
        z = torch.randn(1, 32, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda v: p64.decode(v), (z,), eps=1e-6, atol=1e-5, rtol=1e-3,
                                        fast_mode=True)
    finally:
        prior.float()


def test_compose_split_round_trip_and_gradients(prior):
    """compose(split(θ)) = θ; the residual energy there equals the energy; compose and the
    residual cost are differentiable at δ = 0 (where the fit starts) by finite differences."""
    from dig_models.body.lbs import pose_to_rotmat

    p64 = prior.double()
    try:
        torch.manual_seed(0)
        pose = torch.randn(3, 31, 3, dtype=torch.float64) * 0.4
        z, delta = p64.split(pose)
        assert delta.shape == (3, 30, 3)
        rot = p64.compose(z, delta)
        assert torch.allclose(rot[:, 1:], pose_to_rotmat(pose)[:, 1:], atol=1e-10)
        assert torch.allclose(rot[:, 0], torch.eye(3, dtype=torch.float64).expand(3, 3, 3))
        assert torch.allclose(p64.residual_energy(z, delta), p64.energy(pose), rtol=1e-9)
        # with δ = 0 the pose is the decoded one and only ‖z‖² is left
        zero = torch.zeros_like(delta)
        assert torch.allclose(p64.compose(z, zero), p64.decode_rotmat(z), atol=1e-12)
        assert torch.allclose(p64.residual_energy(z, zero), (z * z).sum(-1))
        z1 = z[:1].clone().requires_grad_()
        d1 = zero[:1].clone().requires_grad_()
        assert torch.autograd.gradcheck(lambda a, b: p64.compose(a, b), (z1, d1), eps=1e-6, atol=1e-5, rtol=1e-3,
                                        fast_mode=True)
        assert torch.autograd.gradcheck(lambda b: p64.residual_cost(b), (d1,), eps=1e-6, atol=1e-5, rtol=1e-3)
    finally:
        prior.float()


@needs_corpus
def test_heldout_energy_lower_than_random(prior, heldout):
    from dig_models.pose_prior import random_joint_angle_poses

    gen = torch.Generator().manual_seed(0)
    rnd = random_joint_angle_poses(500, 31, math.pi / 2, gen)
    with torch.no_grad():
        e_held, e_rnd = prior.energy(heldout), prior.energy(rnd)
    frac = (e_held[:, None] < e_rnd[None, :]).float().mean().item()
    print(f"held-out energy lower than random (90°) in {100 * frac:.1f} % of {e_held.numel()}×{e_rnd.numel()} pairs")
    assert frac >= MIN_FRACTION_LOWER


@needs_corpus
def test_heldout_reconstruction_degrees(prior, heldout):
    from dig_models.pose_prior import geodesic_degrees

    with torch.no_grad():
        err = geodesic_degrees(prior.reconstruct(heldout), heldout)[:, 1:]
        # a pose far from the data reconstructs much worse: the decoder only makes plausible poses
        from dig_models.pose_prior import random_joint_angle_poses

        rnd = random_joint_angle_poses(200, 31, math.pi / 2, torch.Generator().manual_seed(1))
        err_rnd = geodesic_degrees(prior.reconstruct(rnd), rnd)[:, 1:]
    print(f"held-out decode(encode(θ)) error: mean {err.mean():.2f}°, random poses {err_rnd.mean():.2f}°")
    assert err.mean() < MAX_HELDOUT_RECON_DEG
    assert err_rnd.mean() > 2 * err.mean()


def keypoint_fit(prior, kin, gt_pose: torch.Tensor, mode: str, steps: int = 300, lr: float = 0.05,
                 weight: float | None = None, residual_weight: float = 3.0) -> tuple[float, float]:
    """Fit body joint rotations to 2D keypoints of a synthetic render (projected joints).

    The body (root orientation and translation known) stands 3 m in front of a
    256×256, 40° camera, facing it. ``mode``: ``'none'`` optimises θ alone, ``'energy'``
    adds ``weight · prior.energy(θ)``, ``'latent'`` optimises z with θ = decode(z),
    ``'residual'`` optimises θ = decode(z) ∘ δ (:meth:`PosePrior.compose`) from z = 0, δ = 0 as the
    fit's ``pose_space='latent'`` does: the first half of the steps z alone (as ``'latent'``), then
    z and δ with ``weight · prior.residual_energy(z, δ, residual_weight)``.

    Returns:
        (mean 3D error of the compared joints in mm, mean 2D residual in px).
    """
    from fitting.camera import Camera

    if weight is None:
        weight = 0.3 if mode == "residual" else 10.0
    cj, cr, parents, names = kin
    k = [names.index(n) for n in COMPARED_JOINTS]
    cam = Camera.default(256, 256, 40.0)
    to_cam = torch.diag(torch.tensor([1.0, -1.0, -1.0]))  # y-up, +z-facing world → OpenCV, facing the camera

    def project(j):
        return cam.project(j @ to_cam.T + torch.tensor([0.0, 0.0, 3.0]))

    gt_joints = joints_from_pose(gt_pose, cj, cr, parents)
    target = project(gt_joints)[:, k]
    b = len(gt_pose)
    latent = mode in ("latent", "residual")
    var = torch.zeros(b, prior.config.latent_dim if latent else 31 * 3, requires_grad=True)
    delta = torch.zeros(b, 30, 3, requires_grad=True)
    opt = torch.optim.Adam([var] + ([delta] if mode == "residual" else []), lr=lr)

    def current():
        if mode == "latent":
            return prior.decode(var)
        if mode == "residual":
            return prior.compose(var, delta)
        return torch.cat([torch.zeros(b, 1, 3), var.reshape(b, 31, 3)[:, 1:]], 1)

    for i in range(steps):
        pose = current()
        loss = ((project(joints_from_pose(pose, cj, cr, parents))[:, k] - target) ** 2).sum(-1).mean()
        if mode == "energy":
            loss = loss + weight * prior.energy(pose).mean()
        elif mode == "latent" or (mode == "residual" and i < steps // 2):
            loss = loss + 1e-3 * (var**2).sum(-1).mean()
        elif mode == "residual":
            loss = loss + weight * prior.residual_energy(var, delta, residual_weight).mean()
        opt.zero_grad()
        loss.backward()
        if mode == "residual" and i < steps // 2:
            delta.grad = None  # δ stays 0
        opt.step()
    with torch.no_grad():
        j = joints_from_pose(current(), cj, cr, parents)
        err3d = (j[:, k] - gt_joints[:, k]).norm(dim=-1).mean().item() * 1000
        err2d = (project(j)[:, k] - target).norm(dim=-1).mean().item()
    return err3d, err2d


@needs_corpus
def test_keypoint_fit_closer_with_prior(prior, body, heldout):
    from data.poses import canonical_frames

    torch.manual_seed(0)
    _, cj = canonical_frames(body)
    kin = (cj.float(), body.canonical_rotations, body.parents, body.joint_names)
    gt = heldout[::10]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: extra threads only contend on the shared CPU (10x slower)
    try:
        none3d, none2d = keypoint_fit(prior, kin, gt, "none")
        prior3d, prior2d = keypoint_fit(prior, kin, gt, "energy")
        lat3d, lat2d = keypoint_fit(prior, kin, gt, "latent")
        res3d, res2d = keypoint_fit(prior, kin, gt, "residual")
    finally:
        torch.set_num_threads(threads)
    print(f"keypoint fit on {len(gt)} held-out poses, 3D joint error: no prior {none3d:.0f} mm "
          f"({none2d:.1f} px), energy prior {prior3d:.0f} mm ({prior2d:.1f} px), latent {lat3d:.0f} mm ({lat2d:.1f} px), "
          f"latent then residual {res3d:.0f} mm ({res2d:.1f} px)")
    assert none2d < 2.0  # the 2D fit itself converged: the difference is the depth ambiguity
    assert prior3d < 0.9 * none3d
    assert lat3d < none3d
    # the fit's pose_space='latent' schedule: closer than the energy on θ, and the residual lets
    # the 2D fit converge further than the decoder alone
    assert res3d < 0.8 * prior3d and res2d < lat2d


def test_training_runs_and_resumes(tmp_path):
    """A few epochs on random data: losses fall, and a resumed run equals an uninterrupted one."""
    from dig_models.pose_prior import PosePrior, PosePriorConfig
    from dig_models.pose_prior_train import PosePriorTrainConfig, train_pose_prior, vae_losses
    from dig_models.body.lbs import pose_to_rotmat

    torch.manual_seed(0)
    names = tuple(f"j{i}" for i in range(5))
    parents = [-1, 0, 1, 0, 3]
    kin = (torch.randn(5, 3) * 0.3, torch.eye(3).expand(5, 3, 3), parents)
    poses = torch.randn(64, 5, 3) * 0.3
    poses[:, 0] = 0

    def fresh():
        torch.manual_seed(1)
        p = PosePrior(PosePriorConfig(names, hidden=32))
        p.set_input_statistics(poses)
        return p

    cfg = PosePriorTrainConfig(epochs=6, batch_size=16, checkpoint_every=3)
    a = fresh()
    with torch.no_grad():
        before = float(vae_losses(a.eval(), pose_to_rotmat(poses), kin, cfg, None)["total"])
    train_pose_prior(poses, a, kin, cfg, tmp_path / "a.ckpt", progress=False)
    with torch.no_grad():
        after = float(vae_losses(a.eval(), pose_to_rotmat(poses), kin, cfg, None)["total"])
    assert after < before
    # interrupted after 3 epochs (a checkpoint exists), then resumed to 6
    b = fresh()
    from dataclasses import replace

    train_pose_prior(poses, b, kin, replace(cfg, epochs=6), tmp_path / "b.ckpt", progress=False,
                     stop_after=3)
    b2 = fresh()
    train_pose_prior(poses, b2, kin, cfg, tmp_path / "b.ckpt", resume=True, progress=False)
    for (k, va), vb in zip(a.state_dict().items(), b2.state_dict().values()):
        torch.testing.assert_close(va, vb, msg=k)


def test_limb_groups_of_the_anny_rig(body):
    """Five limbs (legs, arms, neck and head), disjoint, each a whole subtree; root and spine in none."""
    from dig_models.pose_prior_train import limb_groups

    names = body.joint_names
    groups = limb_groups(names, body.parents)
    assert [names[g[0]] for g in groups] == ["LHipJoint", "RHipJoint", "LeftShoulder", "RightShoulder", "Neck"]
    flat = [j for g in groups for j in g]
    assert len(flat) == len(set(flat))
    for g in groups:  # closed under children
        assert all(j in g for j, p in enumerate(body.parents) if p in g)
    outside = {names[j] for j in range(len(names))} - {names[j] for j in flat}
    assert outside == {"Hips", "LowerBack", "Spine", "Spine1"}
    assert names.index("LeftHandFinger1") in groups[2] and names.index("Head") in groups[4]


def test_mix_limbs_takes_whole_limbs_from_the_batch(body):
    from dig_models.body.lbs import pose_to_rotmat
    from dig_models.pose_prior_train import limb_groups, mix_limbs

    groups = limb_groups(body.joint_names, body.parents)
    rot = pose_to_rotmat(torch.randn(16, body.num_joints, 3, generator=torch.Generator().manual_seed(0)))
    gen = torch.Generator().manual_seed(1)
    assert torch.equal(mix_limbs(rot, groups, 0.0, gen), rot)
    out = mix_limbs(rot, groups, 1.0, gen)
    in_groups = [j for g in groups for j in g]
    rest = [j for j in range(body.num_joints) if j not in in_groups]
    assert torch.equal(out[:, rest], rot[:, rest])
    changed = 0
    for g in groups:
        for i in range(len(rot)):  # each limb is one pose's limb, whole
            donors = [k for k in range(len(rot)) if torch.equal(out[i, g], rot[k, g])]
            assert len(donors) == 1
            changed += donors[0] != i
    assert changed > 0.8 * len(groups) * len(rot)  # donors are random: few are the pose itself


def test_save_load_round_trip(tmp_path):
    from dig_models.pose_prior import PosePrior, PosePriorConfig, load_pose_prior, pose_prior_info, save_pose_prior

    torch.manual_seed(0)
    p = PosePrior(PosePriorConfig(tuple(f"j{i}" for i in range(4)), latent_dim=8, hidden=16)).eval()
    save_pose_prior(p, tmp_path / "x.safetensors", {"note": "hi"})
    q = load_pose_prior(path=tmp_path / "x.safetensors")
    pose = torch.randn(3, 4, 3) * 0.3
    torch.testing.assert_close(q.energy(pose), p.energy(pose))
    assert pose_prior_info(path=tmp_path / "x.safetensors") == {"note": "hi"}
    assert not (tmp_path / "x.safetensors.tmp").exists()


def test_cli_rejects_bad_inputs(tmp_path, capsys):
    from fitting.cli import main

    assert main(["train", "pose-prior", "--poses", str(tmp_path / "none"), "--out", str(tmp_path / "o.safetensors")]) == 2
    assert "pose directory not found" in capsys.readouterr().err
    assert main(["train", "pose-prior", "--poses", str(tmp_path), "--epochs", "0"]) == 2
    assert "--epochs must be >= 1" in capsys.readouterr().err
    for bad in ("1.5", "nan"):
        assert main(["train", "pose-prior", "--poses", str(tmp_path), "--limb-mix", bad]) == 2
        assert "--limb-mix must be a probability" in capsys.readouterr().err
    assert not (tmp_path / "o.safetensors").exists()


# ---------------------------------------------------------------------- shape prior
def test_shape_prior_prefers_plausible_shapes():
    from dig_models.shape_prior import ShapePrior

    sp = ShapePrior()

    def logit(p):
        p = torch.tensor(p, dtype=torch.float64)
        return torch.log(p / (1 - p))

    mid = logit([[0.5, 0.8, 0.5, 0.5, 0.4, 0.5]])  # adult of typical height (Anny's calibration)
    tall = logit([[0.5, 0.8, 0.5, 0.5, 0.9, 0.5]])
    extreme = logit([[0.5, 0.8, 0.99, 0.01, 0.4, 0.5]])
    e = sp.energy(torch.cat([mid, tall, extreme]))
    assert e[0] < e[1] and e[0] < e[2]
    assert sp.terms(mid)["box"].item() == 0.0 and sp.terms(extreme)["box"].item() > 0.0
    # a girl's typical height has lower height energy than a boy's at the girls' mode
    g = logit([[0.999, 0.8, 0.5, 0.5, 0.33, 0.5]])
    b = logit([[0.001, 0.8, 0.5, 0.5, 0.33, 0.5]])
    assert sp.terms(g)["height"] < sp.terms(b)["height"]


def test_shape_prior_gradcheck_and_errors():
    from dig_models.shape_prior import ShapePrior, ShapePriorConfig

    sp = ShapePrior()
    torch.manual_seed(0)
    betas = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(sp.energy, (betas,))
    with pytest.raises(ValueError, match=r"betas must be \(B, 6\)"):
        sp.energy(torch.zeros(2, 10))
    with pytest.raises(ValueError, match="0 < low < high < 1"):
        ShapePrior(ShapePriorConfig(low=0.9, high=0.1))


SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]


def _synthetic_smpl(path):
    """A small random model in SMPL's file layout (24 joints), for the SMPL code path."""
    import numpy as np

    rng = np.random.default_rng(0)
    v = 96
    kintree = np.array([[2**32 - 1] + SMPL_PARENTS[1:], list(range(24))], dtype=np.int64)
    weights = rng.random((v, 24))
    np.savez(path, v_template=rng.normal(scale=0.3, size=(v, 3)), shapedirs=rng.normal(scale=0.01, size=(v, 3, 10)),
             posedirs=rng.normal(scale=0.001, size=(v, 3, 207)), J_regressor=np.repeat(np.eye(24), 4, axis=1) / 4,
             weights=weights / weights.sum(1, keepdims=True), kintree_table=kintree,
             f=rng.integers(0, v, size=(50, 3)))


def test_cli_trains_smpl_prior_from_amass_layout(tmp_path):
    """`dig train pose-prior --body smpl:PATH` on AMASS-layout npz files, end to end."""
    import numpy as np

    from dig_models.pose_prior import load_pose_prior, pose_prior_info
    from fitting.cli import main

    smpl = tmp_path / "SMPL_NEUTRAL.npz"
    _synthetic_smpl(smpl)
    rng = np.random.default_rng(1)
    for subject in ("s01", "s14"):  # s14 is held out (multiple of 7)
        d = tmp_path / "amass" / subject
        d.mkdir(parents=True)
        np.savez(d / "walk_poses.npz", poses=rng.normal(scale=0.3, size=(12, 156)), trans=np.zeros((12, 3)),
                 betas=np.zeros(16), mocap_framerate=60.0)
    out = tmp_path / "smpl_prior.safetensors"
    rc = main(["train", "pose-prior", "--poses", str(tmp_path / "amass"), "--body", f"smpl:{smpl}",
               "--out", str(out), "--epochs", "2", "--hidden", "32"])
    assert rc == 0 and out.is_file() and not out.with_name(out.name + ".ckpt").exists()
    prior = load_pose_prior(path=out)
    assert prior.config.num_joints == 24 and prior.config.body == f"smpl:{smpl}"
    info = pose_prior_info(path=out)
    assert info["num_poses"] == 24 and info["num_train_with_mirror"] == 24 and info["heldout_subjects"] == ["s14"]
    assert np.isfinite(info["recon_deg_mean"])
    assert info["command"] == (f"dig train pose-prior --poses {tmp_path / 'amass'} --body smpl:{smpl} "
                               f"--out {out} --epochs 2 --hidden 32")
    # the same command again gives the same weights (initial weights included: seeded, limbs mixed)
    again = tmp_path / "again.safetensors"
    assert main(["train", "pose-prior", "--poses", str(tmp_path / "amass"), "--body", f"smpl:{smpl}",
                 "--out", str(again), "--epochs", "2", "--hidden", "32"]) == 0
    for (k, va), vb in zip(prior.state_dict().items(), load_pose_prior(path=again).state_dict().values()):
        torch.testing.assert_close(va, vb, rtol=0, atol=0, msg=k)
