"""`dig eval-synthetic`: fit rendered held-out garments and compare with the ground truth.

Held-out (TEST HARD) draped frames are rendered to CIHP label maps + cameras + keypoints
(:mod:`fitting.synthetic`) and fitted three ways — the analogue of the paper's synthetic table:

* ``ours``: body and garment jointly, from a perturbed body initialisation;
* ``ours_no_init`` (on request): the same without any body initialisation — what ``dig fit``
  does with a label map, keypoints and a camera only (the body starts from
  :func:`fitting.fit.initial_body`);
* ``ours_gt_body``: garment only, the ground-truth body fixed;
* ``baseline``: garment only on the ground-truth body with closest-body-vertex skinning
  (SMPLicit's draping: no learned skinning, no Δx_θ, no collision step), fitted by our
  rendered soft IoU — the draping ablation;
* ``smplicit``: the same draping fitted by SMPLicit's own procedure
  (:mod:`fitting.smplicit_fit`: canonical points posed by closest-vertex skinning, labelled by
  the pixel they land on, no rendering) — the paper's image-fitting baseline, Table synthetic.

All of them start each garment's z with the fit's latent search (the best of the mean code and
the family mean codes, :meth:`fitting.fit.Fitter.choose_latents`), so the comparison is
between the draping models and the losses, not between starting points.

Per fit: CD (×10⁻⁴ m²) and NC (%) of the posed garment against the simulated one, IR (%) of
the garment inside the fitted body, body MVE (mm) and the per-class IoU. The ``truth`` row is
the IR of the simulated garment on its own body: where the body overlaps itself (thighs pressed
together) the simulated cloth is inside the other part too, and a fit's IR is read against it.

Figures (session 13, shipped weights, ``dig eval-synthetic --n 20``, 10 upper and 10 lower
items; out/eval_s13). ``ours``, ``ours_gt_body`` and ``baseline`` are session 12's fits
(out/eval_s12: the garments also rendered two-sided while optimising, which measured no
different from today's one-sided default, see below); ``smplicit`` was added to that folder
(``--variants smplicit``, ~50 s per fit with another job beside it):

| method / garment | CD (×10⁻⁴) | centred CD | NC (%) | IR (%) | centred body MVE (mm) | mean IoU |
|---|---|---|---|---|---|---|
| ours / upper | 635.4 | 16.47 | 73.0 | 0.69 | 51.7 | 0.916 |
| ours / lower | 168.0 | 15.89 | 72.1 | 0.59 | 49.3 | 0.902 |
| ours, GT body / upper | 5.13 | 5.13 | 85.7 | 0.65 | – | 0.906 |
| ours, GT body / lower | 5.15 | 5.15 | 84.4 | 0.65 | – | 0.920 |
| closest-vertex draping, our loss / upper | 8.68 | 8.68 | 83.3 | 4.34 | – | 0.889 |
| closest-vertex draping, our loss / lower | 8.54 | 8.54 | 83.1 | 5.61 | – | 0.882 |
| SMPLicit procedure / upper | 7.35 | 7.35 | 83.3 | 3.71 | – | 0.877 |
| SMPLicit procedure / lower | 8.75 | 8.75 | 82.6 | 2.05 | – | 0.863 |
| simulation / upper, lower | – | – | – | 2.52, 1.66 | – | – |

Ours with the true body against the SMPLicit procedure: CD 1.43× / 1.70× lower (means; median
of the per-item ratios 1.51× / 1.91×), better on 17 of 20 items (7 / 10 upper, all 10 lower);
the paper's Table synthetic has 4.0× / 2.0×. The two baselines are alike (CD 7.35 / 8.75
against 8.68 / 8.54, and the same median ratios): with the draping fixed, SMPLicit's point loss
and our rendered soft IoU recover z about equally well, at a lower garment IoU (0.80 against
0.87 for ours with the GT body, on the garment class alone). What the paper's 4× also measures — SMPLicit's own garment
model, trained on other data — is not here: every variant shares our SDF, its latent space and
the latent search. ``ours``' centred CD (the garment moved with the body's centroid error) is
3× the GT-body one: the body's pose error (centred MVE ~50 mm) is what a fit from one image
loses most garment accuracy to. ``ours``' uncentred CD is dominated by the body's depth, which
one view does not fix (uncentred MVE 151 / 118 mm).

Session 12 (out/eval_s12b, the session-12 defaults, ``--variants ours``): ours mean IoU 0.916 /
0.901, CD 571.8 / 162.2, IR 0.49 / 0.44 %, centred MVE 53.4 / 47.2 mm (the perturbed
initialisation's centred MVE is 175.1 mm: −70 % / −73 %). Session 12 renders the label maps'
garments two-sided (:mod:`fitting.render`; one-sided, 2.2 % of the simulated garments' visible
pixels were back faces labelled background) and takes one silhouette sample per pixel in the
gradient pass (``FitConfig.grad_spp``). Against session 11 (out/eval_s11_ks01, one-sided
targets; ``benchmarks/compare_eval.py``): ours mean IoU 0.911 / 0.900 → 0.916 / 0.901 (better
on 13 of 20 items), centred MVE 55.6 / 49.0 → 53.4 / 47.2 mm, GT-body CD 5.26 / 5.23 → 5.13 /
5.15 (better on 17 of 20), baseline CD 8.74 / 8.39 → 8.68 / 8.54. ``ours`` optimised two-sided
(out/eval_s12) against one-sided (out/eval_s12b): mean IoU 0.909 / 0.908 (10 of 20 each way),
IR 0.64 / 0.47 %; GT body on the 5 items with the most back faces (``--items 1,8,14,17,19
--set two_sided_garments=False``): mean IoU 0.870 both, CD 7.82 / 7.88. Mean IoU is the mean of
the body's and the garment's.

Session 14: keypoints and the body's initialisation (``ours`` and ``ours_no_init``, 20 items,
shipped weights; out/eval_s14_ours_final, out/eval_s14_lift; session 13's code in out/eval_s14,
which is out/eval_s12b plus ``--variants ours_no_init``):

| fit | centred MVE mean / median (mm) | mean IoU | centred CD mean / median | IR (%) |
|---|---|---|---|---|
| ours, session 13 (upper, lower) | 53.4, 47.2 / 51.0 | 0.916, 0.901 | 17.03, 15.84 / 13.76 | 0.49, 0.44 |
| ours, session 14 | 50.4, 46.6 / 44.8 | 0.917, 0.901 | 14.66, 18.33 / 12.63 | 0.38, 0.47 |
| ours_no_init, session 13 | 189.6, 188.2 / 192.5 | 0.850, 0.813 | 120.9, 134.1 / 101.1 | 0.06, 0.00 |
| ours_no_init, session 14 | 126.2, 151.4 / 103.6 | 0.892, 0.863 | 58.9, 145.4 / 40.7 | 0.10, 0.52 |

``ours_no_init`` is what a user gets from a label map, OpenPose keypoints and a camera: session
13's fit of it was hardly better than its rest-pose start (IoU 0.83). What changed: the face and
foot keypoints are fitted (surface landmarks; with them the head's global orientation error of
``ours`` fell from 12.6° to 2.6° and the feet's from 8.2 / 6.1° to 4.4 / 4.8°,
``benchmarks/body_error.py``); without an initial
pose the global stage fits the trunk's keypoints only, the limbs are lifted onto their keypoint
rays before the body stage, and depth-mirrored limbs are tried (:mod:`fitting.limbs`; on 5
hard items the trunk-only global stage alone took the centred MVE from 321 to 265 mm: ``--items
0,6,8,17,19 --variants ours_no_init --set lift_limbs=False --set limb_flip_at=0``, then without the
landmarks). 6 of 20
``ours_no_init`` items got worse (003, 004, 005, 012, 014 by 32–66 mm, 009 by 6), 14 better;
item 019's lower garment (a 607 centred CD, a leg folded the wrong way) carries the lower mean.
The pose prior's weight 0.005 instead of 0.02 did not help either fit (``ours``, 10 items: centred
MVE 47.9 against 52.3 mm, but centred CD 14.0 against 17.8 and mixed per item; ``ours_no_init``
with flips off: median 131 against 104 mm), although the fitted poses' prior energy (2–11) is far
below the true poses' (16–65): the prior, trained on 660 CMU poses, pulls towards its training
poses.

Session 15 (``ours_no_init``, the same 20 items re-fitted from session 14's inputs; out/eval_s14_noinit_final
is session 14's final code, out/eval_s15_hinge this session's hinged lifting with ``--set
w_facing=0``, out/eval_s15_facing with ``--set w_facing=3``, the default since):

| fit | centred MVE mean / median (mm) | mean IoU | centred CD mean / median | feet orientation error | pelvis yaw |
|---|---|---|---|---|---|
| ours_no_init, session 14 | 150.3 / 103.8 | 0.894, 0.860 | 71.7, 147.3 / 47.7 | 42.3° / 28.7° | 17.1° |
| ours_no_init, session 15, ``w_facing=0`` | 98.2 / 89.3 | 0.903, 0.894 | 29.4, 60.3 / 28.6 | 6.3° / 5.6° | 17.3° |
| … with ``w_facing=3`` (the default since) | 90.1 / 82.1 | 0.906, 0.894 | 29.1, 58.1 / 23.6 | 5.8° / 5.2° | 1.7° |
| turned ±36° (``--max-yaw 45``), ``w_facing=0`` | 110.2 / 103.4 | 0.866, 0.889 | 40.4, 59.6 / 37.9 | 5.1° / 7.1° | 24.1° |
| turned ±36°, ``w_facing=3`` | 93.2 / 80.5 | 0.885, 0.889 | 28.6, 50.5 / 18.4 | 4.9° / 6.5° | 15.7° |

(feet and yaw: ``benchmarks/body_error.py DIR --variant ours_no_init``; the turned rows:
out/eval_s15_yaw45 and out/eval_s15_yaw45_facing, ``--max-yaw 45`` drew turns of −36° to +25°.) Five items (001, 006,
013, 017, 019) had a foot turned 120–177° from the truth: lifting a deeply bent knee by the
smallest rotation onto the near point of the ankle's ray twisted the shin about itself; knees and
elbows now turn about their hinge axis and a knee takes the far point when only that one bends
it backwards (:func:`fitting.limbs.lift_bone`), and the depth flips use the hinge too. 16 of 20
items better. What is left: arms pointing backwards fitted pointing forwards (006, 019: the
right arm 110–120° off; its mirror is tried but the pose prior prefers arms in front), and the
pelvis yaw: the trunk's keypoints turned bodies by ±30° whichever way they faced, and
``FitConfig.w_facing`` (the global stage pulled towards facing the camera, the body stage free)
helps on turned people too. ``ours`` (perturbed start, out/eval_s15_ours): centred MVE 49.5 /
51.2 mm, mean IoU 0.915 / 0.900, centred CD 13.02 / 21.66, IR 0.30 / 0.49 % — session 14's within
noise (no flip kept, and the lifting and the facing term only run without an initial pose).

Session 16: the pose prior retrained with limb mixing (``dig train pose-prior``, now ``--limb-mix
0.5 --epochs 800``; dig_models/weights/pose_prior/MODEL_CARD.md), the same 20 items, everything
else unchanged (out/eval_s16_noinit, out/eval_s16_ours against out/eval_s15_facing and
out/eval_s15_ours; ``benchmarks/compare_eval.py``):

| fit | centred MVE mean / median (mm) | mean IoU (upper, lower) | centred CD mean / median | IR (%) |
|---|---|---|---|---|
| ours_no_init, session 15 prior | 90.1 / 82.1 | 0.906, 0.894 | 43.6 / 23.6 | 0.17, 0.70 |
| ours_no_init, limb-mixed prior | 82.8 / 69.9 | 0.904, 0.897 | 31.7 / 19.2 | 0.10, 0.56 |
| ours, session 15 prior | 50.4 / 50.6 | 0.915, 0.900 | 17.3 / 10.9 | 0.30, 0.49 |
| ours, limb-mixed prior | 48.8 / 44.8 | 0.916, 0.905 | 14.6 / 9.5 | 0.36, 0.50 |

Better on 12 of 20 items by centred MVE in both fits, and by mean IoU on 14 (no init) and 15 of
20 (ours). Why: a fitted pose's prior energy was far below the true poses' (the prior pulled
towards its 660 training frames); mixing whole limbs across the training poses cut the held-out
reconstruction from 12.5° to 10.5° and the keypoint-fit joint error from 99 to 80 mm. An
unseeded first training of the same settings (out/eval_s16_mix05e800, ours_no_init) gave 83.7 /
73.1 mm and mean IoU 0.901: the gain is not one lucky run. The prior's weight stays 0.02
(``--set w_pose_prior=``, ours_no_init, out/eval_s16_wp01, out/eval_s16_wp04): 0.01 gave 91.1 /
82.6 mm (6 of 20 items better than 0.02), 0.04 81.3 / 74.7 mm (8 of 20 better) and mean IoU 0.899
against 0.901. Turned people (``--max-yaw 45``, out/eval_s16_yaw45 against
out/eval_s15_yaw45_facing): centred MVE 93.2 / 80.5 → 85.6 / 76.0 mm (16 of 20 items better),
mean IoU 0.887 → 0.893; their pelvis still ends near facing the camera (yaw error 15.7° → 14.6°).
In a one-off trace of item 000 of that set (turned 33°) the fitted pelvis re-turned towards the truth, with the
spine and hips untwisted, and re-optimised for 40 body-stage iterations reached the same loss as
the unturned fit (0.2207 against 0.2203) and a worse MVE (65.3 against 61.1 mm): the loss hardly
sees the pelvis' own turn.

Session 17 (a fresh machine; every row below run in this session, the same 20 items):
``FitConfig.pose_space``, the body joints fitted as θ (``angles``, all sessions before), as θ =
decode(z) ∘ δ in the pose prior's latent space (``latent``: z alone for the first half of the body
stage, then a penalised residual δ), or the body stage run both ways and the branch with the lower
data terms kept (``best``, the default). ours_no_init (out/eval_s17_angles, out/eval_s17_angles2,
out/eval_s17_latent, out/eval_s17_best):

| fit | centred MVE mean / median (mm) | mean IoU (upper, lower) | notes |
|---|---|---|---|
| angles | 86.8 / 72.3 | 0.904, 0.895 | |
| angles, a second run | 86.3 / 71.9 | | keeping per item the run with the lower final loss: 85.7 mm |
| latent | 88.9 / 63.8 | 0.905, 0.883 | keeping per item the lower final loss of angles and latent: 72.0 mm |
| best | 78.7 / 65.9 | 0.905, 0.898 | latent kept on 7 of 20 items; better than angles on 11 of 20 |
| best, ``--set latent_pose_fraction=0.3`` | 79.1 | 0.905 (all) | δ freed earlier: the same |
| ours (perturbed start), angles | 48.9 / 45.2 | 0.914, 0.905 | out/eval_s17_ours_angles; centred CD 12.74, 15.05 |
| ours, best | 51.0 | 0.916, 0.903 | out/eval_s17_ours_best: latent kept on 1 of 20 items, 30 → 59 mm there |

(The "lower final loss kept per item" figures are the last line of ``benchmarks/compare_eval.py``
for the two folders.) The two spaces fail on different items (latent: 152 → 25 mm on item 012, 39 → 125 mm on item 007),
while two runs of the same space differ little: the gain of ``best`` comes from the second basin,
not from a restart. Its choice after the body stage is worse than the end-of-fit one (72.0 mm):
the latent branch's data terms lag at that point (item 012's latent branch, 25 mm in the end, scored
0.166 against 0.143). From a perturbed start the angles branch fits the data better on 19 of 20
items, so with an initial pose ``best`` now runs the angles alone.
Turned people (``--max-yaw 45``, ours_no_init, out/eval_s17_yaw45_angles against
out/eval_s17_yaw45_best): centred MVE 85.7 / 75.0 → 78.4 / 64.6 mm (14 of 20 items better, latent
kept on 6), mean IoU 0.890 both, pelvis yaw error 14.0° → 12.4° (``benchmarks/body_error.py``).

Session 18 (the same machine and items): ``FitConfig.best_probe_iters``, each branch of
``pose_space='best'`` also running its garment latent search and first garment iterations before
the choice, made on the garment stage's data terms (per-class soft IoU, person silhouette,
keypoints); the chosen branch resumes. ours_no_init:

| choice made after | centred MVE mean / median (mm) | mean IoU (upper, lower) | latent kept | folder |
|---|---|---|---|---|
| the body stage (the default) | 78.7 / 65.9 | 0.905, 0.898 | 7 of 20 | out/eval_s17_best |
| … a second run | 81.6 / 71.7 | 0.906, 0.897 | | out/eval_s18_s17best2 (session 17's code) |
| 10 garment iterations | 83.2 / 73.9 | 0.905, 0.897 | 3 of 20 | out/eval_s18_probe10 |
| 20 garment iterations | 72.0 / 63.9 | 0.908, 0.895 | 7 of 20 | out/eval_s18_probe20 |
| … a second and a third run | 77.5 / 71.9, 82.4 / 72.4 | 0.910, 0.896; 0.908, 0.902 | | out/eval_s18_final, out/eval_s18_final2 |
| all 68 (the end of the fit) | 71.4 / 68.5 | 0.915, 0.904 | 15 of 20 | out/eval_s18_probe68 |

The first run with 20 looked like the end-of-fit choice (72.0 mm; item 012, 25 mm in latent and
152 in angles, kept in latent), but its repeats gave 77.5 and 82.4: over the runs, 77.3 mm against
80.2 with the choice after the body stage, better on 11 of 20 items, a paired difference of −2.9 ±
4.4 mm (one standard error). Two runs of the same fit differ by 10 mm per item on average
(drjit's scatter order, amplified by the optimisation), so one 20-item run cannot rank choices
that differ by less than ~5 mm. Turned people (``--max-yaw 45``, out/eval_s18_yaw45_probe20, one
run): 75.4 / 68.2 mm against 78.4 / 64.6 (body-stage choice) and 85.7 / 75.0 (angles). The probe
costs ~10 s a fit, so the default stays the body-stage choice (``best_probe_iters`` 0). The
probe20 and probe10 / probe68 runs predate two exactness fixes of the resume (each branch its own
skinning cache and collider BVH); final and final2 include them.

Session 19 (the same machine and items). The GT-body and SMPLicit fits re-run with today's
code (out/eval_s19_gt, ``--variants ours_gt_body,smplicit``), and under them the CD our models
reach when z is fitted to the simulated garment itself, by the 3D Chamfer distance of the
posed garment, the true body fixed (``benchmarks/cd_floor.py out/eval_s19_gt``: 300 Adam
steps from the image fit's z, the best z by the eval's own metric kept; ``closest``: the same
with SMPLicit's closest-vertex draping, no collision step, from the ``smplicit`` fit's z):

| CD (×10⁻⁴), upper / lower | image fit | 3D oracle (floor) |
|---|---|---|
| ours (learned draping) | 4.84 / 5.05 | 3.68 / 4.38 |
| SMPLicit draping | 7.20 / 8.68 (the SMPLicit procedure) | 5.96 / 7.14 |

SMPLicit's fit over ours: 1.49× / 1.72× (session 13: 1.43× / 1.70×); over our oracle floor,
1.96× / 1.98×. A 4× lower CD than the SMPLicit row is not reachable with these models even with
the simulated garment given in 3D: the floor is set by the garment SDF's latent space and the
draping on held-out garments, not by the image loss (trousers items 001 and 017: 13.1 / 12.5 fitted,
12.4 / 11.6 in the oracle). The paper's 4× compares two garment models; here every row shares
one.

``ours_no_init`` with the choice made at the end of the fit (``--set best_probe_iters=68``,
``dig fit --choose-after end``; out/eval_s19_probe68): centred MVE 71.0 mm (upper 73.4, lower
68.5), mean IoU 0.916 / 0.900, centred CD 21.7 / 37.4, IR 0.29 / 0.78 %; session 18's run gave
71.4 mm. The default (choice after the body stage) run a third time (out/eval_s19_default): 77.5
mm, mean IoU 0.905 / 0.897. Against its three runs (78.7, 81.6, 77.5 mm), each item averaged
over its runs per choice: a paired −8.1 ± 6.5 mm (one standard error), better on 10 of 20
items, mean IoU 0.901 → 0.909 (better on 15 of 20: the choice is made on the data terms),
median 69.2 → 65.5 mm. The runs' means do not overlap (71.0–71.4 against 77.5–81.6), but the
per-item test is weak: the gain is a few items'. Turned people (``--max-yaw 45``,
out/eval_s19_yaw45_end, one run): 76.3 mm, mean IoU 0.895, against 78.4 / 0.890 for the
body-stage choice (out/eval_s17_yaw45_best), 75.4 for a 20-iteration probe and 85.7 for angles:
there the end-of-fit choice gains nothing beyond the noise.
The gain sits on a few items where the latent branch ends better but lags after the body
stage (005: 94 → 36 mm, 012: 146 → 32, 009: 71 → 49); others got worse (004: 95 → 118, 018: 62
→ 80). At the end of the fit the latent branch won on 16 of 20 items (15 in session 18), after
the body stage on 4 and 7 (the two runs). It costs 1.65× the time of a fit (``benchmarks/fit.py``,
interleaved medians 63.6 against 38.5 s), so it is an option (``--choose-after end``), not the
default. Per item, the two end-choice runs differ by 6.6 mm on average.

Items are resumable:
each item's results are written atomically, and a rerun fits only the variants an item lacks
(so removing a variant's entry from an item's ``results.json`` redoes just that fit, and
``--variants smplicit`` adds that column to a folder fitted before it existed).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

VARIANTS = ("ours", "ours_gt_body", "baseline", "smplicit", "ours_no_init")
DEFAULT_VARIANTS = VARIANTS[:4]  # ours_no_init on request (``--variants``): the table has four


def _atomic_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)


def pick_frames(data_dir: Path, n: int, seed: int) -> list[tuple[str, int]]:
    """``n`` (sequence id, frame) pairs from the test_hard split, spread over sequences and frames."""
    from data.formats.index import load_index

    seqs = [s for s in load_index(data_dir / "index.json") if s.get("split") == "test_hard"
            and (data_dir / s["id"] / "DONE").exists()]
    if not seqs:
        raise ValueError(f"{data_dir}: no finished test_hard sequences (run `dig data make` first)")
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        s = seqs[i % len(seqs)]
        out.append((s["id"], int(rng.integers(0, max(1, s["num_frames"])))))
    return out


def perturbed_init(truth: dict, seed: int) -> dict:
    """The ground-truth body with noise: pose 0.15 rad per body joint, β ±0.5, t (5, 5, 15) cm."""
    rng = np.random.default_rng(seed)
    pose = truth["pose"][0].copy()
    pose[1:] += rng.normal(scale=0.15, size=pose[1:].shape)
    pose[0] += rng.normal(scale=0.1, size=3)
    betas = truth["betas"][0] + rng.normal(scale=0.5, size=truth["betas"][0].shape)
    transl = truth["transl"][0] + rng.normal(size=3) * np.array([0.05, 0.05, 0.15])
    return {"betas": betas.tolist(), "pose": pose.tolist(), "transl": transl.tolist()}


def evaluate_fit(out_dir: Path, truth: dict, garment: str, body) -> dict:
    """Metrics of one fit folder against the truth."""
    from data.formats.mesh import load_obj
    from dig_models.metrics import chamfer_distance, interpenetration_ratio, mean_vertex_error, normal_consistency

    report = json.loads((out_dir / "report.json").read_text())
    bv, _ = load_obj(out_dir / "body.obj")
    res = {"iou": report["iou"], "seconds": report["seconds"].get("total_s"),
           "mve_mm": mean_vertex_error(bv, truth["body_vertices"]),
           "mve_centred_mm": mean_vertex_error(bv, truth["body_vertices"], centred=True)}
    gt_v, gt_f = truth[f"{garment}_vertices"], truth[f"{garment}_faces"]
    if (out_dir / f"{garment}.obj").exists():
        gv, gf = load_obj(out_dir / f"{garment}.obj")
        res["cd_1e4"] = 1e4 * chamfer_distance(gv, gf, gt_v, gt_f, count=20000)
        res["cd_centred_1e4"] = centred_cd(gv, gf, bv, truth, garment)
        res["nc"] = normal_consistency(gv, gf, gt_v, gt_f, count=20000)
        res["ir"] = interpenetration_ratio(gv, gf, bv, body.faces.numpy())
    return res


def centred_cd(gv, gf, bv, truth: dict, garment: str) -> float:
    """CD (×1e-4) of a fitted garment moved by the offset between the ground-truth and the fitted
    body's vertex centroids: the garment's error apart from where the body stands (one view
    leaves the depth loose: ``ours``' uncentred body MVE is ~150 mm, centred ~50)."""
    from dig_models.metrics import chamfer_distance

    shift = np.asarray(truth["body_vertices"], np.float64).mean(0) - np.asarray(bv, np.float64).mean(0)
    return 1e4 * chamfer_distance(np.asarray(gv, np.float64) + shift, gf, truth[f"{garment}_vertices"],
                                  truth[f"{garment}_faces"], count=20000)


def _backfill_centred_cd(item: Path, rec: dict) -> bool:
    """Add ``cd_centred_1e4`` to the variants of an item fitted before it existed; True if any."""
    from data.formats.mesh import load_obj

    g, changed = rec["garment"], False
    truth = None
    for v in VARIANTS:
        r = rec.get(v)
        if not r or "cd_1e4" not in r or "cd_centred_1e4" in r or not (item / f"fit_{v}" / f"{g}.obj").is_file():
            continue
        truth = truth if truth is not None else dict(np.load(item / "truth.npz"))
        gv, gf = load_obj(item / f"fit_{v}" / f"{g}.obj")
        bv, _ = load_obj(item / f"fit_{v}" / "body.obj")
        r["cd_centred_1e4"] = centred_cd(gv, gf, bv, truth, g)
        changed = True
    return changed


def truth_metrics(truth: dict, garment: str, body) -> dict:
    """IR (%) of the simulated garment inside its own (ground-truth) body."""
    from dig_models.metrics import interpenetration_ratio

    return {"ir": interpenetration_ratio(truth[f"{garment}_vertices"], truth[f"{garment}_faces"],
                                         truth["body_vertices"], body.faces.numpy())}


def run_eval(n: int, out: str, data: str, iters: int | None, seed: int, resolution: int,
             variants: tuple[str, ...] = DEFAULT_VARIANTS, latent_search: bool = True,
             surface_tracking: bool = True, overrides: dict | None = None,
             only: tuple[int, ...] | None = None, max_yaw: float = 0.0) -> dict:
    """Fit and score the first ``n`` picked frames (``only``: just these item numbers of them,
    numbered as in a full run, so their folders and seeds are the same); writes ``results.json``
    and ``table.md`` over the items fitted in this call. ``max_yaw`` (degrees): each item's
    person is turned about the vertical by a seeded uniform angle in ±max_yaw (0: facing the
    camera, as the draped data are)."""
    import torch
    from tqdm import tqdm

    from data.formats.sequence import load_sequence
    from dig_models.body import load_body_model
    from fitting.camera import Camera
    from fitting.fit import FitConfig
    from fitting.fit_command import read_inputs, run_fit
    from fitting.synthetic import render_frame, save_frame

    data_dir, out_dir = Path(data), Path(out)
    if not (data_dir / "index.json").is_file():
        raise FileNotFoundError(f"{data_dir}: no dataset here (index.json missing); run `dig data make`")
    bad = [k for k in (only or ()) if not 0 <= k < n]
    if bad:  # before the folder is made: a bad --items leaves nothing behind
        raise ValueError(f"--items {bad[0]}: outside the {n} items of --n {n} (0 to {n - 1})")
    if not 0.0 <= max_yaw <= 180.0:  # NaN fails too
        raise ValueError(f"--max-yaw {max_yaw}: expected degrees from 0 to 180")
    body = load_body_model("anny")
    overrides = dict(overrides or {})
    cfg = replace(FitConfig(seed=seed, resolution=resolution, latent_search=latent_search,
                            surface_tracking=surface_tracking), **overrides)
    settings = out_dir / "settings.json"
    from dig_models.garment_model import weights_fingerprint

    from dig_models.pose_prior import prior_file

    prior = prior_file(cfg.pose_prior)
    if not prior.is_file():  # before the folder is made
        raise FileNotFoundError(f"{prior}: pose prior weights not found")
    # the weights too: resuming a folder after the shipped weights changed would mix two models
    wanted = {"latent_search": latent_search, "surface_tracking": surface_tracking, "weights": weights_fingerprint(),
              "pose_prior": hashlib.sha256(prior.read_bytes()).hexdigest()[:12],
              "overrides": json.loads(json.dumps(overrides)),  # as settings.json reads back (tuples → lists)
              "max_yaw": float(max_yaw)}
    if settings.is_file():  # resumed: the items already fitted must have been fitted the same way
        before = json.loads(settings.read_text())
        before.setdefault("max_yaw", 0.0)  # folders from before the option: every person faced the camera
        for key, value in wanted.items():  # a key the folder does not record predates it: not checked
            if key in before and before[key] != value:
                raise ValueError(f"{settings}: this folder was fitted with {key}={before[key]}, this run has "
                                 f"{value}; use another --out")
    else:
        out_dir.mkdir(parents=True, exist_ok=True)
        _atomic_json(settings, wanted)
    if iters:
        cfg = replace(cfg, iters=iters)
    camera = Camera(2.0 * resolution, 2.0 * resolution, resolution / 2, resolution / 2, resolution, resolution)
    items = list(enumerate(pick_frames(data_dir, n, seed)))
    if only is not None:
        items = [items[k] for k in sorted(set(only))]
    results = []
    for k, (seq_id, frame) in tqdm(items, desc="eval-synthetic", unit="item"):
        item = out_dir / "items" / f"{k:03d}_{seq_id}_f{frame:03d}"
        done = item / "results.json"
        rec = json.loads(done.read_text()) if done.exists() else None
        todo = [v for v in variants if rec is None or v not in rec]
        if not todo:  # resumed: nothing left to fit here
            if "truth" not in rec:  # folders written before the truth row
                rec["truth"] = truth_metrics(dict(np.load(item / "truth.npz")), rec["garment"], body)
                _atomic_json(done, rec)
            if _backfill_centred_cd(item, rec):  # ... or before the centred CD
                _atomic_json(done, rec)
            results.append(rec)
            continue
        seq = load_sequence(data_dir / seq_id)
        garment = seq.garment["class"]
        f = seq.frames
        sl = slice(frame, frame + 1)
        yaw = float(np.random.default_rng([seed, k, 7]).uniform(-max_yaw, max_yaw)) if max_yaw else 0.0
        fr = render_frame(body, torch.as_tensor(f["betas"][sl]), torch.as_tensor(f["pose"][sl]),
                          torch.as_tensor(f["transl"][sl]), {garment: (f["garment_vertices"][frame], seq.template_faces)},
                          camera, yaw=math.radians(yaw))
        save_frame(fr, item)
        truth = dict(np.load(item / "truth.npz"))
        _atomic_json(item / "init_perturbed.json", perturbed_init(truth, seed + k))
        _atomic_json(item / "init_truth.json", {"betas": truth["betas"][0].tolist(), "pose": truth["pose"][0].tolist(),
                                                "transl": truth["transl"][0].tolist()})
        rec = rec or {"item": item.name, "sequence": seq_id, "frame": frame, "garment": garment}
        rec["yaw_deg"] = yaw
        rec["truth"] = truth_metrics(truth, garment, body)
        for variant in todo:
            joint = variant in ("ours", "ours_no_init")  # body fitted too, from the keypoints and masks
            init = {"ours": "init_perturbed.json", "ours_no_init": None}.get(variant, "init_truth.json")
            inputs = read_inputs(str(item / "seg.png"), "cihp", camera=str(item / "camera.json"),
                                 keypoints=str(item / "keypoints.json") if joint else None,
                                 body_init=str(item / init) if init else None, garments=garment)
            vcfg = cfg if joint else replace(cfg, optimise_body=False)
            if variant in ("baseline", "smplicit"):  # SMPLicit has no collision step
                vcfg = replace(vcfg, collision_margin=0.0)
            if variant == "smplicit":
                vcfg = replace(vcfg, garment_loss="smplicit")
            fit_dir = item / f"fit_{variant}"
            run_fit(inputs, str(fit_dir), vcfg, skinning="learned" if variant.startswith("ours") else "closest",
                    show_progress=False)
            rec[variant] = evaluate_fit(fit_dir, truth, garment, body)
        _backfill_centred_cd(item, rec)  # the variants fitted before the centred CD existed
        from dig_models.metrics import mean_vertex_error

        init = json.loads((item / "init_perturbed.json").read_text())
        with torch.no_grad():
            v0 = body(torch.tensor([init["betas"]]), torch.tensor([init["pose"]]), torch.tensor([init["transl"]])).vertices[0]
        rec["init_mve_mm"] = mean_vertex_error(v0, truth["body_vertices"])
        rec["init_mve_centred_mm"] = mean_vertex_error(v0, truth["body_vertices"], centred=True)
        _atomic_json(done, rec)
        results.append(rec)
    summary = summarise(results)
    _atomic_json(out_dir / "results.json", {"items": results, "summary": summary})
    (out_dir / "table.md").write_text(table_markdown(summary, len(results)))
    return summary


def summarise(results: list[dict]) -> dict:
    """Mean of each metric per variant and garment class."""
    out: dict = {}
    for variant in VARIANTS + ("truth",):
        for garment in ("upper", "lower"):
            rows = [r[variant] for r in results if r["garment"] == garment and variant in r]
            if not rows:
                continue
            d = {}
            for key in ("cd_1e4", "cd_centred_1e4", "nc", "ir", "mve_mm", "mve_centred_mm", "seconds"):
                vals = [r[key] for r in rows if r.get(key) is not None]
                if vals:
                    d[key] = float(np.mean(vals))
            ious = [np.mean(list(r["iou"].values())) for r in rows if r.get("iou")]
            d["mean_iou"] = float(np.mean(ious)) if ious else None
            d["n"] = len(rows)
            out[f"{variant}/{garment}"] = d
    for key in ("init_mve_mm", "init_mve_centred_mm"):
        inits = [r[key] for r in results if key in r]
        out[key] = float(np.mean(inits)) if inits else None
    out["n_items"] = len(results)
    return out


def table_markdown(summary: dict, n: int) -> str:
    lines = [f"# dig eval-synthetic ({n} items)", "",
             "| method / garment | CD (×10⁻⁴) | centred CD (×10⁻⁴) | NC (%) | IR (%) | body MVE (mm) | centred MVE (mm) "
             "| mean IoU | s / fit | n |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    fmt = lambda v, p=2: "–" if v is None else f"{v:.{p}f}"  # noqa: E731
    for key, d in summary.items():
        if not isinstance(d, dict):
            continue
        lines.append(f"| {key} | {fmt(d.get('cd_1e4'))} | {fmt(d.get('cd_centred_1e4'))} | {fmt(d.get('nc'), 1)} | {fmt(d.get('ir'))} | "
                     f"{fmt(d.get('mve_mm'), 1)} | {fmt(d.get('mve_centred_mm'), 1)} | {fmt(d.get('mean_iou'), 3)} | {fmt(d.get('seconds'), 1)} | {d['n']} |")
    lines += ["", "truth: the simulated garment on its own body (only its IR applies). Centred CD: the garment "
              "moved by the offset between the true and the fitted body's vertex centroids (= CD when the body is "
              "the true one).", "",
              f"Initial (perturbed) body MVE: {fmt(summary.get('init_mve_mm'), 1)} mm, centred "
              f"{fmt(summary.get('init_mve_centred_mm'), 1)} mm (both bodies moved to their vertex centroid).", ""]
    return "\n".join(lines)


def _cmd(args) -> int:
    variants = tuple(v for v in args.variants.split(",") if v)
    for v in variants:
        if v not in VARIANTS:
            raise ValueError(f"--variants: unknown fit {v!r}; expected some of {', '.join(VARIANTS)}")
    from fitting.fit import config_overrides

    summary = run_eval(args.n, args.out, args.data, args.iters, args.seed, args.resolution, variants,
                       latent_search=not args.no_latent_search, surface_tracking=not args.no_surface_tracking,
                       overrides=config_overrides(args.set), only=_item_numbers(args.items), max_yaw=args.max_yaw)
    print(table_markdown(summary, summary["n_items"]))
    return 0


def _item_numbers(text: str | None) -> tuple[int, ...] | None:
    """``--items 3,8`` → (3, 8); None when not given."""
    if not text:
        return None
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"--items {text!r}: expected comma-separated item numbers, e.g. 3,8") from None


def register(sub) -> None:
    """Add ``dig eval-synthetic`` and ``dig render-example`` to the CLI."""
    e = sub.add_parser("render-example", help="render a draped dataset frame as a `dig fit` input (seg.png, camera, keypoints)")
    e.add_argument("--data", default="datasets/dig_default")
    e.add_argument("--sequence", required=True, help="sequence id in the dataset")
    e.add_argument("--frame", type=int, default=-1)
    e.add_argument("--out", required=True)
    e.add_argument("--resolution", type=int, default=256)
    e.add_argument("--add-garment", help="a sequence of the other garment class to put on the same body")

    def render_example(args):
        from fitting.synthetic import make_example

        make_example(args.data, args.sequence, args.frame, args.out, args.resolution, add_garment=args.add_garment)
        print(f"dig render-example: wrote {args.out}/seg.png, camera.json, keypoints.json, truth.npz")
        return 0

    e.set_defaults(func=render_example)

    p = sub.add_parser("eval-synthetic", help="fit rendered held-out garments; CD/NC/IR/MVE vs a baseline")
    p.add_argument("--n", type=int, default=20, help="number of rendered frames")
    p.add_argument("--out", required=True, help="output folder (resumable)")
    p.add_argument("--data", default="datasets/dig_default", help="dataset made by `dig data make`")
    p.add_argument("--iters", type=int, help="iterations per fit (default: FitConfig.iters)")
    p.add_argument("--resolution", type=int, default=256, help="rendered label-map size")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--items", metavar="K,K,...",
                   help="fit only these item numbers of the --n picked (e.g. 8 or 3,8), numbered and seeded as "
                        "in the full run: a cheap check of one item")
    p.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                   help="fits per item, comma-separated (default: ours, ours_gt_body, baseline, smplicit; also "
                        "ours_no_init: body and garments from the keypoints and masks alone, no body initialisation, "
                        "as `dig fit` without --body-init); a rerun fits only the variants an item's results.json lacks")
    p.add_argument("--no-latent-search", action="store_true",
                   help="every fit starts z at the mean code (as `dig fit --no-latent-search`), for the A/B")
    p.add_argument("--no-surface-tracking", action="store_true",
                   help="garment vertices stay put between re-extractions (FitConfig.surface_tracking=False), "
                        "for the A/B")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a fitting.fit.FitConfig field for every fit (e.g. --set garment_lr_final=0.1), "
                        "for an A/B; recorded in the folder's settings.json")
    p.add_argument("--max-yaw", type=float, default=0.0, metavar="DEG",
                   help="turn each item's person about the vertical by a seeded random angle within ±DEG degrees "
                        "(default 0: facing the camera, as the draped data are)")
    p.set_defaults(func=_cmd)
