"""Procedural garments on the canonical body: t-shirt, long-sleeve shirt, tank top, trousers, shorts,
skirt and dress.

A t-shirt, long sleeve, tank top, pair of trousers or shorts is built in the canonical space (mean
Anny body, β = 0, canonical A-pose; y up, facing +z, metres, pelvis at the origin) in four steps:

1. **Offset shell.** The unsigned distance D(x) to the part of the body the garment covers (torso
   and arms for upper garments, torso and legs for lower ones; head, hands and feet left out so the
   shell closes over them) is sampled on a grid; marching cubes extracts the level set
   D = gap + looseness, a closed surface that follows the body at that distance and bridges
   concavities (arm pits, crotch) as cloth does.
2. **Even triangulation.** Botsch–Kobbelt isotropic remeshing (gpytoolbox) to a target edge length.
3. **Openings.** A scalar *cut field* S(x) (> 0 where cloth is removed) made of smooth pieces —
   a collar plane and a scoop ellipsoid at the neck, half-spaces ∩ cylinders across each limb
   (sleeve / arm-hole / leg openings), a plane at the hem or the waist — is cut at S = 0 with
   linear interpolation along edges, which leaves one clean boundary loop per opening. The largest
   connected piece is kept and remeshed again (boundary included) so the openings are even too.
4. **Outside the body.** Any vertex closer than ``min_gap`` to the full body is pushed out along the
   distance gradient; the result is checked (interpenetration 0 %).

Skirts are no offset shell of the legs: a skirt is a lofted tube of its own from the waist down, a
dress an upper garment's bodice (its shell and cut here, the hem at the waist seam) with such a
skirt lofted from its hem loop, remeshed as one surface (data/skirts.py, which this module
imports; steps 2 and 4 are the same for them).

Everything is driven by :class:`GarmentParams`, sampled reproducibly from a seed.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from data.skirts import DRESS_FAMILIES, SKIRT_FAMILIES, dress_skirt, skirt_mesh, waist_seam_y

FAMILIES: dict[str, str] = {
    "tshirt": "upper", "longsleeve": "upper", "tank": "upper",
    "trousers": "lower", "shorts": "lower",
    "skirt": "lower", "dress": "dress",
}
# the families the default data sets cycle through (generate_set, `dig data make`), as before
# skirts and dresses existed; SKIRT_FAMILIES and DRESS_FAMILIES (data.skirts) are asked for by name
UPPER_FAMILIES = ("tshirt", "longsleeve", "tank")
LOWER_FAMILIES = ("trousers", "shorts")
# Openings per family: neck, 2 sleeves (or arm holes), hem | waist, 2 legs | waist, hem.
EXPECTED_LOOPS: dict[str, int] = {"tshirt": 4, "longsleeve": 4, "tank": 4, "trousers": 3, "shorts": 3,
                                  "skirt": 2, "dress": 4}
# sample_params' rng stream per family: the first five are the indices they had in sorted(FAMILIES)
# before skirts and dresses, so every existing seed still draws the same garment
_STREAMS: dict[str, int] = {"longsleeve": 0, "shorts": 1, "tank": 2, "trousers": 3, "tshirt": 4,
                            "skirt": 5, "dress": 6}
# GarmentParams fields only skirts and dresses use; params_to_json leaves them out for the others
_SKIRT_FIELDS = ("flare", "skirt_length", "waist_band", "bodice")

_HEAD = ("Neck1", "Head")
_HANDS = ("LeftHand", "LThumb", "LeftFingerBase", "LeftHandFinger1",
          "RightHand", "RThumb", "RightFingerBase", "RightHandFinger1")
_FEET = ("LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase")
_ARMS = ("LeftArm", "LeftForeArm", "RightArm", "RightForeArm") + _HANDS
_LEGS = ("LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg") + _FEET


@dataclass(frozen=True)
class GarmentParams:
    """Parameters of one garment; all shape parameters are in [0, 1] except the metric ones.

    Attributes:
        family: one of :data:`FAMILIES`.
        looseness: extra distance from the body in metres (on top of ``gap``), [0, 0.035].
        sleeve_length: upper only; 0 = shortest, 1 = longest sleeve of the family.
        torso_length: upper only; hem height, 0 = cropped (high), 1 = long (low).
        neckline: upper only; 0 = crew neck, 1 = deep scoop.
        waist_height: lower only; 0 = low rise, 1 = high rise.
        leg_length: lower only; 0 = shortest, 1 = longest leg of the family.
        gap: base distance of the cloth from the skin in metres.
        seed: the seed the parameters were drawn with (-1 when set by hand).
        flare: skirt and dress; 0 = pencil (follows the legs' hull), 0.15 = straight (falls from
            the hips), up to 0.6 A-line, 1 = flared (the hem widens with the distance below the hip).
        skirt_length: skirt: hem from mini (0, mid-thigh) to ankle (1); dress: knee (0) to ankle (1).
        waist_band: skirt only; the fitted band at the top, 0 = 2 cm to 1 = 6 cm high.
        bodice: dress only; the upper family whose neck and sleeves the bodice has: 'tank'
            (sleeveless), 'tshirt' (short sleeves) or 'longsleeve'. ``waist_height`` places the
            dress's waist seam, ``looseness`` eases bodice and skirt alike.
    """

    family: str
    looseness: float = 0.015
    sleeve_length: float = 0.5
    torso_length: float = 0.5
    neckline: float = 0.3
    waist_height: float = 0.5
    leg_length: float = 0.5
    gap: float = 0.012
    seed: int = -1
    flare: float = 0.3
    skirt_length: float = 0.5
    waist_band: float = 0.5
    bodice: str = "tank"

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f"unknown garment family {self.family!r}; expected one of {sorted(FAMILIES)}")
        if not 0.0 <= self.looseness <= 0.05:
            raise ValueError(f"looseness must be in [0, 0.05] m, got {self.looseness}")
        for name in ("sleeve_length", "torso_length", "neckline", "waist_height", "leg_length", "flare",
                     "skirt_length", "waist_band"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if self.bodice not in UPPER_FAMILIES:
            raise ValueError(f"bodice must be one of {UPPER_FAMILIES}, got {self.bodice!r}")

    @property
    def garment_class(self) -> str:
        return FAMILIES[self.family]


def sample_params(family: str, seed: int) -> GarmentParams:
    """Draw a garment of ``family`` reproducibly from ``seed`` (each family its own rng stream)."""
    rng = np.random.default_rng([seed, _STREAMS[family]] if family in _STREAMS else seed)
    u = rng.uniform(size=6)
    extra = {}
    if family in SKIRT_FAMILIES + DRESS_FAMILIES:  # drawn after the six, so those keep their meaning
        w = rng.uniform(size=4)
        extra = dict(flare=float(w[0]), skirt_length=float(w[1]), waist_band=float(w[2]),
                     bodice=UPPER_FAMILIES[min(int(3 * w[3]), 2)])
    return GarmentParams(family=family, looseness=float(0.035 * u[0]), sleeve_length=float(u[1]),
                         torso_length=float(u[2]), neckline=float(u[3]), waist_height=float(u[4]),
                         leg_length=float(u[5]), seed=int(seed), **extra)


@dataclass(frozen=True)
class GeneratorConfig:
    """Meshing resolution and safety margins.

    Attributes:
        grid_step: marching-cubes grid spacing (m).
        edge_length: edge length of the first remeshing pass (m).
        target_vertices: the final pass picks its edge length so the garment has about this many
            vertices (clamped to ``edge_range``), which keeps every garment at a similar simulation cost.
        min_gap: every garment vertex ends at least this far outside the body (m).
        remesh_iterations: Botsch–Kobbelt iterations per remeshing pass.
        skirt_max_radius: a skirt's (or dress's) flare levels off this far (m) from its axis, so
            the widest hem stays inside the lower class's canonical cube (half-side 0.62 m, less
            the SDF preprocessing's margin).
        skirt_min_edge: the shortest edge a skirt's or dress's final pass may take to reach
            ``target_vertices`` (a mini skirt's area asks for less than ``edge_range``'s floor).
        skirt_max_vertices: a skirt or dress with more vertices at ``edge_range``'s ceiling (an
            adult's flared ankle-length dress) is remeshed coarser to about this count, under
            the 10k a drape sequence's cost allows.
    """

    grid_step: float = 0.008
    edge_length: float = 0.014
    target_vertices: int = 3600
    edge_range: tuple[float, float] = (0.010, 0.020)
    min_gap: float = 0.004
    remesh_iterations: int = 8
    skirt_max_radius: float = 0.55
    skirt_min_edge: float = 0.006
    skirt_max_vertices: int = 8000


@dataclass
class CanonicalBody:
    """The canonical mean body the garments are made on (numpy, float64).

    Attributes:
        vertices: (V, 3); faces: (F, 3) int64; weights: (V, J) skinning weights;
        joints: name → (3,) canonical joint position.
    """

    vertices: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    joint_names: list[str]
    joints: dict[str, np.ndarray] = field(default_factory=dict)

    def part_faces(self, exclude: tuple[str, ...]) -> np.ndarray:
        """Faces whose vertices are mostly (mean weight > 0.5) *not* skinned to ``exclude`` joints."""
        idx = [self.joint_names.index(n) for n in exclude]
        w_ex = self.weights[:, idx].sum(1)
        return self.faces[w_ex[self.faces].mean(1) < 0.5]

    def torso_and_legs(self) -> np.ndarray:
        """(P, 3) the vertices mostly (weight > 0.5) not skinned to the arms, shoulders, head or
        feet: the body a skirt's cross-sections enclose (data.skirts.skirt_profile)."""
        exclude = _ARMS + _HEAD + _FEET + ("LeftShoulder", "RightShoulder")
        w_ex = self.weights[:, [self.joint_names.index(n) for n in exclude]].sum(1)
        return self.vertices[w_ex < 0.5]


