"""The ``pathtrackd`` console script (INTERFACES.md §3).

Exit codes: 0 success, 2 bad configuration / resource (one line on stderr naming it).
"""

from __future__ import annotations

import argparse
import json
import sys

from .config import Config, ConfigError, config_from_dict, dump_toml, load_config

EXIT_CONFIG = 2


def parse_can_options(items: list[str]) -> dict:
    """``KEY=VALUE`` pairs for can.Bus; VALUE parsed as a TOML value (``43113``, ``true``), else a string."""
    import tomllib
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--can-option {item!r}: expected KEY=VALUE")
        try:
            out[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = value
    return out


def _with_overrides(cfg: Config, args: argparse.Namespace) -> Config:
    """Apply the command-line overrides of ``run`` (INTERFACES.md §3) and re-validate."""
    data = {section: model.model_dump() for section, model in cfg}
    if args.can_interface:
        data["can"]["interface"] = args.can_interface
    if args.can_channel:
        data["can"]["channel"] = args.can_channel
    if args.can_option:
        data["can"]["options"] = {**data["can"]["options"], **parse_can_options(args.can_option)}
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
    from .daemon import run_daemon
    cfg = _with_overrides(load_config(args.config), args)
    return run_daemon(cfg)


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo
    return run_demo(plot_path=args.plot, quiet=args.quiet)


def _cmd_check_config(args: argparse.Namespace) -> int:
    cfg = load_config(args.file)
    sys.stdout.write(dump_toml(cfg))
    return 0


def _plant_scale(text: str | None) -> dict:
    from sim.plant import parse_plant_scale
    try:
        return parse_plant_scale(text)
    except ValueError as err:
        raise ConfigError(f"--plant-scale: {err}") from None


def _cmd_sim(args: argparse.Namespace) -> int:
    try:
        from sim.runner import RunOptions, run
    except ImportError as err:  # pragma: no cover - the sim ships with the package
        print(f"pathtrackd: sim unavailable ({err})", file=sys.stderr)
        return 1
    base = load_config(args.vehicle)
    scale = _plant_scale(args.plant_scale)
    if args.plant:
        load_config(args.plant, environ={})        # a bad plant file: exit 2 before anything runs
    if args.scenario == "robustness":
        args.sensors = args.sensors or "field"
        return _robustness(args, base)
    if args.scenario == "all":
        from sim.report import markdown_table, run_all
        results = run_all(args.plot, seed=args.seed, progress=not args.json)
        if args.json:
            json.dump([m for _, m in results], sys.stdout)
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
                      sensors=args.sensors)
    result = run(opts, base)
    if args.plot:
        from pathlib import Path

        from sim.report import plot_tracking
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


def _robustness(args: argparse.Namespace, base: Config) -> int:
    from sim import robustness as rb
    if args.vehicle or args.plant or args.plant_scale or args.sensors != "field":
        raise ConfigError("sim robustness: the matrix runs the built-in config against its own plant box with "
                          "the field sensors; --vehicle, --plant, --plant-scale and --sensors do not apply")
    quick = args.quick
    case_list = rb.cases(plants=(rb.NOMINAL, (1.4, 0.6), (0.6, 1.4), (1.2, 0.7)) if quick else rb.PLANTS,
                         loads=(1000.0,) if quick else rb.LOADS_KG,
                         speeds=(29.0,) if quick else rb.STRAIGHT_SPEEDS_MPS,
                         nominal_seeds=1 if quick else rb.NOMINAL_SEEDS)
    rows = rb.run_matrix(case_list, workers=args.workers, progress=not args.json)
    summary = rb.summarize(rows)
    if args.plot:
        from pathlib import Path
        out = Path(args.plot)
        out.mkdir(parents=True, exist_ok=True)
        rb.plot_matrix(rows, out / "robustness.png")
        (out / "robustness.md").write_text(rb.markdown_table(summary))
        (out / "robustness.json").write_text(json.dumps({"summary": summary, "runs": rows}, indent=1))
    if args.json:
        json.dump({"summary": summary, "runs": rows}, sys.stdout)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(rb.markdown_table(summary))
        if args.plot:
            print(f"table, figure and runs written to {args.plot}/")
    return 0


