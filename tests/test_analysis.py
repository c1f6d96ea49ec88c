"""Replay analysis: metrics against values known by construction, tables, comparison, PNG plots."""

import numpy as np
import pytest
from ltdm_control.analysis import analyze, ee_error_mm
from ltdm_control.recording import Recorder

from ltdm_control import ControlError
from ltdm_msgs_py import arm

STEPS = 400
OFFSETS_MM = np.linspace(-3.0, 4.0, arm.N_MUSCLES)  # muscle-length error per muscle in trial 0 (mm)
U = np.array([2.0, -1.0, 2.0]) / 3.0  # unit direction of the end-effector error


def _amplitude(k, scale):
    return scale * 10.0 / (k + 1)  # mm, falls over iterations


def _write(path, scale, iters=4, nan_steps=(), lost=(), controller=None, control_params=None):
    """Trial k: error magnitude a_k (1 + 0.5 sin(2 pi t)) mm along U; muscle error OFFSETS/(k+1).

    ``nan_steps``: steps of every trial whose hand sample is lost; ``lost``: trials without one.
    """
    t = np.arange(STEPS) * arm.CONTROL_PERIOD
    meta = {"controller": controller or f"ctl{scale}"}
    if control_params is not None:
        meta["control_params"] = control_params
    with Recorder(path, metadata=meta) as rec:
        for k in range(iters):
            rec.begin_iteration(k, 100.0 * k)
            d = _amplitude(k, scale) * (1.0 + 0.5 * np.sin(2 * np.pi * t))
            for i in range(STEPS):
                desired = np.array([0.3 * np.sin(t[i]), 0.1, -0.5 + 0.15 * np.cos(t[i])])
                ee = desired + U * d[i] / 1000.0
                if i in nan_steps or k in lost:
                    ee = np.full(3, np.nan)  # a lost marker
                ld = np.full(15, 0.3) + 0.01 * np.sin(t[i] + np.arange(15))
                rec.write_step(
                    100.0 * k + t[i],
                    q=np.zeros(7),
                    dq=np.zeros(7),
                    length=ld + OFFSETS_MM / 1000.0 / (k + 1),
                    velocity=np.zeros(15),
                    tension=np.full(15, 5.0),
                    length_desired=ld,
                    command=np.full(15, 5.0),
                    activation=np.full(15, 0.1),
                    ee=ee,
                    ee_desired=desired,
                )
            rec.end_iteration(k, 100.0 * k + STEPS * arm.CONTROL_PERIOD)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("ana")
    a, b = d / "a.mcap", d / "b.mcap"
    _write(a, 1.0, nan_steps=(5, 6, 7))
    _write(b, 2.0)
    return a, b


def test_metrics_match_construction(runs):
    report = analyze(runs[0])
    run = report.runs[0]
    assert run.name == "ctl1.0" and [m.k for m in run.metrics] == [0, 1, 2, 3]
    t = np.arange(STEPS) * arm.CONTROL_PERIOD
    keep = np.ones(STEPS, bool)
    keep[[5, 6, 7]] = False
    for m in run.metrics:
        d = (_amplitude(m.k, 1.0) * (1.0 + 0.5 * np.sin(2 * np.pi * t)))[keep]
        assert m.samples == STEPS - 3
        assert m.mean_mm == pytest.approx(d.mean(), rel=1e-9)
        assert m.rms_mm == pytest.approx(np.sqrt(np.mean(d**2)), rel=1e-9)
        assert m.max_mm == pytest.approx(d.max(), rel=1e-9)
        assert m.mse_mm2 == pytest.approx(np.mean(d**2), rel=1e-9)
        assert m.mean_pct == pytest.approx(100 * d.mean() / 982.0, rel=1e-9)
        np.testing.assert_allclose(m.muscle_rms_mm, np.abs(OFFSETS_MM) / (m.k + 1), rtol=1e-6)
        np.testing.assert_allclose(m.muscle_max_mm, np.abs(OFFSETS_MM) / (m.k + 1), rtol=1e-6)
        assert m.muscle_mse_mm2 == pytest.approx(np.mean(OFFSETS_MM**2) / (m.k + 1) ** 2, rel=1e-6)
        assert not m.muscle_rms_mm.flags.writeable


