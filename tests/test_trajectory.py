"""Desired trajectories (ltdm_control.trajectory): the paper's sine path, files, scaling,
IK and muscle-space conversion, rejection of bad paths."""

import re

import numpy as np
import pytest
import yaml
from ltdm_control.musclemap import ModelMuscleMap

from ltdm_control import ControlError
from ltdm_control import kinematics as K
from ltdm_control import trajectory as T
from ltdm_msgs_py import arm

RANGE = arm.JOINT_UPPER - arm.JOINT_LOWER


@pytest.fixture(scope="module")
def plant():
    from ltdm_sim.plant import ArmPlant

    return ArmPlant()


@pytest.fixture(scope="module")
def short(plant):
    """A shortened 3 s trial of the default path at 1 kHz, mapped with the MuJoCo model."""
    return T.build(duration=3.0, dt=1e-3, musclemap=ModelMuscleMap(plant))


def test_quintic_time_scaling():
    tau = np.linspace(0, 1, 1001)
    s = T.quintic(tau)
    assert s[0] == 0.0 and s[-1] == 1.0 and np.all(np.diff(s) >= 0)
    r = T.quintic_rate(tau)
    assert r[0] == 0.0 and r[-1] == 0.0
    np.testing.assert_allclose(r[1:-1], np.gradient(s, tau)[1:-1], atol=1e-5)


def test_default_sine_geometry():
    path = T.default_sine()
    s = np.linspace(0, 1, 4001)
    p = path.positions(s)
    c, d, lat, nrm = path._basis
    along = (p - c) @ d
    swing = (p - c) @ lat
    assert along.max() - along.min() == pytest.approx(0.4, abs=1e-12)  # two 200 mm cycles
    assert np.abs(swing).max() == pytest.approx(0.150, abs=1e-6)  # 150 mm amplitude
    inner = swing[5:-5]
    inner = inner[np.abs(inner) > 1e-9]
    assert np.sum(np.diff(np.sign(inner)) != 0) == 3  # two full cycles: 3 inner zero crossings
    np.testing.assert_allclose((p - c) @ nrm, 0.0, atol=1e-12)  # planar by default
    assert abs(nrm[2]) > 0.2 and abs(lat[2]) < 0.99  # a tilted plane (3-D), not a base-frame plane
    bowed = T.default_sine(depth=0.03).positions(s)
    assert ((bowed - c) @ nrm).max() == pytest.approx(0.03)
    # centred near the mid-range posture's hand position
    assert np.linalg.norm(path._basis[0] - K.fk(arm.JOINT_MID)) < 0.15
    with pytest.raises(T.TrajectoryError, match="parallel"):
        T.SinePath((0, 0, 0), (1, 0, 0), (2, 0, 0))


def test_short_trial_tracks_and_stays_inside(short, plant):
    tr = short
    assert len(tr) == 3001 and tr.dt == 1e-3
    np.testing.assert_allclose(np.diff(tr.t), 1e-3, atol=1e-12)
    err = np.array([np.linalg.norm(K.fk(q) - p) for q, p in zip(tr.q, tr.p, strict=True)])
    assert err.max() < 1e-4  # 0.1 mm
    margin = np.minimum(tr.q - arm.JOINT_LOWER, arm.JOINT_UPPER - tr.q) / RANGE
    assert margin.min() > 0.1
    # the hand starts and ends at rest
    v = np.gradient(tr.p, tr.dt, axis=0)
    assert np.linalg.norm(v[0]) < 1e-3 and np.linalg.norm(v[-1]) < 1e-3
    assert np.linalg.norm(v, axis=1).max() > 0.2
    # joint and muscle velocities are the derivatives of the sampled paths
    np.testing.assert_allclose(tr.qd[2:-2], np.gradient(tr.q, tr.dt, axis=0)[2:-2], atol=1e-3)
    np.testing.assert_allclose(tr.yd[2:-2], np.gradient(tr.y, tr.dt, axis=0)[2:-2], atol=1e-5)
    # y is the model's muscle lengths along q
    for k in (0, 1000, 2999):
        np.testing.assert_allclose(tr.y[k], plant.muscle_lengths_at(tr.q[k]), atol=1e-12)
    for name in ("t", "p", "q", "qd", "y", "yd"):
        assert not getattr(tr, name).flags.writeable


