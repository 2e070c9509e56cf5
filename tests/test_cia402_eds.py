"""``cia402.eds``, the emulated drive's EDS, against the CiA 306 rules that matter to a
CANopen master: parsed independently (configparser, as CiA 306's INI format) and by canopen.

CiA 306 (EDS 4.0): [FileInfo], [DeviceInfo] and the three object lists, whose entries are
exactly the object sections present (mandatory: 0x1000, 0x1001, 0x1018; manufacturer:
0x2000-0x5FFF; the rest optional); a VAR has DataType, AccessType, PDOMapping (and
DefaultValue); an ARRAY/RECORD has SubNumber sub-sections, sub 0 UNSIGNED8. CiA 301 gives
the communication objects' sub-indices and types, CiA 402 the drive's.
"""

from __future__ import annotations

import configparser
import re

import canopen
import pytest
from canopen.objectdictionary import ODArray, ODRecord, ODVariable

from drivers.backends.cia402 import codec
from drivers.backends.cia402.emulator import RPDO_OBJECTS, TPDO_OBJECTS
from drivers.backends.cia402.objects import AXIS_OFFSET, DEVICE_TYPE_SERVO_DRIVE
from drivers.backends.cia402.plant import EDS_PATH

#: CiA 301 data types: code -> (name, bits, signed)
TYPES = {0x0001: ("BOOLEAN", 1, False), 0x0002: ("INTEGER8", 8, True),
         0x0003: ("INTEGER16", 16, True), 0x0004: ("INTEGER32", 32, True),
         0x0005: ("UNSIGNED8", 8, False), 0x0006: ("UNSIGNED16", 16, False),
         0x0007: ("UNSIGNED32", 32, False), 0x0009: ("VISIBLE_STRING", 0, False)}
U8, U16, U32 = 0x0005, 0x0006, 0x0007
ACCESS = {"ro", "wo", "rw", "rwr", "rww", "const"}
VAR, ARRAY, RECORD = 0x7, 0x8, 0x9
#: (index, object type, data type) of the objects a CiA 402 CST drive must have
REQUIRED = [(0x1000, VAR, U32), (0x1001, VAR, U8), (0x1003, ARRAY, U32), (0x1005, VAR, U32),
            (0x1006, VAR, U32), (0x1014, VAR, U32), (0x1016, ARRAY, U32), (0x1017, VAR, U16),
            (0x1018, RECORD, None), (0x1019, VAR, U8), (0x1200, RECORD, None)]
PROFILE = [(0x603F, U16), (0x6040, U16), (0x6041, U16), (0x605A, 0x0003), (0x6060, 0x0002),
           (0x6061, 0x0002), (0x6064, 0x0004), (0x606C, 0x0004), (0x6071, 0x0003),
           (0x6072, U16), (0x6076, U32), (0x6077, 0x0003), (0x6502, U32)]
NODE = 5


@pytest.fixture(scope="module")
def eds() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(interpolation=None, strict=True)
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # keys are case-sensitive
    parser.read(EDS_PATH, encoding="ascii")
    return parser


def _int(text: str, node: int = NODE) -> int:
    """A CiA 306 integer: decimal, 0x hex, or ``$NODEID+`` an offset."""
    text = text.replace(" ", "")
    if text.upper().startswith("$NODEID+"):
        return node + int(text[len("$NODEID+"):], 0)
    return int(text, 0)


def _objects(eds: configparser.ConfigParser) -> list[int]:
    return [int(name, 16) for name in eds.sections() if re.fullmatch(r"[0-9A-F]{4}", name)]


def _subs(eds: configparser.ConfigParser, index: int) -> list[int]:
    pattern = re.compile(rf"{index:04X}sub([0-9A-F]+)")
    return sorted(int(m.group(1), 16) for name in eds.sections() if (m := pattern.fullmatch(name)))


