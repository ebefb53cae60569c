"""Synthetic fitting inputs: camera placement, CIHP label maps, keypoints."""
import math

import numpy as np
import pytest
import torch

from fitting.camera import Camera
from fitting.inputs import load_keypoints
from fitting.labels import LOWER, UPPER, to_dig_labels
from fitting.synthetic import CIHP_UPPER, body_part_labels, render_frame, to_camera_frame


def test_camera_placement_is_a_rigid_map(anny_body):
    g = torch.Generator().manual_seed(0)
    pose = 0.2 * torch.randn(1, 31, 3, generator=g)
    transl = torch.tensor([[0.1, -0.2, 0.3]])
    pose_c, transl_c, r, t = to_camera_frame(pose, transl, 2.5)
    world = anny_body(None, pose, transl).vertices[0]
    cam = anny_body(None, pose_c, transl_c).vertices[0]
    assert torch.allclose(world @ r.T + t, cam, atol=1e-5)
    assert cam[:, 2].min() > 1.5  # in front of the camera
    head, feet = cam[:, 1].min(), cam[:, 1].max()
    assert head < 0 < feet  # upright: head at the top of the image (y down)
    zero = torch.zeros(1, 31, 3)
    for yaw in (0.0, 0.6, -1.0):  # turned about the vertical: the pelvis' forward axis heads `yaw` off the camera's −z
        pose_c, transl_c, r, t = to_camera_frame(zero, transl, 2.5, yaw=yaw)
        f = anny_body(None, pose_c, transl_c).transforms[0, 0, :3, :3][:, 2]
        assert abs(f[1]) < 1e-6 and math.atan2(float(f[0]), float(-f[2])) == pytest.approx(yaw, abs=1e-5)
        assert torch.allclose(anny_body(None, zero, transl).vertices[0] @ r.T + t,
                              anny_body(None, pose_c, transl_c).vertices[0], atol=1e-5)


def test_label_map_and_keypoints(anny_body, tmp_path):
    body = anny_body
    parts = body_part_labels(body)
    assert set(parts.unique().tolist()) <= {10, 13, 14, 15, 16, 17, 18, 19} and (parts == 13).any()
    # a "shirt": the torso faces of the canonical body pushed 2 cm out along the normals
    import trimesh

    c = body().canonical_vertices[0]
    m = trimesh.Trimesh(c.numpy(), body.faces.numpy(), process=False)
    torso = body.faces[parts == 10]
    shirt_v = (c + 0.02 * torch.as_tensor(m.vertex_normals, dtype=torch.float32)).numpy()
    cam = Camera(180.0, 180.0, 64.0, 64.0, 128, 128)  # the whole body fits the image
    fr = render_frame(body, torch.zeros(1, 6), torch.zeros(1, 31, 3), torch.zeros(1, 3),
                      {"upper": (shirt_v, torso.numpy())}, cam, distance=2.8, spp=16)
    lab = fr.labels
    assert lab.shape == (128, 128) and (lab == CIHP_UPPER).sum() > 300
    dig = to_dig_labels(lab, "cihp")
    assert (dig == UPPER).sum() == (lab == CIHP_UPPER).sum() and (dig == LOWER).sum() == 0
    assert (lab == 13).sum() > 20  # the face is visible above the shirt
    import json

    p = tmp_path / "kp.json"
    p.write_text(json.dumps(fr.keypoints))
    kp = load_keypoints(p, lab > 0)
    xy = np.round(kp.xy).astype(int)
    inside = [(lab[y, x] > 0) for x, y in xy if 0 <= x < 128 and 0 <= y < 128]
    assert len(inside) == 25 and np.mean(inside) > 0.8  # joints and landmarks project onto the person
    assert (kp.confidence > 0).all()  # facing the camera: the face and the feet are seen
    names = list(kp.joints)
    nose, r_eye, l_eye = (xy[names.index(n)] for n in ("nose", "right_eye", "left_eye"))
    assert lab[nose[1], nose[0]] == 13 and r_eye[0] < nose[0] < l_eye[0]  # on the face; person's right on image left


def test_landmarks_turned_away_are_not_given(anny_body):
    from fitting.synthetic import openpose_json

    pose = torch.zeros(1, 31, 3)
    pose[0, 0] = torch.tensor([torch.pi, 0.0, 0.0])  # upright in the camera frame, facing it
    cam = Camera(300.0, 300.0, 64.0, 64.0, 128, 128)
    for yaw, face_seen in ((0.0, True), (torch.pi, False)):
        turn = torch.tensor([[0.0, float(yaw), 0.0]])
        import roma

        p = pose.clone()
        p[0, 0] = roma.rotmat_to_rotvec(roma.rotvec_to_rotmat(pose[0, 0]) @ roma.rotvec_to_rotmat(turn[0]))
        out = anny_body(pose=p, transl=torch.tensor([[0.0, 0.0, 4.0]]))
        kp = np.asarray(openpose_json(out, anny_body, cam)["people"][0]["pose_keypoints_2d"]).reshape(25, 3)
        assert (kp[[0, 15, 16], 2] > 0).all() == face_seen and (kp[[0, 15, 16], 2] == 0).all() != face_seen
        assert (kp[[1, 2, 5, 8], 2] > 0).all()  # joints are always given


def test_auto_framing_keeps_an_adult_in_the_image(anny_body):
    # distance=None centres the person and fits its box to 85 % of the image (a fixed 2.8 m cut
    # an adult's head and feet off at f = 2 × width)
    body = anny_body
    cam = Camera(256.0, 256.0, 64.0, 64.0, 128, 128)
    betas = torch.tensor([[0.0, 1.1, 0.0, 0.5, 1.0, 0.0]])  # a tall adult
    fr = render_frame(body, betas, torch.zeros(1, 31, 3), torch.zeros(1, 3), {}, cam, spp=4)
    ys, xs = np.nonzero(fr.labels > 0)
    assert ys.min() > 0 and ys.max() < 127 and xs.min() > 0 and xs.max() < 127  # nothing cut off
    assert 0.75 * 128 < ys.max() - ys.min() + 1 <= 0.9 * 128  # fills ~85 % of the height
    assert abs(0.5 * (ys.min() + ys.max()) - 64) < 4  # centred
