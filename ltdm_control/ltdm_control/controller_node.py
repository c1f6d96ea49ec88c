"""The controller node: measurements from the sim or the driver in, tension commands out.

Wiring only; the algorithm lives in :class:`~ltdm_control.session.ExperimentSession`
and the controllers, built by :func:`ltdm_control.build.build_session` from the
same :data:`~ltdm_control.build.CONTROL_PARAMS` that ``ltdm run`` uses.

Topics (``ltdm_msgs_py.topics``; the sim node and the driver node publish the same):

* subscribes MEASUREMENT (``state_input = measurement``, the default: a period's joints,
  muscles and, from the sim, hand in one message) or JOINT_STATES (7: rad, rad/s),
  MUSCLE_STATES (15: length m, velocity m/s, tension N) and, with ``ee_source = topic``,
  EE_MEASURED (``state_input = topics``: the parts matched by their stamps); with
  ``ee_source = sensor`` also EE_MEASURED. ``topic``: the hand position that comes with the
  states (MEASUREMENT's hand entries, or EE_MEASURED stamped like the joint states, as the
  sim publishes both). ``sensor``: a separate hand sensor (a camera,
  motion capture) on its own rate and clock; each measurement takes its latest
  position received within ``measurement_timeout`` s (wall), else NaN (a lost
  marker: recorded, and left out of the error metrics). The driver has no
  end-effector sensor: with ``ee_source = model`` the hand position is the forward
  kinematics of the measured joint angles on the controller's model. The hand
  position is recorded and scored, never a control input;
* publishes TENSION_COMMAND (15, N; reliable keep-last-1) exactly once per
  assembled measurement, ACTIVATION (15 excitations in [0, 1], the ones that
  produced the command), EE_DESIRED (during trials; both at every ``monitor_every``-th
  command only, default every one), ITERATION
  ([k, mean, rms, max (mm), mean %, samples] after each trial) and
  EXPERIMENT_STATE (latched String: "idle", "returning k", "running k",
  "paused k", "done k", "stopped k");
* subscribes DRIVER_STATE (latched String, the driver's or the sim's): when it leaves
  "enabled" (fault, e-stop, disabled, disconnected) the lower level holds the pretension, so
  a trial in progress is paused, not learned from, and the reason logged; ``start`` and
  ``resume`` are refused and ``autostart`` waits until it is "enabled" again
  (:meth:`ControllerCore.hardware_state`);
* experiment control: EXPERIMENT_COMMAND (String: ``start``, ``pause``,
  ``resume``, ``stop``, ``reset``, ``controller <name>``, ``iterations <n>``)
  and the std_srvs/Trigger services ``topics.SRV_EXPERIMENT_*``.

One measurement per control period: MEASUREMENT, or with ``state_input = topics`` the
three messages carrying the same stamp (the sim stamps them with its sim time, the driver
with one clock reading per feedback packet), assembled by :class:`MeasurementAssembler`.

Lost messages and stale commands (states are best effort):

* a command is computed only from a measurement whose newest part is fresh;
  a stamp is answered at most once and never after a newer one, so no old
  command is ever re-sent;
* in realtime (driver, realtime sim) a measurement superseded by a newer one
  is dropped unanswered; no command goes out, and the sim's or the hub's
  command watchdog falls back to the pretension if the gap lasts;
* in lock-step the sim waits for a command before it sends the next state,
  so a lost message stalls the loop. A lost MEASUREMENT is a whole measurement: the loop
  goes on when the sim re-sends it (its ``stall_republish``, 0.5 s), nothing answered from
  stale values. With ``state_input = topics``, after ``measurement_timeout`` s (wall
  time) a partial measurement is completed with the last received value of
  each missing part (counted in ``filled``), a fresh command computed from
  it. Nothing is sent when no part of a new measurement arrived at all.

Parameters: CONTROL_PARAMS (experiment.*, trajectory.*, every controller's
gains) and :data:`NODE_PARAMS` (recording, autostart, ee_source, ...). Bad
values are rejected with the reason. While a trial runs or the arm returns
to the start, only ``experiment.iterations`` may change; other changes are
rejected (pause or stop first). Between trials: a new controller
(``experiment.controller``) or new gains take effect at the next trial (a
learning controller keeps its learned state across a gain change: DDILC its u_f and k, while
its Phi and Xi, which the gains seed, restart from the new gains); a new
trajectory starts the learning over (the learned signals are per sample).

Recording (``record.enabled``) uses the same :class:`~ltdm_control.recording.Recorder`
as ``ltdm run``: one MCAP file per experiment (from start to done or stop),
so ``ltdm analyze`` reads both. A trial cut short is recorded with why ("driver state
'fault'", "operator command 'pause'", "operator command 'stop'", "shutdown", "measurements
restarted", the refused measurement's or step's reason, the session's own "no measurement
for N samples ...", and ``stall_pause``'s "no measurement for N s"); the log also holds the
DRIVER_STATE texts (the state when it opens, then each change) on that topic, stamped with
the latest measurement's stamp (see :meth:`ControllerCore.hardware_state`). The learned
state is saved after every iteration to ``experiment.state_file`` and loaded when the node starts;
``reset`` deletes that file (the learned state is forgotten there too).

Time: stamps of the published messages are the measurement's stamp (the sim time from
/clock in lock-step with ``use_sim_time``; from the driver, the sample's time: the hub's
clock mapped onto the host's wall clock); the lost-message timer runs on the steady (wall)
clock because sim time stops when the loop stalls.

:class:`ControllerCore` and :class:`MeasurementAssembler` hold no rclpy, so
they import and test without ROS.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from ltdm_msgs_py.errors import LtdmError, ParameterError
from ltdm_msgs_py.params import Param, ParamSet

from ltdm_msgs_py import arm, command, topics

from . import ControlError
from .build import CONTROL_PARAMS, build_controller, build_session, build_trajectory, control_model
from .recording import SUMMARY_FIELDS  # here, not in the first trial's end: an import costs ~25 ms
from .session import CONTROLLERS

#: Node-level parameters of the controller node (besides CONTROL_PARAMS).
NODE_PARAMS = ParamSet(
    (
        Param("record.enabled", "bool", False, "record every trial to an MCAP log", read_only=True),
        Param(
            "record.dir",
            "string",
            "ltdm_logs",
            "folder of the MCAP logs (created if missing)",
            read_only=True,
        ),
        Param(
            "record.name",
            "string",
            "",
            "file name of the first log ('' = <controller>-<date>-<time>.mcap; later ones get a suffix)",
            read_only=True,
        ),
        Param("record.overwrite", "bool", False, "replace an existing log of the same name", read_only=True),
        Param(
            "record.payload",
            "double",
            0.0,
            "mass at the hand (kg), written to the log metadata only (the controller does not know it)",
            0.0,
            10.0,
        ),
        Param(
            "control_period",
            "double",
            arm.CONTROL_PERIOD,
            "the measurements' period (s): the sim's period, the driver's publish_every / rate_hz "
            "(1 / rate_hz in its cycle); the trajectory, the muscles and the learning run at it "
            "(ltdm up and the launch files set it from the sim or the driver)",
            1e-4,
            0.1,
            read_only=True,
        ),
        Param("autostart", "bool", False, "start the experiment at the first measurement", read_only=True),
        Param(
            "state_input",
            "string",
            "measurement",
            "where the states come from: 'measurement' (MEASUREMENT, one message a period with "
            "every part, as the driver and the sim publish it) or 'topics' (JOINT_STATES, "
            "MUSCLE_STATES and, with ee_source 'topic', EE_MEASURED, matched by their stamps: for "
            "a source that publishes only those)",
            choices=("measurement", "topics"),
            read_only=True,
        ),
        Param(
            "ee_source",
            "string",
            "topic",
            "hand position: 'topic' (the states' own: MEASUREMENT's hand entries, or with "
            "state_input 'topics' EE_MEASURED stamped like the joint states, as the sim does), "
            "'sensor' (EE_MEASURED from a separate sensor: the latest one, if received within "
            "measurement_timeout s) or 'model' (forward kinematics of the measured joints)",
            choices=("topic", "sensor", "model"),
            read_only=True,
        ),
        Param(
            "monitor_every",
            "int",
            1,
            "publish ACTIVATION and EE_DESIRED at every n-th command only (1: every command; the "
            "command itself always goes out, and the MCAP log records every step); a cheaper loop",
            min=1,
            max=1000,
            read_only=True,
        ),
        Param(
            "direct_driver",
            "bool",
            False,
            "take the arm's state from a driver node in this process (ltdm up arm) at every "
            "cycle of the driver and give the command back in the same cycle: no DDS inside the "
            "control loop (TENSION_COMMAND is then not published); false: the state topics",
            read_only=True,
        ),
        Param(
            "command_stiffness",
            "bool",
            True,
            "send the Hill model's tendon stiffness and the lengths each command was computed at "
            "with it, so that the driver (or sim) corrects the tensions for the lengths it measures "
            "until the next command comes (ltdm_msgs_py.command); false: bare tensions",
            read_only=True,
        ),
        Param(
            "measurement_timeout",
            "double",
            0.2,
            "wall time (s) after which a partial measurement is completed with the last values of "
            "its missing parts (state_input 'topics': a lost message in lock-step), and after which "
            "an answered stamp that comes again is answered again (the lock-step sim's re-send)",
            1e-3,
            10.0,
        ),
        Param(
            "stall_pause",
            "double",
            5.0,
            "pause a trial (or the return to its start) after this long (s, wall, while the node "
            "spins) without a measurement: the sim or the driver stopped, or its messages are lost "
            "(the lock-step sim re-sends a lost state after its stall_republish, 0.5 s); 0: never",
            0.0,
            600.0,
        ),
    )
)

#: ``stall_pause``: the most one interval between two polls counts towards it (s): a node whose
#: executor did not spin for longer (a test between its spins, a debugger) saw no stall.
_STALL_POLL_GAP = 0.25

#: Everything the node declares.
ALL_NODE_PARAMS = CONTROL_PARAMS.merged(NODE_PARAMS)

_PARTS_TOPIC = ("joints", "muscles", "ee")
#: ``state_input = measurement``: one part, the whole state
_PARTS_MEASUREMENT = ("state",)
#: the topic of each part, for the messages
_PART_TOPICS = {
    "state": topics.MEASUREMENT.name,
    "joints": topics.JOINT_STATES.name,
    "muscles": topics.MUSCLE_STATES.name,
    "ee": topics.EE_MEASURED.name,
}
#: measurements dropped before a part never received is said (a lock-step start may lose a few)
_MISSING_AFTER = 50
_PARTS_MODEL = ("joints", "muscles")
#: whole measurements held in a row before it is said (a lock-step restart holds one)
_HELD_SAID = 50
#: Answered steps in a row off ``control_period`` before the mismatch is said.
_PERIOD_SAID_AFTER = 10
_NO_HAND = (
    f"it has no hand entries ({', '.join(arm.HAND_NAMES)}; the driver has no hand sensor), "
    "and ee_source 'topic' takes the hand from it: set ee_source to 'model' or 'sensor'"
)


@dataclass(frozen=True)
class Measurement:
    """One control period's measurement (what the session's ``on_measurement`` takes).

    Attributes:
        t: stamp (s); q, qd: (7,) rad, rad/s; muscle_length (15,) m;
        muscle_velocity (15,) m/s; tension (15,) N; ee_pos (3,) m.
        stamp_ns: the stamp in ns (the key the parts were matched on).
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    muscle_length: np.ndarray
    muscle_velocity: np.ndarray
    tension: np.ndarray
    ee_pos: np.ndarray
    stamp_ns: int


