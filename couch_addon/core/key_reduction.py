"""Fewer keys on a baked channel, within an error bound, so an animator can edit the take.

A bake keys every frame (99 F-curves x 480 keys for 16 s). A channel is the 3 or 4 F-curves of
one bone property (a rotation or the pelvis location); its error is what the animator sees
(`channel_error`): the angle between the rotations (quaternions normalised, as Blender does for
the pose), or the world distance of the location (times the armature's scale). Euler angles use
the sum of the three angle errors, which bounds the rotation's error in any order.

`keep_linear` keeps the keys a Douglas-Peucker split needs so that linear interpolation between
them is within the tolerance at every original key time; `keep_constant` keeps a key wherever a
stepped curve holding the last kept value would leave it. Both keep the first and the last key,
so a reduced take spans the same frames. `keep_channel` reduces each curve of a channel on its
own (fewer keys than one set of frames for the whole bone: 21 % against 32 % of a 16 s bake) with
a share of the tolerance, then checks the channel's own error at every key time and puts keys
back, on all its curves, at the worst frame of each stretch that leaves the bound.
Bezier curves depend on Blender's handles, so the add-on refines that start against Blender's
own evaluation the same way (`blender/bake.py`, `edit_curves`).

A per-channel bound is per bone: errors add up along a limb and grow with its length. With an
effector bound, `keep_effectors` then puts keys back until forward kinematics of the curves as
keyed keeps the palms and feet within a distance (e.g. 5 mm) of the full bake's at every frame.

numpy only (no bpy).
"""

from __future__ import annotations

from collections.abc import Callable, Collection

import numpy as np

ROTATIONS = ("rotation_quaternion", "rotation_euler", "rotation_axis_angle")
Error = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _max_abs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a - b).max(-1)


