"""Driver core against the hub emulator on the real ArmPlant, over real UDP on loopback.

What the hub received is checked at the hub (``hub.received``): no invalid or
stale command is ever sent. Set LTDM_LONG_RUN=60 for the 60 s clean run.
"""

from __future__ import annotations

import os
import random
import socket
import threading
import time

import numpy as np
import pytest
from conftest import enable_when_ready, reset_estop_when_ready, wait_for
from ltdm_driver.core import DriverConfig, DriverCore
from ltdm_driver.safety import SafetyConfig, State
from ltdm_sim.hub_emulator import HubConfig, HubEmulator

from ltdm_msgs_py import arm, wire

LONG_RUN_S = float(os.environ.get("LTDM_LONG_RUN", "10"))
FEEDBACK_TIMEOUT = 0.25
COMMAND_TIMEOUT = 0.1


class Commander:
    """A controller stand-in: submits a slowly varying valid command at ~500 Hz in a thread."""

    def __init__(self, core):
        self.core = core
        self.active = threading.Event()
        self.active.set()
        self.idle = threading.Event()  # set by the thread once it saw ``active`` clear
        self._stop = threading.Event()
        self.last_submit = -np.inf
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def tensions(self, t):
        return np.array(arm.MIN_TENSION) + 3.0 + 2.0 * np.sin(2 * np.pi * 0.5 * t + np.arange(15))

    def _run(self):
        while not self._stop.is_set():
            if self.active.is_set():
                self.core.submit_command(self.tensions(time.monotonic()))
                self.last_submit = time.monotonic()
            else:
                self.idle.set()
            self._stop.wait(0.002)

    def pause(self):
        """Stop submitting; return once a submit under way when asked has finished."""
        self.idle.clear()
        self.active.clear()
        assert self.idle.wait(30.0), "the commander thread did not pause"

    def stop(self):
        self._stop.set()
        self.thread.join(5)


@pytest.fixture
def rig(frozen_heap):
    # the hub's command time-out well above a loaded VM's stalls: a hub that faults for a
    # silence of the driver's is another test's (test_driver_faults)
    hub = HubEmulator(None, HubConfig(command_timeout_s=0.3, seed=11)).start()
    core = DriverCore(
        DriverConfig(
            hub_port=hub.address[1],
            late_after_s=0.02,
            safety=SafetyConfig(
                command_timeout_s=COMMAND_TIMEOUT,
                feedback_timeout_s=FEEDBACK_TIMEOUT,
                late_limit=500,
                late_window=1000,
            ),
        )
    )
    states = []
    core.on_state = states.append
    core.start()
    cmdr = Commander(core)
    try:
        # Set-up is not under test (a fault before the arm is enabled is reset and the enable
        # asked again); the tests' own faults are asserted in the tests.
        enable_when_ready(core)
        yield hub, core, cmdr, states
    finally:
        cmdr.stop()
        core.close()
        hub.stop()


def check_hub_log(hub, core):
    """Every command that reached the hub: in range, finite, in order, of the driver's session."""
    got = list(hub.received)
    assert got, "the hub received nothing"
    seqs = [r.command.seq for r in got if r.command.session == core.session]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), "commands out of order or repeated"
    for r in got:
        t = r.command.tensions
        assert (t >= arm.MIN_TENSION).all() and (t <= arm.MAX_TENSION).all()
        assert r.reason in ("", "foreign session"), r.reason
    return got


