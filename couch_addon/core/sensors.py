"""Scene sensors of PoseNet (paper section 4.3): the chair-centric cuboid I and the ego-centric cylinder E.

Both sensors sample the chair's occupancy at fixed cells from a `mesh_field.MeshField` built once
per chair in its canonical frame (grid look-ups for E every frame). I's occupancy does not depend
on the character, so it is computed once per chair, exactly, and cached with the field.

Frames (DESIGN.md, features.py):
- *chair frame*: the chair's canonical frame; a chair pose maps it to the world, either
  (x, y, z, yaw) as `procedural_chairs.chair_to_world` or a rigid (4, 4) matrix.
- *root frame*: origin `root_pos` (features.py puts it on the floor under the pelvis), rotated by
  `root_yaw` about +Z; yaw 0 = facing -Y, positive yaw turns counter-clockwise seen from above
  (as `skeleton.facing_direction`). Local +X is the character's left, local -Y its front.

Soft occupancy (both sensors): occ = clip(1 - d / step, 0, 1) where d is the distance from the cell
centre to the chair's surface, and occ = 1 inside the chair; `step` is the largest cell spacing
(NSM's CuboidMap uses the same 1 - d / max(step) rule).

Layout of I (CUBOID_SIZE = 2048): 8 x 8 x 8 voxels tiling the chair's bounding box in the chair
frame, ordered C-style over (ix, iy, iz) with ix along the chair's +X (sitter's left), iy along
+Y (towards the backrest), iz along +Z; voxel v = (ix * 8 + iy) * 8 + iz holds 4 numbers at
[4 v, 4 v + 4): the voxel centre relative to the root, in the root frame (dx, dy, dz), then the
occupancy. So `I.reshape(8, 8, 8, 4)[ix, iy, iz]` is one voxel. The step is the largest voxel edge.

Layout of E (CYLINDER_SIZE = 1408): a cylinder fixed in the root frame, standing on the root frame's
origin (so on the floor when the root is on the floor), radius CYLINDER_RADIUS = 1 m, height
CYLINDER_HEIGHT = 1.6 m (taller than any chair). 8 layers x 8 rings, ring r (0..7) at radius
r * R / 7 holding round(2 pi r) = (0, 6, 13, 19, 25, 31, 38, 44) cells, 176 per layer; ring 0 is the
axis itself and has no cells (as in NSM's CylinderMap, whose arc spacing between cells is then
about R / 7 on every ring). Layer l's cells sit at height (l + 0.5) * H / 8. Cell k of ring r is
at angle 2 pi k / n_r measured counter-clockwise (seen from above) from the character's facing
direction, so cell 0 of every ring is straight ahead. Index = l * 176 + RING_OFFSETS[r] + k. The
value is the occupancy with step CYLINDER_STEP = max(R / 7, H / 8) = 0.2 m.

numpy only: no bpy, torch or trimesh here, so the add-on and training share this file.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .mesh_field import GRID_PAD, MeshField
from .skeleton import rot_z

# ---------------------------------------------------------------- layout (the single place)

CUBOID_RES = 8
CUBOID_VOXELS = CUBOID_RES ** 3                     # 512
CUBOID_CHANNELS = 4                                 # dx, dy, dz (root frame), occupancy
CUBOID_SHAPE = (CUBOID_RES, CUBOID_RES, CUBOID_RES, CUBOID_CHANNELS)
CUBOID_SIZE = CUBOID_VOXELS * CUBOID_CHANNELS       # 2048

CYLINDER_RINGS = 8
CYLINDER_LAYERS = 8
RING_CELLS: tuple[int, ...] = tuple(round(2 * math.pi * r) for r in range(CYLINDER_RINGS))  # 0, 6, ..., 44
RING_OFFSETS: tuple[int, ...] = tuple(int(x) for x in np.cumsum((0,) + RING_CELLS[:-1]))
CELLS_PER_LAYER = sum(RING_CELLS)                   # 176
CYLINDER_SIZE = CYLINDER_LAYERS * CELLS_PER_LAYER   # 1408
CYLINDER_RADIUS = 1.0                               # m, radius of the outer ring
CYLINDER_HEIGHT = 1.6                               # m above the root frame's origin
CYLINDER_STEP = max(CYLINDER_RADIUS / (CYLINDER_RINGS - 1), CYLINDER_HEIGHT / CYLINDER_LAYERS)  # 0.2 m


assert CUBOID_SIZE == 2048 and CYLINDER_SIZE == 1408 and CELLS_PER_LAYER == 176
assert GRID_PAD >= CYLINDER_STEP


def cylinder_cells(radius: float = CYLINDER_RADIUS, height: float = CYLINDER_HEIGHT) -> np.ndarray:
    """(1408, 3) cell centres of E in the root frame, in E's layout order."""
    out = np.empty((CYLINDER_SIZE, 3))
    i = 0
    for layer in range(CYLINDER_LAYERS):
        z = (layer + 0.5) * height / CYLINDER_LAYERS
        for ring, n in enumerate(RING_CELLS):
            if n == 0:
                continue
            rho = ring * radius / (CYLINDER_RINGS - 1)
            theta = 2 * np.pi * np.arange(n) / n
            # Facing is -Y; turning it counter-clockwise by theta gives (sin, -cos).
            out[i:i + n] = np.stack([rho * np.sin(theta), -rho * np.cos(theta), np.full(n, z)], -1)
            i += n
    return out


