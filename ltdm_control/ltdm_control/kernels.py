"""Compiled per-step kernels of the control loop's hot path (numba), with a numpy fallback.

Two kernels, one per 1 ms step each:

* :func:`muscle_step` — one step of the 15 Thelen muscles (activation dynamics, eq. 1-2, and the
  safeguarded implicit fiber solve of :meth:`ltdm_control.muscle.HillMuscles.step`);
* :func:`ddilc_step` — one step of DDILC (projection update of Phi, eq. 22, its reset rules,
  the Xi update, eq. 20, the feedback increment, eq. 26/28, saturation with anti-windup, the
  logs), as :meth:`ltdm_control.ddilc.DdilcCore.step`.

Each kernel is a scalar transcription of the numpy reference (which stays in ``muscle.py`` and
``ddilc.py`` as ``backend="numpy"``), operation for operation in the same order, so the results
agree to rounding (``exp`` and the BLAS sums may differ in the last bit); ``tests/test_kernels.py``
holds them to 1e-10 relative over long sequences. They work in place on state arrays the caller
preallocates (float64, C-contiguous, writable) and never allocate per call except where noted.

numba is optional: :data:`AVAILABLE` is False when it cannot be imported, or when the environment
variable ``LTDM_KERNELS=numpy`` forces the reference; the callers then use the numpy code (logged
once). Compiled code is cached on disk (``cache=True``): the first run on a machine pays a few
seconds of compilation, later runs load it.
"""

from __future__ import annotations

import logging
import math
import os

import numpy as np

_log = logging.getLogger("ltdm_control.kernels")

#: Why the compiled kernels are not used ("" when they are).
REASON = ""
if os.environ.get("LTDM_KERNELS", "").strip().lower() == "numpy":
    REASON = "LTDM_KERNELS=numpy"
    AVAILABLE = False
else:
    try:
        import numba as _numba

        AVAILABLE = True
    except ImportError as exc:  # pragma: no cover - depends on the environment
        REASON = f"numba is not importable ({exc})"
        AVAILABLE = False

_warned = False


def use_compiled(requested: str, who: str) -> bool:
    """Whether ``who`` runs the compiled kernels for ``backend=requested`` ("auto", "numba", "numpy").

    Raises:
        ValueError: an unknown backend name, or "numba" when numba is not available
            (the callers turn it into their own error kind).
    """
    global _warned
    if requested == "numpy":
        return False
    if requested not in ("auto", "numba"):
        raise ValueError(f"{who}: backend must be 'auto', 'numba' or 'numpy', got {requested!r}")
    if AVAILABLE:
        return True
    if requested == "numba":
        raise ValueError(f"{who}: backend 'numba' requested but {REASON}")
    if not _warned:
        _warned = True
        _log.warning("compiled kernels off (%s): the control loop uses the slower numpy code", REASON)
    return False


def _njit(fn):
    if not AVAILABLE:
        return fn
    return _numba.njit(cache=True, error_model="numpy", fastmath=False)(fn)


# ------------------------------------------------------------------------------------------------
# Muscle step
# ------------------------------------------------------------------------------------------------

#: Rows of the per-muscle constant table ``P`` (shape (9, n)) of :func:`muscle_step`.
MP_LOPT, MP_LS, MP_EPS_TOE, MP_TOE_K, MP_K_LIN, MP_H2, MP_LOPT_LS, MP_LM_MIN, MP_F0 = range(9)
#: Entries of the scalar constant vector ``S`` of :func:`muscle_step`.
(MS_DT, MS_T_ACT, MS_T_DEACT, MS_A_MIN, MS_VMAX, MS_GAMMA, MS_TOL, MS_PE_G, MS_PE_E, MS_DAMP,
 MS_TOE_A, MS_AF, MS_FV_C, MS_FLEN, MS_FV_VHI, MS_FV_FHI, MS_FV_DVHI, MS_FV_DVLO, MS_ITERS,
 MS_CAP) = range(20)  # fmt: skip
#: Rows of the work array ``W`` (shape (8, n)) of :func:`muscle_step`.
_W_VSCALE, _W_VN, _W_LM, _W_LO, _W_HI, _W_NEW, _W_LM0 = range(7)


