"""drive()'s compiled segments: the same log, learned state, counters and errors as step by step.

Each test runs one experiment twice, ``drive(..., compiled=False)`` (every step through
``session.on_measurement`` and ``plant.step``) and ``compiled=True``, and compares the two
bit for bit: the MCAP file's bytes, the iteration summaries, the controller's learned state, the
kernels' counters, the plant's state and clock, and the error raised (type and message).
"""

import hashlib

import numpy as np
import pytest
from test_closed_loop import sine_trajectory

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


def _run(world, path, compiled, *, params=None, tamper=None, every=0, chunk_size=60_000):
    """One experiment of 3 trials; ``tamper(session, plant)`` at sample 20 of trial 1."""
    model, traj = world
    values = {"experiment.iterations": 3, "experiment.return_mode": "reset", **(params or {})}
    rec = Recorder(path, metadata={"test": "compiled loop"}, chunk_size=chunk_size)
    s = build_session(values, model=model, trajectory=traj, recorder=rec)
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
    except (ControlError, SimError) as exc:
        error = (type(exc).__name__, str(exc))
    finally:
        rec.close()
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
        "where": (s.k, s.phase, s._i, steps),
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
    # Samples 1 .. N-2 of each of the 3 trials went the compiled way.
    assert slow["python_steps"] - fast["python_steps"] == 3 * (len(world[1].t) - 2)


def test_a_divergence_inside_a_segment_is_raised_at_the_same_step(world, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working folder

    def destabilise(s, plant):
        plant.model.opt.timestep = 0.05  # 100 times too long: unstable, it blows up in a few periods

    slow = _run(world, tmp_path / "slow.mcap", False, tamper=destabilise)
    fast = _run(world, tmp_path / "fast.mcap", True, tamper=destabilise)
    _same(slow, fast)
    assert slow["error"][0] == "SimError" and "diverged" in slow["error"][1]
    assert slow["where"][:2] == (1, "running") and slow["where"][2] > 22  # not the segment's first step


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
    which = int(mujoco.mjtWarning.mjWARN_BADQACC)
    assert view.bad_qacc[0] == 0
    plant.data.warning[which].number = 3
    assert view.bad_qacc[0] == 3
    plant.data.warning[which].number = 0
    assert view.bad_qacc[0] == 0 and not view.bad_qacc.flags.writeable
    assert capi.step_functions().shape == (3,) and np.all(capi.step_functions() != 0)
    assert plant.kernel_view() is view  # one view per plant
