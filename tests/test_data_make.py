"""`dig data make` killed mid-run resumes without duplicated or missing sequences; formats; show."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from data.formats import SequenceData, load_index, load_obj, load_sequence, save_obj, save_sequence
from data.make import CONFIGS, plan, easy_split_frames

REPO = Path(__file__).resolve().parents[1]


def _make_cmd(out):
    return [sys.executable, "-m", "fitting.cli", "data", "make", "--config", "tiny", "--out", str(out)]


def test_make_killed_then_resumed(tmp_path):
    out = tmp_path / "ds"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(_make_cmd(out), cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        t0 = time.time()
        while not list(out.glob("*/DONE")):
            assert proc.poll() is None, "dig data make exited before finishing a sequence"
            assert time.time() - t0 < 300, "no sequence finished in 5 minutes"
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)  # interrupt it hard, in the middle of the second sequence
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    done_before = sorted(p.parent.name for p in out.glob("*/DONE"))
    assert len(done_before) == 1
    first = out / done_before[0] / "DONE"
    stamp = first.stat().st_mtime_ns
    # a half-written sequence left by the kill (or planted here) must be discarded and redone
    (out / ".tmp_train_lower_000_trousers").mkdir(exist_ok=True)
    (out / ".tmp_train_lower_000_trousers" / "frames.npz").write_bytes(b"partial")
    r = subprocess.run(_make_cmd(out), cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "1 already done" in r.stdout
    assert first.stat().st_mtime_ns == stamp  # the completed sequence was skipped, not redone
    expected = [e["id"] for e in plan(CONFIGS["tiny"])]
    index = load_index(out)
    ids = [e["id"] for e in index]
    assert ids == expected and len(set(ids)) == len(ids) == 2
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == sorted(expected)  # no .tmp_ left
    for e in index:
        seq = load_sequence(out / e["id"])
        assert seq.num_frames == e["num_frames"]
        assert seq.num_frames + sum(seq.meta["dropped_frames"].values()) == CONFIGS["tiny"].frames
        assert seq.frames["pose"].shape == (seq.num_frames, 31, 3)
        assert seq.frames["betas"].shape == (seq.num_frames, 6)
        assert seq.garment["family"] == e["family"] and seq.garment["class"] == e["class"]
        assert np.isfinite(seq.frames["garment_vertices"]).all()
    # a person can look at it
    from fitting.cli import main

    png = tmp_path / "show.png"
    seq_dir = out / ids[0]
    assert main(["data", "show", str(seq_dir), "--out", str(png), "--size", "120"]) == 0
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] == 120 and (img < 250).any()
    # a folder that is not a sequence: one-line error, exit 1, no image
    bad = tmp_path / "bad.png"
    assert main(["data", "show", str(tmp_path), "--out", str(bad)]) == 2
    assert not bad.exists()


def test_make_refuses_other_config(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({"make": {"frames": 99}, "drape": {}}))
    from data.make import make_dataset

    with pytest.raises(ValueError, match="another config"):
        make_dataset(out, CONFIGS["tiny"])


def test_make_grows_a_dataset(tmp_path):
    """More garments per group extends a folder (sequence i keeps its seeds); fewer is refused."""
    import dataclasses

    from data.make import make_dataset

    small, big = (dataclasses.replace(CONFIGS["tiny"], n_upper=0, n_lower=k) for k in (0, 1))
    assert [e for e in plan(big) if e["class"] == "upper"] == plan(dataclasses.replace(big, n_lower=0))
    out = tmp_path / "ds"
    make_dataset(out, small, log=lambda *a: None)
    make_dataset(out, big, log=lambda *a: None)  # grows by one lower sequence
    assert [e["id"] for e in load_index(out)] == [e["id"] for e in plan(big)]
    assert json.loads((out / "config.json").read_text())["make"]["n_lower"] == 1
    with pytest.raises(ValueError, match="grow, not shrink"):
        make_dataset(out, small, log=lambda *a: None)


def test_sequence_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(10, 3))
    f = np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7], [7, 8, 9]])
    frames = {"garment_vertices": rng.normal(size=(4, 10, 3)).astype(np.float32),
              "betas": np.zeros((4, 6)), "pose": rng.normal(size=(4, 31, 3)), "transl": np.zeros((4, 3)),
              "frame_index": np.array([0, 1, 3, 4])}
    save_sequence(tmp_path / "s", SequenceData(v, f, {"family": "tshirt"}, frames, {"fps": 30}))
    s = load_sequence(tmp_path / "s")
    assert np.allclose(s.template_vertices, v, atol=1e-6) and np.array_equal(s.template_faces, f)
    assert np.array_equal(s.frames["garment_vertices"], frames["garment_vertices"])
    assert np.array_equal(s.frames["frame_index"], frames["frame_index"])
    assert s.meta == {"fps": 30} and s.garment == {"family": "tshirt"}
    with pytest.raises(ValueError, match="garment_vertices"):
        save_sequence(tmp_path / "t", SequenceData(v, f, {}, {**frames, "garment_vertices": np.zeros((2, 9, 3))}, {}))
    (tmp_path / "x.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    with pytest.raises(ValueError, match="x.obj"):
        load_obj(tmp_path / "x.obj")
    save_obj(tmp_path / "y.obj", v, f)
    assert np.allclose(load_obj(tmp_path / "y.obj")[0], v, atol=1e-6)


def test_plan_and_splits():
    p = plan(CONFIGS["default"])
    ids = [e["id"] for e in p]
    assert len(ids) == len(set(ids))
    train = [e for e in p if e["split"] == "train"]
    assert sum(e["class"] == "upper" for e in train) >= 24 and sum(e["class"] == "lower" for e in train) >= 24
    hard = [e for e in p if e["split"] == "test_hard"]
    assert hard and not {e["garment_seed"] for e in hard} & {e["garment_seed"] for e in train}
    assert CONFIGS["default"].frames >= 40
    assert easy_split_frames(44) == slice(40, 44) and easy_split_frames(5) == slice(4, 5)


def test_make_with_two_workers(tmp_path):
    out = tmp_path / "ds2"
    r = subprocess.run(_make_cmd(out) + ["--workers", "2"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    expected = [e["id"] for e in plan(CONFIGS["tiny"])]
    assert [e["id"] for e in load_index(out)] == expected  # plan order, whatever finished first
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == sorted(expected)
    for i in expected:
        seq = load_sequence(out / i)
        assert seq.num_frames + sum(seq.meta["dropped_frames"].values()) == CONFIGS["tiny"].frames




def _plan_sha(cfg):
    import hashlib

    return hashlib.sha256(json.dumps(plan(cfg)).encode()).hexdigest()[:16]


def test_default_plan_and_config_unchanged_by_the_skirt_and_dress_counts():
    from data.make import config_json

    # sha256 of json.dumps(plan(...)) taken with data/make.py of a88a788, before these counts
    assert _plan_sha(CONFIGS["default"]) == "3ef58febaae9e410"
    assert _plan_sha(CONFIGS["tiny"]) == "a9638b2274583764"
    # config.json of a folder made without skirts or dresses holds the keys it held before
    assert list(config_json(CONFIGS["default"])) == ["n_upper", "n_lower", "n_hard_upper", "n_hard_lower", "frames",
                                                    "settle_frames", "seed", "motion", "keyposes", "min_frames"]


def test_skirt_and_dress_plan_entries():
    import dataclasses

    base = dataclasses.replace(CONFIGS["default"], n_upper=3, n_lower=3, n_hard_upper=1, n_hard_lower=1)
    cfg = dataclasses.replace(base, n_skirt=4, n_dress=2, n_hard_skirt=1, n_hard_dress=2)
    p = plan(cfg)
    old = [e for e in p if e["family"] not in ("skirt", "dress")]
    assert old == plan(base)  # the other sequences keep their ids, seeds and order
    new = [e for e in p if e["family"] in ("skirt", "dress")]
    assert [e["id"] for e in new if e["split"] == "train"] == [
        "train_lower_000_skirt", "train_dress_000_dress", "train_lower_001_skirt", "train_dress_001_dress",
        "train_lower_002_skirt", "train_lower_003_skirt"]
    assert [e["id"] for e in new if e["split"] == "test_hard"] == [
        "test_hard_lower_000_skirt", "test_hard_dress_000_dress", "test_hard_dress_001_dress"]
    assert {(e["family"], e["class"]) for e in new} == {("skirt", "lower"), ("dress", "dress")}
    ids = [e["id"] for e in p]
    assert len(set(ids)) == len(ids) and len({e["garment_seed"] for e in p}) == len(p)
    # interleaved: the first train sequences hold one of each group, all train before TEST HARD
    assert [e["family"] for e in p[:4]] == ["tshirt", "trousers", "skirt", "dress"]
    assert [e["split"] for e in p] == sorted((e["split"] for e in p), key=lambda s: s != "train")
    # one more skirt adds a sequence and changes no other
    more = plan(dataclasses.replace(cfg, n_skirt=5))
    assert [e for e in more if e["id"] != "train_lower_004_skirt"] == p


def test_a_folder_made_without_skirts_grows_by_skirts_and_refuses_to_shrink(tmp_path):
    import dataclasses

    from data.drape import DrapeConfig
    from data.make import check_resumable, config_json

    drape = dataclasses.asdict(DrapeConfig())
    path = tmp_path / "config.json"
    old = dataclasses.replace(CONFIGS["tiny"])
    path.write_text(json.dumps({"make": config_json(old), "drape": drape}))
    check_resumable(path, {"make": config_json(old), "drape": drape})
    grown = dataclasses.replace(old, n_skirt=2, n_hard_dress=1)
    check_resumable(path, {"make": config_json(grown), "drape": drape})
    path.write_text(json.dumps({"make": config_json(grown), "drape": drape}))
    with pytest.raises(ValueError, match="grow, not shrink"):
        check_resumable(path, {"make": config_json(old), "drape": drape})
    with pytest.raises(ValueError, match="another config"):
        check_resumable(path, {"make": config_json(dataclasses.replace(grown, frames=6)), "drape": drape})
    # a folder started before the skirt's drape checks existed resumes with them at their defaults
    before = {k: v for k, v in drape.items() if k not in ("leg_band", "leg_sectors", "max_gap_open")}
    path.write_text(json.dumps({"make": config_json(old), "drape": before}))
    check_resumable(path, {"make": config_json(old), "drape": drape})


def test_make_command_passes_the_skirt_and_dress_counts(monkeypatch, tmp_path):
    import data.make
    from fitting.cli import main

    seen = {}
    monkeypatch.setattr(data.make, "make_dataset", lambda out, cfg, workers: seen.update(cfg=cfg, out=out))
    assert main(["data", "make", "--config", "tiny", "--out", str(tmp_path), "--n-skirt", "3", "--n-dress", "2",
                 "--n-hard-skirt", "1", "--n-hard-dress", "4"]) == 0
    c = seen["cfg"]
    assert (c.n_skirt, c.n_dress, c.n_hard_skirt, c.n_hard_dress, c.n_upper) == (3, 2, 1, 4, 1)
    assert main(["data", "make", "--config", "tiny", "--out", str(tmp_path)]) == 0
    assert seen["cfg"] == CONFIGS["tiny"]


def test_summary_totals_drop_reasons_per_family(tmp_path):
    """summary.json's per-family totals of hand-written sequence records (done ones only)."""
    import dataclasses

    from data.make import dataset_summary, summary_lines

    cfg = dataclasses.replace(CONFIGS["tiny"], n_upper=2, n_lower=2, n_skirt=2, n_dress=1)
    entries = plan(cfg)
    drops = {"train_upper_000_tshirt": {"blowup": 1, "inside": 0, "far": 0},
             "train_upper_001_longsleeve": {"blowup": 0, "inside": 2, "far": 0},
             "train_lower_000_trousers": {"blowup": 0, "inside": 0, "far": 3},
             "train_lower_000_skirt": {"blowup": 0, "inside": 1, "far": 0, "between_legs": 2},
             "train_lower_001_skirt": {"blowup": 0, "inside": 0, "far": 1, "between_legs": 1},
             "train_dress_000_dress": {"blowup": 0, "inside": 0, "far": 0, "between_legs": 0}}
    for e in entries:
        d = tmp_path / e["id"]
        d.mkdir()
        n = drops.get(e["id"], {"blowup": 5, "inside": 5, "far": 5})
        meta = {"requested_frames": 5, "recorded_frames": 5 - sum(n.values()), "dropped_frames": n,
                "motion": {"attempt": int(e["id"] == "train_lower_001_skirt")}}
        (d / "meta.json").write_text(json.dumps(meta))
        if e["id"] in drops:  # train_lower_001_shorts has no DONE: not counted
            (d / "DONE").write_text("")
    fams = dataset_summary(tmp_path, entries)["families"]
    assert list(fams) == ["tshirt", "trousers", "skirt", "dress", "longsleeve"]  # plan order
    assert fams["skirt"] == {"class": "lower", "sequences": 2, "requested_frames": 10, "recorded_frames": 5,
                             "dropped_frames": {"blowup": 0, "inside": 1, "far": 1, "between_legs": 3},
                             "retried_sequences": 1}
    assert fams["trousers"]["dropped_frames"] == {"blowup": 0, "inside": 0, "far": 3}
    assert fams["trousers"]["sequences"] == 1 and "shorts" not in fams
    assert fams["dress"]["class"] == "dress" and fams["dress"]["recorded_frames"] == 5
    lines = summary_lines({"families": fams})
    assert "  skirt (lower): 2 sequences, 5/10 frames, dropped inside 1, far 1, between_legs 3, 1 on a later motion" \
        in lines
    assert "  dress (dress): 1 sequences, 5/5 frames, dropped none, 0 on a later motion" in lines


