"""Bodies to key: the add-on's own SMPL rig with a mannequin, and SMPL / SMPL-X rigs made by other add-ons.

`create_smpl_armature(body)` builds the add-on's 24-bone armature: every bone's head sits on its
SMPL joint at rest (the body from `skeleton.make_body`, feet on the floor, facing -Y) and points at
its child so the rig reads well in the viewport. `create_body(body)` adds a skinned low-poly
mannequin (capsules along the bones, smoothly blended weights at the joints) so a render shows a
person.

`find_rig(arm)` reads any armature with SMPL topology: the add-on's own, the SMPL add-on's
(`Pelvis, L_Hip, ... R_Hand`, also with a prefix such as `m_avg_`) and the SMPL-X add-on's
(`pelvis, left_hip, ... right_wrist`, fingers, jaw and eyes ignored). It returns the bone of each
SMPL joint and the rig's own `Body`, measured from the bones' rest heads (armature space x the
object's world scale), which is the body to synthesise for: the bake then only converts rotations.

Other humanoid rigs (Mixamo, Unreal, Rigify, Auto-Rig Pro, generic names) are mapped by
`core.retarget_map` and turned onto SMPL's T-pose (`_find_humanoid`); for rigs driven by controls
(a generated Rigify rig, Auto-Rig Pro) `RigInfo.controls` / `switches` say which controls the bake
keys and which IK/FK switches it sets to FK (see `bake.py`).

The rig's rest frame. The networks need SMPL's rest pose: a T-pose standing along +Z, facing -Y,
left on +X. A rig's armature space may be Y-up (an FBX import, the SMPL-X add-on's Unity export),
face +Y, or be turned: `rest_frame` finds the rotation C from armature space to that canonical
frame from the skeleton itself (up: feet to head, snapped to the nearest armature axis; left: the
hips and shoulders, snapped to an axis when within 5 degrees). Whatever the object transform is,
the motion lands in the world where it was synthesised: the object transform only says where the
keys are stored (see `bake.py`). A rig whose rest is not a T-pose, or whose left and right are
swapped, raises `RigError`.

SMPL-X has no SMPL hand joints (22 `L_Hand`, 23 `R_Hand`): their bones are None (the bake skips
them; the fingers follow the wrists) and the body's hand offsets are the wrist-to-middle-finger-base
vector (`left_middle1`) where the rig has it, else a third of the forearm along the forearm (SMPL's
proportion). The body height is the one `make_body` uses: head top and soles from the joints,
height = (head joint - lowest joint) / (1 - HEAD_TOP_FRACTION - FOOT_JOINT_HEIGHT_FRACTION), or the
stored `couch_body_height` (x the object scale) on the add-on's own rigs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import bpy
import numpy as np
from mathutils import Matrix, Vector

from ..core.retarget_map import JOINT_ROLES, check_hierarchy, map_bones, mapping_hierarchy
from ..core.skeleton import (
    FOOT_JOINT_HEIGHT_FRACTION,
    HEAD_TOP_FRACTION,
    JOINT_INDEX,
    JOINT_NAMES,
    NUM_NET_JOINTS,
    PARENTS,
    SMPLX_NAMES,
    Body,
    make_body,
    rest_positions,
)

# The child a bone points at (the first one for branching joints); leaves continue their parent.
_POINT_AT = {"Pelvis": "Spine1", "Spine3": "Neck"}
HEIGHT_PROPERTY = "couch_body_height"


class RigError(ValueError):
    """An armature the add-on cannot drive; the message says what is wrong and how to fix it."""


@dataclass(frozen=True)
class RigInfo:
    """What `find_rig` learnt about an armature."""

    bone_names: list[str | None]  # 24 bone names in SMPL joint order, None where the rig has no such joint
    body: Body                     # the rig's rest skeleton in metres, canonical frame (Z up, facing -Y)
    convention: str                # "couch" (this add-on's), "smpl" or "smplx"
    prefix: str = ""               # the common bone-name prefix, e.g. "m_avg_"
    scale: float = 1.0             # the armature object's world scale (0.01 for a centimetre rig)
    rest_fix: np.ndarray | None = None   # (24, 3, 3) K_j: the rig's rest bone j turned into SMPL's T-pose
    palms: tuple[str | None, str | None] = (None, None)  # bones whose heads are the palms (other rigs)
    controls: tuple[str | None, ...] = ()  # the FK control an animator keys per joint (Rigify, Auto-Rig Pro)
    switches: tuple[tuple[str, str, float], ...] = ()   # (pose bone, property, value): IK/FK switches set to FK
    ik_controls: tuple[str | None, ...] = ()  # the IK control placed on each joint's FK pose (Rigify)
    poles: tuple[str | None, ...] = ()        # the IK pole placed off each middle joint's bend (Rigify)

    def control_options(self) -> dict[str, Any]:
        """The `bake_action` arguments that key this rig's controls (empty for rigs keyed directly)."""
        if not self.controls:
            return {}
        return {"controls": self.controls, "switches": self.switches, "ik_controls": self.ik_controls,
                "poles": self.poles}


