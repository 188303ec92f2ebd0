"""The paper's evaluation (section 5) on held-out chairs, ours against an NSM+Control baseline.

    python -m model_export.evaluation.evaluate --out runs/eval [--sequences 120]
        [--baseline runs/baseline/couch_models.npz]

Test scenes: held-out chairs with the contacts, bodies and chairs of the capture's held-out
sequences, random start positions 2-3.5 m away facing roughly towards the chair, 16 s each.
Every figure is computed by the same code on the synthesis and on the ground-truth capture:
- distance to contact: per hand with a contact, the closest the palm gets (cm); AP@k the share
  closer than k cm; raw networks (contact lock off) and with the lock as Bake runs it
  (`rollout.finish_motion`: palms, feet, seat lift; the networks' own seated pose);
- APD: mean pairwise distance of per-frame J vectors (the PoseNet J block: root-relative joint
  positions, 6D rotations, velocities) over 1,500 frames drawn from all sequences, for approach
  (before the sit-down starts) and sit (from then on) frames;
- sit success: the pelvis within 12 cm (ground) and 6 cm (height) of the seat goal for 1 s;
- penetration: per-frame deepest capsule penetration into the chair (seat ignored under pelvis and
  thighs, hands ignored at their contacts), mean cm; foot skating: ground speed of a foot while it is
  on the floor by height (within 2.5 cm of its standing height), mean cm/s;
- control response: does the raw palm follow its contact? For test scenes with contacts, the
  contacts are shifted by 10 cm along +-x, +-y, +-z (chair frame) and the scene rolled out again;
  per hand, the palm at its closest approach to the shifted contact, minus the unshifted run's palm
  chosen the same way (closest to the shifted contact), projected on the shift, over the shift's
  length. A hand that ignores its contact scores 0, one that follows it 1. The selection is
  biased low where the unshifted palm passes near the shifted contact on its way (a hand coming
  down onto its contact passes 5 cm from a contact raised by 10 cm: such a shift scores about 0
  even when the shifted palm reaches it), so `control_response_hold` gives the same slope from
  the frames where the unshifted palm holds its contact (within 5 cm): the shifted run's palm
  there minus the unshifted one's, averaged, projected on the shift (0 ignores, 1 follows);
  `control_response_surface`: the same slope for a contact moved 10 cm along the chair's surface
  (both tangents, both ways, projected back onto the surface, one hand at a time), where the
  capture has contacts, rather than off an armrest, into a seat or into the air;
- ContactNet: APD of 10 samples on each of 200 unseen chairs (held-out ranges) and the mean
  distance from each sample to the closest ground-truth contact pair of that seat, beside the
  same figure for each ground-truth pair against the seat's other pairs (leave one out: the floor
  a sampler of the true distribution would reach with this few pairs per seat); and the same
  distance against a dense ground truth, 64 two-handed pairs per held-out seat drawn by the
  capture's own contact procedure (`dense_gt_pairs`), beside the captured pairs' distance to it;
- lock-added lean: per clip, the most trunk lean (pelvis->neck from vertical) the contact lock adds
  to the raw motion on the frames it acts on; the largest and the mean over clips.
Writes report.md, metrics.json, ap_curve.png into --out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from couch_addon.core import features as F
from couch_addon.core import metrics
from couch_addon.core.contact_density import project_to_surface
from couch_addon.core.labels import FOOT_HEIGHT_MARGIN
from couch_addon.core.mesh_field import MeshField
from couch_addon.core.nets import Models, load_models
from couch_addon.core.postprocess import contact_weights
from couch_addon.core.procedural_chairs import _finish, build_chair, chair_by_id, sample_spec, world_to_chair
from couch_addon.core.rollout import finish_motion, make_scene, rollout, sample_contacts, sit_phase
from couch_addon.core.skeleton import Body, forward_kinematics, quat_to_matrix, yaw_of_direction
from model_export.data.capture_format import events, load_sequence, read_index
from model_export.data.capture_report import chair_sdfs
from model_export.evaluation import motion_report  # issue 12: motion-quality figures

SHIPPED = Path(__file__).resolve().parents[2] / "couch_addon" / "weights" / "couch_models.npz"
BASELINE = Path(__file__).resolve().parents[2] / "runs" / "baseline" / "couch_models.npz"
SECONDS = 16.0
THRESHOLDS = (3, 5, 7, 9)
SIT_XY, SIT_Z, SIT_HOLD = 0.12, 0.06, 30
APD_FRAMES = 1500


def heldout_sequences(capture: Path) -> list[dict[str, Any]]:
    entries = [e for e in read_index(capture)["sequences"] if str(e["chair_id"]).startswith("heldout")]
    if not entries:
        raise SystemExit(f"{capture} has no sequences on held-out chairs (model_export.data.synth makes them)")
    return [load_sequence(capture / e["file"]) for e in entries]


def gt_arrays(seq: dict[str, Any]) -> dict[str, np.ndarray]:
    local = quat_to_matrix(seq["local_rot"].astype(np.float64))
    glob, joints = forward_kinematics(local, seq["root_pos"].astype(np.float64), seq["rest_offsets"].astype(np.float64))
    root, yaw = F.root_frames(joints[:, 0], glob[:, 0])
    return {"joints": joints, "glob": glob, "root": root, "yaw": yaw}


def j_vectors(joints: np.ndarray, glob: np.ndarray, root: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    prev = np.concatenate([joints[:1], joints[:-1]])
    return F.joint_block(joints, glob[:, :F.NUM_JOINTS], root, yaw, prev)


def apd(vectors: list[np.ndarray], rng: np.random.Generator) -> float:
    allv = np.concatenate([v for v in vectors if len(v)])
    pick = allv[rng.choice(len(allv), min(APD_FRAMES, len(allv)), replace=False)]
    return metrics.mean_pairwise_distance(pick)


def floor_contacts(joints: np.ndarray, rest_foot_z: float) -> np.ndarray:
    """(T, 2) feet on the floor by height alone (the same test on synthesis and ground truth)."""
    return joints[:, [10, 11], 2] < rest_foot_z + FOOT_HEIGHT_MARGIN


def motion_figures(joints: np.ndarray, body: Body, chair: Any, pose: np.ndarray, goal: np.ndarray,
                   contacts: np.ndarray, hand_phase: np.ndarray) -> dict[str, Any]:
    sdf, sdf_no_seat = chair_sdfs(chair, pose)
    pen = metrics.penetration_depth(joints, body.height, sdf, sdf_no_seat, contacts, hand_phase > 0)
    rest_foot = body.rest_joints[10, 2]
    skate = metrics.foot_skating(joints, floor_contacts(joints, rest_foot), F.FPS)
    near = (np.linalg.norm(joints[:, 0, :2] - goal[:2], axis=-1) < SIT_XY) & (np.abs(joints[:, 0, 2] - goal[2]) < SIT_Z)
    run = best = 0
    for v in near:
        run = run + 1 if v else 0
        best = max(best, run)
    return {"contact": metrics.contact_distances(joints, contacts) * 100, "penetration": pen * 100,
            "skate": skate * 100, "sit": best >= SIT_HOLD}


def scenes(seqs: list[dict[str, Any]], n: int, seed: int) -> list[dict[str, Any]]:
    """n test scenes from the held-out sequences: their chair, body and contacts (in the chair's
    frame, the chair at the origin) and a random start."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        seq = seqs[k % len(seqs)]
        pose = seq["chair_pose"].astype(np.float64)
        contacts = np.where(seq["contact_mask"][:, None], seq["contact_points"], np.nan).astype(np.float64)
        contacts = np.where(np.isnan(contacts), np.nan, world_to_chair(np.nan_to_num(contacts), pose))
        goal = world_to_chair(seq["sit_target"][None].astype(np.float64), pose)[0]
        ang = rng.uniform(-np.pi, np.pi)
        dist = rng.uniform(2.0, 3.5)
        start = np.array([np.sin(ang), -np.cos(ang)]) * dist
        yaw = float(yaw_of_direction(-start)) + rng.uniform(-1.0, 1.0)
        out.append({"chair": chair_by_id(str(seq["chair_id"])), "body": Body(seq["rest_offsets"].astype(np.float64),
                    float(seq["subject_height"])), "contacts": contacts, "goal": goal, "start": start, "yaw": yaw})
    return out


