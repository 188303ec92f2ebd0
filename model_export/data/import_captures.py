"""Turn a folder of real takes (BVH, AMASS-style npz) into capture files of the synthetic set's schema.

    python -m model_export.data.import_captures SRC_DIR --out DIR [--name-map maps.json] [--height 1.7]

Each take is retargeted onto the SMPL body (`model_export.data.retarget`, `model_export.data.amass`), gets a
chair (a sidecar ``<take>.chair.json`` {"mesh": "chair.obj" or ".npz", "pose": [x, y, z, yaw]},
else one fitted to the seated pose by `model_export.data.fit_chair`) and is labelled by
`couch_addon.core.labels.auto_labels`, the same code that checks the synthetic labels. Takes are
rejected, with the reason in the report, when they cannot be read or retargeted, are shorter than
a second, or have no sit. ``report.json`` and the printed summary say how many sits were found,
how many contacts per hand, and what was rejected and why.
"""

from __future__ import annotations

import argparse
import json
import sys
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from couch_addon.core.labels import auto_labels
from couch_addon.core.procedural_chairs import world_to_chair
from model_export.data.amass import AmassError, load_amass
from model_export.data.bvh import BvhError
from model_export.data.capture_format import FPS, save_sequence, write_index, write_npz
from model_export.data.couch_release import CouchReleaseError, is_couch_sequence, load_couch_sequence
from model_export.data.fit_chair import chair_distance_fn, fit_chair, mesh_distance_fn, seated_frames
from model_export.data.mesh_file import MeshFileError, read_mesh
from model_export.data.retarget import Retargeted, RetargetError, load_name_maps, retarget_bvh

MIN_SECONDS = 1.0
ARMREST_ABOVE_SEAT = 0.10  # m: a palm contact this far above the seat is on an armrest


class TakeRejected(ValueError):
    """A take that is not imported, with the reason for the report."""


def load_take(path: Path, name_map: Path | None, height: float, objects_dir: Path | None = None,
              allow_pickle: bool = False) -> tuple[Retargeted, tuple[np.ndarray, np.ndarray] | None]:
    """A BVH, AMASS npz or COUCH-layout sequence folder on the SMPL body at 30 fps, and the chair
    mesh in world coordinates when the take comes with one (COUCH objects)."""
    try:
        if path.is_dir():
            return load_couch_sequence(path, objects_dir, height, allow_pickle)
        if path.suffix.lower() == ".bvh":
            return retarget_bvh(path, name_map), None
        return load_amass(path, height=height), None
    except (BvhError, RetargetError, AmassError, CouchReleaseError, OSError, KeyError, ValueError,
            zipfile.BadZipFile) as exc:
        raise TakeRejected(f"cannot read: {exc}") from exc


def contact_type_of(points: np.ndarray, mask: np.ndarray, seat_top: float) -> str:
    """The schema's contact type from where each hand's contact is (armrest when well above the seat)."""
    kinds = ["armrest" if m and p[2] > seat_top + ARMREST_ABOVE_SEAT else ("seat" if m else None)
             for p, m in zip(points, mask, strict=True)]
    if kinds[0] is None and kinds[1] is None:
        return "none"
    if kinds[0] and kinds[1]:
        return "both_armrests" if kinds[0] == kinds[1] == "armrest" else "both_seat"
    side = "left" if kinds[0] else "right"
    return f"{side}_{kinds[0] or kinds[1]}"


