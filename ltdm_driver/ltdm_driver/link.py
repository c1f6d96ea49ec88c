"""The UDP link to the hub: one socket, the wire codec, and honest link statistics.

:class:`UdpLink` sends packets to the configured hub address and receives
datagrams. Only datagrams whose source is exactly the hub's (address, port)
count; others are dropped and counted (``rx_foreign_source``). Feedback is
filtered by sequence number: duplicates and out-of-order (older) packets are
dropped and counted, gaps count as lost. It measures the command -> feedback
round trip (time from sending command ``n`` to the first feedback echoing
``n``), the feedback inter-arrival jitter and late feedback (a gap longer than
``late_after_s``).

No safety decisions here: :class:`ltdm_driver.core.DriverCore` makes them
from what this returns. Times are ``time.monotonic()`` seconds.
"""

from __future__ import annotations

import ipaddress
import select
import socket
from dataclasses import dataclass

import numpy as np
from ltdm_msgs_py.errors import WireError

from ltdm_msgs_py import wire

from . import DriverError


class LinkError(DriverError):
    """The link could not be opened or used (bad address, port in use, closed socket)."""


_RING = 4096  # samples kept for latency/jitter statistics
#: Datagrams one :meth:`UdpLink.receive` reads at most: a flood (from anywhere) cannot hold a
#: control cycle, and its watchdogs, for longer than this many reads; the rest wait their turn.
MAX_DATAGRAMS_PER_RECEIVE = 256


@dataclass
class LinkStats:
    """Counters since open (plain data; see :meth:`UdpLink.summary` for percentiles)."""

    tx_packets: int = 0
    tx_commands: int = 0
    tx_errors: int = 0
    rx_datagrams: int = 0
    rx_valid: int = 0
    rx_foreign_source: int = 0
    rx_corrupt: int = 0
    rx_duplicate: int = 0
    rx_out_of_order: int = 0
    rx_wrong_session: int = 0
    rx_unexpected_type: int = 0
    lost: int = 0
    late: int = 0
    max_gap: int = 0
    last_error: str = ""


#: After a resumed association (:meth:`UdpLink.associate`), a feedback numbered more than this
#: many before the last one accepted is a hub that numbers afresh, not an old datagram (1 s of
#: feedback at 1 kHz: far older than any the network holds back).
RENUMBERED_AFTER = 1000


