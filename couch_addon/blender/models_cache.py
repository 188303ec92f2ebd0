"""The networks, loaded once per model file, and chair fields, built once per chair shape.

`weights_path(context)` is the add-on preferences' weights file when set there (Edit >
Preferences > Add-ons > COUCH > Weights file), else the shipped `couch_addon/weights/couch_models.npz`.
`get_models(path)` loads a model file (`nets.load_models`) and keeps it while the file is unchanged
(same size and modification time), so Bake, Sample contacts and Heatmap pay the load once.
`get_field(vertices, faces)` keeps the last few chair `MeshField`s by the bytes of the canonical
mesh (building one costs 0.2-0.8 s for a simple chair, seconds for a dense one), and
`get_estimate(vertices, faces)` the chair estimates by the bytes of the world mesh (every
operator reads the chair; estimating it costs about 0.1 s, more for a dense mesh).

bpy-free apart from reading the preferences, so it also works when the add-on was registered by
calling `register()` directly (no preferences entry then: the shipped file is used).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from ..core.chair import ChairEstimate, estimate_chair
from ..core.mesh_field import MeshField
from ..core.nets import Models, load_models

ADDON_PACKAGE = __package__.rsplit(".", 1)[0]          # "couch_addon" or "bl_ext.<repo>.couch_chair_interactions"
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "couch_models.npz"
_FIELDS_KEPT = 4

_models: dict[Path, tuple[tuple[int, int], Models]] = {}
_fields: OrderedDict[str, MeshField] = OrderedDict()
_estimates: OrderedDict[str, ChairEstimate] = OrderedDict()


def preferences(context: Any) -> Any | None:
    """The add-on's preferences, or None when the add-on has no preferences entry."""
    addon = context.preferences.addons.get(ADDON_PACKAGE) if context is not None else None
    return getattr(addon, "preferences", None) if addon is not None else None


def weights_path(context: Any = None) -> Path:
    """The model file to use: the preferences' override when set, else the shipped file."""
    prefs = preferences(context)
    override = str(getattr(prefs, "weights_path", "") or "").strip()
    if override:
        import bpy  # only here: the rest of this module does not need Blender

        return Path(bpy.path.abspath(override)).expanduser()
    return DEFAULT_WEIGHTS


def get_models(path: str | Path | None = None) -> Models:
    """`nets.load_models(path)` (default: the shipped file), cached while the file is unchanged.
    Raises `nets.ModelFileError` with a message for the user."""
    p = Path(path) if path is not None else DEFAULT_WEIGHTS
    try:
        p = p.resolve()
        st = p.stat()
        stamp = (st.st_size, st.st_mtime_ns)
    except OSError:
        stamp = None
    hit = _models.get(p)
    if hit is not None and stamp is not None and hit[0] == stamp:
        return hit[1]
    models = load_models(p)  # raises ModelFileError for missing / corrupt files
    if stamp is not None:
        _models[p] = (stamp, models)
    return models


def get_field(vertices: np.ndarray, faces: np.ndarray) -> MeshField:
    """A MeshField of the mesh (in the frame the vertices are given in), reused for the same mesh."""
    v, f, key = _mesh_key(vertices, faces)
    hit = _fields.get(key)
    if hit is not None:
        _fields.move_to_end(key)
        return hit
    field = MeshField.for_mesh(v, f)
    _fields[key] = field
    while len(_fields) > _FIELDS_KEPT:
        _fields.popitem(last=False)
    return field


def _mesh_key(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    return v, f, hashlib.sha1(v.tobytes() + b"|" + f.tobytes()).hexdigest()


def get_estimate(vertices: np.ndarray, faces: np.ndarray) -> ChairEstimate:
    """`chair.estimate_chair` of the mesh, reused for the same mesh (the estimate is frozen and
    depends on nothing else). Raises `chair.ChairError` as estimate_chair does (not cached)."""
    v, f, key = _mesh_key(vertices, faces)
    hit = _estimates.get(key)
    if hit is not None:
        _estimates.move_to_end(key)
        return hit
    est = estimate_chair(v, f)
    _estimates[key] = est
    while len(_estimates) > _FIELDS_KEPT:
        _estimates.popitem(last=False)
    return est


def clear() -> None:
    """Forget every cached model, field and chair estimate (unregister calls this)."""
    _models.clear()
    _fields.clear()
    _estimates.clear()
