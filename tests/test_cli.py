"""The `ltdm` command end to end: a short real run, analysis, replay, and bad input."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import kill_leftovers

pytest.importorskip("mujoco")
from ltdm_bringup.cli import main  # noqa: E402

from ltdm_msgs_py import arm  # noqa: E402

# Short trials take the demo's config (run.yaml is tuned for the paper's 60 s trial).
DEMO = str(Path(__file__).resolve().parents[1] / "ltdm_bringup" / "ltdm_bringup" / "config" / "demo.yaml")
SHORT = ["--config", DEMO, "--set", "trajectory.duration=1.0", "experiment.return_mode=reset"]


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "ddilc.mcap"
    rc = main(["run", "--iterations", "3", "--out", str(out), *SHORT])
    assert rc == 0
    return out


def test_run_records_every_iteration_and_the_error_falls(run_log, capsys):
    from ltdm_control.logread import read_log

    log = read_log(run_log)
    trials = log.complete_trials()
    assert [t.k for t in trials] == [0, 1, 2]
    assert all(len(t) == 1001 for t in trials)
    errs = [t.summary["mean_mm"] for t in trials]
    assert errs[2] < errs[0]
    assert log.experiment["controller"] == "ddilc"
    assert main(["analyze", str(run_log), "--plots", str(run_log.parent / "plots")]) == 0
    out = capsys.readouterr().out
    assert "mean error" in out and "error_iterations.png" in out


def test_analyze_warns_of_a_log_without_a_complete_trial_and_analyses_the_rest(run_log, tmp_path, capsys):
    """`ltdm analyze logs/*.mcap` with one log from a run interrupted before its first trial
    ended: a warning line for it, the table for the others, status 0."""
    from test_analysis import _interrupted

    cut = tmp_path / "cut.mcap"
    _interrupted(cut)
    assert main(["analyze", str(run_log), str(cut)]) == 0
    captured = capsys.readouterr()
    assert (
        captured.err.strip()
        == f"ltdm: warning: {cut}: no complete trial (2 trials cut short; the last, "
        + ("k=0: the log ends in it)")
    )
    assert "mean error" in captured.out and "no complete trial" in captured.out


def test_step_by_step_records_the_same_run(run_log, tmp_path):
    """`ltdm run --step-by-step` (no compiled segments) records the same numbers, bit for bit."""
    from ltdm_control.logread import read_log

    out = tmp_path / "slow.mcap"
    assert main(["run", "--iterations", "3", "--out", str(out), "--step-by-step", *SHORT]) == 0
    fast, slow = read_log(run_log).complete_trials(), read_log(out).complete_trials()
    assert [t.k for t in slow] == [t.k for t in fast] == [0, 1, 2]
    fields = ("t", "q", "dq", "length", "velocity", "tension", "length_desired", "command", "activation")
    for a, b in zip(fast, slow, strict=True):
        for name in (*fields, "ee", "ee_desired"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert a.summary == b.summary


def test_repeated_set_options_all_apply(tmp_path, capsys, monkeypatch):
    """`--set a=1 --set b=2` applies both (argparse's plain nargs="+" kept only the last)."""
    monkeypatch.chdir(tmp_path)  # a log, had record.enabled=false been lost, would land here
    argv = ["run", "--config", DEMO, "--set", "trajectory.duration=1.0", "--set", "experiment.iterations=1"]
    assert main([*argv, "--set", "record.enabled=false", "ddilc.kp=120"]) == 0
    out = capsys.readouterr().out
    assert "1 iteration of 1.0 s" in out, out
    assert "(1.0 s simulated)" in out and "x real time, set-up included" in out, out
    assert not list(tmp_path.iterdir())


def test_no_recorded_file_is_overwritten_unless_asked(run_log, capsys):
    size = run_log.stat().st_size
    assert main(["run", "--iterations", "1", "--out", str(run_log), *SHORT]) == 2
    out, err = capsys.readouterr()
    assert "exists" in err and "--set record.overwrite=true" in err  # the option that exists
    assert "ltdm run:" not in out, out  # refused before it said what would run
    assert run_log.stat().st_size == size


def test_replay_drives_the_sim_open_loop_with_a_recorded_iteration(run_log, tmp_path, capsys):
    out = tmp_path / "replay.mcap"
    rc = main(["replay", str(run_log), "--iteration", "2", "--load-fraction", "0.3", "--out", str(out)])
    assert rc == 0
    from ltdm_control.logread import read_log

    rep = read_log(out)
    orig = {t.k: t for t in read_log(run_log).trials}[2]
    (tr,) = rep.complete_trials()
    import numpy as np

    np.testing.assert_allclose(tr.activation, np.clip(orig.activation, 0, 1), atol=1e-12)
    assert rep.experiment["replay_iteration"] == "2"
    assert float(__import__("json").loads(rep.experiment["sim_params"])["payload"]) == pytest.approx(
        0.3 * arm.RATED_LOAD
    )
    # with 750 g more at the hand and no feedback, the hand sags: larger error than learned
    assert tr.summary["mean_mm"] > orig.summary["mean_mm"]
    # FILE right after --set's values is the log, not one more value (argparse's nargs="+" ate it)
    argv = ["replay", "--set", "record.overwrite=true", str(run_log), "--iteration", "7"]
    assert main([*argv, "--out", str(tmp_path / "x.mcap")]) == 2
    assert "no complete iteration 7" in capsys.readouterr().err


def test_set_takes_the_words_with_an_equals_sign_and_leaves_the_rest():
    from ltdm_bringup.cli import build_parser, split_set_values

    argv = ["replay", "--set", "a=1", "b=x=y", "log.mcap", "--iteration", "3", "--set=c=2", "--set", "d=4"]
    args = build_parser().parse_args(split_set_values(argv))
    assert args.file == "log.mcap" and args.iteration == 3
    assert args.set == ["a=1", "b=x=y", "c=2", "d=4"]
    assert split_set_values(["up", "sim", "--set", "a=1", "x:=2"]) == ["up", "sim", "--set", "a=1", "x:=2"]
    with pytest.raises(SystemExit):  # --set without a value: argparse's own error
        build_parser().parse_args(split_set_values(["run", "--set"]))


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["run", "--set", "experiment.iterations=0"], "experiment.iterations"),
        (["run", "--set", "trajectory.amplitude=9"], "trajectory.amplitude"),
        (["run", "--set", "sim.payload=-1"], "bad parameter: sim.payload: -1.0 is below the minimum"),
        (["run", "--set", "nonsense.key=1"], "unknown parameter"),
        (["run", "--set", "trajectory.duraton=5"], "unknown parameter 'trajectory.duraton' (did you mean "),
        (["run", "--set", "payload=1"], "(did you mean sim.payload?)"),
        (["run", "--config", "/nonexistent/x.yaml"], "cannot read config"),
        (["analyze", "/nonexistent/log.mcap"], "log.mcap"),
    ],
)
def test_bad_input_gives_one_clear_error_line(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ltdm: error:") and needle in err[0], err


def test_foreign_and_truncated_files_are_rejected_clearly(run_log, tmp_path, capsys):
    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(b"this is not an MCAP file at all" * 10)
    assert main(["analyze", str(foreign)]) == 2
    assert capsys.readouterr().err.startswith("ltdm: error:")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(run_log.read_bytes()[:200])
    assert main(["analyze", str(cut)]) == 2
    assert capsys.readouterr().err.startswith("ltdm: error:")
    folder = tmp_path / "not_a_bag"
    folder.mkdir()
    assert main(["analyze", str(folder)]) == 2
    err = capsys.readouterr().err
    assert f"ltdm: error: {folder}: not a rosbag2 bag: {folder / 'metadata.yaml'} is missing" in err
    assert f"ros2 bag reindex {folder}" in err  # (rosbags' words were "Expected metadata file '.'")
    lone = folder / "bag_0.db3"
    lone.write_bytes(b"")
    assert main(["analyze", str(lone)]) == 2
    assert "is missing (a .db3 is read as its folder's bag)" in capsys.readouterr().err


def test_a_reader_that_goes_away_ends_the_command_quietly():
    """`ltdm params | head -n 1`: no 'Broken pipe' error, the status of a SIGPIPE'd command.

    Deterministic: stdout is a pipe whose reader has already gone (as `head` after its line).
    """
    code = (
        "import os, sys\n"
        "r, w = os.pipe(); os.close(r); os.dup2(w, 1)\n"
        "from ltdm_bringup.cli import main\n"
        "rc = main(['params'])\n"
        "os.write(2, f'status {rc}'.encode())\n"
        "sys.exit(rc)\n"
    )
    r = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 141 and r.stderr == "status 141", r.stderr


def test_unreachable_path_is_rejected_naming_the_sample(tmp_path, capsys):
    path = tmp_path / "far.csv"
    path.write_text("t,x,y,z\n0,0.5,-0.4,-0.7\n1,3.0,0,0\n")
    rc = main(["run", "--set", "trajectory.kind=file", f"trajectory.file={path}", "record.enabled=false"])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("ltdm: error:") and "sample" in err


def test_console_script_exits_nonzero_without_traceback(tmp_path):
    r = subprocess.run(
        [sys.executable, "-P", "-m", "ltdm_bringup.cli", "analyze", str(tmp_path / "missing.mcap")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.startswith("ltdm: error:")


def test_a_full_disk_stops_the_run_with_the_reason_and_keeps_the_trials_before(tmp_path):
    """`ltdm run` with the file size limited (RLIMIT_FSIZE, like a full disk): exit 2, one error
    line with the reason, and the iterations written before stay readable."""
    import resource
    import signal

    from ltdm_control.logread import read_log

    out = tmp_path / "full.mcap"

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (2_000_000, 2_000_000))

    r = subprocess.run(
        [
            sys.executable,
            "-P",
            "-m",
            "ltdm_bringup.cli",
            "run",
            "--iterations",
            "8",
            "--out",
            str(out),
            *SHORT,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=limit,
    )
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert "recording failed, experiment stopped" in r.stderr and "File too large" in r.stderr
    assert "the log keeps those whose end reached the file" in r.stderr  # not a count it may not hold
    done = read_log(out).complete_trials()
    assert 1 <= len(done) < 8 and all(len(tr) == len(done[0].t) for tr in done)


def test_sweeps_run_every_condition_and_write_their_tables(tmp_path, capsys):
    tiny = SHORT
    assert main(["sweep", "load", "--iterations", "1", "--out-dir", str(tmp_path), *tiny]) == 0
    table = (tmp_path / "load.md").read_text()
    for f in arm.LOAD_FRACTIONS:
        assert f"ddilc-load{int(round(f * 100)):02d}pct" in table
    assert len(list((tmp_path / "load").glob("*.mcap"))) == len(arm.LOAD_FRACTIONS)
    assert main(["sweep", "replay", "--iterations", "2", "--out-dir", str(tmp_path), *tiny]) == 0
    rows = [r for r in (tmp_path / "replay.md").read_text().splitlines() if r.startswith("| replay1-")]
    assert len(rows) == len(arm.LOAD_FRACTIONS)
    # open loop, the error grows with the load
    means = [float(r.split("|")[3]) for r in rows]
    assert means[-1] > means[0]
    # a second sweep into the same folder refuses to overwrite
    assert main(["sweep", "load", "--iterations", "1", "--out-dir", str(tmp_path), *tiny]) == 2
    assert "exists" in capsys.readouterr().err


def test_ctrl_c_in_a_sweep_writes_the_table_of_the_finished_conditions(tmp_path):
    import signal

    env = {**__import__("os").environ, "PYTHONUNBUFFERED": "1"}
    argv = ["sweep", "load", "--iterations", "1", "--out-dir", str(tmp_path), *SHORT]
    proc = subprocess.Popen(
        [sys.executable, "-P", "-m", "ltdm_bringup.cli", *argv],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
    )  # fmt: skip
    try:
        seen = []
        for line in proc.stdout:  # the second condition has started: the first is finished
            seen.append(line)
            if line.startswith("== load: ddilc-load05pct"):
                proc.send_signal(signal.SIGINT)
                break
        out, err = proc.communicate(timeout=120)
    finally:
        kill_leftovers(proc)
    assert proc.returncode == 130, "".join(seen) + err
    table = (tmp_path / "load.md").read_text()
    assert "| ddilc-load00pct |" in table and "(interrupted after 1 condition(s)" in table
    assert "Traceback" not in err and "interrupted" in err


@pytest.mark.parametrize("name", ["run.yaml", "demo.yaml", "prototype.yaml"])
def test_shipped_run_configs_validate(name):
    from ltdm_bringup.cli import DEFAULT_CONFIG
    from ltdm_bringup.runner import load_yaml, make_config

    cfg = make_config(load_yaml(DEFAULT_CONFIG.with_name(name)))
    assert cfg.control["experiment.controller"] == "ddilc"
    if name == "prototype.yaml":
        assert cfg.sim["effects.preset"] == "prototype" and cfg.control["compensation.predict_time"] > 0
    if cfg.control["trajectory.duration"] == 60.0:  # the paper's trial: its Q-filter, for both ILCs
        assert cfg.control["ddilc.q_cutoff"] == cfg.control["pilc.q_cutoff"] == 1.0


@pytest.mark.parametrize("mode", ["sim", "arm"])
def test_shipped_node_configs_validate(mode):
    from ltdm_bringup.up import node_parameters

    params = node_parameters(mode, {}, [], None)
    assert "ltdm_controller" in params


# ----------------------------------------------------------------------------- found in review


def _far_path(tmp_path):
    path = tmp_path / "far.csv"
    path.write_text("t,x,y,z\n0,0.5,-0.4,-0.7\n1,3.0,0,0\n")
    return path


def test_a_refused_run_leaves_no_file_and_replaces_none(tmp_path, capsys):
    far = _far_path(tmp_path)
    keep = tmp_path / "keep.mcap"
    keep.write_bytes(b"precious")
    bad = ["--set", "trajectory.kind=file", f"trajectory.file={far}", f"record.dir={tmp_path}"]
    assert main(["run", *bad, "record.name=keep.mcap", "record.overwrite=true"]) == 2
    assert keep.read_bytes() == b"precious"  # refused before the log was created
    before = set(tmp_path.iterdir())
    assert main(["run", *bad]) == 2
    assert set(tmp_path.iterdir()) == before  # no stub left behind
    assert capsys.readouterr().err.startswith("ltdm: error:")


def test_replay_refuses_a_path_file_that_changed_since_the_run(tmp_path, capsys):
    path = tmp_path / "line.csv"
    path.write_text("t,x,y,z\n0,0.40,-0.10,-0.55\n1,0.40,0.00,-0.55\n2,0.40,0.10,-0.55\n")
    log = tmp_path / "line.mcap"
    args = ["--set", "trajectory.kind=file", f"trajectory.file={path}", "trajectory.duration=1.0"]
    assert main(["run", "--iterations", "1", "--out", str(log), "--config", DEMO, *args]) == 0
    assert main(["replay", str(log), "--iteration", "0", "--out", str(tmp_path / "r0.mcap")]) == 0
    path.write_text("t,x,y,z\n0,0.40,-0.10,-0.55\n1,0.40,0.02,-0.55\n2,0.40,0.10,-0.55\n")
    capsys.readouterr()
    assert main(["replay", str(log), "--iteration", "0", "--out", str(tmp_path / "r1.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ltdm: error:") and "path file changed" in err, err
    assert not (tmp_path / "r1.mcap").exists()


def test_replay_with_a_changed_trajectory_names_the_override_not_a_path_file(run_log, tmp_path, capsys):
    """A replay drives the log's own path: ``--set trajectory.duration=...`` changes it, and the
    refusal said "has the path file changed or moved since the run?" of a sine."""
    capsys.readouterr()
    argv = ["replay", str(run_log), "--iteration", "0", "--set", "trajectory.duration=0.5"]
    assert main([*argv, "--out", str(tmp_path / "r.mcap")]) == 2
    err = capsys.readouterr().err
    assert "the override of trajectory.duration (--config, --set) changes it" in err, err
    assert "path file" not in err and not (tmp_path / "r.mcap").exists()


def test_effects_with_a_config_take_the_prototypes_compensation_where_it_sets_none(tmp_path, capsys):
    """``--effects --config FILE`` set only the preset: without prototype.yaml's compensation
    the arm fell (234 mm against 41), and the header said nothing. The config's own values win."""
    from ltdm_bringup.cli import _values, build_parser, split_set_values
    from ltdm_bringup.runner import load_yaml

    proto = load_yaml(Path(DEMO).with_name("prototype.yaml"))
    matched = {k: v for k, v in proto.items() if k.startswith(("compensation.", "cmc."))}
    assert matched["compensation.force_lag_tau"] > 0 and "cmc.kp" in matched

    def values(*argv):
        return _values(build_parser().parse_args(split_set_values(["run", *argv])))

    v = values("--effects", "--config", DEMO)
    assert v["sim.effects.preset"] == "prototype"
    assert {k: v[k] for k in matched} == matched
    assert v["experiment.iterations"] == load_yaml(DEMO)["experiment.iterations"]  # the rest: the config's
    own = tmp_path / "own.yaml"
    own.write_text(Path(DEMO).read_text() + "\ncompensation:\n  predict_time: 0.007\n")
    v = values("--effects", "--config", str(own), "--set", "cmc.kv=50")
    assert v["compensation.predict_time"] == 0.007 and v["cmc.kv"] == 50
    assert v["compensation.force_lag_tau"] == matched["compensation.force_lag_tau"]
    assert "compensation.force_lag_tau" not in values("--config", DEMO)  # only with --effects
    # an effect set beside the preset shows in the run's header
    rc = main(
        ["run", "--iterations", "1", *SHORT, "--set", "sim.effects.latency_steps=2", "record.enabled=false"]
    )
    assert rc == 0
    assert "effects none + latency_steps=2" in capsys.readouterr().out


@pytest.mark.parametrize(
    "key", ["sim.mode=realtime", "sim.start_enabled=false", "sim.command_timeout_s=0.001"]
)
def test_the_sim_nodes_own_parameters_are_refused_by_a_run(run_log, key, capsys):
    """``sim.mode`` and the other parameters of the sim node's ROS loop were taken by ``ltdm
    run`` and ignored (the same numbers to the bit); ``ltdm params`` listed them among the
    experiment's. Now refused, by run, sweep and replay, and listed only as the node's."""
    capsys.readouterr()
    assert main(["run", *SHORT, key, "record.enabled=false"]) == 2
    err = capsys.readouterr().err
    assert f"bad parameter: {key.split('=')[0]}: the sim node's" in err, err
    assert main(["replay", str(run_log), "--iteration", "0", "--set", key]) == 2
    assert "the sim node's" in capsys.readouterr().err
    assert main(["params"]) == 0
    listed = capsys.readouterr().out
    experiment = listed.split("# controller_node")[0]
    name = key.split("=")[0]
    assert f"\n{name} " not in experiment and f"\n{name[4:]} " in listed.split("# sim_node")[1]


def test_a_path_files_own_times_count_with_linear_timing(tmp_path):
    from ltdm_control.build import build_trajectory, control_model

    path = tmp_path / "uneven.csv"  # slow first half, fast second half
    path.write_text("t,x,y,z\n0,0.40,-0.10,-0.55\n3,0.40,0.00,-0.55\n4,0.40,0.10,-0.55\n")
    model = control_model()
    base = {"trajectory.kind": "file", "trajectory.file": str(path), "trajectory.duration": 4.0}
    lin = build_trajectory({**base, "trajectory.timing": "linear"}, model)
    smooth = build_trajectory(base, model)
    i3 = int(round(3.0 / lin.dt))
    np.testing.assert_allclose(lin.p[i3], [0.40, 0.00, -0.55], atol=1e-6)  # at t = 3 s, as the file says
    assert abs(smooth.p[i3][1] - 0.0) > 1e-3  # smooth timing only keeps the order of the points


@pytest.mark.parametrize(
    ("name", "text", "needle"),
    [
        ("bad.yaml", "t: [0, 1\nx: [", "not valid YAML"),
        ("bin.csv", b"\x89PNG\r\n\x1a\n\x00\xff", "not a text"),
        (
            "ragged.yaml",
            "t: [0, 1, 2]\nx: [0.4, 0.4]\ny: [0, 0, 0]\nz: [-0.5, -0.5, -0.5]\n",
            "different lengths",
        ),
    ],
)
def test_bad_path_files_give_one_error_line(tmp_path, capsys, name, text, needle):
    path = tmp_path / name
    path.write_bytes(text) if isinstance(text, bytes) else path.write_text(text)
    assert (
        main(["run", "--set", "trajectory.kind=file", f"trajectory.file={path}", "record.enabled=false"]) == 2
    )
    err = capsys.readouterr().err
    assert err.startswith("ltdm: error:") and needle in err and "Traceback" not in err, err


def test_more_bad_inputs_give_one_error_line(tmp_path, run_log, capsys):
    from ltdm_bringup.up import main_up

    cases = [
        (["run", "--config", str(run_log)], "not a text"),
        (
            ["run", "--set", f"trajectory.file={tmp_path / 'p.csv'}", "record.enabled=false"],
            "trajectory.kind",
        ),
        (
            ["run", "--set", "record.enabled=false", "--out", str(tmp_path / "x.mcap")],
            "nothing would be written",
        ),
        (
            ["sweep", "replay", "--set", "record.enabled=false", "--out-dir", str(tmp_path)],
            "record.enabled=false",
        ),
        (
            ["sweep", "replay", "--iterations", "1", "--replay-iteration", "5", "--out-dir", str(tmp_path)],
            "0..0",
        ),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("ltdm: error:") and needle in err, (argv, err)
    assert not list(tmp_path.glob("replay/*.mcap"))  # refused before any run
    assert main_up(["sim", "--params-file", str(run_log), "--print-params"]) == 2
    assert "not a text" in capsys.readouterr().err


def test_log_names_get_their_suffix_and_never_collide(tmp_path):
    from ltdm_bringup.runner import default_log_path, make_config

    cfg = make_config({"record.dir": str(tmp_path), "record.name": "noext"})
    assert default_log_path(cfg) == tmp_path / "noext.mcap"
    cfg = make_config({"record.dir": str(tmp_path)})
    first = default_log_path(cfg)
    first.write_bytes(b"")
    second = default_log_path(cfg)  # the same second
    assert second != first and second.name.startswith(first.stem)


def test_a_record_dir_under_home_is_the_home_folder_as_the_node_takes_it(tmp_path, monkeypatch):
    """``record.dir=~/runs``: ``ltdm run`` wrote ``./~/runs/`` in the working directory, the
    controller node ``$HOME/runs``; both now the latter."""
    from ltdm_bringup.runner import default_log_path, make_config

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    cfg = make_config({"record.dir": "~/runs", "record.name": "x"})
    assert default_log_path(cfg) == tmp_path / "home" / "runs" / "x.mcap"


def test_set_values_that_yaml_reads_as_dates_stay_names():
    from ltdm_bringup.runner import make_config, parse_overrides

    cfg = make_config(parse_overrides(["record.name=2024-01-01", "experiment.iterations=3"]))
    assert cfg.record["record.name"] == "2024-01-01" and cfg.control["experiment.iterations"] == 3


def test_up_errors_have_the_one_line_prefix(capsys):
    from ltdm_bringup.up import main_up

    assert main_up(["sim", "--set", "ltdm_sim:substeps=0", "--print-params"]) == 2
    assert capsys.readouterr().err.startswith("ltdm: error:")


def test_up_help_lists_the_options_of_up(capsys):
    assert main(["up", "-h"]) == 0
    out = capsys.readouterr().out
    assert "--until-done" in out and "--print-params" in out and "hub_address" in out


def test_options_that_need_a_log_are_refused_when_recording_is_off(run_log, tmp_path, capsys):
    plots = tmp_path / "plots"
    off = ["--set", "record.enabled=false"]
    assert main(["run", "--iterations", "1", "--plots", str(plots), *SHORT, *off]) == 2
    assert "--plots" in capsys.readouterr().err and not plots.exists()
    out = tmp_path / "replay.mcap"
    argv = ["replay", str(run_log), "--iteration", "1", "--out", str(out), "--plots", str(plots), *off]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--out and --plots with record.enabled=false" in err, err
    assert not out.exists() and not plots.exists()


def test_replay_checks_its_plots_folder_before_it_runs(run_log, tmp_path, capsys):
    """`ltdm replay --plots DIR` that cannot be made is refused before the replay, as `ltdm run`
    does: no replay log left behind for a command that failed."""
    (tmp_path / "afile").write_text("")
    plots, out = tmp_path / "afile" / "plots", tmp_path / "replay.mcap"  # a folder under a file
    argv = ["replay", str(run_log), "--iteration", "1", "--out", str(out), "--plots", str(plots)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("ltdm: error: cannot create the plots folder") and str(plots) in err, err
    assert not out.exists()
    plots = tmp_path / "plots"
    assert main([*argv[:-1], str(plots)]) == 0  # a folder that can be made: made, and the plots in it
    assert (plots / "error_iterations.png").exists() and out.exists()


def test_an_interrupted_run_without_recording_says_nothing_was_recorded(capsys):
    from ltdm_bringup.cli import _finish
    from ltdm_bringup.runner import RunResult

    assert _finish(RunResult(interrupted=True, where="iteration 3, running")) == 130
    err = capsys.readouterr().err
    assert "interrupted in iteration 3, running; nothing was recorded" in err and "None" not in err


def test_a_controller_node_log_replays_like_a_run_log(run_log, tmp_path, capsys):
    """controller_node writes its control parameters under the key `ltdm run` uses (older node
    logs: "parameters", no sim_params); replay rebuilds the trajectory from either."""
    import json

    from ltdm_bringup.replay import replay
    from ltdm_control.logread import read_log

    lg = read_log(run_log, only={1})
    exp = lg.metadata["ltdm_experiment"][0]
    exp["parameters"] = exp.pop("control_params")
    del exp["sim_params"]
    out = tmp_path / "node-replay.mcap"
    res = replay(run_log, 1, loaded=lg, out=str(out))
    assert res.summaries and json.loads(read_log(out).experiment["control_params"])
    del exp["parameters"]
    with pytest.raises(Exception, match="has no control_params \\(keys: controller, model"):
        replay(run_log, 1, loaded=lg, out=str(tmp_path / "never.mcap"))
    assert not (tmp_path / "never.mcap").exists()


def test_a_controller_node_log_at_another_control_period_replays_at_it(tmp_path):
    """A node log made at 2 ms (``control_period``, the sim's period) replays at 2 ms: the log
    records the period, and the trajectory rebuilt at it is the one the trial recorded (at the
    default 1 ms it was refused as a changed path file)."""
    from ltdm_bringup.replay import replay
    from ltdm_control.build import control_model
    from ltdm_control.controller_node import ControllerCore, Measurement
    from ltdm_control.logread import read_log
    from ltdm_sim.plant import ArmPlant, PlantConfig

    period = 0.002
    values = {
        "experiment.iterations": 1, "experiment.return_duration": 0.3, "experiment.settle_time": 0.2,
        "autostart": True, "control_period": period, "trajectory.duration": 1.0,
        "trajectory.fraction": 0.3, "record.enabled": True, "record.dir": str(tmp_path),
        "record.name": "node",
    }  # fmt: skip
    core = ControllerCore(values, model=control_model(dt=period))
    plant = ArmPlant(PlantConfig(dt=period))  # the sim node's default substeps, as the replay's
    m = plant.reset(np.asarray(arm.JOINT_MID))
    for _ in range(20000):
        if core.session.phase == "done":
            break
        ns = int(round(m.t * 1e9))
        meas = Measurement(m.t, m.q, m.qd, m.muscle_length, m.muscle_velocity, m.tension, m.ee_pos, ns)
        m = plant.step(core.step(meas).command)
    core.close()
    log = tmp_path / "node.mcap"
    assert float(read_log(log).experiment["control_period"]) == period
    res = replay(log, 0, out=str(tmp_path / "replay.mcap"))
    assert res.summaries and res.summaries[0]["samples"] == int(round(0.3 / period)) + 1


def test_a_replay_of_an_iteration_with_missing_activations_says_where(run_log, tmp_path):
    """A bag that lost /ltdm/activation messages reads them as NaN (not the previous trial's):
    the replay says how many samples have none, instead of replaying something else."""
    from ltdm_bringup.replay import replay
    from ltdm_control.logread import read_log

    lg = read_log(run_log, only={1})
    (tr,) = [t for t in lg.complete_trials() if t.k == 1]
    tr.activation = np.array(tr.activation)
    tr.activation[:5] = np.nan
    with pytest.raises(Exception, match="iteration 1 has no activation for 5 of its 1001 samples"):
        replay(run_log, 1, loaded=lg, out=str(tmp_path / "never.mcap"))


_NO_ROS = (
    "import sys, importlib.abc\n"
    "class NoRos(importlib.abc.MetaPathFinder):\n"
    "    def find_spec(self, name, path, target=None):\n"
    "        if name.split('.')[0] in ('rclpy', 'rcl_interfaces', 'launch', 'launch_ros'):\n"
    "            raise ImportError('no ROS here: ' + name)\n"
    "sys.meta_path.insert(0, NoRos())\n"
    "from ltdm_bringup.cli import main\n"
    "sys.exit(main(['params']))\n"
)


def test_params_lists_the_experiment_and_every_nodes_own_parameters():
    """`ltdm params` (without rclpy, as on a machine with no ROS): first the experiment's
    parameters (the plant's ``sim.*`` only, not the sim node's loop), then a group per node
    under the names its parameter file takes: the controller node's own (autostart,
    ee_source, record.payload, ...), the sim node's (no ``sim.`` prefix) and the driver
    node's, each line with type, range, read-only, default and meaning."""
    from ltdm_bringup.cli import _param_line
    from ltdm_bringup.runner import RECORD_PARAMS
    from ltdm_control.build import CONTROL_PARAMS
    from ltdm_control.controller_node import NODE_PARAMS
    from ltdm_driver.params import DRIVER_PARAMS
    from ltdm_sim.sim_node import NODE_ONLY_PARAMS, SIM_PARAMS

    r = subprocess.run([sys.executable, "-P", "-c", _NO_ROS], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stderr == "", r.stderr[-2000:]
    groups: dict[str, list[str]] = {}
    heading = None
    for line in r.stdout.splitlines():
        if line.startswith("# "):
            heading = line.split(" (")[0][2:]
            groups[heading] = []
        else:
            groups[heading].append(line)
    assert list(groups) == [
        "the experiment: ltdm run, sweep, replay",
        "controller_node",
        "sim_node",
        "driver_node",
    ]
    experiment = [
        *(_param_line("", p) for p in CONTROL_PARAMS),
        *(_param_line("sim.", p) for p in SIM_PARAMS if p.name not in NODE_ONLY_PARAMS),  # the plant's
        *(_param_line("", p) for p in RECORD_PARAMS),
    ]
    assert groups["the experiment: ltdm run, sweep, replay"] == experiment
    assert groups["controller_node"] == [_param_line("", p) for p in NODE_PARAMS]
    assert groups["sim_node"] == [_param_line("", p) for p in SIM_PARAMS]
    assert groups["driver_node"] == [_param_line("", p) for p in DRIVER_PARAMS]
    ctl = "\n".join(groups["controller_node"])
    for needle in (
        "autostart (bool (read-only)) = False: start the experiment",
        "ee_source (string {topic|sensor|model} (read-only)) = 'topic': ",
        "record.payload (double [0.0, 10.0]) = 0.0: mass at the hand",
        "measurement_timeout (double [0.001, 10.0]) = 0.2: ",
    ):
        assert needle in ctl, needle
    assert "hub_port (int [1, 65535] (read-only)) = 47100: UDP port of the hub" in groups["driver_node"]
    assert "substeps (int [1, 100] (read-only)) = 2: physics steps per control period" in groups["sim_node"]
    # the first lines are what `ltdm params` printed before the node groups came
    assert experiment[0] == "experiment.controller (string {ddilc|cmc|pid|pilc}) = 'ddilc': controller to run"


def _launch_descriptions(mode: str) -> dict[str, str]:
    import ast

    path = Path(__file__).resolve().parents[1] / "ltdm_bringup" / "launch" / f"{mode}.launch.py"
    out = {}
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "DeclareLaunchArgument":
            kw = {k.arg: ast.literal_eval(k.value) for k in node.keywords}
            out[node.args[0].value] = kw["description"]
    return out


@pytest.mark.parametrize("mode", ["sim", "arm"])
def test_launch_argument_descriptions_say_what_ltdm_up_accepts(mode):
    """Each launch file describes its arguments as ``ltdm up -h`` does (``up.LAUNCH_ARGS``, the
    one mapping both use): ``hub_address`` is refused in sim, not "unused"; ``log_dir`` turns
    recording on; ``payload`` is the sim's payload and the log's metadata."""
    from ltdm_bringup import up

    got = _launch_descriptions(mode)
    for a in up.LAUNCH_ARGS:
        assert got[a.name] == a.description, (mode, a.name)
    assert "unused" not in got["hub_address"]
    assert "refused in sim" in got["hub_address"]


def test_a_signal_inside_an_extension_import_is_taken_as_the_signal():
    """SIGTERM while `import mujoco` initialised its C extension came out as "ImportError:
    initialization failed" with a traceback and status 1: the interrupt in the chain counts."""
    from ltdm_bringup.cli import _interrupt_in

    from ltdm_bringup import Terminated, interrupt_status

    def failed_import(signal_exc):
        try:
            try:
                raise signal_exc
            except KeyboardInterrupt:
                raise ImportError("initialization failed") from None  # the context is kept
        except ImportError as exc:
            return exc

    got = _interrupt_in(failed_import(Terminated()))
    assert isinstance(got, Terminated) and interrupt_status(got) == 143
    assert interrupt_status(_interrupt_in(failed_import(KeyboardInterrupt()))) == 130
    assert _interrupt_in(ImportError("no module named x")) is None
