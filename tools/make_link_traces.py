#!/usr/bin/env python3
"""Write the link traces bundled in ``daif_mav/link/traces/`` (seeded: the same files every run).

They are synthetic, made here, shaped after published figures (none of their samples is copied
from a measurement):

* ``starlink-like``: round-trip time over 150 s, after public Starlink measurements that report
  the RTT moving between ~106 and ~388 ms within two and a half minutes (median ~151 ms, p99
  ~217 ms) with a pattern that repeats every 15 s (the satellite reassignment): a base RTT per
  15 s slot, small noise within it, a short spike at each reassignment, now and then a loss of a
  few hundred ms there.
* ``lte-handover-like``: round-trip time over 120 s of an LTE link from a flying drone: ~60 ms
  with jitter, handovers every 20-40 s adding 100-275 ms for up to a second (LTE drone
  measurements report handovers adding up to 275 ms), one with a loss burst.
* ``beyond-envelope``: one-way delay over 60 s: 150 ms, then for 10 s from 20 s on a congested
  queue, 1.5 s +- 1 s each way swinging at 0.25 Hz (0.5-2.5 s), then 150 ms again (the link
  worse than a controller can fly, then back).

    python tools/make_link_traces.py            # rewrites the three files and prints their figures
    python tools/make_link_traces.py --check    # exits 1 if a bundled file differs from what it makes
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from daif_mav.link.trace import TRACE_DIR, load_trace

RATE_HZ = 10.0


def starlink_like(rng: np.random.Generator) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(0.0, 150.0, 1.0 / RATE_HZ)
    slot = np.floor((t + 3.0) / 15.0)             # reassignments at 12, 27, 42, 57 s past the minute
    base = {s: float(np.clip(rng.lognormal(np.log(0.145), 0.12), 0.104, 0.2)) for s in np.unique(slot)}
    rtt = np.array([base[s] for s in slot]) + rng.normal(0.0, 0.006, t.size)
    lost = np.zeros(t.size, dtype=int)
    for s in np.unique(slot)[1:]:
        i0 = int(np.searchsorted(t, s * 15.0 - 3.0))
        n = int(rng.integers(2, 5))
        rtt[i0:i0 + n] += np.linspace(rng.uniform(0.04, 0.16), 0.02, n)
        if rng.random() < 0.3:
            lost[i0:i0 + int(rng.integers(1, 4))] = 1
    rtt[int(np.argmax(rtt))] = 0.388            # the worst spike of the published window
    return "rtt_s", t, np.clip(rtt, 0.104, 0.388), lost


def lte_handover_like(rng: np.random.Generator) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(0.0, 120.0, 1.0 / RATE_HZ)
    rtt = 0.06 + np.abs(rng.normal(0.0, 0.008, t.size))
    lost = np.zeros(t.size, dtype=int)
    at = 10.0
    k = 0
    while at < 115.0:
        i0 = int(np.searchsorted(t, at))
        n = int(rng.integers(3, 11))
        rtt[i0:i0 + n] += rng.uniform(0.1, 0.275)
        if k == 1:
            lost[i0:i0 + 3] = 1
        at += rng.uniform(20.0, 40.0)
        k += 1
    return "rtt_s", t, rtt, lost


def beyond_envelope(rng: np.random.Generator) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    slow = np.arange(0.0, 10.0, 1.0 / RATE_HZ)
    t = np.concatenate(([0.0, 19.99], 20.0 + slow, [30.0, 60.0]))
    d = np.concatenate(([0.15, 0.15], 1.5 + 1.0 * np.sin(2 * np.pi * 0.25 * slow), [0.15, 0.15]))
    return "delay_s", t, d, np.zeros(t.size, dtype=int)


TRACES = {"starlink-like": (starlink_like, 1), "lte-handover-like": (lte_handover_like, 2),
          "beyond-envelope": (beyond_envelope, 3)}


def render(name: str) -> str:
    make, seed = TRACES[name]
    column, t, d, lost = make(np.random.default_rng(seed))
    lines = [f"# {name}: synthetic, made by tools/make_link_traces.py (seed {seed}); see traces/README.md",
             f"t_s,{column},lost"]
    lines += [f"{a:.2f},{b:.4f},{int(c)}" for a, b, c in zip(t, d, lost)]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true", help="compare with the bundled files instead of writing")
    args = p.parse_args(argv)
    bad = []
    for name in TRACES:
        path = TRACE_DIR / f"{name}.csv"
        text = render(name)
        if args.check:
            if not path.is_file() or path.read_text() != text:
                bad.append(name)
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        f = load_trace(name).summary()
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in f.items()}))
    if bad:
        print(f"make_link_traces: differs from what it makes: {', '.join(bad)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
