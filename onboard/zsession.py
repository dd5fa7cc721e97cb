"""Opening and closing zenoh sessions the same way in every process: configs, clean shutdown, fork guard.

Usage in a process's main loop:

    with open_session(load_config("deploy/zenoh/agent.json5")) as zs:
        sub = zs.session.declare_subscriber(keys.mocap(fleet), zenoh.handlers.RingChannel(1))
        while not zs.stop.wait(0.01):   # SIGINT / SIGTERM set zs.stop
            ...

Rules this module enforces or relies on:
- Zenoh callbacks run on zenoh's threads: they only hand data over (a queue, a ring channel), never block and
  never call zenoh. Signal handlers only set `stop`, so nothing blocks inside a callback at shutdown either.
- Python runs signal handlers in the main thread once it is back in Python code: let the main loop wait in
  `stop.wait(timeout)` or poll with `try_recv()`, not in an unbounded zenoh `recv()`.
- Leaving the `with` block closes the session, which undeclares every subscriber (a declared callback
  subscriber left at exit makes the process hang).
- Never fork after opening a session: zenoh's runtime threads do not survive a fork and the child hangs, at
  the latest when it exits (measured with eclipse-zenoh 1.10.2, even after the parent closed its session).
  Start worker processes with `multiprocessing.get_context("spawn")` or `subprocess`, which do not run
  Python's fork hooks. After the first session this module opens, a forked child prints why and exits with
  FORK_EXIT_CODE.

Topology note (measured with eclipse-zenoh 1.10.2 on loopback): a peer does not forward data between two other
peers. Either connect every peer to every other one (give each a listen port and enable gossip, so they find
each other through the first peer), or run the hub in `peer` or `router` mode and the others as `client`s.
"""

from __future__ import annotations

import json
import os
import re
import signal
import sys
import threading
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

import zenoh

from onboard.errors import ConfigError

FORK_EXIT_CODE = 70  # EX_SOFTWARE
WAIT_LOG_FIRST_S = 2.0  # a session not open after this long says it waits for its router, then each period
WAIT_LOG_PERIOD_S = 30.0
CONNECT_DEBUG = "zenoh::net::runtime::orchestrator=debug"  # RUST_LOG: zenoh's reason for each failed connect
LOOPBACK_HOST = "127.0.0.1"

_fork_guard_installed = False
_session_opened = False


def loopback_config(
    listen_port: int | None = None,
    connect_ports: Iterable[int] = (),
    *,
    mode: str = "peer",
    gossip: bool = False,
) -> zenoh.Config:
    """A config for tests and single-host runs: tcp on 127.0.0.1 only, multicast scouting off.

    listen_port: port to listen on (None: do not listen); connect_ports: ports of sessions to connect to.
    gossip: let peers tell each other about further peers (needed for a full mesh of more than two peers).
    """
    if mode not in ("peer", "client", "router"):
        raise ConfigError(f"zenoh mode must be peer, client or router, got {mode!r}")
    connect = [_endpoint(p) for p in connect_ports]
    if mode == "client" and listen_port is not None:
        raise ConfigError("a zenoh client cannot listen: give listen_port=None")
    if mode == "client" and not connect:
        raise ConfigError("a zenoh client needs at least one connect port")
    overrides: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": gossip,
        "connect/endpoints": connect,
    }
    if mode != "client":
        overrides["listen/endpoints"] = [] if listen_port is None else [_endpoint(listen_port)]
    return load_config(None, overrides)


def _endpoint(port: int) -> str:
    if type(port) is not int or not 0 < port < 65536:
        raise ConfigError(f"invalid TCP port {port!r}")
    return f"tcp/{LOOPBACK_HOST}:{port}"


def load_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> zenoh.Config:
    """A zenoh config from a json5 (or yaml) file, or zenoh's defaults when path is None, then overrides.

    overrides maps config paths ("scouting/multicast/enabled") to JSON-serializable values.
    Raises ConfigError naming the file or the key.
    """
    if path is None:
        conf = zenoh.Config()
    else:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: zenoh config file not found")
        try:
            conf = zenoh.Config.from_file(str(p))
        except zenoh.ZError as exc:
            raise ConfigError(f"{p}: invalid zenoh config: {_one_line(exc)}") from None
    _apply_overrides(conf, overrides or {}, "" if path is None else f"{path}: ")
    return conf


