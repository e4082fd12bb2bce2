"""pathtrackd: the path-tracking controller daemon and its desk tools (docs/interfaces.md §3).

Exit codes: 0 success, 2 bad configuration / resource (one line on stderr naming it).
"""

from __future__ import annotations

import argparse
import json
import sys

from pathtrackd.drivers.chassis_can import parse_can_options

from pathtrackd.daemon.config import (Config, ConfigError, config_from_dict, config_json_schema, dump_toml, load_config,
                     vehicle_keys_left_to_defaults)

EXIT_CONFIG = 2
LOG_LEVELS = ("debug", "info", "warning", "error")


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (``pathtrackd sim: error: ...``), exit 2, no usage dump."""

    def error(self, message: str):
        self.exit(EXIT_CONFIG, f"{self.prog}: error: {message}\n")


def _number(kind, low=None, high=None, low_open=False, what=""):
    """An argparse type: a finite number of ``kind`` within [low, high] ((low, high] if low_open)."""
    import math

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not finite")
        if low is not None and (value <= low if low_open else value < low):
            raise argparse.ArgumentTypeError(f"{text} must be {'>' if low_open else '>='} {low:g}{what}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"{text} must be <= {high:g}{what}")
        return value
    return parse


def log_level(args: argparse.Namespace) -> int | None:
    """The log level asked for: ``--log-level``, else ``PATHTRACKD_LOG_LEVEL``, else None (the
    command's own: info for ``run``, warnings only for ``demo``)."""
    import logging
    import os
    name = args.log_level or os.environ.get("PATHTRACKD_LOG_LEVEL", "").strip().lower()
    if not name:
        return None
    if name not in LOG_LEVELS:
        raise ConfigError(f"PATHTRACKD_LOG_LEVEL={name!r}: expected one of {', '.join(LOG_LEVELS)}")
    return getattr(logging, name.upper())


def _can_options(items: list[str]) -> dict:
    try:
        return parse_can_options(items)
    except ValueError as err:
        raise ConfigError(f"--can-option {err}") from None


def _with_overrides(cfg: Config, args: argparse.Namespace) -> Config:
    """Apply the command-line overrides of ``run`` (docs/interfaces.md §3) and re-validate."""
    data = {section: model.model_dump() for section, model in cfg}
    if args.can_interface:
        data["can"]["interface"] = args.can_interface
    if args.can_channel:
        data["can"]["channel"] = args.can_channel
    if args.can_option:
        data["can"]["options"] = {**data["can"]["options"], **_can_options(args.can_option)}
    if args.namespace:
        data["zenoh"]["namespace"] = args.namespace
    if args.zenoh_mode:
        data["zenoh"]["mode"] = args.zenoh_mode
    if args.zenoh_connect:
        data["zenoh"]["connect"] = args.zenoh_connect
    if args.zenoh_listen:
        data["zenoh"]["listen"] = args.zenoh_listen
    return config_from_dict(data, environ={})


def _cmd_run(args: argparse.Namespace) -> int:
    from pathtrackd.daemon.stop import StopRequest
    stop = StopRequest().install()             # before the heavy imports: a stop now is a clean exit
    from pathtrackd.daemon.daemon import run_daemon
    cfg = _with_overrides(load_config(args.config), args)
    missing = vehicle_keys_left_to_defaults(args.config)
    warnings = [f"{args.config} leaves {len(missing)} vehicle parameters to the built-in EV18 defaults "
                f"({', '.join(missing)}); `pathtrackd check-config --complete` lists them"] if missing else []
    return run_daemon(cfg, warnings, record_dir=args.record, insecure=args.insecure, stop=stop,
                      stage_timing=args.stage_timing)


def _cmd_demo(args: argparse.Namespace) -> int:
    from pathtrackd.sim.demo import run_demo
    return run_demo(plot_path=args.plot, quiet=args.quiet, record_dir=args.record)


def _cmd_check_config(args: argparse.Namespace) -> int:
    if args.schema:
        json.dump(config_json_schema(), sys.stdout, indent=1)
        sys.stdout.write("\n")
        return 0
    if args.file is None:
        raise ConfigError("check-config: a FILE is needed (or --schema)")
    cfg = load_config(args.file)
    if args.complete:
        missing = vehicle_keys_left_to_defaults(args.file)
        if missing:
            raise ConfigError(f"{args.file}: [vehicle] leaves {len(missing)} physical parameters to the built-in "
                              f"defaults: {', '.join(missing)}")
    from pathtrackd.daemon.warmup import check_runnable
    found = check_runnable(cfg)                   # the checks `run` makes before it opens anything
    if found.problem:
        raise ConfigError(found.problem)
    sys.stdout.write(dump_toml(cfg))
    m = found.cycle
    print(f"pathtrackd: control step on this machine: p50 {m['p50_ms']:.2f} ms, p99 {m['p99_ms']:.2f} ms "
          f"(budget {found.budget_ms:.2f} ms)", file=sys.stderr)
    return 0


def _plant_scale(text: str | None) -> dict:
    from pathtrackd.sim.plant import parse_plant_scale
    try:
        return parse_plant_scale(text)
    except ValueError as err:
        raise ConfigError(f"--plant-scale: {err}") from None


def _cmd_sim(args: argparse.Namespace) -> int:
    try:
        from pathtrackd.sim.runner import RunOptions, run
    except ImportError as err:  # pragma: no cover - the sim ships with the package
        print(f"pathtrackd: sim unavailable ({err})", file=sys.stderr)
        return 1
    base = load_config(args.vehicle)
    scale = _plant_scale(args.plant_scale)
    if args.plant:
        load_config(args.plant, environ={})        # a bad plant file: exit 2 before anything runs
    if args.record and args.scenario in ("all", "robustness"):
        raise ConfigError(f"--record: one scenario at a time (not '{args.scenario}')")
    if args.record:
        from pathtrackd.drivers.recorder import RecorderUnavailable, check_available
        try:
            check_available()
        except RecorderUnavailable as err:
            raise ConfigError(str(err)) from None
    if args.scenario == "robustness":
        args.sensors = args.sensors or "field"
        return _robustness(args, base)
    if args.scenario == "road":
        return _road(args)
    if args.scenario == "estimators":
        return _estimators(args)
    if args.plant_model == "both":
        raise ConfigError(f"--plant-model both: only for 'sim estimators' (not '{args.scenario}')")
    if args.scenario == "all":
        from pathtrackd.tools.report import markdown_table, run_all
        results = run_all(args.plot, seed=args.seed, progress=not args.json)
        if args.json:
            json.dump({"runs": [m for _, m in results]}, sys.stdout)
            sys.stdout.write("\n")
        else:
            sys.stdout.write(markdown_table(results))
            if args.plot:
                print(f"table and figures written to {args.plot}/")
        return 0
    args.sensors = args.sensors or "rtk"
    opts = RunOptions(args.scenario, controller=args.controller, estimator=args.estimator, load_kg=args.load,
                      mu=args.mu, speed_kmh=args.speed, delay_ms=args.delay_ms, seed=args.seed, shape=args.shape,
                      outlier_probability=args.outliers, plant_file=args.plant, plant_scale=scale,
                      sensors=args.sensors, record=args.record, plant_model=args.plant_model,
                      geometry=args.geometry or "points", constant_speed=args.scenario in ("step", "step0.5", "highway"),
                      grade_pct=args.grade, accel_mps2=args.accel)
    try:
        result = run(opts, base)
    except FileExistsError as err:
        raise ConfigError(str(err)) from None
    except ImportError as err:                     # the record extra
        raise ConfigError(f"sim --record: {err}") from None
    if args.plot:
        from pathlib import Path

        from pathtrackd.tools.report import plot_tracking
        Path(args.plot).mkdir(parents=True, exist_ok=True)
        plot_tracking([(args.controller, result.traces)], result.scenario.name,
                       (result.scenario.path.x, result.scenario.path.y), Path(args.plot) / f"{result.scenario.name}.png")
    if args.json:
        json.dump(result.metrics, sys.stdout)
        sys.stdout.write("\n")
    else:
        width = max(len(k) for k in result.metrics)
        for key, value in result.metrics.items():
            print(f"{key:<{width}}  {value:.4g}" if isinstance(value, float) else f"{key:<{width}}  {value}")
    return 0


def _road(args: argparse.Namespace) -> int:
    """``sim road``: the cases of the robustness issue on our plant and the multi-body one (the
    field sensors, the planner's exact curvature), the MPCs against LQR and Stanley."""
    from pathtrackd.sim.road import markdown, road_cases, run_road
    if args.vehicle or args.plant or args.plant_scale:
        raise ConfigError("sim road runs the built-in vehicle on both plants; --vehicle, --plant and --plant-scale "
                          "do not apply")
    cases = road_cases(seeds=1 if args.quick else 5, geometry=args.geometry or "exact")
    rows = run_road(cases, workers=args.workers)
    if args.json:
        json.dump({"runs": rows}, sys.stdout)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(markdown(rows))
    return 0


def _estimators(args: argparse.Namespace) -> int:
    """``sim estimators``: the estimator matrix (issue 22) on ``--plant-model`` (own, mb) or both."""
    from pathtrackd.sim import estimator_matrix as em
    models = ("own", "mb") if args.plant_model == "both" else (args.plant_model,)
    cell_list = [c for m in models for c in em.cells(m, accels=(0.8,) if args.quick else em.ACCELS_MPS2,
                                                       loads=(1000.0,) if args.quick else em.LOADS_KG)]
    rows = em.run_cells(cell_list, workers=args.workers, progress=not args.json)
    _matrix_out(args, "estimators", em.summarize(rows), rows, em.markdown_table)
    return 0


def _matrix_out(args: argparse.Namespace, name: str, summary: dict, rows: list, table, figure=None) -> None:
    """A matrix's table, summary and runs: to ``--plot DIR`` (NAME.md, NAME.json, NAME.png
    when ``figure`` draws one) and to stdout (the table, or with ``--json`` one object)."""
    if args.plot:
        from pathlib import Path
        out = Path(args.plot)
        out.mkdir(parents=True, exist_ok=True)
        if figure is not None:
            figure(rows, out / f"{name}.png")
        (out / f"{name}.md").write_text(table(summary))
        (out / f"{name}.json").write_text(json.dumps({"summary": summary, "runs": rows}, indent=1))
    if args.json:
        json.dump({"summary": summary, "runs": rows}, sys.stdout)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(table(summary))
        if args.plot:
            print(f"table, runs{' and figure' if figure else ''} written to {args.plot}/")


def _robustness(args: argparse.Namespace, base: Config) -> int:
    from pathtrackd.sim import robustness as rb
    if args.vehicle or args.plant or args.plant_scale or args.sensors != "field":
        raise ConfigError("sim robustness: the matrix runs the built-in config against its own plant box with "
                          "the field sensors; --vehicle, --plant, --plant-scale and --sensors do not apply")
    from pathtrackd.sim import sweep as sw
    engine = args.engine or sw.default_engine()
    if args.cluster and engine != "dask":
        raise ConfigError("sim robustness: --cluster needs --engine dask")
    if args.resume and not args.out:
        raise ConfigError("sim robustness: --resume needs --out FILE.jsonl (the sweep to resume)")
    if args.plant_model == "both":
        raise ConfigError("sim robustness: --plant-model own or mb (both: sim estimators only)")
    if args.out and args.resume:                     # a file of other code: refused before anything runs
        try:
            sw.read_results(args.out, code=sw.code_fingerprint())
        except sw.StaleResults as exc:
            raise ConfigError(f"sim robustness: {exc}") from None
    stats = sw.SweepStats()
    if not args.json:
        print(f"robustness: engine {engine}{' at ' + args.cluster if args.cluster else ''}"
              f"{', results to ' + args.out if args.out else ''}", flush=True)
    if args.samples:
        if args.quick:
            raise ConfigError("sim robustness: --quick is a subset of the matrix; --samples draws its own cases")
        try:
            dist = sw.parse_distributions(args.distribution)
        except ValueError as exc:
            raise ConfigError(f"sim robustness: {exc}") from None
        kinds = sw.MONTE_CARLO_KINDS if args.mc_scenario == "mixed" else (args.mc_scenario,)
        case_list = sw.monte_carlo_cases(args.samples, args.seed, plant_model=args.plant_model, distributions=dist,
                                         kinds=kinds)
        bar = None if args.json else rb.progress_bar(len(case_list), "monte carlo")
        rows = sw.sweep(rb.run_case, case_list, engine, args.workers, args.cluster, args.out, args.resume, bar, stats)
        if bar is not None:
            bar.close()
        _sweep_note(args, stats)
        _matrix_out(args, "monte_carlo", sw.monte_carlo_summary(rows), rows, sw.monte_carlo_markdown,
                    sw.plot_monte_carlo)
        return 0
    if args.distribution or args.mc_scenario != "mixed":
        raise ConfigError("sim robustness: --distribution and --mc-scenario need --samples N")
    quick = args.quick
    mb = args.plant_model == "mb"
    if mb:
        plants = (rb.NOMINAL, (0.6, 0.6)) if quick else rb.MB_PLANTS
    else:
        plants = (rb.NOMINAL, (1.4, 0.6), (0.6, 1.4), (1.2, 0.7)) if quick else rb.PLANTS
    case_list = rb.cases(plants=plants, loads=(1000.0,) if quick else rb.LOADS_KG,
                         speeds=(29.0,) if quick else rb.STRAIGHT_SPEEDS_MPS,
                         nominal_seeds=1 if quick else rb.NOMINAL_SEEDS, plant_model=args.plant_model,
                         actuators=((2.0, 1.0),) if quick else rb.ACTUATOR_PLANTS)
    rows = rb.run_matrix(case_list, workers=args.workers, progress=not args.json, engine=engine,
                         cluster=args.cluster, out=args.out, resume=args.resume, stats=stats)
    _sweep_note(args, stats)
    _matrix_out(args, "robustness", rb.summarize(rows), rows, rb.markdown_table, rb.plot_matrix)
    return 0


def _sweep_note(args: argparse.Namespace, stats) -> None:
    """One line on stderr: what ran where, what the results file gave back."""
    if not args.json:
        torn = f", {stats.torn_lines} torn line(s) of the file dropped" if stats.torn_lines else ""
        print(f"robustness: {stats.computed} run(s) on {stats.where or 'nothing'}, {stats.resumed} taken from "
              f"{args.out or 'nowhere'}{torn}", file=sys.stderr, flush=True)


def _cmd_analyze(args: argparse.Namespace) -> int:
    from pathtrackd.tools.analyze import ClosedLoop
    from pathtrackd.sim.plant import ActuatorParams, plant_params
    cfg = load_config(args.config)
    scale = _plant_scale(args.plant_scale)
    plant_cfg = load_config(args.plant, environ={}) if args.plant else cfg
    act = ActuatorParams(dead_time_s=args.delay_ms / 1000.0, lag_s=args.lag_ms / 1000.0)
    pp = plant_params(plant_cfg.vehicle, args.load, 1.0, act, scale=scale)
    loop = ClosedLoop(cfg, pp, args.controller)
    res = loop.analyse(args.speed)
    critical = loop.critical_speed(hi=args.max_speed)
    out = {"speed_mps": args.speed, "controller": args.controller, "plant_scale": scale, "load_kg": args.load,
           "mass_used_kg": loop.mass_used, "spectral_radius": res.spectral_radius,
           "least_damped_mode_hz": res.mode_hz, "least_damped_mode_damping": res.mode_damping,
           "critical_speed_mps": critical, "critical_speed_searched_to_mps": args.max_speed, "states": res.states}
    if args.json:
        json.dump(out, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(f"linear closed loop at {args.speed:g} m/s, {args.controller}, plant scale "
              f"{scale or 'none'}, payload {args.load:g} kg ({res.states} states)")
        print(f"  spectral radius        {res.spectral_radius:.4f}  ({'stable' if res.spectral_radius < 1 else 'UNSTABLE'})")
        print(f"  least-damped mode      {res.mode_hz:.2f} Hz, damping ratio {res.mode_damping:.3f}")
        print("  critical speed         " + (f"{critical:.1f} m/s" if critical is not None
                                              else f"none up to {args.max_speed:g} m/s"))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    try:
        from pathtrackd.bench.cycle import format_report, run_bench
    except ImportError as err:
        print(f"pathtrackd: bench needs the [bench] extra ({err}); pip install -e '.[bench]'", file=sys.stderr)
        return 1
    result = run_bench(args.cycles, with_sim=not args.no_sim, with_scaling=not args.no_scaling)
    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(format_report(result))
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from pathtrackd.tools.replay import main_replay
    from pathtrackd.tools.signal_map import MapError
    try:
        return main_replay(args)
    except MapError as err:
        raise ConfigError(str(err)) from None


def _cmd_view(args: argparse.Namespace) -> int:
    from pathtrackd.drivers.zenoh_link import ZenohUnavailable
    from pathtrackd.tools.view import main_view
    cfg = load_config(args.config)
    try:
        return main_view(args, cfg)
    except ZenohUnavailable as err:
        raise ConfigError(str(err)) from None


def build_parser() -> argparse.ArgumentParser:
    from pathtrackd import __version__
    parser = _Parser(prog="pathtrackd", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"pathtrackd {__version__}")
    parser.add_argument("--log-level", choices=LOG_LEVELS, default=None,
                        help="log level on stderr (default: $PATHTRACKD_LOG_LEVEL, else info)")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    p = sub.add_parser("check-config", help="validate a config file and print the effective config")
    p.add_argument("file", nargs="?", help="vehicle TOML file")
    p.add_argument("--complete", action="store_true",
                   help="also refuse a file whose [vehicle] leaves a physical parameter to the built-in defaults")
    p.add_argument("--schema", action="store_true", help="print the JSON Schema of a vehicle file and exit")
    p.set_defaults(func=_cmd_check_config)

    p = sub.add_parser("run", help="the daemon: 100 Hz control loop on CAN and Zenoh (what systemd starts)")
    p.add_argument("--config", required=True, metavar="FILE", help="vehicle TOML file")
    p.add_argument("--can-interface", metavar="NAME", help="python-can interface, e.g. socketcan (overrides can.interface)")
    p.add_argument("--can-channel", metavar="CHANNEL", help="e.g. can0 (overrides can.channel)")
    p.add_argument("--can-option", action="append", default=[], metavar="KEY=VALUE", help="passed to can.Bus")
    p.add_argument("--namespace", help="Zenoh key prefix (default pathtrack/<vehicle.id>)")
    p.add_argument("--zenoh-mode", choices=["peer", "client"], help="Zenoh session mode (overrides zenoh.mode)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/10.0.0.1:7447 (repeatable; overrides zenoh.connect)")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; overrides zenoh.listen)")
    p.add_argument("--insecure", action="store_true",
                   help="run a Zenoh session others can reach (an endpoint off loopback, peer mode's default "
                        "listener, multicast scouting) without access control; refused otherwise (exit 2)")
    p.add_argument("--record", metavar="DIR", help="record the drive to MCAP files in DIR (the record extra; under "
                                                   "systemd: $LOGS_DIRECTORY)")
    p.add_argument("--stage-timing", action="store_true",
                   help="time each stage of the daemon's own cycles (the bench's stages) and add the table "
                        "(p50/p99/max, µs, cycles in control) to the exit summary")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("demo", help="daemon + virtual vehicle + path publisher on embedded defaults")
    p.add_argument("--plot", default="out/demo.png", metavar="FILE", help="summary figure (default out/demo.png)")
    p.add_argument("--quiet", action="store_true", help="no live progress lines")
    p.add_argument("--record", metavar="DIR", help="record the drive to MCAP files in DIR (the record extra)")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("bench", help="cycle budget per stage, QP solvers side by side, horizon scaling")
    p.add_argument("--cycles", type=int, default=2500, metavar="N", help="timed control cycles (default 2500)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout and nothing else")
    p.add_argument("--no-sim", action="store_true", help="skip the simulator speed runs")
    p.add_argument("--no-scaling", action="store_true", help="skip the horizon scaling")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("analyze", help="linear closed loop on a straight road: spectral radius, least-damped mode, "
                                       "critical speed")
    p.add_argument("--config", metavar="FILE", help="controller's vehicle TOML (default: built-in EV18)")
    p.add_argument("--plant", metavar="FILE", help="the plant's vehicle TOML (default: the controller's)")
    p.add_argument("--plant-scale", metavar="NAME=FACTOR,...", help="plant parameter factors (see sim --plant-scale)")
    p.add_argument("--speed", type=float, default=29.0, metavar="MPS", help="speed of the analysis (default 29)")
    p.add_argument("--load", type=float, default=1000.0, metavar="KG", help="plant payload (default 1000)")
    p.add_argument("--controller", choices=["lqr", "mpc", "mffrls-mpc"], default="mffrls-mpc",
                   help="mffrls-mpc: model at the plant's true mass (a converged estimate); mpc, lqr: nominal mass")
    p.add_argument("--delay-ms", type=float, default=60.0, metavar="MS", help="plant actuator dead time (default 60)")
    p.add_argument("--lag-ms", type=float, default=80.0, metavar="MS", help="plant actuator lag (default 80)")
    p.add_argument("--max-speed", type=float, default=60.0, metavar="MPS", help="critical-speed search bound (default 60)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout and nothing else")
    p.set_defaults(func=_cmd_analyze)

    p = sub.add_parser("replay", help="a CAN log through the estimator, open loop, faster than real time")
    p.add_argument("log", help="any log python-can reads: candump -l, ASC, BLF, TRC; MF4 with the replay extra; "
                               "or a pathtrackd .mcap recording (re-run cycle by cycle and compared)")
    p.add_argument("--map", metavar="NAME|FILE",
                   help="signal map from the log's DBC onto our chassis state; a bare name is a shipped map "
                        "(config/maps: rav4_2017, j1939_truck)")
    p.add_argument("--dbc", metavar="FILE", help="the log's DBC (the map names which)")
    p.add_argument("--config", metavar="FILE", help="our vehicle TOML to replay against (the map's [vehicle] "
                                                   "goes over it; default built-in)")
    p.add_argument("--channel", type=_number(int, 0), metavar="N", help="only this channel of a multi-channel log")
    p.add_argument("--path", metavar="FILE", help="a recording only: track this path (a pathtrack.path/1 message) "
                                                  "instead of the recorded one")
    p.add_argument("--report", metavar="DIR", help="write replay.json and replay.png to DIR")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout and nothing else")
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser("view", help="Foxglove live view: telemetry and path from Zenoh on a WebSocket (the view extra)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="the daemon's Zenoh endpoint, e.g. tcp/10.0.0.5:7447 (repeatable; default zenoh.connect)")
    p.add_argument("--config", metavar="FILE", help="the daemon's vehicle TOML: namespace and [zenoh] settings "
                                                   "(default built-in)")
    p.add_argument("--namespace", help="Zenoh key prefix (default pathtrack/<vehicle.id> of the config)")
    p.add_argument("--zenoh-mode", choices=["peer", "client"], help="Zenoh session mode (default zenoh.mode)")
    p.add_argument("--host", default="127.0.0.1", help="WebSocket address to serve on (default 127.0.0.1)")
    p.add_argument("--port", type=_number(int, 0, 65535), default=8765,
                   help="WebSocket port (default 8765, Foxglove's; 0: any free port, printed)")
    p.set_defaults(func=_cmd_view)

    p = sub.add_parser("sim", help="closed-loop simulation of the paper's experiments; 'robustness' runs the matrix "
                                   "of plants that are not the config")
    p.add_argument("scenario", choices=["mass", "drive", "dlc", "roundabout", "straight", "winding", "highway",
                                        "step", "step0.5", "all", "robustness", "road", "estimators"],
                   help="one experiment (step, step0.5: the planned path steps 1.0 / 0.5 m sideways and back; "
                        "highway: a 3.5 m lane change at 80 km/h); all: the paper's table; robustness: the matrix; "
                        "road: the robustness issue's cases on both plants against the geometric baseline; drive: "
                        "ordinary driving (pulls at --accel with coasts and cruises); estimators: the estimator "
                        "matrix (road load x grade x payload x acceleration; --plant-model both for both plants)")
    p.add_argument("--vehicle", metavar="FILE", help="controller's vehicle TOML (default: built-in EV18)")
    p.add_argument("--plant", metavar="FILE", help="the plant's vehicle TOML (default: the controller's)")
    p.add_argument("--plant-scale", metavar="NAME=FACTOR,...",
                   help="multiply plant parameters: front_stiffness, rear_stiffness, yaw_inertia, cg_position, "
                        "steering_ratio, dead_time, lag, rate, mass")
    p.add_argument("--sensors", choices=["rtk", "field"], default=None,
                   help="sensor profile: rtk (smooth, default) or field (cm/mrad white INS noise, position jumps; "
                        "the robustness matrix's)")
    p.add_argument("--quick", action="store_true", help="robustness: a fast subset (4 plants, +1000 kg, one seed); "
                                                             "estimators: 0.8 m/s^2 and +1000 kg only")
    p.add_argument("--workers", type=_number(int, 1, 64), default=2, metavar="N",
                   help="robustness: parallel runs (default 2)")
    p.add_argument("--engine", choices=["pool", "dask"], default=None,
                   help="robustness: where the runs go: the local process pool or Dask distributed (the sweep "
                        "extra); default dask when installed, else pool; the same results to the bit")
    p.add_argument("--cluster", metavar="ADDRESS",
                   help="robustness, dask: an existing scheduler (tcp://HOST:PORT) instead of a local cluster")
    p.add_argument("--out", metavar="FILE.jsonl",
                   help="robustness: stream every run's row to this JSON-lines file as it completes")
    p.add_argument("--resume", action="store_true",
                   help="robustness: take the runs already in --out and run only the rest (an interrupted sweep)")
    p.add_argument("--samples", type=_number(int, 1, 10_000_000), metavar="N",
                   help="robustness: Monte Carlo, N plants and scenarios drawn from the distributions "
                        "(sim/sweep.py; seeded by --seed), each run by MFFRLS+MPC and Stanley")
    p.add_argument("--mc-scenario", choices=["mixed", "dlc", "roundabout", "straight"], default="mixed",
                   help="robustness --samples: every sample on this scenario (default mixed: drawn per sample)")
    p.add_argument("--distribution", action="append", default=[], metavar="NAME=LO:HI",
                   help="robustness --samples: draw NAME uniformly on [LO, HI] instead (front_stiffness, "
                        "rear_stiffness, load_kg, dead_time, lag, mu)")
    p.add_argument("--controller", choices=["lqr", "mpc", "mffrls-mpc", "stanley"], default="mffrls-mpc",
                   help="mffrls-mpc: the paper's (MPC on the estimated mass, default); mpc: nominal mass; lqr")
    p.add_argument("--estimator", choices=["joint", "mffrls", "rls"], default="joint",
                   help="mass estimator: joint (mass and road load, the daemon's default), mffrls (the paper's: "
                        "forgetting + Huber, the config's road load) or plain rls (the paper's baseline)")
    p.add_argument("--load", type=_number(float, 0.0, 5000.0, what=" kg"), metavar="KG",
                   help="payload, 0..5000 kg (default per scenario)")
    p.add_argument("--mu", type=_number(float, 0.0, 1.2, low_open=True), help="road friction coefficient, (0, 1.2] "
                                                                          "(default per scenario)")
    p.add_argument("--speed", type=_number(float, 0.0, 150.0, low_open=True, what=" km/h"), metavar="KMH",
                   help="target speed, (0, 150] km/h (default per scenario)")
    p.add_argument("--delay-ms", type=_number(float, 0.0, 500.0, what=" ms"), default=60.0, metavar="MS",
                   help="plant actuator dead time (default 60); the controller keeps steering.delay_propagation_s "
                        "of the vehicle file")
    p.add_argument("--shape", choices=["iso", "falcone"], default="iso", help="dlc reference path")
    p.add_argument("--grade", type=_number(float, -15.0, 15.0, what=" %"), default=0.0, metavar="PERCENT",
                   help="the road's grade, -15..15 %% (uphill positive; the INS pitch reports it; default 0)")
    p.add_argument("--accel", type=_number(float, 0.1, 5.0, what=" m/s^2"), default=None, metavar="MPS2",
                   help="drive: the pulls' acceleration, 0.1..5 m/s^2 (default 0.8)")
    p.add_argument("--plant-model", choices=["own", "mb", "both"], default="own",
                   help="the plant: own (sim/plant.py, default) or mb (the CommonRoad multi-body model, the sim "
                        "extra); both: estimators only")
    p.add_argument("--geometry", choices=["points", "exact"], default=None,
                   help="the path's heading and curvature: derived from its points (default; road: exact) or "
                        "published exactly per point, as a planner does")
    p.add_argument("--outliers", type=_number(float, 0.0, 1.0), default=0.01, metavar="P",
                   help="probability of a gross outlier per sample on accel and torque (default 0.01)")
    p.add_argument("--seed", type=_number(int, 0), default=0, help="random seed of sensors and outliers (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout and nothing else")
    p.add_argument("--plot", metavar="DIR", help="write figures (and for 'all' the table) to DIR")
    p.add_argument("--record", metavar="FILE.mcap", help="write the run to FILE.mcap in the daemon's recording layout "
                                                         "(/cycle, /path) plus the plant's truth (/truth); the record "
                                                         "extra; 'pathtrackd replay FILE.mcap' re-runs it")
    p.set_defaults(func=_cmd_sim)
    return parser


def main(argv: list[str] | None = None) -> int:
    import logging
    args = build_parser().parse_args(argv)
    try:
        level = log_level(args)
        if level is not None:
            logging.getLogger("pathtrackd").setLevel(level)
        return args.func(args)
    except ConfigError as err:
        print(f"pathtrackd: config error: {err}", file=sys.stderr)
        return EXIT_CONFIG


if __name__ == "__main__":
    sys.exit(main())
