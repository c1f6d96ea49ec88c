"""Desired trajectories: the paper's 3-D sine path (section 5) or a path from a file, turned at the
control period into desired joint angles (IK, eq. 11) and desired muscle lengths (eq. 12-13).

The paper's path: "a sine wave motion trajectory, spanning two cycles with a period and amplitude
of 200 mm and 150 mm, designed in a three-dimensional workspace; each trial lasts 60 s". We read
"period" as the wavelength along the direction of travel, so the hand travels 400 mm while it
swings +-150 mm sideways. It is "3-D" because the plane of the sine is tilted (not parallel to
any base-frame plane) and, optionally, a small out-of-plane bow ``depth * (1 - cos(2 pi s)) / 2``
is added along the plane's normal (default 0).

Default placement (:func:`default_sine`): centred at ``fk(q_c)`` with
``q_c = [0.144, 0.605, 0.566, 0.742, 0.848, 0.314, -0.283]`` (near ``arm.JOINT_MID``; the hand
about 0.50 m in front of and 0.69 m below the shoulder), travel along the base y axis (across
the body) and swing along ``(0.46, 0, 0.89)`` normalised: a plane through y tilted 27 deg from
vertical. It was chosen by a random search over centre postures and orientations for the largest
joint-range margin of the IK: every joint stays more than 25 % of its range inside its limits
along the whole default path (checked in ``tests/test_trajectory.py``).

Timing: the path parameter ``s`` in [0, 1] follows a quintic time-scaling
``s = 10 tau^3 - 15 tau^4 + 6 tau^5``, ``tau = t / duration``, so the hand starts and ends at
rest (zero velocity and acceleration). ``duration`` scales the whole path (a shortened trial
traverses it faster); ``t_end < duration`` keeps a prefix of it.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ltdm_msgs_py import arm

from . import ControlError
from . import kinematics as K
from .musclemap import MuscleMap, TableMuscleMap


class TrajectoryError(ControlError):
    """A path that cannot be built, is unreachable, or leaves the joint ranges."""


def _ro(x) -> np.ndarray:
    arr = np.array(x, dtype=float)
    arr.setflags(write=False)
    return arr


def quintic(tau):
    """Rest-to-rest time scaling s(tau) on [0, 1] (clipped outside), with s' = s'' = 0 at both ends."""
    t = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    return t * t * t * (10.0 + t * (-15.0 + 6.0 * t))


def quintic_rate(tau):
    """ds/dtau of :func:`quintic`."""
    t = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    return 30.0 * t * t * (1.0 - t) ** 2


@dataclass(frozen=True)
class Trajectory:
    """A desired trajectory sampled at the control period; all arrays read-only.

    Attributes:
        t: times (N,) s, ``t[k] = k dt``.
        p: end-effector positions (N, 3) m.
        q: joint angles (N, 7) rad.
        qd: joint velocities (N, 7) rad/s.
        y: muscle lengths (N, 15) m.
        yd: muscle velocities (N, 15) m/s.
        dt: control period (s).
    """

    t: np.ndarray
    p: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    y: np.ndarray
    yd: np.ndarray
    dt: float

    def __post_init__(self) -> None:
        n = len(self.t)
        shapes = {"p": (n, 3), "q": (n, arm.N_JOINTS), "qd": (n, arm.N_JOINTS)}
        shapes.update({"y": (n, arm.N_MUSCLES), "yd": (n, arm.N_MUSCLES)})
        object.__setattr__(self, "t", _ro(self.t))
        for name, shape in shapes.items():
            value = _ro(getattr(self, name))
            if value.shape != shape:
                raise TrajectoryError(f"trajectory {name}: expected shape {shape}, got {value.shape}")
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        """Time of the last sample (s)."""
        return float(self.t[-1])


