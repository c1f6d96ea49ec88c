"""Actuator and latency compensation between the Hill muscle model and the cables.

The controller computes cable tensions with a software Hill muscle evaluated
at the *measured* muscle-tendon lengths. The tendon makes that model a stiff
spring (dF/dl ~ 60-110 kN/m), and with the arm's small link inertias the loop
"measured length -> Hill tension -> cable -> arm" is a fast mode. A command
that takes effect late (transport latency) or slowly (the motor's force loop)
destabilises it, whatever controller drives the muscles (see
docs/robustness.md). Two cheap, model-based corrections, each off at 0:

* **Length filter** (sensor noise and quantisation): with the stiff tendon,
  micrometres of length noise or encoder steps are newtons of tension noise,
  which a delayed loop amplifies. A complementary filter
  ``l_hat <- l_hat + dt (v + v_prev)/2 + a (l_mt - l_hat)``,
  ``a = 1 - exp(-dt / length_filter)``, takes the fast part of the length from
  the integrated (unquantised) velocity and the slow part from the measured
  length: no lag for a consistent signal, noise and steps smoothed over
  ``length_filter`` seconds. The session gives the filtered lengths to the
  controller (its feedback differentiates them) as well as to the Hill model.
* **Length predictor** (latency): feed the Hill model the lengths predicted
  ``predict_time`` seconds ahead, ``l = l_mt + predict_time * v_mt``, so the
  tension it returns is the one the muscle should have when the command
  arrives. Set it to about the round-trip latency plus a millisecond.
* **Force-lag inverse** (motor force loop): the motor's tension follows its
  command as a first-order lag with time constant ``force_lag_tau``,
  discretised over one period as ``T <- T + g (c - T)``, ``g = 1 - exp(-dt/tau)``.
  The compensator runs that model, ``T_hat``, and commands the exact inverse
  ``c = T_hat + (f - T_hat) / g``, so that the modelled motor tension equals the
  wanted tension ``f`` one period later. The lead ``c - f`` is bounded by
  ``lead_limit`` (N) and ``c`` by the cable limits; ``T_hat`` is advanced with
  the command actually sent, so a clipped command is never "remembered" as
  delivered (no wind-up). ``T_hat`` starts at the measured (motor-side) tension.

Everything is per-cable, (15,) arrays in N, m, m/s; a step costs a few numpy
element-wise operations. Pure numpy, no ROS.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from ltdm_msgs_py.errors import ParameterError
from ltdm_msgs_py.params import Param, ParamSet

from ltdm_msgs_py import arm

from . import ControlError

#: The compensation parameters (``compensation.*``); every default is 0 = off.
COMPENSATION_PARAMS = ParamSet(
    (
        Param(
            "compensation.predict_time",
            "double",
            0.0,
            "length predictor: the Hill model sees l + T v, T in s (~ command latency + 1 ms); 0 = off",
            0.0,
            0.05,
        ),
        Param(
            "compensation.length_filter",
            "double",
            0.0,
            "time constant (s) of the complementary length filter (velocity-integrated lengths); 0 = off",
            0.0,
            1.0,
        ),
        Param(
            "compensation.force_lag_tau",
            "double",
            0.0,
            "time constant (s) of the motor force loop to invert (first-order lag); 0 = off",
            0.0,
            0.1,
        ),
        Param(
            "compensation.lead_limit",
            "double",
            50.0,
            "bound on the force-lag inverse's lead |c - f| per cable (N)",
            0.0,
            1.0e4,
        ),
    )
)


class CompensationError(ControlError):
    """Bad compensation parameters or inputs of the wrong shape."""


def _ro(x) -> np.ndarray:
    a = np.array(x, dtype=float)
    a.setflags(write=False)
    return a


class Compensator:
    """Length predictor and force-lag inverse for ``n`` cables.

    Args:
        predict_time: prediction horizon of the length predictor (s), >= 0.
        length_filter: time constant of the complementary length filter (s), >= 0.
        force_lag_tau: motor force-loop time constant to invert (s), >= 0.
        dt: control period (s), > 0.
        lead_limit: bound on ``|command - wanted|`` per cable (N), >= 0.
        lower, upper: cable tension limits (N), shape (n,).

    Attributes:
        active: True when either correction is on (False: both methods are
            the identity and callers may skip them).
        gain: ``g = 1 - exp(-dt / force_lag_tau)`` (1 when off).
        motor_tension: the model's motor-side tension ``T_hat`` (N), (n,), or
            None before :meth:`reset`.
    """

    def __init__(
        self,
        predict_time: float = 0.0,
        force_lag_tau: float = 0.0,
        *,
        dt: float = arm.CONTROL_PERIOD,
        lead_limit: float = 50.0,
        length_filter: float = 0.0,
        lower=arm.MIN_TENSION,
        upper=arm.MAX_TENSION,
    ) -> None:
        named = (
            ("predict_time", predict_time),
            ("force_lag_tau", force_lag_tau),
            ("length_filter", length_filter),
        )
        for name, v in named:
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise CompensationError(f"compensation.{name} must be a finite number >= 0 s, got {v!r}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise CompensationError(f"compensation: dt must be > 0 s, got {dt!r}")
        if not (isinstance(lead_limit, (int, float)) and math.isfinite(lead_limit) and lead_limit >= 0):
            raise CompensationError(
                f"compensation.lead_limit must be a finite number >= 0 N, got {lead_limit!r}"
            )
        self.lower = _ro(lower)
        self.upper = _ro(upper)
        if self.lower.shape != self.upper.shape or self.lower.ndim != 1 or np.any(self.lower > self.upper):
            raise CompensationError(
                f"compensation: tension limits must be two equal (n,) arrays with lower <= upper, "
                f"got {self.lower.shape} and {self.upper.shape}"
            )
        self.n = self.lower.shape[0]
        self.predict_time = float(predict_time)
        self.force_lag_tau = float(force_lag_tau)
        self.dt = float(dt)
        self.lead_limit = float(lead_limit)
        self.gain = 1.0 - math.exp(-self.dt / self.force_lag_tau) if self.force_lag_tau > 0 else 1.0
        self._inv_gain = 1.0 / self.gain
        self.length_filter = float(length_filter)
        self.blend = 1.0 - math.exp(-self.dt / self.length_filter) if self.length_filter > 0 else 1.0
        self.active = self.predict_time > 0 or self.force_lag_tau > 0 or self.length_filter > 0
        self.motor_tension: np.ndarray | None = None
        self._last_command: np.ndarray | None = None
        self._last_wanted: np.ndarray | None = None
        #: True when the receiver sustains a command without its lead after its first period
        #: (the local term of ``ltdm_msgs_py.command``): :meth:`hold` then models that.
        self.sustains = False
        self.length: np.ndarray | None = None
        self._v_prev: np.ndarray | None = None

    @classmethod
    def from_params(cls, values: dict[str, Any], dt: float = arm.CONTROL_PERIOD) -> Compensator:
        """From ``compensation.*`` values (missing ones take their defaults; CompensationError if bad)."""
        try:
            v = COMPENSATION_PARAMS.validate(
                {k: x for k, x in values.items() if k.startswith("compensation.")}
            )
        except ParameterError as exc:
            raise CompensationError(str(exc)) from exc
        return cls(
            v["compensation.predict_time"],
            v["compensation.force_lag_tau"],
            dt=dt,
            lead_limit=v["compensation.lead_limit"],
            length_filter=v["compensation.length_filter"],
        )

    def _check(self, x, name: str) -> np.ndarray:
        a = np.asarray(x, dtype=float)
        if a.shape != (self.n,):
            raise CompensationError(f"compensation: {name} must have shape ({self.n},), got {a.shape}")
        return a

    def reset(self, motor_tension) -> None:
        """Start the force-loop model at the motor-side tension ``motor_tension`` (N), (n,)."""
        t = self._check(motor_tension, "motor_tension")
        self.motor_tension = np.minimum(np.maximum(t, self.lower), self.upper)
        self._last_command = None
        self._last_wanted = None

    def filter_lengths(self, l_mt: np.ndarray, v_mt: np.ndarray, periods: int = 1) -> np.ndarray:
        """The complementary filter's lengths ``l_hat`` (m), (n,), from measured ``l_mt`` (m), ``v_mt`` (m/s).

        ``l_mt`` itself when the filter is off. Advances the filter by ``periods``
        control periods (more than 1 after late periods: the time since the previous
        measurement): call once per measurement (:meth:`reset` or a first call starts it
        at ``l_mt``). Returns the filter's state array (do not modify it).
        """
        if self.length_filter <= 0:
            return l_mt
        lh = self.length
        if lh is None or self._v_prev is None:
            lh = self.length = np.array(l_mt, dtype=float)
        elif periods == 1:
            lh += (0.5 * self.dt) * (v_mt + self._v_prev)
            lh += self.blend * (l_mt - lh)
        else:
            lh += (0.5 * self.dt * periods) * (v_mt + self._v_prev)
            lh += (1.0 - (1.0 - self.blend) ** periods) * (l_mt - lh)
        self._v_prev = np.array(v_mt, dtype=float)
        return lh

    def restart_filter(self) -> None:
        """Forget the length filter's state (after a jump of the plant): the next call starts afresh."""
        self.length = None
        self._v_prev = None

    def lengths(self, l_mt: np.ndarray, v_mt: np.ndarray) -> np.ndarray:
        """Muscle-tendon lengths (m), (n,), predicted ``predict_time`` ahead: ``l_mt + T v_mt``."""
        if self.predict_time > 0:
            return l_mt + self.predict_time * v_mt
        return l_mt

    def command(self, wanted: np.ndarray) -> np.ndarray:
        """The tension command (N), (n,), that makes the modelled motor deliver ``wanted`` (N), (n,).

        With the force-lag inverse off, ``wanted`` itself (clipped to the cable
        limits). Call :meth:`reset` first when it is on.
        """
        if self.force_lag_tau <= 0:
            return np.minimum(np.maximum(wanted, self.lower), self.upper)
        t_hat = self.motor_tension
        if t_hat is None:
            raise CompensationError("compensation: command() before reset()")
        lead = (wanted - t_hat) * self._inv_gain - (wanted - t_hat)
        lim = self.lead_limit
        c = wanted + np.minimum(np.maximum(lead, -lim), lim)
        c = np.minimum(np.maximum(c, self.lower), self.upper)
        t_hat += self.gain * (c - t_hat)
        self._last_command = c
        self._last_wanted = wanted
        return c

    def hold(self, periods: int) -> None:
        """The last command stayed on the cables ``periods`` (>= 0) periods more than modelled.

        After late control periods (no command sent meanwhile, the hub kept the last one): the
        force-loop model moves on toward it, ``T <- T + (1 - (1 - g)^periods) (c - T)``; with
        :attr:`sustains`, toward the wanted tension (what the receiver applied after the
        command's first period).
        """
        if periods <= 0 or self.force_lag_tau <= 0 or self.motor_tension is None:
            return
        c = self._last_wanted if self.sustains else self._last_command
        if c is not None:
            self.motor_tension += (1.0 - (1.0 - self.gain) ** periods) * (c - self.motor_tension)
