"""The hub emulator over real UDP on loopback: protocol behaviour and fault injection.

These unit tests use a tiny stand-in plant (defined here, test-only) so that
the applied tensions are visible and the tests stay fast; the end-to-end tests
in test_driver_*.py run the emulator on the real ArmPlant.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import wait_for
from ltdm_msgs_py.errors import WireError
from ltdm_sim.hub_emulator import HubConfig, HubEmulator, HubError, HubFaults, emulator_plant

from ltdm_msgs_py import arm, wire

TIMEOUT = 10.0


@dataclass(frozen=True)
class _M:
    t: float
    q: np.ndarray
    qd: np.ndarray
    muscle_length: np.ndarray
    muscle_velocity: np.ndarray
    tension: np.ndarray
    ee_pos: np.ndarray


class StandInPlant:
    """Test-only plant: measured tension = applied tension, joints still."""

    def __init__(self, dt=0.001):
        self.dt = dt
        self.t = 0.0
        self.q = np.zeros(7)
        self.applied = []

    def _m(self, tension):
        return _M(
            self.t,
            self.q.copy(),
            np.zeros(7),
            np.array(arm.MUSCLE_LENGTH_AT_ZERO),
            np.zeros(15),
            np.array(tension, float),
            np.zeros(3),
        )

    def reset(self, q0):
        self.t = 0.0
        self.q = np.array(q0, float)
        return self._m(arm.MIN_TENSION)

    def step(self, tension):
        self.t += self.dt
        self.applied.append(np.array(tension))
        return self._m(tension)


class Client:
    """A raw UDP client speaking the wire format (what the driver does, minimally)."""

    def __init__(self, hub):
        self.hub_addr = hub.address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.session = 4242
        self.seq = 0

    def send(self, pkt):
        self.sock.sendto(pkt.encode(), self.hub_addr)

    def hello(self, vmin=1, vmax=1):
        self.send(wire.Hello(self.session, self._seq(), 0, vmin, vmax))
        return self.wait(lambda p, _a: isinstance(p, wire.HelloAck))

    def command(self, tensions, flags=wire.FLAG_ENABLE, seq=None, session=None):
        self.send(
            wire.Command(
                self.session if session is None else session,
                self._seq() if seq is None else seq,
                0,
                flags,
                np.broadcast_to(np.asarray(tensions, float), (15,)),
            )
        )

    def _seq(self):
        self.seq += 1
        return self.seq

    def recv(self):
        """(packet or WireError, source address) or None on time-out."""
        try:
            data, addr = self.sock.recvfrom(4096)
        except TimeoutError:
            return None
        try:
            return wire.decode(data), addr
        except WireError as exc:
            return exc, addr

    def wait(self, pred, timeout=TIMEOUT):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = self.recv()
            if got is not None and pred(*got):
                return got[0]
        raise AssertionError("condition not met before the time-out")

    def collect(self, n, timeout=TIMEOUT):
        out = []
        deadline = time.monotonic() + timeout
        while len(out) < n and time.monotonic() < deadline:
            got = self.recv()
            if got is not None:
                out.append(got)
        return out

    def drain(self):
        """Discard every datagram already queued on the socket (none waited for); how many."""
        timeout, n = self.sock.gettimeout(), 0
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recvfrom(4096)
                n += 1
        except BlockingIOError:
            return n
        finally:
            self.sock.settimeout(timeout)

    def close(self):
        self.sock.close()


@pytest.fixture
def hub():
    plant = StandInPlant()
    plant.dt = 0.002
    h = HubEmulator(plant, HubConfig(rate_hz=500.0, command_timeout_s=0.2, seed=7)).start()
    try:
        yield h
    finally:
        h.stop()


@pytest.fixture
def client(hub):
    c = Client(hub)
    try:
        yield c
    finally:
        c.close()


def test_config_and_fault_validation():
    with pytest.raises(HubError, match="rate_hz"):
        HubConfig(rate_hz=0.0)
    with pytest.raises(HubError, match="command_timeout_s"):
        HubConfig(command_timeout_s=-1)
    # a watchdog no longer than a period fires between any two commands: at 20 Hz the old fixed
    # 50 ms default did, and the driver faulted ("the hub does not apply the driver's commands")
    with pytest.raises(HubError, match=r"command_timeout_s=0.05: .*one period.*0.05, 10\] s at 20 Hz"):
        HubConfig(rate_hz=20.0, command_timeout_s=0.05)
    assert HubConfig(rate_hz=20.0).command_timeout_s == pytest.approx(0.125)
    assert HubConfig().command_timeout_s == 0.05  # 1 kHz: unchanged
    with pytest.raises(HubError, match="hub_id"):
        HubConfig(hub_id="x" * 40)
    with pytest.raises(HubError, match="q0"):
        HubConfig(q0=(0.0,))
    with pytest.raises(HubError, match="probability"):
        HubFaults(drop=1.5)
    with pytest.raises(HubError, match="channel_faults"):
        HubFaults(channel_faults=(1, 2))
    with pytest.raises(HubError, match="plant must have"):
        HubEmulator(object())
    with pytest.raises(HubError, match="period"):
        HubEmulator(StandInPlant(dt=0.002))
    h = HubEmulator(StandInPlant())
    with pytest.raises(HubError, match="not started"):
        _ = h.address
    with pytest.raises(HubError, match="unknown fault"):
        h.set_faults(nonsense=1)


def test_the_emulator_plant_can_carry_the_prototype_effects():
    """`hub_emulator --effects prototype`: the plant that arm.yaml's compensation is set for."""
    pytest.importorskip("mujoco")
    from ltdm_sim.effects import EffectsConfig

    ideal = emulator_plant(1000.0)
    proto = emulator_plant(1000.0, "prototype", seed=3)
    assert ideal.config.effects == EffectsConfig() and proto.config.effects == EffectsConfig.prototype()
    assert proto.dt == ideal.dt == 1e-3 and proto.config.seed == 3
    with pytest.raises(HubError, match="effects 'bogus'"):
        emulator_plant(1000.0, "bogus")


