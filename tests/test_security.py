"""Nothing leaves the host, and nothing listens: checked on a real-time run.

* The TX packet counters of every non-loopback interface (``/sys/class/net/*/statistics/
  tx_packets``) do not move during the run. Other traffic on the machine would move them
  too, so a quiet baseline of the same length is measured first; if it was not quiet the
  test is skipped with the counts (the claim cannot be checked on a busy host).
* The processes (supervisor, plant, controller) hold no TCP socket in LISTEN state and no
  UDP socket bound to anything but a multicast group (``/proc/<pid>/net/{tcp,tcp6,udp,
  udp6}`` joined with the socket inodes of ``/proc/<pid>/fd``).
"""

from __future__ import annotations

import ipaddress
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import free_port

pytestmark = pytest.mark.slow

#: length of the quiet baseline and of the measurement during the run [s]
WINDOW_S = 6.0
_TCP_LISTEN = "0A"


def tx_packets() -> dict[str, int]:
    """TX packet counter of every interface except ``lo``."""
    counts = {}
    for iface in sorted(Path("/sys/class/net").iterdir()):
        if iface.name == "lo":
            continue
        try:
            counts[iface.name] = int((iface / "statistics" / "tx_packets").read_text())
        except (OSError, ValueError):
            continue
    return counts


def delta(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    return {k: after[k] - before[k] for k in before if k in after and after[k] != before[k]}


def socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:["):-1])
    return inodes


def _address(hex_address: str) -> tuple[ipaddress.IPv4Address | ipaddress.IPv6Address, int]:
    host, port = hex_address.split(":")
    raw = bytes.fromhex(host)
    # the kernel prints each 32-bit word in host (little-endian) byte order
    packed = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    return ipaddress.ip_address(packed), int(port, 16)


def inet_sockets(pid: int) -> list[tuple[str, str, ipaddress.IPv4Address |
                                          ipaddress.IPv6Address, int]]:
    """``(protocol, state, local address, local port)`` of the process's INET sockets."""
    mine = socket_inodes(pid)
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        table = Path(f"/proc/{pid}/net/{proto}")
        if not table.exists():
            continue
        for line in table.read_text().splitlines()[1:]:
            cols = line.split()
            if len(cols) > 9 and cols[9] in mine:
                address, port = _address(cols[1])
                found.append((proto, cols[3], address, port))
    return found


@pytest.fixture
def realtime_run(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], dict[str, int]]]:
    out = tmp_path / "rt"
    proc = subprocess.Popen([sys.executable, "-m", "wmr_hil", "run", "--duration", "30",
                             "--bus-kwargs", f"port={free_port()}", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        pids: dict[str, int] | None = None
        while time.monotonic() < deadline and pids is None:
            time.sleep(0.2)
            if (out / "run.json").exists() and (out / "controller.mcap").exists():
                data = json.loads((out / "run.json").read_text())
                if "pids" in data and "controller" in data:
                    pids = data["pids"]
        if pids is None:
            raise AssertionError("the run did not start within 30 s")
        time.sleep(1.0)  # past the handshake
        assert proc.poll() is None, proc.communicate()[1]
        yield proc, pids
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def test_no_packet_leaves_the_host_during_a_realtime_run(tmp_path: Path) -> None:
    before = tx_packets()
    time.sleep(WINDOW_S)
    background = delta(before, tx_packets())
    if background:
        pytest.skip(f"the host sent packets in a quiet {WINDOW_S:g} s baseline "
                    f"({background}): cannot tell ours from theirs")
    before = tx_packets()  # from launch: start-up, multicast join and the loop
    proc = subprocess.Popen([sys.executable, "-m", "wmr_hil", "run", "--duration", "30",
                             "--bus-kwargs", f"port={free_port()}", "--out", str(tmp_path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(WINDOW_S)
        sent = delta(before, tx_packets())
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    assert (tmp_path / "controller.mcap").exists()  # the loop did run in the window
    assert sent == {}, f"packets left the host during the run: {sent}"


def test_processes_listen_on_nothing_and_bind_only_multicast(
        realtime_run: tuple[subprocess.Popen[str], dict[str, int]]) -> None:
    _, pids = realtime_run
    for role in ("supervisor", "plant", "controller"):
        sockets = inet_sockets(pids[role])
        listening = [s for s in sockets if s[0].startswith("tcp") and s[1] == _TCP_LISTEN]
        assert listening == [], f"{role} listens on TCP: {listening}"
        unicast_udp = [s for s in sockets if s[0].startswith("udp") and not s[2].is_multicast]
        assert unicast_udp == [], f"{role} has UDP sockets bound to non-multicast: {unicast_udp}"
        if role != "supervisor":
            assert any(s[0] == "udp" and s[2].is_multicast for s in sockets), (
                f"{role} has no multicast socket: {sockets}")
