"""Driver faults found in review, each against a fake hub over real UDP on loopback.

``RawHub`` is a hand-driven hub: one socket, packets sent by the test, so that each case
can make the hub say exactly what a faulty hub would (no feedback yet, a new session, an
absurd tension, "command time-out"). The driver's clock is passed in (``now``), so the
timing guards are exact; the sockets are waited on with time-outs, never fixed sleeps.
"""

from __future__ import annotations

import errno
import select
import socket
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from conftest import enable_when_ready
from ltdm_driver.core import DriverConfig, DriverCore
from ltdm_driver.safety import SafetyConfig, State, Supervisor
from ltdm_sim.hub_emulator import HubConfig, HubEmulator

from ltdm_msgs_py import arm, wire

NO_ECHO = 0xFFFFFFFF


class RawHub:
    """A fake hub on 127.0.0.1: the test sends its HELLO_ACKs and FEEDBACKs by hand."""

    def __init__(self, session: int = 0xABC0001) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.session = session
        self.peer = None
        self._seq = 0

    def close(self) -> None:
        self.sock.close()

    def receive(self, timeout: float = 10.0, until=None) -> list:
        """Every packet from the driver, waiting up to ``timeout`` s for the first (or for ``until``)."""
        got: list = []
        deadline = time.monotonic() + timeout
        while True:
            wait = 0.0 if got and until is None else max(0.0, deadline - time.monotonic())
            if not select.select([self.sock], [], [], wait)[0]:
                if until is None or until(got) or time.monotonic() >= deadline:
                    return got
                continue
            data, self.peer = self.sock.recvfrom(4096)
            got.append(wire.decode(data))
            if until is not None and until(got):
                return got

    def _seqno(self) -> int:
        s = self._seq
        self._seq = (s + 1) & 0xFFFFFFFF
        return s

    def ack(
        self, host_session: int, session: int | None = None, *, version: int = 1, rate_hz: int = 1000
    ) -> bytes:
        s = self.session if session is None else session
        ack = wire.HelloAck(s, self._seqno(), 0, version, host_session, "raw hub", rate_hz=rate_hz).encode()
        self.sock.sendto(ack, self.peer)
        return ack

    def feedback(
        self,
        *,
        tension=None,
        status: int = 0,
        command_seq: int = NO_ECHO,
        motor_pos=None,
        motor_vel=None,
        joint_vel=None,
        commands_received: int = 0,
        hub_time_ns: int | None = None,
    ) -> bytes:
        seq = self._seqno()
        hub_ns = seq * 1_000_000 if hub_time_ns is None else hub_time_ns  # 1 ms a sample
        fb = wire.Feedback(
            self.session, seq, command_seq, status, hub_ns, commands_received, 0,
            np.array(arm.MIN_TENSION) if tension is None else np.asarray(tension, float),
            np.zeros(15) if motor_pos is None else motor_pos,
            np.zeros(15) if motor_vel is None else motor_vel,
            np.array(arm.JOINT_MID), np.zeros(7) if joint_vel is None else joint_vel, [0] * 15,
        )  # fmt: skip
        data = fb.encode()
        self.sock.sendto(data, self.peer)
        return data


def deliver(core: DriverCore, send, now: float, timeout: float = 10.0) -> None:
    """``send()`` one datagram to the driver, wait until it is there, then one step at ``now``."""
    send()
    assert select.select([core.link.fileno()], [], [], timeout)[0], "the datagram never arrived"
    core.step(now)


def step_until(core: DriverCore, pred, now: float, timeout: float = 10.0, dt: float = 0.001) -> float:
    """Step ``core`` with a synthetic clock from ``now`` (dt per step) until ``pred()``; the clock."""
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, core.stats()
        now += dt
        core.step(now)
        if not pred():
            select.select([core.link.fileno()], [], [], 0.01)
    return now


def _took(core: DriverCore, now: float, dt: float = 0.01) -> float:
    """One step at ``now + dt`` once the datagram just sent is there (it must take it)."""
    assert select.select([core.link.fileno()], [], [], 10.0)[0], "the datagram never arrived"
    now += dt
    core.step(now)
    assert core._took_feedback
    return now


def _estopped(hub, core, now):
    """The driver e-stopped after a first feedback: its first FLAG_ESTOP command, the clock."""
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    hub.receive()
    core.estop("operator", now)
    return [c for c in commands(hub.receive()) if c.flags & wire.FLAG_ESTOP][-1], now


def _connect(hub: RawHub, core: DriverCore, now: float) -> float:
    """The core's HELLO, the hub's ack, stepped until CONNECTED: the clock."""
    core.step(now)
    (hello,) = [p for p in hub.receive() if isinstance(p, wire.Hello)]
    hub.ack(hello.session)
    return step_until(core, lambda: core.state is State.CONNECTED, now)


@pytest.fixture
def raw():
    hub = RawHub()
    core = DriverCore(DriverConfig(hub_port=hub.port, late_after_s=0.005))
    core.open()
    now = 100.0
    now = _connect(hub, core, now)
    try:
        yield hub, core, now
    finally:
        core.close()
        hub.close()


def commands(packets) -> list:
    return [p for p in packets if isinstance(p, wire.Command)]


def test_enable_needs_a_feedback_of_the_current_session(raw):
    """A HELLO_ACK opens the session but measures nothing: no enable before the first feedback."""
    hub, core, now = raw
    assert core.latest is None
    ok, msg = core.enable(True, now)
    assert not ok and "no fresh feedback" in msg and core.state is State.CONNECTED
    core.step(now + 0.001)
    assert not any(c.flags & wire.FLAG_ENABLE for c in commands(hub.receive()))
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    ok, why = core.enable(True, now)
    assert ok and why == "enabled; the hub must confirm within 150 ms, or the driver faults", why


def test_a_restarted_hub_needs_its_own_feedback_before_a_reset(raw):
    """The old session's feedback says nothing about the new one: reset() waits for the new one's."""
    hub, core, now = raw
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    assert core.enable(True, now)[0]
    hub.session = 0xBBB0002  # the hub restarted: a new session
    hub.ack(core.session)
    now = step_until(core, lambda: core.state is State.FAULT, now)
    assert "hub restarted" in core.safety.fault_reason and core.latest is None
    ok, msg = core.reset(now)
    assert not ok and "no fresh feedback from the hub's current session" in msg
    hub.receive()
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    assert core.reset(now) == (True, "fault reset") and core.state is State.CONNECTED


def test_no_feedback_after_the_session_opened_faults_within_the_timeout(raw):
    hub, core, now = raw
    timeout = core.config.safety.feedback_timeout_s
    core.step(now + 0.5 * timeout)
    assert core.state is State.CONNECTED
    core.step(now + 1.5 * timeout)
    assert core.state is State.FAULT and "no valid feedback" in core.safety.fault_reason


@pytest.mark.parametrize("bad", [1e6, -80.0, 4.0])  # x MAX_TENSION for the last
def test_an_absurd_measured_tension_faults_and_names_the_channel(raw, bad):
    hub, core, now = raw
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    assert core.enable(True, now)[0]
    tension = np.array(arm.MIN_TENSION)
    tension[3] = bad * arm.MAX_TENSION[3] if bad == 4.0 else bad
    hub.feedback(tension=tension)
    now = step_until(core, lambda: core.state is not State.ENABLED, now)
    assert core.state is State.FAULT
    assert arm.MUSCLE_NAMES[3] in core.safety.fault_reason and "measured tension" in core.safety.fault_reason
    assert not core.reset(now)[0]  # the cause is still there
    cmds = commands(hub.receive(until=lambda got: any(isinstance(p, wire.Command) for p in got)))
    assert not cmds[-1].flags & wire.FLAG_ENABLE


def _enable_and_first_command(hub, core, now):
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    hub.receive()
    assert core.enable(True, now)[0]
    core.submit_command(np.array(arm.MIN_TENSION) + 5.0, now)
    now += 0.001
    core.step(now)
    (cmd,) = [c for c in commands(hub.receive()) if c.flags & wire.FLAG_ENABLE]
    return cmd, now


@pytest.mark.parametrize(
    ("status", "why"),
    [
        (wire.STATUS_COMMAND_TIMEOUT, "command_timeout"),
        (wire.STATUS_ENABLED | wire.STATUS_COMMAND_REJECTED, "command_rejected"),
    ],
)
def test_a_hub_that_does_not_apply_the_enabled_commands_faults(raw, status, why):
    hub, core, now = raw
    cmd, now = _enable_and_first_command(hub, core, now)
    hub.feedback(status=status, command_seq=cmd.seq)
    now = step_until(core, lambda: core.state is not State.ENABLED, now)
    assert core.state is State.FAULT and why in core.safety.fault_reason, core.safety.fault_reason