def test_full_default_trial_has_margin():
    tr = T.build()  # the paper's 60 s trial at 1 kHz with the default (hardware) muscle table
    assert len(tr) == 60001 and tr.duration == pytest.approx(60.0)
    margin = np.minimum(tr.q - arm.JOINT_LOWER, arm.JOINT_UPPER - tr.q) / RANGE
    assert margin.min() > 0.25  # the documented default margin
    err = np.array([np.linalg.norm(K.fk(q) - p) for q, p in zip(tr.q[::97], tr.p[::97], strict=True)])
    assert err.max() < 1e-4


def test_duration_scaling_and_prefix():
    fast = T.build(duration=2.0, dt=2e-3)
    slow = T.build(duration=4.0, dt=2e-3)
    np.testing.assert_allclose(fast.p, slow.p[::2], atol=1e-12)  # same path, twice as fast
    np.testing.assert_allclose(fast.p[-1], slow.p[-1], atol=1e-12)
    assert np.abs(fast.qd).max() > 1.8 * np.abs(slow.qd).max()
    prefix = T.build(duration=4.0, dt=2e-3, t_end=1.0)
    assert len(prefix) == 501
    np.testing.assert_allclose(prefix.p, slow.p[:501], atol=1e-12)
    np.testing.assert_allclose(prefix.q, slow.q[:501], atol=1e-6)


def test_fast_traversal_of_a_reachable_path_is_not_called_unreachable():
    """Reachability is a property of the path, not of its speed: a 0.5 s traversal (where the
    coarse CLIK grid lags) is solved at every control sample instead of being rejected."""
    fast = T.build(duration=0.5, dt=1e-3)
    ik = K.IKConfig()
    assert np.linalg.norm(K.fk_batch(fast.q) - fast.p, axis=1).max() <= ik.tol
    assert np.all(fast.q >= arm.JOINT_LOWER + ik.margin - 1e-12)
    assert np.all(fast.q <= arm.JOINT_UPPER - ik.margin + 1e-12)


@pytest.mark.parametrize(
    ("duration", "dt", "ik_dt"), [(1.0, 0.05, 0.01), (0.5, 0.1, 0.01), (1.0, 0.1, 0.002)]
)
def test_a_coarse_control_period_is_no_reason_to_call_a_path_unreachable(duration, dt, ik_dt):
    """sim.period may be 0.1 s and a trial 0.5 s: the CLIK's step is then long, and three Newton
    corrections per sample left 0.3 mm ("not reachable"), or the long prediction led the arm out
    of the shoulder's range, for points ik_point reaches to 1e-12 m. A finer ik_dt than dt is a
    finer CLIK grid (it used to be ignored)."""
    tr = T.build(duration=duration, dt=dt, ik_dt=ik_dt)
    ik = K.IKConfig()
    assert len(tr.t) == int(round(duration / dt)) + 1
    assert np.linalg.norm(K.fk_batch(tr.q) - tr.p, axis=1).max() <= ik.tol
    assert np.all((tr.q >= arm.JOINT_LOWER - 1e-12) & (tr.q <= arm.JOINT_UPPER + 1e-12))
    res = K.ik_path(tr.p, dt, tr.q[0])  # each sample converged, not merely inside the tolerance
    assert res.error.max() <= ik.tol * K.CONVERGED


@pytest.mark.parametrize("field", ["wavelength", "amplitude", "cycles", "depth"])
@pytest.mark.parametrize("value", [np.inf, np.nan])
def test_a_sine_path_of_infinite_size_is_refused_at_once(field, value):
    """An infinite wavelength or cycle count was taken and failed later as a NaN IK target."""
    with pytest.raises(T.TrajectoryError, match=f"{field} {value}"):
        T.SinePath((0.5, 0.0, -0.7), (1, 0, 0), (0, 1, 0), **{field: value})


def test_a_point_beyond_the_arms_length_is_refused_before_any_ik():
    """A path leaving the workspace was found out by the CLIK of every sample, on two grids
    (tens of seconds for a 60 s path); it is refused at once, naming the sample."""
    far = T.SinePath((0.9, 0.0, -0.3), (1, 0, 0), (0, 1, 0))  # starts 0.95 m out, ends beyond
    with pytest.raises(
        T.TrajectoryError,
        match=r"sample \d+ .* out of the arm's reach: 0\.98\d+ m from the shoulder, 0\.\d+ mm beyond",
    ) as info:
        T.build(far, duration=60.0, dt=1e-3)
    k = int(str(info.value).split()[1])
    p = far.positions(T.quintic(np.array([(k - 1) * 1e-3, k * 1e-3]) / 60.0))
    d = np.linalg.norm(p - K.SHOULDER, axis=1)
    tol = K.IKConfig().tol  # a straight arm's own point is reached: the bound is REACH + tol
    assert d[0] <= K.REACH + tol < d[1]  # the first sample beyond it
    Q = np.random.default_rng(1).uniform(arm.JOINT_LOWER - 2, arm.JOINT_UPPER + 2, (5000, 7))
    assert np.linalg.norm(K.fk_batch(Q) - K.SHOULDER, axis=1).max() <= K.REACH  # a true bound


