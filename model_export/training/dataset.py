"""Training sets for the three networks, built from capture folders with `couch_addon.core.features`.

    python -m model_export.training.dataset CAPTURE_DIR --out data/features.npz [--stride 3]

- PoseNet: frame pairs (i -> i+1): X_i (the PoseNet input layout) and Y_{i+1} (its output layout),
  plus `posenet_aux` (palm offsets, contacts in the root frame, active hands) for rollout training.
- ControlNet: windows of consecutive frames where the control is active (a hand with a contact,
  the root within CONTROL_RADIUS of the seat goal): inputs (h~_i, phi_i), targets C+_{i+1}.
- ContactNet (`contactnet_samples`): one sample per sequence with a contact: the chair-centric
  occupancy and bounds, and the contacts relative to the chair's bounding box.

Sequences on held-out chairs (``heldout_*``) and every tenth training sequence (by start position)
go to validation, so validation means unseen chairs and unseen starts.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from couch_addon.core import features as F
from couch_addon.core import sensors
from couch_addon.core.mesh_field import MeshField
from couch_addon.core.procedural_chairs import Chair, chair_by_id, world_to_chair
from couch_addon.core.skeleton import JOINT_INDEX, facing_direction, forward_kinematics, quat_to_matrix
from model_export.data.capture_format import events, load_sequence, read_index

HANDS = (JOINT_INDEX["L_Hand"], JOINT_INDEX["R_Hand"])
CONTROL_WINDOW = 60     # frames per ControlNet training window
CONTROL_STRIDE = 20


@lru_cache(maxsize=64)
def chair_field(chair_id: str, folder: str | None = None) -> tuple[np.ndarray, MeshField]:
    """The chair's bounds (2, 3) in its canonical frame and its distance field: a catalogue chair
    by id, otherwise the mesh the capture folder holds in ``chairs/<id>.npz`` (imported takes)."""
    try:
        chair: Chair | None = chair_by_id(chair_id)
    except (KeyError, ValueError):
        chair = None
    if chair is not None:
        v, f, _ = chair.mesh()
        return chair.bounds(), MeshField(v, f)
    path = Path(folder or ".") / "chairs" / f"{chair_id}.npz"
    if not path.exists():
        raise FileNotFoundError(f"chair {chair_id!r} is neither in the catalogue nor at {path}")
    with np.load(path) as mesh:
        v, f = mesh["vertices"].astype(np.float64), mesh["faces"].astype(np.int64)
    return np.stack([v.min(0), v.max(0)]), MeshField(v, f)


def goal_arrays(seq: dict[str, Any], root: np.ndarray, yaw: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame goal: the seat until the person stands up, then where they walk to."""
    n = len(root)
    ev = events(seq)
    stand = ev.get("stand_start", n)
    chair_yaw = float(seq["chair_pose"][3])
    goal_pos = np.tile(seq["sit_target"].astype(np.float64), (n, 1))
    goal_yaw = np.full(n, chair_yaw)
    action = np.zeros((n, 3))
    action[:stand, 2] = 1.0
    if stand < n:
        goal_pos[stand:] = root[-1] + np.array([0.0, 0.0, seq["root_pos"][-1, 2]])
        goal_yaw[stand:] = yaw[-1]
        action[stand:, 1] = 1.0
    return {"pos": goal_pos, "yaw": goal_yaw, "dir": facing_direction(goal_yaw), "action": action,
            "sitting_goal": np.arange(n) < stand}


