"""Network namespaces for multi-host tests: one namespace per host, each joined by a veth pair to a bridge in a
namespace of its own, on a private /24. Every name carries a random prefix, so parallel runs do not clash;
`Lab.close` ends the processes started in the namespaces and deletes every namespace (the veth pairs go with
them), also after a failure.

    with Lab.create(["router", "ground", "r1"]) as lab:     # or: lab = Lab.create(...); ...; lab.close()
        lab.addr("router")                                   # "10.203.0.1"
        lab.start("ground", [python, "-m", "onboard", ...], log)
        lab.link("r1", up=False)                             # cut r1's cable
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

SUBNET = "10.203.0"  # the lab's /24 (it exists only inside the namespaces)
STOP_TIMEOUT_S = 5.0


def why_not() -> str | None:
    """Why namespaces cannot be made here (a skip reason), None when they can."""
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None:
        return "needs the ip command (iproute2)"
    probe = f"mhprobe{secrets.token_hex(3)}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, timeout=30)
    if made.returncode != 0:
        return f"cannot create a network namespace (CAP_NET_ADMIN?): {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=30)
    return None


def _ip(*args: str) -> None:
    out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if out.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {out.stderr.strip()}")


@dataclass
class Lab:
    prefix: str
    hosts: dict[str, int]  # host name -> last octet of its address
    namespaces: list[str] = field(default_factory=list)  # every namespace made, the bridge's first
    procs: list[subprocess.Popen] = field(default_factory=list)

    @classmethod
    def create(cls, hosts: Sequence[str]) -> Lab:
        """The bridge's namespace, then one namespace per host with eth0 at SUBNET.(i + 1)/24."""
        lab = cls(f"mh{secrets.token_hex(3)}", {h: i + 1 for i, h in enumerate(hosts)})
        try:
            bridge = lab.ns("bridge")
            _ip("netns", "add", bridge)
            lab.namespaces.append(bridge)
            _ip("-n", bridge, "link", "add", "br0", "type", "bridge")
            _ip("-n", bridge, "link", "set", "br0", "up")
            for host, octet in lab.hosts.items():
                ns = lab.ns(host)
                _ip("netns", "add", ns)
                lab.namespaces.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
                near, far = f"{lab.prefix}{octet}h", f"{lab.prefix}{octet}b"  # <= 15 characters
                _ip("link", "add", near, "type", "veth", "peer", "name", far)
                _ip("link", "set", near, "netns", ns)
                _ip("link", "set", far, "netns", bridge)
                _ip("-n", ns, "link", "set", near, "name", "eth0")
                _ip("-n", ns, "addr", "add", f"{SUBNET}.{octet}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
                _ip("-n", bridge, "link", "set", far, "master", "br0")
                _ip("-n", bridge, "link", "set", far, "up")
        except BaseException:
            lab.close()
            raise
        return lab

    def ns(self, host: str) -> str:
        return f"{self.prefix}-{host}"

    def addr(self, host: str) -> str:
        return f"{SUBNET}.{self.hosts[host]}"

    def start(
        self,
        host: str,
        argv: Sequence[str],
        log: Path,
        *,
        cwd: Path | None = None,
        env: dict[str, str] | None = None,
    ) -> subprocess.Popen:
        """argv in host's namespace (`ip netns exec`, which execs it: the pid is the command's), in a
        session of its own, stdout and stderr to `log`."""
        with open(log, "wb") as out:  # the child has its own copy
            proc = subprocess.Popen(
                ["ip", "netns", "exec", self.ns(host), *argv],
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                cwd=cwd,
                env=env,
                start_new_session=True,
            )
        self.procs.append(proc)
        return proc

    def link(self, host: str, up: bool) -> None:
        """Plug (up) or cut (down) host's cable: its eth0, inside its namespace."""
        _ip("-n", self.ns(host), "link", "set", "eth0", "up" if up else "down")

    def stop(self, proc: subprocess.Popen) -> None:
        """SIGTERM to the process's group, then SIGKILL after STOP_TIMEOUT_S."""
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(STOP_TIMEOUT_S)

    def close(self) -> None:
        """Every process started here ended, every namespace deleted (in reverse order of creation)."""
        for proc in self.procs:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.procs:
            self.stop(proc)
        for ns in reversed(self.namespaces):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)
        self.namespaces.clear()

    def __enter__(self) -> Lab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
