"""The fit's pictures and scenes: loss.png (matplotlib), fit.glb / canonical.glb (trimesh), written
from a hand-made FitResult (no fit is run); the progress lines of `dig fit` and `dig batch` off a
terminal."""
from __future__ import annotations

import io
import json
import math
import re
import struct

import numpy as np
import pytest
import torch
from PIL import Image

from fitting.camera import Camera
from fitting.fit.state import BodyParams, FitResult, GarmentState
from fitting.plots import SIZE_PX, loss_terms, stage_spans, write_loss_png
from fitting.report import class_colours, write_outputs

CAM = Camera(90.0, 80.0, 33.0, 30.0, 64, 48)  # fx != fy, off-centre principal point, not square


def fake_history(n=(5, 8, 6)) -> list[dict]:
    hist = []
    for s, k in enumerate(n):
        for i in range(k):
            t = {"silhouette": 0.5 * math.exp(-i / 5) + 0.05, "keypoints": 0.2 / (i + 1),
                 "pose_prior": 0.0 if s == 0 else 0.1}
            if s == 2:
                t.update(iou=0.3 + 0.01 * i, latent_upper=0.0)
            t.update(stage=s, iteration=len(hist), total=sum(t.values()))
            hist.append(t)
    return hist


IOU_PER_STAGE = {"global": {"body": 0.3, "upper": 0.0, "person": 0.6},
                 "body": {"body": 0.5, "upper": 0.1, "person": 0.7},
                 "garments": {"body": 0.6, "upper": 0.8, "person": 0.8}}


def box(centre, half) -> tuple[torch.Tensor, torch.Tensor]:
    """A closed box mesh (8 vertices, 12 triangles)."""
    c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float32) * half + centre
    f = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4],
         [1, 5, 7], [1, 7, 3]]
    return torch.from_numpy(c), torch.tensor(f)


def fake_result() -> FitResult:
    body_v, body_f = box([0.0, 0.0, 3.0], 0.4)
    canon_v, canon_f = box([0.0, 0.2, 0.0], 0.3)
    canon_v = torch.cat([canon_v, torch.tensor([[0.0, 0.0, 0.0]])])  # an unused vertex: counts must still match
    upper = GarmentState(model=None, z=torch.zeros(4), vertices=canon_v, faces=canon_f)
    masks = torch.zeros(CAM.height, CAM.width, 3)
    masks[10:30, 20:40, 0] = 1
    return FitResult(body=BodyParams(torch.zeros(1, 2), torch.zeros(1, 3, 3), torch.zeros(1, 3), torch.zeros(())),
                     garments={"upper": upper}, body_vertices=body_v, garment_vertices={"upper": canon_v + 0.01},
                     camera=CAM, masks=masks, target=masks.clone(), iou={"body": 1.0, "upper": 0.5},
                     history=fake_history(), stage_iou=IOU_PER_STAGE)


def test_loss_png_has_its_size_and_stays_small(tmp_path):
    p = tmp_path / "loss.png"
    write_loss_png(p, fake_history(), IOU_PER_STAGE, class_colours())
    assert Image.open(p).size == SIZE_PX and p.stat().st_size < 300_000
    write_loss_png(p, [], None)  # no iterations, no IoU panel: still a picture
    assert Image.open(p).size == SIZE_PX


def test_loss_terms_and_stage_spans():
    h = fake_history((2, 3, 1))
    assert loss_terms(h)[0] == "total" and set(loss_terms(h)) == {"total", "silhouette", "keypoints", "pose_prior",
                                                                 "iou", "latent_upper"}
    assert stage_spans(h) == [("global", 0, 2), ("body", 2, 5), ("garments", 5, 6)]


def obj_vertices(path) -> int:
    return sum(line.startswith("v ") for line in path.read_text().splitlines())


def glb_json(path) -> dict:
    raw = path.read_bytes()
    assert raw[:4] == b"glTF"
    n = struct.unpack("<I", raw[12:16])[0]
    return json.loads(raw[20:20 + n])


def test_fit_glb_holds_one_node_per_class_and_the_camera(tmp_path):
    import trimesh

    out = tmp_path / "out"
    write_outputs(out, fake_result(), "anny", box([0, 0, 0], 1)[1], {}, {}, None, (CAM.width, CAM.height))
    assert {"fit.glb", "canonical.glb", "loss.png", "body.obj", "upper.obj", "upper_canonical.obj"} <= {
        p.name for p in out.iterdir()}
    scene = trimesh.load(out / "fit.glb")
    assert isinstance(scene, trimesh.Scene) and set(scene.geometry) == {"body", "upper"}
    for name in ("body", "upper"):
        assert len(scene.geometry[name].vertices) == obj_vertices(out / f"{name}.obj")
    assert scene.camera is not None
    yfov = 2 * math.atan(CAM.height / (2 * CAM.fy))
    assert math.radians(scene.camera.fov[1]) == pytest.approx(yfov)
    tree = glb_json(out / "fit.glb")
    assert tree["cameras"][0]["perspective"]["aspectRatio"] == pytest.approx(CAM.width / CAM.height)
    assert tree["cameras"][0]["perspective"]["yfov"] == pytest.approx(yfov)
    # the meshes sit under a root turned 180° about x (OpenCV's y down, z forward to glTF's y up, z back)
    root = next(n for n in tree["nodes"] if n.get("name") == "camera_frame")
    assert np.allclose(np.array(root["matrix"]).reshape(4, 4), np.diag([1, -1, -1, 1]))
    assert {tree["nodes"][i]["name"] for i in root["children"]} == {"body", "upper"}
    colours = {m["name"]: np.array(m["pbrMetallicRoughness"]["baseColorFactor"][:3]) * 255 for m in tree["materials"]}
    for name in ("body", "upper"):
        assert np.allclose(colours[name], class_colours()[name], atol=0.5)
    # a viewer's world: the body at +3 m along OpenCV's z is 3 m in front of the glTF camera (−z)
    world = scene.dump(concatenate=False)
    body = next(m for m in world if m.metadata.get("name") == "body" or len(m.vertices) == 8)
    assert body.vertices[:, 2].mean() == pytest.approx(-3.0, abs=1e-5)

    canon = trimesh.load(out / "canonical.glb")
    assert set(canon.geometry) == {"upper"}
    assert len(canon.geometry["upper"].vertices) == obj_vertices(out / "upper_canonical.obj") == 9


