"""The model server: a zenoh queryable that hands out the models of a manifest by sha256.

`meca ground` serves the manifest beside the mission's model (manifest.yaml in its folder) when there is one;
`meca models serve` serves any manifest alone. A query on meca/<fleet>/model/<sha256> (onboard.model_auth)
gets one reply: the model file's bytes as payload and its manifest entry, encoded as a ModelEntry with the
entry's signature, as attachment; a sha256 the manifest does not list gets an error reply naming it. The
files are read and checked against their listed sha256 once, at start: an entry whose file is missing or
changed is left out with one line, and an unsigned entry is served but named (agents refuse it). The
server needs no key: the agents check the entry's signature and the bytes' sha256 themselves.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from onboard.messages import ModelEntry, WireError, encode
from onboard.model import load_manifest
from onboard.model_auth import all_models, entry_of, model_key


@dataclass(frozen=True)
class Served:
    entry: ModelEntry
    data: bytes
    attachment: bytes  # the encoded entry


def read_models(manifest: Path, log: Callable[[str], None]) -> dict[str, Served]:
    """sha256 -> what to serve, of every entry of `manifest` whose file is there with its listed sha256.
    ModelError (onboard.model) for a manifest that cannot be read."""
    served: dict[str, Served] = {}
    for i, raw in enumerate(load_manifest(manifest)):
        try:
            entry = entry_of(raw)
        except WireError as exc:
            log(f"{manifest}: models[{i}] left out: {exc}")
            continue
        path = manifest.parent / raw["file"]
        try:
            data = path.read_bytes()
        except OSError as exc:
            log(f"{manifest}: model {entry.name!r} left out: {path}: {exc.strerror or exc}")
            continue
        if hashlib.sha256(data).hexdigest() != entry.sha256:
            log(f"{manifest}: model {entry.name!r} left out: {path} does not have the listed sha256")
            continue
        if not entry.signature:
            log(f"{manifest}: model {entry.name!r} is not signed: agents refuse it (meca models sign)")
        served[entry.sha256] = Served(entry, data, encode(entry))
    return served


class ModelServer:
    """The queryable of one fleet's models (module docstring). Close it (or the session) before exit."""

    def __init__(self, session: Any, fleet: str, manifest: Path, log: Callable[[str], None]) -> None:
        self.fleet = fleet
        self.manifest = Path(manifest)
        self.models = read_models(self.manifest, log)
        self.served = 0  # replies with a model
        self.refused = 0  # error replies
        self._queryable = session.declare_queryable(all_models(fleet), self._on_query)

    def _on_query(self, query: Any) -> None:  # zenoh's thread: one reply from memory
        sha = str(query.key_expr).rsplit("/", 1)[-1]
        item = self.models.get(sha)
        if item is None:
            self.refused += 1
            query.reply_err(
                f"model {sha[:12]!r}... is not in the manifest {self.manifest.name} of this server"
            )
            return
        self.served += 1
        query.reply(model_key(self.fleet, sha), item.data, attachment=item.attachment)

    def close(self) -> None:
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None
