"""``pathtrackd replay LOG``: a CAN log run open loop through the same estimator objects
the daemon uses, faster than real time.

Any log python-can reads (candump -l, ASC, BLF, TRC; MF4 with the ``replay`` extra's
asammdf). The log's own DBC decodes it and a signal map (``tools/signal_map.py``,
shipped ones in ``config/maps/``) turns its signals into our ChassisState. Every 10 ms
of log time with all mapped fields fresh, the state goes to ``PathTracker.observe``:
the mass estimator and the tyre learner (understeer gradient, yaw term), with the daemon's gating.

What a log cannot say is reported, not guessed: a field the map leaves out, the
reason a frame was dropped, whether the estimate became confident. ``engaged`` is
whether the mode machine's engagement conditions held at any tick: these logs carry no
map-frame position and no path, so it is false with its reason.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import can
import cantools
import numpy as np

from pathtrackd.daemon.config import Config, config_from_dict, load_config, tracker_params
from pathtrackd.daemon.core.tracker import PathTracker

from .signal_map import ESTIMATOR_FIELDS, MapError, MapState, SignalMap, j1939_not_available, load_map, \
    toyota_checksum_ok

TICK_S = 0.01


@dataclass
class ReplayResult:
    log: str
    map: str
    log_s: float = 0.0
    wall_s: float = 0.0
    frames: int = 0
    decoded: int = 0
    checksums_verified: int = 0
    rejected: Counter = field(default_factory=Counter)
    ticks: int = 0
    states: int = 0
    missing: Counter = field(default_factory=Counter)       # mapped field -> ticks it was missing
    brake_ticks: int = 0
    brake_updates: int = 0                                   # estimator updates while the brake was on
    estimator_updates: int = 0
    mass_estimate_kg: float = math.nan
    mass_variance_kg2: float = math.nan
    mass_confident: bool = False
    mass_prior_kg: float = math.nan
    estimator_method: str = ""
    road_load_n: float = math.nan                   # the rolling-type road load at the estimated mass (N)
    road_load_std_n: float = math.nan               # its std (0: the config's, not learned: mffrls/rls)
    road_load_confident: bool = False
    understeer_gradient: float = math.nan
    understeer_variance: float = math.nan
    understeer_confident: bool = False
    understeer_updates: int = 0
    steer_per_yaw_accel_s2: float = math.nan        # the tyre learner's J (s^2), with K_us both axles' stiffness
    steer_per_yaw_accel_variance: float = math.nan
    engaged: bool = False
    engaged_reason: str = ""
    unmapped: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    trace: dict = field(default_factory=dict)               # t, mass, variance, k_us (per tick with a state)

    def summary(self) -> dict:
        out = {k: v for k, v in self.__dict__.items() if k != "trace"}
        out["rejected"] = dict(self.rejected)
        out["missing"] = dict(self.missing)
        for k, v in list(out.items()):
            if isinstance(v, float) and not math.isfinite(v):
                out[k] = None
        return out


def replay_config(smap: SignalMap, base: Config | None) -> Config:
    """Our config with the map's ``[vehicle]`` over it (the log's vehicle is not ours); the
    nominal mass and the estimator's prior follow the log vehicle's unladen mass."""
    data = {section: model.model_dump() for section, model in (base or Config())}
    data["vehicle"].update(smap.vehicle)
    if "mass_unladen_kg" in smap.vehicle:
        data["control"]["nominal_mass_kg"] = float(smap.vehicle["mass_unladen_kg"])
    try:
        return config_from_dict(data, environ={})
    except Exception as err:
        raise MapError(f"{smap.name}: [vehicle] does not make a valid config: {err}") from None


def load_log_dbc(smap: SignalMap, dbc_path: str | None):
    """The log's DBC: ``dbc_path`` (--dbc) if given, else the one the map names, beside it."""
    path = Path(dbc_path) if dbc_path else smap.dbc_beside
    if path is None:
        raise MapError(f"map {smap.name} decodes with {smap.dbc or 'a DBC'}, which is not beside it: "
                       f"give it with --dbc FILE")
    kw = {"strict": smap.dbc_strict}
    if smap.frame_id_mask:
        kw["frame_id_mask"] = smap.frame_id_mask
    try:
        return cantools.database.load_file(str(path), **kw)
    except Exception as err:
        raise MapError(f"--dbc {path}: {err}") from None


