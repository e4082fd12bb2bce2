"""The front door (issue 13): --version, the log level, help on every option, one-line
errors for bad simulator arguments, the config schema, and the completeness check."""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys

import pytest

import pathtrackd
from pathtrackd.cli import build_parser, main

EXE = [sys.executable, "-m", "pathtrackd.cli"]


def test_version_names_the_installed_package(capsys):
    with pytest.raises(SystemExit) as ex:
        main(["--version"])
    assert ex.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out == f"pathtrackd {pathtrackd.__version__}" and pathtrackd.__version__[0].isdigit()


def test_every_option_of_every_command_has_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    missing = []
    for name, p in [("pathtrackd", parser), *sub.choices.items()]:
        for action in p._actions:
            if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            if not (action.help or "").strip():
                missing.append(f"{name} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, missing


@pytest.mark.parametrize("args, says", [
    (["--speed", "-5"], "--speed: -5 must be > 0"), (["--mu", "0"], "--mu: 0 must be > 0"),
    (["--load", "-2000"], "--load: -2000 must be >= 0"), (["--outliers", "2"], "--outliers: 2 must be <= 1"),
    (["--speed", "nan"], "not finite"), (["--delay-ms", "x"], "'x' is not a number"),
    (["--workers", "0"], "--workers: 0 must be >= 1")])
def test_bad_simulator_arguments_exit_2_with_one_line(args, says, capsys):
    with pytest.raises(SystemExit) as ex:
        main(["sim", "dlc", *args])
    err = capsys.readouterr().err
    assert ex.value.code == 2 and says in err and err.count("\n") == 1, err


def test_a_bad_argument_from_the_shell_is_one_line_without_a_traceback():
    out = subprocess.run([*EXE, "sim", "dlc", "--mu", "0"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr


def test_log_level_from_the_option_and_the_environment(monkeypatch, capsys):
    log = logging.getLogger("pathtrackd")
    before = log.level
    try:
        monkeypatch.setenv("PATHTRACKD_LOG_LEVEL", "debug")
        assert main(["check-config", "--schema"]) == 0
        assert log.level == logging.DEBUG
        assert main(["--log-level", "error", "check-config", "--schema"]) == 0   # the option wins
        assert log.level == logging.ERROR
        monkeypatch.setenv("PATHTRACKD_LOG_LEVEL", "loud")
        capsys.readouterr()
        assert main(["check-config", "--schema"]) == 2
        assert "PATHTRACKD_LOG_LEVEL='loud'" in capsys.readouterr().err
    finally:
        log.setLevel(before)


def test_schema_is_the_config_models_json_schema(capsys):
    assert main(["check-config", "--schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    vehicle = schema["$defs"]["VehicleConfig"]
    assert vehicle["additionalProperties"] is False
    assert vehicle["properties"]["mass_unladen_kg"]["exclusiveMinimum"] == 500
    assert set(schema["properties"]) >= {"vehicle", "can", "zenoh", "mpc", "estimator"}


def test_complete_refuses_a_file_that_leans_on_the_defaults(tmp_path, capsys):
    thin = tmp_path / "thin.toml"
    thin.write_text('[vehicle]\nid = "van7"\nmass_unladen_kg = 3100.0\n')
    assert main(["check-config", str(thin)]) == 0                 # valid ...
    capsys.readouterr()
    assert main(["check-config", "--complete", str(thin)]) == 2   # ... but not complete
    err = capsys.readouterr().err
    assert "cornering_stiffness_front_npr" in err and "mass_unladen_kg" not in err and err.count("\n") == 1
    for shipped in ("config/ev18.toml", "config/euro_van.toml"):
        assert main(["check-config", "--complete", shipped]) == 0, shipped
