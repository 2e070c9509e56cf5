"""Tests of the MCAP log writer, the channel schemas and the reader (logs/)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC
from mcap.writer import CompressionType

import logs.writer
from drivers.errors import WmrError
from logs.reader import LogFileError, read_messages, read_topic_table, validate_log
from logs.recover import recover
from logs.rows import encode_message
from logs.schemas import (
    POSE_ROW,
    SCHEMAS,
    TOPICS,
    TRANSFORM_ROW,
    frame_transform,
    line_strip_scene,
    log_message,
    planar_pose_values,
    pose_in_frame,
)
from logs.sink import CHUNK_BYTES
from logs.writer import (
    PUT_INTERVAL_S,
    RING_BYTES,
    LogWriter,
)

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "logs" / "schemas"


def sample_messages(seq: int) -> dict[str, dict[str, Any]]:
    """One valid message for every wmr-hil topic, deterministic in ``seq``."""
    t = seq * 1e-3
    rng = np.random.default_rng(seq)

    def numbers(n: int) -> list[float]:
        return [float(value) for value in rng.normal(size=n)]

    x1, y1, x2, y2, x3, y3, theta, phi1, phi2, phi1_dot, theta_dot, tau1, tau2 = numbers(13)
    return {
        "/plant/truth": {
            "seq": seq, "t": t, "x1": x1, "y1": y1, "x2": x2, "y2": y2, "x3": x3, "y3": y3,
            "theta1": theta, "theta2": theta, "theta3": theta, "phi1": phi1, "phi2": phi2,
            "phi1_dot": phi1_dot, "theta_dot": theta_dot, "tau1": tau1, "tau2": tau2,
            "t_plant": t,
        },
        "/control/cycle": {
            "seq": seq, "t": t, "period_us": 1000.0, "lateness_us": 12.5, "compute_us": 300.0,
            "sensor_wait_us": 80.0, "deadline_miss": seq % 7 == 0, "latency_us": 400.0,
            "skipped": int(seq % 7 == 0), "tau1_cmd": tau1, "tau2_cmd": tau2,
        },
        "/control/reference": dict(
            {"seq": seq, "t": t},
            **dict(zip(["x1r", "y1r", "x2r", "y2r", "x3r", "y3r", "theta_r", "phi1_r", "phi2_r",
                        "phi1_c", "theta_c", "x_mr", "y_mr"], numbers(13), strict=True)),
        ),
        "/estimator/state": {"seq": seq, "t": t, "x": x1, "y": y1, "theta": theta,
                             "P": numbers(9), "v": 0.3, "omega": 0.2, "gyro_bias": 1e-3,
                             "valid": True, "predict_only": False},
        "/control/command": {"seq": seq, "t": t, "tau1_cmd": tau1, "tau2_cmd": tau2,
                             "tau1_sent": tau1, "tau2_sent": tau2, "saturated": False,
                             "controller": "hierarchical"},
        "/control/internal": {"seq": seq, "t": t, "diagnostics": {
            "s1": x1, "s2": y1, "a_hat1": 22.0, "a_hat2": 5.0, "a_hat3": 6.5, "det_B2": x2}},
        "/estimator/innovation": {"seq": seq, "t": t, "sensor": "pose_fix",
                                  "innovation": numbers(3), "S": numbers(9), "nis": 1.5,
                                  "accepted": True},
        "/drives/state": {"seq": seq, "t": t, "node": 1, "state": 2, "error": 0},
        "/bus/heartbeat": {"t": t, "node": 2, "state": 2, "error": 0},
        "/bus/rejections": {"t": t, "reason": "bad_dlc", "frame_id": 0x181,
                            "text": 'Expected DLC 8 for "ENCODER_L", but got 6', "count": 3},
        "/can/frames": {"t": t, "id": 0x201, "dlc": 4, "data": "0a0b0c0d", "direction": "tx",
                        "is_error": False, "is_remote": False, "is_extended": False,
                        "bus_start_s": None, "bus_end_s": None, "bus_wait_s": None},
        "/can/wire": {"t": t, "kind": "error", "node": "plant", "id": 0x181,
                      "data": "0a0b", "bus_handed_over_s": t, "bus_start_s": t,
                      "error_s": t + 60e-6, "bus_end_s": t + 80e-6, "bus_idle_s": t + 83e-6,
                      "error_bit": 60, "reason": None, "tec": 0, "rec": 0, "state": None},
        "/pose/truth": pose_in_frame(seq * 1_000_000, x1, y1, theta),
        "/pose/estimate": pose_in_frame(seq * 1_000_000, x1, y1, theta),
        "/pose/reference": pose_in_frame(seq * 1_000_000, x2, y2, theta),
        "/tf": frame_transform(seq * 1_000_000, x1, y1, theta),
        "/scene/reference_path": line_strip_scene(seq * 1_000_000, [(0.0, 0.0), (1.0, 0.5)]),
        "/events": log_message(seq * 1_000_000, "warning", "controller", "deadline missed"),
    }


def write_cycles(path: Path, cycles: range, budget_s: float = 1.0, period_ns: int = 1_000_000,
                 **kwargs: Any) -> None:
    """Write every topic of :func:`sample_messages` once per cycle (1 kHz log time)."""
    with LogWriter(path, **kwargs) as writer:
        channels = {topic: writer.channel(topic) for topic in TOPICS}
        for seq in cycles:
            for topic, message in sample_messages(seq).items():
                writer.write(channels[topic], seq * period_ns, message)
            writer.service(budget_s)


def validator(schema: dict[str, Any]) -> jsonschema.protocols.Validator:
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


# --- schemas ----------------------------------------------------------------------------------


def test_every_topic_of_the_contract_has_a_schema() -> None:
    contract = {"/plant/truth", "/control/cycle", "/control/reference", "/estimator/state",
                "/pose/truth", "/pose/estimate", "/pose/reference", "/events", "/tf",
                "/control/command", "/control/internal", "/estimator/innovation",
                "/drives/state", "/bus/heartbeat", "/bus/rejections", "/can/frames",
                "/can/wire", "/scene/reference_path"}
    assert set(TOPICS) == contract
    assert all(topic.schema_name in SCHEMAS for topic in TOPICS.values())


def test_design_fields_lead_every_schema_and_are_required() -> None:
    design = {
        "wmr_hil.PlantTruth": "seq t x1 y1 x2 y2 x3 y3 theta1 theta2 theta3 phi1 phi2 "
                              "phi1_dot theta_dot tau1 tau2",
        "wmr_hil.ControlCycle": "seq t period_us lateness_us compute_us sensor_wait_us "
                                "deadline_miss tau1_cmd tau2_cmd",
        "wmr_hil.ControlReference": "seq t x1r y1r x2r y2r x3r y3r theta_r phi1_r phi2_r "
                                    "phi1_c theta_c",
        "wmr_hil.EstimatorState": "seq t x y theta P",
    }
    for name, fields in design.items():
        definition = SCHEMAS[name].definition
        assert list(definition["properties"])[:len(fields.split())] == fields.split()
        assert set(fields.split()) <= set(definition["required"])


@pytest.mark.parametrize("name", ["foxglove.PoseInFrame", "foxglove.FrameTransform",
                                  "foxglove.SceneUpdate", "foxglove.Log"])
def test_foxglove_schemas_are_registered_verbatim(name: str) -> None:
    assert SCHEMAS[name].data == (SCHEMA_DIR / f"{name}.json").read_bytes()
    assert "MIT" in (SCHEMA_DIR / "SOURCE.txt").read_text()


@pytest.mark.parametrize("topic", sorted(TOPICS))
def test_sample_message_validates_against_its_topic_schema(topic: str) -> None:
    message = json.loads(encode_message(sample_messages(3)[topic]))
    validator(SCHEMAS[TOPICS[topic].schema_name].definition).validate(message)


@pytest.mark.parametrize("topic", [t for t, spec in TOPICS.items()
                                   if spec.schema_name.startswith("wmr_hil.")])
def test_wmr_schemas_reject_missing_and_unknown_fields(topic: str) -> None:
    schema = validator(SCHEMAS[TOPICS[topic].schema_name].definition)
    message = sample_messages(3)[topic]
    missing = dict(message)
    del missing["t"]
    assert not schema.is_valid(missing)
    assert not schema.is_valid(dict(message, unexpected=1.0))


def test_pose_helper_turns_yaw_into_a_unit_quaternion_and_ns_into_sec_nsec() -> None:
    pose = pose_in_frame(2_500_000_001, 1.0, 2.0, np.pi / 2)
    assert pose["timestamp"] == {"sec": 2, "nsec": 500_000_001}
    assert pose["frame_id"] == "world"
    q = pose["pose"]["orientation"]
    assert (q["x"], q["y"]) == (0.0, 0.0)
    assert q["z"] == pytest.approx(np.sqrt(0.5)) and q["w"] == pytest.approx(np.sqrt(0.5))
    transform = frame_transform(0, 1.0, 2.0, np.pi)
    assert (transform["parent_frame_id"], transform["child_frame_id"]) == ("world", "base_link")
    assert transform["rotation"]["w"] == pytest.approx(0.0, abs=1e-15)


def test_log_message_rejects_an_unknown_level() -> None:
    assert log_message(0, 4, "plant", "x")["level"] == 4
    with pytest.raises(ValueError, match="Expected a log level .* but got 'loud'"):
        log_message(0, "loud", "plant", "x")


# --- writer -----------------------------------------------------------------------------------


def test_finished_file_reads_with_crcs_validated_indexed_and_linearly(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_cycles(path, range(500))
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 500 * len(TOPICS)
        assert len(summary.chunk_indexes) > 1
        indexed = [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages()]
    with open(path, "rb") as stream:  # validates the data section CRC too
        linear = [(c.topic, m.log_time, m.data) for _, c, m in
                  NonSeekingReader(stream, validate_crcs=True).iter_messages()]
    assert indexed == linear
    assert {schema.encoding for schema in summary.schemas.values()} == {"jsonschema"}
    assert {channel.message_encoding for channel in summary.channels.values()} == {"json"}


def test_every_logged_message_validates_against_the_schema_in_the_file(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_cycles(path, range(20))
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        validators: dict[int, jsonschema.protocols.Validator] = {}
        topics = set()
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            if schema.id not in validators:
                assert schema.data == SCHEMAS[schema.name].data
                validators[schema.id] = validator(json.loads(schema.data))
            validators[schema.id].validate(json.loads(message.data))
            topics.add(channel.topic)
    assert topics == set(TOPICS)
    assert validate_log(path) == {topic: 20 for topic in TOPICS}


def test_validate_log_names_the_first_message_off_its_schema(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with LogWriter(path) as writer:
        channel = writer.channel("/control/cycle")
        writer.write(channel, 0, sample_messages(0)["/control/cycle"])
        writer.write(channel, 1_000_000, dict(sample_messages(1)["/control/cycle"],
                                              bogus_us=3.0))
    with pytest.raises(LogFileError, match=r'"/control/cycle" at log time 1000000 ns .* '
                                           r"schema \"wmr_hil.ControlCycle\", but .*"
                                           r"'bogus_us' was unexpected") as error:
        validate_log(path)
    assert "\n" not in str(error.value)


def test_header_profile_and_metadata_are_written(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with LogWriter(path, metadata={"run": {"seed": "7", "rate_hz": "1000"}}):
        pass
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        assert reader.get_header().profile == "wmr-hil"
        assert [(m.name, m.metadata) for m in reader.iter_metadata()] == [
            ("run", {"seed": "7", "rate_hz": "1000"})]


def test_same_writes_give_byte_identical_files_whatever_the_service_budget(
        tmp_path: Path) -> None:
    write_cycles(tmp_path / "a.mcap", range(1500), budget_s=0.0, metadata={"run": {"k": "v"}})
    write_cycles(tmp_path / "b.mcap", range(1500), budget_s=1.0, metadata={"run": {"k": "v"}})
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def row_form(topic: str, message: dict[str, Any]) -> tuple[tuple[str, ...], tuple[Any, ...],
                                                          dict[str, Any]]:
    """A message of ``topic`` as row fields (dotted for nested objects, ``name[n]`` for arrays
    of open length), values and constants."""
    properties = SCHEMAS[TOPICS[topic].schema_name].definition["properties"]
    fields: list[str] = []
    values: list[Any] = []
    constants: dict[str, Any] = {}
    for key, value in message.items():
        if isinstance(value, str):
            constants[key] = value
        elif isinstance(value, dict):
            fields += [f"{key}.{inner}" for inner in value]
            values += value.values()
        elif isinstance(value, list):
            fields.append(key if "minItems" in properties[key] else f"{key}[{len(value)}]")
            values += value
        else:
            fields.append(key)
            values.append(value)
    return tuple(fields), tuple(values), constants


# topics whose every field is a number, an integer, a boolean, an array of numbers, an
# object of numbers, or a constant string
ROW_TOPICS = ["/plant/truth", "/control/cycle", "/control/reference", "/control/command",
              "/control/internal", "/estimator/state", "/estimator/innovation", "/drives/state",
              "/bus/heartbeat"]


def test_rows_give_the_same_bytes_as_the_messages_they_stand_for(tmp_path: Path) -> None:
    row_ids: set[int] = set()
    with LogWriter(tmp_path / "dicts.mcap") as dicts, LogWriter(tmp_path / "rows.mcap") as rows:
        for seq in range(300):
            gyro = {"seq": seq, "t": seq * 1e-3, "sensor": "gyro", "innovation": [0.1 * seq],
                    "S": [2.0 + seq], "nis": 0.5, "accepted": seq % 7 > 0}
            # a second layout of one topic (another sensor's dimension): the same channel
            for topic, message in [*((topic, sample_messages(seq)[topic]) for topic in ROW_TOPICS),
                                   ("/estimator/innovation", gyro)]:
                fields, values, constants = row_form(topic, message)
                dicts.write(dicts.channel(topic), seq * 1_000_000, message)
                row_id = rows.row_channel(topic, fields, constants=constants)
                rows.write_row(row_id, seq * 1_000_000, values)
                row_ids.add(row_id)
            rows.service(1.0)
            dicts.service(1.0)
    assert len(row_ids) == len(ROW_TOPICS) + 1
    assert (tmp_path / "rows.mcap").read_bytes() == (tmp_path / "dicts.mcap").read_bytes()
    validate_log(tmp_path / "rows.mcap")


_ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=30, deadline=None)
@given(rows=st.lists(st.tuples(st.integers(0, 2**63 - 1), _ANY_FLOAT,
                               st.lists(_ANY_FLOAT, min_size=2, max_size=2),
                               st.lists(_ANY_FLOAT, min_size=4, max_size=4), _ANY_FLOAT,
                               st.booleans()), min_size=1, max_size=20),
       sensor=st.text(max_size=8) | st.text(alphabet='%s"\\\0\1u0', max_size=8))
def test_any_row_values_give_the_bytes_of_their_message(
        tmp_path_factory: pytest.TempPathFactory,
        rows: list[tuple[int, float, list[float], list[float], float, bool]],
        sensor: str) -> None:
    """The sink fills each value's JSON into its row's template: whatever the numbers (NaN,
    infinities, exponents) and the constant string (quotes, %), the bytes are the
    dictionary's."""
    folder = tmp_path_factory.mktemp("rows")
    fields = ("seq", "t", "innovation[2]", "S[4]", "nis", "accepted")
    with LogWriter(folder / "dicts.mcap") as dicts, LogWriter(folder / "rows.mcap") as writer:
        row_id = writer.row_channel("/estimator/innovation", fields,
                                    constants={"sensor": sensor})
        for k, (seq, t, innovation, s, nis, accepted) in enumerate(rows):
            dicts.write(dicts.channel("/estimator/innovation"), k, {
                "seq": seq, "t": t, "sensor": sensor, "innovation": innovation, "S": s,
                "nis": nis, "accepted": accepted})
            writer.write_row(row_id, k, (seq, t, *innovation, *s, nis, accepted))
    assert (folder / "rows.mcap").read_bytes() == (folder / "dicts.mcap").read_bytes()


