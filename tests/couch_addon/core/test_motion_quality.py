"""motion_quality on clips built so the right answer is known: a one-frame pop, crossed ankles,
a timed sit-down and stand-up, a bent elbow, a sliding planted foot, hips inside a seat."""

from __future__ import annotations

import numpy as np
import pytest

from couch_addon.core.metrics import trunk_lean_deg
from couch_addon.core.motion_quality import (
    POP_THRESHOLD,
    elbow_flexion_deg,
    measure_clip,
    neck_extension_deg,
    transitions,
)
from couch_addon.core.skeleton import JOINT_INDEX as J
from couch_addon.core.skeleton import make_body, rot_z

FPS = 30.0
BODY = make_body(1.70)


def standing(frames: int, speed: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """The rest pose (arms out, feet on the floor) walking straight ahead at `speed` (no steps)."""
    rest = BODY.rest_joints
    t = np.arange(frames) / FPS
    forward = rot_z(yaw) @ np.array([0.0, -1.0, 0.0])
    return (rest @ rot_z(yaw).T)[None] + (speed * t)[:, None, None] * forward


def test_smooth_clip_has_no_pop_and_a_one_frame_pop_is_counted() -> None:
    clip = standing(120, speed=1.0)
    m = measure_clip(clip, FPS, BODY.height)
    assert m["pop_frames"] == 0 and m["acc_peak_core"] < 1e-6
    popped = clip.copy()
    popped[60] += [0.05, 0.0, 0.0]                 # the whole body jumps 5 cm for one frame
    m = measure_clip(popped, FPS, BODY.height)
    # Second differences: 0.05 * 900 = 45 m/s^2 either side, 90 at the frame itself.
    assert m["acc_peak_pelvis"] == pytest.approx(90.0) and m["acc_peak_head"] == pytest.approx(90.0)
    assert m["pop_frame_list"] == [59, 60, 61] and m["pop_frames"] == 3
    assert measure_clip(popped, FPS, BODY.height, pop_threshold=60.0)["pop_frames"] == 1
    assert POP_THRESHOLD == pytest.approx(30.0)


@pytest.mark.parametrize("yaw", [0.0, 1.1, np.pi])
def test_crossed_ankles_are_counted_in_the_body_frame(yaw: float) -> None:
    clip = standing(40, yaw=yaw)
    base = measure_clip(clip, FPS, BODY.height)
    gap = np.linalg.norm(clip[0, J["L_Ankle"]] - clip[0, J["R_Ankle"]]) * 100
    assert base["ankle_cross_frames"] == 0 and base["min_ankle_distance_cm"] == pytest.approx(gap)
    left = rot_z(yaw) @ np.array([1.0, 0.0, 0.0])       # the body's left
    crossed = clip.copy()
    r_ankle = clip[0, J["R_Ankle"]]
    for name in ("L_Ankle", "L_Foot"):                  # the left foot steps 4 cm past the right ankle
        crossed[10:20, J[name]] += (np.dot(r_ankle - clip[0, J["L_Ankle"]], left) - 0.04) * left
    m = measure_clip(crossed, FPS, BODY.height)
    assert m["ankle_cross_frames"] == 10
    assert m["ankle_cross_depth_cm"] == pytest.approx(4.0, abs=1e-6)
    assert m["min_ankle_distance_cm"] == pytest.approx(4.0, abs=1e-6)
    raised = crossed.copy()
    raised[10:20, [J["L_Ankle"], J["L_Foot"]], 2] += 0.35  # a leg crossed over the knee is a pose
    assert measure_clip(raised, FPS, BODY.height)["ankle_cross_frames"] == 0


def sit_clip(down_frames: int, up_frames: int, lean_deg: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    """Standing 30 frames, a linear pelvis drop of 0.4 m over `down_frames`, 60 seated, a linear
    rise over `up_frames`, 30 standing; the trunk leans `lean_deg` at the middle of each."""
    z = np.concatenate([np.zeros(30), -0.4 * np.arange(1, down_frames + 1) / down_frames, np.full(60, -0.4),
                        -0.4 + 0.4 * np.arange(1, up_frames + 1) / up_frames, np.zeros(30)])
    clip = standing(len(z))
    clip[..., 2] += z[:, None]
    lean = np.zeros(len(z))
    for a, n in ((30, down_frames), (30 + down_frames + 60, up_frames)):
        lean[a:a + n] = np.radians(lean_deg) * np.sin(np.pi * (np.arange(n) + 0.5) / n)
    above = [j for j in range(24) if j not in (0, 1, 2, 4, 5, 7, 8, 10, 11)]
    pel = clip[:, J["Pelvis"]]
    rel = clip[:, above] - pel[:, None]
    c, s = np.cos(lean)[:, None], np.sin(lean)[:, None]      # pitch forward (-Y) about the pelvis
    y, zz = rel[..., 1], rel[..., 2]
    clip[:, above, 1] = pel[:, None, 1] + c * y - s * zz
    clip[:, above, 2] = pel[:, None, 2] + s * y + c * zz
    return clip, z


def test_sit_down_and_stand_up_durations_and_lean() -> None:
    clip, z = sit_clip(15, 9)
    m = measure_clip(clip, FPS, BODY.height)
    # 90 % -> 10 % of a linear 0.4 m change is 80 % of its length.
    assert m["sit_down_count"] == 1 and m["stand_up_count"] == 1
    assert m["sit_down_s"][0] == pytest.approx(0.8 * 15 / FPS, abs=1e-6)
    assert m["stand_up_s"][0] == pytest.approx(0.8 * 9 / FPS, abs=1e-6)
    # The peak lean is the trunk's at the frames turned the full 40 degrees (the rest trunk leans
    # back a few degrees, so a little less than 40 from vertical).
    lean = trunk_lean_deg(clip)
    assert 33.0 < lean[37] < 40.0
    assert m["sit_down_lean_deg"][0] == pytest.approx(lean[37], abs=1e-6)
    assert m["stand_up_lean_deg"][0] == pytest.approx(lean[30 + 15 + 60 + 4], abs=1e-6)
    # The trunk leans as one piece: the head does not turn against it.
    assert np.abs(neck_extension_deg(clip) - neck_extension_deg(clip)[0]).max() < 1e-6
    assert abs(m["head_trunk_change_deg"]) < 1e-6
    # A clip that never sits has no transitions.
    assert transitions(standing(90)[:, 0, 2], FPS) == {"sit_down": [], "stand_up": []}


def test_craned_neck_is_measured_seated_against_standing() -> None:
    clip, _ = sit_clip(15, 9, lean_deg=0.0)
    head = clip[:, J["Head"]] - clip[:, J["Neck"]]
    tilt = np.radians(25.0)                             # seated frames: the head tilts back 25 degrees
    seated = slice(45 + 5, 105 - 5)
    y, z = head[seated, 1], head[seated, 2]
    clip[seated, J["Head"], 1] = clip[seated, J["Neck"], 1] + np.cos(tilt) * y + np.sin(tilt) * z
    clip[seated, J["Head"], 2] = clip[seated, J["Neck"], 2] - np.sin(tilt) * y + np.cos(tilt) * z
    m = measure_clip(clip, FPS, BODY.height)
    assert m["head_trunk_change_deg"] == pytest.approx(25.0, abs=0.5)


def test_elbow_flexion_of_a_known_bend() -> None:
    clip = standing(10)
    for side in ("L", "R"):
        e, w, h = J[f"{side}_Elbow"], J[f"{side}_Wrist"], J[f"{side}_Hand"]
        up = clip[0, e] - clip[0, J[f"{side}_Shoulder"]]
        assert np.degrees(np.arccos(np.dot(up, clip[0, w] - clip[0, e]) /
                                    np.linalg.norm(up) / np.linalg.norm(clip[0, w] - clip[0, e]))) < 8.0
    bent = clip.copy()
    e, w, h = J["L_Elbow"], J["L_Wrist"], J["L_Hand"]
    up = (bent[0, e] - bent[0, J["L_Shoulder"]]) / np.linalg.norm(bent[0, e] - bent[0, J["L_Shoulder"]])
    ang = np.radians(30.0)
    side_axis = np.cross(up, [0.0, 0.0, 1.0])
    side_axis /= np.linalg.norm(side_axis)
    fore = np.cos(ang) * up + np.sin(ang) * np.array([0.0, 0.0, 1.0]) * 0 + np.sin(ang) * np.cross(side_axis, up)
    bent[:, w] = bent[:, e] + 0.25 * fore
    bent[:, h] = bent[:, w] + 0.08 * fore
    assert elbow_flexion_deg(bent)[:, 0] == pytest.approx(np.full(10, 30.0))
    assert measure_clip(bent, FPS, BODY.height)["min_elbow_flexion_deg"] == pytest.approx(
        min(30.0, float(elbow_flexion_deg(clip)[:, 1].min())))


def test_planted_foot_speed_counts_slow_feet_on_the_floor_only() -> None:
    clip = standing(60)
    slide = clip.copy()
    slide[:, J["L_Foot"], 0] += 0.10 * np.arange(60) / FPS      # sliding at 10 cm/s on the floor
    swing = slide.copy()
    swing[:, J["R_Foot"], 1] += 1.2 * np.arange(60) / FPS       # the other foot moving fast: not planted
    m = measure_clip(swing, FPS, BODY.height)
    # Half the planted foot-frames slide at 10 cm/s, half stand still.
    assert m["planted_speed_p95_cms"] == pytest.approx(10.0, abs=1e-6)
    assert m["planted_share"] == pytest.approx(0.5)
    sunk = clip.copy()
    sunk[:, J["R_Foot"], 2] -= 0.07
    assert measure_clip(sunk, FPS, BODY.height)["foot_below_floor_cm"] == pytest.approx(7.0, abs=1e-6)


def test_seat_sinking_and_leg_penetration_follow_the_chair() -> None:
    clip = standing(5)
    for side in ("L", "R"):                      # seated: thighs forward at hip height, shins down
        hip = clip[:, J[f"{side}_Hip"]]
        clip[:, J[f"{side}_Knee"]] = hip + [0.0, -0.42, 0.0]
        clip[:, J[f"{side}_Ankle"]] = clip[:, J[f"{side}_Knee"]] - [0.0, 0.0, 0.40]
        clip[:, J[f"{side}_Foot"]] = clip[:, J[f"{side}_Ankle"]] + [0.0, -0.12, -0.05]
    hip_z = clip[0, J["L_Hip"], 2]

    def slab(top: float, front: float = -0.30):
        lo, hi = np.array([-0.3, front, top - 0.05]), np.array([0.3, 0.15, top])

        def sdf(p: np.ndarray) -> np.ndarray:
            d = np.abs(p - (lo + hi) / 2) - (hi - lo) / 2
            return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)
        return sdf

    low = measure_clip(clip, FPS, BODY.height, sdf=slab(hip_z - 0.3))
    assert low["seat_sinking_cm"] == 0.0 and low["knee_foot_penetration_cm"] == 0.0
    assert low["hand_penetration_cm"] == 0.0
    a = measure_clip(clip, FPS, BODY.height, sdf=slab(hip_z - 0.06))
    b = measure_clip(clip, FPS, BODY.height, sdf=slab(hip_z - 0.05))
    assert a["seat_sinking_cm"] > 0.5 and b["seat_sinking_cm"] == pytest.approx(a["seat_sinking_cm"] + 1.0, abs=1e-6)
    assert a["knee_foot_penetration_cm"] == 0.0             # the shins are in front of the seat
    deep = measure_clip(clip, FPS, BODY.height, sdf=slab(hip_z, front=-0.55))
    assert deep["knee_foot_penetration_cm"] > 3.0           # a seat reaching past the knees
