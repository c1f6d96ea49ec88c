"""Test-wide set-up: DDS stays on loopback, on a domain of this run's own.

These variables must be set before anything imports rclpy, which is why they
are set at import time of this conftest (pytest imports it first).
"""

import os
import random
import signal
import sys

# `python -m pytest` puts the current folder first on sys.path; from the repo
# root the package *folders* (ltdm_control/, ...) would then shadow the
# installed packages as empty namespace packages. Drop it.
_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _root]


def _claim_domain() -> int:
    """A DDS domain in 10-99 that no other test run on this machine holds: each run takes an
    exclusive lock on a file per domain (held until the process ends; the kernel drops it on any
    exit) and tries the next domain when one is taken. A random pick alone let two concurrent runs
    share a domain about one time in 90 (a tests review: one run then sent ``start`` to the other's
    experiment). 42, the default of ``ltdm up`` and ``ltdm command``, is left out: a user's running
    nodes are no test's. Benchmarks pick outside 10-99 (bench/bench_ros.py)."""
    ids = [i for i in range(10, 100) if i != 42]
    start = random.Random(os.getpid()).randrange(len(ids))
    for k in range(len(ids)):
        i = ids[(start + k) % len(ids)]
        if _lock_domain(i):
            return i
    return ids[start]  # every one taken (88 runs at once): share, as before


def _lock_domain(i: int) -> bool:
    """Hold domain ``i``'s lock for this process's life; False if another run holds it."""
    import fcntl
    import tempfile

    try:  # another user's lock file cannot be opened: taken, as far as this run can tell
        f = open(os.path.join(tempfile.gettempdir(), f"ltdm-test-domain-{i}.lock"), "a")  # noqa: SIM115
    except OSError:
        return False
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        return False
    _DOMAIN_LOCKS.append(f)  # kept open: the lock lasts as long as this run
    return True


_DOMAIN_LOCKS: list = []
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
if not os.environ.get("ROS_DOMAIN_ID", "").strip():
    os.environ["ROS_DOMAIN_ID"] = str(_claim_domain())
elif os.environ["ROS_DOMAIN_ID"].strip().isdigit():  # the user's: kept from the runs that claim
    _lock_domain(int(os.environ["ROS_DOMAIN_ID"]))
os.environ.setdefault("MPLBACKEND", "Agg")

# Ctrl-C as from a terminal: a test run started in the background (`cmd &` without job control,
# nohup) inherits SIGINT ignored, and so would every process it starts; Python then installs no
# KeyboardInterrupt handler, and the tests of what Ctrl-C does would test nothing but that.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

import pytest  # noqa: E402


def _default_logs():
    """The files under the working directory's ``ltdm_logs`` (the controller's default
    ``record.dir``): a set of paths."""
    root = os.path.join(os.getcwd(), "ltdm_logs")
    return {os.path.join(d, f) for d, _, files in os.walk(root) for f in files}


@pytest.fixture(scope="session", autouse=True)
def no_logs_in_the_checkout():
    """Every test that records gives its log a ``tmp_path``: a test that falls back on the
    default ``ltdm_logs/`` of the working directory (the checkout, in CI) fails the run."""
    before = _default_logs()
    yield
    new = sorted(_default_logs() - before)
    assert not new, f"tests wrote logs into the working directory: {new}"


@pytest.fixture
def ros_context():
    """A fresh rclpy context for one test, shut down afterwards.

    Yields the ``rclpy.context.Context``; create nodes with ``context=ctx``.
    """
    rclpy = pytest.importorskip("rclpy")
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


#: The message providers the conversion tests run on: rosbags' dataclasses, rclpy's classes.
PROVIDERS = ["plain", "ros"]


def types_of(kind: str):
    """The TypeProvider of ``kind`` (one of :data:`PROVIDERS`); the test is skipped for "ros"
    where rclpy is missing."""
    from ltdm_msgs_py.msgtypes import plain_types, ros_types

    if kind == "ros":
        pytest.importorskip("rclpy")
        return ros_types()
    return plain_types()


def spin_until(executor, predicate, timeout=30.0):
    """Spin ``executor`` until ``predicate()`` is true; return whether it became true.

    Waits on a condition with a generous time-out (never a fixed sleep).
    """
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=0.05)
    return predicate()


def wait_for(pred, timeout=15.0):
    """Poll ``pred`` (no ROS) every 5 ms until true or ``timeout`` s; its last value."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


@pytest.fixture
def frozen_heap():
    """As the node mains and ``ltdm up`` do before they spin (``freeze_startup_heap``), here
    before a test's hub emulator and driver start: a full garbage collection of the suite's
    heap (the tests before this one) holds the GIL for hundreds of ms; the hub (50-200 ms
    command time-outs in these tests) or the driver (its feedback watchdog) then fault for a
    silence that no test is about."""
    import gc

    from ltdm_msgs_py.ros import freeze_startup_heap

    freeze_startup_heap()
    try:
        yield
    finally:
        gc.unfreeze()


def enable_when_ready(core, timeout=30.0, wait=None):
    """Enable a started ``DriverCore`` as soon as it lets itself be enabled; assert it did.

    An enable needs CONNECTED and a fresh feedback (younger than the feedback timeout): a
    wait for "CONNECTED and a first feedback" and then one ``enable`` failed in CI when the
    loaded VM let that feedback go stale in between. Set-up is not under test, so a fault
    before the arm is enabled (the process starved past the feedback watchdog) is reset and
    the enable asked again; why it never enabled is said if it does not within ``timeout``
    s. ``wait`` is the polling function (``wait_for`` by default; ``spin_until`` bound to an
    executor for a core inside a node). Returns the core's state afterwards."""
    from ltdm_driver.safety import State

    refused = []

    def enabled():
        if core.state is State.FAULT:
            refused.append(f"fault: {core.safety.fault_reason}")
            core.reset()
        if core.state is State.CONNECTED:
            ok, why = core.enable(True)
            if not ok and (not refused or refused[-1] != why):
                refused.append(why)
        return core.state is State.ENABLED

    done = (wait or wait_for)(enabled, timeout)
    assert done, (core.state, refused[-5:], core.stats())
    return core.state


