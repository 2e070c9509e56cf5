"""The plant facade the CAN node drives: truth dynamics plus emulated devices, one clock.

The node calls :meth:`Plant.advance` to move plant time on by whole RK4 substeps with the
held torque commands, :meth:`Plant.sample` on each SYNC, and forwards torque, NMT and E-stop
frames to :meth:`Plant.command_torque`, :meth:`Plant.nmt` and :meth:`Plant.estop`. In
lock-step, SYNC k > 0 is served by ``advance(scenario.substeps)`` then ``sample(k)``; in real
time the node advances by the substeps its wall clock says have elapsed.

Per substep of ``substep_s`` seconds, in this order: each drive runs its watchdog and lag and
fixes its torque for the substep; one RK4 step integrates the truth (friction inside the
derivative); constraint (5) is projected exactly; plant time moves on; due payloads are
added; the gyro bias walks; the encoder PLLs track the new wheel angles.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.protocol import NodeId
from plant_emulator.devices import (
    Event,
    Gyro,
    MotorDrive,
    NodeStateMachine,
    PoseFix,
    PoseSensor,
    WheelEncoder,
)
from plant_emulator.dynamics import (
    STATE_NAMES,
    ReducedAppellModel,
    WheelFriction,
    midpoint_pose,
    phi2_offset,
)
from plant_emulator.faults import DeviceFaults
from plant_emulator.scenarios import Scenario, add_payload

_TIME_EPS_S = 1e-9


@dataclass(frozen=True, slots=True)
class Sample:
    """The sensor readings of one SYNC."""

    #: per wheel (left, right): (position [counts], velocity estimate [rad/s])
    encoders: tuple[tuple[int, float], tuple[int, float]]
    #: (yaw rate [rad/s], :class:`~drivers.protocol.ImuStatus` bits)
    gyro: tuple[float, int]
    #: pose fixes released at this SYNC (usually none; axle midpoint in ``world``)
    pose_fixes: list[PoseFix]


class Plant:
    """The emulated robot: truth dynamics, two drives with encoders, a gyro, a pose sensor.

    :param scenario: truth, payload events and substeps (:func:`~plant_emulator.scenarios.
        load_scenario`)
    :param initial_state: ``(x1, y1, theta, phi1, phi2, phi1_dot, theta_dot)`` [m, m, rad,
        rad, rad, rad/s, rad/s] in ``world`` (:func:`~plant_emulator.scenarios.initial_state`)
    :param period_s: control period [s]
    :param seed: seed of every random device
    :param faults: device faults (``FaultConfig.devices`` of :mod:`drivers.faults`),
        emulated by :class:`~plant_emulator.faults.DeviceFaults`
    :raises ValueError: on an initial state of the wrong length or not finite, a period
        that is not positive, or an unknown device fault
    """

    def __init__(
        self, scenario: Scenario, initial_state: Sequence[float], period_s: float, seed: int,
        *, faults: Mapping[str, Any] | None = None,
    ) -> None:
        if len(initial_state) != len(STATE_NAMES):
            raise ValueError(f"Expected initial_state of length {len(STATE_NAMES)} "
                             f"({', '.join(STATE_NAMES)}), but got {len(initial_state)}")
        if not all(math.isfinite(v) for v in initial_state):
            raise ValueError(f"Expected a finite initial_state, but got {list(initial_state)}")
        if not period_s > 0.0:
            raise ValueError(f"Expected period_s > 0, but got {period_s}")
        truth = scenario.truth
        #: the scenario emulated
        self.scenario = scenario
        #: plant time [s]
        self.t = 0.0
        #: RK4 substep [s]
        self.substep_s = period_s / scenario.substeps
        self._steps = 0
        self._params = truth.robot
        self._model = ReducedAppellModel(truth.robot, WheelFriction.from_drive(truth.drives))
        self._x = [float(v) for v in initial_state]
        self._phi2_offset = phi2_offset(self._x, self._params)
        self._k = 2.0 * self._params.b / self._params.r
        self._payloads = list(scenario.payloads)
        self._events: list[Event] = []
        gyro_rng, pose_rng, fault_rng = (np.random.default_rng(s)
                                         for s in np.random.SeedSequence(seed).spawn(3))
        exact = scenario.ideal
        self._drives = (MotorDrive(NodeId.DRIVE_LEFT, truth.drives, self._events),
                        MotorDrive(NodeId.DRIVE_RIGHT, truth.drives, self._events))
        self._encoders = (WheelEncoder(truth.encoder, exact), WheelEncoder(truth.encoder, exact))
        self._encoders[0].reset(self._x[3], self._x[5])
        self._encoders[1].reset(self._x[4], self._x[5] + self._k * self._x[6])
        self._gyro = Gyro(truth.gyro, period_s, gyro_rng, self._events, exact)
        self._pose = PoseSensor(truth.pose_sensor, pose_rng, self._events, exact)
        self._faults = DeviceFaults(faults or {}, fault_rng, self._events)
        self._nodes: tuple[NodeStateMachine, ...] = (
            self._drives[0].node, self._drives[1].node, self._gyro.node, self._pose.node)

    def advance(self, n_substeps: int) -> None:
        """Integrate ``n_substeps`` substeps of :attr:`substep_s` with the held commands."""
        for _ in range(n_substeps):
            self._substep(self.substep_s, None)

    def advance_to(self, t_s: float) -> None:
        """Integrate up to plant time ``t_s`` [s] with the held commands, on the substep grid
        (multiples of :attr:`substep_s`), the substep that holds ``t_s`` split there.

        The bus-time model's lock-step uses it: the plant samples at SYNC's modeled end and
        applies each torque at its modeled arrival. A time not after :attr:`t` is a no-op.
        """
        dt = self.substep_s
        while t_s - self.t > _TIME_EPS_S:
            steps = math.floor(self.t / dt + _TIME_EPS_S / dt)
            grid = (steps + 1) * dt
            if grid - t_s <= _TIME_EPS_S:  # the rest of the substep (to the grid) fits
                on_grid = self.t == self._steps * dt
                self._substep(dt if on_grid else grid - self.t, steps + 1)
            else:
                self._substep(t_s - self.t, None, t_s)

    def _substep(self, dt: float, grid_steps: int | None, t_end: float | None = None) -> None:
        """One RK4 step of ``dt`` [s]; plant time moves to the grid point ``grid_steps`` ·
        :attr:`substep_s`, or to ``t_end`` (a split substep), or one whole substep on."""
        x = self._x
        left, right = self._drives
        t = self.t
        u = (left.update(t, dt), right.update(t, dt))
        phi1, phi2 = x[3], x[4]
        x = self._model.rk4_step(t, x, u, dt)
        # project_phi2 written out: _k is its 2 b / r (the same expression, the same value)
        x[4] = self._phi2_offset + x[3] + self._k * x[2]
        if t_end is not None:
            self.t = t_end
        else:
            self._steps = self._steps + 1 if grid_steps is None else grid_steps
            self.t = self._steps * self.substep_s
        if self._payloads and self.t >= self._payloads[0].t_s - _TIME_EPS_S:
            self._add_payload()
        self._gyro.walk(dt)
        self._encoders[0].update(phi1, x[3], dt)
        self._encoders[1].update(phi2, x[4], dt)
        self._x = x

    def _add_payload(self) -> ReducedAppellModel:
        payload = self._payloads.pop(0)
        before = self._model.params
        self._model = dataclasses.replace(self._model, params=add_payload(before, payload))
        text = (f"{payload.mass_kg:g} kg added to the body at t = {self.t:.3f} s "
                f"(m_c {before.m_c:g} -> {self._model.params.m_c:g} kg)")
        self._events.append(("INFO", "payload", text))
        return self._model

    def command_torque(self, wheel: int, torque_Nm: float, enable: bool, seq: int) -> None:
        """Hand a torque command [N m] for SYNC ``seq`` to drive ``wheel`` (0 left, 1 right).

        It is held from now (plant time :attr:`t`) until the next accepted command.

        :raises ValueError: when ``wheel`` is not 0 or 1
        """
        if wheel not in (0, 1):
            raise ValueError(f"Expected wheel 0 (left) or 1 (right), but got {wheel}")
        if self._drive_is_dead(wheel):
            return
        self._drives[wheel].command(torque_Nm, enable, seq, self.t)

    def nmt(self, command: int, node: int) -> None:
        """Apply NMT ``command`` (:class:`~drivers.protocol.NmtCommand`) to ``node`` (0: all).

        Node ids this plant does not emulate (the controller's) are ignored; an unknown
        command is logged as an event by each addressed node.
        """
        for wheel, drive in enumerate(self._drives):
            if node in (0, drive.node.node) and not self._drive_is_dead(wheel):
                drive.nmt(command, self.t)
        for sensor in (self._gyro.node, self._pose.node):
            if node in (0, sensor.node):
                sensor.nmt(command)

    def estop(self, source_node: int, reason: int) -> None:
        """Latch E-stop in every node (drives cut torque now) until NMT CLEAR_FAULTS."""
        text = (f"E-stop from node {source_node} (reason {reason}) at t = {self.t:.3f} s: "
                "all drives off until CLEAR_FAULTS")
        self._events.append(("ERROR", "estop", text))
        for wheel, drive in enumerate(self._drives):
            if not self._drive_is_dead(wheel):
                drive.estop(source_node, reason)
        self._gyro.node.estop(source_node, reason)
        self._pose.node.estop(source_node, reason)

    def _drive_is_dead(self, wheel: int) -> bool:
        return bool(self._faults) and self._faults.drive_is_dead(wheel, self.t)

    def sample(self, seq: int) -> Sample:
        """Sample every sensor now (on SYNC ``seq``) and return the readings (device faults
        applied)."""
        x = self._x
        phi2_dot = x[5] + self._k * x[6]
        encoders = (self._encoders[0].read(x[3], x[5]), self._encoders[1].read(x[4], phi2_dot))
        gyro = self._gyro.read(x[6])
        fixes = self._pose.sample(self.t, seq, midpoint_pose(x, self._params))
        faults = self._faults
        if faults:
            t = self.t
            faults.update(t)
            encoders, gyro = faults.encoders(t, encoders), faults.gyro(t, gyro)
            fixes = faults.pose_fixes(t, fixes)
        return Sample(encoders, gyro, fixes)

    def truth(self) -> dict[str, float]:
        """Return the ``/plant/truth`` fields (docs/logs.md) except ``seq`` and ``t``, now.

        All 11 coordinates [m, rad], the privileged velocities [rad/s] and the torques the
        drives apply now (after lag and limit, before friction) [N m].
        """
        x = self._x
        fields = self._model.coordinates(x)
        fields["phi1_dot"] = x[5]
        fields["theta_dot"] = x[6]
        fields["tau1"] = self._drives[0].torque_Nm
        fields["tau2"] = self._drives[1].torque_Nm
        return fields

    def node_states(self, *, clear: bool = True) -> list[tuple[int, int, int]]:
        """Return (node id, NodeState, ErrorBits) of nodes 2..5, as their heartbeats report
        them: the non-latched bits are cleared unless ``clear`` is false."""
        return [node.report(clear=clear) for node in self._nodes]

    def pop_events(self) -> list[tuple[str, str, str]]:
        """Return the (level, name, text) events since the last call, oldest first."""
        events = self._events[:]
        self._events.clear()
        return events

    def true_parameters(self) -> dict[str, float]:
        """Return the true m_c, m_w, m_prime [kg], r, b, d, w, l [m] at the start."""
        return dataclasses.asdict(self.scenario.truth.robot)
