"""Forward+backward time of the differentiable mask renderer.

Prints a table: resolution × triangle count → median milliseconds of ``render`` plus
``backward`` of a soft-IoU loss (median of ``--repeats`` runs after one warm-up), and the
ratio to the 128² / ~10k-triangle case measured in the same run.

    .venv/bin/python benchmarks/render.py [--repeats 5] [--spp 4]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from fitting.camera import Camera  # noqa: E402
from fitting.render import MaskRenderer, MeshInput, soft_iou_loss  # noqa: E402


def sphere(faces_wanted: int, z: float = 2.5):
    """A UV sphere with about ``faces_wanted`` triangles, in front of the camera."""
    n = max(8, round((faces_wanted / 4) ** 0.5))
    m = trimesh.creation.uv_sphere(radius=0.6, count=[n, n])
    v = torch.tensor(m.vertices, dtype=torch.float32) + torch.tensor([0.0, 0.0, z])
    # outward faces: the camera-facing side is the front
    return v, torch.tensor(m.faces, dtype=torch.int64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--spp", type=int, default=4)
    args = ap.parse_args()
    rows = []
    for res in (128, 256, 512):
        r = MaskRenderer(Camera.default(res, res, 40.0), num_classes=3, spp=args.spp)
        for tris in (10_000, 30_000, 100_000):
            v, f = sphere(tris)
            target = r.render_target([MeshInput(v + torch.tensor([0.05, 0.0, 0.0]), f, 0)], spp=16)
            times = []
            for i in range(args.repeats + 1):
                vv = v.clone().requires_grad_(True)
                t = time.perf_counter()
                soft_iou_loss(r.render([MeshInput(vv, f, 0)], seed=i), target).backward()
                times.append(time.perf_counter() - t)
            rows.append((res, f.shape[0], statistics.median(times[1:]) * 1000, times[0] * 1000))
    base = rows[0][2]
    print(f"{'res':>5} {'triangles':>10} {'median ms':>10} {'first ms':>9} {'ratio':>6}")
    for res, nf, med, first in rows:
        print(f"{res:>4}² {nf:>10} {med:>10.1f} {first:>9.0f} {med / base:>6.2f}")
    print(f"(spp {args.spp}, {torch.get_num_threads()} torch threads; ratio vs 128² / {rows[0][1]} triangles)")


if __name__ == "__main__":
    main()
