"""``index.json``: the list of sequences of a dataset folder.

Layout: ``{"format": "dig-drape-v1", "sequences": [{"id", "class", "family", "split", "num_frames"}, ...],
"config": {...}}`` with ``class`` in {upper, lower, dress} and ``split`` in {train, test_hard}.
TEST EASY is not stored: it is the last 10 % of the frames of each train sequence
(:func:`easy_split_frames`).
"""
from __future__ import annotations

import json
from pathlib import Path

from dig_models.files import atomic_json

FORMAT = "dig-drape-v1"
SPLITS = ("train", "test_hard")


def easy_split_frames(num_frames: int) -> slice:
    """TEST EASY frames of a train sequence: its last 10 % (at least one frame)."""
    k = max(1, int(round(0.1 * num_frames)))
    return slice(num_frames - k, num_frames)


def save_index(path: str | Path, sequences: list[dict], config: dict | None = None) -> None:
    """Write the index atomically."""
    path = Path(path)
    for s in sequences:
        missing = {"id", "class", "family", "split", "num_frames"} - set(s)
        if missing:
            raise ValueError(f"{path}: sequence entry {s} lacks {sorted(missing)}")
    atomic_json(path, {"format": FORMAT, "sequences": sequences, "config": config or {}}, indent=1)


def load_index(path: str | Path) -> list[dict]:
    """The sequence entries of an ``index.json`` (or of the ``index.json`` in a dataset folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / "index.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no dataset index (run `dig data make`)")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if d.get("format") != FORMAT:
        raise ValueError(f"{path}: format {d.get('format')!r}, expected {FORMAT!r}")
    return list(d["sequences"])
