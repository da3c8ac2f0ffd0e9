"""`daif-mav paper`: the paper's section V experiment, reproduced as figures and numbers.

Every controller at every delay of Fig. 10's sweep, on the paper's scenario (see
``sim.closed_loop.Scenario`` defaults and README "How D-AIF works here" for each choice).
Writes Figs. 5-10 as PNGs and ``metrics.json`` into ``--out``.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from daif_mav.core import CONTROLLERS
from daif_mav.errors import UsageError

from .closed_loop import RunResult, Scenario, simulate_batch

PAPER_CONTROLLERS = ["daif", "aifc", "pi", "smith", "daif+"]
PAPER_DELAYS = [0.1, 0.2, 0.3, 0.4, 0.5]
LABELS = {"daif": "D-AIFC", "aifc": "AIFC", "pi": "PI (raw delayed error)",
          "smith": "Smith-predictor PI", "daif+": "D-AIFC+ (disturbance inferred)"}
METRIC_KEYS = ("controller", "delay_s", "rms_cross_track_m", "max_cross_track_m", "rms_spe",
               "control_energy", "diverged", "diverged_at_s", "disturbance_peak_m",
               "rms_along_track_m", "mean_free_energy", "saturations")


def paper_scenarios(controllers=None, delays=None, seed: int = 0, record_every: int = 10) -> list[Scenario]:
    controllers = list(controllers or PAPER_CONTROLLERS)
    delays = list(delays or PAPER_DELAYS)
    return [Scenario(controller=c, delay_s=d, seed=seed, record_every=record_every)
            for c in controllers for d in delays]


@dataclass
class PaperRuns:
    """What the experiment produced: the metrics of every run, the full time series of the runs
    the figures show (every controller at the first delay; all runs with ``full``), and
    D-AIFC's SPE per delay for Fig. 10."""

    metrics: list[dict]
    results: list[RunResult]
    spe_by_delay: dict


def _task(group: list[Scenario]):
    """One unit of parallel work: one controller's runs in one batch, time series recorded
    (and D-AIFC's SPE after the settling time, for Fig. 10)."""
    series: list = []
    results = simulate_batch(group, record=True, spe_series=series if group[0].controller == "daif" else None)
    return results, series


def run_paper(controllers=None, delays=None, seed: int = 0, jobs: int | None = None,
              record_every: int = 10, full: bool = False) -> PaperRuns:
    """Every (controller, delay) pair: one batch per controller (its runs in lockstep, time
    series recorded), in parallel processes (``jobs``). The figures' runs are every controller
    at the first delay (all runs with ``full``)."""
    controllers = list(controllers or PAPER_CONTROLLERS)
    delays = list(delays or PAPER_DELAYS)
    scenarios = paper_scenarios(controllers, delays, seed, record_every)
    groups = [[sc for sc in scenarios if sc.controller == c] for c in controllers]
    # longest first, so both processes stay busy to the end (diverging runs stop early)
    weight = {"daif+": 3, "daif": 2, "smith": 1}
    groups.sort(key=lambda g: -weight.get(g[0].controller, 0))
    jobs = jobs or os.cpu_count() or 1
    if jobs == 1:
        done = [_task(g) for g in groups]
    else:
        with multiprocessing.get_context("fork").Pool(min(jobs, len(groups))) as pool:
            done = pool.map(_task, groups, chunksize=1)
    by_key, results, spe = {}, [], {}
    for runs, series in done:
        for r in runs:
            by_key[(r.scenario.controller, r.scenario.delay_s)] = r.metrics
        results += runs if full else runs[:1]
        if series:
            t = np.array([ts for ts, _ in series])
            values = np.array([v for _, v in series])
            for j, r in enumerate(runs):
                spe[r.scenario.delay_s] = (t, values[:, j])
    order = {(sc.controller, sc.delay_s): i for i, sc in enumerate(scenarios)}
    results.sort(key=lambda r: order[(r.scenario.controller, r.scenario.delay_s)])
    metrics = [by_key[(sc.controller, sc.delay_s)] for sc in scenarios]
    return PaperRuns(metrics, results, dict(sorted(spe.items())))


