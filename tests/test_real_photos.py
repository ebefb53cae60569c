"""Real-photo inputs: the crop camera, unknown pixels, people cut by the border, several people
without an instance map, parsers' colour label maps, and `dig eval real` end to end."""
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from fitting.camera import Camera
from fitting.crop import person_crop
from fitting.labels import BODY, LOWER, UNKNOWN, UPPER, decode_palette_colours, to_dig_labels, voc_palette

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "tshirt_trousers"


def test_crop_camera_maps_photo_pixels_to_crop_pixels():
    """A mesh projected through the photo's camera and mapped into the resampled crop lands where
    the crop's camera projects it, within 0.01 px; the inverse gives the photo's camera back."""
    full = Camera(610.0, 590.0, 251.3, 377.9, 500, 752)
    crop = person_crop(np.pad(np.ones((300, 120), np.uint8), ((200, 252), (150, 230))), margin=0.1)
    assert (crop.x0, crop.y0, crop.width, crop.height) == (120, 170, 180, 360)
    sw, sh = 128, 256
    cam = crop.camera(full).resized(sw, sh)
    pts = torch.tensor(np.random.default_rng(0).uniform([-0.5, -0.9, 2.5], [0.5, 0.9, 4.0], (500, 3)),
                       dtype=torch.float64)
    via_photo = crop.to_crop_pixels(full.project(pts).numpy(), sw, sh)
    assert np.abs(via_photo - cam.project(pts).numpy()).max() < 0.01
    back = crop.full_camera(cam, 500, 752)
    assert np.allclose([back.fx, back.fy, back.cx, back.cy], [full.fx, full.fy, full.cx, full.cy], atol=1e-9)


def test_crop_outside_the_photo_is_unknown_and_pastes_back():
    lab = np.zeros((40, 30), np.uint8)
    lab[5:40, 10:20] = BODY  # the person leaves the frame at the bottom
    crop = person_crop(lab, margin=0.2)
    window = crop.labels(lab)
    assert window.shape == (crop.height, crop.width)
    below = window[-(crop.y0 + crop.height - 40):]
    assert (below == UNKNOWN).all()
    assert (window == BODY).sum() == (lab == BODY).sum()
    pasted = crop.paste(window.astype(np.float32)[..., None], 30, 40, interpolation="nearest")[..., 0]
    assert np.array_equal(pasted == BODY, lab == BODY)


def test_unknown_labels_per_convention():
    cihp = np.array([[0, 1, 2, 3, 4, 5, 6, 7, 9, 11, 12, 13, 19]])
    assert to_dig_labels(cihp, "cihp").tolist() == [[0, UNKNOWN, UNKNOWN, UNKNOWN, UNKNOWN, UPPER, UPPER, UPPER,
                                                     LOWER, UNKNOWN, LOWER, BODY, BODY]]
    atr = np.array([[1, 2, 3, 8, 16, 17, 11, 4, 5]])
    assert to_dig_labels(atr, "atr").tolist() == [[UNKNOWN] * 6 + [BODY, UPPER, LOWER]]
    simple = np.array([[0, 1, 2, 3, 255]])
    assert to_dig_labels(simple, "simple").tolist() == [[0, BODY, UPPER, LOWER, UNKNOWN]]


def test_unknown_pixels_change_no_gradient(anny_body):
    """With unknown pixels, the loss and its gradient w.r.t. the rendered masks are the same
    whatever the masks hold there, and the gradient there is zero."""
    from fitting.fit import FitConfig, Fitter

    h = w = 32
    target = torch.zeros(h, w, 3)
    target[8:28, 12:20, 0] = 1.0
    known = torch.ones(h, w)
    known[:6] = 0.0  # e.g. hair
    fitter = Fitter(anny_body, {}, target, Camera(80.0, 80.0, 16.0, 16.0, w, h), FitConfig(iters=3), known=known)
    out = anny_body(fitter.params.betas, fitter.params.pose, fitter.params.transl)
    grads, losses = [], []
    for fill in (0.0, 1.0):
        masks = torch.rand(h, w, 3, generator=torch.Generator().manual_seed(0))
        masks[:6] = fill
        masks.requires_grad_(True)
        total, terms = fitter.loss("garments", out, masks)
        (g,) = torch.autograd.grad(total, masks)
        grads.append(g)
        losses.append(float(total.detach()))
    assert losses[0] == pytest.approx(losses[1], abs=1e-7)
    assert torch.equal(grads[0][:6], torch.zeros_like(grads[0][:6]))
    assert torch.allclose(grads[0], grads[1])