def test_handshake_and_feedback_stream(hub, client):
    ack = client.hello()
    assert ack.version == wire.PROTOCOL_VERSION and ack.echo_session == client.session
    assert (ack.n_muscles, ack.n_joints, ack.rate_hz, ack.hub_id) == (15, 7, 500, "ltdm-hub-emu")
    assert ack.session == hub.session
    got = [p for p, _ in client.collect(50) if isinstance(p, wire.Feedback)]
    assert len(got) >= 40
    seqs = [p.seq for p in got]
    assert all(b == a + 1 for a, b in zip(seqs, seqs[1:], strict=False))
    fb = got[-1]
    assert fb.command_seq == 0xFFFFFFFF and fb.status & wire.STATUS_COMMAND_TIMEOUT
    np.testing.assert_allclose(fb.tension, arm.MIN_TENSION)
    # muscle length at zero motor angle: the stand-in reports MUSCLE_LENGTH_AT_ZERO
    np.testing.assert_allclose(fb.motor_pos, 0.0, atol=1e-12)
    np.testing.assert_allclose(fb.joint_pos, arm.JOINT_MID)


def test_version_negotiation_refuses(hub, client):
    ack = client.hello(vmin=2, vmax=3)
    assert ack.version == 0
    assert client.collect(5, timeout=0.3) == []  # no association: no feedback


def test_commands_applied_rejected_stale_foreign(hub, client):
    client.hello()
    client.command(10.0)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ENABLED)
    np.testing.assert_allclose(fb.tension, 10.0)
    good_seq = fb.command_seq
    # out of range: rejected, previous command still applied
    client.command(arm.MAX_TENSION + 1.0)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_COMMAND_REJECTED)
    assert fb.command_seq == good_seq
    np.testing.assert_allclose(fb.tension, 10.0)
    # stale (old sequence number) and foreign session: ignored
    client.command(20.0, seq=good_seq)
    client.command(20.0, session=99)
    client.command(11.0)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and np.allclose(p.tension, 11.0))
    reasons = [r.reason for r in hub.received]
    assert reasons.count("stale") == 1 and reasons.count("foreign session") == 1
    assert reasons.count("out of range") == 1
    assert hub.counters.commands_accepted == fb.commands_received == 2
    # not enabled: pretension
    client.command(30.0, flags=0)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and not p.status & wire.STATUS_ENABLED)
    np.testing.assert_allclose(fb.tension, arm.MIN_TENSION)
    # garbage counts as an rx error reported in feedback
    client.sock.sendto(b"garbage", hub.address)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.rx_errors == 1)


