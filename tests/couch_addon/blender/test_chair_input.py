"""Chair input in the real bpy module: chairs made of several objects, a collection or a collection
instance read as one chair without changing the user's data; linked chairs never written into; the
preview camera facing the front arrow."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from couch_addon.blender import operators as ops  # noqa: E402
from couch_addon.blender import preview  # noqa: E402
from couch_addon.core.chair import estimate_chair  # noqa: E402
from couch_addon.core.procedural_chairs import catalogue, chair_to_world  # noqa: E402
from tests.couch_addon.blender.test_addon_errors import _call, _snapshot  # noqa: E402

pytestmark = pytest.mark.usefixtures("addon")
POSE = np.array([1.0, 2.0, 0.0, math.radians(70.0)])
INDEX = 4


def _angle_deg(a: float, b: float) -> float:
    return float(abs(np.degrees(np.angle(np.exp(1j * (a - b))))))


def reference() -> Any:
    """The estimate of the whole chair placed at POSE in numpy."""
    v, f, _ = catalogue("heldout")[INDEX].mesh()
    return estimate_chair(chair_to_world(v, POSE), f)


def box_objects(collection: bpy.types.Collection, pose: np.ndarray | None = None) -> list[bpy.types.Object]:
    """The catalogue chair as one mesh object per box (8 vertices, 12 triangles each), in `collection`,
    each box's vertices about its own origin, placed at `pose` (or the chair's frame)."""
    v, f, _ = catalogue("heldout")[INDEX].mesh()
    objs = []
    for b in range(len(v) // 8):
        corners = v[8 * b:8 * b + 8]
        centre = corners.mean(0)
        me = bpy.data.meshes.new(f"box{b}")
        me.from_pydata((corners - centre).tolist(), [], (f[12 * b:12 * b + 12] - 8 * b).tolist())
        obj = bpy.data.objects.new(f"box{b}", me)
        collection.objects.link(obj)
        obj.location = tuple(centre if pose is None else chair_to_world(centre[None], pose)[0])
        if pose is not None:
            obj.rotation_euler = (0.0, 0.0, float(pose[3]))
        objs.append(obj)
    assert len(objs) > 3 and sum(len(f) for f in [o.data.polygons for o in objs]) == len(f)
    return objs


def mesh_state() -> dict[str, Any]:
    """Every mesh's geometry and layers, and how many data-blocks there are (to see nothing changed)."""
    out: dict[str, Any] = {k: len(getattr(bpy.data, k)) for k in ("meshes", "materials", "images", "objects",
                                                                   "collections")}
    for me in bpy.data.meshes:
        co = np.empty(3 * len(me.vertices))
        me.vertices.foreach_get("co", co)
        out[me.name] = (co.round(9).tolist(), sorted(a.name for a in me.attributes), len(me.uv_layers),
                        [m.name if m else None for m in me.materials])
    return out


def markers_added(before: dict[str, Any]) -> dict[str, Any]:
    """`before` with the seat marker and front arrow Estimate chair made, in the COUCH collection."""
    return {**before, "objects": before["objects"] + 2, "collections": before["collections"] + 1}


def check_estimate(addon: Any) -> None:
    assert bpy.ops.couch.estimate_chair() == {"FINISHED"}
    _, est = ops.read_chair(bpy.context, use_markers=False)
    ref = reference()
    assert _angle_deg(est.yaw, ref.yaw) < 1.0 and _angle_deg(est.yaw, POSE[3]) < 10.0
    np.testing.assert_allclose(est.seat_centre, ref.seat_centre, atol=0.01)
    assert ops.markers_for(addon, ops.chair_owner(addon))[0] is not None


def test_several_objects_under_an_empty(addon: Any) -> None:
    root = bpy.data.objects.new("ChairRig", None)
    bpy.context.scene.collection.objects.link(root)
    root.location, root.rotation_euler = tuple(POSE[:3]), (0.0, 0.0, float(POSE[3]))
    for obj in box_objects(bpy.context.scene.collection):
        obj.parent = root
    bpy.context.view_layer.update()
    before = mesh_state()
    addon.chair = root
    assert type(addon).bl_rna.properties["chair"].fixed_type.identifier == "Object"
    from couch_addon.blender.properties import _is_chair
    assert _is_chair(addon, root) and not _is_chair(addon, bpy.data.objects.new("Lone", None))
    check_estimate(addon)
    assert bpy.ops.couch.add_start() == {"FINISHED"}
    assert bpy.ops.couch.add_contacts() == {"FINISHED"}
    assert bpy.ops.couch.snap_contacts() == {"FINISHED"}
    addon.seconds = 1.0
    assert bpy.ops.couch.bake() == {"FINISHED"}
    assert addon.armature.animation_data.action.name.startswith("COUCH_ChairRig_")
    after = mesh_state()
    for name, state in before.items():     # the user's meshes as they were (the body added its own)
        if name not in ("meshes", "objects", "collections", "materials"):
            assert after[name] == state, name


