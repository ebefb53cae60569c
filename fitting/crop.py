"""The fit's window onto the photo: a crop around the selected person, with its camera.

A fit renders a crop around the person (plus a margin) resampled to ``--resolution``, so a
person who fills 30 % of the photo's height gets as many pixels as one who fills it. The crop
may reach past the photo's border: those pixels are unknown (:data:`fitting.labels.UNKNOWN`),
not background, so a body whose legs leave the frame is not pulled inside it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fitting.camera import Camera
from fitting.labels import BACKGROUND, UNKNOWN


@dataclass(frozen=True)
class Crop:
    """A window of the full photo in its pixels: top-left corner ``(x0, y0)`` (may be negative)
    and size ``width`` × ``height`` (may reach past the photo)."""

    x0: int
    y0: int
    width: int
    height: int

    def camera(self, full: Camera) -> Camera:
        """The full photo's camera seen through the window (same focal, shifted principal point)."""
        return Camera(full.fx, full.fy, full.cx - self.x0, full.cy - self.y0, self.width, self.height)

    def full_camera(self, cam: Camera, full_width: int, full_height: int) -> Camera:
        """Inverse of :meth:`camera` for a camera of this window at any resampling."""
        sx, sy = self.width / cam.width, self.height / cam.height
        return Camera(cam.fx * sx, cam.fy * sy, cam.cx * sx + self.x0, cam.cy * sy + self.y0, full_width, full_height)

    def to_crop_pixels(self, uv: np.ndarray, width: int, height: int) -> np.ndarray:
        """(..., 2) full-photo pixel coordinates → pixels of the window resampled to width × height."""
        s = np.array([width / self.width, height / self.height])
        return (np.asarray(uv, dtype=np.float64) - np.array([self.x0, self.y0])) * s

    def labels(self, labels: np.ndarray) -> np.ndarray:
        """The (height, width) window of an (H, W) DIG label map; outside the photo: unknown."""
        h, w = labels.shape
        out = np.full((self.height, self.width), UNKNOWN, dtype=labels.dtype)
        xa, ya, xb, yb = max(0, self.x0), max(0, self.y0), min(w, self.x0 + self.width), min(h, self.y0 + self.height)
        if xb > xa and yb > ya:
            out[ya - self.y0:yb - self.y0, xa - self.x0:xb - self.x0] = labels[ya:yb, xa:xb]
        return out

    def paste(self, image: np.ndarray, full_width: int, full_height: int, interpolation: str = "linear") -> np.ndarray:
        """An (h, w, ...) image of the window at any resampling → (full_height, full_width, ...) in the
        photo, zero outside the window."""
        import cv2

        mode = cv2.INTER_NEAREST if interpolation == "nearest" else cv2.INTER_LINEAR
        img = cv2.resize(np.ascontiguousarray(image), (self.width, self.height), interpolation=mode)
        if img.ndim < image.ndim:  # cv2 drops a trailing channel of size 1
            img = img[..., None]
        out = np.zeros((full_height, full_width) + img.shape[2:], dtype=img.dtype)
        xa, ya = max(0, self.x0), max(0, self.y0)
        xb, yb = min(full_width, self.x0 + self.width), min(full_height, self.y0 + self.height)
        if xb > xa and yb > ya:
            out[ya:yb, xa:xb] = img[ya - self.y0:yb - self.y0, xa - self.x0:xb - self.x0]
        return out

    def to_dict(self) -> dict:
        return {"x0": self.x0, "y0": self.y0, "width": self.width, "height": self.height}


def resample_window(window: np.ndarray, max_side: int) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) DIG labels of a window → ((H, W, 3) class masks, (H, W) known mask) for a render
    whose longest side is at most ``max_side``.

    A larger window is area-averaged (soft masks at the boundaries, as a render's coverage); a
    smaller one is enlarged by the largest whole factor k with k · side <= max_side, each pixel
    a k × k block. Why whole factors: nearest-neighbour resampling by a fraction such as 1.03
    shifts edges by up to half a pixel, and a thin arm's IoU drops by 0.03 against a render of
    the true body."""
    import cv2

    from fitting.labels import known_mask, one_hot

    h, w = window.shape
    masks, known = one_hot(window), known_mask(window)
    longest = max(h, w)
    if longest > max_side:
        s = max_side / longest
        size = (max(1, round(w * s)), max(1, round(h * s)))
        masks = cv2.resize(masks, size, interpolation=cv2.INTER_AREA)
        known = cv2.resize(known, size, interpolation=cv2.INTER_AREA)
        if masks.ndim == 2:  # cv2 drops a channel axis of size 1
            masks = masks[..., None]
        return np.ascontiguousarray(masks), np.ascontiguousarray(known)
    k = max(1, max_side // longest)
    if k > 1:
        masks = np.repeat(np.repeat(masks, k, 0), k, 1)
        known = np.repeat(np.repeat(known, k, 0), k, 1)
    return masks, known


def person_crop(labels: np.ndarray, margin: float = 0.1) -> Crop:
    """The window around every non-background pixel of ``labels`` (unknown ones included: hair and
    hats are part of the person's extent), widened by ``margin`` × the box's longer side on every
    side. ``margin < 0``: the whole photo."""
    h, w = labels.shape
    ys, xs = np.nonzero(labels != BACKGROUND)
    if margin < 0 or len(ys) == 0:
        return Crop(0, 0, w, h)
    x0, x1, y0, y1 = int(xs.min()), int(xs.max()) + 1, int(ys.min()), int(ys.max()) + 1
    m = int(math.ceil(margin * max(x1 - x0, y1 - y0)))
    return Crop(x0 - m, y0 - m, x1 - x0 + 2 * m, y1 - y0 + 2 * m)