def test_table_and_comparison(runs):
    report = analyze(list(runs))
    text = report.table()
    assert "== ctl1.0" in text and "== ctl2.0" in text and "== comparison" in text
    last_a, last_b = report.runs[0].final, report.runs[1].final
    t = np.arange(STEPS) * arm.CONTROL_PERIOD
    assert last_b.mean_mm == pytest.approx(
        np.mean(_amplitude(3, 2.0) * (1 + 0.5 * np.sin(2 * np.pi * t))), rel=1e-9
    )
    assert last_b.samples == STEPS
    comp = text.split("== comparison")[1]
    assert f"{last_a.mean_mm:9.3f}" in comp and f"{last_b.mean_mm:9.3f}" in comp
    first = report.runs[0].metrics[0].mean_mm
    assert f"{first:.3f} -> {last_a.mean_mm:.3f} mm" in text


def test_plots_are_real_pngs(runs, tmp_path):
    import matplotlib.image as mpimg

    paths = analyze(list(runs)).plots(tmp_path / "figs")
    assert sorted(p.name for p in paths) == [
        "error_iterations.png",
        "error_time.png",
        "muscle_errors.png",
        "path3d.png",
    ]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = mpimg.imread(p)
        assert img.shape[0] > 200 and img.shape[1] > 300
        assert img[..., :3].std() > 0.01  # not a blank canvas


def test_errors():
    with pytest.raises(ControlError, match="no logs"):
        analyze([])
    with pytest.raises(ControlError, match=r"\(N, 3\)"):
        ee_error_mm(np.zeros((4, 3)), np.zeros((4, 2)))


def test_streamed_analysis_keeps_first_and_last_trial_and_all_metrics(runs):
    from ltdm_control.analysis import analyze_log
    from ltdm_control.logread import read_log

    streamed = analyze(runs[1]).runs[0]
    in_memory = analyze_log(read_log(runs[1]))
    assert [tr.k for tr in streamed.log.trials] == [0, 3]
    assert streamed.log.iterations == [(k, True) for k in range(4)]
    assert [m.mean_mm for m in streamed.metrics] == [m.mean_mm for m in in_memory.metrics]


def test_runs_of_one_controller_are_labelled_by_file(tmp_path):
    a, b = tmp_path / "load00pct.mcap", tmp_path / "load10pct.mcap"
    _write(a, 1.0, iters=1)
    _write(b, 1.0, iters=1)
    assert [r.name for r in analyze([a, b]).runs] == ["load00pct", "load10pct"]
    assert [r.name for r in analyze([a, b], names=["x", "x"]).runs] == ["x", "x (2)"]


def test_comparison_shows_whole_run_names(runs):
    """Names longer than 24 characters are not cut (two replays at one load looked the same)."""
    names = ["replay2-load10pct-20261221-101500", "replay2-load10pct-20261221-101501"]
    comp = analyze(list(runs), names=names).table().split("== comparison")[1]
    rows = comp.splitlines()[2:]
    assert [r.split()[0] for r in rows] == names
    assert len({len(r) for r in comp.splitlines()[1:]}) == 1  # the header and rows aligned


def test_a_last_trial_without_hand_samples_leaves_the_trend_on_the_last_with_samples(tmp_path):
    path = tmp_path / "lost.mcap"
    _write(path, 1.0, iters=4, lost=(0, 3))  # the first and the last trial: hand sensor lost
    run = analyze(path).runs[0]
    assert [m.samples for m in run.metrics] == [0, STEPS, STEPS, 0]
    m1, m2 = run.metrics[1].mean_mm, run.metrics[2].mean_mm
    trend = [line for line in analyze(path).table().splitlines() if "mean error" in line]
    assert trend == [
        f"   mean error {m1:.3f} -> {m2:.3f} mm (x{m2 / m1:.3f} over 4 trials; from k=1, the first trial "
        "with hand samples; to k=2, the last trial with hand samples)"
    ]
    path = tmp_path / "lost2.mcap"
    _write(path, 1.0, iters=3, lost=(1, 2))
    (trend,) = [line for line in analyze(path).table().splitlines() if "mean error" in line]
    assert trend == "   mean error: only k=0 has hand samples (3 trials)" and "nan" not in trend


