"""DDILC review (ninth session): defects a reviewer confirmed, each held by a test here.

The two backends refuse the same steps; a non-finite measurement or state is refused, never
learned; impossible reset bounds are refused at construction; ``causality="fixed_point"`` is a
negative feedback on the measured error; the normalised Xi step is opt-in.
"""

from pathlib import Path

import numpy as np
import pytest
from ltdm_control.ddilc import DdilcCore

from ltdm_control import ControlError

M, N, DT = 15, 60, 1e-3


def _core(backend, params=None):
    if backend == "numba":
        pytest.importorskip("numba")
    return DdilcCore(M, DT, {"q_cutoff": 0.0, "lead": 1, **(params or {})}, backend=backend)


def _yd(n=N):
    return np.full((n, M), 0.3) + 1e-5 * np.arange(n)[:, None]


# --- item 5: the same checks in both backends ----------------------------------------------------


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_both_backends_refuse_the_same_steps(backend):
    core = _core(backend)
    with pytest.raises(ControlError, match="begin_trial"):
        core.step(0, np.full(M, 0.3))
    yd = _yd()
    core.begin_trial(yd)
    with pytest.raises(ControlError, match="outside"):
        core.step(-1, yd[0])  # numpy used to wrap to the last sample
    with pytest.raises(ControlError, match="outside"):
        core.step(N, yd[0])
    with pytest.raises(ControlError, match="shape"):
        core.step(0, np.array([0.3]))  # numpy used to broadcast it to all 15 outputs
    with pytest.raises(ControlError, match="shape"):
        core.step(0, yd[:2])
    assert core.step(0, list(yd[0])).shape == (M,)  # a list is fine in both


# --- item 3: a non-finite measurement or state is refused, never learned -------------------------


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_a_nan_measurement_is_refused_and_changes_nothing(backend):
    core = _core(backend)
    yd = _yd()
    core.begin_trial(yd)
    for i in range(10):
        core.step(i, yd[i] + 1e-4)
    before = [a.copy() for a in (core.phi, core.xi, core.e_log, core.ub_log, core.u_log)]
    y = yd[10] + 1e-4
    y[3] = np.nan
    with pytest.raises(ControlError, match=r"sample 10 .*output\(s\) \[3\]"):
        core.step(10, y)
    for a, b in zip(before, (core.phi, core.xi, core.e_log, core.ub_log, core.u_log), strict=True):
        np.testing.assert_array_equal(a, b)
    y[3] = np.inf
    with pytest.raises(ControlError, match="not finite"):
        core.step(10, y)
    for i in range(10, N):  # the trial goes on from the last good sample, nothing poisoned
        assert np.isfinite(core.step(i, yd[i] + 1e-4)).all()
    core.end_trial()
    for a in (core.phi, core.xi, core.u_f):
        assert np.isfinite(a).all()


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_a_nan_in_phi_is_reset_off_the_diagonal_too(backend):
    """Defence in depth: NaN fails every comparison of the reset rules (|Phi_ij| > c1 among them)."""
    core = _core(backend)
    yd = _yd()
    core.begin_trial(yd)
    core.step(0, yd[0])
    core.step(1, yd[1] + 1e-5)
    core.phi[0, 1] = np.nan
    core.phi[2, 2] = np.nan
    core.step(2, yd[2] + 2e-5)
    assert np.isfinite(core.phi).all()
    assert core.phi[0, 1] == 0.0 and core.phi[2, 2] == core.p["phi0"]


def test_reset_phi_resets_nan_entries():
    from ltdm_control.ddilc import reset_phi

    phi0 = -1e-3 * np.eye(3)
    phi = phi0.copy()
    phi[0, 1] = np.nan
    phi[1, 1] = np.nan
    out, mask = reset_phi(phi, phi0, 1e-5, 1e-4, 100.0)
    np.testing.assert_array_equal(out, phi0)
    assert mask[0, 1] and mask[1, 1] and mask.sum() == 2


def test_begin_trial_refuses_non_finite_desired_outputs_and_start():
    core = _core("numpy")
    yd = _yd()
    bad = yd.copy()
    bad[7, 2] = np.nan
    with pytest.raises(ControlError, match="desired outputs not finite at samples 7"):
        core.begin_trial(bad)
    u0 = np.full_like(yd, 0.1)
    u0[4, 0] = np.nan
    with pytest.raises(ControlError, match="u_f0 not finite at samples 4"):
        core.begin_trial(yd, u0)


def _learned_state():
    core = _core("numpy")
    yd = _yd()
    core.begin_trial(yd)
    for i in range(N):
        core.step(i, yd[i] + 1e-4)
    core.end_trial()
    return core.state_dict()