def test_voc_palette_colour_maps_decode_and_off_palette_colours_fail(tmp_path):
    from fitting.inputs import load_label_ids

    pal = voc_palette()
    assert pal[:4].tolist() == [[0, 0, 0], [128, 0, 0], [0, 128, 0], [128, 128, 0]]
    assert pal[15].tolist() == [192, 128, 128]
    rng = np.random.default_rng(1)
    for convention, n in (("lip", 20), ("cihp", 20), ("atr", 18)):
        ids = rng.integers(0, n, (12, 9)).astype(np.uint8)
        path = tmp_path / f"{convention}.png"
        Image.fromarray(pal[ids]).save(path)
        got, fmt = load_label_ids(path, convention)
        assert fmt == "voc colours" and np.array_equal(got, ids)
    rgb = pal[np.zeros((4, 4), np.int64)]
    rgb[2, 3] = (1, 2, 3)
    with pytest.raises(ValueError, match=r"x\.png: colour \(1, 2, 3\) at pixel \(3, 2\) is not in the 'atr' VOC"):
        decode_palette_colours(rgb, "atr", "x.png")
    rgb[2, 3] = pal[19]  # a CIHP id, outside ATR's 18 labels
    with pytest.raises(ValueError, match="not in the 'atr' VOC palette"):
        decode_palette_colours(rgb, "atr", "x.png")


def two_people(gap: int = 0) -> np.ndarray:
    """A CIHP label map of two drawn people standing side by side, touching (gap 0)."""
    lab = np.zeros((120, 90), np.uint8)
    for x0 in (10, 45 + gap):
        lab[10:24, x0 + 8:x0 + 22] = 13          # face
        lab[6:10, x0 + 8:x0 + 22] = 2            # hair
        lab[24:70, x0:x0 + 35] = 5               # upper clothes, as wide as the gap between the people
        lab[70:115, x0 + 4:x0 + 31] = 9          # pants
    return lab


def test_two_people_without_an_instance_map_are_split_and_selectable(tmp_path):
    from fitting.fit_command import read_inputs

    lab = two_people()
    path = tmp_path / "seg.png"
    Image.fromarray(lab).save(path)
    one = read_inputs(str(path), "cihp", person=1)
    two = read_inputs(str(path), "cihp", person=2)
    assert one.person == {"id": 1, "of": 2, "split": "automatic"} and two.person["id"] == 2
    matched = set()
    for inp in (one, two):
        got = inp.labels > 0
        ious = {}
        for x0 in (10, 45):
            drawn = np.zeros_like(lab, bool)
            drawn[:, x0:x0 + 35] = True
            drawn &= lab > 0
            ious[x0] = (got & drawn).sum() / (got | drawn).sum()
        best = max(ious, key=ious.get)
        assert ious[best] > 0.9, ious
        matched.add(best)
    assert matched == {10, 45}
    assert not ((one.labels > 0) & (two.labels > 0)).any()
    with pytest.raises(ValueError, match="splits into 2 people"):
        read_inputs(str(path), "cihp", person=3)
    # one person: the label map as it is, --person 1 allowed
    single = np.where(np.arange(90)[None] < 45, lab, 0).astype(np.uint8)
    Image.fromarray(single).save(path)
    assert np.array_equal(read_inputs(str(path), "cihp", person=1).labels, to_dig_labels(single, "cihp"))


