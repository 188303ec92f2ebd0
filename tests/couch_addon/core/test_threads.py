"""The add-on's numpy work runs on one BLAS thread whatever the host set, and gives the host its
setting back (Blender starts numpy with one OpenBLAS thread per core, whose idle threads spin)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from couch_addon.core import mesh_field_build, rollout
from couch_addon.core.batched_rollout import rollout_batch
from couch_addon.core.mesh_field import MeshField
from couch_addon.core.nets import load_models
from couch_addon.core.procedural_chairs import chair_by_id
from couch_addon.core.skeleton import make_body
from couch_addon.core.threads import blas_limit

SHIPPED = Path(__file__).resolve().parents[3] / "couch_addon" / "weights" / "couch_models.npz"


def _blas_threads() -> list[int]:
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_blas_limit_sets_one_thread_and_restores_the_hosts_setting() -> None:
    assert _blas_threads(), "numpy's BLAS is not visible to threadpoolctl"
    with threadpool_limits(limits=2, user_api="blas"):
        host = _blas_threads()
        with blas_limit():
            assert _blas_threads() == [1] * len(host)
        assert _blas_threads() == host


def test_the_field_build_and_the_rollout_run_on_one_blas_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: dict[str, list[int]] = {}

    def spy(name: str, fn: Any) -> Any:
        def wrapped(*args: Any, **kwargs: Any) -> Any:
            seen.setdefault(name, _blas_threads())
            return fn(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(mesh_field_build, "grid_distances", spy("field", mesh_field_build.grid_distances))
    monkeypatch.setattr(rollout, "plan_track", spy("rollout", rollout.plan_track))
    import couch_addon.core.batched_rollout as batched
    monkeypatch.setattr(batched, "plan_track", spy("rollout", batched.plan_track))
    models = load_models(SHIPPED)
    with threadpool_limits(limits=2, user_api="blas"):
        host = _blas_threads()
        v, f, _ = chair_by_id("heldout_003").mesh()
        field = MeshField(v, f)
        scene = rollout.make_scene(field, np.zeros(4), np.array([0.0, 0.05, 0.9]), np.full((2, 3), np.nan))
        rollout_batch(models, make_body(1.75), [scene], [np.array([0.0, -2.5])], np.pi, 3)
        assert _blas_threads() == host
    assert set(seen) == {"field", "rollout"}
    assert all(n == 1 for n in seen["field"] + seen["rollout"]), seen