@_njit
def tendon_stiffness(lm, l_mt, P, S, f, t_lo, t_hi, out):
    """The tendons' stiffness dF/dl_mt (N/m) into ``out`` (n,), as ``HillMuscles.stiffness``:
    normalised fiber lengths ``lm`` (n,), muscle-tendon lengths ``l_mt`` (n,) m, the tables of
    :func:`muscle_step`; 0 where the command ``f`` (n,) N is within 1e-9 N of ``t_lo`` or
    ``t_hi`` (n,) (pass an empty ``f`` for no such test)."""
    toe_a = S[MS_TOE_A]
    test = f.shape[0] == lm.shape[0]
    for j in range(lm.shape[0]):
        if test and (f[j] <= t_lo[j] + 1e-9 or f[j] >= t_hi[j] - 1e-9):
            out[j] = 0.0
            continue
        s = math.sqrt(max(lm[j] * lm[j] - P[MP_H2, j], 1e-12))
        e = (l_mt[j] - P[MP_LOPT, j] * s) / P[MP_LS, j] - 1.0
        if e > P[MP_EPS_TOE, j]:
            df = P[MP_K_LIN, j]
        elif e > 0.0:
            df = toe_a * P[MP_TOE_K, j] * math.exp(P[MP_TOE_K, j] * e)
        else:
            df = 0.0
        out[j] = df * (P[MP_F0, j] / P[MP_LS, j])


@_njit
def _fv_value(v, af, c, flen, v_hi):
    """f_v at normalised velocity v (scalar), as ``muscle._fv_kernel``."""
    vc = min(max(v, -1.0), v_hi)
    vneg = min(vc, 0.0)
    vpos = max(vc, 0.0)
    den_c = 1.0 - vneg / af
    den_e = 1.0 + c * vpos
    base = (1.0 + vneg) / den_c + (1.0 + c * flen * vpos) / den_e - 1.0
    if vc <= 0.0:
        slope = (1.0 + 1.0 / af) / (den_c * den_c)
    else:
        slope = c * (flen - 1.0) / (den_e * den_e)
    return base + slope * (v - vc)


@_njit
def _solve_fv(A, Kv, F, af, c, flen, v_hi, f_hi, dv_hi, dv_lo):
    """Root vn of ``A f_v(vn) + Kv vn = F`` (scalar), as ``HillMuscles._solve_fv``."""
    if F < -Kv:
        return (F - A / dv_lo) / (A / dv_lo + Kv)
    if F <= A:
        b = -(af * (A + Kv) + F)
        g = -af * (A - F)
        q = -0.5 * (b - math.sqrt(max(b * b - 4.0 * Kv * g, 0.0)))
        return min(max(g / q, -1.0), 0.0)
    if F <= A * f_hi + Kv * v_hi:
        b = A * c * flen + Kv - F * c
        g = A - F
        disc = math.sqrt(max(b * b - 4.0 * Kv * c * g, 0.0))
        q = -0.5 * (b + (disc if b >= 0.0 else -disc))
        if b >= 0.0:  # g < 0: the positive root, as HillMuscles._solve_fv
            v_ecc = g / q if q != 0.0 else 0.0
        else:
            v_ecc = q / (Kv * c)
        return min(max(v_ecc, 0.0), v_hi)
    return (F - A * f_hi + A * v_hi / dv_hi) / (A / dv_hi + Kv)


