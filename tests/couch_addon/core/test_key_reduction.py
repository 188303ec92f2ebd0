"""Key reduction (numpy): the kept keys reproduce every sample within the tolerance, by the channel's
own error (rotation angle, world distance), and fewer are kept the smoother the curve is."""

from __future__ import annotations

import math

import numpy as np

from couch_addon.core.key_reduction import (
    channel_bound,
    channel_error,
    first_share,
    keep_channel,
    keep_constant,
    keep_linear,
)
from couch_addon.core.resample import slerp_quats


def held(y: np.ndarray, keep: np.ndarray) -> np.ndarray:
    return y[np.flatnonzero(keep)][np.searchsorted(np.flatnonzero(keep), np.arange(len(y)), side="right") - 1]


def test_linear_reduction_is_within_the_tolerance_at_every_sample() -> None:
    rng = np.random.default_rng(0)
    x = np.arange(480.0)
    for y in (np.sin(x / 40.0), np.cumsum(rng.normal(0, 0.01, 480)), np.where(x < 200, 0.0, 1.0)):
        for tol in (1e-4, 1e-3, 1e-2):
            keep = keep_linear(x, y, tol)
            assert keep[0] and keep[-1]
            approx = np.interp(x, x[keep], y[keep])
            assert np.abs(approx - y).max() <= tol + 1e-12
    smooth = keep_linear(x, np.sin(x / 40.0), 1e-2).mean()
    assert smooth < 0.15, smooth          # a key every ~11 frames: the chord error h^2 k / 8 at curvature k
    assert keep_linear(x, np.full(480, 0.3), 1e-6).sum() == 2    # a constant: its two ends


def test_constant_reduction_holds_within_the_tolerance() -> None:
    x = np.arange(300.0)
    y = np.sin(x / 30.0)
    keep = keep_constant(y, 0.01)
    assert np.abs(held(y, keep) - y).max() <= 0.01 and keep[0] and keep[-1] and keep.sum() < len(x)


def test_a_quaternion_channel_is_reduced_by_its_rotation_angle() -> None:
    """A slow turn keyed as quaternions: linear (per-component, normalised by Blender) and stepped
    reductions stay within 0.1 deg of every frame's rotation, the bone's keys at shared frames."""
    rng = np.random.default_rng(1)
    t = np.linspace(0, 1, 480)
    key_q = rng.normal(size=(5, 4))
    key_q /= np.linalg.norm(key_q, axis=-1, keepdims=True)
    seg = np.minimum((t * 4).astype(int), 3)
    q = slerp_quats(key_q[seg], key_q[seg + 1], t * 4 - seg)
    x = np.arange(480.0)
    angle = math.radians(0.1)
    err = channel_error("rotation_quaternion")
    keep = keep_linear(x, q, angle, err)
    approx = np.stack([np.interp(x, x[keep], q[keep, i]) for i in range(4)], -1)
    assert err(approx, q).max() <= angle and keep.mean() < 0.5
    stepped = keep_constant(q, angle, err)
    assert err(held(q, stepped), q).max() <= angle
    # Each curve on its own keys (keep_channel; on real motion that keeps fewer keys, on these
    # great-circle arcs, where all four components bend together, more): still within the angle.
    own = keep_channel(x, q, angle, err, share=first_share("rotation_quaternion"))
    played = np.stack([np.interp(x, x[own[:, i]], q[own[:, i], i]) for i in range(4)], -1)
    assert err(played, q).max() <= angle and own.mean() < 0.5 and own[[0, -1]].all()
    own_stepped = keep_channel(x, q, angle, err, constant=True, share=2.0)
    steps = np.stack([held(q[:, i], own_stepped[:, i]) for i in range(4)], -1)
    assert err(steps, q).max() <= angle and own_stepped[[0, -1]].all()


