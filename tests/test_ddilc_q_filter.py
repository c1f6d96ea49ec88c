"""The learning update applies its Q-filter (``ddilc.q_cutoff``, 3 Hz by default).

``zero_phase_lowpass`` is tested on its own elsewhere; these pin that the feed-forward update
uses it (filter, then clip) and that the default law's learned feed-forward is smoothed: the
Q-filter is what keeps ILC from amplifying high-frequency error over trials (Bristow,
Tharayil and Alleyne 2006).
"""

import numpy as np
from ltdm_control.controller import zero_phase_lowpass
from ltdm_control.ddilc import DdilcCore, ddilc_values, feedforward_update

DT = 1e-3


def test_feedforward_update_filters_before_it_clips():
    n = 2000
    t = np.arange(n) * DT
    u_f = np.full((n, 2), 0.5)
    slow = 0.01 * np.sin(2 * np.pi * 1.0 * t)
    fast = 0.01 * np.sin(2 * np.pi * 80.0 * t)
    e = np.stack([slow + fast, slow - fast], axis=1)
    beta, lead = -5.0, 3
    out = feedforward_update(u_f, e, beta, lead, q_cutoff=5.0, q_order=2, dt=DT)
    idx = np.minimum(np.arange(n) + lead, n - 1)
    expect = np.clip(zero_phase_lowpass(u_f + beta * e[idx], 5.0, DT, 2), 0.0, 1.0)
    np.testing.assert_allclose(out, expect, rtol=0, atol=1e-12)
    # and the 80 Hz part of the error is gone from the update, the 1 Hz part stays
    mid = slice(300, n - 300)
    np.testing.assert_allclose(out[mid, 0], 0.5 + beta * slow[idx][mid], atol=2e-3)
    unfiltered = feedforward_update(u_f, e, beta, lead, q_cutoff=0.0, dt=DT)
    assert np.abs(unfiltered[mid, 0] - out[mid, 0]).max() > 0.04  # 5 x 0.01 of 80 Hz removed


def _one_trial(params):
    core = DdilcCore(3, DT, params, backend="numpy")
    n = 1500
    t = np.arange(n) * DT
    yd = 0.004 * np.sin(2 * np.pi * t)[:, None] * np.array([1.0, -0.7, 0.5])
    rng = np.random.default_rng(0)
    core.begin_trial(yd)
    for i in range(n):  # measurements with 100 Hz-ish noise: an error the Q-filter must not learn
        core.step(i, yd[i] + 2e-4 * rng.standard_normal(3))
    core.end_trial()
    return core.u_f


def test_the_default_learning_law_is_q_filtered():
    assert ddilc_values(None)["q_cutoff"] > 0  # the default law has a Q-filter ...
    base = {"kp": 40.0, "kd": 0.0, "u_floor": 0.0, "absorb_feedback": False}
    filtered = _one_trial(base)  # ... at its default cut-off
    raw = _one_trial({**base, "q_cutoff": 0.0})
    rough = lambda u: float(np.sum(np.diff(u, 2, axis=0) ** 2))  # noqa: E731
    assert rough(filtered) < 1e-3 * rough(raw), (rough(filtered), rough(raw))
