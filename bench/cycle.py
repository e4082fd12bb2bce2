"""``pathtrackd bench``: the cycle budget per stage, the QP solvers side by side, horizon
scaling, and the simulator's real-time factor. A benchmark: it prints figures, it
asserts nothing. Ratios matter more than absolute times on a shared machine.

The cycle is the daemon's own ``ControlLoop.cycle``, driven by the virtual vehicle over
an in-process python-can bus: the double lane change on the simulator's plant, its sensor
readings encoded into the five CAN frames by the vehicle side of the codec (not timed);
then, timed by the loop's probe: poll and decode (DBC + E2E) -> errors -> estimator ->
model build -> QP update -> QP solve -> compensator, limiter and gate -> send
STEER_COMMAND -> faults and CONTROLLER_STATUS -> record -> telemetry as JSON. "Decode to encode" is the issue's control
cycle; "whole cycle" adds the mode machine's bookkeeping, the record and the telemetry,
which the bench makes every cycle (the daemon every 10th, after the command).
"""

from __future__ import annotations

import gc
import os
import platform
import time
import tracemalloc
from dataclasses import replace

import can
import numpy as np
import piqp

from pathtrackd.daemon.config import config_from_dict, tracker_params
from pathtrackd.daemon.core.model import ErrorModel, LateralParams
from pathtrackd.daemon.core.mpc import MpcController
from pathtrackd.daemon.core.tracker import controller_model_params
from pathtrackd.daemon.core.params import MpcParams
from pathtrackd.daemon.core.qp import DaqpDense, PiqpDense, piqp_settings
from pathtrackd.daemon.core.types import Bounds
from pathtrackd.daemon.loop import ControlLoop
from pathtrackd.daemon.modes import ACTIVE
from pathtrackd.daemon.realtime import Notifier
from pathtrackd.drivers.can_codec import load_dbc
from pathtrackd.drivers.chassis_can import ChassisCan
from pathtrackd.sim.virtual_vehicle import VirtualVehicle

from pathtrackd.daemon.stages import STAGES     # the daemon's --stage-timing names them the same


def pct(values_s) -> dict:
    a = np.asarray(values_s) * 1e6
    if a.size == 0:
        return {"p50_us": None, "p99_us": None, "p999_us": None, "max_us": None}
    return {"p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99)),
            "p999_us": float(np.percentile(a, 99.9)), "max_us": float(a.max())}


class StageProbe:
    """The probe injected into the tracker: forwards each stage's end to ``to`` while a
    timed run sets it, and costs one attribute test otherwise."""

    def __init__(self):
        self.to = None

    def __call__(self, stage: str) -> None:
        if self.to is not None:
            self.to(stage)


class PathFeed:
    """The planner's side of the loop in-process: the scenario's path, handed to the loop as
    Zenoh would every ``every_s`` (s of the loop's clock), and telemetry counted, not sent.
    The bench times the loop, not the network."""

    def __init__(self, path, every_s: float = 1.0):
        self.path, self.every_s = path, every_s
        self.seq = 0
        self.now = 0.0
        self._due = -1.0
        self.telemetry_bytes = 0

    def take_path(self):
        if self.now < self._due:
            return None
        self._due = self.now + self.every_s
        self.seq += 1
        return self.seq, self.path, self.now

    def rejected_counts(self) -> dict[str, int]:
        return {}

    def publish_telemetry(self, payload: bytes) -> None:
        self.telemetry_bytes += len(payload)


