"""Bad input: every operator answers with an ERROR that says what is wrong and how to fix it, returns
{'CANCELLED'} and leaves the scene exactly as it was (objects, data-blocks, settings, transforms)."""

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

from couch_addon.blender import models_cache  # noqa: E402
from couch_addon.blender import operators as ops  # noqa: E402
from couch_addon.core.procedural_chairs import catalogue  # noqa: E402

_DATA = ("objects", "meshes", "armatures", "actions", "materials", "images", "collections", "cameras", "lights",
         "worlds", "node_groups", "textures")


pytestmark = pytest.mark.usefixtures("addon")     # every test runs on the registered add-on (conftest.py)


def _snapshot() -> dict[str, Any]:
    """Everything an operator could change: data-blocks, object transforms, the settings, the frame range."""
    snap: dict[str, Any] = {name: sorted(i.name for i in getattr(bpy.data, name)) for name in _DATA}
    snap["transforms"] = {o.name: tuple(round(x, 9) for row in o.matrix_world for x in row) for o in bpy.data.objects}
    snap["props"] = {o.name: sorted(o.keys()) for o in bpy.data.objects}
    s = bpy.context.scene.couch
    settings = {}
    for p in s.bl_rna.properties:
        if p.identifier == "rna_type":
            continue
        v = getattr(s, p.identifier)
        settings[p.identifier] = v.name if isinstance(v, bpy.types.ID) else tuple(v) if p.type in (
            "INT", "FLOAT", "BOOLEAN") and getattr(p, "is_array", False) else v
    snap["settings"] = settings
    scene = bpy.context.scene
    snap["frames"] = (scene.frame_start, scene.frame_end, scene.frame_current)
    return snap


def _call(op: type, **props: Any) -> tuple[set[str], list[tuple[set[str], str]]]:
    """Run an operator class's execute() on a stand-in `self` that records reports (bpy.ops turns an
    ERROR report into a RuntimeError, which hides the return value)."""
    reports: list[tuple[set[str], str]] = []
    if op is ops.COUCH_OT_heatmap:
        props = {"remove": False, **props}
    helpers = {k: v for klass in reversed(op.__mro__) if issubclass(klass, ops._Operator)   # inherited too
               for k, v in vars(klass).items() if callable(v) and k not in ("invoke", "modal", "poll", "execute")}
    stub = type("Stub", (), {**helpers, "run": op.run, "fail": ops._Operator.fail, "bl_label": op.bl_label, **props,
                             "report": lambda self, kind, text: reports.append((kind, text))})()
    return ops._Operator.execute(stub, bpy.context), reports


def expect_error(op: type, *patterns: str, **props: Any) -> str:
    """The operator cancels with one ERROR report matching every pattern, through execute() and through
    bpy.ops, and changes nothing."""
    before = _snapshot()
    result, reports = _call(op, **props)
    assert result == {"CANCELLED"}
    assert [kind for kind, _ in reports] == [{"ERROR"}], reports
    text = reports[0][1]
    for p in patterns:
        assert p in text, (p, text)
    assert _snapshot() == before
    module, name = op.bl_idname.split(".")
    with pytest.raises(RuntimeError, match="Error: ") as info:
        getattr(getattr(bpy.ops, module), name)(**props)
    assert text in str(info.value)
    assert _snapshot() == before
    return text


def chair_object(mesh_scale: float = 100.0, obj_scale: float = 0.01, index: int = 4) -> bpy.types.Object:
    v, f, _ = catalogue("heldout")[index].mesh()
    me = bpy.data.meshes.new("Chair")
    me.from_pydata((v * mesh_scale).tolist(), [], f.tolist())
    me.update()
    obj = bpy.data.objects.new("Chair", me)
    bpy.context.scene.collection.objects.link(obj)
    obj.scale = (obj_scale,) * 3
    obj.rotation_euler = (0.0, 0.0, math.radians(-35.0))
    obj.location = (-0.5, 1.0, 0.0)
    bpy.context.view_layer.update()
    return obj


def good_setup(s: Any) -> None:
    """A chair, a start and two contacts that bake fine; each test breaks one thing."""
    s.chair = chair_object()
    assert bpy.ops.couch.add_start() == {"FINISHED"}
    assert bpy.ops.couch.add_contacts() == {"FINISHED"}
    s.seconds = 1.0


