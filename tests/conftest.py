"""Shared fixtures: a tiny model trained on a tiny capture, for tests that need networks whose
weights match this code's feature layout (the shipped model file may lag behind it)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_model_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """couch_models.npz of all three networks, trained one epoch on 8 synthesised sequences (~30 s)."""
    from model_export.data.synth.__main__ import synthesize
    from model_export.training.train import main as train_main

    root = tmp_path_factory.mktemp("tiny_model")
    capture, run = root / "capture", root / "run"
    synthesize(capture, 8, seed=3, workers=1, progress=False)
    assert train_main(["all", "--capture", str(capture), "--out", str(run), "--tiny", "--epochs", "1",
                       "--no-progress", "--limit", "8"]) == 0
    return run / "couch_models.npz"
