"""JSON Schemas (draft 2020-12) generated from the msgspec declarations of the wire messages.

onboard.messages builds its `SCHEMAS` (schema name -> schema) with `json_schemas` from its own declarations,
so the schemas of the MCAP channels follow from the Structs: their constraints, with the docstrings as
descriptions. Two things differ from msgspec's own output: patterns use ECMA-262's `$` where the declarations
end in Python's `\\Z` (which, unlike `$`, does not match before a final newline), and the branches of the
never-valid version sentinel (the `other` Struct, which makes a decoder read `v` first) are left out.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import msgspec

__all__ = ["DRAFT", "json_schemas", "schema_of"]

DRAFT = "https://json-schema.org/draft/2020-12/schema"


def _ecma(node: Any, other_ref: dict[str, str]) -> Any:
    """A msgspec schema with ECMA-262 patterns (\\Z -> $), without the `other_ref` branches."""
    if isinstance(node, dict):
        out = {k: _ecma(v, other_ref) for k, v in node.items()}
        if isinstance(out.get("pattern"), str):
            out["pattern"] = out["pattern"].replace("\\Z", "$")
        if isinstance(out.get("anyOf"), list) and other_ref in out["anyOf"]:
            rest = [x for x in out.pop("anyOf") if x != other_ref]
            out.pop("discriminator", None)
            out.update(rest[0] if len(rest) == 1 else {"anyOf": rest})
        return out
    if isinstance(node, list):
        return [_ecma(v, other_ref) for v in node]
    return node


def schema_of(cls: type, other: type) -> dict[str, Any]:
    """The schema of one message type: titled by its SCHEMA_NAME, nested Structs as `meca.<name>` in $defs,
    without the version sentinel `other`."""
    (root,), defs = msgspec.json.schema_components([cls], ref_template="#/$defs/{name}")
    name = root["$ref"].rsplit("/", 1)[1]
    body = dict(defs.pop(name))
    defs.pop(other.__name__, None)
    for def_name, d in defs.items():
        d["title"] = f"meca.{def_name}"
    body["title"] = cls.SCHEMA_NAME  # type: ignore[attr-defined]
    out = {"$schema": DRAFT, **body}
    if defs:
        out["$defs"] = defs
    return _ecma(out, {"$ref": f"#/$defs/{other.__name__}"})


def json_schemas(types: Mapping[str, type], other: type) -> dict[str, dict[str, Any]]:
    """Schema name -> schema of every message type in `types` (schema name -> Struct)."""
    return {name: schema_of(cls, other) for name, cls in types.items()}
