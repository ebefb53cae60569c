"""Label conventions and the input readers of `dig fit`."""
import json

import numpy as np
import pytest
from PIL import Image

from fitting.camera import load_camera
from fitting.inputs import load_body_init, load_keypoints, load_label_map, load_photo, select_person
from fitting.labels import BODY, LOWER, UNKNOWN, UPPER, mapping_table, to_dig_labels


def test_mapping_tables():
    cihp = mapping_table("cihp")
    assert cihp[0] == 0 and cihp[5] == UPPER and cihp[7] == UPPER and cihp[6] == UPPER
    assert cihp[9] == LOWER and cihp[12] == LOWER
    assert all(cihp[i] == BODY for i in (8, 10, 13, 14, 15, 16, 17, 18, 19))
    assert all(cihp[i] == UNKNOWN for i in (1, 2, 3, 4, 11))  # hat, hair, glove, sunglasses, scarf
    assert np.array_equal(mapping_table("lip"), cihp)
    atr = mapping_table("atr")
    assert len(atr) == 18 and atr[4] == UPPER and atr[5] == LOWER and atr[6] == LOWER and atr[7] == UPPER
    assert atr[8] == UNKNOWN and atr[16] == UNKNOWN and atr[11] == BODY  # belt, bag; face
    assert list(mapping_table("simple")) == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="Unknown label convention"):
        mapping_table("pascal")
    with pytest.raises(ValueError, match="outside the 'atr'"):
        to_dig_labels(np.array([[0, 19]]), "atr", "x.png")


def test_label_map_formats(tmp_path):
    lab = np.zeros((8, 8), np.uint8)
    lab[2:6, 2:6] = 5
    lab[6:, 2:6] = 9
    lab[0, 0] = 13
    p = tmp_path / "palette.png"
    im = Image.fromarray(lab, mode="P")
    im.putpalette([v for i in range(256) for v in (i * 7 % 256, i * 13 % 256, i * 29 % 256)])
    im.save(p)
    dig = load_label_map(p, "cihp")
    assert (dig == UPPER).sum() == 16 and (dig == LOWER).sum() == 8 and dig[0, 0] == BODY
    grey_rgb = tmp_path / "grey_rgb.png"
    Image.fromarray(np.repeat(lab[..., None], 3, -1)).save(grey_rgb)
    assert np.array_equal(load_label_map(grey_rgb, "cihp"), dig)
    colour = tmp_path / "colour.png"
    Image.fromarray((np.random.default_rng(0).random((8, 8, 3)) * 255).astype(np.uint8)).save(colour)
    with pytest.raises(ValueError, match=r"colour \(\d+, \d+, \d+\) at pixel .* is not in the .cihp. VOC palette"):
        load_label_map(colour)
    trunc = tmp_path / "trunc.png"
    trunc.write_bytes(p.read_bytes()[:40])
    with pytest.raises(ValueError, match="unreadable or truncated"):
        load_label_map(trunc)
    with pytest.raises(FileNotFoundError, match="not found"):
        load_label_map(tmp_path / "none.png")
    with pytest.raises(ValueError, match="photo is 4x4"):
        Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(tmp_path / "photo.png")
        load_photo(tmp_path / "photo.png", (8, 8))


def test_person_selection_and_empty_person():
    lab = np.zeros((10, 10), np.uint8)
    lab[:, :5] = 1
    lab[:, 5:] = 2
    inst = np.zeros((10, 10), np.int64)
    inst[:, :5] = 1
    inst[:, 5:7] = 2
    assert (select_person(lab, inst, None, "s") > 0).sum() == 50  # largest person
    assert (select_person(lab, inst, 2, "s") == 2).sum() == 20
    with pytest.raises(ValueError, match="person 3 is not in the instance map"):
        select_person(lab, inst, 3, "s")
    with pytest.raises(ValueError, match="person is empty"):
        select_person(np.zeros((10, 10), np.uint8), None, None, "s.png")


def test_keypoints_camera_and_body_init(tmp_path):
    a = np.zeros((25, 3))
    a[:, :2] = 5.0
    a[:, 2] = 0.8
    b = a.copy()
    b[:, :2] = 50.0
    kp = tmp_path / "kp.json"
    kp.write_text(json.dumps({"people": [{"pose_keypoints_2d": a.ravel().tolist()}, {"pose_keypoints_2d": b.ravel().tolist()}]}))
    mask = np.zeros((64, 64), bool)
    mask[40:60, 40:60] = True
    k = load_keypoints(kp, mask)
    assert k.xy.shape == (25, 2) and np.allclose(k.xy, 50.0) and "Hips" in k.joints
    assert k.joints[0] == "nose" and k.joints[-1] == "right_heel"  # BODY_25 0 and 24: surface landmarks
    coco = a[[0, 1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18]].copy()  # OpenPose's COCO-18
    coco[8, :2] = (3.0, 4.0)  # RHip
    kp.write_text(json.dumps({"people": [{"pose_keypoints_2d": coco.ravel().tolist()}]}))
    k = load_keypoints(kp)
    assert len(k.joints) == 18 and "Hips" not in k.joints and "right_heel" not in k.joints  # no MidHip, no feet
    assert np.allclose(k.xy[k.joints.index("RightUpLeg")], (3.0, 4.0)) and k.joints[-1] == "left_ear"
    kp.write_text(json.dumps({"people": [{"pose_keypoints_2d": a[:15].ravel().tolist()}]}))  # MPI-15
    with pytest.raises(ValueError, match="BODY_25.*or COCO.*got 15"):
        load_keypoints(kp)
    kp.write_text('{"people": []}')
    with pytest.raises(ValueError, match="no people"):
        load_keypoints(kp)
    kp.write_text("not json")
    with pytest.raises(ValueError, match="not an OpenPose keypoint file"):
        load_keypoints(kp)
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"fx": 100, "fy": 100, "cx": 32, "cy": 32, "width": 64}))
    with pytest.raises(ValueError, match="lacks height"):
        load_camera(cam)
    cam.write_text(json.dumps({"fx": -1, "fy": 100, "cx": 32, "cy": 32, "width": 64, "height": 64}))
    with pytest.raises(ValueError, match="fx must be a positive"):
        load_camera(cam)
    init = tmp_path / "init.json"
    init.write_text(json.dumps({"betas": [0.0] * 5 + [float("nan")]}))
    with pytest.raises(ValueError, match="betas contains NaN"):
        load_body_init(init)
    init.write_text(json.dumps({"body": {"transl": [0, 0, 3], "pose": [[0, 0, 0]] * 31}}))
    d = load_body_init(init)
    assert d["transl"].tolist() == [0, 0, 3] and d["pose"].shape == (31, 3)


def test_a_truncated_header_names_the_file(tmp_path):
    bad = tmp_path / "seg.png"
    bad.write_bytes(b"P6\n")  # PIL raises ValueError for this header, not OSError
    with pytest.raises(ValueError, match=r"seg\.png: unreadable or truncated label map"):
        load_label_map(bad)
