"""The contact lock on poses where the answer is known: far contacts are shared by collar, spine and
elbow within their limits, pins ease in and out, palms rest on surfaces, a style's hand is released."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from couch_addon.core import postprocess as P
from couch_addon.core.motion_quality import accelerations, elbow_flexion_deg, neck_extension_deg
from couch_addon.core.rollout import standing_pose
from couch_addon.core.skeleton import JOINT_INDEX as J
from couch_addon.core.skeleton import forward_kinematics, global_to_local, make_body, rot_z

BODY = make_body(1.75)
T = 60


def standing_clip() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """T frames of the idle standing pose (arms hanging, facing -Y): locals, pelvis, joints."""
    joints, glob = standing_pose(BODY, np.zeros(2), 0.0)
    local = np.repeat(global_to_local(glob)[None], T, 0)
    return local, np.repeat(joints[None, 0], T, 0), np.repeat(joints[None], T, 0)


def ramp_weights(hand: int = 0) -> np.ndarray:
    w = np.zeros((T, 2))
    w[:, hand] = P._ease((np.arange(T) >= 22).astype(float))       # as contact_weights eases a switch
    return w


def test_a_reachable_contact_is_met_by_the_palm_a_palm_radius_above_it() -> None:
    local, pelvis, joints = standing_clip()
    contact = joints[0, J["L_Shoulder"]] + [0.1, -0.35, -0.25]
    contacts = np.array([contact, [np.nan] * 3])
    _, out = P.lock_contacts(local, pelvis, BODY, contacts, ramp_weights())
    target = P.palm_targets(contacts, BODY.height)[0]
    assert target[2] == pytest.approx(contact[2] + P.PALM_RADIUS_FRACTION * BODY.height)
    assert np.linalg.norm(out[-1, J["L_Hand"]] - target) < 1e-3
    assert np.allclose(out[:, :J["Spine1"] + 1], joints[:, :J["Spine1"] + 1])     # pelvis and hips untouched
    assert np.allclose(out[:, J["R_Hand"]], joints[:, J["R_Hand"]])                # the free hand too


def test_a_far_contact_is_shared_within_the_joint_limits() -> None:
    local, pelvis, joints = standing_clip()
    contact = joints[0, J["L_Shoulder"]] + [0.05, -0.85, -0.2]    # a good 20 cm beyond the arm
    contacts = np.array([contact, [np.nan] * 3])
    _, out = P.lock_contacts(local, pelvis, BODY, contacts, ramp_weights())
    assert elbow_flexion_deg(out)[:, 0].min() >= np.degrees(P.MIN_ELBOW_FLEXION) - 0.05
    def trunk(j: np.ndarray) -> np.ndarray:
        v = j[:, J["Neck"]] - j[:, J["Pelvis"]]
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    extra_lean = np.degrees(np.arccos(np.clip(np.sum(trunk(out) * trunk(joints), -1), -1, 1)))
    assert 7.0 < extra_lean.max() <= 10.0          # it leans, up to the limit
    assert out[-1, J["Neck"], 1] < joints[-1, J["Neck"], 1] - 0.05                # forwards, towards it
    head_turn = np.abs(neck_extension_deg(out) - neck_extension_deg(joints)).max()
    assert head_turn <= 0.5 * np.degrees(P.MAX_LEAN) + 0.5                      # the neck turns half back
    before = np.linalg.norm(joints[-1, J["L_Hand"]] - contact)
    after = np.linalg.norm(out[-1, J["L_Hand"]] - contact)
    assert after < before - 0.4                                                 # it still reaches far
    # Everything eases: no joint of the locked clip accelerates harder than a real take's pops.
    assert accelerations(out, 30.0).max() < 30.0


def test_weights_ease_in_and_out_and_keep_full_contact() -> None:
    joints = standing_clip()[2]
    phase = np.zeros((T, 2))
    phase[25:40, 0] = 1.0                                           # ControlNet's phase switches hard
    contacts = np.array([joints[0, J["L_Hand"]] + [0.0, -0.6, 0.3], [np.nan] * 3])
    w = P.contact_weights(joints, phase, contacts)
    assert np.all(w[25:40, 0] == 1.0) and np.all(w[:, 1] == 0.0)
    assert np.abs(np.diff(w[:, 0])).max() <= 1.0 / P.BLEND_FRAMES + 1e-9
    assert w[25 - P.BLEND_FRAMES - P.SMOOTH_FRAMES, 0] == 0.0 and w[20, 0] > 0.4    # it starts before


def test_a_hand_the_style_brings_to_the_face_is_released() -> None:
    joints = standing_clip()[2].copy()
    contacts = np.array([joints[0, J["L_Hand"]] + [0.0, 0.0, 0.05], [np.nan] * 3])
    sit = np.ones(T)
    held = P.contact_weights(joints, np.zeros((T, 2)), contacts, sit)
    assert np.all(held[:, 0] == 1.0)
    joints[30:, J["L_Hand"]] = joints[30:, J["Head"]] + [0.0, -0.08, -0.1]      # chin on hand
    w = P.contact_weights(joints, np.zeros((T, 2)), contacts, sit)
    span = P.BLEND_FRAMES + P.SMOOTH_FRAMES
    assert np.all(w[30 + span:, 0] == 0.0) and np.all(w[:30 - span, 0] == 1.0)


def test_targets_and_feet_are_kept_outside_the_chair() -> None:
    seat_top = 0.45

    def sdf(p: np.ndarray) -> np.ndarray:          # a block from the floor to the seat, x, y in [-0.2, 0.2]
        d = np.abs(p - [0.0, 0.0, seat_top / 2]) - [0.2, 0.2, seat_top / 2]
        return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)

    r = P.PALM_RADIUS_FRACTION * BODY.height
    on_top = P.palm_targets(np.array([[0.05, 0.0, seat_top - 0.03], [0.2, 0.05, 0.3]]), BODY.height, sdf)
    assert on_top[0] == pytest.approx([0.05, 0.0, seat_top + r], abs=1e-3)    # 3 cm in: out through the top
    assert sdf(on_top[1:])[0] == pytest.approx(r, abs=1e-3)                    # on the side: out sideways
    feet = np.array([[[0.15, 0.0, 0.02], [0.5, 0.0, 0.02]]])
    out = P._out_of_chair(feet, sdf, 0.03)
    assert 0.03 - 1e-9 <= sdf(out[0, :1])[0] <= 0.041 and out[0, 0, 2] == 0.02   # 1 cm steps
    assert np.array_equal(out[0, 1], feet[0, 1])


def _sep(j: np.ndarray) -> np.ndarray:
    """Left ankle's distance on the left of the right ankle (the standing clip faces -Y: left is +X)."""
    return j[:, J["L_Ankle"], 0] - j[:, J["R_Ankle"], 0]


