"""An agent's side of model distribution: switch orders in, the model fetched and verified, kept on the robot.

Flow (onboard.model_auth has the keys and signatures):

    meca/<fleet>/model_switch  SignedModelSwitch, verified in the zenoh callback (fleet key, seq, time window,
                               fleet); one not naming this robot (robots non-empty) is ignored
    main loop (`poll`)         refuses an order while a mission is active (ARMED, RUNNING or HOLD: one log
                               line, nothing fetched); else starts one fetch thread
    fetch thread               a zenoh get on meca/<fleet>/model/<sha256>; of the replies, the first not
                               above the size cap (MAX_MODEL_BYTES) whose bytes have the ordered sha256
                               and whose ModelEntry (the attachment) is the ordered one, signed under the
                               fleet key; the file is written to the model folder and loaded as a
                               PolicyModel (onboard.model's checks of the metadata against onboard.spec),
                               whose ONNX metadata must equal the signed entry's
    main loop (`poll`)         swaps the checked model in when still no mission is active and records it as
                               the folder's current model; any failure: one line, the running model stays

The model folder (`meca onboard --model-dir`, default `default_model_dir`) is robot-local: <sha256>.onnx,
<sha256>.entry.json (the signed ModelEntry as served) and `current`, the sha256 of the model to run. At start
an agent runs the folder's current model when it verifies again (file sha256, signed entry, metadata) instead
of the mission's `model`; an explicit `--model` runs that file instead. A current model that no longer
verifies is named in one line and the mission's model runs.
"""

from __future__ import annotations

import hashlib
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from onboard import state
from onboard.clock import Clock
from onboard.errors import ConfigError, ProtocolError
from onboard.messages import ModelEntry, ModelSwitch, WireError, decode, encode
from onboard.model import ModelError, PolicyModel, file_sha256
from onboard.model_auth import SwitchVerifier, check_entry, model_key, model_switch

ACTIVE_STATES = (state.ARMED, state.RUNNING, state.HOLD)  # a mission is active: no model switch
FETCH_TIMEOUT_S = 10.0  # a model server's answer [s, wall time]
MAX_MODEL_BYTES = 64 * 1024 * 1024  # a served model above this is refused before it is copied or hashed
CURRENT = "current"
REJECT_LOG_PERIOD_S = 1.0  # at most one line a second about orders that failed verification


def default_model_dir(fleet: str, robot_id: str) -> Path:
    """$STATE_DIRECTORY/models/<fleet>/<robot> under systemd (StateDirectory=meca), else
    $XDG_STATE_HOME/meca/models/<fleet>/<robot> (~/.local/state when unset)."""
    systemd = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    if systemd:
        base = Path(systemd) / "models"
    else:
        xdg = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
        base = Path(xdg) / "meca" / "models"
    return base / fleet / robot_id


def _write(path: Path, data: bytes) -> None:
    """Write atomically (a temporary file, fsync, rename), readable by the owner only."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


class ModelStore:
    """The robot-local model folder (module docstring)."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)

    def paths(self, sha256: str) -> tuple[Path, Path]:
        return self.folder / f"{sha256}.onnx", self.folder / f"{sha256}.entry.json"

    def current(self) -> str | None:
        try:
            text = (self.folder / CURRENT).read_text().strip()
        except FileNotFoundError:
            return None
        return text or None

    def save(self, data: bytes, entry: ModelEntry) -> Path:
        self.folder.mkdir(parents=True, exist_ok=True, mode=0o700)
        model_path, entry_path = self.paths(entry.sha256)
        _write(model_path, data)
        _write(entry_path, encode(entry))
        return model_path

    def discard(self, sha256: str) -> None:
        for p in self.paths(sha256):
            p.unlink(missing_ok=True)

    def select(self, sha256: str) -> None:
        self.folder.mkdir(parents=True, exist_ok=True, mode=0o700)
        _write(self.folder / CURRENT, f"{sha256}\n".encode())


def check_model(model: PolicyModel, entry: ModelEntry) -> None:
    """ModelError unless the loaded model is the entry's: same sha256, the signed metadata exactly."""
    if model.sha256 != entry.sha256:
        raise ModelError(
            f"{model.path}: sha256 {model.sha256[:12]}... is not the entry's {entry.sha256[:12]}..."
        )
    if model.metadata != dict(entry.metadata):
        diff = sorted(set(model.metadata.items()) ^ set(entry.metadata.items()))
        raise ModelError(
            f"{model.path}: ONNX metadata differs from the signed entry {entry.name!r} (at {diff[0][0]!r})"
        )


