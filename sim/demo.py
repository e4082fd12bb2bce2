"""``pathtrackd demo``: the daemon, the virtual vehicle and a path publisher, on embedded defaults.

One process, no hardware: python-can's in-process ``virtual`` bus carries the real
frames (DBC + E2E) between the vehicle thread and the control loop, and the path
travels over a real Zenoh session on loopback. Two episodes: the ISO double lane
change at 50 km/h with 1000 kg payload on a wet road, then the roundabout at 20 km/h.
Between them the vehicle drops AutonomyEnabled (the daemon hands back), is placed at
the roundabout's entry, and a new path is published.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import threading
import time

import can
import zenoh

from pathtrackd.drivers.can_codec import load_dbc
from pathtrackd.drivers.chassis_can import ChassisCan
from pathtrackd.sim.path_publisher import PathPublisher
from pathtrackd.sim.virtual_vehicle import VirtualVehicle
from pathtrackd.drivers.zenoh_link import ZenohLink, zenoh_config

from pathtrackd.daemon.config import config_from_dict, plausibility_params
from pathtrackd.daemon.loop import ControlLoop
from pathtrackd.daemon.realtime import Notifier, apply_realtime
from pathtrackd.daemon.warmup import warm_up

EPISODES = ("dlc", "roundabout")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demo_config():
    port = _free_port()
    return config_from_dict({
        "can": {"interface": "virtual", "channel": f"pathtrackd-demo-{os.getpid()}"},
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False},
        "daemon": {"rt_priority": 0, "lock_memory": False},
    }, environ={})


class VehicleThread(threading.Thread):
    """Runs the virtual vehicle at 100 Hz and sequences the episodes."""

    def __init__(self, vehicle: VirtualVehicle, publisher: PathPublisher):
        super().__init__(name="virtual-vehicle", daemon=True)
        self.vehicle, self.publisher = vehicle, publisher
        self.results: list[dict] = []
        self.traces: list[dict] = []
        self.episode = EPISODES[0]
        self.done = threading.Event()
        self.stop = threading.Event()

    def _drive(self, seconds: float) -> None:
        v = self.vehicle
        period = v.plant.period_s
        next_t = time.monotonic()
        end = v.t + seconds
        while v.t < end and not self.stop.is_set():
            v.step(time.monotonic())
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))

    def run(self) -> None:
        v = self.vehicle
        for i, name in enumerate(EPISODES):
            self.episode = name
            if i:
                v.autonomy = False                       # hand back, move to the next start
                self._drive(0.5)
                v.reset(name, seed=i)
                sc = v.scenario
                self.publisher.set_path(sc.path.x, sc.path.y, sc.profile.target_mps)
                v.autonomy = True
            self._drive(v.scenario.duration_s)
            self.results.append(v.summary())
            self.traces.append({"path": (v.scenario.path.x, v.scenario.path.y), "xy": list(v.xy),
                                "e_d": list(v.errors)})
        self.done.set()


def _progress(loop: ControlLoop, vt: VehicleThread, quiet: bool) -> None:
    while not vt.done.wait(0.5):
        if quiet:
            continue
        d = loop.diag
        st = loop.can.state()
        e = vt.vehicle.errors[-1] if vt.vehicle.errors else 0.0
        print(f"  {vt.episode:<10s} t={vt.vehicle.t:5.1f}s  mode={loop.modes.mode:<8s} "
              f"speed={(st.speed_mps * 3.6 if st else 0):5.1f} km/h  lateral error={e:+.3f} m  "
              f"mass={loop.tracker.estimator.mass_kg:6.0f} kg  qp={d.qp_status if d else 'idle'}", flush=True)
    loop.stop_requested = True


def run_demo(plot_path: str | None = "out/demo.png", quiet: bool = False, record_dir: str | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="pathtrackd %(levelname)s %(message)s")
    cfg = demo_config()
    db = load_dbc()
    daemon_bus = can.Bus(interface="virtual", channel=cfg.can.channel)
    vehicle_bus = can.Bus(interface="virtual", channel=cfg.can.channel)
    daemon_session = zenoh.open(zenoh_config("peer", [], cfg.zenoh.listen, False))
    # the planner listens on loopback too: a view that connects to the daemon learns of it
    # (gossip) and takes the path from it. With Zenoh's default listener only, a view in a
    # network namespace with loopback alone never got /path (it found no way to the planner)
    planner_session = zenoh.open(zenoh_config("peer", cfg.zenoh.listen, ["tcp/127.0.0.1:0"], False))
    can_link = ChassisCan(daemon_bus, db, cfg.can.input_timeout_s, plausibility=plausibility_params(cfg))
    link = ZenohLink(daemon_session, cfg.namespace, cfg.zenoh.path_max_bytes, cfg.path.curvature_smoothing_m,
                     path_parser=cfg.zenoh.path_parser)
    recorder = None
    if record_dir:
        from pathtrackd.daemon.daemon import make_recorder
        recorder = make_recorder(cfg, record_dir)
    loop = ControlLoop(cfg, can_link, link, Notifier(""), recorder=recorder)
    warm_up(loop)
    vehicle = VirtualVehicle(cfg, vehicle_bus, EPISODES[0], db=db)
    sc = vehicle.scenario
    publisher = PathPublisher(planner_session, cfg.namespace, sc.path.x, sc.path.y, 10.0, sc.profile.target_mps)
    pub_thread = threading.Thread(target=publisher.run, name="path-publisher", daemon=True)
    vt = VehicleThread(vehicle, publisher)
    # as the daemon does at start (daemon/daemon.py): the GIL handed over within 0.5 ms, and
    # gc frozen after start-up and collected in the loop's slack (unfrozen, the loop's full
    # collection every 10 s scanned all of the demo's start-up, ~50 ms: 20 deadline misses)
    apply_realtime(cfg.daemon.rt_priority, cfg.daemon.cpu_affinity, cfg.daemon.lock_memory)
    print(f"pathtrackd demo: virtual CAN '{cfg.can.channel}', Zenoh {cfg.zenoh.listen[0]}, "
          f"namespace {cfg.namespace}; episodes: {', '.join(EPISODES)}", flush=True)
    print(f"watch it live (the view extra): pathtrackd view --connect {cfg.zenoh.listen[0]} "
          f"--namespace {cfg.namespace}", flush=True)
    pub_thread.start()
    time.sleep(0.3)
    vt.start()
    threading.Thread(target=_progress, args=(loop, vt, quiet), daemon=True).start()
    try:
        loop.run()
    except KeyboardInterrupt:
        vt.stop.set()
    except Exception:                    # the loop failed: say so and close everything, never a hang
        logging.getLogger("pathtrackd").exception("demo: the control loop failed")
        vt.stop.set()
        for close in (loop.shutdown, publisher.close, link.close, planner_session.close, can_link.close,
                      vehicle_bus.shutdown):
            try:
                close()
            except Exception:
                pass
        return 1
    loop.shutdown()
    publisher.close()
    vt.stop.set()
    vt.join(timeout=2.0)
    stats = loop.stats.summary()
    print("\nsummary")
    for r in vt.results:
        print(f"  {r['scenario']:<10s} max lateral error {r['max_lateral_error_m']:.3f} m, rms "
              f"{r['rms_lateral_error_m']:.3f} m, max heading error {r['max_heading_error_rad']:.3f} rad, "
              f"in control {r['in_control_cycles'] / 100:.1f} s")
    print("  (the errors are the truth's, scored over each scenario's stretch of road, sim/scenarios.py "
          "metric_from_m..metric_to_m; the figure draws the whole drive, the run-up included)")
    print(f"  mass estimate {loop.tracker.estimator.mass_kg:.0f} kg (true {vehicle.params.mass_kg:.0f} kg)")
    print(f"  modes: {' -> '.join(['INIT'] + [m for _, m, _ in loop.mode_log])}")
    print(f"  loop: {stats.get('cycles', 0)} cycles, compute p50 {stats.get('compute_p50_ms', 0):.2f} ms, "
          f"p99 {stats.get('compute_p99_ms', 0):.2f} ms, max {stats.get('compute_max_ms', 0):.2f} ms, "
          f"lateness p99 {stats.get('lateness_p99_ms', 0):.2f} ms, deadline misses {loop.deadline_misses}")
    print(f"  cycle starts: {loop.starts_on_inputs} as the input frames came in, {loop.starts_on_timer} on the timer's "
          f"fallback; INS frame age at the start p50 {stats.get('ins_age_p50_ms', 0):.2f} ms, "
          f"p99 {stats.get('ins_age_p99_ms', 0):.2f} ms")
    rejected = can_link.rejected_counts()
    print(f"  frames rejected {rejected or 0}, paths rejected {link.rejected_counts() or 0}")
    if rejected.get("implausible") and len(EPISODES) > 1:
        print(f"  (implausible: between the episodes the vehicle is moved to the next start, so its INS "
              f"position jumps; the daemon refuses that as it would on a real vehicle, and takes the new "
              f"position after plausibility.reanchor_s = {cfg.plausibility.reanchor_s:g} s; meanwhile the cycles "
              f"start on the timer's fallback and the last good INS frame ages, which is the p99 above)")
    if plot_path and vt.traces:
        try:
            _plot(plot_path, vt)
            print(f"  figure: {plot_path}")
        except ImportError:
            print("  (no figure: matplotlib not installed; pip install -e '.[sim]')")
    if recorder is not None:
        recorder.close()
        print(f"  recording: {', '.join(str(f) for f in recorder.files)} ({recorder.written} records, "
              f"{recorder.dropped} dropped, {recorder.errors} lost to write errors); "
              f"replay it: pathtrackd replay {recorder.files[-1] if recorder.files else 'FILE.mcap'}")
    link.close()
    planner_session.close()
    can_link.close()
    vehicle_bus.shutdown()
    ok = len(vt.results) == len(EPISODES) and all(r["in_control_cycles"] > 0 for r in vt.results)
    return 0 if ok else 1


def _plot(path: str, vt: VehicleThread) -> None:
    from .plotting import pyplot
    plt = pyplot()
    fig, ax = plt.subplots(2, len(vt.traces), figsize=(6 * len(vt.traces), 7))
    for j, (tr, res) in enumerate(zip(vt.traces, vt.results)):
        px, py = tr["path"]
        ax[0, j].plot(px, py, "k--", lw=1, label="reference")
        ax[0, j].plot([p[0] for p in tr["xy"]], [p[1] for p in tr["xy"]], lw=1, label="vehicle")
        ax[0, j].legend(fontsize=8)
        ax[0, j].set(title=f"{res['scenario']} (over CAN + Zenoh)", xlabel="x (m)", ylabel="y (m)")
        if (max(py) - min(py)) > 0.2 * (max(px) - min(px)):
            ax[0, j].axis("equal")              # the lane change is drawn stretched, the roundabout true
        ax[1, j].plot([k * 0.01 for k in range(len(tr["e_d"]))], tr["e_d"], lw=1)
        ax[1, j].set(xlabel="time (s)", ylabel="true lateral error (m)")
        ax[1, j].grid(True, alpha=0.3)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
