"""Pinhole camera in OpenCV conventions (x right, y down, z forward; world = camera frame)."""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

CAMERA_KEYS = ("fx", "fy", "cx", "cy", "width", "height")


@dataclass(frozen=True)
class Camera:
    """Intrinsics in pixels; the camera sits at the origin looking along +z.

    Pixel (u, v) of a point (X, Y, Z) is (fx X / Z + cx, fy Y / Z + cy), with the pixel
    centre of the top-left pixel at (0.5, 0.5) — i.e. ``cx = width / 2`` is the image centre.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        for k in ("fx", "fy"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"camera {k} must be a positive finite number, got {v!r}")
        for k in ("cx", "cy"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"camera {k} must be a finite number, got {v!r}")
        for k in ("width", "height"):
            v = getattr(self, k)
            if not (isinstance(v, int) and v > 0):
                raise ValueError(f"camera {k} must be a positive integer, got {v!r}")

    @staticmethod
    def default(width: int, height: int, fov_y_deg: float = 40.0) -> "Camera":
        """A centred camera with square pixels and the given vertical field of view."""
        f = 0.5 * height / math.tan(math.radians(fov_y_deg) / 2)
        return Camera(f, f, width / 2, height / 2, width, height)

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera for an image resampled to ``width`` × ``height``."""
        sx, sy = width / self.width, height / self.height
        return Camera(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height)

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """(..., 3) camera-frame points → (..., 2) pixel coordinates."""
        z = points[..., 2:3].clamp_min(1e-8)
        f = points.new_tensor([self.fx, self.fy])
        c = points.new_tensor([self.cx, self.cy])
        return points[..., :2] / z * f + c

    def to_dict(self) -> dict:
        return asdict(self)


def load_camera(path: str | Path) -> Camera:
    """Read CAMERA.json ``{"fx", "fy", "cx", "cy", "width", "height"}``.

    Raises:
        ValueError: naming the file and what is wrong with it.
    """
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: camera file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable camera JSON ({e})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: camera JSON must be an object with keys {', '.join(CAMERA_KEYS)}")
    missing = [k for k in CAMERA_KEYS if k not in d]
    if missing:
        raise ValueError(f"{path}: camera JSON lacks {', '.join(missing)} (needs {', '.join(CAMERA_KEYS)})")
    try:
        return Camera(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                      int(d["width"]), int(d["height"]))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: {e}") from None
