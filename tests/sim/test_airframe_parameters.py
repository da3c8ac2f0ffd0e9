"""Airframe presets defined by their autopilot's parameters: the model the companion builds from
the parameters a preset answers describes the preset's own loops (noise-free small steps below
every limit), the plant runs exactly the model's structure once the body is the model's, and
the parameters it reads beyond the defaults."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from daif_mav.core.autopilot import MODEL_PARAMS
from daif_mav.core.autopilot_plus import predict_velocity
from daif_mav.sim.airframes import AIRFRAMES, Body

STEP_M_S = 0.2          # small: below the shaper's, the lean angle's and the integrator's limits
DURATION_S = 6.0
#: RMS of (preset - model) over the step's 6 s, as a fraction of the step, per preset: what the
#: body adds (dead time, the attitude's second stage, drag other than the model's built-in one:
#: the racer's 0.15 1/s against PX4's model's 1 1/s, SIH's, is most of its 6 %)
MODEL_TOLERANCE = {"arducopter": 0.02, "px4-sih": 0.02, "heavy-lift": 0.03, "racer": 0.08}


def model_step(af, t_s):
    """The velocity the model of the preset's parameters flies for a STEP_M_S north step at t = 0."""
    return predict_velocity(af.loops, np.array([0.0]), np.array([[STEP_M_S, 0.0]]), t_s)[:, 0]


def test_every_preset_has_a_tolerance():
    assert set(MODEL_TOLERANCE) == set(AIRFRAMES)


@pytest.mark.parametrize("name", list(AIRFRAMES))
def test_the_model_of_a_presets_parameters_flies_its_step(name):
    af = AIRFRAMES[name]
    t, v = af.step_response(STEP_M_S, 0, duration_s=DURATION_S)
    model = model_step(af, t)
    rms = float(np.sqrt(np.mean((v - model) ** 2)))
    assert rms <= MODEL_TOLERANCE[name] * STEP_M_S, (name, rms / STEP_M_S)
    assert v[-1] > 0.8 * STEP_M_S and model[-1] > 0.8 * STEP_M_S    # both flew the step
    # below the limits: the tilt never near the lean angle
    assert math.atan(np.max(np.abs(np.diff(v))) / (t[1] - t[0]) / 9.80665) < 0.5 * af.max_tilt_rad


@pytest.mark.parametrize("name", list(AIRFRAMES))
def test_with_the_models_body_the_plant_is_the_model(name):
    """Dead time, linear drag as the model has them, no second attitude stage, no quadratic drag:
    the preset's step is the model's (to the substep's discretisation and tan's curvature)."""
    af = AIRFRAMES[name]
    lp = af.loops
    body = Body(dead_time_s=lp.dead_time_s, drag_lin_1_s=lp.horizontal.drag_1_s, drag_z_1_s=lp.vertical.drag_1_s,
                max_tilt_rate_rad_s=100.0)
    same = replace(af, body=body)
    t, v = same.step_response(STEP_M_S, 0, duration_s=DURATION_S)
    rms = float(np.sqrt(np.mean((v - model_step(same, t)) ** 2)))
    assert rms < 0.005 * STEP_M_S, (name, rms / STEP_M_S)
    # and the body matters: the preset's own differs from it by more
    t, v = af.step_response(STEP_M_S, 0, duration_s=DURATION_S)
    assert np.sqrt(np.mean((v - model_step(af, t)) ** 2)) > 2 * rms


@pytest.mark.parametrize("name", list(AIRFRAMES))
def test_a_preset_answers_what_its_family_reads(name):
    af = AIRFRAMES[name]
    p = af.parameters()
    assert set(MODEL_PARAMS[af.autopilot]) <= set(p)
    assert af.loops.source == tuple(sorted((n, p[n]) for n in MODEL_PARAMS[af.autopilot]))


def test_the_loops_come_from_the_parameters():
    af = AIRFRAMES["heavy-lift"]
    p, h = af.parameters(), af.loops.horizontal
    assert (h.vel_p_1_s, h.vel_i_1_s2, h.vel_d, h.pos_p_1_s) == (p["PSC_VELXY_P"], p["PSC_VELXY_I"], p["PSC_VELXY_D"],
                                                                  p["PSC_POSXY_P"])
    assert (h.jerk_max_m_s3, h.accel_max_m_s2, h.tau_att_s) == (p["PSC_JERK_XY"], p["WPNAV_ACCEL"] / 100.0,
                                                                 p["ATC_INPUT_TC"])
    assert af.max_tilt_rad == pytest.approx(math.radians(p["ANGLE_MAX"] / 100.0))
    assert af.integrator_limit_m_s2 == p["PSC_VELXY_IMAX"] / 100.0
    racer = AIRFRAMES["racer"]
    assert racer.max_tilt_rad == pytest.approx(math.radians(racer.parameters()["MPC_TILTMAX_AIR"]))
    assert not racer.loops.horizontal.shaped and racer.integrator_limit_m_s2 is None
    with pytest.raises(ValueError, match="not a parameter of this family: PSC_VELXY_P"):
        racer.with_params(PSC_VELXY_P=2.0)


def test_a_softer_attitude_parameter_slows_the_preset_and_its_model_alike():
    af = AIRFRAMES["arducopter"]
    soft = af.with_params(ATC_INPUT_TC=2 * af.parameters()["ATC_INPUT_TC"])
    assert soft.loops.horizontal.tau_att_s == 2 * af.loops.horizontal.tau_att_s
    assert soft.figures()["tau63_s"] > af.figures()["tau63_s"] + 0.05
    t = np.linspace(0.0, 0.8, 81)
    rise = t >= 0.15                    # after the dead time
    assert np.all(model_step(soft, t)[rise] < model_step(af, t)[rise])


def test_the_attitude_lag_is_read_from_atc_input_tc_else_the_built_in_one():
    from daif_mav.core.autopilot import autopilot_params
    assert autopilot_params("ardupilot").horizontal.tau_att_s == 0.12          # not read: as before
    assert autopilot_params("ardupilot", {"ATC_INPUT_TC": float("nan")}).horizontal.tau_att_s == 0.12
    read = autopilot_params("ardupilot", {"ATC_INPUT_TC": 0.2})
    assert read.horizontal.tau_att_s == 0.2 and read.vertical.tau_att_s == 0.12   # the thrust's lag is not it
    assert "ATC_INPUT_TC" in MODEL_PARAMS["ardupilot"]