def import_take(path: Path, index: int, name_map: Path | None = None, height: float = 1.70,
                family: str = "straight", objects_dir: Path | None = None, allow_pickle: bool = False,
                ) -> tuple[dict[str, Any], dict[str, Any], dict[str, np.ndarray]]:
    """(capture dict, summary, chair mesh arrays) of one take; raises TakeRejected."""
    take, world_mesh = load_take(path, name_map, height, objects_dir, allow_pickle)
    t = len(take.joints)
    if t < MIN_SECONDS * FPS:
        raise TakeRejected(f"too short ({t} frames at {FPS} fps, need {MIN_SECONDS:g} s)")
    first = auto_labels(take.joints, FPS, take.height)
    if not first["sits"]:
        raise TakeRejected("no sit found (the pelvis never drops to a seated height and stays there)")
    sidecar = path.with_name(path.stem + ".chair.json")
    if world_mesh is not None:  # a scanned chair placed in the take's world (COUCH release)
        verts, faces = world_mesh
        pose = np.zeros(4)
        dist = mesh_distance_fn(verts, faces, pose)
        chair_id, chair_family = f"scan_{path.name}", "scanned"
        labels_ = np.zeros(len(faces), np.int8)
        seat_top = float(np.median(take.joints[seated_frames(first["sits"], t), 0, 2])) - 0.085 * take.height
    elif sidecar.is_file():
        doc = json.loads(sidecar.read_text())
        mesh_path = (sidecar.parent / doc["mesh"]).resolve()
        try:
            verts, faces = read_mesh(mesh_path)
        except MeshFileError as exc:
            raise TakeRejected(str(exc)) from exc
        pose = np.asarray(doc.get("pose", [0, 0, 0, 0]), dtype=np.float64)
        dist = mesh_distance_fn(verts, faces, pose)
        chair_id, chair_family = mesh_path.stem, str(doc.get("family", "user"))
        labels_ = np.zeros(len(faces), np.int8)
        seat_top = float(np.median(take.joints[seated_frames(first["sits"], t), 0, 2])) - 0.085 * take.height
    else:
        try:
            chair, pose, _ = fit_chair(take.joints, take.height, first["sits"], family, f"fit_{path.stem}")
        except ValueError as exc:
            raise TakeRejected(f"no chair fits: {exc}") from exc
        dist = chair_distance_fn(chair, pose)
        verts, faces, labels_ = chair.mesh()
        chair_id, chair_family, seat_top = chair.chair_id, chair.spec.family, chair.seat_top
    lab = auto_labels(take.joints, FPS, take.height, distance_fn=dist)
    sits = lab["sits"]
    seated = seated_frames(sits, t)
    pts = np.full((2, 3), np.nan)
    for side in range(2):
        holds = lab["hand_holds"][side]
        if holds:
            a, b = int(holds[0][1]), int(min(holds[0][2], t - 1))
            pts[side] = np.median(take.joints[a:max(b, a + 1), 22 + side], axis=0)
    mask = np.isfinite(pts[:, 0])
    ev = lab["events"]
    names = sorted(ev, key=lambda k: (ev[k], k))
    sit_target = np.median(take.joints[seated, 0], axis=0) if seated.any() else take.joints[sits[0]["seated"], 0]
    start_xy = world_to_chair(take.joints[0, 0], pose)[:2]
    seq = {
        "fps": np.int32(FPS), "sequence_id": f"seq_{index:05d}", "subject_id": np.int32(-1),
        "subject_height": np.float32(take.height), "rest_offsets": take.offsets.astype(np.float32),
        "chair_id": chair_id, "chair_family": chair_family, "chair_pose": pose.astype(np.float64),
        "local_rot": take.local_rot.astype(np.float32), "root_pos": take.root_pos.astype(np.float32),
        "joints": take.joints.astype(np.float32), "action": lab["action"], "phase": lab["phase"],
        "hand_phase": lab["hand_phase"], "contact_labels": lab["contact_labels"],
        "contact_points": pts.astype(np.float32), "contact_mask": mask,
        "contact_type": contact_type_of(pts, mask, seat_top), "sit_target": sit_target.astype(np.float32),
        "style": "idle", "stands_up": np.bool_(sits[0]["stood"] >= 0), "event_names": np.array(names),
        "event_frames": np.array([ev[k] for k in names], dtype=np.int32), "seed": np.int64(0),
        "start_xy_chair": start_xy.astype(np.float32),
    }
    hand_counts = [len(h) for h in lab["hand_holds"]]
    summary = {"source": path.name, "frames": t, "sits": len(sits), "hand_contacts": hand_counts,
               "chair": "scanned" if world_mesh is not None else ("given" if sidecar.is_file() else "fitted"),
               "height_m": round(take.height, 3), **take.info}
    mesh = {"vertices": verts.astype(np.float32), "faces": faces.astype(np.int32),
            "face_labels": labels_.astype(np.int8)}
    return seq, summary, mesh


