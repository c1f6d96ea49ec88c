"""DriverCore: the UDP link and the safety layer combined; what the driver node wraps.

One control cycle (:meth:`DriverCore.step`, run by :meth:`DriverCore.start` in a background
thread as each of the hub's datagrams arrives, at most every half period; while the hub is
silent, every period from 1.5 periods after the last feedback's cycle; or called by the owner):

1. read every datagram waiting (:class:`~ltdm_driver.link.UdpLink` filters
   source, CRC, session and sequence);
2. handle HELLO_ACK (open the session), hub restarts (FAULT, new HELLO) and
   fresh feedback: convert it to an :class:`ArmState` and run the guards;
3. with an in-process controller (:attr:`DriverCore.controller`), ask it for the
   command of the newest state, now (no DDS between measurement and command);
4. run the watchdogs (feedback, controller command);
5. send one COMMAND built from the state (see :mod:`ltdm_driver.safety`),
   or a HELLO while no session is open or the feedback has stopped.

Thread safety: ``submit_command``, ``enable``, ``estop`` and ``reset`` may be
called from any thread; they take the same lock as ``step``, which releases it while an
in-process controller runs (step 3): a slow or hung controller holds up no e-stop, and
the controller watchdog (a thread of :meth:`DriverCore.start`) FAULTs and sends
pretension if it has not returned within ``feedback_timeout_s``. A command it returns after
more than ``command_timeout_s`` is stale (computed from a state that old): counted as a command
time-out, said, and not applied. A hub that then reports a command time-out is told apart
from one that does not apply the commands: the fault says the driver's cycle sent none.

A hub must obey within ``command_timeout_s + feedback_timeout_s``: report itself enabled
on the enabled commands, stop reporting it after the first command without FLAG_ENABLE
(whether or not its echo moves), and, while enabled, echo ever newer commands; otherwise
FAULT with the reason.

Muscle lengths and velocities come from the motor encoders through the arm
table (``length = MUSCLE_LENGTH_AT_ZERO - SPOOL_RADIUS * motor_pos``); joint
angles and tensions are the hub's sensors. The hub does not measure the
end-effector (the paper uses an external visual sensor), so ArmState has none.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ltdm_msgs_py import arm, command, wire

from . import DriverError
from .clock import HubClock, WallOffset
from .link import UdpLink
from .safety import CommandError, SafetyConfig, State, Supervisor, Transition, float_copy, validate_tensions


class DriverConfigError(DriverError):
    """A driver parameter outside its valid range."""


@dataclass(frozen=True)
class DriverConfig:
    """Configuration of the driver core.

    Attributes:
        hub_host, hub_port: the hub's UDP address.
        bind_host, bind_port: local address of the driver's socket (0: ephemeral port; an
            empty host: 127.0.0.1 for a hub on loopback, else all interfaces).
        rate_hz: command rate (Hz), up to 1000.
        hello_interval_s: period of HELLO while no session is open (s).
        late_after_s: a feedback gap longer than this counts as late (s).
        success_window: feedbacks over which the success rate is computed (a sample per
            feedback: the commands sent by then, and the count of commands received it reports;
            the rate is over the commands sent between the window's first and last; one command
            a period, as many commands). Checked in cycles that took a feedback; a window in
            which no command was sent has no rate (nan), and no fault.
        safety: limits and watchdogs (:class:`~ltdm_driver.safety.SafetyConfig`).
    """

    hub_host: str = "127.0.0.1"
    hub_port: int = 47100
    bind_host: str = ""
    bind_port: int = 0
    rate_hz: float = arm.CONTROL_RATE
    hello_interval_s: float = 0.1
    late_after_s: float = 0.005
    success_window: int = 1000
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self) -> None:
        for name in ("rate_hz", "hello_interval_s", "late_after_s", "success_window"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or v != v:
                raise DriverConfigError(f"{name}={v!r}: must be a number")
        if not isinstance(self.success_window, (int, np.integer)):
            raise DriverConfigError(f"success_window={self.success_window!r}: must be an integer")
        if not 1.0 <= self.rate_hz <= 1000.0:
            raise DriverConfigError(f"rate_hz={self.rate_hz}: must be within [1, 1000] Hz")
        if not 1e-3 <= self.hello_interval_s <= 10.0:
            raise DriverConfigError(f"hello_interval_s={self.hello_interval_s}: must be within [0.001, 10] s")
        if not 1e-4 <= self.late_after_s <= 10.0:
            raise DriverConfigError(f"late_after_s={self.late_after_s}: must be within [1e-4, 10] s")
        if self.late_after_s <= 1.0 / self.rate_hz:
            raise DriverConfigError(
                f"late_after_s={self.late_after_s}: not longer than a period at rate_hz={self.rate_hz:g} "
                f"({1e3 / self.rate_hz:g} ms): every feedback would count as late"
            )
        if not 10 <= self.success_window <= 100_000:
            raise DriverConfigError(f"success_window={self.success_window}: must be within [10, 100000]")
        period_ms = 1e3 / self.rate_hz
        for name, periods, what in (
            # one feedback lost is 2.5 periods of silence (the fallback cycles run 1.5 periods
            # after the last feedback's, then every period): a timeout within that faults on it
            ("feedback_timeout_s", 3, "one lost feedback would fault"),
            ("command_timeout_s", 2, "every command would be stale before the next one came"),
        ):
            v = getattr(self.safety, name)
            if v < periods / self.rate_hz:
                raise DriverConfigError(
                    f"{name}={v:g}: shorter than {periods} periods at rate_hz={self.rate_hz:g} "
                    f"({periods * period_ms:g} ms): {what}"
                )


@dataclass(frozen=True)
class ArmState:
    """One feedback as SI arrays (the driver's Measurement).

    Attributes:
        t: hub time of the sample (s); stamp: host ``time.monotonic()`` at arrival (s).
        wall: the sample's time on the host's wall clock (s since the epoch): ``t`` mapped by
            the driver's :class:`~ltdm_driver.clock.HubClock`, free of the arrival's jitter;
            the stamp of the state's messages.
        q, qd: joint angles (rad) and velocities (rad/s), shape (7,).
        muscle_length, muscle_velocity: from the motor encoders (m, m/s), shape (15,).
        tension: measured tensions (N), shape (15,).
        motor_pos, motor_vel: motor angles (rad) and velocities (rad/s), shape (15,).
        channel_faults: per-channel fault bits, shape (15,); hub_status: status bits.
        command_seq: the echoed command sequence number.
    """

    t: float
    stamp: float
    q: np.ndarray
    qd: np.ndarray
    muscle_length: np.ndarray
    muscle_velocity: np.ndarray
    tension: np.ndarray
    motor_pos: np.ndarray
    motor_vel: np.ndarray
    channel_faults: np.ndarray
    hub_status: int
    command_seq: int
    wall: float = math.nan

    @classmethod
    def from_feedback(cls, fb: wire.Feedback, stamp: float, wall: float = math.nan) -> ArmState:
        length, vel = wire.length_from_motor(fb.motor_pos, fb.motor_vel)
        length.setflags(write=False)
        vel.setflags(write=False)
        return cls(
            t=fb.hub_time_ns * 1e-9,
            stamp=stamp,
            q=fb.joint_pos,
            qd=fb.joint_vel,
            muscle_length=length,
            muscle_velocity=vel,
            tension=fb.tension,
            motor_pos=fb.motor_pos,
            motor_vel=fb.motor_vel,
            channel_faults=fb.channel_faults,
            hub_status=fb.status,
            command_seq=fb.command_seq,
            wall=wall,
        )


_PRETENSION = np.array(arm.MIN_TENSION)
_PRETENSION.setflags(write=False)
NO_ECHO = wire.NO_ECHO  #: the echoed command number of a hub that has accepted none


def _echo_text(echoed: int) -> str:
    """An echoed command number for a message: "#N", or "none" for NO_ECHO."""
    return "none" if echoed == NO_ECHO else f"#{echoed}"


class DriverCore:
    """Link + safety. See the module docs for one cycle.

    The driver thread shares the GIL with the rest of the process: run it in a process whose
    start-up heap is frozen (``ltdm_msgs_py.ros.freeze_startup_heap()``, as ``driver_node``'s
    main does), or a full garbage collection can hold the GIL longer than the command
    watchdog (the hub and the safety layer then stop the arm, correctly, but needlessly).

    Args:
        config: see :class:`DriverConfig`.
        on_state: called (in the driver thread) with each fresh :class:`ArmState`.
        on_sent: called after each command sent (by the cycle, in the driver thread; an e-stop's,
            stop's or the controller watchdog's from theirs, one call at a time), with
            ``(wall time s, tensions (15,) N, flags)``: what the hub was told (the local term,
            slew limit, holds and clip applied); the tensions array is read-only. A record,
            not a safety function: if it raises, that is counted and said, the arm goes on.
        on_transition: called with each :class:`~ltdm_driver.safety.Transition`.
        on_event: called with ``(time, text)`` of each safety event that is no transition
            (an e-stop reset the hub refused, the command watchdog, a refused protocol ...).
    """

    def __init__(
        self,
        config: DriverConfig | None = None,
        on_state: Callable[[ArmState], None] | None = None,
        on_transition: Callable[[Transition], None] | None = None,
        on_event: Callable[[float, str], None] | None = None,
        on_sent: Callable[[float, np.ndarray, int], None] | None = None,
    ) -> None:
        self.config = config or DriverConfig()
        c = self.config
        self.link = UdpLink(c.hub_host, c.hub_port, c.bind_host, c.bind_port, c.late_after_s)
        self.safety = Supervisor(c.safety, on_transition, on_event)
        self.on_state = on_state
        self.on_sent = on_sent
        self._just_sent: tuple[float, np.ndarray, int] | None = None
        #: An in-process controller, or None: ``controller(state) -> (tensions (15,) N,
        #: ``ltdm_msgs_py.command.LocalTerm`` or None)`` or None (no new command),
        #: called in the cycle with its newest fresh :class:`ArmState`, its command validated
        #: and sent in the same cycle. Commands submitted from elsewhere (the topic) are
        #: refused while it is set. If it raises, the driver FAULTs with the reason.
        self.controller: Callable[[ArmState], Any] | None = None
        self.period = 1.0 / c.rate_hz
        self.session = random.SystemRandom().randrange(1, 2**32)
        self._seq = 0
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._watcher: threading.Thread | None = None  # the controller watchdog (see start)
        self._watch_stop = threading.Event()
        self._sent_lock = threading.Lock()  # serializes on_sent (see _tell_sent)
        self._stale_thread: threading.Thread | None = None  # a loop stop() could not join
        self._join_timeout = 10.0  # how long stop() waits for the loop (s)
        self._controller_since: float | None = None  # when the running controller call began
        self._refusal_said_at = -math.inf  # the last refused in-process command said, and since
        self._refusals_unsaid = 0
        self.latest: ArmState | None = None
        #: maps the hub's sample times onto the host's clock (reset with each new session)
        self.clock = HubClock()
        self.wall_offset = WallOffset()  # wall - monotonic, for the stamps in ROS time
        self._wall_minus_mono = self.wall_offset.held
        self.hub_id = ""
        self._last_feedback = -math.inf  # arrival of the current session's latest feedback
        self._watch_from = -math.inf  # the feedback watchdog counts from the later of the two
        self._step_now = 0.0  # the time the latest step() ran at (s, its caller's clock)
        self._step_wall: float | None = None  # ... and on time.monotonic() (None: no step yet)
        # the latest gap between cycles longer than command_timeout_s: (s, the cycle after it)
        self._own_gap: tuple[float, float] | None = None
        self._last_hello = -math.inf
        #: The controller's latest command and when it came: (tensions (15,) N or None, its
        #: ``command.LocalTerm`` or None, s). One tuple, replaced whole under ``_cmd_lock`` (not
        #: the cycle's lock: a submit never waits for a cycle); the cycle takes its snapshot
        #: ``_cmd``/``_cmd_local`` once, in ``_watchdogs``, and whether it is new (``_cmd_first``).
        self._command: tuple[np.ndarray | None, command.LocalTerm | None, float] = (None, None, -math.inf)
        self._cmd_lock = threading.Lock()
        self._cmd: np.ndarray | None = None
        self._cmd_local: command.LocalTerm | None = None
        self._cmd_seen: tuple | None = None  # the command tuple of the previous cycle
        self._cmd_first = False
        self._cmd_stale = True
        self._sent = _PRETENSION
        self._last_send_time: float | None = None
        self._reset_from_seq: int | None = None  # the first FLAG_RESET command of a reset
        self._reset_sent_at = -math.inf  # when it was sent (s)
        #: a reset() of the e-stop waits to send FLAG_RESET until the hub has reported the e-stop
        #: latched: a RESET on the heels of the ESTOP (within one hub cycle) would clear a latch
        #: the hub never reported, and a hub that does not latch at all must not be released
        self._reset_pending = False
        self._enable_seq: int | None = None  # first command sent with FLAG_ENABLE since the enable
        self._enabled_at = -math.inf
        self._enable_confirmed = False  # the hub reported itself enabled on such a command
        self._enable_reached = False  # a feedback echoed a command from _enable_seq on
        # Does the hub stop when told? The first command without FLAG_ENABLE since the last
        # enabled one, and whether the hub has echoed it (then STATUS_ENABLED is disobedience);
        # the first FLAG_ESTOP command of the e-stop, whether the hub echoed it, and whether it
        # reported STATUS_ESTOP since (a reset needs that). "Reached" is kept as a flag, so no
        # sequence comparison spans more than the moments until the hub's echo.
        self._stop_seq: int | None = None
        self._stop_sent_at = -math.inf
        self._stop_late = False  # reached by the time bound, not by the hub's echo
        self._stop_reached = False
        s = c.safety
        #: how long a hub may take to obey (its echo of a stop or an enable), s
        self._obey_within = s.command_timeout_s + s.feedback_timeout_s
        self._sent_seq = -1  # the number of the latest command sent
        self._echo_seq = -1  # the latest echoed command number, and when it last changed (s)
        self._echo_at = -math.inf
        #: the newest echo of this hub session (None: none yet): an echo never goes back
        self._echo_high: int | None = None
        #: a new association's first command number, until the hub echoes none or one of this
        #: association's (None then): before that an echo may still be the previous host's
        self._echo_from: int | None = None
        self._estop_seq: int | None = None
        self._estop_sent_at = -math.inf  # when the e-stop's first FLAG_ESTOP command went out (s)
        self._estop_reached = False
        self._hub_estop_seen = False
        self._disobedience_said = False  # said once per stop (FAULT/ESTOP: an event, not a fault)
        self._refused_version: int | None = None  # the last protocol version refusal said
        self._last_mono_stamp = -math.inf  # the latest state's stamp on the monotonic clock (s)
        self._said_at: dict[str, float] = {}  # when a rare event counted in counters[k] was last said
        self._hub_ns_last = -1  # the latest feedback's hub time (ns), and how many in a row had it
        self._hub_ns_same = 0
        self._hello_error = ""  # the last failed HELLO send said
        self._send_errors = 0  # command sends refused by the OS in a row
        self._success = deque(maxlen=c.success_window)
        self.counters = {
            "commands_submitted": 0,
            "commands_rejected": 0,
            "commands_slew_limited": 0,
            "command_timeouts": 0,
            "hub_restarts": 0,
            "hub_clock_backsteps": 0,
            "hub_clock_restarts": 0,
            "bad_echoes": 0,
            "cycles": 0,
            "overruns": 0,
            "callback_errors": 0,
            "cycle_errors": 0,
        }
        self.last_reject_reason = ""

    # ----- lifecycle -------------------------------------------------------------------------------------

    def open(self) -> None:
        """Open the socket (idempotent)."""
        self.link.open()

    def close(self) -> None:
        self.stop()
        self.link.close()

    def start(self) -> DriverCore:
        """Open the link and run :meth:`step` at ``rate_hz`` in a background thread."""
        if self._thread is not None:
            raise DriverError("the driver is already running")
        if self._stale_thread is not None and self._stale_thread.is_alive():
            raise DriverError(
                "the driver's previous cycle thread has not ended (its in-process controller has not "
                "returned): a second loop would run beside it"
            )
        self.open()
        self._running.set()
        self._watch_stop.clear()
        self._thread = threading.Thread(target=self._loop, name="ltdm-driver", daemon=True)
        self._thread.start()
        self._watcher = threading.Thread(target=self._watch_controller, name="ltdm-driver-watch", daemon=True)
        self._watcher.start()
        return self

    def stop(self) -> None:
        """Stop the loop (if one runs), then send a last safe command (pretension, not enabled).

        The safe command goes out whether the loop ran in a thread or the owner called
        :meth:`step` itself, and also when the wait for the thread is interrupted (a second
        Ctrl-C): the state leaves ENABLED under the lock first, so the thread, if it is still
        running, sends nothing but pretension either.
        """
        try:
            if self._thread is not None:
                self._running.clear()
                self._thread.join(timeout=self._join_timeout)
                if self._thread.is_alive():  # blocked in the in-process controller: start() refuses
                    self._stale_thread = self._thread
                self._thread = None
            self._watch_stop.set()
            if self._watcher is not None:
                self._watcher.join(timeout=10.0)
                self._watcher = None
        finally:
            now = time.monotonic()
            with self._lock:
                if self.safety.state is State.ENABLED:
                    self.safety.transition(State.CONNECTED, "driver stopped", now)
                if self._reset_pending or self._reset_from_seq is not None:
                    # the last command keeps the hub's e-stop latched (FLAG_ESTOP): a reset asked
                    # (or sent, unanswered) must not clear it once nobody is left to see it
                    self._reset_from_seq, self._reset_pending = None, False
                    self.safety.event("driver stopped: the e-stop reset asked is withdrawn", now)
                sent = self._send_outside_cycle(now)
            self._tell_sent(sent, now)

    def __enter__(self) -> DriverCore:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _loop(self) -> None:
        # A cycle runs as soon as the hub's datagram arrives (at most once per half period):
        # locked to the hub's cycle, the command goes out right after the state it answers
        # instead of up to a period later (a free-running timer drifts against the hub's
        # clock, and the loop's latency with it). If none came, a cycle runs anyway, every
        # period, starting 1.5 periods after the last cycle that had a feedback: a feedback
        # that arrives a little later than one period after the previous one (jitter) is
        # answered when it arrives, not half a period later behind a cycle that had nothing
        # new to answer.
        period = self.period
        next_t = time.monotonic()
        last = -math.inf
        while self._running.is_set():
            now = time.monotonic()
            early = last + 0.5 * period
            if next_t > now:
                if now < early:
                    time.sleep(early - now)
                    now = time.monotonic()
                if next_t > now:
                    self.link.wait(next_t - now)
                    now = time.monotonic()
            try:
                self.step(now)
            except Exception as exc:  # noqa: BLE001 - the loop must outlive a failed cycle, safely
                self._cycle_failed(exc, now)
            last = now
            if now - next_t > 5 * period:
                self.counters["overruns"] += 1
            next_t = now + (1.5 * period if self._took_feedback else period)

    def _cycle_failed(self, exc: Exception, now: float) -> None:
        """A cycle raised: FAULT with the reason, and a safe command (pretension) at once."""
        with self._lock:
            self.counters["cycle_errors"] += 1
            self.safety.fault(f"driver cycle failed: {type(exc).__name__}: {exc}", now)
            try:
                if self.link.is_open and self.link.hub_session is not None:
                    self._send_command(now)
            except Exception as exc2:  # noqa: BLE001 - nothing more to do; the hub's watchdog remains
                self.safety.event(f"safe command after a failed cycle not sent: {exc2}", now)

    def _ask_controller(self, controller: Callable[[ArmState], Any], state: ArmState, now: float) -> None:
        """This cycle's command from the in-process ``controller`` (see :attr:`controller`).

        Called without the cycle's lock; ``_controller_since`` (monotonic s) is set while it
        runs, for the controller watchdog.
        """
        self._controller_since = since = time.monotonic()
        try:
            out = controller(state)
            if out is None or self.controller is not controller:
                return  # nothing, or detached meanwhile: a topic command may be newer than this one
            took = time.monotonic() - since
            limit = self.config.safety.command_timeout_s
            if took > limit:  # computed from a state that old: not applied (the last one ages on)
                with self._lock:
                    self.counters["command_timeouts"] += 1
                    self.safety.event(
                        f"the in-process controller took {took * 1e3:.0f} ms (command_timeout_s "
                        f"{limit * 1e3:.0f} ms): its command is stale, not applied",
                        now,
                    )
                return
            tensions, local = out
            self._submit(tensions, now, local)
        except DriverError as exc:  # a refused command: counted; the last valid one stays
            with self._lock:
                self._refused(f"in-process controller's command refused: {exc}", now)
        except Exception as exc:  # noqa: BLE001 - the controller is blind or broken: stop the arm
            self._callback_failed("in-process controller", exc, now)
        finally:
            self._controller_since = None

    def _refused(self, text: str, now: float) -> None:
        """Say a refused in-process command: the first at once, then at most once a second
        with the count of those not said (a controller that emits NaN would say it 1000 times
        a second, each through the owner's logger, in the cycle)."""
        self._refusals_unsaid += 1
        if now - self._refusal_said_at < 1.0:
            return
        if self._refusals_unsaid > 1:
            text = f"{text} ({self._refusals_unsaid - 1} more refused since the last said)"
        self._refusal_said_at, self._refusals_unsaid = now, 0
        self.safety.event(text, now)

    def _watch_controller(self) -> None:
        """The controller watchdog's thread: FAULT and pretension if the in-process controller has
        not returned within ``feedback_timeout_s``.

        The cycle waits for the controller, so while it has not returned no feedback is looked
        at, no watchdog runs and no command goes to the hub (whose own command time-out then
        holds pretension): the driver is as blind as without feedback, and says so at once
        instead of when (if ever) the controller returns.
        """
        limit = self.config.safety.feedback_timeout_s
        tick = min(0.01, limit / 4)
        while not self._watch_stop.wait(tick):
            since = self._controller_since
            if since is None:
                continue
            now = time.monotonic()
            if now - since <= limit or self.safety.state is not State.ENABLED:
                continue
            with self._lock:  # free: the cycle calls the controller without it
                if self._controller_since is not since or self.safety.state is not State.ENABLED:
                    continue
                self.safety.fault(
                    f"the in-process controller has not returned for {(now - since) * 1e3:.0f} ms "
                    f"(limit feedback_timeout_s = {limit * 1e3:.0f} ms): the driver's cycle is blocked",
                    now,
                )
                sent = self._send_outside_cycle(now)
            self._tell_sent(sent, now)

    def _callback_failed(self, what: str, exc: Exception, now: float) -> None:
        """A callback of the owner raised: the owner is blind or deaf now, so FAULT with the reason."""
        with self._lock:
            self.counters["callback_errors"] += 1
            self.safety.fault(f"{what} callback failed: {type(exc).__name__}: {exc}", now)

    # ----- the API the node uses ---------------------------------------------------------------------

    @property
    def state(self) -> State:
        return self.safety.state

    def submit_command(self, tensions, now: float | None = None, *, local=None) -> np.ndarray:
        """Set the controller's latest tension command (N, shape (15,)); raises CommandError if invalid.

        The command is used while ENABLED and younger than the command timeout. With a local
        term (``ltdm_msgs_py.command.LocalTerm``: stiffness (15,) N/m, the lengths (15,) m it
        was computed at, the sustained tension (15,) N), every cycle sends
        ``ltdm_msgs_py.command.apply`` of it at the hub's latest measured lengths: the
        tensions in the first cycle, the sustained ones after, corrected by the stiffness.

        Raises CommandError also while an in-process :attr:`controller` is set (it commands).
        """
        if self.controller is not None:
            why = "tension command refused: an in-process controller commands this driver"
            self.note_rejected(why)
            raise CommandError(why)
        return self._submit(tensions, now, local)

    def _submit(self, tensions, now, local) -> np.ndarray:
        try:
            t = validate_tensions(tensions)  # a checked copy
            if local is not None:  # copied, then checked (as the tensions)
                local = command.LocalTerm(*(float_copy(x) for x in local))
                why = command.local_term_problem(*local)
                if why:
                    raise CommandError(f"tension command: {why}")
        except DriverError as exc:
            self.note_rejected(str(exc))
            raise
        stamp = time.monotonic() if now is None else now
        with self._cmd_lock:
            self._command = (t, local, stamp)
            self.counters["commands_submitted"] += 1
        return t

    def note_rejected(self, reason: str) -> None:
        """Count a controller command rejected before it reached the core (e.g. a malformed message)."""
        with self._lock:
            self.counters["commands_rejected"] += 1
            self.last_reject_reason = reason

    def enable(self, on: bool, now: float | None = None) -> tuple[bool, str]:
        """Enable (CONNECTED -> ENABLED) or disable (ENABLED -> CONNECTED); (success, message)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            st = self.safety.state
            if not on:
                if st is State.ENABLED:
                    self.safety.transition(State.CONNECTED, "disabled on request", now)
                    return True, "disabled"
                return True, f"not enabled ({st.value})"
            if st is State.ENABLED:
                return True, "already enabled"
            if st is not State.CONNECTED:
                return False, f"cannot enable in state {st.value}" + (
                    f" ({self.safety.fault_reason})" if st in (State.FAULT, State.ESTOP) else ""
                )
            why = self._fault_cause(now)  # what a fault reset would refuse, an enable refuses too
            if why:
                return False, f"cannot enable: {why}"
            # The slew limiter ramps from what the hub was last told (the pretension), not from
            # the measured tension: a sensor offset or a held load must not let the first
            # enabled command jump past the limit on the wire.
            self._enable_seq = self._seq  # the next command, the first with FLAG_ENABLE
            self._enabled_at = now
            self._enable_confirmed = False
            self._enable_reached = False
            self.safety.transition(State.ENABLED, "enabled on request", now)
            return True, (
                f"enabled; the hub must confirm within {self._obey_within * 1e3:.0f} ms, or the driver faults"
            )

    def estop(self, reason: str = "e-stop requested", now: float | None = None) -> None:
        """Latch the e-stop (any state); the hub is told at once."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if self.safety.state is not State.ESTOP:
                self._new_estop(hub_reported=False)
            else:  # the e-stop again: a reset asked meanwhile is withdrawn
                self._reset_from_seq, self._reset_pending = None, False
            self.safety.transition(State.ESTOP, reason, now)
            sent = self._send_outside_cycle(now)
        self._tell_sent(sent, now)

    def _send_outside_cycle(self, now: float):
        """Send one command now (under the lock), outside the cycle; what ``on_sent`` is told."""
        if not (self.link.is_open and self.link.hub_session is not None):
            return None
        self._just_sent = None
        self._send_command(now)
        sent, self._just_sent = self._just_sent, None
        return sent

    def _tell_sent(self, sent, now: float) -> None:
        """``on_sent`` of a command the cycle sent, or one sent outside it (e-stop, stop)."""
        if sent is None or self.on_sent is None:
            return
        try:
            with self._sent_lock:  # one at a time: the cycle, an e-stop, stop and the watchdog send
                self.on_sent(*sent)
        except Exception as exc:  # noqa: BLE001 - a record of what was sent: counted, said, no FAULT
            with self._lock:
                self.counters["callback_errors"] += 1
                self.safety.event(f"sent-command callback failed: {type(exc).__name__}: {exc}", now)

    def reset(self, now: float | None = None) -> tuple[bool, str]:
        """Clear a latched ESTOP or FAULT once its cause is gone; (accepted, message).

        ESTOP: once the hub has reported its e-stop latched (at once, if it has), FLAG_RESET is
        sent until the hub reports the e-stop clear for one of those commands; then CONNECTED.
        Refused if the hub echoed the e-stop command without ever reporting the latch.
        FAULT: CONNECTED at once if the feedback is fresh and the hub reports no fault.
        """
        now = time.monotonic() if now is None else now
        with self._lock:
            st = self.safety.state
            if st is State.ESTOP:
                if self.link.hub_session is None:
                    return False, "cannot reset the e-stop: no hub session"
                if self._estop_reached and not self._hub_estop_seen:
                    return False, (
                        "cannot reset the e-stop: the hub has not reported it latched (no STATUS_ESTOP "
                        "since the e-stop command); a hub that ignores FLAG_ESTOP must not be driven"
                    )
                self._reset_pending = True  # FLAG_RESET from the cycle once the hub reports the latch
                return True, "e-stop reset requested; waiting for the hub to clear its e-stop"
            if st is State.FAULT:
                why = self._fault_cause(now)
                if why:
                    return False, f"fault persists: {why}"
                # the windows that tripped start afresh, or the old samples would fault again
                self.safety.clear_timing()
                self._success.clear()
                self.safety.transition(State.CONNECTED, "fault reset on request", now)
                return True, "fault reset"
            return True, f"nothing to reset ({st.value})"

    @property
    def reset_pending(self) -> bool:
        """Whether an e-stop reset is asked and neither confirmed nor refused yet."""
        return self._reset_pending or self._reset_from_seq is not None

    def stats(self) -> dict:
        """Link statistics, counters, success rate and state (plain data)."""
        with self._lock:
            s = self.link.summary()
            s.update(self.counters)
            s["success_rate"] = self.success_rate()
            s["state"] = self.safety.state.value
            s["fault_reason"] = self.safety.fault_reason
            s["command_stale"] = self._cmd_stale
            s["hub_session"] = self.link.hub_session or 0
            s["hub_id"] = self.hub_id
            s["last_reject_reason"] = self.last_reject_reason
            s["last_event"] = self.safety.events[-1][1] if self.safety.events else ""
            # s without a feedback, as the watchdog counts it (since this session's latest one,
            # or since it opened; inf before a session), on the clock of the cycles, plus the
            # wall time since the latest cycle ran: a cycle that stalls (its thread blocked in a
            # callback or the in-process controller) shows the feedback ageing, not fresh
            since = 0.0 if self._step_wall is None else max(0.0, time.monotonic() - self._step_wall)
            s["feedback_age_s"] = self._silence(self._step_now) + since
            return s

    def success_rate(self) -> float:
        """Fraction of the commands sent over the window that the hub reports as received (nan if none)."""
        if len(self._success) < 2:
            return float("nan")
        (s0, r0), (s1, r1) = self._success[0], self._success[-1]
        if s1 <= s0:
            return float("nan")
        return min(1.0, ((r1 - r0) & 0xFFFFFFFF) / (s1 - s0))

    # ----- one cycle ---------------------------------------------------------------------------------------

    def step(self, now: float | None = None) -> ArmState | None:
        """Run one control cycle (see module docs); returns the latest ArmState (or None)."""
        now = time.monotonic() if now is None else now
        fresh: list[ArmState] = []
        with self._lock:
            gap = now - self._step_now if self._step_wall is not None else 0.0
            if gap > self.config.safety.command_timeout_s:  # this driver sent nothing meanwhile
                self._own_gap = (gap, now)
            self._step_now = now  # the clock stats() measures the feedback's age on
            self._step_wall = time.monotonic()
            self.counters["cycles"] += 1
            self._wall_minus_mono = self.wall_offset.value(now)  # held; follows steps of the wall clock
            associated = self.link.hub_session
            packets, foreign = self.link.receive(now)
            sf = self.safety
            n_fb = 0
            for pkt in packets:
                if isinstance(pkt, wire.HelloAck):
                    self._on_ack(pkt, now)
                elif isinstance(pkt, wire.Feedback):
                    n_fb += 1
                    fresh.append(self._on_feedback(pkt, now))
            if foreign and associated is not None and self.link.hub_session == associated:
                self.counters["hub_restarts"] += 1
                old = associated
                self.link.dissociate()
                sf.fault(f"hub restarted (session {old:#x} -> {foreign[-1]:#x})", now)
                self._last_hello = -math.inf  # say HELLO at once
            self._took_feedback = n_fb > 0
            if n_fb:
                if self.link.worst_gap >= sf.config.max_consecutive_lost:
                    sf.fault(f"{self.link.worst_gap} consecutive feedback packets lost", now)
                why = sf.note_feedback_timing(self._late_delta(), n_fb)
                if why:
                    sf.fault(why, now)
                floor = sf.config.min_success_rate
                if floor > 0 and len(self._success) == self._success.maxlen:
                    rate = self.success_rate()
                    if rate < floor:
                        sf.fault(f"command success rate {rate:.3f} below {floor:g}", now)
            controller = self.controller  # read once: another thread may detach it meanwhile
        if fresh and controller is not None:
            # Outside the lock: a slow or hung controller must not hold up an e-stop, enable
            # or reset from another thread (they take the lock), and the controller watchdog
            # (see start) can FAULT and send pretension while it has not returned.
            self._ask_controller(controller, fresh[-1], now)
        with self._lock:
            self._watchdogs(now)
            self._just_sent = None
            self._transmit(now)
            sent = self._just_sent
        if self.on_state is not None:
            for s in fresh:
                try:
                    self.on_state(s)
                except Exception as exc:  # noqa: BLE001 - see _callback_failed
                    self._callback_failed("state", exc, now)
                    break
        self._tell_sent(sent, now)
        return self.latest

    _late_seen = 0
    _took_feedback = False  #: whether the latest cycle took a feedback (the loop's timing)

    def _late_delta(self) -> int:
        d = self.link.stats.late - self._late_seen
        self._late_seen = self.link.stats.late
        return d

    def _on_ack(self, ack: wire.HelloAck, now: float) -> None:
        if ack.echo_session != self.session:
            return
        if ack.version != wire.PROTOCOL_VERSION:
            if self._refused_version != ack.version:  # said once, not at every HELLO
                self._refused_version = ack.version
                ours = sorted(wire.SUPPORTED_VERSIONS)
                answer = "none in common" if ack.version == 0 else f"version {ack.version}"
                self.safety.event(
                    f"hub {ack.hub_id!r} shares no protocol version with this driver (speaks {ours}; "
                    f"the hub answered {answer})",
                    now,
                )
            return
        self._refused_version = None
        if (ack.n_muscles, ack.n_joints) != (arm.N_MUSCLES, arm.N_JOINTS):
            self.safety.fault(
                f"hub {ack.hub_id} serves {ack.n_muscles} muscles / {ack.n_joints} joints, "
                f"not {arm.N_MUSCLES} / {arm.N_JOINTS}",
                now,
            )
            return
        rate = self.config.rate_hz
        if abs(ack.rate_hz - rate) > 0.01 * rate:
            self.safety.fault(
                f"hub {ack.hub_id!r} runs at {ack.rate_hz} Hz, the driver is set for rate_hz={rate:g} Hz "
                "(its watchdogs, late-feedback guard and fallback cycle assume the hub's rate)",
                now,
            )
            return
        old = self.link.hub_session
        if old == ack.session:
            if self._silence(now) <= self.config.safety.feedback_timeout_s:
                # A repeat while feedback flows (a duplicated datagram, a second answer to the
                # first HELLO): the numbering runs on, and the duplicate filter stays as it is.
                return
            # The hub answered a HELLO of a quiet link: it is alive. Its sequence numbers are
            # meant to run on within a session; one that restarted them is taken by its hub
            # time, and an old feedback replayed or delayed past the silence is not.
            self.link.associate(ack.session, resume=True)  # (its echoes go on: never back)
            self.safety.event(f"hub session {ack.session:#x} confirmed", now)
            return
        if old is not None:  # a new session while one was open: the hub restarted
            self.counters["hub_restarts"] += 1
            self.safety.fault(f"hub restarted (session {old:#x} -> {ack.session:#x})", now)
        self.link.associate(ack.session)
        self._echo_high = None
        self._echo_from = self._seq  # this association's commands are numbered from here
        self.clock.reset()
        self.hub_id = ack.hub_id
        # Nothing the previous session reported holds for this one: enable() and reset() wait
        # for its own first feedback, and the feedback watchdog starts now.
        self.latest = None
        self._last_feedback = -math.inf
        self._watch_from = now
        self._success.clear()
        self._hub_ns_last, self._hub_ns_same = -1, 0
        # the new session has latched nothing, and has echoed none of the stop commands yet
        self._stop_seq, self._stop_reached = None, False
        self._new_estop(hub_reported=False)
        if self.safety.state is State.DISCONNECTED:
            self.safety.transition(
                State.CONNECTED, f"session {ack.session:#x} with hub {ack.hub_id!r} ({ack.rate_hz} Hz)", now
            )
        else:
            self.safety.event(f"associated with hub session {ack.session:#x}", now)

    def _on_feedback(self, fb: wire.Feedback, now: float) -> ArmState:
        t_hub = fb.hub_time_ns * 1e-9
        restarts = self.clock.restarts
        mono = self.clock.stamp(t_hub, now)
        if self.clock.restarts != restarts:
            # Back by more than a restart within one session (hub_time_ns must advance): the
            # stamps start afresh from the arrivals (they still never go back, below).
            self._clock_went_back(
                "hub_clock_restarts", fb, now, f"{{:.3f}} s within session {fb.session:#x}", 1e-9,
                "its samples are stamped afresh from their arrival",
            )  # fmt: skip
        if mono < self._last_mono_stamp:
            # The hub's clock went back by less than a restart (the link has dropped reordered
            # feedback by its number): a sample's time must not go back, so it gets the last one's
            self._clock_went_back(
                "hub_clock_backsteps",
                fb,
                now,
                "{:.3f} ms",
                1e-6,
                "the sample is stamped at the previous one's time",
            )
            mono = self._last_mono_stamp
        self._last_mono_stamp = mono
        state = ArmState.from_feedback(fb, now, mono + self._wall_minus_mono)
        self.latest = state
        self._last_feedback = now
        if fb.command_seq != self._echo_seq:  # when the hub's echo last moved
            self._echo_seq, self._echo_at = fb.command_seq, now
        self._success.append((self.link.stats.tx_commands, fb.commands_received))
        sf = self.safety
        if fb.hub_time_ns == self._hub_ns_last:
            self._hub_ns_same += 1
            # >=, not ==: the count passes the limit during an e-stop, and a reset must not
            # bring back a frozen clock unnoticed (a fault repeated is no new transition)
            if self._hub_ns_same >= sf.config.max_consecutive_lost and sf.state in (
                State.CONNECTED,
                State.ENABLED,
            ):
                sf.fault(
                    f"the hub's clock stands still: {self._hub_ns_same + 1} feedbacks in a row at hub time "
                    f"{fb.hub_time_ns * 1e-9:.6f} s (its samples cannot be placed in time)",
                    now,
                )
        else:
            self._hub_ns_last, self._hub_ns_same = fb.hub_time_ns, 0
        echo_ok = self._check_echo(fb.command_seq, now)
        self._check_obedience(fb, now)
        if sf.state is State.ESTOP:
            if (
                echo_ok  # a made-up echo confirms no reset
                and self._reset_from_seq is not None
                and self._hub_estop_seen  # this session latched, and FLAG_RESET went to it
                and self._echoes_reset(fb.command_seq)
            ):
                # A hub may clear its latch a cycle after it echoes the RESET: FLAG_RESET goes
                # on for as long as a hub may take to obey (then _estop_deadlines refuses it).
                if not fb.status & wire.STATUS_ESTOP:  # FLAG_RESET went out only after the latch
                    self._reset_from_seq, self._reset_pending = None, False
                    self._estop_seq = None
                    sf.transition(State.CONNECTED, "e-stop reset (hub confirms)", now)
        elif fb.status & wire.STATUS_ESTOP:
            self._new_estop(hub_reported=True)
            sf.transition(State.ESTOP, "hub reports e-stop", now)
        if sf.state in (State.CONNECTED, State.ENABLED):
            why = self._feedback_cause(fb, state)
            if why:
                sf.fault(why, now)
        if sf.state is State.ENABLED:
            why = self._not_applying_cause(fb, now)
            if why:
                sf.fault(why, now)
        return state

    def _new_estop(self, hub_reported: bool) -> None:
        """An e-stop begins (or a new hub session, which has latched nothing): its first
        FLAG_ESTOP command is still to be sent and echoed, and no reset is asked of it yet (a
        reset asked of the previous session must not release one that never latched)."""
        self._reset_from_seq, self._reset_pending = None, False
        self._estop_seq = None
        self._estop_reached = False
        self._hub_estop_seen = hub_reported

    def _check_obedience(self, fb: wire.Feedback, now: float) -> None:
        """Does the hub stop when told? Checked on every feedback that echoes a command.

        Once the hub has echoed a command sent after the first one without FLAG_ENABLE (so its
        status is at least that command's cycle's, for a hub that reports a cycle late too), or
        ``command_timeout_s + feedback_timeout_s`` after that command was sent, it must not
        report itself enabled: FAULT from CONNECTED, said once otherwise. Once it has echoed a
        command sent after the e-stop's first FLAG_ESTOP command, it must report STATUS_ESTOP;
        until it has, the e-stop cannot be reset, and that is said once.
        """
        sf = self.safety
        if sf.state is State.ESTOP and fb.status & wire.STATUS_ESTOP:
            self._hub_estop_seen = True
        echoed = fb.command_seq
        if self._stop_seq is not None and not self._stop_reached:
            if echoed != NO_ECHO and wire.seq_newer(echoed, self._stop_seq):
                self._stop_reached = True
            elif now - self._stop_sent_at > self._obey_within:
                # A hub whose echo stands still (stuck on its last command) never echoes the
                # stop: bound in time as the enable is (STATUS_ENABLED means it applies a
                # fresh enabled command; by now it has had the stop, or its own time-out).
                self._stop_reached = self._stop_late = True
        if self._stop_reached and fb.status & wire.STATUS_ENABLED:
            if self._stop_late:
                why = (
                    f"the hub still reports itself enabled {(now - self._stop_sent_at) * 1e3:.0f} ms after "
                    f"command #{self._stop_seq}, the first sent without FLAG_ENABLE (it echoes #{echoed}): "
                    "it does not stop applying setpoints when told"
                )
            else:
                why = (
                    f"the hub reports itself enabled on command #{echoed}, sent after #{self._stop_seq}, the "
                    "first without FLAG_ENABLE: it does not stop applying setpoints when told"
                )
            if sf.state is State.CONNECTED:
                sf.fault(why, now)
            elif not self._disobedience_said:
                self._disobedience_said = True
                sf.event(why, now)
        if sf.state is not State.ESTOP or self._hub_estop_seen or echoed == NO_ECHO:
            return
        if self._estop_seq is not None and not self._estop_reached:
            self._estop_reached = wire.seq_newer(echoed, self._estop_seq)
            if self._estop_reached:
                self._not_latched(
                    f"the hub does not report its e-stop latched on command #{echoed}, sent after "
                    f"#{self._estop_seq} (FLAG_ESTOP)",
                    now,
                )

    def _not_latched(self, what: str, now: float) -> None:
        """Say that the hub has not latched the e-stop; a reset asked meanwhile is withdrawn (it
        would otherwise go out, unasked, whenever the hub latched later)."""
        withdrawn = self._reset_pending
        self._reset_from_seq, self._reset_pending = None, False
        self.safety.event(
            f"{what}: the e-stop cannot be reset until it does"
            + ("; the reset asked is withdrawn (ask again then)" if withdrawn else ""),
            now,
        )

    def _estop_deadlines(self, now: float) -> None:
        """While ESTOP, every cycle: what the hub must have done by now, whether or not it echoes.

        Within ``command_timeout_s + feedback_timeout_s`` (:attr:`_obey_within`) of the e-stop's
        first FLAG_ESTOP command the hub must report its e-stop latched (else that is said, a
        reset asked meanwhile is withdrawn, and none is taken until it does); of the first
        FLAG_RESET command, clear its e-stop for one of them (else the reset is refused and
        FLAG_ESTOP goes out again). A hub stuck on an old command, which never echoes these,
        is bound by the same times.
        """
        bound = self._obey_within
        latest = self.latest
        echoed = latest.command_seq if latest is not None else NO_ECHO
        if (
            not self._hub_estop_seen
            and not self._estop_reached
            and self._estop_seq is not None
            and now - self._estop_sent_at > bound
        ):
            self._estop_reached = True
            ms = (now - self._estop_sent_at) * 1e3
            self._not_latched(
                f"the hub has not reported its e-stop latched {ms:.0f} ms after command "
                f"#{self._estop_seq} (FLAG_ESTOP; it echoes {_echo_text(echoed)})",
                now,
            )
        if self._reset_from_seq is not None and now - self._reset_sent_at > bound:
            answered = self._echoes_reset(echoed)
            ms = (now - self._reset_sent_at) * 1e3
            first = self._reset_from_seq
            self._reset_from_seq, self._reset_pending = None, False
            self.safety.event(
                f"e-stop reset refused: the hub's e-stop is still active {ms:.0f} ms after the reset "
                "(a pressed e-stop button?)"
                if answered
                else f"e-stop reset refused: the hub has not answered the reset (command #{first} on) "
                f"within {ms:.0f} ms (it echoes {_echo_text(echoed)})",
                now,
            )

    def _clock_went_back(
        self, counter: str, fb: wire.Feedback, now: float, by: str, unit: float, then: str
    ) -> None:
        """Count in ``counter`` a feedback whose hub time is before the last one's, and say it at
        most once a second per counter: by how much (``by``, a format of the step back in units of
        ``unit`` s) and what became of the stamps (``then``)."""
        n = self.counters[counter] = self.counters[counter] + 1
        if not self._say_now(counter, now):
            return
        back = (self._hub_ns_last - fb.hub_time_ns) * unit if self._hub_ns_last >= 0 else math.nan
        self.safety.event(
            f"the hub's clock went back by {by.format(back)} (hub_time_ns must advance; {n} so far): {then}",
            now,
        )

    def _say_now(self, counter: str, now: float) -> bool:
        """Whether an event counted in ``counters[counter]`` is to be said now: at most once a
        second per counter (the time is taken when it is)."""
        if now - self._said_at.get(counter, -math.inf) < 1.0:
            return False
        self._said_at[counter] = now
        return True

    def _check_echo(self, echoed: int, now: float) -> bool:
        """Whether the hub's echo ``echoed`` can be one of this driver's commands; if not, FAULT
        from CONNECTED/ENABLED (said at most once a second otherwise) and False.

        A hub echoes the latest command it accepted: never one newer than the latest this
        driver sent (a number it never used, or a hub answering another host), and never one
        older than an echo it gave before in the same hub session, a resumed link's too (a hub
        applying old setpoints again: after the HELLO of a quiet link it echoes none, then only
        commands sent since). Feedback reaches this point in its own order (the link drops
        duplicates and reordered ones), and a HELLO only makes the hub echo 0xFFFFFFFF. Until
        a new association's hub has echoed 0xFFFFFFFF or one of its commands, an echo that is
        neither is no answer but no fault either (a hub that reports a cycle late still
        echoes the previous host's command once).
        """
        if echoed == NO_ECHO:
            self._echo_from = None
            return True
        never_sent = self._sent_seq < 0 or wire.seq_newer(echoed, self._sent_seq)
        start = self._echo_from
        if start is not None:
            if never_sent or wire.seq_newer(start, echoed):
                # A hub that reports its status a cycle late still echoes the previous host's last
                # command in its first feedback to this one: no answer yet, and no fault.
                return False
            self._echo_from = None
        high = self._echo_high
        if never_sent:
            latest = f"#{self._sent_seq}" if self._sent_seq >= 0 else "none yet"
            why = f"the hub echoes command #{echoed}, which this driver never sent (the latest: {latest})"
        elif high is not None and wire.seq_newer(high, echoed):
            why = f"the hub's echo went back from command #{high} to #{echoed}: it takes an old command again"
        else:
            self._echo_high = echoed
            return True
        self.counters["bad_echoes"] += 1
        sf = self.safety
        if sf.state in (State.CONNECTED, State.ENABLED):
            sf.fault(why, now)
        elif self._say_now("bad_echoes", now):
            n = self.counters["bad_echoes"]
            sf.event(f"{why} ({n} such feedbacks so far; not taken as an answer)", now)
        return False

    def _echoes_reset(self, echoed: int) -> bool:
        """Whether the echoed command number ``echoed`` is one of the reset's FLAG_RESET commands."""
        return echoed != NO_ECHO and not wire.seq_newer(self._reset_from_seq, echoed)

    def _not_applying_cause(self, fb: wire.Feedback, now: float) -> str:
        """While ENABLED: the reason if the hub does not apply the commands sent since the enable.

        A feedback echoes the last command the hub accepted. Once that is one of the enabled
        commands, the hub must report itself enabled, with no command time-out (it holds
        pretension when commands stop arriving) and no rejected command, and its echo must
        move on: one that stands still for ``command_timeout_s + feedback_timeout_s`` while
        the driver sends a command every cycle is a hub stuck on an old setpoint.
        """
        echoed = fb.command_seq
        if not self._enable_reached:
            if self._enable_seq is None or echoed == NO_ECHO or wire.seq_newer(self._enable_seq, echoed):
                return ""  # not yet a feedback on an enabled command (see _watchdogs for how long)
            self._enable_reached = True  # from now on every echo is of an enabled command
        bad = fb.status & (wire.STATUS_COMMAND_TIMEOUT | wire.STATUS_COMMAND_REJECTED)
        if bad:
            names = ", ".join(wire.flag_names(bad, wire.STATUS_NAMES))
            gap = self._own_gap
            if bad & wire.STATUS_COMMAND_TIMEOUT and gap is not None and now - gap[1] <= self._obey_within:
                return (
                    f"the hub timed out waiting for commands ({names}): this driver's cycle sent none "
                    f"for {gap[0] * 1e3:.0f} ms (held up by the in-process controller or a callback)"
                )
            return f"the hub does not apply the driver's commands ({names})"
        still = now - max(self._echo_at, self._enabled_at)
        if still > self._obey_within and echoed != self._sent_seq:
            return (
                f"the hub has echoed command #{echoed} for {still * 1e3:.0f} ms while the driver sent "
                f"newer ones (up to #{self._sent_seq}): it does not take the driver's commands"
            )
        if not fb.status & wire.STATUS_ENABLED:
            if not self._enable_confirmed and now - self._enabled_at <= self._obey_within:
                return ""  # a hub may report the enable a cycle after it echoes it (see _watchdogs)
            return f"the hub does not report itself enabled for command #{echoed}"
        self._enable_confirmed = True
        return ""

    def _feedback_cause(self, fb: wire.Feedback, state: ArmState) -> str:
        parts = []
        bad = fb.status & wire.STATUS_FAULT_MASK
        if bad:
            parts.append("hub status: " + ", ".join(wire.flag_names(bad, wire.STATUS_NAMES)))
        undefined = fb.status & ~wire.STATUS_KNOWN_MASK
        if undefined:
            names = ", ".join(wire.flag_names(undefined, wire.STATUS_NAMES))
            parts.append(f"hub status bits undefined in protocol version {wire.PROTOCOL_VERSION}: {names}")
        for i in np.flatnonzero(fb.channel_faults):
            names = wire.flag_names(int(fb.channel_faults[i]), wire.CHANNEL_FAULT_NAMES)
            parts.append(f"channel fault on {arm.MUSCLE_NAMES[i]}: {', '.join(names)}")
        if parts:
            return "; ".join(parts)
        return self._sensor_cause(state)

    def _sensor_cause(self, s: ArmState) -> str:
        sf = self.safety
        return (
            sf.check_joints(s.q)
            or sf.check_tensions(s.tension)
            or sf.check_encoders(s.muscle_length, s.muscle_velocity, s.qd)
            or ""
        )

    def _fault_cause(self, now: float) -> str:
        if self.link.hub_session is None:
            return "no hub session"
        if self.latest is None or now - self._last_feedback > self.config.safety.feedback_timeout_s:
            return "no fresh feedback from the hub's current session"
        latest = self.latest
        if (
            latest.hub_status & (wire.STATUS_FAULT_MASK | ~wire.STATUS_KNOWN_MASK)
            or latest.channel_faults.any()
        ):
            return "hub still reports a fault"
        if self._hub_ns_same >= self.config.safety.max_consecutive_lost:
            return f"the hub's clock still stands still ({self._hub_ns_same + 1} feedbacks at one hub time)"
        if self._stop_reached and latest.hub_status & wire.STATUS_ENABLED:
            return (
                f"the hub still reports itself enabled, after command #{self._stop_seq}, the first "
                "without FLAG_ENABLE: it does not stop applying setpoints when told"
            )
        return self._sensor_cause(latest)

    def _silence(self, now: float) -> float:
        """Time (s) since the latest feedback of this session, or since the session opened."""
        return now - max(self._last_feedback, self._watch_from)

    def _watchdogs(self, now: float) -> None:
        sf = self.safety
        cfg = sf.config
        silent = self._silence(now)
        if sf.state in (State.CONNECTED, State.ENABLED) and silent > cfg.feedback_timeout_s:
            sf.fault(f"no valid feedback for {silent * 1e3:.0f} ms", now)
        if sf.state is State.ESTOP:
            self._estop_deadlines(now)
        confirm_within = self._obey_within
        unconfirmed = sf.state is State.ENABLED and not self._enable_confirmed
        if unconfirmed and now - self._enabled_at > confirm_within:
            sf.fault(
                f"the hub applied none of the enabled commands within {confirm_within * 1e3:.0f} ms", now
            )
        with self._cmd_lock:
            current = self._command
        self._cmd, self._cmd_local, cmd_time = current  # this cycle's command
        self._cmd_first = current is not self._cmd_seen
        self._cmd_seen = current
        stale = now - cmd_time > cfg.command_timeout_s
        if stale and not self._cmd_stale and sf.state is State.ENABLED:
            self.counters["command_timeouts"] += 1
            ms = cfg.command_timeout_s * 1e3
            sf.event(f"no controller command for {ms:.0f} ms: holding pretension", now)
        self._cmd_stale = stale

    def _transmit(self, now: float) -> None:
        link = self.link
        quiet = self._silence(now) > self.config.safety.feedback_timeout_s
        need_hello = link.hub_session is None or quiet
        if need_hello and now - self._last_hello >= self.config.hello_interval_s:
            # No session, or the hub went quiet (it may have restarted and forgotten us):
            # say HELLO, and keep sending safe commands to the session we know meanwhile.
            self._last_hello = now
            if link.send(wire.Hello(self.session, self._next_seq(), time.monotonic_ns()), now):
                self._hello_error = ""
            elif link.stats.last_error != self._hello_error:  # said once per kind of failure
                self._hello_error = link.stats.last_error
                hub = f"{link.hub_addr[0]}:{link.hub_addr[1]}"
                self.safety.event(f"cannot say HELLO to the hub at {hub} ({self._hello_error})", now)
        if link.hub_session is not None:
            self._send_command(now)

    def _send_command(self, now: float) -> None:
        st = self.safety.state
        flags = 0
        tensions = _PRETENSION
        if st is State.ENABLED:
            flags = wire.FLAG_ENABLE
            if self._cmd is not None and not self._cmd_stale:
                dt = self.period if self._last_send_time is None else now - self._last_send_time
                latest = self.latest
                now_l = latest.muscle_length if latest is not None else None
                target = command.apply(self._cmd, self._cmd_local, self._cmd_first, now_l)
                tensions, limited = self.safety.slew(target, self._sent, dt)
                if limited:
                    self.counters["commands_slew_limited"] += 1
        elif st is State.ESTOP:
            flags = wire.FLAG_ESTOP
            if self._reset_pending and self._hub_estop_seen:
                flags = wire.FLAG_RESET
                if self._reset_from_seq is None:
                    self._reset_from_seq = self._seq  # this command's: its echo answers the reset
                    self._reset_sent_at = now
        if st is not State.ENABLED or self._cmd_stale:
            tensions = _PRETENSION
        # last line of defence: never send anything outside the limits
        tensions = np.clip(tensions, arm.MIN_TENSION, arm.MAX_TENSION)
        cmd = wire.Command(self.session, self._next_seq(), time.monotonic_ns(), flags, tensions)
        if flags & wire.FLAG_ENABLE:
            self._stop_seq = None
            self._stop_reached = False
            self._disobedience_said = False
        elif self._stop_seq is None:
            self._stop_seq, self._stop_sent_at, self._stop_late = cmd.seq, now, False
        if flags & wire.FLAG_ESTOP and self._estop_seq is None:
            self._estop_seq, self._estop_sent_at = cmd.seq, now
        if self.link.send(cmd, now):
            self._sent_seq = cmd.seq
            self._sent = cmd.tensions
            self._just_sent = (now + self._wall_minus_mono, cmd.tensions, flags)
            self._last_send_time = now
            self._send_errors = 0
            return
        self._send_errors += 1
        limit = self.safety.config.max_send_errors
        if self._send_errors >= limit and self.safety.state in (State.CONNECTED, State.ENABLED):
            why = self.link.stats.last_error
            self.safety.fault(f"{self._send_errors} command sends in a row failed ({why})", now)

    def _next_seq(self) -> int:
        s = self._seq
        # NO_ECHO is the hub's "none accepted": never a command's number (once in 49.7 days)
        self._seq = (s + 1) & 0xFFFFFFFF if s + 1 != NO_ECHO else 0
        return s