def sequence_features(seq: dict[str, Any], stride: int = 1, folder: str | None = None) -> dict[str, np.ndarray]:
    """All training arrays of one capture sequence."""
    local = quat_to_matrix(seq["local_rot"].astype(np.float64))
    glob_rot, joints = forward_kinematics(local, seq["root_pos"].astype(np.float64),
                                          seq["rest_offsets"].astype(np.float64))
    n = len(joints)
    root, yaw = F.root_frames(joints[:, 0], glob_rot[:, 0])
    goal = goal_arrays(seq, root, yaw)
    bounds, field = chair_field(str(seq["chair_id"]), folder)
    pose = seq["chair_pose"].astype(np.float64)
    hands = joints[:, HANDS]
    contacts = np.nan_to_num(seq["contact_points"].astype(np.float64))
    mask = seq["contact_mask"].astype(bool)
    near = np.linalg.norm((goal["pos"] - root)[:, :2], axis=-1) < F.CONTROL_RADIUS
    active = mask[None, :] & (near & goal["sitting_goal"])[:, None]
    hand_phase = seq["hand_phase"].astype(np.float64)
    action = seq["action"].astype(np.float64)
    prev = np.concatenate([joints[:1], joints[:-1]])
    ev = events(seq)
    # The rollout's sit segment (`rollout.phase_clock`): from the sit start to the end of the stand-up.
    sit_segment = (np.arange(n) >= ev["sit_start"]) & (np.arange(n) < ev.get("stood", n))

    frames = np.arange(1, n - 1, stride)
    nxt = frames + 1
    cuboid, cylinder = sensors.sense(field, bounds, pose, root[frames], yaw[frames])
    x = np.concatenate([
        F.joint_block(joints[frames], glob_rot[frames], root[frames], yaw[frames], prev[frames]),
        F.trajectory_block(root, yaw, action, frames),
        F.goal_block(root, yaw, goal["pos"], goal["dir"], goal["action"], frames),
        F.phase_input_block(seq["phase"][frames].astype(np.float64), sit_segment[frames]),
        F.control_block(hands, contacts, hand_phase, active, root, yaw, frames),
        cuboid, cylinder,
    ], -1)
    y = np.concatenate([
        F.joint_block(joints[nxt], glob_rot[nxt], root[nxt], yaw[nxt], joints[frames]),
        F.root_delta_block(root, yaw, frames),
        F.trajectory_block(root, yaw, action, nxt, F.FUTURE_OFFSETS),
        F.phase_block(seq["phase"][nxt].astype(np.float64)),
        seq["contact_labels"][nxt].astype(np.float64),
        F.goal_root_block(root, yaw, goal["pos"], goal["yaw"], nxt),
    ], -1)
    assert x.shape[1] == F.POSENET_INPUT.size and y.shape[1] == F.POSENET_OUTPUT.size

    # What training over rollouts needs to rebuild C from the network's own palms (`scheduled.py`):
    # the palm offsets from the wrists, each contact in the root frame of frame i, which hands are on.
    offsets = seq["rest_offsets"].astype(np.float64)[list(HANDS)].reshape(-1)
    contact_root = F.to_root(np.repeat(contacts[None], n, 0)[frames], root[frames], yaw[frames])
    on = active[frames]
    aux = np.concatenate([np.repeat(offsets[None], len(frames), 0),
                          (contact_root * on[..., None]).reshape(len(frames), -1), on], -1)
    out: dict[str, np.ndarray] = {"posenet_x": x.astype(np.float32), "posenet_y": y.astype(np.float32),
                                  "posenet_aux": aux.astype(np.float32)}
    # ControlNet windows over the active span (every frame: the LSTM needs consecutive frames).
    act_frames = np.flatnonzero(active.any(1)[1:-1]) + 1
    cx, cy, cm = [], [], []
    if len(act_frames) >= CONTROL_WINDOW // 2:
        a, b = act_frames[0], act_frames[-1]
        for s in range(a, max(a + 1, b - CONTROL_WINDOW + 2), CONTROL_STRIDE):
            fr = np.arange(s, min(s + CONTROL_WINDOW, n - 1))
            if len(fr) < CONTROL_WINDOW:
                fr = np.arange(max(1, n - 1 - CONTROL_WINDOW), n - 1)
            cx.append(np.concatenate([F.hand_line_block(hands, contacts, active, yaw, fr),
                                      F.hand_phase_window_block(hand_phase, active, fr)], -1))
            cy.append(F.control_block(hands, contacts, hand_phase, active, root, yaw, fr + 1))
            cm.append(active[fr + 1])
    if cx:
        out["controlnet_x"] = np.stack(cx).astype(np.float32)
        out["controlnet_y"] = np.stack(cy).astype(np.float32)
        out["controlnet_mask"] = np.stack(cm)
    return out


def contactnet_samples(folder: str | Path, mirror: bool = True) -> dict[str, np.ndarray]:
    """ContactNet's data from a capture folder: per sequence with a contact, the chair's condition
    and the contacts in box-relative units (`features.contacts_to_unit`), zero for absent hands,
    then the two presence flags. `mirror` adds each training sample mirrored left-right (the
    catalogue's chairs are symmetric, so the mirrored chair is the same chair)."""
    out: dict[str, list[np.ndarray]] = {}
    for entry in read_index(folder)["sequences"]:
        if entry["contact_type"] == "none":
            continue
        seq = load_sequence(Path(folder) / entry["file"])
        bounds, field = chair_field(str(seq["chair_id"]), str(folder))
        seat = world_to_chair(seq["sit_target"].astype(np.float64)[None], seq["chair_pose"])[0]
        c = world_to_chair(np.nan_to_num(seq["contact_points"].astype(np.float64)), seq["chair_pose"])
        split = split_of(entry)
        for cond, contacts in contactnet_rows(field, bounds, seat, c, seq["contact_mask"].astype(bool),
                                              mirror and split == "train"):
            out.setdefault(f"{split}_contactnet_condition", []).append(cond)
            out.setdefault(f"{split}_contactnet_contacts", []).append(contacts)
    return {k: np.stack(v).astype(np.float32) for k, v in out.items()}


