"""Training sets from captures, and the train CLI end to end on a tiny capture."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from couch_addon.core import features as F
from couch_addon.core.nets import load_models
from model_export.data.capture_format import events
from model_export.data.synth.__main__ import synthesize
from model_export.data.synth.sequence import generate
from model_export.training.dataset import contactnet_samples, new_chair_contactnet_samples, sequence_features
from model_export.training.train import main as train_main
from model_export.training.train import make_model


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cap")
    synthesize(out, 10, seed=11, workers=2, progress=False)
    return out


def test_pose_targets_are_the_next_frames_inputs() -> None:
    """Y_{i+1}'s pose block is exactly X_{i+1}'s: the network learns to produce its next input."""
    seq = generate(4, 2)
    arr = sequence_features(seq, stride=1)
    x, y = arr["posenet_x"], arr["posenet_y"]
    assert x.shape[1] == F.POSENET_INPUT.size and y.shape[1] == F.POSENET_OUTPUT.size
    assert np.isfinite(x).all() and np.isfinite(y).all()
    j_in, j_out = F.POSENET_INPUT.slice("J"), F.POSENET_OUTPUT.slice("J")
    np.testing.assert_allclose(y[:-1, j_out], x[1:, j_in], atol=1e-5)
    phi_in, phi_out = F.POSENET_INPUT.slice("Phi").start, F.POSENET_OUTPUT.slice("Phi").start
    # Phi's angle is the next input's; its first value is the phase in the sit segment and 0 elsewhere
    # (a walk cycle's wrap is not an input step).
    np.testing.assert_allclose(y[:-1, phi_out + 1:phi_out + 3], x[1:, phi_in + 1:phi_in + 3], atol=1e-6)
    ev = events(seq)
    frames = np.arange(2, len(x) + 1)                     # x[1:] are frames 2..: sequence_features' stride-1 frames
    sit = (frames >= ev["sit_start"]) & (frames < ev.get("stood", 10**9))
    np.testing.assert_allclose(x[1:, phi_in], np.where(sit, y[:-1, phi_out], 0.0), atol=1e-6)
    assert sit.any() and (~sit).any() and np.ptp(y[:-1, phi_out][~sit]) > 0.5    # walk cycles there
    assert np.abs(np.diff(x[:, phi_in])).max() < 0.1      # the input never jumps
    # The occupancy channel of I sees the chair (some voxels inside it).
    occ = x[:, F.POSENET_INPUT.slice("I")].reshape(len(x), 512, 4)[..., 3]
    assert occ.max() == pytest.approx(1.0) and occ.min() == 0.0


def test_control_windows_follow_the_hands() -> None:
    seq = next(generate(i, 2) for i in range(40) if generate(i, 2)["contact_type"] != "none")
    arr = sequence_features(seq)
    assert arr["controlnet_x"].shape[1:] == (60, F.CONTROLNET_INPUT.size)
    assert arr["controlnet_y"].shape[1:] == (60, F.CONTROLNET_OUTPUT.size)
    # Targets at frame f+1 start where the straight-line input at f+1 starts (both palm - contact).
    x, y, m = arr["controlnet_x"][0], arr["controlnet_y"][0], arr["controlnet_mask"][0]
    hand = int(np.argmax(m.any(0)))
    first_key_y = y[:-1, hand * 21:hand * 21 + 3]
    first_key_x = x[1:, hand * 21:hand * 21 + 3]
    np.testing.assert_allclose(first_key_y, first_key_x, atol=1e-5)


def test_contactnet_samples_are_box_relative_and_mirrored(capture: Path) -> None:
    data = contactnet_samples(capture)
    c = data["train_contactnet_contacts"]
    present = c[:, 6:] > 0.5
    coords = c[:, :6].reshape(-1, 2, 3)[present]
    assert np.all((coords > -0.05) & (coords < 1.05))  # on the chair, inside its box
    # Mirrored pairs: the second of each pair swaps hands and flips x within the (symmetric) box.
    a, b = c[0::2], c[1::2]
    np.testing.assert_array_equal(a[:, 6:], b[:, 6:][:, ::-1])


def test_contacts_on_new_chairs_are_on_the_surface_beside_the_sitter_and_in_reach() -> None:
    """ContactNet's extra samples: new chairs (none from either catalogue), every contact on the
    chair's surface, the left hand's on the sitter's left (+x) of the seat, the right's on the right,
    within the arm's reach of the seated shoulder, and the contact types about as often empty as
    in the capture (11 %)."""
    from couch_addon.core.procedural_chairs import catalogue
    from model_export.data.synth.contacts import contact_sample
    from model_export.data.synth.sequence import HOLD_REACH

    known = {c.chair_id for split in ("train", "heldout") for c in catalogue(split)}
    samples = [contact_sample(k, 3) for k in range(60)]
    assert not {s.chair.chair_id for s in samples} & known
    assert len({round(float(s.chair.spec.seat_height), 4) for s in samples}) > 40     # new shapes
    none = np.mean([not s.mask.any() for s in samples])
    assert 0.02 <= none <= 0.25
    for s in samples:
        for side in np.flatnonzero(s.mask):
            p = s.contacts[side]
            assert abs(float(s.chair.sdf(p[None])[0])) < 0.01
            assert (p[0] - s.seat[0]) * (1 if side == 0 else -1) > 0.05
            assert np.linalg.norm(p - s.seat) < HOLD_REACH * 1.2
    rows = new_chair_contactnet_samples(8, 3)
    assert len(rows["train_contactnet_condition"]) == 2 * sum(contact_sample(k, 3).mask.any() for k in range(8))
    c = rows["train_contactnet_contacts"]
    np.testing.assert_array_equal(c[0::2, 6:], c[1::2, 6:][:, ::-1])                  # mirrored pairs


def test_train_cli_tiny_end_to_end(capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert train_main(["all", "--capture", str(capture), "--out", str(out), "--tiny", "--no-progress"]) == 0
    for net in ("posenet", "controlnet", "contactnet"):
        assert (out / f"{net}_loss.png").stat().st_size > 5000
        summary = json.loads((out / f"{net}.summary.json").read_text())
        assert summary["best_val_loss"] <= summary["first_val_loss"]
    models = load_models(out / "couch_models.npz")
    # The numpy runtime reproduces the trained torch PoseNet on a real (unnormalised) input row.
    saved = torch.load(out / "posenet.final.pt", weights_only=False)
    net = make_model("posenet", tiny=True)
    net.load_state_dict(saved["model"])
    net.eval()
    with np.load(out / "features.npz") as d:
        x = d["val_posenet_x"][:4]
    with np.load(out / "posenet.norm.npz") as n:
        xm, xs, ym, ys = n["x_mean"], n["x_std"], n["y_mean"], n["y_std"]
    with torch.no_grad():
        ref = net(torch.from_numpy((x - xm) / xs)).numpy() * ys + ym
    np.testing.assert_allclose(models.posenet(x), ref, atol=1e-5, rtol=1e-5)
    # Resuming a finished run trains nothing more and keeps the export loadable.
    assert train_main(["contactnet", "--capture", str(capture), "--out", str(out), "--tiny", "--no-progress"]) == 0
    assert load_models(out / "couch_models.npz").contactnet is not None


def test_mix_in_weights_real_samples() -> None:
    """Real takes mix into the training set by weight; aligned arrays stay aligned, validation untouched."""
    from model_export.training.train import mix_in

    data = {"train_posenet_x": np.zeros((10, 2)), "train_posenet_y": np.zeros((10, 1)),
            "val_posenet_x": np.zeros((3, 2))}
    real = {"train_posenet_x": np.arange(40.0).reshape(20, 2), "train_posenet_y": np.arange(20.0)[:, None],
            "val_posenet_x": np.ones((5, 2))}
    mixed = mix_in(data, real, 2.5, seed=1)
    n = len(mixed["train_posenet_x"])
    assert n == len(mixed["train_posenet_y"])
    assert 10 + 40 < n < 10 + 60  # two full copies plus about half
    np.testing.assert_array_equal(mixed["train_posenet_x"][10:, 0] / 2, mixed["train_posenet_y"][10:, 0])
    assert mixed["val_posenet_x"].shape == (3, 2)
    assert len(mix_in(data, real, 0.0)["train_posenet_x"]) == 10
