"""Every benchmark of the suite in one run, each figure beside the baseline it is divided by.

    .venv/bin/python -P bench/run_all.py [--quick] [--profile] [--big-log LOG]

No absolute pass/fail: every figure is a ratio to a baseline measured in the same process,
a few seconds apart, so a loaded or slow machine shifts both. Raw microseconds are printed
for context only. Issue 8's targets are printed beside the ratios they apply to.

Figures (baseline in brackets):
* per 1 ms control step [``substeps`` bare ``mujoco.mj_step`` of the arm model]: plant step,
  Hill muscle step, DDILC step, the recorder over whole chunks (the ``write_step`` calls, first
  step to ``sync()`` with the writer thread's work, CPU of both threads), the whole ``ltdm run``
  loop (with set-up, marginal, trial cycle: medians of 3 interleaved rounds, 5 without
  ``--quick``, of ``bench_loop.repeated``), and its trial cycle without compiled segments
  (``--step-by-step``);
* real-time factors [the 1 ms control period, and the simulated time]: the loop's trial cycle,
  and a whole ``ltdm run`` of ``run.yaml`` (60 s trials, set-up included);
* driver codec encode+decode per second [bare ``struct`` pack/unpack of the same bytes];
* link round trip p50/p99 at 1 kHz, hub emulator on the real plant [bare UDP echo on loopback];
* ``ltdm analyze`` messages per second on the loop's log [the independent ``mcap`` reader
  iterating the same log]; the time for a 100-iteration x 60 s log [the 60 s target],
  extrapolated from two real ``run.yaml`` logs of 60 s trials (the whole run's 2 trials, 3
  without ``--quick``, and one of 1 trial), each analysed in a fresh process: a fixed cost plus
  a cost per trial through the two; with ``--big-log`` the measured wall time and peak memory
  of ``analyze`` on a real log of that size [the 60 s target];
* ROS lock-step loop periods/s, sim_node + controller_node in ``ltdm up sim``'s composition
  (7 publishes, 5 takes per period) [a bare rclpy ping-pong, 2 publishes and 2 takes per round
  trip, same executor], on the EventsExecutor and the SingleThreadedExecutor (bench_ros.py);
  and the same two nodes as two processes, as the launch files start them [a bare ping-pong
  between two processes, the faster of the rounds before and after].

DDS stays on loopback: where the environment does not say otherwise, ``ROS_AUTOMATIC_DISCOVERY_RANGE``
is set to ``LOCALHOST`` and ``ROS_DOMAIN_ID`` to one picked at random from 1-9, 100, 101 (not the
10-99 the test runs draw from, nor ``ltdm up``'s 42) before anything starts rclpy; the second
line of the output says which. Child processes inherit both. A discovery range set to anything
but ``LOCALHOST`` skips the ROS rows.

``--profile`` also prints the top 10 cumulative costs of one ``ltdm run`` loop under cProfile.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import mujoco
import numpy as np

from ltdm_msgs_py import arm

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling bench_*.py modules

import bench_loop  # noqa: E402
import bench_ros  # noqa: E402  (rclpy only when a ROS row runs)
from bench_control import best_per_call as _best  # noqa: E402


def best_per_call(fn, n: int, repeats: int = 3, setup=None) -> float:
    """Seconds per call of ``fn(i)``, i < n: bench_control's warm-up, then the best of ``repeats``."""
    return _best(fn, n, repeats, setup)


class Table:
    """Rows of (figure, raw value, baseline raw, ratio, target) printed as they come."""

    def __init__(self) -> None:
        self.rows: list[tuple[str, str, str, float, str]] = []

    def add(self, name: str, raw: str, base: str, ratio: float, target: str = "") -> None:
        self.rows.append((name, raw, base, ratio, target))
        print(f"{name:76s} {raw:>18s}  vs {base:>18s}  ratio {ratio:8.2f}  {target}", flush=True)


# -- per control step ---------------------------------------------------------------------------


