"""`ltdm sweep`: what it refuses before the first run, what an error or a failed table write
keeps, the per-condition state files, and its table's MSE and "vs DDILC" columns.

Most tests stand a fake in for the runner (a run is then a few microseconds and an error can
be put exactly where a test needs it); the state files are tested on short real runs.
"""

from pathlib import Path

import pytest

pytest.importorskip("mujoco")
from ltdm_bringup.cli import main  # noqa: E402

from ltdm_bringup import BringupError  # noqa: E402
from ltdm_control import ControlError  # noqa: E402
from ltdm_msgs_py import arm  # noqa: E402

DEMO = str(Path(__file__).resolve().parents[1] / "ltdm_bringup" / "ltdm_bringup" / "config" / "demo.yaml")
TINY = ["--config", DEMO, "--set", "trajectory.duration=0.5", "experiment.return_mode=reset"]
LOAD_LABELS = [f"ddilc-load{int(round(f * 100)):02d}pct" for f in arm.LOAD_FRACTIONS]
#: The fake runs' last mean error per controller (mm): the paper's simulation (section 5.1-2).
PAPER_MEAN_MM = {"ddilc": 1.8, "pilc": 2.0, "cmc": 4.1, "pid": 8.0}


@pytest.fixture
def fake_run(monkeypatch):
    """The runner replaced by a fake: it writes a stub log and returns one summary per iteration.

    ``fake_run.hook(cfg, log_path)`` runs first in every call (raise there to fail a run);
    ``fake_run.calls`` lists the configs run.
    """
    from ltdm_bringup import runner

    class Fake:
        calls: list = []

        @staticmethod
        def hook(cfg, log_path):
            pass

    def run(cfg, *, log_path=None, on_iteration=None, progress=None, **kw):
        Fake.calls.append(cfg)
        Fake.hook(cfg, Path(log_path))
        Path(log_path).write_bytes(b"stub log")
        mean = PAPER_MEAN_MM[cfg.control["experiment.controller"]] * (1 + cfg.sim["payload"])
        res = runner.RunResult(log_path=Path(log_path))
        for k in range(cfg.control["experiment.iterations"]):
            s = {"k": k, "mean_mm": mean, "rms_mm": 1.5 * mean, "max_mm": 3 * mean, "mean_pct": mean / 9.82}
            res.summaries.append(s)
            if on_iteration is not None:
                on_iteration(s)
        return res

    monkeypatch.setattr(runner, "run", run)
    return Fake


def test_a_quoted_false_overwrite_replaces_no_log(tmp_path, fake_run, capsys):
    """record.overwrite="false" (a string) is False, as `ltdm run` reads it: the log stays."""
    (tmp_path / "compare").mkdir()
    keep = tmp_path / "compare" / "ddilc.mcap"
    keep.write_bytes(b"precious")
    argv = ["sweep", "compare", "--iterations", "1", "--out-dir", str(tmp_path), *TINY]
    assert main([*argv, 'record.overwrite="false"']) == 2
    assert keep.read_bytes() == b"precious"
    assert "exists" in capsys.readouterr().err
    assert main([*argv, 'record.overwrite="true"']) == 0  # and the string "true" replaces it
    assert keep.read_bytes() == b"stub log"


def test_the_table_is_printed_before_it_is_written(tmp_path, fake_run, capsys):
    """A table that cannot be written at the end is still on the screen, and the exit says why."""
    table = tmp_path / "compare.md"

    def hook(cfg, log_path):
        if cfg.control["experiment.controller"] == "pid":  # the last condition
            table.unlink(missing_ok=True)
            table.mkdir()

    fake_run.hook = hook
    assert main(["sweep", "compare", "--iterations", "1", "--out-dir", str(tmp_path), *TINY]) == 2
    out, err = capsys.readouterr()
    for ctrl in PAPER_MEAN_MM:
        assert f"| {ctrl} | 0 | {PAPER_MEAN_MM[ctrl]:.3f} |" in out
    assert err.startswith("ltdm: error:") and str(table) in err


