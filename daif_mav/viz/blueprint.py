"""The dashboard layout, sent with every recording so no manual arrangement is needed.

Left: the map (tracks up to the time cursor: target path, true track, measured positions, belief,
prediction) over a "now" map (latest state, target point and the setpoint arrow) and the event
log. Right: time series of tracking errors, SPE, free energy and its terms, commands, delays
and loop latency.
"""

from __future__ import annotations

from . import dashboard as d
from . import rerun_api as rx
from .dashboard import Layout


def _views(lay: Layout, name: str = ""):
    p = lay.path
    title = f"{name}: " if name else ""
    tracks = rx.map_view(f"{title}map (north up, m)", [
        p(d.PATH), *(p(d.STATES[k][0]) for k in ("truth", "measured", "belief", "predicted"))],
        trail=True)
    now = rx.map_view(f"{title}now: state, target, setpoint", [p("map/**")], trail=False)
    events = rx.text_view(f"{title}events", [p(d.EVENTS)])
    series = [
        rx.series_view("tracking error (m)", [p("errors/**")]),
        rx.series_view("sensory prediction error", [p(d.SCALARS["spe"][0])]),
        rx.series_view("free energy and its terms", [p("free_energy/**")]),
        rx.series_view(f"commands ({'/'.join(lay.axes)})", [*lay.command_paths(),
                                                          p(d.SCALARS["saturated"][0])]),
        rx.series_view("delay: estimate, configured, telemetry age (s)", [p("delay/**")]),
        rx.series_view("loop latency (ms)", [p("timing/**")]),
    ]
    return rx.horizontal(rx.vertical(tracks, now, events, shares=[3, 2, 1]),
                         rx.vertical(*series), shares=[1, 1], name=name or None)


def dashboard_blueprint(prefix: str = "", frame: str = "ned"):
    """The blueprint of one vehicle's dashboard (entities under ``prefix``)."""
    return rx.blueprint(_views(Layout(prefix, frame)))


def compare_blueprint(runs: list[tuple[str, str]], frame: str = "xy", groups=None):
    """Blueprint for several runs in one recording: ``runs`` is ``[(prefix, title)]``;
    ``groups`` is ``[(tab title, [prefix...])]`` of runs overlaid in a comparison tab (default:
    all). One comparison tab per group (tracks, cross-track, SPE, free energy), then a full
    dashboard tab per run."""
    groups = groups or [("all runs", [p for p, _ in runs])]
    tabs = []
    for title, prefixes in groups:
        lays = [Layout(p, frame) for p in prefixes]
        tracks = rx.map_view(f"{title}: true tracks", [lays[0].path(d.PATH)] +
                             [lay.path(d.STATES["truth"][0]) for lay in lays], trail=True)
        series = [rx.series_view(f"{title}: {label}", [lay.path(d.SCALARS[key][0]) for lay in lays])
                  for key, label in (("cross_track_m", "cross-track error (m)"),
                                     ("spe", "sensory prediction error"),
                                     ("free_energy", "free energy"))]
        tabs.append(rx.horizontal(tracks, rx.vertical(*series), name=title))
    for prefix, title in runs:
        tabs.append(_views(Layout(prefix, frame), title))
    return rx.blueprint(rx.tabs(*tabs))


def fleet_blueprint(sysids=()):
    """A fleet's recording: the fleet map (every vehicle under ``vehicles/``, each placed at its
    home) beside every vehicle's cross-track error and loop latency, then a dashboard tab per
    vehicle of ``sysids`` (none when not known at the start: the fleet tab shows them all)."""
    lays = [Layout(f"vehicles/{s}") for s in sysids]
    cross = [lay.path(d.SCALARS["cross_track_m"][0]) for lay in lays] or ["vehicles/**"]
    latency = [lay.path("timing/**") for lay in lays] or ["vehicles/**"]
    fleet = rx.horizontal(
        rx.map_view("fleet map (north up, m)", ["vehicles/**"], trail=True),
        rx.vertical(rx.series_view("cross-track error, every vehicle (m)", cross),
                    rx.series_view("loop latency, every vehicle (ms)", latency)),
        shares=[3, 2], name="fleet")
    return rx.blueprint(rx.tabs(fleet, *(_views(lay, f"vehicle {s}") for s, lay in zip(sysids, lays))))
