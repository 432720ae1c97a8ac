"""Object dictionary of our CiA 402 torque drive and the documented PDO mapping.

One definition, used by the master (SDO types, the PDO codec), by the
emulated drives (``canopen.LocalNode`` with its SDO server) and by third-party
masters: the shipped EDS ``drivers/canopen402/rtctrl-drive.eds`` is generated from
:func:`build_od` (:mod:`drivers.canopen402.eds`; a test checks that the shipped file is
what the generator writes, and that canopen's EDS import reads it back object for object).

Identity (CiA 301 0x1018, mandatory): vendor id :data:`VENDOR_ID` (0x00525443, "RTC" in
ASCII: rtctrl has no vendor id assigned by CiA, and this value is not one of the assigned
ones, which are small numbers), product code :data:`PRODUCT_CODE`, revision number
:data:`REVISION_NUMBER` (major << 16 | minor), serial number per device. The master checks
vendor id and product code against the EDS it is given (``drives.eds``) at configure.

The cyclic mapping the master configures (bytes little endian, CiA 301)::

    frame   COB-ID        bytes  content
    SYNC    0x080         0      (no data)          COB-IDs and NMT codes: :mod:`drivers.canopen402.protocol`
    RPDO1   0x200+node    5      0-1 controlword 0x6040 u16 | 2-3 target torque 0x6071 i16 (1/1000 of 0x6076)
                                 | 4 master cycle counter 0x2000 u8 (+1 per RPDO the master packs, mod 256)
    TPDO1   0x180+node    8      0-1 statusword 0x6041 u16 | 2-5 position actual 0x6064 i32 (counts)
                                 | 6-7 torque actual 0x6077 i16 (1/1000 of 0x6076)
    EMCY    0x080+node    8      0-1 error code u16 | 2 error register 0x1001 u8 | 3-4 statusword 0x6041
                                 after the reaction u16 (manufacturer-specific) | 5-7 zero
    HB      0x700+node    1      NMT state (0 boot-up, 4 stopped, 5 operational, 127 pre-operational)
    NMT     0x000         2      command, node id (0 = all)
    SDO     0x600+node / 0x580+node (configuration only)

Both PDOs use transmission type 1 (synchronous, every SYNC). Power-on
defaults of the device differ on purpose (RPDO1 = controlword + mode of
operation, TPDO1 = statusword + mode display) so that a master must really
configure the mapping by SDO.

Self-protection of the drive (CiA 301 / 402), configured by the master, off at power-on::

    0x1006        communication cycle period u32 us (the SYNC period)
    0x1400 sub 5  RPDO1 event timer u16 ms: deadline monitoring of the RPDO (drives.command_timeout);
                  0 = off. Armed by the first RPDO1 after NMT start. While OPERATION ENABLED: no
                  RPDO1 within it -> EMCY 0x8250 (RPDO timeout); RPDOs but no SYNC within it ->
                  EMCY 0x8100 (SYNC timeout; the synchronous RPDO is never applied)
    0x2000 sub 0  master cycle counter u8, RPDO-mappable (manufacturer-specific): the master
                  increments it in every RPDO1 it packs
    0x2001 sub 0  master liveness limit u8 SYNCs (manufacturer-specific; drives.liveness_cycles);
                  0 = off. While OPERATION ENABLED with 0x2000 mapped: this many consecutive SYNCs
                  with an unchanged counter (a SYNC producer running on while the master's control
                  loop is stuck) -> EMCY 0xFF01
    0x6007        abort connection option code i16: the reaction to the three failures above
                  (0 none, 1 fault, 2 disable voltage, 3 quick stop; the master writes 3, and quick
                  stop option code 0x605A = 2 ends it in SWITCH ON DISABLED); torque is off at once

EMCY codes: :mod:`drivers.canopen402.protocol` (``EMCY_*``); error register 0x11 (generic + communication)
for the three supervision errors.
"""
from __future__ import annotations

import struct

import canopen
from canopen import objectdictionary as odm
from canopen.objectdictionary import ODRecord, ODVariable

from drivers.canopen402 import protocol as pr
from drivers.canopen402 import state402
from rtctrl.errors import DriveError

