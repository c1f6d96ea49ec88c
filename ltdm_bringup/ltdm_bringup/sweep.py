"""The paper's studies (sections 5.1-5.2), one command each.

* ``compare``: DDILC and P-type ILC for ``experiment.iterations`` trials,
  CMC and the nonlinear PID for one trial each (they do not learn), on the
  same path; the comparison table of their last iterations.
* ``load``: closed-loop DDILC under 0, 5, ..., 30 % of the 2.5 kg rated load
  (the controller does not know the load), each for ``experiment.iterations``.
* ``replay``: DDILC without load, then open-loop replay of iteration k's
  activations (default: the last) under the same loads.

Every run is a log ``out_dir/<study>/<label>.mcap``; the table is printed, then written
to ``out_dir/<study>.md``. ``--effects`` runs them with the prototype's
hardware-like effects.

The table has a row per condition, of its last iteration: the mean, RMS and max
end-effector error (mm), the mean error in % of the arm's length, the MSE (mm^2: the RMS
error squared) and "vs DDILC": DDILC's improvement over the row as the paper reports it
(section 5.1-2, "56.1 %" over CMC), ``100 * (1 - mean_DDILC / mean_row)`` (%) of the last
iterations' mean errors (``ltdm_control.analysis.improvement_pct``), positive where
DDILC's error is the smaller. The DDILC reference is the study's first DDILC run, ``ref``
in its row and named in the column's head where it is not plain ``ddilc``: ``ddilc``
(compare: "vs DDILC %"), ``ddilc-load00pct`` (load: the unloaded run's margin over each
load, "vs ddilc-load00pct %"), ``ddilc-learn`` (replay: the closed loop's margin over each
open-loop replay, "vs ddilc-learn %").

Every file a study writes is checked before its first run: a log or a per-condition state
file (below) that exists (unless ``record.overwrite=true``), a folder in a file's place, or
a table that cannot be written refuses the sweep before anything runs. An error during a
run (a log that cannot be written, a refused learned state, an unreachable path) or Ctrl-C
ends the sweep with the finished conditions' table printed and written: exit status 2 with
the error, or 130 (143 for SIGTERM).

Every condition learns from scratch. ``experiment.state_file`` set (to any path) gives each
closed-loop condition a state file of its own, ``out_dir/<study>/<label>.npz`` next to its
log, where its learned state is saved after every iteration; the file the setting names is
neither read nor written (one file shared by the conditions handed the first one's learning
on to the next, or refused it). With ``record.overwrite=true`` an existing ``<label>.npz``
is deleted when its condition starts. The open-loop replays learn nothing and keep no state.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

from ltdm_msgs_py.errors import LtdmError

from ltdm_msgs_py import arm

from . import BringupError, Terminated, interrupt_status


def _header(done: list[tuple[str, str, dict]]) -> tuple[str, str]:
    """The table's head; its last column names the DDILC run it is the margin of (``vs
    ddilc-load00pct %`` in a load study: DDILC unloaded against each row, DDILC too, which
    ``ltdm analyze``'s "vs DDILC" column never compares)."""
    ref = next((label for label, ctrl, _ in done if ctrl == "ddilc"), None)
    name = "DDILC" if ref in (None, "ddilc") else ref
    return (
        f"| run | last k | mean mm | rms mm | max mm | mean % | MSE mm^2 | vs {name} % |",
        "|---|---|---|---|---|---|---|---|",
    )


def _row(label: str, s: dict, vs_ddilc: str) -> str:
    """The row of a condition's last iteration summary ``s`` (mm, %; its MSE, mm^2, is rms^2)."""
    stats = " | ".join(f"{s[k]:.3f}" for k in ("mean_mm", "rms_mm", "max_mm", "mean_pct"))
    return f"| {label} | {s['k']} | {stats} | {s['rms_mm'] ** 2:.3f} | {vs_ddilc} |"


