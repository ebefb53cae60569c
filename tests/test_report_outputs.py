"""The fit's pictures: loss.png (matplotlib)."""
from __future__ import annotations

import math

from PIL import Image

from fitting.plots import SIZE_PX, loss_terms, stage_spans, write_loss_png
from fitting.report import class_colours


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
