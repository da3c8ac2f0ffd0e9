"""The autopilot's clock seen from the companion, and the link delay, from TIMESYNC.

A TIMESYNC round trip gives (local send ns, remote ns, local receive ns). Over a window of
recent round trips we fit the remote clock as ``remote = rate * local + offset`` (``rate`` is 1
on real hardware and K when the emulator runs K times faster than wall time), and take the
one-way delay as half the median round trip, in remote seconds (a link's asymmetry cannot be
observed). The median follows a delay change within half a window and is unbiased under
symmetric jitter, where the minimum would under-estimate it.

Only replies to requests we made count (``request`` registers each one; a reply is used once):
a forged or replayed TIMESYNC would otherwise move the clock and the delay estimate.
"""

from __future__ import annotations

import collections
import statistics

import numpy as np


class RemoteClock:
    """Maps local monotonic time to the autopilot's boot clock and estimates the link delay.

    Args:
        window_s: autopilot seconds of round trips kept (older ones are dropped): the delay
            estimate follows a change within half of it.
        max_samples: cap on kept round trips.
    """

    def __init__(self, window_s: float = 2.0, max_samples: int = 64):
        self.window_s = window_s
        self._samples: collections.deque = collections.deque(maxlen=max_samples)
        self.rate = 1.0
        self._local_ref_ns = 0
        self._remote_ref_ns = 0.0
        self.rtt_s: float | None = None
        self.resets = 0
        self.rate_window_s = 30.0  # autopilot seconds over which the clock rate is fitted
        self._long: collections.deque = collections.deque(maxlen=1024)  # (mid, remote) for the rate
        self._pending: collections.OrderedDict = collections.OrderedDict()  # ts1 of requests
        self.unmatched = 0  # replies to no request of ours (forged, replayed, duplicated)

    @property
    def synced(self) -> bool:
        """Enough round trips, over long enough, for the clock rate and the delay."""
        s = self._samples
        return len(s) >= 6 and s[-1][0] - s[0][0] > 0.25 * self.window_s / self.rate * 1e9

    def reset(self) -> None:
        """Forget everything (the autopilot rebooted: its clock restarted)."""
        self._samples.clear()
        self._long.clear()
        self.rate, self.rtt_s = 1.0, None
        self.resets += 1

    def request(self, now_ns: int, keep: int = 256) -> int:
        """Register a TIMESYNC request sent now; returns its ``ts1`` (the last ``keep`` count)."""
        ts1 = int(now_ns)
        self._pending[ts1] = None
        while len(self._pending) > keep:
            self._pending.popitem(last=False)
        return ts1

    def add(self, ts1_ns: int, tc1_ns: int, now_ns: int) -> bool:
        """One round trip: our request stamped ts1 (local), the remote clock tc1, received now.

        Returns False (and keeps nothing) for a reply to no pending request of ours, or an
        impossible sample (negative round trip, remote clock <= 0)."""
        if self._pending.pop(ts1_ns, 0) is not None:
            self.unmatched += 1
            return False
        rtt = now_ns - ts1_ns
        if rtt < 0 or tc1_ns <= 0:
            return False
        if self._samples and tc1_ns < self._samples[-1][1] - 1_000_000_000:
            self.reset()  # the remote clock jumped back by more than 1 s: a reboot
        mid = ts1_ns + rtt // 2
        self._samples.append((mid, tc1_ns, rtt))
        self._long.append((mid, tc1_ns))
        horizon = now_ns - int(self.window_s / self.rate * 1e9)
        while len(self._samples) > 3 and self._samples[0][0] < horizon:
            self._samples.popleft()
        horizon = now_ns - int(self.rate_window_s / self.rate * 1e9)
        while len(self._long) > 3 and self._long[0][0] < horizon:
            self._long.popleft()
        self._fit()
        return True

    def _fit(self) -> None:
        s = self._samples
        mids = [m for m, _, _ in s]
        if len(self._long) >= 4 and self._long[-1][0] - self._long[0][0] > 50_000_000:
            # the clock rate (a constant): the median slope of remote vs local between samples
            # half the long window apart. The long window averages the link's jitter away, the
            # median keeps a stray reply (a late frame, a stale timeline) from moving the fit, as
            # least squares let it (the rate scales the telemetry age and the uplink delay).
            a = np.array(self._long, dtype=float)
            half = len(a) // 2
            dl = a[half:2 * half, 0] - a[:half, 0]
            ok = dl > 0
            if ok.any():
                rate = float(np.median((a[half:2 * half, 1] - a[:half, 1])[ok] / dl[ok]))
                if 0.01 < rate < 1000:
                    self.rate = rate
        # offset: the median of the samples' offsets at the fitted rate (robust to one bad trip)
        anchor = mids[-1]
        self._local_ref_ns = anchor
        self._remote_ref_ns = statistics.median(r - self.rate * (m - anchor) for m, r, _ in s)
        self.rtt_s = statistics.median(rtt for _, _, rtt in s) / 1e9

    def to_remote_s(self, local_ns: int) -> float:
        """A local monotonic reading as autopilot boot time (s)."""
        return (self._remote_ref_ns + self.rate * (local_ns - self._local_ref_ns)) / 1e9

    @property
    def one_way_s(self) -> float | None:
        """One-way link delay in autopilot seconds (half the median round trip)."""
        return None if self.rtt_s is None else self.rate * self.rtt_s / 2.0
