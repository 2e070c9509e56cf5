"""Peer processes for the vcan0 tests, in a module light enough for ``spawn`` to import.

A spawned child imports the module of its target; keeping that module down to python-can
spares the emulated guest an import of pytest and cantools per child.
"""

from __future__ import annotations

from multiprocessing.synchronize import Event

import can

CHANNEL = "vcan0"
REQUEST_ID = 0x321
REPLY_ID = 0x322


def reverse_responder(ready: Event, count: int, timeout_s: float) -> None:
    """Answer each of ``count`` REQUEST_ID frames with a REPLY_ID frame, bytes reversed.

    Returns early when no request arrives within ``timeout_s`` seconds.
    """
    filters = [{"can_id": REQUEST_ID, "can_mask": 0x7FF, "extended": False}]
    with can.Bus(interface="socketcan", channel=CHANNEL, can_filters=filters) as bus:
        ready.set()
        for _ in range(count):
            request = bus.recv(timeout=timeout_s)
            if request is None:
                return
            reply = bytes(reversed(request.data))
            bus.send(can.Message(arbitration_id=REPLY_ID, data=reply, is_extended_id=False))
