"""BVH round trips against the project's FK, Euler conversions, parsing, the CLI and the CMU take."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from couch_addon.core.skeleton import (
    JOINT_INDEX,
    JOINT_NAMES,
    PARENTS,
    axis_angle_to_matrix,
    forward_kinematics,
    make_body,
    matrix_to_quat,
    quat_to_matrix,
    rot_x,
    rot_y,
    rot_z,
)
from model_export.data.bvh import (
    EULER_ORDERS,
    JOINT_CHANNELS,
    ROOT_CHANNELS,
    BvhError,
    euler_to_matrix,
    matrix_to_euler,
    parse_bvh,
    read_bvh,
    reorder_joints,
    take_local_quats_zup,
    take_to_zup,
    write_bvh,
)
from model_export.data.capture_format import REQUIRED_KEYS, save_sequence
from model_export.data.reference_mocap import load_reference_take, reference_file, sit_timing_figures
from model_export.data.to_bvh import main as to_bvh_main

FPS = 30


def _motion(t: int = 45, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A plausible random motion: moderate local rotations, any heading, a moving root."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(t, 24, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = rng.uniform(0.0, 1.2, size=(t, 24, 1))  # up to ~70 degrees
    aa = axes * angles
    aa[:, 0] = [0.2, -0.1, 0.0] + np.linspace(0.0, 2 * np.pi, t)[:, None] * np.array([0.0, 0.0, 1.0])
    rot = axis_angle_to_matrix(aa)
    root = np.stack([np.linspace(0.0, 1.5, t), np.sin(np.linspace(0, 3, t)) - 0.4,
                     0.9 + 0.05 * np.cos(np.linspace(0, 6, t))], -1)
    return matrix_to_quat(rot), root, rot


def _reference_fk(rot: np.ndarray, root: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plain per-joint FK, independent of skeleton.forward_kinematics, as a second reference."""
    glob_r, glob_p = np.empty_like(rot), np.empty(rot.shape[:-1])
    glob_r[:, 0], glob_p[:, 0] = rot[:, 0], root
    for j in range(1, rot.shape[1]):
        p = PARENTS[j]
        glob_r[:, j] = glob_r[:, p] @ rot[:, j]
        glob_p[:, j] = glob_p[:, p] + glob_r[:, p] @ offsets[j]
    return glob_r, glob_p


def _round_trip(tmp_path: Path):
    body = make_body(1.62, build=1.1, leg_ratio=0.95)
    quat, root, rot = _motion()
    path = tmp_path / "take.bvh"
    write_bvh(path, quat, root, body.offsets, JOINT_NAMES, PARENTS, fps=FPS)
    return body, quat, root, rot, read_bvh(path)


def test_round_trip_hierarchy(tmp_path: Path) -> None:
    _, _, root, _, take = _round_trip(tmp_path)
    assert take.num_frames == len(root)
    assert take.fps == pytest.approx(FPS, rel=1e-6)
    assert sorted(take.names) == sorted(JOINT_NAMES)
    assert take.channels[0] == ROOT_CHANNELS
    assert all(c == JOINT_CHANNELS for c in take.channels[1:])
    for j, name in enumerate(take.names):  # same tree, whatever the file order
        p = take.parents[j]
        want = PARENTS[JOINT_INDEX[name]]
        assert (p < 0 and want < 0) or take.names[p] == JOINT_NAMES[want]
    leaves = {JOINT_NAMES[j] for j in range(24) if j not in set(PARENTS.tolist())}
    assert {take.names[j] for j in take.end_sites} == leaves


