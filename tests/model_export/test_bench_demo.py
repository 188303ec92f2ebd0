"""The benchmark prints its numbers, and the demo bake makes a .blend with a seated body and its pictures."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def run(args: list[str], tmp_path: Path, timeout: float = 300) -> str:
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "blender_user"))
    proc = subprocess.run([sys.executable, "-m", *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def test_bench_prints_positive_numbers(tmp_path: Path) -> None:
    pytest.importorskip("bpy")
    out = run(["model_export.evaluation.bench", "--seconds", "2", "--repeats", "1", "--frames", "100", "--blender"],
              tmp_path)
    values = dict(re.findall(r"^(\w+): (\S+)$", out, re.M))
    for name in ("rollout_fps", "rollout_16s_seconds", "field_build_seconds", "nets_fps", "posenet_fps",
                 "controlnet_fps", "bake_16s_seconds", "bake_16s_cold_seconds"):
        assert name in values, out
        assert float(values[name]) > 0, (name, values[name])
    assert values["bake_path"] in ("operators", "direct")


def test_demo_bakes_a_seated_body_into_a_blend(tmp_path: Path) -> None:
    bpy = pytest.importorskip("bpy")
    out_dir = tmp_path / "demo"
    out = run(["model_export.demo", "--bake-only", "--out", str(out_dir), "--bake-seconds", "10",
               "--resolution", "96", "72", "--samples", "2"], tmp_path)
    blend, seated, heat = out_dir / "couch_demo.blend", out_dir / "couch_demo_seated.png", \
        out_dir / "couch_demo_heatmap.png"
    for p in (blend, seated, heat):
        assert p.exists() and str(p) in out, (p, out)
    from matplotlib.image import imread

    for png in (seated, heat):
        img = imread(png)[..., :3]
        assert img.shape == (72, 96, 3) and img.std() > 0.03

    # The saved scene: the chair (its own material back, no heatmap left), the start, the contacts
    # and the body, keyed for 300 frames; at the seated frame the pelvis is far below standing.
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    try:
        scene = bpy.context.scene
        chair = bpy.data.objects["COUCH_demo_chair"]
        assert [s.material.name for s in chair.material_slots] == ["COUCH_demo_chair_wood"]
        assert "COUCH_heat" not in chair.data.color_attributes and "couch_heatmap" not in chair.keys()
        assert not any(m.name.startswith("COUCH_heat") for m in bpy.data.materials)
        assert "COUCH_start" in bpy.data.objects
        arm = next(o for o in scene.objects if o.type == "ARMATURE")
        assert any(c.type == "MESH" for c in arm.children)
        action = arm.animation_data.action
        assert action is not None and (scene.frame_start, scene.frame_end) == (1, 300)
        frame = int(re.search(r"seated frame (\d+)", out).group(1))
        assert scene.frame_current == frame

        def pelvis_z(f: int) -> float:
            scene.frame_set(f)
            return float((arm.matrix_world @ arm.pose.bones["Pelvis"].head).z)

        assert pelvis_z(frame) < pelvis_z(1) - 0.25
        seat = np.array(chair.matrix_world.translation)[:2]
        scene.frame_set(frame)
        assert np.linalg.norm(np.array(arm.matrix_world @ arm.pose.bones["Pelvis"].head)[:2] - seat) < 0.6
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)