# --------------------------------------------------------------------------- indices
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
COB_ID_SYNC = 0x1005
CYCLE_PERIOD = 0x1006
HEARTBEAT_TIME = 0x1017
IDENTITY = 0x1018               # identity record: sub 1 vendor id, 2 product code, 3 revision, 4 serial (u32)
RPDO_COMM = 0x1400
RPDO_MAP = 0x1600
TPDO_COMM = 0x1800
TPDO_MAP = 0x1A00
MASTER_COUNTER = 0x2000         # manufacturer-specific: master cycle counter (liveness), u8, RPDO-mappable
LIVENESS_LIMIT = 0x2001         # manufacturer-specific: SYNCs with an unchanged 0x2000 before the reaction, u8
ABORT_CONNECTION = 0x6007
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODE = 0x6060
MODE_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071
MAX_TORQUE = 0x6072
RATED_TORQUE = 0x6076
TORQUE_ACTUAL = 0x6077
ENCODER_RESOLUTION = 0x608F
SUPPORTED_MODES = 0x6502

COMMUNICATION_AREA = range(0x1000, 0x2000)   # CiA 301 communication profile objects (reset by NMT)
PDO_MAP_OFFSET = RPDO_MAP - RPDO_COMM        # mapping record index = communication record index + this
PDO_INHIBIT_TIME = 3            # sub-index of a PDO communication record: inhibit time u16 (100 us)
PDO_EVENT_TIMER = 5             # sub-index: event timer u16 ms (RPDO: deadline monitoring)
ID_VENDOR, ID_PRODUCT, ID_REVISION, ID_SERIAL = 1, 2, 3, 4     # sub-indices of 0x1018

VENDOR_ID = 0x00525443          # "RTC": not a CiA-assigned vendor id (see the module docstring)
PRODUCT_CODE = 0x00000402       # the emulated CiA 402 cyclic synchronous torque drive
REVISION_NUMBER = 0x00010000    # 1.0 (major << 16 | minor)
#: bit rates the emulated drive supports (bit/s): every CiA 301 bit rate (any python-can bus)
BAUD_RATES = (10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)

MODE_NONE = 0                   # no mode of operation selected (power-on)
MODE_CST = 10                   # cyclic synchronous torque
DEVICE_PROFILE_402 = 402        # device type 0x1000 bits 0-15: CiA 402 drive
DEVICE_TYPE_SERVO = (2 << 16) | DEVICE_PROFILE_402   # bits 16-23 = 2: servo drive
N_PDO = 2                       # RPDO1..2 and TPDO1..2 exist

#: The documented cyclic mapping: (index, subindex, bits) per entry, in frame order.
RPDO1_MAPPING: tuple[tuple[int, int, int], ...] = ((CONTROLWORD, 0, 16), (TARGET_TORQUE, 0, 16),
                                                    (MASTER_COUNTER, 0, 8))
TPDO1_MAPPING: tuple[tuple[int, int, int], ...] = ((STATUSWORD, 0, 16), (POSITION_ACTUAL, 0, 32),
                                                    (TORQUE_ACTUAL, 0, 16))
#: Power-on defaults of the device (not what the master uses).
RPDO1_DEFAULT = ((CONTROLWORD, 0, 16), (MODE, 0, 8))
TPDO1_DEFAULT = ((STATUSWORD, 0, 16), (MODE_DISPLAY, 0, 8))

#: struct code of each PDO-mappable object (little endian applied by the format prefix).
PDO_CODES: dict[int, str] = {CONTROLWORD: "H", STATUSWORD: "H", MODE: "b", MODE_DISPLAY: "b",
                             POSITION_ACTUAL: "i", VELOCITY_ACTUAL: "i", TARGET_TORQUE: "h",
                             TORQUE_ACTUAL: "h", MASTER_COUNTER: "B"}
_BITS = {"H": 16, "h": 16, "b": 8, "B": 8, "i": 32}
RPDO_MAPPABLE = (CONTROLWORD, TARGET_TORQUE, MODE, MASTER_COUNTER)
TPDO_MAPPABLE = (STATUSWORD, POSITION_ACTUAL, VELOCITY_ACTUAL, TORQUE_ACTUAL, MODE_DISPLAY)


def pdo_struct(mapping: tuple[tuple[int, int, int], ...]) -> struct.Struct:
    """The struct that packs a PDO with this mapping (byte-aligned entries only).

    Raises :class:`DriveError` for an object that is not PDO-mappable or mapped with a wrong length.
    """
    codes = []
    for index, _sub, bits in mapping:
        code = PDO_CODES.get(index)
        if code is None:
            raise DriveError(f"object 0x{index:04X} is not PDO-mappable")
        if _BITS[code] != bits:
            raise DriveError(f"object 0x{index:04X} is {_BITS[code]} bits, mapped as {bits}")
        codes.append(code)
    return struct.Struct("<" + "".join(codes))


