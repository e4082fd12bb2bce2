"""Regenerate the generated parts of docs/interfaces.md and docs/configuration.md from the
code's own sources: the CAN frame tables from config/pathtrackd.dbc (through cantools),
the path message's JSON Schema from its pydantic model, and every config key from the
config model (daemon/config.py). Run ``python docs/generate.py`` after changing any;
``tests/test_docs.py`` fails while a file is out of step.

Each generated part sits between ``<!-- generated: NAME -->`` and ``<!-- end: NAME -->``.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

DOC = Path(__file__).with_name("interfaces.md")
CONFIG_DOC = Path(__file__).with_name("configuration.md")


def can_table(db, senders: tuple[str, ...]) -> str:
    """A markdown table of the frames sent by ``senders``: one row per signal (the E2E
    bytes, CRC and AliveCounter, are in every frame and described above the table)."""
    rows = ["| id | data ID | frame | period | signal | start bit | length | signed | scale | unit | range |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for msg in sorted(db.messages, key=lambda m: m.frame_id):
        if not set(msg.senders) & set(senders):
            continue
        attrs = msg.dbc.attributes
        first = True
        for sig in msg.signals:
            if sig.name in ("CRC", "AliveCounter"):
                continue
            head = (f"0x{msg.frame_id:03X} | 0x{int(attrs['E2EDataID'].value):02X} | {msg.name} | "
                    f"{int(attrs['CycleTimeMs'].value)} ms") if first else " | | |"
            rng = "0..1" if sig.length == 1 else f"{sig.minimum:g}..{sig.maximum:g}"
            rows.append(f"| {head} | {sig.name} | {sig.start} | {sig.length} | {'yes' if sig.is_signed else 'no'} | "
                        f"{sig.scale:g} | {sig.unit or '-'} | {rng} |")
            first = False
    return "\n".join(rows)


def path_schema() -> str:
    from pathtrackd.drivers.path_message import PathMessage
    return "```json\n" + json.dumps(PathMessage.model_json_schema(), indent=1) + "\n```"


def _range(field) -> str:
    import typing
    args = typing.get_args(field.annotation)
    if typing.get_origin(field.annotation) is typing.Literal:
        return ", ".join(repr(a) for a in args)
    lo = hi = None
    lo_open = hi_open = False
    for m in field.metadata:
        for name in ("gt", "ge", "lt", "le"):
            v = getattr(m, name, None)
            if v is None:
                continue
            if name in ("gt", "ge"):
                lo, lo_open = v, name == "gt"
            else:
                hi, hi_open = v, name == "lt"
    if lo is None and hi is None:
        return "-"
    left = "-inf" if lo is None else f"{lo:g}"
    right = "inf" if hi is None else f"{hi:g}"
    return f"{'(' if lo_open or lo is None else '['}{left}, {right}{')' if hi_open or hi is None else ']'}"


def config_tables() -> str:
    """One table per config section: every key, its default, its range and what it does
    (the units are in the names: _s, _m, _kg, _rad, _radps, _mps2, _n ...)."""
    from pathtrackd.daemon.config import Config
    out = []
    for section, field in Config.model_fields.items():
        model = field.annotation
        out.append(f"### [{section}]\n\n{(model.__doc__ or '').strip()}\n")
        out.append("| key | default | range | meaning |\n|---|---|---|---|")
        for key, f in model.model_fields.items():
            default = f.get_default(call_default_factory=True)
            shown = json.dumps(default) if not isinstance(default, float) else f"{default:g}"
            desc = (f.description or "").replace("|", "\\|")
            out.append(f"| `{key}` | `{shown}` | {_range(f)} | {desc} |")
        out.append("")
    return "\n".join(out).rstrip()


def parts() -> dict[str, str]:
    from pathtrackd.drivers.can_codec import load_dbc
    db = load_dbc()
    return {"can-inputs": can_table(db, ("CHASSIS", "INS")), "can-outputs": can_table(db, ("PATHTRACKD",)),
            "path-schema": path_schema()}


def render(text: str, which: dict[str, str] | None = None) -> str:
    """``text`` with every generated part replaced by what the sources give now."""
    for name, body in (parts() if which is None else which).items():
        pattern = re.compile(rf"(<!-- generated: {name} -->\n).*?(<!-- end: {name} -->)", re.S)
        if not pattern.search(text):
            raise ValueError(f"{DOC}: no generated part {name!r}")
        text = pattern.sub(lambda m: m.group(1) + body + "\n" + m.group(2), text)
    return text


def render_config(text: str) -> str:
    return render(text, {"config-keys": config_tables()})


if __name__ == "__main__":
    DOC.write_text(render(DOC.read_text()))
    CONFIG_DOC.write_text(render_config(CONFIG_DOC.read_text()))
    sys.exit(0)
