"""``daif-mav sweep``: Monte Carlo grids over controllers x delays x delay mismatch x disturbance
size x seeds, run in batches (:func:`daif_mav.sim.closed_loop.simulate_batch`) on local processes or a Dask
cluster, written as a tidy table (CSV + JSON, one row per run) and summary PNGs.

The grid is expanded in a fixed order and cut into batches of one controller each; a run's
numbers depend only on its own parameters (the batched plant and controllers are elementwise across runs), so
the table is identical whether the sweep ran serially, on local processes or on Dask.

Mismatch m: the controller assumes a delay of ``delay_s * (1 + m)`` (m = -0.5 ... +1 is the
issue's -50 % ... +100 %). Disturbance size s scales the paper's (-40, -50) m/s^2 window from 5 s
to 7 s (s = 0: no disturbance).

With ``airframes`` the grid is controllers x airframe presets x winds x delays x seeds instead:
companion-like flights (:func:`sim.closed_loop.airframe_scenario`: the companion's profile of
the autopilot family, never the preset) through named wind cases (:data:`WIND_CASES`), and the
outputs add ``airframes.md`` (peak and calm RMS cross-track per controller x preset x delay)
and ``airframes.png``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import sys
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

from daif_mav.core import CONTROLLERS
from daif_mav.core.daif_plus import infer_delay_config

from daif_mav.errors import UsageError

from .airframes import AIRFRAMES
from .closed_loop import PAPER_DISTURBANCE, Scenario, airframe_scenario, simulate_batch
from .plants import PLANTS, Disturbance
from .wind import CALM, Gust, Turbulence, Wind, WindStep, wind_from

SIDE_FROM_DEG = 135.0   # across the paper's line (it heads 45 deg): the real-SITL side wind
#: the sweeps' wind cases: the issue's 6 m/s step from the side (12 s: 7 s into tracking), a
#: 1-cos gust of the same peak over 3 s, Dryden turbulence (MIL-F-8785C, 10 m, 5 m/s)
WIND_CASES = {
    "calm": CALM,
    "step": Wind(steps=(WindStep(12.0, wind_from(6.0, SIDE_FROM_DEG)),)),
    "gust": Wind(gusts=(Gust(12.0, 3.0, wind_from(6.0, SIDE_FROM_DEG)),)),
    "light": Wind(turbulence=Turbulence("light")),
    "moderate": Wind(turbulence=Turbulence("moderate")),
}

METRICS = ("rms_cross_track_m", "max_cross_track_m", "rms_along_track_m", "rms_spe",
           "mean_free_energy", "control_energy", "saturations", "disturbance_peak_m",
           "diverged", "diverged_at_s")
GRID_COLUMNS = ("run", "controller", "airframe", "wind", "delay_s", "mismatch", "assumed_delay_s",
                "disturbance_scale", "seed")
COLUMNS = GRID_COLUMNS + METRICS


class SweepError(ValueError):
    """A bad sweep specification (the CLI turns it into a one-line usage error)."""


@dataclass(frozen=True)
class SweepSpec:
    """The grid and the scenario it varies (everything not in the grid is the paper's)."""

    controllers: tuple[str, ...] = ("daif", "daif+")
    delays_s: tuple[float, ...] = (0.1, 0.3, 0.5)
    mismatch: tuple[float, ...] = (0.0,)
    disturbance: tuple[float, ...] = (1.0,)
    seeds: tuple[int, ...] = tuple(range(5))
    duration_s: float | None = None   # None: 30 s (paper), 25 s (airframes)
    dt_s: float | None = None         # None: 1 ms (paper), 20 ms (airframes: 50 Hz telemetry)
    plant: str = "paper-uav"
    infer_delay: bool = False      # daif+ infers the delay (its assumed one is the prior)
    airframes: tuple[str, ...] = ()   # non-empty: the airframe grid (module docstring)
    winds: tuple[str, ...] = ("calm", "step")

    def __post_init__(self):
        if self.duration_s is None:
            object.__setattr__(self, "duration_s", 25.0 if self.airframes else 30.0)
        if self.dt_s is None:
            object.__setattr__(self, "dt_s", 0.02 if self.airframes else 1e-3)
        for a in self.airframes:
            if a not in AIRFRAMES:
                raise SweepError(f"unknown airframe {a!r}; choose from {', '.join(AIRFRAMES)}")
        for w in self.winds:
            if w not in WIND_CASES:
                raise SweepError(f"unknown wind {w!r}; choose from {', '.join(WIND_CASES)}")
        if not self.winds:
            raise SweepError("winds: empty list")
        if not self.controllers:
            raise SweepError("no controllers given")
        for c in self.controllers:
            if c not in CONTROLLERS:
                raise SweepError(f"unknown controller {c!r}; choose from {', '.join(CONTROLLERS)}")
        if self.plant not in PLANTS:
            raise SweepError(f"unknown plant {self.plant!r}; choose from {', '.join(PLANTS)}")
        for name, values in (("delays", self.delays_s), ("mismatch", self.mismatch),
                             ("disturbance", self.disturbance), ("seeds", self.seeds)):
            if not values:
                raise SweepError(f"{name}: empty list")
            if not all(math.isfinite(v) for v in values):
                raise SweepError(f"{name}: values must be finite, got {list(values)}")
        if any(d < 0 for d in self.delays_s):
            raise SweepError(f"delays must be >= 0 s, got {list(self.delays_s)}")
        if any(m < -1 for m in self.mismatch):
            raise SweepError(f"mismatch must be >= -1 (an assumed delay >= 0), got {list(self.mismatch)}")
        if any(s < 0 for s in self.disturbance):
            raise SweepError(f"disturbance scales must be >= 0, got {list(self.disturbance)}")
        if not (self.duration_s > 0 and self.dt_s > 0 and self.dt_s <= self.duration_s):
            raise SweepError(f"need 0 < dt_s <= duration_s, got dt_s={self.dt_s}, duration_s={self.duration_s}")

    @property
    def n_runs(self) -> int:
        if self.airframes:
            return (len(self.controllers) * len(self.airframes) * len(self.winds) * len(self.delays_s)
                    * len(self.seeds))
        return (len(self.controllers) * len(self.delays_s) * len(self.mismatch)
                * len(self.disturbance) * len(self.seeds))

    def runs(self) -> list[dict]:
        """The grid, expanded in a fixed order: one dict of grid columns per run."""
        out = []
        if self.airframes:
            for c in self.controllers:
                for a in self.airframes:
                    for w in self.winds:
                        for d in self.delays_s:
                            for s in self.seeds:
                                out.append({"run": len(out), "controller": c, "airframe": a, "wind": w,
                                            "delay_s": float(d), "mismatch": 0.0, "assumed_delay_s": float(d),
                                            "disturbance_scale": 0.0, "seed": int(s)})
            return out
        for c in self.controllers:
            for dist in self.disturbance:
                for m in self.mismatch:
                    for d in self.delays_s:
                        for s in self.seeds:
                            out.append({"run": len(out), "controller": c, "airframe": None, "wind": None,
                                        "delay_s": float(d),
                                        "mismatch": float(m), "assumed_delay_s": float(d) * (1.0 + m),
                                        "disturbance_scale": float(dist), "seed": int(s)})
        return out

    def scenario(self, run: dict) -> Scenario:
        """The closed-loop scenario of one grid cell."""
        if run.get("airframe"):
            return airframe_scenario(run["controller"], run["airframe"], run["delay_s"],
                                     wind=WIND_CASES[run["wind"]], seed=run["seed"],
                                     duration_s=self.duration_s, dt_s=self.dt_s)
        s = run["disturbance_scale"]
        dists = () if s == 0 else (Disturbance(PAPER_DISTURBANCE.start_s, PAPER_DISTURBANCE.end_s,
                                               tuple(a * s for a in PAPER_DISTURBANCE.accel)),)
        extra = {}
        if self.infer_delay and run["controller"] == "daif+":
            extra["config"] = infer_delay_config()
        return Scenario(controller=run["controller"], plant=self.plant, duration_s=self.duration_s, **extra,
                        dt_s=self.dt_s, delay_s=run["delay_s"], assumed_delay_s=run["assumed_delay_s"],
                        disturbances=dists, seed=run["seed"])


def _run_batch(payload: tuple[SweepSpec, list[dict]]) -> list[dict]:
    """Worker: one batch of runs (same controller) -> rows."""
    spec, runs = payload
    metrics = simulate_batch([spec.scenario(r) for r in runs])
    rows = []
    for r, m in zip(runs, metrics):
        row = dict(r)
        for name in METRICS:
            v = m[name]
            row[name] = None if isinstance(v, float) and not math.isfinite(v) else v
        rows.append(row)
    return rows


def batches(spec: SweepSpec, batch_size: int) -> list[list[dict]]:
    """The runs cut into batches of one controller, at most ``batch_size`` each."""
    if batch_size < 1:
        raise SweepError(f"batch size must be >= 1, got {batch_size}")
    by_ctrl: dict[tuple, list[dict]] = {}
    for r in spec.runs():
        # a preset's runs of one delay share a batch: the companion's autopilot model steps its
        # rows on one time grid (a run's numbers do not depend on its batch either way)
        by_ctrl.setdefault((r["controller"], r["airframe"], r["delay_s"] if r["airframe"] else None), []).append(r)
    out = []
    for runs in by_ctrl.values():
        # similar assumed delays share a batch (daif+'s delay bank is sized by the largest);
        # a run's numbers do not depend on its batch, so this only changes the speed
        runs = sorted(runs, key=lambda r: (r["assumed_delay_s"], r["run"]))
        for i in range(0, len(runs), batch_size):
            out.append(runs[i:i + batch_size])
    return out


def default_batch_size(spec: SweepSpec, workers: int) -> int:
    """About one batch per worker, at most 512 runs each (numpy's per-call overhead is paid once
    per step for the whole batch; measured: B = 500 steps a run about 2x faster than B = 100)."""
    per_ctrl = spec.n_runs // (len(spec.controllers) * max(1, len(spec.airframes)))
    want = max(1, math.ceil(spec.n_runs / max(1, workers)))
    return max(1, min(512, want, per_ctrl))


class Progress:
    """A one-line progress bar with rate and ETA on a terminal (stderr); silent otherwise."""

    def __init__(self, total: int, stream=None, enabled: bool | None = None):
        self.total, self.done = total, 0
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.t0 = time.monotonic()

    def update(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        el = time.monotonic() - self.t0
        frac = self.done / self.total if self.total else 1.0
        rate = self.done / el if el > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        eta_s = f"{int(eta) // 60:d}:{int(eta) % 60:02d}" if math.isfinite(eta) else "--:--"
        self.stream.write(f"\r[{bar}] {100 * frac:5.1f}% {self.done}/{self.total} runs "
                          f"{rate:6.1f} runs/s  ETA {eta_s} ")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def run_sweep(spec: SweepSpec, workers: int | None = None, dask_address: str | None = None,
              batch_size: int | None = None, progress: Callable[[int], None] | None = None,
              dask_client=None, dask_timeout_s: float = 10.0) -> list[dict]:
    """Run every cell of the grid; rows sorted by run index.

    ``workers``: local processes (default: all cores; 1 runs in this process).
    ``dask_address`` / ``dask_client``: run the batches on an existing Dask cluster instead.
    """
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    if workers < 1:
        raise SweepError(f"workers must be >= 1, got {workers}")
    bs = batch_size or default_batch_size(spec, workers)
    todo = [(spec, b) for b in batches(spec, bs)]
    rows: list[dict] = []
    tick = progress or (lambda n: None)
    if dask_address is not None or dask_client is not None:
        try:
            from dask.distributed import Client, as_completed as dask_completed
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise SweepError("--dask needs the 'distributed' package (pip install dask distributed)") from exc
        client = dask_client
        own = client is None
        if own:
            try:
                client = Client(dask_address, timeout=dask_timeout_s)
            except (OSError, TimeoutError) as exc:
                raise SweepError(f"cannot reach the Dask scheduler at {dask_address}: {exc}") from None
        try:
            futures = client.map(_run_batch, todo, pure=False)
            for fut in dask_completed(futures):
                part = fut.result()
                rows.extend(part)
                tick(len(part))
        finally:
            if own:
                client.close()
    elif workers == 1 or len(todo) == 1:
        for item in todo:
            part = _run_batch(item)
            rows.extend(part)
            tick(len(part))
    else:
        with ProcessPoolExecutor(max_workers=min(workers, len(todo))) as pool:
            futs = [pool.submit(_run_batch, item) for item in todo]
            for fut in as_completed(futs):
                part = fut.result()
                rows.extend(part)
                tick(len(part))
    rows.sort(key=lambda r: r["run"])
    return rows


# -- outputs -----------------------------------------------------------------------------------

def write_table(rows: Sequence[dict], spec: SweepSpec, out: Path) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = out / "runs.csv", out / "runs.json"
    with csv_path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r[k] is None else r[k]) for k in COLUMNS})
    grid = asdict(spec)
    json_path.write_text(json.dumps({"grid": grid, "columns": list(COLUMNS), "runs": list(rows)},
                                    indent=1) + "\n")
    return csv_path, json_path


