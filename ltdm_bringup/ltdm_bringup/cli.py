"""The ``ltdm`` command: whole experiments, sweeps, analysis, replay, and the nodes without launch.

    ltdm run      [--config FILE] [--controller C] [--iterations N] [--set key=value ...] [--out FILE]
    ltdm sweep    compare|load|replay [--config FILE] [--set ...] [--effects] [--out-dir DIR]
    ltdm analyze  FILE... [--plots DIR]
    ltdm replay   FILE --iteration K [--payload KG | --load-fraction F] [--out FILE]
    ltdm up       sim|arm [--set key=value ...]
    ltdm command  start|pause|resume|stop|reset-learning|enable|disable|estop|reset-estop|status
                  | send LINE   (the services and states of running nodes, without the ros2 CLI)
    ltdm params   (every parameter, the experiment's then each node's: name, type, default,
                  range, read-only, description)

Errors (missing or bad files, values out of range, unreachable paths) print
one line ``ltdm: error: ...`` and exit with status 2; Ctrl-C ends a run
cleanly (status 130; SIGTERM the same, 143) and says where it stopped.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from pathlib import Path

from ltdm_msgs_py.errors import LtdmError

from . import BringupError, interrupt_status, raise_terminated

DEFAULT_CONFIG = Path(__file__).with_name("config") / "run.yaml"
#: With --effects and no --config: the prototype's effects and the compensation matched to them.
PROTOTYPE_CONFIG = Path(__file__).with_name("config") / "prototype.yaml"


def _shown(path: Path) -> str:
    """``path`` relative to the working directory where it is below it (a checkout), else whole."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _err(msg: str) -> int:
    print(f"ltdm: error: {msg}", file=sys.stderr)
    return 2


#: With --effects and a --config: the keys of prototype.yaml matched to its effects (these
#: prefixes), which the config's own values override.
MATCHED_TO_EFFECTS = ("compensation.", "cmc.")


def _values(args) -> dict:
    """The experiment's flat parameters from ``args``: the config (``--config``; else run.yaml,
    or prototype.yaml with ``--effects``), then ``--controller``, ``--iterations``, ``--effects``,
    ``--set``. ``--effects`` with a ``--config`` also takes prototype.yaml's compensation and CMC
    gains (:data:`MATCHED_TO_EFFECTS`) where the config sets none: without them the effects
    make the arm fall, and the run would not say why."""
    from .runner import load_yaml, parse_overrides

    effects = getattr(args, "effects", False)
    default = PROTOTYPE_CONFIG if effects else DEFAULT_CONFIG
    path = args.config or (default if default.exists() else None)
    values = load_yaml(path) if path else {}
    if effects and args.config:
        matched = {k: v for k, v in load_yaml(PROTOTYPE_CONFIG).items() if k.startswith(MATCHED_TO_EFFECTS)}
        values = {**matched, **values}
    if getattr(args, "controller", None):
        values["experiment.controller"] = args.controller
    if getattr(args, "iterations", None) is not None:
        values["experiment.iterations"] = args.iterations
    if getattr(args, "effects", False):
        values["sim.effects.preset"] = "prototype"
    values.update(parse_overrides(args.set or []))
    _refuse_node_only(values)
    return values


def _refuse_node_only(values: dict) -> None:
    """A ``sim.*`` parameter of the sim node's ROS loop (``sim.mode``, ...) given to a run,
    sweep or replay, which step the plant themselves: refused (it was taken and ignored)."""
    from ltdm_sim.sim_node import NODE_ONLY_PARAMS

    given = sorted(k for k in values if k.startswith("sim.") and k[4:] in NODE_ONLY_PARAMS)
    if given:
        raise BringupError(
            f"bad parameter: {', '.join(given)}: the sim node's (`ltdm up sim`, its ROS loop); "
            "ltdm run, sweep and replay step the plant themselves and do not use "
            f"{'them' if len(given) > 1 else 'it'}"
        )