@pytest.mark.parametrize("fk", ["independent", "skeleton"])
def test_round_trip_matches_fk(tmp_path: Path, fk: str) -> None:
    body, quat, root, rot, take = _round_trip(tmp_path)
    fk_fn = _reference_fk if fk == "independent" else forward_kinematics
    want_r, want_p = fk_fn(rot, root, body.offsets)
    glob_r, glob_p = take_to_zup(take, 1.0)
    glob_r, glob_p = reorder_joints(take, glob_r, JOINT_NAMES), reorder_joints(take, glob_p, JOINT_NAMES)
    assert np.abs(glob_p - want_p).max() < 1e-4
    assert np.abs(glob_r - want_r).max() < 1e-5
    local = quat_to_matrix(reorder_joints(take, take_local_quats_zup(take), JOINT_NAMES))
    assert np.abs(local - rot).max() < 1e-5


def test_file_axes_are_y_up_facing_plus_z(tmp_path: Path) -> None:
    """Z-up (x, y, z) must be written as (x, z, -y): the left hip at +X, the toes towards +Z."""
    body = make_body()
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (2, 24, 1))
    root = np.array([[0.1, -0.2, 0.95], [0.1, -0.2, 0.95]])
    path = tmp_path / "rest.bvh"
    write_bvh(path, quat, root, body.offsets, JOINT_NAMES, PARENTS, fps=FPS)
    text = path.read_text()
    assert "Frame Time: 0.03333333" in text
    take = read_bvh(path)
    for name in ("L_Knee", "L_Foot", "Head"):
        o = body.offsets[JOINT_INDEX[name]]
        np.testing.assert_allclose(take.offsets[take.index(name)], [o[0], o[2], -o[1]], atol=1e-6)
    assert take.offsets[take.index("L_Hip"), 0] > 0
    assert take.offsets[take.index("L_Foot"), 2] > 0  # toes forward = +Z in the file
    np.testing.assert_allclose(take.motion[0, :3], [0.1, 0.95, 0.2], atol=1e-6)
    np.testing.assert_allclose(take.motion[:, 3:], 0.0, atol=1e-6)


@pytest.mark.parametrize("order", EULER_ORDERS)
def test_euler_round_trip(order: str) -> None:
    rng = np.random.default_rng(hash(order) % 2**32)
    ang = np.stack([rng.uniform(-np.pi, np.pi, 500), rng.uniform(-1.55, 1.55, 500),
                    rng.uniform(-np.pi, np.pi, 500)], -1)
    m = euler_to_matrix(ang, order)
    np.testing.assert_allclose(matrix_to_euler(m, order), ang, atol=1e-9)
    # Any rotation, gimbal lock included, must come back as the same matrix.
    aa = rng.normal(size=(500, 3))
    rots = np.concatenate([axis_angle_to_matrix(aa), euler_to_matrix(
        np.array([[0.3, np.pi / 2, -0.4], [1.0, -np.pi / 2, 2.0], [0.0, 0.0, 0.0]]), order)])
    np.testing.assert_allclose(euler_to_matrix(matrix_to_euler(rots, order), order), rots, atol=1e-9)


def test_euler_composes_in_listed_order() -> None:
    """'ZXY' angles (a, b, c) mean Rz(a) @ Rx(b) @ Ry(c), checked with skeleton's own rotations."""
    basic = {"X": rot_x, "Y": rot_y, "Z": rot_z}
    a, b, c = 0.3, -0.7, 1.1
    for order in EULER_ORDERS:
        want = basic[order[0]](a) @ basic[order[1]](b) @ basic[order[2]](c)
        np.testing.assert_allclose(euler_to_matrix(np.array([a, b, c]), order), want, atol=1e-12)


HAND_BVH = """HIERARCHY
ROOT root
{
  OFFSET 5 5 5
  CHANNELS 6 Yrotation Xposition Zrotation Yposition Xrotation Zposition
  JOINT mid
  {
    OFFSET 0 2 0
    CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation
    JOINT tip
    {
      OFFSET 1 0 0
      CHANNELS 3 Xrotation Zrotation Yrotation
      End Site
      {
        OFFSET 0 0 1
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
0 1 0 2 0 3   0 2 0 0 0 0   0 0 0
90 1 0 2 0 3   0.5 2 0 0 0 90   0 0 0
"""


