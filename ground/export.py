"""`meca log export --csv DIR`: one CSV file per topic of a flight log, the JSON fields flattened into columns.

File names: the topic with `/` replaced by `.` (`meca.demo.mocap.csv`, `meca.demo.robot.r1.cmd.csv`,
`log.csv`); payloads a topic's strict decoding rejected when recorded go to `<name>.rejected.csv` (hex).
Columns: `log_time_ns` (recorder receive time), `publish_time_ns` (the message's t_ns), `sequence`, then every
field of the JSON object, nested names joined with `.`: `{"velocity_mps": [0.1, 0.2]}` gives
`velocity_mps.0, velocity_mps.1`; a list of objects that all have an `id` (or `name`) is keyed by it, so a
mocap frame gives `bodies.r1.position_m.0`, `bodies.r1.valid`, ... whatever the body order. A column a
message lacks is empty; true/false are written as `true`/`false`, null as empty. The foxglove `/scene`
channel (derived from the mocap frames, thousands of nested fields) is left out unless asked for.
An incomplete file (its recorder was killed) is read up to its last complete record, with a warning.
"""

from __future__ import annotations

import csv
import fnmatch
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.records import Channel

from ground.flightlog.reader import Message, ReadState, channel_messages
from onboard.errors import ConfigError

BASE_COLUMNS = ("log_time_ns", "publish_time_ns", "sequence")
SCENE_TOPIC = "/scene"


@dataclass(frozen=True)
class ExportedTopic:
    """One written CSV: the topic, the file, its data rows and columns."""

    topic: str
    path: Path
    rows: int
    columns: int


def csv_name(topic: str, rejected: bool = False) -> str:
    """The CSV file name of a topic (module docstring)."""
    stem = topic.strip("/").replace("/", ".") or "root"
    return f"{stem}.rejected.csv" if rejected else f"{stem}.csv"


def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """A JSON value as {column: scalar} (module docstring)."""
    out: dict[str, Any] = {}
    _flatten(obj, prefix, out)
    return out


def _flatten(obj: Any, prefix: str, out: dict[str, Any]) -> None:
    if isinstance(obj, dict):
        if not obj and prefix:
            out[prefix] = ""
        for k, v in obj.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(obj, list):
        key = None
        if obj and all(isinstance(v, dict) for v in obj):
            for name in ("id", "name"):
                labels = [v.get(name) for v in obj]
                if all(isinstance(x, str) for x in labels) and len(set(labels)) == len(labels):
                    key = name
                    break
        if not obj and prefix:
            out[prefix] = ""
        for i, v in enumerate(obj):
            label = v[key] if key else str(i)
            if key:
                v = {kk: vv for kk, vv in v.items() if kk != key}
            _flatten(v, f"{prefix}.{label}" if prefix else label, out)
    else:
        out[prefix or "value"] = obj


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if v is True:
        return "true"
    if v is False:
        return "false"
    return v


def _selected(topic: str, patterns: Sequence[str] | None, include_scene: bool) -> bool:
    if patterns:
        return any(fnmatch.fnmatchcase(topic, p) for p in patterns)
    return include_scene or topic != SCENE_TOPIC


def _row(ch: Channel, msg: Message) -> tuple[str, dict[str, Any]]:
    """(file name, row) of one message."""
    base = {"log_time_ns": msg.log_time, "publish_time_ns": msg.publish_time, "sequence": msg.sequence}
    if ch.message_encoding == "json":
        try:
            obj = json.loads(msg.data)
        except ValueError:
            return csv_name(ch.topic, True), base | {"payload_hex": msg.data.hex()}
        return csv_name(ch.topic), base | flatten(obj if isinstance(obj, dict) else {"value": obj})
    return csv_name(ch.topic, True), base | {"payload_hex": msg.data.hex()}


def export_csv(
    source: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    topics: Iterable[str] | None = None,
    include_scene: bool = False,
    warnings: list[str] | None = None,
) -> list[ExportedTopic]:
    """Write one CSV per topic of the flight log into out_dir (created); topics: fnmatch patterns (default:
    every topic but /scene). Two passes over the file: the columns first, then the rows."""
    patterns = list(topics) if topics else None
    warnings = warnings if warnings is not None else []
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    state = ReadState(size=0)
    columns: dict[str, dict[str, None]] = {}  # file -> ordered set of columns
    names: dict[str, str] = {}
    for ch, msg in channel_messages(source, state):
        if not _selected(ch.topic, patterns, include_scene):
            continue
        name, row = _row(ch, msg)
        cols = columns.setdefault(name, dict.fromkeys(BASE_COLUMNS))
        names[name] = ch.topic
        for c in row:
            if c not in cols:
                cols[c] = None
    damage = state.damage()
    if damage is not None:
        warnings.append(f"{source} is incomplete: {damage}; exported what lies in its complete records")
    files = {}
    writers = {}
    rows: dict[str, int] = {}
    try:
        for name, cols in columns.items():
            fh = files[name] = open(out / name, "w", newline="")  # noqa: SIM115 - closed below
            writers[name] = csv.DictWriter(fh, fieldnames=list(cols), restval="")
            writers[name].writeheader()
            rows[name] = 0
        for ch, msg in channel_messages(source):
            if not _selected(ch.topic, patterns, include_scene):
                continue
            name, row = _row(ch, msg)
            writers[name].writerow({k: _cell(v) for k, v in row.items()})
            rows[name] += 1
    finally:
        for fh in files.values():
            fh.close()
    return [
        ExportedTopic(names[name], out / name, rows[name], len(columns[name])) for name in sorted(columns)
    ]
