"""The QP solver seam of the MPC: one small interface, PIQP behind it by default.

A solver answers  min 1/2 x' P x + c' x  s.t.  x_l <= x <= x_u  and, when it was made
with a constraint matrix G,  h_l <= G x <= h_u.  The MPC makes one per problem shape
(the rate-bounded relaxation without G, the full QP with G) and re-solves it each cycle.

- ``piqp`` (the design's choice): ``piqp.DenseSolver``, set up once, then ``update`` and
  ``solve``: its allocation-free re-solve is the warm start.
- ``daqp`` (``mpc.solver = "daqp"``, the optional ``daqp`` extra): a dual active-set
  solver, exact on these small dense QPs. Called alone on the captured lane-change QPs it
  is 2.2x faster than the staged PIQP at p99; behind this seam, staged like PIQP, the bench
  measured 181 us against PIQP's 149 us at p99 on a quiet machine and 210 against 327 us
  on a loaded one. ``tests/test_mpc.py`` checks it against PIQP. It is imported only when chosen, so the vehicle's install needs PIQP alone.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import piqp

from .params import MpcParams

SOLVERS = ("piqp", "daqp")


class QpSolver(Protocol):
    def solve(self, p: np.ndarray, c: np.ndarray, h_l: np.ndarray | None, h_u: np.ndarray | None,
              x_l: np.ndarray, x_u: np.ndarray) -> tuple[np.ndarray | None, str, int]:
        """``(x, "solved", iterations)``, or ``(None, status, iterations)`` on any other status
        (``x`` may be a view of the solver's memory, valid until its next solve)."""

    def reset(self) -> None:
        """Drop the internal state: the next solve starts afresh."""


def piqp_settings(cfg: MpcParams) -> dict:
    """PIQP settings (attribute name -> value) of an MPC config section."""
    return {"max_iter": cfg.max_iterations, "eps_abs": cfg.eps_abs, "eps_rel": cfg.eps_rel,
            "preconditioner_iter": cfg.preconditioner_iter,
            "preconditioner_reuse_on_update": cfg.preconditioner_reuse}


def _status_name(status) -> str:
    name = getattr(status, "name", str(status))
    return "solved" if name == "PIQP_SOLVED" else name.removeprefix("PIQP_").lower()


class PiqpDense:
    """``piqp.DenseSolver``: ``setup`` on the first solve, ``update`` + ``solve`` after."""

    def __init__(self, cfg: MpcParams, g: np.ndarray | None):
        self._settings = piqp_settings(cfg)
        self._g = None if g is None else np.asfortranarray(g)
        self._s: piqp.DenseSolver | None = None

    def solve(self, p, c, h_l, h_u, x_l, x_u):
        s = self._s
        if s is None:
            s = piqp.DenseSolver()
            for key, value in self._settings.items():
                setattr(s.settings, key, value)
            if self._g is None:
                s.setup(p, c, None, None, None, None, None, x_l, x_u)
            else:
                s.setup(p, c, None, None, self._g, h_l, h_u, x_l, x_u)
            self._s = s
        elif self._g is None:
            s.update(P=p, c=c, x_l=x_l, x_u=x_u)
        else:
            s.update(P=p, c=c, h_l=h_l, h_u=h_u, x_l=x_l, x_u=x_u)
        status = s.solve()
        res = s.result
        n = int(res.info.iter)
        if status == piqp.PIQP_SOLVED and np.isfinite(res.x).all():
            return res.x, "solved", n
        self._s = None                      # set up afresh next time
        return None, _status_name(status), n

    def reset(self) -> None:
        self._s = None

    @property
    def set_up(self) -> bool:
        """Whether the next solve re-uses a set-up solver (False after a failure or reset)."""
        return self._s is not None

    @property
    def result(self):
        """PIQP's result of the last solve (its multipliers too: the tests check KKT with them)."""
        return self._s.result


class DaqpDense:
    """DAQP's dense active-set solver (stateless between cycles; the bounds of x first, then
    the rows of G, as DAQP takes them)."""

    def __init__(self, cfg: MpcParams, g: np.ndarray | None):
        import daqp  # the optional extra; checked when the config is loaded
        self._daqp = daqp
        self._g = np.zeros((0, 0)) if g is None else np.ascontiguousarray(g)
        self._iter_limit = int(cfg.max_iterations) * 25   # active-set steps, not interior-point ones
        self._tol = float(cfg.eps_abs)

    def solve(self, p, c, h_l, h_u, x_l, x_u):
        n = c.size
        a = self._g if self._g.size else np.zeros((0, n))
        upper = np.concatenate([x_u, h_u]) if self._g.size else np.asarray(x_u, dtype=float)
        lower = np.concatenate([x_l, h_l]) if self._g.size else np.asarray(x_l, dtype=float)
        x, _, flag, info = self._daqp.solve(np.ascontiguousarray(p), np.asarray(c, dtype=float), a, upper, lower,
                                            iter_limit=self._iter_limit)
        n_iter = int(info.get("iterations", 0))
        x = np.asarray(x)
        if flag >= 1 and np.isfinite(x).all():
            return x, "solved", n_iter
        return None, f"daqp_exitflag_{flag}", n_iter

    def reset(self) -> None:
        """Nothing held between solves."""


def make_qp_solver(cfg: MpcParams, g: np.ndarray | None) -> QpSolver:
    """The solver ``cfg.solver`` names, for problems with constraint matrix ``g`` (or none)."""
    name = getattr(cfg, "solver", "piqp")
    if name == "piqp":
        return PiqpDense(cfg, g)
    if name == "daqp":
        return DaqpDense(cfg, g)
    raise ValueError(f"mpc.solver {name!r}: expected one of {', '.join(SOLVERS)}")
