"""``daif-mav paper --rrd FILE``: every offline paper run in one rerun recording.

All runs share one recording (application ``daif-mav-paper``) and one ``flight_time`` axis
(simulated seconds from 0); each run's dashboard lives under its own prefix
``runs/<controller>/delay_<ms>ms/`` (same entity names as a flight, planar frame "xy"). One
recording rather than one per run, because rerun overlays entities of one recording in one view,
not across recordings: the blueprint opens on comparison tabs (per delay: every controller's true
track, cross-track error, SPE and free energy overlaid), then one full dashboard tab per run.
"""

from __future__ import annotations

import re

import numpy as np

from . import rerun_api as rx
from .blueprint import compare_blueprint
from .dashboard import Layout, StepColumns

APP_ID = "daif-mav-paper"
RUN_COLORS = {"daif": (60, 130, 230), "aifc": (230, 80, 60), "pi": (240, 170, 40),
              "smith": (40, 170, 90), "daif+": (150, 90, 220)}


def run_prefix(controller: str, delay_s: float) -> str:
    """``runs/<controller>/delay_<ms>ms``; a '+' in a name becomes ``_plus`` (rerun entity paths
    and view queries reserve '+')."""
    name = re.sub(r"[^A-Za-z0-9_-]", "_", controller.replace("+", "_plus"))
    return f"runs/{name}/delay_{int(round(delay_s * 1000))}ms"


def run_title(controller: str, delay_s: float) -> str:
    return f"{controller} {delay_s:.2f} s"


def run_columns(r) -> StepColumns:
    """A RunResult as dashboard columns."""
    sc = r.scenario
    k = sc.path.n_axes
    t = np.asarray(r.t, dtype=float)
    target = np.array([sc.path.state(ti) for ti in t]) if len(t) else np.zeros((0, 2 * k))
    assumed = sc.delay_s if sc.assumed_delay_s is None else sc.assumed_delay_s
    kind = "velocity" if sc.plant == "velocity-loop" else "acceleration"
    return StepColumns(
        t, measured=r.y, target=target, setpoint=r.u, setpoint_kind=kind, belief=r.belief,
        predicted=r.predicted, truth=r.x_true,
        scalars={"cross_track_m": r.cross_track, "along_track_m": r.along_track, "spe": r.spe,
                 "free_energy": r.free_energy, "delay_estimate_s": np.full(len(t), assumed),
                 "configured_delay_s": np.full(len(t), sc.delay_s)})


def record_paper_runs(results, rrd_path) -> None:
    """Write every RunResult of ``results`` to ``rrd_path`` (see the module docstring)."""
    if not results:
        raise ValueError("no paper runs to record")
    keys = [(r.scenario.controller, r.scenario.delay_s) for r in results]
    runs = [(run_prefix(c, d), run_title(c, d)) for c, d in keys]
    delays = sorted({d for _, d in keys})
    groups = [(f"delay {d:.2f} s", [run_prefix(c, dd) for c, dd in keys if dd == d]) for d in delays]
    rec = rx.open_stream(APP_ID, recording_id="paper", rrd_path=rrd_path,
                         blueprint=compare_blueprint(runs, "xy", groups))
    try:
        rx.set_recording_name(rec, "daif-mav paper runs")
        duration = max(r.scenario.duration_s for r in results)
        for r, (c, d) in zip(results, keys):
            lay = Layout(run_prefix(c, d), "xy")
            lay.log_styles(rec, run_title(c, d), RUN_COLORS.get(c))
            path = r.scenario.path
            lay.log_target_path(rec, [path.state(ti)[:path.n_axes] for ti in np.linspace(0, duration, 61)]
                                if path.extend else path.points)
            lay.write_steps(rec, run_columns(r))
            m = r.metrics
            texts = [f"[info] {c}, input delay {d:.3f} s, plant {r.scenario.plant}, seed {r.scenario.seed}"]
            levels, times = ["INFO"], [0.0]
            if m.get("diverged"):
                texts.append(f"[failsafe] diverged at {m['diverged_at_s']:.2f} s")
                levels.append("ERROR")
                times.append(float(m["diverged_at_s"]))
            lay.write_events(rec, times, texts, levels)
    finally:
        rx.close(rec)
