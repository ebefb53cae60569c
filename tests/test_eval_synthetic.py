"""`dig eval synthetic` on a one-item dataset: every requested fit is evaluated against the
truth, and a rerun fits only the variants an item lacks."""
import json

import numpy as np
import pytest

from test_fit import tiny_weights  # noqa: F401  (fixture)
from test_train_sdf import build_tiny_dataset


@pytest.fixture(scope="module")
def one_item_data(tmp_path_factory, anny_body):
    from data.formats.index import save_index

    root = build_tiny_dataset(tmp_path_factory.mktemp("evalsyn"), anny_body, [("test_hard", "upper", 0.02)], frames=3)
    save_index(root / "index.json", [{"id": "test_hard_upper_000_tube", "class": "upper", "family": "tube",
                                      "split": "test_hard", "num_frames": 3}])
    return root


def test_eval_synthetic_fits_and_fills_in_missing_variants(one_item_data, tiny_weights, tmp_path, monkeypatch, anny_body):  # noqa: F811
    from fitting.eval_synthetic import run_eval, table_markdown

    monkeypatch.setenv("DIG_WEIGHTS_DIR", str(tiny_weights))
    out = tmp_path / "eval"
    s = run_eval(1, str(out), str(one_item_data), iters=4, seed=0, resolution=48, variants=("ours_gt_body",))
    (item,) = (out / "items").iterdir()
    rec = json.loads((item / "results.json").read_text())
    assert "ours_gt_body" in rec and "baseline" not in rec and set(s) >= {"ours_gt_body/upper"}
    r = rec["ours_gt_body"]
    assert r["mve_mm"] == pytest.approx(0.0, abs=1e-3) and r["mve_centred_mm"] == pytest.approx(0.0, abs=1e-3)
    assert np.isfinite(r["cd_1e4"]) and 0.0 <= r["ir"] <= 100.0 and set(r["iou"]) == {"body", "upper"}
    assert r["cd_centred_1e4"] == pytest.approx(r["cd_1e4"], rel=1e-4)  # the true body: nothing to centre
    assert rec["init_mve_mm"] > rec["init_mve_centred_mm"] > 0.0  # the perturbed start, raw and centred
    assert rec["yaw_deg"] == 0.0  # facing the camera unless --max-yaw
    # the truth row: the simulated garment's IR on its own body, by the same metric code
    from dig_models.metrics import interpenetration_ratio
    t = np.load(item / "truth.npz")
    assert rec["truth"]["ir"] == pytest.approx(interpenetration_ratio(t["upper_vertices"], t["upper_faces"],
                                                                      t["body_vertices"], anny_body.faces.numpy()))
    before = (item / "fit_ours_gt_body" / "report.json").stat().st_mtime_ns
    del rec["ours_gt_body"]["cd_centred_1e4"]  # as in a folder fitted before the centred CD
    (item / "results.json").write_text(json.dumps(rec))
    s = run_eval(1, str(out), str(one_item_data), iters=4, seed=0, resolution=48,
                 variants=("ours_gt_body", "baseline", "smplicit"))
    rec2 = json.loads((item / "results.json").read_text())
    assert rec2["ours_gt_body"]["cd_centred_1e4"] == pytest.approx(rec2["ours_gt_body"]["cd_1e4"], rel=1e-4)
    del rec2["ours_gt_body"]["cd_centred_1e4"]
    assert rec2["ours_gt_body"] == rec["ours_gt_body"] and "baseline" in rec2
    # the SMPLicit procedure: body fixed at the truth, closest-vertex draping, no collision step
    sm = json.loads((item / "fit_smplicit" / "report.json").read_text())
    assert rec2["smplicit"]["mve_mm"] == pytest.approx(0.0, abs=1e-3) and np.isfinite(rec2["smplicit"]["cd_1e4"])
    assert sm["config"]["garment_loss"] == "smplicit" and sm["skinning"] == "closest"
    assert sm["config"]["collision_margin"] == 0.0 and "smplicit_upper" in sm["final_losses"]
    assert (item / "fit_ours_gt_body" / "report.json").stat().st_mtime_ns == before  # not fitted again
    md = table_markdown(s, 1)
    assert "| baseline/upper |" in md and "| smplicit/upper |" in md and "| truth/upper |" in md
    assert "centred MVE" in md and "centred CD" in md
    # a folder fitted with the latent search is not resumed without it (the items would mix)
    with pytest.raises(ValueError, match="latent_search=True"):
        run_eval(1, str(out), str(one_item_data), iters=4, seed=0, resolution=48, latent_search=False)
    with pytest.raises(ValueError, match="surface_tracking=True"):
        run_eval(1, str(out), str(one_item_data), iters=4, seed=0, resolution=48, surface_tracking=False)
    with pytest.raises(ValueError, match="max_yaw=0.0"):  # nor with turned people
        run_eval(1, str(out), str(one_item_data), iters=4, seed=0, resolution=48, max_yaw=30.0)
    # nor with other weights: the folder records their fingerprint, the pose prior's too
    import shutil

    from dig_models.pose_prior import WEIGHTS_DIR

    prior = tmp_path / "prior.safetensors"
    prior.write_bytes((WEIGHTS_DIR / "cmu_mb.safetensors").read_bytes() + b" ")
    with pytest.raises(ValueError, match="pose_prior="):
        run_eval(1, str(out), str(one_item_data), iters=4, seed=0, resolution=48, variants=("ours_gt_body",),
                 overrides={"pose_prior": str(prior)})

    other = tmp_path / "other_weights"
    shutil.copytree(tiny_weights, other)
    f = sorted(other.glob("*_skinning.safetensors"))[0]
    f.write_bytes(f.read_bytes() + b" ")
    monkeypatch.setenv("DIG_WEIGHTS_DIR", str(other))
    with pytest.raises(ValueError, match="weights="):
        run_eval(1, str(out), str(one_item_data), iters=4, seed=0, resolution=48, variants=("ours_gt_body",))