class CycleBench:
    """The DLC closed loop through the daemon's own ``ControlLoop.cycle``, every stage timed.

    The virtual vehicle (the simulator's plant behind the vehicle side of the codec) sends
    the five input frames on an in-process python-can bus and reads the command back
    (untimed); the loop polls, decodes, runs the tracker, sends, records and makes
    telemetry exactly as on the vehicle, with telemetry every cycle."""

    def __init__(self, telemetry_every_n_cycles: int = 1, recorder_dir: str | None = None):
        """``recorder_dir``: record to MCAP there (the record extra), as ``run --record``."""
        self.cfg = config_from_dict({"daemon": {"rt_priority": 0, "lock_memory": False},
                                     "zenoh": {"telemetry_every_n_cycles": telemetry_every_n_cycles}}, environ={})
        recorder = None
        if recorder_dir is not None:
            from pathtrackd.daemon.daemon import make_recorder
            recorder = make_recorder(self.cfg, recorder_dir)
        db = load_dbc()
        channel = f"bench-{os.getpid()}-{id(self)}"
        self._bus = can.Bus(interface="virtual", channel=channel)
        self._vehicle_bus = can.Bus(interface="virtual", channel=channel)
        self.probe = StageProbe()
        self.vehicle = VirtualVehicle(self.cfg, self._vehicle_bus, "dlc", db=db)   # the scenario's load and friction
        self.scenario = self.vehicle.scenario
        self._can = ChassisCan(self._bus, db, self.cfg.can.input_timeout_s)
        self._recorder = recorder
        self.now = 0.0
        self._start_drive()
        self.qps: list[tuple] = []
        self.states: list[tuple] = []

    def _start_drive(self) -> None:
        """A new loop (tracker, modes) on the same bus, the vehicle at the start of the lane change."""
        self.vehicle.reset("dlc")
        self.feed = PathFeed(self.scenario.path)
        self.feed.now = self.now
        self.loop = ControlLoop(self.cfg, self._can, self.feed, Notifier(""), probe=self.probe, recorder=self._recorder)

    def _step(self) -> None:
        """The vehicle's half period: it reads the last command, steps and sends its frames."""
        self.vehicle.step(self.now)
        self.now += 0.5 * self.loop.period
        self.feed.now = self.now

    def engage(self, max_cycles: int = 500) -> None:
        """Untimed cycles until the loop is in control (the mode machine's own way there)."""
        for _ in range(max_cycles):
            if self.loop.modes.mode == ACTIVE:
                return
            self._step()
            self.loop.cycle(self.now)
            self.now += 0.5 * self.loop.period
        raise RuntimeError(f"bench: the loop did not engage ({self.loop.modes.mode}, {self.loop.modes.reason})")

    def run(self, cycles: int, capture: bool = True, trace_alloc: bool = False, paced: str | None = None) -> dict:
        """``paced``: one cycle per 10 ms of wall time, as the daemon runs (what a recorder's
        writer process sees), the wait a sleep (``"sleep"``: the vCPU may halt and its caches
        cool, as in the daemon) or a spin (``"spin"``: the vCPU never halts, the cost of the
        code alone); None: back to back."""
        if paced not in (None, "sleep", "spin"):
            raise ValueError(f"paced must be None, 'sleep' or 'spin', not {paced!r}")
        self.engage()
        loop, tracker = self.loop, self.loop.tracker
        times = np.zeros((cycles, len(STAGES)))
        total = np.zeros(cycles)
        to_encode = np.zeros(cycles)
        alloc = []
        idx = {name: i for i, name in enumerate(STAGES)}
        row = [None]
        last = [0.0]
        encoded = [0.0]

        def mark(name):
            t = time.perf_counter()
            if name == "start":                # the loop's cycle begins (the bench's t0 is just before)
                last[0] = t
                return
            row[0][idx[name]] += t - last[0]
            last[0] = t
            if name == "encode":
                encoded[0] = t
        self.probe.to = mark
        gc_pauses = []
        gc_start = [0.0]

        def on_gc(phase, info):
            if phase == "start":
                gc_start[0] = time.perf_counter()
            else:
                gc_pauses.append(time.perf_counter() - gc_start[0])
        gc.callbacks.append(on_gc)
        try:
            for k in range(cycles):
                if self.vehicle.t >= self.scenario.duration_s:      # the end of the lane change: again (untimed)
                    self.probe.to = None
                    self._start_drive()
                    self.engage()
                    loop, tracker = self.loop, self.loop.tracker
                    self.probe.to = mark
                self._step()
                row[0] = times[k]
                if trace_alloc:
                    tracemalloc.reset_peak()
                    base = tracemalloc.get_traced_memory()[0]
                t0 = last[0] = time.perf_counter()
                loop.cycle(self.now)
                total[k] = time.perf_counter() - t0
                to_encode[k] = encoded[0] - t0
                self.now += 0.5 * loop.period
                if trace_alloc:
                    alloc.append(tracemalloc.get_traced_memory()[1] - base)
                if capture and loop.diag is not None:
                    c, diag = tracker.controller, loop.diag
                    self.qps.append((c.hessian.copy(), c.gradient.copy(), c.h_l.copy(), c.h_u.copy(), c.x_l.copy(),
                                     c.x_u.copy(), c.last_du.copy()))
                    self.states.append((tracker.controller_state, diag.mass_used, max(diag.speed, 1.0),
                                        loop.errors.station_m, diag.front_wheel_angle_limit))
                if paced == "sleep":
                    time.sleep(max(0.0, t0 + 0.01 - time.perf_counter()))
                elif paced == "spin":
                    while time.perf_counter() < t0 + 0.01:
                        pass
        finally:
            gc.callbacks.remove(on_gc)
            self.probe.to = None
        if loop.modes.mode != ACTIVE:
            raise RuntimeError(f"bench: the loop left control ({loop.modes.mode}, {loop.modes.reason})")
        return {"times": times, "total": total, "to_encode": to_encode, "alloc": alloc, "gc_pauses": gc_pauses}

    def close(self):
        self.loop.can.close()
        self._vehicle_bus.shutdown()


