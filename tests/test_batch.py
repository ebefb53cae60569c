"""`dig batch`: broken items are isolated, a rerun resumes (also after kill -9), a local
Ray cluster runs the same batch, a crashing worker fails only its own item, and the
folder / manifest listings read what they should.

Module-level imports stay light: the local pool's spawned workers import this module
to run :func:`crash_or_square`.
"""
import html
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FIT_FILES = {"body.obj", "params.json", "report.json", "overlay.png", "masks.png", "loss.png", "fit.glb",
             "report.html"}
TINY = ["--labels", "simple", "--iters", "6", "--resolution", "64", "--no-progress"]


def crash_or_square(x):
    """A pool task: kills its own worker process for x < 0 (a stand-in for a segfault)."""
    if x < 0:
        os._exit(3)
    return x * x


def make_item(folder: Path, anny_body, shift: float) -> None:
    """seg.png (simple labels: 1 = body) + camera.json of an upright Anny body, 64×64."""
    import math

    import numpy as np
    import roma
    import torch
    from PIL import Image

    from fitting.camera import Camera
    from fitting.render import MaskRenderer, MeshInput

    cam = Camera(160.0, 160.0, 32.0, 32.0, 64, 64)
    pose = torch.zeros(1, 31, 3)
    pose[0, 0] = roma.rotmat_to_rotvec(roma.rotvec_to_rotmat(torch.tensor([math.pi, 0.0, 0.0])))
    with torch.no_grad():
        v = anny_body(None, pose, torch.tensor([[shift, 0.1, 3.0]])).vertices[0]
    m = MaskRenderer(cam, 3, 4).render_target([MeshInput(v, anny_body.faces, 0)], spp=16)
    folder.mkdir(parents=True)
    Image.fromarray((m[..., 0].numpy() > 0.5).astype(np.uint8)).save(folder / "seg.png")
    (folder / "camera.json").write_text(json.dumps(cam.to_dict()))


@pytest.fixture(scope="module")
def good_items(tmp_path_factory, anny_body):
    """Four working item folders a, b, c, d."""
    d = tmp_path_factory.mktemp("good")
    for i, name in enumerate("abcd"):
        make_item(d / name, anny_body, 0.03 * (i - 1.5))
    return d


def copy_items(src: Path, dst: Path, names) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    for n in names:
        shutil.copytree(src / n, dst / n)


