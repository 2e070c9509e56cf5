"""The plant emulator's CAN node: serves the emulated drives and sensors on the bus.

Lock-step: each SYNC k advances the truth by exactly one control period, with the torques
received before it (those of cycle k-1), then samples the sensors and answers.
Real time: the truth runs on this process's own wall clock in fixed substeps of
``period / substeps``, integrated up to "now" whenever a frame arrives (and at least every
10 ms for the drives' watchdogs); commands are held from the substep in which they arrive.
From :data:`PREPARE_S` (less at high rates) before the expected SYNC the plant is integrated
through the end of the period and the answer is sampled and encoded, so that the SYNC waits
only for the send calls (a command that arrives in that window is held from the next
period); then it polls for the SYNC instead of sleeping (a sleeping process wakes tens of
microseconds late). So a SYNC gets the state at the end of its period on the SYNC schedule,
even when it comes late. While no SYNC comes (the controller skips slots), the plant keeps
to the schedule: once a slot's poll window has closed it prepares the next slot's answer,
so that a SYNC after a gap does not wait for the gap's integration. When another SYNC than
the expected one comes, the answer is sampled anew from the last whole substep, and the
prepared answer's pose fixes go with it. Plant time starts at the first SYNC and runs on the
controller's schedule as the earliest SYNC arrivals show it (the first may come late).
A cycle's pose-fix frames (delayed measurements, whose frames name the cycle they were
sampled in) go out once both of its torque frames are in, off the controller's
SYNC-to-torque path: sent ahead of the encoder frames they cost the cycles that carried them
60-140 µs of latency, p50 (docs/timing-notes.md); when no torques come, they follow the next
SYNC's answer. The heartbeats (10 Hz) wait for a cycle's torques too, or, when none come,
:data:`HEARTBEAT_GRACE_S` past due. In lock-step both go ahead of the cycle's frames, so that
cycle k consumes them.

With ``busy_wait`` (the default scheduling: no ``--rt``) the plant polls between its poll
windows too, for as long as SYNCs keep coming: on a virtual machine a process that sleeps
wakes 1-3 ms late when its CPU has halted, and a plant that slept between SYNCs answered
5-11 % of them after the controller's sensor window at 1 kHz (1 % when it polls). With
``--rt`` it sleeps there: a SCHED_FIFO task that never sleeps would run into the kernel's
real-time throttling, and ``--idle-poll`` keeps its CPU from halting instead.
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable
from pathlib import Path

import can

from drivers import codec, protocol
from drivers.bus import FrameBus
from drivers.cli import STOP_POLL_S
from drivers.protocol import NodeId
from drivers.timedbus import LockstepBusModel
from logs.schemas import pose_in_frame
from logs.writer import LogWriter
from plant_emulator.plant import Plant

#: frames the plant consumes (kernel filters on SocketCAN)
ACCEPTED_FRAMES = ("NMT", "ESTOP", "SYNC", "TORQUE_L", "TORQUE_R", "HEARTBEAT_CONTROLLER")
#: the native sensor nodes (``--sensors native``)
SENSOR_NODES = (int(NodeId.IMU), int(NodeId.POSE_SENSOR))
#: heartbeat period of every emulated node [s] (the DBC's cycle time)
HEARTBEAT_S = protocol.HEARTBEAT_PERIOD_MS * 1e-3
#: real time: heartbeats wait for a cycle's torques at most this long past due [s]
HEARTBEAT_GRACE_S = 0.02
#: real time: integrate through the end of the period this long before each expected SYNC,
#: then poll for it [s]; at most PREPARE_FRACTION of the period
PREPARE_S = 300e-6
PREPARE_FRACTION = 0.3
#: real time: poll for a SYNC at most this long past its expected time, then sleep [s]; at
#: most SYNC_POLL_FRACTION of the period (polling takes a core)
SYNC_POLL_S = 500e-6
SYNC_POLL_FRACTION = 0.25
#: busy_wait: the plant polls between SYNCs until none has come for this long, then sleeps [s]
BUSY_WAIT_IDLE_S = 0.05
#: /pose/truth is written every this many cycles (Foxglove message; /plant/truth has all)
POSE_EVERY = 10


class PlantNode:
    """Serve ``plant`` on ``bus`` and log the truth to ``log``.

    :param period_s: control period [s]
    :param lockstep: lock-step clock (see the module docstring)
    :param on_start: called at the first SYNC
    :param busy_wait: real time: poll the bus between SYNCs instead of sleeping (see the
        module docstring)
    :param sensors: the native IMU and pose sensor are on the bus (``--sensors native``);
        without them (``none``) they are still sampled, so the truth does not change, but
        send nothing
    """

    def __init__(self, plant: Plant, bus: FrameBus, log: LogWriter, *, period_s: float,
                 lockstep: bool, on_start: Callable[[], None] | None = None,
                 busy_wait: bool = False, sensors: bool = True,
                 bus_model: LockstepBusModel | None = None) -> None:
        self.plant = plant
        self.sensors = sensors
        #: lock-step with --bus-timing: the modeled wire; sensors sampled at SYNC's modeled
        #: end, torques applied at their modeled arrival
        self.bus_model = bus_model
        #: torque frames received, applied once the model has placed them: (frame, (wheel,
        #: torque [N m], enable, seq))
        self._deferred: list[tuple[can.Message, tuple[int, float, bool, int]]] = []
        self.on_start = on_start
        self.bus = bus
        self.log = log
        self.period_s = period_s
        self.period_ns = round(period_s * 1e9)
        self.lockstep = lockstep
        #: real time: how long before an expected SYNC the plant prepares, and how long past
        #: it it polls for the SYNC [s]
        self.prepare_s = min(PREPARE_S, PREPARE_FRACTION * period_s)
        self.sync_poll_s = min(SYNC_POLL_S, SYNC_POLL_FRACTION * period_s)
        self.busy_wait = busy_wait and not lockstep
        self._last_sync_at = 0.0  # perf_counter time of the last SYNC handled
        self.decoder = codec.FrameDecoder(ACCEPTED_FRAMES)
        self.last_seq = -1  # unwrapped seq of the last SYNC
        self.started = False
        self.seq0 = 0  # seq of the first SYNC
        #: real time: perf_counter time at which SYNC seq0 would have arrived with the least
        #: delay seen (the controller's schedule: the first SYNC may come late); plant time
        #: runs from it
        self.sync_origin = 0.0
        self.substeps_done = 0
        #: real time: the answer to the expected SYNC, made at the prepare point: (seq,
        #: pose-fix frames, the cycle's frames)
        self._prepared: tuple[int, list[can.Message], list[can.Message]] | None = None
        #: real time: the pose-fix frames of the last SYNC's cycle, until both of its torque
        #: frames are in (bit 0 left, bit 1 right in ``_torques_in``)
        self._held_fixes: list[can.Message] = []
        self._torques_in = 0
        self.next_heartbeat = 0.0
        self.hb_counter = 0
        self.frames_by_reason: dict[str, int] = {}
        self._ch_truth = truth_channel(log, plant)
        self._ch_pose = log.channel("/pose/truth", "foxglove.PoseInFrame")
        #: a summary-only log drops the poses: they are not even built for it
        self._log_pose = log.keeps("/pose/truth")
        self._ch_drives = log.channel("/drives/state")
        self._ch_reject = log.channel("/bus/rejections")
        self._last_states: list[tuple[int, int, int]] = []

    # -- clock -------------------------------------------------------------------------

    def log_time_ns(self, seq: int | None = None) -> int:
        """Log time: ``seq * period`` in lock-step (deterministic), wall clock otherwise."""
        if self.lockstep:
            return max(self.last_seq if seq is None else seq, 0) * self.period_ns
        return time.time_ns()

    def _expected(self, now: float) -> int:
        """The seq of the SYNC expected next at perf_counter time ``now`` (real time,
        started): the one after the last, or, while the controller skips slots, the first
        whose poll window is still open."""
        slot = math.ceil((now - self.sync_poll_s - self.sync_origin) / self.period_s)
        return max(self.last_seq + 1, self.seq0 + slot)

    def _sync_time(self, seq: int) -> float:
        """perf_counter time at which SYNC ``seq`` is due (real time, started)."""
        return self.sync_origin + (seq - self.seq0) * self.period_s

    def _next_sync(self, now: float) -> float:
        """perf_counter time at which the SYNC expected at ``now`` is due (real time,
        started)."""
        return self._sync_time(self._expected(now))

    def _catch_up(self, now: float) -> None:
        """Integrate the whole substeps elapsed on the wall clock, and from prepare_s before
        the expected SYNC through the end of its period and make its answer (real time
        only). An answer prepared for a slot the controller skipped is replaced; its pose
        fixes go with the new one."""
        if self.lockstep or not self.started:
            return
        expected = self._expected(now)
        due = int((now - self.sync_origin) / self.plant.substep_s)
        prepare = now >= self._sync_time(expected) - self.prepare_s
        if prepare:
            due = max(due, (expected - self.seq0) * self.plant_substeps())
        if due > self.substeps_done:
            self.plant.advance(due - self.substeps_done)
            self.substeps_done = due
        stale = self._prepared
        if prepare and (stale is None or stale[0] != expected):
            fixes, frames = self._answer(expected)
            self._prepared = (expected, fixes if stale is None else stale[1] + fixes, frames)

    # -- frames ------------------------------------------------------------------------

    def handle(self, msg: can.Message) -> None:
        """Apply one received frame."""
        decoded = self.decoder.decode(msg)
        if decoded is None:
            self._log_rejection()
            return
        frame, values = decoded
        name = frame.name
        if name == "SYNC":
            arrival = None
            if not self.lockstep:  # the kernel's receive time, if the interface gives one
                age = time.time() - msg.timestamp
                arrival = time.perf_counter() - (age if 0.0 <= age < self.period_s else 0.0)
            self.on_sync(int(values["seq"]), arrival)
        elif name in ("TORQUE_L", "TORQUE_R"):
            wheel = 0 if name == "TORQUE_L" else 1
            command = (wheel, float(values["torque"]), bool(int(values["flags"]) & 1),
                       int(values["seq"]))
            if self.bus_model is not None:  # applied at its modeled arrival
                self._deferred.append((msg, command))
            else:
                self.plant.command_torque(*command)
            if not self.lockstep and int(values["seq"]) == self.last_seq & 0xFFFF:
                self._torques_in |= 1 << wheel
                if self._torques_in == 0b11:
                    self._after_cycle()
        elif name == "NMT":
            self.plant.nmt(int(values["command"]), int(values["node"]))
        elif name == "ESTOP":
            self.plant.estop(int(values["source_node"]), int(values["reason"]))

    def _log_rejection(self) -> None:
        assert self.decoder.last_rejection is not None
        reason, frame_id, text = self.decoder.last_rejection
        self.log.write(self._ch_reject, self.log_time_ns(), {
            "t": self.plant.t, "reason": reason, "frame_id": frame_id, "text": text,
            "count": self.decoder.rejected[reason]})

    def on_sync(self, seq16: int, arrival: float | None = None) -> None:
        """Advance (lock-step), sample the sensors, answer, and log the truth.

        :param arrival: real time: perf_counter time at which the SYNC arrived
        """
        seq = seq16 if self.last_seq < 0 else codec.unwrap_seq(self.last_seq, seq16)
        if seq <= self.last_seq:
            return  # stale or duplicate SYNC: ignore (counted by the controller's side)
        if not self.started:
            self.started = True
            self.seq0 = seq
            self.sync_origin = time.perf_counter() if arrival is None else arrival
            self.substeps_done = 0
            if self.lockstep or self.bus_model is not None:
                # the heartbeats' counter restarts: their bits (on the modeled wire, in
                # --log-frames) must not depend on how many the wall-clock handshake took
                self.hb_counter = 0
            if self.bus_model is not None:
                self._advance_on_bus(seq)
            elif self.lockstep and seq > 0:
                self.plant.advance(self.plant_substeps() * seq)
            if self.on_start is not None:
                self.on_start()
        elif self.bus_model is not None:
            self._advance_on_bus(seq)
        elif self.lockstep:
            self.plant.advance(self.plant_substeps() * (seq - self.last_seq))
        elif arrival is not None:
            self.sync_origin = min(self.sync_origin, arrival - (seq - self.seq0) * self.period_s)
        self.last_seq = seq
        self._last_sync_at = time.perf_counter()
        prepared, self._prepared = self._prepared, None
        if prepared is not None and prepared[0] == seq:
            fixes, frames = prepared[1], prepared[2]
        else:
            fixes, frames = self._answer(seq)
            if prepared is not None:  # a skipped SYNC's fixes are still measurements
                fixes = prepared[1] + fixes
        send = self.bus.send
        if self.lockstep:
            # heartbeats and fixes before the per-cycle frames: the controller completes a
            # cycle on the latter, so everything of cycle k is consumed in cycle k
            if seq % max(1, round(HEARTBEAT_S / self.period_s)) == 0:
                self.send_heartbeats()
            for msg in fixes:
                send(msg)
        for msg in frames:
            send(msg)
        if not self.lockstep:
            self._send_held_fixes()  # the last cycle's, whose torques did not come
            self._held_fixes, self._torques_in = fixes, 0
        self._log_cycle(seq)

    def _advance_on_bus(self, seq: int) -> None:
        """Lock-step on the modeled wire: integrate to SYNC ``seq``'s modeled end, applying
        each torque received at its modeled arrival on the way (the substep it falls in is
        split there); a torque the wire delivers later waits for a later SYNC."""
        assert self.bus_model is not None
        sample_at = self.bus_model.sync_end_s(seq)
        due: list[tuple[float, tuple[int, float, bool, int]]] = []
        keep = []
        for msg, command in self._deferred:
            frame = self.bus_model.placed(msg)
            if frame is None and self.bus_model.lost(msg):
                continue  # never on the wire (wire faults): the drive never hears it
            if frame is not None and frame.end_s <= sample_at:
                due.append((frame.end_s, command))
            else:
                keep.append((msg, command))
        self._deferred = keep
        for arrival, command in sorted(due, key=lambda d: d[0]):
            self.plant.advance_to(arrival)
            self.plant.command_torque(*command)
        self.plant.advance_to(sample_at)

    def _after_cycle(self) -> None:
        """Real time, once both torques of the last SYNC's cycle are in (the controller's
        cycle is done): send what is kept off its SYNC-to-torque path, the cycle's pose fixes
        and the heartbeats if they are due."""
        self._send_held_fixes()
        now = time.perf_counter()
        if now >= self.next_heartbeat:
            self.send_heartbeats()
            self.next_heartbeat = now + HEARTBEAT_S

    def _send_held_fixes(self) -> None:
        for msg in self._held_fixes:
            self.bus.send(msg)
        self._held_fixes = []

    def _answer(self, seq: int) -> tuple[list[can.Message], list[can.Message]]:
        """Sample the sensors now for SYNC ``seq``; return the pose-fix frames and the
        cycle's frames (IMU, encoders)."""
        sample = self.plant.sample(seq)
        seq16 = seq & 0xFFFF
        fixes = []
        for fix in sample.pose_fixes if self.sensors else ():
            fseq = fix.sample_seq & 0xFFFF
            fixes.append(self._frame("POSE_FIX_XY", {"x": fix.x, "y": fix.y, "seq": fseq}))
            fixes.append(self._frame("POSE_FIX_HEADING", {"heading": fix.theta, "seq": fseq,
                                                          "quality": fix.quality}))
        rate, status = sample.gyro
        (c_l, v_l), (c_r, v_r) = sample.encoders
        encoders = [
            self._frame("ENCODER_L", {"position": c_l, "velocity": v_l, "seq": seq16}),
            self._frame("ENCODER_R", {"position": c_r, "velocity": v_r, "seq": seq16})]
        if not self.sensors:
            return [], encoders
        return fixes, [self._frame("IMU", {"yaw_rate": rate, "seq": seq16, "status": status}),
                       *encoders]

    def plant_substeps(self) -> int:
        """Substeps per control period."""
        return round(self.period_s / self.plant.substep_s)

    def _frame(self, name: str, values: dict[str, float | int]) -> can.Message:
        data, clipped = codec.encode_saturated(name, values)
        if clipped:
            self.log.event(self.log_time_ns(), "WARNING", "sensor_clipped",
                           f"{name}: {', '.join(clipped)} clipped to the frame's range")
        return can.Message(arbitration_id=protocol.FRAME_BY_NAME[name].frame_id, data=data,
                           is_extended_id=False)

    def send_heartbeats(self) -> None:
        """Send one heartbeat per emulated node."""
        self.hb_counter = (self.hb_counter + 1) & 0xFF
        for node, state, error in self.plant.node_states():
            if not self.sensors and node in SENSOR_NODES:
                continue
            name = f"HEARTBEAT_{NodeId(node).name}"
            self.bus.send(self._frame(name, {"state": state, "error": error,
                                             "counter": self.hb_counter}))

    # -- logging -----------------------------------------------------------------------

    def _log_cycle(self, seq: int) -> None:
        t = seq * self.period_s
        log_ns = self.log_time_ns(seq)
        truth = self.plant.truth()
        write_truth(self.log, self._ch_truth, log_ns, seq, t, self.plant.t, truth)
        if seq % POSE_EVERY == 0 and self._log_pose:
            xm = truth["x1"] + 0.5 * (truth["x2"] - truth["x1"])
            ym = truth["y1"] + 0.5 * (truth["y2"] - truth["y1"])
            self.log.write(self._ch_pose, log_ns, pose_in_frame(log_ns, xm, ym, truth["theta1"]))
        self._log_events(log_ns, seq)

    def _log_events(self, log_ns: int, seq: int) -> None:
        for level, name, text in self.plant.pop_events():
            self.log.event(log_ns, level, name, text)
        states = self.plant.node_states(clear=False)  # the heartbeats report and clear them
        if states != self._last_states:
            for node, state, error in states:
                self.log.write(self._ch_drives, log_ns, {
                    "seq": seq, "t": seq * self.period_s, "node": node, "state": state,
                    "error": error})
            self._last_states = states

    # -- main loop ---------------------------------------------------------------------

    def serve(self, stop_after_s: float | None = None, *,
              check_stop: Callable[[], None]) -> None:
        """Serve until ``stop_after_s`` of plant time, or until ``check_stop`` raises.

        :param check_stop: called on each pass, at least every
            :data:`~drivers.cli.STOP_POLL_S`; raises KeyboardInterrupt once a stop was
            requested (:class:`drivers.cli.StopRequest`)
        :raises KeyboardInterrupt: from ``check_stop``

        Real time: shortly before each expected SYNC the truth is integrated through the
        end of the period and the bus polled (see the module's docstring); logging is
        serviced only in the time left before that point.
        """
        while True:
            check_stop()
            now = time.perf_counter()
            # heartbeats before the first SYNC; then in lock-step with the SYNCs, in real
            # time after a cycle's torques, and here only when none have come for a while
            late = HEARTBEAT_GRACE_S if self.started else 0.0
            if (not self.lockstep or not self.started) and now >= self.next_heartbeat + late:
                self._catch_up(now)
                self.send_heartbeats()
                self.next_heartbeat = now + HEARTBEAT_S
                now = time.perf_counter()
            timeout = STOP_POLL_S if self.lockstep else 0.01
            poll_until = 0.0
            if self.started and not self.lockstep:
                prepare_at = self._next_sync(now) - self.prepare_s
                if now >= prepare_at:  # the expected SYNC's poll window
                    # its answer first, if the last pass ended just short of the prepare
                    # point: else the SYNC would wait for the integration
                    self._catch_up(now)
                    poll_until = prepare_at + self.prepare_s + self.sync_poll_s
                else:
                    timeout = min(timeout, prepare_at - now)
                    if self.busy_wait and now - self._last_sync_at < BUSY_WAIT_IDLE_S:
                        poll_until = now + timeout  # poll up to the next prepare point
            frames = self.bus.recv_all(0.0 if now < poll_until else timeout)
            while not frames and time.perf_counter() < poll_until:
                frames = self.bus.recv_all(0.0)
            now = time.perf_counter()
            self._catch_up(now)
            for msg in frames:
                self.handle(msg)
            if self.lockstep:
                self.log.service(0.0005)
                if stop_after_s is not None and self.plant.t >= stop_after_s:
                    return
                continue
            if self.started:
                self._log_events(self.log_time_ns(), self.last_seq)
                now = time.perf_counter()
                budget = self._next_sync(now) - self.prepare_s - now - 50e-6
                if budget > 0.0:
                    self.log.service(budget)
                    if not gc.isenabled() and self.last_seq % 100 == 0:
                        gc.collect(0)  # --rt turned automatic GC off
            else:
                self.log.service(0.0005)
            if stop_after_s is not None and self.plant.t >= stop_after_s:
                return


def truth_channel(log: LogWriter, plant: Plant) -> int:
    """Register ``/plant/truth`` as a row channel: seq, t, t_plant, then the fields of
    :meth:`Plant.truth` (always the same, in the same order); see :func:`write_truth`."""
    return log.row_channel("/plant/truth", ("seq", "t", "t_plant", *plant.truth()))


def write_truth(log: LogWriter, channel: int, log_ns: int, seq: int, t: float,
                t_plant: float, truth: dict[str, float]) -> None:
    """Log one ``/plant/truth``: cycle ``seq`` at control time ``t`` [s], plant time
    ``t_plant`` [s], ``truth`` as :meth:`Plant.truth` returned it."""
    log.write_row(channel, log_ns, (seq, t, t_plant, *truth.values()))


def plant_log_path(folder: Path) -> Path:
    """``plant.mcap`` in the run folder."""
    return folder / "plant.mcap"