# ---------------------------------------------------------------------- solvers
def _triu_pattern(n):
    from scipy import sparse
    rows, cols = np.triu_indices(n)
    pattern = sparse.csc_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    pattern.sort_indices()
    # data order of the CSC matrix, as (row, col) index arrays into the dense matrix
    r, c = pattern.nonzero()
    order = np.lexsort((r, c))
    return pattern, r[order], c[order]


def _piqp_step(solver, cls, settings: dict, p, c, g, h_l, h_u, x_l, x_u):
    """Set up a PIQP ``cls`` solver with ``settings`` (first call, ``solver`` None) or update
    it, then solve; returns ``(solver, solved)``."""
    if solver is None:
        solver = cls()
        for key, value in settings.items():
            setattr(solver.settings, key, value)
        solver.setup(p, c, None, None, g, h_l, h_u, x_l, x_u)
    else:
        solver.update(P=p, c=c, h_l=h_l, h_u=h_u, x_l=x_l, x_u=x_u)
    return solver, solver.solve() == piqp.PIQP_SOLVED


class PiqpSparseQp:
    """The full QP on ``piqp.SparseSolver`` (upper triangle of P in CSC), behind the core's
    :class:`~pathtrackd.daemon.core.qp.QpSolver` seam: set up once, ``update`` + ``solve``."""

    def __init__(self, cfg: MpcParams, g: np.ndarray):
        from scipy import sparse
        self._settings = piqp_settings(cfg)
        self._pattern, self._rows, self._cols = _triu_pattern(g.shape[0])
        self._g = sparse.csc_matrix(g)
        self._s = None

    def solve(self, p, c, h_l, h_u, x_l, x_u):
        pm = self._pattern.copy()
        pm.data = p[self._rows, self._cols]
        self._s, ok = _piqp_step(self._s, piqp.SparseSolver, self._settings, pm, c, self._g, h_l, h_u, x_l, x_u)
        r = self._s.result
        return (r.x, "solved", int(r.info.iter)) if ok else (None, str(r.info.status), int(r.info.iter))

    def reset(self) -> None:
        self._s = None