def _cmd_analyze(args: argparse.Namespace) -> int:
    from sim.analyze import ClosedLoop
    from sim.plant import ActuatorParams, plant_params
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
        from bench.cycle import format_report, run_bench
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pathtrackd", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("check-config", help="validate a config file and print the effective config")
    p.add_argument("file", help="vehicle TOML file")
    p.set_defaults(func=_cmd_check_config)

    p = sub.add_parser("run", help="the daemon: 100 Hz control loop on CAN and Zenoh (what systemd starts)")
    p.add_argument("--config", required=True, metavar="FILE", help="vehicle TOML file")
    p.add_argument("--can-interface")
    p.add_argument("--can-channel")
    p.add_argument("--can-option", action="append", default=[], metavar="KEY=VALUE", help="passed to can.Bus")
    p.add_argument("--namespace", help="Zenoh key prefix (default pathtrack/<vehicle.id>)")
    p.add_argument("--zenoh-mode", choices=["peer", "client"])
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("demo", help="daemon + virtual vehicle + path publisher on embedded defaults")
    p.add_argument("--plot", default="out/demo.png", metavar="FILE", help="summary figure (default out/demo.png)")
    p.add_argument("--quiet", action="store_true", help="no live progress lines")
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

    p = sub.add_parser("sim", help="closed-loop simulation of the paper's experiments; 'robustness' runs the matrix "
                                   "of plants that are not the config")
    p.add_argument("scenario", choices=["mass", "dlc", "roundabout", "straight", "winding", "all", "robustness"])
    p.add_argument("--vehicle", metavar="FILE", help="controller's vehicle TOML (default: built-in EV18)")
    p.add_argument("--plant", metavar="FILE", help="the plant's vehicle TOML (default: the controller's)")
    p.add_argument("--plant-scale", metavar="NAME=FACTOR,...",
                   help="multiply plant parameters: front_stiffness, rear_stiffness, yaw_inertia, cg_position, "
                        "steering_ratio, dead_time, lag, rate, mass")
    p.add_argument("--sensors", choices=["rtk", "field"], default=None,
                   help="sensor profile: rtk (smooth, default) or field (cm/mrad white INS noise, position jumps; "
                        "the robustness matrix's)")
    p.add_argument("--quick", action="store_true", help="robustness: a fast subset (4 plants, +1000 kg, one seed)")
    p.add_argument("--workers", type=int, default=2, metavar="N", help="robustness: parallel runs (default 2)")
    p.add_argument("--controller", choices=["lqr", "mpc", "mffrls-mpc"], default="mffrls-mpc")
    p.add_argument("--estimator", choices=["mffrls", "rls"], default="mffrls")
    p.add_argument("--load", type=float, metavar="KG", help="payload (default per scenario)")
    p.add_argument("--mu", type=float, help="road friction coefficient (default per scenario)")
    p.add_argument("--speed", type=float, metavar="KMH", help="target speed (default per scenario)")
    p.add_argument("--delay-ms", type=float, default=60.0, metavar="MS", help="plant actuator dead time (default 60); the controller keeps steering.delay_propagation_s of the vehicle file")
    p.add_argument("--shape", choices=["iso", "falcone"], default="iso", help="dlc reference path")
    p.add_argument("--outliers", type=float, default=0.01, metavar="P",
                   help="probability of a gross outlier per sample on accel and torque (default 0.01)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout and nothing else")
    p.add_argument("--plot", metavar="DIR", help="write figures (and for 'all' the table) to DIR")
    p.set_defaults(func=_cmd_sim)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as err:
        print(f"pathtrackd: config error: {err}", file=sys.stderr)
        return EXIT_CONFIG


if __name__ == "__main__":
    sys.exit(main())
