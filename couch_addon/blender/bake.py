"""Key SMPL motion (local rotations + pelvis position) onto an armature as a new Action.

Slotted actions (Blender 4.4+): the action gets a slot for the armature object and one channelbag
of F-curves; keys are written with `keyframe_points.foreach_set`, never per-key inserts. An
existing action is never touched: every bake makes a new one and assigns it; an action the bake
replaces that the add-on did not make gets a fake user, so saving the file does not drop it.

Takes. Every bake is a take: its action has a fake user (it survives save and reopen with no user)
and records the rig it was made for and what made it (`couch_take_rig`, `couch_take_info`);
`takes_for(arm)` lists them (and the rig's own action a bake replaced), `use_take` puts one back on
the rig with its slot. Nothing is deleted: a studio removes takes it does not want itself.

Rotation modes. A bone keeps its rotation mode: quaternion bones get `rotation_quaternion` keys,
Euler bones `rotation_euler` keys in their own order (each frame's Euler the one nearest the
previous frame's, so curves never jump by 2 pi) and axis-angle bones `rotation_axis_angle` keys. An
action keyed before the bake therefore still means what it meant: switching the mode would make its
Euler curves dead and the bone play the quaternion left behind. Nothing else on the rig changes.

Rotation conversion. The motion is in the world: G_j, the joints' world rotations (rest = identity,
the body's rest offsets in world axes, facing -Y), with the locals L_j = G_parent^T G_j. The rig's
rest pose, in armature space, is SMPL's rest up to a rotation C from armature space to the canonical
character frame (`rig.rest_frame`: identity for the add-on's own rig, the Y-up-to-Z-up turn for an
FBX / Unity-style SMPL-X rig). Let W be the armature object's world rotation (its scale s taken
out) and Y = W C^T the character's rest frame in the world. Posing each joint to the armature
rotation A_j = W^T G_j C turns bone j's world rest orientation W B_j (B_j: its rest orientation in
armature space) into G_j Y^T W B_j, so every rest offset W s (h_j - h_parent) becomes
G_parent C s (h_j - h_parent) = G_parent o_j with o_j the rig body's offsets (`find_rig(arm).body`):
the evaluated joints are numpy FK of the motion on that body, whatever the object transform.
With Blender's pose composition Q_j = Q_parent B_parent^T B_j R_j and Q_j = A_j B_j, the pose
bone's basis rotation is R_j = D_j^T L_j D_j with D_j = C B_j, the bone's rest orientation in the
canonical frame, and R_0 = D_0^T Y^T G_0 D_0 at the root. How bones point or roll does not matter;
for the SMPL add-ons' convention (bones along armature +Z, roll 0, so D_j is SMPL's Y-up frame)
R_j is exactly SMPL's own axis-angle pose in SMPL's Y-up frame. Bones the rig lacks (None, the
SMPL-X hands) are skipped; if a non-leaf joint is missing, its rotation folds into its nearest
present descendant (L_j = G_ancestor^T G_j). The pelvis keys (rotation and location) go through
`Bone.convert_local_to_pose`, so a parent bone above the pelvis (a `root` bone, at rest or posed
but not animated) and the bone's Local Location option are honoured. Bones between mapped bones
other than the pelvis's parent must stay at rest.

Rigs driven by controls (a generated Rigify rig, Auto-Rig Pro). Their mapped bones (Rigify's `ORG-`
bones) follow FK controls through helper bones and constraints, so keys go onto the controls an
animator keys (`controls`, per joint), with the IK/FK switches set to FK and keyed (`switches`). The
mapped bones' pose-space targets M_j (rotation W^T G_j C B_j, heads carried down the chain from the
pelvis) give each control's target M_j B_j^-1 R_c (R_c its rest matrix: the control moves with its
joint's bone as at rest). A control's parent is posed by constraints from other controls, so the
targets are met by evaluation: per frame, controls in order of dependence (a control depends on the
keyed controls among its parents and constraint targets, recursively), each level set from its
parents' evaluated matrices (`PoseBone.matrix`) after a depsgraph update; a control whose parent
moves rigidly with one other control (found by posing the controls at random) needs no evaluation
and is solved for all frames at once. Controls that depend on no other (Rigify's `torso`) get
location keys too; the rest rotation keys only.

IK snap (Rigify; Auto-Rig Pro's `c_hand_ik`, `c_foot_ik`, `c_toes_ik` and poles `c_arms_pole`,
`c_leg_pole` likewise). The IK controls get keys too, so that switching a limb's IK/FK to IK shows the same
pose: `hand_ik`, `foot_ik` and `toe_ik` are targets like the FK controls (each keeps its rest relation
to its `ORG-` bone, rotation and location keyed), and the poles (`upper_arm_ik_target`,
`thigh_ik_target`, location keyed, `pole_vector` keyed on) go where the IK constraint aiming at them
makes its chain bend as FK does: Blender turns the chain until its root bone's X axis turned by the
constraint's `pole_angle` points at the pole across the root-to-tip line, and keeps the chain's rest
bend relative to that axis, so the pole sits on the FK elbow's / knee's side turned by that rest
angle (0 where the rig's pole lies in the limb's plane at rest), as far off the line as at rest
(`_pole_targets`). Wrists, ankles, toes and palms then match FK within a millimetre; elbows and
knees within about 2.5 cm on Rigify (the IK chain bends in the FK plane, but Blender's IK solver
shortens Rigify's stretchy IK bones, `ik_stretch` 0.1, by about 1.3 % there) and 0.1 mm on the
Auto-Rig Pro stand-in (no stretch), whatever the pole angle.

Editable curves. Keys are LINEAR, one per frame, unless the animator chooses: `interpolation`
(LINEAR, BEZIER with auto-clamped handles, or CONSTANT) and, with `angle_tolerance` /
`distance_tolerance` above 0, key reduction (`core/key_reduction.py`): every bone's rotation stays
within the angle and the pelvis within the distance of the full bake at every frame (each curve
keeps its own keys). Bezier keys start from the linear reduction and get keys back where
Blender's own evaluation of the curves (`FCurve.evaluate`) leaves the bound, until no frame does.
With `effector_tolerance`, keys go back on the chains from the root until the palms and feet stay
within it of the full bake and a planted foot does not slide (`core.key_reduction.restore_effectors`):
forward kinematics of the mapped bones, or of the controls (each posed from its rigid parent, as
`_solve_controls` found them), of the curves as they play (Bezier: `FCurve.evaluate`).
"""

from __future__ import annotations

from collections.abc import Callable

import bpy
import numpy as np
from bpy_extras.anim_utils import action_ensure_channelbag_for_slot
from mathutils import Euler, Matrix, Quaternion, Vector

from ..core.key_reduction import (
    add_worst,
    channel_bound,
    channel_error,
    first_share,
    keep_channel,
    keep_effectors,
    played_values,
    restore_effectors,
    rotation_matrices,
)
from ..core.skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS, matrix_to_quat, quat_to_matrix
from .rig import find_rig, rest_frame, world_rotation_scale

