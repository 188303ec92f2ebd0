"""The COUCH tab in the 3D View's sidebar (N panel): Chair, Start, Contacts, Body, Options and Bake &
Preview sub-panels, each with its settings, its buttons and a hint line while something is missing."""

from __future__ import annotations

from typing import Any

import bpy

from .models_cache import DEFAULT_WEIGHTS, weights_path
from .operators import _alive, chair_owner, markers_for

CATEGORY = "COUCH"


def _hint(layout: Any, text: str, icon: str = "INFO") -> None:
    layout.label(text=text, icon=icon)


class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = CATEGORY

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return getattr(context, "scene", None) is not None and hasattr(context.scene, "couch")


class VIEW3D_PT_couch(_Panel, bpy.types.Panel):
    bl_label = "COUCH Chair Interactions"
    bl_idname = "VIEW3D_PT_couch"

    def draw(self, context: bpy.types.Context) -> None:
        s = context.scene.couch
        col = self.layout.column(align=True)
        steps = [(chair_owner(s) is not None, "Pick a chair mesh"), (s.start is not None, "Add a start point"),
                 (s.armature is not None, "Bake creates a body (or pick an armature)")]
        todo = [text for done, text in steps if not done]
        if todo:
            _hint(col, f"Next: {todo[0]}")
        else:
            _hint(col, "Ready to bake", icon="CHECKMARK")


class _SubPanel(_Panel):
    bl_parent_id = "VIEW3D_PT_couch"


class VIEW3D_PT_couch_chair(_SubPanel, bpy.types.Panel):
    bl_label = "Chair"
    bl_idname = "VIEW3D_PT_couch_chair"

    def draw(self, context: bpy.types.Context) -> None:
        s = context.scene.couch
        layout = self.layout
        layout.prop(s, "chair")
        layout.prop(s, "chair_collection", text="Or collection")
        chair = chair_owner(s)
        if chair is None:
            _hint(layout, "Pick a chair mesh")
            return
        if chair == _alive(s.chair_collection) and _alive(s.chair) is not None:
            _hint(layout, "The collection is the chair (clear it to use the object)")
        row = layout.row(align=True)
        row.operator("couch.estimate_chair", icon="ORIENTATION_GIMBAL")
        row.operator("couch.flip_front", icon="LOOP_BACK")
        seat, front = markers_for(s, chair)
        if seat is None:
            if _alive(s.seat_marker) is not None:
                _hint(layout, "The markers belong to another chair: press Estimate chair", icon="ERROR")
            else:
                _hint(layout, "Press Estimate chair to see (and correct) the seat and front")
        else:
            layout.prop(s, "seat_marker")
            layout.prop(s, "front_marker")
        row = layout.row(align=True)
        row.prop(s, "heatmap_samples")
        row.operator("couch.heatmap", text="Heatmap", icon="BRUSH_DATA").remove = False
        row.operator("couch.heatmap", text="", icon="X").remove = True


class VIEW3D_PT_couch_start(_SubPanel, bpy.types.Panel):
    bl_label = "Start"
    bl_idname = "VIEW3D_PT_couch_start"

    def draw(self, context: bpy.types.Context) -> None:
        s = context.scene.couch
        layout = self.layout
        layout.prop(s, "start")
        layout.operator("couch.add_start", icon="EMPTY_SINGLE_ARROW")
        if s.start is None:
            _hint(layout, "Add a start point (the arrow is the heading)")


class VIEW3D_PT_couch_contacts(_SubPanel, bpy.types.Panel):
    bl_label = "Contacts"
    bl_idname = "VIEW3D_PT_couch_contacts"

    def draw(self, context: bpy.types.Context) -> None:
        s = context.scene.couch
        layout = self.layout
        for use, obj in (("use_left", "left_contact"), ("use_right", "right_contact")):
            row = layout.row(align=True)
            row.prop(s, use, text="")
            sub = row.row(align=True)
            sub.active = getattr(s, use)
            sub.prop(s, obj)
        row = layout.row(align=True)
        row.operator("couch.add_contacts", icon="ADD")
        row.operator("couch.snap_contacts", icon="SNAP_ON")
        row = layout.row(align=True)
        row.prop(s, "seed")
        row.prop(s, "contact_sample")
        layout.operator("couch.sample_contacts", icon="SHADERFX")
        if (s.use_left and s.left_contact is None) or (s.use_right and s.right_contact is None):
            _hint(layout, "A hand is on without a marker: Add contacts", icon="ERROR")
        elif not (s.use_left or s.use_right):
            _hint(layout, "No hand contacts: tick a hand or Sample contacts")


class VIEW3D_PT_couch_body(_SubPanel, bpy.types.Panel):
    bl_label = "Body"
    bl_idname = "VIEW3D_PT_couch_body"

    def draw(self, context: bpy.types.Context) -> None:
        s = context.scene.couch
        layout = self.layout
        layout.prop(s, "armature")
        row = layout.row(align=True)
        row.prop(s, "body_height")
        row.operator("couch.create_body", icon="ARMATURE_DATA")
        if s.armature is None:
            _hint(layout, "No armature: Bake creates a body of this height")


class COUCH_MT_bone_map_presets(bpy.types.Menu):
    """The saved bone mapping presets; choosing one fills the mapping list."""

    bl_label = "Bone mapping presets"
    bl_idname = "COUCH_MT_bone_map_presets"

    def draw(self, context: bpy.types.Context) -> None:
        from .bone_map_presets import preset_names

        names = preset_names()
        if not names:
            self.layout.label(text="No presets yet: type a name and press +", icon="INFO")
        for name in names:
            self.layout.operator("couch.load_bone_map_preset", text=name).name = name


