"""Forward+backward time of the differentiable mask renderer.

Prints a table: resolution × triangle count → median milliseconds of ``render`` plus
``backward`` of a soft-IoU loss (median of ``--repeats`` runs after one warm-up), and the
ratio to the 128² / ~10k-triangle case measured in the same run. ``--compare`` also times
``direct_projective`` (Mitsuba's other visibility-differentiating integrator, without indirect
silhouettes) on the same meshes and prints the ratio.

    .venv/bin/python benchmarks/render.py [--repeats 5] [--spp 4] [--compare]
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
    ap.add_argument("--compare", action="store_true", help="also time direct_projective")
    args = ap.parse_args()

    def timed(r, v, f, target):
        times = []
        for i in range(args.repeats + 1):
            vv = v.clone().requires_grad_(True)
            t = time.perf_counter()
            soft_iou_loss(r.render([MeshInput(vv, f, 0)], seed=i), target).backward()
            times.append(time.perf_counter() - t)
        return statistics.median(times[1:]) * 1000, times[0] * 1000

    rows = []
    for res in (128, 256, 512):
        cam = Camera.default(res, res, 40.0)
        r = MaskRenderer(cam, num_classes=3, spp=args.spp)
        d = None
        if args.compare:
            d = MaskRenderer(cam, num_classes=3, spp=args.spp)
            d.integrator = dict(MaskRenderer.DIRECT_PROJECTIVE)
        for tris in (10_000, 30_000, 100_000):
            v, f = sphere(tris)
            target = r.render_target([MeshInput(v + torch.tensor([0.05, 0.0, 0.0]), f, 0)], spp=16)
            med, first = timed(r, v, f, target)
            other = timed(d, v, f, target)[0] if d is not None else None
            rows.append((res, f.shape[0], med, first, other))
    base = rows[0][2]
    head = f"{'res':>5} {'triangles':>10} {'median ms':>10} {'first ms':>9} {'ratio':>6}"
    print(head + (f" {'direct_proj ms':>15} {'speed-up':>9}" if args.compare else ""))
    for res, nf, med, first, other in rows:
        line = f"{res:>4}² {nf:>10} {med:>10.1f} {first:>9.0f} {med / base:>6.2f}"
        print(line + (f" {other:>15.1f} {other / med:>9.2f}" if other is not None else ""))
    print(f"(spp {args.spp}, {torch.get_num_threads()} torch threads; ratio vs 128² / {rows[0][1]} triangles)")


if __name__ == "__main__":
    main()