def test_pinned_feet_are_kept_apart_and_a_raised_leg_is_left_alone() -> None:
    joints = standing_clip()[2].copy()
    left = np.tile([1.0, 0.0, 0.0], (T, 1))
    gap = _sep(joints)[0]
    for name in ("L_Ankle", "L_Foot"):                      # the left foot 4 cm from the right one
        joints[:, J[name], 0] -= gap - 0.04
    feet = joints[:, [J["L_Foot"], J["R_Foot"]]].copy()
    w = np.zeros((T, 2))
    w[10:40, 0] = 1.0
    foot_z = BODY.rest_joints[J["L_Foot"], 2]
    assert np.allclose(P._keep_feet_apart(joints, feet, w, left, foot_z), feet)   # a still body: a pose
    joints[:, 0, 1] -= np.arange(T) * 0.02                                     # the body moves (turning)
    out = P._keep_feet_apart(joints, feet, w, left, foot_z)
    shift = out[:, 0, 0] - feet[:, 0, 0]
    assert np.allclose(shift[10:40], P.FEET_APART - 0.04) and np.allclose(shift[40:], 0.0)   # once, whole pin
    raised = joints.copy()
    raised[:, [J["R_Ankle"], J["R_Foot"]], 2] += 0.4
    assert np.allclose(P._keep_feet_apart(raised, raised[:, [J["L_Foot"], J["R_Foot"]]], w, left, foot_z)[:, 0],
                       raised[:, J["L_Foot"]])
    # A free (swinging) foot crossing the other is moved to its own side, eased in.
    crossed = standing_clip()[2].copy()
    crossed[20:30, [J["L_Ankle"], J["L_Foot"]], 0] -= gap + 0.05           # 5 cm past the right ankle
    t, fw = P._swing_apart(crossed, crossed[:, [J["L_Foot"], J["R_Foot"]]], np.zeros((T, 2)), left, foot_z)
    assert np.all(fw[25] == 1.0) and np.all(fw[0] == 0.0)          # both free: each moves half the way
    heel = crossed[:, [J["L_Foot"], J["R_Foot"]]] - crossed[:, [J["L_Ankle"], J["R_Ankle"]]]
    assert P._separation(t, heel, left, 0, 1.0)[25] == pytest.approx(P.FEET_APART, abs=1e-9)



