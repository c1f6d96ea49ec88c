"""drive()'s compiled segments: the same log, learned state, counters and errors as step by step.

Each test runs one experiment twice, ``drive(..., compiled=False)`` (every step through
``session.on_measurement`` and ``plant.step``) and ``compiled=True``, and compares the two
bit for bit: the MCAP file's bytes, the iteration summaries, the controller's learned state, the
kernels' counters, the plant's state and clock, and the error raised (type and message).
"""

import hashlib

import numpy as np
import pytest
from conftest import sine_trajectory

pytest.importorskip("mujoco")
from ltdm_control import kernels  # noqa: E402

if not kernels.AVAILABLE:
    pytest.skip(f"compiled kernels off: {kernels.REASON}", allow_module_level=True)

from ltdm_control.build import build_session, control_model  # noqa: E402
from ltdm_control.compiled_loop import CompiledLoop  # noqa: E402
from ltdm_control.recording import Recorder  # noqa: E402
from ltdm_control.session import drive  # noqa: E402
from ltdm_sim.effects import EffectsConfig  # noqa: E402
from ltdm_sim.plant import ArmPlant, PlantConfig  # noqa: E402

from ltdm_control import ControlError  # noqa: E402
from ltdm_sim import SimError  # noqa: E402


@pytest.fixture(scope="module")
def world():
    model = control_model()
    return model, sine_trajectory(model, 0.6)


def _run(
    world,
    path,
    compiled,
    *,
    params=None,
    tamper=None,
    every=0,
    chunk_size=60_000,
    background=True,
    on_event=None,
):
    """One experiment of 3 trials; ``tamper(session, plant)`` at sample 20 of trial 1."""
    model, traj = world
    values = {"experiment.iterations": 3, "experiment.return_mode": "reset", **(params or {})}
    rec = Recorder(path, metadata={"test": "compiled loop"}, chunk_size=chunk_size, background=background)
    s = build_session(values, model=model, trajectory=traj, recorder=rec, on_event=on_event)
    calls = []
    python_step = s.on_measurement
    s.on_measurement = lambda m: calls.append(1) or python_step(m)  # counts the Python way's steps
    plant = ArmPlant(PlantConfig())
    m = plant.reset(s.q0)
    s.start()
    shown, error, steps = [], None, 0
    try:
        if tamper is not None:
            m, steps = drive(s, plant, m, until=lambda s: s.k == 1 and s.phase == "running" and s._i == 20)
            tamper(s, plant)
        m, more = drive(s, plant, m, compiled=compiled, every=every, on_every=shown.append if every else None)
        steps += more
    except (ControlError, SimError, RuntimeError) as exc:
        error = (type(exc).__name__, str(exc).replace(str(path), "<log>"))
    finally:
        try:
            rec.close()
        except ControlError as exc:  # a log made unwritable by the test
            error = error or ("close", str(exc).replace(str(path), "<log>"))
    core = getattr(s.controller, "core", None) or s.controller
    return {
        "log": hashlib.sha256(path.read_bytes()).hexdigest(),
        "summaries": s.summaries,
        "state": {k: np.asarray(v).tobytes() for k, v in s.controller.state_dict().items()},
        "counters": (getattr(core, "phi_resets", 0), getattr(core, "saturated", 0), s.muscles.iterations),
        "plant": (
            plant.time,
            plant.data.qpos.tobytes(),
            plant.data.qvel.tobytes(),
            plant.data.ctrl.tobytes(),
        ),
        "where": (s.k, s.phase, s._i, steps, s._t_last, s.error and s.error.replace(str(path), "<log>")),
        "error": error,
        "shown": shown,
        "python_steps": len(calls),
    }


def _same(a, b):
    for key in a:
        if key != "python_steps":
            assert a[key] == b[key], key


