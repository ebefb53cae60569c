"""Reading the inputs of `dig fit`: label map, photo, instance map, keypoints, camera, body init.

Each reader checks its file and raises ``ValueError`` / ``FileNotFoundError`` with one
line naming the file and the problem.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fitting.labels import BACKGROUND, LOWER, UPPER, to_dig_labels

# OpenPose BODY_25 keypoints that have a counterpart joint of Anny's cmu_mb rig
BODY25_TO_CMU = {
    1: "Neck1", 2: "RightArm", 3: "RightForeArm", 4: "RightHand", 5: "LeftArm", 6: "LeftForeArm", 7: "LeftHand",
    8: "Hips", 9: "RightUpLeg", 10: "RightLeg", 11: "RightFoot", 12: "LeftUpLeg", 13: "LeftLeg", 14: "LeftFoot",
}
# ... and those that are surface landmarks of the body model (``BodyModel.landmark_names``; Anny's
# COCO-WholeBody regressor): the face (head orientation) and the feet (foot orientation)
BODY25_TO_LANDMARK = {
    0: "nose", 15: "right_eye", 16: "left_eye", 17: "right_ear", 18: "left_ear", 19: "left_big_toe",
    20: "left_small_toe", 21: "left_heel", 22: "right_big_toe", 23: "right_small_toe", 24: "right_heel",
}
BODY25_POINTS = {**BODY25_TO_CMU, **BODY25_TO_LANDMARK}
# OpenPose's COCO model (18 points per person) in BODY_25's numbering: the same points, without
# MidHip (8) and the feet (19-24)
COCO18_TO_BODY25 = (0, 1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18)


def _read_image(path: Path, what: str):
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} not found")
    try:
        with Image.open(path) as im:
            im.load()
            return im.copy()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise ValueError(f"{path}: unreadable or truncated {what} ({e})") from None


def load_label_ids(path: str | Path, convention: str = "cihp") -> tuple[np.ndarray, str]:
    """(H, W) source label ids of a label-map image and the format read.

    Palette ('P') and grey ('L', 'I;16', 'I') images hold label ids directly (``"palette ids"``,
    ``"grey ids"``); an RGB image is a grey map saved as RGB when its three channels are equal
    (``"grey ids"``), otherwise a parser's colour visualisation in the VOC palette
    (``"voc colours"``; a colour outside the palette is an error naming it).
    """
    from fitting.labels import decode_palette_colours, num_labels

    path = Path(path)
    num_labels(convention)  # an unknown convention fails before the file is read
    im = _read_image(path, "label map")
    if im.mode == "P":
        return np.asarray(im), "palette ids"
    if im.mode in ("L", "I;16", "I", "I;16B"):
        return np.asarray(im), "grey ids"
    if im.mode in ("RGB", "RGBA"):
        arr = np.asarray(im.convert("RGB"))
        if np.array_equal(arr[..., 0], arr[..., 1]) and np.array_equal(arr[..., 0], arr[..., 2]):
            return arr[..., 0], "grey ids"
        return decode_palette_colours(arr, convention, source=str(path)), "voc colours"
    raise ValueError(f"{path}: unsupported label-map mode {im.mode!r}")


def load_label_map(path: str | Path, convention: str = "cihp") -> np.ndarray:
    """(H, W) uint8 DIG labels (0 bg, 1 body, 2 upper, 3 lower, 255 unknown) of a label-map image
    (:func:`load_label_ids`)."""
    ids, _ = load_label_ids(path, convention)
    return to_dig_labels(ids, convention, source=str(path))


def load_photo(path: str | Path, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 RGB photo; must have the label map's ``size`` = (W, H)."""
    path = Path(path)
    im = _read_image(path, "photo").convert("RGB")
    if im.size != tuple(size):
        raise ValueError(f"{path}: photo is {im.size[0]}x{im.size[1]} but the label map is {size[0]}x{size[1]}")
    return np.asarray(im)


def load_instances(path: str | Path, size: tuple[int, int]) -> np.ndarray:
    """(H, W) int instance map (0 background, k person k) of the label map's size."""
    path = Path(path)
    im = _read_image(path, "instance map")
    if im.size != tuple(size):
        raise ValueError(f"{path}: instance map is {im.size[0]}x{im.size[1]} but the label map is {size[0]}x{size[1]}")
    arr = np.asarray(im)
    if arr.ndim != 2:
        arr = arr[..., 0]
    return arr.astype(np.int64)


