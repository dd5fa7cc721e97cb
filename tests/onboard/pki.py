"""A throw-away PKI made with the openssl command, for tests that run zenoh over mutual TLS: lab CAs and
certificates signed by them, each as NAME.pem / NAME.key in one folder (EC P-256, valid for two days)."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Iterable
from pathlib import Path

EC = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-days", "2")
CAS = (("ca", "meca-test-ca"), ("other-ca", "meca-other-ca"))  # (file name, CN): the lab CA and a foreign one


def have_openssl() -> bool:
    return shutil.which("openssl") is not None


def openssl(folder: Path, *args: str) -> None:
    subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True, timeout=60)


def make_pki(
    folder: Path, certs: Iterable[tuple[str, str, str, str]], cas: Iterable[tuple[str, str]] = CAS
) -> None:
    """CA.pem/CA.key for each (name, CN) of `cas`, then NAME.pem/NAME.key for each (name, CN, CA name,
    subjectAltName) of `certs`, e.g. ("router", "localhost", "ca", "DNS:localhost,IP:127.0.0.1")."""
    for ca, cn in cas:
        openssl(
            folder, "req", "-x509", *EC, "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-subj", f"/CN={cn}"
        )
    for name, cn, ca, san in certs:
        (folder / f"{name}.ext").write_text(f"subjectAltName={san}\n", encoding="utf-8")
        openssl(folder, "req", *EC[:5], "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}")
        openssl(folder, "x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
                "-CAcreateserial", "-days", "2", "-out", f"{name}.pem", "-extfile", f"{name}.ext")  # fmt: skip