def test_clean_run_at_1khz_without_loss(rig):
    hub, core, cmdr, states = rig
    start = core.stats()
    fed0 = hub.counters.tx_feedback
    t0 = time.monotonic()
    while time.monotonic() - t0 < LONG_RUN_S:
        assert core.state is State.ENABLED, (core.stats().get("fault_reason"), core.stats())
        time.sleep(0.05)
    s = core.stats()
    sent = s["tx_commands"] - start["tx_commands"]
    fed = hub.counters.tx_feedback - fed0
    # the command stream followed the hub's cycle: about one command per feedback (a ratio of
    # the same run, not a wall-clock rate: on a starved VM both slow down; at 78 % steal the
    # driver's cycle took ~0.9 ms and answered 70 % of the feedbacks, some two at once; the bound
    # leaves room for a VM twice as starved)
    assert fed > 1000 and sent >= 0.3 * fed, (sent, fed, s)  # enough for the statistics below
    # counted from the start of the run: the rig's set-up (its one full garbage collection, with
    # the link already streaming) is not under test, and a full suite's heap makes it long
    for key in ("lost", "rx_corrupt", "rx_duplicate", "rx_out_of_order", "rx_foreign_source", "hub_restarts"):
        assert s[key] - start[key] == 0, (key, s)
    assert s["success_rate"] > 0.99, s
    assert s["rtt_samples"] > 1000 and 0 < s["rtt_p50"] <= s["rtt_p99"] <= s["rtt_max"]
    got = check_hub_log(hub, core)
    assert hub.counters.rx_invalid == 0 and hub.counters.commands_stale == 0
    # every command the driver sent arrived (loopback, no loss), apart from the few in flight
    assert hub.counters.commands_accepted >= s["tx_commands"] - 5
    enabled = [r for r in got if r.command.flags & wire.FLAG_ENABLE]
    assert len(enabled) > 0.9 * sent
    # the arm moved under the commanded (non-pretension) tensions and the states are SI arrays
    last = states[-1]
    assert last.q.shape == (7,) and last.muscle_length.shape == (15,)
    assert np.all(np.abs(last.tension - arm.MIN_TENSION) > 0.5)
    np.testing.assert_allclose(last.muscle_length, hub.measurement.muscle_length, atol=0.05)


def test_lossy_link_never_passes_bad_packets(rig):
    hub, core, cmdr, states = rig
    hub.set_faults(
        drop=0.2, duplicate=0.05, reorder=0.05, delay=0.01, delay_s=0.015, corrupt=0.05, spoof=0.05
    )
    before = core.stats()
    assert wait_for(lambda: core.stats()["lost"] - before["lost"] > 300, timeout=30)
    hub.clear_faults()
    s = core.stats()
    assert core.state is State.ENABLED, s  # 20 % loss is survivable
    for key in ("rx_corrupt", "rx_duplicate", "rx_out_of_order", "rx_foreign_source"):
        assert s[key] > before[key], key
    assert all(st.tension.max() < 900.0 for st in states), "a spoofed feedback got through"
    assert s["success_rate"] > 0.95
    check_hub_log(hub, core)


def test_hub_silent_faults_within_timeout_then_recovers_on_reset(rig):
    hub, core, cmdr, states = rig
    fed = []  # when each valid feedback reached the driver's state callback (its watchdog restarts)
    core.on_state = lambda st: (states.append(st), fed.append(time.monotonic()))
    assert wait_for(lambda: len(fed) > 10)
    t_silent = time.monotonic()
    hub.set_faults(silent=True)
    assert wait_for(lambda: core.state is State.FAULT)
    tr = core.safety.log[-1]
    assert tr.new is State.FAULT and "no valid feedback" in tr.reason
    # Not before the timeout after the last valid feedback (which, on a loaded machine, may
    # have come well before the silence began), and promptly after the silence.
    last_fed = max(t for t in fed if t <= tr.t)
    # (slack: ``fed`` is stamped in the callback, after the cycle's own time of that feedback)
    assert tr.t - last_fed >= FEEDBACK_TIMEOUT - 0.05, (tr.t - last_fed, tr.t - t_silent)
    assert tr.t - t_silent <= FEEDBACK_TIMEOUT + 1.0
    # after the fault no enabled command reaches the hub
    n = len(hub.received)
    assert wait_for(lambda: len(hub.received) > n + 50)
    later = [r for r in list(hub.received) if r.t > tr.t + 0.05]
    assert later and not any(r.command.flags & wire.FLAG_ENABLE for r in later)
    assert all(np.array_equal(r.command.tensions, arm.MIN_TENSION) for r in later)
    ok, msg = core.reset()
    assert not ok and "persists" in msg
    hub.set_faults(silent=False)
    assert wait_for(lambda: core.reset()[0]), core.stats()
    assert core.state is State.CONNECTED
    assert core.enable(True)[0]
    assert wait_for(lambda: hub.applied[-1][1][0] != arm.MIN_TENSION[0])


