"""The plant: tensions in, measurements out; statics, determinism and each hardware-like effect."""

import dataclasses
import inspect
import math

import mujoco
import numpy as np
import pytest
from ltdm_sim.effects import EffectsConfig
from ltdm_sim.model import EE_SITE
from ltdm_sim.plant import ArmPlant, Measurement, PlantConfig
from scipy.optimize import lsq_linear

from ltdm_msgs_py import arm
from ltdm_sim import SimError

PRE = np.array(arm.MIN_TENSION)


def holding_tensions(plant, q):
    """Tensions in [PRETENSION, max] that balance gravity (and the payload) at q (statics)."""
    A = -plant.moment_arms_at(q).T
    sol = lsq_linear(A, plant.holding_torque_at(q), bounds=(arm.MIN_TENSION, arm.MAX_TENSION), tol=1e-12)
    return sol.x


def run(plant, cmd, n):
    m = None
    for _ in range(n):
        m = plant.step(cmd)
    return m


@pytest.fixture(scope="module")
def plant():
    return ArmPlant()


# -- configuration and input validation ---------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dt": 0.0}, "dt"),
        ({"dt": float("nan")}, "dt"),
        ({"substeps": 0}, "substeps"),
        ({"substeps": 2.5}, "substeps"),
        ({"payload": -0.1}, "payload"),
        ({"payload": 100.0}, "payload"),
        ({"payload": float("inf")}, "payload"),
        ({"seed": -1}, "seed"),
        ({"effects": {"angle_noise_std": 1.0}}, "EffectsConfig"),
    ],
)
def test_bad_config_is_rejected(kwargs, match):
    with pytest.raises(SimError, match=match):
        PlantConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"angle_noise_std": -1.0}, "angle_noise_std"),
        ({"force_lag_tau": float("nan")}, "force_lag_tau"),
        ({"latency_steps": 1.5}, "latency_steps"),
        ({"latency_steps": -1}, "latency_steps"),
        ({"friction_mu_phi": 5.0}, "friction_mu_phi"),
    ],
)
def test_bad_effects_are_rejected(kwargs, match):
    with pytest.raises(SimError, match=match):
        EffectsConfig(**kwargs)
    with pytest.raises(SimError, match="unknown effects"):
        EffectsConfig.from_mapping({"no_such_effect": 1.0})
    with pytest.raises(
        SimError, match="friction_v0 is no more: the sheath friction is MuJoCo.s tendon friction loss"
    ):  # the old smooth law's band
        EffectsConfig.from_mapping({"friction_v0": 0.002})


def test_bad_commands_and_postures_are_rejected(plant):
    plant.reset()
    with pytest.raises(SimError, match=r"shape \(15,\)"):
        plant.step(np.zeros(14))
    with pytest.raises(SimError, match="finite"):
        plant.step(np.full(15, np.nan))
    with pytest.raises(SimError, match="15 numbers"):
        plant.step("abc")
    with pytest.raises(SimError, match="shoulder_flexion"):
        plant.reset(np.array([0.5, 0.5, 0.5, 0.5, 0.5, 0.0, 0.0]))
    with pytest.raises(SimError, match=r"shape \(7,\)"):
        plant.reset(np.zeros(6))
    with pytest.raises(SimError, match="payload"):
        plant.set_payload(-1.0)


# -- measurements -----------------------------------------------------------------------------


def test_measurement_is_a_frozen_dataclass_of_its_fields(plant):
    # Measurement has its own fast __init__ (init=False): one argument per field, in field order,
    # and the dataclass behaviour (frozen, eq, repr, replace) of the generated one.
    names = [f.name for f in dataclasses.fields(Measurement)]
    params = list(inspect.signature(Measurement.__init__).parameters)[1:]
    assert params == names
    m = plant.reset()
    assert list(vars(m)) == names
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.t = 1.0
    again = Measurement(**{n: getattr(m, n) for n in names})
    assert repr(again) == repr(m)
    later = dataclasses.replace(m, t=2.0)
    assert later.t == 2.0 and later.q is m.q