def test_fk_honours_channel_order_and_positions() -> None:
    take = parse_bvh(HAND_BVH)
    assert take.names == ["root", "mid", "tip"]
    assert take.parents.tolist() == [-1, 0, 1]
    assert take.rotation_order(0) == "YZX" and take.rotation_order(2) == "XZY"
    assert take.fps == pytest.approx(25.0)
    np.testing.assert_allclose(take.end_sites[2], [0, 0, 1])
    _, pos = take.forward_kinematics()
    # Frame 0: no rotation; position channels replace the OFFSETs.
    np.testing.assert_allclose(pos[0], [[1, 2, 3], [1, 4, 3], [2, 4, 3]], atol=1e-12)
    # Frame 1: root yaw +90 about Y maps x -> -z; mid rotates 90 about Z in its frame.
    # mid = root + Ry(90) @ (0.5, 2, 0) = (1, 2, 3) + (0, 2, -0.5); tip = mid + Ry(90) Rz(90) (1, 0, 0).
    np.testing.assert_allclose(pos[1, 1], [1, 4, 2.5], atol=1e-12)
    np.testing.assert_allclose(pos[1, 2], [1, 5, 2.5], atol=1e-12)


def test_parse_tolerates_crlf_and_odd_whitespace(tmp_path: Path) -> None:
    ref = parse_bvh(HAND_BVH)
    messy = HAND_BVH.replace("\n", "\r\n").replace("  ", "\t \t").replace("Frames: 2", "Frames:\t2")
    path = tmp_path / "messy.bvh"
    path.write_bytes(messy.encode())
    take = read_bvh(path)
    assert take.names == ref.names and take.channels == ref.channels
    np.testing.assert_array_equal(take.motion, ref.motion)


@pytest.mark.parametrize("broken, message", [
    (HAND_BVH.replace("Frames: 2", "Frames: 3"), "values"),
    (HAND_BVH.replace("MOTION", "MOTON"), "MOTION"),
    (HAND_BVH.replace("Zrotation Yrotation\n", "Zrotation Wrotation\n"), "unknown channel"),
    (HAND_BVH.replace("OFFSET 1 0 0", "OFFSET 1 0 zero"), "bad number"),
    (HAND_BVH.replace("      }\n    }\n", "    }\n", 1), "unclosed"),
])
def test_parse_errors_are_clear(broken: str, message: str) -> None:
    with pytest.raises(BvhError, match=message):
        parse_bvh(broken)


def _fake_sequence(path: Path, quat: np.ndarray, root: np.ndarray, offsets: np.ndarray) -> None:
    seq = {}
    for key, kind in REQUIRED_KEYS.items():
        seq[key] = {"i": np.zeros(1, np.int32), "f": np.zeros(1, np.float32), "U": np.array(["x"]),
                    "u": np.zeros(1, np.uint8), "b": np.zeros(1, bool)}[kind]
    seq.update(fps=np.int32(FPS), subject_height=np.float32(1.7), local_rot=quat.astype(np.float32),
               root_pos=root.astype(np.float32), rest_offsets=offsets.astype(np.float32))
    save_sequence(path, seq)


