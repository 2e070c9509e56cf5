"""SocketCAN on vcan0 with the tools the rig uses: python-can, can-utils, cantools.

These tests need a kernel with AF_CAN and a ``vcan0`` interface. On hosts without one
``tests/vcan/conftest.py`` does not collect them; ``tests/vcan/test_guest_socketcan.py``
runs them inside the QEMU guest instead. Timeouts are generous because the guest runs under
software emulation (a socketcan round trip there is milliseconds, not microseconds); no test
asserts on timing.
"""

from __future__ import annotations

import multiprocessing
import queue
import random
import shutil
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

import can
import cantools
import pytest

from tests.vcan.guest.peers import CHANNEL, REPLY_ID, REQUEST_ID, reverse_responder

#: Seconds to wait for one frame (slack for an emulated CPU; never a timing assertion).
RECV_TIMEOUT_S = 10.0
WMR_DBC = Path(__file__).resolve().parents[3] / "drivers" / "wmr.dbc"

#: IDs used by the candump readiness probe and end marker (not in drivers/wmr.dbc)
PROBE_ID = 0x7F0
END_ID = 0x7F1

#: struct can_frame: can_id u32, len u8, 3 pad bytes, data[8]
CAN_FRAME = struct.Struct("=IB3x8s")

pytestmark = pytest.mark.vcan


def _socketcan_bus(**kwargs: Any) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=CHANNEL, **kwargs)


def test_python_can_socketcan_frames_go_both_ways_between_two_processes() -> None:
    rng = random.Random(20240501)
    payloads = [rng.randbytes(rng.randint(0, 8)) for _ in range(20)]
    context = multiprocessing.get_context("spawn")
    ready = context.Event()
    responder = context.Process(
        target=reverse_responder, args=(ready, len(payloads), RECV_TIMEOUT_S)
    )
    filters = [{"can_id": REPLY_ID, "can_mask": 0x7FF, "extended": False}]
    with _socketcan_bus(can_filters=filters) as bus:
        responder.start()
        try:
            assert ready.wait(timeout=60), "the responder process did not open vcan0"
            replies = []
            for payload in payloads:
                bus.send(can.Message(arbitration_id=REQUEST_ID, data=payload, is_extended_id=False))
                reply = bus.recv(timeout=RECV_TIMEOUT_S)
                assert reply is not None, f"no reply to request {payload.hex()}"
                replies.append(bytes(reply.data))
        finally:
            responder.join(timeout=RECV_TIMEOUT_S)
            if responder.is_alive():
                responder.kill()
    assert responder.exitcode == 0
    assert replies == [bytes(reversed(payload)) for payload in payloads]


def test_cansend_frame_is_received_by_python_can() -> None:
    with _socketcan_bus() as bus:
        subprocess.run(["cansend", CHANNEL, "123#DEADBEEF"], check=True)
        message = bus.recv(timeout=RECV_TIMEOUT_S)
    assert message is not None, "python-can received nothing from cansend"
    assert (message.arbitration_id, message.is_extended_id) == (0x123, False)
    assert bytes(message.data) == bytes.fromhex("DEADBEEF")


def test_kernel_can_filters_drop_frames_with_other_ids() -> None:
    filters = [{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}]
    dropped = [(0x124, False), (0x223, False), (0x123, True)]  # (id, extended)
    with _socketcan_bus(can_filters=filters) as filtered, _socketcan_bus() as sender:
        for can_id, extended in [*dropped, (0x123, False)]:
            sender.send(
                can.Message(arbitration_id=can_id, data=[len(dropped)], is_extended_id=extended)
            )
        # Read the raw socket, below python-can's software filter: the kernel itself must
        # have dropped the other frames, so the first frame it delivers is standard 0x123.
        raw: socket.socket = filtered.socket  # type: ignore[attr-defined]
        raw.settimeout(RECV_TIMEOUT_S)
        can_id, length, data = CAN_FRAME.unpack(raw.recv(CAN_FRAME.size))
        assert (can_id, data[:length]) == (0x123, bytes([len(dropped)]))
        sender.send(can.Message(arbitration_id=0x125, is_extended_id=False))
        raw.settimeout(0.5)
        with pytest.raises(TimeoutError):
            raw.recv(CAN_FRAME.size)


