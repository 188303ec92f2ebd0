"""Procedural chair catalogue: fixed splits, canonical frame, exact SDF and labelled meshes.

The capture synthesis, the metrics and the "unseen chairs" evaluation all rely on these shapes, so
their frame conventions and the train/held-out separation are checked here.
"""

from __future__ import annotations

import numpy as np
import pytest

from couch_addon.core.procedural_chairs import (
    FAMILIES,
    PART_LABELS,
    Chair,
    catalogue,
    chair_by_id,
    chair_to_world,
    sample_spec,
    world_to_chair,
)
from couch_addon.core.skeleton import facing_direction

TRAIN = catalogue("train")
HELDOUT = catalogue("heldout")
ALL = TRAIN + HELDOUT
# The shape parameters that decide whether a chair is "like" the training chairs.
SHAPE_PARAMS = {
    "straight": ("seat_height", "seat_width", "seat_depth", "back_height", "back_angle"),
    "armchair": ("seat_height", "seat_width", "seat_depth", "back_height", "back_angle", "arm_height"),
    "sofa": ("seat_height", "seat_width", "seat_depth", "back_height", "back_angle", "arm_height"),
    "stool": ("seat_height", "seat_width", "seat_depth"),
}


def _ids(chairs: list[Chair]) -> list[str]:
    return [c.chair_id for c in chairs]


def test_catalogue_sizes_ids_and_families() -> None:
    """Chair ids are the keys of capture files; the splits must have fixed sizes and cover every family."""
    assert len(TRAIN) == 40 and len(HELDOUT) == 10
    ids = _ids(ALL)
    assert len(set(ids)) == 50
    assert all(i.startswith("train_") for i in _ids(TRAIN)) and all(i.startswith("heldout_") for i in _ids(HELDOUT))
    for split in (TRAIN, HELDOUT):
        assert {c.spec.family for c in split} == set(FAMILIES)
    with pytest.raises(ValueError, match="split"):
        catalogue("test")
    with pytest.raises(ValueError, match="family"):
        sample_spec("bench", np.random.default_rng(0))


