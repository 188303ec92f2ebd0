"""BVH writing and reading, so captures can be opened in Blender and real mocap can be checked.

Writing: the project's Z-up metre skeleton goes out Y up (Blender's BVH importer expects Y up and
turns it back to Z up with its default axes), in metres, one joint per SMPL joint. Reading: a
small, numpy-only parser with forward kinematics that honours each joint's own channel order, so
files from other tools (CMU, MotionBuilder, Blender) can be compared with our own motion.

Rotation convention (the usual BVH one, and Blender's): a joint whose channels list rotations
``A B C`` has the local rotation ``R = R_A(a) @ R_B(b) @ R_C(c)`` and maps child vectors into the
parent frame, ``v_parent = R @ v_child + translation``.
"""

from __future__ import annotations

import io
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from couch_addon.core.skeleton import matrix_to_quat, quat_to_matrix

# Z-up world (x, y, z) -> BVH Y-up (x, z, -y): a proper rotation (-90 degrees about X), so the
# character that faces -Y in the project faces +Z in the file, the usual BVH facing.
ZUP_TO_YUP: np.ndarray = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
YUP_TO_ZUP: np.ndarray = ZUP_TO_YUP.T

EULER_ORDERS: tuple[str, ...] = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
_AXIS = {"X": 0, "Y": 1, "Z": 2}
ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")


class BvhError(ValueError):
    """A BVH file that cannot be parsed, with the reason and where."""


# ---------------------------------------------------------------- Euler angles

def _check_order(order: str) -> str:
    order = order.upper()
    if len(order) != 3 or sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"Euler order must be a permutation of XYZ, got {order!r}")
    return order