def read_frames(log: str):
    """``(timestamp, id, data, is_extended, channel, kind)`` of every frame, ``kind`` "data",
    "error" or "remote". A candump -l file is parsed here (python-can's reader builds a
    validated Message per line: two thirds of a replay's time); every other format goes
    through ``can.LogReader``."""
    path = Path(log)
    if path.suffix.lower() == ".log":
        with open(path, "r", errors="replace") as fh:
            first = fh.readline()
        if first.startswith("(") and "#" in first:
            return _candump_frames(path)
    try:
        reader = can.LogReader(str(log))
    except ImportError as err:
        raise MapError(f"{log}: reading it needs an optional package ({err}); pip install 'pathtrackd[replay]'") \
            from None
    return ((float(m.timestamp), m.arbitration_id, bytes(m.data), m.is_extended_id, m.channel,
             "error" if m.is_error_frame else "remote" if m.is_remote_frame else "data") for m in reader)


def _candump_frames(path: Path):
    with open(path, "r", errors="replace") as fh:
        for line in fh:
            parts = line.split()
            if len(parts) < 3 or not parts[0].startswith("("):
                continue
            try:
                t = float(parts[0][1:-1])
                ident, _, payload = parts[2].partition("#")
                if payload.startswith("R"):
                    yield t, int(ident, 16), b"", len(ident) > 3, parts[1], "remote"
                    continue
                fid = int(ident, 16)
                yield t, fid, bytes.fromhex(payload), len(ident) > 3, parts[1], \
                    "error" if fid & 0x20000000 else "data"
            except ValueError:
                yield 0.0, -1, b"", False, parts[1], "unparsable"


