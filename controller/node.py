"""The controller's CAN node: the fixed-rate loop, its timing record, safety and logging.

The wheel drives are a :class:`drivers.motor.MotorDriver` back-end (``--drives``). With
synchronous drives (``native``) each cycle k is (docs/architecture.md, "Two clocks"):

1. wait for slot k's absolute deadline (real time) — or not at all (lock-step);
2. send SYNC k (the frame made in the slack of cycle k - 1); the plant samples its sensors
   on it;
3. collect the sensor frames of seq k (encoders, gyro; pose fixes whenever they come);
4. EKF step (odometry and gyro), reference at t = k * period (sampled in the slack of
   cycle k - 1), tracking law; a wheel sample missing from the cycle is bridged by that
   wheel's last one, dead-reckoned (angle + rate × gap), for up to :data:`HOLD_S`, and the
   EKF dead-reckons its estimate over the same gap;
5. send the torques for seq k; then apply the delayed pose fixes that came in (the
   EKF re-propagates them from their sample time), make the next cycle's reference and
   SYNC frame, log the cycle and do housekeeping in the slack.

With asynchronous drives (``odrive``: the drives stream their encoder estimates on their own
clock, there is no SYNC and no other sensor) steps 2–3 become: drain the bus and take the
latest encoder sample of each wheel, extrapolated over its age to the cycle's start
(angle + rate × age); the EKF runs on odometry alone (every estimate is flagged
``predict_only``), started at the run's initial pose; the sensor watchdog watches the age
of the older sample.

The timing record of every cycle (``/control/cycle``; all zero in lock-step, whose logs
must be reproducible bit for bit): ``period_us`` (wake-up to wake-up),
``lateness_us`` (wake-up after the deadline), ``sensor_wait_us`` (SYNC sent to last sensor
frame; asynchronous drives: age of the older encoder sample at the cycle's start),
``compute_us`` (sensors in to last torque frame out), ``latency_us`` (cycle start, i.e.
SYNC sent, to last torque frame sent), ``deadline_miss`` (the cycle ended after the next
deadline; the missed slots are skipped and counted in ``skipped``).
"""

from __future__ import annotations

import dataclasses
import functools
import gc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can

from controller.estimator import Estimate, PoseEKF, PoseFix
from controller.laws import Command, Measurement, TrackingController
from controller.timing import DeadlineClock
from controller.trajectories import Reference, Trajectory
from drivers import codec, protocol
from drivers.backends import DEFAULT as DEFAULT_DRIVES
from drivers.backends import driver_class, make_driver
from drivers.bus import FrameBus
from drivers.cli import STOP_POLL_S
from drivers.errors import ConfigError, DriverFaultError, WatchdogError
from drivers.motor import WHEELS, WheelSample
from drivers.protocol import EstopReason, NodeId
from drivers.realtime import DurationHistogram
from drivers.robot import RobotDescription
from logs.schemas import line_strip_scene
from logs.writer import LogWriter

#: native frames the controller itself consumes with synchronous drives, besides the
#: drives' own frames (:attr:`drivers.motor.MotorDriver.accepted_ids`)
SENSOR_FRAMES = ("ESTOP", "IMU", "POSE_FIX_XY", "POSE_FIX_HEADING", "HEARTBEAT_IMU",
                 "HEARTBEAT_POSE_SENSOR")
