"""Paper-style figures (matplotlib, Agg backend, PNG).

* ``path3d.png`` (Fig. 6-like): desired vs measured end-effector path in 3-D,
  first and last trial of each run (mm).
* ``error_time.png`` (Fig. 7-like): end-effector error over time (mm), first and last trial.
* ``error_iterations.png`` (Fig. 8-like): mean / max error over iterations (mm), all runs.
* ``muscle_errors.png`` (Fig. 9-like): RMS muscle-length error per muscle (mm), last trial.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ltdm_msgs_py import arm

from . import ControlError


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _trials(run):
    done = [tr for tr in run.log.complete_trials() if len(tr)]
    return [done[0]] if len(done) == 1 else [done[0], done[-1]]


def write_all(report, outdir: Path) -> list[Path]:
    """Write every figure of ``report`` (an analysis.Report) into ``outdir``; return the paths."""
    from .analysis import ee_error_mm

    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ControlError(f"cannot create {outdir}: {exc}") from None
    plt = _plt()
    from matplotlib.ticker import MaxNLocator

    out = []

    fig = plt.figure(figsize=(6 * len(report.runs), 5))
    for i, run in enumerate(report.runs):
        ax = fig.add_subplot(1, len(report.runs), i + 1, projection="3d")
        trials = _trials(run)
        d = 1000 * trials[-1].ee_desired
        ax.plot(d[:, 0], d[:, 1], d[:, 2], "k--", lw=1.5, label="desired")
        for tr in trials:
            m = 1000 * tr.ee
            ax.plot(m[:, 0], m[:, 1], m[:, 2], lw=1, label=f"measured, k={tr.k}")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.set_title(run.name)
        ax.legend(fontsize=7)
    out.append(_save(fig, outdir / "path3d.png", plt))

    fig, ax = plt.subplots(figsize=(8, 4))
    for run in report.runs:
        for tr in _trials(run):
            ax.plot(tr.t - tr.t[0], ee_error_mm(tr.ee, tr.ee_desired), lw=0.8, label=f"{run.name}, k={tr.k}")
    ax.set_xlabel("time in trial (s)")
    ax.set_ylabel("end-effector error (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    out.append(_save(fig, outdir / "error_time.png", plt))

    fig, ax = plt.subplots(figsize=(8, 4))
    for run in report.runs:
        k = run.column("k")
        (line,) = ax.plot(k, run.column("mean_mm"), "o-", ms=3, label=f"{run.name} mean")
        # markers: a run of one iteration has no line to draw, only its point
        ax.plot(k, run.column("max_mm"), "^--", ms=3, color=line.get_color(), lw=0.8, label=f"{run.name} max")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))  # whole k, even for one iteration
    ax.set_xlabel("iteration k")
    ax.set_ylabel("end-effector error (mm)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    out.append(_save(fig, outdir / "error_iterations.png", plt))

    fig, ax = plt.subplots(figsize=(10, 4))
    width = 0.8 / len(report.runs)
    x = np.arange(arm.N_MUSCLES)
    for i, run in enumerate(report.runs):
        ax.bar(x + i * width, run.final.muscle_rms_mm, width, label=f"{run.name}, k={run.final.k}")
    ax.set_xticks(x + 0.4 - width / 2, arm.MUSCLE_NAMES, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("RMS muscle-length error (mm)")
    ax.legend(fontsize=7)
    out.append(_save(fig, outdir / "muscle_errors.png", plt))
    return out


def _save(fig, path: Path, plt) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