# ---------------------------------------------------------------- the chair

def test_no_chair(addon: Any) -> None:
    for op in (ops.COUCH_OT_bake, ops.COUCH_OT_estimate_chair, ops.COUCH_OT_add_start, ops.COUCH_OT_add_contacts,
               ops.COUCH_OT_sample_contacts, ops.COUCH_OT_snap_contacts, ops.COUCH_OT_heatmap):
        expect_error(op, "No chair", "COUCH > Chair")


def test_chair_that_is_not_a_mesh(addon: Any) -> None:
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    bpy.context.scene.collection.objects.link(cam)
    addon.chair = cam  # the panel's poll refuses it; a script can still set it
    expect_error(ops.COUCH_OT_bake, "'Camera' is a camera, not a mesh", "Convert > Mesh")
    expect_error(ops.COUCH_OT_estimate_chair, "not a mesh")


def test_empty_chair_mesh(addon: Any) -> None:
    obj = bpy.data.objects.new("Nothing", bpy.data.meshes.new("Nothing"))
    bpy.context.scene.collection.objects.link(obj)
    addon.chair = obj
    expect_error(ops.COUCH_OT_bake, "Chair 'Nothing'", "empty", "pick a mesh object that has geometry")
    expect_error(ops.COUCH_OT_estimate_chair, "empty")


@pytest.mark.parametrize("shape", ["sphere", "plane"])
def test_chair_without_a_seat(addon: Any, shape: str) -> None:
    if shape == "sphere":
        bpy.ops.mesh.primitive_uv_sphere_add(radius=0.4, location=(0.0, 0.0, 0.4))
    else:
        bpy.ops.mesh.primitive_plane_add(size=2.0)
    addon.chair = bpy.context.active_object
    for op in (ops.COUCH_OT_bake, ops.COUCH_OT_estimate_chair, ops.COUCH_OT_sample_contacts):
        expect_error(op, "No sittable surface", "standing upright (Z up) at real size")


def test_enormous_chair_says_its_size_and_to_apply_scale(addon: Any) -> None:
    addon.chair = chair_object(obj_scale=1.0)  # modelled in centimetres, no object scale
    text = expect_error(ops.COUCH_OT_bake, "m across", "centimetres", "Apply > Scale")
    size = float(text.split("The chair is ")[1].split(" m across")[0])
    assert 50 < size < 200
    expect_error(ops.COUCH_OT_add_start, "m across")


# ---------------------------------------------------------------- the start

def test_no_start(addon: Any) -> None:
    good_setup(addon)
    addon.start = None
    expect_error(ops.COUCH_OT_bake, "No start point", "Add start")


def test_start_far_from_the_chair(addon: Any) -> None:
    good_setup(addon)
    addon.start.location = (24.0, -3.0, 0.0)
    bpy.context.view_layer.update()
    expect_error(ops.COUCH_OT_bake, "m from the chair (at most 20 m)", "move it closer")


def test_start_inside_the_chair(addon: Any) -> None:
    good_setup(addon)
    _, est = ops.read_chair(bpy.context)
    addon.start.location = est.seat_centre * np.array([1.0, 1.0, 0.0])  # on the floor under the seat
    bpy.context.view_layer.update()
    expect_error(ops.COUCH_OT_bake, "the chair (a standing person there would touch it)", "half a metre away")


# ---------------------------------------------------------------- contacts

def test_contact_marker_off_the_surface(addon: Any) -> None:
    good_setup(addon)
    _, est = ops.read_chair(bpy.context)
    addon.left_contact.location = np.array(addon.left_contact.location) + 0.3 * est.front  # in the air in front
    bpy.context.view_layer.update()
    text = expect_error(ops.COUCH_OT_bake, "left contact 'COUCH_contact_L'", "from the chair's surface",
                        "press Snap to chair")
    cm = float(text.split(" is ")[1].split(" cm")[0])
    assert 15 <= cm <= 30, text
    assert bpy.ops.couch.snap_contacts() == {"FINISHED"}  # ...and the fix works
    assert bpy.ops.couch.bake() == {"FINISHED"}


def test_contact_on_without_a_marker(addon: Any) -> None:
    good_setup(addon)
    addon.right_contact = None
    expect_error(ops.COUCH_OT_bake, "Right hand contact is on but has no marker", "untick Right hand")
    addon.use_right = False
    assert bpy.ops.couch.bake() == {"FINISHED"}


