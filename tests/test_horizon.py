"""The horizon in seconds: the prediction-step model, the path's mean curvature, and the
re-plan it was built for (issue 20), each against an independent reference."""

import math

import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp
from scipy.linalg import expm as scipy_expm

from pathtrackd.daemon.core.model import NX, NXI, ErrorModel, LateralParams, continuous_error_model, expm
from pathtrackd.daemon.core.mpc import MpcController
from pathtrackd.daemon.core.path import ReferencePath
from pathtrackd.daemon.core.types import Bounds
from helpers import core

PARAMS = LateralParams.from_vehicle(core("vehicle"))


@pytest.mark.parametrize("mass,speed,step", [(3030.0, 1.0, 0.05), (4030.0, 8.3, 0.1), (4400.0, 32.0, 0.2)])
def test_expm_equals_scipy(mass, speed, step):
    a, b, e = continuous_error_model(PARAMS, mass, speed)
    g = np.zeros((6, 6))
    g[:4, :4], g[:4, 4], g[:4, 5] = a, b, e
    np.testing.assert_allclose(expm(g * step), scipy_expm(g * step), rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("mass,speed,step", [(3030.0, 2.0, 0.05), (4030.0, 13.9, 0.1), (3500.0, 29.0, 0.05)])
def test_prediction_step_is_the_ramp_over_the_step(mass, speed, step):
    """pak xi + pbk du + pck w against the continuous model integrated by scipy (RK45, tight
    tolerances) with the wheel angle ramping from u to u + du over the step."""
    a, b, e = continuous_error_model(PARAMS, mass, speed)
    m = ErrorModel(PARAMS, 0.01, step).build(mass, speed)
    xi0 = np.array([0.3, -0.2, 0.04, 0.01, 0.02])
    du, w = 0.015, 0.2

    def rhs(t, x):
        return a @ x + b * (xi0[NX] + du * t / step) + e * w
    sol = solve_ivp(rhs, (0.0, step), xi0[:NX], rtol=1e-11, atol=1e-13)
    got = m.pak @ xi0 + m.pbk * du + m.pck * w
    np.testing.assert_allclose(got[:NX], sol.y[:, -1], rtol=1e-7, atol=1e-10)
    assert got[NX] == pytest.approx(xi0[NX] + du)


def test_prediction_step_of_one_period_is_the_control_model():
    m = ErrorModel(PARAMS, 0.01, 0.01).build(3030.0, 10.0)
    assert m.pak is m.ak and m.pbk is m.bk and m.pck is m.ck
    assert ErrorModel(PARAMS, 0.01, 0.0).build(3030.0, 10.0).prediction_step_s == 0.01


def test_mpc_applies_the_first_ramp_share_and_scales_the_rate_bound():
    """With h = 5 T the rate bound per step is 5 du_max, and the cycle applies a fifth of du(0)."""
    cfg = core("mpc", prediction_step_s=0.05)
    ctrl = MpcController(cfg)
    model = ErrorModel(PARAMS, 0.01, 0.05).build(3030.0, 8.0)
    xi = np.array([1.0, 0.0, 0.0, 0.0, 0.0])              # 1 m left of the path: steer right
    bounds = Bounds(-0.5, 0.5, 0.0036)
    res = ctrl.solve(xi, model, np.zeros(cfg.prediction_horizon + 1), bounds)
    assert res.ok
    np.testing.assert_allclose(ctrl.x_u, 5 * 0.0036)
    assert res.du == pytest.approx(ctrl.last_du[0] / 5.0)
    assert -0.0036 - 1e-9 <= res.du < 0.0


def test_mean_curvature_against_quadrature():
    """A published curvature step (arc joined to a line): the mean over any interval equals
    the integral of the path's (piecewise-linear) curvature over it, by scipy's quad."""
    s = np.arange(0.0, 50.0, 0.5)
    kappa = np.where(s < 20.0, 0.0, 0.02)
    x = s.copy()
    path = ReferencePath(x, np.zeros_like(x), heading=np.zeros_like(x), curvature=kappa)
    for a, b in [(10.0, 30.0), (19.7, 20.9), (-3.0, 2.0), (45.0, 60.0), (19.0, 19.3)]:
        ref = quad(lambda q: float(path.curvature_at(q)), a, b, points=[19.5, 20.0], limit=200)[0] / (b - a)
        assert float(path.mean_curvature(a, b)) == pytest.approx(ref, abs=1e-9)
    # the step becomes a ramp, never a jump, once averaged over a window
    edges = np.arange(15.0, 25.0, 0.1)
    means = path.mean_curvature(edges - 0.5, edges + 0.5)
    assert np.all(np.diff(means) >= -1e-12) and np.max(np.diff(means)) < 0.0025
