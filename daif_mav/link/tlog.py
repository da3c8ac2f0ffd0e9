"""``.tlog`` telemetry logs: records of ``struct.pack('>Q', unix_usec) + mavlink frame bytes``.

Readable by ``pymavlink.mavutil.mavlink_connection(path)``, MAVProxy and Mission Planner.
"""

from __future__ import annotations

import struct

from . import timebase

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append MAVLink frames to a ``.tlog`` file.

    ``write(frame)`` takes a packed frame (bytes) or a pymavlink message (its ``get_msgbuf()``);
    ``unix_usec`` defaults to the Unix time now on the loop's clock (:mod:`timebase`: the host's,
    or a lockstep flight's simulated one). Data are flushed every ``flush_interval_s`` of that
    time (checked on write) and on ``flush()``/``close()``. Usable as a context manager.
    """

    def __init__(self, path, flush_interval_s: float = 0.5):
        self.path = str(path)
        self._file = open(self.path, "ab")
        self.flush_interval_s = float(flush_interval_s)
        self._last_flush = timebase.monotonic()
        self.records = 0

    @property
    def closed(self) -> bool:
        return self._file.closed

    def write(self, frame, unix_usec: int | None = None) -> None:
        if self._file.closed:
            return
        buf = frame if isinstance(frame, (bytes, bytearray, memoryview)) else frame.get_msgbuf()
        if unix_usec is None:
            unix_usec = timebase.unix_ns() // 1000
        self._file.write(_STAMP.pack(int(unix_usec)) + bytes(buf))
        self.records += 1
        now = timebase.monotonic()
        if not 0 <= now - self._last_flush < self.flush_interval_s:  # (or another clock's)
            self._file.flush()
            self._last_flush = now

    def flush(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._last_flush = timebase.monotonic()

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._file.close()

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