def cylinder_cell_index() -> np.ndarray:
    """(1408, 3) integers (layer, ring, cell-in-ring) of every entry of E, in E's layout order."""
    rows = [(layer, ring, k) for layer in range(CYLINDER_LAYERS)
            for ring, n in enumerate(RING_CELLS) for k in range(n)]
    return np.array(rows, dtype=np.int64)


def cuboid_centres(bbox: np.ndarray) -> np.ndarray:
    """(512, 3) voxel centres of I tiling a (2, 3) min/max box, in I's layout order."""
    bbox = np.asarray(bbox, dtype=np.float64)
    t = (np.arange(CUBOID_RES) + 0.5) / CUBOID_RES
    axes = [bbox[0, a] + t * (bbox[1, a] - bbox[0, a]) for a in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    return grid.reshape(CUBOID_VOXELS, 3)


def cuboid_step(bbox: np.ndarray) -> float:
    """Occupancy step of I for a box: its largest voxel edge."""
    bbox = np.asarray(bbox, dtype=np.float64)
    return float(np.max(bbox[1] - bbox[0]) / CUBOID_RES)


_CYL_CELLS_T = np.ascontiguousarray(cylinder_cells().T)         # (3, 1408)
_CYL_BOUND = float(np.linalg.norm(_CYL_CELLS_T, axis=0).max())


# ---------------------------------------------------------------- poses and frames

def _pose_rt(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) mapping chair frame -> world for a pose (x, y, z, yaw) or a rigid (4, 4) matrix (no scale)."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape == (4, 4):
        return p[:3, :3], p[:3, 3]
    if p.shape == (4,):
        c, s = math.cos(p[3]), math.sin(p[3])
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), p[:3]
    raise ValueError(f"chair pose must be (x, y, z, yaw) or a (4, 4) matrix, got shape {p.shape}")


def _frames(root_pos: np.ndarray, root_yaw: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, bool]:
    """Roots as (T, 3) and yaws as (T,), and whether the caller passed a single frame."""
    pos = np.asarray(root_pos, dtype=np.float64)
    yaw = np.asarray(root_yaw, dtype=np.float64)
    single = pos.ndim == 1
    pos, yaw = pos.reshape(-1, 3), yaw.reshape(-1)
    if len(yaw) != len(pos):
        raise ValueError(f"{len(pos)} root positions but {len(yaw)} yaws")
    return pos, yaw, single


# ---------------------------------------------------------------- the sensors

