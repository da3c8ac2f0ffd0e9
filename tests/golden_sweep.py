"""The sweep metrics the compiled core is tested against (``tests/data/sweep_golden.json``,
written by the numpy core of main fd6cd38 with ``python tests/golden_sweep.py``): the paper's
scenario and an airframe one, every controller of the sweeps, two delays, two seeds. The
airframe rows were written again when the presets became their autopilots' parameters (the
plant changed, not the controllers: their kernels are held to the numpy core by core_golden)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from daif_mav.sim.sweep import SweepSpec, run_sweep

DATA = Path(__file__).parent / "data" / "sweep_golden.json"
SPECS = {
    "paper": SweepSpec(controllers=("daif", "daif+", "smith", "aifc", "pi"), delays_s=(0.1, 0.3),
                       mismatch=(0.0, 0.2), seeds=(0, 1), duration_s=8.0),
    "airframe": SweepSpec(controllers=("daif", "daif+", "smith", "pi"), airframes=("px4-sih", "arducopter",),
                          winds=("step",), delays_s=(0.2,), seeds=(0,), duration_s=15.0),
}


def rows(name: str) -> list[dict]:
    return run_sweep(SPECS[name], workers=1)


if __name__ == "__main__":
    DATA.parent.mkdir(exist_ok=True)
    DATA.write_text(json.dumps({name: rows(name) for name in SPECS}, indent=0))
    sys.exit(print(f"wrote {DATA}"))
