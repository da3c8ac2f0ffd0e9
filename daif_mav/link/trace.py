"""Recorded link delay: a trace of one-way delay (or round-trip time) against time, replayed by a
:class:`~daif_mav.link.linkmodel.LinkDirection` instead of a fixed latency.

A trace is a CSV with a header naming its columns: a time column (``t_s`` or ``t_ms``), one
delay column (``delay_s``/``delay_ms``: one-way; ``rtt_s``/``rtt_ms``: round trip, halved for
each direction, as a ping log has it) and optionally ``lost`` (1: what is sent from that sample to
the next is dropped, a loss burst). Lines starting with ``#`` are comments. Between samples the
delay is interpolated linearly; past the last sample the trace loops (or, ``loop=False``, holds
its last value); ``stretch`` slows it down (2: every change takes twice as long). By default a
direction replaying a trace is first-in first-out, as a real path's queue: a frame never
overtakes the one sent before it (it waits behind it when the delay falls faster than time
passes); ``fifo=False`` lets the trace's own delays reorder frames.

The traces bundled in ``daif_mav/link/traces/`` are named without their ``.csv``
(:func:`bundled_traces`); their README says how each was made.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from daif_mav.errors import TraceError

TRACE_DIR = Path(__file__).resolve().parent / "traces"
_TIME = {"t_s": 1.0, "t_ms": 1e-3}
_DELAY = {"delay_s": (1.0, 1.0), "delay_ms": (1e-3, 1.0), "rtt_s": (1.0, 0.5), "rtt_ms": (1e-3, 0.5)}
MAX_DELAY_S = 60.0


@dataclass(frozen=True)
class DelayTrace:
    """One direction's delay against time (see the module docstring); times from 0, ascending."""

    name: str
    t_s: np.ndarray
    delay_s: np.ndarray
    lost: np.ndarray | None = None
    loop: bool = True
    stretch: float = 1.0
    fifo: bool = True

    def __post_init__(self):
        t, d = np.asarray(self.t_s, dtype=float), np.asarray(self.delay_s, dtype=float)
        if t.ndim != 1 or t.shape != d.shape or len(t) < 2:
            raise TraceError(f"trace {self.name}: needs at least two samples of time and delay")
        if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
            raise TraceError(f"trace {self.name}: times must be finite and strictly increasing")
        if not (np.all(np.isfinite(d)) and d.min() >= 0 and d.max() <= MAX_DELAY_S):
            raise TraceError(f"trace {self.name}: delays must be between 0 and {MAX_DELAY_S:g} s")
        if not (math.isfinite(self.stretch) and 0.01 <= self.stretch <= 100):
            raise TraceError(f"trace {self.name}: stretch must be between 0.01 and 100, got {self.stretch}")
        object.__setattr__(self, "t_s", t - t[0])
        object.__setattr__(self, "delay_s", d)
        if self.lost is not None:
            object.__setattr__(self, "lost", np.asarray(self.lost, dtype=bool))

    @property
    def span_s(self) -> float:
        """How long one pass of the trace lasts, s (stretched)."""
        return float(self.t_s[-1]) * self.stretch

    def _phase(self, t_s: float) -> float:
        u = max(0.0, t_s) / self.stretch
        end = float(self.t_s[-1])
        return u % end if self.loop else min(u, end)

    def delay_at(self, t_s: float) -> float:
        """The one-way delay of a frame sent at ``t_s`` (simulated s since the link opened)."""
        return float(np.interp(self._phase(t_s), self.t_s, self.delay_s))

    def lost_at(self, t_s: float) -> bool:
        """Whether the trace drops a frame sent at ``t_s`` (its ``lost`` column)."""
        if self.lost is None:
            return False
        i = int(np.searchsorted(self.t_s, self._phase(t_s), side="right")) - 1
        return bool(self.lost[max(i, 0)])

    def summary(self) -> dict:
        """Figures of one pass: min, median, p99 and max delay (s), lost share, span (s)."""
        d = self.delay_s
        return {"trace": self.name, "span_s": self.span_s, "min_s": float(d.min()),
                "median_s": float(np.median(d)), "p99_s": float(np.percentile(d, 99)),
                "max_s": float(d.max()),
                "lost_fraction": 0.0 if self.lost is None else float(self.lost.mean())}

    def with_(self, **changes) -> "DelayTrace":
        return replace(self, **changes)


def bundled_traces() -> list[str]:
    """The names of the traces shipped with the package."""
    return sorted(p.stem for p in TRACE_DIR.glob("*.csv"))


def _resolve(spec: str) -> Path:
    path = Path(spec).expanduser()
    if path.is_file():
        return path
    bundled = TRACE_DIR / f"{spec}.csv"
    if "/" not in spec and bundled.is_file():
        return bundled
    raise TraceError(f"trace {spec!r}: no such file, and not a bundled trace "
                     f"({', '.join(bundled_traces()) or 'none'})")


def load_trace(spec: str, *, loop: bool = True, stretch: float = 1.0, fifo: bool = True) -> DelayTrace:
    """The trace in file ``spec`` (or the bundled trace of that name); ValueError naming the file
    and line (:class:`~daif_mav.errors.TraceError`, a usage error) for anything it cannot read."""
    path = _resolve(spec)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise TraceError(f"trace {path}: cannot read it ({exc})") from None
    rows = [(n, line) for n, line in enumerate(text.splitlines(), 1)
            if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise TraceError(f"trace {path}: empty")
    header = [h.strip() for h in next(csv.reader([rows[0][1]]))]
    t_col = [h for h in header if h in _TIME]
    d_col = [h for h in header if h in _DELAY]
    if len(t_col) != 1 or len(d_col) != 1:
        raise TraceError(f"trace {path}:{rows[0][0]}: the header needs one time column ({', '.join(_TIME)}) "
                         f"and one delay column ({', '.join(_DELAY)}), got {','.join(header)!r}")
    it, idl = header.index(t_col[0]), header.index(d_col[0])
    il = header.index("lost") if "lost" in header else None
    t_scale, (d_scale, share) = _TIME[t_col[0]], _DELAY[d_col[0]]
    t, d, lost = [], [], []
    for n, line in rows[1:]:
        cells = next(csv.reader([line]))
        try:
            t.append(float(cells[it]) * t_scale)
            d.append(float(cells[idl]) * d_scale * share)
            if il is not None:
                lost.append(int(cells[il]) != 0)
        except (ValueError, IndexError):
            raise TraceError(f"trace {path}:{n}: expected numbers in {','.join(header)}, got {line.strip()!r}") from None
    name = path.stem if path.parent == TRACE_DIR else str(path)
    return DelayTrace(name, np.array(t), np.array(d), np.array(lost) if il is not None else None,
                      loop=loop, stretch=stretch, fifo=fifo)
