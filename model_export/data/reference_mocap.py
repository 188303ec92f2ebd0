"""The CMU sit-down reference take, and timing / posture figures of sit-downs.

The figures (pelvis drop time, trunk lean, seated height ratio, hip travel) are what generated
sitting is calibrated and checked against, so `sit_timing_figures` takes plain arrays and works
the same on the reference take and on synthetic sequences.

    python -m model_export.data.reference_mocap     # prints the reference take's figures
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from model_export.data.bvh import read_bvh, take_to_zup
from model_export.data.retarget import CMU_MAP

REFERENCE_FILE = "cmu_143_18_30fps.bvh"
CMU_UNIT_M = 0.056444  # metres per CMU BVH unit (README of the reference folder)
ENV_VAR = "COUCH_REFERENCE_MOCAP"

# SMPL joint name -> CMU (cgspeed) joint, the importer's CMU name map (one map for both).
CMU_TO_SMPL: dict[str, str] = CMU_MAP


def reference_dir() -> Path:
    """The reference take's folder: $COUCH_REFERENCE_MOCAP when set, else the project's own copy
    (`model_export/data/reference/`, with its README and CMU attribution)."""
    env = os.environ.get(ENV_VAR)
    if env:
        p = Path(env)
        return p.parent if p.is_file() else p
    return Path(__file__).resolve().parent / "reference"


def reference_file() -> Path:
    """Path of the CMU take (it may not exist; callers check)."""
    return reference_dir() / REFERENCE_FILE


def load_reference_take(path: str | Path | None = None) -> dict[str, Any]:
    """World joint positions of the CMU take in Z-up metres, on SMPL joint names.

    Returns {"fps", "num_frames", "joints": {smpl_name: (T, 3)}, "joint_names", "positions"
    (T, K, 3) in joint_names order, "cmu_names" (smpl -> CMU), "path"}. The file's floor is y = 0,
    so z is height above the floor.
    """
    path = Path(path) if path is not None else reference_file()
    if not path.is_file():
        raise FileNotFoundError(f"reference take {path} not found (set {ENV_VAR} to its folder)")
    take = read_bvh(path)
    _, pos = take_to_zup(take, CMU_UNIT_M)
    names = tuple(CMU_TO_SMPL)
    positions = np.stack([pos[:, take.index(CMU_TO_SMPL[n])] for n in names], axis=1)
    return {
        "fps": round(take.fps, 3), "num_frames": take.num_frames,
        "joints": {n: positions[:, i] for i, n in enumerate(names)}, "joint_names": names,
        "positions": positions, "cmu_names": dict(CMU_TO_SMPL), "path": str(path),
    }


# ---------------------------------------------------------------- sit-down figures

def _median_filter(x: np.ndarray, width: int) -> np.ndarray:
    if width <= 1 or len(x) < width:
        return x.copy()
    h = width // 2
    padded = np.pad(x, h, mode="edge")
    return np.median(np.lib.stride_tricks.sliding_window_view(padded, width), axis=-1)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each run of True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _crossing_down(z: np.ndarray, level: float, before: int) -> float:
    """Fractional frame of the last downward crossing of `level` before frame `before`."""
    above = np.flatnonzero(z[:before] >= level)
    if not len(above):
        return 0.0
    f = int(above[-1])
    if f + 1 >= len(z) or z[f] == z[f + 1]:
        return float(f)
    return f + (z[f] - level) / (z[f] - z[f + 1])


def _crossing_below(z: np.ndarray, level: float, after: float) -> float:
    """Fractional frame where z first reaches `level` going down, at or after frame `after`."""
    start = int(np.ceil(after))
    below = np.flatnonzero(z[start:] <= level)
    if not len(below):
        return float(len(z) - 1)
    f = start + int(below[0])
    if f == 0 or z[f - 1] == z[f]:
        return float(f)
    return f - 1 + (z[f - 1] - level) / (z[f - 1] - z[f])


def sit_timing_figures(pelvis_z: np.ndarray, neck_xyz: np.ndarray, pelvis_xyz: np.ndarray, fps: float,
                       still_speed: float = 0.15, max_lookback_s: float = 1.0) -> list[dict[str, float]]:
    """Figures of each sit-down in a take, from Z-up metre arrays (pelvis_z: height above floor).

    Sits are the stretches where the (median-filtered) pelvis is below half way between its
    standing and lowest levels, lasting at least 0.25 s, with a standing stretch before them.
    Per sit: drop_duration_s (pelvis from 90% to 10% of its standing-to-seated change),
    max_lean_deg (largest angle of pelvis->neck from vertical during that drop),
    standing/seated pelvis heights (90th percentile before, median while seated) and their ratio,
    and horizontal_travel_m: pelvis ground distance from the last still moment (ground speed
    below `still_speed` m/s, at most `max_lookback_s` before the descent, else the descent start)
    to its median seated place, i.e. how far the hips go back onto the seat.
    """
    z = np.asarray(pelvis_z, dtype=np.float64)
    neck = np.asarray(neck_xyz, dtype=np.float64)
    pel = np.asarray(pelvis_xyz, dtype=np.float64)
    t = len(z)
    if neck.shape != (t, 3) or pel.shape != (t, 3):
        raise ValueError(f"neck_xyz and pelvis_xyz must be ({t}, 3), got {neck.shape}, {pel.shape}")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if t < 3:
        return []
    zs = _median_filter(z, 5)
    hi, lo = np.percentile(zs, 98), np.percentile(zs, 2)
    amp = hi - lo
    if amp < max(0.08, 0.15 * hi):
        return []  # no clear sit: the pelvis never drops much
    mid = lo + 0.5 * amp
    min_len = max(1, round(0.25 * fps))
    runs = _runs(zs < mid)
    merged: list[tuple[int, int]] = []
    for a, b in runs:  # close short gaps (a brief bounce while seated)
        if merged and a - merged[-1][1] < min_len:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    sits = [(a, b) for a, b in merged if b - a >= min_len]

    speed = np.zeros(t)
    speed[1:-1] = np.linalg.norm(pel[2:, :2] - pel[:-2, :2], axis=1) * fps / 2
    speed[0], speed[-1] = speed[1], speed[-2]
    speed = np.convolve(np.pad(speed, 2, mode="edge"), np.ones(5) / 5, mode="valid")

    out: list[dict[str, float]] = []
    prev_end = 0
    for a, b in sits:
        window = z[prev_end:a]
        prev_end = b
        if len(window) < 2:
            continue  # the take starts seated: no sit-down to measure
        h_top = float(np.percentile(window, 90))
        h_bot = float(np.median(z[a:b]))
        drop = h_top - h_bot
        if drop < 0.5 * amp:
            continue
        t90 = _crossing_down(z, h_bot + 0.9 * drop, a)
        t10 = _crossing_below(z, h_bot + 0.1 * drop, t90)
        t98 = _crossing_down(z, h_bot + 0.98 * drop, a)
        # Onset: the hips start going back before the pelvis drops, so look back for stillness.
        first = max(a - len(window), int(np.floor(t98)) - round(max_lookback_s * fps), 0)
        still = np.flatnonzero(speed[first:int(np.floor(t98)) + 1] < still_speed)
        onset = first + int(still[-1]) if len(still) else int(np.floor(t98))
        seat_xy = np.median(pel[a:b, :2], axis=0)
        f0, f1 = int(np.floor(t90)), min(int(np.ceil(t10)), t - 1)
        trunk = neck[f0:f1 + 1] - pel[f0:f1 + 1]
        cos = trunk[:, 2] / np.maximum(np.linalg.norm(trunk, axis=1), 1e-9)
        lean = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        out.append({
            "onset_frame": float(onset),
            "drop_start_s": t90 / fps,
            "drop_end_s": t10 / fps,
            "drop_duration_s": (t10 - t90) / fps,
            "max_lean_deg": float(lean.max()),
            "standing_pelvis_height": h_top,
            "seated_pelvis_height": h_bot,
            "seated_ratio": h_bot / h_top,
            "horizontal_travel_m": float(np.linalg.norm(seat_xy - pel[onset, :2])),
            "seated_duration_s": (b - a) / fps,
        })
    return out


def reference_figures(path: str | Path | None = None) -> list[dict[str, float]]:
    """`sit_timing_figures` of the CMU reference take."""
    ref = load_reference_take(path)
    pel, neck = ref["joints"]["Pelvis"], ref["joints"]["Neck"]
    return sit_timing_figures(pel[:, 2], neck, pel, ref["fps"])


def main() -> int:
    try:
        ref = load_reference_take()
    except FileNotFoundError as exc:
        print(f"error: {exc}")
        return 1
    pel, neck = ref["joints"]["Pelvis"], ref["joints"]["Neck"]
    figs = sit_timing_figures(pel[:, 2], neck, pel, ref["fps"])
    print(f"{ref['path']}: {ref['num_frames']} frames at {ref['fps']:g} fps, {len(figs)} sit-downs")
    for i, f in enumerate(figs, 1):
        print(f"sit {i}: drop {f['drop_duration_s']:.3f} s "
              f"({f['drop_start_s']:.2f}-{f['drop_end_s']:.2f} s), "
              f"max lean {f['max_lean_deg']:.1f} deg, pelvis {f['standing_pelvis_height']:.3f} -> "
              f"{f['seated_pelvis_height']:.3f} m (ratio {f['seated_ratio']:.3f}), "
              f"hip travel {f['horizontal_travel_m']:.3f} m, seated {f['seated_duration_s']:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