def axis_rotation(axis: str, angle: np.ndarray | float) -> np.ndarray:
    """Rotation matrices about one coordinate axis ('X', 'Y' or 'Z'), batched over `angle` (rad)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    axis = axis.upper()
    if axis == "X":
        m = [o, z, z, z, c, -s, z, s, c]
    elif axis == "Y":
        m = [c, z, s, z, o, z, -s, z, c]
    elif axis == "Z":
        m = [c, -s, z, s, c, z, z, z, o]
    else:
        raise ValueError(f"axis must be X, Y or Z, got {axis!r}")
    return np.stack(m, -1).reshape(a.shape + (3, 3))


def euler_to_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """(..., 3) angles in radians, listed in `order` (e.g. 'ZXY') -> (..., 3, 3).

    ``angles[..., i]`` is the rotation about axis ``order[i]``; the result is
    ``R_order[0] @ R_order[1] @ R_order[2]``, which is how BVH channel lists compose.
    """
    order = _check_order(order)
    angles = np.asarray(angles, dtype=np.float64)
    m = axis_rotation(order[0], angles[..., 0])
    m = m @ axis_rotation(order[1], angles[..., 1])
    return m @ axis_rotation(order[2], angles[..., 2])


def matrix_to_euler(m: np.ndarray, order: str) -> np.ndarray:
    """Inverse of `euler_to_matrix`: (..., 3, 3) -> (..., 3) radians in `order`.

    The middle angle is in [-pi/2, pi/2]; at gimbal lock the last angle is set to 0 so the
    matrix is still reproduced exactly.
    """
    order = _check_order(order)
    m = np.asarray(m, dtype=np.float64)
    i, j, k = (_AXIS[c] for c in order)
    # Sign of the permutation (i, j, k) of (0, 1, 2): +1 for cyclic orders, -1 otherwise.
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    sin_b = np.clip(s * m[..., i, k], -1.0, 1.0)
    b = np.arcsin(sin_b)
    cos_b = np.sqrt(np.maximum(0.0, 1.0 - sin_b * sin_b))
    locked = cos_b < 1e-7
    a = np.where(locked, np.arctan2(s * m[..., k, j], m[..., j, j]),
                 np.arctan2(-s * m[..., j, k], m[..., k, k]))
    c = np.where(locked, 0.0, np.arctan2(-s * m[..., i, j], m[..., i, i]))
    return np.stack([a, b, c], -1)


# ---------------------------------------------------------------- writing

def _dfs_order(parents: np.ndarray) -> list[int]:
    children: dict[int, list[int]] = {}
    roots = []
    for j, p in enumerate(parents):
        if p < 0:
            roots.append(j)
        else:
            children.setdefault(int(p), []).append(j)
    if len(roots) != 1:
        raise ValueError(f"the skeleton must have exactly one root, found {len(roots)}")
    order: list[int] = []
    stack = [roots[0]]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children.get(j, [])))
    if len(order) != len(parents):
        raise ValueError("parents do not form a tree (a joint is unreachable from the root)")
    return order


def _fmt(v: np.ndarray) -> str:
    return " ".join(f"{x:.6f}" for x in v)


def write_bvh(path: str | Path, local_rot_quat: np.ndarray, root_pos: np.ndarray, offsets: np.ndarray,
              names: Sequence[str], parents: Sequence[int] | np.ndarray, fps: float = 30,
              end_sites: dict[int, np.ndarray] | None = None) -> None:
    """Write a Z-up metre motion as a Y-up metre BVH that Blender's importer opens as is.

    local_rot_quat: (T, J, 4) local rotations (w, x, y, z), joint 0's is global; root_pos: (T, 3);
    offsets: (J, 3) rest offsets in Z-up world axes (the root's is ignored, like in FK: the root
    translation channels carry its absolute position). Joints are written depth first, so the
    file's joint order can differ from `names`. Leaf joints get an End Site (`end_sites` maps a
    joint index to a Z-up offset; by default half the leaf's own bone, continuing it).
    """
    q = np.asarray(local_rot_quat, dtype=np.float64)
    root_pos = np.asarray(root_pos, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.float64)
    parents = np.asarray(parents, dtype=np.int64)
    n = len(names)
    if q.ndim != 3 or q.shape[1:] != (n, 4):
        raise ValueError(f"local_rot_quat must be (T, {n}, 4), got {q.shape}")
    if root_pos.shape != (q.shape[0], 3):
        raise ValueError(f"root_pos must be ({q.shape[0]}, 3), got {root_pos.shape}")
    if offsets.shape != (n, 3) or parents.shape != (n,):
        raise ValueError(f"offsets must be ({n}, 3) and parents ({n},), got {offsets.shape}, {parents.shape}")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    for name in names:
        if not name or re.search(r"[\s{}]", name):
            raise ValueError(f"joint name {name!r} cannot be written to BVH (empty, space or brace)")

    order = _dfs_order(parents)
    has_child = np.zeros(n, dtype=bool)
    has_child[parents[parents >= 0]] = True
    a = ZUP_TO_YUP
    off_y = offsets @ a.T
    # Local rotations conjugated by the axis change: R_yup = A R A^T (A is a rotation).
    rot_y = a @ quat_to_matrix(q) @ a.T
    euler_deg = np.rad2deg(matrix_to_euler(rot_y, "".join(c[0] for c in JOINT_CHANNELS)))
    # Remove 360 degree jumps between frames so interpolating players do not spin the joint.
    euler_deg = np.rad2deg(np.unwrap(np.deg2rad(euler_deg), axis=0))

    lines = ["HIERARCHY"]
    depth = 0
    stack: list[int] = []  # joints whose braces are open
    for j in order:
        while stack and stack[-1] != parents[j]:
            stack.pop()
            depth -= 1
            lines.append("\t" * depth + "}")
        ind = "\t" * depth
        if parents[j] < 0:
            lines += [f"{ind}ROOT {names[j]}", f"{ind}{{", f"{ind}\tOFFSET {_fmt(np.zeros(3))}",
                      f"{ind}\tCHANNELS 6 {' '.join(ROOT_CHANNELS)}"]
        else:
            lines += [f"{ind}JOINT {names[j]}", f"{ind}{{", f"{ind}\tOFFSET {_fmt(off_y[j])}",
                      f"{ind}\tCHANNELS 3 {' '.join(JOINT_CHANNELS)}"]
        depth += 1
        stack.append(j)
        if not has_child[j]:
            end = end_sites.get(j) if end_sites else None
            end_y = (np.asarray(end, dtype=np.float64) @ a.T) if end is not None else 0.5 * off_y[j]
            if np.linalg.norm(end_y) < 1e-6:
                end_y = np.array([0.0, 0.05, 0.0])
            ind2 = "\t" * depth
            lines += [f"{ind2}End Site", f"{ind2}{{", f"{ind2}\tOFFSET {_fmt(end_y)}", f"{ind2}}}"]
    while stack:
        stack.pop()
        depth -= 1
        lines.append("\t" * depth + "}")

    t = q.shape[0]
    cols = [root_pos @ a.T]
    for j in order:
        cols.append(euler_deg[:, j])
    motion = np.concatenate(cols, axis=1) if t else np.zeros((0, 3 + 3 * n))
    buf = io.StringIO()
    np.savetxt(buf, motion, fmt="%.6f", delimiter=" ")
    lines += ["MOTION", f"Frames: {t}", f"Frame Time: {1.0 / fps:.8f}"]
    text = "\n".join(lines) + "\n" + buf.getvalue()
    Path(path).write_text(text)


# ---------------------------------------------------------------- reading

@dataclass
class BvhTake:
    """A parsed BVH: hierarchy in file (depth-first) order plus the raw channel data.

    offsets and positions are in file units; angles in the file are degrees.
    """

    names: list[str]
    parents: np.ndarray  # (J,) int, -1 for the root
    offsets: np.ndarray  # (J, 3)
    channels: list[tuple[str, ...]]  # per joint, as listed in the file
    frame_time: float
    motion: np.ndarray  # (T, total channels) raw values
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)  # joint index -> End Site offset

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time if self.frame_time > 0 else 0.0

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"joint {name!r} not in BVH (joints: {', '.join(self.names)})") from None

    def _columns(self) -> list[int]:
        starts, c = [], 0
        for ch in self.channels:
            starts.append(c)
            c += len(ch)
        return starts

    def rotation_order(self, joint: int) -> str:
        """The joint's rotation channel order ('ZXY', ...); '' for a joint without rotations."""
        return "".join(c[0].upper() for c in self.channels[joint] if c.lower().endswith("rotation"))

    def euler_degrees(self, joint: int) -> np.ndarray:
        """(T, k) rotation channel values of one joint, in its own `rotation_order`."""
        start = self._columns()[joint]
        idx = [start + i for i, c in enumerate(self.channels[joint]) if c.lower().endswith("rotation")]
        return self.motion[:, idx]

    def local_matrices(self) -> np.ndarray:
        """(T, J, 3, 3) local rotations, each joint composed in its own channel order."""
        t, n = self.num_frames, len(self.names)
        out = np.broadcast_to(np.eye(3), (t, n, 3, 3)).copy()
        starts = self._columns()
        for j, chans in enumerate(self.channels):
            for i, c in enumerate(chans):
                name = c.lower()
                if name.endswith("rotation"):
                    out[:, j] = out[:, j] @ axis_rotation(name[0], np.deg2rad(self.motion[:, starts[j] + i]))
        return out

    def local_translations(self) -> np.ndarray:
        """(T, J, 3) translation of each joint from its parent, in file units.

        A joint without position channels uses its OFFSET; a position channel replaces the
        OFFSET's component (the root's channels give its absolute position, as Blender reads them).
        """
        t = self.num_frames
        out = np.broadcast_to(self.offsets, (t,) + self.offsets.shape).copy()
        starts = self._columns()
        for j, chans in enumerate(self.channels):
            for i, c in enumerate(chans):
                name = c.lower()
                if name.endswith("position"):
                    out[:, j, _AXIS[name[0].upper()]] = self.motion[:, starts[j] + i]
        return out

    def forward_kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """Global rotations (T, J, 3, 3) and positions (T, J, 3) in the file's axes and units."""
        local_r = self.local_matrices()
        local_t = self.local_translations()
        glob_r = np.empty_like(local_r)
        glob_p = np.empty_like(local_t)
        for j, p in enumerate(self.parents):
            if p < 0:
                glob_r[:, j] = local_r[:, j]
                glob_p[:, j] = local_t[:, j]
            else:
                glob_r[:, j] = glob_r[:, p] @ local_r[:, j]
                glob_p[:, j] = glob_p[:, p] + np.einsum("tij,tj->ti", glob_r[:, p], local_t[:, j])
        return glob_r, glob_p


