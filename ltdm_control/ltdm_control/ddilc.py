"""Data-driven iterative learning control (DDILC), paper section 3, eq. 17-26, Table 1.

The law combines a feedback along the time axis, whose gains Xi are learned
online through a controller-side dynamic linearisation (the family of Hou and
Zhu's model-free adaptive control), with a P-type feed-forward along the
iteration axis:

    u(t,k) = sat(u_b(t,k) + u_f(t,k), u_floor, 1)                       (25)
    u_b(t,k) = u_b(t-1,k) + du_b(t,k),   du_b(t,k) = Xi(t,k) dE          (26, 28)
    u_f(t,k) = Q[u_f(t,k-1) + beta e(t+d,k-1)]                           (25, with lead d, Q-filter)

with outputs y = the m measured muscle lengths (m = 15 on the arm, square
system eq. 16), e = y_d - y (m), u the excitations in [0, 1].

How this module reads the points where the paper's notation slips
(see also /work/shared/DESIGN.md, "Reading the DDILC section"):

* Regressor dE (eq. 26-28). ``dE(t+1,k) = [de(t+1), de(t), ..., de(t-l_e+2)]``
  (m*l_e,), de(t) = e(t) - e(t-1). It holds e(t+1), unknown at time t.
  Two readings, parameter ``causality``:
  - ``"lag"`` (default): use errors measured up to t, one step of lag:
    ``du_b(t) = Xi dE(t) = Xi [de(t), ..., de(t-l_e+1)]``. With a constant Xi
    and l_e = 2 this is exactly an incremental PD law (Xi_1 = -(kp + kd/dt),
    Xi_2 = kd/dt): the initial Xi is built that way from ``kp``, ``kd``.
  - ``"fixed_point"``: put the prediction of de(t+1) from eq. 23 ahead of the
    l_e measured increments, ``dE = [de^(t+1), de(t), ..., de(t-l_e+1)]``
    (m*(l_e+1),; the paper's l_e is ``window`` + 1), with
    de^(t+1) = e^(t+1) - e(t) = dy_d(t+1) - Phi du_b(t), which itself depends on
    du_b(t); the fixed point is the m x m linear solve
    ``(I + Xi_1 Phi) du_b = Xi_1 dy_d(t+1) + Xi_rest [de(t), ..., de(t-l_e+1)]``.
    The measured y(t) cancels in de^(t+1), so the feedback on measurements is
    Xi_rest alone: Xi_rest starts as the lag law's PD gains and Xi_1 at 0 (within
    +-``xi_off_bound``, like every entry that starts at 0). At the start the law
    is therefore the lag law; the predicted block acts only once learned.
    (Until the ninth session the PD start sat on [de^(t+1), de(t)]: the only
    measured term was +kd/dt de(t), positive feedback, and with kd = 0 or
    window = 1 none; hundreds of mm on the arm. A nonzero start of Xi_1 does
    not help either: -g I on de^(t+1) is a feed-forward -g dy_d / (1 + g |Phi|)
    with Phi a regression scale, not a one-step Jacobian; on the arm, 2 s x 4
    trials, g = 15, 150, 1000 give 20, 176, 339 mm at the 4th trial against 6.7 mm
    for g = 0: docs/science.md.)
    The prediction follows ``phi_increment``: with ``"feedback"`` it is eq. 23 as printed,
    Phi du_b(t) (Phi is then dy/du_b); with the default ``"total"`` Phi is estimated on the
    whole increment du = du_b + du_f, so the prediction also subtracts Phi du_f(t),
    du_f(t) = u_f(t) - u_f(t-1), known before the step (on a toy plant with Xi_1 learned,
    |Phi du_f| is a median 17 % of |dy_d(t+1)|; until the twelfth session it was left out).
    At the defaults it changes nothing: Xi_1 starts at 0 and ``xi_off_bound = 0`` clips it
    there, so the predicted block never acts.
* Phi's projection estimator (eq. 22) is written with du_b, but the plant
  answers the whole applied input increment du = u(t-1) - u(t-2) (feedback,
  feed-forward and saturation). Default ``phi_increment="total"``: driving
  eq. 22 by du_b only would credit Phi with the output change caused by u_f.
  ``"feedback"`` keeps the paper's literal form.
* Phi's reset rules (after eq. 22; garbled in the paper). Read as the MIMO
  MFAC rules of Hou and Jin, consistent with Assumption 1 (|Phi_ij| <= c1,
  i != j; diagonal dominant with |Phi_ii| in [c2, a c2]): element-wise,
  a diagonal entry is reset to its initial value when |Phi_ii| < c2, or
  |Phi_ii| > a c2, or its sign differs from the initial sign; an off-diagonal
  entry is reset when |Phi_ij| > c1 or (its initial value being nonzero) its
  sign changed. "Initial value" Phi(1,k) is read as the configured start
  Phi0 = phi0 * I (constant over trials), the robust choice when Phi is
  carried over trials. Table 1's sat(Phi) is the same projection.
* Xi's gradient update (eq. 19-20) minimises Q = 1/2 |e(t+1)|^2 + 1/2 lambda
  |du_b(t)|^2 (eq. 18). Applied causally: at time t it corrects the decision
  taken at t-1, whose regressor was r and whose outcome e(t) is now measured:
  ``Xi(t) = Xi(t-1) + eta Phi^T e(t) r^T - eta lambda Xi(t-1) r r^T``.
  With ``causality="fixed_point"``, r is the paper's dE(t,k) (its predicted
  first block replaced by the measured de(t)), i.e. eq. 20 as printed: the
  history then keeps one block more, de(t-l_e), for it; with
  ``"lag"``, r = dE(t-1). The paper writes Phi e; the gradient of Q is Phi^T e
  (identical for a symmetric Phi). Table 1's sat(Xi): entries that start
  nonzero stay within [1/r, r] times their start (same sign), entries that
  start at zero within +-``xi_off_bound``. Xi's start may be perturbed at
  random (Table 1 "randomly initialise"; ``xi_random``, seeded).
  At the arm's scales and the default eta the step is ~1e-14 against entries
  of ~6e3, below their float64 spacing: Xi does not move, and the default law
  is a fixed incremental PD (docs/science.md, "What the default DDILC law
  is"). ``xi_eta_n > 0`` replaces eta by the scale-free normalised step
  ``xi_eta_n / (xi_eps + |Phi|_F^2 |r|^2)`` (:func:`xi_step_size`); an
  option for experiments: on the arm every setting that moves Xi tracks worse.
* Feed-forward (eq. 25): ``u_f(t,k) = u_f(t,k-1) + beta e(t+1,k-1)`` assumes
  u(t) shows in y(t+1). At 1 kHz the arm answers through activation
  dynamics (10/40 ms) and second-order mechanics, tens of ms later, so the
  update takes a learning lead of d samples and a zero-phase low-pass
  Q-filter (Bristow, Tharayil and Alleyne 2006):
  ``u_f(.,k) = Q[u_f(.,k-1) + beta e(. + d, k-1) (+ u_b(., k-1))]``.
  The paper's form is ``lead=1, q_cutoff=0, absorb_feedback=False``.
  ``absorb_feedback`` adds the last trial's feedback action into u_f (the
  feedback as a learning signal, "current-iteration ILC"): the feed-forward
  then takes over what the feedback had to do, and u_b starts each trial at 0.
  ``absorb_gain`` (0..1, default 1) absorbs only that fraction of u_b. Under a
  sustained load u_b keeps a positive mean in nearly every muscle, and
  absorbing all of it raises the co-contraction trial after trial until
  learning diverges (30 % load, ideal sim); 0.3 bounds it (docs/results.md, 3b).
* Sign. More excitation shortens a muscle: dy/du < 0 on the diagonal. So
  beta < 0, Phi0 < 0 and the diagonal of Xi_1 < 0.
* Saturation (Table 1, sat(u)): u is clipped to [u_floor, 1]; the feedback
  applied, u_b = u - u_f, is what Phi's estimate (eq. 22) pairs with the outputs
  and what the learning absorbs; u_f is clipped to [u_floor, 1] after every
  learning update. ``saturation`` says what the law's own incremental state does:
  ``"back_calculate"`` (the default, every result so far) goes on from u_b, which
  keeps a clipped derivative kick's counter-step and so loses P action: a muscle
  10 mm too long from one sample on goes to the floor instead of to full excitation
  (a DDILC review, twentieth session); in effect the feedback is weaker while it
  saturates. ``"law_state"`` lets the law's state run on unclipped, so that its
  increments keep the PD they add up to (-kp e - kd de/dt plus a constant; no
  integral to wind up while Xi holds still). With the default gains (tuned under
  back-calculation) the PD then saturates some muscle at nearly every step: 5 s
  trials 6.5, 4.5, 3.9, 3.3 mm (99 % to 75 % of the steps saturated) against 18.4,
  5.2, 3.2, 2.5 mm; 10 s trials 4.4, 3.8, 4.2, 4.2, 4.1 against 15.6, 3.4, 2.4,
  1.2, 0.72 mm. Gains for it are not worked out (docs/science.md).
  The "constant" is kp e(0): u_b(0) = 0 and de(0) = 0, so the feedback does not act
  on an error a trial starts with (the feed-forward does, from the next trial on);
  with ``return_mode: reset`` a trial starts on its path, but a move-mode return
  that ends away from the start leaves that error to the learning.
* Co-contraction. An antagonist pair's lengths move oppositely with the joint,
  so y sees only the difference of their pulls, never their common level. The
  common level is set by the floor u_floor and by the start of u_f: the
  caller passes a static solution (activations that hold gravity along the
  desired path on top of a pretension, see
  ``ltdm_control.controller.StaticBaseline``) or a constant u_floor.
* Memory across trials (``memory``): Phi and Xi restart each trial from their
  initial values (``"restart"``), or carry over from the end of the last complete trial
  (``"carry"``, default: the estimates keep improving over a repeated task).
* Abandoned trials. A trial cut short (a pause, a stop, a NaN measurement that stops the
  session, a lost trial; ``end_trial(n_steps < N)``, or a new ``begin_trial`` before its end)
  changes no learned state: u_f is not updated (it changes only at a complete trial's end,
  also when the update runs in pieces), the iteration count stays, and Phi and Xi go back to
  what they were at its start. The paper's k counts complete trials, and Table 1 starts
  trial k from the estimates of trial k-1 (step 3, Phi(t-1, k-1)): the repeated trial k
  starts from those, not from a partial run's (kept until the twelfth session).
* Control period. Every part of the learned state is per sample (u_f one value per sample,
  Phi per one-sample increment, Xi holds kd/dt), so a saved state records its ``dt`` and a
  state or a trajectory at another period is refused with both periods named
  (:func:`check_period`, :meth:`DdilcController._ensure_core`), never taken or dropped
  silently (a new period dropped it silently until the twelfth session).
  A per-time-index memory would cost N x m x m(l_e+1) floats (0.3 GB for a
  60 s trial at 1 kHz) and is not offered.

Iteration count: a parameter of the experiment, not of this module.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Iterator
from typing import Any

import numpy as np
from ltdm_msgs_py.params import ParameterError

from . import ControlError, kernels
from .controller import Controller, check_q_cutoff, check_trajectory, drain, zero_phase_lowpass
from .controller_params import DDILC_PARAMS, section

_F8 = np.dtype(np.float64)
_log = logging.getLogger("ltdm_control.ddilc")

#: The entries of a saved state that say which trajectory its u_f was learned on.
FINGERPRINT_KEYS = ("trajectory_samples", "trajectory_dt", "trajectory_y_sha256")
#: What the gains seed Phi and Xi with, recorded in a saved state: Phi's and Xi's start values
#: and Xi's lower and upper bounds. A state loaded under other seeds (a gain changed since it
#: was learned) restarts Phi and Xi from the new ones and keeps u_f and the iteration.
SEED_KEYS = ("phi_seed", "xi_seed", "xi_seed_lo", "xi_seed_hi")


def trajectory_fingerprint(trajectory: Any) -> dict[str, np.ndarray]:
    """What identifies a trajectory to a learned u_f: its samples N, dt (s), and the sha256 of
    its desired muscle lengths y (N, 15) rounded to 10 nm (a path rebuilt elsewhere may differ
    in its last bits; any other path differs by far more). ~10 ms for a 60 s path."""
    y = np.round(np.ascontiguousarray(trajectory.y, dtype=float), 8) + 0.0  # + 0.0: no -0.0
    return {
        "trajectory_samples": np.array(len(trajectory.t), dtype=np.int64),
        "trajectory_dt": np.array(float(trajectory.dt)),
        "trajectory_y_sha256": np.array(hashlib.sha256(y.tobytes()).hexdigest()),
    }


class FingerprintCache:
    """:func:`trajectory_fingerprint` computed once per trajectory object (call it with one)."""

    def __init__(self) -> None:
        self._last: tuple[Any, dict[str, np.ndarray]] | None = None

    def __call__(self, trajectory: Any) -> dict[str, np.ndarray]:
        last = self._last
        if last is None or last[0] is not trajectory:
            last = self._last = (trajectory, trajectory_fingerprint(trajectory))
        return last[1]


def describe_fingerprint(fp: dict[str, Any]) -> str:
    n, dt, sha = (fp[k] for k in FINGERPRINT_KEYS)
    return f"{int(n)} samples at dt {float(dt) * 1e3:g} ms, y sha256 {str(sha)[:12]}"


def same_trajectory(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return (
        int(a["trajectory_samples"]) == int(b["trajectory_samples"])
        and abs(float(a["trajectory_dt"]) - float(b["trajectory_dt"])) <= 1e-12
        and str(a["trajectory_y_sha256"]) == str(b["trajectory_y_sha256"])
    )


# ---------------------------------------------------------------------------
# The steps of Table 1, each a pure function (testable against a hand computation)
# ---------------------------------------------------------------------------


def projection_update(phi: np.ndarray, dy: np.ndarray, du: np.ndarray, rho: float, mu: float) -> np.ndarray:
    """Eq. 22: one step of the improved projection estimator of Phi.

    ``Phi + rho (dy - Phi du) du^T / (mu + |du|^2)``.

    Args:
        phi: current estimate Phi(t-1), shape (m, m) (m per unit excitation).
        dy: output increment y(t) - y(t-1), shape (m,) (m).
        du: input increment that caused it, u(t-1) - u(t-2), shape (m,).
        rho: step in (0, 1]. mu: regulariser > 0.

    Returns:
        The new estimate, shape (m, m) (a new array).
    """
    resid = dy - phi @ du
    return phi + np.outer(resid, du) * (rho / (mu + du @ du))


def reset_phi(
    phi: np.ndarray, phi_init: np.ndarray, c1: float, c2: float, a: float
) -> tuple[np.ndarray, np.ndarray]:
    """The reset rules of eq. 22 (see the module docs for this reading).

    Args:
        phi: estimate, shape (m, m). phi_init: initial value, shape (m, m).
        c1: bound on |Phi_ij|, i != j. c2, a: |Phi_ii| must lie in [c2, a c2].

    Returns:
        (phi with offending entries reset to phi_init, boolean mask (m, m) of
        the entries that were reset).
    """
    m = phi.shape[0]
    diag = np.eye(m, dtype=bool)
    mag = np.abs(phi)
    s0 = np.sign(phi_init)
    sign_changed = (s0 != 0) & (np.sign(phi) != s0)
    bad_diag = diag & ((mag < c2) | (mag > a * c2) | sign_changed)
    bad_off = ~diag & ((mag > c1) | sign_changed)
    mask = bad_diag | bad_off | ~np.isfinite(phi)  # NaN passes every comparison above
    return np.where(mask, phi_init, phi), mask


def predicted_error(yd_next: np.ndarray, y: np.ndarray, phi: np.ndarray, du_b: np.ndarray) -> np.ndarray:
    """Eq. 23: e^(t+1) = y_d(t+1) - y(t) - Phi(t) du_b(t), shape (m,) (m)."""
    return yd_next - y - phi @ du_b


def xi_update(
    xi: np.ndarray, phi: np.ndarray, e: np.ndarray, reg: np.ndarray, eta: float, lam: float
) -> np.ndarray:
    """Eq. 20: gradient step on Q (eq. 18) for the feedback gains Xi.

    ``Xi + eta Phi^T e r^T - eta lambda Xi r r^T``.

    Args:
        xi: gains, shape (m, m*l_e) (excitation per m).
        phi: pseudo-Jacobian estimate, shape (m, m).
        e: error measured after the decision, shape (m,) (m).
        reg: the regressor dE that decision used, shape (m*l_e,) (m).
        eta: step >= 0. lam: input-increment weight lambda >= 0.

    Returns:
        The new gains (a new array).
    """
    return xi + np.outer(eta * (phi.T @ e) - (eta * lam) * (xi @ reg), reg)


def xi_step_size(eta: float, eta_n: float, eps: float, phi: np.ndarray, reg: np.ndarray) -> float:
    """The step of :func:`xi_update`: ``eta`` (eq. 20), or with ``eta_n > 0`` the normalised step
    ``eta_n / (eps + |Phi|_F^2 |r|^2)`` (``ddilc.xi_eta_n``, ``ddilc.xi_eps``).

    The normalised step is the projection (NLMS) form of eq. 22 applied to Xi: the change it
    makes predicts an output change Phi dXi r of about eta_n e / m (for a Phi near a multiple
    of I), whatever the scales of Phi and r. eq. 20's fixed eta is not scale-free: with
    Phi ~ 1e-3 m, e ~ 1e-3 m and r ~ 1e-6 m per sample its step is ~1e-12 eta, against a Xi of
    ~6e3 (docs/science.md).

    Args:
        eta: eq. 20's step. eta_n: normalised step (1), 0 = use ``eta``.
        eps: regulariser (m^4 per unit excitation^2) > 0. phi: (m, m). reg: the regressor r.
    """
    if eta_n > 0.0:
        return eta_n / (eps + float(np.sum(phi * phi)) * float(reg @ reg))
    return eta


def fixed_point_increment(
    xi: np.ndarray, phi: np.ndarray, dyd_next: np.ndarray, reg_rest: np.ndarray
) -> np.ndarray:
    """du_b(t) solving du_b = Xi_1 (dy_d(t+1) - Phi du_b) + Xi_rest reg_rest (eq. 23 in eq. 26).

    Args:
        xi: (m, m*b), its first block Xi_1 on the predicted de^(t+1). phi: (m, m).
        dyd_next: the known part of the predicted output increment, (m,):
            y_d(t+1) - y_d(t), less Phi du_f(t) with ``phi_increment="total"``.
        reg_rest: the measured increments the other blocks weigh, [de(t), ...],
            shape (m*(b-1),) (empty if b = 1).

    Returns:
        du_b, shape (m,).
    """
    m = phi.shape[0]
    xi1 = xi[:, :m]
    rhs = xi1 @ dyd_next
    if reg_rest.size:
        rhs = rhs + xi[:, m:] @ reg_rest
    try:
        return np.linalg.solve(np.eye(m) + xi1 @ phi, rhs)
    except np.linalg.LinAlgError as exc:
        raise ControlError(f"DDILC fixed point: I + Xi_1 Phi is singular ({exc})") from exc


def feedforward_update(
    u_f: np.ndarray,
    e: np.ndarray,
    beta: float | np.ndarray,
    lead: int,
    *,
    u_b: np.ndarray | None = None,
    q_cutoff: float = 0.0,
    q_order: int = 2,
    dt: float = 1.0e-3,
    lower: float = 0.0,
    upper: float = 1.0,
) -> np.ndarray:
    """Eq. 25 along the iteration axis, with lead and Q-filter.

    ``clip(Q[u_f + beta e(. + lead) (+ u_b)], lower, upper)``; e(t + lead) past
    the end of the trial is held at the last sample.

    Args:
        u_f: last trial's feed-forward, shape (N, m).
        e: last trial's errors y_d - y, shape (N, m) (m).
        beta: gain (1/m), scalar or (m,), negative for muscles.
        lead: d >= 0 samples.
        u_b: last trial's feedback to absorb, (N, m), or None.
        q_cutoff: Q-filter cut-off (Hz), 0 = none. q_order: its order. dt: sample period (s).

    Returns:
        The new feed-forward, shape (N, m).
    """
    if u_f.shape != e.shape:
        raise ControlError(f"feedforward_update: u_f {u_f.shape} and e {e.shape} differ")
    if lead < 0:
        raise ControlError(f"feedforward_update: lead must be >= 0, got {lead}")
    n = e.shape[0]
    idx = np.minimum(np.arange(n) + lead, n - 1)
    new = u_f + np.asarray(beta) * e[idx]
    if u_b is not None:
        new = new + u_b
    new = zero_phase_lowpass(new, q_cutoff, dt, q_order)
    return np.clip(new, lower, upper)


def feedforward_update_steps(
    u_f: np.ndarray, e: np.ndarray, beta: float | np.ndarray, lead: int, *, u_b=None, **kw: Any
) -> Iterator[None]:
    """:func:`feedforward_update`, one muscle (column) per piece: yields after each; returns the result.

    Every column is filtered on its own (the filter runs along axis 0 only), so the result
    is bit for bit that of :func:`feedforward_update` (a test keeps it so).
    """
    if u_f.shape != e.shape or u_f.ndim != 2:
        raise ControlError(f"feedforward_update: u_f {u_f.shape} and e {e.shape} differ or are not (N, m)")
    m = u_f.shape[1]
    beta = np.broadcast_to(np.asarray(beta, dtype=float), (m,))
    out = np.empty_like(u_f, dtype=float)
    for j in range(m):
        ub = None if u_b is None else u_b[:, j : j + 1]
        out[:, j] = feedforward_update(u_f[:, j : j + 1], e[:, j : j + 1], beta[j], lead, u_b=ub, **kw)[:, 0]
        yield
    return out


def ddilc_values(params: dict[str, Any] | None) -> dict[str, Any]:
    """``ddilc.*`` values without the prefix, validated against DDILC_PARAMS (missing ones take
    their defaults) and against each other; ControlError naming the bad one.

    The rules across parameters (the spec checks each value on its own):

    * c2 <= |phi0| <= a c2: Phi's start must satisfy its own reset rule, or every diagonal
      entry is reset at every step to a value that breaks it again (Phi then never moves);
    * c1 < c2: Assumption 1's diagonal dominance, entry by entry (the paper's condition
      c2 > c1 (2a + 1)(m - 1) is stronger; the defaults do not meet it, docs/science.md);
    * kd > 0 needs window >= 2: the derivative gain sits on the second error increment, which a
      one-increment regressor does not have (the gain was silently dropped).
    """
    try:
        p = section(DDILC_PARAMS.validate({f"ddilc.{k}": v for k, v in (params or {}).items()}), "ddilc")
    except ParameterError as exc:
        raise ControlError(f"DDILC parameters: {exc}") from exc
    c1, c2, a, phi0 = p["phi_c1"], p["phi_c2"], p["phi_a"], p["phi0"]
    if not c2 <= abs(phi0) <= a * c2:
        raise ControlError(
            f"DDILC parameters: |ddilc.phi0| = {abs(phi0):g} must lie in [ddilc.phi_c2, ddilc.phi_a * "
            f"ddilc.phi_c2] = [{c2:g}, {a * c2:g}], the band Phi's reset rule keeps its diagonal in "
            "(outside it every diagonal entry is reset at every step to a start that breaks the rule)"
        )
    if not c1 < c2:
        raise ControlError(
            f"DDILC parameters: ddilc.phi_c1 = {c1:g} (bound on |Phi_ij|, i != j) must be below "
            f"ddilc.phi_c2 = {c2:g} (least |Phi_ii|): Assumption 1's diagonal dominance"
        )
    if p["kd"] > 0 and p["window"] < 2:
        raise ControlError(
            f"DDILC parameters: ddilc.kd = {p['kd']:g} s/m needs ddilc.window >= 2 (the derivative "
            f"gain acts on the previous error increment); with window = {p['window']} set kd = 0"
        )
    return p


def _bad_rows(a: np.ndarray) -> str:
    """The first rows (samples) of ``a`` (N, m) with a non-finite entry, as text."""
    rows = np.flatnonzero(~np.isfinite(a).all(axis=1))
    return ", ".join(map(str, rows[:5])) + (f" ... ({len(rows)} in all)" if len(rows) > 5 else "")


def state_period(state: dict[str, Any]) -> float | None:
    """The control period (s) a saved DDILC state was learned at: its ``dt``, else its
    trajectory fingerprint's ``trajectory_dt`` (saved before ``dt`` was), else None (unknown)."""
    for key in ("dt", "trajectory_dt"):
        if key in state:
            try:
                return float(np.asarray(state[key]))
            except (TypeError, ValueError) as exc:
                raise ControlError(f"DDILC state: {key} is not a number ({exc})") from None
    return None


