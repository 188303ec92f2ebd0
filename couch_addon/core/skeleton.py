"""SMPL kinematic tree, anthropometric rest offsets, batched FK and rotation conversions.

Conventions (see DESIGN.md): world is Z up, metres, right-handed; at rest the character faces -Y
and its left is +X. Joint rotations are *local* (relative to the parent joint's frame); at rest
every local rotation is the identity, so the rest offsets are expressed in world axes, exactly as
SMPL does (its Y-up frame turned Z-up by (x, y, z) -> (x, -z, y)).

Quaternions are (w, x, y, z). The 6D representation is the first two columns of the rotation
matrix (Zhou et al. 2019), laid out as (col0, col1) = 6 numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "Pelvis", "L_Hip", "R_Hip", "Spine1", "L_Knee", "R_Knee", "Spine2", "L_Ankle", "R_Ankle",
    "Spine3", "L_Foot", "R_Foot", "Neck", "L_Collar", "R_Collar", "Head", "L_Shoulder",
    "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist", "L_Hand", "R_Hand",
)
PARENTS: np.ndarray = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21], dtype=np.int64
)
NUM_JOINTS = 24
NUM_NET_JOINTS = 22  # the networks use the first 22 joints, like the paper
JOINT_INDEX: dict[str, int] = {n: i for i, n in enumerate(JOINT_NAMES)}
# Left/right swap used for mirror augmentation and symmetric checks.
MIRROR_INDEX: np.ndarray = np.array(
    [JOINT_INDEX[n.replace("L_", "#").replace("R_", "L_").replace("#", "R_")] for n in JOINT_NAMES]
)

# Names used by the SMPL-X Blender add-on (lower case) for the same 22 body joints.
SMPLX_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)

# Mean SMPL rest offsets of a ~1.70 m neutral body, symmetrised, turned Z-up (metres).
# Each row is the joint's position relative to its parent at rest.
_BASE_OFFSETS = np.array([
    [0.0, 0.0, 0.0],          # Pelvis (placed by the root translation)
    [0.068, 0.006, -0.091],   # L_Hip
    [-0.068, 0.006, -0.091],  # R_Hip
    [0.0, 0.027, 0.109],      # Spine1
    [0.036, 0.007, -0.379],   # L_Knee
    [-0.036, 0.007, -0.379],  # R_Knee
    [0.0, -0.001, 0.135],     # Spine2
    [-0.015, 0.043, -0.398],  # L_Ankle
    [0.015, 0.043, -0.398],   # R_Ankle
    [0.0, -0.025, 0.053],     # Spine3
    [0.026, -0.121, -0.052],  # L_Foot
    [-0.026, -0.121, -0.052], # R_Foot
    [0.0, 0.043, 0.214],      # Neck
    [0.080, 0.036, 0.120],    # L_Collar
    [-0.080, 0.036, 0.120],   # R_Collar
    [0.0, -0.051, 0.065],     # Head
    [0.093, 0.009, 0.032],    # L_Shoulder
    [-0.093, 0.009, 0.032],   # R_Shoulder
    [0.257, 0.022, -0.013],   # L_Elbow
    [-0.257, 0.022, -0.013],  # R_Elbow
    [0.252, 0.003, 0.008],    # L_Wrist
    [-0.252, 0.003, 0.008],   # R_Wrist
    [0.084, 0.012, -0.007],   # L_Hand
    [-0.084, 0.012, -0.007],  # R_Hand
])
_BASE_HEIGHT = 1.70
# Height of the top of the head above the Head joint, and of the foot joint (ball of the foot)
# above the sole, as fractions of body height.
HEAD_TOP_FRACTION = 0.068
FOOT_JOINT_HEIGHT_FRACTION = 0.014

# Seated, the pelvis joint rides this far (fraction of body height) above the sitting surface:
# the hip joints are ~9 cm below the SMPL pelvis joint and the buttocks a few cm below the hips.
PELVIS_SEAT_CLEARANCE_FRACTION = 0.085

# Body volumes as capsules between joints: (joint a, joint b, radius as a fraction of height).
# Slightly slimmer than a real body so that resting contact does not count as penetration.
CAPSULES: tuple[tuple[str, str, float], ...] = (
    ("L_Hip", "R_Hip", 0.050), ("Pelvis", "Spine2", 0.055), ("Spine2", "Spine3", 0.058),
    ("Spine3", "Neck", 0.050), ("Neck", "Head", 0.035), ("L_Collar", "R_Collar", 0.035),
    ("L_Hip", "L_Knee", 0.040), ("R_Hip", "R_Knee", 0.040), ("L_Knee", "L_Ankle", 0.030),
    ("R_Knee", "R_Ankle", 0.030), ("L_Ankle", "L_Foot", 0.020), ("R_Ankle", "R_Foot", 0.020),
    ("L_Shoulder", "L_Elbow", 0.024), ("R_Shoulder", "R_Elbow", 0.024), ("L_Elbow", "L_Wrist", 0.019),
    ("R_Elbow", "R_Wrist", 0.019), ("L_Wrist", "L_Hand", 0.014), ("R_Wrist", "R_Hand", 0.014),
)
HEAD_RADIUS_FRACTION = 0.055  # a sphere around the Head joint, raised by this much too

_LEG = [JOINT_INDEX[n] for n in ("L_Knee", "R_Knee", "L_Ankle", "R_Ankle")]
_ARM = [JOINT_INDEX[n] for n in ("L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist", "L_Hand", "R_Hand")]
_WIDTH = [JOINT_INDEX[n] for n in ("L_Hip", "R_Hip", "L_Collar", "R_Collar", "L_Shoulder", "R_Shoulder")]


@dataclass(frozen=True)
class Body:
    """A body's rest skeleton: 24 rest offsets, with the derived numbers IK and synthesis need."""

    offsets: np.ndarray  # (24, 3)
    height: float

    @property
    def foot_joint_height(self) -> float:
        return FOOT_JOINT_HEIGHT_FRACTION * self.height

    @property
    def rest_joints(self) -> np.ndarray:
        """Rest joint positions with the feet on the floor (z = 0 under the soles)."""
        pos = rest_positions(self.offsets)
        return pos - np.array([0.0, 0.0, pos[:, 2].min() - self.foot_joint_height])

    @property
    def standing_pelvis_height(self) -> float:
        return float(self.rest_joints[0, 2])

    def bone_length(self, joint: str) -> float:
        return float(np.linalg.norm(self.offsets[JOINT_INDEX[joint]]))


