"""``swarmd log export --csv DIR``: one CSV per channel and drone, columns documented.

``DIR/<drone>/<channel>.csv`` (``/gamma/rx`` becomes ``gamma_rx.csv``) has one row per
message. The first columns are the same in every file:

- ``log_time_ns``: the MCAP log time, the recording daemon's wall clock in ns since the epoch;
- ``t_s``: seconds on the common time base (the first file's clock, after the clock offsets
  estimated from message ages are applied; see ``swarmd log summary``), so the rows of
  different drones can be merged by sorting on it.

The other columns are the message's fields in the order of the channel's JSON Schema as stored
in the file, nested objects flattened with dots (``pose.position.x``); a non-finite float is
an empty cell. ``DIR/COLUMNS.md`` lists every column of every CSV with its description from
the schema. Fields the schema leaves open (``/status`` ``rejected``, ``/mavlink`` ``fields``)
are written as a JSON object in one cell.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from swarmd.analysis.merge import estimate_offsets
from swarmd.analysis.summary import load_digests
from swarmd.recorder import read_messages

__all__ = ["columns_of", "export_csv"]

LEAD = (("log_time_ns", "MCAP log time: the recording daemon's wall clock, ns since the Unix "
         "epoch"),
        ("t_s", "seconds since the Unix epoch on the common time base (the first file's clock, "
         "clock offsets applied)"))


def columns_of(schema: Mapping[str, Any], prefix: str = "") -> list[tuple[str, str]]:
    """(column, description) for every leaf of an object schema, in schema order."""
    out: list[tuple[str, str]] = []
    for name, sub in schema.get("properties", {}).items():
        col = f"{prefix}{name}"
        if sub.get("type") == "object" and sub.get("properties"):
            out.extend(columns_of(sub, col + "."))
        else:
            desc = str(sub.get("description", sub.get("title", "")))
            if sub.get("type") == "object":
                desc += " (a JSON object)"
            out.append((col, desc))
    return out


def _cell(msg: Mapping[str, Any], col: str) -> Any:
    value: Any = msg
    for part in col.split("."):
        if not isinstance(value, Mapping):
            return ""
        value = value.get(part)
    if value is None:
        return ""
    if isinstance(value, dict | list):
        return json.dumps(value, separators=(",", ":"))
    if isinstance(value, bool):
        return "true" if value else "false"
    return value


def _file_name(topic: str) -> str:
    return topic.strip("/").replace("/", "_") or "root"


def export_csv(paths: Sequence[str | Path], out: str | Path, *,
               align: bool | None = None) -> list[Path]:
    """Write the CSVs and COLUMNS.md; returns the CSV paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    digests = load_digests(paths)
    co = estimate_offsets(digests, apply=align)
    written: list[Path] = []
    docs: dict[str, list[tuple[str, str]]] = {}
    for d, path in zip(digests, paths, strict=True):
        shift = co.shift(d.drone)
        folder = out / _safe(d.drone)
        folder.mkdir(parents=True, exist_ok=True)
        writers: dict[str, tuple[Any, list[str], IO[str]]] = {}
        stream = read_messages(path)
        try:
            for topic, t_ns, msg in stream:
                w = writers.get(topic)
                if w is None:
                    schema = stream.schemas.get(topic, {})
                    cols = columns_of(schema) or [(k, "") for k in msg]
                    docs.setdefault(topic, cols)
                    p = folder / f"{_file_name(topic)}.csv"
                    f: IO[str] = p.open("w", newline="")
                    cw = csv.writer(f)
                    cw.writerow([c for c, _ in LEAD] + [c for c, _ in cols])
                    w = writers[topic] = (cw, [c for c, _ in cols], f)
                    written.append(p)
                cw, names, _ = w
                cw.writerow([t_ns, f"{t_ns * 1e-9 - shift:.9f}",
                             *(_cell(msg, c) for c in names)])
        finally:
            for _, _, f in writers.values():
                f.close()
    lines = ["# Columns of the CSV files written by `swarmd log export`", "",
             "One folder per drone, one file per channel (`/gamma/rx` -> `gamma_rx.csv`), one "
             "row per message. Empty cell: null (a non-finite float).", ""]
    if len(digests) > 1:
        lines += [f"Clock offsets against {co.reference} "
                  f"({'applied to t_s' if co.applied else 'not applied'}): "
                  + ", ".join(f"{k} {v * 1e3:+.3f} ms" for k, v in co.offsets.items()), ""]
    for topic in sorted(docs):
        lines += [f"## {topic} ({_file_name(topic)}.csv)", "", "| column | meaning |",
                  "|---|---|"]
        lines += [f"| `{c}` | {desc} |" for c, desc in (*LEAD, *docs[topic])]
        lines.append("")
    (out / "COLUMNS.md").write_text("\n".join(lines))
    return written


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "drone"
