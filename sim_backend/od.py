"""The object dictionary of one emulated CiA 402 drive (canopen ObjectDictionary, built in code).

Defaults follow CiA 301/402 predefined connection set: PDOs on 0x180/0x200 + node ID with the
profile's default mappings (RPDO1 controlword, TPDO1 statusword), so the host must map them.
"""

from __future__ import annotations

from canopen import objectdictionary as odm
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable

from hw import cia402_codec as c

#: Device type: profile 402, "servo drive" additional information 0x0002.
DEVICE_TYPE_VALUE = 0x0002_0000 | c.CIA402_PROFILE
#: Identity 0x1018 of the emulated drive. The vendor ID is not one CiA assigned ("PPFD"): a
#: real drive reports its maker's; the serial number is the node ID.
VENDOR_ID = 0x5050_4644
PRODUCT_CODE = 0x0000_0402
REVISION_NUMBER = 0x0001_0000
_RW, _RO = "rw", "ro"


def _var(name: str, index: int, sub: int, dtype: int, access: str, default: int) -> ODVariable:
    v = ODVariable(name, index, sub)
    v.data_type = dtype
    v.access_type = access
    v.default = default
    return v


def _record(od: ObjectDictionary, name: str, index: int, subs: list[ODVariable]) -> None:
    rec = ODRecord(name, index)
    for v in subs:
        rec.add_member(v)
    od.add_object(rec)


def cia402_object_dictionary(node_id: int) -> ObjectDictionary:
    """A fresh ObjectDictionary for the drive with `node_id` (defaults are node-specific)."""
    od = ObjectDictionary()
    u8, u16, u32 = odm.UNSIGNED8, odm.UNSIGNED16, odm.UNSIGNED32
    i8, i16, i32 = odm.INTEGER8, odm.INTEGER16, odm.INTEGER32
    for var in (
        _var("Device type", c.DEVICE_TYPE, 0, u32, "const", DEVICE_TYPE_VALUE),
        _var("Error register", c.ERROR_REGISTER, 0, u8, _RO, 0),
        _var("Producer heartbeat time", c.PRODUCER_HEARTBEAT, 0, u16, _RW, 0),
        _var("Abort connection option code", c.ABORT_CONNECTION_OPTION, 0, i16, _RW, 1),
        _var("Error code", c.ERROR_CODE, 0, u16, _RO, 0),
        _var("Controlword", c.CONTROLWORD, 0, u16, _RW, 0),
        _var("Statusword", c.STATUSWORD, 0, u16, _RO, 0),
        _var("Quick stop option code", c.QUICK_STOP_OPTION, 0, i16, _RW, 2),
        _var("Modes of operation", c.MODES_OF_OPERATION, 0, i8, _RW, 0),
        _var("Modes of operation display", c.MODES_OF_OPERATION_DISPLAY, 0, i8, _RO, 0),
        _var("Position actual value", c.POSITION_ACTUAL, 0, i32, _RO, 0),
        _var("Velocity actual value", c.VELOCITY_ACTUAL, 0, i32, _RO, 0),
        _var("Max profile velocity", c.MAX_PROFILE_VELOCITY, 0, u32, _RW, 100_000),
        _var("Profile acceleration", c.PROFILE_ACCELERATION, 0, u32, _RW, 100_000),
        _var("Profile deceleration", c.PROFILE_DECELERATION, 0, u32, _RW, 100_000),
        _var("Quick stop deceleration", c.QUICK_STOP_DECELERATION, 0, u32, _RW, 1_000_000),
        _var("Target velocity", c.TARGET_VELOCITY, 0, i32, _RW, 0),
        _var("Supported drive modes", c.SUPPORTED_DRIVE_MODES, 0, u32, _RO, (1 << 2) | (1 << 8)),
        _var("Shutdown option code", c.SHUTDOWN_OPTION, 0, i16, _RW, 0),
        _var("Disable operation option code", c.DISABLE_OPERATION_OPTION, 0, i16, _RW, 1),
        _var("Halt option code", c.HALT_OPTION, 0, i16, _RW, 1),
        _var("Fault reaction option code", c.FAULT_REACTION_OPTION, 0, i16, _RW, 2),
        _var("Velocity demand value", c.VELOCITY_DEMAND, 0, i32, _RO, 0),
        _var("Velocity window", c.VELOCITY_WINDOW, 0, u16, _RW, 200),
        _var("Velocity window time", c.VELOCITY_WINDOW_TIME, 0, u16, _RW, 0),
        _var("Velocity threshold", c.VELOCITY_THRESHOLD, 0, u16, _RW, 50),
        _var("Velocity threshold time", c.VELOCITY_THRESHOLD_TIME, 0, u16, _RW, 0),
    ):
        od.add_object(var)
    _record(
        od,
        "Identity object",
        c.IDENTITY,
        [
            _var("Highest sub-index", c.IDENTITY, 0, u8, "const", 4),
            _var("Vendor-ID", c.IDENTITY, 1, u32, _RO, VENDOR_ID),
            _var("Product code", c.IDENTITY, 2, u32, _RO, PRODUCT_CODE),
            _var("Revision number", c.IDENTITY, 3, u32, _RO, REVISION_NUMBER),
            _var("Serial number", c.IDENTITY, 4, u32, _RO, node_id),
        ],
    )
    arr = ODArray("Consumer heartbeat time", c.CONSUMER_HEARTBEAT)
    arr.add_member(_var("Number of entries", c.CONSUMER_HEARTBEAT, 0, u8, _RO, 1))
    arr.add_member(_var("Consumer heartbeat time 1", c.CONSUMER_HEARTBEAT, 1, u32, _RW, 0))
    od.add_object(arr)
    default_rpdo = [[c.pdo_map_entry(c.CONTROLWORD, 0, 16)], [], [], []]
    default_tpdo = [[c.pdo_map_entry(c.STATUSWORD, 0, 16)], [], [], []]
    for k in range(4):
        for comm, mapping, base, defaults, kind in (
            (c.RPDO_COMM, c.RPDO_MAP, c.RPDO_BASE, default_rpdo, "RPDO"),
            (c.TPDO_COMM, c.TPDO_MAP, c.TPDO_BASE, default_tpdo, "TPDO"),
        ):
            cob = (base[k] + node_id) | (0 if k == 0 else c.COB_ID_INVALID)
            _record(
                od,
                f"{kind}{k + 1} communication parameter",
                comm + k,
                [
                    _var("Highest sub-index", comm + k, 0, u8, _RO, 5),
                    _var("COB-ID", comm + k, 1, u32, _RW, cob),
                    _var("Transmission type", comm + k, 2, u8, _RW, 255),
                    _var("Inhibit time", comm + k, 3, u16, _RW, 0),  # 100 us units
                    _var("Event timer", comm + k, 5, u16, _RW, 0),  # ms
                ],
            )
            entries = defaults[k]
            subs = [_var("Number of entries", mapping + k, 0, u8, _RW, len(entries))]
            for s in range(1, 9):
                value = entries[s - 1] if s <= len(entries) else 0
                subs.append(_var(f"Mapped object {s}", mapping + k, s, u32, _RW, value))
            _record(od, f"{kind}{k + 1} mapping parameter", mapping + k, subs)
    return od