def check_period(state: dict[str, Any], dt: float) -> None:
    """ControlError unless ``state`` was learned at the control period ``dt`` (s).

    Every part of the learned state is per sample: u_f has one value per sample, Phi is the
    output increment per one-sample input increment, and Xi holds kd/dt on the error
    increments (a Xi of 1 ms periods run at 2 ms doubles the derivative gain). A state of
    another period is therefore refused, never taken nor dropped silently. A state that does
    not say its period (saved by an older version without a u_f) is taken, with a logged
    warning.
    """
    was = state_period(state)
    if was is None:
        _log.warning(
            "ddilc: the learned state has no record of the control period it was learned at "
            "(saved by an older version); taken as learned at this one, %g ms",
            dt * 1e3,
        )
    elif not abs(was - dt) <= 1e-12:
        raise ControlError(
            f"DDILC state was learned at a control period of {was * 1e3:g} ms, and this controller "
            f"runs at {dt * 1e3:g} ms: its u_f (one value per sample), Phi and Xi (per-sample "
            "increments, kd/dt) belong to that period; run at that period, or reset the learning"
        )


def check_state(state: dict[str, Any], u_floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(u_f, Phi, Xi, iteration) of a saved DDILC state, checked (ControlError otherwise).

    Every value finite (a NaN in Phi or Xi would reach every excitation at the next step, one
    in u_f its sample's; the learning update carries it on), u_f within [u_floor, 1] (where
    every learning update clips it; below the floor it was learned with a lower
    ``ddilc.u_floor``), the iteration >= 0. Shapes are the caller's to check.
    """
    try:
        u_f = np.asarray(state["u_f"], dtype=float)
        phi = np.asarray(state["phi"], dtype=float)
        xi = np.asarray(state["xi"], dtype=float)
        it = int(np.asarray(state["iteration"]))
    except KeyError as exc:
        raise ControlError(f"DDILC state lacks {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ControlError(f"DDILC state: not numbers ({exc})") from None
    for name, a in (("Phi", phi), ("Xi", xi), ("u_f", u_f)):
        if not np.isfinite(a).all():
            raise ControlError(
                f"DDILC state: {np.count_nonzero(~np.isfinite(a))} entries of {name} are not finite"
            )
    if u_f.size and (u_f.min() < u_floor or u_f.max() > 1.0):
        raise ControlError(
            f"DDILC state: u_f spans [{u_f.min():g}, {u_f.max():g}], "
            f"outside [ddilc.u_floor = {u_floor:g}, 1] "
            "(learned with another u_floor? keep that floor, or reset the learning)"
        )
    if it < 0:
        raise ControlError(f"DDILC state: iteration {it} < 0")
    return u_f, phi, xi, it


# ---------------------------------------------------------------------------
# The algorithm on arrays
# ---------------------------------------------------------------------------


class DdilcCore:
    """DDILC on a square m-output system, arrays only (no arm specifics).

    Args:
        m: number of outputs = inputs.
        dt: sample period (s).
        params: ``ddilc.*`` values without the prefix (validated against
            DDILC_PARAMS; missing ones take their defaults).
        backend: ``"auto"`` (the compiled kernel of :mod:`ltdm_control.kernels` when numba is
            available, else numpy), ``"numba"`` or ``"numpy"`` (the reference, the functions
            above). Same results to rounding; :attr:`backend` says which one runs. The compiled
            step updates ``phi`` and ``xi`` in place (the reference assigns new arrays).
    """

    def __init__(
        self, m: int, dt: float, params: dict[str, Any] | None = None, *, backend: str = "auto"
    ) -> None:
        if m < 1 or not dt > 0:
            raise ControlError(f"DdilcCore needs m >= 1 and dt > 0, got m={m}, dt={dt}")
        p = ddilc_values(params)
        self.p = p
        self.m = m
        self.dt = float(dt)
        self.le = p["window"]
        self._fixed = p["causality"] == "fixed_point"
        #: Blocks of m in the regressor and in Xi: l_e measured error increments, and with
        #: ``causality="fixed_point"`` the predicted de^(t+1) ahead of them.
        self.blocks = self.le + 1 if self._fixed else self.le
        self.phi_init = np.eye(m) * p["phi0"]
        self.phi_init.setflags(write=False)
        self.xi_init, self.xi_lo, self.xi_hi = self._initial_xi()
        self.u_f: np.ndarray | None = None
        self.iteration = 0
        self._loaded = False  # a state was loaded (holds_learning)
        self._k_logs_pool: np.ndarray | None = None  # the trial logs, reused (_trial_logs)
        self._yd_src: Any = None  # the desired outputs the kernel's copy _k_yd was made from
        self._k_yd = np.zeros((0, m))
        self.reset_estimates()
        self.yd: np.ndarray | None = None
        try:
            compiled = kernels.use_compiled(backend, "DdilcCore")
        except ValueError as exc:
            raise ControlError(str(exc)) from None
        #: The implementation that runs: "numba" (compiled kernel) or "numpy" (reference).
        self.backend = "numba" if compiled else "numpy"
        K = kernels
        prm = np.empty(K.DP_SIZE)
        for slot, name in (
            (K.DP_RHO, "rho"), (K.DP_MU, "mu"), (K.DP_C1, "phi_c1"), (K.DP_C2, "phi_c2"),
            (K.DP_A, "phi_a"), (K.DP_ETA, "eta"), (K.DP_LAM, "lam"), (K.DP_FLOOR, "u_floor"),
            (K.DP_ETA_N, "xi_eta_n"), (K.DP_XI_EPS, "xi_eps"),
        ):  # fmt: skip
            prm[slot] = p[name]
        prm[K.DP_LAW_STATE] = 1.0 if p["saturation"] == "law_state" else 0.0
        self._k_prm = prm

    def _initial_xi(self):
        """Xi's start and bounds: the incremental PD law on the measured error increments.

        ``-(kp + kd/dt)`` on de(t), ``kd/dt`` on de(t-1) (with l_e >= 2), 0 on older ones. With
        ``causality="fixed_point"`` the predicted block de^(t+1) comes first and starts at 0:
        in it the measured y(t) cancels (de^(t+1) = dy_d(t+1) - Phi du_b), so a PD gain there
        would act on no measurement (and its kd/dt part, on de(t), would be positive feedback).
        """
        m, le, p, dt = self.m, self.le, self.p, self.dt
        xi = np.zeros((m, m * self.blocks))
        eye = np.eye(m)
        kd = p["kd"] if le >= 2 else 0.0
        o = m if self._fixed else 0  # the first measured block
        xi[:, o : o + m] = -(p["kp"] + kd / dt) * eye
        if le >= 2:
            xi[:, o + m : o + 2 * m] = (kd / dt) * eye
        if p["xi_random"] > 0:
            rng = np.random.default_rng(p["seed"])
            xi = xi * (1.0 + p["xi_random"] * rng.uniform(-1.0, 1.0, xi.shape) * (xi != 0))
        r = p["xi_ratio"]
        lo = np.where(xi < 0, xi * r, np.where(xi > 0, xi / r, -p["xi_off_bound"]))
        hi = np.where(xi < 0, xi / r, np.where(xi > 0, xi * r, p["xi_off_bound"]))
        for a in (xi, lo, hi):
            a.setflags(write=False)
        return xi, lo, hi

    def reset_estimates(self) -> None:
        """Phi and Xi back to their initial values."""
        self.phi = self.phi_init.copy()
        self.xi = self.xi_init.copy()
        self._at_start = (self.phi.copy(), self.xi.copy())

    def reset_learning(self) -> None:
        """Forget u_f, Phi, Xi and the iteration count."""
        self.reset_estimates()
        self.u_f = None
        self.iteration = 0
        self._loaded = False

    @property
    def holds_learning(self) -> bool:
        """True once a complete trial was learned from or a state was loaded (until
        :meth:`reset_learning`): what a new core at another control period would lose."""
        return self.iteration > 0 or self._loaded

    def _restore_start(self) -> None:
        """Phi and Xi back (in place: a compiled loop holds the arrays) to what they were when
        the trial began: a trial cut short teaches nothing (module docs, "Abandoned trials")."""
        phi, xi = self._at_start
        self.phi[...] = phi
        self.xi[...] = xi

    def begin_trial(self, yd: np.ndarray, u_f0: np.ndarray | None = None, *, clipped: bool = False) -> None:
        """Start a trial on desired outputs ``yd`` (N, m) (m).

        ``u_f0`` (N, m) is the feed-forward to start from when none has been
        learned yet for this length (e.g. a static co-contraction baseline);
        default: the constant u_floor. ``clipped``: ``u_f0`` is within [u_floor, 1] already
        (:meth:`DdilcController.prepare` clipped it) and is taken as it is.
        """
        yd_in = yd
        yd = np.asarray(yd, dtype=float)
        if yd.ndim != 2 or yd.shape[1] != self.m or yd.shape[0] < 2:
            raise ControlError(f"DDILC: desired outputs must be (N >= 2, {self.m}), got {yd.shape}")
        if not np.isfinite(yd).all():
            raise ControlError(f"DDILC: desired outputs not finite at samples {_bad_rows(yd)}")
        n = yd.shape[0]
        if self.yd is not None:  # the last trial was never ended: abandoned, it teaches nothing
            self._restore_start()
        self.yd = yd
        if self.u_f is None or self.u_f.shape != yd.shape:
            if u_f0 is None:
                self.u_f = np.full(yd.shape, self.p["u_floor"])
            else:
                u_f0 = np.asarray(u_f0, dtype=float)
                if u_f0.shape != yd.shape:
                    raise ControlError(f"DDILC: u_f0 must be {yd.shape}, got {u_f0.shape}")
                if not np.isfinite(u_f0).all():
                    raise ControlError(f"DDILC: u_f0 not finite at samples {_bad_rows(u_f0)}")
                self.u_f = u_f0 if clipped else np.clip(u_f0, self.p["u_floor"], 1.0)
        if self.p["memory"] == "restart":
            self.reset_estimates()
        m, nb = self.m, self.blocks
        if self.backend != "numba":
            self.e_log = np.zeros((n, m))
            self.ub_log = np.zeros((n, m))
            self.u_log = np.zeros((n, m))
        self._hist = np.zeros(m * nb)
        self._reg = np.zeros(m * nb)
        self._e_prev = np.zeros(m)
        self._y_prev = np.zeros(m)
        self._u_prev = np.zeros(m)
        self._du = np.zeros(m)
        self._ub = np.zeros(m)
        self._ub_law = np.zeros(m)
        self._dub = np.zeros(m)
        self.phi_resets = 0
        #: Steps whose command was clipped (Table 1's sat(u)), of the commands applied.
        self.saturated = 0
        #: Steps computed across gaps (:meth:`step_across`): commands never applied.
        self.virtual_steps = 0
        #: Of those, the steps whose command was clipped.
        self.virtual_saturated = 0
        self._n = n
        self._total = self.p["phi_increment"] == "total"
        if self.backend == "numba":
            # The kernel's arrays: float64, C-contiguous, writable (one compilation for all runs).
            # A 60 s trial's logs are 22 MB: the previous trial's are reused (every sample a trial
            # reaches is written before it is read; the rest is never read), and the desired
            # outputs are copied only when they are new: this runs in a control period.
            if self._yd_src is not yd_in or self._k_yd.shape != yd.shape:
                self._k_yd = np.array(yd, dtype=float, order="C")
                self._yd_src = yd_in
            self.u_f = np.require(self.u_f, dtype=float, requirements=("C", "W"))
            self._k_logs = self._trial_logs(n)
            self.e_log, self.ub_log, self.u_log = self._k_logs
            self._k_st = np.zeros((kernels.DS_ROWS, m))
            self.phi = np.require(self.phi, dtype=float, requirements=("C", "W"))
            self.xi = np.require(self.xi, dtype=float, requirements=("C", "W"))
        # Phi and Xi as the trial finds them: a trial cut short gives them back (end_trial).
        self._at_start = (self.phi.copy(), self.xi.copy())

    def _trial_logs(self, n: int) -> np.ndarray:
        """The kernel's (3, n, m) trial logs: the last ones again if their shape fits, else new."""
        logs = self._k_logs_pool
        if logs is None or logs.shape != (3, n, self.m):
            logs = self._k_logs_pool = np.zeros((3, n, self.m))
        return logs

    def reserve(self, yd: np.ndarray) -> None:
        """For a trial on ``yd`` (N, m) (m): allocate (and touch) its logs and copy ``yd`` for
        the kernel now, not in the trial's first control period."""
        if self.backend == "numba":
            self._trial_logs(len(yd)).fill(0.0)
            self._k_yd = np.array(yd, dtype=float, order="C")
            self._yd_src = yd

    def step(self, i: int, y: np.ndarray) -> np.ndarray:
        """Excitations u(i) (m,) in [u_floor, 1] from the measured outputs y(i) (m,) (m).

        The compiled kernel (``backend="numba"``) or the numpy reference, same results to rounding.
        Both refuse the same calls (ControlError): no trial begun, ``i`` outside the trial's
        samples (no negative index from the end), ``y`` of another shape than (m,) (no
        broadcasting), a non-finite entry in ``y`` (nothing is updated then: one NaN would
        stay in Phi, Xi and, through the learning update, u_f).
        """
        if self.yd is None:
            raise ControlError("DDILC: step without begin_trial")
        if not 0 <= i < self._n:
            raise ControlError(f"DDILC: sample {i} outside the trial's 0..{self._n - 1}")
        m = self.m
        # The kernel's one signature: float64 (m,), C-contiguous, aligned, writable (flags.carray).
        if type(y) is not np.ndarray or y.dtype is not _F8 or not y.flags.carray:
            y = np.array(y, dtype=float)
        if y.shape != (m,):
            raise ControlError(f"DDILC: measured outputs must have shape ({m},), got {y.shape}")
        if self.backend != "numba":
            if not np.isfinite(y).all():
                raise self._nonfinite_error(i, y)
            return self._step_numpy(i, y)
        u = np.empty(m)
        try:
            resets, sat = kernels.ddilc_step(
                i, y, self._k_yd, self.u_f, self.phi, self.phi_init, self.xi, self.xi_lo, self.xi_hi,
                self._hist, self._reg, self._k_st, self._k_logs, self._k_prm, self._fixed, self._total, u,
            )  # fmt: skip
        except np.linalg.LinAlgError as exc:
            raise self.singular_error(exc) from exc
        if resets < 0:  # the kernel refused a non-finite y and changed nothing
            raise self._nonfinite_error(i, y)
        self.phi_resets += resets
        self.saturated += sat
        return u

    @staticmethod
    def _nonfinite_error(i: int, y: np.ndarray) -> ControlError:
        bad = np.flatnonzero(~np.isfinite(y))
        return ControlError(
            f"DDILC: measured outputs at sample {i} are not finite (output(s) {bad.tolist()}: "
            f"{y[bad].tolist()}); refused, nothing learned from them"
        )

    def kernel_args(self) -> tuple | None:
        """:func:`~ltdm_control.kernels.ddilc_step`'s arguments after ``y`` and before ``u``.

        The live state arrays, updated in place by the kernel, for a compiled loop that runs
        the steps itself (it adds the kernel's Phi resets and saturated steps to
        :attr:`phi_resets` and :attr:`saturated`, turns ``LinAlgError`` into
        :meth:`singular_error`, and stops on a negative count of resets: the kernel refused a
        non-finite y and changed nothing). None when :meth:`step` would not use the kernel
        (numpy backend, or no trial begun).
        """
        if self.backend != "numba" or self.yd is None:
            return None
        return (
            self._k_yd, self.u_f, self.phi, self.phi_init, self.xi, self.xi_lo, self.xi_hi,
            self._hist, self._reg, self._k_st, self._k_logs, self._k_prm, self._fixed, self._total,
        )  # fmt: skip

    @staticmethod
    def singular_error(exc: Exception) -> ControlError:
        """The error of a step whose fixed point has no solution (the kernel's ``LinAlgError``)."""
        return ControlError(f"DDILC fixed point: I + Xi_1 Phi is singular ({exc})")

    def _step_numpy(self, i: int, y: np.ndarray) -> np.ndarray:
        """:meth:`step` by the numpy reference (the functions above)."""
        p, m = self.p, self.m
        e = self.yd[i] - y
        if i > 0:
            de = e - self._e_prev
            # Step 3 of Table 1: Phi by eq. 22 and its reset rules.
            du = self._du if self._total else self._dub
            self.phi = projection_update(self.phi, y - self._y_prev, du, p["rho"], p["mu"])
            self.phi, mask = reset_phi(self.phi, self.phi_init, p["phi_c1"], p["phi_c2"], p["phi_a"])
            self.phi_resets += int(mask.sum())
            # Shift the history of error increments: hist = [de(t), ..., de(t-b+1)], b blocks.
            hist = self._hist
            hist[m:] = hist[:-m]
            hist[:m] = de
            # Step 4: Xi by eq. 20, for the decision whose outcome e(t) we now see.
            reg_used = hist if self._fixed else self._reg
            eta = xi_step_size(p["eta"], p["xi_eta_n"], p["xi_eps"], self.phi, reg_used)
            self.xi = np.clip(
                xi_update(self.xi, self.phi, e, reg_used, eta, p["lam"]), self.xi_lo, self.xi_hi
            )
            # Step 2: the feedback increment (eq. 26, 28).
            if self._fixed:
                i1 = min(i + 1, self._n - 1)
                pred = self.yd[i1] - self.yd[i]
                if self._total:  # Phi answers du = du_b + du_f: the known du_f(t) part is predicted
                    pred = pred - self.phi @ (self.u_f[i] - self.u_f[i - 1])
                dub = fixed_point_increment(self.xi, self.phi, pred, hist[: m * (self.blocks - 1)])
            else:
                self._reg = hist.copy()
                dub = self.xi @ hist
            ub_law = self._ub_law + dub
        else:
            ub_law = np.zeros(m)
        uf = self.u_f[i]
        u = ub_law + uf
        ub = ub_law
        lo = p["u_floor"]
        if u.min() < lo or u.max() > 1.0:
            self.saturated += 1
            u = np.clip(u, lo, 1.0)
            ub = u - uf  # the feedback applied
            if self.p["saturation"] == "back_calculate":  # the law goes on from it
                ub_law = ub
        self._ub_law = ub_law
        self._dub = ub - self._ub
        # The whole input increment du(t) = u(t) - u(t-1); at t = 0, u(-1) is unknown (what ran
        # before the trial is not this law's), so none: the first Phi update changes nothing.
        self._du = u - self._u_prev if i > 0 else np.zeros(m)
        self._ub = ub
        self._u_prev = u
        self._e_prev = e
        # A copy: the caller may pass one array updated in place (the compensator's length
        # filter returns its own state), and y - y_prev would then be 0 at every step.
        self._y_prev[...] = y
        self.e_log[i] = e
        self.ub_log[i] = ub
        self.u_log[i] = u
        return u

    def step_across(self, i0: int, i: int, y: np.ndarray) -> np.ndarray:
        """u(i) (m,) after the samples ``i0 < s < i`` went without a measurement (late periods).

        The feedback law runs through the missing samples on outputs interpolated linearly
        between y(i0) and ``y`` (m,) (m), so that its increments stay per-sample and its
        records (the learning update's data) are filled; Phi and Xi are updated along the way
        (the law's steps use them) and then restored to what they were before the gap: the
        plant held u(i0) meanwhile, and the increments seen across the gap are no
        input-output data of this law.

        The plant held u(i0) until u(i): the input increment the next step's Phi update (eq. 22)
        pairs with the measured y(i+1) - y(i) is therefore u(i) - u(i0) (``phi_increment =
        "total"``; u_b(i) - u_b(i0) with ``"feedback"``), not the last virtual step's (about
        1/g of it, before the twelfth session). The virtual steps' u were never applied: they
        are counted in :attr:`virtual_steps`, their saturations in :attr:`virtual_saturated`,
        not in :attr:`saturated` (the end's ``saturated_fraction`` is over applied commands).
        """
        g = i - i0
        if g <= 1 or i0 < 0:
            return self.step(i, y)
        y = np.asarray(y, dtype=float)
        if self.yd is None:
            raise ControlError("DDILC: step without begin_trial")
        y0 = self.yd[i0] - self.e_log[i0]
        phi, xi, resets, sat = self.phi.copy(), self.xi.copy(), self.phi_resets, self.saturated
        try:
            for s in range(1, g):
                self.step(i0 + s, y0 + (s / g) * (y - y0))
            self.virtual_steps += g - 1
            self.virtual_saturated += self.saturated - sat
            self.saturated = sat
            u = self.step(i, y)
        finally:
            self.phi[...] = phi
            self.xi[...] = xi
            self.phi_resets = resets
        du, dub = u - self.u_log[i0], self.ub_log[i] - self.ub_log[i0]  # what the plant saw
        if self.backend == "numba":
            self._k_st[kernels.DS_DU] = du
            self._k_st[kernels.DS_DUB] = dub
        else:
            self._du, self._dub = du, dub
        return u

    def end_trial(self, n_steps: int | None = None) -> dict[str, Any]:
        """Learning update of u_f (eq. 25 on the iteration axis) and the trial's statistics.

        ``n_steps``: samples actually run (default all). A trial cut short (``n_steps`` < N: a
        pause, a stop, a lost trial) changes no learned state: u_f is not updated, the iteration
        count stays, and Phi and Xi go back to what they were at its :meth:`begin_trial` (module
        docs, "Abandoned trials"); its statistics are those of the samples it ran.
        """
        return drain(self.end_trial_steps(n_steps, pieces=False))

    def end_trial_steps(self, n_steps: int | None = None, *, pieces: bool = True) -> Iterator[None]:
        """:meth:`end_trial` as a generator returning the statistics: with ``pieces``, a piece for
        them and one per muscle (the same numbers; the whole update in one call is faster)."""
        if self.yd is None:
            raise ControlError("DDILC: end_trial without begin_trial")
        n = self._n if n_steps is None else int(n_steps)
        err = np.abs(self.e_log[:n])
        stats = {
            "iteration": self.iteration,
            "y_error_mean_mm": float(err.mean() * 1e3) if n else float("nan"),
            "y_error_rms_mm": float(np.sqrt((err**2).mean()) * 1e3) if n else float("nan"),
            "y_error_max_mm": float(err.max() * 1e3) if n else float("nan"),
            "phi_resets": self.phi_resets,
            "saturated_fraction": self.saturated / max(n - self.virtual_steps, 1),  # of applied ones
            "virtual_steps": self.virtual_steps,
            "u_mean": float(self.u_log[:n].mean()) if n else float("nan"),
            "xi_diag_mean": float(np.mean(np.diag(self.xi[:, : self.m]))),
            "learned": n == self._n,
        }
        self.yd = None  # the trial is closed from here on; the update (if any) finishes it
        if n != self._n:
            self._restore_start()
        else:
            if pieces:
                yield  # the statistics (~10 ms for a 60 s trial) are a piece of their own
            p = self.p
            u_b = None
            if p["absorb_feedback"]:
                gain = p["absorb_gain"]
                u_b = self.ub_log if gain == 1.0 else gain * self.ub_log
            args = (self.u_f, self.e_log, p["beta"], p["lead"])
            kw = dict(u_b=u_b, q_cutoff=p["q_cutoff"], q_order=p["q_order"], dt=self.dt, lower=p["u_floor"])
            try:
                if pieces:
                    self.u_f = yield from feedforward_update_steps(*args, upper=1.0, **kw)
                else:
                    self.u_f = feedforward_update(*args, upper=1.0, **kw)
            except Exception:
                # a failed update learns nothing from the trial, as a cut-short one (Phi, Xi back)
                self._restore_start()
                raise
            self.iteration += 1
        return stats

    def state_dict(self) -> dict[str, np.ndarray]:
        """u_f (N, m) (or an empty array), Phi (m, m), Xi (m, m b), iteration, ``dt``, the
        control period (s) they were learned at (:func:`check_period`), and the seeds the
        gains gave Phi and Xi (:data:`SEED_KEYS`: their start values and Xi's bounds)."""
        return {
            "u_f": np.array(self.u_f) if self.u_f is not None else np.zeros((0, self.m)),
            "phi": self.phi.copy(),
            "xi": self.xi.copy(),
            "iteration": np.array(self.iteration, dtype=np.int64),
            "dt": np.array(self.dt),
            **{k: np.array(v) for k, v in zip(SEED_KEYS, self._seeds(), strict=True)},
        }

    def _seeds(self) -> tuple[np.ndarray, ...]:
        return self.phi_init, self.xi_init, self.xi_lo, self.xi_hi

    def _seeds_changed(self, state: dict[str, Any]) -> bool:
        """Whether ``state`` records seeds of Phi and Xi (:data:`SEED_KEYS`) of this core's
        shapes but other values (a gain changed; another window or causality is another shape,
        refused by :meth:`load_state_dict`)."""
        if not all(k in state for k in SEED_KEYS):
            return False
        changed = False
        for k, own in zip(SEED_KEYS, self._seeds(), strict=True):
            try:
                theirs = np.asarray(state[k], dtype=float)
            except (TypeError, ValueError) as exc:
                raise ControlError(f"DDILC state: {k} is not numbers ({exc})") from None
            if theirs.shape != own.shape:
                return False
            changed = changed or not np.array_equal(theirs, own)
        return changed

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (checks shapes, the control period with
        :func:`check_period`, and values with :func:`check_state`); nothing changes on a
        ControlError."""
        check_period(state, self.dt)
        u_f, phi, xi, it = check_state(state, self.p["u_floor"])
        reseeded = self._seeds_changed(state)
        if reseeded:
            # Learned with other gains (kp, kd, phi0, Xi's bounds ...): Phi and Xi
            # start from these gains' seeds, as the user set them (Xi *is* the PD gain at the
            # defaults, where it barely adapts); u_f and the iteration carry over.
            phi, xi = self.phi_init.copy(), self.xi_init.copy()
            _log.warning(
                "ddilc: the learned state's Phi and Xi were seeded by other gains than these; "
                "they restart from the new gains' seeds (u_f and iteration %d carry over)",
                it,
            )
        if phi.shape != self.phi_init.shape or xi.shape != self.xi_init.shape:
            raise ControlError(
                f"DDILC state shapes Phi {phi.shape}, Xi {xi.shape} do not match "
                f"{self.phi_init.shape}, {self.xi_init.shape} "
                f"(window l_e={self.le}, causality {self.p['causality']})"
            )
        if u_f.ndim != 2 or u_f.shape[1] != self.m:
            raise ControlError(f"DDILC state u_f must be (N, {self.m}), got {u_f.shape}")
        self.u_f = u_f.copy() if u_f.shape[0] else None
        self.phi = phi.copy()
        self.xi = xi.copy()
        self.iteration = it
        self._loaded = True
        # Loaded during a trial (not the session's way): a cut-short end gives back this state.
        self._at_start = (self.phi.copy(), self.xi.copy())


# ---------------------------------------------------------------------------
# The controller of the arm
# ---------------------------------------------------------------------------


class DdilcController(Controller):
    """DDILC on the arm: y = the 15 measured muscle lengths, u = 15 excitations.

    Args:
        params: ``ddilc.*`` values (with or without the prefix).
        baseline: optional callable ``trajectory -> u0 (N, 15)``, the static
            co-contraction baseline that starts u_f (``ddilc.baseline="static"``);
            see ``controller.StaticBaseline``. Without it the constant floor is used.
        backend: ``"auto"``, ``"numba"`` or ``"numpy"``, passed to :class:`DdilcCore`.

    The learned u_f belongs to one trajectory (one value per sample): a saved state carries the
    :func:`trajectory_fingerprint` of the trajectory it was learned on, and a loaded state is
    checked against the trajectory of the first :meth:`prepare` or :meth:`begin_trial`
    (ControlError on another one). A state saved before fingerprints were (none in the file) is
    refused when its u_f has another number of samples, and taken with a logged warning when
    the number fits (the path itself cannot be checked then; the next save adds the fingerprint).
    """

    name = "ddilc"

    def __init__(self, params: dict[str, Any] | None = None, *, baseline=None, backend: str = "auto") -> None:
        super().__init__()
        self.params = {k.removeprefix("ddilc."): v for k, v in (params or {}).items()}
        ddilc_values(self.params)  # bad values fail here, not at the first trial
        self.baseline = baseline
        self.backend = backend
        self.core: DdilcCore | None = None
        self._pending_state: dict | None = None
        self._prepared: tuple[Any, np.ndarray] | None = None  # (trajectory, its static start)
        #: The fingerprint of the trajectory u_f was learned on (None: unknown or nothing learned).
        self._fp: dict[str, np.ndarray] | None = None
        self._fingerprint = FingerprintCache()
        self._unchecked = False  # a loaded state not yet checked against a trajectory
        self._state_source = "the loaded learned state"

    def _ensure_core(self, dt: float) -> DdilcCore:
        """The core for control period ``dt`` (s): the one there is, or a new one (with the loaded
        state, if one waits). ControlError, naming both periods, when the period changed and
        the core holds learning: u_f, Phi and Xi are per sample, and a new core would drop them
        (it did, silently, until the twelfth session). Nothing changes on an error."""
        core = self.core
        if core is not None and abs(core.dt - dt) <= 1e-12:
            return core
        if core is not None and core.holds_learning:
            raise ControlError(
                f"ddilc: the control period changed from {core.dt * 1e3:g} ms to {dt * 1e3:g} ms, and "
                f"what was learned at {core.dt * 1e3:g} ms (iteration {core.iteration}: u_f, Phi, Xi, "
                "all per sample) does not carry over; keep the period, or reset the learning first"
            )
        new = DdilcCore(15, dt, self.params, backend=self.backend)
        if self._pending_state is not None:
            new.load_state_dict(self._pending_state)  # ControlError if learned at another period
            self._pending_state = None
        self.core = new
        return new

    def _needs_static_start(self, core: DdilcCore, trajectory: Any) -> bool:
        """No u_f learned for this trajectory's length, and a static baseline to start from."""
        fresh = core.u_f is None or core.u_f.shape[0] != len(trajectory.t)
        return fresh and core.p["baseline"] == "static" and self.baseline is not None

    def _check_loaded(self, trajectory: Any) -> None:
        """A loaded state's u_f must have been learned on ``trajectory``: ControlError if not."""
        if not self._unchecked:
            return
        u_f = self._pending_state.get("u_f") if self._pending_state is not None else None
        if u_f is None and self.core is not None:
            u_f = self.core.u_f
        n_uf = len(u_f) if u_f is not None and np.ndim(u_f) == 2 else 0
        if n_uf:
            fp, saved = self._fingerprint(trajectory), self._fp
            fresh = (
                "; to start afresh delete the file, or choose another experiment.state_file"
                if self._state_source.startswith("state file")
                else "; to start afresh reset the learning"
            )
            if saved is None and n_uf != int(fp["trajectory_samples"]):
                raise ControlError(
                    f"ddilc: {self._state_source} has a u_f of {n_uf} samples and no record of its "
                    f"trajectory (saved by an older version), and this trajectory has "
                    f"{describe_fingerprint(fp)}: it was learned on another trajectory{fresh}"
                )
            if saved is None:
                _log.warning(
                    "ddilc: %s has no record of the trajectory it was learned on (saved by an older "
                    "version); its u_f has this trajectory's %d samples and is taken as learned on it",
                    self._state_source,
                    n_uf,
                )
            elif not same_trajectory(saved, fp):
                was, now = float(saved["trajectory_dt"]), float(fp["trajectory_dt"])
                period = (
                    f"; the control period changed from {was * 1e3:g} ms to {now * 1e3:g} ms"
                    if abs(was - now) > 1e-12
                    else ""
                )
                raise ControlError(
                    f"ddilc: {self._state_source} was learned on another trajectory "
                    f"({describe_fingerprint(saved)}) than this one ({describe_fingerprint(fp)})"
                    f"{period}{fresh}"
                )
            self._fp = fp
        self._unchecked = False

    def prepare(self, trajectory: Any) -> None:
        """Do now what the first :meth:`begin_trial` on ``trajectory`` would: the static start
        (hundreds of ms for a 60 s path), the Q-filter's import and the check of a loaded state
        against ``trajectory`` (ControlError on another one). Nothing changes otherwise."""
        import scipy.signal  # noqa: F401 - the learning update's filter; ~0.8 s on first import

        check_trajectory(trajectory, ("y",))
        check_q_cutoff(ddilc_values(self.params)["q_cutoff"], float(trajectory.dt))  # not after a trial
        self._check_loaded(trajectory)
        self._fingerprint(trajectory)  # for the saves after its trials
        core = self._ensure_core(float(trajectory.dt))
        prepared = self._prepared
        if prepared is not None and prepared[0] is trajectory:
            pass  # prepared already (a session's controller set again)
        elif self._needs_static_start(core, trajectory):
            u0 = np.clip(np.asarray(self.baseline(trajectory), dtype=float), core.p["u_floor"], 1.0)
            self._prepared = (trajectory, u0)
        core.reserve(trajectory.y)  # the trial's logs (22 MB for 60 s) and desired outputs, now
        if core.backend == "numba":  # load the compiled kernel (~30 ms) on a throwaway core
            y = np.asarray(trajectory.y, dtype=float)[:2]
            scratch = DdilcCore(core.m, core.dt, self.params, backend="numba")
            scratch.begin_trial(y)
            scratch.step(0, y[0])

    def begin_trial(self, k: int, trajectory: Any) -> None:
        check_trajectory(trajectory, ("y",))
        self._check_loaded(trajectory)
        core = self._ensure_core(float(trajectory.dt))  # first: nothing changes if refused
        self._fp = self._fingerprint(trajectory)  # u_f is this trajectory's from here on
        u0, clipped = None, False
        if self._needs_static_start(core, trajectory):
            prepared = self._prepared
            clipped = prepared is not None and prepared[0] is trajectory
            u0 = prepared[1] if clipped else self.baseline(trajectory)
        self._prepared = None
        core.begin_trial(trajectory.y, u0, clipped=clipped)
        self.k = k
        self._trial_open = True

    def step(self, i: int, measurement: Any) -> np.ndarray:
        return self.core.step(i, measurement.muscle_length)

    def step_across(self, i0: int, i: int, measurement: Any) -> np.ndarray:
        return self.core.step_across(i0, i, measurement.muscle_length)

    def end_trial(self, n_steps: int | None = None) -> dict[str, Any]:
        return drain(self.end_trial_steps(n_steps, pieces=False))

    def end_trial_steps(self, n_steps: int | None = None, *, pieces: bool = True) -> Iterator[None]:
        """:meth:`end_trial` in pieces (one per muscle), for a session that holds the arm meanwhile."""
        if not self._trial_open:
            raise ControlError("ddilc: end_trial without begin_trial")
        self._trial_open = False
        stats = yield from self.core.end_trial_steps(n_steps, pieces=pieces)
        self.iteration = self.core.iteration
        return stats

    def state_dict(self) -> dict[str, np.ndarray]:
        """u_f, Phi, Xi, iteration and, with a u_f, the fingerprint of its trajectory."""
        if self.core is None:
            if self._pending_state is None:
                raise ControlError("ddilc: no state yet (run a trial or load one first)")
            state = {k: v for k, v in self._pending_state.items() if k not in FINGERPRINT_KEYS}
        else:
            state = self.core.state_dict()
        if self._fp is not None and state["u_f"].shape[0]:
            state.update({k: np.array(v) for k, v in self._fp.items()})
        return state

    def load(self, path: str | os.PathLike) -> None:
        """Read a state written by :meth:`save`; it is checked against the trajectory of the next
        :meth:`prepare` or :meth:`begin_trial`."""
        super().load(path)
        self._state_source = f"state file {os.fspath(path)}"

    def load_state_dict(self, state: dict[str, Any]) -> None:
        present = [k for k in FINGERPRINT_KEYS if k in state]
        if present and len(present) != len(FINGERPRINT_KEYS):
            raise ControlError(
                f"ddilc: state has {', '.join(present)} but not all of {', '.join(FINGERPRINT_KEYS)}"
            )
        fp = {k: np.array(state[k]) for k in FINGERPRINT_KEYS} if present else None
        core = self.core
        was = state_period(state)
        if core is not None and core.yd is None and was is not None and abs(was - core.dt) > 1e-12:
            # Learned at another period than the last trial's: the state replaces everything
            # learned, so it waits for the core of the next trajectory's period (checked there).
            core = None
        if core is None:
            _, _, _, it = check_state(state, ddilc_values(self.params)["u_floor"])  # now, not at the core
            self.core = None
            self._pending_state = dict(state)
            self.iteration = it
        else:
            self.core.load_state_dict(state)
            self.iteration = self.core.iteration
        self._fp = fp
        self._unchecked = True
        self._state_source = "the loaded learned state"

    def reset_learning(self) -> None:
        super().reset_learning()
        self._pending_state = None
        self._fp = None
        self._unchecked = False
        if self.core is not None:
            self.core.reset_learning()