def test_row_groups_give_the_same_bytes_as_their_rows_one_by_one(tmp_path: Path) -> None:
    topics = ROW_TOPICS[1:5]
    with LogWriter(tmp_path / "rows.mcap") as rows, LogWriter(tmp_path / "group.mcap") as group:
        channels = {}
        for topic in topics:
            fields, _, constants = row_form(topic, sample_messages(0)[topic])
            channels[topic] = rows.row_channel(topic, fields, constants=constants)
            group.row_channel(topic, fields, constants=constants)
        group_id = group.row_group([channels[topic] for topic in topics])
        assert group.row_group([channels[topic] for topic in topics]) == group_id
        for seq in range(300):
            values: list[Any] = []
            for topic in topics:
                row = row_form(topic, sample_messages(seq)[topic])[1]
                rows.write_row(channels[topic], seq * 1_000_000, row)
                values += row
            group.write_rows(group_id, seq * 1_000_000, tuple(values))
        with pytest.raises(TypeError,
                           match='rows on "/control/cycle", .*expected 41 values, got 40'):
            group.write_rows(group_id, 0, tuple(values[:-1]))
        with pytest.raises(ValueError, match="row_group"):
            group.write_rows(group_id + 1, 0, tuple(values))
        with pytest.raises(ValueError, match="row_channel"):
            group.row_group([channels[topics[0]], 999])
    assert (tmp_path / "group.mcap").read_bytes() == (tmp_path / "rows.mcap").read_bytes()