def replay(log: str, map_name: str, dbc_path: str | None, config: Config | None = None,
           channel: int | None = None) -> ReplayResult:
    """Replay ``log`` through the estimator. ``channel``: only frames of this channel (MF4 and
    other multi-channel logs; None = all)."""
    smap = load_map(map_name)
    db = load_log_dbc(smap, dbc_path)
    cfg = replay_config(smap, config)
    tracker = PathTracker(tracker_params(cfg))
    res = ReplayResult(log=str(log), map=smap.name, unmapped=smap.unmapped,
                       mass_prior_kg=tracker.estimator.mass_kg)
    ms = MapState(smap)
    wanted = {m for m, _ in smap.signals}
    mask = smap.frame_id_mask
    by_id = {(m.frame_id & mask if mask else m.frame_id): m for m in db.messages if m.name in wanted}
    has_checksum = {fid: any(s.name == "CHECKSUM" for s in m.signals) for fid, m in by_id.items()}
    t_first = t_last = next_tick = None
    trace_t, trace_m, trace_v, trace_k = [], [], [], []
    wall0 = time.perf_counter()
    for t, arb_id, payload, _extended, chan, kind in read_frames(log):
        if kind != "data":
            res.rejected["bus_error" if kind == "error" else kind if kind == "unparsable" else "format"] += 1
            continue
        if channel is not None and chan not in (channel, str(channel), None):
            continue
        res.frames += 1
        if t_first is None:
            t_first = next_tick = t
        t_last = t
        while next_tick <= t:                                # ticks of log time up to this frame
            _tick(tracker, ms, res, next_tick, trace_t, trace_m, trace_v, trace_k)
            next_tick += TICK_S
        fid = arb_id & mask if mask else arb_id
        m = by_id.get(fid)
        if m is None:
            continue                                  # not a message the map reads (most of a bus)
        data = payload
        if len(data) < m.length:
            data = data + bytes(m.length - len(data))   # loggers strip trailing zero bytes
        if smap.checksum == "toyota" and has_checksum[fid]:
            res.checksums_verified += 1
            if not toyota_checksum_ok(arb_id, data[:m.length]):
                res.rejected["checksum"] += 1
                continue
        try:
            raw = m.decode(data[:m.length], decode_choices=False, scaling=False)
        except Exception:
            res.rejected["decode"] += 1
            continue
        values = {}
        for s in m.signals:
            if (m.name, s.name) not in smap.signals:
                continue
            r = raw[s.name]
            if smap.j1939_not_available and isinstance(r, int) and j1939_not_available(r, s.length):
                res.rejected["not_available"] += 1
                continue
            values[s.name] = float(r) * s.scale + s.offset
        res.decoded += 1
        ms.update(m.name, values, t)
    res.wall_s = time.perf_counter() - wall0
    res.log_s = (t_last - t_first) if t_first is not None else 0.0
    est, us = tracker.estimator, tracker.understeer
    res.estimator_updates = est.updates
    res.mass_estimate_kg, res.mass_variance_kg2, res.mass_confident = est.mass_kg, est.variance_kg2, est.confident
    res.estimator_method = cfg.estimator.method
    res.road_load_n, res.road_load_confident = est.road_load_n, est.road_load_confident
    res.road_load_std_n = math.sqrt(est.road_load_variance_n2)
    res.understeer_gradient, res.understeer_variance = us.k_us, us.variance
    res.understeer_confident, res.understeer_updates = us.confident, us.updates
    res.steer_per_yaw_accel_s2, res.steer_per_yaw_accel_variance = us.j_s2, us.variance_j
    missing_needed = [f for f in ESTIMATOR_FIELDS if f in smap.unmapped]
    if missing_needed:
        res.notes.append(f"the map gives no {', '.join(missing_needed)}: the mass cannot be estimated")
    if not res.mass_confident:
        why = ("no sample passed the estimator's gating (standstill, braking, cornering, no drive torque, or "
               "missing fields)" if res.estimator_updates == 0 else
               f"{res.estimator_updates} updates left the variance at {est.variance_kg2:.0f} kg^2, above the "
               f"confidence bound {cfg.estimator.confident_variance_kg2:.0f}")
        res.notes.append(f"mass not confident: {why}")
    if "steering_wheel_angle_cmd" not in smap.rules:
        res.notes.append("actuator delay not learned: the log carries no steering-wheel angle command beside the "
                         "measured angle (" + ("the map gives none" if "steering_wheel_angle_rad" in smap.rules else
                                               "nor a steering angle") +
                         "; a torque-steered car's lane keeping, as the RAV4's STEERING_LKA, commands torque)")
    if cfg.estimator.method == "joint" and not res.road_load_confident:
        res.notes.append(f"road load not confident (std {res.road_load_std_n:.0f} N, bound "
                         f"{cfg.estimator.road_load_confident_std_n:.0f} N): "
                         + ("nothing passed the gating" if est.updates == 0 else
                            "the log's longitudinal acceleration did not vary enough between cruising, pulling "
                            "and coasting to tell the road load from the mass"))
    res.engaged = False
    res.engaged_reason = ("the log has no map-frame position and no path: the controller cannot engage"
                          if "pos_x_m" in smap.unmapped else "no path given")
    res.trace = {"t": np.array(trace_t), "mass": np.array(trace_m), "variance": np.array(trace_v),
                 "k_us": np.array(trace_k)}
    return res


def _tick(tracker, ms, res, t, trace_t, trace_m, trace_v, trace_k) -> None:
    res.ticks += 1
    state, missing = ms.state(t)
    if state is None:
        for f in missing:
            res.missing[f] += 1
        return
    res.states += 1
    before = tracker.estimator.updates
    tracker.observe(state)
    if state.brake_active:
        res.brake_ticks += 1
        res.brake_updates += tracker.estimator.updates - before
    if res.states % 10 == 0:
        trace_t.append(t)
        trace_m.append(tracker.estimator.mass_kg)
        trace_v.append(tracker.estimator.variance_kg2)
        trace_k.append(tracker.understeer.k_us)