def map_entry(index: int, subindex: int, bits: int) -> int:
    """The u32 value of a PDO mapping entry (0x16xx / 0x1Axx sub 1..8)."""
    return (index << 16) | (subindex << 8) | bits


def split_map_entry(value: int) -> tuple[int, int, int]:
    """``(index, subindex, bits)`` of a PDO mapping entry value (the inverse of :func:`map_entry`)."""
    return value >> 16, (value >> 8) & 0xFF, value & 0xFF


def _var(name: str, index: int, sub: int, dtype: int, access: str, default: int | None = None,
         mappable: bool = False, unit: str = "") -> ODVariable:
    v = ODVariable(name, index, sub)
    v.data_type = dtype
    v.access_type = access
    v.default = default
    v.pdo_mappable = mappable
    v.unit = unit
    return v


def _record(name: str, index: int, members: list[ODVariable]) -> ODRecord:
    rec = ODRecord(name, index)
    for m in members:
        rec.add_member(m)
    return rec


def _node_relative(var: ODVariable, base: int, node_id: int) -> ODVariable:
    """``var`` defaults to ``base`` + node id, written ``$NODEID+base`` in an EDS (CiA 306)."""
    var.default = base + node_id
    # canopen's EDS import sets (and its export writes) default_raw, which ODVariable does not declare
    var.default_raw = f"$NODEID+0x{base:X}"  # type: ignore[attr-defined]
    var.relative = True
    return var


def _pdo_objects(od: canopen.ObjectDictionary, comm: int, mapping: int, cob_base: int, node_id: int,
                 defaults: tuple, enabled: bool, kind: str) -> None:
    """One PDO's communication record and mapping array."""
    cob = cob_base | (0 if enabled else pr.PDO_DISABLED)
    od.add_object(_record(f"{kind} communication parameter {(comm & 0xFF) + 1}", comm, [
        _var("Highest sub-index supported", comm, 0, odm.UNSIGNED8, "const", PDO_EVENT_TIMER),
        _node_relative(_var("COB-ID", comm, 1, odm.UNSIGNED32, "rw"), cob, node_id),
        _var("Transmission type", comm, 2, odm.UNSIGNED8, "rw", pr.TRANS_SYNC_EVERY),
        _var("Inhibit time", comm, PDO_INHIBIT_TIME, odm.UNSIGNED16, "rw", 0, unit="100 us"),
        _var("Event timer", comm, PDO_EVENT_TIMER, odm.UNSIGNED16, "rw", 0, unit="ms"),
    ]))
    arr = ODRecord(f"{kind} mapping parameter {(mapping & 0xFF) + 1}", mapping)
    arr.add_member(_var("Number of mapped objects", mapping, 0, odm.UNSIGNED8, "rw", len(defaults)))
    for i in range(1, 9):
        entry = map_entry(*defaults[i - 1]) if i <= len(defaults) else 0
        arr.add_member(_var(f"Mapped object {i}", mapping, i, odm.UNSIGNED32, "rw", entry))
    od.add_object(arr)


