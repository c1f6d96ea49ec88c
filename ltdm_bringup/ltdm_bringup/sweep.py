"""The paper's studies (sections 5.1-5.2), one command each.

* ``compare``: DDILC and P-type ILC for ``experiment.iterations`` trials,
  CMC and the nonlinear PID for one trial each (they do not learn), on the
  same path; the comparison table of their last iterations.
* ``load``: closed-loop DDILC under 0, 5, ..., 30 % of the 2.5 kg rated load
  (the controller does not know the load), each for ``experiment.iterations``.
* ``replay``: DDILC without load, then open-loop replay of iteration k's
  activations (default: the last) under the same loads.

Every run is a log in ``out_dir/<study>/``; the table is printed, then written
to ``out_dir/<study>.md``. ``--effects`` runs them with the prototype's
hardware-like effects.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from ltdm_msgs_py import arm

from . import BringupError


def _row(label: str, s: dict) -> str:
    stats = " | ".join(f"{s[k]:.3f}" for k in ("mean_mm", "rms_mm", "max_mm", "mean_pct"))
    return f"| {label} | {s['k']} | {stats} |"


def sweep(study: str, values: dict[str, Any], out_dir: Path, *, replay_iteration: int | None = None) -> int:
    """Run one study; print and write its table. Returns the exit status."""
    from .cli import _print_summary
    from .replay import replay
    from .runner import Progress, make_config, run

    if study not in ("compare", "load", "replay"):
        raise BringupError(f"unknown study {study!r} (compare, load, replay)")
    checked = make_config(values)
    if not checked.record["record.enabled"]:
        raise BringupError("ltdm sweep writes a log per run: record.enabled=false is not possible here")
    if study == "replay" and replay_iteration is not None:
        n = checked.control["experiment.iterations"]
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
    rows: list[str] = []
    overwrite = checked.record["record.overwrite"]  # validated: the string "false" is False

    def one(label: str, vals: dict[str, Any]) -> Any:
        cfg = make_config(vals)
        path = folder / f"{label}.mcap"
        if path.exists() and not overwrite:
            raise BringupError(f"{path} exists (pass --set record.overwrite=true to replace it)")
        cfg.record["record.overwrite"] = overwrite
        print(f"== {study}: {label}", flush=True)
        res = run(cfg, log_path=path, on_iteration=_print_summary, progress=Progress())
        if res.interrupted:
            raise KeyboardInterrupt
        rows.append(_row(label, res.summaries[-1]))
        return res

    def studies() -> None:
        loads = [(f"load{int(round(f * 100)):02d}pct", f * arm.RATED_LOAD) for f in arm.LOAD_FRACTIONS]
        if study == "compare":
            for ctrl in ("ddilc", "pilc", "cmc", "pid"):
                vals = dict(values, **{"experiment.controller": ctrl})
                if ctrl in ("cmc", "pid"):
                    vals["experiment.iterations"] = 1
                one(ctrl, vals)
        elif study == "load":
            for label, kg in loads:
                one(f"ddilc-{label}", dict(values, **{"experiment.controller": "ddilc", "sim.payload": kg}))
        elif study == "replay":
            base = one("ddilc-learn", dict(values, **{"experiment.controller": "ddilc", "sim.payload": 0.0}))
            k = base.summaries[-1]["k"] if replay_iteration is None else replay_iteration
            from ltdm_control.logread import read_log

            learned = read_log(base.log_path, only={k})  # once for all the loads, that trial only
            for label, kg in loads:
                path = folder / f"replay{k}-{label}.mcap"
                if path.exists() and not overwrite:
                    raise BringupError(f"{path} exists (pass --set record.overwrite=true to replace it)")
                print(f"== replay of iteration {k}: {label}", flush=True)
                res = replay(base.log_path, k, payload=kg, out=str(path), on_iteration=_print_summary,
                             overrides={"record.overwrite": overwrite}, loaded=learned)  # fmt: skip
                if res.interrupted:
                    raise KeyboardInterrupt
                rows.append(_row(f"replay{k}-{label}", res.summaries[-1]))

    interrupted = ""
    try:
        studies()
    except KeyboardInterrupt:
        # The finished conditions still get their table; the cut one keeps its log (every
        # completed iteration readable), which a rerun will not overwrite unasked.
        interrupted = f"interrupted after {len(rows)} condition(s); the one running then kept its log"
    table = "\n".join(
        [
            f"# ltdm sweep {study}",
            "",
            "| run | last k | mean mm | rms mm | max mm | mean % |",
            "|---|---|---|---|---|---|",
            *rows,
            "",
            *([f"({interrupted})", ""] if interrupted else []),
        ]
    )
    print()
    print(table)  # first: if the table cannot be written, the results are still on the screen
    (out_dir / f"{study}.md").write_text(table)
    print(f"logs in {folder}, table in {out_dir / f'{study}.md'}")
    if interrupted:
        print(f"ltdm sweep {study}: {interrupted}", file=sys.stderr)
        return 130
    return 0