def test_command_watchdog_holds_pretension(rig):
    hub, core, cmdr, states = rig
    assert wait_for(lambda: hub.counters.commands_accepted > 100)
    cmdr.pause()
    last = cmdr.last_submit  # final: a submit in progress when we paused has finished
    assert wait_for(lambda: core.stats()["command_stale"])
    assert core.state is State.ENABLED
    n = len(hub.received)
    assert wait_for(lambda: len(hub.received) > n + 50)
    # no controller setpoint is sent once it is older than the timeout (slack: a cycle, and
    # a stall of a loaded machine between the staleness check and the send stamp)
    for r in list(hub.received):
        if not np.array_equal(r.command.tensions, arm.MIN_TENSION):
            assert r.command.host_time_ns * 1e-9 <= last + COMMAND_TIMEOUT + 0.02
    cmdr.active.set()
    assert wait_for(lambda: not core.stats()["command_stale"])


def _last(hub):
    """The hub's latest received command, or None before the first (no IndexError in a wait)."""
    received = hub.received
    return received[-1] if received else None


def test_estop_latches_and_resets(rig):
    hub, core, cmdr, states = rig
    core.estop("test e-stop")
    assert core.state is State.ESTOP
    assert wait_for(
        lambda: hub.measurement is not None and _last(hub) and _last(hub).command.flags & wire.FLAG_ESTOP
    )
    assert wait_for(lambda: core.latest.hub_status & wire.STATUS_ESTOP)
    assert core.enable(True)[0] is False
    reset_estop_when_ready(core)
    # the hub's own button
    hub.press_estop()
    assert wait_for(lambda: core.state is State.ESTOP)
    assert "hub reports e-stop" in core.safety.fault_reason

    def pressed():  # refusals for a latch still active (the helper above may have said others)
        return sum("refused: the hub's e-stop is still active" in e for _, e in core.safety.events)

    before = pressed()
    core.reset()
    assert wait_for(lambda: pressed() > before)
    assert core.state is State.ESTOP
    hub.release_estop()
    reset_estop_when_ready(core)


def test_hub_faults_and_restart(rig):
    hub, core, cmdr, states = rig
    hub.set_faults(status_bits=wire.STATUS_OVERTEMP)
    assert wait_for(lambda: core.state is State.FAULT)
    assert "overtemp" in core.safety.fault_reason
    assert not core.reset()[0]
    hub.clear_faults()
    assert wait_for(lambda: core.reset()[0])
    # a status bit protocol version 1 does not define: another dialect than the hub says (it was
    # ignored); the reset is refused while the hub still sets it
    hub.set_faults(status_bits=1 << 12)
    assert wait_for(lambda: core.state is State.FAULT)
    assert "hub status bits undefined in protocol version 1: bit12" in core.safety.fault_reason
    assert not core.reset()[0]
    hub.clear_faults()
    assert wait_for(lambda: core.reset()[0])
    faults = [0] * 15
    faults[7] = wire.CH_ENCODER
    core.enable(True)
    hub.set_faults(channel_faults=faults)
    assert wait_for(lambda: core.state is State.FAULT)
    assert "elbow_flexor: encoder" in core.safety.fault_reason
    hub.clear_faults()
    assert wait_for(lambda: core.reset()[0])
    old = core.link.hub_session
    hub.restart()
    assert wait_for(lambda: core.state is State.FAULT)
    assert "hub restarted" in core.safety.fault_reason
    assert wait_for(lambda: core.link.hub_session not in (None, old))
    assert wait_for(lambda: core.reset()[0])
    assert core.enable(True)[0]
    assert wait_for(lambda: _last(hub) and _last(hub).accepted and _last(hub).command.session == core.session)


def test_consecutive_loss_faults():
    hub = HubEmulator(None, HubConfig(seed=3)).start()
    core = DriverCore(
        DriverConfig(
            hub_port=hub.address[1], safety=SafetyConfig(feedback_timeout_s=2.0, max_consecutive_lost=20)
        )
    ).start()
    try:
        # CONNECTED comes with the HELLO_ACK, before the first feedback: a gap is only seen
        # against a feedback received before it
        assert wait_for(lambda: core.state is State.CONNECTED and core.latest is not None)
        seq0 = hub._fb_seq
        hub.set_faults(drop=1.0)
        assert wait_for(lambda: hub._fb_seq > seq0 + 60)
        hub.clear_faults()
        assert wait_for(lambda: core.state is State.FAULT)
        assert "consecutive feedback packets lost" in core.safety.fault_reason
    finally:
        core.close()
        hub.stop()


