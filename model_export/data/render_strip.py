"""Quick-look renders of capture sequences: frame strips, top-view trajectories, sit-curve comparisons.

Everything is drawn as 2D orthographic projections in the chair's canonical frame (sitter faces
-Y, backrest towards +Y, Z up, sitter's left is +X):

* ``side`` looks along the chair's X axis from the sitter's left (+X), so the front of the chair
  (-Y) is on the left of the panel and the sit-down profile is visible;
* ``top`` looks down -Z with +X to the right and +Y up (the chair front is at the bottom).

CLI: ``python -m model_export.data.render_strip SEQUENCE.npz OUT.png [--frames 0 30 60] [--n 8]``
writes the strip to OUT.png and the trajectory to OUT_traj.png.
"""

from __future__ import annotations

import argparse
import textwrap
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from couch_addon.core.procedural_chairs import PART_LABELS, Chair, chair_by_id, world_to_chair  # noqa: E402
from couch_addon.core.skeleton import JOINT_INDEX, JOINT_NAMES, NUM_JOINTS, PARENTS  # noqa: E402

DPI = 100
COL_WIDTH = 2.2          # inches per strip column
_PANEL = 2.0             # panel width (inches)
_PANEL_ASPECT = {"side": 1.5, "top": 1.0}   # panel width / height per view
_LEFT, _RIGHT = 0.45, 0.1
_TOP = 0.4               # suptitle band
_ROW_EXTRA = 0.75        # two-line title + tick labels + axis label, per row (inches)
VIEWS = ("side", "top")

ACTION_NAMES = ("idle", "walk", "sit")
ACTION_COLORS = {"idle": "#7f7f7f", "walk": "#2ca02c", "sit": "#9467bd"}
LEFT_COLOR, RIGHT_COLOR, CENTER_COLOR = "#1f5fbf", "#d62728", "#333333"
CONTACT_COLOR = "#ff9900"
STAR_COLOR = "#e6b800"
# contact_labels columns (Pelvis, L_Hand, R_Hand, L_Foot, R_Foot) -> joint indices.
CONTACT_JOINTS = tuple(JOINT_INDEX[n] for n in ("Pelvis", "L_Hand", "R_Hand", "L_Foot", "R_Foot"))
_PART_GREYS = {"seat": 0.45, "back": 0.55, "armrest_left": 0.5, "armrest_right": 0.5, "leg": 0.35,
               "base": 0.4}

# (horizontal, vertical, depth) chair-frame axes and the depth sign (larger = nearer the viewer).
_VIEW_AXES = {"side": (1, 2, 0), "top": (0, 1, 2)}
_VIEW_LABELS = {"side": ("chair y (m)  front ←", "z (m)"), "top": ("chair x (m)", "chair y (m)")}


def _side_color(name: str) -> str:
    if name.startswith("L_"):
        return LEFT_COLOR
    if name.startswith("R_"):
        return RIGHT_COLOR
    return CENTER_COLOR


_BONE_COLORS = [_side_color(JOINT_NAMES[j]) for j in range(1, NUM_JOINTS)]
_JOINT_COLORS = [_side_color(n) for n in JOINT_NAMES]


# ---------------------------------------------------------------- geometry helpers