def test_planar_pose_rows_are_the_foxglove_messages_of_the_helpers(tmp_path: Path) -> None:
    t_ns, x, y, theta = 2_500_000_001, 1.0, -2.0, 2.5
    with LogWriter(tmp_path / "rows.mcap") as rows, LogWriter(tmp_path / "dicts.mcap") as dicts:
        for topic, fields, constants, message in (
                ("/pose/estimate", POSE_ROW, {"frame_id": "world"},
                 pose_in_frame(t_ns, x, y, theta)),
                ("/tf", TRANSFORM_ROW, {"parent_frame_id": "world", "child_frame_id": "base_link"},
                 frame_transform(t_ns, x, y, theta))):
            rows.write_row(rows.row_channel(topic, fields, constants=constants), t_ns,
                           planar_pose_values(t_ns, x, y, theta))
            dicts.write(dicts.channel(topic), t_ns, message)
    assert (tmp_path / "rows.mcap").read_bytes() == (tmp_path / "dicts.mcap").read_bytes()


def test_pose_channels_are_the_planar_poses_of_their_source_rows(tmp_path: Path) -> None:
    # the sink derives them: every third /estimator/state by seq, only the valid ones; the
    # same file as writing the poses' rows by hand
    fields, _, constants = row_form("/estimator/state", sample_messages(0)["/estimator/state"])
    states = []
    for seq in range(10):
        _, values, _ = row_form("/estimator/state", dict(
            sample_messages(seq)["/estimator/state"], valid=seq != 6))
        states.append(values)
    frames = {"parent_frame_id": "world", "child_frame_id": "base_link"}
    with LogWriter(tmp_path / "derived.mcap") as derived, \
            LogWriter(tmp_path / "by_hand.mcap") as by_hand:
        source = derived.row_channel("/estimator/state", fields, constants=constants)
        derived.pose_channel("/pose/estimate", source, constants={"frame_id": "world"},
                             every=3, only_if="valid")
        derived.pose_channel("/tf", source, ("y", "x", "theta"),
                             schema_name="foxglove.FrameTransform", constants=frames)
        state = by_hand.row_channel("/estimator/state", fields, constants=constants)
        pose = by_hand.row_channel("/pose/estimate", POSE_ROW, constants={"frame_id": "world"})
        tf = by_hand.row_channel("/tf", TRANSFORM_ROW, constants=frames)
        x, y, theta = (fields.index(name) for name in ("x", "y", "theta"))
        for seq, values in enumerate(states):
            t_ns = seq * 1_000_000
            derived.write_row(source, t_ns, values)
            by_hand.write_row(state, t_ns, values)
            if seq % 3 == 0 and seq != 6:
                by_hand.write_row(pose, t_ns, planar_pose_values(
                    t_ns, values[x], values[y], values[theta]))
            by_hand.write_row(tf, t_ns, planar_pose_values(
                t_ns, values[y], values[x], values[theta]))
    assert (tmp_path / "derived.mcap").read_bytes() == (tmp_path / "by_hand.mcap").read_bytes()
    poses = read_topic_table(tmp_path / "derived.mcap", "/pose/estimate")
    assert poses["timestamp.nsec"].tolist() == [0, 3_000_000, 9_000_000]


