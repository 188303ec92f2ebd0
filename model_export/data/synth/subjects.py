"""The six procedural subjects of the capture set: bodies and movement styles.

Heights span 1.55-1.95 m like an adult cast; each subject has its own walking speed and cadence
(inside the 0.8-1.5 m/s, 95-125 steps/min band of normal adult gait), posture, how fast and how
deep they sit (pelvis drop 0.4-2 s, trunk lean 30-70 deg, as the CMU reference take shows), and a
preference for which hand(s) reach for the chair.
"""

from __future__ import annotations

from dataclasses import dataclass

from couch_addon.core.skeleton import Body, make_body


@dataclass(frozen=True)
class Subject:
    subject_id: int
    height: float
    build: float            # width scale (hips, shoulders)
    leg_ratio: float
    arm_ratio: float
    walk_speed: float       # m/s while cruising
    cadence: float          # steps per minute
    step_width: float       # lateral distance between the feet, m
    posture_lean: float     # habitual forward trunk lean, degrees
    arm_swing: float        # shoulder swing amplitude, degrees
    sit_drop: float         # pelvis drop time (90 % -> 10 % of the height change), s
    sit_lean: float         # peak trunk lean while sitting down, degrees
    hand_bias: float        # probability of using the left hand when one hand is used
    two_hand_rate: float    # probability of using both hands when the chair allows it

    def body(self) -> Body:
        return make_body(self.height, self.build, self.leg_ratio, self.arm_ratio)


SUBJECTS: tuple[Subject, ...] = (
    Subject(0, 1.58, 0.92, 0.98, 1.00, 1.05, 118, 0.11, 4.0, 14.0, 0.50, 48.0, 0.30, 0.45),
    Subject(1, 1.66, 0.97, 1.02, 0.98, 1.20, 112, 0.12, 2.0, 18.0, 0.60, 46.0, 0.50, 0.30),
    Subject(2, 1.72, 1.05, 1.00, 1.02, 1.00, 104, 0.14, 7.0, 10.0, 0.85, 56.0, 0.60, 0.60),
    Subject(3, 1.78, 1.00, 1.03, 1.00, 1.30, 108, 0.13, 3.0, 20.0, 0.48, 44.0, 0.20, 0.35),
    Subject(4, 1.85, 1.08, 0.99, 1.03, 1.15, 100, 0.15, 5.0, 15.0, 1.25, 60.0, 0.70, 0.50),
    Subject(5, 1.93, 1.02, 1.01, 0.99, 1.35, 98, 0.14, 6.0, 16.0, 0.70, 52.0, 0.45, 0.40),
)