class OsqpWarmQp:
    """OSQP (ADMM), warm-started across solves as Autoware runs it, behind the QpSolver seam;
    the bounds of x as extra rows of A (OSQP has no box), tolerances 1e-6."""

    def __init__(self, g: np.ndarray):
        from scipy import sparse
        n = g.shape[0]
        self._pattern, self._rows, self._cols = _triu_pattern(n)
        self._a = sparse.vstack([sparse.csc_matrix(g), sparse.eye(n)]).tocsc()
        self._s = None

    def solve(self, p, c, h_l, h_u, x_l, x_u):
        import osqp
        lo, hi = np.concatenate([h_l, x_l]), np.concatenate([h_u, x_u])
        px = p[self._rows, self._cols]
        if self._s is None:
            self._s = osqp.OSQP()
            pm = self._pattern.copy()
            pm.data = px
            self._s.setup(pm, c, self._a, lo, hi, eps_abs=1e-6, eps_rel=1e-6, warm_starting=True, polishing=False,
                          verbose=False, max_iter=10000)
        else:
            self._s.update(Px=px, q=c, l=lo, u=hi)
        out = self._s.solve()
        ok = out.info.status in ("solved", "solved inaccurate")
        return (out.x, "solved", int(out.info.iter)) if ok else (None, str(out.info.status), int(out.info.iter))

    def reset(self) -> None:
        self._s = None


class ClarabelQp:
    """Clarabel (interior point, conic), set up anew each solve (it has no data update for
    P), behind the QpSolver seam; the two-sided rows as two one-sided cones."""

    def __init__(self, g: np.ndarray):
        import clarabel
        from scipy import sparse
        n = g.shape[0]
        gc = sparse.csc_matrix(g)
        self._pattern, self._rows, self._cols = _triu_pattern(n)
        self._a = sparse.vstack([gc, -gc, sparse.eye(n), -sparse.eye(n)]).tocsc()
        self._cones = [clarabel.NonnegativeConeT(4 * n)]
        self._settings = clarabel.DefaultSettings()
        self._settings.verbose = False

    def solve(self, p, c, h_l, h_u, x_l, x_u):
        import clarabel
        pm = self._pattern.copy()
        pm.data = p[self._rows, self._cols]
        b = np.concatenate([h_u, -h_l, x_u, -x_l])
        sol = clarabel.DefaultSolver(pm, c, self._a, b, self._cones, self._settings).solve()
        ok = str(sol.status) == "Solved"
        return (np.asarray(sol.x), "solved", int(sol.iterations)) if ok else (None, str(sol.status), int(sol.iterations))

    def reset(self) -> None:
        """Nothing held between solves."""


def compare_solvers(qps, mpc_cfg: MpcParams) -> dict:
    """Solve the same captured QPs with the production path (staged, PIQP dense), then every
    peer on the full QP through the same :class:`~pathtrackd.daemon.core.qp.QpSolver` seam:
    PIQP dense (the core's ``PiqpDense``) and sparse, OSQP (warm), DAQP (the core's
    ``DaqpDense``), Clarabel; differences are from the production answers."""
    n = qps[0][0].shape[0]
    g_dense = np.asfortranarray(np.tril(np.ones((n, n))))
    results = {}
    ref = [q[6] for q in qps]

    def record(name, fn, setup=None):
        state = setup() if setup else None
        ts, diffs, fails = [], [], 0
        for i, q in enumerate(qps):
            t0 = time.perf_counter()
            x = fn(state, q)
            ts.append(time.perf_counter() - t0)
            if x is None:
                fails += 1
            else:
                diffs.append(float(np.abs(x - ref[i]).max()))
        p = pct(ts)
        results[name] = {"p50_us": p["p50_us"], "p99_us": p["p99_us"],
                         "max_abs_diff": max(diffs) if diffs else None, "failures": fails}

    # the production path: MpcController.solve_qp (unconstrained, rate bounds, full; PIQP dense)
    def staged(ctrl, q):
        h, g, hl, hu, xl, xu, _ = q
        ctrl.hessian[:], ctrl.gradient[:], ctrl.h_l[:], ctrl.h_u[:], ctrl.x_l[:], ctrl.x_u[:] = h, g, hl, hu, xl, xu
        res = ctrl.solve_qp()
        return ctrl.last_du.copy() if res.ok else None
    record("piqp_staged", staged, lambda: MpcController(mpc_cfg))
    try:
        import daqp  # noqa: F401  (present: the production option mpc.solver = "daqp" is timed too)
        record("daqp_staged", staged, lambda: MpcController(replace(mpc_cfg, solver="daqp")))
    except ImportError:
        pass

    def full(solver, q):                                  # one QpSolver on the full QP
        h, g, hl, hu, xl, xu, _ = q
        x, _, _ = solver.solve(np.asfortranarray(h), g, hl, hu, xl, xu)
        return None if x is None else np.array(x)

    peers = [("piqp_dense", lambda: PiqpDense(mpc_cfg, g_dense)), ("piqp_sparse", lambda: PiqpSparseQp(mpc_cfg, g_dense)),
             ("osqp_warm", lambda: OsqpWarmQp(g_dense)), ("daqp", lambda: DaqpDense(mpc_cfg, g_dense)),
             ("clarabel", lambda: ClarabelQp(g_dense))]
    for name, make in peers:
        try:
            solver = make()
            if name == "osqp_warm":
                import osqp  # noqa: F401  (the bench extra)
        except ImportError:                               # a peer of the bench extra is missing
            continue
        record(name, full, lambda solver=solver: solver)
    return results


