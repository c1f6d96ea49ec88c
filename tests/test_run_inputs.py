"""What `ltdm run` is given, refused before anything runs with one clear line, and Ctrl-C's
record: an unreadable learned-state file, a state file in a folder that is not there, a
folder for the log, Ctrl-C during a trial (recorded as cut short, with the reason), and the
messages of a log topic of the wrong type and of a path file with a non-finite row."""

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_clean_exit, kill_leftovers

pytest.importorskip("mujoco")
from ltdm_bringup.cli import main  # noqa: E402
from ltdm_bringup.runner import (  # noqa: E402
    INTERRUPT_REASON,
    TERMINATE_REASON,
    Progress,
    load_yaml,
    make_config,
    run,
)
from ltdm_control.logread import read_log  # noqa: E402
from ltdm_control.recording import Recorder  # noqa: E402
from ltdm_control.trajectory import TrajectoryError, load_path  # noqa: E402

from ltdm_bringup import BringupError  # noqa: E402
from ltdm_control import ControlError  # noqa: E402
from ltdm_msgs_py import arm, topics  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEMO = str(REPO / "ltdm_bringup" / "ltdm_bringup" / "config" / "demo.yaml")
SHORT = ["--config", DEMO, "--set", "trajectory.duration=1.0", "experiment.return_mode=reset"]


def _values(**extra):
    values = load_yaml(DEMO)
    values.update({"trajectory.duration": 1.0, "experiment.return_mode": "reset"})
    values.update(extra)
    return values


def _one_error_line(captured) -> str:
    """The stderr of a refused `ltdm` command (``capsys.readouterr()``): exactly one
    `ltdm: error:` line (its text)."""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ltdm: error: "), captured.err
    assert "Traceback" not in captured.err
    return lines[0].removeprefix("ltdm: error: ")


# ----- 1. an unreadable learned-state file ------------------------------------------------------


@pytest.fixture(scope="module")
def good_state(tmp_path_factory):
    """A learned-state file a 1-iteration run wrote."""
    path = tmp_path_factory.mktemp("state") / "ddilc.npz"
    assert (
        main(["run", "--iterations", "1", *SHORT, f"experiment.state_file={path}", "record.enabled=false"])
        == 0
    )
    assert path.stat().st_size > 1000
    return path


def _npy(path):
    np.save(path.with_suffix(".npy"), np.arange(3.0))
    path.with_suffix(".npy").rename(path)


@pytest.mark.parametrize(
    "make, why",
    [
        (lambda p, good: p.write_bytes(b""), "the file is empty (not an .npz archive)"),
        (
            lambda p, good: p.write_bytes(good.read_bytes()[:1000]),
            "not a complete .npz archive (truncated or damaged)",
        ),
        (lambda p, good: p.write_text("iteration = 3\n"), "not an .npz archive (another kind of file)"),
        (lambda p, good: _npy(p), "not an .npz archive (another kind of file)"),
    ],
    ids=["empty", "truncated", "text", "npy"],
)
def test_an_unreadable_state_file_is_one_error_line_naming_it(tmp_path, good_state, capsys, make, why):
    """Each was a traceback (EOFError, BadZipFile, numpy's 'pickled (object) data'), also in
    the controller node, which loads the file the same way (build_session)."""
    path = tmp_path / "state.npz"
    make(path, good_state)
    before = path.read_bytes()
    capsys.readouterr()
    rc = main(["run", "--iterations", "1", *SHORT, f"experiment.state_file={path}", "record.enabled=false"])
    assert rc == 2
    assert _one_error_line(capsys.readouterr()) == f"ddilc: cannot read learned state {path}: {why}"
    assert path.read_bytes() == before  # nothing lost: the file is as it was


def test_the_controller_node_refuses_them_at_start_and_when_set(tmp_path, model, traj):
    """The controller node's core: a state path in a folder that is not there is refused when
    the node starts (it failed only after the first trial, at the first save), and an empty
    state file set at run time is one clear error (was numpy's EOFError text)."""
    from ltdm_control.controller_node import ControllerCore

    missing = tmp_path / "nodir" / "x.npz"
    with pytest.raises(ControlError, match=f"the folder {tmp_path / 'nodir'} does not exist"):
        ControllerCore({"experiment.state_file": str(missing)}, model=model, trajectory=traj)
    core = ControllerCore({}, model=model, trajectory=traj)
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    with pytest.raises(ControlError, match=r"cannot read learned state .*empty.npz: the file is empty"):
        core.set_params({"experiment.state_file": str(empty)})
    assert core.values["experiment.state_file"] == ""  # refused: nothing changed
    with pytest.raises(ControlError, match="does not exist"):
        core.set_params({"experiment.state_file": str(missing)})
    folder = tmp_path / "later gone"
    folder.mkdir()
    fresh = folder / "fresh.npz"  # a path in a folder that is there: taken
    core.set_params({"experiment.state_file": str(fresh)})
    assert core.values["experiment.state_file"] == str(fresh)
    folder.rmdir()  # gone later: other changes are not refused for it (its save will say so)
    core.set_params({"stall_pause": 2.0, "experiment.iterations": 5})
    assert core.values["stall_pause"] == 2.0 and core.values["experiment.iterations"] == 5
    core.close()