def load_stored(store: ModelStore, sha256: str, key: bytes) -> tuple[PolicyModel, ModelEntry]:
    """The folder's model `sha256`, verified as a fetched one is. ModelError / WireError when it fails."""
    model_path, entry_path = store.paths(sha256)
    try:
        entry = decode(ModelEntry, entry_path.read_bytes())
    except FileNotFoundError:
        raise ModelError(f"{entry_path}: no such entry file") from None
    if entry.sha256 != sha256:
        raise ModelError(f"{entry_path}: entry of sha256 {entry.sha256[:12]}..., not {sha256[:12]}...")
    check_entry(entry, key)
    if not model_path.is_file():
        raise ModelError(f"{model_path}: no such model file")
    if file_sha256(model_path) != sha256:
        raise ModelError(f"{model_path}: sha256 does not match its name (file changed)")
    model = PolicyModel(model_path)
    check_model(model, entry)
    return model, entry


def fetch(
    session: Any,
    fleet: str,
    switch: ModelSwitch,
    key: bytes,
    timeout_s: float,
    max_bytes: int = MAX_MODEL_BYTES,
) -> tuple[bytes, ModelEntry]:
    """The ordered model's bytes and signed entry from a model server; ModelError naming why when no reply
    has both right (the last reply's reason, or that none came). A reply bigger than max_bytes is refused
    by its length, before its bytes are copied out of zenoh or hashed."""
    import zenoh

    replies = session.get(
        model_key(fleet, switch.sha256), timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE
    )
    why = f"no model server answered on {model_key(fleet, switch.sha256)} within {timeout_s:g} s"
    for reply in replies:
        if reply.ok is None:
            why = f"the model server refused: {reply.err.payload.to_string()[:160]}"
            continue
        sample = reply.ok
        size = len(sample.payload)
        if size > max_bytes:
            cap = f"{max_bytes} bytes ({max_bytes / 2**20:.1f} MiB)"
            why = f"the model served is {size} bytes, above the cap of {cap}"
            continue
        data = sample.payload.to_bytes()
        try:
            if sample.attachment is None:
                raise ModelError("the reply has no manifest entry")
            entry = decode(ModelEntry, sample.attachment.to_bytes())
            got = hashlib.sha256(data).hexdigest()
            if got != switch.sha256:
                raise ModelError(f"the bytes served have sha256 {got[:12]}..., not {switch.sha256[:12]}...")
            if entry.sha256 != switch.sha256 or entry.name != switch.name:
                raise ModelError(
                    f"the manifest entry served is {entry.name!r} ({entry.sha256[:12]}...), "
                    f"not {switch.name!r} (not in the server's manifest under that name?)"
                )
            check_entry(entry, key)
        except (ModelError, ProtocolError) as exc:
            why = str(exc)
            continue
        return data, entry
    raise ModelError(why)