def _apply_overrides(conf: zenoh.Config, overrides: Mapping[str, Any], where: str) -> None:
    for key, value in overrides.items():
        try:
            conf.insert_json5(key, json.dumps(value))
        except (zenoh.ZError, TypeError, ValueError) as exc:
            raise ConfigError(f"{where}zenoh config key {key!r} = {value!r:.60}: {_one_line(exc)}") from None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    text = re.sub(r" at /\S+\.rs:\d+\.?", "", text)  # drop the Rust source location zenoh appends
    return text[:200]


def _before_fork() -> None:
    if _session_opened:
        # An exception here would be printed and ignored: Python cannot cancel a fork from a hook.
        sys.stderr.write("onboard.zsession: fork() after a zenoh session was opened; the child will exit\n")


def _after_fork_in_child() -> None:
    if _session_opened:
        sys.stderr.write(
            "onboard.zsession: this process was forked after opening a zenoh session, which hangs; "
            f"exiting with code {FORK_EXIT_CODE}. Use multiprocessing.get_context('spawn') or subprocess.\n"
        )
        sys.stderr.flush()
        os._exit(FORK_EXIT_CODE)


def _install_fork_guard() -> None:
    global _fork_guard_installed
    if not _fork_guard_installed:
        os.register_at_fork(before=_before_fork, after_in_child=_after_fork_in_child)
        _fork_guard_installed = True


def _say_waiting(config: zenoh.Config, opened: threading.Event) -> None:
    """While zenoh.open blocks (a client whose connect timeout is -1 waits for its router, and zenoh gives
    the caller no reason when a connect fails: refused, or a TLS certificate the router does not accept), one
    line after WAIT_LOG_FIRST_S, then one each WAIT_LOG_PERIOD_S."""
    wait_s = WAIT_LOG_FIRST_S
    while not opened.wait(wait_s):
        try:
            endpoints = ", ".join(_endpoints(json.loads(config.get_json("connect/endpoints")))) or "none"
        except (zenoh.ZError, ValueError):
            endpoints = "(unreadable)"
        sys.stderr.write(
            f"meca: waiting for the zenoh router at {endpoints}: no session yet (the router is down or "
            f"unreachable, or refuses this process's TLS certificate; RUST_LOG={CONNECT_DEBUG} logs why)\n"
        )
        sys.stderr.flush()
        wait_s = WAIT_LOG_PERIOD_S


def _endpoints(value: Any) -> list[str]:
    """connect/endpoints: a list, or a mapping per mode (router, peer, client) of lists."""
    if isinstance(value, dict):
        return [e for v in value.values() for e in _endpoints(v)]
    return [str(e) for e in value] if isinstance(value, list) else []


class ZenohSession:
    """An open zenoh session (`session`) and a `stop` event set by SIGINT/SIGTERM; a context manager.

    handle_signals: install SIGINT/SIGTERM handlers while open (only possible from the main thread; ignored
    elsewhere). The first signal sets `stop`; a second SIGINT raises KeyboardInterrupt as Python normally
    does, for a process whose loop does not watch `stop`. The previous handlers come back on close.
    """

    def __init__(self, config: zenoh.Config, *, handle_signals: bool = True) -> None:
        global _session_opened
        _install_fork_guard()
        self.stop = threading.Event()
        self._previous: dict[int, Any] = {}
        if os.environ.get("RUST_LOG"):
            zenoh.try_init_log_from_env()  # zenoh's own log, on stderr (e.g. CONNECT_DEBUG)
        opened = threading.Event()
        threading.Thread(target=_say_waiting, args=(config, opened), name="zenoh-wait", daemon=True).start()
        try:
            self.session: zenoh.Session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise ConfigError(f"cannot open zenoh session: {_one_line(exc)}") from None
        finally:
            opened.set()
        _session_opened = True
        if handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        if self.stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.stop.set()

    @property
    def closed(self) -> bool:
        return self.session.is_closed()

    def close(self) -> None:
        """Close the session (undeclaring everything declared on it) and restore the signal handlers."""
        try:
            if not self.session.is_closed():
                self.session.close()
        finally:
            if threading.current_thread() is threading.main_thread():  # signal.signal works only there
                for sig, handler in self._previous.items():
                    signal.signal(sig, handler)
                self._previous.clear()

    def __enter__(self) -> ZenohSession:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def open_session(
    config: zenoh.Config | str | Path | None = None,
    *,
    overrides: Mapping[str, Any] | None = None,
    handle_signals: bool = True,
) -> ZenohSession:
    """Open a session from a zenoh.Config, or a config file path (None: zenoh defaults) plus overrides."""
    if not isinstance(config, zenoh.Config):
        config = load_config(config, overrides)
    elif overrides:
        _apply_overrides(config, overrides, "")
    return ZenohSession(config, handle_signals=handle_signals)
