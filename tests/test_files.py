"""dig_models.files: atomic writers leave the target whole and no temporary file; the OBJ
writer round-trips through every OBJ reader of the project."""
from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
import torch

from dig_models.files import (atomic_copy, atomic_json, atomic_npz, atomic_path, atomic_torch_save, atomic_write,
                              write_mesh)


def _mesh():
    rng = np.random.default_rng(0)
    v = (rng.normal(size=(60, 3)) * [0.4, 0.9, 3.0] + [0, 0, 2.5]).astype(np.float32)
    f = rng.integers(0, 50, size=(40, 3))  # vertices 50..59 unused: kept, in order
    return v, f


@pytest.mark.parametrize("as_torch", [False, True])
def test_write_mesh_round_trip(tmp_path, as_torch):
    import trimesh

    from data.cloth3d import read_obj
    from data.formats.mesh import load_obj

    v, f = _mesh()
    p = tmp_path / "m.obj"
    write_mesh(p, torch.from_numpy(v) if as_torch else v, torch.from_numpy(f) if as_torch else f, header="a header")
    assert p.read_text().startswith("# a header\nv ")
    for read in (load_obj, read_obj):
        rv, rf = read(p)
        assert rv.shape == v.shape  # 8 decimals: within float32's rounding, or 5e-9 m below 0.04 m
        np.testing.assert_allclose(rv, v, rtol=np.finfo(np.float32).eps, atol=5e-9)
        assert np.array_equal(rf, f)
    m = trimesh.load(p, process=False, force="mesh")  # eval_real's reader (it drops unused vertices)
    np.testing.assert_allclose(m.vertices[m.faces], v[f], rtol=np.finfo(np.float32).eps, atol=5e-9)
    assert [q.name for q in tmp_path.iterdir()] == ["m.obj"]


def test_write_mesh_without_faces(tmp_path):
    from data.formats.mesh import load_obj

    v, _ = _mesh()
    write_mesh(tmp_path / "p.obj", v, np.zeros((0, 3), np.int64))
    rv, rf = load_obj(tmp_path / "p.obj")
    np.testing.assert_allclose(rv, v, rtol=np.finfo(np.float32).eps, atol=5e-9)
    assert rf.shape == (0, 3)


def test_atomic_writers_contents(tmp_path):
    atomic_write(tmp_path / "a.txt", "é\n")
    assert (tmp_path / "a.txt").read_bytes() == "é\n".encode()
    atomic_write(tmp_path / "a.txt", b"\x00\x01")
    assert (tmp_path / "a.txt").read_bytes() == b"\x00\x01"
    obj = {"b": [1, 2.5], "a": {"c": None}}
    atomic_json(tmp_path / "x.json", obj, indent=1)
    assert (tmp_path / "x.json").read_text() == json.dumps(obj, indent=1)
    atomic_json(tmp_path / "y.json", obj, indent=None)
    assert (tmp_path / "y.json").read_text() == json.dumps(obj)
    atomic_copy(tmp_path / "x.json", tmp_path / "z.json")
    assert (tmp_path / "z.json").read_bytes() == (tmp_path / "x.json").read_bytes()
    atomic_npz(tmp_path / "s.npz", a=np.arange(3), b=np.float32(2))
    with np.load(tmp_path / "s.npz") as z:
        assert z["a"].tolist() == [0, 1, 2] and z["b"] == 2
    atomic_torch_save({"t": torch.ones(2)}, tmp_path / "deep" / "c.pt")
    assert torch.equal(torch.load(tmp_path / "deep" / "c.pt")["t"], torch.ones(2))
    assert zipfile.ZipFile(tmp_path / "deep" / "c.pt").namelist()[0].startswith("c.pt/")  # as torch.save("c.pt.tmp")
    assert [q.name for q in (tmp_path / "deep").iterdir()] == ["c.pt"]
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.txt", "deep", "s.npz", "x.json", "y.json", "z.json"]


def test_atomic_path_keeps_old_file_on_failure(tmp_path):
    p = tmp_path / "w.png"
    p.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_path(p) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".png" and tmp.name.startswith(".")
        tmp.write_bytes(b"half")
        raise RuntimeError("writer failed")
    assert p.read_bytes() == b"old"
    assert [q.name for q in tmp_path.iterdir()] == ["w.png"]
