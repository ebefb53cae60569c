"""`dig eval models` on a tiny synthetic dataset: every table is printed and written, and the
baseline's ED has the known answer the dataset was built with."""
import json
import shutil

import numpy as np
import pytest
import torch

from test_train_sdf import build_tiny_dataset


@pytest.fixture(scope="module")
def setup(tmp_path_factory, anny_body):
    from dig_models.train_sdf import SdfTrainConfig, train_sdf
    from dig_models.train_skinning import DisplacementTrainConfig, WeightsTrainConfig, train_displacement, train_weights

    root = tmp_path_factory.mktemp("tiny_eval")
    data = build_tiny_dataset(root / "data", anny_body, [("train", "upper", 0.02), ("test_hard", "upper", 0.025)],
                              frames=10)
    w, runs = root / "weights", root / "runs"
    train_sdf(SdfTrainConfig("upper", width=32, steps=30, garments_per_batch=1, volume_points=512, surface_points=256),
              data, runs / "sdf_upper_full", w / "upper_sdf.safetensors", progress=False)
    for v in ("no-grad", "no-proc-no-grad", "no-proc"):  # the table rows' files (same net: structure only)
        (runs / f"sdf_upper_{v}").mkdir(parents=True)
        shutil.copy(w / "upper_sdf.safetensors", runs / f"sdf_upper_{v}" / "upper_sdf.safetensors")
    weights_file = runs / "weights_upper" / "upper_skinning.safetensors"
    train_weights(WeightsTrainConfig("upper", weight_width=32, weight_depth=2, steps=30, batch_points=256, lr=3e-3),
                  data, runs / "weights_upper", weights_file, anny_body, progress=False)
    dcfg = DisplacementTrainConfig("upper", pose_width=32, pose_depth=2, steps=10, surface_points=128, off_points=64,
                                   interp_points=64, order_pairs=64)
    train_displacement(dcfg, data, runs / "displacement_upper", w / "upper_skinning.safetensors", weights_file,
                       anny_body, progress=False)
    (runs / "displacement_upper_ablation").mkdir()
    shutil.copy(w / "upper_skinning.safetensors", runs / "displacement_upper_ablation" / "upper_skinning.safetensors")
    return data, w, runs, root


def _expected_baseline_ed(seq_dir, body, frames: slice) -> float:
    """The dataset's frames are closest-vertex skinning + a ripple: the baseline's ED is the ripple."""
    from data.formats import load_sequence
    from dig_models.skinning import closest_vertex_skinning

    s = load_sequence(seq_dir)
    f = {k: torch.from_numpy(np.asarray(v[frames], np.float32)) for k, v in s.frames.items() if k != "frame_index"}
    with torch.no_grad():
        bo = body(f["betas"], f["pose"], f["transl"])
        base = closest_vertex_skinning(body, torch.from_numpy(s.template_vertices.astype(np.float32)), f["betas"], bo)
    return float(1000 * (base - f["garment_vertices"]).norm(dim=-1).mean())


def test_eval_models_prints_every_table(setup, anny_body, capsys):
    from fitting.cli import main

    data, w, runs, root = setup
    out = root / "report"
    rc = main(["eval", "models", "--data", str(data), "--weights", str(w), "--runs", str(runs), "--out", str(out),
               "--garment", "upper", "--resolution", "33"])
    assert rc == 0
    md = capsys.readouterr().out
    for title in ("Reconstruction", "TEST EASY", "TEST HARD", "SDF-reconstructed", "L_order ablation"):
        assert title in md
    res = json.loads((out / "eval_models.json").read_text())
    t = res["classes"]["upper"]
    assert set(t["recon"]) == {"w/o proc, w/o L_grad", "w/o L_grad", "full"}
    full = t["recon"]["full"]
    assert abs(np.mean(list(full["CD_per_garment"].values())) - full["CD"]) < 1e-2 and "CD_per_garment" not in md
    assert t["deform_hard"]["ours"]["frames"] == 10 and t["deform_easy"]["ours"]["frames"] == 1
    assert set(t["deform_sdf"]) == {"SMPLicit-style w/o proc", "SMPLicit-style w/ proc", "ours w/o proc", "ours w/ proc",
                                    "ours + collision step w/o proc", "ours + collision step w/ proc",
                                    "ours + union collision step w/o proc", "ours + union collision step w/ proc"}
    assert len(t["order"]) == 2
    for table in ("deform_easy", "deform_hard"):
        gt = t[table].pop("simulation (ground truth)")
        assert gt["ED"] == 0 and 0 <= gt["IR"] <= 100
        for row in t[table].values():
            assert 0 <= row["IR"] <= 100 and 0 < row["NC"] <= 100 and row["ED"] > 0
        assert t[table]["ours + collision step"]["IR"] <= t[table]["ours"]["IR"]
        assert t[table]["ours + union collision step"]["IR"] <= t[table]["ours + collision step"]["IR"]
    # known answer: the baseline reproduces the frames up to the ripple the dataset added
    hard = data / "test_hard_upper_001_tube"
    ed = _expected_baseline_ed(hard, anny_body, slice(0, 10))
    assert 2.0 < ed < 6.0
    assert abs(t["deform_hard"]["SMPLicit-style (closest vertex)"]["ED"] - ed) < 1e-3
    ed_easy = _expected_baseline_ed(data / "train_upper_000_tube", anny_body, slice(9, 10))
    assert abs(t["deform_easy"]["SMPLicit-style (closest vertex)"]["ED"] - ed_easy) < 1e-3
    assert (out / "eval_models.md").read_text().strip() == md.strip()