def _entry(eds: configparser.ConfigParser, index: int, sub: int | None = None
           ) -> configparser.SectionProxy:
    return eds[f"{index:04X}" if sub is None else f"{index:04X}sub{sub:X}"]


def test_file_and_device_info(eds: configparser.ConfigParser) -> None:
    info = eds["FileInfo"]
    assert info["FileName"] == EDS_PATH.name and info["EDSVersion"] == "4.0"
    for key in ("FileVersion", "FileRevision", "Description", "CreatedBy", "ModifiedBy"):
        assert info[key]
    assert re.fullmatch(r"\d\d-\d\d-\d{4}", info["CreationDate"])  # mm-dd-yyyy
    assert re.fullmatch(r"\d\d:\d\d(AM|PM)", info["CreationTime"])
    device = eds["DeviceInfo"]
    for key in ("VendorName", "ProductName", "OrderCode"):
        assert device[key]
    for rate in (10, 20, 50, 125, 250, 500, 800, 1000):
        assert device[f"BaudRate_{rate}"] in ("0", "1")
    assert device["BaudRate_1000"] == "1"
    assert device["SimpleBootUpSlave"] == "1" and device["SimpleBootUpMaster"] == "0"
    assert 0 <= int(device["Granularity"]) <= 64
    objects = _objects(eds)
    assert int(device["NrOfRXPDO"]) == len([i for i in objects if 0x1400 <= i < 0x1600])
    assert int(device["NrOfTXPDO"]) == len([i for i in objects if 0x1800 <= i < 0x1A00])
    identity = {sub: _int(_entry(eds, 0x1018, sub)["DefaultValue"]) for sub in (1, 2, 3)}
    assert identity == {1: _int(device["VendorNumber"]), 2: _int(device["ProductNumber"]),
                        3: _int(device["RevisionNumber"])}


def test_the_object_lists_are_exactly_the_objects_present(eds: configparser.ConfigParser
                                                          ) -> None:
    listed: dict[str, list[int]] = {}
    for section in ("MandatoryObjects", "OptionalObjects", "ManufacturerObjects"):
        entries = eds[section]
        count = int(entries["SupportedObjects"])
        assert set(entries) == {"SupportedObjects", *map(str, range(1, count + 1))}, section
        listed[section] = [_int(entries[str(n)]) for n in range(1, count + 1)]
    assert listed["MandatoryObjects"] == [0x1000, 0x1001, 0x1018]
    assert all(0x2000 <= i < 0x6000 for i in listed["ManufacturerObjects"])
    assert not any(0x2000 <= i < 0x6000 or i in (0x1000, 0x1001, 0x1018)
                   for i in listed["OptionalObjects"])
    every = [i for objects in listed.values() for i in objects]
    assert len(every) == len(set(every))
    present = _objects(eds)
    assert sorted(every) == sorted(present)
    assert present == sorted(present)  # sections in index order


def test_every_entry_is_well_formed(eds: configparser.ConfigParser) -> None:
    for index in _objects(eds):
        main = _entry(eds, index)
        assert main["ParameterName"]
        kind = _int(main["ObjectType"])
        if kind == VAR:
            assert not _subs(eds, index), hex(index)
            _check_variable(main, f"{index:#06x}")
            continue
        assert kind in (ARRAY, RECORD), hex(index)
        subs = _subs(eds, index)
        assert subs == list(range(int(main["SubNumber"]))), hex(index)
        first = _entry(eds, index, 0)
        assert _int(first["DataType"]) == U8 and first["PDOMapping"] == "0"
        for sub in subs:
            _check_variable(_entry(eds, index, sub), f"{index:#06x} sub {sub}")
        if kind == ARRAY:  # every element of one type
            assert len({_entry(eds, index, sub)["DataType"] for sub in subs[1:]}) == 1
        mapping = 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00
        if not mapping and index != 0x1003:  # sub 0: the highest sub-index
            assert _int(first["DefaultValue"]) == subs[-1], hex(index)


