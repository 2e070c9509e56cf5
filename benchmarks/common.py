"""Pieces the benchmark scripts share."""

from __future__ import annotations

import argparse
import socket
from pathlib import Path

#: the rig's real-time policy flags, as the benchmarks pass them on and name their tables
POLICY_FLAGS = ("--rt", "--idle-poll")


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


def add_policy_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the rig's real-time policy flags, ``--rt`` and ``--idle-poll``."""
    parser.add_argument("--rt", action="store_true", help="the rig's --rt policy")
    parser.add_argument("--idle-poll", action="store_true",
                        help="with --rt: keep the CPU from idling, as the rig's --idle-poll")


def policy_flags(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[str]:
    """Return the policy flags given in ``args``; exit with usage if ``--idle-poll`` lacks
    ``--rt``."""
    if args.idle_poll and not args.rt:
        parser.error("--idle-poll needs --rt")
    return [flag for flag, on in zip(POLICY_FLAGS, (args.rt, args.idle_poll)) if on]
