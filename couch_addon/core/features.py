"""The one frame layout shared by training and the add-on: PoseNet, ControlNet and ContactNet
inputs and outputs (paper sections 4.2-4.4, sizes as in DESIGN.md).

Frames of reference, named in every function:
- *world*: Blender's, Z up.
- *root frame of frame i*: origin on the floor under the pelvis, rotated by the pelvis heading
  (yaw 0 = facing -Y, as `skeleton.facing_direction`). J, T, G, C and the sensors are expressed
  in the root frame of the frame they belong to.
- *chair frame*: the chair's canonical frame (ContactNet works there).

Windows: trajectory keys are 13 frames over [-1, 1] s (every 5 frames at 30 fps, pivot at index
6); control keys are 7 frames over [0, 1] s.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from .skeleton import facing_direction, heading_of, rot_z

FPS = 30
NUM_JOINTS = 22
TRAJ_OFFSETS = np.arange(-30, 31, 5)       # 13 keys over [-1, 1] s
CONTROL_OFFSETS = np.arange(0, 31, 5)      # 7 keys over [0, 1] s
FUTURE_OFFSETS = np.arange(5, 31, 5)       # the 6 future trajectory keys PoseNet predicts
PIVOT = 6
CONTROL_RADIUS = 1.6  # m from the seat goal: inside it ControlNet drives the hands (when a contact exists)

# Sizes of the blocks (DESIGN.md table).
J_SIZE = NUM_JOINTS * 12                 # root-relative position 3, 6D rotation 6, velocity 3
T_KEY = 7                                # position xy 2, direction xy 2, action soft labels 3
T_SIZE = len(TRAJ_OFFSETS) * T_KEY       # 91
G_KEY = 8                                # goal position 3, goal direction xy 2, goal action one-hot 3
G_SIZE = len(TRAJ_OFFSETS) * G_KEY       # 104
PHASE_SIZE = 3                           # Phi, sin 2 pi Phi, cos 2 pi Phi
CONTROL_SIZE = 2 * 3 * len(CONTROL_OFFSETS) + 2 * len(CONTROL_OFFSETS)  # 56
CUBOID_SIZE = 2048
CYLINDER_SIZE = 1408
HAND_LINE_SIZE = 2 * 3 * len(CONTROL_OFFSETS)   # 42: h~, points on the line hand -> contact
HAND_PHASE_WINDOW_SIZE = 2 * len(TRAJ_OFFSETS)  # 26: phi over the 13-key window
CONTACT_LABEL_SIZE = 5
ROOT_DELTA_SIZE = 3                      # dx, dy (in the previous root frame), dyaw
FUTURE_T_SIZE = len(FUTURE_OFFSETS) * T_KEY     # 42
GOAL_ROOT_SIZE = 4                       # root position xy and direction xy in the goal's frame


@dataclass(frozen=True)
class Layout:
    """Named contiguous blocks of a feature vector."""

    blocks: tuple[tuple[str, int], ...]

    @property
    def size(self) -> int:
        return sum(n for _, n in self.blocks)

    def slice(self, name: str) -> slice:
        start = 0
        for block, n in self.blocks:
            if block == name:
                return slice(start, start + n)
            start += n
        raise KeyError(f"no block {name!r} in layout {[b for b, _ in self.blocks]}")

    def describe(self) -> str:
        return ",".join(f"{b}:{n}" for b, n in self.blocks)


POSENET_INPUT = Layout((("J", J_SIZE), ("T", T_SIZE), ("G", G_SIZE), ("Phi", PHASE_SIZE),
                        ("C", CONTROL_SIZE), ("I", CUBOID_SIZE), ("E", CYLINDER_SIZE)))
POSENET_OUTPUT = Layout((("J", J_SIZE), ("root_delta", ROOT_DELTA_SIZE), ("T_future", FUTURE_T_SIZE),
                         ("Phi", PHASE_SIZE), ("contacts", CONTACT_LABEL_SIZE), ("goal_root", GOAL_ROOT_SIZE)))
CONTROLNET_INPUT = Layout((("h_line", HAND_LINE_SIZE), ("phi_window", HAND_PHASE_WINDOW_SIZE)))
CONTROLNET_OUTPUT = Layout((("h_future", 2 * 3 * len(CONTROL_OFFSETS)), ("phi_future", 2 * len(CONTROL_OFFSETS))))
CONTACTNET_CONDITION = Layout((("seat_occupancy", 512), ("chair_bounds_from_seat", 6)))
CONTACTNET_CONTACTS = Layout((("contacts", 6), ("present", 2)))
# Indices (into the PoseNet input) that drive the gating network: phase, current action,
# current goal action and the hands' current local phases (from C).
_C = POSENET_INPUT.slice("C")
_T = POSENET_INPUT.slice("T")
_G = POSENET_INPUT.slice("G")
GATING_INDICES = np.concatenate([
    np.arange(POSENET_INPUT.slice("Phi").start, POSENET_INPUT.slice("Phi").stop),
    _T.start + PIVOT * T_KEY + np.arange(4, 7),
    _G.start + PIVOT * G_KEY + np.arange(5, 8),
    _C.start + 42 + np.array([0, len(CONTROL_OFFSETS)]),
])


def layout_fingerprint() -> str:
    """Hash of every layout and window: an exported model only runs on the layout it was trained on."""
    text = "|".join([POSENET_INPUT.describe(), POSENET_OUTPUT.describe(), CONTROLNET_INPUT.describe(),
                     CONTROLNET_OUTPUT.describe(), CONTACTNET_CONDITION.describe(),
                     CONTACTNET_CONTACTS.describe(), ",".join(map(str, TRAJ_OFFSETS)),
                     ",".join(map(str, CONTROL_OFFSETS)), ",".join(map(str, GATING_INDICES)),
                     f"fps={FPS}", f"control_radius={CONTROL_RADIUS}", "phase_input=sit_segment"])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ---------------------------------------------------------------- frames of reference

def root_frames(pelvis_pos: np.ndarray, pelvis_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Root of each frame: the pelvis projected on the floor (T, 3) and the pelvis heading (T,)."""
    root = pelvis_pos.copy()
    root[..., 2] = 0.0
    return root, heading_of(pelvis_rot)


