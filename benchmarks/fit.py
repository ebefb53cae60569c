"""Seconds per full `dig fit` (256² masks, body + garments) with a breakdown per stage and
per component, median of ``--repeats`` fits, and the ratio to the closest-vertex-skinning
baseline fitted in the same run; also the final per-class IoU and the interpenetration
ratio (IR, % of garment area inside the body) of each garment; and each component's compute
floor on this machine beside its seconds. ``--compare REV`` runs the fit of git revision REV
interleaved with the working tree's and prints both columns and their ratio.

    .venv/bin/python benchmarks/fit.py [--example examples/tshirt_trousers] [--repeats 3] [--iters N]
        [--skinning both|learned|closest] [--set FIELD=VALUE ...] [--no-floors]
        [--compare REV [--set-both]]

``latent_search_s`` is the whole search for the garments' starting codes; its marching cubes
and renders are also counted in ``marching_cubes_s`` and ``render_s``.

``--set`` overrides any :class:`fitting.fit.FitConfig` field (e.g. ``--set spp=2
--set max_garment_faces=6000``) to measure one idea against the defaults.

Floors. The benchmark counts the work the fit did, from outside the product (a global module
forward hook on every ``nn.Linear``, and wrappers around the methods each timer of
``Fitter.timing`` encloses, :data:`PATCHES`), and divides it by two rates measured at start-up:

* MLP work (``marching_cubes_s``, ``skinning_mlps_s``, ``sdf_s``, part of ``backward_s``):
  FLOPs of every ``nn.Linear`` call, 2·rows·in·out forward; in the backward pass 2·rows·in·out
  more for the input gradient where it flows and as much again for a weight gradient (the fit
  freezes the weights, so its backward costs 1× the forward FLOPs of the layers gradients pass
  through, not 2×), counted when autograd reaches the layer's output; plus the dense product
  w(x)·𝒲 (points × N_B × J) of :meth:`GarmentSkinning.prepare`. Divided by the best float32
  ``torch.mm`` rate of a 4096×W by W×W product (W = 128 and 256, the networks' widths) on the
  thread count each call ran on (the fit's ``torch_threads`` / ``extraction_threads``).
  Not counted: activations, the 13,718-way softmax and top-k of w(x), skimage's marching cubes,
  decimation, k-d trees; so a floor is a lower bound.
* Rays (``render_s``, part of ``backward_s``): pixels × samples per pixel × passes of every
  render, the primal pass in ``render_s`` and one ray per gradient sample (``grad_spp``) in
  ``backward_s`` (where Mitsuba's gradient pass runs); divided by the rays per second of
  ``scene.ray_intersect`` on 131,072 rays against a 20,000-triangle torus, in the fit's variant
  and Dr.Jit thread count. Not counted: the scene update (the BVH rebuilt per render), PRB's
  replay of the primal path and the silhouette sampling of the gradient pass; a lower bound again.
* ``latent_search_s`` and ``limb_flips_s`` enclose marching cubes, MLPs and renders: their floor
  is that of the counted work inside them.
* ``body_s`` (blend shapes and linear blend skinning of the body: gathers and small einsums, no
  network), ``interp_s`` and ``collision_s`` (point-to-mesh queries against the body): no work of
  a measured kind is counted, so they print "–".

``--compare REV`` extracts REV (``git archive REV | tar -x``) into a temporary folder and runs
each side's fits in a worker process of its own (this script with ``--worker``, PYTHONPATH set
to that side's tree, the working tree for the new side), old, new, old, new, … for
``--repeats`` rounds, so both see the same machine at about the same time; it prints the
median of each side and old/new. The worker imports only ``fitting.fit_command.fit_config,
read_inputs, run_fit`` from its tree (as at a33909d), and the floors of either side come from
the same counting. ``--set`` goes to the new side only (the old one may lack newer FitConfig
fields) unless ``--set-both``. ``--no-floors`` skips the counting and the rate probes.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from functools import partial
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

COMPONENTS = ("marching_cubes_s", "skinning_mlps_s", "sdf_s", "body_s", "render_s", "backward_s", "interp_s",
              "collision_s", "latent_search_s", "limb_flips_s")
STAGE_KEYS = ("total_s", "global", "body", "garments")

# (module, class, attribute, the Fitter.timing component whose timer encloses every call in a fit):
# work counted while a call runs is added to that component (and to any enclosing one). Update it
# when the fit moves a timer. MaskRenderer.render_target: the final masks, timed by no component.
PATCHES = (
    ("dig_models.garment_model", "GarmentModel", "canonical_mesh", "marching_cubes_s"),
    ("dig_models.sdf", "GarmentSDF", "value_and_normal", "skinning_mlps_s"),
    ("fitting.fit.garment_surface", "GarmentSurfaces", "_skinning_inputs", "skinning_mlps_s"),
    ("fitting.fit.garment_surface", "GarmentSurfaces", "_garment_points", "sdf_s"),
    ("fitting.fit.garment_surface", "_LazySurface", "backward", "sdf_s"),
    ("fitting.fit.latent_search", "LatentSearch", "choose_latents", "latent_search_s"),
    ("fitting.fit.limb_moves", "LimbMoves", "try_limb_flips", "limb_flips_s"),
    ("fitting.render", "MaskRenderer", "render_target", "final_masks"),
    ("torch", "Tensor", "backward", "backward_s"),
)
NETWORKS = {"GarmentSDF": "SDF", "SkinningWeightField": "w(x)"}  # module class -> name of its points count
MM_ROWS, MM_WIDTHS = 4096, (128, 256)
PROBE_RAYS, PROBE_TRIANGLES = 131072, 20000


# ------------------------------------------------------------------------------- counting
def mlp_flops(module, rows: int) -> int:
    """Forward FLOPs of ``rows`` points through every ``nn.Linear`` of ``module``: 2·rows·Σ in·out."""
    import torch

    return sum(2 * rows * m.in_features * m.out_features for m in module.modules() if isinstance(m, torch.nn.Linear))


class WorkCounter:
    """Counts the fit's work per component (see the module doc): ``counts[component][key]``
    with keys ``flops@T`` (MLP FLOPs on T torch threads), ``rays``, ``rays_grad``, ``renders``,
    ``triangles`` and ``pts SDF`` / ``pts w(x)`` / ``pts M(x)`` (points through each network).
    Work done outside every component goes to ``other``."""

    def __init__(self):
        self.stack: list[str] = []
        self.counts: dict[str, dict[str, int]] = {}
        self.missing: list[str] = []
        self._handles = []
        self._undo = []

    def reset(self) -> None:
        self.counts = {}

    def add(self, key: str, value: int) -> None:
        for ctx in dict.fromkeys(self.stack or ["other"]):
            c = self.counts.setdefault(ctx, {})
            c[key] = c.get(key, 0) + int(value)

    @contextlib.contextmanager
    def context(self, name: str):
        self.stack.append(name)
        try:
            yield
        finally:
            self.stack.pop()

    # ---------------------------------------------------------------- hooks
    def _forward_hook(self, mod, inp, out):
        import torch

        if isinstance(mod, torch.nn.Linear):
            x = inp[0]
            f = 2 * (x.numel() // mod.in_features) * mod.in_features * mod.out_features
            self.add(f"flops@{torch.get_num_threads()}", f)
            if torch.is_grad_enabled() and isinstance(out, torch.Tensor) and out.requires_grad:
                mult = int(x.requires_grad) + int(mod.weight.requires_grad)  # input and weight gradients
                if mult:
                    out.register_hook(partial(self._backward_flops, f * mult))
        elif type(mod).__name__ in NETWORKS and inp and isinstance(inp[0], torch.Tensor):
            self.add(f"pts {NETWORKS[type(mod).__name__]}", inp[0].numel() // 3)

    def _backward_flops(self, flops: int, grad):
        import torch

        self.add(f"flops@{torch.get_num_threads()}", flops)

    def install(self, patch_product: bool = True) -> "WorkCounter":
        """The global ``nn.Linear`` hook; with ``patch_product`` also the wrappers of :data:`PATCHES`
        (of whichever tree ``fitting`` is imported from; a missing one is listed in ``missing``)."""
        import torch

        self._handles.append(torch.nn.modules.module.register_module_forward_hook(self._forward_hook))
        if not patch_product:
            return self
        import importlib

        for mod_name, cls_name, attr, ctx in PATCHES:
            try:
                cls = getattr(importlib.import_module(mod_name), cls_name)
                self._wrap(cls, attr, self._in_context(ctx))
            except (ImportError, AttributeError):
                self.missing.append(f"{mod_name}.{cls_name}.{attr}")
        for mod_name, cls_name, attr, make in (("fitting.render", "MaskRenderer", "render", self._render_wrapper),
                                               ("dig_models.skinning", "GarmentSkinning", "prepare",
                                                self._prepare_wrapper)):
            try:
                self._wrap(getattr(importlib.import_module(mod_name), cls_name), attr, make)
            except (ImportError, AttributeError):
                self.missing.append(f"{mod_name}.{cls_name}.{attr}")
        return self

    def uninstall(self) -> None:
        for h in self._handles:
            h.remove()
        for cls, attr, orig in reversed(self._undo):
            setattr(cls, attr, orig)
        self._handles, self._undo = [], []

    def _wrap(self, cls, attr: str, make) -> None:
        import functools
        import inspect

        raw = inspect.getattr_static(cls, attr)
        static = isinstance(raw, staticmethod)
        fn = raw.__func__ if static else getattr(cls, attr)
        wrapper = functools.wraps(fn)(make(fn))
        self._undo.append((cls, attr, cls.__dict__[attr] if attr in cls.__dict__ else raw))
        setattr(cls, attr, staticmethod(wrapper) if static else wrapper)

    def _in_context(self, ctx: str):
        def make(fn):
            def wrapper(*a, **kw):
                with self.context(ctx):
                    return fn(*a, **kw)
            return wrapper
        return make

    def _render_wrapper(self, fn):
        """MaskRenderer.render: its rays (W·H·spp·passes), its triangles, and on the way back
        the gradient pass's rays (W·H·grad_spp·passes) when autograd reaches the masks."""
        def wrapper(renderer, meshes, seed=0, spp=None):
            timed = not self.stack or self.stack[-1] != "final_masks"
            with self.context("render_s") if timed else contextlib.nullcontext():
                out = fn(renderer, meshes, seed=seed, spp=spp)
                cam, passes = renderer.camera, getattr(renderer, "num_passes", 1)
                px = cam.width * cam.height * passes
                self.add("rays", px * int(spp or renderer.spp))
                self.add("renders", 1)
                self.add("triangles", sum(int(m.faces.shape[0]) * (2 if getattr(m, "two_sided", False) else 1)
                                          for m in meshes))
            if out.requires_grad:
                grad_spp = int(spp or getattr(renderer, "grad_spp", 0) or renderer.spp)
                out.register_hook(lambda g: self.add("rays_grad", px * grad_spp))
            return out
        return wrapper

    def _prepare_wrapper(self, fn):
        """GarmentSkinning.prepare: the product w(x)·𝒲 (N × N_B × J) and the points through M(x)."""
        def wrapper(sk, body, points, *a, **kw):
            import torch

            out = fn(sk, body, points, *a, **kw)
            n = points.numel() // 3
            nb, j = body.skinning_weights.shape[-2:]
            self.add(f"flops@{torch.get_num_threads()}", 2 * n * nb * j)
            if getattr(sk, "pose_displacement", None) is not None:
                self.add("pts M(x)", n)
            return out
        return wrapper