def test_a_foot_moved_apart_in_the_air_lands_and_leaves_its_pin_without_a_jump() -> None:
    """A swinging foot crossing the other lands crossed on a pin: the shift it swung with carries
    into the pin for the pin's whole stretch (no sliding) and eases out after it. Ending the shift
    where the pin began teleported the foot (26 cm in one frame at heldout_009's frame 107)."""
    crossed = standing_clip()[2].copy()
    left = np.tile([1.0, 0.0, 0.0], (T, 1))
    foot_z = BODY.rest_joints[J["L_Foot"], 2]
    gap = _sep(crossed)[0]
    across = np.interp(np.arange(T), [8, 18, 45, 55], [0.0, gap + 0.05, gap + 0.05, 0.0])
    crossed[:, [J["L_Ankle"], J["L_Foot"]], 0] -= across[:, None]          # crossed over frames 18-45
    feet = crossed[:, [J["L_Foot"], J["R_Foot"]]]
    w = np.zeros((T, 2))
    w[26:30, 0] = np.linspace(0.2, 0.8, 4)                                 # the left foot's pin eases in
    w[30:40, 0] = 1.0
    w[40:44, 0] = np.linspace(0.8, 0.2, 4)
    w[:, 1] = 1.0                                                          # the right foot stays planted
    targets = feet.copy()
    t, fw = P._swing_apart(crossed, targets, w, left, foot_z)
    final = feet[:, 0] + fw[:, 0, None] * (t[:, 0] - feet[:, 0])
    raw_step = np.linalg.norm(np.diff(feet[:, 0], axis=0), axis=-1)
    step = np.linalg.norm(np.diff(final, axis=0), axis=-1)
    assert step.max() <= raw_step.max() + 0.02, (step.max(), raw_step.max())   # no jump
    assert np.ptp(final[30:40], axis=0).max() < 1e-9                      # pinned: it does not slide
    heel = feet - crossed[:, [J["L_Ankle"], J["R_Ankle"]]]
    held = np.stack([final, feet[:, 1]], 1)
    assert P._separation(held, heel, left, 0, 1.0)[22] > 0.0              # the swing is uncrossed

def test_a_foot_easing_out_of_its_pin_does_not_cross_the_other() -> None:
    """While a foot eases out of its pin it is a blend of the pin and the networks' foot; where the
    networks' foot crosses the other one, the blend crosses too and must be moved apart like a swing
    (only fully free feet were: 6 crossed frames in an evaluation clip whose raw feet never cross)."""
    crossed = standing_clip()[2].copy()
    left = np.tile([1.0, 0.0, 0.0], (T, 1))
    foot_z = BODY.rest_joints[J["L_Foot"], 2]
    gap = _sep(crossed)[0]
    across = np.interp(np.arange(T), [28, 34], [0.0, gap + 0.05])
    targets = crossed[:, [J["L_Foot"], J["R_Foot"]]].copy()                 # the pins: where the feet stood
    crossed[:, [J["L_Ankle"], J["L_Foot"]], 0] -= across[:, None]          # the left foot steps across
    feet = crossed[:, [J["L_Foot"], J["R_Foot"]]]
    w = np.zeros((T, 2))
    w[:30, 0] = 1.0
    w[30:34, 0] = np.linspace(0.8, 0.2, 4)                                 # its pin eases out
    w[:, 1] = 1.0                                                          # the right foot stays planted
    t, fw = P._swing_apart(crossed, targets, w, left, foot_z)
    final = feet[:, 0] + fw[:, 0, None] * (t[:, 0] - feet[:, 0])
    heel = feet - crossed[:, [J["L_Ankle"], J["R_Ankle"]]]
    held = np.stack([final, targets[:, 1]], 1)
    sep = P._separation(held, heel, left, 0, 1.0)
    assert sep[28:].min() > 0.0, sep[28:40]                               # never on the other side


def test_a_foot_turned_away_from_the_hips_pivots_back() -> None:
    local, pelvis, joints = standing_clip()
    glob = forward_kinematics(local, pelvis, BODY.offsets)[0].copy()
    turn = rot_z(np.radians(80.0))                                         # the left foot points 80 deg out
    glob[:, [J["L_Ankle"], J["L_Foot"]]] = turn @ glob[:, [J["L_Ankle"], J["L_Foot"]]]
    glob, joints = forward_kinematics(global_to_local(glob), pelvis, BODY.offsets)
    fwd = np.tile([0.0, -1.0, 0.0], (T, 1))
    glob = glob.copy()
    P._pivot_feet(glob, joints, fwd, BODY.rest_joints[J["L_Foot"], 2])
    _, after = forward_kinematics(global_to_local(glob), pelvis, BODY.offsets)
    d = after[:, J["L_Foot"], :2] - after[:, J["L_Ankle"], :2]
    rel = np.degrees(np.arctan2(-d[:, 0], -d[:, 1]))                      # 0 = along the heading (-Y)
    assert np.abs(rel).max() <= np.degrees(P.MAX_FOOT_YAW) + 0.5
    assert np.allclose(after[:, J["R_Foot"]], joints[:, J["R_Foot"]])    # the other foot was within range


def test_a_seated_hand_far_above_its_contact_is_released_but_not_a_standing_one() -> None:
    joints = standing_clip()[2].copy()
    contacts = np.array([joints[0, J["L_Hand"]] - [0.0, 0.0, 0.5], [np.nan] * 3])    # 0.5 m below the palm
    sit = np.zeros(T)
    sit[30:] = 1.0
    phase = np.ones((T, 2))                                   # ControlNet says contact all along
    w = P.contact_weights(joints, phase, contacts, sit)
    assert np.all(w[:30 - P.BLEND_FRAMES - P.SMOOTH_FRAMES, 0] == 1.0)       # reaching while standing: pinned
    assert np.all(w[30 + P.BLEND_FRAMES + P.SMOOTH_FRAMES:, 0] == 0.0)       # seated with the hand up: a style