def import_folder(src: str | Path, out: str | Path, name_map: str | Path | None = None, height: float = 1.70,
                  family: str = "straight", objects_dir: str | Path | None = None,
                  allow_pickle: bool = False) -> dict[str, Any]:
    """Import every .bvh / .npz in `src` into a capture folder `out`; returns the report."""
    src, out = Path(src), Path(out)
    if name_map is not None:
        load_name_maps(name_map)  # fail early on a bad map file
    # Chair meshes named by sidecars are not takes.
    meshes = set()
    for side in src.glob("*.chair.json"):
        try:
            meshes.add((side.parent / json.loads(side.read_text())["mesh"]).resolve())
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise TakeRejected(f"{side}: a chair sidecar holds {{'mesh': file, 'pose': [x, y, z, yaw]}} "
                               f"({exc})") from exc
    files = sorted(p for p in src.iterdir()
                   if (p.suffix.lower() in (".bvh", ".npz") and p.is_file() and p.resolve() not in meshes)
                   or is_couch_sequence(p))
    out.mkdir(parents=True, exist_ok=True)
    (out / "chairs").mkdir(exist_ok=True)
    entries, imported, rejected = [], [], []
    for path in files:
        try:
            seq, summary, mesh = import_take(path, len(entries), Path(name_map) if name_map else None, height, family,
                                             Path(objects_dir) if objects_dir else None, allow_pickle)
        except TakeRejected as exc:
            rejected.append({"source": path.name, "reason": str(exc)})
            continue
        name = f"{seq['sequence_id']}.npz"
        save_sequence(out / name, seq)
        write_npz(out / "chairs" / f"{seq['chair_id']}.npz", mesh)
        sx = seq["start_xy_chair"]
        entries.append({
            "sequence_id": seq["sequence_id"], "file": name, "frames": summary["frames"], "subject_id": -1,
            "chair_id": seq["chair_id"], "chair_family": seq["chair_family"], "contact_type": seq["contact_type"],
            "style": seq["style"], "stands_up": bool(seq["stands_up"]), "source": path.name,
            "start_angle_deg": round(float(np.degrees(np.arctan2(sx[0], -sx[1]))), 1),
            "start_distance_m": round(float(np.linalg.norm(sx)), 3),
        })
        imported.append({"sequence_id": seq["sequence_id"], **summary})
    write_index(out, entries, {"seed": 0, "generator": "model_export.data.import_captures", "source_dir": str(src)})
    report = {
        "source_dir": str(src), "takes": len(files), "imported": len(imported), "rejected": rejected,
        "sits": sum(i["sits"] for i in imported),
        "hand_contacts": {"left": sum(i["hand_contacts"][0] for i in imported),
                          "right": sum(i["hand_contacts"][1] for i in imported)},
        "sequences": imported,
    }
    (out / "report.json").write_text(json.dumps(report, indent=1, sort_keys=True) + "\n")
    return report


def format_report(report: dict[str, Any]) -> str:
    lines = [f"{report['source_dir']}: {report['takes']} takes, {report['imported']} imported, "
             f"{len(report['rejected'])} rejected; {report['sits']} sits, hand contacts "
             f"left {report['hand_contacts']['left']}, right {report['hand_contacts']['right']}"]
    for s in report["sequences"]:
        lines.append(f"  {s['sequence_id']} <- {s['source']}: {s['frames']} frames, {s['sits']} sits, "
                     f"hands {s['hand_contacts'][0]}/{s['hand_contacts'][1]}, chair {s['chair']}, "
                     f"height {s['height_m']} m" + (f", map {s['name_map']}, unit {s['unit']}, up {s['up']}"
                                                    if "name_map" in s else ""))
    for r in report["rejected"]:
        lines.append(f"  rejected {r['source']}: {r['reason']}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.data.import_captures",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path, help="folder of .bvh / AMASS-style .npz takes and COUCH-layout sequence folders")
    ap.add_argument("--out", type=Path, required=True, help="capture folder to write (created)")
    ap.add_argument("--name-map", type=Path, default=None,
                    help='JSON {"map name": {"SMPL joint": "source joint"}} added to the built-in maps')
    ap.add_argument("--height", type=float, default=1.70, help="body height (m) for npz takes (default 1.70)")
    ap.add_argument("--family", default="straight", help="procedural family of fitted chairs")
    ap.add_argument("--objects", type=Path, default=None,
                    help="COUCH release objects folder (<name>/<name>.obj), for sequences with a scanned chair")
    ap.add_argument("--allow-pickle", action="store_true",
                    help="read per-frame .pkl fits of COUCH sequences (pickle can run code: trusted files only)")
    args = ap.parse_args(argv)
    if not args.src.is_dir():
        ap.error(f"{args.src} is not a folder")
    try:
        report = import_folder(args.src, args.out, args.name_map, args.height, args.family, args.objects,
                               args.allow_pickle)
    except (RetargetError, TakeRejected, OSError, json.JSONDecodeError) as exc:
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 1
    print(format_report(report))
    return 0 if report["imported"] else 1


if __name__ == "__main__":
    sys.exit(main())
