"""A UDP emulator of the LTDM-Arm's EtherCAT hub, speaking the wire format on top of the plant.

The real arm's lower level (paper section 4) is a hub that talks EtherCAT to
the 15 motor drives and sensors and UDP to the high-level PC at up to 1 kHz.
This emulator is that hub with the physics replaced by the plant
(:class:`ltdm_sim.plant.ArmPlant`, or any object with ``reset(q0)`` and
``step(tension) -> measurement``), so the driver is tested end to end over
real UDP on loopback.

Behaviour (what a real hub is assumed to do; see ``docs/wire_format.md``):

* It answers HELLO with HELLO_ACK (its session id, identity, rate) and then
  accepts COMMANDs only from that host session, only newer sequence numbers
  (stale and duplicate commands are counted and ignored), and only setpoints
  within ``[arm.MIN_TENSION, arm.MAX_TENSION]`` (else STATUS_COMMAND_REJECTED
  and the command is ignored).
* Once per period it steps the plant once with the latest accepted command's
  tensions if that command had FLAG_ENABLE, is younger than the hub's command
  timeout and no e-stop is latched; otherwise with the pretension
  (``arm.MIN_TENSION``). Then it sends one FEEDBACK to the host's address.
* The e-stop latches (a command with FLAG_ESTOP, or the emulated button
  :meth:`HubEmulator.press_estop`) and clears only on a command with
  FLAG_RESET while the button is released.
* It answers HEARTBEAT with HEARTBEAT (status, echoed sequence number).

Fault injection (:meth:`HubEmulator.set_faults`, fields of :class:`HubFaults`),
deterministic for a given seed: drop, duplicate, reorder, delay spikes and
corrupt outgoing datagrams, drop incoming commands, send spoofed feedback
from another socket, stop answering, force hub status bits and channel fault
bits, press the e-stop button, restart (:meth:`HubEmulator.restart`: new
session id and sequence numbers, the host must say HELLO again).

Motor angles are derived from the plant's muscle lengths with
:func:`ltdm_msgs_py.wire.motor_from_length` (spool radius and length at zero
from the arm table).
"""

from __future__ import annotations

import argparse
import heapq
import math
import random
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from ltdm_msgs_py.errors import WireError
from ltdm_msgs_py.ros import freeze_startup_heap

from ltdm_msgs_py import arm, wire

from . import SimError

_SYSRAND = random.SystemRandom()


class HubError(SimError):
    """The hub emulator was misconfigured or misused."""


#: The hub's cycle rate (Hz) range: at most a 0.1 s period (``ltdm_sim.plant.MAX_PERIOD``,
#: one plant step per cycle; a test keeps the two equal), at least 0.1 ms.
MIN_RATE_HZ = 10.0
MAX_RATE_HZ = 10_000.0


