"""Safety layer units: command validation, configuration, the state machine and guards."""

from __future__ import annotations

import numpy as np
import pytest
from ltdm_driver.core import DriverConfig, DriverConfigError, DriverCore
from ltdm_driver.link import LinkError, UdpLink
from ltdm_driver.safety import (
    CommandError,
    SafetyConfig,
    SafetyConfigError,
    State,
    Supervisor,
    validate_tensions,
)

from ltdm_driver import DriverError
from ltdm_msgs_py import arm


def test_validate_tensions_accepts_limits_and_copies():
    t = np.array(arm.MIN_TENSION)
    out = validate_tensions(t)
    assert not out.flags.writeable and out is not t
    validate_tensions(arm.MAX_TENSION)


@pytest.mark.parametrize(
    "value, message",
    [
        (np.full(14, 5.0), "expected 15 values"),
        (np.full((15, 1), 5.0), "expected 15 values"),
        (["x"] * 15, "not numeric"),
        (np.r_[np.full(14, 5.0), np.nan], "wrist_ulnar_deviator = nan is not finite"),
        (np.r_[np.inf, np.full(14, 5.0)], "shoulder_flexor = inf is not finite"),
        (np.r_[np.full(3, 5.0), 1.0, np.full(11, 5.0)], "shoulder_abductor_2 = 1 N outside"),
        (np.array(arm.MAX_TENSION) + 0.5, "outside"),
    ],
)
def test_validate_tensions_rejects(value, message):
    with pytest.raises(CommandError, match=message):
        validate_tensions(value)
    assert issubclass(CommandError, DriverError)


def test_configs_reject_bad_values():
    with pytest.raises(SafetyConfigError, match="feedback_timeout_s"):
        SafetyConfig(feedback_timeout_s=0.0)
    with pytest.raises(SafetyConfigError, match="max_consecutive_lost"):
        SafetyConfig(max_consecutive_lost=0)
    with pytest.raises(SafetyConfigError, match="slew_limit"):
        SafetyConfig(slew_limit=float("nan"))
    with pytest.raises(DriverConfigError, match="rate_hz"):
        DriverConfig(rate_hz=2000.0)
    with pytest.raises(LinkError, match="hub_port"):
        UdpLink("127.0.0.1", 0)
    with pytest.raises(LinkError, match="not open"):
        UdpLink("127.0.0.1", 9).send(None, 0.0)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: SafetyConfig(late_window=2.5), "late_window=2.5: must be an integer"),
        (lambda: SafetyConfig(max_consecutive_lost=1.5), "max_consecutive_lost=1.5: must be an integer"),
        (lambda: SafetyConfig(max_send_errors=True), "must be an integer"),
        (lambda: DriverConfig(rate_hz="1000"), "rate_hz='1000': must be a number"),
        (lambda: DriverConfig(success_window=100.5), "success_window=100.5: must be an integer"),
        (lambda: DriverConfig(rate_hz=50.0), "late_after_s=0.005: not longer than a period"),
    ],
)
def test_configs_say_what_is_wrong_with_the_type(make, message):
    with pytest.raises((SafetyConfigError, DriverConfigError), match=message):
        make()


def test_configs_take_numpy_integers():
    assert SafetyConfig(late_window=np.int64(1000)).late_window == 1000
    assert DriverConfig(success_window=np.int64(50)).success_window == 50


def test_the_socket_binds_where_it_can_reach_the_hub():
    """A socket bound to loopback cannot send to a hub on the LAN: by default the driver binds
    loopback only for a hub on loopback (nothing is sent here)."""
    assert UdpLink("127.0.0.1", 9).bind_addr == ("127.0.0.1", 0)
    assert UdpLink("192.0.2.7", 9).bind_addr == ("0.0.0.0", 0)  # TEST-NET-1: never routed
    assert UdpLink("192.0.2.7", 9, "127.0.0.1", 5).bind_addr == ("127.0.0.1", 5)  # as asked


@pytest.mark.parametrize(
    ("host", "why"),
    [
        ("", "no hub address"),
        ("  ", "no hub address"),
        ("0.0.0.0", "not the unicast address of one hub"),  # Linux takes it for this host
        ("255.255.255.255", "not the unicast address of one hub"),
        ("224.0.0.1", "not the unicast address of one hub"),
        ("239.255.0.7", "not the unicast address of one hub"),
    ],
)
def test_a_hub_host_that_is_no_single_hub_is_refused(host, why):
    """Commands go to one hub: "any", broadcast and multicast addresses are refused before a
    socket exists (an empty host became 0.0.0.0, which Linux delivers to this machine)."""
    with pytest.raises(LinkError, match=why):
        UdpLink(host, 47100)
    with pytest.raises(DriverError, match=why):
        DriverCore(DriverConfig(hub_host=host))


def test_transitions_are_logged_and_estop_outranks_fault():
    seen = []
    sv = Supervisor(SafetyConfig(), on_transition=seen.append)
    assert sv.state is State.DISCONNECTED
    assert sv.transition(State.CONNECTED, "hello", 1.0)
    assert not sv.transition(State.CONNECTED, "again", 1.1)
    sv.transition(State.ESTOP, "button", 2.0)
    sv.fault("late", 3.0)  # ignored: e-stop outranks fault
    assert sv.state is State.ESTOP and sv.fault_reason == "button"
    assert [(t.old, t.new, t.reason) for t in seen] == [
        (State.DISCONNECTED, State.CONNECTED, "hello"),
        (State.CONNECTED, State.ESTOP, "button"),
    ]
    assert list(sv.log) == seen


def test_joint_guard_margin():
    sv = Supervisor(SafetyConfig(joint_margin=0.05))
    q = np.array(arm.JOINT_MID)
    assert sv.check_joints(q) is None
    q[3] = arm.JOINT_UPPER[3] + 0.04
    assert sv.check_joints(q) is None
    q[3] = arm.JOINT_UPPER[3] + 0.06
    assert "elbow_flexion" in sv.check_joints(q)


def test_late_window_limit():
    sv = Supervisor(SafetyConfig(late_limit=3, late_window=10))
    assert sv.note_feedback_timing(3, 5) is None
    assert sv.note_feedback_timing(0, 7) is None  # 2 of the 3 late ones slid out of the window
    assert sv.note_feedback_timing(1, 1) is None
    assert "late feedback" in sv.note_feedback_timing(3, 3)


def test_slew_limiter():
    sv = Supervisor(SafetyConfig(slew_limit=100.0))
    prev = np.full(15, 10.0)
    out, limited = sv.slew(np.full(15, 20.0), prev, 0.01)
    assert limited and np.allclose(out, 11.0)
    out, limited = sv.slew(np.full(15, 10.5), prev, 0.01)
    assert not limited and np.allclose(out, 10.5)
    # falling as rising: a drop to 0 N from 10 N is limited to 1 N in 10 ms, not a jump
    out, limited = sv.slew(np.full(15, 0.0), prev, 0.01)
    assert limited and np.allclose(out, 9.0)
    out, limited = sv.slew(np.full(15, 9.5), prev, 0.01)
    assert not limited and np.allclose(out, 9.5)
    off = Supervisor(SafetyConfig())
    out, limited = off.slew(np.full(15, 500.0), prev, 0.001)
    assert not limited and np.allclose(out, 500.0)
