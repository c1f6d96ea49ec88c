"""The compiled hot path (ltdm_control.kernels) against the numpy reference it replaces.

HillMuscles and DdilcCore keep their numpy implementations as ``backend="numpy"``; the compiled
kernels must give the same numbers (to rounding) over long, realistic sequences and the edge
cases: activation ~ a_min, abrupt excitation jumps, a slack tendon, pennate fibers, Phi resets,
saturation, every causality/increment reading. The plant's trimmed step is held bit for bit to
the MuJoCo calls it stands for.
"""

import logging
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest
from ltdm_control.ddilc import DdilcCore

from ltdm_control import ControlError, kernels
from ltdm_control import muscle as M
from ltdm_msgs_py import arm

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason=f"compiled kernels off: {kernels.REASON}")

N = arm.N_MUSCLES
RTOL = 1e-10


@pytest.fixture(scope="module")
def plant():
    from ltdm_sim.plant import ArmPlant

    return ArmPlant()


@pytest.fixture(scope="module")
def params(plant):
    return M.params_from_config(plant.muscle_lengths_at)


@pytest.fixture(scope="module")
def sequence(plant):
    """(u, l_mt, v_mt), each (T, 15): a joint sine sweep with excitation steps, zeros and a slack phase."""
    rng = np.random.default_rng(7)
    T = 3000
    t = np.arange(T) * arm.CONTROL_PERIOD
    phase = rng.uniform(0, 2 * np.pi, arm.N_JOINTS)
    span = 0.4 * (arm.JOINT_UPPER - arm.JOINT_LOWER)
    q = arm.JOINT_MID + span * np.sin(2 * np.pi * 0.8 * t[:, None] + phase)
    l_mt = np.array([plant.muscle_lengths_at(qi) for qi in q[::10]])
    l_mt = np.array([np.interp(t, t[::10], l_mt[:, j]) for j in range(N)]).T
    l_mt[1800:2100, :5] *= 0.85  # slack tendons: the cable much shorter than the fiber can follow
    v_mt = np.gradient(l_mt, arm.CONTROL_PERIOD, axis=0)
    u = np.clip(0.3 + 0.2 * np.sin(2 * np.pi * 1.7 * t[:, None] + phase.mean() + np.arange(N)), 0, 1)
    u[100:700] = 0.0  # activation decays to a_min
    u[700:705] = 1.0  # abrupt jumps 0 -> 1 -> 0
    u[705:1100] = 0.0
    u[1200::97] = rng.uniform(0, 1, (len(range(1200, T, 97)), N))  # random spikes
    u[2500:2510, ::2] = 1.0
    return u, l_mt, v_mt


def _run_muscles(params, seq, backend, reset_at=()):
    mus = M.HillMuscles(params, backend=backend)
    assert mus.backend == backend
    u, l_mt, v_mt = seq
    out = np.empty_like(u)
    state = np.empty((len(u), 2, N))
    for i in range(len(u)):
        if i in reset_at:
            mus.reset(l_mt[i], u[i])
        out[i] = mus.step(u[i], l_mt[i], v_mt[i])
        state[i] = mus.activation, mus.normalized_fiber_length
    return out, state, mus.iterations


def _check_tensions(ref, fast, f0):
    # Tensions near zero come from ``exp(k eps) - 1`` at a small strain, where one rounding of exp
    # is amplified; the tolerance is relative to the larger of the tension and 1e-3 F0.
    scale = np.maximum(np.abs(ref), 1e-3 * np.asarray(f0))
    err = np.max(np.abs(fast - ref) / scale)
    assert err < RTOL, err