def run_model(models: Models, test: list[dict[str, Any]], fields: dict[str, MeshField], lock: bool,
              label: str) -> dict[str, Any]:
    rows, locked, jv = [], [], {"approach": [], "sit": []}
    frames = int(SECONDS * F.FPS)
    t0 = time.time()
    for k, sc in enumerate(test):
        chair, body = sc["chair"], sc["body"]
        scene = make_scene(fields[chair.chair_id], np.zeros(4), sc["goal"], sc["contacts"], chair.bounds())
        out = rollout(models, body, scene, sc["start"], sc["yaw"], frames)
        j = out["joints"]
        rows.append(motion_figures(j, body, chair, np.zeros(4), sc["goal"], sc["contacts"], out["hand_phase"]))
        rows[-1]["quality"] = motion_report.scene_quality(j, body, chair, out["events"])
        sit0 = int(out["events"][0])
        v = j_vectors(j, np.concatenate([out["glob_rot"], out["glob_rot"][:, [20, 21]]], 1), out["root"], out["yaw"])
        jv["approach"].append(v[:sit0])
        jv["sit"].append(v[sit0:])
        if lock:
            # The lock as Bake runs it (palms, feet near the floor, the seat lift, the feet out of the
            # chair), on the networks' own seated pose: the figures say what an artist gets.
            w = contact_weights(j, out["hand_phase"], sc["contacts"], sit_phase(out))
            lj = finish_motion(out, body, scene, frames, contact_lock=True, style="network").joints
            locked.append(metrics.contact_distances(lj, sc["contacts"]) * 100)
            rows[-1]["lock_lean"] = lock_added_lean(j, lj, w)
            rows[-1]["quality_locked"] = motion_report.scene_quality(lj, body, chair, out["events"])
        if (k + 1) % 10 == 0:
            print(f"  {label}: {k + 1}/{len(test)} sequences, {(k + 1) * frames / (time.time() - t0):.0f} frames/s",
                  flush=True)
    return {"rows": rows, "locked": np.array(locked), "jv": jv}


