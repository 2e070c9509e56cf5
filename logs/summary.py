"""Run summaries: tracking, timing, estimator, bus and fault figures from a run folder's logs.

Tracking error is that of the axle midpoint: the truth's midpoint of the wheel contact points
(x1, y1), (x2, y2) (``/plant/truth``, plant.mcap) against the reference midpoint
(x_mr, y_mr) (``/control/reference``, controller.mcap), joined on ``seq`` (on log time,
interpolating the truth, for asynchronous drives such as ODrives); heading error is
θ − θr wrapped to [−π, π). A run on real drives has no plant.mcap: its tracking error is
that of the EKF's estimate (``/estimator/state``), and the estimator has no truth to be
checked against (``tracking.pose`` says which). Figures after ``window_start_s`` are the
steady state. Timing comes from ``/control/cycle``, the host's busy and stolen CPU time over
the loop and the loop's waits for its log sink from ``run.json`` (``controller_stats``:
``host_cpu``, ``log_sink_waits``, ``log_sink_wait_s``); the estimator is the EKF
posterior (``/estimator/state``) against the truth, and its gate from
``/estimator/innovation``. Faults are the WARNING-or-worse events of both ``/events``
channels and the rejected frames of both ``/bus/rejections`` channels.

:class:`RunLogs` reads each topic once and keeps it, so that the summary and the report share
it; the summary reads all it needs from a file in one pass (:data:`SUMMARY_TOPICS`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from drivers import protocol
from drivers.backends import DEFAULT as DEFAULT_DRIVES
from drivers.backends import driver_class
from drivers.bustime import max_stuff_bits, unstuffed_stuffable_bits
from drivers.errors import ConfigError
from drivers.robot import RobotDescription
from drivers.sensors import sensor_frame_rates
from logs.reader import (
    LOG_TIME_COLUMN,
    LogFileError,
    Progress,
    empty_topic_table,
    read_topic_tables,
)
from logs.schemas import LogLevel

#: error band for the settling time [m]
SETTLE_BAND_M = 0.05
#: log files of a run folder, by process
LOG_FILES = {"plant": "plant.mcap", "controller": "controller.mcap"}
#: the topics :func:`summarize_run` reads, by process
SUMMARY_TOPICS = {
    "controller": ("/control/reference", "/control/cycle", "/estimator/state",
                   "/estimator/innovation", "/events", "/bus/rejections"),
    "plant": ("/plant/truth", "/events", "/bus/rejections"),
}
#: probability mass of the consistency bands of NEES and NIS [-]
CONSISTENCY_LEVEL = 0.95

Table = dict[str, np.ndarray]


def frame_bits(dlc: int) -> int:
    """Worst-case bits on the wire of a classic CAN frame with an 11-bit ID, intermission
    included (:mod:`drivers.bustime`: 13 bits after the stuffed region, and the most stuff
    bits that region can need). A run with ``--bus-timing`` reports the load its frames'
    real bits made instead (:func:`bus_figures`)."""
    stuffable = unstuffed_stuffable_bits(dlc)
    return stuffable + 13 + max_stuff_bits(stuffable)


def estimate_bus_load(frames_per_s: Mapping[str, float], bitrate: float,
                      lengths: Mapping[str, int] | None = None) -> float:
    """Return the bus load (0..1) of ``frames_per_s`` (frame name → rate [1/s]) at ``bitrate``.

    ``lengths`` gives each frame's data length [bytes]; default: the native protocol's.
    """
    def length(name: str) -> int:
        return lengths[name] if lengths is not None else protocol.FRAME_BY_NAME[name].length

    return sum(rate * frame_bits(length(name)) for name, rate in frames_per_s.items()) / bitrate


class RunLogs:
    """The logs of one run folder, each topic read on first use and then kept.

    Parameters
    ----------
    folder : path-like
        A run folder written by ``wmr-hil run`` (``plant.mcap``, ``controller.mcap``,
        ``run.json``).

    Raises
    ------
    ConfigError
        If ``folder`` does not exist, is not a directory or holds neither log file.
    LogFileError
        If ``run.json`` exists but is not a JSON object.
    """

    def __init__(self, folder: str | Path, progress: Progress | None = None) -> None:
        self.folder = Path(folder)
        #: told a log's file name and the share of it read (0..1) while it is read
        self.progress = progress
        if not self.folder.exists():
            raise ConfigError(f'Run folder "{folder}" does not exist')
        if not self.folder.is_dir():
            raise ConfigError(f'Expected a run folder, but "{folder}" is not a directory')
        if not any((self.folder / name).exists() for name in LOG_FILES.values()):
            raise ConfigError(f'Expected a run folder with {" and ".join(LOG_FILES.values())}'
                              f', but "{folder}" has neither')
        #: the run's ``run.json`` ({} when it is missing, as after a crash)
        self.run_json: dict[str, Any] = _read_run_json(self.folder / "run.json")
        self._tables: dict[tuple[str, str], Table] = {}

    @property
    def name(self) -> str:
        """The run folder's name."""
        return self.folder.resolve().name

    def path(self, process: str) -> Path:
        """Path of ``process``'s log (``"plant"`` or ``"controller"``)."""
        return self.folder / LOG_FILES[process]

    def has_log(self, process: str) -> bool:
        """Whether the run has ``process``'s log (``"plant"`` or ``"controller"``)."""
        return self.path(process).exists()

    @property
    def has_truth(self) -> bool:
        """Whether the run has the plant emulator's log (not a run on real drives)."""
        return self.has_log("plant")

    def table(self, process: str, topic: str) -> Table:
        """``topic`` of ``process``'s log as columns (:func:`logs.reader.read_topic_table`);
        without plant.mcap, the plant's topics have no rows.

        :raises LogFileError: for a missing controller.mcap, or an unreadable log
        """
        self.prefetch(process, [topic])
        return self._tables[(process, topic)]

    def prefetch(self, process: str, topics: Iterable[str]) -> None:
        """Read those of ``topics`` not read yet, in one pass over ``process``'s log.

        :raises LogFileError: as :meth:`table`
        """
        missing = [topic for topic in dict.fromkeys(topics)
                   if (process, topic) not in self._tables]
        if not missing:
            return
        if process == "plant" and not self.has_truth:
            tables = {topic: empty_topic_table(topic) for topic in missing}
        else:
            tables = read_topic_tables(self.path(process), missing, self.progress)
        self._tables.update({(process, topic): table for topic, table in tables.items()})

    @property
    def lockstep(self) -> bool:
        """Whether the run used the lock-step clock (timing fields are then zero)."""
        return bool(self.run_json.get("controller", {}).get("lockstep", False))

    def drive_report(self, rate_hz: float | None = None) -> dict[str, Any]:
        """What the run's drive back-end reported in run.json (``controller.drive_report``:
        ``synchronous``, ``frame_rates``, ``frame_lengths``, ...). For a run folder written
        before back-ends reported themselves, the registered back-end's report of the default
        robot at ``rate_hz`` [Hz] (default: run.json's rate), as
        :meth:`drivers.motor.MotorDriver.report` makes it."""
        controller = self.run_json.get("controller", {})
        report = controller.get("drive_report")
        if isinstance(report, dict):
            return report
        return _registry_report(str(controller.get("drives", DEFAULT_DRIVES)),
                                rate_hz or float(controller.get("rate_hz", 1000.0)))

    def sensor_report(self, rate_hz: float | None = None) -> dict[str, Any]:
        """The run's sensor set as run.json reports it (``controller.sensor_report``); for
        older run folders, the native sensors with synchronous drives, none otherwise (the
        rule before ``--sensors`` existed), at ``rate_hz`` as :meth:`drive_report`."""
        controller = self.run_json.get("controller", {})
        report = controller.get("sensor_report")
        if isinstance(report, dict):
            return report
        sensors = "native" if self.synchronous else "none"
        rates, lengths = sensor_frame_rates(sensors, RobotDescription(),
                                            rate_hz or float(controller.get("rate_hz", 1000.0)))
        return {"name": sensors, "frame_rates": rates, "frame_lengths": lengths}

    @property
    def synchronous(self) -> bool:
        """Whether the drives sampled on SYNC: the two logs then join on ``seq``;
        asynchronous drives join on log time, one clock in both files."""
        return bool(self.drive_report().get("synchronous", True))

    def frame_rates(self, rate_hz: float) -> tuple[dict[str, float], dict[str, int]]:
        """Frame rates [1/s] of this run's traffic (drives and sensors) and their data
        lengths [bytes], as the back-end and the sensor set reported them (older run
        folders: at ``rate_hz`` [Hz])."""
        drives, sensors = self.drive_report(rate_hz), self.sensor_report(rate_hz)
        rates = {**drives.get("frame_rates", {}), **sensors.get("frame_rates", {})}
        lengths = {**drives.get("frame_lengths", {}), **sensors.get("frame_lengths", {})}
        return rates, lengths

    @property
    def torque_limit_Nm(self) -> float | None:
        """The controller's torque limit per wheel [N m], from ``run.json`` (None if absent)."""
        drives = self.run_json.get("controller", {}).get("description", {}).get("drives", {})
        limit = drives.get("torque_limit_Nm")
        return None if limit is None else float(limit)