def build_od(node_id: int, *, rated_torque: float = 0.25, counts_per_rev: int = 1_048_576,
             heartbeat: float = 0.1, max_torque_permille: int = 4000, vendor_id: int = VENDOR_ID,
             product_code: int = PRODUCT_CODE, revision: int = REVISION_NUMBER,
             serial: int = 0) -> canopen.ObjectDictionary:
    """The object dictionary of one drive (defaults = its power-on values).

    ``rated_torque`` N m (stored in mN m), ``counts_per_rev`` counts per arm
    revolution, ``heartbeat`` s (stored in ms); ``vendor_id``, ``product_code``,
    ``revision``, ``serial``: the identity 0x1018 (and the EDS's [DeviceInfo]).
    """
    od = canopen.ObjectDictionary()
    od.node_id = node_id
    info = od.device_information
    info.vendor_name, info.product_name = "rtctrl", "emulated CiA 402 torque drive"
    info.vendor_number, info.product_number, info.revision_number = vendor_id, product_code, revision
    info.order_code = "rtctrl-emulated402"
    info.allowed_baudrates = set(BAUD_RATES)
    info.simple_boot_up_slave, info.simple_boot_up_master = True, False
    info.granularity = 8                            # PDO mapping granularity (bits): byte-aligned entries
    info.dynamic_channels_supported = info.group_messaging = info.LSS_supported = False
    info.nr_of_RXPDO = info.nr_of_TXPDO = N_PDO     # type: ignore[assignment]  # canopen annotates bool
    U8, U16, U32, I8, I16, I32 = (odm.UNSIGNED8, odm.UNSIGNED16, odm.UNSIGNED32, odm.INTEGER8,
                                  odm.INTEGER16, odm.INTEGER32)
    for v in (
        _var("Device type", DEVICE_TYPE, 0, U32, "ro", DEVICE_TYPE_SERVO),
        _var("Error register", ERROR_REGISTER, 0, U8, "ro", 0),
        _var("COB-ID SYNC message", COB_ID_SYNC, 0, U32, "rw", pr.COB_SYNC),
        _var("Communication cycle period", CYCLE_PERIOD, 0, U32, "rw", 0, unit="us"),
        _var("Producer heartbeat time", HEARTBEAT_TIME, 0, U16, "rw", round(heartbeat * 1000), unit="ms"),
        _var("Error code", ERROR_CODE, 0, U16, "ro", 0),
        _var("Controlword", CONTROLWORD, 0, U16, "rw", 0, True),
        _var("Statusword", STATUSWORD, 0, U16, "ro", 0, True),
        _var("Master cycle counter", MASTER_COUNTER, 0, U8, "rw", 0, True),
        _var("Master liveness limit", LIVENESS_LIMIT, 0, U8, "rw", 0, unit="SYNCs"),
        _var("Abort connection option code", ABORT_CONNECTION, 0, I16, "rw", pr.ABORT_FAULT),
        _var("Quick stop option code", QUICK_STOP_OPTION, 0, I16, "rw", state402.QS_OPTION_RAMP_TO_DISABLED),
        _var("Modes of operation", MODE, 0, I8, "rw", MODE_NONE, True),
        _var("Modes of operation display", MODE_DISPLAY, 0, I8, "ro", MODE_NONE, True),
        _var("Position actual value", POSITION_ACTUAL, 0, I32, "ro", 0, True, "counts"),
        _var("Velocity actual value", VELOCITY_ACTUAL, 0, I32, "ro", 0, True, "counts/s"),
        _var("Target torque", TARGET_TORQUE, 0, I16, "rw", 0, True, "permille rated"),
        _var("Max torque", MAX_TORQUE, 0, U16, "rw", max_torque_permille, unit="permille rated"),
        _var("Motor rated torque", RATED_TORQUE, 0, U32, "rw", round(rated_torque * 1000), unit="mNm"),
        _var("Torque actual value", TORQUE_ACTUAL, 0, I16, "ro", 0, True, "permille rated"),
        _var("Supported drive modes", SUPPORTED_MODES, 0, U32, "ro", 1 << (MODE_CST - 1)),
    ):
        od.add_object(v)
    od.add_object(_record("Identity object", IDENTITY, [
        _var("Highest sub-index supported", IDENTITY, 0, U8, "const", ID_SERIAL),
        _var("Vendor-ID", IDENTITY, ID_VENDOR, U32, "ro", vendor_id),
        _var("Product code", IDENTITY, ID_PRODUCT, U32, "ro", product_code),
        _var("Revision number", IDENTITY, ID_REVISION, U32, "ro", revision),
        _var("Serial number", IDENTITY, ID_SERIAL, U32, "ro", serial),
    ]))
    od.add_object(_record("Position encoder resolution", ENCODER_RESOLUTION, [
        _var("Highest sub-index supported", ENCODER_RESOLUTION, 0, U8, "const", 2),
        _var("Encoder increments", ENCODER_RESOLUTION, 1, U32, "rw", counts_per_rev),
        _var("Motor revolutions", ENCODER_RESOLUTION, 2, U32, "rw", 1),
    ]))
    _pdo_objects(od, RPDO_COMM, RPDO_MAP, pr.COB_RPDO1, node_id, RPDO1_DEFAULT, True, "RPDO")
    _pdo_objects(od, RPDO_COMM + 1, RPDO_MAP + 1, pr.COB_RPDO2, node_id, (), False, "RPDO")
    _pdo_objects(od, TPDO_COMM, TPDO_MAP, pr.COB_TPDO1, node_id, TPDO1_DEFAULT, True, "TPDO")
    _pdo_objects(od, TPDO_COMM + 1, TPDO_MAP + 1, pr.COB_TPDO2, node_id, (), False, "TPDO")
    return od


__all__ = [name for name in dir() if name.isupper()] + ["build_od", "pdo_struct", "map_entry", "split_map_entry"]