def test_unreachable_path_is_rejected_naming_the_sample():
    far = T.SinePath((1.5, 0.0, 0.0), (0, 1, 0), (0, 0, 1))
    with pytest.raises(T.TrajectoryError, match=r"sample 0 \(t = 0(\.0+)? s, point \[1\.5"):
        T.build(far, duration=2.0, dt=1e-2)
    wide = T.SinePath((0.0, 0.5, -0.5), (0, 1, 0), (0, 0, 1))  # in reach; starts fine, then leaves a range
    with pytest.raises(T.TrajectoryError, match=r"sample [1-9]\d* \(t = \d+\.\d+ s, point \[") as info:
        T.build(wide, duration=2.0, dt=1e-2)
    assert "range of" in str(info.value) or "not reachable" in str(info.value)
    assert issubclass(T.TrajectoryError, ControlError)
    with pytest.raises(T.TrajectoryError, match="duration"):
        T.build(duration=0.0)
    with pytest.raises(T.TrajectoryError, match="t_end"):
        T.build(duration=2.0, t_end=3.0)


def _write_sine_samples(tmp_path):
    path = T.default_sine()
    t = np.linspace(0.0, 10.0, 101)
    p = path.positions(T.quintic(t / 10.0))
    csv_file = tmp_path / "path.csv"
    rows = "\n".join(f"{a:.9f},{x:.9f},{y:.9f},{z:.9f}" for a, (x, y, z) in zip(t, p, strict=True))
    csv_file.write_text("t,x,y,z\n" + rows + "\n")
    yaml_file = tmp_path / "path.yaml"
    yaml_file.write_text(yaml.safe_dump({"t": t.tolist(), "x": p[:, 0].tolist(), "y": p[:, 1].tolist(),
                                         "z": p[:, 2].tolist()}))  # fmt: skip
    return t, p, csv_file, yaml_file


def test_a_sampled_path_keeps_its_own_timing_and_shape():
    """A straight line at 0.05 m/s, 5 samples, smooth=False: the same line at the same speed."""
    p0 = K.fk(T.DEFAULT_CENTER_Q)
    t = np.linspace(0.0, 1.0, 5)
    v = np.array([0.0, 0.05, 0.0])
    path = T.SampledPath(t, p0 + t[:, None] * v)
    tr = T.build(path, duration=None, dt=0.01, smooth=False)
    np.testing.assert_allclose(tr.p, p0 + tr.t[:, None] * v, atol=1e-12)
    hand_speed = np.array([np.linalg.norm(K.jacobian(q) @ qd) for q, qd in zip(tr.q, tr.qd, strict=True)])
    np.testing.assert_allclose(hand_speed, 0.05, rtol=0.02)  # the CLIK's velocity, no stops at the ends


def test_build_refuses_bad_timing_with_trajectory_errors():
    for kw in ({"t_end": 1e-4}, {"ik_dt": np.nan}, {"ik_dt": -0.01}):
        with pytest.raises(T.TrajectoryError, match="t_end|ik_dt"):
            T.build(duration=1.0, **kw)


def test_path_from_files(tmp_path):
    t, p, csv_file, yaml_file = _write_sine_samples(tmp_path)
    a = T.build(csv_file, duration=None, dt=0.1, smooth=False)  # the file's own timing
    assert a.duration == pytest.approx(10.0)
    np.testing.assert_allclose(a.p, p, atol=1e-8)  # the spline passes through the samples
    b = T.build(yaml_file, duration=None, dt=0.1, smooth=False)
    np.testing.assert_allclose(b.p, a.p, atol=1e-12)
    c = T.build(csv_file, duration=5.0, dt=0.05, smooth=True)  # rescaled, rest-to-rest
    np.testing.assert_allclose(c.p[[0, -1]], p[[0, -1]], atol=1e-8)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y,z\n0,0.5,0,-0.7\n1,0.5,0,-0.7\n1,0.5,0,-0.7\n")
    with pytest.raises(T.TrajectoryError, match="row 2"):
        T.load_path(bad)
    missing = tmp_path / "missing.csv"
    missing.write_text("t,x,y\n0,1,2\n1,1,2\n")
    with pytest.raises(T.TrajectoryError, match="the header 't,x,y' has no column z"):
        T.load_path(missing)
    with pytest.raises(T.TrajectoryError, match="cannot read"):
        T.load_path(tmp_path / "nope.csv")


