"""Paint where ContactNet likes to put hands onto a chair object, and take it off again.

`paint_heatmap` samples `samples` contact proposals (`rollout.sample_contacts`), projects the
palms onto the chair's surface and evaluates their kernel density (`core/contact_density.py`,
Gaussian, 4 cm) on the chair in world space. It always writes a point colour attribute
``COUCH_heat`` (linear float colours of the ramp). Box chairs have 8 vertices per box, where vertex
colours are blotchy, so when the mesh is coarse (mean edge longer than the kernel's bandwidth) the
density is also baked into an image texture at texel resolution through a UV layout: the chair's
own active UV layer when it is a clean atlas (inside 0..1, no overlapping islands), else a new
``COUCH_heat_uv`` layer made with xatlas (a bundled wheel, imported only here). The mesh itself is
never changed (no subdivision).

A new material ``COUCH_heat_<object>`` shows the heat: it replaces the material in every slot of
the object (or fills one new slot when there are none); the user's materials and their node trees
are never edited. What was there is remembered in the object's ``couch_heatmap`` property (the
original materials by reference, so they keep a user while the heatmap is on and survive a save).
`remove_heatmap` puts every slot's material back and deletes the attribute, the UV layer it
added, the image and the material, restoring the active colour attribute and UV layer.
"""

from __future__ import annotations

import bpy
import numpy as np

from ..core import contact_density as cd
from ..core.mesh_field import MeshField
from ..core.nets import Models
from ..core.rollout import sample_contacts
from ..core.sensors import posed_sdf

ATTRIBUTE = "COUCH_heat"
UV_LAYER = "COUCH_heat_uv"
STATE_KEY = "couch_heatmap"
TEXTURE_RESOLUTION = 512        # texels along the longer side of the atlas
DILATE_TEXELS = 4               # padding grown around the UV islands (bilinear lookups at seams)


def has_heatmap(chair_obj: bpy.types.Object) -> bool:
    """Whether `paint_heatmap` painted this object (and `remove_heatmap` has not undone it)."""
    return STATE_KEY in chair_obj.keys()


def _world_vertices(obj: bpy.types.Object) -> np.ndarray:
    me = obj.data
    co = np.empty(3 * len(me.vertices))
    me.vertices.foreach_get("co", co)
    m = np.array(obj.matrix_world)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def _loop_triangles(me: bpy.types.Mesh) -> tuple[np.ndarray, np.ndarray]:
    """(vertex indices (T, 3), loop indices (T, 3)) of the mesh's triangulation."""
    me.calc_loop_triangles()
    n = len(me.loop_triangles)
    verts = np.empty(3 * n, np.int64)
    loops = np.empty(3 * n, np.int64)
    me.loop_triangles.foreach_get("vertices", verts)
    me.loop_triangles.foreach_get("loops", loops)
    return verts.reshape(-1, 3), loops.reshape(-1, 3)


def _layer_uvs(layer: bpy.types.MeshUVLoopLayer, n_loops: int) -> np.ndarray:
    uv = np.empty(2 * n_loops)
    layer.data.foreach_get("uv", uv)
    return uv.reshape(-1, 2)


def _clean_uv_layer(me: bpy.types.Mesh, loops: np.ndarray) -> bpy.types.MeshUVLoopLayer | None:
    """The mesh's render UV layer when it can carry a texture of the whole chair: all UVs inside
    0..1 and under 1 % of the covered texels claimed by two islands."""
    layer = next((u for u in me.uv_layers if u.active_render), None) or me.uv_layers.active
    if layer is None:
        return None
    uv = _layer_uvs(layer, len(me.loops))
    if len(uv) == 0 or uv.min() < -1e-4 or uv.max() > 1 + 1e-4:
        return None
    if cd.uv_overlap_fraction(uv[loops]) > 0.01:
        return None
    return layer