@pytest.mark.parametrize("pelvis_moves", [True, False])
def test_a_foot_pulled_back_to_stand_up_is_planted_anew(pelvis_moves: bool) -> None:
    joints = standing_clip()[2].copy()
    slide = np.clip((np.arange(T) - 20) / 10, 0, 1) * 0.25          # the left foot slides 25 cm back
    joints[:, J["L_Foot"], 1] += slide
    if pelvis_moves:
        joints[:, 0, 2] += np.arange(T) * 0.02                       # rising at 0.6 m/s
    contact = np.ones((T, 2), bool)
    targets, w = P.foot_targets(joints, contact, BODY.rest_joints[J["L_Foot"], 2])
    first = targets[0, 0, :2]
    if pelvis_moves:
        assert np.allclose(targets[-1, 0, :2], joints[-1, J["L_Foot"], :2], atol=0.05)   # planted where it went
        assert w[:, 0].min() == 0.0                                 # briefly free in between
    else:
        assert np.allclose(targets[:, 0, :2], first) and np.all(w[:, 0] == 1.0)          # a still body keeps it


def test_two_pins_of_a_foot_a_short_step_apart_do_not_make_it_jump() -> None:
    """A foot planted, then swung 50 cm in 4 free frames and planted again (the networks' fast step
    in a turn): the locked ball moves at most twice the swing's own step per frame. The next pin's
    ease-in used to take the frames of the last one's ease-out, and the foot went 45 cm in one frame."""
    joints = standing_clip()[2].copy()
    swing = np.clip((np.arange(T) - 30) / 4, 0, 1) * 0.5
    joints[:, J["L_Foot"], 0] += swing
    contact = np.ones((T, 2), bool)
    contact[30:34, 0] = False
    targets, w = P.foot_targets(joints, contact, BODY.rest_joints[J["L_Foot"], 2])
    raw = joints[:, J["L_Foot"], :2]
    ball = raw + w[:, 0, None] * (targets[:, 0, :2] - raw)
    step = np.linalg.norm(np.diff(ball, axis=0), axis=-1)
    assert step.max() <= 2 * 0.5 / 4
    assert np.allclose(ball[:30], raw[0]) and np.allclose(ball[34:], raw[-1])      # planted on both sides


def _planted_max(joints: np.ndarray) -> float:
    """The fastest planted foot (cm/s) of a clip, planted as the motion report counts it."""
    from couch_addon.core.metrics import foot_skating
    from couch_addon.core.motion_quality import planted_feet

    return float(foot_skating(joints, planted_feet(joints, 30.0, BODY.height), 30.0).max() * 100)


def test_a_pin_covers_the_frames_its_foot_is_still_on_the_floor() -> None:
    """The networks' contact label turns on a few frames after the foot touches down (it needs a
    slow foot): the pin starts where the foot first rests on the floor, so the foot does not slide
    into it (a swing along the floor, faster than a planted foot, is not taken in: the short-step
    test below)."""
    joints = standing_clip()[2].copy()
    creep = np.clip((np.arange(T) - 20) / 10, 0, 1) * 0.07            # 7 cm at 21 cm/s, on the floor
    joints[:, J["L_Foot"], 1] -= creep
    contact = np.zeros((T, 2), bool)
    contact[30:, 0] = True                                            # the label comes on once it stops
    contact[:, 1] = True
    targets, w = P.foot_targets(joints, contact, BODY.rest_joints[J["L_Foot"], 2])
    assert np.all(w[20:, 0] == 1.0)                                   # pinned from the first frame on the floor
    assert np.allclose(targets[20:, 0, :2], joints[20, J["L_Foot"], :2])


def test_a_pin_does_not_grow_into_frames_where_it_was_let_go() -> None:
    """Frames `released` (a pin let go there because its shin went into the chair) stay free even
    where the foot is on the floor; without `released` the pin covers them."""
    joints = standing_clip()[2].copy()
    contact = np.zeros((T, 2), bool)
    contact[30:, 0] = True
    contact[:, 1] = True
    released = np.zeros((T, 2), bool)
    released[20:30, 0] = True
    floor = BODY.rest_joints[J["L_Foot"], 2]
    _, grown = P.foot_targets(joints, contact, floor)
    _, held = P.foot_targets(joints, contact, floor, released)
    assert np.all(grown[:, 0] == 1.0)                                 # on the floor all along: one pin
    assert held[20:30 - P.FOOT_BLEND, 0].max() == 0.0 and np.all(held[30:, 0] == 1.0)


