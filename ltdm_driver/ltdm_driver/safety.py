"""Safety layer: explicit driver states, logged transitions, command validation, guards.

States (:class:`State`) and what the driver sends in each:

=============  =====================================================================
DISCONNECTED   no hub session yet: HELLO every ``hello_interval_s``, no commands
CONNECTED      hub session open, feedback fresh: pretension, FLAG_ENABLE clear
ENABLED        controller tensions (validated, slew-limited), FLAG_ENABLE; pretension
               if the controller's last command is older than ``command_timeout_s``
FAULT          a guard tripped (below): pretension, FLAG_ENABLE clear; latched
ESTOP          e-stop (topic, service, API or the hub's button): pretension with
               FLAG_ESTOP; latched until an explicit reset
=============  =====================================================================

Transitions (each logged with its time and reason, :attr:`Supervisor.log`):
DISCONNECTED -> CONNECTED on a valid HELLO_ACK; CONNECTED <-> ENABLED by
``enable(True/False)``; CONNECTED/ENABLED -> FAULT on a guard (and DISCONNECTED ->
FAULT on a HELLO_ACK with the wrong channel counts or rate); any -> ESTOP
on e-stop; FAULT -> CONNECTED / ESTOP -> CONNECTED only by ``reset()`` once
the cause is gone (never straight back to ENABLED); an e-stop only once the hub has
reported it latched (STATUS_ESTOP).

Guards (FAULT): no valid feedback for ``feedback_timeout_s``; a hub fault
status bit (EtherCAT, overtemp, power, channel) or a channel fault bit; a
joint outside its range widened by ``joint_margin``; ``max_consecutive_lost``
feedback packets lost in a row (libfranka stops after 20); more than
``late_limit`` late feedback packets within the last ``late_window`` (the
KUKA RSI idea); a hub restart (new session); optionally a command success
rate below ``min_success_rate``; a measured tension outside
[-``tension_margin``, MAX_TENSION + ``tension_margin``]; absurd encoder values (muscle
lengths outside (0, ``command.MAX_LENGTH``], muscle or joint speeds beyond
``max_muscle_velocity`` / ``max_joint_velocity``); a hub clock that stands still
(``max_consecutive_lost`` repeats in a row of one hub time: that many samples missing from
the hub's time); in CONNECTED, a hub that reports
itself enabled on a command sent without FLAG_ENABLE; while ENABLED, a hub that does not
apply the enabled commands (it reports a command time-out or a rejected command, or does
not report itself enabled, for a command sent since the enable; or confirms none within
``command_timeout_s + feedback_timeout_s``); ``max_send_errors`` command sends in a row
refused by the OS; an exception inside the driver's cycle.
"""

from __future__ import annotations

import enum
import math
import numbers
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from ltdm_msgs_py.command import MAX_LENGTH, tension_problem

from ltdm_msgs_py import arm

from . import DriverError


class CommandError(DriverError):
    """A tension command that is not 15 finite values within [MIN_TENSION, MAX_TENSION]."""


class SafetyConfigError(DriverError):
    """A safety parameter outside its valid range."""


class State(enum.Enum):
    DISCONNECTED = "disconnected"
    CONNECTED = "connected"
    ENABLED = "enabled"
    FAULT = "fault"
    ESTOP = "estop"