def _xatlas_uvs(world: np.ndarray, tris: np.ndarray, loops: np.ndarray, n_loops: int,
                resolution: int) -> tuple[np.ndarray, int, int]:
    """Per-loop UVs (n_loops, 2) of a new xatlas atlas of the triangulated mesh, and its size in
    texels. A loop shared by two triangles of one polygon takes the first triangle's UV."""
    try:
        import xatlas
    except ImportError as exc:  # the extension bundles the wheel; a bare Python may not have it
        raise RuntimeError(
            "The contact heatmap needs the 'xatlas' package to lay out UVs for this chair (it has no "
            "clean UV map of its own). It ships with the COUCH extension as a wheel: reinstall the "
            "extension, or `pip install xatlas` into Blender's Python, or give the chair non-overlapping "
            "UVs inside 0..1.") from exc
    atlas = xatlas.Atlas()
    atlas.add_mesh(world.astype(np.float32), tris.astype(np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = int(resolution)
    pack.padding = DILATE_TEXELS
    pack.bilinear = True
    atlas.generate(pack_options=pack)
    _, indices, uvs = atlas[0]
    loop_uv = np.zeros((n_loops, 2))
    first_loops, first = np.unique(loops.ravel(), return_index=True)
    loop_uv[first_loops] = uvs[indices.ravel()[first]]
    return loop_uv, int(atlas.width), int(atlas.height)


def _bake_texture(name: str, uv_tris: np.ndarray, pos_tris: np.ndarray, width: int, height: int,
                  contacts: np.ndarray, scale: float, bandwidth: float) -> bpy.types.Image:
    covered, points, _ = cd.rasterize_uv(uv_tris, pos_tris, width, height)
    colors = np.zeros((height, width, 3))
    colors[:] = cd.heat_colors(0.0)
    dens = cd.kernel_density(points[covered], contacts, bandwidth, scale)
    colors[covered] = cd.heat_colors(dens)
    colors = cd.dilate(colors, covered, DILATE_TEXELS)
    rgba = np.concatenate([colors, np.ones((height, width, 1))], -1).astype(np.float32)
    img = bpy.data.images.new(name, width, height, alpha=False)
    img.pixels.foreach_set(rgba.ravel())
    img.update()
    img.pack()
    return img


def _heat_material(name: str, image: bpy.types.Image | None, uv_name: str) -> bpy.types.Material:
    mat = bpy.data.materials.new(name)
    if not mat.node_tree:  # Blender < 5 creates materials without nodes
        mat.use_nodes = True
    nt = mat.node_tree
    bsdf = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    bsdf.inputs["Roughness"].default_value = 0.65
    if image is not None:
        uv = nt.nodes.new("ShaderNodeUVMap")
        uv.uv_map = uv_name
        uv.location = (-700, 300)
        tex = nt.nodes.new("ShaderNodeTexImage")
        tex.image = image
        tex.interpolation = "Linear"
        tex.extension = "EXTEND"
        tex.location = (-450, 300)
        nt.links.new(uv.outputs["UV"], tex.inputs["Vector"])
        nt.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    else:
        attr = nt.nodes.new("ShaderNodeAttribute")
        attr.attribute_type = "GEOMETRY"
        attr.attribute_name = ATTRIBUTE
        attr.location = (-450, 300)
        nt.links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
    # The heat's own value (the colour) should read in any light: show a little of it as emission.
    if "Emission Color" in bsdf.inputs:
        src = bsdf.inputs["Base Color"].links[0].from_socket
        nt.links.new(src, bsdf.inputs["Emission Color"])
        bsdf.inputs["Emission Strength"].default_value = 0.15
    mat.diffuse_color = (*cd.srgb_to_linear(cd.heat_colors(0.5)), 1.0)  # the viewport's Solid mode colour
    return mat


def heat_contacts(models: Models, field: MeshField, chair_pose: np.ndarray, *, samples: int = 256,
                  seed: int = 0) -> np.ndarray:
    """The heatmap's contacts: `samples` ContactNet proposals' palms projected onto the chair (world, (K, 3))."""
    pose = np.asarray(chair_pose, dtype=np.float64)
    raw = sample_contacts(models, field, pose, n=int(samples), seed=int(seed))
    return cd.project_to_surface(cd.contact_points(raw), posed_sdf(field, pose))


def paint_heatmap(chair_obj: bpy.types.Object, models: Models, field: MeshField, chair_pose: np.ndarray, *,
                  samples: int = 256, seed: int = 0, mode: str = "auto", resolution: int = TEXTURE_RESOLUTION,
                  bandwidth: float = cd.BANDWIDTH, contacts: np.ndarray | None = None) -> str:
    """Paint the ContactNet contact density onto `chair_obj` (a mesh object). `field` is the chair's
    `MeshField` in its canonical frame and `chair_pose` (x, y, z, yaw) that frame's world pose.
    `mode`: "auto" (texture when the mesh is coarser than the kernel, else vertex colours),
    "texture" or "vertex". Paints over an earlier heatmap. `contacts` ((K, 3) world points on the
    chair, from `heat_contacts`) skips the sampling: a chair of several parts paints every part from
    the same contacts, so their colours match. Returns a one-line summary."""
    if chair_obj is None or chair_obj.type != "MESH":
        raise ValueError("the contact heatmap needs a mesh object for the chair")
    if mode not in ("auto", "texture", "vertex"):
        raise ValueError(f"unknown heatmap mode {mode!r}; one of auto, texture, vertex")
    if samples < 1:
        raise ValueError("samples must be at least 1")
    if has_heatmap(chair_obj):
        remove_heatmap(chair_obj)
    me = chair_obj.data
    if len(me.polygons) == 0:
        raise ValueError(f"{chair_obj.name!r} has no faces to paint")

    if contacts is None:
        contacts = heat_contacts(models, field, chair_pose, samples=samples, seed=seed)
    scale = cd.density_scale(contacts, bandwidth)
    world = _world_vertices(chair_obj)
    tris, loops = _loop_triangles(me)
    use_texture = mode == "texture" or (mode == "auto" and cd.mean_edge_length(world, tris) > bandwidth)

    colors = me.color_attributes
    state: dict = {"active_color": colors.active_color_name or "", "default_color": colors.default_color_name or "",
                   "uv_added": "", "uv_active": me.uv_layers.active.name if me.uv_layers.active else ""}
    vert_heat = cd.kernel_density(world, contacts, bandwidth, scale)
    attr = colors.new(ATTRIBUTE, "FLOAT_COLOR", "POINT")
    rgba = np.concatenate([cd.srgb_to_linear(cd.heat_colors(vert_heat)), np.ones((len(world), 1))], 1)
    attr.data.foreach_set("color", rgba.astype(np.float32).ravel())
    if not state["active_color"]:
        colors.active_color_name = ATTRIBUTE  # nothing else to show in the viewport's attribute colour

    image, uv_name, how = None, "", f"vertex colours on {len(world)} vertices"
    if use_texture:
        layer = _clean_uv_layer(me, loops)
        if layer is not None:
            uv_name = layer.name
            loop_uv = _layer_uvs(layer, len(me.loops))
            side = int(resolution)
            width = height = side
            how = f"texture {side}x{side} on the UV map {uv_name!r}"
        else:
            loop_uv, width, height = _xatlas_uvs(world, tris, loops, len(me.loops), resolution)
            active = me.uv_layers.active
            new = me.uv_layers.new(name=UV_LAYER, do_init=False)
            new.data.foreach_set("uv", loop_uv.astype(np.float32).ravel())
            if active is not None:
                me.uv_layers.active = active
            uv_name = state["uv_added"] = new.name
            how = f"texture {width}x{height} on new xatlas UVs {uv_name!r}"
        image = _bake_texture(f"COUCH_heat_{chair_obj.name}", loop_uv[loops], world[tris], width, height,
                              contacts, scale, bandwidth)
        state["image"] = image
    mat = _heat_material(f"COUCH_heat_{chair_obj.name}", image, uv_name)
    state["material"] = mat

    slots = chair_obj.material_slots
    state["added_slot"] = len(slots) == 0
    state["slot_count"] = len(slots)
    if state["added_slot"]:
        me.materials.append(mat)
    else:
        for i, slot in enumerate(slots):
            if slot.material is not None:
                state[f"slot_{i}"] = slot.material
            slot.material = mat
    chair_obj[STATE_KEY] = state
    me.update()
    return (f"COUCH heatmap on {chair_obj.name!r}: {len(contacts)} contacts from {samples} ContactNet samples, "
            f"{how}")


def remove_heatmap(chair_obj: bpy.types.Object) -> bool:
    """Undo `paint_heatmap`: the original materials back in every slot, the colour attribute, added UV
    layer, image and material deleted. Returns False when the object carries no heatmap."""
    if chair_obj is None or not has_heatmap(chair_obj):
        return False
    state = chair_obj[STATE_KEY]
    me = chair_obj.data
    mat = state.get("material")
    if state.get("added_slot"):
        if len(me.materials) == 1 and me.materials[0] == mat:
            me.materials.clear()
        else:  # slots added since: only take ours out
            for i in reversed(range(len(me.materials))):
                if me.materials[i] == mat:
                    me.materials.pop(index=i)
    else:
        for i, slot in enumerate(chair_obj.material_slots[: int(state.get("slot_count", 0))]):
            if slot.material == mat:
                slot.material = state.get(f"slot_{i}")
    colors = me.color_attributes
    attr = colors.get(ATTRIBUTE)
    if attr is not None:
        colors.remove(attr)
    for key in ("active_color", "default_color"):
        name = state.get(key, "")
        if name and colors.get(name) is not None:
            setattr(colors, f"{key}_name", name)
    uv_added = state.get("uv_added", "")
    if uv_added and me.uv_layers.get(uv_added) is not None:
        me.uv_layers.remove(me.uv_layers[uv_added])
    uv_active = state.get("uv_active", "")
    if uv_active and me.uv_layers.get(uv_active) is not None:
        me.uv_layers.active = me.uv_layers[uv_active]
    image = state.get("image")
    del chair_obj[STATE_KEY]  # drops the references before the data-blocks go
    if image is not None:
        bpy.data.images.remove(image)
    if mat is not None:
        bpy.data.materials.remove(mat)
    me.update()
    return True