@pytest.mark.parametrize("pennation", [0.0, 0.35])
def test_muscle_kernel_matches_numpy_reference(params, sequence, pennation):
    if pennation:
        params = M.MuscleParams(
            f0=params.f0,
            l_opt=params.l_opt,
            l_slack=params.l_slack,
            eps0=params.eps0,
            pennation=M._ro(np.linspace(0.0, pennation, N)),
            curves=params.curves,
        )
    ref, ref_state, ref_iters = _run_muscles(params, sequence, "numpy", reset_at=(0, 1500))
    fast, fast_state, fast_iters = _run_muscles(params, sequence, "numba", reset_at=(0, 1500))
    _check_tensions(ref, fast, params.f0)
    np.testing.assert_allclose(fast_state, ref_state, rtol=RTOL, atol=0)
    assert fast_iters == ref_iters
    # the sequence really visits the edge cases it is meant to
    assert ref_state[:, 0].min() < 1.01 * params.curves.a_min and ref_state[:, 0].max() > 0.6
    assert (ref[1800:2100, :5] == 0.0).any(), "no slack tendon in the sequence"
    assert ref_iters > len(ref) * 1.05, "the solve never needed more than one iteration"


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_muscle_step_limits_are_the_separate_clip(params, sequence, backend):
    # step(..., limits=(lo, hi)) returns bit for bit np.minimum(np.maximum(step(...), lo), hi),
    # from lists too, and leaves the model's own tension unclipped.
    u, l_mt, v_mt = sequence
    lo, hi = np.full(N, 40.0), np.linspace(60.0, 200.0, N)
    plain = M.HillMuscles(params, backend=backend)
    limited = M.HillMuscles(params, backend=backend)
    clipped = 0
    for i in range(0, 2400, 3):
        t = plain.step(u[i], l_mt[i], v_mt[i])
        lim = (lo, hi) if i % 2 else (list(lo), list(hi))
        f = limited.step(u[i], l_mt[i], v_mt[i], limits=lim)
        assert f.tobytes() == np.minimum(np.maximum(t, lo), hi).tobytes()
        assert limited.tension.tobytes() == t.tobytes()
        clipped += int(np.sum((t < lo) | (t > hi)))
    assert clipped > 100, "the sequence never reached the limits"


def test_muscle_kernel_first_step_and_bad_inputs(params, sequence):
    u, l_mt, v_mt = sequence
    ref = M.HillMuscles(params, backend="numpy")
    fast = M.HillMuscles(params, backend="numba")
    # first step without reset (the model resets itself), from lists and read-only arrays
    ro = l_mt[0].copy()
    ro.setflags(write=False)
    a = ref.step(list(u[0]), ro, v_mt[0])
    b = fast.step(list(u[0]), ro, v_mt[0])
    _check_tensions(a, b, params.f0)
    before = fast.activation, fast.normalized_fiber_length, fast.tension
    for bad_u, bad_l, bad_v in (
        (np.full(N, 1.5), l_mt[1], v_mt[1]),
        (np.full(N, np.nan), l_mt[1], v_mt[1]),
        (u[1], -l_mt[1], v_mt[1]),
        (u[1], l_mt[1], np.full(N, np.inf)),
    ):
        with pytest.raises(M.MuscleError):
            fast.step(bad_u, bad_l, bad_v)
    with pytest.raises(M.MuscleError, match="shape"):
        fast.step(u[1][:3], l_mt[1], v_mt[1])
    for x, y in zip(before, (fast.activation, fast.normalized_fiber_length, fast.tension), strict=True):
        np.testing.assert_array_equal(x, y)  # a refused step changes nothing
    with pytest.raises(M.MuscleError, match="backend"):
        M.HillMuscles(params, backend="fortran")


# --- DDILC -----------------------------------------------------------------------------------------


class CoupledPlant:
    """15 outputs: first-order activation, a damped spring each, cross-coupling; dy/du < 0."""

    def __init__(self, seed=3):
        rng = np.random.default_rng(seed)
        self.C = np.eye(N) + 0.08 * rng.uniform(-1, 1, (N, N))
        self.dt = 1e-3

    def reset(self):
        self.a = np.full(N, 0.2)
        self.y = np.zeros(N)
        self.v = np.zeros(N)
        return self.y.copy()

    def step(self, u):
        self.a += self.dt / 0.02 * (u - self.a)
        force = -self.C @ (0.5 * self.a + 0.5 * self.a**2)
        self.v += self.dt * (force - 60.0 * self.y - 8.0 * self.v + 0.6)
        self.y += self.dt * self.v
        return self.y.copy()


TOY_GAINS = {"kp": 40.0, "kd": 0.0, "absorb_feedback": False, "u_floor": 0.0}  # as tests/test_ddilc.py


