"""Resample a 30 fps clip to a scene's frame rate, keeping its duration in seconds.

The networks run at 30 fps (features.FPS); a studio scene may play at 24, 25, 50 or 60 fps (or
29.97 via fps_base). Keying one 30 fps frame per scene frame would change the clip's speed, so the
bake resamples instead: output frame k sits at time k / fps, rotations are slerped between the two
nearest source frames and positions lerped. The last output frame is at most half a frame before
the clip's end, so a clip of T source frames lasts round((T - 1) * fps / src_fps) + 1 frames.
numpy only (no bpy), shared by the add-on and tests.
"""

from __future__ import annotations

import numpy as np

from .skeleton import matrix_to_quat, quat_to_matrix


def resampled_frames(n_source: int, source_fps: float, target_fps: float) -> int:
    """How many frames at `target_fps` cover the same seconds as `n_source` frames at `source_fps`."""
    if n_source < 1 or source_fps <= 0 or target_fps <= 0:
        raise ValueError("need at least one frame and positive frame rates")
    return int(round((n_source - 1) * target_fps / source_fps)) + 1


def sample_times(n_source: int, source_fps: float, target_fps: float) -> np.ndarray:
    """Source-frame positions (fractional) of each target frame."""
    n = resampled_frames(n_source, source_fps, target_fps)
    return np.clip(np.arange(n) * (source_fps / target_fps), 0.0, n_source - 1.0)


def slerp_quats(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-path slerp of (..., 4) unit quaternions, t broadcasting over the leading dims."""
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    t = np.asarray(t, dtype=np.float64)[..., None]
    theta = np.arccos(dot)
    sin_t = np.sin(theta)
    small = sin_t < 1e-6
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1 - t, np.sin((1 - t) * theta) / safe)
    w1 = np.where(small, t, np.sin(t * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def resample_motion(local_rot: np.ndarray, positions: np.ndarray, source_fps: float, target_fps: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(T, J, 3, 3) or (T, J, 4) rotations and (T, ..., 3) positions at `source_fps` to the same
    seconds at `target_fps` (slerp / lerp); rotations come back in the form they came in."""
    rot = np.asarray(local_rot, dtype=np.float64)
    pos = np.asarray(positions, dtype=np.float64)
    if abs(source_fps - target_fps) < 1e-9:
        return rot.copy(), pos.copy()
    as_matrix = rot.shape[-1] == 3 and rot.ndim >= 3 and rot.shape[-2] == 3
    quats = matrix_to_quat(rot) if as_matrix else rot / np.linalg.norm(rot, axis=-1, keepdims=True)
    s = sample_times(len(rot), source_fps, target_fps)
    i0 = np.floor(s).astype(int)
    i1 = np.minimum(i0 + 1, len(rot) - 1)
    u = s - i0
    q = slerp_quats(quats[i0], quats[i1], u.reshape((-1,) + (1,) * (quats.ndim - 2)))
    w = u.reshape((-1,) + (1,) * (pos.ndim - 1))
    p = (1 - w) * pos[i0] + w * pos[i1]
    return (quat_to_matrix(q) if as_matrix else q), p
