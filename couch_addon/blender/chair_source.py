"""What the user picked as the chair, read as one triangle mesh in the world without changing it.

A studio's chair is rarely one mesh object: it is a frame with cushions parented to it, parts
under an empty, a collection, or a collection instance (an empty that instances a collection,
often linked from an asset library). `mesh_parts` walks all of them down to the mesh objects,
each with the world matrix its evaluated mesh goes under (for an instanced collection: the
instancer's matrix, minus the collection's instance offset, times the object's own), and
`world_mesh` joins their evaluated meshes (modifiers applied) into one vertex and triangle array,
from which the add-on builds one chair field. Meshes hidden from renders are left out (helpers,
proxies). Nothing is written: meshes are read with `to_mesh` / `to_mesh_clear`.

Linked data (from a library, or a library override that is not editable) cannot take the
heatmap's attribute, UVs and material: `linked_parts` names them so the heatmap can refuse with a
warning instead of writing into data that the next reload of the library would throw away.
"""

from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

MAX_DEPTH = 8   # instances of instances (Blender forbids cycles; this only bounds the walk)


def _instance_base(obj: bpy.types.Object, base: Matrix) -> Matrix:
    """The matrix the instanced collection's objects go under."""
    offset = Matrix.Translation(-obj.instance_collection.instance_offset)
    return base @ obj.matrix_world @ offset


def _collection_parts(coll: bpy.types.Collection, base: Matrix, depth: int
                      ) -> list[tuple[bpy.types.Object, Matrix]]:
    out: list[tuple[bpy.types.Object, Matrix]] = []
    for obj in coll.all_objects:
        out += _object_parts(obj, base, depth, children=False)
    return out


def _object_parts(obj: bpy.types.Object, base: Matrix, depth: int, children: bool = True
                  ) -> list[tuple[bpy.types.Object, Matrix]]:
    if depth > MAX_DEPTH:
        return []
    out: list[tuple[bpy.types.Object, Matrix]] = []
    if obj.type == "MESH" and not obj.hide_render:
        out.append((obj, base @ obj.matrix_world))
    if obj.instance_type == "COLLECTION" and obj.instance_collection is not None:
        out += _collection_parts(obj.instance_collection, _instance_base(obj, base), depth + 1)
    if children:
        for child in obj.children:
            out += _object_parts(child, base, depth + 1)
    return out


def mesh_parts(chair: bpy.types.Object | bpy.types.Collection) -> list[tuple[bpy.types.Object, Matrix]]:
    """(mesh object, world matrix of its mesh) for every mesh of the chair: an object with its
    children (meshes and collection instances among them), or every object of a collection."""
    identity = Matrix.Identity(4)
    if isinstance(chair, bpy.types.Collection):
        return _collection_parts(chair, identity, 0)
    return _object_parts(chair, identity, 0)


def is_linked(idb: bpy.types.ID | None) -> bool:
    """Whether a data-block cannot be edited here (linked from a library, or a locked override)."""
    return idb is not None and (idb.library is not None or not idb.is_editable)


def linked_parts(parts: list[tuple[bpy.types.Object, Matrix]]) -> list[bpy.types.Object]:
    """The parts whose object or mesh is linked (the heatmap must not write into them)."""
    return [obj for obj, _ in parts if is_linked(obj) or is_linked(obj.data)]


def _evaluated_mesh(obj: bpy.types.Object, depsgraph: bpy.types.Depsgraph) -> tuple[np.ndarray, np.ndarray]:
    """Local vertices (N, 3) and triangles (M, 3) of the object's evaluated mesh (its own mesh when
    the object is not in the depsgraph, e.g. in an excluded, uninstanced collection)."""
    ev = obj.evaluated_get(depsgraph)
    if not ev.is_evaluated:
        ev = obj
    me = ev.to_mesh()
    try:
        me.calc_loop_triangles()
        co = np.empty(len(me.vertices) * 3)
        me.vertices.foreach_get("co", co)
        tris = np.empty(len(me.loop_triangles) * 3, dtype=np.int32)
        me.loop_triangles.foreach_get("vertices", tris)
    finally:
        ev.to_mesh_clear()
    return co.reshape(-1, 3), tris.reshape(-1, 3).astype(np.int64)


def world_mesh(parts: list[tuple[bpy.types.Object, Matrix]], depsgraph: bpy.types.Depsgraph
               ) -> tuple[np.ndarray, np.ndarray]:
    """The parts' evaluated meshes joined in world space: vertices (N, 3), triangles (M, 3)."""
    verts, tris, n = [], [], 0
    for obj, matrix in parts:
        co, tri = _evaluated_mesh(obj, depsgraph)
        m = np.array(matrix)
        verts.append(co @ m[:3, :3].T + m[:3, 3])
        tris.append(tri + n)
        n += len(co)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(verts), np.concatenate(tris)