def _print_summary(s: dict) -> None:
    print(
        f"iteration {s['k']:4d}  mean {s['mean_mm']:8.3f} mm  rms {s['rms_mm']:8.3f} mm  "
        f"max {s['max_mm']:8.3f} mm  ({s['mean_pct']:.3f} % of the arm)",
        flush=True,
    )


def _finish(result, analyze_plots: Path | None = None) -> int:
    from ltdm_control.analysis import analyze

    if result.interrupted:
        where = f" in {result.where}" if result.where else ""
        kept = (
            f"every completed iteration is in {result.log_path}"
            if result.log_path is not None
            else "nothing was recorded (record.enabled=false)"
        )
        print(f"{'terminated' if result.terminated else 'interrupted'}{where}; {kept}", file=sys.stderr)
        return 143 if result.terminated else 130
    if result.log_path is not None and result.summaries:
        report = analyze([result.log_path])
        print()
        print(report.table())
        if analyze_plots is not None:
            pngs = report.plots(analyze_plots)
            print(f"plots: {', '.join(str(p) for p in pngs)}")
        print(f"log: {result.log_path}")
    rate = f", {result.sim_time / result.wall_time:.1f}x real time" if result.wall_time > 0 else ""
    print(
        f"{result.steps} control steps ({result.sim_time:.1f} s simulated) in "
        f"{result.wall_time:.1f} s wall time{rate}, set-up included"
    )
    return 0


def cmd_run(args) -> int:
    from .runner import Progress, check_log_target, make_config, run

    values = _values(args)
    cfg = make_config(values)
    c = cfg.control
    _check_recording(args, cfg.record["record.enabled"])
    if args.out:
        check_log_target(cfg, args.out)  # a refused --out before the header that says what runs
    if args.plots:
        _make_folder(Path(args.plots))  # before the run, not after it
    print(
        f"ltdm run: {c['experiment.controller']}, {c['experiment.iterations']} "
        f"iteration{'' if c['experiment.iterations'] == 1 else 's'} "
        f"of {cfg.control['trajectory.duration'] * cfg.control['trajectory.fraction']:.1f} s, "
        f"payload {cfg.sim['payload']:.3f} kg, effects {_effects_text(values, cfg.sim)}",
        flush=True,
    )
    result = run(
        cfg,
        log_path=args.out,
        on_iteration=_print_summary,
        progress=Progress(),
        compiled=not args.step_by_step,
    )
    plots = Path(args.plots) if args.plots else None
    if plots is None and result.log_path is not None:
        plots = result.log_path.with_suffix("")
        if plots == result.log_path:  # a log name without .mcap: the folder cannot have its name
            plots = result.log_path.with_name(result.log_path.name + "_plots")
    return _finish(result, plots)


def _effects_text(values: dict, sim: dict) -> str:
    """The effects preset, and each ``sim.effects.*`` the config or --set gave beside it
    (``none + latency_steps=2``: an effect on although the preset says none)."""
    given = sorted(
        k[len("sim.effects.") :] for k in values if k.startswith("sim.effects.") and k != "sim.effects.preset"
    )
    extra = ", ".join(f"{k}={sim[f'effects.{k}']}" for k in given)
    return sim["effects.preset"] + (f" + {extra}" if extra else "")


def _check_recording(args, enabled: bool) -> None:
    """--out and --plots need a log: refuse them, before any run, when recording is off."""
    if enabled:
        return
    for flag, value in (("--out", args.out), ("--plots", args.plots)):
        if value:
            raise BringupError(
                f"{flag} {value} with record.enabled=false: nothing would be written there "
                "(the plots are drawn from the log)"
            )