@pytest.mark.parametrize("duration", [0.5, 2.0])
def test_the_joints_rest_where_the_hand_rests(duration):
    """The CLIK's null-space term alone moved the joints at the path's ends, where the hand is
    at rest (0.05 rad/s at the end of a 0.5 s trial, 0.039 at 2 s): a reference velocity that PID
    and CMC feed to their D terms, and a posture still drifting when the trial ends."""
    tr = T.build(duration=duration, dt=1e-3)
    assert np.abs(tr.qd[0]).max() < 1e-4 and np.abs(tr.qd[-1]).max() < 1e-4  # rad/s
    mid = len(tr.t) // 2
    assert np.abs(tr.qd[mid]).max() > 0.1  # it does move in between
    prefix = T.build(duration=duration, dt=1e-3, t_end=duration / 2)
    m = len(prefix) - 10  # (the spline of the CLIK grid differs near the prefix's own end)
    np.testing.assert_allclose(prefix.q[:m], tr.q[:m], atol=1e-6)  # the fade is the whole path's


def test_a_reachable_line_of_a_short_trial_builds_and_a_straight_arms_point_is_in_reach():
    """A trajectory review: the CLIK's joint-limit term works at a rate of its own, so a
    reachable straight line refused at 5 s (shoulder flexion drifting off its 0.4 rad range) built
    at 60 s; it is now retried with the term scaled to the path's speed. And the point a straight
    arm reaches inside the ranges was refused as out of reach, by 1e-16 m."""
    p0, b = K.fk(arm.JOINT_MID), np.array([0.194, -0.524, -0.703])
    s = np.linspace(0, 1, 30)[:, None]
    line = T.SampledPath(np.linspace(0, 1, 30), p0 + s * (b - p0))
    tr = T.build(line, 5.0, 0.001)
    assert np.linalg.norm(K.fk_batch(tr.q) - tr.p, axis=1).max() <= K.IKConfig().tol
    assert np.all((tr.q >= arm.JOINT_LOWER) & (tr.q <= arm.JOINT_UPPER))
    q = np.array(arm.JOINT_MID, dtype=float)
    q[arm.JOINT_NAMES.index("elbow_flexion")] = 0.0  # straight, at the elbow's stop
    straight = T.SampledPath(np.array([0.0, 1.0]), np.array([K.fk(q), K.fk(q)]))
    T.build(straight, 1.0, 0.01, q0=q)  # not "out of the arm's reach"


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("t,x,y,z\n0,0.1,0.2,0.3\n90,,0.1,0.2\n", "line 3, column x: is empty"),
        ("t,x,y,z\n0,0.1,0.2,0.3\n1,0.1,0.2\n", "line 3, column z: is empty"),
        ("t,x,y,z\n0,abc,0.2,0.3\n", "line 2, column x: 'abc' is not a number"),
        ("t;x;y;z\n0;0.1;0.2;0.3\n", "line 1: the header 't;x;y;z' has no column t, x, y, z"),
        ("time,x,y,z\n0,0.1,0.2,0.3\n", "the header 'time,x,y,z' has no column t"),
        ("# only a comment\n", "empty"),
    ],
)
def test_a_bad_path_file_is_refused_naming_its_line_and_column(tmp_path, text, why):
    """A trajectory review: a bad cell, a short row or a wrong header said only "('t')" or
    "could not convert string to float: ''", without the line, the column or the header found."""
    f = tmp_path / "path.csv"
    f.write_text(text)
    with pytest.raises(T.TrajectoryError, match=re.escape(why)):
        T.load_path(f)


def test_a_spreadsheets_path_file_loads_and_one_in_mm_is_said_to_be(tmp_path):
    """A UTF-8 byte-order mark, a comment line, spaces and capitals in the header load; a path
    in mm is out of reach, and the error says the coordinates may be in mm."""
    f = tmp_path / "path.csv"
    f.write_text("\ufeff# made by a spreadsheet\n T , X , Y , Z \n0, 0.5, 0.0, -0.5\n1, 0.5, 0.05, -0.5\n")
    path = T.load_path(f)
    np.testing.assert_allclose(path.positions(np.array([1.0])), [[0.5, 0.05, -0.5]])
    mm = tmp_path / "mm.csv"
    mm.write_text("t,x,y,z\n0,500,0,-500\n1,500,50,-500\n")
    with pytest.raises(T.TrajectoryError, match=r"are the coordinates in mm\?"):
        T.build(T.load_path(mm), 1.0, 0.01)