def _run_ddilc(params, backend, trials=3, n=1200):
    core = DdilcCore(N, 1e-3, {**TOY_GAINS, **params}, backend=backend)
    assert core.backend == backend
    t = np.arange(n) * 1e-3
    yd = 0.004 * np.sin(2 * np.pi * t)[:, None] * np.linspace(-1, 1, N) + 0.002
    plant = CoupledPlant()
    us, stats = [], []
    for _ in range(trials):
        y = plant.reset()
        core.begin_trial(yd)
        for i in range(n):
            u = core.step(i, y)
            us.append(u)
            y = plant.step(u)
        stats.append(core.end_trial())
    return np.array(us), stats, core


@pytest.mark.parametrize(
    "params",
    [
        {},
        {"causality": "fixed_point", "phi_increment": "feedback", "memory": "restart"},
        {"window": 3, "xi_random": 0.2, "absorb_feedback": False, "kd": 0.0},
        {"phi_c2": 1e-3, "phi_a": 1.5, "u_floor": 0.1},  # Phi resets and saturation fire
        {"xi_eta_n": 0.05, "xi_off_bound": 2.0},  # the normalised Xi step: Xi moves
        {"u_floor": 0.1, "kd": 0.01, "saturation": "law_state"},  # the law runs on unclipped
    ],
)
def test_ddilc_kernel_matches_numpy_reference(params):
    ref_u, ref_stats, ref = _run_ddilc(params, "numpy")
    fast_u, fast_stats, fast = _run_ddilc(params, "numba")
    np.testing.assert_allclose(fast_u, ref_u, rtol=RTOL, atol=RTOL)
    for name in ("phi", "xi", "u_f", "e_log", "ub_log", "u_log"):
        a, b = getattr(ref, name), getattr(fast, name)
        np.testing.assert_allclose(b, a, rtol=RTOL, atol=RTOL * np.abs(a).max(), err_msg=name)
    for s_ref, s_fast in zip(ref_stats, fast_stats, strict=True):
        assert s_ref.keys() == s_fast.keys()
        for k, v in s_ref.items():
            assert s_fast[k] == pytest.approx(v, rel=RTOL, abs=RTOL), k
    if "phi_c2" in params:
        assert ref_stats[0]["phi_resets"] > 0 and ref_stats[0]["saturated_fraction"] > 0
    else:  # a realistic run: it learns
        assert ref_stats[-1]["y_error_mean_mm"] < 0.8 * ref_stats[0]["y_error_mean_mm"], ref_stats


def test_ddilc_kernel_matches_numpy_with_a_learned_predicted_block():
    """fixed_point with the normalised Xi step: the predicted block Xi_1 learns (xi_off_bound > 0).

    The fixed-point solve with a nonzero Xi_1 amplifies the rounding of the backends' sums
    (their orders differ): after 3 trials Phi and Xi agree to ~1e-9 relative, u to ~1e-10.
    """
    params = {"causality": "fixed_point", "xi_eta_n": 0.05, "xi_off_bound": 2.0}
    ref_u, ref_stats, ref = _run_ddilc(params, "numpy")
    fast_u, _, fast = _run_ddilc(params, "numba")
    np.testing.assert_allclose(fast_u, ref_u, rtol=1e-8, atol=1e-9)
    for name in ("phi", "xi", "u_f"):
        a, b = getattr(ref, name), getattr(fast, name)
        np.testing.assert_allclose(b, a, rtol=1e-7, atol=1e-8 * np.abs(a).max(), err_msg=name)
    assert np.abs(ref.xi[:, :N]).max() > 0.1  # the predicted block did learn
    assert ref_stats[-1]["y_error_mean_mm"] < 0.8 * ref_stats[0]["y_error_mean_mm"], ref_stats


def test_ddilc_kernel_bad_steps_raise():
    core = DdilcCore(N, 1e-3, backend="numba")
    with pytest.raises(ControlError, match="begin_trial"):
        core.step(0, np.zeros(N))
    core.begin_trial(np.zeros((10, N)))
    with pytest.raises(ControlError, match="outside"):
        core.step(10, np.zeros(N))
    with pytest.raises(ControlError, match="shape"):
        core.step(0, np.zeros(3))
    u = core.step(0, [0.0] * N)  # a list is fine
    assert u.shape == (N,)
    with pytest.raises(ControlError, match="backend"):
        DdilcCore(N, 1e-3, backend="cuda")


