"""Actuator/latency compensation: the predictor, the force-lag inverse and the length filter
do what they say, against the sim's own effects; off means the plain path; with the
prototype's effects and compensation on, DDILC learns in closed loop."""

import math

import numpy as np
import pytest

from ltdm_msgs_py import arm

pytest.importorskip("mujoco")
from ltdm_control.build import build_compensator, build_session, control_model, validate  # noqa: E402
from ltdm_control.compensation import CompensationError, Compensator  # noqa: E402
from ltdm_control.session import drive  # noqa: E402
from ltdm_sim.effects import Effects, EffectsConfig  # noqa: E402
from ltdm_sim.plant import ArmPlant, PlantConfig  # noqa: E402

from ltdm_control import ControlError  # noqa: E402

DT = arm.CONTROL_PERIOD
N = arm.N_MUSCLES


def test_predictor_extrapolates_lengths_by_predict_time():
    c = Compensator(predict_time=0.004)
    rng = np.random.default_rng(1)
    l, v = 0.3 + 0.01 * rng.standard_normal(N), 0.05 * rng.standard_normal(N)
    np.testing.assert_allclose(c.lengths(l, v), l + 0.004 * v, rtol=0, atol=1e-15)
    off = Compensator()
    assert not off.active and off.lengths(l, v) is l


def test_force_lag_inverse_makes_the_sims_motor_deliver_the_wanted_tension():
    # The sim's own first-order force loop (ltdm_sim.effects), 5 ms, no other effect.
    eff = Effects(EffectsConfig(force_lag_tau=0.005), DT, seed=0)
    eff_plain = Effects(EffectsConfig(force_lag_tau=0.005), DT, seed=0)
    eff.motor_tension[:] = eff_plain.motor_tension[:] = 40.0  # settled at the first wanted tension
    comp = Compensator(force_lag_tau=0.005, lead_limit=1e4)
    comp.reset(eff.motor_tension)
    t = np.arange(400) * DT
    wanted = 40.0 + 20.0 * np.sin(2 * np.pi * 5.0 * t)[:, None] * np.linspace(0.5, 1.0, N)[None]
    delivered = np.empty_like(wanted)
    plain = np.empty_like(wanted)
    for i, w in enumerate(wanted):
        delivered[i] = eff.command_to_motor_tension(comp.command(w))
        plain[i] = eff_plain.command_to_motor_tension(w)
    # Exact inverse: what the motor delivers is what was wanted (from the first step on).
    np.testing.assert_allclose(delivered, wanted, rtol=0, atol=1e-9)
    # Without it the 5 ms lag costs ~9 degrees of phase at 5 Hz: ~ 2 pi f tau A = 3 N of error.
    assert np.abs(plain[100:] - wanted[100:]).max() > 2.0
    np.testing.assert_allclose(comp.motor_tension, eff.motor_tension, rtol=0, atol=1e-9)


def test_lead_is_bounded_clipped_to_the_cable_limits_and_does_not_wind_up():
    comp = Compensator(force_lag_tau=0.005, lead_limit=30.0)
    eff = Effects(EffectsConfig(force_lag_tau=0.005), DT, seed=0)
    comp.reset(eff.motor_tension)
    step = np.full(N, 200.0)
    cmds = []
    for _ in range(60):
        c = comp.command(step)
        assert (
            np.all(c - step <= 30.0 + 1e-12) and np.all(c >= arm.MIN_TENSION) and np.all(c <= arm.MAX_TENSION)
        )
        cmds.append(c)
        eff.command_to_motor_tension(c)
    assert cmds[0][0] == pytest.approx(230.0)  # the lead saturates on a big step
    # The model follows the command actually sent, so it agrees with the motor: no wind-up,
    # no overshoot once the step is reached.
    np.testing.assert_allclose(comp.motor_tension, eff.motor_tension, rtol=0, atol=1e-9)
    assert np.all(eff.motor_tension <= 200.0 + 1e-9) and np.all(eff.motor_tension > 199.0)
    assert np.all(np.abs(cmds[-1] - 200.0) < 1.0)
    # A wanted tension above the cable's limit is clipped, not led further.
    hi = comp.command(np.asarray(arm.MAX_TENSION) + 100.0)
    np.testing.assert_array_equal(hi, arm.MAX_TENSION)


def test_late_periods_advance_the_force_loop_model_and_the_filter_by_the_time_passed():
    """After late periods the force-loop model has seen the last command held; the length
    filter integrates the velocity over all of them."""
    rng = np.random.default_rng(4)
    held, stepped = Compensator(force_lag_tau=0.005), Compensator(force_lag_tau=0.005)
    t0 = np.full(N, 60.0)
    for c in (held, stepped):
        c.reset(t0)
    want = t0 + 40.0 * rng.random(N)
    c_sent = held.command(want)
    stepped.command(want)
    held.hold(4)  # the hub kept c_sent 4 periods more
    for _ in range(4):  # the model stepped by hand with the same command
        stepped.motor_tension += stepped.gain * (c_sent - stepped.motor_tension)
    np.testing.assert_allclose(held.motor_tension, stepped.motor_tension, rtol=1e-12)
    assert np.all(np.abs(held.motor_tension - c_sent) < np.abs(t0 - c_sent))
    held.hold(0)  # nothing
    np.testing.assert_allclose(held.motor_tension, stepped.motor_tension, rtol=1e-12)
    # a receiver that sustains the command without its lead (the local term): toward the wanted
    sus = Compensator(force_lag_tau=0.005)
    sus.sustains = True
    sus.reset(t0)
    c_sent = sus.command(want)
    before = sus.motor_tension.copy()
    sus.hold(3)
    np.testing.assert_allclose(
        sus.motor_tension, before + (1 - (1 - sus.gain) ** 3) * (want - before), rtol=1e-12
    )
    assert not np.allclose(c_sent, want)  # (there was a lead to leave out)
    # the filter: a length moving at constant speed is followed exactly across a gap of 5
    f = Compensator(length_filter=0.02)
    v = 0.03 * rng.standard_normal(N)
    l0 = 0.3 + 0.01 * rng.random(N)
    f.filter_lengths(l0, v)
    f.filter_lengths(l0 + v * DT, v)
    out = f.filter_lengths(l0 + 6 * v * DT, v, periods=5)
    np.testing.assert_allclose(out, l0 + 6 * v * DT, rtol=0, atol=1e-12)
    # and a measured length off the integrated one is blended in as over 5 single periods
    prev = out.copy()
    off = l0 + 11 * v * DT + 1e-5
    got = f.filter_lengths(off, v, periods=5)
    integrated = prev + 0.5 * DT * 5 * (v + v)
    np.testing.assert_allclose(got, integrated + (1 - (1 - f.blend) ** 5) * (off - integrated), rtol=1e-12)