def test_a_command_below_the_pretension_on_one_channel_is_rejected(hub, client):
    """The hub's range check has a lower bound as well as an upper one: a command with one
    channel below ``arm.MIN_TENSION`` (a slack cable the winch would let run) is refused as
    "out of range" and said in the feedback (STATUS_COMMAND_REJECTED); the previous command is
    still applied."""
    client.hello()
    client.command(10.0)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ENABLED)
    good_seq = fb.command_seq
    low = np.full(15, 10.0)
    low[4] = 0.5
    assert low[4] < arm.MIN_TENSION[4]
    client.command(low)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_COMMAND_REJECTED)
    assert fb.command_seq == good_seq
    np.testing.assert_allclose(fb.tension, 10.0)
    refused = [(r.reason, r.command.tensions[4]) for r in list(hub.received) if not r.accepted]
    assert refused == [("out of range", 0.5)], refused
    assert hub.counters.commands_rejected == 1 and hub.counters.commands_accepted == 1


def test_command_timeout_holds_pretension(hub, client):
    """The latest command is applied for ``command_timeout_s`` (0.2 s) after it came, not
    longer and not shorter: both bounds on the hub's own logs (when the command arrived,
    when each cycle applied what), which a loaded machine does not shift."""
    client.hello()
    t0 = time.monotonic()  # before the command: the hub cannot have had it earlier
    client.command(15.0)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and np.allclose(p.tension, 15.0))
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_COMMAND_TIMEOUT)
    assert time.monotonic() - t0 >= 0.2  # the hub's timeout is 0.2 s
    np.testing.assert_allclose(fb.tension, arm.MIN_TENSION)
    (rc,) = [r for r in list(hub.received) if r.accepted]
    after = [(t - rc.t, np.allclose(x, 15.0)) for t, x in list(hub.applied) if t >= rc.t]
    held = [dt for dt, applied in after if applied]
    dropped = [dt for dt, applied in after if not applied]
    assert held and dropped, after
    timeout = hub.config.command_timeout_s
    assert max(held) <= timeout < min(dropped), (max(held), min(dropped))


def test_estop_latches_until_reset_and_button(hub, client):
    client.hello()
    client.command(12.0, flags=wire.FLAG_ENABLE | wire.FLAG_ESTOP)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ESTOP)
    client.command(12.0)  # enable alone does not clear the latch
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.command_seq == client.seq)
    assert fb.status & wire.STATUS_ESTOP
    np.testing.assert_allclose(fb.tension, arm.MIN_TENSION)
    client.command(12.0, flags=wire.FLAG_ENABLE | wire.FLAG_RESET)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and not p.status & wire.STATUS_ESTOP)
    # a reset never enables, even with FLAG_ENABLE: the next enabled command does
    assert not fb.status & wire.STATUS_ENABLED and np.allclose(fb.tension, arm.MIN_TENSION)
    client.command(12.0)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ENABLED)
    # the hardware button: reset has no effect while pressed
    hub.press_estop()
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ESTOP)
    client.command(12.0, flags=wire.FLAG_ENABLE | wire.FLAG_RESET)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.command_seq == client.seq)
    assert fb.status & wire.STATUS_ESTOP
    hub.release_estop()
    client.command(12.0, flags=wire.FLAG_ENABLE | wire.FLAG_RESET)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and not p.status & wire.STATUS_ESTOP)


def test_forced_status_and_channel_faults(hub, client):
    client.hello()
    client.command(9.0)
    faults = [0] * 15
    faults[3] = wire.CH_OVERCURRENT
    hub.set_faults(status_bits=wire.STATUS_OVERTEMP, channel_faults=faults)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_OVERTEMP)
    assert fb.status & wire.STATUS_CHANNEL_FAULT and fb.channel_faults[3] == wire.CH_OVERCURRENT
    assert not fb.status & wire.STATUS_ENABLED  # a faulted hub holds pretension
    hub.clear_faults()
    client.command(9.0)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ENABLED)