def _make_folder(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BringupError(f"cannot create the plots folder {path}: {exc.strerror or exc}") from None


def cmd_analyze(args) -> int:
    from ltdm_control.analysis import analyze

    report = analyze([Path(p) for p in args.files])
    for path, why in report.incomplete:  # listed in the table, nothing scored: a warning, not an error
        print(f"ltdm: warning: {path}: {why}", file=sys.stderr)
    print(report.table())
    if args.plots:
        for p in report.plots(Path(args.plots)):
            print(f"plot: {p}")
    return 0


def cmd_replay(args) -> int:
    from ltdm_msgs_py.errors import ParameterError

    from .replay import replay
    from .runner import RECORD_PARAMS, load_yaml, parse_overrides

    # Only what the user says overrides the log's own parameters (not the default config).
    values = load_yaml(args.config) if args.config else {}
    values.update(parse_overrides(args.set or []))
    _refuse_node_only(values)
    if args.plots:  # before the replay, not after it (as cmd_run does)
        try:
            record = RECORD_PARAMS.validate({k: v for k, v in values.items() if k.startswith("record.")})
        except ParameterError:
            record = {"record.enabled": False}  # replay() refuses the value, naming it
        if record["record.enabled"]:  # else replay() refuses --plots: no folder made for it
            _make_folder(Path(args.plots))
    result = replay(
        Path(args.file),
        args.iteration,
        payload=args.payload,
        load_fraction=args.load_fraction,
        out=args.out,
        overrides=values,
        on_iteration=_print_summary,
        needs_log=" and ".join(f for f, v in (("--out", args.out), ("--plots", args.plots)) if v),
    )
    return _finish(result, Path(args.plots) if args.plots else None)


def cmd_sweep(args) -> int:
    from .sweep import sweep

    return sweep(args.study, _values(args), Path(args.out_dir), replay_iteration=args.replay_iteration)


def cmd_up(args) -> int:
    from .up import main_up

    return main_up([args.target, *args.rest])


def _param_line(prefix: str, p) -> str:
    """One ``ltdm params`` line: name, type, range or choices, read-only, default, meaning."""
    rng = ""
    if p.min is not None or p.max is not None:
        rng = f" [{p.min}, {p.max}]"
    if p.choices:
        rng = f" {{{'|'.join(p.choices)}}}"
    if p.length is not None:
        rng += f", exactly {p.length} values"
    ro = " (read-only)" if p.read_only else ""
    return f"{prefix}{p.name} ({p.type}{rng}{ro}) = {p.default!r}: {p.description}"


def param_groups() -> list[tuple[str, str, object]]:
    """What ``ltdm params`` lists: (heading, name prefix, ParamSet) per group (ROS-free imports).

    First the experiment's parameters (``ltdm run``, ``sweep``, ``replay``: ``--config``,
    ``--set``), then those of each node under the names its parameter file and ``ltdm up
    --set node:name=value`` use: the controller node's own (it also declares the experiment's
    unprefixed ones, under the same names), the sim node's (the experiment's ``sim.*`` without
    the prefix) and the driver node's.
    """
    from ltdm_control.build import CONTROL_PARAMS
    from ltdm_control.controller_node import NODE_PARAMS
    from ltdm_driver.params import DRIVER_PARAMS
    from ltdm_msgs_py.params import ParamSet
    from ltdm_sim.sim_node import NODE_ONLY_PARAMS, SIM_PARAMS

    from .runner import RECORD_PARAMS
    from .up import CONTROLLER_NODE, DRIVER_NODE, SIM_NODE

    plant = ParamSet(tuple(p for p in SIM_PARAMS.params if p.name not in NODE_ONLY_PARAMS))
    return [
        ("# the experiment: ltdm run, sweep, replay (--config FILE, --set NAME=VALUE)", "", CONTROL_PARAMS),
        ("", "sim.", plant),
        ("", "", RECORD_PARAMS),
        (
            f"# controller_node (node {CONTROLLER_NODE}; ltdm up --set {CONTROLLER_NODE}:NAME=VALUE): "
            "its own parameters below (record.* among them, with the node's own defaults), and every "
            "other experiment parameter above but sim.*, under the same name",
            "",
            NODE_PARAMS,
        ),
        (
            f"# sim_node (node {SIM_NODE}; ltdm up sim --set {SIM_NODE}:NAME=VALUE): "
            "the experiment's sim.* parameters, named without 'sim.'",
            "",
            SIM_PARAMS,
        ),
        (
            f"# driver_node (node {DRIVER_NODE}; ltdm up arm --set {DRIVER_NODE}:NAME=VALUE)",
            "",
            DRIVER_PARAMS,
        ),
    ]


def cmd_params(args) -> int:
    for heading, prefix, pset in param_groups():
        if heading:
            print(heading)
        for p in pset:
            print(_param_line(prefix, p))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="ltdm", description="LTDM-Arm experiments: run, sweep, analyze, replay, up."
    )
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p, default=None):
        if default is None:
            default = f"{_shown(DEFAULT_CONFIG)}; with --effects {_shown(PROTOTYPE_CONFIG)}"
        p.add_argument("--config", help=f"YAML config (default: {default})")
        p.add_argument(
            "--set",
            action="append",
            metavar="KEY=VALUE",
            help="override parameters (see `ltdm params`): the words with '=' after it, up to the "
            "first without (`--set a=1 b=2 FILE`); repeatable, the last value of a key wins",
        )

    p = sub.add_parser("run", help="one experiment on the MuJoCo arm, recorded to MCAP")
    common(p)
    p.add_argument("--controller", choices=("ddilc", "cmc", "pid", "pilc"))
    p.add_argument("--iterations", type=int)
    p.add_argument(
        "--effects",
        action="store_true",
        help="hardware-like effects on: the prototype preset, with config/prototype.yaml's "
        "compensation and CMC gains (without --config: prototype.yaml whole; with one: where it sets none)",
    )
    p.add_argument("--out", help="log file (default: record.dir/<controller>-<time>.mcap)")
    p.add_argument("--plots", help="folder for the PNG plots (default: next to the log)")
    p.add_argument(
        "--step-by-step",
        action="store_true",
        help="every control step through the Python session and plant, no compiled segments "
        "(the same results, about half the speed; for debugging and comparison)",
    )
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "sweep",
        help="the paper's studies, one command each",
        description="compare: DDILC and P-type ILC for the iterations, CMC and the nonlinear PID for one "
        "trial each, on one path; load: closed-loop DDILC under 0, 5, ..., 30 % of the 2.5 kg rated load; "
        "replay: DDILC unloaded, then open-loop replays of its iteration k under those loads. One log per "
        "condition in --out-dir/<study>/, the table printed and written to --out-dir/<study>.md. With N "
        "iterations (--iterations; run.yaml: 10) of 60 s trials: compare 2N+2 trials, load 7N, replay N+7; "
        "each about 50 MB of log; a DDILC or P-type ILC trial takes about 2 s on 2 cores (compiled), "
        "compare's CMC and PID trials, step by step, tens of seconds (CMC up to ~1.5 min). Shorter: "
        "--iterations 5 --set trajectory.duration=10.",
    )
    common(p)
    p.add_argument("study", choices=("compare", "load", "replay"))
    p.add_argument("--iterations", type=int)
    p.add_argument("--effects", action="store_true", help="as for `ltdm run --effects`")
    p.add_argument("--replay-iteration", type=int, default=None, help="replay: iteration k to replay")
    p.add_argument(
        "--out-dir", default="runs/sweep", help="where the logs and tables go (default runs/sweep)"
    )
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser(
        "analyze",
        help="tables (and, of trials cut short, when and why) and plots from logs (ours, or ros2 bag "
        "record MCAP/sqlite3)",
        description="Per-iteration error tables (mean, rms, max in mm, % of the arm) of each log, the "
        "trials cut short with when and why, the driver's state changes and any damage, and with --plots "
        "PNG plots. Takes this suite's MCAP logs (ltdm run, ltdm up, sweeps) and rosbag2 bags of its "
        "topics from `ros2 bag record`: a .mcap file, or a bag folder (metadata.yaml with mcap or sqlite3 "
        "files). A truncated or damaged log keeps the trials it has, and says so.",
    )
    p.add_argument("files", nargs="+", help="logs: .mcap files or rosbag2 bag folders")
    p.add_argument("--plots", help="write PNG plots into this folder")
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("replay", help="drive the sim open loop with the activations of iteration k")
    common(p, default="none: the log's own parameters; a config or --set overrides them")
    p.add_argument("file")
    p.add_argument("--iteration", type=int, required=True)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--payload", type=float, help="mass at the hand (kg)")
    g.add_argument("--load-fraction", type=float, help="payload as a fraction of the 2.5 kg rated load")
    p.add_argument("--out", help="log file of the replay")
    p.add_argument("--plots")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("up", help="start the nodes in one rclpy process (where `launch` is missing)")
    p.add_argument("target", choices=("sim", "arm"))
    p.add_argument("rest", nargs=argparse.REMAINDER, help="name:=value, --set node:param=value, ... (see -h)")
    p.set_defaults(func=cmd_up)

    p = sub.add_parser(
        "command",
        help="call a running experiment's or arm's services (start, pause, estop, status, ...) "
        "without the ros2 CLI; see `ltdm command -h`",
        add_help=False,
    )
    p.add_argument("rest", nargs=argparse.REMAINDER)

    p = sub.add_parser("params", help="list every parameter")
    p.set_defaults(func=cmd_params)
    return ap