def test_error_iterations_of_one_iteration_shows_both_series_on_whole_k(tmp_path, monkeypatch):
    """One iteration: the max series is a marker (a dashed line of one point is invisible), and
    the k axis has whole ticks (it had -0.04 .. 0.04)."""
    from ltdm_control import plots

    path = tmp_path / "one.mcap"
    _write(path, 1.0, iters=1)
    figs = {}
    save = plots._save

    def keep(fig, p, plt):
        figs[p.name] = [(line.get_label(), line.get_marker()) for line in fig.axes[0].get_lines()]
        if p.name == "error_iterations.png":
            fig.canvas.draw()
            figs["k_ticks"] = list(fig.axes[0].get_xticks())
        return save(fig, p, plt)

    monkeypatch.setattr(plots, "_save", keep)
    analyze(path).plots(tmp_path / "figs")
    lines = dict(figs["error_iterations.png"])
    assert lines["ctl1.0 mean"] not in ("", "None") and lines["ctl1.0 max"] not in ("", "None")
    assert figs["k_ticks"] and all(float(t).is_integer() for t in figs["k_ticks"]), figs["k_ticks"]


def test_improvement_is_the_papers_definition():
    """1 - DDILC / baseline on the mean errors: the paper's margins from its own means (section 5)."""
    from ltdm_control.analysis import improvement_pct

    for ddilc, baseline, paper in [
        (1.8, 4.1, 56.1),  # simulation: CMC, MTIS-FCC, nonlinear PID
        (1.8, 6.8, 73.53),
        (1.8, 8.0, 77.5),
        (5.13, 12.16, 57.8),  # prototype
        (5.13, 16.33, 68.59),
        (5.13, 19.83, 74.13),
    ]:
        assert improvement_pct(ddilc, baseline) == pytest.approx(paper, abs=0.05)  # as it rounds them
    assert improvement_pct(2.0, 1.0) == pytest.approx(-100.0)  # the baseline better: negative
    for bad in [(1.0, 0.0), (np.nan, 1.0), (1.0, np.nan)]:
        assert np.isnan(improvement_pct(*bad))


def test_comparison_has_mse_and_the_margin_of_ddilc(tmp_path):
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    _write(a, 2.0, iters=2, controller="cmc")
    _write(b, 1.0, iters=2, controller="ddilc")
    _write(c, 4.0, iters=2, controller="pid")
    report = analyze([a, b, c])
    assert report.ddilc_reference() is report.runs[1]
    comp = report.table().split("== comparison")[1].splitlines()
    assert "MSE mm2" in comp[1] and "vs DDILC %" in comp[1]
    rows = {r.split()[0]: r.split() for r in comp[2:5]}
    ref = report.runs[1].final
    for run in report.runs:
        m = run.final
        assert rows[run.name][6] == f"{m.mse_mm2:.3f}"
    assert len(rows["ddilc"]) == 7  # DDILC is not compared with itself: its cell is empty
    # the errors scale with 2.0 and 4.0 against 1.0: DDILC 50 % and 75 % below
    assert rows["cmc"][7] == f"{100 * (1 - ref.mean_mm / report.runs[0].final.mean_mm):.1f}" == "50.0"
    assert rows["pid"][7] == "75.0"
    notes = comp[5:]
    assert (
        "   vs DDILC: 100 (1 - mean of ddilc / mean of the run), of the last iterations;"
        f" the DDILC reference is ddilc ({b})"
    ) in notes
    # without a DDILC run: no reference, the column says so
    comp = analyze([a, c]).table().split("== comparison")[1].splitlines()
    assert [r.split()[-1] for r in comp[2:]] == ["-", "-"]


