"""`dig doctor`: what this installation can do, measured, not assumed."""
from __future__ import annotations

import os
import time
from pathlib import Path


def installed_weights() -> list[str]:
    """Names of the weight files shipped in ``dig_models/weights``."""
    root = Path(__file__).resolve().parent.parent / "dig_models" / "weights"
    if not root.is_dir():
        return []
    return sorted(str(p.relative_to(root)) for p in root.rglob("*.safetensors"))


def timed_test_render(size: int = 64, repeats: int = 3) -> tuple[float, float, float]:
    """Render an Anny body at ``size``² with gradients; returns (first, median, |grad|) seconds."""
    import torch

    from dig_models.body import load_body_model
    from fitting.camera import Camera
    from fitting.render import MaskRenderer, MeshInput, soft_iou_loss

    body = load_body_model("anny")
    cam = Camera.default(size, size, fov_y_deg=50.0)
    flip = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # face the camera, head up in the image
    with torch.no_grad():
        v0 = body().vertices[0] @ flip.T + torch.tensor([0.0, 0.0, 2.5])
    r = MaskRenderer(cam, num_classes=3, spp=4)
    target = r.render_target([MeshInput(v0, body.faces, 0)], spp=16)
    times, g = [], 0.0
    for i in range(repeats + 1):
        shift = torch.tensor([0.03, 0.0, 0.0], requires_grad=True)
        t = time.perf_counter()
        loss = soft_iou_loss(r.render([MeshInput(v0 + shift, body.faces, 0)], seed=i), target)
        loss.backward()
        times.append(time.perf_counter() - t)
        g = float(shift.grad.norm())
    rest = sorted(times[1:])
    return times[0], rest[len(rest) // 2], g


def run_doctor(out=print) -> int:
    """Print the report; returns the exit code (0 when a differentiable render worked)."""
    import torch

    from fitting.backend import init_mitsuba

    info = init_mitsuba("auto")
    import drjit as dr
    import mitsuba as mi

    out(f"mitsuba {mi.__version__}, drjit {dr.__version__}, torch {torch.__version__}")
    out(f"variant: {info.variant} ({info.device})")
    out(f"libLLVM: {info.libllvm or '-'}")
    t = time.perf_counter()
    from dig_models.body import load_body_model

    body = load_body_model("anny")
    out(f"body 'anny' (rig cmu_mb): {body.num_vertices} vertices, {body.faces.shape[0]} faces, "
        f"{body.num_joints} joints, loaded in {time.perf_counter() - t:.1f} s")
    smpl = os.environ.get("DIG_SMPL_MODEL")
    out(f"body 'smpl': {'file ' + smpl if smpl else 'available with your own model file: --body smpl:PATH'}")
    weights = installed_weights()
    out(f"weights: {', '.join(weights) if weights else 'none installed yet'}")
    first, median, g = timed_test_render()
    ok = g > 0 and torch.isfinite(torch.tensor(g)).item()
    out(f"64x64 differentiable render (forward+backward): first {first * 1000:.0f} ms, then {median * 1000:.0f} ms; "
        f"|dL/dt| = {g:.3g} ({'ok' if ok else 'NO GRADIENT'})")
    return 0 if ok else 1


def register(sub) -> None:
    """Add ``dig doctor`` to the CLI."""
    d = sub.add_parser("doctor", help="report the renderer, LLVM, body models, weights and a timed test render")
    d.set_defaults(func=lambda args: run_doctor())
