"""The simulated LTDM-Arm behind the hardware's interface: tensions in, measurements out.

:class:`ArmPlant` takes the same command as the hub (15 cable tensions, N,
once per control period) and returns a :class:`Measurement` with what the
prototype's sensors report (joint angles, muscle lengths from the motor
encoders, tensions, end-effector position from the visual sensor). Pure
Python on MuJoCo; no rclpy.

One control period holds the command constant (zero-order hold) over
``substeps`` physics steps. It is run as ``mj_step2`` (finishes the step whose
positions and velocities were computed at the end of the previous period),
``substeps - 1`` calls of ``mj_step`` in one ``nstep`` call, and ``mj_step1``
(positions, tendons, sites and velocities at the new state, used for the
measurement and by the next period). That is exactly ``substeps`` physics
steps per period with no duplicated forward pass, and the measurement is
consistent with ``qpos``/``qvel`` at the end of the period.

Hardware-like effects (latency, force-loop lag, sheath friction, sensor
noise, quantisation) are in :mod:`ltdm_sim.effects`, all off by default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ltdm_msgs_py import arm

from . import SimError
from .effects import Effects, EffectsConfig
from .model import EE_SITE, load_model, set_payload_mass

#: Largest payload the plant accepts (kg): twice the rated load.
MAX_PAYLOAD = 2.0 * arm.RATED_LOAD


#: Longest physics step (s) the model is trusted at. Under bang-bang full tensions the joint
#: stops overshoot by ~0.06 rad at 0.5 ms (the default: 1 ms period, 2 substeps), 0.16 rad at
#: 1 ms and 0.3-1.6 rad at 2-5 ms; the wrist tendons wrap the wrong way ~0.07 rad past a stop
#: (ltdm_sim.model), and at 10 ms the arm diverges.
MAX_PHYSICS_STEP = 1e-3

#: Shortest and longest control period (s) a plant runs at (:class:`PlantConfig` ``dt``): a
#: hub or a node at a rate outside [1 / MAX_PERIOD, 1 / MIN_PERIOD] Hz cannot have one.
MIN_PERIOD = 1e-5
MAX_PERIOD = 0.1


@dataclass(frozen=True)
class PlantConfig:
    """How the plant runs.

    Attributes:
        dt: control period (s), the time one :meth:`ArmPlant.step` advances.
        substeps: physics steps per control period (timestep = dt / substeps).
        payload: mass at the hand (kg), in [0, MAX_PAYLOAD].
        seed: seed of the sensor noise (same seed, same run).
        effects: hardware-like effects (all off by default).
    """

    dt: float = arm.CONTROL_PERIOD
    substeps: int = 2
    payload: float = 0.0
    seed: int = 0
    effects: EffectsConfig = field(default_factory=EffectsConfig)

    def __post_init__(self) -> None:
        dt = self.dt
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not MIN_PERIOD <= dt <= MAX_PERIOD:
            raise SimError(f"dt must be a period in [{MIN_PERIOD:g}, {MAX_PERIOD:g}] s, got {dt!r}")
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, (int, np.integer)):
            raise SimError(f"substeps must be an integer, got {self.substeps!r}")
        if not 1 <= self.substeps <= 100:
            raise SimError(f"substeps must be in [1, 100], got {self.substeps}")
        step = self.dt / self.substeps
        if step > MAX_PHYSICS_STEP * (1 + 1e-9):
            need = math.ceil(self.dt / (MAX_PHYSICS_STEP / 2) - 1e-9)
            raise SimError(
                f"a physics step of {step * 1e3:g} ms (period {self.dt:g} s / {self.substeps} substeps) "
                f"is too long for the arm's joint stops (at most {MAX_PHYSICS_STEP * 1e3:g} ms): "
                f"use substeps >= {math.ceil(self.dt / MAX_PHYSICS_STEP - 1e-9)} "
                f"({need} for the default 0.5 ms)"
            )
        _check_payload(self.payload)
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise SimError(f"seed must be an integer >= 0, got {self.seed!r}")
        if not isinstance(self.effects, EffectsConfig):
            raise SimError(f"effects must be an EffectsConfig, got {type(self.effects).__name__}")


def _check_payload(mass) -> float:
    if isinstance(mass, bool) or not isinstance(mass, (int, float, np.floating, np.integer)):
        raise SimError(f"payload must be a mass in kg, got {mass!r}")
    m = float(mass)
    if not (math.isfinite(m) and 0.0 <= m <= MAX_PAYLOAD):
        raise SimError(f"payload must be within [0, {MAX_PAYLOAD}] kg, got {mass!r}")
    return m


@dataclass(frozen=True, init=False)
class Measurement:
    """What the arm's sensors report at the end of one control period (all arrays are copies).

    Attributes:
        t: time (s) since reset.
        q: joint angles (rad), shape (7,), arm.JOINT_NAMES order.
        qd: joint velocities (rad/s), shape (7,).
        muscle_length: muscle (cable) lengths (m), shape (15,), arm.MUSCLE_NAMES order.
        muscle_velocity: lengthening velocities (m/s), shape (15,).
        tension: measured cable tensions (N), shape (15,).
        ee_pos: end-effector position in the base frame (m), shape (3,).
        motor_pos: motor positions (rad), shape (15,):
            ``muscle_length = arm.MUSCLE_LENGTH_AT_ZERO - arm.SPOOL_RADIUS * motor_pos``
            (before length noise).
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    muscle_length: np.ndarray
    muscle_velocity: np.ndarray
    tension: np.ndarray
    ee_pos: np.ndarray
    motor_pos: np.ndarray

    def __init__(self, t, q, qd, muscle_length, muscle_velocity, tension, ee_pos, motor_pos) -> None:
        # The fields straight into the instance dict: the generated frozen __init__ calls
        # object.__setattr__ per field, ~3x the cost, and the plant makes one of these per period.
        d = self.__dict__
        d["t"] = t
        d["q"] = q
        d["qd"] = qd
        d["muscle_length"] = muscle_length
        d["muscle_velocity"] = muscle_velocity
        d["tension"] = tension
        d["ee_pos"] = ee_pos
        d["motor_pos"] = motor_pos