def horizon_scaling(bench: CycleBench, horizons=(10, 20, 40, 80, 160), samples: int = 100) -> dict:
    """Build + solve time vs horizon, PIQP dense vs sparse, on states recorded along the DLC."""
    from scipy import sparse
    cfg = bench.cfg
    core = tracker_params(cfg)
    params = controller_model_params(core.mpc, LateralParams.from_vehicle(core.vehicle))
    path = bench.scenario.path
    picks = bench.states[:: max(1, len(bench.states) // samples)][:samples]
    du_max = cfg.steering.max_steering_wheel_rate_radps / cfg.vehicle.steering_ratio * cfg.control.period_s
    out = {}
    for n in horizons:
        mcfg = replace(tracker_params(cfg).mpc, prediction_horizon=n, control_horizon=n)
        ctrl = MpcController(mcfg)
        model = ErrorModel(params, cfg.control.period_s)
        pattern, pr, pc = _triu_pattern(n)
        g_dense = np.asfortranarray(np.tril(np.ones((n, n))))
        g_csc = sparse.csc_matrix(g_dense)
        dense = sparse_s = None
        settings = {"max_iter": 200, "preconditioner_iter": mcfg.preconditioner_iter,
                    "preconditioner_reuse_on_update": mcfg.preconditioner_reuse}
        t_build, t_dense, t_sparse = [], [], []
        for xi, mass, speed, station, bound in picks:
            kappa = path.curvature_at(station + speed * cfg.control.period_s * np.arange(n + 1))
            t0 = time.perf_counter()
            model.build(mass, speed)
            ctrl.build_qp(xi, model, kappa, Bounds(-bound, bound, du_max))
            t_build.append(time.perf_counter() - t0)
            args = (ctrl.h_l, ctrl.h_u, ctrl.x_l, ctrl.x_u)
            t0 = time.perf_counter()
            dense, _ = _piqp_step(dense, piqp.DenseSolver, settings, ctrl.hessian, ctrl.gradient, g_dense, *args)
            t_dense.append(time.perf_counter() - t0)
            p = pattern.copy()
            p.data = ctrl.hessian[pr, pc]
            t0 = time.perf_counter()
            sparse_s, _ = _piqp_step(sparse_s, piqp.SparseSolver, settings, p, ctrl.gradient, g_csc, *args)
            t_sparse.append(time.perf_counter() - t0)
        out[str(n)] = {"build_p50_us": pct(t_build)["p50_us"], "piqp_dense_p50_us": pct(t_dense)["p50_us"],
                       "piqp_sparse_p50_us": pct(t_sparse)["p50_us"]}
    return out


def path_stall(points=(3000, 20000), messages: int = 5) -> dict:
    """Longest pause of a 1 ms ticker on the main thread while paths are validated elsewhere.

    ``thread``: ``parse_path`` on another thread of this interpreter (as Zenoh's thread
    would); ``process``: :class:`PathWorker`, the daemon's default. Milliseconds, with the
    daemon's 0.5 ms switch interval and, as in the daemon, the cyclic gc off (otherwise a
    collection of the bench's own heap of captured QPs lands in the figure) and the child
    up before the first path (it starts with the daemon; its imports are not timed).
    """
    import sys
    import threading

    from pathtrackd.daemon.realtime import share_gil_finely

    from pathtrackd.drivers.path_message import parse_path, path_to_message
    from pathtrackd.drivers.path_worker import PathWorker

    out = {}
    interval = sys.getswitchinterval()
    share_gil_finely()
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    for n in points:
        msg = path_to_message(np.arange(n) * 0.5, np.zeros(n), 1, 0.0, 10.0)
        for mode in ("thread", "process"):
            done = threading.Event()
            answers = []
            worker = PathWorker(len(msg) + 1, 1.0, lambda a, t: answers.append(a)) if mode == "process" else None
            if worker is not None:             # as in the daemon: the child is up before paths arrive
                worker.submit(path_to_message(np.arange(10) * 0.5, np.zeros(10), 0, 0.0, 10.0), 0.0)
                while not answers:
                    time.sleep(0.01)
                answers.clear()

            def feed():
                for _ in range(messages):
                    if worker is not None:
                        worker.submit(msg, 0.0)
                    else:
                        answers.append(parse_path(msg, len(msg) + 1, 1.0))
                while len(answers) < messages:
                    time.sleep(0.001)
                done.set()

            time.sleep(0.2)
            feeder = threading.Thread(target=feed)
            worst, last = 0.0, time.perf_counter()
            feeder.start()
            while not done.is_set():
                time.sleep(0.001)
                now = time.perf_counter()
                worst, last = max(worst, now - last), now
            feeder.join()
            if worker is not None:
                worker.close()
            out[f"{mode}_{n}"] = {"max_stall_ms": 1e3 * worst, "points": n, "mode": mode, "messages": messages}
    sys.setswitchinterval(interval)
    if gc_was_enabled:
        gc.enable()
    return out


def sim_speed() -> dict:
    from pathtrackd.sim.runner import CONTROLLERS, RunOptions, run
    out = {}
    for c in CONTROLLERS:
        m = run(RunOptions("dlc", controller=c)).metrics
        out[c] = {"real_time_factor": m["sim_time_s"] / m["wall_time_s"], "wall_time_s": m["wall_time_s"]}
    return out


def machine() -> dict:
    cpu = ""
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((l.split(":", 1)[1].strip() for l in fh if l.startswith("model name")), "")
    except OSError:
        pass
    return {"cpu": cpu, "cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
            "piqp": getattr(piqp, "__version__", "?"), "platform": platform.platform()}


def recording_cost(cycles: int) -> dict:
    """The same cycles at the daemon's 100 Hz with an MCAP recorder attached (the record
    extra) and without, so the difference is the recording's: its stage (the loop thread's
    calls) and the whole cycle. Paced by a sleep as the daemon is (``with``, ``without``)
    and, the figure of merit for the code's own cost, by a spin-wait (``with_spin``: the vCPU
    never halts between cycles, so no cooled caches)."""
    import tempfile
    from pathtrackd.drivers.recorder import RecorderUnavailable
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, records, paced in (("without", False, "sleep"), ("with", True, "sleep"), ("with_spin", True, "spin")):
            try:                                   # telemetry every 10th cycle, as the daemon makes it
                bench = CycleBench(10, tmp if records else None)
            except RecorderUnavailable:
                return {}
            try:
                bench.run(50, capture=False)
                res = bench.run(cycles, capture=False, paced=paced)
                out[label] = {"paced": paced, "cycle": pct(res["total"]), "decode_to_encode": pct(res["to_encode"]),
                              "record_stage": pct(res["times"][:, STAGES.index("record")])}
                if bench.loop.recorder is not None:
                    bench.loop.recorder.close()
                    out[label]["records"] = bench.loop.recorder.written
                    out[label]["dropped"] = bench.loop.recorder.dropped
            finally:
                bench.close()
    return out


def codec_cost(samples: int = 2000) -> dict:
    """Per frame, µs p50 / p99: cantools' decode and encode of each of our frames against the
    codec compiled once from the same DBC (``drivers.can_codec.CompiledLayout``, the one the
    daemon uses), on the same bytes and values (issue 23, item 1)."""
    from pathtrackd.drivers.can_codec import INPUT_FRAMES, OUTPUT_FRAMES, compile_layout, load_dbc
    db = load_dbc()
    rng = np.random.default_rng(0)
    out = {}
    for name in INPUT_FRAMES + OUTPUT_FRAMES:
        m = db.get_message_by_name(name)
        layout = compile_layout(m)
        frames = [bytes(rng.integers(0, 256, m.length, dtype=np.uint8)) for _ in range(64)]
        values = [m.decode(d, decode_choices=False, scaling=True) for d in frames]
        values = [v for v in values if all(s.minimum is None or s.minimum <= v[s.name] <= s.maximum
                                           for s in m.signals)] or [m.decode(bytes(m.length), decode_choices=False)]
        row = {}
        for label, fn, items in (("decode_cantools", lambda d: m.decode(d, decode_choices=False, scaling=True), frames),
                                 ("decode_compiled", layout.decode, frames),
                                 ("encode_cantools", lambda v: m.encode(v, scaling=True, strict=True), values),
                                 ("encode_compiled", layout.encode, values)):
            t = np.empty(samples)
            for i in range(samples):
                item = items[i % len(items)]
                t0 = time.perf_counter()
                fn(item)
                t[i] = time.perf_counter() - t0
            row[label] = pct(t)
        out[name] = row
    return out


def run_bench(cycles: int = 2500, with_sim: bool = True, with_scaling: bool = True) -> dict:
    bench = CycleBench()
    try:
        bench.run(50, capture=False)                             # first setup, caches
        res = bench.run(cycles)
        tracemalloc.start()
        allocs = bench.run(min(300, cycles), capture=False, trace_alloc=True)["alloc"]
        tracemalloc.stop()
        out = {
            "cycle": pct(res["total"]),
            "decode_to_encode": pct(res["to_encode"]),
            "stages": {name: pct(res["times"][:, i]) for i, name in enumerate(STAGES)},
            "allocations": {"peak_bytes_per_cycle_p50": float(np.median(allocs)),
                            "peak_bytes_per_cycle_max": float(np.max(allocs))},
            "gc": {"collections": len(res["gc_pauses"]),
                   "max_pause_us": float(max(res["gc_pauses"]) * 1e6) if res["gc_pauses"] else 0.0},
            "cycles": cycles,
            "solvers": compare_solvers(bench.qps, tracker_params(bench.cfg).mpc),
        }
        out["codec"] = codec_cost()
        out["recording"] = recording_cost(min(cycles, 1000))
        if with_scaling:
            out["horizon_scaling"] = horizon_scaling(bench)
        out["path_stall"] = path_stall()
        if with_sim:
            out["sim_speed"] = sim_speed()
        out["machine"] = machine()
        return out
    finally:
        bench.close()


def format_report(r: dict) -> str:
    lines = [f"pathtrackd bench: {r['cycles']} cycles of the double lane change (50 km/h, 1000 kg, mu 0.5)", "",
             f"{'stage':<22s}{'p50 us':>10s}{'p99 us':>10s}{'p99.9 us':>10s}{'max us':>10s}"]
    for name, p in list(r["stages"].items()) + [("decode to encode", r["decode_to_encode"]),
                                                 ("whole cycle", r["cycle"])]:
        lines.append(f"{name:<22s}{p['p50_us']:>10.1f}{p['p99_us']:>10.1f}{p['p999_us']:>10.1f}{p['max_us']:>10.1f}")
    a, g = r["allocations"], r["gc"]
    lines += ["", f"allocations: peak {a['peak_bytes_per_cycle_p50'] / 1024:.1f} KiB per cycle (p50), "
                  f"{a['peak_bytes_per_cycle_max'] / 1024:.1f} KiB max; gc: {g['collections']} collections, "
                  f"max pause {g['max_pause_us']:.0f} us (interpreter default; the daemon freezes gc)", "",
              f"{'solver (same QPs)':<22s}{'p50 us':>10s}{'p99 us':>10s}{'max|dx|':>12s}{'p50 vs':>10s}{'p99 vs':>10s}",
              f"{'':<22s}{'':>10s}{'':>10s}{'from staged':>12s}{'staged':>10s}{'staged':>10s}"]
    base = r["solvers"]["piqp_staged"]
    for name, s in r["solvers"].items():
        diff = f"{s['max_abs_diff']:.1e}" if s["max_abs_diff"] is not None else "-"
        lines.append(f"{name:<22s}{s['p50_us']:>10.1f}{s['p99_us']:>10.1f}{diff:>12s}"
                     f"{s['p50_us'] / base['p50_us']:>9.2f}x{s['p99_us'] / base['p99_us']:>9.2f}x"
                     + (f"  ({s['failures']} failed)" if s["failures"] else ""))
    if r.get("codec"):
        lines += ["", f"{'frame (per frame)':<22s}{'decode us p50/p99':>22s}{'compiled':>16s}"
                      f"{'encode us p50/p99':>22s}{'compiled':>16s}"]
        for name, c in r["codec"].items():
            cell = lambda k: f"{c[k]['p50_us']:.1f} / {c[k]['p99_us']:.1f}"
            lines.append(f"{name:<22s}{cell('decode_cantools'):>22s}{cell('decode_compiled'):>16s}"
                         f"{cell('encode_cantools'):>22s}{cell('encode_compiled'):>16s}")
    if r.get("recording"):
        w, wo, ws = r["recording"]["with"], r["recording"]["without"], r["recording"]["with_spin"]
        lines += ["", f"recording (MCAP, the loop's own calls, at 100 Hz): record stage (after the send), spin-paced "
                      f"p50 {ws['record_stage']['p50_us']:.1f} us, p99 {ws['record_stage']['p99_us']:.1f} us; "
                      f"sleep-paced p50 {w['record_stage']['p50_us']:.1f} us, p99 {w['record_stage']['p99_us']:.1f} us; decode to "
                      f"encode p99 {w['decode_to_encode']['p99_us']:.0f} us with, {wo['decode_to_encode']['p99_us']:.0f} "
                      f"us without; whole cycle p99 {w['cycle']['p99_us']:.0f} us with, {wo['cycle']['p99_us']:.0f} us "
                      f"without ({w.get('records', 0)} records, {w.get('dropped', 0)} dropped)"]
    if "horizon_scaling" in r:
        lines += ["", f"{'horizon N_p = N_c':<22s}{'build us':>10s}{'dense us':>10s}{'sparse us':>10s}"]
        for n, h in r["horizon_scaling"].items():
            lines.append(f"{n:<22s}{h['build_p50_us']:>10.1f}{h['piqp_dense_p50_us']:>10.1f}{h['piqp_sparse_p50_us']:>10.1f}")
    if "path_stall" in r:
        lines += ["", "longest pause of a 1 ms ticker on the main thread while paths are validated: " + ", ".join(
            f"{v['messages']} x {v['points']} points on a {v['mode']} {v['max_stall_ms']:.1f} ms"
            for v in r["path_stall"].values())]
    if "sim_speed" in r:
        lines += ["", "simulator, pathtrackd sim dlc: " + ", ".join(
            f"{c} {s['real_time_factor']:.1f}x real time" for c, s in r["sim_speed"].items())]
    m = r["machine"]
    lines += ["", f"machine: {m['cpu']} ({m['cpus']} cpus), Python {m['python']}, numpy {m['numpy']}, piqp {m['piqp']}"]
    return "\n".join(lines) + "\n"
