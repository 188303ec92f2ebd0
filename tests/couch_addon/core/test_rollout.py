"""The rollout with the shipped networks: it walks up along the planned track, sits on the goal,
stands up when asked, reaches the contacts with the lock, stays finite and rigid."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from couch_addon.core import features as F
from couch_addon.core.mesh_field import MeshField
from couch_addon.core.metrics import bone_length_spread, contact_distances
from couch_addon.core.nets import load_models
from couch_addon.core.postprocess import palm_targets
from couch_addon.core.procedural_chairs import catalogue, chair_to_world, world_to_chair
from couch_addon.core.rollout import make_scene, plan_track, rollout, sample_contacts, synthesize
from couch_addon.core.skeleton import PELVIS_SEAT_CLEARANCE_FRACTION, make_body, yaw_of_direction
from model_export.evaluation.stress import stress

WEIGHTS = Path(__file__).resolve().parents[3] / "couch_addon" / "weights" / "couch_models.npz"


@pytest.fixture(scope="module")
def models():
    return load_models(WEIGHTS)


@pytest.fixture(scope="module")
def chair_scene():
    chair = catalogue("heldout")[0]
    v, f, _ = chair.mesh()
    field = MeshField(v, f)
    body = make_body(1.75)
    pose = np.array([1.5, -0.5, 0.0, 0.7])       # the chair anywhere in the world
    goal = chair_to_world(np.array([[0.0, 0.05, chair.seat_top + PELVIS_SEAT_CLEARANCE_FRACTION * body.height]]),
                          pose)[0]
    return chair, field, body, pose, goal


def _start(pose: np.ndarray, local_xy: tuple[float, float]) -> np.ndarray:
    return chair_to_world(np.array([[*local_xy, 0.0]]), pose)[0, :2]


def test_walks_around_the_chair_and_sits_on_the_goal(models, chair_scene) -> None:
    chair, field, body, pose, goal = chair_scene
    start = _start(pose, (-0.3, 3.0))     # behind the chair: it must walk around it
    out = rollout(models, body, make_scene(field, pose, goal), start, float(yaw_of_direction(goal[:2] - start)), 420)
    joints = out["joints"]
    assert np.isfinite(joints).all()
    assert bone_length_spread(joints) < 1e-6          # FK on the body's own bones
    # The root never enters the chair's footprint on its way (it goes round, then backs onto the seat).
    sit0, seated = out["events"][:2]
    local_root = world_to_chair(out["root"][:sit0], pose)
    lo, hi = chair.bounds()[:, :2]
    inside = np.all((local_root[:, :2] > lo) & (local_root[:, :2] < hi), axis=1)
    assert not inside.any()
    speed = np.linalg.norm(np.diff(out["root"][:, :2], axis=0), axis=-1) * F.FPS
    assert speed.max() < 1.6                            # walking pace, no jumps
    # Seated on the goal a second after the sit-down: pelvis within 2 cm on the ground, 6 cm in height.
    seat = joints[seated + 30:, 0]
    assert np.linalg.norm(seat[:, :2] - goal[:2], axis=-1).max() < 0.02
    assert np.abs(seat[:, 2] - goal[2]).max() < 0.06
    assert out["phase"][seated:].min() > 0.99
    # Standing and walking, the feet are on the floor (grounding): the lower foot within 1 cm.
    sole = joints[:sit0 - 1, [10, 11], 2].min(1)     # output k is frame k + 1
    assert np.abs(sole - body.rest_joints[10, 2]).max() < 0.01


def test_stands_up_and_walks_away(models, chair_scene) -> None:
    chair, field, body, pose, goal = chair_scene
    start = _start(pose, (0.4, -3.0))
    out = rollout(models, body, make_scene(field, pose, goal), start, float(yaw_of_direction(goal[:2] - start)), 540,
                  stand_up=True)
    sit0, seated, stand0, stood = out["events"]
    assert sit0 < seated < stand0 < stood < 540
    pelvis = out["joints"][:, 0]
    assert abs(pelvis[seated + 30, 2] - goal[2]) < 0.06
    assert pelvis[-1, 2] > goal[2] + 0.3                   # standing again
    assert np.linalg.norm(pelvis[-1, :2] - goal[:2]) > 1.5   # and walked away
    assert out["phase"][stood + 1:].max() < 1.0


def test_start_inside_the_chair_is_refused(models, chair_scene) -> None:
    chair, field, body, pose, goal = chair_scene
    with pytest.raises(ValueError, match="inside the chair"):
        plan_track(make_scene(field, pose, goal), body, _start(pose, (0.0, 0.0)), 0.0, 100)


def test_contact_lock_pins_palms_and_feet(models, chair_scene) -> None:
    chair, field, body, pose, goal = chair_scene
    contacts = sample_contacts(models, field, pose, 6, seed=4)
    both = contacts[~np.isnan(contacts).any(axis=(1, 2))]
    assert len(both), "ContactNet proposed no two-hand sample in 6"
    scene = make_scene(field, pose, goal, both[0])
    start = _start(pose, (0.4, -3.0))
    calls = []
    kw = {"seconds": 12.0, "progress": calls.append}
    raw = synthesize(models, body, scene, start, float(yaw_of_direction(goal[:2] - start)), contact_lock=False, **kw)
    locked = synthesize(models, body, scene, start, float(yaw_of_direction(goal[:2] - start)), **kw)
    assert calls[-1] == 1.0 and len(calls) >= 12
    assert raw.frames == locked.frames == 360
    # The palms rest on the contacts: a palm radius off the surface (palm_targets), within 1 cm.
    target = palm_targets(both[0], body.height)
    d_raw, d_lock = contact_distances(raw.joints, target), contact_distances(locked.joints, target)
    assert np.all(d_lock < 0.01) and np.all(d_lock <= d_raw + 1e-9)
    assert bone_length_spread(locked.joints) < 1e-6
    # The pelvis is untouched (the lock turns limbs, and the trunk at Spine1 for far contacts) but
    # for the seat lift (issue 12), which only raises it, and only while sitting.
    lift = locked.joints[:, [0, 3]] - raw.joints[:, [0, 3]]
    assert np.allclose(lift[..., :2], 0.0) and lift[..., 2].min() > -1e-9 and lift[..., 2].max() < 0.10
    assert np.allclose(lift[..., 2], lift[:, :1, 2])
    assert np.allclose(lift[:locked.events[0]], 0.0)                    # none before the sit-down
    assert np.allclose(raw.joints[:90, 15], locked.joints[:90, 15])        # no lean while walking up
    # Feet that the network labels in contact do not slide once locked.
    feet = locked.joints[:, [10, 11], :2]
    step = np.linalg.norm(np.diff(feet, axis=0), axis=-1) * F.FPS
    raw_step = np.linalg.norm(np.diff(raw.joints[:, [10, 11], :2], axis=0), axis=-1) * F.FPS
    assert step.mean() < raw_step.mean()


def test_sample_contacts_is_seeded_and_on_the_chair(models, chair_scene) -> None:
    chair, field, body, pose, goal = chair_scene
    a, b = sample_contacts(models, field, pose, 8, seed=1), sample_contacts(models, field, pose, 8, seed=1)
    c = sample_contacts(models, field, pose, 8, seed=2)
    assert np.array_equal(a, b, equal_nan=True) and not np.array_equal(a, c, equal_nan=True)
    pts = a[~np.isnan(a[..., 0])]
    assert len(pts) >= 4
    dist = np.abs(field.signed_distance(world_to_chair(pts, pose)))
    assert np.median(dist) < 0.05


def test_random_scenes_stay_finite() -> None:
    res = stress(scenes=6, seconds=4.0, seed=3)
    assert res["failed"] == 0 and res["nonfinite"] == 0


def test_seated_styles_change_only_the_seated_pose(models, chair_scene) -> None:
    chair, field, body, pose, goal = chair_scene
    scene = make_scene(field, pose, goal)
    start = _start(pose, (0.4, -3.0))
    yaw = float(yaw_of_direction(goal[:2] - start))
    runs = {s: synthesize(models, body, scene, start, yaw, seconds=9.0, style=s)
            for s in ("network", "idle", "lean_back", "chin_on_hand")}
    sit_start, seated = int(runs["idle"].events[0]), int(runs["idle"].events[1])
    for s, m in runs.items():
        # The same approach (walk, turn, backing up): the style's seated feet no longer move the foot
        # pins the lock shares with the approach (they did, by up to 1.9 cm at a knee).
        assert np.allclose(m.joints[:sit_start], runs["network"].joints[:sit_start]), s
        # During the sit-down only the seat lift differs (it reads the styled thighs and eases in
        # ahead of them): the pelvis on the same track, at most a few millimetres higher or lower
        # (session 6: 1.2 mm; session 7's PoseNet: 6.4 mm for lean_back, in the last frames before seated).
        pel, ref = m.joints[:seated, 0], runs["network"].joints[:seated, 0]
        assert np.allclose(pel[:, :2], ref[:, :2]) and np.abs(pel[:, 2] - ref[:, 2]).max() < 0.01, s
        assert abs(m.joints[-1, 0, 2] - goal[2]) < 0.06, s                                # still seated
    last = {s: m.joints[-1] for s, m in runs.items()}
    # Leaning back brings the neck back (towards the backrest: +Y in the chair frame), chin on
    # hand brings the left palm up to the head.
    neck = {s: world_to_chair(j[[12]], pose)[0] for s, j in last.items()}
    assert neck["lean_back"][1] > neck["idle"][1] + 0.02
    assert np.linalg.norm(last["chin_on_hand"][22] - last["chin_on_hand"][15]) < \
        np.linalg.norm(last["idle"][22] - last["idle"][15]) - 0.1
    # Styled, both seated feet are planted on the floor.
    assert np.abs(last["idle"][[10, 11], 2] - body.rest_joints[10, 2]).max() < 0.01
    with pytest.raises(ValueError, match="seated style"):
        synthesize(models, body, scene, start, yaw, seconds=1.0, style="handstand")


def test_the_raw_palm_follows_its_contact(models, chair_scene) -> None:
    """The paper's central claim, on the raw networks (no lock): moving a contact 10 cm along the
    seat moves the palm's closest approach with it (at least 7 cm), and the palm gets near it."""
    chair, field, body, pose, goal = chair_scene
    start = _start(pose, (0.6, -2.5))
    ext = chair.seat_extent()
    base = np.array([ext[1, 0] - 0.06, ext[0, 1] + 0.12, chair.seat_top])   # the sitter's left, on the seat
    closest = []
    for dx in (0.0, -0.10):
        contact = chair_to_world((base + [0.0, dx, 0.0])[None], pose)[0]
        scene = make_scene(field, pose, goal, np.stack([contact, [np.nan] * 3]))
        out = rollout(models, body, scene, start, float(yaw_of_direction(goal[:2] - start)), 330)
        palm = out["joints"][:, 22]
        closest.append((palm[np.argmin(np.linalg.norm(palm - contact, axis=-1))], contact))
    (p0, c0), (p1, c1) = closest
    shift = c1 - c0
    moved = float((p1 - p0) @ shift / np.linalg.norm(shift))
    assert moved > 0.07, f"the palm moved {moved * 100:.1f} cm for a 10 cm shift of its contact"
    assert np.linalg.norm(p1 - c1) < 0.08 and np.linalg.norm(p0 - c0) < 0.08


