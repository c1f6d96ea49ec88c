"""rclpy glue for the plain-data specs (imports rclpy lazily, inside functions).

* :func:`qos_profile` turns a :class:`~ltdm_msgs_py.topics.QosSpec` into an
  ``rclpy.qos.QoSProfile``;
* :func:`declare_params` declares a :class:`~ltdm_msgs_py.params.ParamSet` on a
  node with full ParameterDescriptors and returns the values;
* :func:`param_callback` builds the on-set-parameters callback that validates
  with ``Param.validate``, so every node rejects a bad value with the same
  reason the ROS-free runner gives;
* :func:`freeze_startup_heap` keeps the cyclic garbage collector's full
  collections from pausing a running node for tens of milliseconds.
"""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from .errors import LtdmError, ParameterError
from .params import ParamSet, did_you_mean
from .topics import QosSpec

_INT64 = (-(2**63), 2**63 - 1)


def qos_profile(spec: QosSpec):
    """``rclpy.qos.QoSProfile`` of a QosSpec."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    try:
        return QoSProfile(
            reliability={
                "reliable": ReliabilityPolicy.RELIABLE,
                "best_effort": ReliabilityPolicy.BEST_EFFORT,
            }[spec.reliability],
            durability={
                "volatile": DurabilityPolicy.VOLATILE,
                "transient_local": DurabilityPolicy.TRANSIENT_LOCAL,
            }[spec.durability],
            history={"keep_last": HistoryPolicy.KEEP_LAST, "keep_all": HistoryPolicy.KEEP_ALL}[spec.history],
            depth=spec.depth,
        )
    except KeyError as exc:
        raise ParameterError(f"QoS {spec}: unknown policy {exc}") from None


def _descriptor(p):
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

    ptype = {
        "bool": ParameterType.PARAMETER_BOOL,
        "int": ParameterType.PARAMETER_INTEGER,
        "double": ParameterType.PARAMETER_DOUBLE,
        "string": ParameterType.PARAMETER_STRING,
        "double_array": ParameterType.PARAMETER_DOUBLE_ARRAY,
        "string_array": ParameterType.PARAMETER_STRING_ARRAY,
    }[p.type]
    d = ParameterDescriptor(name=p.name, type=ptype, description=p.description, read_only=p.read_only)
    constraints = []
    if p.min is not None or p.max is not None:
        if p.type == "int":
            lo = int(p.min) if p.min is not None else _INT64[0]
            hi = int(p.max) if p.max is not None else _INT64[1]
            d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=0)]
        elif p.type == "double":
            lo = float(p.min) if p.min is not None else -float("inf")
            hi = float(p.max) if p.max is not None else float("inf")
            d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
        if p.type == "double_array":  # ROS ranges do not apply to arrays: say it in text
            constraints.append(f"every element in [{p.min}, {p.max}]")
    if p.choices is not None:
        constraints.append("one of: " + ", ".join(p.choices))
    if p.length is not None:
        constraints.append(f"exactly {p.length} values")
    d.additional_constraints = "; ".join(constraints)
    return d


def param_callback(paramset: ParamSet, on_change: Callable[[dict[str, Any]], None] | None = None):
    """An ``add_on_set_parameters_callback`` callback validating with ``paramset``.

    Parameters not in ``paramset`` (``use_sim_time`` ...) pass untouched. When
    every value is valid, ``on_change(values)`` is called with the validated
    values by name; an LtdmError it raises rejects the change with its message.

    Returns:
        callable(list[rclpy.parameter.Parameter]) -> SetParametersResult(successful, reason).
    """

    def callback(params):
        from rcl_interfaces.msg import SetParametersResult

        values = {}
        for prm in params:
            spec = paramset.by_name.get(prm.name)
            if spec is None:
                continue
            if prm.value is None and spec.type.endswith("_array") and len(spec.default) == 0:
                values[prm.name] = []  # an empty array default is declared as "not set"
                continue
            try:
                values[prm.name] = spec.validate(prm.value)
            except ParameterError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        if values and on_change is not None:
            try:
                on_change(values)
            except LtdmError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True, reason="")

    return callback


def _ros_types():
    """Our spec types -> rclpy's ``Parameter.Type``."""
    from rclpy.parameter import Parameter

    return {
        "bool": Parameter.Type.BOOL,
        "int": Parameter.Type.INTEGER,
        "double": Parameter.Type.DOUBLE,
        "string": Parameter.Type.STRING,
        "double_array": Parameter.Type.DOUBLE_ARRAY,
        "string_array": Parameter.Type.STRING_ARRAY,
    }