def test_pose_channels_refuse_what_they_cannot_derive(tmp_path: Path) -> None:
    fields, _, constants = row_form("/estimator/state", sample_messages(0)["/estimator/state"])
    with LogWriter(tmp_path / "run.mcap") as writer:
        source = writer.row_channel("/estimator/state", fields, constants=constants)
        pose = "/pose/estimate"
        world = {"frame_id": "world"}
        with pytest.raises(ValueError, match="row_channel"):
            writer.pose_channel(pose, source + 999, constants=world)
        with pytest.raises(ValueError, match='row on "/estimator/state": Expected a field '
                                             '"bogus" of type number, but the row has none'):
            writer.pose_channel(pose, source, ("x", "bogus", "theta"), constants=world)
        with pytest.raises(ValueError, match='"valid" of type number, but it is of type boolean'):
            writer.pose_channel(pose, source, ("x", "y", "valid"), constants=world)
        with pytest.raises(ValueError, match='"P" of type number, but it is an array'):
            writer.pose_channel(pose, source, ("x", "y", "P"), constants=world)
        with pytest.raises(ValueError, match='"t" of type integer, but it is of type number'):
            writer.pose_channel(pose, source, counter="t", constants=world)
        with pytest.raises(ValueError, match='"x" of type boolean, but it is of type number'):
            writer.pose_channel(pose, source, only_if="x", constants=world)
        for every in (0, 2.5):
            with pytest.raises(ValueError, match=f"integer every >= 1, but got {every}"):
                writer.pose_channel(pose, source, every=every, constants=world)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match='for a pose channel, but got "foxglove.Log"'):
            writer.pose_channel("/events", source, schema_name="foxglove.Log")
        with pytest.raises(ValueError, match="frame_id is missing"):
            writer.pose_channel(pose, source)
    with pytest.raises(ValueError, match="is closed"):
        writer.pose_channel(pose, source, constants=world)


def test_a_pose_channel_covers_the_rows_written_after_it_once(tmp_path: Path) -> None:
    # rows that wait behind a message when the pose is registered get no pose; registering
    # the same pose twice writes it once
    fields, values, constants = row_form("/estimator/state",
                                         sample_messages(0)["/estimator/state"])
    path = tmp_path / "run.mcap"
    with LogWriter(path) as writer:
        source = writer.row_channel("/estimator/state", fields, constants=constants)
        writer.event(0, "INFO", "start", "a message ahead of the rows")
        writer.write_row(source, 1, values)  # queued behind the event
        first = writer.pose_channel("/pose/estimate", source, constants={"frame_id": "world"})
        again = writer.pose_channel("/pose/estimate", source, constants={"frame_id": "world"})
        writer.write_row(source, 2, values)
    assert first == again
    assert [ns for _, ns, _ in read_messages(path, ["/pose/estimate"])] == [2]