def _cuboid(field: MeshField, bbox: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(voxel centres (512, 3), occupancies (512,)) of I over a chair-frame box (None: the mesh
    bounds); exact, computed once per field and box and cached with the field."""
    box = field.bounds if bbox is None else np.asarray(bbox, dtype=np.float64).reshape(2, 3)
    key = ("cuboid", box.tobytes())
    hit = field.cached.get(key)
    if hit is None:
        centres = cuboid_centres(box)
        occ = field.occupancy_exact(centres, cuboid_step(box))
        centres.flags.writeable = occ.flags.writeable = False   # shared by every later call
        hit = (centres, occ)
        field.cached[key] = hit
    return hit


def chair_cuboid_sensor(field: MeshField, chair_pose: np.ndarray, bbox: np.ndarray | None,
                        root_pos: np.ndarray, root_yaw: np.ndarray | float) -> np.ndarray:
    """I: (2048,) for one frame (root_pos (3,), yaw scalar) or (T, 2048) for root_pos (T, 3), yaw (T,).

    bbox is the chair-frame (2, 3) box the 8x8x8 voxels tile (None: the mesh bounds); the voxels
    move and turn with the chair pose. Layout in the module docstring.
    """
    centres, occ = _cuboid(field, bbox)
    rot, t = _pose_rt(chair_pose)
    pos, yaw, single = _frames(root_pos, root_yaw)
    # Row vectors: chair -> world is c @ rot.T + t, world -> root frame is (w - root) @ Rz(yaw).
    rz = rot_z(yaw)
    a = rot.T[None] @ rz                                          # (T, 3, 3)
    b = ((t - pos)[:, None, :] @ rz)                              # (T, 1, 3)
    out = np.empty((len(pos), CUBOID_VOXELS, CUBOID_CHANNELS))
    out[..., :3] = centres @ a + b
    out[..., 3] = occ
    out = out.reshape(len(pos), CUBOID_SIZE)
    return out[0] if single else out


def contactnet_cuboid_sensor(field: MeshField, bbox: np.ndarray | None = None) -> np.ndarray:
    """I as ContactNet sees it (paper 4.4): voxel positions relative to the chair frame's origin
    (the floor under the seat centre, where contacts are expressed), in the chair frame."""
    return chair_cuboid_sensor(field, np.zeros(4), bbox, np.zeros(3), 0.0)


def ego_cylinder_sensor(field: MeshField, chair_pose: np.ndarray, root_pos: np.ndarray,
                        root_yaw: np.ndarray | float, radius: float = CYLINDER_RADIUS,
                        height: float = CYLINDER_HEIGHT, chunk: int = 16) -> np.ndarray:
    """E: (1408,) for one frame or (T, 1408) for a batch; chair occupancy at the cylinder's cells.

    The cylinder is fixed in the root frame (its base on the root frame's origin). Layout in the
    module docstring; `radius` / `height` other than the defaults scale the cells (the occupancy
    step stays the largest cell spacing). `chunk` frames are looked up at once: 16 keeps a lookup's
    intermediates (22k points) near a 1 MB L2 cache; 128 cost 3x the time a frame for 256 frames.
    """
    default = radius == CYLINDER_RADIUS and height == CYLINDER_HEIGHT
    cells_t = _CYL_CELLS_T if default else np.ascontiguousarray(cylinder_cells(radius, height).T)
    bound = _CYL_BOUND if default else float(np.linalg.norm(cells_t, axis=0).max())
    step = max(radius / (CYLINDER_RINGS - 1), height / CYLINDER_LAYERS)
    rot, t = _pose_rt(chair_pose)
    pos, yaw, single = _frames(root_pos, root_yaw)
    out = np.zeros((len(pos), CYLINDER_SIZE))
    local_root = (pos - t) @ rot                                  # roots in the chair frame
    # Frames whose cells cannot come within `step` of the mesh's bounds read 0 everywhere.
    gap = np.maximum(np.maximum(field.bounds[0] - local_root, local_root - field.bounds[1]), 0.0)
    near = np.flatnonzero(np.einsum("ij,ij->i", gap, gap) < (bound + step) ** 2)
    for i in range(0, len(near), chunk):
        ids = near[i:i + chunk]
        m = rot.T @ rot_z(yaw[ids])                              # root frame -> chair frame, (B, 3, 3)
        pts = m @ cells_t + local_root[ids, :, None]              # (B, 3, 1408)
        pts = pts[0] if len(ids) == 1 else np.moveaxis(pts, 1, 0).reshape(3, -1)
        sd = field.lookup(pts) if field.grid is not None else field.signed_distance_exact(pts.T)
        occ = 1.0 - np.maximum(sd, 0.0) * np.float32(1.0 / step)
        out[ids] = np.maximum(occ, 0.0).reshape(len(ids), CYLINDER_SIZE)
    return out[0] if single else out


def sense(field: MeshField, bbox: np.ndarray | None, chair_pose: np.ndarray, root_pos: np.ndarray,
          root_yaw: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """(I, E) for one frame or a batch of frames: both sensors in one call, for dataset building."""
    return (chair_cuboid_sensor(field, chair_pose, bbox, root_pos, root_yaw),
            ego_cylinder_sensor(field, chair_pose, root_pos, root_yaw))


def chair_occupancy(field: MeshField, bbox: np.ndarray | None = None) -> np.ndarray:
    """(512,) occupancy channel of I (chair-frame, character-independent), e.g. for ContactNet."""
    return _cuboid(field, bbox)[1].copy()


def posed_sdf(field: MeshField, chair_pose: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """A world-space signed distance function (metrics.Sdf) for the field's chair at a pose."""
    rot, t = _pose_rt(chair_pose)

    def sdf(points: np.ndarray) -> np.ndarray:
        return field.signed_distance((np.asarray(points, dtype=np.float64) - t) @ rot)

    return sdf
