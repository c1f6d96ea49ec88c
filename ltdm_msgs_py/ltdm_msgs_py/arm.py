"""The LTDM-Arm: one source of truth for its joints, muscles and geometry.

Numbers come from the paper (section 4) and ``shared/DESIGN.md``. Everything
here is immutable: tuples of frozen dataclasses and read-only numpy arrays.
SI units throughout (m, rad, N, kg, s).

Frames (REP 103): the base frame sits at the centre of the shoulder, x forward,
y left, z up. The model is a *right* arm that hangs straight down (-z) when all
joint angles are zero. Each joint is a hinge whose axis is given in the frame
of the body it moves, and each body sits at a fixed offset from its parent at
zero angle. The kinematic chain is therefore fully described by
``JOINTS[i].offset`` (position of joint i's body in the parent body frame) and
``JOINTS[i].axis``; the MuJoCo model (ltdm_sim) and the D-H kinematics
(ltdm_control) are both built from this table and tested against each other.

Muscles: 15 motor-cable artificial muscles (MAMS). Each spans exactly one
joint. ``Muscle.side`` is +1 when pulling the cable makes a positive torque on
its joint (so its length *falls* as the joint angle rises, dl/dq < 0) and -1
for its antagonist. Cables only pull: a commanded tension is always within
``[PRETENSION, muscle.max_tension]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _readonly(values, dtype=float) -> np.ndarray:
    """A constant array: a read-only view of immutable bytes.

    An array that owns its data can be made writable again (``setflags(write=True)``);
    one whose memory is a ``bytes`` object cannot, nor can its base.
    """
    arr = np.array(values, dtype=dtype)
    return np.frombuffer(arr.tobytes(), dtype=arr.dtype).reshape(arr.shape)


@dataclass(frozen=True)
class Joint:
    """One hinge joint of the arm.

    Attributes:
        name: ROS joint name (also the MJCF joint name).
        group: "shoulder", "elbow", "forearm" or "wrist".
        lower: lower limit (rad).
        upper: upper limit (rad).
        offset: position of the body this joint moves, in the parent body's
            frame at zero angle (m), shape (3,).
        axis: unit hinge axis in the moving body's frame, shape (3,).
    """

    name: str
    group: str
    lower: float
    upper: float
    offset: tuple[float, float, float]
    axis: tuple[float, float, float]

    @property
    def mid(self) -> float:
        """Centre of the joint range (rad)."""
        return 0.5 * (self.lower + self.upper)


@dataclass(frozen=True)
class Muscle:
    """One motor-cable artificial muscle (MAMS).

    Attributes:
        name: ROS name of the muscle (also the MJCF tendon name).
        group: "shoulder", "elbow", "forearm" or "wrist".
        joint: index into JOINTS of the single joint it spans.
        side: +1 if pulling makes a positive torque on ``joint``, else -1.
        moment_arm: nominal moment arm at mid-range (m), > 0.
        max_tension: the largest tension its motor may be commanded (N).
    """

    name: str
    group: str
    joint: int
    side: int
    moment_arm: float
    max_tension: float


#: Upper arm, forearm and hand length (m), paper section 4.
UPPER_ARM_LENGTH = 0.380
FOREARM_LENGTH = 0.340
HAND_LENGTH = 0.262
#: Shoulder to fingertip (m): the paper's "%" errors are error / ARM_LENGTH.
ARM_LENGTH = UPPER_ARM_LENGTH + FOREARM_LENGTH + HAND_LENGTH

#: Rated payload at the hand (kg); disturbance tests use 0..30 % of it.
RATED_LOAD = 2.5
#: The paper's disturbance levels, fractions of RATED_LOAD.
LOAD_FRACTIONS = (0.0, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30)

#: The lower level runs up to 1 kHz; this is the default control period (s).
CONTROL_RATE = 1000.0
CONTROL_PERIOD = 1.0 / CONTROL_RATE

#: Smallest tension a cable is ever commanded (N): below it the cable slackens.
PRETENSION = 2.0

#: Standard gravity (m/s^2).
GRAVITY = 9.81

JOINTS: tuple[Joint, ...] = (
    Joint("shoulder_flexion", "shoulder", 0.0, 0.4, (0.0, 0.0, 0.0), (0.0, -1.0, 0.0)),
    Joint("shoulder_abduction", "shoulder", 0.0, 1.1, (0.0, 0.0, 0.0), (-1.0, 0.0, 0.0)),
    Joint("shoulder_rotation", "shoulder", 0.0, 1.1, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    Joint("elbow_flexion", "elbow", 0.0, 1.57, (0.0, 0.0, -UPPER_ARM_LENGTH), (0.0, -1.0, 0.0)),
    Joint("forearm_pronation", "forearm", 0.0, 1.57, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    Joint("wrist_flexion", "wrist", -1.0, 1.0, (0.0, 0.0, -FOREARM_LENGTH), (0.0, -1.0, 0.0)),
    Joint("wrist_deviation", "wrist", -1.0, 1.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
)

#: Position of the end-effector (hand tip) in the last body's frame (m).
END_EFFECTOR_OFFSET = (0.0, 0.0, -HAND_LENGTH)

MUSCLES: tuple[Muscle, ...] = (
    Muscle("shoulder_flexor", "shoulder", 0, +1, 0.045, 600.0),
    Muscle("shoulder_extensor", "shoulder", 0, -1, 0.045, 600.0),
    Muscle("shoulder_abductor", "shoulder", 1, +1, 0.045, 600.0),
    Muscle("shoulder_abductor_2", "shoulder", 1, +1, 0.045, 600.0),
    Muscle("shoulder_adductor", "shoulder", 1, -1, 0.045, 600.0),
    # 500 N (not 300 N): holding the rated load with the upper arm abducted and
    # the elbow flexed takes up to ~11.4 N m about the humerus (ltdm_sim statics test).
    Muscle("shoulder_internal_rotator", "shoulder", 2, +1, 0.030, 500.0),
    Muscle("shoulder_external_rotator", "shoulder", 2, -1, 0.030, 500.0),
    Muscle("elbow_flexor", "elbow", 3, +1, 0.035, 600.0),
    Muscle("elbow_extensor", "elbow", 3, -1, 0.035, 600.0),
    Muscle("forearm_pronator", "forearm", 4, +1, 0.020, 200.0),
    Muscle("forearm_supinator", "forearm", 4, -1, 0.020, 200.0),
    Muscle("wrist_flexor", "wrist", 5, +1, 0.025, 400.0),
    Muscle("wrist_extensor", "wrist", 5, -1, 0.025, 400.0),
    Muscle("wrist_radial_deviator", "wrist", 6, +1, 0.025, 400.0),
    Muscle("wrist_ulnar_deviator", "wrist", 6, -1, 0.025, 400.0),
)

N_JOINTS = len(JOINTS)
N_MUSCLES = len(MUSCLES)

JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JOINTS)
MUSCLE_NAMES: tuple[str, ...] = tuple(m.name for m in MUSCLES)
#: The hand position's three entries in a measurement message (``topics.MEASUREMENT``): x, y, z
#: of the hand in the base frame (m), after the joints and the muscles.
HAND_NAMES: tuple[str, ...] = ("hand_x", "hand_y", "hand_z")

#: Joint limits (rad), shape (7,).
JOINT_LOWER = _readonly([j.lower for j in JOINTS])
JOINT_UPPER = _readonly([j.upper for j in JOINTS])
#: Middle of every joint range (rad), shape (7,): the default start posture.
JOINT_MID = _readonly([j.mid for j in JOINTS])

#: Index of the joint each muscle spans, shape (15,).
MUSCLE_JOINT = _readonly([m.joint for m in MUSCLES], dtype=np.int64)
#: +1 / -1 side of each muscle (see module docs), shape (15,).
MUSCLE_SIDE = _readonly([m.side for m in MUSCLES], dtype=np.int64)
#: Nominal moment arm of each muscle (m), shape (15,).
MUSCLE_MOMENT_ARM = _readonly([m.moment_arm for m in MUSCLES])
#: Largest commandable tension per channel (N), shape (15,).
MAX_TENSION = _readonly([m.max_tension for m in MUSCLES])
#: Smallest commandable tension per channel (N), shape (15,).
MIN_TENSION = _readonly([PRETENSION] * len(MUSCLES))

#: Radius of every motor's cable winch (m): a motor turn of +1 rad reels in
#: SPOOL_RADIUS of cable and shortens its muscle by as much.
SPOOL_RADIUS = 0.01
#: Muscle (tendon) lengths of the MuJoCo model at q = 0 (m), shape (15,);
#: the motor position is zero there. Muscle length and motor position (rad)
#: map as ``length = MUSCLE_LENGTH_AT_ZERO - SPOOL_RADIUS * motor_position``.
#: Generated from ltdm_sim's model (a test there keeps the two equal).
MUSCLE_LENGTH_AT_ZERO = _readonly(
    [
        0.196134147, 0.178134083, 0.212809184, 0.212809184, 0.163308057,
        0.145579940, 0.112579320, 0.219833678, 0.164883243, 0.105871317,
        0.074470557, 0.130263329, 0.130263329, 0.130263329, 0.130263329,
    ]
)  # fmt: skip


def muscles_of_joint(joint: int) -> tuple[int, ...]:
    """Indices of the muscles that span ``joint``."""
    return tuple(i for i, m in enumerate(MUSCLES) if m.joint == joint)


def antagonists(muscle: int) -> tuple[int, ...]:
    """Indices of the muscles that pull ``muscle``'s joint the other way."""
    m = MUSCLES[muscle]
    return tuple(i for i, o in enumerate(MUSCLES) if o.joint == m.joint and o.side != m.side)


def nominal_moment_arm_matrix() -> np.ndarray:
    """Constant joint-to-muscle map from the nominal moment arms.

    Returns:
        R, shape (15, 7): dl/dq of every muscle length with respect to every
        joint angle (m/rad) at mid-range, ``R[i, m.joint] = -side * moment_arm``.
        The joint torque from cable tensions f (N, shape (15,)) is ``-R.T @ f``.
    """
    R = np.zeros((N_MUSCLES, N_JOINTS))
    for i, m in enumerate(MUSCLES):
        R[i, m.joint] = -m.side * m.moment_arm
    return R


def _check_table() -> None:
    for j in range(N_JOINTS):
        sides = {MUSCLES[i].side for i in muscles_of_joint(j)}
        if sides != {-1, 1}:
            raise AssertionError(f"joint {JOINTS[j].name} lacks an antagonistic pair")
    if len({*JOINT_NAMES, *MUSCLE_NAMES, *HAND_NAMES}) != N_JOINTS + N_MUSCLES + len(HAND_NAMES):
        raise AssertionError("duplicate names in the arm table")


_check_table()