def test_every_target_is_checked_before_the_first_run(tmp_path, fake_run, capsys):
    """A later condition's log that exists, a folder in a log's place, or a table that cannot be
    written refuses the sweep before anything runs (it stopped at that condition, the finished
    ones' results not even in a table)."""
    argv = ["sweep", "load", "--iterations", "1", "--out-dir", str(tmp_path), *TINY]
    later = tmp_path / "load" / f"{LOAD_LABELS[2]}.mcap"
    later.parent.mkdir()
    later.write_bytes(b"precious")
    assert main(argv) == 2
    assert str(later) in capsys.readouterr().err and not fake_run.calls
    assert (
        sorted(p.name for p in later.parent.iterdir()) == [later.name] and later.read_bytes() == b"precious"
    )
    later.unlink()
    later.mkdir()  # a folder: not replaced, even when asked to overwrite
    assert main([*argv, "record.overwrite=true"]) == 2
    assert "is a folder" in capsys.readouterr().err and not fake_run.calls
    later.rmdir()
    (tmp_path / "load.md").mkdir()  # the table cannot be written
    assert main(argv) == 2
    assert "cannot write the table" in capsys.readouterr().err and not fake_run.calls
    (tmp_path / "load.md").rmdir()
    replay_log = tmp_path / "replay" / "replay2-load30pct.mcap"  # the replays' logs too (k = 2)
    replay_log.parent.mkdir()
    replay_log.write_bytes(b"precious")
    assert main(["sweep", "replay", "--iterations", "3", "--out-dir", str(tmp_path), *TINY]) == 2
    assert str(replay_log) in capsys.readouterr().err and not fake_run.calls


@pytest.mark.parametrize(
    "error",
    [
        lambda: BringupError("recording failed, experiment stopped: [Errno 28] No space left on device"),
        lambda: ControlError("ddilc: the state file was refused"),
        lambda: OSError(28, "No space left on device", "x.mcap"),
    ],
    ids=["BringupError", "ControlError", "OSError"],
)
def test_an_error_partway_keeps_the_finished_conditions_table(tmp_path, fake_run, capsys, error):
    """The package's errors (and OSError) end the sweep as Ctrl-C does: the finished
    conditions' table printed and written; then the error, exit status 2."""

    def hook(cfg, log_path):
        if log_path.stem == LOAD_LABELS[2]:
            raise error()

    fake_run.hook = hook
    assert main(["sweep", "load", "--iterations", "1", "--out-dir", str(tmp_path), *TINY]) == 2
    out, err = capsys.readouterr()
    table = (tmp_path / "load.md").read_text()
    for label in LOAD_LABELS[:2]:
        assert f"| {label} |" in table and f"| {label} |" in out
    assert f"| {LOAD_LABELS[2]} |" not in table
    assert "(stopped by an error after 2 condition(s): " in table
    assert err.startswith("ltdm: error: ltdm sweep load stopped after 2 condition(s)")
    assert "No space left on device" in err or "the state file was refused" in err
    assert len(fake_run.calls) == 3  # nothing after the error


def test_each_condition_learns_from_scratch_into_a_state_file_of_its_own(tmp_path, capsys):
    """experiment.state_file set: every condition keeps its own <label>.npz next to its log (a
    shared file handed the first condition's learning to the second, which then refused it);
    the file named is not touched. Real, short runs."""
    import numpy as np

    shared = tmp_path / "shared.npz"
    argv = ["sweep", "compare", "--iterations", "2", "--out-dir", str(tmp_path), *TINY]
    argv += [f"experiment.state_file={shared}"]
    assert main(argv) == 0, capsys.readouterr().err
    folder = tmp_path / "compare"
    assert f"learned state in {folder}/<label>.npz (experiment.state_file {shared} is not used)" in (
        capsys.readouterr().out
    )
    assert not shared.exists()
    for ctrl, iterations in (("ddilc", 2), ("pilc", 2), ("cmc", 1), ("pid", 1)):
        with np.load(folder / f"{ctrl}.npz") as state:
            assert str(state["controller"]) == ctrl and int(state["iteration"]) == iterations
    table = (tmp_path / "compare.md").read_text()
    assert "| pilc | 1 |" in table and "| cmc | 0 |" in table  # pilc ran its 2 trials, k = 0, 1
    # a second sweep: the state files are refused like the logs, and replaced when asked
    for log in folder.glob("*.mcap"):
        log.unlink()
    assert main(argv) == 2
    assert f"{folder / 'ddilc.npz'} exists" in capsys.readouterr().err
    assert main([*argv, "record.overwrite=true"]) == 0  # not "already at 2 iterations"
    with np.load(folder / "ddilc.npz") as state:
        assert int(state["iteration"]) == 2