def _check_variable(entry: configparser.SectionProxy, where: str) -> None:
    assert _int(entry.get("ObjectType", "0x7")) == VAR, where
    data_type = _int(entry["DataType"])
    assert data_type in TYPES, where
    assert entry["AccessType"] in ACCESS, where
    assert entry["PDOMapping"] in ("0", "1"), where
    name, bits, signed = TYPES[data_type]
    if name == "VISIBLE_STRING":
        return
    low, high = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    if "LowLimit" in entry:
        low = max(low, _int(entry["LowLimit"]))
    if "HighLimit" in entry:
        high = min(high, _int(entry["HighLimit"]))
    assert low <= high, where
    for node in (1, 127):  # $NODEID defaults fit for every node id
        default = _int(entry["DefaultValue"], node)
        assert low <= default <= high, (where, default, low, high)


@pytest.mark.parametrize(("index", "kind", "data_type"), REQUIRED)
def test_the_communication_objects_a_master_needs(eds: configparser.ConfigParser, index: int,
                                                  kind: int, data_type: int | None) -> None:
    assert _int(_entry(eds, index)["ObjectType"]) == kind
    if data_type is not None and kind == VAR:
        assert _int(_entry(eds, index)["DataType"]) == data_type
    elif data_type is not None:
        assert _int(_entry(eds, index, 1)["DataType"]) == data_type


def test_the_device_type_is_a_402_servo_drive(eds: configparser.ConfigParser) -> None:
    assert _int(_entry(eds, 0x1000)["DefaultValue"]) == DEVICE_TYPE_SERVO_DRIVE
    assert DEVICE_TYPE_SERVO_DRIVE & 0xFFFF == 402
    sdo = [_int(_entry(eds, 0x1200, sub)["DefaultValue"]) for sub in (1, 2)]
    assert sdo == [0x600 + NODE, 0x580 + NODE]
    assert _int(_entry(eds, 0x1014)["DefaultValue"]) == 0x80 + NODE


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize(("index", "data_type"), PROFILE)
def test_the_profile_objects_of_both_axes(eds: configparser.ConfigParser, axis: int,
                                          index: int, data_type: int) -> None:
    entry = _entry(eds, index + axis * AXIS_OFFSET)
    assert _int(entry["DataType"]) == data_type
    for array in (0x608F, 0x6091):
        assert _subs(eds, array + axis * AXIS_OFFSET) == [0, 1, 2]


@pytest.mark.parametrize("receive", [True, False])
def test_pdo_communication_parameters(eds: configparser.ConfigParser, receive: bool) -> None:
    base = 0x1400 if receive else 0x1800
    types = [U8, U32, U8, U16, U8, U16] + ([] if receive else [U8])
    for n in range(4):
        assert _subs(eds, base + n) == list(range(len(types)))
        assert [_int(_entry(eds, base + n, s)["DataType"]) for s in range(len(types))] == types
        assert _entry(eds, base + n, 0)["AccessType"] in ("ro", "const")
        assert _entry(eds, base + n, 1)["AccessType"] == "rw"  # the host enables/disables
        assert _entry(eds, base + n, 2)["AccessType"] == "rw"
        cob_id = _int(_entry(eds, base + n, 1)["DefaultValue"])
        pdo_id = codec.rpdo_id(n + 1, NODE) if receive else codec.tpdo_id(n + 1, NODE)
        assert cob_id & 0x7FF == pdo_id  # CiA 301's pre-defined connection set
        assert not cob_id & 0x7FFFF800 & ~(1 << 30)  # no 29-bit id, no stray bits
        assert _int(_entry(eds, base + n, 2)["DefaultValue"]) == 1  # synchronous