@dataclass(frozen=True)
class SafetyConfig:
    """Limits and time-outs of the safety layer (s, rad, N/s).

    Attributes:
        command_timeout_s: controller command older than this -> hold pretension.
        feedback_timeout_s: no valid feedback for this long -> FAULT.
        joint_margin: a joint this far outside its range (rad) -> FAULT.
        max_consecutive_lost: this many feedback packets lost in a row -> FAULT.
        late_limit: more late feedback packets than this within ``late_window`` -> FAULT
            (``late_limit >= late_window`` turns the guard off: it can never trip).
        late_window: number of recent feedback packets the late limit looks at.
        slew_limit: largest rate of change of the tensions sent to the hub (N/s); 0 disables
            the limiter. It ramps from what the hub was last told (the pretension at enable),
            never from the measured tension.
        min_success_rate: command success rate below this -> FAULT (0 disables).
        tension_margin: a measured tension below -tension_margin or above its channel's
            MAX_TENSION + tension_margin (N) -> FAULT (a sensor or drive fault).
        max_send_errors: this many command sends in a row refused by the OS -> FAULT.
        max_joint_velocity: a measured joint speed above this (rad/s) -> FAULT. The default is
            a sensor-sanity bound, not a motion limit: the emulator's light MuJoCo arm, shaken
            by an unstable loop, reached 155 rad/s; set it lower as a motion guard on hardware.
        max_muscle_velocity: a muscle speed from the motor encoders above this (m/s) -> FAULT
            (the emulator reached 4.2 m/s); muscle lengths from the motor encoders must be in
            (0, ``command.MAX_LENGTH``] m.
    """

    command_timeout_s: float = 0.05
    feedback_timeout_s: float = 0.1
    joint_margin: float = 0.1
    max_consecutive_lost: int = 20
    late_limit: int = 100
    late_window: int = 1000
    slew_limit: float = 0.0
    min_success_rate: float = 0.0
    tension_margin: float = 50.0
    max_send_errors: int = 20
    max_joint_velocity: float = 500.0
    max_muscle_velocity: float = 20.0

    def __post_init__(self) -> None:
        checks = (
            ("command_timeout_s", 1e-3, 10.0),
            ("feedback_timeout_s", 1e-3, 10.0),
            ("joint_margin", 0.0, 1.0),
            ("max_consecutive_lost", 1, 100_000),
            ("late_limit", 0, 1_000_000),
            ("late_window", 1, 1_000_000),
            ("slew_limit", 0.0, 1e6),
            ("min_success_rate", 0.0, 1.0),
            ("tension_margin", 0.0, 1e4),
            ("max_send_errors", 1, 100_000),
            ("max_joint_velocity", 0.1, 1e4),
            ("max_muscle_velocity", 0.01, 1e3),
        )
        for name, lo, hi in checks:
            v = getattr(self, name)
            if isinstance(lo, int):  # a count: an integer (numpy's too), never a bool or a fraction
                if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not lo <= v <= hi:
                    raise SafetyConfigError(f"{name}={v!r}: must be an integer within [{lo}, {hi}]")
                continue
            number = isinstance(v, numbers.Real) and not isinstance(v, bool)
            if not number or not math.isfinite(v) or not lo <= v <= hi:
                raise SafetyConfigError(f"{name}={v!r}: must be a number within [{lo}, {hi}]")


@dataclass(frozen=True)
class Transition:
    """One logged state change: time (monotonic s), from, to, reason."""

    t: float
    old: State
    new: State
    reason: str


def float_copy(x):
    """A float64 copy of ``x`` to check and then use; ``x`` itself if it is not numeric (the
    check then says so)."""
    try:
        return np.array(x, dtype=float)
    except (TypeError, ValueError):
        return x


def validate_tensions(tensions) -> np.ndarray:
    """Check a controller command: 15 finite tensions (N) within [MIN_TENSION, MAX_TENSION].

    Returns a read-only float64 copy, shape (15,); raises CommandError saying what is wrong
    (the lower level's one rule, ``ltdm_msgs_py.command.tension_problem``, which the sim
    applies too).
    """
    # Copied first, then checked: the caller (a controller in another thread, reusing its
    # output buffer) cannot change what was checked before it is used.
    t = float_copy(tensions)
    why = tension_problem(t)
    if why:
        raise CommandError(why)
    t.setflags(write=False)
    return t


def _first_outside(x: np.ndarray, lo, hi) -> int | None:
    """Index of the first element of ``x`` below ``lo`` or above ``hi`` (None if none)."""
    out = (x < lo) | (x > hi)
    return int(np.flatnonzero(out)[0]) if out.any() else None