@_njit
def muscle_step(u, l_mt, v_mt, a, lm, vn_prev, vscale_prev, tension, P, S, W, pennate, t_lo, t_hi, out):
    """One step of the n Hill muscles, in place.

    Args:
        u: excitations (n,) in [0, 1]. l_mt: muscle-tendon lengths (n,) m. v_mt: their velocities (n,) m/s.
        a, lm, vn_prev, vscale_prev, tension: the state (n,) each (activation, fiber length / l_opt,
            last normalised fiber velocity, its scale, tension N), updated in place.
        P: per-muscle constants (9, n), rows ``MP_*``. S: scalar constants, entries ``MS_*``.
        W: work array (8, n). pennate: whether any muscle is pennate (else ``s = lm`` exactly).
        t_lo, t_hi: bounds (n,) N of ``out``; out: the new tension clipped to them (n,) N, as
            ``np.minimum(np.maximum(tension, t_lo), t_hi)`` (a NaN stays NaN).

    Returns:
        The number of fiber-solve iterations (>= 1), or -1 when u is outside [0, 1] (or NaN),
        -2 when l_mt is not finite and positive or v_mt not finite; on an error nothing is changed.
    """
    n = a.shape[0]
    for k in range(n):
        if not (u[k] >= 0.0 and u[k] <= 1.0):
            return -1
    for k in range(n):
        if not (l_mt[k] > 0.0 and math.isfinite(l_mt[k]) and math.isfinite(v_mt[k])):
            return -2
    dt = S[MS_DT]
    t_act, t_deact, a_min = S[MS_T_ACT], S[MS_T_DEACT], S[MS_A_MIN]
    gamma, tol, damp, toe_a = S[MS_GAMMA], S[MS_TOL], S[MS_DAMP], S[MS_TOE_A]
    pe_g, pe_e = S[MS_PE_G], S[MS_PE_E]
    af, fv_c, flen, v_hi = S[MS_AF], S[MS_FV_C], S[MS_FLEN], S[MS_FV_VHI]
    f_hi, dv_hi, dv_lo, cap = S[MS_FV_FHI], S[MS_FV_DVHI], S[MS_FV_DVLO], S[MS_CAP]
    iters = int(S[MS_ITERS])
    dtv = dt * S[MS_VMAX]
    pe_ratio = pe_g / pe_e
    half = -0.5 * dt
    vscale = W[_W_VSCALE]
    vn = W[_W_VN]
    lmi = W[_W_LM]
    lo_b = W[_W_LO]
    hi_b = W[_W_HI]
    vnew = W[_W_NEW]
    lm0 = W[_W_LM0]
    for k in range(n):
        # Activation (eq. 1-2), as muscle.activation_step.
        uk = min(max(u[k], a_min), 1.0)
        ak = a[k]
        rising = uk >= ak
        scale = 0.5 + 1.5 * ak
        tau = t_act * scale if rising else t_deact / scale
        scale = 0.5 + 1.5 * (uk + (ak - uk) * math.exp(half / tau))
        tau = t_act * scale if rising else t_deact / scale
        ak = uk + (ak - uk) * math.exp(-dt / tau)
        a[k] = ak
        vs = 1.0 / (dtv * (0.25 + 0.75 * ak))
        vscale[k] = vs
        lm0[k] = lm[k]
        v = vn_prev[k] * (vs / vscale_prev[k])  # the last step's fiber-length change
        vn[k] = v
        lmi[k] = max(lm[k] + v / vs, P[MP_LM_MIN, k])
        lo_b[k] = -np.inf
        hi_b[k] = np.inf
    it_done = 0
    for it in range(iters):
        change = 0.0
        for k in range(n):
            lmk = lmi[k]
            vs = vscale[k]
            vk = vn[k]
            lopt, ls, eps_toe, toe_k, k_lin = (
                P[MP_LOPT, k], P[MP_LS, k], P[MP_EPS_TOE, k], P[MP_TOE_K, k], P[MP_K_LIN, k]
            )  # fmt: skip
            if pennate:
                h2 = P[MP_H2, k]
                s = math.sqrt(max(lmk * lmk - h2, 1e-12))
                inv_cos = lmk / s
            else:
                s = lmk
            strain = (l_mt[k] - lopt * s) / ls - 1.0
            ex = math.exp(toe_k * min(max(strain, 0.0), eps_toe))
            ft = toe_a * (ex - 1.0) + k_lin * max(strain - eps_toe, 0.0)
            if strain > eps_toe:
                dft = k_lin
            elif strain > 0.0:
                dft = (toe_a * toe_k) * ex
            else:
                dft = 0.0
            if pennate:
                kt = dft * P[MP_LOPT_LS, k] * inv_cos * inv_cos + ft * h2 / (s * s * s)
                ft = ft * inv_cos
            else:
                kt = dft * P[MP_LOPT_LS, k]
            x = lmk - 1.0
            A = a[k] * math.exp(-(x * x) / gamma)
            epe = math.exp(min(pe_g * max(x, 0.0), cap))
            kp = kt + pe_ratio * epe if x > 0.0 else kt + 0.0
            Kv = (kp + damp) / vs
            fpe = (epe - 1.0) / pe_e
            F = ft - fpe + kp * vk / vs
            v_new = _solve_fv(A, Kv, F, af, fv_c, flen, v_hi, f_hi, dv_hi, dv_lo)
            if it:
                fv = _fv_value(vk, af, fv_c, flen, v_hi)
                if ft - A * fv - fpe - damp * vk / vs > 0.0:
                    lo_b[k] = vk
                else:
                    hi_b[k] = vk
                lo, hi = lo_b[k], hi_b[k]
                if (v_new < lo or v_new > hi) and math.isfinite(lo + hi):
                    v_new = 0.5 * (lo + hi)
            vnew[k] = v_new
            d = abs(v_new - vk)
            if d > change or d != d:  # a max that keeps a NaN, as ndarray.max
                change = d
        for k in range(n):
            vn[k] = vnew[k]
            lmi[k] = max(lm0[k] + vnew[k] / vscale[k], P[MP_LM_MIN, k])
        it_done += 1
        if change <= tol:
            break
    for k in range(n):
        lmk = lmi[k]
        vn_prev[k] = (lmk - lm0[k]) * vscale[k]
        vscale_prev[k] = vscale[k]
        lm[k] = lmk
        if pennate:
            s = math.sqrt(max(lmk * lmk - P[MP_H2, k], 1e-12))
        else:
            s = lmk
        eps_toe = P[MP_EPS_TOE, k]
        strain = (l_mt[k] - P[MP_LOPT, k] * s) / P[MP_LS, k] - 1.0
        ex = math.exp(P[MP_TOE_K, k] * min(max(strain, 0.0), eps_toe))
        t = P[MP_F0, k] * (toe_a * (ex - 1.0) + P[MP_K_LIN, k] * max(strain - eps_toe, 0.0))
        tension[k] = t
        if t < t_lo[k]:
            t = t_lo[k]
        if t > t_hi[k]:
            t = t_hi[k]
        out[k] = t
    return it_done


