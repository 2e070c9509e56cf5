"""The controller's CAN node: the fixed-rate loop, its timing record, safety and logging.

Each cycle k (DESIGN.md, "Two clocks"):

1. wait for slot k's absolute deadline (real time) — or not at all (lock-step);
2. send SYNC k; the plant samples its sensors on it;
3. collect the sensor frames of seq k (encoders, gyro; pose fixes whenever they come);
4. EKF step (odometry and gyro), reference at t = k * period, tracking law;
5. send TORQUE_L/TORQUE_R for seq k; then apply the delayed pose fixes that came in (the
   EKF re-propagates them from their sample time), log the cycle and do housekeeping in
   the slack.

The timing record of every cycle (``/control/cycle``; all zero in lock-step, whose logs
must be reproducible bit for bit): ``period_us`` (wake-up to wake-up),
``lateness_us`` (wake-up after the deadline), ``sensor_wait_us`` (SYNC sent to last sensor
frame), ``compute_us`` (sensors in to last torque frame out), ``latency_us`` (SYNC sent to
last torque frame sent), ``deadline_miss`` (the cycle ended after the next deadline; the
missed slots are skipped and counted in ``skipped``).
"""

from __future__ import annotations

import dataclasses
import gc
import math
import time
from dataclasses import dataclass, field
from typing import Any

import can

from controller.estimator import Estimate, PoseEKF, PoseFix
from controller.laws import Command, Measurement, TrackingController
from controller.timing import DeadlineClock
from controller.trajectories import Reference, Trajectory
from drivers import protocol
from drivers.bus import NodeBus
from drivers.errors import ConfigError, DriverFaultError, WatchdogError
from drivers.protocol import EstopReason, NmtCommand, NodeId, NodeState
from drivers.robot import RobotDescription
from logs.schemas import frame_transform, line_strip_scene, pose_in_frame
from logs.writer import LogWriter

#: frames the controller consumes (kernel filters on SocketCAN)
ACCEPTED_FRAMES = (
    "ESTOP", "ENCODER_L", "ENCODER_R", "IMU", "POSE_FIX_XY", "POSE_FIX_HEADING",
    "HEARTBEAT_DRIVE_LEFT", "HEARTBEAT_DRIVE_RIGHT", "HEARTBEAT_IMU", "HEARTBEAT_POSE_SENSOR",
    "EMCY_DRIVE_LEFT", "EMCY_DRIVE_RIGHT",
)
DRIVE_NODES = (int(NodeId.DRIVE_LEFT), int(NodeId.DRIVE_RIGHT))
PLANT_NODES = (*DRIVE_NODES, int(NodeId.IMU), int(NodeId.POSE_SENSOR))
#: log messages queued beyond this are serialised even at the cost of the next deadline
MAX_LOG_BACKLOG = 20000
#: heartbeat period of the controller node [s]
HEARTBEAT_S = 0.1
#: Foxglove pose/tf messages are written every this many cycles (the per-cycle topics have all)
FOXGLOVE_EVERY = 10


