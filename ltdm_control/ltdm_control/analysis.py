"""Replay analysis of experiment logs: per-iteration metrics, convergence tables, run comparison.

Metrics follow the paper (section 5): the error is the Euclidean distance of
the measured end effector to the desired point; "%" is that error divided by
``arm.ARM_LENGTH`` (982 mm). Muscle-length errors are ``length - length_desired``
per muscle. Samples with NaN (a lost marker, a sensor dropout) are left out of
every statistic, and counted.

The comparison of several runs (their last complete iterations) adds, as the paper's
comparisons do (section 5.1-2 and 5.2-2), the MSE (mm^2) and "vs DDILC": DDILC's
improvement over each other controller, ``100 * (1 - mean_DDILC / mean_run)`` (%) of the two
runs' last iterations' mean errors (the paper's "56.1 %" over CMC: 1 - 1.8 mm / 4.1 mm),
positive where DDILC's error is the smaller; see :func:`improvement_pct`. It compares a
controller with DDILC on the same path, never DDILC with DDILC: the cell of a run whose log
names ``ddilc`` as its controller is empty (two DDILC runs, say of two loads or gains, are
compared by their mean errors, not by this margin). A non-DDILC run is compared with the
first DDILC run (in the order of the logs) of its trajectory: the ``trajectory.*`` values
of the logs' ``control_params``; a log that does not record them (a bag) is taken to be of
the same trajectory as any, and a note says so. The notes under the comparison name the
reference's file (with runs against several references, one per trajectory, the cells are
tagged ``[j]`` and the notes list them); ``-`` where there is no DDILC run of the run's
trajectory (or no finite error), see :meth:`Report.ddilc_reference`.

Trials cut short (paused, stopped, a driver fault ...) are not scored; the table lists each
with its k, when it was cut (the stamp of its end on the log's time axis: sim time in s, or
the UTC date and time of a wall-clock log) and why (the reason the log recorded, see
``ltdm_control.recording``), and the driver-state changes the log holds. A log without a
complete trial (a run interrupted, e.g. by Ctrl-C, before its first trial ended, or before
its first measurement) is no error: it has a section "no complete trial" with those lists
(:attr:`Report.unscored`; ``[(path, why)]`` in :attr:`Report.incomplete`, for a warning per
file), and is left out of the comparison and the plots. Only a log that cannot be read
(missing, not a log, truncated or damaged before anything of a run reached it) is an error.

A damaged log (see ``ltdm_control.logread``: a chunk that fails its CRC, a record whose bytes
changed) is treated as a truncated one is: what can be read is analysed, the run's header says
so (``, damaged: 1 chunk lost`` next to ``, truncated``), a line per damage names the record,
its byte offset, the log time lost and why, and a trial that overlaps lost data is listed cut
short ("log damaged: ..."), not scored. ``ltdm analyze`` exits 0 for it, as for a truncated
log; 2 (an error) only when nothing of a run can be read.

Entry point for the ``ltdm analyze`` CLI::

    report = analyze(["run_ddilc.mcap", "run_cmc.mcap"])
    for path, why in report.incomplete:   # logs with nothing to tabulate (listed in the table)
        print(f"ltdm: warning: {path}: {why}", file=sys.stderr)
    print(report.table())
    report.plots("out/")   # -> list of PNG paths ([] when no log has a complete trial)
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ltdm_msgs_py import arm

from . import ControlError
from .logread import Log, LogStream, Trial


@dataclass(frozen=True)
class IterationMetrics:
    """Metrics of one trial.

    Attributes:
        k: iteration index.
        samples: steps with a valid end-effector error.
        mean_mm, rms_mm, max_mm: end-effector error statistics (mm).
        mean_pct, max_pct: mean / max error in % of arm.ARM_LENGTH.
        mse_mm2: mean squared end-effector error (mm^2).
        muscle_rms_mm: RMS muscle-length error per muscle (mm), shape (15,) (NaN if not recorded).
        muscle_max_mm: max |muscle-length error| per muscle (mm), shape (15,).
        muscle_mse_mm2: mean over muscles and time of the squared muscle-length error (mm^2).
    """

    k: int
    samples: int
    mean_mm: float
    rms_mm: float
    max_mm: float
    mean_pct: float
    max_pct: float
    mse_mm2: float
    muscle_rms_mm: np.ndarray
    muscle_max_mm: np.ndarray
    muscle_mse_mm2: float

    def summary(self) -> dict[str, float]:
        """The /ltdm/iteration summary fields (recording.SUMMARY_FIELDS)."""
        return {
            "iteration": self.k,
            "mean_mm": self.mean_mm,
            "rms_mm": self.rms_mm,
            "max_mm": self.max_mm,
            "mean_pct": self.mean_pct,
            "samples": self.samples,
        }


def ee_error_mm(ee: np.ndarray, ee_desired: np.ndarray) -> np.ndarray:
    """End-effector error |ee - ee_desired| (mm), shape (N,) from two (N, 3) arrays in m."""
    ee, ee_desired = np.asarray(ee, float), np.asarray(ee_desired, float)
    if ee.shape != ee_desired.shape or ee.ndim != 2 or ee.shape[1] != 3:
        raise ControlError(f"end-effector arrays must both be (N, 3), got {ee.shape} and {ee_desired.shape}")
    return 1000.0 * np.linalg.norm(ee - ee_desired, axis=1)


def improvement_pct(reference_mm: float, baseline_mm: float) -> float:
    """The improvement of a reference (DDILC) over a baseline, as the paper reports it (%).

    ``100 * (1 - reference_mm / baseline_mm)``, of the two runs' mean end-effector errors (mm)
    on their last iterations: 56.1 for the paper's 1.8 mm of DDILC against CMC's 4.1 mm;
    negative when the baseline's error is the smaller. NaN when either is not finite or the
    baseline's error is not positive.
    """
    r, b = float(reference_mm), float(baseline_mm)
    if not (np.isfinite(r) and np.isfinite(b)) or b <= 0.0:
        return float("nan")
    return 100.0 * (1.0 - r / b)


def _readonly(a):
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def trial_metrics(trial: Trial) -> IterationMetrics:
    """Metrics of one trial (NaN samples excluded).

    The hand statistics (mean, rms, max, %, MSE) are over the samples whose error is finite:
    a NaN measured point (a lost marker) or a NaN desired point (a bag that lost the trial's
    first desired points, or thinned them: NaN until the trial's own first one, see
    ``logread``) leaves the sample out; ``samples`` counts those kept. A trial without one
    valid sample (the hand's sensor lost throughout, or no desired point recorded in it) has
    ``samples == 0`` and NaN hand metrics: it stays in the table, and the other trials of the
    log are still analysed.
    """
    err = ee_error_mm(trial.ee, trial.ee_desired)
    ok = np.isfinite(err)
    e = err[ok]
    if e.size == 0:
        e = np.full(1, np.nan)
    dl = np.subtract(np.asarray(trial.length, float), np.asarray(trial.length_desired, float))
    dl *= 1000.0  # (N, 15) mm
    with np.errstate(invalid="ignore"), _quiet():
        if len(dl):
            m_rms, m_max, m_mse = _muscle_stats(dl)
        else:
            m_rms = m_max = np.full(arm.N_MUSCLES, np.nan)
            m_mse = float("nan")
    L = 1000.0 * arm.ARM_LENGTH
    return IterationMetrics(
        k=int(trial.k),
        samples=int(ok.sum()),
        mean_mm=float(e.mean()),
        rms_mm=float(np.sqrt(np.mean(e**2))),
        max_mm=float(e.max()),
        mean_pct=float(100.0 * e.mean() / L),
        max_pct=float(100.0 * e.max() / L),
        mse_mm2=float(np.mean(e**2)),
        muscle_rms_mm=_readonly(m_rms),
        muscle_max_mm=_readonly(m_max),
        muscle_mse_mm2=m_mse,
    )


def _muscle_stats(dl: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(RMS (15,), max |.| (15,), mean square) of muscle-length errors ``dl`` (N, 15) mm, N > 0,
    NaNs left out; ``dl`` is overwritten (with the squares).

    Bit for bit ``sqrt(nanmean(dl**2, axis=0))``, ``nanmax(abs(dl), axis=0)`` and
    ``nanmean(dl**2)`` (NaN when no value is finite): the same sums and divisions as numpy's
    nan-functions, on one array of squares whose NaNs are zeroed once, not on a copy per call.
    """
    finite = bool(np.isfinite(dl).any())
    m_max = np.nanmax(np.abs(dl, out=dl), axis=0)
    sq = np.square(dl, out=dl)  # |x|**2 is x**2, bit for bit
    nan = np.isnan(sq)
    np.copyto(sq, 0.0, where=nan)
    np.logical_not(nan, out=nan)  # the values kept
    m_rms = np.sum(sq, axis=0)
    np.divide(m_rms, np.sum(nan, axis=0, dtype=np.intp), out=m_rms, casting="unsafe")
    np.sqrt(m_rms, out=m_rms)
    m_mse = float(np.sum(sq) / np.sum(nan, dtype=np.intp)) if finite else float("nan")
    return m_rms, m_max, m_mse


class _quiet:
    """Silence numpy's all-NaN-slice warnings (muscles not recorded)."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        self._w.__exit__(*exc)


@dataclass(frozen=True)
class CutShort:
    """A trial that did not run to its end (not scored unless asked).

    Attributes:
        k: iteration index.
        samples: steps recorded in it.
        start_ns: stamp (ns) of its start ("running k"; its first sample's without one),
            None if unknown.
        end_ns: stamp (ns) of its end: the state that ended it ("abandoned k", "paused k"
            ...), or its last sample's when the log ends in it; None if unknown.
        reason: why, as recorded ("" when the log does not say: older logs, bags).
        ended: False when the log ends in the trial (a killed run, a bag stopped mid-trial).
    """

    k: int
    samples: int
    start_ns: int | None
    end_ns: int | None
    reason: str
    ended: bool

    @classmethod
    def of(cls, trial: Trial) -> CutShort:
        """The record of the cut-short ``trial``."""
        st = trial.stamp_ns
        first = int(st[0]) if st is not None and len(st) else None
        last = int(st[-1]) if st is not None and len(st) else None
        start = trial.start_ns if trial.start_ns is not None else first
        end = trial.end_ns if trial.end_ns is not None else last
        return cls(int(trial.k), len(trial), start, end, trial.reason, trial.end_ns is not None)

    def line(self) -> str:
        """One line of the table: k, when, after how long, and why."""
        when = "at an unknown time" if self.end_ns is None else f"at {format_stamp(self.end_ns)}"
        after = ""
        if self.start_ns is not None and self.end_ns is not None:
            after = f" after {(self.end_ns - self.start_ns) * 1e-9:.3f} s"
        why = self.reason or "no reason recorded"
        if not self.ended:
            why = "the log ends in it" + (f" ({self.reason})" if self.reason else "")
        return f"k={self.k} {when}{after} ({self.samples} samples): {why}"


def format_stamp(stamp_ns: int) -> str:
    """A stamp (ns) on a log's time axis for people: ``t = 12.345 s`` (sim time), or the UTC
    date and time (ms) of a wall-clock stamp (from 1e9 s, 2001-09-09, on: no sim runs that long)."""
    if stamp_ns >= 1_000_000_000 * 1_000_000_000:
        import datetime

        sec, ns = divmod(int(stamp_ns), 1_000_000_000)
        d = datetime.datetime.fromtimestamp(sec, tz=datetime.timezone.utc)
        return f"{d:%Y-%m-%d %H:%M:%S}.{ns // 1_000_000:03d} UTC"
    return f"t = {stamp_ns * 1e-9:.3f} s"


#: At most this many driver-state changes are listed per run in the table.
MAX_STATES_LISTED = 12

#: At most this many damaged records are listed per run in the table.
MAX_DAMAGE_LISTED = 12


@dataclass
class RunAnalysis:
    """One log analysed.

    Attributes:
        name: label of the run (controller from the metadata, else the file stem).
        log: the log read back. From :func:`analyze` (streamed), it keeps only the
            first and the last complete trial (what the plots draw), with the whole
            log's metadata, message count and ``iterations``.
        metrics: per complete trial.
        cut_short: the run's trials cut short, in order.
        driver_states: the driver-state changes recorded during the run, [(stamp ns, text)].
        no_complete_trial: "" for a run with complete trials; for a log without one (in
            :attr:`Report.unscored`: ``metrics`` empty, ``log`` without trials, no
            :attr:`final`) why, e.g. "no complete trial (k=0 cut short: shutdown)".
    """

    name: str
    log: Log
    metrics: list[IterationMetrics]
    cut_short: list[CutShort] = field(default_factory=list)
    driver_states: list[tuple[int, str]] = field(default_factory=list)
    no_complete_trial: str = ""

    def column(self, attr: str) -> np.ndarray:
        """One metric over iterations, shape (K,)."""
        return np.array([getattr(m, attr) for m in self.metrics], dtype=float)

    @property
    def final(self) -> IterationMetrics:
        """Metrics of the last complete trial."""
        return self.metrics[-1]


def analyze_log(log: Log, name: str | None = None, include_incomplete: bool = False) -> RunAnalysis:
    """Metrics of every (complete, unless ``include_incomplete``) trial of ``log`` (in memory)."""
    trials = log.trials if include_incomplete else log.complete_trials()
    trials = [tr for tr in trials if len(tr)]
    if not trials:
        raise ControlError(f"{log.path}: no complete trial to analyse")
    label = name or log.experiment.get("controller") or log.path.stem
    cut = [CutShort.of(tr) for tr in log.trials if not tr.complete]
    return RunAnalysis(label, log, [trial_metrics(tr) for tr in trials], cut, list(log.driver_states))


def analyze_stream(
    stream: LogStream, name: str | None = None, include_incomplete: bool = False
) -> RunAnalysis:
    """:func:`analyze_log` of a log read one trial at a time (any size of log).

    Only the first and last analysed trials are kept (in ``RunAnalysis.log``). The whole log is
    one run, even one spanning a learning reset (:func:`analyze_stream_runs` splits it).
    """
    return analyze_stream_runs(stream, name, include_incomplete, split=False)[0]


def analyze_stream_runs(
    stream: LogStream, name: str | None = None, include_incomplete: bool = False, *, split: bool = True
) -> list[RunAnalysis]:
    """:func:`analyze_stream`, one :class:`RunAnalysis` per learning run of the log.

    A recorded bag can span a learning ``reset`` (the controller node starts a new log there,
    ``ros2 bag record`` does not): its complete trials then go k = 0, 1, ..., 0, 1, ... A new
    learning run starts at a complete trial whose k is not above the previous complete one's.
    Several: each is labelled ``"<label> (learning run j of n)"`` and keeps its own first and
    last trial. ``split=False``: the whole log as one run (:func:`analyze_stream`).

    Raises:
        ControlError: the log cannot be read, or holds no (complete) trial to analyse
            (:func:`analyze` keeps such a log as one with nothing to tabulate instead).
    """
    runs = _stream_runs(stream, name, include_incomplete, split)
    if not runs[0].metrics:
        raise ControlError(f"{stream.path}: no complete trial to analyse")
    return runs


def _stream_runs(
    stream: LogStream, name: str | None, include_incomplete: bool, split: bool
) -> list[RunAnalysis]:
    """:func:`analyze_stream_runs` without its error: a log without a trial to analyse is
    one :class:`RunAnalysis` with no metrics (its cut-short trials and driver states kept,
    ``log`` without trials)."""
    # [metrics, first trial, last trial, last complete k, cut-short trials, start (ns)]
    segments: list[list] = []
    cut: list[CutShort] = []  # cut-short trials not yet given to a run
    for tr in stream:
        seg = segments[-1] if segments else None
        # a trial (complete or cut short) not past the last complete one: a new learning run
        # (within one run a cut-short trial is always the last complete k + 1)
        new_run = seg is None or (split and seg[3] is not None and tr.k <= seg[3])
        if not tr.complete:
            cut.append(CutShort.of(tr))
            if seg is not None and not new_run:
                seg[4].extend(cut)
                cut = []
        if not len(tr) or not (tr.complete or include_incomplete):
            continue
        if new_run:
            start = tr.start_ns if tr.start_ns is not None else int(tr.stamp_ns[0])
            start = min([start, *(c.start_ns for c in cut if c.start_ns is not None)])
            seg = [[], None, None, None, cut, start]
            cut = []
            segments.append(seg)
        elif cut:
            seg[4].extend(cut)
            cut = []
        seg[0].append(trial_metrics(tr))
        if seg[1] is None:
            seg[1] = tr
        else:
            seg[2] = tr
        if tr.complete:
            seg[3] = tr.k
    states = stream.driver_states
    if not segments:
        log = stream.as_log([])
        label = name or log.experiment.get("controller") or log.path.stem
        return [RunAnalysis(label, log, [], cut, list(states))]
    segments[-1][4].extend(cut)  # cut short after the last scored trial
    runs = []
    for j, (metrics, first, last, _, cut_short, _start) in enumerate(segments):
        log = stream.as_log([first] if last is None else [first, last])
        label = name or log.experiment.get("controller") or log.path.stem
        if len(segments) > 1:
            label = f"{label} (learning run {j + 1} of {len(segments)})"
        # the states from this run's start (the first run's: all before) to the next run's
        lo = -np.inf if j == 0 else segments[j][5]
        hi = segments[j + 1][5] if j + 1 < len(segments) else np.inf
        mine = [(t, text) for t, text in states if lo <= t < hi]
        runs.append(RunAnalysis(label, log, metrics, cut_short, mine))
    return runs


def _why_unscored(run: RunAnalysis, no_samples: bool) -> str:
    """Why a log has nothing to tabulate, for people (see :attr:`Report.incomplete`)."""
    if run.cut_short:
        n, last = len(run.cut_short), run.cut_short[-1]
        why = last.reason or "no reason recorded"
        if not last.ended:
            why = "the log ends in it" + (f", {last.reason}" if last.reason else "")
        if n == 1:
            return f"no complete trial (k={last.k} cut short: {why})"
        return f"no complete trial ({n} trials cut short; the last, k={last.k}: {why})"
    if no_samples and any(d.lost for d in run.log.damaged):  # lost to damage, not to the run
        return "no complete trial (no sample could be read: the file is damaged)"
    if no_samples and run.log.truncated:  # cut short by the file's end, not by the run
        return (
            "no complete trial (the file ends before its first sample: a truncated copy, or a run "
            "killed before its first trial)"
        )
    if no_samples:
        return "no complete trial (no samples recorded: the run ended before its first trial)"
    return "no complete trial (no trial with samples)"


def _analyze_file(path: str | os.PathLike, name: str | None) -> list[RunAnalysis]:
    """The runs of one log; a log without a complete trial is one run without metrics whose
    :attr:`RunAnalysis.no_complete_trial` says why. ControlError for a log that cannot be read.

    A log without the end-effector topics (a run interrupted before its first measurement)
    is read again without requiring them: when that pass finds no samples and the log is one
    of ours (its experiment metadata, a driver state or a cut-short trial was recorded) it is
    such a log; otherwise (a foreign or truncated file with nothing of a run, or samples
    without the desired point) the first pass's error is raised.
    """
    try:
        runs = _stream_runs(LogStream(path), name, False, True)
        no_samples = False
    except ControlError as exc:
        try:
            bare = LogStream(path, require=())
            runs = _stream_runs(bare, name, False, True)
        except ControlError:
            raise exc from None
        run = runs[0]
        samples = bool(run.metrics) or any(c.samples for c in run.cut_short)
        ours = bool(run.log.experiment or run.driver_states or run.cut_short)
        if samples or not ours:
            raise exc from None
        no_samples = True
    if not runs[0].metrics:
        runs[0].no_complete_trial = _why_unscored(runs[0], no_samples)
    return runs


def _unique_labels(runs: list[RunAnalysis], given: bool) -> None:
    """Make labels unique for tables and legends: runs that share a label taken from the
    metadata (the controller, e.g. of a load sweep) take their file names instead; a
    number is appended to what still clashes."""
    if not given:
        labels = [r.name for r in runs]
        stems = [r.log.path.stem for r in runs]
        for run, label, stem in zip(runs, labels, stems, strict=True):
            if labels.count(label) > 1 and stems.count(stem) == 1:
                run.name = stem
    seen: dict[str, int] = {}
    for run in runs:
        if run.name in seen:
            seen[run.name] += 1
            run.name = f"{run.name} ({seen[run.name]})"
        else:
            seen[run.name] = 1


def _trend(metrics: list[IterationMetrics]) -> str:
    """The mean error (mm) of the first trial against the last, of the trials with hand samples.

    A trial without one valid hand sample (``samples == 0``: NaN metrics) is passed over, and
    the line says which trial it ends on (or starts from) instead.
    """
    valid = [m for m in metrics if m.samples > 0]
    if len(valid) < 2:
        have = f"only k={valid[0].k} has" if valid else "no trial has"
        return f"   mean error: {have} hand samples ({len(metrics)} trials)"
    first, last = valid[0], valid[-1]
    ratio = last.mean_mm / first.mean_mm if first.mean_mm > 0 else float("nan")
    notes = []
    if first is not metrics[0]:
        notes.append(f"from k={first.k}, the first trial with hand samples")
    if last is not metrics[-1]:
        notes.append(f"to k={last.k}, the last trial with hand samples")
    return (
        f"   mean error {first.mean_mm:.3f} -> {last.mean_mm:.3f} mm"
        f" (x{ratio:.3f} over {len(metrics)} trials{''.join('; ' + n for n in notes)})"
    )


def _cut_short_lines(run: RunAnalysis) -> list[str]:
    """The table's lines on a run's cut-short trials and driver-state changes (none if neither)."""
    lines = []
    if run.cut_short:
        n = len(run.cut_short)
        lines.append(f"   cut short: {n} trial{'' if n == 1 else 's'} (not scored)")
        lines.extend(f"     {c.line()}" for c in run.cut_short)
    if run.driver_states:
        shown = [f"{text} at {format_stamp(t)}" for t, text in run.driver_states[:MAX_STATES_LISTED]]
        more = len(run.driver_states) - len(shown)
        lines.append("   driver state: " + ", ".join(shown) + (f", ... ({more} more)" if more > 0 else ""))
    return lines


def _damage_note(log: Log) -> str:
    """What a run's header says of its file's damage (``Log.damaged``): "" for an intact file,
    ", damaged: 1 chunk, 2 metadata records lost" or ", damaged: nothing lost"."""
    if not log.damaged:
        return ""
    counts: dict[str, int] = {}
    for d in log.damaged:
        if d.lost:
            counts[d.kind] = counts.get(d.kind, 0) + 1
    if not counts:
        return ", damaged: nothing lost"
    parts = [_count_of(kind, n) for kind, n in counts.items()]
    return f", damaged: {', '.join(parts)} lost"


def _count_of(kind: str, n: int) -> str:
    """``n`` damaged records of ``kind`` (``Damage.kind``) for the run's header: "1 chunk",
    "2 metadata records", "1 record (opcode 0xd7)" (a kind that already says "record" is not
    made a "record record")."""
    s = "" if n == 1 else "s"
    if kind == "chunk":
        return f"{n} chunk{s}"
    if kind == "record" or kind.startswith("record "):
        return f"{n} record{s}{kind[len('record') :]}"
    return f"{n} {kind} record{s}"


def _damage_lines(run: RunAnalysis) -> list[str]:
    """The table's lines on the damage of a run's file: one per damaged record (what, where, the
    log time lost, why), at most MAX_DAMAGE_LISTED; and where an unfinished file was cut in a
    record, what was lost there (``Log.truncation``: the header's ", truncated" does not say)."""
    shown = run.log.damaged[:MAX_DAMAGE_LISTED]
    lines = [f"   damaged: {d.text()}{'' if d.lost else ' (nothing lost)'}" for d in shown]
    more = len(run.log.damaged) - len(shown)
    if more > 0:
        lines.append(f"   damaged: ... ({more} more)")
    if run.log.truncation:  # where the file was cut in a record, and what of it was lost
        lines.append(f"   {run.log.truncation}")
    return lines


def _is_ddilc(run: RunAnalysis) -> bool:
    return run.log.experiment.get("controller") == "ddilc"


def _trajectory(run: RunAnalysis) -> str | None:
    """The ``trajectory.*`` parameters the run's log ends with (its ``ltdm_experiment``
    record's ``control_params``, or the last ``ltdm_parameters_changed`` record's), as one
    string to compare; None when the log does not record them (bags, hand-made logs)."""
    recs = [
        *run.log.metadata.get("ltdm_experiment", ()),
        *run.log.metadata.get("ltdm_parameters_changed", ()),
    ]
    for rec in reversed(recs):
        raw = rec.get("control_params")
        if not raw:
            continue
        try:
            values = json.loads(raw)
        except ValueError:
            return None
        if not isinstance(values, dict):
            return None
        traj = {k: v for k, v in values.items() if k.startswith("trajectory.")}
        return json.dumps(traj, sort_keys=True) if traj else None
    return None


@dataclass
class Report:
    """Analysis of one or more logs (what ``ltdm analyze`` prints and plots).

    Attributes:
        runs: the runs with complete trials, in the order of the logs (a log spanning a
            learning reset gives one per learning run): what the tables and plots show.
        unscored: the logs without a complete trial (a run interrupted before its first
            trial ended), in order, each a :class:`RunAnalysis` without metrics whose
            ``no_complete_trial`` says why: the table lists their cut-short trials and
            driver-state changes, the plots leave them out.
    """

    runs: list[RunAnalysis] = field(default_factory=list)
    unscored: list[RunAnalysis] = field(default_factory=list)

    @property
    def incomplete(self) -> list[tuple[Path, str]]:
        """The logs with no complete trial, ``[(path, why)]`` in order, ``why`` a short text
        that starts "no complete trial" (e.g. "no complete trial (k=0 cut short: shutdown)").
        For a warning per file: ``print(f"ltdm: warning: {path}: {why}", file=sys.stderr)``."""
        return [(r.log.path, r.no_complete_trial) for r in self.unscored]

    def table(self) -> str:
        """Convergence table per run; a section per log without a complete trial (its cut-short
        trials and driver-state changes); for several runs, a comparison of the last trials
        (errors in mm, % of the arm's length, MSE in mm^2, "vs DDILC" in %: see the module)."""
        lines = []
        for run in self.runs:
            lines.append(
                f"== {run.name}  ({run.log.path}, {len(run.metrics)} iterations"
                f"{', truncated' if run.log.truncated else ''}{_damage_note(run.log)})"
            )
            lines.append(
                f"{'k':>5} {'mean mm':>9} {'rms mm':>9} {'max mm':>9} {'mean %':>8} {'MSE mm2':>10}"
                f" {'muscle rms mm':>14} {'samples':>8}"
            )
            for m in run.metrics:
                # not finite: no desired lengths (a bag of the node's topics has none: the node
                # publishes no /ltdm/muscle_states/desired), said so, not "nan"
                mus = (
                    f"{np.sqrt(m.muscle_mse_mm2):>14.4f}"
                    if np.isfinite(m.muscle_mse_mm2)
                    else f"{'not recorded':>14}"
                )
                lines.append(
                    f"{m.k:>5d} {m.mean_mm:>9.3f} {m.rms_mm:>9.3f} {m.max_mm:>9.3f} {m.mean_pct:>8.3f}"
                    f" {m.mse_mm2:>10.3f} {mus} {m.samples:>8d}"
                )
            if len(run.metrics) > 1:
                lines.append(_trend(run.metrics))
            lines.extend(_cut_short_lines(run))
            lines.extend(_damage_lines(run))
            lines.append("")
        for run in self.unscored:
            lines.append(
                f"== {run.name}  ({run.log.path}{', truncated' if run.log.truncated else ''}"
                f"{_damage_note(run.log)}): {run.no_complete_trial}, nothing to tabulate"
            )
            lines.extend(_cut_short_lines(run) or ["   no trial cut short, no driver state recorded"])
            lines.extend(_damage_lines(run))
            lines.append("")
        if len(self.runs) > 1:
            lines.extend(self._comparison())
        return "\n".join(lines).rstrip() + "\n"

    def _comparison(self) -> list[str]:
        """The comparison of the runs' last complete trials, with its "vs DDILC" notes."""
        refs = [self.ddilc_reference(run) for run in self.runs]
        used = self.ddilc_references()
        cells, unmatched, no_value = [], [], []
        for run, ref in zip(self.runs, refs, strict=True):
            if _is_ddilc(run):
                cells.append("")
                continue
            v = improvement_pct(ref.final.mean_mm, run.final.mean_mm) if ref is not None else float("nan")
            if not np.isfinite(v):
                cells.append("-")
                (unmatched if ref is None else no_value).append(run.name)
                continue
            tag = next(i for i, u in enumerate(used) if u is ref) + 1
            cells.append(f"{v:.1f}" + (f" [{tag}]" if len(used) > 1 else ""))
        w = max(len("run"), *(len(run.name) for run in self.runs))  # whole names: they differ at the end
        wv = max(len("vs DDILC %"), *(len(c) for c in cells))
        lines = ["== comparison (last complete iteration)"]
        lines.append(
            f"{'run':<{w}} {'k':>5} {'mean mm':>9} {'rms mm':>9} {'max mm':>9} {'mean %':>8}"
            f" {'MSE mm2':>10} {'vs DDILC %':>{wv}}"
        )
        for run, vs in zip(self.runs, cells, strict=True):
            m = run.final
            lines.append(
                f"{run.name:<{w}} {m.k:>5d} {m.mean_mm:>9.3f} {m.rms_mm:>9.3f} {m.max_mm:>9.3f}"
                f" {m.mean_pct:>8.3f} {m.mse_mm2:>10.3f} {vs:>{wv}}"
            )
        n_ddilc = sum(_is_ddilc(run) for run in self.runs)
        if len(used) == 1:
            (ref,) = used
            lines.append(
                f"   vs DDILC: 100 (1 - mean of {ref.name} / mean of the run), of the last iterations;"
                f" the DDILC reference is {ref.name} ({ref.log.path})"
            )
        elif used:
            lines.append(
                "   vs DDILC: 100 (1 - mean of DDILC [j] / mean of the run), of the last iterations,"
                " against the DDILC run [j] of the run's trajectory:"
            )
            lines.extend(f"     [{j}] {ref.name} ({ref.log.path})" for j, ref in enumerate(used, 1))
        unknown = [
            run.name
            for run, ref in zip(self.runs, refs, strict=True)
            if ref is not None and (_trajectory(run) is None or _trajectory(ref) is None)
        ]
        if unknown:
            lines.append(
                f"   vs DDILC: the trajectory is not recorded for {', '.join(unknown)} or its"
                " reference: taken to be the same"
            )
        if n_ddilc == len(self.runs):
            lines.append(
                "   vs DDILC: empty, every run is DDILC (it compares the other controllers with DDILC)"
            )
        elif n_ddilc:
            lines.append(
                "   vs DDILC: empty for the DDILC runs (it compares the other controllers with DDILC)"
            )
            if unmatched:
                lines.append(f"   vs DDILC: no DDILC run of the same trajectory for {', '.join(unmatched)}")
        if no_value:
            lines.append(f"   vs DDILC: no finite mean error to compare for {', '.join(no_value)}")
        return lines

    def ddilc_reference(self, run: RunAnalysis | None = None) -> RunAnalysis | None:
        """The DDILC run the comparison's "vs DDILC" cell of ``run`` is against: the first run
        whose log names ``ddilc`` as its controller and whose trajectory (``trajectory.*``
        parameters) is ``run``'s, else the first DDILC run whose trajectory cannot be told
        (either log does not record it); None for a DDILC run (never compared with DDILC) or
        when there is no such run. Without ``run``: the first of :meth:`ddilc_references`."""
        if run is None:
            used = self.ddilc_references()
            return used[0] if used else None
        if _is_ddilc(run):
            return None
        ddilc = [r for r in self.runs if _is_ddilc(r)]
        mine = _trajectory(run)
        same = [r for r in ddilc if mine is not None and _trajectory(r) == mine]
        unknown = [r for r in ddilc if mine is None or _trajectory(r) is None]
        return (same or unknown or [None])[0]

    def ddilc_references(self) -> list[RunAnalysis]:
        """The DDILC runs the "vs DDILC" column is against (one per trajectory), in order."""
        used: list[RunAnalysis] = []
        for run in self.runs:
            ref = self.ddilc_reference(run)
            if ref is not None and all(ref is not u for u in used):
                used.append(ref)
        pos = {id(r): i for i, r in enumerate(self.runs)}
        return sorted(used, key=lambda r: pos[id(r)])

    def plots(self, outdir: str | os.PathLike) -> list[Path]:
        """Write the paper-style PNG figures (see :mod:`ltdm_control.plots`) of :attr:`runs`;
        return their paths. The logs without a complete trial (:attr:`unscored`) are left
        out, never an error: with none of them scored, nothing is drawn (``[]``)."""
        from . import plots

        if not self.runs:
            return []
        return plots.write_all(Report(self.runs), Path(outdir))


def analyze(
    paths: Iterable[str | os.PathLike] | str | os.PathLike, names: Sequence[str] | None = None
) -> Report:
    """Read and analyse logs (MCAP files, rosbag2 bags), each streamed one trial at a time.

    A log that holds no complete trial (a run interrupted before its first trial ended, or
    before its first measurement) is no error: it is in :attr:`Report.unscored` and
    :attr:`Report.incomplete`, and the table lists its cut-short trials and driver states.
    That holds also when no log has a complete trial.

    A damaged log is read as far as it can be (``logread.LogStream``): the trials that overlap
    lost data are cut short ("log damaged: ..."), the others scored; the table says what was
    lost where (:func:`_damage_note`, :func:`_damage_lines`).

    Raises:
        ControlError: a log that cannot be read at all (missing, not a log, truncated or
            damaged before anything of a run reached it).
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = list(paths)
    if not paths:
        raise ControlError("analyze: no logs given")
    if names is not None and len(names) != len(paths):
        raise ControlError("analyze: one name per log")
    runs, unscored = [], []
    for i, p in enumerate(paths):  # a bag spanning a learning reset: one run per learning run
        for run in _analyze_file(p, names[i] if names else None):
            (runs if run.metrics else unscored).append(run)
    _unique_labels(runs, given=names is not None)
    return Report(runs, unscored)
