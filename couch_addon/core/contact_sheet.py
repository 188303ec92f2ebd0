"""A contact sheet of variants: one small stick-figure drawing per take, side by side, so an animator
picks a take by looking rather than by playing each one.

numpy only (Blender's Python has no matplotlib): segments are rasterised by sampling points along
them. Each cell shows the chair's edges (grey), the take's seated pose (a frame after it has sat
down; dark blue, the hands orange) and its contacts (red), in the chair's frame seen from the front
left, so the cells are comparable; an inset in the top right corner shows the take's walk seen from
above (the chair's footprint grey, the pelvis path blue). Cells run left to right, then top to
bottom, in take order.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .procedural_chairs import world_to_chair
from .rollout import Motion
from .skeleton import PARENTS

_VIEW_YAW = np.radians(35.0)           # the camera's turn about Z from straight in front of the seat
_CHAIR, _BODY, _HAND, _CONTACT = (0.62, 0.62, 0.62), (0.10, 0.22, 0.55), (0.95, 0.55, 0.10), (0.85, 0.10, 0.10)
_HAND_BONES = {20, 21, 22, 23}          # wrists and palms: drawn in the hand colour
_PATH = (0.30, 0.55, 0.95)


def seated_frame(motion: Motion) -> int:
    """The frame a take is shown at: one second after it has sat down (its last frame if earlier)."""
    seated = int(motion.events[1])
    return int(np.clip(seated + 30 if seated >= 0 else motion.frames - 1, 0, motion.frames - 1))


def _project(points: np.ndarray) -> np.ndarray:
    """Chair-frame points (..., 3) to the view plane (..., 2): x to the right, y up."""
    c, s = np.cos(_VIEW_YAW), np.sin(_VIEW_YAW)
    x = c * points[..., 0] - s * points[..., 1]
    return np.stack([x, points[..., 2]], -1)


def _draw(img: np.ndarray, seg: np.ndarray, colour: tuple[float, float, float], width: int) -> None:
    """Segments (S, 2, 2) in pixel coordinates (x right, y down) onto img (H, W, 4), `width` px thick."""
    if len(seg) == 0:
        return
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=-1).max()
    t = np.linspace(0.0, 1.0, int(length) + 2)[None, :, None]
    pts = seg[:, None, 0] + t * (seg[:, None, 1] - seg[:, None, 0])
    pts = np.rint(pts.reshape(-1, 2)).astype(np.int64)
    r = width // 2
    for dx in range(-r, width - r):
        for dy in range(-r, width - r):
            x, y = pts[:, 0] + dx, pts[:, 1] + dy
            ok = (x >= 0) & (x < img.shape[1]) & (y >= 0) & (y < img.shape[0])
            img[y[ok], x[ok], :3] = colour


def contact_sheet(motions: Sequence[Motion], chair_pose: np.ndarray, chair_vertices: np.ndarray,
                  chair_faces: np.ndarray, cell: int = 256, columns: int | None = None,
                  max_edges: int = 6000) -> np.ndarray:
    """(H, W, 4) float RGBA image in [0, 1], top row first: one `cell`-pixel cell per motion.
    `chair_vertices` / `chair_faces` are the chair in its canonical frame (e.g. a MeshField's),
    `chair_pose` its world pose (x, y, z, yaw), to bring the motions into that frame."""
    n = len(motions)
    if n == 0:
        raise ValueError("contact_sheet needs at least one motion")
    cols = columns or int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    img = np.ones((rows * cell, cols * cell, 4))
    pose = np.asarray(chair_pose, float)
    faces = np.asarray(chair_faces, np.int64).reshape(-1, 3)
    edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1), axis=0)
    if len(edges) > max_edges:
        edges = edges[np.linspace(0, len(edges) - 1, max_edges).astype(np.int64)]
    chair2 = _project(np.asarray(chair_vertices, float))[edges]                      # (E, 2, 2)
    poses = [world_to_chair(m.joints[seated_frame(m)], pose) for m in motions]
    contacts = [world_to_chair(np.nan_to_num(m.contacts), pose)[~np.isnan(m.contacts[:, 0])] for m in motions]
    # One scale for every cell: the chair and all the poses fit with a margin.
    allp = np.concatenate([chair2.reshape(-1, 2)] + [_project(p) for p in poses])
    lo, hi = allp.min(0), allp.max(0)
    scale = 0.88 * cell / max(float((hi - lo).max()), 1e-6)
    centre = (lo + hi) / 2

    def to_px(p: np.ndarray, k: int) -> np.ndarray:
        q = (p - centre) * scale
        return np.stack([(k % cols) * cell + cell / 2 + q[..., 0], (k // cols) * cell + cell / 2 - q[..., 1]], -1)

    # The insets: every take's pelvis path and the chair's footprint from above, one scale for all.
    paths = [world_to_chair(m.pelvis[: max(seated_frame(m), 2)], pose)[:, :2] for m in motions]
    chair2_top = np.asarray(chair_vertices, float)[edges][..., :2]
    top = np.concatenate([chair2_top.reshape(-1, 2)] + paths)
    top_scale = (0.9 * cell / 3) / max(float((top.max(0) - top.min(0)).max()), 1e-6)
    chair2_top = chair2_top - (top.max(0) + top.min(0)) / 2
    paths = [p - (top.max(0) + top.min(0)) / 2 for p in paths]
    bones = [(j, int(PARENTS[j])) for j in range(1, 24)]
    for k in range(n):
        _draw(img, to_px(chair2, k), _CHAIR, 1)
        j2 = _project(poses[k])
        body = np.array([[j2[a], j2[b]] for a, b in bones if a not in _HAND_BONES])
        hand = np.array([[j2[a], j2[b]] for a, b in bones if a in _HAND_BONES])
        _draw(img, to_px(body, k), _BODY, 3)
        _draw(img, to_px(hand, k), _HAND, 3)
        _inset(img, k, cols, cell, chair2_top, paths[k], top_scale)
        c2 = _project(contacts[k])
        _draw(img, to_px(np.stack([c2, c2], 1), k), _CONTACT, 7)
        # A thin frame around each cell keeps the takes apart.
        x0, y0 = (k % cols) * cell, (k // cols) * cell
        img[y0, x0:x0 + cell, :3] = img[y0 + cell - 1, x0:x0 + cell, :3] = 0.8
        img[y0:y0 + cell, x0, :3] = img[y0:y0 + cell, x0 + cell - 1, :3] = 0.8
    return img


def _inset(img: np.ndarray, k: int, cols: int, cell: int, chair_top: np.ndarray, path: np.ndarray,
           scale: float) -> None:
    """Cell k's top-right inset: the footprint's edges and the pelvis path, seen from above (+Y up)."""
    size = cell // 3
    cx, cy = (k % cols) * cell + cell - size / 2 - 2, (k // cols) * cell + size / 2 + 2

    def px(p: np.ndarray) -> np.ndarray:
        return np.stack([cx + p[..., 0] * scale, cy - p[..., 1] * scale], -1)

    _draw(img, px(chair_top), _CHAIR, 1)
    _draw(img, px(np.stack([path[:-1], path[1:]], 1)), _PATH, 2)