# --------------------------------------------------------------------------------------------
# Paths: s in [0, 1] -> positions
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SinePath:
    """The paper's sine path in a (tilted) plane.

    Attributes:
        center: centre of the path (3,) m.
        direction: direction of travel (3,), normalised here.
        lateral: direction of the swing (3,), made orthonormal to ``direction`` here.
        wavelength: length of one cycle along ``direction`` (m) (the paper's 200 mm "period").
        amplitude: swing amplitude (m) (150 mm).
        cycles: number of cycles (2).
        depth: out-of-plane bow along ``direction x lateral`` (m), 0 for a planar sine.
    """

    center: tuple[float, float, float]
    direction: tuple[float, float, float]
    lateral: tuple[float, float, float]
    wavelength: float = 0.200
    amplitude: float = 0.150
    cycles: float = 2.0
    depth: float = 0.0
    _basis: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=float)
        d = np.asarray(self.direction, dtype=float)
        lat = np.asarray(self.lateral, dtype=float)
        if c.shape != (3,) or d.shape != (3,) or lat.shape != (3,):
            raise TrajectoryError("sine path: center, direction and lateral must be 3-vectors")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(d)) and np.all(np.isfinite(lat))):
            raise TrajectoryError("sine path: center, direction and lateral must be finite")
        if np.linalg.norm(d) < 1e-9:
            raise TrajectoryError("sine path: direction must not be zero")
        d = d / np.linalg.norm(d)
        lat = lat - (lat @ d) * d
        if np.linalg.norm(lat) < 1e-9:
            raise TrajectoryError("sine path: lateral must not be parallel to direction")
        lat = lat / np.linalg.norm(lat)
        sizes = (self.wavelength, self.amplitude, self.cycles, self.depth)
        if not (
            all(map(math.isfinite, sizes)) and self.wavelength > 0 and self.amplitude >= 0 and self.cycles > 0
        ):
            raise TrajectoryError(
                "sine path: wavelength and cycles must be finite and > 0, amplitude finite and >= 0, "
                f"depth finite; got wavelength {self.wavelength}, cycles {self.cycles}, "
                f"amplitude {self.amplitude}, depth {self.depth}"
            )
        object.__setattr__(self, "_basis", _ro(np.stack([c, d, lat, np.cross(d, lat)])))

    @property
    def length(self) -> float:
        """Travel along ``direction`` (m)."""
        return self.cycles * self.wavelength

    def positions(self, s) -> np.ndarray:
        """Positions (N, 3) m at path parameters s (N,) in [0, 1]."""
        s = np.asarray(s, dtype=float)
        c, d, lat, nrm = self._basis
        along = (s - 0.5) * self.length
        swing = self.amplitude * np.sin(2.0 * np.pi * self.cycles * s)
        bow = self.depth * 0.5 * (1.0 - np.cos(2.0 * np.pi * s))
        return c + along[:, None] * d + swing[:, None] * lat + bow[:, None] * nrm

    def velocities(self, s, sdot) -> np.ndarray:
        """dP/dt (N, 3) m/s at parameters s with rates sdot (N,) 1/s."""
        s = np.asarray(s, dtype=float)
        c, d, lat, nrm = self._basis
        w = 2.0 * np.pi * self.cycles
        dp = (
            self.length * d[None, :]
            + (self.amplitude * w * np.cos(w * s))[:, None] * lat
            + (self.depth * np.pi * np.sin(2.0 * np.pi * s))[:, None] * nrm
        )
        return dp * np.asarray(sdot, dtype=float)[:, None]


#: Centre posture of the default sine (rad), see the module docs.
DEFAULT_CENTER_Q = _ro([0.144, 0.605, 0.566, 0.742, 0.848, 0.314, -0.283])


def default_sine(**changes) -> SinePath:
    """The default sine path (module docs); keyword arguments override :class:`SinePath` fields."""
    kw = dict(
        center=tuple(K.fk(DEFAULT_CENTER_Q)),
        direction=(0.0, 1.0, 0.0),
        lateral=(0.46, 0.0, 0.89),
    )
    kw.update(changes)
    return SinePath(**kw)


@dataclass(frozen=True)
class SampledPath:
    """A path given as samples (t (M,) s strictly increasing, p (M, 3) m), interpolated by a cubic spline."""

    t: np.ndarray
    p: np.ndarray

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        p = np.asarray(self.p, dtype=float)
        if t.ndim != 1 or p.shape != (t.size, 3) or t.size < 2:
            raise TrajectoryError(
                f"sampled path: expected t (M >= 2,) and p (M, 3), got {t.shape}, {p.shape}"
            )
        finite = np.isfinite(t) & np.isfinite(p).all(axis=1)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            raise TrajectoryError(
                f"sampled path: times and points must be finite; row {i} (from 0) has t = {t[i]} s, "
                f"x, y, z = {', '.join(str(v) for v in p[i])} m"
            )
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise TrajectoryError(
                f"sampled path: times must increase strictly; row {i} (from 0) has t = {t[i]} s"
            )
        object.__setattr__(self, "t", _ro(t))
        object.__setattr__(self, "p", _ro(p))

    def _spline(self):
        from scipy.interpolate import CubicSpline

        # not-a-knot: no end condition of its own (a "clamped" spline would stop the path at
        # both ends, which smooth=False promises not to do; smooth=True's time-scaling does it)
        return CubicSpline(self.t, self.p, axis=0, bc_type="not-a-knot")

    def positions(self, s) -> np.ndarray:
        """Positions (N, 3) at parameters s in [0, 1] (s = 0 is the first, s = 1 the last sample)."""
        tt = self.t[0] + np.asarray(s, dtype=float) * (self.t[-1] - self.t[0])
        return self._spline()(tt)

    def velocities(self, s, sdot) -> np.ndarray:
        tt = self.t[0] + np.asarray(s, dtype=float) * (self.t[-1] - self.t[0])
        return self._spline()(tt, 1) * ((self.t[-1] - self.t[0]) * np.asarray(sdot, dtype=float))[:, None]