def test_link_fuzz_from_hub_and_strangers(rig):
    """Corrupted datagrams from the hub's address and random ones from elsewhere: none passes."""
    hub, core, cmdr, states = rig
    before = core.stats()
    hub.set_faults(corrupt=0.5)
    rng = random.Random(5)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target = core.link.local_address
    arrays = [np.full(n, 999.0) for n in (15, 15, 15, 7, 7)]
    forged = wire.Feedback(core.link.hub_session or 1, 10**6, 0, 0, 0, 0, 0, *arrays, [0] * 15).encode()
    try:
        for k in range(3000):
            data = rng.randbytes(rng.randrange(1, 600)) if k % 2 else forged
            stranger.sendto(data, target)
            if k % 200 == 0:
                time.sleep(0.005)  # pace the burst so the socket buffer is not the thing tested
        assert wait_for(lambda: hub.counters.tx_corrupted > 1000)
    finally:
        stranger.close()
        hub.clear_faults()
    s = core.stats()
    assert s["rx_foreign_source"] - before["rx_foreign_source"] >= 2500
    assert s["rx_corrupt"] - before["rx_corrupt"] >= 0.9 * hub.counters.tx_corrupted - 50
    assert core.state is State.ENABLED, s
    assert all(st.tension.max() < 900.0 for st in states)
    check_hub_log(hub, core)


@pytest.mark.parametrize("bad", ["out_of_range", "not_finite"])
def test_the_last_line_of_defence_before_the_wire(rig, monkeypatch, bad):
    """The tensions the cycle computed (``command.apply`` of the setpoint, its local term, the
    slew limit) are never trusted: an upstream bug that made them 2x the cable limit reaches the
    hub clipped to the limits, one that made them NaN faults the driver with the reason and the
    pretension goes out instead. Injected into the driver's own ``command`` module only (the
    hub emulator's plant uses the real one)."""
    import types

    import ltdm_driver.core as core_module

    hub, core, cmdr, states = rig
    assert wait_for(lambda: hub.counters.commands_accepted > 50)
    value = 2.0 * np.asarray(arm.MAX_TENSION) if bad == "out_of_range" else np.full(15, np.nan)
    broken = types.SimpleNamespace(**vars(core_module.command))
    broken.apply = lambda *args: value.copy()
    monkeypatch.setattr(core_module, "command", broken)
    with core._lock:  # a cycle computes and sends under it: every later command is a broken one
        seq = core._seq
    if bad == "out_of_range":
        assert wait_for(lambda: sum(r.command.seq > seq for r in list(hub.received)) > 50)
        after = [r.command for r in list(hub.received) if r.command.seq > seq]
        assert all(c.flags & wire.FLAG_ENABLE for c in after)  # still enabled: a clip, no fault
        assert all(np.array_equal(c.tensions, arm.MAX_TENSION) for c in after)
        assert core.state is State.ENABLED
    else:
        assert wait_for(lambda: core.state is State.FAULT)
        assert "driver cycle failed: WireError" in core.safety.fault_reason
        assert "is not finite" in core.safety.fault_reason, core.safety.fault_reason
        assert wait_for(lambda: sum(r.command.seq > seq for r in list(hub.received)) > 20)
        after = [r.command for r in list(hub.received) if r.command.seq > seq]
        assert all(np.array_equal(c.tensions, arm.MIN_TENSION) for c in after)
        assert not any(c.flags & wire.FLAG_ENABLE for c in after)
    check_hub_log(hub, core)


def test_an_oversized_datagram_from_the_hub_is_dropped_with_its_real_length():
    """A datagram longer than the old 4096-byte receive buffer was cut at 4096 and reported as
    "oversized datagram of 4096 bytes": the real length is said now."""
    from ltdm_driver.link import UdpLink

    fake_hub = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fake_hub.bind(("127.0.0.1", 0))
    link = UdpLink("127.0.0.1", fake_hub.getsockname()[1])
    link.open()
    try:
        arrays = [np.zeros(n) for n in (15, 15, 15, 7, 7)]
        good = wire.Feedback(7, 1, 0, 0, 0, 0, 0, *arrays, [0] * 15).encode()
        fake_hub.sendto(good + bytes(5000 - len(good)), link.local_address)
        assert wait_for(lambda: link.receive(time.monotonic()) is not None and link.stats.rx_corrupt == 1)
        assert "oversized datagram of 5000 bytes" in link.stats.last_error, link.stats.last_error
    finally:
        link.close()
        fake_hub.close()