def to_root(points: np.ndarray, root: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World points (T, ..., 3) into each frame's root frame (root (T, 3), yaw (T,))."""
    rot = rot_z(yaw)
    extra = points.ndim - 2
    r = rot.reshape(rot.shape[:1] + (1,) * extra + (3, 3))
    o = root.reshape(root.shape[:1] + (1,) * extra + (3,))
    return np.einsum("...ji,...j->...i", r, points - o)


def dirs_to_root(directions: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World ground directions (T, ..., 2) rotated into each frame's root frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    extra = directions.ndim - 2
    c = c.reshape(c.shape + (1,) * extra)
    s = s.reshape(s.shape + (1,) * extra)
    x, y = directions[..., 0], directions[..., 1]
    return np.stack([c * x + s * y, -s * x + c * y], -1)


def window_indices(n: int, offsets: np.ndarray, frames: np.ndarray | None = None) -> np.ndarray:
    """(F, K) frame indices of a window around each frame, clamped to the sequence."""
    frames = np.arange(n) if frames is None else frames
    return np.clip(frames[:, None] + offsets[None, :], 0, n - 1)


# ---------------------------------------------------------------- blocks

def joint_block(joints: np.ndarray, glob_rot: np.ndarray, root: np.ndarray, yaw: np.ndarray,
                prev_joints: np.ndarray) -> np.ndarray:
    """J (T, 264): per joint, position and velocity in the root frame and its 6D global rotation
    expressed in the root frame. `prev_joints` are the joints one frame earlier (world)."""
    j = joints[:, :NUM_JOINTS]
    pos = to_root(j, root, yaw)
    vel = to_root(j - prev_joints[:, :NUM_JOINTS] + root[:, None], root, yaw) * FPS
    rot = np.einsum("tji,tnjk->tnik", rot_z(yaw), glob_rot[:, :NUM_JOINTS])
    six = np.concatenate([rot[..., :, 0], rot[..., :, 1]], -1)
    return np.concatenate([pos, six, vel], -1).reshape(len(j), -1)


def trajectory_block(root: np.ndarray, yaw: np.ndarray, action: np.ndarray, frames: np.ndarray,
                     offsets: np.ndarray = TRAJ_OFFSETS) -> np.ndarray:
    """T (F, K*7): root positions xy and facing directions of the window keys in the root frame of
    each pivot frame, with the keys' action soft labels."""
    idx = window_indices(len(root), offsets, frames)
    pos = to_root(root[idx], root[frames], yaw[frames])[..., :2]
    fwd = facing_direction(yaw[idx])
    d = dirs_to_root(fwd, yaw[frames])
    return np.concatenate([pos, d, action[idx]], -1).reshape(len(frames), -1)


def goal_block(root: np.ndarray, yaw: np.ndarray, goal_pos: np.ndarray, goal_dir: np.ndarray,
               goal_action: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """G (F, 13*8): per key, the goal position relative to that key's root (in the pivot's root
    frame), the goal's facing direction and the goal action, for each pivot frame."""
    idx = window_indices(len(root), TRAJ_OFFSETS, frames)
    rel = goal_pos[idx] - root[idx]
    rel_r = np.einsum("fji,fkj->fki", rot_z(yaw[frames]), rel)
    d = dirs_to_root(goal_dir[idx], yaw[frames])
    return np.concatenate([rel_r, d, goal_action[idx]], -1).reshape(len(frames), -1)


def phase_block(phase: np.ndarray) -> np.ndarray:
    """PoseNet's predicted Phi (T, 3): the phase and its angle on the unit circle (walk cycles wrap,
    sitting does not)."""
    a = 2 * np.pi * phase
    return np.stack([phase, np.sin(a), np.cos(a)], -1)


def phase_input_block(phase: np.ndarray, sit_segment: np.ndarray) -> np.ndarray:
    """PoseNet's input Phi (T, 3): the sit phase (0 -> 1 -> 0 from the sit start to the end of the
    stand-up, 0 elsewhere) and the phase's angle on the unit circle.

    The angle carries the walk cycle, and the first value only the sit's progress, because a raw
    walk phase jumps 1 -> 0 at every cycle: fed back, that one input step gave the 3 frames after a
    wrap twice the body's median acceleration (5.8 against 2.7 m/s², 10 fixed scenes, session 7) and
    heldout_005's pop. The sit phase starts and ends at 0, so this value is continuous throughout."""
    a = 2 * np.pi * phase
    return np.stack([np.where(sit_segment, phase, 0.0), np.sin(a), np.cos(a)], -1)


def control_block(hands: np.ndarray, contacts: np.ndarray, hand_phase: np.ndarray, active: np.ndarray,
                  root: np.ndarray, yaw: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """C (F, 56): palms relative to their contacts at the 7 control keys (in the pivot's root frame)
    and the hands' local phases at those keys; zero for a hand with no contact or where the control
    is inactive (`active` (T, 2) booleans per hand)."""
    idx = window_indices(len(root), CONTROL_OFFSETS, frames)
    rel = hands[idx] - contacts[None, None]                       # (F, 7, 2, 3)
    rot = rot_z(yaw[frames])
    rel_r = np.einsum("fji,fkhj->fkhi", rot, rel)
    on = active[frames][:, None, :, None]
    rel_r = np.where(on, np.nan_to_num(rel_r), 0.0)
    ph = np.where(active[frames][:, None, :], hand_phase[idx], 0.0)  # (F, 7, 2)
    return np.concatenate([rel_r.transpose(0, 2, 1, 3).reshape(len(frames), -1),
                           ph.transpose(0, 2, 1).reshape(len(frames), -1)], -1)


def baseline_control(rel_now: np.ndarray, active: np.ndarray) -> np.ndarray:
    """The baseline's C (F, 56), NSM+Control style: PoseNet sees the contacts directly instead of
    ControlNet's plan. `rel_now` (F, 2, 3) is each palm relative to its contact now, in the root
    frame; the 42 values are h~ (7 points on the straight line palm -> contact, as ControlNet's
    input) and the 14 the hand's on/off flag at every key. Same size and order as C, so the baseline
    is the same PoseNet trained on the same data with only this block changed."""
    u = np.linspace(1.0, 0.0, len(CONTROL_OFFSETS))[None, None, :, None]
    on = np.asarray(active, bool)[:, :, None, None]
    line = np.where(on, np.nan_to_num(rel_now)[:, :, None, :] * u, 0.0)            # (F, 2, 7, 3)
    flags = np.repeat(np.asarray(active, float)[:, :, None], len(CONTROL_OFFSETS), 2)
    return np.concatenate([line.reshape(len(line), -1), flags.reshape(len(line), -1)], -1)


def baseline_control_from_control(c_block: np.ndarray) -> np.ndarray:
    """The baseline's C from the COUCH C of the same frames (the dataset's), so the baseline trains
    on the same features: C's key 0 is the palm relative to its contact now; a hand is on where
    its C is not all zero."""
    c = np.asarray(c_block)
    rel = c[:, :42].reshape(len(c), 2, len(CONTROL_OFFSETS), 3)[:, :, 0]
    active = np.any(c[:, :42].reshape(len(c), 2, -1) != 0, -1) | np.any(c[:, 42:].reshape(len(c), 2, -1) != 0, -1)
    return baseline_control(rel, active)


def hand_line_block(hands: np.ndarray, contacts: np.ndarray, active: np.ndarray, yaw: np.ndarray,
                    frames: np.ndarray) -> np.ndarray:
    """h~ (F, 42): 7 points evenly on the straight line from each palm to its contact, relative to
    the contact, in the root frame; zero for inactive hands."""
    u = np.linspace(1.0, 0.0, len(CONTROL_OFFSETS))[None, :, None, None]
    rel = (hands[frames] - contacts[None])[:, None] * u             # (F, 7, 2, 3)
    rel_r = np.einsum("fji,fkhj->fkhi", rot_z(yaw[frames]), rel)
    rel_r = np.where(active[frames][:, None, :, None], np.nan_to_num(rel_r), 0.0)
    return rel_r.transpose(0, 2, 1, 3).reshape(len(frames), -1)


def hand_phase_window_block(hand_phase: np.ndarray, active: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """phi (F, 26): both hands' local phases over the 13-key window, zero for inactive hands."""
    idx = window_indices(len(hand_phase), TRAJ_OFFSETS, frames)
    ph = np.where(active[frames][:, None, :], hand_phase[idx], 0.0)
    return ph.transpose(0, 2, 1).reshape(len(frames), -1)


def root_delta_block(root: np.ndarray, yaw: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Root motion from frame f to f+1: dx, dy in the root frame of f, and dyaw (F, 3)."""
    nxt = np.minimum(frames + 1, len(root) - 1)
    d = to_root(root[nxt][:, None], root[frames], yaw[frames])[:, 0, :2]
    dyaw = (yaw[nxt] - yaw[frames] + np.pi) % (2 * np.pi) - np.pi
    return np.concatenate([d, dyaw[:, None]], -1)


def goal_root_block(root: np.ndarray, yaw: np.ndarray, goal_pos: np.ndarray, goal_yaw: np.ndarray,
                    frames: np.ndarray) -> np.ndarray:
    """The root's position xy and facing direction in the goal's frame (F, 4)."""
    rel = to_root(root[frames][:, None], goal_pos[frames] * np.array([1, 1, 0]), goal_yaw[frames])[:, 0, :2]
    fwd = facing_direction(yaw[frames])[:, None]
    d = dirs_to_root(fwd, goal_yaw[frames])[:, 0]
    return np.concatenate([rel, d], -1)


# ---------------------------------------------------------------- ContactNet's chair-centric frame

# ContactNet looks at the chosen seat, not the whole chair: a cuboid around the seated pelvis goal
# (chair frame, metres; x to the sitter's left, y backwards, z up from the floor) that holds every
# place a seated or sitting-down person's palms reach. On a 3-seat sofa each seat gets its own
# condition, so the contacts are proposed beside the sitter.
SEAT_BOX = np.array([[-0.8, -0.75, 0.0], [0.8, 0.55, 1.3]])


def contactnet_box(seat_xy: np.ndarray) -> np.ndarray:
    """(2, 3) ContactNet's cuboid around a seat (the sit target's x, y in the chair frame)."""
    return SEAT_BOX + np.array([seat_xy[0], seat_xy[1], 0.0])


def contactnet_condition(occupancy: np.ndarray, bounds: np.ndarray, box: np.ndarray) -> np.ndarray:
    """ContactNet's condition: the occupancy (512) of the seat's cuboid `box` and the chair's
    bounding box (min xyz, max xyz) relative to the cuboid's corner."""
    return np.concatenate([np.ravel(occupancy), np.ravel(np.asarray(bounds) - np.asarray(box)[0])])


def contacts_to_unit(contacts: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Chair-frame contacts (..., 3) to coordinates relative to the bounding box (0..1 inside).

    ContactNet predicts in these units, aligned with its occupancy cuboid, so that a taller or
    wider chair than any seen in training still maps the seat and armrests to familiar cells."""
    return (contacts - bounds[0]) / (bounds[1] - bounds[0])


def unit_to_contacts(unit: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Inverse of contacts_to_unit."""
    return bounds[0] + unit * (bounds[1] - bounds[0])