class MeasurementAssembler:
    """Matches the parts of one measurement by stamp (no rclpy).

    Parts: ``"joints"`` -> (q, qd), ``"muscles"`` -> (length, velocity,
    tension), ``"ee"`` -> (3,) position, each with a stamp in ns; or ``"state"`` alone ->
    (q, qd, length, velocity, tension, hand (3,) or None), a whole measurement in one message
    (MEASUREMENT). A whole message has no other parts to show that it belongs to its series,
    so it is answered only if it continues the series: stamped after the last answer by at
    most two of the series' steps (the lock-step sim's is one period), or after a message held
    as off the series by at most that (lost messages; the source's clock stepped ahead). Any
    other is held (``late``, :attr:`held_in_row`): a stray (``ros2 topic pub`` with a stamp of
    0, another clock's, one a little ahead) is never answered while the series goes on, unless
    a second follows it at once, one step on, within ``restart_after_ns`` ahead (which is what
    a clock stepping ahead looks like). A new series (a restart, its stamps back:
    :attr:`restarts`; or a gap in the stamps, a hub silent a while) is taken once the one
    answered last has been quiet for ``repeat_after`` s of wall time and its next message
    continues it (the restarted lock-step sim re-sends its first state until answered). A
    series whose step exceeds ``restart_after_ns`` is never answered (the driver's
    ``publish_every`` above 50). Repeats are as with parts; nothing is ever pending, so
    :meth:`poll` completes nothing (a lost message in lock-step waits for the sim's re-send).

    Args:
        parts: the parts a measurement needs.
        ee_of: ``ee_of(q) -> (3,)`` for the hand position when "ee" is not a part (forward
            kinematics, a sensor's latest); with "state", if given, instead of the message's
            hand, and if not, the message must have one.
        max_pending: stamps kept waiting for their other parts (reordering).
        repeat_after: a stamp already answered that comes again this long (s, wall) after the
            answer is answered once more: a lock-step sim re-sends its state while it waits
            for a command (it got none: the answer went out before the sim's subscription
            matched). Sooner repeats are duplicates and are ignored.
        restart_after_ns: a complete measurement stamped this much (ns) or more before the
            last one answered is a restart of the sim or driver (or its clock stepped back):
            the assembler starts afresh with it and counts it in :attr:`restarts`. Single late
            parts that old are still dropped (a delayed message is one part, a restarted
            source sends them all).
    """

    def __init__(
        self,
        parts=_PARTS_TOPIC,
        ee_of: Callable[[np.ndarray], np.ndarray] | None = None,
        *,
        max_pending: int = 8,
        repeat_after: float = 0.2,
        restart_after_ns: int = 50_000_000,
    ) -> None:
        if "ee" not in parts and "state" not in parts and ee_of is None:
            raise ControlError("MeasurementAssembler: without an 'ee' part, give ee_of(q)")
        if "state" in parts and len(parts) != 1:
            raise ControlError("MeasurementAssembler: a 'state' is the whole measurement, alone")
        self.parts = tuple(parts)
        self.ee_of = ee_of
        self.max_pending = int(max_pending)
        self.repeat_after = float(repeat_after)
        self.restart_after_ns = int(restart_after_ns)
        self.restarts = 0
        #: Whole measurements held off their series since the last one answered.
        self.held_in_row = 0
        self._prev_ns: int | None = None  # the stamp of the previous whole measurement received
        self._step_ns: int | None = None  # the series' last step between answers (ns)
        self._old: dict[int, dict[str, Any]] = {}  # parts stamped far before done_ns (a restart?)
        self._done_at = -float("inf")
        self.repeats = 0
        self._pending: dict[int, dict[str, Any]] = {}
        self._first_seen: dict[int, float] = {}
        self._last: dict[str, Any] = {}
        self._last_ns: dict[str, int] = {}  # the stamp of each part's latest value
        self.done_ns = -1
        self.assembled = 0
        self.filled = 0
        self.dropped = 0
        self.late = 0

    def add(self, part: str, stamp_ns: int, data: Any, now: float) -> Measurement | None:
        """Add one part at wall time ``now`` (s); the measurement if it is now complete."""
        if part not in self.parts:
            raise ControlError(f"unknown measurement part {part!r}")
        if part == "state":
            if data[5] is None and self.ee_of is None:
                raise ControlError(_NO_HAND)
            return self._add_whole(stamp_ns, data, now)
        if stamp_ns <= self.done_ns - self.restart_after_ns:
            return self._old_part(part, stamp_ns, data, now)
        if stamp_ns < self.done_ns or (stamp_ns == self.done_ns and now - self._done_at < self.repeat_after):
            self.late += 1  # answered (or superseded) already: never answer twice or backwards
            return None
        if stamp_ns == self.done_ns and stamp_ns not in self._pending:
            self.repeats += 1  # the lock-step sim still waits: our answer was lost (not yet matched)
        if self.done_ns < 0 or stamp_ns - self.done_ns <= self.restart_after_ns:
            # what a lost message is completed from: never a stray's (far ahead of the answers)
            self._last[part] = data
            self._last_ns[part] = stamp_ns
        got = self._pending.setdefault(stamp_ns, {})
        self._first_seen.setdefault(stamp_ns, now)
        got[part] = data
        while len(self._pending) > self.max_pending:
            # the stamp farthest from this part's: the oldest when stamps reorder a little, a
            # stray of another clock (far ahead) before any real one
            far = max(self._pending, key=lambda s: abs(s - stamp_ns))
            self._forget(far)
            self.dropped += 1
        if len(got) == len(self.parts):
            return self._emit(stamp_ns, got, now)
        return None

    def _add_whole(self, stamp_ns: int, data: Any, now: float) -> Measurement | None:
        """A whole measurement ("state"): see the class docs."""
        prev, self._prev_ns = self._prev_ns, stamp_ns
        self._last["state"], self._last_ns["state"] = data, stamp_ns
        done, window = self.done_ns, self.restart_after_ns
        got = {"state": data}
        # how far ahead the series' next stamp may be: two of its steps (a lost message)
        ahead = window if self._step_ns is None else min(window, 2 * self._step_ns)
        if done < 0:  # the first
            return self._answer_whole(stamp_ns, got, now)
        if stamp_ns == done:
            if now - self._done_at < self.repeat_after:
                self.late += 1  # a duplicate of the answered one
                return None
            self.repeats += 1  # the lock-step sim still waits: our answer was lost
            return self._answer_whole(stamp_ns, got, now)
        if done < stamp_ns <= done + ahead:  # the series going on
            return self._answer_whole(stamp_ns, got, now)
        follows = prev is not None and 0 <= stamp_ns - prev <= ahead
        if follows and done < prev <= done + window and prev < stamp_ns:
            # the series went on past a message held as off it (lost messages, its clock
            # stepped ahead): the step from the held one is the series' own
            return self._answer_whole(stamp_ns, got, now)
        quiet = now - self._done_at >= self.repeat_after
        if quiet and prev is not None and 0 <= stamp_ns - prev <= window:
            # the series answered last has gone quiet and a new one continues itself: a
            # restart (stamps back), or a gap in the stamps (a hub silent a while)
            if stamp_ns < done:
                self.restarts += 1
            self._step_ns = None
            return self._answer_whole(stamp_ns, got, now)
        self.late += 1  # off the series: held (a stray, or the first of a new series)
        self.held_in_row += 1
        return None

    def _answer_whole(self, stamp_ns: int, got: dict[str, Any], now: float) -> Measurement:
        done = self.done_ns
        if 0 <= done < stamp_ns:
            self._step_ns = stamp_ns - done
        self.held_in_row = 0
        return self._emit(stamp_ns, got, now)

    def _old_part(self, part: str, stamp_ns: int, data: Any, now: float) -> Measurement | None:
        """A part stamped long before the last answer: late, unless its measurement completes."""
        got = self._old.setdefault(stamp_ns, {})
        got[part] = data
        while len(self._old) > self.max_pending:
            self._old.pop(min(self._old))
        if len(got) < len(self.parts):
            self.late += 1
            return None
        self.restarts += 1  # a whole measurement from the past: the source restarted
        self._old.clear()
        self._pending.clear()
        self._first_seen.clear()
        self.done_ns = -1
        self._last = dict(got)
        self._last_ns = dict.fromkeys(got, stamp_ns)
        return self._emit(stamp_ns, got, now)

    def poll(self, now: float, timeout: float) -> Measurement | None:
        """The newest pending measurement that waited > ``timeout`` s, completed from the last
        values of its missing parts (a lost message), if it is no stray.

        A stray is a part stamped apart from its own series (another clock's stamp, a
        wall-clock stamp among sim-time ones): the part's later messages came with older
        stamps. It is forgotten, never answered: answered, it made every real measurement
        after it late or a restart. A missing part is completed only from a value stamped
        within ``restart_after_ns`` of the stamp, either side (never from a stray's value).
        """
        if not self._pending or now - min(self._first_seen.values()) < timeout:
            return None
        for stamp in sorted(self._pending, reverse=True):
            got = self._pending[stamp]
            if any(self._last_ns.get(part, stamp) < stamp for part in got):
                self._forget(stamp)  # its parts' own series went back below it: a stray
                self.dropped += 1
                continue
            full = dict(got)
            for part in self.parts:
                if part not in full:
                    if part not in self._last:
                        return None  # never seen this part: nothing to complete it with
                    if abs(stamp - self._last_ns[part]) > self.restart_after_ns:
                        break  # not a lost message of this period
                    full[part] = self._last[part]
            else:  # the newest that old parts can complete: once it has waited long enough
                if now - self._first_seen[stamp] < timeout:
                    return None
                self.filled += 1
                return self._emit(stamp, full, now)
        return None

    def latest_stamps(self) -> dict[str, int]:
        """The stamp (ns) of each part's latest value, by part (what a mismatch shows)."""
        return dict(self._last_ns)

    def never_seen(self) -> tuple[str, ...]:
        """The parts not received even once (each measurement waits for them in vain)."""
        return tuple(p for p in self.parts if p not in self._last)

    def answered(self, now: float) -> None:
        """The answer to the measurement emitted last went out at ``now`` (s, wall): a repeat of
        its stamp is a lost answer only ``repeat_after`` after this (default: after the emit)."""
        self._done_at = now

    def _forget(self, stamp_ns: int) -> None:
        self._pending.pop(stamp_ns, None)
        self._first_seen.pop(stamp_ns, None)

    def _emit(self, stamp_ns: int, got: dict[str, Any], now: float) -> Measurement:
        for s in [s for s in self._pending if s <= stamp_ns]:
            if s < stamp_ns:
                self.dropped += 1
            self._forget(s)
        self.done_ns = stamp_ns
        self._done_at = now
        self.assembled += 1
        if "state" in got:
            q, qd, length, velocity, tension, ee = got["state"]
            if self.ee_of is not None:
                ee = None  # the hand from ee_of (the model, a sensor), not the message's
        else:
            q, qd = got["joints"]
            length, velocity, tension = got["muscles"]
            ee = got.get("ee")
        if ee is None:
            try:
                ee = np.asarray(self.ee_of(q), dtype=float)
            except LtdmError:  # joint angles it cannot place (NaN): no hand; the step refuses them
                ee = np.full(3, np.nan)
        return Measurement(stamp_ns * 1e-9, q, qd, length, velocity, tension, ee, stamp_ns)


