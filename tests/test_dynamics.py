"""Verification of the truth dynamics (plant_emulator.dynamics).

Special cases follow from the equations written for the axle midpoint (speed
v = r phi1' + b theta', yaw inertia I_mid = a3 - a1 b²; see the module docstring)::

    a1 v'          = (tau1 + tau2) / r + a2 theta_dot²
    I_mid theta_dd = b (tau2 - tau1) / r - a2 v theta_dot

* Equal torques: theta_dd = -a2 v theta_dot / I_mid, independent of the torque. theta_dot = 0
  is invariant, so a robot that starts without yaw rate drives straight for any d; one that
  starts turning keeps its yaw rate only if d = 0, and with d > 0 and v > 0 the yaw decays.
* Opposite torques (tau2 = -tau1 = tau): a1 v' = a2 theta_dot². With d = 0 the midpoint stays
  put and the robot spins about it with theta_dd = 2 b tau / (r I_mid), wheel 1 on a circle of
  radius b around it; with d > 0 the offset centre of mass pushes the midpoint forward.
"""

from __future__ import annotations

import dataclasses
import math

import control
import numpy as np
import pytest

from drivers.robot import DriveSpec, RobotParams
from plant_emulator.dynamics import (
    ReducedAppellModel,
    WheelFriction,
    midpoint_pose,
    phi2_offset,
    project_phi2,
    state_from_midpoint,
)

PARAMS = RobotParams()
FRICTION = WheelFriction.from_drive(DriveSpec())
DT = 0.25e-3  # RK4 substep: 1 kHz control, 4 substeps [s]


def i_mid(p: RobotParams) -> float:
    """Yaw inertia about the axle midpoint [kg m²]."""
    return p.a3 - p.a1 * p.b**2


def simulate(
    model: ReducedAppellModel, x0: list[float], torques: np.ndarray, steps_per_row: int
) -> np.ndarray:
    """Integrate with rk4_step, holding each row of ``torques`` for ``steps_per_row`` steps.

    Returns the states at the start and after every row, shape (len(torques) + 1, 7).
    """
    x = list(x0)
    offset = phi2_offset(x, model.params)
    out = [list(x)]
    t = 0.0
    for u in torques:
        for _ in range(steps_per_row):
            x = model.rk4_step(t, x, (float(u[0]), float(u[1])), DT)
            project_phi2(x, offset, model.params)
            t += DT
        out.append(list(x))
    return np.array(out)


def textbook_rk4(model: ReducedAppellModel, x: list[float], u: tuple[float, float],
                 dt: float) -> list[float]:
    """Classical RK4 on model.derivative, written out (the oracle of the unrolled step)."""
    def add(a: list[float], k: tuple[float, ...], h: float) -> list[float]:
        return [ai + h * ki for ai, ki in zip(a, k)]

    k1 = model.derivative(0.0, x, u)
    k2 = model.derivative(0.5 * dt, add(x, k1, 0.5 * dt), u)
    k3 = model.derivative(0.5 * dt, add(x, k2, 0.5 * dt), u)
    k4 = model.derivative(dt, add(x, k3, dt), u)
    return [xi + dt / 6.0 * (a + 2 * b + 2 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4)]


def test_unrolled_rk4_step_equals_textbook_rk4_on_derivative() -> None:
    model = ReducedAppellModel(PARAMS, FRICTION)
    rng = np.random.default_rng(1)
    for _ in range(50):
        x = rng.normal(size=7).tolist()
        u = tuple(rng.uniform(-5.0, 5.0, size=2).tolist())
        fast = model.rk4_step(0.0, x, u, 1e-3)
        slow = textbook_rk4(model, x, u, 1e-3)  # type: ignore[arg-type]
        np.testing.assert_allclose(fast, slow, rtol=1e-13, atol=1e-13)