def step_costs(table: Table, n: int, tmp: Path, rec_chunks: int) -> float:
    """Per-step figures; returns the baseline (s per control period of bare physics)."""
    from ltdm_control.build import build_controller, build_muscles, build_trajectory, control_model
    from ltdm_sim.plant import ArmPlant, PlantConfig

    substeps = PlantConfig().substeps
    base = bench_loop.bare_control_step(substeps, n)
    bs = f"{base * 1e6:.1f} us"
    table.add(f"bare mj_step x{substeps} (1 control period)", bs, bs, 1.0, "(baseline)")

    plant = ArmPlant()
    rng = np.random.default_rng(0)
    cmds = arm.MIN_TENSION + rng.uniform(0.0, 30.0, (n, arm.N_MUSCLES))
    t = best_per_call(lambda i: plant.step(cmds[i]), n, setup=plant.reset)
    table.add("ArmPlant.step", f"{t * 1e6:.1f} us", bs, t / base)

    model = control_model()
    muscles = build_muscles(model)
    y0 = model.muscle_lengths_at(arm.JOINT_MID)
    w = 2 * np.pi * 1.0 * np.arange(n)[:, None] * arm.CONTROL_PERIOD
    lmt = y0 + 2e-3 * np.sin(w + np.arange(arm.N_MUSCLES))
    vmt = 2e-3 * 2 * np.pi * np.cos(w + np.arange(arm.N_MUSCLES))
    u = np.full(arm.N_MUSCLES, 0.2)
    t = best_per_call(lambda i: muscles.step(u, lmt[i], vmt[i]), n, setup=lambda: muscles.reset(y0, u))
    table.add("HillMuscles.step", f"{t * 1e6:.1f} us", bs, t / base)

    traj = build_trajectory({"trajectory.duration": max(1.0, n * arm.CONTROL_PERIOD)}, model)
    ctl = build_controller("ddilc", {}, model, muscles)
    meas = [
        type("M", (), {"muscle_length": y + 1e-4 * rng.normal(size=arm.N_MUSCLES)})()
        for y in traj.y[: len(traj.t)]
    ]
    n_d = min(n, len(meas))
    k = [0]

    def trial():
        if ctl._trial_open:
            ctl.end_trial(n_d)
        ctl.begin_trial(k[0], traj)
        k[0] += 1

    t = best_per_call(lambda i: ctl.step(i, meas[i]), n_d, setup=trial)
    table.add("DdilcController.step", f"{t * 1e6:.1f} us", bs, t / base)

    import bench_recording

    # Over whole chunks: a chunk (4 MB, ~1,850 steps) is encoded, compressed and written by the
    # writer thread when it closes, so a span of steps without a chunk end leaves that out.
    r = bench_recording.write_costs(tmp, chunks=rec_chunks)
    what = f"{r['steps']} steps = {r['chunks']} chunks"
    t = r["calls"]
    table.add(f"Recorder.write_step calls ({what}), wall", f"{t * 1e6:.1f} us", bs, t / base)
    t = r["to_sync"]
    table.add("Recorder, first step to sync() (writer incl.), wall", f"{t * 1e6:.1f} us", bs, t / base)
    t = r["cpu"]
    table.add("Recorder, CPU of both threads per step", f"{t * 1e6:.1f} us", bs, t / base)
    return base


def loop_cost(table: Table, tmp: Path, duration: float, iterations: int, rounds: int) -> Path:
    """The whole ``ltdm run`` loop, medians of interleaved rounds; returns the last round's log."""
    from ltdm_sim.plant import PlantConfig

    substeps = PlantConfig().substeps
    # Each round: the baseline, one run of `iterations` trials (compiled), one without its
    # compiled segments (--step-by-step), the baseline again; its figures over the smaller one.
    r = bench_loop.repeated(
        tmp / "loop",
        substeps,
        rounds,
        duration,
        iterations,
        step_by_step=True,
        out=lambda line: print("   ", line),
    )
    med = r["median"]
    cycles = sorted({row["cycles"] for row in r["rounds"]})
    steps = r["rounds"][-1]["steps"]
    of = f"median of {rounds} rounds"
    bs = f"{med['base'] * 1e6:.1f} us"
    raw = {key: statistics.median(row[key] for row in r["rounds"]) for key in med if key in r["rounds"][0]}

    def add(name, key, target=""):
        table.add(name, f"{raw[key] * 1e6:.1f} us", bs, med[key], target)

    add(f"ltdm run loop ({steps} steps, incl. setup), {of}", "per_step", "target <= 3")
    add(f"ltdm run loop, marginal per step (trials 2..{iterations}), {of}", "marginal", "target <= 3")
    add(
        f"ltdm run loop, trial cycle per step ({of}, each of {'/'.join(map(str, cycles))} cycles)",
        "cycle",
        "target <= 3",
    )
    period = f"{arm.CONTROL_PERIOD * 1e3:.0f} ms"
    table.add(
        f"ltdm run loop, trial cycle: real-time factor, {of}",
        f"{med['rtf']:.1f} x",
        period,
        1.0 / med["rtf"],
        "(cost ratio) target >= 25 x",
    )
    # The same loop without its compiled segments: every step the Python way.
    add(f"ltdm run --step-by-step, trial cycle per step, {of}", "slow_cycle")
    return med["log"]


