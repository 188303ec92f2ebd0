"""Seated interaction styles as a pose layer after the networks.

The shipped PoseNet is not conditioned on a style: seated, it gives the capture's average sit.
A style is the capture's mean seated pose of that style relative to the mean over all styles,
one rotation per joint (the pelvis's in the heading frame); `apply_style` eases it in a second
after the body is seated and out before it stands up. `model_export.training.styles` measures the offsets
from a capture and writes `weights/seated_styles.npz`; "network" leaves the pose as it is.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .skeleton import axis_angle_to_matrix, matrix_to_axis_angle, rot_z, smoothstep

STYLES_FILE = Path(__file__).resolve().parents[1] / "weights" / "seated_styles.npz"
EASE_FRAMES = 30


def load_style_offsets(path: str | Path = STYLES_FILE) -> dict[str, np.ndarray]:
    """{style: (24, 3, 3) offsets}; empty if the file is missing (only "network" then works)."""
    path = Path(path)
    if not path.is_file():
        return {}
    with np.load(path, allow_pickle=False) as f:
        return {str(n): f[f"offset/{n}"].astype(np.float64) for n in f["names"]}


def style_weights(frames: int, seated: int, stand_start: int | None) -> np.ndarray:
    """(T,) 0 -> 1 over the second after `seated`, back to 0 over the second before `stand_start`."""
    t = np.arange(frames, dtype=np.float64)
    w = np.clip((t - seated) / EASE_FRAMES, 0.0, 1.0)
    if stand_start is not None and stand_start >= 0:
        w = np.minimum(w, np.clip((stand_start - t) / EASE_FRAMES, 0.0, 1.0))
    return smoothstep(w)


def apply_style(local_rot: np.ndarray, yaw: np.ndarray, offsets: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Local rotations (T, 24, 3, 3) with the style's offsets (24, 3, 3) applied by `weights` (T,)
    (each offset scaled along its rotation axis); the pelvis's offset acts in the heading frame."""
    aa = matrix_to_axis_angle(offsets)                                   # (24, 3)
    scaled = axis_angle_to_matrix(weights[:, None, None] * aa[None])     # (T, 24, 3, 3)
    out = local_rot.copy()
    out[:, 1:] = scaled[:, 1:] @ local_rot[:, 1:]
    heading = rot_z(np.asarray(yaw, float))
    out[:, 0] = heading @ scaled[:, 0] @ np.swapaxes(heading, -1, -2) @ local_rot[:, 0]
    return out
