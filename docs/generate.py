"""Regenerate the generated parts of docs/interfaces.md from the code's own sources:
the CAN frame tables from config/pathtrackd.dbc (through cantools) and the path
message's JSON Schema from its pydantic model. Run ``python docs/generate.py`` after
changing either; ``tests/test_docs.py`` fails while the file is out of step.

Each generated part sits between ``<!-- generated: NAME -->`` and ``<!-- end: NAME -->``.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

DOC = Path(__file__).with_name("interfaces.md")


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


def parts() -> dict[str, str]:
    from pathtrackd.drivers.can_codec import load_dbc
    db = load_dbc()
    return {"can-inputs": can_table(db, ("CHASSIS", "INS")), "can-outputs": can_table(db, ("PATHTRACKD",)),
            "path-schema": path_schema()}


def render(text: str) -> str:
    """``text`` with every generated part replaced by what the sources give now."""
    for name, body in parts().items():
        pattern = re.compile(rf"(<!-- generated: {name} -->\n).*?(<!-- end: {name} -->)", re.S)
        if not pattern.search(text):
            raise ValueError(f"{DOC}: no generated part {name!r}")
        text = pattern.sub(lambda m: m.group(1) + body + "\n" + m.group(2), text)
    return text


if __name__ == "__main__":
    DOC.write_text(render(DOC.read_text()))
    sys.exit(0)
