"""Pieces the benchmark scripts share."""

from __future__ import annotations

import socket
from pathlib import Path


def free_port() -> int:
    """Return a UDP port nobody on this host is bound to right now (one bus per run)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def publish(text: str, path: Path, write: bool) -> None:
    """Print a benchmark's report; with ``write``, also store it at ``path``."""
    print(text)
    if write:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
