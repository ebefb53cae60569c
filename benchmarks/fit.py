"""Seconds per full `dig fit` (256² masks, body + garments) with a breakdown per stage and
per component, median of ``--repeats`` fits, and the ratio to the closest-vertex-skinning
baseline fitted in the same run; also the final per-class IoU and the interpenetration
ratio (IR, % of garment area inside the body) of each garment.

    .venv/bin/python benchmarks/fit.py [--example examples/tshirt_trousers] [--repeats 3] [--iters N]
        [--skinning both|learned|closest] [--set FIELD=VALUE ...]

``latent_search_s`` is the whole search for the garments' starting codes; its marching cubes
and renders are also counted in ``marching_cubes_s`` and ``render_s``.

``--set`` overrides any :class:`fitting.fit.FitConfig` field (e.g. ``--set spp=2
--set max_garment_faces=6000``) to measure one idea against the defaults.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fitting.fit_command import fit_config, read_inputs, run_fit  # noqa: E402

COMPONENTS = ("marching_cubes_s", "skinning_mlps_s", "sdf_s", "body_s", "render_s", "backward_s", "interp_s",
              "collision_s", "latent_search_s", "limb_flips_s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--example", default="examples/tshirt_trousers")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iters", type=int, default=None)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--skinning", default="both", choices=("both", "learned", "closest"))
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="FitConfig override")
    args = ap.parse_args()
    try:  # as `dig fit` refuses them: --iters and --set iters >= 1, known --set fields
        cfg = fit_config(args.iters, args.resolution, overrides=args.set)
    except ValueError as e:
        print(f"benchmarks/fit.py: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    ex = Path(args.example)
    inputs = read_inputs(str(ex / "seg.png"), "cihp", camera=str(ex / "camera.json"), keypoints=str(ex / "keypoints.json"))
    rows = {}
    kinds = ("learned", "closest") if args.skinning == "both" else (args.skinning,)
    for skinning in kinds:
        runs = []
        for r in range(args.repeats):
            with tempfile.TemporaryDirectory() as d:
                res = run_fit(inputs, str(Path(d) / "out"), replace(cfg, seed=r), skinning=skinning, show_progress=False)
            runs.append(res)
        rows[skinning] = runs
    print(f"example {ex} ({', '.join(inputs.garments)}), {cfg.iters} iterations, {args.resolution}² masks, "
          f"median of {args.repeats}" + (f"; overrides {' '.join(args.set)}" if args.set else ""))
    print(f"{'':22}" + "".join(f"{k:>12}" for k in rows))
    keys = ["total_s", "global", "body", "garments", *COMPONENTS]
    med = {k: {key: statistics.median(r.seconds.get(key, 0.0) for r in runs) for key in keys} for k, runs in rows.items()}
    for key in keys:
        print(f"{key:22}" + "".join(f"{med[k][key]:>12.1f}" for k in rows))
    classes = sorted({c for runs in rows.values() for r in runs for c in r.iou})
    for c in classes:
        print(f"{'IoU ' + c:22}" + "".join(f"{statistics.median(r.iou.get(c, 0.0) for r in runs):>12.3f}"
                                           for runs in rows.values()))
    for k, runs in rows.items():
        ious = [sum(r.iou.values()) / len(r.iou) for r in runs]
        print(f"{'mean IoU ' + k:22}{statistics.median(ious):>12.3f}")
    garments = sorted({g for runs in rows.values() for r in runs for g in r.interpenetration})
    for g in garments:
        print(f"{'IR % ' + g:22}" + "".join(f"{statistics.median(r.interpenetration.get(g, 0.0) for r in runs):>12.2f}"
                                            for runs in rows.values()))
    if len(rows) == 2:
        print(f"ratio learned / closest (total): {med['learned']['total_s'] / med['closest']['total_s']:.2f}")


if __name__ == "__main__":
    main()