# ----- 3. a learned-state path that cannot be written --------------------------------------------


@pytest.mark.parametrize("where", ["no folder", "a file as the folder", "a folder"])
def test_a_state_path_that_cannot_be_written_is_refused_before_any_trial(tmp_path, capsys, where):
    """It was refused after a whole trial ('cannot save the learned state ... after 1 iteration')."""
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    path, why = {
        "no folder": (tmp_path / "nodir" / "x.npz", f": the folder {tmp_path / 'nodir'} does not exist"),
        "a file as the folder": (tmp_path / "afile" / "x.npz", f": {tmp_path / 'afile'} is not a folder"),
        "a folder": (tmp_path / "adir", " is a folder: give a file path"),
    }[where]
    rc = main(["run", "--iterations", "6", *SHORT, f"experiment.state_file={path}", "record.enabled=false"])
    assert rc == 2
    captured = capsys.readouterr()
    assert "iteration    0" not in captured.out  # no trial ran
    assert _one_error_line(captured) == f"experiment.state_file {path}{why}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "afile"]


def test_a_save_failure_without_recording_does_not_speak_of_a_log(tmp_path):
    """The state's folder removed during the run: the next save fails, and the message says
    that nothing was recorded (record.enabled=false), not that 'the log keeps' anything."""
    folder = tmp_path / "state"
    folder.mkdir()
    state = folder / "x.npz"
    cfg = make_config(_values(**{"experiment.state_file": str(state), "record.enabled": False}))
    cfg.control["experiment.iterations"] = 3

    def remove_folder(summary):
        if summary["k"] == 0:
            state.unlink()
            folder.rmdir()

    with pytest.raises(BringupError) as err:
        run(cfg, on_iteration=remove_folder)
    text = str(err.value)
    assert text.startswith(f"cannot save the learned state to {state}, experiment stopped: ")
    assert text.endswith("(after 2 iterations; nothing was recorded: record.enabled=false)")
    assert "log" not in text


# ----- 4. a folder given for the log -------------------------------------------------------------


@pytest.mark.parametrize("overwrite", [False, True])
def test_out_an_existing_folder_is_refused_as_a_folder(tmp_path, capsys, overwrite):
    """It said 'runs exists (pass --set record.overwrite=true ...)', and with that set:
    'cannot create ...: [Errno 21] Is a directory'."""
    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / "old.mcap").write_bytes(b"kept")
    rc = main(
        ["run", "--iterations", "1", "--out", str(runs), *SHORT, f"record.overwrite={str(overwrite).lower()}"]
    )
    assert rc == 2
    assert _one_error_line(capsys.readouterr()) == f"{runs} is a folder: give a file path for the log"
    assert [p.name for p in runs.iterdir()] == ["old.mcap"] and (runs / "old.mcap").read_bytes() == b"kept"


# ----- 2. Ctrl-C records the reason of the trial it cuts short -----------------------------------


class _CtrlCAt(Progress):
    """The progress bar of a user who presses Ctrl-C once trial 0 is ``at`` (0..1) done."""

    def __init__(self, at: float) -> None:
        super().__init__(stream=open(os.devnull, "w"))  # noqa: SIM115 - closed with the test
        self.at = at

    def update(self, label: str, fraction: float) -> None:
        if label == "iteration 0" and fraction >= self.at:
            raise KeyboardInterrupt


def test_ctrl_c_in_a_trial_records_it_cut_short_with_the_reason(tmp_path):
    log = tmp_path / "cut.mcap"
    cfg = make_config(_values())
    progress = _CtrlCAt(0.4)
    try:
        result = run(cfg, log_path=log, progress=progress)
    finally:
        progress.stream.close()
    assert result.interrupted and result.where.startswith("iteration 0, running")
    (trial,) = read_log(log).trials
    assert (trial.k, trial.complete, trial.reason) == (0, False, INTERRUPT_REASON)
    assert 0.3 * 1001 < len(trial) < 1001