def _quantiles(values: list[float]) -> tuple[float, float, float]:
    import numpy as np
    a = np.array(values, dtype=float)
    return float(np.median(a)), float(np.quantile(a, 0.1)), float(np.quantile(a, 0.9))


def plot_summary(rows: Sequence[dict], spec: SweepSpec, out: Path) -> list[Path]:
    """error_vs_delay.png (median and 10-90 % band per controller) and mismatch_heatmap.png."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    m0 = 0.0 if 0.0 in spec.mismatch else spec.mismatch[0]
    dists = list(spec.disturbance)
    metrics = [("rms_cross_track_m", "RMS cross-track error (m)"),
               ("disturbance_peak_m", "peak |D| during + 5 s after the disturbance (m)")]
    fig, axes = plt.subplots(len(metrics), len(dists), figsize=(4.6 * len(dists), 3.6 * len(metrics)),
                             squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for col, s in enumerate(dists):
        for row_i, (metric, label) in enumerate(metrics):
            ax = axes[row_i][col]
            for ci, c in enumerate(spec.controllers):
                xs, med, lo, hi, div = [], [], [], [], []
                for d in spec.delays_s:
                    cell = [r for r in rows if r["controller"] == c and r["delay_s"] == d
                            and r["mismatch"] == m0 and r["disturbance_scale"] == s]
                    ok = [r[metric] for r in cell if not r["diverged"] and r[metric] is not None]
                    if ok:
                        q = _quantiles(ok)
                        xs.append(d); med.append(q[0]); lo.append(q[1]); hi.append(q[2])
                    if cell and sum(r["diverged"] for r in cell) > len(cell) / 2:
                        div.append(d)
                colour = colours[ci % len(colours)]
                if xs:
                    ax.plot(xs, med, "o-", color=colour, label=c)
                    ax.fill_between(xs, lo, hi, color=colour, alpha=0.2)
                if div:  # x at the bottom: most seeds diverged at that delay
                    lab = f"{c}: diverged" + ("" if len(div) < len(spec.delays_s) else " at every delay")
                    ax.plot(div, [0.0] * len(div), "x", color=colour, ms=8, mew=2, clip_on=False,
                            transform=ax.get_xaxis_transform(), label=lab if not xs or row_i == 0 else None)
            if metric == "disturbance_peak_m" and s == 0:
                ax.text(0.5, 0.5, "no disturbance", transform=ax.transAxes, ha="center", color="grey")
            elif not any(len(line.get_xdata()) and line.get_linestyle() != "None" for line in ax.lines):
                ax.text(0.5, 0.5, "no finite values", transform=ax.transAxes, ha="center", color="grey")
            ax.set_xlabel("true input delay (s)")
            ax.set_ylabel(label, fontsize=8)
            ax.set_title(f"disturbance x{s:g}, mismatch {m0:+.0%}", fontsize=9)
            ax.grid(alpha=0.3)
            if row_i == 0 and col == 0 and ax.lines:
                ax.legend(fontsize=7)
    fig.suptitle(f"{len(spec.seeds)} seeds per point: median and 10-90 % band")
    fig.tight_layout()
    p = out / "error_vs_delay.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    s = max(dists)
    fig, axes = plt.subplots(1, len(spec.controllers), squeeze=False, sharey=True, layout="constrained",
                             figsize=(1.2 + 0.75 * len(spec.delays_s) * len(spec.controllers) + 1.5,
                                      1.6 + 0.42 * len(spec.mismatch)))
    vals = [r["rms_cross_track_m"] for r in rows if not r["diverged"] and r["rms_cross_track_m"]]
    vmin, vmax = (min(vals), max(vals)) if vals else (1e-3, 1.0)
    from matplotlib.colors import LogNorm
    norm = LogNorm(vmin=max(vmin, 1e-4), vmax=max(vmax, vmin * 1.01, 1e-3))
    for ci, c in enumerate(spec.controllers):
        ax = axes[0][ci]
        grid = np.full((len(spec.mismatch), len(spec.delays_s)), np.nan)
        labels = [["" for _ in spec.delays_s] for _ in spec.mismatch]
        for mi, m in enumerate(spec.mismatch):
            for di, d in enumerate(spec.delays_s):
                cell = [r for r in rows if r["controller"] == c and r["delay_s"] == d
                        and r["mismatch"] == m and r["disturbance_scale"] == s]
                n_div = sum(r["diverged"] for r in cell)
                ok = [r["rms_cross_track_m"] for r in cell if not r["diverged"] and r["rms_cross_track_m"]]
                if ok and n_div <= len(cell) / 2:
                    grid[mi, di] = float(np.median(ok))
                    labels[mi][di] = f"{grid[mi, di]:.2g}" + (f"\n{n_div} div" if n_div else "")
                elif cell:
                    labels[mi][di] = f"div\n{n_div}/{len(cell)}"
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis", norm=norm)
        for mi in range(len(spec.mismatch)):
            for di in range(len(spec.delays_s)):
                ax.text(di, mi, labels[mi][di], ha="center", va="center", fontsize=7,
                        color="white" if math.isnan(grid[mi, di]) or grid[mi, di] < math.sqrt(norm.vmin * norm.vmax) else "black")
        ax.set_facecolor("#b03030")
        ax.set_xticks(range(len(spec.delays_s)), [f"{d:g}" for d in spec.delays_s])
        ax.set_yticks(range(len(spec.mismatch)), [f"{m:+.0%}" for m in spec.mismatch])
        ax.set_xlabel("true input delay (s)")
        if ci == 0:
            ax.set_ylabel("assumed-delay mismatch")
        ax.set_title(c)
    fig.colorbar(im, ax=axes[0].tolist(), label="median RMS cross-track (m)\nred: most seeds diverged",
                 fraction=0.04, pad=0.02)
    fig.suptitle(f"delay x mismatch, disturbance x{s:g}", fontsize=10)
    p = out / "mismatch_heatmap.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def _airframe_metric(wind: str) -> tuple[str, str]:
    """(metric, label) a wind case is judged by: calm RMS, the peak after a step or gust, the
    maximum in turbulence."""
    if wind == "calm":
        return "rms_cross_track_m", "calm RMS"
    if WIND_CASES[wind].event_window() is not None:
        return "disturbance_peak_m", f"{wind} peak"
    return "max_cross_track_m", f"{wind} max"


def airframe_cells(rows: Sequence[dict], spec: SweepSpec) -> dict:
    """{(controller, airframe, wind, delay): median over seeds of the wind's metric, or the
    string "div" when most seeds diverged}."""
    import numpy as np
    cells: dict = {}
    for r in rows:
        cells.setdefault((r["controller"], r["airframe"], r["wind"], r["delay_s"]), []).append(r)
    out = {}
    for key, runs in cells.items():
        metric = _airframe_metric(key[2])[0]
        ok = [r[metric] for r in runs if not r["diverged"] and r[metric] is not None]
        out[key] = "div" if sum(r["diverged"] for r in runs) > len(runs) / 2 or not ok else float(np.median(ok))
    return out


def airframe_table(rows: Sequence[dict], spec: SweepSpec) -> str:
    """Markdown: one row per preset x delay, per controller the wind cases' metrics (m)."""
    cells = airframe_cells(rows, spec)
    labels = [_airframe_metric(w)[1] for w in spec.winds]
    head = "| airframe | delay (s) | " + " | ".join(f"{c} {lab}" for c in spec.controllers for lab in labels) + " |"
    lines = [head, "|" + "---|" * (2 + len(spec.controllers) * len(labels))]
    for a in spec.airframes:
        for d in spec.delays_s:
            vals = []
            for c in spec.controllers:
                for w in spec.winds:
                    v = cells.get((c, a, w, float(d)))
                    vals.append("-" if v is None else v if isinstance(v, str) else f"{v:.3f}")
            lines.append(f"| {a} | {d:g} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def plot_airframes(rows: Sequence[dict], spec: SweepSpec, out: Path) -> Path:
    """airframes.png: per wind case (rows) and preset (columns), the metric against the delay,
    one line per controller; a diverged cell is an x at the bottom."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = airframe_cells(rows, spec)
    nw, na = len(spec.winds), len(spec.airframes)
    fig, axes = plt.subplots(nw, na, figsize=(3.6 * na, 3.0 * nw), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, w in enumerate(spec.winds):
        for j, a in enumerate(spec.airframes):
            ax = axes[i][j]
            for ci, c in enumerate(spec.controllers):
                vals = [cells.get((c, a, w, float(d))) for d in spec.delays_s]
                xs = [d for d, v in zip(spec.delays_s, vals) if isinstance(v, float)]
                ys = [v for v in vals if isinstance(v, float)]
                col = colours[ci % len(colours)]
                ax.plot(xs, ys, "o-", color=col, label=c, ms=3)
                div = [d for d, v in zip(spec.delays_s, vals) if v == "div"]
                if div:
                    ax.plot(div, [0.0] * len(div), "x", color=col, ms=8, mew=2, clip_on=False,
                            transform=ax.get_xaxis_transform())
            ax.set_yscale("log")
            ax.set_title(f"{a}: {_airframe_metric(w)[1]}", fontsize=9)
            ax.set_xlabel("delay, round trip (s)", fontsize=8)
            ax.grid(alpha=0.3, which="both")
            if j == 0:
                ax.set_ylabel("cross-track (m)", fontsize=8)
            if i == 0 and j == 0:
                ax.legend(fontsize=7)
    fig.suptitle(f"airframe presets: median over {len(spec.seeds)} seed(s)", fontsize=10)
    fig.tight_layout()
    p = out / "airframes.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


# -- CLI ---------------------------------------------------------------------------------------

def _floats(text: str, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise SweepError(f"--{what}: expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise SweepError(f"--{what}: empty list")
    return vals


def _seeds(value) -> tuple[int, ...]:
    if isinstance(value, bool):
        raise SweepError(f"seeds: expected a count or a list, got {value!r}")
    if isinstance(value, int):
        if value < 1:
            raise SweepError(f"seeds: need at least 1, got {value}")
        return tuple(range(value))
    if isinstance(value, str):
        if "," not in value and value.strip().isdigit():
            return _seeds(int(value))
        try:
            return tuple(int(v) for v in value.split(",") if v.strip())
        except ValueError:
            raise SweepError(f"--seeds: expected a count or comma-separated integers, got {value!r}") from None
    try:
        return tuple(int(v) for v in value)
    except (TypeError, ValueError):
        raise SweepError(f"seeds: expected a count or a list of integers, got {value!r}") from None


_TOML_KEYS = {"controllers", "delays", "mismatch", "disturbance", "seeds", "duration_s", "dt_s",
              "plant", "workers", "batch_size", "dask", "infer_delay", "airframes", "winds"}


def spec_from_args(args) -> tuple[SweepSpec, dict]:
    """The spec from an optional TOML file, overridden by the flags given."""
    conf: dict = {}
    if args.config:
        try:
            conf = tomllib.loads(Path(args.config).read_text())
        except FileNotFoundError:
            raise SweepError(f"config file not found: {args.config}") from None
        except tomllib.TOMLDecodeError as exc:
            raise SweepError(f"{args.config}: {exc}") from None
        unknown = set(conf) - _TOML_KEYS
        if unknown:
            raise SweepError(f"{args.config}: unknown keys {sorted(unknown)}; known: {sorted(_TOML_KEYS)}")

    def pick(flag_value, key, conv):
        if flag_value is not None:
            return conv(flag_value)
        if key in conf:
            v = conf[key]
            return conv(",".join(map(str, v)) if isinstance(v, list) and conv is not _seeds else v)
        return None

    kw = {}
    c = pick(args.controllers, "controllers", lambda v: tuple(x.strip() for x in str(v).split(",") if x.strip()))
    if c is not None:
        kw["controllers"] = c
    for flag, key, name in ((args.delays, "delays", "delays_s"), (args.mismatch, "mismatch", "mismatch"),
                            (args.disturbance, "disturbance", "disturbance")):
        v = pick(flag, key, lambda x, key=key: _floats(str(x), key))
        if v is not None:
            kw[name] = v
    s = pick(args.seeds, "seeds", _seeds)
    if s is not None:
        kw["seeds"] = s
    for flag, key in ((args.duration, "duration_s"), (args.dt, "dt_s")):
        v = pick(flag, key, float)
        if v is not None:
            kw[key] = v
    for flag, key in ((args.airframes, "airframes"), (args.winds, "winds")):
        v = pick(flag, key, lambda v: tuple(x.strip() for x in str(v).split(",") if x.strip()))
        if v is not None:
            kw[key] = v
    p = pick(args.plant, "plant", str)
    if p is not None:
        kw["plant"] = p
    if args.infer_delay or conf.get("infer_delay"):
        kw["infer_delay"] = True
    try:
        spec = SweepSpec(**kw)
    except TypeError as exc:
        raise SweepError(str(exc)) from None
    run_opts = {"workers": pick(args.workers, "workers", int),
                "batch_size": pick(args.batch_size, "batch_size", int),
                "dask": pick(args.dask, "dask", str)}
    return spec, run_opts


def _cmd(args) -> int:
    if args.companion:
        from .companion_sweep import run as companion_sweep  # lazy: the companion and emulator, only with --companion
        return companion_sweep(args)
    try:
        spec, opts = spec_from_args(args)
        if opts["workers"] is not None and opts["workers"] < 1:
            raise SweepError(f"--workers must be >= 1, got {opts['workers']}")
        if opts["batch_size"] is not None and opts["batch_size"] < 1:
            raise SweepError(f"--batch-size must be >= 1, got {opts['batch_size']}")
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise SweepError(f"--out {out} exists and is not a directory")
        bar = Progress(spec.n_runs, enabled=False if args.no_progress else None)
        t0 = time.monotonic()
        rows = run_sweep(spec, workers=opts["workers"], dask_address=opts["dask"],
                         batch_size=opts["batch_size"], progress=bar.update)
        bar.close()
        wall = time.monotonic() - t0
    except SweepError as exc:
        raise UsageError(str(exc)) from None
    csv_path, json_path = write_table(rows, spec, out)
    if spec.airframes:
        table = airframe_table(rows, spec)
        (out / "airframes.md").write_text(table)
        print(table)
        pngs = [out / "airframes.md", plot_airframes(rows, spec, out)]
    else:
        pngs = plot_summary(rows, spec, out)
    n_div = sum(r["diverged"] for r in rows)
    print(f"{len(rows)} runs in {wall:.1f} s ({len(rows) / wall:.1f} runs/s), {n_div} diverged")
    for p in (csv_path, json_path, *pngs):
        print(f"wrote {p}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep", help="Monte Carlo grid: controllers x delays x mismatch x disturbance x seeds",
        description=__doc__.split("\n\n")[0])
    p.add_argument("--config", metavar="FILE.toml",
                   help="grid in TOML (keys: controllers, delays, mismatch, disturbance, seeds, "
                        "duration_s, dt_s, plant, infer_delay, airframes, winds, workers, batch_size, "
                        "dask); flags override it")
    p.add_argument("--controllers", help=f"comma-separated, from {','.join(CONTROLLERS)} "
                                         "(default daif,daif+)")
    p.add_argument("--delays", help="true input delays in s, comma-separated (default 0.1,0.3,0.5)")
    p.add_argument("--mismatch", help="assumed-delay error as a fraction, e.g. -0.5,0,1 (default 0)")
    p.add_argument("--disturbance", help="scales of the paper's disturbance, e.g. 0,0.5,1 (default 1)")
    p.add_argument("--seeds", help="a count N (seeds 0..N-1) or comma-separated seeds (default 5)")
    p.add_argument("--duration", type=float, help="run length in s (default 30)")
    p.add_argument("--dt", type=float, help="step in s (default 0.001)")
    p.add_argument("--plant", help=f"one of {', '.join(PLANTS)} (default paper-uav)")
    p.add_argument("--airframes", help=f"comma-separated presets, from {','.join(AIRFRAMES)}: the grid "
                                       "becomes controllers x presets x winds x delays x seeds of "
                                       "companion-like flights (delays = the link's round trip)")
    p.add_argument("--winds", help=f"with --airframes: wind cases, from {','.join(WIND_CASES)} "
                                   "(default calm,step: a 6 m/s step from the side at 12 s)")
    p.add_argument("--infer-delay", action="store_true",
                   help="daif+ infers the delay online (its assumed delay is only the prior)")
    p.add_argument("--workers", type=int, help="local processes (default: all cores)")
    p.add_argument("--batch-size", type=int, help="runs stepped together per task (default: auto, <= 512)")
    p.add_argument("--dask", metavar="ADDRESS", help="run on an existing Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--companion", action="store_true",
                   help="whole companion flights against the emulator, in lockstep: controllers x --delays "
                        "(one-way link latencies, default 0.05,0.1,0.2,0.3,0.5) x --seeds (default 10), "
                        "--duration s of tracking (default 30), on --workers processes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    # let "--mismatch -0.5,0,1" read as a value, not as an option (argparse only knows "-0.5")
    p._negative_number_matcher = re.compile(r"^-\d+$|^-\d*\.\d+$|^-\d*\.?\d+([eE][-+]?\d+)?(,[-+]?[\d.eE+-]*)+$")
    p.set_defaults(func=_cmd)
