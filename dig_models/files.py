"""Atomic file writes and the one mesh writer.

Every writer here puts the data under a temporary name in the target's folder and renames it
onto the target (``os.replace``), so a reader sees the old file or the new one, never a part;
a failed write removes its temporary file. Imports nothing of the project.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix, for writers that pick the format by it)
    to write to; renamed onto ``path`` when the block ends without an exception."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write(path: str | Path, data: bytes | str) -> None:
    """Write bytes, or a str as UTF-8."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)


def atomic_json(path: str | Path, obj, *, indent: int | None) -> None:
    """``json.dumps(obj, indent=indent)``, no trailing newline."""
    atomic_write(path, json.dumps(obj, indent=indent))


def atomic_copy(src: str | Path, dst: str | Path) -> None:
    """Copy the bytes of ``src`` to ``dst``."""
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def atomic_npz(path: str | Path, **arrays) -> None:
    """``np.savez`` of ``arrays`` (uncompressed); ``path`` is used as given (no ``.npz`` added)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def atomic_torch_save(obj, path: str | Path) -> None:
    """``torch.save``; creates the parent folder.

    torch names the records inside the file after the file written (less its last suffix), so
    the temporary file is ``<name>.tmp`` in a temporary folder: the records are ``<name>/...``."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=f".{path.name}.") as folder:
        tmp = Path(folder) / (path.name + ".tmp")
        torch.save(obj, tmp)
        os.replace(tmp, path)


def _numpy(a) -> np.ndarray:
    return a.detach().cpu().numpy() if hasattr(a, "detach") else np.asarray(a)


def write_mesh(path: str | Path, vertices, faces, header: str | None = None) -> None:
    """A triangle mesh as OBJ (``v x y z`` with 8 decimals, 1-based ``f a b c``), atomically.

    Args:
        vertices: (V, 3) numpy or torch, any float type; the vertex order is kept.
        faces: (F, 3) integer indices into ``vertices`` (0-based).
        header: a comment for the first line (``# header``), or None.
    """
    import trimesh

    v = _numpy(vertices).astype(np.float64).reshape(-1, 3)
    f = _numpy(faces).astype(np.int64).reshape(-1, 3)
    if len(f):
        text = trimesh.exchange.obj.export_obj(trimesh.Trimesh(v, f, process=False, validate=False),
                                               include_normals=False, include_color=False, include_texture=False,
                                               header=header)
    else:  # trimesh writes an empty "f" line for a mesh without faces
        text = "".join(([f"# {header}\n"] if header is not None else []) + [f"v {x:.8f} {y:.8f} {z:.8f}\n" for x, y, z in v])
    atomic_write(path, text)
