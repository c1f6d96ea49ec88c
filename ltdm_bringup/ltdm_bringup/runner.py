"""Whole experiments in one process, without ROS: the sim plant, a controller and the recorder.

The loop is the one the nodes run, with the plant called directly::

    f = session.on_measurement(m)     # controller side (ltdm_control.session)
    m = plant.step(f)                 # the MuJoCo arm (ltdm_sim.plant)

Configuration is one flat dict of dotted names (a YAML file flattened, then
``--set`` overrides): the controller side's names are those of
``ltdm_control.build.CONTROL_PARAMS``; the plant's are ``sim.<name>`` of
``ltdm_sim.sim_node.SIM_PARAMS``; ``record.*`` of :data:`RECORD_PARAMS`.
All three are validated before anything runs.
"""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from ltdm_msgs_py.errors import ParameterError
from ltdm_msgs_py.params import Param, ParamSet, did_you_mean, flatten

from . import BringupError, Terminated

#: Why a trial that Ctrl-C cuts short ended, as ``ltdm run`` and ``ltdm sweep`` record it.
INTERRUPT_REASON = "interrupted (Ctrl-C)"
#: Why a trial that SIGTERM cuts short ended (``timeout``, a job scheduler, ``docker stop``).
TERMINATE_REASON = "terminated (SIGTERM)"


RECORD_PARAMS = ParamSet(
    (
        Param("record.enabled", "bool", True, "record every control step to MCAP"),
        Param("record.dir", "string", "runs", "folder of the logs"),
        Param("record.name", "string", "", "log file name ('' = <controller>-<date>-<time>.mcap)"),
        Param("record.overwrite", "bool", False, "replace an existing log of the same name"),
    )
)


@dataclass
class RunConfig:
    """Validated configuration of one run."""

    control: dict[str, Any]
    sim: dict[str, Any]
    record: dict[str, Any]

    def as_metadata(self) -> dict[str, Any]:
        """Everything needed to repeat the run, for the log's metadata."""
        return {
            "controller": self.control["experiment.controller"],
            "control_params": json.dumps(self.control, sort_keys=True),
            "sim_params": json.dumps(self.sim, sort_keys=True),
            "model": "ltdm_sim embedded MJCF (generated from ltdm_msgs_py.arm)",
        }


