"""Contact density on a chair's surface: high at sampled contacts, ~0 far away, texel baking exact."""

from __future__ import annotations

import numpy as np

from couch_addon.core import contact_density as cd
from couch_addon.core.mesh_field import MeshField
from couch_addon.core.procedural_chairs import catalogue, chair_to_world
from couch_addon.core.sensors import posed_sdf


def test_density_high_at_contacts_zero_far_away() -> None:
    rng = np.random.default_rng(0)
    cluster = np.array([0.25, 0.1, 0.6]) + rng.normal(scale=0.01, size=(40, 3))
    lonely = np.array([[-0.3, 0.0, 0.45]])
    samples = np.full((41, 2, 3), np.nan)
    samples[:40, 0] = cluster
    samples[40, 1] = lonely[0]
    pts = cd.contact_points(samples)
    assert pts.shape == (41, 3)  # NaN rows (absent hands) are dropped
    probe = np.array([[0.25, 0.1, 0.6], [0.25, 0.1, 0.64], [-0.3, 0.0, 0.45], [0.25, 0.1, 0.9], [0.0, 0.5, 0.0]])
    d = cd.kernel_density(probe, samples)
    assert d[0] > 0.9                      # the dense cluster is the peak
    assert 0.4 < d[1] < 0.8                # 4 cm (one bandwidth) away: ~exp(-1/2) of the peak
    assert 0.0 < d[2] < 0.05               # one lonely contact is a small bump on a 40-contact scale
    assert d[3] < 1e-3 and d[4] == 0.0     # 30 cm and further: nothing
    assert np.all((d >= 0) & (d <= 1))
    # The scale is shared: evaluating more points does not change a point's value.
    many = np.concatenate([probe, rng.uniform(-1, 1, size=(20000, 3))])
    np.testing.assert_allclose(cd.kernel_density(many, samples)[:5], d)
    assert np.all(cd.kernel_density(probe, np.full((3, 2, 3), np.nan)) == 0)


def test_blocked_sum_equals_brute_force() -> None:
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.5, 0.5, size=(20000, 3))
    con = rng.uniform(-0.5, 0.5, size=(300, 3))
    h = cd.BANDWIDTH
    d2 = ((pts[:, None] - con[None]) ** 2).sum(-1)
    brute = np.where(d2 <= (cd.CUTOFF * h) ** 2, np.exp(-d2 / (2 * h * h)), 0).sum(1)
    scale = cd.density_scale(con)
    np.testing.assert_allclose(cd.kernel_density(pts, con), np.clip(brute / scale, 0, 1), atol=1e-9)


def test_projection_lands_on_the_chair_surface() -> None:
    chair = catalogue("heldout")[3]
    v, f, _ = chair.mesh()
    pose = np.array([0.4, -0.2, 0.0, 0.6])
    sdf = posed_sdf(MeshField(v, f), pose)
    seat = chair_to_world(np.array([[0.0, 0.0, chair.seat_top]]), pose)
    rng = np.random.default_rng(2)
    floating = seat + np.array([0, 0, 0.06]) + rng.normal(scale=0.02, size=(20, 3)) * [1, 1, 0]
    on = cd.project_to_surface(floating, sdf)
    assert np.abs(sdf(floating)).min() > 0.03
    assert np.abs(sdf(on)).max() < 0.006
    np.testing.assert_allclose(on[:, 2], chair.seat_top, atol=0.006)  # straight down onto the seat


def test_rasterize_uv_gives_the_3d_point_of_every_texel() -> None:
    # A unit square in 3D (a quad as two triangles) mapped to the left half of the texture.
    quad = np.array([[0, 0, 1.0], [2, 0, 1.0], [2, 1, 1.0], [0, 1, 1.0]])
    uvq = np.array([[0, 0], [0.5, 0], [0.5, 1], [0, 1.0]])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    covered, pts, count = cd.rasterize_uv(uvq[tris], quad[tris], 64, 32)
    assert covered[:, :32].all() and not covered[:, 32:].any()
    r, c = 10, 5  # texel centre (5.5 / 64, 10.5 / 32) -> 3D (5.5 / 32 * 2, 10.5 / 32, 1)
    np.testing.assert_allclose(pts[r, c], [5.5 / 32 * 2, 10.5 / 32, 1.0], atol=1e-9)
    assert count.max() == 1
    assert cd.uv_overlap_fraction(uvq[tris]) == 0.0
    # The same square twice (stacked islands) overlaps everywhere.
    assert cd.uv_overlap_fraction(np.concatenate([uvq[tris], uvq[tris]])) > 0.9
    grown = cd.dilate(np.where(covered[..., None], 1.0, 0.0), covered, iterations=3)
    assert np.all(grown[:, 32:35] == 1.0) and np.all(grown[:, 36:] == 0.0)


def test_ramp_and_edges() -> None:
    col = cd.heat_colors(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(col[0], [0.8, 0.8, 0.8])       # unused chair parts stay a plain grey
    assert col[2, 0] > 0.8 and col[2, 1] < 0.2                  # the peak is red
    lin = cd.srgb_to_linear(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(lin, [0.0, 0.214041, 1.0], atol=1e-5)
    cube = catalogue("heldout")[8].mesh()
    assert cd.mean_edge_length(cube[0], cube[1]) > 0.1          # box chairs are far coarser than 4 cm