def _cross2(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _hull2d(pts: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of 2D points by Andrew's monotone chain."""
    p = np.unique(np.round(pts, 9), axis=0)
    if len(p) < 3:
        return p

    def half(points: np.ndarray) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        for q in points:
            while len(out) >= 2 and _cross2(out[-1] - out[-2], q - out[-2]) <= 0:
                out.pop()
            out.append(q)
        return out

    lower, upper = half(p), half(p[::-1])
    return np.array(lower[:-1] + upper[:-1])


def _project(pts: np.ndarray, view: str) -> np.ndarray:
    h, v, _ = _VIEW_AXES[view]
    return pts[..., [h, v]]


def _depth(pts: np.ndarray, view: str) -> np.ndarray:
    return pts[..., _VIEW_AXES[view][2]]


def _chair_polys(chair: Chair, view: str) -> tuple[list[np.ndarray], list[float], list[float]]:
    """Per box: projected silhouette polygon, grey level and depth (far boxes first)."""
    corners = chair.box_corners()
    polys, greys, depths = [], [], []
    for box, lab in zip(corners, chair.labels, strict=True):
        polys.append(_hull2d(_project(box, view)))
        greys.append(_PART_GREYS.get(PART_LABELS[lab], 0.5))
        depths.append(float(_depth(box, view).mean()))
    order = np.argsort(depths)
    return [polys[i] for i in order], [greys[i] for i in order], [depths[i] for i in order]


def _draw_chair(ax: Any, chair: Chair | None, view: str, alpha: float = 0.35) -> None:
    if chair is None:
        return
    polys, greys, _ = _chair_polys(chair, view)
    faces = [(g, g, g, alpha) for g in greys]
    coll = PolyCollection(polys, facecolors=faces, edgecolors=(0.2, 0.2, 0.2, 0.8), linewidths=0.6,
                          zorder=1)
    ax.add_collection(coll)


def _scalar(v: Any) -> Any:
    """A Python scalar from a scalar or a one-element array (capture files store scalars as (1,))."""
    a = np.asarray(v)
    return a.reshape(-1)[0].item() if a.size == 1 else v


def _text(seq: dict[str, Any], key: str, default: str = "") -> str:
    return str(_scalar(seq[key])) if key in seq else default


def _load_chair(seq: dict[str, Any]) -> Chair | None:
    try:
        return chair_by_id(_text(seq, "chair_id"))
    except (KeyError, ValueError):
        warnings.warn(f"chair {_text(seq, 'chair_id', '?')!r} not in the catalogue; drawing no chair",
                      stacklevel=3)
        return None


def _to_chair(seq: dict[str, Any], pts: np.ndarray) -> np.ndarray:
    pose = np.asarray(seq["chair_pose"], dtype=np.float64)
    return world_to_chair(np.asarray(pts, dtype=np.float64), pose)


def _fps(seq: dict[str, Any]) -> float:
    return float(_scalar(seq.get("fps", 30)))


def _action_name(seq: dict[str, Any], f: int) -> str:
    if "action" not in seq:
        return "?"
    return ACTION_NAMES[int(np.argmax(np.asarray(seq["action"])[f]))]


def _limits(points2d: np.ndarray, aspect: float = 1.0, pad: float = 0.12,
            floor: bool = False) -> tuple[tuple[float, float], tuple[float, float]]:
    """Limits around points, padded and widened so width / height == aspect."""
    pts = points2d[np.isfinite(points2d).all(-1)]
    lo, hi = pts.min(0) - pad, pts.max(0) + pad
    if floor:
        lo[1] = min(lo[1], -0.08)
    size = hi - lo
    w = max(size[0], size[1] * aspect)
    h = w / aspect
    mid = (lo + hi) / 2
    xl = (mid[0] - w / 2, mid[0] + w / 2)
    yl = (mid[1] - h / 2, mid[1] + h / 2)
    if floor and yl[0] < lo[1] - 1e-9:  # keep the floor near the bottom rather than centred
        shift = yl[0] - lo[1]
        yl = (yl[0] - shift, yl[1] - shift)
    return xl, yl


def _row_height(view: str) -> float:
    return _PANEL / _PANEL_ASPECT[view] + _ROW_EXTRA


def strip_figsize(n_cols: int, views: Sequence[str] = VIEWS) -> tuple[float, float]:
    """Figure size in inches of a strip with `n_cols` frames and one row per view."""
    return _LEFT + n_cols * COL_WIDTH + _RIGHT, _TOP + sum(_row_height(v) for v in views)


def default_frames(n_total: int, n_frames: int) -> list[int]:
    """`n_frames` frame indices spread evenly over a sequence of `n_total` frames."""
    n = max(1, min(n_frames, n_total))
    return sorted({int(round(x)) for x in np.linspace(0, n_total - 1, n)})


# ---------------------------------------------------------------- strip

def _draw_figure(ax: Any, joints: np.ndarray, labels: np.ndarray | None, view: str) -> None:
    """Stick figure of one frame (chair-frame joints (24, 3)), depth sorted."""
    p2 = _project(joints, view)
    child = np.arange(1, NUM_JOINTS)
    segs = np.stack([p2[PARENTS[child]], p2[child]], 1)
    depth = (_depth(joints[PARENTS[child]], view) + _depth(joints[child], view)) / 2
    order = np.argsort(depth)
    ax.add_collection(LineCollection(segs[order], colors=[_BONE_COLORS[i] for i in order],
                                     linewidths=1.8, capstyle="round", zorder=3))
    jorder = np.argsort(_depth(joints, view))
    ax.scatter(p2[jorder, 0], p2[jorder, 1], s=7, c=[_JOINT_COLORS[i] for i in jorder], zorder=4,
               linewidths=0)
    head = JOINT_INDEX["Head"]
    ax.scatter(p2[head, 0], p2[head, 1], s=45, facecolors="white", edgecolors=CENTER_COLOR,
               linewidths=1.2, zorder=4)
    if labels is not None:
        on = [CONTACT_JOINTS[i] for i in range(len(CONTACT_JOINTS)) if labels[i] > 0]
        if on:
            ax.scatter(p2[on, 0], p2[on, 1], s=70, facecolors="none", edgecolors=CONTACT_COLOR,
                       linewidths=1.6, zorder=5)


def _draw_contact_stars(ax: Any, seq: dict[str, Any], f: int, view: str) -> None:
    if "contact_points" not in seq:
        return
    pts = _to_chair(seq, np.asarray(seq["contact_points"], dtype=np.float64).reshape(-1, 3))
    mask = np.asarray(seq.get("contact_mask", np.ones(len(pts), bool)), bool)
    labels = np.asarray(seq["contact_labels"])[f] if "contact_labels" in seq else None
    for hand in range(len(pts)):
        if not mask[hand] or not np.isfinite(pts[hand]).all():
            continue
        touching = labels is not None and labels[1 + hand] > 0
        q = _project(pts[hand], view)
        ax.scatter(q[0], q[1], marker="*", s=110, zorder=6, linewidths=0.8, edgecolors="#806600",
                   facecolors=STAR_COLOR if touching else "none")


def render_strip(seq: dict[str, Any], out_png: str | Path, frames: list[int] | None = None,
                 n_frames: int = 8, views: Sequence[str] = VIEWS) -> Path:
    """Draw a strip of frames (one column per frame, one row per view) of a sequence; returns the path.

    Figure and chair are drawn in the chair's canonical frame; contact joints are ringed in
    orange, hand contact targets are stars (filled while that hand's contact label is on).
    """
    views = tuple(views)
    for v in views:
        if v not in _VIEW_AXES:
            raise ValueError(f"unknown view {v!r}; expected one of {tuple(_VIEW_AXES)}")
    joints_w = np.asarray(seq["joints"], dtype=np.float64)
    n_total = len(joints_w)
    frames = default_frames(n_total, n_frames) if frames is None else [int(f) for f in frames]
    if not frames:
        raise ValueError("no frames to draw")
    bad = [f for f in frames if not 0 <= f < n_total]
    if bad:
        raise IndexError(f"frames {bad} outside the sequence's {n_total} frames")
    joints = _to_chair(seq, joints_w[frames])
    chair = _load_chair(seq)
    labels_all = np.asarray(seq["contact_labels"]) if "contact_labels" in seq else None
    fps = _fps(seq)

    n_cols = len(frames)
    fw, fh = strip_figsize(n_cols, views)
    title = f"{_text(seq, 'sequence_id')}  chair {_text(seq, 'chair_id', '?')}"
    if "chair_family" in seq:
        title += f" ({_text(seq, 'chair_family')})"
    if "style" in seq:
        title += f"  style {_text(seq, 'style')}"
    fig = plt.figure(figsize=(fw, fh), dpi=DPI)
    try:
        fig.suptitle(textwrap.fill(title, width=max(24, int(fw * 14))), fontsize=9 if n_cols > 1 else 8,
                     y=1 - 0.06 / fh, va="top")
        for r, view in enumerate(views):
            extent = [_project(joints.reshape(-1, 3), view)]
            if chair is not None:
                extent.append(_project(chair.box_corners().reshape(-1, 3), view))
            aspect = _PANEL_ASPECT[view]
            xl, yl = _limits(np.concatenate(extent), aspect=aspect, floor=view == "side")
            bottom = fh - _TOP - sum(_row_height(v) for v in views[: r + 1]) + 0.3
            for c, f in enumerate(frames):
                left = _LEFT + c * COL_WIDTH + (COL_WIDTH - _PANEL) / 2
                ax = fig.add_axes((left / fw, bottom / fh, _PANEL / fw, _PANEL / aspect / fh))
                if view == "side":
                    ax.axhline(0.0, color="#8c6d46", linewidth=1.2, zorder=0)
                _draw_chair(ax, chair, view)
                _draw_figure(ax, joints[c], None if labels_all is None else labels_all[f], view)
                _draw_contact_stars(ax, seq, f, view)
                ax.set_xlim(*xl)
                ax.set_ylim(*yl)
                ax.set_aspect("equal", adjustable="box")
                ax.tick_params(labelsize=6, length=2, pad=1)
                phase = float(np.asarray(seq["phase"])[f]) if "phase" in seq else float("nan")
                ax.set_title(f"f{f}  t={f / fps:.2f}s\n{_action_name(seq, f)}  phase {phase:.2f}",
                             fontsize=7, pad=2)
                if c == 0:
                    ax.set_ylabel(f"{view}\n{_VIEW_LABELS[view][1]}", fontsize=7, labelpad=1)
                ax.set_xlabel(_VIEW_LABELS[view][0], fontsize=6, labelpad=1)
        out = Path(out_png)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=DPI)
    finally:
        plt.close(fig)
    return out


# ---------------------------------------------------------------- trajectory

def render_trajectory(seq: dict[str, Any], out_png: str | Path) -> Path:
    """Top view (chair frame) of a whole sequence: pelvis path by action, foot plants, chair, start."""
    joints = _to_chair(seq, np.asarray(seq["joints"], dtype=np.float64))
    chair = _load_chair(seq)
    pel = joints[:, JOINT_INDEX["Pelvis"], :2]
    fig, ax = plt.subplots(figsize=(5.0, 5.0), dpi=DPI)
    try:
        _draw_chair(ax, chair, "top", alpha=0.3)
        if chair is not None:  # arrow showing where a sitter faces (chair front, -Y)
            lo, _ = chair.bounds()
            ax.annotate("", xy=(0.0, lo[1] - 0.25), xytext=(0.0, lo[1] - 0.02),
                        arrowprops={"arrowstyle": "->", "color": "#555555"})
        if "action" in seq and len(pel) > 1:
            act = np.argmax(np.asarray(seq["action"]), axis=1)
            segs = np.stack([pel[:-1], pel[1:]], 1)
            cols = [ACTION_COLORS[ACTION_NAMES[a]] for a in act[:-1]]
            ax.add_collection(LineCollection(segs, colors=cols, linewidths=2.2, zorder=3))
        else:
            ax.plot(pel[:, 0], pel[:, 1], color=CENTER_COLOR, linewidth=2.0, zorder=3)
        if "contact_labels" in seq:
            lab = np.asarray(seq["contact_labels"])
            for col, name, color in ((3, "L_Foot", LEFT_COLOR), (4, "R_Foot", RIGHT_COLOR)):
                on = lab[:, col] > 0
                p = joints[on, JOINT_INDEX[name], :2]
                ax.scatter(p[:, 0], p[:, 1], s=6, marker="s", color=color, alpha=0.5, linewidths=0,
                           zorder=2)
        if "contact_points" in seq:
            cp = _to_chair(seq, np.asarray(seq["contact_points"], dtype=np.float64).reshape(-1, 3))
            mask = np.asarray(seq.get("contact_mask", np.ones(len(cp), bool)), bool)
            ok = mask & np.isfinite(cp).all(-1)
            ax.scatter(cp[ok, 0], cp[ok, 1], marker="*", s=120, color=STAR_COLOR, edgecolors="#806600",
                       linewidths=0.8, zorder=6)
        ax.scatter(*pel[0], s=70, marker="o", facecolors="white", edgecolors="black", linewidths=1.5,
                   zorder=5)
        ax.scatter(*pel[-1], s=60, marker="X", color="black", zorder=5)
        if "event_names" in seq and "event_frames" in seq:
            names, ev_frames = np.atleast_1d(seq["event_names"]), np.atleast_1d(seq["event_frames"])
            for k, (name, f) in enumerate(zip(names, ev_frames, strict=True)):
                f = int(f)
                if 0 <= f < len(pel):  # stagger the labels: events often share a place
                    ax.plot(*pel[f], marker="|", color="black", markersize=6, zorder=5)
                    ax.annotate(str(name), pel[f], xytext=(5, 4 - 8 * (k % 3)), textcoords="offset points",
                                fontsize=6)
        extent = [pel, joints[:, [JOINT_INDEX["L_Foot"], JOINT_INDEX["R_Foot"]], :2].reshape(-1, 2)]
        if chair is not None:
            extent.append(chair.box_corners().reshape(-1, 3)[:, :2])
        xl, yl = _limits(np.concatenate(extent), pad=0.25)
        ax.set_xlim(*xl)
        ax.set_ylim(*yl)
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, linewidth=0.4, alpha=0.5)
        ax.set_xlabel("chair x (m)", fontsize=8)
        ax.set_ylabel("chair y (m)", fontsize=8)
        ax.tick_params(labelsize=7)
        handles = [Line2D([], [], color=ACTION_COLORS[a], linewidth=2.2, label=a) for a in ACTION_NAMES]
        handles += [
            Line2D([], [], marker="s", linestyle="", color=LEFT_COLOR, label="L foot plant"),
            Line2D([], [], marker="s", linestyle="", color=RIGHT_COLOR, label="R foot plant"),
            Line2D([], [], marker="o", linestyle="", markerfacecolor="white", color="black", label="start"),
        ]
        ax.legend(handles=handles, fontsize=6, loc="best", framealpha=0.8)
        ax.set_title(f"{_text(seq, 'sequence_id')} trajectory (chair {_text(seq, 'chair_id', '?')}, "
                     f"{len(pel) / _fps(seq):.1f} s)", fontsize=8)
        fig.tight_layout()
        out = Path(out_png)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=DPI)
    finally:
        plt.close(fig)
    return out