def _csv_columns(path: Path, text: str) -> dict[str, list[float]]:
    """The t, x, y, z columns of a CSV path file, or TrajectoryError naming the row and column.

    A leading byte-order mark (a spreadsheet's UTF-8 export), lines starting with ``#``, blank
    lines and spaces around the header's names and the cells are allowed; the separator is ``,``.
    """
    lines = [(i + 1, ln) for i, ln in enumerate(text.removeprefix("\ufeff").splitlines())]
    lines = [(i, ln) for i, ln in lines if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise TrajectoryError(f"path file {path}: empty (expected a header t,x,y,z and rows)")
    (head_no, head), body = lines[0], lines[1:]
    names = [c.strip().lower() for c in next(csv.reader([head]))]
    missing = [k for k in "txyz" if k not in names]
    if missing:
        raise TrajectoryError(
            f"path file {path}: line {head_no}: the header {head.strip()!r} has no column "
            f"{', '.join(missing)} (expected t,x,y,z separated by commas: s and m)"
        )
    at = {k: names.index(k) for k in "txyz"}
    cols: dict[str, list[float]] = {k: [] for k in "txyz"}
    for no, row in ((no, next(csv.reader([ln]))) for no, ln in body):
        for k, c in at.items():
            cell = row[c].strip() if c < len(row) else ""
            try:
                cols[k].append(float(cell))
            except ValueError:
                what = f"{cell!r} is not a number" if cell else "is empty"
                raise TrajectoryError(f"path file {path}: line {no}, column {k}: {what}") from None
    return cols


def load_path(path: str | Path) -> SampledPath:
    """A :class:`SampledPath` from a CSV (header ``t,x,y,z``) or YAML file (``{t: [...], x: [...], ...}``
    or a list of ``{t, x, y, z}``). Units: s and m.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise TrajectoryError(f"cannot read path file {path}: {exc}") from exc
    except UnicodeDecodeError:
        raise TrajectoryError(f"path file {path} is not a text (CSV or YAML) file") from None
    cols: dict[str, list[float]] = {}
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            try:
                data = yaml.safe_load(text)
            except yaml.YAMLError as exc:
                why = getattr(exc, "problem", None) or "syntax error"
                raise TrajectoryError(f"path file {path} is not valid YAML: {why}") from None
            if isinstance(data, list):
                cols = {k: [float(row[k]) for row in data] for k in "txyz"}
            elif isinstance(data, dict):
                cols = {k: [float(v) for v in data[k]] for k in "txyz"}
            else:
                raise TrajectoryError(f"path file {path}: expected a mapping or a list of rows")
        else:
            cols = _csv_columns(path, text)
    except (KeyError, TypeError, ValueError) as exc:
        raise TrajectoryError(f"path file {path}: needs numeric columns t, x, y, z ({exc})") from exc
    lengths = {k: len(v) for k, v in cols.items()}
    if len(set(lengths.values())) != 1:
        raise TrajectoryError(f"path file {path}: columns of different lengths {lengths}")
    try:
        return SampledPath(np.array(cols["t"]), np.stack([cols["x"], cols["y"], cols["z"]], axis=1))
    except TrajectoryError as exc:  # say which file
        raise TrajectoryError(f"path file {path}: {str(exc).removeprefix('sampled path: ')}") from None


# --------------------------------------------------------------------------------------------
# Building a trajectory
# --------------------------------------------------------------------------------------------


def _default_map() -> MuscleMap:
    return TableMuscleMap()


def build(
    path=None,
    duration: float = 60.0,
    dt: float = arm.CONTROL_PERIOD,
    *,
    t_end: float | None = None,
    smooth: bool = True,
    musclemap: MuscleMap | None = None,
    ik: K.IKConfig | None = None,
    ik_dt: float = 0.01,
    q0=None,
) -> Trajectory:
    """Sample ``path`` at ``dt``, solve the IK and map to muscle space.

    Args:
        path: a :class:`SinePath`, a :class:`SampledPath`, or a file name (CSV/YAML); default
            :func:`default_sine`.
        duration: time (s) to traverse the whole path (for a sampled path, None keeps its own
            times).
        dt: control period (s).
        t_end: stop at this time (s) (a prefix of the path); default the whole duration.
        smooth: rest-to-rest quintic time-scaling (for a sampled path False keeps its timing,
            linearly rescaled to ``duration``).
        musclemap: joint-to-muscle map (default :class:`TableMuscleMap`, the hardware table;
            pass ``ModelMuscleMap.from_sim()`` for the MuJoCo model).
        ik: IK settings; its ``tol`` (m) and ``margin`` (rad) decide what is rejected.
        ik_dt: the CLIK runs at this step (s): every ``round(ik_dt / dt)``-th control sample,
            or, below ``dt / 2``, a finer grid; the joint path is interpolated (cubic spline)
            to ``dt`` and every control sample is then checked. A path that fails the check is
            solved again at every control sample and, for a control period longer than
            :data:`~ltdm_msgs_py.arm.CONTROL_PERIOD`, on a grid of that step, before it is
            called unreachable (a long CLIK step can lead the redundant arm out of its ranges).
        q0: IK start posture (7,); default: solved from mid-range.
    Raises:
        TrajectoryError: bad arguments, or a sample that is unreachable or leaves the joint
            ranges (the message names its index, time and point).
    """
    from scipy.interpolate import CubicSpline

    if isinstance(path, (str, Path)):
        path = load_path(path)
    path = default_sine() if path is None else path
    if isinstance(path, SampledPath) and duration is None:
        duration = float(path.t[-1] - path.t[0])
    if duration is None or not (math.isfinite(duration) and duration > 0):
        raise TrajectoryError(f"duration must be > 0 s, got {duration}")
    if not (math.isfinite(dt) and 0 < dt <= duration / 2):
        raise TrajectoryError(f"dt must be in (0, duration/2] s, got {dt}")
    t_end = duration if t_end is None else float(t_end)
    if not dt <= t_end <= duration + 1e-12:
        raise TrajectoryError(f"t_end must be in [dt, duration] = [{dt}, {duration}] s, got {t_end}")
    if not (math.isfinite(ik_dt) and ik_dt > 0):
        raise TrajectoryError(f"ik_dt must be a finite step > 0 s, got {ik_dt}")
    ik = ik or K.IKConfig()
    mmap = musclemap or _default_map()

    def timing(t):
        tau = t / duration
        if smooth:
            return quintic(tau), quintic_rate(tau) / duration
        return np.clip(tau, 0.0, 1.0), np.full_like(tau, 1.0 / duration)

    n = int(math.floor(t_end / dt + 1e-9)) + 1
    t = np.arange(n) * dt
    s, _ = timing(t)
    p = path.positions(s)

    # Beyond the arm's length from the shoulder no posture reaches: said at once (the CLIK of a
    # 60 s path that leaves the workspace takes tens of seconds to find it out).
    dist = np.linalg.norm(p - K.SHOULDER, axis=1)
    far = np.flatnonzero(dist > K.REACH + ik.tol)  # (a straight arm's own point is in reach)
    if far.size:
        k = int(far[0])
        hint = " (are the coordinates in mm? the path's are m)" if np.abs(p).max() > 2.0 else ""
        raise TrajectoryError(
            f"sample {k} (t = {t[k]:.4f} s, point {np.round(p[k], 6).tolist()} m) is out of the arm's "
            f"reach: {dist[k]:.4f} m from the shoulder, {(dist[k] - K.REACH) * 1e3:.3f} mm beyond the "
            f"{K.REACH:.4f} m the arm reaches ({far.size} samples out, the farthest "
            f"{(dist.max() - K.REACH) * 1e3:.1f} mm){hint}"
        )
    if q0 is None:
        try:
            q0 = K.ik_point(p[0], None, ik)
        except K.KinematicsError as exc:
            raise TrajectoryError(f"sample 0 (t = 0 s, point {np.round(p[0], 6).tolist()} m): {exc}") from exc

    # the null-space fade is relative to the whole path's peak speed (a prefix is the same path)
    t_all = np.linspace(0.0, duration, max(int(math.ceil(duration / dt)), 1) + 1)
    peak = float(np.linalg.norm(path.velocities(*timing(t_all)), axis=1).max())

    def solve(h: float, ik: K.IKConfig = ik) -> tuple[np.ndarray, np.ndarray]:
        """CLIK at a step of about ``h`` s, then a cubic spline of the joint path at ``dt``."""
        step = int(round(h / dt))
        if step >= 1:  # every step-th control sample
            idx = np.arange(0, n, step)
            if idx[-1] != n - 1:
                idx = np.append(idx, n - 1)
            tc = t[idx]
        else:  # finer than the control period
            tc = np.linspace(0.0, t[-1], int(math.ceil(t[-1] / h - 1e-9)) + 1)
        sc, sdc = timing(tc)
        res = K.ik_path(path.positions(sc), float(np.mean(np.diff(tc))) if tc.size > 1 else dt, q0, ik,
                        pd=path.velocities(sc, sdc), peak_speed=peak)  # fmt: skip
        if step == 1:
            return np.array(res.q), np.array(res.qd)
        spline = CubicSpline(tc, res.q, axis=0)
        return spline(t), spline(t, 1)

    # A fast path: the coarse CLIK lags or the spline between its samples misses by more than
    # ik.tol; a long CLIK step leads the arm out of its ranges. Finer before unreachable.
    grids: dict[int | float, float] = {}  # a control-sample stride, or a finer step (s): its h
    for h in (ik_dt, dt, arm.CONTROL_PERIOD if dt > 2 * arm.CONTROL_PERIOD else None):
        if h is not None:
            grids.setdefault(int(round(h / dt)) or h, h)
    for i, h in enumerate(grids.values()):
        q, qd = solve(h)
        try:
            _check(t, p, q, ik)
            break
        except TrajectoryError as exc:
            if i < len(grids) - 1:
                continue
            if not isinstance(exc, _RangeError):  # unreachable, not a posture gone astray
                raise
            # The null-space term keeps the joints off their stops at a rate of its own, while a
            # shorter trial moves them faster: a reachable path of a few seconds could drift out
            # of a short range (shoulder flexion's 0.4 rad; a review). Once more with it scaled
            # to the path's speed against a 60 s trial's; a path that builds without it is as before.
            boost = max(1.0, REFERENCE_DURATION / duration) * NULL_RETRY_GAIN
            ik_strong = dataclasses.replace(ik, k_null=ik.k_null * boost)
            q, qd = solve(h, ik_strong)
            try:
                _check(t, p, q, ik)
            except TrajectoryError:
                raise TrajectoryError(
                    f"{exc} (the IK's posture drifted out of the range, also with its joint-limit "
                    f"term {boost:.3g}x stronger: the point itself may be reachable; a longer "
                    "trajectory.duration gives the IK more time to keep the joints inside)"
                ) from None
    y, yd = mmap.path(q, qd)
    return Trajectory(t=t, p=p, q=q, qd=qd, y=y, yd=yd, dt=float(dt))


class _RangeError(TrajectoryError):
    """:func:`_check`'s "leaves the range of" (the IK's posture, not the point, may be at fault)."""


#: The trial the IK's null-space gain is meant for (s): the paper's 60 s.
REFERENCE_DURATION = 60.0
#: The retry's null-space gain on top of the speed scaling.
NULL_RETRY_GAIN = 2.0


def _check(t, p, q, ik: K.IKConfig) -> None:
    lo, hi = arm.JOINT_LOWER + ik.margin, arm.JOINT_UPPER - ik.margin
    outside = np.any((q < lo - 1e-12) | (q > hi + 1e-12), axis=1)
    err = np.linalg.norm(K.fk_batch(q) - p, axis=1)
    bad = np.flatnonzero(outside | (err > ik.tol))
    if not bad.size:
        return
    k = int(bad[0])
    where = f"sample {k} (t = {t[k]:.4f} s, point {np.round(p[k], 6).tolist()} m)"
    if outside[k]:
        j = int(np.flatnonzero((q[k] < lo - 1e-12) | (q[k] > hi + 1e-12))[0])
        by = max(lo[j] - q[k, j], q[k, j] - hi[j])
        raise _RangeError(
            f"{where} leaves the range of {arm.JOINT_NAMES[j]}: "
            f"{q[k, j]:.6f} rad not in [{lo[j]:.4f}, {hi[j]:.4f}] (by {by * 1e3:.3f} mrad)"
        )
    raise TrajectoryError(f"{where} is not reachable inside the joint ranges: IK error {err[k] * 1e3:.3f} mm")
