"""The identified-profile TOML file: written by `daif-mav identify`, read by
`daif-mav companion --profile FILE`.

Keys the companion uses: ``setpoint`` ("velocity"), ``dead_time_s``, ``lag_s`` (the velocity
loop's dead time and dominant time constant, see :mod:`daif_mav.core.identify`), optionally
``autopilot`` ("px4" | "ardupilot"). Everything else (``[fit]``: quality, confidence, source) is
a record of how the numbers were obtained.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

#: what a profile may set, and the range each must lie in
LIMITS = {"dead_time_s": (0.0, 2.0), "lag_s": (0.005, 10.0)}


class ProfileError(ValueError):
    """A profile file that cannot be used: one line naming the file and the problem."""


def load_profile(path: str) -> dict:
    """The validated ``{"setpoint", "dead_time_s", "lag_s", "autopilot"?}`` of a profile file."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ProfileError(f"--profile {path}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ProfileError(f"--profile {path}: not valid TOML ({exc})") from None
    out = {}
    setpoint = data.get("setpoint")
    if setpoint != "velocity":
        raise ProfileError(f"--profile {path}: setpoint must be \"velocity\" (the identified loop), got {setpoint!r}")
    out["setpoint"] = setpoint
    for key, (lo, hi) in LIMITS.items():
        v = data.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
            raise ProfileError(f"--profile {path}: {key} must be a number between {lo:g} and {hi:g}, got {v!r}")
        out[key] = float(v)
    ap = data.get("autopilot")
    if ap is not None:
        if ap not in ("px4", "ardupilot"):
            raise ProfileError(f"--profile {path}: autopilot must be \"px4\" or \"ardupilot\", got {ap!r}")
        out["autopilot"] = ap
    return out


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return json.dumps(str(v))  # a TOML basic string (JSON's escapes are TOML's)


def profile_toml(doc: dict, comment: str = "") -> str:
    """A profile document (top-level keys, then one level of tables; None values left out) as TOML."""
    lines = [f"# {line}" for line in comment.splitlines()]
    tables = []
    for key, v in doc.items():
        if isinstance(v, dict):
            tables.append((key, v))
        elif v is not None:
            lines.append(f"{key} = {_value(v)}")

    def table(name, body):
        lines.append("")
        lines.append(f"[{name}]")
        sub = []
        for k, v in body.items():
            if isinstance(v, dict):
                sub.append((f"{name}.{k}", v))
            elif v is not None:
                lines.append(f"{k} = {_value(v)}")
        for n, b in sub:
            table(n, b)

    for name, body in tables:
        table(name, body)
    return "\n".join(lines) + "\n"


def write_profile(path: str, doc: dict, comment: str = "") -> None:
    Path(path).write_text(profile_toml(doc, comment))