_TOKEN = re.compile(r"[{}]|[^\s{}]+")


def _parse_hierarchy(tokens: list[str], where: str):
    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    channels: list[tuple[str, ...]] = []
    end_sites: dict[int, np.ndarray] = {}
    pos = 0

    def take() -> str:
        nonlocal pos
        if pos >= len(tokens):
            raise BvhError(f"{where}: hierarchy ends early")
        tok = tokens[pos]
        pos += 1
        return tok

    def expect(word: str) -> None:
        tok = take()
        if tok.upper() != word.upper():
            raise BvhError(f"{where}: expected {word!r}, found {tok!r} (token {pos})")

    def floats(k: int) -> np.ndarray:
        vals = [take() for _ in range(k)]
        try:
            return np.array([float(v) for v in vals])
        except ValueError:
            raise BvhError(f"{where}: bad number among {vals} (token {pos})") from None

    # Each stack entry: joint index, or -2 for an End Site block.
    stack: list[int] = []
    while pos < len(tokens):
        tok = take()
        up = tok.upper()
        if up in ("ROOT", "JOINT"):
            if up == "ROOT" and names:
                raise BvhError(f"{where}: more than one ROOT is not supported")
            name_parts = []
            while pos < len(tokens) and tokens[pos] != "{":
                name_parts.append(take())
            if not name_parts:
                raise BvhError(f"{where}: {tok} without a name")
            expect("{")
            parent = stack[-1] if stack else -1
            if up == "JOINT" and parent < 0:
                raise BvhError(f"{where}: JOINT {' '.join(name_parts)} outside a ROOT or inside an End Site")
            names.append(" ".join(name_parts))
            parents.append(parent)
            offsets.append(np.zeros(3))
            channels.append(())
            stack.append(len(names) - 1)
        elif up == "END":
            expect("Site")
            expect("{")
            if not stack or stack[-1] < 0:
                raise BvhError(f"{where}: End Site outside a joint")
            stack.append(-2 - stack[-1])  # remembers its joint: -2 - j
        elif up == "OFFSET":
            if not stack:
                raise BvhError(f"{where}: OFFSET outside a joint")
            off = floats(3)
            if stack[-1] >= 0:
                offsets[stack[-1]] = off
            else:
                end_sites[-2 - stack[-1]] = off
        elif up == "CHANNELS":
            if not stack or stack[-1] < 0:
                raise BvhError(f"{where}: CHANNELS outside a joint")
            try:
                k = int(take())
            except ValueError:
                raise BvhError(f"{where}: CHANNELS count is not an integer (token {pos})") from None
            chans = tuple(take() for _ in range(k))
            for c in chans:
                if c.lower() not in {a + b for a in "xyz" for b in ("position", "rotation")}:
                    raise BvhError(f"{where}: unknown channel {c!r} on joint {names[stack[-1]]}")
            channels[stack[-1]] = chans
        elif tok == "}":
            if not stack:
                raise BvhError(f"{where}: unbalanced '}}'")
            stack.pop()
        else:
            raise BvhError(f"{where}: unexpected token {tok!r} in HIERARCHY (token {pos})")
    if stack:
        raise BvhError(f"{where}: hierarchy has unclosed braces")
    if not names:
        raise BvhError(f"{where}: no ROOT in HIERARCHY")
    return names, np.array(parents, dtype=np.int64), np.array(offsets, dtype=np.float64), channels, end_sites