def test_an_in_process_command_that_took_longer_than_the_command_time_out_is_not_applied(raw):
    """An in-process controller that returns after more than ``command_timeout_s`` computed its
    command from a state that old: it is counted as a time-out and said, not sent (the last
    command ages on to pretension, as a late topic command's would)."""
    hub, core, now = raw
    cmd, now = _enable_and_first_command(hub, core, now)
    hub.feedback(status=wire.STATUS_ENABLED, command_seq=cmd.seq)
    limit = core.config.safety.command_timeout_s
    newer = np.array(arm.MIN_TENSION) + 9.0

    def slow(state):
        time.sleep(limit + 0.02)  # the slow controller under test, not a wait
        return newer, None

    core.controller = slow
    before = core.counters["command_timeouts"]
    now = step_until(core, lambda: core.counters["command_timeouts"] > before, now)
    core.controller = None
    assert any("its command is stale, not applied" in e for _, e in core.safety.events)
    assert not any(np.array_equal(c.tensions, newer) for c in commands(hub.receive(timeout=0.5)))


def test_a_hub_time_out_after_the_drivers_own_stall_says_so(raw):
    """The hub reports a command time-out right after a cycle of this driver came more than
    ``command_timeout_s`` after the one before (its thread was held up): the fault says that
    the driver sent nothing meanwhile, not that the hub does not apply its commands."""
    hub, core, now = raw
    cmd, now = _enable_and_first_command(hub, core, now)
    hub.feedback(status=wire.STATUS_ENABLED, command_seq=cmd.seq)
    now = step_until(core, lambda: core._echo_at > 0, now)
    now += core.config.safety.command_timeout_s + 0.02  # the next cycle, late
    core.step(now)
    sent = commands(hub.receive())
    hub.feedback(status=wire.STATUS_COMMAND_TIMEOUT, command_seq=sent[-1].seq)
    now = step_until(core, lambda: core.state is not State.ENABLED, now)
    assert core.state is State.FAULT
    assert "this driver's cycle sent none for 70 ms" in core.safety.fault_reason, core.safety.fault_reason


def test_a_hub_that_never_reports_itself_enabled_faults_after_the_time_to_obey(raw):
    hub, core, now = raw
    cmd, now = _enable_and_first_command(hub, core, now)
    seq = cmd.seq
    while core.state is State.ENABLED and now < core._enabled_at + 1.0:
        hub.feedback(status=0, command_seq=seq)  # takes every command, never enabled
        now = _took(core, now, 0.01)
        seq = commands(hub.receive())[-1].seq
    assert core.state is State.FAULT
    assert "does not report itself enabled for command" in core.safety.fault_reason
    assert 0.15 < now - core._enabled_at < 0.2


def test_a_hub_that_reports_the_enable_a_cycle_late_is_no_fault_but_one_that_drops_it_is(raw):
    """A hub may echo an enabled command in the cycle it takes it and report itself enabled
    from the next: fine, within the time a hub may take to obey. Once it has, a feedback
    without STATUS_ENABLED on an enabled command is a FAULT at once."""
    hub, core, now = raw
    cmd, now = _enable_and_first_command(hub, core, now)
    hub.feedback(status=0, command_seq=cmd.seq)  # echoed, not yet reported enabled
    now = _took(core, now, 0.001)
    assert core.state is State.ENABLED and not core._enable_confirmed
    hub.feedback(status=wire.STATUS_ENABLED, command_seq=commands(hub.receive())[-1].seq)
    now = _took(core, now, 0.001)
    assert core.state is State.ENABLED and core._enable_confirmed
    hub.feedback(status=0, command_seq=commands(hub.receive())[-1].seq)
    now = _took(core, now, 0.001)
    assert (
        core.state is State.FAULT and "does not report itself enabled for command" in core.safety.fault_reason
    )


def test_feedback_on_commands_from_before_the_enable_is_no_fault(raw):
    """The hub answers the pre-enable commands unenabled: that is right, not a fault."""
    hub, core, now = raw
    hub.feedback(status=wire.STATUS_COMMAND_TIMEOUT)  # before any command: the hub waits
    now = step_until(core, lambda: core.latest is not None, now)
    old = commands(hub.receive())[-1]
    assert core.enable(True, now)[0]
    hub.feedback(status=0, command_seq=old.seq)
    now = step_until(core, lambda: core.latest.command_seq == old.seq, now)
    assert core.state is State.ENABLED
    cmd = [c for c in commands(hub.receive()) if c.flags & wire.FLAG_ENABLE][0]
    hub.feedback(status=wire.STATUS_ENABLED, command_seq=cmd.seq)
    now = step_until(core, lambda: core.latest.command_seq == cmd.seq, now)
    assert core.state is State.ENABLED and core._enable_confirmed
    # ... and once confirmed, the confirmation has no time-out
    limit = core.config.safety.command_timeout_s + core.config.safety.feedback_timeout_s

    def fb():  # the hub takes every command: each feedback echoes the newest
        hub.feedback(status=wire.STATUS_ENABLED, command_seq=commands(hub.receive())[-1].seq)

    deliver(core, fb, core._enabled_at + 0.8 * core.config.safety.feedback_timeout_s)
    deliver(core, fb, core._enabled_at + 1.5 * core.config.safety.feedback_timeout_s)
    deliver(core, fb, core._enabled_at + 2 * limit)
    assert core.state is State.ENABLED, core.safety.fault_reason


def test_a_hub_that_never_confirms_the_enable_faults_after_the_timeouts(raw):
    hub, core, now = raw
    cmd, now = _enable_and_first_command(hub, core, now)
    cfg = core.config.safety
    limit = cfg.command_timeout_s + cfg.feedback_timeout_s
    old = lambda: hub.feedback(command_seq=(cmd.seq - 1) & 0xFFFFFFFF)  # noqa: E731 - on no enabled command
    t0 = core._enabled_at
    for t in (0.3, 0.6, 0.9):  # feedback keeps coming (no feedback time-out), unconfirmed
        deliver(core, old, t0 + t * limit)
        assert core.state is State.ENABLED, core.safety.fault_reason
    deliver(core, old, t0 + 1.1 * limit)
    assert core.state is State.FAULT and "applied none of the enabled commands" in core.safety.fault_reason


def test_a_reset_after_a_late_feedback_fault_starts_the_window_afresh():
    hub = RawHub()
    core = DriverCore(
        DriverConfig(
            hub_port=hub.port, late_after_s=0.005, safety=SafetyConfig(late_limit=2, late_window=1000)
        )
    )
    core.open()
    try:
        now = 10.0
        now = _connect(hub, core, now)
        for _ in range(4):  # 20 ms apart: 3 late > limit 2
            hub.feedback()
            now = step_until(
                core, lambda n=core.link.stats.rx_valid: core.link.stats.rx_valid > n, now, dt=0.02
            )
        assert core.state is State.FAULT and "late feedback" in core.safety.fault_reason
        assert core.reset(now) == (True, "fault reset")
        for _ in range(5):  # on time now: no fault from the old samples
            hub.feedback()
            now = step_until(core, lambda n=core.link.stats.rx_valid: core.link.stats.rx_valid > n, now)
        assert core.state is State.CONNECTED, core.safety.fault_reason
    finally:
        core.close()
        hub.close()


def test_close_sends_a_safe_command_when_the_owner_drove_step(raw):
    hub, core, now = raw
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    assert core.enable(True, now)[0]
    core.submit_command(np.array(arm.MIN_TENSION) + 50.0, now)
    core.step(now + 0.001)
    assert commands(hub.receive())[-1].flags & wire.FLAG_ENABLE
    core.close()
    last = commands(hub.receive())[-1]
    assert not last.flags & wire.FLAG_ENABLE and np.array_equal(last.tensions, arm.MIN_TENSION)
    assert core.state is State.CONNECTED


# ------------------------------------------------------------------ against the hub emulator


def _wait(pred, timeout=15.0):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


@pytest.fixture
def emulated(frozen_heap):
    hub = HubEmulator(None, HubConfig(command_timeout_s=0.05, seed=3)).start()
    core = DriverCore(
        DriverConfig(hub_port=hub.address[1], late_after_s=0.05, safety=SafetyConfig(late_limit=1000))
    )
    stop = threading.Event()

    def controller():
        while not stop.is_set():
            core.submit_command(np.array(arm.MIN_TENSION) + 20.0)
            stop.wait(0.002)

    try:
        core.start()
        threading.Thread(target=controller, daemon=True).start()
        enable_when_ready(core)
        assert _wait(lambda: core._enable_confirmed), core.stats()
        yield hub, core
    finally:
        stop.set()
        core.close()
        hub.stop()


def _enabled_since(hub, seq: int) -> list:
    """The enabled commands the hub received numbered ``seq`` or later: with ``seq`` the core's
    next number when the test saw its FAULT, those built after it. (Not the hub's arrival
    times: a command built before the fault may reach a hub thread late on a loaded VM.)"""
    return [r for r in list(hub.received) if r.command.seq >= seq and r.command.flags & wire.FLAG_ENABLE]


def test_commands_that_stop_reaching_the_hub_fault_the_driver(emulated):
    """The hub holds pretension and says so (command time-out): the driver faults, and when the
    link heals the hub gets no enabled command again (no jump past the slew limit)."""
    hub, core = emulated
    hub.set_faults(drop_rx=1.0)
    assert _wait(lambda: core.state is State.FAULT), core.stats()
    assert "command_timeout" in core.safety.fault_reason
    seq_fault = core._seq
    hub.clear_faults()
    assert _wait(lambda: any(r.command.seq >= seq_fault for r in list(hub.received)))
    assert not _enabled_since(hub, seq_fault)