class UdpLink:
    """UDP socket to the hub.

    Args:
        hub_host, hub_port: the hub's address (datagrams from anywhere else are dropped).
        bind_host, bind_port: local address (port 0: ephemeral). An empty ``bind_host`` picks
            127.0.0.1 for a hub on loopback and all interfaces (0.0.0.0) for any other: a socket
            bound to loopback cannot send to a hub on the LAN (every send fails with EINVAL).
        late_after_s: a feedback arriving more than this after the previous one counts as late (s).
    """

    def __init__(
        self,
        hub_host: str,
        hub_port: int,
        bind_host: str = "",
        bind_port: int = 0,
        late_after_s: float = 0.003,
    ) -> None:
        if not 1 <= int(hub_port) <= 65535:
            raise LinkError(f"hub_port={hub_port}: not a UDP port")
        if not 0 <= int(bind_port) <= 65535:
            raise LinkError(f"bind_port={bind_port}: not a UDP port")
        if not hub_host.strip():
            raise LinkError("hub_host '': no hub address (the empty host would be 0.0.0.0)")
        try:
            self.hub_addr = (socket.gethostbyname(hub_host), int(hub_port))
        except OSError as exc:
            raise LinkError(f"hub_host {hub_host!r}: {exc}") from None
        ip = ipaddress.ip_address(self.hub_addr[0])
        if ip.is_unspecified or ip.is_multicast or ip == ipaddress.IPv4Address("255.255.255.255"):
            # commands must reach one hub: "any" (the Linux kernel takes 0.0.0.0 for this host),
            # a multicast group or the broadcast address would send them to whoever listens
            raise LinkError(f"hub_host {hub_host!r} ({ip}): not the unicast address of one hub")
        if not bind_host:
            bind_host = "127.0.0.1" if ipaddress.ip_address(self.hub_addr[0]).is_loopback else "0.0.0.0"
        self.bind_addr = (bind_host, int(bind_port))
        self.late_after_s = float(late_after_s)
        self._sock: socket.socket | None = None
        self.stats = LinkStats()
        self.hub_session: int | None = None
        self._last_seq: int | None = None
        self._last_hub_ns: int | None = None  # hub_time_ns of the last feedback accepted
        self._resumed = False  # associate(resume=True), no feedback accepted since
        self._last_arrival: float | None = None
        self._sent_at = np.full(_RING, np.nan)  # send time of command seq % _RING
        self._sent_seq = np.full(_RING, -1, dtype=np.int64)
        self._last_echo: int | None = None
        self._rtt = np.full(_RING, np.nan)
        self._n_rtt = 0
        self._gaps = np.full(_RING, np.nan)
        self._n_gaps = 0
        #: the most feedback packets lost in a row before one accepted in the last receive()
        self.worst_gap = 0

    # ----- socket --------------------------------------------------------------------------------------

    def open(self) -> None:
        if self._sock is not None:
            return
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind(self.bind_addr)
        except OSError as exc:
            sock.close()
            raise LinkError(f"cannot bind {self.bind_addr[0]}:{self.bind_addr[1]}: {exc}") from None
        sock.setblocking(False)
        self._sock = sock

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a datagram; True if one is waiting (False if closed)."""
        sock = self._sock
        if sock is None:
            return False
        try:
            readable, _, _ = select.select([sock], [], [], max(timeout, 0.0))
        except (OSError, ValueError):  # closed meanwhile by another thread
            return False
        return bool(readable)

    @property
    def local_address(self) -> tuple[str, int]:
        if self._sock is None:
            raise LinkError("the link is not open")
        return self._sock.getsockname()[:2]

    def fileno(self) -> int:
        if self._sock is None:
            raise LinkError("the link is not open")
        return self._sock.fileno()

    # ----- session ---------------------------------------------------------------------------------------

    def associate(self, hub_session: int, resume: bool = False) -> None:
        """Accept feedback of this hub session from now on (sequence numbering restarts).

        ``resume``: the same session again, confirmed after a quiet link. Its numbers are meant
        to run on, but a hub that restarted them must not have every feedback dropped until
        they pass the old ones: a feedback numbered at or before the last one accepted is
        taken if its hub time is later than that one's (a hub that renumbered, its clock
        running on), or if its number is more than :data:`RENUMBERED_AFTER` back (a hub that
        rebooted, clock and numbers from 0, its session id kept); a replayed or delayed old
        feedback, a few hundred back at an older hub time, is not. The numbering goes on from
        the one taken.
        """
        resume = resume and hub_session == self.hub_session and self._last_hub_ns is not None
        self.hub_session = hub_session
        self._resumed = resume
        if not resume:
            self._last_seq = None
            self._last_hub_ns = None
        self._last_arrival = None
        self._last_echo = None

    def dissociate(self) -> None:
        self.hub_session = None

    # ----- transmit --------------------------------------------------------------------------------------

    def send(self, packet, now: float) -> bool:
        """Send one packet to the hub; False (and counted) if the OS refused it."""
        if self._sock is None:
            raise LinkError("the link is not open")
        data = packet.encode()
        try:
            self._sock.sendto(data, self.hub_addr)
        except OSError as exc:
            self.stats.tx_errors += 1
            self.stats.last_error = f"send: {exc}"
            return False
        self.stats.tx_packets += 1
        if isinstance(packet, wire.Command):
            self.stats.tx_commands += 1
            k = packet.seq % _RING
            self._sent_at[k] = now
            self._sent_seq[k] = packet.seq
        return True

    # ----- receive ---------------------------------------------------------------------------------------

    def receive(self, now: float) -> tuple[list, list[int]]:
        """Read the waiting datagrams (at most :data:`MAX_DATAGRAMS_PER_RECEIVE`).

        Returns:
            (packets, foreign_sessions): the accepted packets in arrival order
            (HelloAck, Heartbeat, and Feedback of the associated session that
            are newer than any before), and the session ids of well-formed
            feedback from the hub address with a session other than the
            associated one (a hub restart, when non-empty).
        """
        if self._sock is None:
            raise LinkError("the link is not open")
        out: list = []
        foreign: list[int] = []
        self.worst_gap = 0
        st = self.stats
        for _ in range(MAX_DATAGRAMS_PER_RECEIVE):
            try:
                data, addr = self._sock.recvfrom(wire.MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. ICMP port unreachable surfaced as ECONNREFUSED
                st.last_error = f"recv: {exc}"
                break
            st.rx_datagrams += 1
            if addr[:2] != self.hub_addr:
                st.rx_foreign_source += 1
                continue
            try:
                pkt = wire.decode(data)
            except WireError as exc:
                st.rx_corrupt += 1
                st.last_error = str(exc)
                continue
            if isinstance(pkt, wire.Feedback):
                if pkt.session != self.hub_session:
                    st.rx_wrong_session += 1
                    foreign.append(pkt.session)
                    continue
                gap = 0
                if self._last_seq is not None:
                    d = wire.seq_distance(pkt.seq, self._last_seq)
                    if d == 0:
                        st.rx_duplicate += 1
                        continue
                    if d < 0 and not (
                        self._resumed and (pkt.hub_time_ns > self._last_hub_ns or d < -RENUMBERED_AFTER)
                    ):
                        st.rx_out_of_order += 1
                        continue
                    gap = max(d - 1, 0)  # (a resumed hub's numbers started again: no count)
                    st.lost += gap
                    st.max_gap = max(st.max_gap, gap)
                self._last_seq, self._last_hub_ns, self._resumed = pkt.seq, pkt.hub_time_ns, False
                self.worst_gap = max(self.worst_gap, gap)
                if self._last_arrival is not None:
                    dt = now - self._last_arrival
                    self._gaps[self._n_gaps % _RING] = dt
                    self._n_gaps += 1
                    if dt > self.late_after_s:
                        st.late += 1
                self._last_arrival = now
                self._record_echo(pkt.command_seq, now)
            elif not isinstance(pkt, (wire.HelloAck, wire.Heartbeat)):
                st.rx_unexpected_type += 1
                continue
            st.rx_valid += 1
            out.append(pkt)
        return out, foreign

    def _record_echo(self, cseq: int, now: float) -> None:
        if cseq == 0xFFFFFFFF:
            return
        if self._last_echo is not None and not wire.seq_newer(cseq, self._last_echo):
            return
        self._last_echo = cseq
        k = cseq % _RING
        if self._sent_seq[k] == cseq:
            self._rtt[self._n_rtt % _RING] = now - self._sent_at[k]
            self._n_rtt += 1

    # ----- statistics ------------------------------------------------------------------------------------

    def latencies(self) -> np.ndarray:
        """The most recent round-trip samples (s), shape (<= 4096,), oldest first."""
        n = min(self._n_rtt, _RING)
        idx = (np.arange(self._n_rtt - n, self._n_rtt)) % _RING
        return self._rtt[idx].copy()

    def intervals(self) -> np.ndarray:
        """The most recent feedback inter-arrival intervals (s), oldest first."""
        n = min(self._n_gaps, _RING)
        idx = (np.arange(self._n_gaps - n, self._n_gaps)) % _RING
        return self._gaps[idx].copy()

    def summary(self) -> dict[str, float]:
        """Counters plus round-trip percentiles and jitter (s) over the recent window."""
        s = dict(vars(self.stats))
        rtt = self.latencies()
        gaps = self.intervals()
        s["rtt_samples"] = int(rtt.size)
        for name, q in (("rtt_p50", 50), ("rtt_p99", 99)):
            s[name] = float(np.percentile(rtt, q)) if rtt.size else float("nan")
        s["rtt_max"] = float(rtt.max()) if rtt.size else float("nan")
        s["interval_mean"] = float(gaps.mean()) if gaps.size else float("nan")
        s["jitter"] = float(gaps.std()) if gaps.size > 1 else float("nan")
        return s