# --- fallback ------------------------------------------------------------------------------------


def test_numpy_fallback_is_automatic_and_logged_once():
    code = (
        "import logging; logging.basicConfig(level=logging.WARNING)\n"
        "from ltdm_control import kernels, ddilc, muscle\n"
        "from ltdm_control.ddilc import DdilcCore\n"
        "assert not kernels.AVAILABLE\n"
        "assert DdilcCore(3, 1e-3).backend == 'numpy' and DdilcCore(3, 1e-3).backend == 'numpy'\n"
        "try:\n"
        "    DdilcCore(3, 1e-3, backend='numba')\n"
        "except Exception as exc:\n"
        "    print(type(exc).__name__)\n"
    )
    env = dict(os.environ, LTDM_KERNELS="numpy")
    out = subprocess.run(
        [sys.executable, "-P", "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ControlError"
    assert out.stderr.count("compiled kernels off") == 1, out.stderr


def test_use_compiled_rules(caplog):
    with caplog.at_level(logging.WARNING):
        assert kernels.use_compiled("numpy", "x") is False
        assert kernels.use_compiled("auto", "x") is True
        assert kernels.use_compiled("numba", "x") is True
    with pytest.raises(ValueError, match="backend"):
        kernels.use_compiled("fast", "x")


# --- plant ---------------------------------------------------------------------------------------


def test_plant_step_is_the_mujoco_calls_it_stands_for():
    """Effects off: ArmPlant.step equals mj_step2 + (substeps - 1) mj_step + mj_step1, bit for bit."""
    from ltdm_sim.model import EE_SITE
    from ltdm_sim.plant import ArmPlant, PlantConfig

    for substeps in (1, 3):
        p = ArmPlant(PlantConfig(substeps=substeps))
        p.reset()
        m_, d = p.model, mujoco.MjData(p.model)
        d.qpos[:] = arm.JOINT_MID
        d.ctrl[:] = arm.MIN_TENSION
        mujoco.mj_step1(m_, d)
        ee = mujoco.mj_name2id(m_, mujoco.mjtObj.mjOBJ_SITE, EE_SITE)
        rng = np.random.default_rng(substeps)
        mt = np.array(arm.MIN_TENSION, dtype=float)  # the motor-side tension: a lag of gain 1 when off
        kept = []
        for i in range(300):
            cmd = rng.uniform(-5.0, 1.2 * arm.MAX_TENSION.max(), N)  # also outside the cable range
            meas = p.step(cmd)
            mt += np.clip(cmd, 0.0, arm.MAX_TENSION) - mt
            d.ctrl[:] = mt
            mujoco.mj_step2(m_, d)
            if substeps > 1:
                mujoco.mj_step(m_, d, nstep=substeps - 1)
            mujoco.mj_step1(m_, d)
            np.testing.assert_array_equal(meas.q, d.qpos)
            np.testing.assert_array_equal(meas.qd, d.qvel)
            np.testing.assert_array_equal(meas.muscle_length, d.ten_length)
            np.testing.assert_array_equal(meas.muscle_velocity, d.ten_velocity)
            np.testing.assert_array_equal(meas.tension, d.ctrl)
            np.testing.assert_array_equal(p.applied_tension, d.ctrl)
            np.testing.assert_array_equal(meas.ee_pos, d.site_xpos[ee])
            np.testing.assert_array_equal(
                meas.motor_pos, (arm.MUSCLE_LENGTH_AT_ZERO - d.ten_length) / arm.SPOOL_RADIUS
            )
            assert meas.t == pytest.approx((i + 1) * p.dt, abs=1e-15)
            kept.append(meas)
        # every measurement owns its arrays: the ones kept by a caller do not change afterwards
        assert not np.array_equal(kept[0].q, kept[-1].q)
        assert not np.shares_memory(kept[0].tension, kept[1].tension)
        assert not np.shares_memory(kept[-1].q, p.data.qpos)
        with pytest.raises(Exception, match="finite"):
            p.step(np.full(N, np.nan))
