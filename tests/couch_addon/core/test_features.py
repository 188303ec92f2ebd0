"""The one frame layout: sizes, frames of reference, and the blocks' invariances."""

from __future__ import annotations

import numpy as np
import pytest

from couch_addon.core import features as F
from couch_addon.core.skeleton import forward_kinematics, make_body, rot_z


def test_layout_sizes_match_the_design() -> None:
    assert F.POSENET_INPUT.size == 264 + 91 + 104 + 3 + 56 + 2048 + 1408
    assert F.POSENET_OUTPUT.size == 264 + 3 + 42 + 3 + 5 + 4
    assert F.CONTROLNET_INPUT.size == 42 + 26 and F.CONTROLNET_OUTPUT.size == 56
    assert F.CONTACTNET_CONDITION.size == 512 + 6
    assert F.POSENET_INPUT.slice("I") == slice(518, 518 + 2048)
    with pytest.raises(KeyError):
        F.POSENET_INPUT.slice("nope")
    fp = F.layout_fingerprint()
    assert len(fp) == 16 and fp == F.layout_fingerprint()


def _random_motion(rng: np.random.Generator, n: int = 50) -> tuple[np.ndarray, np.ndarray]:
    body = make_body(1.7)
    local = np.tile(np.eye(3), (n, 24, 1, 1))
    local[:, 0] = rot_z(np.linspace(0, 1.5, n))
    local[:, 4] = rot_z(rng.normal(0, 0.2, n))  # a knee wobble so joints move
    root = np.stack([np.linspace(0, 1, n), np.linspace(0, -0.5, n), np.full(n, 0.9)], -1)
    return forward_kinematics(local, root, body.offsets)


def test_blocks_do_not_depend_on_where_the_scene_is() -> None:
    """Moving and turning the whole world leaves every root-frame block unchanged."""
    rng = np.random.default_rng(0)
    glob_r, joints = _random_motion(rng)
    n = len(joints)
    action = np.tile([0.0, 1.0, 0.0], (n, 1))
    goal = np.tile([2.0, 1.0, 0.6], (n, 1))
    goal_dir = np.tile([0.0, -1.0], (n, 1))
    contacts = np.array([[1.5, 0.0, 0.7], [1.2, -0.3, 0.6]])
    active = np.ones((n, 2), bool)
    phase = np.linspace(0, 1, n)
    frames = np.arange(1, n - 1)

    def blocks(jo: np.ndarray, gr: np.ndarray, go: np.ndarray, gd: np.ndarray, co: np.ndarray) -> np.ndarray:
        root, yaw = F.root_frames(jo[:, 0], gr[:, 0])
        prev = np.concatenate([jo[:1], jo[:-1]])
        return np.concatenate([
            F.joint_block(jo[frames], gr[frames], root[frames], yaw[frames], prev[frames]),
            F.trajectory_block(root, yaw, action, frames),
            F.goal_block(root, yaw, go, gd, np.tile([0, 0, 1.0], (n, 1)), frames),
            F.control_block(jo[:, [22, 23]], co, np.stack([phase, phase], -1), active, root, yaw, frames),
            F.hand_line_block(jo[:, [22, 23]], co, active, yaw, frames),
            F.root_delta_block(root, yaw, frames),
        ], -1)

    ref = blocks(joints, glob_r, goal, goal_dir, contacts)
    m = rot_z(0.8)
    shift = np.array([3.0, -2.0, 0.0])
    moved = blocks(joints @ m.T + shift, m @ glob_r, goal @ m.T + shift, goal_dir @ m[:2, :2].T,
                   contacts @ m.T + shift)
    np.testing.assert_allclose(moved, ref, atol=1e-9)
    assert np.abs(ref).max() > 0.1  # not trivially zero


def test_pivot_key_is_the_root_itself() -> None:
    glob_r, joints = _random_motion(np.random.default_rng(1))
    root, yaw = F.root_frames(joints[:, 0], glob_r[:, 0])
    t = F.trajectory_block(root, yaw, np.zeros((len(root), 3)), np.arange(len(root))).reshape(len(root), 13, 7)
    np.testing.assert_allclose(t[:, F.PIVOT, :2], 0.0, atol=1e-12)       # position
    np.testing.assert_allclose(t[:, F.PIVOT, 2:4], [[0.0, -1.0]] * len(root), atol=1e-12)  # facing -Y


def test_control_is_zero_for_hands_without_contact() -> None:
    glob_r, joints = _random_motion(np.random.default_rng(2))
    n = len(joints)
    root, yaw = F.root_frames(joints[:, 0], glob_r[:, 0])
    active = np.zeros((n, 2), bool)
    active[:, 0] = True
    contacts = np.array([[1.0, 0.0, 0.5], [np.nan, np.nan, np.nan]])
    c = F.control_block(joints[:, [22, 23]], np.nan_to_num(contacts), np.full((n, 2), 0.5), active, root, yaw,
                        np.arange(n))
    h = c[:, :42].reshape(n, 2, 7, 3)
    assert np.all(h[:, 1] == 0) and np.abs(h[:, 0]).max() > 0.1
    ph = c[:, 42:].reshape(n, 2, 7)
    assert np.all(ph[:, 1] == 0) and np.allclose(ph[:, 0], 0.5)
    line = F.hand_line_block(joints[:, [22, 23]], np.nan_to_num(contacts), active, yaw, np.arange(n))
    line = line.reshape(n, 2, 7, 3)
    np.testing.assert_allclose(line[:, 0, 0], h[:, 0, 0], atol=1e-12)  # starts at the palm
    np.testing.assert_allclose(line[:, 0, -1], 0.0, atol=1e-12)        # ends on the contact


def test_unit_contacts_round_trip() -> None:
    bounds = np.array([[-0.3, -0.25, 0.0], [0.3, 0.35, 0.9]])
    pts = np.array([[0.0, 0.0, 0.45], [0.3, 0.35, 0.9]])
    unit = F.contacts_to_unit(pts, bounds)
    np.testing.assert_allclose(unit[1], 1.0)
    np.testing.assert_allclose(F.unit_to_contacts(unit, bounds), pts)
