"""Training of the pose prior (:mod:`dig_models.pose_prior`) and ``dig train pose-prior``.

Data: a directory of CMU MotionBuilder-friendly BVH files (retargeted onto Anny ``cmu_mb``
by :mod:`data.poses`) or of AMASS ``.npz`` sequences (SMPL, with ``--body smpl:PATH``).
Subjects whose number is a multiple of 7 are held out (:func:`data.poses.split_corpus`);
the training set is doubled by left/right mirroring, and each batch's *inputs* get a few
degrees of rotation noise (a denoising VAE generalises better from a small corpus). With
``limb_mix`` > 0 each limb (both legs, both arms, the neck and head) of each training pose
is, with that probability, replaced by the same limb of another pose of the batch (its
rotations relative to its parent): 660 frames show few of the combinations of arm, leg and
head poses that people take.

Loss per batch (VPoser's terms): rotation-matrix MSE + geodesic angle + joint-position
error of the decoded pose through the body's kinematics + KL(q(z|θ) ‖ N(0, I)).
The epochs run in :class:`dig_models.training.TrainLoop`: checkpoints (model, optimiser, RNG,
epoch) are written atomically every few epochs; ``--resume`` continues from one.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

from dig_models.lazy import no_grad


@dataclass(frozen=True)
class PosePriorTrainConfig:
    """Training hyper-parameters.

    Attributes:
        epochs: passes over the (mirrored) training set. (Default: 800)
        batch_size: (Default: 64)
        lr: Adam learning rate, cosine-decayed to 5 % over the run. (Default: 1e-3)
        weight_decay: AdamW weight decay. (Default: 1e-4)
        w_rotmat, w_geodesic, w_joints, w_kl: loss weights (joints in metres).
        input_noise_deg: std of the rotation noise added to the encoder's inputs. (Default: 3)
        limb_mix: probability, per limb and training pose, of taking that limb from another
            pose of the batch (:func:`mix_limbs`). 0.5 with 800 epochs (the shipped weights)
            against none with 400 (the earlier default), held-out subjects: reconstruction
            12.5° → 10.5°, keypoint-fit joint error 99 → 80 mm; 800 epochs without mixing
            was worse than 400 (dig_models/weights/pose_prior/MODEL_CARD.md). (Default: 0.5)
        seed: RNG seed. (Default: 0)
        checkpoint_every: epochs between checkpoints. (Default: 25)
    """

    epochs: int = 800
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    w_rotmat: float = 1.0
    w_geodesic: float = 1.0
    w_joints: float = 10.0
    w_kl: float = 5e-3
    input_noise_deg: float = 3.0
    limb_mix: float = 0.5
    seed: int = 0
    checkpoint_every: int = 25


# ---------------------------------------------------------------------- data
def load_corpus(poses_dir: str | Path, body):
    """BVH or AMASS corpus in ``poses_dir`` for ``body`` → PoseCorpus."""
    from data.poses import load_amass_corpus, load_bvh_corpus

    poses_dir = Path(poses_dir)
    if not poses_dir.is_dir():
        raise FileNotFoundError(f"{poses_dir}: pose directory not found (pass --poses or set DIG_POSES_DIR)")
    if any(poses_dir.glob("*.bvh")):
        if body.name != "anny":
            raise ValueError(f"{poses_dir}: BVH retargeting targets Anny's cmu_mb rig, not body {body.name!r}")
        return load_bvh_corpus(poses_dir, body)
    if any(poses_dir.rglob("*.npz")):
        if body.num_joints != 24:
            raise ValueError(f"{poses_dir}: AMASS npz holds SMPL poses; pass --body smpl:PATH (got {body.name})")
        return load_amass_corpus(poses_dir, tuple(body.joint_names))
    raise FileNotFoundError(f"{poses_dir}: no .bvh files and no AMASS .npz files")


def prepare(corpus):
    """(train poses with mirror images, held-out corpus)."""
    import torch
    from data.poses import mirror_pose, split_corpus

    train, held = split_corpus(corpus)
    if len(train.poses) == 0:
        raise ValueError("the training split is empty (every subject is held out)")
    x = train.poses.clone()
    x[:, 0] = 0.0  # the prior models the body without the root
    return torch.cat([x, mirror_pose(x, corpus.joint_names)]), held


# the first joint of each limb: its subtree is what :func:`mix_limbs` exchanges
LIMB_ROOTS = ("LHipJoint", "RHipJoint", "LeftShoulder", "RightShoulder", "Neck",  # Anny cmu_mb
              "left_hip", "right_hip", "left_collar", "right_collar", "neck")  # SMPL


def limb_groups(joint_names, parents) -> list[list[int]]:
    """Joint indices of each limb's subtree (:data:`LIMB_ROOTS` present in ``joint_names``)."""
    names = list(joint_names)
    groups = []
    for root in (n for n in LIMB_ROOTS if n in names):
        sub, grew = {names.index(root)}, True
        while grew:
            new = {j for j, p in enumerate(parents) if p in sub} - sub
            sub |= new
            grew = bool(new)
        groups.append(sorted(sub))
    return groups