@pytest.mark.parametrize("receive", [True, False])
def test_pdo_mapping_parameters_and_their_defaults(eds: configparser.ConfigParser,
                                                   receive: bool) -> None:
    base = 0x1600 if receive else 0x1A00
    layouts = [codec.pdo_layout(axis) for axis in (0, 1)]
    expected: dict[int, list[int]] = {}
    for layout in layouts:
        if receive:
            expected[layout.rpdo] = [m.entry for m in layout.rpdo_objects]
        else:
            for number, objects in zip(layout.tpdos, layout.tpdo_objects):
                expected[number] = [m.entry for m in objects]
    for n in range(4):
        assert _subs(eds, base + n) == list(range(9))
        count_entry = _entry(eds, base + n, 0)
        assert count_entry["AccessType"] == "rw" and _int(count_entry["HighLimit"]) == 8
        entries = [_int(_entry(eds, base + n, s)["DefaultValue"]) for s in range(1, 9)]
        assert all(_int(_entry(eds, base + n, s)["DataType"]) == U32 for s in range(1, 9))
        count = _int(count_entry["DefaultValue"])
        assert entries[:count] == expected.get(n + 1, [])
        assert not any(entries[count:])
        bits = 0
        for value in entries[:count]:
            mapped = codec.Mapped.of_entry(value)
            target = _entry(eds, mapped.index)
            assert target["PDOMapping"] == "1"
            assert TYPES[_int(target["DataType"])][1] == mapped.bits
            bits += mapped.bits
        assert bits <= 64


def test_pdo_mapping_flags_only_what_the_drive_maps(eds: configparser.ConfigParser) -> None:
    flagged = {index for index in _objects(eds) if _int(_entry(eds, index)["ObjectType"]) == VAR
               and _entry(eds, index)["PDOMapping"] == "1"}
    for index in _objects(eds):
        if _int(_entry(eds, index)["ObjectType"]) != VAR:
            assert all(_entry(eds, index, s)["PDOMapping"] == "0" for s in _subs(eds, index))
    receive = {base + axis * AXIS_OFFSET for base in RPDO_OBJECTS for axis in (0, 1)}
    transmit = {base + axis * AXIS_OFFSET for base in TPDO_OBJECTS for axis in (0, 1)} | {0x1001}
    assert flagged == receive | transmit
    for index in flagged:  # CiA 306: rww maps into RPDOs, ro/rwr into TPDOs
        access = _entry(eds, index)["AccessType"]
        assert access == ("rww" if index in receive else "ro"), hex(index)


def test_canopen_reads_it_as_the_same_dictionary(eds: configparser.ConfigParser) -> None:
    od = canopen.import_od(str(EDS_PATH), NODE)
    assert sorted(index for index in od if isinstance(index, int)) == _objects(eds)
    for index in _objects(eds):
        entry = od[index]
        if isinstance(entry, ODVariable):
            variables = [(None, entry)]
        else:
            assert isinstance(entry, (ODArray, ODRecord))
            assert sorted(entry.subindices) == _subs(eds, index)
            variables = [(sub, entry[sub]) for sub in _subs(eds, index)]
        for sub, variable in variables:
            section = _entry(eds, index, sub)
            assert variable.data_type == _int(section["DataType"])
            assert variable.pdo_mappable == (section["PDOMapping"] == "1")
            assert variable.access_type == section["AccessType"]
            if TYPES[_int(section["DataType"])][0] != "VISIBLE_STRING":
                assert variable.default == _int(section["DefaultValue"])
    assert od[0x1400][1].default == 0x200 + NODE
    assert od[0x1401][1].default == 0x80000300 + NODE


def test_a_local_node_serves_it() -> None:
    node = canopen.LocalNode(NODE, canopen.import_od(str(EDS_PATH), NODE))
    assert node.sdo[0x1000].raw == DEVICE_TYPE_SERVO_DRIVE
    assert node.sdo[0x1018][2].raw == 0x402
    assert node.sdo[0x1A00][1].raw == 0x60410010
    assert node.sdo[0x6060].raw == 10 and node.sdo[0x6502].raw == 1 << 9
