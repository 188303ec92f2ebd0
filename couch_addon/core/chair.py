"""A chair mesh in the world -> its canonical chair frame, and where the pelvis goes when seated.

The add-on gets any triangle mesh (the caller bakes the object's transform into the vertices), so
nothing about its orientation or origin can be assumed. `estimate_chair` finds:

- the floor: the mesh's lowest point (chairs stand on the floor, Z up);
- the seat: flat faces (within FLAT_DEGREES of horizontal, either winding) grouped by height and,
  within a height, into connected regions on a CELL-sized raster (gaps up to two cells bridged);
  a region is sittable when it lies SEAT_HEIGHT_RANGE above the floor and has free space above it
  (no surface within (top + ABOVE_TOL, top + CLEARANCE] over at least MIN_FREE_AREA of it, at
  least MIN_SEAT_SIDE across); the largest free area wins. The seat centre is the middle of the
  region's extent along the seat's own axes (a sofa's is the middle of the whole seat);
- the front: surface above the seat, within reach of it, pulls the "back" direction towards it
  weighted by its height above the seat (the backrest is the tallest thing there; symmetric
  armrests cancel), the front is the opposite way, snapped to the seat rectangle's nearest side
  when the seat is rectangular. Backless seats (stools) face the seat axis nearest world -Y.

The canonical frame (see procedural_chairs.py): origin on the floor under the seat centre, the
sitter faces -Y, Z up, so the world front is rot_z(yaw) @ (0, -1, 0) for the pose (x, y, z, yaw).

`sit_target` reimplements the capture's seated-pelvis rule (model_export/data/synth/sequence.py,
`sit_geometry`) on a MeshField: the pelvis joint PELVIS_SEAT_CLEARANCE_FRACTION * height above the
seat top, as deep as the backrest allows (0.085 * height clear of it) and no deeper than the thigh
allows.

Errors are ChairError (a ValueError) subclasses whose messages are meant for the user.

numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh_field import MeshField
from .procedural_chairs import chair_to_world, world_to_chair
from .skeleton import PELVIS_SEAT_CLEARANCE_FRACTION, Body, yaw_of_direction
from .threads import one_blas_thread

CELL = 0.02                      # m, raster of the seat search
FLAT_DEGREES = 15.0              # faces this close to horizontal can be a seat
HEIGHT_GAP = 0.015               # m, flat faces further apart in height are different surfaces
SEAT_HEIGHT_RANGE = (0.2, 1.0)   # m above the floor where a seat can be
ABOVE_TOL = 0.02                 # m above the surface's top that still counts as the surface
CLEARANCE = 0.25                 # m of free space a seat needs above it
MIN_FREE_AREA = 0.05             # m^2 of free seat
MIN_SEAT_SIDE = 0.2              # m, the free seat's short side
MAX_SIZE, MIN_SIZE = 4.0, 0.2    # m, the chair's largest dimension
BACK_REACH = 0.25                # m beyond the seat where surface counts as the chair's back/arms
BACK_MIN_RISE = 0.05             # m above the seat top before surface counts as rising above it
SNAP_DEGREES = 25.0              # snap the front to a seat side this close to it...
SNAP_RECTANGULARITY = 0.9        # ...when the seat fills this much of its bounding rectangle
BACK_CLEARANCE_FRACTION = 0.085  # of body height: the lower back stays this far from the backrest
_MAX_SAMPLES = 400_000


class ChairError(ValueError):
    """A chair mesh the add-on cannot use; the message says what is wrong and how to fix it."""


class EmptyChairError(ChairError):
    pass


class ChairSizeError(ChairError):
    pass


class NoSeatError(ChairError):
    pass


@dataclass(frozen=True)
class ChairEstimate:
    """The canonical frame estimated for a chair mesh, and the mesh (world coordinates).

    pose: (x, y, z, yaw) of the canonical frame in the world (z = the floor under the chair);
    seat_height: seat top above the floor; seat_extent: (2, 2) min/max (x, y) of the seat in the
    canonical frame; seat_points: (K, 3) world vertices of the seat surface; has_back: whether
    surface rises above the seat (else the front is a guess); size: the largest bounding-box side.
    """

    pose: np.ndarray
    seat_height: float
    seat_extent: np.ndarray
    seat_area: float
    has_back: bool
    size: float
    vertices: np.ndarray
    faces: np.ndarray
    seat_points: np.ndarray

    @property
    def yaw(self) -> float:
        return float(self.pose[3])

    @property
    def floor_z(self) -> float:
        return float(self.pose[2])

    @property
    def front(self) -> np.ndarray:
        """World unit vector (3,) the sitter faces."""
        return np.array([np.sin(self.yaw), -np.cos(self.yaw), 0.0])

    @property
    def seat_centre(self) -> np.ndarray:
        """World point (3,) on the seat top above the canonical origin."""
        return self.to_world(np.array([0.0, 0.0, self.seat_height]))

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        return world_to_chair(np.asarray(points, float), self.pose)

    def to_world(self, points: np.ndarray) -> np.ndarray:
        return chair_to_world(np.asarray(points, float), self.pose)

    def canonical_vertices(self) -> np.ndarray:
        """The mesh's vertices (N, 3) in the canonical chair frame (build a MeshField on these)."""
        return self.to_canonical(self.vertices)

    def canonical_bounds(self) -> np.ndarray:
        v = self.canonical_vertices()[np.unique(self.faces)]
        return np.stack([v.min(0), v.max(0)])


