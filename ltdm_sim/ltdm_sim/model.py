"""The MJCF model of the LTDM-Arm, generated from the arm table (``ltdm_msgs_py.arm``).

The kinematic chain, joint names, axes and ranges, muscle names and moment
arms all come from ``arm.JOINTS`` / ``arm.MUSCLES``, so the model matches the
table by construction. :func:`build_mjcf` returns the XML text;
:func:`load_model` compiles it. A copy is checked in as
``models/ltdm_arm.xml`` (for the MuJoCo viewer); a test keeps it equal to the
generator output (regenerate with ``python -m ltdm_sim.model``).

Bodies and masses (kg). The prototype is a light 3-D-printed nylon arm whose
motors sit in the base (centralised MAMS), so the moving segments carry only
printed bone, bearings and cable guides:

* upper arm 0.60 kg, forearm 0.45 kg, hand 0.25 kg (1.30 kg, 1.42 kg with the
  rings below). These are assumptions: the paper gives no masses. A 0.38 m PA12
  tube (~1.0 g/cm^3) of 60 mm diameter and 2.5 mm wall is only ~0.17 kg, and the
  forearm's 0.34 m, 50 mm tube ~0.13 kg; the rest is taken to be bearing blocks,
  the wrist gimbal, cable guides and fasteners. The hand is a 0.262 m printed
  palm/finger block.

Each is a capsule geom whose mass is given (MuJoCo derives the inertia from
the shape). The shoulder, elbow and wrist gimbal rings between the hinges of
one joint group are 0.03 kg spheres (printed rings with a bearing). The
payload is a separate body ``payload`` at the end-effector: a 3 cm sphere
(a shot bag) whose mass is set at run time by :func:`set_payload_mass`
(``model.body_mass`` and ``model.body_inertia`` are changed and
``mj_setConst`` is called); it starts at 0 kg.

Joints: hinge, ``limited="true"``, damping 0.05 N m s/rad and frictionloss
0.02 N m (bearing and printed-surface friction, small next to the 1-30 N m
that the muscles make), armature 2e-4 kg m^2 (reflected inertia of the cable,
pulley and tension sensor, which also keeps the low-inertia roll joints of
the segments well conditioned). The joint-limit constraint is stiffened
(``solreflimit`` 1 ms, MuJoCo raises it to two physics steps; ``solimplimit``
0.99-0.999): a muscle at full tension holds a joint within ~1 mrad of its
stop; slamming into a stop at speed overshoots transiently, by up to ~0.08 rad
at the wrist under bang-bang full tensions (compliant printed stops do much the
same).

Muscles: each of the 15 spatial tendons (names ``arm.MUSCLE_NAMES``) starts at
an anchor site on the parent body of its joint, wraps around a pulley
cylinder fixed on the child body and coaxial with the joint axis, and ends at
an insertion site on that pulley body. The tendon therefore depends on its
own joint only (every site of it sits on one of the two bodies next to that
joint), also for the roll joints ``shoulder_rotation`` and
``forearm_pronation`` whose axis runs along the segment: their pulleys are
coaxial with the segment and their anchors sit on a ring around it.
A pulley that is exactly coaxial would give a constant moment arm; the
pulleys are eccentric by 15 % of their radius (a cam), so the moment arm
varies by about +-15 % over the range, equals ``moment_arm`` near the middle
of the range and never changes sign (the tendon stays wrapped over the whole
range). Past the stops the quarter turn of cable on the pulley leaves little:
the wrist tendons wrap the other way ~0.07 rad beyond their stops (the elbow's
~0.26 rad). There the length jumps by ~7 cm and the moment arm flips sign. Only
an overshoot under bang-bang full tensions reaches that at the wrist. A longer
wrap would shift every muscle length by a constant, and with it the Hill
model's tendon slack lengths and every result so far, so it is left as is.
The wrap direction is chosen from ``Muscle.side`` so that dl/dq has the sign
``-side``.

Actuation: one ``<general>`` actuator per tendon with ``gear="-1"``: ctrl is
the cable tension at the joint (N) and a positive ctrl shortens the tendon
(joint torque ``-R(q)^T f``, with R = dl/dq). ``ctrlrange`` is ``0`` to
``max_tension * exp(MAX_FRICTION_MU_PHI)``: the plant clips the motor's command
to ``max_tension`` itself, and with sheath friction (``ltdm_sim.effects``) the
actuator applies ``cosh(mu_phi)`` times it (the tendon's friction loss, up to
``sinh(mu_phi)`` times it, coming on top for a paid-out cable), which MuJoCo must
not cut off.

Contacts are disabled (the arm moves in free space; limits are joint limits).
Constraint islands are disabled too: the arm is one kinematic tree, so there is
one island and finding it every step only costs time (~5 % of a step, same results).
Gravity is -z. Integrator ``implicitfast`` (a physics review: the same numbers
as ``Euler`` here, bit for bit: both treat the joint damping implicitly, and the
actuators have no velocity dependence; the sheath friction is a constraint, which
the solver treats implicitly with either). The default physics step is 0.5 ms;
the review measured a closed-loop DDILC figure 13 % lower in its second trial
with 8 steps per period instead of 2 (docs/science.md, "The physics step").
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from ltdm_msgs_py import arm

from . import SimError
from .effects import MAX_FRICTION_MU_PHI

#: ctrlrange over max_tension: room for the largest sheath-friction gain (see Actuation above).
CTRL_HEADROOM = math.exp(MAX_FRICTION_MU_PHI)

#: Name of the end-effector site (in the hand body).
EE_SITE = "end_effector"
#: Name of the payload body (child of the hand, at the end-effector).
PAYLOAD_BODY = "payload"
#: Radius of the payload sphere used for its inertia (m).
PAYLOAD_RADIUS = 0.03

#: Segment masses (kg); see the module docstring for why.
UPPER_ARM_MASS = 0.60
FOREARM_MASS = 0.45
HAND_MASS = 0.25
GIMBAL_MASS = 0.03
#: Capsule radii of the segments (m).
UPPER_ARM_RADIUS = 0.030
FOREARM_RADIUS = 0.025
HAND_RADIUS = 0.030

JOINT_DAMPING = 0.05  # N m s / rad
JOINT_FRICTIONLOSS = 0.02  # N m
JOINT_ARMATURE = 2e-4  # kg m^2
#: Pulley eccentricity as a fraction of its radius.
ECCENTRICITY = 0.15
#: Insertion site radius as a multiple of the pulley radius.
INSERTION_RADIUS = 1.25

#: Default physics step (s) = CONTROL_PERIOD / 2.
DEFAULT_TIMESTEP = arm.CONTROL_PERIOD / 2

#: Checked-in copy of the generated model.
MODEL_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "models", "ltdm_arm.xml")

# Names of the bodies each joint moves, in arm.JOINTS order.
BODY_NAMES = (
    "shoulder_ring_1",
    "shoulder_ring_2",
    "upper_arm",
    "elbow_ring",
    "forearm",
    "wrist_ring",
    "hand",
)


@dataclass(frozen=True)
class _Routing:
    """Where the anchors of one joint's muscles sit.

    u: unit direction (joint frame) from the joint axis to the anchors.
    distance: distance of the anchors from the joint axis (m).
    axial: position along the joint axis of the first pulley (m).
    spacing: axial distance between pulleys of the same joint (m).
    """

    u: tuple[float, float, float]
    distance: float
    axial: float
    spacing: float


_ROUTING = (
    _Routing((0.0, 0.0, 1.0), 0.10, -0.03, 0.06),  # shoulder_flexion, axis -y
    _Routing((0.0, 0.0, 1.0), 0.10, -0.04, 0.04),  # shoulder_abduction, axis -x
    _Routing((1.0, 0.0, 0.0), 0.07, -0.05, -0.03),  # shoulder_rotation, axis z (along the upper arm)
    _Routing((0.0, 0.0, 1.0), 0.12, -0.02, 0.04),  # elbow_flexion, axis -y
    _Routing((1.0, 0.0, 0.0), 0.05, -0.06, -0.03),  # forearm_pronation, axis z (along the forearm)
    _Routing((0.0, 0.0, 1.0), 0.08, -0.015, 0.03),  # wrist_flexion, axis -y
    _Routing((0.0, 0.0, 1.0), 0.08, -0.015, 0.03),  # wrist_deviation, axis x
)


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" if abs(float(x)) > 1e-12 else "0" for x in np.atleast_1d(v))


@dataclass(frozen=True)
class _MuscleGeometry:
    anchor: np.ndarray  # in the parent body frame (m)
    pulley: np.ndarray  # pulley centre in the child body frame (m)
    insertion: np.ndarray  # in the child body frame (m)
    side_site: np.ndarray  # in the child body frame (m)
    axis: np.ndarray  # pulley axis (unit)
    radius: float


def _muscle_geometry(i: int) -> _MuscleGeometry:
    """Sites and pulley of muscle ``i`` (see the module docstring)."""
    m = arm.MUSCLES[i]
    j = arm.JOINTS[m.joint]
    r = m.moment_arm
    route = _ROUTING[m.joint]
    a = np.asarray(j.axis, float)
    a /= np.linalg.norm(a)
    u = np.asarray(route.u, float)
    w = np.cross(a, u)  # (u, w, a) right-handed: positive joint rotation is counter-clockwise in (u, w)
    k = arm.muscles_of_joint(m.joint).index(i)
    h = route.axial + k * route.spacing
    D = route.distance
    if D < 2.0 * r:
        raise SimError(f"{m.name}: anchor distance {D} m too close to a {r} m pulley")
    mid = j.mid
    alpha = math.acos(r / D)  # polar angle of the tangent point seen from the anchor
    beta = math.acos(1.0 / INSERTION_RADIUS)  # same, seen from the insertion site
    # Wrap counter-clockwise (length rises with q: side -1) or clockwise (side +1),
    # with a quarter turn of cable on the pulley at mid-range.
    if m.side < 0:
        phi0 = alpha + beta + 0.5 * math.pi - mid
        phi_side = 0.5 * (alpha - mid + phi0 - beta)
    else:
        phi0 = -alpha - beta - 0.5 * math.pi - mid
        phi_side = 0.5 * (-alpha - mid + phi0 + beta)

    def plane(radius: float, phi: float) -> np.ndarray:
        return radius * (math.cos(phi) * u + math.sin(phi) * w)

    # Eccentric pulley centre: at mid-range it is displaced along the free
    # cable run (anchor to tangent point), so that the joint axis lies on the
    # parallel to that run through the centre and the moment arm is r there;
    # it turns with the joint, so the moment arm varies by about +-e.
    tangent = r * np.array([math.cos(alpha), -m.side * math.sin(alpha)])
    run = np.array([D, 0.0]) - tangent
    psi = math.atan2(run[1], run[0])
    centre = plane(ECCENTRICITY * r, psi - mid)
    offset = np.asarray(j.offset, float)
    return _MuscleGeometry(
        anchor=offset + h * a + D * u,
        pulley=h * a + centre,
        insertion=h * a + centre + plane(INSERTION_RADIUS * r, phi0),
        side_site=h * a + centre + plane(2.0 * r, phi_side),
        axis=a,
        radius=r,
    )


def build_mjcf(timestep: float = DEFAULT_TIMESTEP) -> str:
    """Return the MJCF text of the arm.

    Args:
        timestep: physics step (s), > 0.
    """
    if not (timestep > 0 and math.isfinite(timestep)):
        raise SimError(f"timestep must be a positive number of seconds, got {timestep!r}")
    geoms = [[] for _ in arm.JOINTS]  # extra elements per body
    parent_extra = [[] for _ in arm.JOINTS]  # anchor sites, in the parent of each joint's body
    world_extra: list[str] = []
    for i, m in enumerate(arm.MUSCLES):
        g = _muscle_geometry(i)
        half = 0.006
        p0, p1 = g.pulley - half * g.axis, g.pulley + half * g.axis
        geoms[m.joint] += [
            f'<geom name="{m.name}_pulley" class="pulley" type="cylinder" size="{g.radius:.9g}" '
            f'fromto="{_fmt(p0)}  {_fmt(p1)}"/>',
            f'<site name="{m.name}_insertion" class="muscle" pos="{_fmt(g.insertion)}"/>',
            f'<site name="{m.name}_side" class="side" pos="{_fmt(g.side_site)}"/>',
        ]
        line = f'<site name="{m.name}_origin" class="muscle" pos="{_fmt(g.anchor)}"/>'
        (world_extra if m.joint == 0 else parent_extra[m.joint - 1]).append(line)

    segment = {
        2: (
            f'<geom name="upper_arm_bone" class="bone" type="capsule" size="{UPPER_ARM_RADIUS}" '
            f'fromto="0 0 0  0 0 {-arm.UPPER_ARM_LENGTH:.9g}" mass="{UPPER_ARM_MASS}"/>'
        ),
        4: (
            f'<geom name="forearm_bone" class="bone" type="capsule" size="{FOREARM_RADIUS}" '
            f'fromto="0 0 0  0 0 {-arm.FOREARM_LENGTH:.9g}" mass="{FOREARM_MASS}"/>'
        ),
        6: (
            f'<geom name="hand_bone" class="bone" type="capsule" size="{HAND_RADIUS}" '
            f'fromto="0 0 -0.03  0 0 {-(arm.HAND_LENGTH - HAND_RADIUS):.9g}" mass="{HAND_MASS}"/>'
        ),
    }
    lines = [
        '<mujoco model="ltdm_arm">',
        "  <!-- Generated by ltdm_sim.model.build_mjcf from ltdm_msgs_py.arm: do not edit. -->",
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{timestep:.9g}" gravity="0 0 {-arm.GRAVITY:.9g}" integrator="implicitfast">',
        '    <flag contact="disable" island="disable"/>',
        "  </option>",
        "  <default>",
        f'    <joint type="hinge" limited="true" damping="{JOINT_DAMPING}" '
        f'frictionloss="{JOINT_FRICTIONLOSS}" armature="{JOINT_ARMATURE}" '
        'solreflimit="0.001 1" solimplimit="0.99 0.999 0.001"/>',
        '    <geom contype="0" conaffinity="0"/>',
        '    <default class="bone"><geom rgba="0.85 0.85 0.8 1"/></default>',
        '    <default class="ring"><geom type="sphere" size="0.02" rgba="0.4 0.4 0.4 1"/></default>',
        '    <default class="pulley"><geom rgba="0.3 0.6 0.9 0.5" mass="0"/></default>',
        '    <default class="muscle"><site size="0.004" rgba="0.9 0.2 0.2 1"/></default>',
        '    <default class="side"><site size="0.002" rgba="0.2 0.9 0.2 0.3"/></default>',
        '    <site type="sphere"/>',
        "  </default>",
        "  <worldbody>",
        '    <light pos="0 -1 1" dir="0 1 -1"/>',
        '    <geom name="shoulder_blade" type="box" size="0.06 0.08 0.02" pos="0 0.1 0.06"'
        ' rgba="0.5 0.5 0.5 1"/>',
    ]
    for line in world_extra:
        lines.append("    " + line)
    indent = "    "
    for jidx, j in enumerate(arm.JOINTS):
        body = BODY_NAMES[jidx]
        lines.append(f'{indent}<body name="{body}" pos="{_fmt(j.offset)}">')
        inner = indent + "  "
        lines.append(
            f'{inner}<joint name="{j.name}" axis="{_fmt(j.axis)}" range="{j.lower:.9g} {j.upper:.9g}"/>'
        )
        if jidx in segment:
            lines.append(inner + segment[jidx])
        else:
            lines.append(f'{inner}<geom name="{body}_geom" class="ring" mass="{GIMBAL_MASS}"/>')
        for line in geoms[jidx] + parent_extra[jidx]:
            lines.append(inner + line)
        indent = inner
    lines += [
        f'{indent}<site name="{EE_SITE}" pos="{_fmt(arm.END_EFFECTOR_OFFSET)}" size="0.008" rgba="1 1 0 1"/>',
        f'{indent}<body name="{PAYLOAD_BODY}" pos="{_fmt(arm.END_EFFECTOR_OFFSET)}">',
        f'{indent}  <inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>',
        f'{indent}  <geom name="payload_geom" type="sphere" size="{PAYLOAD_RADIUS}" mass="0" '
        'rgba="0.2 0.2 0.2 0.3"/>',
        f"{indent}</body>",
    ]
    for jidx in range(len(arm.JOINTS) - 1, -1, -1):
        lines.append("    " + "  " * jidx + "</body>")
    lines.append("  </worldbody>")
    lines.append("  <tendon>")
    for m in arm.MUSCLES:
        lines += [
            f'    <spatial name="{m.name}" width="0.0015" rgba="0.8 0.2 0.2 1">',
            f'      <site site="{m.name}_origin"/>',
            f'      <geom geom="{m.name}_pulley" sidesite="{m.name}_side"/>',
            f'      <site site="{m.name}_insertion"/>',
            "    </spatial>",
        ]
    lines.append("  </tendon>")
    lines.append("  <actuator>")
    for m in arm.MUSCLES:
        lines.append(
            f'    <general name="{m.name}" tendon="{m.name}" gear="-1" '
            f'ctrlrange="0 {m.max_tension * CTRL_HEADROOM:.9g}"/>'
        )
    lines.append("  </actuator>")
    lines.append("  <sensor>")
    lines.append(f'    <framepos name="ee_pos" objtype="site" objname="{EE_SITE}"/>')
    lines.append("  </sensor>")
    lines.append("</mujoco>")
    return "\n".join(lines) + "\n"


def load_model(timestep: float = DEFAULT_TIMESTEP):
    """Compile the generated MJCF into a ``mujoco.MjModel`` (payload 0 kg)."""
    import mujoco

    try:
        return mujoco.MjModel.from_xml_string(build_mjcf(timestep))
    except ValueError as exc:  # mujoco reports compile errors as ValueError
        raise SimError(f"the generated LTDM-Arm model does not compile: {exc}") from exc


def set_payload_mass(model, mass_kg: float, scratch=None) -> None:
    """Set the payload at the hand to ``mass_kg`` (kg, >= 0): mass, sphere inertia, then mj_setConst.

    Args:
        model: the ``mujoco.MjModel`` from :func:`load_model` (changed in place).
        mass_kg: payload mass (kg).
        scratch: an ``MjData`` that ``mj_setConst`` may overwrite (a new one if None);
            never pass the MjData of a running simulation.
    """
    import mujoco

    mass = float(mass_kg)
    if not (math.isfinite(mass) and 0.0 <= mass <= 10.0 * arm.RATED_LOAD):
        raise SimError(f"payload must be a finite mass in [0, {10 * arm.RATED_LOAD}] kg, got {mass_kg!r}")
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, PAYLOAD_BODY)
    model.body_mass[bid] = mass
    model.body_inertia[bid] = 0.4 * mass * PAYLOAD_RADIUS**2
    mujoco.mj_setConst(model, scratch if scratch is not None else mujoco.MjData(model))


def write_mjcf(path: str = MODEL_PATH) -> str:
    """Write the generated MJCF to ``path`` and return the path."""
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(build_mjcf())
    return path


if __name__ == "__main__":  # pragma: no cover
    print(write_mjcf())
