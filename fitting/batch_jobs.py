"""The worker side of `dig batch`: the fit options every item shares (:class:`FitJob`) and one
item's fit, from its input files' bytes to its output files' bytes (:func:`fit_payload`), run in a
local worker process or a Ray task.
"""
from __future__ import annotations

import io
import logging
import os
import shutil
import tempfile
import time
import traceback
from dataclasses import dataclass, replace
from pathlib import Path

from fitting.fit_command import FitFlags

logger = logging.getLogger("fitting.batch")  # the per-item logs name `dig batch`'s logger


@dataclass(frozen=True)
class FitJob:
    """Fit options shared by every item; item.json may override labels, garments, person,
    iters, resolution and seed. ``fit``: the fit flags (`dig batch` declares them as `dig fit` does)."""

    labels: str = "cihp"
    garments: str = "auto"
    device: str = "auto"
    body: str = "anny"
    weights: str | None = None
    skinning: str = "learned"
    fit: FitFlags = FitFlags()


_WORKER: dict = {}  # cache: threads already configured in this process


def setup_worker(threads: int, device: str = "auto") -> None:
    """Limit torch and Dr.Jit to ``threads`` threads in this process (once)."""
    if _WORKER.get("threads") == threads:
        return
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)
    import torch

    torch.set_num_threads(threads)
    from fitting.backend import init_mitsuba

    init_mitsuba(device)
    import drjit as dr

    dr.set_thread_count(threads)  # Dr.Jit's LLVM pool would otherwise use every core of the machine
    _WORKER["threads"] = threads


def exit_with_parent(parent_pid: int, interval: float = 0.5) -> None:
    """Pool initializer: end this worker when the driver dies (``kill -9`` leaves no orphans).

    A pool worker blocked on its task queue never notices a dead parent by itself, so a
    daemon thread polls the parent pid.
    """
    import threading

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(interval)
        os._exit(1)

    threading.Thread(target=watch, name="dig-batch-parent-watch", daemon=True).start()


def fit_payload(name: str, payload: dict, options: dict, job: FitJob, threads: int = 1) -> dict:
    """Fit one item from its input bytes; never raises for a bad item.

    Args:
        payload: role -> (original path, file bytes), as read by the driver.
        options: per-item overrides (:data:`ITEM_OPTIONS`).

    Returns:
        dict with ``item``, ``status`` ('ok' or 'failed'), ``error`` (one line, naming the
        original file), ``iou`` (class -> IoU), ``seconds``, ``files`` (output name -> bytes),
        ``log`` (text).
    """
    t0 = time.perf_counter()
    log = io.StringIO()
    handler = logging.StreamHandler(log)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    old_level = root.level
    root.setLevel(logging.INFO)
    tmp = Path(tempfile.mkdtemp(prefix="dig-batch-"))
    renames = {}
    try:
        logger.info("item %s on %s (pid %d, %d threads): options %s", name, os.uname().nodename, os.getpid(),
                    threads, options)
        setup_worker(threads, job.device)
        from fitting.fit_command import read_inputs, run_fit

        local = {}
        for role, (orig, data) in payload.items():
            p = tmp / "in" / role / Path(orig).name
            p.parent.mkdir(parents=True)
            p.write_bytes(data)
            local[role] = str(p)
            renames[str(p)] = orig
        opt = {"labels": job.labels, "garments": job.garments, **options}
        inputs = read_inputs(local["seg"], opt["labels"], local.get("photo"), local.get("inst"), opt.get("person"),
                             local.get("keypoints"), local.get("camera"), None, opt["garments"])
        inputs = replace(inputs, source=payload["seg"][0])
        cfg = replace(job.fit, **{k: opt[k] for k in ("iters", "resolution", "seed") if k in opt}).config()
        result = run_fit(inputs, str(tmp / "out"), cfg, job.body, job.device, job.weights, job.skinning,
                         show_progress=False)
        files = {p.name: p.read_bytes() for p in sorted((tmp / "out").iterdir()) if p.is_file()}
        iou = {k: float(v) for k, v in result.iou.items()}
        logger.info("item %s: IoU %s; fit %.1f s", name, iou, result.seconds["total_s"])
        return {"item": name, "status": "ok", "error": None, "iou": iou, "seconds": time.perf_counter() - t0,
                "files": files, "log": log.getvalue()}
    except Exception as e:  # noqa: BLE001 - failure isolation: any error of one item is that item's failure
        line = " ".join(str(e).split()) or type(e).__name__
        for local_path, orig in renames.items():  # name the user's file, not the worker's copy
            line = line.replace(local_path, orig)
        logger.info("item %s failed:\n%s", name, traceback.format_exc())
        return {"item": name, "status": "failed", "error": line, "iou": {}, "seconds": time.perf_counter() - t0,
                "files": {}, "log": log.getvalue()}
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        shutil.rmtree(tmp, ignore_errors=True)


def failure(name: str, error: str, seconds: float = 0.0, log: str = "") -> dict:
    """A result dict for an item that failed outside :func:`fit_payload`."""
    return {"item": name, "status": "failed", "error": error, "iou": {}, "seconds": seconds, "files": {},
            "log": log or f"{error}\n"}


def cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS
        return os.cpu_count() or 1
