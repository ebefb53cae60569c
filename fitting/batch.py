"""`dig batch`: reconstruct a whole collection, resumable and failure-isolated.

INPUT is a folder with one sub-folder per item holding the `dig fit` inputs under fixed
names (:data:`FILE_NAMES`: ``seg.png`` required; ``photo.jpg`` or ``photo.png``,
``inst.png``, ``keypoints.json``, ``camera.json`` optional; ``item.json`` with per-item
options :data:`ITEM_OPTIONS`), or a CSV / JSONL manifest with one row per item (columns
``item``, ``seg``, ``photo``, ``inst``, ``keypoints``, ``camera`` and the option names;
paths relative to the manifest).

Output DIR::

    DIR/<item>/        exactly what `dig fit` writes, plus batch.json (the completion marker)
    DIR/logs/<item>.log  per-item log (inputs, result or traceback)
    DIR/summary.csv    item, status, IoU per class, seconds (rewritten after every item)
    DIR/failures.jsonl item, error line (failures of the latest run)
    DIR/index.html     every item's overlay thumbnail (DIR/gallery/), IoU and seconds, worst first,
                       and the failures' reasons (:mod:`fitting.gallery`; rewritten after every item)
    DIR/.lock          flock held by the running driver: one driver per DIR

Who writes what: the driver reads each item's input files and sends their *bytes* to a
worker (:mod:`fitting.batch_jobs`: a local process or a Ray task, possibly on another
machine); the worker fits in a private temporary folder and returns the output files' bytes;
only the driver writes DIR.
An item is committed by writing its files and, last, ``batch.json`` into a hidden
``DIR/.partial/`` folder, then renaming that folder to ``DIR/<item>`` (one atomic rename),
so ``DIR/<item>`` exists only complete. A rerun skips items whose marker exists and retries
everything else: after ``kill -9`` no item is lost or done twice.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import os
import shutil
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from dig_models.files import atomic_json, atomic_write
from fitting.batch_jobs import FitJob, cores, exit_with_parent, failure, fit_payload
from fitting.gallery import write_gallery, write_thumbnail
from fitting.labels import DIG_CLASSES

logger = logging.getLogger(__name__)

# role -> accepted file names inside an item folder (first match wins; two matches is an error)
FILE_NAMES = {"seg": ("seg.png",), "photo": ("photo.jpg", "photo.png"), "inst": ("inst.png",),
              "keypoints": ("keypoints.json",), "camera": ("camera.json",)}
ITEM_OPTIONS = {"person": int, "labels": str, "garments": str, "seed": int, "iters": int, "resolution": int}
MARKER = "batch.json"
RESERVED = {"logs"}


@dataclass(frozen=True)
class BatchItem:
    """One item: its input files by role (:data:`FILE_NAMES`), its options, or why it is broken."""

    name: str
    files: dict = field(default_factory=dict)     # role -> Path
    options: dict = field(default_factory=dict)   # subset of ITEM_OPTIONS
    error: str | None = None                      # found while listing: the item fails without a fit


# ---------------------------------------------------------------------------------------------
# Listing the items


def _check_options(opts: dict, source: str) -> dict:
    """Validate per-item options; raises ValueError naming ``source`` and the bad key."""
    bad = sorted(set(opts) - set(ITEM_OPTIONS))
    if bad:
        raise ValueError(f"{source}: unknown option(s) {', '.join(bad)}; allowed: {', '.join(ITEM_OPTIONS)}")
    out = {}
    for k, v in opts.items():
        if v is None or v == "":
            continue
        kind = ITEM_OPTIONS[k]
        try:
            if kind is int and (isinstance(v, bool) or (isinstance(v, float) and not v.is_integer())):
                raise ValueError
            out[k] = kind(v)
        except (TypeError, ValueError):
            raise ValueError(f"{source}: option {k} must be {kind.__name__}, got {v!r}") from None
    if out.get("iters", 1) < 1 or out.get("resolution", 16) < 16:
        raise ValueError(f"{source}: iters must be >= 1 and resolution >= 16, got {out}")
    return out


def _check_name(name: str, source: str) -> None:
    if not name or name.startswith(".") or "/" in name or "\\" in name or name in RESERVED:
        raise ValueError(f"{source}: item name {name!r} is not usable as a folder name")


def _folder_item(d: Path) -> BatchItem:
    files, problems = {}, []
    for role, names in FILE_NAMES.items():
        found = [d / n for n in names if (d / n).is_file()]
        if len(found) > 1:
            problems.append(f"{d}: both {' and '.join(p.name for p in found)}; keep one")
        elif found:
            files[role] = found[0]
    if "seg" not in files:
        problems.append(f"{d / 'seg.png'}: label map not found")
    opts = {}
    if (d / "item.json").is_file():
        try:
            raw = json.loads((d / "item.json").read_text())
            if not isinstance(raw, dict):
                raise ValueError(f"{d / 'item.json'}: must hold a JSON object")
            opts = _check_options(raw, str(d / "item.json"))
        except json.JSONDecodeError as e:
            problems.append(f"{d / 'item.json'}: not valid JSON ({e})")
        except ValueError as e:
            problems.append(str(e))
    return BatchItem(d.name, files, opts, problems[0] if problems else None)


def _manifest_rows(path: Path) -> list[dict]:
    text = path.read_text()
    if path.suffix.lower() == ".csv":
        rows = list(csv.DictReader(io.StringIO(text)))
        if rows and None in rows[0]:
            raise ValueError(f"{path}: a row has more cells than the header")
        return rows
    rows = []
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: line {i} is not valid JSON ({e.msg})") from None
        if not isinstance(row, dict):
            raise ValueError(f"{path}: line {i} must be a JSON object")
        rows.append(row)
    return rows


def _manifest_items(path: Path) -> list[BatchItem]:
    rows = _manifest_rows(path)
    known = {"item", *FILE_NAMES, *ITEM_OPTIONS}
    items = []
    for i, row in enumerate(rows, 1):
        where = f"{path}: row {i}"
        unknown = sorted(set(row) - known)
        if unknown:
            raise ValueError(f"{where}: unknown column(s) {', '.join(unknown)}; allowed: {', '.join(sorted(known))}")
        if not row.get("seg"):
            raise ValueError(f"{where}: the seg column is empty")
        name = str(row.get("item") or Path(str(row["seg"])).parent.name or f"item{i:04d}")
        _check_name(name, where)
        files, error = {}, None
        for role in FILE_NAMES:
            if row.get(role):
                p = Path(str(row[role]))
                files[role] = p if p.is_absolute() else path.parent / p
                if not files[role].is_file() and error is None:
                    error = f"{files[role]}: {role} file not found"
        try:
            opts = _check_options({k: row[k] for k in ITEM_OPTIONS if k in row}, where)
        except ValueError as e:
            opts, error = {}, error or str(e)
        items.append(BatchItem(name, files, opts, error))
    return items


def list_items(source: str | Path) -> list[BatchItem]:
    """The items of a batch folder or manifest, in a stable order.

    Raises ValueError / FileNotFoundError (the whole batch cannot start) for a missing
    INPUT, an unreadable manifest, duplicate names or no items; a broken *item* is
    returned with its ``error`` set instead, so that the other items still run.
    """
    source = Path(source)
    if not source.exists():
        raise FileNotFoundError(f"{source}: batch input not found")
    if source.is_dir():
        items = [_folder_item(d) for d in sorted(source.iterdir()) if d.is_dir() and not d.name.startswith(".")]
        for it in items:
            _check_name(it.name, str(source))
    elif source.suffix.lower() in (".csv", ".jsonl"):
        items = _manifest_items(source)
    else:
        raise ValueError(f"{source}: batch input must be a folder of item folders or a .csv / .jsonl manifest")
    if not items:
        raise ValueError(f"{source}: no items (expected one sub-folder, or row, per item)")
    seen = set()
    for it in items:
        if it.name in seen:
            raise ValueError(f"{source}: item name {it.name!r} appears twice")
        seen.add(it.name)
    return items


# ---------------------------------------------------------------------------------------------
# Local process pool


def local_pool_results(tasks, fn, workers: int, initializer=None, initargs=()):
    """Yield ``fn(*args)`` for each ``(key, args)`` in ``tasks`` as workers finish, in any order.

    At most ``workers`` tasks are in flight. When a worker process dies (crash, OOM kill),
    the pool is rebuilt; the tasks that were in flight are retried one at a time, so a task
    that kills its worker again is identified and yields ``failure(...)`` while the others
    complete.

    Yields:
        ``(key, result)``, where result is ``fn``'s return or a :func:`failure` dict.
    """
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    # spawn: the driver may hold threads (tqdm, Ray); forking those is unsafe
    make = lambda: ProcessPoolExecutor(workers, mp.get_context("spawn"), initializer, initargs)  # noqa: E731
    pending, suspects = iter(tasks), deque()  # pulled only when a worker is free
    pool, inflight, solo = make(), {}, False
    try:
        exhausted = False
        while not exhausted or suspects or inflight:
            if not inflight and suspects:
                key, args = suspects.popleft()
                inflight[pool.submit(fn, *args)] = (key, args)
                solo = True
            while not solo and not exhausted and len(inflight) < workers:
                task = next(pending, None)
                if task is None:
                    exhausted = True
                    break
                inflight[pool.submit(fn, *task[1])] = task
            if not inflight:
                continue
            done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                try:
                    res = fut.result()
                except BrokenProcessPool:
                    broken = True
                    continue
                yield inflight.pop(fut)[0], res
            if broken:
                if solo:
                    (key, _), = inflight.values()
                    yield key, failure(key, "worker process died while fitting this item (crash or out of memory)")
                else:
                    suspects.extend(inflight.values())
                inflight.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                pool, solo = make(), False
            elif solo and not inflight:
                solo = False
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


# ---------------------------------------------------------------------------------------------
# The driver: the only writer of DIR


def read_marker(out: Path, name: str) -> dict | None:
    """The completion marker of ``out/name`` or None when the item is not complete."""
    try:
        return json.loads((out / name / MARKER).read_text())
    except (OSError, json.JSONDecodeError):
        return None


class BatchWriter:
    """Commits results into DIR and keeps summary.csv / failures.jsonl / index.html current."""

    def __init__(self, out: Path, items: list[BatchItem]):
        self.out, self.items = out, items
        self.run_id = uuid.uuid4().hex[:12]
        self.partial = out / ".partial"
        (out / "logs").mkdir(parents=True, exist_ok=True)
        self._lock = _lock(out)  # before touching .partial: another driver may be committing into it
        shutil.rmtree(self.partial, ignore_errors=True)  # a killed run's uncommitted folders
        self.partial.mkdir()
        self.rows = {}
        self.skipped = []
        for it in items:
            m = read_marker(out, it.name)
            if m is not None:
                self.rows[it.name] = {"status": "ok", "iou": m.get("iou", {}), "seconds": m.get("seconds", 0.0)}
                self.skipped.append(it.name)
        self.failures: dict[str, str] = {}

    def commit(self, res: dict) -> None:
        name = res["item"]
        atomic_write(self.out / "logs" / f"{name}.log", res.get("log", ""))
        if res["status"] == "ok":
            tmp = self.partial / f"{name}.{uuid.uuid4().hex[:8]}"
            tmp.mkdir()
            for fname, data in res["files"].items():
                (tmp / fname).write_bytes(data)
            marker = {"item": name, "status": "ok", "iou": res["iou"], "seconds": round(res["seconds"], 3),
                      "run": self.run_id, "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
                      "files": sorted(res["files"])}
            atomic_json(tmp / MARKER, marker, indent=1)  # last: the folder is complete
            dest = self.out / name
            if dest.exists():  # a folder without marker (not ours: ours appear complete); set it aside
                shutil.move(str(dest), str(self.partial / f"{name}.stale.{uuid.uuid4().hex[:8]}"))
            os.replace(tmp, dest)  # the commit: one folder rename (a file write would use dig_models.files)
            self.failures.pop(name, None)
            if "overlay.png" in res["files"]:
                try:
                    write_thumbnail(self.out, name, res["files"]["overlay.png"])
                except ValueError as e:
                    logger.warning("%s: no gallery thumbnail (%s)", name, e)
        else:
            self.failures[name] = res["error"]
        self.rows[name] = {"status": res["status"], "iou": res["iou"], "seconds": res["seconds"]}
        self.write_tables()

    def write_tables(self) -> None:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["item", "status", *(f"iou_{c}" for c in DIG_CLASSES), "seconds"])
        for it in self.items:
            r = self.rows.get(it.name, {"status": "pending", "iou": {}, "seconds": None})
            w.writerow([it.name, r["status"], *(f"{r['iou'][c]:.4f}" if c in r["iou"] else "" for c in DIG_CLASSES),
                        "" if r["seconds"] is None else f"{r['seconds']:.2f}"])
        atomic_write(self.out / "summary.csv", buf.getvalue())
        lines = "".join(json.dumps({"item": n, "error": e}) + "\n" for n, e in self.failures.items())
        atomic_write(self.out / "failures.jsonl", lines)
        rows = [{"item": it.name, "error": self.failures.get(it.name),
                 **self.rows.get(it.name, {"status": "pending", "iou": {}, "seconds": None})} for it in self.items]
        write_gallery(self.out, rows, DIG_CLASSES)

    def close(self) -> None:
        shutil.rmtree(self.partial, ignore_errors=True)
        self._lock.close()  # releases the flock


def _lock(out: Path):
    """An exclusive lock on ``out/.lock`` (released by the OS if the driver is killed)."""
    import fcntl

    fh = open(out / ".lock", "a")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.close()
        raise RuntimeError(f"{out}: another dig batch is writing this folder (it holds {out / '.lock'})") from None
    return fh


@dataclass
class BatchSummary:
    ok: list[str]          # fitted in this run
    skipped: list[str]     # complete from an earlier run
    failed: dict           # item -> error line
    seconds: float

    def line(self, out) -> str:
        rate = 60.0 * len(self.ok) / self.seconds if self.seconds > 0 else 0.0
        s = (f"{out}: {len(self.ok) + len(self.skipped)} ok ({len(self.ok)} fitted, {len(self.skipped)} skipped "
             f"as complete), {len(self.failed)} failed; {self.seconds:.1f} s, {rate:.1f} items/min")
        return s + (f"; errors in {Path(out) / 'failures.jsonl'}" if self.failed else "")


def _payload(it: BatchItem) -> dict:
    """role -> (path, bytes); raises OSError naming an unreadable file."""
    out = {}
    for role, p in it.files.items():
        try:
            out[role] = (str(p), Path(p).read_bytes())
        except OSError as e:
            raise OSError(f"{p}: cannot read ({e.strerror or e})") from None
    return out


class BatchProgress:
    """The driver's progress: on a terminal a tqdm bar with each finished item's line above it;
    on anything else (a file, a pipe) only one line per finished item, ``batch: [k/N] <line>``."""

    def __init__(self, total: int, enabled: bool = True, stream=None):
        import sys

        from tqdm import tqdm

        self.stream = sys.stderr if stream is None else stream
        self.total, self.count = total, 0
        tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.bar = tqdm(total=total, desc="batch", unit="item", dynamic_ncols=True, file=self.stream) \
            if enabled and tty else None
        self.lines = enabled and not tty

    def item(self, msg: str, ok: int, failed: int) -> None:
        """One item finished: ``msg`` its line; ``ok`` / ``failed`` the counts so far."""
        self.count += 1
        if self.bar is not None:
            self.bar.write(msg)
            self.bar.update(1)
            self.bar.set_postfix(ok=ok, failed=failed)
        elif self.lines:
            print(f"batch: [{self.count}/{self.total}] {msg}", file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_batch(items: list[BatchItem], out: str | Path, job: FitJob = FitJob(), workers: int = 1,
              ray: str | None = None, show_progress: bool = True) -> BatchSummary:
    """Fit every item not yet complete in ``out``; returns what happened.

    Args:
        workers: local worker processes (each with ``cores() // workers`` threads), or with
            ``ray``, the number of items per machine's cores (task ``num_cpus``).
        ray: None (local pool), ``'auto'`` (start a local Ray cluster) or a cluster address.
    """
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    out = Path(out)
    t0 = time.perf_counter()
    ray_mod = started = None
    if ray:  # connect first: a bad address fails before DIR is touched
        from fitting.batch_ray import connect

        ray_mod, started = connect(ray)
    try:
        writer = BatchWriter(out, items)
    except BaseException:
        if started:
            ray_mod.shutdown()
        raise
    todo = [it for it in items if it.name not in writer.skipped]
    threads = max(1, cores() // workers)
    if workers > cores() and not ray:
        logger.warning("%d workers on %d cores: each gets 1 thread, the cores are oversubscribed", workers, cores())
    ok = []
    bar = BatchProgress(len(todo), show_progress)

    def done(res):
        writer.commit(res)
        if res["status"] == "ok":
            ok.append(res["item"])
            msg = ", ".join(f"{k} {v:.3f}" for k, v in res["iou"].items())
            msg = f"{res['item']}: ok, IoU {msg} ({res['seconds']:.1f} s)"
        else:
            msg = f"{res['item']}: FAILED: {res['error']}"
        logger.info(msg)
        bar.item(msg, len(ok), len(writer.failures))

    def tasks(runnable):
        # lazily: an item's input bytes are read only when a worker is about to take it
        for it in runnable:
            try:
                yield it.name, (it.name, _payload(it), it.options, job, threads)
            except OSError as e:
                done(failure(it.name, str(e)))

    try:
        for it in todo:
            if it.error:
                done(failure(it.name, it.error))
        runnable = [it for it in todo if not it.error]
        if runnable:
            if ray:
                from fitting.batch_ray import ray_results

                results = ray_results(tasks(runnable), ray_mod, threads)
            else:
                results = local_pool_results(tasks(runnable), fit_payload, min(workers, len(runnable)),
                                             exit_with_parent, (os.getpid(),))
            for _, res in results:
                done(res)
    finally:
        bar.close()
        writer.close()
        if started:
            ray_mod.shutdown()
    return BatchSummary(ok, writer.skipped, dict(writer.failures), time.perf_counter() - t0)


def _cmd_batch(args) -> int:
    import sys

    from fitting.fit_command import FitFlags

    flags = FitFlags.from_args(args)
    flags.config()  # bad flags fail before DIR is touched
    items = list_items(args.input)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder")
    job = FitJob(args.labels, args.garments, args.device, args.body, args.weights, args.skinning, flags)
    summary = run_batch(items, out, job, args.workers, args.ray, show_progress=not args.no_progress)
    print(f"dig batch: {summary.line(out)}", file=sys.stderr if summary.failed else sys.stdout)
    return 1 if summary.failed else 0


def register(sub) -> None:
    """Add ``dig batch`` to the CLI."""
    from fitting.fit_command import add_fit_config_flags

    p = sub.add_parser("batch", help="fit a folder or manifest of segmented photos (resumable; local pool or Ray)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("input", help="folder with one sub-folder per item (seg.png, photo.jpg|png, inst.png, "
                                 "keypoints.json, camera.json, item.json), or a .csv / .jsonl manifest")
    p.add_argument("--out", required=True, help="output folder (rerun with the same one to resume)")
    p.add_argument("--workers", type=int, default=min(4, cores()),
                   help="local worker processes (torch / Dr.Jit threads each = cores // workers); with --ray, "
                        "threads (CPUs) per task = cores // workers")
    p.add_argument("--ray", metavar="auto|ADDRESS", help="run items as Ray tasks: 'auto' starts a local cluster, "
                                                         "an address (host:port or ray://...) joins one")
    p.add_argument("--labels", default="cihp", choices=("cihp", "lip", "atr", "simple"), help="label convention")
    p.add_argument("--garments", default="auto", help="auto, upper, lower or upper,lower")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="Mitsuba device")
    p.add_argument("--body", default="anny", help="body model: anny or smpl:PATH")
    p.add_argument("--weights", help="folder with {class}_sdf/_skinning.safetensors (default: shipped); "
                                     "with Ray it must exist on every machine")
    p.add_argument("--skinning", default="learned", choices=("learned", "closest"))
    add_fit_config_flags(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_batch)
