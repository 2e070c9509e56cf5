"""Baseline: Kanayama's kinematic law and per-wheel velocity PI loops (diff_drive style).

As ROS 2's ``diff_drive_controller`` with velocity-controlled wheels: the kinematic law
(:mod:`controller.laws.kinematic`) gives (v_c, omega_c), inverse kinematics gives wheel
speeds w_i = (v_c -/+ b omega_c) / r, and one PI loop per wheel turns the speed error into
torque, tau_i = Kp (w_i - phi_i') + Ki ∫ (w_i - phi_i') dt, with no model feed-forward.

PI design (:func:`design_pi_gains`): each wheel sees the diagonal inertia J of the
wheel-space mass matrix T^T M T (0.105 kg m² nominal). For a crossover omega_c and an
integral corner omega_i::

    Kp = J omega_c,   Ki = Kp omega_i

:func:`wheel_loop_margins` checks the gain and phase margins with python-control on the
common and differential wheel modes, including the drive's torque lag and 1.5 control
periods of delay (computation + zero-order hold, Padé). Anti wind-up: the integrator holds
while the torque saturates in the direction of the error.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

from controller.laws.base import Command, Measurement, TrackingController, mass_matrix
from controller.laws.kinematic import KINEMATIC_OPTIONS, kanayama, tracking_errors
from controller.trajectories import Reference
from drivers.robot import DriveSpec, RobotParams

PI_OPTIONS: dict[str, float] = {
    "crossover_rad_s": 40.0,  # wheel speed loop crossover [rad/s]
    "integral_corner_rad_s": 8.0,  # PI zero [rad/s]
}


def wheel_inertias(params: RobotParams) -> tuple[float, float]:
    """Return (J_diag, J_coupling) of the wheel-space mass matrix T^T M T [kg m²].

    With theta = r (phi2 - phi1) / (2 b), both diagonal entries are equal; the common mode
    (both wheels forward) has inertia J_diag + J_coupling, the differential J_diag - J_coupling.
    """
    m11, m12, m22 = mass_matrix(params)
    k = params.r / (2.0 * params.b)
    return m11 - 2.0 * k * m12 + k * k * m22, k * m12 - k * k * m22


def design_pi_gains(params: RobotParams, crossover_rad_s: float,
                    integral_corner_rad_s: float) -> tuple[float, float]:
    """Return (Kp [N m s/rad], Ki [N m/rad]) for the wheel inertia of ``params``."""
    kp = wheel_inertias(params)[0] * crossover_rad_s
    return kp, kp * integral_corner_rad_s


def wheel_loop_margins(params: RobotParams, drive: DriveSpec, period_s: float,
                       kp: float, ki: float) -> dict[str, tuple[float, float, float]]:
    """Return {mode: (gain margin [dB], phase margin [deg], crossover [rad/s])}.

    Modes "common" and "differential"; the loop is C(s) P(s) with C = Kp + Ki / s and
    P = e^(-1.5 T s) / ((J s + viscous)(T_lag s + 1)), e^(-s tau) by a 3rd-order Padé.
    """
    import control  # only for design and reports; the loop itself never needs it
    import numpy as np

    j_diag, j_cross = wheel_inertias(params)
    pi = control.tf([kp, ki], [1.0, 0.0])
    num, den = control.pade(1.5 * period_s, 3)
    delay = control.tf(num, den)
    lag = control.tf([1.0], [drive.torque_lag_s, 1.0]) if drive.torque_lag_s > 0 else 1
    result = {}
    for mode, inertia in (("common", j_diag + j_cross), ("differential", j_diag - j_cross)):
        loop = pi * control.tf([1.0], [inertia, drive.viscous_Nms]) * lag * delay
        gm, pm, _, wc = control.margin(loop)
        result[mode] = (float(20.0 * np.log10(gm)), float(pm), float(wc))
    return result


class KanayamaPI(TrackingController):
    """Kanayama's law plus per-wheel velocity PI; see the module docstring."""

    OPTIONS: ClassVar[Mapping[str, float]] = {**KINEMATIC_OPTIONS, **PI_OPTIONS}

    def __init__(self, nominal: RobotParams, drive: DriveSpec, period_s: float,
                 options: Mapping[str, Any] | None = None, *, name: str | None = None) -> None:
        super().__init__(nominal, drive, period_s, options, name=name)
        self.kp, self.ki = design_pi_gains(nominal, self.gains["crossover_rad_s"],
                                           self.gains["integral_corner_rad_s"])

    def reset(self) -> None:
        """Empty the PI integrators."""
        self._integral = [0.0, 0.0]

    def update(self, meas: Measurement, ref: Reference) -> Command:
        """Return the PI torques for ``meas`` and ``ref``."""
        p = self.nominal
        errors = tracking_errors(meas, ref)
        v_c, omega_c = kanayama(errors, ref.v, ref.omega, self.gains)
        limit = self.drive.max_speed_rad_s
        wanted = [min(max(w, -limit), limit)
                  for w in ((v_c - p.b * omega_c) / p.r, (v_c + p.b * omega_c) / p.r)]
        speed_error = [wanted[0] - meas.phi1_dot, wanted[1] - meas.phi2_dot]
        raw = [self.kp * e + self.ki * i for e, i in zip(speed_error, self._integral)]
        tau1, tau2, saturated = self.limit_torques(raw[0], raw[1])
        for i, (tau, error) in enumerate(zip((tau1, tau2), speed_error)):
            if tau == raw[i] or (raw[i] > tau) != (error > 0.0):
                self._integral[i] += error * self.period_s
        return Command(tau1=tau1, tau2=tau2, saturated=saturated, phi1_c=ref.phi1_r,
                       theta_c=ref.theta,
                       diagnostics={"e1": errors[0], "e2": errors[1], "e3": errors[2],
                                    "w1_c": wanted[0], "w2_c": wanted[1],
                                    "i1": self._integral[0], "i2": self._integral[1]})