def test_measurement_is_consistent_with_the_model(plant):
    m0 = plant.reset()
    assert isinstance(m0, Measurement) and m0.t == 0.0
    np.testing.assert_allclose(m0.q, arm.JOINT_MID)
    np.testing.assert_allclose(m0.qd, 0.0)
    np.testing.assert_allclose(m0.tension, PRE)
    rng = np.random.default_rng(1)
    prev = m0
    cmd = PRE + rng.uniform(0, 40, 15)
    for k in range(1, 31):
        m = plant.step(cmd)
        assert m.t == pytest.approx(k * plant.dt)
        np.testing.assert_allclose(m.muscle_length, plant.muscle_lengths_at(m.q), atol=1e-12)
        np.testing.assert_allclose(m.ee_pos, plant.ee_pos_at(m.q), atol=1e-12)
        np.testing.assert_allclose(
            m.muscle_length, arm.MUSCLE_LENGTH_AT_ZERO - arm.SPOOL_RADIUS * m.motor_pos, atol=1e-12
        )
        np.testing.assert_allclose(m.muscle_velocity, plant.moment_arms_at(m.q) @ m.qd, atol=1e-9)
        # velocities agree with the change of the lengths over the period (semi-implicit Euler
        # moves the positions with the substeps' end velocities, hence the loose tolerance)
        fd = (m.muscle_length - prev.muscle_length) / plant.dt
        np.testing.assert_allclose(fd, m.muscle_velocity, rtol=0.3, atol=1e-5)
        prev = m
    # returned arrays are copies
    m.q[:] = 99.0
    assert plant.true_q.max() < 10.0


def test_commands_are_clipped_to_what_a_cable_can_do(plant):
    plant.reset()
    m = plant.step(np.concatenate([[-50.0], 10 * arm.MAX_TENSION[1:]]))
    assert m.tension[0] == 0.0
    np.testing.assert_allclose(m.tension[1:], arm.MAX_TENSION[1:])


# -- mechanics ------------------------------------------------------------------------------------


def test_pulling_one_muscle_moves_its_joint_towards_its_side(plant):
    for i, mu in enumerate(arm.MUSCLES):
        plant.reset()
        hold = holding_tensions(plant, arm.JOINT_MID)
        cmd = hold.copy()
        cmd[i] += 0.1 * mu.max_tension
        m = run(plant, cmd, 40)
        moved = m.q[mu.joint] - arm.JOINT_MID[mu.joint]
        assert mu.side * moved > 0.01, (mu.name, moved)


def test_joint_limits_are_honoured_under_full_tension(plant):
    for i, mu in enumerate(arm.MUSCLES):
        plant.reset()
        cmd = PRE.copy()
        cmd[i] = mu.max_tension
        for _ in range(250):
            m = plant.step(cmd)
            # soft stops: some overshoot while a joint slams into its stop at full tension
            assert (m.q >= arm.JOINT_LOWER - 0.05).all() and (m.q <= arm.JOINT_UPPER + 0.05).all(), mu.name
        assert (m.q >= arm.JOINT_LOWER - 2e-3).all() and (m.q <= arm.JOINT_UPPER + 2e-3).all(), mu.name
        stop = arm.JOINT_UPPER[mu.joint] if mu.side > 0 else arm.JOINT_LOWER[mu.joint]
        assert m.q[mu.joint] == pytest.approx(stop, abs=2e-3), mu.name  # it really went to the stop


