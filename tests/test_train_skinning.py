"""Skinning losses (KL, L_interp, L_order) with known answers, and `dig train weights` /
`dig train displacement` end to end on a tiny synthetic dataset."""
import numpy as np
import pytest
import torch

from test_train_sdf import build_tiny_dataset


# ---------------------------------------------------------------------- losses
def test_order_loss_zero_when_ordered_positive_when_swapped():
    from dig_models.losses import order_loss

    outer = torch.tensor([0.030, 0.020, 0.050])
    inner = torch.tensor([0.010, 0.015, 0.049])
    assert float(order_loss(outer, inner)) == 0.0
    swapped = order_loss(inner, outer)
    assert torch.isclose(swapped, torch.tensor((0.020 + 0.005 + 0.001) / 3))
    # its gradient pulls the inner point back in and pushes the outer one out
    o, i = inner.clone().requires_grad_(True), outer.clone().requires_grad_(True)
    order_loss(o, i).backward()
    assert (o.grad < 0).all() and (i.grad > 0).all()


def test_order_pairs_share_closest_vertex_and_are_ordered():
    from dig_models.losses import order_pairs

    psi = np.array([0, 0, 1, 1, 1, 2, 3, 3])
    sdf = np.array([0.01, 0.03, 0.02, 0.00, 0.05, 0.04, 0.02, 0.021])
    pairs = order_pairs(psi, sdf, max_pairs_per_vertex=10, min_gap=0.005)
    got = {tuple(p) for p in pairs.tolist()}
    # vertex 0: (1 outer, 0 inner); vertex 1: (2,3), (4,2), (4,3); vertex 3: gap 1 mm < min_gap
    assert got == {(1, 0), (2, 3), (4, 2), (4, 3)}
    assert all(psi[a] == psi[b] and sdf[a] > sdf[b] for a, b in pairs)
    assert len(order_pairs(psi, sdf, max_pairs_per_vertex=1, min_gap=0.005)) == 2


def test_interp_loss_on_the_anny_body(anny_body):
    """Points 1 cm inside the body cost ε + 1 cm each; 2 cm outside (beyond ε) cost nothing."""
    from dig_models.geometry.mesh_queries import MeshQuery, vertex_normals
    from dig_models.losses import interp_loss

    with torch.no_grad():
        v = anny_body().canonical_vertices[0].numpy()
    q = MeshQuery(v, anny_body.faces.numpy())
    idx = np.arange(0, len(v), 97)
    n = vertex_normals(v, anny_body.faces.numpy())[idx]
    # keep vertices where the offsets stay clear of other body parts (not between the legs, fingers)
    ok = (np.abs(q.signed_distance(v[idx] - 0.01 * n) + 0.01) < 1e-3) & \
         (np.abs(q.signed_distance(v[idx] + 0.02 * n) - 0.02) < 1e-3)
    assert ok.sum() > 50
    idx, n = idx[ok], n[ok]
    eps = 0.003
    inside = torch.tensor(v[idx] - 0.01 * n, requires_grad=True)
    outside = torch.tensor(v[idx] + 0.02 * n)
    li = interp_loss(q.signed_distance_torch(inside), eps)
    assert abs(float(li) - (eps + 0.01)) < 1e-3
    assert float(interp_loss(q.signed_distance_torch(outside), eps)) == 0.0
    li.backward()  # descent moves the points out along the normal
    assert (-(inside.grad * torch.from_numpy(n)).sum(-1) > 0).float().mean() > 0.9


def test_skinning_kl_known_values():
    from dig_models.losses import skinning_kl

    idx = torch.tensor([[0, 1], [2, 3]])
    w = torch.tensor([[0.25, 0.75], [1.0, 0.0]])
    logits = torch.full((2, 5), -1e4)
    logits[0, 0], logits[0, 1] = np.log(0.25), np.log(0.75)
    logits[1, 2] = 0.0
    assert abs(float(skinning_kl(logits, idx, w))) < 1e-5
    uniform = torch.zeros(2, 5)  # KL(w̄ ‖ uniform) = log 5 − H(w̄)
    h = -(0.25 * np.log(0.25) + 0.75 * np.log(0.75))
    assert abs(float(skinning_kl(uniform, idx, w)) - (np.log(5) - 0.5 * h)) < 1e-5


