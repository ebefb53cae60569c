"""Splitting a label map of several people into people, when no instance map is given.

People in group photos touch, so the connected components of the person mask merge them.
Each person is seeded instead — by a head (a face region, or a hair / hat region that neither
touches a face nor is a small region near one: the back of a head), or by the skeleton of one
keypoint person when keypoints are given — and the seeds grow over the person mask, each
pixel going to the seed nearest to it along paths inside the mask (a geodesic Voronoi split)
in which a vertical step costs a third of a horizontal one: people stand upright, so legs, a
skirt or a coat's hem go to the person above them rather than to a neighbour whose trunk is as
near sideways. A component of the mask that holds no
seed (a person whose head is out of the frame) is a person of its own.
"""
from __future__ import annotations

import math

import numpy as np

from fitting.labels import BACKGROUND, HEAD_IDS

# cost of a vertical step of the geodesic split, against 1 for a horizontal one
VERTICAL_STEP = 1.0 / 3.0
# BODY_25 bones drawn as the seed of a keypoint person (neck–hips, shoulders, upper legs)
_SEED_BONES = ((1, 8), (1, 2), (1, 5), (8, 9), (8, 12), (0, 1))


def _head_seeds(ids: np.ndarray, person: np.ndarray, convention: str, min_pixels: int) -> np.ndarray:
    """(H, W) int32 markers: one label per head region of at least ``min_pixels``."""
    import cv2

    heads = HEAD_IDS.get(convention, ())
    if not heads:
        return np.zeros(ids.shape, np.int32)
    face_id = heads[-1]  # the face id is last in HEAD_IDS
    face = (ids == face_id) & person
    n, comp = cv2.connectedComponents(face.astype(np.uint8), connectivity=8)
    markers = np.zeros(ids.shape, np.int32)
    k = 0
    for c in range(1, n):
        m = comp == c
        if m.sum() >= min_pixels:
            k += 1
            markers[m] = k
    # hair / hat regions away from every face: the back of a head. A small one near a face is
    # that head's hair (a strand hanging beside the neck), not a person of its own.
    faces = markers > 0
    if faces.any():
        heights = [np.ptp(np.nonzero(markers == j)[0]) + 1 for j in range(1, k + 1)]
        near, small = 0.5 * float(np.median(heights)), 0.5 * faces.sum() / k
        to_face = cv2.distanceTransform((~faces).astype(np.uint8), cv2.DIST_L2, 5)
    other = np.isin(ids, heads[:-1]) & person
    n, comp = cv2.connectedComponents(other.astype(np.uint8), connectivity=8)
    for c in range(1, n):
        m = comp == c
        size = int(m.sum())
        if size < min_pixels:
            continue
        gap = float(to_face[m].min()) if faces.any() else math.inf
        if gap <= 2 or (gap <= near and size < small):
            continue  # touching a face (within 2 px), or small and near one
        k += 1
        markers[m] = k
    return _with_trunks(markers, person)


def _with_trunks(markers: np.ndarray, person: np.ndarray) -> np.ndarray:
    """Each head marker extended by a strip down to two head heights below it (its trunk): the
    watershed on the distance floods from the widest parts of the mask, so a seed must reach
    into them or one person's front takes the whole mask."""
    out = markers.copy()
    h, w = person.shape
    for k in range(1, int(markers.max()) + 1):
        ys, xs = np.nonzero(markers == k)
        if len(ys) == 0:
            continue
        hh, hw = ys.max() - ys.min() + 1, xs.max() - xs.min() + 1
        cx = int(round(xs.mean()))
        xa, xb = max(0, cx - hw // 4), min(w, cx + hw // 4 + 1)
        ya, yb = int(ys.max()) + 1, min(h, int(ys.max()) + 1 + 2 * hh)
        strip = out[ya:yb, xa:xb]
        strip[(strip == 0) & person[ya:yb, xa:xb]] = k
    return out


def _keypoint_seeds(people: list[np.ndarray], person: np.ndarray) -> np.ndarray:
    """(H, W) int32 markers: the trunk bones of each BODY_25 person, (25, 3) x, y, confidence."""
    import cv2

    markers = np.zeros(person.shape, np.int32)
    for k, kp in enumerate(people, start=1):
        canvas = np.zeros(person.shape, np.uint8)
        for a, b in _SEED_BONES:
            if kp[a, 2] > 0.1 and kp[b, 2] > 0.1:
                cv2.line(canvas, tuple(int(round(v)) for v in kp[a, :2]), tuple(int(round(v)) for v in kp[b, :2]), 1, 3)
        markers[(canvas > 0) & person & (markers == 0)] = k
    return markers


def _geodesic_voronoi(markers: np.ndarray, person: np.ndarray, vertical: float = VERTICAL_STEP) -> np.ndarray:
    """Each mask pixel labelled with the marker nearest to it along paths inside the mask, a
    vertical step costing ``vertical`` (a horizontal one 1)."""
    from skimage.graph import MCP_Geometric

    cost = np.where(person, 1.0, np.inf)
    best = np.full(person.shape, np.inf)
    out = np.zeros(person.shape, np.int32)
    for k in range(1, int(markers.max()) + 1):
        starts = np.argwhere(markers == k)
        if len(starts) == 0:
            continue
        d, _ = MCP_Geometric(cost, fully_connected=True, sampling=(vertical, 1.0)).find_costs(starts)
        nearer = d < best
        best[nearer], out[nearer] = d[nearer], k
    out[~person] = 0
    return out


def split_people(ids: np.ndarray, dig_labels: np.ndarray, convention: str, keypoint_people: list | None = None,
                 min_share: float = 0.1) -> np.ndarray:
    """(H, W) int instance map (0 background, 1..N people, 1 the largest) of a label map.

    Args:
        ids: (H, W) source label ids (heads are found by their ids).
        dig_labels: (H, W) DIG labels of the same map (the person mask is every non-background pixel).
        convention: the label convention of ``ids``.
        keypoint_people: optional list of (25, 3) BODY_25 arrays; when given, they seed the people
            instead of the heads.
        min_share: a person smaller than this share of the largest one is dropped (a hand or a
            shoulder of someone at the border).
    """
    import cv2

    person = dig_labels != BACKGROUND
    if not person.any():
        return np.zeros(ids.shape, np.int64)
    area = int(person.sum())
    min_pixels = max(16, int(0.002 * area))
    markers = _keypoint_seeds(keypoint_people, person) if keypoint_people else np.zeros(ids.shape, np.int32)
    if markers.max() == 0:
        markers = _head_seeds(ids, person, convention, min_pixels)
    # components of the mask with no seed are people of their own
    n, comp = cv2.connectedComponents(person.astype(np.uint8), connectivity=8)
    k = int(markers.max())
    for c in range(1, n):
        m = comp == c
        if not (markers[m] > 0).any():
            k += 1
            markers[m] = k
    inst = _geodesic_voronoi(markers, person)
    labels, counts = np.unique(inst[inst > 0], return_counts=True)
    order = np.argsort(-counts, kind="stable")
    out = np.zeros(ids.shape, np.int64)
    rank = 0
    for i in order:
        if counts[i] >= max(min_pixels, min_share * counts.max()):
            rank += 1
            out[inst == labels[i]] = rank
    return out
