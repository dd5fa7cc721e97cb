"""Model distribution's keys and signatures: signed manifest entries and signed model switch orders.

Key expressions, for fleet `<fleet>` (beside onboard.keys' layout):

    meca/<fleet>/model/<sha256>   queryable of a model server: the reply's payload is the ONNX file's bytes,
                                  its attachment the encoded ModelEntry (name, sha256, metadata, signature)
    meca/<fleet>/model_switch     SignedModelSwitch: which model (name, sha256) the robots are to run

A manifest entry's signature is HMAC-SHA256 under the fleet key over ENTRY_DOMAIN + the canonical encoding
of the entry's ModelEntry without its signature (name, sha256 and the ONNX metadata, every key and value a
string); the file name and the creation time are not covered, so the entry holds wherever the file is kept.
`meca models sign MANIFEST` writes it into each entry as `signature`. A switch order is signed as a mission
command is (onboard.auth): HMAC over SWITCH_DOMAIN + its canonical encoding, a per-sender seq that must
grow, a time window and the fleet binding.
"""

from __future__ import annotations

import hashlib
import hmac
import itertools
import os
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from onboard.auth import _check_key, _id
from onboard.errors import ConfigError
from onboard.keys import ROOT, check_id
from onboard.messages import (
    AuthError,
    ModelEntry,
    ModelSwitch,
    SignedModelSwitch,
    WireError,
    canonical,
    decode,
)
from onboard.messages import encode as encode_message

ENTRY_DOMAIN = b"meca.ModelEntry.v1\n"
SWITCH_DOMAIN = b"meca.ModelSwitch.v1\n"
MODEL = "model"
MODEL_SWITCH = "model_switch"


def model_key(fleet: str, sha256: str) -> str:
    """The model server's key of one model, by the sha256 (hex) of its file."""
    return f"{ROOT}/{check_id(fleet, 'fleet id')}/{MODEL}/{sha256}"


def all_models(fleet: str) -> str:
    """Every model of the fleet (what a model server's queryable answers on)."""
    return f"{ROOT}/{check_id(fleet, 'fleet id')}/{MODEL}/*"


def model_switch(fleet: str) -> str:
    """Signed model switch orders."""
    return f"{ROOT}/{check_id(fleet, 'fleet id')}/{MODEL_SWITCH}"


# --- Manifest entries --------------------------------------------------------------------------------------


def entry_of(raw: Mapping[str, Any]) -> ModelEntry:
    """The ModelEntry of a manifest entry (onboard.model.load_manifest's dicts); WireError when it cannot be
    one (a name that is not an id, metadata that is not a string mapping, ...)."""
    metadata = raw.get("metadata") or {}
    if not isinstance(metadata, Mapping):
        raise WireError("malformed", f"model {raw.get('name')!r:.40}: metadata is not a mapping")
    entry = ModelEntry(
        name=raw.get("name"),
        sha256=str(raw.get("sha256", "")).lower(),
        metadata={str(k): str(v) for k, v in metadata.items()},
        signature=str(raw.get("signature") or ""),
    )
    return decode(ModelEntry, encode_message(entry))  # the receiver's checks, with the field's path


def entry_mac(entry: ModelEntry, key: bytes) -> str:
    """HMAC-SHA256 (hex) of a manifest entry under the fleet key, its signature left out."""
    unsigned = ModelEntry(entry.name, entry.sha256, dict(entry.metadata))
    return hmac.new(_check_key(key), ENTRY_DOMAIN + canonical(unsigned), hashlib.sha256).hexdigest()


def check_entry(entry: ModelEntry, key: bytes) -> None:
    """AuthError unless the entry carries the fleet key's signature."""
    if not entry.signature:
        raise AuthError("unsigned", f"manifest entry {entry.name!r}: not signed (meca models sign)")
    if not hmac.compare_digest(entry_mac(entry, key), entry.signature):
        raise AuthError("bad_mac", f"manifest entry {entry.name!r}: bad signature (other key or altered)")