#: native sensor nodes whose heartbeats the handshake waits for (synchronous drives)
SENSOR_NODES = (int(NodeId.IMU), int(NodeId.POSE_SENSOR))
#: log records (messages, a cycle's packed rows) queued beyond this: the loop waits for its
#: log sink after the cycle's torques
MAX_LOG_BACKLOG = 20000
#: ... for up to this long [s], even at the cost of the next deadlines
BACKLOG_WAIT_S = 0.005
#: a drive fault's message names the loop's worst deadline miss in this long before it [s]
RECENT_MISS_S = 1.0
#: heartbeat period of the controller node [s] (the DBC's cycle time)
HEARTBEAT_S = protocol.HEARTBEAT_PERIOD_MS * 1e-3
#: time a real-time cycle gives to re-propagating delayed pose fixes after its torques [s]
#: (a fix 30 ms old replays 30 cycles, ~0.2-0.5 ms: alone it made the cycle overrun)
FIX_BUDGET_S = 50e-6
#: synchronous drives: a wheel sample missing from its cycle is replaced by that wheel's last
#: one, dead-reckoned at its rate, for up to this long; after that the cycle commands zero
#: torque until the frames return (the sensor watchdog ends the run at sensor_timeout_s) [s]
HOLD_S = 0.01
#: synchronous drives: the sensor watchdog needs this many cycles in a row without encoder
#: frames, besides its time, so that a stall of the loop itself (its slots skipped, the
#: sensors not asked) followed by one late answer does not pass for silent sensors
WATCHDOG_MIN_CYCLES = 3
#: the log sink writes the Foxglove poses and /tf of every this many cycles (the per-cycle
#: topics have all)
FOXGLOVE_EVERY = 10
#: the loop's logging CPU time is measured on every this many cycles (prime to the periods
#: of the pose fixes and the heartbeats: a sample of every kind of cycle)
LOG_CPU_EVERY = 7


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
    #: start-up: the drives get this long to confirm that they are armed [s]
    arm_timeout_s: float = 1.0

    def _validate(self) -> None:
        for name in ("sensor_timeout_s", "heartbeat_timeout_s", "handshake_timeout_s",
                     "lockstep_sensor_timeout_s", "arm_timeout_s"):
            if not getattr(self, name) > 0.0:
                raise ConfigError(f"safety.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 < self.sensor_deadline_fraction < 1.0:
            raise ConfigError("safety.sensor_deadline_fraction must be in (0, 1)")


def own_frames(synchronous: bool, sensors: str) -> tuple[str, ...]:
    """The native frames the controller consumes itself: the native sensors' (``--sensors
    native``), and ESTOP on a synchronous (native-protocol) bus."""
    if sensors == "native":
        return SENSOR_FRAMES
    return ("ESTOP",) if synchronous else ()


def accepted_ids(drives: str, description: RobotDescription, sensors: str | None = None
                 ) -> list[int]:
    """The 11-bit ids the controller consumes with the ``drives`` back-end and the
    ``sensors`` (default: the back-end's) (kernel filters).

    :raises ConfigError: for an unknown back-end or a description it refuses
    """
    cls = driver_class(drives)
    ids = set(cls.frame_ids(description))
    ids |= {protocol.FRAME_BY_NAME[name].frame_id
            for name in own_frames(cls.synchronous, sensors or cls.sensor_sets[0])}
    return sorted(ids)


@dataclass
class CycleSensors:
    """The controller's own sensor frames (synchronous drives) collected for one cycle."""

    gyro: tuple[float, int] | None = None


@dataclass
class RunStats:
    """What the loop counted, for run.json and the summary."""

    cycles: int = 0
    skipped: int = 0
    deadline_misses: int = 0
    missing_sensor_cycles: int = 0
    stale_frames: int = 0
    duplicate_frames: int = 0
    #: cycles that waited for the log sink (it fell behind) and how long in all [s]
    log_sink_waits: int = 0
    log_sink_wait_s: float = 0.0
    first_sync_wall: float | None = None
    exit_reason: str = "completed"

    def to_dict(self) -> dict[str, Any]:
        """Return the counts for run.json."""
        return {"cycles": self.cycles, "skipped_slots": self.skipped,
                "deadline_misses": self.deadline_misses,
                "log_sink_waits": self.log_sink_waits, "log_sink_wait_s": self.log_sink_wait_s,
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
    :param drives: the motor-driver back-end (:func:`drivers.backends.backend_names`)
    :param sensors: the sensor set (:data:`drivers.sensors.SENSOR_SETS`; default: the
        back-end's)
    :param initial_pose: without sensors (``none``): the robot's pose at the start (x [m], y [m],
        theta [rad] of the axle midpoint in ``world``; default the trajectory's start), where
        the odometry-only EKF starts
    :param check_stop: raises KeyboardInterrupt once a stop was requested
        (:class:`drivers.cli.StopRequest`); called before every wait for frames
    :raises ConfigError: when the back-end refuses the description or the clock
    """

    def __init__(self, bus: FrameBus, log: LogWriter, description: RobotDescription,
                 trajectory: Trajectory, law: TrackingController, estimator: PoseEKF, *,
                 period_s: float, cycles: int, lockstep: bool,
                 safety: SafetyLimits | None = None, progress: Any = None,
                 drives: str = DEFAULT_DRIVES, sensors: str | None = None,
                 initial_pose: tuple[float, float, float] | None = None,
                 check_stop: Callable[[], None] = lambda: None) -> None:
        self.bus = bus
        self.check_stop = check_stop
        self._stopped = False  # safe_stop was called
        self.log = log
        self.description = description
        self.trajectory = trajectory
        self.law = law
        self.estimator = estimator
        self.period_s = period_s
        self.period_ns = round(period_s * 1e9)
        self.cycles = cycles
        self.lockstep = lockstep
        self.safety = safety or SafetyLimits()
        self.progress = progress
        self.drives = make_driver(drives, self.bus.send, description, lockstep=lockstep,
                                  events=self._drive_event, status=self._drive_status,
                                  period_s=period_s)
        #: the drives sample on SYNC (native); otherwise they stream on their own clock
        self.synchronous = self.drives.synchronous
        self.drive_ids = self.drives.accepted_ids
        #: the sensor set on the bus besides the drives (``--sensors``)
        self.sensors = sensors or self.drives.sensor_sets[0]
        if self.sensors not in self.drives.sensor_sets:
            raise ConfigError(f"--sensors {self.sensors} does not run with --drives {drives}")
        self.sensor_nodes = SENSOR_NODES if self.sensors == "native" else ()
        self.decoder = codec.FrameDecoder(own_frames(self.synchronous, self.sensors))
        self.clock = DeadlineClock(period_s)
        self.stats = RunStats()
        #: time the loop spends on logging per cycle (queueing the cycle's messages and
        #: serialising them in the slack), for run.json: a log cannot carry its own cost
        self.log_cost = DurationHistogram()
        #: the same in CPU time of the loop's thread (without the time it was preempted), on
        #: every LOG_CPU_EVERY-th cycle; it includes about one read of the CPU clock
        self.log_cpu = DurationHistogram()
        self.heartbeats: dict[int, tuple[float, int, int]] = {}
        self.pending: dict[int, CycleSensors] = {}
        self.fix_parts: dict[int, dict[str, Any]] = {}
        self.fixes: list[PoseFix] = []
        if self.sensors == "none":  # odometry only: the EKF starts at the known initial pose
            x0, y0, th0 = initial_pose or trajectory.start_pose()
            self.fixes.append(PoseFix(x=x0, y=y0, theta=th0, quality=1, sample_seq=0))
        #: asynchronous drives: an encoder sample older than this misses its cycle [s]
        self.stale_sample_s = 2.0 * self.drives.sample_period_s + period_s
        self.seq = 0
        self.running = False
        self.estop_seen = False
        self._last_enc_seq = 0
        #: cycles in a row without both encoder frames (synchronous drives)
        self._silent_cycles = 0
        #: synchronous drives: the last sample of each wheel (see HOLD_S)
        self._held: tuple[WheelSample | None, WheelSample | None] = (None, None)
        self._hold_cycles = max(1, round(HOLD_S / period_s))
        self._last_cmd = (0.0, 0.0)
        #: the cycle that missed its deadline worst in the last RECENT_MISS_S: (seq, the
        #: slots skipped after it)
        self._worst_miss: tuple[int, int] | None = None
        #: the law's diagnostic names, in the order of /control/internal's rows
        self._diagnostic_names: tuple[str, ...] = ()
        ch = log.channel
        row = log.row_channel
        # the per-cycle topics are rows: their values in this order (see _log_cycle)
        self._ch = {
            "cycle": row("/control/cycle", (
                "seq", "t", "period_us", "lateness_us", "compute_us", "sensor_wait_us",
                "latency_us", "deadline_miss", "skipped", "tau1_cmd", "tau2_cmd")),
            "reference": row("/control/reference", (
                "seq", "t", "x1r", "y1r", "x2r", "y2r", "x3r", "y3r", "theta_r", "phi1_r",
                "phi2_r", "phi1_c", "theta_c", "x_mr", "y_mr")),
            "command": row("/control/command", (
                "seq", "t", "tau1_cmd", "tau2_cmd", "tau1_sent", "tau2_sent", "saturated"),
                constants={"controller": self.law.name}),
            "state": row("/estimator/state", (
                "seq", "t", "x", "y", "theta", "P", "v", "omega", "gyro_bias", "valid",
                "predict_only")),
            # messages; "internal_row", its row, is registered from the first diagnostics
            "internal": ch("/control/internal"),
            # one topic, a row layout for each sensor's dimension
            "innovation": row("/estimator/innovation", (
                "seq", "t", "innovation[1]", "S[1]", "nis", "accepted"),
                constants={"sensor": "gyro"}),
            "pose_innovation": row("/estimator/innovation", (
                "seq", "t", "innovation[3]", "S[9]", "nis", "accepted"),
                constants={"sensor": "pose"}),
            "heartbeat": ch("/bus/heartbeat"), "reject": ch("/bus/rejections"),
            "scene": ch("/scene/reference_path", "foxglove.SceneUpdate"),
        }
        # the Foxglove poses of every FOXGLOVE_EVERY-th cycle, made by the log sink from the
        # cycle's rows (nothing to pack in the loop)
        pose = self.log.pose_channel
        pose("/pose/estimate", self._ch["state"], constants={"frame_id": "world"},
             every=FOXGLOVE_EVERY, only_if="valid")
        pose("/tf", self._ch["state"], schema_name="foxglove.FrameTransform",
             constants={"parent_frame_id": "world", "child_frame_id": "base_link"},
             every=FOXGLOVE_EVERY, only_if="valid")
        pose("/pose/reference", self._ch["reference"], ("x_mr", "y_mr", "theta_r"),
             constants={"frame_id": "world"}, every=FOXGLOVE_EVERY)
        #: a cycle's rows go in one call: the row group of each (with internals, with the gyro
        #: update, the number of innovations) that occurred
        self._cycle_rows: dict[tuple[bool, bool, int], int] = {}

    # -- time --------------------------------------------------------------------------

    def log_time_ns(self, seq: int | None = None) -> int:
        """Log time: ``seq * period`` in lock-step (deterministic), wall clock otherwise."""
        if self.lockstep:
            return (self.seq if seq is None else seq) * self.period_ns
        return time.time_ns()

    # -- frames ------------------------------------------------------------------------

    def _ahead(self, k: int) -> tuple[Reference, can.Message | None]:
        """Cycle ``k``'s reference and SYNC frame (synchronous drives), made in the slack of
        the cycle before."""
        sync = self.drives.sync_frame(k)
        ref = self.trajectory.sample(k * self.period_s)
        self.law.prepare(ref)
        return ref, sync

    def _receive(self, timeout: float) -> None:
        """Handle the frames that arrive within ``timeout`` [s], at most
        :data:`~drivers.cli.STOP_POLL_S`, after ``check_stop``: every wait for frames passes
        here."""
        self.check_stop()
        for msg in self.bus.recv_all(min(timeout, STOP_POLL_S)):
            self._handle(msg)

    def _handle(self, msg: can.Message) -> None:
        if msg.arbitration_id in self.drive_ids:
            if not self.drives.handle(msg):
                assert self.drives.last_rejection is not None
                self._log_rejection(*self.drives.last_rejection)
            return
        decoded = self.decoder.decode(msg)
        if decoded is None:
            assert self.decoder.last_rejection is not None
            self._log_rejection(*self.decoder.last_rejection)
            return
        frame, v = decoded
        name = frame.name
        if name.startswith("HEARTBEAT_"):
            self._drive_status(frame.frame_id - protocol.HEARTBEAT_BASE_ID, int(v["state"]),
                               int(v["error"]))
            return
        if name == "ESTOP":
            self.estop_seen = True
            return
        seq = codec.unwrap_seq(self.seq, int(v["seq"]))
        if name.startswith("POSE_FIX"):
            self._collect_fix(name, seq, v)
            return
        if seq != self.seq:
            self.stats.stale_frames += 1  # a frame of another cycle: stale or out of order
            return
        sensors = self.pending.setdefault(seq, CycleSensors())
        if sensors.gyro is not None:  # the IMU frame: the only per-cycle one left here
            self.stats.duplicate_frames += 1
        sensors.gyro = (float(v["yaw_rate"]), int(v["status"]))

    def _log_rejection(self, reason: str, frame_id: int, text: str) -> None:
        count = self.decoder.rejected[reason] + self.drives.rejected[reason]
        self.log.write(self._ch["reject"], self.log_time_ns(), {
            "t": self.seq * self.period_s, "reason": reason, "frame_id": frame_id,
            "text": text, "count": count})

    def _drive_status(self, node: int, state: int, error: int) -> None:
        """A heartbeat of ``node`` (a drive, via the driver, or a native sensor node)."""
        previous = self.heartbeats.get(node)
        self.heartbeats[node] = (time.perf_counter(), state, error)
        if self.running and (previous is None or previous[1:] != (state, error)):
            self._log_heartbeat(node, state, error)

    def _drive_event(self, level: str, name: str, text: str) -> None:
        self.log.event(self.log_time_ns(), level, name, text)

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
        """Wait for the drives' (and sensors') heartbeats, then arm the drives.

        :raises WatchdogError: when the plant does not answer within the handshake timeout
        :raises DriverFaultError: when the drives do not confirm the arm in time
        """
        deadline = time.perf_counter() + self.safety.handshake_timeout_s
        while not (self.drives.present()
                   and all(node in self.heartbeats for node in self.sensor_nodes)):
            if time.perf_counter() > deadline:
                missing = self.drives.missing() + [NodeId(n).name.lower()
                                                   for n in self.sensor_nodes
                                                   if n not in self.heartbeats]
                timeout = f"{self.safety.handshake_timeout_s:g} s"
                if self.synchronous:
                    raise WatchdogError(
                        f"no heartbeat from the plant ({', '.join(missing)}) within {timeout}: "
                        "is wmr-plant running on the same bus (same -i/-c/--bus-kwargs)?")
                raise WatchdogError(
                    f"no heartbeat from the plant's {self.drives.name} drives "
                    f"({', '.join(missing)}) within {timeout}: are they powered and on this "
                    f"bus at its bitrate, or is wmr-plant --drives {self.drives.name} running "
                    "on the same bus?")
            self._receive(0.05)
        self.drives.arm(self._receive, self.safety.arm_timeout_s)
        self.log.event(self.log_time_ns(0), "INFO", "armed", "drives armed")

    @property
    def armed(self) -> bool:
        """Whether the drives are armed."""
        return self.drives.armed

    def safe_stop(self, reason: str, *, estop: EstopReason | None = None) -> None:
        """Command zero torque, optionally E-stop, and disarm. Safe to call twice; the first
        call's ``reason`` is the run's exit reason, also when the drives were never armed."""
        if not self._stopped:
            self._stopped = True
            self.stats.exit_reason = reason
        if not self.drives.disarm(estop=estop):
            return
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
        hb_every = max(1, round(HEARTBEAT_S / self.period_s))
        next_heartbeat = 0
        ref, sync = self._ahead(0)
        receive_now = functools.partial(self._receive, 0.0)
        while k < self.cycles:
            self.seq = k
            self.drives.begin_cycle(k)
            if not self.lockstep:
                # before the sleep and after it, not after the SYNC: the echoes of the last
                # torque frames, the previous cycle's late frames (counted stale) and the
                # plant's frames sent after the torques (pose fixes, heartbeats) are read off
                # the SYNC-to-torque path
                self._receive(0.0)
            deadline = self.clock.deadline(k)
            wake = (time.perf_counter() if self.lockstep
                    else self.clock.wait_until(deadline, receive_now))
            t_sync = time.perf_counter()
            if sync is not None:
                self.drives.send_sync(k, sync)
            if self.stats.first_sync_wall is None:
                self.stats.first_sync_wall = time.time()
            if self.synchronous:
                sensors, t_sensors = self._await_sensors(k, t_sync)
                wheels = self.drives.wheel_samples()
                angles = self._wheel_angles(wheels)
                sensor_wait = t_sensors - t_sync
                est = self.estimator.step(k, angles, self._gyro(sensors))
                law_wheels, law_angles = self._bridged(k, wheels, angles)
            else:
                sensors = CycleSensors()
                wheels, angles, sensor_wait = self._latest_wheels()
                t_sensors = time.perf_counter()
                est = self.estimator.step(k, angles, None, self.fixes)
                self.fixes = []
                law_wheels, law_angles = wheels, angles
            t = k * self.period_s
            cmd = self._command(law_wheels, law_angles, est, ref)
            sent = self.drives.command(cmd.tau1, cmd.tau2)
            t_done = time.perf_counter()
            if k >= next_heartbeat:  # after the torques, off their path
                heartbeat = self.drives.host_heartbeat(self.armed, (k // hb_every) & 0xFF)
                if heartbeat is not None:
                    self.bus.send(heartbeat)
                next_heartbeat = k - k % hb_every + hb_every
            if self.fixes or self.estimator.catching_up:
                # delayed pose fixes: absorbed after the torques are out, the re-propagation
                # spread over the next cycles in real time (lock-step: all of it now)
                post = self.estimator.apply_fixes(
                    self.fixes, None if self.lockstep else FIX_BUDGET_S)
                self.fixes = []
                est = dataclasses.replace(post, innovations=est.innovations + post.innovations)
            # the CPU clock is a system call (1.5-3 us): read on every LOG_CPU_EVERY-th cycle,
            # outside the wall time
            sample_cpu = k % LOG_CPU_EVERY == 0
            log_s = log_cpu_s = headroom = 0.0
            if self.log.backlog > MAX_LOG_BACKLOG:
                # the log sink cannot keep up (both CPUs busy): the loop waits for it here,
                # before the next slot is chosen, as losing slots (skipped and counted) beats
                # losing log data or keeping it in memory without bound; it then resumes a
                # period or more ahead, so that the rest of this cycle cannot make it late
                cpu_log = time.thread_time() if sample_cpu else 0.0
                t_log = time.perf_counter()
                self.log.service(BACKLOG_WAIT_S, wait=True)
                log_s = time.perf_counter() - t_log
                log_cpu_s = time.thread_time() - cpu_log if sample_cpu else 0.0
                headroom = self.period_s
                self.stats.log_sink_waits += 1
                self.stats.log_sink_wait_s += log_s
            nxt = (k + 1 if self.lockstep
                   else self.clock.next_slot(k, time.perf_counter() + headroom))
            missed = nxt - (k + 1)
            self.stats.cycles += 1
            self.stats.skipped += missed
            if missed:
                self.stats.deadline_misses += 1
                worst = self._worst_miss
                if (worst is None or missed >= worst[1]
                        or (k - worst[0]) * self.period_s > RECENT_MISS_S):
                    self._worst_miss = (k, missed)
            cpu_log = time.thread_time() if sample_cpu else 0.0
            t_log = time.perf_counter()
            self._log_cycle(k, t, ref, est, cmd, sent, wake - deadline,
                            (wake - prev_wake) if prev_wake is not None else self.period_s,
                            sensor_wait, t_done - t_sensors, t_done - t_sync, missed)
            log_s += time.perf_counter() - t_log
            log_cpu_s += time.thread_time() - cpu_log if sample_cpu else 0.0
            prev_wake = wake
            self.pending.pop(k, None)
            self._check_safety(k, wheels, sensor_wait)
            if self.progress is not None and t_done >= next_progress:
                err = math.hypot(est.x - ref.x_m, est.y - ref.y_m) if est.valid else float("nan")
                self.progress(t, self.cycles * self.period_s, err, self.stats.deadline_misses)
                next_progress = t_done + 0.5
            # slack: the next cycle's reference and SYNC frame (off its SYNC-to-torque
            # path), logging and housekeeping, never past the next deadline's spin window
            ref, sync = self._ahead(nxt)
            budget = (self.clock.deadline(nxt) - self.clock.spin_s - 100e-6
                      - time.perf_counter())
            if self.lockstep:
                budget = 0.01
            if budget > 0.0:
                cpu_log = time.thread_time() if sample_cpu else 0.0
                t_log = time.perf_counter()
                self.log.service(budget)
                log_s += time.perf_counter() - t_log
                if sample_cpu:
                    log_cpu_s += time.thread_time() - cpu_log
                if gc_disabled and time.perf_counter() < self.clock.deadline(nxt) - 5e-4:
                    gc.collect(0)
            self.log_cost.add(log_s)
            if sample_cpu:
                self.log_cpu.add(log_cpu_s)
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
        gyro = self.sensors == "native"
        while not (self.drives.samples_complete() and (sensors.gyro is not None or not gyro)):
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

    def _latest_wheels(self) -> tuple[tuple[WheelSample | None, WheelSample | None],
                                      tuple[float, float] | None, float]:
        """Asynchronous drives: drain the bus; return the latest samples, their angles
        extrapolated to now (angle + rate × age) [rad], and the older sample's age [s]."""
        self._receive(0.0)
        now = time.time()
        wheels = self.drives.wheel_samples()
        left, right = wheels
        if left is None or right is None:
            return wheels, None, math.inf
        age_l, age_r = left.age_s(now), right.age_s(now)
        angles = (left.angle_after(age_l), right.angle_after(age_r))
        return wheels, angles, max(age_l, age_r)

    def _bridged(self, k: int, wheels: tuple[WheelSample | None, WheelSample | None],
                 angles: tuple[float, float] | None
                 ) -> tuple[tuple[WheelSample | None, WheelSample | None],
                            tuple[float, float] | None]:
        """Synchronous drives: the samples and angles [rad] the law acts on in cycle ``k``.

        A wheel whose sample is missing gets its last one, dead-reckoned to cycle ``k``
        (angle + rate × gap), for up to :data:`HOLD_S`; the EKF bridges the same gap.
        """
        if angles is not None:
            self._held = wheels
            return wheels, angles
        left, right = wheels
        self._held = (left if left is not None else self._held[0],
                      right if right is not None else self._held[1])
        left, right = self._reckoned(k, self._held[0]), self._reckoned(k, self._held[1])
        if left is None or right is None:
            return (left, right), None
        return (left, right), (left.angle_rad, right.angle_rad)

    def _reckoned(self, k: int, last: WheelSample | None) -> WheelSample | None:
        """``last`` dead-reckoned to cycle ``k``; None when missing or older than HOLD_S."""
        if last is None or last.seq is None or last.seq == k:
            return last
        if k - last.seq > self._hold_cycles:
            return None
        return WheelSample(last.angle_after((k - last.seq) * self.period_s), last.rate_rad_s,
                           last.stamp_s, last.seq)

    @staticmethod
    def _wheel_angles(wheels: tuple[WheelSample | None, WheelSample | None]
                      ) -> tuple[float, float] | None:
        if wheels[0] is None or wheels[1] is None:
            return None
        return (wheels[0].angle_rad, wheels[1].angle_rad)

    @staticmethod
    def _gyro(sensors: CycleSensors) -> float | None:
        if sensors.gyro is None or sensors.gyro[1] & 1:  # missing or saturated
            return None
        return sensors.gyro[0]

    def _command(self, wheels: tuple[WheelSample | None, WheelSample | None],
                 angles: tuple[float, float] | None, est: Estimate, ref: Reference) -> Command:
        left, right = wheels
        if not est.valid or angles is None or left is None or right is None:
            # no pose yet, or a wheel silent for longer than HOLD_S: zero torque (the missing
            # cycles are counted, the sensor watchdog ends a long silence)
            self._last_cmd = (0.0, 0.0)
            return Command(tau1=0.0, tau2=0.0, saturated=False, phi1_c=ref.phi1_r,
                           theta_c=ref.theta, diagnostics={})
        meas = Measurement(t=ref.t, phi1=angles[0], phi2=angles[1],
                           phi1_dot=left.rate_rad_s, phi2_dot=right.rate_rad_s,
                           x=est.x, y=est.y, theta=est.theta, theta_dot=est.omega)
        cmd = self.law.update(meas, ref)
        self._last_cmd = (cmd.tau1, cmd.tau2)
        return cmd

    def _check_safety(self, k: int, wheels: tuple[WheelSample | None, WheelSample | None],
                      sample_age_s: float) -> None:
        limit = max(self.safety.sensor_timeout_s, 3 * self.period_s)
        if self.synchronous:
            if wheels[0] is None or wheels[1] is None:
                self.stats.missing_sensor_cycles += 1
                self._silent_cycles += 1
                silent_s = (k - self._last_enc_seq) * self.period_s
                if silent_s >= limit and self._silent_cycles >= WATCHDOG_MIN_CYCLES:
                    self.safe_stop("sensor watchdog", estop=EstopReason.SENSOR_WATCHDOG)
                    raise WatchdogError(f"sensor watchdog: no encoder frames for {silent_s:.3f}"
                                        f" s (cycles {self._last_enc_seq + 1}..{k})")
            else:
                self._last_enc_seq = k
                self._silent_cycles = 0
        elif sample_age_s > self.stale_sample_s:
            self.stats.missing_sensor_cycles += 1
            if sample_age_s >= limit:
                self.safe_stop("sensor watchdog", estop=EstopReason.SENSOR_WATCHDOG)
                silent = [WHEELS[i] for i, w in enumerate(wheels)
                          if w is None or w.age_s(time.time()) >= limit]
                raise WatchdogError(f"sensor watchdog: the {' and '.join(silent) or 'older'} "
                                    f"encoder estimate is {sample_age_s:.3f} s old at cycle "
                                    f"{k} (limit {limit:g} s)")
        if self.estop_seen:
            self.safe_stop("E-stop received on the bus")
            raise DriverFaultError(f"E-stop frame received on the bus at cycle {k}")
        fault = self.drives.fault(time.perf_counter(), self.safety.heartbeat_timeout_s)
        if fault is not None:
            self.safe_stop(fault.reason, estop=fault.estop)
            raise type(fault.error)(f"{fault.error}{self._recent_stall(k)}")

    def _recent_stall(self, k: int) -> str:
        """The loop's worst deadline miss within :data:`RECENT_MISS_S` before cycle ``k``,
        as a clause for a drive's fault: a drive's command watchdog expires when the loop
        stalls (on a virtual machine, often because the host stole the CPU)."""
        if self._worst_miss is None:
            return ""
        seq, missed = self._worst_miss
        if (k - seq) * self.period_s > RECENT_MISS_S:
            return ""
        return (f"; the loop fell {missed * self.period_s * 1e3:.0f} ms behind at cycle {seq} "
                f"({missed} slot{'s' if missed != 1 else ''} skipped; the run's summary "
                "shows the host's stolen CPU)")

    def stats_dict(self) -> dict[str, Any]:
        """The loop's and the drives' counts, for run.json."""
        counts = self.stats.to_dict()
        counts["stale_frames"] += self.drives.stale_frames
        counts["duplicate_frames"] += self.drives.duplicate_frames
        counts["drives"] = self.drives.stats()
        counts["log_cost_us"] = self.log_cost.to_dict()
        counts["log_cpu_us"] = self.log_cpu.to_dict()
        return counts

    # -- logging -------------------------------------------------------------------------

    def _log_cycle(self, k: int, t: float, ref: Reference, est: Estimate, cmd: Command,
                   sent: tuple[float, float], lateness: float, period: float,
                   sensor_wait: float, compute: float, latency: float, missed: int) -> None:
        ns = self.log_time_ns(k)
        write = self.log.write
        ch = self._ch
        if self.lockstep:  # no wall clock in a lock-step log: it must be reproducible
            period = lateness = compute = sensor_wait = latency = 0.0
        # a list: the rows' values are appended in place, not copied into a new tuple each
        values: list[Any] = [
            # /control/cycle
            k, t, period * 1e6, lateness * 1e6, compute * 1e6, sensor_wait * 1e6,
            latency * 1e6, missed > 0, missed, cmd.tau1, cmd.tau2,
            # /control/reference
            k, t, ref.x1r, ref.y1r, ref.x2r, ref.y2r, ref.x3r, ref.y3r, ref.theta, ref.phi1_r,
            ref.phi2_r, cmd.phi1_c, cmd.theta_c, ref.x_m, ref.y_m,
            # /estimator/state
            k, t, est.x, est.y, est.theta, *est.P, est.v, est.omega, est.gyro_bias, est.valid,
            est.predict_only,
            # /control/command
            k, t, cmd.tau1, cmd.tau2, sent[0], sent[1], cmd.saturated]
        diagnostics = cmd.diagnostics
        internal = False
        if diagnostics:
            if not self._diagnostic_names:  # the first: the law's names make the row
                self._diagnostic_names = tuple(diagnostics)
                ch["internal_row"] = self.log.row_channel("/control/internal", ("seq", "t", *(
                    f"diagnostics.{name}" for name in self._diagnostic_names)))
            internal = tuple(diagnostics) == self._diagnostic_names
            if internal:
                values += (k, t, *diagnostics.values())
            else:  # a law whose names change from cycle to cycle: as messages
                write(ch["internal"], ns, {"seq": k, "t": t, "diagnostics": diagnostics})
        # the cycle's gyro update comes first, if there is one; then the pose fixes applied
        # (Estimate.innovations)
        innovations = est.innovations
        gyro = bool(innovations) and innovations[0].sensor == "gyro"
        for inn in innovations:
            values += (k, t, *inn.innovation, *inn.S, inn.nis, inn.accepted)
        key = (internal, gyro, len(innovations))
        group = self._cycle_rows.get(key)
        if group is None:
            names = ["cycle", "reference", "state", "command"]
            names += ["internal_row"] if internal else []
            names += ["innovation"] if gyro else []
            names += ["pose_innovation"] * (len(innovations) - gyro)
            group = self._cycle_rows[key] = self.log.row_group([ch[name] for name in names])
        self.log.write_rows(group, ns, values)

    def _log_reference_path(self) -> None:
        total = self.cycles * self.period_s
        n = max(2, min(2000, int(total / 0.05)))
        points = []
        for i in range(n):
            ref = self.trajectory.sample(total * i / (n - 1))
            points.append((ref.x_m, ref.y_m))
        self.log.write(self._ch["scene"], self.log_time_ns(0), line_strip_scene(
            self.log_time_ns(0), points))