# ----------------------------------------------------------------------------------- the own rig

def _bone_axes(direction: np.ndarray) -> Matrix:
    """A rest orientation whose Y axis (Blender's bone axis) is `direction`, Z as close to -Y
    (the character's front) as the direction allows, so bone rolls are predictable."""
    y = direction / np.linalg.norm(direction)
    ref = np.array([0.0, -1.0, 0.0]) if abs(y[1]) < 0.9 else np.array([0.0, 0.0, 1.0])
    z = ref - np.dot(ref, y) * y
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    return Matrix([[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]])


def create_smpl_armature(body: Body, name: str = "COUCH_SMPL",
                         collection: bpy.types.Collection | None = None) -> bpy.types.Object:
    """A new armature object with one bone per SMPL joint, in the rest pose of `body`."""
    data = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, data)
    (collection or bpy.context.scene.collection).objects.link(obj)
    rest = body.rest_joints
    children: dict[int, list[int]] = {}
    for j in range(1, len(JOINT_NAMES)):
        children.setdefault(int(PARENTS[j]), []).append(j)

    view_layer = bpy.context.view_layer
    previous = view_layer.objects.active
    view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        bones = {}
        for j, joint in enumerate(JOINT_NAMES):
            head = rest[j]
            if joint in _POINT_AT:
                target = rest[JOINT_NAMES.index(_POINT_AT[joint])]
            elif j in children:
                target = rest[children[j][0]]
            else:
                target = head + (head - rest[PARENTS[j]]) * 0.6
            direction = target - head
            length = max(float(np.linalg.norm(direction)), 0.03)
            eb = data.edit_bones.new(joint)
            m = _bone_axes(direction).to_4x4()
            m.translation = Vector(head)
            eb.head = Vector(head)
            eb.tail = Vector(head + direction / np.linalg.norm(direction) * length)
            eb.matrix = m
            eb.length = length
            if j > 0:
                eb.parent = bones[JOINT_NAMES[PARENTS[j]]]
                eb.use_connect = False
            bones[joint] = eb
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
        view_layer.objects.active = previous
    for pb in obj.pose.bones:
        pb.rotation_mode = "QUATERNION"
    obj[HEIGHT_PROPERTY] = float(body.height)
    return obj


# --------------------------------------------------------------------------------- the mannequin

# Segments of the mannequin at 1.70 m (scaled to the body): (bone, start, end, radius at start,
# radius at end, aspect, blend with the parent bone at the start, bone to blend with at the end).
# Start / end are joint names or (joint, (dx, dy, dz)) points offset from a joint (1.70 m metres,
# "floor" z pins a point's height above the floor). The cross-section is an ellipse: `radius`
# across, `radius * aspect` in depth (torso, feet) or thickness (hands).
_SEGMENTS: tuple[tuple, ...] = (
    ("Pelvis", "R_Hip", "L_Hip", 0.088, 0.088, 0.80, False, None),
    ("Pelvis", ("Pelvis", (0, 0, -0.03)), "Spine1", 0.150, 0.140, 0.68, False, "Spine1"),
    ("Spine1", "Spine1", "Spine2", 0.140, 0.140, 0.68, True, "Spine2"),
    ("Spine2", "Spine2", "Spine3", 0.140, 0.155, 0.68, True, "Spine3"),
    ("Spine3", "Spine3", ("Neck", (0, 0, -0.03)), 0.160, 0.150, 0.66, True, None),
    ("Spine3", "R_Collar", "L_Collar", 0.060, 0.060, 1.00, False, None),
    ("L_Collar", "L_Collar", "L_Shoulder", 0.060, 0.055, 1.00, True, "L_Shoulder"),
    ("R_Collar", "R_Collar", "R_Shoulder", 0.060, 0.055, 1.00, True, "R_Shoulder"),
    ("Neck", ("Neck", (0, 0, -0.03)), "Head", 0.055, 0.050, 1.00, True, "Head"),
    ("L_Shoulder", "L_Shoulder", "L_Elbow", 0.050, 0.040, 1.00, True, "L_Elbow"),
    ("R_Shoulder", "R_Shoulder", "R_Elbow", 0.050, 0.040, 1.00, True, "R_Elbow"),
    ("L_Elbow", "L_Elbow", "L_Wrist", 0.040, 0.030, 1.00, True, "L_Wrist"),
    ("R_Elbow", "R_Elbow", "R_Wrist", 0.040, 0.030, 1.00, True, "R_Wrist"),
    ("L_Wrist", "L_Wrist", "L_Hand", 0.040, 0.042, 0.45, True, "L_Hand"),
    ("R_Wrist", "R_Wrist", "R_Hand", 0.040, 0.042, 0.45, True, "R_Hand"),
    ("L_Hand", "L_Hand", ("L_Hand", (0.075, 0, -0.005)), 0.040, 0.030, 0.40, True, None),
    ("R_Hand", "R_Hand", ("R_Hand", (-0.075, 0, -0.005)), 0.040, 0.030, 0.40, True, None),
    ("L_Hip", "L_Hip", "L_Knee", 0.075, 0.052, 1.00, True, "L_Knee"),
    ("R_Hip", "R_Hip", "R_Knee", 0.075, 0.052, 1.00, True, "R_Knee"),
    ("L_Knee", "L_Knee", "L_Ankle", 0.052, 0.037, 1.00, True, "L_Ankle"),
    ("R_Knee", "R_Knee", "R_Ankle", 0.052, 0.037, 1.00, True, "R_Ankle"),
    ("L_Ankle", ("L_Ankle", (0, 0.035, "floor", 0.038)), "L_Foot", 0.036, 0.042, 0.75, False, "L_Foot"),
    ("R_Ankle", ("R_Ankle", (0, 0.035, "floor", 0.038)), "R_Foot", 0.036, 0.042, 0.75, False, "R_Foot"),
    ("L_Foot", "L_Foot", ("L_Foot", (0.0, -0.055, "floor", 0.022)), 0.042, 0.030, 0.60, True, None),
    ("R_Foot", "R_Foot", ("R_Foot", (0.0, -0.055, "floor", 0.022)), 0.042, 0.030, 0.60, True, None),
)
_HEAD = ((0.0, -0.018, 0.025), (0.080, 0.098, 0.108))  # ellipsoid centre offset from the Head joint, radii
_AROUND, _CAP_RINGS, _BODY_RINGS = 16, 4, 5
_SKIN_COLOUR = (0.62, 0.56, 0.50, 1.0)