def _reference_metrics(ee, ee_desired, length, length_desired):
    """The metrics' formulas as first written (numpy's nan-functions on fresh arrays)."""
    import warnings

    err = ee_error_mm(ee, ee_desired)
    e = err[np.isfinite(err)]
    if e.size == 0:
        e = np.full(1, np.nan)
    dl = 1000.0 * (np.asarray(length, float) - np.asarray(length_desired, float))
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m_rms = np.sqrt(np.nanmean(dl**2, axis=0)) if len(dl) else np.full(arm.N_MUSCLES, np.nan)
        m_max = np.nanmax(np.abs(dl), axis=0) if len(dl) else np.full(arm.N_MUSCLES, np.nan)
        m_mse = float(np.nanmean(dl**2)) if np.isfinite(dl).any() else float("nan")
    L = 1000.0 * arm.ARM_LENGTH
    hand = (
        e.mean(),
        np.sqrt(np.mean(e**2)),
        e.max(),
        100.0 * e.mean() / L,
        100.0 * e.max() / L,
        np.mean(e**2),
    )
    return [float(x) for x in hand], m_rms, m_max, m_mse


@pytest.mark.parametrize("case", ["plain", "nan_rows", "nan_muscle", "all_nan", "inf", "empty"])
def test_metrics_are_the_nan_functions_bit_for_bit(case):
    """trial_metrics gives exactly (bit for bit) what numpy's nanmean/nanmax give, NaNs or not."""
    from ltdm_control.analysis import trial_metrics
    from ltdm_control.logread import Trial

    rng = np.random.default_rng(7)
    n = 0 if case == "empty" else 5003
    ee, ee_d = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    length, length_d = rng.uniform(0.2, 0.4, (n, 15)), rng.uniform(0.2, 0.4, (n, 15))
    if case == "nan_rows":
        ee[rng.random(n) < 0.1] = np.nan
        length_d[rng.random(n) < 0.2] = np.nan
    elif case == "nan_muscle":
        length[:, 4] = np.nan
        length_d[rng.random((n, 15)) < 0.05] = np.nan
    elif case == "all_nan":
        ee_d[:] = np.nan
        length_d[:] = np.nan
    elif case == "inf":
        length[3, 2] = np.inf
    z = np.zeros((n, 7))
    tr = Trial(0, True, np.arange(n) * 1e-3, z, z, length, z, z, length_d, z, z, ee, ee_d)
    m = trial_metrics(tr)
    hand, m_rms, m_max, m_mse = _reference_metrics(ee, ee_d, length, length_d)
    got = [m.mean_mm, m.rms_mm, m.max_mm, m.mean_pct, m.max_pct, m.mse_mm2]
    assert np.array(got).view(np.uint64).tolist() == np.array(hand).view(np.uint64).tolist()
    assert m.muscle_rms_mm.view(np.uint64).tolist() == m_rms.view(np.uint64).tolist()
    assert m.muscle_max_mm.view(np.uint64).tolist() == m_max.view(np.uint64).tolist()
    assert np.array(m.muscle_mse_mm2).view(np.uint64) == np.array(m_mse).view(np.uint64)
    assert m.samples == int(np.isfinite(ee_error_mm(ee, ee_d)).sum())


def _traj(**values):
    """A log's control_params (as `ltdm run` and the controller node write them) of a sine path."""
    import json

    return json.dumps({"trajectory.kind": "sine", "trajectory.duration": 0.4, "ddilc.kp": 150.0, **values})