def test_ctrl_c_while_a_trial_ends_is_held_until_it_is_learned_and_logged(tmp_path):
    """A real SIGINT while trial 0's end is recorded and learned from (here from the run's own
    iteration callback, inside that end): it failed with "end_trial without begin_trial", exit 2,
    "after 0 iterations" for a trial the log holds complete. Now it is held until the trial's end
    is over, then interrupts the next trial, which is recorded cut short."""
    log = tmp_path / "end.mcap"
    cfg = make_config(_values())
    seen = []

    def on_iteration(summary):
        seen.append(summary["k"])
        os.kill(os.getpid(), signal.SIGINT)  # Python runs the handler at once, inside the trial's end

    result = run(cfg, log_path=log, on_iteration=on_iteration)
    assert result.interrupted and seen == [0] and len(result.summaries) == 1
    assert result.where.startswith("iteration 1, ")
    trials = read_log(log).trials
    assert [(t.k, t.complete) for t in trials][:1] == [(0, True)]
    assert all(t.reason == INTERRUPT_REASON for t in trials[1:] if not t.complete)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # given back


@pytest.mark.parametrize(
    "signum, status, said, reason",
    [
        (signal.SIGINT, 130, "interrupted", INTERRUPT_REASON),
        (signal.SIGTERM, 143, "terminated", TERMINATE_REASON),
    ],
)
def test_ctrl_c_on_ltdm_run_records_the_reason_and_analyze_says_it(tmp_path, signum, status, said, reason):
    """A real `ltdm run`, SIGINT once its progress bar (on a terminal) shows trial 0 running:
    status 130, and the log says why the trial ended (it said 'the log ends in it'). SIGTERM
    (`timeout`, a job scheduler) the same, 143: it killed the run, its log left unfinished."""
    import pty

    log = tmp_path / "cut.mcap"
    master, slave = pty.openpty()
    args = [sys.executable, "-P", "-m", "ltdm_bringup.cli", "run", "--iterations", "2", "--out", str(log)]
    args += ["--config", DEMO, "--set", "trajectory.duration=30", "experiment.return_mode=reset"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=slave, cwd=tmp_path)
    os.close(slave)
    seen = b""
    try:
        deadline = time.monotonic() + 120
        while b"iteration 0 [" not in seen and time.monotonic() < deadline and proc.poll() is None:
            ready, _, _ = select.select([master], [], [], 1.0)
            if ready:
                seen += os.read(master, 4096)
        assert b"iteration 0 [" in seen, seen.decode(errors="replace")
        proc.send_signal(signum)
        out, _ = proc.communicate(timeout=120)
        while True:  # the rest of its stderr
            try:
                chunk = os.read(master, 4096)
            except OSError:  # EIO: the terminal's other end closed
                break
            if not chunk:
                break
            seen += chunk
    finally:
        kill_leftovers(proc)
        os.close(master)
    err = seen.decode(errors="replace")
    assert_clean_exit(proc, err, status)
    assert f"{said} in iteration 0, running" in err
    assert b"iteration    0" not in out  # cut in its first trial
    got = read_log(log)
    assert not got.truncated  # summary and footer written: not a killed run's log
    (trial,) = got.trials
    assert (trial.k, trial.complete, trial.reason) == (0, False, reason)
    rc = subprocess.run(
        [sys.executable, "-P", "-m", "ltdm_bringup.cli", "analyze", str(log)], capture_output=True, text=True
    )
    assert "the log ends in it" not in rc.stderr + rc.stdout
    assert reason in rc.stderr + rc.stdout


# ----- 5. messages that name the file and what was expected --------------------------------------


def test_a_log_topic_of_the_wrong_type_names_the_file_and_the_expected_type(tmp_path):
    from mcap.reader import make_reader
    from mcap.writer import Writer

    src, path = tmp_path / "rec.mcap", tmp_path / "wrong.mcap"
    zeros = {f: np.zeros(7 if f in ("q", "dq") else 15) for f in ("q", "dq", "length", "velocity")}
    zeros.update({f: np.zeros(15) for f in ("tension", "length_desired", "command", "activation")})
    zeros.update(ee=np.zeros(3), ee_desired=np.zeros(3))
    with Recorder(src, metadata={"controller": "ddilc"}) as rec:
        rec.begin_iteration(0, 0.0)
        for i in range(20):
            rec.write_step(i * arm.CONTROL_PERIOD, **zeros)
        rec.end_iteration(0, 20 * arm.CONTROL_PERIOD)
    text = b"\x00\x01\x00\x00" + (3).to_bytes(4, "little") + b"hi\x00"  # a std_msgs/String "hi"
    with open(src, "rb") as fin, open(path, "wb") as fout:
        reader, w = make_reader(fin), Writer(fout)
        w.start(profile="ros2", library="test")
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        ids: dict[str, int] = {}
        for schema, ch, m in reader.iter_messages(log_time_order=False):
            ee = ch.topic == topics.EE_MEASURED.name
            if ch.topic not in ids:
                sid = (
                    w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
                    if ee
                    else w.register_schema(schema.name, schema.encoding, schema.data)
                )
                ids[ch.topic] = w.register_channel(ch.topic, ch.message_encoding, sid)
            w.add_message(ids[ch.topic], m.log_time, text if ee else m.data, m.publish_time, m.sequence)
        w.finish()
    with pytest.raises(ControlError) as err:
        read_log(path)
    assert str(err.value) == (
        f"{path}: topic {topics.EE_MEASURED.name} has type std_msgs/msg/String, "
        f"expected {topics.EE_MEASURED.type}"
    )


