"""The evaluation end to end on a tiny capture (shipped weights), the baseline's control block,
and the seated styles' offsets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from couch_addon.core import features as F
from couch_addon.core.procedural_chairs import catalogue
from couch_addon.core.skeleton import JOINT_INDEX, forward_kinematics, quat_to_matrix, rot_z
from couch_addon.core.styles import load_style_offsets
from model_export.data.capture_format import read_index
from model_export.data.synth.__main__ import synthesize
from model_export.data.synth.sequence import generate
from model_export.evaluation.evaluate import (
    dense_gt_pairs,
    evaluate,
    hold_frames,
    leave_one_out_min_dist,
    lock_added_lean,
)
from model_export.training.dataset import sequence_features
from model_export.training.styles import main as styles_main

WEIGHTS = Path(__file__).resolve().parents[3] / "couch_addon" / "weights" / "couch_models.npz"


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cap")
    synthesize(out, 24, seed=3, workers=2, progress=False)     # 4 held-out sequences, all with contacts
    assert any(str(e["chair_id"]).startswith("heldout") for e in read_index(out)["sequences"])
    return out


def test_evaluate_writes_every_figure(capture: Path, tmp_path: Path) -> None:
    m = evaluate(capture, tmp_path, 3, WEIGHTS, None, seed=1, contactnet_chairs=3)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("contact_distance_cm", "ap3", "ap5", "ap7", "ap9", "contact_distance_cm_locked",
                "baseline_contact_distance_cm", "baseline_ap5", "apd_approach", "apd_sit", "gt_apd_approach",
                "gt_apd_sit", "sit_success", "contactnet_apd_cm", "gt_contact_apd_cm", "contactnet_min_dist_cm",
                "penetration_cm", "gt_penetration_cm", "foot_skate_cms", "gt_foot_skate_cms", "sequences",
                "control_response", "control_response_hold", "lock_added_lean_deg_max",
                "contactnet_min_dist_dense_cm", "gt_contact_min_dist_dense_cm",
                "control_response_z_up", "control_response_z_down", "control_response_hold_z_up",
                "control_response_hold_z_down"):
        assert key in saved, key
    # The z figure is the mean of its two directions (as many raised as lowered contacts).
    assert m["control_response_z"] == pytest.approx(0.5 * (m["control_response_z_up"] + m["control_response_z_down"]))
    assert saved["sequences"] == 3 and saved["baseline_contact_distance_cm"] is None
    # Locked palms rest a palm radius (2.2-2.7 cm for these bodies) above their contacts. The raw
    # palms are not compared: the capture puts the palm on the contact point itself, and since the
    # ControlNet-in-the-loop PoseNet (issue 11, session 6) they get closer than the lock's radius.
    assert 1.5 < m["contact_distance_cm_locked"] < 3.5 and m["contact_distance_cm"] > 0
    quality = m["motion_quality"]["groups"]
    assert quality["ours + lock"]["min_elbow_flexion_deg"][0] >= 10.0
    assert "Motion quality" in (tmp_path / "report.md").read_text()
    # Every clip's own figures, and the worst clip of a figure is the one whose figure ends the range.
    clips = saved["motion_quality"]["clips"]
    assert [c["clip"] for c in clips] == [0, 1, 2]
    worst = saved["motion_quality"]["worst"]["ours + lock"]["acc_peak_feet"]
    assert worst["value"] == quality["ours + lock"]["acc_peak_feet"][1]
    assert clips[worst["clip"]]["lock"]["acc_peak_feet"] == worst["value"]
    elbow = saved["motion_quality"]["worst"]["ours (raw)"]["min_elbow_flexion_deg"]
    assert elbow["value"] == quality["ours (raw)"]["min_elbow_flexion_deg"][0]
    assert "Worst clip of each figure" in (tmp_path / "report.md").read_text()
    assert 0 <= m["sit_success"] <= 100 and m["gt_sit_success"] == 100.0
    assert m["ap3"] <= m["ap5"] <= m["ap7"] <= m["ap9"]
    assert m["apd_approach"] > 0 and m["gt_apd_sit"] > 0
    assert m["gt_foot_skate_cms"] < 3.0               # the capture's feet stay put (same test as the synthesis)
    assert (tmp_path / "ap_curve.png").stat().st_size > 5000
    report = (tmp_path / "report.md").read_text()
    assert "AP@5" in report and "No baseline model file" in report
    assert 0.0 <= m["lock_added_lean_deg_mean"] <= m["lock_added_lean_deg_max"] < 90.0
    assert "Trunk lean the contact lock adds" in report


def test_leave_one_out_min_dist_is_per_hand_rms_to_the_nearest_other_pair() -> None:
    pairs = np.zeros((3, 6))
    pairs[1, 0] = 0.10                     # left hand 10 cm off: per-hand RMS 10 / sqrt(2) cm
    pairs[2, :] = 1.0
    d = leave_one_out_min_dist(pairs)
    assert d[0] == pytest.approx(10 / np.sqrt(2)) and d[1] == pytest.approx(10 / np.sqrt(2))
    assert d[2] == pytest.approx(np.linalg.norm(np.ones(6) - pairs[1]) / np.sqrt(2) * 100)


def test_dense_ground_truth_pairs_lie_on_the_chosen_seat_and_are_reproducible() -> None:
    """The dense ground truth: two-handed pairs on the held-out seat's own parts (left hand on the
    sitter's left, x > 0 in the chair frame, right on the right, at or above the seat top and
    within the chair's reach), the same for the same seed, different for another."""
    chair = next(c for c in catalogue("heldout") if c.spec.n_seats >= 2)
    spots = chair.sit_spots_x()
    a = dense_gt_pairs(chair, float(spots[0]), 24, seed=0)
    assert a.shape == (24, 6)
    assert np.array_equal(a, dense_gt_pairs(chair, float(spots[0]), 24, seed=0))
    assert not np.array_equal(a, dense_gt_pairs(chair, float(spots[0]), 24, seed=1))
    left, right = a[:, :3], a[:, 3:]
    assert (left[:, 0] > right[:, 0]).all()
    # Each pair is near its own seat place: its midpoint within half a seat width of the spot.
    mid_x = (left[:, 0] + right[:, 0]) / 2
    assert np.abs(mid_x - spots[0]).max() < 0.5 * chair.spec.seat_width + 0.15
    other = dense_gt_pairs(chair, float(spots[-1]), 24, seed=0)
    assert abs(((other[:, 0] + other[:, 3]) / 2).mean() - spots[-1]) < abs(mid_x.mean() - spots[-1])
    assert (a[:, [2, 5]] >= chair.seat_top - 0.05).all()