def test_the_split_gives_legs_to_the_person_above_them():
    """Two people touching along a skirt band, the shorter one's trunk ending lower: each pair of
    legs goes to the person standing over it (an isotropic geodesic split gives the taller one's
    left leg to the shorter one, whose trunk is nearer sideways)."""
    from fitting.people import split_people

    lab = np.zeros((130, 100), np.uint8)
    lab[30:44, 14:28], lab[26:30, 14:28] = 13, 2          # A: face, hair; shorter, head lower
    lab[44:72, 2:46] = 5
    lab[2:16, 62:76], lab[0:2, 62:76] = 13, 2             # B: taller
    lab[16:72, 46:98] = 5
    lab[72:92, 2:98] = 12                                 # one skirt band across both
    for x in (6, 26, 48, 74):
        lab[92:128, x:x + 12] = 16
    inst = split_people(lab, to_dig_labels(lab, "cihp"), "cihp")
    owner = [int(np.bincount(inst[92:128, x:x + 12].ravel()).argmax()) for x in (6, 26, 48, 74)]
    a, b = int(inst[35, 20]), int(inst[8, 68])
    assert a != b and owner == [a, a, b, b]
    assert set(np.unique(inst)) == {0, 1, 2}


def test_a_strand_of_hair_beside_the_neck_is_not_a_person():
    """A small hair region a little apart from a face (long hair falling beside the neck) is that
    head's hair; a head-sized hair region far from every face (the back of a head) is a person."""
    from fitting.people import split_people

    lab = two_people()
    lab[26:40, 20:23] = 2                                 # a strand of hair 3 px below the face
    lab[24:40, 23:25] = 0                                 # (rows 24-25 stay upper), a gap beside it
    inst = split_people(lab, to_dig_labels(lab, "cihp"), "cihp")
    assert set(np.unique(inst)) == {0, 1, 2}
    back = two_people()
    back[10:24, 53:67] = 2                                # the right person seen from behind
    inst = split_people(back, to_dig_labels(back, "cihp"), "cihp")
    assert set(np.unique(inst)) == {0, 1, 2} and inst[15, 20] != inst[15, 60]


def test_limb_flips_need_a_keypoint_file(tmp_path):
    """From a label map alone (the only keypoints placed from the part labels) the fit makes no
    limb flips unless ``limb_flips_from_parts``; with a keypoint file it does."""
    from fitting.fit import FitConfig
    from fitting.fit_command import build_fitter, read_inputs

    lab = two_people()[:, :45]
    seg = tmp_path / "seg.png"
    Image.fromarray(lab).save(seg)
    kp = tmp_path / "kp.json"
    joints = np.zeros((25, 3))
    joints[[1, 2, 5, 8, 9, 12], :] = [[27, 26, 1], [14, 28, 1], [40, 28, 1], [27, 70, 1], [20, 70, 1], [34, 70, 1]]
    kp.write_text(json.dumps({"people": [{"pose_keypoints_2d": joints.ravel().tolist()}]}))
    alone = read_inputs(str(seg), "cihp", garments="upper")
    with_file = read_inputs(str(seg), "cihp", keypoints=str(kp), garments="upper")
    cfg = FitConfig(iters=3)
    assert build_fitter(alone, cfg)[0].config.limb_flip_at == 0.0
    assert build_fitter(alone, FitConfig(iters=3, limb_flips_from_parts=True))[0].config.limb_flip_at == 0.3
    assert build_fitter(with_file, cfg)[0].config.limb_flip_at == 0.3


