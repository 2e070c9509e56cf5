"""Drive back-ends: one package each, found by name, as python-can finds its interfaces.

A back-end is a package ``drivers/backends/<name>/`` (or any importable package of another
distribution) whose top level exports one :class:`~drivers.motor.MotorDriver` subclass. That
class is the whole contract (docs/backends.md): its host side, its settings dataclass (the
``[drives.<name>]`` table of the robot description and ``--drive-kwargs``), its codec, the
emulated-drive personality the plant runs under the same name (:attr:`MotorDriver.plant`),
and what it reports in run.json (:meth:`MotorDriver.report`).

Back-ends are registered by name in the entry-point group :data:`GROUP`
(``[project.entry-points."wmr_hil.drives"]`` in pyproject.toml, as python-can's
``can.interface``), so that a third-party distribution adds one without editing this
repository. The ones shipped here are also listed in :data:`BUILTIN`, as python-can lists its
own in ``can.interfaces.BACKENDS``: a source checkout whose installed metadata is stale
still finds them. A back-end is imported only when asked for (:func:`driver_class`), so one
that fails to import breaks only itself.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from drivers.errors import ConfigError

if TYPE_CHECKING:
    from drivers.motor import EventSink, MotorDriver, SendFrame, StatusSink
    from drivers.robot import RobotDescription

__all__ = ["BUILTIN", "DEFAULT", "GROUP", "backend_names", "driver_class", "make_driver",
           "plant_personality", "registered"]

#: The entry-point group that registers drive back-ends: name -> ``"module:Class"``.
GROUP = "wmr_hil.drives"
#: The back-ends of this distribution, name -> ``"module:Class"`` (also in pyproject.toml).
BUILTIN: Mapping[str, str] = MappingProxyType({
    "native": "drivers.backends.native:NativeDrives",
    "odrive": "drivers.backends.odrive:ODriveDrives",
    "cia402": "drivers.backends.cia402:Cia402Drives",
})
#: The default back-end (``--drives``).
DEFAULT = "native"


def registered() -> dict[str, str]:
    """Every registered back-end, name -> ``"module:Class"``: :data:`BUILTIN` updated with
    the entry points of :data:`GROUP` (an entry point may replace a built-in name)."""
    table = dict(BUILTIN)
    for entry in importlib.metadata.entry_points(group=GROUP):
        table[entry.name] = entry.value
    return table


def backend_names() -> tuple[str, ...]:
    """The registered names, :data:`DEFAULT` first, then alphabetical (``--drives`` choices)."""
    names = sorted(registered())
    names.remove(DEFAULT)
    return (DEFAULT, *names)


def driver_class(name: str) -> type[MotorDriver]:
    """Import and return the back-end registered as ``name``.

    :raises ConfigError: for an unregistered name, or a back-end that fails to import or
        does not name a :class:`~drivers.motor.MotorDriver` subclass called ``name`` (one
        line each)
    """
    from drivers.motor import MotorDriver

    table = registered()
    try:
        target = table[name]
    except KeyError:
        raise ConfigError(f"expected --drives to be one of {', '.join(backend_names())}, "
                          f"but got {name!r}") from None
    module_name, _, attribute = target.partition(":")
    try:
        module = importlib.import_module(module_name)
        cls = getattr(module, attribute) if attribute else None
    except Exception as error:  # noqa: BLE001 (an ImportError, or whatever the module raises)
        raise ConfigError(f"the {name} drives back-end ({target}) cannot be imported: "
                          f"{type(error).__name__}: {error}") from None
    if not (isinstance(cls, type) and issubclass(cls, MotorDriver)) or cls.name != name:
        raise ConfigError(f"the {name} drives back-end ({target}) is not a MotorDriver "
                          f"subclass named {name!r}")
    return cls


def make_driver(name: str, send: SendFrame, description: RobotDescription, *,
                lockstep: bool = False, events: EventSink | None = None,
                status: StatusSink | None = None, period_s: float | None = None
                ) -> MotorDriver:
    """Create the host side of back-end ``name`` (see :class:`~drivers.motor.MotorDriver`
    for the parameters).

    :raises ConfigError: as :func:`driver_class` and the back-end's constructor
    """
    return driver_class(name)(send, description, lockstep=lockstep, events=events,
                              status=status, period_s=period_s)


def plant_personality(name: str) -> Callable[..., int]:
    """Import the emulated drives of back-end ``name`` (its :attr:`MotorDriver.plant`): the
    function the plant serves them with (signature of
    :func:`drivers.backends.native.plant.serve`).

    :raises ConfigError: as :func:`driver_class`, or when the personality cannot be imported
    """
    cls = driver_class(name)
    module_name, _, attribute = cls.plant.partition(":")
    try:
        serve: Any = getattr(importlib.import_module(module_name), attribute)
    except Exception as error:  # noqa: BLE001 (as in driver_class)
        raise ConfigError(f"the {name} drives back-end has no emulated drives here "
                          f"({cls.plant}): {type(error).__name__}: {error}") from None
    return serve  # type: ignore[no-any-return]
