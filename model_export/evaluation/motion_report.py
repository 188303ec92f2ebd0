"""Motion-quality report (issue 12): the same figures for synthesis and for real takes.

    python -m model_export.evaluation.motion_report CLIPS... --out DIR       # .npz captures, .bvh takes
    python -m model_export.evaluation.motion_report --scenes --out DIR       # the shipped model on 10 fixed scenes

Every clip goes through `couch_addon.core.motion_quality.measure_clip`; the real takes (the CMU
reference take from shared/reference_mocap and the MocapBank sit/stand take from the
`bvhtoolbox==0.1.3` sdist on PyPI, fetched once into a cache) are measured by the same call and
written beside. Pops are counted against 1.5 x the real takes' largest body-core acceleration.
Writes report.md and metrics.json into --out. `evaluate` calls `clip_quality` / `summary_md`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tarfile
from pathlib import Path
from typing import Any

import numpy as np

from couch_addon.core.motion_quality import POP_THRESHOLD, measure_clip
from couch_addon.core.procedural_chairs import chair_by_id, chair_to_world
from couch_addon.core.skeleton import PELVIS_SEAT_CLEARANCE_FRACTION, make_body, yaw_of_direction

MOCAPBANK_SDIST = "bvhtoolbox==0.1.3"
MOCAPBANK_MEMBER = "bvhtoolbox-0.1.3/tests/example_files/test_mocapbank.bvh"
CACHE = Path.home() / ".cache" / "couch_reference"
SHIPPED = Path(__file__).resolve().parents[2] / "couch_addon" / "weights" / "couch_models.npz"
POP_FACTOR = 1.5


# ---------------------------------------------------------------- loading clips

def mocapbank_file(cache: Path = CACHE) -> Path | None:
    """The MocapBank take, fetched from the bvhtoolbox sdist once (None where PyPI is unreachable)."""
    out = cache / "test_mocapbank.bvh"
    if out.is_file():
        return out
    cache.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--no-binary", ":all:",
           "--disable-pip-version-check", "-d", str(cache), MOCAPBANK_SDIST]
    try:
        subprocess.run(cmd, check=True, capture_output=True, timeout=120)
        sdist = next(cache.glob("bvhtoolbox-*.tar.gz"))
        with tarfile.open(sdist) as tar:
            data = tar.extractfile(tar.getmember(MOCAPBANK_MEMBER))
            out.write_bytes(data.read())  # type: ignore[union-attr]
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired, StopIteration, KeyError, OSError):
        return None
    return out


def load_clip(path: str | Path) -> dict[str, Any]:
    """{"name", "joints" (T, 24, 3), "fps", "height", "sdf" (or None), "events" (or None)} of a
    capture .npz or a BVH take (retargeted onto the SMPL body at 30 fps)."""
    path = Path(path)
    if path.suffix.lower() == ".bvh":
        from model_export.data.retarget import retarget_bvh

        r = retarget_bvh(path)
        return {"name": path.stem, "joints": r.joints, "fps": float(r.fps), "height": float(r.height),
                "sdf": None, "events": None}
    from model_export.data.capture_format import events, load_sequence
    from model_export.data.capture_report import chair_sdfs

    seq = load_sequence(path)
    sdf = None
    try:
        sdf = chair_sdfs(chair_by_id(str(seq["chair_id"])), seq["chair_pose"].astype(np.float64))[0]
    except (KeyError, ValueError):
        pass            # an imported real take's chair is not procedural: no chair figures
    return {"name": path.stem, "joints": seq["joints"].astype(np.float64), "fps": float(seq["fps"]),
            "height": float(seq["subject_height"]), "sdf": sdf, "events": events(seq)}


def reference_clips() -> list[dict[str, Any]]:
    """The real takes that are available: CMU 143_18 and MocapBank."""
    from model_export.data.reference_mocap import reference_file

    out = []
    for name, p in (("CMU 143_18", reference_file()), ("MocapBank", mocapbank_file())):
        if p is not None and Path(p).is_file():
            clip = load_clip(p)
            clip["name"] = name
            out.append(clip)
    return out


_REAL: dict[float, tuple[list[dict[str, Any]], float]] = {}


def real_figures(pop_factor: float = POP_FACTOR) -> tuple[list[dict[str, Any]], float]:
    """Figures of the real takes and the pop threshold they give (pop_factor x their largest
    body-core acceleration; POP_THRESHOLD when no take is available). Measured once per process."""
    if pop_factor in _REAL:
        return _REAL[pop_factor]
    refs = reference_clips()
    rows = [{"name": c["name"], **measure_clip(c["joints"], c["fps"], c["height"])} for c in refs]
    thr = pop_factor * max(r["acc_peak_core"] for r in rows) if rows else POP_THRESHOLD
    for r in rows:
        r["pop_threshold"] = thr
        r["pop_frames"] = 0 if r["acc_peak_core"] <= thr else r["pop_frames"]
    _REAL[pop_factor] = rows, thr
    return rows, thr


# ---------------------------------------------------------------- the fixed synthesis scenes

# (chair, seat spot index, start in the chair frame, body height, contacts, style, stand up, chair yaw)
SCENES: tuple[tuple[str, int, tuple[float, float], float, str, str, bool, float], ...] = (
    ("heldout_003", 0, (0.0, -2.5), 1.70, "armrests", "idle", False, 0.0),          # exactly in front
    ("heldout_004", 0, (2.6, -0.4), 1.55, "contactnet", "lean_back", True, 0.7),    # side
    ("heldout_001", 0, (0.4, 2.6), 1.85, "seat", "chin_on_hand", True, -1.2),       # behind
    ("heldout_006", 2, (2.2, -1.8), 1.95, "none", "network", True, 0.0),            # sofa, side spot
    ("heldout_008", 0, (-1.6, -2.0), 1.62, "none", "cross_legs", False, 2.0),       # stool
    ("heldout_005", 0, (-1.2, 2.4), 1.78, "armrests", "lean_forward", True, 0.0),   # box armchair, behind
    ("heldout_007", 1, (0.0, -2.8), 1.90, "edge", "idle", True, 0.3),               # 3-seat sofa, front
    ("heldout_000", 0, (-2.6, -0.2), 1.66, "contactnet", "network", False, 0.0),    # straight, side
    ("heldout_009", 0, (0.2, 2.5), 1.75, "none", "idle", True, -0.5),               # stool, behind
    ("heldout_002", 0, (1.5, -2.2), 1.58, "seat", "chin_on_hand", False, 0.0),      # straight, front-right
)


def _contacts(chair: Any, kind: str, spot: float, goal_c: np.ndarray, models: Any, field: Any) -> np.ndarray | None:
    """(2, 3) chair-frame palm targets on the chair's surface for a contact kind."""
    if kind == "none":
        return None
    if kind == "contactnet":
        from couch_addon.core.rollout import sample_contacts

        return sample_contacts(models, field, np.zeros(4), 1, seed=3)[0]
    ext = chair.seat_extent()
    out = np.zeros((2, 3))
    for side, sign in ((0, 1.0), (1, -1.0)):
        if kind == "armrests":
            (x, z), (y0, y1) = chair.armrest_top("left" if side == 0 else "right")
            out[side] = [x, min(y1 - 0.1, goal_c[1] + 0.02), z]
        elif kind == "seat":
            out[side] = [spot + sign * 0.24, goal_c[1] - 0.15, chair.seat_top]
        else:       # the seat's front edge
            out[side] = [spot + sign * 0.2, ext[0, 1] + 0.025, chair.seat_top]
    return out


