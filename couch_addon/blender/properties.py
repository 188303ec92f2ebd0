"""The add-on's settings: `Scene.couch` (one `CouchSettings` per scene) and the add-on preferences.

Objects the settings point at:
- `chair`: the chair: a mesh, or an empty with the chair's parts as children or a collection
  instanced (any transform; the evaluated meshes joined in world space are what count,
  `chair_source.py`); `chair_collection`, when set, is the chair instead: all its meshes;
- `seat_marker` / `front_marker`: the estimate made by Estimate chair, shown as two empties the
  user can move and turn: the seat marker (a circle on the seat top, its location = the seat
  centre) and the front arrow (a child of the seat marker, a single arrow lying flat that points
  where the sitter faces). Bake uses them instead of a fresh estimate while they belong to the
  chosen chair (their `couch_chair` property names it);
- `start`: where the person starts, on the floor; the heading is the object's Z rotation (the
  character faces -Y at yaw 0): precisely, the object's local +Z axis when it lies flat (the add-on's
  own start arrow), else its local -Y axis, projected onto the floor;
- `left_contact` / `right_contact`: the palm targets (only when `use_left` / `use_right`);
- `armature`: the SMPL / SMPL-X armature to key (Create body makes the add-on's own).
"""

from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    IntVectorProperty,
    PointerProperty,
    StringProperty,
)

from ..core.rollout import SEATED_STYLES
from .models_cache import ADDON_PACKAGE, DEFAULT_WEIGHTS

_STYLE_TEXT = {
    "network": ("As learned", "The seated pose as PoseNet makes it (the capture's average sit)"),
    "idle": ("Idle", "Sit still, hands resting"),
    "lean_back": ("Lean back", "Lean back against the backrest"),
    "lean_forward": ("Lean forward", "Lean forward, elbows towards the knees"),
    "cross_legs": ("Cross legs", "Cross the left leg over the right"),
    "chin_on_hand": ("Chin on hand", "Rest the chin on the left hand"),
}


def _style_items() -> list[tuple[str, str, str]]:
    return [(s, *_STYLE_TEXT.get(s, (s.replace("_", " ").capitalize(), f"Seated style '{s}'")))
            for s in SEATED_STYLES]


def _take_chosen(self: bpy.types.PropertyGroup, context: bpy.types.Context) -> None:
    """Clicking a take in the list plays it on the armature (through the operator's own checks)."""
    if 0 <= self.take_index < len(bpy.data.actions):
        name = bpy.data.actions[self.take_index].name
        arm = self.armature
        if arm is not None and (arm.animation_data is None or arm.animation_data.action is None
                                or arm.animation_data.action.name != name):
            bpy.ops.couch.use_take(action=name)


def _is_mesh(_self: bpy.types.PropertyGroup, obj: bpy.types.Object) -> bool:
    return obj.type == "MESH"


def _is_chair(_self: bpy.types.PropertyGroup, obj: bpy.types.Object) -> bool:
    """A mesh, or an empty with meshes under it (children, or an instanced collection)."""
    if obj.type == "MESH":
        return True
    from .chair_source import mesh_parts

    return obj.type == "EMPTY" and bool(mesh_parts(obj))


def _is_armature(_self: bpy.types.PropertyGroup, obj: bpy.types.Object) -> bool:
    return obj.type == "ARMATURE"


def _is_empty(_self: bpy.types.PropertyGroup, obj: bpy.types.Object) -> bool:
    return obj.type == "EMPTY"


class CouchBoneMapItem(bpy.types.PropertyGroup):
    """One row of the bone mapping: which bone of the user's rig plays an SMPL joint."""

    joint: StringProperty(name="Joint", description="The SMPL joint (L_Hand / R_Hand: the palm bone, never keyed)")
    bone: StringProperty(name="Bone", description="The rig's bone that plays this joint (empty: none)")


