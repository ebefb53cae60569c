"""One draped garment sequence: a folder ``DIR/<seq_id>/``.

Files: ``template.obj`` (the canonical garment), ``garment.json`` (family, class, parameters, seed),
``frames.npz`` (``garment_vertices`` (T, N, 3) float32, ``betas`` (T, 6), ``pose`` (T, 31, 3),
``transl`` (T, 3), ``frame_index`` (T,) int64), ``meta.json`` (fps, seconds per frame, dropped
frames by reason, interpenetration stats) and ``DONE``, written last: a folder without it is
incomplete.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data.formats.mesh import load_obj
from dig_models.files import atomic_json, atomic_npz, write_mesh

FRAME_KEYS = ("garment_vertices", "betas", "pose", "transl", "frame_index")


@dataclass
class SequenceData:
    """A sequence in memory (numpy arrays; see the module docstring for shapes)."""

    template_vertices: np.ndarray
    template_faces: np.ndarray
    garment: dict
    frames: dict[str, np.ndarray]
    meta: dict

    @property
    def num_frames(self) -> int:
        return int(self.frames["garment_vertices"].shape[0])


def save_sequence(folder: str | Path, seq: SequenceData) -> None:
    """Write every file of a sequence into ``folder`` (created), ``DONE`` last."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fr = seq.frames
    n = len(seq.template_vertices)
    gv = np.asarray(fr["garment_vertices"], dtype=np.float32)
    if gv.ndim != 3 or gv.shape[1:] != (n, 3):
        raise ValueError(f"{folder}: garment_vertices must be (T, {n}, 3), got {gv.shape}")
    write_mesh(folder / "template.obj", seq.template_vertices, seq.template_faces)
    atomic_json(folder / "garment.json", seq.garment, indent=1)
    atomic_npz(folder / "frames.npz", garment_vertices=gv, betas=np.asarray(fr["betas"], np.float32),
               pose=np.asarray(fr["pose"], np.float32), transl=np.asarray(fr["transl"], np.float32),
               frame_index=np.asarray(fr["frame_index"], np.int64))
    atomic_json(folder / "meta.json", seq.meta, indent=1)
    (folder / "DONE").write_text("ok\n")


def load_sequence(folder: str | Path) -> SequenceData:
    """Read a complete sequence folder (one with ``DONE``)."""
    folder = Path(folder)
    if not (folder / "DONE").is_file():
        raise FileNotFoundError(f"{folder}: not a complete sequence folder (no DONE marker)")
    v, f = load_obj(folder / "template.obj")
    with np.load(folder / "frames.npz") as z:
        missing = set(FRAME_KEYS) - set(z.files)
        if missing:
            raise ValueError(f"{folder / 'frames.npz'}: missing arrays {sorted(missing)}")
        frames = {k: z[k] for k in FRAME_KEYS}
    if frames["garment_vertices"].shape[1] != len(v):
        raise ValueError(f"{folder}: frames have {frames['garment_vertices'].shape[1]} vertices, "
                         f"template.obj has {len(v)}")
    return SequenceData(v, f, json.loads((folder / "garment.json").read_text()), frames,
                        json.loads((folder / "meta.json").read_text()))