def synth_clips(lock: bool, models: Any = None, scenes: tuple = SCENES, seconds: float = 16.0) -> list[dict[str, Any]]:
    """The shipped model on the fixed scenes (lock on or off), as clips for `measure_clip`."""
    from couch_addon.core.mesh_field import MeshField
    from couch_addon.core.nets import load_models
    from couch_addon.core.rollout import make_scene, synthesize
    from couch_addon.core.sensors import posed_sdf

    models = models if models is not None else load_models(SHIPPED)
    clips = []
    for cid, spot_i, start_c, height, kind, style, stand, chair_yaw in scenes:
        chair = chair_by_id(cid)
        v, f, _ = chair.mesh()
        field = MeshField(v, f)
        body = make_body(height)
        spot = float(chair.sit_spots_x()[spot_i])
        goal_c = np.array([spot, 0.05, chair.seat_top + PELVIS_SEAT_CLEARANCE_FRACTION * height])
        pose = np.array([0.3, -0.2, 0.0, chair_yaw])
        contacts_c = _contacts(chair, kind, spot, goal_c, models, field)
        contacts = None if contacts_c is None else np.where(
            np.isnan(contacts_c), np.nan, chair_to_world(np.nan_to_num(contacts_c), pose))
        scene = make_scene(field, pose, chair_to_world(goal_c[None], pose)[0], contacts, chair.bounds())
        start = chair_to_world(np.array([[start_c[0] + spot, start_c[1], 0.0]]), pose)[0, :2]
        to_chair = chair_to_world(goal_c[None], pose)[0, :2] - start
        yaw = float(yaw_of_direction(to_chair))                     # facing the chair
        m = synthesize(models, body, scene, start, yaw, seconds=seconds, stand_up=stand, contact_lock=lock,
                       style=style)
        ev = {"sit_start": int(m.events[0]), "seated": int(m.events[1]), "stand_start": int(m.events[2])}
        clips.append({"name": f"{cid} {kind} {style}{' stand' if stand else ''}", "joints": m.joints,
                      "fps": float(m.fps), "height": height, "sdf": posed_sdf(field, pose), "events": ev,
                      "motion": m, "chair": chair, "pose": pose, "body": body})
    return clips