@pytest.mark.parametrize("step", [True, False])
def test_a_foot_dragged_to_a_new_pin_takes_a_step(monkeypatch, step: bool) -> None:
    """Walking, the networks drag a foot 24 cm along the floor (0.5 cm up, 40 cm/s) with its contact
    label on: the pin lets go after REPLANT and the foot is planted anew. In between, the lock lifts
    it off the floor while it moves and lands it on the next spot, so no planted frame slides (the
    fastest planted foot, as the motion report counts it, under 1 cm/s; eased where the networks
    have it, `STEP_FRAMES` 0, over 15). A networks' swing higher than the step is kept."""
    if not step:
        monkeypatch.setattr(P, "STEP_FRAMES", 0)
    joints = standing_clip()[2].copy()
    foot_z = BODY.rest_joints[J["L_Foot"], 2]
    joints[:, 0, 1] -= np.arange(T) / 30.0                              # the pelvis walks at 1 m/s
    drag = np.clip((np.arange(T) - 10) / 18, 0, 1) * 0.24
    joints[:, [J["L_Ankle"], J["L_Foot"]], 1] -= drag[:, None]
    joints[10:28, J["L_Foot"], 2] += 0.005
    contact = np.ones((T, 2), bool)
    targets, w = P.foot_targets(joints, contact, foot_z)
    targets, w, stepping = _step(joints, targets, w, foot_z)
    ball = joints[:, J["L_Foot"]] + w[:, 0, None] * (targets[:, 0] - joints[:, J["L_Foot"]])
    out = joints.copy()
    out[:, J["L_Foot"]] = ball
    if step:
        assert stepping[:, 0].any() and not stepping[:, 1].any()
        moving = np.linalg.norm(np.diff(ball[:, :2], axis=0), axis=-1) > 0.002
        assert (ball[1:][moving, 2] > foot_z + 0.025).all()          # off the floor while it moves
        assert _planted_max(out) < 1.0
    else:
        assert _planted_max(out) > 15.0
    assert np.allclose(ball[:5, :2], joints[0, J["L_Foot"], :2])      # planted before and after
    assert np.allclose(ball[-5:, :2], joints[-1, J["L_Foot"], :2], atol=0.05)


def _two_left_pins(move: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The standing clip with the left foot pinned on the floor before frame 24 and from frame 30,
    `move` m forward (-Y) the second time, free in between: joints, targets, weights, foot height."""
    joints = standing_clip()[2].copy()
    foot_z = BODY.rest_joints[J["L_Foot"], 2]
    targets = joints[:, [J["L_Foot"], J["R_Foot"]]].copy()
    targets[..., 2] = foot_z
    targets[30:, 0, 1] -= move
    w = np.ones((T, 2))
    w[24:30, 0] = 0.0
    return joints, targets, w, foot_z


def _step(joints: np.ndarray, targets: np.ndarray, w: np.ndarray, foot_z: float
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return P._step_between_pins(joints, targets, w, np.tile([1.0, 0.0, 0.0], (T, 1)), foot_z)


def test_a_step_keeps_a_higher_swing_of_the_networks() -> None:
    """Where the networks lift the foot higher than the step would, the step keeps their height."""
    joints, targets, w, foot_z = _two_left_pins(0.2)
    joints[27, J["L_Foot"], 2] = foot_z + 0.12
    t, fw, stepping = _step(joints, targets, w, foot_z)
    assert np.all(stepping[24:30, 0]) and np.all(fw[24:30, 0] == 1.0)
    assert t[27, 0, 2] == pytest.approx(foot_z + 0.12)
    assert np.all(t[24:30, 0, 2] >= foot_z + P.STEP_LIFT[0] * 0.3)
    assert np.all(np.diff(t[23:31, 0, 1]) <= 1e-12)                     # from one spot to the next


def test_push_out_lifts_points_inside_a_surface_and_leaves_the_rest() -> None:
    """The lock never pins a palm inside the chair: points closer than the radius to a box's
    surface (or inside it) go out along the field's normal to exactly the radius."""
    from couch_addon.core.postprocess import push_out

    def box(p: np.ndarray) -> np.ndarray:          # signed distance to the box |x|, |y| < 0.3, 0 < z < 0.5
        q = np.abs(p - np.array([0.0, 0.0, 0.25])) - np.array([0.3, 0.3, 0.25])
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(-1), 0.0)

    pts = np.array([[0.0, 0.0, 0.47], [0.1, 0.0, 0.51], [0.0, 0.0, 0.7], [0.28, 0.0, 0.3]])
    out = push_out(pts, box, 0.02)
    assert box(out) == pytest.approx([0.02, 0.02, 0.2, 0.02], abs=2e-3)
    np.testing.assert_allclose(out[2], pts[2])                              # far enough: untouched
    np.testing.assert_allclose(out[0, :2], pts[0, :2], atol=1e-6)           # straight up off the top
    assert out[3, 0] == pytest.approx(0.32, abs=2e-3) and out[3, 2] == pytest.approx(0.3, abs=1e-6)   # out the side


