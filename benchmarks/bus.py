"""Bus-time benchmark: each frame kind's bits on the wire, and lock-step on the modeled bus.

Part 1, the frame kinds of the native protocol (``drivers/wmr.dbc``) and of ODrive CANSimple
(8-byte frames, ids ``node << 5 | cmd``): the bits of each with the payload that gives the
fewest and the most stuff bits (:func:`drivers.bustime.stuffing_extremes`, CRC included),
against the unstuffed count and the worst-case bound, and their time at 1 Mbit/s classic and
1/5 Mbit/s FD with BRS.

Part 2, ``wmr-hil run --lockstep --bus-timing`` on the figure-eight (default scenario, from
the default start 0.3 m / 15° off) at 250 / 500 / 1000 Hz on 500 kbit/s and 1 Mbit/s
classic and 1/5 Mbit/s FD: the pre-run fit check's verdict, the measured load, SYNC to
torque received p50/p99 and the tracking RMS (after the settling window), next to the same
run without the model. The markdown goes to stdout and ``docs/benchmarks/bus.md``.

    python -m benchmarks.bus --write                 # both parts (about 10 min on 2 cores)
    python -m benchmarks.bus --duration 4 --rates 1000
    python -m benchmarks.bus --cost-only --write     # part 3: docs/benchmarks/bus-cost.md

Part 3, what the model costs a node per cycle (thread CPU time): in real time, each node's
bus calls for one native 1 kHz cycle with the model against the same two nodes without it;
and the lock-step model of one cycle.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can

from benchmarks.common import DOCS, free_port, provenance, publish
from drivers import codec, protocol
from drivers.bustime import frame_bits, max_stuff_bits, stuffing_extremes, unstuffed_stuffable_bits
from drivers.errors import ConfigError
from drivers.timedbus import BusTimingConfig, check_frame_set
from drivers.wire import BusTiming
from logs.summary import summarize_run

REPORT = DOCS / "bus.md"
COST_REPORT = DOCS / "bus-cost.md"
RT_REPORT = DOCS / "bus-rt.md"
#: a cost measurement's receive comes this long after the frames' modeled end [s]
REST_MARGIN_S = 300e-6
RT_INTRO = (
    "`wmr-hil run --bus-timing --log-frames` in real time, {rate} Hz, {duration:g} s, "
    "1 Mbit/s classic, figure-eight, and the same run without the model. Per cycle, from both "
    "nodes' `/can/frames`: SYNC handed over to the later torque delivered, on the modeled "
    "wire; the analytic bus time of that chain; each node's compute, from getting its "
    "frame to handing its first answer over. Issue 27's target: the measured p50 within 30 µs "
    "of bus time plus computes (*rest* ≤ 30 µs at p50), tracking within 1 mm RMS. Timing "
    "figures: only on a quiet host.")
#: part 4's rows: (the key of :func:`_cycle_chain`'s figures, label)
CHAIN_ROWS = (
    ("measured", "SYNC handed over → later torque delivered (measured on the wire)"),
    ("bus", "analytic bus time of the chain (SYNC, IMU + encoders, torques)"),
    ("plant", "plant compute (got SYNC → first answer handed over)"),
    ("controller", "controller compute (got last sensor → first torque handed over)"),
    ("rest", "**rest**: measured − bus − computes (wire waits, frames got late)"),
)
#: (label, -b/--fd/--data-bitrate flags, timing)
BUSES = (
    ("500 kbit/s classic", ["-b", "500000"], BusTiming(500e3)),
    ("1 Mbit/s classic", ["-b", "1000000"], BusTiming(1e6)),
    ("1/5 Mbit/s FD", ["-b", "1000000", "--fd", "--data-bitrate", "5000000"],
     BusTiming(1e6, 5e6, True)),
)
RATES = (250, 500, 1000)
#: ODrive CANSimple frames the rig uses (per axis node 0 and 1): cmd id and name
ODRIVE_FRAMES = ((0x01, "Heartbeat"), (0x09, "Get_Encoder_Estimates"),
                 (0x0E, "Set_Input_Torque"))


def frame_table() -> str:
    """Part 1 as markdown."""
    classic, fd = BusTiming(1e6), BusTiming(1e6, 5e6, True)
    kinds = [(f.name, f.frame_id, f.length) for f in protocol.FRAMES]
    kinds += [(f"ODrive {name} (node {node})", (node << 5) | cmd, 8)
              for node in (0, 1) for cmd, name in ODRIVE_FRAMES]
    lines = [
        ("| frame | id | DLC | unstuffed | fewest (payload) | most (payload) | bound "
        "| µs at 1 Mbit/s | µs FD 1/5 BRS |"),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, can_id, length in kinds:
        low, high = stuffing_extremes(can_id, length)
        stuffable = unstuffed_stuffable_bits(length)
        fewest, most = frame_bits(can_id, low), frame_bits(can_id, high)
        fd_low, fd_high = (fd.times(fd.bits_of(_message(can_id, d)))[1] for d in (low, high))
        lines.append(
            f"| {name} | 0x{can_id:03x} | {length} | {stuffable + 13} | {fewest.bits} "
            f"(`{low.hex() or '-'}`) | {most.bits} (`{high.hex() or '-'}`) | "
            f"{stuffable + 13 + max_stuff_bits(stuffable)} | "
            f"{classic.times(fewest)[1] * 1e6:.0f}–{classic.times(most)[1] * 1e6:.0f} | "
            f"{fd_low * 1e6:.1f}–{fd_high * 1e6:.1f} |")
    return "\n".join(lines)


def _message(can_id: int, data: bytes) -> Any:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def run_one(rate: int, bus_flags: list[str] | None, duration: float, folder: Path
            ) -> dict[str, Any]:
    """One lock-step run (``bus_flags`` None: without the model); its summary figures."""
    flags = ["--bus-timing", *bus_flags] if bus_flags is not None else []
    command = [sys.executable, "-m", "wmr_hil", "run", "--lockstep", "-i", "udp_multicast",
               "--bus-kwargs", f"port={free_port()}", "--rate", str(rate), "--duration",
               str(duration), "--trajectory", "figure-eight", "--out", str(folder), *flags]
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        return {"error": result.stderr.strip().splitlines()[-1:]}
    summary = summarize_run(folder)
    return {"rms_mm": summary["tracking"]["rms_position_m"] * 1e3,
            "bus": summary["timing"]["bus"]}


def lockstep_table(rates: list[int], duration: float, jobs: int) -> str:
    """Part 2 as markdown."""
    work: dict[tuple[int, str], tuple[list[str] | None, str]] = {}
    verdicts: dict[tuple[int, str], str] = {}
    for rate in rates:
        work[(rate, "off")] = (None, "")
        for label, flags, timing in BUSES:
            try:
                warning = check_frame_set(BusTimingConfig(timing), rate)
            except ConfigError as error:
                verdicts[(rate, label)] = f"**does not fit**: {error}"
                continue
            verdicts[(rate, label)] = "fits" + (" (over 70 % worst case)" if warning else "")
            work[(rate, label)] = (flags, label)
    results: dict[tuple[int, str], dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp, \
            concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(run_one, key[0], flags, duration, Path(tmp) / f"run{i}"): key
                   for i, (key, (flags, _)) in enumerate(work.items())}
        for future in concurrent.futures.as_completed(futures):
            results[futures[future]] = future.result()
    lines = [
        ("| rate [Hz] | bus | fit check | load measured | SYNC→torque received p50 / p99 "
        "[µs] | SYNC waited most [µs] | RMS position [mm] | without the model [mm] |"),
        "|---|---|---|---|---|---|---|---|",
    ]
    for rate in rates:
        off = results.get((rate, "off"), {})
        for label, _, _ in BUSES:
            verdict = verdicts[(rate, label)]
            res = results.get((rate, label))
            if res is None:
                lines.append(f"| {rate} | {label} | {verdict} | — | — | — | — | "
                             f"{_rms(off)} |")
                continue
            if "error" in res:
                lines.append(f"| {rate} | {label} | {verdict} | run failed: "
                             f"{' '.join(res['error'])} | | | | |")
                continue
            bus = res["bus"]
            worst = bus["worst_sync_wait"]
            waited = ("0" if not worst else
                      "{:.0f} (behind {})".format(worst["wait_us"], worst["behind"]))
            lines.append(
                f"| {rate} | {label} | {verdict} | {100 * bus['load']:.0f} % | "
                f"{bus['sync_to_torque_p50_us']:.0f} / {bus['sync_to_torque_p99_us']:.0f} | "
                f"{waited} | {res['rms_mm']:.2f} | {_rms(off)} |")
    return "\n".join(lines)


def _rms(result: dict[str, Any]) -> str:
    return f"{result['rms_mm']:.2f}" if "rms_mm" in result else "—"


def _node_frames(k: int) -> tuple[list[Any], list[Any]]:
    """Cycle ``k``'s frames of a native 1 kHz run: (the controller's, the plant's), with
    the pose fixes (20 Hz) and heartbeats (10 Hz) of the cycles that carry them."""
    mk = codec.make_message
    seq = k & 0xFFFF
    controller = [mk("SYNC", {"seq": seq})]
    controller += [mk(n, {"torque": 0.5 + 1e-4 * (k % 97), "seq": seq, "flags": 1})
                   for n in ("TORQUE_L", "TORQUE_R")]
    plant = [mk("IMU", {"yaw_rate": 1e-3 * (k % 89), "seq": seq, "status": 0}),
             mk("ENCODER_L", {"position": 7 * k, "velocity": 1.0, "seq": seq}),
             mk("ENCODER_R", {"position": 9 * k, "velocity": 1.2, "seq": seq})]
    if k % 50 == 0:
        plant += [mk("POSE_FIX_XY", {"x": 1e-3 * (k % 500), "y": 0.2, "seq": seq}),
                  mk("POSE_FIX_HEADING", {"heading": 0.1, "seq": seq, "quality": 90})]
    if k % 100 == 0:
        controller.append(mk("HEARTBEAT_CONTROLLER", {"state": 1, "error": 0,
                                                      "counter": (k // 100) & 0xFF}))
        plant += [mk(f"HEARTBEAT_{n}", {"state": 1, "error": 0, "counter": (k // 100) & 0xFF})
                  for n in ("DRIVE_LEFT", "DRIVE_RIGHT", "IMU", "POSE_SENSOR")]
    return controller, plant


def _rest(timing: BusTiming, frames: list[Any]) -> None:
    """Sleep (not measured) until ``frames``, handed over back to back now, are off the
    wire, and a margin for their datagrams: the next look finds them due."""
    time.sleep(sum(timing.times(timing.bits_of(m))[1] for m in frames) + REST_MARGIN_S)


def _take(bus: Any, count: int) -> int:
    """Receive until ``count`` frames came (or a second passed); how many are missing."""
    end = time.perf_counter() + 1.0
    while count > 0 and time.perf_counter() < end:
        count -= len(bus.recv_all(0.05))
    return max(count, 0)


def _node_pairs(timing: BusTiming) -> dict[str, tuple[Any, Any]]:
    """(controller's bus, plant's bus) on a host-local bus of their own, without the model
    (``off``) and with it as a real-time run wires it (``on``: :func:`wrap_timed`, the
    controller keeping the run's wire figures)."""
    from drivers.bus import BusChoice, FrameBus, HostLocalMulticastBus, NodeBus
    from drivers.timedbus import wrap_timed

    pairs = {}
    for name in ("off", "on"):
        port = free_port()
        nodes: list[FrameBus] = [NodeBus(HostLocalMulticastBus(port=port), f"wmr-bench-{role}-{port}")
                 for role in ("controller", "plant")]
        if name == "on":
            choice = BusChoice("udp_multicast", "239.74.163.2", {"port": port}, "benchmark")
            nodes = [wrap_timed(bus, BusTimingConfig(timing), role=role, period_s=1e-3,
                                lockstep=False, choice=choice)
                     for bus, role in zip(nodes, ("controller", "plant"), strict=True)]
        pairs[name] = (nodes[0], nodes[1])
    return pairs


def _node_cycle(pair: tuple[Any, Any], timing: BusTiming, k: int) -> tuple[int, int, int]:
    """One native cycle between ``pair``'s nodes, each look finding its frames due: the
    controller's and the plant's thread CPU time in their bus calls [ns], frames missing."""
    controller, plant = pair
    sent, answer = _node_frames(k)
    sync, commands = sent[:1], sent[1:]
    clock = time.thread_time_ns
    t0 = clock()
    for msg in sync:
        controller.send(msg)
    c_ns = clock() - t0
    _rest(timing, sync)
    t0 = clock()
    lost = _take(plant, len(sync))
    for msg in answer:
        plant.send(msg)
    p_ns = clock() - t0
    _rest(timing, answer)
    t0 = clock()
    lost += _take(controller, len(answer))
    for msg in commands:
        controller.send(msg)
    c_ns += clock() - t0
    _rest(timing, commands)
    t0 = clock()
    lost += _take(plant, len(commands))
    p_ns += clock() - t0
    return c_ns, p_ns, lost


def cost_table(cycles: int) -> str:
    """Part 3 as markdown: the thread CPU time [us] the model costs a node per cycle of the
    native frame set at 1 kHz, 1 Mbit/s classic, p50/p99 over ``cycles`` cycles."""
    import os

    import numpy as np

    from drivers.timedbus import LockstepBusModel

    timing = BusTiming(1e6)
    model = LockstepBusModel(BusTimingConfig(timing), 1e-3)
    lockstep = []
    for k in range(cycles):
        sent, answer = _node_frames(k)
        t0 = time.thread_time_ns()
        model.controller_frame(sent[0])
        for msg in answer:
            model.plant_frame(msg)
        for msg in sent[1:]:
            model.controller_frame(msg)
        lockstep.append(time.thread_time_ns() - t0)
    pairs = _node_pairs(timing)
    cpu: dict[str, tuple[list[int], list[int]]] = {name: ([], []) for name in pairs}
    lost = 0
    loads = [os.getloadavg()[0]]
    try:
        for k in range(cycles):
            for name, pair in pairs.items():  # interleaved: both see the same host
                c_ns, p_ns, missing = _node_cycle(pair, timing, k)
                cpu[name][0].append(c_ns)
                cpu[name][1].append(p_ns)
                lost += missing
        loads.append(os.getloadavg()[0])
    finally:
        for pair in pairs.values():
            for bus in pair:
                bus.shutdown()

    def pct(values: list[int], q: float) -> float:
        return float(np.percentile(values, q)) * 1e-3

    lines = [
        (f"Host load average {loads[0]:.1f} to {loads[-1]:.1f} on {os.cpu_count()} CPUs while "
         f"measured; {cycles} cycles, thread CPU time (`time.thread_time_ns`: a busy host "
         "inflates it less than wall time, but its caches still do, most at p99)."),
        "",
        ("A node cycle: the node's bus calls for one cycle of the native frame set at 1 kHz on "
         "1 Mbit/s classic: the controller sends SYNC, receives IMU and both encoders (every "
         "50th cycle also the two pose fixes, every 100th four heartbeats) and sends both "
         "torques (every 100th cycle its heartbeat); the plant the converse. Each receive "
         "comes after the frames' modeled end (the wait for the wire is not in it), so the "
         "difference is the model's bookkeeping: hand-over to the shared wire, settling it, "
         "reading its records, matching and releasing the held frames, and the controller's "
         "run figures. *off*: the same two nodes on a host-local bus without the model, "
         "measured in the same loop."),
        "",
        ("| one node, per cycle | off p50 / p99 [µs] | on p50 / p99 [µs] | "
         "added p50 / p99 [µs] |"), "|---|---|---|---|"]
    for i, role in enumerate(("controller", "plant")):
        off, on = cpu["off"][i], cpu["on"][i]
        lines.append(
            f"| {role}: real-time node cycle | {pct(off, 50):.1f} / {pct(off, 99):.1f} | "
            f"{pct(on, 50):.1f} / {pct(on, 99):.1f} | {pct(on, 50) - pct(off, 50):.1f} / "
            f"{pct(on, 99) - pct(off, 99):.1f} |")
    lines.append(f"| lock-step: one cycle's model (both nodes' frames, one node) | — | "
                 f"{pct(lockstep, 50):.1f} / {pct(lockstep, 99):.1f} | — |")
    if lost:
        lines += ["", f"{lost} frames did not come within a second (lost datagrams)."]
    return "\n".join(lines)


def _cycle_chain(folder: Path, bitrate: float) -> dict[str, list[float]]:
    """Per cycle of a real-time ``--bus-timing --log-frames`` run, from both nodes'
    ``/can/frames`` [s]: SYNC handed over to the later torque delivered, the analytic bus
    time of that chain (SYNC; the IMU and encoders back to back; both torques back to
    back), the plant's compute (it got SYNC to it handed its first answer over), the
    controller's (it got the last sensor frame to it handed its first torque over), and
    what is left: the wire's waits and the lag of the nodes getting frames after their
    modeled ends."""
    import numpy as np

    from logs.reader import read_topic_table

    decoder = codec.FrameDecoder()
    ifs = 3 / bitrate
    frames: dict[tuple[str, int], dict[int, tuple[float, float, float, float]]] = {}
    for node in ("plant", "controller"):
        table = read_topic_table(folder / f"{node}.mcap", "/can/frames")
        rx = (table["direction"] == "rx") & np.isfinite(table["bus_end_s"])
        for can_id, data, got, start, end, wait in zip(
                table["id"][rx], table["data"][rx], table["t"][rx], table["bus_start_s"][rx],
                table["bus_end_s"][rx], table["bus_wait_s"][rx], strict=True):
            decoded = decoder.decode(can.Message(arbitration_id=int(can_id),
                                                 data=bytes.fromhex(str(data)),
                                                 is_extended_id=False))
            if decoded is None or "seq" not in decoded[1]:
                continue
            seq = int(decoded[1]["seq"])
            # the first of a cycle's frames of a kind (a later one: the stop's zero torque)
            frames.setdefault((decoded[0].name, seq), {}).setdefault(int(can_id), (
                float(got), float(start), float(end), float(start - wait)))
    out: dict[str, list[float]] = {k: [] for k in ("measured", "bus", "plant", "controller",
                                                   "rest")}
    seqs = sorted({seq for name, seq in frames if name == "SYNC"})
    for seq in seqs:
        parts = [frames.get((n, seq), {}) for n in
                 ("SYNC", "IMU", "ENCODER_L", "ENCODER_R", "TORQUE_L", "TORQUE_R")]
        if not all(parts):
            continue
        sync, *sensors = (next(iter(p.values())) for p in parts[:4])
        torques = [next(iter(p.values())) for p in parts[4:]]
        sensors.sort(key=lambda f: f[1])
        torques.sort(key=lambda f: f[1])
        measured = torques[-1][2] - sync[3]
        bus = (sync[2] - sync[1]) + sum(e - s + ifs for _, s, e, _ in sensors[:-1]) \
            + (sensors[-1][2] - sensors[-1][1]) + (torques[0][2] - torques[0][1] + ifs) \
            + (torques[1][2] - torques[1][1])
        plant = min(f[3] for f in sensors) - sync[0]
        controller = min(f[3] for f in torques) - max(f[0] for f in sensors)
        if plant < 0.0 or controller < 0.0:  # a torque sent at a missed deadline: no chain
            continue
        for key, value in (("measured", measured), ("bus", bus), ("plant", plant),
                           ("controller", controller),
                           ("rest", measured - bus - plant - controller)):
            out[key].append(value)
    return out


def rt_table(rate: int, duration: float, config: str | None) -> str:
    """Part 4 as markdown: a real-time run on the modeled wire (and the same without the
    model): SYNC to torque received against the analytic bus time and the nodes' measured
    compute, and the tracking."""
    import os

    import numpy as np

    timing = BusTiming(1e6)
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        results = {}
        for name, flags in (("off", []), ("on", ["--bus-timing", "--log-frames"])):
            folder = Path(tmp) / name
            command = [sys.executable, "-m", "wmr_hil", "run", "-i", "udp_multicast",
                       "--bus-kwargs", f"port={free_port()}", "--rate", str(rate),
                       "--duration", str(duration), "--trajectory", "figure-eight",
                       "--out", str(folder), *flags,
                       *(["--config", config] if config else [])]
            load = os.getloadavg()[0]
            result = subprocess.run(command, capture_output=True, text=True, check=False)
            if result.returncode != 0:
                errors = [line for line in result.stderr.splitlines() if "error" in line]
                return (f"run failed ({name}, load average {load:.1f}): "
                        + " ".join(errors[:2] or result.stderr.strip().splitlines()[-1:]))
            results[name] = (summarize_run(folder), load,
                             _cycle_chain(folder, timing.bitrate) if name == "on" else {})
        chain = results["on"][2]

        def us(key: str, q: float) -> str:
            return f"{float(np.percentile(chain[key], q)) * 1e6:.0f}" if chain[key] else "—"

        lines += [
            (f"Load average {results['off'][1]:.1f} (without the model) and "
             f"{results['on'][1]:.1f} (with it) on {os.cpu_count()} CPUs at the start of "
             f"each run; {len(chain['measured'])} cycles with the whole chain logged (SYNC, "
             "sensors and torques, the torques sent after the sensors came)."),
            "",
            "| per cycle [µs] | p50 | p99 |", "|---|---|---|"]
        for key, label in CHAIN_ROWS:
            bold = "**" if key == "rest" else ""
            lines.append(f"| {label} | {bold}{us(key, 50)}{bold} | {us(key, 99)} |")
        lines += ["", ("| run | RMS position [mm] | deadline misses | SYNC→torque received "
                       "p50 / p99 [µs] |"), "|---|---|---|---|"]
        for name, label in (("off", "without the model"), ("on", "--bus-timing")):
            summary = results[name][0]
            bus = summary["timing"].get("bus") or {}
            deadlines = summary["timing"].get("deadline_misses", "—")
            p50, p99 = bus.get("sync_to_torque_p50_us"), bus.get("sync_to_torque_p99_us")
            lines.append(f"| {label} | {summary['tracking']['rms_position_m'] * 1e3:.2f} | "
                         f"{deadlines} | "
                         + (f"{p50:.0f} / {p99:.0f}" if p50 is not None else "—") + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print (and with ``--write`` store) the tables."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bus", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=10.0,
                        help="seconds of each lock-step run (10)")
    parser.add_argument("--rates", type=int, nargs="+", default=list(RATES))
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time (2)")
    parser.add_argument("--frames-only", action="store_true", help="part 1 only")
    parser.add_argument("--cost-only", action="store_true",
                        help=f"part 3 only, written to {COST_REPORT.name}")
    parser.add_argument("--cost-cycles", type=int, default=3000,
                        help="cycles of the cost measurement (3000)")
    parser.add_argument("--rt-check", action="store_true",
                        help=f"part 4 only, a real-time run at the last of --rates (1000 Hz) "
                        f"for --duration, written to {RT_REPORT.name}")
    parser.add_argument("--rt-config", metavar="TOML",
                        help="part 4: a run config (e.g. looser watchdogs on a loaded host)")
    parser.add_argument("--write", action="store_true", help=f"also write {REPORT}")
    args = parser.parse_args(argv)
    if args.rt_check:
        rate = args.rates[-1]
        publish(f"# Bus-time model in real time: the SYNC-to-torque chain\n\n{provenance()}; "
                "`python -m benchmarks.bus " + " ".join(argv if argv is not None else
                                                         sys.argv[1:])
                + f"`\n\n{RT_INTRO.format(rate=rate, duration=args.duration)}\n\n"
                + rt_table(rate, args.duration, args.rt_config) + "\n", RT_REPORT, args.write)
        return 0
    if args.cost_only:
        publish(f"# Bus-time model: what it costs a node\n\n{provenance()}; `python -m "
                "benchmarks.bus " + " ".join(argv if argv is not None else sys.argv[1:])
                + "`\n\n" + cost_table(args.cost_cycles) + "\n", COST_REPORT, args.write)
        return 0
    text = [f"# Bus-time model\n\n{provenance()}; `python -m benchmarks.bus "
            + " ".join(argv if argv is not None else sys.argv[1:]) + "`\n",
            "## Frame kinds: bits on the wire\n",
            ("Bits include the 3 of intermission. *fewest* / *most*: the payload (hex) found to "
            "give the fewest and most stuff bits, CRC included (a deterministic search, "
            "drivers.bustime.stuffing_extremes); *bound*: the most stuff bits the stuffed "
            "region can need (SOF..CRC: one after the first five bits, then one per four). "
            "FD: the same payload as an FD frame with BRS, data phase at 5 Mbit/s.\n"),
            frame_table(), ""]
    if not args.frames_only:
        text += [
            "## Lock-step on the modeled bus\n",
            (f"`wmr-hil run --lockstep --bus-timing`, figure-eight, default scenario, "
            f"{args.duration:g} s, compute time 0; RMS position error after the settling "
            "window (a third of the run). *fit check*: the verdict before the run (refused: "
            "not run). *load measured*: the wire time of every frame the model carried over "
            "the run's span. SYNC→torque received: SYNC handed over to the later torque "
            "frame delivered, per cycle (p99: the cycles that also carry pose fixes, "
            "0x184/0x185, which beat the torques, or heartbeats). *without the model*: the "
            "same run, frames arriving at once. ODrive drives have no SYNC and no lock-step, "
            "so the native-against-ODrive comparison is in the frame table only.\n"),
            lockstep_table(args.rates, args.duration, args.jobs), ""]
    publish("\n".join(text), REPORT, args.write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