def make_body(height: float = 1.70, build: float = 1.0, leg_ratio: float = 1.0,
              arm_ratio: float = 1.0) -> Body:
    """Rest offsets scaled to a body height, with build (width), leg and arm proportions.

    `build` scales the widths (hips, shoulders) and `leg_ratio` / `arm_ratio` the limb lengths;
    the trunk absorbs the leg change so the total height stays `height`.
    """
    off = _BASE_OFFSETS * (height / _BASE_HEIGHT)
    off[_WIDTH, 0] *= build
    off[_LEG] *= leg_ratio
    off[_ARM] *= arm_ratio
    body = Body(off, height)
    # Rescale the spine so the head top lands at `height` despite the leg change.
    head_top = body.rest_joints[JOINT_INDEX["Head"], 2] + HEAD_TOP_FRACTION * height
    spine = [JOINT_INDEX[n] for n in ("Spine1", "Spine2", "Spine3", "Neck", "Head")]
    trunk = sum(off[j, 2] for j in spine)
    off[spine, 2] *= (trunk + (height - head_top)) / trunk
    return Body(off, height)


def rest_positions(offsets: np.ndarray) -> np.ndarray:
    """Rest joint positions (pelvis at the origin) from rest offsets."""
    pos = np.zeros_like(offsets)
    for j in range(1, len(offsets)):
        pos[j] = pos[PARENTS[j]] + offsets[j]
    return pos


