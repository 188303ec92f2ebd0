"""Cancelling a rollout through its progress callback (`core.cancel`): a blocking run stops at the
fraction a script asks for, a run on a worker thread stops when the UI thread cancels it, and an
uncancelled worker gives exactly the blocking result."""

from __future__ import annotations

import time

import numpy as np
import pytest

from couch_addon.core.cancel import Cancelled, Job, Worker
from couch_addon.core.rollout import make_scene, synthesize
from couch_addon.core.skeleton import yaw_of_direction
from tests.couch_addon.core.test_rollout import _start, chair_scene, models  # noqa: F401  (fixtures)


def _task(scene_fixture):  # noqa: ANN001, ANN202
    chair, field, body, pose, goal = scene_fixture
    start = _start(pose, (0.2, -2.5))
    return body, make_scene(field, pose, goal), start, float(yaw_of_direction(goal[:2] - start))


def test_a_script_cancels_a_blocking_synthesis_at_a_fraction(models, chair_scene) -> None:  # noqa: F811
    body, scene, start, yaw = _task(chair_scene)
    seen: list[float] = []
    job = Job(seen.append, should_cancel=lambda f: f >= 0.3)
    with pytest.raises(Cancelled):
        synthesize(models, body, scene, start, yaw, seconds=10.0, progress=job)
    # Progress comes once a second of motion: it stopped at the first call at 30 % (3 of 10 s).
    assert job.cancelled and seen == pytest.approx([0.1, 0.2, 0.3])


def test_a_worker_thread_is_cancelled_from_outside_and_otherwise_matches(models, chair_scene) -> None:  # noqa: F811
    body, scene, start, yaw = _task(chair_scene)

    def work(job: Job):  # noqa: ANN202
        return synthesize(models, body, scene, start, yaw, seconds=4.0, progress=job)

    t0 = time.perf_counter()
    full = work(Job())
    blocking = time.perf_counter() - t0
    w = Worker(work)
    assert w.wait(60.0) and w.error is None and w.job.fraction == 1.0
    assert np.array_equal(w.result.local_rot, full.local_rot) and np.array_equal(w.result.pelvis, full.pelvis)

    long = Worker(lambda job: synthesize(models, body, scene, start, yaw, seconds=40.0, progress=job))
    while long.job.calls == 0 and not long.done:
        time.sleep(0.005)
    t1 = time.perf_counter()
    long.job.cancel()                       # what Esc does in the modal bake
    assert long.wait(60.0)
    stopped = time.perf_counter() - t1
    assert isinstance(long.error, Cancelled) and long.result is None
    assert long.job.fraction < 0.1          # stopped at the next second of motion, not after 40 s
    print(f"4 s blocking {blocking:.2f} s; 40 s worker cancelled {stopped:.2f} s after the cancel")
    assert stopped < max(1.0, blocking)     # at most about a second of motion's work after Esc
