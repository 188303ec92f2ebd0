"""Editable curves in the real bpy module: the interpolation the animator chooses, and key reduction
whose pose stays within its bound of the full bake at every frame (Blender's evaluated pose)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from tests.couch_addon.blender.test_studio import ready_scene  # noqa: E402

pytestmark = pytest.mark.usefixtures("addon")
ANGLE, DISTANCE = math.radians(0.1), 0.001


def pose_at_every_frame(arm: bpy.types.Object, action: bpy.types.Action) -> tuple[np.ndarray, np.ndarray]:
    """Every bone's basis matrix (F, B, 4, 4) and world head (F, B, 3) at each frame the action keys."""
    from couch_addon.blender.bake import use_take

    use_take(arm, action)
    first, last = (int(round(f)) for f in action.frame_range)
    basis, heads = [], []
    m = np.array(arm.matrix_world)
    for f in range(first, last + 1):
        bpy.context.scene.frame_set(f)
        basis.append([np.array(pb.matrix_basis) for pb in arm.pose.bones])
        heads.append([np.array(pb.head) @ m[:3, :3].T + m[:3, 3] for pb in arm.pose.bones])
    return np.array(basis), np.array(heads)


def rotation_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (radians) between the rotations of matrices (..., 4, 4)."""
    r = np.swapaxes(a[..., :3, :3], -1, -2) @ b[..., :3, :3]
    cos = (np.trace(r, axis1=-2, axis2=-1) - 1) / 2
    sin = np.linalg.norm(np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                                   r[..., 1, 0] - r[..., 0, 1]], -1), axis=-1) / 2
    return np.arctan2(sin, cos)


def keys_and_interpolations(action: bpy.types.Action) -> tuple[int, set[str]]:
    from couch_addon.blender.bake import action_fcurves

    curves = action_fcurves(action)
    return sum(len(fc.keyframe_points) for fc in curves), {k.interpolation for fc in curves
                                                           for k in fc.keyframe_points}


def test_reduced_keys_stay_within_the_bound_at_every_frame(addon: Any) -> None:
    """A 16 s bake (480 frames at 30 fps) on a rig with quaternion, Euler and axis-angle bones."""
    from couch_addon.blender.bake import edit_curves

    s = addon
    ready_scene(s, seconds=16.0)
    assert bpy.ops.couch.create_body() == {"FINISHED"}
    arm = s.armature
    arm.pose.bones["L_Shoulder"].rotation_mode = "XYZ"
    arm.pose.bones["R_Elbow"].rotation_mode = "AXIS_ANGLE"
    assert bpy.ops.couch.bake() == {"FINISHED"}
    full = arm.animation_data.action
    n_keys, modes = keys_and_interpolations(full)
    assert modes == {"LINEAR"} and tuple(full["couch_keys"]) == (n_keys, n_keys)
    frames = int(round(full.frame_range[1] - full.frame_range[0])) + 1
    assert frames == 480
    pelvis = [pb.name for pb in arm.pose.bones].index("Pelvis")

    kept = {}
    for interpolation in ("LINEAR", "BEZIER", "CONSTANT"):
        reference = full.copy()
        assert edit_curves(reference, interpolation) == (n_keys, n_keys)      # no tolerance: every key
        ref_basis, ref_heads = pose_at_every_frame(arm, reference)
        reduced = full.copy()
        k, total = edit_curves(reduced, interpolation, ANGLE, DISTANCE)
        assert tuple(reduced.frame_range) == tuple(full.frame_range)          # the take keeps its length
        assert total == n_keys and keys_and_interpolations(reduced) == (k, {interpolation})
        basis, heads = pose_at_every_frame(arm, reduced)
        rot = rotation_error(basis, ref_basis)
        loc = np.linalg.norm(basis[:, pelvis, :3, 3] - ref_basis[:, pelvis, :3, 3], axis=-1)
        drift = np.linalg.norm(heads - ref_heads, axis=-1)
        kept[interpolation] = k / total
        print(f"{interpolation}: {k}/{total} keys kept ({100 * k / total:.1f}%), worst bone rotation "
              f"{math.degrees(rot.max()):.4f} deg, pelvis {loc.max() * 1000:.3f} mm, joint drift "
              f"{drift.max() * 1000:.2f} mm")
        assert rot.max() <= ANGLE * 1.001, (interpolation, math.degrees(rot.max()))
        assert loc.max() <= DISTANCE * 1.001, (interpolation, loc.max())
        assert drift.max() < 0.02      # errors add up along a chain: 0.1 deg per joint, a few mm at the hands
    # The share of keys a 0.1° / 1 mm bound keeps depends on the motion: 18 / 21 / 29 % with the
    # session-6 PoseNet, 27 / 32 / 50 % with session 7's (its seated body drifts more: median joint
    # speed 0.058 against 0.047 deg/frame on the report's 10 scenes; frame-to-frame jerk is not higher).
    assert kept["LINEAR"] < 0.35 and kept["BEZIER"] < 0.4 and kept["CONSTANT"] < 0.6, kept
    # Without reduction a Bezier or stepped take plays the full bake's pose on every frame.
    ref_basis, _ = pose_at_every_frame(arm, full)
    stepped = full.copy()
    edit_curves(stepped, "CONSTANT")
    np.testing.assert_allclose(pose_at_every_frame(arm, stepped)[0], ref_basis, atol=1e-5)


def test_bake_uses_the_chosen_interpolation_and_reduction(addon: Any) -> None:
    from couch_addon.blender import operators as ops
    from couch_addon.blender.bake import edit_curves
    from tests.couch_addon.blender.test_addon_errors import _call

    s = addon
    ready_scene(s, seconds=3.0)
    assert (s.key_interpolation, s.key_reduce) == ("LINEAR", False)
    assert abs(s.key_angle_tolerance - ANGLE) < 1e-9 and s.key_distance_tolerance == pytest.approx(DISTANCE)
    s.key_interpolation, s.key_reduce = "BEZIER", True
    result, reports = _call(ops.COUCH_OT_bake)
    assert result == {"FINISHED"}, reports
    action = s.armature.animation_data.action
    n, modes = keys_and_interpolations(action)
    kept, total = action["couch_keys"]
    assert modes == {"BEZIER"} and n == kept < total
    assert f"{100 * kept / total:.0f}% of the keys kept" in reports[0][1], reports
    with pytest.raises(ValueError, match="interpolation"):
        edit_curves(action, "SMOOTH")


def test_palms_and_feet_bound_on_a_real_bake(addon: Any) -> None:
    """A 16 s bake on the add-on's rig (an Euler elbow, an axis-angle knee) reduced per bone at 0.5 deg
    lets the palms and feet drift more than 5 mm (errors add up along the limbs); with the 5 mm palms &
    feet bound Blender's evaluated palms, ankles and toes stay within 5 mm of the full bake at every
    frame, with fewer keys than 0.05 deg and about as many as the per-bone default (0.1 deg: within
    10 %; since planted feet also may not slide, 19.5 % against 20.7 % of the keys on this motion)."""
    s = addon
    ready_scene(s, seconds=16.0)
    assert bpy.ops.couch.create_body() == {"FINISHED"}
    arm = s.armature
    arm.pose.bones["L_Elbow"].rotation_mode = "YXZ"            # Euler and axis-angle bones on the chains
    arm.pose.bones["R_Knee"].rotation_mode = "AXIS_ANGLE"
    ends = ("L_Hand", "R_Hand", "L_Ankle", "R_Ankle", "L_Foot", "R_Foot")

    def positions(action: bpy.types.Action) -> np.ndarray:
        return pose_at_every_frame(arm, action)[1][:, [arm.pose.bones.find(b) for b in ends]]

    s.key_reduce = False
    assert bpy.ops.couch.bake() == {"FINISHED"}
    full = positions(arm.animation_data.action)
    results = {}
    for label, angle, bound in (("0.05 deg", 0.05, 0.0), ("0.1 deg (default)", 0.1, 0.0),
                                ("0.5 deg", 0.5, 0.0), ("0.5 deg + 5 mm", 0.5, 0.005)):
        s.key_reduce, s.key_angle_tolerance, s.key_effector_tolerance = True, math.radians(angle), bound
        assert bpy.ops.couch.bake() == {"FINISHED"}
        action = arm.animation_data.action
        kept, total = action["couch_keys"]
        err = float(np.linalg.norm(positions(action) - full, axis=-1).max())
        results[label] = (kept, total, err, int(action.get("couch_effector_keys", 0)))
    for label, (kept, total, err, added) in results.items():
        print(f"{label}: {kept} of {total} keys ({100 * kept / total:.1f} %), palms/feet worst {err * 1000:.2f} mm"
              f"{f', {added} keys put back for them' if added else ''}")
    assert results["0.5 deg"][2] > 0.005                     # the per-bone bound alone: the ends drift
    kept, _, err, added = results["0.5 deg + 5 mm"]
    assert err <= 0.005 and added > 0
    assert kept < results["0.05 deg"][0] and results["0.1 deg (default)"][0] < results["0.05 deg"][0]
    assert kept < 1.1 * results["0.1 deg (default)"][0]


def test_palms_and_feet_bound_on_a_mixamo_rig(addon: Any) -> None:
    """The same bound on a retargeted rig (Mixamo names, rest pose turned onto SMPL's): its palm
    bones (middle fingers), feet and toes within 5 mm of the full bake where 0.5 deg alone moves
    them about a centimetre."""
    from couch_addon.blender.rig import find_rig
    from couch_addon.core.skeleton import JOINT_INDEX
    from tests.couch_addon.blender.test_humanoid_rigs import humanoid_rig
    from tests.couch_addon.core.test_retarget_map import MIXAMO

    s = addon
    ready_scene(s, seconds=12.0)
    arm = humanoid_rig(MIXAMO, name="Mix")
    s.armature = arm
    info = find_rig(arm)
    ends = [*info.palms, *(info.bone_names[JOINT_INDEX[j]] for j in ("L_Ankle", "R_Ankle", "L_Foot", "R_Foot"))]

    def positions() -> np.ndarray:
        return pose_at_every_frame(arm, arm.animation_data.action)[1][:, [arm.pose.bones.find(b) for b in ends]]

    s.key_reduce = False
    assert bpy.ops.couch.bake() == {"FINISHED"}
    full = positions()
    errors = []
    for bound in (0.0, 0.005):
        s.key_reduce, s.key_angle_tolerance, s.key_effector_tolerance = True, math.radians(0.5), bound
        assert bpy.ops.couch.bake() == {"FINISHED"}
        errors.append(float(np.linalg.norm(positions() - full, axis=-1).max()))
        kept, total = arm.animation_data.action["couch_keys"]
        print(f"mixamo 0.5 deg{' + 5 mm' if bound else ''}: {kept} of {total} keys, palms/feet worst "
              f"{errors[-1] * 1000:.2f} mm")
    assert errors[0] > 0.005 and errors[1] <= 0.005