def _point(spec: str | tuple, rest: np.ndarray, k: float) -> np.ndarray:
    if isinstance(spec, str):
        return rest[JOINT_INDEX[spec]].copy()
    joint, off = spec
    p = rest[JOINT_INDEX[joint]].copy()
    p[0] += off[0] * k
    p[1] += off[1] * k
    p[2] = off[3] * k if off[2] == "floor" else p[2] + off[2] * k
    return p


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cross-section axes for a segment along `axis`: across the body (X) when it can, else forward."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.8 else np.array([0.0, -1.0, 0.0])
    u = ref - np.dot(ref, axis) * axis
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


def _tube(a: np.ndarray, b: np.ndarray, ra: float, rb: float, aspect: float
          ) -> tuple[np.ndarray, np.ndarray, list[tuple[int, ...]]]:
    """A closed tapered capsule from a to b: vertices (V, 3), their distance along the axis from a
    (V,), and faces (local indices, quads and pole triangles, wound outwards)."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    axis = axis / length
    u, v = _frame(axis)
    cap_a, cap_b = ra * min(1.0, aspect), rb * min(1.0, aspect)
    rings = []  # (distance along the axis, radius)
    for i in range(1, _CAP_RINGS + 1):  # the start cap, pole excluded
        th = 0.5 * np.pi * i / (_CAP_RINGS + 1)
        rings.append((-cap_a * np.cos(th), ra * np.sin(th)))
    for i in range(_BODY_RINGS + 1):
        s = length * i / _BODY_RINGS
        rings.append((s, ra + (rb - ra) * s / length))
    for i in range(_CAP_RINGS, 0, -1):
        th = 0.5 * np.pi * i / (_CAP_RINGS + 1)
        rings.append((length + cap_b * np.cos(th), rb * np.sin(th)))
    phi = np.linspace(0.0, 2.0 * np.pi, _AROUND, endpoint=False)
    s = np.array([r[0] for r in rings])
    r = np.array([r[1] for r in rings])
    ring_pts = (a + s[:, None, None] * axis + r[:, None, None] * (np.cos(phi)[None, :, None] * u
                + aspect * np.sin(phi)[None, :, None] * v))
    verts = np.concatenate([(a - cap_a * axis)[None], ring_pts.reshape(-1, 3), (b + cap_b * axis)[None]])
    dist = np.concatenate([[-cap_a], np.repeat(s, _AROUND), [length + cap_b]])
    return verts, dist, _closed_rings_faces(len(rings))


def _ellipsoid(centre: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, list[tuple[int, ...]]]:
    n_lat = 2 * _CAP_RINGS + 3
    th = np.pi * np.arange(1, n_lat) / n_lat  # from the bottom pole up, poles excluded
    phi = np.linspace(0.0, 2.0 * np.pi, _AROUND, endpoint=False)
    ring = np.stack([np.sin(th)[:, None] * np.cos(phi), np.sin(th)[:, None] * np.sin(phi),
                     -np.cos(th)[:, None] * np.ones_like(phi)], -1).reshape(-1, 3)
    verts = centre + np.concatenate([[[0, 0, -1.0]], ring, [[0, 0, 1.0]]]) * radii
    return verts, _closed_rings_faces(n_lat - 1)


def _closed_rings_faces(n_rings: int) -> list[tuple[int, ...]]:
    """Faces of a closed surface made of a bottom pole (vertex 0), `n_rings` rings of _AROUND
    vertices and a top pole (the last vertex): triangle fans at the poles, quads between rings."""
    top = 1 + n_rings * _AROUND
    faces: list[tuple[int, ...]] = []
    for k in range(_AROUND):
        k1 = (k + 1) % _AROUND
        faces.append((0, 1 + k1, 1 + k))
        for i in range(n_rings - 1):
            i0, j0 = 1 + i * _AROUND, 1 + (i + 1) * _AROUND
            faces.append((i0 + k, i0 + k1, j0 + k1, j0 + k))
        last = 1 + (n_rings - 1) * _AROUND
        faces.append((last + k, last + k1, top))
    return faces


def mannequin_mesh(body: Body) -> tuple[np.ndarray, list[tuple[int, ...]], np.ndarray]:
    """The mannequin of `body` at rest (feet on the floor, facing -Y): vertices (V, 3), faces and
    skin weights (V, 24) over the SMPL joints' bones, each row summing to 1."""
    rest = body.rest_joints
    k = body.height / 1.70
    all_verts, all_faces, all_weights = [], [], []
    offset = 0
    for bone, start, end, ra, rb, aspect, blend_start, end_bone in _SEGMENTS:
        a, b = _point(start, rest, k), _point(end, rest, k)
        verts, dist, faces = _tube(a, b, ra * k, rb * k, aspect)
        length = float(np.linalg.norm(b - a))
        w = np.zeros((len(verts), len(JOINT_NAMES)))
        j = JOINT_INDEX[bone]
        # Half the weight goes to the neighbouring bone at a joint, fading over about a radius.
        w_prev = np.zeros(len(verts))
        if blend_start:
            zone = min(ra * k * 1.2, 0.5 * length)
            w_prev = 0.5 * np.clip(1.0 - dist / zone, 0.0, 1.0)
            w[:, PARENTS[j]] += w_prev
        w_next = np.zeros(len(verts))
        if end_bone is not None:
            zone = min(rb * k * 1.2, 0.5 * length)
            w_next = 0.5 * np.clip(1.0 - (length - dist) / zone, 0.0, 1.0)
            w[:, JOINT_INDEX[end_bone]] += w_next
        w[:, j] += 1.0 - w_prev - w_next
        all_verts.append(verts)
        all_faces.extend(tuple(i + offset for i in f) for f in faces)
        all_weights.append(w)
        offset += len(verts)
    centre = rest[JOINT_INDEX["Head"]] + np.array(_HEAD[0]) * k
    verts, faces = _ellipsoid(centre, np.array(_HEAD[1]) * k)
    w = np.zeros((len(verts), len(JOINT_NAMES)))
    w[:, JOINT_INDEX["Head"]] = 1.0
    all_verts.append(verts)
    all_faces.extend(tuple(i + offset for i in f) for f in faces)
    all_weights.append(w)
    weights = np.concatenate(all_weights)
    return np.concatenate(all_verts), all_faces, weights / weights.sum(1, keepdims=True)