def _rows(done: list[tuple[str, str, dict]]) -> list[str]:
    """The rows of the finished conditions ``(label, controller, last summary)``, "vs DDILC"
    against the first DDILC one (``-`` without one, or where it is not a number)."""
    from ltdm_control.analysis import improvement_pct

    ref = next((s for _, ctrl, s in done if ctrl == "ddilc"), None)
    rows = []
    for label, _, s in done:
        if s is ref:
            vs = "ref"
        else:
            v = improvement_pct(ref["mean_mm"], s["mean_mm"]) if ref is not None else math.nan
            vs = f"{v:.1f}" if math.isfinite(v) else "-"
        rows.append(_row(label, s, vs))
    return rows


def _os_message(exc: OSError) -> str:
    return f"{exc.filename or ''}: {exc.strerror}" if exc.strerror else str(exc)


def _check_targets(files: list[Path], table: Path, overwrite: bool) -> None:
    """Refuse, before the first run, what would stop the sweep on its way: a file that
    exists (unless ``overwrite``), a folder in a file's place, a table that cannot be written."""
    from .runner import check_file_target, exists_error

    for path in files:
        check_file_target(path, "the sweep's file")
        if path.exists() and not overwrite:
            raise exists_error(path)
    try:
        with open(table, "a"):  # created if missing, never truncated here: it is written at the end
            pass
    except OSError as exc:
        raise BringupError(f"cannot write the table {table}: {exc.strerror or exc}") from None