@pytest.mark.parametrize(
    "rows, why",
    [
        (
            "0,0.1,0.2,0.3\n0.5,0.1,nan,0.3\n1,0.1,0.2,0.3\n",
            "row 1 (from 0) has t = 0.5 s, x, y, z = 0.1, nan, 0.3 m",
        ),
        (
            "0,0.1,0.2,0.3\n0.5,0.1,0.2,0.3\ninf,0.1,0.2,0.3\n",
            "row 2 (from 0) has t = inf s, x, y, z = 0.1, 0.2, 0.3 m",
        ),
    ],
    ids=["nan point", "inf time"],
)
def test_a_non_finite_row_of_a_path_file_is_named_with_the_file(tmp_path, rows, why):
    path = tmp_path / "path.csv"
    path.write_text("t,x,y,z\n" + rows)
    with pytest.raises(TrajectoryError) as err:
        load_path(path)
    assert str(err.value) == f"path file {path}: times and points must be finite; {why}"


def test_a_time_that_does_not_increase_is_named_with_the_file(tmp_path):
    path = tmp_path / "path.csv"
    path.write_text("t,x,y,z\n0,0.1,0.2,0.3\n0.5,0.1,0.2,0.3\n0.5,0.1,0.2,0.3\n")
    with pytest.raises(TrajectoryError) as err:
        load_path(path)
    assert str(err.value) == f"path file {path}: times must increase strictly; row 2 (from 0) has t = 0.5 s"


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_dated_log_name_taken_since_it_was_chosen_goes_to_the_next_free_one(tmp_path, overwrite):
    """Two `ltdm run` started in the same second chose the same dated name (checked, then created
    later): the second failed after its set-up, advising record.overwrite=true, which would
    have replaced the other run's log. A dated name taken meanwhile moves on to ``_1``, ``_2``
    and never replaces the file there, overwrite or not; a name the user gave still refuses."""
    from ltdm_bringup.runner import _open_recorder, default_log_path

    cfg = make_config(
        _values(**{"record.dir": str(tmp_path), "record.overwrite": overwrite, "record.name": ""})
    )
    path = default_log_path(cfg)
    path.write_bytes(b"the other run's log")
    path.with_name(f"{path.stem}_1.mcap").write_bytes(b"a third run's log")
    rec, got = _open_recorder(cfg, path, {"test": "race"}, dated=True)
    rec.close()
    assert got == path.with_name(f"{path.stem}_2.mcap")
    rec, again = _open_recorder(cfg, path.with_name(f"{path.stem}_1.mcap"), {}, dated=True)  # _1 taken
    rec.close()
    assert again == path.with_name(f"{path.stem}_3.mcap")  # not ..._1_1
    assert path.read_bytes() == b"the other run's log"
    assert got.read_bytes()[:8] == b"\x89MCAP0\r\n"  # this run's log, begun
    mine = tmp_path / "mine.mcap"
    mine.write_bytes(b"the user's own file")
    if overwrite:
        rec, got = _open_recorder(cfg, mine, {}, dated=False)
        rec.close()
        assert got == mine and mine.read_bytes() != b"the user's own file"
    else:
        with pytest.raises(BringupError, match="exists .pass --set record.overwrite=true"):
            _open_recorder(cfg, mine, {}, dated=False)


def test_a_ros_parameter_file_given_to_ltdm_run_says_where_it_belongs(capsys):
    """`ltdm run --config config/sim.yaml` said "unknown parameter
    'ltdm_sim.ros__parameters.mode'": the file is a node parameter file, for ltdm up."""
    sim_yaml = str(REPO / "ltdm_bringup" / "ltdm_bringup" / "config" / "sim.yaml")
    with pytest.raises(BringupError, match=r"is a ROS parameter file \(its nodes ltdm_sim, ltdm_controller"):
        load_yaml(sim_yaml)
    from ltdm_bringup import cli

    assert cli.main(["run", "--config", sim_yaml]) == 2
    line = _one_error_line(capsys.readouterr())
    assert "ltdm up --params-file" in line and "ros__parameters." not in line