def _skin_material() -> bpy.types.Material:
    mat = bpy.data.materials.get("COUCH_mannequin")
    if mat is not None:
        return mat
    mat = bpy.data.materials.new("COUCH_mannequin")
    mat.diffuse_color = _SKIN_COLOUR
    mat.roughness = 0.6
    tree = mat.node_tree
    bsdf = next((n for n in tree.nodes if n.type == "BSDF_PRINCIPLED"), None) if tree else None
    if bsdf is not None:
        bsdf.inputs["Base Color"].default_value = _SKIN_COLOUR
        bsdf.inputs["Roughness"].default_value = 0.6
    return mat


def create_body(body: Body, name: str = "COUCH_SMPL",
                collection: bpy.types.Collection | None = None) -> bpy.types.Object:
    """The add-on's SMPL armature (`create_smpl_armature`) with a skinned mannequin mesh child
    (`<name>_mesh`: vertex groups named after the bones, an Armature modifier, a neutral material).
    Returns the armature; its `couch_body_height` property holds the body height."""
    coll = collection or bpy.context.scene.collection
    arm = create_smpl_armature(body, name, coll)
    verts, faces, weights = mannequin_mesh(body)
    mesh = bpy.data.meshes.new(f"{name}_mesh")
    mesh.from_pydata(verts.tolist(), [], faces)
    mesh.validate(clean_customdata=False)
    mesh.shade_smooth()
    mesh.materials.append(_skin_material())
    obj = bpy.data.objects.new(f"{name}_mesh", mesh)
    coll.objects.link(obj)
    obj.parent = arm
    for j, bone in enumerate(JOINT_NAMES):
        group = obj.vertex_groups.new(name=bone)
        levels = np.round(weights[:, j] * 64).astype(int)  # weights in steps of 1/64: one add per level
        for level in np.unique(levels[levels > 0]):
            group.add(np.flatnonzero(levels == level).tolist(), float(level) / 64.0, "REPLACE")
    mod = obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    mod.use_vertex_groups = True
    obj[HEIGHT_PROPERTY] = float(body.height)
    return arm


