"""The ``pathtrackd`` console script (INTERFACES.md §3).

Exit codes: 0 success, 2 bad configuration / resource (one line on stderr naming it).
"""

from __future__ import annotations

import argparse
import sys

from .config import ConfigError, dump_toml, load_config

EXIT_CONFIG = 2


def _cmd_check_config(args: argparse.Namespace) -> int:
    cfg = load_config(args.file)
    sys.stdout.write(dump_toml(cfg))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pathtrackd", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("check-config", help="validate a config file and print the effective config")
    p.add_argument("file", help="vehicle TOML file")
    p.set_defaults(func=_cmd_check_config)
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
