"""The dashboard screenshot in the docs, made from today's code: flies `daif-mav demo --lockstep`
(or takes a recording), opens it in rerun's own viewer and lets the viewer save a screenshot
(`rerun --screenshot-to`). The recording's blueprint puts the time cursor at its end, so the
picture shows the whole flight.

The viewer needs a display and a GPU or a software renderer: on a machine without one, an X
server such as Xvfb and Mesa's Vulkan driver (Debian: ``xvfb mesa-vulkan-drivers``) do; with
``DISPLAY`` unset and ``Xvfb`` on the PATH the tool starts one on a free display itself.

    python tools/dashboard_screenshot.py [--rrd FLIGHT.rrd] [--out daif_mav/viz/dashboard.png]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_OUT = Path(__file__).resolve().parent.parent / "daif_mav" / "viz" / "dashboard.png"


def _display(env: dict) -> subprocess.Popen | None:
    """An Xvfb on a free display when there is no ``DISPLAY`` (None: one exists)."""
    if env.get("DISPLAY"):
        return None
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        sys.exit("dashboard_screenshot: no DISPLAY and no Xvfb on the PATH (Debian: apt-get install xvfb "
                 "mesa-vulkan-drivers)")
    for n in range(90, 120):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            proc = subprocess.Popen([xvfb, f":{n}", "-screen", "0", "1920x1200x24"],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            deadline = time.monotonic() + 10.0
            while not Path(f"/tmp/.X11-unix/X{n}").exists():
                if proc.poll() is not None or time.monotonic() > deadline:
                    sys.exit(f"dashboard_screenshot: Xvfb :{n} did not start")
                time.sleep(0.05)
            env["DISPLAY"] = f":{n}"
            return proc
    sys.exit("dashboard_screenshot: no free X display number in 90-119")


def _halve(png: Path, window_size: str) -> None:
    """The viewer saves at its pixel scale (2x under Xvfb): stored at the window's size in points."""
    from PIL import Image  # lazy: pillow (matplotlib's) only for this tool
    w, h = (int(v) for v in window_size.split("x"))
    with Image.open(png) as img:
        if img.width > w:
            img = img.resize((w, round(img.height * w / img.width)), Image.LANCZOS)
            img.save(png, optimize=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rrd", help="a recording to show (default: fly `daif-mav demo --lockstep` first)")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help=f"the PNG written (default: {DEFAULT_OUT})")
    ap.add_argument("--window-size", default="1600x1000", help="the viewer's size in points (default 1600x1000)")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds the viewer may take (default 300)")
    args = ap.parse_args(argv)
    viewer = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    if not Path(viewer).exists():
        sys.exit("dashboard_screenshot: rerun's viewer (the `rerun` command of rerun-sdk) is not installed")
    env = dict(os.environ)
    env.setdefault("XDG_RUNTIME_DIR", tempfile.gettempdir())
    with tempfile.TemporaryDirectory() as tmp:
        rrd = args.rrd
        if rrd is None:
            demo = [sys.executable, "-m", "daif_mav", "demo", "--lockstep", "--out", tmp]
            subprocess.run(demo, check=True, stdout=subprocess.DEVNULL)
            rrd = str(Path(tmp) / "flight.rrd")
        xvfb = _display(env)
        try:
            shot = subprocess.run([viewer, "--port", "auto", "--window-size", args.window_size,
                                   "--screenshot-to", args.out, rrd], env=env, timeout=args.timeout,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        finally:
            if xvfb is not None:
                xvfb.terminate()
                xvfb.wait(timeout=10)
    if shot.returncode != 0 or not Path(args.out).exists():
        tail = shot.stderr.strip().splitlines()[-1:] or ["(no output)"]
        sys.exit(f"dashboard_screenshot: the viewer saved no screenshot: {tail[0]}")
    _halve(Path(args.out), args.window_size)
    print(f"wrote {args.out} from {args.rrd or 'a fresh `daif-mav demo --lockstep`'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
