"""Fierro–Lewis backstepping: Kanayama's velocities into computed torque on the nominal model.

Fierro & Lewis (1997), "Control of a nonholonomic mobile robot: backstepping kinematics into
dynamics". The kinematic law (:mod:`controller.laws.kinematic`) gives (v_c, omega_c); in the
privileged coordinates q_d' = ((v_c - b omega_c) / r, omega_c) and, with its analytic rate
q_d'', the torque is computed on the nominal reduced Appell model (not adapted)::

    f = M (q_d'' + K4 (q_d' - q'))  + c(q'),    K4 = k4 I  [1/s]

then mapped to (tau1, tau2) and limited.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

from controller.laws.base import Command, Measurement, TrackingController, inverse_dynamics
from controller.laws.kinematic import KINEMATIC_OPTIONS, kanayama, kanayama_rate, tracking_errors
from controller.trajectories import Reference


class Backstepping(TrackingController):
    """Fierro–Lewis backstepping with computed torque; see the module docstring."""

    OPTIONS: ClassVar[Mapping[str, float]] = {**KINEMATIC_OPTIONS, "k4": 20.0}

    def reset(self) -> None:
        """Nothing to forget: the law is static."""

    def update(self, meas: Measurement, ref: Reference) -> Command:
        """Return the computed torques for ``meas`` and ``ref``."""
        p, g = self.nominal, self.gains
        errors = tracking_errors(meas, ref)
        v_c, omega_c = kanayama(errors, ref.v, ref.omega, g)
        v = p.r * meas.phi1_dot + p.b * meas.theta_dot
        a_r = p.r * ref.phi1_ddot_r + p.b * ref.theta_ddot_r
        dv_c, domega_c = kanayama_rate(errors, ref.v, ref.omega, a_r, ref.theta_ddot_r,
                                       v, meas.theta_dot, g)
        qd_dot = ((v_c - p.b * omega_c) / p.r, omega_c)
        qd_ddot = ((dv_c - p.b * domega_c) / p.r, domega_c)
        k4 = g["k4"]
        u1 = qd_ddot[0] + k4 * (qd_dot[0] - meas.phi1_dot)
        u2 = qd_ddot[1] + k4 * (qd_dot[1] - meas.theta_dot)
        f1, f2 = inverse_dynamics(p, meas.phi1_dot, meas.theta_dot, u1, u2)
        tau1, tau2, saturated = self.limit_torques(*self.wheel_torques(f1, f2))
        return Command(tau1=tau1, tau2=tau2, saturated=saturated, phi1_c=ref.phi1_r,
                       theta_c=ref.theta,
                       diagnostics={"e1": errors[0], "e2": errors[1], "e3": errors[2],
                                    "v_c": v_c, "omega_c": omega_c})