def parse_bvh(text: str, where: str = "<bvh>") -> BvhTake:
    """Parse BVH text (any whitespace, CRLF line ends, one ROOT)."""
    text = text.lstrip("\ufeff")
    m = re.search(r"^\s*HIERARCHY\b", text, flags=re.MULTILINE | re.IGNORECASE)
    if not m:
        raise BvhError(f"{where}: no HIERARCHY section")
    m2 = re.search(r"^\s*MOTION\b", text, flags=re.MULTILINE | re.IGNORECASE)
    if not m2 or m2.start() < m.end():
        raise BvhError(f"{where}: no MOTION section after HIERARCHY")
    names, parents, offsets, channels, end_sites = _parse_hierarchy(
        _TOKEN.findall(text[m.end():m2.start()]), where)
    motion_text = text[m2.end():]
    fm = re.search(r"Frames\s*:\s*(\d+)", motion_text, flags=re.IGNORECASE)
    tm = re.search(r"Frame\s+Time\s*:\s*([-+0-9.eE]+)", motion_text, flags=re.IGNORECASE)
    if not fm or not tm:
        raise BvhError(f"{where}: MOTION needs 'Frames:' and 'Frame Time:' lines")
    n_frames = int(fm.group(1))
    try:
        frame_time = float(tm.group(1))
    except ValueError:
        raise BvhError(f"{where}: bad Frame Time {tm.group(1)!r}") from None
    data_text = motion_text[max(fm.end(), tm.end()):]
    n_chan = sum(len(c) for c in channels)
    try:
        values = np.array(data_text.split(), dtype=np.float64)
    except ValueError:
        raise BvhError(f"{where}: non-numeric value in the MOTION data") from None
    if n_chan == 0:
        motion = np.zeros((n_frames, 0))
    else:
        if values.size < n_frames * n_chan:
            raise BvhError(f"{where}: {n_frames} frames of {n_chan} channels need {n_frames * n_chan} "
                           f"values, found {values.size}")
        if values.size % n_chan:
            raise BvhError(f"{where}: {values.size} values is not a whole number of {n_chan}-channel frames")
        motion = values[: n_frames * n_chan].reshape(n_frames, n_chan)
    return BvhTake(names, parents, offsets, channels, frame_time, motion, end_sites)