def test_snap_without_markers(addon: Any) -> None:
    addon.chair = chair_object()
    expect_error(ops.COUCH_OT_snap_contacts, "No contact markers", "Add contacts")


# ---------------------------------------------------------------- armature

def _armature(bone_names: list[str]) -> bpy.types.Object:
    data = bpy.data.armatures.new("Rig")
    arm = bpy.data.objects.new("Rig", data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    for i, n in enumerate(bone_names):
        b = data.edit_bones.new(n)
        b.head, b.tail = (0.0, 0.0, 0.1 * i), (0.0, 0.0, 0.1 * i + 0.1)
    bpy.ops.object.mode_set(mode="OBJECT")
    return arm


def test_armature_missing_bones(addon: Any) -> None:
    good_setup(addon)
    addon.armature = _armature(["Bone", "Bone.001"])
    expect_error(ops.COUCH_OT_bake, "Armature 'Rig' is missing the SMPL bones", "Create SMPL body")


def test_own_rig_with_a_renamed_bone(addon: Any) -> None:
    good_setup(addon)
    assert bpy.ops.couch.create_body() == {"FINISHED"}
    addon.armature.data.bones["L_Knee"].name = "Bone_7"      # a name no mapping recognises ("knee_left" would be)
    expect_error(ops.COUCH_OT_bake, "L_Knee")


# ---------------------------------------------------------------- the model file

def _weights_override(path: str) -> None:
    entry = bpy.context.preferences.addons.new()
    entry.module = models_cache.ADDON_PACKAGE
    entry.preferences.weights_path = path


def test_missing_weights_file(addon: Any, tmp_path: Path) -> None:
    good_setup(addon)
    _weights_override(str(tmp_path / "nowhere.npz"))
    assert models_cache.weights_path(bpy.context) == tmp_path / "nowhere.npz"
    for op in (ops.COUCH_OT_bake, ops.COUCH_OT_sample_contacts, ops.COUCH_OT_heatmap):
        expect_error(op, "nowhere.npz does not exist", "Preferences > Add-ons > COUCH > Weights file")


def test_corrupt_weights_file(addon: Any, tmp_path: Path) -> None:
    good_setup(addon)
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"PK\x03\x04 this is not a model file")
    _weights_override(str(bad))
    expect_error(ops.COUCH_OT_bake, "broken.npz is corrupt or not a model file", "Weights file")
    # A good override works (the shipped file given explicitly).
    bpy.context.preferences.addons[models_cache.ADDON_PACKAGE].preferences.weights_path = str(
        models_cache.DEFAULT_WEIGHTS)
    assert bpy.ops.couch.bake() == {"FINISHED"}


def test_no_preferences_entry_uses_the_shipped_file(addon: Any) -> None:
    assert bpy.context.preferences.addons.get(models_cache.ADDON_PACKAGE) is None
    assert models_cache.weights_path(bpy.context) == models_cache.DEFAULT_WEIGHTS
    assert models_cache.DEFAULT_WEIGHTS.is_file()


# ---------------------------------------------------------------- other operators

def test_flip_without_an_estimate(addon: Any) -> None:
    addon.chair = chair_object()
    expect_error(ops.COUCH_OT_flip_front, "No front arrow", "Estimate chair first")


def test_remove_heatmap_that_is_not_there(addon: Any) -> None:
    addon.chair = chair_object()
    expect_error(ops.COUCH_OT_heatmap, "has no contact heatmap to remove", remove=True)


def test_preview_with_nothing_to_render(addon: Any) -> None:
    expect_error(ops.COUCH_OT_render_preview, "Nothing to render", "pick a chair")


def test_failure_after_changes_removes_what_was_made(addon: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    """An unexpected error half-way (here: the bake itself) deletes the body made for it."""
    good_setup(addon)
    import couch_addon.blender.bake as bake

    def broken(*_: Any, **__: Any) -> None:
        raise KeyError("simulated failure while keying")

    monkeypatch.setattr(bake, "bake_action", broken)
    n = len(bpy.data.objects)
    expect_error(ops.COUCH_OT_bake, "Bake failed unexpectedly (KeyError: 'simulated failure while keying')",
                 "nothing was changed")
    assert len(bpy.data.objects) == n and bpy.context.scene.couch.armature is None