def test_row_layouts_must_cover_their_schema_exactly(tmp_path: Path) -> None:
    fields, values, constants = row_form("/control/command", sample_messages(0)["/control/command"])
    with LogWriter(tmp_path / "run.mcap") as writer:
        with pytest.raises(ValueError, match="tau2_sent is missing"):
            writer.row_channel("/control/command", fields[:5] + fields[6:],
                               constants=constants)
        with pytest.raises(ValueError, match="pass it as a constant"):
            writer.row_channel("/control/command", (*fields, "controller"))
        with pytest.raises(ValueError, match="seq more than once"):
            writer.row_channel("/control/command", (*fields, "seq"), constants=constants)
        with pytest.raises(ValueError, match='at least one value for row array "innovation"'):
            writer.row_channel("/estimator/innovation", ("seq", "t", "innovation[0]", "S[0]",
                                                         "nis", "accepted"),
                               constants={"sensor": "gyro"})
        with pytest.raises(ValueError, match="at least one field for a row"):
            writer.row_channel("/control/command", (), constants=dict(zip(fields, values)))
        with pytest.raises(ValueError, match='got "bogus"'):
            writer.row_channel("/control/command", (*fields, "bogus"), constants=constants)
        with pytest.raises(ValueError, match='got none: name it "innovation\\[n\\]"'):
            writer.row_channel("/estimator/innovation", ("seq", "t", "innovation", "S[1]", "nis",
                                                         "accepted"), constants={"sensor": "a"})
        with pytest.raises(ValueError, match='row array "P", but got 2$'):
            writer.row_channel("/estimator/state", ("seq", "t", "x", "y", "theta", "P[2]"))
        with pytest.raises(ValueError,
                           match='array for row field "seq\\[2\\]", but its type is int'):
            writer.row_channel("/control/command", ("seq[2]", *fields[1:]), constants=constants)
        row_id = writer.row_channel("/control/command", fields, constants=constants)
        assert writer.row_channel("/control/command", fields, constants=constants) == row_id
        other = writer.row_channel("/control/command", fields, constants={"controller": "x"})
        assert other != row_id
        with pytest.raises(TypeError, match="expected 7 values, got 6"):
            writer.write_row(row_id, 0, values[:-1])
        with pytest.raises(TypeError, match='on "/control/command".*not an integer'):
            writer.write_row(row_id, 0, (0.5, *values[1:]))
        # row ids and channel ids never stand in for each other
        for channel_id in (writer.channel("/bus/heartbeat"), writer.channel("/control/command")):
            with pytest.raises(ValueError, match="row id from LogWriter.row_channel"):
                writer.write_row(channel_id, 0, values)
        with pytest.raises(ValueError, match="channel id from LogWriter.channel"):
            writer.write(row_id, 0, sample_messages(0)["/control/command"])
        assert writer.backlog == 0  # nothing refused was queued


def test_write_only_queues_and_service_serialises(tmp_path: Path) -> None:
    with LogWriter(tmp_path / "run.mcap") as writer:
        channel = writer.channel("/bus/heartbeat")
        for k in range(10):
            writer.write(channel, k, {"t": k * 1e-3, "node": 1, "state": 2, "error": 0})
        assert writer.backlog == 10
        writer.service(0.0)
        assert writer.backlog == 9  # a zero budget still makes progress
        writer.flush()
        assert writer.backlog == 0
    assert len(list(read_messages(tmp_path / "run.mcap"))) == 10


def chunk_indexes(path: Path) -> list[Any]:
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    return sorted(summary.chunk_indexes, key=lambda chunk: chunk.chunk_start_offset)