def test_cli_writes_a_readable_bvh(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    body = make_body()
    quat, root, rot = _motion(t=12, seed=3)
    seq_file = tmp_path / "seq.npz"
    _fake_sequence(seq_file, quat, root, body.offsets)
    out = tmp_path / "seq.bvh"
    assert to_bvh_main([str(seq_file), str(out)]) == 0
    take = read_bvh(out)
    _, pos = take_to_zup(take)
    _, want = _reference_fk(quat_to_matrix(quat.astype(np.float32)), root.astype(np.float32),
                            body.offsets.astype(np.float32))
    assert np.abs(reorder_joints(take, pos, JOINT_NAMES) - want).max() < 1e-4
    # The head's End Site is the head top.
    np.testing.assert_allclose(take.end_sites[take.index("Head")], [0, 0.068 * 1.7, 0], atol=1e-5)

    bad = tmp_path / "bad.npz"
    bad.write_text("not a zip")
    assert to_bvh_main([str(bad), str(tmp_path / "bad.bvh")]) == 1
    assert "error" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        to_bvh_main([str(tmp_path / "missing.npz"), str(out)])
    assert exc.value.code != 0


def _synthetic_sit(fps: int = 30, drop_s: float = 0.6, lean_deg: float = 40.0):
    """Stand 1 s, cosine drop 0.9 -> 0.5 m while leaning and going 0.3 m back, sit 1.5 s, stand."""
    n_stand, n_drop, n_seat = fps, round(drop_s * fps), round(1.5 * fps)
    s = np.linspace(0.0, 1.0, n_drop + 1)
    down = 0.5 + 0.4 * (1 + np.cos(np.pi * s)) / 2
    z = np.concatenate([np.full(n_stand, 0.9), down, np.full(n_seat, 0.5), down[::-1], np.full(n_stand, 0.9)])
    frac = np.concatenate([np.zeros(n_stand), s, np.ones(n_seat), s[::-1], np.zeros(n_stand)])
    lean = np.radians(lean_deg) * np.sin(np.pi * frac)  # peaks half way down
    pel = np.stack([np.zeros_like(z), 0.3 * frac, z], -1)
    neck = pel + 0.5 * np.stack([np.zeros_like(z), -np.sin(lean), np.cos(lean)], -1)
    return z, neck, pel


def test_sit_figures_on_known_curve() -> None:
    z, neck, pel = _synthetic_sit()
    figs = sit_timing_figures(z, neck, pel, 30)
    assert len(figs) == 1
    f = figs[0]
    # 90% -> 10% of a cosine ramp lasts (acos(-0.8) - acos(0.8)) / pi of it.
    want = (np.arccos(-0.8) - np.arccos(0.8)) / np.pi * 0.6
    assert f["drop_duration_s"] == pytest.approx(want, abs=0.01)
    assert f["max_lean_deg"] == pytest.approx(40.0, abs=0.5)
    assert f["seated_ratio"] == pytest.approx(0.5 / 0.9, abs=1e-6)
    assert f["horizontal_travel_m"] == pytest.approx(0.3, abs=1e-6)
    # Two sits in one take, and nothing in a take that never sits or starts seated.
    z2 = np.concatenate([z, z])
    assert len(sit_timing_figures(z2, np.concatenate([neck, neck]), np.concatenate([pel, pel]), 30)) == 2
    assert sit_timing_figures(np.full(90, 0.9), neck[:90], pel[:90], 30) == []
    half = len(z) // 2
    assert sit_timing_figures(z[half:], neck[half:], pel[half:], 30) == []


@pytest.mark.skipif(not reference_file().is_file(), reason="CMU reference take not available")
def test_cmu_reference_figures() -> None:
    ref = load_reference_take()
    assert ref["num_frames"] == 188
    assert ref["fps"] == pytest.approx(30.0, abs=1e-3)
    pel, neck = ref["joints"]["Pelvis"], ref["joints"]["Neck"]
    assert pel.shape == (188, 3)
    # Z up, metres: the head above the neck above the pelvis, standing pelvis near 0.9 m.
    assert np.all(ref["joints"]["Head"][:, 2] > neck[:, 2])
    assert 0.8 < pel[0, 2] < 1.0
    figs = sit_timing_figures(pel[:, 2], neck, pel, ref["fps"])
    assert len(figs) == 2
    for f in figs:
        assert 0.5 < f["seated_ratio"] < 0.7
        assert 30.0 < f["max_lean_deg"] < 60.0
        assert 0.25 < f["drop_duration_s"] < 0.6
        assert 0.2 < f["horizontal_travel_m"] < 0.45