def metrics_document(runs: PaperRuns) -> dict:
    sc = runs.results[0].scenario
    return {"runs": [{k: m.get(k) for k in METRIC_KEYS} for m in runs.metrics],
            "scenario": {"start": [-3.0, -3.0], "duration_s": 30.0, "dt_s": sc.dt_s,
                         "disturbance": "(-40, -50) m/s^2 from 5 s to 7 s",
                         "gains": {"k1": 200, "k2": 500, "kappa_mu": 100, "kappa_u": 200},
                         "noise_var": 1e-3, "seed": sc.seed}}


def _label(r: RunResult) -> str:
    text = LABELS.get(r.scenario.controller, r.scenario.controller)
    if r.metrics["diverged"]:
        text += f" (diverged at {r.metrics['diverged_at_s']:.2f} s)"
    return text


def write_figures(runs: PaperRuns, out: Path, delay_s: float = 0.1) -> list[Path]:
    """Figs. 5-10 of the paper (5-9 at ``delay_s``, 10: D-AIFC's SPE per delay), plus a summary."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = runs.results
    at = [r for r in results if abs(r.scenario.delay_s - delay_s) < 1e-9]
    paths = []

    def save(fig, name):
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    # Fig. 5: trajectories
    fig, ax = plt.subplots(figsize=(7, 6))
    line = results[0].scenario.path
    ends = np.array([line.state(0.0)[:2], line.state(30.0)[:2]])
    ax.plot(ends[:, 0], ends[:, 1], "k--", lw=1, label="target line -X+Y+1=0")
    for r in at:
        ax.plot(r.x_true[:, 0], r.x_true[:, 1], label=_label(r))
    ax.plot(-3, -3, "ko")
    ax.set(xlabel="X (m)", ylabel="Y (m)", title=f"Fig. 5 - trajectory (delay {delay_s} s)")
    ax.set_xlim(-5, 25)
    ax.set_ylim(-6, 25)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, "fig5_trajectory.png")

    def series(name, title, ylabel, value, log=False, rs=None, label=_label):
        fig, ax = plt.subplots(figsize=(8, 4.5))
        for r in rs or at:
            v = value(r)
            if v is None or not np.any(np.isfinite(v)):
                continue
            ax.plot(r.t, v, label=label(r), lw=1)
        if log:
            ax.set_yscale("symlog", linthresh=1.0)
        ax.axvspan(5, 7, color="orange", alpha=0.15, label="disturbance")
        ax.set(xlabel="t (s)", ylabel=ylabel, title=title)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        save(fig, name)

    series("fig6_control.png", f"Fig. 6 - control |a| (delay {delay_s} s)", "|a| (m/s^2)",
           lambda r: np.linalg.norm(r.u, axis=1), log=True)
    series("fig7_spe.png", f"Fig. 7 - sensory prediction error (delay {delay_s} s)", "|y - Cx|",
           lambda r: r.spe if np.any(np.isfinite(r.spe)) else None)
    series("fig8_tracking_error.png", f"Fig. 8 - cross-track error D(t) (delay {delay_s} s)", "D (m)",
           lambda r: r.cross_track)
    series("fig9_free_energy.png", f"Fig. 9 - free energy (delay {delay_s} s)", "F (nats)",
           lambda r: r.free_energy if np.any(np.isfinite(r.free_energy)) else None, log=True)
    # Fig. 10: the raw SPE traces of different delays lie on top of each other, so show each
    # delay's 0.5 s moving RMS, with distinct line styles
    fig, ax = plt.subplots(figsize=(8, 4.5))
    styles = ["-", "--", "-.", ":", (0, (5, 1))]
    for j, (d, (t, spe)) in enumerate(runs.spe_by_delay.items()):
        n = max(1, int(round(0.5 / max(float(np.median(np.diff(t))), 1e-9)))) if len(t) > 1 else 1
        rms = np.sqrt(np.convolve(spe ** 2, np.ones(n) / n, mode="valid"))  # trailing window
        ax.plot(t[n - 1:], rms, lw=1.4, ls=styles[j % len(styles)], label=f"delay {d:.1f} s (RMS {np.sqrt(np.mean(spe ** 2)):.4f})")
    ax.axvspan(5, 7, color="orange", alpha=0.15, label="disturbance")
    ax.set(xlabel="t (s)", ylabel="|y - Cx|, 0.5 s moving RMS",
           title="Fig. 10 - D-AIFC sensory prediction error per delay (after 3 s)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, "fig10_spe_per_delay.png")

    # summary: RMS cross-track per controller and delay
    fig, ax = plt.subplots(figsize=(8, 4.5))
    controllers = list(dict.fromkeys(m["controller"] for m in runs.metrics))
    delays = sorted({m["delay_s"] for m in runs.metrics})
    width = 0.8 / max(1, len(controllers))
    for j, c in enumerate(controllers):
        vals, marks = [], []
        for d in delays:
            m = next(m for m in runs.metrics if m["controller"] == c and m["delay_s"] == d)
            vals.append(np.nan if m["diverged"] else m["rms_cross_track_m"])
            marks.append(m["diverged"])
        xs = np.arange(len(delays)) + j * width
        ax.bar(xs, vals, width, label=LABELS.get(c, c))
        for x, m in zip(xs, marks):
            if m:
                ax.text(x, 0, "div", ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_xticks(np.arange(len(delays)) + 0.4 - width / 2, [f"{d:.1f}" for d in delays])
    ax.set(xlabel="input delay (s)", ylabel="RMS cross-track after 3 s (m)",
           title="RMS cross-track error per controller ('div' = diverged)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    save(fig, "summary_rms_cross_track.png")
    return paths


def print_table(metrics: list[dict]) -> None:
    print(f"{'controller':<10} {'delay_s':>7} {'rms_D_m':>9} {'max_D_m':>9} {'peak_dist_m':>11} "
          f"{'rms_spe':>9} {'energy':>11}  diverged")
    for m in metrics:
        def f(v, w=9, p=4):
            return f"{v:>{w}.{p}f}" if isinstance(v, float) else f"{'-':>{w}}"
        div = f"at {m['diverged_at_s']:.2f} s" if m["diverged"] else "no"
        print(f"{m['controller']:<10} {m['delay_s']:>7.2f} {f(m['rms_cross_track_m'])} "
              f"{f(m['max_cross_track_m'])} {f(m['disturbance_peak_m'], 11)} {f(m['rms_spe'])} "
              f"{f(m['control_energy'], 11, 1)}  {div}")


def _floats(text: str, option: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{option} takes comma-separated numbers, got {text!r}") from None
    if not values or any(not np.isfinite(v) or v < 0 for v in values):
        raise UsageError(f"{option} needs non-negative numbers, got {text!r}")
    return values


def run(args) -> int:
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    unknown = [c for c in controllers if c not in CONTROLLERS]
    if unknown or not controllers:
        raise UsageError(f"--controllers: unknown {', '.join(unknown) or '(none)'}; "
                         f"choose from {', '.join(CONTROLLERS)}")
    delays = _floats(args.delays, "--delays")
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot create the folder ({exc.strerror})") from None
    t0 = time.perf_counter()
    runs = run_paper(controllers, delays, args.seed, args.jobs, full=bool(args.rrd))
    t_sim = time.perf_counter() - t0
    (out / "metrics.json").write_text(json.dumps(metrics_document(runs), indent=2))
    write_figures(runs, out, delays[0])
    if args.rrd:
        from daif_mav.viz.paper import record_paper_runs  # lazy: rerun-sdk loads only with --rrd
        record_paper_runs(runs.results, args.rrd)
    print_table(runs.metrics)
    print(f"\n{len(runs.metrics)} runs simulated in {t_sim:.1f} s, total {time.perf_counter() - t0:.1f} s; "
          f"figures and metrics.json in {out}/")
    return 0


def register(sub) -> None:
    p = sub.add_parser("paper", help="reproduce the paper's simulation (figures + metrics.json)",
                       description=__doc__)
    p.add_argument("--out", default="paper-out", help="output folder (default ./paper-out)")
    p.add_argument("--controllers", default=",".join(PAPER_CONTROLLERS),
                   help="comma-separated controllers (default %(default)s)")
    p.add_argument("--delays", default=",".join(str(d) for d in PAPER_DELAYS),
                   help="comma-separated input delays in s; figs. 5-9 use the first (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--jobs", type=int, default=None, help="parallel processes (default: all cores)")
    p.add_argument("--rrd", default=None, help="also record every run to this rerun .rrd file")
    p.set_defaults(func=run)