def coerce_callback(paramset: ParamSet):
    """An ``add_pre_set_parameters_callback`` callback: a run-time value of another type than
    its parameter's (``10`` for a double, ``"true"`` for a bool) becomes the value the spec
    coerces it to, as :func:`declare_params` does for overrides at start and
    :meth:`ParamSet.validate` for the runner (rclpy refused ``ros2 param set ... 10`` for a
    double with "Wrong parameter type"). Only the type is changed here (:meth:`Param.coerce`):
    a value that has the wrong type and is out of range too (``payload 6``) reaches rclpy's
    range check and :func:`param_callback` as its parameter's type, and is refused for its
    range, not for its type (a params review: "expected 'Type.DOUBLE' got 'Type.INTEGER'" made
    integers look refused). A value the spec cannot coerce (``'abc'`` for a double) passes
    unchanged, and rclpy refuses its type.

    Returns:
        callable(list[rclpy.parameter.Parameter]) -> list[rclpy.parameter.Parameter].
    """
    from rclpy.parameter import Parameter

    types = _ros_types()

    def callback(params):
        out = []
        for prm in params:
            spec = paramset.by_name.get(prm.name)
            if spec is not None and prm.type_ not in (types[spec.type], Parameter.Type.NOT_SET):
                try:
                    prm = Parameter(prm.name, types[spec.type], spec.coerce(prm.value))
                except (ParameterError, TypeError, ValueError):
                    pass  # refused below, with the reason
            out.append(prm)
        return out

    return callback


#: What :class:`PublisherWatch` advises by default (the tension command's).
ONE_COMMANDER = (
    "only one node should command the arm (a second controller, or a test publisher left running?)"
)


class PublisherWatch:
    """Says when more than one node publishes on a topic only one should (the tension command).

    Two controllers commanding one arm interleave their commands with no error anywhere: the
    lock-step sim steps on each, the driver applies the newest, so neither runs what either
    controller meant. :meth:`check` (from a node's diagnostics timer) warns through the node's
    logger when the count of publishers on ``topic`` rises above one, and says when it is one
    again; :attr:`count` is the latest count.
    """

    def __init__(
        self,
        node,
        topic: str,
        what: str = "commands",
        advice: str = ONE_COMMANDER,
    ) -> None:
        self.node, self.topic, self.what, self.advice = node, topic, what, advice
        self.count = 0

    def check(self) -> int:
        """Count the publishers now; say a change to or from more than one. The count."""
        try:
            n = self.node.count_publishers(self.topic)
        except Exception:  # noqa: BLE001 - the context is going down
            return self.count
        if n != self.count:
            log = self.node.get_logger()
            if n > 1:
                log.warning(f"{n} publishers on {self.topic}: their {self.what} interleave; {self.advice}")
            elif self.count > 1:
                log.info(f"{self.topic}: {n} publisher{'' if n == 1 else 's'} again")
            self.count = n
        return n


#: Parameters rclpy's Node declares itself (Jazzy: the TimeSource, the TypeDescriptionService).
RCLPY_PARAMS = ("use_sim_time", "start_type_description_service")


