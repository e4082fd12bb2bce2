"""Linear closed-loop analysis on a straight road (``pathtrackd analyze``).

The loop of one control period, linearised about straight driving (e = 0, kappa = 0):

- the plant: a linear single track with the PLANT's axle stiffness (config x scale, load
  dependent as in :func:`pathtrackd.sim.plant.axle_stiffness`), mass, yaw inertia and geometry,
  states [e_d, v_y, e_phi, r], plus the actuator: dead time of whole periods, then a
  first-order lag, in road-wheel angle of the plant's steering ratio; discretised
  exactly (zero-order hold of the target over a period, matrix exponential);
- the controller's own objects, probed as linear maps: the error-state filter
  (:class:`pathtrackd.daemon.core.error_filter.ErrorStateFilter`, its covariance run to steady
  state at this speed), the delay propagation through the pending decisions
  (:meth:`ErrorModel.propagate`), the unconstrained MPC gain (the QP's minimiser, first
  move; or LQR's gain) and the steering-delay compensator (K_a, K_b).

Rate and angle limits, the gate and the estimator are left out (they are not linear).
Outputs: spectral radius, the least-damped oscillatory mode below ``MODE_BAND_HZ`` (a
fifth of the sampling rate: nearer the Nyquist rate every sampled mode has a small
damping ratio whatever its decay per period) with its frequency and damping ratio,
and the critical speed: the lowest speed at which the spectral radius reaches 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pathtrackd.daemon.config import Config, tracker_params
from pathtrackd.daemon.core.error_filter import ErrorStateFilter
from pathtrackd.daemon.core.lqr import LqrController
from pathtrackd.daemon.core.model import NX, NXI, ErrorModel, LateralParams
from pathtrackd.daemon.core.mpc import MpcController
from pathtrackd.daemon.core.tracker import PathTracker, lqr_weights
from pathtrackd.daemon.core.types import Bounds
from pathtrackd.daemon.core.types import TrackingErrors

from pathtrackd.sim.plant import PlantParams, axle_stiffness

MODE_BAND_HZ = 10.0


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential: scaling and squaring with a degree-13 Taylor series (checked
    against scipy.linalg.expm in tests/test_analyze.py)."""
    norm = np.abs(a).sum(axis=1).max()
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    x = a / (2.0 ** squarings)
    term = np.eye(a.shape[0])
    out = term.copy()
    for k in range(1, 14):
        term = term @ x / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def plant_matrices(pp: PlantParams, speed_mps: float):
    """Continuous (A, B) of [e_d, v_y, e_phi, r, delta] with input the actuator's target
    road-wheel angle (rad), on a straight road; and the row c of a_y = c [x; delta]."""
    caf, car = axle_stiffness(pp)
    m, iz, lf, lr, v = pp.mass_kg, pp.yaw_inertia_kgm2, pp.lf_m, pp.lr_m, speed_mps
    tau = max(pp.actuator.lag_s, 1e-4)
    a = np.zeros((5, 5))
    a[0, 1], a[0, 2] = 1.0, v
    a[1, 1], a[1, 3], a[1, 4] = -(caf + car) / (m * v), (lr * car - lf * caf) / (m * v) - v, caf / m
    a[2, 3] = 1.0
    a[3, 1], a[3, 3], a[3, 4] = (lr * car - lf * caf) / (iz * v), -(lf * lf * caf + lr * lr * car) / (iz * v), lf * caf / iz
    a[4, 4] = -1.0 / tau
    b = np.zeros(5)
    b[4] = 1.0 / tau
    c_ay = a[1].copy()
    c_ay[3] += v                                      # a_y = v_y' + V r
    return a, b, c_ay


def discretise(a: np.ndarray, b: np.ndarray, period_s: float):
    """Zero-order-hold (A_d, B_d) from the exponential of [[A, B], [0, 0]] T."""
    n = a.shape[0]
    big = np.zeros((n + 1, n + 1))
    big[:n, :n], big[:n, n] = a * period_s, b * period_s
    e = expm(big)
    return e[:n, :n], e[:n, n]


def _probe(fn, n_in: int, eps: float = 1e-6) -> np.ndarray:
    """Matrix of a linear map ``fn`` (vector in, vector out), column by column."""
    base = np.asarray(fn(np.zeros(n_in)), dtype=float)
    cols = [(np.asarray(fn(eps * np.eye(n_in)[i]), dtype=float) - base) / eps for i in range(n_in)]
    return np.column_stack(cols)


@dataclass
class LoopAnalysis:
    speed_mps: float
    spectral_radius: float
    mode_hz: float                 # least-damped oscillatory mode: frequency ...
    mode_damping: float            # ... and damping ratio (negative: growing)
    states: int


