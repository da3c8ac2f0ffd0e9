"""Airframe calibration: measure a real autopilot's (or a preset's) velocity loop and fit a preset to it.

* :mod:`.steps` flies velocity steps (and wind steps) against a real SITL or the emulator and
  records a trace (``python -m daif_mav.calibration.steps``);
* :mod:`.analysis` reads a trace: each step's dead time, t63, rise, overshoot and settling, and
  each wind change's peak and recovery;
* :mod:`.replay` reads a companion flight's tlog on the autopilot's clock and replays its
  setpoints into a preset;
* :mod:`.fit` fits a preset's loop parameters to a trace and to replayed flights
  (``python -m daif_mav.calibration.fit``).

The analysis imports no flying: ``steps`` imports ``analysis`` and ``fit``, ``fit`` imports
``analysis`` and ``replay``, and nothing imports ``steps``. The tlog reader and the map of the
autopilot's clock are :mod:`daif_mav.companion.flightlog`'s.
"""
