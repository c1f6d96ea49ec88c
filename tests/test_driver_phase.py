"""The driver's cycle is locked to the hub's datagrams: each feedback is answered when it arrives.

Real UDP on loopback, the hub emulator on the real plant, at 20 Hz so that a period (50 ms)
is far longer than this machine's scheduling noise. The in-process controller writes the hub
time of the state it answers into its command (channel 0), so the hub's logs
(``AnswerProbe.answers``) say, for every command, which feedback it answers and how long
after that feedback left.

No wall-clock limit on the machine: the figures are compared with each other within one run
(feedbacks the hub sent late against those it sent on time) and with the hub's own period
(a cycle locked to the hub answers within a small part of it; a free-running timer, at a
random phase, in half a period on the median; the fallback before 4d09dc8 answered the late
ones half a period late).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import enable_when_ready, wait_for
from ltdm_driver.core import DriverConfig, DriverCore
from ltdm_driver.safety import SafetyConfig, State
from ltdm_sim.hub_emulator import AnswerProbe, HubConfig, HubEmulator

RATE = 20.0
PERIOD = 1.0 / RATE
#: how late the hub sends half its feedbacks (s): 6 % of a period, jitter a fallback must allow
LATE = 0.003


@pytest.fixture
def link(frozen_heap):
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
        enable_when_ready(core)
        yield hub, core, probe
    finally:
        core.close()
        hub.stop()


def collect(link, n=120):
    """(on time, late): the answer delays (s) of feedbacks the hub sent on time and of those it
    sent ``LATE`` s late, as the hub logged them (not told apart by their departures against
    their hub times: on a loaded machine the scheduling noise is larger than ``LATE``)."""
    hub, core, probe = link
    since = time.monotonic()
    assert wait_for(lambda: len(probe.answers(hub, since)) >= n, timeout=120.0), (
        core.state,
        core.stats().get("fault_reason"),
        core.stats(),
        hub.counters,
    )
    assert core.state is State.ENABLED, core.stats()
    _, _, delay, delayed = probe.answers(hub, since).T
    late = delayed > 0.5
    return delay[~late], delay[late]


def test_each_feedback_is_answered_as_it_arrives_also_when_it_comes_late(link):
    """Half the feedbacks leave 3 ms late, and they are answered as they arrive, as the others.

    A cycle on a timer answers at its own phase (half a period on the median, and late ones
    sooner or a period later), and a fallback that fired one period after the previous cycle
    met a late feedback with a cycle that had nothing new: its answer waited half a period.
    """
    hub = link[0]
    hub.set_faults(delay=0.5, delay_s=LATE)
    on_time, late = collect(link)
    assert hub.counters.tx_delayed > 20 and late.size > 20 and on_time.size > 20, hub.counters
    # (the code before the fix: on time 0.9, 1.6 ms; late 0.7, 23.5 ms: half a period)
    summary = {k: np.percentile(d, [50, 75]) * 1e3 for k, d in (("on time", on_time), ("late", late))}  # ms
    assert np.percentile(on_time, 75) < 0.25 * PERIOD, summary  # locked to the hub, not to a timer
    assert np.percentile(late, 75) < 0.25 * PERIOD, summary  # the late ones too, not behind a cycle
