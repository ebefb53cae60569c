"""Triangle meshes as OBJ text (``v x y z`` and 1-based ``f a b c`` lines only).

``save_obj`` is :func:`dig_models.files.write_mesh`, the project's one OBJ writer.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dig_models.files import write_mesh as save_obj  # noqa: F401 (the FORMATS writer)


def load_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an OBJ written by :func:`save_obj` (or any triangle OBJ): (N, 3) float64, (F, 3) int64."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such OBJ file")
    verts, faces = [], []
    with open(path) as fh:
        for ln, line in enumerate(fh, 1):
            parts = line.split()
            if not parts:
                continue
            try:
                if parts[0] == "v":
                    verts.append([float(x) for x in parts[1:4]])
                elif parts[0] == "f":
                    idx = [int(p.split("/")[0]) for p in parts[1:]]
                    if len(idx) != 3:
                        raise ValueError(f"face with {len(idx)} corners")
                    faces.append(idx)
            except ValueError as e:
                raise ValueError(f"{path}:{ln}: cannot parse {line.strip()!r} ({e})") from None
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3) - 1
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{path}: face indices out of range 1..{len(v)}")
    return v, f
