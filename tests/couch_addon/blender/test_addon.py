"""The add-on in the real bpy module with the shipped weights: registration, the panel, the settings,
every operator, and the end-to-end bake (procedural held-out chair with an unapplied transform,
start 3 m away, ContactNet contacts) checked on Blender's evaluated bones."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="couch_blender_user_"))
bpy = pytest.importorskip("bpy")

import couch_addon  # noqa: E402
from couch_addon.blender import operators as ops  # noqa: E402
from couch_addon.blender import panels, properties  # noqa: E402
from couch_addon.core.chair import estimate_chair, sit_target  # noqa: E402
from couch_addon.core.procedural_chairs import catalogue, chair_to_world  # noqa: E402
from couch_addon.core.rollout import SEATED_STYLES  # noqa: E402

CHAIR_ROTATION = (0.0, 0.0, math.radians(70.0))
CHAIR_LOCATION = (1.0, 2.0, 0.0)


pytestmark = pytest.mark.usefixtures("addon")     # every test runs on the registered add-on (conftest.py)


def chair_object(index: int = 4, split: str = "heldout", name: str = "Chair") -> bpy.types.Object:
    """A catalogue chair modelled in centimetres with object scale 0.01, turned and moved: nothing applied."""
    v, f, _ = catalogue(split)[index].mesh()
    me = bpy.data.meshes.new(name)
    me.from_pydata((v * 100.0).tolist(), [], f.tolist())
    me.update()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    obj.scale = (0.01, 0.01, 0.01)
    obj.rotation_euler = CHAIR_ROTATION
    obj.location = CHAIR_LOCATION
    bpy.context.view_layer.update()
    return obj


def true_pose() -> np.ndarray:
    return np.array([*CHAIR_LOCATION, CHAIR_ROTATION[2]])


def _angle_deg(a: float, b: float) -> float:
    return float(abs(np.degrees(np.angle(np.exp(1j * (a - b))))))


# ---------------------------------------------------------------- registration, settings, panel

def test_register_unregister_removes_everything(addon: Any) -> None:
    names = [c.__name__ for c in panels.classes]
    assert all(hasattr(bpy.types, n) for n in names)
    for cls in panels.classes:
        assert cls.bl_space_type == "VIEW_3D" and cls.bl_region_type == "UI" and cls.bl_category == "COUCH"
        assert cls.poll(bpy.context)
    assert {c.bl_label for c in panels.classes[1:]} == {"Chair", "Start", "Contacts", "Body", "Options",
                                                         "Bake & Preview", "Bone mapping"}
    for op in ("create_body", "snap_contacts", "sample_contacts", "heatmap", "bake", "render_preview",
               "estimate_chair", "add_start", "add_contacts", "flip_front", "use_take", "auto_map"):
        assert hasattr(bpy.types, f"COUCH_OT_{op}"), op
        assert getattr(bpy.types, f"COUCH_OT_{op}").bl_options == {"REGISTER", "UNDO"}
    assert properties.CouchPreferences.is_registered and properties.CouchSettings.is_registered
    couch_addon.unregister()
    assert not hasattr(bpy.types.Scene, "couch")
    assert not any(hasattr(bpy.types, n) for n in names + ["COUCH_OT_bake"])
    assert not any(c.is_registered for c in (*properties.classes, *ops.classes, *panels.classes, *panels.lists))
    with pytest.raises(AttributeError):
        bpy.ops.couch.bake()
    couch_addon.register()  # and back (the fixture unregisters again)
    assert bpy.context.scene.couch.seconds == 16.0


def test_settings_defaults_and_tooltips(addon: Any) -> None:
    s = addon
    assert (s.contact_lock, s.stand_up, s.frame_start, s.seconds) == (True, False, 1, 16.0)
    assert s.preview_path == "//couch_preview.png" and tuple(s.preview_resolution) == (480, 360)
    assert 1 <= s.preview_samples <= 32
    assert [i.identifier for i in s.bl_rna.properties["style"].enum_items] == list(SEATED_STYLES)
    for prop in s.bl_rna.properties:
        if prop.identifier != "rna_type":
            assert len(prop.description) > 10, prop.identifier
    # Pointer polls: the chair must be a mesh, the armature an armature.
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    poll = type(s).bl_rna.properties["chair"]
    assert poll.fixed_type.identifier == "Object"
    from couch_addon.blender.properties import _is_armature, _is_mesh
    assert not _is_mesh(s, cam) and not _is_armature(s, cam)
    for op in ops.classes:
        assert op.__doc__ and len(op.__doc__) > 20, op.bl_idname


class _Layout:
    """A stand-in for UILayout that checks what a panel draws: every property exists on its data and
    every operator is registered; records the hint labels."""

    def __init__(self, log: dict[str, list[str]]) -> None:
        self.log = log
        self.active = self.enabled = True
        self.scale_y = 1.0

    def _child(self, *_: Any, **__: Any) -> _Layout:
        return _Layout(self.log)

    row = column = box = split = _child

    def prop(self, data: Any, name: str, **_: Any) -> None:
        assert name in data.bl_rna.properties, name
        self.log["props"].append(name)

    def operator(self, idname: str, **_: Any) -> Any:
        module, name = idname.split(".")
        assert hasattr(getattr(bpy.ops, module), name) and getattr(getattr(bpy.ops, module), name).poll() in (
            True, False), idname
        self.log["ops"].append(idname)
        return type("OpProps", (), {})()

    def label(self, text: str = "", **_: Any) -> None:
        self.log["labels"].append(text)

    def menu(self, idname: str, **_: Any) -> None:
        assert hasattr(bpy.types, idname), idname      # a registered menu
        self.log.setdefault("menus", []).append(idname)

    def prop_search(self, data: Any, name: str, search_data: Any, search_prop: str, **_: Any) -> None:
        assert name in data.bl_rna.properties and search_prop in search_data.bl_rna.properties, (name, search_prop)
        self.log["props"].append(name)

    def template_list(self, list_type: str, _id: str, data: Any, prop: str, active_data: Any, active_prop: str,
                      **_: Any) -> None:
        assert hasattr(bpy.types, list_type) and prop in data.bl_rna.properties, (list_type, prop)
        assert active_prop in active_data.bl_rna.properties, active_prop
        self.log["lists"].append(list_type)

    def separator(self, **_: Any) -> None:
        pass


def _draw_all() -> dict[str, list[str]]:
    log: dict[str, list[str]] = {"props": [], "ops": [], "labels": [], "lists": []}
    for cls in panels.classes:
        panel = type("P", (), {"layout": _Layout(log)})()
        cls.draw(panel, bpy.context)
    return log


def test_panels_draw_every_setting_and_hint(addon: Any) -> None:
    log = _draw_all()
    assert "Pick a chair mesh" in log["labels"]
    assert "Add a start point (the arrow is the heading)" in log["labels"]
    assert {"couch.bake", "couch.render_preview", "couch.add_start", "couch.add_contacts", "couch.snap_contacts",
            "couch.sample_contacts", "couch.create_body"} <= set(log["ops"])
    addon.chair = chair_object()
    assert bpy.ops.couch.estimate_chair() == {"FINISHED"}
    assert bpy.ops.couch.add_start() == {"FINISHED"}
    log = _draw_all()
    assert "Pick a chair mesh" not in log["labels"]
    assert {"couch.estimate_chair", "couch.flip_front", "couch.heatmap"} <= set(log["ops"])
    shown = set(log["props"])
    wanted = {"chair", "armature", "start", "left_contact", "right_contact", "use_left", "use_right", "seed",
              "stand_up", "contact_lock", "style", "frame_start", "seconds", "body_height", "preview_path",
              "preview_resolution", "preview_samples", "seat_marker", "front_marker"}
    assert wanted <= shown, wanted - shown


# ---------------------------------------------------------------- chair, start, contacts

def test_estimate_shows_the_frame_and_flip_turns_it(addon: Any) -> None:
    s = addon
    s.chair = chair_object()
    assert bpy.ops.couch.estimate_chair() == {"FINISHED"}
    seat, front = s.seat_marker, s.front_marker
    assert seat.name == "COUCH_seat" and front.name == "COUCH_front" and front.parent == seat
    # The unapplied rotation / centimetre scale gives the same frame as the chair's own mesh placed in numpy.
    chair = catalogue("heldout")[4]
    v, f, _ = chair.mesh()
    est = estimate_chair(chair_to_world(v, true_pose()), f)
    np.testing.assert_allclose(np.array(seat.matrix_world.translation), est.seat_centre, atol=1e-4)
    assert _angle_deg(ops.heading_of_object(front), CHAIR_ROTATION[2]) < 0.1
    assert abs(seat.matrix_world.translation.z - chair.seat_top) < 0.02
    _, read = ops.read_chair(bpy.context)
    np.testing.assert_allclose(read.pose, est.pose, atol=1e-4)
    n = len(bpy.data.objects)
    assert bpy.ops.couch.estimate_chair() == {"FINISHED"}  # again: the same markers, moved
    assert len(bpy.data.objects) == n
    assert bpy.ops.couch.flip_front() == {"FINISHED"}
    assert _angle_deg(ops.heading_of_object(front), CHAIR_ROTATION[2] + math.pi) < 0.1
    _, flipped = ops.read_chair(bpy.context)  # Bake now uses the user's front
    assert _angle_deg(flipped.yaw, est.yaw + math.pi) < 0.1
    seat.location.z += 0.05  # and the user's seat height
    bpy.context.view_layer.update()
    assert abs(ops.read_chair(bpy.context)[1].seat_height - est.seat_height - 0.05) < 1e-4
    # Markers made for another chair are ignored.
    s.chair = chair_object(0, name="Other")
    _, other = ops.read_chair(bpy.context)
    assert _angle_deg(other.yaw, est.yaw) < 1.0


def test_add_start_in_front_facing_the_chair(addon: Any) -> None:
    s = addon
    s.chair = chair_object()
    assert bpy.ops.couch.add_start() == {"FINISHED"}
    _, est = ops.read_chair(bpy.context)
    p = np.array(s.start.location)
    assert abs(p[2] - 0.0) < 1e-6
    assert abs(np.linalg.norm(p[:2] - est.seat_centre[:2]) - 3.0) < 1e-6
    yaw = ops.heading_of_object(s.start)
    assert _angle_deg(yaw, est.yaw + math.pi) < 0.1           # facing the chair
    assert _angle_deg(yaw, s.start.rotation_euler.z) < 1e-6    # heading = the empty's Z rotation
    # A plain upright empty's heading is its Z rotation too.
    plain = bpy.data.objects.new("plain", None)
    bpy.context.scene.collection.objects.link(plain)
    plain.rotation_euler = (0.0, 0.0, 0.7)
    bpy.context.view_layer.update()
    assert abs(ops.heading_of_object(plain) - 0.7) < 1e-6


def test_contacts_add_snap_and_sample(addon: Any) -> None:
    s = addon
    s.chair = chair_object()
    assert bpy.ops.couch.add_contacts() == {"FINISHED"}
    left, right = s.left_contact, s.right_contact
    assert (left.name, right.name) == ops.CONTACT_NAMES and s.use_left and s.use_right
    _, est = ops.read_chair(bpy.context)
    assert est.to_canonical(np.array(left.location))[0] > 0 > est.to_canonical(np.array(right.location))[0]
    field = ops.chair_field(est)
    left.location.z += 0.06
    right.location = np.array(right.location) + 0.2 * est.front  # out in front of the seat
    bpy.context.view_layer.update()
    before = [float(field.distance(est.to_canonical(np.array(m.location)[None]))[0]) for m in (left, right)]
    assert min(before) > 0.05
    assert bpy.ops.couch.snap_contacts() == {"FINISHED"}
    after = [float(field.distance(est.to_canonical(np.array(m.location)[None]))[0]) for m in (left, right)]
    assert max(after) < 0.01, after  # on the surface (the field's own grid error is < 1 cm)
    # ContactNet: seeded, and each press draws the next sample.
    assert bpy.ops.couch.sample_contacts() == {"FINISHED"}
    first = np.array([left.location, right.location])
    flags = (s.use_left, s.use_right)
    assert s.contact_sample == 1 and len(bpy.data.objects) == 3
    assert bpy.ops.couch.sample_contacts() == {"FINISHED"}
    second = np.array([left.location, right.location])
    assert s.contact_sample == 2 and np.abs(second - first).max() > 1e-3  # another sample (ContactNet varies by cm)
    s.contact_sample = 0
    assert bpy.ops.couch.sample_contacts() == {"FINISHED"}
    again = np.array([left.location, right.location])
    np.testing.assert_allclose(np.where(np.array(flags)[:, None], again, 0), np.where(
        np.array(flags)[:, None], first, 0), atol=1e-6)
    assert (s.use_left, s.use_right) == flags


def test_create_body_and_heatmap_operators(addon: Any) -> None:
    s = addon
    s.body_height = 1.82
    assert bpy.ops.couch.create_body() == {"FINISHED"}
    assert s.armature is not None and s.armature.type == "ARMATURE"
    from couch_addon.blender.rig import find_rig
    assert abs(find_rig(s.armature).body.height - 1.82) < 1e-3
    s.chair = chair_object()
    s.heatmap_samples = 32
    assert bpy.ops.couch.heatmap() == {"FINISHED"}
    assert "couch_heatmap" in s.chair.keys()
    assert bpy.ops.couch.heatmap(remove=True) == {"FINISHED"}
    assert "couch_heatmap" not in s.chair.keys()


# ---------------------------------------------------------------- the end-to-end bake

def _evaluated(arm: bpy.types.Object, frames: range, bones: tuple[str, ...]) -> np.ndarray:
    out = np.empty((len(frames), len(bones), 3))
    scene = bpy.context.scene
    for i, f in enumerate(frames):
        scene.frame_set(f)
        out[i] = [np.array(arm.matrix_world @ arm.pose.bones[b].head) for b in bones]
    return out


def test_end_to_end_bake_on_a_heldout_chair(addon: Any, tmp_path: Path) -> None:
    s = addon
    chair = chair_object(4)
    s.chair = chair
    assert bpy.ops.couch.add_start() == {"FINISHED"}
    assert bpy.ops.couch.sample_contacts() == {"FINISHED"}
    assert s.use_left or s.use_right
    s.seconds, s.frame_start, s.seed = 9.0, 5, 3
    n_objects = len(bpy.data.objects)
    assert bpy.ops.couch.bake() == {"FINISHED"}
    arm = s.armature
    assert arm is not None and len(bpy.data.objects) == n_objects + 2  # the body: armature + mannequin
    first, last = 5, 5 + 270 - 1
    action = arm.animation_data.action
    assert action.name == "COUCH_Chair_3"
    from bpy_extras.anim_utils import action_get_channelbag_for_slot
    bag = action_get_channelbag_for_slot(action, arm.animation_data.action_slot)
    keyed = [fc for fc in bag.fcurves if fc.data_path.endswith("rotation_quaternion")]
    assert len(keyed) >= 4 * 22
    assert all(tuple(fc.range()) == (first, last) and len(fc.keyframe_points) == 270 for fc in bag.fcurves)
    scene = bpy.context.scene
    assert scene.frame_start <= first and scene.frame_end >= last

    bones = ("Pelvis", "L_Hand", "R_Hand")
    pos = _evaluated(arm, range(first, last + 1), bones)
    _, est = ops.read_chair(bpy.context)
    from couch_addon.blender.rig import find_rig
    goal = sit_target(est, ops.chair_field(est), find_rig(arm).body)
    assert np.linalg.norm(pos[0, 0, :2] - np.array(s.start.location)[:2]) < 0.05  # starts at the start
    end = est.to_canonical(pos[-1, 0])
    (x0, y0), (x1, y1) = est.seat_extent
    assert x0 < end[0] < x1 and y0 < end[1] < y1, end  # ends over the seat...
    assert abs(pos[-1, 0, 2] - goal[2]) < 0.08           # ...sitting at the target height
    for h, use, marker in ((1, s.use_left, s.left_contact), (2, s.use_right, s.right_contact)):
        if use:
            closest = np.linalg.norm(pos[:, h] - np.array(marker.location), axis=1).min()
            assert closest < 0.03, (bones[h], closest)

    # Baking again makes a second action and leaves the first as it was.
    keys = {(fc.data_path, fc.array_index): np.array([k.co[1] for k in fc.keyframe_points]) for fc in bag.fcurves}
    s.seconds = 2.0
    assert bpy.ops.couch.bake() == {"FINISHED"}
    assert len(bpy.data.actions) == 2 and arm.animation_data.action != action
    assert action.name == "COUCH_Chair_3" and arm.animation_data.action.name == "COUCH_Chair_3.001"
    for fc in bag.fcurves:
        np.testing.assert_array_equal([k.co[1] for k in fc.keyframe_points], keys[(fc.data_path, fc.array_index)])

    # A small preview of the seated frame.
    s.preview_path = str(tmp_path / "preview.png")
    s.preview_resolution, s.preview_samples = (160, 120), 4
    arm.animation_data.action = action
    scene.frame_set(last)
    n_objects = len(bpy.data.objects)
    assert bpy.ops.couch.render_preview() == {"FINISHED"}
    assert (tmp_path / "preview.png").stat().st_size > 1000
    assert len(bpy.data.objects) == n_objects


def test_bake_onto_an_smpl_addon_rig_of_another_height(addon: Any) -> None:
    """The SMPL add-on's convention (bones along +Z, roll 0, an m_avg_ prefix, a root bone) at
    1.60 m: the motion is made for the rig's own body and lands on the chair and contacts."""
    from couch_addon.blender.rig import find_rig
    from couch_addon.core.skeleton import make_body
    from tests.couch_addon.blender.test_smpl_rigs import _smpl_rig

    s = addon
    s.chair = chair_object(2)
    rig = _smpl_rig(make_body(1.60))
    s.armature = rig
    assert bpy.ops.couch.add_start() == {"FINISHED"}
    assert bpy.ops.couch.sample_contacts() == {"FINISHED"}
    s.seconds = 9.0
    assert bpy.ops.couch.bake() == {"FINISHED"}
    assert s.armature == rig and rig.animation_data.action is not None
    info = find_rig(rig)
    assert abs(info.body.height - 1.60) < 0.01 and info.convention == "smpl"
    bones = ("m_avg_Pelvis", "m_avg_L_Hand", "m_avg_R_Hand")
    pos = _evaluated(rig, range(1, 271), bones)
    _, est = ops.read_chair(bpy.context)
    goal = sit_target(est, ops.chair_field(est), info.body)
    end = est.to_canonical(pos[-1, 0])
    (x0, y0), (x1, y1) = est.seat_extent
    assert x0 < end[0] < x1 and y0 < end[1] < y1, end
    assert abs(pos[-1, 0, 2] - goal[2]) < 0.08
    used = [(h, m) for h, u, m in ((1, s.use_left, s.left_contact), (2, s.use_right, s.right_contact)) if u]
    assert used
    for h, marker in used:
        assert np.linalg.norm(pos[:, h] - np.array(marker.location), axis=1).min() < 0.03, bones[h]