def forward_kinematics(local_rot: np.ndarray, root_pos: np.ndarray, offsets: np.ndarray,
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Batched FK.

    local_rot: (..., J, 3, 3) local rotation matrices (joint 0 is the global pelvis rotation);
    root_pos: (..., 3) pelvis position; offsets: (J, 3) or (..., J, 3) rest offsets.
    Returns global rotations (..., J, 3, 3) and global positions (..., J, 3).
    """
    n = local_rot.shape[-3]
    glob_r = np.empty_like(local_rot)
    glob_p = np.empty(local_rot.shape[:-1], dtype=local_rot.dtype)
    offsets = np.broadcast_to(offsets, glob_p.shape)
    glob_r[..., 0, :, :] = local_rot[..., 0, :, :]
    glob_p[..., 0, :] = root_pos
    for j in range(1, n):
        p = PARENTS[j]
        glob_r[..., j, :, :] = glob_r[..., p, :, :] @ local_rot[..., j, :, :]
        glob_p[..., j, :] = glob_p[..., p, :] + (glob_r[..., p, :, :] @ offsets[..., j, :, None])[..., 0]
    return glob_r, glob_p


def joint_positions(glob_rot: np.ndarray, root_pos: np.ndarray, offsets: np.ndarray,
                    out: np.ndarray | None = None) -> np.ndarray:
    """The positions part of FK from known global rotations: each joint is its parent's position plus
    the parent's global rotation applied to the joint's rest offset (the bones stay rigid). The
    rollout gets global rotations from PoseNet, so this skips FK's joint-by-joint rotation products.
    The bone vectors of all joints are one call and the positions one product with the tree's 0/1
    ancestor matrix (each joint sums the pelvis and its chain's bones from the pelvis down, adding
    exact zeros for the other joints: `forward_kinematics`' numbers, tested). glob_rot (B, J, 3, 3),
    root_pos (B, 3), offsets (B, J, 3) or (J, 3); `out`: a (B, J, 3) array to write into (e.g. a view
    of a recording)."""
    b, n = glob_rot.shape[:2]
    terms = np.empty((b, n, 3))                                # the pelvis, then the J - 1 bones
    terms[:, 0] = root_pos
    np.matmul(glob_rot[:, PARENTS[1:n]], offsets[..., 1:, :, None], out=terms[:, 1:, :, None])
    return np.matmul(_ANCESTORS[n], terms, out=out)


def _ancestors(n: int) -> np.ndarray:
    """(n, n): row j is 1 at joint j and at each of its ancestors (the pelvis included), else 0."""
    anc = np.zeros((n, n))
    for j in range(n):
        k = j
        anc[j, k] = 1.0
        while k != 0:
            k = int(PARENTS[k])
            anc[j, k] = 1.0
    return anc


def global_to_local(glob_rot: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Inverse of the rotation part of FK: local = parent_global^T @ global (all joints in one call);
    written into `out` when given."""
    local = np.empty_like(glob_rot) if out is None else out
    n = glob_rot.shape[-3]
    local[..., 0, :, :] = glob_rot[..., 0, :, :]
    np.matmul(np.swapaxes(glob_rot[..., PARENTS[1:n], :, :], -1, -2), glob_rot[..., 1:, :, :], out=local[..., 1:, :, :])
    return local


# ---------------------------------------------------------------- rotation conversions

def _normalize(v: np.ndarray, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=axis, keepdims=True), eps)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    q = _normalize(np.asarray(q, dtype=np.float64))
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1)
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z) with w >= 0."""
    m = np.asarray(m, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # Each candidate is robust where its own diagonal term dominates; pick the largest.
    cands = np.stack([
        np.stack([1 + m00 + m11 + m22, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                  m[..., 1, 0] - m[..., 0, 1]], -1),
        np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0],
                  m[..., 0, 2] + m[..., 2, 0]], -1),
        np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22,
                  m[..., 1, 2] + m[..., 2, 1]], -1),
        np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                  1 - m00 - m11 + m22], -1),
    ], axis=-2)
    diag = np.stack([m00 + m11 + m22, m00, m11, m22], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = _normalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle (axis * angle, radians) -> (..., 3, 3) via Rodrigues."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    k = aa / np.maximum(theta, 1e-12)
    kx, ky, kz = np.moveaxis(k, -1, 0)
    zero = np.zeros_like(kx)
    kmat = np.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], -1).reshape(aa.shape[:-1] + (3, 3))
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    return np.eye(3) + s * kmat + (1 - c) * (kmat @ kmat)


def matrix_to_axis_angle(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) axis-angle, angle in [0, pi]."""
    return quat_to_axis_angle(matrix_to_quat(m))


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    q = _normalize(np.asarray(q, dtype=np.float64))
    q = np.where(q[..., :1] < 0, -q, q)
    sin_half = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2 * np.arctan2(sin_half, q[..., :1])
    return q[..., 1:] / np.maximum(sin_half, 1e-12) * angle


def axis_angle_to_quat(aa: np.ndarray) -> np.ndarray:
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    axis = aa / np.maximum(theta, 1e-12)
    return np.concatenate([np.cos(theta / 2), axis * np.sin(theta / 2)], -1)


