"""Chair fields shared by the sensor and MeshField tests (built once per test session)."""

from __future__ import annotations

import pytest

from couch_addon.core.mesh_field import MeshField
from couch_addon.core.procedural_chairs import Chair, chair_by_id

CHAIR_IDS = ("train_000", "train_012", "train_024", "train_032")   # straight, armchair, sofa, stool


@pytest.fixture(scope="session")
def fields() -> dict[str, tuple[Chair, MeshField]]:
    out = {}
    for cid in CHAIR_IDS:
        chair = chair_by_id(cid)
        v, f, _ = chair.mesh()
        out[cid] = (chair, MeshField(v, f))
    return out


@pytest.fixture(scope="session")
def armchair(fields: dict[str, tuple[Chair, MeshField]]) -> tuple[Chair, MeshField]:
    return fields["train_012"]
