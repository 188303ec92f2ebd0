"""The demo bake: a held-out procedural chair, the add-on's body, a start and ContactNet contacts,
all set up through the add-on's operators, baked, rendered and saved.

    from couch_addon.blender.demo_scene import bake_demo
    bake_demo("out/demo")     # couch_demo.blend, couch_demo_seated.png, couch_demo_heatmap.png

`build_demo_scene` starts from an empty scene (factory startup, add-ons kept), registers the add-on
when it is not yet (`couch_addon.register()`, or the installed extension's package), adds the chair
from `catalogue("heldout")` as a mesh object at a turned pose and runs Estimate chair, Add start
(3 m in front of the seat, facing it), Sample contacts (seed `seed`) and Create body. `bake_demo`
bakes `seconds` of motion (Bake), renders a Cycles still of a seated frame (Render preview) and,
optionally, the contact heatmap on the chair alone (Contact heatmap, then removed again so the
saved file holds the chair's own material), and saves ``couch_demo.blend``.
"""

from __future__ import annotations

import importlib
import math
import os
import time
from pathlib import Path
from typing import Any

import bpy
import numpy as np

from ..core.procedural_chairs import chair_by_id

DEMO_CHAIR = "heldout_003"                 # a held-out armchair: contacts on the armrests and the seat
DEMO_POSE = (0.4, 0.3, 0.0, math.radians(25.0))
CHAIR_NAME = "COUCH_demo_chair"
CHAIR_COLOUR = (0.36, 0.22, 0.12, 1.0)     # linear; a wooden brown


def ensure_registered() -> None:
    """Register the add-on (its settings and operators) unless it already is."""
    if hasattr(bpy.types.Scene, "couch") and hasattr(bpy.types, "COUCH_OT_bake"):
        return
    package = __package__.rsplit(".", 1)[0]      # couch_addon, or bl_ext.<repo>.couch_chair_interactions
    importlib.import_module(package).register()


def _chair_object(chair_id: str, pose: tuple[float, float, float, float]) -> bpy.types.Object:
    chair = chair_by_id(chair_id)
    v, f, _ = chair.mesh()
    me = bpy.data.meshes.new(CHAIR_NAME)
    me.from_pydata(v.tolist(), [], f.tolist())
    me.validate()
    mat = bpy.data.materials.new(f"{CHAIR_NAME}_wood")
    if not mat.node_tree:
        mat.use_nodes = True
    bsdf = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    bsdf.inputs["Base Color"].default_value = CHAIR_COLOUR
    bsdf.inputs["Roughness"].default_value = 0.55
    mat.diffuse_color = CHAIR_COLOUR
    me.materials.append(mat)
    obj = bpy.data.objects.new(CHAIR_NAME, me)
    bpy.context.scene.collection.objects.link(obj)
    obj.location = pose[:3]
    obj.rotation_euler = (0.0, 0.0, pose[3])
    obj["couch_chair_id"] = chair_id
    bpy.context.view_layer.update()
    return obj


def _op(name: str, **kwargs: Any) -> None:
    """Run bpy.ops.couch.<name>; raise with the operator's own report when it does not finish."""
    result = getattr(bpy.ops.couch, name)(**kwargs)
    if result != {"FINISHED"}:
        raise RuntimeError(f"bpy.ops.couch.{name} returned {result} (its report above says why)")


def build_demo_scene(seed: int = 0, chair_id: str = DEMO_CHAIR,
                     pose: tuple[float, float, float, float] = DEMO_POSE, contacts: bool = True) -> dict:
    """A fresh scene with the demo chair, the add-on's body, a start and sampled contacts (unless
    `contacts` is False: then nothing has loaded the networks or built the chair's field yet), made
    by the operators. Returns the objects and what each step took (seconds)."""
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    ensure_registered()
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 30, 1.0
    s = scene.couch
    timings: dict[str, float] = {}

    def step(name: str, op: str) -> None:
        t0 = time.perf_counter()
        _op(op)
        timings[name] = time.perf_counter() - t0

    s.chair = _chair_object(chair_id, pose)
    s.seed = int(seed)
    s.contact_sample = 0
    step("estimate_chair", "estimate_chair")
    step("add_start", "add_start")
    if contacts:
        step("sample_contacts", "sample_contacts")
    step("create_body", "create_body")
    used = [o for o, use in ((s.left_contact, s.use_left), (s.right_contact, s.use_right)) if use and o]
    return {"scene": scene, "chair": s.chair, "armature": s.armature, "start": s.start, "contacts": used,
            "chair_id": chair_id, "seed": int(seed), "timings": timings}