def load_yaml(path: str | os.PathLike) -> dict[str, Any]:
    """A YAML config file flattened to dotted names (BringupError if unreadable)."""
    import yaml

    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise BringupError(f"cannot read config {p}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise BringupError(f"config {p} is not a text (YAML) file") from None
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        at = f" at line {where.line + 1}, column {where.column + 1}" if where is not None else ""
        why = getattr(exc, "problem", None) or "syntax error"
        raise BringupError(f"config {p} is not valid YAML{at}: {why}") from None
    if not isinstance(data, dict):
        raise BringupError(f"config {p}: expected a mapping at the top level")
    nodes = [k for k, v in data.items() if isinstance(v, dict) and "ros__parameters" in v]
    if nodes:  # `ltdm run --config config/sim.yaml`
        raise BringupError(
            f"config {p} is a ROS parameter file (its nodes {', '.join(map(str, nodes))} have "
            "ros__parameters): give it to `ltdm up --params-file`, or the nodes' --params-file; "
            "`ltdm run --config` takes a run config such as ltdm_bringup/ltdm_bringup/config/run.yaml"
        )
    return flatten(data)


@functools.cache
def yaml_loader() -> type:
    """PyYAML's SafeLoader read as rcl's parameter parser reads YAML: without timestamps
    (``2024-01-01`` stays that text, at any depth: a date-like log name is a string to rcl,
    and to ``--set`` here), and with a plain ``y``/``Y``/``n``/``N`` a bool, as rcl takes it
    (PyYAML took the text: ``record.name: y`` was a name to ``ltdm up`` and a bool, refused,
    to the node given the same file; a params review).
    """
    import re

    import yaml

    class RclLikeLoader(yaml.SafeLoader):
        pass

    RclLikeLoader.yaml_implicit_resolvers = {
        first: [(tag, rx) for tag, rx in resolvers if tag != "tag:yaml.org,2002:timestamp"]
        for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
    }
    RclLikeLoader.add_implicit_resolver("tag:ltdm,yn", re.compile(r"^(?:y|Y|n|N)$"), list("yYnN"))
    RclLikeLoader.add_constructor("tag:ltdm,yn", lambda loader, node: loader.construct_scalar(node) in "yY")
    return RclLikeLoader


def parse_scalar(text: str) -> Any:
    """The value of ``--set key=text``, the same for ``ltdm run`` and ``ltdm up``.

    YAML scalars and lists (``3`` an int, ``0.5`` a float, ``true`` a bool, ``[1, 2]`` a list);
    a date-like text stays text (:func:`yaml_loader`); an empty text, or one that is not
    valid YAML, is the text itself.
    """
    import yaml

    if not text.strip():
        return text
    try:
        return yaml.load(text, Loader=yaml_loader())  # noqa: S506 - a SafeLoader
    except yaml.YAMLError:
        return text


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``key=value`` strings to a dict; values parsed by :func:`parse_scalar`."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise BringupError(f"--set {item!r}: expected key=value")
        key, value = item.split("=", 1)
        out[key.strip()] = parse_scalar(value)
    return out


def make_config(values: dict[str, Any]) -> RunConfig:
    """Split and validate a flat dict into a :class:`RunConfig` (BringupError naming the bad value)."""
    from ltdm_control.build import CONTROL_PARAMS
    from ltdm_sim.sim_node import SIM_PARAMS

    known = (
        [p.name for p in CONTROL_PARAMS]
        + [f"sim.{p.name}" for p in SIM_PARAMS]
        + [p.name for p in RECORD_PARAMS]
    )
    control, sim, record = {}, {}, {}
    for key, value in values.items():
        if key not in known:
            gone = key.startswith("sim.") and SIM_PARAMS.removed_message(key[4:], key)
            if gone:
                raise BringupError(f"bad parameter: {gone}")
            hint = did_you_mean(key, known) or " (`ltdm params` lists them)"
            raise BringupError(f"bad parameter: unknown parameter {key!r}{hint}")
        if key.startswith("sim."):
            sim[key[4:]] = value
        elif key.startswith("record."):
            record[key] = value
        else:
            control[key] = value
    try:
        return RunConfig(
            CONTROL_PARAMS.validate(control),
            _validate_sim(SIM_PARAMS, sim),
            RECORD_PARAMS.validate(record),
        )
    except ParameterError as exc:
        raise BringupError(f"bad parameter: {exc}") from None


def _validate_sim(spec, sim: dict[str, Any]) -> dict[str, Any]:
    """``spec.validate(sim)``, its errors naming the parameters as the experiment does (``sim.*``)."""
    try:
        return spec.validate(sim)
    except ParameterError as exc:
        text = str(exc)
        for name in sim:
            if text.startswith(f"{name}:"):
                raise ParameterError(f"sim.{text}") from None
        raise


@dataclass
class RunResult:
    """What a run produced."""

    summaries: list[dict] = field(default_factory=list)
    log_path: Path | None = None
    interrupted: bool = False
    #: Interrupted by SIGTERM (:class:`Terminated`), not Ctrl-C.
    terminated: bool = False
    where: str = ""
    wall_time: float = 0.0
    steps: int = 0
    #: Simulated time of those steps (s): steps x the control period.
    sim_time: float = 0.0


class Progress:
    """A per-trial progress bar on a terminal (silent when not a TTY)."""

    def __init__(self, stream=None, width: int = 30) -> None:
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.width = width
        self._last = -1

    def update(self, label: str, fraction: float) -> None:
        if not self.tty:
            return
        n = int(fraction * self.width)
        if n == self._last:
            return
        self._last = n
        self.stream.write(f"\r{label} [{'#' * n}{'.' * (self.width - n)}] {fraction * 100:5.1f}%")
        self.stream.flush()

    def clear(self) -> None:
        if self.tty and self._last >= 0:
            self.stream.write("\r" + " " * (self.width + 40) + "\r")
            self.stream.flush()
        self._last = -1


def default_log_path(cfg: RunConfig, suffix: str = "") -> Path:
    """``record.dir``/``record.name`` (".mcap" added if missing), or a new dated name.

    A dated name that is taken (two runs in the same second) gets ``_1``, ``_2`` ...
    """
    folder = Path(cfg.record["record.dir"]).expanduser()  # "~/runs", as the controller node takes it
    name = cfg.record["record.name"]
    if name:
        return folder / (name if name.endswith(".mcap") else f"{name}.mcap")
    stem = f"{cfg.control['experiment.controller']}{suffix}-{time.strftime('%Y%m%d-%H%M%S')}"
    path, n = folder / f"{stem}.mcap", 1
    while path.exists():
        path, n = folder / f"{stem}_{n}.mcap", n + 1
    return path


def _open_recorder(cfg: RunConfig, path: Path, metadata: dict, dated: bool) -> tuple[Any, Path]:
    """The run's Recorder on ``path`` (created exclusively unless ``record.overwrite``), and its path.

    ``dated``: ``path`` is :func:`default_log_path`'s new dated name, not the user's: a run
    started in the same second that took it since (its check and this creation are apart) makes
    this one the next free ``_1``, ``_2`` ... instead of failing (with advice to overwrite a log
    that is not the user's to overwrite).
    """
    from ltdm_control.recording import Recorder

    from ltdm_control import ControlError

    overwrite = cfg.record["record.overwrite"] and not dated  # a dated name is never another's log
    if not dated and path.exists() and not overwrite:
        raise exists_error(path)
    # the dated stem and the number after it (default_log_path may have given ``<stem>_1``)
    stem, _, number = path.stem.rpartition("_")
    if not (dated and number.isdigit()):
        stem, number = path.stem, "0"
    n = int(number) + 1
    while True:
        try:
            return Recorder(path, metadata=metadata, overwrite=overwrite), path
        except ControlError:
            if not (dated and path.exists()):  # not the race: the Recorder's own reason
                raise
        path, n = path.with_name(f"{stem}_{n}.mcap"), n + 1


def exists_error(path: str | os.PathLike) -> BringupError:
    """The refusal of a file that exists, for ``record.overwrite`` false."""
    return BringupError(f"{path} exists (pass --set record.overwrite=true to replace it)")


def check_log_target(
    cfg: RunConfig, log_path: str | os.PathLike | None = None, suffix: str = ""
) -> Path | None:
    """The log :func:`run` of ``cfg`` writes (``log_path``, or :func:`default_log_path`), or
    None with recording off; refused (BringupError) as :func:`run` refuses it: a folder in its
    place, or a file there unless ``record.overwrite``."""
    if not cfg.record["record.enabled"]:
        return None
    path = Path(log_path) if log_path is not None else default_log_path(cfg, suffix)
    check_file_target(path, "the log")
    if path.exists() and not cfg.record["record.overwrite"]:
        raise exists_error(path)
    return path


def check_file_target(path: str | os.PathLike, what: str = "the file") -> None:
    """Refuse a folder where a file is to be written (``--out runs``), before anything runs.

    ``what``: the file, in the message (``"the log"``).
    """
    if Path(path).is_dir():
        raise BringupError(f"{path} is a folder: give a file path for {what}")


class _HeldInterrupt:
    """Ctrl-C (SIGINT) or SIGTERM while the loop runs is held until the loop's next ``on_every``
    (every 200 control steps, always between whole steps: never inside a trial's end, its
    learning update, a log write or a state file's save), then raised there (KeyboardInterrupt,
    :class:`Terminated` for SIGTERM). Raised inside a trial's end, the stop that followed found
    the controller's trial closed and failed ("end_trial without begin_trial", exit 2 and
    "after 0 iterations" for a trial the log holds complete; a README review). A second signal
    while one is held is raised at once (a loop that no longer reaches ``on_every``). Only in
    the main thread (where signal handlers run), else a no-op.
    """

    def __init__(self, session: Any) -> None:
        self.session = session
        self.held: int | None = None  # the signal held
        self._old: dict[int, Any] = {}

    @staticmethod
    def _error(signum: int) -> KeyboardInterrupt:
        import signal

        return Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()

    def _handler(self, signum, frame) -> None:
        if self.held is not None:
            raise self._error(signum)
        self.held = signum

    def raise_if_held(self) -> None:
        if self.held is not None:
            signum, self.held = self.held, None
            raise self._error(signum)

    def __enter__(self) -> _HeldInterrupt:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._old[signum] = signal.signal(signum, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        import signal

        for signum, old in self._old.items():
            signal.signal(signum, old if old is not None else signal.SIG_DFL)
        self._old.clear()
        if exc[0] is None and not self.session.finished:
            self.raise_if_held()  # the loop ended another way (not done): the interrupt counts


def run(
    cfg: RunConfig,
    *,
    controller: Any = None,
    log_path: str | os.PathLike | None = None,
    on_iteration: Callable[[dict], None] | None = None,
    progress: Progress | None = None,
    extra_metadata: dict[str, Any] | None = None,
    compiled: bool = True,
    trajectory: Any = None,
    log_suffix: str = "",
) -> RunResult:
    """Run the configured experiment on the sim plant; return summaries and the log's path.

    ``log_path``: the log (default :func:`default_log_path`, with ``log_suffix`` after the
    controller's name in a dated name, e.g. ``ltdm replay``'s "-replay5-0.000kg").

    ``compiled=False`` runs every step through the Python session and plant (the compiled
    segments of ``ltdm_control.session.drive`` off): the same results, slower.
    ``trajectory``: a prebuilt trajectory of these parameters (default: built here).

    Ctrl-C (KeyboardInterrupt) ends the run cleanly: the session is stopped, a trial in
    progress recorded as cut short for :data:`INTERRUPT_REASON`, the log is closed with
    every completed iteration readable, and ``RunResult.interrupted`` is set.

    Before anything runs, a folder given for the log, an existing log (unless
    ``record.overwrite``) and a learned-state path that cannot be written are refused.

    Raises:
        BringupError: the log could not be written (disk full ...): the session stopped at the
            first write that failed; the iterations that reached the file stay readable.
    """
    from ltdm_control.build import build_session, control_model
    from ltdm_control.controller import check_state_target
    from ltdm_control.session import drive
    from ltdm_sim.plant import ArmPlant
    from ltdm_sim.sim_node import plant_config_from_params

    from ltdm_control import ControlError

    try:
        plant_cfg = plant_config_from_params(cfg.sim)
    except ParameterError as exc:  # named as the config names it (sim.effects...), as _validate_sim does
        raise BringupError(f"bad parameter: sim.{exc}") from None
    plant = ArmPlant(plant_cfg)
    model = control_model(dt=plant_cfg.dt)
    result = RunResult()
    recorder = None

    def on_event(kind: str, payload: Any) -> None:
        if kind == "iteration":
            result.summaries.append(payload)
            if progress is not None:
                progress.clear()
            if on_iteration is not None:
                on_iteration(payload)

    t0 = time.perf_counter()
    # What is written during the run (the log, the learned state) is checked first, then
    # everything that can be refused (the trajectory, the controller) is built before the log
    # file is created: a refused run leaves no file behind and replaces none.
    path = check_log_target(cfg, log_path, log_suffix)
    if cfg.control["experiment.state_file"]:
        check_state_target(cfg.control["experiment.state_file"])
    session = build_session(
        cfg.control, model=model, on_event=on_event, controller=controller, trajectory=trajectory
    )
    session.check_start()  # what start() refuses (a state file at experiment.iterations), before the log
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BringupError(f"cannot create the log folder {path.parent}: {exc.strerror}") from None
        meta = cfg.as_metadata()
        meta.update(extra_metadata or {})
        recorder, path = _open_recorder(
            cfg, path, meta, dated=log_path is None and not cfg.record["record.name"]
        )
        session.recorder = recorder
        result.log_path = path
    try:
        m = plant.reset(np.asarray(session.q0))
        session.start()
        held = _HeldInterrupt(session)

        def show(steps: int) -> None:
            held.raise_if_held()
            if progress is not None and session.phase == "running":
                progress.update(f"iteration {session.k}", session.progress)

        with held:
            _, result.steps = drive(session, plant, m, every=200, on_every=show, compiled=compiled)
        result.sim_time = result.steps * plant_cfg.dt
    except KeyboardInterrupt as exc:
        result.interrupted = True
        result.terminated = isinstance(exc, Terminated)
        reason = TERMINATE_REASON if result.terminated else INTERRUPT_REASON
        if session is not None:
            result.where = f"iteration {session.k}, {session.phase}, sample {session._i} of {session.n}"
            # As the controller node's shutdown does: a trial in progress goes to the log as cut
            # short, with the reason (else the log just ends in it, as a killed run's does).
            try:
                session.stop(reason)
            except ControlError as err:
                session.error = session.error or f"{reason}: {err}"
        if progress is not None:
            progress.clear()
    finally:
        close_error = None
        if recorder is not None:
            try:
                recorder.close()
            except ControlError as exc:
                close_error = exc
        result.wall_time = time.perf_counter() - t0
    if session is not None and session.error:
        n = len(result.summaries)
        after = f"after {n} iteration{'' if n == 1 else 's'}"
        if result.log_path is None:
            raise BringupError(f"{session.error} ({after}; nothing was recorded: record.enabled=false)")
        raise BringupError(
            f"{session.error} ({after}; the log keeps those whose "
            "end reached the file before the failure: `ltdm analyze` lists them)"
        )
    if close_error is not None:
        raise BringupError(str(close_error))
    return result