# ------------------------------------------------------------------------------------------------
# DDILC step
# ------------------------------------------------------------------------------------------------

#: Entries of the parameter vector of :func:`ddilc_step`.
DP_RHO, DP_MU, DP_C1, DP_C2, DP_A, DP_ETA, DP_LAM, DP_FLOOR, DP_ETA_N, DP_XI_EPS, DP_LAW_STATE = range(11)
DP_SIZE = 11
#: Rows of the state array (DS_ROWS, m) of :func:`ddilc_step`: the state carried from step to
#: step, then the step's work rows (e, u_b, Phi's residual, Xi's gradient, du_b; no allocations),
#: then the feedback law's own state, unclipped (``DdilcCore._ub_law``; DS_UB is the applied u_b).
DS_E_PREV, DS_Y_PREV, DS_U_PREV, DS_DU, DS_UB, DS_DUB, _DW_E, _DW_UB, _DW_RESID, _DW_G, _DW_DUB = range(11)
DS_UB_LAW = 11
DS_ROWS = 12


@_njit
def _sign(x):
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    if x == 0.0:
        return 0.0
    return np.nan


@_njit
def ddilc_step(i, y, yd, u_f, phi, phi_init, xi, xi_lo, xi_hi, hist, reg, st, logs, prm, fixed, total, u):
    """One DDILC step at sample ``i``, in place (m outputs, b blocks of m in the regressor: the
    window l_e, and with ``fixed`` the predicted de^(t+1) ahead of them, b = l_e + 1).

    Args:
        i: sample index, 0 <= i < N. y: measured outputs (m,) m. yd: desired outputs (N, m) m.
        u_f: feed-forward (N, m). phi: Phi (m, m), updated. phi_init: its start (m, m).
        xi: Xi (m, m b), updated; xi_lo, xi_hi: its bounds. hist: [de(t), ..., de(t-b+1)]
            (m b,), updated. reg: the regressor of the last decision (m b,), updated.
        st: state and work rows ``DS_*`` (DS_ROWS, m), updated. logs: (3, N, m) e, u_b, u logs,
            row i written.
        prm: parameters ``DP_*``. fixed: causality "fixed_point". total: phi_increment "total".
        u: output, the excitations (m,).

    Returns:
        (number of Phi entries reset, 1 if u saturated else 0); (-1 - r, 0) when the output
        y[r] is not finite (the first such r), and then nothing is changed.
    """
    m = y.shape[0]
    for r in range(m):
        if not math.isfinite(y[r]):
            return -1 - r, 0
    le = hist.shape[0] // m
    n = yd.shape[0]
    e = st[_DW_E]
    for r in range(m):
        e[r] = yd[i, r] - y[r]
    resets = 0
    ub = st[_DW_UB]
    if i == 0:
        ub[:] = 0.0
    else:
        rho, mu = prm[DP_RHO], prm[DP_MU]
        c1, c2, pa = prm[DP_C1], prm[DP_C2], prm[DP_A]
        eta, lam = prm[DP_ETA], prm[DP_LAM]
        du = st[DS_DU] if total else st[DS_DUB]
        # Eq. 22: Phi + rho (dy - Phi du) du^T / (mu + |du|^2).
        dd = 0.0
        for c in range(m):
            dd += du[c] * du[c]
        gain = rho / (mu + dd)
        resid = st[_DW_RESID]
        for r in range(m):
            acc = 0.0
            for c in range(m):
                acc += phi[r, c] * du[c]
            resid[r] = (y[r] - st[DS_Y_PREV, r]) - acc
        ac2 = pa * c2
        for r in range(m):
            for c in range(m):
                p = phi[r, c] + resid[r] * du[c] * gain
                p0 = phi_init[r, c]
                s0 = _sign(p0)
                mag = abs(p)
                changed = s0 != 0.0 and _sign(p) != s0
                if r == c:
                    bad = mag < c2 or mag > ac2 or changed
                else:
                    bad = mag > c1 or changed
                if not math.isfinite(p):
                    bad = True
                if bad:
                    resets += 1
                    p = p0
                phi[r, c] = p
        # History of error increments.
        for j in range(m * le - 1, m - 1, -1):
            hist[j] = hist[j - m]
        for r in range(m):
            hist[r] = e[r] - st[DS_E_PREV, r]
        # Eq. 20: Xi + outer(eta Phi^T e - eta lam Xi r, r), clipped to its bounds.
        rv = hist if fixed else reg
        ncol = m * le
        g = st[_DW_G]
        eta_n = prm[DP_ETA_N]
        if eta_n > 0.0:  # the normalised step eta_n / (eps + |Phi|_F^2 |r|^2), as xi_step_size
            pp = 0.0
            for r in range(m):
                for c in range(m):
                    pp += phi[r, c] * phi[r, c]
            rr = 0.0
            for c in range(ncol):
                rr += rv[c] * rv[c]
            eta = eta_n / (prm[DP_XI_EPS] + pp * rr)
        el = eta * lam
        for r in range(m):
            pe = 0.0
            for c in range(m):
                pe += phi[c, r] * e[c]
            xr = 0.0
            for c in range(ncol):
                xr += xi[r, c] * rv[c]
            g[r] = eta * pe - el * xr
        for r in range(m):
            for c in range(ncol):
                x = xi[r, c] + g[r] * rv[c]
                xi[r, c] = min(max(x, xi_lo[r, c]), xi_hi[r, c])
        # Eq. 26/28: the feedback increment.
        dub = st[_DW_DUB]
        if fixed:
            i1 = min(i + 1, n - 1)
            mat = np.eye(m)
            rhs = np.zeros(m)
            # the predicted output increment's known part: dy_d(t+1), less Phi du_f(t) when Phi
            # answers the whole input increment ("total"), as fixed_point_increment
            pred = np.empty(m)
            for j in range(m):
                pred[j] = yd[i1, j] - yd[i, j]
                if total:
                    acc = 0.0
                    for c in range(m):
                        acc += phi[j, c] * (u_f[i, c] - u_f[i - 1, c])
                    pred[j] -= acc
            for r in range(m):
                for c in range(m):
                    acc = 0.0
                    for j in range(m):
                        acc += xi[r, j] * phi[j, c]
                    mat[r, c] += acc
                acc = 0.0
                for j in range(m):
                    acc += xi[r, j] * pred[j]
                acc2 = 0.0
                for j in range(m * (le - 1)):
                    acc2 += xi[r, m + j] * hist[j]
                rhs[r] = acc + acc2 if le > 1 else acc
            dub[:] = np.linalg.solve(mat, rhs)
        else:
            for c in range(ncol):
                reg[c] = hist[c]
            for r in range(m):
                acc = 0.0
                for c in range(ncol):
                    acc += xi[r, c] * hist[c]
                dub[r] = acc
        for r in range(m):
            ub[r] = st[DS_UB_LAW, r] + dub[r]
    lo = prm[DP_FLOOR]
    sat = 0
    law_state = prm[DP_LAW_STATE] != 0.0
    for r in range(m):
        st[DS_UB_LAW, r] = ub[r]  # saturation "law_state": the law's own state, unclipped
        u[r] = ub[r] + u_f[i, r]
        if u[r] < lo or u[r] > 1.0:
            sat = 1
    if sat:
        for r in range(m):
            u[r] = min(max(u[r], lo), 1.0)
            ub[r] = u[r] - u_f[i, r]  # the feedback applied
            if not law_state:  # "back_calculate": the law goes on from the feedback applied
                st[DS_UB_LAW, r] = ub[r]
    for r in range(m):
        st[DS_DUB, r] = ub[r] - st[DS_UB, r]
        # u(-1) is unknown (the trial's first sample): no increment, so Phi's first update is none.
        st[DS_DU, r] = u[r] - st[DS_U_PREV, r] if i > 0 else 0.0
        st[DS_UB, r] = ub[r]
        st[DS_U_PREV, r] = u[r]
        st[DS_E_PREV, r] = e[r]
        st[DS_Y_PREV, r] = y[r]
        logs[0, i, r] = e[r]
        logs[1, i, r] = ub[r]
        logs[2, i, r] = u[r]
    return resets, sat