def test_eval_models_notes_missing_weights(setup, capsys):
    from fitting.cli import main

    data, _, runs, root = setup
    rc = main(["eval", "models", "--data", str(data), "--weights", str(root / "empty"), "--runs", str(runs),
               "--garment", "upper", "--resolution", "33"])
    assert rc == 0
    md = capsys.readouterr().out
    assert "not available" in md and "upper_skinning.safetensors not found" in md
    assert main(["eval", "models", "--data", str(root / "nope")]) == 2
    assert main(["eval", "models", "--data", str(data), "--resolution", "30"]) == 2


def test_eval_models_tables_subset_merges_into_the_report(setup, capsys):
    from fitting.cli import main

    data, w, runs, root = setup
    out = root / "report_subset"
    args = ["eval", "models", "--data", str(data), "--weights", str(w), "--runs", str(runs), "--out", str(out),
            "--garment", "upper", "--resolution", "33"]
    assert main(args + ["--tables", "deform_hard"]) == 0
    first = json.loads((out / "eval_models.json").read_text())["classes"]["upper"]
    assert set(first) == {"deform_hard"}
    assert main(args + ["--tables", "order"]) == 0
    merged = json.loads((out / "eval_models.json").read_text())["classes"]["upper"]
    assert set(merged) == {"deform_hard", "order"} and merged["deform_hard"] == first["deform_hard"]
    capsys.readouterr()
    assert main(args + ["--tables", "bogus"]) == 2
    assert "unknown table 'bogus'" in capsys.readouterr().err
    assert main(args + ["--tables", "order", "--max-frames", "2"]) == 2  # settings differ from the report's
    assert "max_frames=0" in capsys.readouterr().err


def test_eval_models_one_class_keeps_the_other(setup, capsys):
    """All tables of --garment upper into a report that also holds lower: lower stays."""
    from fitting.cli import main

    data, w, runs, root = setup
    out = root / "report_classes"
    out.mkdir()
    lower = {"deform_hard": {"ours": {"ED": 1.0}}}
    (out / "eval_models.json").write_text(json.dumps(
        {"data": str(data), "resolution": 33, "max_frames": 0, "max_garments": 0, "seconds": 1.0,
         "classes": {"lower": lower, "upper": {"deform_hard": {}}}}))
    assert main(["eval", "models", "--data", str(data), "--weights", str(w), "--runs", str(runs), "--out", str(out),
                 "--garment", "upper", "--resolution", "33"]) == 0
    res = json.loads((out / "eval_models.json").read_text())
    assert res["classes"]["lower"] == lower and "ours" in res["classes"]["upper"]["deform_hard"]
    assert set(res["classes"]["upper"]) >= {"recon", "deform_easy", "deform_hard", "deform_sdf", "order"}


def test_eval_models_order_pair_from_named_files(setup, capsys):
    """--order-ablation / --order-reference pick the two networks of the L_order table ({cls} and
    {runs} filled in); the same file on both sides gives the same figures; a missing one is noted."""
    from fitting.cli import main

    data, w, runs, root = setup
    out = root / "report_order"
    ref = root / "order_ref" / "upper_skinning.safetensors"
    ref.parent.mkdir()
    shutil.copy(w / "upper_skinning.safetensors", ref)
    args = ["eval", "models", "--data", str(data), "--weights", str(w), "--runs", str(runs), "--out", str(out),
            "--garment", "upper", "--resolution", "33", "--tables", "order",
            "--order-ablation", "{runs}/displacement_{cls}_ablation/{cls}_skinning.safetensors"]
    assert main(args + ["--order-reference", str(root / "order_ref" / "{cls}_skinning.safetensors")]) == 0
    t = json.loads((out / "eval_models.json").read_text())["classes"]["upper"]["order"]
    (no, a), (yes, b) = t.items()
    assert no.startswith("w/o L_order") and yes.startswith("w/ L_order (λ=")
    assert a["file"] == str(runs / "displacement_upper_ablation" / "upper_skinning.safetensors") and b["file"] == str(ref)
    assert a["ED"] == pytest.approx(b["ED"]) and a["IR"] == pytest.approx(b["IR"])  # one network on both sides
    assert "file" not in capsys.readouterr().out.split("L_order ablation")[1].split("\n")[2]  # not a column
    assert main(args + ["--order-reference", str(root / "nope_{cls}.safetensors")]) == 0
    assert "nope_upper.safetensors not found" in capsys.readouterr().out