def lock_added_lean(raw: np.ndarray, locked: np.ndarray, weights: np.ndarray) -> float:
    """The most trunk lean (deg) the contact lock adds to the raw motion on the frames it acts on
    (either hand's lock weight > 0): 0 where the raw palms are already on their contacts."""
    acting = np.asarray(weights).reshape(len(raw), -1).max(1) > 0
    if not acting.any():
        return 0.0
    added = metrics.trunk_lean_deg(locked) - metrics.trunk_lean_deg(raw)
    return float(max(0.0, added[acting].max()))


CONTROL_SHIFT = 0.10  # m


def palm_track(models: Models, sc: dict[str, Any], field: MeshField, contacts: np.ndarray) -> np.ndarray:
    """(T, 2, 3) raw palms of one test scene rolled out with the given contacts (chair frame)."""
    scene = make_scene(field, np.zeros(4), sc["goal"], contacts, sc["chair"].bounds())
    out = rollout(models, sc["body"], scene, sc["start"], sc["yaw"], int(SECONDS * F.FPS))
    return out["joints"][:, [22, 23]]


def closest_approach(palms: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The palm (3,) at the frame where it is closest to `target` (3,)."""
    return palms[np.argmin(np.linalg.norm(palms - target, axis=-1))]


HOLD_RADIUS = 0.05    # m: the unshifted palm this close to its contact holds it
HOLD_MIN_FRAMES = 5


def hold_frames(palms: np.ndarray, contact: np.ndarray) -> np.ndarray | None:
    """Frames (indices) where the unshifted run's palm (T, 3) holds its contact (within
    HOLD_RADIUS); None if it never does for HOLD_MIN_FRAMES. Chosen on the unshifted run only and
    used for both runs, so a hand that ignores its contact scores exactly 0."""
    held = np.flatnonzero(np.linalg.norm(palms - contact, axis=-1) < HOLD_RADIUS)
    return held if len(held) >= HOLD_MIN_FRAMES else None


def surface_normal(field: MeshField, p: np.ndarray, eps: float = 0.01) -> np.ndarray:
    """Unit outward normal (3,) of the chair's surface near p: the field's central-difference gradient."""
    offs = np.eye(3) * eps
    g = (field.signed_distance(p + offs) - field.signed_distance(p - offs)) / (2 * eps)
    return g / max(float(np.linalg.norm(g)), 1e-9)


def surface_shifts(field: MeshField, contact: np.ndarray, shift: float) -> list[np.ndarray]:
    """Contacts moved `shift` along the surface from `contact` (both ways along its two tangents:
    the horizontal one and the one across it), each projected back onto the surface; moves that
    end less than half a shift away (off the end of a part) are dropped."""
    n = surface_normal(field, contact)
    t1 = np.cross(n, [0.0, 0.0, 1.0])
    if np.linalg.norm(t1) < 0.3:                  # a top face (seat, armrest): along x and y
        t1 = np.cross([0.0, 1.0, 0.0], n)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    out = []
    for t in (t1, -t1, t2, -t2):
        moved = project_to_surface((contact + shift * t)[None], field.signed_distance, eps=0.01)[0]
        if np.linalg.norm(moved - contact) >= 0.5 * shift:
            out.append(moved)
    return out


def control_response_surface(models: Models, test: list[dict[str, Any]], fields: dict[str, MeshField],
                             scenes_used: int = 12, shift: float = CONTROL_SHIFT) -> dict[str, Any]:
    """`control_response` for contacts moved along the chair's surface (`surface_shifts`), where
    the capture has contacts, instead of along x, y, z (which moves a contact off an armrest, into a
    seat or into the air above it). Each hand's contact moves on its own, the other hand's stays:
    the slope of the closest approach's change along the actual move (0 ignores, 1 follows)."""
    values: list[float] = []
    with_contacts = [sc for sc in test if not np.isnan(sc["contacts"][:, 0]).all()][:scenes_used]
    for sc in with_contacts:
        field = fields[sc["chair"].chair_id]
        base = palm_track(models, sc, field, sc["contacts"])
        for h in np.flatnonzero(~np.isnan(sc["contacts"][:, 0])):
            for target in surface_shifts(field, sc["contacts"][h], shift):
                moved = sc["contacts"].copy()
                moved[h] = target
                shifted = palm_track(models, sc, field, moved)
                delta = target - sc["contacts"][h]
                gain = closest_approach(shifted[:, h], target) - closest_approach(base[:, h], target)
                values.append(float(gain @ delta / (delta @ delta)))
    return {"control_response_surface": float(np.mean(values)) if values else float("nan"),
            "control_response_surface_moves": len(values)}


