"""Collision post-processing of draped garments: push points inside the body out of it.

The learned pose displacement Δx_θ is one field per garment class, so on a garment or a
pose it has not seen it can move cloth into the body (TEST HARD, 8 garments per class, shipped
models: upper IR 8.3 % with the learned draping alone, 0.94 % after this step; lower 5.2 →
0.65 %; dig_models/weights/garments/MODEL_CARD.md). Draping methods commonly finish with a
collision step; this is ours, applied after M_G (it is not part of the paper's Eq. 6):

    x' = x + max(0, m − d(x)) n(x)

d the posed body's signed distance (negative inside), n the outward normal of the closest
body triangle, m a margin. Points already farther than m outside do not move. The closest
triangle and the sign are found without gradient (warp BVH; the sign from the closest
triangle's pseudo-normal, which is what the push follows: where body parts overlap the
winding number calls a point inside the other part, and pushing it along the closest
triangle then does not get it out — TEST EASY IR 2.4 % with this sign, 3.1 % with the
winding number, and 3× faster); x' is then differentiable w.r.t. x and the body vertices
spanning the triangle, so an image fit keeps its gradients: a pushed point moves with the
body surface and the loss cannot pull it back in.

:meth:`BodyCollider.push_union` is the step for the meshes a fit writes: it takes the IR
metric's inside test (the winding number of the whole body) and leaves through the body faces
that are not buried in another body part, so a point pressed between arm and torso ends
outside both. Where parts overlap, a garment tube around one part must cross the other (a
trouser leg around a thigh pressed into the other thigh), so faces bridging the overlap stay
inside whatever the push does: that is the floor the simulated garments show too (IR of the
simulation on its own body, upper / lower: TEST EASY 2.34 / 1.41 %, TEST HARD 2.18 / 1.07 %).
With the shipped weights (the model card's tables, ``--max-frames 4 --max-garments 24``; upper /
lower IR %, one push → union push): TEST EASY 1.28 → 0.85 / 0.84 → 0.60, TEST HARD 0.94 → 0.67 /
0.65 → 0.39, ED within 0.1 mm. The face pass (``FACE_PUSH_DEPTH``) is worth ~0.1 % of IR;
deeper centroids are faces bridging an overlap, which lifting does not get out (docs/results.md).
"""
from __future__ import annotations

import torch

from dig_models.geometry.mesh_queries import MeshQuery, vertex_normals

DEFAULT_MARGIN = 0.004  # metres: a face centroid between two pushed vertices stays outside on curved skin
FACE_PUSH_DEPTH = 0.01  # metres: deeper face centroids are faces bridging overlapping parts; left alone
BURIED_PROBE = 0.001    # metres: a body face is buried when this far out along a vertex normal is inside the body