def test_drop_silent_corrupt_duplicate_spoof(hub, client):
    client.hello()
    hub.set_faults(silent=True)
    client.collect(1000, timeout=0.2)  # drain what was sent before the hub fell silent
    assert client.collect(3, timeout=0.3) == []
    hub.set_faults(silent=False, corrupt=1.0)
    got = client.collect(20)
    assert got and all(isinstance(p, WireError) for p, _ in got)
    # each fault in force, then what was queued before it drained (a client that fell behind
    # would otherwise read the previous fault's datagrams)
    n = hub.counters.tx_duplicated
    hub.set_faults(corrupt=0.0, duplicate=1.0)
    assert wait_for(lambda: hub.counters.tx_duplicated > n)
    client.drain()
    seqs = [p.seq for p, _ in client.collect(40) if isinstance(p, wire.Feedback)]
    assert len(seqs) >= 30 and len(set(seqs)) <= len(seqs) // 2 + 1
    n = hub.counters.tx_spoofed
    hub.set_faults(duplicate=0.0, spoof=1.0)
    assert wait_for(lambda: hub.counters.tx_spoofed > n)
    client.drain()
    got = client.collect(40)
    sources = {a for _, a in got}
    assert hub.address in sources and len(sources) == 2
    spoofed = [p for p, a in got if a != hub.address]
    assert spoofed and all(isinstance(p, wire.Feedback) and p.tension[0] == 999.0 for p in spoofed)
    dropped = hub.counters.tx_dropped
    hub.set_faults(spoof=0.0, drop=1.0)
    assert wait_for(lambda: hub.counters.tx_dropped > dropped)  # dropping from here on ...
    client.collect(1000, timeout=0.2)  # ... and what was sent before it drained
    assert client.collect(3, timeout=0.3) == []


def test_reorder_and_delay(hub, client):
    client.hello()
    hub.set_faults(reorder=0.3)
    seqs = [p.seq for p, _ in client.collect(100) if isinstance(p, wire.Feedback)]
    assert any(b < a for a, b in zip(seqs, seqs[1:], strict=False))
    hub.set_faults(reorder=0.0, delay=0.05, delay_s=0.05)
    seqs = [p.seq for p, _ in client.collect(200) if isinstance(p, wire.Feedback)]
    late = [b for a, b in zip(seqs, seqs[1:], strict=False) if b < a - 10]
    assert late and hub.counters.tx_delayed > 0


def test_restart_gives_new_session(hub, client):
    ack = client.hello()
    client.command(9.0)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ENABLED)
    hub.restart()
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.session != ack.session)
    assert fb.seq < 5 and not fb.status & wire.STATUS_ENABLED
    client.command(9.0)  # the old association is gone
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.commands_received == 0 and p.seq > 5)
    assert hub.received[-1].reason == "foreign session"
    ack2 = client.hello()
    assert ack2.session == fb.session
    client.command(9.0)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ENABLED)


def test_fault_injection_is_deterministic_for_a_seed():
    def run(seed):
        h = HubEmulator(StandInPlant(), HubConfig(seed=seed))
        out = []
        h._send = lambda data, addr, sock=None, hub_ns=None: out.append(data)
        h.set_faults(drop=0.3, corrupt=0.2, duplicate=0.2, reorder=0.2)
        for k in range(300):
            h._emit(k.to_bytes(4, "little") * 4, ("127.0.0.1", 9))
        return out

    a, b, c = run(1), run(1), run(2)
    assert a == b and a != c


def test_an_estop_counts_even_in_a_stale_or_refused_command(hub, client):
    """The host's e-stop latches whatever else is wrong with its command (an old number, a
    tension out of range); only another host's (a foreign session) is ignored."""
    client.hello()
    client.command(10.0)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ENABLED)
    client.command(10.0, flags=wire.FLAG_ESTOP, session=99)  # not this host's
    client.command(11.0)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and np.allclose(p.tension, 11.0))
    assert not fb.status & wire.STATUS_ESTOP
    client.command(10.0, flags=wire.FLAG_ESTOP, seq=fb.command_seq)  # stale
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ESTOP)
    assert hub.received[-1].reason == "stale"
    client.command(12.0, flags=wire.FLAG_RESET)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and not p.status & wire.STATUS_ESTOP)
    client.command(arm.MAX_TENSION + 1.0, flags=wire.FLAG_ESTOP)  # out of range
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ESTOP)
    assert hub.received[-1].reason == "out of range"


