"""A quick Cycles preview of the chair and the body (a still PNG, a PNG sequence or an MP4), and a
fast Workbench playblast of a whole take.

`render_preview` frames a camera automatically on the given objects (their evaluated vertices: an
armature counts with its bones and its child meshes; over the whole frame range when animating,
evaluated at up to 9 frames) from a 3/4 front view (35 degrees to the side of the chair's front,
18 degrees up; the front is `front` when given, else the first mesh object's local -Y, which is
the chair's front in the COUCH convention),
adds a sun, a light grey floor and a light grey sky so the body reads against the background,
and renders on the CPU with few samples, denoised with OpenImageDenoise when the Cycles build has
it (it does in the bpy wheel and in Blender's releases; off otherwise).

Nothing is left behind: the temporary camera, sun, floor and world live in a ``COUCH_preview``
collection only while rendering and are deleted with their data afterwards; every render setting
touched (engine, samples, resolution, output path and format, frame range, ...), the active camera,
the world and the current frame are restored. Only Blender's own ``Render Result`` image remains,
as after any render.

Playblast (`engine="WORKBENCH"`, `playblast`): the same camera, floor and restoring, rendered by
Workbench instead of Cycles: solid shading with studio light, material colours and no
anti-aliasing, shadows or cavity, which is what makes it fast on a CPU-only machine (about 0.1 s a
frame at 480 x 360 on 2 shared cores, so 480 frames in under a minute; 8x anti-aliasing would cost
5x). Cycles stays the engine for stills.

Movies: a filepath ending in ``.mp4`` writes H.264 in an MPEG-4 container through FFmpeg (in the
bpy wheel and Blender's releases); where this Blender build lacks FFmpeg, it writes a PNG sequence
next to it instead and says so on stdout. Any other animation filepath is a prefix for a PNG
sequence (``<prefix>0001.png``, ...; a path ending in ``.png`` gives ``<name>_0001.png``, ...).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from contextlib import contextmanager
from typing import Any

import bpy
import numpy as np
from mathutils import Vector

from .chair_source import mesh_parts, world_mesh

PREVIEW_COLLECTION = "COUCH_preview"
LENS_MM = 50.0
SENSOR_MM = 36.0
VIEW_AZIMUTH_DEG = 35.0     # around the front, towards the subject's right side seen from the camera
VIEW_ELEVATION_DEG = 18.0
FRAME_MARGIN = 0.88         # the framed points use this much of the image's half-width/height
ARMATURE_PAD = 0.15         # m around bones of an armature without child meshes (flesh)
BOUND_FRAMES = 9            # frames evaluated for the bounds of an animation
FLOOR_COLOR = (0.30, 0.30, 0.29, 1.0)    # linear; a mid grey floor and a darker blue-grey sky, so the
SKY_COLOR = (0.10, 0.12, 0.16)           # default light grey of bodies and chairs stands out
MAX_MESH_POINTS = 20000     # evaluated vertices per mesh used for framing (every k-th beyond that)

_RENDER_SETTINGS = (
    ("render", ("engine", "resolution_x", "resolution_y", "resolution_percentage", "pixel_aspect_x",
                "pixel_aspect_y", "filepath", "use_file_extension", "film_transparent", "use_border",
                "use_compositing", "use_sequencer")),
    ("render.image_settings", ("media_type", "file_format", "color_mode", "color_depth", "compression")),
    ("render.ffmpeg", ("format", "codec", "constant_rate_factor", "ffmpeg_preset", "audio_codec", "gopsize")),
    ("cycles", ("device", "samples", "use_adaptive_sampling", "use_denoising", "denoiser", "max_bounces",
                "diffuse_bounces", "glossy_bounces", "transmission_bounces", "transparent_max_bounces",
                "volume_bounces", "use_light_tree", "seed")),
    ("display", ("render_aa",)),
    ("display.shading", ("light", "color_type", "show_shadows", "show_cavity", "show_object_outline",
                         "show_specular_highlight", "show_backface_culling", "show_xray")),
    ("", ("frame_start", "frame_end", "frame_step", "camera", "world")),
)
ENGINES = {"CYCLES": "CYCLES", "WORKBENCH": "BLENDER_WORKBENCH"}


def denoiser_available() -> bool:
    """Whether this Cycles build has OpenImageDenoise (CPU denoising)."""
    try:
        import _cycles
    except ImportError:
        return False
    return bool(getattr(_cycles, "with_openimagedenoise", False))


def ffmpeg_available() -> bool:
    """Whether this Blender build can write FFmpeg movies."""
    return bool(getattr(bpy.app.build_options, "codec_ffmpeg", False))


def _resolve(scene: bpy.types.Scene, path: str) -> Any:
    owner: Any = scene
    for part in filter(None, path.split(".")):
        owner = getattr(owner, part)
    return owner


@contextmanager
def _restored_settings(scene: bpy.types.Scene) -> Iterable[None]:
    """Record every setting the preview may change and put them back afterwards, in order (the
    image format's media type before its file format)."""
    saved: list[tuple[Any, str, Any]] = []
    for path, attrs in _RENDER_SETTINGS:
        try:
            owner = _resolve(scene, path)
        except AttributeError:
            continue
        for attr in attrs:
            if hasattr(owner, attr):
                saved.append((owner, attr, getattr(owner, attr)))
    frame = scene.frame_current
    try:
        yield
    finally:
        for owner, attr, value in saved:
            try:
                setattr(owner, attr, value)
            except (AttributeError, TypeError, ValueError):
                pass  # a setting that only exists for another engine/format: nothing was changed there
        scene.frame_set(frame)


def _with_children(objects: Iterable[bpy.types.Object]) -> list[bpy.types.Object]:
    out: list[bpy.types.Object] = []
    stack = [o for o in objects if o is not None]
    while stack:
        o = stack.pop(0)
        if o not in out:
            out.append(o)
            stack.extend(o.children)
    return out


def bounds_points(objects: list[bpy.types.Object], depsgraph: bpy.types.Depsgraph) -> np.ndarray:
    """World points (N, 3) that enclose the objects as evaluated now: the vertices of meshes
    (deformed, modifiers applied; tighter than their boxes), bounding-box corners of other
    geometry, bone heads and tails of armatures (padded by ARMATURE_PAD when the armature has no
    mesh child to give its flesh), the instanced meshes of collection instances, and the origins
    of anything else."""
    pts: list[np.ndarray] = []
    for obj in _with_children(objects):
        if obj.type == "ARMATURE":
            m = np.array(obj.matrix_world)
            ends = [np.array(b.head) for b in obj.pose.bones] + [np.array(b.tail) for b in obj.pose.bones]
            if ends:
                bones = np.array(ends) @ m[:3, :3].T + m[:3, 3]
                if not any(c.type == "MESH" for c in obj.children):
                    pad = np.array(np.meshgrid(*[[-ARMATURE_PAD, ARMATURE_PAD]] * 3)).reshape(3, -1).T
                    bones = (bones[:, None] + pad[None]).reshape(-1, 3)
                pts.append(bones)
        elif obj.type in {"MESH", "CURVE", "SURFACE", "META", "FONT", "CURVES", "POINTCLOUD", "VOLUME"}:
            ev = obj.evaluated_get(depsgraph)
            m = np.array(ev.matrix_world)
            local = None
            if obj.type == "MESH" and len(ev.data.vertices):
                n = len(ev.data.vertices)
                co = np.empty(3 * n)
                ev.data.vertices.foreach_get("co", co)
                local = co.reshape(-1, 3)[:: max(1, n // MAX_MESH_POINTS)]
            if local is None:
                local = np.array([tuple(c) for c in ev.bound_box])
            pts.append(local @ m[:3, :3].T + m[:3, 3])
        elif obj.instance_type == "COLLECTION" and obj.instance_collection is not None:
            verts, _ = world_mesh(mesh_parts(obj), depsgraph)
            pts.append(np.concatenate([verts[:: max(1, len(verts) // MAX_MESH_POINTS)],
                                       np.array(obj.matrix_world.translation)[None]]))
        else:
            pts.append(np.array(obj.matrix_world.translation)[None])
    if not pts:
        raise ValueError("render_preview needs at least one object to frame")
    return np.concatenate(pts)


def _front_direction(objects: list[bpy.types.Object]) -> np.ndarray:
    """The ground direction (2,) the scene is seen from: the first top-level mesh object's -Y (a
    chair's front, where the sitter looks), else the world's -Y."""
    for obj in objects:
        if obj is not None and obj.type == "MESH" and (obj.parent is None or obj.parent.type != "ARMATURE"):
            d = -np.array(obj.matrix_world.to_3x3().col[1])[:2]
            if np.linalg.norm(d) > 1e-6:
                return d / np.linalg.norm(d)
    return np.array([0.0, -1.0])


def fit_camera(points: np.ndarray, front: np.ndarray, aspect: float, azimuth_deg: float = VIEW_AZIMUTH_DEG,
               elevation_deg: float = VIEW_ELEVATION_DEG) -> tuple[np.ndarray, np.ndarray, float]:
    """Camera (location (3,), look-at target (3,), horizontal field of view in radians) that sees
    all points (N, 3) from `azimuth_deg` around the ground direction `front` and `elevation_deg`
    up, for an image of width/height `aspect`, each point inside FRAME_MARGIN of the frame."""
    lo, hi = points.min(0), points.max(0)
    target = (lo + hi) / 2
    a = math.radians(azimuth_deg)
    f = np.array([front[0] * math.cos(a) - front[1] * math.sin(a), front[0] * math.sin(a) + front[1] * math.cos(a)])
    e = math.radians(elevation_deg)
    back = np.array([f[0] * math.cos(e), f[1] * math.cos(e), math.sin(e)])   # target -> camera
    right = np.cross(np.array([0.0, 0.0, 1.0]), back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    fov_h = 2 * math.atan(SENSOR_MM / 2 / LENS_MM) if aspect >= 1 else 2 * math.atan(
        SENSOR_MM / 2 / LENS_MM * aspect)
    tan_h = math.tan(fov_h / 2) * FRAME_MARGIN
    tan_v = tan_h / aspect
    q = points - target
    qb, qr, qu = q @ back, q @ right, q @ up
    dist = float(np.max(np.maximum(qb + np.abs(qr) / tan_h, qb + np.abs(qu) / tan_v)))
    dist = max(dist, float(np.max(qb)) + 0.3)
    return target + back * dist, target, fov_h


def _look_rotation(location: np.ndarray, target: np.ndarray) -> Any:
    return Vector(tuple(target - location)).to_track_quat("-Z", "Y").to_euler()


def _temporary_rig(scene: bpy.types.Scene, points: np.ndarray, front: np.ndarray, aspect: float
                   ) -> tuple[bpy.types.Collection, list[bpy.types.ID]]:
    """Camera, sun, floor and world for the preview, in the COUCH_preview collection; returns the
    collection and every data-block made (to delete them afterwards)."""
    made: list[bpy.types.ID] = []
    coll = bpy.data.collections.new(PREVIEW_COLLECTION)
    made.append(coll)
    scene.collection.children.link(coll)

    loc, target, fov = fit_camera(points, front, aspect)
    cam_data = bpy.data.cameras.new("COUCH_preview_camera")
    cam_data.sensor_fit = "HORIZONTAL"
    cam_data.sensor_width = SENSOR_MM
    cam_data.angle = fov
    cam_data.clip_start = 0.05
    cam_data.clip_end = 500.0
    cam = bpy.data.objects.new("COUCH_preview_camera", cam_data)
    cam.location = tuple(loc)
    cam.rotation_euler = _look_rotation(loc, target)
    made += [cam, cam_data]

    sun_data = bpy.data.lights.new("COUCH_preview_sun", "SUN")
    sun_data.energy = 3.5
    sun_data.angle = math.radians(12.0)
    sun = bpy.data.objects.new("COUCH_preview_sun", sun_data)
    side = loc - target
    side[2] = 0
    side /= max(np.linalg.norm(side), 1e-9)
    c, s = math.cos(math.radians(-50)), math.sin(math.radians(-50))
    light_from = np.array([side[0] * c - side[1] * s, side[0] * s + side[1] * c, 1.6])
    sun.rotation_euler = Vector(tuple(-light_from)).to_track_quat("-Z", "Y").to_euler()
    made += [sun, sun_data]

    floor_z = min(0.0, float(points[:, 2].min())) - 0.002
    size = 60.0
    mesh = bpy.data.meshes.new("COUCH_preview_floor")
    cx, cy = float(target[0]), float(target[1])
    mesh.from_pydata([(cx - size, cy - size, floor_z), (cx + size, cy - size, floor_z),
                      (cx + size, cy + size, floor_z), (cx - size, cy + size, floor_z)], [], [(0, 1, 2, 3)])
    mat = bpy.data.materials.new("COUCH_preview_floor")
    if not mat.node_tree:
        mat.use_nodes = True
    bsdf = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    bsdf.inputs["Base Color"].default_value = FLOOR_COLOR
    bsdf.inputs["Roughness"].default_value = 0.9
    mat.diffuse_color = FLOOR_COLOR   # what Workbench shows
    mesh.materials.append(mat)
    floor = bpy.data.objects.new("COUCH_preview_floor", mesh)
    made += [floor, mesh, mat]

    world = bpy.data.worlds.new("COUCH_preview_world")
    if not world.node_tree:
        world.use_nodes = True
    bg = next((n for n in world.node_tree.nodes if n.bl_idname == "ShaderNodeBackground"), None)
    if bg is not None:
        bg.inputs["Color"].default_value = (*SKY_COLOR, 1.0)
        bg.inputs["Strength"].default_value = 1.0
    world.color = SKY_COLOR
    made.append(world)

    for o in (cam, sun, floor):
        coll.objects.link(o)
    scene.camera = cam
    scene.world = world
    return coll, made


def _remove(made: list[bpy.types.ID]) -> None:
    kinds = {bpy.types.Object: bpy.data.objects, bpy.types.Camera: bpy.data.cameras,
             bpy.types.Light: bpy.data.lights, bpy.types.Mesh: bpy.data.meshes,
             bpy.types.Material: bpy.data.materials, bpy.types.World: bpy.data.worlds,
             bpy.types.Collection: bpy.data.collections}
    for idb in made:  # objects first (made lists each object before its data)
        for kind, coll in kinds.items():
            if isinstance(idb, kind):
                coll.remove(idb)
                break


def _configure_workbench(scene: bpy.types.Scene) -> None:
    """Solid shading at its cheapest that still reads: studio light, material colours, no AA."""
    scene.display.render_aa = "OFF"
    sh = scene.display.shading
    sh.light = "STUDIO"
    sh.color_type = "MATERIAL"
    sh.show_shadows = sh.show_cavity = sh.show_xray = sh.show_backface_culling = False
    sh.show_object_outline = False
    sh.show_specular_highlight = True


def _configure(scene: bpy.types.Scene, resolution: tuple[int, int], samples: int, engine: str = "CYCLES") -> None:
    r = scene.render
    r.engine = ENGINES[engine]
    r.resolution_x, r.resolution_y = int(resolution[0]), int(resolution[1])
    r.resolution_percentage = 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.film_transparent = False
    r.use_border = False
    r.use_compositing = False
    r.use_sequencer = False
    if engine == "WORKBENCH":
        _configure_workbench(scene)
        return
    c = scene.cycles
    c.device = "CPU"
    c.samples = max(1, int(samples))
    c.use_adaptive_sampling = False
    c.use_denoising = denoiser_available()
    if c.use_denoising:
        c.denoiser = "OPENIMAGEDENOISE"
    c.max_bounces, c.diffuse_bounces, c.glossy_bounces = 4, 2, 2
    c.transmission_bounces, c.transparent_max_bounces, c.volume_bounces = 2, 4, 0


def _png(scene: bpy.types.Scene) -> None:
    im = scene.render.image_settings
    im.media_type = "IMAGE"
    im.file_format = "PNG"
    im.color_mode = "RGB"
    im.color_depth = "8"


def _mp4(scene: bpy.types.Scene) -> None:
    im = scene.render.image_settings
    im.media_type = "VIDEO"
    im.file_format = "FFMPEG"
    ff = scene.render.ffmpeg
    ff.format = "MPEG4"
    ff.codec = "H264"
    ff.constant_rate_factor = "MEDIUM"
    ff.ffmpeg_preset = "REALTIME"
    ff.audio_codec = "NONE"


def _render(scene: bpy.types.Scene, **kwargs: Any) -> None:
    if scene == bpy.context.scene:
        bpy.ops.render.render(**kwargs)
    else:
        with bpy.context.temp_override(scene=scene):
            bpy.ops.render.render(scene=scene.name, **kwargs)


def render_preview(scene: bpy.types.Scene, filepath: str, *, objects: list[bpy.types.Object],
                   resolution: tuple[int, int] = (480, 360), samples: int = 16, animation: bool = False,
                   frame: int | None = None, frame_step: int = 1,
                   front: tuple[float, float] | None = None, engine: str = "CYCLES",
                   frame_range: tuple[int, int] | None = None) -> list[str]:
    """Render `objects` (e.g. the chair and the body's armature) with Cycles on the CPU (or with
    `engine="WORKBENCH"`: solid shading, `samples` unused) and return
    the written files: one PNG of `frame` (default the current frame); with `animation`, the
    scene's frame range every `frame_step` frames as an MP4 (`filepath` ending in .mp4) or a PNG
    sequence (`filepath` is the prefix). `front`: the world ground direction (x, y) the chair
    faces, the view is 3/4 from it (default: the first mesh object's -Y). `frame_range` (first,
    last) animates those frames instead of the scene's range. Scene settings are
    restored and no objects are left."""
    objects = [o for o in objects if o is not None]
    if not objects:
        raise ValueError("render_preview needs at least one object to frame")
    if engine not in ENGINES:
        raise ValueError(f"engine {engine!r} is not one of {', '.join(ENGINES)}")
    width, height = int(resolution[0]), int(resolution[1])
    if width < 2 or height < 2:
        raise ValueError(f"resolution {resolution} is too small")
    path = os.path.abspath(bpy.path.abspath(filepath))
    movie = animation and path.lower().endswith(".mp4")
    if movie and not ffmpeg_available():
        print(f"COUCH preview: this Blender build has no FFmpeg, so no MP4; writing a PNG sequence "
              f"{path[:-4]}_####.png instead")
        path, movie = path[:-4] + "_", False
    if animation and not movie and path.lower().endswith(".png"):
        path = path[:-4] + "_"   # a still's name asked for a sequence: name_0001.png, name_0002.png, ...
    if movie:
        width += width % 2   # H.264 (yuv420p) needs even sizes
        height += height % 2
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)

    made: list[bpy.types.ID] = []
    with _restored_settings(scene):
        try:
            if animation and frame_range is not None:
                scene.frame_start, scene.frame_end = int(frame_range[0]), int(frame_range[1])
            if animation:
                frames = list(range(scene.frame_start, scene.frame_end + 1, max(1, int(frame_step))))
            else:
                frames = [scene.frame_current if frame is None else int(frame)]
            probe = frames if len(frames) <= BOUND_FRAMES else [
                frames[int(round(i))] for i in np.linspace(0, len(frames) - 1, BOUND_FRAMES)]
            pts = []
            for f in probe:
                scene.frame_set(f)
                pts.append(bounds_points(objects, bpy.context.evaluated_depsgraph_get()))
            view = _front_direction(objects) if front is None else np.asarray(front, float)[:2]
            if np.linalg.norm(view) < 1e-9:
                raise ValueError(f"front {front} is not a direction")
            _, made = _temporary_rig(scene, np.concatenate(pts), view / np.linalg.norm(view), width / height)
            _configure(scene, (width, height), samples, engine)
            if not animation:
                if not path.lower().endswith(".png"):
                    path += ".png"
                _png(scene)
                scene.render.filepath = path
                scene.frame_set(frames[0])
                _render(scene, write_still=True)
                written = [path]
            else:
                scene.frame_step = max(1, int(frame_step))
                if movie:
                    _mp4(scene)
                    scene.render.filepath = path
                    produced = scene.render.frame_path(frame=scene.frame_start)
                    _render(scene, animation=True)
                    if os.path.abspath(produced) != path and os.path.exists(produced):
                        os.replace(produced, path)
                    written = [path]
                else:
                    _png(scene)
                    scene.render.filepath = path
                    _render(scene, animation=True)
                    written = [scene.render.frame_path(frame=f) for f in frames]
        finally:
            _remove(made)
    missing = [p for p in written if not os.path.exists(p)]
    if missing:
        raise RuntimeError(f"{engine.capitalize()} did not write {missing[0]}" + (f" and {len(missing) - 1} more"
                                                                  if len(missing) > 1 else ""))
    return written


def playblast(scene: bpy.types.Scene, filepath: str, *, objects: list[bpy.types.Object],
              resolution: tuple[int, int] = (480, 360), frame_step: int = 1,
              front: tuple[float, float] | None = None, frame_range: tuple[int, int] | None = None) -> list[str]:
    """A Workbench render of `frame_range` (default: the scene's; every `frame_step` frames): an MP4 for a
    `filepath` ending in .mp4 (where FFmpeg is built in), else a PNG sequence; as `render_preview`
    for everything else. Returns the files written."""
    return render_preview(scene, filepath, objects=objects, resolution=resolution, animation=True,
                          frame_step=frame_step, front=front, engine="WORKBENCH", frame_range=frame_range)
