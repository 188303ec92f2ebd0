"""Measure the seated styles' pose offsets from a capture (see `couch_addon/core/styles.py`).

    python -m model_export.training.styles --capture data/capture --out couch_addon/weights/seated_styles.npz
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from couch_addon.core import features as F
from couch_addon.core.skeleton import JOINT_NAMES, MIRROR_INDEX, forward_kinematics, quat_to_matrix, rot_z
from couch_addon.core.styles import STYLES_FILE
from model_export.data.capture_format import events, iter_sequences, write_npz


def mean_rotation(m: np.ndarray) -> np.ndarray:
    """The rotation closest to the mean of rotation matrices (n, J, 3, 3) -> (J, 3, 3)."""
    u, _, vt = np.linalg.svd(m.mean(0))
    fix = np.linalg.det(u @ vt) < 0
    u[fix, :, -1] *= -1
    return u @ vt


MIRROR = np.diag([-1.0, 1.0, 1.0])     # left <-> right is x -> -x (the character faces -Y)
# One-sided styles are stored for the left side (the left knee over the right, the left hand at
# the chin): takes done with the right are mirrored first, or left and right would cancel out.
SIDED = {"cross_legs": ("L_Knee", "R_Knee"), "chin_on_hand": ("L_Wrist", "R_Wrist")}


def mirrored(local: np.ndarray) -> np.ndarray:
    return MIRROR @ local[:, MIRROR_INDEX] @ MIRROR


def seated_locals(seq: dict, to_left: bool = True) -> np.ndarray:
    """Local rotations of the settled seated frames (the pelvis's in its heading frame), mirrored to
    the left side for one-sided styles."""
    ev = events(seq)
    a, b = ev["seated"] + 15, ev["interaction_end"]
    local = quat_to_matrix(seq["local_rot"][a:b].astype(np.float64))
    glob, joints = forward_kinematics(local, seq["root_pos"][a:b].astype(np.float64),
                                      seq["rest_offsets"].astype(np.float64))
    _, yaw = F.root_frames(joints[:, 0], glob[:, 0])
    local[:, 0] = np.swapaxes(rot_z(yaw), -1, -2) @ local[:, 0]
    sided = SIDED.get(str(seq["style"]))
    if to_left and sided and len(joints):
        left, right = (joints[:, JOINT_NAMES.index(n), 2].mean() for n in sided)
        if right > left:
            local = mirrored(local)
    return local


def style_offsets(capture: str | Path) -> dict[str, np.ndarray]:
    per_style: dict[str, list[np.ndarray]] = {}
    as_captured = []             # what the unconditioned network learned: the capture's own mean
    for _, seq in iter_sequences(capture):
        loc = seated_locals(seq)
        if len(loc):
            per_style.setdefault(str(seq["style"]), []).append(mean_rotation(loc))
            as_captured.append(mean_rotation(seated_locals(seq, to_left=False)))
    overall = mean_rotation(np.stack(as_captured))
    return {s: mean_rotation(np.stack(v)) @ np.swapaxes(overall, -1, -2) for s, v in sorted(per_style.items())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.training.styles", description=__doc__.splitlines()[0])
    ap.add_argument("--capture", default="data/capture")
    ap.add_argument("--out", default=str(STYLES_FILE))
    args = ap.parse_args(argv)
    offsets = style_offsets(args.capture)
    arrays = {"names": np.array(list(offsets))}
    arrays.update({f"offset/{k}": v.astype(np.float32) for k, v in offsets.items()})
    write_npz(Path(args.out), arrays)
    for k, v in offsets.items():
        ang = np.degrees(np.arccos(np.clip((np.trace(v, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))
        print(f"{k}: largest joint offsets (deg) " + ", ".join(f"{j}:{a:.0f}" for j, a in
                                                              sorted(enumerate(ang), key=lambda x: -x[1])[:4]))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
