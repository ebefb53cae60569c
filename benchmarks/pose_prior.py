"""Figures of the pose prior's model card: retargeting error, held-out reconstruction,
energy vs random poses, and the keypoint-fit comparison. Printed, never asserted.

    python benchmarks/pose_prior.py [--poses DIR] [--name cmu_mb | --path WEIGHTS] [--skip-retargeting]
                                    [--energy-weights 3,10,30]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the keypoint fit lives with its test


def retargeting_figures(poses_dir: Path, body) -> dict:
    from data.poses import BVHClip, COMPARED_JOINTS, Retargeter, read_bvh

    rt = Retargeter.for_body(body)
    errs, angs, base, floor = [], [], [], []
    for f in sorted(poses_dir.glob("*.bvh")):
        clip = read_bvh(f)
        pose, _ = rt(clip)
        e, a = rt.joint_error(clip, pose)
        errs.append(e)
        angs.append(a)
        root_only = torch.cat([pose[:, :1], torch.zeros_like(pose[:, 1:])], 1)
        base.append(rt.joint_error(clip, root_only)[0])
        # the same clip's zero pose (a T-pose): only the skeletons' proportions differ
        zero = BVHClip(clip.path, clip.names, clip.parents, clip.offsets, clip.channels,
                       np.zeros((1, clip.motion.shape[1])))
        floor.append(rt.joint_error(zero, rt(zero)[0])[0])
    e = torch.cat(errs)
    return {"retarget_mean_mm": 1000 * float(e.mean()), "retarget_median_mm": 1000 * float(e.median()),
            "retarget_root_only_mm": 1000 * float(torch.cat(base).mean()),
            "retarget_zero_pose_floor_mm": 1000 * float(torch.cat(floor).mean()),
            "bone_direction_max_deg": float(torch.cat(angs).max()),
            "per_joint_mm": {n: round(1000 * float(v), 1) for n, v in zip(COMPARED_JOINTS, e.mean(0))},
            "num_frames": int(len(e))}


def _weights(text: str) -> list[float]:
    try:
        w = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        w = []
    if not w or not all(v > 0 for v in w):  # NaN fails too
        raise argparse.ArgumentTypeError(f"expected positive numbers separated by commas, got {text!r}")
    return w


def main() -> None:
    from data.poses import canonical_frames, default_poses_dir, load_bvh_corpus, split_corpus
    from dig_models.body import load_body_model
    from dig_models.pose_prior import load_pose_prior
    from dig_models.pose_prior_train import evaluate
    from test_pose_prior import keypoint_fit

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=Path, default=default_poses_dir())
    ap.add_argument("--name", default="cmu_mb")
    ap.add_argument("--path", type=Path, help="a .safetensors from `dig train pose-prior --out` (overrides --name)")
    ap.add_argument("--skip-retargeting", action="store_true", help="only the prior's figures")
    ap.add_argument("--energy-weights", default=[10.0], type=_weights,
                    help="comma-separated weights of the energy in the keypoint fit (default: 10)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    body = load_body_model("anny")
    out = {} if args.skip_retargeting else retargeting_figures(args.poses, body.double())
    body = body.float()
    prior = load_pose_prior(args.name, path=args.path)
    train, held = split_corpus(load_bvh_corpus(args.poses, body))
    x = held.poses.clone()
    x[:, 0] = 0.0
    out.update(evaluate(prior, x))
    from dig_models.pose_prior import geodesic_degrees

    # the 20 joints that carry the pose (hands, fingers, thumbs and toes are noisy or constant in CMU)
    main_joints = [i for i, n in enumerate(body.joint_names[1:], 1)
                   if not any(k in n for k in ("Hand", "Finger", "Thumb", "Toe"))]
    with torch.no_grad():
        out["recon_deg_mean_main_joints"] = float(geodesic_degrees(prior.reconstruct(x), x)[:, main_joints].mean())
        xt = train.poses.clone()
        xt[:, 0] = 0.0
        out["recon_deg_mean_training"] = float(geodesic_degrees(prior.reconstruct(xt), xt)[:, 1:].mean())
    _, cj = canonical_frames(body)
    kin = (cj.float(), body.canonical_rotations, body.parents, body.joint_names)
    gt = x[::5]
    weights = args.energy_weights
    # residual: the fit's pose_space='latent' schedule (z alone, then z and δ; tests/test_pose_prior.py)
    runs = [("none", None)] + [("energy", w) for w in weights] + [("latent", None), ("residual", None)]
    for mode, w in runs:
        t = time.perf_counter()
        e3, e2 = keypoint_fit(prior, kin, gt, mode, **({} if w is None else {"weight": w}))
        key = f"keypoint_fit_{mode}" + (f"_w{w:g}" if w is not None and weights != [10.0] else "")
        out[key] = {"joint_error_mm": round(e3, 1), "residual_px": round(e2, 2),
                    "seconds": round(time.perf_counter() - t, 1), "poses": len(gt)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