def test_a_person_cut_by_the_border_keeps_the_legs(anny_body):
    """A body whose legs leave the frame (the label map holds it down to the hips) is fitted with
    its feet below the frame: the pixels past the border are unknown, not background."""
    from fitting.crop import person_crop
    from fitting.fit import FitConfig, Fitter
    from fitting.labels import known_mask, one_hot
    from fitting.render import MaskRenderer, MeshInput
    from tests.test_fit import upright

    full = Camera(300.0, 300.0, 48.0, 64.0, 96, 128)
    pose, transl = upright(transl=(0.0, 0.45, 4.0))
    with torch.no_grad():
        out = anny_body(None, pose, transl)
    m = MaskRenderer(full, 3, 4).render_target([MeshInput(out.vertices[0], anny_body.faces, 0)], spp=16)
    lab = np.where(m[..., 0].numpy() > 0.5, BODY, 0).astype(np.uint8)
    cut = 72
    assert lab[cut - 1].any(), "the body must cross the cut"
    photo = lab[:cut]
    crop = person_crop(photo, 0.1)
    window = crop.labels(photo)
    cam = crop.camera(Camera(full.fx, full.fy, full.cx, full.cy, 96, cut))
    fitter = Fitter(anny_body, {}, torch.from_numpy(one_hot(window)), cam,
                    FitConfig(iters=30, pose_space="angles", lift_limbs=False), known=torch.from_numpy(known_mask(window)))
    res = fitter.run()
    with torch.no_grad():
        fitted = anny_body(res.body.betas, res.body.pose, res.body.transl)
    feet = [anny_body.joint_index(j) for j in ("LeftFoot", "RightFoot")]
    v = res.camera.project(fitted.joints[0, feet])[:, 1] + crop.y0
    assert (v > cut + 10).all(), f"feet at rows {v.tolist()}, the frame ends at {cut}"
    height = float(fitted.vertices[0, :, 1].max() - fitted.vertices[0, :, 1].min())
    assert height > 1.3


def test_eval_real_on_a_tiny_set_writes_its_tables(tmp_path):
    """Two cases — the example with keypoints, and two copies of it side by side in one label map
    with no instance map — give the table with the baseline rows, the JSON and the contact sheet."""
    root = tmp_path / "real"
    a = root / "single"
    a.mkdir(parents=True)
    for f in ("seg.png", "keypoints.json", "camera.json"):
        shutil.copy(EXAMPLE / f, a / f)
    (a / "item.json").write_text(json.dumps({"labels": "cihp"}))
    b = root / "pair"
    b.mkdir()
    seg = np.asarray(Image.open(EXAMPLE / "seg.png"))
    Image.fromarray(np.concatenate([seg, seg], axis=1)).save(b / "seg.png")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "fitting.cli", "eval", "real", str(root), "--out", str(out), "--iters", "6",
           "--resolution", "48", "--pose-space", "angles", "--set", "mc_resolution=33", "--set", "fit_mc_resolution=33"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads((out / "eval_real.json").read_text())
    keys = set(doc["summary"])
    for k in ("fit, with keypoints|all", "fit, label map alone|all", "placed, with keypoints|all",
              "placed, label map alone|all"):
        assert k in keys
    pair = [c for c in doc["cases"] if c["case"] == "pair" and c["variant"] == "fit"][0]
    assert pair["people"] == 2 and pair["split"] == "automatic" and len(pair["units"]) == 1
    assert set(pair["per_person"]) == {"1", "2"}
    single = [c for c in doc["cases"] if c["case"] == "single" and c["variant"] == "fit"][0]
    assert 0.0 < single["units"][0]["person"] <= 1.0 and single["keypoint_error_px"][0] >= 0.0
    md = (out / "eval_real.md").read_text()
    assert "placed, label map alone" in md and "| pair | fit | 2 |" in md
    sheet = Image.open(out / "contact_sheet.png")
    assert sheet.size[0] > 100 and sheet.size[1] > 100
    # a rerun resumes: every fit is there, nothing is refitted
    r2 = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r2.returncode == 0 and json.loads((out / "eval_real.json").read_text())["summary"] == doc["summary"]


def test_score_masks_known_values():
    from fitting.eval_real import score_masks

    gt = np.zeros((20, 20), np.uint8)
    gt[5:15, 5:15] = BODY
    gt[5:10, 5:15] = UPPER
    pred = np.zeros_like(gt)
    pred[5:15, 5:15] = BODY
    valid = np.ones_like(gt, bool)
    s = score_masks(pred, gt, valid)
    assert s["person"] == 1.0 and s["body"] == pytest.approx(0.5) and s["upper"] == 0.0 and s["lower"] is None
    assert s["boundary_f"] == 1.0
    valid[5:10] = False  # the upper garment's rows unknown
    assert score_masks(pred, gt, valid)["body"] == 1.0
    assert math.isclose(score_masks(np.zeros_like(gt), gt, np.ones_like(valid))["person"], 0.0)