# ------------------------------------------------------------------------------------------------
# A trial segment: DDILC, the muscles, the log row and the plant's period, step after step
# ------------------------------------------------------------------------------------------------

#: Entries of the progress vector of :func:`trial_segment` (int64, (SEG_SIZE,)).
SEG_DONE, SEG_PERIODS, SEG_STATUS, SEG_RESETS, SEG_SAT, SEG_ITERS = range(6)
SEG_SIZE = 6
#: :func:`trial_segment`'s status: ran to the end; the muscle kernel's -1 (u outside [0, 1]) and
#: -2 (bad lengths); a non-finite tension command; the simulation diverged.
SEG_OK, SEG_BAD_U, SEG_BAD_LENGTHS, SEG_BAD_COMMAND, SEG_DIVERGED = 0, -1, -2, -3, -4
#: Columns of a log row (the recorder's order): q, dq, length, velocity, tension, length_desired,
#: command, activation, ee, ee_desired.
ROW_WIDTHS = (7, 7, 15, 15, 15, 15, 15, 15, 3, 3)

if AVAILABLE:
    from llvmlite import ir as _ir
    from numba import types as _types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _c_call(typingctx, fn, a, b):
        """Call ``void fn(void *a, void *b)``; ``fn``, ``a``, ``b`` are addresses (int64)."""
        if not all(isinstance(x, _types.Integer) for x in (fn, a, b)):
            return None

        def codegen(context, builder, signature, args):
            ptr = _ir.IntType(8).as_pointer()
            fnty = _ir.FunctionType(_ir.VoidType(), [ptr, ptr])
            f = builder.inttoptr(args[0], fnty.as_pointer())
            builder.call(f, [builder.inttoptr(args[1], ptr), builder.inttoptr(args[2], ptr)])
            return context.get_dummy_value()

        return _types.void(fn, a, b), codegen

    _njit_nogil = _numba.njit(cache=True, error_model="numpy", fastmath=False, nogil=True)
