"""Train PoseNet over its own rollouts, so that following the control signal C is the lowest loss.

    python -m model_export.training.scheduled --capture data/capture --base couch_addon/weights/couch_models.npz \\
        --out runs/rollout [--steps 45] [--windows 6000] [--sequences 450] [--controlnet-loop --steps 130]

Teacher-forced, one frame ahead, C adds almost nothing (the pose's own velocity predicts the next
palm to 0.35 cm), so PoseNet learned to ignore it. Here each sample is a run of `--steps`
consecutive frames (1.5 s by default, as long as a reach) where every frame after the first is fed
the network's own J, and C is rebuilt the way the rollout builds it: key 0 is the network's own
palm relative to the contact (its drift included), the later keys the recorded plan with that drift
fading out over the second. A palm term on the frames that reach for or hold a contact, windows
with contacts drawn more often, C kept out of input dropout and a teacher-forced batch in every
step (to keep the motion's diversity) make the rest. Grounding as the rollout does it: standing,
the network's lower foot is put on the floor, handed over to the seat by the sit phase.

Shifted contacts (`--contact-shift`, issue 11): even over rollouts, the recorded contact can be
guessed from the chair and the motion so far, and PoseNet kept ignoring C's positions (control
response 0.02). Each window's contacts therefore move by a random offset (up to 12 cm per axis in
the root frame, 3 windows in 4), C is the plan of a palm that ends on the moved contact, and the
palm target moves with it by the hand's phase: the contact is now only in C. A pelvis-height term
in metres (`--pelvis-weight`) keeps the body on the seat: in the mean MSE a 6 cm hover cost
almost nothing beside the palm term, and after the shifted-contact training the seated pelvis
hovered 6.5 cm above the goal.

ControlNet in the loop (`--controlnet-loop`, issue 11, session 6): given the recorded plan PoseNet
follows a moved contact 0.82-0.93, but in the closed loop it got 0.38, because what it meets there
is not the recorded plan: ControlNet replans every frame from PoseNet's own palm, with its own
timing (its phases differ from the recording's), from an LSTM state built since the control
switched on. `ControlLoopLoss` runs that loop in training: ControlNet (frozen) is warmed up from the
frame the control switched on, windows start before a reach and run through the hold (130 frames
= 3.7 s from 5-30 frames before the reach), C is what `rollout.posenet_input` makes of the plan, and
the palm term follows ControlNet's timing (see the class).

`--base` is a run folder (``posenet.final.pt`` + ``*.norm.npz``) or an exported model file; the
export in OUT/couch_models.npz takes ControlNet and ContactNet from `--others` (a run folder or a
model file, default: the base).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from couch_addon.core import features as F
from couch_addon.core.skeleton import JOINT_INDEX, PARENTS
from model_export.training.dataset import build
from model_export.training.export import export_models, load_networks

J_IN, J_OUT = F.POSENET_INPUT.slice("J"), F.POSENET_OUTPUT.slice("J")
C_IN = F.POSENET_INPUT.slice("C")
WRISTS = (JOINT_INDEX["L_Wrist"], JOINT_INDEX["R_Wrist"])
FEET = (JOINT_INDEX["L_Foot"], JOINT_INDEX["R_Foot"])
KEYS = len(F.CONTROL_OFFSETS)
PALM_SCALE = 0.05          # m: a palm error of 5 cm costs as much as one unit of normalised MSE
PHI_OUT = F.POSENET_OUTPUT.slice("Phi").start                      # the next frame's phase
SIT_LABEL = F.POSENET_INPUT.slice("T").start + F.PIVOT * F.T_KEY + 6   # its action "sit" soft label
# Columns of the aux rows: the dataset's palm offsets 0:6, contacts in the root frame 6:12, active
# hands 12:14; `fine_tune` appends reach-or-hold flags 14:16 and the recorded hand phases 16:18.
AUX_ACTIVE, AUX_REACH, AUX_PHASE = slice(12, 14), slice(14, 16), slice(16, 18)


def window_starts(x: np.ndarray, y: np.ndarray, steps: int) -> np.ndarray:
    """Indices i where samples i .. i+steps-1 are consecutive frames of one sequence (sample k+1's
    J input is sample k's J target, which holds exactly inside a sequence)."""
    follows = consecutive(x, y)[1:]                     # follows[i]: sample i+1 follows sample i
    run = np.zeros(len(x), np.int64)
    for i in range(len(follows) - 1, -1, -1):
        run[i] = run[i + 1] + 1 if follows[i] else 0
    return np.flatnonzero(run >= steps - 1)


def sixd_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3), the same Gram-Schmidt as `core.skeleton.sixd_to_matrix` (columns)."""
    a = torch.nn.functional.normalize(d6[..., 0:3], dim=-1)
    b = d6[..., 3:6] - (a * d6[..., 3:6]).sum(-1, keepdim=True) * a
    b = torch.nn.functional.normalize(b, dim=-1)
    return torch.stack([a, b, torch.cross(a, b, dim=-1)], -1)


def palms(j: torch.Tensor, hand_offsets: torch.Tensor) -> torch.Tensor:
    """(B, 2, 3) palms in the root frame from a J block (B, 264) and the palm offsets (B, 6): the
    wrist's position plus its global rotation applied to the palm's rest offset (the FK step)."""
    jj = j.reshape(len(j), F.NUM_JOINTS, 12)[:, list(WRISTS)]
    rot = sixd_to_matrix(jj[..., 3:9])
    return jj[..., :3] + (rot @ hand_offsets.reshape(-1, 2, 3, 1))[..., 0]


def rebuilt_control(c_rec: torch.Tensor, palm_own: torch.Tensor, palm_rec: torch.Tensor,
                    active: torch.Tensor) -> torch.Tensor:
    """C with key 0 from the network's own palm and the plan's later keys shifted by its drift,
    fading to the recorded plan at 1 s (as ControlNet replans from wherever the palm is)."""
    fade = torch.linspace(1.0, 0.0, KEYS)[None, None, :, None]
    drift = ((palm_own - palm_rec) * active[..., None])[:, :, None, :] * fade       # (B, 2, 7, 3)
    c = c_rec.clone()
    c[:, :42] = c_rec[:, :42] + drift.reshape(len(c), 42)
    return c


class RolloutLoss:
    """Normalised MSE over a rollout of `steps` frames with the network's own J and C fed back,
    plus the palm term on contact frames."""

    def __init__(self, norm: dict[str, np.ndarray], steps: int, palm_weight: float,
                 contact_shift: float = 0.0, shift_probability: float = 0.75, pelvis_weight: float = 0.0) -> None:
        t = {k: torch.from_numpy(norm[f"posenet/{k}"]) for k in ("x_mean", "x_std", "y_mean", "y_std")}
        self.xm, self.xs, self.ym, self.ys = t["x_mean"], t["x_std"], t["y_mean"], t["y_std"]
        self.steps, self.palm_weight = steps, palm_weight
        self.contact_shift, self.shift_probability = contact_shift, shift_probability
        self.pelvis_weight = pelvis_weight

    def __call__(self, model: torch.nn.Module, xn: torch.Tensor, yn: torch.Tensor, aux: torch.Tensor,
                 starts: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        b = len(starts)
        draw = self.window_draw(b, gen)
        x = xn[starts].clone()
        mse_sum = palm_sum = pelvis_sum = torch.zeros(())
        palm_err = []
        for k in range(self.steps):
            idx = starts + k
            pred = model(x)
            mse_sum = mse_sum + torch.nn.functional.mse_loss(pred, yn[idx])
            j_pred = pred[:, J_OUT] * self.ys[J_OUT] + self.ym[J_OUT]
            j_rec = yn[idx, J_OUT] * self.ys[J_OUT] + self.ym[J_OUT]
            a = aux[idx + 1]
            reach = a[:, AUX_REACH]                                            # reaching for or holding
            target = palms(j_rec, a[:, :6]) + self.palm_shift(a, draw)
            d = (palms(j_pred, a[:, :6]) - target).norm(dim=-1)                 # (B, 2)
            palm_sum = palm_sum + ((d / PALM_SCALE) ** 2 * reach).sum() / reach.sum().clamp(min=1.0)
            palm_err.append((d * reach).sum().item() / max(reach.sum().item(), 1.0))
            # The pelvis height in metres: in the mean MSE over 321 outputs a seated pelvis 6 cm above
            # the seat costs almost nothing beside the palm term, and the body learned to hover.
            pelvis_sum = pelvis_sum + (((j_pred[:, 2] - j_rec[:, 2]) / PALM_SCALE) ** 2).mean()
            if k + 1 == self.steps:
                break
            # Grounding as rollout.apply_output does it: standing, the lower foot on the floor; sitting,
            # handed over to the seat by the sit phase (none once seated, where the body is its own).
            jj = j_pred.reshape(b, F.NUM_JOINTS, 12)
            low_rec = j_rec.reshape(b, F.NUM_JOINTS, 12)[:, list(FEET), 2].min(1).values
            phase = (yn[idx, PHI_OUT] * self.ys[PHI_OUT] + self.ym[PHI_OUT]).clamp(0, 1)
            sitting = (xn[idx + 1, SIT_LABEL] * self.xs[SIT_LABEL] + self.xm[SIT_LABEL]) > 0.5
            weight = torch.where(sitting, 1.0 - phase, 1.0)
            shift = (low_rec - jj[:, list(FEET), 2].min(1).values.detach()) * weight
            j_fed = torch.cat([jj[..., :2], jj[..., 2:3] + shift[:, None, None], jj[..., 3:]], -1).reshape(b, -1)
            x = xn[idx + 1].clone()
            x[:, J_IN] = (j_fed - self.xm[J_IN]) / self.xs[J_IN]
            c = self.next_control(xn[idx + 1, C_IN] * self.xs[C_IN] + self.xm[C_IN], j_fed, target, a, draw)
            x[:, C_IN] = (c - self.xm[C_IN]) / self.xs[C_IN]
        loss = (mse_sum + self.palm_weight * palm_sum + self.pelvis_weight * pelvis_sum) / self.steps
        return loss, {"mse": mse_sum.item() / self.steps, "palm_cm": 100 * float(np.mean(palm_err)),
                      "pelvis_cm": 100 * PALM_SCALE * float(np.sqrt(pelvis_sum.item() / self.steps))}

    def window_draw(self, b: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
        """Per-window randomness: a gain on the hands' phases (ControlNet's run lower than the
        data's) and the contacts' shift (B, 2, 3), in the root frame, zero for unshifted windows."""
        return {"gain": 0.75 + 0.3 * torch.rand(b, 2, 1, generator=gen), "delta": self.contact_delta(b, gen)}

    def contact_delta(self, b: int, gen: torch.Generator) -> torch.Tensor:
        delta = (2 * torch.rand(b, 2, 3, generator=gen) - 1) * self.contact_shift
        return delta * (torch.rand(b, 2, 1, generator=gen) < self.shift_probability)

    def palm_shift(self, a: torch.Tensor, draw: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, 2, 3) how far the shifted contacts move the recorded palm: delta times the hand's
        recorded phase (0 before the reach, 1 on the contact), for hands with a contact."""
        return draw["delta"] * (a[:, AUX_PHASE] * a[:, AUX_ACTIVE])[..., None]

    def next_control(self, c_rec: torch.Tensor, j_fed: torch.Tensor, palm_target: torch.Tensor, a: torch.Tensor,
                     draw: dict[str, torch.Tensor]) -> torch.Tensor:
        """C of the next frame for the shifted contacts, rebuilt from the network's own palm and the
        palm's (shifted) target (see `rebuilt_control`): the recorded plan's keys lose
        delta * (1 - phi), the plan of a palm that ends delta further."""
        b = len(c_rec)
        phi = c_rec[:, 42:].reshape(b, 2, KEYS).clamp(0, 1)
        on = a[:, AUX_ACTIVE]
        c_shift = c_rec.clone()
        plan_shift = draw["delta"][:, :, None, :] * (1 - phi)[..., None] * on[:, :, None, None]
        c_shift[:, :42] = c_rec[:, :42] - plan_shift.reshape(b, 42)
        c = rebuilt_control(c_shift, palms(j_fed, a[:, :6]), palm_target, on)
        c[:, 42:] = (c[:, 42:].reshape(b, 2, KEYS) * draw["gain"]).reshape(b, 14)
        return c