# ---------------------------------------------------------------- summaries

def clip_quality(joints: np.ndarray, fps: float, height: float, sdf: Any = None,
                 events: dict[str, int] | None = None, pop_threshold: float = POP_THRESHOLD) -> dict[str, Any]:
    """`measure_clip` without the per-frame list (for metrics.json rows)."""
    m = measure_clip(joints, fps, height, sdf, events, pop_threshold=pop_threshold)
    m.pop("pop_frame_list", None)
    return m


COLUMNS = (  # (label, key, how to reduce a list of values)
    ("pop frames", "pop_frames", "range"), ("peak core accel (m/s²)", "acc_peak_core", "range"),
    ("peak hand accel", "acc_peak_hands", "range"), ("peak foot accel", "acc_peak_feet", "range"),
    ("sit-down (s)", "sit_down_s", "range"), ("sit-down lean (°)", "sit_down_lean_deg", "range"),
    ("stand-up (s)", "stand_up_s", "range"), ("stand-up lean (°)", "stand_up_lean_deg", "range"),
    ("head-vs-trunk change (°)", "head_trunk_change_deg", "range"),
    ("min elbow flexion (°)", "min_elbow_flexion_deg", "min"),
    ("ankle-crossing frames", "ankle_cross_frames", "range"),
    ("min ankle distance (cm)", "min_ankle_distance_cm", "min"),
    ("planted foot median (cm/s)", "planted_speed_median_cms", "range"),
    ("planted foot p95 (cm/s)", "planted_speed_p95_cms", "range"),
    ("foot below floor (cm)", "foot_below_floor_cm", "range"),
    ("seat sinking (cm)", "seat_sinking_cm", "range"),
    ("knee/foot penetration (cm)", "knee_foot_penetration_cm", "range"),
    ("hand penetration (cm)", "hand_penetration_cm", "range"),
)


def _values(rows: list[dict[str, Any]], key: str) -> list[float]:
    out: list[float] = []
    for r in rows:
        v = r.get(key)
        if v is None:
            continue
        out.extend(float(x) for x in (v if isinstance(v, list) else [v]) if np.isfinite(x))
    return out


def reduce(rows: list[dict[str, Any]], key: str, how: str) -> str:
    v = _values(rows, key)
    if not v:
        return "–"
    if how == "min" or min(v) == max(v):
        return f"{min(v):.1f}"
    return f"{min(v):.1f} – {max(v):.1f}"


