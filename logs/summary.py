"""Run summaries: tracking, timing, estimator and bus figures from a run folder's logs.

Tracking error is that of the axle midpoint, truth (``/plant/truth``, plant.mcap) against the
reference (``/control/reference``, controller.mcap), joined on ``seq``; figures after
``window_start_s`` are the steady state. Timing comes from ``/control/cycle``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from drivers import protocol
from logs.reader import read_topic_table

#: error band for the settling time [m]
SETTLE_BAND_M = 0.05


def frame_bits(dlc: int) -> int:
    """Worst-case bits on the wire of a classic CAN frame with an 11-bit ID.

    44 bits of frame overhead plus 3 of interframe space plus the data, and the worst-case
    stuff bits over the 34 + 8·dlc stuffable bits.
    """
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def estimate_bus_load(frames_per_s: Mapping[str, float], bitrate: float) -> float:
    """Return the bus load (0..1) of ``frames_per_s`` (frame name → rate [1/s]) at ``bitrate``."""
    bits = sum(rate * frame_bits(protocol.FRAME_BY_NAME[name].length)
               for name, rate in frames_per_s.items())
    return bits / bitrate


def native_frame_rates(rate_hz: float, fix_rate_hz: float = 20.0,
                       heartbeat_hz: float = 10.0) -> dict[str, float]:
    """Frame rates [1/s] of a native-protocol run at control rate ``rate_hz``."""
    rates = {name: rate_hz for name in ("SYNC", "ENCODER_L", "ENCODER_R", "IMU",
                                        "TORQUE_L", "TORQUE_R")}
    rates["POSE_FIX_XY"] = rates["POSE_FIX_HEADING"] = fix_rate_hz
    for node in ("DRIVE_LEFT", "DRIVE_RIGHT", "IMU", "POSE_SENSOR"):
        rates[f"HEARTBEAT_{node}"] = heartbeat_hz
    return rates


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def _percentile(values: np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if values.size else None


def _rms(values: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(values**2))) if values.size else None


def summarize_run(folder: str | Path, window_start_s: float | None = None) -> dict[str, Any]:
    """Return the summary of the run in ``folder`` (see ``wmr-logs summary --json``).

    :param window_start_s: start of the steady-state window [s]; default a third of the
        run, at most 20 s
    :raises logs.reader.LogFileError: for a missing or unreadable log
    """
    folder = Path(folder)
    run_json = json.loads((folder / "run.json").read_text()) if (folder / "run.json").exists() \
        else {}
    truth = read_topic_table(folder / "plant.mcap", "/plant/truth")
    ref = read_topic_table(folder / "controller.mcap", "/control/reference")
    cycle = read_topic_table(folder / "controller.mcap", "/control/cycle")
    est = read_topic_table(folder / "controller.mcap", "/estimator/state")
    seq, i_truth, i_ref = np.intersect1d(truth["seq"], ref["seq"], return_indices=True)
    t = ref["t"][i_ref]
    duration = float(t[-1]) if t.size else 0.0
    if window_start_s is None:
        window_start_s = min(20.0, duration / 3.0)
    xm = 0.5 * (truth["x1"][i_truth] + truth["x2"][i_truth])
    ym = 0.5 * (truth["y1"][i_truth] + truth["y2"][i_truth])
    pos_err = np.hypot(xm - ref["x_mr"][i_ref], ym - ref["y_mr"][i_ref])
    head_err = _wrap(truth["theta1"][i_truth] - ref["theta_r"][i_ref])
    steady = t >= window_start_s
    outside = np.nonzero(pos_err > SETTLE_BAND_M)[0]
    if not pos_err.size or outside.size == pos_err.size:
        settle = None
    else:
        settle = float(t[outside[-1] + 1]) if outside.size else float(t[0])
    tracking = {
        "rms_position_m": _rms(pos_err[steady]),
        "max_position_m": float(pos_err[steady].max()) if steady.any() else None,
        "rms_heading_deg": (math.degrees(_rms(head_err[steady]) or 0.0)
                            if steady.any() else None),
        "settle_time_s": settle,
        "window_start_s": window_start_s,
        "cycles_joined": int(seq.size),
    }
    lateness = cycle["lateness_us"]
    rate = float(run_json.get("controller", {}).get("rate_hz", 0.0)) or (
        1e6 / float(np.median(cycle["period_us"])) if cycle["period_us"].size else 1000.0)
    lockstep = bool(run_json.get("controller", {}).get("lockstep", False))
    loads = {f"bus_load_{name}": estimate_bus_load(native_frame_rates(rate), bitrate)
             for name, bitrate in (("500k", 500e3), ("1mbit", 1e6))}
    timing = {
        "lockstep": lockstep,
        "cycles": int(cycle["seq"].size),
        "lateness_p50_us": _percentile(lateness, 50),
        "lateness_p99_us": _percentile(lateness, 99),
        "lateness_p999_us": _percentile(lateness, 99.9),
        "lateness_max_us": float(lateness.max()) if lateness.size else None,
        "deadline_misses": int(np.sum(cycle["deadline_miss"])),
        "skipped_slots": int(np.sum(cycle["skipped"])),
        "latency_p50_us": _percentile(cycle["latency_us"], 50),
        "latency_p99_us": _percentile(cycle["latency_us"], 99),
        "compute_p99_us": _percentile(cycle["compute_us"], 99),
        "bus_load_500k": loads["bus_load_500k"],
        "bus_load_1mbit": loads["bus_load_1mbit"],
    }
    seq_e, i_t2, i_e = np.intersect1d(truth["seq"], est["seq"], return_indices=True)
    valid = est["valid"][i_e].astype(bool)
    ex = est["x"][i_e] - 0.5 * (truth["x1"][i_t2] + truth["x2"][i_t2])
    ey = est["y"][i_e] - 0.5 * (truth["y1"][i_t2] + truth["y2"][i_t2])
    eth = _wrap(est["theta"][i_e] - truth["theta1"][i_t2])
    nees = []
    for k in np.nonzero(valid)[0]:
        P = np.asarray(est["P"][i_e][k], dtype=float).reshape(3, 3)
        e = np.array([ex[k], ey[k], eth[k]])
        try:
            nees.append(float(e @ np.linalg.solve(P, e)))
        except np.linalg.LinAlgError:
            continue
    stats = run_json.get("controller_stats", {})
    estimator = {
        "rms_position_m": _rms(np.hypot(ex, ey)[valid]),
        "rms_heading_deg": math.degrees(_rms(eth[valid]) or 0.0) if valid.any() else None,
        "nees_mean": float(np.mean(nees)) if nees else None,
        "rejected": int(sum(stats.get("estimator_rejected", {}).values())),
    }
    return {"tracking": tracking, "timing": timing, "estimator": estimator,
            "faults": {"exit_reason": stats.get("exit_reason"),
                       "rejected_frames": stats.get("rejected_frames", {}),
                       "missing_sensor_cycles": stats.get("missing_sensor_cycles")},
            "launch_to_first_sync_s": stats.get("launch_to_first_sync_s")}


def format_summary_table(summary: Mapping[str, Any]) -> str:
    """Return a short fixed-width table of the summary's key figures."""
    tr, ti, es = summary["tracking"], summary["timing"], summary["estimator"]

    def f(value: Any, scale: float = 1.0, fmt: str = ".2f") -> str:
        return "n/a" if value is None else format(value * scale, fmt)

    rows = [
        ("tracking", f"RMS position {f(tr['rms_position_m'], 1000)} mm, max "
                     f"{f(tr['max_position_m'], 1000)} mm, RMS heading "
                     f"{f(tr['rms_heading_deg'], 1, '.3f')} deg (t >= "
                     f"{tr['window_start_s']:.1f} s); settled at {f(tr['settle_time_s'])} s"),
        ("timing", ("lock-step (no wall-clock timing)" if ti["lockstep"] else
                    f"lateness p50 {f(ti['lateness_p50_us'], 1, '.0f')} / p99 "
                    f"{f(ti['lateness_p99_us'], 1, '.0f')} / max "
                    f"{f(ti['lateness_max_us'], 1, '.0f')} us; SYNC-to-torque p99 "
                    f"{f(ti['latency_p99_us'], 1, '.0f')} us")),
        ("deadlines", f"{ti['deadline_misses']} misses in {ti['cycles']} cycles "
                      f"({ti['skipped_slots']} slots skipped)"),
        ("estimator", f"RMS position {f(es['rms_position_m'], 1000)} mm, NEES mean "
                      f"{f(es['nees_mean'])}, {es['rejected']} fixes gated out"),
        ("bus load", f"{f(ti['bus_load_1mbit'], 100, '.0f')} % of 1 Mbit/s, "
                     f"{f(ti['bus_load_500k'], 100, '.0f')} % of 500 kbit/s"),
    ]
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {text}" for name, text in rows)
