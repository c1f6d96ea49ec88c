"""ParamSets of every controller (declarative; shared by the node and the runner).

Names are dotted by controller (``ddilc.*``, ``pid.*``, ``cmc.*``, ``pilc.*``, and ``hold.*``
for the controller of the moves and holds between trials)
so one YAML file can carry all of them. Units are in each description.
Sign convention: more excitation SHORTENS a muscle (dy/du < 0 on the
diagonal), so the learning gain ``ddilc.beta``/``pilc.gamma`` and the initial
pseudo-Jacobian ``ddilc.phi0`` are negative; the feedback gains ``kp``/``kd``
are magnitudes and the code applies the sign.
"""

from __future__ import annotations

from ltdm_msgs_py.params import Param, ParamSet

_COMMON = (
    Param(
        "u_floor", "double", 0.02, "co-contraction floor: smallest excitation of every muscle (1)", 0.0, 0.5
    ),
    Param(
        "baseline_tension",
        "double",
        8.0,
        "pretension of the static baseline (N): every cable carries at least this while holding gravity",
        2.0,
        200.0,
    ),
)


def _prefixed(prefix: str, params: tuple[Param, ...]) -> tuple[Param, ...]:
    return tuple(
        Param(
            f"{prefix}.{p.name}",
            p.type,
            p.default,
            p.description,
            p.min,
            p.max,
            p.choices,
            p.read_only,
            p.length,
        )
        for p in params
    )


DDILC_PARAMS = ParamSet(
    _prefixed(
        "ddilc",
        _COMMON
        + (
            Param("window", "int", 2, "l_e: error increments in the regressor dE (eq. 20, 26)", 1, 10),
            Param(
                "kp",
                "double",
                150.0,
                "initial feedback gain on the length error (1/m); Xi_1 starts at -(kp+kd/dt)",
                0.0,
                1.0e4,
            ),
            Param("kd", "double", 6.0, "initial derivative gain (s/m); needs window >= 2", 0.0, 1.0e3),
            Param(
                "xi_ratio",
                "double",
                4.0,
                "Xi's nonzero entries stay within [1/r, r] x their start",
                1.0,
                1.0e3,
            ),
            Param("xi_off_bound", "double", 0.0, "bound on Xi entries that start at zero (1/m)", 0.0, 1.0e4),
            Param(
                "xi_random", "double", 0.0, "relative random perturbation of Xi's start (Table 1)", 0.0, 0.5
            ),
            Param("eta", "double", 1.0e-3, "eta: step of Xi's gradient update (eq. 20)", 0.0, 1.0e12),
            Param("lam", "double", 1.0e-3, "lambda: weight of the input increment in Q (eq. 18)", 0.0, 1.0e6),
            Param(
                "xi_eta_n",
                "double",
                0.0,
                "normalised step of Xi's update (1): > 0 replaces eta by xi_eta_n / (xi_eps + "
                "|Phi|_F^2 |r|^2), scale-free (docs/science.md); 0 = eq. 20's fixed eta",
                0.0,
                2.0,
            ),
            Param(
                "xi_eps",
                "double",
                1.0e-18,
                "regulariser of the normalised step (m^4 per unit excitation^2)",
                1.0e-30,
                1.0,
            ),
            Param(
                "phi0",
                "double",
                -1.0e-3,
                "Phi's initial diagonal (m per unit excitation), < 0, |phi0| in [phi_c2, phi_a*phi_c2]",
                -1.0,
                -1.0e-9,
            ),
            Param("rho", "double", 0.5, "rho: step of Phi's projection estimator (eq. 22)", 1.0e-6, 1.0),
            Param("mu", "double", 1.0e-4, "mu: regulariser of eq. 22 (1)", 1.0e-12, 1.0e3),
            Param("phi_c1", "double", 1.0e-5, "c1: bound on |Phi_ij|, i != j (m), < phi_c2", 0.0, 1.0),
            Param("phi_c2", "double", 1.0e-4, "c2: lower bound on |Phi_ii| (m)", 1.0e-12, 1.0),
            Param("phi_a", "double", 100.0, "a: upper bound on |Phi_ii| is a*c2", 1.0, 1.0e6),
            Param(
                "phi_increment",
                "string",
                "total",
                "input increment driving eq. 22: the whole applied du ('total') or du_b ('feedback')",
                choices=("total", "feedback"),
            ),
            Param(
                "saturation",
                "string",
                "back_calculate",
                "at a clipped u: 'back_calculate' the law's state from the clip (u_b = u - u_f; "
                "loses a clipped derivative kick's P action) or 'law_state' (the law's incremental "
                "state runs on unclipped; the PD keeps its action; the default gains saturate then)",
                choices=("back_calculate", "law_state"),
            ),
            Param(
                "causality",
                "string",
                "lag",
                "dE(t+1): 'lag' = errors measured up to t; 'fixed_point' = solve eq. 23/26 for du_b",
                choices=("lag", "fixed_point"),
            ),
            Param(
                "memory",
                "string",
                "carry",
                "Phi/Xi across trials: 'restart' from the initial values or 'carry' over",
                choices=("restart", "carry"),
            ),
            Param("beta", "double", -20.0, "beta: feed-forward learning gain (1/m), <= 0", -1.0e5, 0.0),
            Param("lead", "int", 60, "d: learning lead in samples, u_f(t) += beta e(t+d)", 0, 2000),
            Param("q_cutoff", "double", 3.0, "Q-filter cut-off (Hz, zero-phase); 0 = no filter", 0.0, 500.0),
            Param("q_order", "int", 2, "Q-filter Butterworth order (per pass)", 1, 8),
            Param(
                "absorb_feedback",
                "bool",
                True,
                "add the last trial's feedback u_b into u_f (feedback as a learning signal)",
            ),
            Param(
                "absorb_gain",
                "double",
                1.0,
                "fraction of u_b absorbed (with absorb_feedback); < 1 bounds the co-contraction "
                "that absorbing builds under a sustained load (docs/results.md, 3b)",
                0.0,
                1.0,
            ),
            Param(
                "baseline",
                "string",
                "static",
                "initial u_f: 'static' (gravity-holding activations) or 'constant' (u_floor)",
                choices=("static", "constant"),
            ),
            Param("seed", "int", 0, "seed of Xi's random start", 0, 2**31 - 1),
        ),
    )
)