# --------------------------------------------------------------------------------- other rigs

# Bone names per convention, in SMPL joint order (None: the convention has no such joint).
_CONVENTIONS: dict[str, tuple[str | None, ...]] = {
    "smpl": JOINT_NAMES,
    "smplx": SMPLX_NAMES + (None, None),
}
_HAND_FALLBACK = {"smplx": ("left_middle1", "right_middle1"), "smpl": (None, None)}
_REQUIRED = tuple(range(NUM_NET_JOINTS))  # the networks' 22 joints; the hands are optional
_T_POSE_DEG = 35.0
_UP_SNAP_DEG = 30.0
_LEFT_SNAP_DEG = 5.0


def armature_of(obj: bpy.types.Object | None) -> bpy.types.Object | None:
    """The armature for a picked object: itself, its armature parent, or its Armature modifier's."""
    if obj is None:
        return None
    if obj.type == "ARMATURE":
        return obj
    if obj.parent is not None and obj.parent.type == "ARMATURE":
        return obj.parent
    for mod in getattr(obj, "modifiers", []):
        if mod.type == "ARMATURE" and mod.object is not None:
            return mod.object
    return None


def _match_bones(arm: bpy.types.Object) -> tuple[str, str, list[str | None]]:
    """The convention and prefix that name the most SMPL joints, with the bone per joint."""
    bones = list(arm.data.bones.keys())
    tally: dict[tuple[str, str], dict[int, str]] = {}
    for conv, names in _CONVENTIONS.items():
        lowered = [(i, n, n.lower()) for i, n in enumerate(names) if n is not None]
        for b in bones:
            bl = b.lower()
            for i, n, nl in lowered:
                if bl.endswith(nl):
                    found = tally.setdefault((conv, b[: len(b) - len(n)]), {})
                    if i not in found or b.endswith(n):  # an exact-case match wins
                        found[i] = b
    if not tally:
        return "smpl", "", [None] * len(JOINT_NAMES)
    (conv, prefix), found = max(tally.items(), key=lambda kv: (sum(i in kv[1] for i in _REQUIRED), kv[0][0]))
    return conv, prefix, [found.get(i) for i in range(len(JOINT_NAMES))]


def world_rotation_scale(arm: bpy.types.Object) -> tuple[np.ndarray, float]:
    """The armature object's world rotation (3, 3) and its uniform scale; raises RigError for others."""
    m = np.array(arm.matrix_world)[:3, :3]
    norms = np.linalg.norm(m, axis=0)
    scale = float(norms.mean())
    if scale <= 0 or np.ptp(norms) > 0.01 * scale or np.linalg.det(m) <= 0:
        raise RigError(f"Armature '{arm.name}' has a non-uniform or mirrored scale {tuple(np.round(norms, 4))}: "
                       "apply the scale (Ctrl+A > Scale) or give it the same scale on every axis.")
    return m / scale, scale


def _snap(v: np.ndarray, max_deg: float) -> np.ndarray | None:
    """The signed armature axis nearest to the unit vector v, or None when further than max_deg."""
    i = int(np.argmax(np.abs(v)))
    if np.degrees(np.arccos(np.clip(abs(v[i]), -1, 1))) > max_deg:
        return None
    out = np.zeros(3)
    out[i] = np.sign(v[i])
    return out


def rest_joints(arm: bpy.types.Object, bone_names: list[str | None]) -> tuple[np.ndarray, float, np.ndarray]:
    """The rig's rest frame (`rest_frame`), its world scale and the mapped bones' rest heads in that
    frame (metres; NaN rows for unmapped joints): what the Body is read from, for every rig kind."""
    _, scale = world_rotation_scale(arm)
    c = rest_frame(arm, bone_names)
    pos = np.full((len(JOINT_NAMES), 3), np.nan)
    for j, n in enumerate(bone_names):
        if n is not None:
            pos[j] = c @ np.array(arm.data.bones[n].head_local) * scale
    return c, scale, pos


