"""`dig train sdf`: the auto-decoder trainer on a tiny synthetic dataset (loss goes down,
resume equals an uninterrupted run, the file loads by name, bad inputs give one line).

:func:`build_tiny_dataset` is shared with the other trainer / evaluation tests: it writes
sequence folders in the real layout (template, frames, garment.json, meta.json, DONE) and
runs the real `dig data preprocess` pipeline on them at a coarse resolution.
"""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

REGIONS = {"upper": (0.05, 0.40), "lower": (-0.45, -0.08)}


def _tube(body, garment_class: str, offset: float):
    """An open band of the canonical body surface (torso or hips/thighs), pushed ``offset`` out."""
    from dig_models.geometry.mesh_queries import vertex_normals

    with torch.no_grad():
        v = body().canonical_vertices[0].double().numpy()
    f = body.faces.numpy()
    lo, hi = REGIONS[garment_class]
    # the torso band without the arms: |x| small for upper; legs kept for lower
    keep_v = (v[:, 1] > lo) & (v[:, 1] < hi) & ((np.abs(v[:, 0]) < 0.19) if garment_class == "upper" else True)
    keep_f = keep_v[f].all(1)
    used = np.unique(f[keep_f])
    remap = -np.ones(len(v), np.int64)
    remap[used] = np.arange(len(used))
    n = vertex_normals(v, f)[used]
    return (v[used] + offset * n).astype(np.float32), remap[f[keep_f]]


def build_tiny_dataset(root: Path, body, specs, frames: int = 10, resolution: int = 48, seed: int = 0) -> Path:
    """Write and preprocess sequences ``specs`` = [(split, class, offset_m), ...] under ``root``.

    Frames: the template skinned by closest-vertex skinning under random poses of a few joints,
    plus a pose-dependent ripple (so Δx_θ has something to learn).
    """
    from data.formats import SequenceData, save_sequence
    from data.preprocess_commands import _finish, preprocess_sequence
    from dig_models.skinning import closest_vertex_skinning

    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    joints = [body.joint_index(n) for n in ("LeftUpLeg", "RightUpLeg", "LeftArm", "RightArm", "Spine1")]
    for k, (split, cls, offset) in enumerate(specs):
        tv, tf = _tube(body, cls, offset)
        pose = np.zeros((frames, body.num_joints, 3), np.float32)
        pose[:, joints] = rng.normal(0, 0.25, (frames, len(joints), 3))
        betas = np.repeat(rng.normal(0, 0.5, (1, body.num_betas)).astype(np.float32), frames, 0)
        with torch.no_grad():
            p = torch.from_numpy(pose)
            bo = body(torch.from_numpy(betas), p)
            gv = closest_vertex_skinning(body, torch.from_numpy(tv), torch.from_numpy(betas), bo).numpy()
        ripple = 0.006 * np.sin(8 * tv[None, :, 1:2] + pose[:, joints[0], :1][:, None])
        gv = (gv + ripple * np.array([0.0, 0.0, 1.0])).astype(np.float32)
        sid = f"{split}_{cls}_{k:03d}_tube"
        seq = SequenceData(tv, tf, {"family": "tube", "class": cls, "seed": k},
                           {"garment_vertices": gv, "betas": betas, "pose": pose,
                            "transl": np.zeros((frames, 3), np.float32), "frame_index": np.arange(frames)},
                           {"id": sid, "split": split, "fps": 30})
        save_sequence(root / sid, seq)
        opts = {"resolution": resolution, "epsilon": 0.03, "mu": 0.002, "skin_samples": 16, "body": "anny"}
        _finish(root / sid, preprocess_sequence(root / sid, opts))
    return root


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory, anny_body):
    return build_tiny_dataset(tmp_path_factory.mktemp("tiny_sdf"), anny_body,
                              [("train", "upper", 0.015), ("train", "upper", 0.03)])


