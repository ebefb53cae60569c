"""The lowest garment CD the shipped models can reach on an eval synthetic folder: an oracle fit.

For each item of a ``dig eval synthetic`` folder, the garment's latent z is fitted not to the
label map but to the simulated garment itself, by the 3D Chamfer distance between the posed
garment (the ground-truth body fixed, everything else as in the image fit: extraction,
draping, collision step) and the simulated mesh. No image fit can beat the CD this reaches with
the same models, so it is the floor under the rows of the eval's table:

* ``learned``: our draping (learned skinning field + Δx_θ + collision step), starting from the
  ``ours_gt_body`` fit's z: the floor of ``ours_gt_body``;
* ``closest``: SMPLicit's draping (closest-body-vertex skinning, no collision step), starting
  from the ``smplicit`` fit's z: the floor of the ``smplicit`` and ``baseline`` rows.

    .venv/bin/python benchmarks/cd_floor.py OUT_OF_DIG_EVAL_SYNTHETIC [--iters 300] [--items 0,3] [--skinning both]

Prints per item and in the mean the image fit's CD and the oracle's, and the ratio of the
SMPLicit row to each of ours (the issue's target is ``smplicit`` CD / ``ours_gt_body`` CD ≥ 4);
writes ``cd_floor.json`` into the folder.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dig_models.files import atomic_json  # noqa: E402
from dig_models.garment_space import GARMENT_CLASSES  # noqa: E402
from fitting.fit import FitConfig  # noqa: E402
from fitting.fit_command import build_fitter, read_inputs  # noqa: E402

START = {"learned": "ours_gt_body", "closest": "smplicit"}  # the image fit each oracle starts from


def surface_samples(v: torch.Tensor, faces: torch.Tensor, count: int, gen: torch.Generator):
    """``count`` area-weighted (face, barycentric) samples of a mesh."""
    tri = v.detach()[faces]
    area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=-1)
    face = torch.multinomial(area + 1e-12, count, replacement=True, generator=gen)
    r1, r2 = torch.rand(count, generator=gen).sqrt(), torch.rand(count, generator=gen)
    return face, torch.stack([1 - r1, r1 * (1 - r2), r1 * r2], -1)


def points_at(v: torch.Tensor, faces: torch.Tensor, samples) -> torch.Tensor:
    """The samples' points on the mesh with vertices ``v``, differentiable w.r.t. ``v``."""
    face, bary = samples
    return (bary[..., None] * v[faces[face]]).sum(1)


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric Chamfer (m²) of two point sets, the metric's definition; the nearest
    neighbours found by k-d trees without gradient, the distances differentiable."""
    from scipy.spatial import cKDTree

    an, bn = a.detach().numpy(), b.detach().numpy()
    ia = torch.from_numpy(cKDTree(bn).query(an)[1])
    ib = torch.from_numpy(cKDTree(an).query(bn)[1])
    return (a - b[ia]).pow(2).sum(-1).mean() + (b - a[ib]).pow(2).sum(-1).mean()


def oracle(item: Path, garment: str, skinning: str, iters: int, lr: float, samples: int, trace: bool = False,
           check_every: int = 50) -> dict:
    """Fit z to the simulated garment; returns the start's and the oracle's CD (×1e-4, the
    eval's metric on the final full-resolution extraction)."""
    from dig_models.metrics import chamfer_distance

    start = json.loads((item / f"fit_{START[skinning]}" / "params.json").read_text())
    truth = dict(np.load(item / "truth.npz"))
    inputs = read_inputs(str(item / "seg.png"), "cihp", camera=str(item / "camera.json"),
                         body_init=str(item / "init_truth.json"), garments=garment)
    cfg = replace(FitConfig(), optimise_body=False, **({"collision_margin": 0.0} if skinning == "closest" else {}))
    fitter = build_fitter(inputs, cfg, skinning=skinning)[0]
    g = fitter.garments[garment]
    for m in (g.model.sdf, g.model.skinning, fitter.body):
        for q in (m.parameters() if m is not None else ()):
            q.requires_grad_(False)
    gt_v, gt_f = truth[f"{garment}_vertices"], truth[f"{garment}_faces"]
    gen = torch.Generator().manual_seed(0)
    gt = (torch.as_tensor(gt_v, dtype=torch.float32), torch.as_tensor(gt_f).long())
    target = points_at(*gt, surface_samples(*gt, samples, gen))

    def final_cd() -> float:
        fitter._extract(g, decimate=False)
        with torch.no_grad():
            _, posed, _ = fitter.render_all("final", 10 ** 6, render=False)
        return 1e4 * chamfer_distance(posed[garment].numpy(), g.faces.numpy(), gt_v, gt_f, count=20000)

    g.z = torch.tensor(start["garments"][garment]["z"], dtype=torch.float32)
    cd_start = final_cd()
    g.z.requires_grad_(True)
    opt = torch.optim.Adam([g.z], lr=lr)
    # the z kept is the one of the lowest CD by the eval's own metric, checked every
    # ``check_every`` iterations (the start included): the loss is taken on the decimated
    # fitting meshes, the metric on the final full-resolution extraction
    best = (cd_start, g.z.detach().clone())
    trace_rows = []
    for i in range(iters):
        for grp in opt.param_groups:  # cosine decay to a tenth: large steps first, then settle
            grp["lr"] = lr * (0.1 + 0.45 * (1 + math.cos(math.pi * i / iters)))
        if i % fitter.config.reextract_every == 0:
            fitter._extract(g)
            drawn = None  # new faces: new samples, kept until the next extraction (no noise between)
        _, posed, _ = fitter.render_all("garments", i, render=False)
        drawn = drawn or surface_samples(posed[garment], g.faces, samples, gen)
        loss = chamfer(points_at(posed[garment], g.faces, drawn), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (i + 1) % check_every == 0 or i + 1 == iters:
            z = g.z
            g.z = z.detach().clone()
            cd = final_cd()
            trace_rows.append((i + 1, 1e4 * float(loss.detach()), cd))
            if trace:
                print(f"  {i + 1:4d} sampled CD {trace_rows[-1][1]:.2f}, metric {cd:.2f}", flush=True)
            if cd < best[0]:
                best = (cd, g.z.clone())
            g.z = z
            fitter._extract(g)  # back to the fitting mesh (final_cd extracted at full resolution)
            drawn = None
    return {"start": cd_start, "oracle": best[0], "checks": trace_rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", help="a dig eval synthetic --out folder with ours_gt_body and smplicit fits")
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--lr", type=float, default=0.02, help="Adam step size of z, decayed to a tenth")
    ap.add_argument("--samples", type=int, default=8000, help="surface points per mesh in the oracle's loss")
    ap.add_argument("--items", default=None, help="comma-separated item numbers (default: all)")
    ap.add_argument("--skinning", default="both", choices=("both", "learned", "closest"))
    ap.add_argument("--trace", action="store_true", help="print the sampled CD and the metric at each check")
    args = ap.parse_args()
    torch.manual_seed(0)
    folder = Path(args.folder)
    items = sorted((folder / "items").glob("[0-9][0-9][0-9]_*"))
    if not items:
        raise SystemExit(f"{folder}: no dig eval synthetic items here (items/NNN_*)")
    if args.items:
        try:
            keep = {int(k) for k in args.items.split(",")}
        except ValueError:
            raise SystemExit(f"--items {args.items}: expected comma-separated item numbers") from None
        items = [p for p in items if int(p.name[:3]) in keep]
    kinds = ("learned", "closest") if args.skinning == "both" else (args.skinning,)
    out_file = folder / "cd_floor.json"
    settings = {"iters": args.iters, "lr": args.lr, "samples": args.samples}
    # resumable, per item and kind; only with the settings the file was started with
    record = json.loads(out_file.read_text()) if out_file.is_file() else {"settings": settings, "items": {}}
    if record.get("settings") != settings:
        raise SystemExit(f"{out_file}: made with {record.get('settings')}, this run has {settings}; "
                         "remove the file or use those settings")
    done = record["items"]
    print(f"{'item':44} {'garment':7}" + "".join(f" {k + ' fit':>12} {k + ' floor':>13}" for k in kinds))
    for item in items:
        rec = json.loads((item / "results.json").read_text())
        garment = rec["garment"]
        row = done.setdefault(item.name, {"garment": garment})
        for k in kinds:
            if k in row or not (item / f"fit_{START[k]}" / "params.json").is_file():
                continue
            t = time.perf_counter()
            row[k] = oracle(item, garment, k, args.iters, args.lr, args.samples, args.trace)
            row[k]["seconds"] = time.perf_counter() - t
            atomic_json(out_file, record, indent=2)
        print(f"{item.name:44} {garment:7}" + "".join(
            f" {row[k]['start']:12.2f} {row[k]['oracle']:13.2f}" if k in row else f" {'–':>12} {'–':>13}"
            for k in kinds), flush=True)
    rows = [done[p.name] for p in items if p.name in done]
    print()
    for garment in GARMENT_CLASSES:
        rs = [r for r in rows if r["garment"] == garment and all(k in r for k in kinds)]
        if not rs:
            continue
        mean = {k: {s: float(np.mean([r[k][s] for r in rs])) for s in ("start", "oracle")} for k in kinds}
        line = f"mean {garment} ({len(rs)} items):" + "".join(
            f"  {k} fit {mean[k]['start']:.2f}, floor {mean[k]['oracle']:.2f}" for k in kinds)
        if len(kinds) == 2:
            s, o = mean["closest"], mean["learned"]
            line += (f"; smplicit / ours_gt_body {s['start'] / o['start']:.2f}x, smplicit / our floor "
                     f"{s['start'] / o['oracle']:.2f}x, closest floor / our floor {s['oracle'] / o['oracle']:.2f}x")
        print(line)


if __name__ == "__main__":
    main()
