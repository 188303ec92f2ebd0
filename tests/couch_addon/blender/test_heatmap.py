"""The contact heatmap in the real bpy module: the texture shows the density where it is, the
vertex colours equal the numpy density, and removing it restores the chair exactly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from couch_addon.blender import heatmap, preview  # noqa: E402
from couch_addon.core import contact_density as cd  # noqa: E402
from couch_addon.core.mesh_field import MeshField  # noqa: E402
from couch_addon.core.nets import load_models  # noqa: E402
from couch_addon.core.procedural_chairs import catalogue  # noqa: E402
from couch_addon.core.rollout import sample_contacts  # noqa: E402
from couch_addon.core.sensors import posed_sdf  # noqa: E402

WEIGHTS = Path(__file__).resolve().parents[3] / "couch_addon" / "weights" / "couch_models.npz"
POSE = np.array([0.4, -0.3, 0.0, 0.7])


@pytest.fixture(autouse=True)
def empty_scene(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BLENDER_USER_RESOURCES", str(tmp_path / "blender_user"))
    bpy.ops.wm.read_homefile(use_empty=True)


@pytest.fixture(scope="module")
def models():  # noqa: ANN201
    return load_models(WEIGHTS)


def mesh_object(name: str, verts: np.ndarray, faces: list, pose: np.ndarray = POSE) -> bpy.types.Object:
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(verts).tolist(), [], [list(f) for f in faces])
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    obj.location, obj.rotation_euler = tuple(pose[:3]), (0.0, 0.0, float(pose[3]))
    bpy.context.view_layer.update()
    return obj


def user_material(name: str, rgb: tuple[float, float, float]) -> bpy.types.Material:
    mat = bpy.data.materials.new(name)
    if not mat.node_tree:
        mat.use_nodes = True
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
    mat.node_tree.nodes.new("ShaderNodeTexNoise").name = "user noise"
    return mat


def snapshot(obj: bpy.types.Object) -> dict:
    me = obj.data
    idx = np.empty(len(me.polygons), np.int64)
    me.polygons.foreach_get("material_index", idx)
    co = np.empty(3 * len(me.vertices))
    me.vertices.foreach_get("co", co)
    trees = {m.name: sorted((n.name, n.bl_idname) for n in m.node_tree.nodes) for m in bpy.data.materials
             if m.node_tree}
    links = {m.name: len(m.node_tree.links) for m in bpy.data.materials if m.node_tree}
    return {"slots": [(s.link, s.material.name if s.material else None) for s in obj.material_slots],
            "mesh_materials": [m.name if m else None for m in me.materials],
            "attributes": sorted(me.attributes.keys()), "colors": sorted(me.color_attributes.keys()),
            "active_color": me.color_attributes.active_color_name, "uv": [u.name for u in me.uv_layers],
            "uv_active": me.uv_layers.active.name if me.uv_layers.active else None,
            "images": len([i for i in bpy.data.images if i.type != "RENDER_RESULT"]),
            "materials": sorted(m.name for m in bpy.data.materials),
            "trees": trees, "links": links, "keys": sorted(obj.keys()), "material_index": idx.tolist(),
            "co": co.round(7).tolist()}


def projected_contacts(models, field: MeshField, samples: int, seed: int) -> np.ndarray:  # noqa: ANN001
    raw = sample_contacts(models, field, POSE, n=samples, seed=seed)
    return cd.project_to_surface(cd.contact_points(raw), posed_sdf(field, POSE))


def world_vertices(obj: bpy.types.Object) -> np.ndarray:
    co = np.empty(3 * len(obj.data.vertices))
    obj.data.vertices.foreach_get("co", co)
    m = np.array(obj.matrix_world)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def test_box_chair_gets_a_texture_and_comes_back_exactly(models, tmp_path: Path) -> None:  # noqa: ANN001
    chair = catalogue("heldout")[3]  # an armchair: 12 boxes, 8 vertices each
    v, f, _ = chair.mesh()
    obj = mesh_object("armchair", v, f)
    me = obj.data
    # The user's chair: two materials (one on the mesh, one on the object), a colour attribute
    # and a UV map that is no atlas (every loop on one point), so the heatmap makes its own UVs.
    me.materials.append(user_material("wood", (0.5, 0.3, 0.1)))
    me.materials.append(user_material("fabric", (0.1, 0.2, 0.6)))
    obj.material_slots[1].link = "OBJECT"
    obj.material_slots[1].material = user_material("fabric_obj", (0.2, 0.6, 0.1))
    half = len(me.polygons) // 2
    me.polygons.foreach_set("material_index", np.r_[np.zeros(half), np.ones(len(me.polygons) - half)].astype(int))
    me.color_attributes.new("paint", "BYTE_COLOR", "CORNER")
    me.uv_layers.new(name="UVMap").data.foreach_set("uv", np.full(2 * len(me.loops), 0.5, np.float32))
    before = snapshot(obj)
    field = MeshField(v, f)

    summary = heatmap.paint_heatmap(obj, models, field, POSE, samples=128, seed=3)
    assert "xatlas" in summary and heatmap.has_heatmap(obj)
    mat = bpy.data.materials[f"COUCH_heat_{obj.name}"]
    assert [s.material for s in obj.material_slots] == [mat, mat]
    assert me.color_attributes.get(heatmap.ATTRIBUTE) is not None
    assert [u.name for u in me.uv_layers] == ["UVMap", heatmap.UV_LAYER]
    assert me.uv_layers.active.name == "UVMap"  # the user's UV map stays the one being edited
    during = snapshot(obj)
    for name in ("wood", "fabric", "fabric_obj"):  # the user's node trees are untouched
        assert during["trees"][name] == before["trees"][name] and during["links"][name] == before["links"][name]
    assert bpy.data.materials["wood"].users >= 1  # kept alive by the heatmap's record while unassigned

    # Vertex colours: the numpy density of the projected ContactNet samples at the world vertices.
    contacts = projected_contacts(models, field, 128, 3)
    world = world_vertices(obj)
    dens = cd.kernel_density(world, contacts)
    got = np.empty(4 * len(world))
    me.color_attributes[heatmap.ATTRIBUTE].data.foreach_get("color", got)
    np.testing.assert_allclose(got.reshape(-1, 4)[:, :3], cd.srgb_to_linear(cd.heat_colors(dens)), atol=1e-5)

    # The texture: every texel shows the density at the surface point the new UVs put it on.
    img = bpy.data.images[f"COUCH_heat_{obj.name}"]
    assert img.packed_file is not None
    w, h = img.size
    pix = np.empty(4 * w * h, np.float32)
    img.pixels.foreach_get(pix)
    pix = pix.reshape(h, w, 4)[..., :3]
    me.calc_loop_triangles()
    tri_loops = np.empty(3 * len(me.loop_triangles), np.int64)
    tri_verts = np.empty_like(tri_loops)
    me.loop_triangles.foreach_get("loops", tri_loops)
    me.loop_triangles.foreach_get("vertices", tri_verts)
    uv = np.empty(2 * len(me.loops))
    me.uv_layers[heatmap.UV_LAYER].data.foreach_get("uv", uv)
    covered, points, count = cd.rasterize_uv(uv.reshape(-1, 2)[tri_loops.reshape(-1, 3)],
                                             world[tri_verts.reshape(-1, 3)], w, h)
    assert (count > 1).sum() == 0           # the new atlas has no overlapping islands
    expect = cd.heat_colors(cd.kernel_density(points[covered], contacts))
    assert np.abs(pix[covered] - expect).max() < 2.5 / 255
    hot = cd.kernel_density(points[covered], contacts)
    assert hot.max() > 0.9 and np.mean(hot < 0.01) > 0.5   # peaks where hands go, most of the chair cold
    # Around the densest contact the texture is hot; 25 cm from every contact it is cold.
    peak = contacts[np.argmax(cd.kernel_density(contacts, contacts))]
    assert hot[np.linalg.norm(points[covered] - peak, axis=1) < 0.01].mean() > 0.7
    nearest = np.sqrt(((points[covered][:, None] - contacts[None]) ** 2).sum(-1).min(1))
    assert (nearest > 0.25).mean() > 0.2 and hot[nearest > 0.25].max() < 1e-3

    # Cycles shows it: coloured hot spots on the otherwise grey chair.
    png = preview.render_preview(bpy.context.scene, str(tmp_path / "heat.png"), objects=[obj],
                                 resolution=(120, 90), samples=4)[0]
    from matplotlib.image import imread

    rgb = imread(png)[..., :3]
    # (Coloured, not only red: ContactNet's samples spread over the seat since issue 11, so at this
    # size most spots render in the map's middle colours.)
    assert ((rgb.max(-1) - rgb.min(-1)) > 0.2).sum() > 5     # the grey chair and floor: about 0

    # Painting again replaces the first heatmap; one removal restores everything.
    heatmap.paint_heatmap(obj, models, field, POSE, samples=64, seed=4)
    assert len([m for m in bpy.data.materials if m.name.startswith("COUCH_heat")]) == 1
    assert heatmap.remove_heatmap(obj) is True
    assert snapshot(obj) == before
    assert heatmap.remove_heatmap(obj) is False


def test_dense_mesh_gets_vertex_colours_and_no_slots_stay_none(models) -> None:  # noqa: ANN001
    # A dense seat-sized slab (2 cm grid on top): finer than the kernel, so vertex colours suffice.
    n = 31
    xs = np.linspace(-0.3, 0.3, n)
    gx, gy = np.meshgrid(xs, xs)
    top = np.stack([gx.ravel(), gy.ravel(), np.full(n * n, 0.45)], 1)
    faces = [(i * n + j, i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j) for i in range(n - 1)
             for j in range(n - 1)]
    obj = mesh_object("slab", top, faces)
    before = snapshot(obj)
    assert before["slots"] == []
    tri = np.array([[a, b, c] for a, b, c, d in faces] + [[a, c, d] for a, b, c, d in faces])
    field = MeshField(top, tri)
    summary = heatmap.paint_heatmap(obj, models, field, POSE, samples=64)
    assert "vertex colours" in summary
    mat = obj.material_slots[0].material
    assert mat.name == f"COUCH_heat_{obj.name}" and len(obj.material_slots) == 1
    attr_nodes = [nd for nd in mat.node_tree.nodes if nd.bl_idname == "ShaderNodeAttribute"]
    assert attr_nodes and attr_nodes[0].attribute_name == heatmap.ATTRIBUTE
    assert heatmap.UV_LAYER not in obj.data.uv_layers and len(bpy.data.images) == before["images"]
    assert heatmap.remove_heatmap(obj)
    assert snapshot(obj) == before


def test_clean_user_uvs_are_used_as_they_are(models) -> None:  # noqa: ANN001
    # One 60 cm seat quad with UVs 0..1: a clean atlas, so the texture goes through the user's UVs.
    verts = np.array([[-0.3, -0.3, 0.45], [0.3, -0.3, 0.45], [0.3, 0.3, 0.45], [-0.3, 0.3, 0.45]])
    obj = mesh_object("quad", verts, [(0, 1, 2, 3)])
    obj.data.uv_layers.new(name="UVMap").data.foreach_set("uv", np.array([0, 0, 1, 0, 1, 1, 0, 1], np.float32))
    obj.data.materials.append(user_material("top", (0.6, 0.6, 0.6)))
    before = snapshot(obj)
    field = MeshField(verts, np.array([[0, 1, 2], [0, 2, 3]]))
    summary = heatmap.paint_heatmap(obj, models, field, POSE, samples=64, mode="texture", resolution=64)
    assert "'UVMap'" in summary and [u.name for u in obj.data.uv_layers] == ["UVMap"]
    uv_nodes = [nd for nd in obj.material_slots[0].material.node_tree.nodes if nd.bl_idname == "ShaderNodeUVMap"]
    assert uv_nodes[0].uv_map == "UVMap"
    assert bpy.data.images[f"COUCH_heat_{obj.name}"].size[:] == (64, 64)
    assert heatmap.remove_heatmap(obj)
    assert snapshot(obj) == before


def test_heatmap_survives_save_and_reload_then_comes_off(models, tmp_path: Path) -> None:  # noqa: ANN001
    v, f, _ = catalogue("heldout")[8].mesh()  # a stool
    obj = mesh_object("stool", v, f)
    obj.data.materials.append(user_material("only_here", (0.3, 0.3, 0.3)))  # no other user than this slot
    before = snapshot(obj)
    heatmap.paint_heatmap(obj, models, MeshField(v, f), POSE, samples=32)
    path = tmp_path / "painted.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    obj = bpy.data.objects["stool"]
    assert heatmap.has_heatmap(obj) and "only_here" in bpy.data.materials  # kept by the heatmap's record
    assert bpy.data.images[f"COUCH_heat_{obj.name}"].packed_file is not None
    assert heatmap.remove_heatmap(obj)
    assert snapshot(obj) == before