def test_velocity_term_does_no_work() -> None:
    """q'ᵀ C(q') q' = 0: the skew-symmetry that gives dT/dt = tau1 phi1' + tau2 phi2'."""
    model = ReducedAppellModel(PARAMS)
    (m11, m12), (_, m22) = model.mass_matrix()
    for w1, w2 in [(3.0, 0.7), (-12.0, 2.0), (0.1, -4.0)]:
        a1, a2 = model.accelerations(w1, w2, 0.0, 0.0)
        dT_dt = w1 * (m11 * a1 + m12 * a2) + w2 * (m12 * a1 + m22 * a2)
        assert dT_dt == pytest.approx(0.0, abs=1e-12)


def test_kinetic_energy_change_equals_work_of_torques() -> None:
    """Ideal case: with torques held per period, W = sum tau . delta phi exactly."""
    model = ReducedAppellModel(PARAMS)
    t = np.arange(2000) * 1e-3  # 2 s at 1 kHz
    rng = np.random.default_rng(7)
    torques = np.column_stack([2.0 + 1.5 * np.sin(4.4 * t), 2.5 + 1.5 * np.cos(3.1 * t)])
    torques += rng.uniform(-0.5, 0.5, size=torques.shape)
    x0 = state_from_midpoint(0.0, 0.0, 0.3, PARAMS)
    states = simulate(model, x0, torques, steps_per_row=4)
    work = float(np.sum(torques[:, 0] * np.diff(states[:, 3])
                        + torques[:, 1] * np.diff(states[:, 4])))
    delta_t = model.kinetic_energy(states[-1].tolist()) - model.kinetic_energy(x0)
    assert abs(delta_t) > 1.0  # the test moves the robot
    assert delta_t == pytest.approx(work, abs=1e-9)


def midpoint_form_update(t: float, z: np.ndarray, u: np.ndarray, params: dict) -> np.ndarray:
    """Independent model for python-control: the midpoint (Newton–Euler) form of the equations.

    z = (xm, ym, theta, phi1, phi2, v, omega): axle midpoint position [m], heading [rad], wheel
    angles [rad], midpoint speed [m/s], yaw rate [rad/s]; u = motor torques [N m].
    """
    p: RobotParams = params["robot"]
    fr: WheelFriction = params["friction"]
    _, _, theta, _, _, v, omega = z
    w1, w2 = (v - p.b * omega) / p.r, (v + p.b * omega) / p.r
    tau1 = u[0] - fr.viscous_Nms * w1 - fr.coulomb_Nm * np.tanh(w1 / fr.coulomb_vel_rad_s)
    tau2 = u[1] - fr.viscous_Nms * w2 - fr.coulomb_Nm * np.tanh(w2 / fr.coulomb_vel_rad_s)
    m_d = p.m_c * p.d
    return np.array([
        v * np.cos(theta),
        v * np.sin(theta),
        omega,
        w1,
        w2,
        ((tau1 + tau2) / p.r + m_d * omega**2) / p.a1,
        (p.b * (tau2 - tau1) / p.r - m_d * v * omega) / i_mid(p),
    ])


def test_rk4_agrees_with_python_control_solve_ivp() -> None:
    """Same piecewise-constant torques, friction on; solve_ivp at rtol 1e-11 on the midpoint form."""
    model = ReducedAppellModel(PARAMS, FRICTION)
    rng = np.random.default_rng(3)
    segments = rng.uniform(-2.0, 4.0, size=(20, 2))  # 20 x 0.1 s
    x0 = state_from_midpoint(0.2, -0.1, 0.4, PARAMS)
    x0[5], x0[6] = 5.0, -0.5
    ours = simulate(model, x0, segments, steps_per_row=400)

    system = control.nlsys(midpoint_form_update, inputs=2, states=7,
                           params={"robot": PARAMS, "friction": FRICTION})
    xm, ym, _ = midpoint_pose(x0, PARAMS)
    z = np.array([xm, ym, x0[2], x0[3], x0[4], PARAMS.r * x0[5] + PARAMS.b * x0[6], x0[6]])
    for u in segments:
        response = control.input_output_response(
            system, [0.0, 0.1], np.column_stack([u, u]), z,
            solve_ivp_kwargs={"rtol": 1e-11, "atol": 1e-12})
        z = response.states[:, -1]
    xm, ym, theta, phi1, phi2, v, omega = z
    theirs = [xm - PARAMS.b * math.sin(theta), ym + PARAMS.b * math.cos(theta), theta, phi1,
              phi2, (v - PARAMS.b * omega) / PARAMS.r, omega]
    assert abs(ours[-1][3]) > 10.0  # the wheels turned
    np.testing.assert_allclose(ours[-1][:5], theirs[:5], rtol=0, atol=1e-9)  # m, rad
    np.testing.assert_allclose(ours[-1][5:], theirs[5:], rtol=0, atol=1e-9)  # rad/s


