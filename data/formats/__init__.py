"""On-disk formats of the DIG datasets, one module per format (see data/README.md).

``FORMATS`` maps a format name to its ``(load, save)`` pair so tools can read any of them
by name; every ``save_*`` writes atomically (:mod:`dig_models.files`).
"""
from __future__ import annotations

from data.formats.index import easy_split_frames, load_index, save_index
from data.formats.mesh import load_obj, save_obj
from data.formats.sequence import SequenceData, load_sequence, save_sequence

FORMATS = {
    "obj": (load_obj, save_obj),
    "sequence": (load_sequence, save_sequence),
    "index": (load_index, save_index),
}

__all__ = ["FORMATS", "SequenceData", "easy_split_frames", "load_index", "load_obj", "load_sequence", "save_index",
           "save_obj", "save_sequence"]
