"""Kanayama's kinematic tracking law for the axle midpoint, shared by the baselines.

Kanayama, Kimura, Miyazaki & Noguchi (1990), "A stable tracking control method for an
autonomous mobile robot". With the error in the robot frame (``base_link``)::

    e1 =  cos(theta)(x_r - x) + sin(theta)(y_r - y)     along track [m]
    e2 = -sin(theta)(x_r - x) + cos(theta)(y_r - y)     cross track [m]
    e3 = theta_r - theta                                 heading [rad]
    v_c     = v_r cos e3 + k_x e1                        [m/s]
    omega_c = omega_r + v_r (k_y e2 + k_theta sin e3)    [rad/s]

Lyapunov-stable for v_r > 0 and positive gains; the linearised cross-track error has
natural frequency v_r sqrt(k_y) and damping k_theta / (2 sqrt(k_y)).
"""

from __future__ import annotations

import math

from controller.laws.base import Measurement
from controller.trajectories import Reference

#: gains and defaults: 1 rad/s along track, cross-track 1.5 rad/s at 0.3 m/s, damping 1
KINEMATIC_OPTIONS: dict[str, float] = {
    "k_x": 1.0,  # [1/s]
    "k_y": 25.0,  # [1/m²]
    "k_theta": 10.0,  # [1/m]
}


def tracking_errors(meas: Measurement, ref: Reference) -> tuple[float, float, float]:
    """Return (e1 [m], e2 [m], e3 [rad]) of the midpoint in the robot frame."""
    dx, dy = ref.x_m - meas.x, ref.y_m - meas.y
    sn, cs = math.sin(meas.theta), math.cos(meas.theta)
    return cs * dx + sn * dy, -sn * dx + cs * dy, ref.theta - meas.theta


def kanayama(errors: tuple[float, float, float], v_r: float, omega_r: float,
             gains: dict[str, float]) -> tuple[float, float]:
    """Return (v_c [m/s], omega_c [rad/s]) of Kanayama's law for the given errors."""
    e1, e2, e3 = errors
    return (v_r * math.cos(e3) + gains["k_x"] * e1,
            omega_r + v_r * (gains["k_y"] * e2 + gains["k_theta"] * math.sin(e3)))


def kanayama_rate(errors: tuple[float, float, float], v_r: float, omega_r: float,
                  a_r: float, alpha_r: float, v: float, omega: float,
                  gains: dict[str, float]) -> tuple[float, float]:
    """Return (v_c', omega_c') [m/s², rad/s²] along the motion (v, omega) of the robot.

    Uses the error dynamics e1' = omega e2 - v + v_r cos e3, e2' = -omega e1 + v_r sin e3,
    e3' = omega_r - omega, with a_r, alpha_r the reference's accelerations.
    """
    e1, e2, e3 = errors
    de1 = omega * e2 - v + v_r * math.cos(e3)
    de2 = -omega * e1 + v_r * math.sin(e3)
    de3 = omega_r - omega
    kx, ky, kt = gains["k_x"], gains["k_y"], gains["k_theta"]
    return (a_r * math.cos(e3) - v_r * math.sin(e3) * de3 + kx * de1,
            alpha_r + a_r * (ky * e2 + kt * math.sin(e3))
            + v_r * (ky * de2 + kt * math.cos(e3) * de3))