@dataclass(frozen=True)
class HubConfig:
    """Configuration of the emulator.

    Attributes:
        host: address to bind (loopback only by default).
        port: UDP port to bind (0: an ephemeral port; see ``HubEmulator.address``).
        rate_hz: hub cycle rate (Hz), in [MIN_RATE_HZ, MAX_RATE_HZ]: one plant step and one
            feedback per cycle.
        command_timeout_s: no accepted command for this long (s) -> pretension; more than one
            period (a shorter watchdog fires between any two commands). None (the default):
            50 ms, or 2.5 periods at rates below 50 Hz.
        hub_id: identity sent in HELLO_ACK (ASCII, <= 16 bytes).
        firmware: firmware number sent in HELLO_ACK.
        seed: seed of the fault-injection random stream.
        q0: initial joint angles (rad), shape (7,); None: arm.JOINT_MID.
        log_size: how many received commands :attr:`HubEmulator.received` keeps.
    """

    host: str = "127.0.0.1"
    port: int = 0
    rate_hz: float = arm.CONTROL_RATE
    command_timeout_s: float | None = None
    hub_id: str = "ltdm-hub-emu"
    firmware: int = 1
    seed: int = 0
    q0: tuple[float, ...] | None = None
    log_size: int = 200_000

    def __post_init__(self) -> None:
        if not MIN_RATE_HZ <= self.rate_hz <= MAX_RATE_HZ:  # NaN fails too
            raise HubError(
                f"rate_hz={self.rate_hz}: must be within [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz "
                f"(one plant step per cycle, and the plant's period is at most {1 / MIN_RATE_HZ:g} s)"
            )
        if self.command_timeout_s is None:
            object.__setattr__(self, "command_timeout_s", max(0.05, 2.5 / self.rate_hz))
        if not 1.0 / self.rate_hz < self.command_timeout_s <= 10.0:
            raise HubError(
                f"command_timeout_s={self.command_timeout_s}: must be within (one period, 10] s = "
                f"({1.0 / self.rate_hz:g}, 10] s at {self.rate_hz:g} Hz (a shorter watchdog fires "
                "between any two commands)"
            )
        if not 0 <= self.port <= 65535:
            raise HubError(f"port={self.port}: not a UDP port")
        try:
            wire.HelloAck(1, 0, 0, 1, 1, self.hub_id, self.firmware)
        except WireError as exc:
            raise HubError(f"hub_id/firmware: {exc}") from None
        if self.q0 is not None and len(self.q0) != arm.N_JOINTS:
            raise HubError(f"q0: expected {arm.N_JOINTS} joint angles, got {len(self.q0)}")