def declare_params(
    node,
    paramset: ParamSet,
    on_change: Callable[[dict[str, Any]], None] | None = None,
    *,
    later: Iterable[str] = (),
):
    """Declare every parameter of ``paramset`` on ``node``; return {name: value}.

    Each gets a ParameterDescriptor (type, description, read_only, integer or
    floating-point range from min/max, additional_constraints text for
    choices/length/array ranges). The validating :func:`param_callback` is
    registered *before* declaring, so launch-file overrides are checked too;
    ``on_change(values)`` is called for later changes only.

    An override of another type than the parameter's (``10`` for a double, ``2.0`` for an int,
    ``"true"`` for a bool) is coerced as :meth:`ParamSet.validate` coerces it for the runner,
    so a parameter file means the same to a node and to ``ltdm run``; so is a change at run
    time (:func:`coerce_callback`: ``ros2 param set /ltdm_controller trajectory.duration 10``).
    A run-time value outside a declared range is refused by rclpy's own descriptor check, before
    :func:`param_callback` sees it: the same values are refused, in rclpy's words.

    Every override the node got (its own sections of ``--params-file``: its name, ``/**``,
    ``/*``; ``-p``; ``parameter_overrides``) must then name a declared parameter: one of
    ``paramset``, one that rclpy itself declares (:data:`RCLPY_PARAMS`, ``use_sim_time`` ...),
    one the node declared before, or one of ``later`` (names the node declares after this
    call). rclpy ignores any other override, so a typo in a parameter file would silently
    leave the default in place (``ltdm up`` refuses the same file for the same reason). A
    section of another node never reaches this node's overrides: nodes sharing a YAML keep
    working.

    Raises:
        ParameterError: if an override (launch file, YAML) is invalid, with the reason, or
            names no parameter of the node.
    """
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
    from rclpy.parameter import Parameter

    ros_type = _ros_types()
    # The overrides rclpy read from the command line and parameter files (launch files, YAML).
    # A YAML ``duration: 10`` is an INTEGER that rclpy refuses for a DOUBLE parameter; the runner
    # (``ParamSet.validate``) coerces it. The node does the same: an override of another type is
    # validated by the spec, and declared as its coerced value, or refused with the spec's reason.
    overrides = getattr(node, "_parameter_overrides", None) or {}
    declared = []  # on_change only sees changes after the declaration (not the initial values)

    def changed(values):
        if declared and on_change is not None:
            on_change(values)

    node.add_on_set_parameters_callback(param_callback(paramset, changed))
    node.add_pre_set_parameters_callback(coerce_callback(paramset))
    values = {}
    for p in paramset:
        default = p.default
        if p.type.endswith("_array") and len(default) == 0:
            default = Parameter.Type.DOUBLE_ARRAY if p.type == "double_array" else Parameter.Type.STRING_ARRAY
        ignore_override = False
        override = overrides.get(p.name)
        if override is not None and override.type_ not in (ros_type[p.type], Parameter.Type.NOT_SET):
            default = p.validate(override.value)  # ParameterError: the spec's reason, as the runner says it
            ignore_override = True
        try:
            got = node.declare_parameter(p.name, default, _descriptor(p), ignore_override=ignore_override)
        except (InvalidParameterValueException, InvalidParameterTypeException) as exc:
            if override is not None:
                p.validate(override.value)  # ParameterError: the spec's reason, as the runner says it
            raise ParameterError(f"{p.name}: {exc}") from None
        value = got.value
        values[p.name] = p.validate(value if value is not None else p.default)
    later = tuple(later)
    known = {*RCLPY_PARAMS, *later}
    unknown = sorted(k for k in overrides if k not in known and not node.has_parameter(k))
    gone = [paramset.removed_message(k) for k in unknown if k in paramset.removed]
    if gone:
        raise ParameterError(f"{node.get_fully_qualified_name()}: {'; '.join(gone)}")
    if unknown:
        raise ParameterError(_unknown_message(node, unknown, [*paramset.by_name, *RCLPY_PARAMS, *later]))
    declared.append(True)
    return values


def _unknown_message(node, unknown: list[str], names: list[str]) -> str:
    """``node``'s refusal of the overrides ``unknown``, with the nearest of ``names`` for each."""
    hinted = ", ".join(f"{k}{did_you_mean(k, names)}" for k in unknown)
    return (
        f"{node.get_fully_qualified_name()}: unknown parameter(s) {hinted}"
        " (a typo in the parameter file or -p? `ros2 param list` lists the node's parameters)"
    )


#: Longest time (s, wall) :func:`spin_node` runs callbacks before it checks for a signal.
SPIN_CHECK_PERIOD = 0.05

#: Executors :func:`spin_node` can use (``LTDM_EXECUTOR`` environment variable, or its argument).
EXECUTORS = ("events", "single", "multi")


#: Said once on stderr when rclpy has no EventsExecutor and the single-threaded one runs instead.
NO_EVENTS_EXECUTOR = (
    "ltdm: this rclpy has no EventsExecutor (rclpy.experimental: Jazzy's rclpy 7.1.4 or newer, "
    "April 2025); using the SingleThreadedExecutor (slower per callback; set LTDM_EXECUTOR=single "
    "to choose it and silence this)"
)