def test_part_keypoints_from_a_drawn_parse():
    """Nose at the face's centre, each hand at the far end of its arm's skin from the trunk, each
    ankle at the top of its shoe; the person's own left is CIHP 14 / 18."""
    from fitting.part_keypoints import PART_CONFIDENCE, faces_away, keypoints_from_parts

    ids = np.zeros((100, 60), np.uint8)
    ids[5:15, 25:35] = 13            # face
    ids[15:55, 18:42] = 5            # upper clothes
    ids[15:25, 42:58] = 14           # left arm held out sideways (image right: a frontal view)
    ids[30:55, 14:18] = 15           # right arm hanging
    ids[55:90, 20:40] = 9            # pants
    ids[90:98, 20:28] = 19           # right shoe
    ids[90:98, 32:40] = 18           # left shoe
    dig = to_dig_labels(ids, "cihp")
    kp = keypoints_from_parts(ids, dig, "cihp")
    got = dict(zip(kp.joints, kp.xy))
    assert set(got) == {"nose", "LeftFingerBase", "RightFingerBase", "LeftFoot", "RightFoot"}
    assert np.allclose(got["nose"], [30.0, 10.0])
    assert got["LeftFingerBase"][0] > 54 and 15 <= got["LeftFingerBase"][1] <= 25
    assert got["RightFingerBase"][1] > 50 and 14 <= got["RightFingerBase"][0] <= 18
    assert got["LeftFoot"][0] > got["RightFoot"][0] and got["LeftFoot"][1] < 93
    assert (kp.confidence == PART_CONFIDENCE).all()
    assert not faces_away(ids, dig, "cihp")
    back = np.where(ids == 13, 2, ids).astype(np.uint8)  # the back of the head: hair, no face
    assert faces_away(back, to_dig_labels(back, "cihp"), "cihp")
    ear = back.copy()
    ear[9:12, 34:36] = 13  # an ear's sliver labelled face: still the back of the head
    assert (ear == 13).sum() >= 6 and faces_away(ear, to_dig_labels(ear, "cihp"), "cihp", min_pixels=4)
    long_hair = ids.copy()
    long_hair[5:40, 20:25] = long_hair[5:40, 35:40] = 2  # hair falling past a face seen from the front
    assert not faces_away(long_hair, to_dig_labels(long_hair, "cihp"), "cihp")
    assert keypoints_from_parts(ids, dig, "simple") is None


def test_part_regions_from_a_drawn_parse():
    """Each part label of the person becomes a region of its pixel centres (evenly subsampled
    to the cap, deterministic); regions under ``min_pixels``, other people and unpartitioned
    conventions give none."""
    from fitting.part_keypoints import part_regions

    ids = np.zeros((100, 60), np.uint8)
    ids[5:15, 25:35] = 13            # face: 100 pixels
    ids[15:55, 18:42] = 5            # upper clothes
    ids[15:25, 42:58] = 14           # left arm: 160 pixels
    ids[30:33, 14:16] = 15           # right arm: 6 pixels, under min_pixels
    ids[90:98, 32:40] = 18           # left shoe of another person
    dig = to_dig_labels(ids, "cihp")
    dig[85:, :] = 0                  # ... the selected person ends above it
    r = part_regions(ids, dig, "cihp", max_pixels=64)
    assert set(r) == {"head", "left_arm"}
    assert r["head"].shape == (64, 2)
    assert r["head"].min(0).tolist() == [25.5, 5.5] and r["head"].max(0).tolist() == [34.5, 14.5]
    assert np.allclose(r["head"].mean(0), [30.0, 10.0], atol=0.6)
    assert (r["left_arm"][:, 0] >= 42).all() and (r["left_arm"][:, 1] < 25).all()
    assert np.array_equal(part_regions(ids, dig, "cihp", max_pixels=64)["left_arm"], r["left_arm"])
    assert len(part_regions(ids, dig, "cihp")["head"]) == 100  # below the cap: every pixel
    assert part_regions(ids, dig, "simple") == {}