PID_PARAMS = ParamSet(
    _prefixed(
        "pid",
        _COMMON
        + (
            Param("kp", "double", 4000.0, "proportional gain (N m/rad) at the knee of fal()", 0.0, 1.0e5),
            Param("ki", "double", 2000.0, "integral gain (N m/(rad s))", 0.0, 1.0e5),
            Param("kd", "double", 100.0, "derivative gain (N m s/rad)", 0.0, 1.0e4),
            Param(
                "alpha", "double", 0.6, "exponent of the nonlinear error term fal(e, alpha, delta)", 0.1, 1.0
            ),
            Param("delta", "double", 0.02, "linear zone half-width of fal (rad)", 1.0e-5, 1.0),
            Param("i_limit", "double", 20.0, "integrator clamp (N m)", 0.0, 1.0e4),
            Param("tau_limit", "double", 150.0, "torque clamp per joint (N m)", 0.1, 1.0e4),
        ),
    )
)

CMC_PARAMS = ParamSet(
    _prefixed(
        "cmc",
        _COMMON
        + (
            # 20 rad/s, critically damped: 40 rad/s (1600, 80) outran the muscles' activation and
            # fiber lag on the ideal sim (a +-50 mrad wobble while holding a posture)
            Param("kp", "double", 400.0, "PD stiffness on the joint error (1/s^2)", 0.0, 1.0e5),
            Param("kv", "double", 40.0, "PD damping on the joint velocity error (1/s)", 0.0, 1.0e4),
            Param(
                "lookahead", "double", 0.01, "T: look-ahead window (s); desired state taken at t+T", 0.0, 0.5
            ),
            Param(
                "period",
                "double",
                0.01,
                "how often static optimisation runs (s); held in between",
                0.001,
                0.1,
            ),
            Param("weight", "double", 1.0e-3, "activation-squared penalty of static optimisation", 0.0, 10.0),
        ),
    )
)

PILC_PARAMS = ParamSet(
    _prefixed(
        "pilc",
        _COMMON
        + (
            Param(
                "gamma",
                "double",
                -5.0,
                "Gamma: learning gain on the muscle-length error (1/m), <= 0",
                -1.0e5,
                0.0,
            ),
            Param("lead", "int", 60, "d: learning lead (samples)", 0, 2000),
            Param("q_cutoff", "double", 3.0, "Q-filter cut-off (Hz); 0 = no filter", 0.0, 500.0),
            Param("q_order", "int", 2, "Q-filter order (per pass)", 1, 8),
            Param(
                "k_fb",
                "double",
                10.0,
                "optional fixed low-gain feedback on the length error (1/m)",
                0.0,
                1.0e4,
            ),
            Param(
                "baseline",
                "string",
                "static",
                "initial u: 'static' (gravity-holding) or 'constant' (u_floor)",
                choices=("static", "constant"),
            ),
        ),
    )
)

#: The controller of the moves back to the start posture and of the holds between trials
#: (``ltdm_control.hold.PostureHold``): muscle-length feedback on the static baseline.
HOLD_PARAMS = ParamSet(
    _prefixed(
        "hold",
        _COMMON
        + (
            Param("kp", "double", 150.0, "feedback gain on the muscle-length error (1/m)", 0.0, 1.0e4),
            Param("kd", "double", 6.0, "feedback gain on the muscle-velocity error (s/m)", 0.0, 1.0e3),
            Param("ki", "double", 300.0, "integral gain on the muscle-length error (1/(m s))", 0.0, 1.0e5),
            Param("i_limit", "double", 0.3, "clamp of the integral term (excitation, 1)", 0.0, 1.0),
        ),
    )
)

ALL_PARAMS = DDILC_PARAMS.merged(PID_PARAMS, CMC_PARAMS, PILC_PARAMS, HOLD_PARAMS)


def section(values: dict, prefix: str) -> dict:
    """Strip ``prefix.`` from validated values: {"ddilc.kp": 1} -> {"kp": 1}."""
    n = len(prefix) + 1
    return {k[n:]: v for k, v in values.items() if k.startswith(prefix + ".")}
