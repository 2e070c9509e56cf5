"""In-process, lock-step closed-loop simulation of a tracking law on the truth dynamics.

Test code only: it imports :mod:`plant_emulator.dynamics` (the controller never does). Each
control period the law sees the exact state (no sensors, no estimator), its torques are
held for the period (zero-order hold) and the reduced Appell model advances by ``substeps``
RK4 steps. Friction, lag and noise are absent (the ``ideal`` scenario).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controller.laws import Command, Measurement, TrackingController
from controller.trajectories import Trajectory
from drivers.robot import RobotParams
from plant_emulator.dynamics import ReducedAppellModel, midpoint_pose, state_from_midpoint


@dataclass
class ClosedLoopRun:
    """Time series of one closed-loop run (arrays of length n, SI units, ``world``)."""

    t: np.ndarray
    #: midpoint position error |p - p_r| [m] and heading error theta - theta_r [rad]
    position_error: np.ndarray
    heading_error: np.ndarray
    #: applied torques (n, 2) [N m] and the saturation flag per cycle
    torques: np.ndarray
    saturated: np.ndarray
    #: diagnostics of every cycle, by name
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)

    def settling_time(self, position_m: float = 0.02, heading_rad: float = math.radians(1.0)
                      ) -> float:
        """Return the first time [s] after which both errors stay inside the given bands."""
        outside = (self.position_error > position_m) | (np.abs(self.heading_error) > heading_rad)
        if not outside.any():
            return float(self.t[0])
        last = int(np.nonzero(outside)[0][-1])
        return float(self.t[min(last + 1, len(self.t) - 1)]) if last + 1 < len(self.t) \
            else math.inf

    def rms_after(self, t0: float) -> tuple[float, float]:
        """Return (RMS position error [m], RMS heading error [rad]) over t >= ``t0``."""
        mask = self.t >= t0
        return (float(np.sqrt(np.mean(self.position_error[mask] ** 2))),
                float(np.sqrt(np.mean(self.heading_error[mask] ** 2))))


def start_state(trajectory: Trajectory, params: RobotParams,
                offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> list[float]:
    """Return a state at rest at the trajectory's start pose moved by ``offset``.

    :param offset: (forward [m], left [m], heading [rad]) in the start pose's frame
    """
    x0, y0, th0 = trajectory.start_pose()
    c, s = math.cos(th0), math.sin(th0)
    return state_from_midpoint(x0 + c * offset[0] - s * offset[1],
                               y0 + s * offset[0] + c * offset[1], th0 + offset[2], params)


def simulate(controller: TrackingController, trajectory: Trajectory, truth: RobotParams,
             duration_s: float, *, offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
             state: list[float] | None = None, substeps: int = 1) -> ClosedLoopRun:
    """Run ``controller`` on the truth model for ``duration_s`` seconds in lock-step.

    :param offset: initial pose offset in the start frame, see :func:`start_state`
    :param state: initial state (overrides ``offset``), see :mod:`plant_emulator.dynamics`
    """
    model = ReducedAppellModel(truth)
    dt = controller.period_s
    x = state if state is not None else start_state(trajectory, truth, offset)
    n = round(duration_s / dt)
    times = np.arange(n) * dt
    pos_err, head_err = np.empty(n), np.empty(n)
    torques, saturated = np.empty((n, 2)), np.zeros(n, dtype=bool)
    diagnostics: dict[str, list[float]] = {}
    controller.reset()
    limit = controller.drive.torque_limit_Nm
    for k in range(n):
        t = k * dt
        xm, ym, th = midpoint_pose(x, truth)
        phi2_dot = x[5] + 2.0 * truth.b * x[6] / truth.r
        meas = Measurement(t=t, phi1=x[3], phi2=x[4], phi1_dot=x[5], phi2_dot=phi2_dot,
                           x=xm, y=ym, theta=th, theta_dot=x[6])
        ref = trajectory.sample(t)
        cmd: Command = controller.update(meas, ref)
        tau = (min(max(cmd.tau1, -limit), limit), min(max(cmd.tau2, -limit), limit))
        pos_err[k] = math.hypot(xm - ref.x_m, ym - ref.y_m)
        head_err[k] = th - ref.theta
        torques[k] = (cmd.tau1, cmd.tau2)
        saturated[k] = cmd.saturated
        for key, value in cmd.diagnostics.items():
            diagnostics.setdefault(key, []).append(value)
        for i in range(substeps):
            x = model.rk4_step(t + i * dt / substeps, x, tau, dt / substeps)
    return ClosedLoopRun(t=times, position_error=pos_err, heading_error=head_err,
                         torques=torques, saturated=saturated,
                         diagnostics={k: np.asarray(v) for k, v in diagnostics.items()})
