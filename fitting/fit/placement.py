"""Where the body starts: the default camera and the body placed from the person's mask."""
from __future__ import annotations

import math

import torch

from dig_models.body import BodyModel
from fitting.camera import Camera
from fitting.fit.state import BodyParams


def default_camera(width: int, height: int) -> Camera:
    """Without CAMERA.json: square pixels, f = 1.2 × the longer side (≈ 45° across it), centred."""
    f = 1.2 * max(width, height)
    return Camera(f, f, width / 2, height / 2, width, height)


HEAD_HEIGHT = 0.23  # metres, chin to crown with hair: sizes a person whose body the photo cuts or hides


def initial_body(body: BodyModel, target: torch.Tensor, camera: Camera, init: dict | None = None,
                 cut_below: bool = False, facing_away: bool = False, head: torch.Tensor | None = None) -> BodyParams:
    """Upright and facing the camera, placed and sized from the person's bounding box
    (or ``init`` values where given): depth = f · 1.65 m / box height.

    When the person leaves the frame at the bottom (``cut_below``; not at the top), the box
    holds only the top of the body and would put it far too far away, so: with ``head``
    ((H, W) bool, the face and hair), when f · 0.23 m / head height is nearer than 1/1.5 of the
    box's depth, that is the depth; else when f · 0.5 m / box width (a trunk's width with the
    arms down) is that much nearer, that. Either way the head's top goes to the box's top. A
    body hidden inside the photo (behind a table) keeps the box's depth: there the silhouette
    says background below it.
    ``facing_away``: the body starts with its back to the camera."""
    person = target.sum(-1) > 0.5
    ys, xs = torch.nonzero(person, as_tuple=True)
    h_px = float(ys.max() - ys.min() + 1)
    cy_px, cx_px = float(ys.float().mean()), float(xs.float().mean())
    depth = camera.fy * 1.65 / max(h_px, 1.0)
    truncated = None
    if cut_below and head is not None and int(head.sum()) >= 16:
        hy = torch.nonzero(head.any(1)).flatten()
        head_depth = camera.fy * HEAD_HEIGHT / float(hy[-1] - hy[0] + 1)
        if head_depth < depth / 1.5:
            truncated = head_depth
    if truncated is None and cut_below:
        w_px = float(xs.max() - xs.min() + 1)
        if camera.fx * 0.5 / max(w_px, 1.0) < depth / 1.5:
            truncated = camera.fx * 0.5 / max(w_px, 1.0)
    if truncated is not None:
        depth = truncated
        cy_px = float(ys.min()) + 0.5 * camera.fy * 1.65 / depth
    transl = torch.tensor([[(cx_px - camera.cx) * depth / camera.fx, (cy_px - camera.cy) * depth / camera.fy, depth]])
    pose = torch.zeros(1, body.num_joints, 3)
    pose[0, 0] = torch.tensor([math.pi, 0.0, 0.0])  # y-up body frame → y-down camera, facing −z
    if facing_away:
        pose[0, 0] = torch.tensor([0.0, 0.0, math.pi])  # the same, turned half a turn about the vertical
    betas = torch.zeros(1, body.num_betas)
    for i, v in body.typical_phenotype_betas.items():
        betas[0, i] = v
    if init:
        if "betas" in init:
            betas = torch.as_tensor(init["betas"], dtype=torch.float32).reshape(1, -1)
        if "pose" in init:
            pose = torch.as_tensor(init["pose"], dtype=torch.float32).reshape(1, body.num_joints, 3)
        if "transl" in init:
            transl = torch.as_tensor(init["transl"], dtype=torch.float32).reshape(1, 3)
    return BodyParams(betas.clone(), pose.clone(), transl.clone(), torch.zeros(()))