else:  # pragma: no cover - without numba there is no compiled segment

    def _c_call(fn, a, b):
        raise RuntimeError("compiled segments need numba")

    def _njit_nogil(fn):
        return fn


@_njit
def _put(row, o, x):
    for c in range(x.shape[0]):
        row[o + c] = x[c]
    return o + x.shape[0]


@_njit_nogil
def trial_segment(i0, i1, plant, ctl, mus, traj, rec, prog):
    """Steps ``i0 .. i1 - 1`` of a running DDILC trial on the plain plant, without the GIL.

    Each step is what the Python loop does (``ExperimentSession.on_measurement`` then
    ``ArmPlant.step``), in the same order on the same numbers: :func:`ddilc_step` on the
    measured lengths, :func:`muscle_step` (clipped to the command limits), the hand position
    into the trial's error buffer, the log row, then the plant's period
    (``ltdm_sim.plant.PlantKernelView``).

    Args:
        i0, i1: the trial's samples to run (0 < i0 <= i1 < N: the trial's first and last
            steps stay with the Python loop).
        plant: ``(functions (3,) int64, pointers (2,) int64, qpos (7,), qvel (7,),
            ten_length (15,), ten_velocity (15,), ee_pos (3,), ctrl (15,), motor_tension (15,),
            max_tension (15,), bad_state (3,) int32, steps (int), dt (s), substeps)``.
        ctl: :func:`ddilc_step`'s arguments after ``y``, then its ``u`` (15,) (a work buffer).
        mus: :func:`muscle_step`'s arguments after ``v_mt``, ending with its ``out`` (15,).
        traj: ``(y_d (N, 15) m, p_d (N, 3) m, ee_log (N, 3) m)``: ee_log row i is written.
        rec: ``(rows (R, 110), times (R,) s, j0)``: row ``j0 + i - i0`` is step i's log row
            (:data:`ROW_WIDTHS`); R = 0 records nothing.
        prog: int64 (SEG_SIZE,), written: steps done (the session's part), plant periods run,
            status (``SEG_*``), and the Phi resets, saturated steps and muscle iterations summed.
            A step that stops at the plant (status -3, -4) counts as done, its period not.
    """
    fns, ptrs, qpos, qvel, ten_l, ten_v, ee, ctrl, mt, t_max, bad_state, steps0, dt, nsub = plant
    yd, u_f, phi, phi_init, xi, xi_lo, xi_hi, hist, reg, st, logs, prm, fixed, total, u = ctl
    a, lm, vn_prev, vscale_prev, tension, P, S, W, pennate, t_lo, t_hi, out = mus
    y_d, p_d, ee_log = traj
    rows, times, j0 = rec
    record = rows.shape[0] > 0
    m_addr, d_addr = ptrs[0], ptrs[1]
    nm, nj = ten_l.shape[0], qpos.shape[0]
    for k in range(SEG_SIZE):
        prog[k] = 0
    steps = steps0
    for i in range(i0, i1):
        resets, sat = ddilc_step(
            i, ten_l, yd, u_f, phi, phi_init, xi, xi_lo, xi_hi, hist, reg, st, logs, prm, fixed, total, u
        )
        if resets < 0:  # a non-finite length, refused before DDILC learns from it
            prog[SEG_STATUS] = SEG_BAD_LENGTHS
            return
        prog[SEG_RESETS] += resets
        prog[SEG_SAT] += sat
        n = muscle_step(
            u, ten_l, ten_v, a, lm, vn_prev, vscale_prev, tension, P, S, W, pennate, t_lo, t_hi, out
        )
        if n < 0:
            prog[SEG_STATUS] = n
            return
        prog[SEG_ITERS] += n
        for c in range(3):
            ee_log[i, c] = ee[c]
        if record:
            j = j0 + i - i0
            r = rows[j]
            o = _put(r, 0, qpos)
            o = _put(r, o, qvel)
            o = _put(r, o, ten_l)
            o = _put(r, o, ten_v)
            o = _put(r, o, mt)
            o = _put(r, o, y_d[i])
            o = _put(r, o, out)
            o = _put(r, o, u)
            o = _put(r, o, ee)
            _put(r, o, p_d[i])
            times[j] = steps * dt
        prog[SEG_DONE] += 1
        # The plant's period (ArmPlant.step without effects): the whole command checked first.
        for c in range(nm):
            if not math.isfinite(out[c]):
                prog[SEG_STATUS] = SEG_BAD_COMMAND
                return
        for c in range(nm):
            x = out[c]
            x = x if x > 0.0 else 0.0  # np.clip(x, 0, max) = minimum(maximum(x, 0), max)
            x = x if x < t_max[c] else t_max[c]
            mt[c] += x - mt[c]
            ctrl[c] = mt[c]
        _c_call(fns[2], m_addr, d_addr)  # mj_step2
        for _ in range(nsub - 1):
            _c_call(fns[0], m_addr, d_addr)  # mj_step
        _c_call(fns[1], m_addr, d_addr)  # mj_step1
        diverged = bad_state[0] != 0 or bad_state[1] != 0 or bad_state[2] != 0
        for c in range(nj):
            if not math.isfinite(qvel[c]):
                diverged = True
        if diverged:
            prog[SEG_STATUS] = SEG_DIVERGED
            return
        steps += 1
        prog[SEG_PERIODS] += 1