def test_ddilc_runs_are_never_compared_with_ddilc(tmp_path):
    """Two DDILC runs gave "-2417.5" against whichever came first: now their cells are empty,
    and a note says the column compares the other controllers with DDILC."""
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    _write(a, 0.05, iters=2, controller="ddilc")
    _write(b, 2.0, iters=2, controller="ddilc")
    report = analyze([a, b])
    assert [r.name for r in report.runs] == ["a", "b"]
    assert report.ddilc_reference() is None and report.ddilc_references() == []
    assert all(report.ddilc_reference(r) is None for r in report.runs)
    comp = report.table().split("== comparison")[1].splitlines()
    assert [len(r.split()) for r in comp[2:4]] == [7, 7]  # no value in the vs DDILC column
    assert len({len(r) for r in comp[1:4]}) == 1  # still aligned
    assert comp[4:] == [
        "   vs DDILC: empty, every run is DDILC (it compares the other controllers with DDILC)"
    ]


def test_with_several_ddilc_logs_the_reference_is_named_and_of_the_same_trajectory(tmp_path):
    """DDILC at two loads and at another trajectory, CMC on the first DDILC's path and on the
    other: each CMC run against the first DDILC run of its trajectory, the files named."""
    paths = {n: tmp_path / f"{n}.mcap" for n in ("d0", "d1", "dfig8", "cmc", "cmc_fig8", "pid")}
    meta = {
        "d0": ("ddilc", 1.0, _traj()),
        "d1": ("ddilc", 0.5, _traj()),
        "dfig8": ("ddilc", 0.25, _traj(**{"trajectory.kind": "file"})),
        "cmc": ("cmc", 2.0, _traj(**{"ddilc.kp": 1.0})),  # other gains: the same trajectory
        "cmc_fig8": ("cmc", 1.0, _traj(**{"trajectory.kind": "file"})),
        "pid": ("pid", 4.0, _traj(**{"trajectory.duration": 0.5})),  # no DDILC run of this one
    }
    for n, (ctl, scale, params) in meta.items():
        _write(paths[n], scale, iters=1, controller=ctl, control_params=params)
    report = analyze(list(paths.values()))
    runs = dict(zip(paths, report.runs, strict=True))
    assert report.ddilc_reference(runs["cmc"]) is runs["d0"]
    assert report.ddilc_reference(runs["cmc_fig8"]) is runs["dfig8"]
    assert report.ddilc_reference(runs["pid"]) is None and report.ddilc_reference(runs["d1"]) is None
    assert report.ddilc_references() == [runs["d0"], runs["dfig8"]]
    comp = report.table().split("== comparison")[1].splitlines()
    rows = {r.split()[0]: r for r in comp[2:8]}
    assert [rows[n].split()[7:] for n in ("d0", "d1", "dfig8")] == [[], [], []]
    assert rows["cmc"].split()[7:] == ["50.0", "[1]"]  # 1 - 1.0 / 2.0
    assert rows["cmc_fig8"].split()[7:] == ["75.0", "[2]"]  # 1 - 0.25 / 1.0
    assert rows["pid"].split()[7:] == ["-"]
    assert len({len(r) for r in comp[1:8]}) == 1
    notes = comp[8:]
    assert f"     [1] d0 ({paths['d0']})" in notes and f"     [2] dfig8 ({paths['dfig8']})" in notes
    assert "   vs DDILC: no DDILC run of the same trajectory for pid" in notes
    assert "   vs DDILC: empty for the DDILC runs (it compares the other controllers with DDILC)" in notes
    assert not any("not recorded" in n for n in notes)
    # one reference among several DDILC logs: the note names its file
    report = analyze([paths["d1"], paths["d0"], paths["cmc"]])
    assert report.ddilc_reference() is report.runs[0]
    comp = report.table().split("== comparison")[1].splitlines()
    assert comp[4].split()[7:] == ["75.0"]  # against d1, the first: 1 - 0.5 / 2.0
    assert comp[5] == (
        "   vs DDILC: 100 (1 - mean of d1 / mean of the run), of the last iterations;"
        f" the DDILC reference is d1 ({paths['d1']})"
    )