def rest_frame(arm: bpy.types.Object, bone_names: list[str | None]) -> np.ndarray:
    """C (3, 3): armature space to the canonical character frame (Z up, facing -Y, left +X) of the
    rig's rest pose, from its bones' rest heads (see the module docstring)."""
    heads = {j: np.array(arm.data.bones[n].head_local) for j, n in enumerate(bone_names) if n is not None}
    need = ("Pelvis", "L_Hip", "R_Hip", "L_Ankle", "R_Ankle", "Head", "L_Shoulder", "R_Shoulder")
    missing = [n for n in need if JOINT_INDEX[n] not in heads]
    if missing:
        raise RigError(f"Armature '{arm.name}' lacks the bones for {missing}, needed to find its rest pose.")
    h = {n: heads[JOINT_INDEX[n]] for n in need}
    up = h["Head"] - 0.5 * (h["L_Ankle"] + h["R_Ankle"])
    up_axis = _snap(up / np.linalg.norm(up), _UP_SNAP_DEG)
    if up_axis is None:
        raise RigError(f"Armature '{arm.name}' does not stand along an axis in its rest pose (feet to head "
                       f"{tuple(np.round(up, 3))}): the rest pose must be SMPL's standing T-pose.")
    left = (h["L_Hip"] - h["R_Hip"]) + (h["L_Shoulder"] - h["R_Shoulder"])
    left = left - np.dot(left, up_axis) * up_axis
    if np.linalg.norm(left) < 1e-6:
        raise RigError(f"Armature '{arm.name}': its left and right hips and shoulders coincide.")
    left /= np.linalg.norm(left)
    snapped = _snap(left, _LEFT_SNAP_DEG)
    left = snapped if snapped is not None else left
    return np.stack([left, np.cross(up_axis, left), up_axis])


def _check_hierarchy(arm: bpy.types.Object, names: list[str | None]) -> None:
    bone_joint = {n: j for j, n in enumerate(names) if n is not None}
    wrong = []
    for j, n in enumerate(names):
        if n is None or j == 0:
            continue
        p = int(PARENTS[j])
        while p >= 0 and names[p] is None:
            p = int(PARENTS[p])
        anc = arm.data.bones[n].parent
        while anc is not None and anc.name not in bone_joint:
            anc = anc.parent
        if (anc.name if anc is not None else None) != names[p]:
            wrong.append(f"{n} (parent {anc.name if anc else None}, expected {names[p]})")
    if wrong:
        raise RigError(f"Armature '{arm.name}' is not parented like SMPL: {', '.join(wrong)}.")
    pelvis = arm.data.bones[names[0]]
    if pelvis.use_connect:
        raise RigError(f"Armature '{arm.name}': the pelvis bone '{names[0]}' is connected to its parent, so it "
                       "cannot move; disconnect it in Edit Mode (Alt+P > Disconnect Bone).")


def _angle_deg(v: np.ndarray, target: tuple[float, float, float]) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(v / np.linalg.norm(v), target), -1, 1))))


def _check_t_pose(arm: bpy.types.Object, pos: np.ndarray) -> None:
    """pos: (24, 3) canonical rest joints. The limbs must be where SMPL's rest pose has them."""
    problems = []
    for side, sign in (("L", 1.0), ("R", -1.0)):
        arm_dir = pos[JOINT_INDEX[f"{side}_Wrist"]] - pos[JOINT_INDEX[f"{side}_Shoulder"]]
        if _angle_deg(arm_dir, (sign, 0.0, 0.0)) > _T_POSE_DEG:
            problems.append(f"the {'left' if sign > 0 else 'right'} arm is not horizontal and sideways")
        leg = pos[JOINT_INDEX[f"{side}_Ankle"]] - pos[JOINT_INDEX[f"{side}_Hip"]]
        if _angle_deg(leg, (0.0, 0.0, -1.0)) > _T_POSE_DEG:
            problems.append(f"the {'left' if sign > 0 else 'right'} leg does not point down")
    feet = (pos[JOINT_INDEX["L_Foot"]] + pos[JOINT_INDEX["R_Foot"]] - pos[JOINT_INDEX["L_Ankle"]]
            - pos[JOINT_INDEX["R_Ankle"]])
    if feet[1] > 0:
        problems.append("the feet point backwards (left and right bones swapped?)")
    if problems:
        raise RigError(f"Armature '{arm.name}' is not in SMPL's rest T-pose: {'; '.join(problems)}. Use the "
                       "rig as the SMPL / SMPL-X add-on makes it, or press Create SMPL body.")