def _quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between the rotations of quaternions (..., 4), which need not be unit length."""
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    b = np.where(np.sum(a * b, -1, keepdims=True) < 0, -b, b)
    return 4.0 * np.arctan2(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))


def _axis_angle_quat(v: np.ndarray) -> np.ndarray:
    """(angle, x, y, z) -> quaternion (w, x, y, z), the axis normalised (Blender's reading)."""
    axis = v[..., 1:]
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = np.where(n > 1e-12, axis / np.maximum(n, 1e-12), np.array([0.0, 0.0, 1.0]))
    half = v[..., :1] / 2
    return np.concatenate([np.cos(half), np.sin(half) * axis], -1)


def channel_error(prop: str, scale: float = 1.0) -> Error:
    """The error between an approximation and the exact values (..., C) of a channel `prop`
    (rotation_quaternion, rotation_euler, rotation_axis_angle: radians; location: metres in the
    world for an armature of world `scale`; anything else: the largest component difference)."""
    if prop == "rotation_quaternion":
        return _quat_angle
    if prop == "rotation_euler":
        return lambda a, b: np.abs(a - b).sum(-1)
    if prop == "rotation_axis_angle":
        return lambda a, b: _quat_angle(_axis_angle_quat(a), _axis_angle_quat(b))
    if prop == "location":
        return lambda a, b: np.linalg.norm(a - b, axis=-1) * float(scale)
    return _max_abs


def channel_bound(prop: str, angle: float, distance: float) -> float:
    """The tolerance of a channel: `angle` for rotations, `distance` for the location, else 0 (kept whole)."""
    if prop in ROTATIONS:
        return max(0.0, float(angle))
    if prop == "location":
        return max(0.0, float(distance))
    return 0.0


def _as_channels(y: np.ndarray) -> np.ndarray:
    y = np.asarray(y, float)
    return y[:, None] if y.ndim == 1 else y


def keep_linear(x: np.ndarray, y: np.ndarray, tolerance: float, error: Error = _max_abs) -> np.ndarray:
    """Boolean mask (N,) of the samples (x increasing; y (N,) or (N, C)) to keep so that linear
    interpolation between the kept ones is within `tolerance` of every sample by `error`; the first
    and last are always kept."""
    x, y = np.asarray(x, float), _as_channels(y)
    n = len(y)
    keep = np.zeros(n, bool)
    if n == 0:
        return keep
    keep[[0, -1]] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        t = ((x[a + 1:b] - x[a]) / (x[b] - x[a]))[:, None]
        err = error(y[a] + t * (y[b] - y[a]), y[a + 1:b])
        k = int(np.argmax(err))
        if err[k] > tolerance:
            m = a + 1 + k
            keep[m] = True
            stack += [(a, m), (m, b)]
    return keep


def keep_constant(y: np.ndarray, tolerance: float, error: Error = _max_abs) -> np.ndarray:
    """Boolean mask (N,) of the samples (y (N,) or (N, C)) a stepped (constant) channel needs: a key
    wherever the value moved more than `tolerance` by `error` from the last kept one; the first and
    last are always kept (the take keeps its length)."""
    y = _as_channels(y)
    keep = np.zeros(len(y), bool)
    if len(y) == 0:
        return keep
    held = 0
    keep[0] = True
    while True:
        err = error(np.broadcast_to(y[held], y[held + 1:].shape), y[held + 1:])
        over = np.flatnonzero(err > tolerance)
        if not len(over):
            break
        held = held + 1 + int(over[0])
        keep[held] = True
    keep[-1] = True
    return keep


# The share of a channel's tolerance each of its curves gets at first: the components' errors
# rarely peak together, so a first pass with more than a worst-case share (a quaternion's angle is
# up to about 4x a component's error) and a few keys put back keeps fewest keys. These shares kept
# fewest on a 16 s bake (1.4 / 2 / 2.6 / 3.2 for quaternions: 23.9 / 21.4 / 20.9 / 22.4 %).
_FIRST_SHARE = {"rotation_quaternion": 2.6, "rotation_euler": 2.0, "rotation_axis_angle": 3.0, "location": 1.4}


def first_share(prop: str) -> float:
    """The divisor of the tolerance each curve of channel `prop` is first reduced with."""
    return _FIRST_SHARE.get(prop, 1.0)


def add_worst(keep: np.ndarray, err: np.ndarray, tolerance: float) -> bool:
    """Put keys back (on every curve of `keep` (N, C)) at the worst frame of each run of consecutive
    frames whose channel error `err` (N,) exceeds `tolerance`; False when none does."""
    bad = err > tolerance
    if not bad.any():
        return False
    edges = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
        keep[a + int(np.argmax(err[a:b]))] = True
    return True


def _played(x: np.ndarray, y: np.ndarray, keep: np.ndarray, constant: bool) -> np.ndarray:
    """What curves keyed at `keep` (N, C) play at the times x: linear or stepped between keys."""
    out = np.empty_like(y)
    for i in range(y.shape[1]):
        idx = np.flatnonzero(keep[:, i])
        if constant:
            out[:, i] = y[idx[np.searchsorted(idx, np.arange(len(x)), side="right") - 1], i]
        else:
            out[:, i] = np.interp(x, x[idx], y[idx, i])
    return out


def keep_channel(x: np.ndarray, y: np.ndarray, tolerance: float, error: Error, constant: bool = False,
                 share: float = 2.0) -> np.ndarray:
    """Boolean mask (N, C) of the keys each curve of a channel y (N, C) keeps so that the channel
    plays (linear, or stepped with `constant`) within `tolerance` by `error` at every sample."""
    y = _as_channels(y)
    part = tolerance / max(share, 1.0)
    keep = np.stack([keep_constant(y[:, i], part) if constant else keep_linear(x, y[:, i], part)
                     for i in range(y.shape[1])], -1)
    while add_worst(keep, error(_played(x, y, keep, constant), y), tolerance):
        pass
    return keep


# ------------------------------------------------------------------ end-effector bound

def played_values(x: np.ndarray, y: np.ndarray, keep: np.ndarray, constant: bool = False) -> np.ndarray:
    """What curves y (N, C) keyed only at `keep` (N, C) play at the times x (linear or stepped)."""
    return _played(np.asarray(x, float), _as_channels(y), keep, constant)


def _axis(axis: str, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(angle), np.zeros_like(angle)
    rows = {"X": [[o, z, z], [z, c, -s], [z, s, c]], "Y": [[c, z, s], [z, o, z], [-s, z, c]],
            "Z": [[c, -s, z], [s, c, z], [z, z, o]]}[axis]
    return np.moveaxis(np.array(rows), [0, 1], [-2, -1])


def rotation_matrices(prop: str, values: np.ndarray, order: str = "XYZ") -> np.ndarray:
    """The rotations (N, 3, 3) a pose bone plays from its channel `prop`'s values (N, C), as Blender
    reads them: quaternions normalised, Euler angles in `order` (the first axis applied first),
    axis-angle (angle, axis) with the axis normalised."""
    from .skeleton import quat_to_matrix

    v = np.asarray(values, float)
    if prop == "rotation_quaternion":
        return quat_to_matrix(v)
    if prop == "rotation_axis_angle":
        return quat_to_matrix(_axis_angle_quat(v))
    if prop == "rotation_euler":
        out = np.tile(np.eye(3), (len(v), 1, 1))
        for axis in order:
            out = _axis(axis, v[:, "XYZ".index(axis)]) @ out
        return out
    raise ValueError(f"not a rotation channel: {prop}")


def _fk(rel: np.ndarray, root: np.ndarray, parents: np.ndarray, offsets: np.ndarray, tips: np.ndarray
        ) -> np.ndarray:
    """Joint positions (N, J, 3) and tip points (N, J, 3) of rotations rel (N, J, 3, 3) (joint 0's
    world rotation, the others relative to their parent) from root positions (N, 3): joint j at its
    parent plus the parent's rotation times offsets[j]; tip j at joint j plus its rotation times tips[j]."""
    n, j_count = rel.shape[:2]
    glob = np.empty_like(rel)
    pos = np.empty((n, j_count, 3))
    glob[:, 0], pos[:, 0] = rel[:, 0], root
    for j in range(1, j_count):
        p = int(parents[j])
        glob[:, j] = glob[:, p] @ rel[:, j]
        pos[:, j] = pos[:, p] + glob[:, p] @ offsets[j]
    return pos + np.einsum("njab,jb->nja", glob, tips)


def _spaced(frames: list[int], gap: int) -> list[int]:
    """The frames of `frames` (best first) kept in order, skipping any within `gap` of one kept."""
    out: list[int] = []
    for f in frames:
        if all(abs(f - g) > gap for g in out):
            out.append(f)
    return out


def restore_effectors(full: np.ndarray, played: Callable[[], np.ndarray], chains: list[list[np.ndarray]],
                      tolerance: float, slide: tuple[float, float] | None = None,
                      sliding: np.ndarray | None = None) -> int:
    """Put keys back into the key masks of `chains` (changed in place) until the end effectors of the
    curves as keyed stay within `tolerance` (metres) of the full curves' positions `full` (N, E, 3) at
    every sample and, with `slide` = (still, most), a planted effector stays planted; returns the keys
    added.

    `played()` gives the effectors' positions (N, E, 3) of the curves as their masks key them now (it is
    called again after every change: linear interpolation, or Blender's own evaluation of Bezier curves);
    chains[e] lists the masks (N, C) of the curves effector e moves with (the chain from the root).
    Where a run of samples leaves the bound, keys go back at its worst sample on the chains of the
    effectors past it there. Planted: an effector the full curves move less than `still` between two
    samples; its played step may then differ from the full one by at most `most` (a bound on the
    drift's speed: within the distance bound the error can still wobble from frame to frame, and a
    seated foot that wobbles 1 mm a frame slides 3 cm/s). Where it differs by more, a key goes back at
    the step's end whose chain lacks fewest keys, at most one in any 3 samples per pass. `sliding` (E,)
    picks the effectors the slide bound is for (default: all)."""
    full = np.asarray(full, float)
    planted = None
    if slide is not None:
        planted = np.linalg.norm(np.diff(full, axis=0), axis=-1) < slide[0]        # (N - 1, E)
        if sliding is not None:
            planted &= np.asarray(sliding, bool)[None]
    added = 0

    def put(t: int, effectors: np.ndarray) -> None:
        nonlocal added
        seen: set[int] = set()
        for e in effectors:
            for mask in chains[int(e)]:
                if id(mask) not in seen:
                    seen.add(id(mask))
                    added += int((~mask[t]).sum())
                    mask[t] = True

    while True:
        drift = played() - full                                        # (N, E, 3)
        err = np.linalg.norm(drift, axis=-1)                           # (N, E)
        worst = err.max(-1)
        bad = worst > tolerance
        fixes: list[tuple[int, np.ndarray]] = []
        if bad.any():
            edges = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
            for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
                t = a + int(np.argmax(worst[a:b]))
                fixes.append((t, np.flatnonzero(err[t] > tolerance)))
        if planted is not None:
            step = np.linalg.norm(np.diff(drift, axis=0), axis=-1)    # (N - 1, E)
            over = planted & (step > slide[1])
            for e in np.flatnonzero(over.any(0)):
                steps = np.flatnonzero(over[:, e])
                steps = steps[np.argsort(-step[steps, e])]
                missing = np.array([sum(int((~m[f]).sum()) for m in chains[e]) for f in range(len(full))])
                # The end whose chain lacks fewest keys: a key on some of a chain's curves alone (a noisy
                # value the others do not compensate) is what makes the end jump.
                ends = [int(t) + int((missing[t + 1], -err[t + 1, e]) < (missing[t], -err[t, e])) for t in steps]
                fixes += [(t, np.array([e])) for t in _spaced(ends, 2)]
        if not fixes:
            return added
        before = added
        for t, effectors in fixes:
            put(t, effectors)
        if added == before:    # every key there already: nothing left to put back
            return added


def keep_effectors(x: np.ndarray, rotations: dict[int, np.ndarray], to_rotation: dict[int, Callable[[np.ndarray],
                   np.ndarray]], root: np.ndarray, to_root: Callable[[np.ndarray], np.ndarray], parents: np.ndarray,
                   offsets: np.ndarray, effectors: dict[int, np.ndarray], tolerance: float,
                   keep: dict[int, np.ndarray], keep_root: np.ndarray, constant: bool = False,
                   play: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                   slide: tuple[float, float] | None = None, sliding: Collection[int] | None = None) -> int:
    """Put keys back into the per-channel masks `keep` (joint -> (N, C)) and `keep_root` (N, 3) until
    the end effectors of the curves as keyed stay within `tolerance` (metres) of the full curves'
    at every sample (and, with `slide`, planted ones among the joints `sliding` (default: all) stay
    planted: `restore_effectors`); returns the keys added.

    A channel's bound is per bone, so small rotation errors add up along a limb (0.05 deg on each of
    six bones from the pelvis is about 2 mm at the hand, and more on a rig scaled up): this bounds what
    the animator sees, the palms and feet. The pose is forward kinematics of the channels: joint j's
    values rotations[j] (N, C) (a joint without values stays at rest relative to its parent) map to its
    rotation relative to its parent by to_rotation[j] (values -> (N, 3, 3); joint 0: its world
    rotation), the root location channel `root` (N, 3) to world positions by `to_root`; joint j sits at
    its parent plus the parent's rotation times offsets[j]; effector j is the point effectors[j] (3,)
    in joint j's frame. `play(values, mask)` is what a channel's curves keyed at `mask` play at the
    samples (default: linear, or stepped with `constant`; Blender's evaluation for Bezier keys). Where
    a run of samples leaves the bound, keys go back at its worst sample on every channel of the chain
    from the root to the worst effector there, until none does."""
    x = np.asarray(x, float)
    n, j_count = len(x), len(parents)
    if play is None:
        play = lambda values, mask: played_values(x, values, mask, constant)   # noqa: E731
    eff = sorted(effectors)
    tips = np.zeros((j_count, 3))
    for j in eff:
        tips[j] = effectors[j]
    chains = []
    for j in eff:
        chain, k = [], j
        while k >= 0:
            chain.append(k)
            k = int(parents[k]) if k > 0 else -1
        chains.append([keep[c] for c in chain if c in rotations] + [keep_root])

    def pose(played: bool) -> np.ndarray:
        rel = np.tile(np.eye(3), (n, j_count, 1, 1))
        for j, values in rotations.items():
            rel[:, j] = to_rotation[j](play(values, keep[j]) if played else values)
        r = to_root(play(root, keep_root) if played else root)
        return _fk(rel, r, parents, offsets, tips)[:, eff]

    return restore_effectors(pose(False), lambda: pose(True), chains, tolerance, slide,
                             None if sliding is None else np.array([j in sliding for j in eff]))