def matrix_to_6d(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two columns, column by column."""
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def _norm3(v: np.ndarray) -> np.ndarray:
    """|v| over the last axis, keepdims: np.linalg.norm's own arithmetic without its Python layers."""
    return np.sqrt(np.add.reduce(v * v, axis=-1, keepdims=True))


def sixd_to_matrix(d6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt; any 6 numbers give a valid rotation (a zero first
    column falls back to +X, a second column parallel to the first to the axis least aligned).
    The fallbacks (and the norms' floor) are only computed where needed and the cross product is
    one product with the Levi-Civita symbol (its two nonzero terms a sum of exact products, as
    np.cross's difference): the same numbers as the plain formulas, a fraction of the numpy calls
    (the rollout calls this every frame, where the calls' overhead is its cost)."""
    d6 = np.asarray(d6, dtype=np.float64)
    shape = d6.shape[:-1]
    out = np.empty(shape + (3, 3))
    a_raw, b_in = d6[..., 0:3], d6[..., 3:6]
    na = _norm3(a_raw)
    if np.minimum.reduce(na, axis=None) < 1e-9:                # na.min() without its Python layers
        a_raw = np.where(na < 1e-9, np.array([1.0, 0.0, 0.0]), a_raw)
        na = np.maximum(_norm3(a_raw), 1e-12)
    a = np.divide(a_raw, na)
    out[..., 0] = a
    b_raw = b_in - np.add.reduce(a * b_in, axis=-1, keepdims=True) * a
    nb = _norm3(b_raw)
    if np.minimum.reduce(nb, axis=None) < 1e-9:
        fallback = np.eye(3)[np.argmin(np.abs(a), axis=-1)]
        fallback = fallback - np.sum(a * fallback, -1, keepdims=True) * a
        b_raw = np.where(nb < 1e-9, fallback, b_raw)
        nb = np.maximum(_norm3(b_raw), 1e-12)
    b = np.divide(b_raw, nb)
    out[..., 1] = b
    np.matmul((a[..., :, None] * b[..., None, :]).reshape(shape + (9,)), _LEVI_CIVITA, out=out[..., 2])  # a x b
    return out


def _levi_civita() -> np.ndarray:
    """(9, 3): (a outer b).reshape(9) @ this = a x b."""
    eps = np.zeros((9, 3))
    for i, j, k in ((1, 2, 0), (2, 0, 1), (0, 1, 2)):
        eps[i * 3 + j, k], eps[j * 3 + i, k] = 1.0, -1.0
    return eps


_LEVI_CIVITA = _levi_civita()


def _sixd_to_matrix_reference(d6: np.ndarray) -> np.ndarray:
    """The plain formulas of `sixd_to_matrix` (tests compare the two)."""
    d6 = np.asarray(d6, dtype=np.float64)
    a_raw = d6[..., 0:3]
    a_raw = np.where(np.linalg.norm(a_raw, axis=-1, keepdims=True) < 1e-9, np.array([1.0, 0.0, 0.0]), a_raw)
    a = _normalize(a_raw)
    b_raw = d6[..., 3:6] - np.sum(a * d6[..., 3:6], -1, keepdims=True) * a
    fallback = np.eye(3)[np.argmin(np.abs(a), axis=-1)]
    fallback = fallback - np.sum(a * fallback, -1, keepdims=True) * a
    b_raw = np.where(np.linalg.norm(b_raw, axis=-1, keepdims=True) < 1e-9, fallback, b_raw)
    b = _normalize(b_raw)
    c = np.cross(a, b)
    return np.stack([a, b, c], axis=-1)


def rot_z(angle: np.ndarray | float) -> np.ndarray:
    """Rotation matrices about +Z (yaw), batched over `angle`."""
    a = np.asarray(angle, dtype=np.float64)
    if a.size == 1:                       # the rollout's per-frame case: 15x faster than the stack
        c, s = math.cos(float(a.reshape(-1)[0])), math.sin(float(a.reshape(-1)[0]))
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).reshape(a.shape + (3, 3))
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(a.shape + (3, 3))


def rot_x(angle: np.ndarray | float) -> np.ndarray:
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(a.shape + (3, 3))


def rot_y(angle: np.ndarray | float) -> np.ndarray:
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(a.shape + (3, 3))


def heading_of(rot: np.ndarray) -> np.ndarray:
    """Yaw angle of a body orientation: 0 when facing -Y, positive counter-clockwise about +Z."""
    fwd = -rot[..., :, 1]  # the rotated -Y axis
    return np.arctan2(fwd[..., 0], -fwd[..., 1])


def facing_direction(yaw: np.ndarray | float) -> np.ndarray:
    """Unit ground direction (x, y) the body faces for a yaw (0 -> (0, -1))."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.sin(yaw), -np.cos(yaw)], -1)


def yaw_of_direction(direction: np.ndarray) -> np.ndarray:
    """Yaw whose facing direction is the ground vector (..., 2); inverse of facing_direction."""
    d = np.asarray(direction, dtype=np.float64)
    return np.arctan2(d[..., 0], -d[..., 1])


def smoothstep(u: np.ndarray) -> np.ndarray:
    """0 below 0, 1 above 1, the cubic 3u^2 - 2u^3 between: an ease in and out."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def slerp_matrices(r0: np.ndarray, r1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation between rotation matrices; t broadcasts over leading dims."""
    q0, q1 = matrix_to_quat(r0), matrix_to_quat(r1)
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot).clip(-1, 1)
    t = np.asarray(t, dtype=np.float64)[..., None]
    theta = np.arccos(dot)
    sin_t = np.sin(theta)
    small = sin_t < 1e-6
    w0 = np.where(small, 1 - t, np.sin((1 - t) * theta) / np.where(small, 1, sin_t))
    w1 = np.where(small, t, np.sin(t * theta) / np.where(small, 1, sin_t))
    return quat_to_matrix(w0 * q0 + w1 * q1)


_ANCESTORS = {n: _ancestors(n) for n in (22, 24)}