_CABLE_LIMITS = (np.array(arm.MIN_TENSION, dtype=float), np.array(arm.MAX_TENSION, dtype=float))


class _ExcitationTap:
    """Wraps the session's muscle model and remembers the excitation and the lengths (m) of the
    last ``step(u, l_mt, v_mt, ...)``."""

    def __init__(self, muscles: Any) -> None:
        self.inner = muscles
        self.last_u = np.zeros(arm.N_MUSCLES)
        self.last_l_mt: np.ndarray | None = None

    def reset(self, *args, **kwargs):
        return self.inner.reset(*args, **kwargs)

    def step(self, u, l_mt, *args, **kwargs):
        self.last_u = np.array(u, dtype=float)
        self.last_l_mt = l_mt
        return self.inner.step(u, l_mt, *args, **kwargs)

    def stiffness_for(self, f: np.ndarray) -> np.ndarray:
        """The local term's stiffness (15,) N/m for the command ``f`` (15,) N just computed: the
        tendons' at the last step, 0 where ``f`` sits on a cable limit (it cannot follow there)."""
        k = self.inner.stiffness(self.last_l_mt, f, _CABLE_LIMITS)
        return np.minimum(k, command.MAX_STIFFNESS, out=k)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


@dataclass(frozen=True)
class Output:
    """What the node publishes for one measurement.

    Attributes:
        command: tension command (15,) N.
        activation: the excitations (15,) in [0, 1] behind it.
        ee_desired: desired hand position (3,) m during a trial, else None.
        local: the command's local term (``ltdm_msgs_py.command.LocalTerm``: the tendons'
            stiffness, the measured lengths it was computed at, the sustained tension), or
            None for a bare tension command.
    """

    command: np.ndarray
    activation: np.ndarray
    ee_desired: np.ndarray | None
    local: command.LocalTerm | None = None


_FREE_WHILE_MOVING = ("experiment.iterations",)


