"""Benchmark: recorder cost per control step, and log-reading throughput.

Prints ratios to baselines measured in the same run (no absolute claims):

* recorder ``write_step`` vs ``mujoco.mj_step`` of a small model (one 1 ms control step of physics);
* reading a log back (``read_log``) in messages per second, and the implied time for the
  issue's worst case (100 iterations x 60 s at 1 kHz, 7 messages per step).

Usage: ``.venv/bin/python -P bench/bench_recording.py [steps]``
"""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from ltdm_control.logread import read_log
from ltdm_control.recording import STEP_TOPICS, Recorder

SMALL_MODEL = """
<mujoco><option timestep="0.001"/><worldbody>
  <body><joint type="hinge" axis="0 1 0"/><geom type="capsule" size="0.02" fromto="0 0 0 0 0 -0.38"/>
    <body pos="0 0 -0.38"><joint type="hinge" axis="0 1 0"/>
      <geom type="capsule" size="0.02" fromto="0 0 0 0 0 -0.34"/>
    </body></body></worldbody></mujoco>
"""


def _best(fn, repeat=3):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def step_arrays(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random arrays of one control step, keyed as Recorder.write_step's arguments."""
    sizes = {"q": 7, "dq": 7, "length": 15, "velocity": 15, "tension": 15, "length_desired": 15,
             "command": 15, "activation": 15, "ee": 3, "ee_desired": 3}  # fmt: skip
    return {name: rng.random(n) for name, n in sizes.items()}


def write_costs(folder: Path, chunks: int = 4, repeats: int = 3) -> dict[str, float]:
    """Seconds per ``write_step`` over ``chunks`` full 4 MB chunks, the writer thread included.

    Each of ``repeats`` runs opens a fresh log (untimed), writes ``chunks`` chunks' worth of steps
    and calls ``sync()`` (the last chunk encoded, compressed, CRC'd and written, and the file
    flushed); the best run of each figure is kept. Returns, per step:

    * ``calls``: wall time of the ``write_step`` calls alone, first to last (what the control
      loop pays in line, the writer thread running alongside on the other core);
    * ``to_sync``: wall time from the first step until ``sync()`` returned;
    * ``cpu``: CPU time of the whole process over the same span (control thread + writer
      thread: the work recording costs, wherever it runs);

    and ``steps``, ``per_chunk`` (steps per chunk), ``chunks``.
    """
    data = step_arrays(np.random.default_rng(0))
    best = {"calls": float("inf"), "to_sync": float("inf"), "cpu": float("inf")}
    steps = per_chunk = 0
    for r in range(repeats):
        with Recorder(Path(folder) / f"write_costs_{r}.mcap", overwrite=True) as rec:
            rec.begin_iteration(0, 0.0)
            per_chunk = rec.step_rows()[3] + 1  # the step that fills the chunk closes it
            steps = chunks * per_chunk
            c0, t0 = time.process_time(), time.perf_counter()
            for i in range(steps):
                rec.write_step(i * 1e-3, **data)
            t1 = time.perf_counter()
            rec.sync()
            t2, c2 = time.perf_counter(), time.process_time()
            rec.end_iteration(0, steps * 1e-3)
        best["calls"] = min(best["calls"], (t1 - t0) / steps)
        best["to_sync"] = min(best["to_sync"], (t2 - t0) / steps)
        best["cpu"] = min(best["cpu"], (c2 - c0) / steps)
    return {**best, "steps": steps, "per_chunk": per_chunk, "chunks": chunks}


def main(steps: int = 20000) -> None:
    rng = np.random.default_rng(0)
    data = step_arrays(rng)
    try:
        import mujoco

        model = mujoco.MjModel.from_xml_string(SMALL_MODEL)
        mjd = mujoco.MjData(model)

        def physics():
            for _ in range(steps):
                mujoco.mj_step(model, mjd)

        base = _best(physics) / steps
        base_name = "mj_step (2-link model)"
    except ImportError:

        def bare():
            s = 0.0
            for i in range(steps):
                s += i * 1e-3

        base = _best(bare) / steps
        base_name = "bare Python loop"

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"

        def record():
            with Recorder(path, overwrite=True) as rec:
                rec.begin_iteration(0, 0.0)
                for i in range(steps):
                    rec.write_step(i * 1e-3, **data)
                rec.end_iteration(0, steps * 1e-3)

        rec_t = _best(record) / steps
        read_t = _best(lambda: read_log(path))
        n_msgs = steps * len(STEP_TOPICS)
        size = path.stat().st_size

    print(f"baseline {base_name}: {base * 1e6:.2f} us/step")
    print(
        f"recorder write_step ({len(STEP_TOPICS)} messages): {rec_t * 1e6:.2f} us/step "
        f"= {rec_t / base:.2f} x baseline; {100 * rec_t / 1e-3:.1f} % of a 1 ms control period"
    )
    rate = n_msgs / read_t
    print(f"read_log: {rate:,.0f} messages/s ({size / steps:.0f} bytes/step on disk, zstd)")
    worst = 100 * 60 * 1000 * len(STEP_TOPICS)
    print(
        f"implied read time for 100 x 60 s at 1 kHz ({worst:.1e} messages): {worst / rate:.1f} s "
        f"(linear from this {n_msgs:,}-message log, its per-file costs scaled along; run_all.py fits "
        "two real 60 s-trial logs instead)"
    )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 20000)