@pytest.mark.parametrize("mode", ["reset", "move"])
def test_compiled_segments_give_the_step_by_step_run_bit_for_bit(world, tmp_path, mode):
    # Small chunks (a chunk closes every few dozen steps, inside the segments) and a progress
    # callback every 37 steps (segments end there).
    kw = {"params": {"experiment.return_mode": mode}, "every": 37}
    slow = _run(world, tmp_path / "slow.mcap", False, **kw)
    fast = _run(world, tmp_path / "fast.mcap", True, **kw)
    _same(slow, fast)
    assert slow["error"] is None and slow["where"][1] == "done" and len(slow["summaries"]) == 3
    assert slow["shown"] == list(range(37, slow["where"][3] + 1, 37))
    # The compiled way did run: a trial's first and last steps (and the returns) go the Python way.
    # (With resets, the Python way also sees the measurements whose command gives way to a reset.)
    assert slow["python_steps"] >= slow["where"][3]
    # Samples 1 .. N-2 of each of the 3 trials went the compiled way, but for the step after each
    # progress callback (the callback may touch the plant) and each step that closes one of the
    # ~26-step log chunks (it writes the file): those take the Python way.
    saved, middle = slow["python_steps"] - fast["python_steps"], 3 * (len(world[1].t) - 2)
    assert 0.85 * middle <= saved < middle


def test_a_divergence_inside_a_segment_is_raised_at_the_same_step(world, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working folder

    def destabilise(s, plant):
        plant.model.opt.timestep = 0.05  # 100 times too long: unstable, it blows up in a few periods

    slow = _run(world, tmp_path / "slow.mcap", False, tamper=destabilise)
    fast = _run(world, tmp_path / "fast.mcap", True, tamper=destabilise)
    _same(slow, fast)
    assert slow["error"][0] == "SimError" and "diverged" in slow["error"][1]
    assert slow["where"][:2] == (1, "running") and slow["where"][2] > 22  # not the segment's first step


def test_a_state_mujoco_resets_by_itself_is_a_divergence_both_ways(world, tmp_path, monkeypatch):
    """A joint velocity past MuJoCo's limit (1e10): mj_step resets the state to qpos0 with a
    bad-velocity warning, and carries on. Both ways raise at that step instead of going on
    from the reset state."""
    monkeypatch.chdir(tmp_path)

    def kick(s, plant):
        plant.data.qvel[2] = 5e10

    slow = _run(world, tmp_path / "slow.mcap", False, tamper=kick)
    fast = _run(world, tmp_path / "fast.mcap", True, tamper=kick)
    _same(slow, fast)
    assert slow["error"][0] == "SimError" and "diverged" in slow["error"][1]
    assert slow["where"][:2] == (1, "running")


def test_a_muscle_refusal_inside_a_segment_is_raised_at_the_same_step(world, tmp_path):
    def poison(s, plant):
        s.controller.core.u_f[200:] = np.nan  # a NaN excitation at sample 200: the muscles refuse it

    slow = _run(world, tmp_path / "slow.mcap", False, tamper=poison)
    fast = _run(world, tmp_path / "fast.mcap", True, tamper=poison)
    _same(slow, fast)
    assert slow["error"][0] == "MuscleError" and "excitation u must be in [0, 1]" in slow["error"][1]
    assert slow["where"][:3] == (1, "running", 200)


def test_segments_stay_off_where_the_python_way_is_needed(world, tmp_path):
    assert CompiledLoop.for_plant(ArmPlant(PlantConfig(effects=EffectsConfig(force_lag_tau=0.01)))) is None
    with pytest.raises(SimError, match="without hardware-like effects"):
        ArmPlant(PlantConfig(effects=EffectsConfig(angle_noise_std=1e-4))).kernel_view()
    # Another controller than DDILC: every step the Python way, and the run is complete.
    pid = _run(world, tmp_path / "pid.mcap", True, params={"experiment.controller": "pid"})
    assert pid["error"] is None and pid["where"][1] == "done" and pid["python_steps"] >= pid["where"][3]
    # A closed recorder takes no steps: the Python way raises its error.
    rec = Recorder(tmp_path / "closed.mcap")
    rec.close()
    assert rec.step_rows() is None


def test_the_warning_counter_view_follows_mujoco():
    import mujoco

    from ltdm_sim import capi

    plant = ArmPlant(PlantConfig())
    view = plant.kernel_view()
    assert not view.bad_state.flags.writeable
    for i, w in enumerate(capi.DIVERGENCE_WARNINGS):  # bad qpos, bad qvel, bad qacc
        assert view.bad_state.tolist() == [0, 0, 0]
        plant.data.warning[int(w)].number = 3
        assert view.bad_state[i] == 3 and view.bad_state.sum() == 3
        plant.data.warning[int(w)].number = 0
    assert view.bad_state.tolist() == [0, 0, 0]
    with pytest.raises(SimError, match="consecutive"):
        gap = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQACC)
        capi.warning_counters(plant.data, gap)
    assert capi.step_functions().shape == (3,) and np.all(capi.step_functions() != 0)
    assert plant.kernel_view() is view  # one view per plant


