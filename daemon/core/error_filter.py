"""Kinematic Kalman filter on the tracking errors (docs/design.md §7), between projection and controller.

State x = [e_d (m), v_y (m/s, CG lateral velocity, body frame, left positive), e_phi (rad),
b_ay (m/s^2, lateral accelerometer bias)]. Prediction over one period T with the
measured lateral acceleration a_y, yaw rate r, speed V and the path curvature kappa at
the projection (no tyre model, no mass):

    e_d'  = v_y cos(e_phi) + V sin(e_phi)
    v_y'  = (a_y - b_ay) - V r
    e_phi' = r - V kappa
    b_ay' = 0   (random walk)

Measurements: e_d and e_phi of the INS pose projected on the path, one scalar update
each. Innovation gating: a measurement whose innovation lies beyond ``gate_sigma``
standard deviations is skipped (an INS jump); after ``max_rejected`` skips in a row the
filter takes the measurement as it is (re-initialises that state), so a real step (a new
path, a shifted INS solution) is never ignored for long. The first measurement after a
path change that lies outside the gate re-initialises e_d and e_phi at once. A non-finite
measurement is skipped (counted in ``non_finite``), a non-finite input skips the next
prediction, and a state that is no longer finite starts again from the next measurement.

Output: :class:`TrackingErrors` with de_d = v_y cos(e_phi) + V sin(e_phi) and
de_phi = r - V kappa. Pure: no clock, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from .params import ErrorFilterParams
from .path import wrap_angle
from .types import TrackingErrors

E_D, V_Y, E_PHI, BIAS = range(4)


class ErrorStateFilter:
    """Kalman filter of the tracking error state; ``update`` once per control cycle.

    The state and its covariance are Python floats (a 4x4 filter costs more in numpy
    calls than in arithmetic); ``x`` and ``p`` give them as arrays."""

    def __init__(self, cfg: ErrorFilterParams, period_s: float):
        self.cfg = cfg
        self.period_s = period_s
        self._r = {E_D: cfg.lateral_error_std_m ** 2, E_PHI: cfg.heading_error_std_rad ** 2}
        self._gate2 = cfg.gate_sigma ** 2
        self._x = [0.0, 0.0, 0.0, 0.0]
        self._p = [[0.0] * 4 for _ in range(4)]
        self.initialised = False
        self._inputs: tuple[float, float, float, float] | None = None   # last cycle's (a_y, r, V, kappa)
        self._path_changed = False
        self._misses = {E_D: 0, E_PHI: 0}
        self.rejected = 0                  # measurements skipped by the gate, since start
        self.reinitialised = 0             # states re-taken from the measurement, since start
        self.non_finite = 0                # non-finite measurements or inputs skipped, since start

    @property
    def x(self) -> np.ndarray:
        return np.array(self._x)

    @x.setter
    def x(self, value) -> None:
        self._x = [float(v) for v in value]

    @property
    def p(self) -> np.ndarray:
        return np.array(self._p)

    @p.setter
    def p(self, value) -> None:
        self._p = [[float(v) for v in row] for row in np.asarray(value)]

    def reset(self) -> None:
        """Forget everything; the next measurement initialises the filter."""
        self.initialised = False
        self._inputs = None
        self._misses = {E_D: 0, E_PHI: 0}

    def path_changed(self) -> None:
        """A new path: the next e_d, e_phi outside the gate are taken as they are."""
        self._path_changed = True

    @property
    def lateral_velocity_mps(self) -> float:
        return self._x[V_Y]

    @property
    def lat_accel_bias_mps2(self) -> float:
        return self._x[BIAS]

    def _initialise(self, e_d: float, e_phi: float) -> None:
        c = self.cfg
        self._x = [e_d, 0.0, e_phi, 0.0]
        diag = (self._r[E_D], c.initial_lateral_velocity_std_mps ** 2, self._r[E_PHI], c.initial_bias_std_mps2 ** 2)
        self._p = [[diag[i] if i == j else 0.0 for j in range(4)] for i in range(4)]
        self.initialised = True

    def _predict(self, lat_accel: float, yaw_rate: float, speed: float, curvature: float,
                 coasting: bool = False) -> None:
        c, t, x = self.cfg, self.period_s, self._x
        vy, ephi = x[V_Y], x[E_PHI]
        ce, se = math.cos(ephi), math.sin(ephi)
        x[E_D] += t * (vy * ce + speed * se)
        x[V_Y] += t * (lat_accel - x[BIAS] - speed * yaw_rate)
        x[E_PHI] = wrap_angle(ephi + t * (yaw_rate - speed * curvature))
        # P <- F P F' with F = I + [[0, a, b, 0], [0, 0, 0, -t], 0, 0]
        a, b = t * ce, t * (speed * ce - vy * se)
        p0, p1, p2, p3 = self._p
        m0 = [p0[j] + a * p1[j] + b * p2[j] for j in range(4)]          # rows of F P
        m1 = [p1[j] - t * p3[j] for j in range(4)]
        rows = (m0, m1, list(p2), list(p3))
        p = [[r[0] + a * r[1] + b * r[2], r[1] - t * r[3], r[2], r[3]] for r in rows]   # (F P) F'
        # input noise (a_y, r) over the period plus the random walks of v_y and the bias
        if coasting:                 # inputs not measured this period: as uncertain as a van's motion
            sa, sr = c.coast_lat_accel_std_mps2 * t, c.coast_yaw_rate_std_radps * t
        else:
            sa, sr = c.lat_accel_std_mps2 * t, c.yaw_rate_std_radps * t
        p[V_Y][V_Y] += sa * sa + (speed * sr) ** 2 + c.lateral_velocity_walk_mps ** 2 * t
        p[E_PHI][E_PHI] += sr * sr
        p[V_Y][E_PHI] -= speed * sr * sr
        p[E_PHI][V_Y] -= speed * sr * sr
        p[BIAS][BIAS] += c.bias_walk_mps2 ** 2 * t
        self._p = p

    def _measure(self, i: int, z: float) -> None:
        if not math.isfinite(z):
            self.non_finite += 1
            return
        x, p = self._x, self._p
        innovation = z - x[i]
        if i == E_PHI:
            innovation = wrap_angle(innovation)
        s = p[i][i] + self._r[i]
        if innovation * innovation > self._gate2 * s:
            self._misses[i] += 1
            if not (self._path_changed or self._misses[i] > self.cfg.max_rejected):
                self.rejected += 1
                return
            # take the measurement: the state is re-initialised, its correlations dropped
            self.reinitialised += 1
            self._misses[i] = 0
            x[i] = z
            for j in range(4):
                p[i][j] = p[j][i] = 0.0
            p[i][i] = self._r[i]
            return
        self._misses[i] = 0
        row = list(p[i])
        k = [p[j][i] / s for j in range(4)]
        for j in range(4):
            x[j] += k[j] * innovation
            pj, kj = p[j], k[j]
            for m in range(4):
                pj[m] -= kj * row[m]

    def update(self, raw: TrackingErrors, speed_mps: float, yaw_rate_radps: float,
               lat_accel_mps2: float) -> TrackingErrors:
        """Filtered errors for this cycle's raw projection ``raw`` and measured signals."""
        if not self.initialised:
            if not (math.isfinite(raw.lateral_error_m) and math.isfinite(raw.heading_error_rad)):
                self.non_finite += 1
                return raw                 # nothing to start from: the raw errors, as they are
            self._initialise(raw.lateral_error_m, raw.heading_error_rad)
        else:
            if self._inputs is not None:
                self._predict(*self._inputs)
            self._measure(E_D, raw.lateral_error_m)
            self._measure(E_PHI, raw.heading_error_rad)
            if not self._finite():
                self.reset()
                return raw
        self._path_changed = False
        inputs = (lat_accel_mps2, yaw_rate_radps, speed_mps, raw.curvature_1pm)
        if all(math.isfinite(v) for v in inputs):
            self._inputs = inputs
        else:
            self.non_finite += 1
            self._inputs = None
        return self._errors(raw, speed_mps)

    def coast(self, last: TrackingErrors, speed_mps: float) -> TrackingErrors:
        """A period without a new measurement (no pose frame came): the time update alone, on
        the last inputs, and the errors it predicts; ``last`` is the projection already
        measured (its station and path terms are kept). Measuring that projection again
        would tell the filter the vehicle stood still: it pulled v_y towards it, the
        repeated values then failed the gate, and after a 160 ms input stall the filtered
        e_d lagged the true one by 4 cm for half a second (the lane change 0.083 m off, not 0.019).
        The inputs of such a period are last cycle's, not a measurement: their noise is the
        ``coast_*`` stds (a van's range of motion), so the next pose is believed, not the
        dead reckoning (with the sensors' own stds the same stall left 0.080 m)."""
        if not self.initialised:
            return last
        if self._inputs is not None:
            self._predict(*self._inputs, coasting=True)
        if not self._finite():
            self.reset()
            return last
        return self._errors(last, speed_mps)

    def _finite(self) -> bool:
        """True while the state and its covariance are finite."""
        return all(math.isfinite(v) for v in self._x) and all(math.isfinite(v) for r in self._p for v in r)

    def _errors(self, raw: TrackingErrors, speed_mps: float) -> TrackingErrors:
        e_d, vy, e_phi = self._x[E_D], self._x[V_Y], self._x[E_PHI]
        return TrackingErrors(
            lateral_error_m=e_d,
            lateral_error_rate_mps=vy * math.cos(e_phi) + speed_mps * math.sin(e_phi),
            heading_error_rad=e_phi,
            heading_error_rate_radps=raw.heading_error_rate_radps,
            station_m=raw.station_m,
            curvature_1pm=raw.curvature_1pm,
            segment=raw.segment,
        )