def sweep(study: str, values: dict[str, Any], out_dir: Path, *, replay_iteration: int | None = None) -> int:
    """Run one study; print and write its table. Returns the exit status (0, or 130 on Ctrl-C, 143
    on SIGTERM).

    Raises:
        BringupError: the study refused before its first run (a bad value, a log that
            exists, a table that cannot be written), or an error stopped it during a run
            (raised after the finished conditions' table was printed and written).
    """
    from .cli import _print_summary
    from .replay import replay
    from .runner import Progress, exists_error, make_config, run

    if study not in ("compare", "load", "replay"):
        raise BringupError(f"unknown study {study!r} (compare, load, replay)")
    checked = make_config(values)
    if not checked.record["record.enabled"]:
        raise BringupError("ltdm sweep writes a log per run: record.enabled=false is not possible here")
    n = checked.control["experiment.iterations"]
    if study != "replay" and replay_iteration is not None:
        raise BringupError(
            f"--replay-iteration is for `ltdm sweep replay`; the {study} study replays nothing"
        )
    if study == "replay" and replay_iteration is not None:
        if not 0 <= replay_iteration < n:
            raise BringupError(
                f"--replay-iteration {replay_iteration}: the learning run has iterations 0..{n - 1} "
                f"(experiment.iterations = {n})"
            )
    folder = out_dir / study
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BringupError(f"cannot create {folder}: {exc.strerror}") from None
    overwrite = checked.record["record.overwrite"]  # validated: the string "false" is False
    own_state = bool(checked.control["experiment.state_file"])  # one per condition, see above

    # The closed-loop conditions (label, controller, values), each validated before the first run.
    loads = [(f"load{int(round(f * 100)):02d}pct", f * arm.RATED_LOAD) for f in arm.LOAD_FRACTIONS]
    plan: list[tuple[str, str, dict[str, Any]]] = []
    if study == "compare":
        for ctrl in ("ddilc", "pilc", "cmc", "pid"):
            vals = dict(values, **{"experiment.controller": ctrl})
            if ctrl in ("cmc", "pid"):
                vals["experiment.iterations"] = 1
            plan.append((ctrl, ctrl, vals))
    elif study == "load":
        for label, kg in loads:
            vals = dict(values, **{"experiment.controller": "ddilc", "sim.payload": kg})
            plan.append((f"ddilc-{label}", "ddilc", vals))
    else:
        vals = dict(values, **{"experiment.controller": "ddilc", "sim.payload": 0.0})
        plan.append(("ddilc-learn", "ddilc", vals))
    configs = []
    for label, ctrl, vals in plan:
        cfg = make_config(vals)
        cfg.record["record.overwrite"] = overwrite
        cfg.control["experiment.state_file"] = str(folder / f"{label}.npz") if own_state else ""
        configs.append((label, ctrl, cfg))
    targets = [folder / f"{label}.mcap" for label, _, _ in configs]
    targets += [Path(cfg.control["experiment.state_file"]) for _, _, cfg in configs if own_state]
    if study == "replay":  # the learning run's last iteration, unless told
        k_replay = n - 1 if replay_iteration is None else replay_iteration
        targets += [folder / f"replay{k_replay}-{label}.mcap" for label, _ in loads]
    table_path = out_dir / f"{study}.md"
    _check_targets(targets, table_path, overwrite)
    if own_state:
        print(
            f"ltdm sweep {study}: each condition keeps its learned state in {folder}/<label>.npz "
            f"(experiment.state_file {checked.control['experiment.state_file']} is not used)",
            flush=True,
        )

    done: list[tuple[str, str, dict]] = []  # label, controller, last iteration's summary

    def one(label: str, ctrl: str, cfg: Any) -> Any:
        path = folder / f"{label}.mcap"
        if path.exists() and not overwrite:  # checked before the first run; made since?
            raise exists_error(path)
        if own_state:  # checked before the first run: here only with record.overwrite=true
            Path(cfg.control["experiment.state_file"]).unlink(missing_ok=True)  # from scratch
        print(f"== {study}: {label}", flush=True)
        res = run(cfg, log_path=path, on_iteration=_print_summary, progress=Progress())
        if res.interrupted:
            raise Terminated if res.terminated else KeyboardInterrupt
        done.append((label, ctrl, res.summaries[-1]))
        return res

    def studies() -> None:
        results = [one(label, ctrl, cfg) for label, ctrl, cfg in configs]
        if study != "replay":
            return
        base = results[0]
        k = base.summaries[-1]["k"] if replay_iteration is None else replay_iteration
        from ltdm_control.logread import read_log

        learned = read_log(base.log_path, only={k}, strict=False)  # once for all the loads, that trial only
        for label, kg in loads:
            path = folder / f"replay{k}-{label}.mcap"
            if path.exists() and not overwrite:
                raise exists_error(path)
            print(f"== replay of iteration {k}: {label}", flush=True)
            res = replay(base.log_path, k, payload=kg, out=str(path), on_iteration=_print_summary,
                         overrides={"record.overwrite": overwrite}, loaded=learned)  # fmt: skip
            if res.interrupted:
                raise Terminated if res.terminated else KeyboardInterrupt
            done.append((f"replay{k}-{label}", "replay", res.summaries[-1]))

    interrupted = error = ""
    status = 130
    try:
        studies()
    except KeyboardInterrupt as exc:
        # The finished conditions still get their table; the cut one keeps its log (every
        # completed iteration readable), which a rerun will not overwrite unasked.
        status = interrupt_status(exc)
        how = "terminated" if status == 143 else "interrupted"
        interrupted = f"{how} after {len(done)} condition(s); the one running then kept its log"
    except (LtdmError, OSError) as exc:
        # An error, the same: the finished conditions' results are not thrown away.
        error = str(exc) if isinstance(exc, LtdmError) else _os_message(exc)
    stopped = interrupted or (error and f"stopped by an error after {len(done)} condition(s): {error}")
    table = "\n".join(
        [
            f"# ltdm sweep {study}",
            "",
            *_header(done),
            *_rows(done),
            "",
            *([f"({stopped})", ""] if stopped else []),
        ]
    )
    print()
    print(table)  # first: if the table cannot be written, the results are still on the screen
    write_error = ""
    try:
        table_path.write_text(table)
    except OSError as exc:
        write_error = f"cannot write the table {table_path}: {exc.strerror or exc}"
    print(f"logs in {folder}" + ("" if write_error else f", table in {table_path}"))
    if interrupted:
        print(f"ltdm sweep {study}: {interrupted}", file=sys.stderr)
        if write_error:
            print(f"ltdm: error: {write_error}", file=sys.stderr)
        return status
    if error:
        table_note = ", their table above" if done else ""
        error = f"ltdm sweep {study} stopped after {len(done)} condition(s){table_note}: {error}"
    if error or write_error:
        raise BringupError("; ".join(m for m in (error, write_error) if m))
    return 0
