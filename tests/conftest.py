"""Shared fixtures and helpers: a free UDP port per test for the host-local bus; a process's
state from /proc; a plant process stopped as Ctrl-C stops it; a controller node without a
bus; the signal handlers kept."""

from __future__ import annotations

import signal
import socket
import subprocess
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:  # imported where used: the vcan guest runs this file too, under emulation
    from controller.node import ControllerNode
    from logs.writer import LogWriter

# A shell started without job control ignores SIGINT in its background jobs, and an ignored
# signal stays ignored across exec: the processes these tests stop with SIGINT (Ctrl-C)
# would never see it. A handler, unlike SIG_IGN, is reset to the default in each child.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def free_port() -> int:
    """Return a UDP port nobody on this host is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def process_stat(pid: int) -> tuple[str, int]:
    """Return the state letter and the CPU time [clock ticks] of process ``pid``.

    :raises FileNotFoundError: when there is no such process
    """
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return fields[0], int(fields[11]) + int(fields[12])


def process_ended(pid: int) -> bool:
    """Whether process ``pid`` runs no more (gone, or a zombie not reaped yet)."""
    try:
        return process_stat(pid)[0] in "ZX"
    except FileNotFoundError:
        return True


def interrupt_and_wait(process: subprocess.Popen[str], timeout_s: float) -> str:
    """SIGINT ``process`` if it still runs and wait for it; return its stderr. One that does
    not end within ``timeout_s`` seconds is killed, and the timeout raised."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        _, stderr = process.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.communicate()
        raise
    return stderr


@pytest.fixture
def bus_port() -> int:
    """A distinct udp_multicast port for this test (a bound port hears every group on it)."""
    return free_port()


def without_python_can_config(patch: pytest.MonkeyPatch,
                              tmp_path_factory: pytest.TempPathFactory) -> None:
    """Hide the developer's ~/.canrc and CAN_* environment (a fresh HOME)."""
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        patch.delenv(name, raising=False)
    patch.setenv("HOME", str(tmp_path_factory.mktemp("home")))


@pytest.fixture(autouse=True)
def _no_python_can_config(monkeypatch: pytest.MonkeyPatch,
                          tmp_path_factory: pytest.TempPathFactory) -> None:
    """Tests never pick up the developer's ~/.canrc or CAN_* environment."""
    without_python_can_config(monkeypatch, tmp_path_factory)


def process_group(pgid: int) -> list[int]:
    """The pids of the live processes in process group ``pgid`` (zombies left out)."""
    members = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except (FileNotFoundError, ProcessLookupError):
                continue
            if int(fields[2]) == pgid and fields[0] not in "ZX":
                members.append(int(entry.name))
    return members


@pytest.fixture
def keep_signal_handlers() -> Iterator[None]:
    """Restore the SIGINT and SIGTERM handlers after a test that installs its own."""
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    yield
    signal.signal(signal.SIGINT, handlers[0])
    signal.signal(signal.SIGTERM, handlers[1])


def offline_controller(log: LogWriter, *, cycles: int, lockstep: bool, period_s: float = 1e-3,
                       trajectory: str = "figure-eight") -> ControllerNode:
    """A ControllerNode of the default robot and law whose frames go nowhere, for driving
    its cycle's parts (logging, safety checks) one by one."""
    from controller.estimator import PoseEKF
    from controller.laws import CONTROLLER_NAMES, make_controller
    from controller.node import ControllerNode
    from controller.trajectories import make_trajectory
    from drivers.robot import load_robot

    description = load_robot()
    law = make_controller(CONTROLLER_NAMES[0], description.robot, description.drives,
                          period_s)
    estimator = PoseEKF(description.robot, description.encoder, description.gyro,
                        description.pose_sensor, period_s)
    bus = SimpleNamespace(send=lambda msg: None)
    return ControllerNode(bus, log, description,  # type: ignore[arg-type]
                          make_trajectory(trajectory, description.robot,
                                          duration_s=max(1.0, cycles * period_s)),
                          law, estimator, period_s=period_s, cycles=cycles, lockstep=lockstep)
