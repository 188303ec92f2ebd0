"""PoseNet's rollout fine-tune with ControlNet in the loop (issue 11): the torch ControlNet step is
the run time's, and the fine-tune trains and exports on tiny data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from couch_addon.core import features as F
from couch_addon.core.nets import load_models
from couch_addon.core.rollout import PIVOT_FRAME, Scene, State, controlnet_step
from couch_addon.core.skeleton import JOINT_INDEX, rot_z
from model_export.training import scheduled as S
from model_export.training.export import load_networks


def test_the_loop_controlnet_step_is_the_run_times(tiny_model_file: Path) -> None:
    """Same palm, contact, phase history and previous plan: the training loop's ControlNet step
    gives the plan `rollout.controlnet_step` gives (line and phase-window layout, masking, state)."""
    rng = np.random.default_rng(0)
    models = load_models(tiny_model_file)
    nets, norm = load_networks(tiny_model_file)
    yaw, root = 0.7, np.array([0.3, -1.2, 0.0])
    joints = rng.normal(0, 0.3, (24, 3)) + [0.0, 0.0, 0.9]
    contacts = np.array([[0.2, -0.9, 0.5], [0.6, -1.0, 0.45]])
    history = [rng.uniform(0, 1, 2) for _ in range(PIVOT_FRAME + 1)]
    for active in (np.array([True, True]), np.array([False, True])):
        prev = rng.normal(0, 0.2, 56)
        prev[42:] = rng.uniform(0, 1, 14)
        for h in np.flatnonzero(~active):                     # the run time's plans are masked
            prev[h * 21:(h + 1) * 21] = 0.0
            prev[42 + h * 7:42 + (h + 1) * 7] = 0.0
        st = State(joints, np.tile(np.eye(3), (22, 1, 1)), joints, root, yaw)
        st.history_hand_phase, st.control = list(history), prev.copy()
        scene = Scene(None, np.zeros(4), np.zeros((2, 3)), np.zeros(3), 0.0, contacts)    # type: ignore[arg-type]
        # Two steps: the second from the LSTM state the first left.
        want = []
        for _ in range(2):
            st = controlnet_step(models, st, scene, active)
            want.append(st.control.copy())
        loss = S.ControlLoopLoss(norm, 2, 1.0, nets["controlnet"])
        to_root = rot_z(yaw)
        hands = joints[[JOINT_INDEX["L_Hand"], JOINT_INDEX["R_Hand"]]]
        palm = torch.tensor(((hands - root) @ to_root)[None], dtype=torch.float32)
        contact = torch.tensor(((contacts - root) @ to_root)[None], dtype=torch.float32)
        mem = {"state": None, "history": torch.tensor(np.array(history)[None], dtype=torch.float32),
               "plan": torch.tensor(prev[None], dtype=torch.float32), "started": torch.ones(1, dtype=torch.bool)}
        on = torch.tensor(active[None], dtype=torch.float32)
        for w in want:
            got = loss.controlnet_step(palm, contact, on, mem)
            np.testing.assert_allclose(got[0].numpy(), w, atol=2e-4)
        assert np.abs(want[1] - want[0]).max() > 1e-3            # the second step did differ


def test_the_controlnet_loop_fine_tune_trains_on_tiny_data(tiny_model_file: Path, tmp_path: Path) -> None:
    """A couple of batches of the ControlNet-in-the-loop fine-tune on the tiny capture: the windows
    start before a reach, PoseNet's weights move, ControlNet's do not, the export loads."""
    capture = tiny_model_file.parent.parent / "capture"
    out = S.fine_tune(capture, tiny_model_file, tmp_path / "run", steps=12, windows=4, batch=2, sequences=8,
                      tiny=True, controlnet_loop=True, reach_before=(2, 10), transition_oversample=3.0,
                      log=lambda *_: None)
    summary = json.loads((tmp_path / "run" / "scheduled.summary.json").read_text())
    assert summary["controlnet_loop"] is True and np.isfinite(summary["last_rollout_loss"])
    assert summary["transition_oversample"] == 3.0
    assert np.isfinite(summary["last_hold_cm"]) and summary["last_palm_cm"] > 0
    before, after = load_models(tiny_model_file), load_models(out)
    x = np.random.default_rng(1).normal(0, 1, (3, F.POSENET_INPUT.size)) * 0.1 + before.posenet.norm.x_mean
    assert np.abs(after.posenet(x) - before.posenet(x)).max() > 1e-4
    inp = np.random.default_rng(2).normal(0, 1, (1, F.CONTROLNET_INPUT.size))
    np.testing.assert_allclose(after.controlnet.step(inp)[0], before.controlnet.step(inp)[0], atol=1e-6)


def test_reach_windows_start_before_the_reach_after_the_control_is_on() -> None:
    aux = np.zeros((60, 18), np.float32)
    aux[10:50, 12] = 1.0                     # the left hand's control on from frame 10
    aux[30:45, 14] = 1.0                     # it reaches from frame 30
    follows = np.ones(60, bool)
    follows[0] = False
    starts, on = S.reach_windows(follows, aux, np.arange(0, 40), (5, 25))
    assert starts.min() == 10 and starts.max() == 25 and (on == 10).all()
    follows[20] = False                      # a new sequence at frame 20: its control is on from 20
    starts, on = S.reach_windows(follows, aux, np.arange(0, 40), (5, 25))
    assert starts.min() == 20 and (on == 20).all()


def test_fk_of_the_networks_rotations_poses_the_body_as_the_run_time() -> None:
    """Bones from one recorded pose, rotations of another: `fk_positions` gives the other pose's
    joints (the pelvis on the root), and `fk_palms` its palms, as the rollout's FK of the same body."""
    from couch_addon.core.skeleton import forward_kinematics, make_body, rot_x

    body = make_body(1.8)
    rng = np.random.default_rng(3)
    blocks, palms_world = [], []
    for _ in range(2):
        local = np.stack([rot_z(rng.normal(0, 0.3)) @ rot_x(rng.normal(0, 0.3)) for _ in range(24)])
        glob, joints = forward_kinematics(local, np.array([0.2, 0.1, 0.9]), body.offsets)
        root, yaw = F.root_frames(joints[None, 0], glob[None, 0])
        blocks.append(F.joint_block(joints[None], glob[None, :22], root, yaw, joints[None])[0])
        palms_world.append(F.to_root(joints[None, [22, 23]], root, yaw)[0])
    j1, j2 = (torch.tensor(b[None], dtype=torch.float32) for b in blocks)
    pos = S.fk_positions(j2, j1)
    np.testing.assert_allclose(pos[0].numpy(), blocks[1].reshape(22, 12)[:, :3], atol=1e-5)
    offsets = torch.tensor(body.offsets[[22, 23]].reshape(1, 6), dtype=torch.float32)
    np.testing.assert_allclose(S.fk_palms(j2, pos, offsets)[0].numpy(), palms_world[1], atol=1e-5)
    # The palm of J's own positions is the same here (recorded J is FK); PoseNet's is not.
    assert np.abs(blocks[0].reshape(22, 12)[:, :3] - blocks[1].reshape(22, 12)[:, :3]).max() > 0.05