# ------------------------------------------------------------------------------- rates
def matmul_rate(threads: int, rows: int = MM_ROWS, widths=MM_WIDTHS, repeats: int = 20) -> float:
    """FLOP/s of the best float32 ``torch.mm`` of a rows×W by W×W product over ``widths``, on ``threads``."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        best = 0.0
        g = torch.Generator().manual_seed(0)
        for w in widths:
            a, b = torch.randn(rows, w, generator=g), torch.randn(w, w, generator=g)
            for _ in range(3):
                torch.mm(a, b)
            t = min(_timed(lambda: torch.mm(a, b)) for _ in range(repeats))
            best = max(best, 2 * rows * w * w / t)
        return best
    finally:
        torch.set_num_threads(old)


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def torus(triangles: int, radius: float = 0.5, tube: float = 0.2, z: float = 3.0):
    """(V, 3) float32 vertices and (F, 3) uint32 faces of a torus of about ``triangles`` faces
    at depth ``z``, its axis along the view (+z)."""
    import numpy as np

    n = max(3, round(math.sqrt(triangles)))  # around the ring
    m = max(3, round(triangles / 2 / n))     # around the tube
    u, v = np.meshgrid(np.arange(n) * 2 * np.pi / n, np.arange(m) * 2 * np.pi / m, indexing="ij")
    verts = np.stack([(radius + tube * np.cos(v)) * np.cos(u), (radius + tube * np.cos(v)) * np.sin(u),
                      z + tube * np.sin(v)], -1).reshape(-1, 3).astype(np.float32)
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    a, b = i * m + j, ((i + 1) % n) * m + j
    c, d = ((i + 1) % n) * m + (j + 1) % m, i * m + (j + 1) % m
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return verts, faces.astype(np.uint32)


def ray_rate(deterministic: bool = False, rays: int = PROBE_RAYS, triangles: int = PROBE_TRIANGLES,
             repeats: int = 5) -> tuple[float, dict]:
    """Rays per second of Mitsuba's ``scene.ray_intersect`` (the fit's variant, its Dr.Jit thread
    count: 1 with ``deterministic``) on ``rays`` camera rays against a torus of ``triangles``."""
    import numpy as np

    from fitting.backend import init_mitsuba

    info = init_mitsuba("auto")
    import drjit as dr
    import mitsuba as mi

    threads = dr.thread_count()
    if deterministic and info.device == "cpu":
        dr.set_thread_count(1)
    try:
        v, f = torus(triangles)
        mesh = mi.Mesh("probe", v.shape[0], f.shape[0], has_vertex_normals=False, has_vertex_texcoords=False)
        p = mi.traverse(mesh)
        p["vertex_positions"] = mi.Float(v.ravel())
        p["faces"] = mi.UInt32(f.ravel())
        p.update()
        scene = mi.load_dict({"type": "scene", "probe": mesh})
        xy = np.random.default_rng(0).uniform(-0.25, 0.25, (rays, 2)).astype(np.float32)  # ~half the rays hit
        d = np.concatenate([xy, np.ones((rays, 1), np.float32)], 1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        ray = mi.Ray3f(mi.Point3f(0.0, 0.0, 0.0), mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]))
        dr.eval(ray)
        dr.sync_thread()

        def once():
            si = scene.ray_intersect(ray)
            dr.eval(si.t)
            dr.sync_thread()
            return si

        for _ in range(2):
            si = once()
        hit = float(np.isfinite(np.array(si.t)).mean())
        t = min(_timed(once) for _ in range(repeats))
        return rays / t, {"variant": info.variant, "drjit_threads": dr.thread_count(), "triangles": int(f.shape[0]),
                          "rays": rays, "hit_fraction": hit}
    finally:
        dr.set_thread_count(threads)


class Rates:
    """The start-up probes: matmul FLOP/s per torch thread count (more measured on demand) and
    the ray throughput."""

    def __init__(self, threads: set[int], deterministic: bool):
        self.mm = {t: matmul_rate(t) for t in sorted(threads)}
        self.rays, self.ray_info = ray_rate(deterministic)

    def matmul(self, threads: int) -> float:
        if threads not in self.mm:
            self.mm[threads] = matmul_rate(threads)
        return self.mm[threads]

    def floor(self, c: dict | None) -> float | None:
        """Seconds of the counted work ``c`` at the measured rates; None when nothing was counted."""
        if not c:
            return None
        flops = {int(k.split("@")[1]): v for k, v in c.items() if k.startswith("flops@")}
        rays = c.get("rays", 0) + c.get("rays_grad", 0)
        if not any(flops.values()) and not rays:
            return None
        return sum(v / self.matmul(t) for t, v in flops.items()) + rays / self.rays

    def describe(self) -> str:
        mm = ", ".join(f"{r / 1e9:.1f} GFLOP/s on {t} thread{'s' * (t > 1)}" for t, r in self.mm.items())
        i = self.ray_info
        return (f"floors: float32 torch.mm {MM_ROWS}×W·W×W, best of W = {', '.join(map(str, MM_WIDTHS))}: {mm}; "
                f"Mitsuba {i['variant']} scene.ray_intersect, {i['rays']} rays ({i['hit_fraction']:.0%} hit) at a "
                f"{i['triangles']}-triangle torus, {i['drjit_threads']} Dr.Jit threads: {self.rays / 1e6:.2f} M rays/s")


def work_text(component: str, c: dict) -> str:
    """The counted work of one component, in words."""
    parts = [f"{k[4:]} {c[k] / 1e6:.3g} M pts" for k in ("pts SDF", "pts w(x)", "pts M(x)") if c.get(k)]
    flops = sum(v for k, v in c.items() if k.startswith("flops@"))
    if flops:
        parts.append(f"{flops / 1e9:.3g} GFLOP")
    if c.get("rays"):
        parts.append(f"{c['rays'] / 1e6:.3g} M rays")
    if c.get("rays_grad"):
        parts.append(f"{c['rays_grad'] / 1e6:.3g} M gradient rays")
    if component == "render_s" and c.get("renders"):
        parts.append(f"{c['renders']} renders, {c['triangles'] / c['renders'] / 1e3:.1f} k triangles each")
    return " · ".join(parts)


# ------------------------------------------------------------------------------- one fit
def fit_once(inputs, cfg, seed: int, skinning: str, counter: WorkCounter | None) -> dict:
    """One fit in this process (``fitting`` from whichever tree is imported): its seconds, IoU, IR
    and counted work."""
    from dataclasses import replace

    from fitting.fit_command import run_fit

    if counter is not None:
        counter.reset()
    with tempfile.TemporaryDirectory() as d:
        res = run_fit(inputs, str(Path(d) / "out"), replace(cfg, seed=seed), skinning=skinning, show_progress=False)
    return {"seconds": {k: float(v) for k, v in res.seconds.items()}, "iou": dict(res.iou),
            "interpenetration": {k: float(v) for k, v in res.interpenetration.items()},
            "counts": counter.counts if counter is not None else {}}


def config_of(iters, resolution, overrides):
    """``fit_config`` of the imported tree, validated; a tree whose fit_config predates ``overrides``
    gets them through ``config_overrides``."""
    from dataclasses import replace

    from fitting.fit_command import fit_config

    try:
        return fit_config(iters, resolution, overrides=list(overrides))
    except TypeError:
        cfg = fit_config(iters, resolution)
        if overrides:
            from fitting.fit import config_overrides

            cfg = replace(cfg, **config_overrides(list(overrides)))
        return cfg


def read_example(example: Path):
    from fitting.fit_command import read_inputs

    return read_inputs(str(example / "seg.png"), "cihp", camera=str(example / "camera.json"),
                       keypoints=str(example / "keypoints.json"))


def worker() -> None:
    """``--worker``: fits of the tree on PYTHONPATH. Reads a setup line then one JSON request per
    line from stdin, answers one JSON line each on stdout (the fit's own output goes to stderr)."""
    proto = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    sys.stdout = sys.stderr

    def reply(obj):
        proto.write(json.dumps(obj) + "\n")
        proto.flush()

    try:
        setup = json.loads(sys.stdin.readline())
        import fitting

        cfg = config_of(setup["iters"], setup["resolution"], setup["set"])
        inputs = read_example(Path(setup["example"]))
        counter = WorkCounter().install() if setup["floors"] else None
        reply({"fitting": str(Path(fitting.__file__).resolve().parent.parent), "garments": list(inputs.garments),
               "iters": cfg.iters, "missing": counter.missing if counter else [],
               "threads": sorted({getattr(cfg, "torch_threads", 0), getattr(cfg, "extraction_threads", 0)})})
    except Exception as e:  # a bad --set for this tree, a missing file: one line back
        reply({"error": f"{type(e).__name__}: {e}"})
        return
    for line in sys.stdin:
        req = json.loads(line)
        try:
            reply(fit_once(inputs, cfg, req["seed"], req["skinning"], counter))
        except Exception:
            reply({"error": traceback.format_exc()})


class Worker:
    """A ``--worker`` process fitting with the tree ``tree``."""

    def __init__(self, tree: Path, setup: dict):
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(tree)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        self.tree = tree
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker"], cwd=str(tree),
                                     env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.hello = self._ask(setup)
        if "error" not in self.hello and Path(self.hello["fitting"]) != tree.resolve():
            self.hello = {"error": f"the worker imported fitting from {self.hello['fitting']}, not {tree}"}

    def _ask(self, obj: dict) -> dict:
        self.proc.stdin.write(json.dumps(obj) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            return {"error": f"the worker for {self.tree} exited with status {self.proc.wait()}"}
        return json.loads(line)

    def fit(self, seed: int, skinning: str) -> dict:
        out = self._ask({"seed": seed, "skinning": skinning})
        if "error" in out:
            raise RuntimeError(f"fit of {self.tree} failed:\n{out['error']}")
        return out

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            self.proc.wait()


# ------------------------------------------------------------------------------- tables
def median(values) -> float:
    values = list(values)
    return statistics.median(values) if values else 0.0


def med_seconds(runs: list[dict]) -> dict[str, float]:
    return {k: median(r["seconds"].get(k, 0.0) for r in runs) for k in (*STAGE_KEYS, *COMPONENTS)}


def print_quality(columns: dict[str, list[dict]]) -> None:
    classes = sorted({c for runs in columns.values() for r in runs for c in r["iou"]})
    for c in classes:
        print(f"{'IoU ' + c:22}" + "".join(f"{median(r['iou'].get(c, 0.0) for r in runs):>12.3f}"
                                           for runs in columns.values()))
    for k, runs in columns.items():
        print(f"{'mean IoU ' + k:22}{median(sum(r['iou'].values()) / len(r['iou']) for r in runs):>12.3f}")
    garments = sorted({g for runs in columns.values() for r in runs for g in r["interpenetration"]})
    for g in garments:
        print(f"{'IR % ' + g:22}" + "".join(f"{median(r['interpenetration'].get(g, 0.0) for r in runs):>12.2f}"
                                            for runs in columns.values()))


def print_floors(label: str, runs: list[dict], rates: Rates) -> None:
    """Per component: median seconds, median floor, their ratio and the counted work (median per key)."""
    print(f"{label:22}{'seconds':>10}{'floor_s':>10}{'ratio':>8}   counted work")
    for comp in COMPONENTS:
        sec = median(r["seconds"].get(comp, 0.0) for r in runs)
        floors = [rates.floor(r["counts"].get(comp)) for r in runs]
        keys = {k for r in runs for k in r["counts"].get(comp, {})}
        c = {k: median(r["counts"].get(comp, {}).get(k, 0) for r in runs) for k in keys}
        if any(f is None for f in floors):
            print(f"{comp:22}{sec:>10.2f}{'–':>10}{'–':>8}")
            continue
        fl = median(floors)
        ratio = f"{sec / fl:>8.1f}" if fl > 0 else f"{'–':>8}"
        print(f"{comp:22}{sec:>10.2f}{fl:>10.3f}{ratio}   {work_text(comp, c)}")


def header(ex: Path, garments, iters: int, args) -> str:
    return (f"example {ex} ({', '.join(garments)}), {iters} iterations, {args.resolution}² masks, "
            f"median of {args.repeats}" + (f"; overrides {' '.join(args.set)}" if args.set else "")
            + (" (both sides)" if args.set and args.set_both else ""))


def run_here(args, cfg, ex: Path, rates: Rates | None) -> None:
    """The working tree's fits in this process."""
    inputs = read_example(ex)
    counter = WorkCounter().install() if rates is not None else None
    if counter is not None and counter.missing:
        print(f"not counted (no such method): {', '.join(counter.missing)}", file=sys.stderr)
    kinds = ("learned", "closest") if args.skinning == "both" else (args.skinning,)
    rows = {k: [fit_once(inputs, cfg, r, k, counter) for r in range(args.repeats)] for k in kinds}
    print(header(ex, inputs.garments, cfg.iters, args))
    print(f"{'':22}" + "".join(f"{k:>12}" for k in rows))
    med = {k: med_seconds(runs) for k, runs in rows.items()}
    for key in (*STAGE_KEYS, *COMPONENTS):
        print(f"{key:22}" + "".join(f"{med[k][key]:>12.1f}" for k in rows))
    print_quality(rows)
    if len(rows) == 2:
        print(f"ratio learned / closest (total): {med['learned']['total_s'] / med['closest']['total_s']:.2f}")
    if rates is not None:
        print(rates.describe())
        for k, runs in rows.items():
            print_floors(k, runs, rates)


def run_compare(args, ex: Path, rates: Rates | None) -> int:
    """REV's fits and the working tree's, interleaved in two worker processes."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", f"{args.compare}^{{commit}}"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout.strip()
    except subprocess.CalledProcessError:
        print(f"benchmarks/fit.py: error: --compare {args.compare}: no such git revision", file=sys.stderr)
        return 2
    kinds = ("learned", "closest") if args.skinning == "both" else (args.skinning,)
    with tempfile.TemporaryDirectory(prefix=f"dig_{rev}_") as tmp:
        old_tree = Path(tmp)
        archive = subprocess.Popen(["git", "archive", rev], cwd=ROOT, stdout=subprocess.PIPE)
        subprocess.run(["tar", "-x", "-C", str(old_tree)], stdin=archive.stdout, check=True)
        archive.stdout.close()
        if archive.wait() != 0:
            raise RuntimeError(f"git archive {rev} failed")
        base = {"example": str(ex), "iters": args.iters, "resolution": args.resolution, "floors": rates is not None}
        sides = {rev: Worker(old_tree, {**base, "set": args.set if args.set_both else []}),
                 "working": Worker(ROOT, {**base, "set": args.set})}
        try:
            for name, w in sides.items():
                if "error" in w.hello:
                    hint = " (--set-both passes --set to it)" if name == rev and args.set_both else ""
                    print(f"benchmarks/fit.py: error: {name}{hint}: {w.hello['error']}", file=sys.stderr)
                    return 2
                if w.hello["missing"]:
                    print(f"{name}: not counted (no such method): {', '.join(w.hello['missing'])}", file=sys.stderr)
            runs = {(name, k): [] for name in sides for k in kinds}
            for r in range(args.repeats):
                for k in kinds:
                    for name, w in sides.items():  # old, new, old, new, ...
                        runs[(name, k)].append(w.fit(r, k))
        finally:
            for w in sides.values():
                w.close()
    hello = sides["working"].hello
    print(header(ex, hello["garments"], hello["iters"], args) + f"; {rev} and the working tree interleaved")
    for k in kinds:
        cols = {name: runs[(name, k)] for name in sides}
        med = {name: med_seconds(rs) for name, rs in cols.items()}
        print(f"{k + ' skinning':22}" + "".join(f"{name:>12}" for name in cols) + f"{'old/new':>12}")
        for key in (*STAGE_KEYS, *COMPONENTS):
            o, n = med[rev][key], med["working"][key]
            ratio = f"{o / n:>12.2f}" if n > 0 else f"{'–':>12}"
            print(f"{key:22}{o:>12.1f}{n:>12.1f}{ratio}")
        print_quality(cols)
    if rates is not None:
        for t in {t for w in sides.values() for t in w.hello["threads"] if t > 0}:
            rates.matmul(t)
        print(rates.describe())
        for k in kinds:
            for name in sides:
                print_floors(f"{name} {k}", runs[(name, k)], rates)
    return 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--example", default="examples/tshirt_trousers")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iters", type=int, default=None)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--skinning", default="both", choices=("both", "learned", "closest"))
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="FitConfig override")
    ap.add_argument("--compare", metavar="REV", help="also fit git revision REV, interleaved, and print old/new")
    ap.add_argument("--set-both", action="store_true", help="with --compare: --set goes to REV's fits too")
    ap.add_argument("--no-floors", action="store_true", help="no work counting, no rate probes")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return worker()
    sys.path.insert(0, str(ROOT))
    try:  # as `dig fit` refuses them: --iters and --set iters >= 1, known --set fields
        cfg = config_of(args.iters, args.resolution, args.set)
    except ValueError as e:
        print(f"benchmarks/fit.py: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    ex = Path(args.example).resolve()
    import torch

    rates = None
    if not args.no_floors:
        threads = {t or torch.get_num_threads() for t in (cfg.torch_threads, cfg.extraction_threads)}
        rates = Rates(threads, cfg.deterministic)
    if args.compare:
        raise SystemExit(run_compare(args, ex, rates))
    run_here(args, cfg, ex, rates)


if __name__ == "__main__":
    main()