def test_reconstructed_coordinates_satisfy_holonomic_constraints() -> None:
    model = ReducedAppellModel(PARAMS, FRICTION)
    rng = np.random.default_rng(11)
    x0 = state_from_midpoint(1.0, 2.0, -2.5, PARAMS)
    c0 = phi2_offset(x0, PARAMS)
    states = simulate(model, x0, rng.uniform(-5.0, 5.0, size=(500, 2)), steps_per_row=4)
    for x in states:
        q = model.coordinates(x.tolist())
        theta = q["theta1"]
        assert q["theta2"] == theta and q["theta3"] == theta
        assert math.hypot(q["x2"] - q["x1"], q["y2"] - q["y1"]) == pytest.approx(2 * PARAMS.b,
                                                                                abs=1e-12)
        xm, ym = 0.5 * (q["x1"] + q["x2"]), 0.5 * (q["y1"] + q["y2"])
        assert q["x3"] - xm == pytest.approx(PARAMS.d * math.cos(theta), abs=1e-12)
        assert q["y3"] - ym == pytest.approx(PARAMS.d * math.sin(theta), abs=1e-12)
        assert phi2_offset(x.tolist(), PARAMS) == pytest.approx(c0, abs=1e-12)


def test_wheels_roll_without_sliding_to_integrator_accuracy() -> None:
    """Central differences of the wheel centres: lateral speed 0, forward speed r phi_i'."""
    model = ReducedAppellModel(PARAMS, FRICTION)
    x0 = state_from_midpoint(0.0, 0.0, 1.0, PARAMS)
    x0[5], x0[6] = 8.0, 1.0
    # constant torques: a torque step would put a kink in the velocity under the stencil
    states = simulate(model, x0, np.tile([1.0, 4.0], (4000, 1)), steps_per_row=1)
    q = [model.coordinates(x.tolist()) for x in states]
    k = 2.0 * PARAMS.b / PARAMS.r
    worst = 0.0
    for i in range(1, len(q) - 1):
        theta, w1, w2 = states[i][2], states[i][5], states[i][5] + k * states[i][6]
        for wheel, phi_dot in (("1", w1), ("2", w2)):
            vx = (q[i + 1]["x" + wheel] - q[i - 1]["x" + wheel]) / (2 * DT)
            vy = (q[i + 1]["y" + wheel] - q[i - 1]["y" + wheel]) / (2 * DT)
            lateral = -vx * math.sin(theta) + vy * math.cos(theta)
            forward = vx * math.cos(theta) + vy * math.sin(theta)
            worst = max(worst, abs(lateral), abs(forward - PARAMS.r * phi_dot))
    assert max(abs(states[:, 5])) > 5.0
    assert worst < 1e-7  # m/s; central differences are O(DT²)