def find_rig(arm: bpy.types.Object, mapping: dict[str, str] | None = None) -> RigInfo:
    """Which bone is which SMPL joint, and the rig's rest body (see the module docstring).
    `mapping` (SMPL joint name -> bone name, "" for none; `L_Hand` / `R_Hand`: the palm bones)
    overrides the automatic mapping of other humanoid rigs. Raises RigError with a message for the
    user when the armature cannot be driven."""
    if arm is None or arm.type != "ARMATURE":
        raise RigError(f"'{getattr(arm, 'name', None)}' is not an armature: pick a humanoid armature (SMPL, SMPL-X, "
                       "Mixamo, Unreal mannequin, Rigify, Auto-Rig Pro or Left/Right, .L/.R, _l/_r names), or press "
                       "Create SMPL body.")
    conv, prefix, names = _match_bones(arm)
    found = sum(names[j] is not None for j in _REQUIRED)
    if mapping or found < len(_REQUIRED):
        other = bone_mapping(arm)
        if mapping or sum(bool(other[JOINT_NAMES[j]]) for j in _REQUIRED) > found:
            return _find_humanoid(arm, mapping)
    missing = [f"{prefix}{_CONVENTIONS[conv][j]}" for j in _REQUIRED if names[j] is None]
    if missing:
        raise RigError(f"Armature '{arm.name}' is missing the SMPL bones {', '.join(missing)} (as {conv.upper()} "
                       "names them). Pick a humanoid armature (SMPL, SMPL-X, Mixamo, Unreal mannequin, Rigify, "
                       "Auto-Rig Pro or Left/Right, .L/.R, _l/_r names), map its bones in COUCH > Body > Bone "
                       "mapping, or press Create SMPL body.")
    if conv == "smpl" and prefix == "" and HEIGHT_PROPERTY in arm:
        conv = "couch"
    _check_hierarchy(arm, names)
    c, scale, pos = rest_joints(arm, names)
    for side, j in ((0, JOINT_INDEX["L_Hand"]), (1, JOINT_INDEX["R_Hand"])):
        if names[j] is not None:
            continue
        wrist, elbow = pos[PARENTS[j]], pos[PARENTS[PARENTS[j]]]
        finger = _HAND_FALLBACK.get(conv, (None, None))[side]
        bone = arm.data.bones.get(prefix + finger) if finger else None
        if bone is not None:
            pos[j] = c @ np.array(bone.head_local) * scale
        else:
            pos[j] = wrist + (wrist - elbow) / 3.0
    _check_t_pose(arm, pos)
    offsets = np.zeros_like(pos)
    offsets[1:] = pos[1:] - pos[PARENTS[1:]]
    if conv == "couch":
        height = float(arm[HEIGHT_PROPERTY]) * scale
    else:
        height = float((pos[JOINT_INDEX["Head"], 2] - pos[:, 2].min())
                       / (1.0 - HEAD_TOP_FRACTION - FOOT_JOINT_HEIGHT_FRACTION))
    return RigInfo(names, Body(offsets, height), conv, prefix, scale)


# --------------------------------------------------------------------------- other humanoid rigs

# Joints whose rest bone is turned onto SMPL's T-pose direction towards their child (limbs only: the
# trunk keeps the rig's own shape), with that child.
_LIMB_CHILD = {f"{s}_{a}": f"{s}_{b}" for s in "LR" for a, b in (
    ("Collar", "Shoulder"), ("Shoulder", "Elbow"), ("Elbow", "Wrist"), ("Wrist", "Hand"),
    ("Hip", "Knee"), ("Knee", "Ankle"), ("Ankle", "Foot"))}
_OPTIONAL = {JOINT_INDEX["Spine1"], JOINT_INDEX["Spine2"]}  # a short spine: interpolated, folded in the bake


def _turn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction a onto direction b (3, 3)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -0.999999:  # opposite: half a turn about any axis across a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def bone_mapping(arm: bpy.types.Object) -> dict[str, str]:
    """The automatic mapping of a humanoid rig as SMPL joint -> bone ("" where none; `L_Hand` /
    `R_Hand` are the palm bones), the form the panel's mapping list edits."""
    m = map_bones([(b.name, b.parent.name if b.parent else None) for b in arm.data.bones])
    out = {JOINT_NAMES[j]: (n or "") for j, n in enumerate(m.joints)}
    out["L_Hand"], out["R_Hand"] = m.palms[0] or "", m.palms[1] or ""
    return out


