"""Cancelling a long bake in the real bpy module: through execute() (a script's `cancel_check`, the
path scripts and background mode use), through INVOKE_DEFAULT (no window: the same blocking path)
and through the modal path's own code (a worker thread, Esc, timer ticks) driven by hand, since the
bpy module runs no modal handlers. A cancelled bake leaves the scene exactly as it was."""

from __future__ import annotations

import time
from types import SimpleNamespace
from typing import Any

import pytest

bpy = pytest.importorskip("bpy")

from couch_addon.blender import operators as ops  # noqa: E402
from couch_addon.core.cancel import Worker  # noqa: E402
from tests.couch_addon.blender.test_addon_errors import _call, _snapshot  # noqa: E402
from tests.couch_addon.blender.test_studio import ready_scene  # noqa: E402

pytestmark = pytest.mark.usefixtures("addon")


def test_a_script_cancels_the_blocking_bake_and_nothing_changes(monkeypatch: pytest.MonkeyPatch) -> None:
    s = bpy.context.scene.couch
    ready_scene(s, seconds=8.0)
    before = _snapshot()
    seen: list[float] = []
    monkeypatch.setattr(ops, "cancel_check", lambda f: seen.append(f) or f >= 0.5)
    result, reports = _call(ops.COUCH_OT_bake)
    assert result == {"CANCELLED"} and reports == [({"WARNING"}, "Bake cancelled; nothing was changed")], reports
    assert seen[-1] == pytest.approx(0.5) and len(seen) == 4     # once per second of motion, stopped at 4 of 8 s
    assert _snapshot() == before
    assert bpy.ops.couch.bake() == {"CANCELLED"} and _snapshot() == before     # and through bpy.ops
    monkeypatch.setattr(ops, "cancel_check", None)
    assert bpy.ops.couch.bake("INVOKE_DEFAULT") == {"FINISHED"}     # no window: the blocking path bakes
    assert s.armature is not None and s.armature.animation_data.action is not None


class _Context:
    """bpy.context with a window manager whose timer calls are recorded (the bpy module has no window)."""

    def __init__(self) -> None:
        self.timers_removed = 0
        self.shown: list[float] = []      # the fractions modal() put on the progress bar
        self.window_manager = SimpleNamespace(event_timer_remove=lambda _t: self._removed())

    def _removed(self) -> None:
        self.timers_removed += 1

    def __getattr__(self, name: str) -> Any:
        return getattr(bpy.context, name)


class _Shown:
    """A progress bar that also records what it was shown."""

    def __init__(self, bar: Any, shown: list[float]) -> None:
        self.bar, self.shown = bar, shown

    def __call__(self, fraction: float) -> None:
        self.shown.append(fraction)
        self.bar(fraction)

    def __exit__(self, *args: object) -> None:
        self.bar.__exit__(*args)


def _modal_bake(esc_after_ticks: int | None, op_class: type = ops.COUCH_OT_bake, **props: Any
                ) -> tuple[set[str], list[tuple[set[str], str]], int, _Context]:
    """Run `op_class`'s invoke-time set-up and modal() on a stand-in operator (with `props`): timer
    ticks every 20 ms, Esc pressed after `esc_after_ticks` ticks (None: never), until modal() ends."""
    reports: list[tuple[set[str], str]] = []
    op = SimpleNamespace(report=lambda kind, text: reports.append((kind, text)), bl_label=op_class.bl_label, **props)
    op.fail = lambda message: ops._Operator.fail(op, message)
    op.apply = lambda *a: op_class.apply(op, *a)
    op._stop = lambda c: op_class._stop(op, c)
    context = _Context()
    op._t0 = time.perf_counter()
    op._inputs = op_class.read(op, bpy.context)
    op._worker, op._timer = Worker(op._inputs.synthesise), object()
    op._progress = _Shown(ops._Progress(bpy.context, op_class.progress_text(op, op._inputs)).__enter__(), context.shown)
    ticks = 0
    while True:
        if esc_after_ticks is not None and ticks == esc_after_ticks:
            assert op_class.modal(op, context, SimpleNamespace(type="ESC", value="PRESS")) == {"RUNNING_MODAL"}
        assert op_class.modal(op, context, SimpleNamespace(type="MOUSEMOVE", value="NOTHING")) == {"PASS_THROUGH"}
        result = op_class.modal(op, context, SimpleNamespace(type="TIMER", value="NOTHING"))
        if result != {"RUNNING_MODAL"}:
            return result, reports, ticks, context
        ticks += 1
        time.sleep(0.02)


