"""Truth dynamics: the reduced Appell equations in the privileged coordinates (phi1, theta).

State vector (SI units, ``world`` frame), in this order::

    x = (x1, y1, theta, phi1, phi2, phi1_dot, theta_dot)

where (x1, y1) is the centre of wheel 1 (the left wheel), theta the heading, phi1 and phi2
the wheel angles. Inputs ``u = (tau1, tau2)`` are the motor torques on the wheels [N m]; the
wheel friction of :class:`WheelFriction` is subtracted inside :meth:`ReducedAppellModel.
derivative`, so the equations see the net torques ``tau_i - f(phi_i_dot)``. The equations
of motion (the paper; docs/model.md)::

    [ a1 r²   a1 b r ] [phi1_ddot ]   [ -a2 r theta_dot²        ]   [ tau1 + tau2  ]
    [ a1 b r  a3     ] [theta_ddot] + [  a2 r phi1_dot theta_dot ] = [ (2b/r) tau2  ]

and the kinematics x1' = r phi1' cos(theta), y1' = r phi1' sin(theta),
r phi2' = r phi1' + 2 b theta'. The mass matrix M is constant and the velocity term is
C(q') q' with C skew-symmetric, so dT/dt = tau1 phi1' + tau2 phi2' (net torques).

Written for the axle midpoint (speed v = r phi1' + b theta', yaw inertia about the midpoint
I_mid = a3 - a1 b²) the same equations read::

    a1 v'           = (tau1 + tau2) / r + a2 theta_dot²
    I_mid theta_dd  = b (tau2 - tau1) / r - a2 v theta_dot

which is how the special cases in ``tests/test_dynamics.py`` and ``docs/model.md`` are derived.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from drivers.robot import DriveSpec, RobotParams

STATE_NAMES = ("x1", "y1", "theta", "phi1", "phi2", "phi1_dot", "theta_dot")
COORDINATE_NAMES = (
    "x1", "y1", "x2", "y2", "x3", "y3", "theta1", "theta2", "theta3", "phi1", "phi2",
)


@dataclass(frozen=True)
class WheelFriction:
    """Friction torque of one wheel's bearing and gearbox, the same law on each wheel.

    ``f(phi_dot) = viscous_Nms phi_dot + coulomb_Nm tanh(phi_dot / coulomb_vel_rad_s)`` [N m],
    opposing the motor torque. The default is frictionless.
    """

    #: viscous coefficient [N m s/rad]
    viscous_Nms: float = 0.0
    #: Coulomb level [N m]
    coulomb_Nm: float = 0.0
    #: velocity scale of the smooth (tanh) Coulomb term [rad/s]
    coulomb_vel_rad_s: float = 0.05

    @classmethod
    def from_drive(cls, drive: DriveSpec) -> WheelFriction:
        """Return the friction law a :class:`~drivers.robot.DriveSpec` describes."""
        return cls(drive.viscous_Nms, drive.coulomb_Nm, drive.coulomb_vel_rad_s)

    def torque(self, phi_dot: float) -> float:
        """Return the friction torque [N m] at wheel speed ``phi_dot`` [rad/s]."""
        return self.viscous_Nms * phi_dot + self.coulomb_Nm * math.tanh(
            phi_dot / self.coulomb_vel_rad_s
        )


@dataclass(frozen=True)
class ReducedAppellModel:
    """The reduced Appell equations of one robot, with the inverse mass matrix cached.

    :param params: true masses and geometry
    :param friction: wheel friction subtracted from the motor torques (default: none)
    """

    params: RobotParams
    friction: WheelFriction = field(default_factory=WheelFriction)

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
        """Return (phi1_ddot, theta_ddot) [rad/s²] for *net* wheel torques [N m]."""
        p = self.params
        i11, i12, i22 = self._inv  # type: ignore[attr-defined]
        f1 = tau1 + tau2 + p.a2 * p.r * theta_dot * theta_dot
        f2 = (2.0 * p.b / p.r) * tau2 - p.a2 * p.r * phi1_dot * theta_dot
        return i11 * f1 + i12 * f2, i12 * f1 + i22 * f2

    def net_torques(
        self, phi1_dot: float, theta_dot: float, tau1: float, tau2: float
    ) -> tuple[float, float]:
        """Return the net wheel torques [N m]: motor torques minus :attr:`friction`."""
        phi2_dot = phi1_dot + (2.0 * self.params.b / self.params.r) * theta_dot
        return tau1 - self.friction.torque(phi1_dot), tau2 - self.friction.torque(phi2_dot)

    def derivative(
        self, t: float, x: Sequence[float], u: Sequence[float]
    ) -> tuple[float, float, float, float, float, float, float]:
        """Return dx/dt for state ``x`` (see module docstring) and motor torques ``u`` [N m].

        Argument order follows python-control's update functions, ``(t, x, u)``.
        """
        p = self.params
        theta, phi1_dot, theta_dot = x[2], x[5], x[6]
        v1 = p.r * phi1_dot
        phi2_dot = phi1_dot + (2.0 * p.b / p.r) * theta_dot
        fr = self.friction
        tau1 = u[0] - fr.viscous_Nms * phi1_dot - fr.coulomb_Nm * math.tanh(
            phi1_dot / fr.coulomb_vel_rad_s
        )
        tau2 = u[1] - fr.viscous_Nms * phi2_dot - fr.coulomb_Nm * math.tanh(
            phi2_dot / fr.coulomb_vel_rad_s
        )
        phi1_ddot, theta_ddot = self.accelerations(phi1_dot, theta_dot, tau1, tau2)
        return (
            v1 * math.cos(theta),
            v1 * math.sin(theta),
            theta_dot,
            phi1_dot,
            phi2_dot,
            phi1_ddot,
            theta_ddot,
        )

    def rk4_step(self, t: float, x: Sequence[float], u: Sequence[float], dt: float) -> list[float]:
        """Advance ``x`` by ``dt`` seconds with one classical Runge–Kutta step, u held.

        The same step as four calls of :meth:`derivative`, unrolled on plain floats (about
        three times faster). RK4 preserves linear invariants, so r phi2 - r phi1 - 2 b theta
        stays constant to rounding; :func:`project_phi2` removes even that.
        """
        p = self.params
        fr = self.friction
        i11, i12, i22 = self._inv  # type: ignore[attr-defined]
        r, k, a2r = p.r, 2.0 * p.b / p.r, p.a2 * p.r
        cv, cc, inv_vc = fr.viscous_Nms, fr.coulomb_Nm, 1.0 / fr.coulomb_vel_rad_s
        tanh, cos, sin = math.tanh, math.cos, math.sin
        u1, u2 = u[0], u[1]
        x1, y1, th, ph1, ph2, w1, w2 = x[0], x[1], x[2], x[3], x[4], x[5], x[6]

        # the accelerations of each stage (of :meth:`derivative`, friction included)
        # written out four times: a nested function's calls were a fifth of the step
        h = 0.5 * dt
        # stage 1
        th1, w1a, w2a = th, w1, w2
        v2 = w1a + k * w2a
        t1 = u1 - cv * w1a - cc * tanh(w1a * inv_vc)
        t2 = u2 - cv * v2 - cc * tanh(v2 * inv_vc)
        f1 = t1 + t2 + a2r * w2a * w2a
        f2 = k * t2 - a2r * w1a * w2a
        dw1a, dw2a = i11 * f1 + i12 * f2, i12 * f1 + i22 * f2
        # stage 2
        th2, w1b, w2b = th + h * w2a, w1 + h * dw1a, w2 + h * dw2a
        v2 = w1b + k * w2b
        t1 = u1 - cv * w1b - cc * tanh(w1b * inv_vc)
        t2 = u2 - cv * v2 - cc * tanh(v2 * inv_vc)
        f1 = t1 + t2 + a2r * w2b * w2b
        f2 = k * t2 - a2r * w1b * w2b
        dw1b, dw2b = i11 * f1 + i12 * f2, i12 * f1 + i22 * f2
        # stage 3
        th3, w1c, w2c = th + h * w2b, w1 + h * dw1b, w2 + h * dw2b
        v2 = w1c + k * w2c
        t1 = u1 - cv * w1c - cc * tanh(w1c * inv_vc)
        t2 = u2 - cv * v2 - cc * tanh(v2 * inv_vc)
        f1 = t1 + t2 + a2r * w2c * w2c
        f2 = k * t2 - a2r * w1c * w2c
        dw1c, dw2c = i11 * f1 + i12 * f2, i12 * f1 + i22 * f2
        # stage 4
        th4, w1d, w2d = th + dt * w2c, w1 + dt * dw1c, w2 + dt * dw2c
        v2 = w1d + k * w2d
        t1 = u1 - cv * w1d - cc * tanh(w1d * inv_vc)
        t2 = u2 - cv * v2 - cc * tanh(v2 * inv_vc)
        f1 = t1 + t2 + a2r * w2d * w2d
        f2 = k * t2 - a2r * w1d * w2d
        dw1d, dw2d = i11 * f1 + i12 * f2, i12 * f1 + i22 * f2
        s = dt / 6.0
        v1a, v1b, v1c, v1d = r * w1a, r * w1b, r * w1c, r * w1d
        dph1 = w1a + 2.0 * w1b + 2.0 * w1c + w1d
        dth = w2a + 2.0 * w2b + 2.0 * w2c + w2d
        return [
            x1 + s * (v1a * cos(th1) + 2.0 * v1b * cos(th2) + 2.0 * v1c * cos(th3)
                      + v1d * cos(th4)),
            y1 + s * (v1a * sin(th1) + 2.0 * v1b * sin(th2) + 2.0 * v1c * sin(th3)
                      + v1d * sin(th4)),
            th + s * dth,
            ph1 + s * dph1,
            ph2 + s * (dph1 + k * dth),
            w1 + s * (dw1a + 2.0 * dw1b + 2.0 * dw1c + dw1d),
            w2 + s * (dw2a + 2.0 * dw2b + 2.0 * dw2c + dw2d),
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


def phi2_offset(x: Sequence[float], params: RobotParams) -> float:
    """Return c = phi2 - phi1 - (2b/r) theta [rad], the integral of constraint (5)."""
    return x[4] - x[3] - (2.0 * params.b / params.r) * x[2]


def project_phi2(x: list[float], offset: float, params: RobotParams) -> None:
    """Set ``x[4]`` so that constraint (5), r phi2 = r phi1 + 2 b theta + r c, holds exactly."""
    x[4] = offset + x[3] + (2.0 * params.b / params.r) * x[2]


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