def test_eval_synthetic_items_fits_only_the_named_items(one_item_data, tiny_weights, tmp_path, monkeypatch):  # noqa: F811
    from fitting.eval_synthetic import _item_numbers, pick_frames, run_eval

    monkeypatch.setenv("DIG_WEIGHTS_DIR", str(tiny_weights))
    out = tmp_path / "eval"
    s = run_eval(2, str(out), str(one_item_data), iters=2, seed=0, resolution=48, variants=("ours_gt_body",), only=(1,))
    (item,) = (out / "items").iterdir()
    seq, frame = pick_frames(one_item_data, 2, 0)[1]   # numbered and chosen as in the full run
    assert item.name == f"001_{seq}_f{frame:03d}" and s["n_items"] == 1
    with pytest.raises(ValueError, match="outside the 2 items"):
        run_eval(2, str(out), str(one_item_data), iters=2, seed=0, resolution=48, variants=("ours_gt_body",), only=(2,))
    with pytest.raises(ValueError, match="outside the 2 items"):
        run_eval(2, str(tmp_path / "new"), str(one_item_data), iters=2, seed=0, resolution=48, only=(2,))
    assert not (tmp_path / "new").exists()  # nothing left behind
    for bad in (-5.0, float("nan"), 200.0):
        with pytest.raises(ValueError, match="--max-yaw"):
            run_eval(2, str(tmp_path / "new"), str(one_item_data), iters=2, seed=0, resolution=48, max_yaw=bad)
        assert not (tmp_path / "new").exists()
    with pytest.raises(FileNotFoundError, match="nope.safetensors: pose prior weights not found"):
        run_eval(2, str(tmp_path / "new"), str(one_item_data), iters=2, seed=0, resolution=48,
                 overrides={"pose_prior": str(tmp_path / "nope.safetensors")})
    assert not (tmp_path / "new").exists()
    assert _item_numbers("3, 8") == (3, 8) and _item_numbers(None) is None
    with pytest.raises(ValueError, match="item numbers"):
        _item_numbers("eight")
