"""The training loop (:mod:`dig_models.training`) on a tiny model: an interrupted and resumed
run equals an uninterrupted one bit for bit, and checkpoints are written atomically."""
import random

import numpy as np
import pytest
import torch

from dig_models.training import TrainLoop, seed_everything

STEPS = 20


def _loop(ck, **kw):
    """A 4 → 1 linear model fitted to noisy targets; each step reads every random source the
    loop restores: ``loop.rng``, ``loop.generator``, torch's, numpy's and Python's globals."""
    seed_everything(3)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Dropout(0.2), torch.nn.Linear(8, 1))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, [8, 15], 0.5)
    w = torch.nn.Parameter(torch.zeros(1))
    opt.add_param_group({"params": [w], "lr": 1e-2})
    loop = TrainLoop(STEPS, opt, sched, state={"model": model, "nested": {"w": w}}, checkpoint=ck, seed=5,
                     extra={"tag": "tiny"}, progress=False, log_every=4, **kw)

    def step(loop):
        x = torch.from_numpy(loop.rng.standard_normal((16, 4)).astype(np.float32))
        x = x + 0.1 * torch.randn(16, 4, generator=loop.generator) + 0.01 * torch.randn(16, 4)
        y = x.sum(1, keepdim=True) + float(np.random.normal()) * 0.01 + random.random() * 0.01
        loss = ((model(x) + w - y) ** 2).mean()
        loop.optimise(loss, clip_grad_norm=1.0)
        return {"loss": loss, "w": w.detach()}

    return loop, step


def _equal(a, b, path="ck"):
    assert type(a) is type(b), path
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            if k != "elapsed":
                _equal(a[k], b[k], f"{path}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _equal(x, y, f"{path}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b), path
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b), path
    else:
        assert a == b, path


def _load(path):
    return torch.load(path, weights_only=False)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    ck = tmp_path_factory.mktemp("full") / "checkpoint.pt"
    loop, step = _loop(ck)
    loop.run(step)
    assert loop.complete and loop.step == STEPS
    hist = _load(ck)["history"]
    assert [h["step"] for h in hist] == [1, 4, 8, 12, 16, 20] and hist[-1]["loss"] < hist[0]["loss"]
    return _load(ck)


@pytest.mark.parametrize("stops", [{"stop_at": 7}, {"stop_after": 13}, {"stop_at": 1}])
def test_interrupted_then_resumed_equals_uninterrupted(uninterrupted, tmp_path, stops):
    ck = tmp_path / "checkpoint.pt"
    loop, step = _loop(ck, **stops)
    loop.run(step)
    assert not loop.complete and loop.step == stops.get("stop_at", stops.get("stop_after"))
    assert _load(ck)["step"] == loop.step
    loop, step = _loop(ck, resume=True)
    assert loop.step == stops.get("stop_at", stops.get("stop_after"))
    loop.run(step)
    assert loop.complete
    _equal(uninterrupted, _load(ck))


def test_three_segments_and_resuming_a_finished_run(uninterrupted, tmp_path):
    ck = tmp_path / "checkpoint.pt"
    for kw in ({"stop_at": 5}, {"resume": True, "stop_after": 6}, {"resume": True}):
        loop, step = _loop(ck, **kw)
        loop.run(step)
    _equal(uninterrupted, _load(ck))
    loop, step = _loop(ck, resume=True)  # already complete: no steps, the same checkpoint and terms
    loop.run(step)
    assert loop.step == STEPS and loop.terms == uninterrupted["terms"]
    _equal(uninterrupted, _load(ck))


def test_checkpoint_write_is_atomic(uninterrupted, tmp_path, monkeypatch):
    """A write interrupted half-way leaves the previous checkpoint, which resumes exactly."""
    ck = tmp_path / "checkpoint.pt"
    real_save, calls = torch.save, []

    def interrupted_save(obj, f, *a, **k):
        calls.append(f)
        if len(calls) == 2:  # the step-10 checkpoint: half a file, then the process is stopped
            with open(f, "wb") as fh:
                fh.write(b"PK\x03\x04 partial")
            raise KeyboardInterrupt
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(torch, "save", interrupted_save)
    loop, step = _loop(ck, checkpoint_every=5)
    with pytest.raises(KeyboardInterrupt):
        loop.run(step)
    monkeypatch.setattr(torch, "save", real_save)
    assert loop.step == 10
    assert all(f != ck for f in calls)  # written under another name, then renamed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]
    assert _load(ck)["step"] == 5
    # a temporary file a killed process left behind is not read either
    (tmp_path / ".checkpoint.0badf00d.tmp.pt").write_bytes(b"PK\x03\x04 partial")
    (tmp_path / "checkpoint.pt.tmp").write_bytes(b"partial")
    loop, step = _loop(ck, resume=True, checkpoint_every=5)
    assert loop.step == 5
    loop.run(step)
    _equal(uninterrupted, _load(ck))


def test_unreadable_or_foreign_checkpoint_is_refused(tmp_path):
    ck = tmp_path / "checkpoint.pt"
    loop, step = _loop(ck, stop_at=3)
    loop.run(step)
    data = ck.read_bytes()
    ck.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="unreadable checkpoint.*delete it to start over"):
        _loop(ck, resume=True)
    ck.write_bytes(data)

    def other_run(c, path):
        if c["tag"] != "other":
            raise ValueError(f"{path}: another run's checkpoint")

    with pytest.raises(ValueError, match="another run's checkpoint"):
        _loop(ck, resume=True, on_load=other_run)
    loop, _ = _loop(ck)  # without resume the checkpoint is ignored
    assert loop.step == 0