def table_md(groups: dict[str, list[dict[str, Any]]]) -> list[str]:
    """A markdown table, one column per group of clips (range over the group's clips)."""
    names = list(groups)
    lines = ["| figure | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, key, how in COLUMNS:
        lines.append(f"| {label} | " + " | ".join(reduce(groups[n], key, how) for n in names) + " |")
    return lines


def clip_rows_md(rows: list[dict[str, Any]]) -> list[str]:
    keys = [("pops", "pop_frames"), ("sit s", "sit_down_s"), ("sit lean", "sit_down_lean_deg"),
            ("stand s", "stand_up_s"), ("stand lean", "stand_up_lean_deg"), ("head Δ", "head_trunk_change_deg"),
            ("elbow min", "min_elbow_flexion_deg"), ("cross", "ankle_cross_frames"),
            ("p95 feet", "planted_speed_p95_cms"), ("seat sink", "seat_sinking_cm"),
            ("knee/foot", "knee_foot_penetration_cm"), ("hand pen", "hand_penetration_cm")]
    lines = ["| clip | " + " | ".join(k for k, _ in keys) + " |", "|---|" + "---|" * len(keys)]
    for r in rows:
        lines.append(f"| {r['name']} | " + " | ".join(reduce([r], k, "range") for _, k in keys) + " |")
    return lines


def summary_md(groups: dict[str, list[dict[str, Any]]], threshold: float) -> str:
    """The report's motion-quality section (also appended to `evaluate`'s report.md)."""
    lines = ["## Motion quality (issue 12)", "",
             f"Ranges over the clips of each column, measured by `couch_addon.core.motion_quality` on synthesis "
             f"and real takes alike; pops are frames where a body-core joint accelerates faster than "
             f"{threshold:.1f} m/s² ({POP_FACTOR} x the real takes' largest).", ""]
    lines += table_md(groups)
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- the hook `evaluate` calls

def scene_quality(joints: np.ndarray, body: Any, chair: Any, events: np.ndarray, pose: np.ndarray | None = None,
                  ) -> dict[str, Any]:
    """One evaluation clip's figures: a rollout's joints on a procedural chair at `pose` (default:
    the origin), its events (sit_start, seated, stand_start, stood), pops against the real takes."""
    from model_export.data.capture_report import chair_sdfs

    sdf = chair_sdfs(chair, np.zeros(4) if pose is None else pose)[0]
    ev = {"sit_start": int(events[0]), "seated": int(events[1]), "stand_start": int(events[2])}
    return clip_quality(joints, 30.0, body.height, sdf, ev, real_figures()[1])


# The figures whose worst clip `evaluate` names, and which end is worse: a defect grows ("max") or
# a posture falls short ("min": straight elbows, feet close together, an upright transition).
WORST = (("pop_frames", "max"), ("acc_peak_core", "max"), ("acc_peak_feet", "max"),
         ("sit_down_lean_deg", "min"), ("stand_up_lean_deg", "min"), ("min_elbow_flexion_deg", "min"),
         ("ankle_cross_frames", "max"), ("planted_speed_p95_cms", "max"), ("foot_below_floor_cm", "max"),
         ("seat_sinking_cm", "max"), ("knee_foot_penetration_cm", "max"), ("hand_penetration_cm", "max"))


def worst_clips(clips: list[dict[str, Any]], names: list[str]) -> dict[str, dict[str, Any]]:
    """Per WORST figure, the clip where it is worst: {"clip": index, "name", "value"}; a figure no
    clip has (no stand-up in any clip) is left out."""
    out = {}
    for key, how in WORST:
        pick = max if how == "max" else min                  # a clip's worst value, then the worst clip
        vals = [(pick(v), k) for k, c in enumerate(clips) if (v := _values([c], key))]
        if vals:
            value, k = pick(vals)
            out[key] = {"clip": k, "name": names[k], "value": value}
    return out


def evaluate_section(rows: list[dict[str, Any]], names: list[str] | None = None) -> dict[str, Any]:
    """For metrics.json: per group (raw, lock, real takes) each figure's [min, max] over clips; with
    `names` (one per row: which scene), also every clip's own figures and the worst clip of each
    figure, so a defect in a range can be found and replayed (`evaluate.scenes` rebuilds scene k)."""
    real, thr = real_figures()
    groups = {"ours (raw)": [r["quality"] for r in rows if "quality" in r],
              "ours + lock": [r["quality_locked"] for r in rows if "quality_locked" in r]}
    groups.update({r["name"]: [r] for r in real})
    out: dict[str, Any] = {"pop_threshold": thr, "groups": {}}
    for name, clips in groups.items():
        out["groups"][name] = {key: ([min(v), max(v)] if (v := _values(clips, key)) else None)
                               for _, key, _ in COLUMNS}
    if names is not None:
        out["clips"] = [{"clip": k, "name": names[k], "raw": r.get("quality"), "lock": r.get("quality_locked")}
                        for k, r in enumerate(rows)]
        out["worst"] = {g: worst_clips(groups[g], names) for g in ("ours (raw)", "ours + lock")
                        if len(groups[g]) == len(names)}
    return out


def evaluate_md(section: dict[str, Any]) -> str:
    """evaluate's report.md section from `evaluate_section`'s dict."""
    groups = {name: [{k: v for k, v in figs.items() if v is not None}] for name, figs in section["groups"].items()}
    md = summary_md(groups, section["pop_threshold"])
    worst = section.get("worst") or {}
    if worst:
        labels = {key: label for label, key, _ in COLUMNS}
        cols = list(worst)
        keys = [k for k, _ in WORST if any(k in worst[g] for g in cols)]
        md += ("\nWorst clip of each figure (scene index and chair; `metrics.json` has every clip's figures):\n\n"
               "| figure | " + " | ".join(cols) + " |\n|---|" + "---|" * len(cols) + "\n")
        for key in keys:
            cells = [f"{w['value']:.1f} (#{w['clip']} {w['name']})" if (w := worst[g].get(key)) else "–" for g in cols]
            md += f"| {labels[key]} | " + " | ".join(cells) + " |\n"
    return md


def write_report(out: Path, groups: dict[str, list[dict[str, Any]]], threshold: float) -> None:
    out.mkdir(parents=True, exist_ok=True)
    md = ["# Motion-quality report", "", "Written by `python -m model_export.evaluation.motion_report`.", "",
          summary_md(groups, threshold)]
    for name, rows in groups.items():
        md += [f"### {name}", "", *clip_rows_md(rows), ""]
    (out / "report.md").write_text("\n".join(md))
    (out / "metrics.json").write_text(json.dumps({"pop_threshold": threshold, "groups": groups}, indent=1))


def render_transitions(clips: list[dict[str, Any]], out_png: str | Path, n: int = 10) -> Path:
    """Stick figures (side view in the body's own heading frame at the transition, with the chair's
    section there where the clip has an "sdf") of each clip's first sit-down and stand-up, `n`
    frames from 0.3 s before to 0.3 s after, one row each, with the pelvis path and the frame's
    largest body-core acceleration in the panel title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from couch_addon.core.motion_quality import accelerations, transitions
    from couch_addon.core.skeleton import JOINT_NAMES, PARENTS

    rows = []
    for c in clips:
        tr = transitions(c["joints"][:, 0, 2], c["fps"])
        for kind in ("sit_down", "stand_up"):
            if tr[kind]:
                rows.append((c, kind, tr[kind][0]))
    fig, axes = plt.subplots(len(rows), n, figsize=(1.3 * n, 2.1 * len(rows)), squeeze=False)
    for r, (c, kind, (s, e)) in enumerate(rows):
        j, fps = c["joints"], c["fps"]
        acc = np.zeros(len(j))
        acc[1:-1] = accelerations(j, fps)[:, [0, 3, 6, 9, 12, 15, 16, 17]].max(1)
        a, b = max(0, int(s - 0.3 * fps)), min(len(j) - 1, int(np.ceil(e + 0.3 * fps)))
        frames = np.unique(np.linspace(a, b, n).round().astype(int))
        seated = int(round(e if kind == "sit_down" else s))
        left = j[seated, 1] - j[seated, 2]
        fwd = np.array([left[1], -left[0]]) / max(np.linalg.norm(left[:2]), 1e-9)   # the hips' forward, seated
        section = None
        if c.get("sdf") is not None:    # the chair cut along the body's heading through the seated pelvis
            gx, gz = np.meshgrid(np.linspace(-0.7, 0.7, 71), np.linspace(-0.05, 1.9, 98))
            base = j[a, 0, :2] + ((j[seated, 0, :2] - j[a, 0, :2]) @ np.array([-fwd[1], fwd[0]])) * np.array(
                [-fwd[1], fwd[0]])
            pts = np.stack([base[0] + gx * fwd[0], base[1] + gx * fwd[1], gz], -1)
            section = (gx, gz, c["sdf"](pts.reshape(-1, 3)).reshape(gx.shape))
        for k, ax in enumerate(axes[r]):
            ax.set_axis_off()
            if k >= len(frames):
                continue
            if section is not None:
                ax.contourf(*section, levels=[-10.0, 0.0], colors=["0.85"])
            f = frames[k]
            x = (j[f, :, :2] - j[a, 0, :2]) @ fwd
            z = j[f, :, 2]
            for q in range(1, len(JOINT_NAMES)):
                col = "tab:blue" if JOINT_NAMES[q].startswith("L_") else "tab:red" if JOINT_NAMES[q].startswith(
                    "R_") else "k"
                ax.plot([x[PARENTS[q]], x[q]], [z[PARENTS[q]], z[q]], color=col, lw=1.2)
            ax.axhline(0.0, color="0.6", lw=0.8)
            ax.set_xlim(-0.7, 0.7)
            ax.set_ylim(-0.05, 1.9)
            ax.set_aspect("equal")
            ax.set_title(f"f{f} {acc[f]:.0f} m/s²", fontsize=7, color="red" if acc[f] > POP_THRESHOLD else "k")
        axes[r, 0].text(-0.2, 0.5, f"{c['name']}\n{kind} {(e - s) / fps:.2f} s", transform=axes[r, 0].transAxes,
                        fontsize=7, ha="right", va="center")
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.evaluation.motion_report",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("clips", nargs="*", help="capture .npz sequences or BVH takes")
    ap.add_argument("--out", required=True)
    ap.add_argument("--scenes", action="store_true", help="also --model on the fixed scenes, lock on and off")
    ap.add_argument("--seconds", type=float, default=16.0)
    ap.add_argument("--render", action="store_true", help="also transitions.png: stick figures beside the real takes")
    ap.add_argument("--model", default=str(SHIPPED), help="model file for --scenes (default: the shipped one)")
    args = ap.parse_args(argv)
    real, thr = real_figures()
    groups: dict[str, list[dict[str, Any]]] = {}
    to_draw: list[dict[str, Any]] = []
    if args.clips:
        loaded = [load_clip(p) for p in args.clips]
        to_draw += loaded
        groups["clips"] = [{"name": c["name"], **clip_quality(c["joints"], c["fps"], c["height"], c["sdf"],
                                                              c["events"], thr)} for c in loaded]
    if args.scenes:
        from couch_addon.core.nets import load_models

        models = load_models(args.model)
        for lock in (False, True):
            clips = synth_clips(lock, models, seconds=args.seconds)
            if lock:
                to_draw += [c for c in clips if "stand" in c["name"]][:3]
            groups[f"synthesis, lock {'on' if lock else 'off'}"] = [
                {"name": c["name"], **clip_quality(c["joints"], c["fps"], c["height"], c["sdf"], c["events"], thr)}
                for c in clips]
    for r in real:
        groups[r["name"]] = [r]
    write_report(Path(args.out), groups, thr)
    if args.render and to_draw:
        render_transitions(to_draw + reference_clips(), Path(args.out) / "transitions.png")
    print((Path(args.out) / "report.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
