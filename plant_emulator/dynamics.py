"""Truth dynamics: the reduced Appell equations in the privileged coordinates (phi1, theta).

State vector (SI units, ``world`` frame), in this order::

    x = (x1, y1, theta, phi1, phi2, phi1_dot, theta_dot)

where (x1, y1) is the centre of wheel 1 (the left wheel), theta the heading, phi1 and phi2
the wheel angles. Inputs ``u = (tau1, tau2)`` are the net torques on the wheels [N m]
(motor torque minus friction). The equations of motion (DESIGN.md, from the paper)::

    [ a1 r²   a1 b r ] [phi1_ddot ]   [ -a2 r theta_dot²        ]   [ tau1 + tau2  ]
    [ a1 b r  a3     ] [theta_ddot] + [  a2 r phi1_dot theta_dot ] = [ (2b/r) tau2  ]

and the kinematics x1' = r phi1' cos(theta), y1' = r phi1' sin(theta),
r phi2' = r phi1' + 2 b theta'. The mass matrix M is constant and the velocity term is
C(q') q' with C skew-symmetric, so dT/dt = tau1 phi1' + tau2 phi2'.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from drivers.robot import RobotParams

STATE_NAMES = ("x1", "y1", "theta", "phi1", "phi2", "phi1_dot", "theta_dot")
COORDINATE_NAMES = (
    "x1", "y1", "x2", "y2", "x3", "y3", "theta1", "theta2", "theta3", "phi1", "phi2",
)


@dataclass(frozen=True)
class ReducedAppellModel:
    """The reduced Appell equations of one robot, with the inverse mass matrix cached.

    :param params: true masses and geometry
    """

    params: RobotParams

    def __post_init__(self) -> None:
        p = self.params
        m11 = p.a1 * p.r**2
        m12 = p.a1 * p.b * p.r
        m22 = p.a3
        det = m11 * m22 - m12 * m12
        object.__setattr__(self, "_inv", (m22 / det, -m12 / det, m11 / det))

    def mass_matrix(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """Return M [[kg m², kg m], [kg m, kg m²]] of the privileged coordinates."""
        p = self.params
        return ((p.a1 * p.r**2, p.a1 * p.b * p.r), (p.a1 * p.b * p.r, p.a3))

    def accelerations(
        self, phi1_dot: float, theta_dot: float, tau1: float, tau2: float
    ) -> tuple[float, float]:
        """Return (phi1_ddot, theta_ddot) [rad/s²] for net wheel torques [N m]."""
        p = self.params
        i11, i12, i22 = self._inv  # type: ignore[attr-defined]
        f1 = tau1 + tau2 + p.a2 * p.r * theta_dot * theta_dot
        f2 = (2.0 * p.b / p.r) * tau2 - p.a2 * p.r * phi1_dot * theta_dot
        return i11 * f1 + i12 * f2, i12 * f1 + i22 * f2

    def derivative(
        self, t: float, x: Sequence[float], u: Sequence[float]
    ) -> tuple[float, float, float, float, float, float, float]:
        """Return dx/dt for state ``x`` (see module docstring) and net torques ``u``.

        Argument order follows python-control's update functions, ``(t, x, u)``.
        """
        p = self.params
        theta, phi1_dot, theta_dot = x[2], x[5], x[6]
        v1 = p.r * phi1_dot
        phi1_ddot, theta_ddot = self.accelerations(phi1_dot, theta_dot, u[0], u[1])
        return (
            v1 * math.cos(theta),
            v1 * math.sin(theta),
            theta_dot,
            phi1_dot,
            phi1_dot + (2.0 * p.b / p.r) * theta_dot,
            phi1_ddot,
            theta_ddot,
        )

    def rk4_step(self, t: float, x: Sequence[float], u: Sequence[float], dt: float) -> list[float]:
        """Advance ``x`` by ``dt`` seconds with one classical Runge–Kutta step, u held."""
        f = self.derivative
        k1 = f(t, x, u)
        x2 = [xi + 0.5 * dt * ki for xi, ki in zip(x, k1)]
        k2 = f(t + 0.5 * dt, x2, u)
        x3 = [xi + 0.5 * dt * ki for xi, ki in zip(x, k2)]
        k3 = f(t + 0.5 * dt, x3, u)
        x4 = [xi + dt * ki for xi, ki in zip(x, k3)]
        k4 = f(t + dt, x4, u)
        return [
            xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d)
            for xi, a, b, c, d in zip(x, k1, k2, k3, k4)
        ]

    def kinetic_energy(self, x: Sequence[float]) -> float:
        """Return T = ½ q'ᵀ M q' [J] for q = (phi1, theta)."""
        (m11, m12), (_, m22) = self.mass_matrix()
        w1, w2 = x[5], x[6]
        return 0.5 * (m11 * w1 * w1 + 2.0 * m12 * w1 * w2 + m22 * w2 * w2)

    def coordinates(self, x: Sequence[float]) -> dict[str, float]:
        """Reconstruct all 11 coordinates from the state; the holonomic constraints hold exactly.

        Returns x1, y1, x2, y2, x3, y3 [m] (wheel 1, wheel 2, body centre of mass), theta1,
        theta2, theta3 [rad] (all equal to theta), phi1, phi2 [rad].
        """
        p = self.params
        x1, y1, theta, phi1, phi2 = x[0], x[1], x[2], x[3], x[4]
        s, c = math.sin(theta), math.cos(theta)
        return {
            "x1": x1,
            "y1": y1,
            "x2": x1 + 2.0 * p.b * s,
            "y2": y1 - 2.0 * p.b * c,
            "x3": x1 + p.b * s + p.d * c,
            "y3": y1 - p.b * c + p.d * s,
            "theta1": theta,
            "theta2": theta,
            "theta3": theta,
            "phi1": phi1,
            "phi2": phi2,
        }


def midpoint_pose(x: Sequence[float], params: RobotParams) -> tuple[float, float, float]:
    """Return the axle midpoint pose (x, y, theta) [m, m, rad] in ``world`` from the state."""
    theta = x[2]
    return x[0] + params.b * math.sin(theta), x[1] - params.b * math.cos(theta), theta


def state_from_midpoint(
    x: float, y: float, theta: float, params: RobotParams, phi1: float = 0.0, phi2: float = 0.0
) -> list[float]:
    """Return a state at rest whose axle midpoint is at (x, y) [m] with heading theta [rad]."""
    return [x - params.b * math.sin(theta), y + params.b * math.cos(theta), theta, phi1, phi2,
            0.0, 0.0]
