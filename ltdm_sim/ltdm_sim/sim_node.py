"""The sim node: the simulated arm on the same topics as the hardware driver.

Subscribes to ``topics.TENSION_COMMAND`` (Float64MultiArray, 15 tensions, N)
(in lock-step also to the controller's latched ``EXPERIMENT_STATE``, for its pace)
and publishes ``MEASUREMENT`` (the period's whole state in one message, with the hand;
what the controller takes), then ``JOINT_STATES``, ``MUSCLE_STATES`` (position = length m,
velocity m/s, effort = tension N), ``EE_MEASURED`` (the same values, for rviz, bags and
other tools) and ``DIAGNOSTICS``; in lock-step mode also ``CLOCK``, right after the
measurement.

Modes:

* ``lockstep``: every command received advances the plant by exactly one
  control period and is answered by exactly one state (and one /clock) whose
  stamp is the sim time. Until the first command arrives, the initial state
  is re-published every ``startup_republish`` s (wall time), so a controller
  that starts later still gets a state to answer; after that, one state per
  command, except that a stall (no command for ``stall_republish`` s of wall
  time: a controller restarted, or a lost message) re-publishes the latest
  state, so that the loop picks up again instead of waiting forever (checked
  every ``stall_republish / STALL_CHECKS`` s, so within 10 % of it).
  While the controller's ``EXPERIMENT_STATE`` says that no trial moves the arm
  (idle, paused, done, stopped: it holds the arm's posture), a command that
  would put sim time ahead of the wall clock waits for a wall-clock timer
  (``idle_real_time``, on by default; :data:`PACE_TICK`): the sim then runs
  at most at real time, as the arm would, instead of taking a core for
  nothing after the experiment; the steps and the states are the same, only
  later (``paced`` on /diagnostics).
* ``realtime``: a wall-clock timer steps the plant every period with the
  latest command; a command older than ``command_timeout_s`` s falls back to
  the pretension (the hub's watchdog does the same). Stamps are sim time
  (which tracks the wall clock, not /clock). A tick that finds periods missed
  steps them (at most ``MAX_CATCH_UP``); further behind (a stall) the sim skips
  the rest and counts an overrun: ``overruns``, ``skipped_periods`` and
  ``lag_s`` (how far sim time is behind the wall clock) on /diagnostics.

Commands are checked as the driver checks them (``command.tension_problem``):
15 finite tensions within [arm.MIN_TENSION, arm.MAX_TENSION] and a valid local
term, else refused whole, never clipped: counted in ``commands_rejected``, the
reason in ``last_reject_reason`` on /diagnostics (the driver's words), not
answered in lock-step, the previous command held in realtime.

The driver's safety interface, so that an operator's e-stop works on the sim
too: ``/ltdm/estop`` (Bool topic) and the ``/ltdm/estop``, ``/ltdm/reset_estop``
and ``/ltdm/enable`` services, and the latched ``/ltdm/driver/state``
(``enabled``, ``connected`` = disabled, ``estop``, ``fault``). Unless enabled,
the plant steps with the pretension whatever is commanded (lock-step still
answers each command: time goes on), as the driver sends the pretension. An
e-stop latches until ``reset_estop``, which answers ``"e-stop reset; state
connected"`` and is done at once (the driver asks the hub and gets to
``connected`` when the hub confirms); then enable again. The sim starts
``enabled`` (``start_enabled``; false waits for ``/ltdm/enable`` like the arm).
``enable`` is refused in ``estop`` and ``fault`` with the driver's words,
``"cannot enable in state <state> (<fault_reason>)"``.

``fault``: the simulation diverged. As the driver in FAULT goes on publishing the
hub's feedback and sending the pretension, the sim goes on answering: in both
modes every period (lock-step: every valid command, counted as submitted, as the
driver counts it) publishes the last finite state, held (the same values,
stamped with the period's sim time: the clock and /clock run on, one period per
answer), and ``tension_applied`` the pretension; the diverged physics are not
stepped again. ``reset_estop`` puts the arm back at its initial posture (its
time going on) and answers ``"fault reset"`` (the driver's words); then
``connected``. A divergence during an e-stop (which outranks a fault, as in
the driver) leaves the state ``estop`` with the same held state, and the
e-stop's reset puts the arm back too; so does the reset of an e-stop latched
during a fault: whichever reset leaves the fault, the plant is reset.

/diagnostics (every 1 / ``diagnostics_rate_hz`` s, wall time) uses the driver's
names: ``state``, ``fault_reason`` (the latest fault's or e-stop's reason),
``commands_submitted``, ``commands_rejected``, ``command_timeouts`` (a command
going stale while enabled, realtime only), ``last_reject_reason``,
``last_error``, and its message form: ``"<state>"``, or ``"<state>: <fault_reason>"``
in ``fault`` and ``estop``.

Parameters are the driver's where they mean the same (``command_timeout_s``,
``diagnostics_rate_hz``); the older ``command_timeout`` (s) and
``diagnostics_period`` (s) are accepted at start-up as deprecated aliases,
with a warning naming the new name (:data:`DEPRECATED_PARAMS`).

Every timer runs on the steady clock, not the node's: ``use_sim_time=true`` on
this node (``ltdm up sim --set use_sim_time=true`` sets it on every node)
changes nothing here.

The node is thin: :class:`SimCore` (no rclpy) turns commands into
measurements and keeps the counters; the node wires parameters, topics and
timers to it. rclpy is imported only when the node is built, so ``SimCore``
and :data:`SIM_PARAMS` import without ROS.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
from ltdm_msgs_py.errors import ParameterError
from ltdm_msgs_py.params import Param, ParamSet

from ltdm_msgs_py import arm, command, topics

from . import SimError
from .effects import MAX_FRICTION_MU_PHI, MAX_LATENCY_STEPS, REMOVED, EffectsConfig
from .plant import MAX_PAYLOAD, MAX_PERIOD, ArmPlant, Measurement, PlantConfig, posture_problem

#: Realtime: the most periods one timer tick steps to catch up with the wall clock; a sim
#: further behind (a stall) skips the rest, counted (``overruns``, ``skipped_periods``).
MAX_CATCH_UP = 5
#: Lock-step: the stall check runs this many times per ``stall_republish`` (at least every
#: ``STALL_CHECK_MIN`` s), so a stall is answered within 1 + 1/STALL_CHECKS of the threshold.
STALL_CHECKS = 10
STALL_CHECK_MIN = 1e-3
#: Lock-step, paced (:meth:`SimCore.follow_experiment`): the wall-clock timer that lets waiting
#: commands through ticks every ``PACE_TICK`` s (at least one period); sim time may fall behind
#: the wall clock by up to ``PACE_CATCH_UP`` periods and catch up at full speed (further behind,
#: a stall, is not made up). Commands go through at once while sim time is not ahead of the
#: wall clock: in bursts at full speed, then a wait; one timer callback per 5 periods, not one
#: per period (the CPU of the two was the same within the noise on the development VM: 72-77 %
#: of a core, the controller's posture hold and the plant at 1 kHz).
PACE_TICK = 0.005
PACE_CATCH_UP = 10

_EFFECT_FIELDS = tuple(f for f in dataclasses.fields(EffectsConfig))


#: Effects parameters there were once, and why they are gone (refused with this reason).
REMOVED_EFFECTS = {f"effects.{name}": why for name, why in REMOVED.items()}


def _effect_params() -> tuple[Param, ...]:
    out = [
        Param(
            "effects.preset",
            "string",
            "none",
            "hardware-like effects to start from: none (ideal) or prototype (EffectsConfig.prototype)",
            choices=("none", "prototype"),
            read_only=True,
        )
    ]
    # the largest values EffectsConfig takes, declared too (ros2 param describe, ltdm params)
    tops = {"latency_steps": MAX_LATENCY_STEPS, "friction_mu_phi": MAX_FRICTION_MU_PHI}
    for f in _EFFECT_FIELDS:
        kind = "int" if f.name == "latency_steps" else "double"
        out.append(
            Param(
                f"effects.{f.name}",
                kind,
                -1 if kind == "int" else -1.0,
                f"override of EffectsConfig.{f.name} (SI units, see ltdm_sim.effects); -1: preset value",
                min=-1,
                max=tops.get(f.name),
                read_only=True,
            )
        )
    return tuple(out)


#: Parameters of the sim node (also usable by a ROS-free runner).
SIM_PARAMS = ParamSet(
    (
        Param(
            "period",
            "double",
            arm.CONTROL_PERIOD,
            "control period (s)",
            min=1e-4,
            max=MAX_PERIOD,
            read_only=True,
        ),
        Param("substeps", "int", 2, "physics steps per control period", min=1, max=100, read_only=True),
        Param(
            "mode",
            "string",
            "lockstep",
            "lockstep: one period per command received; realtime: a wall-clock timer",
            choices=("lockstep", "realtime"),
            read_only=True,
        ),
        Param(
            "payload",
            "double",
            0.0,
            "mass at the hand (kg); may change at run time",
            min=0.0,
            max=MAX_PAYLOAD,
        ),
        Param("seed", "int", 0, "seed of the sensor noise", min=0, max=2**31 - 1, read_only=True),
        Param(
            "start_enabled",
            "bool",
            True,
            "start enabled (the controller's tensions applied at once); false: hold the pretension "
            "until /ltdm/enable, as the driver does",
            read_only=True,
        ),
        Param(
            "initial_posture",
            "double_array",
            [float(x) for x in arm.JOINT_MID],
            "joint angles at start (rad), arm.JOINT_NAMES order, within the joint ranges "
            "(the sim node; `ltdm run` starts every experiment at its path's start)",
            min=-2.0,
            max=2.0,
            length=arm.N_JOINTS,
            read_only=True,
        ),
        Param(
            "command_timeout_s",
            "double",
            0.05,
            "realtime mode: a command older than this (s) falls back to the pretension (the driver's "
            "command_timeout_s); at least 2 periods",
            min=1e-3,
            max=10.0,
        ),
        Param(
            "diagnostics_rate_hz",
            "double",
            2.0,
            "rate of /diagnostics (Hz, wall time; the driver's diagnostics_rate_hz)",
            min=1.0 / 60.0,  # one a minute: the deprecated diagnostics_period's longest (60 s)
            max=100.0,
            read_only=True,
        ),
        Param(
            "command_timeout",
            "double",
            0.0,
            "deprecated: use command_timeout_s (the same value, s); 0: not set",
            min=0.0,
            max=10.0,
            read_only=True,
        ),
        Param(
            "diagnostics_period",
            "double",
            0.0,
            "deprecated: use diagnostics_rate_hz = 1 / diagnostics_period (s, wall time); 0: not set",
            min=0.0,
            max=60.0,
            read_only=True,
        ),
        Param(
            "startup_republish",
            "double",
            0.2,
            "lockstep mode: re-publish the initial state this often (s, wall) until the first command",
            min=0.01,
            max=10.0,
            read_only=True,
        ),
        Param(
            "idle_real_time",
            "bool",
            True,
            "lockstep: while the controller's experiment state says no trial moves the arm (idle, "
            "paused, done, stopped), keep sim time from running ahead of the wall clock (real time) "
            "instead of stepping as fast as commands come; the same steps and states, later",
            read_only=True,
        ),
        Param(
            "stall_republish",
            "double",
            0.5,
            "lockstep: re-publish the latest state after this long (s, wall) without a command (0: never; "
            "above the controller's measurement_timeout, 0.2 s, which completes a lost part first)",
            min=0.0,
            max=60.0,
            read_only=True,
        ),
    )
    + _effect_params(),
    removed=REMOVED_EFFECTS,
)

#: The sim node's own parameters: its ROS loop (mode, enable, timeouts, diagnostics, re-publishing)
#: and its start posture. ``ltdm run``, ``sweep`` and ``replay`` step the plant themselves and use
#: only the others (period, substeps, payload, seed, effects.*): they refuse these as ``sim.*``.
NODE_ONLY_PARAMS = frozenset(
    {
        "mode",
        "start_enabled",
        "initial_posture",
        "command_timeout_s",
        "diagnostics_rate_hz",
        "command_timeout",
        "diagnostics_period",
        "startup_republish",
        "idle_real_time",
        "stall_republish",
    }
)


#: Deprecated sim parameter -> (the driver's name it became, old value -> new value, the new unit).
#: An alias left at 0 is not set; one set moves to its new name with a warning (:func:`resolve_deprecated`).
DEPRECATED_PARAMS = {
    "command_timeout": ("command_timeout_s", lambda v: v, "s"),
    "diagnostics_period": ("diagnostics_rate_hz", lambda v: 1.0 / v, "Hz"),
}


def resolve_deprecated(values: dict[str, Any], *, explicit: bool = False) -> tuple[dict[str, Any], list[str]]:
    """Validated SIM_PARAMS ``values`` with each deprecated alias that was set (not 0) moved to
    its new name, and a warning for each (the text names the new parameter and its unit).

    ``explicit``: ``values`` holds only the names the user gave (the node's overrides), so a
    new name given at its default still disagrees with an alias; otherwise (defaults filled
    in) a new name at its default counts as not given.

    Raises:
        ParameterError: the converted value is outside the new parameter's range, or both
            names were set to different values.
    """
    out, warnings = dict(values), []
    for old, (new, convert_value, unit) in DEPRECATED_PARAMS.items():
        v = out.get(old, 0.0)
        if not v:
            continue
        try:
            value = SIM_PARAMS[new].validate(convert_value(v))
        except ParameterError as exc:
            raise ParameterError(f"{old} (deprecated, use {new}): {v:g} gives {exc}") from None
        given = out.get(new, SIM_PARAMS[new].default)
        set_too = new in out if explicit else given != SIM_PARAMS[new].default
        if set_too and given != value:
            raise ParameterError(f"{old} (deprecated) = {v:g} and {new} = {given:g} disagree: set {new} only")
        out[new], out[old] = value, 0.0
        warnings.append(f"parameter {old} is deprecated: use {new} (here {new} = {value:g} {unit})")
    return out, warnings


def check_command_timeout(values: dict[str, Any]) -> None:
    """ParameterError if, in realtime mode, ``command_timeout_s`` is shorter than two periods:
    the controller's answer to one period's state would be stale at the next period's step (a
    period at or past the time-out steps the pretension every time), as the driver refuses
    (``ltdm_driver.core.DriverConfig``). Lock-step waits for each command: no time-out there."""
    if values.get("mode", "lockstep") != "realtime":
        return
    period, timeout = float(values["period"]), float(values["command_timeout_s"])
    if timeout < 2 * period:
        raise ParameterError(
            f"command_timeout_s={timeout:g}: shorter than 2 periods at period={period:g} s "
            f"({2e3 * period:g} ms): every command would be stale before the next one came"
        )


def effects_from_params(values: dict[str, Any]) -> EffectsConfig:
    """EffectsConfig from the ``effects.*`` parameter values (preset, then overrides)."""
    base = (
        EffectsConfig.prototype() if values.get("effects.preset", "none") == "prototype" else EffectsConfig()
    )
    over = {}
    for f in _EFFECT_FIELDS:
        v = values.get(f"effects.{f.name}", -1)
        if v != -1:
            if v < 0:
                raise ParameterError(f"effects.{f.name}: {v} is negative (use -1 for the preset's value)")
            over[f.name] = int(v) if f.name == "latency_steps" else float(v)
    try:
        return dataclasses.replace(base, **over)
    except SimError as exc:
        raise ParameterError(str(exc)) from None


def plant_config_from_params(values: dict[str, Any]) -> PlantConfig:
    """PlantConfig from validated sim parameters (raises ParameterError with the reason,
    also for an ``initial_posture`` outside the joint ranges, which the plant's reset refuses)."""
    why = posture_problem(np.asarray(values["initial_posture"], dtype=float))
    if why:
        raise ParameterError(f"initial_posture: {why}")
    try:
        return PlantConfig(
            dt=float(values["period"]),
            substeps=int(values["substeps"]),
            payload=float(values["payload"]),
            seed=int(values["seed"]),
            effects=effects_from_params(values),
        )
    except SimError as exc:
        raise ParameterError(str(exc)) from None


_PRETENSION = np.array(arm.MIN_TENSION, dtype=float)
_PRETENSION.setflags(write=False)


class SimCore:
    """Commands in, measurements out, with the counters the diagnostics report (no rclpy).

    Args:
        values: validated SIM_PARAMS values (defaults filled in); a deprecated alias set in
            them is moved to its new name (:func:`resolve_deprecated`; the warnings in
            :attr:`deprecations`).
    """

    def __init__(self, values: dict[str, Any]) -> None:
        values, self.deprecations = resolve_deprecated(values)
        check_command_timeout(values)
        self.values = dict(values)
        self.plant = ArmPlant(plant_config_from_params(values))
        self.commands = 0
        self.rejected = 0
        self.rejecting = False  #: the latest command was refused
        self.timeouts = 0
        self.last_error = ""
        #: why the latest rejected command was refused (the driver's ``last_reject_reason`` text)
        self.last_reject_reason = ""
        self._latest = np.array(arm.MIN_TENSION, dtype=float)
        self._latest_local = None
        self._latest_first = True
        self._latest_time = -float("inf")
        self._latest_stale = False  # the latest command went stale (counted in timeouts once)
        #: realtime: overruns (ticks that found the sim more than MAX_CATCH_UP periods behind
        #: the wall clock), the periods skipped then, and the periods stepped late (caught up)
        self.overruns = 0
        self.skipped_periods = 0
        self.late_periods = 0
        self._rt_origin: float | None = None
        self._rt_periods = 0
        #: lock-step: wall time (s) of the latest command or stall re-publish
        self._last_activity = -float("inf")
        #: lock-step: sim time no further than the wall clock (:meth:`follow_experiment`)
        self.paced = False
        #: lock-step, paced: commands dropped because more came than the paced sim steps
        self.paced_dropped = 0
        self._pace_origin = 0.0
        self._pace_steps = 0
        #: the tensions (15,) N of the latest step and the plant time (s) it started at
        self.applied = np.array(arm.MIN_TENSION, dtype=float)
        self.applied_t = 0.0
        #: the driver's states that apply to a sim: "enabled", "connected" (disabled), "estop",
        #: "fault" (the simulation diverged); the latest transition's reason (for the logs)
        self.state = "enabled" if values.get("start_enabled", True) else "connected"
        self.state_reason = "started enabled" if self.state == "enabled" else "started disabled"
        #: the driver's ``fault_reason``: the reason of the latest FAULT or ESTOP ("" before any)
        self.fault_reason = ""
        #: why the plant diverged, until a reset puts it back ("": it runs). Kept through an
        #: e-stop latched during the fault (or one the divergence happened in), so that the
        #: reset that leaves it resets the plant whichever path it takes.
        self.diverged = ""
        try:
            self.measurement: Measurement = self.plant.reset(np.asarray(values["initial_posture"], float))
        except SimError as exc:
            raise ParameterError(f"initial_posture: {exc}") from None

    def check(self, tension, local=None, *, local_checked: bool = False) -> np.ndarray | None:
        """Validated command (15,) N, or None (counted as rejected, reason in ``last_error``).

        The driver's rule (``ltdm_msgs_py.command.tension_problem``, as
        ``ltdm_driver.safety.validate_tensions``): 15 finite tensions within
        [arm.MIN_TENSION, arm.MAX_TENSION], else the whole command is refused and the previous
        one held (lock-step: not answered; realtime: the latest valid command stays), never
        clipped into range. ``local``: the command's ``ltdm_msgs_py.command.LocalTerm`` or None.
        ``local_checked``: ``local`` is known to pass ``command.local_term_problem`` (it came from
        ``convert.RawDecoder.command``, which refuses any other): not checked a second time.
        """
        why = command.tension_problem(tension)
        if why is None and local is not None and not local_checked:
            why = command.local_term_problem(*local)
            if why:
                why = f"tension command: {why}"
        if why:
            self.note_rejected(why)
            return None
        return np.asarray(tension, dtype=float)

    def note_rejected(self, reason: str) -> None:
        """Count a command refused (``reason``: why, as the driver's ``last_reject_reason``)."""
        self.rejecting = True  # /diagnostics says WARN until a command is taken again
        self.rejected += 1
        self.last_reject_reason = reason
        self.last_error = f"command rejected: {reason}"

    def _step(self, t: np.ndarray, local, first: bool = True) -> Measurement:
        """One period with ``command.apply`` of the command at the plant's latest measured lengths.

        :attr:`applied` is then what the plant stepped with (after its clip), from :attr:`applied_t`.
        A diverged plant is not stepped: the period passes (:meth:`_hold`).
        """
        self.applied_t = self.measurement.t
        if self.diverged:
            return self._hold()
        if self.state != "enabled":  # disabled, e-stopped or faulted: the pretension, as the driver sends
            t, local = _PRETENSION, None
        try:
            self.measurement = self.plant.step(command.apply(t, local, first, self.measurement.muscle_length))
        except SimError as exc:  # diverged: FAULT (an e-stop outranks it) until a reset
            self.diverged = f"{exc}: reset_estop puts the arm back at its initial posture"
            self.last_error = self.diverged
            if self.state != "estop":
                self._set_state("fault", self.diverged)
            self.plant.pass_periods(1)  # this period, with what the diverging step was told
            self.applied = self.plant.commanded_tension
            self.measurement = dataclasses.replace(self.measurement, t=self.plant.time)
            return self.measurement
        self.applied = self.plant.commanded_tension
        return self.measurement

    def _hold(self) -> Measurement:
        """One period of a diverged plant: the last finite state held (its values, stamped with
        the period's end, s), the pretension applied; the physics are not stepped."""
        self.plant.pass_periods(1)
        self.applied = _PRETENSION.copy()
        self.measurement = dataclasses.replace(self.measurement, t=self.plant.time)
        return self.measurement

    def on_command(self, tension, local=None, *, local_checked: bool = False) -> Measurement | None:
        """Lock-step: advance one period with ``tension`` (and its local term); None if invalid.

        In every state a valid command is counted and answered; in FAULT (or after a divergence
        in ESTOP) with the held last finite state, one period later (:meth:`_hold`).
        ``local_checked``: as :meth:`check`'s.
        """
        t = self.check(tension, local, local_checked=local_checked)
        if t is None:
            return None
        self.commands += 1
        self.rejecting = False
        return self._step(t, local)

    def latch(self, tension, now: float, local=None, *, local_checked: bool = False) -> bool:
        """Realtime: remember ``tension`` (and its local term) as the latest command at ``now`` (s, wall)
        (``local_checked``: as :meth:`check`'s)."""
        t = self.check(tension, local, local_checked=local_checked)
        if t is None:
            return False
        self.commands += 1
        self.rejecting = False
        self._latest, self._latest_local, self._latest_time = t, local, now
        self._latest_first = True
        self._latest_stale = False
        return True

    def tick(self, now: float) -> Measurement | None:
        """Realtime: one period with the latest command (its local term at the latest lengths),
        or the pretension if it is stale (older than ``command_timeout_s`` s; counted in
        :attr:`timeouts` while enabled, as the driver counts ``command_timeouts``). In FAULT
        the held last finite state, one period later (:meth:`_hold`)."""
        if now - self._latest_time > self.values["command_timeout_s"]:
            # a command that goes stale while enabled counts once, whatever it was (the
            # pretension too), as the driver counts its command_timeouts
            if self._latest_time > -float("inf") and not self._latest_stale and self.state == "enabled":
                self.timeouts += 1
            self._latest_stale = True
            self._latest = np.array(arm.MIN_TENSION, dtype=float)
            self._latest_local = None
        first, self._latest_first = self._latest_first, False
        return self._step(self._latest, self._latest_local, first)

    def start_clock(self, now: float) -> None:
        """Realtime: period k of the plant is due at ``now + k * dt`` (``now``: s, wall, monotonic)."""
        self._rt_origin, self._rt_periods = float(now), 0

    def due(self, now: float) -> int:
        """Realtime: how many periods to :meth:`tick` at ``now`` (s, wall) to keep up with the wall clock.

        Every period whose time has come since the last call, at most :data:`MAX_CATCH_UP`
        (more than one: counted in ``late_periods``); beyond that the sim fell behind (a
        stall): it counts an overrun, skips the rest (``skipped_periods``; sim time is then
        that many periods behind the wall clock, ``lag_s`` in the diagnostics) and steps
        MAX_CATCH_UP. The caller steps exactly the number returned.
        """
        if self._rt_origin is None:
            self.start_clock(now)
        elapsed = int((now - self._rt_origin) / self.plant.dt + 1e-9)
        n = elapsed - self._rt_periods
        if n <= 0:
            return 0
        if n > MAX_CATCH_UP:
            self.overruns += 1
            self.skipped_periods += n - MAX_CATCH_UP
            n = MAX_CATCH_UP
        self.late_periods += n - 1
        self._rt_periods = elapsed
        return n

    def note_command_time(self, now: float) -> None:
        """Lock-step: a command (valid or not) arrived at ``now`` (s, wall)."""
        self._last_activity = now

    def stall_due(self, now: float) -> bool:
        """Lock-step: whether to re-publish the latest state at ``now`` (s, wall).

        True once ``stall_republish`` s have passed since the latest command (after the
        first) or the latest stall re-publish; never with ``stall_republish`` 0.
        """
        limit = self.values["stall_republish"]
        if limit <= 0 or self.commands == 0 or now - self._last_activity < limit:
            return False
        self._last_activity = now
        return True

    def follow_experiment(self, text: str, now: float) -> bool:
        """Lock-step: the controller's experiment state ``text`` (``topics.EXPERIMENT_STATE``'s,
        e.g. ``"done 2"``), received at ``now`` (s, wall, monotonic), sets :attr:`paced`, which it
        returns: True in a phase of ``topics.EXPERIMENT_PHASES`` in which no trial moves the arm
        (not in ``topics.MOVING_PHASES``), with ``idle_real_time`` set. Paced, a command is stepped
        only while sim time since ``now`` is not ahead of the wall clock (:meth:`take_step`); the
        node holds the others for its pace timer. The sim then runs at real time at most (the
        controller holds the posture; as fast as commands come, it would take a core for
        nothing), with the same steps and states. An unknown text (another controller's) leaves
        it unpaced."""
        phase = text.split(" ", 1)[0]
        paced = bool(
            self.values["mode"] == "lockstep"
            and self.values["idle_real_time"]
            and phase in topics.EXPERIMENT_PHASES
            and phase not in topics.MOVING_PHASES
        )
        if paced and not self.paced:
            self._pace_origin, self._pace_steps = float(now), 0
        self.paced = paced
        return paced

    def take_step(self, now: float) -> bool:
        """Lock-step: whether a command may be stepped at ``now`` (s, wall, monotonic); a True
        counts the step. Always unpaced; paced, while the steps since pacing began are no more
        than the periods begun on the wall clock (sim time at most one period ahead of it). A
        sim more than :data:`PACE_CATCH_UP` periods behind (a stall) drops the rest of its
        lag."""
        if not self.paced:
            return True
        begun = int((now - self._pace_origin) / self.plant.dt + 1e-9) + 1
        self._pace_steps = max(self._pace_steps, begun - PACE_CATCH_UP)
        if self._pace_steps >= begun:
            return False
        self._pace_steps += 1
        return True

    # ----- the driver's safety interface --------------------------------------------------------
    def estop(self, reason: str) -> bool:
        """Latch the e-stop (the pretension from the next period); True if the state changed."""
        return self._set_state("estop", reason)

    def reset_estop(self) -> tuple[bool, str]:
        """Clear a latched e-stop or a FAULT at once; then ``connected`` (disabled): enable
        again, as after the driver's reset. (success, message).

        A diverged plant (a FAULT, or a divergence before or during the e-stop) is put back at
        its initial posture, its time going on (one period: ``ArmPlant.reset(keep_time=True)``).
        The messages: ``"fault reset"`` (the driver's), ``"e-stop reset; state connected"``
        (the driver's reset of an e-stop waits for the hub and says so; the sim's is done),
        ``"nothing to reset (<state>)"`` (the driver's).
        """
        was = self.state
        if was not in ("estop", "fault"):
            return True, f"nothing to reset ({was})"
        back = ""
        if self.diverged:
            self.measurement = self.plant.reset(
                np.asarray(self.values["initial_posture"], float), keep_time=True
            )
            self.diverged = ""
            back = "the arm back at its initial posture"
        if was == "fault":
            self._set_state("connected", f"fault reset on request: {back}")
            return True, "fault reset"
        self._set_state("connected", "e-stop reset" + (f": {back} (it had diverged)" if back else ""))
        return True, "e-stop reset" + (f"; {back} (it had diverged)" if back else "") + "; state connected"

    def enable(self, on: bool) -> tuple[bool, str]:
        """Enable (the commands applied) or disable (the pretension); (success, message), the
        driver's messages (``"cannot enable in state <state> (<fault_reason>)"`` in ESTOP and FAULT)."""
        if not on:
            if self.state == "enabled":
                self._set_state("connected", "disabled on request")
                return True, "disabled"
            return True, f"not enabled ({self.state})"
        if self.state == "enabled":
            return True, "already enabled"
        if self.state in ("estop", "fault"):
            return False, f"cannot enable in state {self.state} ({self.fault_reason})"
        self._set_state("enabled", "enabled on request")
        return True, "enabled"

    def _set_state(self, state: str, reason: str) -> bool:
        """Go to ``state`` for ``reason``; False if already there (as the driver's ``transition``)."""
        if state == self.state:
            return False
        self.state, self.state_reason = state, reason
        if state in ("fault", "estop"):
            self.fault_reason = reason
        return True

    def set_payload(self, mass: float) -> None:
        try:
            self.plant.set_payload(mass)
        except SimError as exc:
            raise ParameterError(f"payload: {exc}") from None
        self.values["payload"] = float(mass)

    def status(self) -> dict[str, Any]:
        """One diagnostic status (a dict for ``convert.diagnostic_array_msg``).

        The driver's key names and message form (``ltdm_driver.driver_node``): ``"<state>"``,
        ``"<state>: <fault_reason>"`` in FAULT and ESTOP. The level: ERROR in FAULT and ESTOP,
        WARN while the latest command was refused (the driver stays OK), else OK.
        """
        st = self.state
        bad = st in ("estop", "fault")
        level = "ERROR" if bad else "WARN" if self.rejecting else "OK"
        return {
            "name": "ltdm_sim: plant",
            "level": level,
            "message": st + (f": {self.fault_reason}" if bad else ""),
            "hardware_id": "ltdm_arm_sim",
            "values": {
                "mode": self.values["mode"],
                "state": st,
                "fault_reason": self.fault_reason,
                "sim_time_s": f"{self.plant.time:.6f}",
                "period_s": self.plant.dt,
                "substeps": self.plant.substeps,
                "payload_kg": self.plant.payload,
                "commands_submitted": self.commands,
                "commands_rejected": self.rejected,
                "last_reject_reason": self.last_reject_reason,
                "command_timeouts": self.timeouts,
                "last_error": self.last_error,
                **(
                    {
                        "overruns": self.overruns,
                        "skipped_periods": self.skipped_periods,
                        "late_periods": self.late_periods,
                        "lag_s": f"{self.skipped_periods * self.plant.dt:.6f}",
                    }
                    if self.values["mode"] == "realtime"
                    else {"paced": str(self.paced).lower(), "paced_dropped": self.paced_dropped}
                ),
            },
        }


def make_node(*, context=None, parameter_overrides=None, node_name: str = "ltdm_sim"):
    """Build the sim node (imports rclpy here). See the module docstring."""
    from ltdm_msgs_py.msgtypes import ros_types
    from ltdm_msgs_py.ros import declare_params
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node

    from ltdm_msgs_py import convert, ros

    class SimNode(Node):
        def __init__(self) -> None:
            super().__init__(node_name, context=context, parameter_overrides=parameter_overrides or [])
            self._types = ros_types()
            self._move_deprecated_overrides()
            values = declare_params(self, SIM_PARAMS, self._on_params)
            self.core = SimCore(values)
            T = self._types
            self._pub_measurement = ros.publisher(self, topics.MEASUREMENT, T)
            self._pub_joints = ros.publisher(self, topics.JOINT_STATES, T)
            self._pub_muscles = ros.publisher(self, topics.MUSCLE_STATES, T)
            self._pub_ee = ros.publisher(self, topics.EE_MEASURED, T)
            self._pub_diag = ros.publisher(self, topics.DIAGNOSTICS, T)
            self._pub_applied = ros.publisher(self, topics.TENSION_APPLIED, T)
            # the driver's safety interface (see the module docs)
            from std_srvs.srv import SetBool, Trigger

            self._pub_state = ros.publisher(self, topics.DRIVER_STATE, T)
            ros.subscription(self, topics.ESTOP, self._on_estop_topic, T)
            self.create_service(Trigger, topics.SRV_ESTOP[0], self._srv_estop)
            self.create_service(Trigger, topics.SRV_RESET_ESTOP[0], self._srv_reset)
            self.create_service(SetBool, topics.SRV_ENABLE[0], self._srv_enable)
            self._publish_state()
            self._lockstep = values["mode"] == "lockstep"
            self._pub_clock = None
            if self._lockstep:
                self._pub_clock = ros.publisher(self, topics.CLOCK, T)
            # Hot path: commands are taken and states published as CDR bytes (no rclpy message
            # objects; the same messages on the topics), through one preallocated buffer per topic.
            self._in_command = convert.RawDecoder.command(T)
            ros.subscription(self, topics.TENSION_COMMAND, self._on_command, T, raw=True)
            self._out_measurement = convert.MeasurementWriter(hand=True)
            self._out_clock = convert.CdrWriter.clock()
            self._out_joints = convert.CdrWriter.joint_state(arm.JOINT_NAMES, 2)
            self._out_muscles = convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, 3)
            self._out_ee = convert.CdrWriter.point_stamped()
            self._out_applied = convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, ("effort",))
            # Every timer on the steady (wall) clock, never the node's: with use_sim_time the
            # node's clock follows /clock, which the lock-step sim itself only advances when
            # a command comes, and nobody publishes in realtime mode; timers on it never fire.
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            self._commanders = ros.PublisherWatch(self, topics.TENSION_COMMAND.name, "tension commands")
            self.create_timer(1.0 / values["diagnostics_rate_hz"], self._publish_diagnostics, clock=steady)
            self._stall_timer = None
            if self._lockstep:
                self._startup = self.create_timer(
                    values["startup_republish"], self._republish_initial, clock=steady
                )
                self.core.note_command_time(time.monotonic())
                # paced (no trial moves the arm): commands wait for this timer's next tick
                self._pending: list[tuple[Any, Any]] = []
                self._pace_timer = None
                if values["idle_real_time"]:
                    tick = max(PACE_TICK, self.core.plant.dt)
                    self._pace_timer = self.create_timer(tick, self._on_pace, clock=steady)
                    self._pace_timer.cancel()
                    ros.subscription(self, topics.EXPERIMENT_STATE, self._on_experiment_state, T)
                stall = values["stall_republish"]
                if stall > 0:
                    check = max(stall / STALL_CHECKS, min(stall, STALL_CHECK_MIN))
                    self._stall_timer = self.create_timer(check, self._republish_stalled, clock=steady)
                self._publish(self.core.measurement)
            else:
                self._startup = None  # (the realtime clock starts at the first tick: core.due)
                self.create_timer(self.core.plant.dt, self._on_tick, clock=steady)
            self.get_logger().info(f"LTDM-Arm sim up: {values['mode']}, period {self.core.plant.dt} s")

        def _move_deprecated_overrides(self) -> None:
            """Move a deprecated alias given at start-up (parameter file, ``-p``, overrides) to
            its new name before the parameters are declared, with a warning: the node's
            parameters then say what runs (``ros2 param get`` of the new name; the alias 0).

            rclpy keeps the overrides in ``Node._parameter_overrides`` (name -> Parameter), which
            ``ltdm_msgs_py.ros.declare_params`` reads too. Raises ParameterError as the spec does.
            """
            from rclpy.parameter import Parameter

            ov = getattr(self, "_parameter_overrides", None)
            if not ov:
                return
            names = [n for old, (new, _, _) in DEPRECATED_PARAMS.items() for n in (old, new)]
            given = SIM_PARAMS.validate({n: ov[n].value for n in names if n in ov}, partial=True)
            moved, warnings = resolve_deprecated(given, explicit=True)
            for name, value in moved.items():
                if name not in given or given[name] != value:
                    ov[name] = Parameter(name, value=value)
            for text in warnings:
                self.get_logger().warning(text)

        # -- callbacks ------------------------------------------------------------------------
        def _on_params(self, changed: dict[str, Any]) -> None:
            if "command_timeout_s" in changed:  # checked first: a refusal changes nothing
                check_command_timeout({**self.core.values, **changed})  # refused with its reason
            if "payload" in changed:
                self.core.set_payload(changed["payload"])
            if "command_timeout_s" in changed:
                self.core.values["command_timeout_s"] = changed["command_timeout_s"]

        def _on_command(self, data: bytes) -> None:
            try:
                # a local term decoded is a valid one (the decoder refuses any other): the core
                # does not check it again (~10 us of the period)
                tension, local = self._in_command.decode(data)
            except Exception as exc:  # a malformed message must not kill the sim
                self.core.note_rejected(str(exc))
                self.get_logger().warning(self.core.last_error, throttle_duration_sec=1.0)
                return
            now = time.monotonic()
            if self._lockstep:
                self.core.note_command_time(now)
                if self._pending or not self.core.take_step(now):
                    self._pending.append((tension, local))  # paced: stepped at a later tick
                    if len(self._pending) > PACE_CATCH_UP:
                        # commands faster than real time while paced (a controller answers one
                        # state with one command: a second publisher?): the newest ones count,
                        # as the QoS promises; the dropped are said, not queued for ever
                        del self._pending[0]
                        self.core.paced_dropped += 1
                        self.get_logger().warning(
                            f"{self.core.paced_dropped} commands dropped: they came faster than the "
                            "paced sim steps (real time while no trial moves the arm); "
                            f"{self._commanders.count} publisher(s) on {topics.TENSION_COMMAND.name}",
                            throttle_duration_sec=5.0,
                        )
                else:
                    self._step_lockstep(tension, local)
            elif not self.core.latch(tension, now, local, local_checked=True):
                self.get_logger().warning(self.core.last_error, throttle_duration_sec=1.0)

        def _step_lockstep(self, tension, local) -> None:
            before = self.core.state, self.core.diverged
            m = self.core.on_command(tension, local, local_checked=True)
            if m is None:
                self.get_logger().warning(self.core.last_error, throttle_duration_sec=1.0)
                return
            self._said_divergence(*before)
            self._publish(m)
            self._publish_applied()

        def _on_pace(self) -> None:
            now = time.monotonic()
            while self._pending and self.core.take_step(now):
                self._step_lockstep(*self._pending.pop(0))

        def _on_experiment_state(self, msg) -> None:
            was = self.core.paced
            if self.core.follow_experiment(msg.data, time.monotonic()) == was:
                return
            if self.core.paced:
                self._pace_timer.reset()
            else:  # a trial moves the arm again: what waits goes now, the rest at once
                self._pace_timer.cancel()
                self._on_pace()
            what = "at most real time" if self.core.paced else "as fast as commands come"
            self.get_logger().info(f"experiment {msg.data!r}: lock-step {what}")

        def _on_tick(self) -> None:
            now = time.monotonic()
            for _ in range(self.core.due(now)):
                before = self.core.state, self.core.diverged
                m = self.core.tick(now)
                self._said_divergence(*before)
                self._publish(m)
                self._publish_applied()

        def _said_divergence(self, state: str, diverged: str) -> None:
            """After a step: log a divergence it found, and publish the state it changed to
            (before the held measurement goes out, so that its answer knows)."""
            if self.core.diverged and not diverged:
                self.get_logger().error(self.core.diverged)
            if self.core.state != state:
                self._publish_state()

        def _publish_state(self) -> None:
            self._pub_state.publish(convert.string_msg(self.core.state, self._types))

        def _on_estop_topic(self, msg) -> None:
            if msg.data:
                self._estop("e-stop topic")

        def _estop(self, why: str) -> None:
            if self.core.estop(why):
                self.get_logger().warning(f"-> estop: {why}")
                self._publish_state()

        def _srv_estop(self, request, response):
            self._estop("e-stop service")
            response.success, response.message = True, "e-stop latched"
            return response

        def _srv_reset(self, request, response):
            before = self.core.state
            response.success, response.message = self.core.reset_estop()
            if self.core.state != before:
                # No extra state: the loop goes on through a fault (one state per command in
                # lock-step; a second one would start a second loop beside it).
                self.get_logger().info(f"{before} -> {self.core.state}: {self.core.state_reason}")
                self._publish_state()
            return response

        def _srv_enable(self, request, response):
            before = self.core.state
            response.success, response.message = self.core.enable(bool(request.data))
            if self.core.state != before:
                self.get_logger().info(f"{before} -> {self.core.state}: {self.core.state_reason}")
                self._publish_state()
            return response

        def _publish_applied(self) -> None:
            c = self.core
            self._pub_applied.publish(self._out_applied.fill(convert.ns_from_sec(c.applied_t), c.applied))

        def _republish_initial(self) -> None:
            # until a command is accepted (a refused one, say a stray `ros2 topic pub` before the
            # controller starts, must not end it: the stall re-publish starts only after one)
            if self.core.commands == 0:
                self._publish(self.core.measurement)
            elif self._startup is not None:
                self._startup.cancel()
                self.destroy_timer(self._startup)
                self._startup = None

        def _republish_stalled(self) -> None:
            if self.core.stall_due(time.monotonic()):
                self._publish(self.core.measurement)

        def _publish_diagnostics(self) -> None:
            self._commanders.check()
            self._pub_diag.publish(
                convert.diagnostic_array_msg(self.core.plant.time, [self.core.status()], types=self._types)
            )

        def _publish(self, m: Measurement) -> None:
            ns = convert.ns_from_sec(m.t)
            # The measurement first: it is what the controller waits for (in lock-step the loop's
            # period), and the publishes after it run while the controller computes.
            self._pub_measurement.publish(
                self._out_measurement.fill(
                    ns, m.q, m.qd, m.muscle_length, m.muscle_velocity, m.tension, m.ee_pos
                )
            )
            if self._pub_clock is not None:
                self._pub_clock.publish(self._out_clock.fill(ns))
            self._pub_joints.publish(self._out_joints.fill(ns, m.q, m.qd))
            muscles = self._out_muscles.fill(ns, m.muscle_length, m.muscle_velocity, m.tension)
            self._pub_muscles.publish(muscles)
            self._pub_ee.publish(self._out_ee.fill(ns, m.ee_pos))

    return SimNode()


def main(args=None) -> None:
    """Console script ``sim_node``."""
    from ltdm_msgs_py.ros import spin_node

    spin_node(make_node, args)


if __name__ == "__main__":
    main()