def make_executor(kind: str, context=None, threads: int | None = None):
    """An rclpy executor: ``"events"`` (rclpy.experimental.EventsExecutor, several times less
    overhead per callback), ``"single"`` (SingleThreadedExecutor) or ``"multi"``
    (MultiThreadedExecutor, ``threads`` threads: rclpy's default if None).

    An rclpy without the EventsExecutor (Jazzy's before 7.1.4) gets the SingleThreadedExecutor
    for ``"events"``, with :data:`NO_EVENTS_EXECUTOR` on stderr (once per process).

    Raises:
        ParameterError: an unknown kind.
    """
    if kind == "events":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            global _said_no_events
            if not _said_no_events:
                _said_no_events = True
                print(NO_EVENTS_EXECUTOR, file=sys.stderr)
            kind = "single"
        else:
            return EventsExecutor(context=context)
    if kind == "single":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    if kind == "multi":
        from rclpy.executors import MultiThreadedExecutor

        return MultiThreadedExecutor(num_threads=threads, context=context)
    raise ParameterError(f"executor {kind!r}: expected one of {', '.join(EXECUTORS)}")


_said_no_events = False


class Spinner:
    """Spins an executor in short chunks, so that the caller's checks run between them.

    On the EventsExecutor a chunk is one ``spin_until_future_complete``: the callbacks run
    back to back in C++, without a Python round trip per message (``spin_once`` costs one per
    callback). A lock-step loop never runs out of work, so that call's own time-out would
    never fire; a waker thread ends the chunk every ``check_period`` s (wall), and
    :meth:`wake` ends it at once, from any thread or callback. On the other executors a chunk
    is one ``spin_once(timeout_sec=0.1)``. Use it as a context manager: the waker thread runs
    inside the ``with`` block only.

    Args:
        executor: an rclpy executor with its nodes added.
        check_period: longest chunk on the EventsExecutor (s, wall), > 0.
    """

    def __init__(self, executor: Any, check_period: float = 0.02) -> None:
        if not check_period > 0:
            raise ParameterError(f"Spinner: check_period {check_period} s, expected > 0")
        self.executor = executor
        self.check_period = float(check_period)
        self.events = is_events_executor(executor)
        self._future = None
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> Spinner:
        if self.events:
            self._done.clear()
            self._thread = threading.Thread(target=self._waker, name="ltdm-spinner-waker", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self._future = None

    def _waker(self) -> None:
        while not self._done.wait(self.check_period):
            self.wake()

    def spin(self) -> None:
        """One chunk: callbacks until woken (EventsExecutor), or one ``spin_once(0.1)``."""
        if not self.events:
            self.executor.spin_once(timeout_sec=0.1)
            return
        from rclpy.task import Future

        self._future = Future()
        self.executor.spin_until_future_complete(self._future, timeout_sec=0.1)

    def wake(self) -> None:
        """End the current chunk of :meth:`spin` (any thread; a no-op between chunks)."""
        fut = self._future
        if fut is not None and not fut.done():
            fut.set_result(True)


def is_events_executor(executor: Any) -> bool:
    """Whether ``executor`` is rclpy's EventsExecutor (which :class:`Spinner` spins in chunks)."""
    # rclpy.experimental.EventsExecutor is a factory of a C++ class, not an Executor subclass
    from rclpy.executors import Executor

    return not isinstance(executor, Executor)


class StopEvent(threading.Event):
    """The event :func:`stop_on_signals` sets; ``signum``: the signal that set it (None before)."""

    def __init__(self) -> None:
        super().__init__()
        self.signum: int | None = None


@contextlib.contextmanager
def stop_on_signals(grace: float = 1.0) -> Iterator[StopEvent]:
    """Our own SIGINT/SIGTERM handlers for the ``with`` block; yields the event they set
    (a :class:`StopEvent`: its ``signum`` says which signal came first).

    The first SIGINT or SIGTERM only sets the event, so no ``KeyboardInterrupt`` can land
    inside a callback (a log half-written, a command half-sent) and the spin loop ends
    where it checks the event; a second SIGINT interrupts at once, unless it comes within
    ``grace`` s of the first: ``ros2 launch`` run non-interactively forwards the SIGINT its
    process group got, so each node gets two at once (a packaging review: FATAL tracebacks from
    inside callbacks at every such Ctrl-C). Use it with
    ``rclpy.init(signal_handler_options=SignalHandlerOptions.NO)``: rclpy's own handler
    shuts the context down from its signal thread, which races the node's clean-up
    (``rcl_shutdown already called``). The previous handlers come back on exit.
    """
    stop = StopEvent()
    first = [0.0]

    def on_signal(signum: int, frame: Any) -> None:
        if stop.is_set():
            if signum == signal.SIGINT and time.monotonic() - first[0] > grace:
                raise KeyboardInterrupt
            return
        first[0] = time.monotonic()
        stop.signum = signum
        stop.set()

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def freeze_startup_heap() -> int:
    """Collect once, then move every surviving object out of the garbage collector's reach.

    A node's start-up (rclpy, numpy, MuJoCo, the message types ...) leaves ~10^5 long-lived
    objects. Python's full (generation 2) collection scans them all and holds the GIL
    meanwhile: ~70 ms on the 2-core test machine, longer than the driver's command watchdog
    (0.1 s) and 70 periods of a 1 kHz loop. After ``gc.freeze()`` full collections scan only
    what the node allocated since (a fraction of a millisecond). Call it once the node is
    built, before it spins. Returns the number of objects frozen.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def _prog() -> str:
    """The command's name for its error line: ``sim_node`` of ``.venv/bin/sim_node`` or of
    ``python -m ltdm_sim.sim_node`` (whose ``argv[0]`` is the module's file)."""
    name = os.path.basename(sys.argv[0] if sys.argv and sys.argv[0] else "")
    name = name[:-3] if name.endswith(".py") else name
    return name if name and name not in ("-c", "-m") else "node"


def spin_node(
    factory: Callable[[], Any],
    args: list[str] | None = None,
    executor: str | None = None,
    *,
    prog: str | None = None,
) -> None:
    """The Jazzy ``main()`` of a node: init, spin ``factory()``'s node, shut down cleanly.

    ``executor``: see :func:`make_executor`; default the ``LTDM_EXECUTOR`` environment
    variable, else ``"events"``. SIGINT, SIGTERM (see :func:`stop_on_signals`) and an
    external shutdown end the spin quietly; the node is always destroyed (a driver's
    safe state sent) before ``rclpy.try_shutdown()``.

    A node that refuses to start (``factory()`` raises an :class:`~ltdm_msgs_py.errors.LtdmError`:
    a parameter file's misspelt key, a value out of range, values that do not go together)
    ends as ``ltdm`` does: one line ``<prog>: error: <reason>`` on stderr and exit status 2,
    after rclpy is shut down. ``prog``: default the command's name (``sys.argv[0]``). Any other
    exception, and any raised once the node spins, propagates with its traceback.

    Raises:
        ParameterError: an unknown executor (before rclpy is initialised).
        SystemExit: status 2, when the node refused its configuration.
    """
    kind = executor or os.environ.get("LTDM_EXECUTOR", "") or "events"
    if kind not in EXECUTORS:
        raise ParameterError(f"executor {kind!r} (LTDM_EXECUTOR): expected one of {', '.join(EXECUTORS)}")
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    refused: str | None = None  # the reason, not the exception: no frames kept past the shutdown
    with stop_on_signals() as stop:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        node = None
        ex = None
        try:
            try:
                node = factory()
            except LtdmError as exc:
                refused = str(exc)
            if refused is None:
                ex = make_executor(kind)
                ex.add_node(node)
                freeze_startup_heap()  # no full-heap GC pauses while the node runs
                # in chunks, not spin(): the EventsExecutor's spin() does not end on a signal
                with Spinner(ex, check_period=SPIN_CHECK_PERIOD) as spinner:
                    while rclpy.ok() and not stop.is_set():
                        spinner.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            if ex is not None:
                ex.shutdown()
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
    if refused is not None:
        print(f"{prog or _prog()}: error: {refused}", file=sys.stderr, flush=True)
        raise SystemExit(2)


def publisher(node: Any, topic: Any, types: Any) -> Any:
    """``node``'s publisher on ``topic`` (a ``topics.Topic``): its name, message type and QoS."""
    return node.create_publisher(types.get(topic.type), topic.name, qos_profile(topic.qos))


def subscription(
    node: Any, topic: Any, callback: Callable[[Any], None], types: Any, *, raw: bool = False
) -> Any:
    """``node``'s subscription to ``topic`` (a ``topics.Topic``) with its message type and QoS.

    ``raw``: the callback gets the serialized message (CDR bytes) instead of a message object
    (decode with ``convert.RawDecoder``); what is on the topic is the same.
    """
    return node.create_subscription(
        types.get(topic.type), topic.name, callback, qos_profile(topic.qos), raw=raw
    )
