"""Random sequences of the add-on's operators with undo and redo in the real bpy module: nothing
crashes, a failed operator changes nothing, undo gives back exactly the state before the step, redo
exactly the state after it, and no stray data-blocks (without users) are left."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from tests.couch_addon.blender.test_addon import chair_object  # noqa: E402

pytestmark = pytest.mark.usefixtures("addon")
_DATA = ("objects", "meshes", "armatures", "actions", "materials", "images", "collections", "cameras", "lights",
         "worlds", "node_groups", "textures")


def state() -> dict[str, Any]:
    """What the operators can change, as plain values (ID references by name: undo replaces them)."""
    out: dict[str, Any] = {k: sorted(i.name for i in getattr(bpy.data, k)) for k in _DATA}
    out["objects_"] = {o.name: (tuple(round(x, 6) for row in o.matrix_world for x in row), sorted(o.keys()),
                                o.parent.name if o.parent else None,
                                sorted(c.name for c in o.users_collection))
                       for o in bpy.data.objects}
    out["meshes_"] = {m.name: (len(m.vertices), sorted(a.name for a in m.attributes), len(m.uv_layers),
                               [x.name if x else None for x in m.materials]) for m in bpy.data.meshes}
    out["actions_"] = {a.name: (a.use_fake_user, tuple(a.frame_range)) for a in bpy.data.actions}
    s = bpy.context.scene.couch
    settings: dict[str, Any] = {}
    for p in s.bl_rna.properties:
        if p.identifier == "rna_type":
            continue
        v = getattr(s, p.identifier)
        if p.type == "COLLECTION":
            v = [(it.joint, it.bone) for it in v]
        elif isinstance(v, bpy.types.ID):
            v = v.name
        elif getattr(p, "is_array", False):
            v = tuple(v)
        settings[p.identifier] = v
    out["settings"] = settings
    arm = s.armature
    out["playing"] = (arm.animation_data.action.name if arm is not None and arm.animation_data
                      and arm.animation_data.action else None)
    scene = bpy.context.scene
    out["frames"] = (scene.frame_start, scene.frame_end, scene.frame_current)
    return out


def stray() -> list[str]:
    """Data-blocks nobody uses (a take or a replaced action keeps a fake user on purpose)."""
    out = []
    for k in _DATA:
        for idb in getattr(bpy.data, k):
            if idb.users == 0 and not (k == "images" and idb.name == "Render Result"):
                out.append(f"{k}:{idb.name}")
    return out


def _run(name: str, tmp_path: Path, rng: np.random.Generator) -> str:
    """One operator through bpy.ops with an undo step: 'ok', or 'cancelled' (an ERROR report)."""
    s = bpy.context.scene.couch
    kwargs: dict[str, Any] = {}
    if name == "heatmap":
        kwargs = {"remove": bool(rng.integers(2))}
    elif name == "use_take":
        names = [a.name for a in bpy.data.actions] + ["Nope"]
        kwargs = {"action": names[int(rng.integers(len(names)))]}
    elif name == "playblast":
        s.playblast_path = str(tmp_path / "pb_")
    try:
        result = getattr(bpy.ops.couch, name)("EXEC_DEFAULT", True, **kwargs)
    except RuntimeError as e:
        assert "failed unexpectedly" not in str(e), (name, e)      # bad input, not a bug
        return "cancelled"
    assert result in ({"FINISHED"}, {"CANCELLED"}), (name, result)
    return "ok" if result == {"FINISHED"} else "cancelled"


OPERATORS = ("estimate_chair", "flip_front", "add_start", "add_contacts", "snap_contacts", "sample_contacts",
             "create_body", "bake", "bake", "bake", "bake_variants", "heatmap", "heatmap", "use_take", "use_take",
             "auto_map", "playblast")


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_operator_sequences_with_undo_and_redo(addon: Any, tmp_path: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    s = addon
    s.chair = chair_object(4)
    s.seconds, s.heatmap_samples, s.variant_count = 1.0, 8, 2
    s.playblast_step, s.preview_resolution = 50, (32, 24)
    bpy.context.scene.frame_start, bpy.context.scene.frame_end = 1, 30
    if seed % 2:     # half the runs start ready to bake, the others must get there
        assert bpy.ops.couch.add_start() == {"FINISHED"}
    bpy.ops.ed.undo_push(message="start")
    history = [state()]      # the states undo can go back to, the last one being now
    redo: list[dict[str, Any]] = []
    log = []
    for _ in range(30):
        roll = rng.random()
        if roll < 0.2 and len(history) > 1:
            assert bpy.ops.ed.undo() == {"FINISHED"}
            redo.append(history.pop())
            log.append("undo")
        elif roll < 0.3 and redo:
            assert bpy.ops.ed.redo() == {"FINISHED"}
            history.append(redo.pop())
            log.append("redo")
        else:
            name = OPERATORS[int(rng.integers(len(OPERATORS)))]
            before = state()
            outcome = _run(name, tmp_path, rng)
            log.append(f"{name}:{outcome}")
            if outcome == "ok":
                history.append(state())
                redo.clear()
            else:
                assert state() == before, log            # a cancelled operator changed nothing
        now = state()
        assert now == history[-1], log                   # undo/redo land exactly on the recorded state
        assert not stray(), (log, stray())
        assert not any(c.name.startswith("COUCH_preview") for c in bpy.data.collections), log
    assert sum(e.endswith(":ok") for e in log) >= 5 and "undo" in log, log
