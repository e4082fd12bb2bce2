"""Lateral MPC on the incremental error model, solved with PIQP (docs/design.md §2).

Decision variable dU = [du(k) .. du(k+N_c-1)] (front-wheel angle increments, rad).
Prediction over N_p steps: Xi = f + Theta dU, f the free response (initial state plus
the previewed path yaw rate). Cost sum_j |xi_j - xi_ref_j|^2_Q + R sum du^2, as the
PIQP problem  min 1/2 dU' P dU + c' dU  s.t.  x_l <= dU <= x_u (rate),
h_l <= L dU <= h_u (angle, L lower-triangular ones).

Solved exactly (through the QP seam, ``qp.py``: PIQP by default), in stages from the most relaxed problem up (``MpcController.solve_qp``):
the unconstrained minimiser (one linear solve), then PIQP with the rate bounds only,
then PIQP with every constraint. A relaxed solution that satisfies the constraints it
left out is the optimum of the full QP (it is feasible there, and no feasible point
does better), so the answer is the same as solving the full QP every cycle, only
cheaper when constraints are inactive (measured: ``pathtrackd bench``). A cycle starts
at the stage whose constraints the previous answer touched, and returns to the relaxed
stages once they are clear. Each solver is set up once and re-solved with new data
(``piqp.DenseSolver.update``; ``mpc.solver = "daqp"`` takes DAQP instead).
"""

from __future__ import annotations

import numpy as np

from .model import NX, NXI, ErrorModel, power_sequence
from .params import MpcParams
from .qp import QpSolver, make_qp_solver
from .types import Bounds, LateralResult, Probe, no_probe
from .weights import r_scale, wheel_angle_weight_scale


class Prediction:
    """Stacked prediction over the horizon for one :class:`ErrorModel` and initial state.

    Xi = free + Theta dU with Theta (NXI*N_p x N_c) the block Toeplitz matrix of A_k^(j-i) B_k
    and free_j = A_k^(j+1) xi0 + sum_{i<=j} A_k^(j-i) C_k w_i. A_k^j [B_k, C_k, A_k]
    for all j comes from :func:`power_sequence` (doubling) once per model
    (:meth:`build_matrices`); Theta is one strided copy of it; the free response
    (:meth:`build_free`, every cycle) one product with xi0 and one with the Toeplitz
    matrix of w.

    ``row_scale`` (NXI values, default ones) scales each state's rows of Theta:
    ``theta`` holds S Theta with S = diag(row_scale) repeated per step, without the rows
    of states scaled by 0 (``states`` lists the kept ones, in order). The MPC passes
    sqrt(2 Q), so its Hessian is theta' theta and unweighted states cost nothing.
    ``free`` is never scaled and has every state.
    """

    def __init__(self, horizon: int, control_horizon: int, row_scale: np.ndarray | None = None):
        self.n_p = horizon
        self.n_c = control_horizon
        scale = np.ones(NXI) if row_scale is None else np.asarray(row_scale, dtype=float)
        self.states = np.flatnonzero(scale)
        k = self.states.size
        self.pick = slice(None) if k == NXI else self.states      # indexes the kept states (a view if all)
        self.scale = scale[self.states]
        self._seed = np.zeros((NXI, 2 + NXI))
        self._powers: np.ndarray | None = None
        # Theta[r, i] = z[k N_p + r - k i] for z = [zeros(k N_p), scaled A^j B stacked]: a
        # strided view of z, copied into theta in one pass (block Toeplitz, no index array)
        rows = k * horizon
        self._impulse = np.zeros(2 * rows)
        self._theta_view = np.lib.stride_tricks.as_strided(
            self._impulse[rows:], shape=(rows, control_horizon),
            strides=(self._impulse.itemsize, -k * self._impulse.itemsize), writeable=False)
        self.theta = np.zeros((rows, control_horizon), order="F")
        self.free = np.zeros(NXI * horizon)
        # W[j, l] = w[j - l] (l <= j, else 0): the same kind of view of [zeros(N_p), w]
        self._w_padded = np.zeros(2 * horizon)
        self._w_view = np.lib.stride_tricks.as_strided(
            self._w_padded[horizon:], shape=(horizon, horizon),
            strides=(self._w_padded.itemsize, -self._w_padded.itemsize), writeable=False)
        self._w_matrix = np.zeros((horizon, horizon))

    def build(self, model: ErrorModel, xi0: np.ndarray, path_yaw_rate: np.ndarray) -> None:
        """Theta and the free response (dU = 0) over the model's prediction steps (``pak``..);
        ``path_yaw_rate[j]`` drives step j -> j+1."""
        self.build_matrices(model)
        self.build_free(xi0, path_yaw_rate)

    def build_matrices(self, model: ErrorModel) -> None:
        """What depends on the model alone: Theta and A^j [C, A] for the free response."""
        seed = self._seed
        seed[:, 0] = model.pbk
        seed[:, 1] = model.pck
        seed[:, 2:] = model.pak
        self._powers = r = power_sequence(model.pak, seed, self.n_p)      # r[j] = A^j [B, C, A]
        k = self.scale.size
        np.multiply(r[:, self.pick, 0], self.scale, out=self._impulse[k * self.n_p:].reshape(self.n_p, k))
        np.copyto(self.theta, self._theta_view)

    def build_free(self, xi0: np.ndarray, path_yaw_rate: np.ndarray) -> None:
        """The free response of the last :meth:`build_matrices`' model from ``xi0``:
        free_j = A^(j+1) xi0 + sum_{i<=j} A^(j-i) C w_i, the sum (W r_C)_j with the Toeplitz
        W[j, l] = w_(j-l) (l <= j)."""
        r = self._powers
        self._w_padded[self.n_p:] = path_yaw_rate
        np.copyto(self._w_matrix, self._w_view)
        free = self.free.reshape(self.n_p, NXI)
        np.matmul(self._w_matrix, r[:, :, 1], out=free)
        free += r[:, :, 2:] @ xi0


