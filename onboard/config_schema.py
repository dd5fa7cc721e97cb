"""The table-driven validation engine behind onboard.config: a YAML reader that rejects duplicate keys and
reads YAML 1.2 floats, the checks of one value (`Num`, `Str`, `FilePath`, ... each with its type and range),
the `Section`/`Record` walkers that apply a table of checks to a mapping (a `Record`'s table is a frozen
dataclass whose fields carry their check, see `checked`), and the file-level steps shared by the fleet and
mission loaders (`fileversion`, unique ids). It knows no config key itself: the keys, the rules across keys
and the fleet key are onboard.config's, which stays the one module to import. Like it, this module imports only
the standard library and PyYAML.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from onboard.errors import ConfigError
from onboard.keys import ID_PATTERN

FILEVERSION = 1

# Names that appear in zenoh key expressions (meca/<fleet>/robot/<id>/...): no '/', '*', '$', '?', '#'.
NAME_RE = re.compile(ID_PATTERN)  # ids of robots, bodies and fleets (fullmatch): onboard.keys.ID_PATTERN
NAME_DESC = "a name of 1 to 64 letters, digits, '_' or '-' that starts with a letter or digit"


# --- Reading YAML -------------------------------------------------------------------------------------------


class _Loader(yaml.SafeLoader):
    """yaml.SafeLoader that also reads YAML 1.2 floats such as 1e-3 (PyYAML alone reads them as strings)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+][0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def _check_duplicates(node: yaml.Node, where: str, label: str) -> None:
    """Reject a mapping that names a key twice (yaml.safe_load would silently keep the last one)."""
    if isinstance(node, yaml.MappingNode):
        seen: set[Any] = set()
        for key_node, value_node in node.value:
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else None
            if key is not None:
                if key in seen:
                    line = key_node.start_mark.line + 1
                    raise ConfigError(f"{label}: {_join(where, key)}: duplicate key (again on line {line})")
                seen.add(key)
            _check_duplicates(value_node, _join(where, str(key)), label)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _check_duplicates(item, f"{where}[{i}]", label)


def read_yaml(path: str | os.PathLike[str]) -> Any:
    label = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            f"{label}: file not found (run from the repository root or pass its path)"
        ) from None
    except UnicodeDecodeError:
        raise ConfigError(f"{label}: not a UTF-8 text file") from None
    except OSError as exc:
        raise ConfigError(f"{label}: cannot read: {exc.strerror}") from None
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_duplicates(node, "", label)
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{label}: {where}YAML error: {' '.join(str(problem).split())}") from None
    finally:
        loader.dispose()


# --- The schema walker --------------------------------------------------------------------------------------


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


@dataclass(frozen=True)
class Ctx:
    label: str  # the file as the user named it, for messages
    base: Path  # the file's folder, absolute, for relative paths

    def fail(self, where: str, message: str) -> ConfigError:
        return ConfigError(f"{self.label}: {where}: {message}" if where else f"{self.label}: {message}")


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


class Check:
    """The type and range of one value: `parse` returns the value to store or raises ConfigError."""

    desc = "a value"

    def parse(self, value: Any, ctx: Ctx, where: str) -> Any:
        raise NotImplementedError

    def bad(self, value: Any, ctx: Ctx, where: str) -> ConfigError:
        return ctx.fail(where, f"expected {self.desc}, got {_show(value)}")


class Num(Check):
    """A finite number in a range; an int is accepted for a float, a bool never is."""

    def __init__(
        self,
        lo: float,
        hi: float,
        *,
        lo_open: bool = False,
        hi_open: bool = False,
        integer: bool = False,
        desc: str | None = None,
    ) -> None:
        self.lo, self.hi, self.lo_open, self.hi_open, self.integer = lo, hi, lo_open, hi_open, integer
        kind = "an integer" if integer else "a number"
        interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        self.desc = desc or f"{kind} in {interval}"

    def parse(self, value: Any, ctx: Ctx, where: str) -> Any:
        allowed = (int,) if self.integer else (int, float)
        if isinstance(value, bool) or not isinstance(value, allowed) or not math.isfinite(value):
            raise self.bad(value, ctx, where)
        if value < self.lo or value > self.hi or (self.lo_open and value == self.lo):
            raise self.bad(value, ctx, where)
        if self.hi_open and value == self.hi:
            raise self.bad(value, ctx, where)
        return int(value) if self.integer else float(value)


