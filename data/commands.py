"""`dig data ...`: garments, make (the draped dataset), preprocess (SDF samples and skinning
targets), import-cloth3d, show (a picture of a sequence).

This module owns the ``data`` group; ``preprocess`` and ``import-cloth3d`` are defined with their
implementation in :mod:`data.preprocess_commands`. Heavy imports (torch, warp, Newton) happen
inside the command functions so `dig --help` stays fast.
"""
from __future__ import annotations

import argparse
from pathlib import Path

# old spellings (argv words) → new, kept for one release (:func:`fitting.cli.resolve_alias`)
ALIASES = {("preprocess",): ("data", "preprocess"), ("cloth3d-import",): ("data", "import-cloth3d")}


def register(sub) -> None:
    """Add ``dig data`` and its sub-commands to the CLI."""
    from data import preprocess_commands

    p = sub.add_parser("data", help="procedural garments, physics-draped training data and its preprocessing")
    dsub = p.add_subparsers(dest="data_command", metavar="ACTION")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    g = dsub.add_parser("garments", help="write N procedural garments (OBJ) and a JSON of their parameters")
    g.add_argument("--n", type=int, required=True, help="number of garments (cycling through the 5 families)")
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--seed", type=int, default=0)
    g.set_defaults(func=_cmd_garments)

    m = dsub.add_parser("make", help="drape garments on moving bodies with Newton and write the dataset")
    m.add_argument("--out", default=None, help="dataset folder (default: datasets/dig_default in the repo)")
    m.add_argument("--config", default="default", choices=["default", "tiny"], help="preset (default: default)")
    m.add_argument("--n-upper", type=int, default=None, help="train upper garments (overrides the preset)")
    m.add_argument("--n-lower", type=int, default=None, help="train lower garments")
    m.add_argument("--n-hard-upper", type=int, default=None, help="TEST HARD upper garments")
    m.add_argument("--n-hard-lower", type=int, default=None, help="TEST HARD lower garments")
    m.add_argument("--n-skirt", type=int, default=None, help="train skirts (lower class; default 0)")
    m.add_argument("--n-dress", type=int, default=None, help="train dresses (dress class; default 0)")
    m.add_argument("--n-hard-skirt", type=int, default=None, help="TEST HARD skirts (default 0)")
    m.add_argument("--n-hard-dress", type=int, default=None, help="TEST HARD dresses (default 0)")
    m.add_argument("--frames", type=int, default=None, help="motion frames per sequence")
    m.add_argument("--seed", type=int, default=None)
    m.add_argument("--motion", choices=["cmu", "procedural"], default=None, help="motion source")
    m.add_argument("--workers", type=int, default=1, help="sequences simulated in parallel processes (default 1)")
    m.set_defaults(func=_cmd_make)

    preprocess_commands.register_data(dsub)  # preprocess, import-cloth3d

    s = dsub.add_parser("show", help="render a few draped frames of a sequence (body + garment) to a PNG")
    s.add_argument("seq", help="sequence folder DIR/<seq_id>")
    s.add_argument("--out", required=True, help="PNG to write")
    s.add_argument("--frames", type=int, nargs="*", default=None, help="frame numbers (default: 4 spread out)")
    s.add_argument("--size", type=int, default=360, help="panel height in pixels")
    s.set_defaults(func=_cmd_show)


def _cmd_garments(args: argparse.Namespace) -> int:
    from data.garments import write_garments

    if args.n < 1:
        raise ValueError(f"--n must be >= 1, got {args.n}")
    paths = write_garments(args.n, args.out, seed=args.seed)
    print(f"wrote {len(paths)} garments and garments.json to {args.out}")
    return 0


def _cmd_make(args: argparse.Namespace) -> int:
    import dataclasses

    import torch

    from data.make import CONFIGS, DEFAULT_OUT, make_dataset

    torch.set_num_threads(1)  # the CPU is shared; Newton/warp run single-threaded on it anyway
    cfg = CONFIGS[args.config]
    over = {k: getattr(args, k) for k in ("n_upper", "n_lower", "n_hard_upper", "n_hard_lower", "n_skirt", "n_dress",
                                          "n_hard_skirt", "n_hard_dress", "frames", "seed", "motion")
            if getattr(args, k) is not None}
    cfg = dataclasses.replace(cfg, **over)
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    make_dataset(Path(args.out) if args.out else DEFAULT_OUT, cfg, workers=args.workers)
    return 0