class Supervisor:
    """The state machine and the guards (pure: the caller passes the time in).

    Args:
        config: see :class:`SafetyConfig`.
        on_transition: called with each :class:`Transition` (e.g. to log it).
        on_event: called with ``(time, text)`` of each :meth:`event` (e.g. to log it as a warning).
    """

    def __init__(
        self,
        config: SafetyConfig | None = None,
        on_transition: Callable | None = None,
        on_event: Callable[[float, str], None] | None = None,
    ) -> None:
        self.config = config or SafetyConfig()
        self.state = State.DISCONNECTED
        self.log: deque[Transition] = deque(maxlen=1000)
        self.on_transition = on_transition
        self.on_event = on_event
        self.fault_reason = ""
        self._late: deque[int] = deque(maxlen=self.config.late_window)
        self._n_late = 0
        self._lo = arm.JOINT_LOWER - self.config.joint_margin
        self._hi = arm.JOINT_UPPER + self.config.joint_margin
        self.events: deque[tuple[float, str]] = deque(maxlen=1000)
        self.callback_errors = 0

    def transition(self, new: State, reason: str, now: float) -> bool:
        """Change state (logged). Returns False if already in ``new``."""
        if new is self.state:
            return False
        tr = Transition(now, self.state, new, reason)
        self.state = new
        if new in (State.FAULT, State.ESTOP):
            self.fault_reason = reason
        self.log.append(tr)
        if self.on_transition is not None:
            try:
                self.on_transition(tr)
            except Exception as exc:  # noqa: BLE001 - a failing listener must not stop the state machine
                self.callback_errors += 1
                self.event(f"transition callback failed: {type(exc).__name__}: {exc}", now)
        return True

    def event(self, text: str, now: float) -> None:
        """Log a non-transition safety event (e.g. the command watchdog), and tell ``on_event``."""
        self.events.append((now, text))
        if self.on_event is not None:
            try:
                self.on_event(now, text)
            except Exception:  # noqa: BLE001 - a failing listener must not stop the state machine
                self.callback_errors += 1

    def fault(self, reason: str, now: float) -> None:
        """Go to FAULT (unless in ESTOP, which outranks it)."""
        if self.state is not State.ESTOP:
            self.transition(State.FAULT, reason, now)

    def check_joints(self, q: np.ndarray) -> str | None:
        """Reason if a joint angle (rad, shape (7,)) is outside its range plus margin."""
        i = _first_outside(q, self._lo, self._hi)
        if i is None:
            return None
        return (
            f"joint {arm.JOINT_NAMES[i]} at {q[i]:.3f} rad outside "
            f"[{arm.JOINT_LOWER[i]:g}, {arm.JOINT_UPPER[i]:g}] +- {self.config.joint_margin:g} rad"
        )

    def check_tensions(self, tension: np.ndarray) -> str | None:
        """Reason if a measured tension (N, shape (15,)) is outside [-margin, MAX_TENSION + margin]."""
        m = self.config.tension_margin
        i = _first_outside(tension, -m, arm.MAX_TENSION + m)
        if i is None:
            return None
        return (
            f"measured tension of {arm.MUSCLE_NAMES[i]} is {tension[i]:g} N, outside "
            f"[{-m:g}, {arm.MAX_TENSION[i] + m:g}] N"
        )

    def check_encoders(self, length: np.ndarray, velocity: np.ndarray, qd: np.ndarray) -> str | None:
        """Reason if encoder-derived values are absurd: muscle lengths (m, (15,)) outside
        (0, ``command.MAX_LENGTH``], muscle speeds (m/s, (15,)) or joint speeds (rad/s, (7,))
        above their limits. Such values are a sensor fault, and the driver's local term would
        act on them."""
        c = self.config
        if 0.0 < length.min() and length.max() <= MAX_LENGTH:
            i = _first_outside(velocity, -c.max_muscle_velocity, c.max_muscle_velocity)
            if i is not None:
                return (
                    f"muscle velocity of {arm.MUSCLE_NAMES[i]} is {velocity[i]:g} m/s (motor encoder), "
                    f"beyond +-{c.max_muscle_velocity:g} m/s"
                )
            i = _first_outside(qd, -c.max_joint_velocity, c.max_joint_velocity)
            if i is not None:
                return (
                    f"joint velocity of {arm.JOINT_NAMES[i]} is {qd[i]:g} rad/s, "
                    f"beyond +-{c.max_joint_velocity:g} rad/s"
                )
            return None
        i = _first_outside(length, 1e-300, MAX_LENGTH)
        return (
            f"muscle length of {arm.MUSCLE_NAMES[i]} is {length[i]:g} m (motor encoder), "
            f"outside (0, {MAX_LENGTH:g}] m"
        )

    def clear_timing(self) -> None:
        """Forget the late-feedback window (a fault reset starts it afresh)."""
        self._late.clear()
        self._n_late = 0

    def note_feedback_timing(self, late: int, accepted: int) -> str | None:
        """Account ``accepted`` feedback packets of which ``late`` were late; reason if over the limit."""
        window = self._late
        for k in range(accepted):
            if len(window) == window.maxlen:
                self._n_late -= window[0]
            flag = 1 if k < late else 0
            window.append(flag)
            self._n_late += flag
        n_late = self._n_late
        if n_late > self.config.late_limit:
            n, lim = len(self._late), self.config.late_limit
            return f"{n_late} late feedback packets within the last {n} (limit {lim})"
        return None

    def slew(self, target: np.ndarray, previous: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        """Limit the change from ``previous`` to ``target`` (N, shape (15,)) over ``dt`` s."""
        rate = self.config.slew_limit
        if rate <= 0.0:
            return target, False
        step = rate * max(dt, 0.0)
        limited = np.clip(target, previous - step, previous + step)
        return limited, bool((limited != target).any())
