"""Where a fit's body error comes from: centred MVE of the ``ours`` fits of an eval synthetic
folder, and the same with the true shape β or the true pose θ put in place of the fitted one.

    .venv/bin/python benchmarks/body_error.py EVAL_SYNTHETIC_DIR [--variant ours]

Why: it separates the shape's share of the body error from the pose's (figures:
``docs/results.md``). It also prints, per item and as means, the error of the global
orientation (degrees) of the pelvis, the head and the feet, and the pelvis' signed turn about
the camera's vertical (yaw).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import roma
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

JOINTS = ("Hips", "Head", "LeftFoot", "RightFoot")  # whose global orientation error is printed


def main() -> int:
    from dig_models.body import load_body_model
    from dig_models.metrics import mean_vertex_error

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("eval_dir", type=Path, help="a `dig eval synthetic` folder")
    p.add_argument("--variant", default="ours", help="the fit whose body is analysed (default ours)")
    a = p.parse_args()
    if not (a.eval_dir / "items").is_dir():
        print(f"{a.eval_dir}: not a `dig eval synthetic` folder (no items/)", file=sys.stderr)
        return 2
    body = load_body_model("anny")
    joints = [body.joint_index(n) for n in JOINTS]
    rows = []
    for item in sorted((a.eval_dir / "items").iterdir()):
        params = item / f"fit_{a.variant}" / "params.json"
        if not params.is_file():
            continue
        fit = json.loads(params.read_text())["body"]
        truth = np.load(item / "truth.npz")
        b, th, tr = (torch.tensor([fit[k]], dtype=torch.float32) for k in ("betas", "pose", "transl"))
        gb, gth, gtr = (torch.tensor(truth[k], dtype=torch.float32) for k in ("betas", "pose", "transl"))
        with torch.no_grad():
            true_out, fit_out = body(gb, gth, gtr), body(b, th, tr)
            gt = true_out.vertices[0]
            err = [mean_vertex_error(x.vertices[0], gt, centred=True)
                   for x in (fit_out, body(gb, th, tr), body(b, gth, gtr))]
            # G_j = W_j W_j(canonical)⁻¹, so the angle between two G_j is that between the world rotations
            g_fit, g_true = fit_out.transforms[0, joints, :3, :3], true_out.transforms[0, joints, :3, :3]
            angles = torch.rad2deg(roma.rotmat_geodesic_distance(g_fit, g_true)).tolist()
            rel = g_fit[0] @ g_true[0].T  # the pelvis' error in the camera frame (y down)
            yaw = math.degrees(math.atan2(float(rel[0, 2]), float(rel[2, 2])))
        rows.append(err + angles + [abs(yaw)])
        print(f"{item.name:44s} centred MVE {err[0]:6.1f} mm | true β {err[1]:6.1f} | true θ {err[2]:6.1f} | "
              + " ".join(f"{n} {v:5.1f}°" for n, v in zip(JOINTS, angles)) + f" | yaw {yaw:+6.1f}°")
    if not rows:
        print(f"{a.eval_dir}: no fit_{a.variant}/params.json under items/", file=sys.stderr)
        return 2
    m = np.mean(rows, 0)
    print(f"mean over {len(rows)} items: centred MVE {m[0]:.1f} mm | with the true β {m[1]:.1f} | with the true θ {m[2]:.1f}")
    print("mean global orientation error: " + ", ".join(f"{n} {v:.1f}°" for n, v in zip(JOINTS, m[3:-1]))
          + f"; |yaw| of the pelvis {m[-1]:.1f}°")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