def test_surface_shifts_move_a_contact_along_the_chair_and_stay_on_it() -> None:
    """control_response_surface's moves: from a contact on an armrest's top (normal up) and one on
    the seat's front face (normal towards the sitter), 10 cm along the surface both ways and back
    onto it, never into the chair or off into the air."""
    from couch_addon.core.mesh_field import MeshField
    from model_export.evaluation.evaluate import surface_normal, surface_shifts

    chair = next(c for c in catalogue("heldout") if c.part_boxes("armrest_left"))
    v, f, _ = chair.mesh()
    field = MeshField(v, f)
    (x, z), (y0, y1) = chair.armrest_top("left")
    top = np.array([x, (y0 + y1) / 2, z])
    assert surface_normal(field, top) @ [0, 0, 1] > 0.95
    front = np.array([chair.sit_spots_x()[0], chair.seat_extent()[0, 1], chair.seat_top - 0.03])
    assert surface_normal(field, front) @ [0, -1, 0] > 0.9
    for contact in (top, front):
        moves = surface_shifts(field, contact, 0.10)
        assert len(moves) >= 2
        for q in moves:
            assert abs(field.signed_distance(q)) < 0.005
            assert 0.05 <= np.linalg.norm(q - contact) <= 0.12


def test_hold_frames_are_where_the_unshifted_palm_is_on_its_contact() -> None:
    palms = np.zeros((20, 3))
    palms[:, 0] = np.arange(20) / 10.0                    # passes x = 1.0 at frame 10
    assert hold_frames(palms, np.array([1.0, 0.0, 0.0])) is None     # one frame within 5 cm
    palms[8:16, 0] = 1.0
    assert list(hold_frames(palms, np.array([1.0, 0.0, 0.02]))) == list(range(8, 16))