def test_failing_sends_fault_the_driver_with_the_os_error(emulated):
    hub, core = emulated
    real = core.link._sock

    class Refusing:  # the OS refuses every datagram (as a full send buffer does)
        def sendto(self, data, addr):
            raise OSError(errno.ENOBUFS, "No buffer space available")

        def __getattr__(self, name):
            return getattr(real, name)

    # 3 refused sends, not the default 20: the hub, no longer reached, faults for its own 50 ms
    # command time-out too, and a loaded VM's driver may take that long for 20 cycles
    core.safety.config = replace(core.safety.config, max_send_errors=3)
    core.link._sock = Refusing()
    try:
        assert _wait(lambda: core.state is State.FAULT), core.stats()
        assert "3 command sends in a row failed" in core.safety.fault_reason
        assert "No buffer space" in core.safety.fault_reason
    finally:
        core.link._sock = real


def test_a_failing_state_callback_faults_and_the_loop_keeps_the_arm_safe(emulated):
    hub, core = emulated

    def broken(state):
        raise RuntimeError("publisher gone")

    core.on_state = broken
    assert _wait(lambda: core.state is State.FAULT), core.stats()
    assert "state callback failed: RuntimeError: publisher gone" in core.safety.fault_reason
    seq_fault = core._seq
    n = len(hub.received)
    assert _wait(lambda: len(hub.received) > n + 20)  # the loop lives: commands keep coming
    assert core._thread.is_alive() and core.counters["callback_errors"] >= 1
    assert not _enabled_since(hub, seq_fault)


def test_a_failing_cycle_faults_and_the_loop_sends_pretension(emulated):
    hub, core = emulated
    real = core.link.receive
    calls = []

    def once_broken(now):
        if not calls:
            calls.append(now)
            raise ValueError("injected")
        return real(now)

    core.link.receive = once_broken
    assert _wait(lambda: core.state is State.FAULT), core.stats()
    assert core.safety.fault_reason == "driver cycle failed: ValueError: injected"
    seq_fault = core._seq
    n = len(hub.received)
    assert _wait(lambda: len(hub.received) > n + 20)
    assert core._thread.is_alive() and core.counters["cycle_errors"] == 1
    assert not _enabled_since(hub, seq_fault)


def test_a_failing_transition_listener_does_not_stop_the_state_machine():
    def listener(tr):
        raise RuntimeError("log gone")

    sup = Supervisor(SafetyConfig(), listener)
    assert sup.transition(State.CONNECTED, "up", 1.0)
    sup.fault("a guard", 2.0)
    assert sup.state is State.FAULT and sup.fault_reason == "a guard" and sup.callback_errors == 2
    assert "transition callback failed: RuntimeError: log gone" in sup.events[-1][1]


def test_every_safety_limit_is_a_driver_parameter_with_the_same_default():
    import dataclasses

    from ltdm_driver.params import DRIVER_PARAMS, config_from_params

    names = {f.name for f in dataclasses.fields(SafetyConfig)}
    assert names <= set(DRIVER_PARAMS.by_name), names - set(DRIVER_PARAMS.by_name)
    assert config_from_params({}).safety == SafetyConfig()
    over = config_from_params({"tension_margin": 5.0, "max_send_errors": 3}).safety
    assert (over.tension_margin, over.max_send_errors) == (5.0, 3)


def test_a_flood_of_datagrams_cannot_hold_a_cycle(raw):
    """A cycle reads a bounded number of datagrams; the watchdogs run after each."""
    from ltdm_driver.link import MAX_DATAGRAMS_PER_RECEIVE

    hub, core, now = raw
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        target = ("127.0.0.1", core.link.local_address[1])
        n = 3 * MAX_DATAGRAMS_PER_RECEIVE
        for _ in range(n):
            stranger.sendto(b"\x00" * 64, target)
        deadline = time.monotonic() + 10
        before = core.link.stats.rx_datagrams
        core.step(now + 0.001)
        assert core.link.stats.rx_datagrams - before <= MAX_DATAGRAMS_PER_RECEIVE
        while core.link.stats.rx_foreign_source < n and time.monotonic() < deadline:
            core.step(now + 0.001)  # the rest are read in the next cycles
        assert core.link.stats.rx_foreign_source == n
    finally:
        stranger.close()


def test_states_published_too_rarely_for_the_command_timeout_are_refused():
    from ltdm_driver.params import check_publish_every, config_from_params
    from ltdm_msgs_py.errors import ParameterError

    config_from_params({"publish_every": 49})  # 49 ms < 50 ms at 1 kHz
    with pytest.raises(ParameterError, match="publish_every=50: a state every 50 ms"):
        config_from_params({"publish_every": 50})
    with pytest.raises(ParameterError, match="command time-out"):
        check_publish_every(10, 100.0, 0.05)


def test_safety_events_reach_the_owner_and_the_stats(raw):
    hub, core, now = raw
    seen = []
    core.safety.on_event = lambda t, text: seen.append(text)
    core.estop("test", now)
    hub.feedback(status=wire.STATUS_ESTOP)
    now = step_until(core, lambda: core.latest is not None, now)
    hub.receive()
    assert core.reset(now)[0]  # requested; the hub's e-stop is still active: refused, and said
    now += 0.001
    core.step(now)  # a command with FLAG_RESET
    got = commands(hub.receive(until=lambda got: any(isinstance(p, wire.Command) for p in got)))
    (cmd,) = [c for c in got if c.flags & wire.FLAG_RESET][-1:]
    t_reset = now
    while not seen:  # the hub echoes each RESET with its e-stop still active
        hub.feedback(status=wire.STATUS_ESTOP, command_seq=cmd.seq)
        now = _took(core, now)
        cmd = commands(hub.receive())[-1]
        assert now < t_reset + 1.0
        if not seen:
            assert cmd.flags == wire.FLAG_RESET  # asked again while the hub may still obey
    assert "e-stop reset refused" in seen[-1] and core.stats()["last_event"] == seen[-1]
    assert now - t_reset > 0.15 and core.state is State.ESTOP
    now += 0.001
    core.step(now)
    assert commands(hub.receive())[-1].flags == wire.FLAG_ESTOP  # refused: the e-stop again


def _reset_sent(hub, core, now):
    """An e-stop the hub latched and echoed, then the reset asked: its FLAG_RESET command, the clock."""
    estop, now = _estopped(hub, core, now)
    hub.feedback(status=wire.STATUS_ESTOP, command_seq=estop.seq)
    now = _took(core, now, 0.001)
    assert core.reset(now)[0]
    now += 0.001
    core.step(now)
    return [c for c in commands(hub.receive()) if c.flags & wire.FLAG_RESET][-1], now


def test_a_hub_that_clears_its_estop_a_cycle_after_the_reset_echo_is_reset(raw):
    hub, core, now = raw
    reset, now = _reset_sent(hub, core, now)
    hub.feedback(status=wire.STATUS_ESTOP, command_seq=reset.seq)  # echoed, still latched
    now = _took(core, now, 0.001)
    assert core.state is State.ESTOP and not any("refused" in t for _, t in core.safety.events)
    again = [c for c in commands(hub.receive()) if c.flags & wire.FLAG_RESET][-1]
    hub.feedback(status=0, command_seq=again.seq)  # cleared one cycle later
    now = _took(core, now, 0.001)
    assert core.state is State.CONNECTED


def test_an_echo_the_driver_never_sent_confirms_no_estop_reset(raw):
    """A feedback echoing a command number newer than any sent (a hub answering someone else,
    a made-up echo) with the e-stop clear is no answer to the reset: the driver stays in ESTOP
    and says why; the real reset's echo then resets it."""
    hub, core, now = raw
    reset, now = _reset_sent(hub, core, now)
    hub.feedback(status=0, command_seq=(reset.seq + 1000) & 0xFFFFFFFF)
    now = _took(core, now, 0.001)
    assert core.state is State.ESTOP
    assert core.stats()["bad_echoes"] == 1
    said = [t for _, t in core.safety.events if "never sent" in t]
    assert said and f"#{(reset.seq + 1000) & 0xFFFFFFFF}" in said[0] and "not taken as an answer" in said[0]
    again = [c for c in commands(hub.receive()) if c.flags & wire.FLAG_RESET][-1]
    hub.feedback(status=0, command_seq=again.seq)
    now = _took(core, now, 0.001)
    assert core.state is State.CONNECTED


def test_a_hub_a_cycle_late_echoing_the_previous_hosts_command_first_is_no_fault(raw):
    """A hub that reports its status a cycle late (the spec lets it) still echoes the previous
    host's last command in its first feedback to a new driver: a number this driver never
    sent, which faulted it as soon as it connected. Until the hub has echoed none or one of
    this association's commands, such an echo is no answer and no fault; then the check holds."""
    hub, core, now = raw
    hub.feedback(command_seq=585)  # the previous host's last command
    now = step_until(core, lambda: core.latest is not None, now)
    assert core.state is State.CONNECTED and core.stats()["bad_echoes"] == 0
    hub.feedback()  # it forgot it (0xFFFFFFFF)
    now = _took(core, now, 0.001)
    hub.feedback(command_seq=585)  # from now on, a number never sent is a fault
    now = step_until(core, lambda: core.state is not State.CONNECTED, now)
    assert core.state is State.FAULT and "never sent" in core.safety.fault_reason
    assert core.stats()["bad_echoes"] == 1


