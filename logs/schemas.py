"""Channel schemas of the wmr-hil MCAP logs: one definition per topic.

Every channel is JSON-encoded (message encoding ``json``) and described by a JSON Schema
(schema encoding ``jsonschema``), so Foxglove and any MCAP tool can read the files without
wmr-hil. Two kinds of schema are registered:

* **wmr-hil schemas** (names ``wmr_hil.*``), defined here as Python dictionaries, one per
  topic of the log contract (docs/architecture.md). Every per-cycle message carries
  ``seq`` (the unwrapped cycle index, the join key between ``plant.mcap`` and
  ``controller.mcap``) and ``t`` (seconds on the run's control clock). JSON has no NaN or infinity: the writer stores a
  non-finite float as ``null``, so number fields accept ``null``.
* **Foxglove well-known schemas** (``foxglove.PoseInFrame``, ``foxglove.FrameTransform``,
  ``foxglove.SceneUpdate``, ``foxglove.Log``), registered verbatim from ``logs/schemas/``
  (copied from foxglove/foxglove-sdk, MIT, see ``logs/schemas/SOURCE.txt``), together with
  helpers that build their messages from plain numbers.

:data:`TOPICS` maps each topic to its :class:`Topic`; :data:`SCHEMAS` maps each schema name
to its :class:`Schema`. Frames: ``world`` is the fixed plane frame, ``base_link`` the robot's
axle midpoint with x forward.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from enum import IntEnum
from importlib import resources
from typing import Any

#: MCAP schema encoding of every channel.
SCHEMA_ENCODING = "jsonschema"
#: MCAP message encoding of every channel.
MESSAGE_ENCODING = "json"
#: JSON Schema dialect of the wmr-hil schemas. Foxglove's schemas name none; validators then
#: default to the latest dialect (2020-12), which they are written for.
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


@dataclass(frozen=True)
class Schema:
    """A JSON Schema as registered in an MCAP file."""

    #: Schema name in the file, e.g. ``"foxglove.PoseInFrame"`` or ``"wmr_hil.ControlCycle"``.
    name: str
    #: The schema text (UTF-8 JSON) written to the file's Schema record.
    data: bytes

    @property
    def definition(self) -> dict[str, Any]:
        """The schema as a dictionary (for validators)."""
        result: dict[str, Any] = json.loads(self.data)
        return result


@dataclass(frozen=True)
class Topic:
    """One channel of the log contract."""

    #: Topic name, e.g. ``"/control/cycle"``.
    topic: str
    #: Name of the schema in :data:`SCHEMAS`.
    schema_name: str
    #: Which process writes it: ``"plant"``, ``"controller"`` or ``"both"``.
    written_by: str
    #: One line on what the channel holds.
    description: str


class LogLevel(IntEnum):
    """``foxglove.LogLevel`` values for :func:`log_message`."""

    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


# --- wmr-hil schemas --------------------------------------------------------------------------


def _number(description: str) -> dict[str, Any]:
    return {"type": ["number", "null"], "description": description}


def _integer(description: str, minimum: int | None = 0) -> dict[str, Any]:
    field: dict[str, Any] = {"type": "integer", "description": description}
    if minimum is not None:
        field["minimum"] = minimum
    return field


def _boolean(description: str) -> dict[str, Any]:
    return {"type": "boolean", "description": description}


def _string(description: str) -> dict[str, Any]:
    return {"type": "string", "description": description}


def _numbers(description: str, length: int | None = None) -> dict[str, Any]:
    field: dict[str, Any] = {
        "type": "array",
        "items": {"type": ["number", "null"]},
        "description": description,
    }
    if length is not None:
        field["minItems"] = length
        field["maxItems"] = length
    return field


_SEQ = _integer("control cycle index (SYNC sequence, unwrapped, monotonic)")
_T = {"type": "number", "description": "time on the run's control clock [s]"}
_NODE = {"type": "integer", "minimum": 0, "maximum": 127, "description": "CAN node id"}
_NODE_STATE = _integer("state byte from the node's heartbeat (native protocol: "
                       "drivers.protocol.NodeState; ODrive: its axis state)")
_NODE_ERROR = _integer("error bits from the node's heartbeat (0: no error)")


def _object_schema(
    name: str, description: str, properties: Mapping[str, dict[str, Any]]
) -> Schema:
    """Build a closed object schema: every property required, no others allowed."""
    definition = {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": name,
        "description": description,
        "type": "object",
        "properties": dict(properties),
        "required": list(properties),
        "additionalProperties": False,
    }
    return Schema(name, json.dumps(definition, indent=2).encode())


def _truth_fields() -> dict[str, dict[str, Any]]:
    fields: dict[str, dict[str, Any]] = {"seq": _SEQ, "t": _T}
    for i, point in ((1, "wheel 1 (left) contact point"), (2, "wheel 2 (right) contact point"),
                     (3, "body centre of mass")):
        fields[f"x{i}"] = _number(f"x of the {point} in world [m]")
        fields[f"y{i}"] = _number(f"y of the {point} in world [m]")
    for i in (1, 2, 3):
        fields[f"theta{i}"] = _number(f"heading of body {i} in world [rad] (all equal theta)")
    fields["phi1"] = _number("left wheel rotation angle [rad]")
    fields["phi2"] = _number("right wheel rotation angle [rad]")
    fields["phi1_dot"] = _number("left wheel rate [rad/s]")
    fields["theta_dot"] = _number("yaw rate [rad/s]")
    fields["tau1"] = _number("left wheel torque actually applied [N m]")
    fields["tau2"] = _number("right wheel torque actually applied [N m]")
    fields["t_plant"] = _number("the plant's own physics time at the sample [s]")
    return fields


def _reference_fields() -> dict[str, dict[str, Any]]:
    fields: dict[str, dict[str, Any]] = {"seq": _SEQ, "t": _T}
    for i in (1, 2, 3):
        fields[f"x{i}r"] = _number(f"reference x{i} in world [m]")
        fields[f"y{i}r"] = _number(f"reference y{i} in world [m]")
    fields["theta_r"] = _number("reference heading in world [rad]")
    fields["phi1_r"] = _number("reference left wheel angle [rad]")
    fields["phi2_r"] = _number("reference right wheel angle [rad]")
    fields["phi1_c"] = _number("compensated left wheel angle reference of the outer loop [rad]")
    fields["theta_c"] = _number("compensated heading reference of the outer loop [rad]")
    fields["x_mr"] = _number("reference axle midpoint x in world [m]")
    fields["y_mr"] = _number("reference axle midpoint y in world [m]")
    return fields


_WMR_SCHEMAS: tuple[Schema, ...] = (
    _object_schema(
        "wmr_hil.PlantTruth",
        "True state of the emulated robot sampled on SYNC (all 11 coordinates and rates).",
        _truth_fields(),
    ),
    _object_schema(
        "wmr_hil.ControlCycle",
        "Timing accounting of one controller cycle and the torques it commanded.",
        {
            "seq": _SEQ,
            "t": _T,
            "period_us": _number("time since the previous cycle's wake-up [us]"),
            "lateness_us": _number("wake-up time minus the cycle's deadline [us]"),
            "compute_us": _number("time from sensors complete to torques sent [us]"),
            "sensor_wait_us": _number("time from SYNC sent to all sensor frames received [us]"),
            "deadline_miss": _boolean("the cycle ended after the next deadline"),
            "tau1_cmd": _number("left wheel torque commanded [N m]"),
            "tau2_cmd": _number("right wheel torque commanded [N m]"),
            "latency_us": _number("time from SYNC sent to the last torque frame sent [us]"),
            "skipped": _integer("slots skipped after this cycle (overrun policy)"),
        },
    ),
    _object_schema(
        "wmr_hil.ControlReference",
        "Reference trajectory sample and the outer loop's compensated references.",
        _reference_fields(),
    ),
    _object_schema(
        "wmr_hil.EstimatorState",
        "EKF posterior of the axle midpoint pose (base_link) in world.",
        {
            "seq": _SEQ,
            "t": _T,
            "x": _number("axle midpoint x in world [m]"),
            "y": _number("axle midpoint y in world [m]"),
            "theta": _number("heading in world [rad]"),
            "P": _numbers("covariance of (x, y, theta), row-major 3x3 [m^2, m rad, rad^2]", 9),
            "v": _number("axle midpoint speed [m/s]"),
            "omega": _number("yaw rate, gyro bias removed [rad/s]"),
            "gyro_bias": _number("estimated gyro bias [rad/s]"),
            "valid": _boolean("the filter is initialised (from the first pose fix)"),
            "predict_only": _boolean("a sensor frame was missing this cycle: prediction only"),
        },
    ),
    _object_schema(
        "wmr_hil.ControlCommand",
        "Torques the control law asked for and the torques sent after limiting.",
        {
            "seq": _SEQ,
            "t": _T,
            "tau1_cmd": _number("left wheel torque from the control law [N m]"),
            "tau2_cmd": _number("right wheel torque from the control law [N m]"),
            "tau1_sent": _number("left wheel torque sent on the bus after limiting [N m]"),
            "tau2_sent": _number("right wheel torque sent on the bus after limiting [N m]"),
            "saturated": _boolean("a torque limit clipped either command"),
            "controller": _string("name of the control law, e.g. 'hierarchical'"),
        },
    ),
    _object_schema(
        "wmr_hil.ControlInternal",
        "Internal signals of the control law (sliding variables s1, s2, adaptive estimates "
        "a_hat1..3 for the hierarchical law; each law documents its own).",
        {
            "seq": _SEQ,
            "t": _T,
            "diagnostics": {
                "type": "object",
                "additionalProperties": {"type": ["number", "null"]},
                "description": "free numeric diagnostics by name (units in the name)",
            },
        },
    ),
    _object_schema(
        "wmr_hil.EstimatorInnovation",
        "One EKF measurement update: innovation, its covariance and the gate decision.",
        {
            "seq": _SEQ,
            "t": _T,
            "sensor": _string("sensor of the update, e.g. 'gyro', 'pose_fix', 'encoders'"),
            "innovation": _numbers("innovation y = z - h(x), length dim_z [sensor units]"),
            "S": _numbers("innovation covariance, row-major dim_z x dim_z"),
            "nis": _number("normalised innovation squared y' S^-1 y [-]"),
            "accepted": _boolean("the update passed the gate and was applied"),
        },
    ),
    _object_schema(
        "wmr_hil.DriveState",
        "State of one motor drive as the host side sees it.",
        {
            "seq": _SEQ,
            "t": _T,
            "node": _NODE,
            "state": _NODE_STATE,
            "error": _integer("drive error bits (0: no error)"),
        },
    ),
    _object_schema(
        "wmr_hil.BusHeartbeat",
        "A heartbeat frame received from a node.",
        {"t": _T, "node": _NODE, "state": _NODE_STATE, "error": _NODE_ERROR},
    ),
    _object_schema(
        "wmr_hil.BusRejection",
        "Received frames that were rejected, counted per reason.",
        {
            "t": _T,
            "reason": _string("why, e.g. 'unknown_id', 'bad_dlc', 'stale_seq', 'own_frame'"),
            "frame_id": {
                "type": ["integer", "null"],
                "minimum": 0,
                "description": "arbitration id of the last rejected frame (null if unknown)",
            },
            "text": _string("one-line error message of the last rejection"),
            "count": _integer("rejections for this reason since start"),
        },
    ),
    _object_schema(
        "wmr_hil.CanFrame",
        "A raw CAN frame sent or received (written with --log-frames).",
        {
            "t": _T,
            "id": _integer("arbitration id"),
            "dlc": {"type": "integer", "minimum": 0, "maximum": 64,
                    "description": "data length [bytes]"},
            "data": {"type": "string", "pattern": "^([0-9a-f]{2})*$",
                     "description": "payload as lowercase hex, two digits per byte"},
            "direction": {"enum": ["rx", "tx"], "description": "received or sent by this node"},
            "is_error": _boolean("error frame"),
            "is_remote": _boolean("remote transmission request"),
            "is_extended": _boolean("29-bit identifier"),
            "bus_start_s": _number("--bus-timing: modeled start of frame on the log clock "
                                   "[s] (null: not modeled)"),
            "bus_end_s": _number("--bus-timing: modeled end of frame (last EOF bit, its "
                                 "delivery) on the log clock [s]"),
            "bus_wait_s": _number("--bus-timing: from hand-over to start of frame: the wait "
                                  "for the wire and for arbitration [s]"),
        },
    ),
    _object_schema(
        "wmr_hil.WireEvent",
        "What a wire fault did on the modeled wire (--bus-timing, wire faults, --log-frames).",
        {
            "t": _T,
            "kind": {"enum": ["error", "lost", "rogue", "state"],
                     "description": "a destroyed attempt, a frame never sent, a rogue frame, "
                                    "a node's TEC/REC state change"},
            "node": {"type": "string", "description": "controller, plant or rogue"},
            "id": _number("arbitration id (null: state)"),
            "data": {"type": ["string", "null"], "description": "payload as lowercase hex"},
            "bus_handed_over_s": _number("hand-over to the node's controller [s]"),
            "bus_start_s": _number("start of frame of the attempt [s]"),
            "error_s": _number("error: the error flag's first bit [s]"),
            "bus_end_s": _number("error: end of the error delimiter; rogue: delivery [s]"),
            "bus_idle_s": _number("end of the intermission after it [s]"),
            "error_bit": _number("error: the bit the error flag starts at (SOF = 0)"),
            "reason": {"type": ["string", "null"],
                       "description": "lost: bus_off or overwritten"},
            "tec": _integer("state: transmit error counter"),
            "rec": _integer("state: receive error counter"),
            "state": {"type": ["string", "null"],
                      "description": "state: active, passive or off"},
        },
    ),
)

# --- Foxglove schemas -------------------------------------------------------------------------

_FOXGLOVE_NAMES = ("foxglove.PoseInFrame", "foxglove.FrameTransform", "foxglove.SceneUpdate",
                   "foxglove.Log")


def _foxglove_schema(name: str) -> Schema:
    return Schema(name, resources.files("logs").joinpath(f"schemas/{name}.json").read_bytes())


#: Every schema by name.
SCHEMAS: Mapping[str, Schema] = {
    schema.name: schema
    for schema in (*_WMR_SCHEMAS, *(_foxglove_schema(name) for name in _FOXGLOVE_NAMES))
}

#: The log contract: every topic, its schema and which process writes it.
TOPICS: Mapping[str, Topic] = {
    topic.topic: topic
    for topic in (
        Topic("/plant/truth", "wmr_hil.PlantTruth", "plant", "true state on each SYNC"),
        Topic("/control/cycle", "wmr_hil.ControlCycle", "controller", "cycle timing"),
        Topic("/control/reference", "wmr_hil.ControlReference", "controller",
              "reference and compensated references"),
        Topic("/control/command", "wmr_hil.ControlCommand", "controller", "torque commands"),
        Topic("/control/internal", "wmr_hil.ControlInternal", "controller",
              "sliding variables, parameter estimates, diagnostics"),
        Topic("/estimator/state", "wmr_hil.EstimatorState", "controller", "EKF posterior"),
        Topic("/estimator/innovation", "wmr_hil.EstimatorInnovation", "controller",
              "EKF measurement updates"),
        Topic("/drives/state", "wmr_hil.DriveState", "plant", "motor drive states"),
        Topic("/bus/heartbeat", "wmr_hil.BusHeartbeat", "controller", "heartbeats received"),
        Topic("/bus/rejections", "wmr_hil.BusRejection", "both", "rejected frames"),
        Topic("/can/frames", "wmr_hil.CanFrame", "both", "raw frames (--log-frames)"),
        Topic("/can/wire", "wmr_hil.WireEvent", "controller",
              "wire faults on the modeled wire (--log-frames)"),
        Topic("/pose/truth", "foxglove.PoseInFrame", "plant", "true axle midpoint pose"),
        Topic("/pose/estimate", "foxglove.PoseInFrame", "controller", "estimated pose"),
        Topic("/pose/reference", "foxglove.PoseInFrame", "controller", "reference pose"),
        Topic("/tf", "foxglove.FrameTransform", "controller", "world -> base_link"),
        Topic("/scene/reference_path", "foxglove.SceneUpdate", "controller",
              "reference path as a line strip"),
        Topic("/events", "foxglove.Log", "both", "faults, watchdogs, state changes"),
    )
}

# --- Foxglove message builders ----------------------------------------------------------------


def timestamp(t_ns: int) -> dict[str, int]:
    """Return a Foxglove ``time`` ``{sec, nsec}`` for ``t_ns`` nanoseconds (>= 0)."""
    if t_ns < 0:
        raise ValueError(f"Expected a timestamp >= 0 ns, but got {t_ns}")
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def quaternion_from_yaw(theta: float) -> dict[str, float]:
    """Return the unit quaternion ``{x, y, z, w}`` of a rotation by ``theta`` [rad] about z."""
    half = 0.5 * theta
    return {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


def pose_in_frame(
    t_ns: int, x: float, y: float, theta: float, frame_id: str = "world"
) -> dict[str, Any]:
    """Return a ``foxglove.PoseInFrame`` of a planar pose.

    Parameters
    ----------
    t_ns : int
        Timestamp [ns] on the run's control clock.
    x, y : float
        Position in ``frame_id`` [m]; z is 0.
    theta : float
        Heading about z [rad].
    frame_id : str
        Frame the pose is expressed in.
    """
    return {
        "timestamp": timestamp(t_ns),
        "frame_id": frame_id,
        "pose": {
            "position": {"x": x, "y": y, "z": 0.0},
            "orientation": quaternion_from_yaw(theta),
        },
    }


#: Fields of a planar ``foxglove.PoseInFrame`` as a row (``LogWriter.row_channel``, with
#: ``frame_id`` a constant); :func:`planar_pose_values` gives their values.
POSE_ROW = ("timestamp.sec", "timestamp.nsec", "pose.position.x", "pose.position.y",
            "pose.position.z", "pose.orientation.x", "pose.orientation.y",
            "pose.orientation.z", "pose.orientation.w")
#: Fields of a planar ``foxglove.FrameTransform`` as a row (the frame ids are constants), in
#: the order of :data:`POSE_ROW`.
TRANSFORM_ROW = ("timestamp.sec", "timestamp.nsec", "translation.x", "translation.y",
                 "translation.z", "rotation.x", "rotation.y", "rotation.z", "rotation.w")


def planar_pose_values(t_ns: int, x: float, y: float, theta: float
                       ) -> tuple[int, int, float, float, float, float, float, float, float]:
    """Return the values of a :data:`POSE_ROW` or :data:`TRANSFORM_ROW` row: the message of
    :func:`pose_in_frame` or :func:`frame_transform` for the same arguments."""
    stamp = timestamp(t_ns)
    half = 0.5 * theta
    return (stamp["sec"], stamp["nsec"], x, y, 0.0, 0.0, 0.0, math.sin(half), math.cos(half))


def frame_transform(
    t_ns: int,
    x: float,
    y: float,
    theta: float,
    parent_frame_id: str = "world",
    child_frame_id: str = "base_link",
) -> dict[str, Any]:
    """Return a ``foxglove.FrameTransform`` placing ``child_frame_id`` in ``parent_frame_id``.

    ``x``, ``y`` [m] are the child's origin in the parent frame, ``theta`` [rad] its yaw.
    """
    return {
        "timestamp": timestamp(t_ns),
        "parent_frame_id": parent_frame_id,
        "child_frame_id": child_frame_id,
        "translation": {"x": x, "y": y, "z": 0.0},
        "rotation": quaternion_from_yaw(theta),
    }


def log_message(t_ns: int, level: LogLevel | int | str, name: str, text: str) -> dict[str, Any]:
    """Return a ``foxglove.Log``.

    Parameters
    ----------
    t_ns : int
        Timestamp [ns].
    level : LogLevel, int or str
        Severity: a :class:`LogLevel`, its value 0-5, or its name (``"warning"``).
    name : str
        Process or node that reports, e.g. ``"controller"``, ``"drive.left"``.
    text : str
        The message.

    Raises
    ------
    ValueError
        If ``level`` is not a Foxglove log level.
    """
    try:
        value = LogLevel[level.upper()] if isinstance(level, str) else LogLevel(level)
    except (KeyError, ValueError):
        names = ", ".join(member.name for member in LogLevel)
        raise ValueError(f"Expected a log level in {names} or 0-5, but got {level!r}") from None
    return {"timestamp": timestamp(t_ns), "level": int(value), "message": text, "name": name,
            "file": "", "line": 0}


def line_strip_scene(
    t_ns: int,
    points: Iterable[tuple[float, float]],
    *,
    entity_id: str = "reference_path",
    frame_id: str = "world",
    thickness_m: float = 0.01,
    color: tuple[float, float, float, float] = (0.2, 0.6, 1.0, 1.0),
) -> dict[str, Any]:
    """Return a ``foxglove.SceneUpdate`` with one entity holding one line strip.

    Parameters
    ----------
    t_ns : int
        Timestamp [ns].
    points : iterable of (x, y)
        Vertices in ``frame_id`` [m], z = 0.
    entity_id : str
        Entity id; a later update with the same id replaces this one.
    frame_id : str
        Frame of the points.
    thickness_m : float
        Line thickness [m] (not scale invariant).
    color : (r, g, b, a)
        Colour, each in [0, 1].
    """
    stamp = timestamp(t_ns)
    red, green, blue, alpha = color
    line = {
        "type": 0,  # LINE_STRIP
        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                 "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "thickness": thickness_m,
        "scale_invariant": False,
        "points": [{"x": x, "y": y, "z": 0.0} for x, y in points],
        "color": {"r": red, "g": green, "b": blue, "a": alpha},
        "colors": [],
        "indices": [],
    }
    entity = {
        "timestamp": stamp,
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": [],
        "cylinders": [],
        "lines": [line],
        "triangles": [],
        "texts": [],
        "models": [],
    }
    return {"deletions": [], "entities": [entity]}
