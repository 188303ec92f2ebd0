"""The batched rollout: N scenes advanced together give each scene the motion a single rollout
gives it (contacts on some scenes and none on others, one hand, a stand-up, other bodies, starts
and lengths); the row-exact networks and the faster FK / 6D conversions it relies on; the
variants' post-processing and their contact sheet."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from couch_addon.core.batched_rollout import rollout_batch, synthesize_variants
from couch_addon.core.contact_sheet import contact_sheet
from couch_addon.core.mesh_field import MeshField
from couch_addon.core.nets import load_models
from couch_addon.core.procedural_chairs import catalogue, chair_to_world
from couch_addon.core.rollout import make_scene, rollout, rollout_reference, synthesize
from couch_addon.core.skeleton import (
    PELVIS_SEAT_CLEARANCE_FRACTION,
    _sixd_to_matrix_reference,
    axis_angle_to_matrix,
    forward_kinematics,
    joint_positions,
    make_body,
    sixd_to_matrix,
)


@pytest.fixture(scope="module")
def setup(tiny_model_file: Path):
    models = load_models(tiny_model_file)
    chair = catalogue("heldout")[0]
    v, f, _ = chair.mesh()
    field = MeshField(v, f)
    pose = np.array([1.5, -0.5, 0.0, 0.7])
    body = make_body(1.75)
    goal = chair_to_world(np.array([[0.0, 0.05, chair.seat_top + PELVIS_SEAT_CLEARANCE_FRACTION * body.height]]),
                          pose)[0]
    both = chair_to_world(np.array([[0.24, -0.05, chair.seat_top], [-0.24, -0.05, chair.seat_top]]), pose)
    return models, field, pose, body, goal, both


def _start(pose: np.ndarray, x: float, y: float) -> np.ndarray:
    return chair_to_world(np.array([[x, y, 0.0]]), pose)[0, :2]


def test_batch_gives_every_scene_its_single_rollout(setup) -> None:
    models, field, pose, body, goal, both = setup
    one_hand = both.copy()
    one_hand[1] = np.nan
    scenes = [make_scene(field, pose, goal, both), make_scene(field, pose, goal, None),
              make_scene(field, pose, goal, one_hand), make_scene(field, pose, goal, both)]
    bodies = [body, make_body(1.6), body, make_body(1.85, build=1.1)]
    starts = [_start(pose, 0.4, -3.0), _start(pose, -1.5, -2.0), _start(pose, 1.0, 2.5), _start(pose, 0.2, -2.2)]
    yaws = [2.0, 0.5, -1.0, 2.5]
    frames = [260, 230, 300, 330]
    stand = [False, False, False, True]
    batch = rollout_batch(models, bodies, scenes, starts, yaws, frames, stand)
    worst = 0.0
    for k in range(4):
        ref = rollout_reference(models, bodies[k], scenes[k], starts[k], yaws[k], frames[k], stand[k])
        assert batch[k]["joints"].shape == (frames[k], 24, 3)
        np.testing.assert_array_equal(batch[k]["events"], ref["events"])
        np.testing.assert_array_equal(batch[k]["sitting"], ref["sitting"])
        for key in ("joints", "glob_rot", "local_rot", "root", "yaw", "phase", "hand_phase", "labels"):
            err = float(np.abs(batch[k][key].astype(float) - ref[key].astype(float)).max())
            assert err < 1e-6, (k, key, err)
            if key == "joints":
                worst = max(worst, err)
    print(f"batched vs single rollouts, max joint error {worst:.2e} m")
    # The scenes really differ: the stand-up ends standing, the contact scene's palms differ from the no-contact one's.
    assert batch[3]["events"][2] > 0 and batch[0]["events"][2] == -1
    assert batch[3]["joints"][-1, 0, 2] > batch[0]["joints"][-1, 0, 2] + 0.2
    assert np.abs(batch[0]["hand_phase"]).max() > 0 and np.abs(batch[1]["hand_phase"]).max() == 0


def test_rollout_is_the_batch_of_one_and_matches_the_reference(setup) -> None:
    models, field, pose, body, goal, both = setup
    one_hand = both.copy()
    one_hand[0] = np.nan                        # a single scene driving one hand: _anchor's own path
    start = _start(pose, -0.3, 3.0)             # behind the chair: around it first
    for contacts in (both, one_hand):
        scene = make_scene(field, pose, goal, contacts)
        fast = rollout(models, body, scene, start, 0.3, 240)
        ref = rollout_reference(models, body, scene, start, 0.3, 240)
        assert np.abs(fast["hand_phase"]).max() > 0          # ControlNet drove a hand
        for key, v in ref.items():
            assert np.abs(np.asarray(fast[key], float) - np.asarray(v, float)).max() <= 1e-9, key


def test_synthesize_variants_post_process_each_clip_as_synthesize(setup) -> None:
    models, field, pose, body, goal, both = setup
    scenes = [make_scene(field, pose, goal, both), make_scene(field, pose, goal, None)]
    starts = np.stack([_start(pose, 0.4, -3.0), _start(pose, -0.6, -3.0)])
    motions = synthesize_variants(models, body, scenes, starts, 2.0, seconds=7.0, styles=["idle", "network"])
    for m, sc, st, style in zip(motions, scenes, starts, ["idle", "network"], strict=True):
        alone = synthesize(models, body, sc, st, 2.0, seconds=7.0, style=style)
        assert m.frames == alone.frames == 210
        assert np.abs(m.joints - alone.joints).max() < 1e-6
        assert np.abs(m.local_rot - alone.local_rot).max() < 1e-6
    assert np.abs(motions[0].joints - motions[1].joints).max() > 0.05
    with pytest.raises(ValueError, match="seated style"):
        synthesize_variants(models, body, scenes, starts, 2.0, seconds=1.0, styles="handstand")


def test_networks_are_row_exact_and_conversions_unchanged(setup) -> None:
    models = setup[0]
    p, c = models.posenet, models.controlnet
    rng = np.random.default_rng(0)
    x = (p.norm.x_mean + rng.normal(size=(9, p.input_size)) / p.norm.x_inv_std).astype(np.float32)
    batch = p(x)
    assert all(np.array_equal(batch[k], p(x[k])) for k in range(9))
    # The sensors' encoding computed apart (the rollout encodes many frames at once, in chunks of
    # ROWS_BY_GEMV rows) gives the same outputs.
    many = np.concatenate([x] * 5)                                        # 45 rows: two chunks
    code = p.encode_scene(many)
    assert np.array_equal(p(many[:9], scene=code[:9]), batch)
    assert all(np.array_equal(p(many[k], scene=code[k]), batch[k % 9]) for k in (0, 40, 44))
    # The rollout's entry points: the sensors' columns alone, and X without its sensors' part.
    assert np.array_equal(p.encode_sensors(many[:, p.i_slice.start:]), code)
    assert np.array_equal(p.forward_rest(x[:, :p.rest_size].astype(np.float64), code[:9]), batch)
    xc = rng.normal(size=(5, c.input_size)).astype(np.float32)
    yc, _ = c.step(xc, c.init_state(5))
    assert all(np.array_equal(yc[k], c.step(xc[k], c.init_state(1))[0]) for k in range(5))
    d6 = rng.normal(size=(200, 22, 6))
    d6[0, 0, :3] = 0.0                           # both fallbacks
    d6[1, 1, 3:] = 2.0 * d6[1, 1, :3]
    np.testing.assert_array_equal(sixd_to_matrix(d6), _sixd_to_matrix_reference(d6))
    local = axis_angle_to_matrix(rng.normal(size=(3, 24, 3)) * 0.6)
    off = np.repeat(make_body(1.7).offsets[None], 3, 0)
    g0, p0 = forward_kinematics(local, np.ones((3, 3)), off)
    np.testing.assert_array_equal(joint_positions(g0, np.ones((3, 3)), off), p0)    # FK's positions from its rotations


def test_contact_sheet_draws_one_cell_per_take(setup) -> None:
    models, field, pose, body, goal, both = setup
    scenes = [make_scene(field, pose, goal, c) for c in (both, None, both)]
    starts = np.stack([_start(pose, 0.4, -3.0), _start(pose, -0.6, -3.0), _start(pose, 1.4, -2.0)])
    motions = synthesize_variants(models, body, scenes, starts, 2.0, seconds=8.0, contact_lock=False)
    img = contact_sheet(motions, pose, field.vertices, field.faces, cell=128)
    assert img.shape == (256, 256, 4)
    cells = [img[(k // 2) * 128:(k // 2 + 1) * 128, (k % 2) * 128:(k % 2 + 1) * 128, :3] for k in range(4)]
    red = [int(((c[..., 0] > 0.8) & (c[..., 1] < 0.2)).sum()) for c in cells]
    blue = [int(((c[..., 2] > 0.5) & (c[..., 0] < 0.2)).sum()) for c in cells]
    assert red[0] > 20 and red[1] == 0 and red[2] > 20          # contacts only where the take has them
    assert min(blue[:3]) > 50 and blue[3] == 0                  # a body in every take's cell, none in the spare
    assert np.abs(cells[0] - cells[2]).max() > 0.5              # other starts: other walks in the insets
