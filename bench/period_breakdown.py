"""Where a period of the two-process lock-step loop goes (issue 8's ROS target, taken apart).

    .venv/bin/python -P bench/period_breakdown.py [--rounds 2] [--seconds 3]

Runs ``bench_ros.two_process_lockstep`` (sim_node and controller_node as two processes, the
node mains on ``sim.yaml``, a DDILC trial running) with both children traced, between two bare
ping-pongs (``bench_ros.two_process_ping_pong``), and prints the period's chain:

* **sim**: the command's decode (``RawDecoder.decode`` entry, the callback's first call) ->
  ``SimCore.on_command`` (the plant's period) -> its measurement's fill -> the publish call
  of ``/ltdm/measurement``;
* **hop sim -> controller**: from that publish's start to the controller's decode entry
  (DDS, the wake-up, the executor);
* **controller**: the measurement's decode -> ``ControllerCore.add`` (assembly, session,
  DDILC, Hill muscles, recording) -> the command's fill -> its publish call;
* **hop controller -> sim**: from that publish's start to the sim's next decode entry.

The marks are ``time.monotonic_ns()`` (CLOCK_MONOTONIC, one clock for both processes) taken by
wrappers the traced child puts on those functions before the node main starts (~1 us each;
the loop runs ~1-2 % slower traced). Only periods whose marks come in the chain's order are
used (the count is printed). The two hops together are one round trip, what the ping-pong
measures; a lock-step period within 2x the ping-pong's leaves the two callbacks together one
ping-pong round trip at most. For reading the inflation, the same ``on_command`` and ``add``
calls without ROS in one process (``bench_ros.ros_free``) run in every round too.

Not a test and no pass/fail; DDS stays on loopback as in ``bench_ros.py`` (its ``ros_env``).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_ros  # noqa: E402

#: Mark codes: the sim's (0-5) and the controller's (10-15), in the chain's order.
S_IN, S_STEP0, S_STEP1, S_PUB0, S_PUB1 = 0, 1, 2, 3, 4
C_IN, C_ADD0, C_ADD1, C_PUB0, C_PUB1 = 10, 11, 12, 13, 14
_CHAIN = (S_IN, S_STEP0, S_STEP1, S_PUB0, S_PUB1, C_IN, C_ADD0, C_ADD1, C_PUB0, C_PUB1)

#: The rows of the two callbacks up to their publishes (label prefixes).
_CALLBACK_ROWS = ("sim: ", "controller: ")

#: Rows: (label, from mark, to mark); "next" is the next period's S_IN.
SEGMENTS = (
    ("sim: command decode", S_IN, S_STEP0),
    ("sim: SimCore.on_command", S_STEP0, S_STEP1),
    ("sim: measurement fill", S_STEP1, S_PUB0),
    ("hop sim -> controller", S_PUB0, C_IN),
    ("  of which the sim's publish call", S_PUB0, S_PUB1),
    ("controller: measurement decode", C_IN, C_ADD0),
    ("controller: ControllerCore.add", C_ADD0, C_ADD1),
    ("controller: command fill", C_ADD1, C_PUB0),
    ("hop controller -> sim", C_PUB0, "next"),
    ("  of which the controller's publish call", C_PUB0, C_PUB1),
)


# --------------------------------------------------------------------------------- traced child
def _traced(module: str, argv: list[str]) -> None:
    """``period_breakdown.py --traced MODULE ARGS...``: MODULE's main with the marks on; they go
    to ``$LTDM_BREAKDOWN_DIR/<sim|controller>.npy`` ((n, 2) int64: code, ns) when it returns."""
    import importlib

    from rclpy.publisher import Publisher

    from ltdm_msgs_py import convert, topics

    marks: list[tuple[int, int]] = []
    mark, now = marks.append, time.monotonic_ns
    sim = module == "ltdm_sim.sim_node"
    if sim:
        from ltdm_sim.sim_node import SimCore as core_cls

        step_name, published = "on_command", topics.MEASUREMENT.name
        decoded = "std_msgs/msg/Float64MultiArray"
        codes = (S_IN, S_STEP0, S_STEP1, S_PUB0, S_PUB1)
    else:
        from ltdm_control.controller_node import ControllerCore as core_cls

        step_name, published = "add", topics.TENSION_COMMAND.name
        decoded = "sensor_msgs/msg/JointState"
        codes = (C_IN, C_ADD0, C_ADD1, C_PUB0, C_PUB1)
    c_in, c_step0, c_step1, c_pub0, c_pub1 = codes

    decode = convert.RawDecoder.decode

    def traced_decode(self, data):
        if self.typename == decoded:
            mark((c_in, now()))
        return decode(self, data)

    step = getattr(core_cls, step_name)

    def traced_step(self, *args, **kwargs):
        mark((c_step0, now()))
        out = step(self, *args, **kwargs)
        mark((c_step1, now()))
        return out

    publish = Publisher.publish
    watched: dict[int, bool] = {}

    def traced_publish(self, msg):
        key = id(self)
        hit = watched.get(key)
        if hit is None:
            hit = watched[key] = self.topic_name == published
        if not hit:
            return publish(self, msg)
        mark((c_pub0, now()))
        publish(self, msg)
        mark((c_pub1, now()))

    convert.RawDecoder.decode = traced_decode
    setattr(core_cls, step_name, traced_step)
    Publisher.publish = traced_publish
    sys.argv = [module, *argv]
    try:  # the imported module's main (run as __main__, its classes would be new, unpatched ones)
        importlib.import_module(module).main()
    finally:
        out = Path(os.environ["LTDM_BREAKDOWN_DIR"]) / ("sim.npy" if sim else "controller.npy")
        np.save(out, np.array(marks, dtype=np.int64).reshape(-1, 2))


# --------------------------------------------------------------------------------------- analysis
def chains(marks: np.ndarray, t0_ns: int, t1_ns: int) -> dict[str, np.ndarray]:
    """Per-period durations (us) of :data:`SEGMENTS` and ``period`` from both processes' marks
    ((n, 2): code, ns), periods starting in [t0_ns, t1_ns) whose marks are in the chain's order."""
    order = np.argsort(marks[:, 1], kind="stable")
    codes, ts = marks[order, 0], marks[order, 1]
    starts = np.flatnonzero(codes == S_IN)
    rows: dict[str, list[float]] = {label: [] for label, _, _ in SEGMENTS}
    rows["period"] = []
    for a, b in zip(starts[:-1], starts[1:]):  # noqa: B905 - consecutive starts
        if not t0_ns <= ts[a] < t1_ns:
            continue
        seen: dict[int, int] = {}
        for c, t in zip(codes[a:b].tolist(), ts[a:b].tolist()):  # noqa: B905 - same slice
            seen.setdefault(c, t)
        if any(c not in seen for c in _CHAIN):
            continue
        at = [seen[c] for c in (S_IN, S_STEP0, S_STEP1, S_PUB0, C_IN, C_ADD0, C_ADD1, C_PUB0)]
        if at != sorted(at) or seen[C_PUB0] > ts[b]:
            continue
        seen["next"] = int(ts[b])
        for label, x, y in SEGMENTS:
            rows[label].append((seen[y] - seen[x]) / 1e3)
        rows["period"].append((ts[b] - ts[a]) / 1e3)
    return {k: np.asarray(v) for k, v in rows.items()}