class ControllerCore:
    """The node's logic without rclpy: session, recording, commands and parameter changes.

    Args:
        values: values of :data:`ALL_NODE_PARAMS` (validated here).
        model: the controller's arm model (default ``control_model()``).
        trajectory: a prebuilt trajectory (default: from the ``trajectory.*`` values).
        on_state: ``on_state(text)`` for EXPERIMENT_STATE.
        on_iteration: ``on_iteration(values (6,))`` for ITERATION.
        log: ``log(text)`` for information.
        log_error: ``log_error(text)`` for failures (a log that cannot be written); default ``log``.
        set_params: how the ``controller`` and ``iterations`` commands change their parameters
            (default :meth:`set_params`; the node passes its own ``set_parameters``, so that the
            ROS parameters say what runs).
    """

    def __init__(
        self,
        values: dict[str, Any],
        *,
        model: Any = None,
        trajectory: Any = None,
        on_state: Callable[[str], None] | None = None,
        on_iteration: Callable[[np.ndarray], None] | None = None,
        log: Callable[[str], None] | None = None,
        log_error: Callable[[str], None] | None = None,
        set_params: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        try:
            self.values = ALL_NODE_PARAMS.validate(values)
        except ParameterError as exc:
            raise ControlError(str(exc)) from exc
        _check_node_values(self.values)
        self._set_params = set_params or self.set_params
        self.refused = 0  # measurements not controlled (non-finite, or the step failed)
        self._refusal = ("", -float("inf"))  # the last reason logged, and when (s, monotonic)
        period = self.values["control_period"]
        self.model = model if model is not None else control_model(dt=period)
        model_dt = float(getattr(self.model, "dt", arm.CONTROL_PERIOD))
        if abs(model_dt - period) > 1e-12:
            raise ControlError(f"control_period={period:g} s, but the model given steps {model_dt:g} s")
        self._period_said = -float("inf")  # when a mismatch of the measurements' period was said
        self._period_last_ns: int | None = None  # the stamp answered last (ns)
        self._period_off = 0  # answered steps in a row not one control_period long
        self._fixed_trajectory = trajectory
        #: A second publisher where only one should be (:meth:`publishers_conflict`), "" if none.
        self.conflict = ""
        self.on_state = on_state or (lambda text: None)
        self.on_iteration = on_iteration or (lambda v: None)
        self.log = log or (lambda text: None)
        self.log_error = log_error or self.log
        self.recorder = None
        self.logs: list[Path] = []
        source = self.values["ee_source"]
        if self.values["direct_driver"] and source == "topic":
            raise ControlError(
                "direct_driver: the driver has no hand position; set ee_source to 'model' or 'sensor'"
            )
        #: Measurements answered (by :meth:`step`, from the topics or ``direct``).
        self.steps = 0
        self._stall = (0, None, 0.0)  # stall_pause: (steps then, the last poll's time s, quiet s)
        self._direct_t: float | None = None  # hub time (s) of the last direct state
        self._direct_offset = 0.0
        self._direct_restarted = False
        if self.values["state_input"] == "measurement":
            parts = _PARTS_MEASUREMENT
        else:
            parts = _PARTS_TOPIC if source == "topic" else _PARTS_MODEL
        # the hand: the states' own ('topic'), else from a sensor or the model
        ee_of = {"sensor": self._latest_sensor_ee, "model": self.model.ee_pos_at}.get(source)
        dt = float(getattr(self.model, "dt", arm.CONTROL_PERIOD))
        self._sensor_ee = (np.full(3, np.nan), -float("inf"))  # latest sensor position, wall time
        self._missing_said = -float("inf")  # when a part never received was last said (s, monotonic)
        self._held_said = -float("inf")  # when measurements held off the series were last said
        self.assembler = MeasurementAssembler(
            parts,
            ee_of=ee_of,
            repeat_after=self.values["measurement_timeout"],
            restart_after_ns=int(round(50 * dt * 1e9)),
        )
        self._started_once = False
        #: Why the autostart was refused ("" unless it was): the arm is held until a start by
        #: command (``ltdm up --until-done`` ends on it: no experiment will come by itself).
        self.autostart_refused = ""
        #: The driver's (or sim's) latest DRIVER_STATE text; None until one arrives.
        self.hardware: str | None = None
        #: Whether a DRIVER_STATE is to come (the node: it always runs against a driver or a
        #: sim, both latch theirs): then no trial starts before it says "enabled".
        self.hardware_expected = False
        #: The latest measurement :meth:`step` took (its stamp is the log's "now"), or None.
        self._last_m: Measurement | None = None
        #: The open log still lacks the driver's state (it opened before any measurement).
        self._hardware_unlogged = False
        if self.values["record.enabled"]:
            # The log's message definitions need rosbags' type store: imported now (~0.2 s),
            # not in the callback of the start command, where the import held the interpreter
            # long enough for a driver in this process to miss its cycles (the hub faulted).
            from ltdm_msgs_py.msgtypes import plain_types

            from .recording import prepare

            plain_types()
            prepare()  # the same for the code version (a git subprocess) and the compressor
        self.session = self._build_session(controller=None)
        self.state_text = ""
        self._publish_state()

    # ----- building --------------------------------------------------------------------------------------
    def _control_values(self) -> dict[str, Any]:
        return {k: v for k, v in self.values.items() if k in CONTROL_PARAMS.by_name}

    def _build_session(self, controller: Any, trajectory: Any = None):
        traj = trajectory if trajectory is not None else self._fixed_trajectory
        s = build_session(
            self._control_values(),
            model=self.model,
            trajectory=traj,
            controller=controller,
            on_event=self._on_event,
            spread_learning=True,  # a real-time callback: no tens-of-ms update in one period
        )
        self._fixed_trajectory = s.traj
        s.muscles = _ExcitationTap(s.muscles)
        if s.compensator is not None:  # the receiver sustains each command without its lead
            s.compensator.sustains = bool(self.values["command_stiffness"])
        return s

    # ----- events ---------------------------------------------------------------------------------------
    def _publish_state(self) -> None:
        phase = self.session.phase
        text = phase if phase == "idle" else f"{phase} {self.session.k}"
        if text != self.state_text:
            self.state_text = text
            self.on_state(text)

    def _on_event(self, kind: str, payload: Any) -> None:
        if kind == "iteration":
            if self.recorder is not None:
                self._log_trials = getattr(self, "_log_trials", 0) + 1
            row = np.array([payload["k"]] + [payload[f] for f in SUMMARY_FIELDS[1:]], dtype=float)
            self.log(
                f"iteration {payload['k']}: mean {payload['mean_mm']:.2f} mm, "
                f"rms {payload['rms_mm']:.2f} mm, max {payload['max_mm']:.2f} mm"
            )
            self.on_iteration(row)
        elif kind == "error":
            self.log_error(payload)
            self.on_state(f"error: {payload}")
        elif kind == "warning":
            self.log_error(payload)
        if kind == "phase" and payload in ("done", "stopped"):
            self._close_recorder()

    # ----- the lower level's state ----------------------------------------------------------------------
    def hardware_state(self, text: str) -> None:
        """The driver's (or the sim's) DRIVER_STATE ``text`` (one of ``topics.DRIVER_STATES``).

        Outside ``topics.ACTUATED_STATE`` ("enabled") the lower level holds the pretension
        and the commands do not reach the arm: a trial measured then is no trial of the
        controller. So a trial in progress (or the return to its start) is paused, not
        learned from, and the reason logged; ``start`` and ``resume`` are refused until the
        arm is enabled again, and ``autostart`` waits for it. While no state has arrived
        (None) the same holds if one is expected (:attr:`hardware_expected`, the node's case:
        a measurement can come before the latched state, a driver in this process calls
        before DDS delivers it); otherwise nothing is held back.

        While a log is open each change is recorded on DRIVER_STATE
        (:meth:`~ltdm_control.recording.Recorder.write_driver_state`; a repeat of the same text
        is no change: the driver in this process reports its state every cycle), stamped with
        the stamp (ns) of the latest measurement taken, the log's time axis, on which the
        session stamps its steps and the end of the trial it cuts short; DDS delivers the state
        between measurements, and the driver's or the sim's clock, not this host's, is the
        log's. A trial paused here is recorded as cut short for "driver state '<text>'".
        """
        text = str(text)
        before, self.hardware = self.hardware, text
        if text == before:
            return
        self._log_hardware()
        if text == topics.ACTUATED_STATE:
            return
        if self.session.phase in ("running", "returning"):
            self._pause_trial(
                f"driver state {text!r}",
                f"the arm is no longer driven (driver state {text!r})",
                "clear the cause, enable the arm, then 'resume'",
            )

    def _pause_trial(self, reason: str, headline: str, fix: str) -> None:
        """Pause the trial in progress (or the return to its start) for ``reason`` (the log's
        cut-short reason); log ``headline`` with what became of it and ``fix``."""
        s = self.session
        k, phase = s.k, s.phase
        # (a learning update in progress, trial k complete, is finished first)
        s.pause(reason)
        if s.phase == "paused" and s.k != k:  # only a finished learning update moves k
            what = (
                f"iteration {k} was complete and is learned from; "
                f"the return to iteration {s.k} is paused: {fix}"
            )
        elif s.phase == "paused" and phase == "running":
            what = f"iteration {k} paused, not learned from: {fix} repeats it"
        elif s.phase == "paused":
            what = f"the return to iteration {k} is paused: {fix}"
        elif s.phase == "done":
            what = f"done: the last iteration, {k}, had ended and is learned from"
        else:
            what = f"{s.phase}" + (f": {s.error}" if s.error else "")
        self.log_error(f"{headline}: {what}")
        self._publish_state()

    def _watch_stall(self, now: float) -> None:
        """``stall_pause``: a trial (or its return) that has had no measurement for that long,
        counted over the polls (each interval at most :data:`_STALL_POLL_GAP`), is paused: the
        sim or the driver stopped (a driver process that died publishes no fault), and the trial
        stood 'running' for ever."""
        limit = self.values["stall_pause"]
        steps, last, quiet = self._stall
        if not limit or self.session.phase not in ("running", "returning") or self.steps != steps:
            self._stall = (self.steps, now, 0.0)
            return
        quiet += 0.0 if last is None else min(max(now - last, 0.0), _STALL_POLL_GAP)
        self._stall = (steps, now, quiet)
        if quiet >= limit:
            self._stall = (self.steps, now, 0.0)
            self._pause_trial(
                f"no measurement for {quiet:.1f} s",
                f"no measurement for {quiet:.1f} s (the sim or the driver stopped, or its messages are lost)",
                "when measurements come again, 'resume'",
            )

    def _log_hardware(self) -> None:
        """Write the driver's state to the open log at the latest measurement's stamp; before
        any measurement, at the next one's (:meth:`step`)."""
        rec, m = self.recorder, self._last_m
        self._hardware_unlogged = False
        if rec is None or self.hardware is None:
            return
        if m is None:
            self._hardware_unlogged = True
            return
        try:
            rec.write_driver_state(m.t, self.hardware, t_ns=m.stamp_ns)
        except LtdmError as exc:  # the log's own failure stops the session at its next step
            self.log_error(f"could not record the driver state in the log: {exc}")

    def publishers_conflict(self, reason: str, why: str = "") -> None:
        """Another node publishes on a topic that only this experiment's sim or driver, or this
        controller, should: ``reason`` says which (short: the log's cut-short reason, e.g. "2
        publishers on /ltdm/measurement"), ``why`` what it means; "" when that is over.

        A second experiment started in the same ROS domain feeds this controller its
        measurements and its sim this controller's commands: nothing fails, and the trial
        running then is spoiled yet scored and learned from. So a trial in progress (or the
        return to its start) is paused, not learned from, and the reason logged; ``start`` and
        ``resume`` are refused, and ``autostart`` waits, while it lasts (as for an arm that is
        not enabled, :meth:`hardware_state`).
        """
        before, self.conflict = self.conflict, str(reason)
        if not reason:
            if before:
                self.log(
                    f"one publisher again where there were more ({before}): 'resume' or 'start' can go on"
                )
            return
        if reason == before:
            return
        said = f"{reason}: {why}" if why else reason
        if self.session.phase in ("running", "returning"):
            self._pause_trial(reason, said, "when it is the only one again, 'resume'")
        else:
            self.log_error(f"{said}: no trial starts until it is the only one again")

    def _not_actuated(self) -> str:
        """Why the arm cannot run a trial now ('' if it can, or its state is unknown)."""
        if self.conflict:
            return f"{self.conflict} (another experiment in this ROS domain?): stop it first"
        hw = self.hardware
        if hw == topics.ACTUATED_STATE or (hw is None and not self.hardware_expected):
            return ""
        if hw is None:
            return f"no driver state yet ({topics.DRIVER_STATE.name}): is the driver or the sim running?"
        return f"the arm is not enabled (driver state {hw!r}): enable it first"

    # ----- measurements ---------------------------------------------------------------------------------
    def add(self, part: str, stamp_ns: int, data: Any, now: float | None = None) -> Output | None:
        """One message's part (see :class:`MeasurementAssembler`); the output if a measurement completed."""
        asm = self.assembler
        restarts = asm.restarts
        m = asm.add(part, stamp_ns, data, time.monotonic() if now is None else now)
        if m is None:
            if asm.held_in_row >= _HELD_SAID and time.monotonic() - self._held_said > 10.0:
                self._held_said = time.monotonic()
                self.log_error(
                    f"{asm.held_in_row} measurements in a row not answered: stamped off the series "
                    f"of the last one answered (t = {asm.done_ns * 1e-9:.3f} s; the latest t = "
                    f"{stamp_ns * 1e-9:.3f} s). A second publisher on {topics.MEASUREMENT.name}, "
                    "or a source whose messages are more than 50 periods apart (the driver's "
                    "publish_every)?"
                )
            return None
        if asm.restarts != restarts:
            self._source_restarted(m)
        return self._step_emitted(m, timed=now is None)

    def _step_emitted(self, m: Measurement, timed: bool) -> Output:
        """:meth:`step` for the measurement the assembler emitted last (from :meth:`add` or
        :meth:`poll`), its period checked. ``timed`` (the callers' ``now`` not given): the
        answer's time is told to the assembler, so that a re-sent stamp counts as a lost answer
        only ``measurement_timeout`` after the answer went out, not after the measurement came
        (a slow step, a disk sync, must not answer twice)."""
        self._check_period(self.assembler.done_ns)
        out = self.step(m)
        if timed:
            self.assembler.answered(time.monotonic())
        return out

    def _check_period(self, stamp_ns: int) -> None:
        """Say (at most every 30 s) when the measurements come at another period than
        ``control_period``, one step after another (:data:`_PERIOD_SAID_AFTER` in a row; a lost
        message's double step alone is not that): the trajectory, the muscles and the learning
        would run at the wrong speed (each measurement a late period, or several a period)."""
        prev, self._period_last_ns = self._period_last_ns, stamp_ns
        if prev is None:
            return
        period = self.values["control_period"]
        if abs((stamp_ns - prev) * 1e-9 - period) <= 0.25 * period:
            self._period_off = 0
            return
        self._period_off += 1
        step_ns = stamp_ns - prev
        if self._period_off < _PERIOD_SAID_AFTER or time.monotonic() - self._period_said < 30.0:
            return
        self._period_said = time.monotonic()
        self.log_error(
            f"the measurements answered come every {step_ns * 1e-6:.3f} ms, but control_period is "
            f"{period * 1e3:.3f} ms: either the source's period is another (set control_period to "
            "the sim's period, or the driver's publish_every / rate_hz; ltdm up does), or this "
            "controller cannot keep up with its source (each answer is to the newest measurement)"
        )

    def _source_restarted(self, m: Measurement) -> None:
        """The measurements' clock went back: a restarted sim or driver. A trial cannot go on."""
        why = (
            f"the measurements restarted at t = {m.t:.3f} s "
            "(the sim or driver restarted, or its clock stepped back, or its stamps do not advance: "
            "each period needs a stamp of its own)"
        )
        s = self.session
        if s.phase in ("running", "returning"):
            s.stop("measurements restarted (the sim or driver restarted, or its clock stepped back)")
            why += f": experiment stopped at iteration {s.k}"
        self.log_error(why)
        self._publish_state()

    def sensor_ee(self, p: np.ndarray, now: float | None = None) -> None:
        """``ee_source = sensor``: the hand sensor's latest position (3,) m, received at ``now`` (s, wall)."""
        self._sensor_ee = (np.array(p, dtype=float), time.monotonic() if now is None else now)

    def _latest_sensor_ee(self, q: np.ndarray) -> np.ndarray:
        p, at = self._sensor_ee
        if time.monotonic() - at > self.values["measurement_timeout"]:
            return np.full(3, np.nan)  # the sensor has lost the hand (or is gone)
        return p.copy()

    def direct(self, state: Any) -> Output | None:
        """One control period on a driver's state in this process (``direct_driver``).

        ``state``: ``ltdm_driver.core.ArmState`` (hub time ``t`` s, ``wall`` s, ``q``, ``qd``
        (7,), ``muscle_length``, ``muscle_velocity``, ``tension`` (15,)). The measurement is
        stamped with the hub's clock shifted once onto the wall clock, at the first state of a
        hub session, by that state's ``wall`` (the stamp of the driver's state topics; without
        one, ``time.time()``): the trial's time base is the hub's own, as the arm moves by it,
        and the driver's topic stamps follow it with their slowly varying offset. A hub clock
        that goes back is a restarted hub.
        """
        t_hub = float(state.t)
        last = self._direct_t
        if last is None or t_hub <= last - 0.05:  # first state, or the hub restarted
            wall = float(getattr(state, "wall", math.nan))
            self._direct_offset = (wall if math.isfinite(wall) else time.time()) - t_hub
            if last is not None:
                self._direct_restarted = True
        elif t_hub <= last:
            return None  # the same state again (or a reordered one): answered already
        self._direct_t = t_hub
        t = t_hub + self._direct_offset
        q = state.q
        ee = self.assembler.ee_of(q)
        stamp_ns = int(round(t * 1e9))
        m = Measurement(
            t, q, state.qd, state.muscle_length, state.muscle_velocity, state.tension,
            np.asarray(ee, dtype=float), stamp_ns,
        )  # fmt: skip
        if self._direct_restarted:
            self._direct_restarted = False
            self._source_restarted(m)
        self.assembler.done_ns = stamp_ns
        return self.step(m)

    def poll(self, now: float | None = None) -> Output | None:
        """Complete a stalled partial measurement (see the module docs); the output if one was.
        Pause a trial without measurements for ``stall_pause`` s (:meth:`_watch_stall`)."""
        given = now
        now = time.monotonic() if now is None else now
        self._watch_stall(now)
        m = self.assembler.poll(now, self.values["measurement_timeout"])
        if m is None:
            self._say_missing(now)
            return None
        return self._step_emitted(m, timed=given is None)

    def _say_missing(self, now: float) -> None:
        """Say (at once, then every 10 s) that measurements keep coming without a part that never
        came: none is answered. The driver publishes no hand position, so 'topic' against it
        waits for ever (``direct_driver`` refuses it; over DDS nothing else would say so)."""
        a = self.assembler
        if a.dropped < _MISSING_AFTER or now - self._missing_said < 10.0:
            return
        missing = a.never_seen()
        if not missing:
            return
        self._missing_said = now
        never = ", ".join(_PART_TOPICS[p] for p in missing)
        text = f"{a.dropped} measurements dropped, none answered: no {never} received yet"
        if "ee" in missing:
            text += (
                " (ee_source 'topic' waits for the hand position stamped like the joint states; the driver "
                "publishes none: set ee_source to 'model', forward kinematics of the joints, or 'sensor')"
            )
        self.log_error(text)

    def step(self, m: Measurement) -> Output:
        """One control period: the session's command for ``m``.

        A measurement with a non-finite value, or a step that fails (a controller or muscle
        error, a non-finite command), is not controlled: the answer is the pretension (the
        driver's safe command), a trial in progress is stopped, and the reason is logged
        (at most once a second while it persists). Nothing non-finite reaches the controller.
        """
        self.steps += 1
        self._last_m = m
        if self._hardware_unlogged:
            self._log_hardware()
        bad = _non_finite(m)
        if bad:
            return self._refuse("measurement", f"measurement at t = {m.t:.3f} s: {bad} not finite")
        try:
            return self._step(m)
        except LtdmError as exc:
            return self._refuse("step", f"control step at t = {m.t:.3f} s failed: {exc}")

    def _refuse(self, kind: str, why: str) -> Output:
        """Answer with the pretension; log ``why`` unless the same ``kind`` was said < 1 s ago."""
        self.refused += 1
        s = self.session
        if s.phase in ("running", "returning"):
            s.stop(why)
            why += f": experiment stopped at iteration {s.k}"
            self._refusal = ("", -float("inf"))  # always said
        last, at = self._refusal
        now = time.monotonic()
        if kind != last or now - at >= 1.0:
            self._refusal = (kind, now)
            self.log_error(why + (f" ({self.refused} so far)" if self.refused > 1 else ""))
        self._publish_state()
        return Output(np.array(arm.MIN_TENSION), np.zeros(arm.N_MUSCLES), None)

    def _step(self, m: Measurement) -> Output:
        s = self.session
        if (
            self.values["autostart"]
            and not self._started_once
            and s.phase == "idle"
            and not self._not_actuated()
        ):
            self._started_once = True  # tried once: a refusal is said once, the arm stays held
            try:
                self.command("start")
            except ControlError as exc:
                self.autostart_refused = str(exc)
                self.log_error(f"autostart refused: {exc}; holding the posture (start by command)")
        running_before = s.phase == "running"
        f = np.asarray(s.on_measurement(m), dtype=float)
        if f.shape != (arm.N_MUSCLES,) or not (math.isfinite(f.dot(f)) or np.isfinite(f).all()):
            raise ControlError(f"the command is not {arm.N_MUSCLES} finite tensions: {f}")
        ee_d = None
        if (running_before or s.phase == "running") and s.sample >= 0:
            ee_d = np.asarray(s.traj.p[s.sample], dtype=float)
        self._publish_state()
        if not self.values["command_stiffness"]:
            return Output(f, s.muscles.last_u.copy(), ee_d)
        k = s.muscles.stiffness_for(f)
        local = command.LocalTerm(k, np.asarray(m.muscle_length, dtype=float), np.array(s.sustained))
        return Output(f, s.muscles.last_u.copy(), ee_d, local)

    # ----- experiment commands ------------------------------------------------------------------------
    def command(self, text: str) -> str:
        """Run an experiment command; the reply text. ControlError (with the reason) if refused."""
        if len(text) > MAX_COMMAND_LENGTH:  # no command is that long; its text is not echoed
            raise ControlError(
                f"experiment command of {len(text)} characters: at most {MAX_COMMAND_LENGTH} "
                f"({shorten(text)})"
            )
        words = text.strip().split()
        if not words:
            raise ControlError("empty experiment command")
        verb, args = words[0].lower(), words[1:]
        nargs = {"controller": 1, "iterations": 1}.get(verb, 0)
        if verb not in topics.EXPERIMENT_VERBS:  # before its arguments: 'bogus foo' is an unknown verb
            raise ControlError(
                f"unknown experiment command {shorten(verb)!r}: start, pause, resume, stop, reset, "
                "controller <name>, iterations <n>"
            )
        if len(args) != nargs:
            raise ControlError(f"{verb!r} takes {nargs} argument(s), got {len(args)}: {text!r}")
        s = self.session
        ends = verb == "resume" and s.phase == "paused" and s.k >= s.iterations  # only marks it done
        if verb in ("start", "resume") and not ends and self._not_actuated():
            raise ControlError(self._not_actuated())
        if verb == "start":
            if s.phase in ("running", "returning"):
                raise ControlError(f"already {s.phase} (iteration {s.k})")
            if s.phase == "paused":
                raise ControlError(f"paused at iteration {s.k}: resume, or stop first")
            if s.phase == "stopped":  # a fresh session on the stopped one's controller...
                fresh = self._build_session(controller=s.controller)
                fresh.start()  # ... that replaces it only once it starts: a refused start
                self.session = s = fresh  # leaves "stopped k" as it was, not "idle"
            else:
                s.start()
            self._open_recorder_or_stop()
            self._started_once = True
            reply = f"started: iteration {s.k} of {s.iterations}"
        elif verb == "pause":
            if s.phase not in ("running", "returning"):
                raise ControlError(f"nothing to pause (phase {s.phase})")
            s.pause("operator command 'pause'")
            if s.phase == "done":  # the last trial's learning update was still running: it ended
                reply = f"done: all {s.iterations} iterations (the last one ended before the pause)"
            else:
                reply = f"paused at iteration {s.k}"
        elif verb == "resume":
            if s.phase != "paused":
                raise ControlError(f"nothing to resume (phase {s.phase})")
            s.resume()
            if s.phase == "done":
                reply = f"done: all {s.iterations} iterations (lowered while paused)"
            else:
                self._open_recorder_or_stop()  # closed by a controller change while paused
                reply = f"resumed: iteration {s.k}"
        elif verb == "stop":
            if s.finished:
                raise ControlError(f"nothing to stop (phase {s.phase})")
            s.stop("operator command 'stop'")
            reply = f"stopped at iteration {s.k}" if s.phase == "stopped" else f"{s.phase}: iteration {s.k}"
        elif verb == "reset":
            s.reset_learning()
            self._close_recorder()  # one learning run per log: the next trial 0 starts a new one
            if s.phase in ("running", "returning"):  # ... which comes without a start: open it now
                self._open_recorder_or_stop()
            state_file = self.values["experiment.state_file"]
            if state_file and os.path.exists(state_file):
                os.remove(state_file)  # forgotten there too: a restart must not bring it back
            reply = "learning reset: the next trial is iteration 0"
        elif verb == "controller":
            self._set_params({"experiment.controller": args[0]})
            reply = f"controller {args[0]} from iteration {self.session.k}"
        elif verb == "iterations":
            try:
                n = int(args[0])
            except ValueError:
                raise ControlError(f"iterations: {args[0]!r} is not an integer") from None
            self._set_params({"experiment.iterations": n})
            reply = f"{n} iterations"
        self._publish_state()
        self.log(reply)
        return reply

    # ----- parameters ---------------------------------------------------------------------------------
    def set_params(self, changed: dict[str, Any]) -> None:
        """Apply validated parameter changes, or raise ControlError with the reason (nothing applied)."""
        try:
            new = ALL_NODE_PARAMS.validate({**self.values, **changed})
        except ParameterError as exc:
            raise ControlError(str(exc)) from exc
        diff = {k: v for k, v in new.items() if v != self.values[k]}
        if not diff:
            return
        fixed = sorted(k for k in diff if ALL_NODE_PARAMS.by_name[k].read_only)
        if fixed:  # (rclpy refuses these itself; the core's own users get the same answer)
            raise ControlError(f"{', '.join(fixed)}: read-only, set when the node starts")
        _check_node_values(new, state_file="experiment.state_file" in diff)
        s = self.session
        # the hold controller (hold.*) and the compensator live in the session: a new session
        rebuild = [k for k in diff if k.startswith(("compensation.", "hold."))]
        if rebuild and s.phase == "paused":
            raise ControlError(
                f"cannot change {', '.join(sorted(rebuild))} while paused (the arm is held with them): "
                "stop first, or change them before the experiment"
            )
        path_keys = sorted(k for k in diff if k.startswith("trajectory."))
        if path_keys and s.phase == "paused":
            raise ControlError(
                f"cannot change {', '.join(path_keys)} while paused at iteration {s.k} (the paused trial "
                "and its learning belong to the old path; a new one starts the learning over): stop "
                "first, then change it"
            )
        moving = s.phase in ("running", "returning")
        blocked = [k for k in diff if k not in _FREE_WHILE_MOVING and k in CONTROL_PARAMS.by_name]
        if moving and blocked:
            raise ControlError(
                f"cannot change {', '.join(sorted(blocked))} while the experiment is {s.phase} "
                f"(iteration {s.k}): pause or stop first"
            )
        name = new["experiment.controller"]
        traj_changed = bool(path_keys)
        ctrl_changed = "experiment.controller" in diff
        gains_changed = any(k.startswith(f"{name}.") for k in diff)
        state_file = new["experiment.state_file"]
        file_changed = "experiment.state_file" in diff
        if (ctrl_changed or file_changed) and state_file and os.path.exists(state_file):
            kind = _state_kind(state_file)
            if kind != name:
                raise ControlError(
                    f"experiment.state_file {state_file} holds the learned state of {kind!r}, not {name!r}: "
                    "set experiment.state_file for the new controller first"
                )
        # An existing state file named anew is loaded, in every phase alike (as a restart would),
        # never overwritten by the state in memory; a new name just says where to save from now.
        load_file = file_changed and bool(state_file) and os.path.exists(state_file)
        if load_file and s.phase == "paused":
            raise ControlError(
                f"cannot load experiment.state_file {state_file} while paused (the paused trial belongs "
                "to the learning in memory): stop first"
            )
        traj = None
        if traj_changed:
            try:
                traj = build_trajectory(
                    {k: v for k, v in new.items() if k in CONTROL_PARAMS.by_name}, self.model
                )
            except ImportError as exc:
                raise ControlError(f"cannot build the trajectory: {exc}") from exc
        old_values = self.values
        self.values = new
        try:
            if load_file and not traj_changed:
                ctrl = build_controller(name, self._control_values(), self.model, s.muscles.inner)
                self._close_recorder()  # another learning run: another log
                self.session = self._build_session(controller=ctrl)  # loads the file
            elif ctrl_changed or gains_changed or traj_changed:
                ctrl = build_controller(name, self._control_values(), self.model, s.muscles.inner)
                if ctrl_changed and not traj_changed and state_file and os.path.exists(state_file):
                    ctrl.load(state_file)
                elif not ctrl_changed and not traj_changed and getattr(s.controller, "iteration", 0) > 0:
                    ctrl.load_state_dict(s.controller.state_dict())  # new gains keep what was learned
                # (hold.* / compensation.* change only between experiments: refused above otherwise)
                if traj_changed or s.phase == "stopped" or rebuild:
                    self._close_recorder()
                    self.session = self._build_session(controller=ctrl, trajectory=traj)
                    # the learned signals belong to the old path; but an existing state file was
                    # loaded by the build, and checked against the new path: that learning stays
                    # (reset, the first trial would overwrite the file with a fresh start)
                    if traj_changed and not (state_file and os.path.exists(state_file)):
                        self.session.controller.reset_learning()
                        self.session.k = 0
                else:
                    if ctrl_changed:
                        self._close_recorder()  # one controller per log
                    s.set_controller(ctrl)
            elif rebuild:  # the same controller, learned state and all, in a session built anew
                self._close_recorder()
                self.session = self._build_session(controller=s.controller)
            if "experiment.iterations" in diff:
                self.session.set_iterations(new["experiment.iterations"])
            exp = {k: v for k, v in new.items() if k.startswith("experiment.")}
            self.session.p.update(exp)
            self.assembler.repeat_after = float(new["measurement_timeout"])
        except LtdmError as exc:
            self.values = old_values
            raise ControlError(str(exc)) from exc
        self._note_change_in_log(diff)
        self._publish_state()

    def _note_change_in_log(self, diff: dict[str, Any]) -> None:
        """A log that goes on across a parameter change (new gains between trials, iterations)
        records it: its ltdm_experiment metadata holds the values it started with."""
        changed = {k: v for k, v in diff.items() if k in CONTROL_PARAMS.by_name}
        if self.recorder is None or not changed:
            return
        import json

        try:
            self.recorder.write_metadata(
                "ltdm_parameters_changed",
                {
                    "before_iteration": str(self.session.k),
                    "changed": json.dumps(changed, sort_keys=True),
                    "control_params": json.dumps(self._control_values(), sort_keys=True),
                },
            )
        except LtdmError as exc:  # the log's own failure is said at its next step
            self.log_error(f"could not note the parameter change in the log: {exc}")

    # ----- recording ----------------------------------------------------------------------------------
    def _open_recorder(self) -> None:
        if not self.values["record.enabled"] or self.recorder is not None:
            return
        from .recording import Recorder

        folder = Path(os.path.expanduser(self.values["record.dir"]))
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # checked at start; gone or replaced since
            raise ControlError(f"cannot record to record.dir {self.values['record.dir']}: {exc}") from None
        ctrl = self.values["experiment.controller"]
        name = self.values["record.name"] if not self.logs else ""
        if name:
            path = folder / (name if name.endswith(".mcap") else name + ".mcap")
        else:
            stem = f"{ctrl}-{time.strftime('%Y%m%d-%H%M%S')}"  # as ltdm run names its logs
            path = folder / f"{stem}.mcap"
            n = 1
            while path.exists() or path in self.logs:
                path = folder / f"{stem}_{n}.mcap"
                n += 1
        meta = {
            "controller": ctrl,
            "source": "controller_node",
            "payload_kg": self.values["record.payload"],
            "ee_source": self.values["ee_source"],
            # under the key `ltdm run` writes them, so `ltdm replay` rebuilds the node's trajectory
            "control_params": self._control_values(),
            "control_period": self.values["control_period"],  # (s) the replay's sim.period
        }
        self.recorder = Recorder(path, meta, overwrite=self.values["record.overwrite"])
        self.session.recorder = self.recorder
        self._log_trials = 0  # complete trials in this log
        self.logs.append(path)
        self.log(f"recording to {path}")
        self._log_hardware()  # the state the log starts in

    def _open_recorder_or_stop(self) -> None:
        """:meth:`_open_recorder` as the experiment starts again: a log that cannot be opened
        stops it (no trial runs unrecorded) and the command is refused with the reason."""
        try:
            self._open_recorder()
        except ControlError as exc:
            if self.session.phase in ("running", "returning"):
                self.session.stop(f"no log: {exc}")
                self._publish_state()
            raise ControlError(f"{exc}: experiment stopped at iteration {self.session.k}") from None

    def _close_recorder(self) -> None:
        rec, self.recorder = self.recorder, None
        self.session.recorder = None
        if rec is not None:
            try:
                rec.close()
            except ControlError as exc:
                self.log_error(f"log incomplete: {exc}")
            else:
                n = getattr(self, "_log_trials", 0)
                self.log(f"log closed: {rec.path} ({n} complete trial{'' if n == 1 else 's'})")

    def close(self, reason: str = "shutdown") -> None:
        """Close the log (a trial in progress is ended as abandoned first, for ``reason``) and
        say the final state."""
        try:
            if self.session.phase in ("running", "returning"):
                self.session.stop(reason)
        finally:
            self._close_recorder()
            self._publish_state()


#: Longest experiment command taken (characters): the longest real one is a few dozen.
MAX_COMMAND_LENGTH = 1000


def poll_period(measurement_timeout: float) -> float:
    """The node's poll period (s) for a ``measurement_timeout`` (s): twice per time-out, at
    least every 50 ms (the stall watch, ``stall_pause``, counts on it too)."""
    return min(0.05, float(measurement_timeout) / 2)


def shorten(text: str, limit: int = 60) -> str:
    """``text`` for a message: at most ``limit`` characters, then how long it was."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _stamps_text(stamps: dict[str, int]) -> str:
    """``{"joints": ns, ...}`` as "joints 1.000020000 s, ..." (what a stamp mismatch shows)."""
    return ", ".join(f"{part} {ns * 1e-9:.9f} s" for part, ns in stamps.items()) or "none"


def _check_node_values(values: dict[str, Any], state_file: bool = True) -> None:
    """What the node cannot do, though the shared parameter spec allows it (ControlError);
    with ``state_file`` (at start, and when it is set anew: a folder gone later must not
    refuse every other change) a learned-state path it could not save to, before the first
    trial, not after it."""
    from .controller import check_state_target
    from .recording import check_log_folder

    if values["experiment.return_mode"] == "reset":
        raise ControlError(
            "experiment.return_mode=reset: the node cannot reset the sim or the arm (only `ltdm run`, "
            "which owns its plant, can); use 'move'"
        )
    if state_file and values["experiment.state_file"]:
        check_state_target(values["experiment.state_file"])
    if state_file and values["record.enabled"]:  # (read-only: checked with the state file, at start)
        check_log_folder(values["record.dir"])


#: What the controllers take; the hand position (ee_pos) is only recorded and scored, and a
#: sensor that lost the hand legitimately reports NaN.
_MEASURED = ("q", "qd", "muscle_length", "muscle_velocity", "tension")


def _non_finite(m: Measurement) -> str:
    """The control inputs of ``m`` with a non-finite value ('' if none).

    Per-period hot path: x.x is finite exactly when every x is (an overflow of huge finite
    values takes the exact test).
    """
    bad = ""
    for f in _MEASURED:
        x = np.asarray(getattr(m, f), dtype=float)
        if not math.isfinite(x.dot(x)) and not np.isfinite(x).all():
            bad = f if not bad else f"{bad}, {f}"
    return bad


def _state_kind(path: str) -> str:
    """The controller whose learned state ``path`` holds ('' if it says none); ControlError
    naming the file for one that cannot be read (empty, truncated, not an .npz archive)."""
    from .controller import read_state

    state = read_state(path, keys=("controller",))
    return str(state["controller"]) if "controller" in state else ""


def make_node(
    *,
    context=None,
    parameter_overrides=None,
    node_name: str = "ltdm_controller",
    model=None,
    trajectory=None,
    alone: bool = False,
):
    """Build the controller node (imports rclpy here).

    Args:
        context: rclpy context (default: the global one).
        parameter_overrides: list of ``rclpy.parameter.Parameter`` (launch/YAML values).
        model, trajectory: optional prebuilt controller model and trajectory (tests, tools);
            by default from ``control_model()`` and the ``trajectory.*`` parameters.
        alone: the node is its process's only one (``controller_node``'s :func:`main`): no
            driver can ever be attached, so ``direct_driver`` is refused.

    Raises:
        ParameterError: an invalid parameter value, with the reason; ``direct_driver`` with
            ``alone``.
    """
    from ltdm_msgs_py.msgtypes import ros_types
    from ltdm_msgs_py.ros import declare_params
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node

    from ltdm_msgs_py import convert, ros

    class ControllerNode(Node):
        def __init__(self) -> None:
            super().__init__(node_name, context=context, parameter_overrides=parameter_overrides or [])
            # One lock around the core: with a MultiThreadedExecutor (``ltdm up``) callbacks of
            # other nodes run in parallel, and destroy_node may close the log from another thread.
            self._lock = threading.RLock()
            self._closed = False
            #: ``fn(text)`` called after every EXPERIMENT_STATE published (``ltdm up`` wakes its spin loop).
            self.state_listeners: list[Callable[[str], None]] = []
            T = self._types = ros_types()
            values = declare_params(self, ALL_NODE_PARAMS, self._on_params)
            if alone and values["direct_driver"]:
                raise ParameterError(_DIRECT_ALONE)
            self._pub_state = ros.publisher(self, topics.EXPERIMENT_STATE, T)
            self._pub_iter = ros.publisher(self, topics.ITERATION, T)
            try:
                self.core = ControllerCore(
                    values,
                    model=model,
                    trajectory=trajectory,
                    on_state=self._publish_state,
                    on_iteration=self._publish_iteration,
                    log=self.get_logger().info,
                    log_error=self.get_logger().error,
                    set_params=self._set_via_ros,
                )
            except ControlError as exc:
                raise ParameterError(str(exc)) from exc
            self.core.hardware_expected = True  # the driver's or the sim's latched state comes
            self._pub_cmd = ros.publisher(self, topics.TENSION_COMMAND, T)
            self._pub_act = ros.publisher(self, topics.ACTIVATION, T)
            self._pub_eed = ros.publisher(self, topics.EE_DESIRED, T)
            # Hot path: measurements are taken and commands published as CDR bytes (no rclpy
            # message objects; the same messages on the topics), one preallocated buffer per topic.
            self._out_cmd = (
                convert.CdrWriter.impedance_command()
                if values["command_stiffness"]
                else convert.CdrWriter.tension_command()
            )
            self._out_plain = convert.CdrWriter.tension_command()
            self._out_act = convert.CdrWriter.tension_command()
            self._out_eed = convert.CdrWriter.point_stamped()
            self._in_state = convert.RawDecoder.measurement(T)
            self._in_joints = convert.RawDecoder.joints(T)
            self._in_muscles = convert.RawDecoder.muscles(T)
            self._in_ee = convert.RawDecoder.point_stamped(T, frame_id=topics.BASE_FRAME)
            self._monitor_every = int(values["monitor_every"])
            self._answers = 0
            self._direct = bool(values["direct_driver"])
            self._driver_core = None  # direct_driver: attach_driver's DriverCore
            self.direct_busy = 0  # driver cycles that found the core busy (direct_driver)
            if self._direct:
                subs = []
            elif values["state_input"] == "measurement":
                subs = [(topics.MEASUREMENT, self._on_measurement)]
            else:
                subs = [(topics.JOINT_STATES, self._on_joints), (topics.MUSCLE_STATES, self._on_muscles)]
                if values["ee_source"] == "topic":
                    subs.append((topics.EE_MEASURED, self._on_ee))
            if values["ee_source"] == "sensor":
                subs.append((topics.EE_MEASURED, self._on_sensor_ee))
            for topic, cb in subs:
                ros.subscription(self, topic, cb, T, raw=True)
            # one source per state topic: a second one (a hand sensor beside the sim's hand, on
            # another clock) overwrites the first's messages in the depth-1 queue, and its
            # periods then wait to be completed or re-sent
            self._sources = [
                ros.PublisherWatch(
                    self,
                    topic.name,
                    "states",
                    "only one node should publish them (ee_source: sensor for a hand sensor)",
                )
                for topic, _ in subs
            ]
            # the commands of this controller, which publishes on the topic itself (not in the
            # driver's cycle): another controller's interleave with them
            commanders = (
                []
                if self._direct
                else [ros.PublisherWatch(self, topics.TENSION_COMMAND.name, "tension commands")]
            )
            self._watches = self._sources + commanders
            ros.subscription(self, topics.EXPERIMENT_COMMAND, self._on_command, T)
            ros.subscription(self, topics.DRIVER_STATE, self._on_driver_state, T)
            from std_srvs.srv import Trigger

            for (name, _type), verb in (
                (topics.SRV_EXPERIMENT_START, "start"),
                (topics.SRV_EXPERIMENT_PAUSE, "pause"),
                (topics.SRV_EXPERIMENT_RESUME, "resume"),
                (topics.SRV_EXPERIMENT_STOP, "stop"),
                (topics.SRV_EXPERIMENT_RESET, "reset"),
            ):
                self.create_service(Trigger, name, lambda req, resp, verb=verb: self._srv(verb, resp))
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            self._poll_timer = self.create_timer(
                poll_period(values["measurement_timeout"]), self._on_poll, clock=steady
            )
            n = values["experiment.iterations"]
            start = (
                "starts at the first measurement (autostart)"
                if values["autostart"]
                else f"waiting for start ({topics.SRV_EXPERIMENT_START[0]}, or 'start' on "
                f"{topics.EXPERIMENT_COMMAND.name}; without the ros2 CLI: ltdm command start)"
            )
            self.get_logger().info(
                f"controller up: {values['experiment.controller']}, {n} iteration{'s' if n != 1 else ''}, "
                f"{self.core.session.n} samples per trial, ee from {values['ee_source']}; {start}"
            )

        # -- parameters and commands ----------------------------------------------------------------
        def _on_params(self, changed: dict[str, Any]) -> None:
            with self._lock:
                self.core.set_params(changed)  # ControlError rejects the change with its reason
            if "measurement_timeout" in changed:  # the poll that completes and pauses, re-timed
                self._poll_timer.timer_period_ns = int(poll_period(changed["measurement_timeout"]) * 1e9)

        def _set_via_ros(self, changed: dict[str, Any]) -> None:
            # A command's parameter change goes through rclpy: the same checks (_on_params), and
            # the ROS parameters (ros2 param get) say what runs.
            from rclpy.parameter import Parameter

            results = self.set_parameters([Parameter(k, value=v) for k, v in changed.items()])
            for r in results:
                if not r.successful:
                    raise ControlError(r.reason)

        def _on_command(self, msg) -> None:
            try:
                with self._lock:
                    self.core.command(msg.data)
            except LtdmError as exc:
                self.get_logger().warning(f"experiment command {shorten(msg.data)!r} refused: {exc}")

        def _on_driver_state(self, msg) -> None:
            if self._direct:  # the driver's own state is read (cycle, poll timer): the topic lags it
                return
            with self._lock:
                if not self._closed:
                    self.core.hardware_state(msg.data)

        def _srv(self, verb: str, response):
            try:
                with self._lock:
                    response.message = self.core.command(verb)
                response.success = True
            except LtdmError as exc:
                response.success, response.message = False, str(exc)
            return response

        # -- measurements ------------------------------------------------------------------------------
        def _listened(self) -> bool:
            # Answer only once a sim/driver listens: a command sent before its subscription
            # matched is lost, and the lock-step loop would wait for it. And only once its
            # latched DRIVER_STATE is in: what is answered before must not depend on which of
            # the two DDS delivers first (the lock-step sim repeats its first state until a
            # command comes, so the first answer is to it, as in the ROS-free run).
            if self._closed or self.core.hardware is None:
                return False
            try:
                return self._pub_cmd.get_subscription_count() > 0
            except Exception:  # noqa: BLE001 - the context is going down
                return False

        def _on_measurement(self, data: bytes) -> None:
            if not self._listened():
                return
            try:
                stamp_ns, *state = self._in_state.decode(data)
            except LtdmError as exc:
                self.get_logger().warning(f"measurement ignored: {exc}", throttle_duration_sec=1.0)
                return
            if state[5] is None and self.core.assembler.ee_of is None:
                self.get_logger().warning(f"measurement ignored: {_NO_HAND}", throttle_duration_sec=1.0)
                return
            with self._lock:
                self._answer(self.core.add("state", stamp_ns, state))

        def _on_joints(self, data: bytes) -> None:
            if not self._listened():
                return
            try:
                stamp_ns, q, qd, _ = self._in_joints.decode(data)
            except LtdmError as exc:
                self.get_logger().warning(f"joint state ignored: {exc}", throttle_duration_sec=1.0)
                return
            with self._lock:
                self._answer(self.core.add("joints", stamp_ns, (q, qd)))

        def _on_muscles(self, data: bytes) -> None:
            if not self._listened():
                return
            try:
                stamp_ns, length, velocity, tension = self._in_muscles.decode(data)
            except LtdmError as exc:
                self.get_logger().warning(f"muscle state ignored: {exc}", throttle_duration_sec=1.0)
                return
            part = (length, velocity, tension)
            with self._lock:
                self._answer(self.core.add("muscles", stamp_ns, part))

        def _on_ee(self, data: bytes) -> None:
            if not self._listened():
                return
            try:
                stamp_ns, p = self._in_ee.decode(data)
            except LtdmError as exc:  # bytes that are no PointStamped, or a point in another frame
                self.get_logger().warning(f"hand position ignored: {exc}", throttle_duration_sec=1.0)
                return
            with self._lock:
                self._answer(self.core.add("ee", stamp_ns, p))

        def _on_sensor_ee(self, data: bytes) -> None:
            try:
                _, p = self._in_ee.decode(data)
            except LtdmError as exc:
                self.get_logger().warning(f"hand position ignored: {exc}", throttle_duration_sec=1.0)
                return
            with self._lock:
                self.core.sensor_ee(p)

        def _on_poll(self) -> None:
            if self._closed:
                return
            crowded = [(w.topic, n) for w in self._watches if (n := w.check()) > 1]
            reason = "; ".join(f"{n} publishers on {topic}" for topic, n in crowded)
            if reason != self.core.conflict:  # (the graph is asked only when it changes)
                why = ""
                if crowded:
                    nodes = sorted(i.node_name for i in self.get_publishers_info_by_topic(crowded[0][0]))
                    why = (
                        f"publishing nodes {', '.join(nodes)}: another sim, driver or controller in this ROS "
                        "domain (ROS_DOMAIN_ID), whose messages interleave with this experiment's, or one "
                        "that restarted (a killed node stays in the DDS graph until its lease ends, ~20 s)"
                    )
                with self._lock:
                    self.core.publishers_conflict(reason, why)
            with self._lock:
                if self._driver_core is not None:
                    # The driver's cycle calls the controller only with a fresh feedback: a hub
                    # gone quiet (the driver's watchdog faults it) would never reach the
                    # controller there, and the trial would run on, unpaused and unlogged.
                    self.core.hardware_state(self._driver_core.state.value)
                out = self.core.poll()
                self._answer(out)
            if out is not None:
                self.get_logger().warning(
                    "measurement completed from old parts after a lost message "
                    f"({self.core.assembler.filled} so far; the parts' latest stamps: "
                    f"{_stamps_text(self.core.assembler.latest_stamps())}: the parts of one period "
                    "are matched by their exact header stamp)",
                    throttle_duration_sec=1.0,
                )

        def attach_driver(self, driver_core: Any) -> None:
            """``direct_driver``: command ``driver_core`` (``ltdm_driver.core.DriverCore``, this
            process) from its own cycle: its newest state in, this cycle's command out."""
            if not self._direct:
                raise ControlError("attach_driver: set direct_driver to true first")
            self._driver_core = driver_core  # before the cycle can call: it reads the state
            driver_core.controller = self._direct_cycle

        def _direct_cycle(self, state: Any):
            # In the driver's cycle thread, under the core's lock like every other callback, but
            # never waiting for it: a command or parameter change holding it must not stall the
            # driver's cycle (it keeps its last command; its watchdog counts the age).
            if not self._lock.acquire(blocking=False):
                self.direct_busy += 1
                return None
            try:
                if self._closed:
                    return None
                # The driver's own state, in its cycle, and not the topic's: that comes a DDS hop
                # later (an older 'connected' delivered after the cycle saw 'enabled' would
                # pause the trial just started), and keep-last 1 can merge a quick e-stop,
                # reset, enable into 'enabled' alone.
                self.core.hardware_state(self._driver_core.state.value)
                out = self.core.direct(state)
                if out is None:
                    return None
                self._monitor(out)
            finally:
                self._lock.release()
            return out.command, out.local

        def _answer(self, out: Output | None) -> None:
            if out is None:
                return
            if out.local is not None:
                self._pub_cmd.publish(self._out_cmd.fill(out.command, *out.local))
            else:  # a refused measurement: the bare pretension
                self._pub_cmd.publish(self._out_plain.fill(out.command))
            self._monitor(out)

        def _monitor(self, out: Output) -> None:
            self._answers += 1
            if self._answers >= self._monitor_every:  # the monitoring topics, decimated
                self._answers = 0
                self._pub_act.publish(self._out_act.fill(out.activation))
                if out.ee_desired is not None:
                    self._pub_eed.publish(self._out_eed.fill(self.core.assembler.done_ns, out.ee_desired))

        # -- outputs -------------------------------------------------------------------------------------
        def _publish_state(self, text: str) -> None:
            self._pub_state.publish(convert.string_msg(text, self._types))
            for listener in self.state_listeners:
                listener(text)

        def _publish_iteration(self, row: np.ndarray) -> None:
            self._pub_iter.publish(
                convert.float_array_msg(row, "iteration", len(row), finite=False, types=self._types)
            )

        def destroy_node(self) -> None:
            driver = getattr(self, "_driver_core", None)
            if driver is not None and driver.controller == self._direct_cycle:
                driver.controller = None  # its watchdog holds the pretension from here on
            core = getattr(self, "core", None)
            if core is not None:
                with self._lock:
                    self._closed = True
                    core.close()
            super().destroy_node()

    return ControllerNode()


#: Why ``controller_node`` on its own refuses ``direct_driver``.
_DIRECT_ALONE = (
    "direct_driver: true takes the arm's state from a driver node in the same process, and "
    "controller_node runs alone: it would wait for states that never come. Leave it false (the "
    "state topics, from a driver_node or sim_node of its own); ltdm up arm (arm.launch.py "
    "processes:=one) sets it itself, with the driver in its process"
)


def main(args=None) -> None:
    """Console script ``controller_node``: the node alone in its process (``direct_driver`` refused)."""
    from ltdm_msgs_py.ros import spin_node

    spin_node(lambda: make_node(alone=True), args)


if __name__ == "__main__":
    main()


__all__ = [
    "ALL_NODE_PARAMS",
    "CONTROLLERS",
    "ControllerCore",
    "MeasurementAssembler",
    "NODE_PARAMS",
    "Output",
    "make_node",
]
