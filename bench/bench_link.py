"""Benchmark of the hub link: codec throughput and command -> feedback round trip on loopback.

Usage: python bench/bench_link.py [--seconds 10] [--rates 250,500,1000]

Prints (no absolute pass/fail; ratios are to a baseline measured in the same run):
* codec: encode+decode per second of COMMAND and FEEDBACK, and the ratio to a
  bare ``struct.pack``/``unpack`` of the same bytes (the floor any codec pays);
* round trip (s) p50 / p99 / max at each rate, with the hub emulator on the real
  ArmPlant, and the highest rate held without loss (no lost feedback and every
  command arrived);
* answer delay at each rate, as fractions of the hub's period: an in-process controller
  (``ltdm_sim.hub_emulator.AnswerProbe``) answers each state, and the hub's logs say how long
  after each feedback left its answer arrived (p50, p99, and the share answered within one
  period, i.e. in time for the hub's next cycle).

The 60 s clean-run test: ``LTDM_LONG_RUN=60 pytest tests/test_driver_link.py -k clean``.
"""

from __future__ import annotations

import argparse
import struct
import time

import numpy as np

from ltdm_msgs_py import arm, wire

_CRC = struct.Struct("<I")


def _rate(fn, seconds=1.0) -> float:
    n, t0 = 0, time.perf_counter()
    while True:
        for _ in range(500):
            fn()
        n += 500
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n / dt


def codec_rates(seconds: float = 1.0) -> dict[str, tuple[float, float]]:
    """Encode+decode per second of each packet kind, and of bare struct pack/unpack of the same bytes.

    Returns {"command": (ours, bare), "feedback": (ours, bare)} (1/s); the bare baseline does no
    CRC or validation.
    """
    cmd = wire.Command(1, 2, 3, wire.FLAG_ENABLE, np.linspace(2, 50, 15))
    fb = wire.Feedback(
        1, 2, 3, 4, 5, 6, 7, *[np.linspace(0, 1, n) for n in (15, 15, 15, 7, 7)], np.zeros(15, np.uint16)
    )
    out = {}
    for name, pkt in (("command", cmd), ("feedback", fb)):
        data = pkt.encode()
        body_fmt = struct.Struct("<4sBBHII" + type(pkt)._PAYLOAD.format[1:])
        fields = body_fmt.unpack(data[:-4])

        def baseline(fields=fields, body_fmt=body_fmt, data=data):
            body_fmt.pack(*fields) + _CRC.pack(0)
            body_fmt.unpack_from(data, 0)

        def codec(pkt=pkt):
            wire.decode(pkt.encode())

        out[name] = (_rate(codec, seconds), _rate(baseline, seconds))
    return out


def bench_codec() -> None:
    for name, (ours, base) in codec_rates().items():
        print(
            f"codec {name:8s}: {ours:10.0f} encode+decode/s, bare struct {base:10.0f}/s, "
            f"ratio {ours / base:.2f}"
        )


def _hub_and_driver(rate: float):
    """An emulated hub on the real plant and a driver core for it at ``rate`` Hz (not started)."""
    from ltdm_driver.core import DriverConfig, DriverCore
    from ltdm_driver.safety import SafetyConfig
    from ltdm_sim.hub_emulator import HubConfig, HubEmulator

    hub = HubEmulator(None, HubConfig(rate_hz=rate)).start()
    config = DriverConfig(
        hub_port=hub.address[1],
        rate_hz=rate,
        late_after_s=max(0.005, 2.5 / rate),
        safety=SafetyConfig(late_limit=10**6, feedback_timeout_s=1.0),
    )
    return hub, DriverCore(config)


def bench_rtt(rate: float, seconds: float) -> dict:
    from ltdm_driver.safety import State

    hub, core = _hub_and_driver(rate)
    core.start()
    try:
        deadline = time.monotonic() + 10
        while core.state is not State.CONNECTED and time.monotonic() < deadline:
            time.sleep(0.01)
        core.enable(True)
        start = core.stats()
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            core.submit_command(np.array(arm.MIN_TENSION) + 3.0)
            time.sleep(0.002)
        s = core.stats()
    finally:
        core.close()
        hub.stop()
    rtt = core.link.latencies()
    sent = s["tx_commands"]
    s["missing_commands"] = max(0, sent - hub.counters.commands_accepted - 2)
    s["lost_window"] = s["lost"] - start["lost"]
    s["rtt"] = rtt
    return s


def bench_answer(rate: float, seconds: float) -> np.ndarray:
    """Answer delays (s), shape (n,), of an in-process controller at ``rate`` Hz."""
    from ltdm_driver.safety import State
    from ltdm_sim.hub_emulator import AnswerProbe

    hub, core = _hub_and_driver(rate)
    probe = AnswerProbe(1.0 / rate)
    core.controller = probe
    core.start()
    try:
        deadline = time.monotonic() + 10
        while core.state is not State.CONNECTED and time.monotonic() < deadline:
            time.sleep(0.01)
        while core.latest is None and time.monotonic() < deadline:
            time.sleep(0.01)
        ok, why = core.enable(True)
        if not ok:
            raise SystemExit(f"bench_answer: the driver did not enable: {why}")
        since = time.monotonic() + 0.2
        time.sleep(seconds + 0.2)
    finally:
        core.close()
        hub.stop()
    return probe.delays(hub, since)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=10.0, help="duration of each round-trip run (s)")
    p.add_argument("--rates", default="250,500,1000", help="command rates to try (Hz, <= 1000)")
    ns = p.parse_args()
    bench_codec()
    best = None
    for rate in sorted(float(r) for r in ns.rates.split(",")):
        s = bench_rtt(rate, ns.seconds)
        rtt = s["rtt"]
        ok = s["lost"] == 0 and s["missing_commands"] == 0 and s["rx_corrupt"] == 0
        print(
            f"rate {rate:6.0f} Hz: rtt p50 {np.percentile(rtt, 50) * 1e3:.3f} ms, "
            f"p99 {np.percentile(rtt, 99) * 1e3:.3f} ms, max {rtt.max() * 1e3:.3f} ms "
            f"(last {rtt.size} samples); jitter {s['jitter'] * 1e3:.3f} ms; lost {s['lost']}, "
            f"late {s['late']}, commands missing {s['missing_commands']}, success {s['success_rate']:.4f}"
            f" -> {'no loss' if ok else 'LOSS'}"
        )
        if ok:
            best = rate
    print(f"highest rate held without loss: {best if best else 'none'} Hz")
    for rate in sorted(float(r) for r in ns.rates.split(",")):
        d = bench_answer(rate, ns.seconds) * rate
        print(
            f"rate {rate:6.0f} Hz: answer delay p50 {np.percentile(d, 50):.2f}, "
            f"p99 {np.percentile(d, 99):.2f} periods; answered within one period "
            f"{np.mean(d < 1.0) * 100:.1f} % ({d.size} feedbacks)"
        )


if __name__ == "__main__":
    main()