def seated_frame(arm: bpy.types.Object, first: int, last: int, step: int = 3) -> int:
    """A frame in the middle of the longest stretch where the pelvis is within 3 cm of its lowest
    point (seated), found by evaluating the baked armature every `step` frames."""
    scene = bpy.context.scene
    keep = scene.frame_current
    frames = list(range(first, last + 1, step))
    pelvis = arm.pose.bones.get("Pelvis") or arm.pose.bones[0]
    z = []
    for f in frames:
        scene.frame_set(f)
        z.append((arm.matrix_world @ pelvis.head).z)
    scene.frame_set(keep)
    low = np.asarray(z) < min(z) + 0.03
    best, run_start, best_span = frames[int(np.argmin(z))], None, 0
    for i, ok in enumerate(list(low) + [False]):
        if ok and run_start is None:
            run_start = i
        elif not ok and run_start is not None:
            if i - run_start > best_span:
                best_span, best = i - run_start, frames[(run_start + i - 1) // 2]
            run_start = None
    return int(best)


def bake_demo(out_dir: str | os.PathLike, *, seed: int = 0, chair_id: str = DEMO_CHAIR, seconds: float = 16.0,
              resolution: tuple[int, int] = (480, 360), samples: int = 16, heatmap: bool = True) -> dict:
    """Build the demo scene, bake `seconds` of motion, render a seated frame (and the contact
    heatmap), save ``couch_demo.blend`` in `out_dir`. Returns the paths, the seated frame and
    the timings (seconds) of every step."""
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    built = build_demo_scene(seed=seed, chair_id=chair_id)
    scene = built["scene"]
    s = scene.couch
    timings = dict(built["timings"])
    s.seconds = float(seconds)
    s.frame_start = 1
    t0 = time.perf_counter()
    _op("bake")
    timings["bake"] = time.perf_counter() - t0
    arm = s.armature
    first, last = int(s.frame_start), int(s.frame_start) + int(round(seconds * 30)) - 1
    scene.frame_start, scene.frame_end = first, last
    frame = seated_frame(arm, first, last)

    result: dict[str, Any] = {"seated_frame": frame, "frames": last - first + 1, "chair_id": chair_id, "seed": seed}
    scene.frame_set(frame)
    s.preview_path = str(out / "couch_demo_seated.png")
    s.preview_resolution = tuple(int(r) for r in resolution)
    s.preview_samples = int(samples)
    s.preview_animation = False
    t0 = time.perf_counter()
    _op("render_preview")
    timings["render_preview"] = time.perf_counter() - t0
    result["preview"] = s.preview_path

    if heatmap:
        from .preview import render_preview

        t0 = time.perf_counter()
        _op("heatmap")
        timings["heatmap"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        body = [o for o in arm.children_recursive if not o.hide_render]
        for o in body:  # the chair alone: the seated body would cover the seat
            o.hide_render = True
        try:
            result["heatmap"] = render_preview(scene, str(out / "couch_demo_heatmap.png"), objects=[s.chair],
                                               resolution=resolution, samples=samples)[0]
        finally:
            for o in body:
                o.hide_render = False
        timings["render_heatmap"] = time.perf_counter() - t0
        _op("heatmap", remove=True)

    scene.frame_set(frame)
    blend = out / "couch_demo.blend"
    t0 = time.perf_counter()
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), check_existing=False)
    timings["save"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_all
    result.update({"blend": str(blend), "timings": timings,
                   "action": arm.animation_data.action.name if arm.animation_data and arm.animation_data.action
                   else ""})
    return result