class ModelSwitcher:
    """An agent's model switching (module docstring). `initial` picks the model to start with; `start`
    declares the switch subscriber on the agent's session; `poll` (the agent's main loop, each pass) returns
    a checked PolicyModel to swap in, else None. folder: the model folder (None: `default_model_dir`); log:
    one line to the agent's log (None: stderr, as the agent writes its lines); max_model_bytes: the size cap
    of a fetched model."""

    def __init__(
        self,
        fleet: str,
        robot_id: str,
        key: bytes,
        folder: Path | None,
        clock: Clock,
        log: Callable[[str], None] | None = None,
        fetch_timeout_s: float = FETCH_TIMEOUT_S,
        max_model_bytes: int = MAX_MODEL_BYTES,
    ) -> None:
        if max_model_bytes <= 0:
            raise ConfigError(f"model size cap: expected a positive number of bytes, got {max_model_bytes}")
        self.fleet, self.robot_id, self._key = fleet, robot_id, key
        self.store = ModelStore(folder or default_model_dir(fleet, robot_id))
        self._log = log or self._stderr
        self.fetch_timeout_s = fetch_timeout_s
        self.max_model_bytes = max_model_bytes
        # orders signed before this process started are refused (a restart forgets the senders' seqs)
        self.verifier = SwitchVerifier(key, fleet, clock=clock.now_ns, not_before_ns=clock.now_ns())
        self._lock = threading.Lock()
        self._pending: ModelSwitch | None = None
        self._rejected = 0  # orders that failed verification since the last line about them
        self._last_rejection = ""
        self._rejection_logged_s = -REJECT_LOG_PERIOD_S
        self._done: tuple[ModelSwitch, PolicyModel | None, str] | None = None
        self._worker: threading.Thread | None = None
        self._session: Any = None
        self._wake: threading.Event | None = None
        self._sub: Any = None

    def _stderr(self, line: str) -> None:
        sys.stderr.write(f"meca onboard {self.robot_id}: {line}\n")  # the agent's log format
        sys.stderr.flush()

    def initial(self, configured: Path, manifest: Path | None, explicit: bool) -> PolicyModel:
        """The folder's current model when there is one and `configured` was not given explicitly (--model)
        and it verifies; else `configured`, checked against `manifest` (onboard.model.PolicyModel)."""
        sha = self.store.current()
        if sha is not None and not explicit:
            try:
                model, entry = load_stored(self.store, sha, self._key)
            except (ConfigError, ProtocolError, OSError) as exc:
                self._log(
                    f"the switched model {sha[:12]}... in {self.store.folder} is refused: {exc}; "
                    f"running {configured.name}"
                )
            else:
                self._log(
                    f"running the switched model {entry.name!r} (sha256 {sha[:12]}...) of {self.store.folder}"
                )
                return model
        return PolicyModel(configured, manifest)

    def start(self, session: Any, wake: threading.Event) -> None:
        self._session, self._wake = session, wake
        self._sub = session.declare_subscriber(model_switch(self.fleet), self._on_switch)

    def _on_switch(self, sample: Any) -> None:  # zenoh's thread
        self.offer(sample.payload.to_bytes())

    def offer(self, payload: bytes) -> None:
        """A switch order's payload as received: verified here, handed to the next `poll`; never blocks."""
        try:
            switch = self.verifier.verify(payload)
        except ProtocolError as exc:
            with self._lock:
                self._rejected += 1
                self._last_rejection = str(exc)[:160]
        else:
            if switch.robots and self.robot_id not in switch.robots:
                return
            with self._lock:
                self._pending = switch
        if self._wake is not None:
            self._wake.set()

    def poll(self, robot_state: str, running: PolicyModel) -> PolicyModel | None:
        now_s = time.monotonic()
        with self._lock:
            rejected, last = self._rejected, self._last_rejection
            if rejected and now_s - self._rejection_logged_s >= REJECT_LOG_PERIOD_S:
                self._rejected, self._rejection_logged_s = 0, now_s
            else:
                rejected = 0
            pending, self._pending = self._pending, None
            done, self._done = self._done, None
        if rejected:  # at most a line a second: a flood of forged orders costs no more
            self._log(f"ignored {rejected} model switch order(s) (last: {last})")
        swap = None
        if done is not None:
            self._worker = None
            swap = self._finish(done, robot_state, running)
        if pending is not None:
            self._order(pending, robot_state, swap or running)
        return swap

    def _what(self, s: ModelSwitch) -> str:
        return f"model switch to {s.name!r} (sha256 {s.sha256[:12]}...)"

    def _order(self, s: ModelSwitch, robot_state: str, running: PolicyModel) -> None:
        if robot_state in ACTIVE_STATES:
            self._log(
                f"{self._what(s)} refused: a mission is {robot_state}; still running {running.path.name}"
            )
        elif s.sha256 == running.sha256:
            self._log(f"{self._what(s)}: already running it")
        elif self._worker is not None:
            self._log(f"{self._what(s)} refused: another model is being fetched")
        else:
            self._worker = threading.Thread(target=self._fetch, args=(s,), name="model-fetch", daemon=True)
            self._worker.start()

    def _finish(
        self, done: tuple[ModelSwitch, PolicyModel | None, str], robot_state: str, running: PolicyModel
    ) -> PolicyModel | None:
        s, model, why = done
        if model is None:
            self._log(f"{self._what(s)} refused: {why}; still running {running.path.name}")
            return None
        if robot_state in ACTIVE_STATES:
            self._log(
                f"{self._what(s)} refused: a mission became {robot_state} while it was fetched; "
                f"still running {running.path.name}"
            )
            return None
        try:
            self.store.select(s.sha256)
        except OSError as exc:
            self._log(f"{self._what(s)} refused: cannot record it in {self.store.folder}: {exc}")
            return None
        self._log(f"switched to model {s.name!r} (sha256 {s.sha256[:12]}..., {model.path})")
        return model

    def _fetch(self, s: ModelSwitch) -> None:  # the fetch thread
        model, why = None, ""
        try:
            data, entry = fetch(
                self._session, self.fleet, s, self._key, self.fetch_timeout_s, self.max_model_bytes
            )
            path = self.store.save(data, entry)
            try:
                model = PolicyModel(path)
                check_model(model, entry)
            except ConfigError:
                model = None
                self.store.discard(s.sha256)
                raise
        except (ConfigError, WireError, OSError) as exc:
            why = str(exc)
        except Exception as exc:  # noqa: BLE001 - the thread must hand back a reason, whatever failed
            why = f"{type(exc).__name__}: {exc}"
        with self._lock:
            self._done = (s, model, why)
        if self._wake is not None:
            self._wake.set()

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