def reset_estop_when_ready(core, timeout=30.0, wait=None):
    """Reset a started ``DriverCore``'s e-stop and wait for CONNECTED; assert it came.

    The hub must answer a reset within the time to obey (150 ms by default), or the driver
    refuses it (no late release nobody asked for): a loaded VM can stall the emulator that
    long, so a refused reset is asked again, as an operator would. ``wait``: as for
    :func:`enable_when_ready`."""
    from ltdm_driver.safety import State

    answers = []

    def connected():
        if core.state is State.ESTOP and not core.reset_pending:
            answers.append(core.reset())
        return core.state is State.CONNECTED

    done = (wait or wait_for)(connected, timeout)
    assert done, (core.state, answers[-3:], core.safety.events[-3:])


def kill_leftovers(*procs):
    """Kill and reap each subprocess still running (a test's clean-up after a failure)."""
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.communicate()


def assert_clean_exit(proc, err: str, status: int = 0) -> None:
    """``proc`` ended with ``status`` and no traceback in its stderr text ``err``."""
    assert proc.returncode == status, err[-2000:]
    assert "Traceback" not in err, err[-3000:]


def start_first_trial(session, plant, q_start):
    """Start ``session``'s first trial on ``plant`` as ``return_mode = reset`` does: a measurement
    at ``q_start`` (7,) rad, the plant reset to the session's start posture, ``reset_done``.
    Returns the trial's first measurement."""
    m = plant.reset(q_start)
    session.start()
    session.on_measurement(m)
    m = plant.reset(session.q0, keep_time=True)
    session.reset_done()
    return m


def short_trajectory(model, seconds=1.0, amp=0.05, ramp=0.5, cycles=1):
    """``cycles`` joint-space sine periods around mid-range from rest, on ``model`` (an ``ArmPlant``).

    A ``SimpleNamespace``: ``t`` (n,) s, ``q`` (n, 7) rad, desired muscle lengths ``y`` (n, 15) m
    and their rates ``yd`` (n, 15) m/s, hand path ``p`` (n, 3) m, ``dt`` s; ``seconds`` long,
    ``amp`` a fraction of each joint's range, eased in over ``ramp`` s.
    """
    from types import SimpleNamespace

    import numpy as np

    from ltdm_msgs_py import arm

    dt = arm.CONTROL_PERIOD
    n = int(round(seconds / dt))
    t = np.arange(n) * dt
    span = (arm.JOINT_UPPER - arm.JOINT_LOWER) * amp
    phase = np.linspace(0.0, np.pi, arm.N_JOINTS)
    s = 0.5 * (1.0 - np.cos(np.pi * np.clip(t / ramp, 0, 1)))[:, None]
    q = arm.JOINT_MID + s * span * (np.sin(2 * cycles * np.pi * t[:, None] / seconds + phase) - np.sin(phase))
    y = np.array([model.muscle_lengths_at(qi) for qi in q])
    p = np.array([model.ee_pos_at(qi) for qi in q])
    return SimpleNamespace(t=t, q=q, y=y, p=p, yd=np.gradient(y, dt, axis=0), dt=dt)


def sine_trajectory(model, seconds, amp=0.15):
    """Two sine periods of :func:`short_trajectory` in ``seconds``, ``amp`` of each joint's range."""
    return short_trajectory(model, seconds, amp=amp, cycles=2)


@pytest.fixture(scope="module")
def model():
    """The sim's ``ArmPlant`` (default config), one per test module (modules may override it)."""
    pytest.importorskip("mujoco")
    from ltdm_sim.plant import ArmPlant, PlantConfig

    return ArmPlant(PlantConfig())


@pytest.fixture(scope="module")
def traj(model):
    """:func:`short_trajectory` of ``model``, one per test module."""
    return short_trajectory(model)


def write_random_log(path, *, trials, steps, chunk_size, t0, seed, compression="zstd", metadata=None):
    """A finished Recorder log at ``path``: ``trials`` trials of ``steps`` control steps of random
    values, trial k starting at ``t0 * k`` s, in chunks of ``chunk_size`` uncompressed bytes."""
    import numpy as np
    from ltdm_control.recording import Recorder

    from ltdm_msgs_py import arm

    rng = np.random.default_rng(seed)
    meta = {"controller": "ddilc"} if metadata is None else metadata
    with Recorder(path, metadata=meta, compression=compression, chunk_size=chunk_size) as rec:
        for k in range(trials):
            rec.begin_iteration(k, t0 * k)
            for i in range(steps):
                rec.write_step(
                    t0 * k + i * arm.CONTROL_PERIOD,
                    q=rng.uniform(0, 1, 7), dq=rng.normal(size=7), length=rng.uniform(0.2, 0.4, 15),
                    velocity=rng.normal(size=15), tension=rng.uniform(2, 300, 15),
                    length_desired=rng.uniform(0.2, 0.4, 15), command=rng.uniform(2, 300, 15),
                    activation=rng.uniform(0, 1, 15), ee=rng.normal(size=3), ee_desired=rng.normal(size=3),
                )  # fmt: skip
            summary = dict(iteration=k, mean_mm=k + 1.0, rms_mm=1, max_mm=2, mean_pct=0, samples=steps)
            rec.end_iteration(k, t0 * k + steps * arm.CONTROL_PERIOD, summary=summary)
