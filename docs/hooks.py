"""MkDocs hook: tables generated from the code, so a page cannot drift from it.

`<!-- enum: module.Class -->` in a page becomes a table of that enum's members, their
values and the comment beside each in the source; `<!-- registers -->` the drives'
register map as the driver uses it (drivers/sc040b.py REGISTERS); `<!-- stops -->` the
stop arbiter's priority (services/stop_arbiter.py PRIORITY)."""

from __future__ import annotations

import enum
import importlib
import inspect
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository's packages

MARKER = re.compile(r"<!-- enum: ([\w.]+) -->")


def enum_table(dotted: str) -> str:
    module, _, name = dotted.rpartition(".")
    cls = getattr(importlib.import_module(module), name)
    if not (inspect.isclass(cls) and issubclass(cls, enum.Enum)):
        raise ValueError(f"{dotted} is not an enum")
    comments = {}
    for line in inspect.getsource(cls).splitlines():
        m = re.match(r"\s*(\w+)\s*=\s*[^#]*#\s*(.*)", line)
        if m:
            comments[m.group(1)] = m.group(2).strip()
    rows = [f"| `{m.name}` | `{m.value}` | {comments.get(m.name, '')} |" for m in cls]
    return "\n".join([f"| {name} | value | meaning |", "|---|---|---|", *rows])


def register_table() -> str:
    from drivers.sc040b import REGISTERS

    def kind(r) -> str:
        return ("int" if r.signed else "uint") + ("32" if r.words == 2 else "16")

    rows = [f"| `{name}` | {r.number} | {kind(r)} | {r.note} |" for name, r in REGISTERS.items()]
    return "\n".join(["| name | register (1-based) | type | meaning |", "|---|---|---|---|", *rows])


def stop_table() -> str:
    """The stop arbiter's priority, from its own table (services/stop_arbiter.py PRIORITY)."""
    from services.stop_arbiter import PRIORITY

    rows = [
        f"| {k} | `{kind.__name__}` | `{cause}` | {why} |" for k, (kind, cause, why) in enumerate(PRIORITY, start=1)
    ]
    return "\n".join(["| order | verdict | cause reported | why there |", "|---|---|---|---|", *rows])


def on_page_markdown(markdown: str, **_: object) -> str:
    markdown = markdown.replace("<!-- registers -->", register_table()).replace("<!-- stops -->", stop_table())
    return MARKER.sub(lambda m: enum_table(m.group(1)), markdown)
