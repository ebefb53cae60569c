"""Differentiable per-class mask rendering with Mitsuba 3 (no rasteriser).

Each mesh is an ``area`` emitter whose RGB radiance is the one-hot colour of its class,
over a black ``diffuse`` BSDF, so a pixel's value is the fraction of its footprint
covered by the *visible* surface of that class: occlusion between meshes is real.
The ``prb_projective`` integrator with ``max_depth = 1`` (emission seen directly, no
emitter sampling) differentiates the visibility discontinuities (silhouettes) with
projective sampling; the continuous (``sppc``) and indirect-silhouette (``sppi``) terms
are switched off because constant emission has neither. Measured: the same gradients as
``direct_projective`` with ``sppi = 0``, and a backward pass about 30 % faster. Gradients reach the torch vertex
tensors through ``@dr.wrap(source='torch', target='drjit')``.

.. list-table:: Scene
   :header-rows: 1

   * - part
     - plugin and settings
   * - integrator
     - ``prb_projective``, ``max_depth: 1``, ``sppc: 0``, ``sppi: 0``
   * - sensor
     - ``perspective`` at the origin looking along +z, image y down (OpenCV axes);
       ``fov`` from fy, ``principal_point_offset_x/y`` from (cx, cy)
   * - film
     - ``hdrfilm``, ``rfilter: box``, ``sample_border: True``
   * - mesh ``mesh_k``
     - ``area`` emitter (radiance = class colour), ``diffuse`` BSDF (reflectance 0)

Mitsuba's ``area`` emitter emits on the front side only, so a triangle seen from behind is
black and hides what is behind it. Garments are seen from behind through their openings (a
collar, a trouser leg seen from below: single-sheet simulated cloth) and where a draped shell
folds; a segmentation labels those pixels as the garment. ``MeshInput.two_sided`` adds a
reversed copy of the mesh ``BACK_OFFSET`` behind it (along the vertex normals), in its own
*back slot* whose ``silhouette_sampling_weight`` is 0: it fills what the front side leaves
black, takes none of the silhouette samples, and carries no gradient (so it costs a scene update
of its triangles, ~75 ms per render and backward for two 6k-face garments at 192²; the fit uses it
for its final masks, not while optimising: ``FitConfig.two_sided_garments``). Measured on
the 20 items of ``dig eval synthetic --n 20`` (at b15ed6a): one-sided, 2.2 % of the simulated
garments' visible pixels (up to 13.7 % on a pair of shorts seen from below) were back faces
rendered as background, and 0.5–5.4 % of the fitted garments'.

Classes are packed three to a pass (RGB); C classes take ceil(C / 3) passes of the
same scene with other radiances, all inside one wrapped call. Mesh topology may change
between calls (marching cubes re-extracts garments): new ``faces`` and
``vertex_positions`` are written into the same mesh slots, which does not recompile
kernels per size. A camera with fx != fy is handled exactly by scaling world x by
fx / fy before rendering with focal length fy.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch

from dig_models.geometry.mesh_queries import vertex_normals
from fitting.backend import init_mitsuba
from fitting.camera import Camera

logger = logging.getLogger(__name__)

# A placeholder triangle behind the camera stands in for an empty mesh slot.
_HIDDEN_TRIANGLE = ((0.0, 0.0, -10.0), (1e-3, 0.0, -10.0), (0.0, 1e-3, -10.0))
BACK_OFFSET = 1e-3  # metres: the reversed copy of a two-sided mesh lies this far behind it


@dataclass(frozen=True)
class MeshInput:
    """One mesh to render.

    Args:
        vertices: (V, 3) float tensor, camera frame in metres; may require grad.
        faces: (F, 3) integer tensor of vertex indices.
        label: class index in ``[0, num_classes)``; channel ``label`` of the output.
        two_sided: the back side shows the class too (see the module doc); for garments,
            not for closed bodies. (Default: False)
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    label: int
    two_sided: bool = False