class BodyCollider:
    """A posed body to push garment points out of; refit it with :meth:`update` per pose.

    Args:
        faces: (F, 3) body triangles (outward oriented).
        margin: clearance m in metres. (Default: 4 mm)
        max_distance: points farther than this from the body are left alone unsearched. (Default: 0.3)
    """

    def __init__(self, faces: torch.Tensor, margin: float = DEFAULT_MARGIN, max_distance: float = 0.3):
        self.faces = torch.as_tensor(faces, dtype=torch.long)
        self.margin, self.max_distance = float(margin), float(max_distance)
        self._query: MeshQuery | None = None
        self._exposed: tuple[MeshQuery, torch.Tensor] | None = None  # per update, built on demand
        self.vertices: torch.Tensor | None = None

    def update(self, vertices: torch.Tensor) -> "BodyCollider":
        """Use the body's (V, 3) posed vertices (kept with their graph for the gradients)."""
        if self._query is None:
            self._query = MeshQuery(vertices.detach(), self.faces)
        else:
            self._query.update(vertices.detach())
        self.vertices = vertices
        self._exposed = None
        return self

    def buried_faces(self) -> torch.Tensor:
        """(F,) bool: body faces inside another part of the body (an arm pressed into the
        torso, thighs into each other), fully or in part: the winding number 1 mm out along the
        vertex normal is above ½ at one of the face's vertices. (A face that the intersection
        curve crosses counts as buried: its exposed part is a crease, where a push along the
        face normal lands in the other part.)"""
        v = self.vertices.detach()
        probe = v + BURIED_PROBE * vertex_normals(v, self.faces)
        inside = torch.from_numpy(self._query.contains(probe.numpy(), sign="winding"))
        return inside[self.faces].any(1)

    def _exposed_query(self) -> tuple[MeshQuery, torch.Tensor]:
        if self._exposed is None:
            keep = self.faces[~self.buried_faces()]
            self._exposed = (MeshQuery(self.vertices.detach(), keep, winding_number=False), keep)
        return self._exposed

    def _surface_point(self, faces: torch.Tensor, q, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The closest points of a query and their triangles' unit normals, (N, 3) each, as
        functions of the body vertices (``faces``: the triangles the query was built on)."""
        tri = self.vertices[faces[torch.from_numpy(q.face).clamp_min(0).to(like.device)]]   # (N, 3, 3)
        p = (torch.from_numpy(q.bary).to(like)[..., None] * tri).sum(1)
        n = torch.nn.functional.normalize(torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), dim=-1)
        return p, n

    def push(self, points: torch.Tensor) -> torch.Tensor:
        """(N, 3) garment points → (N, 3) with the points within ``margin`` of the body (or
        inside it) moved out along the closest triangle's normal to ``margin``.

        Where body parts overlap (an arm pressed into the torso) a pushed point can still be
        inside the other part; pushing again made it worse (TEST EASY IR 3.1 → 6.0 % with 3
        passes: points bounce between the parts), so there is one pass."""
        if self.vertices is None:
            raise RuntimeError("BodyCollider.push before update(body vertices)")
        if points.shape[0] == 0:
            return points
        q = self._query.closest(points.detach(), max_dist=self.max_distance, sign="normal")
        found = torch.from_numpy(q.face >= 0).to(points.device)
        p, n = self._surface_point(self.faces, q, points)
        sign = torch.from_numpy(q.sign).to(points)
        d = sign * ((points - p) ** 2).sum(-1).add(1e-12).sqrt()
        depth = torch.relu(self.margin - d) * found
        return points + depth[:, None] * n


    def push_union(self, points: torch.Tensor, passes: int = 2, faces: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`push` against the body's union volume, with the inside test of the IR metric.

        Where body parts overlap, the closest triangle of a point can be buried in another part,
        and :meth:`push` moves the point out of one part into the other. Here the inside test is
        the winding number of the whole body (what :func:`dig_models.metrics.interpenetration_ratio`
        counts), and a point inside goes to ``margin`` out along the closest *exposed* face
        (:meth:`buried_faces` left out), i.e. out of the union. Points outside within ``margin``
        of an exposed face move out along it as in :meth:`push`. ``passes`` repeats it for the
        few points a push leaves inside (a gap narrower than the margin).

        ``faces``: the points' (F, 3) triangles. IR counts a face by its centroid, and a long
        edge over curved skin can have both ends outside and its middle inside (0.16 % of a
        t-shirt's area on one eval synthetic item, centroids ≤ 5 mm deep, edges ~28 mm); then
        ``passes`` more rounds move the vertices of faces whose centroid is inside by the mean of
        their faces' centroid pushes.

        Costs winding-number queries of every body vertex per :meth:`update` and of the points
        (and the centroids of faces near the body) per pass: 0.17 s + 0.3–0.45 s per garment of
        ~25k vertices on a 2-core CPU, so the fit applies it once, to the meshes it writes. Differentiable
        w.r.t. the body vertices (an inside point follows its exposed face) and, for outside
        points, w.r.t. ``points``."""
        if self.vertices is None:
            raise RuntimeError("BodyCollider.push_union before update(body vertices)")
        if points.shape[0] == 0:
            return points
        query, exposed = self._exposed_query()
        x = points
        todo = torch.arange(len(x), device=x.device)   # a later pass revisits only the points moved
        for _ in range(max(1, passes)):
            xs = x[todo]
            inside = torch.from_numpy(self._query.contains(xs.detach(), sign="winding")).to(x.device)
            q = query.closest(xs.detach(), max_dist=self.max_distance)
            found = torch.from_numpy(q.face >= 0).to(x.device)
            p, n = self._surface_point(exposed, q, x)
            d = ((xs - p) ** 2).sum(-1).add(1e-12).sqrt()
            out = xs + (torch.relu(self.margin - d) * found)[:, None] * n
            moved = found & (inside | (d < self.margin))
            x = x.index_copy(0, todo, torch.where((inside & found)[:, None], p + self.margin * _exit_direction(xs, p, n), out))
            todo = todo[moved]
            if len(todo) == 0:
                break
        if faces is None:
            return x
        faces = torch.as_tensor(faces, dtype=torch.long, device=x.device)
        # only faces near the body can have a centroid inside it
        near = self._query.closest(x.detach(), max_dist=FACE_PUSH_DEPTH).face >= 0
        faces = faces[torch.from_numpy(near).to(x.device)[faces].any(1)]
        for _ in range(max(1, passes)):
            if len(faces) == 0:
                break
            c = x[faces].mean(1)
            bad = torch.from_numpy(self._query.contains(c.detach(), sign="winding")).to(x.device)
            if not bool(bad.any()):
                break
            fb, cb = faces[bad], c[bad]
            q = query.closest(cb.detach(), max_dist=FACE_PUSH_DEPTH)
            ok = torch.from_numpy(q.face >= 0).to(x.device)
            if not bool(ok.any()):
                break
            p, n = self._surface_point(exposed, q, x)
            shift = ((p + self.margin * _exit_direction(cb, p, n) - cb) * ok[:, None]).repeat_interleave(3, 0)
            total = torch.zeros_like(x).index_add(0, fb.reshape(-1), shift)
            count = torch.zeros(len(x), device=x.device).index_add(0, fb.reshape(-1), torch.ones(len(shift), device=x.device))
            x = x + total / count.clamp_min(1)[:, None]
        return x


def _exit_direction(x: torch.Tensor, p: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Unit direction from an inside point x through its closest exposed surface point p.

    Under a face it is the face normal n; where the closest exposed point is on the crease
    between two overlapping parts (thighs pressed together) n leads into the other part, and
    the direction x → p leads out into the groove. The 1 mm bias along n decides for points
    at the surface."""
    return torch.nn.functional.normalize(p - x + 1e-3 * n, dim=-1)


def push_out(points: torch.Tensor, body_vertices: torch.Tensor, body_faces: torch.Tensor,
             margin: float = DEFAULT_MARGIN) -> torch.Tensor:
    """One-off :meth:`BodyCollider.push` of (N, 3) points against a posed body (V, 3)."""
    return BodyCollider(body_faces, margin).update(body_vertices).push(points)
