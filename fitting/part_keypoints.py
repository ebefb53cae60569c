"""What a human parser's part labels say about the body: 2D keypoints, and part regions.

Parsers label the face, each arm's skin, each leg's skin and each shoe, on the person's own
left and right. They fix what the silhouette alone leaves open — a raised arm, a hand in
front of the trunk, which foot is which — in two ways:

* keypoints (:func:`keypoints_from_parts`), for a fit without a keypoint file: the face's
  centre places the nose, the far end of each arm's skin (from the trunk) the hand, the top of
  each shoe the ankle; they enter the fit's robust keypoint term at a lower confidence than a
  detector's points (:data:`PART_CONFIDENCE`);
* regions (:func:`part_regions`), with or without a keypoint file: each region's pixels, which
  the fit's part term (:func:`fitting.fit.objective.part_term`) asks to lie near the image of
  the body part that the region shows (:data:`PART_JOINTS`) — the silhouette says only that
  *some* body surface covers them.
"""
from __future__ import annotations

import numpy as np

from fitting.inputs import Keypoints
from fitting.labels import UPPER

PART_CONFIDENCE = 0.5
# convention -> region name -> source ids; the names are those of PART_JOINTS
PART_REGIONS = {
    "cihp": {"head": (13,), "left_arm": (14,), "right_arm": (15,), "left_leg": (16,), "right_leg": (17,),
             "left_foot": (18,), "right_foot": (19,)},
    "atr": {"head": (11,), "left_arm": (14,), "right_arm": (15,), "left_leg": (12,), "right_leg": (13,),
            "left_foot": (9,), "right_foot": (10,)},
}
PART_REGIONS["lip"] = PART_REGIONS["cihp"]
# body point -> the region that places it (keypoints_from_parts); the face first (faces_away)
POINT_REGIONS = (("nose", "head"), ("LeftFingerBase", "left_arm"), ("RightFingerBase", "right_arm"),
                 ("LeftFoot", "left_foot"), ("RightFoot", "right_foot"))
# convention -> (body point, source ids of the region that places it)
PART_POINTS = {conv: tuple((point, regions[region]) for point, region in POINT_REGIONS)
               for conv, regions in PART_REGIONS.items()}
# region name -> the joints whose vertices (by their largest skinning weight) show it, per body
# model's joint names (Anny's, SMPL's); the arm's skin may be the upper arm too (sleeveless)
PART_JOINTS = {
    "head": ("Head", "Neck1", "head", "neck"),
    "left_arm": ("LeftArm", "LeftForeArm", "LeftHand", "LThumb", "LeftFingerBase", "LeftHandFinger1",
                 "left_shoulder", "left_elbow", "left_wrist", "left_hand"),
    "right_arm": ("RightArm", "RightForeArm", "RightHand", "RThumb", "RightFingerBase", "RightHandFinger1",
                  "right_shoulder", "right_elbow", "right_wrist", "right_hand"),
    "left_leg": ("LeftUpLeg", "LeftLeg", "LeftFoot", "left_hip", "left_knee", "left_ankle"),
    "right_leg": ("RightUpLeg", "RightLeg", "RightFoot", "right_hip", "right_knee", "right_ankle"),
    "left_foot": ("LeftFoot", "LeftToeBase", "left_ankle", "left_foot"),
    "right_foot": ("RightFoot", "RightToeBase", "right_ankle", "right_foot"),
}
MAX_REGION_PIXELS = 256  # per region: an even subsample keeps the term's cost fixed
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


def part_regions(ids: np.ndarray, dig_labels: np.ndarray, convention: str, min_pixels: int = 12,
                 max_pixels: int = MAX_REGION_PIXELS) -> dict[str, np.ndarray]:
    """{region name: (N, 2) pixel centres (x, y)} of the one person in ``dig_labels`` (every
    non-background pixel; ``ids`` the source label ids of the same map), for each region of
    :data:`PART_REGIONS` with at least ``min_pixels`` pixels; at most ``max_pixels`` per region,
    evenly spaced in raster order (deterministic). Empty for conventions without parts."""
    if convention not in PART_REGIONS:
        return {}
    person = dig_labels > 0
    out = {}
    for name, part_ids in PART_REGIONS[convention].items():
        py, px = np.nonzero(np.isin(ids, part_ids) & person)
        if len(py) < min_pixels:
            continue
        keep = np.unique(np.linspace(0, len(py) - 1, min(max_pixels, len(py))).round().astype(np.int64))
        out[name] = np.stack([px[keep], py[keep]], 1).astype(np.float64) + 0.5
    return out


def part_vertices(skinning_weights: np.ndarray, joint_names, max_vertices: int = 600) -> dict[str, np.ndarray]:
    """{region name: vertex indices} of a body model: the vertices whose largest skinning weight
    is one of the region's :data:`PART_JOINTS`, at most ``max_vertices`` per region (evenly
    spaced); regions none of whose joints the model has are left out."""
    dominant = np.asarray(skinning_weights).argmax(1)
    out = {}
    for name, joints in PART_JOINTS.items():
        js = [k for k, j in enumerate(joint_names) if j in joints]
        idx = np.nonzero(np.isin(dominant, js))[0]
        if len(idx) == 0:
            continue
        keep = np.unique(np.linspace(0, len(idx) - 1, min(max_vertices, len(idx))).round().astype(np.int64))
        out[name] = idx[keep]
    return out
