"""The baselines the paper compares D-AIF with, on the controllers' one step interface:
``aifc`` (the paper's AIFC, eq. 4-7), ``pi`` (the PI law of eq. 13-14 on the raw delayed
error), ``ppd`` (a PD on the measurement extrapolated at constant velocity) and ``smith`` (the
PI law on a Smith-predictor error)."""

from __future__ import annotations

import numpy as np

from .controllers import Controller, ControllerConfig, Target, _col, _predictor
from .free_energy import FreeEnergyTerms, aifc_free_energy
from .models import AxisModel
from .step_record import Internals


class AIFController(Controller):
    """The paper's AIFC (eq. 4-7): belief prior = the target (eq. 7), action by eq. 6.

    Eq. 6 is u' = -kappa_p [Pi eps_p + Pi eps_p'] on the sensory errors; we take kappa_p =
    ``kappa_u`` with the precisions normalised (equal precisions weigh 1), i.e. the PI law with
    k1 = k2 = kappa_u applied to eps_o = y - C x.
    """

    name = "aifc"

    def _setup(self) -> None:
        super()._setup()
        self._belief_setup()

    def _k1(self) -> float:
        return self.config.kappa_u

    def _k2(self) -> float:
        return self.config.kappa_u

    def reset(self) -> None:
        super().reset()
        self.belief = None

    def _step(self, t_s, y, t_act, target: Target) -> np.ndarray:
        x_tgt = target(t_s)
        if self.t_prev is None:
            x, dt = y @ self._C_pinv_T, 0.0
        else:
            x, dt = self.belief, t_s - self.t_prev
        if self.config.closed_form or (not isinstance(dt, np.ndarray) and dt == 0.0):
            x = self.flow.optimum(x_tgt, y)                              # eq. 7
        else:
            x = self.flow.step(x, x_tgt, y, dt)                          # eq. 4, exact step
        eps_o = (y - x @ self.model.C.T) @ self._C_pinv_T
        cmd = self.law(eps_o, x_tgt, dt)                                 # eq. 6
        self.belief, self.t_prev = x, t_s
        self._record(t_s, y, t_act, x, x_tgt, x, x_tgt, eps_o, cmd, self._free_energy)
        return cmd

    def _free_energy(self, it: Internals) -> FreeEnergyTerms:
        return aifc_free_energy(it.belief, it.prior, it.y, self.model.C, self.prec)


class PIController(Controller):
    """The PI law on the raw measured error y - target(t_s): no prediction at all."""

    name = "pi"

    def _estimate(self, x: np.ndarray, t_s, t_act) -> tuple[np.ndarray, float]:
        """(the state the error is taken on, the instant of the target it is compared with)."""
        return x, t_s

    def _step(self, t_s, y, t_act, target: Target) -> np.ndarray:
        x, t_tgt = self._estimate(y @ self._C_pinv_T, t_s, t_act)
        x_tgt = target(t_tgt)
        dt = 0.0 if self.t_prev is None else t_s - self.t_prev
        err = x - x_tgt
        cmd = self.law(err, x_tgt, dt)
        self.t_prev = t_s
        self._record(t_s, y, t_act, None, None, x, x_tgt, err, cmd, None)
        return cmd


class PredictivePDController(PIController):
    """The anchor a drone developer writes first: the measured state extrapolated at constant
    velocity over the horizon, p + v (t_act - t_s), compared with the target at t_act, through
    the PI law without its integral (velocity input: v_target - k2 e_p; acceleration input:
    -k1 e_p - k2 e_v). No model, no belief: what D-AIF must beat on a real autopilot."""

    name = "ppd"

    def _k1(self) -> float:  # no integral: with a velocity input, k1 is the law's integral gain
        return 0.0 if self.model.input_kind == "velocity" else self.config.k1

    def _estimate(self, x: np.ndarray, t_s, t_act) -> tuple[np.ndarray, float]:
        k = self.model.n_axes
        x_pred = x.copy()
        x_pred[:, :k] += x[:, k:] * _col(t_act - t_s)
        return x_pred, t_act


class SmithController(Controller):
    """The PI law on a Smith-predictor error: y + z(t_act) - z(t_s) - target(t_act).

    z is the nominal model driven by the commands alone (the predictor's shadow model): the
    classic Smith structure adds the model's own motion over the horizon to the measurement.
    """

    name = "smith"

    def __init__(self, model: AxisModel, config: ControllerConfig | None = None, keep_s: float = 0.1,
                 batch: int = 1):
        self.keep_s = keep_s
        super().__init__(model, config, batch)

    def _setup(self) -> None:
        super()._setup()
        self.predictor = _predictor(self.model, self.keep_s, self.B)

    def reset(self) -> None:
        super().reset()
        self.predictor.clear()

    def _step(self, t_s, y, t_act, target: Target) -> np.ndarray:
        pred = self.predictor
        x = self._start(t_s, y) if self.t_prev is None else y @ self._C_pinv_T
        dt = 0.0 if self.t_prev is None else t_s - self.t_prev
        z_act = pred._shadow(t_act)
        x_pred = self._tracked(x + z_act - pred._shadow(t_s))
        x_tgt = target(t_act)
        err = x_pred - x_tgt
        cmd = self.law(err, x_tgt, dt)
        pred._push(t_act, cmd, z_act)     # the shadow at t_act is the new command's start
        pred.forget_before(t_s)
        self.t_prev = t_s
        self._record(t_s, y, t_act, None, None, x_pred, x_tgt, err, cmd, None)
        return cmd