def _steps(rec, t0, n, offset_mm=1.0):
    """``n`` control steps from ``t0`` s, the hand ``offset_mm`` off the desired point."""
    for i in range(n):
        t = t0 + i * arm.CONTROL_PERIOD
        desired = np.array([0.3, 0.1, -0.5])
        z7, z15 = np.zeros(7), np.full(15, 0.3)
        rec.write_step(
            t, q=z7, dq=z7, length=z15, velocity=z15, tension=z15, length_desired=z15,
            command=z15, activation=z15 * 0, ee=desired + U * offset_mm / 1000.0, ee_desired=desired,
        )  # fmt: skip


def _interrupted(path):
    """A run that never finished a trial: trial 0 cut short by an e-stop, its repeat cut by
    the recorder closing mid-trial (Ctrl-C: no end_iteration)."""
    with Recorder(path, metadata={"controller": "ddilc"}) as rec:
        rec.write_driver_state(0.0, "enabled")
        rec.begin_iteration(0, 0.0)
        _steps(rec, 0.0, 100)
        rec.write_driver_state(0.099, "estop")
        rec.end_iteration(0, 0.099, complete=False, reason="driver state 'estop'")
        rec.write_driver_state(1.0, "enabled")
        rec.begin_iteration(0, 2.0)
        _steps(rec, 2.0, 50)


def test_a_log_without_a_complete_trial_is_listed_not_an_error(runs, tmp_path):
    """`ltdm analyze` of a set of logs, one of them from a run interrupted before its first
    trial ended: the others are analysed, and that one is listed with its cut-short trials
    and driver states, as "no complete trial"; the plots leave it out."""
    cut = tmp_path / "cut.mcap"
    _interrupted(cut)
    report = analyze([runs[0], cut, runs[1]])
    assert [r.name for r in report.runs] == ["ctl1.0", "ctl2.0"]
    (un,) = report.unscored
    assert un.metrics == [] and un.log.trials == [] and un.log.path == cut
    why = "no complete trial (2 trials cut short; the last, k=0: the log ends in it)"
    assert report.incomplete == [(cut, why)] and un.no_complete_trial == why
    assert [(c.k, c.samples, c.reason, c.ended) for c in un.cut_short] == [
        (0, 100, "driver state 'estop'", True),
        (0, 50, "", False),
    ]
    assert [text for _, text in un.driver_states] == ["enabled", "estop", "enabled"]
    table = report.table()
    section = table.split(f"== ddilc  ({cut}): ")[1].split("\n\n")[0].splitlines()
    assert section == [
        f"{why}, nothing to tabulate",
        "   cut short: 2 trials (not scored)",
        "     k=0 at t = 0.099 s after 0.099 s (100 samples): driver state 'estop'",
        "     k=0 at t = 2.049 s after 0.049 s (50 samples): the log ends in it",
        "   driver state: enabled at t = 0.000 s, estop at t = 0.099 s, enabled at t = 1.000 s",
    ]
    comp = table.split("== comparison")[1].splitlines()
    assert [r.split()[0] for r in comp[2:]] == ["ctl1.0", "ctl2.0"]  # not in the comparison
    assert len(report.plots(tmp_path / "figs")) == 4
    assert analyze([runs[0], cut]).table().count("== comparison") == 0  # one run left: none


def test_a_log_cut_inside_its_first_chunk_is_said_truncated_not_an_early_end(tmp_path):
    """A copy cut inside the first chunk of samples (``head -c``) keeps the metadata and the
    driver state before it: it was said "the run ended before its first trial"."""
    import struct

    full, cut = tmp_path / "full.mcap", tmp_path / "cut.mcap"
    with Recorder(full, metadata={"controller": "ddilc"}) as rec:
        rec.write_driver_state(0.0, "enabled")
        rec.begin_iteration(0, 0.0)
        _steps(rec, 0.0, 3000)
        rec.end_iteration(0, 3.0)
    data = full.read_bytes()
    pos = 8  # after the magic: records (opcode u8, length u64, body) up to the first chunk
    while data[pos] != 0x06:
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    cut.write_bytes(data[: pos + 100])
    ((path, why),) = analyze(cut).incomplete
    assert path == cut and "the file ends before its first sample: a truncated copy" in why, why