class MpcController:
    """MPC with PIQP; ``solve`` returns the first increment of the optimal sequence."""

    STAGES = ("unconstrained", "rate_bounds", "full")

    def __init__(self, cfg: MpcParams, probe: Probe = no_probe):
        self.cfg = cfg
        self._probe = probe                 # told when the QP is built and when it is solved
        q = np.array([cfg.q_lateral_error, cfg.q_lateral_error_rate, cfg.q_heading_error,
                      cfg.q_heading_error_rate, cfg.q_wheel_angle])
        self.prediction = Prediction(cfg.prediction_horizon, cfg.control_horizon, np.sqrt(2.0 * q))
        nc = cfg.control_horizon
        self._two_r = 2.0 * cfg.r_wheel_angle_increment
        kept = list(self.prediction.states)
        self._kept = len(kept)
        # the wheel angle's row among the weighted states, when its weight is scheduled
        self._u_row = kept.index(NX) if (cfg.q_wheel_angle_speed_mps > 0 and NX in kept) else None
        self._tril = np.asfortranarray(np.tril(np.ones((nc, nc))))
        self._steps = np.arange(1, nc + 1, dtype=float)
        self._reach = np.zeros(nc)         # du_max * (1..N_c)
        self._cum = np.zeros(nc)
        self._ref = np.zeros((cfg.prediction_horizon, NXI))
        self._deviation = np.zeros(NXI * cfg.prediction_horizon)                     # free - ref
        self._dev = np.zeros((cfg.prediction_horizon, self.prediction.states.size))   # weighted states, scaled
        self._solver: QpSolver = make_qp_solver(cfg, self._tril)         # the full QP
        self._rate_solver: QpSolver = make_qp_solver(cfg, None)          # rate bounds only
        self._start = 0                     # index into STAGES of the next cycle's first problem
        self._tol = cfg.eps_abs
        self._first_share = 1.0            # control period / prediction step: du(0)'s share applied this cycle
        self._model_version = -1           # the ErrorModel.version Theta and the Hessian were built for
        self._u_weight = 1.0               # sqrt of the wheel-angle weight's speed scale at that build
        self.last_du = np.zeros(nc)
        # last problem, kept for diagnostics and tests
        self.hessian = np.zeros((nc, nc), order="F")
        self._hessian_diagonal = self.hessian.reshape(-1, order="F")[:: nc + 1]      # a view
        self.gradient = np.zeros(nc)
        self.h_l = np.zeros(nc)
        self.h_u = np.zeros(nc)
        self.x_l = np.zeros(nc)
        self.x_u = np.zeros(nc)

    def reference(self, model: ErrorModel, curvature: np.ndarray) -> np.ndarray:
        """Stacked xi_ref(k+1..k+N_p) for curvatures at those steps (zeros in 'zero' mode).

        A view of a buffer the next call overwrites."""
        ref = self._ref
        if self.cfg.reference == "steady_state":
            ref[:, 2], ref[:, NX] = model.steady_state_cornering(curvature)
        return ref.reshape(-1)

    def build_qp(self, xi0: np.ndarray, model: ErrorModel, curvature: np.ndarray, bounds: Bounds,
                 step_curvature: np.ndarray | None = None) -> None:
        """Fill P, c and the bounds of this cycle's QP.

        ``curvature`` holds N_p + 1 values (1/m) at the stations of steps 0..N_p (the
        reference at the ends of the steps); ``step_curvature`` the N_p values over each
        step that drive the path yaw rate (default ``curvature[:-1]``). The steps are the
        model's prediction steps h; the weights are per control period T, so the cost is
        the same integral whatever h: R on a step's increment counts (T / h)^2 (the
        increment of a ramp over h is h / T times the same rate's over T, and Q weighs
        every h alike, a common factor). ``bounds.du_max`` is per control period.
        """
        m = self.prediction
        share = model.period_s / model.prediction_step_s
        self._first_share = share
        w = m.theta                                       # sqrt(2 Q) Theta (weighted states)
        if model.version != self._model_version:         # rebuilt: Theta, the powers, the Hessian
            m.build_matrices(model)
            if self._u_row is not None:                   # q_wheel_angle scheduled with V^2
                self._u_weight = wheel_angle_weight_scale(self.cfg, model.built_speed_mps) ** 0.5
                w[self._u_row::self._kept, :] *= self._u_weight
            np.matmul(w.T, w, out=self.hessian)           # 2 Theta' Q Theta
            self._hessian_diagonal += self._two_r * r_scale(self.cfg, model.built_speed_mps) * share * share
            self._model_version = model.version
        yaw = curvature[:-1] if step_curvature is None else step_curvature
        m.build_free(xi0, model.speed_mps * yaw)
        deviation = np.subtract(m.free, self.reference(model, curvature[1:]), out=self._deviation)
        dev = np.multiply(deviation.reshape(m.n_p, NXI)[:, m.pick], m.scale, out=self._dev)   # sqrt(2 q) dev
        if self._u_row is not None:
            dev[:, self._u_row] *= self._u_weight
        np.matmul(w.T, dev.reshape(-1), out=self.gradient)            # 2 Theta' Q dev
        # Angle bounds on u(k-1) + cumsum(dU); where u(k-1) already lies outside them
        # (e.g. the rollover bound tightened), they relax to what the rate bound can
        # reach, so the QP stays feasible and moves u back as fast as allowed.
        u_prev = float(xi0[NX])
        du_max = bounds.du_max / share                  # per prediction step
        reach = np.multiply(self._steps, du_max, out=self._reach)
        np.minimum(reach, bounds.u_min - u_prev, out=self.h_l)       # min(u_min, u_prev + reach) - u_prev
        np.negative(reach, out=self.h_u)
        np.maximum(self.h_u, bounds.u_max - u_prev, out=self.h_u)    # max(u_max, u_prev - reach) - u_prev
        self.x_l.fill(-du_max)
        self.x_u.fill(du_max)

    def solve(self, xi0: np.ndarray, model: ErrorModel, curvature: np.ndarray, bounds: Bounds,
              step_curvature: np.ndarray | None = None) -> LateralResult:
        """This cycle's increment: the optimal first step's ramp over one control period
        (all of du(0) when the prediction step is the control period); ``ok`` False on any
        non-solved status. Arguments as :meth:`build_qp`."""
        self.build_qp(xi0, model, curvature, bounds, step_curvature)
        self._probe("qp_setup_update")
        res = self.solve_qp()
        self._probe("qp_solve")
        return res

    def solve_qp(self) -> LateralResult:
        """Solve the QP held in ``hessian``, ``gradient`` and the bounds, relaxed stages first.

        A cycle starts at the stage whose constraints the last answer touched (they move
        little per 10 ms) and goes back to the more relaxed stages once they are clear.
        """
        iters = 0
        if self._start == 0:
            try:
                x = np.linalg.solve(self.hessian, -self.gradient)
            except np.linalg.LinAlgError:       # only with a broken Hessian; PIQP will say so
                x = None
            if x is not None and self._within_rate(x) and self._within_angle(x):
                return self._accept(x, 0, 0)
        if self._start <= 1:
            x, name, n = self._qp(False)
            iters += n
            if x is not None and self._within_angle(x):
                self._start = 1 if self._touches_rate(x) else 0
                return self._accept(x, iters, 1)
        x, name, n = self._qp(True)
        iters += n
        if x is None:
            self.reset()
            return LateralResult(0.0, name, iters, False, "full")
        self._start = 2 if self._touches_angle(x) else (1 if self._touches_rate(x) else 0)
        return self._accept(x, iters, 2)

    def _touches_rate(self, x: np.ndarray) -> bool:
        return bool((x - self.x_l).min() <= self._tol or (self.x_u - x).min() <= self._tol)

    def _touches_angle(self, x: np.ndarray) -> bool:
        lx = np.cumsum(x, out=self._cum)
        return bool((lx - self.h_l).min() <= self._tol or (self.h_u - lx).min() <= self._tol)

    def _within_rate(self, x: np.ndarray) -> bool:
        return bool((x >= self.x_l).all() and (x <= self.x_u).all())

    def _within_angle(self, x: np.ndarray) -> bool:
        lx = np.cumsum(x, out=self._cum)
        return bool((lx - self.h_l).min() >= -self._tol and (self.h_u - lx).min() >= -self._tol)

    def predicted_lateral_error(self, step: int) -> float | None:
        """e_d (m) that the last solved plan predicts at the end of prediction step ``step``
        (1..N_p), from the free response and the plan's increments; None when e_d is not
        among the weighted states (q_lateral_error = 0). Valid until the next ``build_qp``."""
        m = self.prediction
        kept = list(m.states)
        if 0 not in kept or not 1 <= step <= m.n_p:
            return None
        r, k = kept.index(0), len(kept)
        j = step - 1
        gain = float(m.theta[j * k + r] @ self.last_du) / float(m.scale[r])
        return float(m.free[j * NXI]) + gain

    def planned_increment(self, cycles_since_solve: int) -> LateralResult:
        """The increment the last solved plan holds for the control period ``cycles_since_solve``
        (>= 1) periods after it was solved: du(j) times its share, j the prediction step that
        period lies in, 0 beyond the control horizon (stage ``plan``). For a state that is
        not new (no input frame since the last solve): re-solving from it would apply the
        plan's first increment again every cycle, the wheel winding up towards an error the
        vehicle has long left behind (measured: 0.009 -> 0.958 rad in a 160 ms input stall)."""
        j = int(cycles_since_solve * self._first_share + 1e-9)
        du = float(self.last_du[j]) * self._first_share if j < self.last_du.size else 0.0
        return LateralResult(du, "solved", 0, True, "plan")

    def _accept(self, x: np.ndarray, iters: int, stage: int) -> LateralResult:
        self.last_du[:] = x
        return LateralResult(float(x[0]) * self._first_share, "solved", iters, True, self.STAGES[stage])

    def _qp(self, full: bool):
        """The QP solver on the full QP or the rate-bounded relaxation: ``(x or None, status, iterations)``."""
        if full:
            return self._solver.solve(self.hessian, self.gradient, self.h_l, self.h_u, self.x_l, self.x_u)
        return self._rate_solver.solve(self.hessian, self.gradient, None, None, self.x_l, self.x_u)

    def reset(self) -> None:
        """Drop the solvers' internal state and the plan; the next solve sets them up afresh (Autoware)."""
        self.last_du.fill(0.0)
        self._solver.reset()
        self._rate_solver.reset()
        self._start = 0