class CouchSettings(bpy.types.PropertyGroup):
    chair: PointerProperty(
        name="Chair", type=bpy.types.Object, poll=_is_chair,
        description="The chair to sit on: a mesh (with its child meshes), an empty with the chair's parts as "
                    "children, or a collection instance (any rotation, scale and origin; modifiers count)")
    chair_collection: PointerProperty(
        name="Chair collection", type=bpy.types.Collection,
        description="A collection whose meshes together are the chair (used instead of Chair when set)")
    seat_marker: PointerProperty(
        name="Seat marker", type=bpy.types.Object, poll=_is_empty,
        description="Empty on the seat top at the seat centre (made by Estimate chair); move it to change "
                    "where the person sits")
    front_marker: PointerProperty(
        name="Front arrow", type=bpy.types.Object, poll=_is_empty,
        description="Arrow pointing where the sitter faces (made by Estimate chair); turn it about Z or press "
                    "Flip front to change the chair's front")
    armature: PointerProperty(
        name="Armature", type=bpy.types.Object, poll=_is_armature,
        description="The SMPL / SMPL-X armature to animate; empty: Bake creates the add-on's own body")
    start: PointerProperty(
        name="Start", type=bpy.types.Object,
        description="Where the person starts walking, on the floor; heading = the object's Z rotation "
                    "(its arrow for the add-on's start marker)")
    left_contact: PointerProperty(
        name="Left hand", type=bpy.types.Object,
        description="Object whose location the left palm should touch (e.g. an armrest)")
    right_contact: PointerProperty(
        name="Right hand", type=bpy.types.Object,
        description="Object whose location the right palm should touch (e.g. an armrest)")
    use_left: BoolProperty(
        name="Use left hand", default=False,
        description="Reach for the left contact with the left palm (off: the left hand does not touch the chair)")
    use_right: BoolProperty(
        name="Use right hand", default=False,
        description="Reach for the right contact with the right palm (off: the right hand does not touch the "
                    "chair)")
    seed: IntProperty(
        name="Seed", default=0, min=0,
        description="Random seed of ContactNet's contact samples and the heatmap")
    contact_sample: IntProperty(
        name="Sample", default=0, min=0,
        description="Which ContactNet sample Sample contacts draws next for this seed (each press draws "
                    "this one and counts up)")
    stand_up: BoolProperty(
        name="Stand up", default=False,
        description="After sitting, stand up again and walk away")
    contact_lock: BoolProperty(
        name="Contact lock", default=True,
        description="Pin the palms onto their contacts by IK while they touch (off: the networks' hands only)")
    style: EnumProperty(
        name="Seated style", items=_style_items(), default=SEATED_STYLES[0],
        description="What the person does once seated")
    frame_start: IntProperty(
        name="Start frame", default=1,
        description="Frame of the first key of the bake")
    seconds: FloatProperty(
        name="Duration", default=16.0, min=1.0, max=120.0, unit="TIME_ABSOLUTE", subtype="TIME_ABSOLUTE",
        description="Length of the synthesised motion in seconds (synthesised at 30 fps, keyed at the scene's "
                    "frame rate)")
    body_height: FloatProperty(
        name="Body height", default=1.70, min=1.2, max=2.2, unit="LENGTH", subtype="DISTANCE",
        description="Height of the body Create body makes (a chosen armature uses its own height)")
    preview_path: StringProperty(
        name="Preview file", default="//couch_preview.png", subtype="FILE_PATH",
        description="Where Render preview writes: a .png still, a .mp4 movie or a PNG sequence prefix "
                    "(// = next to the .blend file)")
    preview_resolution: IntVectorProperty(
        name="Resolution", size=2, default=(480, 360), min=16, max=4096,
        description="Preview image size in pixels (width, height)")
    preview_samples: IntProperty(
        name="Samples", default=16, min=1, max=4096,
        description="Cycles samples per pixel of the preview (few: it is denoised)")
    preview_animation: BoolProperty(
        name="Animation", default=False,
        description="Render the whole frame range (an .mp4 path makes a movie) instead of the current frame")
    playblast_path: StringProperty(
        name="Playblast file", default="//couch_playblast.mp4", subtype="FILE_PATH",
        description="Where Playblast writes: an .mp4 movie, or a PNG sequence prefix for any other name "
                    "(// = next to the .blend file)")
    playblast_step: IntProperty(
        name="Step", default=1, min=1, max=100,
        description="Playblast every this many frames (1: every frame)")
    bone_map: CollectionProperty(
        type=CouchBoneMapItem, name="Bone mapping",
        description="Which bone of the armature plays each SMPL joint (Auto-map fills it; used for this armature)")
    bone_map_rig: StringProperty(
        name="Mapped armature", description="The armature the bone mapping was made for")
    bone_map_preset: StringProperty(
        name="Preset name", default="",
        description="The name Save preset stores the bone mapping under (a JSON file in the user presets folder, "
                    "presets/couch/bone_maps)")
    take_index: IntProperty(
        name="Take", default=-1, min=-1, update=_take_chosen,
        description="The take in the list (an index into the file's actions); choosing one plays it")
    variant_count: IntProperty(
        name="Variants", default=4, min=2, max=16,
        description="How many takes Bake variants makes in one press (one batched synthesis)")
    variant_spread: FloatProperty(
        name="Start spread", default=0.0, min=0.0, max=2.0, unit="LENGTH", subtype="DISTANCE",
        description="Variants start this far apart, side by side across the start's heading (0: all at the start)")
    variant_styles: BoolProperty(
        name="Vary style", default=False,
        description="Give each variant the next seated style (from the chosen one on); off: all use the chosen one")
    variant_sheet_path: StringProperty(
        name="Contact sheet", default="//couch_variants.png", subtype="FILE_PATH",
        description="Where Bake variants writes the contact sheet PNG (// = next to the .blend file; an unsaved "
                    "file uses the temp folder)")
    key_interpolation: EnumProperty(
        name="Interpolation", default="LINEAR",
        items=[("LINEAR", "Linear", "Straight lines between keys (a key on every frame reproduces the synthesis)"),
               ("BEZIER", "Bezier", "Smooth curves with auto-clamped handles, easiest to edit by hand"),
               ("CONSTANT", "Constant", "Stepped keys (blocking): each key holds until the next")],
        description="Interpolation of the baked keys")
    key_reduce: BoolProperty(
        name="Reduce keys", default=False,
        description="Keep only the keys needed to stay within the tolerances below of the full bake (easier to "
                    "edit); off: a key on every frame")
    key_angle_tolerance: FloatProperty(
        name="Rotation tolerance", default=0.0017453292519943296, min=0.0, max=0.17453292519943295,
        subtype="ANGLE", precision=2, step=1,
        description="With Reduce keys: how far any bone's rotation may move from the full bake, at any frame")
    key_distance_tolerance: FloatProperty(
        name="Distance tolerance", default=0.001, min=0.0, max=0.1, unit="LENGTH", subtype="DISTANCE",
        precision=4, description="With Reduce keys: how far the pelvis may move from the full bake, at any frame")
    key_effector_tolerance: FloatProperty(
        name="Palms & feet tolerance", default=0.005, min=0.0, max=0.1, unit="LENGTH", subtype="DISTANCE",
        precision=4,
        description="With Reduce keys: also keep the palms and feet this close to the full bake in the world at "
                    "every frame (bone errors add up along a limb), and planted feet from sliding; 0: off")
    heatmap_samples: IntProperty(
        name="Heatmap samples", default=256, min=1, max=4096,
        description="ContactNet samples the contact heatmap is made of")


class CouchPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    weights_path: StringProperty(
        name="Weights file", default="", subtype="FILE_PATH",
        description="A COUCH model file (.npz) to use instead of the shipped one (empty: the shipped file)")

    def draw(self, context: bpy.types.Context) -> None:
        col = self.layout.column()
        col.prop(self, "weights_path")
        if not self.weights_path:
            col.label(text=f"Using the shipped model file: {DEFAULT_WEIGHTS.name}", icon="INFO")


classes = (CouchBoneMapItem, CouchSettings, CouchPreferences)


def register() -> None:
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.couch = PointerProperty(type=CouchSettings, name="COUCH",
                                            description="COUCH chair interaction settings")


def unregister() -> None:
    if hasattr(bpy.types.Scene, "couch"):
        del bpy.types.Scene.couch
    for cls in reversed(classes):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