def test_a_non_finite_command_inside_a_segment_leaves_the_plant_as_the_python_way_does(world, tmp_path):
    def poison(s, plant):
        s.muscles._a[5] = np.nan  # one muscle's activation: its tension, hence the command, is NaN

    slow = _run(world, tmp_path / "slow.mcap", False, tamper=poison)
    fast = _run(world, tmp_path / "fast.mcap", True, tamper=poison)
    _same(slow, fast)  # the plant's ctrl and clock included: nothing of the bad command applied
    assert slow["error"][0] == "SimError" and "tension command must be finite" in slow["error"][1]


def test_a_payload_changed_between_drive_calls_is_seen_as_the_python_way_sees_it(world, tmp_path):
    def load(s, plant):
        plant.set_payload(0.5)  # recomputes the plant's state (mj_step1) after the last measurement

    slow = _run(world, tmp_path / "slow.mcap", False, tamper=load)
    fast = _run(world, tmp_path / "fast.mcap", True, tamper=load)
    _same(slow, fast)
    assert slow["error"] is None and slow["where"][1] == "done"


def test_a_log_write_failure_inside_a_segment_stops_as_the_python_way_does(world, tmp_path):
    # Written inline (background=False): the write that fails is a known step. (With the writer
    # thread the failure is seen at a step that depends on the thread's timing, either way.)
    import os

    def fill_the_disk(s, plant):
        full = os.open("/dev/full", os.O_WRONLY)  # every write: ENOSPC
        os.dup2(full, s.recorder._f.fileno())
        os.close(full)

    kw = {"tamper": fill_the_disk, "background": False, "chunk_size": 20_000}
    slow = _run(world, tmp_path / "slow.mcap", False, **kw)
    fast = _run(world, tmp_path / "fast.mcap", True, **kw)
    _same(slow, fast)
    k, phase, _, _, _, error = slow["where"]
    assert (k, phase) == (1, "stopped") and "recording failed" in error

    # An error handler that raises in turn: the plant is where the Python way leaves it (the
    # step that writes the file is never inside a segment).
    def raising(kind, payload):
        if kind == "error":
            raise RuntimeError(f"operator's handler: {payload}")

    kw["on_event"] = raising
    slow = _run(world, tmp_path / "slow2.mcap", False, **kw)
    fast = _run(world, tmp_path / "fast2.mcap", True, **kw)
    _same(slow, fast)
    assert slow["error"][0] == "RuntimeError" and "recording failed" in slow["error"][1]


def test_subclasses_of_the_plant_get_no_segments():
    class Pushing(ArmPlant):
        def step(self, tension_cmd):
            return super().step(np.asarray(tension_cmd) + 5.0)

    assert CompiledLoop.for_plant(Pushing(PlantConfig())) is None
    assert CompiledLoop.for_plant(ArmPlant(PlantConfig())) is not None


def test_segments_stay_short_and_the_chunk_size_is_fixed(world, tmp_path, monkeypatch):
    from ltdm_control import compiled_loop

    limits = []
    run = compiled_loop.CompiledLoop.run

    def spy(self, session, lim, limit=compiled_loop.MAX_SEGMENT):
        limits.append(limit)
        return run(self, session, lim, limit)

    monkeypatch.setattr(compiled_loop.CompiledLoop, "run", spy)  # a spy: records, then runs it
    out = _run(world, tmp_path / "long.mcap", True, every=10**6, chunk_size=10**7)
    assert out["error"] is None and limits and max(limits) <= compiled_loop.MAX_SEGMENT
    rec = Recorder(tmp_path / "fixed.mcap", chunk_size=50_000)
    with pytest.raises(AttributeError):
        rec.chunk_size = 10**7  # the step buffer is sized by it
    rec.close()