def control_response(models: Models, test: list[dict[str, Any]], fields: dict[str, MeshField],
                     scenes_used: int = 12, shift: float = CONTROL_SHIFT) -> dict[str, Any]:
    """The palm's response to a shift of its contact (see the module docstring): mean, per axis,
    and the same from the hold positions (`control_response_hold`)."""
    per_axis: dict[str, list[float]] = {"x": [], "y": [], "z": []}
    # z split by direction: a raised contact is in the air, a lowered one often under the surface.
    vertical: dict[str, list[float]] = {"z_up": [], "z_down": [], "hold_z_up": [], "hold_z_down": []}
    hold: list[float] = []
    with_contacts = [sc for sc in test if not np.isnan(sc["contacts"][:, 0]).all()][:scenes_used]
    for sc in with_contacts:
        field = fields[sc["chair"].chair_id]
        hands = np.flatnonzero(~np.isnan(sc["contacts"][:, 0]))
        base = palm_track(models, sc, field, sc["contacts"])
        for axis, name in enumerate("xyz"):
            for sign in (1.0, -1.0):
                delta = np.zeros(3)
                delta[axis] = sign * shift
                moved = sc["contacts"].copy()
                moved[hands] += delta
                shifted = palm_track(models, sc, field, moved)
                for h in hands:
                    gain = closest_approach(shifted[:, h], moved[h]) - closest_approach(base[:, h], moved[h])
                    per_axis[name].append(float(gain @ delta / shift ** 2))
                    if name == "z":
                        vertical["z_up" if sign > 0 else "z_down"].append(per_axis[name][-1])
                    held = hold_frames(base[:, h], sc["contacts"][h])
                    if held is not None:
                        gain = (shifted[held, h] - base[held, h]).mean(0)
                        hold.append(float(gain @ delta / shift ** 2))
                        if name == "z":
                            vertical["hold_z_up" if sign > 0 else "hold_z_down"].append(hold[-1])
    allv = [v for vs in per_axis.values() for v in vs]
    return {"control_response": float(np.mean(allv)) if allv else float("nan"),
            **{f"control_response_{k}": float(np.mean(v)) if v else float("nan")
               for k, v in (per_axis | vertical).items()},
            "control_response_hold": float(np.mean(hold)) if hold else float("nan"),
            "control_response_hands": len(allv) // 6}


def contactnet_figures(models: Models, seqs: list[dict[str, Any]], chairs: int, seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    spreads = []
    families = ("straight", "armchair", "sofa", "stool")
    for k in range(chairs):
        chair = build_chair(f"unseen_{k:03d}", _finish(sample_spec(families[k % 4], rng, heldout=True)))
        v, f, _ = chair.mesh()
        seat = np.array([0.0, float(chair.seat_extent()[:, 1].mean()), chair.seat_top])
        s = sample_contacts(models, MeshField(v, f), np.zeros(4), 10, seed=seed + k, seat=seat)
        both = s[~np.isnan(s).any(axis=(1, 2))].reshape(-1, 6)
        if len(both) > 1:
            spreads.append(metrics.mean_pairwise_distance(both) * 100)
    # Ground truth: the capture's contact pairs per held-out chair and seat (chair frame).
    gt: dict[tuple[str, float], list[np.ndarray]] = {}
    seats: dict[tuple[str, float], np.ndarray] = {}
    for seq in seqs:
        if seq["contact_mask"].all():
            pose = seq["chair_pose"].astype(np.float64)
            pts = world_to_chair(seq["contact_points"].astype(np.float64), pose)
            seat = world_to_chair(seq["sit_target"].astype(np.float64)[None], pose)[0]
            key = (str(seq["chair_id"]), round(float(seat[0]), 1))
            gt.setdefault(key, []).append(pts.reshape(-1))
            seats.setdefault(key, seat)
    gt_spreads, mins, gt_mins, dense_mins, gt_dense_mins = [], [], [], [], []
    for (cid, seat_x), pairs in gt.items():
        p = np.array(pairs)
        if len(p) > 1:
            gt_spreads.append(metrics.mean_pairwise_distance(p) * 100)
            gt_mins += leave_one_out_min_dist(p)
        chair = chair_by_id(cid)
        v, f, _ = chair.mesh()
        dense = dense_gt_pairs(chair, seat_x, DENSE_GT_PAIRS, seed)
        s = sample_contacts(models, MeshField(v, f), np.zeros(4), 10, seed=seed, seat=seats[(cid, seat_x)])
        for sample in s[~np.isnan(s).any(axis=(1, 2))].reshape(-1, 6):
            mins.append(np.linalg.norm(p - sample, axis=-1).min() / np.sqrt(2) * 100)  # per-hand RMS
            if len(dense):
                dense_mins.append(np.linalg.norm(dense - sample, axis=-1).min() / np.sqrt(2) * 100)
        if len(dense):
            gt_dense_mins += [float(np.linalg.norm(dense - q, axis=-1).min() / np.sqrt(2) * 100) for q in p]
    nan = float("nan")
    return {"contactnet_apd_cm": float(np.mean(spreads)), "gt_contact_apd_cm": float(np.mean(gt_spreads)),
            "contactnet_min_dist_cm": float(np.mean(mins)),
            "gt_contact_min_dist_cm": float(np.mean(gt_mins)) if gt_mins else nan,
            "contactnet_min_dist_dense_cm": float(np.mean(dense_mins)) if dense_mins else nan,
            "gt_contact_min_dist_dense_cm": float(np.mean(gt_dense_mins)) if gt_dense_mins else nan,
            "dense_gt_pairs_per_seat": DENSE_GT_PAIRS}


DENSE_GT_PAIRS = 64     # two-handed contact pairs drawn per held-out seat for the dense ground truth


def dense_gt_pairs(chair: Any, seat_x: float, n: int, seed: int, max_draws: int = 40) -> np.ndarray:
    """(m <= n, 6) two-handed contact pairs on one held-out seat (chair frame), drawn by the capture's
    own procedure (`data/synth/contacts.contacts_on`: random subjects, contact types by their habits,
    points where the seated shoulder reaches). With about 4 captured pairs per seat, the distance
    from a sample to the closest captured pair cannot fall below ~5 cm even for samples of the
    ground truth's own distribution; against n pairs of that distribution it measures how far a
    sample lies from where the capture puts hands (the paper's real capture has many takes per chair)."""
    from model_export.data.synth.contacts import contacts_on
    from model_export.data.synth.subjects import SUBJECTS

    spots = chair.sit_spots_x()
    spot = float(spots[np.argmin(np.abs(spots - seat_x))])
    key = [seed, 11, zlib.crc32(chair.chair_id.encode()), int(round(1000 * spot)) % 9973]
    rng = np.random.default_rng(np.random.SeedSequence(key))
    pairs = []
    for _ in range(n * max_draws):
        got = contacts_on(chair, spot, SUBJECTS[int(rng.integers(len(SUBJECTS)))], rng)
        if got.mask.all():
            pairs.append(got.contacts.reshape(-1))
            if len(pairs) == n:
                break
    return np.array(pairs).reshape(-1, 6)


def leave_one_out_min_dist(pairs: np.ndarray) -> list[float]:
    """Per ground-truth contact pair (N, 6) of one seat, the per-hand RMS distance (cm) to the
    closest *other* pair: what `contactnet_min_dist_cm` would be for samples drawn from the
    ground truth's own distribution, with this few pairs per seat."""
    out = []
    for i in range(len(pairs)):
        others = np.delete(pairs, i, axis=0)
        out.append(float(np.linalg.norm(others - pairs[i], axis=-1).min() / np.sqrt(2) * 100))
    return out


def gt_figures(seqs: list[dict[str, Any]], rng: np.random.Generator) -> dict[str, Any]:
    rows, jv = [], {"approach": [], "sit": []}
    for seq in seqs:
        a = gt_arrays(seq)
        body = Body(seq["rest_offsets"].astype(np.float64), float(seq["subject_height"]))
        contacts = np.where(seq["contact_mask"][:, None], seq["contact_points"], np.nan).astype(np.float64)
        ev = events(seq)
        end = ev.get("stand_start", len(a["joints"]))
        rows.append(motion_figures(a["joints"][:end], body, chair_by_id(str(seq["chair_id"])),
                                   seq["chair_pose"].astype(np.float64), seq["sit_target"].astype(np.float64),
                                   contacts, seq["hand_phase"][:end]))
        v = j_vectors(a["joints"], a["glob"], a["root"], a["yaw"])
        jv["approach"].append(v[:ev["sit_start"]])
        jv["sit"].append(v[ev["sit_start"]:end])
    return {"rows": rows, "apd_approach": apd(jv["approach"], rng), "apd_sit": apd(jv["sit"], rng)}


def _mean(rows: list[dict[str, Any]], key: str) -> float:
    return float(np.mean(np.concatenate([np.atleast_1d(r[key]) for r in rows])))


def contact_summary(dists: np.ndarray) -> dict[str, float]:
    d = dists[~np.isnan(dists)]
    ap = metrics.average_precision(d, THRESHOLDS)
    return {"distance": float(d.mean()), **{f"ap{k}": ap[k] for k in THRESHOLDS}}


def ap_curve_png(curves: dict[str, np.ndarray], out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ks = np.linspace(0, 20, 81)
    fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
    for name, d in curves.items():
        d = d[~np.isnan(d)]
        ax.plot(ks, [100 * np.mean(d < k) for k in ks], label=name)
    for k in THRESHOLDS:
        ax.axvline(k, color="0.85", lw=0.8, zorder=0)
    ax.set_xlabel("threshold (cm)")
    ax.set_ylabel("contacts reached (%)")
    ax.set_title("AP against the threshold, held-out chairs")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)


def evaluate(capture: Path, out: Path, n: int, model_path: Path, baseline_path: Path | None, seed: int = 0,
             contactnet_chairs: int = 200, response_scenes: int = 12) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    seqs = heldout_sequences(capture)
    test = scenes(seqs, n, seed)
    fields = {}
    for sc in test:
        cid = sc["chair"].chair_id
        if cid not in fields:
            v, f, _ = sc["chair"].mesh()
            fields[cid] = MeshField(v, f)
    rng = np.random.default_rng(seed)
    ours = run_model(load_models(model_path), test, fields, lock=True, label="ours")
    base = None
    if baseline_path is not None and baseline_path.exists():
        base = run_model(load_models(baseline_path), test, fields, lock=False, label="baseline")
    gt = gt_figures(seqs, rng)
    raw = contact_summary(np.concatenate([r["contact"] for r in ours["rows"]]))
    lockd = contact_summary(ours["locked"].reshape(-1))
    m: dict[str, Any] = {
        "sequences": n, "seconds_per_sequence": SECONDS,
        "contact_distance_cm": raw["distance"], **{f"ap{k}": raw[f"ap{k}"] for k in THRESHOLDS},
        "contact_distance_cm_locked": lockd["distance"], "ap5_locked": lockd["ap5"],
        "baseline_contact_distance_cm": None, "baseline_ap5": None,
        "apd_approach": apd(ours["jv"]["approach"], rng), "apd_sit": apd(ours["jv"]["sit"], rng),
        "gt_apd_approach": gt["apd_approach"], "gt_apd_sit": gt["apd_sit"],
        "sit_success": 100.0 * float(np.mean([r["sit"] for r in ours["rows"]])),
        "gt_sit_success": 100.0 * float(np.mean([r["sit"] for r in gt["rows"]])),
        "penetration_cm": _mean(ours["rows"], "penetration"), "gt_penetration_cm": _mean(gt["rows"], "penetration"),
        "foot_skate_cms": _mean(ours["rows"], "skate"), "gt_foot_skate_cms": _mean(gt["rows"], "skate"),
        "gt_sequences": len(seqs),
        "lock_added_lean_deg_max": max((r.get("lock_lean", 0.0) for r in ours["rows"]), default=0.0),
        "lock_added_lean_deg_mean": _mean(ours["rows"], "lock_lean"),
    }
    curves = {"ours (raw)": np.concatenate([r["contact"] for r in ours["rows"]]),
              "ours + contact lock": ours["locked"].reshape(-1)}
    if base is not None:
        b = contact_summary(np.concatenate([r["contact"] for r in base["rows"]]))
        m.update({"baseline_contact_distance_cm": b["distance"], "baseline_ap5": b["ap5"],
                  **{f"baseline_ap{k}": b[f"ap{k}"] for k in THRESHOLDS if k != 5},
                  "baseline_sit_success": 100.0 * float(np.mean([r["sit"] for r in base["rows"]])),
                  "baseline_apd_approach": apd(base["jv"]["approach"], rng),
                  "baseline_apd_sit": apd(base["jv"]["sit"], rng),
                  "baseline_penetration_cm": _mean(base["rows"], "penetration"),
                  "baseline_foot_skate_cms": _mean(base["rows"], "skate")})
        curves["baseline (NSM+Control)"] = np.concatenate([r["contact"] for r in base["rows"]])
    m.update(control_response(load_models(model_path), test, fields, response_scenes))
    m.update(control_response_surface(load_models(model_path), test, fields, response_scenes))
    if base is not None:
        m.update({f"baseline_{k}": v for k, v in
                  control_response(load_models(baseline_path), test, fields, response_scenes).items()})
        m.update({f"baseline_{k}": v for k, v in
                  control_response_surface(load_models(baseline_path), test, fields, response_scenes).items()})
    m.update(contactnet_figures(load_models(model_path), seqs, contactnet_chairs, seed))
    m["motion_quality"] = motion_report.evaluate_section(ours["rows"], [sc["chair"].chair_id for sc in test])
    m["seconds"] = round(time.time() - t0, 1)
    (out / "metrics.json").write_text(json.dumps(m, indent=1))
    ap_curve_png(curves, out / "ap_curve.png")
    (out / "report.md").write_text(report_md(m))
    return m


def _f(v: Any, unit: str = "") -> str:
    return "n/a" if v is None else f"{v:.2f}{unit}"


def report_md(m: dict[str, Any]) -> str:
    lower = (None if m["baseline_contact_distance_cm"] is None
             else 100 * (1 - m["contact_distance_cm"] / m["baseline_contact_distance_cm"]))
    lines = [
        "# COUCH evaluation on held-out chairs", "",
        f"{m['sequences']} test sequences of {m['seconds_per_sequence']:.0f} s (held-out chairs, random starts, "
        f"contacts from the held-out capture); ground truth: {m['gt_sequences']} held-out capture sequences. "
        "Written by `python -m model_export.evaluation.evaluate`.", "",
        "## Contacts (Table 2)", "",
        "| | distance (cm) | AP@3 | AP@5 | AP@7 | AP@9 |", "|---|---|---|---|---|---|",
        f"| ours, raw networks | {_f(m['contact_distance_cm'])} | {m['ap3']:.1f} | {m['ap5']:.1f} | {m['ap7']:.1f} "
        f"| {m['ap9']:.1f} |",
        f"| ours + contact lock | {_f(m['contact_distance_cm_locked'])} | | {m['ap5_locked']:.1f} | | |",
    ]
    if m["baseline_contact_distance_cm"] is not None:
        lines.append(f"| baseline (NSM+Control) | {_f(m['baseline_contact_distance_cm'])} | {m['baseline_ap3']:.1f} "
                     f"| {m['baseline_ap5']:.1f} | {m['baseline_ap7']:.1f} | {m['baseline_ap9']:.1f} |")
        lines += ["", f"Distance {abs(lower):.0f} % {'lower' if lower >= 0 else 'higher'} than the baseline's."]
    else:
        lines += ["", "No baseline model file: train it with "
                  "`python -m model_export.training.train posenet --control baseline`."]
    if "lock_added_lean_deg_max" in m:
        lines += ["", f"Trunk lean the contact lock adds to reach: at most {m['lock_added_lean_deg_max']:.1f} deg "
                  f"(mean over clips {m['lock_added_lean_deg_mean']:.1f} deg)."]
    lines += [
        "", "![AP against the threshold](ap_curve.png)", "",
        "## Control response", "",
        f"Shifting the given contacts by {100 * CONTROL_SHIFT:.0f} cm (x, y, z, both signs; "
        f"{m['control_response_hands']} hands) moves the raw palm's closest approach by "
        f"{m['control_response']:.2f} of the shift (x {m['control_response_x']:.2f}, y {m['control_response_y']:.2f}, "
        f"z {m['control_response_z']:.2f}: raised {m.get('control_response_z_up', float('nan')):.2f}, "
        f"lowered {m.get('control_response_z_down', float('nan')):.2f}; 0 = ignores the contact, 1 = follows it)"
        + (f"; baseline {m['baseline_control_response']:.2f}." if m.get("baseline_control_response") is not None
           else "."), "",
        f"Measured on the hold positions instead (the palm on the frames the unshifted palm holds its contact): "
        f"{m.get('control_response_hold', float('nan')):.2f} (z raised "
        f"{m.get('control_response_hold_z_up', float('nan')):.2f}, lowered "
        f"{m.get('control_response_hold_z_down', float('nan')):.2f})"
        + (f"; baseline {m['baseline_control_response_hold']:.2f}."
           if m.get("baseline_control_response_hold") is not None else "."), "",
        f"Contacts moved {100 * CONTROL_SHIFT:.0f} cm along the chair's surface instead (both tangents, both ways, "
        f"one hand at a time; {m.get('control_response_surface_moves', 0)} moves): "
        f"{m.get('control_response_surface', float('nan')):.2f}"
        + (f"; baseline {m['baseline_control_response_surface']:.2f}."
           if m.get("baseline_control_response_surface") is not None else "."), "",
        "## Diversity (Table 3) and quality", "",
        "| | ours | ground truth | ratio |", "|---|---|---|---|",
        f"| APD approach | {m['apd_approach']:.3f} | {m['gt_apd_approach']:.3f} | "
        f"{100 * m['apd_approach'] / m['gt_apd_approach']:.1f} % |",
        f"| APD sit | {m['apd_sit']:.3f} | {m['gt_apd_sit']:.3f} | {100 * m['apd_sit'] / m['gt_apd_sit']:.1f} % |",
        f"| sit success (%) | {m['sit_success']:.1f} | {m['gt_sit_success']:.1f} | |",
        f"| penetration (cm, mean per frame) | {m['penetration_cm']:.2f} | {m['gt_penetration_cm']:.2f} | |",
        f"| foot skating (cm/s) | {m['foot_skate_cms']:.2f} | {m['gt_foot_skate_cms']:.2f} | |",
        "", "## ContactNet", "",
        f"APD of 10 samples on 200 unseen chairs: {m['contactnet_apd_cm']:.1f} cm (ground-truth contacts on the "
        f"held-out chairs: {m['gt_contact_apd_cm']:.1f} cm); mean distance from a sample to the closest "
        f"ground-truth contact pair: {m['contactnet_min_dist_cm']:.1f} cm per hand (a ground-truth pair to the "
        f"closest other pair of its seat: {m.get('gt_contact_min_dist_cm', float('nan')):.1f} cm). Against "
        f"{m.get('dense_gt_pairs_per_seat', 0)} pairs per held-out seat drawn by the capture's contact procedure: "
        f"{m.get('contactnet_min_dist_dense_cm', float('nan')):.1f} cm (the captured pairs themselves: "
        f"{m.get('gt_contact_min_dist_dense_cm', float('nan')):.1f} cm).", "",
        "Definitions: see the docstring of `model_export/evaluation/evaluate.py`.", "",
    ]
    if "motion_quality" in m:
        lines.append(motion_report.evaluate_md(m["motion_quality"]))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.evaluation.evaluate", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--capture", default="data/capture")
    ap.add_argument("--sequences", type=int, default=120)
    ap.add_argument("--model", default=str(SHIPPED))
    ap.add_argument("--baseline", default=str(BASELINE), help="the baseline's model file ('' for none)")
    ap.add_argument("--contactnet-chairs", type=int, default=200)
    ap.add_argument("--response-scenes", type=int, default=12, help="scenes for the control response (7 runs each)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    m = evaluate(Path(args.capture), Path(args.out), args.sequences, Path(args.model),
                 Path(args.baseline) if args.baseline else None, args.seed, args.contactnet_chairs,
                 args.response_scenes)
    for k, v in m.items():
        print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