def test_a_command_numbered_like_the_no_echo_is_dropped(hub, client):
    client.hello()
    client.command(10.0)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ENABLED)
    n = hub.counters.rx_invalid
    client.command(13.0, seq=wire.NO_ECHO)
    client.wait(lambda p, a: hub.received[-1].reason == "reserved sequence number")
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.rx_errors > 0)
    assert np.allclose(fb.tension, 10.0) and fb.command_seq != wire.NO_ECHO
    assert hub.counters.rx_invalid == n + 1


def test_heartbeats_from_anyone_leave_the_feedback_numbering_consecutive(hub, client):
    """HEARTBEATs and HELLO_ACKs took numbers from the FEEDBACK counter: a burst of 25 from a
    stranger made the driver count 25 feedbacks lost in a row (its fault limit is 20)."""
    client.hello()
    client.command(12.0)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        stranger.bind(("127.0.0.1", 0))
        client.drain()
        first = client.wait(lambda p, a: isinstance(p, wire.Feedback))  # from here on, all kept
        for k in range(25):
            stranger.sendto(wire.Heartbeat(777, k, 0, 0, 0).encode(), hub.address)
        client.send(wire.Hello(client.session, client._seq(), 0, 1, 1))  # a HELLO_ACK in between
        got = client.collect(60)
    finally:
        stranger.close()
    assert any(isinstance(p, wire.HelloAck) for p, _ in got)
    seqs = [first.seq] + [p.seq for p, _ in got if isinstance(p, wire.Feedback)]
    assert len(seqs) > 20 and np.all(np.diff(seqs) == 1), seqs


def test_a_heartbeat_says_what_the_hub_applies(hub, client):
    """A HEARTBEAT answered while the hub applies enabled commands says ENABLED, as its
    FEEDBACKs do (it said 0); once the commands stop, COMMAND_TIMEOUT."""

    def heartbeat():
        client.send(wire.Heartbeat(client.session, client._seq(), 0, 0, 0))
        return client.wait(lambda p, a: isinstance(p, wire.Heartbeat))

    client.hello()
    client.command(12.0)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ENABLED)
    assert heartbeat().status & wire.STATUS_ENABLED
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_COMMAND_TIMEOUT)
    hb = heartbeat()
    assert hb.status & wire.STATUS_COMMAND_TIMEOUT and not hb.status & wire.STATUS_ENABLED


def test_the_estop_latch_survives_a_restart_and_a_short_press(hub, client):
    """Only FLAG_RESET clears the latch: a restart cleared it (an enable-only command to the
    new session then drove the arm), and a press shorter than a cycle was never latched."""
    client.hello()
    client.command(12.0, flags=wire.FLAG_ESTOP)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ESTOP)
    old = hub.session
    hub.restart()
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.session != old)
    client.hello()
    client.command(25.0)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.command_seq == client.seq)
    assert fb.status & wire.STATUS_ESTOP and not fb.status & wire.STATUS_ENABLED
    np.testing.assert_allclose(fb.tension, arm.MIN_TENSION)
    client.command(12.0, flags=wire.FLAG_RESET)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and not p.status & wire.STATUS_ESTOP)
    hub.press_estop()
    hub.release_estop()  # before the hub's next cycle
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ESTOP)


def test_silent_silences_the_spoofer_and_a_hello_forgets_the_rejection(hub, client):
    client.hello()
    client.command(9999.0)  # out of range: COMMAND_REJECTED
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_COMMAND_REJECTED)
    client.hello()  # forgets the last command, and what it said of it
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.command_seq == 0xFFFFFFFF)
    assert not fb.status & wire.STATUS_COMMAND_REJECTED
    hub.set_faults(silent=True, spoof=1.0)
    c0 = hub.counters.cycles
    assert wait_for(lambda: hub.counters.cycles > c0 + 5)  # cycles run, silent ones
    client.drain()  # what was sent before the switch
    c1 = hub.counters.cycles
    got = client.collect(1, timeout=0.3)
    assert hub.counters.cycles > c1 and got == []  # nothing at all, the forged ones neither
    assert hub.counters.tx_spoofed == 0