# ---------------------------------------------------------------- sit-curve comparison

def pelvis_drop_start(t: np.ndarray, ratio: np.ndarray) -> float:
    """Time the pelvis starts its sit-down drop.

    Finds the first frame below half-way between the standing level (the maximum before the
    lowest point) and the lowest point, then walks back along the uninterrupted descent.
    """
    t, r = np.asarray(t, dtype=np.float64), np.asarray(ratio, dtype=np.float64)
    i_min = int(np.nanargmin(r))
    top = float(np.nanmax(r[: i_min + 1]))
    half = (top + r[i_min]) / 2
    below = np.nonzero(r[: i_min + 1] < half)[0]
    i = int(below[0]) if len(below) else i_min
    while i > 0 and r[i - 1] >= r[i]:
        i -= 1
    return float(t[i])


def render_compare_sit(curves: dict[str, dict[str, Any]], out_png: str | Path) -> Path:
    """Pelvis height / standing height and trunk lean (deg) against time from the pelvis drop start.

    Each source gives ``t`` (s), ``pelvis_height_ratio`` and ``trunk_lean_deg``; an optional
    ``t_drop`` (s) sets the alignment time, else it is found by `pelvis_drop_start`.
    """
    if not curves:
        raise ValueError("no curves to compare")
    fig, (ax_h, ax_l) = plt.subplots(1, 2, figsize=(9.0, 3.4), dpi=DPI)
    try:
        cmap = plt.get_cmap("tab10")
        for k, (name, c) in enumerate(curves.items()):
            t = np.asarray(c["t"], dtype=np.float64)
            ratio = np.asarray(c["pelvis_height_ratio"], dtype=np.float64)
            lean = np.asarray(c["trunk_lean_deg"], dtype=np.float64)
            t0 = float(c["t_drop"]) if c.get("t_drop") is not None else pelvis_drop_start(t, ratio)
            color = cmap(k % 10)
            ax_h.plot(t - t0, ratio, color=color, linewidth=1.6, label=name)
            ax_l.plot(t - t0, lean, color=color, linewidth=1.6, label=name)
        for ax, ylabel, title in ((ax_h, "pelvis height / standing height", "pelvis height"),
                                  (ax_l, "trunk lean (deg, + forward)", "trunk lean")):
            ax.axvline(0.0, color="black", linewidth=0.8, linestyle="--")
            ax.set_xlabel("time from pelvis drop start (s)", fontsize=8)
            ax.set_ylabel(ylabel, fontsize=8)
            ax.set_title(title, fontsize=9)
            ax.tick_params(labelsize=7)
            ax.grid(True, linewidth=0.4, alpha=0.5)
        ax_h.legend(fontsize=7, loc="best")
        fig.tight_layout()
        out = Path(out_png)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=DPI)
    finally:
        plt.close(fig)
    return out


# ---------------------------------------------------------------- CLI

def _traj_path(out_png: Path) -> Path:
    return out_png.with_name(out_png.stem + "_traj" + (out_png.suffix or ".png"))


def main(argv: list[str] | None = None) -> int:
    """CLI entry point: strip to OUT.png and trajectory to OUT_traj.png."""
    from model_export.data.capture_format import load_sequence

    ap = argparse.ArgumentParser(prog="python -m model_export.data.render_strip",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("sequence", type=Path, help="sequence .npz file")
    ap.add_argument("out", type=Path, help="output PNG (the trajectory goes to OUT_traj.png)")
    ap.add_argument("--frames", type=int, nargs="+", default=None, help="frame indices to draw")
    ap.add_argument("--n", type=int, default=8, help="number of evenly spread frames (without --frames)")
    ap.add_argument("--views", nargs="+", default=list(VIEWS), choices=list(_VIEW_AXES))
    args = ap.parse_args(argv)
    seq = load_sequence(args.sequence)
    strip = render_strip(seq, args.out, frames=args.frames, n_frames=args.n, views=args.views)
    traj = render_trajectory(seq, _traj_path(args.out))
    print(f"wrote {strip} and {traj}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