def sign_manifest(path: Path, key: bytes) -> list[str]:
    """Write each entry's signature under `key` into the manifest at `path` (atomically, the leading comment
    lines kept); returns the signed entries' names. ModelError (onboard.model) for a manifest it cannot read,
    ConfigError for an entry it cannot sign."""
    import yaml

    from onboard.model import load_manifest

    models = load_manifest(path)
    for i, raw in enumerate(models):
        try:
            raw["signature"] = entry_mac(entry_of(raw), key)
        except WireError as exc:
            raise ConfigError(f"{path}: models[{i}] cannot be signed: {exc}") from None
    lines = path.read_text().splitlines(keepends=True)
    header = "".join(itertools.takewhile(lambda line: line.startswith("#"), lines))
    out = header + yaml.safe_dump({"models": models}, sort_keys=False, width=120)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(out)
    os.chmod(tmp, path.stat().st_mode & 0o777)
    os.replace(tmp, path)
    return [m["name"] for m in models]


# --- Switch orders -----------------------------------------------------------------------------------------


def switch_mac(switch: ModelSwitch, key: bytes) -> str:
    return hmac.new(_check_key(key), SWITCH_DOMAIN + canonical(switch), hashlib.sha256).hexdigest()


class SwitchSigner:
    """The operator's side: numbers (seq = max(last + 1, clock())) and signs switch orders."""

    def __init__(self, key: bytes, fleet: str, sender: str, clock: Callable[[], int] = time.time_ns) -> None:
        self._key = _check_key(key)
        self.fleet = _id("fleet", fleet)
        self.sender = _id("sender", sender)
        self._clock = clock
        self._last_seq = -1

    def sign(self, name: str, sha256: str, robots: tuple[str, ...] = ()) -> bytes:
        now = int(self._clock())
        self._last_seq = max(self._last_seq + 1, now)
        switch = ModelSwitch(self._last_seq, now, self.fleet, self.sender, tuple(robots), name, sha256)
        return encode_message(SignedModelSwitch(switch, switch_mac(switch, self._key)))


class SwitchVerifier:
    """An agent's side: accepts a SignedModelSwitch only when authentic, for its fleet, fresh (t_ns within
    window_ns of clock(), not before not_before_ns) and above the sender's last seq. Raises AuthError
    (reasons as onboard.auth's) or WireError for a malformed payload. Thread-safe."""

    def __init__(
        self,
        key: bytes,
        fleet: str,
        clock: Callable[[], int] = time.time_ns,
        window_ns: int = 2_000_000_000,
        not_before_ns: int | None = None,
    ) -> None:
        self._key = _check_key(key)
        self.fleet = _id("fleet", fleet)
        self._clock = clock
        self.window_ns = window_ns
        self.not_before_ns = not_before_ns
        self._last_seq: dict[str, int] = {}
        self._lock = threading.Lock()

    def verify(self, payload: bytes) -> ModelSwitch:
        signed = decode(SignedModelSwitch, payload)
        s = signed.switch
        if not hmac.compare_digest(switch_mac(s, self._key), signed.mac):
            raise AuthError(
                "bad_mac", f"model switch seq {s.seq} from {s.sender}: bad MAC (forged or altered)"
            )
        if s.fleet != self.fleet:
            raise AuthError(
                "wrong_fleet", f"model switch for fleet {s.fleet!r}, this is fleet {self.fleet!r}"
            )
        with self._lock:
            last = self._last_seq.get(s.sender)
            if last is not None and s.seq <= last:
                raise AuthError("replayed", f"model switch seq {s.seq} from {s.sender} not above {last}")
            now = int(self._clock())
            if abs(s.t_ns - now) > self.window_ns:
                raise AuthError("stale", f"model switch t_ns is {(now - s.t_ns) / 1e9:.3f} s off this clock")
            if self.not_before_ns is not None and s.t_ns < self.not_before_ns:
                raise AuthError("stale", "model switch signed before this agent started (a replay?)")
            self._last_seq[s.sender] = s.seq
        return s