class FakeTTY(io.StringIO):
    def isatty(self):
        return True


def feed(reporter, runs):
    """Calls the way Fitter.run makes them: ``runs`` = [(stage, n, iterations run)]."""
    for stage, n, k in runs:
        for i in range(k):
            reporter(stage, i, n, {"total": 1.0 / (i + 1)})
    reporter.close()


# pose_space='best': the body stage twice, the second branch's garment probe cut short at 2 of 4
RUNS = [("global", 3, 3), ("body", 4, 4), ("body", 4, 4), ("garments", 4, 2), ("garments", 4, 4)]


def test_fit_progress_off_a_terminal_is_one_line_per_stage():
    from fitting.fit_command import FitProgress

    out = io.StringIO()
    feed(FitProgress(17, stream=out), RUNS)
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert [line.split(",")[0] for line in lines] == ["fit: global 3 iterations", "fit: body 4 iterations",
                                                      "fit: body 4 iterations", "fit: garments 2 iterations",
                                                      "fit: garments 4 iterations"]
    assert re.fullmatch(r"fit: global 3 iterations, loss 0\.333, \d+\.\d s", lines[0])
    quiet = io.StringIO()
    feed(FitProgress(17, enabled=False, stream=quiet), RUNS)
    assert quiet.getvalue() == ""


def test_fit_progress_on_a_terminal_is_a_bar():
    from fitting.fit_command import FitProgress

    tty = FakeTTY()
    feed(FitProgress(17, stream=tty), RUNS)
    assert "\r" in tty.getvalue() and "iterations, loss" not in tty.getvalue()


def test_batch_progress_off_a_terminal_is_one_line_per_item():
    from fitting.batch import BatchProgress

    out = io.StringIO()
    bar = BatchProgress(3, stream=out)
    for k, msg in enumerate(["a: ok, IoU body 0.900 (1.0 s)", "b: FAILED: no", "c: ok, IoU body 0.800 (2.0 s)"]):
        bar.item(msg, k, 0)
    bar.close()
    assert "\r" not in out.getvalue()
    assert out.getvalue().splitlines() == ["batch: [1/3] a: ok, IoU body 0.900 (1.0 s)", "batch: [2/3] b: FAILED: no",
                                           "batch: [3/3] c: ok, IoU body 0.800 (2.0 s)"]


def test_batch_gallery_worst_first_with_failures(tmp_path):
    import cv2

    from fitting.gallery import THUMB_PX, write_gallery

    out = tmp_path / "batch"
    for name, v in (("good", 200), ("bad", 50), ("no pic", 0)):
        (out / name).mkdir(parents=True)
    for name, v in (("good", 200), ("bad", 50)):
        cv2.imwrite(str(out / name / "overlay.png"), np.full((600, 400, 3), v, np.uint8))
    rows = [{"item": "good", "status": "ok", "iou": {"body": 0.9, "upper": 0.8}, "seconds": 12.5},
            {"item": "broken<1>", "status": "failed", "iou": {}, "seconds": 0.0, "error": "seg.png: label map not found"},
            {"item": "bad", "status": "ok", "iou": {"body": 0.4, "upper": 0.2}, "seconds": 30.0},
            {"item": "no pic", "status": "ok", "iou": {"body": 0.95}, "seconds": 1.0},
            {"item": "later", "status": "pending", "iou": {}, "seconds": None}]
    write_gallery(out, rows)
    page = (out / "index.html").read_text()
    assert page.index(">bad<") < page.index(">good<") < page.index(">no pic<")  # lowest mean IoU first
    assert "broken&lt;1&gt;" in page and "seg.png: label map not found" in page and "later" in page
    assert "mean IoU 0.300" in page and "body 0.400 upper 0.200" in page and "30.0 s" in page
    assert "<script" not in page and "http" not in page  # opens from disk, nothing fetched
    assert 'src="gallery/bad.jpg"' in page and 'href="no%20pic/overlay.png"' not in page
    thumb = cv2.imread(str(out / "gallery" / "bad.jpg"))
    assert thumb.shape[:2] == (THUMB_PX, round(400 * THUMB_PX / 600))
    assert not (out / "gallery" / "no pic.jpg").exists() and "no overlay" in page
    assert not list(out.glob(".*tmp*"))  # written atomically, no leftovers