def contactnet_rows(field: MeshField, bounds: np.ndarray, seat: np.ndarray, contacts: np.ndarray,
                    mask: np.ndarray, mirror: bool) -> list[tuple[np.ndarray, np.ndarray]]:
    """(condition, contacts row) for one seat and its contacts (chair frame), and its mirror image
    about the seat's centre line when `mirror` (for the catalogue's symmetric chairs)."""
    box = F.contactnet_box(seat[:2])
    occ = sensors.chair_occupancy(field, box)
    versions = [(occ, contacts, mask, bounds)]
    if mirror:
        flip = np.array([-1.0, 1.0, 1.0])
        flipped = (contacts[::-1] - [seat[0], 0, 0]) * flip + [seat[0], 0, 0]
        fb = np.sort((bounds - [seat[0], 0, 0]) * flip + [seat[0], 0, 0], axis=0)
        versions.append((occ.reshape(8, 8, 8)[::-1].ravel(), flipped, mask[::-1], fb))
    rows = []
    for o, cc, m, bb in versions:
        unit = F.contacts_to_unit(cc, box) * m[:, None]
        rows.append((F.contactnet_condition(o, bb, box), np.concatenate([unit.ravel(), m])))
    return rows


def new_chair_contactnet_samples(count: int, seed: int = 0, progress: bool = False) -> dict[str, np.ndarray]:
    """ContactNet training rows from `count` chairs the capture never used
    (`model_export.data.synth.contacts`), mirrored; samples where no hand reaches are skipped."""
    from model_export.data.synth.contacts import contact_sample

    conds, rows = [], []
    for k in tqdm(range(count), desc="contact samples", disable=not progress):
        s = contact_sample(k, seed)
        if not s.mask.any():
            continue
        v, f, _ = s.chair.mesh()
        for cond, row in contactnet_rows(MeshField(v, f, build_grid=False), s.chair.bounds(), s.seat,
                                         s.contacts, s.mask, mirror=True):
            conds.append(cond)
            rows.append(row)
    return {"train_contactnet_condition": np.stack(conds).astype(np.float32),
            "train_contactnet_contacts": np.stack(rows).astype(np.float32)}


def split_of(entry: dict[str, Any]) -> str:
    """Validation: held-out chairs, and every tenth training sequence."""
    if entry["chair_id"].startswith("heldout"):
        return "val"
    return "val" if int(entry["sequence_id"].split("_")[-1]) % 10 == 9 else "train"


def _one(args: tuple[str, str, int]) -> tuple[str, dict[str, np.ndarray]]:
    folder, name, stride = args
    seq = load_sequence(Path(folder) / name)
    return name, sequence_features(seq, stride, folder)


def build(folder: str | Path, stride: int = 3, workers: int | None = None, progress: bool = True,
          limit: int | None = None) -> dict[str, np.ndarray]:
    """Every network's arrays for a capture folder, with `train_`/`val_` prefixes."""
    entries = read_index(folder)["sequences"][:limit]
    split = {e["file"]: split_of(e) for e in entries}
    parts: dict[str, dict[str, list[np.ndarray]]] = {"train": {}, "val": {}}
    jobs = [(str(folder), e["file"], stride) for e in entries]
    with ProcessPoolExecutor(workers or 2) as pool:
        for name, arrays in tqdm(pool.map(_one, jobs, chunksize=4), total=len(jobs), desc="features",
                                 disable=not progress):
            for k, v in arrays.items():
                parts[split[name]].setdefault(k, []).append(v)
    out: dict[str, np.ndarray] = {}
    for s, d in parts.items():
        for k, v in d.items():
            out[f"{s}_{k}"] = np.concatenate(v)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.training.dataset", description=__doc__.splitlines()[0])
    ap.add_argument("capture")
    ap.add_argument("--out", required=True)
    ap.add_argument("--stride", type=int, default=3, help="use every n-th frame for PoseNet pairs")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--limit", type=int, default=None, help="only the first N sequences")
    args = ap.parse_args(argv)
    arrays = build(args.capture, args.stride, args.workers, limit=args.limit)
    np.savez(args.out, **arrays)
    for k, v in arrays.items():
        print(f"{k:32s} {v.shape}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