def _registry_report(name: str, rate_hz: float) -> dict[str, Any]:
    """The report of back-end ``name`` for the default robot; a synchronous one without
    frames when it is not registered or does not import here."""
    try:
        return driver_class(name).report(RobotDescription(), rate_hz)
    except ConfigError:
        return {"name": name, "synchronous": True, "frame_rates": {}, "frame_lengths": {}}


def _read_run_json(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise LogFileError(f'Cannot read "{path}": {error}') from None
    if not isinstance(data, dict):
        raise LogFileError(f'Expected a JSON object in "{path}", but got {type(data).__name__}')
    return data


def _as_run(run: str | Path | RunLogs) -> RunLogs:
    return run if isinstance(run, RunLogs) else RunLogs(run)


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Wrap angles [rad] to [−π, π)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def _finite(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    return values[np.isfinite(values)]


def _percentile(values: np.ndarray, q: float) -> float | None:
    values = _finite(values)
    return float(np.percentile(values, q)) if values.size else None


def _rms(values: np.ndarray) -> float | None:
    values = _finite(values)
    return float(np.sqrt(np.mean(values**2))) if values.size else None


def _max(values: np.ndarray) -> float | None:
    values = _finite(values)
    return float(values.max()) if values.size else None


def _mean(values: np.ndarray) -> float | None:
    values = _finite(values)
    return float(values.mean()) if values.size else None


def settle_time(t: np.ndarray, error: np.ndarray, band: float = SETTLE_BAND_M) -> float | None:
    """Time from ``t[0]`` [s] after which ``error`` enters ``band`` and stays there.

    Returns None when the error is outside the band at the last sample (never settled) or
    there are no samples.
    """
    if not error.size or not error[-1] <= band:
        return None
    outside = np.nonzero(~(error <= band))[0]
    start = outside[-1] + 1 if outside.size else 0
    return float(t[start] - t[0])


def _truth_midpoint(run: RunLogs, other: Table) -> tuple[np.ndarray, Table]:
    """The true axle-midpoint pose at the rows of ``other`` (a controller topic).

    Returns the indices of the rows of ``other`` that have a truth, and ``x``, ``y`` [m],
    ``theta`` [rad] there: the truth interpolated linearly to the row's time. With native
    drives that is its control time ``t`` (``seq`` × period) on the plant's clock: a truth
    row is the state at ``t_plant``, which is later than its ``t`` when the plant answered
    its SYNC late (a run of SYNCs queued behind a stalled plant all get the state at the
    time it handled them). With asynchronous drives (no common ``seq``), the log time.
    """
    truth = run.table("plant", "/plant/truth")
    if not truth["t"].size:
        empty = np.empty(0)
        return np.empty(0, dtype=np.int64), {"x": empty, "y": empty, "theta": empty}
    xm = 0.5 * (truth["x1"] + truth["x2"])
    ym = 0.5 * (truth["y1"] + truth["y2"])
    if run.synchronous:
        # plant time starts at the first SYNC it answered, on time by definition
        offset = float(truth["t"][0] - truth["t_plant"][0]) if truth["t"].size else 0.0
        t_truth = truth["t_plant"].astype(float) + offset
        t_other = other["t"].astype(float)
    else:
        t_truth = truth["log_time_ns"].astype(float)
        t_other = other["log_time_ns"].astype(float)
    order = np.argsort(t_truth, kind="stable")
    t_truth = t_truth[order]
    inside = (t_other >= t_truth[0]) & (t_other <= t_truth[-1])
    i_other = np.flatnonzero(inside)
    at = t_other[i_other]
    theta = np.unwrap(truth["theta1"][order])
    return i_other, {"x": np.interp(at, t_truth, xm[order]),
                     "y": np.interp(at, t_truth, ym[order]),
                     "theta": np.interp(at, t_truth, theta)}


def _estimated_pose(run: RunLogs, other: Table) -> tuple[np.ndarray, Table]:
    """The EKF's pose at the rows of ``other`` (a per-cycle controller topic), joined on
    ``seq``: the indices of the rows of ``other`` with a valid estimate, and ``x``, ``y`` [m],
    ``theta`` [rad] there."""
    est = run.table("controller", "/estimator/state")
    valid = est["valid"].astype(bool)
    seqs = est["seq"][valid]
    i_other = np.flatnonzero(np.isin(other["seq"], seqs))
    at = np.searchsorted(seqs, other["seq"][i_other])
    return i_other, {name: est[name][valid][at] for name in ("x", "y", "theta")}


def tracking_errors(run: str | Path | RunLogs) -> Table:
    """Tracking errors per joined cycle, of the truth (of the estimate without plant.mcap).

    Returns
    -------
    dict of str to numpy.ndarray, each shape (n,)
        ``seq``; ``t`` [s]; the truth's (estimate's) axle midpoint ``x``, ``y`` [m] and
        heading ``theta`` [rad]; the reference's ``x_r``, ``y_r`` [m], ``theta_r`` [rad];
        ``position_m`` (distance of the midpoints) and ``heading_rad`` (θ − θr, wrapped).
    """
    run = _as_run(run)
    ref = run.table("controller", "/control/reference")
    i_ref, pose = (_truth_midpoint if run.has_truth else _estimated_pose)(run, ref)
    x, y, theta = pose["x"], pose["y"], pose["theta"]
    x_r, y_r, theta_r = ref["x_mr"][i_ref], ref["y_mr"][i_ref], ref["theta_r"][i_ref]
    return {"seq": ref["seq"][i_ref], "t": ref["t"][i_ref], "x": x, "y": y, "theta": theta,
            "x_r": x_r,
            "y_r": y_r, "theta_r": theta_r, "position_m": np.hypot(x - x_r, y - y_r),
            "heading_rad": wrap_angle(theta - theta_r)}


def estimator_errors(run: str | Path | RunLogs) -> Table:
    """EKF errors against the truth per joined cycle where the filter is initialised (no
    rows without plant.mcap).

    Returns
    -------
    dict of str to numpy.ndarray, each shape (n,)
        ``seq``, ``t`` [s], the estimate ``x``, ``y`` [m], ``theta`` [rad], the errors
        ``ex``, ``ey`` [m], ``etheta`` [rad] (estimate − truth, wrapped) and ``nees`` (pose
        NEES e' P⁻¹ e with e = (ex, ey, etheta); NaN where P is singular) [-].
    """
    run = _as_run(run)
    est = run.table("controller", "/estimator/state")
    i_est, pose = _truth_midpoint(run, est)
    valid = est["valid"][i_est].astype(bool)
    i_est = i_est[valid]
    ex = est["x"][i_est] - pose["x"][valid]
    ey = est["y"][i_est] - pose["y"][valid]
    etheta = wrap_angle(est["theta"][i_est] - pose["theta"][valid])
    errors = np.stack([ex, ey, etheta], axis=-1)
    covariances = np.asarray(est["P"], dtype=float).reshape(-1, 3, 3)[i_est]
    nees = np.full(ex.shape, np.nan)
    try:  # all at once (LAPACK's gesv on each matrix, as one at a time)
        if ex.size:
            solved = np.linalg.solve(covariances, errors[..., None])[..., 0]
            nees = (errors[:, None, :] @ solved[:, :, None])[:, 0, 0]
    except np.linalg.LinAlgError:  # a singular P: one at a time, NaN for those
        for k in range(ex.size):
            try:
                nees[k] = errors[k] @ np.linalg.solve(covariances[k], errors[k])
            except np.linalg.LinAlgError:
                continue
    return {"seq": est["seq"][i_est], "t": est["t"][i_est], "x": est["x"][i_est],
            "y": est["y"][i_est], "theta": est["theta"][i_est], "ex": ex, "ey": ey,
            "etheta": etheta, "nees": nees}


def innovations_by_sensor(run: str | Path | RunLogs) -> dict[str, Table]:
    """EKF updates per sensor: ``t`` [s], ``nis`` [-], ``accepted`` and ``dof`` (dim_z)."""
    run = _as_run(run)
    table = run.table("controller", "/estimator/innovation")
    result: dict[str, Table] = {}
    if not table["t"].size:
        return result
    dims = np.array([len(value) for value in table["innovation"]]) \
        if table["innovation"].ndim == 1 else np.full(table["t"].size,
                                                       table["innovation"].shape[1])
    for sensor in dict.fromkeys(table["sensor"].tolist()):
        rows = table["sensor"] == sensor
        result[str(sensor)] = {"t": table["t"][rows], "nis": table["nis"][rows],
                               "accepted": table["accepted"][rows].astype(bool),
                               "dof": dims[rows]}
    return result


def chi2_band(dof: int, level: float = CONSISTENCY_LEVEL) -> tuple[float, float]:
    """Two-sided ``level`` interval of a chi-square variable with ``dof`` degrees of freedom."""
    from scipy.stats import chi2

    tail = 0.5 * (1.0 - level)
    return float(chi2.ppf(tail, dof)), float(chi2.ppf(1.0 - tail, dof))


def _in_band(values: np.ndarray, dof: int) -> float | None:
    values = _finite(values)
    if not values.size:
        return None
    low, high = chi2_band(dof)
    return float(np.mean((values >= low) & (values <= high)))


def fault_events(run: str | Path | RunLogs) -> list[dict[str, Any]]:
    """WARNING-or-worse ``/events`` of both logs, in time order.

    Each item: ``process``, ``t`` [s, log time], ``level`` (name), ``name``, ``message``.
    """
    run = _as_run(run)
    events: list[dict[str, Any]] = []
    for process in LOG_FILES:
        if not run.has_log(process):
            continue
        table = run.table(process, "/events")
        for i in np.flatnonzero(table["level"] >= LogLevel.WARNING):
            events.append({"process": process, "t": int(table[LOG_TIME_COLUMN][i]) * 1e-9,
                           "level": LogLevel(int(table["level"][i])).name,
                           "name": str(table["name"][i]), "message": str(table["message"][i])})
    return sorted(events, key=lambda event: event["t"])


def rejected_frames(run: str | Path | RunLogs) -> dict[str, dict[str, int]]:
    """Rejected frames per process and reason (``/bus/rejections``, else ``run.json``)."""
    run = _as_run(run)
    result: dict[str, dict[str, int]] = {}
    for process in LOG_FILES:
        counts: dict[str, int] = {
            str(reason): int(count) for reason, count in
            run.run_json.get(f"{process}_stats", {}).get("rejected_frames", {}).items()}
        if run.has_log(process):
            table = run.table(process, "/bus/rejections")
            for reason, count in zip(table["reason"], table["count"], strict=True):
                counts[str(reason)] = max(counts.get(str(reason), 0), int(count))
        result[process] = counts
    return result


def summarize_run(folder: str | Path | RunLogs,
                  window_start_s: float | None = None) -> dict[str, Any]:
    """Return the summary of the run in ``folder`` (see ``wmr-logs summary --json``).

    Parameters
    ----------
    folder : path-like or RunLogs
        The run folder.
    window_start_s : float, optional
        Start of the steady-state window [s]; default a third of the run, at most 20 s.

    Raises
    ------
    ConfigError
        If ``folder`` is not a run folder, or has no controller.mcap.
    LogFileError
        For an unreadable log.
    """
    run = _as_run(folder)
    if not run.has_log("controller"):
        raise ConfigError(f'Expected {LOG_FILES["controller"]} in run folder "{run.folder}": '
                          "the summary needs the controller's log (the plant's alone has no "
                          "cycles)")
    for process, topics in SUMMARY_TOPICS.items():  # one pass over each file
        run.prefetch(process, topics)
    err = tracking_errors(run)
    t = err["t"]
    duration = float(t[-1] - t[0]) if t.size else 0.0
    if window_start_s is None:
        window_start_s = min(20.0, duration / 3.0)
    steady = t >= window_start_s
    rms_heading = _rms(err["heading_rad"][steady])
    tracking = {
        "rms_position_m": _rms(err["position_m"][steady]),
        "max_position_m": _max(err["position_m"][steady]),
        "rms_heading_deg": None if rms_heading is None else math.degrees(rms_heading),
        "settle_time_s": settle_time(t, err["position_m"]),
        "window_start_s": window_start_s,
        "cycles_joined": int(err["seq"].size),
        "pose": "truth" if run.has_truth else "estimate",
    }
    cycle = run.table("controller", "/control/cycle")
    lateness = cycle["lateness_us"]
    rate = float(run.run_json.get("controller", {}).get("rate_hz", 0.0)) or (
        1e6 / float(np.median(cycle["period_us"])) if cycle["period_us"].size else 1000.0)
    frames, lengths = run.frame_rates(rate)
    stats = run.run_json.get("controller_stats", {})
    host = stats.get("host_cpu") or {}
    timing = {
        "lockstep": run.lockstep,
        "cycles": int(cycle["seq"].size),
        "lateness_p50_us": _percentile(lateness, 50),
        "lateness_p99_us": _percentile(lateness, 99),
        "lateness_p999_us": _percentile(lateness, 99.9),
        "lateness_max_us": _max(lateness),
        "deadline_misses": int(np.sum(cycle["deadline_miss"])),
        "skipped_slots": int(np.sum(cycle["skipped"])),
        "latency_p50_us": _percentile(cycle["latency_us"], 50),
        "latency_p99_us": _percentile(cycle["latency_us"], 99),
        "compute_p99_us": _percentile(cycle["compute_us"], 99),
        "bus_load_500k": estimate_bus_load(frames, 500e3, lengths),
        "bus_load_1mbit": estimate_bus_load(frames, 1e6, lengths),
        "bus": (bus := bus_figures(stats)),
        "bus_load_measured": None if bus is None else bus["load"],
        "received_latency_p50_us": None if bus is None else bus["sync_to_torque_p50_us"],
        "received_latency_p99_us": None if bus is None else bus["sync_to_torque_p99_us"],
        "host_cpu_busy_share": host.get("busy_share"),
        "host_cpu_steal_share": host.get("steal_share"),
        "log_sink_waits": stats.get("log_sink_waits"),
        "log_sink_wait_s": stats.get("log_sink_wait_s"),
    }
    est = estimator_errors(run)
    rms_est_heading = _rms(est["etheta"])
    sensors: dict[str, dict[str, Any]] = {
        sensor: {"updates": int(rows["t"].size),
                 "rejected": int(np.sum(~rows["accepted"])),
                 "dof": int(rows["dof"][0]),
                 "nis_mean": _mean(rows["nis"][rows["accepted"]]),
                 "nis_in_band_95": _in_band(rows["nis"][rows["accepted"]],
                                            int(rows["dof"][0]))}
        for sensor, rows in innovations_by_sensor(run).items()
    }
    estimator = {
        "rms_position_m": _rms(np.hypot(est["ex"], est["ey"])),
        "rms_heading_deg": None if rms_est_heading is None else math.degrees(rms_est_heading),
        "nees_mean": _mean(est["nees"]),
        "nees_in_band_95": _in_band(est["nees"], 3),
        "rejected": sum(int(sensor["rejected"]) for sensor in sensors.values()),
        "sensors": sensors,
    }
    events = fault_events(run)
    faults = {
        "exit_reason": stats.get("exit_reason"),
        "events": events,
        "warnings": sum(event["level"] == "WARNING" for event in events),
        "errors": sum(event["level"] != "WARNING" for event in events),
        "rejected_frames": rejected_frames(run),
        "missing_sensor_cycles": stats.get("missing_sensor_cycles"),
    }
    return {"run": run.name, "tracking": tracking, "timing": timing, "estimator": estimator,
            "faults": faults, "launch_to_first_sync_s": stats.get("launch_to_first_sync_s")}


def bus_figures(controller_stats: Mapping[str, Any]) -> dict[str, Any] | None:
    """The modeled wire's figures of a ``--bus-timing`` run (None without the model), as the
    controller's model measured them (run.json ``controller_stats.bus_timing``,
    :meth:`drivers.timedbus.LockstepBusModel.stats`): the measured load, SYNC to torque
    received p50/p99 [us], each identifier's wait for the wire p50/p99 [us], the SYNC that
    waited longest and, with wire faults, their counts (``faults``)."""
    stats = controller_stats.get("bus_timing")
    if not isinstance(stats, Mapping):
        return None
    return {key: stats.get(key) for key in (
        "bitrate", "data_bitrate", "fd", "compute_s", "load", "frames",
        "sync_to_torque_p50_us", "sync_to_torque_p99_us", "sync_to_torque_max_us",
        "wait_us", "worst_sync_wait", "faults")}


def _bus_text(bus: Mapping[str, Any]) -> str:
    rate = f"{bus['bitrate'] / 1e3:g} kbit/s" + (
        "" if not bus["fd"] else f" FD (data {(bus['data_bitrate'] or bus['bitrate']) / 1e3:g}"
        " kbit/s)")
    worst = bus.get("worst_sync_wait")
    delayed = ("SYNC never waited" if not worst else
               f"SYNC delayed most {worst['wait_us']:.0f} us (cycle {worst['seq']}, behind "
               f"{worst['behind'] or 'a frame that won arbitration'})")
    waits = ", ".join(f"{i} {w['p50']:.0f}/{w['p99']:.0f}" for i, w in
                      (bus.get("wait_us") or {}).items() if w["p99"] and w["p99"] >= 0.5)
    return (f"measured {_fmt(bus['load'], 100, '.0f')} % of {rate} (modeled wire); SYNC to "
            f"torque received p50 {_fmt(bus['sync_to_torque_p50_us'], 1, '.0f')} / p99 "
            f"{_fmt(bus['sync_to_torque_p99_us'], 1, '.0f')} us; {delayed}; wait p50/p99 "
            f"[us]: {waits or 'none'}" + _wire_faults_text(bus.get("faults")))


def _wire_faults_text(faults: Any) -> str:
    """The wire faults' counts (``bus_timing.faults``), or nothing without them."""
    if not isinstance(faults, Mapping):
        return ""
    worst = faults.get("most_delayed")
    delayed = ("" if not worst else
               f", delayed most {worst['id']} {worst['wait_us']:.0f} us")
    return (f"; wire faults: {faults['error_frames']} error frames, "
            f"{faults['bus_off_episodes']} bus-off episodes, {faults['rogue_frames']} rogue "
            f"frames, lost {faults['lost_bus_off']} to bus-off and "
            f"{faults['lost_overwritten']} overwritten{delayed}")


def _fmt(value: Any, scale: float = 1.0, fmt: str = ".2f") -> str:
    return "n/a" if value is None else format(value * scale, fmt)


#: rows of :func:`key_figures`: (label, section, key, scale, format)
KEY_FIGURES: tuple[tuple[str, str, str, float, str], ...] = (
    ("tracking RMS position [mm]", "tracking", "rms_position_m", 1e3, ".2f"),
    ("tracking max position [mm]", "tracking", "max_position_m", 1e3, ".2f"),
    ("tracking RMS heading [deg]", "tracking", "rms_heading_deg", 1.0, ".3f"),
    ("settle time (5 cm) [s]", "tracking", "settle_time_s", 1.0, ".3f"),
    ("steady-state window from [s]", "tracking", "window_start_s", 1.0, ".2f"),
    ("cycles", "timing", "cycles", 1.0, "d"),
    ("lateness p50 [us]", "timing", "lateness_p50_us", 1.0, ".0f"),
    ("lateness p99 [us]", "timing", "lateness_p99_us", 1.0, ".0f"),
    ("lateness max [us]", "timing", "lateness_max_us", 1.0, ".0f"),
    ("SYNC-to-torque p99 [us]", "timing", "latency_p99_us", 1.0, ".0f"),
    ("deadline misses", "timing", "deadline_misses", 1.0, "d"),
    ("skipped slots", "timing", "skipped_slots", 1.0, "d"),
    ("waits for the log sink", "timing", "log_sink_waits", 1.0, "d"),
    ("bus load at 1 Mbit/s [%]", "timing", "bus_load_1mbit", 100.0, ".0f"),
    ("bus load measured, modeled wire [%]", "timing", "bus_load_measured", 100.0, ".0f"),
    ("SYNC-to-torque received p50 [us]", "timing", "received_latency_p50_us", 1.0, ".0f"),
    ("SYNC-to-torque received p99 [us]", "timing", "received_latency_p99_us", 1.0, ".0f"),
    ("host CPU busy [%]", "timing", "host_cpu_busy_share", 100.0, ".0f"),
    ("host CPU stolen by the hypervisor [%]", "timing", "host_cpu_steal_share", 100.0, ".1f"),
    ("estimator RMS position [mm]", "estimator", "rms_position_m", 1e3, ".2f"),
    ("estimator RMS heading [deg]", "estimator", "rms_heading_deg", 1.0, ".3f"),
    ("NEES mean (3 dof)", "estimator", "nees_mean", 1.0, ".2f"),
    ("NEES inside 95 % band [%]", "estimator", "nees_in_band_95", 100.0, ".0f"),
    ("updates gated out", "estimator", "rejected", 1.0, "d"),
    ("WARNING events", "faults", "warnings", 1.0, "d"),
    ("ERROR events", "faults", "errors", 1.0, "d"),
)


def key_figures(summary: Mapping[str, Any]) -> list[tuple[str, str]]:
    """Return ``(label, formatted value)`` rows of the summary's key figures.

    Lock-step runs show "lock-step" for the wall-clock timing figures, which are zero there.
    """
    wall_clock = {"lateness_p50_us", "lateness_p99_us", "lateness_max_us", "latency_p99_us"}
    rows = []
    for label, section, key, scale, fmt in KEY_FIGURES:
        if section == "timing" and key in wall_clock and summary["timing"]["lockstep"]:
            rows.append((label, "lock-step"))
            continue
        value = summary[section].get(key)
        rows.append((label, "n/a" if value is None else format(
            value if fmt == "d" else value * scale, fmt)))
    return rows


def format_summary_table(summary: Mapping[str, Any]) -> str:
    """Return a short fixed-width table of the summary's key figures."""
    tr, ti, es, fa = (summary["tracking"], summary["timing"], summary["estimator"],
                      summary["faults"])
    rejected = {f"{process} {reason}": count
                for process, reasons in fa["rejected_frames"].items()
                for reason, count in reasons.items()}
    estimated = tr.get("pose") == "estimate"  # a run on real drives: no plant.mcap
    settled = ("not settled" if tr["settle_time_s"] is None
               else f"settled at {tr['settle_time_s']:.2f} s")
    tracking = (("of the EKF estimate (no plant.mcap): " if estimated else "")
                + f"RMS position {_fmt(tr['rms_position_m'], 1000)} mm, max "
                f"{_fmt(tr['max_position_m'], 1000)} mm, RMS heading "
                f"{_fmt(tr['rms_heading_deg'], 1, '.3f')} deg (t >= "
                f"{tr['window_start_s']:.1f} s); {settled}")
    timing = ("lock-step (no wall-clock timing)" if ti["lockstep"] else
              f"lateness p50 {_fmt(ti['lateness_p50_us'], 1, '.0f')} / p99 "
              f"{_fmt(ti['lateness_p99_us'], 1, '.0f')} / max "
              f"{_fmt(ti['lateness_max_us'], 1, '.0f')} us; SYNC-to-torque p99 "
              f"{_fmt(ti['latency_p99_us'], 1, '.0f')} us; host CPU busy "
              f"{_fmt(ti['host_cpu_busy_share'], 100, '.0f')} %, stolen "
              f"{_fmt(ti['host_cpu_steal_share'], 100, '.1f')} %")
    gate = (f"{es['rejected']} updates gated out" if es["sensors"] or es["nees_mean"] is None
            else "odometry only (no gyro or pose-fix updates)")
    estimator = (f"no truth to check it against (no plant.mcap); {gate}" if estimated else
                 f"RMS position {_fmt(es['rms_position_m'], 1000)} mm, NEES mean "
                 f"{_fmt(es['nees_mean'])}, {gate}")
    rows = [
        ("tracking", tracking),
        ("timing", timing),
        ("deadlines", (f"{ti['deadline_misses']} misses in {ti['cycles']} cycles "
                       f"({ti['skipped_slots']} slots skipped)" + (
                           f"; the loop waited for the log sink {ti['log_sink_waits']} times, "
                           f"{ti['log_sink_wait_s'] * 1e3:.0f} ms in all (both CPUs busy)"
                           if ti["log_sink_waits"] else ""))),
        ("estimator", estimator),
        ("bus load", _bus_text(ti["bus"]) if ti.get("bus") else (
            f"{_fmt(ti['bus_load_1mbit'], 100, '.0f')} % of 1 Mbit/s, "
            f"{_fmt(ti['bus_load_500k'], 100, '.0f')} % of 500 kbit/s (worst-case stuffing)")),
        ("faults", (f"{fa['warnings']} warnings, {fa['errors']} errors; rejected frames: "
                    + (", ".join(f"{name} {count}" for name, count in rejected.items())
                       or "none"))),
    ]
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {text}" for name, text in rows)