def _cfg(**kw):
    from dig_models.train_sdf import SdfTrainConfig

    base = dict(garment_class="upper", width=32, steps=40, garments_per_batch=2, volume_points=512,
                surface_points=256, checkpoint_seconds=1e9)
    return SdfTrainConfig(**{**base, **kw})


def test_sdf_trainer_learns_resumes_and_loads(tiny_data, tmp_path):
    from dig_models.garment_model import load_garment_model
    from dig_models.train_sdf import train_sdf

    full = train_sdf(_cfg(), tiny_data, tmp_path / "a", tmp_path / "w" / "upper_sdf.safetensors", progress=False)
    hist = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)["history"]
    assert full["garments"] == 2 and full["steps"] == 40
    assert hist[-1]["sdf"] < 0.7 * hist[0]["sdf"], hist  # the L1 term drops

    # 20 steps, then resume to 40: identical to the uninterrupted run (RNG and optimiser restored)
    part = train_sdf(_cfg(), tiny_data, tmp_path / "b", tmp_path / "b" / "x.safetensors", progress=False, stop_at=20)
    assert part["steps"] == 20 and not part["complete"]
    train_sdf(_cfg(), tiny_data, tmp_path / "b", tmp_path / "b" / "upper_sdf.safetensors", resume=True, progress=False)
    ca = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    cb = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert cb["step"] == 40
    assert torch.equal(ca["latents"], cb["latents"])  # bit for bit
    for k in ca["model"]:
        assert torch.equal(ca["model"][k], cb["model"][k]), k

    gm = load_garment_model("upper", path=tmp_path / "w", skinning=False)
    assert gm.latents.shape == (2, 12) and gm.meta["sdf"]["garment_ids"] == sorted(gm.meta["sdf"]["garment_ids"])
    assert gm.meta["sdf"]["training"]["steps"] == 40
    # fp16 storage: the loaded codes match the trained ones to half precision
    assert torch.allclose(gm.latents, ca["latents"], atol=1e-3)


def test_max_garments_takes_the_first_by_id(tiny_data, tmp_path):
    from dig_models.garment_model import load_sdf
    from dig_models.train_sdf import train_sdf

    s = train_sdf(_cfg(steps=2, max_garments=1), tiny_data, tmp_path / "r", tmp_path / "upper_sdf.safetensors",
                  progress=False)
    assert s["garments"] == 1
    assert load_sdf(tmp_path / "upper_sdf.safetensors")[2]["garment_ids"] == ["train_upper_000_tube"]


def test_no_proc_variant_reads_the_noproc_samples(tiny_data, tmp_path):
    from dig_models.train_sdf import VARIANTS, train_sdf

    assert VARIANTS["no-proc-no-grad"] == ("sdf_samples_noproc.npz", 0.0)
    (tiny_data / "train_upper_000_tube" / "sdf_samples_noproc.npz").rename(tmp_path / "moved.npz")
    try:
        # the garment without no-proc samples is skipped, the other one is used
        s = train_sdf(_cfg(variant="no-proc-no-grad", steps=2), tiny_data, tmp_path / "r", tmp_path / "r" / "o.safetensors",
                      progress=False)
        assert s["garments"] == 1
    finally:
        (tmp_path / "moved.npz").rename(tiny_data / "train_upper_000_tube" / "sdf_samples_noproc.npz")


def test_cli_errors_are_one_line(tmp_path, capsys):
    from fitting.cli import main

    assert main(["train", "sdf", "--garment", "upper", "--data", str(tmp_path / "nope"), "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0] and "not found" in err[0]
    bad = tmp_path / "ds" / "seq"
    bad.mkdir(parents=True)
    (bad / "DONE").write_text("ok\n")
    (bad / "preprocess.json").write_text("{}")
    (bad / "sdf_samples.npz").write_bytes(b"")
    (bad / "garment.json").write_text("{not json")
    assert main(["train", "sdf", "--garment", "upper", "--data", str(tmp_path / "ds"), "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "garment.json" in err[0]
    assert not any((tmp_path / "ds").glob("**/*.safetensors"))
