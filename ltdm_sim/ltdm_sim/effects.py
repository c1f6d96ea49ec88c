"""Hardware-like effects of the simulated arm, each off by default.

:class:`EffectsConfig` says which effects are on and how strong;
:class:`Effects` applies them inside :class:`ltdm_sim.plant.ArmPlant`. Pure
numpy, deterministic for a given seed (one ``numpy.random.Generator``).

Command path (applied in this order, once per control period):

1. latency: the command takes effect ``latency_steps`` control periods late
   (the UDP/EtherCAT round trip); until then the pretension is applied.
2. motor force-loop lag: the motor-side tension follows the command as a
   first-order lag with time constant ``force_lag_tau`` (s), discretised
   exactly for a command held over one period. The plant then holds the lag's end-of-period
   value over the whole period (it applies one tension a period), so the force arrives a
   little early: the effective delay of a 5 ms lag is 4.5 ms at 1 kHz, 2.9 ms at 200 Hz
   and 1.6 ms at 100 Hz (an effects review; the tables of docs/robustness.md were made at
   1 kHz). ``latency_steps`` counts periods, not seconds: the prototype's 2 periods are
   2 ms at 1 kHz, 20 ms at 100 Hz.
3. sheath friction (capstan): Coulomb friction of each cable in its sheath, by
   MuJoCo's tendon ``frictionloss``. A sliding cable's joint-side tension is
   ``T_motor * exp(-mu_phi)`` while it shortens (v < 0, the motor reels in: up to
   ``1 - exp(-mu_phi)`` of its tension lost on the way) and ``T_motor * exp(mu_phi)``
   while the arm pulls it out (v > 0); a cable at rest is held anywhere between the
   two (static friction). MuJoCo applies ``T_motor * cosh(mu_phi)`` through the
   actuator and a friction loss of up to ``T_motor * sinh(mu_phi)`` through its
   constraint solver, updated every period from the motor tension
   (:meth:`Effects.sheath`). The solver treats the friction implicitly, so it is stable
   at any tension: an earlier smooth law, ``exp(mu_phi * tanh(v / v0))`` with v of the
   period before, acted as an explicit damper of ``T mu_phi / v0`` inside its band and
   made the light roll joints chatter, the velocity flipping sign every period, when
   held under 20-40 N of co-contraction (a physics review). This makes a
   direction-dependent loss, a hysteresis loop in tension vs. length.

Sensor path: the tension sensor sits at the motor end (it measures
``T_motor``, not what reaches the joint), plus Gaussian noise; joint angles
get a fixed calibration bias (drawn at a full reset, kept between trials), noise and encoder
quantisation; muscle lengths come from the motor encoders (quantised in motor
radians through ``arm.SPOOL_RADIUS``) plus noise; velocities and the
end-effector position (the external visual sensor) get noise.

Payload is not an effect here; it is ``PlantConfig.payload`` /
``ArmPlant.set_payload``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from ltdm_msgs_py import arm

from . import SimError

#: Largest capstan exponent mu*phi of the cable sheaths that EffectsConfig accepts: a paid-out
#: cable's joint-side tension is at most exp(MAX_FRICTION_MU_PHI) times the motor's.
MAX_FRICTION_MU_PHI = 2.0
#: Effects there were once -> why they are gone (refused with the reason, here and by the
#: sim node's parameters, ``ltdm_sim.sim_node.REMOVED_EFFECTS``).
REMOVED = {
    "friction_v0": (
        "the sheath friction is MuJoCo's tendon friction loss since the twentieth session, true "
        "static friction solved implicitly, with no velocity band to set (leave it out; "
        "effects.friction_mu_phi is the friction's strength, not its band)"
    ),
}
#: Least tendon friction loss the sheath split gives (N): keeps every tendon's constraint row.
_MIN_FRICTION_LOSS = 1e-9
#: Longest command latency EffectsConfig accepts (control periods).
MAX_LATENCY_STEPS = 1000


@dataclass(frozen=True)
class EffectsConfig:
    """Strength of each hardware-like effect; every default is "off".

    Attributes:
        angle_noise_std: joint angle sensor noise, standard deviation (rad).
        angle_bias_std: per-joint calibration offset drawn at reset, std (rad).
        angle_resolution: joint angle encoder step (rad); 0: not quantised.
        joint_velocity_noise_std: joint velocity noise, std (rad/s).
        tension_noise_std: tension sensor noise, std (N).
        length_noise_std: muscle length noise, std (m).
        motor_resolution: motor encoder step (rad of motor); the muscle length
            is quantised to ``SPOOL_RADIUS * motor_resolution``; 0: off.
        length_velocity_noise_std: muscle velocity noise, std (m/s).
        ee_noise_std: end-effector (visual sensor) noise per axis, std (m).
        force_lag_tau: motor force-loop time constant (s); 0: no lag.
        friction_mu_phi: capstan exponent mu*phi of the cable sheath
            (friction coefficient times wrap angle, dimensionless); 0: off.
        latency_steps: command latency in control periods (>= 0).
    """

    angle_noise_std: float = 0.0
    angle_bias_std: float = 0.0
    angle_resolution: float = 0.0
    joint_velocity_noise_std: float = 0.0
    tension_noise_std: float = 0.0
    length_noise_std: float = 0.0
    motor_resolution: float = 0.0
    length_velocity_noise_std: float = 0.0
    ee_noise_std: float = 0.0
    force_lag_tau: float = 0.0
    friction_mu_phi: float = 0.0
    latency_steps: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "latency_steps":
                top = MAX_LATENCY_STEPS
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= top:
                    raise SimError(f"effects.latency_steps must be an integer in [0, {top}], got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise SimError(f"effects.{f.name} must be a finite number >= 0, got {v!r}")
        if self.friction_mu_phi > MAX_FRICTION_MU_PHI:
            mu_phi, top = self.friction_mu_phi, MAX_FRICTION_MU_PHI
            raise SimError(f"effects.friction_mu_phi {mu_phi} is implausibly large (> {top:g})")

    @classmethod
    def prototype(cls) -> EffectsConfig:
        """A stand-in for the LTDM-Arm prototype (paper section 5.2).

        The paper blames the prototype's larger errors on manufacturing
        tolerances, nonlinear joint friction, sensor quantisation and cable
        transmission errors. The numbers are plausible for the hardware it
        describes, not measured:

        * joint angle: 14-bit absolute encoders (2*pi/16384 = 0.38 mrad),
          0.3 mrad noise, 2 mrad calibration offsets (assembly tolerance);
        * motors: 4096-count encoders (15 um of cable per count at the 10 mm winch);
        * tension sensors: 0.3 N noise (strain gauge, ~0.1 % of full scale);
        * force loop: 5 ms time constant; UDP + EtherCAT: 2 ms latency;
        * Bowden sheaths: mu*phi = 0.15 (about 14 % tension loss when reeling
          in, e.g. mu = 0.1 over 1.5 rad of total bend);
        * visual sensor: 0.3 mm noise.
        """
        return cls(
            angle_noise_std=3e-4,
            angle_bias_std=2e-3,
            angle_resolution=2 * math.pi / 16384,
            joint_velocity_noise_std=0.01,
            tension_noise_std=0.3,
            length_noise_std=2e-6,
            motor_resolution=2 * math.pi / 4096,
            length_velocity_noise_std=1e-4,
            ee_noise_std=3e-4,
            force_lag_tau=0.005,
            friction_mu_phi=0.15,
            latency_steps=2,
        )

    @classmethod
    def from_mapping(cls, values) -> EffectsConfig:
        """Build from a mapping of field names (unknown names raise SimError)."""
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        gone = sorted(unknown & set(REMOVED))
        if gone:
            raise SimError("; ".join(f"effects.{name} is no more: {REMOVED[name]}" for name in gone))
        if unknown:
            raise SimError(f"unknown effects: {', '.join(sorted(unknown))}")
        return cls(**dict(values))


def _quantise(x: np.ndarray, step: float) -> np.ndarray:
    return np.round(x / step) * step if step > 0 else x


class Effects:
    """The state of the effects (latency queue, lagged tension, noise stream) of one plant.

    Args:
        config: which effects and how strong.
        dt: control period (s).
        seed: seed of the noise generator (re-seeded by a full :meth:`reset`).
    """

    def __init__(self, config: EffectsConfig, dt: float, seed: int) -> None:
        self.config = config
        self.dt = float(dt)
        self.seed = int(seed)
        c = config
        self._lag_gain = 1.0 - math.exp(-self.dt / c.force_lag_tau) if c.force_lag_tau > 0 else 1.0
        self._queue = np.empty((c.latency_steps + 1, arm.N_MUSCLES))
        #: True when every effect is off: the plant then skips this class on its hot path
        #: (:meth:`plain_command` and plain copies of the sensors give the same numbers).
        self.plain = all(getattr(c, f.name) == 0 for f in fields(c))
        #: Sheath friction on: the plant applies :meth:`sheath`'s split of the motor tension.
        self.friction = c.friction_mu_phi > 0
        self._cosh = math.cosh(c.friction_mu_phi)
        self._sinh = math.sinh(c.friction_mu_phi)
        self.reset()

    def reset(self, reseed: bool = True) -> None:
        """Empty the latency queue (pretension) and settle the lag.

        ``reseed`` (a new run): also re-seed the noise generator and redraw the calibration
        biases. Without it (the next trial on the same arm) the noise stream runs on and the
        biases (a fixed assembly offset, ``angle_bias`` (7,) rad) stay.
        """
        if reseed:
            self.rng = np.random.default_rng(self.seed)
        self._queue[:] = arm.MIN_TENSION
        self._head = 0
        self.motor_tension = np.array(arm.MIN_TENSION, dtype=float)
        if reseed:
            c = self.config
            self.angle_bias = np.zeros(arm.N_JOINTS)
            if c.angle_bias_std > 0:
                self.angle_bias = self.rng.normal(0.0, c.angle_bias_std, arm.N_JOINTS)

    # -- command path -------------------------------------------------------------------------
    def command_to_motor_tension(self, cmd: np.ndarray) -> np.ndarray:
        """One control period of the latency and the force loop.

        Args:
            cmd: commanded tension (N), shape (15,), already clipped.

        Returns:
            ``self.motor_tension`` (N), shape (15,), updated in place (not a copy): the motor-side
            tension, which is what reaches the joints unless the sheaths take their share
            (:attr:`friction`, :meth:`sheath`).
        """
        c = self.config
        if c.latency_steps:
            self._queue[self._head] = cmd
            self._head = (self._head + 1) % self._queue.shape[0]
            cmd = self._queue[self._head]  # the oldest entry: latency_steps periods ago
        mt = self.motor_tension
        mt += self._lag_gain * (cmd - mt)
        return mt

    def sheath(self, motor_tension: np.ndarray, ctrl: np.ndarray, frictionloss: np.ndarray) -> None:
        """Split the motor tension (N, (15,)) into what MuJoCo applies, in place: the actuator's
        ``ctrl`` = T cosh(mu_phi) and the tendon's ``frictionloss`` = T sinh(mu_phi) (N, (15,)
        each), so that a sliding cable pulls T exp(-+mu_phi) at the joint and one at rest is
        held in between (the module docs)."""
        np.multiply(motor_tension, self._cosh, out=ctrl)
        np.multiply(motor_tension, self._sinh, out=frictionloss)
        # never 0: MuJoCo leaves a tendon without friction loss out of its constraint rows, and
        # a cable at 0 N would then have none in the next period's first physics step
        np.maximum(frictionloss, _MIN_FRICTION_LOSS, out=frictionloss)

    def plain_command(self, cmd: np.ndarray) -> np.ndarray:
        """:meth:`command_to_motor_tension` when every effect is off (``self.plain``), same numbers.

        Returns ``self.motor_tension`` itself (updated in place), not a copy.
        """
        mt = self.motor_tension
        mt += cmd - mt  # the lag with gain 1, rounded exactly as the general path
        return mt

    # -- sensor path --------------------------------------------------------------------------
    def _noise(self, std: float, n: int) -> np.ndarray | float:
        return self.rng.normal(0.0, std, n) if std > 0 else 0.0

    def measure_joints(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Measured joint angles (rad) and velocities (rad/s), shape (7,) each, from the true ones."""
        c = self.config
        qm = _quantise(q + self.angle_bias + self._noise(c.angle_noise_std, q.size), c.angle_resolution)
        return qm, qd + self._noise(c.joint_velocity_noise_std, qd.size)

    def measure_muscles(
        self, length: np.ndarray, velocity: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Measured muscle length (m), velocity (m/s), tension (N) and motor position (rad), (15,) each."""
        c = self.config
        motor = (arm.MUSCLE_LENGTH_AT_ZERO - length) / arm.SPOOL_RADIUS
        if c.motor_resolution > 0:
            motor = _quantise(motor, c.motor_resolution)
            lm = arm.MUSCLE_LENGTH_AT_ZERO - arm.SPOOL_RADIUS * motor
        else:
            lm = length.copy()
        lm += self._noise(c.length_noise_std, length.size)
        vm = velocity + self._noise(c.length_velocity_noise_std, velocity.size)
        tm = self.motor_tension + self._noise(c.tension_noise_std, length.size)
        return lm, vm, tm, motor

    def measure_ee(self, pos: np.ndarray) -> np.ndarray:
        """Measured end-effector position (m), shape (3,)."""
        return pos + self._noise(self.config.ee_noise_std, 3)
