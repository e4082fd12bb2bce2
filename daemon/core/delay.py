"""The steering actuator's dead time and lag, learned online (issue 22, beyond the paper;
after openpilot's ``lagd``, which learns the lateral delay from the desired and the actual
response).

The actuator as the MPC's delay propagation assumes it: the steering-wheel command through
a dead time of n periods, then a first-order lag (time constant tau), measured one period
later. Per candidate n = 0 .. N, least squares with forgetting on

    dy_k = y_k - y_(k-1) = beta (u_(k-1-n) - y_(k-1)) + e,     beta = 1 - exp(-T / tau)

(u the command sent, y the angle measured, rad at the steering wheel) keeps three sums,
S_ee = sum e^2, S_ed = sum dy e (e = u_(k-1-n) - y_(k-1)) and S_dd = sum dy^2, and its
residual SS_n = S_dd - S_ed^2 / S_ee. The dead time is the n of least SS, refined by the
parabola through its neighbours (a fraction of a period); the lag from that n's beta. Its
variance from the curvature of SS: var(d) = 2 sigma^2 / SS''(d), sigma^2 = SS_min / samples.

Samples taken: in control, inputs fresh, the measured angle moving below
``delay_max_rate_share`` of the rate bound (a rate-limited actuator is not the lag model)
and the command moving (|du| >= ``delay_min_command_rate_radps``: a still command teaches
nothing and would let the forgetting wash out what the last manoeuvre taught). Confident
once its std is below ``delay_confident_std_s`` with at least ``delay_min_samples``. Pure:
no clock, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from .params import EstimatorParams


class ActuatorDelayEstimator:
    """``update`` once per cycle in control; ``dead_time_s``, ``lag_s`` and their stds."""

    def __init__(self, cfg: EstimatorParams, period_s: float, prior_dead_time_s: float, prior_lag_s: float,
                 max_rate_radps: float):
        self.cfg = cfg
        self.period_s = period_s
        self.n_max = max(int(round(cfg.delay_max_dead_time_s / period_s)), 2)
        self._recent = np.zeros(self.n_max + 1)     # the commands sent, newest first: [u_(k-1), u_(k-2), ...]
        self._held = 0                               # how many commands are held (up to n_max + 2)
        self._e = np.zeros(self.n_max + 1)
        self._y_prev: float | None = None
        self._rate_cap = cfg.delay_max_rate_share * max_rate_radps
        self.prior_dead_time_s = prior_dead_time_s
        self.prior_lag_s = prior_lag_s
        self.reset()

    def reset(self) -> None:
        n = self.n_max + 1
        self._see, self._sed, self._sdd = np.zeros(n), np.zeros(n), 0.0
        self.samples = 0
        self.dead_time_s, self.lag_s = self.prior_dead_time_s, self.prior_lag_s
        self.dead_time_std_s = math.inf
        self._held = 0
        self._y_prev = None
        self._restored = False

    @property
    def confident(self) -> bool:
        return self.samples >= self.cfg.delay_min_samples and self.dead_time_std_s <= self.cfg.delay_confident_std_s

    def restore(self, dead_time_s: float, std_s: float, lag_s: float | None = None) -> None:
        """Start from a persisted estimate: the dead time clamped to [0, delay_max_dead_time_s],
        the lag to [0, 0.5 s], the std floored at ``delay_restore_std_s`` (a starting point, not
        a certainty: the actuator may have been replaced). It enters the propagation by its
        std (:attr:`usable_std_s`) at once; confident only once re-learned."""
        self.reset()
        if not (math.isfinite(dead_time_s) and math.isfinite(std_s)):
            return
        self.dead_time_s = min(max(float(dead_time_s), 0.0), self.n_max * self.period_s)
        if lag_s is not None and math.isfinite(lag_s):
            self.lag_s = min(max(float(lag_s), 0.0), 0.5)
        self.dead_time_std_s = max(float(std_s), self.cfg.delay_restore_std_s)
        self._restored = True

    @property
    def usable_std_s(self) -> float:
        """The std the propagation weighs the estimate by: a learned one after
        ``delay_min_samples``, a restored one at once, else inf (the prior alone)."""
        if self.samples >= self.cfg.delay_min_samples or self._restored:
            return self.dead_time_std_s
        return math.inf

    def update(self, command_rad: float, measured_rad: float, fresh: bool = True) -> bool:
        """This cycle's command sent (the one that went out last cycle is already in) and the
        angle measured now. Returns True when a sample entered."""
        if not (fresh and math.isfinite(command_rad) and math.isfinite(measured_rad)):
            self._held = 0
            self._y_prev = None
            return False
        y_prev, self._y_prev = self._y_prev, measured_rad
        recent = self._recent
        took = False
        if y_prev is not None and self._held == self.n_max + 2:
            dy = measured_rad - y_prev
            du = abs(recent.item(0) - recent.item(1)) / self.period_s
            if abs(dy) / self.period_s <= self._rate_cap and du >= self.cfg.delay_min_command_rate_radps:
                lam = self.cfg.delay_forgetting_factor
                e = np.subtract(recent, y_prev, out=self._e)       # e[n] = u_(k-1-n) - y_(k-1)
                see, sed = self._see, self._sed
                see *= lam
                see += e * e
                sed *= lam
                sed += dy * e
                self._sdd = lam * self._sdd + dy * dy
                self.samples += 1
                took = True
                if self.samples >= self.cfg.delay_min_samples or not self._restored:
                    self._solve()                 # a restored estimate stands until enough new samples
        recent[1:] = recent[:-1]
        recent[0] = command_rad
        self._held = min(self._held + 1, self.n_max + 2)
        return took

    def _solve(self) -> None:
        see = self._see
        fit = np.divide(self._sed * self._sed, see, out=np.zeros_like(see), where=see > 0.0)
        ss = (self._sdd - fit).tolist()           # SS_n = S_dd - S_ed^2 / S_ee, n = 0 .. n_max
        best = min(range(len(ss)), key=ss.__getitem__)
        t = self.period_s
        frac, curv = 0.0, 0.0
        if 0 < best < self.n_max:
            a, b, c = ss[best - 1], ss[best], ss[best + 1]
            curv = a - 2.0 * b + c
            if curv > 0.0:
                frac = max(-0.5, min(0.5, 0.5 * (a - c) / curv))
        n_eff = min(self.samples, 1.0 / max(1.0 - self.cfg.delay_forgetting_factor, 1e-9))
        sigma2 = max(ss[best], 0.0) / max(n_eff, 1.0)
        self.dead_time_std_s = math.sqrt(2.0 * sigma2 / curv) * t if curv > 0.0 else math.inf
        self.dead_time_s = (best + frac) * t
        see = self._see.item(best)
        beta = self._sed.item(best) / see if see > 0.0 else 0.0
        if 0.0 < beta < 1.0:
            self.lag_s = -t / math.log(1.0 - beta)