def test_an_echo_going_back_across_a_quiet_links_hello_is_still_caught(raw):
    """After the HELLO of a quiet link (the same session) a hub echoes none, then only commands
    sent since: an echo older than one it gave before the silence is a hub taking an old
    command again, and is said (the driver is in FAULT from the silence), not forgotten."""
    hub, core, now = raw
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    for _ in range(3):
        now += 0.001
        core.step(now)
    sent = commands(hub.receive())
    hub.feedback(command_seq=sent[-1].seq)
    now = _took(core, now, 0.001)
    assert core.state is State.CONNECTED
    now += 1.5 * core.config.safety.feedback_timeout_s
    core.step(now)  # the silence: FAULT, and a HELLO
    (hello,) = [p for p in hub.receive() if isinstance(p, wire.Hello)][-1:]
    hub.ack(hello.session)
    now = step_until(core, lambda: any("confirmed" in t for _, t in core.safety.events), now)
    hub.feedback(command_seq=sent[0].seq)  # older than the echo before the silence
    now = step_until(core, lambda: core.stats()["bad_echoes"] == 1, now)
    assert any(f"went back from command #{sent[-1].seq}" in t for _, t in core.safety.events)


@pytest.mark.parametrize("case", ["never_sent", "backwards"])
def test_an_enabled_hub_whose_echo_is_not_of_the_latest_commands_faults(raw, case):
    """While ENABLED the echo must be a command this driver sent, and must never go back: a
    hub that steps back through older commands applies old setpoints (only a stuck echo was
    caught before, after 150 ms)."""
    hub, core, now = raw
    cmd, now = _enable_and_first_command(hub, core, now)
    hub.feedback(status=wire.STATUS_ENABLED, command_seq=cmd.seq)
    now = step_until(core, lambda: core._enable_confirmed, now)
    sent = [cmd]
    for _ in range(5):
        core.submit_command(np.array(arm.MIN_TENSION) + 5.0, now)
        now += 0.001
        core.step(now)
        sent += [c for c in commands(hub.receive()) if c.flags & wire.FLAG_ENABLE]
        hub.feedback(status=wire.STATUS_ENABLED, command_seq=sent[-1].seq)
    now = _took(core, now, 0.001)
    assert core.state is State.ENABLED, core.safety.fault_reason
    bad = (sent[-1].seq + 3) & 0xFFFFFFFF if case == "never_sent" else sent[1].seq
    hub.feedback(status=wire.STATUS_ENABLED, command_seq=bad)
    now = step_until(core, lambda: core.state is not State.ENABLED, now)
    why = core.safety.fault_reason
    assert core.state is State.FAULT
    assert (
        ("never sent" in why) if case == "never_sent" else (f"went back from command #{sent[-1].seq}" in why)
    )
    assert core.stats()["bad_echoes"] == 1


def test_the_enable_guard_still_works_after_the_command_numbers_wrap(raw):
    """Once the hub has echoed an enabled command, the guard no longer compares sequence numbers:
    after 2**31 commands (25 days at 1 kHz) it would otherwise take every echo for an old one."""
    hub, core, now = raw
    cmd, now = _enable_and_first_command(hub, core, now)
    hub.feedback(status=wire.STATUS_ENABLED, command_seq=cmd.seq)
    now = step_until(core, lambda: core._enable_confirmed, now)
    core._seq = (core._seq + 2**31 + 10) & 0xFFFFFFFF  # 25 days of commands later...
    core._echo_high = (core._seq - 1) & 0xFFFFFFFF  # ... the hub's echo following them all along
    now += 0.001
    core.step(now)
    latest = commands(hub.receive())[-1]
    hub.feedback(status=wire.STATUS_COMMAND_TIMEOUT | wire.STATUS_COMMAND_REJECTED, command_seq=latest.seq)
    now = step_until(core, lambda: core.state is not State.ENABLED, now)
    assert core.state is State.FAULT and "does not apply" in core.safety.fault_reason


def test_a_hub_that_stays_enabled_after_the_disable_faults(raw):
    hub, core, now = raw
    cmd, now = _enable_and_first_command(hub, core, now)
    hub.feedback(status=wire.STATUS_ENABLED, command_seq=cmd.seq)
    now = step_until(core, lambda: core._enable_confirmed, now)
    assert core.enable(False, now) == (True, "disabled")
    now += 0.001
    core.step(now)
    stop = [c for c in commands(hub.receive()) if not c.flags & wire.FLAG_ENABLE][-1]
    hub.feedback(status=wire.STATUS_ENABLED, command_seq=(stop.seq - 1) & 0xFFFFFFFF)  # still on the old one
    now = step_until(core, lambda: core.latest.command_seq != cmd.seq, now)
    assert core.state is State.CONNECTED  # that was right: the stop had not reached the hub yet
    hub.feedback(status=wire.STATUS_ENABLED, command_seq=stop.seq)  # the stop, reported a cycle late
    now = step_until(core, lambda: core.latest.command_seq == stop.seq, now)
    assert core.state is State.CONNECTED  # a hub may report its status one cycle late
    after = [c for c in commands(hub.receive()) if c.seq != stop.seq][-1]
    hub.feedback(status=wire.STATUS_ENABLED, command_seq=after.seq)  # a cycle after the stop: no excuse
    now = step_until(core, lambda: core.state is not State.CONNECTED, now)
    assert core.state is State.FAULT and "does not stop applying setpoints" in core.safety.fault_reason
    assert f"sent after #{stop.seq}, the first without FLAG_ENABLE" in core.safety.fault_reason


def test_an_estop_the_hub_does_not_latch_cannot_be_reset(raw):
    hub, core, now = raw
    seen = []
    core.safety.on_event = lambda t, text: seen.append(text)
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    hub.receive()
    core.estop("operator", now)
    estop = [c for c in commands(hub.receive()) if c.flags & wire.FLAG_ESTOP][0]
    hub.feedback(status=0, command_seq=estop.seq)  # echoed, no STATUS_ESTOP: a cycle late, perhaps
    now = step_until(core, lambda: core.latest.command_seq == estop.seq, now)
    assert not seen and core.reset(now)[0]  # a request, while the hub may still report it
    core.estop("operator again", now)  # (withdraws that request)
    later = [c for c in commands(hub.receive()) if c.seq != estop.seq][-1]
    hub.feedback(status=0, command_seq=later.seq)  # a later e-stop command echoed, still none
    now = step_until(core, lambda: any("does not report its e-stop latched" in t for t in seen), now)
    ok, why = core.reset(now)
    assert not ok and "has not reported it latched" in why and core.state is State.ESTOP
    hub.feedback(status=wire.STATUS_ESTOP, command_seq=estop.seq)  # the hub latches after all
    now = step_until(core, lambda: core._hub_estop_seen, now)
    assert core.reset(now)[0]


def test_a_reset_asked_before_the_hub_latched_waits_for_the_latch(raw):
    """A reset right after the e-stop is a request: FLAG_RESET goes out only once the hub has
    reported the e-stop latched (a RESET within the same hub cycle as the ESTOP would clear a
    latch the hub never reported: a race CI met), and the hub's clear then releases the driver."""
    hub, core, now = raw
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    hub.receive()  # the commands before the e-stop
    core.estop("operator", now)
    ok, why = core.reset(now)  # nothing echoed yet: a request
    assert ok and "waiting for the hub" in why
    for _ in range(3):
        now += 0.001
        core.step(now)
    sent = commands(hub.receive())
    assert sent and all(c.flags == wire.FLAG_ESTOP for c in sent), [c.flags for c in sent]
    hub.feedback(status=wire.STATUS_ESTOP, command_seq=sent[-1].seq)  # latched
    now = step_until(core, lambda: core._hub_estop_seen, now)
    now += 0.001
    core.step(now)
    reset = [c for c in commands(hub.receive()) if c.flags & wire.FLAG_RESET]
    assert reset, "no FLAG_RESET after the hub reported the latch"
    hub.feedback(status=0, command_seq=reset[0].seq)  # cleared
    now = step_until(core, lambda: core.state is State.CONNECTED, now)


def _stamps_never_go_back(hub, core, now, hub_times_ms):
    """Feedback at each of ``hub_times_ms`` in turn, each taken; the states' stamps never go back."""
    stamps = []
    for t_ms in hub_times_ms:
        hub.feedback(hub_time_ns=t_ms * 1_000_000)
        now = step_until(core, lambda t=t_ms: core.latest is not None and core.latest.t == t * 1e-3, now)
        stamps.append(core.latest.stamp)
    assert all(b >= a for a, b in zip(stamps, stamps[1:])), stamps  # noqa: B905
    return now