# --------------------------------------------------------------------------- show

def render_meshes(meshes: list[tuple], size: int = 360, view_yaw: float = 0.0):
    """Flat-shaded orthographic picture of triangle meshes, painter's algorithm with OpenCV.

    Args:
        meshes: list of (vertices (N, 3), faces (F, 3), rgb colour 0–255).
        size: image height; the width follows the content.
        view_yaw: rotation about y (radians) before projecting along −z.
    Returns:
        (H, W, 3) uint8 BGR image.
    """
    import cv2
    import numpy as np

    c, s = np.cos(view_yaw), np.sin(view_yaw)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    allv = np.concatenate([np.asarray(v) @ rot.T for v, _, _ in meshes])
    lo, hi = allv.min(0), allv.max(0)
    scale = 0.9 * size / max(hi[1] - lo[1], 1e-6)
    width = int((hi[0] - lo[0]) * scale / 0.9) + 1
    img = np.full((size, width, 3), 255, np.uint8)
    polys, depth, colours = [], [], []
    light = np.array([0.3, 0.5, 1.0]) / np.linalg.norm([0.3, 0.5, 1.0])
    for v, f, rgb in meshes:
        v = np.asarray(v) @ rot.T
        f = np.asarray(f)
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        shade = 0.25 + 0.75 * np.abs(n @ light)  # two-sided: open garments show their inside too
        xy = np.stack([(tri[..., 0] - lo[0]) * scale + 0.05 * width,
                       (hi[1] - tri[..., 1]) * scale + 0.05 * size], -1)
        polys.append(np.round(xy * 4).astype(np.int32))  # 2 bits of sub-pixel precision
        depth.append(tri[..., 2].mean(1))
        colours.append(shade[:, None] * np.asarray(rgb, float)[::-1][None])
    polys, depth, colours = np.concatenate(polys), np.concatenate(depth), np.concatenate(colours)
    for i in np.argsort(depth):  # far (−z) first
        cv2.fillConvexPoly(img, polys[i], colours[i].tolist(), lineType=cv2.LINE_AA, shift=2)
    return img


def _cmd_show(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np
    import torch

    from data.formats import load_sequence
    from dig_models.body import load_body_model
    from dig_models.files import atomic_write

    seq = load_sequence(args.seq)
    T = seq.num_frames
    if T == 0:
        raise ValueError(f"{args.seq}: the sequence has no recorded frames")
    frames = args.frames if args.frames else sorted({0, T // 3, (2 * T) // 3, T - 1})
    bad = [k for k in frames if not 0 <= k < T]
    if bad:
        raise ValueError(f"{args.seq}: frames {bad} out of range 0..{T - 1}")
    body = load_body_model("anny")
    fr = seq.frames
    with torch.no_grad():
        out = body(torch.as_tensor(fr["betas"][frames]), torch.as_tensor(fr["pose"][frames]),
                   torch.as_tensor(fr["transl"][frames]))
    bf = body.faces.numpy()
    colour = (70, 110, 200) if seq.garment.get("class") == "upper" else (60, 150, 90)
    panels = [render_meshes([(seq.template_vertices, seq.template_faces, colour)], args.size)]
    labels = ["template"]
    for i, k in enumerate(frames):
        panels.append(render_meshes([(out.vertices[i].numpy(), bf, (225, 190, 160)),
                                     (fr["garment_vertices"][k], seq.template_faces, colour)], args.size))
        labels.append(f"frame {k}")
    h = max(p.shape[0] for p in panels)
    for p, lab in zip(panels, labels):
        cv2.putText(p, lab, (5, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    img = np.concatenate([np.pad(p, ((0, h - p.shape[0]), (0, 0), (0, 0)), constant_values=255) for p in panels], 1)
    outp = Path(args.out)
    outp.parent.mkdir(parents=True, exist_ok=True)
    ok, encoded = cv2.imencode(outp.suffix or ".png", img)
    if not ok:
        raise RuntimeError(f"{args.out}: could not write the image")
    atomic_write(outp, encoded.tobytes())
    print(f"wrote {args.out} ({len(frames)} frames of {T})")
    return 0
