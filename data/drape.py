"""Physics draping of a canonical garment on a moving body with Newton (VBD cloth, CPU).

Set-up: the body is a *mesh shape* collider whose warp mesh points are replaced and refit every
frame; the garment is a cloth mesh
(triangle FEM stretch + dihedral bending) solved with ``SolverVBD``; 8 substeps at 30 fps; soft
contact ke = 1e4, μ = 0.3. The body-as-particles set-up (VBD self contact) is 100× slower: avoid it.

A sequence is: ``settle_frames`` frames during which the body goes from the canonical pose and the
shape the garment was made on (``start_betas``, the mean body by default) to the target shape β
and the first pose of the motion, then one recorded frame per motion pose. Each substep the cloth
is first carried by the body's blended bone motion (``DrapeConfig.carry``), then simulated. Each recorded frame is checked; frames where the solver
blew up (NaN, an edge stretched beyond ``max_stretch``), where more than ``max_inside`` of the
garment vertices are inside the posed body, or where a vertex is farther than ``max_distance``
from it are dropped and counted by reason; a skirt's or dress's also where the cloth does not go
round both thighs or is caught between them (:func:`skirt_drop_reason`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass(frozen=True)
class DrapeConfig:
    """Simulation settings (SI units).

    Attributes:
        fps: recorded frame rate; substeps: solver steps per frame; iterations: VBD iterations per step.
        settle_frames: frames from the canonical body to (β, θ_first) before recording starts.
        density: cloth areal density, kg/m² (cotton jersey ≈ 0.15–0.2).
        tri_ke, tri_ka, tri_kd: membrane stretch / area stiffness and damping (Pa·m, Newton's units).
        edge_ke, edge_kd: bending stiffness and damping.
        particle_radius: cloth contact thickness (m).
        contact_ke, contact_kd, contact_mu: soft contact stiffness, damping, friction.
        contact_gap: detection slack of the collision pipeline on top of the radius (m).
        max_stretch: an edge longer than this × its rest length means the solver blew up.
        max_inside: a frame with more than this fraction of garment vertices deeper than
            ``inside_depth`` inside the body is dropped. Shallow penetration (contact resolution,
            cloth pinched where the posed body touches itself) is kept, and recorded in the stats:
            it is what the interpenetration-aware pre-processing removes.
        inside_depth: depth (m) beyond which a vertex inside the body counts for ``max_inside``.
        max_distance: a frame with any garment vertex farther than this (m) from the body surface
            is dropped ('far'): cloth that exploded without NaNs or over-stretched edges.
        collide_every_substep: re-detect contacts before each substep (else once per frame); cloth
            that moves more than the contact gap within a frame otherwise passes into the body.
        leg_band, leg_sectors, max_gap_open: a skirt's or dress's checks (``drape_sequence``'s
            ``skirt``; :func:`skirt_drop_reason`): the cloth within ``leg_band`` (m) of a level's
            height must fill all ``leg_sectors`` angular sectors round each thigh ('leg_outside'
            otherwise) and round all but ``max_gap_open`` of the points across the gap between
            the thighs ('between_legs' otherwise). An A-line skirt walking (CMU 07_01) leaves at
            most 1 of a level's 5 gap points open, where a front fold dips between the legs.
        carry: fraction of the body's own motion that carries the cloth each substep, before the
            solver resolves gravity, stretch and contact: every cloth vertex is moved by the change
            of its blended bone transform (weights of its 16 closest body vertices in the rest
            pose). With 0 (pure contact coupling) VBD at these iteration counts is overdamped:
            sleeves and trouser legs stay behind while the limb inside them moves out through the
            cloth. (Default: 1.0)
    """

    fps: int = 30
    substeps: int = 8
    iterations: int = 8
    settle_frames: int = 15
    density: float = 0.18
    tri_ke: float = 1.0e4
    tri_ka: float = 1.0e4
    tri_kd: float = 1.0e-2
    edge_ke: float = 5.0e-3
    edge_kd: float = 1.0e-2
    particle_radius: float = 0.004
    contact_ke: float = 1.0e4
    contact_kd: float = 1.0e-2
    contact_mu: float = 0.3
    contact_gap: float = 0.01
    max_stretch: float = 4.0
    max_inside: float = 0.05
    inside_depth: float = 0.01
    max_distance: float = 0.3
    collide_every_substep: bool = True
    carry: float = 1.0
    leg_band: float = 0.03
    leg_sectors: int = 8
    max_gap_open: float = 0.5


@dataclass
class DrapeResult:
    """Recorded frames of one sequence (numpy).

    Attributes:
        garment_vertices: (T, N, 3) float32 kept frames, template topology.
        betas: (T, B); pose: (T, J, 3); transl: (T, 3) — the body of each kept frame.
        frame_index: (T,) index of each kept frame in the requested motion.
        dropped: reason → count ('blowup', 'inside', 'far'; a skirt's or dress's also
            'leg_outside', 'between_legs').
        inside_fraction: (T,) fraction of garment vertices inside the body, per kept frame.
        deep_inside_fraction: (T,) fraction deeper than ``DrapeConfig.inside_depth``, per kept frame.
        seconds_per_frame: wall time per simulated frame (settle frames included).
    """

    garment_vertices: np.ndarray
    betas: np.ndarray
    pose: np.ndarray
    transl: np.ndarray
    frame_index: np.ndarray
    dropped: dict[str, int] = field(default_factory=dict)
    inside_fraction: np.ndarray = field(default_factory=lambda: np.zeros(0))
    deep_inside_fraction: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seconds_per_frame: float = 0.0


def procedural_motion(num_frames: int, seed: int, joint_names: list[str], amplitude: float = 0.5,
                      fps: int = 30) -> torch.Tensor:
    """A simple seeded motion for tests and for when no pose corpus is available.

    Sinusoidal swings (±``amplitude`` rad) of the shoulders, elbows, hips and knees with random
    phases and frequencies of 0.5–1 Hz, starting from the canonical pose.

    Returns:
        (num_frames, J, 3) float32 axis-angle poses θ.
    """
    rng = np.random.default_rng(seed)
    pose = np.zeros((num_frames, len(joint_names), 3), dtype=np.float32)
    t = np.arange(1, num_frames + 1) / fps
    # (joint, axis): arms swing forward/back (x) and up/down (z); legs forward/back (x); elbows/knees bend
    dofs = [("LeftArm", 0), ("LeftArm", 2), ("RightArm", 0), ("RightArm", 2), ("LeftForeArm", 1),
            ("RightForeArm", 1), ("LeftUpLeg", 0), ("RightUpLeg", 0), ("LeftLeg", 0), ("RightLeg", 0),
            ("Spine", 1)]
    for name, axis in dofs:
        if name not in joint_names:
            continue
        f, ph = rng.uniform(0.5, 1.0), rng.uniform(0, 2 * np.pi)
        a = amplitude * rng.uniform(0.5, 1.0)
        # sin(ph)-offset keeps the first frame at the canonical pose
        pose[:, joint_names.index(name), axis] = a * (np.sin(2 * np.pi * f * t + ph) - np.sin(ph))
    if "LeftLeg" in joint_names:  # knees only bend one way
        for n in ("LeftLeg", "RightLeg"):
            pose[:, joint_names.index(n), 0] = np.abs(pose[:, joint_names.index(n), 0])
    return torch.from_numpy(pose)


def random_betas(seed: int, num_betas: int = 6, std: float = 0.8, clip: float = 1.5) -> torch.Tensor:
    """(num_betas,) a random body shape: N(0, std²) clipped to ±clip."""
    rng = np.random.default_rng(seed)
    return torch.from_numpy(np.clip(rng.normal(0.0, std, num_betas), -clip, clip).astype(np.float32))


# the joints of the thigh bones (hip → knee) that a skirt's checks measure from
THIGH_JOINTS = ("LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg")


def enclosed(q: np.ndarray, points: np.ndarray, band: float = 0.03, sectors: int = 8) -> np.ndarray:
    """(M,) bool: whether cloth ``q`` (N, 3) goes round each of ``points`` (M, 3) horizontally: the
    cloth within ``band`` of the point's height, seen from the point, fills each of ``sectors``
    equal angular sectors of the horizontal plane."""
    q = np.asarray(q, dtype=np.float64)
    out = np.zeros(len(points), bool)
    for i, c in enumerate(np.asarray(points, dtype=np.float64)):
        ring = q[np.abs(q[:, 1] - c[1]) < band]
        ang = np.arctan2(ring[:, 2] - c[2], ring[:, 0] - c[0])
        out[i] = len(np.unique(np.floor((ang + np.pi) / (2 * np.pi / sectors)).astype(int) % sectors)) == sectors
    return out


def leg_levels(q: np.ndarray, hem: np.ndarray, joints: dict[str, np.ndarray], band: float = 0.03,
               levels: tuple[float, ...] = (0.3, 0.5, 0.7), gap: tuple[float, ...] = (0.3, 0.4, 0.5, 0.6, 0.7)
               ) -> tuple[np.ndarray, np.ndarray]:
    """The points a skirt must go round, per level: each thigh bone's point and points across the gap.

    A level is a height ``t`` of the way from the hip joints down to the knee joints (``joints``:
    name → (3,) posed LeftUpLeg, LeftLeg, RightUpLeg, RightLeg), averaged over the two legs; one
    less than ``band`` above the hem's highest point (``hem``: its vertex indices in ``q``) is
    left out. Returns (L, 2, 3) the two bones' points at each kept level's height and (L, G, 3) the
    points at fractions ``gap`` of the way from the left bone's point to the right one's.
    """
    q = np.asarray(q, dtype=np.float64)
    a = [np.asarray(joints[f"{s}UpLeg"], dtype=np.float64) for s in ("Left", "Right")]
    b = [np.asarray(joints[f"{s}Leg"], dtype=np.float64) for s in ("Left", "Right")]
    top = q[hem, 1].max() + band
    bones, across = [], []
    for t in levels:
        y = np.mean([a[i][1] + t * (b[i][1] - a[i][1]) for i in range(2)])
        if y < top:
            continue
        c = np.stack([a[i] + (y - a[i][1]) / (b[i][1] - a[i][1]) * (b[i] - a[i]) for i in range(2)])
        bones.append(c)
        across.append(np.stack([c[0] + g * (c[1] - c[0]) for g in gap]))
    return np.reshape(bones, (-1, 2, 3)), np.reshape(across, (-1, len(gap), 3))


def skirt_drop_reason(q: np.ndarray, hem: np.ndarray, joints: dict[str, np.ndarray],
                      cfg: DrapeConfig) -> str | None:
    """Why a frame of a skirt or dress (cloth ``q`` (N, 3), ``hem`` its hem loop's indices, posed
    ``joints`` name → (3,)) is dropped, or None: 'leg_outside' when a thigh bone's point at some
    level of :func:`leg_levels` is not :func:`enclosed` by the cloth (cloth wrapped onto one leg,
    or ridden up), 'between_legs' when at some level more than ``cfg.max_gap_open`` of the points
    across the gap between the thighs lie outside it (cloth caught between the legs)."""
    bones, across = leg_levels(q, hem, joints, cfg.leg_band)
    if not len(bones):
        return None
    if not enclosed(q, bones.reshape(-1, 3), cfg.leg_band, cfg.leg_sectors).all():
        return "leg_outside"
    shut = enclosed(q, across.reshape(-1, 3), cfg.leg_band, cfg.leg_sectors).reshape(across.shape[:2])
    if (1.0 - shut.mean(1)).max() > cfg.max_gap_open:
        return "between_legs"
    return None


def _settle_schedule(betas: torch.Tensor, first_pose: torch.Tensor, n: int,
                     start_betas: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Body parameters for the settle frames: smooth-step from (β_start, 0) to (β, θ_first).

    Scaling an axis-angle vector from 0 is a geodesic from the identity, so this is a proper
    rotation interpolation for every joint.
    """
    s = torch.linspace(0, 1, n + 1)[1:]
    s = s * s * (3 - 2 * s)
    b0 = torch.zeros_like(betas) if start_betas is None else start_betas.to(betas)
    return b0[None] + s[:, None] * (betas - b0)[None], s[:, None, None] * first_pose[None]


def drape_sequence(template_vertices: np.ndarray, template_faces: np.ndarray, body, betas: torch.Tensor,
                   poses: torch.Tensor, cfg: DrapeConfig = DrapeConfig(), progress=None,
                   rest_vertices: np.ndarray | None = None, pinned: np.ndarray | None = None,
                   start_betas: torch.Tensor | None = None, skirt: bool = False) -> DrapeResult:
    """Drape a canonical garment while the body changes shape, then moves through ``poses``.

    Args:
        template_vertices: (N, 3) garment on the canonical body of shape ``start_betas`` (the mean
            body by default); template_faces: (F, 3).
        body: a :class:`dig_models.body.BodyModel` (canonical frame conventions).
        betas: (B,) target body shape.
        poses: (T, J, 3) axis-angle motion; frame t of the result is recorded at poses[t].
        cfg: simulation settings.
        progress: optional callable(frames_done) called after each simulated frame.
        rest_vertices: (N, 3) the cloth's rest shape when it differs from the template (an elastic
            band); the simulation starts from the template.
        pinned: (N,) bool vertices that move with the body instead of being simulated (a belt,
            :func:`data.garments.belt_vertices`): skinned with the weights and shape displacement of
            their closest body vertex, interpolated linearly over the substeps.
        start_betas: (B,) the body shape the garment was made on (default zeros: the mean body).
        skirt: the garment hangs round both legs (a skirt or dress): a recorded frame is also
            dropped by :func:`skirt_drop_reason`; its hem is the template's lowest boundary loop.

    Returns:
        :class:`DrapeResult` with the kept frames (transl is zero: the pelvis stays at the origin).
    """
    import newton
    import warp as wp

    from dig_models.geometry.mesh_queries import MeshQuery

    T = int(poses.shape[0])
    b0 = torch.zeros_like(betas.float()) if start_betas is None else torch.as_tensor(start_betas).float()
    settle_b, settle_p = _settle_schedule(betas.float(), poses[0].float(), cfg.settle_frames, b0)
    all_b = torch.cat([settle_b, betas.float()[None].expand(T, -1)])
    all_p = torch.cat([settle_p, poses.float()])
    with torch.no_grad():
        bo = body(all_b, all_p, torch.zeros(len(all_b), 3))
        body_verts = bo.vertices.numpy().astype(np.float32)
        rest = body(b0[None]).vertices[0].numpy().astype(np.float32)
        pin = np.zeros(len(template_vertices), bool) if pinned is None else np.asarray(pinned, bool)
        pin_idx = np.flatnonzero(pin)
        from scipy.spatial import cKDTree

        # weights and shape displacement averaged over the 16 closest body vertices: the single
        # closest one can jump between parts (jaw vs collar bone) from one garment vertex to the next
        near_all = torch.as_tensor(cKDTree(rest).query(np.asarray(template_vertices), k=16)[1])
        # per-vertex blended bone transforms of every frame, for carrying the cloth (cfg.carry)
        carry_m = torch.einsum("vj,kjab->kvab", body.skinning_weights[near_all].mean(1),
                               bo.transforms).numpy() if cfg.carry > 0 else None
        if len(pin_idx):
            near = near_all[torch.as_tensor(pin_idx)]
            x = torch.as_tensor(np.asarray(template_vertices)[pin_idx], dtype=torch.float32)
            disp = (body.shape_displacement(all_b) - body.shape_displacement(b0[None]))[:, near].mean(2)  # (K, P, 3)
            w = body.skinning_weights[near].mean(1)
            pin_path = torch.stack([body.skin((x + disp[k])[None], bo.transforms[k:k + 1], w)[0]
                                    for k in range(len(all_b))]).numpy().astype(np.float32)
    faces_b = body.faces.numpy().astype(np.int32)

    builder = newton.ModelBuilder(up_axis=newton.Axis.Y, gravity=(0.0, -9.81, 0.0))
    body_mesh = newton.Mesh(rest, faces_b.ravel())
    builder.add_shape_mesh(body=-1, mesh=body_mesh)
    tv = np.asarray(template_vertices, dtype=np.float32)
    tf = np.asarray(template_faces, dtype=np.int32)
    rv = tv if rest_vertices is None else np.asarray(rest_vertices, dtype=np.float32)
    if rv.shape != tv.shape:
        raise ValueError(f"rest_vertices must have the template's shape {tv.shape}, got {rv.shape}")
    builder.add_cloth_mesh(pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0, vel=wp.vec3(0.0, 0.0, 0.0),
                           vertices=[wp.vec3(*p) for p in rv], indices=tf.ravel().tolist(), density=cfg.density,
                           tri_ke=cfg.tri_ke, tri_ka=cfg.tri_ka, tri_kd=cfg.tri_kd, edge_ke=cfg.edge_ke,
                           edge_kd=cfg.edge_kd, particle_radius=cfg.particle_radius)
    builder.color()
    model = builder.finalize(device="cpu")
    if len(pin_idx):
        flags = model.particle_flags.numpy()
        flags[pin_idx] &= ~int(newton.ParticleFlags.ACTIVE)
        model.particle_flags = wp.array(flags, dtype=model.particle_flags.dtype, device="cpu")
    model.soft_contact_ke = cfg.contact_ke
    model.soft_contact_kd = cfg.contact_kd
    model.soft_contact_mu = cfg.contact_mu
    solver = newton.solvers.SolverVBD(model, iterations=cfg.iterations)
    pipeline = newton.CollisionPipeline(model, soft_contact_gap=cfg.contact_gap)
    contacts = pipeline.contacts()
    s0, s1 = model.state(), model.state()
    s0.particle_q.assign(tv)  # start from the template even when the rest shape differs
    control = model.control()
    dt = 1.0 / (cfg.fps * cfg.substeps)

    from data.garments import edge_lengths

    edges, rest_len = edge_lengths(rv, tf)
    free = ~(pin[edges[:, 0]] & pin[edges[:, 1]])  # kinematic edges are not the solver's
    edges, rest_len = edges[free], rest_len[free]
    query = MeshQuery(rest, faces_b)
    kept, kept_idx, inside_frac, deep_frac = [], [], [], []
    dropped = {"blowup": 0, "inside": 0, "far": 0}
    if skirt:
        from data.garments import boundary_loops

        dropped.update(leg_outside=0, between_legs=0)
        hem = min(boundary_loops(tf), key=lambda lp: tv[lp, 1].mean())
        thigh_j = bo.joints[:, [body.joint_index(n) for n in THIGH_JOINTS]].numpy()
    good_q = s0.particle_q.numpy().copy()
    wm = body_mesh.mesh  # the warp mesh the collision pipeline reads
    t0 = time.perf_counter()
    for k in range(len(all_b)):
        prev_body = body_verts[k - 1] if k > 0 else rest
        for sub in range(cfg.substeps):
            # the collider moves a little every substep: a limb that jumped a whole frame's motion
            # (several cm) at once would pass through the cloth before any contact is detected
            a = (sub + 1) / cfg.substeps
            wm.points.assign((1 - a) * prev_body + a * body_verts[k])
            wm.refit()
            if len(pin_idx):
                a = (sub + 1) / cfg.substeps
                prev = pin_path[k - 1] if k > 0 else tv[pin_idx]
                q_now = s0.particle_q.numpy()
                q_now[pin_idx] = (1 - a) * prev + a * pin_path[k]
                s0.particle_q.assign(q_now)
            if carry_m is not None:
                m_prev = carry_m[k - 1] if k > 0 else np.broadcast_to(np.eye(4, dtype=carry_m.dtype), carry_m.shape[1:])
                m_a = (1 - a) * m_prev + a * carry_m[k]
                m_b = (1 - (sub / cfg.substeps)) * m_prev + (sub / cfg.substeps) * carry_m[k]
                step_m = np.linalg.solve(m_b.transpose(0, 2, 1), m_a.transpose(0, 2, 1)).transpose(0, 2, 1)
                q_now = s0.particle_q.numpy()
                moved = np.einsum("vab,vb->va", step_m[:, :3, :3], q_now) + step_m[:, :3, 3]
                q_now = q_now + cfg.carry * (moved - q_now)
                if len(pin_idx):
                    q_now[pin_idx] = s0.particle_q.numpy()[pin_idx]
                s0.particle_q.assign(q_now.astype(np.float32))
            if sub == 0 or cfg.collide_every_substep:
                pipeline.collide(s0, contacts)
            s0.clear_forces()
            solver.step(s0, s1, control, contacts, dt)
            s0, s1 = s1, s0
        q = s0.particle_q.numpy()
        rec = k - cfg.settle_frames  # index in the motion, < 0 while settling
        blown = (not np.isfinite(q).all()) or \
            (np.linalg.norm(q[edges[:, 0]] - q[edges[:, 1]], axis=1) / rest_len).max() > cfg.max_stretch
        if blown:
            # restore the last good cloth at rest so the sequence can go on
            s0.particle_q.assign(good_q)
            s0.particle_qd.zero_()
            if rec >= 0:
                dropped["blowup"] += 1
        else:
            good_q = q.copy()
            if rec >= 0:
                query.update(body_verts[k])
                c = query.closest(q, sign="winding")
                inside = c.sign < 0
                deep = float((inside & (c.distance > cfg.inside_depth)).mean())
                if deep > cfg.max_inside:
                    dropped["inside"] += 1
                elif float(c.distance.max()) > cfg.max_distance:
                    dropped["far"] += 1
                elif skirt and (why := skirt_drop_reason(q, hem, dict(zip(THIGH_JOINTS, thigh_j[k])), cfg)):
                    dropped[why] += 1
                else:
                    kept.append(q.astype(np.float32))
                    kept_idx.append(rec)
                    inside_frac.append(float(inside.mean()))
                    deep_frac.append(deep)
        if progress is not None:
            progress(k + 1)
    spf = (time.perf_counter() - t0) / len(all_b)
    idx = np.asarray(kept_idx, dtype=np.int64)
    n = len(tv)
    return DrapeResult(
        garment_vertices=np.stack(kept) if kept else np.zeros((0, n, 3), np.float32),
        betas=np.repeat(betas.numpy()[None].astype(np.float32), len(idx), 0),
        pose=poses.numpy().astype(np.float32)[idx] if len(idx) else np.zeros((0,) + tuple(poses.shape[1:]), np.float32),
        transl=np.zeros((len(idx), 3), np.float32), frame_index=idx, dropped=dropped,
        inside_fraction=np.asarray(inside_frac, dtype=np.float32),
        deep_inside_fraction=np.asarray(deep_frac, dtype=np.float32), seconds_per_frame=spf)
