"""The daemon's own cycle, stage by stage (``pathtrackd run --stage-timing``).

The loop and the tracker tell their probe as each stage of a cycle ends (the same names
as ``pathtrackd bench``); :class:`StageTimer` is such a probe on the daemon's clock. It
charges the time since the previous mark to the stage that ended, so the stages of a
cycle add up to its compute time (from the loop's ``start`` to the last stage; the
watchdog and state-file bookkeeping after ``telemetry`` are ``bookkeeping``). Preallocated:
after start-up a mark costs one clock read and one add, no allocation. Off by default:
the loop's probe is then a no-op.
"""

from __future__ import annotations

import time

import numpy as np

STAGES = ("decode", "errors", "estimator", "model_build", "qp_setup_update", "qp_solve", "compensator_limiter",
          "encode", "status", "record", "telemetry", "bookkeeping")
CONTROL_STAGES = ("estimator", "model_build", "qp_setup_update", "qp_solve", "compensator_limiter")


class StageTimer:
    """Per-cycle stage durations (s) of the last ``cycles`` cycles (a ring)."""

    def __init__(self, cycles: int = 6000, clock=time.perf_counter):
        self.clock = clock
        self.times = np.zeros((cycles, len(STAGES)))
        self._index = {name: i for i, name in enumerate(STAGES)}
        self._row = self.times[0]
        self._last = 0.0
        self.cycles = 0                     # cycles started since start-up
        self.unknown: set[str] = set()      # marks of stages not in STAGES (a new stage nobody named here)

    def __call__(self, stage: str) -> None:
        t = self.clock()
        if stage == "start":
            self._row = self.times[self.cycles % self.times.shape[0]]
            self._row.fill(0.0)
            self.cycles += 1
        else:
            i = self._index.get(stage)
            if i is None:
                self.unknown.add(stage)
            else:
                self._row[i] += t - self._last
        self._last = t

    def summary(self) -> dict:
        """p50 / p99 / max (µs) per stage over the cycles in control (the controller ran: every
        control stage was marked), their sum per cycle, and how many cycles that is."""
        k = min(self.cycles, self.times.shape[0])
        rows = self.times[:k]
        control = rows[(rows[:, [self._index[s] for s in CONTROL_STAGES]] > 0).all(axis=1)]
        out = {"cycles_in_control": int(control.shape[0]), "stages_us": {}}
        if control.shape[0] == 0:
            return out
        for name, i in self._index.items():
            p50, p99 = np.percentile(control[:, i], [50, 99]) * 1e6
            out["stages_us"][name] = {"p50": round(float(p50), 1), "p99": round(float(p99), 1),
                                      "max": round(float(control[:, i].max() * 1e6), 1)}
        total = control.sum(axis=1)
        to_encode = control[:, :self._index["encode"] + 1].sum(axis=1)
        out["sum_us"] = {"p50": round(float(np.percentile(total, 50) * 1e6), 1),
                         "p99": round(float(np.percentile(total, 99) * 1e6), 1)}
        out["decode_to_encode_us"] = {"p50": round(float(np.percentile(to_encode, 50) * 1e6), 1),
                                      "p99": round(float(np.percentile(to_encode, 99) * 1e6), 1)}
        if self.unknown:
            out["unknown_stages"] = sorted(self.unknown)
        return out
