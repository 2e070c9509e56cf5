"""The controller's per-cycle log (ControllerNode._log_cycle) on a real log writer."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from controller.estimator import Estimate
from controller.laws import Command
from logs.reader import read_messages
from logs.schemas import frame_transform, pose_in_frame
from logs.writer import LogWriter
from tests.conftest import offline_controller

PERIOD_S = 1e-3


def _log_cycles(path: Path, diagnostics: list[dict[str, float]],
                estimates: list[Estimate] | None = None) -> None:
    """Log one lock-step cycle per entry of ``diagnostics``, the law's values of that cycle
    (and of ``estimates``, the estimate; default: one valid pose for all)."""
    est = Estimate(seq=0, x=0.1, y=0.2, theta=0.3, P=(1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-3),
                   v=0.5, omega=0.1, gyro_bias=0.0, valid=True, predict_only=False,
                   innovations=())
    with LogWriter(path) as log:
        node = offline_controller(log, cycles=len(diagnostics), lockstep=True,
                                  period_s=PERIOD_S)
        trajectory = node.trajectory
        for k, values in enumerate(diagnostics):
            t = k * PERIOD_S
            cmd = Command(tau1=0.1 * k, tau2=-0.1 * k, saturated=False, phi1_c=0.0,
                          theta_c=0.0, diagnostics=values)
            node._log_cycle(k, t, trajectory.sample(t), estimates[k] if estimates else est,
                            cmd, (cmd.tau1, cmd.tau2),
                            0.0, 0.0, 0.0, 0.0, 0.0, 0)


def test_diagnostics_whose_names_change_are_logged_as_messages_in_order(
        tmp_path: Path) -> None:
    # the first cycle's names make /control/internal's row; cycles with other names go as
    # whole messages on the same topic, and the row comes back when the names do
    diagnostics = [{"s1": 1.0, "s2": 2.0}, {"s1": 3.0}, {"s2": 4.0, "s1": 5.0},
                   {"s1": 6.0, "s2": 7.0}]
    path = tmp_path / "controller.mcap"
    _log_cycles(path, diagnostics)
    internal = [(ns, m) for _, ns, m in read_messages(path, ["/control/internal"])]
    assert [m for _, m in internal] == [
        {"seq": k, "t": k * PERIOD_S, "diagnostics": values}
        for k, values in enumerate(diagnostics)]
    assert [ns for ns, _ in internal] == [k * int(PERIOD_S * 1e9) for k in range(4)]
    cycles = [m["seq"] for _, _, m in read_messages(path, ["/control/cycle"])]
    assert cycles == [0, 1, 2, 3]


def test_foxglove_poses_are_the_logged_estimate_and_reference_of_every_tenth_cycle(
        tmp_path: Path) -> None:
    # the log sink makes them from the cycle's rows: the estimate's and /tf once it is valid
    n = 31
    estimates = [Estimate(seq=k, x=0.01 * k, y=-0.02 * k, theta=0.1 * k,
                          P=(1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-3), v=0.5, omega=0.1,
                          gyro_bias=0.0, valid=k >= 12, predict_only=False, innovations=())
                 for k in range(n)]
    path = tmp_path / "controller.mcap"
    _log_cycles(path, [{}] * n, estimates)
    topics = ["/estimator/state", "/control/reference", "/pose/estimate", "/tf",
              "/pose/reference"]
    logged: dict[str, list[tuple[int, dict[str, Any]]]] = {topic: [] for topic in topics}
    for topic, ns, message in read_messages(path, topics):
        logged[topic].append((ns, message))
    ns_of = int(PERIOD_S * 1e9)
    states = {m["seq"]: m for _, m in logged["/estimator/state"]}
    references = {m["seq"]: m for _, m in logged["/control/reference"]}
    assert logged["/pose/estimate"] == [
        (k * ns_of, pose_in_frame(k * ns_of, states[k]["x"], states[k]["y"], states[k]["theta"]))
        for k in (20, 30)]
    assert logged["/tf"] == [
        (k * ns_of, frame_transform(k * ns_of, states[k]["x"], states[k]["y"],
                                    states[k]["theta"])) for k in (20, 30)]
    assert logged["/pose/reference"] == [
        (k * ns_of, pose_in_frame(k * ns_of, references[k]["x_mr"], references[k]["y_mr"],
                                  references[k]["theta_r"])) for k in (0, 10, 20, 30)]
