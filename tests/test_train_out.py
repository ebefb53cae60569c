"""`dig train ...` writes into its run folder under runs/ unless --out names another file."""
from __future__ import annotations

from pathlib import Path

import pytest

from fitting.cli import build_parser


class _Stop(Exception):
    pass


def _out_of(argv, monkeypatch) -> Path:
    import dig_models.body
    import dig_models.pose_prior_train as ppt
    import dig_models.train_sdf as ts
    import dig_models.train_skinning as tk

    seen = {}

    def capture(name, index):
        def f(*a, **k):
            seen["out"] = Path(a[index])
            raise _Stop
        monkeypatch.setattr(*name, f)

    capture((ts, "train_sdf"), 3)
    capture((tk, "train_weights"), 3)
    capture((tk, "train_displacement"), 3)
    capture((ppt, "run_training"), 2)
    monkeypatch.setattr(dig_models.body, "load_body_model", lambda spec: None)
    args = build_parser().parse_args(argv)
    with pytest.raises(_Stop):
        args.func(args)
    return seen["out"]


@pytest.mark.parametrize("argv, default", [
    (["train", "sdf", "--garment", "upper"], "runs/sdf_upper_full/upper_sdf.safetensors"),
    (["train", "weights", "--garment", "lower"], "runs/weights_lower/lower_skinning.safetensors"),
    (["train", "displacement", "--garment", "upper"], "runs/displacement_upper/upper_skinning.safetensors"),
    (["train", "pose-prior"], "runs/pose_prior/cmu_mb.safetensors"),
])
def test_default_out_is_the_run_folder(argv, default, monkeypatch, tmp_path):
    assert _out_of(argv, monkeypatch) == Path(default)
    mine = tmp_path / "w.safetensors"
    assert _out_of(argv + ["--out", str(mine)], monkeypatch) == mine