def test_a_hub_clock_that_steps_back_a_little_gives_no_stamp_back_and_is_said(raw):
    """hub_time_ns must advance; a hub whose clock steps back by less than a restart (50 ms)
    would stamp its next states before the ones already given out (the link has dropped
    reordered feedback by its number, so this is the clock). The states' stamps never go
    back, and the step back is counted and said."""
    hub, core, now = raw
    _stamps_never_go_back(hub, core, now, (200, 201, 202, 190, 191, 203))
    assert core.counters["hub_clock_backsteps"] == 2
    said = [e for _, e in core.safety.events if "the hub's clock went back" in e]
    assert len(said) == 1 and "went back by 12.000 ms" in said[0], said  # once a second


def test_a_hub_clock_that_jumps_within_its_session_is_counted_and_said(raw):
    """A hub clock that glitches 5 s ahead and comes back, or steps back 2 s for good, within
    one session restarted the stamps' mapping silently (no event, no counter): now both are
    counted and said, and the stamps still never go back."""
    hub, core, now = raw
    _stamps_never_go_back(hub, core, now, (200, 201, 5201, 202, 203, 204))
    assert core.stats()["hub_clock_restarts"] == 1
    said = [e for _, e in core.safety.events if "within session" in e]
    assert len(said) == 1 and "went back by 4.999 s" in said[0], said
    assert core.state is State.CONNECTED


def test_the_feedback_age_grows_while_the_cycle_stalls(raw):
    """The diagnostics' feedback age (``stats()``) goes on growing while no cycle runs (its
    thread blocked in a callback or the in-process controller), instead of standing at the
    age the last cycle saw: a stalled driver must not read as one with fresh feedback."""
    hub, core, now = raw
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    fresh = core.stats()["feedback_age_s"]
    assert fresh < 0.05, fresh
    deadline = time.monotonic() + 10.0
    while core.stats()["feedback_age_s"] < fresh + 0.3:  # no step meanwhile
        assert time.monotonic() < deadline, core.stats()["feedback_age_s"]
        time.sleep(0.01)
    core.step(now + 0.001)  # the cycle's clock again (the test's)
    assert core.stats()["feedback_age_s"] < fresh + 0.05


@pytest.mark.parametrize("answered", [False, True], ids=["reset asked", "reset sent, not answered"])
def test_stopping_the_driver_during_an_estop_reset_keeps_the_hub_latched(raw, answered):
    """The driver stops while a reset of the e-stop is asked (or its FLAG_RESET is out but not
    answered): its last command is FLAG_ESTOP, never FLAG_RESET, and the withdrawal is said. A
    reset that went out with the last command would clear the hub's latch with nobody left to
    see it (the driver's last word "estop"; the next driver would find the hub unlatched)."""
    hub, core, now = raw
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    hub.receive()
    core.estop("operator", now)
    now += 0.001
    core.step(now)
    sent = commands(hub.receive())
    hub.feedback(status=wire.STATUS_ESTOP, command_seq=sent[-1].seq)  # latched
    now = step_until(core, lambda: core._hub_estop_seen, now)
    hub.receive()
    ok, why = core.reset(now)
    assert ok, why
    if answered:
        now += 0.001
        core.step(now)
        assert any(c.flags & wire.FLAG_RESET for c in commands(hub.receive()))
    core.stop()
    last = commands(hub.receive(timeout=2.0))
    assert last and last[-1].flags == wire.FLAG_ESTOP, [c.flags for c in last]
    assert not any(c.flags & wire.FLAG_RESET for c in last)
    assert any("reset asked is withdrawn" in e for _, e in core.safety.events), core.safety.events
    assert core.state is State.ESTOP


@pytest.mark.parametrize(
    ("field", "value", "why"),
    [
        (
            "motor_pos",
            -1e4,
            f"muscle length of {arm.MUSCLE_NAMES[2]} is 100.213 m (motor encoder), outside (0, 5] m",
        ),
        (
            "motor_pos",
            1e4,
            f"muscle length of {arm.MUSCLE_NAMES[2]} is -99.7872 m (motor encoder), outside (0, 5] m",
        ),
        ("motor_vel", 1e6, "muscle velocity of"),
        ("joint_vel", 1e4, "joint velocity of"),
    ],
)
def test_absurd_encoder_values_fault_before_the_local_term_uses_them(raw, field, value, why):
    """Encoder values no arm can give (a muscle length past MAX_LENGTH or not positive: the
    motor angle far out either way; a muscle or joint speed past its bound) are a sensor
    fault: FAULT, with the value, before the local term acts on them. The negative length
    had no case: a guard that checked only the upper bound passed."""
    hub, core, now = raw
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    assert core.enable(True, now)[0]
    n = 7 if field == "joint_vel" else 15
    bad = np.zeros(n)
    bad[2] = value
    hub.feedback(**{field: bad})
    now = step_until(core, lambda: core.state is not State.ENABLED, now)
    assert core.state is State.FAULT and why in core.safety.fault_reason, core.safety.fault_reason
    assert not core.reset(now)[0]  # the latest feedback still says so


def _success_rate_core(hub: RawHub, floor: float, window: int = 10) -> DriverCore:
    """An opened core for ``hub`` with ``min_success_rate=floor`` over ``window`` feedbacks."""
    core = DriverCore(
        DriverConfig(
            hub_port=hub.port,
            late_after_s=0.005,
            success_window=window,
            safety=SafetyConfig(min_success_rate=floor),
        )
    )
    core.open()
    return core


def test_a_hub_that_reports_too_few_commands_received_faults_once_the_window_is_full():
    """Feedback flows, but the hub's count of the commands it received stands still (they are
    lost on the way): with min_success_rate set, the driver faults with the rate, once its
    window (success_window feedbacks) is full and not on the first few feedbacks (a guard that
    never fired passed every test)."""
    hub = RawHub()
    window = 10
    core = _success_rate_core(hub, 0.5, window)
    try:
        now = _connect(hub, core, 100.0)
        hub.receive()
        for i in range(window):
            assert core.state is State.CONNECTED, (i, core.safety.fault_reason)
            hub.feedback(commands_received=7)  # the same count in every feedback
            now = _took(core, now, 0.001)  # one command sent a cycle
            hub.receive(until=lambda got: any(isinstance(p, wire.Command) for p in got))
        assert core.state is State.FAULT, core.stats()
        assert core.safety.fault_reason == "command success rate 0.000 below 0.5"
        # a reset starts the window afresh: the old samples do not fault again at once
        assert core.reset(now) == (True, "fault reset")
        for i in range(window):
            assert core.state is State.CONNECTED, (i, core.safety.fault_reason)
            hub.feedback(commands_received=7)
            now = _took(core, now, 0.001)
            hub.receive(until=lambda got: any(isinstance(p, wire.Command) for p in got))
        assert core.state is State.FAULT and "command success rate 0.000" in core.safety.fault_reason
    finally:
        core.close()
        hub.close()


def test_a_hub_that_reports_every_command_received_is_no_success_rate_fault():
    """The same guard against a hub whose count follows the commands it got: no fault over
    several windows at a floor of 0.99 (the rate is the count's growth over the commands sent
    across the window: 1.0 here). Guards against a guard that faults a healthy hub (the
    window's ends mixed up, the comparison turned round), which would stop every run that
    sets min_success_rate."""
    hub = RawHub()
    window = 10
    core = _success_rate_core(hub, 0.99, window)
    try:
        now = _connect(hub, core, 100.0)
        received = len(commands(hub.receive()))
        for _ in range(3 * window):
            hub.feedback(commands_received=received)
            now = _took(core, now, 0.001)
            got = hub.receive(until=lambda got: any(isinstance(p, wire.Command) for p in got))
            received += len(commands(got))
        assert core.state is State.CONNECTED, core.safety.fault_reason
        assert core.success_rate() == 1.0
    finally:
        core.close()
        hub.close()


def test_a_hub_at_another_rate_is_refused_with_the_rates():
    hub = RawHub()
    core = DriverCore(DriverConfig(hub_port=hub.port))
    core.open()
    try:
        core.step(100.0)
        (hello,) = [p for p in hub.receive() if isinstance(p, wire.Hello)]
        hub.ack(hello.session, rate_hz=100)
        step_until(core, lambda: core.state is not State.DISCONNECTED, 100.0)
        assert core.state is State.FAULT
        assert "runs at 100 Hz, the driver is set for rate_hz=1000 Hz" in core.safety.fault_reason
    finally:
        core.close()
        hub.close()


def test_a_hub_without_a_common_protocol_version_is_said_once():
    hub = RawHub()
    core = DriverCore(DriverConfig(hub_port=hub.port, hello_interval_s=0.001))
    seen = []
    core.safety.on_event = lambda t, text: seen.append(text)
    core.open()
    try:
        now = 100.0
        for _ in range(3):
            now += 0.01
            core.step(now)
            (hello,) = [p for p in hub.receive() if isinstance(p, wire.Hello)][-1:]
            hub.ack(hello.session, version=0)
            select.select([core.link.fileno()], [], [], 5.0)
        core.step(now + 0.001)
        assert core.state is State.DISCONNECTED
        said = "hub 'raw hub' shares no protocol version with this driver (speaks [1]; the hub answered"
        assert seen == [said + " none in common)"]
    finally:
        core.close()
        hub.close()


