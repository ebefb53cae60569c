"""Which part of the draping puts garments inside the body? ED (mm) and IR (%) of the
ground-truth templates draped on recorded frames by variants that swap the learned parts
(𝒲(x), Δx_β, Δx_θ) for the closest body vertex's, with and without the collision step.

    .venv/bin/python benchmarks/skinning_variants.py [--garment upper] [--split easy|hard|train]
        [--garments 8] [--frames 3] [--skinning FILE] [--data datasets/dig_default]

``easy``: the TEST EASY frames (last 10 % of train sequences); ``train``: frames the deform
model trained on; ``hard``: the test_hard sequences. The ``simulation`` row is the recorded
garments' own IR; it tells which part of the draping (Δx_β, Δx_θ, the collision step) adds
interpenetration.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def frames_of(seq: dict, split: str, count: int):
    import torch

    from data.formats import easy_split_frames, load_sequence

    sd = load_sequence(seq["path"])
    sl = easy_split_frames(sd.num_frames)
    idx = np.arange(sd.num_frames)
    idx = idx[: sl.start] if split == "train" else idx[sl] if split == "easy" else idx
    idx = idx[np.linspace(0, len(idx) - 1, min(count, len(idx))).round().astype(int)]
    fr = {k: torch.from_numpy(np.asarray(sd.frames[k][idx], np.float32)) for k in ("garment_vertices", "betas", "pose", "transl")}
    return sd, fr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--garment", default="upper", choices=("upper", "lower"))
    ap.add_argument("--split", default="easy", choices=("easy", "hard", "train"))
    ap.add_argument("--garments", type=int, default=8, help="sequences used (default 8)")
    ap.add_argument("--frames", type=int, default=3, help="frames per sequence (default 3)")
    ap.add_argument("--skinning", help="skinning weights file (default: the shipped one)")
    ap.add_argument("--data", default="datasets/dig_default")
    a = ap.parse_args()

    import torch

    from dig_models.geometry.mesh_queries import MeshQuery, interpenetration_ratio
    from dig_models.body import load_body_model
    from dig_models.collision import push_out
    from dig_models.garment_model import load_skinning, weights_dir
    from dig_models.metrics import euclidean_distance
    from dig_models.skinning import DrapeInputs, closest_vertex_inputs, drape
    from dig_models.train_sdf import train_sequences

    torch.set_num_threads(1)
    body = load_body_model()
    sk, _ = load_skinning(a.skinning or weights_dir() / f"{a.garment}_skinning.safetensors")
    pd = sk.pose_displacement
    seqs = train_sequences(Path(a.data), a.garment, "test_hard" if a.split == "hard" else "train", need=())[:a.garments]
    rows: dict[str, list[tuple[float, float]]] = {}
    bq = None
    for seq in seqs:
        sd, fr = frames_of(seq, a.split, a.frames)
        x = torch.from_numpy(np.asarray(sd.template_vertices, np.float32))
        faces = np.asarray(sd.template_faces)
        with torch.no_grad():
            L, C = sk.prepare(body, x), closest_vertex_inputs(body, x)
        mix = lambda w, b, pm: DrapeInputs(L.points, w.skin_weights, b.top_index, b.top_weight, pm)  # noqa: E731
        variants = {
            "ours (learned W, dx_beta, dx_theta)": (L, pd),
            "ours without dx_theta": (mix(L, L, None), None),
            "learned W, closest dx_beta, + dx_theta": (mix(L, C, L.pose_matrices), pd),
            "closest W and dx_beta, + dx_theta": (mix(C, C, L.pose_matrices), pd),
            "baseline (closest vertex, no dx_theta)": (C, None),
        }
        for b in range(len(fr["betas"])):
            betas, pose, transl = fr["betas"][b:b + 1], fr["pose"][b:b + 1], fr["transl"][b:b + 1]
            gt = fr["garment_vertices"][b].numpy()
            with torch.no_grad():
                bo = body(betas, pose, transl)
            bv = bo.vertices[0]
            if bq is None:
                bq = MeshQuery(bv.numpy(), body.faces.numpy())
            else:
                bq.update(bv.numpy())
            for name, (inp, p) in variants.items():
                with torch.no_grad():
                    posed = drape(body, inp, betas, pose, bo, None, p)[0]
                    out = {name: posed}
                    if name.startswith("ours ("):
                        out["ours + collision step"] = push_out(posed, bv, body.faces)
                for k, v in out.items():
                    v = v.numpy()
                    rows.setdefault(k, []).append((euclidean_distance(v, gt), interpenetration_ratio(v, faces, bq)))
            rows.setdefault("simulation (recorded)", []).append((0.0, interpenetration_ratio(gt, faces, bq)))
    n = len(rows.get("simulation (recorded)", []))
    print(f"{a.garment}, {a.split} frames: {len(seqs)} sequences × ≤ {a.frames} frames = {n}")
    print(f"{'variant':42s} {'ED mm':>8s} {'IR %':>7s}")
    for k, v in rows.items():
        arr = np.array(v)
        print(f"{k:42s} {arr[:, 0].mean():8.1f} {arr[:, 1].mean():7.2f}")


if __name__ == "__main__":
    main()