def test_logs_without_any_complete_trial_still_give_their_lists(tmp_path):
    """No log with a complete trial: no error; the table lists what each holds, no plots.
    One log was closed before its first measurement (metadata and a driver state only)."""
    cut, empty = tmp_path / "cut.mcap", tmp_path / "empty.mcap"
    _interrupted(cut)
    with Recorder(empty, metadata={"controller": "cmc"}) as rec:
        rec.write_driver_state(0.0, "enabled")
    report = analyze([cut, empty])
    assert report.runs == [] and [r.log.path for r in report.unscored] == [cut, empty]
    assert report.incomplete[1] == (
        empty,
        "no complete trial (no samples recorded: the run ended before its first trial)",
    )
    table = report.table()
    assert f"== ddilc  ({cut}): no complete trial (2 trials cut short" in table
    assert f"== cmc  ({empty}): no complete trial (no samples" in table
    assert "   driver state: enabled at t = 0.000 s" in table.split(f"({empty})")[1]
    assert "comparison" not in table
    assert report.plots(tmp_path / "figs") == [] and not (tmp_path / "figs").exists()
    (only,) = analyze(cut).incomplete
    assert only[0] == cut


def test_a_log_that_cannot_be_read_is_still_an_error(runs, tmp_path):
    """Missing, foreign, truncated before anything of a run, or without a run's data at all:
    the reader's error, as before (also next to good logs)."""
    from ltdm_control.analysis import analyze_stream
    from ltdm_control.logread import LogStream

    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(b"not an MCAP file" * 20)
    stub = tmp_path / "stub.mcap"
    stub.write_bytes(runs[0].read_bytes()[:200])
    bare = tmp_path / "bare.mcap"
    Recorder(bare).close()  # no metadata, no message: nothing of a run
    desired_lost = tmp_path / "no_desired.mcap"
    with Recorder(desired_lost, metadata={"controller": "ddilc"}) as rec:
        from ltdm_msgs_py import convert, topics

        rec.begin_iteration(0, 0.0)
        for i in range(10):
            rec.write_message(topics.EE_MEASURED, i * 1e-3, convert.point_stamped_msg(i * 1e-3, np.zeros(3)))
        rec.end_iteration(0, 0.01)
    for path, words in [
        (tmp_path / "missing.mcap", "no such file"),
        (foreign, "neither an MCAP file nor a rosbag2 bag"),
        (stub, "no messages on"),
        (bare, "no messages on /ltdm/end_effector/measured"),
        (desired_lost, "no messages on /ltdm/end_effector/desired"),
    ]:
        with pytest.raises(ControlError, match=words):
            analyze([runs[0], path])
    # the in-memory and stream forms still refuse a log without a complete trial
    cut = tmp_path / "cut.mcap"
    _interrupted(cut)
    with pytest.raises(ControlError, match="no complete trial to analyse"):
        analyze_stream(LogStream(cut))


def test_a_run_shut_down_in_its_first_trial_by_the_controller_is_listed(runs, tmp_path):
    """The controller core's own abandon path (a shutdown mid-trial 0): listed with its reason."""
    pytest.importorskip("mujoco")
    from conftest import short_trajectory
    from ltdm_sim.plant import ArmPlant, PlantConfig
    from test_cut_short_log import _Arm, _recording_core, _running

    model = ArmPlant(PlantConfig())
    core, errors = _recording_core(model, short_trajectory(model), tmp_path / "logs")
    core.command("start")
    _Arm(core).drive(_running(0, 100))
    core.close()  # the node's destroy_node, as Ctrl-C
    (path,) = core.logs
    report = analyze([path, runs[1]])
    assert [r.name for r in report.runs] == ["ctl2.0"] and not errors
    assert report.incomplete == [(path, "no complete trial (k=0 cut short: shutdown)")]
    assert "     k=0 at t = " in report.table() and "samples): shutdown" in report.table()