BAKE_PROPERTY = "couch_bake"
TAKE_RIG_PROPERTY = "couch_take_rig"      # on a take: the name of the armature it was baked for
TAKE_INFO_PROPERTY = "couch_take_info"    # on a take: what made it (chair, seed, style, seconds, fps)
REPLACED_PROPERTY = "couch_replaced_on"   # on a user's action a bake replaced: the armature's name
_EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
INTERPOLATIONS = ("LINEAR", "BEZIER", "CONSTANT")
_INTERPOLATION_VALUE = {"CONSTANT": 0, "LINEAR": 1, "BEZIER": 2}   # Keyframe.interpolation's enum values
_AUTO_CLAMPED = 4                                                  # Keyframe.handle_*_type AUTO_CLAMPED


def _continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs so consecutive keys take the short way (no spins in F-curves)."""
    q = q.copy()
    for t in range(1, len(q)):
        flip = np.sum(q[t] * q[t - 1], -1) < 0
        q[t, flip] *= -1
    return q


def _rotation_keys(mode: str, quats: np.ndarray) -> tuple[str, np.ndarray]:
    """The data path and per-frame values (T, n) that key quaternions (T, 4) in a bone's rotation mode."""
    if mode in _EULER_ORDERS:
        out = np.empty((len(quats), 3))
        prev = None
        for t, q in enumerate(quats):
            e = Quaternion(q).to_euler(mode, prev) if prev is not None else Quaternion(q).to_euler(mode)
            out[t] = tuple(e)
            prev = Euler(tuple(e), mode)
        return "rotation_euler", out
    if mode == "AXIS_ANGLE":
        out = np.empty((len(quats), 4))
        for t, q in enumerate(quats):
            axis, angle = Quaternion(q).to_axis_angle()
            out[t] = (angle, *axis)
        return "rotation_axis_angle", out
    return "rotation_quaternion", quats


def _globals(local: np.ndarray) -> np.ndarray:
    glob = np.empty_like(local)
    glob[:, 0] = local[:, 0]
    for j in range(1, local.shape[1]):
        glob[:, j] = glob[:, PARENTS[j]] @ local[:, j]
    return glob


def _present_ancestor(names: list[str | None], j: int) -> int:
    p = int(PARENTS[j])
    while p >= 0 and names[p] is None:
        p = int(PARENTS[p])
    return p