def mix_limbs(rot: torch.Tensor, groups: list[list[int]], p: float, gen: torch.Generator) -> torch.Tensor:
    """(B, J, 3, 3) local rotations with each group of each pose replaced, with probability
    ``p``, by that group of a random pose of the batch."""
    import torch

    out = rot.clone()
    b = len(rot)
    for g in groups:
        rows = (torch.rand(b, generator=gen) < p).nonzero()[:, 0]
        if len(rows):
            donors = torch.randint(0, b, (len(rows),), generator=gen)
            idx = torch.as_tensor(g)
            out[rows[:, None], idx] = rot[donors[:, None], idx]
    return out


# ---------------------------------------------------------------------- losses
def _perturb(rot: torch.Tensor, std_rad: float, gen: torch.Generator) -> torch.Tensor:
    import torch
    import roma

    noise = torch.randn(*rot.shape[:-2], 3, generator=gen, dtype=rot.dtype) * std_rad
    return roma.rotvec_to_rotmat(noise) @ rot


def vae_losses(prior, rot: torch.Tensor, kin, cfg: PosePriorTrainConfig, gen: torch.Generator | None):
    """Loss terms for a batch of (B, J, 3, 3) target poses.

    Args:
        kin: (canonical_joints (J, 3), canonical_rot (J, 3, 3), parents) for joint positions.
        gen: generator for the input noise and the reparametrisation; None: no noise, z = μ.

    Returns:
        dict of scalar tensors: rotmat, geodesic (rad), joints (m), kl, total.
    """
    import torch
    import roma

    from data.poses import joints_from_pose

    x = rot if gen is None or cfg.input_noise_deg <= 0 else _perturb(rot, math.radians(cfg.input_noise_deg), gen)
    mu, std = prior.encode(x)
    if gen is None:
        z = mu
    else:
        z = mu + std * torch.randn(mu.shape, generator=gen, dtype=mu.dtype)
    out = prior.decode_rotmat(z)
    body_t, body_o = rot[:, 1:], out[:, 1:]
    rotmat = ((body_o - body_t) ** 2).sum((-1, -2)).mean()
    # clamp below asin's pole at 180° (an infinite gradient there turned a run into NaN)
    geo = roma.rotmat_geodesic_distance(body_o, body_t, clamping=1.0 - 1e-6).mean()
    cj, cr, parents = kin
    j_t = joints_from_pose(rot, cj, cr, parents)
    j_o = joints_from_pose(out, cj, cr, parents)
    joints = (j_o - j_t).norm(dim=-1).mean()
    kl = (0.5 * (mu**2 + std**2 - 1.0) - torch.log(std)).sum(-1).mean()
    total = cfg.w_rotmat * rotmat + cfg.w_geodesic * geo + cfg.w_joints * joints + cfg.w_kl * kl
    return {"rotmat": rotmat, "geodesic": geo, "joints": joints, "kl": kl, "total": total}


# ---------------------------------------------------------------------- evaluation
@no_grad
def evaluate(prior, held_poses: torch.Tensor, seed: int = 0, num_random: int = 1000) -> dict:
    """Held-out figures: reconstruction error (degrees) and energy vs random poses.

    Returns:
        dict with ``recon_deg_mean`` (mean over poses and body joints of the geodesic angle
        between θ and decode(μ_enc(θ))), ``recon_deg_median``, ``recon_deg_p95`` (per pose
        means), ``energy_heldout_median``, and for random joint-angle poses with joint angles
        up to 90° and 45°, ``energy_random{90,45}_median`` and ``frac_lower{90,45}`` — the
        fraction of (held-out, random) pairs in which the held-out pose has the lower energy
        (``..._latent_only``: the same with VPoser's ‖μ‖² alone).
    """
    import torch
    from dig_models.pose_prior import geodesic_degrees, random_joint_angle_poses

    prior = prior.eval()
    x = held_poses.clone().float()
    x[:, 0] = 0.0
    err = geodesic_degrees(prior.reconstruct(x), x)[:, 1:]
    per_pose = err.mean(1)
    e_held = prior.energy(x)
    lat_held = prior.latent_energy(x)
    out = {"num_heldout": int(len(x)), "recon_deg_mean": float(err.mean()),
           "recon_deg_median": float(per_pose.median()), "recon_deg_p95": float(per_pose.quantile(0.95)),
           "energy_heldout_median": float(e_held.median())}
    gen = torch.Generator().manual_seed(seed)
    for deg in (90, 45):
        rnd = random_joint_angle_poses(num_random, x.shape[1], math.radians(deg), gen)
        e_rnd = prior.energy(rnd)
        out[f"energy_random{deg}_median"] = float(e_rnd.median())
        out[f"frac_lower{deg}"] = float((e_held[:, None] < e_rnd[None, :]).float().mean())
        lat_rnd = prior.latent_energy(rnd)
        out[f"frac_lower{deg}_latent_only"] = float((lat_held[:, None] < lat_rnd[None, :]).float().mean())
    return out


