"""Contact samples on chairs the capture never used: ContactNet's data beyond the 40 catalogue chairs.

The capture gives ContactNet one contact pair per sequence on 40 training chairs, too few shapes
to learn where hands go on a chair it has not seen. Contacts need no motion: this draws a fresh
chair from the training families' distributions (`procedural_chairs.sample_spec`, never the
held-out ranges), a subject, a seat and a contact type exactly as a capture sequence does
(`sequence.draw_contact_type`, `sit_geometry`, `contact_point`), and keeps a hand's contact only
where the seated shoulder reaches it (HOLD_REACH of the arm, leaning further as the capture does).

Differences from a captured contact, on purpose small: reach is tested once, at the seated pelvis with
the trunk at the subject's peak sit-down lean (the capture tests every frame around the arrival).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from couch_addon.core.procedural_chairs import Chair, _finish, build_chair, sample_spec
from couch_addon.core.skeleton import JOINT_INDEX as J
from couch_addon.core.skeleton import forward_kinematics
from model_export.data.synth.pose import trunk_locals
from model_export.data.synth.sequence import (
    ATTEMPTS,
    HOLD_REACH,
    _seated_trunk_controls,
    contact_point,
    contacts_for,
    draw_contact_type,
    sit_geometry,
)
from model_export.data.synth.subjects import SUBJECTS, Subject

# The training catalogue's family mix (12 straight, 12 armchairs, 8 sofas, 8 stools).
FAMILY_WEIGHTS = {"straight": 0.3, "armchair": 0.3, "sofa": 0.2, "stool": 0.2}
LEAN_STEP = np.radians(5.0)     # each retry leans the seated trunk this much further, as `generate`
POINT_TRIES = 6                 # contact points drawn per hand before it gives up, as `fit_hold`


@dataclass
class ContactSample:
    chair: Chair
    seat: np.ndarray            # (3,) the seated pelvis goal, chair frame
    contacts: np.ndarray        # (2, 3) chair frame, zero where absent
    mask: np.ndarray            # (2,) bool


def contact_sample(index: int, seed: int) -> ContactSample:
    """Sample `index` of the catalogue seeded by `seed`: a new chair, one sitter, their contacts."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, 7]))
    families = list(FAMILY_WEIGHTS)
    family = families[int(rng.choice(len(families), p=list(FAMILY_WEIGHTS.values())))]
    chair = build_chair(f"contacts_{seed}_{index:05d}", _finish(sample_spec(family, rng)))
    subject = SUBJECTS[int(rng.integers(len(SUBJECTS)))]
    spot_x = float(rng.choice(chair.sit_spots_x()))
    return contacts_on(chair, spot_x, subject, rng)


def contacts_on(chair: Chair, spot_x: float, subject: Subject, rng: np.random.Generator) -> ContactSample:
    """One sitter's contacts on a given chair and seat place, drawn as a capture sequence draws them
    (the contact type by the subject's habits, the points by `contact_point`, kept where the seated
    shoulder reaches). The evaluation draws many per held-out seat as ground truth."""
    body = subject.body()
    kinds = contacts_for(draw_contact_type(chair, spot_x, subject, rng))
    geo = sit_geometry(body, chair, spot_x, rng)
    off = body.offsets
    arm_len = [sum(np.linalg.norm(off[J[j]]) for j in (f"{s}_Elbow", f"{s}_Wrist", f"{s}_Hand")) for s in "LR"]
    contacts, mask = np.zeros((2, 3)), np.zeros(2, bool)
    for side in range(2):
        if kinds[side] is None:
            continue
        sign = 1.0 if side == 0 else -1.0
        for attempt in range(ATTEMPTS):
            # The hand arrives while the pelvis drops, the trunk near its peak lean; each retry leans
            # further forward and towards the contact.
            lean = np.array([np.radians(subject.sit_lean) + attempt * LEAN_STEP])
            c = _seated_trunk_controls(geo, lean)
            c.spine_roll = np.array([[0.3, 0.25, 0.25]]) * sign * attempt * LEAN_STEP
            c.pelvis_roll = np.array([0.2 * sign * attempt * LEAN_STEP])
            _, joints = forward_kinematics(trunk_locals(c), c.pelvis_pos, off)
            shoulder = joints[0, J[("L_Shoulder", "R_Shoulder")[side]]]
            for _ in range(POINT_TRIES):
                point = contact_point(chair, side, kinds[side], geo, body, rng)
                if np.linalg.norm(shoulder - point) < HOLD_REACH * arm_len[side]:
                    contacts[side], mask[side] = point, True
                    break
            if mask[side] or kinds[side] == "armrest":      # the capture leans only for seat contacts
                break
    return ContactSample(chair, geo.pelvis.copy(), contacts, mask)