class Bool(Check):
    desc = "true or false"

    def parse(self, value: Any, ctx: Ctx, where: str) -> Any:
        if not isinstance(value, bool):
            raise self.bad(value, ctx, where)
        return value


class Str(Check):
    """A non-empty string, optionally one of a few choices or matching a pattern."""

    def __init__(
        self, *, choices: tuple[str, ...] = (), pattern: re.Pattern[str] | None = None, desc: str = ""
    ) -> None:
        self.choices, self.pattern = choices, pattern
        self.desc = desc or (
            "one of " + ", ".join(repr(c) for c in choices) if choices else "a non-empty string"
        )

    def parse(self, value: Any, ctx: Ctx, where: str) -> Any:
        if isinstance(value, bool):  # YAML 1.1 reads yes/no/on/off/true/false unquoted as booleans
            raise ctx.fail(where, f"expected {self.desc}, got {value!r} (quote it to mean the word)")
        if not isinstance(value, str) or not value.strip():
            raise self.bad(value, ctx, where)
        if self.choices and value not in self.choices:
            raise self.bad(value, ctx, where)
        if self.pattern is not None and not self.pattern.fullmatch(value):
            raise self.bad(value, ctx, where)
        return value


class FilePath(Check):
    """A file path, relative to the config file's folder (`~` is expanded); stored absolute."""

    def __init__(self, *, nullable: bool = False) -> None:
        self.nullable = nullable
        self.desc = "a file path or null" if nullable else "a file path"

    def parse(self, value: Any, ctx: Ctx, where: str) -> Any:
        if value is None and self.nullable:
            return None
        if not isinstance(value, str) or not value.strip():
            raise self.bad(value, ctx, where)
        return Path(os.path.normpath(ctx.base / Path(value).expanduser()))


class WordOrPath(Check):
    """One of a few words, kept as it is, or else a path relative to the config file's folder, stored absolute
    (e.g. auth.robot_keys: "derived" or a folder)."""

    def __init__(self, words: tuple[str, ...]) -> None:
        self.words = words
        self.desc = " or ".join(repr(w) for w in words) + " or a path"

    def parse(self, value: Any, ctx: Ctx, where: str) -> Any:
        if not isinstance(value, str) or not value.strip():
            raise self.bad(value, ctx, where)
        if value in self.words:
            return value
        return str(Path(os.path.normpath(ctx.base / Path(value).expanduser())))


class OneOf(Check):
    """One of a few integers (e.g. the baud rates a serial port supports); a bool is never one."""

    def __init__(self, values: tuple[int, ...]) -> None:
        self.values = values
        self.desc = "one of " + ", ".join(str(v) for v in values)

    def parse(self, value: Any, ctx: Ctx, where: str) -> Any:
        if isinstance(value, bool) or not isinstance(value, int) or value not in self.values:
            raise self.bad(value, ctx, where)
        return value


class Vec(Check):
    """A fixed-length list of numbers, stored as a tuple."""

    def __init__(self, n: int, item: Num) -> None:
        self.n, self.item = n, item
        self.desc = f"a list of {n} numbers"

    def parse(self, value: Any, ctx: Ctx, where: str) -> Any:
        if not isinstance(value, list) or len(value) != self.n:
            raise self.bad(value, ctx, where)
        return tuple(self.item.parse(v, ctx, f"{where}[{i}]") for i, v in enumerate(value))


class ListOf(Check):
    """A list of items of one kind, stored as a tuple."""

    def __init__(self, item: Check, *, min_len: int = 0) -> None:
        self.item, self.min_len = item, min_len
        self.desc = (
            f"a list of at least {min_len} entries"
            if min_len > 1
            else "a non-empty list"
            if min_len
            else "a list"
        )

    def parse(self, value: Any, ctx: Ctx, where: str) -> Any:
        if value is None and self.min_len == 0:
            return ()
        if not isinstance(value, list) or len(value) < self.min_len:
            raise self.bad(value, ctx, where)
        return tuple(self.item.parse(v, ctx, f"{where}[{i}]") for i, v in enumerate(value))