def test_lock_added_lean_counts_only_frames_the_lock_acts_on() -> None:
    upright = np.zeros((10, 24, 3))
    upright[:, JOINT_INDEX["Neck"], 2] = 0.5
    leaned = upright.copy()
    leaned[5:, JOINT_INDEX["Neck"]] = [0.5 * np.sin(np.radians(30)), 0.0, 0.5 * np.cos(np.radians(30))]
    weights = np.zeros((10, 2))
    assert lock_added_lean(upright, leaned, weights) == 0.0          # the lock never acts
    weights[7, 1] = 0.4
    assert lock_added_lean(upright, leaned, weights) == pytest.approx(30.0)
    assert lock_added_lean(leaned, upright, weights) == 0.0          # a lock that straightens adds none


def test_baseline_control_block_is_the_same_from_the_dataset_and_at_run_time() -> None:
    """The baseline trains on C rebuilt from the dataset's C; the rollout builds it from the palms:
    both must give the same 56 numbers."""
    seq = next(generate(i, 3) for i in range(40) if generate(i, 3)["contact_mask"].all())
    arr = sequence_features(seq, stride=1)
    c = arr["posenet_x"][:, F.POSENET_INPUT.slice("C")].astype(np.float64)
    from_dataset = F.baseline_control_from_control(c)
    local = quat_to_matrix(seq["local_rot"].astype(np.float64))
    glob, joints = forward_kinematics(local, seq["root_pos"].astype(np.float64), seq["rest_offsets"].astype(np.float64))
    _, yaw = F.root_frames(joints[:, 0], glob[:, 0])
    frames = np.arange(1, len(joints) - 1)
    active = np.any(c[:, :42].reshape(len(c), 2, -1) != 0, -1)
    assert active.any(1).sum() > 20
    hands = joints[frames][:, [JOINT_INDEX["L_Hand"], JOINT_INDEX["R_Hand"]]]
    rel_world = hands - seq["contact_points"].astype(np.float64)[None]
    rel_root = np.einsum("fij,fhi->fhj", rot_z(yaw[frames]), rel_world)     # R^T (palm - contact), as at run time
    runtime = F.baseline_control(rel_root, active)
    np.testing.assert_allclose(runtime, from_dataset, atol=1e-4)
    assert from_dataset[~active.any(1)].max() == 0.0


def test_seated_style_offsets_from_a_capture(capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "styles.npz"
    assert styles_main(["--capture", str(capture), "--out", str(out)]) == 0
    offsets = load_style_offsets(out)
    styles = {e["style"] for e in read_index(capture)["sequences"]}
    assert set(offsets) == styles
    for name, r in offsets.items():
        assert r.shape == (24, 3, 3)
        np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.tile(np.eye(3), (24, 1, 1)), atol=1e-5)
        assert np.allclose(np.linalg.det(r), 1.0, atol=1e-5), name
    assert load_style_offsets(tmp_path / "missing.npz") == {}


def test_train_the_baseline_and_roll_it_out(capture: Path, tmp_path: Path) -> None:
    from couch_addon.core.mesh_field import MeshField
    from couch_addon.core.nets import load_models
    from couch_addon.core.procedural_chairs import catalogue
    from couch_addon.core.rollout import is_baseline, make_scene, rollout
    from couch_addon.core.skeleton import make_body
    from model_export.training.train import main as train_main

    run = tmp_path / "baseline"
    assert train_main(["posenet", "--capture", str(capture), "--out", str(run), "--tiny", "--control", "baseline",
                       "--no-progress"]) == 0
    models = load_models(run / "couch_models.npz")
    assert is_baseline(models) and models.controlnet is None
    with pytest.raises(SystemExit):
        train_main(["all", "--capture", str(capture), "--out", str(run), "--tiny", "--control", "baseline"])
    chair = catalogue("heldout")[1]
    v, f, _ = chair.mesh()
    scene = make_scene(MeshField(v, f), np.zeros(4), np.array([0.0, 0.05, chair.seat_top + 0.15]),
                       np.array([[0.2, -0.1, chair.seat_top], [np.nan] * 3]))
    out = rollout(models, make_body(1.7), scene, np.array([0.0, -3.0]), np.pi, 90)
    assert np.isfinite(out["joints"]).all()