def test_part_vertices_of_the_body_are_its_limbs(anny_body):
    """The left arm's vertices lie on the body's +x side (Anny's left) beyond the shoulder, the
    head's above the neck, and each foot's at the bottom."""
    from fitting.part_keypoints import PART_JOINTS, part_vertices

    groups = part_vertices(anny_body.skinning_weights.numpy(), anny_body.joint_names, max_vertices=600)
    assert set(groups) == set(PART_JOINTS)
    v = anny_body.rest_vertices()[0].numpy()
    assert all(len(g) <= 600 for g in groups.values())
    assert (v[groups["left_arm"], 0] > 0.12).all() and (v[groups["right_arm"], 0] < -0.12).all()
    assert v[groups["head"], 1].min() > max(v[groups["left_arm"], 1].max(), v[groups["right_arm"], 1].max())
    assert v[groups["left_foot"], 1].max() < v[:, 1].min() + 0.15  # within a foot's height of the sole
    assert v[groups["left_foot"], 0].mean() > 0 > v[groups["right_foot"], 0].mean()


def test_part_term_values_and_its_pull():
    """Zero when every region pixel lies on a projected vertex; a pixel d away costs
    w ρ_σ(d² / diag²) / σ_final² averaged per region, then over regions; its gradient moves the
    part's vertices towards the region."""
    from fitting.fit.objective import part_term

    size = (30, 40)  # diagonal 50
    uv = {"a": torch.tensor([[10.0, 10.0], [20.0, 10.0]]), "b": torch.tensor([[5.0, 30.0]])}
    assert float(part_term(uv, {"a": uv["a"].clone(), "b": uv["b"].clone()}, size, 0.1, 0.1, 2.0)) == 0.0
    regions = {"a": torch.tensor([[10.0, 10.0], [20.0, 15.0]]), "b": torch.tensor([[5.0, 30.0]])}
    d2 = 25.0 / 2500.0
    rho = d2 * 0.01 / (d2 + 0.01)
    want = 2.0 * ((0.0 + rho) / 2 + 0.0) / 2 / 0.02 ** 2
    assert float(part_term(uv, regions, size, 0.1, 0.02, 2.0)) == pytest.approx(want, rel=1e-5)
    moving = {k: t.clone().requires_grad_(True) for k, t in uv.items()}
    part_term(moving, regions, size, 0.1, 0.02, 2.0).backward()
    assert float(moving["a"].grad[1, 1]) < 0.0  # descending moves the vertex down to y = 15
    assert float(moving["a"].grad[0].abs().sum()) == 0.0 and float(moving["b"].grad.abs().sum()) == 0.0


def test_a_body_facing_away_starts_with_its_back_to_the_camera(anny_body):
    import roma

    from fitting.fit import initial_body
    from fitting.inputs import Keypoints
    from fitting.part_keypoints import keypoints_facing_away

    target = torch.zeros(64, 64, 3)
    target[8:60, 24:40, 0] = 1.0
    cam = Camera(80.0, 80.0, 32.0, 32.0, 64, 64)
    for away, sign in ((False, -1.0), (True, 1.0)):
        p = initial_body(anny_body, target, cam, facing_away=away)
        forward = roma.rotvec_to_rotmat(p.pose[0, 0])[:, 2]  # the body's +z in the camera frame
        assert float(forward[2]) == pytest.approx(sign, abs=1e-6)
        assert float(roma.rotvec_to_rotmat(p.pose[0, 0])[1, 1]) == pytest.approx(-1.0, abs=1e-6)  # head up
    front = Keypoints(np.array([[40.0, 20.0], [24.0, 20.0]]), np.ones(2), ("LeftArm", "RightArm"))
    assert not keypoints_facing_away(front)
    assert keypoints_facing_away(Keypoints(front.xy[::-1].copy(), np.ones(2), front.joints))