def whole_run(table: Table, tmp: Path, iterations: int) -> Path:
    """A whole ``ltdm run`` of run.yaml (60 s trials, set-up included): its real-time factor; its log."""
    wall, sim, res = bench_loop.whole_run(tmp / "whole", iterations)
    table.add(
        f"ltdm run of run.yaml, {iterations} x 60 s incl. set-up: real-time factor",
        f"{sim / wall:.1f} x",
        f"{sim:.0f} s sim",
        wall / sim,
        "(cost ratio) target >= 25 x",
    )
    return res.log_path


# -- driver link ---------------------------------------------------------------------------------


def codec(table: Table, seconds: float) -> None:
    import bench_link

    for name, (ro, rb) in bench_link.codec_rates(seconds).items():
        # ratio as cost: >1 means the codec is that many times slower than bare struct
        label = f"codec {name.upper()} encode+decode"
        table.add(label, f"{ro:,.0f} /s", f"{rb:,.0f} /s", rb / ro, "(cost ratio)")


def udp_echo_rtt(n: int, size: int) -> np.ndarray:
    """Round trips (s) of ``size``-byte datagrams to a bare echo thread on loopback, paced at 1 kHz."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    srv.bind(("127.0.0.1", 0))
    cli = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cli.settimeout(2.0)
    srv.settimeout(0.2)
    stop = threading.Event()

    def echo():
        while not stop.is_set():
            try:
                data, addr = srv.recvfrom(2048)
            except TimeoutError:
                continue
            srv.sendto(data, addr)

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    payload = bytes(size)
    out = []
    try:
        for _ in range(n):
            t0 = time.perf_counter()
            cli.sendto(payload, srv.getsockname())
            cli.recvfrom(2048)
            out.append(time.perf_counter() - t0)
            time.sleep(max(0.0, 1e-3 - (time.perf_counter() - t0)))
    finally:
        stop.set()
        th.join(2.0)
        cli.close()
        srv.close()
    return np.array(out)


def link(table: Table, seconds: float) -> None:
    import bench_link

    from ltdm_msgs_py import wire

    fb_size = len(
        wire.Feedback(
            1, 2, 3, 4, 5, 6, 7, *[np.zeros(n) for n in (15, 15, 15, 7, 7)], np.zeros(15, np.uint16)
        ).encode()
    )
    bare = udp_echo_rtt(int(seconds * 1000), fb_size)
    s = bench_link.bench_rtt(1000.0, seconds)
    rtt = np.asarray(s["rtt"])
    for p in (50, 99):
        ours, b = np.percentile(rtt, p), np.percentile(bare, p)
        table.add(f"link round trip p{p} @1 kHz", f"{ours * 1e6:.0f} us", f"{b * 1e6:.0f} us", ours / b)
    print(
        f"    link @1 kHz: lost {s['lost']}, late {s['late']}, commands missing {s['missing_commands']}, "
        f"rtt max {rtt.max() * 1e3:.2f} ms over {rtt.size} samples (the hub emulator answers on its own "
        "1 kHz tick, so about one period is its floor; the bare echo answers at once)",
        flush=True,
    )


# -- analyze ------------------------------------------------------------------------------------


def analyze_rate(table: Table, log: Path) -> None:
    from ltdm_control.analysis import analyze
    from mcap.reader import make_reader

    def bare():
        with open(log, "rb") as f:
            return sum(1 for _ in make_reader(f).iter_messages())

    t_bare, n_bare = float("inf"), 0
    t_ours, n_ours = float("inf"), 0
    for _ in range(3):
        t0 = time.perf_counter()
        n_bare = bare()
        t_bare = min(t_bare, time.perf_counter() - t0)
        t0 = time.perf_counter()
        rep = analyze(log)
        t_ours = min(t_ours, time.perf_counter() - t0)
        n_ours = rep.runs[0].log.message_count
    r_ours, r_bare = n_ours / t_ours, n_bare / t_bare
    table.add(
        f"ltdm analyze ({n_ours} messages, in process)", f"{r_ours:,.0f} msg/s", f"{r_bare:,.0f} msg/s",
        r_bare / r_ours, "(cost ratio)",
    )  # fmt: skip


def analyze_fresh(log: Path) -> dict:
    """``analyze(log)`` in a fresh process: ``s`` (wall of the call), ``rss`` (peak, bytes),
    ``n`` (messages), ``k`` (trials)."""
    import json
    import subprocess

    code = (
        "import json, resource, sys, time\n"
        "from ltdm_control.analysis import analyze\n"
        "t0 = time.perf_counter(); rep = analyze(sys.argv[1]); dt = time.perf_counter() - t0\n"
        "run = rep.runs[0]\n"
        "print(json.dumps({'s': dt, 'rss': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,\n"
        "                  'n': run.log.message_count, 'k': len(run.metrics)}))\n"
    )
    cmd = [sys.executable, "-P", "-c", code, str(log)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def analyze_extrapolated(table: Table, logs: dict[int, Path], repeats: int, trials: int = 100) -> None:
    """``analyze`` of a ``trials`` x 60 s log, fitted on two real logs of 60 s trials.

    ``logs`` maps a trial count to a log of that many 60 s trials (two sizes). Each is analysed
    in a fresh process (best of ``repeats``); the fit is a fixed cost plus a cost per trial,
    through the two points, extrapolated to ``trials`` trials (peak memory the same way).
    """
    (k1, log1), (k2, log2) = sorted(logs.items())
    pts = {}
    for k, log in ((k1, log1), (k2, log2)):
        runs = [analyze_fresh(log) for _ in range(repeats)]
        best = min(runs, key=lambda r: r["s"])
        if best["k"] != k:
            raise RuntimeError(f"{log}: analyze found {best['k']} trials, expected {k}")
        pts[k] = {**best, "rss": min(r["rss"] for r in runs), "size": log.stat().st_size}
    per_trial = (pts[k2]["s"] - pts[k1]["s"]) / (k2 - k1)
    fixed = pts[k1]["s"] - k1 * per_trial
    total = fixed + trials * per_trial
    rss_per = (pts[k2]["rss"] - pts[k1]["rss"]) / (k2 - k1)
    rss = pts[k1]["rss"] + (trials - k1) * rss_per
    table.add(
        f"ltdm analyze, {trials} x 60 s log, extrapolated from {k1} and {k2} x 60 s",
        f"{total:.1f} s", "60 s", total / 60.0, "<= 1 (<= 60 s)",
    )  # fmt: skip
    for k, pt in pts.items():
        print(
            f"    {k} x 60 s: {pt['n']:,} messages, {pt['size'] / 1e6:.0f} MB: analyze {pt['s']:.2f} s "
            f"({pt['n'] / pt['s']:,.0f} msg/s), peak RSS {pt['rss'] / 1e6:,.0f} MB "
            f"(fresh process, best of {repeats})",
            flush=True,
        )
    print(
        f"    fit through the two: {fixed:.2f} s fixed + {per_trial:.2f} s per 60 s trial -> {trials} trials "
        f"{total:.1f} s; peak RSS fitted the same way ~{rss / 1e6:,.0f} MB (--big-log: a real one)",
        flush=True,
    )


def analyze_big(table: Table, log: Path) -> None:
    """Wall time and peak memory of ``analyze`` on a real (e.g. 100 x 60 s) log, in a fresh process."""
    r = analyze_fresh(log)
    size = log.stat().st_size
    table.add(
        f"ltdm analyze of {log.name}: {r['k']} trials, {r['n']:.2e} messages, {size / 1e9:.1f} GB",
        f"{r['s']:.1f} s, peak RSS {r['rss'] / 1e6:,.0f} MB", "60 s", r["s"] / 60.0,
        "<= 1 for 100 x 60 s",
    )  # fmt: skip


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--quick",
        action="store_true",
        help="fewer steps and shorter runs (1 min 19 s against the full run's 2 min 20 s, measured "
        "on the 2-core VM at load average 1.1-2.0; a busier machine takes longer)",
    )
    p.add_argument("--profile", action="store_true", help="profile one ltdm run loop (top 10 cumulative)")
    p.add_argument(
        "--big-log",
        type=Path,
        help="also time `ltdm analyze` on this log (e.g. runs/study-ideal/compare/ddilc.mcap, 100 x 60 s)",
    )
    ns = p.parse_args(argv)
    # Before anything starts rclpy: DDS on loopback, a domain of this run's own (children inherit).
    ros_line = bench_ros.ros_env()
    n = 1000 if ns.quick else 4000
    seconds = 0.3 if ns.quick else 1.0
    link_s = 2.0 if ns.quick else 10.0
    duration = 1.0 if ns.quick else 2.0
    print(
        f"python {sys.version.split()[0]}, numpy {np.__version__}, mujoco {mujoco.__version__}; "
        f"{'quick' if ns.quick else 'full'} run",
        flush=True,
    )
    print(
        ros_line or "ROS: ROS_AUTOMATIC_DISCOVERY_RANGE is not LOCALHOST: the ROS rows will be skipped",
        flush=True,
    )
    table = Table()
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        step_costs(table, n, tmp, 4 if ns.quick else 8)
        log = loop_cost(table, tmp, duration, 4, 3 if ns.quick else 5)
        k_whole = 2 if ns.quick else 3
        whole_log = whole_run(table, tmp, k_whole)
        codec(table, seconds)
        link(table, link_s)
        analyze_rate(table, log)
        # A second log of 60 s trials (one), for the fit of analyze's fixed and per-trial costs.
        one_log = bench_loop.whole_run(tmp / "whole1", 1)[2].log_path
        # best of 3 each (one try each swung the quick fit by 50 % on a shared VM): ~0.5 s a try
        analyze_extrapolated(table, {1: one_log, k_whole: whole_log}, 3)
        if ns.big_log is not None:
            analyze_big(table, ns.big_log)
        if ns.profile:
            print(bench_loop.profile_loop(tmp / "prof", 10, duration, 2))
        if ros_line is None:
            print("ROS lock-step: skipped (ROS_AUTOMATIC_DISCOVERY_RANGE is set, not to LOCALHOST)")
        else:
            ros_lockstep(table, 1.0 if ns.quick else 3.0, tmp)


def ros_lockstep(table: Table, seconds: float, tmp: Path) -> None:
    """ROS lock-step loop periods/s vs the bare rclpy ping-pong on the same executor (bench_ros.py)."""
    for kind in ("events", "single"):
        r2 = bench_ros.measure_processes(kind, seconds, tmp)
        base2 = max(r2["ping_pong"])
        bs2 = f"{base2:,.0f} /s"
        table.add(f"ROS [{kind}] 2 processes: bare ping-pong (2 pub, 2 take)", bs2, bs2, 1.0, "(baseline)")
        table.add(
            f"ROS [{kind}] 2 processes: lock-step loop, sim_node + controller_node (as launched)",
            f"{r2['lockstep'][0]:,.0f} /s", bs2, r2["ratios"][0], ">= 1000 /s and <= 2x",
        )  # fmt: skip
        r = bench_ros.measure(kind, seconds, tmp)
        base = max(r["ping_pong"], r["ping_pong_after"])
        bs = f"{base:,.0f} /s"
        table.add(f"ROS [{kind}] bare ping-pong (2 pub, 2 take)", bs, bs, 1.0, "(baseline)")
        table.add(
            f"ROS [{kind}] skeleton, rclpy message objects (7 pub, 5 take)", f"{r['skeleton']:,.0f} /s", bs,
            base / r["skeleton"], "(period ratio)",
        )  # fmt: skip
        same = max(r["same_messages"], r["same_messages_after"])
        ss = f"{same:,.0f} /s"
        table.add(
            f"ROS [{kind}] same-message ping-pong, CDR bytes as the nodes (8 pub, 3 take)", ss, bs,
            base / same, "(period ratio)",
        )  # fmt: skip
        table.add(
            f"ROS [{kind}] lock-step loop, ltdm up sim (7 pub, 5 take)", f"{r['lockstep']:,.0f} /s", bs,
            base / r["lockstep"], ">= 1000 /s and <= 2x",
        )  # fmt: skip
        table.add(
            f"ROS [{kind}] lock-step loop vs the same-message ping-pong", f"{r['lockstep']:,.0f} /s", ss,
            same / r["lockstep"], "(the fair 2x)",
        )  # fmt: skip


if __name__ == "__main__":
    main()
