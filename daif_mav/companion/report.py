"""What the companion says and reports (this module owns its wording): event lines, the live
status line, the tables.

* :func:`say` - an event line ``[tag] text`` on the terminal (clearing the live status line)
  and the same event on the dashboard;
* :func:`status_line` - the single vehicle's live status line;
* :func:`summary_table` / :func:`fleet_table` - the metrics documents printed at the end.
"""

from __future__ import annotations

import sys

from daif_mav.records import Event


def say(out, cfg, sink, tag: str, text: str, kind: str, level: str, t_s: float) -> None:
    """An event line ``[tag] text`` (clearing a live status line first), and on the dashboard."""
    if sys.stderr.isatty() and not cfg.quiet:
        out.write("\r\033[K")
    out.write(f"[{tag}] {text}\n")
    out.flush()
    if sink is not None:
        sink.log_event(Event(t_s, kind, text, level))


def status_line(v) -> str:
    """The live status line of a single-vehicle companion (fits 80 columns)."""
    m = v.metrics
    position = v.telemetry.position
    pos = position[0] if position is not None else None
    where = f"N {pos[0]:6.1f} E {pos[1]:6.1f} alt {-pos[2]:5.1f}" if pos is not None else "no telemetry"
    err = f"xtrack {m.cross[-1]:+6.2f} m" if m.cross else "xtrack   -   "
    delay = m.last_delay_s
    d = f"delay {delay * 1000:5.0f} ms" if delay is not None else "delay   -   "
    return f"{v.phase:<10} {v.mode:<9} {where}  {err}  {d}  {m.received} rx"


def summary_table(docs: list[dict]) -> str:
    """A plain table of metrics documents, one column per run."""
    keys = ["controller", "duration_s", "delay_estimate_s", "rms_cross_track_m", "max_cross_track_m",
            "rms_along_track_m", "rms_spe", "mean_free_energy", "telemetry_received",
            "telemetry_rejected", "setpoints_sent", "loop_latency_ms_p50", "loop_latency_ms_p99"]

    def fmt(v):
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.3e}"
        return str(v)

    width = max(12, *(len(fmt(d.get("controller"))) for d in docs)) + 2
    lines = []
    for k in keys:
        lines.append(f"{k:<22}" + "".join(f"{fmt(d.get(k)):>{width}}" for d in docs))
    return "\n".join(lines)


def fleet_table(doc: dict) -> str:
    """A fleet's metrics document as a table: one row per vehicle, then the fleet's figures."""
    def f(v, spec):
        return "-" if v is None else format(v, spec)

    lines = [f"{'sysid':>5} {'phase':<10} {'rms xtrk m':>10} {'max xtrk m':>10} {'p99 ms':>7} "
             f"{'sp/sample':>9} {'rx':>7}  note"]
    for d in doc["vehicles"]:
        note = d["error"] or (f"takeover: {d['operator_takeover']['reason']}" if d["operator_takeover"] else "")
        lines.append(f"{d['sysid']:>5} {d['phase']:<10} {f(d['rms_cross_track_m'], '10.4f')} "
                     f"{f(d['max_cross_track_m'], '10.3f')} {f(d['loop_latency_ms_p99'], '7.2f')} "
                     f"{f(d['setpoints_per_sample'], '9.3f')} {d['telemetry_received']:>7}  {note}")
    fl = doc["fleet"]
    lines.append(f"fleet: {fl['vehicles']} vehicles, {fl['tracked']} tracked, rms xtrk "
                 f"{f(fl['rms_cross_track_m'], '.4f')} m, max {f(fl['max_cross_track_m'], '.3f')} m, worst p99 "
                 f"{f(fl['worst_loop_latency_ms_p99'], '.2f')} ms, setpoints/sample min "
                 f"{f(fl['setpoints_per_sample_min'], '.3f')}, CPU {fl['companion_cpu_s']:.1f} s "
                 f"({f(fl['cpu_us_per_vehicle_sample'], '.0f')} us/vehicle-sample)")
    return "\n".join(lines)