def test_a_body_sunk_into_the_seat_is_lifted_onto_it_smoothly() -> None:
    """Issue 12 (post-processing; the raw figure is reported beside it): a seated body whose hips are
    4 cm inside a flat seat is raised until its pelvis and thigh capsules rest within SEAT_TOLERANCE,
    the lift eased in and out (no pop) and only where `seated` says so."""
    from couch_addon.core.metrics import capsule_samples

    local, pelvis, joints = standing_clip()
    pts, radii, names = capsule_samples(joints[:1], BODY.height)
    ids = [i for i, n in enumerate(names) if n in P.SEAT_CAPSULES]
    seat = float((pts[0, ids, :, 2] - radii[ids, None]).min()) + 0.04     # the lowest capsule 4 cm in

    def sdf(p: np.ndarray) -> np.ndarray:
        return p[..., 2] - seat                         # a flat seat top, solid below

    seated = np.zeros(T)
    seated[25:30] = 1.0
    lift = P.seat_lift(joints, BODY.height, sdf, seated)
    assert max(lift[0], lift[-1]) < 0.05 * lift.max()               # only around the seated frames
    raised = joints + np.outer(lift, [0.0, 0.0, 1.0])[:, None]
    pts, radii, names = capsule_samples(raised, BODY.height)
    depth = np.maximum(radii[None, ids, None] - sdf(pts[:, ids]), 0.0).max(axis=(1, 2))
    assert depth[25:30].max() <= P.SEAT_TOLERANCE + 1e-6
    assert 0.034 < lift[27] < 0.036
    assert np.abs(np.diff(lift)).max() <= lift.max() / P.SEAT_LIFT_FRAMES + 1e-9    # eased
    assert accelerations(raised[:, :1], 30.0).max() < 10.0


def box_sdf(centre: np.ndarray, half: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """The signed distance to a solid axis-aligned box (a stand-in chair part)."""
    def sdf(p: np.ndarray) -> np.ndarray:
        d = np.abs(p - centre) - half
        return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(-1), 0.0)
    return sdf


def seated_clip() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """T frames of a plain seated pose (thighs level, shanks down, feet on the floor, facing -Y)."""
    from couch_addon.core.skeleton import axis_angle_to_matrix

    joints, glob = standing_pose(BODY, np.zeros(2), 0.0)
    local = global_to_local(glob)
    for side in ("L", "R"):
        local[J[f"{side}_Hip"]] = axis_angle_to_matrix(np.array([-np.pi / 2, 0.0, 0.0])) @ local[J[f"{side}_Hip"]]
        local[J[f"{side}_Knee"]] = axis_angle_to_matrix(np.array([np.pi / 2, 0.0, 0.0])) @ local[J[f"{side}_Knee"]]
    feet = forward_kinematics(local, joints[0], BODY.offsets)[1][J["L_Foot"], 2]
    pelvis = joints[0] + [0.0, 0.0, BODY.rest_joints[J["L_Foot"], 2] - feet]
    joints = forward_kinematics(local, pelvis, BODY.offsets)[1]
    return np.repeat(local[None], T, 0), np.repeat(pelvis[None], T, 0), np.repeat(joints[None], T, 0)