class ClosedLoop:
    """The linear closed loop at one speed for a controller config and a plant."""

    def __init__(self, cfg: Config, plant: PlantParams, controller: str = "mffrls-mpc",
                 model_params: LateralParams | None = None):
        self.cfg = cfg
        self.core = tracker_params(cfg)
        self.plant = plant
        self.controller = controller
        self.mass_used = plant.mass_kg if controller == "mffrls-mpc" else cfg.control.nominal_mass_kg
        # the tracker's own model at that mass (the tyre learner at its prior: the yaw inertia scaled)
        self.params = model_params or PathTracker(self.core).model_params(self.mass_used)

    def _filter_map(self, speed: float):
        """(matrix, steady covariance) of the filter's update: in [z_prev (4), a_y_prev, r_prev,
        e_d, e_phi], out z (4), at steady state on a straight road at ``speed``."""
        f = ErrorStateFilter(self.core.error_filter, self.cfg.control.period_s)
        zero = TrackingErrors(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)
        for _ in range(3000):
            f.update(zero, speed, 0.0, 0.0)
        p_steady = f.p.copy()

        def fn(v):
            f.x = v[:4]
            f.p = p_steady.copy()
            f._inputs = (float(v[4]), float(v[5]), speed, 0.0)
            f._misses = {k: 0 for k in f._misses}
            f.update(TrackingErrors(float(v[6]), 0.0, float(v[7]), 0.0, 0.0, 0.0, 0), speed, 0.0, 0.0)
            return f.x
        return _probe(fn, 8)

    def _gain(self, model: ErrorModel) -> np.ndarray:
        """du = -k xi of the unconstrained controller (1 x NXI)."""
        if self.controller == "lqr":
            return LqrController(self.params, lqr_weights(self.core), self.cfg.control.period_s).gain(
                self.mass_used, model.speed_mps).reshape(-1)
        mpc = MpcController(self.core.mpc)
        curvature = np.zeros(self.cfg.mpc.prediction_horizon + 1)
        big = Bounds(-1e3, 1e3, 1e3)

        def fn(xi0):
            mpc.build_qp(np.asarray(xi0, dtype=float), model, curvature, big)
            return np.linalg.solve(mpc.hessian, -mpc.gradient)[:1]
        return -_probe(fn, NXI, eps=1.0).reshape(-1)

    def matrix(self, speed: float) -> np.ndarray:
        """One-period closed-loop matrix at ``speed`` (m/s)."""
        cfg, pp = self.cfg, self.plant
        t = cfg.control.period_s
        st = cfg.steering
        a, b, c_ay = plant_matrices(pp, speed)
        ad, bd = discretise(a, b, t)
        n_dead = int(round(pp.actuator.dead_time_s / t))
        d = int(round(st.delay_propagation_s / t))
        n_hist = max(d, 1)
        rho = cfg.vehicle.steering_ratio / pp.steering_ratio     # controller's front angle -> plant's
        model = ErrorModel(self.params, t, cfg.mpc.prediction_step_s).build(self.mass_used, max(speed, cfg.mpc.min_speed_mps))
        k = self._gain(model)
        filt = self._filter_map(speed) if cfg.error_filter.enabled else None
        prop = _probe(lambda v: model.propagate(v[:NX], v[NX:], np.zeros(d)), NX + d) if d else None
        # state layout: the plant and actuator [e_d, v_y, e_phi, r, delta] first, then
        i_dead = 5                              # the dead-time queue of targets
        i_filt = i_dead + n_dead
        i_in = i_filt + 4                       # a_y, r of the previous period (the filter's inputs)
        i_hist = i_in + 2                       # decisions u(k-n_hist) .. u(k-1)
        i_edel = i_hist + n_hist                # e_delta(k-1) of the compensator
        n = i_edel + 1

        def step(xk):
            x = xk[:5]
            e_d, v_y, e_phi, r, delta = x
            hist = xk[i_hist:i_hist + n_hist]
            u_prev = hist[-1]
            delta_meas = delta / rho            # the controller reads the wheel through its own ratio
            a_y = float(c_ay @ x)
            if filt is not None:
                z = filt @ np.concatenate([xk[i_filt:i_filt + 4], xk[i_in:i_in + 2], [e_d, e_phi]])
                xi = np.array([z[0], z[1] + speed * z[2], z[2], r, u_prev])
            else:
                z = np.zeros(4)
                xi = np.array([e_d, v_y + speed * e_phi, e_phi, r, u_prev])   # v_y taken as known
            if d:
                xi[:NX] = prop @ np.concatenate([xi[:NX], hist[-d:]])
            u = u_prev - float(k @ xi)
            e_delta = u_prev - delta_meas
            u_f = st.compensator_kp * e_delta + st.compensator_kd * (e_delta - xk[i_edel])
            target_now = rho * (u + u_f)        # front-wheel angle the plant is asked for
            dead = list(xk[i_dead:i_dead + n_dead]) + [target_now]
            applied = dead.pop(0)
            out = np.zeros(n)
            out[:5] = ad @ x + bd * applied
            out[i_dead:i_dead + n_dead] = dead
            out[i_filt:i_filt + 4] = z
            out[i_in], out[i_in + 1] = a_y, r
            out[i_hist:i_hist + n_hist] = list(hist[1:]) + [u]
            out[i_edel] = e_delta
            return out
        return _probe(step, n, eps=1.0)

    def analyse(self, speed: float) -> LoopAnalysis:
        m = self.matrix(speed)
        eig = np.linalg.eigvals(m)
        t = self.cfg.control.period_s
        radius = float(np.abs(eig).max())
        best = (math.nan, math.inf)
        for z in eig:
            if abs(z.imag) < 1e-9 or abs(z) < 1e-9:
                continue
            s = np.log(z) / t
            zeta = -s.real / abs(s)
            if abs(s.imag) / (2 * math.pi) <= MODE_BAND_HZ and zeta < best[1]:
                best = (abs(s.imag) / (2 * math.pi), float(zeta))
        return LoopAnalysis(speed, radius, best[0], best[1], m.shape[0])

    def critical_speed(self, lo: float = 2.0, hi: float = 60.0, step: float = 2.0, tol: float = 0.1) -> float | None:
        """Lowest speed (m/s) in [lo, hi] with spectral radius >= 1 (None: stable throughout)."""
        prev = lo
        v = lo
        while v <= hi + 1e-9:
            if self.analyse(v).spectral_radius >= 1.0:
                if v == lo:
                    return lo
                a, b = prev, v
                while b - a > tol:
                    mid = 0.5 * (a + b)
                    a, b = (a, mid) if self.analyse(mid).spectral_radius >= 1.0 else (mid, b)
                return round(b, 2)
            prev, v = v, v + step
        return None
