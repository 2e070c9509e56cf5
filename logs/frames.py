"""``--log-frames``: every CAN frame a node sends or receives, on ``/can/frames``."""

from __future__ import annotations

from collections.abc import Callable

import can

from logs.writer import LogWriter


class FrameLogger:
    """A :class:`drivers.bus.NodeBus` hook that records each frame in the node's log.

    :param log_time_ns: the node's log clock (lock-step: derived from seq)
    """

    def __init__(self, log: LogWriter, log_time_ns: Callable[[], int]) -> None:
        self.log = log
        self.log_time_ns = log_time_ns
        self.channel = log.channel("/can/frames")

    def __call__(self, msg: can.Message, direction: str) -> None:
        """Record ``msg``; ``direction`` is ``"tx"`` or ``"rx"``."""
        ns = self.log_time_ns()
        self.log.write(self.channel, ns, {
            "t": ns * 1e-9, "id": msg.arbitration_id, "dlc": msg.dlc,
            "data": bytes(msg.data).hex(), "direction": direction,
            "is_error": msg.is_error_frame, "is_remote": msg.is_remote_frame,
            "is_extended": msg.is_extended_id})
