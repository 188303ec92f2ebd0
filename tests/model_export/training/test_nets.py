"""The numpy runtime against the torch networks, the model file's checks, and the training loop."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from couch_addon.core.features import CONTACTNET_CONDITION, layout_fingerprint
from couch_addon.core.nets import FORMAT_VERSION, ModelFileError, load_models
from model_export.training import trainer
from model_export.training.contactnet import ContactNet, ContactNetConfig, ContactNetLoss
from model_export.training.controlnet import ControlNet, ControlNetConfig, ControlNetLoss
from model_export.training.export import export_models, write_npz
from model_export.training.posenet import PoseNet, PoseNetConfig, posenet_loss
from model_export.training.trainer import fit

COND = CONTACTNET_CONDITION.size  # chair occupancy 512 + bounds 6
ROOT = Path(__file__).resolve().parents[3]
TOL = 1e-5          # float32 weights: numpy and torch agree to rounding
TOL_FP16 = 1e-3     # float16 storage vs the float32 torch model, raw outputs of magnitude ~1 (measured 1e-4)
TINY_POSE = PoseNetConfig(num_experts=3, expert_hidden=(16, 16), gating_hidden=(8,), i_encoder=(16, 8),
                          e_encoder=(8, 4))
TINY_CONTROL = ControlNetConfig(hidden=16)
TINY_CONTACT = ContactNetConfig(hidden=(32, 32), latent=4)


def make_norm(rng: np.random.Generator, sizes: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
    norm = {}
    for net, (nx, ny) in sizes.items():
        norm[f"{net}/x_mean"] = rng.normal(size=nx).astype(np.float32)
        norm[f"{net}/x_std"] = rng.uniform(0.5, 2.0, nx).astype(np.float32)
        norm[f"{net}/y_mean"] = rng.normal(size=ny).astype(np.float32)
        norm[f"{net}/y_std"] = rng.uniform(0.5, 2.0, ny).astype(np.float32)
    return norm


def build(pose_cfg: PoseNetConfig | None = None, control_cfg: ControlNetConfig | None = None,
          contact_cfg: ContactNetConfig | None = None, seed: int = 0
          ) -> tuple[PoseNet, ControlNet, ContactNet, dict[str, np.ndarray]]:
    torch.manual_seed(seed)
    pose, control, contact = PoseNet(pose_cfg).eval(), ControlNet(control_cfg).eval(), ContactNet(contact_cfg).eval()
    norm = make_norm(np.random.default_rng(seed), {"posenet": (3974, 321), "controlnet": (68, 56),
                                                   "contactnet": (COND, 6)})
    return pose, control, contact, norm


def raw_input(norm: dict[str, np.ndarray], key: str, shape: tuple[int, ...], seed: int = 1) -> np.ndarray:
    z = np.random.default_rng(seed).normal(size=shape).astype(np.float32)
    return z * norm[f"{key}_std"] + norm[f"{key}_mean"]


def torch_posenet(model: PoseNet, norm: dict[str, np.ndarray], x_raw: np.ndarray) -> np.ndarray:
    xn = torch.from_numpy((x_raw - norm["posenet/x_mean"]) / norm["posenet/x_std"])
    with torch.no_grad():
        y = model(xn).numpy()
    return y * norm["posenet/y_std"] + norm["posenet/y_mean"]


@pytest.mark.parametrize("cfg", [TINY_POSE, None], ids=["tiny", "default"])
def test_posenet_numpy_matches_torch(tmp_path: Path, cfg: PoseNetConfig | None) -> None:
    pose, _, _, norm = build(pose_cfg=cfg)
    models = load_models(export_models(tmp_path / "m.npz", pose, None, None, norm, {}))
    x = raw_input(norm, "posenet/x", (6, 3974))
    expected = torch_posenet(pose, norm, x)
    got = models.posenet(x)
    assert got.dtype == np.float32 and got.shape == (6, 321)
    np.testing.assert_allclose(got, expected, atol=TOL, rtol=0)
    np.testing.assert_allclose(models.posenet(x[2]), expected[2], atol=TOL, rtol=0)  # batch 1 path
    assert models.controlnet is None and models.contactnet is None


def test_posenet_blending_equals_weight_blending() -> None:
    """Blending expert outputs is the same function as NSM's blending of the weights first."""
    torch.manual_seed(3)
    pose = PoseNet(TINY_POSE).eval()
    x = torch.randn(4, 3974)
    layer, h = pose.experts[0], torch.randn(4, TINY_POSE.expert_input_size)
    alpha = pose.gate(x)
    w = torch.einsum("bk,koi->boi", alpha, layer.weight)
    b = alpha @ layer.bias
    torch.testing.assert_close(layer(h, alpha), torch.einsum("boi,bi->bo", w, h) + b, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(alpha.sum(1), torch.ones(4))


def test_posenet_dropout_only_in_training() -> None:
    torch.manual_seed(0)
    pose = PoseNet(TINY_POSE)
    x = torch.randn(3, 3974)
    assert not torch.equal(pose.train()(x), pose(x))
    assert torch.equal(pose.eval()(x), pose(x))


def test_controlnet_steps_match_torch_sequence(tmp_path: Path) -> None:
    _, control, _, norm = build()
    models = load_models(export_models(tmp_path / "m.npz", None, control, None, norm, {}))
    x = raw_input(norm, "controlnet/x", (3, 20, 68))
    xn = torch.from_numpy((x - norm["controlnet/x_mean"]) / norm["controlnet/x_std"])
    with torch.no_grad():
        y, (h, c) = control(xn)
    expected = y.numpy() * norm["controlnet/y_std"] + norm["controlnet/y_mean"]
    cn = models.controlnet
    state = cn.init_state(3)
    single = cn.init_state(1)
    for t in range(20):
        out, state = cn.step(x[:, t], state)
        np.testing.assert_allclose(out, expected[:, t], atol=TOL, rtol=0)
        out1, single = cn.step(x[1, t], single)   # (68,) in, (56,) out
        np.testing.assert_allclose(out1, expected[1, t], atol=TOL, rtol=0)
    np.testing.assert_allclose(state.h, h.numpy(), atol=TOL, rtol=0)
    np.testing.assert_allclose(state.c, c.numpy(), atol=TOL, rtol=0)


def test_contactnet_decoder_matches_torch(tmp_path: Path) -> None:
    _, _, contact, norm = build()
    models = load_models(export_models(tmp_path / "m.npz", None, None, contact, norm, {"note": "x"}))
    cond = raw_input(norm, "contactnet/x", (COND,))
    z = np.random.default_rng(5).normal(size=(7, 16)).astype(np.float32)
    with torch.no_grad():
        cn = torch.from_numpy((cond - norm["contactnet/x_mean"]) / norm["contactnet/x_std"])
        out = contact.decode(cn.expand(7, -1), torch.from_numpy(z)).numpy()
    coords, prob = models.contactnet.decode(cond, z)
    np.testing.assert_allclose(coords, out[:, :6] * norm["contactnet/y_std"] + norm["contactnet/y_mean"],
                               atol=TOL, rtol=0)
    np.testing.assert_allclose(prob, 1 / (1 + np.exp(-out[:, 6:])), atol=TOL, rtol=0)
    a = models.contactnet.sample(cond, 5, np.random.default_rng(1))
    b = models.contactnet.sample(cond, 5, np.random.default_rng(1))
    assert a[0].shape == (5, 6) and a[1].shape == (5, 2)
    np.testing.assert_array_equal(a[0], b[0])
    assert models.config == {"note": "x"}
    coords_t, prob_t = contact.sample(cn, 5, torch.Generator().manual_seed(0))
    assert coords_t.shape == (5, 6) and bool(((prob_t > 0) & (prob_t < 1)).all())


def test_float16_storage(tmp_path: Path) -> None:
    pose, control, contact, norm = build()
    models = load_models(export_models(tmp_path / "m16.npz", pose, control, contact, norm, {}, float16=True))
    assert models.storage_dtype == "float16"
    n_params = sum(p.numel() for m in (pose, control, contact) for p in m.parameters())
    assert (tmp_path / "m16.npz").stat().st_size < 0.55 * 4 * n_params
    x = raw_input(norm, "posenet/x", (4, 3974))
    # Against the float32 model: within TOL_FP16 (float16 keeps ~3 significant digits per weight) ...
    np.testing.assert_allclose(models.posenet(x), torch_posenet(pose, norm, x), atol=TOL_FP16, rtol=0)
    # ... and against the same model with its weights rounded to float16, to float32 rounding.
    with torch.no_grad():
        for p in pose.parameters():
            p.copy_(p.half().float())
    np.testing.assert_allclose(models.posenet(x), torch_posenet(pose, norm, x), atol=TOL, rtol=0)


def rewrite(path: Path, **changes: np.ndarray) -> None:
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays.update(changes)
    write_npz(path, arrays)


def test_model_file_errors(tmp_path: Path) -> None:
    pose, control, contact, norm = build(TINY_POSE, TINY_CONTROL, TINY_CONTACT)
    good = export_models(tmp_path / "m.npz", pose, control, contact, norm, {})

    missing = tmp_path / "nope.npz"
    with pytest.raises(ModelFileError, match="does not exist") as e:
        load_models(missing)
    assert str(missing) in str(e.value) and "export" in str(e.value)

    wrong_version = tmp_path / "v.npz"
    wrong_version.write_bytes(good.read_bytes())
    rewrite(wrong_version, format_version=np.asarray(FORMAT_VERSION + 1))
    with pytest.raises(ModelFileError, match=f"format_version {FORMAT_VERSION + 1}.*format_version {FORMAT_VERSION}"):
        load_models(wrong_version)

    wrong_layout = tmp_path / "f.npz"
    wrong_layout.write_bytes(good.read_bytes())
    rewrite(wrong_layout, layout_fingerprint=np.asarray("0123456789abcdef"))
    with pytest.raises(ModelFileError, match=f"0123456789abcdef.*{layout_fingerprint()}"):
        load_models(wrong_layout)

    data = good.read_bytes()
    for i, blob in enumerate([data[: len(data) // 2], b"not a zip at all", data[:200] + b"\0" * 100 + data[300:]]):
        bad = tmp_path / f"bad{i}.npz"
        bad.write_bytes(blob)
        with pytest.raises(ModelFileError, match="corrupt") as e:
            load_models(bad)
        assert str(bad) in str(e.value)

    incomplete = tmp_path / "i.npz"
    with np.load(good) as f:
        write_npz(incomplete, {k: f[k] for k in f.files if k != "weights/posenet/experts.1.weight"})
    with pytest.raises(ModelFileError, match="incomplete"):
        load_models(incomplete)


def test_export_checks_norm(tmp_path: Path) -> None:
    pose, _, contact, norm = build(TINY_POSE, TINY_CONTROL, TINY_CONTACT)
    with pytest.raises(ValueError, match="contactnet/y_mean.*coordinates only"):
        export_models(tmp_path / "m.npz", None, None, contact, {**norm, "contactnet/y_mean": np.zeros(8)}, {})
    with pytest.raises(ValueError, match="posenet/x_std.*<= 0"):
        export_models(tmp_path / "m.npz", pose, None, None, {**norm, "posenet/x_std": np.zeros(3974)}, {})
    with pytest.raises(ValueError, match="missing"):
        export_models(tmp_path / "m.npz", pose, None, None, {k: v for k, v in norm.items() if "x_mean" not in k}, {})
    with pytest.raises(ValueError, match="unknown norm keys"):
        export_models(tmp_path / "m.npz", pose, None, None, {**norm, "posenet/xmean": np.zeros(3)}, {})
    a = export_models(tmp_path / "a.npz", pose, None, contact, norm, {"run": 1})
    b = export_models(tmp_path / "b.npz", pose, None, contact, norm, {"run": 1})
    assert a.read_bytes() == b.read_bytes()  # deterministic bytes
    with np.load(a, allow_pickle=False) as f:
        assert list(f["networks"]) == ["posenet", "contactnet"]
        assert json.loads(str(f["config/posenet"]))["num_experts"] == 3
        assert str(f["layout_fingerprint"]) == layout_fingerprint() and int(f["format_version"]) == FORMAT_VERSION
    assert not list(tmp_path.glob("*.tmp*"))


def test_core_nets_imports_no_torch() -> None:
    code = "import sys, couch_addon.core.nets; assert 'torch' not in sys.modules and 'bpy' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)


# --- losses -------------------------------------------------------------------------------------------------


def test_controlnet_loss_masks_hands_without_contact() -> None:
    torch.manual_seed(0)
    model = ControlNet(TINY_CONTROL)
    x, y = torch.randn(2, 5, 68), torch.randn(2, 5, 56)
    mask = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    loss_fn = ControlNetLoss(reg_weight=0.1)
    base, _ = loss_fn(model, {"x": x, "y": y, "mask": mask})
    y2 = y.clone()
    y2[..., 21:42] += 5.0       # the right hand's target positions
    y2[..., 49:56] += 5.0       # and its target phases
    other, _ = loss_fn(model, {"x": x, "y": y2, "mask": mask})
    assert torch.isclose(base, other)
    none, parts = loss_fn(model, {"x": x, "y": y, "mask": torch.zeros(2, 5, 2)})
    assert none.item() == 0.0 and parts["reg"] == 0.0
    # L_reg is measured in metres: h+ de-normalised with the y stats, h~ with the x stats.
    stats = {"x_mean": torch.zeros(68), "x_std": torch.full((68,), 2.0), "y_mean": torch.full((56,), 0.5),
             "y_std": torch.ones(56)}
    pred = torch.randn(2, 5, 56)
    x_line = x.clone()
    x_line[..., :42] = (pred[..., :42] + 0.5) / 2.0   # the same points in metres
    x_line[..., 2] += 0.3 / 2.0                       # left hand, key 0, z: 0.3 m off
    _, parts = ControlNetLoss(**stats)(lambda _x: (pred, None), {"x": x_line, "y": y, "mask": torch.ones(2, 2)})
    assert abs(parts["reg"] - 0.3 / 7 / 2) < 1e-4     # one of 7 keys of one of 2 hands


def test_controlnet_shifted_contacts_move_line_and_plan_together() -> None:
    """A hand still at phase 0 sees its line and its whole plan lose the shift (the contact moved,
    the palm not yet); a hand on its contact (phase 1) moved with it and sees nothing change; a hand
    without a contact is never touched; evaluation (model.eval()) is never shifted."""
    torch.manual_seed(0)
    stats = {"x_mean": torch.zeros(68), "x_std": torch.full((68,), 2.0), "y_mean": torch.zeros(56),
             "y_std": torch.full((56,), 0.5)}
    loss_fn = ControlNetLoss(**stats, contact_shift=0.1, shift_probability=1.0)
    x, y = torch.randn(3, 4, 68), torch.randn(3, 4, 56)
    x[..., 42:55], y[..., 42:49] = 0.0, 0.0                  # left hand: phase 0 now and at every key
    x[..., 55:68], y[..., 49:56] = 0.5, 2.0                  # right hand: phase 1 (raw = value x std)
    mask = torch.tensor([1.0, 1.0]).expand(3, 4, 2).clone()
    mask[2] = 0.0                                            # window 2: no contacts
    xs, ys = loss_fn.shifted(x, y, mask)
    line = ((xs - x)[..., :21] * 2.0).reshape(3, 4, 7, 3)    # metres
    plan = ((ys - y)[..., :21] * 0.5).reshape(3, 4, 7, 3)
    delta = -plan[:, 0, 0]                                   # (3, 3): one shift per window and hand
    assert torch.all(delta[:2].abs() <= 0.1) and torch.all(delta[:2].abs().sum(-1) > 0)
    u = torch.linspace(1.0, 0.0, 7)
    assert torch.allclose(line[:2], -delta[:2, None, None, :] * u[None, None, :, None], atol=1e-6)
    assert torch.allclose(plan[:2], -delta[:2, None, None, :].expand(2, 4, 7, 3), atol=1e-6)
    assert torch.equal(xs[..., 21:42], x[..., 21:42]) and torch.equal(ys[..., 21:42], y[..., 21:42])
    assert torch.equal(xs[2], x[2]) and torch.equal(ys[2], y[2])
    assert torch.equal(xs[..., 42:], x[..., 42:]) and torch.equal(ys[..., 42:], y[..., 42:])
    model = ControlNet(TINY_CONTROL).eval()
    a, _ = loss_fn(model, {"x": x, "y": y, "mask": mask})
    b, _ = ControlNetLoss(**stats)(model, {"x": x, "y": y, "mask": mask})
    assert torch.equal(a, b)


def test_controlnet_displaced_palm_moves_only_the_input_line_and_keeps_l_reg_on_the_recording() -> None:
    """A displaced palm moves the line's key 0 by the offset and its later keys by less (the line
    still ends on the contact), the same offset on every frame of a window; the target plan and the
    phases stay, a hand without a contact is never touched; L_reg is measured against the
    recorded line, so a plan on the recorded line costs no L_reg even in a displaced window."""
    torch.manual_seed(0)
    stats = {"x_mean": torch.zeros(68), "x_std": torch.full((68,), 2.0), "y_mean": torch.zeros(56),
             "y_std": torch.full((56,), 0.5)}
    loss_fn = ControlNetLoss(**stats, palm_noise=0.1, noise_probability=1.0)
    x = torch.randn(3, 4, 68)
    mask = torch.tensor([1.0, 0.0]).expand(3, 4, 2).clone()      # only the left hand has a contact
    xd = loss_fn.palm_displaced(x, mask)
    line = ((xd - x)[..., :21] * 2.0).reshape(3, 4, 7, 3)        # metres
    offset = line[:, :, 0]                                        # (3, 4, 3)
    assert torch.all(offset.abs() <= 0.1) and torch.all(offset.abs().sum(-1) > 0)
    assert torch.allclose(offset, offset[:, :1].expand(3, 4, 3), atol=1e-6)  # constant over a window
    u = torch.linspace(1.0, 0.0, 7)
    assert torch.allclose(line, offset[:, :, None, :] * u[None, None, :, None], atol=1e-6)
    assert torch.equal(xd[..., 21:], x[..., 21:])                 # right hand's line and all phases
    y = torch.zeros(3, 4, 56)
    y[..., :42] = x[..., :42] * 2.0 / 0.5                         # the plan lies on the recorded line
    wrapped = _FixedOutput(y, training=True)
    _, parts = loss_fn(wrapped, {"x": x, "y": y, "mask": mask})
    assert parts["reg"] < 1e-3 and parts["pos"] == 0.0
    assert not torch.equal(wrapped.seen, x)                       # the network saw the displaced line
    wrapped.eval()
    loss_fn(wrapped, {"x": x, "y": y, "mask": mask})
    assert torch.equal(wrapped.seen, x)                           # evaluation is never displaced


class _FixedOutput(torch.nn.Module):
    """A 'network' that returns a fixed output and remembers its input (training mode on)."""

    def __init__(self, out: torch.Tensor, training: bool) -> None:
        super().__init__()
        self.out, self.seen = out, None
        self.train(training)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, None]:
        self.seen = x
        return self.out, None


def test_contactnet_loss_ignores_absent_coordinates() -> None:
    torch.manual_seed(0)
    model = ContactNet(TINY_CONTACT).eval()
    cond = torch.randn(4, COND)
    contacts = torch.cat([torch.randn(4, 6), torch.tensor([[1.0, 0.0]] * 4)], 1)
    moved = contacts.clone()
    moved[:, 3:6] += 10.0      # the absent right hand's coordinates
    loss_fn = ContactNetLoss(beta=0.05)
    a, pa = loss_fn(model, {"condition": cond, "contacts": contacts})
    b, pb = loss_fn(model, {"condition": cond, "contacts": moved})
    assert torch.isclose(a, b) and pa["kl"] >= 0


# --- trainer ------------------------------------------------------------------------------------------------


def regression_data(n: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.zeros(n, 3974)
    x[:, :8] = torch.randn(n, 8, generator=g)   # the rest constant: nothing to memorise the samples by
    w = torch.randn(8, 321, generator=torch.Generator().manual_seed(99)) / 8 ** 0.5
    return {"x": x, "y": torch.tanh(x[:, :8] @ w) + 0.01 * torch.randn(n, 321, generator=g)}  # from J only


def test_fit_lowers_validation_loss(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = PoseNet(PoseNetConfig(num_experts=2, expert_hidden=(32,), gating_hidden=(8,), i_encoder=(32,),
                                  e_encoder=(32,), dropout=0.0))
    hist = fit(model, posenet_loss, regression_data(256, 1), regression_data(64, 2), epochs=6, batch_size=32,
               lr=3e-3, weight_decay=0.0, seed=0, out_dir=tmp_path, name="reg", progress=False, num_threads=1)
    assert hist["epoch"] == [1, 2, 3, 4, 5, 6]
    assert hist["val_loss"][-1] < 0.8 * hist["val_loss"][0], hist["val_loss"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["reg.best.pt", "reg.ckpt.pt", "reg_loss.png"]
    assert (tmp_path / "reg_loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def resume_run(out: Path, epochs: int, loss_fn=posenet_loss) -> tuple[PoseNet, dict[str, list[float]]]:
    torch.manual_seed(0)
    model = PoseNet(TINY_POSE)  # dropout 0.3: the dropout RNG must be restored too
    hist = fit(model, loss_fn, regression_data(96, 1), regression_data(32, 2), epochs=epochs, batch_size=16,
               lr=1e-3, weight_decay=0.01, seed=7, out_dir=out, name="pose", progress=False, num_threads=1,
               restart_period=2, plot=False)
    return model, hist


def test_resume_equals_uninterrupted_run(tmp_path: Path) -> None:
    (a := tmp_path / "a").mkdir()
    (b := tmp_path / "b").mkdir()
    full, full_hist = resume_run(a, 4)
    resume_run(b, 2)
    calls = {"n": 0}

    def killed_in_epoch_3(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # a kill mid-epoch: epoch 3's updates never reach the checkpoint
        return posenet_loss(model, batch)

    with pytest.raises(KeyboardInterrupt):
        resume_run(b, 4, killed_in_epoch_3)
    resumed, hist = resume_run(b, 4)
    for (k, v), (k2, v2) in zip(full.state_dict().items(), resumed.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(v, v2), k
    assert hist["train_loss"] == full_hist["train_loss"] and hist["val_loss"] == full_hist["val_loss"]
    assert hist["lr"] == full_hist["lr"] and hist["epoch"] == [1, 2, 3, 4]


def test_checkpoints_are_written_atomically(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    replaced: list[tuple[str, str]] = []
    real_replace = os.replace

    def spy(src: str | Path, dst: str | Path) -> None:
        replaced.append((Path(src).name, Path(dst).name))
        real_replace(src, dst)

    monkeypatch.setattr(trainer.os, "replace", spy)
    model, _ = resume_run(tmp_path, 1)
    assert ("pose.ckpt.pt" in {d for _, d in replaced}) and all(".tmp" in s for s, _ in replaced)
    good = (tmp_path / "pose.ckpt.pt").read_bytes()

    real_save = torch.save

    def dies_while_writing(obj: object, f: str | Path) -> None:
        Path(f).write_bytes(b"half a checkpoint")
        raise KeyboardInterrupt

    monkeypatch.setattr(trainer.torch, "save", dies_while_writing)
    with pytest.raises(KeyboardInterrupt):
        resume_run(tmp_path, 2)
    assert (tmp_path / "pose.ckpt.pt").read_bytes() == good   # the last complete checkpoint survives
    assert list(tmp_path.glob("*.tmp*"))                       # the partial file has a temporary name ...
    monkeypatch.setattr(trainer.torch, "save", real_save)
    _, hist = resume_run(tmp_path, 2)
    assert hist["epoch"] == [1, 2]
    assert not list(tmp_path.glob("*.tmp*"))                   # ... and the next run removes it


def test_fit_sequences_with_lengths(tmp_path: Path) -> None:
    torch.manual_seed(0)
    n, t = 12, 9
    data = {"x": torch.randn(n, t, 68), "y": torch.randn(n, t, 56), "mask": torch.ones(n, t, 2),
            "length": torch.randint(3, t + 1, (n,))}
    batch = trainer._take(data, [0, 1, 2], torch.device("cpu"), sequence=True)
    longest = int(data["length"][:3].max())
    assert batch["x"].shape == (3, longest, 68) and "length" not in batch
    assert torch.equal(batch["valid"].sum(1), data["length"][:3])
    hist = fit(ControlNet(TINY_CONTROL), ControlNetLoss(), data, data, epochs=2, batch_size=4, lr=1e-3,
               weight_decay=0.0, seed=0, out_dir=tmp_path, name="ctrl", progress=False, sequence_batches=True,
               num_threads=1, plot=False)
    assert set(hist) >= {"train/pos", "train/phase", "train/reg", "val/reg"} and len(hist["val/pos"]) == 2
    with pytest.raises(ValueError, match="sequence_batches"):
        fit(ControlNet(TINY_CONTROL), ControlNetLoss(), {"x": torch.randn(4, 9, 68), "y": torch.randn(4, 7, 56)},
            None, epochs=1, batch_size=2,
            lr=1e-3, weight_decay=0.0, seed=0, out_dir=tmp_path, name="bad", progress=False, sequence_batches=True)


DDP_SCRIPT = """
import json, os, sys, torch
from model_export.training.contactnet import ContactNet, ContactNetConfig, ContactNetLoss
from model_export.training.trainer import fit
torch.manual_seed(0)
g = torch.Generator().manual_seed(0)
data = {"condition": torch.randn(40, ContactNetConfig().condition_size, generator=g),
        "contacts": torch.cat([torch.randn(40, 6, generator=g), torch.ones(40, 2)], 1)}
model = ContactNet(ContactNetConfig(hidden=(16,), latent=2))
hist = fit(model, ContactNetLoss(), data, data, epochs=2, batch_size=8, lr=1e-3, weight_decay=0.0, seed=0,
           out_dir=sys.argv[1], name="ddp", progress=False, num_threads=1, plot=False)
total = sum(float(p.sum()) for p in model.parameters())
with open(os.path.join(sys.argv[2], f"rank{os.environ['RANK']}.json"), "w") as f:
    json.dump({"val": hist["val_loss"], "weights": total}, f)
"""


def test_fit_under_torchrun_ddp(tmp_path: Path) -> None:
    script = tmp_path / "ddp.py"
    script.write_text(textwrap.dedent(DDP_SCRIPT))
    (out := tmp_path / "out").mkdir()
    (res := tmp_path / "res").mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                          str(script), str(out), str(res)], cwd=ROOT, env=env, timeout=120, capture_output=True,
                         text=True)
    assert run.returncode == 0, run.stderr[-4000:]      # torchrun's own error, not only its exit status
    r0, r1 = (json.loads((res / f"rank{r}.json").read_text()) for r in (0, 1))
    assert r0 == r1                                    # same weights and the same (all-reduced) losses
    assert sorted(p.name for p in out.iterdir()) == ["ddp.best.pt", "ddp.ckpt.pt"]   # rank 0 only, no clashes