@pytest.mark.parametrize("friction", [WheelFriction(), FRICTION], ids=["ideal", "friction"])
def test_equal_torques_from_rest_drive_straight(friction: WheelFriction) -> None:
    model = ReducedAppellModel(PARAMS, friction)
    heading = 0.7
    x0 = state_from_midpoint(0.5, 0.5, heading, PARAMS)
    states = simulate(model, x0, np.full((1000, 2), 2.0), steps_per_row=4)
    assert np.max(np.abs(states[:, 2] - heading)) < 1e-12
    assert np.max(np.abs(states[:, 6])) < 1e-12
    np.testing.assert_allclose(states[:, 3], states[:, 4], atol=1e-9)
    xm, ym, _ = midpoint_pose(states[-1].tolist(), PARAMS)
    lateral = -(xm - 0.5) * math.sin(heading) + (ym - 0.5) * math.cos(heading)
    assert abs(lateral) < 1e-12
    if friction == WheelFriction():
        travel = (xm - 0.5) * math.cos(heading) + (ym - 0.5) * math.sin(heading)
        assert travel == pytest.approx(2.0 * 1.0**2 / (PARAMS.a1 * PARAMS.r), rel=1e-9)


def test_equal_torques_set_yaw_acceleration_by_cg_offset_alone() -> None:
    """theta_dd = -a2 v theta_dot / I_mid for tau1 = tau2, whatever the torque."""
    model = ReducedAppellModel(PARAMS)
    rng = np.random.default_rng(2)
    for _ in range(20):
        w1, w2, tau = rng.uniform(-10, 10), rng.uniform(-3, 3), rng.uniform(-5, 5)
        _, theta_dd = model.accelerations(w1, w2, tau, tau)
        v = PARAMS.r * w1 + PARAMS.b * w2
        assert theta_dd == pytest.approx(-PARAMS.a2 * v * w2 / i_mid(PARAMS), abs=1e-12)


@pytest.mark.parametrize("d, decays", [(0.0, False), (0.25, True)])
def test_equal_torques_keep_yaw_rate_only_without_cg_offset(d: float, decays: bool) -> None:
    params = dataclasses.replace(PARAMS, d=d)
    model = ReducedAppellModel(params)
    x0 = state_from_midpoint(0.0, 0.0, 0.0, params)
    x0[5], x0[6] = 10.0, 0.5  # forward at 1 m/s while turning
    states = simulate(model, x0, np.full((1000, 2), 1.0), steps_per_row=4)
    if decays:
        assert states[-1][6] < 0.5 * x0[6]
        assert np.all(np.diff(states[:, 6]) < 0.0)
    else:
        assert np.max(np.abs(states[:, 6] - x0[6])) < 1e-12


def test_opposite_torques_spin_about_fixed_midpoint_without_cg_offset() -> None:
    params = dataclasses.replace(PARAMS, d=0.0)
    model = ReducedAppellModel(params)
    tau, theta0 = 1.5, 0.2
    x0 = state_from_midpoint(1.0, -1.0, theta0, params)
    states = simulate(model, x0, np.tile([-tau, tau], (1000, 1)), steps_per_row=4)  # 1 s
    alpha = 2.0 * params.b * tau / (params.r * i_mid(params))
    for x in states[::100]:
        xm, ym, _ = midpoint_pose(x.tolist(), params)
        assert math.hypot(xm - 1.0, ym + 1.0) < 1e-12
    assert states[-1][2] == pytest.approx(theta0 + 0.5 * alpha * 1.0**2, rel=1e-12)
    np.testing.assert_allclose(states[:, 3], -states[:, 4] + x0[3] + x0[4], atol=1e-10)


def test_opposite_torques_with_cg_ahead_push_midpoint_forward() -> None:
    """a1 v' = a2 theta_dot², so v = (a2 / a1) integral of theta_dot² dt > 0."""
    model = ReducedAppellModel(PARAMS)
    x0 = state_from_midpoint(0.0, 0.0, 0.0, PARAMS)
    states = simulate(model, x0, np.tile([-1.5, 1.5], (1000, 1)), steps_per_row=4)
    v = PARAMS.r * states[:, 5] + PARAMS.b * states[:, 6]
    assert np.all(np.diff(v) >= 0.0) and v[-1] > 0.05
    integral = float(np.sum(0.5 * (states[1:, 6] ** 2 + states[:-1, 6] ** 2)) * 4 * DT)
    assert v[-1] == pytest.approx(PARAMS.a2 / PARAMS.a1 * integral, rel=1e-4)
