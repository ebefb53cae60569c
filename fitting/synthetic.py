"""Synthetic fitting inputs from draped data: CIHP label maps, cameras, OpenPose keypoints.

A frame of a draped sequence (body β, θ, t and the garment's simulated vertices) is placed
in front of a camera (a half turn about x turns the body's y-up frame into the camera's
y-down one, facing the camera) and rendered with the high-spp path of the mask renderer.
Body faces get the CIHP label of their body part (from the dominant skinning joint);
upper garments are ``upper-clothes`` (5), lower ones ``pants`` (9).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import roma
import torch

from dig_models.body import BodyModel, BodyOutput
from fitting.camera import Camera
from fitting.inputs import BODY25_POINTS
from fitting.render import MaskRenderer, MeshInput

CIHP_UPPER, CIHP_PANTS = 5, 9
# CIHP label of the body part each cmu_mb joint drives (the person's own left/right)
CIHP_PART_OF_JOINT = {
    "Head": 13, "Neck1": 13, "Neck": 10,
    "LeftArm": 14, "LeftForeArm": 14, "LeftHand": 14, "LThumb": 14, "LeftFingerBase": 14, "LeftHandFinger1": 14,
    "RightArm": 15, "RightForeArm": 15, "RightHand": 15, "RThumb": 15, "RightFingerBase": 15, "RightHandFinger1": 15,
    "LeftUpLeg": 16, "LeftLeg": 16, "RightUpLeg": 17, "RightLeg": 17,
    "LeftFoot": 18, "LeftToeBase": 18, "RightFoot": 19, "RightToeBase": 19,
}
TORSO_SKIN = 10
CAMERA_FLIP = (math.pi, 0.0, 0.0)  # rotvec: body y-up frame → camera y-down, facing the camera


@dataclass
class SyntheticFrame:
    """A rendered frame: label map (H, W) CIHP ids, its camera, keypoints, and the ground truth
    in the camera frame (body vertices, garment vertices and faces, body parameters)."""

    labels: np.ndarray
    camera: Camera
    keypoints: dict
    body_vertices: torch.Tensor
    garments: dict[str, tuple[torch.Tensor, torch.Tensor]]
    betas: torch.Tensor
    pose: torch.Tensor
    transl: torch.Tensor


def camera_rotation(yaw: float = 0.0, dtype=torch.float32) -> torch.Tensor:
    """(3, 3) world (the body model's y-up frame) → camera: the body turned by ``yaw`` radians
    about its vertical, then the half turn about x that makes it face the camera."""
    return (roma.rotvec_to_rotmat(torch.tensor(CAMERA_FLIP, dtype=dtype))
            @ roma.rotvec_to_rotmat(torch.tensor([0.0, yaw, 0.0], dtype=dtype)))


def to_camera_frame(pose: torch.Tensor, transl: torch.Tensor, distance: float,
                    offset: tuple[float, float] = (0.0, 0.0),
                    yaw: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Body parameters placing the body ``distance`` metres in front of the camera (shifted by
    ``offset`` in camera x, y; turned by ``yaw`` about its vertical), and the rigid map (R, t)
    applied to world points: p_cam = R p + t."""
    r = camera_rotation(yaw, pose.dtype)
    t = torch.tensor([offset[0], offset[1], distance], dtype=pose.dtype)
    new_pose = pose.clone()
    new_pose[:, 0] = roma.rotmat_to_rotvec(r @ roma.rotvec_to_rotmat(pose[:, 0]))
    return new_pose, transl @ r.T + t, r, t


def body_part_labels(body: BodyModel) -> torch.Tensor:
    """(F,) CIHP label of each body face, from its vertices' dominant joints."""
    dominant = body.skinning_weights.argmax(1)
    table = torch.full((body.num_joints,), TORSO_SKIN, dtype=torch.int64)
    for j, name in enumerate(body.joint_names):
        table[j] = CIHP_PART_OF_JOINT.get(name, TORSO_SKIN)
    lab = table[dominant][body.faces]           # (F, 3)
    return torch.mode(lab, dim=1).values


def render_label_map(renderer: MaskRenderer, body: BodyModel, body_vertices: torch.Tensor,
                     garments: dict[str, tuple[torch.Tensor, torch.Tensor]], spp: int = 64) -> np.ndarray:
    """(H, W) uint8 CIHP label map of a body and its garments (camera frame)."""
    parts = body_part_labels(body)
    meshes = [MeshInput(body_vertices, body.faces[parts == p], int(p)) for p in torch.unique(parts)]
    for name, (v, f) in garments.items():
        # two-sided: the inside of single-sheet cloth, seen through a collar or a trouser leg,
        # is garment in a segmentation, not a hole (2.2 % of its pixels on average: fitting/render.py)
        meshes.append(MeshInput(v, f, CIHP_UPPER if name == "upper" else CIHP_PANTS, two_sided=True))
    img = renderer.render_target(meshes, spp=spp)      # (H, W, 20)
    cover = img.sum(-1)
    lab = img.argmax(-1).to(torch.uint8)
    lab[cover < 0.5] = 0
    return lab.numpy()


def openpose_json(out: BodyOutput, body: BodyModel, camera: Camera, confidence: float = 0.9) -> dict:
    """BODY_25 keypoints of the body's joints and surface landmarks (those DIG maps; the rest
    are zero). Joints are always given, as a detector guesses hidden joints from the limbs; a
    landmark (nose, eye, ear, toe, heel) only when the camera sees some of the skin it is
    regressed from, else confidence 0 (OpenPose drops a face turned away)."""
    kp = np.zeros((25, 3))
    names = [(i, n) for i, n in BODY25_POINTS.items() if body.has_point(n)]
    uv = camera.project(body.points(out, [n for _, n in names])[0]).detach().numpy()
    seen = _landmarks_seen(out, body)
    for (i, name), p in zip(names, uv):
        kp[i, :2] = p
        kp[i, 2] = confidence if seen.get(name, True) else 0.0
    return {"version": 1.3, "people": [{"person_id": [-1], "pose_keypoints_2d": kp.ravel().round(3).tolist()}]}


def _landmarks_seen(out: BodyOutput, body: BodyModel) -> dict[str, bool]:
    """{landmark: whether a vertex it is regressed from faces the camera (at the origin) unhidden}."""
    if not body.landmark_names:
        return {}
    from dig_models.geometry.mesh_queries import MeshQuery

    v = out.vertices[0].detach().cpu().double().numpy()
    q = MeshQuery(v, body.faces.cpu().numpy(), winding_number=False)
    w = body.landmark_weights.detach().cpu().numpy()
    used = np.flatnonzero((w > 0).any(0))
    # a vertex nudged 2 mm towards the camera is seen when no triangle lies between it and the camera
    p = v[used] * (1.0 - 0.002 / np.linalg.norm(v[used], axis=1, keepdims=True))
    visible = np.zeros(len(v), bool)
    visible[used] = ~q.occluded(p, gap=1e-4)
    return {n: bool(visible[w[k] > 0].any()) for k, n in enumerate(body.landmark_names)}


def render_frame(body: BodyModel, betas: torch.Tensor, pose: torch.Tensor, transl: torch.Tensor,
                 garments_world: dict[str, tuple[np.ndarray, np.ndarray]], camera: Camera,
                 distance: float | None = None, spp: int = 64, fill: float = 0.85, yaw: float = 0.0) -> SyntheticFrame:
    """Render one draped frame (world = the body model's frame) as fitting input, the person
    turned by ``yaw`` radians about the vertical from facing the camera.

    ``distance`` None frames the person: centred, its bounding box (body and garments) filling
    ``fill`` of the image's height or width, whichever binds first."""
    offset = (0.0, 0.0)
    if distance is None:
        r0 = camera_rotation(yaw)
        with torch.no_grad():
            pts = [body(betas.float(), pose.float(), transl.float()).vertices[0]]
        pts += [torch.as_tensor(v, dtype=torch.float32) for v, _ in garments_world.values()]
        p = torch.cat(pts) @ r0.T
        lo, hi = p.min(0).values, p.max(0).values
        c = 0.5 * (lo + hi)
        depth = float((hi - lo)[2]) / 2  # the near side is closer than the centre
        distance = depth + max(camera.fy * float(hi[1] - lo[1]) / (fill * camera.height),
                               camera.fx * float(hi[0] - lo[0]) / (fill * camera.width))
        offset = (float(-c[0]) + (camera.cx - camera.width / 2) * distance / camera.fx,
                  float(-c[1]) + (camera.cy - camera.height / 2) * distance / camera.fy)
    pose_c, transl_c, r, t = to_camera_frame(pose.float(), transl.float(), distance, offset, yaw)
    with torch.no_grad():
        out = body(betas.float(), pose_c, transl_c)
    garments = {k: (torch.as_tensor(v, dtype=torch.float32) @ r.T + t, torch.as_tensor(f, dtype=torch.int64))
                for k, (v, f) in garments_world.items()}
    renderer = MaskRenderer(camera, num_classes=20, spp=4)
    labels = render_label_map(renderer, body, out.vertices[0], garments, spp)
    return SyntheticFrame(labels, camera, openpose_json(out, body, camera), out.vertices[0], garments,
                          betas.float(), pose_c, transl_c)


def save_frame(frame: SyntheticFrame, folder: str | Path) -> None:
    """Write ``seg.png`` (CIHP ids), ``camera.json``, ``keypoints.json`` and ``truth.npz``."""
    from PIL import Image

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(frame.labels).save(folder / "seg.png")
    (folder / "camera.json").write_text(json.dumps(frame.camera.to_dict(), indent=2))
    (folder / "keypoints.json").write_text(json.dumps(frame.keypoints))
    truth = {"body_vertices": frame.body_vertices.numpy(), "betas": frame.betas.numpy(),
             "pose": frame.pose.numpy(), "transl": frame.transl.numpy()}
    for k, (v, f) in frame.garments.items():
        truth[f"{k}_vertices"] = v.numpy()
        truth[f"{k}_faces"] = f.numpy()
    np.savez_compressed(folder / "truth.npz", **truth)


def make_example(data: str | Path, sequence: str, frame: int, out: str | Path, resolution: int = 256,
                 distance: float | None = None, add_garment: str | None = None) -> SyntheticFrame:
    """Render frame ``frame`` of ``data/sequence`` into ``out`` as a `dig fit` input.

    ``add_garment`` names a second sequence of the other garment class whose canonical
    template is put on the same body with closest-body-vertex skinning (not simulated), so
    that one image shows both an upper and a lower garment.
    """
    from data.formats.sequence import load_sequence
    from dig_models.body import load_body_model
    from dig_models.skinning import closest_vertex_skinning

    folder = Path(data) / sequence
    if not (folder / "DONE").exists():
        raise FileNotFoundError(f"{folder}: no finished sequence here")
    seq = load_sequence(folder)
    n = seq.num_frames
    if not -n <= frame < n:
        raise ValueError(f"{folder}: frame {frame} outside 0..{n - 1}")
    f = seq.frames
    sl = slice(frame % n, frame % n + 1)
    camera = Camera(2.0 * resolution, 2.0 * resolution, resolution / 2, resolution / 2, resolution, resolution)
    body = load_body_model("anny")
    betas, pose, transl = (torch.as_tensor(f[k][sl]).float() for k in ("betas", "pose", "transl"))
    garments = {seq.garment["class"]: (f["garment_vertices"][frame % n], seq.template_faces)}
    if add_garment:
        other_dir = Path(data) / add_garment
        if not (other_dir / "DONE").exists():
            raise FileNotFoundError(f"{other_dir}: no finished sequence here")
        other = load_sequence(other_dir)
        if other.garment["class"] in garments:
            raise ValueError(f"{other_dir}: --add-garment needs the other garment class than {seq.garment['class']}")
        with torch.no_grad():
            v = closest_vertex_skinning(body, torch.as_tensor(other.template_vertices).float(), betas,
                                        body(betas, pose, transl))[0]
        garments[other.garment["class"]] = (v.numpy(), other.template_faces)
    fr = render_frame(body, betas, pose, transl, garments, camera, distance)
    save_frame(fr, out)
    (Path(out) / "source.json").write_text(json.dumps(
        {"command": f"dig example --data {data} --sequence {sequence} --frame {frame} --out {out} "
                    f"--resolution {resolution}" + (f" --add-garment {add_garment}" if add_garment else ""),
         "garments": sorted(garments), "family": seq.garment.get("family")},
        indent=2))
    return fr