def test_channel_errors_and_bounds() -> None:
    a = np.array([[1.0, 0.0, 0.0, 0.0]])
    half = math.radians(0.05)
    b = np.array([[math.cos(half), math.sin(half), 0.0, 0.0]]) * 2.0       # length does not matter
    assert math.isclose(channel_error("rotation_quaternion")(a, b)[0], math.radians(0.1), rel_tol=1e-9)
    assert math.isclose(channel_error("rotation_quaternion")(a, -b)[0], math.radians(0.1), rel_tol=1e-9)
    aa = channel_error("rotation_axis_angle")(np.array([[0.3, 0, 0, 2.0]]), np.array([[0.31, 0, 0, 1.0]]))
    assert math.isclose(aa[0], 0.01, rel_tol=1e-9)
    assert math.isclose(channel_error("rotation_euler")(np.zeros((1, 3)), np.array([[0.1, -0.2, 0.05]]))[0], 0.35)
    assert math.isclose(channel_error("location", 0.01)(np.zeros((1, 3)), np.array([[3.0, 4.0, 0.0]]))[0], 0.05)
    assert channel_bound("rotation_euler", 0.1, 0.001) == 0.1 and channel_bound("location", 0.1, 0.001) == 0.001
    assert channel_bound("scale", 0.1, 0.001) == 0.0


def test_effector_bound_by_forward_kinematics() -> None:
    """A random smooth motion on the SMPL body: per-bone reduction at 1 deg moves the hands and feet
    centimetres; keep_effectors puts keys back until FK of the curves as keyed keeps them within 5 mm
    of the full motion (checked with the skeleton's own FK), keeping far fewer keys than every frame."""
    from couch_addon.core.key_reduction import channel_error, keep_channel, keep_effectors, played_values
    from couch_addon.core.skeleton import (
        JOINT_INDEX,
        PARENTS,
        forward_kinematics,
        make_body,
        matrix_to_quat,
        quat_to_matrix,
    )

    body = make_body(1.75)
    rng = np.random.default_rng(4)
    n = 150
    x = np.arange(n, dtype=float)
    knots = rng.normal(0.0, 0.5, (6, 24, 3))
    t = np.linspace(0, 5, n)
    aa = np.stack([np.stack([np.interp(t, np.arange(6), knots[:, j, a]) for a in range(3)], -1)
                   for j in range(24)], 1)
    from couch_addon.core.skeleton import axis_angle_to_matrix

    quats = matrix_to_quat(axis_angle_to_matrix(aa))
    for j in range(24):                        # sign-continuous, as the bake keys them
        for f in range(1, n):
            if np.dot(quats[f, j], quats[f - 1, j]) < 0:
                quats[f, j] *= -1
    root = np.stack([np.linspace(0, 2, n), np.sin(t), 0.9 + 0.05 * np.cos(t)], -1)
    angle = np.radians(1.0)
    keep = {j: keep_channel(x, quats[:, j], angle, channel_error("rotation_quaternion")) for j in range(24)}
    keep_root = keep_channel(x, root, 0.001, channel_error("location"))
    ends = [JOINT_INDEX[j] for j in ("L_Hand", "R_Hand", "L_Foot", "R_Foot", "L_Ankle", "R_Ankle")]

    def ends_of(k: dict[int, np.ndarray], kr: np.ndarray) -> np.ndarray:
        local = np.stack([quat_to_matrix(played_values(x, quats[:, j], k[j])) for j in range(24)], 1)
        return forward_kinematics(local, played_values(x, root, kr), body.offsets)[1][:, ends]

    full = forward_kinematics(quat_to_matrix(quats), root, body.offsets)[1][:, ends]
    before = np.linalg.norm(ends_of(keep, keep_root) - full, axis=-1).max()
    keys_before = sum(int(k.sum()) for k in keep.values()) + int(keep_root.sum())
    added = keep_effectors(x, {j: quats[:, j] for j in range(24)}, {j: quat_to_matrix for j in range(24)}, root,
                           lambda v: v, np.asarray(PARENTS), body.offsets, {e: np.zeros(3) for e in ends}, 0.005,
                           keep, keep_root)
    after = np.linalg.norm(ends_of(keep, keep_root) - full, axis=-1).max()
    keys_after = sum(int(k.sum()) for k in keep.values()) + int(keep_root.sum())
    print(f"1 deg per bone: ends {before * 1000:.1f} mm, {keys_before} keys; + 5 mm bound: {after * 1000:.2f} mm, "
          f"{keys_after} keys of {24 * 4 * n + 3 * n}")
    assert before > 0.01 and after <= 0.005
    assert added == keys_after - keys_before > 0 and keys_after < 0.5 * (24 * 4 * n + 3 * n)