def test_a_body_cut_below_the_chest_is_sized_from_its_head(anny_body):
    """A box that holds only a head and shoulders (the frame ends below them) places the body at
    the depth its head's height gives (f · 0.23 m / head pixels), not 3× farther from the box;
    hidden inside the photo (not cut), it keeps the box's depth."""
    from fitting.fit import HEAD_HEIGHT, initial_body

    cam = Camera(500.0, 500.0, 64.0, 64.0, 128, 128)
    target = torch.zeros(128, 128, 3)
    target[20:120, 30:100, 1] = 1.0           # shoulders and chest, cut at row 120
    head = torch.zeros(128, 128, dtype=torch.bool)
    head[20:50, 50:80] = True                 # 30 px of head
    target[20:50, 50:80, 0] = 1.0
    full = initial_body(anny_body, target, cam)
    sized = initial_body(anny_body, target, cam, head=head, cut_below=True)
    assert float(full.transl[0, 2]) == pytest.approx(500.0 * 1.65 / 100, rel=1e-6)
    assert float(sized.transl[0, 2]) == pytest.approx(500.0 * HEAD_HEIGHT / 30, rel=1e-6)
    hidden = initial_body(anny_body, target, cam, head=head)  # e.g. behind a table: the box's depth
    assert float(hidden.transl[0, 2]) == pytest.approx(500.0 * 1.65 / 100, rel=1e-6)
    # a whole standing person (head 1/7 of the box) keeps the box's depth
    tall = torch.zeros(128, 128, 3)
    tall[10:115, 50:80, 0] = 1.0
    small_head = torch.zeros(128, 128, dtype=torch.bool)
    small_head[10:25, 58:72] = True
    assert float(initial_body(anny_body, tall, cam, head=small_head, cut_below=True).transl[0, 2]) == \
        pytest.approx(500.0 * 1.65 / 105)


def test_outside_term_values_and_its_slope():
    """D is the distance to the person (or to an unknown pixel) over the diagonal, 0 on both;
    the term is w · the mean of D at the projected vertices: nothing for vertices on the
    person or on unknown pixels, w D / V for one vertex off it, and its gradient moves that
    vertex towards the person (the slope the soft IoU lacks off the silhouette)."""
    from fitting.fit.objective import outside_distance, outside_term

    h, w = 30, 40  # diagonal 50
    target = torch.zeros(h, w, 3)
    target[:, :10, 1] = 1.0  # the person: columns 0..9, labelled upper
    known = torch.ones(h, w)
    known[:, 35:] = 0.0  # beyond the photo
    d = outside_distance(target, known)
    assert float(d[:, :10].abs().max()) == 0.0 and float(d[:, 35:].abs().max()) == 0.0
    assert float(d[5, 20]) == pytest.approx(11.0 / 50.0)
    assert float(d[5, 30]) == pytest.approx(5.0 / 50.0)  # nearer to the unknown columns than to the person
    assert float(d[5, 15]) == pytest.approx(6.0 / 50.0)

    on = torch.tensor([[2.5, 5.5], [8.5, 20.5], [37.5, 12.5]])  # pixel centres: person, person, unknown
    assert float(outside_term(on, d, 2.0)) == 0.0
    uv = torch.cat([on, torch.tensor([[20.5, 5.5]])]).requires_grad_(True)
    assert float(outside_term(uv.detach(), d, 2.0)) == pytest.approx(2.0 * (11.0 / 50.0) / 4, rel=1e-5)
    outside_term(uv, d, 2.0).backward()
    assert float(uv.grad[3, 0]) > 0.0  # descending moves it left, to the person
    assert float(uv.grad[:3].abs().sum()) == 0.0
    # below a border with the photo's background past it (a crop): the border's value plus the
    # way back to it, which pulls it up
    far = torch.tensor([[20.5, 80.5]], requires_grad=True)
    term = outside_term(far, d, 1.0, known)
    assert float(term) == pytest.approx((11.0 + 50.5) / 50.0, rel=1e-5)
    term.backward()
    assert float(far.grad[0, 1]) == pytest.approx(1.0 / 50.0, rel=1e-4) and float(far.grad[0, 0]) > 0.0
    assert float(outside_term(far.detach(), d, 1.0)) == pytest.approx(11.0 / 50.0, rel=1e-5)  # the whole photo
    # past an unknown border (the photo's own edge): nothing, however far
    edge = torch.tensor([[90.0, 12.5]], requires_grad=True)
    term = outside_term(edge, d, 1.0, known)
    term.backward()
    assert float(term) == 0.0 and float(edge.grad.abs().sum()) == 0.0