def test_a_repeated_hello_of_the_same_host_keeps_older_commands_stale(hub, client):
    """A host whose link went quiet says HELLO again in the same session: a command numbered
    before the last one accepted (delayed, duplicated or replayed) is still stale after it, so
    a superseded RESET cannot clear the e-stop latch. A new session starts the numbering afresh."""
    client.hello()
    client.command(12.0, flags=wire.FLAG_ESTOP)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ESTOP)
    old_reset = wire.Command(client.session, client.seq - 1, 0, wire.FLAG_RESET, np.full(15, 2.0))
    client.command(12.0, flags=wire.FLAG_ESTOP)
    latest = client.seq
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.command_seq == latest)
    client.hello()  # the same session again
    client.send(old_reset)  # numbered before the last accepted one
    client.command(12.0, flags=0)  # a newer one, to see that the old one was handled first
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.command_seq == client.seq)
    assert fb.status & wire.STATUS_ESTOP  # still latched
    assert [r.reason for r in hub.received if r.command.seq == old_reset.seq][-1] == "stale"
    client.session += 1  # a restarted host: its numbers start again
    client.seq = 0
    client.hello()
    client.command(12.0, flags=wire.FLAG_RESET)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and not p.status & wire.STATUS_ESTOP)


def test_a_command_numbered_before_the_hosts_hello_is_stale(hub, client):
    """The host numbers HELLOs and COMMANDs from one counter, so a command at or before the
    HELLO's number was sent before it. The commands that superseded a RESET can be lost with
    the link (why the host says HELLO again): the RESET arriving late after the HELLO must not
    clear the latch. Nor may a first HELLO's (or a restarted host's) predecessors be taken."""
    client.hello()
    client.command(12.0, flags=wire.FLAG_ESTOP)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.status & wire.STATUS_ESTOP)
    delayed_reset = wire.Command(client.session, client._seq(), 0, wire.FLAG_RESET, np.full(15, 2.0))
    client.seq += 7  # its successors (ESTOP commands) lost with the link
    client.hello()  # the same session again
    client.send(delayed_reset)  # newer than the last accepted, older than the HELLO
    client.command(12.0, flags=wire.FLAG_ESTOP)
    fb = client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.command_seq == client.seq)
    assert fb.status & wire.STATUS_ESTOP  # still latched
    assert [r.reason for r in hub.received if r.command.seq == delayed_reset.seq] == ["stale"]
    # a restarted host (a new session): an enabled command numbered before its first HELLO
    client.session += 1
    client.seq = 20
    early = wire.Command(client.session, 5, 0, wire.FLAG_ENABLE, np.full(15, 40.0))
    client.hello()
    client.send(early)
    client.command(12.0, flags=wire.FLAG_RESET)
    client.wait(lambda p, a: isinstance(p, wire.Feedback) and p.command_seq == client.seq)
    assert [r.reason for r in hub.received if r.command.session == client.session and r.command.seq == 5] == [
        "stale"
    ]


def test_feedback_carries_the_measured_lengths_with_their_noise():
    """The hub sent the plant's motor angles from before the length noise: the driver's lengths
    were noiseless where the sim node's, for the same effects, were not."""
    pytest.importorskip("mujoco")
    from dataclasses import replace as with_

    from ltdm_sim.effects import EffectsConfig
    from ltdm_sim.plant import ArmPlant

    base = emulator_plant(1000.0, "prototype", seed=3)
    noisy = with_(base.config.effects, length_noise_std=1e-4)
    assert noisy != EffectsConfig()
    plant = ArmPlant(with_(base.config, effects=noisy))
    hub = HubEmulator(plant, HubConfig())
    m = plant.step(np.array(arm.MIN_TENSION))
    fb = hub._feedback(m, 0, None)
    lengths, _ = wire.length_from_motor(fb.motor_pos)
    np.testing.assert_allclose(lengths, m.muscle_length, atol=1e-12)
    clean, _ = wire.length_from_motor(m.motor_pos)
    assert np.abs(clean - m.muscle_length).max() > 1e-5  # the noise is there, and it is sent