@lru_cache(maxsize=1)
def canonical_body() -> CanonicalBody:
    """Load the mean Anny body in the canonical pose (cached)."""
    return shaped_canonical_body(None)


def shaped_canonical_body(betas=None, body=None) -> CanonicalBody:
    """The Anny body of shape ``betas`` ((B,) tensor; None = the mean body) in the canonical pose:
    garments are made on it to fit a particular body."""
    import torch

    from dig_models.body import load_body_model

    body = body or load_body_model("anny")
    with torch.no_grad():
        out = body(None if betas is None else torch.as_tensor(betas, dtype=body.dtype)[None])
    v = out.canonical_vertices[0].double().numpy()
    j = out.canonical_joints[0].double().numpy()
    names = list(body.joint_names)
    return CanonicalBody(vertices=v, faces=body.faces.numpy().astype(np.int64),
                         weights=body.skinning_weights.double().numpy(), joint_names=names,
                         joints={n: j[i] for i, n in enumerate(names)})


# --------------------------------------------------------------------------- mesh utilities

def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Boundary loops of a triangle mesh: list of (L,) vertex-index arrays, in order."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    b = e[cnt[inv.ravel()] == 1]  # directed boundary edges, consistent orientation
    nxt = {int(a): int(c) for a, c in b}
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen and v in nxt:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def edge_lengths(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique edges (E, 2) and their lengths (E,) of a triangle mesh."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    v = np.asarray(vertices, dtype=np.float64)
    return e, np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)


