"""2D keypoints read off a human parser's part labels, for a fit without a keypoint file.

Parsers label the face, each arm's skin and each shoe, on the person's own left and right.
Those regions place points of the body model: the face's centre the nose, the far end of each
arm's skin (from the trunk) the hand, the top of each shoe the ankle. They fix what the
silhouette alone leaves open — a raised arm, which foot is which — and enter the fit's robust
keypoint term at a lower confidence than a detector's points (:data:`PART_CONFIDENCE`).
"""
from __future__ import annotations

import numpy as np

from fitting.inputs import Keypoints
from fitting.labels import UPPER

# convention -> (body point, source ids of the region that places it)
PART_POINTS = {
    "cihp": (("nose", (13,)), ("LeftFingerBase", (14,)), ("RightFingerBase", (15,)), ("LeftFoot", (18,)), ("RightFoot", (19,))),
    "atr": (("nose", (11,)), ("LeftFingerBase", (14,)), ("RightFingerBase", (15,)), ("LeftFoot", (9,)), ("RightFoot", (10,))),
}
PART_POINTS["lip"] = PART_POINTS["cihp"]
PART_CONFIDENCE = 0.5
# the face label's share of face + hair below which a head is seen from behind; a face seen from
# the front, long hair around it, keeps a quarter or more
FACE_SHARE_FROM_BEHIND = 0.15


def faces_away(ids: np.ndarray, dig_labels: np.ndarray, convention: str, min_pixels: int = 12) -> bool:
    """Whether the one person in ``dig_labels`` shows the back of the head: hair, and no face or a
    face label under :data:`FACE_SHARE_FROM_BEHIND` of the head (from behind, parsers label an
    ear or the edge of the neck as face)."""
    from fitting.labels import HEAD_IDS

    if convention not in PART_POINTS:
        return False
    person = dig_labels > 0
    face = int((np.isin(ids, PART_POINTS[convention][0][1]) & person).sum())
    hair = int((np.isin(ids, HEAD_IDS[convention][:-1]) & person).sum())
    return hair >= min_pixels and (face < min_pixels or face < FACE_SHARE_FROM_BEHIND * (face + hair))


def keypoints_facing_away(keypoints: Keypoints) -> bool:
    """Whether detected keypoints show a back: the left shoulder left of the right one in the image."""
    names = list(keypoints.joints)
    if "LeftArm" not in names or "RightArm" not in names:
        return False
    li, ri = names.index("LeftArm"), names.index("RightArm")
    if min(keypoints.confidence[li], keypoints.confidence[ri]) < 0.1:
        return False
    return bool(keypoints.xy[li, 0] < keypoints.xy[ri, 0])


def keypoints_from_parts(ids: np.ndarray, dig_labels: np.ndarray, convention: str,
                         min_pixels: int = 12) -> Keypoints | None:
    """Keypoints of the one person in ``dig_labels`` (every non-background pixel; ``ids`` the
    source label ids of the same map) from its part regions; None when the convention has no
    parts or no region is large enough."""
    if convention not in PART_POINTS:
        return None
    person = dig_labels > 0
    ys, xs = np.nonzero(person)
    if len(ys) == 0:
        return None
    upper = np.nonzero(dig_labels == UPPER)
    trunk = np.array([upper[1].mean(), upper[0].mean()]) if len(upper[0]) >= min_pixels else \
        np.array([xs.mean(), ys.mean()])
    names, xy = [], []
    for name, part_ids in PART_POINTS[convention]:
        py, px = np.nonzero(np.isin(ids, part_ids) & person)
        if len(py) < min_pixels:
            continue
        pts = np.stack([px, py], 1).astype(np.float64) + 0.5  # pixel centres
        if name.endswith("FingerBase"):  # the far end of the arm's skin: the hand
            d = np.linalg.norm(pts - trunk, axis=1)
            pts = pts[d >= np.quantile(d, 0.85)]
        elif name.endswith("Foot"):  # the ankle sits at the top of the shoe
            pts = pts[pts[:, 1] <= np.quantile(pts[:, 1], 0.33)]
        names.append(name)
        xy.append(pts.mean(0))
    if not names:
        return None
    return Keypoints(np.asarray(xy), np.full(len(names), PART_CONFIDENCE), tuple(names))