def test_a_chunk_spans_less_than_chunk_flush_s_of_log_time(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with LogWriter(path, chunk_flush_s=0.1) as writer:  # ~60 B per ms: the size rule is idle
        channel = writer.channel("/bus/heartbeat")
        for k in range(3000):
            writer.write(channel, k * 1_000_000, {"t": k * 1e-3, "node": 1, "state": 2,
                                                  "error": 0})
            writer.service(1.0)
    chunks = chunk_indexes(path)
    assert max(chunk.message_end_time - chunk.message_start_time for chunk in chunks) < 1e8
    assert len(chunks) == 30
    assert max(chunk.uncompressed_size for chunk in chunks) < CHUNK_BYTES / 2


def test_a_chunk_is_closed_when_its_records_reach_chunk_bytes(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_cycles(path, range(4000), period_ns=10_000)  # ~4 kB per 10 µs: the time rule is idle
    chunks = chunk_indexes(path)
    biggest_record = max(len(schema.data) for schema in SCHEMAS.values()) + 100
    assert len(chunks) > 10
    for chunk in chunks[1:-1]:  # the first also holds the schemas (their size is bounded above)
        assert CHUNK_BYTES <= chunk.uncompressed_size < CHUNK_BYTES + biggest_record
        assert chunk.message_end_time - chunk.message_start_time < 2.5e8


def test_channel_is_registered_once_and_rejects_another_schema(tmp_path: Path) -> None:
    with LogWriter(tmp_path / "run.mcap") as writer:
        first = writer.channel("/pose/estimate")
        assert writer.channel("/pose/estimate") == first
        assert writer.channel("/pose/estimate", "foxglove.PoseInFrame") == first
        assert writer.channel("/pose/filtered", "foxglove.PoseInFrame") != first
        with pytest.raises(ValueError, match='schema "foxglove.PoseInFrame" for topic'):
            writer.channel("/pose/estimate", "foxglove.Log")
        with pytest.raises(ValueError, match='got topic "/nope" and no schema'):
            writer.channel("/nope")
        with pytest.raises(ValueError, match='but got "foxglove.Nope"'):
            writer.channel("/nope", "foxglove.Nope")
    with open(tmp_path / "run.mcap", "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    assert len(summary.schemas) == 1 and len(summary.channels) == 2


def test_event_writes_a_foxglove_log_on_events(tmp_path: Path) -> None:
    with LogWriter(tmp_path / "run.mcap") as writer:
        writer.event(1_000_000_000, "error", "plant", "E-STOP latched")
    [(topic, log_time, message)] = list(read_messages(tmp_path / "run.mcap"))
    assert (topic, log_time) == ("/events", 1_000_000_000)
    assert message == {"timestamp": {"sec": 1, "nsec": 0}, "level": 4, "name": "plant",
                       "message": "E-STOP latched", "file": "", "line": 0}


def test_close_is_idempotent_and_write_after_close_fails(tmp_path: Path) -> None:
    writer = LogWriter(tmp_path / "run.mcap")
    channel = writer.channel("/events")
    writer.close()
    writer.close()
    assert writer.closed
    with pytest.raises(ValueError, match="is closed"):
        writer.write(channel, 0, {})


def test_write_rejects_an_unknown_channel_id(tmp_path: Path) -> None:
    with (LogWriter(tmp_path / "run.mcap") as writer,
          pytest.raises(ValueError, match="Expected a channel id .* but got 99")):
        writer.write(99, 0, {})


def test_unserialisable_message_is_dropped_with_an_error_naming_its_topic(
        tmp_path: Path) -> None:
    with LogWriter(tmp_path / "run.mcap") as writer:
        channel = writer.channel("/bus/heartbeat")
        writer.write(channel, 5, {"t": object()})
        writer.write(channel, 6, {"t": 0.0, "node": 1, "state": 2, "error": 0})
        with pytest.raises(TypeError, match='"/bus/heartbeat" at log time 5 ns'):
            writer.service(1.0)
    assert [log_time for _, log_time, _ in read_messages(tmp_path / "run.mcap")] == [6]


def test_encoding_is_compact_sorted_and_accepts_numpy() -> None:
    message = {"b": np.float64(1.5), "a": np.int64(2), "c": np.arange(2.0), "d": True}
    assert encode_message(message) == b'{"a":2,"b":1.5,"c":[0.0,1.0],"d":true}'


def test_non_finite_numbers_are_logged_as_null_and_read_as_nan(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with LogWriter(path) as writer:
        channel = writer.channel("/estimator/state")
        writer.write(channel, 0, {"seq": 0, "t": 0.0, "x": float("nan"), "y": float("inf"),
                                  "theta": 0.0, "P": [float("nan")] * 9, "v": 0.0,
                                  "omega": 0.0, "gyro_bias": 0.0, "valid": False,
                                  "predict_only": False})
    [(_, _, message)] = list(read_messages(path))
    assert message["x"] is None and message["y"] is None
    validator(SCHEMAS["wmr_hil.EstimatorState"].definition).validate(message)
    table = read_topic_table(path, "/estimator/state")
    assert np.isnan(table["x"][0]) and np.isnan(table["P"]).all()


def test_unwritable_path_is_a_one_line_log_file_error(tmp_path: Path) -> None:
    with pytest.raises(LogFileError, match="Cannot create log file") as error:
        LogWriter(tmp_path / "missing" / "run.mcap")
    assert "\n" not in str(error.value)


# --- crash safety and recovery ----------------------------------------------------------------

CHILD = textwrap.dedent("""
    import sys, time
    from logs.writer import LogWriter
    writer = LogWriter(sys.argv[1])
    channel = writer.channel("/control/cycle")
    start = time.perf_counter()
    for seq in range(100_000):
        time.sleep(max(0.0, start + seq * 1e-3 - time.perf_counter()))
        writer.write(channel, seq * 1_000_000, {
            "seq": seq, "t": seq * 1e-3, "period_us": 1000.0, "lateness_us": 0.0,
            "compute_us": 0.0, "sensor_wait_us": 0.0, "deadline_miss": False,
            "tau1_cmd": 0.1, "tau2_cmd": -0.1})
        writer.service(0.0005)
        if seq % 10 == 0:
            print(seq, flush=True)
""")


# the same stream as rows, which go straight into the ring
CHILD_ROWS = textwrap.dedent("""
    import sys, time
    from logs.writer import LogWriter
    writer = LogWriter(sys.argv[1])
    row = writer.row_channel("/control/cycle", (
        "seq", "t", "period_us", "lateness_us", "compute_us", "sensor_wait_us",
        "latency_us", "deadline_miss", "skipped", "tau1_cmd", "tau2_cmd"))
    start = time.perf_counter()
    for seq in range(100_000):
        time.sleep(max(0.0, start + seq * 1e-3 - time.perf_counter()))
        writer.write_row(row, seq * 1_000_000, (
            seq, seq * 1e-3, 1000.0, 0.0, 0.0, 0.0, 0.0, False, 0, 0.1, -0.1))
        writer.service(0.0005)
        if seq % 10 == 0:
            print(seq, flush=True)
""")


def run_and_kill_child(path: Path, kill_after_seq: int, script: str = CHILD) -> int:
    """Run a 1 kHz writer, SIGKILL it once it passed ``kill_after_seq``; return its last seq."""
    child = subprocess.Popen([sys.executable, "-c", script, str(path)], stdout=subprocess.PIPE,
                             text=True, cwd=Path(__file__).resolve().parents[1])
    assert child.stdout is not None
    last = -1
    try:
        for line in child.stdout:
            last = int(line)
            if last >= kill_after_seq:
                break
    finally:
        os.kill(child.pid, signal.SIGKILL)
        rest, _ = child.communicate(timeout=10)
    lines = rest.split()
    return int(lines[-1]) if lines else last


def test_sigkill_loses_at_most_one_second_and_leaves_a_linearly_readable_file(
        tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    last_seq = run_and_kill_child(path, kill_after_seq=2000)
    assert last_seq >= 2000
    seqs = []
    with open(path, "rb") as stream:  # mcap's own linear reader, CRCs on
        try:
            for record in StreamReader(stream, validate_crcs=True).records:
                if isinstance(record, Message):
                    seqs.append(json.loads(record.data)["seq"])
        except EndOfFile:
            pass  # the torn tail of an unfinished file
    assert seqs == list(range(len(seqs)))
    assert last_seq - seqs[-1] <= 1000
    assert [m["seq"] for _, _, m in read_messages(path)] == seqs

    recovered = tmp_path / "recovered.mcap"
    assert recover(path, recovered) == len(seqs)
    with open(recovered, "rb") as stream:
        summary = make_reader(stream, validate_crcs=True).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(seqs)


def wait_until_finished(path: Path, timeout_s: float = 20.0) -> None:
    """Wait for an orphaned sink to finish ``path`` (its footer is written last)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with open(path, "rb") as stream:
            stream.seek(-8, os.SEEK_END)
            if stream.read(8) == MCAP_MAGIC:
                return
        time.sleep(0.05)
    raise AssertionError(f"{path} was not finished within {timeout_s} s")


def test_a_killed_writer_s_sink_finishes_the_file_with_all_it_was_given(
        tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    last_seq = run_and_kill_child(path, kill_after_seq=1500)
    wait_until_finished(path)
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        seqs = [json.loads(message.data)["seq"] for _, _, message in reader.iter_messages()]
    assert seqs == list(range(len(seqs)))
    assert summary.statistics.message_count == len(seqs)
    # lost: what service() had not copied into the ring yet, at most PUT_INTERVAL_S of it
    # (the child prints a seq after its service())
    assert seqs[-1] >= last_seq - PUT_INTERVAL_S * 1000 - 1


def test_a_killed_writer_loses_none_of_the_rows_it_packed_into_the_ring(
        tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    last_seq = run_and_kill_child(path, kill_after_seq=1500, script=CHILD_ROWS)
    wait_until_finished(path)
    seqs = [message["seq"] for _, _, message in read_messages(path)]
    assert seqs == list(range(len(seqs)))
    assert seqs[-1] >= last_seq  # the child prints a seq after its write_row()


def test_a_stalled_sink_never_blocks_service_and_loses_nothing(tmp_path: Path) -> None:
    path = tmp_path / "stalled.mcap"
    writer = LogWriter(path)
    os.kill(writer.sink_pid, signal.SIGSTOP)
    try:
        count = 0
        while writer.backlog < 10_000:  # the ring is full: the rest waits in the writer
            writer.event(count, "INFO", "test", f"{count:08d}" + "x" * 200)
            writer.service(1.0)
            count += 1
        assert count * 200 > RING_BYTES
    finally:
        os.kill(writer.sink_pid, signal.SIGCONT)
    writer.close()
    texts = [m["message"][:8] for _, _, m in read_messages(path)]
    assert texts == [f"{k:08d}" for k in range(count)]


def test_a_waiting_service_hands_the_backlog_over_once_the_sink_runs_again(
        tmp_path: Path) -> None:
    path = tmp_path / "backlog.mcap"
    writer = LogWriter(path)
    os.kill(writer.sink_pid, signal.SIGSTOP)
    try:
        count = 0
        while writer.backlog < 10_000:
            writer.event(count, "INFO", "test", f"{count:08d}" + "x" * 200)
            writer.service(1.0)
            count += 1
        backlog = writer.backlog
        writer.service(0.05, wait=True)  # a stalled sink: the wait ends with its budget
        assert writer.backlog == backlog
    finally:
        os.kill(writer.sink_pid, signal.SIGCONT)
    writer.service(60.0, wait=True)  # waits for room until all is handed over
    assert writer.backlog == 0
    writer.close()
    texts = [m["message"][:8] for _, _, m in read_messages(path)]
    assert texts == [f"{k:08d}" for k in range(count)]


def test_a_dead_sink_is_a_one_line_log_file_error_not_a_hang(tmp_path: Path) -> None:
    writer = LogWriter(tmp_path / "run.mcap")
    channel = writer.channel("/bus/heartbeat")
    os.kill(writer.sink_pid, signal.SIGKILL)
    with pytest.raises(LogFileError) as error:
        for k in range(100_000):  # until the broken pipe shows
            writer.write(channel, k, {"t": k * 1e-3, "node": 1, "state": 2, "error": 0})
            writer.service(1.0)
        writer.close()
    assert "\n" not in str(error.value) and "sink" in str(error.value)
    writer.close()  # safe to call again


def test_close_reports_a_sink_that_died_since_the_last_service(tmp_path: Path) -> None:
    writer = LogWriter(tmp_path / "run.mcap")
    channel = writer.channel("/bus/heartbeat")
    writer.write(channel, 0, {"t": 0.0, "node": 1, "state": 2, "error": 0})
    writer.service(1.0)
    os.kill(writer.sink_pid, signal.SIGKILL)
    time.sleep(0.2)  # dead before the writer next talks to it
    with pytest.raises(LogFileError, match="killed by signal 9"):
        writer.close()


def test_the_sink_ignores_ctrl_c_and_the_writer_still_finishes_the_file(
        tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with LogWriter(path) as writer:
        channel = writer.channel("/bus/heartbeat")
        os.kill(writer.sink_pid, signal.SIGINT)  # what a terminal's Ctrl-C also sends it
        for k in range(100):
            writer.write(channel, k, {"t": k * 1e-3, "node": 1, "state": 2, "error": 0})
        writer.flush()
    assert writer.sink_usage is not None and writer.sink_usage["max_rss_mib"] > 0.0
    assert len(list(read_messages(path))) == 100


#: opens a log at the scheduling policy named in argv[1], prints its sink's policy once the
#: sink has set it (it starts with the loop's)
_SINK_POLICY_CHILD = """
import os, sys, time
from logs.writer import LogWriter
policy = getattr(os, sys.argv[1])
os.sched_setscheduler(0, policy, os.sched_param(os.sched_get_priority_min(policy)))
with LogWriter(sys.argv[2]) as writer:
    deadline = time.monotonic() + 10.0
    while os.sched_getscheduler(writer.sink_pid) == policy and time.monotonic() < deadline:
        time.sleep(0.01)
    print(os.sched_getscheduler(writer.sink_pid))
"""


@pytest.mark.parametrize(("loop", "sink"), [("SCHED_FIFO", "SCHED_OTHER"),
                                            ("SCHED_OTHER", "SCHED_IDLE")])
def test_the_sink_runs_below_the_loop_but_above_the_idle_poller(
        tmp_path: Path, loop: str, sink: str) -> None:
    """Beside a real-time loop a normal task (the idle poller, at SCHED_IDLE, gives way to
    it); beside a normal loop SCHED_IDLE."""
    done = subprocess.run([sys.executable, "-c", _SINK_POLICY_CHILD, loop,
                           str(tmp_path / "run.mcap")], capture_output=True, text=True,
                          check=True, timeout=60)
    assert int(done.stdout) == getattr(os, sink)


def test_writers_close_in_any_order_each_sink_sees_only_its_own_pipe(tmp_path: Path) -> None:
    first = LogWriter(tmp_path / "a.mcap")
    second = LogWriter(tmp_path / "b.mcap")  # forked while the first's pipe is open
    for writer in (first, second):
        writer.write(writer.channel("/bus/heartbeat"), 1,
                     {"t": 0.0, "node": 1, "state": 2, "error": 0})
    first.close()  # would wait forever if the second's sink held the first's pipe
    second.close()
    assert [len(list(read_messages(tmp_path / n))) for n in ("a.mcap", "b.mcap")] == [1, 1]


def test_recover_rewrites_a_torn_file_as_an_indexed_one_with_the_same_messages(
        tmp_path: Path) -> None:
    finished = tmp_path / "finished.mcap"
    write_cycles(finished, range(1000))  # four chunks of 0.25 s
    data = finished.read_bytes()
    with open(finished, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    third_chunk = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[2]
    torn = tmp_path / "torn.mcap"  # as a killed writer leaves it: cut inside the third chunk
    torn.write_bytes(data[:third_chunk.chunk_start_offset + third_chunk.chunk_length // 2])

    survivors = list(read_messages(torn))
    assert 0 < len(survivors) < 1000 * len(TOPICS)
    assert survivors == list(read_messages(finished))[:len(survivors)]

    recovered = tmp_path / "recovered.mcap"
    assert recover(torn, recovered) == len(survivors)
    with open(recovered, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert reader.get_header().profile == "wmr-hil"
    assert list(read_messages(recovered)) == survivors


def test_recover_refuses_to_overwrite_its_source(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_cycles(path, range(2))
    with pytest.raises(ValueError, match="other than the source"):
        recover(path, path)


# --- reader -----------------------------------------------------------------------------------


def test_topic_table_has_typed_columns_sorted_by_seq(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with LogWriter(path) as writer:
        cycle = writer.channel("/control/cycle")
        internal = writer.channel("/control/internal")
        for seq in (2, 0, 1):
            writer.write(cycle, seq, sample_messages(seq)["/control/cycle"])
            message = sample_messages(seq)["/control/internal"]
            if seq == 1:
                message["diagnostics"] = {}
            writer.write(internal, seq, message)
    table = read_topic_table(path, "/control/cycle")
    assert table["seq"].tolist() == [0, 1, 2] and table["seq"].dtype == np.int64
    assert table["log_time_ns"].tolist() == [0, 1, 2]
    assert table["deadline_miss"].dtype == bool and table["deadline_miss"].tolist()[0]
    assert table["period_us"].dtype == float
    internal_table = read_topic_table(path, "/control/internal")
    assert np.isnan(internal_table["diagnostics.det_B2"][1])
    assert internal_table["diagnostics.det_B2"][0] == sample_messages(0)[
        "/control/internal"]["diagnostics"]["det_B2"]


def test_topic_table_of_a_matrix_field_is_two_dimensional(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_cycles(path, range(5))
    table = read_topic_table(path, "/estimator/state")
    assert table["P"].shape == (5, 9)
    assert table["P"][3].tolist() == sample_messages(3)["/estimator/state"]["P"]
    assert read_topic_table(path, "/pose/estimate")["pose.position.x"].shape == (5,)


def test_topic_table_of_an_absent_topic(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_cycles(path, range(2))
    with LogWriter(path):
        pass
    empty = read_topic_table(path, "/control/cycle")
    assert set(empty) == {"log_time_ns", *SCHEMAS["wmr_hil.ControlCycle"].definition[
        "properties"]}
    assert all(len(column) == 0 for column in empty.values())
    with pytest.raises(LogFileError, match='no messages on topic "/other"'):
        read_topic_table(path, "/other")


def flip_a_byte_in_the_first_chunk(path: Path) -> None:
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    chunk = min(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def make_nothing(path: Path) -> None:
    """Leave ``path`` missing."""


def make_csv(path: Path) -> None:
    path.write_text("timestamp,x\n0,1\n")


def make_empty(path: Path) -> None:
    path.write_bytes(b"")


def make_damaged_lz4(path: Path) -> None:
    write_cycles(path, range(300))
    flip_a_byte_in_the_first_chunk(path)


def make_damaged_uncompressed(path: Path) -> None:
    original = logs.writer.COMPRESSION
    logs.writer.COMPRESSION = CompressionType.NONE
    try:
        write_cycles(path, range(300))
    finally:
        logs.writer.COMPRESSION = original
    flip_a_byte_in_the_first_chunk(path)


@pytest.mark.parametrize("make, message", [
    (make_nothing, "does not exist"),
    (make_csv, "is not an MCAP file"),
    (make_empty, "is not an MCAP file"),
    (make_damaged_lz4, "is damaged: (LZ4F_decompress failed|crc validation failed)"),
    (make_damaged_uncompressed, "is damaged: crc validation failed in Chunk"),
])
def test_reader_errors_are_one_line_log_file_errors(
        tmp_path: Path, make: Callable[[Path], None], message: str) -> None:
    path = tmp_path / "bad.mcap"
    make(path)
    with pytest.raises(LogFileError, match=message) as error:
        list(read_messages(path))
    assert "\n" not in str(error.value) and str(path) in str(error.value)
    assert isinstance(error.value, WmrError) and isinstance(error.value, OSError)