def test_a_hub_that_restarts_its_numbering_in_a_session_is_followed_after_a_hello(raw):
    """Sequence numbers run on within a session; if a hub restarts them anyway, its feedback
    is dropped as out of order until the link is quiet and the hub answers a HELLO. Then one
    numbered anew is taken by its hub time, later than the last one's, and an old feedback
    replayed or delayed past the silence is not (it was taken as the newest state)."""
    hub, core, now = raw
    old = [hub.feedback() for _ in range(5)]  # hub times 0..4 ms
    now = step_until(core, lambda: core.link.stats.rx_valid >= 6, now)
    hub._seq = 0  # the hub starts counting afresh, in the same session (its clock runs on)
    hub.feedback(hub_time_ns=10_000_000)
    now = step_until(core, lambda: core.link.stats.rx_out_of_order >= 1, now)
    quiet = core.config.safety.feedback_timeout_s
    now += 1.5 * quiet
    core.step(now)  # the feedback watchdog FAULTs, and the driver says HELLO again
    (hello,) = [p for p in hub.receive() if isinstance(p, wire.Hello)][-1:]
    hub.ack(hello.session)
    now = step_until(core, lambda: any("confirmed" in t for _, t in core.safety.events), now)
    latest_t, n0, dropped = core.latest.t, core.link.stats.rx_datagrams, core.link.stats.rx_out_of_order
    hub.sock.sendto(old[1], hub.peer)  # an old feedback (hub time 1 ms) arriving late
    now = step_until(core, lambda: core.link.stats.rx_datagrams > n0, now)
    assert core.latest.t == latest_t and core.link.stats.rx_out_of_order == dropped + 1
    before = core.link.stats.rx_valid
    hub.feedback(hub_time_ns=200_000_000)  # numbered 1, after the 4 of the numbering before
    now = step_until(core, lambda: core.link.stats.rx_valid > before, now)
    assert core.latest.t == 0.2
    hub.feedback(hub_time_ns=201_000_000)  # and the numbering goes on from it
    now = step_until(core, lambda: core.latest.t == 0.201, now)
    assert core.reset(now) == (True, "fault reset")


def test_a_hub_that_rebooted_keeping_its_session_id_is_followed_after_a_hello(raw):
    """A hub that rebooted but kept its session id numbers its feedback from 0 again on a clock
    from 0: after the quiet link and its HELLO_ACK, that feedback is taken (the older-hub-time
    guard against a replayed feedback left the driver in FAULT for hours, every feedback
    dropped as out of order until the new numbers passed the old ones)."""
    hub, core, now = raw
    hub._seq = 1_000_000  # 1000 s of feedback at 1 kHz
    for i in range(5):
        hub.feedback(hub_time_ns=(1_000_000 + i) * 1_000_000)
    now = step_until(core, lambda: core.link.stats.rx_valid >= 6, now)
    hub._seq = 0
    now += 1.5 * core.config.safety.feedback_timeout_s
    core.step(now)  # FAULT, and a HELLO
    (hello,) = [p for p in hub.receive() if isinstance(p, wire.Hello)][-1:]
    hub.ack(hello.session)
    now = step_until(core, lambda: any("confirmed" in t for _, t in core.safety.events), now)
    for i in range(1, 6):
        hub.feedback(hub_time_ns=i * 1_000_000)  # the rebooted clock
    now = step_until(core, lambda: core.latest.t == 0.005, now)
    assert core.reset(now) == (True, "fault reset")


def test_commands_sent_outside_the_cycle_reach_on_sent(raw):
    """The e-stop's command (sent at once, from the caller's thread) and the last safe command
    of close() are on /ltdm/tension_applied like every other: on_sent is told of them."""
    hub, core, now = raw
    told = []
    core.on_sent = lambda wall, tensions, flags: told.append(flags)
    core.estop("operator", now)
    assert told == [wire.FLAG_ESTOP]
    (cmd,) = [c for c in commands(hub.receive()) if c.flags & wire.FLAG_ESTOP][-1:]
    core.close()
    assert len(told) == 2 and told[-1] & wire.FLAG_ESTOP  # close() in ESTOP: the e-stop command again


def test_a_hub_clock_that_stands_still_faults(raw):
    """The hub time places each sample (the stamps, the controller's trial index); a hub whose
    clock froze while it goes on sending is broken: FAULT after max_consecutive_lost in a row."""
    hub, core, now = raw
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    assert core.enable(True, now)[0]
    frozen = wire.Feedback(
        hub.session, 0, NO_ECHO, 0, 123_000_000, 0, 0, np.array(arm.MIN_TENSION), np.zeros(15), np.zeros(15),
        np.array(arm.JOINT_MID), np.zeros(7), [0] * 15,
    )  # fmt: skip
    limit = core.config.safety.max_consecutive_lost
    for i in range(limit):  # the first at the frozen time, then limit - 1 repeats: no fault yet
        hub.sock.sendto(replace(frozen, seq=hub._seqno()).encode(), hub.peer)
        now = step_until(core, lambda i=i: core._hub_ns_same == i and core._hub_ns_last == 123_000_000, now)
        assert core.state is State.ENABLED, core.safety.fault_reason
    hub.sock.sendto(replace(frozen, seq=hub._seqno()).encode(), hub.peer)
    now = step_until(core, lambda: core.state is not State.ENABLED, now)
    assert core.state is State.FAULT and "clock stands still" in core.safety.fault_reason
    ok, why = core.reset(now)
    assert not ok and "still stands still" in why
    hub.feedback()  # the clock moves again
    now = step_until(core, lambda: core._hub_ns_same == 0, now)
    assert core.reset(now) == (True, "fault reset")


# ------------------------------------------------------------------ the second driver review


@pytest.fixture
def in_process(frozen_heap):
    """The driver's own loop against the emulator, commanded by an in-process controller that
    blocks while ``hold`` is set (a deadlock, a stuck I/O) until ``release`` is."""
    hub = HubEmulator(None, HubConfig(command_timeout_s=0.05, seed=4)).start()
    core = DriverCore(
        DriverConfig(hub_port=hub.address[1], late_after_s=0.05, safety=SafetyConfig(late_limit=1000))
    )
    hold, release, blocked = threading.Event(), threading.Event(), threading.Event()

    def controller(state):
        if hold.is_set():
            blocked.set()
            release.wait(60.0)
        return np.array(arm.MIN_TENSION) + 20.0, None

    core.controller = controller
    try:
        core.start()
        enable_when_ready(core)
        assert _wait(lambda: core._enable_confirmed), core.stats()
        yield hub, core, hold, release, blocked
    finally:
        release.set()
        core.close()
        hub.stop()


def test_a_hung_in_process_controller_does_not_hold_up_the_estop(in_process):
    """The cycle calls the controller without its lock: an e-stop from another thread (the
    service, the topic) goes out at once, not when (if ever) the controller returns."""
    hub, core, hold, release, blocked = in_process
    hold.set()
    assert blocked.wait(15.0)
    t0 = time.monotonic()
    core.estop("operator")  # returns: nothing holds the lock
    assert not release.is_set() and core.state is State.ESTOP
    assert _wait(lambda: any(r.t > t0 and r.command.flags & wire.FLAG_ESTOP for r in list(hub.received)))
    assert not release.is_set()  # all that while, the controller had not returned


def test_a_hung_in_process_controller_faults_the_driver_while_it_hangs(in_process):
    """The controller watchdog: FAULT, and pretension to the hub, within feedback_timeout_s of
    the call, while the controller still has not returned; nothing enabled after it returns."""
    hub, core, hold, release, blocked = in_process
    hold.set()
    assert blocked.wait(15.0)
    assert _wait(lambda: core.state is State.FAULT), core.stats()
    assert "in-process controller has not returned" in core.safety.fault_reason
    assert "cycle is blocked" in core.safety.fault_reason
    seq_fault = core._seq
    # the hub's latest command is not enabled (the watchdog's pretension), the controller hung
    safe = lambda: hub.received and not hub.received[-1].command.flags & wire.FLAG_ENABLE  # noqa: E731
    assert _wait(safe) and not release.is_set()
    hold.clear()
    release.set()
    n = len(hub.received)
    assert _wait(lambda: len(hub.received) > n + 20)  # the loop lives on
    assert not _enabled_since(hub, seq_fault) and core.state is State.FAULT


def test_a_reset_asked_before_a_hub_restart_does_not_release_the_new_hub(raw):
    """A reset belongs to the e-stop of one session: a hub that restarts before it confirms the
    reset has latched nothing, and its first echo without STATUS_ESTOP releases nothing."""
    hub, core, now = raw
    estop, now = _estopped(hub, core, now)
    hub.feedback(status=wire.STATUS_ESTOP, command_seq=estop.seq)  # latched
    now = step_until(core, lambda: core._hub_estop_seen, now)
    assert core.reset(now)[0]
    now += 0.001
    core.step(now)
    assert any(c.flags & wire.FLAG_RESET for c in commands(hub.receive()))
    hub.session, hub._seq = 0xBEEF0002, 0  # the hub restarts before it answers
    hub.ack(core.session)
    now = step_until(core, lambda: core.link.hub_session == 0xBEEF0002, now)
    now += 0.001
    core.step(now)
    first = commands(hub.receive())[-1]
    assert first.flags == wire.FLAG_ESTOP  # the e-stop again, no reset, to the new session
    hub.feedback(status=0, command_seq=first.seq)  # echoed, not latched
    now = step_until(core, lambda: core.latest is not None and core.latest.command_seq == first.seq, now)
    assert core.state is State.ESTOP
    assert not core.enable(True, now)[0]
    hub.feedback(status=wire.STATUS_ESTOP, command_seq=first.seq)  # the new hub latches
    now = step_until(core, lambda: core._hub_estop_seen, now)
    for _ in range(3):
        now += 0.001
        core.step(now)
    assert not any(c.flags & wire.FLAG_RESET for c in commands(hub.receive()))  # nobody asked it
    assert core.reset(now)[0]
    now += 0.001
    core.step(now)
    reset = [c for c in commands(hub.receive()) if c.flags & wire.FLAG_RESET]
    assert reset
    hub.feedback(status=0, command_seq=reset[0].seq)
    step_until(core, lambda: core.state is State.CONNECTED, now)


