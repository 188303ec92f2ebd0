"""Renders of a fake walk-turn-sit sequence: strip, trajectory, sit-curve comparison and CLI."""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from couch_addon.core.procedural_chairs import chair_by_id, chair_to_world
from couch_addon.core.skeleton import JOINT_INDEX, PARENTS, make_body, rot_x, rot_z
from model_export.data.capture_format import REQUIRED_KEYS, load_sequence, save_sequence
from model_export.data.render_strip import (
    _PART_GREYS,
    ACTION_COLORS,
    CENTER_COLOR,
    DPI,
    LEFT_COLOR,
    RIGHT_COLOR,
    default_frames,
    main,
    pelvis_drop_start,
    render_compare_sit,
    render_strip,
    render_trajectory,
    strip_figsize,
)

CHAIR_ID = "train_012"  # an armchair with four legs
POSE = np.array([1.2, -0.7, 0.0, 0.9])
T = 60


def _smooth(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _fk(local: np.ndarray, root: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Plain batched FK (T, 24, 3, 3), (T, 3) -> (T, 24, 3) world joints."""
    glob_r = np.empty_like(local)
    pos = np.empty(local.shape[:-1])
    glob_r[:, 0], pos[:, 0] = local[:, 0], root
    for j in range(1, local.shape[1]):
        p = PARENTS[j]
        glob_r[:, j] = glob_r[:, p] @ local[:, j]
        pos[:, j] = pos[:, p] + glob_r[:, p] @ offsets[j]
    return pos


def fake_sequence() -> dict:
    """Walk towards the chair (facing it), turn round, sit down; built by FK in the chair frame."""
    body = make_body(1.70)
    chair = chair_by_id(CHAIR_ID)
    f = np.arange(T, dtype=np.float64)
    walk = _smooth(f / 30)                    # frames 0-30 walk in
    turn = _smooth((f - 30) / 10)             # 30-40 turn from facing +Y to facing -Y
    sit = _smooth((f - 40) / 15)              # 40-55 sit down
    yaw = np.pi * (1 - turn)                  # heading 0 faces -Y (away from the backrest)
    local = np.tile(np.eye(3), (T, 24, 1, 1))
    local[:, 0] = rot_z(yaw)
    for side in ("L", "R"):
        local[:, JOINT_INDEX[f"{side}_Hip"]] = rot_x(-np.pi / 2 * sit)
        local[:, JOINT_INDEX[f"{side}_Knee"]] = rot_x(np.pi / 2 * sit)
    stand_z = body.standing_pelvis_height
    seat_z = chair.seat_top + 0.09
    root = np.zeros((T, 3))
    root[:, 1] = -2.6 + (2.6 - 0.45) * walk + 0.45 * sit
    root[:, 2] = stand_z + (seat_z - stand_z) * sit
    joints_c = _fk(local, root, body.offsets)
    joints = chair_to_world(joints_c, POSE)
    local[:, 0] = rot_z(yaw + POSE[3])

    action = np.zeros((T, 3))
    action[:, 1] = 1 - sit
    action[:, 2] = sit
    contact = np.zeros((T, 5), np.uint8)
    contact[:, 3] = (np.sin(f / 3) > 0) | (f >= 30)
    contact[:, 4] = (np.sin(f / 3) <= 0) | (f >= 30)
    contact[f >= 52, 0] = 1
    if chair.has_arms:
        contact[f >= 48, 1:3] = 1
        (lx, lz), ly = chair.armrest_top("left")
        (rx, rz), ry = chair.armrest_top("right")
        contact_points = chair_to_world(np.array([[lx, ly.mean(), lz], [rx, ry.mean(), rz]]), POSE)
    else:
        contact_points = np.full((2, 3), np.nan)
    return {
        "schema_version": np.int32(1), "fps": np.int32(30), "sequence_id": "fake_000",
        "subject_id": np.int32(0), "subject_height": np.float32(1.70),
        "rest_offsets": body.offsets.astype(np.float32), "chair_id": CHAIR_ID,
        "chair_family": chair.spec.family, "chair_pose": POSE.astype(np.float32),
        "local_rot": local.astype(np.float32), "root_pos": chair_to_world(root, POSE).astype(np.float32),
        "joints": joints.astype(np.float32), "action": action.astype(np.float32),
        "phase": (f / (T - 1)).astype(np.float32),
        "hand_phase": np.stack([sit, sit], 1).astype(np.float32),
        "contact_labels": contact, "contact_points": contact_points.astype(np.float32),
        "contact_mask": np.full(2, chair.has_arms),
        "contact_type": "both_armrests" if chair.has_arms else "none",
        "sit_target": chair_to_world(np.array([0.0, 0.0, seat_z]), POSE).astype(np.float32),
        "style": "idle", "stands_up": np.bool_(False),
        "event_names": np.array(["walk_start", "turn_start", "sit_start", "seated"]),
        "event_frames": np.array([0, 30, 40, 55], np.int32),
    }


def _rgb(hex_color: str) -> np.ndarray:
    return np.array([int(hex_color[i:i + 2], 16) for i in (1, 3, 5)]) / 255.0


def _count_color(img: np.ndarray, hex_color: str, tol: float = 0.08) -> int:
    return int((np.abs(img[..., :3] - _rgb(hex_color)).max(-1) < tol).sum())


def _n_colors(img: np.ndarray) -> int:
    return len(np.unique((img[..., :3] * 255).round().astype(np.uint8).reshape(-1, 3), axis=0))


def test_fake_sequence_has_every_required_key() -> None:
    seq = fake_sequence()
    assert set(REQUIRED_KEYS) <= set(seq)
    # The seated pelvis ends above the seat, the feet on the floor.
    assert seq["joints"][-1, 0, 2] > 0.45
    assert abs(seq["joints"][:, JOINT_INDEX["L_Foot"], 2].min()) < 0.1


def test_strip_png_size_and_content(tmp_path: Path) -> None:
    seq = fake_sequence()
    t0 = time.perf_counter()
    out = render_strip(seq, tmp_path / "strip.png", n_frames=8)
    elapsed = time.perf_counter() - t0
    assert out.exists()
    img = mpimg.imread(out)
    w_in, h_in = strip_figsize(8)
    assert img.shape[:2] == (round(h_in * DPI), round(w_in * DPI))
    assert img.shape[1] / img.shape[0] == pytest.approx(w_in / h_in, rel=0.01)
    assert img.shape[1] > 2 * img.shape[0]  # a wide strip of 8 columns over 2 rows
    # Both body sides are drawn in every view, and the picture is not a flat fill.
    assert _count_color(img, LEFT_COLOR) > 200
    assert _count_color(img, RIGHT_COLOR) > 200
    assert _n_colors(img) > 100
    assert elapsed < 10.0  # generous: ~0.5 s on a laptop


def test_strip_width_scales_with_columns_and_rows(tmp_path: Path) -> None:
    seq = fake_sequence()
    a = mpimg.imread(render_strip(seq, tmp_path / "a.png", frames=[0, 20, 40, 59]))
    b = mpimg.imread(render_strip(seq, tmp_path / "b.png", n_frames=8))
    c = mpimg.imread(render_strip(seq, tmp_path / "c.png", frames=[0, 20, 40, 59], views=("side",)))
    assert b.shape[1] - a.shape[1] == pytest.approx(4 * 2.2 * DPI, abs=2)
    assert a.shape[0] == b.shape[0]
    assert c.shape[1] == a.shape[1] and c.shape[0] < a.shape[0]
    assert _count_color(c, LEFT_COLOR) > 50


def test_side_view_chair_front_on_the_left(tmp_path: Path) -> None:
    """Seated frame, side view: backrest up on the right of the chair, knees out to the left (-Y)."""
    seq = fake_sequence()
    rgb = mpimg.imread(render_strip(seq, tmp_path / "c.png", frames=[T - 1], views=("side",)))[..., :3]
    # Pixels of a single translucent chair part over white (alpha 0.35 over the part greys).
    fills = [1 - 0.35 * (1 - g) for g in _PART_GREYS.values()]
    neutral = np.ptp(rgb, axis=-1) < 0.01
    chair = neutral & (np.min([np.abs(rgb[..., 0] - v) for v in fills], axis=0) < 1.5 / 255)
    floorish = np.abs(rgb - _rgb("#8c6d46")).max(-1) < 0.2   # the anti-aliased floor line
    floor_row = int(np.argmax(floorish.sum(1)))
    floor_cols = np.nonzero(floorish[floor_row])[0]
    assert len(floor_cols) > 100
    left, right = floor_cols.min() + 2, floor_cols.max() - 1
    spines = np.nonzero((rgb[:, left:right].max(-1) < 0.3).mean(1) > 0.8)[0]   # panel frame rows
    top = spines[spines < floor_row].min()
    inside = np.zeros_like(chair)  # inside the panel: below its frame, above the floor
    inside[top + 2:floor_row, left:right] = True
    chair &= inside
    # Keep filled areas only (3x3 erosion): drops anti-aliased edges of lines, circles and text.
    core = chair.copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            core &= np.roll(np.roll(chair, dr, 0), dc, 1)
    chair = core
    rows, cols = np.nonzero(chair)
    assert len(rows) > 100
    high = rows < np.percentile(rows, 10)
    assert cols[high].mean() > cols.mean() + 5          # the backrest rises on the right (+Y)
    legs = np.nonzero(np.abs(rgb - _rgb(LEFT_COLOR)).max(-1) < 0.08)[1]
    assert np.percentile(legs, 2) < np.percentile(cols, 2)   # knees stick out in front, to the left
    trunk_rows = np.nonzero((np.abs(rgb - _rgb(CENTER_COLOR)).max(-1) < 0.08) & inside)[0]
    assert len(trunk_rows) > 20
    assert np.percentile(trunk_rows, 5) < np.percentile(rows, 5)   # the trunk rises above the chair


def test_loaded_file_renders_like_the_dict(tmp_path: Path) -> None:
    """Scalars come back from capture files as one-element arrays; the render must not care."""
    seq = fake_sequence()
    save_sequence(tmp_path / "s.npz", seq)
    a = mpimg.imread(render_strip(seq, tmp_path / "a.png", n_frames=3))
    b = mpimg.imread(render_strip(load_sequence(tmp_path / "s.npz"), tmp_path / "b.png", n_frames=3))
    assert np.array_equal(a, b)


def test_strip_rejects_bad_input(tmp_path: Path) -> None:
    seq = fake_sequence()
    with pytest.raises(IndexError):
        render_strip(seq, tmp_path / "x.png", frames=[0, T])
    with pytest.raises(ValueError):
        render_strip(seq, tmp_path / "x.png", views=("front",))


def test_default_frames() -> None:
    assert default_frames(60, 8) == [0, 8, 17, 25, 34, 42, 51, 59]
    assert default_frames(3, 8) == [0, 1, 2]


def test_trajectory_png(tmp_path: Path) -> None:
    out = render_trajectory(fake_sequence(), tmp_path / "traj.png")
    img = mpimg.imread(out)
    assert img.shape[:2] == (500, 500)
    assert _count_color(img, ACTION_COLORS["walk"]) > 100
    assert _count_color(img, ACTION_COLORS["sit"]) > 20
    assert _count_color(img, LEFT_COLOR, tol=0.25) > 10  # foot plants
    assert _n_colors(img) > 50


def test_pelvis_drop_start_finds_the_descent() -> None:
    t = np.arange(0, 4, 1 / 30)
    ratio = np.where(t < 1.5, 1.0 + 0.01 * np.sin(2 * np.pi * 2 * t),
                     1.0 - 0.3 * np.clip((t - 1.5) / 1.0, 0, 1))
    assert pelvis_drop_start(t, ratio) == pytest.approx(1.5, abs=0.15)


def test_compare_sit_png(tmp_path: Path) -> None:
    t = np.arange(0, 3, 1 / 30)
    curves = {}
    for k, (name, start) in enumerate((("synthetic subject 0", 1.0), ("CMU reference", 0.6))):
        drop = np.clip((t - start) / 0.9, 0, 1)
        curves[name] = {"t": t, "pelvis_height_ratio": 1 - 0.35 * drop,
                        "trunk_lean_deg": 30 * np.sin(np.pi * drop) + 5 * k}
    img = mpimg.imread(render_compare_sit(curves, tmp_path / "cmp.png"))
    assert img.shape[:2] == (340, 900)
    assert _count_color(img, "#1f77b4") > 100 and _count_color(img, "#ff7f0e") > 100
    with pytest.raises(ValueError):
        render_compare_sit({}, tmp_path / "none.png")


def test_cli_writes_strip_and_trajectory(tmp_path: Path) -> None:
    seq_path = tmp_path / "fake.npz"
    save_sequence(seq_path, fake_sequence())
    assert main([str(seq_path), str(tmp_path / "cli.png"), "--n", "5"]) == 0
    strip = mpimg.imread(tmp_path / "cli.png")
    w_in, h_in = strip_figsize(5)
    assert strip.shape[:2] == (round(h_in * DPI), round(w_in * DPI))
    assert (tmp_path / "cli_traj.png").exists()
    assert main([str(seq_path), str(tmp_path / "f.png"), "--frames", "10", "50", "--views", "side"]) == 0
    assert mpimg.imread(tmp_path / "f.png").shape[1] == round(strip_figsize(2, ('side',))[0] * DPI)
