"""Throughput of `dig batch` with 1 and 2 local workers on tiny fits.

Makes ``--items`` upright-Anny silhouettes (64², simple labels, camera files), then runs
:func:`fitting.batch.run_batch` ``--repeats`` times per worker count into fresh output
folders and prints items per minute (median over the runs; wall time of the whole batch,
worker start-up included), the median per-item seconds inside the workers, and the ratio
2 workers / 1 worker. Threads per worker = cores // workers, as `dig batch` chooses.

    .venv/bin/python benchmarks/batch.py [--items 6] [--repeats 3] [--iters 6] [--resolution 64]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def make_items(root: Path, n: int) -> None:
    import numpy as np
    import roma
    import torch
    from PIL import Image

    from dig_models.body import load_body_model
    from fitting.camera import Camera
    from fitting.render import MaskRenderer, MeshInput

    body = load_body_model("anny")
    cam = Camera(160.0, 160.0, 32.0, 32.0, 64, 64)
    for i in range(n):
        pose = torch.zeros(1, 31, 3)
        r = roma.rotvec_to_rotmat(torch.tensor([math.pi, 0.0, 0.0])) @ roma.rotvec_to_rotmat(torch.tensor([0, 0.1 * i, 0]))
        pose[0, 0] = roma.rotmat_to_rotvec(r)
        with torch.no_grad():
            v = body(None, pose, torch.tensor([[0.02 * (i % 3 - 1), 0.1, 3.0]])).vertices[0]
        m = MaskRenderer(cam, 3, 4).render_target([MeshInput(v, body.faces, 0)], spp=16)
        d = root / f"item{i:03d}"
        d.mkdir(parents=True)
        Image.fromarray((m[..., 0].numpy() > 0.5).astype(np.uint8)).save(d / "seg.png")
        (d / "camera.json").write_text(json.dumps(cam.to_dict()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--items", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iters", type=int, default=6)
    ap.add_argument("--resolution", type=int, default=64)
    args = ap.parse_args()
    import torch

    from fitting.batch import FitJob, cores, list_items, run_batch
    from fitting.fit_command import FitFlags

    torch.set_num_threads(1)
    job = FitJob(labels="simple", fit=FitFlags(iters=args.iters, resolution=args.resolution))
    with tempfile.TemporaryDirectory(prefix="dig-bench-batch-") as tmp:
        tmp = Path(tmp)
        make_items(tmp / "in", args.items)
        items = list_items(tmp / "in")
        rates, per_item = {}, {}
        for workers in (1, 2):
            rates[workers], per_item[workers] = [], []
            for rep in range(args.repeats):
                out = tmp / f"out_w{workers}_{rep}"
                s = run_batch(items, out, job, workers=workers, show_progress=False)
                if s.failed:
                    raise RuntimeError(f"benchmark items failed: {s.failed}")
                rates[workers].append(60.0 * len(s.ok) / s.seconds)
                per_item[workers] += [json.loads((out / n / "batch.json").read_text())["seconds"] for n in s.ok]
                print(f"  workers {workers} run {rep + 1}: {rates[workers][-1]:.2f} items/min ({s.seconds:.1f} s)",
                      flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n{args.items} items, {args.iters} iterations at {args.resolution}², {cores()} cores, "
          f"load average {load:.1f} at the end; median of {args.repeats} runs")
    print("| workers | threads each | items/min | s per item (in worker) |")
    print("|---|---|---|---|")
    for w in (1, 2):
        print(f"| {w} | {max(1, cores() // w)} | {statistics.median(rates[w]):.2f} | "
              f"{statistics.median(per_item[w]):.2f} |")
    print(f"ratio 2 workers / 1 worker: {statistics.median(rates[2]) / statistics.median(rates[1]):.2f}")


if __name__ == "__main__":
    main()