class MaskRenderer:
    """Soft per-class masks of triangle meshes, differentiable w.r.t. vertex positions.

    Parameter ``camera`` (:class:`Camera`): intrinsics and image size.

    Parameter ``num_classes`` (``int``): output channels C. (Default: 3)

    Parameter ``spp`` (``int``): samples per pixel of the primal render. (Default: 4)

    Parameter ``grad_spp`` (``int``): samples per pixel of the gradient pass (the silhouette
    samples of the projective integrator), 0: ``spp``. The backward pass costs ~0.6 µs per
    silhouette sample and kernel, two kernels, whatever the scene (body alone at 192²: 64 /
    108 / 206 ms at 1 / 2 / 4 spp on the 2-core machine), while the primal render's cost is
    mostly the scene update; so the gradient's sample count is set apart. (Default: 0)

    Parameter ``device`` (``str``): ``'auto'``, ``'cpu'`` or ``'cuda'``; the Mitsuba
    variant is chosen once per process by :func:`fitting.backend.init_mitsuba`.

    Example::

        r = MaskRenderer(Camera.default(128, 128), num_classes=3)
        masks = r.render([MeshInput(v_body, f_body, 0), MeshInput(v_shirt, f_shirt, 1)])
        loss = soft_iou_loss(masks, target)   # masks: (128, 128, 3)
        loss.backward()                        # gradients in v_body, v_shirt
    """

    # max_depth 1: emission seen directly, no emitter sampling (the BSDF is black);
    # sppc 0: constant emission has no interior derivative; sppi 0: no indirect silhouettes.
    # Only the primary-visibility (silhouette) term remains. benchmarks/render.py --compare
    # times it against DIRECT_PROJECTIVE: Mitsuba's direct_projective integrator, without
    # indirect silhouettes (sppi 0), the other integrator that differentiates visibility.
    INTEGRATOR = {"type": "prb_projective", "max_depth": 1, "sppc": 0, "sppi": 0}
    DIRECT_PROJECTIVE = {"type": "direct_projective", "sppi": 0}

    def __init__(self, camera: Camera, num_classes: int = 3, spp: int = 4, device: str = "auto", grad_spp: int = 0):
        self.integrator = dict(self.INTEGRATOR)
        if not isinstance(camera, Camera):
            raise TypeError(f"camera must be a fitting.camera.Camera, got {type(camera).__name__}")
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        if spp < 1:
            raise ValueError(f"spp must be >= 1, got {spp}")
        if grad_spp < 0:
            raise ValueError(f"grad_spp must be >= 0 (0: spp), got {grad_spp}")
        self.info = init_mitsuba(device)
        self.camera = camera
        self.num_classes = int(num_classes)
        self.spp = int(spp)
        self.grad_spp = int(grad_spp)
        self.num_passes = math.ceil(self.num_classes / 3)
        self._scene = None
        self._params = None
        self._slots = 0   # all mesh slots: front ones first, then back ones
        self._front = 0
        self._wrapped = self._make_wrapped()

    # ------------------------------------------------------------------ scene
    def _scene_dict(self, front: int, back: int) -> dict:
        import mitsuba as mi

        cam = self.camera
        fov_y = math.degrees(2.0 * math.atan(0.5 * cam.height / cam.fy))
        scene = {
            "type": "scene",
            "integrator": dict(self.integrator),
            "sensor": {
                "type": "perspective",
                "fov_axis": "y",
                "fov": fov_y,
                # Mitsuba measures the offset in film widths/heights, towards -x / -y of the image
                "principal_point_offset_x": (cam.width / 2 - cam.cx) / cam.width,
                "principal_point_offset_y": (cam.height / 2 - cam.cy) / cam.height,
                "near_clip": 1e-3,
                "far_clip": 1e4,
                "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=[0, 0, 1], up=[0, -1, 0]),
                "film": {
                    "type": "hdrfilm",
                    "width": cam.width,
                    "height": cam.height,
                    "rfilter": {"type": "box"},
                    "sample_border": True,
                    "pixel_format": "rgb",
                },
                "sampler": {"type": "independent", "sample_count": self.spp},
            },
        }
        for k in range(front + back):
            scene[f"mesh_{k}"] = self._placeholder_mesh(f"mesh_{k}", silhouettes=k < front)
        return scene

    @staticmethod
    def _placeholder_mesh(name: str, silhouettes: bool = True):
        import mitsuba as mi

        props = mi.Properties()
        if not silhouettes:  # a back slot: no silhouette samples (see the module doc)
            props["silhouette_sampling_weight"] = 0.0
        props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}})
        props["emitter"] = mi.load_dict({"type": "area", "radiance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}})
        mesh = mi.Mesh(name, 3, 1, props=props, has_vertex_normals=False, has_vertex_texcoords=False)
        p = mi.traverse(mesh)
        p["vertex_positions"] = mi.Float([c for v in _HIDDEN_TRIANGLE for c in v])
        p["faces"] = mi.UInt32([0, 1, 2])
        p.update()
        return mesh

    def _ensure_slots(self, front: int, back: int = 0) -> None:
        if self._scene is not None and front <= self._front and back <= self._slots - self._front:
            return
        import mitsuba as mi

        front = max(front, 4, self._front)
        back = max(back, 2, self._slots - self._front)  # room for two garments: no rebuild in a fit
        self._scene = mi.load_dict(self._scene_dict(front, back))
        self._params = mi.traverse(self._scene)
        self._slots, self._front = front + back, front
        self._slot_topology = ["unset"] * self._slots  # forces the first write of every slot
        self._slot_colour = [None] * self._slots  # the emitter radiance last written per slot
        logger.debug("mask scene built with %d front and %d back mesh slots", front, back)

    # --------------------------------------------------------------- wrapped
    def _make_wrapped(self):
        import drjit as dr
        import mitsuba as mi

        renderer = self

        @dr.wrap(source="torch", target="drjit")
        def render_drjit(vertices, faces, labels, spp, spp_grad, seed):
            # faces[k] is None where slot k keeps the topology it has: writing faces makes
            # Mitsuba rebuild the mesh's edge tables for silhouette sampling (~50 ms for the
            # 27k-triangle body), so only changed topologies are written
            params = renderer._params
            cam = renderer.camera
            sx = cam.fx / cam.fy
            n = len(vertices)
            for k in range(renderer._slots):
                key = f"mesh_{k}"
                if k < n and vertices[k] is not None:
                    v = vertices[k]
                    if sx != 1.0:
                        v = v * mi.TensorXf([sx, 1.0, 1.0])  # exact for fx != fy, see module doc
                    params[f"{key}.vertex_positions"] = dr.ravel(v)
                    if faces[k] is not None:
                        params[f"{key}.faces"] = mi.UInt32(dr.ravel(faces[k]))
                elif faces[k] is not None:  # the slot becomes (or is first made) a hidden triangle
                    params[f"{key}.vertex_positions"] = mi.Float([c for p in _HIDDEN_TRIANGLE for c in p])
                    params[f"{key}.faces"] = mi.UInt32([0, 1, 2])
            images = []
            for p in range(renderer.num_passes):
                for k in range(renderer._slots):
                    colour = [0.0, 0.0, 0.0]
                    c = labels[k] - 3 * p if labels[k] >= 0 else -1
                    if 0 <= c < 3:
                        colour[c] = 1.0
                    # an emitter written is an emitter the scene refreshes: only on a change
                    if renderer._slot_colour[k] != colour:
                        params[f"mesh_{k}.emitter.radiance.value"] = mi.Color3f(*colour)
                        renderer._slot_colour[k] = colour
                params.update()
                images.append(mi.render(renderer._scene, params, spp=spp, spp_grad=spp_grad,
                                        seed=seed + 2 * p, seed_grad=seed + 2 * p + 1))
            return tuple(images)

        return render_drjit

    # ----------------------------------------------------------------- public
    def _check(self, meshes: list[MeshInput]) -> None:
        if not meshes:
            raise ValueError("render() needs at least one mesh")
        for i, m in enumerate(meshes):
            if m.vertices.ndim != 2 or m.vertices.shape[-1] != 3:
                raise ValueError(f"mesh {i}: vertices must be (V, 3), got {tuple(m.vertices.shape)}")
            if m.faces.ndim != 2 or m.faces.shape[-1] != 3:
                raise ValueError(f"mesh {i}: faces must be (F, 3), got {tuple(m.faces.shape)}")
            if not 0 <= int(m.label) < self.num_classes:
                raise ValueError(f"mesh {i}: label {m.label} outside [0, {self.num_classes})")
            if m.faces.numel() and (int(m.faces.max()) >= m.vertices.shape[0] or int(m.faces.min()) < 0):
                raise ValueError(f"mesh {i}: face indices outside [0, {m.vertices.shape[0]})")
            if not torch.isfinite(m.vertices).all():
                raise ValueError(f"mesh {i}: vertices contain NaN or Inf")

    def render(self, meshes: list[MeshInput], seed: int = 0, spp: int | None = None) -> torch.Tensor:
        """Differentiable soft masks.

        Args:
            meshes: the meshes to draw, in any order (visibility decides occlusion).
            seed: sampler seed of the primal pass; the gradient pass uses ``seed + 1``.
                Vary it between optimisation steps to decorrelate the noise.
            spp: samples per pixel; default: the renderer's ``spp`` (and then its
                ``grad_spp`` for the gradient pass; with ``spp`` given, that too).

        Returns:
            (H, W, C) float32 tensor in [0, 1] on the vertices' device, differentiable
            w.r.t. every ``MeshInput.vertices`` that requires grad.
        """
        self._check(meshes)
        meshes = [m for m in meshes if m.faces.shape[0] > 0]
        backs = [m for m in meshes if m.two_sided]
        self._ensure_slots(len(meshes), len(backs))
        device = meshes[0].vertices.device if meshes else torch.device("cpu")
        # the CUDA variant exchanges CUDA tensors with torch; the LLVM one CPU tensors
        rdev = "cuda" if self.info.device == "cuda" else "cpu"
        slots = (meshes + [None] * (self._front - len(meshes))
                 + backs + [None] * (self._slots - self._front - len(backs)))
        verts, faces, labels = [], [], []
        for k, m in enumerate(slots):
            back = k >= self._front
            if m is None:
                verts.append(None)
            elif back:  # the reversed copy, BACK_OFFSET behind along the vertex normals, no gradient
                verts.append((m.vertices.detach() - BACK_OFFSET * vertex_normals(m.vertices.detach(), m.faces))
                             .to(rdev, torch.float32).contiguous())
            else:
                verts.append(m.vertices.to(rdev, torch.float32).contiguous())
            # topology key: the faces tensor itself (kept referenced, so never a recycled id)
            # and its in-place version counter; None: a hidden slot
            key = None if m is None else (m.faces, m.faces._version)
            old = self._slot_topology[k]
            same = (key is None and old is None) or (key is not None and isinstance(old, tuple)
                                                       and old[0] is key[0] and old[1] == key[1])
            if same:
                faces.append(None)
            elif m is None:
                faces.append(torch.zeros(0, 3, dtype=torch.int32))
            else:
                faces.append((m.faces.flip(1) if back else m.faces).to(rdev, torch.int32).contiguous())
            self._slot_topology[k] = key
            labels.append(int(m.label) if m is not None else -1)
        spp_grad = int(spp or self.grad_spp or self.spp)
        images = self._wrapped(verts, faces, labels, int(spp or self.spp), spp_grad, int(seed) * 4)
        out = torch.cat([im.to(device) for im in images], dim=-1)[..., : self.num_classes]
        return out.clamp(0.0, 1.0) if not out.requires_grad else out

    @torch.no_grad()
    def render_target(self, meshes: list[MeshInput], spp: int = 64, seed: int = 12345) -> torch.Tensor:
        """Non-differentiable high-spp masks, e.g. to make targets: (H, W, C) in [0, 1]."""
        meshes = [MeshInput(m.vertices.detach(), m.faces, m.label, m.two_sided) for m in meshes]
        return self.render(meshes, seed=seed, spp=spp).clamp(0.0, 1.0)



def soft_iou_loss(pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None,
                  eps: float = 1e-6) -> torch.Tensor:
    """Per-class soft IoU loss, 1 - sum(p t) / sum(p + t - p t), averaged over classes.

    Args:
        pred: (H, W, C) soft masks in [0, 1].
        target: (H, W, C) target masks in [0, 1].
        weights: optional (C,) class weights; classes absent from both images get
            weight 0 automatically.

    Returns:
        scalar tensor.
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ in shape")
    inter = (pred * target).sum(dim=(0, 1))
    union = (pred + target - pred * target).sum(dim=(0, 1))
    iou = inter / (union + eps)
    present = (union > eps).to(pred.dtype)
    w = present if weights is None else present * weights.to(pred)
    return ((1.0 - iou) * w).sum() / w.sum().clamp_min(eps)


def iou_per_class(pred: torch.Tensor, target: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """Hard IoU per class of binarised (H, W, C) masks; NaN for a class absent from both."""
    p = pred > threshold
    t = target > threshold
    inter = (p & t).sum(dim=(0, 1)).double()
    union = (p | t).sum(dim=(0, 1)).double()
    return torch.where(union > 0, inter / union.clamp_min(1), torch.full_like(union, float("nan")))