def _pelvis_keys(arm: bpy.types.Object, name: str, rot_arm: np.ndarray, pos_arm: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Pose-space (armature) pelvis matrices (T, 3, 3) + heads (T, 3) to its basis quaternion and location."""
    bone = arm.data.bones[name]
    kwargs = {}
    if bone.parent is not None:
        kwargs = {"parent_matrix": arm.pose.bones[bone.parent.name].matrix,
                  "parent_matrix_local": bone.parent.matrix_local}
    quats, locs = np.empty((len(rot_arm), 4)), np.empty((len(rot_arm), 3))
    m = np.eye(4)
    for t in range(len(rot_arm)):
        m[:3, :3], m[:3, 3] = rot_arm[t], pos_arm[t]
        basis = bone.convert_local_to_pose(Matrix(m.tolist()), bone.matrix_local, invert=True, **kwargs)
        loc, rot, _ = basis.decompose()
        quats[t], locs[t] = tuple(rot), tuple(loc)
    return quats, locs


def _sources(pb: bpy.types.PoseBone, arm: bpy.types.Object) -> list[str]:
    """The bones of `arm` that pose bone `pb`'s pose is computed from: its parent and constraint targets."""
    out = [pb.parent.name] if pb.parent is not None else []
    for con in pb.constraints:
        for obj, sub in ((getattr(con, "target", None), getattr(con, "subtarget", "")),
                         (getattr(con, "pole_target", None), getattr(con, "pole_subtarget", "")),
                         *((tg.target, tg.subtarget) for tg in getattr(con, "targets", ()))):
            if obj == arm and sub:
                out.append(sub)
    return out


def _control_deps(arm: bpy.types.Object, controls: list[str]) -> dict[str, frozenset[str]]:
    """Per control, the other controls its pose is computed from (through parents and same-armature
    constraint targets, recursively)."""
    pose = arm.pose.bones
    keyed = set(controls)
    memo: dict[str, frozenset[str]] = {}

    def upstream(name: str) -> frozenset[str]:
        """The controls bone `name`'s pose depends on, itself included when it is one."""
        if name not in memo:
            memo[name] = frozenset()      # a guard against constraint cycles
            found = frozenset().union(*(upstream(n) for n in _sources(pose[name], arm) if n in pose))
            memo[name] = found | ({name} if name in keyed else frozenset())
        return memo[name]

    return {c: frozenset(d for n in _sources(pose[c], arm) if n in pose for d in upstream(n)) - {c}
            for c in controls}


def _levels(deps: dict[str, frozenset[str]], among: list[str]) -> list[list[str]]:
    """`among` grouped by dependence on each other: level k depends only on levels below k."""
    level: dict[str, int] = {}
    inside = set(among)

    def rank(c: str) -> int:
        if c not in level:
            level[c] = 0
            level[c] = 1 + max((rank(d) for d in deps[c] & inside), default=-1)
        return level[c]

    for c in among:
        rank(c)
    return [[c for c in among if level[c] == k] for k in range(max(level.values(), default=-1) + 1)]


def _rigid_parents(arm: bpy.types.Object, deps: dict[str, frozenset[str]], order: list[str]
                   ) -> dict[str, tuple[str | None, np.ndarray | None]]:
    """The controls whose parent's pose is a fixed transform X of one other control u's (or fixed):
    c -> (u, X) with parent pose = pose(u) X (u None: X is the parent's pose; X None: no parent).
    Found by posing every control at random twice and comparing with the current pose."""
    pose = arm.pose.bones
    view_layer = bpy.context.view_layer
    rank = {c: k for k, c in enumerate(order)}
    nearest = {c: max(deps[c], key=rank.__getitem__) if deps[c] else None for c in order}

    def offsets() -> tuple[dict[str, np.ndarray | None], dict[str, np.ndarray | None]]:
        """Each control's parent pose relative to its nearest keyed control, and absolute."""
        view_layer.update()
        rel: dict[str, np.ndarray | None] = {}
        absolute: dict[str, np.ndarray | None] = {}
        for c in order:
            parent, u = pose[c].parent, nearest[c]
            if parent is None:
                rel[c] = absolute[c] = None
                continue
            p = np.array(parent.matrix)
            absolute[c] = p
            rel[c] = p if u is None else np.linalg.inv(np.array(pose[u].matrix)) @ p
        return rel, absolute

    saved = {c: pose[c].matrix_basis.copy() for c in order}
    base, base_abs = offsets()
    rigid, fixed = set(order), set(order)
    rng = np.random.default_rng(0)
    try:
        for _ in range(2):
            for c in order:
                axis = Vector(rng.normal(size=3)).normalized()
                pose[c].matrix_basis = (Matrix.Translation(Vector(rng.normal(0.0, 0.2, 3)))
                                        @ Matrix.Rotation(float(rng.uniform(0.3, 0.8)), 4, axis))
            trial, trial_abs = offsets()
            rigid = {c for c in rigid if base[c] is None or np.allclose(trial[c], base[c], atol=1e-5)}
            # A parent that no keyed control moves (an IK control under the rig's root): fixed.
            fixed = {c for c in fixed if base_abs[c] is not None and np.allclose(trial_abs[c], base_abs[c], atol=1e-5)}
    finally:
        for c, m in saved.items():
            pose[c].matrix_basis = m
        view_layer.update()
    out: dict[str, tuple[str | None, np.ndarray | None]] = {c: (None, base_abs[c]) for c in order if c in fixed}
    out.update({c: (nearest[c], base[c]) for c in order if c in rigid and c not in fixed})
    return out


def _pole_chain(arm: bpy.types.Object, pole: str) -> tuple[str, str, float] | None:
    """The IK chain that aims at pole bone `pole`: (its root bone, the constraint's bone, pole_angle),
    from the first IK constraint of `arm` whose pole target is `pole`; None where none is."""
    for pb in arm.pose.bones:
        for con in pb.constraints:
            if con.type == "IK" and con.pole_target == arm and con.pole_subtarget == pole:
                root = pb
                for _ in range(con.chain_count - 1 if con.chain_count > 0 else len(pb.parent_recursive)):
                    if root.parent is None:
                        break
                    root = root.parent
                return root.name, pb.name, float(con.pole_angle)
    return None


def _pole_targets(arm: bpy.types.Object, pole: str, upper: np.ndarray, middle: np.ndarray, lower: np.ndarray,
                  rest_upper: np.ndarray, rest_middle: np.ndarray, rest_lower: np.ndarray) -> np.ndarray:
    """Pose-space matrices (T, 4, 4) for IK pole `pole` that make its IK chain bend as the FK pose
    (`upper`, `middle`, `lower`: the mapped bones' pose-space matrices (T, 4, 4), with their rests).

    Blender's IK turns the chain about its root-to-tip line until the root bone's X axis turned by
    `pole_angle` about its Y axis (X cos a + Z sin a, "up") points, across that line, at the pole,
    and bends the chain as at rest relative to that root: the middle joint stays at the rest angle
    phi from up about the line. So the pole goes at the FK middle joint's side of the FK line turned
    by phi, off the line by the rest pole's distance from it, and the IK chain bends where FK does
    (FK's own upper-bone twist, which IK sets from the pole, aside). A limb bent by FK too little to
    say its side: up where the FK pose carries the root bone. Without an IK constraint aiming at the
    pole: off the middle joint on the side the limb bends to (the rest offset turned with `upper`
    for an almost straight limb)."""
    rest_pole = np.array(arm.data.bones[pole].matrix_local)
    turn = upper[:, :3, :3] @ rest_upper[:3, :3].T
    out = np.tile(np.eye(4), (len(upper), 1, 1))
    out[:, :3, :3] = turn @ rest_pole[:3, :3]
    chain = _pole_chain(arm, pole)

    def unit(v: np.ndarray) -> np.ndarray:
        return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)

    def across(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
        axis = unit(axis)
        return v - np.sum(v * axis, -1, keepdims=True) * axis

    if chain is not None:
        root_name, tip_name, angle = chain
        bones = arm.data.bones
        rest_root, rest_tip = np.array(bones[root_name].matrix_local), np.array(bones[tip_name].matrix_local)
        tip_end = np.array([0.0, bones[tip_name].length, 0.0, 1.0])

        def up_of(root: np.ndarray) -> np.ndarray:
            return root[..., :3, 0] * np.cos(angle) + root[..., :3, 2] * np.sin(angle)

        rest_head, rest_end = rest_root[:3, 3], (rest_tip @ tip_end)[:3]
        rest_axis = unit(rest_end - rest_head)
        knee = unit(across(rest_middle[:3, 3] - rest_head, rest_axis))
        up = unit(across(up_of(rest_root), rest_axis))
        phi = float(np.arctan2(np.cross(knee, up) @ rest_axis, knee @ up))     # middle joint -> up, at rest
        distance = float(np.linalg.norm(across(rest_pole[:3, 3] - rest_head, rest_axis)))
        distance = distance if distance > 1e-6 else float(np.linalg.norm(rest_end - rest_head))
        root_m = upper @ np.linalg.inv(rest_upper) @ rest_root          # the chain as FK poses it
        head, end = root_m[:, :3, 3], (middle @ np.linalg.inv(rest_middle) @ rest_tip @ tip_end)[:, :3]
        axis = unit(end - head)
        bend = across(middle[:, :3, 3] - head, axis)
        rest_bend = float(np.linalg.norm(across(rest_middle[:3, 3] - rest_head, rest_axis)))
        k = unit(bend)
        side = k * np.cos(phi) + np.cross(axis, k) * np.sin(phi)
        straight = np.linalg.norm(bend, axis=-1, keepdims=True) < 0.05 * max(rest_bend, 1e-3)
        side = np.where(straight, unit(across(up_of(root_m), axis)), side)
        foot = head + np.sum((middle[:, :3, 3] - head) * axis, -1, keepdims=True) * axis   # nearest the joint
        out[:, :3, 3] = foot + distance * side
        return out
    rest_dir = rest_pole[:3, 3] - rest_middle[:3, 3]
    distance = float(np.linalg.norm(rest_dir))
    bend = across(middle[:, :3, 3] - upper[:, :3, 3], lower[:, :3, 3] - upper[:, :3, 3])
    fallback = turn @ rest_dir
    size = np.linalg.norm(bend, axis=-1, keepdims=True)
    rest_size = np.linalg.norm(across(rest_middle[:3, 3] - rest_upper[:3, 3], rest_lower[:3, 3] - rest_upper[:3, 3]))
    straight = size < 0.05 * max(float(rest_size), 1e-3)
    direction = np.where(straight, fallback / max(distance, 1e-9), bend / np.maximum(size, 1e-9))
    out[:, :3, 3] = middle[:, :3, 3] + distance * direction
    return out


def _solve_controls(arm: bpy.types.Object, targets: dict[str, np.ndarray], switches: list[tuple[str, str, float]],
                    located: set[str] | frozenset[str] = frozenset(),
                    rigid_out: dict[str, tuple[str | None, np.ndarray | None]] | None = None
                    ) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """Each control's basis rotation (T, 4) and, for the controls nothing keyed moves, location (T, 3)
    that put it on its pose-space target (T, 4, 4). Controls whose parent moves rigidly with one other
    control (most FK chains) are solved for every frame at once from that control's target; the others
    (parents blended by constraints, e.g. Rigify's neck and head) frame by frame, in order of
    dependence, from their parents' evaluated matrices. The armature's action is unassigned meanwhile,
    so it cannot override the pose being solved. `rigid_out` gets the rigid parents (`_rigid_parents`)."""
    pose = arm.pose.bones
    for bone, prop, value in switches:
        old = pose[bone].get(prop)
        pose[bone][prop] = bool(value) if isinstance(old, bool) else value   # Rigify's pole_vector is a bool
    ad = arm.animation_data
    saved = (ad.action, ad.action_slot) if ad is not None else (None, None)
    if ad is not None and ad.action is not None:
        ad.action = None
    controls = list(targets)
    deps = _control_deps(arm, controls)
    order = [c for group in _levels(deps, controls) for c in group]
    n = len(targets[controls[0]])
    basis = {c: np.empty((n, 4, 4)) for c in controls}
    roots = {c for c in controls if not deps[c]}
    view_layer = bpy.context.view_layer
    try:
        rigid = _rigid_parents(arm, deps, order)
        if rigid_out is not None:
            rigid_out.update(rigid)
        for c in order:                       # rigid parents: every frame from the targets
            if c not in rigid:
                continue
            u, x = rigid[c]
            bone = arm.data.bones[c]
            kwargs: dict[str, Matrix] = {}
            for t in range(n):
                if x is not None:
                    parent = x if u is None else targets[u][t] @ x
                    kwargs = {"parent_matrix": Matrix(parent.tolist()), "parent_matrix_local": bone.parent.matrix_local}
                basis[c][t] = bone.convert_local_to_pose(Matrix(targets[c][t].tolist()), bone.matrix_local,
                                                         invert=True, **kwargs)
        free = [c for c in order if c not in rigid]
        levels = _levels(deps, free)
        feeding = [c for c in order if c in rigid and any(c in deps[f] for f in free)]
        for t in range(n if free else 0):     # the others: evaluated frame by frame
            for c in feeding:
                pose[c].matrix_basis = Matrix(basis[c][t].tolist())
            for group in levels:
                view_layer.update()
                for c in group:
                    pose[c].matrix = Matrix(targets[c][t].tolist())
                    if c not in roots and c not in located:
                        pose[c].location = (0.0, 0.0, 0.0)
                    basis[c][t] = np.array(pose[c].matrix_basis)
    finally:
        if ad is not None and saved[0] is not None:
            ad.action = saved[0]
            if saved[1] is not None:
                ad.action_slot = saved[1]
    out: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
    for c in controls:
        out[c] = (matrix_to_quat(basis[c][:, :3, :3] / np.linalg.norm(basis[c][:, :3, :3], axis=1, keepdims=True)),
                  basis[c][:, :3, 3].copy() if c in roots or c in located else None)
    return out


def _write_keys(fc: bpy.types.FCurve, x: np.ndarray, y: np.ndarray, interpolation: str) -> None:
    """Replace the curve's keys by (x, y) with one interpolation (Bezier: auto-clamped handles)."""
    pts = fc.keyframe_points
    pts.clear()
    n = len(x)
    pts.add(n)
    co = np.empty(2 * n)
    co[0::2], co[1::2] = x, y
    pts.foreach_set("co", co)
    pts.foreach_set("interpolation", np.full(n, _INTERPOLATION_VALUE[interpolation], dtype=np.int32))
    if interpolation == "BEZIER":
        pts.foreach_set("handle_left_type", np.full(n, _AUTO_CLAMPED, dtype=np.int32))
        pts.foreach_set("handle_right_type", np.full(n, _AUTO_CLAMPED, dtype=np.int32))
    fc.update()


def _channel_keys(x: np.ndarray, y: np.ndarray, interpolation: str, tolerance: float,
                  error: Callable[[np.ndarray, np.ndarray], np.ndarray], share: float) -> np.ndarray:
    """The keys (N, C) one channel's curves keep to stay within `tolerance` played linear or stepped
    (`core.key_reduction.keep_channel`; every key with no tolerance)."""
    if tolerance <= 0 or len(x) < 3:
        return np.ones(y.shape, bool)
    return keep_channel(x, y, tolerance, error, constant=interpolation == "CONSTANT", share=share)


def _reduce_channel(curves: list[bpy.types.FCurve], x: np.ndarray, y: np.ndarray, interpolation: str,
                    tolerance: float, error: Callable[[np.ndarray, np.ndarray], np.ndarray], share: float,
                    keep: np.ndarray | None = None) -> int:
    """Key one channel's values y (N, C) at times x on its C curves with as few keys as keep it within
    `tolerance` by `error` at every sample (or the keys `keep` (N, C) chosen already); returns the
    keys written."""
    def write(keep: np.ndarray) -> None:
        for i, fc in enumerate(curves):
            _write_keys(fc, x[keep[:, i]], y[keep[:, i], i], interpolation)

    if keep is None:
        keep = _channel_keys(x, y, interpolation, tolerance, error, share)
    write(keep)
    if keep.all():
        return y.size
    # Bezier handles overshoot where a straight segment was enough: keys back there, until none does.
    while interpolation == "BEZIER" and add_worst(
            keep, error(np.array([[fc.evaluate(f) for fc in curves] for f in x]), y), tolerance):
        write(keep)
    return int(keep.sum())


# The core's FK of the keyed values is not quite Blender's evaluated pose (float32 keys, Blender's own
# bone-matrix chain): on a 16 s bake Blender's palms and feet ended 0.13 mm past a 5 mm bound solved at
# 0.99 of it, so the solve aims at 0.9 of the bound.
EFFECTOR_MARGIN = 0.9


def _effector_keys(arm: bpy.types.Object, names: list[str | None], present: list[int],
                   pending: list[tuple[str, str, np.ndarray, np.ndarray]], frames: np.ndarray, glob: np.ndarray,
                   root_pos: np.ndarray, root_arm: np.ndarray, pelvis_rot: np.ndarray, c: np.ndarray,
                   rest_fix: np.ndarray | None, scale: float, tolerance: float, constant: bool,
                   play: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                   slide: tuple[float, float] | None = None) -> int:
    """Put keys back into the pending channels' masks until palms (the wrists' hand points) and feet
    (ankles, toes) stay within `tolerance` metres in the world of the full bake at every frame
    (`core.key_reduction.keep_effectors`, forward kinematics over the mapped bones); returns the keys
    added. Only for rigs keyed directly (no controls); `play` and `slide` as in `keep_effectors`."""
    by_bone = {}
    for path, _, y, keep in pending:
        bone, _, prop = path[len('pose.bones["'):].partition('"].')
        by_bone.setdefault(bone, {})[prop] = (y, keep)
    slot = {j: k for k, j in enumerate(present)}
    parents = np.array([-1] + [slot[_present_ancestor(names, j)] for j in present[1:]])
    k_fix = np.tile(np.eye(3), (len(JOINT_NAMES), 1, 1)) if rest_fix is None else np.asarray(rest_fix, float)
    heads = np.array([np.array(arm.data.bones[names[j]].head_local) for j in present])
    rest_rot = np.array([np.array(arm.data.bones[names[j]].matrix_local)[:3, :3] for j in present])
    offsets = np.zeros((len(present), 3))
    for k in range(1, len(present)):     # rest offsets in the world (G' K^T frame of the parent)
        a = int(parents[k])
        offsets[k] = k_fix[present[a]].T @ (scale * c @ (heads[k] - heads[a]))
    rotations, to_rotation, keep = {}, {}, {}
    for k, j in enumerate(present):
        bone = arm.pose.bones[names[j]]
        prop = next(p for p in by_bone[bone.name] if p.startswith("rotation_"))
        y, keep[k] = by_bone[bone.name][prop]
        rotations[k] = y
        basis = rotation_matrices(prop, y[:1], bone.rotation_mode)[0]
        if k == 0:   # the pelvis: its world rotation G'_0 = W P R D_0^T, P found from the first frame
            w_rot = world_rotation_scale(arm)[0]
            p = pelvis_rot[0] @ basis.T
            d0 = c @ rest_rot[0]
            to_rotation[k] = (lambda v, prop=prop, mode=bone.rotation_mode, left=w_rot @ p, right=d0.T:
                              left @ rotation_matrices(prop, v, mode) @ right)
        else:        # the others: relative to the parent's, D_j R D_j^T
            d = c @ rest_rot[k]
            to_rotation[k] = (lambda v, prop=prop, mode=bone.rotation_mode, d=d:
                              d @ rotation_matrices(prop, v, mode) @ d.T)
    root_vals, keep_root = by_bone[names[0]]["location"]
    fit = np.linalg.lstsq(np.c_[root_vals, np.ones(len(root_vals))], np.asarray(root_pos, float), rcond=None)[0]
    effectors: dict[int, np.ndarray] = {}
    feet = {slot[JOINT_INDEX[j]] for j in FEET if JOINT_INDEX[j] in slot}
    for joint in ("L_Ankle", "R_Ankle", "L_Foot", "R_Foot", "L_Hand", "R_Hand"):
        if JOINT_INDEX[joint] in slot:
            effectors[slot[JOINT_INDEX[joint]]] = np.zeros(3)
    for wrist, hand in (("L_Wrist", "L_Hand"), ("R_Wrist", "R_Hand")):
        w = JOINT_INDEX[wrist]
        if w in slot and JOINT_INDEX[hand] not in slot:   # no palm bone: a third of the forearm past the wrist
            a = present[int(parents[slot[w]])]
            effectors[slot[w]] = k_fix[w].T @ (k_fix[a] @ offsets[slot[w]]) / 3.0
    return keep_effectors(frames, rotations, to_rotation, root_vals, lambda v: np.c_[v, np.ones(len(v))] @ fit,
                          parents, offsets, effectors, EFFECTOR_MARGIN * tolerance, keep, keep_root, constant,
                          play, slide, feet)


class _Curves:
    """The bake's F-curves by key mask: writes a channel's keys when its mask changed, and plays a
    channel as its curves will (linear or stepped in numpy; Bezier by Blender's own evaluation, whose
    auto-clamped handles depend on the neighbouring keys)."""

    def __init__(self, frames: np.ndarray, interpolation: str) -> None:
        self.frames, self.interpolation = frames, interpolation
        self.curves: dict[int, tuple[list[bpy.types.FCurve], np.ndarray]] = {}
        self.written: dict[int, int] = {}

    def add(self, curves: list[bpy.types.FCurve], values: np.ndarray, keep: np.ndarray) -> None:
        """Curves already written with `values` (N, C) at mask `keep` (N, C), which only ever gains keys."""
        self.curves[id(keep)] = (curves, values)
        self.written[id(keep)] = int(keep.sum())

    def write(self, keep: np.ndarray) -> None:
        """Rewrite the curves of mask `keep` if it gained keys since they were written."""
        curves, values = self.curves[id(keep)]
        if self.written[id(keep)] != int(keep.sum()):
            self.written[id(keep)] = int(keep.sum())
            for i, fc in enumerate(curves):
                _write_keys(fc, self.frames[keep[:, i]], values[keep[:, i], i], self.interpolation)

    def evaluate(self, keep: np.ndarray) -> np.ndarray:
        """What the curves of mask `keep` play at every frame (N, C), as Blender evaluates them."""
        self.write(keep)
        curves, _ = self.curves[id(keep)]
        return np.array([[fc.evaluate(f) for fc in curves] for f in self.frames])

    def play(self, values: np.ndarray, keep: np.ndarray) -> np.ndarray:
        """What a channel of full `values` (N, C) keyed at `keep` plays at every frame."""
        if self.interpolation != "BEZIER":
            return played_values(self.frames, values, keep, self.interpolation == "CONSTANT")
        return self.evaluate(keep)

    def within(self, values: np.ndarray, keep: np.ndarray, tolerance: float,
               error: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> bool:
        """Bezier: keys back (`add_worst`) until the channel plays within `tolerance` of `values` by
        `error` at every frame; True when any went back."""
        added = False
        while tolerance > 0 and not keep.all() and add_worst(keep, error(self.evaluate(keep), values), tolerance):
            added = True
        return added


# Planted palms and feet (the full bake's moving under PLANTED_SPEED) may move at most SLIDE_SPEED faster
# or slower in the reduced bake: within the distance bound alone a seated foot's error wobbled by about a
# millimetre from frame to frame (each bone's curve reduced on its own), 2.3 cm/s of sliding on Rigify.
PLANTED_SPEED = 0.02     # m/s
FEET = ("L_Ankle", "R_Ankle", "L_Foot", "R_Foot")    # the effectors the slide bound is for
SLIDE_SPEED = 0.02       # m/s


def _control_effectors(arm: bpy.types.Object, names: list[str | None], present: list[int],
                       controls: list[str | None] | tuple[str | None, ...], rest: np.ndarray
                       ) -> list[tuple[str, np.ndarray, bool]]:
    """The palms and feet of a rig keyed through controls, as (FK control, point (4,) in the control's
    rest frame): the mapped bones of the ankles and toes, and a palm a third of the forearm past each
    wrist, each moving with its joint's control as at rest (the relation the control targets keep)."""
    slot = {j: k for k, j in enumerate(present)}
    out = []
    for joint in (*FEET, "L_Wrist", "R_Wrist"):
        j = JOINT_INDEX[joint]
        ctrl = controls[j] if j < len(controls) else None
        if j not in slot or not ctrl or ctrl not in arm.pose.bones:
            continue
        point = rest[slot[j]][:, 3].copy()
        if joint.endswith("Wrist"):
            a = _present_ancestor(names, j)
            if a < 0:
                continue
            point[:3] += (rest[slot[j]][:3, 3] - rest[slot[a]][:3, 3]) / 3.0
        out.append((ctrl, np.linalg.inv(np.array(arm.data.bones[ctrl].matrix_local)) @ point, joint in FEET))
    return out


def _control_effector_keys(arm: bpy.types.Object, pending: list[tuple[str, str, np.ndarray, np.ndarray]],
                           rigid: dict[str, tuple[str | None, np.ndarray | None]],
                           effectors: list[tuple[str, np.ndarray, bool]], store: _Curves, tolerance: float,
                           slide: tuple[float, float] | None) -> int:
    """Put keys back into the controls' masks until the palms and feet (`_control_effectors`) of the
    curves as keyed, by forward kinematics of the controls, stay within `tolerance` metres in the world
    of the full bake's (`core.key_reduction.restore_effectors`); returns the keys added.

    A control whose parent moves rigidly with another control u (`_rigid_parents`: parent pose =
    pose(u) X, or a fixed X) poses as P = parent K B, K = parent rest^-1 rest, B its basis (checked
    against `Bone.convert_local_to_pose`); an effector whose chain of controls meets any other (posed
    through constraints blending several) is left out."""
    by_bone: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for path, _, y, keep in pending:
        bone, _, prop = path[len('pose.bones["'):].partition('"].')
        by_bone.setdefault(bone, {})[prop] = (y, keep)
    bones = arm.data.bones
    relation: dict[str, np.ndarray] = {}
    rng = np.random.default_rng(1)

    def standard(c: str) -> bool:
        """Whether Blender poses control c as parent K basis (the usual inheritance)."""
        if c in relation:
            return True
        bone, x = bones[c], rigid[c][1]
        rest = np.array(bone.matrix_local)
        k = rest if bone.parent is None else np.linalg.inv(np.array(bone.parent.matrix_local)) @ rest
        q = rng.normal(size=4)
        basis = (Matrix.Translation(Vector(rng.normal(0.0, 0.1, 3)))
                 @ Quaternion(q / np.linalg.norm(q)).to_matrix().to_4x4())
        parent = np.eye(4) if x is None else x
        kwargs = {} if bone.parent is None else {"parent_matrix": Matrix(parent.tolist()),
                                                 "parent_matrix_local": bone.parent.matrix_local}
        blender = np.array(bone.convert_local_to_pose(basis, bone.matrix_local, **kwargs))
        if not np.allclose(blender, parent @ k @ np.array(basis), atol=1e-5):
            return False
        relation[c] = k
        return True

    chains: list[list[str]] = []
    points, feet = [], []
    for ctrl, point, foot in effectors:
        chain, c = [], ctrl
        while c is not None:
            if c not in rigid or c not in by_bone or not standard(c):
                chain = []
                break
            chain.append(c)
            c = rigid[c][0]
        if chain:
            chains.append(chain)
            points.append(point)
            feet.append(foot)
    if not chains:
        return 0
    world = np.array(arm.matrix_world)
    n = len(store.frames)

    def pose(played: bool) -> np.ndarray:
        mats: dict[str, np.ndarray] = {}

        def posed(c: str) -> np.ndarray:
            if c in mats:
                return mats[c]
            channels = by_bone[c]
            prop = next(p for p in channels if p.startswith("rotation_"))
            y, keep = channels[prop]
            basis = np.tile(np.eye(4), (n, 1, 1))
            basis[:, :3, :3] = rotation_matrices(prop, store.play(y, keep) if played else y,
                                                 arm.pose.bones[c].rotation_mode)
            if "location" in channels:
                y, keep = channels["location"]
                basis[:, :3, 3] = store.play(y, keep) if played else y
            u, x = rigid[c]
            parent = np.eye(4) if x is None else (x if u is None else posed(u) @ x)
            mats[c] = parent @ relation[c] @ basis
            return mats[c]

        return np.stack([(world @ posed(chain[0]) @ p)[:, :3] for chain, p in zip(chains, points, strict=True)], 1)

    masks = [[keep for c in chain for keep in (by_bone[c][p][1] for p in by_bone[c])] for chain in chains]
    return restore_effectors(pose(False), lambda: pose(True), masks, tolerance, slide, np.array(feet))


def _curve_keys(fc: bpy.types.FCurve) -> tuple[np.ndarray, np.ndarray]:
    co = np.empty(2 * len(fc.keyframe_points))
    fc.keyframe_points.foreach_get("co", co)
    return co[0::2].copy(), co[1::2].copy()


def action_fcurves(action: bpy.types.Action) -> list[bpy.types.FCurve]:
    """Every F-curve of a slotted action (all layers, strips and channelbags)."""
    return [fc for layer in action.layers for strip in layer.strips for bag in strip.channelbags
            for fc in bag.fcurves]


def edit_curves(action: bpy.types.Action, interpolation: str = "LINEAR", angle_tolerance: float = 0.0,
                distance_tolerance: float = 0.0, scale: float = 1.0) -> tuple[int, int]:
    """Give every F-curve of `action` the `interpolation` and, with a tolerance above 0, only the keys
    needed to stay within it of its present keys, channel by channel (the curves of one data path:
    rotations within `angle_tolerance` radians per bone, locations within `distance_tolerance` m in
    the world for an armature of world `scale`). Returns (keys kept, keys before). Run it on a full
    bake: the bound is relative to its keys."""
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation {interpolation!r} is not one of {', '.join(INTERPOLATIONS)}")
    channels: list[tuple[str, list[bpy.types.FCurve]]] = []
    for bag in (bag for layer in action.layers for strip in layer.strips for bag in strip.channelbags):
        paths: dict[str, list[bpy.types.FCurve]] = {}
        for fc in bag.fcurves:
            paths.setdefault(fc.data_path, []).append(fc)
        channels += paths.items()
    kept = total = 0
    for path, curves in channels:
        curves.sort(key=lambda fc: fc.array_index)
        keys = [_curve_keys(fc) for fc in curves]
        x = np.unique(np.concatenate([k[0] for k in keys]))
        if all(len(k[0]) == len(x) for k in keys):
            y = np.stack([k[1] for k in keys], -1)
        else:    # curves keyed at different frames: their values at every frame any of them keys
            y = np.array([[fc.evaluate(f) for fc in curves] for f in x])
        prop = path.rpartition(".")[2]
        total += sum(len(k[0]) for k in keys)
        kept += _reduce_channel(curves, x, y, interpolation, channel_bound(prop, angle_tolerance, distance_tolerance),
                                channel_error(prop, scale), first_share(prop))
    return kept, total


def bake_action(arm: bpy.types.Object, local_rot: np.ndarray, root_pos: np.ndarray, frame_start: int = 1,
                name: str = "COUCH_bake", bone_names: list[str | None] | None = None,
                info: str = "", rest_fix: np.ndarray | None = None, interpolation: str = "LINEAR",
                angle_tolerance: float = 0.0, distance_tolerance: float = 0.0,
                controls: list[str | None] | tuple[str | None, ...] = (),
                switches: list[tuple[str, str, float]] | tuple[tuple[str, str, float], ...] = (),
                ik_controls: list[str | None] | tuple[str | None, ...] = (),
                poles: list[str | None] | tuple[str | None, ...] = (),
                effector_tolerance: float = 0.0) -> bpy.types.Action:
    """Key `local_rot` ((T, J, 4) quaternions or (T, J, 3, 3) matrices, SMPL order) and `root_pos`
    ((T, 3) world pelvis positions) onto `arm` from `frame_start`, as a new action; returns it.

    `bone_names` gives the bone per SMPL joint (None: the rig has none, skipped); by default
    `find_rig(arm).bone_names`. Synthesise for `find_rig(arm).body` so the rig's joints land where
    the motion puts them. `rest_fix` ((24, 3, 3), `find_rig(arm).rest_fix` for non-SMPL humanoids)
    turns each rest bone onto SMPL's T-pose first: the world rotation keyed is G_j K_j (see `rig`).
    `interpolation` and the tolerances (radians, metres; 0: a key on every frame) as in `edit_curves`;
    the action's ``couch_keys`` holds (keys kept, keys of the full bake). `controls` (the FK control per
    joint, `find_rig(arm).controls`) and `switches` ((bone, property, FK value)): key those controls
    instead of the mapped bones, with the switches keyed to FK (see the module docstring). `ik_controls`
    and `poles` (per joint, `find_rig(arm).ik_controls` / `poles`): IK controls keyed onto the same pose,
    so switching to IK shows the baked motion ("IK snap", see the module docstring).
    `effector_tolerance` (metres, 0: off): with reduction, keys go back until palms and feet stay that
    close to the full bake's in the world and planted feet planted (`_effector_keys`,
    `_control_effector_keys`); ``couch_effector_keys`` holds how many it added."""
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation {interpolation!r} is not one of {', '.join(INTERPOLATIONS)}")
    local = quat_to_matrix(local_rot) if local_rot.shape[-1] == 4 else np.asarray(local_rot, float)
    n_joints = local.shape[1]
    if bone_names is None:
        rig = find_rig(arm)
        bone_names, rest_fix, controls, switches = rig.bone_names, rig.rest_fix, rig.controls, rig.switches
        ik_controls, poles = rig.ik_controls, rig.poles
    names: list[str | None] = list(bone_names)
    names = (names + [None] * n_joints)[:n_joints]
    missing = [n for n in names if n is not None and n not in arm.data.bones]
    if missing:
        raise KeyError(f"armature {arm.name!r} has no bones {missing}")
    if names[0] is None:
        raise KeyError(f"armature {arm.name!r}: no pelvis bone given")
    t = len(local)
    w_rot, w_scale = world_rotation_scale(arm)
    c = rest_frame(arm, names + [None] * (len(JOINT_NAMES) - n_joints))
    present = [j for j, n in enumerate(names) if n is not None]
    rest_rot = np.array([np.array(arm.data.bones[names[j]].matrix_local)[:3, :3] for j in present])
    d = np.einsum("ij,njk->nik", c, rest_rot)                                # D_j = C B_j

    glob = _globals(local)
    if rest_fix is not None:   # G_j K_j: the motion on the rig's rest turned into SMPL's T-pose
        glob = glob @ np.asarray(rest_fix, float)[None, :n_joints]
    rel = np.empty((t, len(present), 3, 3))
    for k, j in enumerate(present):
        a = _present_ancestor(names, j)
        rel[:, k] = glob[:, j] if a < 0 else np.swapaxes(glob[:, a], -1, -2) @ glob[:, j]
    basis = np.einsum("nji,tnjk,nkl->tnil", d, rel, d)                      # D^T L D
    quats = matrix_to_quat(basis)

    # The pelvis: its pose-space matrix A_0 B_0 = W^T G_0 C B_0 and head M^-1 root, then to its basis.
    inv_world = np.linalg.inv(np.array(arm.matrix_world))
    root_arm = (np.asarray(root_pos, float) @ inv_world[:3, :3].T) + inv_world[:3, 3]
    pelvis_rot = np.einsum("ji,tjk,kl->til", w_rot, glob[:, 0], c @ rest_rot[0])
    quats[:, 0], root_loc = _pelvis_keys(arm, names[0], pelvis_rot, root_arm)
    quats = _continuous(quats)
    channels: list[tuple[str, np.ndarray, np.ndarray | None]] = [
        (names[j], quats[:, k], root_loc if j == 0 else None) for k, j in enumerate(present)]
    rigid: dict[str, tuple[str | None, np.ndarray | None]] = {}
    effector_points: list[tuple[str, np.ndarray, bool]] = []
    if any(controls):
        rest = np.array([np.array(arm.data.bones[names[j]].matrix_local) for j in present])
        pose_rot = np.einsum("ji,tnjk,nkl->tnil", w_rot, glob[:, present], d)   # W^T G_j C B_j
        m = np.zeros((t, len(present), 4, 4))
        m[..., :3, :3], m[..., 3, 3] = pose_rot, 1.0
        m[:, 0, :3, 3] = root_arm
        slot_of = {j: k for k, j in enumerate(present)}
        for k, j in enumerate(present[1:], 1):      # heads carried down the chain, as the rest pose has them
            a = slot_of[_present_ancestor(names, j)]
            m[:, k, :3, 3] = (m[:, a] @ np.linalg.inv(rest[a]) @ rest[k][:, 3])[:, :3]
        targets = {}
        for k, j in enumerate(present):
            for table in (controls, ik_controls):
                c = table[j] if j < len(table) else None
                if c and c in arm.pose.bones:
                    targets[c] = m[:, k] @ np.linalg.inv(rest[k]) @ np.array(arm.data.bones[c].matrix_local)
        located = {ik for ik in ik_controls if ik in targets}
        effector_points = _control_effectors(arm, names, present, controls, rest)
        for k, j in enumerate(present):
            pole = poles[j] if j < len(poles) else None
            if pole and pole in arm.pose.bones and 0 < j < len(JOINT_NAMES) - 2 and int(PARENTS[j]) in slot_of:
                child = next((i for i in range(len(PARENTS)) if PARENTS[i] == j and i in slot_of), None)
                if child is not None:
                    targets[pole] = _pole_targets(arm, pole, m[:, slot_of[int(PARENTS[j])]], m[:, k],
                                                  m[:, slot_of[child]], rest[slot_of[int(PARENTS[j])]], rest[k],
                                                  rest[slot_of[child]])
                    located.add(pole)
        solved = _solve_controls(arm, targets, list(switches), located, rigid)
        channels = [(c, _continuous(q), loc) for c, (q, loc) in solved.items()]

    action = bpy.data.actions.new(name)
    action[BAKE_PROPERTY] = True
    action[TAKE_RIG_PROPERTY] = arm.name
    action[TAKE_INFO_PROPERTY] = info
    action.use_fake_user = True
    if arm.animation_data is None:
        arm.animation_data_create()
    previous = arm.animation_data.action
    if previous is not None and not previous.get(BAKE_PROPERTY, False):
        previous.use_fake_user = True
        previous[REPLACED_PROPERTY] = arm.name
    slot = action.slots.new(id_type="OBJECT", name=arm.name)
    arm.animation_data.action = action
    arm.animation_data.action_slot = slot
    bag = action_ensure_channelbag_for_slot(action, slot)
    frames = np.arange(frame_start, frame_start + t, dtype=np.float64)
    counts = [0, 0]
    pending: list[tuple[str, str, np.ndarray, np.ndarray]] = []    # (path, group, values, keys to keep)

    def key(path: str, values: np.ndarray, group: str) -> None:
        prop = path.rpartition(".")[2]
        # The values as the F-curves store them (float32): the bound is against what a full bake keys.
        y = values.astype(np.float32).astype(np.float64)
        pending.append((path, group, y, _channel_keys(frames, y, interpolation,
                                                     channel_bound(prop, angle_tolerance, distance_tolerance),
                                                     channel_error(prop, w_scale), first_share(prop))))

    for n, q, loc in channels:
        path, values = _rotation_keys(arm.pose.bones[n].rotation_mode, q)
        key(f'pose.bones["{n}"].{path}', values, n)
        if loc is not None:
            key(f'pose.bones["{n}"].location', loc, n)
    store = _Curves(frames, interpolation)
    for path, group, y, keep in pending:
        prop = path.rpartition(".")[2]
        curves = [bag.fcurves.new(path, index=i, group_name=group) for i in range(y.shape[1])]
        _reduce_channel(curves, frames, y, interpolation, channel_bound(prop, angle_tolerance, distance_tolerance),
                        channel_error(prop, w_scale), first_share(prop), keep)
        store.add(curves, y, keep)
    if effector_tolerance > 0 and t >= 3 and not all(keep.all() for *_, keep in pending):
        fps = bpy.context.scene.render.fps / (bpy.context.scene.render.fps_base or 1.0)
        slide = (PLANTED_SPEED / fps, SLIDE_SPEED / fps)

        def put_back() -> int:
            if any(controls):
                return _control_effector_keys(arm, pending, rigid, effector_points, store,
                                              EFFECTOR_MARGIN * effector_tolerance, slide)
            return _effector_keys(arm, names, present, pending, frames, glob, root_pos, root_arm, pelvis_rot, c,
                                  rest_fix, w_scale, effector_tolerance, interpolation == "CONSTANT", store.play, slide)

        added = put_back()
        # Bezier handles follow their neighbours: keys put back can take a channel past its own bound.
        while interpolation == "BEZIER" and added and any([
                store.within(y, keep, channel_bound(path.rpartition(".")[2], angle_tolerance, distance_tolerance),
                             channel_error(path.rpartition(".")[2], w_scale)) for path, _, y, keep in pending]):
            added += put_back()
        action["couch_effector_keys"] = added
    for _, _, y, keep in pending:
        store.write(keep)
        counts[0] += int(keep.sum())
        counts[1] += t * y.shape[1]
    for bone, prop, value in switches if any(controls) else ():
        fc = bag.fcurves.new(f'pose.bones["{bone}"]["{prop}"]', index=0, group_name=bone)
        _write_keys(fc, frames[:1], np.array([value]), "CONSTANT")
    action["couch_keys"] = counts
    scene = bpy.context.scene
    scene.frame_end = max(scene.frame_end, frame_start + t - 1)
    return action


def takes_for(arm: bpy.types.Object) -> list[bpy.types.Action]:
    """The takes baked for `arm` (oldest first), then the rig's own action(s) a bake replaced."""
    baked = [a for a in bpy.data.actions if a.get(BAKE_PROPERTY, False) and a.get(TAKE_RIG_PROPERTY) == arm.name]
    own = [a for a in bpy.data.actions if not a.get(BAKE_PROPERTY, False) and a.get(REPLACED_PROPERTY) == arm.name]
    return baked + own


_REST_VALUES = {"location": (0.0, 0.0, 0.0), "rotation_quaternion": (1.0, 0.0, 0.0, 0.0),
                "rotation_euler": (0.0, 0.0, 0.0), "rotation_axis_angle": (0.0, 0.0, 1.0, 0.0),
                "scale": (1.0, 1.0, 1.0)}


def _reset_keyed_channels(arm: bpy.types.Object) -> None:
    """Put the pose channels the current action keys back to rest, so the next take does not inherit
    values it does not key itself (an animator's hand-keyed action would otherwise play differently)."""
    from bpy_extras.anim_utils import action_get_channelbag_for_slot

    ad = arm.animation_data
    if ad is None or ad.action is None or ad.action_slot is None:
        return
    bag = action_get_channelbag_for_slot(ad.action, ad.action_slot)
    for fc in bag.fcurves if bag is not None else ():
        path = fc.data_path
        if not path.startswith('pose.bones["'):
            continue
        bone, _, prop = path[len('pose.bones["'):].partition('"].')
        pb = arm.pose.bones.get(bone)
        if pb is not None and prop in _REST_VALUES:
            getattr(pb, prop)[fc.array_index] = _REST_VALUES[prop][fc.array_index]


def use_take(arm: bpy.types.Object, action: bpy.types.Action) -> None:
    """Play `action` on `arm`: assign it with the slot made for this object (or its only slot); the
    channels the previous take keyed go back to rest first."""
    if arm.animation_data is None:
        arm.animation_data_create()
    _reset_keyed_channels(arm)
    arm.animation_data.action = action
    slots = [sl for sl in action.slots if sl.target_id_type == "OBJECT"]
    slot = next((sl for sl in slots if sl.name_display == arm.name), slots[0] if slots else None)
    if slot is not None and arm.animation_data.action_slot != slot:
        arm.animation_data.action_slot = slot


def save_image(pixels: np.ndarray, name: str, path: str) -> bpy.types.Image:
    """An (H, W, 4) RGBA array (top row first, values 0..1) as an image datablock `name`, saved as
    a PNG at `path` (absolute, or // for next to the .blend) and kept packed-free, so it opens in
    the Image Editor and stays on disk; an image of that name is replaced."""
    h, w = pixels.shape[:2]
    old = bpy.data.images.get(name)
    if old is not None:
        bpy.data.images.remove(old)
    img = bpy.data.images.new(name, w, h, alpha=True)
    # Blender's pixels start at the bottom row.
    img.pixels.foreach_set(np.ascontiguousarray(pixels[::-1], dtype=np.float32).reshape(-1))
    img.filepath_raw = path
    img.file_format = "PNG"
    img.save()
    img.use_fake_user = True
    return img