@pytest.mark.parametrize(
    ("key", "where", "value", "match"),
    [
        ("xi", (0, 0), np.nan, "Xi are not finite"),
        ("phi", (1, 2), np.inf, "Phi are not finite"),
        ("u_f", (5, 3), np.nan, "u_f are not finite"),
        ("u_f", (5, 3), 0.0, r"outside \[ddilc.u_floor = 0.02, 1\]"),
        ("u_f", (5, 3), 1.5, "outside"),
    ],
)
def test_a_bad_state_is_refused_on_load(tmp_path, key, where, value, match):
    from ltdm_control.ddilc import DdilcController

    state = _learned_state()
    core = _core("numpy")
    core.load_state_dict(state)  # the good one loads
    bad = {k: np.array(v) for k, v in state.items()}
    bad[key][where] = value
    with pytest.raises(ControlError, match=match):
        core.load_state_dict(bad)
    assert np.isfinite(core.xi).all() and np.isfinite(core.u_f).all()  # what was there stays
    path = tmp_path / "state.npz"
    np.savez(path, controller=np.array("ddilc"), **bad)
    ctrl = DdilcController({"q_cutoff": 0.0, "lead": 1})
    with pytest.raises(ControlError, match=match):
        ctrl.load(path)  # at the load, not at the first trial


# --- item 4: impossible reset bounds are refused at construction --------------------------------


@pytest.mark.parametrize(
    ("params", "match"),
    [
        ({"phi0": -1e-5}, r"\|ddilc.phi0\| = 1e-05 must lie in \[ddilc.phi_c2"),  # below c2 = 1e-4
        ({"phi0": -0.5}, "must lie in"),  # above a c2 = 1e-2
        ({"phi_c2": 1e-3, "phi_a": 1.5, "phi0": -2e-3}, "must lie in"),
        ({"phi_c1": 1e-4}, "phi_c1 = 0.0001 .* must be below"),  # = c2
        ({"phi_c1": 1e-3}, "must be below"),
        ({"window": 1}, r"ddilc.kd = 6 s/m needs ddilc.window >= 2"),  # kd was dropped silently
    ],
)
def test_impossible_reset_bounds_are_refused(params, match):
    from ltdm_control.ddilc import DdilcController

    with pytest.raises(ControlError, match=match):
        DdilcCore(M, DT, params)
    with pytest.raises(ControlError, match=match):
        DdilcController(params)  # at construction, not at the first trial


def test_the_bounds_accept_their_edges():
    DdilcCore(M, DT, {"phi0": -1e-4})  # = c2
    DdilcCore(M, DT, {"phi0": -1e-2})  # = a c2
    DdilcCore(M, DT, {"phi_c1": 9.9e-5})


CONFIG = Path(__file__).resolve().parents[1] / "ltdm_bringup" / "ltdm_bringup" / "config"


def test_every_shipped_config_passes_the_ddilc_checks():
    """Every shipped file's ddilc.* values (run files and ROS params files alike) pass the rules."""
    import yaml
    from ltdm_bringup.runner import load_yaml, make_config
    from ltdm_msgs_py.params import flatten

    files = sorted(CONFIG.glob("*.yaml"))
    assert len(files) >= 5, files
    for path in files:
        flat = flatten(yaml.safe_load(path.read_text()) or {})
        names = {k.split("ros__parameters.", 1)[-1]: v for k, v in flat.items()}
        DdilcCore(M, DT, {k[6:]: v for k, v in names.items() if k.startswith("ddilc.")})
    for name in ("demo.yaml", "run.yaml", "prototype.yaml"):  # the run files, as `ltdm run` reads them
        cfg = make_config(load_yaml(CONFIG / name))
        DdilcCore(M, DT, {k[6:]: v for k, v in cfg.control.items() if k.startswith("ddilc.")})


# --- item 1: causality="fixed_point" is a negative feedback on the measured error ---------------


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize(
    "params",
    [{}, {"kd": 0.0, "kp": 40.0}, {"window": 1, "kd": 0.0}, {"window": 3, "eta": 0.0}],
    ids=["defaults", "kd0", "window1", "window3"],
)
def test_fixed_point_gives_more_excitation_to_a_muscle_measured_too_long(backend, params):
    """y > y_d (e < 0) on muscle 0 from sample 100: dy/du < 0, so u_0 must rise, as in lag mode.

    Before the fix the PD start sat on [de^(t+1), de(t)] and the measured y(t) cancels in the
    prediction: with the defaults u_0 fell (+kd/dt on de(t)), with kd = 0 or window 1 it did
    not move at all.
    """
    n = 200
    yd = np.full((n, M), 0.3)

    def response(causality):
        core = _core(backend, {**params, "causality": causality})
        core.begin_trial(yd, np.full((n, M), 0.3))
        us = []
        for i in range(n):
            y = yd[i].copy()
            if i >= 100:
                y[0] += 1e-4
            us.append(core.step(i, y).copy())
        return np.array(us)

    fixed, lag = response("fixed_point"), response("lag")
    rise = fixed[100:110, 0] - fixed[99, 0]
    assert np.all(rise > 1e-4), rise
    assert np.all(np.abs(fixed[:, 1:] - 0.3) < 1e-12)  # the others are not touched
    # the predicted block starts at 0 and stays there (xi_off_bound = 0): the lag law exactly
    np.testing.assert_allclose(fixed, lag, rtol=0, atol=1e-12)