def test_a_collection_is_the_chair(addon: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    from couch_addon.blender import heatmap

    coll = bpy.data.collections.new("ChairParts")
    bpy.context.scene.collection.children.link(coll)
    box_objects(coll, POSE)
    helper = bpy.data.objects.new("proxy", bpy.data.meshes.new("proxy"))
    helper.data.from_pydata([(0, 0, 0), (5, 0, 0), (0, 5, 3)], [], [(0, 1, 2)])
    helper.hide_render = True                  # a helper hidden from renders is not part of the chair
    coll.objects.link(helper)
    bpy.context.view_layer.update()
    before = mesh_state()
    addon.chair_collection = coll
    check_estimate(addon)
    assert addon.seat_marker[ops.CHAIR_KEY] == "collection:ChairParts"
    framed = ops._chair_objects(coll)                        # what the previews frame: not the helper
    assert helper not in framed and len(framed) == len(coll.objects) - 1
    assert mesh_state() == markers_added(before)     # only the two markers
    addon.heatmap_samples = 8
    calls = []
    sample = heatmap.sample_contacts
    monkeypatch.setattr(heatmap, "sample_contacts", lambda *a, **k: calls.append(1) or sample(*a, **k))
    result, reports = _call(ops.COUCH_OT_heatmap)
    assert result == {"FINISHED"}, reports
    assert len(calls) == 1                      # every part painted from the same ContactNet samples
    assert all("COUCH_heat" in o.data.attributes for o in coll.objects if not o.hide_render)
    assert "COUCH_heat" not in helper.data.attributes
    assert _call(ops.COUCH_OT_heatmap, remove=True)[0] == {"FINISHED"}
    assert mesh_state() == markers_added(before)
    empty = bpy.data.collections.new("Empty")
    addon.chair_collection = empty
    from tests.couch_addon.blender.test_addon_errors import expect_error

    expect_error(ops.COUCH_OT_estimate_chair, "'Empty' holds no mesh")


def test_a_collection_instance_is_the_chair_and_is_not_painted(addon: Any) -> None:
    coll = bpy.data.collections.new("ChairAsset")
    bpy.context.scene.collection.children.link(coll)
    box_objects(coll)                                         # the asset at the origin, in its own frame
    coll.instance_offset = (0.3, -0.2, 0.0)
    bpy.context.view_layer.layer_collection.children["ChairAsset"].exclude = True   # as asset files do
    inst = bpy.data.objects.new("ChairInstance", None)
    inst.instance_type, inst.instance_collection = "COLLECTION", coll
    bpy.context.scene.collection.objects.link(inst)
    offset = np.array([0.3, -0.2, 0.0])
    c, s = math.cos(POSE[3]), math.sin(POSE[3])
    inst.location = tuple(POSE[:3] + np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ offset)
    inst.rotation_euler = (0.0, 0.0, float(POSE[3]))
    bpy.context.view_layer.update()
    before = mesh_state()
    addon.chair = inst
    check_estimate(addon)
    snap = _snapshot()
    result, reports = _call(ops.COUCH_OT_heatmap)
    assert result == {"CANCELLED"} and "instanced from a collection" in reports[0][1], reports
    assert "Make Instances Real" in reports[0][1]
    assert _snapshot() == snap and mesh_state() == markers_added(before)
    pts = preview.bounds_points([inst], bpy.context.evaluated_depsgraph_get())   # the preview frames it
    assert np.linalg.norm(pts[:, :2].mean(0) - reference().seat_centre[:2]) < 0.3


def test_a_linked_chair_is_read_but_never_written(addon: Any, tmp_path: Path) -> None:
    from tests.couch_addon.blender.test_addon import chair_object

    library = tmp_path / "chairs.blend"
    obj = chair_object(INDEX)
    bpy.data.libraries.write(str(library), {obj}, fake_user=True)
    bpy.data.objects.remove(obj)
    bpy.data.meshes.remove(bpy.data.meshes["Chair"])
    with bpy.data.libraries.load(str(library), link=True) as (_, dst):
        dst.objects = ["Chair"]
    linked = dst.objects[0]
    bpy.context.scene.collection.objects.link(linked)
    bpy.context.view_layer.update()
    assert linked.library is not None and linked.data.library is not None
    addon.chair = linked
    check_estimate(addon)
    addon.heatmap_samples = 8
    before, snap = mesh_state(), _snapshot()
    result, reports = _call(ops.COUCH_OT_heatmap)
    assert result == {"CANCELLED"}, reports
    assert "linked from" in reports[0][1] and "chairs.blend" in reports[0][1] and "Make Local" in reports[0][1]
    assert mesh_state() == before and _snapshot() == snap
    assert "COUCH_heat" not in linked.data.attributes and len(linked.data.uv_layers) == 0


def test_preview_camera_faces_the_front_arrow(addon: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from tests.couch_addon.blender.test_addon import chair_object

    s = addon
    s.chair = chair_object(INDEX)
    assert bpy.ops.couch.estimate_chair() == {"FINISHED"}
    cameras = []
    fit = preview.fit_camera
    monkeypatch.setattr(preview, "fit_camera", lambda *a, **k: cameras.append(fit(*a, **k)) or cameras[-1])
    monkeypatch.setattr(preview, "_render", lambda scene, **_: open(scene.render.filepath, "wb").close())
    s.preview_path, s.preview_resolution, s.preview_samples = str(tmp_path / "p.png"), (32, 24), 1

    def view_angle() -> float:
        """Degrees from the front arrow's direction to the camera, seen from above (positive: anticlockwise)."""
        assert bpy.ops.couch.render_preview() == {"FINISHED"}
        loc, target, _ = cameras[-1]
        yaw = ops.heading_of_object(s.front_marker)
        front = np.array([math.sin(yaw), -math.cos(yaw)])
        d = (loc - target)[:2]
        return math.degrees(math.atan2(front[0] * d[1] - front[1] * d[0], front @ d))

    assert abs(view_angle() - preview.VIEW_AZIMUTH_DEG) < 0.5
    assert bpy.ops.couch.flip_front() == {"FINISHED"}        # the camera goes round to the new front
    assert abs(view_angle() - preview.VIEW_AZIMUTH_DEG) < 0.5
    s.seat_marker.rotation_euler.z += math.radians(90)        # a turned arrow turns the view
    bpy.context.view_layer.update()
    assert abs(view_angle() - preview.VIEW_AZIMUTH_DEG) < 0.5