def one_round(seconds: float, tmp: Path, r: int) -> dict:
    trace = tmp / f"trace{r}"
    trace.mkdir()
    os.environ["LTDM_BREAKDOWN_DIR"] = str(trace)
    here = str(Path(__file__).resolve())
    ping0 = bench_ros.two_process_ping_pong("events", seconds)
    rate = bench_ros.two_process_lockstep(
        "events", seconds, str(tmp / f"logs{r}"), child=lambda module: [here, "--traced", module]
    )
    t1 = time.monotonic_ns()
    ping1 = bench_ros.two_process_ping_pong("events", seconds)
    free = bench_ros.ros_free(int(2000 * seconds), str(tmp / f"free{r}"))
    marks = np.concatenate([np.load(trace / "sim.npy"), np.load(trace / "controller.npy")])
    # the counting window ended just before two_process_lockstep returned (the nodes' stop after)
    rows = chains(marks, t1 - int((seconds + 0.5) * 1e9), t1 - int(0.1 * 1e9))
    return {"rate": rate, "ping": max(ping0, ping1), "free": free, "rows": rows}


def report(res: dict) -> list[str]:
    rows, ping_us = res["rows"], 1e6 / res["ping"]
    n = len(rows["period"])
    if n == 0:
        return ["no period with its marks in order in the window"]
    period = float(np.median(rows["period"]))
    lines = [
        f"lock-step {res['rate']:,.0f} /s (traced), ping-pong {res['ping']:,.0f} /s = {ping_us:.0f} us a "
        f"round trip: ratio {res['ping'] / res['rate']:.2f}x; {n} periods in order, median {period:.0f} us",
        f"{'segment':42s} {'median':>8s} {'p90':>8s}  (us)",
    ]
    for label, _, _ in SEGMENTS:
        v = rows[label]
        lines.append(f"{label:42s} {np.median(v):8.1f} {np.percentile(v, 90):8.1f}")
    hops = float(np.median(rows["hop sim -> controller"] + rows["hop controller -> sim"]))
    calls = float(np.median(sum(rows[label] for label, _, _ in SEGMENTS if label.startswith(_CALLBACK_ROWS))))
    lines += [
        f"the two hops: {hops:.0f} us (the ping-pong's round trip: {ping_us:.0f} us)",
        f"the two callbacks to their publishes: {calls:.0f} us; within 2x needs at most {ping_us:.0f} us",
        f"the same on_command + add without ROS, one process: {1e6 / res['free']:.0f} us a period",
    ]
    return lines


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--traced"]:
        return _traced(argv[1], argv[2:])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--seconds", type=float, default=3.0, help="counting window of each row (s)")
    ns = p.parse_args(argv)
    env_line = bench_ros.ros_env()  # before anything starts rclpy
    if env_line is None:
        raise SystemExit("DDS stays on loopback here: unset ROS_AUTOMATIC_DISCOVERY_RANGE or set LOCALHOST")
    print(env_line, flush=True)
    with tempfile.TemporaryDirectory() as tmp_s:
        for r in range(ns.rounds):
            print(f"-- round {r + 1}", flush=True)
            for line in report(one_round(ns.seconds, Path(tmp_s), r)):
                print(line, flush=True)


if __name__ == "__main__":
    sys.exit(main())