_F8 = np.dtype(np.float64)
_CMD_SHAPE = (arm.N_MUSCLES,)
#: MuJoCo's constraint type of a tendon's friction loss (the sheath friction's rows).
_FRICTION_TENDON = int(mujoco.mjtConstraint.mjCNSTR_FRICTION_TENDON)


def posture_problem(q: np.ndarray) -> str:
    """Why joint angles ``q`` (7,) rad are no start posture ("" if they are one): outside the
    joint ranges (by more than 1e-9 rad), naming the joints."""
    bad = (q < arm.JOINT_LOWER - 1e-9) | (q > arm.JOINT_UPPER + 1e-9)
    if not bad.any():
        return ""
    names = ", ".join(arm.JOINT_NAMES[i] for i in np.flatnonzero(bad))
    return f"q0 outside the joint ranges at {names}: {q}"


def _as_vector(x, n: int, what: str) -> np.ndarray:
    try:
        v = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise SimError(f"{what} must be {n} numbers, got {x!r}") from None
    if v.shape != (n,):
        raise SimError(f"{what} must have shape ({n},), got {v.shape}")
    if not np.isfinite(v).all():
        raise SimError(f"{what} must be finite, got {v}")
    return v


class PlantKernelView:
    """The plain plant's period as a compiled loop runs it (:meth:`ArmPlant.kernel_view`).

    One period of :meth:`ArmPlant.step` without effects is: clip the command to
    ``[0, max_tension]``, ``motor_tension += clipped - motor_tension`` (the lag of gain 1, as
    ``Effects.plain_command`` rounds it), ``ctrl[:] = motor_tension``, ``mj_step2``,
    ``substeps - 1`` times ``mj_step``, ``mj_step1``; it diverged if a joint velocity is not
    finite or a counter of ``bad_state`` is not 0. A compiled loop that runs k periods calls
    :meth:`ArmPlant.advance` with k, and raises :meth:`ArmPlant.diverged_error` at a divergence
    without counting that period.

    Attributes:
        functions: int64 (3,): addresses of ``mj_step``, ``mj_step1``, ``mj_step2``.
        pointers: int64 (2,): addresses of the ``mjModel`` and the ``mjData``.
        qpos, qvel: (7,) live views (rad, rad/s). ten_length, ten_velocity: (15,) live views
            (m, m/s). ee_pos: (3,) live view of the hand site (m). ctrl: (15,) the actuators'
            tensions (N), written by the loop.
        max_tension: (15,) N, the upper clip (read-only).
        bad_state: int32 (3,) live view of MuJoCo's bad-position, bad-velocity and
            bad-acceleration warning counters (``capi.DIVERGENCE_WARNINGS``): after the first
            two MuJoCo has reset the state by itself.
        dt: control period (s). substeps: physics steps per period.
    """

    def __init__(self, plant: ArmPlant, functions: np.ndarray, bad_state: np.ndarray) -> None:
        d = plant.data
        self._plant = plant
        self.functions = functions
        self.pointers = np.array([plant.model._address, d._address], dtype=np.int64)
        self.pointers.flags.writeable = False
        self.qpos, self.qvel, self.ctrl = d.qpos, d.qvel, d.ctrl
        self.ten_length, self.ten_velocity = d.ten_length, d.ten_velocity
        self.ee_pos = d.site_xpos[plant._ee]
        self.max_tension = np.array(plant._max, dtype=float)
        self.max_tension.flags.writeable = False
        self.bad_state = bad_state
        self.dt = plant.dt
        self.substeps = plant.substeps

    @property
    def motor_tension(self) -> np.ndarray:
        """The motor-side tension state (15,) N, updated in place by the loop (re-read after a reset)."""
        return self._plant.effects.motor_tension

    @property
    def steps(self) -> int:
        """Control periods since the reset (the clock is ``steps * dt``)."""
        return self._plant._steps