def select_person(labels: np.ndarray, instances: np.ndarray | None, person: int | None, source: str) -> np.ndarray:
    """Keep one person's labels: with an instance map, person ``person`` (default: the
    largest); then check the person is not empty."""
    if instances is not None:
        ids, counts = np.unique(instances[instances > 0], return_counts=True)
        if person is None:
            if len(ids) == 0:
                raise ValueError(f"{source}: the instance map holds no person")
            person = int(ids[np.argmax(counts)])
        elif person not in ids:
            raise ValueError(f"{source}: person {person} is not in the instance map (present: {ids.tolist()})")
        labels = np.where(instances == person, labels, BACKGROUND).astype(np.uint8)
    if (labels != BACKGROUND).sum() < 16:
        raise ValueError(f"{source}: the person is empty (fewer than 16 labelled pixels)")
    return labels


@dataclass(frozen=True)
class Keypoints:
    """2D keypoints of one person: (K, 2) pixels, (K,) confidences, and the names of the body
    model's points they detect (joints, or surface landmarks such as ``nose``)."""

    xy: np.ndarray
    confidence: np.ndarray
    joints: tuple[str, ...]


def read_openpose(path: str | Path) -> list[np.ndarray]:
    """Every person of an OpenPose JSON as a (25, 3) BODY_25 or (18, 3) COCO array of x, y, confidence."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: keypoint file not found")
    try:
        d = json.loads(path.read_text())
        people = d["people"]
        arrays = [np.asarray(p["pose_keypoints_2d"], dtype=np.float64).reshape(-1, 3) for p in people]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: not an OpenPose keypoint file ({type(e).__name__}: {e})") from None
    if not arrays:
        raise ValueError(f"{path}: no people in the keypoint file")
    for a in arrays:
        if a.shape[0] not in (25, 18):
            raise ValueError(f"{path}: expected BODY_25 (25 keypoints per person) or COCO (18), got {a.shape[0]}")
        if a.shape[0] != arrays[0].shape[0]:
            raise ValueError(f"{path}: people with {arrays[0].shape[0]} and {a.shape[0]} keypoints in one file")
        if not np.isfinite(a).all():
            raise ValueError(f"{path}: keypoints contain NaN or Inf")
    return arrays


def body25_people(arrays: list[np.ndarray]) -> list[np.ndarray]:
    """OpenPose people (BODY_25 or COCO-18 arrays) → (25, 3) BODY_25 arrays (missing points: confidence 0)."""
    out = []
    for a in arrays:
        if a.shape[0] == 18:
            b = np.zeros((25, 3))
            b[list(COCO18_TO_BODY25)] = a
            a = b
        out.append(a)
    return out


def load_keypoints(path: str | Path, person_mask: np.ndarray | None = None) -> Keypoints:
    """OpenPose JSON (``people[*].pose_keypoints_2d``: BODY_25, or the COCO model's 18 points)
    → the person's keypoints.

    With several people, the one whose confident keypoints fall most inside
    ``person_mask`` is used.
    """
    arrays = read_openpose(path)

    def score(a):
        if person_mask is None:
            return a[:, 2].sum()
        h, w = person_mask.shape
        s = 0.0
        for x, y, c in a:
            if c > 0.1 and 0 <= int(y) < h and 0 <= int(x) < w and person_mask[int(y), int(x)]:
                s += c
        return s

    best = max(arrays, key=score)
    idx = sorted(BODY25_POINTS) if best.shape[0] == 25 else sorted(i for i in BODY25_POINTS if i in COCO18_TO_BODY25)
    best = body25_people([best])[0]
    return Keypoints(xy=best[idx, :2].copy(), confidence=best[idx, 2].copy(), joints=tuple(BODY25_POINTS[i] for i in idx))


def load_body_init(path: str | Path) -> dict:
    """``--body-init`` JSON: any of ``betas`` (6), ``pose`` (31×3 axis-angle, relative to the
    canonical pose), ``transl`` (3) — e.g. the ``body`` part of a previous params.json."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: body-init file not found")
    try:
        d = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    d = d.get("body", d) if isinstance(d, dict) else d
    if not isinstance(d, dict):
        raise ValueError(f"{path}: body-init must be an object with betas / pose / transl")
    out = {}
    shapes = {"betas": (6,), "pose": (31, 3), "transl": (3,)}
    for k, shape in shapes.items():
        if k in d:
            try:
                a = np.asarray(d[k], dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{path}: {k} is not numeric") from None
            if a.size != int(np.prod(shape)):
                raise ValueError(f"{path}: {k} must have {int(np.prod(shape))} values, got {a.size}")
            if not np.isfinite(a).all():
                raise ValueError(f"{path}: {k} contains NaN or Inf")
            out[k] = a.reshape(shape)
    if not out:
        raise ValueError(f"{path}: body-init has none of betas, pose, transl")
    return out


def garments_present(labels: np.ndarray, min_pixels: int = 64) -> list[str]:
    """Garment classes with at least ``min_pixels`` pixels in the DIG label map."""
    out = []
    if (labels == UPPER).sum() >= min_pixels:
        out.append("upper")
    if (labels == LOWER).sum() >= min_pixels:
        out.append("lower")
    return out
