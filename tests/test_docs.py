"""docs/ is the repository's own account of its interfaces and design: its generated
tables are in step with the DBC and the models, every citation of it resolves, nothing
cites a file outside the repository, and the telemetry table lists what the loop sends."""

from __future__ import annotations

import importlib.util
import re
import subprocess
from pathlib import Path

import can

from pathtrackd.daemon.config import Config
from pathtrackd.daemon.loop import ControlLoop
from pathtrackd.daemon.realtime import Notifier
from pathtrackd.drivers.can_codec import load_dbc
from pathtrackd.drivers.chassis_can import ChassisCan

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def generator():
    spec = importlib.util.spec_from_file_location("docs_generate", DOCS / "generate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def tracked_text_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    if not out:                                  # not a git checkout (an unpacked sdist)
        out = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*") if p.is_file() and ".venv" not in p.parts]
    return [ROOT / f for f in out if f.endswith((".py", ".md", ".toml", ".json5", ".service", ".dbc", ".sh"))]


def test_generated_tables_are_in_step_with_the_dbc_and_the_models():
    text = (DOCS / "interfaces.md").read_text()
    assert generator().render(text) == text, "run: python docs/generate.py"
    assert "| 0x200 | 0x51 | STEER_COMMAND | 10 ms | SteeringWheelAngleCmd |" in text
    assert '"const": "pathtrack.path/1"' in text


def test_a_changed_dbc_shows_as_out_of_step():
    gen = generator()
    text = (DOCS / "interfaces.md").read_text()
    stale = text.replace("| 0x110 | 0x31 | CHASSIS_MOTION", "| 0x110 | 0x30 | CHASSIS_MOTION")
    assert stale != text and gen.render(stale) == text


def test_nothing_cites_a_file_outside_the_repository():
    bad = []
    for f in tracked_text_files():
        if f == Path(__file__).resolve():
            continue
        for n, line in enumerate(f.read_text(errors="replace").splitlines(), 1):
            if re.search(r"\.\./shared|shared/spec|(?<![\w/])(INTERFACES|DESIGN)\.md", line):
                bad.append(f"{f.relative_to(ROOT)}:{n}")
    assert not bad, bad


def test_every_citation_of_docs_resolves_to_a_section():
    sections = {p.name: {m.group(1) for m in re.finditer(r"^## (\d+)\.", p.read_text(), re.M)}
                for p in DOCS.glob("*.md")}
    bad = []
    for f in tracked_text_files():
        for m in re.finditer(r"docs/(\w+\.md)(?: §(\d+))?", f.read_text(errors="replace")):
            name, sec = m.group(1), m.group(2)
            if name not in sections or (sec and sec not in sections[name]):
                bad.append(f"{f.relative_to(ROOT)}: {m.group(0)}")
    assert not bad, bad


def test_the_telemetry_table_lists_every_field_the_loop_sends():
    cfg = Config()
    bus = can.Bus(interface="virtual", channel="docs-telemetry")
    try:
        loop = ControlLoop(cfg, ChassisCan(bus, load_dbc(), cfg.can.input_timeout_s), None, Notifier(address=""))
        record = loop.telemetry(0.001, None, None)
    finally:
        bus.shutdown()
    text = (DOCS / "interfaces.md").read_text()
    table = text[text.index("### `<ns>/telemetry`"):text.index("### `<ns>/status`")]
    documented = set(re.findall(r"`(\w+)`", "\n".join(l.split("|")[1] for l in table.splitlines()
                                                       if l.startswith("| `"))))
    assert documented == set(record) - {"schema"}, (set(record) ^ documented)
    # and the record is what the model says, field by field (strict types)
    from pathtrackd.daemon.telemetry import Telemetry
    Telemetry.model_validate(record)
    assert set(Telemetry.model_fields) - {"schema_"} == set(record) - {"schema"}


def test_the_configuration_page_lists_every_key_of_every_section():
    """Issue 24: docs/configuration.md, generated from the config model, is in step, and
    every key of every section is in it with its default."""
    text = (DOCS / "configuration.md").read_text()
    assert generator().render_config(text) == text, "run: python docs/generate.py"
    cfg = Config()
    for section, model in cfg:
        assert f"### [{section}]" in text, section
        for key in type(model).model_fields:
            assert f"| `{key}` |" in text, (section, key)
    assert "| `method` | `\"joint\"` | 'joint', 'mffrls', 'rls' |" in text