def test_tiny_skirt_plan_writes_its_family_summary(tmp_path):
    """A tiny plan of one skirt (5 procedural frames) through make_dataset: summary.json and the
    printed lines hold the skirt family's totals, equal to the sequence's own record."""
    import dataclasses

    from data.make import make_dataset

    cfg = dataclasses.replace(CONFIGS["tiny"], n_upper=0, n_lower=0, n_skirt=1)
    out, printed = tmp_path / "ds", []
    make_dataset(out, cfg, log=printed.append)
    assert [e["id"] for e in load_index(out)] == ["train_lower_000_skirt"]
    seq = load_sequence(out / "train_lower_000_skirt")
    assert seq.garment["family"] == "skirt" and seq.garment["class"] == "lower"
    fams = json.loads((out / "summary.json").read_text())["families"]
    assert list(fams) == ["skirt"]
    t = fams["skirt"]
    assert t["dropped_frames"] == seq.meta["dropped_frames"]
    assert set(t["dropped_frames"]) == {"blowup", "inside", "far", "leg_outside", "between_legs"}  # a skirt's checks
    assert (t["sequences"], t["recorded_frames"], t["requested_frames"]) == (1, seq.num_frames, cfg.frames)
    assert t["recorded_frames"] + sum(t["dropped_frames"].values()) == cfg.frames
    assert any(line.startswith("  skirt (lower): 1 sequences") for line in printed)