def _find_humanoid(arm: bpy.types.Object, mapping: dict[str, str] | None) -> RigInfo:
    """A humanoid rig that is not SMPL: map its bones, read its rest pose (T or A pose, any bone axis,
    roll and scale) and turn it onto SMPL's T-pose: K_j per limb joint (the rest compensation the
    bake applies) and the body of the T-posed rig's own proportions."""
    auto = bone_mapping(arm)
    chosen = dict(auto, **(mapping or {}))
    bad = [f"{b} (for {j})" for j, b in chosen.items() if b and b not in arm.data.bones]
    if bad:
        raise RigError(f"Armature '{arm.name}' has no bones {', '.join(bad)}: fix them in COUCH > Body > Bone mapping "
                       "(Auto-map fills it in again).")
    names: list[str | None] = [chosen.get(n) or None for n in JOINT_NAMES]
    palms = (names[JOINT_INDEX["L_Hand"]], names[JOINT_INDEX["R_Hand"]])
    names[JOINT_INDEX["L_Hand"]] = names[JOINT_INDEX["R_Hand"]] = None
    missing = [f"{JOINT_ROLES[JOINT_NAMES[j]]} ({JOINT_NAMES[j]})" for j in _REQUIRED
               if names[j] is None and j not in _OPTIONAL]
    if missing:
        raise RigError(f"Armature '{arm.name}' is missing bones for the {', '.join(missing)}. Set them in COUCH > "
                       "Body > Bone mapping, or pick a humanoid rig (SMPL, SMPL-X, Mixamo, Unreal mannequin, "
                       "Rigify, Auto-Rig Pro or Left/Right, .L/.R, _l/_r names).")
    bones = [(b.name, b.parent.name if b.parent else None) for b in arm.data.bones]
    wrong = check_hierarchy(names, mapping_hierarchy(bones))
    if wrong:
        raise RigError(f"Armature '{arm.name}' is not parented like a humanoid: {'; '.join(wrong)}. Fix the bone "
                       "mapping in COUCH > Body > Bone mapping.")
    if arm.data.bones[names[0]].use_connect:
        raise RigError(f"Armature '{arm.name}': the pelvis bone '{names[0]}' is connected to its parent, so it "
                       "cannot move; disconnect it in Edit Mode (Alt+P > Disconnect Bone).")
    c, scale, pos = rest_joints(arm, names)
    s1, s2, s3 = JOINT_INDEX["Spine1"], JOINT_INDEX["Spine2"], JOINT_INDEX["Spine3"]
    if names[s1] is None:
        pos[s1] = pos[0] + (pos[s3] - pos[0]) / 3.0
    if names[s2] is None:
        pos[s2] = 0.5 * (pos[s1] + pos[s3])
    for side, j in ((0, JOINT_INDEX["L_Hand"]), (1, JOINT_INDEX["R_Hand"])):
        wrist, elbow = pos[PARENTS[j]], pos[PARENTS[PARENTS[j]]]
        pos[j] = (c @ np.array(arm.data.bones[palms[side]].head_local) * scale if palms[side]
                  else wrist + (wrist - elbow) / 3.0)
    template = make_body(1.70).offsets
    fix = np.tile(np.eye(3), (len(JOINT_NAMES), 1, 1))
    for joint, child in _LIMB_CHILD.items():
        j, k = JOINT_INDEX[joint], JOINT_INDEX[child]
        fix[j] = _turn(pos[k] - pos[j], template[k])
    offsets = np.zeros_like(pos)
    offsets[1:] = np.einsum("nij,nj->ni", fix[PARENTS[1:]], pos[1:] - pos[PARENTS[1:]])
    tposed = rest_positions(offsets)
    feet = (tposed[JOINT_INDEX["L_Foot"]] + tposed[JOINT_INDEX["R_Foot"]] - tposed[JOINT_INDEX["L_Ankle"]]
            - tposed[JOINT_INDEX["R_Ankle"]])
    legs = [pos[JOINT_INDEX[f"{s}_Ankle"]] - pos[JOINT_INDEX[f"{s}_Hip"]] for s in "LR"]
    if feet[1] > 0 or any(_angle_deg(leg, (0.0, 0.0, -1.0)) > _T_POSE_DEG for leg in legs):
        raise RigError(f"Armature '{arm.name}' does not stand in its rest pose (legs down, toes forward): check the "
                       "left / right bones in COUCH > Body > Bone mapping.")
    height = float((tposed[JOINT_INDEX["Head"], 2] - tposed[:, 2].min())
                   / (1.0 - HEAD_TOP_FRACTION - FOOT_JOINT_HEIGHT_FRACTION))
    auto_map = map_bones(bones)
    controls = tuple(auto_map.controls)
    if controls and not any(controls[j] for j, n in enumerate(names) if n is not None):
        controls = ()
    return RigInfo(names, Body(offsets, height), auto_map.kind, "", scale, fix, palms, controls,
                   tuple(auto_map.switches) if controls else (), tuple(auto_map.ik_controls) if controls else (),
                   tuple(auto_map.poles) if controls else ())
