"""Chair meshes from files, for the importers: the capture set's chair .npz or a Wavefront .obj.

`import_captures` reads sidecar chairs and `couch_release` the scanned object templates with it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class MeshFileError(ValueError):
    """A mesh file that holds no triangles."""


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of a chair mesh: the capture set's chair .npz or a Wavefront .obj."""
    if path.suffix.lower() == ".npz":
        with np.load(path, allow_pickle=False) as d:
            return np.asarray(d["vertices"], np.float64), np.asarray(d["faces"], np.int64)
    verts, faces = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            verts.append([float(x) for x in parts[1:4]])
        elif parts[0] == "f":
            idx = [int(p.split("/")[0]) for p in parts[1:]]
            idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
            faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    if not verts or not faces:
        raise MeshFileError(f"chair mesh {path} has no triangles")
    return np.array(verts), np.array(faces, np.int64)