def split_set_values(argv: list[str]) -> list[str]:
    """``--set a=1 b=2 FILE`` as ``--set=a=1 --set=b=2 FILE``: the words after ``--set`` that hold
    a ``=`` (and are no option) are its values; the first one without is the next argument.

    argparse's ``nargs="+"`` took every word up to the next option, so ``ltdm replay --set k=v
    FILE`` lost its FILE to ``--set``. ``--set`` with no such word is left to argparse (its error,
    or a value without ``=`` that the overrides then refuse). ``ltdm up`` parses its own words.
    """
    if argv[:1] == ["up"]:
        return list(argv)
    out: list[str] = []
    i = 0
    while i < len(argv):
        word = argv[i]
        i += 1
        if word != "--set":
            out.append(word)
            continue
        start = i
        while i < len(argv) and "=" in argv[i] and not argv[i].startswith("-"):
            out.append(f"--set={argv[i]}")
            i += 1
        if i == start:
            out.append(word)
    return out


def _interrupt_in(exc: BaseException) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt (or :class:`~ltdm_bringup.Terminated`) in ``exc``'s chain of
    causes and contexts, or None."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if threading.current_thread() is threading.main_thread():
        # SIGTERM (``timeout``, a job scheduler) ends a command as Ctrl-C does: cleanly, with a
        # finished log (its default action kills the process, and a log ends mid-chunk). ``ltdm
        # up`` and a run's loop put their own handlers on meanwhile.
        signal.signal(signal.SIGTERM, raise_terminated)
    try:
        if argv[:1] == ["up"] and any(a in ("-h", "--help") for a in argv[1:]):
            from .up import main_up  # its own parser: `ltdm up -h` lists its options

            rc = main_up(argv[1:])
        elif argv[:1] == ["command"]:
            from .command import main as main_command  # its own parser and exit statuses

            rc = main_command(argv[1:])
        else:
            args = build_parser().parse_args(split_set_values(argv))
            rc = int(args.func(args) or 0)
        sys.stdout.flush()  # here, not at the interpreter's exit: a reader gone is said below
        return rc
    except (KeyboardInterrupt, ImportError) as exc:
        # (a signal while a C extension initialises, ``import mujoco`` at start-up, comes out as
        # "ImportError: initialization failed", the KeyboardInterrupt in its context)
        signal_exc = _interrupt_in(exc)
        if signal_exc is None:
            raise
        status = interrupt_status(signal_exc)
        print("terminated" if status == 143 else "interrupted", file=sys.stderr)
        return status
    except BrokenPipeError:
        # The reader went away (`ltdm params | head`): as a command killed by SIGPIPE does, stop
        # quietly; stdout goes to /dev/null so that the interpreter's last flush cannot fail.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except (LtdmError, BringupError) as exc:
        return _err(str(exc))
    except OSError as exc:
        return _err(f"{exc.filename or ''}: {exc.strerror}" if exc.strerror else str(exc))


if __name__ == "__main__":
    sys.exit(main())