def test_fine_tune_posenet_with_noise_on_j(capture: Path, tmp_path: Path) -> None:
    import torch

    from model_export.training.train import main as train_main

    base, tuned = tmp_path / "base", tmp_path / "tuned"
    assert train_main(["posenet", "--capture", str(capture), "--out", str(base), "--tiny", "--epochs", "1",
                       "--no-progress"]) == 0
    assert train_main(["posenet", "--capture", str(capture), "--out", str(tuned), "--tiny", "--epochs", "1",
                       "--features", str(base / "features.npz"), "--init", str(base / "posenet.final.pt"),
                       "--j-noise", "0.5", "--no-progress"]) == 0
    a = torch.load(base / "posenet.final.pt", weights_only=False)["model"]
    b = torch.load(tuned / "posenet.final.pt", weights_only=False)["model"]
    assert a.keys() == b.keys() and any(not torch.equal(a[k], b[k]) for k in a)
    first = json.loads((tuned / "posenet.summary.json").read_text())["first_val_loss"]
    scratch = json.loads((base / "posenet.summary.json").read_text())["first_val_loss"]
    assert first < scratch            # it started from the trained weights, not from scratch
    with pytest.raises(SystemExit):
        train_main(["all", "--capture", str(capture), "--out", str(tuned), "--init", str(base / "posenet.final.pt")])


