"""Kinematic Kalman filter on the tracking errors (DESIGN.md §10), between projection and controller.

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

from .path import wrap_angle
from .types import TrackingErrors

E_D, V_Y, E_PHI, BIAS = range(4)


class ErrorStateFilter:
    """Kalman filter of the tracking error state; ``update`` once per control cycle."""

    def __init__(self, cfg, period_s: float):
        self.cfg = cfg
        self.period_s = period_s
        self._r = {E_D: cfg.lateral_error_std_m ** 2, E_PHI: cfg.heading_error_std_rad ** 2}
        self._gate2 = cfg.gate_sigma ** 2
        self.x = np.zeros(4)
        self.p = np.zeros((4, 4))
        self.initialised = False
        self._inputs: tuple[float, float, float, float] | None = None   # last cycle's (a_y, r, V, kappa)
        self._path_changed = False
        self._misses = {E_D: 0, E_PHI: 0}
        self.rejected = 0                  # measurements skipped by the gate, since start
        self.reinitialised = 0             # states re-taken from the measurement, since start
        self.non_finite = 0                # non-finite measurements or inputs skipped, since start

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
        return float(self.x[V_Y])

    @property
    def lat_accel_bias_mps2(self) -> float:
        return float(self.x[BIAS])

    def _initialise(self, e_d: float, e_phi: float) -> None:
        c = self.cfg
        self.x[:] = (e_d, 0.0, e_phi, 0.0)
        self.p[:] = 0.0
        np.fill_diagonal(self.p, (self._r[E_D], c.initial_lateral_velocity_std_mps ** 2, self._r[E_PHI],
                                  c.initial_bias_std_mps2 ** 2))
        self.initialised = True

    def _predict(self, lat_accel: float, yaw_rate: float, speed: float, curvature: float) -> None:
        c, t, x = self.cfg, self.period_s, self.x
        vy, ephi = float(x[V_Y]), float(x[E_PHI])
        ce, se = math.cos(ephi), math.sin(ephi)
        x[E_D] += t * (vy * ce + speed * se)
        x[V_Y] += t * (lat_accel - float(x[BIAS]) - speed * yaw_rate)
        x[E_PHI] = wrap_angle(ephi + t * (yaw_rate - speed * curvature))
        f = np.eye(4)
        f[E_D, V_Y] = t * ce
        f[E_D, E_PHI] = t * (speed * ce - vy * se)
        f[V_Y, BIAS] = -t
        p = f @ self.p @ f.T
        # input noise (a_y, r) over the period plus the random walks of v_y and the bias
        sa, sr = c.lat_accel_std_mps2 * t, c.yaw_rate_std_radps * t
        p[V_Y, V_Y] += sa * sa + (speed * sr) ** 2 + c.lateral_velocity_walk_mps ** 2 * t
        p[E_PHI, E_PHI] += sr * sr
        p[V_Y, E_PHI] -= speed * sr * sr
        p[E_PHI, V_Y] -= speed * sr * sr
        p[BIAS, BIAS] += c.bias_walk_mps2 ** 2 * t
        self.p = p

    def _measure(self, i: int, z: float) -> None:
        if not math.isfinite(z):
            self.non_finite += 1
            return
        innovation = z - float(self.x[i])
        if i == E_PHI:
            innovation = wrap_angle(innovation)
        p = self.p
        s = float(p[i, i]) + self._r[i]
        if innovation * innovation > self._gate2 * s:
            self._misses[i] += 1
            if not (self._path_changed or self._misses[i] > self.cfg.max_rejected):
                self.rejected += 1
                return
            # take the measurement: the state is re-initialised, its correlations dropped
            self.reinitialised += 1
            self._misses[i] = 0
            self.x[i] = z
            p[i, :] = 0.0
            p[:, i] = 0.0
            p[i, i] = self._r[i]
            return
        self._misses[i] = 0
        k = p[:, i] / s
        self.x += k * innovation
        self.p = p - np.outer(k, p[i, :])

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
            if not (np.isfinite(self.x).all() and np.isfinite(self.p).all()):
                self.reset()
                return raw
        self._path_changed = False
        inputs = (lat_accel_mps2, yaw_rate_radps, speed_mps, raw.curvature_1pm)
        if all(math.isfinite(v) for v in inputs):
            self._inputs = inputs
        else:
            self.non_finite += 1
            self._inputs = None
        e_d, vy, e_phi = float(self.x[E_D]), float(self.x[V_Y]), float(self.x[E_PHI])
        return TrackingErrors(
            lateral_error_m=e_d,
            lateral_error_rate_mps=vy * math.cos(e_phi) + speed_mps * math.sin(e_phi),
            heading_error_rad=e_phi,
            heading_error_rate_radps=raw.heading_error_rate_radps,
            station_m=raw.station_m,
            curvature_1pm=raw.curvature_1pm,
            segment=raw.segment,
        )