def _answered(hub, core, sent, status, until):
    """The hub answers command ``sent[0]`` (``sent`` = (command, clock)) with ``status``; the
    core steps until ``until()``: (the command, the clock)."""
    cmd, now = sent
    hub.feedback(status=status, command_seq=cmd.seq)
    return cmd, step_until(core, until, now)


def _enabled_and_confirmed(hub, core, now):
    sent = _enable_and_first_command(hub, core, now)
    return _answered(hub, core, sent, wire.STATUS_ENABLED, lambda: core._enable_confirmed)


def test_a_hub_whose_echo_stands_still_after_the_disable_faults(raw):
    """A hub stuck on its last command never echoes the stop: the stop is bound in time too."""
    hub, core, now = raw
    cmd, now = _enabled_and_confirmed(hub, core, now)
    assert core.enable(False, now) == (True, "disabled")
    bound = core.config.safety.command_timeout_s + core.config.safety.feedback_timeout_s
    t_stop = now + 0.001
    while now < t_stop + 0.9 * bound:  # the stop still on its way: no fault yet
        hub.feedback(status=wire.STATUS_ENABLED, command_seq=cmd.seq)
        now = _took(core, now)
        assert core.state is State.CONNECTED, core.safety.fault_reason
    hub.feedback(status=wire.STATUS_ENABLED, command_seq=cmd.seq)
    now = step_until(core, lambda: core.state is not State.CONNECTED, now + 0.2 * bound)
    assert core.state is State.FAULT
    assert "still reports itself enabled" in core.safety.fault_reason
    assert f"it echoes #{cmd.seq}" in core.safety.fault_reason


def test_a_hub_stuck_on_one_setpoint_while_enabled_faults(raw):
    """Enabled, and the hub reports itself enabled, but its echo no longer moves while the
    driver sends a command every cycle: it applies an old setpoint, not the controller's."""
    hub, core, now = raw
    cmd, now = _enabled_and_confirmed(hub, core, now)
    bound = core.config.safety.command_timeout_s + core.config.safety.feedback_timeout_s
    t0 = now
    while now < t0 + 0.8 * bound:
        core.submit_command(np.array(arm.MIN_TENSION) + 5.0, now)
        hub.feedback(status=wire.STATUS_ENABLED, command_seq=cmd.seq)
        now = _took(core, now)
        assert core.state is State.ENABLED, core.safety.fault_reason
    while core.state is State.ENABLED and now < t0 + 3 * bound:
        core.submit_command(np.array(arm.MIN_TENSION) + 5.0, now)
        hub.feedback(status=wire.STATUS_ENABLED, command_seq=cmd.seq)
        now = _took(core, now)
    assert core.state is State.FAULT
    assert f"has echoed command #{cmd.seq}" in core.safety.fault_reason
    assert "does not take the driver's commands" in core.safety.fault_reason


def test_a_hub_clock_that_froze_during_an_estop_is_caught_after_the_reset(raw):
    """The count of feedbacks at one hub time passes the limit while e-stopped: after the reset
    the arm cannot be enabled on those frozen samples, and the next one faults."""
    hub, core, now = raw
    estop, now = _estopped(hub, core, now)
    limit = core.config.safety.max_consecutive_lost

    def frozen(status, echo):
        fb = wire.Feedback(
            hub.session, hub._seqno(), echo, status, 123_000_000, 0, 0, np.array(arm.MIN_TENSION),
            np.zeros(15), np.zeros(15), np.array(arm.JOINT_MID), np.zeros(7), [0] * 15,
        )  # fmt: skip
        hub.sock.sendto(fb.encode(), hub.peer)

    for i in range(limit + 10):
        frozen(wire.STATUS_ESTOP, estop.seq)
        now = step_until(core, lambda i=i: core._hub_ns_same == i, now)
    assert core.state is State.ESTOP and core.reset(now)[0]
    now += 0.001
    core.step(now)
    reset = [c for c in commands(hub.receive()) if c.flags & wire.FLAG_RESET][-1]
    frozen(0, reset.seq)  # the hub clears its e-stop, its clock still frozen
    now = step_until(core, lambda: core.state is not State.ESTOP, now)
    ok, why = core.enable(True, now)
    assert not ok and "clock still stands still" in why, why
    frozen(0, reset.seq)
    now = step_until(core, lambda: core.state is State.FAULT, now)
    assert "clock stands still" in core.safety.fault_reason


def test_the_enable_refuses_what_a_fault_reset_refuses(raw):
    """A hub that reports a fault (or a sensor out of range) in CONNECTED faults the driver;
    enable() checks the same causes, so no enable slips in before that feedback is read."""
    hub, core, now = raw
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    tension = np.array(arm.MIN_TENSION)
    tension[2] = 1e6
    hub.feedback(tension=tension)
    select.select([core.link.fileno()], [], [], 10.0)
    core.latest = replace(core.latest, tension=tension)  # as if read, its guards not yet run
    ok, why = core.enable(True, now)
    assert not ok and why.startswith("cannot enable: measured tension of") and arm.MUSCLE_NAMES[2] in why


def test_a_command_is_checked_as_it_is_kept():
    """validate_tensions converts once and checks that copy: a caller's buffer that changes
    between the check and the copy (another thread) cannot slip a NaN past it."""
    from ltdm_driver.safety import CommandError, validate_tensions

    class Changing:  # a different array at every conversion, as a buffer rewritten meanwhile
        def __init__(self):
            self.n = 0

        def __array__(self, dtype=None, copy=None):
            self.n += 1
            x = np.array(arm.MIN_TENSION) + 1.0
            if self.n > 1:
                x[0] = np.nan
            return x.astype(dtype or float)

    t = validate_tensions(Changing())
    assert np.isfinite(t).all() and not t.flags.writeable
    src = np.array(arm.MIN_TENSION) + 1.0
    t = validate_tensions(src)
    src[0] = np.nan
    assert np.isfinite(t).all()
    with pytest.raises(CommandError, match="not numeric"):
        validate_tensions(["a"] * 15)


def test_timeouts_too_short_for_the_rate_are_refused_with_it():
    """One lost feedback is 2.5 periods of silence: a feedback timeout under 3 periods would
    fault on it (max_consecutive_lost meaningless); a command timeout under 2 would make every
    command stale before the next."""
    from ltdm_driver.core import DriverConfigError

    def config(**safety):
        return DriverConfig(rate_hz=100.0, late_after_s=0.05, safety=SafetyConfig(**safety))

    with pytest.raises(
        DriverConfigError, match=r"feedback_timeout_s=0.025: shorter than 3 periods at rate_hz=100"
    ):
        config(feedback_timeout_s=0.025)
    with pytest.raises(DriverConfigError, match=r"command_timeout_s=0.01: .*every command would be stale"):
        config(command_timeout_s=0.01)
    config(command_timeout_s=0.02, feedback_timeout_s=0.03)


def test_refused_in_process_commands_are_said_once_a_second_with_the_count(raw):
    """A controller that emits NaN at every cycle: each refusal counted, said at most once a
    second (through the owner's logger, in the cycle), with how many were not said."""
    hub, core, now = raw
    said = []
    core.safety.on_event = lambda t, text: said.append(text)
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    bad = np.array(arm.MIN_TENSION)
    bad[1] = np.nan
    core.controller = lambda state: (bad, None)
    n0 = core.counters["commands_rejected"]
    for _ in range(150):  # 1.5 s of hub cycles, 10 ms apart
        hub.feedback()
        now = _took(core, now)
    refused = [t for t in said if "in-process controller's command refused" in t]
    assert core.counters["commands_rejected"] - n0 >= 150
    assert len(refused) == 2, refused
    assert "is not finite" in refused[0] and "more refused since the last said" in refused[1]


def test_no_command_takes_the_number_the_hub_echoes_for_none(raw):
    hub, core, now = raw
    hub.receive()
    core._seq = NO_ECHO - 1
    for _ in range(2):
        now += 0.001
        core.step(now)
    seqs = [c.seq for c in commands(hub.receive(until=lambda got: len(commands(got)) >= 2))]
    assert seqs[:2] == [NO_ECHO - 1, 0]