# ---------------------------------------------------------------- geometry helpers

def _triangles(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corners (M, 3, 3), areas (M,) and unit normals (M, 3) of the non-degenerate faces."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    a2 = np.linalg.norm(n, axis=1)
    keep = a2 > 1e-14
    return tri[keep], a2[keep] / 2, n[keep] / a2[keep, None]


def _surface_samples(tri: np.ndarray, spacing: float) -> np.ndarray:
    """Points (P, 3) on every triangle, no further than about `spacing` apart (corners included)."""
    edges = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], tri[:, 2] - tri[:, 1]], 1)
    n = np.maximum(np.ceil(np.linalg.norm(edges, axis=-1).max(1) / spacing), 1).astype(np.int64)
    out = []
    for k in np.unique(n):
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        m = i + j <= k
        u, w = i[m] / k, j[m] / k
        t = tri[n == k]
        out.append((t[:, None, 0] + u[None, :, None] * (t[:, None, 1] - t[:, None, 0])
                    + w[None, :, None] * (t[:, None, 2] - t[:, None, 0])).reshape(-1, 3))
    return np.concatenate(out)


def _raster(tri: np.ndarray, origin: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Height (shape) of the highest of the triangles (T, 3, 3) over each cell centre, -inf where none
    is; a triangle that covers no cell centre counts at its centroid's cell."""
    tri2 = tri[:, :, :2]
    grid = np.full(shape, -np.inf)
    lo = np.ceil((tri2.min(1) - origin) / CELL - 0.5 - 1e-9).astype(np.int64)
    hi = np.floor((tri2.max(1) - origin) / CELL - 0.5 + 1e-9).astype(np.int64)
    lo, hi = np.maximum(lo, 0), np.minimum(hi, np.array(shape) - 1)
    cnt = np.maximum(hi - lo + 1, 0)
    per = cnt[:, 0] * cnt[:, 1]
    cen = np.clip(np.floor((tri2.mean(1) - origin) / CELL).astype(np.int64), 0, np.array(shape) - 1)
    np.maximum.at(grid, (cen[:, 0], cen[:, 1]), tri[:, :, 2].mean(1))
    total = int(per.sum())
    if total == 0:
        return grid
    t_id = np.repeat(np.arange(len(tri2)), per)
    k = np.arange(total) - np.repeat(np.cumsum(per) - per, per)
    ny = np.maximum(cnt[t_id, 1], 1)
    ix, iy = lo[t_id, 0] + k // ny, lo[t_id, 1] + k % ny
    p = origin + (np.stack([ix, iy], 1) + 0.5) * CELL
    a, b, c = tri2[t_id, 0], tri2[t_id, 1], tri2[t_id, 2]

    def cross(o: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return (u[:, 0] - o[:, 0]) * (v[:, 1] - o[:, 1]) - (u[:, 1] - o[:, 1]) * (v[:, 0] - o[:, 0])

    d1, d2, d3 = cross(a, b, p), cross(b, c, p), cross(c, a, p)
    eps = 1e-12
    inside = ((d1 >= -eps) & (d2 >= -eps) & (d3 >= -eps)) | ((d1 <= eps) & (d2 <= eps) & (d3 <= eps))
    whole = d1 + d2 + d3
    whole = np.where(np.abs(whole) < 1e-18, 1e-18, whole)
    z = tri[t_id, :, 2]
    zp = (d2 * z[:, 0] + d3 * z[:, 1] + d1 * z[:, 2]) / whole
    np.maximum.at(grid, (ix[inside], iy[inside]), zp[inside])
    return grid


def _labels(mask: np.ndarray) -> np.ndarray:
    """8-connected component labels (-1 outside) of a boolean grid, by min-label propagation."""
    big = np.iinfo(np.int64).max
    lab = np.where(mask, np.arange(mask.size).reshape(mask.shape), big)
    while True:
        p = np.pad(lab, 1, constant_values=big)
        nb = lab.copy()
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                nb = np.minimum(nb, p[1 + dx:1 + dx + lab.shape[0], 1 + dy:1 + dy + lab.shape[1]])
        nb = np.where(mask, nb, big)
        if np.array_equal(nb, lab):
            break
        lab = nb
    return np.where(mask, lab, -1)


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    out = mask.copy()
    p = np.pad(mask, r)
    for dx in range(-r, r + 1):
        for dy in range(-r, r + 1):
            out |= p[r + dx:r + dx + mask.shape[0], r + dy:r + dy + mask.shape[1]]
    return out


def _min_area_rect_angle(points2: np.ndarray) -> tuple[float, float]:
    """Angle (radians in [0, pi/2)) of the minimum-area bounding rectangle of 2D points, and the
    area of that rectangle."""
    pts = points2 if len(points2) <= 4000 else points2[np.linspace(0, len(points2) - 1, 4000).astype(int)]
    def areas(ang: np.ndarray) -> np.ndarray:
        c, s = np.cos(ang), np.sin(ang)
        return np.ptp(pts @ np.stack([c, s]), 0) * np.ptp(pts @ np.stack([-s, c]), 0)

    coarse = np.radians(np.arange(0.0, 90.0, 0.5))
    a0 = coarse[int(np.argmin(areas(coarse)))]
    fine = a0 + np.radians(np.linspace(-0.5, 0.5, 201))
    area = areas(fine)
    best = int(np.argmin(area))
    return float(fine[best] % (np.pi / 2)), float(area[best])


# ---------------------------------------------------------------- the estimate

@dataclass
class _Seat:
    height: float         # world z of the seat top
    free_area: float
    area: float
    faces: np.ndarray     # (K, 3, 3) the seat's flat triangles


def _find_seats(tri: np.ndarray, area: np.ndarray, normal: np.ndarray, samples: np.ndarray,
                floor: float) -> tuple[list[_Seat], float | None]:
    """Sittable flat regions, and the height above the floor of the highest flat surface seen.

    Flat faces are grouped by height as intervals (a tilted seat's faces overlap in z and stay one
    surface), each group is split into connected regions on the raster, and each region is judged
    on its own height and on the free space above its own top."""
    flat = np.abs(normal[:, 2]) > np.cos(np.radians(FLAT_DEGREES))
    if not flat.any():
        return [], None
    idx = np.flatnonzero(flat)
    zlo, zhi = tri[idx, :, 2].min(1), tri[idx, :, 2].max(1)
    order = np.argsort(zlo, kind="stable")
    idx, zlo, zhi = idx[order], zlo[order], zhi[order]
    reach = np.maximum.accumulate(zhi)
    cuts = np.flatnonzero(zlo[1:] > reach[:-1] + HEIGHT_GAP) + 1
    zc_all = tri[:, :, 2].mean(1)
    samples = samples[np.argsort(samples[:, 2], kind="stable")]
    seats: list[_Seat] = []
    highest = float(zc_all[idx].max() - floor)
    for group in np.split(np.arange(len(idx)), cuts):
        g = idx[group]
        if zhi[group].max() - floor < SEAT_HEIGHT_RANGE[0] or zlo[group].min() - floor > SEAT_HEIGHT_RANGE[1]:
            continue
        t2 = tri[g, :, :2]
        origin = t2.reshape(-1, 2).min(0) - 3 * CELL
        shape = tuple(int(x) for x in np.ceil((t2.reshape(-1, 2).max(0) + 3 * CELL - origin) / CELL))
        face_cell = np.clip(np.floor((t2.mean(1) - origin) / CELL).astype(np.int64), 0, np.array(shape) - 1)
        # Stacked layers (a thick tilted seat's top and bottom overlap in height): keep the top one.
        top_z = _raster(tri[g], origin, shape)
        exposed = zc_all[g] >= top_z[face_cell[:, 0], face_cell[:, 1]] - HEIGHT_GAP
        g, t2, face_cell = g[exposed], t2[exposed], face_cell[exposed]
        covered = _raster(tri[g], origin, shape) > -np.inf
        labels = np.where(covered, _labels(_dilate(covered, 2)), -1)
        face_label = labels[face_cell[:, 0], face_cell[:, 1]]
        z0, z1 = np.searchsorted(samples[:, 2], [zlo[group].min(), zhi[group].max() + CLEARANCE])
        near = samples[z0:z1]
        near = near[(near[:, :2] >= origin).all(1) & (near[:, :2] < origin + np.array(shape) * CELL).all(1)]
        near_cell = np.floor((near[:, :2] - origin) / CELL).astype(np.int64)
        for lab in np.unique(labels[labels >= 0]):
            mine = g[face_label == lab]
            if len(mine) == 0:
                continue
            height = float(np.average(zc_all[mine], weights=area[mine]))
            if not SEAT_HEIGHT_RANGE[0] <= height - floor <= SEAT_HEIGHT_RANGE[1]:
                continue
            top = float(tri[mine, :, 2].max())
            region = labels == lab
            lo, hi = np.searchsorted(near[:, 2], [top + ABOVE_TOL, top + CLEARANCE], side="right")
            occluded = np.zeros(shape, bool)
            occluded[near_cell[lo:hi, 0], near_cell[lo:hi, 1]] = True
            free = region & ~occluded
            free_area = float(free.sum()) * CELL * CELL
            if free_area < MIN_FREE_AREA:
                continue
            cells = np.argwhere(free).astype(np.float64)
            centred = cells - cells.mean(0)
            var = float(np.linalg.eigvalsh(centred.T @ centred / len(cells))[0])
            if np.sqrt(12 * max(var, 0.0)) * CELL < MIN_SEAT_SIDE:
                continue
            seats.append(_Seat(height, free_area, float(area[mine].sum()), tri[mine]))
    return seats, highest


@one_blas_thread
def estimate_chair(vertices: np.ndarray, faces: np.ndarray) -> ChairEstimate:
    """Estimate the canonical frame of a chair mesh given in world coordinates (Z up, metres):
    vertices (N, 3), triangle faces (M, 3). Raises ChairError subclasses with messages for the user."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(v) == 0 or len(f) == 0:
        raise EmptyChairError("The chair mesh is empty (it has no faces): pick a mesh object that has geometry.")
    if f.min() < 0 or f.max() >= len(v):
        raise EmptyChairError("The chair mesh's faces point at vertices it does not have: the mesh is broken.")
    if not np.isfinite(v).all():
        raise EmptyChairError("The chair mesh has non-finite vertex coordinates: the mesh is broken.")
    tri, area, normal = _triangles(v, f)
    if len(tri) == 0:
        raise EmptyChairError("The chair mesh has no faces with area (all are degenerate): pick a real chair mesh.")
    used = tri.reshape(-1, 3)
    lo, hi = used.min(0), used.max(0)
    size = float((hi - lo).max())
    if size > MAX_SIZE:
        raise ChairSizeError(
            f"The chair is {size:.3g} m across, larger than any chair ({MAX_SIZE:g} m at most): if it was modelled "
            "in centimetres or millimetres, scale it down (object scale 0.01 or 0.001) and apply the scale "
            "(Object > Apply > Scale), or pick the chair itself rather than a whole scene.")
    if size < MIN_SIZE:
        raise ChairSizeError(
            f"The chair is only {size * 100:.3g} cm across, smaller than any chair ({MIN_SIZE * 100:g} cm at least): "
            "scale it up to real size in metres (e.g. object scale 100 if it was modelled in metres-as-centimetres) "
            "and apply the scale (Object > Apply > Scale).")
    floor = float(lo[2])
    spacing = max(CELL / 2, float(np.sqrt(area.sum() / _MAX_SAMPLES)))
    samples = _surface_samples(tri, spacing)
    seats, highest = _find_seats(tri, area, normal, samples, floor)
    if not seats:
        seen = "no flat surface at all" if highest is None else \
            f"its highest flat surface is {highest:.2f} m above its lowest point"
        raise NoSeatError(
            f"No sittable surface found ({seen}): a seat is a roughly horizontal surface "
            f"{SEAT_HEIGHT_RANGE[0]:g}-{SEAT_HEIGHT_RANGE[1]:g} m above the chair's lowest point, at least "
            f"{MIN_SEAT_SIDE * 100:.0f} cm across, with {CLEARANCE * 100:.0f} cm of free space above it. Check that "
            "the object is a chair standing upright (Z up) at real size.")
    seat = max(seats, key=lambda s: s.free_area)
    pts = seat.faces.reshape(-1, 3)
    angle, rect_area = _min_area_rect_angle(pts[:, :2])
    axes = [np.array([np.cos(angle + k * np.pi / 2), np.sin(angle + k * np.pi / 2)]) for k in range(4)]
    rectangular = seat.area / max(rect_area, 1e-12) > SNAP_RECTANGULARITY

    # Surface rising above the seat, near it: the backrest (and armrests, which cancel).
    # The seat's area-weighted centroid, not its vertex mean: a seat triangulated unevenly (a fan,
    # a boolean cut, a dense edge) would pull a vertex mean towards its dense side and swamp the
    # backrest's signal.
    seat_area = 0.5 * np.linalg.norm(np.cross(seat.faces[:, 1] - seat.faces[:, 0], seat.faces[:, 2] - seat.faces[:, 0]),
                                     axis=1)
    centre0 = ((seat.faces[:, :, :2].mean(1) * seat_area[:, None]).sum(0) / max(float(seat_area.sum()), 1e-12)
               if seat_area.sum() > 0 else pts[:, :2].mean(0))
    reach = 0.5 * float(np.linalg.norm(np.ptp(pts[:, :2], 0))) + BACK_REACH
    rise = samples[:, 2] - seat.height
    d = samples[:, :2] - centre0
    near = (rise > BACK_MIN_RISE) & (rise < 1.2) & (np.linalg.norm(d, axis=1) < reach)
    back = (rise[near, None] * d[near]).sum(0) / max(float(rise[near].sum()), 1e-12)
    weight_area = float(near.sum()) * spacing * spacing
    has_back = bool(np.linalg.norm(back) > 0.03 and weight_area > 0.01)
    if has_back:
        raw = -back / np.linalg.norm(back)
        best = max(axes, key=lambda a: float(a @ raw))
        use_axis = rectangular and np.degrees(np.arccos(np.clip(best @ raw, -1, 1))) < SNAP_DEGREES
        front = best if use_axis else raw
    else:
        front = max(axes, key=lambda a: float(a @ np.array([0.0, -1.0])) - 1e-9 * float(a @ np.array([1.0, 0.0])))
    yaw = float(yaw_of_direction(front))
    # Centre: the middle of the seat's extent along its own axes.
    provisional = np.array([0.0, 0.0, floor, yaw])
    local = world_to_chair(pts, provisional)
    mid = (local.min(0) + local.max(0)) / 2
    centre = chair_to_world(np.array([mid[0], mid[1], 0.0]), provisional)
    pose = np.array([centre[0], centre[1], floor, yaw])
    local = world_to_chair(pts, pose)
    extent = np.stack([local[:, :2].min(0), local[:, :2].max(0)])
    return ChairEstimate(pose, seat.height - floor, extent, seat.area, has_back, size, v, f, pts)


def override(estimate: ChairEstimate, seat_point: np.ndarray, yaw: float) -> ChairEstimate:
    """The estimate with the user's seat point (world, on the seat top) and front yaw instead: the
    canonical origin goes on the floor under `seat_point`, the seat height is its height above the
    floor, the seat extent is the estimated seat surface seen from the new frame."""
    p = np.asarray(seat_point, float).reshape(3)
    pose = np.array([p[0], p[1], estimate.floor_z, float(yaw)])
    local = world_to_chair(estimate.seat_points, pose)
    extent = np.stack([local[:, :2].min(0), local[:, :2].max(0)])
    return ChairEstimate(pose, float(p[2] - estimate.floor_z), extent, estimate.seat_area, estimate.has_back,
                         estimate.size, estimate.vertices, estimate.faces, estimate.seat_points)


def chair_field(estimate: ChairEstimate) -> MeshField:
    """The MeshField of the chair in its canonical frame (what the rollout and ContactNet use)."""
    return MeshField.for_mesh(estimate.canonical_vertices(), estimate.faces)


def sit_target(estimate: ChairEstimate, field: MeshField, body: Body) -> np.ndarray:
    """The seated pelvis goal (world (3,)): PELVIS_SEAT_CLEARANCE_FRACTION * height above the seat top
    over the seat's middle line, as deep as the backrest allows (the lower back clear of it by
    BACK_CLEARANCE_FRACTION * height) and no deeper than the thigh allows; `field` is the chair's
    MeshField in the canonical frame."""
    h = body.height
    z = estimate.seat_height + PELVIS_SEAT_CLEARANCE_FRACTION * h
    y_front, y_back = float(estimate.seat_extent[0, 1]), float(estimate.seat_extent[1, 1])
    ys = np.linspace(y_front + 0.1, max(y_back, y_front + 0.1), 60)
    probe = np.stack([np.zeros_like(ys), ys, np.full_like(ys, z + 0.05)], -1)
    free = field.signed_distance(probe) > BACK_CLEARANCE_FRACTION * h
    y_back_limit = float(ys[free].max()) if free.any() else y_front + 0.12
    y_knee_limit = y_front + 0.93 * body.bone_length("L_Knee") - 0.06
    y = max(min(y_back_limit, y_knee_limit) - 0.015, y_front + 0.12)  # the capture's mean jitter: -1.5 cm
    return estimate.to_world(np.array([0.0, y, z]))