def test_the_modal_bake_cancels_on_esc_and_otherwise_bakes() -> None:
    s = bpy.context.scene.couch
    ready_scene(s, seconds=30.0)
    before = _snapshot()
    t0 = time.perf_counter()
    result, reports, ticks, context = _modal_bake(esc_after_ticks=2)
    cancelled_in = time.perf_counter() - t0
    assert result == {"CANCELLED"} and reports == [({"WARNING"}, "Bake cancelled; nothing was changed")], reports
    assert context.timers_removed == 1 and _snapshot() == before
    s.seconds = 4.0
    t0 = time.perf_counter()
    result, reports, ticks, context = _modal_bake(esc_after_ticks=None)
    print(f"modal bake: 30 s clip cancelled after {cancelled_in:.2f} s; 4 s clip baked in "
          f"{time.perf_counter() - t0:.2f} s over {ticks} timer ticks")
    assert result == {"FINISHED"} and reports[0][1].startswith("Baked 120 frames"), reports
    assert ticks >= 1 and context.timers_removed == 1
    assert s.armature is not None and [a.name for a in bpy.data.actions] == [s.armature.animation_data.action.name]


def test_a_script_cancels_bake_variants_and_nothing_changes(monkeypatch: pytest.MonkeyPatch) -> None:
    """Bake variants takes the same `cancel_check`: the batched rollout stops at the fraction asked
    for, no take, body, image or sheet file is made, and without the check it bakes."""
    s = bpy.context.scene.couch
    ready_scene(s, seconds=6.0)
    s.variant_count = 2
    before = _snapshot()
    seen: list[float] = []
    monkeypatch.setattr(ops, "cancel_check", lambda f: seen.append(f) or f >= 0.5)
    result, reports = _call(ops.COUCH_OT_bake_variants, count=0)
    assert result == {"CANCELLED"} and reports == [
        ({"WARNING"}, "Bake variants cancelled; nothing was changed")], reports
    assert seen[-1] == pytest.approx(0.5) and len(seen) == 3     # once per second of motion, stopped at 3 of 6 s
    assert _snapshot() == before and ops.VARIANT_SHEET not in bpy.data.images
    assert bpy.ops.couch.bake_variants() == {"CANCELLED"} and _snapshot() == before     # and through bpy.ops
    monkeypatch.setattr(ops, "cancel_check", None)
    assert bpy.ops.couch.bake_variants() == {"FINISHED"}
    assert len([a for a in bpy.data.actions if a.name.startswith("COUCH_")]) == 2


def test_modal_bake_variants_cancels_on_esc_and_otherwise_bakes() -> None:
    """Bake variants from the panel takes the same modal path: the batched rollout on a worker, Esc
    stops it (no take, body, image or sheet file: the scene as it was), and without Esc it keys every
    variant as a take and draws the contact sheet, with the worker's progress shown meanwhile."""
    s = bpy.context.scene.couch
    ready_scene(s, seconds=30.0)
    s.variant_count = 2
    before = _snapshot()
    t0 = time.perf_counter()
    result, reports, ticks, context = _modal_bake(2, ops.COUCH_OT_bake_variants, count=0)
    cancelled_in = time.perf_counter() - t0
    assert result == {"CANCELLED"} and reports == [
        ({"WARNING"}, "Bake variants cancelled; nothing was changed")], reports
    assert context.timers_removed == 1 and _snapshot() == before and ops.VARIANT_SHEET not in bpy.data.images
    assert context.shown and max(context.shown) < 0.5, context.shown     # stopped early in the 30 s rollout
    s.seconds = 4.0
    t0 = time.perf_counter()
    result, reports, ticks, context = _modal_bake(None, ops.COUCH_OT_bake_variants, count=0)
    print(f"modal bake variants: 2 x 30 s cancelled after {cancelled_in:.2f} s; 2 x 4 s baked in "
          f"{time.perf_counter() - t0:.2f} s over {ticks} timer ticks")
    assert result == {"FINISHED"} and reports[0][1].startswith("Baked 2 takes"), reports
    assert ticks >= 1 and context.timers_removed == 1
    assert context.shown == sorted(context.shown) and any(0.0 < f < 1.0 for f in context.shown), context.shown
    takes = sorted(a.name for a in bpy.data.actions if a.name.startswith("COUCH_"))
    assert len(takes) == 2 and s.armature.animation_data.action.name == takes[0], takes
    assert ops.VARIANT_SHEET in bpy.data.images