def _random_frames(db: cantools.database.can.Database, seed: int) -> list[can.Message]:
    """One frame per message of ``db``, each signal at a random raw value in its range."""
    rng = random.Random(seed)
    frames = []
    for message in db.messages:
        raw = {}
        for signal in message.signals:
            low = signal.scaled_to_raw(signal.minimum) if signal.minimum is not None else 0
            high = signal.scaled_to_raw(signal.maximum) if signal.maximum is not None else 0
            raw[signal.name] = rng.randint(round(low), round(high))
        data = message.encode(raw, scaling=False)
        frames.append(
            can.Message(
                arbitration_id=message.frame_id, data=data, is_extended_id=message.is_extended_frame
            )
        )
    return frames


def _pump(stream: IO[str], lines: queue.Queue[str]) -> None:
    for line in stream:
        lines.put(line)


def _candump(frames: list[can.Message]) -> list[str]:
    """Send ``frames`` with python-can while ``candump -L vcan0`` runs; return its lines."""
    candump = subprocess.Popen(
        ["stdbuf", "-oL", "candump", "-L", CHANNEL], stdout=subprocess.PIPE, text=True
    )
    assert candump.stdout is not None
    printed: queue.Queue[str] = queue.Queue()
    threading.Thread(target=_pump, args=(candump.stdout, printed), daemon=True).start()
    lines: list[str] = []
    try:
        with _socketcan_bus() as bus:
            deadline = time.monotonic() + 60
            while printed.empty():  # candump has no "ready" signal: probe until it prints
                assert time.monotonic() < deadline, "candump never printed the probe frame"
                bus.send(can.Message(arbitration_id=PROBE_ID, is_extended_id=False))
                time.sleep(0.2)
            for frame in [*frames, can.Message(arbitration_id=END_ID, is_extended_id=False)]:
                bus.send(frame)
            while True:
                try:
                    line = printed.get(timeout=RECV_TIMEOUT_S)
                except queue.Empty:
                    raise AssertionError(
                        f"candump printed nothing for {RECV_TIMEOUT_S:g} s"
                    ) from None
                if f" {END_ID:03X}#" in line:
                    break
                if f" {PROBE_ID:03X}#" not in line:
                    lines.append(line)
    finally:
        candump.terminate()
        candump.wait(timeout=RECV_TIMEOUT_S)
    return lines


def _decoded_signals(line: str) -> tuple[str, dict[str, str]]:
    """Split cantools' single-line output ``... :: NAME(sig: value unit, ...)``.

    Returns the message name and each signal's printed value (with its unit, if any).
    """
    _, separator, decoded = line.partition(" :: ")
    assert separator and decoded.endswith(")"), f"cantools did not decode {line!r}"
    name, _, body = decoded[:-1].partition("(")
    signals = {}
    for item in body.split(", "):
        signal, _, value = item.partition(": ")
        signals[signal] = value
    return name, signals


@pytest.mark.skipif(shutil.which("candump") is None, reason="can-utils is not installed")
def test_candump_of_python_can_frames_decodes_with_wmr_dbc() -> None:
    db = cantools.database.load_file(WMR_DBC)
    assert isinstance(db, cantools.database.can.Database)
    frames = _random_frames(db, seed=7)
    lines = _candump(frames)

    captured = [line.split()[2] for line in lines]  # "(ts) vcan0 ID#DATA"
    assert captured == [f"{f.arbitration_id:03X}#{bytes(f.data).hex().upper()}" for f in frames]

    decoded = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(WMR_DBC)],
        input="".join(lines),
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    assert len(decoded) == len(frames)
    for frame, line in zip(frames, decoded, strict=True):
        message = db.get_message_by_frame_id(frame.arbitration_id)
        name, signals = _decoded_signals(line)
        assert name == message.name
        expected = message.decode(bytes(frame.data))
        assert isinstance(expected, dict)
        assert signals.keys() == expected.keys()
        for signal, value in expected.items():
            if isinstance(value, (int, float)):
                scale = message.get_signal_by_name(signal).scale
                printed = float(signals[signal].split(" ")[0])
                assert printed == pytest.approx(value, abs=scale / 2), (
                    f'Expected signal "{signal}" value {value} in message "{name}", '
                    f"but cantools decode printed {signals[signal]}"
                )
            else:  # a choice, printed by name
                assert signals[signal] == str(value)