def test_transitions_have_no_pops_and_the_sit_phase_never_jumps(models, chair_scene) -> None:
    """Issue 12: the walk cycle fades into the pause, the sit phase starts from 0 and moves no faster
    than the capture's fastest transitions, and the stand-up is labelled and timed as the capture's,
    so the body core never pops at the sit-down or the stand-up (before: 47-237 m/s² there)."""
    from couch_addon.core.motion_quality import accelerations
    from couch_addon.core.rollout import SIT_FASTEST_SECONDS, SIT_PAUSE, STAND_FASTEST_SECONDS, sit_phase

    chair, field, body, pose, goal = chair_scene
    start = _start(pose, (0.4, -3.0))
    out = rollout(models, body, make_scene(field, pose, goal), start, float(yaw_of_direction(goal[:2] - start)), 480,
                  stand_up=True)
    sit0, seated, stand0, stood = out["events"]
    ph = sit_phase(out)
    step = np.diff(ph)
    assert step.max() <= 1.0 / (SIT_FASTEST_SECONDS * F.FPS) + 1e-9
    assert -step.min() <= 1.0 / (STAND_FASTEST_SECONDS * F.FPS) + 1e-9
    assert np.all(out["phase"][sit0 - SIT_PAUSE:sit0 - 1] == 0.0)      # output k is frame k + 1: the pause
    core = [0, 3, 6, 9, 12, 15, 16, 17]
    acc = accelerations(out["joints"], F.FPS)[:, core].max(1)
    for event in (sit0, stand0):
        window = acc[event - 15:event + 25]
        assert window.max() < 30.0, (event, window.round(0))
    # The stand-up is still the sit action until stood (the capture's labels), the pelvis rising
    # over at least 0.3 s (it rose in 0.2 s when the rise frames were labelled walking).
    from couch_addon.core.motion_quality import transitions

    ups = transitions(out["joints"][:, 0, 2], F.FPS)["stand_up"]
    assert len(ups) == 1 and (ups[0][1] - ups[0][0]) / F.FPS >= 0.3


