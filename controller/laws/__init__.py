"""Tracking control laws, one module per law, found by name (as python-can's BACKENDS).

:data:`CONTROLLERS` maps a name to (module, class); :func:`make_controller` imports the
module only when asked. "hierarchical" is the default and an alias of the variant that
measures better (docs/controller.md): the non-singular output (x3, y3).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from controller.laws.base import Command, Measurement, TrackingController
from drivers.errors import ConfigError
from drivers.robot import DriveSpec, RobotParams

__all__ = ["CONTROLLERS", "CONTROLLER_NAMES", "Command", "Measurement", "TrackingController",
           "make_controller"]

#: controller name -> (module, class)
CONTROLLERS: dict[str, tuple[str, str]] = {
    "hierarchical": ("controller.laws.hierarchical_x3y3", "HierarchicalX3Y3"),
    "hierarchical-paper": ("controller.laws.hierarchical_paper", "HierarchicalPaper"),
    "hierarchical-x3y3": ("controller.laws.hierarchical_x3y3", "HierarchicalX3Y3"),
    "kanayama-pi": ("controller.laws.kanayama_pi", "KanayamaPI"),
    "backstepping": ("controller.laws.backstepping", "Backstepping"),
}

#: the names :func:`make_controller` accepts; the first is the default
CONTROLLER_NAMES: tuple[str, ...] = tuple(CONTROLLERS)


def make_controller(name: str, nominal: RobotParams, drive: DriveSpec, period_s: float,
                    options: Mapping[str, Any] | None = None) -> TrackingController:
    """Build the tracking law ``name`` for the nominal robot and its drives.

    :param name: one of :data:`CONTROLLER_NAMES`
    :param nominal: the controller's model of the robot
    :param drive: torque and speed limits
    :param period_s: control period [s]
    :param options: gain overrides; each law lists its own in ``OPTIONS``
    :raises ConfigError: on an unknown name or option, or a bad value
    """
    try:
        module_name, class_name = CONTROLLERS[name]
    except KeyError:
        raise ConfigError(f'unknown controller "{name}" (known: '
                          f'{", ".join(CONTROLLER_NAMES)})') from None
    cls = getattr(importlib.import_module(module_name), class_name)
    controller: TrackingController = cls(nominal, drive, period_s, options, name=name)
    return controller