def test_rollout_training_rebuilds_c_as_the_rollout_does(capture: Path, tmp_path: Path) -> None:
    """The trainer's palms from J and the dataset's contacts give back the dataset's C key 0; a drift
    moves key 0 by the drift and fades out by 1 s; a tiny fine-tune changes the weights and exports."""
    import torch

    from couch_addon.core.nets import load_models
    from model_export.training.scheduled import fine_tune, palms, rebuilt_control, window_starts
    from model_export.training.train import main as train_main

    seq = next(generate(i, 3) for i in range(40) if generate(i, 3)["contact_mask"].all())
    arr = sequence_features(seq, stride=1)
    x, y, aux = arr["posenet_x"], arr["posenet_y"], arr["posenet_aux"]
    starts = window_starts(np.concatenate([x, x]), np.concatenate([y, y]), 5)     # one take twice
    n = len(x)
    assert np.array_equal(starts, np.r_[np.arange(n - 4), n + np.arange(n - 4)])  # no window across the seam
    on = aux[:, 12:14] > 0.5
    assert on.any(1).sum() > 20
    xt = torch.from_numpy(x.astype(np.float64))
    p = palms(xt[:, F.POSENET_INPUT.slice("J")], torch.from_numpy(aux[:, :6].astype(np.float64))).numpy()
    key0 = x[:, F.POSENET_INPUT.slice("C")][:, :42].reshape(n, 2, 7, 3)[:, :, 0]
    np.testing.assert_allclose((p - aux[:, 6:12].reshape(n, 2, 3))[on], key0[on], atol=2e-3)
    c = xt[:, F.POSENET_INPUT.slice("C")]
    pt = torch.from_numpy(p)
    same = rebuilt_control(c, pt, pt, torch.from_numpy(on.astype(np.float64)))
    assert torch.allclose(same, c)
    drift = torch.tensor([0.05, -0.02, 0.01], dtype=torch.float64)
    moved = rebuilt_control(c, pt + drift, pt, torch.from_numpy(on.astype(np.float64))).numpy()
    dk = (moved - c.numpy())[:, :42].reshape(n, 2, 7, 3)
    np.testing.assert_allclose(dk[on][:, 0], np.tile(drift.numpy(), (on.sum(), 1)), atol=1e-9)
    np.testing.assert_allclose(dk[on][:, 6], 0.0, atol=1e-9)
    assert np.all(dk[~on] == 0.0)

    base = tmp_path / "base"
    assert train_main(["all", "--capture", str(capture), "--out", str(base), "--tiny", "--epochs", "1",
                       "--no-progress", "--limit", "6"]) == 0
    out = fine_tune(capture, base, tmp_path / "ss", steps=4, windows=8, batch=4, sequences=6, tiny=True,
                    log=lambda s: None)
    models = load_models(out)
    assert models.posenet is not None and models.controlnet is not None and models.contactnet is not None
    a = torch.load(base / "posenet.final.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "ss" / "posenet.final.pt", weights_only=False)["model"]
    assert any(not torch.equal(a[k], b[k]) for k in a)
    summary = json.loads((tmp_path / "ss" / "scheduled.summary.json").read_text())
    assert summary["steps"] == 4 and np.isfinite(summary["last_palm_cm"])
    # The model file reads back into torch (it seeds fine-tunes) with the same weights, and the
    # assembling CLI rebuilds it array for array from its parts.
    from model_export.training.export import load_networks
    from model_export.training.export import main as export_main
    back, _ = load_networks(out, tiny=True)
    assert all(torch.equal(b[k], v) for k, v in back["posenet"].state_dict().items())
    again = tmp_path / "again.npz"
    assert export_main(["--posenet", str(out), "--controlnet", str(out), "--contactnet", str(out),
                        "--out", str(again)]) == 0
    with np.load(out) as x, np.load(again) as y:
        assert all(np.array_equal(x[k], y[k]) for k in x.files if k != "config/export")


def test_rollout_training_shifts_the_contact_the_plan_and_the_palm_target_together() -> None:
    """With the contacts moved by delta, a palm that follows the shifted target exactly gets C's key 0
    = the recorded key 0 minus delta (1 - phi), the same at every later key with that key's phase;
    the palm target moves by delta phi; the baseline's line starts at palm - (contact + delta)."""
    import torch

    from model_export.training.scheduled import AUX_PHASE, BaselineRolloutLoss, RolloutLoss, palms

    seq = next(generate(i, 3) for i in range(40) if generate(i, 3)["contact_mask"].all())
    arr = sequence_features(seq, stride=1)
    x = torch.from_numpy(arr["posenet_x"].astype(np.float64))
    aux = arr["posenet_aux"].astype(np.float64)
    c = x[:, F.POSENET_INPUT.slice("C")]
    phi = np.clip(c[:, 42:].numpy().reshape(len(c), 2, 7), 0, 1)
    aux = torch.from_numpy(np.concatenate([aux, (phi[:, :, 0] > 0.02), phi[:, :, 0]], 1))
    on = aux[:, 12:14] > 0.5
    assert on.any(1).sum() > 20 and (aux[:, AUX_PHASE] > 0.99).any() and ((aux[:, AUX_PHASE] < 0.01) & on).any()
    n = len(x)
    norm = {f"posenet/{k}": np.zeros(s) if "mean" in k else np.ones(s) for k, s in
            (("x_mean", F.POSENET_INPUT.size), ("x_std", F.POSENET_INPUT.size),
             ("y_mean", F.POSENET_OUTPUT.size), ("y_std", F.POSENET_OUTPUT.size))}
    loss = RolloutLoss(norm, 4, 1.0, contact_shift=0.1)
    delta = torch.tensor([[0.1, -0.05, 0.02], [-0.03, 0.08, 0.1]], dtype=torch.float64).expand(n, 2, 3)
    draw = {"gain": torch.ones(n, 2, 1, dtype=torch.float64), "delta": delta}
    j = x[:, F.POSENET_INPUT.slice("J")]
    p_rec = palms(j, aux[:, :6])
    shift = loss.palm_shift(aux, draw)
    assert torch.allclose(shift[on], (delta * aux[:, AUX_PHASE, None])[on])
    assert torch.all(shift[~on] == 0)
    # A palm exactly on the shifted path: j with the wrists moved by the palm's shift.
    jj = j.clone().reshape(n, F.NUM_JOINTS, 12)
    jj[:, [JOINT_INDEX["L_Wrist"], JOINT_INDEX["R_Wrist"]], :3] += shift
    c_new = loss.next_control(c, jj.reshape(n, -1), p_rec + shift, aux, draw)
    dk = (c_new - c)[:, :42].reshape(n, 2, 7, 3).numpy()
    want = -(delta.numpy()[:, :, None, :] * (1 - phi)[..., None])
    np.testing.assert_allclose(dk[on.numpy()], want[on.numpy()], atol=1e-9)
    assert np.all(dk[~on.numpy()] == 0.0)
    base = BaselineRolloutLoss(norm, 4, 1.0, contact_shift=0.1)
    line = base.next_control(c, j, p_rec, aux, {"delta": delta})[:, :42].reshape(n, 2, 7, 3)
    contact = aux[:, 6:12].reshape(n, 2, 3) + delta
    assert torch.allclose(line[:, :, 0][on], (p_rec - contact)[on], atol=1e-9)


def test_rollout_loss_scores_the_recording_by_the_shift_only() -> None:
    """A network that plays the recording back exactly has no MSE and no pelvis-height error; its
    palm misses by nothing with the contacts in place, and by the palm's shift (delta times the
    phase) when they move: following the recording is no longer the best answer."""
    import torch

    from model_export.training.scheduled import RolloutLoss, window_starts

    seq = next(generate(i, 3) for i in range(40) if generate(i, 3)["contact_mask"].all())
    arr = sequence_features(seq, stride=1)
    x = torch.from_numpy(arr["posenet_x"].astype(np.float64))
    y = torch.from_numpy(arr["posenet_y"].astype(np.float64))
    c = arr["posenet_x"][:, F.POSENET_INPUT.slice("C")]
    phi = np.clip(c[:, 42:].reshape(len(c), 2, 7)[:, :, 0], 0, 1)
    aux = torch.from_numpy(np.concatenate([arr["posenet_aux"], phi > 0.02, phi], 1).astype(np.float64))
    norm = {f"posenet/{k}": np.zeros(n) if "mean" in k else np.ones(n) for k, n in
            (("x_mean", F.POSENET_INPUT.size), ("x_std", F.POSENET_INPUT.size),
             ("y_mean", F.POSENET_OUTPUT.size), ("y_std", F.POSENET_OUTPUT.size))}
    steps = 20
    starts = window_starts(x.numpy(), y.numpy(), steps + 1)
    held = np.flatnonzero(phi[starts + 10].max(1) > 0.99)
    chosen = torch.from_numpy(starts[held[:4]])

    class Playback(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.k = 0

        def forward(self, _x: torch.Tensor) -> torch.Tensor:
            out = y[chosen + self.k]
            self.k += 1
            return out

    for shift in (0.0, 0.1):
        loss = RolloutLoss(norm, steps, 1.0, contact_shift=shift, shift_probability=1.0, pelvis_weight=1.0)
        _, parts = loss(Playback(), x, y, aux, chosen, torch.Generator().manual_seed(0))
        assert parts["mse"] == 0.0 and parts["pelvis_cm"] == 0.0
        if shift == 0.0:
            assert parts["palm_cm"] < 1e-6
        else:
            assert 1.0 < parts["palm_cm"] < 100 * shift * np.sqrt(3)


def test_rollout_training_drops_inputs_but_never_c() -> None:
    """While training, the experts' input dropout drops J and the trajectory but never C; in eval
    mode nothing is dropped."""
    import torch

    from model_export.training.export import make_model
    from model_export.training.scheduled import keep_control_out_of_dropout

    model = make_model("posenet", True)
    keep_control_out_of_dropout(model)
    model.train()
    rest = list(model.config.rest_indices)
    c_pos = [rest.index(i) for i in range(F.POSENET_INPUT.slice("C").start, F.POSENET_INPUT.slice("C").stop)]
    h = torch.ones(64, model.config.expert_input_size)
    out = model.dropout(h)
    assert torch.equal(out[:, c_pos], h[:, c_pos])
    others = np.setdiff1d(np.arange(h.shape[1]), c_pos)
    assert (out[:, others] == 0).float().mean() > 0.2          # about the configured 0.3
    model.eval()
    assert torch.equal(model.dropout(h), h)