def test_the_stand_up_track_follows_the_capture(chair_scene) -> None:
    """The root stays on the seat while the trunk leans forward, then moves over the feet; the
    track labels the rise as sitting until stood (what the capture's labels do)."""
    from couch_addon.core.rollout import STAND_ROOT_START

    chair, field, body, pose, goal = chair_scene
    tr = plan_track(make_scene(field, pose, goal), body, _start(pose, (0.4, -3.0)), 0.0, 500, stand_up=True)
    a, b = tr.stand_start, tr.stood
    still = np.linalg.norm(tr.xy[a:a + STAND_ROOT_START - 1] - tr.xy[a - 1], axis=-1)
    assert still.max() < 1e-9
    assert np.linalg.norm(tr.xy[b] - tr.xy[a - 1]) > 0.3
    assert tr.action[a:b - 6, 2].min() > 0.99            # sit (the 11-frame label smoothing at the end)


def test_a_bake_too_short_to_sit_says_how_long_it_must_be(models, chair_scene) -> None:
    """A 4 s bake from 3 m ends standing: `seconds_to_sit` gives the length that sits, and a bake of
    that length is seated at its end (the operator's warning quotes this figure)."""
    chair, field, body, pose, goal = chair_scene
    start = _start(pose, (0.4, -3.0))
    scene = make_scene(field, pose, goal)
    yaw = float(yaw_of_direction(goal[:2] - start))
    short = synthesize(models, body, scene, start, yaw, seconds=4.0, contact_lock=False)
    need = short.seconds_to_sit()
    assert need is not None and 5.0 < need < 12.0
    assert short.pelvis[-1, 2] > goal[2] + 0.25                              # still standing
    full = synthesize(models, body, scene, start, yaw, seconds=float(np.ceil(need)), contact_lock=False)
    assert full.seconds_to_sit() is None
    assert abs(full.pelvis[-1, 2] - goal[2]) < 0.06                          # seated at the end


def test_a_start_exactly_in_front_turns_the_same_way_every_time(chair_scene) -> None:
    """Issue 12: straight in front of the seat the final turn is a half turn either way; the track
    must not flip between +180 and -180 degrees on rounding (nudged starts included)."""
    chair, field, body, pose, goal = chair_scene
    scene = make_scene(field, pose, goal)
    turns = []
    for dx in (0.0, 1e-9, -1e-9, 1e-6, -1e-6):
        start = _start(pose, (dx, -3.0))
        tr = plan_track(scene, body, start, float(yaw_of_direction(goal[:2] - start)), 300)
        yaw = np.unwrap(tr.yaw)                       # the track holds 0 and 2 pi alike once seated
        turns.append(float(yaw[tr.sit_start] - yaw[0]))
    assert abs(abs(turns[0]) - np.pi) < 0.05
    assert np.ptp(turns) < 1e-4 and min(turns) > 0, turns           # counter-clockwise, every time
