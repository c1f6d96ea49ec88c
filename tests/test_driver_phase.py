"""The driver's cycle is locked to the hub's datagrams: each feedback is answered when it arrives.

Real UDP on loopback, the hub emulator on the real plant, at 50 Hz so that the figures are
far from this machine's scheduling noise (a period is 20 ms). The in-process controller
writes the hub time of the state it answers into its command (channel 0), so the hub's logs
(``AnswerProbe.delays``) say, for every command, which feedback it answers and how long
after that feedback left.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import wait_for
from ltdm_driver.core import DriverConfig, DriverCore
from ltdm_driver.safety import SafetyConfig, State
from ltdm_sim.hub_emulator import AnswerProbe, HubConfig, HubEmulator

RATE = 50.0
PERIOD = 1.0 / RATE
#: an answer within this long of its feedback leaving counts as locked (s): a tenth of a period
LOCKED = 0.1 * PERIOD


@pytest.fixture
def link():
    hub = HubEmulator(None, HubConfig(rate_hz=RATE, seed=5)).start()
    core = DriverCore(
        DriverConfig(
            hub_port=hub.address[1],
            rate_hz=RATE,
            late_after_s=2.5 * PERIOD,
            safety=SafetyConfig(feedback_timeout_s=1.0, command_timeout_s=0.5),
        )
    )
    probe = AnswerProbe(PERIOD)
    core.controller = probe
    core.start()
    try:
        assert wait_for(lambda: core.state is State.CONNECTED and core.latest is not None, 30.0), core.stats()
        ok, why = core.enable(True)
        assert ok, why
        yield hub, core, probe
    finally:
        core.close()
        hub.stop()


def collect(link, n=120):
    hub, core, probe = link
    since = time.monotonic()
    assert wait_for(lambda: probe.delays(hub, since).size >= n, timeout=60.0), (core.stats(), hub.counters)
    assert core.state is State.ENABLED, core.stats()
    return probe.delays(hub, since)


def test_each_feedback_is_answered_as_it_arrives(link):
    d = collect(link)
    assert np.mean(d < LOCKED) >= 0.75, np.percentile(d, [10, 50, 90]) * 1e3


def test_the_lock_follows_feedbacks_that_come_late(link):
    """Half the feedbacks leave 3 ms late (15 % of a period) and each is still answered at once.

    A cycle on a timer, or a fallback that fires one period after the previous cycle, would
    send its command before such a feedback arrives and answer it only later (a timer cannot
    be within 2 ms of two arrival phases 3 ms apart).
    """
    hub = link[0]
    hub.set_faults(delay=0.5, delay_s=0.003)
    d = collect(link)
    assert hub.counters.tx_delayed > 20, hub.counters
    assert np.mean(d < LOCKED) >= 0.75, np.percentile(d, [10, 50, 90]) * 1e3