def _lift_a_sunk_sitter(sunk: float, feet: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The plain seated pose `sunk` m into a box seat that ends 10 cm behind the knees, feet pinned
    (or as `feet` (T, 2) says), through the lock: (T,) thigh depth in the seat, locked joints, the
    pose's joints and pelvis."""
    from couch_addon.core.metrics import capsule_samples

    local, pelvis, joints = seated_clip()
    pts, radii, names = capsule_samples(joints[:1], BODY.height)
    ids = [i for i, n in enumerate(names) if n in P.SEAT_CAPSULES]
    seat_top = float((pts[0, ids, :, 2] - radii[ids, None]).min()) + sunk
    front = joints[0, J["L_Knee"], 1] + 0.10
    sdf = box_sdf(np.array([0.0, (front + 0.3) / 2, seat_top / 2]),                  # a solid box seat
                  np.array([0.25, (0.3 - front) / 2, seat_top / 2]))                   # from the floor
    seated = np.clip((np.arange(T) - 10) / 20.0, 0.0, 1.0)
    _, locked = P.lock_contacts(local, pelvis, BODY, np.full((2, 3), np.nan), np.zeros((T, 2)),
                                np.ones((T, 2), bool) if feet is None else feet, sdf=sdf, seated=seated)
    pts, _, _ = capsule_samples(locked, BODY.height)
    thighs = [i for i, n in enumerate(names) if n in {("L_Hip", "L_Knee"), ("R_Hip", "R_Knee")}]
    depth = np.maximum(radii[None, thighs, None] - sdf(pts[:, thighs]), 0.0).max(axis=(1, 2))
    return depth, locked, joints, pelvis


@pytest.mark.parametrize("push", [True, False])
def test_a_lower_back_inside_the_backrest_is_moved_out_of_it(monkeypatch, push: bool) -> None:
    """Seated with the lower back 3 cm inside a backrest (a wall behind the sitter, facing -Y): the
    body moves forward (only) until the lower back rests on it, eased; without the push
    (`back_push` returning nothing) it stays 2.5 cm in."""
    from couch_addon.core.metrics import capsule_samples

    if not push:
        monkeypatch.setattr(P, "back_push", lambda joints, *a: np.zeros((len(joints), 3)))
    local, pelvis, joints = seated_clip()
    pts, radii, names = capsule_samples(joints[:1], BODY.height)
    i = names.index(P.BACK)
    back = float((pts[0, i, :, 1] + radii[i]).max()) - 0.03          # the wall's front, 3 cm into the back
    sdf = box_sdf(np.array([0.0, back + 0.1, 0.6]), np.array([0.4, 0.1, 0.6]))
    seated = np.clip((np.arange(T) - 10) / 20.0, 0.0, 1.0)
    _, locked = P.lock_contacts(local, pelvis, BODY, np.full((2, 3), np.nan), np.zeros((T, 2)),
                                np.ones((T, 2), bool), sdf=sdf, seated=seated)
    pts, _, _ = capsule_samples(locked, BODY.height)
    depth = np.maximum(radii[i] - sdf(pts[:, i]), 0.0).max(-1)
    if push:
        assert depth[40:].max() < P.SEAT_TOLERANCE + 0.002
        moved = locked[:, 0] - joints[:, 0]
        assert np.all(moved[:, 1] <= 1e-9) and moved[:, 1].min() < -0.02   # forward, away from it
        assert np.abs(moved[:, [0, 2]]).max() < 1e-9                    # and only forward
        assert accelerations(locked[:, [J["Pelvis"]]], 30.0).max() < 10.0      # eased, no pop
    else:
        assert depth[40:].max() > 0.02


@pytest.mark.parametrize("toe_rest", [True, False])
def test_a_sitter_on_a_seat_too_high_for_its_legs_rests_on_its_toes(monkeypatch, toe_rest: bool) -> None:
    """Sunk 9 cm, the lifted sitter cannot keep its thighs on the seat and its pinned balls of the
    feet on the floor, even on tiptoe: the feet rise off the floor (at most TOE_REST, smoothly) by
    as much as it takes to keep the thighs out of the seat's front edge; without (TOE_REST 0) the
    thighs sink over 1 cm into it."""
    if not toe_rest:
        monkeypatch.setattr(P, "TOE_REST", 0.0)
    depth, locked, joints, _ = _lift_a_sunk_sitter(0.09)
    rise = locked[:, [J["L_Foot"], J["R_Foot"]], 2] - joints[:, [J["L_Foot"], J["R_Foot"]], 2]
    if toe_rest:
        assert depth[40:].max() < P.SEAT_TOLERANCE + 0.005
        assert 0.005 < rise.max() <= P.TOE_REST + 1e-6
        assert accelerations(locked[:, [J["L_Foot"], J["R_Foot"]]], 30.0).max() < 10.0   # eased, no pop
    else:
        assert depth[40:].max() > 0.01
        assert rise.max() < 1e-3


@pytest.mark.parametrize("min_length", [True, False])
def test_a_contact_label_dropping_out_is_no_step(monkeypatch, min_length: bool) -> None:
    """Two pins 5 mm apart with 6 free frames between them (the label dropping out, not a step):
    the foot is bridged on the floor, no hop on the spot (with STEP_MIN_LENGTH 0 it hops 3 cm)."""
    if not min_length:
        monkeypatch.setattr(P, "STEP_MIN_LENGTH", 0.0)
    joints, targets, w, foot_z = _two_left_pins(0.005)
    t, fw, stepping = _step(joints, targets, w, foot_z)
    assert np.all(stepping[24:30, 0])
    assert np.allclose(t[:, 0, 2], foot_z) if min_length else t[:, 0, 2].max() > foot_z + 0.02


@pytest.mark.parametrize("tiptoe", [True, False])
def test_a_lifted_sitter_rises_onto_the_balls_of_its_pinned_feet(monkeypatch, tiptoe: bool) -> None:
    """The seat lift raises a body sunk 4 cm into a seat; its feet stay pinned on the floor. Pointing
    the feet down (heel up) keeps the knees where the pose has them, so the thighs rest on the seat;
    with the feet kept flat (MAX_TIPTOE 0 and no toe rest, the old lock) the legs reach down and
    the thighs go back into it."""
    if not tiptoe:
        monkeypatch.setattr(P, "MAX_TIPTOE", 0.0)
        monkeypatch.setattr(P, "TOE_REST", 0.0)
    depth, locked, joints, pelvis = _lift_a_sunk_sitter(0.04)
    assert locked[40:, 0, 2].min() > pelvis[0, 2] + 0.03                            # the body was lifted
    if tiptoe:
        balls = locked[:, [J["L_Foot"], J["R_Foot"]]] - joints[:, [J["L_Foot"], J["R_Foot"]]]
        assert np.abs(balls[..., :2]).max() < 0.01                                  # pinned throughout,
        assert -1e-6 < balls[..., 2].min() and balls[..., 2].max() <= P.TOE_REST    # at most on its toes
        assert depth[40:].max() < P.SEAT_TOLERANCE + 0.005
        heel_up = locked[40:, [J["L_Ankle"], J["R_Ankle"]], 2] - joints[40:, [J["L_Ankle"], J["R_Ankle"]], 2]
        assert heel_up.min() > 0.02
        assert accelerations(locked[:, [J["L_Ankle"], J["R_Ankle"]]], 30.0).max() < 10.0   # eased, no pop
    else:
        assert depth[40:].max() > 0.015                                # 1.9 cm here; 0 with the heels up


def test_a_foot_pulled_back_while_sitting_down_is_pinned_where_it_sits() -> None:
    """The networks pull a foot 10 cm back under the seat as the hips go down; its pin follows as
    the weight goes onto the seat and then stays put (it used to stay where the foot landed)."""
    _, _, joints = standing_clip()
    joints = joints.copy()
    back = np.clip((np.arange(T) - 15) / 10.0, 0.0, 1.0) * 0.10    # frames 15-25
    joints[:, J["L_Foot"], 1] += back
    floor = BODY.rest_joints[J["L_Foot"], 2]
    targets, weights = P.foot_targets(joints, np.ones((T, 2), bool), floor)
    assert np.abs(targets[40:, 0, 1] - joints[0, J["L_Foot"], 1]).max() < 1e-9      # still: pinned where it landed
    seated = np.clip((np.arange(T) - 10) / 20.0, 0.0, 1.0)         # the weight on the seat, frames 10-30
    moved = P._seat_the_feet(joints, targets, weights, seated)
    assert np.abs(moved[30:, 0, :2] - joints[-1, J["L_Foot"], :2]).max() < 1e-9     # seated: where the pose sits
    assert np.abs(moved[:10] - targets[:10]).max() == 0.0                          # standing: unchanged
    assert np.abs(np.diff(moved[:, 0, 1])).max() < 0.01                           # a slide, no jump
    np.testing.assert_array_equal(moved[:, 1], targets[:, 1])                       # the other foot did not move


def shins_into_seat_front(feet_pinned: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The standing body moving 4 cm forward (frames 15-35) towards a seat's front (0.15-0.45 m up,
    toe room below) that starts touching its shins: the locked joints, the raw joints, and the
    deeper lower leg's depth in the seat per frame."""
    local, pelvis, joints = standing_clip()
    r = 0.030 * BODY.height                                       # the shin capsule (skeleton.CAPSULES)
    front = joints[0, [J["L_Knee"], J["R_Knee"], J["L_Ankle"], J["R_Ankle"]], 1].min() - r    # facing -Y
    pelvis = pelvis.copy()
    pelvis[:, 1] -= np.clip((np.arange(T) - 15) / 20.0, 0.0, 1.0) * 0.04
    sdf = box_sdf(np.array([0.0, front - 0.2, 0.3]), np.array([0.4, 0.2, 0.15]))
    _, locked = P.lock_contacts(local, pelvis, BODY, np.full((2, 3), np.nan), np.zeros((T, 2)),
                                np.full((T, 2), feet_pinned), sdf=sdf)
    depth = np.max([P._lower_leg_depth(locked, leg, BODY.height, sdf)[0] for leg in P.LEGS], axis=0)
    return locked, joints, depth


@pytest.mark.parametrize("push", [True, False])
def test_a_free_foot_whose_shin_walks_into_the_chair_is_moved_out(monkeypatch, push: bool) -> None:
    """The body walks its shins 3.4 cm into a seat's front with no foot pinned (the
    networks' own steps): the lock moves the feet out so the shin and foot capsules stay outside,
    eased (no pop); left alone (the function a no-op) they go in."""
    if not push:
        monkeypatch.setattr(P, "_free_feet_out_of_chair", lambda *args: None)
    locked, joints, depth = shins_into_seat_front(feet_pinned=False)
    if push:
        assert depth.max() < 0.005
        feet = locked[:, [J["L_Foot"], J["R_Foot"]]]
        assert np.abs(feet[:, :, 2] - joints[:, [J["L_Foot"], J["R_Foot"]], 2]).max() < 0.01   # still on the floor
        assert accelerations(feet, 30.0).max() < 10.0
    else:
        assert depth.max() > 0.03


@pytest.mark.parametrize("release", [True, False])
def test_a_pin_that_would_put_its_shin_into_the_chair_lets_go(monkeypatch, release: bool) -> None:
    """As the body moves 4 cm towards a seat's front over feet pinned where they landed, the shins
    would go into it; the pins let go there (the feet re-planted, then moved out with the free
    feet), so the shin and foot capsules stay outside. Without the release they go in."""
    if not release:
        monkeypatch.setattr(P, "PIN_INTO_CHAIR", np.inf)
    locked, _, depth = shins_into_seat_front(feet_pinned=True)
    if release:
        assert depth.max() < 0.005
        assert accelerations(locked[:, [J["L_Foot"], J["R_Foot"]]], 30.0).max() < 15.0
    else:
        assert depth.max() > 0.02