def replay_recording(path: str, config: Config | None = None, path_file: str | None = None,
                     traces: dict | None = None) -> dict:
    """Re-run a pathtrackd MCAP recording through a fresh PathTracker, cycle by cycle as the
    loop ran it (path taken, errors measured, engagement, control or observe), and compare
    the commands and the estimates with the recorded ones. ``config`` replays against
    another tuning; ``path_file`` (a ``pathtrack.path/1`` message) replaces the recorded
    paths from the first cycle that took one. ``traces``, when given, is filled per cycle:
    t, measured and recorded steering-wheel angle, the re-run command, e_d, mass, variance,
    K_us (and the simulator's true e_d when the recording has /truth)."""
    from pathtrackd.daemon.config import load_config_text
    from pathtrackd.daemon.core.path import ReferencePath
    from pathtrackd.daemon.core.types import ChassisState
    from pathtrackd.drivers.path_message import PathRejected, parse_path
    from pathtrackd.drivers.recorder import read_records, recording_metadata
    meta = recording_metadata(path)
    cfg = config or (load_config_text(meta["config_toml"]) if "config_toml" in meta else Config())
    tracker = PathTracker(tracker_params(cfg))
    given = None
    if path_file:
        try:
            _, given = parse_path(Path(path_file).read_bytes(), cfg.zenoh.path_max_bytes,
                                  cfg.path.curvature_smoothing_m)
        except PathRejected as err:
            raise MapError(f"--path {path_file}: rejected ({err.reason}: {err})") from None
        except OSError as err:
            raise MapError(f"--path {path_file}: {err.strerror}") from None
    paths, cycles, truth = {}, [], {}
    wall0 = time.perf_counter()
    for topic, t_ns, rec in read_records(path, ("/path", "/cycle", "/truth")):
        if topic == "/path":
            paths[rec["seq"]] = paths[rec["same_as"]] if "same_as" in rec else rec
        elif topic == "/cycle":
            cycles.append(rec)
        else:
            truth[t_ns] = rec["e_d"]
    out = {"recording": str(path), "version": meta.get("version"), "source": meta.get("source", "daemon"),
           "config": "given" if config else "recorded", "path": path_file or "recorded",
           "cycles": len(cycles), "control_cycles": 0,
           "max_command_diff_rad": 0.0, "max_mass_diff_kg": 0.0, "max_mass_variance_diff_kg2": 0.0}
    tr = traces if traces is not None else {}
    for key in ("t", "sw_meas", "sw_recorded", "sw_replayed", "e_d", "mass", "variance", "k_us", "e_d_true"):
        tr[key] = []
    path_set = False
    for rec in cycles:
        if rec["path_seq"] is not None and not (given is not None and path_set):
            if given is not None:
                tracker.set_path(given)
            else:
                p = paths[rec["path_seq"]]
                tracker.set_path(ReferencePath(np.array(p["x"]), np.array(p["y"]), np.array(p["heading"]),
                                               np.array(p["curvature"])))
            path_set = True
        state = ChassisState(**rec["state"]) if rec["state"] is not None else None
        err = tracker.measure(state) if rec["measured"] else None
        if rec["engage"]:
            tracker.engage(state)
        command = math.nan
        if rec["action"] == "control":
            cmd, _ = tracker.control(state, err)
            command = cmd.steering_wheel_angle_rad
            out["control_cycles"] += 1
            out["max_command_diff_rad"] = max(out["max_command_diff_rad"], abs(command - rec["command_rad"]))
        elif rec["action"] == "observe":
            tracker.observe(state)
        est = tracker.estimator
        out["max_mass_diff_kg"] = max(out["max_mass_diff_kg"], abs(est.mass_kg - rec["mass_kg"]))
        out["max_mass_variance_diff_kg2"] = max(out["max_mass_variance_diff_kg2"],
                                                abs(est.variance_kg2 - rec["mass_variance_kg2"]))
        if traces is not None:
            tr["t"].append(rec["t"])
            tr["sw_meas"].append(state.steering_wheel_angle_rad if state is not None else math.nan)
            tr["sw_recorded"].append(rec["command_rad"] if rec["request"] else math.nan)
            tr["sw_replayed"].append(command)
            tr["e_d"].append(err.lateral_error_m if err is not None else math.nan)
            tr["mass"].append(est.mass_kg)
            tr["variance"].append(est.variance_kg2)
            tr["k_us"].append(tracker.understeer.k_us)
            tr["e_d_true"].append(truth.get(int(round(rec["t"] * 1e9)), math.nan) if truth else math.nan)
    out["wall_s"] = time.perf_counter() - wall0
    out["log_s"] = (cycles[-1]["t"] - cycles[0]["t"]) if cycles else 0.0
    out["identical"] = out["max_command_diff_rad"] == 0.0 and out["max_mass_diff_kg"] == 0.0 and \
        out["max_mass_variance_diff_kg2"] == 0.0
    est = tracker.estimator
    out.update(estimator_updates=est.updates, mass_estimate_kg=est.mass_kg, mass_variance_kg2=est.variance_kg2,
               mass_confident=est.confident, engaged=any(r["engage"] for r in cycles))
    if traces is not None:
        e = np.array(tr["e_d"], dtype=float)
        out["max_lateral_error_m"] = float(np.nanmax(np.abs(e))) if np.isfinite(e).any() else None
        d = np.array(tr["sw_replayed"], dtype=float) - np.array(tr["sw_meas"], dtype=float)
        out["command_minus_measured_rms_rad"] = float(np.sqrt(np.nanmean(d ** 2))) if np.isfinite(d).any() else None
    return out