class VIEW3D_PT_couch_bone_map(_SubPanel, bpy.types.Panel):
    bl_label = "Bone mapping"
    bl_idname = "VIEW3D_PT_couch_bone_map"
    bl_parent_id = "VIEW3D_PT_couch_body"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context: bpy.types.Context) -> None:
        from ..core.retarget_map import JOINT_ROLES

        s = context.scene.couch
        layout = self.layout
        arm = _alive(s.armature)
        if arm is None:
            _hint(layout, "Pick an armature to map its bones")
            return
        layout.operator("couch.auto_map", icon="BONE_DATA")
        row = layout.row(align=True)
        row.menu(COUCH_MT_bone_map_presets.bl_idname, text="Load preset", icon="PRESET")
        row.prop(s, "bone_map_preset", text="")
        row.operator("couch.save_bone_map_preset", text="", icon="ADD")
        row.operator("couch.delete_bone_map_preset", text="", icon="REMOVE")
        if s.bone_map_rig != arm.name or not len(s.bone_map):
            _hint(layout, "Automatic mapping by names; press Auto-map to see and edit it")
            return
        col = layout.column(align=True)
        for item in s.bone_map:
            row = col.row(align=True)
            row.label(text=JOINT_ROLES.get(item.joint, item.joint))
            row.prop_search(item, "bone", arm.data, "bones", text="")


class VIEW3D_PT_couch_options(_SubPanel, bpy.types.Panel):
    bl_label = "Options"
    bl_idname = "VIEW3D_PT_couch_options"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context: bpy.types.Context) -> None:
        s = context.scene.couch
        layout = self.layout
        layout.prop(s, "style")
        layout.prop(s, "seconds")
        layout.prop(s, "frame_start")
        row = layout.row()
        row.prop(s, "stand_up")
        row.prop(s, "contact_lock")
        col = layout.column(heading="Keys")
        col.prop(s, "key_interpolation")
        col.prop(s, "key_reduce")
        sub = col.column(align=True)
        sub.active = s.key_reduce
        sub.prop(s, "key_angle_tolerance")
        sub.prop(s, "key_distance_tolerance")
        sub.prop(s, "key_effector_tolerance")
        path = weights_path(context)
        if path != DEFAULT_WEIGHTS:
            _hint(layout, f"Weights: {path.name} (from the preferences)")


class COUCH_UL_takes(bpy.types.UIList):
    """The takes of the chosen armature (baked actions kept in the file) in Bake & Preview."""

    bl_idname = "COUCH_UL_takes"

    def filter_items(self, context: bpy.types.Context, data: Any, propname: str) -> tuple[list[int], list[int]]:
        from .bake import takes_for

        arm = _alive(context.scene.couch.armature)
        keep = {a.name for a in takes_for(arm)} if arm is not None else set()
        items = getattr(data, propname)
        return [self.bitflag_filter_item if a.name in keep else 0 for a in items], []

    def draw_item(self, context: bpy.types.Context, layout: Any, data: Any, item: Any, icon: int,
                  active_data: Any, active_propname: str, index: int = 0, flt_flag: int = 0) -> None:
        arm = _alive(context.scene.couch.armature)
        playing = arm is not None and arm.animation_data is not None and arm.animation_data.action == item
        row = layout.row(align=True)
        row.label(text=item.name, icon="PLAY" if playing else "ACTION")
        row.label(text=str(item.get("couch_take_info", "")))


class VIEW3D_PT_couch_bake(_SubPanel, bpy.types.Panel):
    bl_label = "Bake & Preview"
    bl_idname = "VIEW3D_PT_couch_bake"

    def draw(self, context: bpy.types.Context) -> None:
        s = context.scene.couch
        layout = self.layout
        col = layout.column()
        col.scale_y = 1.4
        col.enabled = chair_owner(s) is not None
        col.operator("couch.bake", icon="ANIM")
        box = layout.column(align=True)
        box.enabled = chair_owner(s) is not None
        row = box.row(align=True)
        row.operator("couch.bake_variants", icon="RENDERLAYERS")
        row.prop(s, "variant_count", text="")
        row = box.row(align=True)
        row.prop(s, "variant_spread")
        row.prop(s, "variant_styles")
        box.prop(s, "variant_sheet_path")
        sheet = bpy.data.images.get("COUCH_variants")
        if sheet is not None:
            _hint(layout, f"Contact sheet: image '{sheet.name}' (Image Editor)")
        if chair_owner(s) is None:
            _hint(layout, "Pick a chair mesh")
        elif s.start is None:
            _hint(layout, "Add a start point")
        arm = _alive(s.armature)
        if arm is not None:
            layout.label(text="Takes (click one to play it)")
            layout.template_list("COUCH_UL_takes", "", bpy.data, "actions", s, "take_index", rows=3)
        layout.separator()
        layout.prop(s, "preview_path")
        row = layout.row(align=True)
        row.prop(s, "preview_resolution")
        layout.prop(s, "preview_samples")
        layout.prop(s, "preview_animation")
        layout.operator("couch.render_preview", icon="RENDER_STILL")
        layout.separator()
        row = layout.row(align=True)
        row.prop(s, "playblast_path")
        row.prop(s, "playblast_step")
        layout.operator("couch.playblast", icon="RENDER_ANIMATION")


lists = (COUCH_UL_takes, COUCH_MT_bone_map_presets)
classes = (VIEW3D_PT_couch, VIEW3D_PT_couch_chair, VIEW3D_PT_couch_start, VIEW3D_PT_couch_contacts,
           VIEW3D_PT_couch_body, VIEW3D_PT_couch_bone_map, VIEW3D_PT_couch_options, VIEW3D_PT_couch_bake)


def register() -> None:
    for cls in lists + classes:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(lists + classes):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