def test_fixed_point_xi_has_the_predicted_block_ahead_of_the_pd_start():
    lag = DdilcCore(M, DT, {"window": 2})
    fixed = DdilcCore(M, DT, {"window": 2, "causality": "fixed_point"})
    assert fixed.blocks == 3 and fixed.xi_init.shape == (M, 3 * M)
    np.testing.assert_array_equal(fixed.xi_init[:, :M], 0.0)
    np.testing.assert_array_equal(fixed.xi_init[:, M:], lag.xi_init)
    # a state of the other reading does not fit
    with pytest.raises(ControlError, match="causality"):
        fixed.load_state_dict(lag.state_dict())


# --- item 2: the normalised Xi step, opt-in ------------------------------------------------------


def test_xi_step_size_matches_hand_computation():
    from ltdm_control.ddilc import xi_step_size

    phi = np.array([[-2e-3, 1e-5], [0.0, -1e-3]])
    reg = np.array([1e-6, -2e-6, 3e-6, 0.0])
    assert xi_step_size(1e-3, 0.0, 1e-18, phi, reg) == 1e-3  # the default: eq. 20's eta
    pp = 4e-6 + 1e-10 + 1e-6
    rr = 1e-12 + 4e-12 + 9e-12
    assert xi_step_size(1e-3, 0.1, 1e-18, phi, reg) == pytest.approx(0.1 / (1e-18 + pp * rr), rel=1e-12)
    assert xi_step_size(1e-3, 0.1, 1e-18, phi, np.zeros(4)) == pytest.approx(1e17)  # eps bounds it


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_the_normalised_step_moves_xi_where_the_default_eta_cannot(backend):
    """A 15-output plant at the arm's scales (Phi ~ 1e-3, r ~ 1e-6 m per sample): eq. 20's step
    eta = 1e-3 is ~1e-14 against entries of ~6e3, below their float64 spacing (9e-13)."""
    n = 400
    t = np.arange(n) * DT
    yd = 0.3 + 0.002 * np.sin(2 * np.pi * t)[:, None] * np.linspace(-1, 1, M)

    def moved(params):
        core = _core(backend, params)
        core.begin_trial(yd)
        y = yd[0] + 1e-3
        for i in range(n):
            u = core.step(i, y)
            y = y + 1e-4 * (yd[i] - y) - 2e-6 * (u - 0.3)  # a sluggish plant, dy/du < 0
        nz = core.xi_init != 0
        return np.abs(core.xi[nz] / core.xi_init[nz] - 1.0).max()

    assert moved({}) < 1e-12
    assert moved({"xi_eta_n": 1e-3}) > 1e-3


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_a_clipped_derivative_kick_keeps_the_p_action_with_the_law_state_kept(backend):
    """A DDILC review: a muscle 10 mm too long from sample 1 on. The P action owed is
    -kp e = +1.5 (full excitation); the derivative kick at sample 1 (+61.5) is clipped, and
    with the law's state back-calculated from the clip the next step's counter-step (-60)
    drives the muscle to the floor and keeps it there. "law_state" keeps the PD's sum."""
    if backend == "numba":
        pytest.importorskip("numba")
    from ltdm_control.ddilc import DdilcCore

    got = {}
    for mode in ("back_calculate", "law_state"):
        c = DdilcCore(2, 1e-3, {"saturation": mode}, backend=backend)
        c.begin_trial(np.full((50, 2), 0.30), np.full((50, 2), 0.1))
        u = c.step(0, np.array([0.30, 0.30]))
        for i in range(1, 50):
            u = c.step(i, np.array([0.31, 0.30]))
        got[mode] = u.copy()
    floor = DdilcCore(2, 1e-3, {}, backend="numpy").p["u_floor"]
    np.testing.assert_allclose(got["law_state"], [1.0, 0.1])  # saturated the right way
    np.testing.assert_allclose(got["back_calculate"], [floor, 0.1])  # the default, as documented