def keep_control_out_of_dropout(model: torch.nn.Module) -> None:
    """The experts' input dropout never drops C: the control must always be there to be followed."""
    rest = list(model.config.rest_indices)
    c_pos = torch.tensor([rest.index(i) for i in range(C_IN.start, C_IN.stop)])
    drop = model.dropout

    class KeepControl(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.drop = drop            # a submodule, so train()/eval() reach it

        def forward(self, h: torch.Tensor) -> torch.Tensor:
            out = self.drop(h)
            if self.training and h.shape[1] == model.config.expert_input_size:
                out = out.clone()
                out[:, c_pos] = h[:, c_pos]
            return out

    model.dropout = KeepControl()


def windows_with(frames: np.ndarray, starts: np.ndarray, steps: int) -> np.ndarray:
    """Which windows (frames starts .. starts + steps - 1) contain a frame marked in `frames` (N,)."""
    csum = np.concatenate([[0], np.cumsum(frames.astype(np.int64))])
    return (csum[starts + steps] - csum[starts]) > 0


def contact_windows(aux: np.ndarray, starts: np.ndarray, steps: int) -> np.ndarray:
    """Which windows contain a frame where a hand is on (reaching, holding, releasing)."""
    return windows_with(aux[:, AUX_REACH].any(1), starts, steps)


PHI_IN = F.POSENET_INPUT.slice("Phi").start                       # the sit phase PoseNet reads (0 outside)
PELVIS_VZ = F.POSENET_INPUT.slice("J").start + 11                  # the pelvis's vertical velocity in J
TRANSITION_SPEED = 0.1     # m/s: the pelvis rises or sinks faster than this inside the sit segment
TRANSITION_PAD = 15        # frames either side: the trunk leans before the pelvis moves


def transition_frames(x: np.ndarray, follows: np.ndarray, kind: str = "both") -> np.ndarray:
    """(N,) the frames of a sit-down or stand-up (raw features): inside the sit segment with the
    pelvis moving vertically (`kind` "stand_up": rising only), widened by TRANSITION_PAD frames
    within the sequence. A stand-up is 1 s
    of a 17 s take, so drawn uniformly it is 2-3 % of the frames; its lean was not learned (issue 12:
    teacher-forced, one frame ahead, the shipped file's stand-up peak lean was 13 degrees short)."""
    vz = x[:, PELVIS_VZ] if kind == "stand_up" else np.abs(x[:, PELVIS_VZ])
    core = (x[:, PHI_IN] > 0) & (vz > TRANSITION_SPEED)
    seq = np.cumsum(~follows)                                   # sequence number of every frame
    out = core.copy()
    for shift in range(1, TRANSITION_PAD + 1):
        out[shift:] |= core[:-shift] & (seq[shift:] == seq[:-shift])
        out[:-shift] |= core[shift:] & (seq[:-shift] == seq[shift:])
    return out


def fine_tune(capture: Path, base: Path, out: Path, *, others: Path | None = None, steps: int = 45,
              windows: int = 6000, sequences: int = 450, lr: float = 2e-4, batch: int = 32,
              palm_weight: float = 0.5, contact_oversample: float = 3.0, teacher_weight: float = 0.5,
              contact_shift: float = 0.12, pelvis_weight: float = 1.0, seed: int = 0, tiny: bool = False,
              control: str = "couch", features: Path | None = None, controlnet_loop: bool = False,
              reach_before: tuple[int, int] = (5, 30), transition_oversample: float = 1.0,
              transitions: str = "both", log=print) -> Path:
    """Fine-tune BASE's PoseNet on `windows` rollout windows; export OUT/couch_models.npz."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    out.mkdir(parents=True, exist_ok=True)
    base_models, norm = load_networks(base, tiny)
    if features is not None:
        with np.load(features) as f:
            data = {k: f[k] for k in ("train_posenet_x", "train_posenet_y", "train_posenet_aux")}
    else:
        data = build(capture, stride=1, limit=sequences, progress=False)
    x, y, aux = data["train_posenet_x"], data["train_posenet_y"], data["train_posenet_aux"]
    del data
    # Frames where a hand reaches for, holds or lets go of its contact (its phase in C is on).
    phi_now = np.clip(x[:, C_IN][:, 42:].reshape(len(x), 2, KEYS)[:, :, 0], 0.0, 1.0)
    aux = np.concatenate([aux, (phi_now > 0.02).astype(np.float32), phi_now.astype(np.float32)], 1)
    if control == "baseline":
        x[:, C_IN] = F.baseline_control_from_control(x[:, C_IN]).astype(x.dtype)
        # The baseline's C means something else than COUCH's: normalise it by its own statistics.
        c = x[:, C_IN].astype(np.float64)
        std = c.std(0)
        norm["posenet/x_mean"] = norm["posenet/x_mean"].copy()
        norm["posenet/x_std"] = norm["posenet/x_std"].copy()
        norm["posenet/x_mean"][C_IN] = c.mean(0)
        norm["posenet/x_std"][C_IN] = np.where(std < 1e-3, 1.0, std)
    starts = window_starts(x, y, steps + 1)
    if not len(starts):
        raise SystemExit(f"no runs of {steps + 1} consecutive frames in {capture}")
    on_frame = None
    follows = consecutive(x, y)
    if controlnet_loop:
        starts, on_at = reach_windows(follows, aux, starts, reach_before)
        if not len(starts):
            raise SystemExit(f"no window of {steps + 1} frames starts {reach_before} frames before a reach")
        on_frame = np.zeros(len(x), np.int64)
        on_frame[starts] = on_at
    has_contact = contact_windows(aux, starts, steps)
    weights = np.where(has_contact, contact_oversample, 1.0)
    # Sit-downs and stand-ups drawn `transition_oversample` times as often, in the rollout windows
    # and in the teacher-forced frames (half of those from transitions when oversampled).
    transition = transition_frames(x, follows, transitions)
    has_transition = windows_with(transition, starts, steps)
    weights = weights * np.where(has_transition, transition_oversample, 1.0)
    weights /= weights.sum()
    transition_idx = np.flatnonzero(transition)
    x -= norm["posenet/x_mean"]
    x /= norm["posenet/x_std"]
    xn = torch.from_numpy(x)
    yn = torch.from_numpy((y - norm["posenet/y_mean"]) / norm["posenet/y_std"])
    auxt = torch.from_numpy(aux)
    model = base_models["posenet"]
    keep_control_out_of_dropout(model)
    if control == "baseline":
        loss_fn = BaselineRolloutLoss(norm, steps, palm_weight, contact_shift, pelvis_weight=pelvis_weight)
    elif controlnet_loop:
        if "controlnet" not in base_models:
            raise SystemExit(f"{base} holds no ControlNet to put in the loop")
        loss_fn = ControlLoopLoss(norm, steps, palm_weight, base_models["controlnet"], contact_shift,
                                  pelvis_weight=pelvis_weight)
        loss_fn.on_frame = torch.from_numpy(on_frame)
    else:
        loss_fn = RolloutLoss(norm, steps, palm_weight, contact_shift, pelvis_weight=pelvis_weight)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    rng = np.random.default_rng(seed)
    n_batches = max(1, windows // batch)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, n_batches)
    log(f"{len(starts)} windows of {steps} frames ({has_contact.mean():.0%} with a contact, "
        f"{has_transition.mean():.0%} with a sit-down or stand-up), {n_batches} batches of {batch}")
    history: dict[str, list[float]] = {"loss": [], "mse": [], "palm_cm": [], "pelvis_cm": [], "teacher": []}
    if controlnet_loop:
        history["hold_cm"] = []
    first = 0
    checkpoint = out / "posenet.rollout.pt"
    if checkpoint.exists():                      # resume where a stopped run left off
        saved = torch.load(checkpoint, map_location="cpu", weights_only=False)
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        first, history = saved["step"], saved["history"]
        rng = np.random.default_rng([seed, first])
        log(f"resumed at batch {first}")
    t0 = time.time()
    model.train()
    for step in range(first, n_batches):
        chosen = torch.from_numpy(rng.choice(starts, size=batch, p=weights))
        loss, parts = loss_fn(model, xn, yn, auxt, chosen, gen)
        tf_idx = rng.integers(0, len(xn), size=4 * batch)
        if transition_oversample > 1.0 and len(transition_idx):
            tf_idx[: 2 * batch] = rng.choice(transition_idx, size=2 * batch)
        tf_idx = torch.from_numpy(tf_idx)
        teacher = torch.nn.functional.mse_loss(model(xn[tf_idx]), yn[tf_idx])
        total = loss + teacher_weight * teacher
        opt.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        for k, v in (("loss", float(loss.detach())), ("mse", parts["mse"]), ("palm_cm", parts["palm_cm"]),
                     ("pelvis_cm", parts["pelvis_cm"]), ("teacher", float(teacher.detach())),
                     ("hold_cm", parts.get("hold_cm", 0.0))):
            if k in history:
                history[k].append(v)
        if (step + 1) % 25 == 0 or step + 1 == n_batches:
            recent = {k: float(np.mean(v[-25:])) for k, v in history.items()}
            log(f"batch {step + 1}/{n_batches}: rollout {recent['loss']:.4f} (mse {recent['mse']:.4f}, palm "
                f"{recent['palm_cm']:.2f} cm on contact frames, "
                + (f"{recent['hold_cm']:.2f} cm off the contact where ControlNet holds, " if controlnet_loop else "")
                + f"pelvis height {recent['pelvis_cm']:.2f} cm RMS), "
                f"teacher {recent['teacher']:.4f}, "
                f"{time.time() - t0:.0f} s")
            tmp = checkpoint.with_suffix(".tmp")
            torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                        "step": step + 1, "history": history}, tmp)
            tmp.replace(checkpoint)
    model.eval()
    torch.save({"model": model.state_dict(), "config": model.config}, out / "posenet.final.pt")
    np.savez(out / "posenet.norm.npz", **{k.split("/")[1]: v for k, v in norm.items() if k.startswith("posenet/")})
    other_models, other_norm = load_networks(others, tiny) if others is not None else (base_models, norm)
    norm_all = {**{k: v for k, v in other_norm.items() if not k.startswith("posenet/")},
                **{k: v for k, v in norm.items() if k.startswith("posenet/")}}
    summary = {"base": str(base), "others": str(others or base), "steps": steps, "windows": windows,
               "sequences": sequences, "palm_weight": palm_weight, "teacher_weight": teacher_weight,
               "contact_shift": contact_shift, "pelvis_weight": pelvis_weight, "controlnet_loop": controlnet_loop,
               "transition_oversample": transition_oversample, "transitions": transitions,
               "reach_before": list(reach_before) if controlnet_loop else None,
               "seconds": round(time.time() - t0, 1), "control": control,
               "last_rollout_loss": float(np.mean(history["loss"][-25:])),
               "last_palm_cm": float(np.mean(history["palm_cm"][-25:])),
               "last_hold_cm": float(np.mean(history["hold_cm"][-25:])) if controlnet_loop else None}
    (out / "scheduled.summary.json").write_text(json.dumps(summary, indent=1))
    nets = {"controlnet": None, "contactnet": None} if control == "baseline" else \
        {n: other_models.get(n) for n in ("controlnet", "contactnet")}
    norm_all = {k: v for k, v in norm_all.items() if k.split("/")[0] == "posenet" or nets.get(k.split("/")[0])}
    return export_models(out / "couch_models.npz", model, nets["controlnet"], nets["contactnet"], norm_all,
                         {"trained_on": str(capture), "fine_tuned": summary, "tiny": tiny, "control": control})


class BaselineRolloutLoss(RolloutLoss):
    """The NSM+Control baseline trained the same way: its C (the straight line palm -> contact and
    on/off flags) is rebuilt from its own palm every frame, as the rollout builds it, towards the
    same shifted contacts."""

    def window_draw(self, b: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
        return {"delta": self.contact_delta(b, gen)}           # its C has no phases to scale

    def next_control(self, c_rec: torch.Tensor, j_fed: torch.Tensor, palm_target: torch.Tensor, a: torch.Tensor,
                     draw: dict[str, torch.Tensor]) -> torch.Tensor:
        b, on = len(c_rec), a[:, AUX_ACTIVE]
        contact = a[:, 6:12].reshape(b, 2, 3) + draw["delta"] * on[..., None]
        rel = (palms(j_fed, a[:, :6]) - contact) * on[..., None]
        u = torch.linspace(1.0, 0.0, KEYS)[None, None, :, None]
        line = (rel[:, :, None, :] * u).reshape(b, 42)
        flags = on[:, :, None].expand(b, 2, KEYS).reshape(b, 14)
        return torch.cat([line, flags], 1)


# ---------------------------------------------------------------- ControlNet in the loop (issue 11)

G_GOAL = F.POSENET_INPUT.slice("G").start + F.PIVOT * F.G_KEY      # the goal's xy relative to the root now
HISTORY = -int(F.TRAJ_OFFSETS[0]) + 1    # frames of hand-phase history ControlNet's window reads (-30 .. 0)
INPUT_CLIP = 4.0                         # the run time clips PoseNet's normalised input (`rollout.clip_to_data`)
CONTROL_FADE_DIST = 0.25                 # m: C eases in over this much inside CONTROL_RADIUS (`rollout.control_weight`)


def consecutive(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(N,) whether sample i directly follows sample i-1 in its sequence (sample i's J input is
    sample i-1's J target)."""
    out = np.zeros(len(x), bool)
    out[1:] = np.all(np.abs(y[:-1, J_OUT] - x[1:, J_IN]) < 1e-4, axis=1)
    return out


def reach_windows(follows: np.ndarray, aux: np.ndarray, starts: np.ndarray,
                  before: tuple[int, int] = (5, 30)) -> tuple[np.ndarray, np.ndarray]:
    """Windows that start `before` frames ahead of a reach (a hand's phase rising from 0 while its
    control is on) and run on through the hold; with, per window, the frame where the control
    switched on, from which ControlNet is warmed up as at run time. Only windows in `starts`
    (runs of consecutive frames long enough). Returns (window starts, control-on frames)."""
    active = aux[:, AUX_ACTIVE].any(1)
    reach = aux[:, AUX_REACH].any(1) & active
    ok = np.zeros(len(aux), bool)
    ok[starts] = True
    out_s, out_on = [], []
    on_start = -1
    for i in range(len(aux)):
        if not active[i]:
            on_start = -1
            continue
        if on_start < 0 or not follows[i]:
            on_start = i
        if reach[i] and i > on_start and not reach[i - 1]:
            for s in range(i - before[1], i - before[0] + 1):
                if s >= on_start and ok[s]:
                    out_s.append(s)
                    out_on.append(on_start)
    return np.asarray(out_s, np.int64), np.asarray(out_on, np.int64)


def fk_positions(j: torch.Tensor, bones_from: torch.Tensor) -> torch.Tensor:
    """(B, 22, 3) joint positions in the root frame by FK of J's own rotations (B, 264), the pelvis
    on the root at J's height, as `rollout.apply_output` poses the body; the bones (each child's
    offset in its parent's frame) from a recorded J of the same body (`bones_from`, exact FK)."""
    jj, jr = j.reshape(len(j), F.NUM_JOINTS, 12), bones_from.reshape(len(j), F.NUM_JOINTS, 12)
    rot, rot_rec = sixd_to_matrix(jj[..., 3:9]), sixd_to_matrix(jr[..., 3:9])
    pos = [torch.cat([torch.zeros_like(jj[:, 0, :2]), jj[:, 0, 2:3]], 1)]
    for k in range(1, F.NUM_JOINTS):
        parent = int(PARENTS[k])
        bone = (rot_rec[:, parent].transpose(1, 2) @ (jr[:, k, :3] - jr[:, parent, :3])[..., None])[..., 0]
        pos.append(pos[parent] + (rot[:, parent] @ bone[..., None])[..., 0])
    return torch.stack(pos, 1)


def fk_palms(j: torch.Tensor, pos: torch.Tensor, hand_offsets: torch.Tensor) -> torch.Tensor:
    """(B, 2, 3) the palms of FK positions `pos` (B, 22, 3) and J's wrist rotations (`palms` on FK)."""
    jj = j.reshape(len(j), F.NUM_JOINTS, 12)[:, list(WRISTS)]
    rot = sixd_to_matrix(jj[..., 3:9])
    return pos[:, list(WRISTS)] + (rot @ hand_offsets.reshape(-1, 2, 3, 1))[..., 0]


def hand_mask(on: torch.Tensor) -> torch.Tensor:
    """(B, 56) C's mask from the active hands (B, 2): each hand's 21 positions and 7 phases."""
    b, hands = len(on), on[:, :, None]
    return torch.cat([hands.expand(b, 2, 21).reshape(b, 42), hands.expand(b, 2, KEYS).reshape(b, 14)], 1)


class ControlLoopLoss(RolloutLoss):
    """The rollout loss with ControlNet (frozen) in the loop, as `core/rollout.py` runs them: every
    frame ControlNet plans C+ from the rollout's own palm and the (shifted) contact, its own phase
    history and its previous plan, from an LSTM state warmed up since the control switched on;
    PoseNet at frame i gets the plan made at frame i-1, masked, anchored on its own palm and eased
    in by the distance to the goal, and its input is clipped to 4 sigma. Windows start before the
    reach and run well into the hold (`reach_windows`), so the loss sees what the closed loop
    meets: its own reach, a plan that replans from where its palm is, and long holds. The palm
    target is the recorded palm moved by delta times the recorded phase (on the moved contact
    while held)."""

    def __init__(self, norm: dict[str, np.ndarray], steps: int, palm_weight: float, controlnet: torch.nn.Module,
                 contact_shift: float = 0.0, shift_probability: float = 0.75, pelvis_weight: float = 0.0) -> None:
        super().__init__(norm, steps, palm_weight, contact_shift, shift_probability, pelvis_weight)
        self.controlnet = controlnet.eval().requires_grad_(False)
        self.cn = {k: torch.from_numpy(norm[f"controlnet/{k}"]).float() for k in ("x_mean", "x_std", "y_mean", "y_std")}
        self.on_frame: torch.Tensor | None = None     # per window start: where its control switched on
        self.record: list[tuple[torch.Tensor, ...]] | None = None   # set to a list: per frame (palm, phase, delta)

    def controlnet_step(self, palm: torch.Tensor, contact: torch.Tensor, on: torch.Tensor, mem: dict) -> torch.Tensor:
        """One ControlNet step (`rollout.controlnet_step`): palm, contact (B, 2, 3) in the root frame,
        on (B, 2) active hands; mem holds the LSTM state, the phase history (B, HISTORY, 2) and the
        previous plan (B, 56). Returns the masked plan C+ (B, 56) and updates mem."""
        b = len(palm)
        u = torch.linspace(1.0, 0.0, KEYS)[None, None, :, None]
        line = ((palm - contact) * on[..., None])[:, :, None, :] * u                  # (B, 2, 7, 3)
        past = mem["history"][:, ::5]                                                  # offsets -30 .. 0
        future = mem["plan"][:, 42:].reshape(b, 2, KEYS)[:, :, 1:]                    # offsets 5 .. 30
        window = torch.cat([past.transpose(1, 2), future], 2) * on[..., None]          # (B, 2, 13)
        x = torch.cat([line.reshape(b, 42), window.reshape(b, 26)], 1)
        xn = ((x - self.cn["x_mean"]) / self.cn["x_std"])[:, None]
        any_on = on.any(1)[None, :, None].float()
        out, state = self.controlnet(xn, mem["state"])
        state = tuple(s * any_on for s in state)            # zero until the control is on, as at run time
        plan = out[:, 0] * self.cn["y_std"] + self.cn["y_mean"]
        plan = plan * hand_mask(on)
        any_b = on.any(1, keepdim=True).float()
        mem["state"] = state
        mem["plan"] = plan * any_b + mem["plan"] * (1 - any_b)
        phase_now = plan[:, 42:].reshape(b, 2, KEYS)[:, :, 0].clamp(0, 1) * any_b
        mem["history"] = torch.cat([mem["history"][:, 1:], phase_now[:, None]], 1)
        mem["started"] = mem["started"] | on.any(1)
        return plan

    def posenet_control(self, plan: torch.Tensor, palm: torch.Tensor, contact: torch.Tensor, on: torch.Tensor,
                        distance: torch.Tensor) -> torch.Tensor:
        """C_i as `rollout.posenet_input` builds it from the previous plan: masked, key 0 anchored on
        the palm now (later keys shifted by the same correction, fading out over the second), eased
        in over CONTROL_FADE_DIST inside the control radius."""
        b = len(plan)
        keys = plan[:, :42].reshape(b, 2, KEYS, 3)
        fade = torch.linspace(1.0, 0.0, KEYS)[None, None, :, None]
        rel = palm - contact
        keys = keys + ((rel - keys[:, :, 0]) * on[..., None])[:, :, None, :] * fade
        c = torch.cat([keys.reshape(b, 42), plan[:, 42:]], 1) * hand_mask(on)
        w = ((F.CONTROL_RADIUS - distance) / CONTROL_FADE_DIST).clamp(0, 1)
        return c * torch.where(on.any(1), w, torch.ones_like(w))[:, None]

    def __call__(self, model: torch.nn.Module, xn: torch.Tensor, yn: torch.Tensor, aux: torch.Tensor,
                 starts: torch.Tensor, gen: torch.Generator, delta: torch.Tensor | None = None,
                 ) -> tuple[torch.Tensor, dict[str, float]]:
        """The loss over windows from `starts`; `delta` (B, 2, 3) fixes the contacts' shift (else drawn)."""
        if self.on_frame is None:
            raise ValueError("set on_frame (starts -> control-on frame) before calling")
        b = len(starts)
        delta = self.contact_delta(b, gen) if delta is None else delta
        draw = {"delta": delta}
        on_from = self.on_frame[starts]
        mem = {"state": None, "history": torch.zeros(b, HISTORY, 2), "plan": torch.zeros(b, F.CONTROL_SIZE),
               "started": torch.zeros(b, dtype=torch.bool)}

        def frame(idx: torch.Tensor, valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
            a = aux[idx]
            on = a[:, AUX_ACTIVE] > 0.5
            if valid is not None:
                on = on & valid[:, None]
            contact = a[:, 6:12].reshape(b, 2, 3) + delta * on[..., None]
            return on.float(), contact

        # Warm-up: ControlNet from the frame its control switched on to the window start, on the
        # recorded palm (before the reach, where the shifted target is the recorded palm).
        with torch.no_grad():
            lead = int((starts - on_from).max())
            for t in range(lead, 0, -1):
                idx = (starts - t).clamp(min=0)
                on, contact = frame(idx, idx >= on_from)
                j_rec = xn[idx, J_IN] * self.xs[J_IN] + self.xm[J_IN]
                self.controlnet_step(palms(j_rec, aux[idx, :6]), contact, on, mem)
        mem["plan"] = mem["plan"].detach()
        x = xn[starts].clone()
        j_fed = x[:, J_IN] * self.xs[J_IN] + self.xm[J_IN]
        palm = palms(j_fed, aux[starts, :6])              # recorded: FK and J agree
        mse_sum = palm_sum = pelvis_sum = torch.zeros(())
        palm_err: list[float] = []
        hold_err: list[float] = []
        for k in range(self.steps):
            idx = starts + k
            on, contact = frame(idx)
            previous = mem["plan"]
            had_plan = mem["started"].clone()
            plan = self.controlnet_step(palm, contact, on, mem)
            use = torch.where(had_plan[:, None], previous, plan)
            goal = slice(G_GOAL, G_GOAL + 2)
            distance = (xn[idx, goal] * self.xs[goal] + self.xm[goal]).norm(dim=-1)
            c = self.posenet_control(use, palm, contact, on, distance)
            x[:, C_IN] = (c - self.xm[C_IN]) / self.xs[C_IN]
            pred = model(x.clamp(-INPUT_CLIP, INPUT_CLIP))
            mse_sum = mse_sum + torch.nn.functional.mse_loss(pred, yn[idx])
            j_pred = pred[:, J_OUT] * self.ys[J_OUT] + self.ym[J_OUT]
            j_rec = yn[idx, J_OUT] * self.ys[J_OUT] + self.ym[J_OUT]
            a = aux[idx + 1]
            # The body as the run time poses it (`rollout.apply_output`): FK of the predicted
            # rotations, the pelvis on the root, grounded (standing: the lower foot on the floor,
            # handed over to the seat by the sit phase). Its palm is what is shown, measured and fed
            # to ControlNet; the palm of J's positions lay 6-7 cm from it on the shipped weights.
            pos = fk_positions(j_pred, j_rec)
            low_rec = j_rec.reshape(b, F.NUM_JOINTS, 12)[:, list(FEET), 2].min(1).values
            phase = (yn[idx, PHI_OUT] * self.ys[PHI_OUT] + self.ym[PHI_OUT]).clamp(0, 1)
            sitting = (xn[idx + 1, SIT_LABEL] * self.xs[SIT_LABEL] + self.xm[SIT_LABEL]) > 0.5
            weight = torch.where(sitting, 1.0 - phase, 1.0)
            shift = (low_rec - pos[:, list(FEET), 2].min(1).values.detach()) * weight
            lift = torch.stack([torch.zeros_like(shift), torch.zeros_like(shift), shift], 1)[:, None]
            palm_next = fk_palms(j_pred, pos, a[:, :6]) + lift
            # The palm term follows ControlNet's plan where it and the recording disagree on timing:
            # the recorded (shifted) palm on recorded reach/hold frames where ControlNet has the hand
            # on, and the moved contact itself wherever ControlNet holds it (its phase for frame i+1).
            cn_phase = plan[:, 42:].reshape(b, 2, KEYS)[:, :, 0].detach() * on
            reach = a[:, AUX_REACH] * (cn_phase > 0.05)
            held = (cn_phase > 0.8).float()
            target = palms(j_rec, a[:, :6]) + self.palm_shift(a, draw)
            d = (palm_next - target).norm(dim=-1)
            d_hold = (palm_next - a[:, 6:12].reshape(b, 2, 3) - delta * on[..., None]).norm(dim=-1)
            palm_sum = palm_sum + ((d / PALM_SCALE) ** 2 * reach).sum() / reach.sum().clamp(min=1.0) \
                + ((d_hold / PALM_SCALE) ** 2 * held).sum() / held.sum().clamp(min=1.0)
            palm_err.append((d * reach).sum().item() / max(reach.sum().item(), 1.0))
            hold_err.append((d_hold * held).sum().item() / max(held.sum().item(), 1.0))
            if self.record is not None:
                self.record.append((palm_next.detach(), cn_phase, delta, j_pred.detach(), j_rec))
            pelvis_sum = pelvis_sum + (((j_pred[:, 2] - j_rec[:, 2]) / PALM_SCALE) ** 2).mean()
            if k + 1 == self.steps:
                break
            # J fed back as the run time feeds it: the network's own, pelvis on the root, grounded.
            jj = j_pred.reshape(b, F.NUM_JOINTS, 12)
            pelvis_xy = torch.ones(F.NUM_JOINTS, 12)
            pelvis_xy[0, :2] = 0.0
            j_fed = (torch.cat([jj[..., :2], jj[..., 2:3] + shift[:, None, None], jj[..., 3:]], -1)
                     * pelvis_xy).reshape(b, -1)
            palm = palm_next
            x = xn[idx + 1].clone()
            x[:, J_IN] = (j_fed - self.xm[J_IN]) / self.xs[J_IN]
        loss = (mse_sum + self.palm_weight * palm_sum + self.pelvis_weight * pelvis_sum) / self.steps
        return loss, {"mse": mse_sum.item() / self.steps, "palm_cm": 100 * float(np.mean(palm_err)),
                      "hold_cm": 100 * float(np.mean(hold_err)),
                      "pelvis_cm": 100 * PALM_SCALE * float(np.sqrt(pelvis_sum.item() / self.steps))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.training.scheduled", description=__doc__.splitlines()[0])
    ap.add_argument("--capture", required=True)
    ap.add_argument("--base", required=True, help="run folder (posenet.final.pt + norms) or exported model file")
    ap.add_argument("--others", default=None, help="run folder or model file for ControlNet and ContactNet")
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=45, help="frames per rollout window (45 = 1.5 s)")
    ap.add_argument("--windows", type=int, default=6000, help="rollout windows to train on")
    ap.add_argument("--sequences", type=int, default=450)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=2e-4)
    ap.add_argument("--palm-weight", type=float, default=0.5)
    ap.add_argument("--contact-shift", type=float, default=0.12,
                    help="move each window's contacts up to this many metres per axis, the palm target with them")
    ap.add_argument("--pelvis-weight", type=float, default=1.0,
                    help="weight of the pelvis-height term (in metres, scaled as the palm's)")
    ap.add_argument("--control", choices=("couch", "baseline"), default="couch")
    ap.add_argument("--features", default=None, help="a stride-1 features.npz to reuse (model_export.training.dataset)")
    ap.add_argument("--controlnet-loop", action="store_true",
                    help="ControlNet (frozen) plans C every frame from the rollout's own state; windows start "
                         "before a reach (see --reach-before) and run --steps frames through the hold")
    ap.add_argument("--reach-before", type=int, nargs=2, default=(5, 30), metavar=("MIN", "MAX"),
                    help="with --controlnet-loop: windows start this many frames before the reach")
    ap.add_argument("--transition-oversample", type=float, default=1.0,
                    help="draw windows with a sit-down or stand-up this many times as often, and half of the "
                         "teacher-forced frames from them (1: uniform)")
    ap.add_argument("--transitions", choices=("both", "stand_up"), default="both",
                    help="which transitions --transition-oversample draws more often")
    ap.add_argument("--teacher-weight", type=float, default=0.5, help="weight of the teacher-forced term")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared 2-core machine)")
    ap.add_argument("--tiny", action="store_true", help="the base run was trained with --tiny")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    path = fine_tune(Path(args.capture), Path(args.base), Path(args.out),
                     others=Path(args.others) if args.others else None, steps=args.steps, windows=args.windows,
                     sequences=args.sequences, lr=args.lr, batch=args.batch, palm_weight=args.palm_weight,
                     contact_shift=args.contact_shift, pelvis_weight=args.pelvis_weight,
                     tiny=args.tiny, control=args.control, features=Path(args.features) if args.features else None,
                     controlnet_loop=args.controlnet_loop, reach_before=tuple(args.reach_before),
                     transition_oversample=args.transition_oversample, transitions=args.transitions,
                     teacher_weight=args.teacher_weight)
    print(f"exported {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