def read_bvh(path: str | Path) -> BvhTake:
    """Read a BVH file (see `parse_bvh`)."""
    path = Path(path)
    return parse_bvh(path.read_text(encoding="utf-8-sig", errors="replace"), where=str(path))


# ---------------------------------------------------------------- back to the project's frame

def take_to_zup(take: BvhTake, unit_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """FK of a Y-up BVH turned into the project's Z-up metres.

    `unit_scale` is metres per file unit (1.0 for our own files, 0.056444 for CMU). Returns
    global rotations (T, J, 3, 3) in Z-up axes (each joint's frame also turned, so identity
    means the file's rest orientation) and positions (T, J, 3) in metres, in file joint order.
    """
    glob_r, glob_p = take.forward_kinematics()
    a = YUP_TO_ZUP
    return a @ glob_r @ a.T, (glob_p @ a.T) * unit_scale


def take_local_quats_zup(take: BvhTake) -> np.ndarray:
    """(T, J, 4) local rotations (w, x, y, z) in Z-up axes, in file joint order."""
    a = YUP_TO_ZUP
    return matrix_to_quat(a @ take.local_matrices() @ a.T)


def reorder_joints(take: BvhTake, arr: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """Pick `names` out of an array over the take's joints (axis 1), e.g. back to SMPL order."""
    return arr[:, [take.index(n) for n in names]]