@dataclass
class SafetyLimits:
    """Watchdog settings of the controller; the ``[safety]`` table of a config file."""

    #: encoder frames missing for this long (and at least 3 periods) trip the sensor
    #: watchdog [s]
    sensor_timeout_s: float = 0.25
    #: no plant heartbeat for this long is a lost plant [s] (real time)
    heartbeat_timeout_s: float = 0.5
    #: start-up: wait this long for the plant's heartbeats [s]
    handshake_timeout_s: float = 5.0
    #: lock-step: wait this long for a cycle's sensor frames before giving up [s]
    lockstep_sensor_timeout_s: float = 2.0
    #: real time: wait for sensor frames until this fraction of the period after SYNC
    sensor_deadline_fraction: float = 0.6

    def _validate(self) -> None:
        for name in ("sensor_timeout_s", "heartbeat_timeout_s", "handshake_timeout_s",
                     "lockstep_sensor_timeout_s"):
            if not getattr(self, name) > 0.0:
                raise ConfigError(f"safety.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 < self.sensor_deadline_fraction < 1.0:
            raise ConfigError("safety.sensor_deadline_fraction must be in (0, 1)")


@dataclass
class CycleSensors:
    """Sensor frames collected for one cycle."""

    enc: list[tuple[int, float] | None] = field(default_factory=lambda: [None, None])
    gyro: tuple[float, int] | None = None

    def complete(self) -> bool:
        """All per-cycle frames (both encoders and the gyro) are in."""
        return self.enc[0] is not None and self.enc[1] is not None and self.gyro is not None


@dataclass
class RunStats:
    """What the loop counted, for run.json and the summary."""

    cycles: int = 0
    skipped: int = 0
    deadline_misses: int = 0
    missing_sensor_cycles: int = 0
    stale_frames: int = 0
    duplicate_frames: int = 0
    first_sync_wall: float | None = None
    exit_reason: str = "completed"

    def to_dict(self) -> dict[str, Any]:
        """Return the counts for run.json."""
        return {"cycles": self.cycles, "skipped_slots": self.skipped,
                "deadline_misses": self.deadline_misses,
                "missing_sensor_cycles": self.missing_sensor_cycles,
                "stale_frames": self.stale_frames, "duplicate_frames": self.duplicate_frames,
                "first_sync_wall": self.first_sync_wall, "exit_reason": self.exit_reason}


class ControllerNode:
    """The controller process's loop on ``bus``.

    :param description: the nominal robot description (the controller's model)
    :param law: tracking law from :func:`controller.laws.make_controller`
    :param estimator: pose EKF; the law acts on its estimate, never on truth
    :param cycles: number of control slots of the run
    :param progress: called about twice a second with (t, total_s, est_error_m, misses)
    """

    def __init__(self, bus: NodeBus, log: LogWriter, description: RobotDescription,
                 trajectory: Trajectory, law: TrackingController, estimator: PoseEKF, *,
                 period_s: float, cycles: int, lockstep: bool,
                 safety: SafetyLimits | None = None, progress: Any = None) -> None:
        self.bus = bus
        self.log = log
        self.description = description
        self.trajectory = trajectory
        self.law = law
        self.estimator = estimator
        self.period_s = period_s
        self.period_ns = int(round(period_s * 1e9))
        self.cycles = cycles
        self.lockstep = lockstep
        self.safety = safety or SafetyLimits()
        self.progress = progress
        self.decoder = protocol.FrameDecoder(ACCEPTED_FRAMES)
        self.clock = DeadlineClock(period_s)
        self.stats = RunStats()
        self.rad_per_count = description.encoder.rad_per_count
        self.limit = description.drives.torque_limit_Nm
        #: resolution of the torque signal on the wire [N m]
        self.torque_step = protocol.FRAME_BY_NAME["TORQUE_L"].signal("torque").scale
        self.heartbeats: dict[int, tuple[float, int, int]] = {}
        self.pending: dict[int, CycleSensors] = {}
        self.fix_parts: dict[int, dict[str, Any]] = {}
        self.fixes: list[PoseFix] = []
        self.seq = 0
        self.armed = False
        self.running = False
        self.estop_seen = False
        self._last_enc_seq = 0
        self._last_cmd = (0.0, 0.0)
        ch = log.channel
        self._ch = {
            "cycle": ch("/control/cycle"), "reference": ch("/control/reference"),
            "command": ch("/control/command"), "internal": ch("/control/internal"),
            "state": ch("/estimator/state"), "innovation": ch("/estimator/innovation"),
            "heartbeat": ch("/bus/heartbeat"), "reject": ch("/bus/rejections"),
            "pose_est": ch("/pose/estimate", "foxglove.PoseInFrame"),
            "pose_ref": ch("/pose/reference", "foxglove.PoseInFrame"),
            "tf": ch("/tf", "foxglove.FrameTransform"),
            "scene": ch("/scene/reference_path", "foxglove.SceneUpdate"),
        }

    # -- time --------------------------------------------------------------------------

    def log_time_ns(self, seq: int | None = None) -> int:
        """Log time: ``seq * period`` in lock-step (deterministic), wall clock otherwise."""
        if self.lockstep:
            return (self.seq if seq is None else seq) * self.period_ns
        return time.time_ns()

    # -- frames ------------------------------------------------------------------------

    def _send(self, name: str, values: dict[str, float | int]) -> None:
        self.bus.send(can.Message(arbitration_id=protocol.FRAME_BY_NAME[name].frame_id,
                                  data=protocol.encode(name, values), is_extended_id=False))

    def _receive(self, timeout: float) -> None:
        for msg in self.bus.recv_all(timeout):
            self._handle(msg)

    def _handle(self, msg: can.Message) -> None:
        decoded = self.decoder.decode(msg)
        if decoded is None:
            reason, frame_id, text = self.decoder.last_rejection
            self.log.write(self._ch["reject"], self.log_time_ns(), {
                "t": self.seq * self.period_s, "reason": reason, "frame_id": frame_id,
                "text": text, "count": self.decoder.rejected[reason]})
            return
        frame, v = decoded
        name = frame.name
        if name.startswith("HEARTBEAT_"):
            node = frame.frame_id - 0x700
            state, error = int(v["state"]), int(v["error"])
            previous = self.heartbeats.get(node)
            self.heartbeats[node] = (time.perf_counter(), state, error)
            if self.running and (previous is None or previous[1:] != (state, error)):
                self._log_heartbeat(node, state, error)
            return
        if name == "ESTOP":
            self.estop_seen = True
            return
        if name.startswith("EMCY_"):
            self.log.event(self.log_time_ns(), "ERROR", "emcy",
                           f"{name}: error code 0x{int(v['error_code']):04x}")
            return
        seq = protocol.unwrap_seq(self.seq, int(v["seq"]))
        if name.startswith("POSE_FIX"):
            self._collect_fix(name, seq, v)
            return
        if seq != self.seq:
            self.stats.stale_frames += 1  # a frame of another cycle: stale or out of order
            return
        sensors = self.pending.setdefault(seq, CycleSensors())
        if name == "IMU":
            if sensors.gyro is not None:
                self.stats.duplicate_frames += 1
            sensors.gyro = (float(v["yaw_rate"]), int(v["status"]))
        else:
            wheel = 0 if name == "ENCODER_L" else 1
            if sensors.enc[wheel] is not None:
                self.stats.duplicate_frames += 1
            sensors.enc[wheel] = (int(v["position"]), float(v["velocity"]))

    def _log_heartbeat(self, node: int, state: int, error: int) -> None:
        self.log.write(self._ch["heartbeat"], self.log_time_ns(), {
            "t": self.seq * self.period_s, "node": node, "state": state, "error": error})

    def _collect_fix(self, name: str, seq: int, v: dict[str, float | int]) -> None:
        if seq > self.seq or seq < self.seq - 1000:
            self.stats.stale_frames += 1
            return
        parts = self.fix_parts.setdefault(seq, {})
        key = "xy" if name == "POSE_FIX_XY" else "heading"
        if key in parts:
            self.stats.duplicate_frames += 1
            return
        parts[key] = v
        if len(parts) == 2:
            del self.fix_parts[seq]
            self.fixes.append(PoseFix(x=float(parts["xy"]["x"]), y=float(parts["xy"]["y"]),
                                      theta=float(parts["heading"]["heading"]),
                                      quality=int(parts["heading"]["quality"]),
                                      sample_seq=seq))
        if len(self.fix_parts) > 64:  # halves that never found their partner
            for old in sorted(self.fix_parts)[:-32]:
                del self.fix_parts[old]

    # -- start and stop ------------------------------------------------------------------

    def handshake(self) -> None:
        """Wait for both drives' heartbeats, arm them, and wait until they report ARMED.

        :raises WatchdogError: when the plant does not answer within the handshake timeout
        """
        deadline = time.perf_counter() + self.safety.handshake_timeout_s
        while not all(node in self.heartbeats for node in PLANT_NODES):
            if time.perf_counter() > deadline:
                missing = [NodeId(n).name.lower() for n in PLANT_NODES
                           if n not in self.heartbeats]
                raise WatchdogError(
                    f"no heartbeat from the plant ({', '.join(missing)}) within "
                    f"{self.safety.handshake_timeout_s:g} s: is wmr-plant running on the same "
                    "bus (same -i/-c/--bus-kwargs)?")
            self._receive(0.05)
        if any(self.heartbeats[n][1] in (NodeState.FAULT, NodeState.ESTOP) for n in DRIVE_NODES):
            self._send("NMT", {"command": int(NmtCommand.CLEAR_FAULTS), "node": 0})
        self._send("NMT", {"command": int(NmtCommand.ARM), "node": 0})
        deadline = time.perf_counter() + 1.0
        while True:
            # the plant arms on receipt; in lock-step its heartbeats wait for SYNCs, so
            # accept the arm as sent once the frame is out and the drives were healthy
            if self.lockstep or all(self.heartbeats[n][1] == NodeState.ARMED
                                    for n in DRIVE_NODES):
                break
            if time.perf_counter() > deadline:
                raise DriverFaultError("the drives did not arm within 1 s (heartbeat state "
                                       f"{[self.heartbeats[n][1] for n in DRIVE_NODES]})")
            self._receive(0.02)
        self.armed = True
        self.log.event(self.log_time_ns(0), "INFO", "armed", "drives armed")

    def safe_stop(self, reason: str, *, estop: EstopReason | None = None) -> None:
        """Command zero torque, optionally E-stop, and disarm. Safe to call twice."""
        if not self.armed and estop is None:
            return
        seq16 = (self.seq + 1) & 0xFFFF  # the next cycle's command: zero, disabled
        for name in ("TORQUE_L", "TORQUE_R"):
            self._send(name, {"torque": 0.0, "seq": seq16, "flags": 0})
        if estop is not None:
            self._send("ESTOP", {"source_node": int(NodeId.CONTROLLER), "reason": int(estop)})
        self._send("NMT", {"command": int(NmtCommand.DISARM), "node": 0})
        self.armed = False
        self.stats.exit_reason = reason
        self.log.event(self.log_time_ns(), "INFO" if estop is None else "ERROR", "disarmed",
                       f"zero torque and disarm: {reason}")

    # -- the loop ------------------------------------------------------------------------

    def run(self) -> RunStats:
        """Run all cycles; return the counts. Raises on faults after a safe stop."""
        self._log_reference_path()
        # heartbeats of the handshake arrive on the wall clock: log the states once, in node
        # order, so that a lock-step log does not depend on when they came
        self.running = True
        for node in sorted(self.heartbeats):
            self._log_heartbeat(node, *self.heartbeats[node][1:])
        self.clock.start(time.perf_counter() + (0.0 if self.lockstep else 2 * self.period_s))
        k = 0
        prev_wake = None
        next_progress = 0.0
        gc_disabled = not gc.isenabled()
        hb_every = max(1, int(round(HEARTBEAT_S / self.period_s)))
        next_heartbeat = 0
        while k < self.cycles:
            self.seq = k
            deadline = self.clock.deadline(k)
            wake = time.perf_counter() if self.lockstep else self.clock.wait_until(deadline)
            t_sync = time.perf_counter()
            self._send("SYNC", {"seq": k & 0xFFFF})
            if k >= next_heartbeat:
                self._send("HEARTBEAT_CONTROLLER", {
                    "state": int(NodeState.ARMED if self.armed else NodeState.DISARMED),
                    "error": 0, "counter": (k // hb_every) & 0xFF})
                next_heartbeat = k - k % hb_every + hb_every
            if self.stats.first_sync_wall is None:
                self.stats.first_sync_wall = time.time()
            sensors, t_sensors = self._await_sensors(k, t_sync)
            est = self.estimator.step(k, self._wheel_angles(sensors), self._gyro(sensors))
            t = k * self.period_s
            ref = self.trajectory.sample(t)
            cmd = self._command(sensors, est, ref)
            seq16 = k & 0xFFFF
            self._send("TORQUE_L", {"torque": cmd.tau1, "seq": seq16, "flags": 1})
            self._send("TORQUE_R", {"torque": cmd.tau2, "seq": seq16, "flags": 1})
            t_done = time.perf_counter()
            if self.fixes:  # delayed pose fixes: absorbed after the torques are out
                post = self.estimator.apply_fixes(self.fixes)
                self.fixes = []
                est = dataclasses.replace(post, innovations=est.innovations + post.innovations)
            nxt = k + 1 if self.lockstep else self.clock.next_slot(k, time.perf_counter())
            missed = nxt - (k + 1)
            self.stats.cycles += 1
            self.stats.skipped += missed
            if missed:
                self.stats.deadline_misses += 1
            self._log_cycle(k, t, ref, est, cmd, wake - deadline,
                            (wake - prev_wake) if prev_wake is not None else self.period_s,
                            t_sensors - t_sync, t_done - t_sensors, t_done - t_sync, missed)
            prev_wake = wake
            self.pending.pop(k, None)
            self._check_safety(k, sensors)
            if self.progress is not None and t_done >= next_progress:
                err = math.hypot(est.x - ref.x_m, est.y - ref.y_m) if est.valid else float("nan")
                self.progress(t, self.cycles * self.period_s, err, self.stats.deadline_misses)
                next_progress = t_done + 0.5
            # slack: logging and housekeeping, never past the next deadline's spin window
            budget = (self.clock.deadline(nxt) - self.clock.spin_s - 100e-6
                      - time.perf_counter())
            if self.lockstep:
                budget = 0.01
            elif self.log.backlog > MAX_LOG_BACKLOG:
                # the loop cannot keep up with its log: losing slots beats losing log data
                # or growing without bound; the slots this costs are skipped and counted
                budget = max(budget, 0.005)
            if budget > 0.0:
                self.log.service(budget)
                if gc_disabled and time.perf_counter() < self.clock.deadline(nxt) - 5e-4:
                    gc.collect(0)
            k = nxt
        self.safe_stop("run completed")
        return self.stats

    def _await_sensors(self, k: int, t_sync: float) -> tuple[CycleSensors, float]:
        """Receive until the cycle's sensor frames are in or the wait ends."""
        if self.lockstep:
            limit = t_sync + self.safety.lockstep_sensor_timeout_s
        else:
            limit = self.clock.deadline(k) + self.safety.sensor_deadline_fraction * self.period_s
        sensors = self.pending.setdefault(k, CycleSensors())
        while not sensors.complete():
            if self.lockstep and self.bus.cycle_answered(k):
                break  # the plant has answered SYNC k: what is missing was lost
            remaining = limit - time.perf_counter()
            if remaining <= 0.0:
                if self.lockstep:
                    raise WatchdogError(
                        f"lock-step: no sensor frames for cycle {k} within "
                        f"{self.safety.lockstep_sensor_timeout_s:g} s: the plant stopped")
                break
            # real time: poll, never block: a core that idles wakes tens of µs late
            self._receive(0.0 if not self.lockstep else remaining)
        return sensors, time.perf_counter()

    def _wheel_angles(self, sensors: CycleSensors) -> tuple[float, float] | None:
        if sensors.enc[0] is None or sensors.enc[1] is None:
            return None
        return (sensors.enc[0][0] * self.rad_per_count, sensors.enc[1][0] * self.rad_per_count)

    @staticmethod
    def _gyro(sensors: CycleSensors) -> float | None:
        if sensors.gyro is None or sensors.gyro[1] & 1:  # missing or saturated
            return None
        return sensors.gyro[0]

    def _command(self, sensors: CycleSensors, est: Estimate, ref: Reference) -> Command:
        angles = self._wheel_angles(sensors)
        if not est.valid or angles is None or sensors.enc[0] is None or sensors.enc[1] is None:
            # no pose yet, or no wheels this cycle: hold zero torque (counted by the watchdog)
            self._last_cmd = (0.0, 0.0)
            return Command(tau1=0.0, tau2=0.0, saturated=False, phi1_c=ref.phi1_r,
                           theta_c=ref.theta, diagnostics={})
        meas = Measurement(t=ref.t, phi1=angles[0], phi2=angles[1],
                           phi1_dot=sensors.enc[0][1], phi2_dot=sensors.enc[1][1],
                           x=est.x, y=est.y, theta=est.theta, theta_dot=est.omega)
        cmd = self.law.update(meas, ref)
        lim = self.limit
        if not (-lim <= cmd.tau1 <= lim and -lim <= cmd.tau2 <= lim) or not (
                math.isfinite(cmd.tau1) and math.isfinite(cmd.tau2)):
            raise DriverFaultError(f"law {self.law.name} returned torques ({cmd.tau1}, "
                                   f"{cmd.tau2}) outside ±{lim} N m")
        self._last_cmd = (cmd.tau1, cmd.tau2)
        return cmd

    def _check_safety(self, k: int, sensors: CycleSensors) -> None:
        if sensors.enc[0] is None or sensors.enc[1] is None:
            self.stats.missing_sensor_cycles += 1
            silent_s = (k - self._last_enc_seq) * self.period_s
            if silent_s >= max(self.safety.sensor_timeout_s, 3 * self.period_s):
                self.safe_stop("sensor watchdog", estop=EstopReason.SENSOR_WATCHDOG)
                raise WatchdogError(f"sensor watchdog: no encoder frames for {silent_s:.3f} s "
                                    f"(cycles {self._last_enc_seq + 1}..{k})")
        else:
            self._last_enc_seq = k
        if self.estop_seen:
            self.safe_stop("E-stop received on the bus")
            raise DriverFaultError(f"E-stop frame received on the bus at cycle {k}")
        if not self.lockstep:
            now = time.perf_counter()
            for node in DRIVE_NODES:
                last, state, error = self.heartbeats.get(node, (now, 0, 0))
                if now - last > self.safety.heartbeat_timeout_s:
                    self.safe_stop("plant heartbeat lost", estop=EstopReason.HEARTBEAT_LOST)
                    raise WatchdogError(f"lost the heartbeat of node {node} for "
                                        f"{now - last:.2f} s: the plant emulator is gone")
                if state in (NodeState.FAULT, NodeState.ESTOP):
                    self.safe_stop(f"drive {node} reports state {NodeState(state).name}")
                    raise DriverFaultError(f"drive {node} reports {NodeState(state).name} "
                                           f"(error bits 0x{error:04x})")

    # -- logging -------------------------------------------------------------------------

    def _log_cycle(self, k: int, t: float, ref: Reference, est: Estimate, cmd: Command,
                   lateness: float, period: float, sensor_wait: float, compute: float,
                   latency: float, missed: int) -> None:
        ns = self.log_time_ns(k)
        step = self.torque_step
        sent = (round(cmd.tau1 / step) * step, round(cmd.tau2 / step) * step)
        write = self.log.write
        ch = self._ch
        if self.lockstep:  # no wall clock in a lock-step log: it must be reproducible
            period = lateness = compute = sensor_wait = latency = 0.0
        write(ch["cycle"], ns, {
            "seq": k, "t": t, "period_us": period * 1e6, "lateness_us": lateness * 1e6,
            "compute_us": compute * 1e6, "sensor_wait_us": sensor_wait * 1e6,
            "latency_us": latency * 1e6, "deadline_miss": bool(missed), "skipped": missed,
            "tau1_cmd": cmd.tau1, "tau2_cmd": cmd.tau2})
        write(ch["reference"], ns, {
            "seq": k, "t": t, "x1r": ref.x1r, "y1r": ref.y1r, "x2r": ref.x2r, "y2r": ref.y2r,
            "x3r": ref.x3r, "y3r": ref.y3r, "theta_r": ref.theta, "phi1_r": ref.phi1_r,
            "phi2_r": ref.phi2_r, "phi1_c": cmd.phi1_c, "theta_c": cmd.theta_c,
            "x_mr": ref.x_m, "y_mr": ref.y_m})
        write(ch["state"], ns, {
            "seq": k, "t": t, "x": est.x, "y": est.y, "theta": est.theta, "P": list(est.P),
            "v": est.v, "omega": est.omega, "gyro_bias": est.gyro_bias, "valid": est.valid,
            "predict_only": est.predict_only})
        write(ch["command"], ns, {
            "seq": k, "t": t, "tau1_cmd": cmd.tau1, "tau2_cmd": cmd.tau2,
            "tau1_sent": sent[0], "tau2_sent": sent[1], "saturated": cmd.saturated,
            "controller": self.law.name})
        if cmd.diagnostics:
            write(ch["internal"], ns, {"seq": k, "t": t, "diagnostics": cmd.diagnostics})
        for inn in est.innovations:
            write(ch["innovation"], ns, {
                "seq": k, "t": t, "sensor": inn.sensor, "innovation": list(inn.innovation),
                "S": list(inn.S), "nis": inn.nis, "accepted": inn.accepted})
        if k % FOXGLOVE_EVERY == 0:
            if est.valid:
                write(ch["pose_est"], ns, pose_in_frame(ns, est.x, est.y, est.theta))
                write(ch["tf"], ns, frame_transform(ns, est.x, est.y, est.theta))
            write(ch["pose_ref"], ns, pose_in_frame(ns, ref.x_m, ref.y_m, ref.theta))

    def _log_reference_path(self) -> None:
        total = self.cycles * self.period_s
        n = max(2, min(2000, int(total / 0.05)))
        points = []
        for i in range(n):
            ref = self.trajectory.sample(total * i / (n - 1))
            points.append((ref.x_m, ref.y_m))
        self.log.write(self._ch["scene"], self.log_time_ns(0), line_strip_scene(
            self.log_time_ns(0), points))
