"""The add-on's operators (`bpy.ops.couch.*`): every one does its work in `execute()`, so they run the
same from the panel, from scripts and in background mode (`blender -b` or the bpy module).

Long bakes. From the panel (a window), Bake and Bake variants are modal: the rollout runs on a worker thread
(`core.cancel.Worker`, numpy only), a timer shows its progress in the progress bar and status bar,
Esc cancels it, and only a finished rollout is keyed, on the UI thread. Without a window `invoke`
falls back to `execute()`. A script stops a blocking Bake or Bake variants with `cancel_check`
(called with the fraction done, about once a second of motion). A cancel changes nothing. Keying
onto a rig driven by controls (Rigify) happens after the rollout and is not cancellable.

Bad input never half-happens: each operator first reads and checks everything it needs (chair,
estimate, start, contacts, armature, model file) and only then changes the scene; a failure reports
an ERROR that says what is wrong and how to fix it, returns {'CANCELLED'} and leaves the scene as it
was (anything made before an unexpected exception is deleted again).

Conventions (see properties.py): the start object's heading is its Z rotation (the character faces
-Y at yaw 0; exactly: its local +Z when that lies near the floor plane, as on the add-on's start
arrow, else its local -Y, projected onto the floor). Sample contacts draws ContactNet sample number
`contact_sample` of seed `seed` (the k-th row of a batch drawn with that seed, so it is the same
whatever was drawn before) and then counts `contact_sample` up: pressing again gives the next sample;
set Sample back to 0 (or change Seed) to start over.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import bpy
import numpy as np
from bpy.app.translations import pgettext_rpt as rpt_
from bpy.props import BoolProperty
from mathutils import Matrix, Vector

from ..core.cancel import Cancelled, Worker
from ..core.chair import ChairError, ChairEstimate, override, sit_target
from ..core.mesh_field import MeshField
from ..core.nets import ModelFileError, Models
from ..core.rollout import make_scene, sample_contacts, synthesize
from ..core.skeleton import make_body, yaw_of_direction
from . import models_cache

MAX_START_DISTANCE = 20.0     # m from the seat centre
START_CLEARANCE = 0.10        # m between the start column and the chair
MAX_CONTACT_DISTANCE = 0.10   # m from a contact marker to the chair surface
START_DISTANCE = 3.0          # m in front of the seat where Add start puts the start
CHAIR_KEY = "couch_chair"     # custom property on the markers: the chair they were made for
SEAT_NAME, FRONT_NAME, START_NAME = "COUCH_seat", "COUCH_front", "COUCH_start"
CONTACT_NAMES = ("COUCH_contact_L", "COUCH_contact_R")
_ID_COLLECTIONS = ("objects", "meshes", "armatures", "actions", "materials", "images", "collections", "cameras",
                   "lights", "worlds", "textures", "node_groups")


class UserError(Exception):
    """Input the operator cannot use; the message is for the user (what is wrong, how to fix it)."""


# ---------------------------------------------------------------- reading the scene

def settings(context: bpy.types.Context) -> Any:
    return context.scene.couch


def chair_world_mesh(chair: bpy.types.Object | bpy.types.Collection, depsgraph: bpy.types.Depsgraph
                     ) -> tuple[np.ndarray, np.ndarray]:
    """World-space vertices (N, 3) and triangles (M, 3) of the chair's evaluated meshes joined
    (an object with its children and instanced collections, or a collection; modifiers, unapplied
    rotation/scale and parents included). Nothing is added to bpy.data."""
    from .chair_source import mesh_parts, world_mesh

    return world_mesh(mesh_parts(chair), depsgraph)


def heading_of_object(obj: bpy.types.Object) -> float:
    """Yaw (0 = facing -Y) an object stands for: its local +Z when that lies near the floor plane
    (the add-on's arrows), else its local -Y, projected onto the floor."""
    m = np.array(obj.matrix_world)[:3, :3]
    z = m[:, 2] / max(np.linalg.norm(m[:, 2]), 1e-12)
    facing = z[:2] if abs(z[2]) < 0.7 else -m[:2, 1]
    if np.linalg.norm(facing) < 1e-9:
        return 0.0
    return float(yaw_of_direction(facing))


def _location(obj: bpy.types.Object) -> np.ndarray:
    return np.array(obj.matrix_world.translation)


def _alive(idb: Any) -> Any:
    """The object (or collection) if it still exists in the file (a pointer can outlive a deleted one)."""
    if idb is None:
        return None
    try:
        data = bpy.data.collections if isinstance(idb, bpy.types.Collection) else bpy.data.objects
        return idb if idb.name in data and data[idb.name] == idb else None
    except ReferenceError:
        return None


def chair_owner(s: Any) -> bpy.types.Object | bpy.types.Collection | None:
    """What the user picked as the chair: the chair collection when one is set, else the chair object."""
    return _alive(s.chair_collection) or _alive(s.chair)


def chair_key(chair: bpy.types.Object | bpy.types.Collection) -> str:
    """The name the markers record for their chair (a collection's is prefixed, objects' are plain)."""
    return f"collection:{chair.name}" if isinstance(chair, bpy.types.Collection) else chair.name


def _chair(s: Any) -> bpy.types.Object | bpy.types.Collection:
    """The chosen chair, checked to hold at least one mesh. Raises UserError."""
    from .chair_source import mesh_parts

    chair = chair_owner(s)
    if chair is None:
        raise UserError(rpt_("No chair: pick the chair in COUCH > Chair (a mesh, an empty with the chair's parts or "
                             "its collection instanced, or a collection)."))
    if mesh_parts(chair):
        return chair
    if isinstance(chair, bpy.types.Collection):
        raise UserError(rpt_("The collection '{}' holds no mesh that renders: pick the collection the chair's meshes "
                             "are in.").format(chair.name))
    if chair.type == "EMPTY":
        raise UserError(rpt_("'{}' is an empty with no mesh under it (no mesh children, no instanced collection "
                             "with meshes): pick the chair's mesh, its parent empty or its collection "
                             "instance.").format(chair.name))
    kind = chair.type.lower() if chair.type != "MESH" else "mesh hidden from renders"
    raise UserError(rpt_("'{}' is a {}, not a mesh: pick the chair's mesh object in COUCH > Chair (or convert it: "
                         "Object > Convert > Mesh).").format(chair.name, kind))


def markers_for(s: Any, chair: bpy.types.Object | bpy.types.Collection | None
                ) -> tuple[bpy.types.Object | None, bpy.types.Object | None]:
    """The seat marker and front arrow when both exist and were made for this chair."""
    seat, front = _alive(s.seat_marker), _alive(s.front_marker)
    if chair is None or seat is None or front is None or seat.get(CHAIR_KEY) != chair_key(chair):
        return None, None
    return seat, front


def read_chair(context: bpy.types.Context, use_markers: bool = True
               ) -> tuple[bpy.types.Object | bpy.types.Collection, ChairEstimate]:
    """The chosen chair and its canonical frame: the estimate, overridden by the seat marker and
    front arrow when they belong to this chair. Raises UserError."""
    s = settings(context)
    chair = _chair(s)
    verts, tris = chair_world_mesh(chair, context.evaluated_depsgraph_get())
    try:
        est = models_cache.get_estimate(verts, tris)
    except ChairError as e:
        raise UserError(f"Chair '{chair.name}': {e}") from e
    if use_markers:
        seat, front = markers_for(s, chair)
        if seat is not None:
            est = override(est, _location(seat), heading_of_object(front))
    return chair, est


def chair_field(est: ChairEstimate) -> MeshField:
    return models_cache.get_field(est.canonical_vertices(), est.faces)


def load_models(context: bpy.types.Context) -> Models:
    try:
        return models_cache.get_models(models_cache.weights_path(context))
    except ModelFileError as e:
        raise UserError(f"{e}. Or set a model file in Edit > Preferences > Add-ons > COUCH > Weights file.") from e


def read_start(s: Any, est: ChairEstimate, field: MeshField) -> tuple[np.ndarray, float]:
    """Start (x, y) and heading; checks it is near the chair but outside it. Raises UserError."""
    start = _alive(s.start)
    if start is None:
        raise UserError("No start point: press Add start (or pick an object on the floor in COUCH > Start).")
    p = _location(start)
    dist = float(np.linalg.norm(p[:2] - est.seat_centre[:2]))
    if dist > MAX_START_DISTANCE:
        raise UserError(f"The start '{start.name}' is {dist:.1f} m from the chair (at most {MAX_START_DISTANCE:g} m): "
                        "move it closer to the chair, or press Add start.")
    zs = np.arange(0.05, 1.65, 0.05)
    column = est.to_canonical(np.stack([np.full_like(zs, p[0]), np.full_like(zs, p[1]), est.floor_z + zs], -1))
    gap = float(field.signed_distance(column).min())
    if gap < START_CLEARANCE:
        where = "inside" if gap < 0 else f"{gap * 100:.0f} cm from"
        raise UserError(f"The start '{start.name}' is {where} the chair (a standing person there would touch it): move "
                        "it at least half a metre away from the chair, or press Add start.")
    return p[:2].copy(), heading_of_object(start)


def read_contacts(s: Any, est: ChairEstimate, field: MeshField) -> np.ndarray:
    """(2, 3) world palm targets, NaN rows for hands that are off. Raises UserError."""
    out = np.full((2, 3), np.nan)
    for h, (side, use, obj) in enumerate((("Left", s.use_left, s.left_contact),
                                          ("Right", s.use_right, s.right_contact))):
        if not use:
            continue
        obj = _alive(obj)
        if obj is None:
            raise UserError(f"{side} hand contact is on but has no marker: press Add contacts or Sample contacts, "
                            f"or untick {side} hand.")
        p = _location(obj)
        d = float(field.distance(est.to_canonical(p[None]))[0])
        if d > MAX_CONTACT_DISTANCE:
            raise UserError(f"The {side.lower()} contact '{obj.name}' is {d * 100:.0f} cm from the chair's surface "
                            f"(at most {MAX_CONTACT_DISTANCE * 100:.0f} cm): press Snap to chair, or move it onto "
                            "the chair.")
        out[h] = p
    return out


def _picked_armature(s: Any, missing: str) -> bpy.types.Object:
    """The chosen armature, or a UserError saying `missing` when none is picked (or it was deleted)."""
    arm = _alive(s.armature)
    if arm is None:
        raise UserError(missing)
    return arm


def _edited_bone_map(s: Any, arm: bpy.types.Object) -> dict[str, str] | None:
    """The panel's bone mapping list, when it was filled for this armature (else None: map by names)."""
    if s.bone_map_rig == arm.name and len(s.bone_map):
        return {it.joint: it.bone for it in s.bone_map}
    return None


def _shown_objects(s: Any) -> list[bpy.types.Object]:
    """What a preview shows: the chair's meshes and the armature, those that still exist."""
    return [o for o in (*_chair_objects(chair_owner(s)), _alive(s.armature)) if o is not None]


def read_armature(s: Any) -> tuple[bpy.types.Object | None, Any]:
    """The chosen armature and its `RigInfo` (None, None: Bake makes the add-on's body). Raises UserError."""
    from .rig import RigError, find_rig

    arm = _alive(s.armature)
    if arm is None:
        return None, None
    try:
        return arm, find_rig(arm, _edited_bone_map(s, arm))
    except RigError as e:
        raise UserError(str(e)) from e


COLLECTION_NAME = "COUCH"


def couch_collection(context: bpy.types.Context) -> bpy.types.Collection:
    """The scene's `COUCH` collection (made on first use) that holds the markers and the body, so
    they can be hidden, excluded or deleted together and do not clutter the scene root."""
    root = context.scene.collection
    coll = next((c for c in root.children if c.get("couch_collection")), None)
    if coll is None:
        coll = bpy.data.collections.new(COLLECTION_NAME)
        coll["couch_collection"] = True
        root.children.link(coll)
    return coll


def _new_empty(context: bpy.types.Context, name: str, display: str, size: float) -> bpy.types.Object:
    obj = bpy.data.objects.new(name, None)
    obj.empty_display_type = display
    obj.empty_display_size = size
    couch_collection(context).objects.link(obj)
    return obj


def _flat_arrow_rotation(yaw: float) -> tuple[float, float, float]:
    """Euler XYZ that lays an empty flat with its local +Z pointing along facing(yaw): Rz(yaw) Rx(90)."""
    return (math.pi / 2, 0.0, yaw)


@contextmanager
def _undo_on_error() -> Iterator[None]:
    """Delete every datablock made inside the block when it raises (then re-raise)."""
    before = {name: {i.as_pointer() for i in getattr(bpy.data, name)} for name in _ID_COLLECTIONS}
    try:
        yield
    except BaseException:
        for name in _ID_COLLECTIONS:
            coll = getattr(bpy.data, name)
            for item in [i for i in coll if i.as_pointer() not in before[name]]:
                coll.remove(item)
        raise


class _Operator(bpy.types.Operator):
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        """Greyed out, with the reason as its tooltip, where it cannot run at all; bad input is
        reported by execute() instead (a message that says what to fix)."""
        if getattr(context, "scene", None) is None or not hasattr(context.scene, "couch"):
            cls.poll_message_set("COUCH needs a scene (the add-on's settings live on it)")
            return False
        if getattr(context, "mode", "OBJECT") != "OBJECT":
            cls.poll_message_set("COUCH works in Object Mode: press Tab (or Ctrl+Tab) to leave the current mode")
            return False
        return True

    def fail(self, message: str) -> set[str]:
        self.report({"ERROR"}, message)
        return {"CANCELLED"}

    def execute(self, context: bpy.types.Context) -> set[str]:
        try:
            with _undo_on_error():
                return self.run(context)
        except UserError as e:
            return self.fail(str(e))
        except Cancelled:
            self.report({"WARNING"}, rpt_("{} cancelled; nothing was changed").format(self.bl_label))
            return {"CANCELLED"}
        except Exception as e:  # a bug, not bad input: still cancel cleanly, and say where to look
            import traceback

            traceback.print_exc()
            return self.fail(f"{self.bl_label} failed unexpectedly ({type(e).__name__}: {e}); nothing was changed. "
                             "The console has the details; please report it.")

    def run(self, context: bpy.types.Context) -> set[str]:
        raise NotImplementedError


# ---------------------------------------------------------------- chair

class COUCH_OT_estimate_chair(_Operator):
    """Estimate the chair's seat and front and show them as a seat marker and a front arrow you can move and turn"""

    bl_idname = "couch.estimate_chair"
    bl_label = "Estimate chair"

    def run(self, context: bpy.types.Context) -> set[str]:
        s = settings(context)
        chair, est = read_chair(context, use_markers=False)
        seat = _alive(s.seat_marker) or _new_empty(context, SEAT_NAME, "CIRCLE", 0.2)
        front = _alive(s.front_marker) or _new_empty(context, FRONT_NAME, "SINGLE_ARROW", 0.45)
        front.parent = None
        seat.rotation_mode = front.rotation_mode = "XYZ"
        seat.location = Vector(est.seat_centre)
        seat.rotation_euler = _flat_arrow_rotation(est.yaw)
        seat.scale = (1.0, 1.0, 1.0)
        context.view_layer.update()
        front.parent = seat
        front.matrix_parent_inverse = Matrix.Identity(4)
        front.location, front.rotation_euler, front.scale = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
        seat[CHAIR_KEY] = front[CHAIR_KEY] = chair_key(chair)
        s.seat_marker, s.front_marker = seat, front
        guess = "" if est.has_back else " (no backrest found: the front is a guess, turn the arrow if needed)"
        self.report({"INFO"}, f"Chair '{chair.name}': seat {est.seat_height:.2f} m high, "
                              f"{np.ptp(est.seat_extent[:, 0]):.2f} x {np.ptp(est.seat_extent[:, 1]):.2f} m, "
                              f"facing {math.degrees(est.yaw):.0f} deg{guess}")
        return {"FINISHED"}


class COUCH_OT_flip_front(_Operator):
    """Turn the chair's front arrow by 180 degrees (when the estimate picked the back as the front)"""

    bl_idname = "couch.flip_front"
    bl_label = "Flip front"

    def run(self, context: bpy.types.Context) -> set[str]:
        s = settings(context)
        front = _alive(s.front_marker)
        if front is None:
            raise UserError("No front arrow to flip: press Estimate chair first.")
        p = front.matrix_world.translation.copy()
        turn = Matrix.Translation(p) @ Matrix.Rotation(math.pi, 4, "Z") @ Matrix.Translation(-p)
        front.matrix_world = turn @ front.matrix_world
        self.report({"INFO"}, f"Front now faces {math.degrees(heading_of_object(front)):.0f} deg")
        return {"FINISHED"}


# ---------------------------------------------------------------- start and contacts

class COUCH_OT_add_start(_Operator):
    """Put the start point on the floor in front of the chair, facing it (moves the existing start)"""

    bl_idname = "couch.add_start"
    bl_label = "Add start"

    def run(self, context: bpy.types.Context) -> set[str]:
        s = settings(context)
        _, est = read_chair(context)
        p = est.seat_centre + START_DISTANCE * est.front
        p[2] = est.floor_z
        yaw = float(yaw_of_direction(est.seat_centre[:2] - p[:2]))
        start = _alive(s.start) or _new_empty(context, START_NAME, "SINGLE_ARROW", 0.5)
        start.rotation_mode = "XYZ"
        start.location = Vector(p)
        start.rotation_euler = _flat_arrow_rotation(yaw)
        s.start = start
        self.report({"INFO"}, f"Start '{start.name}' {START_DISTANCE:g} m in front of the chair, facing it")
        return {"FINISHED"}


def _contact_markers(context: bpy.types.Context, s: Any) -> list[bpy.types.Object]:
    out = []
    for attr, name in zip(("left_contact", "right_contact"), CONTACT_NAMES, strict=True):
        obj = _alive(getattr(s, attr)) or _new_empty(context, name, "SPHERE", 0.03)
        setattr(s, attr, obj)
        out.append(obj)
    return out


class COUCH_OT_add_contacts(_Operator):
    """Add the two hand-contact markers (COUCH_contact_L/R) on the seat's front corners; move them where the palms
    should go"""

    bl_idname = "couch.add_contacts"
    bl_label = "Add contacts"

    def run(self, context: bpy.types.Context) -> set[str]:
        s = settings(context)
        _, est = read_chair(context)
        (x0, y0), (x1, _) = est.seat_extent
        inset = min(0.05, 0.25 * (x1 - x0))
        points = [est.to_world(np.array([x, y0 + 0.08, est.seat_height])) for x in (x1 - inset, x0 + inset)]
        for obj, p in zip(_contact_markers(context, s), points, strict=True):  # the sitter's left is +X
            obj.location = Vector(p)
        s.use_left = s.use_right = True
        self.report({"INFO"}, "Contacts on the seat's front corners: move them, or press Sample contacts")
        return {"FINISHED"}


def _closest_on_chair(context: bpy.types.Context, chair: bpy.types.Object | bpy.types.Collection
                      ) -> Callable[[np.ndarray], np.ndarray]:
    from mathutils.bvhtree import BVHTree

    verts, tris = chair_world_mesh(chair, context.evaluated_depsgraph_get())
    tree = BVHTree.FromPolygons([tuple(v) for v in verts], [tuple(t) for t in tris])

    def nearest(p: np.ndarray) -> np.ndarray:
        hit = tree.find_nearest(Vector(p))
        return np.array(hit[0]) if hit[0] is not None else p

    return nearest


class COUCH_OT_snap_contacts(_Operator):
    """Move the contact markers onto the nearest point of the chair's surface"""

    bl_idname = "couch.snap_contacts"
    bl_label = "Snap to chair"

    def run(self, context: bpy.types.Context) -> set[str]:
        s = settings(context)
        chair = _chair(s)
        markers = [m for m in (_alive(s.left_contact), _alive(s.right_contact)) if m is not None]
        if not markers:
            raise UserError("No contact markers to snap: press Add contacts (or pick objects in COUCH > Contacts).")
        nearest = _closest_on_chair(context, chair)
        moved = []
        for m in markers:
            p = _location(m)
            q = nearest(p)
            m.matrix_world.translation = Vector(q)
            moved.append(f"{m.name} {np.linalg.norm(q - p) * 100:.1f} cm")
        self.report({"INFO"}, f"Snapped to '{chair.name}': " + ", ".join(moved))
        return {"FINISHED"}


class COUCH_OT_sample_contacts(_Operator):
    """Let ContactNet propose where the hands go (press again for another sample of this seed)"""

    bl_idname = "couch.sample_contacts"
    bl_label = "Sample contacts"

    def run(self, context: bpy.types.Context) -> set[str]:
        s = settings(context)
        chair, est = read_chair(context)
        field = chair_field(est)
        models = load_models(context)
        k = int(s.contact_sample)
        try:
            sample = sample_contacts(models, field, est.pose, n=k + 1, seed=int(s.seed))[k]
        except ValueError as e:
            raise UserError(f"Cannot sample contacts: {e}. Use a model file with a ContactNet.") from e
        nearest = None
        markers = _contact_markers(context, s)
        used = []
        for h, (obj, attr) in enumerate(zip(markers, ("use_left", "use_right"), strict=True)):
            on = bool(np.isfinite(sample[h]).all())
            setattr(s, attr, on)
            if not on:
                continue
            p, note = sample[h], ""
            off = float(field.distance(est.to_canonical(p[None]))[0])
            if off > MAX_CONTACT_DISTANCE:  # a sample in the air: onto the surface, so Bake accepts it
                nearest = nearest or _closest_on_chair(context, chair)
                p, note = nearest(p), f" (snapped, it was {off * 100:.0f} cm off)"
            obj.location = Vector(p)
            used.append(("left" if h == 0 else "right") + note)
        s.contact_sample = k + 1
        self.report({"INFO"}, f"ContactNet sample {k} (seed {s.seed}) on '{chair.name}': "
                              f"{' and '.join(used) + ' hand' if used else 'no hand contacts'}")
        return {"FINISHED"}


class COUCH_OT_heatmap(_Operator):
    """Paint where ContactNet likes to put hands onto the chair (or remove the heatmap)"""

    bl_idname = "couch.heatmap"
    bl_label = "Contact heatmap"

    remove: BoolProperty(name="Remove", default=False, description="Remove the heatmap instead of painting it")

    def run(self, context: bpy.types.Context) -> set[str]:
        from .heatmap import heat_contacts, paint_heatmap, remove_heatmap

        s = settings(context)
        if self.remove:
            chair = _chair(s)
            removed = [obj.name for obj in _paintable_parts(chair)[0] if remove_heatmap(obj)]
            if not removed:
                raise UserError(rpt_("'{}' has no contact heatmap to remove.").format(chair.name))
            self.report({"INFO"}, rpt_("Removed the contact heatmap from {}").format(
                ", ".join(f"'{n}'" for n in removed)))
            return {"FINISHED"}
        chair, est = read_chair(context)
        parts, skipped = _paintable_parts(chair)
        if not parts:
            raise UserError(skipped)
        field = chair_field(est)
        models = load_models(context)
        texts = []
        try:
            contacts = heat_contacts(models, field, est.pose, samples=int(s.heatmap_samples), seed=int(s.seed))
            for obj in parts:
                texts.append(paint_heatmap(obj, models, field, est.pose, samples=int(s.heatmap_samples),
                                           seed=int(s.seed), contacts=contacts))
        except ValueError as e:
            raise UserError(f"Cannot paint the heatmap: {e}") from e
        if skipped:
            self.report({"WARNING"}, skipped)
        self.report({"INFO"}, "; ".join(texts))
        return {"FINISHED"}


def _paintable_parts(chair: bpy.types.Object | bpy.types.Collection) -> tuple[list[bpy.types.Object], str]:
    """The chair's meshes the heatmap may write into, and a warning naming those it must not: linked
    ones (the library owns them, a reload would drop the paint) and instanced ones (their data is
    the collection's, shared with every instance)."""
    from .chair_source import is_linked, mesh_parts

    parts, linked, instanced = [], [], []
    for obj, matrix in mesh_parts(chair):
        if is_linked(obj) or is_linked(obj.data):
            linked.append(obj)
        elif not np.allclose(np.array(matrix), np.array(obj.matrix_world), atol=1e-9):
            instanced.append(obj)
        elif obj not in parts:
            parts.append(obj)
    notes = []
    if linked:
        libs = sorted({(o.library or o.data.library).filepath if (o.library or o.data.library) else "an override"
                       for o in linked})
        notes.append(rpt_("{} linked from {} (not editable here: make it local with Object > Relations > Make "
                          "Local, or paint it in its library file)").format(
            ", ".join(f"'{o.name}'" for o in linked), ", ".join(libs)))
    if instanced:
        notes.append(rpt_("{} instanced from a collection (their mesh is shared by every instance: use Object > "
                          "Apply > Make Instances Real to paint this one)").format(
            ", ".join(f"'{o.name}'" for o in instanced)))
    text = ""
    if notes:
        text = rpt_("The contact heatmap is not written into {}.").format("; ".join(notes))
    return parts, text


# ---------------------------------------------------------------- body, bake, preview

class COUCH_OT_create_body(_Operator):
    """Create the add-on's SMPL armature with a mannequin mesh, at the body height set below"""

    bl_idname = "couch.create_body"
    bl_label = "Create SMPL body"

    def run(self, context: bpy.types.Context) -> set[str]:
        s = settings(context)
        arm = _create_body(float(s.body_height), couch_collection(context))
        s.armature = arm
        self.report({"INFO"}, f"Created '{arm.name}' ({s.body_height:.2f} m)")
        return {"FINISHED"}


def _create_body(height: float, collection: bpy.types.Collection | None = None) -> bpy.types.Object:
    from . import rig

    make = getattr(rig, "create_body", None) or rig.create_smpl_armature
    return make(make_body(height), collection=collection)


cancel_check: Callable[[float], bool] | None = None
"""A script's (or test's) hook: called with the fraction done during a blocking Bake or Bake variants;
True cancels it (nothing changed, {'CANCELLED'}). In the UI, Esc cancels Bake and Bake variants instead."""


class _Progress:
    """The window manager's progress bar and a status-bar text, where there is a window; raises
    `Cancelled` when `cancel_check` says so."""

    def __init__(self, context: bpy.types.Context, what: str) -> None:
        self.wm = context.window_manager if getattr(context, "window", None) is not None else None
        self.workspace = getattr(context, "workspace", None) if self.wm is not None else None
        self.what = what

    def __enter__(self) -> _Progress:
        if self.wm is not None:
            self.wm.progress_begin(0, 100)
        self(0.0)
        return self

    def __call__(self, fraction: float) -> None:
        if self.wm is not None:
            self.wm.progress_update(int(round(100 * fraction)))
        if self.workspace is not None:
            self.workspace.status_text_set(f"{self.what}: {100 * fraction:.0f}%")
        if cancel_check is not None and fraction > 0 and cancel_check(fraction):
            raise Cancelled

    def __exit__(self, *_: object) -> None:
        if self.wm is not None:
            self.wm.progress_end()
        if self.workspace is not None:
            self.workspace.status_text_set(None)


def curve_options(s: Any) -> dict[str, Any]:
    """The bake's curve settings (interpolation, and key reduction's tolerances when it is on)."""
    on = bool(s.key_reduce)
    return {"interpolation": str(s.key_interpolation),
            "angle_tolerance": float(s.key_angle_tolerance) if on else 0.0,
            "distance_tolerance": float(s.key_distance_tolerance) if on else 0.0,
            "effector_tolerance": float(s.key_effector_tolerance) if on else 0.0}


def _keys_note(actions: list[bpy.types.Action]) -> str:
    """", 12% of the keys kept" after a reduced bake (nothing when every key was kept)."""
    kept = sum(int(a.get("couch_keys", (0, 0))[0]) for a in actions)
    total = sum(int(a.get("couch_keys", (0, 0))[1]) for a in actions)
    return rpt_(", {:.0f}% of the keys kept").format(100.0 * kept / total) if total and kept < total else ""


def scene_fps(scene: bpy.types.Scene) -> float:
    """The frame rate the scene plays at (fps / fps_base: 29.97 for NTSC), which the bake keys at."""
    return float(scene.render.fps) / float(scene.render.fps_base or 1.0)


class _BakeInputs:
    """Everything a bake needs, read and checked before anything in the scene changes."""

    def __init__(self, context: bpy.types.Context) -> None:
        s = settings(context)
        self.chair, est = read_chair(context)
        field = chair_field(est)
        self.start, self.yaw = read_start(s, est, field)
        contacts = read_contacts(s, est, field)
        self.arm, self.info = read_armature(s)
        self.body = self.info.body if self.info is not None else make_body(float(s.body_height))
        self.models = load_models(context)
        self.task = make_scene(field, est.pose, sit_target(est, field, self.body), contacts)
        self.seconds, self.stand_up = float(s.seconds), bool(s.stand_up)
        self.contact_lock, self.style = bool(s.contact_lock), str(s.style)

    def synthesise(self, progress: Callable[[float], None]) -> Any:
        """The motion (pure numpy: safe on a worker thread); `progress` may raise `Cancelled`."""
        try:
            motion = synthesize(self.models, self.body, self.task, self.start, self.yaw, seconds=self.seconds,
                                stand_up=self.stand_up, contact_lock=self.contact_lock, style=self.style,
                                progress=progress)
        except ValueError as e:
            raise UserError(f"Synthesis failed: {e}") from e
        if not np.isfinite(motion.local_rot).all() or not np.isfinite(motion.pelvis).all():
            raise UserError("Synthesis produced non-finite poses: try another start point or seed.")
        return motion


_NAVIGATION_EVENTS = {"MIDDLEMOUSE", "WHEELUPMOUSE", "WHEELDOWNMOUSE", "MOUSEMOVE", "INBETWEEN_MOUSEMOVE",
                      "TRACKPADPAN", "TRACKPADZOOM", "MOUSEROTATE", "MOUSESMARTZOOM"}


class _ModalSynthesis(_Operator):
    """An operator whose rollout runs blocking in `execute()` (scripts, background mode, the tests:
    `cancel_check` can stop it) or, from the UI, on a worker thread with the progress bar and status
    text updated by a timer and Esc cancelling it (nothing changed). Subclasses read and check their
    inputs (`read`, an object with a pure-numpy `synthesise(progress)`) and change the scene only in
    `apply`, on the UI thread, once the rollout finished uncancelled."""

    def read(self, context: bpy.types.Context) -> Any:
        raise NotImplementedError

    def progress_text(self, inputs: Any) -> str:
        return rpt_("COUCH: synthesising")

    def apply(self, context: bpy.types.Context, inputs: Any, result: Any, t0: float) -> set[str]:
        raise NotImplementedError

    def run(self, context: bpy.types.Context) -> set[str]:
        """The blocking path: `cancel_check` can stop it."""
        t0 = time.perf_counter()
        inputs = self.read(context)
        with _Progress(context, self.progress_text(inputs)) as progress:
            result = inputs.synthesise(progress)
        return self.apply(context, inputs, result, t0)

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        """From the UI: the rollout on a worker thread, the progress bar and status text updated by a
        timer, Esc cancels (nothing changed); without a window, the blocking path."""
        if getattr(context, "window", None) is None:
            return self.execute(context)
        self._t0 = time.perf_counter()
        try:
            self._inputs = self.read(context)
        except UserError as e:
            return self.fail(str(e))
        wm = context.window_manager
        self._worker = Worker(self._inputs.synthesise)
        self._timer = wm.event_timer_add(0.1, window=context.window)
        self._progress = _Progress(context, rpt_("{} (Esc cancels)").format(self.progress_text(self._inputs)))
        self._progress.__enter__()
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _stop(self, context: bpy.types.Context) -> None:
        context.window_manager.event_timer_remove(self._timer)
        self._progress.__exit__()

    def modal(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        """Esc asks the worker to stop; each timer tick shows its progress and, once it ended, applies
        the result (or reports the cancel / the error, the scene unchanged)."""
        if event.type == "ESC" and event.value == "PRESS":
            self._worker.job.cancel()
        if event.type != "TIMER":
            return {"PASS_THROUGH"} if event.type in _NAVIGATION_EVENTS else {"RUNNING_MODAL"}
        if not self._worker.done:
            self._progress(self._worker.job.fraction)
            return {"RUNNING_MODAL"}
        self._stop(context)
        error = self._worker.error
        if isinstance(error, Cancelled):
            self.report({"WARNING"}, rpt_("{} cancelled; nothing was changed").format(self.bl_label))
            return {"CANCELLED"}
        if isinstance(error, UserError):
            return self.fail(str(error))
        if error is not None:
            return self.fail(rpt_("{} failed unexpectedly ({}: {}); nothing was changed.").format(
                self.bl_label, type(error).__name__, error))
        try:
            with _undo_on_error():
                return self.apply(context, self._inputs, self._worker.result, self._t0)
        except UserError as e:
            return self.fail(str(e))


class COUCH_OT_bake(_ModalSynthesis):
    """Synthesise the walk-up-and-sit motion and key it onto the armature as a new action (Esc cancels)"""

    bl_idname = "couch.bake"
    bl_label = "Bake"

    def read(self, context: bpy.types.Context) -> _BakeInputs:
        return _BakeInputs(context)

    def apply(self, context: bpy.types.Context, inputs: _BakeInputs, motion: Any, t0: float) -> set[str]:
        """Key the synthesised motion (the only step that changes the scene)."""
        from ..core.resample import resample_motion
        from .bake import bake_action

        s = settings(context)
        scene = context.scene
        chair, arm, info, body = inputs.chair, inputs.arm, inputs.info, inputs.body
        fps = scene_fps(scene)
        local_rot, pelvis = resample_motion(motion.local_rot, motion.pelvis, motion.fps, fps)
        rest_fix, controls = None, {}
        if arm is None:
            arm = _create_body(body.height, couch_collection(context))
            names = None
        else:
            names, rest_fix = list(info.bone_names), info.rest_fix
            controls = info.control_options()
        action = bake_action(arm, local_rot, pelvis, frame_start=int(s.frame_start),
                             name=f"COUCH_{chair.name}_{s.seed}", bone_names=names, rest_fix=rest_fix, **controls,
                             info=f"{chair.name}, seed {s.seed}, {s.style}, {float(s.seconds):g} s at {fps:g} fps"
                                  f"{', stand up' if s.stand_up else ''}", **curve_options(s))
        first, last = int(s.frame_start), int(s.frame_start) + len(pelvis) - 1
        scene.frame_start = min(scene.frame_start, first)
        scene.frame_end = max(scene.frame_end, last)
        s.armature = arm
        seconds = time.perf_counter() - t0
        self.report({"INFO"}, f"Baked {len(pelvis)} frames in {seconds:.1f} s onto '{arm.name}' "
                              f"(action '{action.name}', frames {first}-{last} at {fps:g} fps{_keys_note([action])})")
        need = motion.seconds_to_sit()
        if need is not None:
            self.report({"WARNING"}, f"{float(s.seconds):g} s is too short to sit down: the person only reaches "
                                     f"the seat after about {need - 1.0:.1f} s; set Duration to {math.ceil(need):d} s "
                                     "or more (or move the start closer).")
        return {"FINISHED"}


VARIANT_SHEET = "COUCH_variants"      # the contact sheet's image datablock


def variant_inputs(models: Models, field: MeshField, est: ChairEstimate, goal: np.ndarray, contacts: np.ndarray,
                   start: np.ndarray, yaw: float, count: int, seed: int, spread: float, style: str,
                   vary_style: bool) -> tuple[list[Any], np.ndarray, list[str], list[str]]:
    """The variants' scenes, starts, styles and a label each: variant k takes ContactNet sample k of
    `seed` (where the model has a ContactNet; else the markers' contacts), a start `spread` metres
    from the last one across the start's heading, and with `vary_style` the k-th style from `style`."""
    from ..core.rollout import SEATED_STYLES

    if models.contactnet is not None:
        samples = sample_contacts(models, field, est.pose, n=count, seed=seed)
    else:
        samples = np.repeat(contacts[None], count, 0)
    if models.contactnet is None and spread == 0.0 and not vary_style:
        raise UserError("The model file has no ContactNet, so the variants would all be the same: set a Start "
                        "spread or tick Vary style.")
    side = np.array([np.cos(yaw), np.sin(yaw)])             # the start's left (it faces (sin, -cos) yaw)
    starts = start[None] + (np.arange(count) - (count - 1) / 2)[:, None] * spread * side[None]
    styles = list(SEATED_STYLES)
    first = styles.index(style)
    style_l = [styles[(first + k) % len(styles)] if vary_style else style for k in range(count)]
    scenes, labels = [], []
    for k in range(count):
        c = samples[k].copy()
        for h in range(2):   # a sample in the air goes onto the surface (as Sample contacts does)
            off = float(field.distance(est.to_canonical(c[h][None]))[0]) if np.isfinite(c[h]).all() else 0.0
            if off > MAX_CONTACT_DISTANCE:
                c[h] = est.to_world(_snap_canonical(field, est.to_canonical(c[h][None])[0]))
        scenes.append(make_scene(field, est.pose, goal, c))
        hands = "+".join(n for n, on in zip(("L", "R"), np.isfinite(c[:, 0]), strict=True) if on) or "no hands"
        labels.append(f"sample {k} ({hands})" if models.contactnet is not None else f"variant {k}")
    return scenes, starts, style_l, labels


def _snap_canonical(field: MeshField, p: np.ndarray, steps: int = 30) -> np.ndarray:
    """A chair-frame point moved onto the field's surface along the distance gradient (no bpy)."""
    q = np.asarray(p, float).copy()
    for _ in range(steps):
        d = float(field.signed_distance(q[None])[0])
        if abs(d) < 0.005:
            break
        e = 1e-3
        grad = np.array([(field.signed_distance((q + e * np.eye(3)[a])[None])[0] - d) / e for a in range(3)])
        q -= d * grad / max(float(np.linalg.norm(grad)), 1e-9)
    return q


def sheet_path(path: str) -> str:
    """The contact sheet's file: // next to a saved .blend, else the temp folder."""
    import os
    import tempfile

    if path.startswith("//") and not bpy.data.filepath:
        return os.path.join(tempfile.gettempdir(), os.path.basename(path[2:]) or "couch_variants.png")
    return bpy.path.abspath(path)


class _VariantInputs:
    """Everything Bake variants needs, read and checked (the variants' contacts, starts and styles
    drawn) before anything in the scene changes."""

    def __init__(self, context: bpy.types.Context, count: int) -> None:
        s = settings(context)
        self.count = int(count) or int(s.variant_count)
        self.chair, self.est = read_chair(context)
        self.field = chair_field(self.est)
        start, self.yaw = read_start(s, self.est, self.field)
        contacts = read_contacts(s, self.est, self.field)
        self.arm, self.info = read_armature(s)
        self.body = self.info.body if self.info is not None else make_body(float(s.body_height))
        self.models = load_models(context)
        goal = sit_target(self.est, self.field, self.body)
        self.tasks, self.starts, self.styles, self.labels = variant_inputs(
            self.models, self.field, self.est, goal, contacts, start, self.yaw, self.count, int(s.seed),
            float(s.variant_spread), str(s.style), bool(s.variant_styles))
        self.seconds, self.stand_up, self.contact_lock = float(s.seconds), bool(s.stand_up), bool(s.contact_lock)

    def synthesise(self, progress: Callable[[float], None]) -> list[Any]:
        """The variants' motions, one batched rollout (pure numpy: safe on a worker thread); `progress`
        may raise `Cancelled`."""
        from ..core.batched_rollout import synthesize_variants

        try:
            motions = synthesize_variants(self.models, self.body, self.tasks, self.starts, self.yaw,
                                          seconds=self.seconds, stand_up=self.stand_up,
                                          contact_lock=self.contact_lock, styles=self.styles, progress=progress)
        except ValueError as e:
            raise UserError(f"Synthesis failed: {e}") from e
        for k, m in enumerate(motions):
            if not np.isfinite(m.local_rot).all() or not np.isfinite(m.pelvis).all():
                raise UserError(f"Variant {k} has non-finite poses: try another seed or start.")
        return motions


class COUCH_OT_bake_variants(_ModalSynthesis):
    """Synthesise several takes at once (different ContactNet samples, optionally starts and styles), key each as
    a take and draw a contact sheet of their seated poses to choose from (Esc cancels)"""

    bl_idname = "couch.bake_variants"
    bl_label = "Bake variants"

    count: bpy.props.IntProperty(name="Variants", default=0, min=0, max=16,
                                 description="How many takes (0: the panel's Variants)")

    def read(self, context: bpy.types.Context) -> _VariantInputs:
        return _VariantInputs(context, int(self.count))

    def progress_text(self, inputs: _VariantInputs) -> str:
        return rpt_("COUCH: synthesising {} variants").format(inputs.count)

    def apply(self, context: bpy.types.Context, inputs: _VariantInputs, motions: list[Any], t0: float) -> set[str]:
        """Key each variant as a take and draw the contact sheet (the only step that changes the scene)."""
        from ..core.contact_sheet import contact_sheet
        from ..core.resample import resample_motion
        from .bake import bake_action, save_image, use_take

        s = settings(context)
        scene = context.scene
        chair, arm, info, count = inputs.chair, inputs.arm, inputs.info, inputs.count
        fps = scene_fps(scene)
        names, rest_fix = (None, None) if arm is None else (list(info.bone_names), info.rest_fix)
        controls = {} if arm is None else info.control_options()
        if arm is None:
            arm = _create_body(inputs.body.height, couch_collection(context))
        actions = []
        for k, (m, st, label) in enumerate(zip(motions, inputs.styles, inputs.labels, strict=True)):
            local_rot, pelvis = resample_motion(m.local_rot, m.pelvis, m.fps, fps)
            actions.append(bake_action(arm, local_rot, pelvis, frame_start=int(s.frame_start),
                                       name=f"COUCH_{chair.name}_{s.seed}_v{k}", bone_names=names, rest_fix=rest_fix,
                                       **controls,
                                       info=f"{chair.name}, seed {s.seed}, variant {k}: {label}, {st}, "
                                            f"{float(s.seconds):g} s at {fps:g} fps"
                                            f"{', stand up' if s.stand_up else ''}", **curve_options(s)))
        use_take(arm, actions[0])
        last = int(s.frame_start) + len(pelvis) - 1
        scene.frame_start = min(scene.frame_start, int(s.frame_start))
        scene.frame_end = max(scene.frame_end, last)
        s.armature = arm
        sheet = contact_sheet(motions, inputs.est.pose, inputs.field.vertices, inputs.field.faces)
        path = sheet_path(str(s.variant_sheet_path))
        try:
            image = save_image(sheet, VARIANT_SHEET, path)
        except RuntimeError as e:
            raise UserError(f"Could not write the contact sheet to {path}: {e}") from e
        for a in actions:
            a["couch_sheet"] = image.name
        self.report({"INFO"}, f"Baked {count} takes in {time.perf_counter() - t0:.1f} s onto '{arm.name}' "
                              f"({actions[0].name} .. {actions[-1].name}{_keys_note(actions)}); "
                              f"contact sheet '{image.name}' at {path} "
                              "(cells left to right, top to bottom, in take order)")
        return {"FINISHED"}


def take_range(arm: bpy.types.Object | None) -> tuple[int, int] | None:
    """The frames of the take the armature plays (its action's keyed range), None without one."""
    ad = arm.animation_data if arm is not None else None
    if ad is None or ad.action is None:
        return None
    first, last = ad.action.frame_range
    return int(math.floor(first)), int(math.ceil(last))


def _chair_objects(chair: bpy.types.Object | bpy.types.Collection | None) -> list[bpy.types.Object]:
    """The objects a preview frames for the chair: the object (its children and instances count), or
    a collection's objects that render."""
    if chair is None:
        return []
    if isinstance(chair, bpy.types.Collection):
        return [o for o in chair.all_objects if not o.hide_render]
    return [chair]


def chair_front(context: bpy.types.Context) -> tuple[float, float] | None:
    """The ground direction (x, y) the chair faces, for the preview camera: the front arrow when the
    markers belong to the chair (so a turned or flipped arrow turns the view), else the estimate;
    None when there is no chair or it cannot be estimated."""
    s = settings(context)
    chair = chair_owner(s)
    if chair is None:
        return None
    _, arrow = markers_for(s, chair)
    if arrow is not None:
        yaw = heading_of_object(arrow)
    else:
        try:
            yaw = read_chair(context, use_markers=False)[1].yaw
        except UserError:
            return None
    return (math.sin(yaw), -math.cos(yaw))


class COUCH_OT_render_preview(_Operator):
    """Render a quick Cycles preview of the chair and the body (a still, or the animation with Animation on)"""

    bl_idname = "couch.render_preview"
    bl_label = "Render preview"

    def run(self, context: bpy.types.Context) -> set[str]:
        from .preview import render_preview

        s = settings(context)
        objects = _shown_objects(s)
        if not objects:
            raise UserError("Nothing to render: pick a chair (COUCH > Chair) and bake or pick an armature.")
        if not s.preview_path.strip():
            raise UserError("No preview file: set COUCH > Bake & Preview > Preview file (e.g. //couch_preview.png).")
        t0 = time.perf_counter()
        try:
            files = render_preview(context.scene, s.preview_path, objects=objects,
                                   resolution=tuple(s.preview_resolution), samples=int(s.preview_samples),
                                   animation=bool(s.preview_animation), front=chair_front(context))
        except (ValueError, OSError) as e:
            raise UserError(f"Preview failed: {e}") from e
        where = files[0] if len(files) == 1 else f"{len(files)} files from {files[0]}" if files else "nothing"
        self.report({"INFO"}, f"Rendered {where} in {time.perf_counter() - t0:.1f} s")
        return {"FINISHED"}


class COUCH_OT_playblast(_Operator):
    """Render the take the armature plays (else the scene's frame range) fast with Workbench (solid shading) to an
    MP4 or a PNG sequence, from the preview camera, to check its motion (Render preview's Cycles is for stills)"""

    bl_idname = "couch.playblast"
    bl_label = "Playblast"

    def run(self, context: bpy.types.Context) -> set[str]:
        from .preview import playblast

        s = settings(context)
        scene = context.scene
        objects = _shown_objects(s)
        if not objects:
            raise UserError(rpt_("Nothing to play: pick a chair (COUCH > Chair) and bake or pick an armature."))
        if not s.playblast_path.strip():
            raise UserError(rpt_("No playblast file: set COUCH > Bake & Preview > Playblast file (e.g. "
                                 "//couch_playblast.mp4)."))
        first, last = take_range(_alive(s.armature)) or (scene.frame_start, scene.frame_end)
        frames = len(range(first, last + 1, max(1, int(s.playblast_step))))
        t0 = time.perf_counter()
        try:
            files = playblast(scene, s.playblast_path, objects=objects, resolution=tuple(s.preview_resolution),
                              frame_step=int(s.playblast_step), front=chair_front(context),
                              frame_range=(first, last))
        except (ValueError, OSError, RuntimeError) as e:
            raise UserError(rpt_("Playblast failed: {}").format(e)) from e
        seconds = time.perf_counter() - t0
        where = files[0] if len(files) == 1 else rpt_("{} PNG files from {}").format(len(files), files[0])
        self.report({"INFO"}, rpt_("Playblast of {} frames ({}-{}) in {:.1f} s: {}").format(
            frames, first, last, seconds, where))
        return {"FINISHED"}


class COUCH_OT_auto_map(_Operator):
    """Fill the bone mapping list with the automatic guess for the armature (by names and hierarchy);
    edit a row to fix a guess"""

    bl_idname = "couch.auto_map"
    bl_label = "Auto-map bones"

    def run(self, context: bpy.types.Context) -> set[str]:
        from ..core.retarget_map import JOINT_ROLES, map_bones
        from .rig import bone_mapping

        s = settings(context)
        arm = _picked_armature(s, "No armature to map: pick the armature in COUCH > Body.")
        mapping = bone_mapping(arm)
        _fill_bone_map(s, arm, mapping)
        unmapped = [JOINT_ROLES[j] for j, b in mapping.items() if not b]
        note = f"; not found: {', '.join(unmapped)}" if unmapped else ""
        auto = map_bones([(b.name, b.parent.name if b.parent else None) for b in arm.data.bones])
        if any(auto.controls):
            note += rpt_("; a {} rig: Bake keys its FK controls ({} ...) with IK/FK set to FK").format(
                auto.kind, ", ".join(c for c in auto.controls if c)[:60])
        self.report({"INFO"}, f"Mapped {len(mapping) - len(unmapped)} of {len(mapping)} joints of '{arm.name}'{note}")
        return {"FINISHED"}


def _fill_bone_map(s: Any, arm: bpy.types.Object, mapping: dict[str, str]) -> None:
    s.bone_map.clear()
    for joint, bone in mapping.items():
        item = s.bone_map.add()
        item.joint, item.bone = joint, bone
    s.bone_map_rig = arm.name


class COUCH_OT_save_bone_map_preset(_Operator):
    """Save the armature's bone mapping as a preset (a JSON file in the user presets folder), to load it
    onto other characters built on the same rig"""

    bl_idname = "couch.save_bone_map_preset"
    bl_label = "Save preset"

    name: bpy.props.StringProperty(name="Name", description="The preset's name (default: Preset name in the panel)")

    def run(self, context: bpy.types.Context) -> set[str]:
        from .bone_map_presets import PresetError, save_preset
        from .rig import bone_mapping

        s = settings(context)
        arm = _picked_armature(s, rpt_("No armature: pick the armature whose bone mapping to save in COUCH > Body."))
        mapping = _edited_bone_map(s, arm) or bone_mapping(arm)
        name = self.name or s.bone_map_preset or arm.name
        try:
            path = save_preset(name, mapping)
        except (PresetError, OSError) as e:
            raise UserError(str(e)) from e
        s.bone_map_preset = path.stem
        self.report({"INFO"}, rpt_("Saved the bone mapping of '{}' as preset '{}' ({})").format(arm.name, path.stem,
                                                                                               path))
        return {"FINISHED"}


class COUCH_OT_load_bone_map_preset(_Operator):
    """Fill the bone mapping list from a saved preset (joints whose preset bone this armature lacks get
    the automatic guess)"""

    bl_idname = "couch.load_bone_map_preset"
    bl_label = "Load preset"

    name: bpy.props.StringProperty(name="Name", description="The preset to load")

    def run(self, context: bpy.types.Context) -> set[str]:
        from .bone_map_presets import PresetError, apply_preset, load_preset
        from .rig import bone_mapping

        s = settings(context)
        arm = _picked_armature(s, rpt_("No armature: pick the armature to map in COUCH > Body."))
        try:
            preset = load_preset(self.name or s.bone_map_preset)
        except PresetError as e:
            raise UserError(str(e)) from e
        mapping, absent = apply_preset(preset, set(arm.data.bones.keys()), bone_mapping(arm))
        _fill_bone_map(s, arm, mapping)
        s.bone_map_preset = self.name or s.bone_map_preset
        if absent:
            self.report({"WARNING"}, rpt_("Preset '{}' loaded onto '{}'; its bones for {} are not in this armature: "
                                          "the automatic guess is used there").format(
                s.bone_map_preset, arm.name, ", ".join(absent)))
        else:
            self.report({"INFO"}, rpt_("Preset '{}' loaded onto '{}'").format(s.bone_map_preset, arm.name))
        return {"FINISHED"}


class COUCH_OT_delete_bone_map_preset(_Operator):
    """Delete a saved bone mapping preset (its JSON file in the user presets folder); this cannot be undone"""

    bl_idname = "couch.delete_bone_map_preset"
    bl_label = "Delete preset"
    bl_options = {"REGISTER"}     # a file on disk: Blender's undo would not bring it back

    name: bpy.props.StringProperty(name="Name", description="The preset to delete (default: Preset name in the panel)")

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        """From the panel: ask first, the file is gone for good."""
        if getattr(context, "window", None) is None:
            return self.execute(context)
        return context.window_manager.invoke_confirm(self, event)

    def run(self, context: bpy.types.Context) -> set[str]:
        from .bone_map_presets import PresetError, clean_name, delete_preset, preset_names

        s = settings(context)
        name = self.name or s.bone_map_preset
        if not name.strip():
            raise UserError(rpt_("Which preset? Type its name next to Save preset (presets: {}).").format(
                ", ".join(preset_names()) or rpt_("none saved yet")))
        try:
            path = delete_preset(name)
        except PresetError as e:
            raise UserError(str(e)) from e
        if s.bone_map_preset and clean_name(s.bone_map_preset) == path.stem:
            s.bone_map_preset = ""
        self.report({"INFO"}, rpt_("Deleted bone mapping preset '{}' ({})").format(path.stem, path))
        return {"FINISHED"}


class COUCH_OT_use_take(_Operator):
    """Play this take (a baked action kept in the file) on the armature"""

    bl_idname = "couch.use_take"
    bl_label = "Use take"

    action: bpy.props.StringProperty(name="Action", description="Name of the take (action) to play")

    def run(self, context: bpy.types.Context) -> set[str]:
        from .bake import takes_for, use_take

        s = settings(context)
        arm = _picked_armature(s, "No armature: pick the armature whose takes to switch in COUCH > Body.")
        takes = takes_for(arm)
        action = bpy.data.actions.get(self.action)
        if action is None or action not in takes:
            names = ", ".join(a.name for a in takes) or "none yet: press Bake"
            raise UserError(f"'{self.action}' is not a take of '{arm.name}' (its takes: {names}).")
        use_take(arm, action)
        self.report({"INFO"}, f"'{arm.name}' plays take '{action.name}'")
        return {"FINISHED"}


classes = (
    COUCH_OT_estimate_chair, COUCH_OT_flip_front, COUCH_OT_add_start, COUCH_OT_add_contacts,
    COUCH_OT_snap_contacts, COUCH_OT_sample_contacts, COUCH_OT_heatmap, COUCH_OT_create_body,
    COUCH_OT_bake, COUCH_OT_bake_variants, COUCH_OT_render_preview, COUCH_OT_playblast, COUCH_OT_use_take,
    COUCH_OT_auto_map, COUCH_OT_save_bone_map_preset, COUCH_OT_load_bone_map_preset,
    COUCH_OT_delete_bone_map_preset,
)


def register() -> None:
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(classes):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