def _cut(vertices: np.ndarray, faces: np.ndarray, s: np.ndarray, snap: float) -> tuple[np.ndarray, np.ndarray]:
    """Keep the part of a mesh where the vertex field ``s`` ≤ 0, cutting crossing triangles exactly.

    Vertices with |s| < ``snap`` are nudged to ±snap first, so no cut lands on (or next to) a vertex
    and no sliver triangles appear.
    """
    s = np.where(np.abs(s) < snap, np.where(s < 0, -snap, snap), s)
    inside = s <= 0
    f = np.asarray(faces, dtype=np.int64)
    n_in = inside[f].sum(1)
    keep = [f[n_in == 3]]
    new_v = [vertices]
    cache: dict[tuple[int, int], int] = {}
    count = [len(vertices)]

    def cross(a: int, b: int) -> int:
        k = (a, b) if a < b else (b, a)
        if k not in cache:
            t = s[a] / (s[a] - s[b])
            new_v.append((vertices[a] + t * (vertices[b] - vertices[a]))[None])
            cache[k] = count[0]
            count[0] += 1
        return cache[k]

    tris = []
    for tri in f[(n_in == 1) | (n_in == 2)]:
        # rotate so the odd vertex comes first, keeping the orientation
        ins = inside[tri]
        odd = int(np.flatnonzero(ins)[0]) if ins.sum() == 1 else int(np.flatnonzero(~ins)[0])
        a, b, c = tri[odd], tri[(odd + 1) % 3], tri[(odd + 2) % 3]
        ab, ac = cross(a, b), cross(a, c)
        if ins.sum() == 1:
            tris.append((a, ab, ac))
        else:
            tris.extend([(ab, b, c), (ab, c, ac)])
    if tris:
        keep.append(np.asarray(tris, dtype=np.int64))
    v = np.concatenate(new_v)
    ff = np.concatenate(keep)
    used = np.unique(ff)
    remap = -np.ones(len(v), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[ff]


def _largest_component(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.Trimesh(vertices, faces, process=False)
    parts = m.split(only_watertight=False)
    big = max(parts, key=lambda p: p.area)
    return np.asarray(big.vertices, dtype=np.float64), np.asarray(big.faces, dtype=np.int64)


def _remesh(vertices: np.ndarray, faces: np.ndarray, h: float, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remeshing; boundary edges are feature edges, so openings are resampled along themselves."""
    import gpytoolbox

    loops = boundary_loops(faces)
    fe = np.concatenate([np.stack([lp, np.roll(lp, -1)], 1) for lp in loops]) if loops else None
    v, f = gpytoolbox.remesh_botsch(np.ascontiguousarray(vertices, dtype=np.float64),
                                    np.ascontiguousarray(faces, dtype=np.int32), i=iterations, h=h,
                                    project=True, feature_edges=fe)
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)


# --------------------------------------------------------------------------- the cut fields

def _limb(p: np.ndarray, a: np.ndarray, b: np.ndarray, length: float, radius: float) -> np.ndarray:
    """> 0 beyond ``length`` along a→b (from a) and within ``radius`` of the a→b line."""
    d = (b - a) / np.linalg.norm(b - a)
    t = (p - a) @ d
    r = np.linalg.norm((p - a) - t[:, None] * d, axis=1)
    return np.minimum(t - length, radius - r)


def _upper_fields(p: np.ndarray, params: GarmentParams, body: CanonicalBody, style: str, hem: float) -> list:
    """Cut fields of an upper garment (or a dress's bodice) of family ``style`` with its hem at y = ``hem``."""
    J = body.joints
    neck = J["Neck"]
    collar = p[:, 1] - (neck[1] + 0.035)                       # above the base of the neck
    n = params.neckline                                          # scoop at the front of the neck
    rad = np.array([0.075 + 0.03 * n, 0.03 + 0.11 * n, 0.12])
    c = np.array([neck[0], neck[1] + 0.02, neck[2] + 0.06])
    scoop = 1.0 - np.linalg.norm((p - c) / rad, axis=1)
    fields = [collar, 0.05 * scoop, hem - p[:, 1]]
    for side in ("Left", "Right"):
        sh, el, wr = J[f"{side}Arm"], J[f"{side}ForeArm"], J[f"{side}Hand"]
        if style == "tshirt":
            fields.append(_limb(p, sh, el, 0.11 + 0.10 * params.sleeve_length, 0.125))
        elif style == "longsleeve":
            fields.append(_limb(p, el, wr, 0.09 + 0.06 * params.sleeve_length, 0.13))
        else:  # tank top: arm hole around the shoulder
            fields.append(_limb(p, sh, el, -0.01 + 0.03 * params.sleeve_length, 0.135))
    return fields


def cut_field(p: np.ndarray, params: GarmentParams, body: CanonicalBody) -> np.ndarray:
    """(N,) cut field at points p (N, 3): positive where the garment has no cloth.

    A dress's field is its bodice's (hem at the waist seam); a skirt is lofted, not cut.
    """
    J = body.joints
    fields = []
    if params.garment_class == "upper":
        # hem between the navel and the hips
        fields = _upper_fields(p, params, body, params.family, 0.12 - 0.15 * params.torso_length)
    elif params.garment_class == "dress":
        fields = _upper_fields(p, params, body, params.bodice, waist_seam_y(params, body))
    elif params.family in SKIRT_FAMILIES:
        raise ValueError("a skirt has no cut field: it is lofted between its waist and hem (skirt_profile)")
    else:
        waist_y = 0.03 + 0.13 * params.waist_height
        fields.append(p[:, 1] - waist_y)
        for side in ("Left", "Right"):
            hip, knee, ankle = J[f"{side}UpLeg"], J[f"{side}Leg"], J[f"{side}Foot"]
            if params.family == "shorts":
                fields.append(_limb(p, hip, knee, 0.16 + 0.14 * params.leg_length, 0.17))
            else:
                fields.append(_limb(p, knee, ankle, 0.22 + 0.13 * params.leg_length, 0.17))
    return np.max(np.stack(fields), axis=0)


# --------------------------------------------------------------------------- the generator

def _offset_shell(params: GarmentParams, body: CanonicalBody, cfg: GeneratorConfig) -> tuple[np.ndarray, np.ndarray]:
    """The closed offset shell of the covered body part (a dress: its bodice's, torso and arms)."""
    from skimage.measure import marching_cubes

    from dig_models.geometry.mesh_queries import MeshQuery

    level = params.gap + params.looseness
    if params.garment_class in ("upper", "dress"):
        faces = body.part_faces(_HEAD + _HANDS + _LEGS)
        lo, hi = np.array([-0.62, -0.15, -0.25]), np.array([0.62, 0.70, 0.35])
    else:
        faces = body.part_faces(_ARMS + _FEET + ("Spine1", "Neck") + _HEAD + ("LeftShoulder", "RightShoulder"))
        lo, hi = np.array([-0.50, -0.90, -0.25]), np.array([0.50, 0.30, 0.35])
    query = MeshQuery(body.vertices, faces, winding_number=False)
    h = cfg.grid_step
    axes = [np.arange(lo[k], hi[k] + h, h) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    d = query.unsigned_distance(grid, max_dist=4 * level + 0.05)
    d = np.minimum(d, 4 * level + 0.05).reshape(len(axes[0]), len(axes[1]), len(axes[2]))
    v, f, _, _ = marching_cubes(d, level=level, spacing=(h, h, h))
    # scikit-image orients the faces towards increasing values: away from the body, outwards
    return v + lo, f.astype(np.int64)


def _push_outside(v: np.ndarray, body_query, min_gap: float, rounds: int = 5) -> np.ndarray:
    """Move vertices closer than ``min_gap`` (or inside) out along the body's distance gradient."""
    v = v.copy()
    for _ in range(rounds):
        c = body_query.closest(v, sign="winding")
        sd = c.distance * c.sign
        bad = sd < min_gap
        if not bad.any():
            break
        n = (v[bad] - c.point[bad]) * c.sign[bad, None]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
        v[bad] = c.point[bad] + n * min_gap * 1.5
    return v


def _dress_mesh(params: GarmentParams, body: CanonicalBody, cfg: GeneratorConfig) -> tuple[np.ndarray, np.ndarray]:
    """A dress: the bodice (upper shell, cut at neck, sleeves and the waist seam) with a skirt lofted
    from its hem loop (:func:`data.skirts.dress_skirt`), sharing the seam's vertices: one surface."""
    v, f = _offset_shell(params, body, cfg)
    v, f = _remesh(v, f, cfg.edge_length, cfg.remesh_iterations)
    v, f = _cut(v, f, cut_field(v, params, body), snap=0.2 * cfg.edge_length)
    v, f = _largest_component(v, f)
    v, skirt_f = dress_skirt(v, boundary_loops(f), params, body, cfg)
    return v, np.concatenate([f, skirt_f])


def make_garment(params: GarmentParams, cfg: GeneratorConfig = GeneratorConfig(),
                 body: CanonicalBody | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Build one garment on the canonical body.

    Returns:
        vertices (N, 3) float64 and faces (F, 3) int64 of an open, outward-oriented surface.
    Raises:
        RuntimeError when the result does not have the family's number of openings or is inside the body.
    """
    from dig_models.geometry.mesh_queries import MeshQuery

    body = body or canonical_body()
    if params.family in SKIRT_FAMILIES + DRESS_FAMILIES:
        v, f = (skirt_mesh if params.family in SKIRT_FAMILIES else _dress_mesh)(params, body, cfg)
        v, f = _remesh(v, f, cfg.edge_length, cfg.remesh_iterations)
    else:
        v, f = _offset_shell(params, body, cfg)
        v, f = _remesh(v, f, cfg.edge_length, cfg.remesh_iterations)
        v, f = _cut(v, f, cut_field(v, params, body), snap=0.2 * cfg.edge_length)
        v, f = _largest_component(v, f)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
    # an equilateral mesh of edge h has about area / (√3/2 · h²) vertices
    h = float(np.clip(np.sqrt(area / (0.866 * cfg.target_vertices)), *cfg.edge_range))
    v, f = _remesh(v, f, h, cfg.remesh_iterations)
    if params.family in SKIRT_FAMILIES + DRESS_FAMILIES and not \
            0.9 * cfg.target_vertices <= len(v) <= cfg.skirt_max_vertices:
        # a mini skirt is smaller than any other garment, an adult's flared ankle-length dress far
        # larger: outside edge_range, one more pass at the edge length that the count measured
        # says gives target_vertices (or skirt_max_vertices)
        goal = cfg.target_vertices if len(v) < cfg.target_vertices else 0.9 * cfg.skirt_max_vertices
        h2 = max(h * np.sqrt(len(v) / goal), cfg.skirt_min_edge)
        v, f = _remesh(v, f, h2, cfg.remesh_iterations)
    full = MeshQuery(body.vertices, body.faces)
    v = _push_outside(v, full, cfg.min_gap)
    loops = boundary_loops(f)
    if len(loops) != EXPECTED_LOOPS[params.family]:
        raise RuntimeError(f"garment {params} has {len(loops)} openings, expected {EXPECTED_LOOPS[params.family]}")
    if full.contains(v).any():
        raise RuntimeError(f"garment {params} has vertices inside the body")
    return v, f


def belt_vertices(vertices: np.ndarray, faces: np.ndarray, params: GarmentParams, height: float = 0.02) -> np.ndarray:
    """(N,) bool: the band of a garment that the drape moves with the body instead of simulating.

    Lower garments: the waist band (top ``height`` metres; a skirt's whole fitted band when it is
    higher) — trousers and skirts stay up because an elastic or a belt grips the waist. Upper
    garments and dresses: the collar (within ``height`` of the neck opening, the boundary loop
    highest up) — without it a loose top slides off the shoulders once the arms move, because the
    mesh-collider contact cannot hold a garment that a limb crosses quickly.
    """
    v = np.asarray(vertices)
    if params.garment_class == "lower":
        if params.family in SKIRT_FAMILIES:
            height = max(height, 0.02 + 0.04 * params.waist_band)
        return v[:, 1] > v[:, 1].max() - height
    from scipy.spatial import cKDTree

    loops = boundary_loops(faces)
    neck = max(loops, key=lambda lp: v[lp, 1].mean())
    d = cKDTree(v[neck]).query(v)[0]
    return d < height


def generate_set(n: int, seed: int, families: tuple[str, ...] = UPPER_FAMILIES + LOWER_FAMILIES) -> list[GarmentParams]:
    """``n`` garment parameter sets cycling through ``families``, seeds seed, seed+1, …"""
    return [sample_params(families[i % len(families)], seed + i) for i in range(n)]


def params_to_json(params: GarmentParams) -> dict:
    """The parameters and class as JSON; a family other than a skirt or dress is written without
    the skirt fields, as it was before they existed."""
    d = asdict(params)
    if params.family not in SKIRT_FAMILIES + DRESS_FAMILIES:
        for k in _SKIRT_FIELDS:
            d.pop(k)
    return {**d, "class": params.garment_class}


def params_from_json(d: dict) -> GarmentParams:
    keys = GarmentParams.__dataclass_fields__.keys()
    return GarmentParams(**{k: d[k] for k in keys if k in d})


def write_garments(n: int, out: str | Path, seed: int = 0) -> list[Path]:
    """`dig data garments`: write ``n`` garments as OBJs plus ``garments.json`` of their parameters."""
    from tqdm import tqdm

    from dig_models.files import atomic_json, write_mesh

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    records, paths = [], []
    for i, params in enumerate(tqdm(generate_set(n, seed), desc="garments", unit="garment")):
        v, f = make_garment(params)
        p = out / f"{i:03d}_{params.family}.obj"
        write_mesh(p, v, f)
        paths.append(p)
        records.append({"file": p.name, "num_vertices": len(v), **params_to_json(params)})
    atomic_json(out / "garments.json", records, indent=1)
    return paths