def write_recording_report(out: dict, traces: dict, out_dir: str) -> list[Path]:
    """``replay.json`` and ``replay.png`` of a recording's replay: the re-run command against
    the measured (and the recorded) steering-wheel angle, the lateral error, mass +- sigma
    and the understeer gradient."""
    dest = Path(out_dir)
    dest.mkdir(parents=True, exist_ok=True)
    paths = [dest / "replay.json"]
    paths[0].write_text(json.dumps(out, indent=1))
    try:
        from pathtrackd.sim.plotting import pyplot
        plt = pyplot()
    except ImportError:
        return paths
    tr = {k: np.array(v, dtype=float) for k, v in traces.items()}
    t = tr["t"] - tr["t"][0] if tr["t"].size else tr["t"]
    fig, ax = plt.subplots(4, 1, figsize=(9, 10), sharex=True, constrained_layout=True)
    ax[0].plot(t, tr["sw_meas"], lw=1, label="measured")
    ax[0].plot(t, tr["sw_recorded"], lw=1, label="commanded (recorded)")
    ax[0].plot(t, tr["sw_replayed"], "--", lw=1, label="commanded (replayed)")
    ax[0].set(ylabel="steering wheel (rad)", title=f"{Path(out['recording']).name}: config {out['config']}, path "
              f"{out['path']}; {'identical' if out['identical'] else 'max command diff %.3g rad' % out['max_command_diff_rad']}")
    ax[0].legend(fontsize=8)
    ax[1].plot(t, tr["e_d"], lw=1, label="as the controller saw it")
    if np.isfinite(tr["e_d_true"]).any():
        ax[1].plot(t, tr["e_d_true"], lw=1, label="true (simulator)")
    ax[1].set(ylabel="lateral error (m)")
    ax[1].legend(fontsize=8)
    sd = np.sqrt(tr["variance"])
    ax[2].plot(t, tr["mass"], label="estimate")
    ax[2].fill_between(t, tr["mass"] - sd, tr["mass"] + sd, alpha=0.3, label="+- 1 sigma")
    ax[2].set(ylabel="mass (kg)")
    ax[2].legend(fontsize=8)
    ax[3].plot(t, tr["k_us"] * 1e3)
    ax[3].set(ylabel="K_us (mrad per m/s^2)", xlabel="time (s)")
    for a in ax:
        a.grid(True, alpha=0.3)
    paths.append(dest / "replay.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)
    return paths


def report_panels(res: ReplayResult) -> tuple[list[str], list[str]]:
    """The report's panels that carry information for this log (``mass`` always; the
    understeer gradient if the learner took a sample; the dropped frames if any were), and
    one line for each that does not, saying why."""
    panels, absent = ["mass"], []
    if res.understeer_updates:
        panels.append("understeer")
    else:
        absent.append("the understeer gradient (no cornering sample in the log: the learner kept its prior)")
    if sum(res.rejected.values()):
        panels.append("dropped")
    else:
        absent.append(f"dropped frames (none of {res.frames} was dropped)")
    return panels, absent


def write_report(res: ReplayResult, out_dir: str) -> list[Path]:
    """``replay.json`` and ``replay.png``: only the panels that carry information for this log
    (:func:`report_panels`), and a line saying what is absent and why."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "replay.json"]
    paths[0].write_text(json.dumps(res.summary(), indent=1))
    try:
        from pathtrackd.sim.plotting import pyplot
        plt = pyplot()
    except ImportError:
        return paths
    tr = res.trace
    panels, absent = report_panels(res)
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.7 * len(panels) + 0.5), constrained_layout=True,
                             squeeze=False)
    ax = dict(zip(panels, axes[:, 0]))
    t = tr["t"] - tr["t"][0] if tr["t"].size else tr["t"]
    a = ax["mass"]
    if tr["t"].size:
        sd = np.sqrt(tr["variance"])
        a.plot(t, tr["mass"], label="estimate")
        a.fill_between(t, tr["mass"] - sd, tr["mass"] + sd, alpha=0.3, label="+- 1 sigma")
        a.legend(loc="best")
    a.set_ylabel("mass (kg)")
    a.set_title(f"{Path(res.log).name} with map {res.map}: {res.estimator_updates} updates, "
                f"{'confident' if res.mass_confident else 'not confident'}\nroad load {res.road_load_n:.0f} N "
                f"({'confident' if res.road_load_confident else 'not confident'})")
    if "understeer" in ax:
        ax["understeer"].plot(t, tr["k_us"] * 1e3)
        ax["understeer"].set_ylabel("K_us (mrad per m/s^2)")
        ax["understeer"].set_title(f"understeer gradient ({res.understeer_updates} updates)")
    if "dropped" in ax:
        reasons = dict(res.rejected)
        ax["dropped"].barh(list(reasons), list(reasons.values()))
        ax["dropped"].set_title(f"frames dropped by reason, of {res.frames} ({res.decoded} decoded, "
                                f"{res.checksums_verified} checksums verified)")
    axes[-1, 0].set_xlabel("log time (s)" if panels[-1] != "dropped" else "frames")
    if absent:
        fig.suptitle("not shown: " + "; ".join(absent), fontsize=8)
    paths.append(out / "replay.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    return paths


def main_replay(args) -> int:
    cfg = load_config(args.config) if args.config else None
    if str(args.log).endswith(".mcap"):
        traces: dict = {}
        out = replay_recording(args.log, cfg, path_file=args.path, traces=traces)
        if args.report:
            write_recording_report(out, traces, args.report)
        if args.json:
            print(json.dumps(out))
        else:
            print(f"{args.log}: {out['cycles']} cycles ({out['control_cycles']} in control) re-run in "
                  f"{out['wall_s']:.2f} s; {'identical' if out['identical'] else 'DIFFERENT'}: command "
                  f"{out['max_command_diff_rad']:.3g} rad, mass {out['max_mass_diff_kg']:.3g} kg at most")
        return 0
    if args.path:
        raise MapError("--path: a CAN log through a foreign DBC has no map-frame position to track a path with "
                       "(the shipped maps give none); --path works with a pathtrackd .mcap recording")
    if not args.map:
        raise MapError(f"{args.log}: a CAN log needs --map (shipped: rav4_2017, j1939_truck)")
    res = replay(args.log, args.map, args.dbc, cfg, channel=args.channel)
    if args.report:
        write_report(res, args.report)
    s = res.summary()
    if args.json:
        print(json.dumps(s))
    else:
        print(f"{res.log}: {res.log_s:.1f} s of log in {res.wall_s:.2f} s ({res.log_s / max(res.wall_s, 1e-9):.0f}x), "
              f"{res.frames} frames, {res.decoded} decoded, dropped {dict(res.rejected) or 0}")
        print(f"  mass {res.mass_estimate_kg:.0f} kg, sigma {math.sqrt(res.mass_variance_kg2):.0f} kg, "
              f"{res.estimator_updates} updates, {'confident' if res.mass_confident else 'not confident'} "
              f"(prior {res.mass_prior_kg:.0f} kg)")
        print(f"  road load {res.road_load_n:.0f} N, sigma {res.road_load_std_n:.0f} N, "
              + ("confident" if res.road_load_confident else "not confident")
              + ("" if res.estimator_method == "joint" else f" (the config's: estimator {res.estimator_method})"))
        print(f"  understeer gradient {res.understeer_gradient * 1e3:.2f} mrad/(m/s^2), {res.understeer_updates} "
              f"updates; engaged: {res.engaged} ({res.engaged_reason})")
        for note in res.notes:
            print(f"  note: {note}")
        if res.unmapped:
            print(f"  not in the log: {', '.join(res.unmapped)}")
    return 0