class ArmPlant:
    """The simulated arm.

    Args:
        config: how it runs (defaults: 1 ms period, 2 physics steps per period,
            no payload, no effects).
    """

    def __init__(self, config: PlantConfig | None = None) -> None:
        self.config = config if config is not None else PlantConfig()
        c = self.config
        self._dt = float(c.dt)
        self._substeps = int(c.substeps)
        self.model = load_model(timestep=self._dt / self._substeps)
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)
        self._ee = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, EE_SITE)
        self._max = arm.MAX_TENSION
        self._payload = 0.0
        self.effects = Effects(c.effects, self._dt, c.seed)
        self._steps = 0
        self._dense_j = np.zeros((self.model.ntendon, self.model.nv))
        # Hot path: views of the MjData buffers (fixed for the life of self.data) and buffers.
        d = self.data
        self._qpos, self._qvel, self._ctrl = d.qpos, d.qvel, d.ctrl
        self._ten_length, self._ten_velocity = d.ten_length, d.ten_velocity
        self._ee_pos = d.site_xpos[self._ee]
        # Live views of the warning counters of a diverged state: bad accelerations, and bad
        # positions or velocities, after which MuJoCo resets the state by itself (d.warning[i]
        # builds a new view per call).
        self._badqacc = d.warning[int(mujoco.mjtWarning.mjWARN_BADQACC)]
        self._badqpos = d.warning[int(mujoco.mjtWarning.mjWARN_BADQPOS)]
        self._badqvel = d.warning[int(mujoco.mjtWarning.mjWARN_BADQVEL)]
        self._cmd = np.array(arm.MIN_TENSION, dtype=float)
        self._no_tension = np.zeros(arm.N_MUSCLES)
        self._zero_len = np.asarray(arm.MUSCLE_LENGTH_AT_ZERO, dtype=float)
        # The spool radius as an array: the same division, without converting a scalar per call.
        self._spool_radius = np.full(arm.N_MUSCLES, arm.SPOOL_RADIUS)
        self._kernel_view: PlantKernelView | None = None
        #: Sheath friction: the joint-side tensions of the last period (:attr:`applied_tension`).
        self._joint_tension = np.array(arm.MIN_TENSION, dtype=float)
        self._fric_rows: slice | None = None  # the friction rows, once found (_friction_rows)
        self._set_payload(c.payload)
        self.reset()

    # -- properties ------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Control period (s)."""
        return self._dt

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return self._substeps

    @property
    def time(self) -> float:
        """Time since reset (s): steps * dt (no accumulated rounding)."""
        return self._steps * self._dt

    @property
    def payload(self) -> float:
        """Mass at the hand (kg)."""
        return self._payload

    @property
    def n_joints(self) -> int:
        return arm.N_JOINTS

    @property
    def n_muscles(self) -> int:
        return arm.N_MUSCLES

    @property
    def commanded_tension(self) -> np.ndarray:
        """The command (N), shape (15,), the last :meth:`step` stepped with, after its clip (a copy;
        the pretension after a reset): what the lower level was told, before any effect. The
        periods of a compiled loop (:meth:`kernel_view`) do not update it."""
        return self._cmd.copy()

    @property
    def applied_tension(self) -> np.ndarray:
        """Tensions that reached the joints in the last period (N), shape (15,), a copy.

        The actuator forces MuJoCo applied (``actuator_force``, after its ``ctrlrange``),
        so what the joints got, not only what was asked; with sheath friction, less the
        friction force its solver applied on each tendon (of the period's last physics step).
        """
        if self.effects.friction:
            return self._joint_tension.copy()
        return self.data.actuator_force.copy()

    @property
    def true_q(self) -> np.ndarray:
        """True joint angles (rad), shape (7,), without sensor effects (a copy)."""
        return self.data.qpos.copy()

    # -- run ------------------------------------------------------------------------------
    def set_payload(self, mass_kg: float) -> None:
        """Change the mass at the hand (kg, in [0, MAX_PAYLOAD]); takes effect at the next step."""
        self._set_payload(mass_kg)
        mujoco.mj_step1(self.model, self.data)  # refresh mass matrix for the next mj_step2

    def _set_payload(self, mass_kg: float) -> None:
        m = _check_payload(mass_kg)
        set_payload_mass(self.model, m, scratch=self._scratch)
        self._payload = m

    def reset(self, q0=None, *, keep_time: bool = False) -> Measurement:
        """Start again at rest at ``q0`` (rad, (7,), default arm.JOINT_MID).

        With ``keep_time`` (the next trial of one experiment) the clock runs on, the reset
        taking one control period (sim time stays strictly monotonic across the trials, as
        its log needs), and the sensor noise runs on too (a new draw each trial, not the
        same one again, which a learning controller could learn and cancel) with the same
        calibration biases (the same arm). Else (a new run) the clock restarts at 0, the
        noise is re-seeded and the biases redrawn: the same seed, the same run.

        Raises:
            SimError: ``q0`` of the wrong shape, not finite or outside the joint ranges.
        """
        q = np.array(arm.JOINT_MID) if q0 is None else _as_vector(q0, arm.N_JOINTS, "q0")
        why = posture_problem(q)
        if why:
            raise SimError(why)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = q
        self.data.qvel[:] = 0.0
        self.data.ctrl[:] = arm.MIN_TENSION
        self._cmd[:] = arm.MIN_TENSION
        self.effects.reset(reseed=not keep_time)
        if self.effects.friction:  # the pretension, through the sheaths (a cable at rest)
            self.effects.sheath(self.effects.motor_tension, self.data.ctrl, self.model.tendon_frictionloss)
            self._joint_tension[:] = arm.MIN_TENSION
        self._steps = self._steps + 1 if keep_time else 0
        mujoco.mj_step1(self.model, self.data)
        return self._measure()

    def step(self, tension_cmd) -> Measurement:
        """Apply ``tension_cmd`` (N, shape (15,)) for one control period and measure.

        Commands are clipped to [0, arm.MAX_TENSION] (a cable cannot push). The lower level's
        own limits are [arm.MIN_TENSION, arm.MAX_TENSION]: the driver and the sim node refuse a
        command outside them before it gets here, and the controller's are within them. (The
        clip stays at 0: ``ltdm_control.kernels`` runs this period bit for bit, clipping at 0.)

        Raises:
            SimError: wrong shape or non-finite command, or the simulation diverged.
        """
        x = tension_cmd
        # One test for the usual command, a finite float64 (15,) array: |x|^2 finite <=> all
        # finite. Anything else (or an absurd ~1e154 N that overflows |x|^2) takes the exact
        # checks, which raise on a wrong shape or NaN/inf.
        if (
            type(x) is not np.ndarray
            or x.dtype is not _F8
            or x.shape != _CMD_SHAPE
            or not math.isfinite(x.dot(x))
        ):
            x = _as_vector(x, arm.N_MUSCLES, "tension command")
        cmd = self._cmd  # a reused buffer (:attr:`commanded_tension` copies it)
        # clip(x, 0, max), as two ufuncs (np.clip's wrappers cost ~1.5 us more; x is finite)
        np.minimum(np.maximum(x, self._no_tension, out=cmd), self._max, out=cmd)
        m, d, fx = self.model, self.data, self.effects
        if fx.plain:
            self._ctrl[:] = fx.plain_command(cmd)
        elif fx.friction:
            fx.sheath(fx.command_to_motor_tension(cmd), self._ctrl, m.tendon_frictionloss)
            self._friction_rows_now()
        else:
            self._ctrl[:] = fx.command_to_motor_tension(cmd)
        mujoco.mj_step2(m, d)
        if self._substeps > 1:
            mujoco.mj_step(m, d, self._substeps - 1)  # nstep, positional: a keyword costs ~0.4 us
        if fx.friction:
            self._read_joint_tension()
        mujoco.mj_step1(m, d)
        qvel = self._qvel
        # |qvel|^2 finite <=> all finite (the exact test only when it is not, e.g. an overflow).
        diverged = not math.isfinite(qvel.dot(qvel)) and not np.isfinite(qvel).all()
        if diverged or self._badqacc.number or self._badqpos.number or self._badqvel.number:
            raise self.diverged_error()
        self._steps += 1
        return self._measure()

    def _friction_rows(self) -> slice | np.ndarray:
        """Sheath friction: the constraint rows of the tendons' friction loss, in tendon order.

        MuJoCo builds the friction rows before the limits (and there are no equality constraints
        or contacts here), so they are one run of rows in tendon order, the same every period:
        found once and kept as a slice while its ends are still friction rows (a few array reads
        instead of a search, ~15 us a period). Otherwise the rows found now (fancy index)."""
        d, fr, n = self.data, self._fric_rows, self.model.ntendon
        if fr is not None and d.nefc >= fr.stop and d.efc_type[fr.start] == _FRICTION_TENDON:
            if d.efc_type[fr.stop - 1] == _FRICTION_TENDON and d.efc_id[fr.start] == 0:
                return fr
        rows = np.flatnonzero(d.efc_type[: d.nefc] == _FRICTION_TENDON)
        if len(rows) == n and rows[-1] - rows[0] == n - 1 and (d.efc_id[rows] == np.arange(n)).all():
            self._fric_rows = slice(int(rows[0]), int(rows[-1]) + 1)
            return self._fric_rows
        self._fric_rows = None
        return rows

    def _friction_rows_now(self) -> None:
        """Sheath friction: give this period's friction bounds (``model.tendon_frictionloss``, just
        set) to the constraint rows the last ``mj_step1`` built with the previous period's, so
        that the period's first physics step uses them too (later steps build their own)."""
        d = self.data
        rows = self._friction_rows()
        if isinstance(rows, slice):
            d.efc_frictionloss[rows] = self.model.tendon_frictionloss
        else:
            d.efc_frictionloss[rows] = self.model.tendon_frictionloss[d.efc_id[rows]]

    def _read_joint_tension(self) -> None:
        """Sheath friction: the joint-side tensions (N, (15,)) of the physics step just done,
        the actuator forces less each tendon's friction force (MuJoCo's ``efc_force`` of its
        friction row, in the tendon's lengthening direction), before ``mj_step1`` builds the
        next rows."""
        d = self.data
        rows = self._friction_rows()
        jt = self._joint_tension
        jt[:] = d.actuator_force
        if isinstance(rows, slice):
            jt -= d.efc_force[rows]
        else:
            jt[d.efc_id[rows]] -= d.efc_force[rows]

    def diverged_error(self) -> SimError:
        """The error of :meth:`step` when a period ends with non-finite velocities or bad accelerations."""
        return SimError(f"the simulation diverged at t = {self.time:.4f} s")

    # -- compiled loops ---------------------------------------------------------------------
    def kernel_view(self) -> PlantKernelView:
        """What a compiled loop needs to run :meth:`step`'s period itself (see :class:`PlantKernelView`).

        Raises:
            SimError: hardware-like effects are on (a compiled loop runs the plain plant only),
                or MuJoCo's C API cannot be reached as :mod:`ltdm_sim.capi` expects.
        """
        if not self.effects.plain:
            raise SimError("a compiled loop runs the plant without hardware-like effects only")
        if self._kernel_view is None:
            from . import capi

            counter = capi.warning_counters(self.data, capi.DIVERGENCE_WARNINGS)
            self._kernel_view = PlantKernelView(self, capi.step_functions(), counter)
        return self._kernel_view

    def advance(self, periods: int) -> Measurement:
        """Count ``periods`` control periods that a compiled loop ran on :attr:`data`; the measurement now."""
        self._steps += int(periods)
        return self._measure()

    def pass_periods(self, periods: int) -> None:
        """Let ``periods`` control periods pass without stepping the physics: :attr:`time` (s)
        runs on, nothing else changes (the sim node's held state after a divergence, whose
        physics must not be stepped again until :meth:`reset`)."""
        self._steps += int(periods)

    def _measure(self) -> Measurement:
        """The sensors at the current state: fresh arrays (callers keep measurements)."""
        fx = self.effects
        if fx.plain:
            length = self._ten_length.copy()
            return Measurement(
                self._steps * self._dt,
                self._qpos.copy(),
                self._qvel.copy(),
                length,
                self._ten_velocity.copy(),
                fx.motor_tension.copy(),
                self._ee_pos.copy(),
                (self._zero_len - length) / self._spool_radius,
            )
        q, qd = fx.measure_joints(self._qpos.copy(), self._qvel.copy())
        length, velocity, tension, motor = fx.measure_muscles(
            self._ten_length.copy(), self._ten_velocity.copy()
        )
        ee = fx.measure_ee(self._ee_pos.copy())
        return Measurement(self.time, q, qd, length, velocity, tension, ee, motor)

    # -- helpers on a scratch MjData -------------------------------------------------------------
    def _pose(self, q) -> mujoco.MjData:
        s = self._scratch
        s.qpos[:] = _as_vector(q, arm.N_JOINTS, "q")
        mujoco.mj_kinematics(self.model, s)
        mujoco.mj_comPos(self.model, s)
        mujoco.mj_tendon(self.model, s)
        return s

    def muscle_lengths_at(self, q) -> np.ndarray:
        """Muscle lengths (m), shape (15,), at joint angles ``q`` (rad, (7,))."""
        return self._pose(q).ten_length.copy()

    def moment_arms_at(self, q) -> np.ndarray:
        """dl/dq (m/rad), shape (15, 7), at ``q``; joint torque from tensions f is ``-R.T @ f``."""
        return self._moment_arms(self._pose(q))

    def lengths_and_moment_arms_at(self, q) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`muscle_lengths_at` and :meth:`moment_arms_at` of one posture, posed once."""
        s = self._pose(q)
        return s.ten_length.copy(), self._moment_arms(s)

    def lengths_and_moment_arms_path(self, Q, lengths=None, moment_arms=None) -> tuple[np.ndarray, ...]:
        """:meth:`lengths_and_moment_arms_at` of every posture of ``Q`` (rad, (N, 7)), in order.

        The same MuJoCo calls on the same scratch data, one pose per row, written into
        ``lengths`` (N, 15) and ``moment_arms`` (N, 15, 7) (C-contiguous float64; new arrays
        when None). Returns them.

        Raises:
            SimError: ``Q`` not of shape (N, 7), or a row not finite (before any pose).
        """
        m = self.model
        Q = np.asarray(Q, dtype=float)
        if Q.ndim != 2 or Q.shape[1] != arm.N_JOINTS:
            raise SimError(f"q must have shape (N, {arm.N_JOINTS}), got {Q.shape}")
        if not np.isfinite(Q).all():
            _as_vector(Q[np.flatnonzero(~np.isfinite(Q).all(axis=1))[0]], arm.N_JOINTS, "q")
        n = Q.shape[0]
        Y = np.empty((n, m.ntendon)) if lengths is None else lengths
        R = np.empty((n, m.ntendon, m.nv)) if moment_arms is None else moment_arms
        for out, shape in ((Y, (n, m.ntendon)), (R, (n, m.ntendon, m.nv))):
            if type(out) is not np.ndarray or out.dtype != _F8 or out.shape != shape:
                raise SimError(f"outputs must be float64 arrays of shape {shape}")
            if not out.flags.c_contiguous:
                raise SimError("outputs must be C-contiguous")
        s = self._scratch
        qpos, ten_length, ten_J = s.qpos, s.ten_length, s.ten_J
        rownnz, rowadr, colind = m.ten_J_rownnz, m.ten_J_rowadr, m.ten_J_colind
        kinematics, com_pos, tendon = mujoco.mj_kinematics, mujoco.mj_comPos, mujoco.mj_tendon
        sparse2dense = mujoco.mju_sparse2dense
        for q, y, r in zip(Q, Y, R, strict=True):  # _pose, _moment_arms per row (sparse2dense zeroes r)
            qpos[:] = q
            kinematics(m, s)
            com_pos(m, s)
            tendon(m, s)
            y[:] = ten_length
            sparse2dense(r, ten_J, rownnz, rowadr, colind)
        return Y, R

    def _moment_arms(self, s: mujoco.MjData) -> np.ndarray:
        m = self.model
        R = np.zeros((m.ntendon, m.nv))
        mujoco.mju_sparse2dense(R, s.ten_J, m.ten_J_rownnz, m.ten_J_rowadr, m.ten_J_colind)
        return R

    def ee_pos_at(self, q) -> np.ndarray:
        """End-effector position (m), shape (3,), at ``q`` (forward kinematics of the model)."""
        return self._pose(q).site_xpos[self._ee].copy()

    def holding_torque_at(self, q) -> np.ndarray:
        """Joint torque (N m), shape (7,), the muscles must make to hold ``q`` at rest (gravity + payload)."""
        s = self._scratch
        s.qpos[:] = _as_vector(q, arm.N_JOINTS, "q")
        s.qvel[:] = 0.0
        mujoco.mj_fwdPosition(self.model, s)
        mujoco.mj_fwdVelocity(self.model, s)
        return s.qfrc_bias.copy()