@dataclass(frozen=True)
class HubFaults:
    """Faults to inject; probabilities are per datagram, in [0, 1].

    Attributes:
        drop: drop an outgoing datagram.
        drop_rx: drop an incoming datagram before the hub reads it (command loss).
        duplicate: send an outgoing datagram twice.
        reorder: hold an outgoing datagram back and send it after the next one.
        delay: delay an outgoing datagram by ``delay_s`` (a latency spike).
        delay_s: length of a delay spike (s).
        corrupt: flip 1-3 random bytes of an outgoing datagram.
        spoof: also send a forged feedback (valid CRC, plausible session and
            sequence, absurd values) from another socket, i.e. another source port.
        silent: send nothing at all (the hub keeps running).
        status_bits: wire.STATUS_* bits forced into every status word.
        channel_faults: wire.CH_* bits forced per channel, shape (15,), or None.
    """

    drop: float = 0.0
    drop_rx: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay: float = 0.0
    delay_s: float = 0.02
    corrupt: float = 0.0
    spoof: float = 0.0
    silent: bool = False
    status_bits: int = 0
    channel_faults: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("drop", "drop_rx", "duplicate", "reorder", "delay", "corrupt", "spoof"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise HubError(f"{name}={p}: a probability must be within [0, 1]")
        if not 0.0 <= self.delay_s <= 5.0:
            raise HubError(f"delay_s={self.delay_s}: must be within [0, 5] s")
        if not 0 <= self.status_bits <= 0xFFFFFFFF:
            raise HubError(f"status_bits={self.status_bits}: not a uint32")
        if self.channel_faults is not None:
            cf = tuple(int(v) for v in self.channel_faults)
            if len(cf) != arm.N_MUSCLES or any(not 0 <= v <= 0xFFFF for v in cf):
                raise HubError(f"channel_faults: expected {arm.N_MUSCLES} uint16 values")
            object.__setattr__(self, "channel_faults", cf)


@dataclass(frozen=True)
class ReceivedCommand:
    """One valid COMMAND datagram as it arrived at the hub (for tests: what the driver sent).

    Attributes:
        t: arrival time (time.monotonic, s).
        command: the decoded packet.
        accepted: whether the hub took it as its latest command.
        reason: why not ("" if accepted): "stale", "foreign session", "out of range".
    """

    t: float
    command: wire.Command
    accepted: bool
    reason: str


@dataclass
class HubCounters:
    """What the emulator saw and did (counts since start)."""

    rx_datagrams: int = 0
    rx_invalid: int = 0
    rx_dropped: int = 0
    commands_accepted: int = 0
    commands_stale: int = 0
    commands_foreign: int = 0
    commands_rejected: int = 0
    hellos: int = 0
    heartbeats: int = 0
    cycles: int = 0
    overruns: int = 0
    tx_feedback: int = 0
    tx_dropped: int = 0
    tx_duplicated: int = 0
    tx_reordered: int = 0
    tx_delayed: int = 0
    tx_corrupted: int = 0
    tx_spoofed: int = 0
    pretension_cycles: int = 0
    sessions: list[int] = field(default_factory=list)


class HubEmulator:
    """The emulated hub: a UDP server on loopback in a background thread.

    Args:
        plant: the plant; None builds ``ltdm_sim.plant.ArmPlant`` at the hub's period, with
            enough substeps for a 0.5 ms physics step (as the default 1 kHz plant).
            Its period (``plant.dt``, if it has one) must equal the hub's.
        config: see :class:`HubConfig`.

    Use ``start()`` / ``stop()`` (or a ``with`` block); ``address`` is the
    bound (host, port).
    """

    def __init__(self, plant: Any = None, config: HubConfig | None = None) -> None:
        self.config = config or HubConfig()
        if plant is None:
            plant = emulator_plant(self.config.rate_hz)
        if not (callable(getattr(plant, "step", None)) and callable(getattr(plant, "reset", None))):
            raise HubError("plant must have reset(q0) and step(tension)")
        self.plant = plant
        self.period = 1.0 / self.config.rate_hz
        dt = getattr(plant, "dt", None)
        if isinstance(dt, float) and abs(dt - self.period) > 1e-9 * self.period:
            raise HubError(
                f"the plant's period {dt} s differs from the hub's {self.period} s (1 step per cycle)"
            )
        self._rng = random.Random(self.config.seed)
        self._faults = HubFaults()
        self._lock = threading.Lock()
        self.counters = HubCounters()
        self.received: deque[ReceivedCommand] = deque(maxlen=self.config.log_size)
        #: tensions (N, shape (15,)) applied in each cycle, newest last (bounded like ``received``).
        self.applied: deque[tuple[float, np.ndarray]] = deque(maxlen=self.config.log_size)
        #: each FEEDBACK datagram as it left (after any injected delay): (time.monotonic s, its
        #: hub time ns, whether a ``delay`` fault held it back), newest last (bounded like
        #: ``received``; duplicates appear twice).
        self.sent_feedback: deque[tuple[float, int, bool]] = deque(maxlen=self.config.log_size)
        self._sock: socket.socket | None = None
        self._spoof_sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._delayed: list = []
        self._held: tuple | None = None
        self._pending_restart = False
        self._estop_button = False
        self._new_session()
        self.measurement = None

    # ----- session state -------------------------------------------------------------------------

    def _new_session(self) -> None:
        # Session ids are truly random (a restarted process must not reuse one);
        # only the fault injection follows the seed.
        old = getattr(self, "session", 0)
        self.session = old
        while self.session in (0, old):
            self.session = _SYSRAND.randrange(1, 2**32)
        self.counters.sessions.append(self.session)
        self._seq = 0  # HELLO_ACK and HEARTBEAT
        self._fb_seq = 0  # FEEDBACK, consecutive: a gap is a lost one to the host
        self._host_session: int | None = None
        self._client: tuple[str, int] | None = getattr(self, "_client", None)
        self._last_cmd: wire.Command | None = None
        self._seq_floor: int | None = None  # the last accepted number kept over a repeated HELLO
        self._cycle_status = 0  # the status of the latest cycle's FEEDBACK
        self._last_cmd_time = -1.0
        self._rejected = False
        # the e-stop latch survives a restart (only FLAG_RESET clears it)
        self._estop_latched = getattr(self, "_estop_latched", False)
        self._n_rx_valid = 0
        self._n_rx_errors = 0

    # ----- public control ------------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the hub listens on; valid after start()."""
        if self._sock is None:
            raise HubError("the hub emulator is not started")
        return self._sock.getsockname()[:2]

    @property
    def faults(self) -> HubFaults:
        return self._faults

    def set_faults(self, faults: HubFaults | None = None, **changes) -> HubFaults:
        """Replace the injected faults (``faults``) or change some fields; returns the new set."""
        base = faults if faults is not None else self._faults
        try:
            new = replace(base, **changes)
        except TypeError as exc:
            raise HubError(f"unknown fault: {exc}") from None
        self._faults = new  # one reference swap: atomic for the hub thread
        return new

    def clear_faults(self) -> None:
        self._faults = HubFaults()

    def press_estop(self) -> None:
        """Press the emulated e-stop button: the hub latches its e-stop (at once: a press
        shorter than a cycle latches too)."""
        self._estop_button = True
        self._estop_latched = True

    def release_estop(self) -> None:
        """Release the button (the latch still needs a FLAG_RESET command)."""
        self._estop_button = False

    def restart(self) -> None:
        """Restart the hub firmware: new session id and sequence numbers, host association lost.

        The arm (plant) keeps its state. Feedback continues to the last host
        address with the new session id, so the host can see the restart.
        """
        self._pending_restart = True

    def start(self) -> HubEmulator:
        """Bind the socket, reset the plant and run the hub loop in a background thread."""
        if self._thread is not None:
            raise HubError("the hub emulator is already running")
        q0 = np.array(self.config.q0 if self.config.q0 is not None else arm.JOINT_MID, float)
        self.measurement = self.plant.reset(q0)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind((self.config.host, self.config.port))
        except OSError as exc:
            sock.close()
            raise HubError(f"cannot bind {self.config.host}:{self.config.port}: {exc}") from None
        sock.setblocking(False)
        self._sock = sock
        self._spoof_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._spoof_sock.bind((self.config.host, 0))
        self._running.set()
        self._thread = threading.Thread(target=self._loop, name="hub-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop and close the sockets (idempotent)."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        for s in (self._sock, self._spoof_sock):
            if s is not None:
                s.close()
        self._sock = self._spoof_sock = None

    def __enter__(self) -> HubEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ----- the loop --------------------------------------------------------------------------------

    def _loop(self) -> None:
        sock = self._sock
        next_t = time.monotonic() + self.period
        while self._running.is_set():
            now = time.monotonic()
            wake = next_t if not self._delayed else min(next_t, self._delayed[0][0])
            if wake > now:
                readable, _, _ = select.select([sock], [], [], wake - now)
                if readable:
                    self._drain(sock)
            self._flush_delayed()
            now = time.monotonic()
            if now >= next_t:
                if self._pending_restart:
                    self._pending_restart = False
                    self._new_session()
                self._drain(sock)
                self._cycle(now)
                next_t += self.period
                if now - next_t > 5 * self.period:  # fell far behind (stalled): skip, do not burst
                    self.counters.overruns += 1
                    next_t = now + self.period

    def _drain(self, sock: socket.socket) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(wire.MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self.counters.rx_datagrams += 1
            if self._faults.drop_rx and self._rng.random() < self._faults.drop_rx:
                self.counters.rx_dropped += 1
                continue
            self._handle(data, addr)

    def _handle(self, data: bytes, addr) -> None:
        try:
            pkt = wire.decode(data)
        except WireError:
            self.counters.rx_invalid += 1
            self._n_rx_errors = (self._n_rx_errors + 1) & 0xFFFFFFFF
            return
        now = time.monotonic()
        if isinstance(pkt, wire.Command):
            self._on_command(pkt, addr, now)
        elif isinstance(pkt, wire.Hello):
            self.counters.hellos += 1
            ours = wire.PROTOCOL_VERSION
            version = ours if pkt.version_min <= ours <= pkt.version_max else 0
            if version:
                # The host numbers HELLOs and COMMANDs from one counter: a command numbered at or
                # before this HELLO was sent before it (delayed, duplicated or replayed, such as
                # a superseded RESET whose successors were lost with the link) and stays stale.
                # The same host again (its link went quiet) keeps the newer of that and the
                # floor it had (a HELLO delayed behind newer commands lowers nothing).
                floor = pkt.seq
                if pkt.session == self._host_session and addr == self._client:
                    for prev in (self._seq_floor, self._last_cmd.seq if self._last_cmd is not None else None):
                        if prev is not None and wire.seq_newer(prev, floor):
                            floor = prev
                self._seq_floor = floor
                self._host_session = pkt.session
                self._client = addr
                self._last_cmd = None
                self._rejected = False  # (it said that of the command forgotten now)
            ack = wire.HelloAck(
                self.session,
                self._next_seq(),
                self._hub_ns(),
                version,
                pkt.session,
                self.config.hub_id,
                self.config.firmware,
                rate_hz=int(round(self.config.rate_hz)),
            )
            self._emit(ack.encode(), addr)
        elif isinstance(pkt, wire.Heartbeat):
            self.counters.heartbeats += 1
            status = self._heartbeat_status()
            hb = wire.Heartbeat(self.session, self._next_seq(), self._hub_ns(), status, pkt.seq)
            self._emit(hb.encode(), addr)
        else:  # a hub never accepts FEEDBACK or HELLO_ACK
            self.counters.rx_invalid += 1
            self._n_rx_errors = (self._n_rx_errors + 1) & 0xFFFFFFFF

    def _on_command(self, cmd: wire.Command, addr, now: float) -> None:
        reason = ""
        if self._host_session is None or cmd.session != self._host_session or addr != self._client:
            reason = "foreign session"
            self.counters.commands_foreign += 1
        elif cmd.seq == wire.NO_ECHO:  # the "none accepted" of the echo: never a command's number
            reason = "reserved sequence number"
            self.counters.rx_invalid += 1
            self._n_rx_errors = (self._n_rx_errors + 1) & 0xFFFFFFFF
        elif (last := self._last_cmd.seq if self._last_cmd is not None else self._seq_floor) is not None and (
            not wire.seq_newer(cmd.seq, last)
        ):
            reason = "stale"
            self.counters.commands_stale += 1
        elif (cmd.tensions < arm.MIN_TENSION - 1e-9).any() or (cmd.tensions > arm.MAX_TENSION + 1e-9).any():
            reason = "out of range"
            self.counters.commands_rejected += 1
            self._rejected = True
        self.received.append(ReceivedCommand(now, cmd, not reason, reason))
        if reason and reason != "foreign session" and cmd.flags & wire.FLAG_ESTOP:
            self._estop_latched = True  # the host's e-stop counts even in a command otherwise refused
        if reason:
            return
        self._rejected = False
        self._n_rx_valid = (self._n_rx_valid + 1) & 0xFFFFFFFF
        self.counters.commands_accepted += 1
        self._last_cmd = cmd
        self._last_cmd_time = now
        if cmd.flags & wire.FLAG_ESTOP:
            self._estop_latched = True
        elif cmd.flags & wire.FLAG_RESET and not self._estop_button:
            self._estop_latched = False

    def _status(self) -> int:
        f = self._faults
        s = f.status_bits
        if self._estop_latched or self._estop_button:
            s |= wire.STATUS_ESTOP
        if f.channel_faults is not None and any(f.channel_faults):
            s |= wire.STATUS_CHANNEL_FAULT
        if self._rejected:
            s |= wire.STATUS_COMMAND_REJECTED
        return s

    def _heartbeat_status(self) -> int:
        """A HEARTBEAT's status: the hub's now, with what its latest cycle applied (ENABLED, or
        COMMAND_TIMEOUT), as a FEEDBACK of that cycle said it (ENABLED not beside an e-stop or
        fault that came since)."""
        s = self._status()
        applied = self._cycle_status & (wire.STATUS_ENABLED | wire.STATUS_COMMAND_TIMEOUT)
        if s & (wire.STATUS_ESTOP | wire.STATUS_FAULT_MASK):
            applied &= ~wire.STATUS_ENABLED
        return s | applied

    def _cycle(self, now: float) -> None:
        if self._estop_button:
            self._estop_latched = True
        cmd = self._last_cmd
        fresh = cmd is not None and now - self._last_cmd_time <= self.config.command_timeout_s
        status = self._status()
        blocked = status & (wire.STATUS_ESTOP | wire.STATUS_FAULT_MASK)
        # a command that resets the e-stop (or asks for one) never enables: it is a request of its own
        enables = (
            cmd is not None
            and cmd.flags & wire.FLAG_ENABLE
            and not cmd.flags & (wire.FLAG_RESET | wire.FLAG_ESTOP)
        )
        if fresh and enables and not blocked:
            tension = np.array(cmd.tensions)
            status |= wire.STATUS_ENABLED
        else:
            tension = np.array(arm.MIN_TENSION)
            self.counters.pretension_cycles += 1
            if not fresh:
                status |= wire.STATUS_COMMAND_TIMEOUT
        self._cycle_status = status
        m = self.plant.step(tension)
        self.measurement = m
        self.applied.append((now, tension))
        self.counters.cycles += 1
        if self._client is None:
            return
        fb = self._feedback(m, status, cmd)
        self._emit(fb.encode(), self._client, fb.hub_time_ns)
        self.counters.tx_feedback += 1
        f = self._faults
        if f.spoof and not f.silent and self._rng.random() < f.spoof:
            forged = replace(
                fb,
                seq=(fb.seq + 1) & 0xFFFFFFFF,
                tension=np.full(arm.N_MUSCLES, 999.0),
                status=wire.STATUS_ESTOP,
            )
            self._send(forged.encode(), self._client, self._spoof_sock)
            self.counters.tx_spoofed += 1

    def _feedback(self, m, status: int, cmd: wire.Command | None) -> wire.Feedback:
        # the motor angles of the measured lengths: the plant's encoder model (quantised) with
        # its length noise, which on the arm is the encoders' (the driver's lengths are then the
        # sim node's; the plant's motor_pos is before that noise)
        motor_pos, motor_vel = wire.motor_from_length(m.muscle_length, m.muscle_velocity)
        cf = self._faults.channel_faults
        return wire.Feedback(
            session=self.session,
            seq=self._next_fb_seq(),
            command_seq=cmd.seq if cmd is not None else 0xFFFFFFFF,
            status=status,
            hub_time_ns=self._hub_ns(m),
            commands_received=self._n_rx_valid,
            rx_errors=self._n_rx_errors,
            tension=m.tension,
            motor_pos=motor_pos,
            motor_vel=motor_vel,
            joint_pos=m.q,
            joint_vel=m.qd,
            channel_faults=np.zeros(arm.N_MUSCLES, np.uint16) if cf is None else np.array(cf, np.uint16),
        )

    def _next_seq(self) -> int:
        s = self._seq
        self._seq = (s + 1) & 0xFFFFFFFF
        return s

    def _next_fb_seq(self) -> int:
        s = self._fb_seq
        self._fb_seq = (s + 1) & 0xFFFFFFFF
        return s

    def _hub_ns(self, m=None) -> int:
        m = m if m is not None else self.measurement
        t = float(getattr(m, "t", 0.0)) if m is not None else 0.0
        return max(0, int(round(t * 1e9)))

    # ----- fault-injecting transmit path --------------------------------------------------------------

    def _emit(self, data: bytes, addr, hub_ns: int | None = None) -> None:
        """Send ``data`` through the injected faults; ``hub_ns``: a feedback's hub time (ns)."""
        f = self._faults
        rng = self._rng
        if f.silent:
            self.counters.tx_dropped += 1
            return
        if f.drop and rng.random() < f.drop:
            self.counters.tx_dropped += 1
            return
        if f.corrupt and rng.random() < f.corrupt:
            buf = bytearray(data)
            for _ in range(rng.randint(1, 3)):
                buf[rng.randrange(len(buf))] ^= rng.randint(1, 255)
            data = bytes(buf)
            self.counters.tx_corrupted += 1
        copies = 1
        if f.duplicate and rng.random() < f.duplicate:
            copies = 2
            self.counters.tx_duplicated += 1
        if f.delay and rng.random() < f.delay:
            self.counters.tx_delayed += 1
            for _ in range(copies):
                heapq.heappush(
                    self._delayed, (time.monotonic() + f.delay_s, rng.random(), data, addr, hub_ns)
                )
            return
        if f.reorder and self._held is None and rng.random() < f.reorder:
            self.counters.tx_reordered += 1
            self._held = (data, addr, copies, hub_ns)
            return
        for _ in range(copies):
            self._send(data, addr, hub_ns=hub_ns)
        if self._held is not None:
            held, self._held = self._held, None
            for _ in range(held[2]):
                self._send(held[0], held[1], hub_ns=held[3])

    def _flush_delayed(self) -> None:
        now = time.monotonic()
        while self._delayed and self._delayed[0][0] <= now:
            _, _, data, addr, hub_ns = heapq.heappop(self._delayed)
            if not self._faults.silent:
                self._send(data, addr, hub_ns=hub_ns, delayed=True)

    def _send(
        self,
        data: bytes,
        addr,
        sock: socket.socket | None = None,
        hub_ns: int | None = None,
        delayed: bool = False,
    ) -> None:
        try:
            (sock or self._sock).sendto(data, addr)
        except OSError:
            return  # a full buffer or a closed peer: a lost datagram, as on a real link
        if hub_ns is not None:
            self.sent_feedback.append((time.monotonic(), hub_ns, delayed))


class AnswerProbe:
    """An in-process controller for timing studies of a driver against this emulator.

    Called with a state (anything with ``t``, the hub time in s), it returns constant
    tensions (15,) N except channel 0, which says the hub period of the state it answers
    (``modulo`` periods apart, ``step`` N per period), and no local term: the
    ``(tensions, local)`` pair ``ltdm_driver.core.DriverCore.controller`` returns. With the
    emulator's logs (:attr:`HubEmulator.sent_feedback`, :attr:`HubEmulator.received`),
    :meth:`delays` then says, for each feedback, how long after it left the command that
    answers it arrived.

    Args:
        period: the hub's period (s).
        modulo: how many periods the code tells apart (a wait longer than this is misread).
        step: tension (N) per period of the code; the code rides ``2 N`` above the pretension.
    """

    def __init__(self, period: float, modulo: int = 50, step: float = 0.02) -> None:
        if not (period > 0 and modulo >= 2 and step > 0):
            raise HubError(f"AnswerProbe: period {period} s, modulo {modulo}, step {step} N")
        self.period, self.modulo, self.step = float(period), int(modulo), float(step)
        self._base = np.array(arm.MIN_TENSION) + 2.0
        if np.any(self._base + step * modulo > arm.MAX_TENSION):
            raise HubError("AnswerProbe: the code does not fit under MAX_TENSION")

    def _code(self, t: float) -> int:
        return round(t / self.period) % self.modulo

    def __call__(self, state) -> tuple[np.ndarray, None]:
        tensions = self._base.copy()
        tensions[0] += self.step * self._code(state.t)
        return tensions, None

    def delays(self, hub: HubEmulator, since: float = -math.inf) -> np.ndarray:
        """Answer delays (s), shape (n,): for each feedback that left after ``since``
        (``time.monotonic``) and was answered, the first answering command's arrival at the hub
        minus the feedback's departure. Feedbacks not (yet) answered are left out."""
        return self.answers(hub, since)[:, 2]

    def answers(self, hub: HubEmulator, since: float = -math.inf) -> np.ndarray:
        """:meth:`delays` with their feedbacks, shape (n, 4): the feedback's departure
        (``time.monotonic``, s), its hub time (s), the answer's delay (s) and 1.0 where the
        hub's ``delay`` fault held the feedback back (else 0.0)."""
        left: dict[int, list[float]] = {}
        hub_time: dict[float, tuple[float, bool]] = {}
        for t, hub_ns, delayed in list(hub.sent_feedback):
            if t >= since:
                left.setdefault(self._code(hub_ns * 1e-9), []).append(t)
                hub_time[t] = (hub_ns * 1e-9, delayed)
        out = []
        answered = set()
        for rc in list(hub.received):
            if rc.t < since or not rc.accepted:
                continue
            x = (rc.command.tensions[0] - self._base[0]) / self.step
            if not -0.5 < x < self.modulo - 0.5:
                continue  # not the probe's command (the pretension of a disabled driver)
            code = round(x) % self.modulo
            sent = [t for t in left.get(code, ()) if t <= rc.t]
            if not sent or (code, sent[-1]) in answered:
                continue  # a repeat of an answered state (a cycle without a new feedback)
            answered.add((code, sent[-1]))
            hub_t, delayed = hub_time[sent[-1]]
            out.append((sent[-1], hub_t, rc.t - sent[-1], float(delayed)))
        return np.array(out, dtype=float).reshape(-1, 4)


def emulator_plant(rate_hz: float, effects: str = "none", seed: int = 0) -> Any:
    """The real MuJoCo plant of a hub at ``rate_hz`` (one step per cycle, physics at <= 0.5 ms).

    Args:
        effects: ``"none"`` (ideal) or ``"prototype"`` (``EffectsConfig.prototype()``).
        seed: seed of the effects' sensor noise.
    """
    from .effects import EffectsConfig
    from .plant import ArmPlant, PlantConfig

    if effects not in ("none", "prototype"):
        raise HubError(f"effects {effects!r}: expected none or prototype")
    dt = 1.0 / rate_hz
    fx = EffectsConfig.prototype() if effects == "prototype" else EffectsConfig()
    substeps = max(2, min(100, math.ceil(dt / 5e-4 - 1e-9)))
    return ArmPlant(PlantConfig(dt=dt, substeps=substeps, seed=seed, effects=fx))


def main(args: list[str] | None = None) -> None:
    """Console script: run the emulated hub on the real plant until Ctrl-C."""
    p = argparse.ArgumentParser(description="LTDM-Arm hub emulator (UDP, wire format v1)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback)")
    p.add_argument("--port", type=int, default=0, help="UDP port (0: ephemeral, printed)")
    p.add_argument("--rate", type=float, default=arm.CONTROL_RATE, help="cycle rate (Hz)")
    p.add_argument(
        "--command-timeout",
        type=float,
        default=None,
        help="command timeout (s; default 0.05, or 2.5 periods below 50 Hz)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of fault injection")
    p.add_argument("--drop", type=float, default=0.0, help="probability of dropping a feedback datagram")
    p.add_argument(
        "--effects",
        choices=("none", "prototype"),
        default="none",
        help="the plant's hardware-like effects: none (ideal) or prototype (EffectsConfig.prototype: "
        "latency, force loop, friction, noise, quantisation; what arm.yaml's compensation is set for)",
    )
    p.add_argument(
        "--log-size",
        type=int,
        default=1000,
        help="received commands kept for inspection (default 1000; a long log is a big heap, and "
        "the garbage collector's full passes over it held the hub silent for up to 0.1 s)",
    )
    ns = p.parse_args(args)
    if ns.log_size < 1:
        p.error(f"--log-size must be >= 1, got {ns.log_size}")
    cfg = HubConfig(
        host=ns.host,
        port=ns.port,
        rate_hz=ns.rate,
        command_timeout_s=ns.command_timeout,
        seed=ns.seed,
        log_size=ns.log_size,
    )
    hub = HubEmulator(emulator_plant(cfg.rate_hz, ns.effects, ns.seed), cfg)
    if ns.drop:
        hub.set_faults(drop=ns.drop)
    # As the nodes do (ltdm_msgs_py.ros.freeze_startup_heap): a full collection of the start-up
    # heap (MuJoCo, numpy) held the GIL ~70 ms, and the hub fell silent for as long (the driver
    # faults after 100 ms without feedback).
    freeze_startup_heap()
    hub.start()
    host, port = hub.address
    print(f"hub emulator listening on {host}:{port} at {cfg.rate_hz:g} Hz", flush=True)
    try:
        while hub.running:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        hub.stop()
        c = hub.counters
        print(f"cycles={c.cycles} commands={c.commands_accepted} invalid={c.rx_invalid}", flush=True)


if __name__ == "__main__":
    main()