def test_the_table_has_the_mse_and_ddilcs_margin_over_each_row(tmp_path, fake_run):
    """MSE = rms^2 (mm^2); "vs DDILC" = 100 (1 - DDILC's mean / the row's mean), computed: on the
    paper's simulated means it gives the paper's margins (56.1 % over CMC, 77.5 % over the PID)."""
    assert main(["sweep", "compare", "--iterations", "2", "--out-dir", str(tmp_path), *TINY]) == 0
    lines = (tmp_path / "compare.md").read_text().splitlines()
    assert lines[2] == "| run | last k | mean mm | rms mm | max mm | mean % | MSE mm^2 | vs DDILC % |"
    rows = {r.split("|")[1].strip(): [c.strip() for c in r.split("|")[2:-1]] for r in lines[4:8]}
    for ctrl, mean in PAPER_MEAN_MM.items():
        assert rows[ctrl][5] == f"{(1.5 * mean) ** 2:.3f}"
    assert [rows[c][6] for c in PAPER_MEAN_MM] == ["ref", "10.0", "56.1", "77.5"]
    assert [rows[c][0] for c in PAPER_MEAN_MM] == ["1", "1", "0", "0"]  # last k
    # load: against the unloaded DDILC (the fake's error grows as 1 + payload in kg)
    assert main(["sweep", "load", "--iterations", "1", "--out-dir", str(tmp_path), *TINY]) == 0
    lines = (tmp_path / "load.md").read_text().splitlines()
    assert lines[2].endswith("| MSE mm^2 | vs ddilc-load00pct % |")  # DDILC against DDILC: said so
    vs = [r.split("|")[-2].strip() for r in lines[4 : 4 + len(LOAD_LABELS)]]
    expect = [100 * (1 - 1 / (1 + f * arm.RATED_LOAD)) for f in arm.LOAD_FRACTIONS[1:]]
    assert vs == ["ref", *(f"{v:.1f}" for v in expect)]


def test_without_a_finished_ddilc_run_the_margin_column_says_so(tmp_path, fake_run, capsys):
    def hook(cfg, log_path):
        if cfg.control["experiment.controller"] == "ddilc":
            raise BringupError("refused")

    fake_run.hook = hook
    assert main(["sweep", "compare", "--iterations", "1", "--out-dir", str(tmp_path), *TINY]) == 2
    assert "(stopped by an error after 0 condition(s): refused)" in (tmp_path / "compare.md").read_text()
    assert (
        capsys.readouterr().err == "ltdm: error: ltdm sweep compare stopped after 0 condition(s): refused\n"
    )
    fake_run.hook = lambda cfg, log_path: None
    from ltdm_bringup.sweep import _rows

    s = {"k": 0, "mean_mm": 4.1, "rms_mm": 5.0, "max_mm": 9.0, "mean_pct": 0.4}
    assert _rows([("cmc", "cmc", s)]) == ["| cmc | 0 | 4.100 | 5.000 | 9.000 | 0.400 | 25.000 | - |"]


@pytest.mark.parametrize("study", ["compare", "load"])
def test_replay_iteration_is_refused_by_the_studies_that_replay_nothing(tmp_path, fake_run, capsys, study):
    """`--replay-iteration 3` was silently ignored by compare and load."""
    fake_run.calls.clear()
    argv = ["sweep", study, "--iterations", "1", "--replay-iteration", "3", "--out-dir", str(tmp_path), *TINY]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("ltdm: error:") and "--replay-iteration is for `ltdm sweep replay`" in err
    assert fake_run.calls == [] and not (tmp_path / study).exists()  # refused before anything ran