def test_statics_holding_tensions_hold_and_the_payload_changes_them_as_statics_says():
    plant = ArmPlant()
    q = np.array([0.3, 0.7, 0.4, 1.0, 0.6, 0.2, -0.2])
    plant.reset(q)
    f0 = holding_tensions(plant, q)
    m = run(plant, f0, 300)
    assert np.abs(m.q - q).max() < 1e-4  # gravity balanced by the tensions statics gives

    mass = 0.3 * arm.RATED_LOAD
    tau0 = plant.holding_torque_at(q)
    plant.set_payload(mass)
    assert plant.payload == mass
    # Statics: the extra holding torque is J^T (0, 0, m g) at the end-effector.
    d = mujoco.MjData(plant.model)
    d.qpos[:] = q
    mujoco.mj_forward(plant.model, d)
    jac = np.zeros((3, plant.model.nv))
    mujoco.mj_jacSite(
        plant.model, d, jac, None, mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_SITE, EE_SITE)
    )
    np.testing.assert_allclose(
        plant.holding_torque_at(q) - tau0, jac.T @ [0, 0, mass * arm.GRAVITY], atol=1e-9
    )

    m = run(plant, f0, 300)  # the old tensions no longer hold it: the load pulls the arm down
    assert m.ee_pos[2] < plant.ee_pos_at(q)[2] - 0.005
    plant.reset(q)
    f1 = holding_tensions(plant, q)
    assert f1 @ arm.MAX_TENSION > f0 @ arm.MAX_TENSION  # it takes more tension to hold more load
    m = run(plant, f1, 300)
    assert np.abs(m.q - q).max() < 1e-4


def test_substeps_set_the_physics_step():
    p = ArmPlant(PlantConfig(substeps=4))
    assert p.model.opt.timestep == pytest.approx(arm.CONTROL_PERIOD / 4)
    p.reset()
    m = p.step(PRE)
    assert m.t == pytest.approx(arm.CONTROL_PERIOD)
    assert p.data.time == pytest.approx(arm.CONTROL_PERIOD)


# -- determinism -----------------------------------------------------------------------------------


def _trace(plant, n=60):
    rng = np.random.default_rng(11)
    plant.reset()
    out = []
    for _ in range(n):
        m = plant.step(PRE + rng.uniform(0, 60, 15))
        out.append(np.concatenate([m.q, m.qd, m.muscle_length, m.tension, m.ee_pos]))
    return np.array(out)


def test_deterministic_for_a_seed():
    cfg = PlantConfig(seed=5, effects=EffectsConfig.prototype())
    a, b = ArmPlant(cfg), ArmPlant(cfg)
    ta = _trace(a)
    np.testing.assert_array_equal(ta, _trace(b))
    np.testing.assert_array_equal(ta, _trace(a))  # reset re-seeds
    other = _trace(ArmPlant(dataclasses.replace(cfg, seed=6)))
    assert np.abs(ta - other).max() > 0


# -- effects ----------------------------------------------------------------------------------------


def test_effects_are_off_by_default_and_the_prototype_turns_them_all_on():
    off = EffectsConfig()
    proto = EffectsConfig.prototype()
    for f in dataclasses.fields(EffectsConfig):
        assert getattr(off, f.name) == 0, f.name
        assert getattr(proto, f.name) > 0, f.name


def test_command_latency_delays_the_tension_by_whole_periods():
    n = 3
    p = ArmPlant(PlantConfig(effects=EffectsConfig(latency_steps=n)))
    p.reset()
    cmd = PRE + 50.0
    seen = [p.step(cmd).tension.copy() for _ in range(n + 2)]
    for k in range(n):
        np.testing.assert_allclose(seen[k], PRE)  # still the pretension while the command travels
    np.testing.assert_allclose(seen[n], cmd)
    np.testing.assert_allclose(seen[n + 1], cmd)


def test_force_lag_is_first_order_with_its_time_constant():
    tau = 0.004
    p = ArmPlant(PlantConfig(effects=EffectsConfig(force_lag_tau=tau)))
    p.reset()
    cmd = PRE + 100.0
    for k in range(1, 13):
        m = p.step(cmd)
        expected = cmd + (PRE - cmd) * math.exp(-k * p.dt / tau)
        np.testing.assert_allclose(m.tension, expected, rtol=1e-12)
    np.testing.assert_allclose(p.applied_tension, m.tension)  # no friction: all of it reaches the joint