def dig(*args, timeout=400, **kw):
    return subprocess.run([sys.executable, "-m", "fitting.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, **kw)


def markers(out: Path) -> dict:
    return {p.parent.name: json.loads(p.read_text()) for p in out.glob("*/batch.json")}


def read_summary(out: Path) -> dict:
    import csv

    with open(out / "summary.csv") as fh:
        return {r["item"]: r for r in csv.DictReader(fh)}


def test_six_items_two_broken_then_resume(tmp_path, good_items, anny_body):
    src = tmp_path / "in"
    copy_items(good_items, src, "abcd")
    (src / "b" / "item.json").write_text(json.dumps({"iters": 4}))  # a per-item option
    shutil.copytree(good_items / "a", src / "e")  # e: truncated label map (fails inside the worker)
    (src / "e" / "seg.png").write_bytes((src / "a" / "seg.png").read_bytes()[:40])
    shutil.copytree(good_items / "a", src / "f")  # f: camera of another size
    (src / "f" / "camera.json").write_text(json.dumps({"fx": 80, "fy": 80, "cx": 16, "cy": 16, "width": 32,
                                                       "height": 32}))
    out = tmp_path / "out"
    r = dig("batch", str(src), "--out", str(out), "--workers", "2", *TINY)
    assert r.returncode == 1, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("dig batch: ") and "4 ok (4 fitted, 0 skipped" in last and "2 failed" in last, last
    done = markers(out)
    assert set(done) == set("abcd")
    for name, m in done.items():
        assert {p.name for p in (out / name).iterdir()} == FIT_FILES | {"batch.json"}
        rep = json.loads((out / name / "report.json").read_text())
        assert rep["iterations"] == (4 if name == "b" else 6)
        assert rep["iou"] == pytest.approx(m["iou"]) and m["iou"]["body"] > 0.5
    fails = [json.loads(line) for line in (out / "failures.jsonl").read_text().splitlines()]
    errors = {f["item"]: f["error"] for f in fails}
    assert set(errors) == {"e", "f"}
    assert errors["e"].startswith(f"{src / 'e' / 'seg.png'}: unreadable or truncated label map"), errors["e"]
    assert errors["f"] == f"{src / 'f' / 'camera.json'}: camera is 32x32 but the label map is 64x64"
    summary = read_summary(out)
    assert {k: v["status"] for k, v in summary.items()} == {**dict.fromkeys("abcd", "ok"), "e": "failed",
                                                             "f": "failed"}
    assert float(summary["a"]["iou_body"]) == pytest.approx(done["a"]["iou"]["body"], abs=1e-4)
    assert summary["a"]["iou_upper"] == "" and float(summary["c"]["seconds"]) > 0
    assert {p.name for p in (out / "logs").iterdir()} == {f"{n}.log" for n in "abcdef"}
    assert "Traceback" in (out / "logs" / "e.log").read_text()
    assert not (out / ".partial").exists()

    # rerun after fixing e: complete items are skipped (markers untouched), failed ones retried
    (src / "e" / "seg.png").write_bytes((src / "a" / "seg.png").read_bytes())
    r = dig("batch", str(src), "--out", str(out), "--workers", "1", *TINY)
    assert r.returncode == 1 and "5 ok (1 fitted, 4 skipped as complete), 1 failed" in r.stderr, r.stderr
    again = markers(out)
    assert set(again) == set("abcde") and {k: again[k] for k in "abcd"} == done
    assert again["e"]["run"] != done["a"]["run"] and len({m["run"] for m in done.values()}) == 1
    assert [json.loads(x)["item"] for x in (out / "failures.jsonl").read_text().splitlines()] == ["f"]
    # the gallery: a thumbnail per fitted item, the failure listed with its reason
    assert {p.stem for p in (out / "gallery").glob("*.jpg")} == set("abcde")
    page = (out / "index.html").read_text()
    reason = json.loads((out / "failures.jsonl").read_text().splitlines()[0])["error"]
    assert page.count('src="gallery/') == 5 and html.escape(reason) in page


def test_kill_9_then_rerun_loses_nothing_and_repeats_nothing(tmp_path, good_items):
    src, out = tmp_path / "in", tmp_path / "out"
    copy_items(good_items, src, "abcd")
    p = subprocess.Popen([sys.executable, "-m", "fitting.cli", "batch", str(src), "--out", str(out),
                          "--workers", "1", *TINY], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    try:
        t0 = time.time()
        while not markers(out) and time.time() - t0 < 300 and p.poll() is None:
            time.sleep(0.1)
        os.killpg(p.pid, signal.SIGKILL)  # the driver and its workers, mid-batch
        p.wait(30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    before = markers(out)
    assert 1 <= len(before) < 4, before  # killed with work finished and work left
    # the rerun's fit flags reach the items it fits (the `dig fit` flags, shared)
    r = dig("batch", str(src), "--out", str(out), "--workers", "1", *TINY, "--no-latent-search",
            "--collision-margin", "0.002", "--deterministic")
    assert r.returncode == 0, r.stderr
    n = len(before)
    assert f"4 ok ({4 - n} fitted, {n} skipped as complete), 0 failed" in r.stdout, r.stdout
    after = markers(out)
    assert set(after) == set("abcd")
    assert {k: after[k] for k in before} == before  # done before the kill: not done again
    assert len({m["run"] for m in after.values()}) == 2
    assert all((out / k / "report.json").is_file() for k in after)
    for k in set(after) - set(before):
        cfg = json.loads((out / k / "report.json").read_text())["config"]
        assert cfg["latent_search"] is False and cfg["collision_margin"] == 0.002 and cfg["deterministic"] is True
    assert not (out / ".partial").exists()
    assert {r["status"] for r in read_summary(out).values()} == {"ok"}


def test_local_ray_cluster(tmp_path, good_items):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'dig[ray]')")
    src, out = tmp_path / "in", tmp_path / "out"
    copy_items(good_items, src, "ab")
    (src / "broken").mkdir()  # no seg.png
    r = dig("batch", str(src), "--out", str(out), "--ray", "auto", "--workers", "2", *TINY)
    if "cannot start or join a Ray cluster" in r.stderr:
        pytest.skip(f"Ray cannot start on this machine: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 1, r.stderr
    assert "2 ok (2 fitted, 0 skipped as complete), 1 failed" in r.stderr, r.stderr
    done = markers(out)
    assert set(done) == {"a", "b"} and all(m["iou"]["body"] > 0.5 for m in done.values())
    assert {p.name for p in (out / "a").iterdir()} == FIT_FILES | {"batch.json"}
    fails = [json.loads(x) for x in (out / "failures.jsonl").read_text().splitlines()]
    assert fails == [{"item": "broken", "error": f"{src / 'broken' / 'seg.png'}: label map not found"}]


def test_a_crashing_worker_fails_only_its_task():
    from fitting.batch import local_pool_results

    tasks = [(f"t{x}", (x,)) for x in (1, 2, -1, 3, 4)]
    got = dict(local_pool_results(tasks, crash_or_square, workers=2))
    assert set(got) == {"t1", "t2", "t-1", "t3", "t4"}
    assert [got[f"t{x}"] for x in (1, 2, 3, 4)] == [1, 4, 9, 16]
    assert got["t-1"]["status"] == "failed" and "worker process died" in got["t-1"]["error"]


def test_listing_folders_and_manifests(tmp_path):
    from fitting.batch import list_items

    for n in ("x", "y"):
        (tmp_path / "f" / n).mkdir(parents=True)
        (tmp_path / "f" / n / "seg.png").write_bytes(b"png")
    (tmp_path / "f" / "x" / "photo.jpg").write_bytes(b"jpg")
    (tmp_path / "f" / "x" / "item.json").write_text('{"person": 2, "labels": "lip"}')
    (tmp_path / "f" / "y" / "item.json").write_text('{"persn": 2}')
    (tmp_path / "f" / ".hidden").mkdir()
    items = list_items(tmp_path / "f")
    assert [it.name for it in items] == ["x", "y"]
    x, y = items
    assert x.error is None and x.options == {"person": 2, "labels": "lip"}
    assert set(x.files) == {"seg", "photo"} and x.files["photo"] == tmp_path / "f" / "x" / "photo.jpg"
    assert y.error.startswith(f"{tmp_path / 'f' / 'y' / 'item.json'}: unknown option(s) persn")

    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "s1.png").write_bytes(b"png")
    (tmp_path / "m" / "list.csv").write_text("item,seg,camera,person\none,s1.png,,3\ntwo,missing.png,,\n")
    one, two = list_items(tmp_path / "m" / "list.csv")
    assert (one.name, one.files, one.options, one.error) == ("one", {"seg": tmp_path / "m" / "s1.png"},
                                                             {"person": 3}, None)
    assert two.error == f"{tmp_path / 'm' / 'missing.png'}: seg file not found"
    (tmp_path / "m" / "list.jsonl").write_text('{"item": "j", "seg": "s1.png", "iters": 5}\n\n')
    (j,) = list_items(tmp_path / "m" / "list.jsonl")
    assert j.options == {"iters": 5} and j.error is None

    bad = [("a.csv", "item,seg,colour\na,s1.png,red\n", "unknown column(s) colour"),
           ("b.csv", "item,seg\na,s1.png\na,s1.png\n", "item name 'a' appears twice"),
           ("c.jsonl", '{"item": "a", "seg": "s1.png"}\n[1]\n', "line 2 must be a JSON object"),
           ("d.csv", "item,seg\n", "no items"),
           ("e.csv", "item,seg\n../up,s1.png\n", "is not usable as a folder name"),
           ("f.txt", "", "must be a folder of item folders or a .csv / .jsonl manifest")]
    for fname, text, message in bad:
        (tmp_path / "m" / fname).write_text(text)
        with pytest.raises(ValueError) as e:
            list_items(tmp_path / "m" / fname)
        assert message in str(e.value) and fname in str(e.value), (fname, str(e.value))
    with pytest.raises(FileNotFoundError, match="batch input not found"):
        list_items(tmp_path / "nope")


def test_cli_bad_input_one_line_no_output(tmp_path):
    r = dig("batch", str(tmp_path / "missing"), "--out", str(tmp_path / "out"))
    assert r.returncode == 2 and r.stderr.strip() == f"dig batch: error: {tmp_path / 'missing'}: batch input not found"
    assert not (tmp_path / "out").exists()
    (tmp_path / "empty").mkdir()
    r = dig("batch", str(tmp_path / "empty"), "--out", str(tmp_path / "out"), "--workers", "0")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "no items" in r.stderr
    assert not (tmp_path / "out").exists()
    (tmp_path / "empty" / "a").mkdir()
    r = dig("batch", str(tmp_path / "empty"), "--out", str(tmp_path / "out"), "--ray", "127.0.0.1:1")
    assert r.returncode == 1 and r.stderr.strip().splitlines()[-1].startswith(
        "dig batch: error: --ray 127.0.0.1:1: cannot start or join a Ray cluster (nothing answers at 127.0.0.1:1")
    assert not (tmp_path / "out").exists()  # checked before DIR is made
    r = dig("batch", str(tmp_path / "empty"), "--out", str(tmp_path / "out"), "--collision-margin", "-1")
    assert r.returncode == 2 and r.stderr.strip() == "dig batch: error: --collision-margin must be >= 0 metres, got -1.0"
    assert not (tmp_path / "out").exists()


def test_one_driver_per_output_folder(tmp_path):
    from fitting.batch import BatchItem, BatchWriter

    items = [BatchItem("a")]
    w = BatchWriter(tmp_path, items)
    with pytest.raises(RuntimeError, match="another dig batch is writing this folder"):
        BatchWriter(tmp_path, items)
    w.close()
    BatchWriter(tmp_path, items).close()  # released
    assert (tmp_path / "summary.csv").exists() is False and not (tmp_path / ".partial").exists()