def test_no_second_loop_beside_one_whose_controller_never_returned(in_process):
    """stop() gives up waiting for a loop blocked in its controller (and sends the safe
    command); start() then refuses, until that loop has ended, to run a second beside it."""
    from ltdm_driver import DriverError

    hub, core, hold, release, blocked = in_process
    hold.set()
    assert blocked.wait(15.0)
    core._join_timeout = 0.2
    core.stop()
    assert core._stale_thread is not None and core._stale_thread.is_alive()
    with pytest.raises(DriverError, match="previous cycle thread has not ended"):
        core.start()
    hold.clear()
    release.set()
    core._stale_thread.join(15.0)
    core.start()  # that loop is gone: one loop again
    assert _wait(lambda: core.latest is not None and core.counters["cycles"] > 10)


def test_a_command_of_a_controller_detached_while_it_ran_is_dropped(raw):
    hub, core, now = raw
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    n = core.counters["commands_submitted"]

    def detaching(state):
        core.controller = None  # as the node's destroy does, from another thread, meanwhile
        return np.array(arm.MIN_TENSION) + 7.0, None

    core.controller = detaching
    hub.feedback()
    _took(core, now)
    assert core.controller is None and core.counters["commands_submitted"] == n


# --- a second driver review (the e-stop's and the reset's time bounds, a disobedient hub's
# reset, the slew limit at enable, a repeated HELLO_ACK) ------------------------------------------


def _bound(core: DriverCore) -> float:
    """The time a hub has to obey (s): command_timeout_s + feedback_timeout_s."""
    return core.config.safety.command_timeout_s + core.config.safety.feedback_timeout_s


def _latched(hub, core, now):
    """E-stopped, and the hub has reported the latch: (the first FLAG_ESTOP command, the clock)."""
    return _answered(hub, core, _estopped(hub, core, now), wire.STATUS_ESTOP, lambda: core._hub_estop_seen)


def test_a_reset_the_hub_never_answers_is_refused_and_not_carried_out_later(raw):
    """A hub stuck on its last command never echoes the RESET: the reset is bound in time as
    every other order is (it went on being sent, and the hub's first later answer released
    the driver, seconds after anyone asked)."""
    hub, core, now = raw
    estop, now = _latched(hub, core, now)
    assert core.reset(now)[0] and core.reset_pending
    t_reset = now
    while core.reset_pending:
        hub.feedback(status=wire.STATUS_ESTOP, command_seq=estop.seq)  # still on the e-stop command
        now = _took(core, now)
        assert now < t_reset + 1.0
    events = [t for _, t in core.safety.events]
    assert "e-stop reset refused: the hub has not answered the reset" in events[-1], events[-1]
    assert f"(it echoes #{estop.seq})" in events[-1] and now - t_reset > _bound(core)
    now += 0.001
    core.step(now)
    later = commands(hub.receive())[-1]
    assert later.flags == wire.FLAG_ESTOP  # the e-stop again
    hub.feedback(status=0, command_seq=later.seq)  # the hub takes commands again, latch cleared
    now = _took(core, now)
    assert core.state is State.ESTOP  # nobody asked for a reset now
    assert not any(c.flags & wire.FLAG_RESET for c in commands(hub.receive()))


def test_a_reset_asked_before_a_hub_showed_it_does_not_latch_is_withdrawn(raw):
    """A reset asked right after the e-stop waits for the latch; once the hub has shown that
    it does not latch, the request is withdrawn: a latch much later (its own button) must not
    be released by it."""
    hub, core, now = raw
    estop, now = _estopped(hub, core, now)
    assert core.reset(now)[0]  # a request: the hub has reported nothing yet
    later = [c for c in commands(hub.receive(until=lambda got: commands(got))) if c.seq != estop.seq]
    if not later:
        now += 0.001
        core.step(now)
        later = commands(hub.receive())
    hub.feedback(status=0, command_seq=later[-1].seq)  # an e-stop command echoed, no latch
    now = step_until(core, lambda: not core.reset_pending, now)
    said = core.safety.events[-1][1]
    assert "does not report its e-stop latched" in said and "the reset asked is withdrawn" in said
    assert not core.reset(now)[0]
    hub.feedback(status=wire.STATUS_ESTOP, command_seq=later[-1].seq)  # much later: the button
    now = step_until(core, lambda: core._hub_estop_seen, now + 20.0)
    for _ in range(3):
        now += 0.001
        core.step(now)
    assert all(c.flags == wire.FLAG_ESTOP for c in commands(hub.receive()))
    assert core.state is State.ESTOP


def test_an_estop_the_hub_never_confirms_is_said_after_the_time_to_obey(raw):
    """A hub that goes on echoing a command from before the e-stop never shows whether it
    latched: after the time to obey that is said, and no reset is taken until it latches."""
    hub, core, now = raw
    hub.feedback()
    now = step_until(core, lambda: core.latest is not None, now)
    before = commands(hub.receive())[-1]
    core.estop("operator", now)
    t0 = now
    while not any("has not reported its e-stop latched" in t for _, t in core.safety.events):
        hub.feedback(status=0, command_seq=before.seq)
        now = _took(core, now)
        assert now < t0 + 1.0
    said = core.safety.events[-1][1]
    assert f"(FLAG_ESTOP; it echoes #{before.seq})" in said and now - t0 > _bound(core), said
    ok, why = core.reset(now)
    assert not ok and "has not reported it latched" in why
    hub.feedback(status=wire.STATUS_ESTOP, command_seq=before.seq)  # it latches after all
    now = step_until(core, lambda: core._hub_estop_seen, now)
    assert core.reset(now)[0]


def test_a_fault_reset_and_an_enable_are_refused_while_the_hub_stays_enabled_unasked(raw):
    """A hub that reports itself enabled on commands without FLAG_ENABLE faults the driver;
    the reset was taken at once (the next feedback faulted again, and an enable straight after
    the reset drove that hub, the check then off)."""
    hub, core, now = raw
    cmd, now = _enabled_and_confirmed(hub, core, now)
    assert core.enable(False, now)[0]
    stop = None
    while core.state is not State.FAULT:
        now += 0.001
        core.step(now)
        stop = commands(hub.receive())[-1]
        hub.feedback(status=wire.STATUS_ENABLED, command_seq=stop.seq)
        now = _took(core, now)
    assert "does not stop applying setpoints" in core.safety.fault_reason
    ok, why = core.reset(now)
    assert not ok and "still reports itself enabled" in why and core.state is State.FAULT
    ok, why = core.enable(True, now)
    assert not ok and core.state is State.FAULT
    now += 0.001
    core.step(now)
    assert not any(c.flags & wire.FLAG_ENABLE for c in commands(hub.receive()))
    hub.feedback(status=0, command_seq=stop.seq)  # it stops after all
    now = _took(core, now)
    assert core.reset(now) == (True, "fault reset")


def test_the_first_enabled_command_ramps_from_what_the_hub_was_told():
    """The slew limit bounds the setpoint on the wire from the pretension on: it started from
    the measured tension, so sensors reading 180 N let the first enabled command jump 178 N."""
    hub = RawHub()
    safety = SafetyConfig(slew_limit=100.0)
    core = DriverCore(DriverConfig(hub_port=hub.port, late_after_s=0.005, safety=safety))
    core.open()
    try:
        now = 100.0
        now = _connect(hub, core, now)
        hub.feedback(tension=np.full(15, 180.0))
        now = step_until(core, lambda: core.latest is not None, now)
        before = commands(hub.receive())[-1]
        np.testing.assert_array_equal(before.tensions, arm.MIN_TENSION)
        assert core.enable(True, now)[0]
        core.submit_command(np.full(15, 180.0), now)
        now += 0.001
        core.step(now)
        (first,) = [c for c in commands(hub.receive()) if c.flags & wire.FLAG_ENABLE]
        np.testing.assert_allclose(first.tensions, np.array(arm.MIN_TENSION) + 100.0 * 0.001, atol=1e-9)
        assert core.counters["commands_slew_limited"] == 1
    finally:
        core.close()
        hub.close()


def test_a_repeated_hello_ack_of_a_live_link_keeps_the_duplicate_filter(raw):
    """The hub answers every HELLO, and the network may duplicate an ack: while feedback flows
    a repeat must not restart the numbering, or an old feedback's copy arriving after it is
    taken for new (the state goes back in time, and the next one counts as a loss)."""
    hub, core, now = raw
    ack = hub.ack(core.session)  # a repeat of the session's ack (the first one opened it)
    old = []
    for _ in range(3):
        old.append(hub.feedback())
        now = _took(core, now, 0.001)
    st = core.link.stats
    latest_t, lost, n0 = core.latest.t, st.lost, st.rx_datagrams
    dropped = st.rx_duplicate + st.rx_out_of_order
    hub.sock.sendto(ack, hub.peer)  # the same HELLO_ACK again, taken in a cycle of its own
    now = step_until(core, lambda: st.rx_datagrams >= n0 + 1, now)
    hub.sock.sendto(old[0], hub.peer)  # then a copy of an old feedback
    now = step_until(core, lambda: st.rx_datagrams >= n0 + 2, now)
    assert core.latest.t == latest_t and st.rx_duplicate + st.rx_out_of_order == dropped + 1
    hub.feedback()
    now = _took(core, now, 0.001)
    assert core.latest.t > latest_t and core.link.stats.lost == lost and core.state is State.CONNECTED
