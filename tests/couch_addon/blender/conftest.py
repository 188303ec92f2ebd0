"""The registered add-on in an empty bpy scene, for the tests that drive its operators."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest


@pytest.fixture
def addon(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Any:
    """Register the add-on (user resources in a temp dir), yield `scene.couch`, then unregister
    it and drop any add-on preferences a test set."""
    bpy = pytest.importorskip("bpy")
    import couch_addon
    from couch_addon.blender import models_cache

    monkeypatch.setenv("BLENDER_USER_RESOURCES", str(tmp_path / "blender_user"))
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 30, 1.0   # the empty file plays at 24: tests count 30 fps frames
    couch_addon.register()
    yield bpy.context.scene.couch
    entry = bpy.context.preferences.addons.get(models_cache.ADDON_PACKAGE)
    if entry is not None:
        bpy.context.preferences.addons.remove(entry)
    couch_addon.unregister()