# ---------------------------------------------------------------------- trainers
@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory, anny_body):
    return build_tiny_dataset(tmp_path_factory.mktemp("tiny_skin"), anny_body, [("train", "upper", 0.02)])


def _train_error(data, weights_file, body) -> float:
    """Mean vertex error (mm) of M_G on the train frames of the dataset's one sequence."""
    from data.formats import load_sequence
    from dig_models.garment_model import load_skinning

    sk, _ = load_skinning(weights_file)
    seq = load_sequence(next(p for p in data.iterdir() if (p / "DONE").is_file()))
    fr = {k: torch.from_numpy(np.asarray(v[:-1], np.float32)) for k, v in seq.frames.items() if k != "frame_index"}
    with torch.no_grad():
        inp = sk.prepare(body, torch.from_numpy(seq.template_vertices.astype(np.float32)))
        posed = sk(body, inp, fr["betas"], fr["pose"], body_out=body(fr["betas"], fr["pose"], fr["transl"]))
    return float(1000 * (posed - fr["garment_vertices"]).norm(dim=-1).mean())


def test_weights_then_displacement_learn_resume_and_load(tiny_data, tmp_path, anny_body, monkeypatch):
    from dig_models.garment_model import load_garment_model, save_sdf
    from dig_models.sdf import GarmentSDF, GarmentSDFConfig
    from dig_models.train_skinning import DisplacementTrainConfig, WeightsTrainConfig, train_displacement, train_weights

    body = anny_body
    wcfg = WeightsTrainConfig("upper", weight_width=32, weight_depth=2, steps=60, batch_points=256, lr=3e-3,
                              checkpoint_seconds=1e9)
    weights_file = tmp_path / "weights" / "upper_skinning.safetensors"
    sw = train_weights(wcfg, tiny_data, tmp_path / "weights", weights_file, body, progress=False)
    hist = torch.load(tmp_path / "weights" / "checkpoint.pt", weights_only=False)["history"]
    assert sw["points"] > 1000 and hist[-1]["loss"] < 0.8 * hist[0]["loss"], hist

    dcfg = DisplacementTrainConfig("upper", pose_width=32, pose_depth=2, steps=40, frames_per_step=2,
                                   surface_points=256, off_points=128, interp_points=128, order_pairs=128, lr=3e-3,
                                   checkpoint_seconds=1e9)
    out = tmp_path / "w" / "upper_skinning.safetensors"
    sd = train_displacement(dcfg, tiny_data, tmp_path / "d", out, weights_file, body, progress=False)
    assert sd["train_frames"] == 9  # 10 frames, the last (TEST EASY) held out
    hist = torch.load(tmp_path / "d" / "checkpoint.pt", weights_only=False)["history"]
    assert all(np.isfinite(h["loss"]) and h["order"] >= 0 and h["interp"] >= 0 for h in hist)
    # on all train frames, Δx_θ lowers the error of the frozen-w draping it started from
    err_before, err_after = _train_error(tiny_data, weights_file, body), _train_error(tiny_data, out, body)
    assert err_after < 0.95 * err_before, (err_before, err_after)

    # interrupted at step 15 and resumed: the same Δx_θ as the uninterrupted run; the resumed
    # run takes the prepared sequences from the run folder's cache
    train_displacement(dcfg, tiny_data, tmp_path / "d2", tmp_path / "d2" / "x.safetensors", weights_file, body,
                       progress=False, stop_at=15)
    cache = tmp_path / "d2" / "prepared.pt"
    assert cache.is_file()
    cached_at = cache.stat().st_mtime_ns
    train_displacement(dcfg, tiny_data, tmp_path / "d2", tmp_path / "d2" / "y.safetensors", weights_file, body,
                       progress=False, resume=True)
    assert cache.stat().st_mtime_ns == cached_at  # loaded, not recomputed
    a = torch.load(tmp_path / "d" / "checkpoint.pt", weights_only=False)["modules"]["pose_displacement"]
    b = torch.load(tmp_path / "d2" / "checkpoint.pt", weights_only=False)["modules"]["pose_displacement"]
    for k in a:
        assert torch.equal(a[k], b[k]), k  # bit for bit

    # the cache is per sequence: a new run folder holding a copy reuses the unchanged sequences
    # and prepares a sequence again only when its files changed
    import os
    import shutil

    import dig_models.train_skinning as ts
    calls, real = [], ts.prepare_sequence
    monkeypatch.setattr(ts, "prepare_sequence", lambda seq, *a, **k: calls.append(seq["id"]) or real(seq, *a, **k))
    (tmp_path / "d3").mkdir()
    # a cache whose key names the w(x) file's hash "blend" is the same cache
    old = torch.load(cache, weights_only=False)
    old["key"] = {("blend" if k == "weights_file" else k): v for k, v in old["key"].items()}
    torch.save(old, tmp_path / "d3" / "prepared.pt")
    train_displacement(dcfg, tiny_data, tmp_path / "d3", tmp_path / "d3" / "x.safetensors", weights_file, body,
                       progress=False, stop_at=1)
    assert calls == []
    frames = next(tiny_data.glob("train_upper_*")) / "frames.npz"
    st = frames.stat()
    os.utime(frames, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    try:
        train_displacement(dcfg, tiny_data, tmp_path / "d3", tmp_path / "d3" / "x.safetensors", weights_file, body,
                           progress=False, stop_at=1)
    finally:
        os.utime(frames, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert calls == [frames.parent.name]

    save_sdf(tmp_path / "w" / "upper_sdf.safetensors", GarmentSDF(GarmentSDFConfig(width=16)), torch.zeros(1, 12),
             "upper", ["g"])
    gm = load_garment_model("upper", path=tmp_path / "w")
    assert gm.skinning.pose_displacement is not None
    training = gm.meta["skinning"]["training"]
    assert set(training) == {"weights", "displacement"}
    assert training["displacement"]["steps"] == 40 and training["displacement"]["stage"] == "displacement"
    assert training["weights"]["steps"] == 60 and training["weights"]["stage"] == "weights"
    # the frozen weight field came through displacement training unchanged (to fp16)
    wb = torch.load(tmp_path / "weights" / "checkpoint.pt", weights_only=False)["modules"]["model"]
    ws = gm.skinning.weight_field.state_dict()
    for k, v in ws.items():
        assert torch.allclose(v, wb["weight_field." + k], atol=2e-3 * max(1.0, float(v.abs().max()))), k


def test_displacement_rejects_a_weight_field_of_the_other_class(tiny_data, tmp_path, anny_body):
    from dig_models.garment_model import save_skinning
    from dig_models.skinning import GarmentSkinning
    from dig_models.train_skinning import DisplacementTrainConfig, WeightsTrainConfig, _skinning_config, train_displacement

    sk = GarmentSkinning(_skinning_config(anny_body, WeightsTrainConfig("lower", weight_width=16, weight_depth=1)),
                         with_pose_displacement=False)
    save_skinning(tmp_path / "lower.safetensors", sk, "lower")
    with pytest.raises(ValueError, match="lower"):
        train_displacement(DisplacementTrainConfig("upper", steps=1), tiny_data, tmp_path / "d",
                           tmp_path / "o.safetensors", tmp_path / "lower.safetensors", anny_body, progress=False)
    assert not (tmp_path / "o.safetensors").exists()


def test_pose_noise_reaches_the_pose_encoder_only(anny_body):
    """With Δx_θ zero (its initialisation) the step loss does not depend on the pose noise, so
    the skinning uses the recorded pose; once Δx_θ is non-zero the noisy encoder input changes
    it, and the same seed gives the same loss."""
    from dataclasses import replace

    from scipy.spatial import cKDTree

    from dig_models.geometry.mesh_queries import MeshQuery
    from dig_models.skinning import GarmentSkinning, SkinningConfig
    from dig_models.train_skinning import DisplacementTrainConfig, _SeqData, displacement_step_loss

    body = anny_body
    torch.manual_seed(0)
    model = GarmentSkinning(SkinningConfig(body.num_vertices, body.num_joints - 1, weight_width=16, weight_depth=1,
                                           pose_width=16, pose_depth=1))
    with torch.no_grad():
        rest = body(torch.zeros(1, body.num_betas)).canonical_vertices[0]
    x, shell = rest[::211][:60] * 1.05, rest[::173][:40] * 1.08
    near = torch.as_tensor(cKDTree(rest.numpy()).query(torch.cat([x, shell]).numpy())[1])
    sd = _SeqData(x=x, targets=x[None].repeat(3, 1, 1) + 0.01, betas=torch.zeros(3, body.num_betas),
                  pose=0.3 * torch.randn(3, body.num_joints, 3), transl=torch.zeros(3, 3),
                  skin_w=body.skinning_weights[near], dx_beta=torch.zeros(100, 3), shell=shell,
                  shell_closest=torch.as_tensor(cKDTree(x.numpy()).query(shell.numpy())[1]), n_surface=20,
                  pairs=torch.tensor([[0, 1], [2, 3], [4, 5]]))
    query = MeshQuery(rest.numpy(), body.faces.numpy())
    cfg = DisplacementTrainConfig("upper", surface_points=32, off_points=8, interp_points=8, order_pairs=2)
    noisy = replace(cfg, pose_noise=0.2)
    frames = torch.tensor([0, 2])

    def loss(c, seed=1):
        return float(displacement_step_loss(model, body, query, sd, frames, c, np.random.default_rng(seed))["loss"])

    assert loss(cfg) == loss(noisy)
    torch.nn.init.normal_(model.pose_displacement.blend[-1].weight, std=0.01)
    assert loss(cfg) != loss(noisy)
    assert loss(noisy) == loss(noisy)


def test_max_garments_trains_on_the_first_garments_by_id(tiny_data, tmp_path, anny_body):
    """A grown dataset keeps its old garments first: --max-garments N reproduces a run made on
    the first N."""
    from dig_models.train_skinning import WeightsTrainConfig, train_weights

    cfg = WeightsTrainConfig("upper", weight_width=16, weight_depth=1, steps=2, batch_points=64, max_garments=1,
                             checkpoint_seconds=1e9)
    s = train_weights(cfg, tiny_data, tmp_path / "b", tmp_path / "b" / "w.safetensors", anny_body, progress=False)
    first = sorted(p.name for p in tiny_data.glob("train_upper_*"))[0]
    assert s["garments"] == 1
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)["garment_ids"] == [first]
    with pytest.raises(ValueError, match="max-garments"):
        train_weights(WeightsTrainConfig("upper", max_garments=-1), tiny_data, tmp_path / "c", tmp_path / "c" / "w",
                      anny_body, progress=False)


def test_a_displacement_file_carries_its_weights_record_under_today_s_key():
    """A w(x) file whose record says ``blend`` (and a full file's ``deform``) gives a new file a
    ``weights`` record and no old Δx_θ one."""
    from dig_models.train_skinning import _weights_training

    rec = {"stage": "blend", "steps": 300, "command": "dig train blend --garment upper"}
    assert _weights_training({"training": {"blend": rec, "deform": {"steps": 5}}}) == {"weights": rec}
    assert _weights_training({"training": {"weights": rec, "displacement": {"steps": 5}}}) == {"weights": rec}
    assert _weights_training({}) == {}
