"""The Workbench playblast in the real bpy module: a few frames of a baked take to PNGs and an MP4,
from the preview camera, fast, with the scene left as it was."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from matplotlib.image import imread  # noqa: E402

from couch_addon.blender import operators as ops  # noqa: E402
from couch_addon.blender import preview  # noqa: E402
from tests.couch_addon.blender.test_addon_errors import _call, expect_error  # noqa: E402
from tests.couch_addon.blender.test_preview import data_counts, settings  # noqa: E402
from tests.couch_addon.blender.test_studio import ready_scene  # noqa: E402

pytestmark = pytest.mark.usefixtures("addon")


def test_playblast_writes_the_take_fast_and_restores_the_scene(addon: Any, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    s = addon
    ready_scene(s, seconds=2.0)
    assert bpy.ops.couch.bake() == {"FINISHED"}
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 250     # the take (frames 1-60) is what plays, not the scene range
    scene.frame_set(7)
    engine = scene.render.engine
    before, counts = settings(scene), data_counts()
    engines = []
    configure = preview._configure
    monkeypatch.setattr(preview, "_configure", lambda sc, *a: engines.append(a[-1]) or configure(sc, *a))
    s.playblast_path, s.playblast_step, s.preview_resolution = str(tmp_path / "take_"), 11, (160, 120)
    t0 = time.perf_counter()
    result, reports = _call(ops.COUCH_OT_playblast)
    seconds = time.perf_counter() - t0
    assert result == {"FINISHED"}, reports
    frames = [tmp_path / f"take_{f:04d}.png" for f in range(1, 61, 11)]
    assert all(p.exists() for p in frames) and engines == ["WORKBENCH"]
    assert "Playblast of 6 frames (1-60)" in reports[0][1], reports
    first, last = imread(frames[0])[..., :3], imread(frames[-1])[..., :3]
    assert first.shape == (120, 160, 3) and first.std() > 0.03       # not blank
    assert np.abs(first - last).sum(-1).max() > 0.3                  # the body moved
    assert settings(scene) == before and data_counts() == counts and scene.render.engine == engine
    assert seconds < 30, seconds                                     # seconds, not minutes (with the framing)

    if preview.ffmpeg_available():
        s.playblast_path, s.playblast_step = str(tmp_path / "take.mp4"), 20
        result, reports = _call(ops.COUCH_OT_playblast)
        assert result == {"FINISHED"}, reports
        data = (tmp_path / "take.mp4").read_bytes()
        assert len(data) > 500 and data[4:8] == b"ftyp"
        assert settings(scene) == before and data_counts() == counts
    s.playblast_path = " "
    expect_error(ops.COUCH_OT_playblast, "No playblast file")
