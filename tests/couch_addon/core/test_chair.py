"""Chair frame estimation on every procedural chair at random world poses, the sit target, and the
errors a user gets for meshes that are not chairs."""

from __future__ import annotations

import numpy as np
import pytest

from couch_addon.core.chair import (
    ChairError,
    ChairSizeError,
    EmptyChairError,
    NoSeatError,
    chair_field,
    estimate_chair,
    override,
    sit_target,
)
from couch_addon.core.procedural_chairs import _BOX_FACES, catalogue, chair_to_world, world_to_chair
from couch_addon.core.skeleton import PELVIS_SEAT_CLEARANCE_FRACTION, make_body, rot_x
from model_export.data.synth.sequence import sit_geometry

CHAIRS = catalogue("train") + catalogue("heldout")


def _angle_deg(a: float, b: float) -> float:
    return float(abs(np.degrees(np.angle(np.exp(1j * (a - b))))))


def _placed(chair_index: int, variant: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World vertices, faces and the true pose of a catalogue chair at a seeded random pose."""
    chair = CHAIRS[chair_index]
    v, f, _ = chair.mesh()
    rng = np.random.default_rng(1000 + chair_index)
    pose = np.array([rng.uniform(-6, 6), rng.uniform(-6, 6), rng.uniform(-0.5, 1.5), rng.uniform(-np.pi, np.pi)])
    if variant == "cm_scaled_back":  # modelled in centimetres, an object scale of 0.01 baked in
        v = (np.round(v * 100.0, 3)) * 0.01
    if variant == "flipped_winding":  # inside-out normals must not matter
        f = f[:, ::-1]
    return chair_to_world(v, pose), f, pose


@pytest.mark.parametrize("variant", ["scale1", "cm_scaled_back", "flipped_winding"])
def test_estimate_every_procedural_chair(variant: str) -> None:
    for i, chair in enumerate(CHAIRS):
        w, f, pose = _placed(i, variant)
        est = estimate_chair(w, f)
        err = _angle_deg(est.yaw, pose[3])
        if chair.spec.family == "stool":  # backless: any side may be the front, but one of the seat's sides
            assert not est.has_back, chair.chair_id
            err = min(err, *(_angle_deg(est.yaw, pose[3] + k * np.pi / 2) for k in (1, 2, 3)))
        else:
            assert est.has_back, chair.chair_id
            np.testing.assert_allclose(est.seat_extent, chair.seat_extent(), atol=0.02, err_msg=chair.chair_id)
        assert err < 10.0, (chair.chair_id, err)
        assert abs(est.seat_height - chair.seat_top) < 0.02, chair.chair_id
        assert abs(est.floor_z - pose[2]) < 1e-6
        true_centre = chair_to_world(np.array([0.0, 0.0, chair.seat_top]), pose)
        assert np.linalg.norm(est.seat_centre - true_centre) < 0.03, chair.chair_id
        # The front the estimate reports is the frame's -Y.
        np.testing.assert_allclose(est.front, chair_to_world(np.array([0.0, -1.0, 0.0]), np.r_[0, 0, 0, est.yaw]),
                                   atol=1e-12)
        if chair.spec.family != "stool":  # canonical vertices are the chair's own
            np.testing.assert_allclose(est.canonical_vertices(), world_to_chair(w, pose), atol=0.03)


def test_estimate_is_tessellation_independent() -> None:
    """Each triangle split in four (a denser mesh of the same shape) gives the same frame."""
    for i in (0, 14, 26, 41):
        w, f, pose = _placed(i, "scale1")
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        mids = np.concatenate([(w[a] + w[b]) / 2, (w[b] + w[c]) / 2, (w[c] + w[a]) / 2])
        n, m = len(w), len(f)
        ab, bc, ca = n + np.arange(m), n + m + np.arange(m), n + 2 * m + np.arange(m)
        f4 = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1), np.stack([ca, bc, c], 1),
                             np.stack([ab, bc, ca], 1)])
        coarse, fine = estimate_chair(w, f), estimate_chair(np.concatenate([w, mids]), f4)
        assert _angle_deg(coarse.yaw, fine.yaw) < 1.0
        np.testing.assert_allclose(coarse.pose[:3], fine.pose[:3], atol=0.01)
        assert abs(coarse.seat_height - fine.seat_height) < 0.005


@pytest.mark.parametrize("tilt_deg", [-8.0, -4.0, 3.0])
def test_tilted_seat(tilt_deg: float) -> None:
    """Real seats tilt (backwards, mostly): a seat box turned about X is still one seat, at its middle."""
    for i in (2, 15, 27):
        chair = CHAIRS[i]
        seat = chair.part_boxes("seat")[0]
        rots = chair.rots.copy()
        rots[seat] = rot_x(np.radians(tilt_deg)) @ rots[seat]
        tilted = type(chair)(chair.chair_id, chair.spec, chair.centers, chair.halves, rots, chair.labels)
        v, f, _ = tilted.mesh()
        pose = np.array([0.7, -1.2, 0.0, np.radians(200.0)])
        est = estimate_chair(chair_to_world(v, pose), f)
        assert _angle_deg(est.yaw, pose[3]) < 10.0, chair.chair_id
        assert np.linalg.norm(est.pose[:2] - pose[:2]) < 0.03, chair.chair_id
        assert abs(est.seat_height - chair.seat_top) < 0.02, chair.chair_id


def _uv_sphere(radius: float, centre: np.ndarray, segments: int = 32, rings: int = 16) -> tuple[np.ndarray, np.ndarray]:
    th = np.linspace(0, np.pi, rings + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    verts = np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]]) * radius + centre
    faces = []
    for s in range(segments):
        s2 = (s + 1) % segments
        faces.append([0, 1 + s, 1 + s2])
        for r in range(rings - 2):
            a, b = 1 + r * segments + s, 1 + r * segments + s2
            faces += [[a, a + segments, b + segments], [a, b + segments, b]]
        last = 1 + (rings - 2) * segments
        faces.append([last + s, len(verts) - 1, last + s2])
    return verts, np.array(faces)


@pytest.mark.parametrize("radius", [0.25, 0.4, 0.5, 1.0])
def test_a_sphere_has_no_seat(radius: float) -> None:
    v, f = _uv_sphere(radius, np.array([0.3, -0.2, radius]))
    with pytest.raises(NoSeatError, match="No sittable surface"):
        estimate_chair(v, f)


def test_a_plane_on_the_floor_has_no_seat() -> None:
    v = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
    with pytest.raises(NoSeatError, match=r"0\.00 m above its lowest point"):
        estimate_chair(v, np.array([[0, 1, 2], [0, 2, 3]]))


def test_empty_and_degenerate_meshes() -> None:
    with pytest.raises(EmptyChairError, match="empty"):
        estimate_chair(np.zeros((0, 3)), np.zeros((0, 3), int))
    with pytest.raises(EmptyChairError, match="degenerate"):
        estimate_chair(np.zeros((3, 3)), np.array([[0, 1, 2]]))
    assert issubclass(ChairError, ValueError)


def test_enormous_and_tiny_chairs_say_their_size_and_to_apply_scale() -> None:
    w, f, _ = _placed(3, "scale1")
    size = float(np.ptp(w, 0).max())
    with pytest.raises(ChairSizeError, match="Apply > Scale") as big:
        estimate_chair(w * 100.0, f)  # modelled in centimetres, scale not applied
    assert f"{size * 100:.3g} m across" in str(big.value)
    assert "centimetres" in str(big.value)
    with pytest.raises(ChairSizeError, match="Apply > Scale") as tiny:
        estimate_chair(w * 0.1, f)
    assert f"{size * 10:.3g} cm across" in str(tiny.value)


def test_a_box_is_a_seat_facing_a_deterministic_side() -> None:
    """An ottoman (a plain box) is sittable; without a back its front is the side nearest world -Y."""
    corners = np.array([[x, y, z] for z in (0.0, 0.45) for y in (-0.3, 0.3) for x in (-0.25, 0.25)])
    box_v = corners[[0, 1, 3, 2, 4, 5, 7, 6]]
    est = estimate_chair(chair_to_world(box_v, np.array([2.0, 1.0, 0.0, np.radians(30)])), _BOX_FACES)
    assert not est.has_back
    assert abs(est.seat_height - 0.45) < 1e-6
    assert _angle_deg(est.yaw, np.radians(30)) < 0.5


def test_sit_target_follows_the_capture_rule() -> None:
    """The seated pelvis goal sits where the capture puts it (model_export's sit_geometry, its mean
    over the random depth jitter), at the clearance above the seat, on the seat."""
    for i in (0, 13, 25, 41, 44):
        chair = CHAIRS[i]
        w, f, pose = _placed(i, "scale1")
        est = estimate_chair(w, f)
        field = chair_field(est)
        for height in (1.6, 1.9):
            body = make_body(height)
            target = world_to_chair(sit_target(est, field, body), pose)
            capture = np.mean([sit_geometry(body, chair, 0.0, np.random.default_rng(s)).pelvis for s in range(16)], 0)
            assert np.linalg.norm(target - capture) < 0.012, (chair.chair_id, target, capture)
            assert abs(target[2] - chair.seat_top - PELVIS_SEAT_CLEARANCE_FRACTION * height) < 0.021
            ext = chair.seat_extent()
            assert ext[0, 1] + 0.1 < target[1] < ext[1, 1]


def test_override_moves_the_frame_to_the_users_marker() -> None:
    w, f, pose = _placed(20, "scale1")
    est = estimate_chair(w, f)
    seat = est.seat_centre + np.array([0.05, -0.02, 0.03])
    flipped = override(est, seat, est.yaw + np.pi)
    np.testing.assert_allclose(flipped.front, -est.front, atol=1e-12)
    np.testing.assert_allclose(flipped.seat_centre, seat, atol=1e-12)
    assert abs(flipped.seat_height - est.seat_height - 0.03) < 1e-9
    # Seen from the flipped frame (origin moved by the offset) the seat's front and back edges swap.
    off = est.to_canonical(seat)
    np.testing.assert_allclose(flipped.seat_extent[:, 1], -(est.seat_extent[::-1, 1] - off[1]), atol=1e-9)
    np.testing.assert_allclose(flipped.seat_extent[:, 0], -(est.seat_extent[::-1, 0] - off[0]), atol=1e-9)
