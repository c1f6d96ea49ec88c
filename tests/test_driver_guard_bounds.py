"""The safety layer's guards at their exact bounds.

The measured-tension band [-tension_margin, MAX_TENSION + tension_margin] of every channel
at the configured margin, the joint band [JOINT_LOWER - joint_margin, JOINT_UPPER +
joint_margin] on both sides of every joint, and the lost-feedback guard at exactly
``max_consecutive_lost`` packets lost in a row (limit - 1: no fault), against a hub driven
by hand over real UDP on loopback (the driver's clock passed in; sockets waited on with
select, never a fixed sleep). The other tests check these guards only far beyond their
bounds.
"""

from __future__ import annotations

import select
import socket
import time

import numpy as np
import pytest
from ltdm_driver.core import DriverConfig, DriverCore
from ltdm_driver.safety import SafetyConfig, State, Supervisor

from ltdm_msgs_py import arm, wire

EPS = 1e-6  # well below 1 N / 1 mrad, well above rounding at these magnitudes


@pytest.mark.parametrize("margin", [0.0, 5.0, 50.0])
def test_measured_tension_guard_band_is_exact_on_both_sides_of_every_channel(margin):
    sv = Supervisor(SafetyConfig(tension_margin=margin))
    hi = np.asarray(arm.MAX_TENSION, float)
    for i in range(arm.N_MUSCLES):
        t = np.array(arm.MIN_TENSION, float)
        for inside in (-margin + EPS, -margin, hi[i] + margin, hi[i] + margin - EPS):
            t[i] = inside
            assert sv.check_tensions(t) is None, (i, inside)
        for outside in (-margin - EPS, hi[i] + margin + EPS, -margin - 0.5, hi[i] + margin + 0.5):
            t[i] = outside
            why = sv.check_tensions(t)
            assert why is not None and arm.MUSCLE_NAMES[i] in why, (i, outside)


@pytest.mark.parametrize("margin", [0.0, 0.05, 0.1])
def test_joint_guard_band_is_exact_on_both_sides_of_every_joint(margin):
    sv = Supervisor(SafetyConfig(joint_margin=margin))
    lo, hi = np.asarray(arm.JOINT_LOWER, float), np.asarray(arm.JOINT_UPPER, float)
    for j in range(arm.N_JOINTS):
        q = np.array(arm.JOINT_MID, float)
        for inside in (lo[j] - margin + EPS, hi[j] + margin - EPS):
            q[j] = inside
            assert sv.check_joints(q) is None, (j, inside)
        for outside in (lo[j] - margin - EPS, hi[j] + margin + EPS):
            q[j] = outside
            why = sv.check_joints(q)
            assert why is not None and arm.JOINT_NAMES[j] in why, (j, outside)


class Hub:
    """A hub driven by hand over real UDP: it answers HELLO and sends the feedbacks the test asks for."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.session = 0xABC0001
        self.peer = None
        self.seq = 0

    def hello(self, timeout=10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if select.select([self.sock], [], [], 0.1)[0]:
                data, self.peer = self.sock.recvfrom(4096)
                pkt = wire.decode(data)
                if isinstance(pkt, wire.Hello):
                    return pkt
        raise AssertionError("no HELLO")

    def ack(self, host_session):
        ack = wire.HelloAck(self.session, self.seq, 0, 1, host_session, "raw hub", rate_hz=1000)
        self.sock.sendto(ack.encode(), self.peer)
        self.seq += 1

    def feedback(self):
        s = self.seq
        fb = wire.Feedback(
            self.session, s, wire.NO_ECHO, 0, s * 1_000_000, 0, 0,
            np.array(arm.MIN_TENSION), np.zeros(15), np.zeros(15),
            np.array(arm.JOINT_MID), np.zeros(7), [0] * 15,
        )  # fmt: skip
        self.sock.sendto(fb.encode(), self.peer)
        self.seq = (s + 1) & 0xFFFFFFFF


def _take(core, now):
    assert select.select([core.link.fileno()], [], [], 10.0)[0], "the datagram never arrived"
    now += 0.001
    core.step(now)
    assert core._took_feedback
    return now


@pytest.mark.parametrize("limit", [3, 20])
def test_loss_guard_trips_at_exactly_the_limit(limit):
    hub = Hub()
    safety = SafetyConfig(max_consecutive_lost=limit, feedback_timeout_s=1.0)
    core = DriverCore(DriverConfig(hub_port=hub.port, safety=safety))
    core.open()
    try:
        now = 100.0
        core.step(now)
        hub.ack(hub.hello().session)
        deadline = time.monotonic() + 10.0
        while core.state is not State.CONNECTED:
            assert time.monotonic() < deadline
            select.select([core.link.fileno()], [], [], 0.01)
            now += 0.001
            core.step(now)
        hub.feedback()
        now = _take(core, now)
        hub.seq += limit - 1  # limit - 1 feedbacks lost in a row: no fault
        hub.feedback()
        now = _take(core, now)
        assert core.state is State.CONNECTED, core.safety.fault_reason
        assert core.link.stats.max_gap == limit - 1
        hub.seq += limit  # limit lost in a row: FAULT
        hub.feedback()
        now = _take(core, now)
        assert core.state is State.FAULT
        assert f"{limit} consecutive feedback packets lost" in core.safety.fault_reason
    finally:
        core.close()
        hub.sock.close()