def test_undo_restores_the_scene_before_the_bake(addon: Any) -> None:
    """Undo in the bpy module: it needs an explicit first push, and operators called with undo=True."""
    s = addon
    s.chair = chair_object()
    bpy.ops.couch.add_start()
    s.seconds = 2.0
    bpy.ops.ed.undo_push(message="before bake")
    names = sorted(o.name for o in bpy.data.objects)
    assert bpy.ops.couch.bake("EXEC_DEFAULT", True) == {"FINISHED"}
    assert len(bpy.data.actions) == 1 and bpy.context.scene.couch.armature is not None
    assert bpy.ops.ed.undo() == {"FINISHED"}
    assert sorted(o.name for o in bpy.data.objects) == names
    assert len(bpy.data.actions) == 0 and bpy.context.scene.couch.armature is None


def test_parent_scale_and_modifiers_count(addon: Any) -> None:
    """A centimetre chair under a parent scaled 0.01, mirrored from half a chair by a Mirror modifier,
    is read as the evaluated world mesh: the same frame as the whole chair placed in numpy."""
    chair = catalogue("heldout")[1]
    v, f, _ = chair.mesh()
    parent = bpy.data.objects.new("Units", None)
    bpy.context.scene.collection.objects.link(parent)
    parent.scale = (0.01, 0.01, 0.01)
    parent.location = (2.0, -1.0, 0.0)
    parent.rotation_euler = (0.0, 0.0, math.radians(-120.0))
    obj = chair_object(1)
    obj.scale, obj.rotation_euler, obj.location = (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    obj.parent = parent
    # The half with x >= 0 (boxes across the middle cut there), mirrored back (the chair is symmetric).
    boxes = v.reshape(-1, 8, 3)
    keep = boxes[:, :, 0].max(1) > 1e-9
    cut = boxes[keep].copy()
    cut[:, :, 0] = np.maximum(cut[:, :, 0], 0.0)
    half = bpy.data.meshes.new("half")
    half.from_pydata((cut.reshape(-1, 3) * 100.0).tolist(), [], f[: 12 * int(keep.sum())].tolist())
    half.update()
    obj.data = half
    obj.modifiers.new("Mirror", "MIRROR")
    bpy.context.view_layer.update()
    addon.chair = obj
    assert bpy.ops.couch.estimate_chair() == {"FINISHED"}
    _, est = ops.read_chair(bpy.context)
    pose = np.array([2.0, -1.0, 0.0, math.radians(-120.0)])
    assert _angle_deg(est.yaw, pose[3]) < 1.0
    np.testing.assert_allclose(est.seat_centre, chair_to_world(np.array([0.0, 0.0, chair.seat_top]), pose),
                               atol=0.02)
    assert len(bpy.data.meshes) == 2  # reading the evaluated mesh leaves nothing behind


def test_bake_reports_progress_and_timing(addon: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    s = addon
    s.chair = chair_object()
    assert bpy.ops.couch.add_start() == {"FINISHED"}
    s.seconds = 3.0
    seen: list[float] = []
    real = ops.synthesize

    def spy(*args: Any, progress: Any = None, **kwargs: Any) -> Any:
        assert progress is not None

        def record(fraction: float) -> None:
            seen.append(fraction)
            progress(fraction)  # the window manager's progress bar and the status text

        return real(*args, progress=record, **kwargs)

    monkeypatch.setattr(ops, "synthesize", spy)
    reports: list[tuple[set[str], str]] = []
    stub = type("Stub", (), {"run": ops.COUCH_OT_bake.run, "apply": ops.COUCH_OT_bake.apply,
                             "read": ops.COUCH_OT_bake.read, "progress_text": ops.COUCH_OT_bake.progress_text,
                             "fail": ops._Operator.fail, "bl_label": "Bake",
                             "report": lambda self, kind, text: reports.append((kind, text))})()
    assert ops._Operator.execute(stub, bpy.context) == {"FINISHED"}
    assert len(seen) >= 3 and seen == sorted(seen) and seen[-1] == pytest.approx(1.0)
    info = [text for kind, text in reports if kind == {"INFO"}]
    assert len(info) == 1 and info[0].startswith("Baked 90 frames in ") and " s onto 'COUCH_SMPL'" in info[0]