def _friction_plant(mu_phi):
    """A plant with sheath friction at mid-range; the elbow flexor, its antagonist, holding tensions."""
    p = ArmPlant(PlantConfig(effects=EffectsConfig(friction_mu_phi=mu_phi)))
    p.reset()
    i = arm.MUSCLES.index(next(m for m in arm.MUSCLES if m.name == "elbow_flexor"))
    return p, i, arm.antagonists(i)[0], holding_tensions(p, arm.JOINT_MID)


def test_sheath_friction_loses_tension_when_reeling_in_and_adds_when_paid_out():
    mu_phi = 0.2
    p, i, ant, cmd = _friction_plant(mu_phi)
    cmd[i] += 100.0
    run(p, cmd, 20)  # the flexor reels in, the extensor is paid out
    m = p.step(cmd)
    applied = p.applied_tension
    assert m.muscle_velocity[i] < -0.01 and m.muscle_velocity[ant] > 0.01  # both cables slide
    # sliding: the capstan's exp(-+mu phi) of the motor-side tension, exactly
    np.testing.assert_allclose(applied[i], m.tension[i] * math.exp(-mu_phi), rtol=1e-9)
    np.testing.assert_allclose(applied[ant], m.tension[ant] * math.exp(mu_phi), rtol=1e-9)
    others = [k for k in range(arm.N_MUSCLES) if k not in (i, ant)]
    lo, hi = m.tension * math.exp(-mu_phi), m.tension * math.exp(mu_phi)
    assert (applied[others] >= lo[others] - 1e-9).all() and (applied[others] <= hi[others] + 1e-9).all()


def test_sheath_friction_may_raise_a_paid_out_cable_above_its_motor_limit_at_the_joint():
    """The motor's command is clipped to max_tension; the capstan gain of a paid-out cable comes
    on top of it at the joint, and MuJoCo's ctrlrange must not cut that off."""
    mu_phi = 0.5
    p, i, ant, cmd = _friction_plant(mu_phi)
    cmd[i] = arm.MAX_TENSION[i]
    cmd[ant] = arm.MAX_TENSION[ant]  # the extensor at its motor's limit...
    m = p.step(cmd)
    j = arm.MUSCLES[ant].joint
    p.data.qvel[j] = 2.0 * np.sign(p.moment_arms_at(p.true_q)[ant, j])  # ... paid out by the arm's swing
    mujoco.mj_step1(p.model, p.data)
    m = p.step(cmd)
    assert m.muscle_velocity[ant] > 0.01, m.muscle_velocity[ant]
    applied = p.applied_tension
    top = arm.MAX_TENSION[ant]
    # the actuator applies cosh(mu phi) of the motor's limit, not cut off at it...
    np.testing.assert_allclose(p.data.actuator_force, m.tension * math.cosh(mu_phi), rtol=1e-12)
    assert p.data.actuator_force[ant] > 1.1 * top
    # ... and the friction of a cable being pulled out adds to it, at most to exp(mu phi)
    assert p.data.actuator_force[ant] < applied[ant] <= top * math.exp(mu_phi) + 1e-9


@pytest.mark.parametrize("joint", ["forearm_pronation", "shoulder_rotation", "wrist_flexion"])
def test_sheath_friction_holds_a_co_contracted_joint_still_instead_of_chattering(joint):
    """A physics review: the old smooth friction law (exp(mu phi tanh(v / v0)) on the period
    before's velocity) was an explicit damper of T mu phi / v0 inside its band, and a light roll
    joint held under 40 N of co-contraction chattered, its velocity flipping sign every period.
    Static friction in MuJoCo's solver holds it: the kick dies out, faster than without friction."""
    j = arm.JOINT_NAMES.index(joint)
    pair = list(arm.muscles_of_joint(j))
    rms = {}
    for mu_phi in (0.0, 0.15):
        p = ArmPlant(PlantConfig(effects=EffectsConfig(friction_mu_phi=mu_phi)))
        p.reset()
        cmd = np.array(arm.MIN_TENSION, dtype=float)
        cmd[pair] = 40.0
        p.data.qvel[j] = 0.05  # a small kick
        mujoco.mj_step1(p.model, p.data)
        qd = np.array([p.step(cmd).qd[j] for _ in range(1000)])[-200:]
        rms[mu_phi] = float(np.sqrt(np.mean(qd**2)))
        if mu_phi:
            flips = np.count_nonzero(np.diff(np.sign(qd)) != 0)
            assert flips < 10, f"{joint}: the velocity changed sign {flips} times in 200 periods"
    assert rms[0.15] < rms[0.0], rms


