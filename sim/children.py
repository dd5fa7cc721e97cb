"""The child processes of a HIL run and their clean-up: `Children` starts each `python -m onboard ...` child
in its own session (process group) with its output in a log file, tells how one exited with the last line of
its log (`log_tail`), and ends them, SIGTERM to the group then SIGKILL. `signals_interrupt` turns SIGTERM and
SIGHUP into KeyboardInterrupt so that the orchestrator's clean-up runs, and `ignore_stop_signals` keeps a
second signal from cutting that clean-up short. This is the process plumbing of `sim.hil`, without zenoh or
mission logic.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

__all__ = ["STOP_TIMEOUT_S", "Children", "ignore_stop_signals", "log_tail", "signals_interrupt"]

STOP_TIMEOUT_S = 2.0  # SIGTERM to a child's group, then SIGKILL after this long [s, wall time]


def log_tail(path: Path, max_chars: int = 300) -> str:
    """The last non-empty line of a log file (where a failed `meca` command says why), "" when none."""
    try:
        with open(path, "rb") as fh:
            fh.seek(max(0, os.path.getsize(path) - 8192))
            lines = fh.read().decode("utf-8", "replace").splitlines()
    except OSError:
        return ""
    for line in reversed(lines):
        if line.strip():
            return line.strip()[:max_chars]
    return ""


class Children:
    """Child processes of the run: each in its own session (process group), output to a log file, all ended
    at close (SIGTERM to the group, SIGKILL after STOP_TIMEOUT_S)."""

    def __init__(self, log_dir: Path, env: dict[str, str]) -> None:
        self.log_dir = log_dir
        self.env = env
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: dict[str, object] = {}

    def log_path(self, name: str) -> Path:
        return self.log_dir / f"{name}.log"

    def start(self, name: str, args: list[str], *, stdout_to_terminal: bool = False) -> subprocess.Popen:
        """`python -m onboard ARGS` as child `name`; its output (stderr only, with stdout_to_terminal) goes to
        LOG_DIR/name.log."""
        log = open(self.log_path(name), "ab")  # noqa: SIM115 (closed when the process is stopped)
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "onboard", *args],
                stdout=None if stdout_to_terminal else log,
                stderr=log if stdout_to_terminal else subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=self.env,
                start_new_session=True,
            )
        except BaseException:
            log.close()
            raise
        self.procs[name] = proc
        self._logs[name] = log
        return proc

    def exited(self) -> dict[str, int]:
        """{name: exit code} of the children that have ended (and were not stopped by us)."""
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def describe(self, name: str, rc: int | None) -> str:
        """One line: who exited how, the last line of its log, and where the log is."""
        how = f"was killed by signal {-rc}" if rc is not None and rc < 0 else f"exited with code {rc}"
        tail = log_tail(self.log_path(name)).removeprefix("meca: error: ")
        return f"{name} {how}{': ' + tail if tail else ''} (log: {self.log_path(name)})"

    def stop(self, name: str, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """End child `name` and its process group (SIGTERM, then SIGKILL); its exit code (None: unknown)."""
        proc = self.procs.pop(name, None)
        if proc is None:
            return None
        try:
            if proc.poll() is None:
                _signal_group(proc, signal.SIGTERM)
                try:
                    proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    _signal_group(proc, signal.SIGKILL)
                    proc.wait(5.0)
            else:
                _signal_group(proc, signal.SIGKILL)  # anything it left in its group goes too
        finally:
            log = self._logs.pop(name, None)
            if log is not None:
                log.close()  # type: ignore[attr-defined]
        return proc.returncode

    def kill9(self, name: str) -> bool:
        """kill -9 of child `name` (the process only, as a crash would); True when it was running."""
        proc = self.procs.get(name)
        if proc is None or proc.poll() is not None:
            return False
        proc.kill()
        return True

    def close(self) -> None:
        """End every child: SIGTERM to all groups at once, then wait, then SIGKILL to what is left."""
        for proc in self.procs.values():
            if proc.poll() is None:
                _signal_group(proc, signal.SIGTERM)
        for name in list(self.procs):
            self.stop(name)


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)  # start_new_session: the group id is the child's pid


_STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def signals_interrupt() -> Iterator[None]:
    """SIGTERM and SIGHUP raise KeyboardInterrupt (as SIGINT does) in the main thread, so the clean-up in
    `finally` runs when someone stops `meca hil`; the previous handlers are back afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, _interrupt) for sig in _STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def ignore_stop_signals() -> None:
    """During the clean-up a second Ctrl-C must not leave children behind (the clean-up is bounded)."""
    if threading.current_thread() is threading.main_thread():
        for sig in _STOP_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)