# ---------------------------------------------------------------------- training
def train_pose_prior(train_poses: torch.Tensor, prior, kin, cfg: PosePriorTrainConfig,
                     checkpoint: Path | None = None, resume: bool = False, progress: bool = True,
                     stop_after: int | None = None, groups: list[list[int]] | None = None) -> dict:
    """Train ``prior`` in place on (N, J, 3) poses.

    Args:
        kin: (canonical_joints (J, 3), canonical_rot (J, 3, 3), parents) of the body.
        checkpoint: checkpoint path, written every ``cfg.checkpoint_every`` epochs and when the
            call ends (:class:`dig_models.training.TrainLoop`).
        resume: continue from ``checkpoint`` if it exists (same settings required).
        stop_after: stop after this many epochs in this call (as an interruption would).
        groups: the limbs ``cfg.limb_mix`` exchanges (:func:`limb_groups`); default: those of
            ``prior.config.joint_names`` and ``kin``'s parents.

    Returns:
        {'epochs', 'seconds', 'final_loss'}.
    """
    import torch

    from dig_models.body.lbs import pose_to_rotmat
    from dig_models.training import TrainLoop, seed_everything

    seed_everything(cfg.seed)
    rot_all = pose_to_rotmat(train_poses.float())
    opt = torch.optim.AdamW(prior.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs, eta_min=0.05 * cfg.lr)
    settings = {"train_config": asdict(cfg), "prior_config": asdict(prior.config)}

    def check(ck: dict, path: Path) -> None:
        if any(ck.get(k) != v for k, v in settings.items()):
            raise ValueError(f"{path}: checkpoint was made with other settings; delete it or train without --resume")
        if "epoch" in ck:  # the key names of checkpoints written before the shared loop
            ck["step"], ck["elapsed"] = ck.pop("epoch"), ck.pop("seconds")

    loop = TrainLoop(cfg.epochs, opt, sched, state={"model": prior}, extra=settings, on_load=check,
                     checkpoint=checkpoint, seed=cfg.seed, resume=resume, checkpoint_every=cfg.checkpoint_every,
                     stop_after=stop_after, progress=progress, desc="pose prior", unit="epoch",
                     postfix=lambda t: {"loss": f"{t['loss']:.4f}"})
    if cfg.limb_mix > 0 and groups is None:
        groups = limb_groups(prior.config.joint_names, kin[2])
    n = len(rot_all)

    def epoch(loop: TrainLoop) -> dict:
        gen = loop.generator
        prior.train()
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        for i in range(0, n, cfg.batch_size):
            idx = perm[i:i + cfg.batch_size]
            batch = rot_all[idx] if cfg.limb_mix <= 0 else mix_limbs(rot_all[idx], groups, cfg.limb_mix, gen)
            loss = vae_losses(prior, batch, kin, cfg, gen)
            if not torch.isfinite(loss["total"]):
                raise RuntimeError(f"pose prior training diverged at epoch {loop.step} (loss {float(loss['total'])})")
            loop.optimise(loss["total"], clip_grad_norm=5.0)
            total += float(loss["total"].detach()) * len(idx)
        return {"loss": total / n}

    loop.run(epoch)
    return {"epochs": cfg.epochs, "seconds": round(loop.elapsed, 1), "final_loss": loop.terms.get("loss", float("nan"))}


def run_training(poses_dir: Path, body_spec: str, out: Path, cfg: PosePriorTrainConfig,
                 hidden: int = 256, resume: bool = False, progress: bool = True, command: str = "") -> dict:
    """Load data, train, evaluate on the held-out split, write weights (atomically)."""
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the model is small: more threads only contend on a shared CPU
    try:
        return _run_training(poses_dir, body_spec, out, cfg, hidden, resume, progress, command)
    finally:
        torch.set_num_threads(threads)