def test_sensor_noise_has_the_configured_spread_and_the_bias_is_fixed():
    cfg = EffectsConfig(
        angle_noise_std=1e-3,
        angle_bias_std=5e-3,
        tension_noise_std=0.5,
        length_noise_std=1e-4,
        ee_noise_std=2e-3,
        joint_velocity_noise_std=0.05,
        length_velocity_noise_std=1e-3,
    )
    p = ArmPlant(PlantConfig(seed=2, effects=cfg))
    p.reset()
    hold = holding_tensions(p, arm.JOINT_MID)
    dq, dt, dl, de, dqd, dv = [], [], [], [], [], []
    for _ in range(600):
        m = p.step(hold)
        q_true = p.true_q
        dq.append(m.q - q_true)
        dt.append(m.tension - p.applied_tension)
        dl.append(m.muscle_length - p.muscle_lengths_at(q_true))
        de.append(m.ee_pos - p.ee_pos_at(q_true))
        dqd.append(m.qd - p.data.qvel)
        dv.append(m.muscle_velocity - p.data.ten_velocity)
    dq = np.array(dq)
    bias = dq.mean(axis=0)
    assert np.abs(bias).max() > 2e-3  # a real calibration offset...
    np.testing.assert_allclose(bias, p.effects.angle_bias, atol=3e-4)  # ...that stays put
    for errs, std in ((dq - bias, 1e-3), (dt, 0.5), (dl, 1e-4), (de, 2e-3), (dqd, 0.05), (dv, 1e-3)):
        assert np.std(errs) == pytest.approx(std, rel=0.1)


def test_encoders_quantise_angles_and_motor_positions():
    step_q, step_m = 2 * math.pi / 4096, 2 * math.pi / 1024
    p = ArmPlant(PlantConfig(effects=EffectsConfig(angle_resolution=step_q, motor_resolution=step_m)))
    p.reset()
    rng = np.random.default_rng(4)
    for _ in range(30):
        m = p.step(PRE + rng.uniform(0, 30, 15))
        np.testing.assert_allclose(m.q / step_q, np.round(m.q / step_q), atol=1e-9)
        np.testing.assert_allclose(m.motor_pos / step_m, np.round(m.motor_pos / step_m), atol=1e-9)
        assert np.abs(m.q - p.true_q).max() <= step_q / 2 + 1e-12
        err = np.abs(m.muscle_length - p.muscle_lengths_at(p.true_q))
        assert err.max() <= arm.SPOOL_RADIUS * step_m / 2 + 1e-12
    assert np.abs(m.q - p.true_q).max() > 0  # it really quantised


def test_a_physics_step_longer_than_the_model_is_trusted_at_is_refused_with_the_substeps_to_use():
    from ltdm_sim.plant import MAX_PHYSICS_STEP

    assert PlantConfig(dt=0.01, substeps=20).dt == 0.01  # 0.5 ms: fine
    assert PlantConfig(dt=0.002, substeps=2).substeps == 2  # 1 ms: the limit
    with pytest.raises(SimError, match=r"5 ms .* use substeps >= 10 \(20 for the default 0.5 ms\)"):
        PlantConfig(dt=0.01, substeps=2)
    assert MAX_PHYSICS_STEP == 1e-3


def test_the_hub_emulators_own_plant_steps_its_physics_at_half_a_millisecond():
    from ltdm_sim.hub_emulator import HubConfig, HubEmulator

    for rate, substeps in ((1000.0, 2), (100.0, 20)):
        hub = HubEmulator(None, HubConfig(rate_hz=rate))
        assert hub.plant.substeps == substeps and hub.plant.dt == pytest.approx(1.0 / rate)