def test_catalogue_is_deterministic() -> None:
    """Chair ids are stored in capture files, so the catalogue must rebuild identically."""
    for split, first in (("train", TRAIN), ("heldout", HELDOUT)):
        again = catalogue(split)
        for a, b in zip(first, again, strict=True):
            assert a.chair_id == b.chair_id and a.spec == b.spec
            for name in ("centers", "halves", "rots", "labels"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    chair = chair_by_id(HELDOUT[3].chair_id)
    assert chair.spec == HELDOUT[3].spec
    with pytest.raises(KeyError):
        chair_by_id("train_999")


def test_seat_heights_are_sittable() -> None:
    """Sitting synthesis assumes seat heights in 0.38-0.55 m and the seat top at seat_height."""
    heights = np.array([c.spec.seat_height for c in ALL])
    assert np.all((heights >= 0.38) & (heights <= 0.55))
    for c in ALL:
        assert c.seat_top == c.spec.seat_height
        # The top of the seat boxes is the seat height.
        top = c.box_corners()[c.part_boxes("seat")][..., 2].max()
        assert top == pytest.approx(c.spec.seat_height, abs=1e-12)


def test_heldout_chairs_lie_outside_the_training_distribution() -> None:
    """'Unseen chairs' must be unseen: per family, compare each held-out shape parameter with the
    training chairs' range of that parameter.

    Every held-out chair must have at least one parameter outside the training [min, max], and
    nearly all held-out values must avoid the central 60 % of the training range (where by
    construction about 60 % of training values fall), so the split is a real distribution shift and
    not a resampling of the same ranges.
    """
    outside_central = 0
    total = 0
    train_central = 0
    train_total = 0
    for family, params in SHAPE_PARAMS.items():
        train = [c for c in TRAIN if c.spec.family == family]
        held = [c for c in HELDOUT if c.spec.family == family]
        ranges = {}
        for p in params:
            v = np.array([getattr(c.spec, p) for c in train])
            lo, hi = v.min(), v.max()
            ranges[p] = (lo, hi, lo + 0.2 * (hi - lo), hi - 0.2 * (hi - lo))
            train_central += int(np.sum((v >= ranges[p][2]) & (v <= ranges[p][3])))
            train_total += len(v)
        for c in held:
            beyond = [p for p in params if not ranges[p][0] <= getattr(c.spec, p) <= ranges[p][1]]
            assert beyond, f"{c.chair_id} has every shape parameter inside the training range"
            for p in params:
                x = getattr(c.spec, p)
                outside_central += not ranges[p][2] <= x <= ranges[p][3]
                total += 1
    assert outside_central / total >= 0.8
    # The training chairs themselves mostly sit in the centre band: the contrast is meaningful.
    assert train_central / train_total >= 0.4


def test_canonical_frame() -> None:
    """Origin on the floor under the seat centre, back towards +Y, sitter's left (+X) armrest left."""
    for c in ALL:
        lo, hi = c.bounds()
        assert lo[2] == pytest.approx(0.0, abs=1e-12)
        ext = c.seat_extent()
        np.testing.assert_allclose(ext.mean(0), [0.0, 0.0], atol=0.01)
        assert ext[1, 0] - ext[0, 0] == pytest.approx(c.spec.seat_width * c.spec.n_seats, rel=0.05)
        assert ext[1, 1] - ext[0, 1] == pytest.approx(c.spec.seat_depth, rel=0.05)
        np.testing.assert_allclose(c.sit_spots_x().mean(), 0.0, atol=1e-12)
        assert len(c.sit_spots_x()) == c.spec.n_seats
        assert np.all(np.abs(c.sit_spots_x()) < ext[1, 0])
        for i in range(len(c.labels)):  # boxes are proper rotations
            np.testing.assert_allclose(c.rots[i] @ c.rots[i].T, np.eye(3), atol=1e-12)
        assert c.has_back == (c.spec.back_height > 0)
        if c.has_back:
            back = c.box_corners()[c.part_boxes("back")].reshape(-1, 3)
            assert back[:, 1].mean() > 0.1
            assert back[:, 1].max() >= ext[1, 1] - 1e-9  # at or behind the seat's back edge
            assert back[:, 2].max() == pytest.approx(c.spec.seat_height + c.spec.back_height, abs=0.03)
            # Tilted backwards: the back's own up axis leans towards +Y, by less than 30 deg.
            for b in c.part_boxes("back"):
                up = c.rots[b] @ np.array([0.0, 0.0, 1.0])
                assert up[1] > 0 and 0 < np.degrees(np.arccos(up[2])) < min(30.0, c.spec.back_angle + 1e-9)
        assert c.has_arms == (c.spec.arm_height > 0)
        if c.has_arms:
            (xl, zl), _ = c.armrest_top("left")
            (xr, zr), _ = c.armrest_top("right")
            assert xl > ext[1, 0] - 1e-9 and xr < ext[0, 0] + 1e-9
            assert xl == pytest.approx(-xr)
            assert zl == pytest.approx(c.spec.seat_height + c.spec.arm_height)
            assert zr == pytest.approx(zl)
        else:
            with pytest.raises(ValueError):
                c.armrest_top("left")


def test_sdf_inside_outside_and_exact_above_the_seat() -> None:
    """Penetration and sitting clearance are measured with this SDF, so its sign and value must be exact."""
    for c in ALL:
        h, t = c.spec.seat_height, c.spec.seat_thickness
        seat_centre = np.array([0.0, 0.0, h - t / 2])
        assert c.sdf(seat_centre) == pytest.approx(-t / 2, abs=1e-9)  # half the thickness inside
        assert c.sdf(np.array([0.0, 0.0, h])) == pytest.approx(0.0, abs=1e-9)  # on the surface
        for d in (0.01, 0.05, 0.08):
            # Straight above the seat, the seat top is the nearest surface.
            p = np.array([0.05, -0.05, h + d])
            assert c.sdf(p) == pytest.approx(d, abs=1e-9)
        # Far away is far; batched shapes are kept.
        pts = np.array([[[0.0, -3.0, 0.5], [4.0, 0.0, 0.3]], [[0.0, 0.0, 3.0], [0.0, 0.0, h + 0.02]]])
        d = c.sdf(pts)
        assert d.shape == (2, 2)
        assert d[0, 0] > 2.0 and d[0, 1] > 2.0 and d[1, 0] > 1.5
        assert d[1, 1] == pytest.approx(0.02, abs=1e-9)
        # Part filters: without the seat, the seat centre is outside (or inside a base below it).
        assert c.sdf(np.array([0.0, 0.0, h + 0.05]), parts=("back",)) > 0.05 or not c.has_back
        assert np.isinf(c.sdf(np.zeros(3), parts=("armrest_left",))) != c.has_arms


def test_sdf_matches_a_brute_force_box_distance() -> None:
    """Cross-check the SDF with an independent formula on random points around one chair of each family."""
    rng = np.random.default_rng(0)
    for family in FAMILIES:
        c = next(ch for ch in TRAIN if ch.spec.family == family)
        lo, hi = c.bounds()
        pts = rng.uniform(lo - 0.2, hi + 0.2, size=(300, 3))
        best = np.full(len(pts), np.inf)
        for b in range(len(c.labels)):
            local = (pts - c.centers[b]) @ c.rots[b]
            q = np.abs(local) - c.halves[b]
            out = np.sqrt(np.sum(np.clip(q, 0, None) ** 2, -1))
            ins = np.minimum(q.max(-1), 0)
            best = np.minimum(best, out + ins)
        np.testing.assert_allclose(c.sdf(pts), best, atol=1e-12)
        # Points on box corners are on the surface or inside another box.
        corners = c.box_corners().reshape(-1, 3)
        assert np.all(c.sdf(corners) <= 1e-9)


def test_mesh_has_every_part_and_closed_outward_boxes() -> None:
    """The add-on and sensors see the mesh: every part labelled, boxes closed and wound outwards."""
    for c in ALL:
        v, f, lab = c.mesh()
        assert f.shape == (12 * len(c.labels), 3) and lab.shape == (len(f),)
        assert f.min() == 0 and f.max() == len(v) - 1
        assert set(lab.tolist()) == set(c.labels.tolist())
        parts = {PART_LABELS[i] for i in lab}
        assert "seat" in parts
        assert ("back" in parts) == c.has_back
        assert ("armrest_left" in parts) == ("armrest_right" in parts) == c.has_arms
        assert parts & {"leg", "base"}  # something holds the seat up
        np.testing.assert_allclose(np.stack([v.min(0), v.max(0)]), c.bounds())
        # Every box is a closed surface wound outwards: its signed volume is its box volume.
        tri = v[f]
        vol = np.einsum("ni,ni->n", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).reshape(-1, 12).sum(1) / 6
        np.testing.assert_allclose(vol, 8 * np.prod(c.halves, axis=1), rtol=1e-9)


def test_chair_to_world_and_back() -> None:
    """Captures store world joints plus a chair pose: the transforms must be exact inverses."""
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(50, 3))
    for _ in range(10):
        pose = np.array([*rng.uniform(-3, 3, 2), 0.0, rng.uniform(-np.pi, np.pi)])
        w = chair_to_world(pts, pose)
        np.testing.assert_allclose(world_to_chair(w, pose), pts, atol=1e-12)
        np.testing.assert_allclose(chair_to_world(world_to_chair(pts, pose), pose), pts, atol=1e-12)
        # A rigid motion: distances are kept, the origin goes to the pose position.
        np.testing.assert_allclose(np.linalg.norm(w[1:] - w[:-1], axis=-1),
                                   np.linalg.norm(pts[1:] - pts[:-1], axis=-1), atol=1e-12)
        np.testing.assert_allclose(chair_to_world(np.zeros(3), pose), pose[:3], atol=1e-12)
        # The sitter's facing direction (-Y in the chair) is facing_direction(yaw) in the world.
        facing = chair_to_world(np.array([0.0, -1.0, 0.0]), pose) - pose[:3]
        np.testing.assert_allclose(facing[:2], facing_direction(pose[3]), atol=1e-12)
    # A quarter turn takes the chair's +X to the world's +Y.
    np.testing.assert_allclose(chair_to_world(np.array([1.0, 0.0, 0.0]), np.array([0, 0, 0, np.pi / 2])),
                               [0.0, 1.0, 0.0], atol=1e-12)


def test_armrests_are_within_reach_of_a_seat_place() -> None:
    """Armrest contacts need a hand to reach the armrest top from some seat place."""
    with_arms = [c for c in ALL if c.has_arms]
    assert len(with_arms) >= 20  # armchairs and sofas
    for c in with_arms:
        for side in ("left", "right"):
            (x, z), (y0, y1) = c.armrest_top(side)
            dx = np.min(np.abs(x - c.sit_spots_x()))
            assert 0.2 < dx < 0.5, (c.chair_id, side, dx)
            assert 0.1 < z - c.seat_top < 0.35
            assert y1 - y0 > 0.2  # long enough to put a hand on