def _run_training(poses_dir, body_spec, out, cfg, hidden, resume, progress, command) -> dict:
    import torch
    from dig_models.body import load_body_model
    from dig_models.pose_prior import PosePrior, PosePriorConfig, save_pose_prior
    from data.poses import canonical_frames

    body = load_body_model(body_spec)
    corpus = load_corpus(poses_dir, body)
    train, held = prepare(corpus)
    _, cj = canonical_frames(body)
    kin = (cj.float(), body.canonical_rotations.float(), list(body.parents))
    torch.manual_seed(cfg.seed)  # the initial weights too: torch's own start seed differs per process
    prior = PosePrior(PosePriorConfig(tuple(body.joint_names), hidden=hidden, body=body_spec))
    prior.set_input_statistics(train)
    out.parent.mkdir(parents=True, exist_ok=True)
    stats = train_pose_prior(train, prior, kin, cfg, out.with_name(out.name + ".ckpt"), resume, progress)
    figures = evaluate(prior, held.poses, cfg.seed) if len(held.poses) else {}
    info = {"command": command, "data": str(poses_dir), "body": body_spec,
            "num_poses": len(corpus.poses), "num_train_with_mirror": len(train),
            "heldout_subjects": sorted(set(held.subjects)), "train_config": asdict(cfg),
            **stats, **figures}
    save_pose_prior(prior, out, info)
    ckpt = out.with_name(out.name + ".ckpt")
    if ckpt.exists():  # finished: the checkpoint only served resuming (and must not ship with weights)
        ckpt.unlink()
    return info


# ---------------------------------------------------------------------- CLI
def _cmd(args) -> int:
    from data.poses import default_poses_dir

    poses = Path(args.poses) if args.poses else default_poses_dir()
    if args.out:
        out = Path(args.out)
    else:
        out = Path("runs/pose_prior") / ("cmu_mb.safetensors" if args.body.startswith("anny") else "smpl.safetensors")
    if args.epochs is not None and args.epochs < 1:
        raise ValueError(f"--epochs must be >= 1, got {args.epochs}")
    if args.limb_mix is not None and not 0.0 <= args.limb_mix <= 1.0:  # NaN fails too
        raise ValueError(f"--limb-mix must be a probability from 0 to 1, got {args.limb_mix}")
    cfg = PosePriorTrainConfig(**{k: v for k, v in (("epochs", args.epochs), ("seed", args.seed),
                                                    ("limb_mix", args.limb_mix)) if v is not None})
    # the command as given (its non-default options), for the record stored with the weights
    flags = [(f"--{k.replace('_', '-')}", getattr(args, k))
             for k in ("poses", "body", "out", "epochs", "seed", "hidden", "limb_mix")]
    defaults = {"--body": "anny", "--hidden": 256}
    command = " ".join(["dig train pose-prior"] + [f"{k} {v}" for k, v in flags
                                                  if v is not None and defaults.get(k) != v])
    info = run_training(poses, args.body, out, cfg, hidden=args.hidden, resume=args.resume, command=command)
    keys = ("num_poses", "seconds", "recon_deg_mean", "recon_deg_median", "frac_lower90", "frac_lower45")
    print(json.dumps({"out": str(out), **{k: info[k] for k in keys if k in info}}, indent=1))
    return 0


def register_train(tsub) -> None:
    """Add ``dig train pose-prior``."""
    p = tsub.add_parser("pose-prior", help="train the VPoser-style pose prior on CMU BVH (Anny) or AMASS (SMPL)")
    p.add_argument("--poses", help="BVH or AMASS npz directory (default: $DIG_POSES_DIR or the shipped data/poses/cmu)")
    p.add_argument("--body", default="anny", help="body model: 'anny' for BVH, 'smpl:PATH' for AMASS (default: anny)")
    p.add_argument("--out", help="weights .safetensors (default: runs/pose_prior/cmu_mb.safetensors, smpl.safetensors "
                                 "for SMPL; the shipped prior is replaced only when this names "
                                 "dig_models/weights/pose_prior/cmu_mb.safetensors)")
    p.add_argument("--epochs", type=int, default=None, help=f"epochs (default: {PosePriorTrainConfig.epochs})")
    p.add_argument("--seed", type=int, default=None, help="RNG seed (default: 0)")
    p.add_argument("--hidden", type=int, default=256, help="MLP width (default: 256)")
    p.add_argument("--limb-mix", type=float, default=None,
                   help=f"probability per limb and pose of taking that limb from another pose "
                        f"(default: {PosePriorTrainConfig.limb_mix})")
    p.add_argument("--resume", action="store_true", help="continue from OUT.ckpt if it exists")
    p.set_defaults(func=_cmd)