def test_length_filter_removes_quantisation_without_lag():
    comp = Compensator(length_filter=0.02)
    t = np.arange(2000) * DT
    w = 2 * np.pi * 1.0
    true_l = 0.3 + 0.01 * np.sin(w * t)[:, None] * np.ones(N)
    true_v = 0.01 * w * np.cos(w * t)[:, None] * np.ones(N)
    step = arm.SPOOL_RADIUS * 2 * np.pi / 4096  # the prototype's motor encoder, 15 um of cable
    quant = np.round(true_l / step) * step
    out = np.array([comp.filter_lengths(q, v).copy() for q, v in zip(quant, true_v, strict=True)])
    rms_raw = np.sqrt(np.mean((quant[200:] - true_l[200:]) ** 2))  # ~ step / sqrt(12)
    rms_f = np.sqrt(np.mean((out[200:] - true_l[200:]) ** 2))
    assert rms_raw > 0.25 * step and rms_f < 0.35 * rms_raw, (rms_raw, rms_f)
    assert np.abs(out[200:] - true_l[200:]).max() < 0.2 * step
    # No lag: a consistent signal passes unchanged (trapezoid-integrated velocity of a ramp).
    comp.restart_filter()
    ramp = 0.3 + 0.02 * t[:100, None] * np.ones(N)
    for i in range(100):
        lh = comp.filter_lengths(ramp[i], np.full(N, 0.02))
    np.testing.assert_allclose(lh, ramp[-1], rtol=0, atol=1e-12)
    l0 = ramp[0]
    assert Compensator().filter_lengths(l0, l0) is l0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"predict_time": -1e-3},
        {"force_lag_tau": math.nan},
        {"length_filter": -0.1},
        {"lead_limit": -1.0},
        {"dt": 0.0},
        {"lower": np.zeros(3), "upper": np.ones(4)},
    ],
)
def test_bad_parameters_raise_a_compensation_error(kwargs):
    with pytest.raises(CompensationError):
        Compensator(**kwargs)


def test_bad_inputs_and_values_are_specific_errors():
    comp = Compensator(force_lag_tau=0.005)
    with pytest.raises(CompensationError, match="before reset"):
        comp.command(np.full(N, 10.0))
    with pytest.raises(CompensationError, match="shape"):
        comp.reset(np.zeros(3))
    with pytest.raises(ControlError, match="predict_time"):
        validate({"compensation.predict_time": 0.5})
    with pytest.raises(CompensationError, match="force_lag_tau"):
        Compensator.from_params({"compensation.force_lag_tau": -1})
    assert issubclass(CompensationError, ControlError)


def test_off_by_default_and_the_session_keeps_its_plain_path():
    assert not build_compensator({}).active
    model = control_model()
    s = build_session({"trajectory.duration": 1.0}, model=model)
    assert s.compensator is None
    on = build_session(
        {"trajectory.duration": 1.0, "compensation.predict_time": 0.004, "compensation.length_filter": 0.02},
        model=model,
    )
    assert on.compensator is not None and on.compensator.predict_time == 0.004


def _trials(values, effects, iterations=3):
    model = control_model()
    s = build_session(
        dict(values, **{"experiment.iterations": iterations, "experiment.return_mode": "reset"}), model=model
    )
    plant = ArmPlant(PlantConfig(effects=effects))
    m = plant.reset(s.q0)
    s.start()
    drive(s, plant, m)
    return [r["mean_mm"] for r in s.summaries], s


COMP_ON = {
    "compensation.predict_time": 0.004,
    "compensation.force_lag_tau": 0.005,
    "compensation.length_filter": 0.02,
}


def test_ddilc_learns_through_latency_and_force_lag_with_compensation():
    # The prototype's command path (2 periods of latency, 5 ms force loop) on a shortened trial.
    # Without compensation the arm is not held at all (hundreds of mm, see docs/robustness.md).
    vals = dict(COMP_ON, **{"trajectory.duration": 10.0, "trajectory.fraction": 0.4})
    errs, s = _trials(vals, EffectsConfig(latency_steps=2, force_lag_tau=0.005))
    assert s.compensator.active
    assert errs[2] < errs[1] < errs[0] and errs[2] < 0.6 * errs[0], errs
    assert max(errs) < 40.0 and errs[2] < 12.0, errs


def test_ddilc_learns_on_the_whole_prototype_preset_with_compensation():
    vals = dict(COMP_ON, **{"trajectory.duration": 10.0, "trajectory.fraction": 0.4})
    errs, _ = _trials(vals, EffectsConfig.prototype())
    assert errs[2] < errs[0] and errs[1] < errs[0] and errs[2] < 0.6 * errs[0], errs
    assert max(errs) < 40.0 and errs[2] < 12.0, errs