def test_transition_frames_cover_a_sit_down_and_stop_at_the_sequence() -> None:
    """Inside the sit segment a moving pelvis marks a transition, widened by TRANSITION_PAD frames
    but never into the next sequence; a seated body (sit phase on, pelvis still) and a walking one
    (pelvis bobbing, sit phase 0) are not transitions."""
    n = 100
    x = np.zeros((n, F.POSENET_INPUT.size))
    x[20:70, S.PHI_IN] = np.linspace(0.01, 0.99, 50)       # the sit segment
    x[30:35, S.PELVIS_VZ] = -0.5                              # sitting down
    x[5:15, S.PELVIS_VZ] = 0.3                                # walking: sit phase 0
    follows = np.ones(n, bool)
    follows[40] = False                                       # a new sequence starts at frame 40
    got = S.transition_frames(x, follows)
    want = np.zeros(n, bool)
    want[30 - S.TRANSITION_PAD:40] = True
    assert np.array_equal(got, want)
    assert not S.transition_frames(x, follows, "stand_up").any()      # sinking is no stand-up
    x[60:64, S.PELVIS_VZ] = 0.4                                        # standing up
    rising = S.transition_frames(x, follows, "stand_up")
    assert np.array_equal(np.flatnonzero(rising), np.arange(60 - S.TRANSITION_PAD, 64 + S.TRANSITION_PAD))