REQUIRED = object()  # a key that must be present
ABSENT = object()  # an optional key that is left out of the result when absent


class Section(Check):
    """A mapping with a fixed table of keys {key: (check, default)}; returns a dict, defaults filled in."""

    desc = "a mapping of keys to values"

    def __init__(self, table: Mapping[str, tuple[Check, Any]]) -> None:
        self.table = dict(table)

    def parse(self, value: Any, ctx: Ctx, where: str) -> Any:
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise self.bad(value, ctx, where)
        for key in value:
            if key not in self.table:
                close = difflib.get_close_matches(str(key), list(self.table), n=1)
                hint = f"did you mean {close[0]!r}?" if close else f"expected one of {', '.join(self.table)}"
                raise ctx.fail(_join(where, str(key)), f"unknown key ({hint})")
        out: dict[str, Any] = {}
        for key, (check, default) in self.table.items():
            if key in value:
                out[key] = check.parse(value[key], ctx, _join(where, key))
            elif default is REQUIRED:
                raise ctx.fail(_join(where, key), "missing required key")
            elif default is not ABSENT:
                out[key] = default
        return out


class MapOf(Check):
    """A mapping from names to sections of one kind (e.g. robot_types), returned as a dict."""

    desc = "a mapping of names to sections"

    def __init__(self, item: Check) -> None:
        self.item = item

    def parse(self, value: Any, ctx: Ctx, where: str) -> Any:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise self.bad(value, ctx, where)
        out = {}
        for name, item in value.items():
            if not isinstance(name, str) or not NAME_RE.fullmatch(name):
                raise ctx.fail(_join(where, str(name)), f"expected the key to be {NAME_DESC}")
            out[name] = self.item.parse(item, ctx, _join(where, name))
        return out


class Record(Section):
    """A section whose table is a frozen dataclass: each field's check is in its metadata, its default is the
    dataclass default. Fields without a check (set by the loader, e.g. `source`) are keyword arguments of
    `parse`."""

    def __init__(self, cls: type) -> None:
        self.cls = cls
        table = {}
        for f in dataclasses.fields(cls):
            check = f.metadata.get("check")
            if check is None:
                continue
            default = REQUIRED if f.default is dataclasses.MISSING else f.default
            table[f.name] = (check, default)
        super().__init__(table)

    def parse(self, value: Any, ctx: Ctx, where: str, **extra: Any) -> Any:
        return self.cls(**super().parse(value, ctx, where), **extra)


def checked(check: Check, default: Any = dataclasses.MISSING) -> Any:
    """A dataclass field that the loader validates with `check`; without a default the key is required."""
    return field(default=default, metadata={"check": check})


def top_mapping(data: Any, ctx: Ctx) -> dict[str, Any]:
    """The top-level mapping of a config file, after checking `fileversion` (first: a newer file's keys are
    better explained by its version than by a list of unknown keys)."""
    if data is None:
        raise ctx.fail("", "the file is empty (expected a mapping of keys)")
    if not isinstance(data, dict):
        raise ctx.fail("", f"expected a mapping of keys at the top level, got {_show(data)}")
    if "fileversion" not in data:
        raise ctx.fail("fileversion", f"missing required key (this loader reads fileversion: {FILEVERSION})")
    version = data["fileversion"]
    if isinstance(version, bool) or version != FILEVERSION or not isinstance(version, int):
        raise ctx.fail("fileversion", f"expected {FILEVERSION}, got {_show(version)}")
    return {k: v for k, v in data.items() if k != "fileversion"}


def context_of(path: str | os.PathLike[str]) -> Ctx:
    return Ctx(label=str(path), base=Path(os.path.abspath(path)).parent)


def unique(items: tuple[Any, ...], attr: str, section: str, ctx: Ctx, taken: dict[str, str] | None = None):
    seen: dict[str, str] = dict(taken or {})
    for i, item in enumerate(items):
        value = getattr(item, attr)
        if value in seen:
            raise ctx.fail(f"{section}[{i}].{attr}", f"{value!r} is already used by {seen[value]}")
        seen[value] = f"{section}[{i}]"
    return seen
